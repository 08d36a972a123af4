"""One closed-loop episode: what the loop asks of a policy, the step loop, the replay frames, the metrics.

:func:`run_episode` drives a scene of :mod:`.sim` with a :class:`Policy`: the simulator's expert
until the takeover, then at every 2 Hz keyframe the policy's :class:`Plan`, followed through
:func:`~v2xwam_lite.closedloop.sim.track_waypoint` by default, or another controller of :mod:`.control`
(the default one is documented in :mod:`.sim`).
The policies themselves are in :mod:`.policies`.

Metrics of one episode (:func:`episode_metrics`), over the policy's part (``takeover_s`` to the end):

* collision: the ego box (4.084 x 1.85 m) overlaps the oriented box of any live actor at a 0.1 s
  step (:func:`~v2xwam_lite.geometry.box_overlap_depth` > 0). The episode ends at its first collision;
  the other metrics are those of the trajectory driven until then.
* drivable-area violation: a corner of the ego box lies off the road surface (lanes, shoulders and
  the junction square: ``Junction.ground_material`` is not pavement) at some step.
* route completion: the fraction of the commanded route covered: arc length along the route from
  the takeover position to the goal (2 m before the pull-over stop point for ``stop`` routes, where
  ``expert.ego_timing`` counts the ego as stopped; else the point
  where the ego's rear is :data:`GOAL_PAST_JUNCTION` m past the junction exit), clipped to [0, 1].
  Only progress until the ego's centre first leaves its route by more than :data:`ROUTE_TOL` m counts:
  a departure (a wrong turn, driving off) ends the route.
* time to clear the junction: the first time (s, scene clock) at which the ego's rear has left the
  junction polygon along its route, before any departure; None when it never does (and for routes
  that stop before the junction).
* progress: metres along the route from the takeover position to the final one.
* max |jerk|: of the speed sampled at the 0.5 s planning period (third differences of position, so a
  cubic x = c t^3 gives 6 c); max |lateral acceleration|: speed times yaw rate at the 0.1 s step.

Keys added beside those (results written before them simply lack them):

* progress on route: metres along the route from the takeover position to the last step before the
  first departure (as route completion counts), clipped to [0, route length], the route length
  being what is left of the route at the takeover (``route_length_m``).
* route completed: the goal above was reached before any departure (route completion = 1): a turn
  or a crossing only once the ego's rear is :data:`GOAL_PAST_JUNCTION` m past the junction exit, so a
  turn route that stops at the junction is not completed.
* collision at fault / not at fault (:func:`collision_fault`), nuPlan's rule, from the geometry at
  the collision step: the ego is NOT at fault when it is stopped itself (speed below
  :data:`STOPPED_V`), nor when it is hit in its rear; it IS at fault when it hits a stopped actor,
  when the contact is at its front, and when the contact is at its side while the ego is not fully
  inside one lane (its four corners within half a lane width of one lane's centre line, that lane
  joined to its predecessors and successors); a side contact inside one lane is not its fault. The
  contact point is the mean of the vertices of the two boxes' overlap, in the ego's frame (u
  forward, v left): front when u / (l/2) >= |v| / (w/2), rear when -u / (l/2) >= |v| / (w/2), else
  side.

With ``reset_every`` (:func:`run_episode`) the ego is put back onto the logged state every N seconds;
``drift_m`` is the mean distance from the log just before each reset, ``drift_max_m`` the largest.
Each keyframe's plan is logged in ``Episode.keyframes``: t, mode_index, rho, first_waypoint, speed,
command (the model's own; None for policies without them).
"""
from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import ModelConfig
from ..data.synth.expert import Recording
from ..data.synth.options import FRAME_DT, KEYFRAME_STRIDE, SIM_START
from ..data.synth.traffic import Scene
from ..geometry import box_corners_2d, wrap_angle
from .control import make_controller
from .sim import (
    PLAN_DT,
    TAKEOVER_S,
    ClosedLoopWorld,
    EpisodeInputs,
    EpisodeSensors,
    KinematicLimits,
    destination_pose,
    route_position,
)

ROUTE_TOL = 2.5              # metres: route progress ends when the ego's centre is farther off its route
GOAL_PAST_JUNCTION = 10.0    # metres of route past the junction exit that complete a turn or a crossing
STOPPED_V = 0.1              # m/s: an actor (or the ego) slower than this counts as stopped


