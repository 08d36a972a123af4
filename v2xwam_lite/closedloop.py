"""Closed-loop driving in the simulator: a policy drives the ego, the traffic reacts to it.

Open-loop planning scores (L2 to the logged trajectory, collisions with logged boxes) reward
imitation of the log. Here the ego's expert is replaced by a policy and the scene runs on:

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
  every 2 Hz keyframe the policy returns a plan (T, 2) in the current ego-LiDAR frame and the ego
  follows its FIRST 0.5 s step (:func:`track_waypoint`): the constant-curvature arc from the current
  pose through the first waypoint, driven at the constant acceleration that covers the arc in
  0.5 s, both clipped to :class:`KinematicLimits` (a kinematic bicycle: acceleration within the
  simulator's own IDM bounds, curvature within a 30 deg steering lock at a 2.7 m wheelbase, no
  reversing), integrated exactly at the simulator's 0.1 s step about the ego-LiDAR point the plans
  describe.
* Sensors and the model's input: at every keyframe both LiDARs, both cameras, calibration (with the
  scene's RSU time offsets, system offsets and injected calibration errors) and labels are simulated
  from the executed state and written into an SPD-layout folder by the same function ``synthesize``
  uses; the model's batch is built from that folder by :class:`~v2xwam_lite.data.samples.SPDDataset`'s
  input builder (:class:`EpisodeInputs`): the batch contract it was trained on, file for file. The
  route command comes from the logged sequence's destination (its last keyframe pose), as in
  training. An RSU sweep stamped after the vehicle frame (up to 90 ms, a quarter of the scenes) is
  simulated from one step run ahead on a copy of the world, with the ego still on its previous
  control (the new plan is not made yet): exact for the traffic, within centimetres for the ego.
* Policies: :class:`ModelPolicy` (refined plan ``traj`` of a checkpoint; ``drop_message`` builds
  the input of a vehicle frame without an infrastructure partner, as the ``drop`` fault does),
  :class:`ConstantVelocityPolicy` (``baselines.constant_velocity_plan`` on the ego state the sample
  builder would compute), :class:`ExpertPolicy` (the simulator's privileged expert: the ceiling) and
  :class:`LogReplayPolicy` (the logged expert's future as the plan; a check of the controller).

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

Aggregation (:func:`run_table`): each row's per-episode values are averaged, with a seeded 95 %
percentile bootstrap interval over episodes (:func:`bootstrap_ci`); open-loop L2 (avg of 1, 2, 3 s)
of the same policies on the same scenes' logged expert runs is reported beside them.
"""
from __future__ import annotations

import copy
import json
import math
import multiprocessing
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .baselines import constant_velocity_plan
from .config import ModelConfig
from .data.samples import SampleSpec, SPDDataset, collate, ego_state_from_poses, nearest_frame
from .data.spd_read import SPDLayout
from .data.spd_write import SPDWriter
from .data.synth.expert import Recording, activate_inflow, step_traffic
from .data.synth.options import FRAME_DT, KEYFRAME_STRIDE, SIM_START, SynthOptions, make_options
from .data.synth.rig import ego_lidar_pose
from .data.synth.scene import SceneRun, build_scene, write_pair
from .data.synth.traffic import Actor, Scene
from .data.synth.world import Polyline
from .evaluate import json_safe, model_from_checkpoint
from .geometry import Transform3D, box_corners_2d, box_overlap_depth, wrap_angle
from .metrics import L2Accumulator
from .viz import closed_loop_frame_figure, save_replay_gif

