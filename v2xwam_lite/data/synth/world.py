"""Road geometry of a scene: the junction, its lanes and crosswalks, buildings and the RSU pole.

* Junctions: a four-way crossing (``cross``) or a T-junction (``tee``), unsignalized, ONE
  driving lane per direction (3.5 m) plus a 3 m shoulder for parking and pulling over,
  4 m sidewalks, a crosswalk on every arm and a stop line 1 m before it. Buildings 8-15 m
  tall stand at every corner (a row of them along the closed side of a tee), so a car
  on a crossing road is hidden from an approaching vehicle until it is close.
* Frames: simulation runs in a local frame (origin at the junction centre, arm k along
  angle k * 90 deg, ground z = 0); the world frame is that frame rotated by a random yaw
  and shifted by about (2600, 1700, 20) m, like the real data.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...geometry import Transform3D
from ..spd_read import Lane, MapData
from .options import JUNCTION_KINDS, SynthOptions

_TURN = {2: "NO_TURN", 3: "LEFT_TURN", 1: "RIGHT_TURN"}       # (exit arm - entry arm) mod 4


# --------------------------------------------------------------------------- curves
def _resample(xy: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres along a polyline; returns (s (N,), xy (N, 2))."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    s_raw = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    n = max(2, int(math.ceil(s_raw[-1] / step)) + 1)
    s = np.linspace(0.0, s_raw[-1], n)
    return s, np.column_stack([np.interp(s, s_raw, xy[:, 0]), np.interp(s, s_raw, xy[:, 1])])


class Polyline:
    """An arc-length parameterised 2-D curve (local frame, metres), resampled every ``step``.

    Attributes:
        s: (N,) arc length; xy: (N, 2) points; yaw: (N,) unwrapped heading, radians;
        kappa: (N,) smoothed curvature, 1/m.
    """

    def __init__(self, xy, step: float = 0.5):
        self.step = step
        self.s, self.xy = _resample(np.asarray(xy, dtype=np.float64), step)     # (N,), (N, 2)
        if self.s[-1] <= 0:
            raise ValueError("a polyline needs a positive length")
        gx, gy = np.gradient(self.xy[:, 0], self.s), np.gradient(self.xy[:, 1], self.s)
        self.yaw = np.unwrap(np.arctan2(gy, gx))                                 # (N,)
        kappa = np.gradient(self.yaw, self.s)
        self.kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")            # (N,)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s):
        """(x, y, yaw) at arc length(s) ``s`` (clamped to the curve)."""
        s = np.clip(s, 0.0, self.length)
        return (np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1]),
                np.interp(s, self.s, self.yaw))

    def offset(self, lateral) -> Polyline:
        """A parallel curve ``lateral`` metres to the left (scalar or one value per point)."""
        lat = np.broadcast_to(np.asarray(lateral, dtype=np.float64), self.s.shape)
        normal = np.column_stack([-np.sin(self.yaw), np.cos(self.yaw)])          # (N, 2)
        return Polyline(self.xy + lat[:, None] * normal, self.step)


def _bezier(p0, p1, p2, p3, n: int = 40) -> np.ndarray:
    """Cubic Bezier curve through control points (2,) -> (n, 2)."""
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u ** 2 * p2 + u ** 3 * p3


def arm_axes(a: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit vector along arm ``a`` (angle a * 90 deg, pointing away from the centre) and its left normal."""
    u = np.round(np.array([math.cos(a * math.pi / 2), math.sin(a * math.pi / 2)]))
    return u, np.array([-u[1], u[0]])


def arm_points(a: int, r, q) -> np.ndarray:
    """Local points at distance ``r`` along arm ``a`` and lateral ``q`` (left of u): (N, 2)."""
    u, n = arm_axes(a)
    return np.outer(np.atleast_1d(r), u) + np.outer(np.atleast_1d(q), n)


def angle_of(v) -> float:
    return math.atan2(float(v[1]), float(v[0]))


# --------------------------------------------------------------------------- junction
@dataclass
class LaneGeom:
    """One lane of the simulated map (local frame)."""

    id: str
    line: Polyline
    turn: str = "NO_TURN"
    is_intersection: bool = False
    predecessors: list = field(default_factory=list)
    successors: list = field(default_factory=list)


@dataclass
class Markers:
    """Where a route meets the junction (arc lengths on the route, metres).

    Attributes:
        s_wait: the stop line (a waiting vehicle's front stops here).
        s_in, s_out: the route enters / leaves the junction polygon.
        region: (N,) bool, route points within the stop lines (where routes conflict).
        crossings: (arm, s_start, s_end, q) per crosswalk the route crosses; q is the
            route's lateral coordinate on that arm.
    """

    s_wait: float
    s_in: float
    s_out: float
    region: np.ndarray
    crossings: list


@dataclass
class Junction:
    """Static world of one scene: lanes, crosswalks, buildings, the RSU pole (local frame)."""

    kind: str
    name: str
    arms: tuple
    missing: int | None
    opt: SynthOptions
    lanes: dict
    buildings: np.ndarray          # (B, 7) cx, cy, cz, l, w, h, yaw
    building_colors: np.ndarray    # (B, 3) uint8
    rsu_xy: np.ndarray             # (2,)
    rsu_yaw: float
    local_to_world: Transform3D
    _routes: dict = field(default_factory=dict)

    def route(self, a: int, b: int, lateral: float = 0.0) -> Polyline:
        """Approach lane of arm a -> junction lane -> exit lane of arm b, shifted ``lateral`` m left."""
        key = (a, b, lateral)
        if key not in self._routes:
            parts = [self.lanes[f"arm{a}_in"].line.xy, self.lanes[f"junction_{a}_{b}"].line.xy[1:],
                     self.lanes[f"arm{b}_out"].line.xy[1:]]
            line = Polyline(np.concatenate(parts))
            self._routes[key] = line.offset(lateral) if lateral else line
        return self._routes[key]

    def exits(self, a: int) -> list[int]:
        return [b for b in self.arms if b != a]

    def in_junction(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the junction polygon (a chamfered square; a tee is cut at its closed side)."""
        J, hw = self.opt.junction_half, self.opt.half_road
        x, y = np.abs(xy[:, 0]), np.abs(xy[:, 1])
        inside = (x <= J) & (y <= J) & (x + y <= J + hw)
        if self.missing is not None:
            inside &= xy @ arm_axes(self.missing)[0] <= hw
        return inside

    def on_arm(self, xy: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
        """(r, q) coordinates of points along arm ``a``."""
        u, n = arm_axes(a)
        return xy @ u, xy @ n

    def crosswalk_mask(self, xy: np.ndarray, a: int) -> np.ndarray:
        r, q = self.on_arm(xy, a)
        r0, r1 = self.opt.crosswalk_r
        return (r >= r0) & (r <= r1) & (np.abs(q) <= self.opt.half_road)

    def junction_polygon(self) -> np.ndarray:
        """(P, 2) polygon, counter-clockwise."""
        J, hw = self.opt.junction_half, self.opt.half_road
        pts = []
        for a in range(4):
            r = J if a in self.arms else hw
            pts += [arm_points(a, r, -hw)[0], arm_points(a, r, hw)[0]]
        return np.array(pts)

    def crosswalk_polygon(self, a: int) -> np.ndarray:
        r0, r1 = self.opt.crosswalk_r
        hw = self.opt.half_road
        return arm_points(a, [r0, r1, r1, r0], [-hw, -hw, hw, hw])

    def markers(self, line: Polyline) -> Markers | None:
        """Junction markers of a route; None when it does not approach the junction from an arm."""
        r = np.max(np.abs(line.xy), axis=1)                                      # (N,) distance along an arm
        near = np.flatnonzero(r <= self.opt.stop_r)
        if near.size == 0 or r[0] <= self.opt.stop_r:
            return None
        inside = np.flatnonzero(self.in_junction(line.xy))
        crossings = []
        for a in self.arms:
            idx = np.flatnonzero(self.crosswalk_mask(line.xy, a))
            if idx.size:
                q = float(np.mean(self.on_arm(line.xy[idx], a)[1]))
                crossings.append((a, float(line.s[idx[0]]), float(line.s[idx[-1]]), q))
        return Markers(float(line.s[near[0]]), float(line.s[inside[0]]), float(line.s[inside[-1]]),
                       r <= self.opt.stop_r + 0.5, crossings)

    def ground_material(self, xy: np.ndarray) -> np.ndarray:
        """(N,) int material of ground points: 0 asphalt, 1 pavement, 2 paint (lane marks, crosswalks)."""
        o = self.opt
        road = self.in_junction(xy)
        paint = np.zeros(len(xy), dtype=bool)
        r0, r1 = o.crosswalk_r
        for a in self.arms:
            r, q = self.on_arm(xy, a)
            aq = np.abs(q)
            on = (r >= o.junction_half - 1e-6) & (aq <= o.half_road)
            road |= on
            marked = r > r1 + 1.0
            stripes = (r >= r0) & (r <= r1) & (np.floor((q + o.half_road) / 0.6) % 2 == 0)
            lines = marked & ((np.abs(aq - 0.175) <= 0.075) | (np.abs(aq - o.lane_width) <= 0.075))
            stop = (r >= o.stop_r) & (r <= o.stop_r + 0.4) & (q >= 0) & (q <= o.lane_width)
            paint |= on & (stripes | lines | stop)
        return np.where(paint, 2, np.where(road, 0, 1))

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        """Local (N, 2) -> world (N, 2) metres."""
        xyz = np.column_stack([xy, np.zeros(len(xy))])
        return self.local_to_world.apply(xyz)[:, :2]

    def map_data(self) -> MapData:
        """The scene's vector map in world coordinates (lanes, junction, crosswalks)."""
        lanes = []
        for g in self.lanes.values():
            step = 1.0 if g.is_intersection else 10.0                   # straight arms need few points
            thin = Polyline(g.line.xy, step)
            half = self.opt.lane_width / 2
            lanes.append(Lane(g.id, self.to_world(thin.xy), self.to_world(thin.offset(half).xy),
                              self.to_world(thin.offset(-half).xy), "CITY_DRIVING", g.turn, g.is_intersection,
                              list(g.predecessors), list(g.successors)))
        return MapData(lanes, [self.to_world(self.junction_polygon())],
                       [self.to_world(self.crosswalk_polygon(a)) for a in self.arms])

    def pole_box(self) -> np.ndarray:
        """(7,) the RSU pole as a thin box ending just under the LiDAR."""
        h = self.opt.rsu_height - 0.1
        return np.array([self.rsu_xy[0], self.rsu_xy[1], h / 2, 0.3, 0.3, h, self.rsu_yaw])


def _junction_curve(a: int, b: int, opt: SynthOptions) -> Polyline:
    """Junction lane from arm a's approach lane to arm b's exit lane (cubic Bezier)."""
    J, w = opt.junction_half, opt.lane_width
    ua, na = arm_axes(a)
    ub, nb = arm_axes(b)
    p0, d0 = J * ua + na * w / 2, -ua
    p3, d3 = J * ub - nb * w / 2, ub
    if (b - a) % 4 == 2:
        k = np.linalg.norm(p3 - p0) / 3
    else:  # tangent lines meet at the corner; 0.5523 r approximates a circular arc of radius r
        t = np.linalg.solve(np.column_stack([d0, d3]), p3 - p0)[0]
        k = 0.5523 * abs(t)
    return Polyline(_bezier(p0, p0 + k * d0, p3 - k * d3, p3))


def _lanes(arms: tuple, opt: SynthOptions) -> dict[str, LaneGeom]:
    """Approach, exit and junction lanes of the existing arms, linked by predecessors/successors."""
    J, L, w = opt.junction_half, opt.arm_length, opt.lane_width
    lanes = {}
    for a in arms:
        lanes[f"arm{a}_in"] = LaneGeom(f"arm{a}_in", Polyline(arm_points(a, [L, J], [w / 2, w / 2])))
        lanes[f"arm{a}_out"] = LaneGeom(f"arm{a}_out", Polyline(arm_points(a, [J, L], [-w / 2, -w / 2])))
    for a in arms:
        for b in arms:
            if a == b:
                continue
            lid = f"junction_{a}_{b}"
            lanes[lid] = LaneGeom(lid, _junction_curve(a, b, opt), _TURN[(b - a) % 4], True,
                                  [f"arm{a}_in"], [f"arm{b}_out"])
            lanes[f"arm{a}_in"].successors.append(lid)
            lanes[f"arm{b}_out"].predecessors.append(lid)
    return lanes


def _quad_box(ua, ub, along_a, along_b, height: float) -> list[float]:
    """Box spanning ``along_a`` metres along ``ua`` and ``along_b`` along ``ub`` (local frame)."""
    c = (along_a[0] + along_a[1]) / 2 * ua + (along_b[0] + along_b[1]) / 2 * ub
    return [c[0], c[1], height / 2, along_a[1] - along_a[0], along_b[1] - along_b[0], height, angle_of(ua)]


def _corner_block(rng, a: int, b: int, opt: SynthOptions) -> list[list[float]]:
    """1-5 buildings in the corner between arms a and b = a + 1, the first hugging the corner."""
    ua, ub, b0 = arm_axes(a)[0], arm_axes(b)[0], opt.building_line
    g = rng.uniform(0.3, 1.5, 2)
    size = rng.uniform(14.0, 30.0, 2)
    span_a, span_b = (b0 + g[0], b0 + g[0] + size[0]), (b0 + g[1], b0 + g[1] + size[1])
    boxes = [_quad_box(ua, ub, span_a, span_b, rng.uniform(8.0, 15.0))]
    for along_first in (True, False):                     # further buildings along each of the two arms
        edge = span_a[1] if along_first else span_b[1]
        for _ in range(int(rng.integers(0, 3))):
            start = edge + rng.uniform(2.0, 6.0)
            length = rng.uniform(10.0, 25.0)
            side0 = b0 + rng.uniform(0.3, 2.0)
            depth = (side0, side0 + rng.uniform(10.0, 20.0))
            along = (start, start + length)
            boxes.append(_quad_box(ua, ub, along, depth, rng.uniform(8.0, 15.0)) if along_first
                         else _quad_box(ua, ub, depth, along, rng.uniform(8.0, 15.0)))
            edge = start + length
    return boxes


def _row_block(rng, m: int, opt: SynthOptions) -> list[list[float]]:
    """A row of buildings along the closed side (arm m missing) of a tee."""
    um, v, b0 = arm_axes(m)[0], arm_axes((m + 1) % 4)[0], opt.building_line
    boxes, along = [], -70.0
    while along < 70.0:
        length, g = rng.uniform(12.0, 28.0), rng.uniform(0.3, 1.5)
        boxes.append(_quad_box(v, um, (along, along + length), (b0 + g, b0 + g + rng.uniform(10.0, 20.0)),
                               rng.uniform(8.0, 15.0)))
        along += length + rng.uniform(1.0, 5.0)
    return boxes


def _rsu_pose(rng, arms: tuple, missing: int | None, opt: SynthOptions) -> tuple[np.ndarray, float]:
    """RSU pole on a sidewalk corner (or facing the stem of a tee), x axis into the junction."""
    d = opt.half_road + 2.0
    corners = [a for a in range(4) if a in arms and (a + 1) % 4 in arms]
    if missing is not None and rng.random() < 0.5:
        um, v = arm_axes(missing)[0], arm_axes((missing + 1) % 4)[0]
        xy, look = d * um + rng.uniform(-3.0, 3.0) * v, -um
    else:
        a = corners[int(rng.integers(len(corners)))]
        diag = arm_axes(a)[0] + arm_axes((a + 1) % 4)[0]
        xy, look = d * diag, -diag
    return xy, angle_of(look) + rng.uniform(-0.12, 0.12)


def build_junction(kind: str, rng: np.random.Generator, opt: SynthOptions, name: str) -> Junction:
    """Sample the static world of a scene: a ``cross`` or ``tee`` junction with buildings and an RSU."""
    if kind not in JUNCTION_KINDS:
        raise ValueError(f"junction kind must be one of {JUNCTION_KINDS}, got {kind!r}")
    missing = int(rng.integers(4)) if kind == "tee" else None
    arms = tuple(a for a in range(4) if a != missing)
    boxes = []
    for a in range(4):
        if a in arms and (a + 1) % 4 in arms:
            boxes += _corner_block(rng, a, (a + 1) % 4, opt)
    if missing is not None:
        boxes += _row_block(rng, missing, opt)
    colors = np.clip(rng.normal([175, 160, 140], 25, (len(boxes), 3)), 60, 235).astype(np.uint8)
    rsu_xy, rsu_yaw = _rsu_pose(rng, arms, missing, opt)
    origin = (2600.0 + rng.uniform(-300, 300), 1700.0 + rng.uniform(-300, 300), 20.0 + rng.uniform(-2, 2))
    world = Transform3D.from_pose2d(origin[0], origin[1], rng.uniform(-math.pi, math.pi), origin[2])
    return Junction(kind, name, arms, missing, opt, _lanes(arms, opt), np.array(boxes, dtype=np.float64),
                    colors, rsu_xy, rsu_yaw, world)