# --------------------------------------------------------------------------- what the loop asks
@dataclass
class Plan:
    """A policy's answer at one keyframe.

    Attributes:
        traj: (T, 2) waypoints at 0.5 s in the current ego-LiDAR frame, metres.
        occ: (X, Y) predicted occupancy, max over the first 3 s, or None.
        drivable: (X, Y) the input's drivable raster, or None.
        info: what the policy chose, for the keyframe log (mode_index, rho, command), or None.
    """

    traj: np.ndarray
    occ: np.ndarray | None = None
    drivable: np.ndarray | None = None
    info: dict | None = None


class Policy:
    """A driving policy: ``plan(episode)`` at every keyframe after the takeover.

    ``needs_sensors``: it reads the model batch (the episode writes and reads SPD keyframes).
    ``expert``: the simulator's own ego drives (``plan`` is never called).
    """

    name = "policy"
    needs_sensors = False
    expert = False

    def plan(self, episode: Episode) -> Plan:
        raise NotImplementedError(f"{type(self).__name__} must define plan()")

    def open_loop(self, batch: dict, gt: torch.Tensor) -> torch.Tensor:
        """(B, T, 2) plans on a collated batch of logged samples (open-loop L2)."""
        raise NotImplementedError(f"{type(self).__name__} must define open_loop()")


# --------------------------------------------------------------------------- episodes
@dataclass
class Episode:
    """One closed-loop run: the world, its sensors, and what the policy did.

    Attributes:
        world: the ClosedLoopWorld. sensors: EpisodeSensors or None. policy: the Policy.
        k: the current step index; t: its scene time. takeover_k: the first policy step.
        collision: (step, actor index) of the first collision, or None.
        frames: per keyframe, what a replay draws (when ``record_frames``).
        metrics: :func:`episode_metrics` once the episode ran.
        keyframes: per plan, the keyframe log (t, mode_index, rho, first_waypoint, speed, command).
        resets: per reset onto the log (``reset_every``), (t, distance from the log in metres).
        controller: the controller's name.
    """

    world: ClosedLoopWorld
    sensors: EpisodeSensors | None
    policy: Policy
    takeover_k: int
    k: int = 0
    collision: tuple | None = None
    frames: list = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    _dataset: EpisodeInputs | None = None
    keyframes: list = field(default_factory=list)
    resets: list = field(default_factory=list)
    controller: str = "waypoint"

    @property
    def t(self) -> float:
        return SIM_START + self.k * FRAME_DT

    def dataset(self, cfg: ModelConfig) -> EpisodeInputs:
        """The sample builder over the keyframes written so far (one per keyframe)."""
        if self.sensors is None:
            raise ValueError(f"policy {self.policy.name!r} reads the batch: run the episode with sensors")
        if self._dataset is None or self._dataset.specs[0].frame != self.sensors.frames[-1][0]:
            self._dataset = self.sensors.inputs(cfg)
        return self._dataset


def _steps_of(t: float) -> int:
    return int(round((t - SIM_START) / FRAME_DT))