HELD_OUT_SEED = 101          # synth seeds 0, 1 and 11 made the training sets
EPISODE_S = 20.0             # seconds of scene clock per episode (the training scenes' duration)
TAKEOVER_S = 1.5             # (H - 1) * 0.5 s: the first keyframe with a full input history
PLAN_DT = 0.5                # seconds between keyframes, and the plan's step
ROUTE_TOL = 2.5              # metres: route progress ends when the ego's centre is farther off its route
GOAL_PAST_JUNCTION = 10.0    # metres of route past the junction exit that complete a turn or a crossing
WHEELBASE = 2.7              # metres, a compact car's; not in the simulator, which moves actors on curves
MAX_STEER_DEG = 30.0         # steering lock: minimum turning radius 2.7 / tan(30 deg) = 4.68 m
LIDAR_AHEAD = 0.3            # ego LiDAR ahead of the box centre (options.LIDAR_ON_NOVATEL), metres
_DESTINATION = "destination"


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
    """

    a_min: float = -7.0
    a_max: float = 1.8
    kappa_max: float = math.tan(math.radians(MAX_STEER_DEG)) / WHEELBASE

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
    a, b = path.xy[i0:i1], path.xy[i0 + 1:i1 + 1]                          # (K, 2) segments a -> b
    d = b - a
    u = np.clip(((np.asarray(xy) - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    foot = a + u[:, None] * d                                               # (K, 2)
    k = int(np.argmin(((foot - xy) ** 2).sum(1)))
    rel = np.asarray(xy) - foot[k]
    lateral = (d[k, 0] * rel[1] - d[k, 1] * rel[0]) / max(float(np.hypot(*d[k])), 1e-12)
    return float(path.s[i0 + k] + u[k] * (path.s[i0 + k + 1] - path.s[i0 + k])), float(lateral)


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
        super().__init__(root, split="all", grid=cfg.grid, history=cfg.history, horizon=cfg.horizon,
                         step_dt=cfg.step_dt, img_size=cfg.img_size, tau_c=cfg.tau_c, verbose=False,
                         strict=True)

    def _index(self) -> list[SampleSpec]:
        """One spec: the latest vehicle frame, its H history frames and its infrastructure partner."""
        (seq, frames), = self.layout.sequences().items()
        times = self._times("vehicle", frames)
        past = [nearest_frame(times, frames, times[-1] - k * self.step_dt)
                for k in range(max(self.history, 3) - 1, -1, -1)]
        if None in past:
            self.skipped["history"] += 1
            return []
        frame, history = frames[-1], past[-self.history:]
        self._vehicle_files_ok(frame, history, past)
        infra_seqs = {s: (f, self._times("infrastructure", f))
                      for s, f in self.layout.infra_sequences().items()}
        infra, offset, infra_history = self._infra_spec(frame, infra_seqs)
        return [SampleSpec(seq, frame, history, past[-3:], [], _DESTINATION, infra, offset, infra_history,
                           self._map_name(frame, infra))]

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


# --------------------------------------------------------------------------- policies
@dataclass
class Plan:
    """A policy's answer at one keyframe.

    Attributes:
        traj: (T, 2) waypoints at 0.5 s in the current ego-LiDAR frame, metres.
        occ: (X, Y) predicted occupancy, max over the first 3 s, or None.
        drivable: (X, Y) the input's drivable raster, or None.
    """

    traj: np.ndarray
    occ: np.ndarray | None = None
    drivable: np.ndarray | None = None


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


class ExpertPolicy(Policy):
    """The privileged expert of the simulator (reacts to every actor's true state): the ceiling."""

    name = "privileged expert"
    expert = True

    def open_loop(self, batch: dict, gt: torch.Tensor) -> torch.Tensor:
        return gt                                     # the log is the expert's own plan


class ConstantVelocityPolicy(Policy):
    """``baselines.constant_velocity_plan`` on the ego state the sample builder computes.

    The ego state is :func:`~v2xwam_lite.data.samples.ego_state_from_poses` of the ego-LiDAR poses
    1 s and 0.5 s ago and now, in the current ego frame (the builder's ``state`` frames).
    """

    name = "constant velocity"

    def __init__(self, cfg: ModelConfig | None = None):
        self.cfg = cfg or ModelConfig.lite()

    def plan(self, episode: Episode) -> Plan:
        w, k, stride = episode.world, episode.k, int(round(PLAN_DT / FRAME_DT))
        now = w.lidar_to_local(k).inverse()
        past = [now @ w.lidar_to_local(max(k - j * stride, 0)) for j in (2, 1, 0)]
        state = ego_state_from_poses([-2 * PLAN_DT, -PLAN_DT, 0.0], [p.t[:2] for p in past],
                                     [p.yaw for p in past])
        return Plan(self.open_loop({"ego_state": torch.from_numpy(state)[None]}, None)[0].numpy())

    def open_loop(self, batch: dict, gt) -> torch.Tensor:
        return constant_velocity_plan(batch, self.cfg)["traj"]


class LogReplayPolicy(Policy):
    """The logged expert's future ego-LiDAR positions, in the current ego frame, as the plan."""

    name = "log replay"

    def __init__(self, logged: Recording, horizon: int = 10):
        self.logged, self.horizon = logged, horizon

    def plan(self, episode: Episode) -> Plan:
        w, t = episode.world, episode.t
        now = w.lidar_to_local(episode.k).inverse()
        pts = []
        for tau in range(1, self.horizon + 1):
            x, y, yaw, _ = self.logged.state(t + tau * PLAN_DT)
            pts.append((now @ ego_lidar_pose(x[0], y[0], yaw[0], w.scene.junction.opt)).t[:2])
        return Plan(np.array(pts))


class ModelPolicy(Policy):
    """The refined plan ``traj`` of a V2X-WAM checkpoint, fed the batch built from the episode's files.

    ``drop_message``: the roadside message never arrives (the input of a vehicle frame without an
    infrastructure partner: zero roadside inputs, ``infra_valid`` False).
    """

    needs_sensors = True

    def __init__(self, model, cfg: ModelConfig, name: str, drop_message: bool = False):
        self.model, self.cfg, self.name, self.drop_message = model, cfg, name, drop_message

    @staticmethod
    def from_checkpoint(path, name: str, drop_message: bool = False, device=None) -> ModelPolicy:
        if not Path(path).is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist (policy {name!r})")
        model, cfg = model_from_checkpoint(path, device=device)
        return ModelPolicy(model, cfg, name, drop_message)

    @torch.no_grad()
    def _forward(self, batch: dict) -> dict:
        dev = next(self.model.parameters()).device
        return self.model({k: v.to(dev) for k, v in batch.items() if isinstance(v, torch.Tensor)})

    def plan(self, episode: Episode) -> Plan:
        inputs = episode.dataset(self.cfg).latest(self.drop_message)
        out = self._forward(collate([inputs]))
        occ = out["occ"][0, :6].amax(0).float().cpu().numpy()                 # (X, Y) next 3 s
        return Plan(out["traj"][0].float().cpu().numpy(), occ, inputs["drivable"][0].numpy())

    def open_loop(self, batch: dict, gt) -> torch.Tensor:
        return self._forward(batch)["traj"].float().cpu()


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
                write_sensors: bool | None = None, record_frames: bool = False) -> Episode:
    """Drive scene ``scene`` (its state at SIM_START) with ``policy`` from ``takeover_s`` to the end.

    Args:
        scene: from :func:`initial_scene` (not modified). seed: the scene's synth seed (sensor draws).
        logged: the logged expert run (needed with sensors: it gives the route's destination).
        takeover_s: scene time of the first policy step, on the 0.5 s keyframe grid.
        duration: seconds of scene clock (default the scene's).
        folder: where the keyframes are written (default a temporary folder, removed afterwards).
        write_sensors: write keyframes (default: when the policy reads the batch).
        record_frames: keep per-keyframe replay frames (plans, occupancy, actors and visibility).
    Returns:
        the Episode, with ``metrics`` filled in.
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
    world = ClosedLoopWorld(scene, duration)
    tmp = None if folder is not None or not write else tempfile.mkdtemp(prefix="v2xwam_drive_")
    try:
        dest = destination_pose(scene, logged, scene.duration) if write else None
        sensors = EpisodeSensors(world, seed, folder or tmp, dest) if write else None
        ep = Episode(world, sensors, policy, takeover_k)
        _drive(ep, record_frames)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    ep._dataset = None
    ep.metrics = episode_metrics(world, takeover_k, ep.k, ep.collision)
    return ep


def _drive(ep: Episode, record_frames: bool) -> None:
    """The step loop: record, check for a collision, write keyframes, re-plan, step."""
    w, control = ep.world, None
    limits = KinematicLimits.for_ego(w.ego)
    k_first = _steps_of(0.0)                                          # step of the scene's frame 0
    for k in range(w.n):
        ep.k = k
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
            control = track_waypoint(plan.traj[0], w.ego.v, limits)
            if record_frames:
                ep.frames.append(replay_frame(ep, plan))
        elif driving and ep.policy.expert and record_frames and keyframe:
            ep.frames.append(replay_frame(ep, None))
        w.step(control if driving else None)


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
    return min(ego.path.length, markers.s_out + ego.l / 2 + GOAL_PAST_JUNCTION)


def episode_metrics(world: ClosedLoopWorld, k0: int, k1: int, collision: tuple | None) -> dict:
    """Per-episode closed-loop metrics over recorded steps k0 .. k1 (definitions: module docstring).

    Returns:
        dict: collision (bool), collision_time_s (or None), collided_with (class or None),
        cleared (bool; None for a route without the junction), offroad (bool), offroad_fraction,
        route_completion in [0, 1], time_to_clear_s (or None), progress_m, max_jerk, max_lat_acc,
        duration_s (driven by the policy).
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
    return {"collision": collision is not None, "cleared": None if m is None else clear is not None,
            "collision_time_s": None if collision is None else float(SIM_START + collision[0] * FRAME_DT),
            "collided_with": None if collision is None else sc.actors[collision[1]].type,
            "offroad": bool(off.any()), "offroad_fraction": float(off.mean()),
            "route_completion": float(np.clip((s_reached - s[0]) / max(goal - s[0], 1e-6), 0.0, 1.0)),
            "time_to_clear_s": clear, "progress_m": float(s[-1] - s[0]), "max_jerk": jerk,
            "max_lat_acc": lat, "duration_s": float((k1 - k0) * FRAME_DT)}


