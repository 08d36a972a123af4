"""Closed-loop driving (v2xwam_lite.closedloop): the world, the controller, the inputs, the metrics.

Scenes use the coarse sensors of conftest.py (8 beams, 96 x 54 images) and short durations; the
model rows use ModelConfig.tiny() with random weights (what is checked is the machinery, not skill).
"""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image
from utils import COARSE_SENSORS

from v2xwam_lite import closedloop as cl
from v2xwam_lite.baselines import constant_velocity_plan
from v2xwam_lite.cli import main
from v2xwam_lite.config import ModelConfig
from v2xwam_lite.data.samples import SPDDataset, collate
from v2xwam_lite.data.synth.options import FRAME_DT, SIM_START, make_options
from v2xwam_lite.data.synth.scene import build_scene
from v2xwam_lite.data.synth.traffic import Actor
from v2xwam_lite.data.synth.world import Polyline
from v2xwam_lite.metrics import l2_error
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.viz import save_replay_gif

COARSE = COARSE_SENSORS


@pytest.fixture(scope="module")
def left_turn():
    """Scene 1 of seed 3 (a left turn), 8 s, coarse sensors: (scene at SIM_START, logged run)."""
    scene, logged, _ = cl.initial_scene(3, 1, 8.0, make_options(**COARSE))
    return scene, logged


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    cfg = ModelConfig.tiny()
    return V2XWAM(cfg).eval(), cfg


def _pose_error(world: cl.ClosedLoopWorld, rec) -> np.ndarray:
    """(A,) largest position error of each actor over the steps where both runs have it alive."""
    k = world.n
    both = world.alive & rec.alive[:, :k]
    d = np.hypot(world.x - rec.x[:, :k], world.y - rec.y[:, :k])
    return np.where(both, d, 0.0).max(axis=1)


# --------------------------------------------------------------------------- the world
@pytest.mark.slow  # synthesizes and simulates a scene
def test_expert_episode_reproduces_the_logged_scene(left_turn):
    scene, _ = left_turn
    _, rec, _, _ = build_scene(3, 1, 8.0, make_options(**COARSE))         # what synthesize writes
    ep = cl.run_episode(scene, cl.ExpertPolicy(), seed=3)
    w, k = ep.world, ep.world.n
    assert ep.collision is None and w.filled == k
    for name in ("x", "y", "yaw", "v"):
        np.testing.assert_allclose(getattr(w, name), getattr(rec, name)[:, :k], rtol=0, atol=1e-9)
    assert np.array_equal(w.alive, rec.alive[:, :k])


def test_replaying_the_expert_plans_through_the_controller_reproduces_the_log(left_turn):
    scene, logged = left_turn
    ep = cl.run_episode(scene, cl.LogReplayPolicy(logged), seed=3)
    err = _pose_error(ep.world, logged)
    # the controller reaches each logged waypoint along an arc, so the ego stays within centimetres
    # to decimetres of the log through the turn, and the traffic reacting to it within half a metre
    assert err[0] < 0.35, err[0]
    assert err[1:].max() < 0.5, err[1:].max()
    assert ep.metrics["route_completion"] > 0.0 and not ep.metrics["collision"]


def test_driving_into_a_parked_car_collides_at_the_step_the_geometry_says():
    scene, _, _ = cl.initial_scene(3, 0, 8.0, make_options(**COARSE))     # a straight crossing
    ego = scene.actors[0]
    v0, l_car = ego.v, 4.5
    steps_before = int(15.0 / (v0 * FRAME_DT))
    gap = (steps_before + 0.5) * v0 * FRAME_DT                             # ego front -> car rear, metres
    x, y, yaw = ego.path.pose(ego.s + ego.l / 2 + gap + l_car / 2)
    car = Actor(1, "Car", (l_car, 1.8, 1.5), "parked", (0, 0, 0), 60.0,
                pose0=(float(x), float(y), float(yaw)))
    ego.zones = {}
    scene = replace(scene, actors=[ego, car])

    class Straight(cl.Policy):
        name = "straight at constant speed"

        def plan(self, episode):
            v = episode.world.ego.v
            return cl.Plan(np.array([[v * cl.PLAN_DT * tau, 0.0] for tau in range(1, 11)]))

    ep = cl.run_episode(scene, Straight(), seed=3, takeover_s=SIM_START)
    # at constant speed the front closes the gap v0 dt per step: first overlap after gap / (v0 dt)
    expected = math.floor(gap / (v0 * FRAME_DT)) + 1
    assert ep.collision == (expected, 1)
    assert ep.metrics["collision"] and ep.metrics["collided_with"] == "Car"
    # a parked car hit head-on is the ego's fault (nuPlan: a stopped actor)
    assert ep.metrics["collision_at_fault"] and not ep.metrics["collision_not_at_fault"]
    assert ep.metrics["collision_kind"] == "stopped actor"
    assert ep.metrics["collision_time_s"] == pytest.approx(SIM_START + expected * FRAME_DT)


