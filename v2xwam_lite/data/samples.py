"""Sample builder: the model input X_t (eq:input) and every target, from an SPD-layout folder.

One sample per current vehicle frame t that has H history frames and T future frames
at ``step_dt`` (0.5 s). Frames are chosen BY TIMESTAMP: for an offset k * step_dt the
frame of the same sequence whose point-cloud timestamp is nearest is taken if it lies
within 0.06 s, so a full 10 Hz folder and a 2 Hz keyframe-only folder give the same
sample for the same vehicle frame.

Frames (INTERFACES.md): the ego frame is the current vehicle-LiDAR frame (x forward, y
left, z the LiDAR's z). A vehicle frame t' reaches it through the world poses,
``p_ego = T_world->veh(t) T_veh(t')->world p``; an infrastructure frame through
``SPDLayout.infra_to_vehicle`` with the current pair's system error offset.

The sample (DESIGN.md section 4 plus INTERFACES.md) holds the inputs of eq:input, the
inputs of eq:wam_factorization's f_scene and f_plan, with g_t built by eq:pair_geometry
and kappa_t by eq:temporal_confidence; and the targets: trajectory, present and future
occupancy, flow, future and present actors. Decisions the paper leaves open:

* Route command (Sec. 4.1.1 says only "from the sequence-level navigation destination,
  never from future waypoints"): the destination is the LAST pose of the sequence,
  expressed in the current ego frame. Its heading change above +35 deg is ``left`` (1),
  below -35 deg ``right`` (2); otherwise a destination closer than 15 m is ``stop`` (3),
  else ``follow`` (0). See :func:`route_command`.
* Ego state: vx, vy, ax, ay and yaw rate are the first and second derivatives at t of
  the quadratic through the poses at t - 2 step_dt, t - step_dt and t (past and present
  only, and the same in 10 Hz and 2 Hz folders).
* World targets use the cooperative labels of every dynamic class except TrafficCone.
  The ego's own box (a cooperative label seen from the roadside) is recognised by its
  centre lying inside the ego footprint (4.084 x 1.85 m centred on the ego LiDAR at that
  step) and dropped; the footprint cells are zeroed in occupancy and removed from the
  flow mask. Track ids match actors between steps; the first of duplicated ids is kept.
* A missing infrastructure history frame leaves that BEV slot zero (counted in
  ``partial_infra_history``); a missing infrastructure partner sets infra_valid False.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..config import GridConfig
from ..geometry import BEVGrid, Transform3D, points_in_boxes_2d, wrap_angle
from .pair import pose_pair_geometry
from .raster import box_id_raster, drivable_raster, flow_targets, points_to_bev, rasterize_boxes
from .spd_read import DATA_INFO, SIDE_DIRS, Box3D, SPDLayout
from .visibility import actor_cells, clouds_in_ego, ground_height, hidden_actor_near_path, seen_by

VEHICLE_CLASSES = ("Car", "Truck", "Van", "Bus")
DYNAMIC_CLASSES = VEHICLE_CLASSES + ("Pedestrian", "Cyclist", "Tricyclist", "Motorcyclist", "Barrowlist")
# the obstacles of the UniV2X evaluation: their converter maps the four cyclist classes to "bicycle"
UNIV2X_CLASSES = VEHICLE_CLASSES + ("Cyclist", "Tricyclist", "Motorcyclist", "Barrowlist")
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85     # ego footprint, metres (format doc section 4.2)
MATCH_TOL = 0.06                        # seconds: a frame within this of the wanted time is taken
# Roadside frames arrive with their own latency, which drifts from frame to frame (tens to hundreds
# of ms), so their history is matched within half a step: the nearest roadside sweep to each wanted
# time, as a receiver buffering messages would use. Each is placed in the ego frame by its own pose.
INFRA_MATCH_TOL = 0.25
FOLLOW, LEFT, RIGHT, STOP = 0, 1, 2, 3
TURN_DEG = 35.0                         # heading change that makes a turn command
STOP_DIST = 15.0                        # metres: a destination this close means stop
CACHE_VERSION = 4                       # bump whenever the builder changes what a sample holds
_NO_TRACK = ("", "-1")


class EmptySplitError(ValueError):
    """A data split that yields no sample (the command line reports it in one line)."""


# --------------------------------------------------------------------------- small pieces
def route_command(dest_xy, dest_yaw: float, turn_deg: float = TURN_DEG, stop_dist: float = STOP_DIST) -> int:
    """High-level command from the sequence destination in the current ego frame.

    Heading change > +turn_deg -> LEFT (1); < -turn_deg -> RIGHT (2); otherwise a
    destination closer than ``stop_dist`` metres -> STOP (3); else FOLLOW (0).

    Args:
        dest_xy: (2,) destination position in the ego frame, metres.
        dest_yaw: destination heading in the ego frame, radians.
    """
    dpsi = float(wrap_angle(dest_yaw))
    if dpsi > math.radians(turn_deg):
        return LEFT
    if dpsi < -math.radians(turn_deg):
        return RIGHT
    if math.hypot(float(dest_xy[0]), float(dest_xy[1])) < stop_dist:
        return STOP
    return FOLLOW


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


def nearest_frame(times: np.ndarray, frames: list[str], target: float, tol: float = MATCH_TOL):
    """The frame whose timestamp (sorted ``times``, seconds) is nearest ``target``, or None beyond ``tol``."""
    if len(frames) == 0:
        return None
    k = int(np.searchsorted(times, target))
    best = min((c for c in (k - 1, k) if 0 <= c < len(frames)), key=lambda c: abs(times[c] - target))
    return frames[best] if abs(times[best] - target) <= tol else None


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


def boxes_to_ego(boxes: list[Box3D], to_ego: Transform3D) -> np.ndarray:
    """Label boxes of one LiDAR frame -> (N, 5) x, y, length, width, yaw in the ego frame."""
    if not boxes:
        return np.zeros((0, 5))
    centres = to_ego.apply(np.array([[b.x, b.y, b.z] for b in boxes]))    # (N, 3)
    dims = np.array([[b.l, b.w, b.yaw] for b in boxes])                    # (N, 3)
    yaw = wrap_angle(dims[:, 2] + to_ego.yaw)
    return np.column_stack([centres[:, :2], dims[:, :2], yaw])


def ego_box(to_ego: Transform3D) -> np.ndarray:
    """(1, 5) ego footprint box at a step whose LiDAR pose in the ego frame is ``to_ego``."""
    return np.array([[to_ego.t[0], to_ego.t[1], EGO_LENGTH, EGO_WIDTH, to_ego.yaw]])


# --------------------------------------------------------------------------- index
@dataclass
class SampleSpec:
    """Everything a sample needs, resolved from metadata when the dataset is indexed."""

    sequence: str
    frame: str
    history: list          # H vehicle frames, oldest first, last == frame
    state: list            # vehicle frames at t - 2 dt, t - dt, t (ego state)
    future: list           # T vehicle frames at t + dt ... t + T dt
    destination: str       # last vehicle frame of the sequence
    infra: str | None      # paired infrastructure frame (None: infra_valid False)
    offset: tuple
    infra_history: list    # H infrastructure frames or None, oldest first
    map_name: str          # "" when no map file is available


@dataclass
class StepLabels:
    """Cooperative labels of one step in the current ego frame (None members: file missing)."""

    boxes: np.ndarray      # (N, 5) dynamic-class boxes, ego dropped
    tracks: list           # N track ids
    types: list            # N class names
    ego: np.ndarray        # (1, 5) ego footprint box


class SPDDataset(Dataset):
    """Samples of the batch contract from a V2X-Seq-SPD folder (real or synthetic).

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
        specs: one :class:`SampleSpec` per sample.
        skipped: counts of current frames that give no sample: ``history`` (too short),
            ``future`` (too short), ``missing_files`` (a needed point cloud, image or pose file absent).
        missing_files: the path of every missing file the index met, in order:
            vehicle files skip the sample, infrastructure files make it infra_valid False or leave a
            history slot zero, cooperative label files make those steps world_valid False.
        short_sequences: ids of the sequences in which no frame has H history and T future
            steps (counted and named in :meth:`summary`, which ``verbose`` prints).
        missing_infra: samples with infra_valid False. missing_map: samples without a map.
        partial_infra_history: samples with infra whose infra history has a zero slot.
    """

    def __init__(self, root, split: str = "train", grid: GridConfig | None = None, history: int = 4,
                 horizon: int = 10, step_dt: float = 0.5, img_size: int = 224, tau_c: float = 0.5,
                 cache_dir=None, verbose: bool = True, split_file=None, strict: bool = False):
        if history < 1 or horizon < 1 or step_dt <= 0 or img_size < 1 or tau_c <= 0:
            raise ValueError(f"SPDDataset: history, horizon, step_dt, img_size and tau_c must be positive "
                             f"(got {history}, {horizon}, {step_dt}, {img_size}, {tau_c})")
        self.root = Path(root)
        self.split = split
        self.layout = SPDLayout(self.root, split_file=split_file)
        self.strict = strict
        self.grid_cfg = grid or GridConfig()
        self.grid = BEVGrid(self.grid_cfg)
        self.history, self.horizon, self.step_dt = history, horizon, step_dt
        self.img_size, self.tau_c = img_size, tau_c
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        # consecutive samples share H - 1 history frames: keep the last few clouds read
        self._clouds: OrderedDict = OrderedDict()
        self._clouds_max = 2 * history + 2
        self._file_ok: dict = {}
        self.missing_files: list[str] = []
        self.skipped = {"history": 0, "future": 0, "missing_files": 0}
        self.missing_infra = self.missing_map = self.partial_infra_history = 0
        self.short_sequences: list[str] = []
        self.specs = self._index()
        if not self.specs:
            raise EmptySplitError(f"SPDDataset: no samples in {self.root} for split {split!r}: "
                                  f"{self._span_text()} (skipped frames: {self.skipped})"
                                  f"{self._missing_text()}")
        if verbose:
            print(self.summary())

    def _span_text(self) -> str:
        """How many sequences are too short for H history and T future steps, in words."""
        ids = ", ".join(self.short_sequences[:5]) + (", ..." if len(self.short_sequences) > 5 else "")
        return (f"{len(self.short_sequences)} sequence(s) too short for {self.history} history and "
                f"{self.horizon} future steps at {self.step_dt} s" + (f" ({ids})" if ids else ""))

    def _missing_text(self, first: int = 3) -> str:
        """"; missing files (n): the first few", or "" when none is missing."""
        if not self.missing_files:
            return ""
        more = ", ..." if len(self.missing_files) > first else ""
        return f"; missing files ({len(self.missing_files)}): {', '.join(self.missing_files[:first])}{more}"

    def summary(self) -> str:
        """One line: samples, skipped frames, missing infrastructure/maps and the first missing files."""
        short = f"; {self._span_text()} (skipped)" if self.short_sequences else ""
        return (f"SPDDataset({self.root}, split={self.split!r}): {len(self.specs)} samples; skipped "
                f"{self.skipped}; without infra partner {self.missing_infra}; without map "
                f"{self.missing_map}; partial infra history {self.partial_infra_history}{short}"
                f"{self._missing_text()}")

    def __len__(self) -> int:
        return len(self.specs)

    # --- indexing (metadata only)
    def _times(self, side: str, frames: list[str]) -> np.ndarray:
        return np.array([self.layout.timestamp(side, f) for f in frames])

    def _missing(self, entry: str, error: Exception) -> None:
        """A needed file is missing: raise ``error`` in strict mode, else keep ``entry`` for the summary."""
        if self.strict:
            raise error
        self.missing_files.append(entry)

    def _has_files(self, side: str, frame: str, keys: tuple) -> bool:
        """Do the files that a frame's data_info record names under ``keys`` exist? (memoized)

        A frame absent from data_info has no files (a missing partner, not a missing file).
        """
        rec = (self.layout.vehicle if side == "vehicle" else self.layout.infra).get(frame)
        if rec is None:
            return False
        for key in keys:
            if (side, frame, key) in self._file_ok:
                continue
            path = self.root / SIDE_DIRS[side] / str(rec.get(key, ""))
            self._file_ok[side, frame, key] = ok = key in rec and path.is_file()
            info = self.root / DATA_INFO[side]
            if key not in rec:
                text = f"{info}: {side} frame {frame} lacks key '{key}'"
                self._missing(text, ValueError(text))
            elif not ok:
                self._missing(str(path), FileNotFoundError(
                    f"{path} does not exist (key '{key}' of {side} frame {frame} in {info})"))
        return all(self._file_ok[side, frame, key] for key in keys)

    def _has_labels(self, frames: list) -> None:
        """Name the cooperative label files of ``frames`` that are missing (memoized)."""
        for frame in dict.fromkeys(frames):
            if ("cooperative", frame, "label") not in self._file_ok:
                path = self.root / "cooperative" / "label" / f"{frame}.json"
                self._file_ok["cooperative", frame, "label"] = ok = path.is_file()
                if not ok:
                    self._missing(str(path), FileNotFoundError(
                        f"{path} does not exist (the cooperative labels of vehicle frame {frame})"))

    def _index(self) -> list[SampleSpec]:
        seqs = self.layout.sequences()
        infra_seqs = {s: (f, self._times("infrastructure", f))
                      for s, f in self.layout.infra_sequences().items()}
        specs = []
        for seq in self.layout.split_sequences(self.split):
            frames = seqs[seq]
            times = self._times("vehicle", frames)
            too_short = self.skipped["history"] + self.skipped["future"]
            for frame, t0 in zip(frames, times):
                spec = self._spec(seq, frame, t0, frames, times, infra_seqs)
                if spec is not None:
                    specs.append(spec)
            if self.skipped["history"] + self.skipped["future"] - too_short == len(frames):
                self.short_sequences.append(seq)  # no frame has both H history and T future steps
        return specs

    def _spec(self, seq, frame, t0, frames, times, infra_seqs) -> SampleSpec | None:
        dt = self.step_dt
        past = [nearest_frame(times, frames, t0 - k * dt) for k in range(max(self.history, 3) - 1, -1, -1)]
        future = [nearest_frame(times, frames, t0 + k * dt) for k in range(1, self.horizon + 1)]
        if None in past:
            self.skipped["history"] += 1
            return None
        if None in future:
            self.skipped["future"] += 1
            return None
        history = past[-self.history:]
        if not self._vehicle_files_ok(frame, history, past + future + [frames[-1]]):
            self.skipped["missing_files"] += 1
            return None
        self._has_labels([frame, past[-2]] + future)
        infra, offset, infra_history = self._infra_spec(frame, infra_seqs)
        map_name = self._map_name(frame, infra)
        self.missing_map += map_name == ""
        return SampleSpec(seq, frame, history, past[-3:], future, frames[-1], infra, offset,
                          infra_history, map_name)

    def _vehicle_files_ok(self, frame: str, history: list, posed: list) -> bool:
        """Current image, history point clouds and the pose files of every frame used exist."""
        pose = ("calib_lidar_to_novatel_path", "calib_novatel_to_world_path")
        return (self._has_files("vehicle", frame, ("image_path",))
                and all(self._has_files("vehicle", f, ("pointcloud_path",)) for f in history)
                and all(self._has_files("vehicle", f, pose) for f in dict.fromkeys(posed)))

    def _infra_spec(self, frame, infra_seqs):
        """(infra frame or None, offset, H infra history frames) of a vehicle frame."""
        none = (None, (0.0, 0.0), [None] * self.history)
        pair = self.layout.pairs.get(frame)
        needed = ("pointcloud_path", "image_path", "calib_virtuallidar_to_world_path")
        if pair is None or not self._has_files("infrastructure", pair.infrastructure_frame, needed) \
                or pair.infrastructure_sequence not in infra_seqs:
            self.missing_infra += 1
            return none
        frames, times = infra_seqs[pair.infrastructure_sequence]
        t_inf = self.layout.timestamp("infrastructure", pair.infrastructure_frame)
        hist = [nearest_frame(times, frames, t_inf - k * self.step_dt, INFRA_MATCH_TOL)
                for k in range(self.history - 1, -1, -1)]
        hist = [f if f is not None and self._has_files("infrastructure", f, (needed[0], needed[2])) else None
                for f in hist]
        hist[-1] = pair.infrastructure_frame
        self.partial_infra_history += None in hist
        return pair.infrastructure_frame, tuple(pair.offset), hist

    def _map_name(self, frame, infra) -> str:
        """The vehicle frame's intersection map (else its infra partner's), "" if no file."""
        names = [self.layout.intersection("vehicle", frame)]
        if infra is not None:
            names.append(self.layout.intersection("infrastructure", infra))
        for name in names:
            if name and (self.root / "maps" / f"{name}.json").is_file():
                return name
        return ""

    # --- geometry helpers
    def to_ego(self, spec: SampleSpec, frame: str) -> Transform3D:
        """Vehicle-LiDAR frame ``frame`` -> the current ego frame of ``spec``."""
        world_to_ego = self.layout.vehicle_lidar_to_world(spec.frame).inverse()
        return world_to_ego @ self.layout.vehicle_lidar_to_world(frame)

    def points(self, side: str, frame: str) -> np.ndarray:
        """(N, 4) point cloud of a frame, from a small least-recently-used memory."""
        key = (side, frame)
        if key in self._clouds:
            self._clouds.move_to_end(key)
            return self._clouds[key]
        pts = self._clouds[key] = self.layout.points(side, frame)
        if len(self._clouds) > self._clouds_max:
            self._clouds.popitem(last=False)
        return pts

    def _bev(self, points: np.ndarray, to_ego: Transform3D) -> torch.Tensor:
        return torch.from_numpy(points_to_bev(transform_points(to_ego, points), self.grid))  # (3, X, Y)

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
        """img_inf, bev_inf, pair_geometry (eq:pair_geometry) and infra_valid; zeros without infra."""
        H, S, (X, Y) = self.history, self.img_size, self.grid.shape
        if spec.infra is None:
            return {"img_inf": torch.zeros(3, S, S), "bev_inf": torch.zeros(H, 3, X, Y),
                    "pair_geometry": torch.zeros(6), "infra_valid": torch.tensor(False)}
        lay = self.layout
        bev = torch.zeros(H, 3, X, Y)
        for k, f in enumerate(spec.infra_history):
            if f is not None:
                bev[k] = self._bev(self.points("infrastructure", f),
                                   lay.infra_to_vehicle(f, spec.frame, spec.offset))
        dt = lay.timestamp("infrastructure", spec.infra) - lay.timestamp("vehicle", spec.frame)
        g = pose_pair_geometry(lay.infra_to_vehicle(spec.infra, spec.frame, spec.offset), dt, self.tau_c)
        return {"img_inf": image_tensor(lay.image("infrastructure", spec.infra), S), "bev_inf": bev,
                "pair_geometry": torch.from_numpy(g), "infra_valid": torch.tensor(True)}

    def _drivable(self, spec: SampleSpec) -> np.ndarray:
        if not spec.map_name:
            return np.zeros(self.grid.shape, dtype=np.float32)
        world_to_ego = self.layout.vehicle_lidar_to_world(spec.frame).inverse()
        return drivable_raster(self.layout.map(spec.map_name), world_to_ego, self.grid)

    # --- targets
    def step_labels(self, spec: SampleSpec, frame: str) -> StepLabels | None:
        """Dynamic cooperative labels of ``frame`` in the current ego frame, ego dropped (None: no file)."""
        if not (self.root / "cooperative" / "label" / f"{frame}.json").is_file():
            return None
        to_ego = self.to_ego(spec, frame)
        raw = [b for b in self.layout.labels("cooperative", frame) if b.type in DYNAMIC_CLASSES]
        boxes, ego = boxes_to_ego(raw, to_ego), ego_box(to_ego)
        is_ego = points_in_boxes_2d(boxes[:, 0], boxes[:, 1], *ego.T)[:, 0] if len(raw) else np.zeros(0, bool)
        keep = np.flatnonzero(~is_ego)
        return StepLabels(boxes[keep], [str(raw[k].track_id) for k in keep], [raw[k].type for k in keep], ego)

    def _occupancy(self, lab: StepLabels | None) -> tuple[np.ndarray, np.ndarray]:
        """(occupancy (X, Y) float32, ego footprint (X, Y) bool) of one step."""
        if lab is None:
            return np.zeros(self.grid.shape, np.float32), np.zeros(self.grid.shape, bool)
        foot = box_id_raster(lab.ego, self.grid) >= 0
        occ = rasterize_boxes(lab.boxes, self.grid)
        occ[foot] = 0.0
        return occ, foot

    def _flow(self, prev: StepLabels | None, now: StepLabels | None, foot: np.ndarray):
        """Flow target (2, X, Y) and mask (X, Y) between two steps matched by track id."""
        X, Y = self.grid.shape
        if prev is None or now is None:
            return np.zeros((2, X, Y), np.float32), np.zeros((X, Y), bool)
        index = {}
        for k, t in enumerate(prev.tracks):
            if t not in _NO_TRACK:
                index.setdefault(t, k)                                     # first of duplicates
        matched = [index.get(t, -1) if t not in _NO_TRACK else -1 for t in now.tracks]
        flow, valid = flow_targets(prev.boxes, now.boxes, matched, self.grid)
        valid &= ~foot
        flow[:, ~valid] = 0.0
        return flow, valid

    def build_targets(self, spec: SampleSpec) -> dict:
        """traj, occupancy, flow and actor targets of one sample (ego frame, metres).

        Returns:
            traj (T, 2), traj_valid (T,) bool, occ_present (X, Y), occ (T, X, Y), world_valid
            (T,) bool, flow (T, 2, X, Y), flow_valid (T, X, Y) bool, agents (T, N, 5),
            agents_valid (T, N) bool, agents_present (M, 7), agents_present_valid (M,) bool,
            agents_univ2x (T + 1, N', 5) and agents_univ2x_valid (T + 1, N') bool: the boxes of
            UNIV2X_CLASSES at steps 0 (present) .. T, one slot per track, gaps not filled;
            occ_ego_seen, occ_roadside_only (T, X, Y) bool and roadside_critical () bool
            (:meth:`_visibility_targets`).
        """
        steps = [spec.frame] + spec.future
        labels = [self.step_labels(spec, f) for f in steps]
        occs, feet = zip(*(self._occupancy(lab) for lab in labels))
        flows = [self._flow(labels[k - 1], labels[k], feet[k]) for k in range(1, len(steps))]
        traj = np.array([self.to_ego(spec, f).t[:2] for f in spec.future])  # (T, 2)
        out = {"traj": torch.tensor(traj, dtype=torch.float32),
               "traj_valid": torch.ones(self.horizon, dtype=torch.bool),
               "occ_present": torch.from_numpy(occs[0]),
               "occ": torch.from_numpy(np.stack(occs[1:])),
               "world_valid": torch.tensor([lab is not None for lab in labels[1:]]),
               "flow": torch.from_numpy(np.stack([f for f, _ in flows])),
               "flow_valid": torch.from_numpy(np.stack([v for _, v in flows]))}
        out.update(self._agents(labels[1:]))
        out.update(self._agents_present(spec, labels[0]))
        univ2x = self._agents(labels, UNIV2X_CLASSES)
        out.update(agents_univ2x=univ2x["agents"], agents_univ2x_valid=univ2x["agents_valid"])
        out.update(self._visibility_targets(spec, labels, traj))
        return out

    def _visibility_targets(self, spec: SampleSpec, labels: list, traj: np.ndarray) -> dict:
        """Future occupancy split by who sees each actor now, and the roadside-critical flag.

        An actor is seen by a LiDAR when its current cloud has returns in the actor's box
        (:func:`~v2xwam_lite.data.visibility.seen_by`). Tracked actors of the present step are
        matched to the future steps by track id (first of duplicates).

        Returns:
            occ_ego_seen (T, X, Y) bool: the ``occ`` cells (same box rasters, ego footprint
            excluded) of actors the ego sees now; occ_roadside_only (T, X, Y) bool: those of actors
            only the roadside unit sees now; roadside_critical () bool: an actor the ego does not
            see now comes within ``CRITICAL_RADIUS`` of the true ego path (present, then ``traj``).
        """
        T, (X, Y), now = self.horizon, self.grid.shape, labels[0]
        out = {"occ_ego_seen": torch.zeros(T, X, Y, dtype=torch.bool),
               "occ_roadside_only": torch.zeros(T, X, Y, dtype=torch.bool),
               "roadside_critical": torch.tensor(False)}
        if now is None:
            return out
        ego_pts, rsu_pts = clouds_in_ego(self, spec)
        ground = ground_height(ego_pts)
        ego_seen, rsu_seen = (seen_by(p, now.boxes, ground) for p in (ego_pts, rsu_pts))
        first = {}
        for k, t in enumerate(now.tracks):
            if t not in _NO_TRACK:
                first.setdefault(t, k)
        seen = {t for t, k in first.items() if ego_seen[k]}
        rsu_only = {t for t, k in first.items() if rsu_seen[k] and not ego_seen[k]}
        for tau, lab in enumerate(labels[1:]):
            if lab is not None:
                ids = box_id_raster(lab.boxes, self.grid)
                ids[box_id_raster(lab.ego, self.grid) >= 0] = -1               # ego footprint excluded
                out["occ_ego_seen"][tau] = torch.from_numpy(actor_cells(ids, lab.tracks, seen))
                out["occ_roadside_only"][tau] = torch.from_numpy(actor_cells(ids, lab.tracks, rsu_only))
        tracks = list(first)
        centres, valid = np.zeros((len(labels), len(tracks), 2)), np.zeros((len(labels), len(tracks)), bool)
        for s, lab in enumerate(labels):
            where = {} if lab is None else {t: k for k, t in reversed(list(enumerate(lab.tracks)))}
            for n, t in enumerate(tracks):
                if t in where:                                                 # first of duplicates
                    centres[s, n], valid[s, n] = lab.boxes[where[t], :2], True
        hidden = np.array([t not in seen for t in tracks], dtype=bool)
        path = np.concatenate([np.zeros((1, 2)), traj])                        # (T + 1, 2)
        out["roadside_critical"] = torch.tensor(hidden_actor_near_path(centres, valid, hidden, path))
        return out

    def _agents(self, labels: list, classes: tuple = VEHICLE_CLASSES) -> dict:
        """Boxes of ``classes`` at each of S steps (S, N, 5), one slot per track, and their mask (S, N)."""
        slots: dict[str, int] = {}
        rows = []
        for tau, lab in enumerate(labels):
            for k in range(len(lab.tracks) if lab is not None else 0):
                if lab.types[k] in classes:
                    key = lab.tracks[k] if lab.tracks[k] not in _NO_TRACK else f"untracked/{tau}/{k}"
                    rows.append((tau, slots.setdefault(key, len(slots)), lab.boxes[k]))
        agents = torch.zeros(len(labels), len(slots), 5)
        valid = torch.zeros(len(labels), len(slots), dtype=torch.bool)
        for tau, n, box in rows:
            if not valid[tau, n]:                                          # first of duplicates
                agents[tau, n], valid[tau, n] = torch.from_numpy(box).float(), True
        return {"agents": agents, "agents_valid": valid}

    def _agents_present(self, spec: SampleSpec, now: StepLabels | None) -> dict:
        """Present vehicle-class actors (M, 7) x, y, l, w, yaw, vx, vy; velocity from step t - dt."""
        if now is None:
            return {"agents_present": torch.zeros(0, 7),
                    "agents_present_valid": torch.zeros(0, dtype=torch.bool)}
        prev_frame = spec.state[-2]
        prev = self.step_labels(spec, prev_frame)
        dt = self.layout.timestamp("vehicle", spec.frame) - self.layout.timestamp("vehicle", prev_frame)
        before = {}
        for k, t in enumerate(prev.tracks if prev is not None else []):
            if t not in _NO_TRACK:
                before.setdefault(t, prev.boxes[k, :2])
        rows = []
        for k in range(len(now.tracks)):
            if now.types[k] in VEHICLE_CLASSES:
                p0 = before.get(now.tracks[k]) if now.tracks[k] not in _NO_TRACK else None
                vel = (now.boxes[k, :2] - p0) / dt if p0 is not None and dt > 0 else np.zeros(2)
                rows.append(np.concatenate([now.boxes[k], vel]))
        arr = np.array(rows, dtype=np.float32).reshape(-1, 7)
        return {"agents_present": torch.from_numpy(arr),
                "agents_present_valid": torch.ones(len(arr), dtype=torch.bool)}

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
        sample = self._load_cached(index)
        if sample is None:
            sample = self.build(index)
            self._save_cached(index, sample)
        return sample

    # --- cache
    def config_hash(self) -> str:
        """Hash of everything that shapes a sample: grid, H, T, step, image size, tau_c, root."""
        cfg = {"grid": self.grid_cfg.to_dict(), "history": self.history, "horizon": self.horizon,
               "step_dt": self.step_dt, "img_size": self.img_size, "tau_c": self.tau_c,
               "match_tol": [MATCH_TOL, INFRA_MATCH_TOL], "root": str(self.root.resolve()),
               "version": CACHE_VERSION}
        return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()[:16]

    def cache_path(self, index: int) -> Path:
        """cache_dir / {sequence}_{vehicle frame}_{config hash}.pt."""
        spec = self.specs[index]
        return self.cache_dir / f"{spec.sequence}_{spec.frame}_{self.config_hash()}.pt"

    def _load_cached(self, index: int) -> dict | None:
        """The cached sample, or None when absent, unreadable, stale or for another frame."""
        path = self.cache_path(index)
        if not path.is_file():
            return None
        try:
            entry = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:   # any unreadable file (truncated zip, garbage bytes) is simply rebuilt
            return None
        spec = self.specs[index]
        ok = (isinstance(entry, dict) and entry.get("version") == CACHE_VERSION
              and entry.get("config_hash") == self.config_hash()
              and entry.get("key") == [spec.sequence, spec.frame] and isinstance(entry.get("sample"), dict))
        return entry["sample"] if ok else None

    def _save_cached(self, index: int, sample: dict) -> None:
        """Write atomically: a temporary file in cache_dir, then rename over the entry."""
        spec, path = self.specs[index], self.cache_path(index)
        path.parent.mkdir(parents=True, exist_ok=True)
        entry = {"version": CACHE_VERSION, "config_hash": self.config_hash(),
                 "key": [spec.sequence, spec.frame], "sample": sample}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(entry, f)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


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