def bootstrap_ci(values, level: float = 0.95, n_boot: int = 2000, seed: int = 0) -> tuple:
    """(mean, low, high): the mean of the finite values and its percentile bootstrap interval.

    ``n_boot`` resamples of the values with replacement, drawn from ``default_rng(seed)``; the
    interval is the (1 - level) / 2 and (1 + level) / 2 quantiles of the resampled means. No finite
    value: NaNs.
    """
    v = np.array([float(a) for a in values if a is not None and np.isfinite(float(a))])
    if not v.size:
        return math.nan, math.nan, math.nan
    means = v[np.random.default_rng(seed).integers(0, v.size, (n_boot, v.size))].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(v.mean()), float(lo), float(hi)


# --------------------------------------------------------------------------- open-loop L2 on the log
def _input_config(policies: list[Policy]) -> ModelConfig:
    """The input geometry every policy reads (the models' configs must agree on it)."""
    cfgs = [p.cfg for p in policies if isinstance(p, ModelPolicy)]
    cfgs += [p.cfg for p in policies if isinstance(p, ConstantVelocityPolicy)]
    cfg = cfgs[0] if cfgs else ModelConfig.lite()
    keys = ("grid", "history", "horizon", "step_dt", "img_size", "tau_c")
    for p in policies:
        if isinstance(p, ModelPolicy) and any(getattr(p.cfg, k) != getattr(cfg, k) for k in keys):
            raise ValueError(f"policy {p.name!r}: its model reads other inputs ({', '.join(keys)}) than "
                             f"{policies[0].name!r}; run it in a table of its own")
    return cfg


