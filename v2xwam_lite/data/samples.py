"""The dataset: the model input X_t (eq:input) and every target of a sample, from an SPD-layout folder.

The frame index (:mod:`~v2xwam_lite.data.index`) decides which frames make a sample, the targets
come from :mod:`~v2xwam_lite.data.targets`, built samples may be kept by :mod:`~v2xwam_lite.data.cache`.
Build the dataset a model reads with :meth:`SPDDataset.from_config` (every argument its config fixes).

Frames (docs/DESIGN.md section 5.3): the ego frame is the current vehicle-LiDAR frame (x forward, y
left, z the LiDAR's z). A vehicle frame t' reaches it through the world poses,
``p_ego = T_world->veh(t) T_veh(t')->world p``; an infrastructure frame through
``SPDLayout.infra_to_vehicle`` with the current pair's system error offset.

The sample (docs/DESIGN.md section 5.4, its keys section 4) holds the inputs of eq:input, the
inputs of eq:wam_factorization's f_scene and f_plan, with g_t built by eq:pair_geometry
and kappa_t by eq:temporal_confidence; and the targets. Decisions the paper leaves open:

* Ego state: vx, vy, ax, ay and yaw rate are the first and second derivatives at t of
  the quadratic through the poses at t - 2 step_dt, t - step_dt and t (past and present
  only, and the same in 10 Hz and 2 Hz folders).
* A missing infrastructure history frame leaves that BEV slot zero (counted in
  ``partial_infra_history``); a missing infrastructure partner sets infra_valid False.

Extension points, public methods a subclass may override: :meth:`SPDDataset.index_samples` chooses
the samples; ``infra_frame``, ``infra_points``, ``believed_infra_to_ego`` and ``time_gap`` decide
the roadside message a sample receives (the targets always use the true clouds and poses).
"""
from __future__ import annotations

import copy
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..config import GridConfig, ModelConfig
from ..geometry import BEVGrid, Transform3D
from . import cache
from .cache import CACHE_VERSION
from .index import (
    FOLLOW,
    INFRA_MATCH_TOL,
    LEFT,
    MATCH_TOL,
    RIGHT,
    STOP,
    STOP_DIST,
    TURN_DEG,
    EmptySplitError,
    FrameIndex,
    SampleSpec,
    nearest_frame,
    route_command,
)
from .pair import pose_pair_geometry
from .raster import drivable_raster, points_to_bev
from .spd_read import SPDLayout
from .targets import (
    _NO_TRACK,
    DYNAMIC_CLASSES,
    EGO_LENGTH,
    EGO_WIDTH,
    UNIV2X_CLASSES,
    VEHICLE_CLASSES,
    PresentStep,
    StepLabels,
    agent_targets,
    boxes_to_ego,
    ego_box,
    labels_in_ego,
    sample_targets,
)

# with the names of the index, the targets and the cache that were always importable from here
__all__ = ["SPDDataset", "collate", "CONFIG_FIELDS", "config_options", "clouds_in_ego",
           "ego_state_from_poses", "image_tensor", "transform_points", "EmptySplitError", "SampleSpec",
           "StepLabels", "PresentStep", "route_command", "nearest_frame", "boxes_to_ego", "ego_box",
           "CACHE_VERSION", "MATCH_TOL", "INFRA_MATCH_TOL", "FOLLOW", "LEFT", "RIGHT", "STOP", "TURN_DEG",
           "STOP_DIST", "VEHICLE_CLASSES", "DYNAMIC_CLASSES", "UNIV2X_CLASSES", "EGO_LENGTH", "EGO_WIDTH",
           "_NO_TRACK"]

# the dataset arguments a model config fixes (ModelConfig attributes of the same names)
CONFIG_FIELDS = ("grid", "history", "horizon", "step_dt", "img_size", "tau_c")


def config_options(cfg: ModelConfig) -> dict:
    """The dataset arguments the model config ``cfg`` fixes: ``{name: cfg.name}`` for ``CONFIG_FIELDS``."""
    return {name: getattr(cfg, name) for name in CONFIG_FIELDS}