# --------------------------------------------------------------------------- the model's input
@pytest.mark.slow  # simulates an episode
def test_inputs_built_in_the_loop_equal_those_of_the_synthesized_folder(spd_folder, tiny_model):
    _, cfg = tiny_model
    scene, logged, _ = cl.initial_scene(0, 0, 7.5, make_options(**COARSE))   # scene 0 of conftest's folder
    got = {}

    class Probe(cl.Policy):
        name, needs_sensors = "probe", True

        def plan(self, episode):
            got[episode.sensors.frames[-1][0]] = episode.dataset(cfg).latest()
            return cl.LogReplayPolicy(logged).plan(episode)

    cl.run_episode(scene, Probe(), seed=0, logged=logged, duration=2.0)
    ds = SPDDataset(spd_folder, "all", grid=cfg.grid, history=cfg.history, horizon=cfg.horizon,
                    img_size=cfg.img_size, tau_c=cfg.tau_c, verbose=False)
    spec = next(s for s in ds.specs if s.sequence == "0000" and s.frame == "000015")
    want = ds.build_inputs(spec)
    assert set(got["000015"]) == set(want)
    for key, value in want.items():
        assert torch.equal(got["000015"][key], value), key


def test_open_loop_l2_of_the_expert_is_zero_and_of_constant_velocity_is_the_metric(spd_folder, tiny_model):
    _, cfg = tiny_model
    cv = cl.ConstantVelocityPolicy(cfg)
    l2 = cl.open_loop_l2(spd_folder, [cl.ExpertPolicy(), cv])
    ds = SPDDataset(spd_folder, "all", grid=cfg.grid, history=cfg.history, horizon=cfg.horizon,
                    img_size=cfg.img_size, tau_c=cfg.tau_c, verbose=False)
    batch = collate([{**ds.build_inputs(s), **ds.build_targets(s)} for s in ds.specs])
    want = l2_error(constant_velocity_plan(batch, cfg)["traj"], batch["traj"])["avg"]
    assert l2[cl.ExpertPolicy.name] == 0.0
    assert l2[cv.name] == pytest.approx(want, rel=1e-6)


# --------------------------------------------------------------------------- controller and geometry
def test_track_waypoint_follows_the_arc_through_the_waypoint():
    R, v0, dt = 20.0, 8.0, cl.PLAN_DT
    theta = 4.2 / R                                      # 4.2 m of arc: a = 2 (4.2 - 4) / dt^2
    wp = (R * math.sin(theta), R * (1 - math.cos(theta)))
    limits = cl.KinematicLimits()
    a, kappa = cl.track_waypoint(wp, v0, limits, dt)
    assert kappa == pytest.approx(1 / R) and a == pytest.approx(2 * (4.2 - v0 * dt) / dt ** 2)
    x = y = yaw = 0.0
    v = v0
    for _ in range(5):
        x, y, yaw, v = cl.advance(x, y, yaw, v, a, kappa, dt / 5)
    assert (x, y, yaw) == pytest.approx((wp[0], wp[1], theta), abs=1e-9)
    # beyond the limits: too far ahead accelerates at a_max; behind the ego stops; a tight arc is capped
    assert cl.track_waypoint((20.0, 0.0), v0, limits)[0] == limits.a_max
    assert cl.track_waypoint((-1.0, 0.0), v0, limits) == (max(limits.a_min, -v0 / dt), 0.0)
    assert cl.track_waypoint((1.0, 1.0), v0, limits)[1] == pytest.approx(limits.kappa_max)


def test_advance_stops_at_zero_speed_after_the_braking_distance():
    x, y, yaw, v = cl.advance(0.0, 0.0, 0.0, 4.0, -8.0, 0.0, 1.0)          # stops after 0.5 s
    assert (x, v) == pytest.approx((4.0 ** 2 / (2 * 8.0), 0.0)) and y == 0.0