def open_loop_l2(folder, policies: list[Policy], batch_size: int = 16) -> dict[str, float]:
    """Open-loop avg L2 (1, 2, 3 s; metres) of each policy on every sample of a logged SPD folder.

    Every sample (H history and T future keyframes) is built by the ordinary sample builder; the
    target is the logged future (``traj``). A ``drop_message`` model gets the same samples without
    their infrastructure partner.
    """
    cfg = _input_config(policies)
    ds = SPDDataset(folder, "all", grid=cfg.grid, history=cfg.history, horizon=cfg.horizon,
                    step_dt=cfg.step_dt, img_size=cfg.img_size, tau_c=cfg.tau_c, verbose=False)
    acc = {p.name: L2Accumulator(dt=cfg.step_dt) for p in policies}
    drop = any(getattr(p, "drop_message", False) for p in policies)
    for i in range(0, len(ds.specs), batch_size):
        specs = ds.specs[i:i + batch_size]
        gt = torch.tensor(np.array([[ds.to_ego(sp, f).t[:2] for f in sp.future] for sp in specs]),
                          dtype=torch.float32)                                  # (B, T, 2)
        full = collate([ds.build_inputs(sp) for sp in specs])
        dropped = collate([ds.build_inputs(replace(sp, infra=None)) for sp in specs]) if drop else None
        for p in policies:
            batch = dropped if getattr(p, "drop_message", False) else full
            acc[p.name].update(p.open_loop(batch, gt), gt)
    return {name: float(a.compute()["avg"]) for name, a in acc.items()}