def run_episode(scene: Scene, policy: Policy, *, seed: int, logged: Recording | None = None,
                takeover_s: float = TAKEOVER_S, duration: float | None = None, folder=None,
                write_sensors: bool | None = None, record_frames: bool = False, controller: str = "waypoint",
                reset_every: float | None = None) -> Episode:
    """Drive scene ``scene`` (its state at SIM_START) with ``policy`` from ``takeover_s`` to the end.

    Args:
        scene: from :func:`initial_scene` (not modified). seed: the scene's synth seed (sensor draws).
        logged: the logged expert run (needed with sensors: it gives the route's destination).
        takeover_s: scene time of the first policy step, on the 0.5 s keyframe grid.
        duration: seconds of scene clock (default the scene's).
        folder: where the keyframes are written (default a temporary folder, removed afterwards).
        write_sensors: write keyframes (default: when the policy reads the batch).
        record_frames: keep per-keyframe replay frames (plans, occupancy, actors and visibility).
        controller: "waypoint" (the default, :func:`~.sim.track_waypoint`) or "pursuit" (:mod:`.control`).
        reset_every: put the ego back onto the logged state (pose, speed, route position) every this
            many seconds after the takeover, a multiple of 0.5 s (needs ``logged``); None never.
    Returns:
        the Episode, with ``metrics`` filled in (and drift_m, drift_max_m, resets with ``reset_every``).
    """
    write = policy.needs_sensors if write_sensors is None else write_sensors
    if (write or policy.needs_sensors) and logged is None:
        raise ValueError(f"run_episode: policy {policy.name!r} with sensors needs the logged run "
                         "(logged=...)")
    takeover_k = _steps_of(takeover_s)
    if abs(takeover_s - SIM_START - takeover_k * FRAME_DT) > 1e-6 or takeover_k % KEYFRAME_STRIDE:
        raise ValueError(f"run_episode: takeover_s must lie on the 0.5 s keyframe grid, got {takeover_s}")
    if policy.needs_sensors and takeover_s < TAKEOVER_S - 1e-9:
        raise ValueError(f"run_episode: policy {policy.name!r} needs {TAKEOVER_S} s of history; "
                         f"takeover_s={takeover_s}")
    if duration is not None and not 0.0 < duration <= scene.duration:
        raise ValueError(f"run_episode: duration must lie in (0, {scene.duration}] s (the scene's), "
                         f"got {duration}")
    reset_steps = _reset_steps(reset_every, logged)
    world = ClosedLoopWorld(scene, duration)
    make_controller(controller, KinematicLimits.for_ego(world.ego))          # a bad name fails here
    tmp = None if folder is not None or not write else tempfile.mkdtemp(prefix="v2xwam_drive_")
    try:
        dest = destination_pose(scene, logged, scene.duration) if write else None
        sensors = EpisodeSensors(world, seed, folder or tmp, dest) if write else None
        ep = Episode(world, sensors, policy, takeover_k, controller=controller)
        _drive(ep, record_frames, reset_steps, logged)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    ep._dataset = None
    ep.metrics = episode_metrics(world, takeover_k, ep.k, ep.collision)
    if reset_steps is not None:
        drift = [d for _, d in ep.resets]
        ep.metrics.update(reset_every_s=float(reset_every), resets=len(drift),
                          drift_m=float(np.mean(drift)) if drift else None,
                          drift_max_m=float(np.max(drift)) if drift else None)
    return ep


def _reset_steps(reset_every, logged) -> int | None:
    """``reset_every`` seconds as a whole number of 0.5 s keyframes, in 0.1 s steps; None for None."""
    if reset_every is None:
        return None
    if logged is None:
        raise ValueError("run_episode: reset_every needs the logged run (logged=...)")
    n = float(reset_every) / PLAN_DT
    if not float(reset_every) > 0 or abs(n - round(n)) > 1e-6:
        raise ValueError(f"run_episode: reset_every must be a positive multiple of {PLAN_DT} s, "
                         f"got {reset_every}")
    if abs(logged.t0 - SIM_START) > 1e-9 or abs(logged.dt - FRAME_DT) > 1e-9:
        raise ValueError(f"run_episode: the logged run must start at {SIM_START} s with {FRAME_DT} s steps")
    return int(round(n)) * KEYFRAME_STRIDE


def _reset_to_log(ep: Episode, logged: Recording, k: int) -> None:
    """Put the ego at step k onto the logged state; note how far from it the ego was."""
    ego = ep.world.ego
    kk = min(k, logged.x.shape[1] - 1)
    x, y, yaw = float(logged.x[0, kk]), float(logged.y[0, kk]), float(logged.yaw[0, kk])
    ep.resets.append((ep.t, float(np.hypot(ego.free_pose[0] - x, ego.free_pose[1] - y))))
    ego.free_pose, ego.v = (x, y, yaw), float(logged.v[0, kk])
    ego.s, ego.lateral = route_position(ego.path, np.array([x, y]), float(logged.ego_s[kk]), 2.0, 2.0)