def test_route_position_projects_onto_the_route():
    line = Polyline(np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]]))
    assert cl.route_position(line, np.array([12.3, 1.5]), 10.0) == pytest.approx((12.3, 1.5))
    assert cl.route_position(line, np.array([48.0, 20.0]), 70.0) == pytest.approx((70.0, 2.0))


# --------------------------------------------------------------------------- metrics
def test_jerk_of_a_cubic_and_lateral_acceleration_on_a_circle():
    t = np.arange(0, 61) * FRAME_DT
    c = 0.05
    jerk, lat = cl.kinematic_extremes(c * t ** 3, np.zeros_like(t), np.zeros_like(t))
    assert jerk == pytest.approx(6 * c, rel=1e-9) and lat == 0.0
    R, v = 25.0, 10.0
    phi = v * t / R
    jerk, lat = cl.kinematic_extremes(R * np.sin(phi), R * (1 - np.cos(phi)), phi)
    assert lat == pytest.approx(v ** 2 / R, rel=1e-3) and jerk == pytest.approx(0.0, abs=1e-6)


def _hand_built_world(scene, s, lat):
    """A world whose ego drove arc lengths ``s`` at lateral offsets ``lat`` along its route."""
    w = cl.ClosedLoopWorld(scene)
    path = scene.actors[0].path
    x, y, yaw = path.pose(np.asarray(s))
    w.x[0, :len(s)] = x - np.sin(yaw) * lat
    w.y[0, :len(s)] = y + np.cos(yaw) * lat
    w.yaw[0, :len(s)] = yaw
    w.ego_s[:len(s)], w.ego_lat[:len(s)] = s, lat
    return w, len(s) - 1


def test_route_completion_progress_and_clearing_on_hand_built_trajectories(left_turn):
    scene, _ = left_turn
    ego = scene.actors[0]
    m = scene.junction.markers(ego.path)
    goal = m.s_out + ego.l / 2 + cl.GOAL_PAST_JUNCTION
    s0 = ego.s
    s = np.linspace(s0, s0 + 0.5 * (goal - s0), 50)
    w, k1 = _hand_built_world(scene, s, np.zeros(50))
    out = cl.episode_metrics(w, 0, k1, None)
    assert out["route_completion"] == pytest.approx(0.5) and out["progress_m"] == pytest.approx(s[-1] - s0)
    assert not out["offroad"] and not out["collision"]
    # leaving the route at step 20 ends route completion there; clearing the junction later does not count
    s = np.linspace(s0, goal + 5.0, 60)
    lat = np.where(np.arange(60) >= 20, 3.0, 0.0)
    w, k1 = _hand_built_world(scene, s, lat)
    out = cl.episode_metrics(w, 0, k1, None)
    assert out["route_completion"] == pytest.approx((s[19] - s0) / (goal - s0))
    assert out["time_to_clear_s"] is None and out["cleared"] is False
    w, k1 = _hand_built_world(scene, s, np.zeros(60))
    out = cl.episode_metrics(w, 0, k1, None)
    first = int(np.flatnonzero(s - ego.l / 2 >= m.s_out)[0])
    assert out["route_completion"] == 1.0
    assert out["time_to_clear_s"] == pytest.approx(SIM_START + first * FRAME_DT)


def test_offroad_is_any_ego_corner_off_the_road_surface(left_turn):
    scene, _ = left_turn
    ego = scene.actors[0]
    s = np.linspace(ego.s, ego.s + 10.0, 10)
    lat = np.zeros(10)
    lat[4] = scene.junction.opt.half_road + 1.0 + ego.w / 2              # whole box on the sidewalk
    w, k1 = _hand_built_world(scene, s, lat)
    out = cl.episode_metrics(w, 0, k1, None)
    assert out["offroad"] and out["offroad_fraction"] == pytest.approx(0.1)


def test_bootstrap_interval_on_known_data():
    assert cl.bootstrap_ci([2.5] * 10) == (2.5, 2.5, 2.5)
    mean, lo, hi = cl.bootstrap_ci([0.0, 1.0] * 200 + [None, math.nan], seed=1)
    half = 1.96 * math.sqrt(0.25 / 400)                                   # normal approximation
    assert mean == 0.5
    assert lo == pytest.approx(0.5 - half, abs=0.01) and hi == pytest.approx(0.5 + half, abs=0.01)
    assert cl.bootstrap_ci([0.0, 1.0] * 200, seed=1) == (mean, lo, hi)
    assert all(math.isnan(v) for v in cl.bootstrap_ci([None]))