# --------------------------------------------------------------------------- the table
METRICS = (("collision", "collision %", 100.0), ("offroad", "off-road %", 100.0),
           ("route_completion", "route completion %", 100.0), ("cleared", "junction cleared %", 100.0),
           ("time_to_clear_s", "time to clear (s)", 1.0), ("progress_m", "progress (m)", 1.0),
           ("max_jerk", "max abs jerk (m/s^3)", 1.0), ("max_lat_acc", "max abs lat. acc. (m/s^2)", 1.0),
           ("open_loop_l2", "open-loop L2 avg (m)", 1.0))


def default_policies(ckpt, ego_only_ckpt=None, device=None) -> list[Policy]:
    """The table's rows: the model with and without the message, the ego-only twin (when given),
    constant velocity, the privileged expert."""
    full = ModelPolicy.from_checkpoint(ckpt, "V2X-WAM (message)", device=device)
    rows = [full, ModelPolicy(full.model, full.cfg, "V2X-WAM (message dropped)", drop_message=True)]
    if ego_only_ckpt is not None:
        rows.append(ModelPolicy.from_checkpoint(ego_only_ckpt, "ego-only twin", device=device))
    return rows + [ConstantVelocityPolicy(full.cfg), ExpertPolicy()]


def run_scene(index: int, policies: list[Policy], seed: int = HELD_OUT_SEED, duration: float = EPISODE_S,
              options: dict | None = None) -> dict:
    """Every policy's episode on scene ``index``, and their open-loop L2 on its logged expert run.

    Returns:
        dict: scene, command, route, junction, and rows: policy name -> episode metrics plus
        ``open_loop_l2``.
    """
    scene, logged, _ = initial_scene(seed, index, duration, make_options(**(options or {})))
    tmp = Path(tempfile.mkdtemp(prefix="v2xwam_log_"))
    try:
        log = run_episode(scene, ExpertPolicy(), seed=seed, logged=logged, folder=tmp / "log",
                          write_sensors=True)
        l2 = open_loop_l2(tmp / "log", policies)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = {}
    for p in policies:
        ep = log if p.expert else run_episode(scene, p, seed=seed, logged=logged)
        rows[p.name] = {**ep.metrics, "open_loop_l2": l2[p.name]}
    return {"scene": index, "command": scene.command, "route": scene.variant, "junction": scene.junction.kind,
            "rows": rows}


