"""The closed-loop simulation: the scene, the ego as a free actor, its controller, the world, its sensors.

Open-loop planning scores (L2 to the logged trajectory, collisions with logged boxes) reward
imitation of the log. Here the ego's expert is replaced by a policy and the scene runs on; this
module holds everything of that run but the policies and the scoring:

* Scenes: :func:`initial_scene` draws scene ``index`` of a seed exactly as ``synthesize`` does
  (:func:`~v2xwam_lite.data.synth.scene.build_scene`: same junction, actors, re-sampling), with
  the actors' starting state. The held-out set is :data:`HELD_OUT_SEED` (101; training used synth
  seeds 0, 1 and 11), scenes ``0 .. n - 1`` of :data:`EPISODE_S` = 20 s with the default simulator
  options: the train distribution, every 8 consecutive scenes covering all junction kinds x commands.
* Traffic: every other actor keeps the simulator's rules (IDM car following, yielding to
  pedestrians, first-come-first-served give-way at the junction, :mod:`.data.synth.expert`), run
  step by step against the ego's TRUE state: the ego is an ordinary driver of the snapshot (its
  box blocks whoever has it on their path) and of the junction protocol (its arc length along its
  route, projected from its free pose, says when it claims and enters the junction).
* Ego control: until ``takeover_s`` (default 1.5 s, the first keyframe with H = 4 history frames)
  the simulator's expert drives, so the model's first input has a full history. From then on, at
  every 2 Hz keyframe the policy returns a plan (T, 2) in the current ego-LiDAR frame. With the
  default controller, ``"waypoint"``, the ego
  follows its FIRST 0.5 s step (:func:`track_waypoint`): the constant-curvature arc from the current
  pose through the first waypoint, driven at the constant acceleration that covers the arc in
  0.5 s, both clipped to :class:`KinematicLimits` (a kinematic bicycle: acceleration within the
  simulator's own IDM bounds, curvature within a 30 deg steering lock at a 2.7 m wheelbase, no
  reversing), integrated exactly at the simulator's 0.1 s step about the ego-LiDAR point the plans
  describe. The other controller, ``"pursuit"`` (pure pursuit and a speed loop at every 0.1 s step,
  jerk-limited), is documented in :mod:`.control`.
* Sensors and the model's input: at every keyframe both LiDARs, both cameras, calibration (with the
  scene's RSU time offsets, system offsets and injected calibration errors) and labels are simulated
  from the executed state and written into an SPD-layout folder by the same function ``synthesize``
  uses; the model's batch is built from that folder by :class:`~v2xwam_lite.data.samples.SPDDataset`'s
  input builder (:class:`EpisodeInputs`): the batch contract it was trained on, file for file. The
  route command comes from the logged sequence's destination (its last keyframe pose), as in
  training. An RSU sweep stamped after the vehicle frame (up to 90 ms, a quarter of the scenes) is
  simulated from one step run ahead on a copy of the world, with the ego still on its previous
  control (the new plan is not made yet): exact for the traffic, within centimetres for the ego.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from ..config import ModelConfig
from ..data.samples import SampleSpec, SPDDataset, config_options
from ..data.spd_read import SPDLayout
from ..data.spd_write import SPDWriter
from ..data.synth.expert import Recording, activate_inflow, step_traffic
from ..data.synth.options import FRAME_DT, KEYFRAME_STRIDE, SIM_START, SynthOptions, make_options
from ..data.synth.rig import ego_lidar_pose
from ..data.synth.scene import SceneRun, build_scene, write_pair
from ..data.synth.traffic import Actor, Scene
from ..data.synth.world import Polyline
from ..geometry import Transform3D, box_overlap_depth, wrap_angle

HELD_OUT_SEED = 101          # synth seeds 0, 1 and 11 made the training sets
EPISODE_S = 20.0             # seconds of scene clock per episode (the training scenes' duration)
TAKEOVER_S = 1.5             # (H - 1) * 0.5 s: the first keyframe with a full input history
PLAN_DT = 0.5                # seconds between keyframes, and the plan's step
WHEELBASE = 2.7              # metres, a compact car's; not in the simulator, which moves actors on curves
MAX_STEER_DEG = 30.0         # steering lock: minimum turning radius 2.7 / tan(30 deg) = 4.68 m
LIDAR_AHEAD = 0.3            # ego LiDAR ahead of the box centre (options.LIDAR_ON_NOVATEL), metres
_DESTINATION = "destination"
# the pursuit controller's defaults (:class:`~.control.PursuitController`)
LOOKAHEAD_S = 0.7            # seconds of steering look-ahead: distance = LOOKAHEAD_S * speed ...
LOOKAHEAD_MIN = 2.5          # ... within LOOKAHEAD_MIN ..
LOOKAHEAD_MAX = 15.0         # .. LOOKAHEAD_MAX metres
SPEED_TAU = 0.5              # seconds: the speed loop's time constant and look-ahead time


# --------------------------------------------------------------------------- scenes
def initial_scene(seed: int, index: int, duration: float = EPISODE_S, opt: SynthOptions | None = None):
    """Scene ``index`` of ``seed`` as ``synthesize`` draws it, before any simulation step.

    :func:`~v2xwam_lite.data.synth.scene.build_scene` with ``start``: the same generator, junction
    and re-sampling until the ego is on time, returning the chosen attempt's actors as they started.

    Returns:
        (scene at SIM_START, the logged expert Recording to ``duration + SIM_TAIL``, attempts used).
    """
    scene, rec, _, attempts = build_scene(seed, index, duration, opt or make_options(), start=True)
    return scene, rec, attempts


# --------------------------------------------------------------------------- the ego
@dataclass
class KinematicLimits:
    """Bounds of the ego's controls (kinematic bicycle about the ego-LiDAR point).

    Attributes:
        a_min: m/s^2, the simulator's braking bound (``expert._accel`` clips at -7).
        a_max: m/s^2, the ego driver's IDM maximum acceleration (``Actor.driver[1]``).
        kappa_max: 1/m, tan(steering lock) / wheelbase.
        jerk_max: m/s^3, how fast the acceleration may change (:class:`~.control.PursuitController`;
            the waypoint law sets a new acceleration at every re-plan): 10 m/s^3 takes the brakes
            from 0 to -7 m/s^2 in 0.7 s, a car's brake build-up, above nuPlan's comfort bound of 4.13.
    """

    a_min: float = -7.0
    a_max: float = 1.8
    kappa_max: float = math.tan(math.radians(MAX_STEER_DEG)) / WHEELBASE
    jerk_max: float = 10.0

    @staticmethod
    def for_ego(ego: Actor) -> KinematicLimits:
        return KinematicLimits(a_max=float(ego.driver[1]))


def track_waypoint(waypoint, v0: float, limits: KinematicLimits, dt: float = PLAN_DT) -> tuple[float, float]:
    """(acceleration, curvature) that take the ego from its pose to ``waypoint`` in ``dt`` seconds.

    The arc of constant curvature from the origin (heading +x) through (x, y) has curvature
    kappa = 2 y / (x^2 + y^2) and length L = theta / kappa with theta = 2 atan2(y, x); the constant
    acceleration covering L in dt from speed v0 is a = 2 (L - v0 dt) / dt^2. A waypoint not ahead
    (x <= 0) or within 5 cm asks to stop: full stop over dt, curvature 0. Both are clipped to ``limits``.

    Args:
        waypoint: (2,) metres in the current ego-LiDAR frame. v0: current speed, m/s.
    """
    x, y = float(waypoint[0]), float(waypoint[1])
    if x <= 0.0 or math.hypot(x, y) < 0.05:
        return max(limits.a_min, -v0 / dt), 0.0
    kappa = 2.0 * y / (x * x + y * y)
    theta = 2.0 * math.atan2(y, x)
    length = theta / kappa if abs(kappa) > 1e-9 else x
    a = 2.0 * (length - v0 * dt) / dt ** 2
    return (float(np.clip(a, limits.a_min, limits.a_max)),
            float(np.clip(kappa, -limits.kappa_max, limits.kappa_max)))


def controller_settings(controller: str = "waypoint") -> dict:
    """The controller every policy step goes through, as a report records it.

    Args:
        controller: "waypoint" (:func:`track_waypoint`, the default) or "pursuit"
            (:class:`~.control.PursuitController`).
    Returns:
        dict: name (the controller's), law (the function or class), waypoint (what is followed),
        a_min_mps2, a_max (the ego driver's own), kappa_max_per_m, wheelbase_m, max_steer_deg,
        step_s (the integration step); for "pursuit" also jerk_max_mps3, lookahead_s,
        lookahead_min_m, lookahead_max_m, speed_tau_s.
    """
    limits = KinematicLimits()
    common = {"a_min_mps2": limits.a_min, "a_max": "the ego driver's IDM maximum acceleration",
              "kappa_max_per_m": limits.kappa_max, "wheelbase_m": WHEELBASE, "max_steer_deg": MAX_STEER_DEG,
              "step_s": FRAME_DT}
    if controller == "waypoint":
        return {"law": "track_waypoint", "waypoint": "the first of every plan", **common, "name": "waypoint"}
    if controller == "pursuit":
        return {"law": "PursuitController", "waypoint": "a look-ahead point along the plan, frozen between "
                "re-plans", **common, "name": "pursuit", "jerk_max_mps3": limits.jerk_max,
                "lookahead_s": LOOKAHEAD_S, "lookahead_min_m": LOOKAHEAD_MIN,
                "lookahead_max_m": LOOKAHEAD_MAX, "speed_tau_s": SPEED_TAU}
    raise ValueError(f"controller must be 'waypoint' or 'pursuit', got {controller!r}")


def advance(x: float, y: float, yaw: float, v: float, a: float, kappa: float, dt: float):
    """Exact motion of a point at speed v >= 0, acceleration a and curvature kappa over dt (stops at v = 0).

    Returns:
        (x, y, yaw, v) after dt (metres, radians, m/s).
    """
    if v + a * dt >= 0.0:
        ds, v1 = v * dt + 0.5 * a * dt * dt, v + a * dt
    else:
        ds, v1 = 0.5 * v * v / -a, 0.0                      # stops within the step
    dyaw = kappa * ds
    if abs(kappa) < 1e-9:
        return x + ds * math.cos(yaw), y + ds * math.sin(yaw), yaw, v1
    return (x + (math.sin(yaw + dyaw) - math.sin(yaw)) / kappa,
            y + (math.cos(yaw) - math.cos(yaw + dyaw)) / kappa, yaw + dyaw, v1)


def route_position(path: Polyline, xy, s_hint: float, back: float = 10.0, ahead: float = 25.0):
    """(arc length, signed lateral offset, left positive) of point ``xy`` projected onto ``path``.

    Only the stretch [s_hint - back, s_hint + ahead] is searched, so the projection follows the
    ego along its route instead of jumping to another part of it.
    """
    i0, i1 = np.searchsorted(path.s, [s_hint - back, s_hint + ahead])
    i0, i1 = max(0, int(i0) - 1), min(len(path.s) - 1, int(i1) + 1)
    k, u, foot = nearest_segment(path.xy[i0:i1 + 1], xy)
    d = path.xy[i0 + k + 1] - path.xy[i0 + k]
    rel = np.asarray(xy) - foot
    lateral = (d[0] * rel[1] - d[1] * rel[0]) / max(float(np.hypot(*d)), 1e-12)
    return float(path.s[i0 + k] + u * (path.s[i0 + k + 1] - path.s[i0 + k])), float(lateral)


def nearest_segment(pts, xy) -> tuple[int, float, np.ndarray]:
    """(segment index k, position u in [0, 1] along it, foot point (2,)) of ``xy`` projected onto the
    polyline ``pts`` (N, 2): the nearest foot a + u (b - a) over its segments a -> b (a zero-length
    segment projects onto its start; ties go to the first segment)."""
    a, b = pts[:-1], pts[1:]                                                # (K, 2) segments a -> b
    d = b - a
    dd = (d * d).sum(1)
    u = np.where(dd > 1e-12, ((np.asarray(xy) - a) * d).sum(1) / np.maximum(dd, 1e-12), 0.0)
    u = np.clip(u, 0.0, 1.0)
    foot = a + u[:, None] * d                                               # (K, 2)
    k = int(np.argmin(((foot - xy) ** 2).sum(1)))
    return k, float(u[k]), foot[k]


@dataclass
class FreeEgo(Actor):
    """The ego as a free actor: its pose is its own state, ``s`` its projection onto its route.

    The simulator's rules read an actor through ``pose()``, ``v`` and its arc length ``s`` on its
    route; for the free ego ``pose()`` is the executed (x, y, yaw) of the box centre and ``s`` is
    kept equal to that pose's projection, so claims and entry at the junction follow where it is.
    """

    free_pose: tuple = (0.0, 0.0, 0.0)
    lateral: float = 0.0

    @staticmethod
    def of(ego: Actor) -> FreeEgo:
        out = FreeEgo(**{f.name: getattr(ego, f.name) for f in fields(Actor)})
        out.free_pose = ego.pose()
        return out

    def pose(self) -> tuple[float, float, float]:
        return self.free_pose

    def lidar_pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the ego-LiDAR point, the point the plans and the controller describe."""
        x, y, yaw = self.free_pose
        return x + LIDAR_AHEAD * math.cos(yaw), y + LIDAR_AHEAD * math.sin(yaw), yaw

    def drive(self, v_before: float, a: float, kappa: float, dt: float) -> None:
        """Apply (a, kappa) for dt from speed ``v_before``; re-project onto the route."""
        px, py, yaw = self.lidar_pose()
        x0, y0 = self.free_pose[:2]
        px, py, yaw, self.v = advance(px, py, yaw, v_before, a, kappa, dt)
        yaw = float(wrap_angle(yaw))
        self.free_pose = (px - LIDAR_AHEAD * math.cos(yaw), py - LIDAR_AHEAD * math.sin(yaw), yaw)
        moved = math.hypot(self.free_pose[0] - x0, self.free_pose[1] - y0)
        # the projection moves at most as far as the ego did (plus a margin): off its route, the ego
        # does not slide along to a far part of the route that happens to come near
        self.s, self.lateral = route_position(self.path, self.free_pose[:2], self.s, 1.0 + moved, 1.0 + moved)


# --------------------------------------------------------------------------- the world
class ClosedLoopWorld:
    """The traffic of one scene stepped at 0.1 s with the ego as a :class:`FreeEgo`.

    ``step(control)`` runs one simulator step (``expert.step_traffic``: every actor's acceleration from
    one snapshot, then all move). With ``control`` None the ego is moved by its expert there; with
    (a, kappa) the expert's move of the ego is replaced by the kinematic one, from the ego's state
    before the step, so nothing else of the step changes.

    Attributes:
        scene: a private copy of the scene (actors[0] the FreeEgo). k: index of the current step
        (``record`` stores it, ``step`` moves on); filled: steps recorded so far.
        x, y, yaw, v: (A, S) float64 poses and speeds per step; alive: (A, S) bool;
        ego_s, ego_lat: (S,) the ego's route arc length and lateral offset.
    """

    def __init__(self, scene: Scene, duration: float | None = None):
        self.scene = copy.deepcopy(scene)
        self.ego = self.scene.actors[0] = FreeEgo.of(self.scene.actors[0])
        self.duration = scene.duration if duration is None else duration
        self.n = int(round((self.duration - SIM_START) / FRAME_DT)) + 1
        A = len(self.scene.actors)
        self.x, self.y, self.yaw, self.v = (np.zeros((A, self.n)) for _ in range(4))
        self.alive = np.zeros((A, self.n), dtype=bool)
        self.ego_s, self.ego_lat = np.zeros(self.n), np.zeros(self.n)
        self.k = self.filled = 0

    @property
    def t(self) -> float:
        """Scene time of the current step ``k``, seconds."""
        return SIM_START + self.k * FRAME_DT

    def record(self) -> None:
        """Let inflow vehicles appear, then store every actor's state at time ``t`` (as ``simulate``)."""
        activate_inflow(self.scene.actors, self.t)
        for i, a in enumerate(self.scene.actors):
            self.x[i, self.k], self.y[i, self.k], self.yaw[i, self.k] = a.pose()
            self.v[i, self.k], self.alive[i, self.k] = a.v, a.alive()
        self.ego_s[self.k], self.ego_lat[self.k] = self.ego.s, self.ego.lateral
        self.filled = self.k + 1

    def step(self, control: tuple[float, float] | None) -> None:
        """Advance the scene by one 0.1 s step (the recorded state at ``t`` is kept)."""
        v_before = self.ego.v
        step_traffic(self.scene.junction, self.scene.actors, self.t, FRAME_DT)
        if control is None:
            self.ego.free_pose = tuple(float(c) for c in self.ego.path.pose(self.ego.s))
        else:
            self.ego.drive(v_before, control[0], control[1], FRAME_DT)
        self.k += 1

    def recording(self) -> Recording:
        """The steps recorded so far as a simulator Recording (later times hold the last state)."""
        k = max(self.filled, 2)
        return Recording(SIM_START, FRAME_DT, self.x[:, :k], self.y[:, :k], self.yaw[:, :k], self.v[:, :k],
                         self.alive[:, :k], self.ego_s[:k])

    def lookahead(self, control: tuple[float, float] | None) -> Recording:
        """The recording with one more step, run on a copy of the world with ``control``."""
        ahead = copy.deepcopy(self)
        ahead.step(control)
        ahead.record()
        return ahead.recording()

    def ego_collision(self, k: int) -> int | None:
        """Index of an actor whose box overlaps the ego's at recorded step k, else None."""
        others = np.flatnonzero(self.alive[1:, k]) + 1
        if not len(others):
            return None
        acts = self.scene.actors
        ego = torch.tensor([self.x[0, k], self.y[0, k], self.ego.l, self.ego.w, self.yaw[0, k]])
        boxes = torch.tensor([[self.x[i, k], self.y[i, k], acts[i].l, acts[i].w, self.yaw[i, k]]
                              for i in others])                              # (N, 5)
        depth = box_overlap_depth(ego[None], boxes)                           # (N,)
        hit = torch.nonzero(depth > 0).flatten()
        return int(others[int(hit[0])]) if len(hit) else None

    def lidar_to_local(self, k: int) -> Transform3D:
        """Ego LiDAR -> local frame at recorded step k."""
        return ego_lidar_pose(self.x[0, k], self.y[0, k], self.yaw[0, k], self.scene.junction.opt)


# --------------------------------------------------------------------------- sensors and the model's input
class EpisodeInputs(SPDDataset):
    """The sample builder over an episode's SPD folder: the model input of its latest keyframe.

    :meth:`~v2xwam_lite.data.samples.SPDDataset.build_inputs` runs unchanged on the written files.
    Two things differ from indexing a synthesized folder, because the episode is still running:
    there are no future frames (no targets are built), and the sequence's destination, which gives
    the route command, is the logged run's last keyframe pose ``destination`` (ego LiDAR -> world).
    """

    def __init__(self, root, destination: Transform3D, cfg: ModelConfig):
        self.destination = destination
        super().__init__(root, split="all", **config_options(cfg), verbose=False, strict=True)

    def index_samples(self) -> list[SampleSpec]:
        """One spec: the latest vehicle frame, its H history frames and its infrastructure partner."""
        (seq, frames), = self.layout.sequences().items()
        spec = self.frame_index.sample_spec(seq, frames[-1], frames, future=False, destination=_DESTINATION)
        return [] if spec is None else [spec]

    def to_ego(self, spec: SampleSpec, frame: str) -> Transform3D:
        if frame == _DESTINATION:
            return self.layout.vehicle_lidar_to_world(spec.frame).inverse() @ self.destination
        return super().to_ego(spec, frame)

    def latest(self, drop_message: bool = False) -> dict:
        """Model inputs of the latest keyframe; ``drop_message``: as a frame without an infra partner."""
        spec = self.specs[0]
        return self.build_inputs(replace(spec, infra=None) if drop_message else spec)


def destination_pose(scene: Scene, logged: Recording, duration: float) -> Transform3D:
    """Ego LiDAR -> world at the logged run's last 2 Hz keyframe (the sequence's destination)."""
    n10 = int(round(duration / FRAME_DT))
    t_last = (n10 - 1) // KEYFRAME_STRIDE * KEYFRAME_STRIDE * FRAME_DT
    x, y, yaw, _ = logged.state(t_last)
    return scene.junction.local_to_world @ ego_lidar_pose(x[0], y[0], yaw[0], scene.junction.opt)


class EpisodeSensors:
    """Writes an episode's 2 Hz keyframes into an SPD folder exactly as ``synthesize`` writes a scene.

    Each keyframe k10 (10 Hz frame index) goes through ``synth.scene.write_pair``: both LiDAR sweeps,
    both camera images, the vehicle pose, the RSU frame at its own timestamp with the scene's time
    offset, system offset and injected calibration error (``SceneTiming.draw`` of the same seed),
    side and cooperative labels with the scene's track ids. Frame ids are those of scene 0 of a folder.
    """

    def __init__(self, world: ClosedLoopWorld, seed: int, root, destination: Transform3D):
        # the scene's draws whatever is driven; no crop plan, which needs the poses of the frames ahead
        self.run = SceneRun.of(world.scene, world.recording(), seed, crop=False)
        self.ids, j = self.run.ids, world.scene.junction
        self.root, self.destination = Path(root), destination
        self.writer = SPDWriter(self.root)
        self.writer.add_map(j.name, j.map_data())
        self.frames: list[tuple[str, str]] = []

    def write(self, k10: int, rec: Recording) -> None:
        """Simulate and write keyframe k10 from the executed states ``rec``."""
        self.run.rec = rec
        fids = (f"{k10:06d}", f"{k10 + 3:06d}")
        write_pair(self.writer, self.run, k10, fids)
        self.writer.finalize(keep_cooperative=False)         # earlier keyframes' label files stay as written
        self.frames.append(fids)

    def inputs(self, cfg: ModelConfig) -> EpisodeInputs:
        """The sample builder over everything written so far."""
        return EpisodeInputs(self.root, self.destination, cfg)

    def visibility(self) -> dict[int, str]:
        """Actor index -> "ego" (in the vehicle-side labels of the latest keyframe) or "roadside" (only
        in the RSU's labels of its partner frame)."""
        vfid, ifid = self.frames[-1]
        layout = SPDLayout(self.root)
        by_track = {tid: i for i, tid in enumerate(self.ids.veh)}
        by_inf = {tid: i for i, tid in enumerate(self.ids.inf)}
        ego = {by_track[b.track_id] for b in layout.labels("vehicle", vfid) if b.track_id in by_track}
        rsu = {by_inf[b.track_id] for b in layout.labels("infrastructure", ifid) if b.track_id in by_inf}
        return {**{i: "roadside" for i in rsu - ego}, **{i: "ego" for i in ego}}