def test_paired_differences_follow_the_scenes():
    def row(collision, completion):
        return {**{k: 0.0 for k, _, _ in cl.METRICS}, "collision": collision, "route_completion": completion,
                "time_to_clear_s": None}

    # the message avoids the collision of scene 1 and completes 0.2 more of every route
    scenes = [{"rows": {"a": row(0, 1.0), "b": row(0, 0.8)}}, {"rows": {"a": row(0, 0.6), "b": row(1, 0.4)}},
              {"rows": {"a": row(0, 0.9), "b": row(0, 0.7)}}]
    d = cl.differences(scenes, [("a", "b")])["a - b"]
    assert d["collision"]["mean"] == pytest.approx(-100.0 / 3) and d["collision"]["n"] == 3
    assert d["route_completion"] == {"mean": pytest.approx(20.0), "lo": pytest.approx(20.0),
                                     "hi": pytest.approx(20.0), "n": 3}                 # percent, every scene
    assert d["time_to_clear_s"]["n"] == 0 and math.isnan(d["time_to_clear_s"]["mean"])


# --------------------------------------------------------------------------- model, replay, table, CLI
@pytest.mark.slow  # simulates three episodes
def test_model_episode_with_and_without_the_message_and_its_replay(left_turn, tiny_model, tmp_path):
    scene, logged = left_turn
    model, cfg = tiny_model
    panels = []
    for drop in (False, True):
        policy = cl.ModelPolicy(model, cfg, "tiny", drop_message=drop)
        ep = cl.run_episode(scene, policy, seed=3, logged=logged, duration=3.0, record_frames=True)
        assert len(ep.frames) == 3 or ep.collision is not None       # plans at 1.5, 2.0, 2.5 s; 3.0 s ends it
        frame = ep.frames[0]
        assert frame["plan"].shape == (cfg.horizon, 2) and frame["occ"].shape == (cfg.grid.nx, cfg.grid.ny)
        assert set(frame["seen"]) <= {"ego", "roadside", "none"} and len(frame["seen"]) == len(frame["boxes"])
        panels.append(ep.frames)
    path = save_replay_gif(panels, cfg.grid, tmp_path / "replay.gif", dpi=40)
    with Image.open(path) as gif:
        assert gif.n_frames == max(len(p) for p in panels)


@pytest.mark.slow  # simulates the table's episodes
def test_table_runs_every_row_and_writes_its_files(tiny_model, tmp_path):
    model, cfg = tiny_model
    rows = [cl.ModelPolicy(model, cfg, "tiny"), cl.ModelPolicy(model, cfg, "tiny dropped", drop_message=True),
            cl.ConstantVelocityPolicy(cfg), cl.ExpertPolicy()]
    res = cl.run_table(rows, episodes=1, seed=3, duration=7.5, options=COARSE, out_dir=tmp_path,
                       replay=False, progress=False)
    assert list(res["table"]) == [r.name for r in rows]
    assert res["table"][cl.ExpertPolicy.name]["open_loop_l2"]["mean"] == 0.0
    assert all(f"| {r.name} |" in res["markdown"] for r in rows)
    assert list(res["differences"]) == ["tiny - tiny dropped"]
    assert "| tiny - tiny dropped |" in res["markdown"]
    assert (tmp_path / "closed_loop.md").read_text().strip() == res["markdown"]
    stored = json.loads((tmp_path / "closed_loop.json").read_text())
    assert [r["scene"] for r in stored["scenes"]] == [0]
    assert set(stored["scenes"][0]["rows"]) == set(res["table"])


class ThreadProbe(cl.ConstantVelocityPolicy):
    """Constant velocity that notes the torch thread count at every plan (module level: workers pickle it)."""

    name = "thread probe"

    def __init__(self, cfg):
        super().__init__(cfg)
        self.seen = []

    def plan(self, episode):
        self.seen.append(torch.get_num_threads())
        return super().plan(episode)