def _drive(ep: Episode, record_frames: bool, reset_steps: int | None = None,
           logged: Recording | None = None) -> None:
    """The step loop: (reset onto the log,) record, check for a collision, write keyframes, re-plan, step."""
    w, control = ep.world, None
    limits = KinematicLimits.for_ego(w.ego)
    ctrl = make_controller(ep.controller, limits)
    k_first = _steps_of(0.0)                                          # step of the scene's frame 0
    for k in range(w.n):
        ep.k = k
        if reset_steps is not None and k > ep.takeover_k and (k - ep.takeover_k) % reset_steps == 0:
            _reset_to_log(ep, logged, k)
            ctrl.reset()
        w.record()
        driving = k >= ep.takeover_k                                  # the policy's part of the episode
        if driving:
            hit = w.ego_collision(k)
            if hit is not None:
                ep.collision = (k, hit)
                if record_frames:
                    event = f"collision with a {w.scene.actors[hit].type}"
                    ep.frames.append({**replay_frame(ep, None), "event": event})
                break
        if k == w.n - 1:
            break
        k10 = k - k_first
        keyframe = k10 >= 0 and k10 % KEYFRAME_STRIDE == 0
        if ep.sensors is not None and keyframe:
            ahead = ep.sensors.run.timing.dts[k10] > 0               # RSU sweep stamped after this frame
            ep.sensors.write(k10, w.lookahead(control if driving else None) if ahead else w.recording())
        if driving and not ep.policy.expert and (k - ep.takeover_k) % KEYFRAME_STRIDE == 0:
            plan = ep.policy.plan(ep)
            ctrl.replan(plan.traj, w.ego.lidar_pose(), w.ego.v)
            ep.keyframes.append(_keyframe_entry(ep, plan))
            if record_frames:
                ep.frames.append(replay_frame(ep, plan))
        elif driving and ep.policy.expert and record_frames and keyframe:
            ep.frames.append(replay_frame(ep, None))
        if driving and not ep.policy.expert:
            control = ctrl.step(w.ego.lidar_pose(), w.ego.v)
        w.step(control if driving else None)


def _keyframe_entry(ep: Episode, plan: Plan) -> dict:
    """One line of the keyframe log: t, mode_index, rho, first_waypoint, speed, command."""
    info = plan.info or {}
    return {"t": float(ep.t), "mode_index": info.get("mode_index"), "rho": info.get("rho"),
            "first_waypoint": [float(c) for c in np.asarray(plan.traj)[0]], "speed": float(ep.world.ego.v),
            "command": info.get("command")}


def replay_frame(ep: Episode, plan: Plan | None) -> dict:
    """What one BEV replay frame shows, in the current ego-LiDAR frame (metres, x forward, y left).

    Returns:
        dict: t (s); plan (T, 2) or None; occ, drivable (X, Y) or None; boxes (N, 5) x, y, length,
        width, yaw of the live actors; seen (N,) "ego", "roadside" or "none"; path (M, 2) the
        ego box centres driven so far; name (the policy's); event (a collision) on the last frame.
    """
    w, k = ep.world, ep.k
    to_ego = w.lidar_to_local(k).inverse()
    idx = np.flatnonzero(w.alive[1:, k]) + 1
    acts = w.scene.actors
    xyz = np.column_stack([w.x[idx, k], w.y[idx, k], np.zeros(len(idx))])
    centres = to_ego.apply(xyz)[:, :2] if len(idx) else np.zeros((0, 2))
    boxes = np.array([[*centres[n], acts[i].l, acts[i].w, wrap_angle(w.yaw[i, k] + to_ego.yaw)]
                      for n, i in enumerate(idx)]).reshape(-1, 5)
    seen = ep.sensors.visibility() if ep.sensors is not None and ep.sensors.frames else {}
    past = np.column_stack([w.x[0, :k + 1], w.y[0, :k + 1], np.zeros(k + 1)])
    return {"t": ep.t, "plan": None if plan is None else plan.traj,
            "occ": None if plan is None else plan.occ, "drivable": None if plan is None else plan.drivable,
            "boxes": boxes, "seen": np.array([seen.get(int(i), "none") for i in idx], dtype="<U8"),
            "path": to_ego.apply(past)[:, :2], "name": ep.policy.name}


