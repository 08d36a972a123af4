"""Synthetic cooperative intersection scenes, written in the V2X-Seq-SPD layout.

:func:`synthesize` simulates unsignalized junctions seen by an ego vehicle and a roadside
unit (RSU) and writes every scene through :class:`~v2xwam_lite.data.spd.SPDWriter`, so
training, notebooks and tests read it with :class:`~v2xwam_lite.data.spd.SPDLayout`
exactly like the real dataset (DESIGN.md section 5: one loading path).

Decisions the paper leaves open (it uses real data):

* Junctions: a four-way crossing (``cross``) or a T-junction (``tee``), unsignalized, ONE
  driving lane per direction (3.5 m) plus a 3 m shoulder for parking and pulling over,
  4 m sidewalks, a crosswalk on every arm and a stop line 1 m before it. Buildings 8-15 m
  tall stand at every corner (a row of them along the closed side of a tee), so a car
  on a crossing road is hidden from an approaching vehicle until it is close. Simulation
  runs in a local frame (origin at the junction centre, arm k along angle k * 90 deg,
  ground z = 0); the world frame is that frame rotated by a random yaw and shifted by
  about (2600, 1700, 20) m, like the real data.
* Traffic: cars, vans, trucks, buses, cyclists and motorcyclists follow lane routes
  (approach lane -> junction lane -> exit lane) with the Intelligent Driver Model, slow
  down for curvature and for anything on their path, and give way at the junction first
  come first served: a vehicle claims the junction near the stop line and enters only
  when no conflicting vehicle claimed it earlier or is still inside it. Every vehicle
  yields to pedestrians on the crosswalks it crosses. Pedestrians cross on crosswalks,
  walk along sidewalks or stand; some vehicles park on the shoulder; more vehicles flow
  in at the arm ends during the scene.
* Ego: a 4.084 m x 1.85 m car with one route command per scene (follow, left, right,
  stop; stop pulls over onto the shoulder before or after the junction). Its expert is
  privileged: it reacts to the TRUE state of every actor, occluded or not, and in
  addition waits for conflicting vehicles that will reach the junction within
  ``ego_gap_s`` before claiming its turn. A scene is re-sampled (at most ``attempts``
  times) when the ego does not enter the junction 6 s before the scene ends, so a 5 s
  future window covers the manoeuvre.
* Sensors: the ego LiDAR on the roof (1.8 m above ground, 32 beams, -25..+10 deg) and the
  RSU LiDAR on a 6 m pole (40 beams looking down, ``rsu_fov_deg`` wide, x into the
  junction, x-y plane level) are ray cast against the ground plane, every actor box, the
  buildings and the pole (vectorized slab tests, no loop over rays), with range noise,
  dropout and intensity by material (asphalt, pavement, paint, body classes). Cameras
  are pinhole renderings (OpenCV polygons, painter's order by distance).
* Time and calibration: the RSU frame paired with a vehicle frame is simulated at its
  own timestamp, offset from the vehicle frame by tens of milliseconds and, in stale
  episodes, by 150-600 ms. The latency drifts slowly (a per-scene base plus AR(1)
  jitter), so consecutive 2 Hz keyframes keep their RSU frames about 0.5 s apart, as a
  history lookup at 0.5 s steps expects outside stale episodes. A fraction of RSU frames carries a calibration error in the
  ``virtuallidar_to_world`` written to disk (0.5-2 m, 1-5 deg) while the rays used the
  truth. Some scenes carry a ``system_error_offset``; the written calibration is shifted
  so that ``SPDLayout.infra_to_vehicle(..., offset)`` maps RSU points onto their true
  vehicle-frame positions in every frame without an injected error.
* Labels (SPD section 5): a side label holds every actor within that sensor's range with
  at least ``min_label_points`` returns in that frame's cloud; the ego is never in the
  vehicle-side or cooperative labels (the RSU labels it). ``SPDWriter`` writes the same
  boxes to label/lidar and label/camera. Cooperative labels are the union of both
  sides' sets, posed at the vehicle point-cloud time in the vehicle-LiDAR frame, with
  ``from_side`` "veh", "inf" or "coop" and consistent cooperative track ids.
* ``synth_meta.json`` beside the layout records, per scene, the command, junction, the
  actors' ids and behaviours and, per pair, the time offset, system offset and injected
  calibration error (ground truth for notebooks and tests; the reader ignores it).

Determinism: scene ``i`` draws from ``np.random.default_rng([seed, i])`` and each frame's
sensor noise from ``np.random.default_rng([seed, i, frame, side])``, so a keyframe-only
folder holds byte-identical copies of the corresponding files of a full 10 Hz folder.
"""
from __future__ import annotations

import json
import math
import uuid
from dataclasses import dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..geometry import Transform3D, wrap_angle
from .pcd import ENCODINGS, PRECISIONS
from .spd import Box3D, Lane, MapData, SPDWriter

COMMANDS = ("follow", "left", "right", "stop")     # batch-contract command indices 0..3
JUNCTION_KINDS = ("cross", "tee")
EGO_SIZE = (4.084, 1.85, 1.55)                     # length, width, height of the ego, metres
LIDAR_ON_NOVATEL = (0.3, 0.0)                      # ego LiDAR x, y in the NovAtel (box-centre) frame, metres
FRAME_DT = 0.1                                     # source frame period, seconds (10 Hz)
KEYFRAME_STRIDE = 5                                # 2 Hz keyframes: every 5th source frame
SIM_START = -2.0                                   # seconds before the first frame: traffic settles
SIM_TAIL = 1.0                                     # seconds simulated after the last frame
META_FILE = "synth_meta.json"
IDS_PER_SCENE = 500                                # track-id block of one scene (6-digit ids)
MAX_SCENES = 1999                                  # keeps track and frame ids at 6 digits
_BASE_TIME_US = 1_626_155_122_000_000              # 2021-07-13, the epoch of the real recordings
_TOKEN_NS = uuid.UUID("6ba7b812-9dad-11d1-80b4-00c04fd430c8")  # uuid.NAMESPACE_OID
_TURN = {2: "NO_TURN", 3: "LEFT_TURN", 1: "RIGHT_TURN"}       # (exit arm - entry arm) mod 4
_EXIT_OF = {"follow": 2, "left": 3, "right": 1}                # exit arm = entry arm + this (mod 4)

# (length, width, height) ranges in metres per SPD class
_CLASS_DIMS = {
    "Car": ((4.2, 4.9), (1.75, 1.95), (1.40, 1.60)),
    "Van": ((4.8, 5.6), (1.90, 2.10), (1.90, 2.30)),
    "Truck": ((7.0, 10.0), (2.40, 2.55), (3.00, 3.60)),
    "Bus": ((10.0, 12.0), (2.50, 2.55), (3.10, 3.40)),
    "Cyclist": ((1.70, 1.90), (0.60, 0.75), (1.60, 1.80)),
    "Motorcyclist": ((1.90, 2.20), (0.75, 0.90), (1.45, 1.65)),
    "Pedestrian": ((0.50, 0.75), (0.50, 0.70), (1.55, 1.85)),
}
_CLASS_COLORS = {"Car": (40, 90, 200), "Van": (30, 160, 160), "Truck": (230, 130, 30), "Bus": (235, 200, 40),
                 "Cyclist": (200, 60, 200), "Motorcyclist": (130, 60, 200), "Pedestrian": (220, 40, 40)}
_EGO_COLOR = (250, 250, 250)
_CLASS_INTENSITY = {"Car": (60, 120), "Van": (60, 120), "Truck": (50, 100), "Bus": (50, 100),
                    "Cyclist": (30, 80), "Motorcyclist": (40, 90), "Pedestrian": (15, 45)}
_MOVING_MIX = (("Car", 0.62), ("Van", 0.12), ("Truck", 0.07), ("Bus", 0.05), ("Cyclist", 0.09),
               ("Motorcyclist", 0.05))
_PARKED_MIX = (("Car", 0.6), ("Van", 0.2), ("Truck", 0.2))
# driver per class: desired speed range (m/s), max acceleration, comfortable deceleration
# (m/s^2), time headway (s), jam gap (m), lateral acceleration limit (m/s^2)
_DRIVERS = {"Car": ((9.5, 13.0), 2.0, 2.0, 1.3, 2.0, 2.2), "Van": ((9.0, 12.0), 1.6, 2.0, 1.4, 2.0, 2.0),
            "Truck": ((8.0, 10.0), 1.0, 1.6, 1.8, 3.0, 1.5), "Bus": ((8.0, 10.0), 1.0, 1.6, 1.8, 3.0, 1.5),
            "Cyclist": ((3.5, 5.5), 1.0, 1.5, 1.0, 1.5, 1.5), "Motorcyclist": ((8.0, 11.0), 2.0, 2.5, 1.0, 2.0, 2.5),
            "Ego": ((9.0, 11.0), 1.8, 2.0, 1.4, 2.0, 2.0)}
_GROUND_INTENSITY = ((12.0, 3.0), (30.0, 5.0), (160.0, 20.0))   # asphalt, pavement, paint: mean, sigma
_GROUND_COLORS = {"pavement": (150, 148, 140), "asphalt": (72, 74, 78), "white": (235, 235, 235),
                  "yellow": (230, 190, 40)}
_BOX_SIGNS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                       [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=np.float64)
# visible faces of a box (bottom never seen): corner indices and outward normal in the box frame
_BOX_FACES = (((4, 5, 6, 7), (0, 0, 1)), ((0, 1, 5, 4), (1, 0, 0)), ((2, 3, 7, 6), (-1, 0, 0)),
              ((1, 2, 6, 5), (0, -1, 0)), ((3, 0, 4, 7), (0, 1, 0)))
_LIGHT = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])