@pytest.mark.slow  # simulates the table's episodes
def test_every_episode_runs_with_the_table_thread_count_and_the_table_records_it(tmp_path):
    probe = ThreadProbe(replace(ModelConfig.tiny(), horizon=6))   # 3 s ahead: logged samples in 5 s
    before = torch.get_num_threads()
    torch.set_num_threads(2)                      # what a serial run inherits from the shell
    try:
        res = cl.run_table([probe, cl.ExpertPolicy()], episodes=1, seed=3, duration=5.0, options=COARSE,
                           out_dir=tmp_path, replay=False, progress=False)
        after = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    # plans at 1.5, 2.0, .., 4.5 s, each on the one thread the workers use; the caller's count is back
    assert probe.seen == [1] * 7 and after == 2
    assert cl.EPISODE_THREADS == 1
    assert res["threads"] == 1 and [s["threads"] for s in res["scenes"]] == [1]
    stored = json.loads((tmp_path / "closed_loop.json").read_text())
    assert stored["threads"] == 1 and stored["replan_hz"] == 2.0
    assert stored["controller"]["law"] == "track_waypoint" and stored["controller"]["a_min_mps2"] == -7.0
    assert stored["controller"]["kappa_max_per_m"] == pytest.approx(math.tan(math.radians(30.0)) / 2.7)
    assert res["markdown"].splitlines()[-1].startswith("Every episode ran with 1 torch thread;")
    assert "re-planning at 2 Hz" in res["markdown"]
    with pytest.raises(ValueError, match="threads .* got 0"):
        cl.run_table([probe], episodes=1, threads=0, progress=False)


@pytest.mark.slow
def test_one_worker_and_two_workers_drive_the_same_episodes(tiny_model):
    model, cfg = tiny_model
    rows = [cl.ModelPolicy(model, cfg, "tiny"), cl.ExpertPolicy()]
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        serial = cl.run_table(rows, episodes=2, seed=3, duration=7.5, options=COARSE, progress=False)
        pooled = cl.run_table(rows, episodes=2, seed=3, duration=7.5, options=COARSE, workers=2,
                              progress=False)
    finally:
        torch.set_num_threads(before)
    assert [s["threads"] for s in serial["scenes"]] == [s["threads"] for s in pooled["scenes"]] == [1, 1]
    assert serial["scenes"] == pooled["scenes"]       # metric for metric, bit for bit


