"""Evaluation diagnostics: each metric on hand-made inputs with a closed-form answer, the sample
builder's visibility masks on a synthetic scene, and the report section."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from v2xwam_lite.config import ModelConfig
from v2xwam_lite.contract import COMMANDS, random_batch, validate_targets
from v2xwam_lite.data import SPDDataset, collate
from v2xwam_lite.data.raster import rasterize_boxes
from v2xwam_lite.data.visibility import (
    actor_cells,
    hidden_actor_near_path,
    path_distance,
    returns_in_boxes,
    seen_by,
)
from v2xwam_lite.diagnostics import (
    DiagnosticsAccumulator,
    PlanningSplit,
    perception_by_actor,
    perception_tables,
    plan_region,
    present_box_occupancy,
    target_checks,
    targets_table,
)
from v2xwam_lite.evaluate import evaluate_model, print_report, table_markdown, write_report
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import OccupiedIoUAccumulator, SubsetIoUAccumulator
from v2xwam_lite.model.wam import V2XWAM

CFG = ModelConfig.tiny()


# --------------------------------------------------------------------------- visibility helpers
def test_seen_by_counts_returns_above_the_ground_inside_each_box():
    boxes = np.array([[10.0, 0.0, 4.0, 2.0, 0.0], [0.0, 10.0, 4.0, 2.0, math.pi / 2]])
    high = np.array([[10.5, 0.2, 1.0], [9.5, -0.3, 1.2], [11.0, 0.5, 0.8]])   # 3 returns in box 0
    road = np.array([[10.0, 0.0, 0.1]] * 5)                                    # on the ground: not counted
    two = np.array([[0.2, 11.0, 1.0], [-0.3, 9.0, 1.0]])                       # 2 returns in box 1
    seen = seen_by(np.concatenate([high, road, two]), boxes, ground=0.0)
    assert seen.tolist() == [True, False]
    assert seen_by(two, boxes, ground=0.0, min_points=2).tolist() == [False, True]
    assert seen_by(None, boxes, ground=0.0).tolist() == [False, False]
    assert returns_in_boxes(np.concatenate([high, road, two]), boxes, ground=0.0).tolist() == [3, 2]
    assert returns_in_boxes(high, boxes, ground=0.6).tolist() == [2, 0]      # 0.8 m is not above 0.6 + 0.3


def test_path_distance_to_a_polyline():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    d = path_distance(np.array([[5.0, 3.0], [-4.0, 3.0], [13.0, 5.0], [12.0, 12.0]]), path)
    assert d == pytest.approx([3.0, 5.0, 3.0, math.hypot(2.0, 2.0)])
    assert path_distance(np.array([[3.0, 4.0]]), np.zeros((1, 2))) == pytest.approx([5.0])


def test_roadside_critical_flag_on_a_hand_placed_hidden_actor():
    path = np.stack([np.linspace(0.0, 30.0, 11), np.zeros(11)], -1)          # straight ahead, 30 m
    # actor 0 walks from 15 m to 9 m beside the path, actor 1 stays 20 m away
    centres = np.stack([np.stack([np.full(3, 20.0), [15.0, 12.0, 9.0]], -1),
                        np.stack([np.full(3, 5.0), np.full(3, 20.0)], -1)], 1)   # (S=3, N=2, 2)
    valid = np.ones((3, 2), bool)
    assert hidden_actor_near_path(centres, valid, np.array([True, True]), path)
    assert not hidden_actor_near_path(centres, valid, np.array([False, True]), path)  # ego sees actor 0
    valid[2, 0] = False                                                           # not labelled at 9 m
    assert not hidden_actor_near_path(centres, valid, np.array([True, True]), path)
    assert hidden_actor_near_path(centres, valid, np.array([True, True]), path, radius=12.0)


def test_actor_cells_select_the_members_tracks():
    ids = np.array([[-1, 0, 1], [2, 2, -1]])
    cells = actor_cells(ids, ["a", "b", "c"], {"a", "c"})
    assert cells.tolist() == [[False, True, False], [True, True, False]]


# --------------------------------------------------------------------------- metrics
def _two_boxes():
    """(1, 1, 4, 6) ground truth: box A on columns 0-1, box B on columns 3-4 (4 cells each)."""
    gt = torch.zeros(1, 1, 4, 6)
    gt[0, 0, 1:3, 0:2] = 1.0                                                   # A
    gt[0, 0, 1:3, 3:5] = 1.0                                                   # B
    a = torch.zeros_like(gt, dtype=torch.bool)
    a[0, 0, 1:3, 0:2] = True
    b = (gt > 0.5) & ~a
    pred = a.float()                                                           # all of A
    pred[0, 0, 1, 3:5] = 0.9                                                   # 2 cells of B
    pred[0, 0, 3, 5] = pred[0, 0, 0, 5] = 0.5                                  # 2 free cells
    return pred, gt, a, b


def test_subset_iou_on_two_boxes():
    pred, gt, a, b = _two_boxes()
    valid = torch.ones(1, 1, dtype=torch.bool)
    iou = {k: SubsetIoUAccumulator((1,), 1.0).update(pred, gt, m, valid).compute()["avg"]
           for k, m in (("a", a), ("b", b))}
    assert iou["a"] == pytest.approx(100.0 * 4 / (4 + 2))       # B's cells left out, free cells count
    assert iou["b"] == pytest.approx(100.0 * 2 / (4 + 2))
    full = SubsetIoUAccumulator((1,), 1.0).update(pred, gt, gt > 0.5, valid).compute()["avg"]
    assert full == pytest.approx(OccupiedIoUAccumulator((1,), 1.0).update(pred, gt, valid).compute()["avg"])
    assert full == pytest.approx(100.0 * 6 / 10)


def _batch(commands, offsets, critical):
    """Straight ground truth at 2 m/s; the prediction of sample b is shifted by offsets[b] metres in y."""
    b, T = len(commands), CFG.horizon
    batch = random_batch(CFG, b, seed=0)
    tau = torch.arange(1, T + 1, dtype=torch.float32) * CFG.step_dt
    batch["traj"] = torch.stack([2.0 * tau.expand(b, T), torch.zeros(b, T)], -1)
    batch["agents_valid"][:] = False
    batch["command"] = torch.tensor(commands)
    batch["roadside_critical"] = torch.tensor(critical)
    pred = batch["traj"] + torch.stack([torch.zeros(b), torch.tensor(offsets)], -1)[:, None]
    return batch, pred


def test_planning_split_per_command_with_counts():
    batch, pred = _batch([0, 1, 1, 3], [1.0, 2.0, 4.0, 0.5], [False, True, False, False])
    splits = {c: PlanningSplit(("model",), CFG.report_steps, CFG.step_dt) for c in COMMANDS}
    for i, c in enumerate(COMMANDS):
        splits[c].update({"model": pred}, batch, batch["command"] == i)
    out = {c: s.compute() for c, s in splits.items()}
    assert [out[c]["samples"] for c in COMMANDS] == [1, 2, 0, 1]
    assert out["follow"]["model"]["l2_avg"] == pytest.approx(1.0)
    assert out["left"]["model"]["l2_1s"] == pytest.approx(3.0)                  # mean of 2 and 4 m
    assert out["stop"]["model"]["l2_3s"] == pytest.approx(0.5)
    assert out["left"]["model"]["collision_avg"] == 0.0
    assert math.isnan(out["right"]["model"]["l2_avg"])


def test_diagnostics_accumulator_splits_modes_and_critical_samples():
    torch.manual_seed(0)
    model = V2XWAM(CFG).eval()
    batch, pred = _batch([0, 1, 1, 3], [1.0, 2.0, 4.0, 0.5], [False, True, False, False])
    with torch.no_grad():
        out = model(batch)
    out = {**out, "traj": pred, "mode_index": torch.tensor([2, 2, 5, 0])}
    acc = DiagnosticsAccumulator(CFG)
    acc.update(model, batch, {"model": out})
    d = acc.compute()
    assert d["mode_usage"] == {"samples": 4, "share": [25.0, 0.0, 50.0, 0.0, 0.0, 25.0]}
    assert d["roadside_critical"]["samples"] == 1
    assert d["roadside_critical"]["model"]["l2_avg"] == pytest.approx(2.0)
    assert d["by_command"]["left"]["samples"] == 2
    l2_prelim = torch.linalg.vector_norm(out["traj_prelim"] - batch["traj"], dim=-1)[:, :2].mean()
    assert d["refinement"]["preliminary"]["l2_1s"] == pytest.approx(float(l2_prelim), rel=1e-5)
    assert d["refinement"]["refined"]["l2_1s"] == pytest.approx(7.5 / 4)
    json.dumps(d)                                                               # JSON-serializable


def test_present_iou_of_a_perfect_present_output_is_100():
    torch.manual_seed(0)
    model = V2XWAM(CFG).eval()
    batch = random_batch(CFG, 2, seed=3)
    with torch.no_grad():
        out = model(batch)
    out["occ_present"] = batch["occ_present"].clone()
    acc = DiagnosticsAccumulator(CFG)
    acc.update(model, batch, {"model": out})
    assert acc.compute()["present_iou"]["model"]["present"] == pytest.approx(100.0)


def test_present_box_occupancy_is_the_box_raster_without_the_ego_footprint():
    batch = random_batch(CFG, 1, seed=0, agents=2, valid_fraction=1.0)
    batch["agents_present"][0, :, :5] = torch.tensor([[10.0, 5.0, 4.0, 2.0, 0.3], [1.0, 0.0, 4.0, 2.0, 0.0]])
    batch["agents_present_valid"][0] = torch.tensor([True, False])
    occ = present_box_occupancy(batch, CFG)
    expected = rasterize_boxes(np.array([[10.0, 5.0, 4.0, 2.0, 0.3]]), BEVGrid(CFG.grid))
    assert torch.equal(occ[0], torch.from_numpy(expected))


def test_plan_region_of_a_standing_plan_is_a_disc():
    region = plan_region(torch.zeros(1, CFG.horizon, 2), CFG, radius=10.0)
    cx, cy = BEVGrid(CFG.grid).cell_centers_np()
    assert torch.equal(region[0], torch.from_numpy(np.hypot(cx, cy) <= 10.0))


def test_action_sensitivity_is_zero_without_action_conditioning():
    torch.manual_seed(0)
    batch = random_batch(CFG, 2, seed=1)
    for cfg, zero in ((dataclasses.replace(CFG, action_conditioning=False), True), (CFG, False)):
        model = V2XWAM(cfg).eval()
        with torch.no_grad():
            out = model(batch)
        acc = DiagnosticsAccumulator(cfg)
        acc.update(model, batch, {"model": out})
        sens = acc.compute()["action_sensitivity"]
        assert sens["cells"] > 0 and sens["x0.5"]["avg"] >= 0.0
        if zero:
            assert sens["x0.5"]["avg"] == 0.0 and sens["x1.5"]["avg"] == 0.0


# --------------------------------------------------------------------------- the sample builder
@pytest.fixture(scope="module")
def visibility_samples(spd_folder):
    ds = SPDDataset(spd_folder, split="all", grid=CFG.grid, history=CFG.history, horizon=CFG.horizon,
                    img_size=CFG.img_size, verbose=False)
    return ds, [ds[i] for i in range(0, len(ds), 3)]


def test_visibility_masks_split_the_future_occupancy(visibility_samples):
    ds, samples = visibility_samples
    for s in samples:
        seen, rsu = s["occ_ego_seen"], s["occ_roadside_only"]
        assert seen.dtype == rsu.dtype == torch.bool and seen.shape == s["occ"].shape
        assert not (seen & rsu).any()                                  # an actor is in one group at most
        assert not ((seen | rsu) & (s["occ"] < 0.5)).any()             # only cells of the target
        if not s["infra_valid"]:
            assert not rsu.any()
        assert s["roadside_critical"].dtype == torch.bool and s["roadside_critical"].dim() == 0
    assert any(s["occ_ego_seen"].any() for s in samples)               # the ego sees some actor
    validate_targets(collate(samples[:2]))


def test_visibility_masks_follow_the_current_returns(visibility_samples):
    """An actor the ego sees now has its future cells in occ_ego_seen; one it does not see, not."""
    ds, _ = visibility_samples
    spec = ds.specs[0]
    sample = ds[0]
    now = ds.step_labels(spec, spec.frame)
    ego_pts = ds.points("vehicle", spec.frame)
    ground = float(np.percentile(ego_pts[:, 2], 5))
    seen = seen_by(ego_pts, now.boxes, ground)
    nxt = ds.step_labels(spec, spec.future[0])
    checked = 0
    for k, track in enumerate(now.tracks):
        if track in nxt.tracks:
            cells = torch.from_numpy(rasterize_boxes(nxt.boxes[nxt.tracks.index(track)][None], ds.grid) > 0)
            cells &= sample["occ"][0] > 0.5
            if cells.any():
                frac = float((sample["occ_ego_seen"][0] & cells).sum() / cells.sum())
                assert (frac > 0.5) == bool(seen[k]), track
                checked += 1
    assert checked > 0


# --------------------------------------------------------------------------- the report
@pytest.fixture(scope="module")
def loader():
    return [random_batch(CFG, 2, torch.Generator().manual_seed(i)) for i in range(2)]


def test_report_holds_the_diagnostics_section_only_when_on(loader, tmp_path, capsys):
    torch.manual_seed(0)
    model = V2XWAM(CFG)
    off = evaluate_model(model, loader, CFG)
    on = evaluate_model(model, loader, CFG, diagnostics=True)
    assert "diagnostics" not in off
    assert on["planning"] == off["planning"] and on["world"] == off["world"]
    files_off = write_report(off, tmp_path / "off")
    files_on = write_report(on, tmp_path / "on")
    md_off = files_off["markdown"].read_text()
    assert md_off == table_markdown(off["planning"]) + "\n" + table_markdown(off["world"])
    assert "Diagnostics" not in md_off and "diagnostics" not in json.loads(files_off["json"].read_text())
    md_on = files_on["markdown"].read_text()
    assert md_on.startswith(md_off) and "## Diagnostics" in md_on and "Route command 'left'" in md_on
    payload = json.loads(files_on["json"].read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert payload["diagnostics"]["mode_usage"]["samples"] == 4
    capsys.readouterr()
    print_report(on)
    assert "## Diagnostics" in capsys.readouterr().out
    with pytest.raises(ValueError, match="needs a model"):
        evaluate_model(None, loader, CFG, diagnostics=True)


# --------------------------------------------------------------------------- perception per actor
class _Present(torch.nn.Module):
    """Answers ``occ_present`` with the target (``perfect``) or with nothing, whatever the input."""

    def __init__(self, cfg, perfect: bool):
        super().__init__()
        self.cfg, self.perfect, self.w = cfg, perfect, torch.nn.Parameter(torch.zeros(()))

    def forward(self, batch):
        occ = batch["occ_present"]
        return {"occ_present": occ if self.perfect else torch.zeros_like(occ)}


@pytest.mark.parametrize("perfect", [True, False])
def test_perception_by_actor_of_a_perfect_and_of_a_blind_output(visibility_samples, perfect):
    ds, _ = visibility_samples
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False, collate_fn=collate)
    res = perception_by_actor(_Present(CFG, perfect), loader, max_batches=2)
    assert res["actors"] > 0
    counted = sum(v["actors"] for v in res["by_returns"]["total"].values())
    assert counted == res["actors"] == sum(v["actors"] for v in res["by_distance"].values())
    recalls = [v["recall"] for v in res["by_distance"].values() if v["actors"]]
    ious = [v["iou"] for v in res["by_distance"].values() if v["cells"]]
    assert recalls and ious
    assert all(r == (100.0 if perfect else 0.0) for r in recalls + ious)
    tables = perception_tables(res)
    assert "returns" in tables[0]["title"] and len(tables[1]["groups"][0]["rows"]) == len(res["by_distance"])
    table_markdown(tables[0])
    with pytest.raises(ValueError, match="unshuffled"):
        perception_by_actor(_Present(CFG, perfect), torch.utils.data.DataLoader(ds, shuffle=True))


def _result(l2, col, iou, cv_l2=1.0, cv_col=1.0, hold=30.0, extrap=50.0, left=(0.5, 1.0), right=(0.5, 1.0),
            crit=(0.5, 0.0), refined=0.4, prelim=0.5, share=(40.0, 30.0, 20.0, 10.0, 0.0, 0.0)):
    """An evaluate_model result (metrics and diagnostics) holding only what target_checks reads."""
    def plan(l2_avg, col_avg=0.0):
        return {"l2_avg": l2_avg, "collision_avg": col_avg}

    return {"metrics": {"model": {**plan(l2, col), "iou_avg": iou}, "cv": plan(cv_l2, cv_col),
                        "hold": {"iou_avg": hold}, "extrapolate": {"iou_avg": extrap}},
            "diagnostics": {"by_command": {c: {"samples": n, "model": plan(v[0]), "cv": plan(v[1])}
                                           for c, n, v in (("left", 4, left), ("right", 0, right))},
                            "roadside_critical": {"samples": 3, "model": plan(*crit)},
                            "refinement": {"refined": plan(refined), "preliminary": plan(prelim)},
                            "mode_usage": {"samples": 10, "share": list(share)}}}


def test_target_checks_compare_each_number_with_its_reference():
    v2x = _result(0.5, 0.2, 41.0)
    ego = _result(0.49, 0.2, 35.0, crit=(0.6, 0.0))
    checks = {c["target"].split(" (")[0]: c for c in target_checks(v2x, ego)}
    assert checks["avg L2 / constant velocity"]["measured"] == pytest.approx(0.5)
    assert checks["avg L2 / constant velocity"]["met"]                 # 0.5 <= 0.6
    assert checks["avg L2 / constant velocity, command 'left'"]["met"]
    right = checks["avg L2 / constant velocity, command 'right'"]       # no right-turn sample: nan, not met
    assert math.isnan(right["measured"]) and not right["met"]
    assert checks["collision rate"]["met"]                             # 0.2 <= 1.0
    assert checks["occupied IoU"]["met"] and checks["occupied IoU"]["reference"] == 30.0
    assert checks["moonshot: occupied IoU"]["met"]                     # 41 >= 0.8 x 50
    assert checks["IoU gain of the message"]["measured"] == pytest.approx(6.0)
    assert checks["IoU gain of the message"]["met"]
    assert checks["avg L2 cost of the message"]["measured"] == pytest.approx(0.01)
    assert checks["avg L2 cost of the message"]["met"]                 # +0.01 m <= +0.02 m
    assert checks["roadside-critical avg L2"]["met"]                   # 0.5 < 0.6
    assert checks["roadside-critical collision rate"]["met"]           # both 0: nothing to improve
    assert checks["refined avg L2"]["met"]
    assert checks["modes selected on >= 5 % of samples"]["measured"] == 4
    # the same default against a twin that sees more, with one mode only and a worse refinement
    worse = _result(0.7, 2.0, 20.0, refined=0.6, share=(100.0, 0, 0, 0, 0, 0), crit=(0.5, 1.0))
    met = {c["target"].split(" (")[0]: c["met"] for c in target_checks(worse, ego)}
    assert not any(met[k] for k in ("avg L2 / constant velocity", "collision rate", "occupied IoU",
                                    "IoU gain of the message", "avg L2 cost of the message",
                                    "roadside-critical collision rate", "refined avg L2",
                                    "modes selected on >= 5 % of samples"))
    # without a twin, the message targets are left out
    assert len(target_checks(v2x)) == len(target_checks(v2x, ego)) - 4
    table = table_markdown(targets_table(target_checks(v2x, ego), "targets"))
    assert "| yes |" in table and "met" in table.splitlines()[4]