# --------------------------------------------------------------------------- options
@dataclass(frozen=True)
class SynthOptions:
    """Simulator settings; every field may be passed to :func:`synthesize` as a keyword."""

    # road geometry, metres
    lane_width: float = 3.5
    shoulder_width: float = 3.0
    sidewalk_width: float = 4.0
    junction_half: float = 9.0        # half size of the junction square; crosswalks lie just outside
    arm_length: float = 260.0         # inflow appears / traffic leaves beyond every sensor's reach
    # traffic
    traffic_density: float = 1.0      # scales every vehicle count and inflow rate
    max_pedestrians: int = 7
    ego_gap_s: float = 4.0            # the expert does not claim the junction while a conflicting car is this close
    # ego LiDAR (roof)
    ego_beams: int = 24               # sparse enough that a shipped subset stays small (~3.9k points)
    ego_elevation_deg: tuple = (-25.0, 10.0)
    ego_az_step_deg: float = 2.0
    ego_range: float = 90.0
    ego_lidar_height: float = 1.8
    # roadside LiDAR (pole)
    rsu_beams: int = 32
    rsu_fov_deg: float = 280.0        # horizontal field of view centred on the junction
    rsu_az_step_deg: float = 2.0
    rsu_range: float = 120.0
    rsu_height: float = 6.0
    range_noise: float = 0.02         # metres, one sigma along the ray
    dropout: float = 0.03             # fraction of returns lost
    # cameras
    image_width: int = 320            # resized to 224 x 224 by the sample builder anyway
    image_height: int = 180
    ego_hfov_deg: float = 70.0
    rsu_hfov_deg: float = 90.0
    # labels
    min_label_points: int = 3
    # time and calibration
    stale_fraction: float = 0.15      # share of frames in stale (150-600 ms) episodes
    calib_error_fraction: float = 0.2
    offset_fraction: float = 0.5      # share of scenes whose pairs carry a system_error_offset
    pcd_data: str = "binary_compressed"
    pcd_precision: str = "float32"    # "half" stores float16 coordinates (see pcd.PRECISIONS) for shipped subsets
    attempts: int = 4                 # scene re-samples until the ego crosses the junction in time

    def __post_init__(self):
        positive = ("lane_width", "shoulder_width", "sidewalk_width", "junction_half", "arm_length",
                    "ego_az_step_deg", "ego_range", "ego_lidar_height", "rsu_az_step_deg", "rsu_range",
                    "rsu_height", "ego_hfov_deg", "rsu_hfov_deg", "rsu_fov_deg", "ego_gap_s")
        for name in positive:
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"synth option {name!r} must be > 0, got {getattr(self, name)!r}")
        for name in ("ego_beams", "rsu_beams", "image_width", "image_height", "attempts"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"synth option {name!r} must be >= 1, got {getattr(self, name)!r}")
        for name in ("dropout", "stale_fraction", "calib_error_fraction", "offset_fraction"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"synth option {name!r} must lie in [0, 1], got {getattr(self, name)!r}")
        if self.traffic_density < 0 or self.max_pedestrians < 0 or self.min_label_points < 0:
            raise ValueError("synth options 'traffic_density', 'max_pedestrians', 'min_label_points' must be >= 0")
        if len(self.ego_elevation_deg) != 2 or not self.ego_elevation_deg[0] < self.ego_elevation_deg[1]:
            raise ValueError(f"synth option 'ego_elevation_deg' must be (low, high), got {self.ego_elevation_deg!r}")
        if self.junction_half <= self.half_road:
            raise ValueError("synth option 'junction_half' must exceed lane_width + shoulder_width")
        if self.pcd_precision not in PRECISIONS:
            raise ValueError(f"synth option 'pcd_precision' must be one of {tuple(PRECISIONS)}, got {self.pcd_precision!r}")
        if self.pcd_data not in ENCODINGS:
            raise ValueError(f"synth option 'pcd_data' must be one of {ENCODINGS}, got {self.pcd_data!r}")

    @property
    def half_road(self) -> float:
        """Road centre line to kerb, metres."""
        return self.lane_width + self.shoulder_width

    @property
    def building_line(self) -> float:
        """Road centre line to the back of the sidewalk, metres."""
        return self.half_road + self.sidewalk_width

    @property
    def crosswalk_r(self) -> tuple[float, float]:
        """Crosswalk band, distance from the junction centre along an arm, metres."""
        return self.junction_half + 0.5, self.junction_half + 4.5

    @property
    def stop_r(self) -> float:
        """Stop line, 1 m before the crosswalk, metres from the junction centre."""
        return self.junction_half + 5.5

    @property
    def shoulder_offset(self) -> float:
        """Lateral distance from a lane centre to its shoulder centre, metres."""
        return self.lane_width / 2 + self.shoulder_width / 2


def make_options(**options) -> SynthOptions:
    """SynthOptions from keywords; an unknown keyword raises ValueError naming it."""
    known = {f.name for f in fields(SynthOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"synthesize: unknown option(s) {unknown}; known options are {sorted(known)}")
    return SynthOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})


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

    def offset(self, lateral) -> "Polyline":
        """A parallel curve ``lateral`` metres to the left (scalar or one value per point)."""
        lat = np.broadcast_to(np.asarray(lateral, dtype=np.float64), self.s.shape)
        normal = np.column_stack([-np.sin(self.yaw), np.cos(self.yaw)])          # (N, 2)
        return Polyline(self.xy + lat[:, None] * normal, self.step)


def _bezier(p0, p1, p2, p3, n: int = 40) -> np.ndarray:
    """Cubic Bezier curve through control points (2,) -> (n, 2)."""
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u ** 2 * p2 + u ** 3 * p3