def test_drive_names_a_missing_checkpoint(tmp_path, capsys):
    assert main(["drive", "--ego-only-ckpt", str(tmp_path / "twin.pt"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "twin.pt" in err[0] and "--ego-only-ckpt" in err[0]


# --------------------------------------------------------------------------- at fault, progress, completion
def _two_car_world(scene, ego_pose, ego_v, car_pose, car_v, car_size=(4.5, 1.8)):
    """A world of the ego and one car, both placed by hand at recorded step 0."""
    ego = scene.actors[0]
    car = Actor(1, "Car", (*car_size, 1.5), "parked", (0, 0, 0), 60.0, pose0=car_pose)
    w = cl.ClosedLoopWorld(replace(scene, actors=[ego, car]))
    for i, (pose, v) in enumerate(((ego_pose, ego_v), (car_pose, car_v))):
        w.x[i, 0], w.y[i, 0], w.yaw[i, 0] = pose
        w.v[i, 0], w.alive[i, 0] = v, True
    return w


def test_collisions_at_fault_and_not_at_fault_follow_the_rule(left_turn):
    scene, _ = left_turn
    ego = scene.actors[0]
    lane = scene.junction.lanes["arm0_in"].line                 # a straight approach lane
    x, y, yaw = (float(c) for c in lane.pose(10.0))
    fwd, left = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    ahead = (ego.l + 4.5) / 2 - 0.2                             # centres 0.2 m closer than touching
    beside = (ego.w + 1.8) / 2 - 0.2

    def fault(ego_shift, ego_v, car_shift, car_v):
        e = np.array([x, y]) + ego_shift
        c = e + car_shift
        w = _two_car_world(scene, (*e, yaw), ego_v, (*c, yaw), car_v)
        assert w.ego_collision(0) == 1
        return cl.collision_fault(w, 0, 1)

    assert fault(0 * fwd, 5.0, ahead * fwd, 0.0) == (True, "stopped actor")       # parked car ahead
    assert fault(0 * fwd, 5.0, ahead * fwd, 2.0) == (True, "front")               # slower car ahead
    assert fault(0 * fwd, 5.0, -ahead * fwd, 9.0) == (False, "rear")              # rear-ended
    assert fault(0 * fwd, 0.0, -ahead * fwd, 9.0) == (False, "stopped ego")
    # side contact: not its fault inside one lane, its fault straddling the lane line
    assert fault(0 * fwd, 5.0, beside * left, 5.0) == (False, "side, in one lane")
    straddle = -scene.junction.opt.lane_width / 2 * left        # centre on the line of arm0_in and arm0_out
    assert fault(straddle, 5.0, beside * left, 5.0) == (True, "side, not in one lane")
    u, v = cl.contact_point((0.0, 0.0, 4.0, 2.0, 0.0), (3.5, 0.0, 4.0, 2.0, 0.0))
    assert (u, v) == pytest.approx((1.75, 0.0))                  # overlap [1.5, 2] x [-1, 1]
    assert cl.contact_point((0.0, 0.0, 4.0, 2.0, 0.0), (9.0, 0.0, 4.0, 2.0, 0.0)) is None


def test_progress_on_route_is_clipped_and_a_turn_stopped_at_the_junction_is_not_completed(left_turn):
    scene, _ = left_turn
    ego = scene.actors[0]
    m = scene.junction.markers(ego.path)
    goal = m.s_out + ego.l / 2 + cl.GOAL_PAST_JUNCTION
    s0 = ego.s
    length = ego.path.length - s0
    # backwards: old progress negative, progress on route 0
    w, k1 = _hand_built_world(scene, np.linspace(s0, s0 - 3.0, 20), np.zeros(20))
    out = cl.episode_metrics(w, 0, k1, None)
    assert out["progress_m"] == pytest.approx(-3.0) and out["progress_on_route_m"] == 0.0
    assert out["route_length_m"] == pytest.approx(length) and not out["route_completed"]
    # beyond the route's end: clipped at its length
    w, k1 = _hand_built_world(scene, np.linspace(s0, ego.path.length + 5.0, 40), np.zeros(40))
    out = cl.episode_metrics(w, 0, k1, None)
    assert out["progress_on_route_m"] == pytest.approx(length) and out["route_completed"]
    # a departure at step 20 ends the progress there, whatever the ego does after it
    s = np.linspace(s0, goal + 5.0, 60)
    w, k1 = _hand_built_world(scene, s, np.where(np.arange(60) >= 20, 3.0, 0.0))
    out = cl.episode_metrics(w, 0, k1, None)
    assert out["progress_on_route_m"] == pytest.approx(s[19] - s0) and not out["route_completed"]
    # the turn driven to the junction exit and stopped there: most of the route, not completed
    w, k1 = _hand_built_world(scene, np.linspace(s0, m.s_out, 30), np.zeros(30))
    out = cl.episode_metrics(w, 0, k1, None)
    assert 0.5 < out["route_completion"] < 1.0 and not out["route_completed"]
    assert out["collision_kind"] is None
    assert not out["collision_at_fault"] and not out["collision_not_at_fault"]


def _rows(**values):
    return {**{k: 0.0 for k, _, _ in cl.METRICS}, "time_to_clear_s": None, **values}


def test_aggregate_counts_routes_completed_and_splits_by_command():
    scenes = [{"command": "left", "rows": {"a": _rows(route_completed=True, route_completion=1.0)}},
              {"command": "left", "rows": {"a": _rows(route_completed=False, route_completion=0.5)}},
              {"command": "follow", "rows": {"a": _rows(route_completed=True, route_completion=1.0)}}]
    table = cl.aggregate(scenes, ["a"])["a"]
    assert table["route_completed"]["count"] == 2
    assert table["route_completed"]["mean"] == pytest.approx(200 / 3)
    assert table["route_completion"]["mean"] == pytest.approx(250 / 3)
    per = cl.by_command(scenes, ["a"])
    assert list(per) == ["left", "follow"] and per["left"]["episodes"] == 2
    assert per["left"]["table"]["a"]["route_completed"]["count"] == 1
    assert per["follow"]["table"]["a"]["route_completion"]["mean"] == pytest.approx(100.0)


def test_results_written_before_the_new_metrics_still_aggregate_and_compare():
    old = [k for k, _, _ in cl.METRICS[:9]]                       # the keys of a stored table
    rows = [{"rows": {"a": {k: 1.0 for k in old}, "b": {k: 0.5 for k in old}}} for _ in range(3)]
    table = cl.aggregate(rows, ["a", "b"])
    assert list(table["a"]) == old
    assert table["a"]["collision"] == {"mean": 100.0, "lo": 100.0, "hi": 100.0, "n": 3}
    d = cl.differences(rows, [("a", "b")])["a - b"]
    assert list(d) == old and d["progress_m"]["mean"] == pytest.approx(0.5)
    md = cl.table_markdown({"episodes": 3, "seed": 1, "duration_s": 20.0, "table": table,
                            "differences": {"a - b": d}})
    assert md.splitlines()[2].count("|") == len(old) + 2 and "at-fault" not in md


def test_differences_against_constant_velocity_pair_every_row():
    scenes = [{"command": "left", "rows": {n: _rows(route_completed=n == "m", progress_on_route_m=p)
                                           for n, p in (("m", 10.0), ("constant velocity", 4.0))}}]
    d = cl.differences(scenes, [("m", "constant velocity")])["m - constant velocity"]
    assert d["route_completed"]["mean"] == 100.0 and d["progress_on_route_m"]["mean"] == 6.0


# --------------------------------------------------------------------------- controllers, diagnostics
def test_the_pursuit_controller_replays_the_log_and_every_keyframe_is_logged(left_turn):
    scene, logged = left_turn
    ep = cl.run_episode(scene, cl.LogReplayPolicy(logged), seed=3, controller="pursuit")
    err = _pose_error(ep.world, logged)
    assert err[0] < 0.5, err[0] and not ep.metrics["collision"]
    assert ep.controller == "pursuit" and len(ep.keyframes) == 13               # plans at 1.5, 2.0, .., 7.5 s
    first = ep.keyframes[0]
    assert first["t"] == pytest.approx(1.5) and first["mode_index"] is None and first["command"] is None
    assert first["speed"] == pytest.approx(logged.v[0, cl._steps_of(1.5)])
    with pytest.raises(ValueError, match="controller must be one of waypoint, pursuit, got 'lqr'"):
        cl.run_episode(scene, cl.LogReplayPolicy(logged), seed=3, controller="lqr")


def test_reset_every_puts_the_ego_back_onto_the_log(left_turn):
    scene, logged = left_turn
    rows = cl.compounding_rows(scene, logged, cl.ConstantVelocityPolicy(), seed=3, every=(1.0, 2.0))
    assert [r["resets"] for r in rows] == [6, 3]                 # at 2.5, 3.5, .., 7.5 s and 3.5, 5.5, 7.5 s
    assert all(r["drift_max_m"] >= r["drift_m"] > 0.0 for r in rows)
    ep = cl.run_episode(scene, cl.ConstantVelocityPolicy(), seed=3, logged=logged, reset_every=2.0)
    for t, _ in ep.resets:                                       # the recorded state at a reset is the log's
        k = cl._steps_of(t)
        assert (ep.world.x[0, k], ep.world.y[0, k], ep.world.v[0, k]) == (logged.x[0, k], logged.y[0, k],
                                                                          logged.v[0, k])
    with pytest.raises(ValueError, match="multiple of 0.5 s, got 0.3"):
        cl.run_episode(scene, cl.ConstantVelocityPolicy(), seed=3, logged=logged, reset_every=0.3)
    with pytest.raises(ValueError, match="reset_every needs the logged run"):
        cl.run_episode(scene, cl.ConstantVelocityPolicy(), seed=3, reset_every=1.0)


def test_noisy_waypoints_have_the_requested_mean_size_and_the_noisy_log_row():
    rng = np.random.default_rng(0)
    noise = np.array([0.1, 0.5])
    err = np.stack([np.hypot(*(cl.noisy_waypoints(np.zeros((2, 2)), noise, rng)).T) for _ in range(20000)])
    assert err.mean(0) == pytest.approx(noise, rel=0.02)          # mean norm = sigma sqrt(pi / 2)
    with pytest.raises(ValueError, match="noise_m must be finite and >= 0"):
        cl.noisy_waypoints(np.zeros((2, 2)), -1.0, rng)


def test_the_noisy_log_row_with_zero_noise_is_the_log_replay(left_turn):
    scene, logged = left_turn
    clean = cl.run_episode(scene, cl.LogReplayPolicy(logged), seed=3, duration=4.0).metrics
    row = cl.noisy_log_row(scene, logged, 3, 0.0, duration=4.0)
    assert {k: row[k] for k in clean} == clean and row["noise_m"] == [0.0] * 10
    noisy = [cl.noisy_log_row(scene, logged, 3, 0.3, duration=4.0) for _ in range(2)]
    assert noisy[0] == noisy[1]                                  # the same draws: the same episode
    assert noisy[0]["progress_m"] != clean["progress_m"] and noisy[0]["max_lat_acc"] != clean["max_lat_acc"]


def test_the_copycat_probe_zeroes_the_ego_dynamics_and_swaps_the_turns():
    batch = {"ego_state": torch.tensor([[5.0, 0.1, 1.0, -2.0, 0.3], [4.0, 0.0, 0.5, 0.5, -0.2]]),
             "command": torch.tensor([1, 2]), "img_ego": torch.zeros(2, 3, 4, 4)}
    out = cl.probe_inputs(batch, zero_dynamics=True, swap_turns=True)
    assert torch.equal(out["ego_state"], torch.tensor([[5.0, 0.1, 0.0, 0.0, 0.0], [4.0, 0.0, 0.0, 0.0, 0.0]]))
    assert out["command"].tolist() == [2, 1] and out["img_ego"] is batch["img_ego"]
    assert batch["ego_state"][0, 2] == 1.0                       # the input is not changed
    assert cl.probe_inputs({"command": torch.tensor([0, 3])}, swap_turns=True)["command"].tolist() == [0, 3]


def test_the_model_drives_its_preliminary_or_refined_plan_open_loop(tiny_model):
    model, cfg = tiny_model
    from v2xwam_lite.contract import random_batch
    batch = random_batch(cfg, 2)
    refined, prelim = cl.plan_choice_policies(model, cfg)
    with torch.no_grad():
        out = model(batch)
    assert torch.equal(refined.open_loop(batch, None), out["traj"])
    assert torch.equal(prelim.open_loop(batch, None), out["traj_prelim"])
    _, zeroed, swapped = cl.copycat_policies(model, cfg)
    with torch.no_grad():
        want = model(cl.probe_inputs(batch, swap_turns=True))["traj"]
    assert torch.equal(swapped.open_loop(batch, None), want) and zeroed.zero_dynamics
    with pytest.raises(ValueError, match="plan must be one of refined, prelim, got 'best'"):
        cl.ModelPolicy(model, cfg, "m", plan="best")


def test_the_keyframe_log_of_a_model_episode_and_its_figure(left_turn, tiny_model):
    scene, logged = left_turn
    model, cfg = tiny_model
    _, _, swapped = cl.copycat_policies(model, cfg)
    for policy, command in ((cl.ModelPolicy(model, cfg, "tiny"), "left"), (swapped, "right")):
        ep = cl.run_episode(scene, policy, seed=3, logged=logged, duration=2.5)
        assert [k["t"] for k in ep.keyframes] == pytest.approx([1.5, 2.0])
        for entry in ep.keyframes:
            assert entry["command"] == command and 0 <= entry["mode_index"] < cfg.modes
            assert abs(entry["rho"] - 1.0) <= cfg.lambda_rho + 1e-6 and len(entry["first_waypoint"]) == 2
    fig = cl.keyframe_log_figure(ep.keyframes, title="tiny")
    assert len(fig.axes) == 4
    assert list(fig.axes[0].lines[0].get_ydata()) == [k["speed"] for k in ep.keyframes]
    with pytest.raises(ValueError, match="keyframe log is empty"):
        cl.keyframe_log_figure([])


def test_drive_takes_the_controller_and_diagnostic_options():
    from v2xwam_lite.cli import build_parser

    args = build_parser().parse_args(["drive", "--controller", "pursuit", "--plan", "prelim", "--reset-every",
                                      "2", "--keyframe-log"])
    got = (args.controller, args.plan, args.reset_every, args.keyframe_log)
    assert got == ("pursuit", "prelim", 2.0, True)
    args = build_parser().parse_args(["drive"])
    got = (args.controller, args.plan, args.reset_every, args.keyframe_log)
    assert got == ("waypoint", "refined", None, False)


def test_drive_refuses_a_reset_period_off_the_keyframe_grid(capsys):
    assert main(["drive", "--reset-every", "0.3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--reset-every must be a positive multiple of 0.5 s, got 0.3" in err[0]