# --------------------------------------------------------------------------- metrics
def kinematic_extremes(x, y, yaw, dt: float = FRAME_DT, plan_dt: float = PLAN_DT) -> tuple[float, float]:
    """(max |jerk| m/s^3, max |lateral acceleration| m/s^2) of a trajectory sampled every ``dt``.

    Jerk: the speed is taken every ``plan_dt`` (|p_{j+1} - p_j| / plan_dt) and differenced twice,
    a third difference of position, so a cubic x = c t^3 gives exactly 6 c. Lateral acceleration:
    v times the yaw rate at every ``dt`` step, v = |p_{k+1} - p_k| / dt. Too short: 0.
    """
    x, y, yaw = (np.asarray(a, dtype=np.float64) for a in (x, y, yaw))
    lat = 0.0
    if len(x) >= 2:
        v = np.hypot(np.diff(x), np.diff(y)) / dt
        lat = float(np.max(np.abs(v * wrap_angle(np.diff(yaw)) / dt)))
    stride = int(round(plan_dt / dt))
    xs, ys = x[::stride], y[::stride]
    jerk = 0.0
    if len(xs) >= 4:
        v = np.hypot(np.diff(xs), np.diff(ys)) / plan_dt
        jerk = float(np.max(np.abs(np.diff(v, 2)))) / plan_dt ** 2
    return jerk, lat


def _route_goal(scene: Scene, markers) -> float:
    """Arc length on the ego's route that completes it (see the module docstring)."""
    ego = scene.actors[0]
    if ego.stop_s is not None:
        return float(ego.stop_s) - 2.0            # stopped at its stop point, as expert.ego_timing says
    if markers is None:                           # a route that never meets the junction: its end
        return float(ego.path.length)
    return min(ego.path.length, markers.s_out + ego.l / 2 + GOAL_PAST_JUNCTION)


def _inside(points: np.ndarray, box) -> np.ndarray:
    """(N,) bool: points (N, 2) inside the oriented box (x, y, l, w, yaw), edges included."""
    x, y, length, width, yaw = box
    d = points - np.array([x, y])
    c, s = np.cos(yaw), np.sin(yaw)
    u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return (np.abs(u) <= length / 2 + 1e-9) & (np.abs(v) <= width / 2 + 1e-9)


def contact_point(ego_box, other_box) -> np.ndarray | None:
    """Mean of the vertices of two oriented boxes' overlap, in the ego box's frame (u forward, v left).

    The overlap of two convex boxes has as vertices the corners of each inside the other and the
    crossings of their edges. None when they do not overlap.
    """
    a = box_corners_2d(*(np.array(float(c)) for c in ego_box))               # (4, 2)
    b = box_corners_2d(*(np.array(float(c)) for c in other_box))
    pts = [a[_inside(a, other_box)], b[_inside(b, ego_box)]]
    for i in range(4):
        p, r = a[i], a[(i + 1) % 4] - a[i]
        for j in range(4):
            q, s = b[j], b[(j + 1) % 4] - b[j]
            den = r[0] * s[1] - r[1] * s[0]
            if abs(den) < 1e-12:
                continue
            t = ((q - p)[0] * s[1] - (q - p)[1] * s[0]) / den
            u = ((q - p)[0] * r[1] - (q - p)[1] * r[0]) / den
            if 0.0 <= t <= 1.0 and 0.0 <= u <= 1.0:
                pts.append((p + t * r)[None])
    pts = np.concatenate(pts)
    if not len(pts):
        return None
    x, y, _, _, yaw = ego_box
    d = pts.mean(0) - np.array([x, y])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])


def _distance_to_line(xy: np.ndarray, line) -> np.ndarray:
    """(N,) distance of points (N, 2) to a polyline."""
    a, b = line.xy[:-1], line.xy[1:]
    d = b - a
    rel = xy[:, None] - a[None]                                              # (N, K, 2)
    u = np.clip((rel * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    return np.hypot(*(rel - u[..., None] * d).transpose(2, 0, 1)).min(1)


def in_one_lane(junction, corners: np.ndarray) -> bool:
    """All corners (4, 2) within half a lane width of one lane joined to its predecessors and successors."""
    half = junction.opt.lane_width / 2 + 1e-9
    lanes = junction.lanes
    near = {lid: _distance_to_line(corners, lane.line) <= half for lid, lane in lanes.items()}
    for lid, lane in lanes.items():
        chain = [lid, *lane.predecessors, *lane.successors]
        if np.any([near[c] for c in chain if c in near], axis=0).all():
            return True
    return False


def collision_fault(world: ClosedLoopWorld, k: int, i: int) -> tuple[bool, str]:
    """(at fault, kind) of the ego's collision with actor ``i`` at recorded step ``k`` (module doc).

    Kinds: "stopped ego" and "rear" (not at fault), "stopped actor" and "front" (at fault), "side,
    in one lane" (not at fault), "side, not in one lane" (at fault).
    """
    ego, other = world.ego, world.scene.actors[i]
    ego_box = (world.x[0, k], world.y[0, k], ego.l, ego.w, world.yaw[0, k])
    other_box = (world.x[i, k], world.y[i, k], other.l, other.w, world.yaw[i, k])
    if world.v[0, k] < STOPPED_V:
        return False, "stopped ego"
    if world.v[i, k] < STOPPED_V:
        return True, "stopped actor"
    cp = contact_point(ego_box, other_box)
    if cp is None:                        # boxes only touching: where the other's centre lies
        d = np.array(other_box[:2]) - np.array(ego_box[:2])
        c, s = np.cos(ego_box[4]), np.sin(ego_box[4])
        cp = np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])
    fu, fv = cp[0] / (ego.l / 2), abs(cp[1]) / (ego.w / 2)
    if fu >= fv:
        return True, "front"
    if -fu >= fv:
        return False, "rear"
    corners = box_corners_2d(*(np.array(float(c)) for c in ego_box))
    if in_one_lane(world.scene.junction, corners):
        return False, "side, in one lane"
    return True, "side, not in one lane"


