"""The ego's tracking controllers (v2xwam_lite.closedloop.control) on analytic plans.

A plan is given at 2 Hz in the current ego-LiDAR frame, the controller runs at 10 Hz against it
frozen in the local frame, and ``closedloop.advance`` integrates the kinematic bicycle exactly.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from v2xwam_lite import closedloop as cl

DT = 0.1
REPLAN = 5                     # steps between plans: 2 Hz


def _to_ego(points: np.ndarray, pose) -> np.ndarray:
    """(N, 2) local points -> the ego frame at pose (x, y, yaw)."""
    x, y, yaw = pose
    d = points - np.array([x, y])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def _drive(ctrl, plan_of, pose, v, steps):
    """Run ``steps`` control steps, a new plan (``plan_of(pose, v)``, ego frame) every REPLAN steps.

    Returns:
        (poses (steps + 1, 3), speeds (steps + 1,), controls (steps, 2)).
    """
    poses, speeds, controls = [pose], [v], []
    for k in range(steps):
        if k % REPLAN == 0:
            ctrl.replan(plan_of(pose, v), pose, v)
        a, kappa = ctrl.step(pose, v)
        x, y, yaw, v = cl.advance(*pose, v, a, kappa, DT)
        pose = (x, y, yaw)
        poses.append(pose)
        speeds.append(v)
        controls.append((a, kappa))
    return np.array(poses), np.array(speeds), np.array(controls)


def test_a_straight_line_at_constant_speed_is_a_fixed_point_exactly():
    ctrl = cl.PursuitController(cl.KinematicLimits())
    v = 10.0                                            # 5 m per 0.5 s plan step: exact in binary

    def line(pose, v_now):
        return np.array([[5.0 * tau, 0.0] for tau in range(1, 11)])

    poses, speeds, controls = _drive(ctrl, line, (0.0, 0.0, 0.0), v, 60)
    assert (controls == 0.0).all()                      # zero steering, zero acceleration, every step
    assert (speeds == v).all() and (poses[:, 1] == 0.0).all() and (poses[:, 2] == 0.0).all()
    np.testing.assert_array_equal(poses[:, 0], np.arange(61) * 1.0)


def test_a_circle_given_as_the_plan_is_tracked():
    R, v = 20.0, 5.0
    centre = np.array([0.0, R])                         # circle through the origin, turning left

    def circle(pose, v_now):
        phi0 = math.atan2(pose[1] - centre[1], pose[0] - centre[0])   # the ego's angle on the circle
        phi = phi0 + v * 0.5 * np.arange(1, 11) / R                   # 2.5 m of arc per plan step
        return _to_ego(centre + R * np.column_stack([np.cos(phi), np.sin(phi)]), pose)

    ctrl = cl.PursuitController(cl.KinematicLimits())
    poses, speeds, controls = _drive(ctrl, circle, (0.0, -1.0, 0.0), v, 200)     # starts 1 m outside
    radial = np.abs(np.hypot(poses[:, 0] - centre[0], poses[:, 1] - centre[1]) - R)
    settled = slice(50, None)                           # after 5 s
    # the plan is a polyline inscribed in the circle: chords of 2.5 m sag by 2.5^2 / (8 R) = 0.039 m
    assert radial[0] == pytest.approx(1.0) and radial[settled].max() < 0.08, radial[settled].max()
    assert np.mean(controls[settled, 1]) == pytest.approx(1.0 / R, rel=0.02)
    assert np.abs(speeds[settled] - v).max() < 0.05


@pytest.mark.parametrize("v0", [5.0, 15.0])
def test_a_speed_step_is_smoothed_within_the_limits(v0):
    limits = cl.KinematicLimits()
    ctrl = cl.PursuitController(limits)
    v1 = 10.0

    def line(pose, v_now):                              # straight ahead at 10 m/s from where the ego is
        return np.array([[v1 * 0.5 * tau, 0.0] for tau in range(1, 11)])

    poses, speeds, controls = _drive(ctrl, line, (0.0, 0.0, 0.0), v0, 150)
    a = controls[:, 0]
    jerk = np.diff(np.concatenate([[0.0], a])) / DT     # the controller starts from zero acceleration
    assert a.max() <= limits.a_max + 1e-12 and a.min() >= limits.a_min - 1e-12
    assert np.abs(jerk).max() <= limits.jerk_max + 1e-9
    assert abs(speeds[-1] - v1) < 0.02
    assert np.abs(a).max() > 1.0                        # it did accelerate (or brake) towards 10 m/s
    assert (controls[:, 1] == 0.0).all()


def test_a_plan_that_stays_put_stops_the_car_and_it_holds_still():
    ctrl = cl.PursuitController(cl.KinematicLimits())
    poses, speeds, controls = _drive(ctrl, lambda pose, v: np.zeros((10, 2)), (0.0, 0.0, 0.0), 3.0, 40)
    assert speeds[-1] == 0.0 and (controls[:, 1] == 0.0).all()
    stopped = np.flatnonzero(speeds == 0.0)[0]
    assert (controls[stopped:, 0] == 0.0).all()         # no remembered brake once stopped


def test_the_waypoint_controller_is_the_old_law_held_between_plans():
    limits = cl.KinematicLimits()
    ctrl = cl.make_controller("waypoint", limits)
    plan = np.array([[4.2, 0.3], [8.0, 1.0]])
    ctrl.replan(plan, (1.0, 2.0, 0.5), 8.0)
    want = cl.track_waypoint(plan[0], 8.0, limits)
    assert ctrl.step((1.0, 2.0, 0.5), 8.0) == want and ctrl.step((3.0, 2.5, 0.6), 9.0) == want
    assert isinstance(cl.make_controller("pursuit", limits), cl.PursuitController)
    with pytest.raises(ValueError, match="controller must be one of waypoint, pursuit, got 'lqr'"):
        cl.make_controller("lqr", limits)


def test_look_ahead_grows_with_speed_within_its_bounds():
    ctrl = cl.PursuitController(cl.KinematicLimits(), lookahead_s=1.0, lookahead_min=3.0, lookahead_max=15.0)
    assert [ctrl.lookahead(v) for v in (0.0, 2.0, 8.0, 30.0)] == [3.0, 3.0, 8.0, 15.0]


def test_the_controller_settings_name_the_controller():
    default = cl.controller_settings()
    assert default["name"] == "waypoint" and default["law"] == "track_waypoint"
    pursuit = cl.controller_settings("pursuit")
    assert pursuit["name"] == "pursuit" and pursuit["jerk_max_mps3"] == cl.KinematicLimits().jerk_max
    with pytest.raises(ValueError, match="got 'lqr'"):
        cl.controller_settings("lqr")
