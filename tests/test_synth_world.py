"""The simulator's road geometry (v2xwam_lite/data/synth/world.py) against closed-form answers.

With the default options a lane is 3.5 m wide, the road's half width is 3.5 + 3 = 6.5 m and the
junction square's half size is 9 m; the approach lanes run from 260 m to 9 m along their arm.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from v2xwam_lite.data.synth import SynthOptions, world

OPT = SynthOptions()
J, HW, W, L = OPT.junction_half, OPT.half_road, OPT.lane_width, OPT.arm_length


@pytest.fixture(scope="module")
def cross():
    return world.build_junction("cross", np.random.default_rng(0), OPT, "cross")


@pytest.fixture(scope="module")
def tee():
    return world.build_junction("tee", np.random.default_rng(0), OPT, "tee")


def shoelace(p: np.ndarray) -> float:
    """Signed area of a polygon (positive: counter-clockwise)."""
    x, y = p.T
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


# --------------------------------------------------------------------------- polylines
def test_straight_polyline_length_heading_and_pose():
    line = world.Polyline([[0.0, 0.0], [3.0, 4.0]])                      # a 5 m segment at atan2(4, 3)
    assert line.length == pytest.approx(5.0)
    np.testing.assert_allclose(np.diff(line.s), 0.5)
    np.testing.assert_allclose(line.yaw, math.atan2(4, 3))
    np.testing.assert_allclose(line.kappa[2:-2], 0.0, atol=1e-12)
    x, y, yaw = line.pose(2.5)
    assert (x, y, yaw) == pytest.approx((1.5, 2.0, math.atan2(4, 3)))
    assert line.pose(-1.0)[:2] == pytest.approx((0.0, 0.0))              # clamped to the curve
    assert line.pose(99.0)[:2] == pytest.approx((3.0, 4.0))


def test_circular_arc_curvature_and_offset_radius():
    R = 10.0
    t = np.linspace(0.0, math.pi / 2, 400)                              # counter-clockwise quarter circle
    arc = world.Polyline(np.column_stack([R * np.cos(t), R * np.sin(t)]))
    assert arc.length == pytest.approx(R * math.pi / 2, rel=1e-4)
    inner = slice(5, -5)                                                 # away from the one-sided ends
    np.testing.assert_allclose(arc.kappa[inner], 1 / R, rtol=1e-3)
    np.testing.assert_allclose(arc.yaw[inner], arc.s[inner] / R + math.pi / 2, atol=1e-4)   # tangent
    left = arc.offset(2.0)                                   # left of a left turn: the centre side
    sagitta = (0.5 * (R - 2.0) / R) ** 2 / (8 * (R - 2.0))         # resampled on chords of 0.4 m
    np.testing.assert_allclose(np.hypot(*left.xy[inner].T), R - 2.0, atol=1.01 * sagitta)
    straight = world.Polyline([[0.0, 0.0], [10.0, 0.0]]).offset(-1.5)    # right of an eastward line
    assert straight.length == pytest.approx(10.0)
    np.testing.assert_allclose(straight.xy[:, 1], -1.5)


def test_a_polyline_of_zero_length_is_refused():
    with pytest.raises(ValueError, match="positive length"):
        world.Polyline([[1.0, 1.0], [1.0, 1.0]])


def test_arm_axes_are_unit_and_the_normal_points_left():
    for a in range(4):
        u, n = world.arm_axes(a)
        np.testing.assert_array_equal(u, np.round([math.cos(a * math.pi / 2), math.sin(a * math.pi / 2)]))
        assert (u[0] * n[1] - u[1] * n[0], float(u @ n)) == (1.0, 0.0)  # n is u turned +90 deg
    np.testing.assert_allclose(world.arm_points(1, [2.0, 5.0], [1.0, -1.0]), [[-1.0, 2.0], [1.0, 5.0]])


# --------------------------------------------------------------------------- lanes and routes
def test_lane_set_and_topology_of_a_cross_and_a_tee(cross, tee):
    assert len(cross.lanes) == 4 + 4 + 4 * 3                             # in, out, every entry to every exit
    assert len(tee.lanes) == 3 + 3 + 3 * 2
    assert tee.missing not in tee.arms and len(tee.arms) == 3
    assert sorted(cross.lanes["arm0_in"].successors) == ["junction_0_1", "junction_0_2", "junction_0_3"]
    assert cross.lanes["junction_0_1"].predecessors == ["arm0_in"]
    assert cross.lanes["junction_0_1"].successors == ["arm1_out"]
    turns = {b: cross.lanes[f"junction_0_{b}"].turn for b in (1, 2, 3)}
    assert turns == {1: "RIGHT_TURN", 2: "NO_TURN", 3: "LEFT_TURN"}
    assert cross.exits(0) == [1, 2, 3]


def test_approach_exit_and_straight_lanes_are_straight_at_half_a_lane_off_the_axis(cross):
    lane_in, lane_out = cross.lanes["arm0_in"].line, cross.lanes["arm0_out"].line
    assert lane_in.length == pytest.approx(L - J) and lane_out.length == pytest.approx(L - J)
    np.testing.assert_allclose(lane_in.xy[:, 1], W / 2)        # towards the centre, left of the axis
    np.testing.assert_allclose(lane_out.xy[:, 1], -W / 2)
    np.testing.assert_allclose(lane_in.yaw, math.pi)
    straight = cross.lanes["junction_0_2"].line
    assert straight.length == pytest.approx(2 * J)
    np.testing.assert_allclose(straight.xy[:, 1], W / 2, atol=1e-9)
    assert cross.route(0, 2).length == pytest.approx(2 * (L - J) + 2 * J)


@pytest.mark.parametrize("exit_arm, radius, turn", [(1, J - W / 2, -1), (3, J + W / 2, 1)])
def test_turn_lanes_approximate_a_quarter_circle_about_the_corner(cross, exit_arm, radius, turn):
    """From arm 0 (heading west at y = W/2): right to arm 1 about (J, J), left to arm 3 about (J, -J)."""
    line = cross.lanes[f"junction_0_{exit_arm}"].line
    assert line.length == pytest.approx(radius * math.pi / 2, rel=1e-3)
    centre = np.array([J, turn * -J])
    np.testing.assert_allclose(np.hypot(*(line.xy - centre).T), radius, rtol=2e-3)
    x, y, yaw = line.pose(line.length / 2)                               # the middle of the arc, at 45 deg
    mid = centre + radius * np.array([-math.sqrt(0.5), turn * math.sqrt(0.5)])
    assert (x, y) == pytest.approx(tuple(mid), abs=0.02)
    assert math.remainder(yaw - (math.pi + turn * math.pi / 4), 2 * math.pi) == pytest.approx(0.0, abs=0.01)
    middle = slice(len(line.s) // 3, 2 * len(line.s) // 3)
    np.testing.assert_allclose(line.kappa[middle], turn / radius, rtol=0.03)


def test_route_markers_of_the_straight_route(cross):
    """Straight across from arm 0: stop line at 9 + 5.5 m, junction from 9 m to -9 m, two crosswalks."""
    m = cross.markers(cross.route(0, 2))
    assert m.s_wait == pytest.approx(L - OPT.stop_r)
    assert (m.s_in, m.s_out) == pytest.approx((L - J, L + J))
    r0, r1 = OPT.crosswalk_r
    (a0, s0, e0, q0), (a2, s2, e2, q2) = m.crossings
    assert (a0, a2) == (0, 2)
    assert (s0, e0, q0) == pytest.approx((L - r1, L - r0, W / 2))
    assert (s2, e2, q2) == pytest.approx((L + r0, L + r1, -W / 2))       # arm 2's left is -y
    assert cross.markers(cross.lanes["junction_0_2"].line) is None        # starts inside: no approach


# --------------------------------------------------------------------------- the junction area
def test_junction_polygon_is_a_chamfered_square(cross, tee):
    """Cross: (2J)^2 less four corner triangles of legs J - HW; tee: the closed side cut at HW."""
    cross_area = (2 * J) ** 2 - 4 * (J - HW) ** 2 / 2
    assert shoelace(cross.junction_polygon()) == pytest.approx(cross_area)            # counter-clockwise
    cut = 2 * ((J + HW) * (J - HW) - (J ** 2 - HW ** 2) / 2)             # 2 * integral_HW^J (J + HW - x) dx
    assert shoelace(tee.junction_polygon()) == pytest.approx(cross_area - cut)
    cw = cross.crosswalk_polygon(0)
    assert abs(shoelace(cw)) == pytest.approx((OPT.crosswalk_r[1] - OPT.crosswalk_r[0]) * 2 * HW)


def test_in_junction_inside_outside_and_the_chamfer(cross, tee):
    pts = np.array([[0.0, 0.0], [J - 0.1, 0.0], [J + 0.1, 0.0], [8.0, 7.0], [8.9, 8.9], [-8.0, -7.0]])
    np.testing.assert_array_equal(cross.in_junction(pts), [True, True, False, True, False, True])
    u = world.arm_axes(tee.missing)[0]
    closed_side = np.array([(HW - 0.1) * u, (HW + 0.1) * u])
    np.testing.assert_array_equal(tee.in_junction(closed_side), [True, False])
    np.testing.assert_array_equal(cross.in_junction(closed_side), [True, True])


def test_crosswalk_mask_and_ground_material(cross):
    r0, r1 = OPT.crosswalk_r
    on_arm0 = np.array([[(r0 + r1) / 2, 0.0], [(r0 + r1) / 2, HW + 0.5], [r1 + 1.0, 0.0]])
    np.testing.assert_array_equal(cross.crosswalk_mask(on_arm0, 0), [True, False, False])
    # centre of the junction: asphalt; a corner block beyond the sidewalk: pavement; mid-lane far out: asphalt
    ground = cross.ground_material(np.array([[0.0, 0.0], [30.0, 30.0], [100.0, W / 2]]))
    np.testing.assert_array_equal(ground, [0, 1, 0])


def test_map_data_is_a_rigid_copy_in_the_world_frame(cross):
    md = cross.map_data()
    assert len(md.lanes) == len(cross.lanes)
    lane = next(g for g in md.lanes if g.id == "arm0_in")
    width = np.hypot(*(lane.left_boundary - lane.right_boundary).T)
    np.testing.assert_allclose(width, W, atol=1e-6)                      # boundaries half a lane each side
    centre = lane.centerline
    assert float(np.hypot(*(centre[-1] - centre[0]))) == pytest.approx(L - J, abs=1e-6)
    local = cross.junction_polygon()
    assert shoelace(md.junctions[0]) == pytest.approx(shoelace(local), rel=1e-9)


def test_unknown_junction_kind_names_the_value():
    with pytest.raises(ValueError, match="'roundabout'"):
        world.build_junction("roundabout", np.random.default_rng(0), OPT, "x")