def episode_metrics(world: ClosedLoopWorld, k0: int, k1: int, collision: tuple | None) -> dict:
    """Per-episode closed-loop metrics over recorded steps k0 .. k1 (definitions: module docstring).

    Returns:
        dict: collision (bool), collision_time_s (or None), collided_with (class or None),
        cleared (bool; None for a route without the junction), offroad (bool), offroad_fraction,
        route_completion in [0, 1], time_to_clear_s (or None), progress_m, max_jerk, max_lat_acc,
        duration_s (driven by the policy); and route_completed (bool), progress_on_route_m,
        route_length_m, collision_at_fault, collision_not_at_fault (bool), collision_kind (or None).
    """
    sl = slice(k0, k1 + 1)
    sc, ego = world.scene, world.ego
    x, y, yaw = world.x[0, sl], world.y[0, sl], world.yaw[0, sl]
    corners = box_corners_2d(x, y, np.full_like(x, ego.l), np.full_like(x, ego.w), yaw)   # (K, 4, 2)
    off = (sc.junction.ground_material(corners.reshape(-1, 2)) == 1).reshape(-1, 4).any(1)  # (K,)
    s, away = world.ego_s[sl], np.flatnonzero(np.abs(world.ego_lat[sl]) > ROUTE_TOL)
    on_route = np.arange(len(s)) < (away[0] if away.size else len(s))     # until the first departure
    m = sc.junction.markers(ego.path)
    s_reached = float(np.max(s[on_route]))
    goal = _route_goal(sc, m)
    clear = None
    if m is not None:
        done = np.flatnonzero(on_route & (s - ego.l / 2 >= m.s_out))
        clear = float(SIM_START + (k0 + done[0]) * FRAME_DT) if done.size else None
    jerk, lat = kinematic_extremes(x, y, yaw)
    route_length = max(float(ego.path.length) - float(s[0]), 0.0)
    last_on = int(np.flatnonzero(on_route)[-1])
    fault, kind = collision_fault(world, *collision) if collision is not None else (False, None)
    new = {"route_completed": bool(s_reached >= goal - 1e-9), "route_length_m": route_length,
           "progress_on_route_m": float(np.clip(s[last_on] - s[0], 0.0, route_length)),
           "collision_at_fault": collision is not None and fault,
           "collision_not_at_fault": collision is not None and not fault, "collision_kind": kind}
    out = {"collision": collision is not None, "cleared": None if m is None else clear is not None,
           "collision_time_s": None if collision is None else float(SIM_START + collision[0] * FRAME_DT),
           "collided_with": None if collision is None else sc.actors[collision[1]].type,
           "offroad": bool(off.any()), "offroad_fraction": float(off.mean()),
           "route_completion": float(np.clip((s_reached - s[0]) / max(goal - s[0], 1e-6), 0.0, 1.0)),
           "time_to_clear_s": clear, "progress_m": float(s[-1] - s[0]), "max_jerk": jerk,
           "max_lat_acc": lat, "duration_s": float((k1 - k0) * FRAME_DT)}
    return {**out, **new}                          # the stored keys first, in their stored order

