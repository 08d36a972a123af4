"""Cooperative faults: the model under a late, misplaced, corrupted, thinned or missing roadside message.

A :class:`Fault` is a kind, a magnitude and a seed. :func:`evaluate_faults` scores a checkpoint
with the metrics of :mod:`v2xwam_lite.metrics` (L2, collision, occupied IoU, flow EPE) on the
clean split, with the message dropped (ego-only) and under every fault, and reports each
against both; :func:`plot_fault_curves` draws L2 and IoU against delay and calibration error.

How each fault is realised (decisions; the paper names the concerns, not the protocol):

* ``drop``: no roadside message arrives. The sample is exactly the one the builder makes for
  a vehicle frame without an infrastructure partner (zero roadside inputs, ``infra_valid``
  False), so this row IS the ego-only level.
* ``delay`` d seconds: the message was captured d seconds before the recorded roadside sweep.
  A 2 Hz keyframe folder holds no sweep 0.1 or 0.3 s older, so staleness is realised at the
  point level in every roadside frame used (current and history): points inside a labelled
  actor's box move by -v d, v from the actor's roadside labels in the neighbouring roadside
  frame matched by track id (:func:`stale_points`); everything else (ground, buildings, parked
  actors) stays. The roadside LiDAR is fixed, so consecutive virtual-LiDAR frames share one
  coordinate frame and v is taken there, free of per-frame calibration error. The timestamp
  gap of g_t becomes dt - d (dt = t_inf - t_veh) and kappa_t follows eq:temporal_confidence.
  The roadside image is kept (a camera frame cannot be moved back in time); the warp neither
  re-creates the occlusion nor hides the ground an actor covered d seconds earlier.
* ``delay_hidden`` d seconds: the same stale content, but the timestamps claim it is fresh
  (a receiver whose clock is off by d), so dt and kappa_t keep their clean values. The gap
  between ``delay`` and ``delay_hidden`` is what kappa_t's attenuation buys.
* ``calib_m`` m metres / ``calib_deg`` degrees: the ego believes a wrong infra -> ego
  transform. Translation: the believed transform adds m metres in a seeded random horizontal
  direction of the ego frame. Rotation: a seeded random sign of a yaw error about the
  roadside LiDAR's own vertical axis (an extrinsic error of the pole). Roadside points of
  every frame are placed with the believed transform and g_t is built from it.
* ``corrupt`` fraction p: in each received message exactly round(p C_m H_m W_m) int8 cells,
  chosen at random, are replaced by a code drawn uniformly from the 254 other legal codes of
  [-127, 127] (:func:`corrupt_codes`); the float32 scales arrive intact (a flipped exponent
  bit in a scale would mean a message no receiver would accept).
* ``points_half`` fraction p (0.5): a seeded random p of the CURRENT roadside sweep's points
  are lost; the history sweeps were received earlier, intact.

Randomness is drawn per sample from the fault's seed and the sample's sequence and frame ids,
so a fault realises the same way whatever the batch order. A faulted dataset never reads or
writes the sample cache.
"""
from __future__ import annotations

import dataclasses
import math
import time
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..config import OCC_THRESHOLD
from ..data.samples import _NO_TRACK, INFRA_MATCH_TOL, SPDDataset, collate, nearest_frame
from ..data.spd_read import SIDE_DIRS
from ..evaluate import model_from_checkpoint, split_loader
from ..geometry import Transform3D, points_in_boxes_2d
from ..metrics import MetricAccumulator
from ..report import table_markdown, write_report_files
from ..runtime import move_batch, resolve_device
from ..viz import fault_curves_figure

FAULT_UNITS = {"none": "", "drop": "", "delay": "s", "delay_hidden": "s", "calib_m": "m", "calib_deg": "deg",
               "corrupt": "of cells", "points_half": "of points"}