def aggregate(scenes: list[dict], names: list[str], seed: int = 0) -> dict:
    """Per row and metric: mean, 95 % bootstrap interval over episodes, and the episodes counted."""
    out = {}
    for name in names:
        out[name] = {}
        for key, _, scale in METRICS:
            vals = [r["rows"][name][key] for r in scenes]
            vals = [None if v is None else scale * float(v) for v in vals]
            mean, lo, hi = bootstrap_ci(vals, seed=seed)
            out[name][key] = {"mean": mean, "lo": lo, "hi": hi, "n": sum(v is not None for v in vals)}
    return out


def differences(scenes: list[dict], pairs: list[tuple[str, str]], seed: int = 0) -> dict:
    """Paired per-episode differences ``a - b`` of every metric, with a bootstrap interval.

    The two policies of a pair drove the same scenes, so each scene gives one difference (where
    both values are defined); the interval is :func:`bootstrap_ci`'s over those differences, which
    is narrower than comparing the two rows' own intervals when the scenes vary more than the
    policies do.

    Returns:
        {"a - b": {metric: {"mean", "lo", "hi", "n"}}} in the units of :func:`aggregate`.
    """
    out = {}
    for a, b in pairs:
        out[f"{a} - {b}"] = {}
        for key, _, scale in METRICS:
            vals = [None if r["rows"][a][key] is None or r["rows"][b][key] is None
                    else scale * (float(r["rows"][a][key]) - float(r["rows"][b][key])) for r in scenes]
            mean, lo, hi = bootstrap_ci(vals, seed=seed)
            out[f"{a} - {b}"][key] = {"mean": mean, "lo": lo, "hi": hi, "n": sum(v is not None for v in vals)}
    return out


