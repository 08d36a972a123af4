"""Sec. 4.1.3 metrics on hand-computed cases, and their accumulation over a split."""
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from v2xwam_lite import metrics as M
from v2xwam_lite.geometry import box_overlap_depth, ego_boxes, trajectory_headings

T = 6


def line(B=1, direction=(1.0, 0.0), speed=1.0):
    """(B, T, 2) constant-velocity path p_tau = speed tau direction."""
    tau = torch.arange(1, T + 1, dtype=torch.float32)[:, None]
    return (speed * tau * torch.tensor(direction)).expand(B, T, 2).clone()


def boxes_on(traj, ahead=0.5, dx=0.0, dy=0.0, length=1.0, width=1.0, steps=None):
    """One axis-aligned agent per step at each waypoint + (ahead + dx, dy); valid only at ``steps`` (1-based)."""
    B = traj.shape[0]
    box = torch.stack([traj[..., 0] + ahead + dx, traj[..., 1] + dy, torch.full((B, T), length),
                       torch.full((B, T), width), torch.zeros(B, T)], -1)[:, :, None]
    valid = torch.ones(B, T, 1, dtype=torch.bool)
    if steps is not None:
        valid[:] = False
        valid[:, [s - 1 for s in steps]] = True
    return box, valid


# --------------------------------------------------------------------------- geometry used by the metrics
def test_headings_keep_the_previous_direction_when_standing():
    traj = torch.tensor([[[0.0, 0.0], [0.0, 1.0], [0.0, 1.0], [-1.0, 1.0]]])
    yaw = trajectory_headings(traj)
    assert torch.allclose(yaw, torch.tensor([[0.0, math.pi / 2, math.pi / 2, math.pi]]), atol=1e-6)
    box = ego_boxes(traj)
    assert torch.allclose(box[0, 1, :2], torch.tensor([0.0, 1.5]), atol=1e-6)   # 0.5 m ahead along +y


def test_box_overlap_depth_by_hand():
    a = torch.tensor([0.0, 0.0, 4.0, 2.0, 0.0])
    assert box_overlap_depth(a, torch.tensor([3.0, 0.0, 4.0, 2.0, 0.0])).item() == pytest.approx(1.0)
    assert box_overlap_depth(a, torch.tensor([0.0, 1.5, 4.0, 2.0, 0.0])).item() == pytest.approx(0.5)
    # a square rotated 45 deg: half-diagonal sqrt(2) along x; its corner reaches x = 3 - sqrt(2)
    b = torch.tensor([3.0, 0.0, 2.0, 2.0, math.pi / 4])
    assert box_overlap_depth(a, b).item() == pytest.approx(2.0 - (3.0 - math.sqrt(2)), abs=1e-5)


# --------------------------------------------------------------------------- L2
def test_l2_one_metre_off_is_one_everywhere():
    gt = line(2)
    out = M.l2_error(gt + torch.tensor([0.0, 1.0]), gt, torch.ones(2, T, dtype=torch.bool))
    for k in ("1s", "2s", "3s", "avg"):
        assert out[k] == pytest.approx(1.0)
    assert out["per_step"] == pytest.approx([1.0] * T)


def test_l2_averages_steps_up_to_the_horizon():
    gt = line(1)
    tau = torch.arange(1, T + 1, dtype=torch.float32)
    pred = gt + torch.stack([tau, torch.zeros(T)], -1)      # error tau at step tau
    out = M.l2_error(pred, gt)
    assert (out["1s"], out["2s"], out["3s"]) == pytest.approx((1.5, 2.5, 3.5))
    assert out["avg"] == pytest.approx(2.5)
    assert out["per_step"] == pytest.approx(tau.tolist())