STALE_KINDS = ("delay", "delay_hidden")
# not given in the paper; chosen because surface returns carry a few cm of range noise and may fall
# just outside a tight label box: 0.2 m around the box footprint and above its top still moves them.
BOX_MARGIN = 0.2
# not given in the paper; chosen because ground returns under a box lie at its bottom face (+- noise):
# points lower than 0.1 m above the bottom are ground and stay where they are.
GROUND_CLEARANCE = 0.1
METRIC_KEYS = tuple(f"{m}_{h}" for m in ("l2", "collision", "iou", "epe") for h in ("1s", "2s", "3s", "avg"))


# --------------------------------------------------------------------------- fault description
@dataclass(frozen=True)
class Fault:
    """One cooperative fault.

    Args:
        kind: one of ``FAULT_UNITS`` (see the module docstring).
        magnitude: seconds (delay kinds), metres (calib_m), degrees (calib_deg), fraction of
            cells (corrupt) or of points (points_half); ignored for none and drop.
        seed: seed of the fault's random choices.
    """

    kind: str
    magnitude: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.kind not in FAULT_UNITS:
            raise ValueError(f"Fault kind {self.kind!r} unknown; choose one of {sorted(FAULT_UNITS)}")
        if not math.isfinite(self.magnitude) or self.magnitude < 0:
            raise ValueError(f"Fault {self.kind!r}: magnitude must be finite and >= 0, got {self.magnitude}")
        if self.kind in ("corrupt", "points_half") and self.magnitude > 1:
            raise ValueError(f"Fault {self.kind!r}: magnitude is a fraction in [0, 1], got {self.magnitude}")

    @property
    def name(self) -> str:
        """Row label, e.g. ``"delay 0.3 s"``, ``"corrupt 5% of cells"``."""
        if self.kind == "none":
            return "clean"
        if self.kind == "drop":
            return "ego-only (message dropped)"
        unit = FAULT_UNITS[self.kind]
        if unit.startswith("of"):
            return f"{self.kind} {100 * self.magnitude:g}% {unit}"
        return f"{self.kind} {self.magnitude:g} {unit}"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def default_faults(seed: int = 0) -> list[Fault]:
    """The default suite: drop; delay and hidden delay 0.1/0.3/0.5/1.0 s; calibration 0.5/1/2 m and
    2/5 deg; 1/5/20 % corrupted cells; half the current roadside points lost."""
    out = [Fault("drop", 0.0, seed)]
    out += [Fault(k, d, seed) for k in STALE_KINDS for d in (0.1, 0.3, 0.5, 1.0)]
    out += [Fault("calib_m", m, seed) for m in (0.5, 1.0, 2.0)]
    out += [Fault("calib_deg", a, seed) for a in (2.0, 5.0)]
    out += [Fault("corrupt", p, seed) for p in (0.01, 0.05, 0.2)]
    return out + [Fault("points_half", 0.5, seed)]


def fault_rng(fault: Fault, *keys: str) -> np.random.Generator:
    """Generator seeded by the fault (kind, seed) and string keys (sequence, frame): order-free."""
    words = [zlib.crc32(k.encode()) for k in (fault.kind,) + keys]
    return np.random.default_rng([fault.seed, *words])


