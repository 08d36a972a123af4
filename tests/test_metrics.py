"""Sec. 4.1.3 metrics on hand-computed cases, and their accumulation over a split."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from v2xwam_lite import metrics
from v2xwam_lite.config import GridConfig
from v2xwam_lite.geometry import (
    BEVGrid,
    box_overlap_depth,
    ego_boxes,
    points_in_boxes_2d,
    trajectory_headings,
    wrap_angle,
)

T = 6


def line(B=1, direction=(1.0, 0.0), speed=1.0):
    """(B, T, 2) constant-velocity path p_tau = speed tau direction."""
    tau = torch.arange(1, T + 1, dtype=torch.float32)[:, None]
    return (speed * tau * torch.tensor(direction)).expand(B, T, 2).clone()


def boxes_on(traj, ahead=0.5, dx=0.0, dy=0.0, length=1.0, width=1.0, steps=None):
    """One axis-aligned agent per step at each waypoint + (ahead + dx, dy).

    Valid only at ``steps`` (1-based).
    """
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
    out = metrics.l2_error(gt + torch.tensor([0.0, 1.0]), gt, torch.ones(2, T, dtype=torch.bool))
    for k in ("1s", "2s", "3s", "avg"):
        assert out[k] == pytest.approx(1.0)
    assert out["per_step"] == pytest.approx([1.0] * T)


def test_l2_averages_steps_up_to_the_horizon():
    gt = line(1)
    tau = torch.arange(1, T + 1, dtype=torch.float32)
    pred = gt + torch.stack([tau, torch.zeros(T)], -1)      # error tau at step tau
    out = metrics.l2_error(pred, gt)
    assert (out["1s"], out["2s"], out["3s"]) == pytest.approx((1.5, 2.5, 3.5))
    assert out["avg"] == pytest.approx(2.5)
    assert out["per_step"] == pytest.approx(tau.tolist())


def test_l2_skips_invalid_steps():
    gt = line(1)
    pred = gt + torch.tensor([0.0, 1.0])
    pred[0, 1] += 100.0
    valid = torch.ones(1, T, dtype=torch.bool)
    valid[0, 1] = False
    assert metrics.l2_error(pred, gt, valid)["1s"] == pytest.approx(1.0)


# --------------------------------------------------------------------------- collision
def test_a_box_on_the_path_collides_from_its_step_on():
    gt = line(1, (0.0, -1.0))                      # ground truth drives the other way
    pred = line(1)
    agents, av = boxes_on(pred, steps=[3])         # only at step 3 (1.5 s)
    out = metrics.collision_rate(pred, gt, agents, av)
    assert (out["1s"], out["2s"], out["3s"]) == pytest.approx((0.0, 100.0, 100.0))
    assert out["per_step"] == pytest.approx([0, 0, 100.0, 0, 0, 0])


def test_a_box_the_ground_truth_also_hits_is_excluded():
    pred = line(1)
    gt = pred + torch.tensor([0.0, 0.3])           # lateral 0.3 m: the same box is hit
    agents, av = boxes_on(pred, steps=[3])
    out = metrics.collision_rate(pred, gt, agents, av)
    assert out["3s"] == 0.0 and out["per_step"][2] != out["per_step"][2]   # excluded: nan at step 3


def test_excluded_steps_leave_our_denominator_but_not_univ2x():
    pred = line(2)
    gt = torch.stack([pred[0] + torch.tensor([0.0, 0.3]), pred[1] + torch.tensor([0.0, -20.0])])
    agents, av = boxes_on(pred)                    # sample 0 excluded (gt hits), sample 1 counts
    assert metrics.collision_rate(pred, gt, agents, av, protocol="ours")["1s"] == pytest.approx(100.0)
    assert metrics.collision_rate(pred, gt, agents, av, protocol="univ2x")["1s"] == pytest.approx(50.0)


def test_univ2x_footprint_is_not_rotated():
    pred = line(1, (0.0, 1.0), speed=2.0)          # driving along +y: rotated footprint spans x +-0.925
    gt = line(1, (0.0, -1.0), speed=2.0)
    # a 1 x 1 m box 2 m to the right side (+x) of every waypoint: x in [1.5, 2.5]
    agents, av = boxes_on(pred, ahead=0.0, dx=2.0)
    ours = metrics.collision_rate(pred, gt, agents, av, protocol="ours")
    univ = metrics.collision_rate(pred, gt, agents, av, protocol="univ2x")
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
    out = metrics.occupied_iou(pred, gt, torch.ones(1, T, dtype=torch.bool))
    for k in ("1s", "2s", "3s", "avg"):
        assert out[k] == pytest.approx(100 * 9 / 23)
    low = metrics.occupied_iou(pred * 0.3, gt, torch.ones(1, T, dtype=torch.bool), threshold=0.30)
    assert low["1s"] == pytest.approx(0.0)          # 0.27 < 0.30: nothing predicted


def test_flow_epe_two_offset_boxes():
    pred_occ, gt_occ = two_offset_boxes()
    gt = torch.zeros(1, T, 2, 10, 10)
    gt[:, :, 0] = gt_occ                           # 1 m along x on the gt box
    pred = torch.zeros(1, T, 2, 10, 10)
    pred[:, :, 0] = (pred_occ > 0).float()         # on the predicted box
    out = metrics.flow_epe(pred, gt, gt_occ > 0, torch.ones(1, T, dtype=torch.bool))
    assert out["2s"] == pytest.approx(7 / 16)       # 9 cells exact, 7 cells 1 m off


def test_world_metrics_skip_invalid_horizons():
    pred, gt = two_offset_boxes()
    wv = torch.ones(1, T, dtype=torch.bool)
    wv[0, 3] = False                               # step 4 (2 s) unannotated
    out = metrics.occupied_iou(pred, gt, wv)
    assert out["2s"] != out["2s"] and out["1s"] == pytest.approx(100 * 9 / 23)


def test_accumulating_over_the_split_is_not_per_sample_averaging():
    gt = torch.zeros(2, T, 10, 10)
    pred = torch.zeros(2, T, 10, 10)
    gt[0, :, :2, :2] = 1.0
    pred[0, :, :2, :2] = 1.0                       # sample 0: 4 / 4
    gt[1, :, :, :] = 1.0
    pred[1, :, :5, :] = 1.0                        # sample 1: 50 / 100
    wv = torch.ones(2, T, dtype=torch.bool)
    acc = metrics.OccupiedIoUAccumulator()
    for b in range(2):
        acc.update(pred[b:b + 1], gt[b:b + 1], wv[b:b + 1])
    split = acc.compute()["1s"]
    assert split == pytest.approx(100 * 54 / 104)
    per_sample = sum(metrics.occupied_iou(pred[b:b + 1], gt[b:b + 1], wv[b:b + 1])["1s"]
                     for b in range(2)) / 2
    assert per_sample == pytest.approx(75.0) and abs(split - per_sample) > 20


def test_transmission_cost_of_the_paper_message():
    assert metrics.transmission_cost(12 * 64 * 64 + 12 * 4) == 98400.0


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
    acc = metrics.MetricAccumulator()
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
@given(seed=st.integers(0, 10_000), B=st.integers(2, 6), chunk=st.integers(1, 3),
       perm_seed=st.integers(0, 100))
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


# --------------------------------------------------------------------------- the UniV2X protocol
def test_univ2x_l2_is_the_error_at_the_step_not_the_mean_up_to_it():
    gt = line(2)
    tau = torch.arange(1, T + 1, dtype=torch.float32)
    pred = gt + torch.stack([tau, torch.zeros(T)], -1)      # error tau at step tau
    ours, theirs = metrics.l2_error(pred, gt), metrics.univ2x_l2_error(pred, gt)
    assert (ours["1s"], ours["2s"], ours["3s"]) == pytest.approx((1.5, 2.5, 3.5))
    assert (theirs["1s"], theirs["2s"], theirs["3s"], theirs["avg"]) == pytest.approx((2.0, 4.0, 6.0, 4.0))
    valid = torch.ones(2, T, dtype=torch.bool)
    valid[1, 3] = False                            # sample 1 has no waypoint at 2 s
    assert metrics.univ2x_l2_error(pred, gt, valid)["2s"] == pytest.approx((4.0 + 0.0) / 2)  # counted: zero
    assert metrics.l2_error(pred, gt, valid)["per_step"][3] == pytest.approx(4.0)             # ours skips it


def box_between(x0, x1, y0, y1, steps=T + 1):
    """(1, steps, 1, 5) one axis-aligned box x in [x0, x1], y in [y0, y1] at every step, and its mask."""
    box = torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, 0.0])
    return box.expand(1, steps, 1, 5).clone(), torch.ones(1, steps, 1, dtype=torch.bool)


def test_univ2x_raster_adds_one_row_and_one_column_to_a_lattice_aligned_box():
    box, valid = box_between(10.0, 12.0, 0.0, 1.0, steps=1)   # 4 x 2 cells of 0.5 m
    raster = metrics.univ2x_box_raster(box[0], valid[0])[0]          # (200, 200)
    i, j = torch.nonzero(raster, as_tuple=True)
    # cell i spans x in [-50 + 0.5 i, -50 + 0.5 (i + 1)]: the box covers i 120..123 and j 100..101,
    # fillPoly includes the snapped boundary i = 124 and j = 102 as well
    assert sorted(set(i.tolist())) == [120, 121, 122, 123, 124] and sorted(set(j.tolist())) == [100, 101, 102]
    cx, cy = BEVGrid(metrics.UNIV2X_GRID).cell_centers(dtype=torch.float64)
    b = box[0, 0, 0].double()
    centres_inside = points_in_boxes_2d(cx.flatten(), cy.flatten(), *b[:, None])
    assert int(centres_inside.sum()) == 4 * 2 and int(raster.sum()) == (4 + 1) * (2 + 1)


def test_univ2x_raster_collision_through_the_added_row():
    pred = torch.zeros(1, T, 2)                    # standing at the origin: footprint x in [-1.542, 2.542]
    gt = torch.zeros(1, T, 2) + torch.tensor([0.0, -20.0])
    box, valid = box_between(-3.5, -1.5, -0.5, 0.5)   # behind the footprint; +x edge on the lattice at -1.5
    theirs = metrics.univ2x_collision_rate(pred, gt, box, valid)
    assert (theirs["1s"], theirs["2s"], theirs["3s"], theirs["avg"]) == pytest.approx((100.0,) * 4)
    # the cells whose centres lie in the box stop at x = -1.75: no collision without the added row
    centre_test = metrics.collision_rate(pred, gt, box[:, 1:], valid[:, 1:], protocol="univ2x")
    assert centre_test["avg"] == 0.0
    far = metrics.univ2x_collision_rate(pred, gt, *box_between(-4.0, -2.0, -0.5, 0.5))
    assert far["avg"] == 0.0                       # one row further back: the added row is x in [-2, -1.5]


def test_univ2x_counts_a_cyclist_as_an_obstacle():
    from v2xwam_lite.data.samples import UNIV2X_CLASSES, SPDDataset, StepLabels

    cyclist = np.array([[3.0, 0.0, 1.8, 0.6, 0.0]])            # on the path of a standing ego
    labels = [StepLabels(cyclist, ["7"], ["Cyclist"], np.zeros((1, 5))) for _ in range(T + 1)]
    builder = SPDDataset.__new__(SPDDataset)                    # the slot builder reads only its labels
    ours, theirs = builder._agents(labels[1:]), builder._agents(labels, UNIV2X_CLASSES)
    assert ours["agents"].shape == (T, 0, 5)                    # vehicles only: no obstacle
    assert theirs["agents"].shape == (T + 1, 1, 5) and bool(theirs["agents_valid"].all())
    pred, gt = torch.zeros(1, T, 2), torch.zeros(1, T, 2) + torch.tensor([0.0, -20.0])
    assert metrics.collision_rate(pred, gt, ours["agents"][None], ours["agents_valid"][None])["avg"] == 0.0
    got = metrics.univ2x_collision_rate(pred, gt, theirs["agents"][None], theirs["agents_valid"][None])
    assert got["avg"] == pytest.approx(100.0)
    pedestrian = [StepLabels(cyclist, ["8"], ["Pedestrian"], np.zeros((1, 5))) for _ in range(T + 1)]
    assert builder._agents(pedestrian, UNIV2X_CLASSES)["agents"].shape == (T + 1, 0, 5)


def test_univ2x_interpolates_a_track_gap():
    boxes = torch.zeros(1, 5, 1, 5)
    valid = torch.tensor([[[True], [False], [False], [True], [False]]])
    boxes[0, 0, 0] = torch.tensor([0.0, 0.0, 4.0, 2.0, 3.0])
    boxes[0, 3, 0] = torch.tensor([3.0, 6.0, 5.0, 2.5, -3.0])   # yaw turns 2 pi - 6 the short way
    filled, ok = metrics.interpolate_track_gaps(boxes, valid)
    assert ok[0, :, 0].tolist() == [True, True, True, True, False]   # nothing after the last step
    turn = 2 * math.pi - 6.0
    for s in (1, 2):
        want = [s, 2.0 * s, 4.0, 2.0, wrap_angle(torch.tensor(3.0 + s / 3 * turn)).item()]
        assert filled[0, s, 0].tolist() == pytest.approx(want, abs=1e-6)
    assert torch.equal(filled[0, [0, 3], 0], boxes[0, [0, 3], 0])


def test_univ2x_collision_in_a_track_gap():
    pred = torch.zeros(1, T, 2)
    gt = torch.zeros(1, T, 2) + torch.tensor([0.0, -20.0])
    box, valid = box_between(2.0, 4.0, -0.5, 0.5)               # in the footprint at every step ...
    valid[0, [0, 1, 3, 4, 5]] = False                           # ... annotated at steps 2 and 6 only
    got = metrics.univ2x_collision_rate(pred, gt, box, valid)
    assert (got["1s"], got["2s"], got["3s"]) == pytest.approx((100.0, 100.0, 100.0))   # step 4 filled
    unfilled = metrics.univ2x_box_raster(box[:, [2, 4, 6]], valid[:, [2, 4, 6]])
    raw = metrics.UniV2XCollisionAccumulator().update(pred, gt, unfilled).compute()
    assert (raw["1s"], raw["2s"], raw["3s"]) == pytest.approx((100.0, 0.0, 100.0))


def test_univ2x_iou_pools_the_horizons_and_skips_unannotated_samples():
    n = metrics.UNIV2X_CELLS
    raster = torch.zeros(2, 3, n, n, dtype=torch.bool)          # steps 2, 4, 6
    pred = torch.zeros(2, T, n, n)
    raster[0, 0, 100:102, 100:102] = True                       # 1 s: 4 cells, all predicted
    pred[0, 1, 100:102, 100:102] = 0.9
    raster[0, 1, 100:102, 100:102] = True                       # 2 s: 4 cells, none predicted
    raster[0, 2, 10, 10:12] = True                              # 3 s: 2 cells far out, both predicted
    pred[0, 5, 10, 10:12] = 0.9
    raster[1] = True                                            # sample 1: every cell, but step 3 unannotated
    world_valid = torch.ones(2, T, dtype=torch.bool)
    world_valid[1, 2] = False
    # predictions on a grid equal to their lattice are read cell for cell
    acc = metrics.UniV2XOccupancyAccumulator(grid=metrics.UNIV2X_GRID).update(pred, raster, world_valid)
    out = acc.compute()
    assert (out["1s"], out["2s"], out["3s"]) == pytest.approx((100.0, 0.0, 100.0))
    assert out["avg"] == pytest.approx(100 * 6 / 10)            # not the mean of the horizons, 66.7
    assert out["near_avg"] == pytest.approx(100 * 4 / 8)        # cells 70..129 only: the far pair is out


def test_univ2x_lattice_reads_the_prediction_grid_at_its_cell_centres():
    paper = GridConfig()                                        # 1.171875 x 0.78125 m cells, x up to 100 m
    occ = torch.zeros(128, 128)
    occ[64, 64] = 1.0                                           # x in [25, 26.17], y in [0, 0.78]
    occ[120, 64] = 1.0                                          # x = 90.6 m: beyond their 50 m
    got = metrics.to_univ2x_lattice(occ, paper)
    assert torch.nonzero(got).tolist() == [[150, 100], [150, 101], [151, 100], [151, 101]]


def _outputs_and_batches(seed: int = 0, batches: int = 3, b: int = 4):
    """Random batches of the contract and random model outputs for them (tiny config)."""
    from v2xwam_lite.config import ModelConfig
    from v2xwam_lite.contract import random_batch

    cfg = ModelConfig.tiny()
    g = torch.Generator().manual_seed(seed)
    out = []
    for k in range(batches):
        batch = random_batch(cfg, b, agents=3, seed=seed + k)
        outputs = {"traj": batch["traj"] + torch.randn(batch["traj"].shape, generator=g),
                   "occ": torch.rand(batch["occ"].shape, generator=g),
                   "flow": batch["flow"] + torch.randn(batch["flow"].shape, generator=g)}
        out.append((outputs, batch))
    return out


def test_sample_tallies_reproduce_the_split_metrics_and_their_subsets():
    pairs = _outputs_and_batches()
    acc, tallies = metrics.MetricAccumulator(), metrics.SampleTallies()
    for outputs, batch in pairs:
        acc.update(outputs, batch)
        tallies.update(outputs, batch)
    assert len(tallies) == 12
    whole, table = acc.compute(), tallies.table()
    whole.pop("bytes_per_s")
    assert table.keys() == whole.keys()
    for k in whole:
        assert table[k] == pytest.approx(whole[k], rel=1e-12, abs=1e-12, nan_ok=True), k
    # the samples of the second batch alone are that batch's own split metrics
    second = metrics.MetricAccumulator()
    second.update(*pairs[1])
    ref = second.compute()
    sub = tallies.table(np.arange(4, 8))
    for k in sub:
        assert sub[k] == pytest.approx(ref[k], rel=1e-12, abs=1e-12, nan_ok=True), k
    # a sample drawn twice weighs twice, like a batch holding it twice
    twice = metrics.MetricAccumulator()
    o, b = pairs[0]
    twice.update(*[{k: torch.cat([v[:1], v[:1]]) for k, v in d.items() if k != "meta"} for d in (o, b)])
    for k, v in tallies.table([0, 0]).items():
        assert v == pytest.approx(twice.compute()[k], rel=1e-12, abs=1e-12, nan_ok=True), k
    # on a subset of the cells, the IoU is SubsetIoUAccumulator's
    sub_tallies, sub_acc = metrics.SampleTallies(cells="occ_roadside_only"), metrics.SubsetIoUAccumulator()
    for outputs, batch in pairs:
        sub_tallies.update(outputs, batch)
        sub_acc.update(outputs["occ"], batch["occ"], batch["occ_roadside_only"], batch["world_valid"])
    assert sub_tallies.table()["iou_avg"] == pytest.approx(sub_acc.compute()["avg"], rel=1e-12)
    assert sub_tallies.table()["l2_avg"] == pytest.approx(whole["l2_avg"], rel=1e-12)


def test_sample_tallies_survive_a_save_and_load(tmp_path):
    tallies = metrics.SampleTallies(cells="flow_valid")
    for outputs, batch in _outputs_and_batches(seed=5, batches=2):
        tallies.update(outputs, batch)
    tallies.save(tmp_path / "t.npz")
    back = metrics.SampleTallies.load(tmp_path / "t.npz")
    assert back.ids == tallies.ids and back.cells == "flow_valid" and back.steps == tallies.steps
    assert back.table([1, 2, 2]) == tallies.table([1, 2, 2])
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        metrics.SampleTallies.load(tmp_path / "bad.npz")


def test_paired_bootstrap_of_a_constant_offset_is_that_offset():
    pairs = _outputs_and_batches(seed=3)
    exact, off = metrics.SampleTallies(), metrics.SampleTallies()
    for outputs, batch in pairs:
        batch = {**batch, "traj_valid": torch.ones_like(batch["traj_valid"])}
        exact.update({**outputs, "traj": batch["traj"]}, batch)
        shifted = batch["traj"] + torch.tensor([1.0, 0.0])          # every waypoint 1 m off: L2 = 1
        off.update({**outputs, "traj": shifted}, batch)
    res = metrics.paired_bootstrap(exact, off, "l2_avg", resamples=200, seed=0)
    assert res["change"] == pytest.approx(1.0) and res["lo"] == pytest.approx(1.0)
    assert res["hi"] == pytest.approx(1.0) and res["samples"] == 12
    # a model against itself: no change, a zero-width interval
    same = metrics.paired_bootstrap(off, off, "iou_avg", resamples=50)
    assert same["change"] == 0.0 and same["lo"] == 0.0 and same["hi"] == 0.0
    # a subset by mask, and tallies of other samples are refused
    half = metrics.paired_bootstrap(exact, off, "l2_1s", resamples=20, idx=np.arange(12) < 6)
    assert half["samples"] == 6 and half["change"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="same samples"):
        metrics.paired_bootstrap(exact, metrics.SampleTallies(), "l2_avg")
    # two seed pairs: the change is their mean (1 m and 0 m off -> 0.5 m)
    pair = metrics.paired_bootstrap([exact, exact], [off, exact], "l2_avg", resamples=20)
    assert pair["change"] == pytest.approx(0.5) and pair["lo"] == pytest.approx(0.5)
    both = metrics.paired_bootstrap(exact, off, ("l2_avg", "iou_avg"), resamples=20)
    assert both["l2_avg"]["change"] == pytest.approx(1.0) and both["iou_avg"]["change"] == 0.0
