"""The actors of a scene and their starting state: vehicles, pedestrians, parked cars and the ego.

* Traffic: cars, vans, trucks, buses, cyclists and motorcyclists follow lane routes
  (approach lane -> junction lane -> exit lane); pedestrians cross on crosswalks, walk
  along sidewalks or stand; some vehicles park on the shoulder; more vehicles flow in at
  the arm ends during the scene (how they drive: :mod:`.expert`).
* Ego: a 4.084 m x 1.85 m car with one route command per scene (follow, left, right,
  stop; stop pulls over onto the shoulder before or after the junction).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .options import COMMANDS, EGO_SIZE, IDS_PER_SCENE, SIM_START, SynthOptions
from .world import Junction, Markers, Polyline, angle_of, arm_axes, arm_points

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
            "Cyclist": ((3.5, 5.5), 1.0, 1.5, 1.0, 1.5, 1.5),
            "Motorcyclist": ((8.0, 11.0), 2.0, 2.5, 1.0, 2.0, 2.5),
            "Ego": ((9.0, 11.0), 1.8, 2.0, 1.4, 2.0, 2.0)}


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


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
    def l(self) -> float:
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
    return Actor(index, cls, dims, behaviour, color, float(rng.uniform(*_CLASS_INTENSITY[cls])),
                 driver=driver, **kw)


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
    return [Actor(-1, "Car", (34.0, 3.0, 1.5), "parked", (0, 0, 0), 0.0,
                  pose0=(float(x), float(y), float(yaw)))]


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
        xy = arm_points(a, r, q)[0]
        yaw = angle_of(-arm_axes(a)[0] if incoming else arm_axes(a)[0])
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
    q0, q1 = (side * (o.half_road + 2.0 + rng.uniform(-1.2, 1.2)),
              -side * (o.half_road + 2.0 + rng.uniform(-1.2, 1.2)))
    return Polyline(arm_points(a, [rc + d_before, rc, rc, rc + d_after], [q0, q0, q1, q1]))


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
    p = _new_actor(rng, index, "Pedestrian", "walk", path=Polyline(arm_points(a, [r0, r1], [q, q])))
    p.go = rng.uniform(SIM_START, duration / 2)
    return p


def _standing_pedestrian(rng, j: Junction, index: int, side: float) -> Actor:
    a = j.arms[int(rng.integers(len(j.arms)))]
    xy = arm_points(a, rng.uniform(11.0, 40.0), side * (j.opt.half_road + rng.uniform(0.8, 3.2)))[0]
    return _new_actor(rng, index, "Pedestrian", "stand",
                      pose0=(float(xy[0]), float(xy[1]), float(rng.uniform(-math.pi, math.pi))))


def _add_pedestrians(rng, j: Junction, actors: list, duration: float, ego_cross: list) -> None:
    """Pedestrians: 60 % cross, 25 % walk, 15 % stand.

    The first crossing pedestrian often crosses where and when the ego does.
    """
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
    if m is not None and m.crossings:                 # the ego reaches a crosswalk
                                                      # about (s0 - s_wait) / 5 s later
        a, s0, _, _ = m.crossings[-1] if rng.random() < 0.5 else m.crossings[0]
        ego_cross = [(a, SIM_START + eta + (s0 - m.s_wait) / 5.0)]
    _add_pedestrians(rng, junction, actors, duration, ego_cross)
    if len(actors) >= IDS_PER_SCENE:
        raise ValueError(f"scene {index}: {len(actors)} actors exceed the id block of {IDS_PER_SCENE}")
    _prepare(junction, actors)
    return Scene(index, junction, command, variant, ego.arm_in, actors, duration)