# --------------------------------------------------------------------------- point-level faults
def stale_points(points: np.ndarray, boxes: np.ndarray, velocity: np.ndarray, delay: float,
                 margin: float = BOX_MARGIN, clearance: float = GROUND_CLEARANCE) -> np.ndarray:
    """The cloud as it was ``delay`` seconds earlier: points in each actor's box move by -v d.

    Args:
        points: (N, >=3) LiDAR points, metres, in the frame of ``boxes``.
        boxes: (M, 7) x, y, z (centre), length, width, height, yaw of the labelled actors.
        velocity: (M, 2) their horizontal velocity, m/s, same frame.
        delay: d, seconds.
    Returns:
        (N, C) new array; a point inside several boxes follows the first.
    """
    out = np.array(points, copy=True)
    if len(boxes) == 0 or len(out) == 0 or delay == 0:
        return out
    b = np.asarray(boxes, dtype=np.float64)
    inside = points_in_boxes_2d(out[:, 0].astype(np.float64), out[:, 1].astype(np.float64), b[:, 0], b[:, 1],
                                b[:, 3] + 2 * margin, b[:, 4] + 2 * margin, b[:, 6])  # (N, M)
    z = out[:, 2:3].astype(np.float64)  # (N, 1)
    inside &= (z >= b[:, 2] - b[:, 5] / 2 + clearance) & (z <= b[:, 2] + b[:, 5] / 2 + margin)
    hit = inside.any(axis=1)  # (N,)
    owner = inside.argmax(axis=1)[hit]  # (K,) first box of each moved point
    out[hit, :2] -= (np.asarray(velocity, dtype=np.float64)[owner] * delay).astype(out.dtype)
    return out


