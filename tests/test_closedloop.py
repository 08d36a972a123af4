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
    assert ep.metrics["collision_time_s"] == pytest.approx(SIM_START + expected * FRAME_DT)


# --------------------------------------------------------------------------- the model's input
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


def test_drive_names_a_missing_checkpoint(tmp_path, capsys):
    assert main(["drive", "--ego-only-ckpt", str(tmp_path / "twin.pt"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "twin.pt" in err[0] and "--ego-only-ckpt" in err[0]