def _arm_axes(a: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit vector along arm ``a`` (angle a * 90 deg, pointing away from the centre) and its left normal."""
    u = np.round(np.array([math.cos(a * math.pi / 2), math.sin(a * math.pi / 2)]))
    return u, np.array([-u[1], u[0]])


def _arm_points(a: int, r, q) -> np.ndarray:
    """Local points at distance ``r`` along arm ``a`` and lateral ``q`` (left of u): (N, 2)."""
    u, n = _arm_axes(a)
    return np.outer(np.atleast_1d(r), u) + np.outer(np.atleast_1d(q), n)


def _angle(v) -> float:
    return math.atan2(float(v[1]), float(v[0]))


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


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
            inside &= xy @ _arm_axes(self.missing)[0] <= hw
        return inside

    def on_arm(self, xy: np.ndarray, a: int) -> tuple[np.ndarray, np.ndarray]:
        """(r, q) coordinates of points along arm ``a``."""
        u, n = _arm_axes(a)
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
            pts += [_arm_points(a, r, -hw)[0], _arm_points(a, r, hw)[0]]
        return np.array(pts)

    def crosswalk_polygon(self, a: int) -> np.ndarray:
        r0, r1 = self.opt.crosswalk_r
        hw = self.opt.half_road
        return _arm_points(a, [r0, r1, r1, r0], [-hw, -hw, hw, hw])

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
    ua, na = _arm_axes(a)
    ub, nb = _arm_axes(b)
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
        lanes[f"arm{a}_in"] = LaneGeom(f"arm{a}_in", Polyline(_arm_points(a, [L, J], [w / 2, w / 2])))
        lanes[f"arm{a}_out"] = LaneGeom(f"arm{a}_out", Polyline(_arm_points(a, [J, L], [-w / 2, -w / 2])))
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
    return [c[0], c[1], height / 2, along_a[1] - along_a[0], along_b[1] - along_b[0], height, _angle(ua)]


def _corner_block(rng, a: int, b: int, opt: SynthOptions) -> list[list[float]]:
    """1-5 buildings in the corner between arms a and b = a + 1, the first hugging the corner."""
    ua, ub, b0 = _arm_axes(a)[0], _arm_axes(b)[0], opt.building_line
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
    um, v, b0 = _arm_axes(m)[0], _arm_axes((m + 1) % 4)[0], opt.building_line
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
        um, v = _arm_axes(missing)[0], _arm_axes((missing + 1) % 4)[0]
        xy, look = d * um + rng.uniform(-3.0, 3.0) * v, -um
    else:
        a = corners[int(rng.integers(len(corners)))]
        diag = _arm_axes(a)[0] + _arm_axes((a + 1) % 4)[0]
        xy, look = d * diag, -diag
    return xy, _angle(look) + rng.uniform(-0.12, 0.12)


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


# --------------------------------------------------------------------------- actors
@dataclass
class Actor:
    """A simulated traffic participant (local frame).

    ``behaviour`` is "drive" (IDM on ``path``), "walk" (pedestrian on ``path``), "parked"
    or "stand" (fixed ``pose0``). ``driver`` holds (desired speed, max accel, comfortable
    decel, headway, jam gap, lateral accel limit).
    """

    index: int
    type: str
    size: tuple
    behaviour: str
    color: tuple
    intensity: float
    path: Polyline | None = None
    s: float = 0.0
    v: float = 0.0
    pose0: tuple = (0.0, 0.0, 0.0)
    appear: float = -math.inf
    go: float = -math.inf
    driver: tuple | None = None
    arm_in: int | None = None
    markers: Markers | None = None
    v_lim: np.ndarray | None = None
    zones: dict = field(default_factory=dict)
    request_time: float | None = None
    entered: bool = False
    appeared: bool = True
    done: bool = False
    is_ego: bool = False
    stop_s: float | None = None
    cross_arm: int | None = None
    cross_s: tuple = (0.0, 0.0)
    cross_dir: float = 0.0

    @property
    def l(self) -> float:  # noqa: E743 -- the format's own name
        return self.size[0]

    @property
    def w(self) -> float:
        return self.size[1]

    @property
    def h(self) -> float:
        return self.size[2]

    @property
    def front(self) -> float:
        return self.s + self.l / 2

    @property
    def rear(self) -> float:
        return self.s - self.l / 2

    def alive(self) -> bool:
        return self.behaviour in ("parked", "stand") or (self.appeared and not self.done)

    def pose(self) -> tuple[float, float, float]:
        if self.path is None:
            return self.pose0
        x, y, yaw = self.path.pose(self.s)
        return float(x), float(y), float(yaw)


def _draw_class(rng, mix) -> str:
    names, probs = zip(*mix)
    return names[int(rng.choice(len(names), p=np.array(probs) / sum(probs)))]


def _new_actor(rng, index: int, cls: str, behaviour: str, **kw) -> Actor:
    """An actor of SPD class ``cls`` with sampled size, colour, intensity and driver."""
    dims = tuple(float(rng.uniform(*r)) for r in _CLASS_DIMS[cls])
    shade = rng.uniform(0.75, 1.15)
    color = tuple(int(min(255, c * shade)) for c in _CLASS_COLORS[cls])
    vmin_vmax, *rest = _DRIVERS.get(cls, _DRIVERS["Car"])
    driver = (float(rng.uniform(*vmin_vmax)), *rest)
    if cls == "Pedestrian":
        driver = (float(rng.uniform(1.1, 1.6)), 0, 0, 0, 0, 0)
    return Actor(index, cls, dims, behaviour, color, float(rng.uniform(*_CLASS_INTENSITY[cls])), driver=driver, **kw)


def _overlaps(actors: list, x: float, y: float, yaw: float, l: float, w: float, margin: float) -> bool:
    """Would a box at (x, y, yaw) come within ``margin`` (lengthwise) of an existing actor's start pose?"""
    c, s = math.cos(yaw), math.sin(yaw)
    for b in actors:
        if not math.isinf(b.appear) and b.appear > SIM_START:
            continue
        bx, by, _ = b.pose()
        dx, dy = bx - x, by - y
        lon, lat = c * dx + s * dy, -s * dx + c * dy
        if abs(lon) < (l + b.l) / 2 + margin and abs(lat) < (w + b.w) / 2 + 0.3:
            return True
    return False


# --------------------------------------------------------------------------- traffic
@dataclass
class Scene:
    """One scene: its junction, route command and actors (``actors[0]`` is the ego)."""

    index: int
    junction: Junction
    command: str
    variant: str
    ego_arm: int
    actors: list
    duration: float


def _ego_arm(rng, j: Junction, command: str) -> int:
    """An approach arm from which ``command`` is possible."""
    if command == "stop":
        cands = list(j.arms)
    else:
        cands = [a for a in j.arms if (a + _EXIT_OF[command]) % 4 in j.arms]
    return cands[int(rng.integers(len(cands)))]


def _pull_over(line: Polyline, s_target: float, opt: SynthOptions) -> Polyline:
    """The route up to ``s_target``, easing onto the right shoulder over the last 20 m."""
    ramp = _smoothstep((line.s - (s_target - 20.0)) / 15.0)                  # (N,)
    normal = np.column_stack([-np.sin(line.yaw), np.cos(line.yaw)])           # (N, 2) left
    keep = line.s <= s_target + 1.0
    return Polyline((line.xy - opt.shoulder_offset * ramp[:, None] * normal)[keep], line.step)


def _make_ego(rng, j: Junction, command: str, duration: float) -> tuple[Actor, str, float]:
    """The ego on its route; returns (actor, route variant, distance to its stop line at t = 0)."""
    o = j.opt
    arm = _ego_arm(rng, j, command)
    d0 = rng.uniform(20.0, float(np.clip(3.5 * (duration - 6.0), 22.0, 50.0)))   # approach seen before entry
    v0 = rng.uniform(5.5, 9.0)
    variant = command
    if command == "stop":
        straight = (arm + 2) % 4 in j.arms
        variant = "stop_after" if straight and rng.random() < 0.5 else "stop_before"
    ego = _new_actor(rng, 0, "Car", "drive", is_ego=True, arm_in=arm)
    ego.size, ego.color, ego.intensity = EGO_SIZE, _EGO_COLOR, 90.0
    ego.driver = (float(rng.uniform(*_DRIVERS["Ego"][0])), *_DRIVERS["Ego"][1:])
    if variant == "stop_before":
        line = j.lanes[f"arm{arm}_in"].line
        r_target = rng.uniform(22.0, 32.0)
        path = _pull_over(line, o.arm_length - r_target, o)
        d_stop = r_target - o.stop_r
        d0 = max(d0, 0.0) + d_stop                     # start well before the pull-over point
    else:
        exit_arm = (arm + (2 if variant == "stop_after" else _EXIT_OF[command])) % 4
        line = j.route(arm, exit_arm)
        if variant == "stop_after":
            m = j.markers(line)
            path = _pull_over(line, m.s_out + rng.uniform(18.0, 30.0), o)
        else:
            path = line
    ego.path, ego.v = path, v0
    s_wait = o.arm_length - o.stop_r                    # same on every route of this arm
    ego.s = s_wait - (d0 + 2.0 * v0) - ego.l / 2       # placed at SIM_START = -2 s
    if variant.startswith("stop"):
        ego.stop_s = path.length - 1.0
    return ego, variant, d0


def _try_vehicle(rng, actors: list, cls: str, path: Polyline, s: float, v: float, arm_in: int | None,
                 appear: float = -math.inf) -> Actor | None:
    """Add a driving vehicle at arc length ``s`` unless it overlaps an actor already placed."""
    a = _new_actor(rng, len(actors), cls, "drive", path=path, s=s, arm_in=arm_in, appear=appear)
    a.v = min(v, a.driver[0])
    if s - a.l / 2 < 0 or s > path.length - 5:
        return None
    if math.isinf(appear):
        x, y, yaw = a.pose()
        if _overlaps(actors, x, y, yaw, a.l, a.w, 6.0):
            return None
    a.appeared = math.isinf(appear)
    actors.append(a)
    return a


def _route_for(rng, j: Junction, a: int, cls: str) -> Polyline:
    """A random route from arm a (straight 55 %, turns share the rest); two-wheelers keep right."""
    exits = j.exits(a)
    weights = np.array([0.55 if (b - a) % 4 == 2 else 0.225 for b in exits])
    b = exits[int(rng.choice(len(exits), p=weights / weights.sum()))]
    return j.route(a, b, -1.0 if cls in ("Cyclist", "Motorcyclist") else 0.0)


def _place_approaching(rng, j: Junction, actors: list, a: int, dist: float, v: float, cls: str | None = None):
    """A vehicle on arm a's approach lane whose front is ``dist`` metres before the stop line."""
    cls = cls or _draw_class(rng, _MOVING_MIX)
    path = _route_for(rng, j, a, cls)
    s_wait = j.opt.arm_length - j.opt.stop_r
    v = min(v, math.sqrt(2 * 2.5 * max(dist - 3.0, 0.0)))       # can still stop at the line
    _try_vehicle(rng, actors, cls, path, s_wait - dist - _CLASS_DIMS[cls][0][1] / 2, v, a)


def _add_lane_traffic(rng, j: Junction, actors: list, density: float) -> None:
    """Vehicles already on the approach and exit lanes at the start."""
    for a in j.arms:
        for _ in range(int(rng.poisson(1.2 * density))):
            _place_approaching(rng, j, actors, a, rng.uniform(20.0, 150.0), rng.uniform(6.0, 12.0))
        for _ in range(int(rng.poisson(0.6 * density))):
            cls = _draw_class(rng, _MOVING_MIX)
            line = j.lanes[f"arm{a}_out"].line
            if cls in ("Cyclist", "Motorcyclist"):
                line = line.offset(-1.0)
            _try_vehicle(rng, actors, cls, line, rng.uniform(12.0, 140.0), rng.uniform(7.0, 12.0), None)


def _add_cross_traffic(rng, j: Junction, actors: list, ego: Actor, eta: float, density: float) -> None:
    """1-3 vehicles on the other arms timed to reach the junction around the ego's arrival."""
    others = [a for a in j.arms if a != ego.arm_in]
    for _ in range(int(round(rng.integers(1, 4) * density))):
        a = others[int(rng.integers(len(others)))]
        cls = _draw_class(rng, _MOVING_MIX[:4])
        v = rng.uniform(7.0, 11.0)
        dist = v * (eta + rng.uniform(-2.5, 3.0))
        if dist > 8.0:
            _place_approaching(rng, j, actors, a, dist, v, cls)


def _add_inflow(rng, j: Junction, actors: list, duration: float, density: float) -> None:
    """Vehicles entering at the far end of each approach lane during the scene (Poisson arrivals)."""
    for a in j.arms:
        rate = rng.uniform(0.0, 0.08) * density                # vehicles per second
        t = SIM_START + rng.exponential(1 / rate) if rate > 0 else math.inf
        while t < duration:
            cls = _draw_class(rng, _MOVING_MIX)
            _try_vehicle(rng, actors, cls, _route_for(rng, j, a, cls), 3.0 + _CLASS_DIMS[cls][0][1] / 2,
                         rng.uniform(8.0, 12.0), a, appear=t)
            t += rng.exponential(1 / rate)


def _reserved(ego: Actor, opt: SynthOptions) -> list[Actor]:
    """A stand-in box over the ego's pull-over stretch so nothing parks there."""
    if ego.stop_s is None:
        return []
    x, y, yaw = ego.path.pose(ego.stop_s - 8.0)
    return [Actor(-1, "Car", (34.0, 3.0, 1.5), "parked", (0, 0, 0), 0.0, pose0=(float(x), float(y), float(yaw)))]


def _add_parked(rng, j: Junction, actors: list, density: float) -> None:
    """1-3 vehicles parked on shoulders; the first near the junction on the ego's arm (an occluder)."""
    o, ego = j.opt, actors[0]
    blocked = actors + _reserved(ego, o)
    for k in range(int(rng.integers(1, 4))):
        cls = _draw_class(rng, _PARKED_MIX)
        a = ego.arm_in if k == 0 and rng.random() < 0.6 else j.arms[int(rng.integers(len(j.arms)))]
        incoming = k == 0 or rng.random() < 0.5
        l_max = _CLASS_DIMS[cls][0][1]
        r = rng.uniform(o.stop_r + 2.0 + l_max / 2, 30.0 if k == 0 else 70.0)
        q = (o.lane_width / 2 + o.shoulder_offset) * (1 if incoming else -1)
        xy = _arm_points(a, r, q)[0]
        yaw = _angle(-_arm_axes(a)[0] if incoming else _arm_axes(a)[0])
        p = _new_actor(rng, len(actors), cls, "parked", pose0=(float(xy[0]), float(xy[1]), yaw))
        if not _overlaps(blocked, xy[0], xy[1], yaw, p.l, p.w, 1.0):
            actors.append(p)
            blocked.append(p)


def _crossing_path(j: Junction, a: int, side: float, d_before: float, d_after: float, rng) -> Polyline:
    """Sidewalk -> crosswalk of arm a (from lateral side ``side`` to the other) -> sidewalk.

    Each pedestrian keeps its own line within the 4 m crosswalk and the sidewalk, so
    people crossing together walk side by side rather than through each other.
    """
    o = j.opt
    rc = sum(o.crosswalk_r) / 2 + rng.uniform(-1.4, 1.4)
    q0, q1 = side * (o.half_road + 2.0 + rng.uniform(-1.2, 1.2)), -side * (o.half_road + 2.0 + rng.uniform(-1.2, 1.2))
    return Polyline(_arm_points(a, [rc + d_before, rc, rc, rc + d_after], [q0, q0, q1, q1]))


def _crossing_pedestrian(rng, j: Junction, index: int, side: float, duration: float, target) -> Actor:
    """A pedestrian crossing a crosswalk; ``target`` = (arm, time the ego reaches it) or None."""
    o = j.opt
    a = target[0] if target else j.arms[int(rng.integers(len(j.arms)))]
    path = _crossing_path(j, a, side, rng.uniform(0.0, 15.0), rng.uniform(2.0, 20.0), rng)
    p = _new_actor(rng, index, "Pedestrian", "walk", path=path)
    p.cross_arm, p.cross_dir = a, -side
    idx = np.flatnonzero(np.abs(j.on_arm(path.xy, a)[1]) <= o.half_road)
    p.cross_s = (float(path.s[idx[0]]), float(path.s[idx[-1]]))
    if target:                                          # on the road about when the ego arrives
        p.go = target[1] - p.cross_s[0] / p.driver[0] + rng.uniform(-5.0, 1.0)
    else:
        p.go = rng.uniform(SIM_START - 8.0, duration - 2.0)
    p.s = min(max(SIM_START - p.go, 0.0) * p.driver[0], path.length)   # started before the simulation
    return p


def _sidewalk_pedestrian(rng, j: Junction, index: int, side: float, duration: float) -> Actor:
    """A pedestrian walking 5-40 m along a sidewalk, starting in the first half of the scene."""
    a = j.arms[int(rng.integers(len(j.arms)))]
    r0 = rng.uniform(12.0, 70.0)
    r1 = max(11.0, r0 + rng.uniform(5.0, 40.0) * (1 if rng.random() < 0.5 else -1))
    q = side * (j.opt.half_road + rng.uniform(1.0, 3.0))
    p = _new_actor(rng, index, "Pedestrian", "walk", path=Polyline(_arm_points(a, [r0, r1], [q, q])))
    p.go = rng.uniform(SIM_START, duration / 2)
    return p


def _standing_pedestrian(rng, j: Junction, index: int, side: float) -> Actor:
    a = j.arms[int(rng.integers(len(j.arms)))]
    xy = _arm_points(a, rng.uniform(11.0, 40.0), side * (j.opt.half_road + rng.uniform(0.8, 3.2)))[0]
    return _new_actor(rng, index, "Pedestrian", "stand",
                      pose0=(float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi))))


def _add_pedestrians(rng, j: Junction, actors: list, duration: float, ego_cross: list) -> None:
    """Pedestrians: 60 % cross (the first one, often, where and when the ego crosses), 25 % walk, 15 % stand."""
    o = j.opt
    for k in range(int(rng.integers(min(2, o.max_pedestrians), o.max_pedestrians + 1))):
        u, side = rng.random(), 1.0 if rng.random() < 0.5 else -1.0
        if u < 0.6:
            target = ego_cross[0] if k == 0 and ego_cross and rng.random() < 0.7 else None
            actors.append(_crossing_pedestrian(rng, j, len(actors), side, duration, target))
        elif u < 0.85:
            actors.append(_sidewalk_pedestrian(rng, j, len(actors), side, duration))
        else:
            actors.append(_standing_pedestrian(rng, j, len(actors), side))


def _speed_limits(j: Junction, a: Actor) -> np.ndarray:
    """(N,) speed limit along the path: desired speed, lateral acceleration, 8 m/s in the junction."""
    vd, *_, alat = a.driver
    vlim = np.minimum(vd, np.sqrt(alat / np.maximum(np.abs(a.path.kappa), 1e-4)))
    return np.where(j.in_junction(a.path.xy), np.minimum(vlim, 8.0), vlim)


def _conflict_zone(pa: Polyline, ma: Markers, wa: float, pb: Polyline, mb: Markers, wb: float):
    """Arc-length interval of route a (inside the stop lines) that comes near route b, or None."""
    A, B = pa.xy[ma.region], pb.xy[mb.region]                                   # (Na, 2), (Nb, 2)
    d = np.sqrt(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1)).min(axis=1)   # (Na,)
    near = d < (wa + wb) / 2 + 0.6
    if not near.any():
        return None
    s = pa.s[ma.region][near]
    return float(s.min()), float(s.max())


def _prepare(j: Junction, actors: list) -> None:
    """Speed limits, junction markers and pairwise conflict zones of every driving actor."""
    users = []
    for a in actors:
        if a.behaviour != "drive":
            continue
        a.v_lim = _speed_limits(j, a)
        a.markers = j.markers(a.path)
        if a.markers is not None:
            users.append(a)
    for i, a in enumerate(users):
        for b in users[i + 1:]:
            if a.arm_in == b.arm_in:
                continue                      # same approach lane: car following handles it
            za = _conflict_zone(a.path, a.markers, a.w, b.path, b.markers, b.w)
            if za is not None:
                a.zones[b.index] = za
                b.zones[a.index] = _conflict_zone(b.path, b.markers, b.w, a.path, a.markers, a.w) or za


def sample_scene(rng: np.random.Generator, index: int, junction: Junction, command: str, duration: float,
                 density: float = 1.0) -> Scene:
    """Sample the actors of a scene on a given junction (the ego first)."""
    if command not in COMMANDS:
        raise ValueError(f"command must be one of {COMMANDS}, got {command!r}")
    ego, variant, d0 = _make_ego(rng, junction, command, duration)
    actors = [ego]
    _add_parked(rng, junction, actors, density)
    eta = (d0 + 2.0 * ego.v) / max(ego.v, 1.0) + 1.0            # seconds from SIM_START to the stop line
    _add_cross_traffic(rng, junction, actors, ego, eta, density)
    _add_lane_traffic(rng, junction, actors, density)
    _add_inflow(rng, junction, actors, duration, density)
    m = junction.markers(ego.path)
    ego_cross = []
    if m is not None and m.crossings:                 # the ego reaches a crosswalk about (s0 - s_wait) / 5 s later
        a, s0, _, _ = m.crossings[-1] if rng.random() < 0.5 else m.crossings[0]
        ego_cross = [(a, SIM_START + eta + (s0 - m.s_wait) / 5.0)]
    _add_pedestrians(rng, junction, actors, duration, ego_cross)
    if len(actors) >= IDS_PER_SCENE:
        raise ValueError(f"scene {index}: {len(actors)} actors exceed the id block of {IDS_PER_SCENE}")
    _prepare(junction, actors)
    return Scene(index, junction, command, variant, ego.arm_in, actors, duration)


# --------------------------------------------------------------------------- simulation
class _Snapshot:
    """Footprint circles of all live actors at one step (obstacle queries)."""

    def __init__(self, live: list):
        centres, radii, owner, vel = [], [], [], []
        for a in live:
            x, y, yaw = a.pose()
            n = max(1, int(math.ceil(a.l / a.w - 0.2)))
            offs = (np.arange(n) + 0.5) * a.l / n - a.l / 2
            c, s = math.cos(yaw), math.sin(yaw)
            centres.append(np.column_stack([x + offs * c, y + offs * s]))
            radii += [math.hypot(a.l / (2 * n), a.w / 2)] * n
            owner += [a.index] * n
            vel += [(a.v * c, a.v * s)] * n
        self.centres = np.concatenate(centres) if centres else np.zeros((0, 2))  # (M, 2)
        self.radii = np.array(radii)                                            # (M,)
        self.owner = np.array(owner, dtype=np.int64)                            # (M,)
        self.vel = np.array(vel).reshape(-1, 2)                                 # (M, 2)


def _leader(a: Actor, snap: _Snapshot):
    """(gap m, speed along our path m/s) of the first obstacle on the path ahead, or None."""
    lo, hi = a.s + 0.25 * a.l, a.s + max(30.0, 4.0 * a.v + 15.0)
    i0, i1 = np.searchsorted(a.path.s, [lo, hi])
    pts = a.path.xy[i0:i1:2]                                                   # (K, 2) every metre
    keep = snap.owner != a.index
    if not len(pts) or not keep.any():
        return None
    centres, reach = snap.centres[keep], snap.radii[keep] + a.w / 2 + 0.25
    hit = ((pts[:, None, :] - centres[None]) ** 2).sum(-1) < reach[None] ** 2  # (K, M)
    rows = np.flatnonzero(hit.any(axis=1))
    if not rows.size:
        return None
    k = rows[0]
    m = np.flatnonzero(hit[k])[0]
    s_hit = a.path.s[i0 + 2 * k]
    yaw = float(np.interp(s_hit, a.path.s, a.path.yaw))
    v_lead = max(0.0, float(snap.vel[keep][m] @ (math.cos(yaw), math.sin(yaw))))
    return s_hit - a.front, v_lead


def _ped_threat(p: Actor, arm: int, q_route: float, width: float, j: Junction) -> bool:
    """Is pedestrian p on (or stepping onto) arm's crosswalk and not yet past a route at lateral q_route?"""
    if p.cross_arm != arm or p.s < p.cross_s[0] - 2.0 or p.s > p.cross_s[1]:
        return False
    x, y, _ = p.pose()
    q = float(j.on_arm(np.array([[x, y]]), arm)[1][0])
    ahead = p.cross_dir * (q - q_route)               # > 0 once past the route
    return -(width / 2 + 4.0) <= ahead <= width / 2 + 0.8    # within 4 m of the lane and not past it


def _obstacles(j: Junction, a: Actor, snap: _Snapshot, allowed: set, peds: list) -> list:
    """(gap, leader speed, jam gap) of everything the driver must not run into."""
    obs = []
    lead = _leader(a, snap)
    if lead is not None:
        obs.append((lead[0], lead[1], a.driver[4]))
    m = a.markers
    if m is not None and not a.entered and a.index not in allowed:
        obs.append((m.s_wait - a.front, 0.0, 0.5))
    if m is not None:
        for arm, s0, _, q in m.crossings:
            committed = a.front + a.v ** 2 / 8.0 > s0 - 0.5        # cannot stop at 4 m/s^2 any more
            if a.front < s0 - 0.3 and s0 - a.front < 40.0 and not committed and \
                    any(_ped_threat(p, arm, q, a.w, j) for p in peds):
                obs.append((s0 - 0.8 - a.front, 0.0, 0.5))
    if a.stop_s is not None:
        obs.append((a.stop_s - a.s, 0.0, 0.3))
    return obs


def _idm(v: float, v0: float, gap: float, v_lead: float, driver: tuple, s0: float) -> float:
    """Intelligent Driver Model acceleration towards an obstacle ``gap`` metres ahead."""
    _, amax, b, T, _, _ = driver
    s_star = s0 + max(0.0, v * T + v * (v - v_lead) / (2 * math.sqrt(amax * b)))
    return amax * (1 - (v / v0) ** 4 - (s_star / max(gap, 0.05)) ** 2)


def _target_speed(a: Actor) -> float:
    """Speed the driver may have now to meet every speed limit ahead with comfortable braking."""
    i0 = int(np.searchsorted(a.path.s, a.s))
    i1 = min(i0 + 100, len(a.path.s))
    if i0 >= i1:
        return float(a.v_lim[-1])
    ds = np.maximum(a.path.s[i0:i1] - a.s, 0.0)
    return float(np.min(np.sqrt(a.v_lim[i0:i1] ** 2 + 2 * a.driver[2] * ds)))


def _accel(j: Junction, a: Actor, snap: _Snapshot, allowed: set, peds: list) -> float:
    v0 = max(_target_speed(a), 0.5)
    acc = a.driver[1] * (1 - (a.v / v0) ** 4)
    for gap, v_lead, s0 in _obstacles(j, a, snap, allowed, peds):
        acc = min(acc, _idm(a.v, v0, gap, v_lead, a.driver, s0))
    return float(np.clip(acc, -7.0, a.driver[1]))


def _front_most(a: Actor, drivers: list) -> bool:
    """No other waiting vehicle of the same approach lane is closer to the stop line."""
    d = a.markers.s_wait - a.front
    return not any(b is not a and b.arm_in == a.arm_in and b.markers is not None and not b.entered
                   and b.markers.s_wait - b.front < d for b in drivers)


def _gap_free(ego: Actor, drivers: list, gap_s: float) -> bool:
    """The expert's extra caution: no conflicting vehicle reaches its stop line within ``gap_s``."""
    for b in drivers:
        if b.index in ego.zones and not b.entered and b.request_time is None and b.v > 1.0:
            if (b.markers.s_wait - b.front) / b.v < gap_s:
                return False
    return True


def _update_requests(drivers: list, t: float, gap_s: float) -> None:
    """Vehicles near the stop line claim the junction (first come, first served)."""
    for a in drivers:
        m = a.markers
        if m is None or a.entered or a.request_time is not None or m.s_wait - a.front > 30.0:
            continue
        if _front_most(a, drivers) and (not a.is_ego or _gap_free(a, drivers, gap_s)):
            a.request_time = t


def _permissions(drivers: list) -> set:
    """Indices of claimants that may enter: no earlier conflicting claim, no conflicting vehicle inside."""
    reqs = sorted((a for a in drivers if a.request_time is not None and not a.entered),
                  key=lambda a: (a.request_time, a.index))
    rank = {a.index: k for k, a in enumerate(reqs)}
    by_index = {a.index: a for a in drivers}
    allowed = set()
    for a in reqs:
        blocked = False
        for bi in a.zones:
            b = by_index.get(bi)
            if b is None:
                continue
            inside = b.entered and b.rear <= b.zones[a.index][1]
            if inside or rank.get(bi, len(reqs)) < rank[a.index]:
                blocked = True
                break
        if not blocked:
            allowed.add(a.index)
    return allowed


def _walk(p: Actor, snap: _Snapshot, t: float, dt: float) -> None:
    """Pedestrian step: walk unless a moving vehicle occupies the next metre of the path."""
    if t < p.go or p.s >= p.path.length:
        p.v = 0.0
        return
    x, y, _ = p.path.pose(p.s + 1.2)
    moving = (snap.owner != p.index) & (np.hypot(snap.vel[:, 0], snap.vel[:, 1]) > 1.0)
    d = np.hypot(snap.centres[moving, 0] - x, snap.centres[moving, 1] - y)
    blocked = bool((d < snap.radii[moving] + 0.4).any())
    p.v = 0.0 if blocked else p.driver[0]
    p.s = min(p.s + p.v * dt, p.path.length)


def _activate(actors: list, t: float) -> None:
    """Inflow vehicles appear at their lane start when it is free (else half a second later)."""
    for a in actors:
        if a.behaviour != "drive" or a.appeared or a.done or t < a.appear:
            continue
        x0, y0 = a.path.xy[0]
        busy = any(b.alive() and math.hypot(b.pose()[0] - x0, b.pose()[1] - y0) < 20.0 for b in actors)
        if busy:
            a.appear = t + 0.5
        else:
            a.appeared = True


def _step(j: Junction, actors: list, t: float, dt: float) -> None:
    live = [a for a in actors if a.alive()]
    snap = _Snapshot(live)
    drivers = [a for a in live if a.behaviour == "drive"]
    peds = [a for a in live if a.behaviour == "walk"]
    for a in drivers:
        a.entered = a.entered or (a.markers is not None and a.front > a.markers.s_wait)
    _update_requests(drivers, t, j.opt.ego_gap_s)
    allowed = _permissions(drivers)
    acc = [_accel(j, a, snap, allowed, peds) for a in drivers]
    for a, acc_a in zip(drivers, acc):
        v_new = max(0.0, a.v + acc_a * dt)
        a.s += 0.5 * (a.v + v_new) * dt
        a.v = v_new
        if a.s >= a.path.length - 0.5:
            a.s = min(a.s, a.path.length)
            a.done = not a.is_ego
    for p in peds:
        _walk(p, snap, t, dt)


@dataclass
class Recording:
    """Poses of every actor on the simulation grid; :meth:`state` interpolates any time.

    Attributes:
        t0, dt: first time and step, seconds. x, y, yaw, v: (A, S) float64 local-frame
        poses (m, rad) and speeds (m/s). alive: (A, S) bool. ego_s: (S,) ego arc length.
    """

    t0: float
    dt: float
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    alive: np.ndarray
    ego_s: np.ndarray

    def state(self, t: float):
        """(x, y, yaw, alive) of every actor at time t (linear interpolation), each (A,)."""
        f = (t - self.t0) / self.dt
        k = int(np.clip(math.floor(f), 0, self.x.shape[1] - 2))
        u = float(np.clip(f - k, 0.0, 1.0))
        x = (1 - u) * self.x[:, k] + u * self.x[:, k + 1]
        y = (1 - u) * self.y[:, k] + u * self.y[:, k + 1]
        yaw = self.yaw[:, k] + u * wrap_angle(self.yaw[:, k + 1] - self.yaw[:, k])
        alive = self.alive[:, k] & (self.alive[:, k + 1] | (u == 0.0))
        return x, y, wrap_angle(yaw), alive

    def time_of(self, mask: np.ndarray) -> float:
        """First recorded time where ``mask`` (S,) holds; inf if never."""
        idx = np.flatnonzero(mask)
        return float(self.t0 + idx[0] * self.dt) if idx.size else math.inf


def simulate(scene: Scene, t_end: float, dt: float = FRAME_DT) -> Recording:
    """Run the traffic of a scene from SIM_START to ``t_end`` seconds."""
    n = int(round((t_end - SIM_START) / dt)) + 1
    A = len(scene.actors)
    rec = Recording(SIM_START, dt, *(np.zeros((A, n)) for _ in range(4)), np.zeros((A, n), dtype=bool),
                    np.zeros(n))
    for k in range(n):
        t = SIM_START + k * dt
        _activate(scene.actors, t)
        for i, a in enumerate(scene.actors):
            rec.x[i, k], rec.y[i, k], rec.yaw[i, k] = a.pose()
            rec.v[i, k], rec.alive[i, k] = a.v, a.alive()
        rec.ego_s[k] = scene.actors[0].s
        _step(scene.junction, scene.actors, t, dt)
    return rec


def ego_timing(scene: Scene, rec: Recording) -> dict:
    """When the ego enters and leaves the junction, and when it comes to its final stop (seconds)."""
    ego = scene.actors[0]
    out = {"enter_s": math.inf, "exit_s": math.inf, "stop_s": math.inf}
    m = scene.junction.markers(ego.path)
    if m is not None:
        out["enter_s"] = rec.time_of(rec.ego_s + ego.l / 2 >= m.s_in)
        out["exit_s"] = rec.time_of(rec.ego_s - ego.l / 2 >= m.s_out)
    if ego.stop_s is not None:
        out["stop_s"] = rec.time_of((rec.ego_s >= ego.stop_s - 2.0) & (rec.v[0] < 0.05))
    return out


def _lateness(scene: Scene, timing: dict) -> float:
    """Seconds by which the ego misses its schedule (0 = the manoeuvre fits a 5 s future window)."""
    d = scene.duration
    if scene.variant == "stop_before":
        return max(0.0, timing["stop_s"] - (d - 2.0))
    late = max(0.0, timing["enter_s"] - (d - 6.0)) + max(0.0, timing["exit_s"] - (d - 2.0))
    if scene.variant == "stop_after":
        late += max(0.0, timing["stop_s"] - d)
    return min(late, 1e6)


# --------------------------------------------------------------------------- LiDAR
def ego_beam_dirs(opt: SynthOptions) -> np.ndarray:
    """(R, 3) float32 unit ray directions of the roof LiDAR in its own frame (x forward)."""
    el = np.radians(np.linspace(*opt.ego_elevation_deg, opt.ego_beams))
    az = np.radians(np.arange(0.0, 360.0, opt.ego_az_step_deg))
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3).astype(np.float32)


def rsu_beam_dirs(opt: SynthOptions) -> np.ndarray:
    """(R, 3) float32 ray directions of the pole LiDAR: beams spaced evenly in log ground distance.

    Most beams look down and meet the ground from 4 m to 1.2 x the range out; a tenth look
    slightly up (to 3 deg) for tall vehicles and facades.
    """
    n_up = max(1, opt.rsu_beams // 10)
    ground = np.geomspace(4.0, 1.2 * opt.rsu_range, opt.rsu_beams - n_up)
    el = np.concatenate([-np.arctan(opt.rsu_height / ground), np.radians(np.linspace(-0.5, 3.0, n_up))])
    az = np.radians(np.arange(-opt.rsu_fov_deg / 2, opt.rsu_fov_deg / 2 + 1e-9, opt.rsu_az_step_deg))
    E, A = np.meshgrid(np.sort(el), az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3).astype(np.float32)


def ray_box_distances(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Entry distance of every ray into every yaw-rotated box (slab test); inf where it misses.

    Args:
        origin: (3,) ray origin outside the boxes; dirs: (R, 3) unit directions;
        boxes: (B, 7) cx, cy, cz, l, w, h, yaw (same frame as the rays).
    Returns:
        (B, R) float32 metres.
    """
    boxes = boxes.astype(np.float32)
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])                        # (B, 1)
    rel = (origin.astype(np.float32)[None, :] - boxes[:, :3])                  # (B, 3)
    o = (c[:, 0] * rel[:, 0] + s[:, 0] * rel[:, 1], -s[:, 0] * rel[:, 0] + c[:, 0] * rel[:, 1], rel[:, 2])
    d = (c * dirs[None, :, 0] + s * dirs[None, :, 1], -s * dirs[None, :, 0] + c * dirs[None, :, 1],
         np.broadcast_to(dirs[None, :, 2], (len(boxes), len(dirs))))        # 3 x (B, R)
    t_near = np.full((len(boxes), len(dirs)), -np.inf, dtype=np.float32)
    t_far = np.full_like(t_near, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / np.where(np.abs(d[k]) < 1e-9, np.float32(1e-9), d[k])
            half = boxes[:, 3 + k:4 + k] / 2
            t1, t2 = (-half - o[k][:, None]) * inv, (half - o[k][:, None]) * inv
            t_near = np.maximum(t_near, np.minimum(t1, t2))
            t_far = np.minimum(t_far, np.maximum(t1, t2))
    return np.where((t_far >= t_near) & (t_near > 1e-3), t_near, np.inf)


def lidar_scan(origin: np.ndarray, yaw: float, dirs: np.ndarray, boxes: np.ndarray, intensity: np.ndarray,
               junction: Junction, rng: np.random.Generator, max_range: float):
    """Ray cast one sweep against the ground plane z = 0 and the boxes (local frame).

    Args:
        origin: (3,) sensor position; yaw: sensor heading (the sensor frame is level);
        dirs: (R, 3) directions in the sensor frame; boxes: (B, 7); intensity: (B,) 0-255
        mean return of each box; rng: sensor-noise generator; max_range: metres.
    Returns:
        points (N, 4) float32 x, y, z, intensity in the SENSOR frame, and hit (N,) int64:
        the box index of each return, -1 for the ground.
    """
    opt = junction.opt
    c, s = math.cos(yaw), math.sin(yaw)
    world_dirs = dirs @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]], dtype=np.float32)   # (R, 3)
    with np.errstate(divide="ignore"):
        t = np.where(world_dirs[:, 2] < -1e-6, -origin[2] / world_dirs[:, 2], np.inf).astype(np.float32)
    hit = np.full(len(dirs), -1, dtype=np.int64)
    reach = np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1]) - np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    near = np.flatnonzero(reach < max_range)
    if near.size:
        tb = ray_box_distances(origin, world_dirs, boxes[near])               # (B', R)
        kb = np.argmin(tb, axis=0)
        t_box = tb[kb, np.arange(len(dirs))]
        hit = np.where(t_box < t, near[kb], -1)
        t = np.minimum(t, t_box)
    keep = (t < max_range) & (rng.random(len(dirs)) >= opt.dropout)
    noise = rng.normal(0.0, opt.range_noise, len(dirs)).astype(np.float32)
    t, hit = (t + noise)[keep], hit[keep]
    xyz = dirs[keep] * t[:, None]                                            # (N, 3) sensor frame
    return np.column_stack([xyz, _intensity(origin, world_dirs[keep] * t[:, None], hit, intensity, junction,
                                            rng)]).astype(np.float32), hit


def _intensity(origin, offsets, hit, box_intensity, junction: Junction, rng) -> np.ndarray:
    """(N,) 0-255 return intensity by material: ground by asphalt/pavement/paint, boxes by class."""
    out = np.empty(len(hit), dtype=np.float32)
    ground = hit < 0
    mat = junction.ground_material(origin[None, :2] + offsets[ground, :2])
    mean, sigma = np.array(_GROUND_INTENSITY).T
    out[ground] = mean[mat] + sigma[mat] * rng.standard_normal(int(ground.sum()))
    out[~ground] = box_intensity[hit[~ground]] + 5.0 * rng.standard_normal(int((~ground).sum()))
    return np.clip(np.round(out), 0, 255)


# --------------------------------------------------------------------------- cameras
@dataclass
class Camera:
    """A pinhole camera: intrinsics ``K`` (3, 3) and ``local_to_camera`` (z forward, x right, y down)."""

    K: np.ndarray
    local_to_camera: Transform3D
    width: int
    height: int

    @property
    def position(self) -> np.ndarray:
        return self.local_to_camera.inverse().t


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) K of a square-pixel camera with the principal point at the image centre."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def camera_to_parent(position, yaw: float, pitch: float) -> Transform3D:
    """Camera pose in a parent frame (x forward, z up): heading ``yaw``, ``pitch`` down, radians."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    r = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return Transform3D(np.column_stack([r, np.cross(f, r), f]), np.asarray(position, dtype=np.float64))


def _clip(poly: np.ndarray, k: int, bound: float, above: bool) -> np.ndarray:
    """Sutherland-Hodgman: the part of a polygon with coordinate k >= bound (above) or <= bound."""
    out = []
    sign = 1.0 if above else -1.0
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        fp, fq = sign * (p[k] - bound), sign * (q[k] - bound)
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            out.append(p + (q - p) * (fp / (fp - fq)))
    return np.array(out).reshape(-1, poly.shape[1])


def project_polygon(cam: Camera, poly: np.ndarray) -> np.ndarray:
    """Local (P, 3) polygon -> image (Q, 2) pixels, clipped at z = 0.3 m and to a guard band."""
    pc = cam.local_to_camera.apply(poly)
    if pc[:, 2].max() <= 0.3:
        return np.zeros((0, 2))
    if pc[:, 2].min() < 0.3:
        pc = _clip(pc, 2, 0.3, True)
    uv = (pc @ cam.K.T)[:, :2] / pc[:, 2:3]
    W, H = cam.width, cam.height
    if uv[:, 0].min() < -W or uv[:, 0].max() > 2 * W or uv[:, 1].min() < -H or uv[:, 1].max() > 2 * H:
        for k, lo, hi in ((0, -W, 2 * W), (1, -H, 2 * H)):      # cv2 needs |coordinates| < 2^15
            uv = _clip(uv, k, lo, True) if len(uv) else uv
            uv = _clip(uv, k, hi, False) if len(uv) else uv
    return uv


def _fill(img: np.ndarray, cam: Camera, poly: np.ndarray, color) -> None:
    uv = project_polygon(cam, poly)
    if len(uv) >= 3:
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], color, cv2.LINE_AA, shift=4)


def box_corners(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a (7,) box: c + Rz(yaw) (+-l/2, +-w/2, +-h/2), bottom four first."""
    c, s = math.cos(box[6]), math.sin(box[6])
    local = _BOX_SIGNS * box[3:6] / 2
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ R.T + box[:3]


def _box_distance(p: np.ndarray, box: np.ndarray) -> float:
    """Distance from point p (3,) to the nearest point of a box."""
    c, s = math.cos(box[6]), math.sin(box[6])
    d = p - box[:3]
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    return float(np.linalg.norm(local - np.clip(local, -box[3:6] / 2, box[3:6] / 2)))


def _draw_box(img: np.ndarray, cam: Camera, box: np.ndarray, color) -> None:
    """Filled visible faces of a box, shaded by a fixed sun direction, with darker edges."""
    corners = box_corners(box)
    c, s = math.cos(box[6]), math.sin(box[6])
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    eye = cam.position
    for idx, normal in _BOX_FACES:
        face = corners[list(idx)]
        n = R @ np.array(normal, dtype=np.float64)
        if n @ (face.mean(0) - eye) >= 0:                      # back face
            continue
        shade = 0.55 + 0.45 * max(0.0, float(n @ _LIGHT))
        _fill(img, cam, face, tuple(int(v * shade) for v in color))
        uv = project_polygon(cam, face)
        if len(uv) >= 3:
            edge = tuple(int(v * shade * 0.6) for v in color)
            cv2.polylines(img, [np.round(uv * 16).astype(np.int32)], True, edge, 1, cv2.LINE_AA, shift=4)


def ground_layers(j: Junction) -> list[tuple[np.ndarray, tuple]]:
    """Ground polygons (local, z = 0) in drawing order: pavement, roads, lane marks, crosswalks."""
    o = j.opt
    L, hw, w = o.arm_length, o.half_road, o.lane_width
    r0, r1 = o.crosswalk_r
    far = L + 30.0
    polys = [(np.array([[-far, -far], [far, -far], [far, far], [-far, far]]), _GROUND_COLORS["pavement"]),
             (j.junction_polygon(), _GROUND_COLORS["asphalt"])]
    for a in j.arms:
        polys.append((_arm_points(a, [o.junction_half, L, L, o.junction_half], [-hw, -hw, hw, hw]),
                      _GROUND_COLORS["asphalt"]))
        strips = [(0.1, 0.25, "yellow"), (-0.25, -0.1, "yellow"), (w - 0.075, w + 0.075, "white"),
                  (-w - 0.075, -w + 0.075, "white")]
        for q0, q1, col in strips:
            polys.append((_arm_points(a, [r1 + 1.0, L, L, r1 + 1.0], [q0, q0, q1, q1]), _GROUND_COLORS[col]))
        polys.append((_arm_points(a, [o.stop_r, o.stop_r + 0.4, o.stop_r + 0.4, o.stop_r], [0, 0, w, w]),
                      _GROUND_COLORS["white"]))
        for q0 in np.arange(-hw, hw - 1e-6, 1.2):
            q1 = min(q0 + 0.6, hw)
            polys.append((_arm_points(a, [r0, r1, r1, r0], [q0, q0, q1, q1]), _GROUND_COLORS["white"]))
    return [(np.column_stack([p, np.zeros(len(p))]), c) for p, c in polys]


def _sky(width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 sky gradient, deeper blue at the top."""
    u = np.linspace(0.0, 1.0, height)[:, None]
    top, horizon = np.array([110, 160, 225]), np.array([205, 222, 240])
    rows = (top * (1 - u) + horizon * u).astype(np.uint8)                    # (H, 3)
    return np.repeat(rows[:, None, :], width, axis=1)


def render(cam: Camera, layers: list, solids: list) -> np.ndarray:
    """(H, W, 3) uint8 RGB image: sky, ground layers, then boxes far to near (painter's order).

    Args:
        cam: the camera; layers: :func:`ground_layers`; solids: (box (7,), colour) pairs.
    """
    img = _sky(cam.width, cam.height)
    for poly, color in layers:
        _fill(img, cam, poly, color)
    eye = cam.position
    for box, color in sorted(solids, key=lambda bc: -_box_distance(eye, bc[0])):
        _draw_box(img, cam, box, color)
    return img


def box_2d(cam: Camera, box: np.ndarray) -> tuple[dict | None, int]:
    """Image bounding box of a 3-D box (clipped to the image) and its truncation flag (0/1)."""
    corners = cam.local_to_camera.apply(box_corners(box))                     # (8, 3)
    pts = [p for p in corners if p[2] > 0.3]
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for i, k in edges:
        p, q = corners[i], corners[k]
        if (p[2] > 0.3) != (q[2] > 0.3):
            pts.append(p + (q - p) * ((0.3 - p[2]) / (q[2] - p[2])))
    if not pts:
        return None, 0
    pc = np.array(pts)
    uv = (pc @ cam.K.T)[:, :2] / pc[:, 2:3]
    lo, hi = uv.min(0), uv.max(0)
    clo, chi = np.clip(lo, 0, [cam.width, cam.height]), np.clip(hi, 0, [cam.width, cam.height])
    if np.any(chi - clo <= 0):
        return None, 0
    trunc = int(len(pts) < 8 or np.any(clo != lo) or np.any(chi != hi))
    return {"xmin": float(clo[0]), "ymin": float(clo[1]), "xmax": float(chi[0]), "ymax": float(chi[1])}, trunc


# --------------------------------------------------------------------------- sensor rig
@dataclass
class Rig:
    """Sensor geometry shared by every frame of a scene."""

    ego_dirs: np.ndarray
    rsu_dirs: np.ndarray
    lidar_to_novatel: Transform3D
    ego_cam_to_lidar: Transform3D
    rsu_cam_to_lidar: Transform3D
    ego_K: np.ndarray
    rsu_K: np.ndarray
    layers: list


def make_rig(j: Junction) -> Rig:
    """Beam patterns, mounting transforms, intrinsics and ground layers of a scene."""
    o = j.opt
    return Rig(ego_beam_dirs(o), rsu_beam_dirs(o),
               Transform3D(np.eye(3), np.array([LIDAR_ON_NOVATEL[0], LIDAR_ON_NOVATEL[1], o.ego_lidar_height])),
               camera_to_parent([0.7, 0.0, -0.35], 0.0, math.radians(3.0)),
               camera_to_parent([0.2, 0.0, 0.3], 0.0, math.radians(20.0)),
               intrinsics(o.image_width, o.image_height, o.ego_hfov_deg),
               intrinsics(o.image_width, o.image_height, o.rsu_hfov_deg), ground_layers(j))


def ego_lidar_pose(x: float, y: float, yaw: float, opt: SynthOptions) -> Transform3D:
    """Ego LiDAR -> local frame for an ego box centre pose (x, y, yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = LIDAR_ON_NOVATEL
    return Transform3D.from_pose2d(x + c * dx - s * dy, y + s * dx + c * dy, yaw, opt.ego_lidar_height)


def rsu_lidar_pose(j: Junction) -> Transform3D:
    """RSU virtual LiDAR -> local frame (level, x into the junction)."""
    return Transform3D.from_pose2d(j.rsu_xy[0], j.rsu_xy[1], j.rsu_yaw, j.opt.rsu_height)


# --------------------------------------------------------------------------- timing and calibration
def _fresh_latency(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) fresh t_inf - t_veh: a scene base of 20-80 ms (a lag three times in four) plus slow
    AR(1) jitter (13 ms stationary sigma, 0.95 per frame), kept within 10-90 ms in magnitude."""
    sign = -1.0 if rng.random() < 0.75 else 1.0
    base, jitter, x = rng.uniform(0.02, 0.08), np.empty(n), 0.0
    for k in range(n):
        x = jitter[k] = 0.95 * x + rng.normal(0.0, 0.004)
    return sign * np.clip(base + jitter, 0.01, 0.09)


def infra_time_offsets(rng: np.random.Generator, n: int, stale_fraction: float) -> np.ndarray:
    """(n,) t_inf - t_veh in seconds for consecutive 10 Hz vehicle frames.

    Fresh frames follow :func:`_fresh_latency`: latency changes slowly, so consecutive 2 Hz
    keyframes keep infra frames 0.5 s apart. Stale episodes (0.8-2 s, about
    ``stale_fraction`` of the frames) drift to a lag of 150-600 ms at most 50 ms per frame,
    so infrastructure timestamps keep increasing by >= 50 ms.
    """
    # episodes average 14 frames of which about 12 lag >= 150 ms (the first ones ramp down)
    start = stale_fraction / max(1e-9, (1 - stale_fraction) * 12.0)
    fresh = _fresh_latency(rng, n)
    out, prev, left, target = np.empty(n), -math.inf, 0, 0.0
    for k in range(n):
        if left == 0 and rng.random() < start:
            left, target = int(rng.integers(8, 21)), -rng.uniform(0.15, 0.6)
        want = target if left > 0 else fresh[k]
        left = max(0, left - 1)
        prev = out[k] = max(want, prev - 0.05)
    return out


def calibration_errors(rng: np.random.Generator, n: int, fraction: float) -> list:
    """Per 10 Hz frame: None or (dx, dy, dyaw) of an injected virtuallidar_to_world error (m, m, rad)."""
    out = []
    for _ in range(n):
        if rng.random() < fraction:
            mag, ang = rng.uniform(0.5, 2.0), rng.uniform(-math.pi, math.pi)
            dyaw = math.radians(rng.uniform(1.0, 5.0)) * (1 if rng.random() < 0.5 else -1)
            out.append((mag * math.cos(ang), mag * math.sin(ang), dyaw))
        else:
            out.append(None)
    return out


def written_infra_calib(true_inf_to_world: Transform3D, veh_lidar_to_world: Transform3D, offset,
                        error=None) -> Transform3D:
    """The virtuallidar_to_world to write so that chain + offset gives the truth (format doc 4.4).

    ``T_world->veh(T_written p) + [dx, dy, 0] = T_world->veh(T_true p)`` requires shifting
    the true transform by ``-R_veh->world [dx, dy, 0]``. An injected ``error`` (dx, dy, dyaw)
    then rotates it about the sensor and shifts it in the world.
    """
    shift = veh_lidar_to_world.R @ np.array([offset[0], offset[1], 0.0])
    T = Transform3D(true_inf_to_world.R, true_inf_to_world.t - shift)
    if error is None:
        return T
    ex, ey, dyaw = error
    Rz = Transform3D.from_pose2d(0.0, 0.0, dyaw).R
    return Transform3D(Rz @ T.R, T.t + np.array([ex, ey, 0.0]))


def _scene_offset(rng, fraction: float):
    """A scene's base system_error_offset (dx, dy) in metres, or None."""
    if rng.random() >= fraction:
        return None
    mag, ang = rng.uniform(0.1, 0.8), rng.uniform(-math.pi, math.pi)
    return mag * math.cos(ang), mag * math.sin(ang)


# --------------------------------------------------------------------------- labels
@dataclass
class SceneIds:
    """Per-actor track ids of the three id spaces, and the token namespace of a scene."""

    veh: list
    inf: list
    coop: list
    seed: int
    index: int

    @staticmethod
    def make(rng, seed: int, index: int, n: int) -> "SceneIds":
        base = 1 + IDS_PER_SCENE * index
        ids = [[f"{base + int(k):06d}" for k in rng.permutation(IDS_PER_SCENE - 1)[:n]] for _ in range(3)]
        return SceneIds(*ids, seed, index)

    def token(self, side: str, frame_id: str, actor: int) -> str:
        return str(uuid.uuid3(_TOKEN_NS, f"{self.seed}/{self.index}/{side}/{frame_id}/{actor}"))


def _actor_boxes(actors: list, x, y, yaw, alive, skip: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(K,) actor indices and (K, 7) boxes of the live actors at one time (local frame)."""
    idx = np.array([i for i in range(len(actors)) if alive[i] and i != skip], dtype=np.int64)
    boxes = np.array([[x[i], y[i], actors[i].h / 2, actors[i].l, actors[i].w, actors[i].h, yaw[i]]
                      for i in idx]).reshape(-1, 7)
    return idx, boxes


def _occlusion(n_points: int) -> int:
    """DAIR occluded_state from the return count: 0 (>= 40), 1 (>= 10), 2 (fewer)."""
    return 0 if n_points >= 40 else 1 if n_points >= 10 else 2


def _alpha(cam: Camera, box: np.ndarray) -> float:
    """KITTI observation angle: rotation_y minus the viewing ray angle, in the camera frame."""
    T = cam.local_to_camera
    centre = T.apply(box[None, :3])[0]
    heading = T.R @ np.array([math.cos(box[6]), math.sin(box[6]), 0.0])
    ry = math.atan2(-heading[2], heading[0])
    return float(wrap_angle(ry - math.atan2(centre[0], centre[2])))


def side_labels(scene: Scene, sensor_to_local: Transform3D, cam: Camera, idx: np.ndarray, boxes: np.ndarray,
                hits: np.ndarray, max_range: float, track_ids: list, token) -> dict[int, Box3D]:
    """Boxes of actors with >= min_label_points returns within ``max_range``, in the sensor frame.

    Args:
        idx, boxes: live actors and their (K, 7) local boxes; hits: (N,) index into them
        (-1 ground, >= K static objects); track_ids: per-actor track id of this side;
        token: callable actor index -> token.
    Returns:
        actor index -> Box3D.
    """
    counts = np.bincount(hits[(hits >= 0) & (hits < len(idx))], minlength=len(idx))
    to_sensor = sensor_to_local.inverse()
    out = {}
    for k, i in enumerate(idx):
        if counts[k] < max(1, scene.junction.opt.min_label_points):
            continue
        centre = to_sensor.apply(boxes[k:k + 1, :3])[0]
        if math.hypot(centre[0], centre[1]) > max_range:
            continue
        a = scene.actors[i]
        box2d, trunc = box_2d(cam, boxes[k])
        extra = {"truncated_state": trunc, "occluded_state": _occlusion(int(counts[k])),
                 "alpha": _alpha(cam, boxes[k]) if box2d else 0.0,
                 "2d_box": box2d or {"xmin": 0.0, "ymin": 0.0, "xmax": 0.0, "ymax": 0.0}}
        yaw = float(wrap_angle(boxes[k, 6] - sensor_to_local.yaw))
        out[int(i)] = Box3D(a.type, track_ids[i], *map(float, centre), a.l, a.w, a.h, yaw, token(int(i)), extra)
    return out


def cooperative_labels(scene: Scene, veh: dict, inf: dict, ids: SceneIds, veh_to_local: Transform3D,
                       state, frames: tuple) -> list[Box3D]:
    """Union of both sides' labelled actors, true poses at the vehicle time, vehicle-LiDAR frame.

    Args:
        veh, inf: actor index -> Box3D of the two sides (inf posed at the infra time);
        state: (x, y, yaw, alive) at the vehicle point-cloud time; frames: (vehicle frame,
        infra frame, vehicle pc timestamp, infra pc timestamp) strings.
    """
    x, y, yaw, alive = state
    to_veh = veh_to_local.inverse()
    out = []
    for i in sorted(set(veh) | set(inf)):
        if i == 0 or not alive[i]:
            continue
        a = scene.actors[i]
        centre = to_veh.apply(np.array([[x[i], y[i], a.h / 2]]))[0]
        side = "coop" if i in veh and i in inf else "veh" if i in veh else "inf"
        vb, ib = veh.get(i), inf.get(i)
        ref = vb or ib
        extra = {k: ref.extra[k] for k in ("truncated_state", "occluded_state", "alpha", "2d_box")}
        extra.update({"from_side": side, "veh_frame_id": frames[0], "inf_frame_id": frames[1],
                      "veh_pointcloud_timestamp": frames[2], "inf_pointcloud_timestamp": frames[3],
                      "veh_track_id": vb.track_id if vb else "-1", "inf_track_id": ib.track_id if ib else "-1",
                      "veh_token": vb.token if vb else "-1", "inf_token": ib.token if ib else "-1"})
        rel_yaw = float(wrap_angle(yaw[i] - veh_to_local.yaw))
        out.append(Box3D(a.type, ids.coop[i], *map(float, centre), a.l, a.w, a.h, rel_yaw, ref.token, extra))
    return out


# --------------------------------------------------------------------------- frames
def _solids(scene: Scene, idx: np.ndarray, boxes: np.ndarray, with_pole: bool) -> list:
    """(box, colour) pairs drawn by a camera: actors, buildings and optionally the pole."""
    j = scene.junction
    out = [(boxes[k], scene.actors[i].color) for k, i in enumerate(idx)]
    out += [(b, tuple(int(v) for v in c)) for b, c in zip(j.buildings, j.building_colors)]
    if with_pole:
        out.append((j.pole_box(), (120, 120, 125)))
    return out


def _static_boxes(j: Junction, with_pole: bool) -> tuple[np.ndarray, np.ndarray]:
    """(S, 7) static boxes a LiDAR sees (buildings, pole) and their (S,) intensities."""
    boxes = [j.buildings] + ([j.pole_box()[None]] if with_pole else [])
    intens = [np.full(len(j.buildings), 70.0)] + ([np.array([140.0])] if with_pole else [])
    return np.concatenate(boxes), np.concatenate(intens)


def _sweep(scene: Scene, rig_dirs, pose: Transform3D, state, skip, rng, max_range, with_pole):
    """One LiDAR sweep: (points, hits, live actor indices, their boxes)."""
    x, y, yaw, alive = state
    idx, boxes = _actor_boxes(scene.actors, x, y, yaw, alive, skip)
    static, s_int = _static_boxes(scene.junction, with_pole)
    all_boxes = np.concatenate([boxes, static])
    intens = np.concatenate([np.array([scene.actors[i].intensity for i in idx]), s_int])
    pts, hits = lidar_scan(pose.t, pose.yaw, rig_dirs, all_boxes, intens, scene.junction, rng, max_range)
    return pts, hits, idx, boxes


def vehicle_frame(scene: Scene, rig: Rig, rec: Recording, t: float, rng, ids: SceneIds, fid: str) -> dict:
    """Simulate the ego sensors at time t: points, image, labels and calibration."""
    o, j = scene.junction.opt, scene.junction
    state = rec.state(t)
    ex, ey, eyaw = state[0][0], state[1][0], state[2][0]
    lidar = ego_lidar_pose(ex, ey, eyaw, o)
    pts, hits, idx, boxes = _sweep(scene, rig.ego_dirs, lidar, state, 0, rng, o.ego_range, True)
    cam = Camera(rig.ego_K, (lidar @ rig.ego_cam_to_lidar).inverse(), o.image_width, o.image_height)
    labels = side_labels(scene, lidar, cam, idx, boxes, hits, o.ego_range, ids.veh,
                         lambda i: ids.token("veh", fid, i))
    return {"points": pts, "image": render(cam, rig.layers, _solids(scene, idx, boxes, True)), "labels": labels,
            "lidar_to_local": lidar, "state": state,
            "novatel_to_world": j.local_to_world @ Transform3D.from_pose2d(ex, ey, eyaw)}


def infra_frame(scene: Scene, rig: Rig, rec: Recording, t: float, rng, ids: SceneIds, fid: str) -> dict:
    """Simulate the RSU sensors at ITS time t (the ego is a visible actor here)."""
    o, j = scene.junction.opt, scene.junction
    state = rec.state(t)
    lidar = rsu_lidar_pose(j)
    pts, hits, idx, boxes = _sweep(scene, rig.rsu_dirs, lidar, state, None, rng, o.rsu_range, False)
    cam = Camera(rig.rsu_K, (lidar @ rig.rsu_cam_to_lidar).inverse(), o.image_width, o.image_height)
    labels = side_labels(scene, lidar, cam, idx, boxes, hits, o.rsu_range, ids.inf,
                         lambda i: ids.token("inf", fid, i))
    return {"points": pts, "image": render(cam, rig.layers, _solids(scene, idx, boxes, False)), "labels": labels,
            "true_to_world": j.local_to_world @ lidar}


# --------------------------------------------------------------------------- scenes and splits
def scene_plan(index: int) -> tuple[str, str]:
    """(junction kind, command) of scene ``index``: every 8 consecutive scenes cover all 8 pairs."""
    return JUNCTION_KINDS[(index // 4 + index) % 2], COMMANDS[index % 4]


def assign_splits(plans: list, val_fraction: float, seed: int) -> dict[str, list[int]]:
    """Scene indices per split; val greedily covers new junction kinds and commands first.

    A scene is moved to val only if train keeps every kind and command it had.
    """
    n = len(plans)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
    n_val = 0 if n < 2 or val_fraction == 0 else int(np.clip(round(val_fraction * n), 2 if n >= 8 else 1, n - 1))
    order = list(np.random.default_rng([seed, 7919]).permutation(n))
    val: list[int] = []
    for _ in range(n_val):
        train = [i for i in range(n) if i not in val]
        best, best_score = None, -1
        for i in order:
            if i in val:
                continue
            rest = [plans[k] for k in train if k != i]
            keeps = {p[0] for p in rest} >= {plans[k][0] for k in train} and \
                {p[1] for p in rest} >= {plans[k][1] for k in train}
            score = (plans[i][0] not in {plans[k][0] for k in val}) + (plans[i][1] not in {plans[k][1] for k in val})
            score += 10 * keeps
            if score > best_score:
                best, best_score = i, score
        val.append(best)
    return {"train": sorted(i for i in range(n) if i not in val), "val": sorted(int(i) for i in val)}


def build_scene(seed: int, index: int, duration: float, opt: SynthOptions):
    """Junction, actors and traffic recording of scene ``index`` (re-sampled until the ego is on time).

    Returns:
        (scene, recording, ego timing dict, attempts used).
    """
    rng = np.random.default_rng([seed, index])
    kind, command = scene_plan(index)
    junction = build_junction(kind, rng, opt, f"synth_{kind}_{index:02d}")
    best = None
    for attempt in range(opt.attempts):
        density = opt.traffic_density * 0.7 ** attempt
        scene = sample_scene(rng, index, junction, command, duration, density)
        rec = simulate(scene, duration + SIM_TAIL)
        timing = ego_timing(scene, rec)
        late = _lateness(scene, timing)
        if best is None or late < best[0]:
            best = (late, scene, rec, timing, attempt + 1)
        if late == 0.0:
            break
    return best[1], best[2], best[3], best[4]


@dataclass
class _Counters:
    vehicle: int = 0
    infra: int = 0


@dataclass
class SceneTiming:
    """Per 10 Hz frame draws of a scene: infra time offsets (s), injected calibration errors,
    the base system_error_offset (m, or None) and the scene's first timestamp (us)."""

    dts: np.ndarray
    errors: list
    base_offset: tuple | None
    base_us: int

    @staticmethod
    def draw(seed: int, index: int, n10: int, opt: SynthOptions) -> "SceneTiming":
        # a generator of its own, so timing draws never shift the traffic of the scene
        rng = np.random.default_rng([seed, 1_000_003 + index])
        return SceneTiming(infra_time_offsets(rng, n10, opt.stale_fraction),
                           calibration_errors(rng, n10, opt.calib_error_fraction),
                           _scene_offset(rng, opt.offset_fraction),
                           _BASE_TIME_US + index * 100_000_000 + int(rng.integers(0, 1_000_000)))


def _pair_meta(vfid: str, ifid: str, dt: float, offset, err) -> dict:
    cal = None if err is None else {"dx": round(err[0], 4), "dy": round(err[1], 4),
                                    "dyaw_deg": round(math.degrees(err[2]), 4)}
    return {"vehicle_frame": vfid, "infrastructure_frame": ifid, "dt_s": round(float(dt), 6),
            "system_error_offset": list(offset), "calib_error": cal}


def _write_pair(writer: SPDWriter, scene: Scene, rec: Recording, rig: Rig, ids: SceneIds, timing: SceneTiming,
                seed: int, k: int, fids: tuple[str, str]) -> tuple[dict, int, int]:
    """Simulate and write vehicle frame k, its infra partner, the pair and its cooperative labels.

    Returns:
        (pair metadata, vehicle points, infrastructure points).
    """
    j, o, idx = scene.junction, scene.junction.opt, scene.index
    (vfid, ifid), seq, t, dt = fids, f"{idx:04d}", k * FRAME_DT, float(timing.dts[k])
    fr_rng = np.random.default_rng([seed, idx, k])
    v_us = timing.base_us + int(round(t * 1e6)) + int(fr_rng.integers(-1500, 1501))
    i_us = timing.base_us + int(round((t + dt) * 1e6))
    offset = (0.0, 0.0) if timing.base_offset is None else \
        tuple(round(b + fr_rng.normal(0, 0.02), 2) for b in timing.base_offset)
    veh = vehicle_frame(scene, rig, rec, t, np.random.default_rng([seed, idx, k, 0]), ids, vfid)
    inf = infra_frame(scene, rig, rec, t + dt, np.random.default_rng([seed, idx, k, 1]), ids, ifid)
    writer.add_vehicle_frame(
        vfid, seq, points=veh["points"], image=veh["image"], K=rig.ego_K,
        lidar_to_camera=rig.ego_cam_to_lidar.inverse(), lidar_to_novatel=rig.lidar_to_novatel,
        novatel_to_world=veh["novatel_to_world"], labels=list(veh["labels"].values()),
        image_timestamp_us=(v_us + int(fr_rng.integers(10_000, 80_000))) // 1000 * 1000,
        pointcloud_timestamp_us=v_us, intersection=j.name, pcd_data=o.pcd_data)
    v2w = j.local_to_world @ veh["lidar_to_local"]
    writer.add_infra_frame(
        ifid, seq, points=inf["points"], image=inf["image"], K=rig.rsu_K,
        virtuallidar_to_camera=rig.rsu_cam_to_lidar.inverse(),
        virtuallidar_to_world=written_infra_calib(inf["true_to_world"], v2w, offset, timing.errors[k]),
        labels=list(inf["labels"].values()), image_timestamp_us=i_us + int(fr_rng.integers(-20, 21)) * 1000,
        pointcloud_timestamp_us=i_us, intersection=j.name, pcd_data=o.pcd_data)
    writer.add_pair(vfid, ifid, seq, offset)
    coop = cooperative_labels(scene, veh["labels"], inf["labels"], ids, veh["lidar_to_local"], veh["state"],
                              (vfid, ifid, str(v_us), str(i_us)))
    writer.add_cooperative_labels(vfid, coop)
    return _pair_meta(vfid, ifid, dt, offset, timing.errors[k]), len(veh["points"]), len(inf["points"])


def _write_scene(writer: SPDWriter, scene: Scene, rec: Recording, seed: int, keyframes_only: bool,
                 counters: _Counters, stats: dict) -> tuple[list, SceneIds]:
    """Render and write every frame of a scene; returns the per-pair metadata and the scene's ids.

    Vehicle frame ids are the 10 Hz frame counter; infra ids live in their own space
    (offset by 3 and a gap of 7 per scene), like the real dataset's separate numbering.
    """
    j = scene.junction
    n10 = int(round(scene.duration / FRAME_DT))
    timing = SceneTiming.draw(seed, scene.index, n10, j.opt)
    ids = SceneIds.make(np.random.default_rng([seed, 2_000_003 + scene.index]), seed, scene.index,
                        len(scene.actors))
    rig = make_rig(j)
    writer.add_map(j.name, j.map_data())
    meta = []
    for k in range(0, n10, KEYFRAME_STRIDE if keyframes_only else 1):
        fids = (f"{counters.vehicle + k:06d}", f"{counters.infra + k + 3:06d}")
        pair, n_veh, n_inf = _write_pair(writer, scene, rec, rig, ids, timing, seed, k, fids)
        meta.append(pair)
        stats["vehicle_points"].append(n_veh)
        stats["infra_points"].append(n_inf)
    counters.vehicle += n10
    counters.infra += n10 + 7
    return meta, ids


def _scene_meta(scene: Scene, timing: dict, attempts: int, ids: SceneIds, pairs: list) -> dict:
    j = scene.junction

    def finite(v):
        return None if math.isinf(v) else round(v, 3)
    actors = [{"index": a.index, "type": a.type, "behaviour": a.behaviour, "ego": a.is_ego,
               "veh_track_id": ids.veh[a.index], "inf_track_id": ids.inf[a.index],
               "coop_track_id": ids.coop[a.index]} for a in scene.actors]
    return {"sequence": f"{scene.index:04d}", "intersection": j.name, "junction": j.kind, "command": scene.command,
            "route": scene.variant, "ego_arm": scene.ego_arm, "arms": list(j.arms), "attempts": attempts,
            "ego_enter_junction_s": finite(timing["enter_s"]), "ego_exit_junction_s": finite(timing["exit_s"]),
            "ego_stopped_s": finite(timing["stop_s"]), "actors": actors, "pairs": pairs}


def _folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def synthesize(out_dir, scenes: int = 8, seed: int = 0, duration_s: float = 20.0, keyframes_only: bool = True,
               overwrite: bool = False, progress: bool = True, val_fraction: float = 0.25, **options) -> dict:
    """Simulate ``scenes`` cooperative scenes and write them in the V2X-Seq-SPD layout.

    Args:
        out_dir: output folder (must be empty or absent unless ``overwrite``).
        scenes: number of scenes (one sequence each). seed: master seed; scene i uses
            ``default_rng([seed, i])``. duration_s: seconds of 10 Hz frames per scene.
        keyframes_only: write only every 5th frame (the 2 Hz frames the model uses);
            frame ids and timestamps stay those of the 10 Hz stream (ids advance by 5).
        overwrite: replace an existing SPD layout in ``out_dir``.
        progress: tqdm progress bar over scenes.
        val_fraction: share of scenes in the "val" split (the rest are "train").
        **options: any :class:`SynthOptions` field (beams, ranges, image size, ...).
    Returns:
        Summary dict: out_dir, scenes, seed, frame and pair counts, commands and junction
        kinds per split, mean points per cloud, bytes written, per-scene ego timing.
    """
    opt = make_options(**options)
    if not 1 <= int(scenes) <= MAX_SCENES:
        raise ValueError(f"scenes must lie in [1, {MAX_SCENES}], got {scenes!r}")
    if not duration_s >= 1.0:
        raise ValueError(f"duration_s must be at least 1 s, got {duration_s!r}")
    plans = [scene_plan(i) for i in range(int(scenes))]
    split = assign_splits(plans, val_fraction, seed)
    writer = SPDWriter(out_dir, overwrite=overwrite, pcd_precision=opt.pcd_precision)
    counters, stats, metas = _Counters(), {"vehicle_points": [], "infra_points": []}, []
    for i in tqdm(range(int(scenes)), desc="synthesize", unit="scene", disable=not progress):
        scene, rec, timing, attempts = build_scene(seed, i, float(duration_s), opt)
        pairs, ids = _write_scene(writer, scene, rec, seed, keyframes_only, counters, stats)
        metas.append(_scene_meta(scene, timing, attempts, ids, pairs))
    writer.set_split({name: [f"{i:04d}" for i in idx] for name, idx in split.items()})
    root = Path(out_dir)
    meta = {"generator": "v2xwam_lite.data.synth", "seed": int(seed), "duration_s": float(duration_s),
            "keyframes_only": bool(keyframes_only), "options": _options_json(opt), "scenes": metas}
    (root / META_FILE).write_text(json.dumps(meta, indent=1))
    writer.finalize()
    return _summary(root, metas, split, stats, seed)


def _options_json(opt: SynthOptions) -> dict:
    return {f.name: list(v) if isinstance(v := getattr(opt, f.name), tuple) else v for f in fields(opt)}


def _summary(root: Path, metas: list, split: dict, stats: dict, seed: int) -> dict:
    def count(key, idx):
        out = {}
        for i in idx:
            out[metas[i][key]] = out.get(metas[i][key], 0) + 1
        return dict(sorted(out.items()))
    all_idx = range(len(metas))
    crossed = sum(m["ego_enter_junction_s"] is not None for m in metas if m["route"] != "stop_before")
    return {"out_dir": str(root), "scenes": len(metas), "seed": int(seed),
            "vehicle_frames": sum(len(m["pairs"]) for m in metas),
            "infrastructure_frames": sum(len(m["pairs"]) for m in metas), "pairs": sum(len(m["pairs"]) for m in metas),
            "commands": count("command", all_idx), "junctions": count("junction", all_idx),
            "split": {k: [f"{i:04d}" for i in v] for k, v in split.items()},
            "split_commands": {k: count("command", v) for k, v in split.items()},
            "split_junctions": {k: count("junction", v) for k, v in split.items()},
            "ego_crossed_junction": crossed,
            "mean_points": {"vehicle": float(np.mean(stats["vehicle_points"])),
                            "infrastructure": float(np.mean(stats["infra_points"]))},
            "bytes": _folder_bytes(root),
            "ego_timing": [{k: m[k] for k in ("sequence", "command", "route", "ego_enter_junction_s",
                                               "ego_exit_junction_s", "ego_stopped_s", "attempts")} for m in metas]}