def thin_points(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Drop floor(fraction N) random points of a (N, C) cloud; the kept rows keep their order."""
    n = len(points)
    drop = int(math.floor(fraction * n))
    keep = np.sort(rng.permutation(n)[drop:])  # (n - drop,)
    return points[keep]


def calibration_error(fault: Fault, rng: np.random.Generator) -> Transform3D:
    """The error E of a believed transform: a horizontal shift (calib_m) or a yaw (calib_deg).

    calib_m: E translates by ``magnitude`` metres along a uniform random direction and is
    applied on the left (ego frame). calib_deg: E rotates by +-``magnitude`` degrees about z
    and is applied on the right (roadside LiDAR frame). Other kinds: identity.
    """
    if fault.kind == "calib_m":
        phi = rng.uniform(0.0, 2.0 * math.pi)
        return Transform3D.from_pose2d(fault.magnitude * math.cos(phi), fault.magnitude * math.sin(phi), 0.0)
    if fault.kind == "calib_deg":
        return Transform3D.from_pose2d(0.0, 0.0,
                                       float(rng.choice([-1.0, 1.0])) * math.radians(fault.magnitude))
    return Transform3D.identity()


# --------------------------------------------------------------------------- message faults
def corrupt_codes(q: torch.Tensor, fraction: float, generator: torch.Generator,
                  q_max: int = 127) -> torch.Tensor:
    """Replace exactly round(fraction C H W) random cells of each message by another legal code.

    Args:
        q: (B, C, H, W) int8 codes in [-q_max, q_max].
        fraction: share of each message's cells to corrupt.
        generator: torch.Generator (its device draws the random numbers).
    Returns:
        (B, C, H, W) int8; each chosen cell holds a code uniform over the 2 q_max other codes.
    """
    b = q.shape[0]
    flat = q.reshape(b, -1)  # (B, N)
    k = int(round(fraction * flat.shape[1]))
    if k == 0:
        return q.clone()
    dev = generator.device
    score = torch.rand(b, flat.shape[1], generator=generator, device=dev)  # (B, N)
    idx = score.topk(k, dim=1).indices.to(q.device)  # (B, k) distinct cells
    shift = torch.randint(1, 2 * q_max + 1, (b, k), generator=generator, device=dev).to(q.device)  # (B, k)
    new = torch.remainder(flat.gather(1, idx).long() + q_max + shift, 2 * q_max + 1) - q_max  # (B, k)
    return flat.clone().scatter_(1, idx, new.to(q.dtype)).reshape(q.shape)


class CodeCorruption:
    """Payload fault for ``V2XChannel.payload_fault``: (q, scales) -> (corrupted q, scales)."""

    def __init__(self, fraction: float, seed: int = 0, q_max: int = 127):
        self.fraction, self.seed, self.q_max = fraction, seed, q_max
        self._generator = None

    def __call__(self, q: torch.Tensor, scales: torch.Tensor):
        if self._generator is None or self._generator.device != q.device:
            self._generator = torch.Generator(device=q.device).manual_seed(self.seed)
        return corrupt_codes(q, self.fraction, self._generator, self.q_max), scales


@contextmanager
def channel_fault(model, payload_fault):
    """Within the block the model's V2X channel delivers ``payload_fault(q, scales)`` (None: clean)."""
    if payload_fault is None:
        yield model
        return
    channel = getattr(model.scene, "channel", None)
    if channel is None or model.cfg.dense_fusion:
        raise ValueError("a message fault needs a model with use_infra=True and the INT8 message "
                         "(dense_fusion=False)")
    before, channel.payload_fault = channel.payload_fault, payload_fault
    try:
        yield model
    finally:
        channel.payload_fault = before


# --------------------------------------------------------------------------- faulted dataset
class FaultyDataset(SPDDataset):
    """An :class:`~v2xwam_lite.data.samples.SPDDataset` whose roadside input carries a fault.

    Only the roadside inputs (img_inf, bev_inf, pair_geometry, infra_valid) change; vehicle
    inputs and every target are the clean ones. Message faults (corrupt) leave the data clean.
    Never uses the sample cache. Build one directly (the SPDDataset arguments, ``cache_dir``
    excepted) or from an indexed dataset with :meth:`from_dataset`.

    Attributes:
        fault: the Fault. unmatched_tracks: actors of a stale frame without a velocity (held).
    """

    def __init__(self, root, fault: Fault, **kwargs):
        kwargs.pop("cache_dir", None)
        super().__init__(root, cache_dir=None, **kwargs)
        self._set_fault(fault)

    @classmethod
    def from_dataset(cls, dataset: SPDDataset, fault: Fault) -> "FaultyDataset":
        """The same samples as ``dataset`` (shared layout and index, no re-indexing), faulted."""
        out = dataset.derived(cls)
        out.cache_dir = None
        out._set_fault(fault)
        return out

    def _set_fault(self, fault: Fault) -> None:
        self.fault = fault
        self._labels: dict = {}
        self._motion: dict = {}
        self.unmatched_tracks = 0
        self._infra_seq = {}  # infra frame -> (its sequence's frames, their timestamps in s)
        for frames in self.layout.infra_sequences().values():
            times = np.array([self.layout.timestamp("infrastructure", g) for g in frames])
            self._infra_seq.update({f: (frames, times) for f in frames})

    # --- the faulted pieces of the roadside input (the dataset's roadside hooks)
    def infra_frame(self, spec) -> str | None:
        """The received roadside frame: none under ``drop``, else the sample's partner."""
        return None if self.fault.kind == "drop" else spec.infra

    def believed_infra_to_ego(self, spec, frame: str) -> Transform3D:
        """Infra LiDAR of ``frame`` -> current ego frame as the ego believes it (true unless calib_*)."""
        true = self.layout.infra_to_vehicle(frame, spec.frame, spec.offset)
        error = calibration_error(self.fault, fault_rng(self.fault, spec.sequence, spec.frame))
        return error @ true if self.fault.kind == "calib_m" else true @ error

    def infra_points(self, spec, frame: str) -> np.ndarray:
        """(N, 4) roadside points of ``frame`` as received, in its infra LiDAR frame."""
        pts = self.points("infrastructure", frame)
        f = self.fault
        if f.kind in STALE_KINDS and f.magnitude > 0:
            pts = stale_points(pts, *self.actor_motion(frame), f.magnitude)
        if f.kind == "points_half" and frame == spec.infra:
            pts = thin_points(pts, f.magnitude, fault_rng(f, spec.sequence, spec.frame, frame))
        return pts

    def time_gap(self, spec) -> float:
        """dt of g_t: t_inf - t_veh, minus d for a (flagged) delay."""
        dt = (self.layout.timestamp("infrastructure", spec.infra)
              - self.layout.timestamp("vehicle", spec.frame))
        return dt - self.fault.magnitude if self.fault.kind == "delay" else dt

    # --- actor motion seen from the roadside
    def _boxes(self, frame: str) -> tuple[np.ndarray, list]:
        """(M, 7) x, y, z, l, w, h, yaw roadside label boxes of a frame and their track ids.

        No boxes (M = 0) when the frame has no label file.
        """
        if frame not in self._labels:
            rec = self.layout.infra.get(frame, {})
            path = self.root / SIDE_DIRS["infrastructure"] / str(rec.get("label_lidar_std_path", ""))
            raw = self.layout.labels("infrastructure", frame) if path.is_file() else []
            boxes = np.array([[b.x, b.y, b.z, b.l, b.w, b.h, b.yaw] for b in raw]).reshape(-1, 7)
            self._labels[frame] = (boxes, [str(b.track_id) for b in raw])
        return self._labels[frame]

    def actor_motion(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Roadside label boxes (M, 7) of ``frame`` and their velocities (M, 2), m/s, same frame.

        v comes from the same track in the previous roadside frame (about ``step_dt`` earlier),
        else in the next; an actor found in neither is held (v = 0, counted in ``unmatched_tracks``).
        """
        if frame in self._motion:
            return self._motion[frame]
        boxes, tracks = self._boxes(frame)
        frames, times = self._infra_seq[frame]
        t = self.layout.timestamp("infrastructure", frame)
        vel = np.zeros((len(boxes), 2))
        found = np.zeros(len(boxes), bool)
        for sign in (-1.0, 1.0):
            other = nearest_frame(times, frames, t + sign * self.step_dt, INFRA_MATCH_TOL)
            if other is None or other == frame:
                continue
            ob, ot = self._boxes(other)
            where = {tid: k for k, tid in reversed(list(enumerate(ot))) if tid not in _NO_TRACK}
            gap = self.layout.timestamp("infrastructure", other) - t
            for k, tid in enumerate(tracks):
                if not found[k] and tid in where:
                    vel[k], found[k] = (ob[where[tid], :2] - boxes[k, :2]) / gap, True
        self.unmatched_tracks += int((~found).sum())
        self._motion[frame] = (boxes, vel)
        return boxes, vel


# --------------------------------------------------------------------------- evaluation
def _finite_rows(out: dict) -> torch.Tensor:
    """(B,) bool: traj, occ and flow of each sample are all finite."""
    return torch.stack([torch.isfinite(out[k]).flatten(1).all(1) for k in ("traj", "occ", "flow")]).all(0)


def _accumulate(stats: dict, out: dict, batch: dict) -> None:
    valid = batch["infra_valid"].bool()
    stats["nonfinite"] += int((~_finite_rows(out)).sum())
    stats["with_message"] += int(valid.sum())
    stats["kappa"] += float(out["kappa"].float()[valid].sum())
    for key in ("reliability", "reliability_total"):
        stats[key] += float(out[key].float().flatten(1).mean(1)[valid].sum())


@torch.no_grad()
def run_fault(model, cfg, dataset: SPDDataset, fault: Fault, *, device=None, batch_size: int = 8,
              max_batches: int | None = None) -> dict:
    """Score ``model`` on ``dataset`` under one fault.

    Returns:
        dict: fault (its dict), name, metrics (MetricAccumulator's flat table), kappa / reliability /
        reliability_total (means over samples that received a message; R_spa and R averaged over
        cells), with_message, nonfinite (samples with a non-finite traj, occ or flow), finite
        (no such sample and every metric finite), unmatched_tracks (stale-frame actors held for
        want of a velocity), samples, seconds.
    """
    device = torch.device(device) if device is not None else next(model.parameters()).device
    faulty = FaultyDataset.from_dataset(dataset, fault)
    loader = DataLoader(faulty, batch_size=batch_size, shuffle=False, collate_fn=collate)
    acc = MetricAccumulator(cfg.report_steps, cfg.step_dt, threshold=OCC_THRESHOLD, hz=cfg.comm_hz)
    stats = dict(kappa=0.0, reliability=0.0, reliability_total=0.0, with_message=0, nonfinite=0)
    link = CodeCorruption(fault.magnitude, fault.seed, cfg.q_max) if fault.kind == "corrupt" else None
    t0 = time.perf_counter()
    with channel_fault(model.eval(), link):
        for i, batch in enumerate(loader):
            if max_batches is not None and i >= max_batches:
                break
            batch = move_batch(batch, device)
            out = model(batch)
            _accumulate(stats, out, batch)
            acc.update(out, batch)
    metrics = acc.compute()
    n = max(stats["with_message"], 1)
    finite = stats["nonfinite"] == 0 and all(math.isfinite(metrics[k]) for k in METRIC_KEYS if k in metrics)
    return {"fault": fault.to_dict(), "name": fault.name, "metrics": metrics, "samples": acc.samples,
            **{k: stats[k] / n for k in ("kappa", "reliability", "reliability_total")},
            "with_message": stats["with_message"], "nonfinite": stats["nonfinite"], "finite": finite,
            "unmatched_tracks": faulty.unmatched_tracks, "seconds": time.perf_counter() - t0}


def _deltas(m: dict, ref: dict) -> dict:
    return {k: m[k] - ref[k] for k in METRIC_KEYS if k in m and k in ref}


def evaluate_model_faults(model, cfg, dataset: SPDDataset, faults=None, *, device=None, batch_size: int = 8,
                          max_batches: int | None = None, seed: int = 0, verbose: bool = False) -> dict:
    """Clean run, ego-only (message dropped) and every fault, each with deltas vs clean and ego-only.

    Args:
        model: a V2XWAM (evaluation weights). cfg: its ModelConfig. dataset: the clean SPDDataset.
        faults: Fault list (default :func:`default_faults`); none/drop rows are always run first.
    Returns:
        dict: rows (list of :func:`run_fault` dicts plus delta_clean, delta_ego: fault minus
        reference for every metric), clean, ego_only (their rows), summary
        (:func:`fault_summary`), samples, table (:func:`fault_table`).
    """
    faults = list(default_faults(seed) if faults is None else faults)
    order = [Fault("none", 0.0, seed), Fault("drop", 0.0, seed)]
    order += [f for f in faults if f.kind not in ("none", "drop")]
    rows = []
    for f in order:
        rows.append(run_fault(model, cfg, dataset, f, device=device, batch_size=batch_size,
                              max_batches=max_batches))
        if verbose:
            r = rows[-1]["metrics"]
            print(f"  {f.name:32s} L2 {r['l2_avg']:.3f} m  IoU {r['iou_avg']:.2f} %")
    clean, ego = rows[0], rows[1]
    for r in rows:
        r["delta_clean"] = _deltas(r["metrics"], clean["metrics"])
        r["delta_ego"] = _deltas(r["metrics"], ego["metrics"])
    result = {"rows": rows, "clean": clean, "ego_only": ego, "samples": clean["samples"]}
    result["summary"] = fault_summary(result)
    result["table"] = fault_table(result)
    return result


def evaluate_faults(ckpt, data_root, split: str = "val", *, faults=None, cfg=None, device=None,
                    batch_size: int = 8, max_batches: int | None = None, out_dir=None, seed: int = 0,
                    verbose: bool = True, split_file=None) -> dict:
    """Fault-injection evaluation of a checkpoint's EMA weights on one split of an SPD folder.

    Args:
        ckpt: checkpoint path (or loaded dict). data_root: SPD-layout folder. split: its split name.
        faults: Fault list (default :func:`default_faults` with ``seed``). cfg: config to build
            instead of the stored one. out_dir: where to write ``faults_tables.json``/``.md`` and
            ``fault_curves.png`` (None: nothing written). split_file: the cooperative split JSON,
            when not inside ``data_root`` (see :func:`v2xwam_lite.evaluate.split_loader`).
    Returns:
        the :func:`evaluate_model_faults` result plus "checkpoint", "data" and, when written, "files".
    """
    dev = resolve_device(device)
    model, cfg = model_from_checkpoint(ckpt, cfg, dev)
    dataset = split_loader(data_root, cfg, split, batch_size, split_file=split_file).dataset
    result = evaluate_model_faults(model, cfg, dataset, faults, device=dev, batch_size=batch_size,
                                   max_batches=max_batches, seed=seed, verbose=verbose)
    result["checkpoint"] = str(ckpt) if not isinstance(ckpt, dict) else "checkpoint"
    result["data"] = f"{Path(data_root).name}, split {split!r}"
    result["table"] = fault_table(result)
    if verbose:
        print(fault_markdown(result))
    if out_dir is not None:
        result["files"] = write_fault_report(result, out_dir)
    return result


# --------------------------------------------------------------------------- report
def fault_summary(result: dict) -> dict:
    """How far the faults push the model past ego-only: the largest excess per metric and the rows.

    Returns:
        dict: clean_vs_ego {l2_avg, collision_avg, iou_avg}: the clean run minus ego-only (where
        the message already helps or hurts); max_excess_over_ego {l2_avg (m), collision_avg (%),
        iou_avg (IoU points %)} -- the
        largest amount any fault is worse than ego-only (0 when none is); worse_than_ego: names of
        the rows worse than ego-only in L2, collision or IoU with those amounts; nonfinite: rows
        with a non-finite output or metric.
    """
    worse, excess = [], {"l2_avg": 0.0, "collision_avg": 0.0, "iou_avg": 0.0}
    for r in result["rows"][2:]:
        d = r["delta_ego"]
        amounts = {"l2_avg": d["l2_avg"], "collision_avg": d["collision_avg"], "iou_avg": -d["iou_avg"]}
        bad = {k: v for k, v in amounts.items() if v > 0}
        for k, v in bad.items():
            excess[k] = max(excess[k], v)
        if bad:
            worse.append({"name": r["name"], **bad})
    d = result["rows"][0]["delta_ego"]
    clean = {"l2_avg": d["l2_avg"], "collision_avg": d["collision_avg"], "iou_avg": d["iou_avg"]}
    return {"clean_vs_ego": clean, "max_excess_over_ego": excess, "worse_than_ego": worse,
            "nonfinite": [r["name"] for r in result["rows"] if not r["finite"]]}


FAULT_COLUMNS = (["Fault"] + [f"L2 {h} (m)" for h in ("1s", "2s", "3s", "Avg")]
                 + [f"Col. {h} (%)" for h in ("1s", "2s", "3s", "Avg")]
                 + [f"IoU {h} (%)" for h in ("1s", "2s", "3s", "Avg")]
                 + ["dL2 vs clean", "dL2 vs ego", "dCol vs clean", "dCol vs ego", "dIoU vs clean",
                    "dIoU vs ego", "kappa", "R_spa", "R"])


def fault_table(result: dict) -> dict:
    """The fault table in :func:`v2xwam_lite.evaluate.table_markdown`'s format (one row per fault)."""
    rows = []
    for r in result["rows"]:
        m, dc, de = r["metrics"], r["delta_clean"], r["delta_ego"]
        vals = [m[f"{p}_{h}"] for p in ("l2", "collision", "iou") for h in ("1s", "2s", "3s", "avg")]
        vals += [d[f"{p}_avg"] for p in ("l2", "collision", "iou") for d in (dc, de)]
        msg = r["with_message"] > 0
        vals += [r[k] if msg else None for k in ("kappa", "reliability", "reliability_total")]
        rows.append({"method": r["name"] + ("" if r["finite"] else " (NON-FINITE)"), "values": vals})
    where = result.get("data", "the evaluated split")
    title = (f"Cooperative faults -- {where} ({result['samples']} samples); deltas are fault minus "
             f"reference (L2, Col.: positive is worse; IoU: negative is worse)")
    return {"title": title, "columns": FAULT_COLUMNS, "groups": [{"name": "Measured here", "rows": rows}]}


def fault_markdown(result: dict) -> str:
    """The table and a summary paragraph (largest excess over ego-only, rows worse than it)."""
    s = result["summary"]
    ex = s["max_excess_over_ego"]
    c = s["clean_vs_ego"]
    lines = [table_markdown(result["table"]),
             f"Clean run minus ego-only: L2 {c['l2_avg']:+.3f} m, collision {c['collision_avg']:+.3f} %, "
             f"IoU {c['iou_avg']:+.2f} points.",
             f"Largest excess over ego-only: L2 {ex['l2_avg']:+.3f} m, collision {ex['collision_avg']:+.3f} "
             f"%, IoU {-ex['iou_avg']:+.2f} points."]
    for w in s["worse_than_ego"]:
        parts = [f"L2 +{w['l2_avg']:.3f} m" if "l2_avg" in w else "", f"Col. +{w['collision_avg']:.3f} %"
                 if "collision_avg" in w else "", f"IoU -{w['iou_avg']:.2f}" if "iou_avg" in w else ""]
        lines.append(f"- worse than ego-only under {w['name']}: {', '.join(p for p in parts if p)}")
    lines.append("Non-finite outputs: " + (", ".join(s["nonfinite"]) if s["nonfinite"] else "none") + ".")
    return "\n".join(lines) + "\n"


def write_fault_report(result: dict, out_dir, stem: str = "faults") -> dict:
    """Write ``{stem}_tables.json``, ``{stem}_tables.md`` and ``fault_curves.png``; returns their paths."""
    payload = {k: result[k] for k in ("rows", "summary", "samples", "table") if k in result}
    payload.update({k: result[k] for k in ("checkpoint", "data") if k in result})
    files = write_report_files(out_dir, f"{stem}_tables", payload, fault_markdown(result))
    png = Path(out_dir) / "fault_curves.png"
    plot_fault_curves(result, png)
    return {**files, "plot": png}


# --------------------------------------------------------------------------- curves
CURVE_KINDS = ("delay", "delay_hidden", "calib_m", "calib_deg")
CURVE_METRICS = ("l2_avg", "iou_avg")


def fault_curve(rows: list, kind: str, key: str) -> tuple[list, list]:
    """(magnitudes, metric values) of one fault kind, sorted by magnitude, the clean run at magnitude 0.

    Args:
        rows: :func:`evaluate_model_faults`'s rows (the clean run first).
    """
    pts = [(0.0, rows[0]["metrics"][key])] + [(r["fault"]["magnitude"], r["metrics"][key])
                                              for r in rows if r["fault"]["kind"] == kind]
    pts.sort()
    return [p[0] for p in pts], [p[1] for p in pts]


def fault_curves(result: dict) -> dict:
    """L2 and occupied IoU (averages) against the magnitude of each delay and calibration fault.

    Returns:
        {"series": {key: {kind: (magnitudes, values)}}, "ego": {key: ego-only value},
        "samples": int} for key in :data:`CURVE_METRICS` and kind in :data:`CURVE_KINDS`.
    """
    rows, ego = result["rows"], result["ego_only"]["metrics"]
    series = {key: {kind: fault_curve(rows, kind, key) for kind in CURVE_KINDS} for key in CURVE_METRICS}
    return {"series": series,
            "ego": {key: ego[key] for key in CURVE_METRICS}, "samples": result["samples"]}


def plot_fault_curves(result: dict, path=None):
    """The figure of :func:`fault_curves` (drawn by :func:`v2xwam_lite.viz.fault_curves`).

    Args:
        result: :func:`evaluate_model_faults`'s result. path: PNG to write (None: not saved).
    Returns:
        the matplotlib Figure (built without pyplot: show it with ``display(fig)``).
    """
    fig = fault_curves_figure(fault_curves(result))
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig
