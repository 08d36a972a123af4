"""Driving: car following, right of way and yielding for every actor, and the privileged ego expert.

* Vehicles drive with the Intelligent Driver Model, slow down for curvature and for
  anything on their path, and give way at the junction first come first served: a vehicle
  claims the junction near the stop line and enters only when no conflicting vehicle
  claimed it earlier or is still inside it. Every vehicle yields to pedestrians on the
  crosswalks it crosses.
* The ego's expert is privileged: it reacts to the TRUE state of every actor, occluded or
  not, and in addition waits for conflicting vehicles that will reach the junction within
  ``ego_gap_s`` before claiming its turn. A scene is re-sampled (at most ``attempts``
  times) when the ego does not enter the junction 6 s before the scene ends
  (:func:`lateness`), so a 5 s future window covers the manoeuvre.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...geometry import wrap_angle
from .options import FRAME_DT, SIM_START
from .traffic import Actor, Scene
from .world import Junction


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


def activate_inflow(actors: list, t: float) -> None:
    """Inflow vehicles appear at their lane start when it is free (else half a second later).

    Called once per step before the actors' state is recorded (:func:`simulate`, and the
    closed-loop world, which steps the same traffic around a free ego).
    """
    for a in actors:
        if a.behaviour != "drive" or a.appeared or a.done or t < a.appear:
            continue
        x0, y0 = a.path.xy[0]
        busy = any(b.alive() and math.hypot(b.pose()[0] - x0, b.pose()[1] - y0) < 20.0 for b in actors)
        if busy:
            a.appear = t + 0.5
        else:
            a.appeared = True


def step_traffic(j: Junction, actors: list, t: float, dt: float) -> None:
    """One simulator step of ``dt`` at time ``t``, moving the actors in place.

    Every live actor's acceleration comes from one snapshot of all of them, then all move: vehicles
    update their junction claims and permissions and follow the IDM with the give-way and yielding
    rules; pedestrians walk unless blocked.
    """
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
        activate_inflow(scene.actors, t)
        for i, a in enumerate(scene.actors):
            rec.x[i, k], rec.y[i, k], rec.yaw[i, k] = a.pose()
            rec.v[i, k], rec.alive[i, k] = a.v, a.alive()
        rec.ego_s[k] = scene.actors[0].s
        step_traffic(scene.junction, scene.actors, t, dt)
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


def lateness(scene: Scene, timing: dict) -> float:
    """Seconds by which the ego misses its schedule (0 = the manoeuvre fits a 5 s future window)."""
    d = scene.duration
    if scene.variant == "stop_before":
        return max(0.0, timing["stop_s"] - (d - 2.0))
    late = max(0.0, timing["enter_s"] - (d - 6.0)) + max(0.0, timing["exit_s"] - (d - 2.0))
    if scene.variant == "stop_after":
        late += max(0.0, timing["stop_s"] - d)
    return min(late, 1e6)