# --------------------------------------------------------------------------- small pieces
def ego_state_from_poses(times, xy, yaw) -> np.ndarray:
    """vx, vy, ax, ay, yaw rate at the last of three poses (quadratic through them).

    Args:
        times: (3,) seconds, increasing, last = now. xy: (3, 2) metres. yaw: (3,) radians,
            all in the current ego frame.
    Returns:
        (5,) float32: m/s, m/s^2, rad/s.
    """
    t = np.asarray(times, dtype=np.float64) - times[-1]                   # (3,) last is 0
    vals = np.column_stack([np.asarray(xy, np.float64), np.unwrap(np.asarray(yaw, np.float64))])  # (3, 3)
    coef = np.polyfit(t, vals, 2)                                          # (3 powers, 3 series)
    vel, acc = coef[1], 2.0 * coef[0]                                      # d/dt and d2/dt2 at t = 0
    return np.array([vel[0], vel[1], acc[0], acc[1], vel[2]], dtype=np.float32)


def image_tensor(rgb: np.ndarray, size: int) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, size, size) float32 in [0, 1] (area resampling)."""
    img = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float() / 255.0


def transform_points(T: Transform3D, points: np.ndarray) -> np.ndarray:
    """(N, >=3) points -> (N, 3) float32 ``R p + t``.

    ``einsum`` rather than ``@``: a (N, 3) x (3, 3) product goes through BLAS, whose thread
    start-up made it 4-8x slower on our shared 2-core machines (20-80 ms for 100k points).
    """
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    return np.einsum("nj,ij->ni", xyz, T.R.astype(np.float32)) + T.t.astype(np.float32)


def clouds_in_ego(dataset: SPDDataset, spec: SampleSpec):
    """Raw LiDAR clouds of a sample in its current ego frame: (ego (N, 4), RSU (M, 4) or None).

    The same as ``dataset.clouds_in_ego(spec)`` (:meth:`SPDDataset.clouds_in_ego`).
    """
    return dataset.clouds_in_ego(spec)


# --------------------------------------------------------------------------- the dataset
class SPDDataset(Dataset):
    """Samples of the batch contract from a V2X-Seq-SPD folder (real or synthetic).

    Build one for a model with :meth:`from_config`; the constructor takes each argument itself.

    Args:
        root: the SPD folder.
        split: a ``batch_split`` name of the split file, or "all".
        grid: BEV grid (GridConfig, default the paper grid).
        history: H. horizon: T. step_dt: seconds between steps.
        img_size: camera images resized to img_size x img_size.
        tau_c: temporal-confidence constant of eq:temporal_confidence, seconds.
        cache_dir: optional folder for built samples (see :meth:`cache_path`).
        verbose: print what was skipped when indexing.
        split_file: the split JSON (default root/cooperative-split-data-spd.json; the real dataset
            lacks it: it ships with the DAIR-V2X and UniV2X code).
        strict: raise FileNotFoundError naming the first missing file (calibration, point cloud,
            image or label) instead of skipping or degrading the samples that need it.

    Attributes:
        specs: one :class:`~v2xwam_lite.data.index.SampleSpec` per sample (:meth:`index_samples`).
        frame_index: the :class:`~v2xwam_lite.data.index.FrameIndex` that chose them. Its counts
            are attributes here too: skipped (``history``, ``future``, ``missing_files``),
            missing_files (vehicle files skip the sample, infrastructure files make it infra_valid
            False or leave a history slot zero, cooperative label files make those steps
            world_valid False), short_sequences (named in :meth:`summary`, which ``verbose``
            prints), missing_infra, missing_map and partial_infra_history.
    """

    def __init__(self, root, split: str = "train", grid: GridConfig | None = None, history: int = 4,
                 horizon: int = 10, step_dt: float = 0.5, img_size: int = 224, tau_c: float = 0.5,
                 cache_dir=None, verbose: bool = True, split_file=None, strict: bool = False):
        if history < 1 or horizon < 1 or step_dt <= 0 or img_size < 1 or tau_c <= 0:
            raise ValueError(f"SPDDataset: history, horizon, step_dt, img_size and tau_c must be positive "
                             f"(got {history}, {horizon}, {step_dt}, {img_size}, {tau_c})")
        self.root = Path(root)
        self.split = split
        self.layout = layout = SPDLayout(self.root, split_file=split_file)
        self.strict = strict
        self.grid_cfg = grid or GridConfig()
        self.grid = BEVGrid(self.grid_cfg)
        self.history, self.horizon, self.step_dt = history, horizon, step_dt
        self.img_size, self.tau_c = img_size, tau_c
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        # consecutive samples share H - 1 history frames: keep the last few clouds read
        self._clouds: OrderedDict = OrderedDict()
        self._clouds_max = 2 * history + 2
        self.frame_index = FrameIndex(layout, history, horizon, step_dt, strict)
        self.specs = self.index_samples()
        if not self.specs:
            raise EmptySplitError(f"SPDDataset: no samples in {self.root} for split {split!r}: "
                                  f"{self.frame_index.span_text()} (skipped frames: {self.skipped})"
                                  f"{self.frame_index.missing_text()}")
        if verbose:
            print(self.summary())

    @classmethod
    def from_config(cls, cfg: ModelConfig, root, split: str = "train", **options) -> SPDDataset:
        """The dataset a model of config ``cfg`` reads: grid, H, T, step_dt, img_size and tau_c from ``cfg``.

        Args:
            cfg: a :class:`~v2xwam_lite.config.ModelConfig` (any object with the ``CONFIG_FIELDS``).
            root, split: as for the constructor. options: any other constructor argument
                (cache_dir, verbose, split_file, strict, or a subclass's own).
        Raises:
            TypeError: an option that the config fixes (one of ``CONFIG_FIELDS``).
        """
        fixed = sorted(set(options) & set(CONFIG_FIELDS))
        if fixed:
            raise TypeError(f"{cls.__name__}.from_config: {', '.join(fixed)} come(s) from the model config; "
                            f"pass a config with the values wanted (cfg.replace(...))")
        return cls(root, split=split, **config_options(cfg), **options)

    def derived(self, cls: type | None = None) -> SPDDataset:
        """The same samples (layout and index shared, no re-indexing) with a point-cloud memory of its own.

        Args:
            cls: a subclass of SPDDataset the copy becomes (default this dataset's class); its
                ``__init__`` is not run, so the caller sets the attributes the subclass adds.
        """
        cls = type(self) if cls is None else cls
        if not (isinstance(cls, type) and issubclass(cls, SPDDataset)):
            raise TypeError(f"SPDDataset.derived: {cls!r} is not a subclass of SPDDataset")
        out = copy.copy(self)
        out.__class__ = cls
        out._clouds = OrderedDict()
        return out

    def index_samples(self) -> list[SampleSpec]:
        """The samples, one spec each, from metadata only (called once, by ``__init__``: ``specs``).

        Default: every vehicle frame of the split with H history and T future steps
        (:meth:`~v2xwam_lite.data.index.FrameIndex.split_specs`). A subclass may choose others
        through ``self.frame_index`` (for example :meth:`~v2xwam_lite.data.index.FrameIndex.sample_spec`).
        """
        return self.frame_index.split_specs(self.split)

    # --- what indexing skipped or found missing: the frame index's counts (see the Attributes above)
    skipped = property(lambda self: self.frame_index.skipped)
    missing_files = property(lambda self: self.frame_index.missing_files)
    short_sequences = property(lambda self: self.frame_index.short_sequences)
    missing_infra = property(lambda self: self.frame_index.missing_infra)
    missing_map = property(lambda self: self.frame_index.missing_map)
    partial_infra_history = property(lambda self: self.frame_index.partial_infra_history)

    def summary(self) -> str:
        """One line: samples, skipped frames, missing infrastructure/maps and the first missing files."""
        fi = self.frame_index
        short = f"; {fi.span_text()} (skipped)" if self.short_sequences else ""
        return (f"SPDDataset({self.root}, split={self.split!r}): {len(self.specs)} samples; skipped "
                f"{self.skipped}; without infra partner {self.missing_infra}; without map "
                f"{self.missing_map}; partial infra history {self.partial_infra_history}{short}"
                f"{fi.missing_text()}")

    def __len__(self) -> int:
        return len(self.specs)

    # --- geometry and clouds
    def to_ego(self, spec: SampleSpec, frame: str) -> Transform3D:
        """Vehicle-LiDAR frame ``frame`` -> the current ego frame of ``spec``."""
        world_to_ego = self.layout.vehicle_lidar_to_world(spec.frame).inverse()
        return world_to_ego @ self.layout.vehicle_lidar_to_world(frame)

    def points(self, side: str, frame: str) -> np.ndarray:
        """(N, 4) point cloud of a frame as recorded, from a small least-recently-used memory."""
        key = (side, frame)
        if key in self._clouds:
            self._clouds.move_to_end(key)
            return self._clouds[key]
        pts = self._clouds[key] = self.layout.points(side, frame)
        if len(self._clouds) > self._clouds_max:
            self._clouds.popitem(last=False)
        return pts

    def clouds_in_ego(self, spec: SampleSpec):
        """Raw LiDAR clouds of a sample in its current ego frame: (ego (N, 4), RSU (M, 4) or None).

        The recorded clouds and the true poses (whatever the roadside hooks say): the RSU cloud
        goes through the calibration chain and the pair's system_error_offset
        (``SPDLayout.infra_to_vehicle``).
        """
        ego = self.points("vehicle", spec.frame)
        if spec.infra is None:
            return ego, None
        to_ego = self.layout.infra_to_vehicle(spec.infra, spec.frame, spec.offset)
        return ego, to_ego.apply(self.points("infrastructure", spec.infra))

    def _bev(self, points: np.ndarray, to_ego: Transform3D) -> torch.Tensor:
        return torch.from_numpy(points_to_bev(transform_points(to_ego, points), self.grid))  # (3, X, Y)

    # --- the roadside message a sample receives (hooks: override to change it; targets stay true)
    def infra_frame(self, spec: SampleSpec) -> str | None:
        """The roadside frame whose message the sample receives: ``spec.infra``, or None when none arrives
        (zero roadside inputs and infra_valid False, as for a frame without a partner)."""
        return spec.infra

    def infra_points(self, spec: SampleSpec, frame: str) -> np.ndarray:
        """(N, 4) roadside points of ``frame`` as received, in its infra LiDAR frame (default: recorded)."""
        return self.points("infrastructure", frame)

    def believed_infra_to_ego(self, spec: SampleSpec, frame: str) -> Transform3D:
        """Infra LiDAR of ``frame`` -> current ego frame as the ego believes it (default: the true chain)."""
        return self.layout.infra_to_vehicle(frame, spec.frame, spec.offset)

    def time_gap(self, spec: SampleSpec) -> float:
        """dt of g_t as received: t_inf - t_veh of the sample's frames, seconds (default: as recorded)."""
        lay = self.layout
        return lay.timestamp("infrastructure", spec.infra) - lay.timestamp("vehicle", spec.frame)

    # --- inputs (eq:input)
    def build_inputs(self, spec: SampleSpec) -> dict:
        """Model input X_t = {I^e, I^i, B^e, B^i, P^hist, s_t, r_t, g_t, M_drv} of one sample (eq:input).

        Returns:
            dict with img_ego, img_inf (3, S, S); bev_ego, bev_inf (H, 3, X, Y); ego_hist
            (H, 2); ego_state (5,); command () long; pair_geometry (6,); drivable (1, X, Y);
            infra_valid () bool. Float tensors are float32.
        """
        lay = self.layout
        poses = {f: self.to_ego(spec, f) for f in dict.fromkeys(spec.history + spec.state)}
        out = {"img_ego": image_tensor(lay.image("vehicle", spec.frame), self.img_size),
               "bev_ego": torch.stack([self._bev(self.points("vehicle", f), poses[f]) for f in spec.history]),
               "ego_hist": torch.tensor(np.array([poses[f].t[:2] for f in spec.history]),
                                        dtype=torch.float32)}
        times = [lay.timestamp("vehicle", f) for f in spec.state]
        out["ego_state"] = torch.from_numpy(ego_state_from_poses(
            times, [poses[f].t[:2] for f in spec.state], [poses[f].yaw for f in spec.state]))
        dest = self.to_ego(spec, spec.destination)
        out["command"] = torch.tensor(route_command(dest.t[:2], dest.yaw), dtype=torch.long)
        out.update(self._infra_inputs(spec))
        out["drivable"] = torch.from_numpy(self._drivable(spec))[None]    # (1, X, Y)
        return out

    def _infra_inputs(self, spec: SampleSpec) -> dict:
        """img_inf, bev_inf, pair_geometry (eq:pair_geometry) and infra_valid; zeros without a message."""
        H, S, (X, Y) = self.history, self.img_size, self.grid.shape
        infra = self.infra_frame(spec)
        if infra is None:
            return {"img_inf": torch.zeros(3, S, S), "bev_inf": torch.zeros(H, 3, X, Y),
                    "pair_geometry": torch.zeros(6), "infra_valid": torch.tensor(False)}
        bev = torch.zeros(H, 3, X, Y)
        for k, f in enumerate(spec.infra_history):
            if f is not None:
                bev[k] = self._bev(self.infra_points(spec, f), self.believed_infra_to_ego(spec, f))
        g = pose_pair_geometry(self.believed_infra_to_ego(spec, infra), self.time_gap(spec), self.tau_c)
        return {"img_inf": image_tensor(self.layout.image("infrastructure", infra), S), "bev_inf": bev,
                "pair_geometry": torch.from_numpy(g), "infra_valid": torch.tensor(True)}

    def _drivable(self, spec: SampleSpec) -> np.ndarray:
        if not spec.map_name:
            return np.zeros(self.grid.shape, dtype=np.float32)
        world_to_ego = self.layout.vehicle_lidar_to_world(spec.frame).inverse()
        return drivable_raster(self.layout.map(spec.map_name), world_to_ego, self.grid)

    # --- targets (:mod:`~v2xwam_lite.data.targets`)
    def step_labels(self, spec: SampleSpec, frame: str) -> StepLabels | None:
        """Dynamic cooperative labels of ``frame`` in the current ego frame, ego dropped (None: no file)."""
        if not (self.root / "cooperative" / "label" / f"{frame}.json").is_file():
            return None
        return labels_in_ego(self.layout.labels("cooperative", frame), self.to_ego(spec, frame))

    def _present(self, spec: SampleSpec, labels: StepLabels | None) -> PresentStep:
        return PresentStep(labels) if labels is None else PresentStep(labels, *self.clouds_in_ego(spec))

    def present_step(self, index: int) -> PresentStep:
        """The present step of sample ``index`` as its targets see it: labels now and both clouds.

        What the visibility targets are computed from (:class:`~v2xwam_lite.data.targets.PresentStep`):
        the cooperative labels of the current frame in the ego frame (None: no label file) and the
        recorded ego and roadside clouds in the ego frame (:meth:`clouds_in_ego`).
        """
        spec = self.specs[index]
        return self._present(spec, self.step_labels(spec, spec.frame))

    def build_targets(self, spec: SampleSpec) -> dict:
        """traj, occupancy, flow, actor and visibility targets of one sample (ego frame, metres).

        See :func:`~v2xwam_lite.data.targets.sample_targets` for the keys and shapes.
        """
        labels = [self.step_labels(spec, f) for f in [spec.frame] + spec.future]
        traj = np.array([self.to_ego(spec, f).t[:2] for f in spec.future])  # (T, 2)
        before = self.step_labels(spec, spec.state[-2]) if labels[0] is not None else None
        dt = self.layout.timestamp("vehicle", spec.frame) - self.layout.timestamp("vehicle", spec.state[-2])
        return sample_targets(labels, traj, before, dt, self._present(spec, labels[0]), self.grid)

    # the per-track actor slots (agents, agents_univ2x) of a list of StepLabels
    _agents = staticmethod(agent_targets)

    # --- one sample
    def meta(self, spec: SampleSpec) -> dict:
        """Non-tensor description of a sample (ids and timestamps in seconds)."""
        lay = self.layout
        return {"sequence": spec.sequence, "vehicle_frame": spec.frame, "infrastructure_frame": spec.infra,
                "timestamp": lay.timestamp("vehicle", spec.frame),
                "infra_timestamp": lay.timestamp("infrastructure", spec.infra) if spec.infra else None,
                "history_frames": list(spec.history), "future_frames": list(spec.future)}

    def build(self, index: int) -> dict:
        """Build sample ``index`` from the files (no cache)."""
        spec = self.specs[index]
        sample = self.build_inputs(spec)
        sample.update(self.build_targets(spec))
        sample["meta"] = self.meta(spec)
        return sample

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.specs):
            raise IndexError(f"SPDDataset index {index} out of range for {len(self.specs)} samples")
        if self.cache_dir is None:
            return self.build(index)
        spec, path, digest = self.specs[index], self.cache_path(index), self.config_hash()
        sources = cache.sources_stamp(self.source_files(spec))   # stamped before the build reads them
        sample = cache.load_cached(path, [spec.sequence, spec.frame], digest, sources)
        if sample is None:
            sample = self.build(index)
            cache.save_cached(path, [spec.sequence, spec.frame], digest, sample, sources)
        return sample

    # --- cache (:mod:`~v2xwam_lite.data.cache`)
    def config_hash(self) -> str:
        """Hash of everything that shapes a sample: grid, H, T, step, image size, tau_c, root."""
        return cache.config_hash(self.grid_cfg, self.history, self.horizon, self.step_dt, self.img_size,
                                 self.tau_c, self.root)

    def cache_path(self, index: int) -> Path:
        """cache_dir / {sequence}_{vehicle frame}_{config hash}.pt (ids encoded: always inside cache_dir)."""
        spec = self.specs[index]
        return cache.cache_path(self.cache_dir, spec.sequence, spec.frame, self.config_hash())

    def source_files(self, spec: SampleSpec) -> list[Path]:
        """The files sample ``spec`` is built from; its cache entry is rebuilt when one of them changes.

        Default :func:`~v2xwam_lite.data.cache.sample_sources`; a subclass that reads more files adds them.
        """
        return cache.sample_sources(self.layout, spec)


# --------------------------------------------------------------------------- collate
_PAD_AXIS = {"agents": 1, "agents_valid": 1, "agents_present": 0, "agents_present_valid": 0,
             "agents_univ2x": 1, "agents_univ2x_valid": 1}


def _pad(t: torch.Tensor, axis: int, n: int) -> torch.Tensor:
    shape = list(t.shape)
    shape[axis] = n - t.shape[axis]
    return torch.cat([t, torch.zeros(shape, dtype=t.dtype)], dim=axis)


def collate(samples: list[dict]) -> dict:
    """Stack samples into a batch; actor axes padded to the batch maximum (at least 1).

    ``agents``/``agents_valid`` pad N (axis 1 of (T, N, ...)), ``agents_present``/
    ``agents_present_valid`` and ``agents_univ2x``/``agents_univ2x_valid`` their own N;
    padding is zeros / False. ``meta`` becomes a dict of lists.
    """
    if not samples:
        raise ValueError("collate: empty list of samples")
    batch = {}
    for key in samples[0]:
        if key == "meta":
            batch[key] = {k: [s[key][k] for s in samples] for k in samples[0][key]}
        elif key in _PAD_AXIS:
            ax = _PAD_AXIS[key]
            n = max(1, max(s[key].shape[ax] for s in samples))
            batch[key] = torch.stack([_pad(s[key], ax, n) for s in samples])
        else:
            batch[key] = torch.stack([s[key] for s in samples])
    return batch
