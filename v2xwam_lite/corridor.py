"""Road-aligned space-time corridor and the muted-message comparison (Sec. 4.5.2, Fig. 5).

The paper isolates what the roadside message adds to future-world prediction: the same trained
model and the same preliminary action, once with the decoded roadside message entering the world
branch and once with it muted there (``V2XWAM.forward(batch, mute_world_message=True)``). It draws
both along a road-aligned slice, built as the paper describes it:

* a straight corridor from the nearest current HD-map lane tangent: the point of a lane centreline
  nearest an anchor (the ego by default), in the current ego frame, and the lane's direction of
  travel there (the order of the centreline points);
* 6 m wide and 40 m each way from that point (both from the paper);
* the native BEV cells whose centres (:class:`~v2xwam_lite.geometry.BEVGrid`) lie inside it,
  binned by signed longitudinal distance ``s`` (positive along the lane's direction);
* colour: the maximum predicted occupancy per bin over the 0.5-3.0 s horizons (steps 1-6 at
  0.5 s), a (steps, bins) space-time image; ground truth: the same binning of the true occupancy
  (a bin is occupied when any of its cells is), drawn as outlines.

Neither predictions nor ground truth select the corridor: :func:`sample_corridor` uses only the map
and the anchor. :func:`rsu_corridor_choices`, which looks for lanes where the roadside unit sees
traffic the ego does not, also reads the CURRENT cooperative labels, never predictions or future
occupancy. A car driving along the corridor at constant speed v draws a straight band whose slope
ds/dt is v.

The sample convenience reads the lanes of the sample's intersection map (``SPDLayout.map``) and
places them in the current ego frame with the same world -> ego transform and function as the
drivable raster (``data.raster``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .config import OCC_THRESHOLD
from .data.raster import _world_to_ego_xy
from .data.samples import DYNAMIC_CLASSES, boxes_to_ego, collate, ego_box
from .geometry import BEVGrid, points_in_boxes_2d

CORRIDOR_WIDTH = 6.0        # metres, Sec. 4.5.2
CORRIDOR_HALF_LENGTH = 40.0  # metres each way from the anchor point, Sec. 4.5.2
HORIZON_S = (0.5, 3.0)      # seconds, the horizons the space-time view covers, Sec. 4.5.2
# Longitudinal bin width, metres: not given in the paper; chosen because it exceeds the grid's
# largest cell pitch (1.17 m along x), so every bin of a corridor at any orientation holds cell
# centres, and a car (about 4.5 m) still spans two to three bins. 80 m / 2 m = 40 bins.
DEFAULT_BIN_M = 2.0
IOU_THRESHOLD = OCC_THRESHOLD  # occupancy threshold of the occupied-IoU metric, Sec. 4.1.2


# --------------------------------------------------------------------------- the corridor
@dataclass(frozen=True)
class Corridor:
    """A straight road-aligned slice in the ego frame.

    Attributes:
        origin: (2,) the tangent point on the lane centreline (the corridor's anchor point), metres.
        tangent: (2,) unit direction of the lane there (direction of travel).
        width: full width, metres. half_length: extent each way from ``origin``, metres.
        lane: index of the chosen lane in the list given to :func:`lane_corridor`.
        lane_id: its id when ids were given ("" otherwise).
        distance: distance from the query anchor to ``origin``, metres.
    """

    origin: np.ndarray
    tangent: np.ndarray
    width: float = CORRIDOR_WIDTH
    half_length: float = CORRIDOR_HALF_LENGTH
    lane: int = 0
    lane_id: str = ""
    distance: float = 0.0

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit vector 90 degrees to the left of the tangent."""
        return np.array([-self.tangent[1], self.tangent[0]])

    def coordinates(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Signed longitudinal s and lateral l (left positive) of ego-frame points, metres."""
        dx, dy = np.asarray(x, np.float64) - self.origin[0], np.asarray(y, np.float64) - self.origin[1]
        return dx * self.tangent[0] + dy * self.tangent[1], dx * self.normal[0] + dy * self.normal[1]

    def contains(self, x, y) -> np.ndarray:
        """Bool mask of points inside: |l| <= width / 2 and -half_length <= s < half_length."""
        s, l = self.coordinates(x, y)
        return (np.abs(l) <= self.width / 2) & (s >= -self.half_length) & (s < self.half_length)

    def n_bins(self, bin_m: float = DEFAULT_BIN_M) -> int:
        """Number of longitudinal bins of width ``bin_m`` over the 2 half_length of the corridor."""
        if bin_m <= 0:
            raise ValueError(f"Corridor: bin_m must be positive, got {bin_m}")
        return int(math.ceil(2 * self.half_length / bin_m - 1e-9))

    def bin_edges(self, bin_m: float = DEFAULT_BIN_M) -> np.ndarray:
        """(n_bins + 1,) signed distances of the bin edges, metres (the last one at +half_length)."""
        edges = -self.half_length + bin_m * np.arange(self.n_bins(bin_m) + 1)
        return np.minimum(edges, self.half_length)

    def bin_centres(self, bin_m: float = DEFAULT_BIN_M) -> np.ndarray:
        """(n_bins,) signed distances of the bin centres, metres."""
        e = self.bin_edges(bin_m)
        return 0.5 * (e[1:] + e[:-1])

    def polygon(self) -> np.ndarray:
        """(4, 2) corners in the ego frame (x, y), counter-clockwise, for drawing."""
        t, n, L, w = self.tangent, self.normal, self.half_length, self.width / 2
        return np.array([self.origin + a * L * t + b * w * n
                         for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def nearest_on_polyline(polyline, point) -> tuple[np.ndarray, np.ndarray, float]:
    """The point of a polyline nearest ``point``, the unit direction of its segment, and the distance.

    Each segment a -> b is projected on: q = a + clip((p - a).(b - a) / |b - a|^2, 0, 1) (b - a).
    Zero-length segments are skipped; ties go to the first segment.

    Args:
        polyline: (N, 2) points in order of travel, metres. point: (2,).
    Returns:
        (q (2,), tangent (2,) unit, distance metres).
    """
    pts = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    a, b = pts[:-1], pts[1:]                                              # (N-1, 2) segment ends
    d = b - a
    length2 = (d ** 2).sum(1)
    keep = length2 > 1e-12
    if not keep.any():
        raise ValueError(f"nearest_on_polyline: the polyline needs two distinct points, got {len(pts)}")
    a, d, length2 = a[keep], d[keep], length2[keep]
    p = np.asarray(point, dtype=np.float64).reshape(2)
    u = np.clip(((p - a) * d).sum(1) / length2, 0.0, 1.0)                  # (M,) position on each segment
    q = a + u[:, None] * d                                                 # (M, 2) foot points
    dist = np.hypot(*(q - p).T)                                            # (M,)
    k = int(np.argmin(dist))
    return q[k], d[k] / math.sqrt(length2[k]), float(dist[k])


def lane_corridor(centerlines_ego, anchor_xy=(0.0, 0.0), width: float = CORRIDOR_WIDTH,
                  half_length: float = CORRIDOR_HALF_LENGTH, lane_ids=None) -> Corridor:
    """The corridor from the lane tangent nearest an anchor (Sec. 4.5.2).

    Args:
        centerlines_ego: list of (N, 2) lane centrelines in the current ego frame, metres, in
            their direction of travel.
        anchor_xy: (2,) query point in the ego frame (the ego is (0, 0)).
        width, half_length: metres (paper: 6 m, 40 m).
        lane_ids: optional ids of the lanes, stored in the corridor.
    Returns:
        Corridor whose origin is the nearest centreline point and tangent the lane direction there.
    """
    lines = list(centerlines_ego)
    if not lines:
        raise ValueError("lane_corridor: no lane centrelines given (the sample has no map lanes)")
    if width <= 0 or half_length <= 0:
        raise ValueError(f"lane_corridor: width and half_length must be positive, got {width}, {half_length}")
    ids = list(lane_ids) if lane_ids is not None else [""] * len(lines)
    if len(ids) != len(lines):
        raise ValueError(f"lane_corridor: {len(ids)} lane ids for {len(lines)} centrelines")
    feet = [nearest_on_polyline(c, anchor_xy) for c in lines]
    k = int(np.argmin([f[2] for f in feet]))
    q, t, dist = feet[k]
    return Corridor(q, t, float(width), float(half_length), k, str(ids[k]), dist)


def corridor_bins(corridor: Corridor, grid: BEVGrid, bin_m: float = DEFAULT_BIN_M) -> np.ndarray:
    """Longitudinal bin of every native BEV cell whose centre lies in the corridor.

    Bin ``k`` covers s in [-half_length + k bin_m, -half_length + (k + 1) bin_m).

    Args:
        corridor: the slice. grid: the BEV grid (cell centres from BEVGrid). bin_m: metres.
    Returns:
        (X, Y) int64 bin index, -1 for cells outside the corridor.
    """
    cx, cy = grid.cell_centers_np()                                        # (X, Y) metres each
    s, _ = corridor.coordinates(cx, cy)
    inside = corridor.contains(cx, cy)
    k = np.floor((s + corridor.half_length) / bin_m).astype(np.int64)
    k = np.clip(k, 0, corridor.n_bins(bin_m) - 1)
    return np.where(inside, k, -1)


def bin_cell_counts(bins: np.ndarray, n_bins: int) -> np.ndarray:
    """(n_bins,) number of BEV cells in each bin (0 where the corridor leaves the grid)."""
    b = np.asarray(bins).reshape(-1)
    return np.bincount(b[b >= 0], minlength=n_bins)[:n_bins]


def horizon_steps(step_dt: float = 0.5, t_min: float = HORIZON_S[0], t_max: float = HORIZON_S[1]) -> tuple:
    """1-based steps whose time tau step_dt lies in [t_min, t_max] (0.5-3.0 s at 0.5 s: 1..6)."""
    first, last = int(round(t_min / step_dt)), int(round(t_max / step_dt))
    return tuple(range(max(first, 1), last + 1))


def spacetime(occ, bins: np.ndarray, steps, n_bins: int | None = None, fill: float = 0.0) -> np.ndarray:
    """Space-time image: the maximum of ``occ`` over the cells of each bin, per step.

    Args:
        occ: (T, X, Y) occupancy probabilities (or a 0/1 target), tensor or array.
        bins: (X, Y) int from :func:`corridor_bins` (-1 outside; those cells never contribute).
        steps: 1-based steps to keep (rows of the result, in this order).
        n_bins: number of bins (default ``bins.max() + 1``; pass ``corridor.n_bins(bin_m)``
            when the far end of the corridor may leave the grid).
        fill: value of bins that hold no cell.
    Returns:
        (len(steps), n_bins) float64.
    """
    o = occ.detach().float().cpu().numpy() if isinstance(occ, torch.Tensor) else np.asarray(occ)
    b = np.asarray(bins).reshape(-1)
    if o.ndim != 3 or o.shape[1:] != np.asarray(bins).shape:
        raise ValueError(f"spacetime: occ must be (T, X, Y) on the grid of bins {np.asarray(bins).shape}, "
                         f"got {o.shape}")
    idx = [int(s) - 1 for s in steps]
    if min(idx) < 0 or max(idx) >= o.shape[0]:
        raise ValueError(f"spacetime: steps {tuple(steps)} must be 1-based within 1..{o.shape[0]}")
    n = int(b.max()) + 1 if n_bins is None else int(n_bins)
    keep = b >= 0
    vals = o[idx].reshape(len(idx), -1)[:, keep].astype(np.float64)        # (S, M) cells in the corridor
    out = np.full((max(n, 0), len(idx)), -np.inf)                          # (n_bins, S)
    np.maximum.at(out, b[keep], vals.T)
    out[np.isinf(out)] = fill
    return out.T                                                           # (S, n_bins)


# --------------------------------------------------------------------------- one slice, drawn
@dataclass(frozen=True)
class SpaceTimeSlice:
    """What Fig. 5 draws for one corridor: predicted and true (steps, bins) images.

    Attributes:
        corridor, bin_m, steps (1-based), step_dt (s).
        pred: (S, n_bins) max predicted occupancy per bin, or None.
        gt: (S, n_bins) bool, a true occupied cell in the bin, or None.
        cells: (n_bins,) cells per bin (0: outside the grid).
    """

    corridor: Corridor
    bin_m: float
    steps: tuple
    step_dt: float
    pred: np.ndarray | None
    gt: np.ndarray | None
    cells: np.ndarray

    @property
    def times(self) -> np.ndarray:
        """(S,) horizon of each row, seconds."""
        return self.step_dt * np.asarray(self.steps, dtype=np.float64)


def corridor_slice(corridor: Corridor, grid: BEVGrid, occ=None, gt=None, steps=None,
                   bin_m: float = DEFAULT_BIN_M, step_dt: float = 0.5) -> SpaceTimeSlice:
    """Space-time images of predicted occupancy ``occ`` and true occupancy ``gt`` along a corridor.

    ``occ`` and ``gt`` are (T, X, Y).
    """
    steps = tuple(steps) if steps is not None else horizon_steps(step_dt)
    bins, n = corridor_bins(corridor, grid, bin_m), corridor.n_bins(bin_m)
    pred = spacetime(occ, bins, steps, n) if occ is not None else None
    true = spacetime(gt, bins, steps, n) > 0.5 if gt is not None else None
    return SpaceTimeSlice(corridor, bin_m, steps, step_dt, pred, true, bin_cell_counts(bins, n))


def band_centres(image: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(S,) value-weighted mean bin position per row of a (S, n_bins) image (nan for an empty row)."""
    w = np.asarray(image, dtype=np.float64)
    total = w.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (w * centres[None]).sum(1) / np.where(total > 0, total, 1.0), np.nan)


# --------------------------------------------------------------------------- a dataset sample
def sample_lanes(dataset, index: int, include_intersection: bool = True) -> dict[str, np.ndarray]:
    """Lane centrelines of a sample's intersection map in its current ego frame: id -> (N, 2) metres.

    The map is ``SPDLayout.map(spec.map_name)``; world -> ego is the inverse of the current
    vehicle-LiDAR pose, with the map points placed at the ego's height (``data.raster``).

    Args:
        dataset: an SPDDataset. index: sample index.
        include_intersection: also the connector lanes inside the junction.
    Returns:
        dict in map order (empty when the sample has no map).
    """
    spec = dataset.specs[index]
    if not spec.map_name:
        return {}
    world_to_ego = dataset.layout.vehicle_lidar_to_world(spec.frame).inverse()
    lanes = dataset.layout.map(spec.map_name).lanes
    return {lane.id: _world_to_ego_xy(np.asarray(lane.centerline, np.float64)[:, :2], world_to_ego)
            for lane in lanes if (include_intersection or not lane.is_intersection)
            and len(lane.centerline) >= 2}


def sample_corridor(dataset, index: int, lane_id: str | None = None, anchor_xy=(0.0, 0.0),
                    include_intersection: bool = True, width: float = CORRIDOR_WIDTH,
                    half_length: float = CORRIDOR_HALF_LENGTH) -> Corridor:
    """The corridor of a dataset sample: the lane tangent nearest ``anchor_xy`` (the ego by default).

    Args:
        lane_id: restrict to this lane of the map (its point nearest the anchor); None: every lane.
        include_intersection: with ``lane_id`` None, also consider the junction's connector lanes.
    """
    lanes = sample_lanes(dataset, index, include_intersection=include_intersection or lane_id is not None)
    spec = dataset.specs[index]
    if not lanes:
        raise ValueError(f"sample {index} (vehicle frame {spec.frame}) has no map lanes (map "
                         f"{spec.map_name!r})")
    if lane_id is not None:
        if lane_id not in lanes:
            raise ValueError(f"lane {lane_id!r} is not in map {spec.map_name!r} (lanes: {sorted(lanes)})")
        lanes = {lane_id: lanes[lane_id]}
    return lane_corridor(list(lanes.values()), anchor_xy, width, half_length, lane_ids=list(lanes))


# --------------------------------------------------------------------------- choosing slices from the data
def rsu_only_boxes(dataset, index: int) -> np.ndarray:
    """Current actors only the roadside unit labels: cooperative boxes with veh_track_id "-1"
    and inf_track_id not "-1", dynamic classes, ego's own box dropped; (N, 5) in the ego frame.

    A frame without a cooperative label file has none (0 rows).
    """
    spec = dataset.specs[index]
    to_ego = dataset.to_ego(spec, spec.frame)
    try:
        labels = dataset.layout.labels("cooperative", spec.frame)
    except FileNotFoundError:
        return np.zeros((0, 5))
    raw = [b for b in labels if b.type in DYNAMIC_CLASSES
           and str(b.extra.get("veh_track_id", "-1")) == "-1"
           and str(b.extra.get("inf_track_id", "-1")) != "-1"]
    boxes = boxes_to_ego(raw, to_ego)
    if not len(boxes):
        return boxes
    is_ego = points_in_boxes_2d(boxes[:, 0], boxes[:, 1], *ego_box(to_ego).T)[:, 0]
    return boxes[~is_ego]


def boxes_in_corridor(corridor: Corridor, boxes, grid: BEVGrid | None = None) -> np.ndarray:
    """(N,) bool: box centre (boxes (N, >=2) x, y) inside the corridor and, with ``grid``, inside the grid."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.size == 0:
        return np.zeros(0, dtype=bool)
    b = b.reshape(len(b), -1)
    inside = corridor.contains(b[:, 0], b[:, 1])
    if grid is not None:
        inside &= grid.cell_index(b[:, 0], b[:, 1])[2]
    return inside


def rsu_only_lane_counts(dataset, index: int, grid: BEVGrid | None = None, anchor_xy=(0.0, 0.0),
                         include_intersection: bool = False) -> dict[str, tuple[int, Corridor]]:
    """Lane id -> (number of roadside-only actors now inside the lane's corridor, the corridor).

    Each lane's corridor is its tangent at its point nearest ``anchor_xy`` (map only); the count
    reads the current labels only.
    """
    boxes = rsu_only_boxes(dataset, index)
    out = {}
    for lane_id, line in sample_lanes(dataset, index, include_intersection).items():
        c = lane_corridor([line], anchor_xy, lane_ids=[lane_id])
        out[lane_id] = (int(boxes_in_corridor(c, boxes, grid).sum()), c)
    return out


def rsu_corridor_choices(dataset, grid: BEVGrid | None = None,
                         include_intersection: bool = False) -> list[tuple[int, str, int]]:
    """Per sample, the lane whose corridor holds the most roadside-only actors now.

    Ties go to the lane whose tangent point is nearest the ego, then to map order. Reads the map
    and the current cooperative labels, never predictions or future occupancy.

    Returns:
        one (sample index, lane id, count) per sample that has map lanes.
    """
    out = []
    for i in range(len(dataset.specs)):
        counts = rsu_only_lane_counts(dataset, i, grid, include_intersection=include_intersection)
        if counts:
            order = list(counts)
            lane = min(order, key=lambda k: (-counts[k][0], round(counts[k][1].distance, 6), order.index(k)))
            out.append((i, lane, counts[lane][0]))
    return out


def select_rsu_corridors(dataset, k: int = 2, grid: BEVGrid | None = None,
                         include_intersection: bool = False) -> list[tuple[int, str, int]]:
    """Samples where the roadside unit sees traffic the ego does not, chosen from the data alone.

    From :func:`rsu_corridor_choices`, the ``k`` samples with the largest counts, one per sequence
    (lower index first on ties); samples whose count is 0 are left out.

    Returns:
        list of (sample index, lane id, count), largest count first.
    """
    best = sorted(rsu_corridor_choices(dataset, grid, include_intersection), key=lambda r: (-r[2], r[0]))
    chosen, seqs = [], set()
    for i, lane, n in best:
        seq = dataset.specs[i].sequence
        if n > 0 and seq not in seqs and len(chosen) < k:
            chosen.append((i, lane, n))
            seqs.add(seq)
    return chosen


# --------------------------------------------------------------------------- the controlled comparison
def muted_message_outputs(model, dataset, indices=None, steps=None, batch_size: int = 6) -> dict:
    """The same model on the same samples, with and without the message in the world branch (Sec. 4.5.2).

    ``model(batch)`` and ``model(batch, mute_world_message=True)``: the planner input, hence the
    preliminary plan and action, is the same in both; only the decoded roadside message entering
    F^w and F^h is zeroed in the second.

    Args:
        model: a V2XWAM in eval mode. dataset: an SPDDataset. indices: samples (default all).
        steps: 1-based steps kept (default :func:`horizon_steps`, 0.5-3.0 s).
    Returns:
        dict of numpy arrays over all T steps: indices (N,); occ_full, occ_muted (N, T, X, Y) float32;
        gt (N, T, X, Y) bool; world_valid (N, T) bool; traj_prelim_full, traj_prelim_muted, traj_full,
        traj_muted (N, T, 2) metres; infra_valid (N,) bool; and ``steps``, the 1-based steps a
        summary should use (default :func:`horizon_steps`, 0.5-3.0 s).
    """
    indices = list(range(len(dataset))) if indices is None else list(indices)
    steps = tuple(steps) if steps is not None else horizon_steps(model.cfg.step_dt)
    device = next(model.parameters()).device
    parts: dict[str, list] = {}
    for start in range(0, len(indices), batch_size):
        batch = collate([dataset[i] for i in indices[start:start + batch_size]])
        inputs = {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor)}
        with torch.no_grad():
            full, muted = model(inputs), model(inputs, mute_world_message=True)
        rows = {"occ_full": full["occ"], "occ_muted": muted["occ"], "gt": batch["occ"] > 0.5,
                "world_valid": batch["world_valid"],
                "traj_prelim_full": full["traj_prelim"], "traj_prelim_muted": muted["traj_prelim"],
                "traj_full": full["traj"], "traj_muted": muted["traj"], "infra_valid": batch["infra_valid"]}
        for key, v in rows.items():
            parts.setdefault(key, []).append(v.detach().cpu().numpy())
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out.update(indices=np.array(indices), steps=steps)
    return out


def iou_counts(occ, gt, mask, valid=None, threshold: float = IOU_THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """Per-row intersection and union of (occ >= threshold) and gt over the cells of ``mask``.

    The occupied-IoU rule of the metrics (prediction at or above the threshold), restricted to a
    region such as a corridor.

    Args:
        occ: (S, X, Y) probabilities. gt: (S, X, Y) bool. mask: (X, Y) bool region.
        valid: (S,) bool steps to count (default all).
    Returns:
        (intersection (S,), union (S,)) cell counts, float64.
    """
    o, g, m = np.asarray(occ) >= threshold, np.asarray(gt, dtype=bool), np.asarray(mask, dtype=bool)
    v = np.ones(o.shape[0], bool) if valid is None else np.asarray(valid, dtype=bool)
    inter = ((o & g) & m[None]).sum((1, 2)) * v
    union = ((o | g) & m[None]).sum((1, 2)) * v
    return inter.astype(np.float64), union.astype(np.float64)


def pooled_iou(inter, union) -> float:
    """100 sum(intersection) / sum(union), percent (nan without any occupied cell)."""
    i, u = float(np.sum(inter)), float(np.sum(union))
    return 100.0 * i / u if u > 0 else float("nan")


def sample_iou(runs: dict, n: int, condition: str, mask, steps=None, threshold: float = IOU_THRESHOLD):
    """(intersection (S,), union (S,)) of sample row ``n`` of :func:`muted_message_outputs` in a region.

    Args:
        condition: "full" or "muted". mask: (X, Y) bool region. steps: 1-based (default runs["steps"]).
    """
    idx = [s - 1 for s in (steps or runs["steps"])]
    return iou_counts(runs[f"occ_{condition}"][n][idx], runs["gt"][n][idx], mask,
                      runs["world_valid"][n][idx], threshold)


def muted_comparison(runs: dict, masks, steps=None, threshold: float = IOU_THRESHOLD) -> dict:
    """Occupied IoU with and without the world-branch message, in per-sample regions and over the grid.

    Intersections and unions are summed over samples and steps before dividing.

    Args:
        runs: :func:`muted_message_outputs` result. masks: (N, X, Y) bool region per sample
            (e.g. ``corridor_bins(...) >= 0``), aligned with ``runs["indices"]``.
        steps: 1-based steps (default ``runs["steps"]``, 0.5-3.0 s).
    Returns:
        {"corridor": {"full": %, "muted": %}, "grid": {"full": %, "muted": %}}.
    """
    masks = np.asarray(masks, dtype=bool)
    everywhere = np.ones(masks.shape[1:], bool)
    out = {}
    for region in ("corridor", "grid"):
        out[region] = {}
        for cond in ("full", "muted"):
            counts = [sample_iou(runs, n, cond, masks[n] if region == "corridor" else everywhere, steps,
                                 threshold)
                      for n in range(len(masks))]
            out[region][cond] = pooled_iou([c[0] for c in counts], [c[1] for c in counts])
    return out


def describe_effect(region: str, full: float, muted: float, tol: float = 0.05) -> str:
    """One sentence stating the direction of the message's effect on an IoU, from the numbers."""
    diff = full - muted
    if not (math.isfinite(full) and math.isfinite(muted)):
        return f"{region}: the IoU is undefined (no occupied cell in prediction or ground truth)."
    if abs(diff) < tol:
        verdict = f"the message leaves it unchanged (within {tol:g} points)"
    elif diff > 0:
        verdict = f"the message raises it by {diff:.2f} points"
    else:
        verdict = f"the message lowers it by {-diff:.2f} points"
    return f"{region}: IoU {full:.2f} % with the message, {muted:.2f} % muted; {verdict}."