def test_l2_skips_invalid_steps():
    gt = line(1)
    pred = gt + torch.tensor([0.0, 1.0])
    pred[0, 1] += 100.0
    valid = torch.ones(1, T, dtype=torch.bool)
    valid[0, 1] = False
    assert M.l2_error(pred, gt, valid)["1s"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- collision
def test_a_box_on_the_path_collides_from_its_step_on():
    gt = line(1, (0.0, -1.0))                      # ground truth drives the other way
    pred = line(1)
    agents, av = boxes_on(pred, steps=[3])         # only at step 3 (1.5 s)
    out = M.collision_rate(pred, gt, agents, av)
    assert (out["1s"], out["2s"], out["3s"]) == pytest.approx((0.0, 100.0, 100.0))
    assert out["per_step"] == pytest.approx([0, 0, 100.0, 0, 0, 0])


def test_a_box_the_ground_truth_also_hits_is_excluded():
    pred = line(1)
    gt = pred + torch.tensor([0.0, 0.3])           # lateral 0.3 m: the same box is hit
    agents, av = boxes_on(pred, steps=[3])
    out = M.collision_rate(pred, gt, agents, av)
    assert out["3s"] == 0.0 and out["per_step"][2] != out["per_step"][2]   # excluded: nan at step 3


def test_excluded_steps_leave_our_denominator_but_not_univ2x():
    pred = line(2)
    gt = torch.stack([pred[0] + torch.tensor([0.0, 0.3]), pred[1] + torch.tensor([0.0, -20.0])])
    agents, av = boxes_on(pred)                    # sample 0 excluded (gt hits), sample 1 counts
    assert M.collision_rate(pred, gt, agents, av, protocol="ours")["1s"] == pytest.approx(100.0)
    assert M.collision_rate(pred, gt, agents, av, protocol="univ2x")["1s"] == pytest.approx(50.0)


def test_univ2x_footprint_is_not_rotated():
    pred = line(1, (0.0, 1.0), speed=2.0)          # driving along +y: rotated footprint spans x +-0.925
    gt = line(1, (0.0, -1.0), speed=2.0)
    # a 1 x 1 m box 2 m to the right side (+x) of every waypoint: x in [1.5, 2.5]
    agents, av = boxes_on(pred, ahead=0.0, dx=2.0)
    ours = M.collision_rate(pred, gt, agents, av, protocol="ours")
    univ = M.collision_rate(pred, gt, agents, av, protocol="univ2x")
    assert ours["per_step"] == pytest.approx([0.0] * T)
    # the unrotated footprint spans x in [-1.542, 2.542] and reaches the box
    assert univ["per_step"] == pytest.approx([100.0] * T)
    assert (univ["1s"], univ["avg"]) == pytest.approx((100.0, 100.0))


# --------------------------------------------------------------------------- world
def two_offset_boxes():
    """gt box cells [2:6, 2:6] (16), prediction [3:7, 3:7] (16): intersection 9, union 23."""
    gt = torch.zeros(1, T, 10, 10)
    pred = torch.zeros(1, T, 10, 10)
    gt[..., 2:6, 2:6] = 1.0
    pred[..., 3:7, 3:7] = 0.9
    return pred, gt


def test_occupied_iou_two_offset_boxes():
    pred, gt = two_offset_boxes()
    out = M.occupied_iou(pred, gt, torch.ones(1, T, dtype=torch.bool))
    for k in ("1s", "2s", "3s", "avg"):
        assert out[k] == pytest.approx(100 * 9 / 23)
    low = M.occupied_iou(pred * 0.3, gt, torch.ones(1, T, dtype=torch.bool), threshold=0.30)
    assert low["1s"] == pytest.approx(0.0)          # 0.27 < 0.30: nothing predicted


def test_flow_epe_two_offset_boxes():
    pred_occ, gt_occ = two_offset_boxes()
    gt = torch.zeros(1, T, 2, 10, 10)
    gt[:, :, 0] = gt_occ                           # 1 m along x on the gt box
    pred = torch.zeros(1, T, 2, 10, 10)
    pred[:, :, 0] = (pred_occ > 0).float()         # on the predicted box
    out = M.flow_epe(pred, gt, gt_occ > 0, torch.ones(1, T, dtype=torch.bool))
    assert out["2s"] == pytest.approx(7 / 16)       # 9 cells exact, 7 cells 1 m off


def test_world_metrics_skip_invalid_horizons():
    pred, gt = two_offset_boxes()
    wv = torch.ones(1, T, dtype=torch.bool)
    wv[0, 3] = False                               # step 4 (2 s) unannotated
    out = M.occupied_iou(pred, gt, wv)
    assert out["2s"] != out["2s"] and out["1s"] == pytest.approx(100 * 9 / 23)


def test_accumulating_over_the_split_is_not_per_sample_averaging():
    gt = torch.zeros(2, T, 10, 10)
    pred = torch.zeros(2, T, 10, 10)
    gt[0, :, :2, :2] = 1.0
    pred[0, :, :2, :2] = 1.0                       # sample 0: 4 / 4
    gt[1, :, :, :] = 1.0
    pred[1, :, :5, :] = 1.0                        # sample 1: 50 / 100
    wv = torch.ones(2, T, dtype=torch.bool)
    acc = M.OccupiedIoUAccumulator()
    for b in range(2):
        acc.update(pred[b:b + 1], gt[b:b + 1], wv[b:b + 1])
    split = acc.compute()["1s"]
    assert split == pytest.approx(100 * 54 / 104)
    per_sample = sum(M.occupied_iou(pred[b:b + 1], gt[b:b + 1], wv[b:b + 1])["1s"] for b in range(2)) / 2
    assert per_sample == pytest.approx(75.0) and abs(split - per_sample) > 20


def test_transmission_cost_of_the_paper_message():
    assert M.transmission_cost(12 * 64 * 64 + 12 * 4) == 98400.0


# --------------------------------------------------------------------------- the table
def random_split(B, seed, X=6, Y=6, N=2):
    g = torch.Generator().manual_seed(seed)
    gt = line(B) + torch.randn(B, T, 2, generator=g)
    agents = torch.cat([gt[:, :, None] + 3 * torch.randn(B, T, N, 2, generator=g),
                        torch.full((B, T, N, 2), 2.0), torch.randn(B, T, N, 1, generator=g)], -1)
    flow_valid = torch.rand(B, T, X, Y, generator=g) > 0.5
    batch = {"traj": gt, "traj_valid": torch.rand(B, T, generator=g) > 0.2, "agents": agents,
             "agents_valid": torch.rand(B, T, N, generator=g) > 0.3,
             "occ": (torch.rand(B, T, X, Y, generator=g) > 0.6).float(),
             "world_valid": torch.rand(B, T, generator=g) > 0.2,
             "flow": torch.randn(B, T, 2, X, Y, generator=g), "flow_valid": flow_valid}
    outputs = {"traj": gt + torch.randn(B, T, 2, generator=g), "occ": torch.rand(B, T, X, Y, generator=g),
               "flow": torch.randn(B, T, 2, X, Y, generator=g), "message_bytes": 49200}
    return outputs, batch


def _table(outputs, batch, order, chunk):
    acc = M.MetricAccumulator()
    for i in range(0, len(order), chunk):
        idx = order[i:i + chunk]
        acc.update({k: (v[idx] if torch.is_tensor(v) else v) for k, v in outputs.items()},
                   {k: v[idx] for k, v in batch.items()})
    return acc.compute()


def test_table_keys():
    outputs, batch = random_split(4, 0)
    table = _table(outputs, batch, torch.arange(4), 4)
    expected = {f"{m}_{h}" for m in ("l2", "collision", "iou", "epe") for h in ("1s", "2s", "3s", "avg")}
    assert set(table) == expected | {"bytes_per_s"}
    assert table["bytes_per_s"] == 98400.0


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), B=st.integers(2, 6), chunk=st.integers(1, 3), perm_seed=st.integers(0, 100))
def test_metrics_do_not_depend_on_sample_order_or_batching(seed, B, chunk, perm_seed):
    outputs, batch = random_split(B, seed)
    ref = _table(outputs, batch, torch.arange(B), B)
    perm = torch.randperm(B, generator=torch.Generator().manual_seed(perm_seed))
    got = _table(outputs, batch, perm, chunk)
    for k, v in ref.items():
        if math.isnan(v):
            assert math.isnan(got[k]), k
        else:
            assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-9), k