def table_markdown(result: dict) -> str:
    """The closed-loop table (mean [95 % bootstrap interval]) as Markdown, then the paired differences."""
    cell = "{mean:.1f} [{lo:.1f}, {hi:.1f}]"
    lines = [f"Closed loop, {result['episodes']} held-out scenes (synth seed {result['seed']}, "
             f"{result['duration_s']:g} s, policy from {TAKEOVER_S} s); mean [95 % bootstrap interval "
             "over episodes]; time to clear over the episodes that cleared.", "",
             "| policy | " + " | ".join(label for _, label, _ in METRICS) + " |",
             "|---" * (len(METRICS) + 1) + "|"]
    for name, row in result["table"].items():
        cells = [cell.format(**row[k]) if row[k]["n"] else "-" for k, _, _ in METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if result.get("differences"):
        lines.append("| *paired differences over the same scenes (mean [95 % bootstrap interval])* |"
                     + " |" * len(METRICS))
        for name, row in result["differences"].items():
            cells = [cell.format(**row[k]) if row[k]["n"] else "-" for k, _, _ in METRICS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _scene_jobs(indices, policies, seed, duration, options, workers: int):
    """Per-scene results in order; ``workers`` > 1 runs scenes in that many processes."""
    if workers <= 1:
        for i in indices:
            yield run_scene(i, policies, seed, duration, options)
        return
    ctx = multiprocessing.get_context("spawn")
    n = len(indices)
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=torch.set_num_threads, initargs=(1,))
    with pool:
        yield from pool.map(run_scene, indices, [policies] * n, [seed] * n, [duration] * n, [options] * n)


def run_table(policies: list[Policy], episodes: int = 24, seed: int = HELD_OUT_SEED,
              duration: float = EPISODE_S, options: dict | None = None, out_dir=None, replay: bool = True,
              workers: int = 1, progress: bool = True) -> dict:
    """Closed-loop table over scenes 0 .. episodes - 1 of ``seed``, one episode per policy and scene.

    Args:
        policies: the rows (distinct names). episodes: scenes per policy. seed: synth seed of the
            held-out scenes. duration: seconds per scene. options: SynthOptions keywords.
        out_dir: where closed_loop.json / .md (and the replay) go; None writes nothing.
        replay: write the BEV replay of the scene where the message changes the outcome most.
        workers: processes running scenes in parallel.
    Returns:
        dict: seed, episodes, duration_s, scenes (per-scene rows), table (:func:`aggregate`),
        differences (:func:`differences` of the first model row against every other model row),
        markdown, files (when written), replay (the scene chosen, when written).
    """
    names = [p.name for p in policies]
    if len(set(names)) != len(names):
        raise ValueError(f"run_table: policy names must differ, got {names}")
    if episodes < 1:
        raise ValueError(f"run_table: episodes must be >= 1, got {episodes}")
    scenes = []
    bar = tqdm(total=episodes, desc="drive", unit="scene", disable=not progress)
    for res in _scene_jobs(list(range(episodes)), policies, seed, duration, options, workers):
        scenes.append(res)
        bar.update(1)
    bar.close()
    models = [p.name for p in policies if isinstance(p, ModelPolicy)]
    result = {"seed": seed, "episodes": episodes, "duration_s": duration, "takeover_s": TAKEOVER_S,
              "scenes": scenes, "table": aggregate(scenes, names),
              "differences": differences(scenes, [(models[0], m) for m in models[1:]])}
    result["markdown"] = table_markdown(result)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = []
        if replay:
            result["replay"] = write_replay(scenes, policies, out, seed, duration, options)
            files += result["replay"]["files"]
        (out / "closed_loop.md").write_text(result["markdown"] + "\n")
        (out / "closed_loop.json").write_text(json.dumps(json_safe(result), indent=1))
        result["files"] = [str(out / "closed_loop.md"), str(out / "closed_loop.json"), *files]
    return result


# --------------------------------------------------------------------------- replay
def _outcome_gap(a: dict, b: dict) -> float:
    """How differently two episodes of one scene ended: collision counts 2, off-road 1, plus the
    difference of route completion."""
    return (2.0 * abs(a["collision"] - b["collision"]) + abs(a["offroad"] - b["offroad"])
            + abs(a["route_completion"] - b["route_completion"]))


def write_replay(scenes: list[dict], policies: list[Policy], out: Path, seed: int = HELD_OUT_SEED,
                 duration: float = EPISODE_S, options: dict | None = None) -> dict:
    """BEV replay (GIF and PNG) of the scene where dropping the message changes the outcome most.

    Compares the first model row with the message against the first without it; without such a
    pair, the first model row alone is replayed on scene 0. The two episodes are run again with
    their frames recorded (they are deterministic) and drawn side by side.

    Returns:
        dict: scene, gap (:func:`_outcome_gap`, 0: no episode changed), files.
    """
    models = [p for p in policies if isinstance(p, ModelPolicy)]
    with_msg = next((p for p in models if not p.drop_message), None)
    without = next((p for p in models if p.drop_message), None)
    pair = [p for p in (with_msg, without) if p is not None] or [policies[0]]
    gaps = [_outcome_gap(r["rows"][pair[0].name], r["rows"][pair[-1].name]) for r in scenes]
    best = int(np.argmax(gaps))
    index = scenes[best]["scene"]
    scene, logged, _ = initial_scene(seed, index, duration, make_options(**(options or {})))
    panels = []
    for p in pair:
        ep = run_episode(scene, p, seed=seed, logged=logged, write_sensors=True, record_frames=True)
        panels.append(ep.frames)
    grid = pair[0].cfg.grid if isinstance(pair[0], ModelPolicy) else ModelConfig.lite().grid
    gif, png = out / "closed_loop_replay.gif", out / "closed_loop_replay.png"
    save_replay_gif(panels, grid, gif)
    last = min(len(f) for f in panels) - 1
    closed_loop_frame_figure([f[last] for f in panels], grid).savefig(png, dpi=100)
    return {"scene": index, "gap": float(gaps[best]), "files": [str(gif), str(png)]}
