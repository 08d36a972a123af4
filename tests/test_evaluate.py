"""Evaluation: baselines on analytic scenes, Tables 2/3 with the paper's row group, report files."""
from __future__ import annotations

import json

import matplotlib
import pytest
import torch
from utils import random_batch

from v2xwam_lite import ModelConfig
from v2xwam_lite.baselines import (
    constant_velocity_plan,
    dense_fusion_bytes_per_s,
    extrapolate_present_occupancy,
    hold_present_occupancy,
)
from v2xwam_lite.data.raster import rasterize_boxes
from v2xwam_lite.evaluate import (
    PAPER_GROUP,
    UNIV2X_PLANNING,
    UNIV2X_WORLD,
    evaluate_model,
    preset_name,
    table_markdown,
    write_report,
)
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.viz import plot_plan_and_occupancy

matplotlib.use("Agg")
CFG = ModelConfig.tiny()


def _scene(speed=(2.0, 0.0), agent=(10.0, 5.0, 4.0, 2.0, 0.0, 2.0, 0.0)):
    """One sample: ego at `speed`, one present car moving along +x at 2 m/s, far from the ego's path."""
    b = random_batch(CFG, 1)
    b["ego_state"][0, :2] = torch.tensor(speed)
    b["agents_present"] = torch.tensor([[agent]])
    b["agents_present_valid"] = torch.ones(1, 1, dtype=torch.bool)
    return b


def test_constant_velocity_plan_is_tau_dt_v():
    plan = constant_velocity_plan(_scene(speed=(2.0, -1.0)), CFG)["traj"]  # (1, T, 2)
    tau = torch.arange(1, 11, dtype=torch.float32)
    assert torch.allclose(plan[0], torch.stack([tau * 0.5 * 2.0, tau * 0.5 * -1.0], -1))


def test_held_occupancy_repeats_the_present_and_has_no_flow():
    b = _scene()
    out = hold_present_occupancy(b, CFG)
    assert out["occ"].shape == (1, 10, 32, 32)
    assert all(torch.equal(out["occ"][0, t], b["occ_present"][0]) for t in range(10))
    assert out["flow"].abs().sum() == 0


def test_extrapolated_box_moves_by_velocity_and_carries_v_dt_flow():
    b = _scene()
    b["traj"][0] = torch.tensor([[-40.0, -40.0]]).expand(10, 2)  # ego footprint far from the car
    out = extrapolate_present_occupancy(b, CFG)
    grid = BEVGrid(CFG.grid)
    for tau in (2, 6):  # 1 s and 3 s: the car moved 2 and 6 m forward
        want = rasterize_boxes([[10.0 + 2.0 * tau * 0.5, 5.0, 4.0, 2.0, 0.0]], grid)
        assert torch.equal(out["occ"][0, tau - 1], torch.from_numpy(want))
        cells = out["occ"][0, tau - 1] > 0
        assert torch.allclose(out["flow"][0, tau - 1, 0][cells], torch.tensor(1.0))  # 2 m/s x 0.5 s
        assert (out["flow"][0, tau - 1, 1].abs().sum() == 0
                and out["flow"][0, tau - 1, 0][~cells].abs().sum() == 0)


def test_extrapolation_clears_the_ego_footprint():
    b = _scene(agent=(5.0, 0.0, 4.0, 2.0, 0.0, 2.0, 0.0))
    b["traj"][0] = b["agents_present"][0, 0, :2] + torch.tensor([[1.0, 0.0]]) * torch.arange(1, 11)[:, None]
    out = extrapolate_present_occupancy(b, CFG)  # the car drives exactly where the ego will be
    assert out["occ"][0, 1].sum() == 0 and out["flow"][0, 1].abs().sum() == 0


def test_dense_fusion_byte_cost():
    assert dense_fusion_bytes_per_s(ModelConfig.paper()) == 12 * 64 * 64 * 4 * 2  # 393,216 B/s
    assert dense_fusion_bytes_per_s(CFG) == 4 * 16 * 16 * 4 * 2


@pytest.fixture(scope="module")
def result():
    torch.manual_seed(0)
    model = V2XWAM(CFG)
    loader = [random_batch(CFG, 2, torch.Generator().manual_seed(i)) for i in range(2)]
    return evaluate_model(model, loader, CFG)


def test_tables_hold_our_rows_and_the_paper_group(result):
    planning, world = result["planning"], result["world"]
    assert result["samples"] == 4
    for table in (planning, world):
        assert "measured on the synthetic benchmark" in table["title"]
        ours, paper = table["groups"]
        assert paper["name"] == PAPER_GROUP and "not measured here" in paper["name"]
        assert all(len(r["values"]) == len(table["columns"]) - 1 for r in ours["rows"] + paper["rows"])
    assert (planning["groups"][1]["rows"][0]["values"]
            == [0.53, 0.92, 1.45, 0.97, 0.00, 0.00, 0.04, 0.01, 98400.0])
    assert world["groups"][1]["rows"][0]["values"] == [27.90, 21.69, 19.63, 23.07, 1.01, 1.09, 1.16, 1.08]
    plan_rows = {r["method"]: r["values"] for r in planning["groups"][0]["rows"]}
    assert any("Constant velocity" in m for m in plan_rows)
    model_row = next(v for m, v in plan_rows.items() if "ours" in m)
    assert model_row[-1] == (4 * 16 * 16 + 4 * 4) * 2  # INT8 message + scales at 2 Hz
    dense = next(v for m, v in plan_rows.items() if "byte cost only" in m)
    assert dense[:8] == [None] * 8 and dense[8] == 8192
    world_rows = [r["method"] for r in world["groups"][0]["rows"]]
    assert any("held" in m for m in world_rows) and any("extrapolated" in m for m in world_rows)


def test_constant_velocity_row_equals_the_model_at_initialization(result):
    """The planner starts at the CV prior (zero-initialised residual and progress heads)."""
    m, cv = result["metrics"]["model"], result["metrics"]["cv"]
    assert m["l2_avg"] == pytest.approx(cv["l2_avg"], abs=1e-3)


def test_report_files_are_strict_json_and_markdown(result, tmp_path):
    files = write_report(result, tmp_path)
    payload = json.loads(files["json"].read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON {c}"))
    assert payload["planning"]["groups"][1]["name"] == PAPER_GROUP
    md = files["markdown"].read_text()
    assert md.count(PAPER_GROUP) == 2 and "| V2X-WAM (paper, Table 2) | 0.53 | 0.92 | 1.45 | 0.97 |" in md
    assert "98,400" in table_markdown(result["planning"])


def test_qualitative_plot_draws_both_paths(result):
    import matplotlib.pyplot as plt

    b = random_batch(CFG, 1)
    sample = {k: v[0] for k, v in b.items() if k != "meta"}
    outputs = {"occ": torch.rand(10, 32, 32), "traj": sample["traj"] + 1.0}
    fig, ax = plt.subplots()
    plot_plan_and_occupancy(ax, sample, outputs, BEVGrid(CFG.grid))
    lines = {ln.get_label(): ln.get_xydata() for ln in ax.get_lines()}
    # forward x is drawn up: the line's (horizontal, vertical) = (y, x)
    assert torch.allclose(torch.tensor(lines["planned"]), (sample["traj"] + 1.0).flip(-1).double())
    assert ax.get_xlim()[0] > ax.get_xlim()[1]  # +y (left) on the left
    plt.close(fig)


def test_preset_name_lists_the_differing_fields():
    assert preset_name(ModelConfig.lite()) == "lite"
    assert preset_name(ModelConfig.tiny().replace(use_infra=False)) == "tiny, use_infra=False"


def test_trained_dense_fusion_row_replaces_the_byte_cost_only_row():
    dense_cfg = CFG.replace(dense_fusion=True)
    loader = [random_batch(CFG, 2)]
    res = evaluate_model(None, loader, CFG, dense_model=V2XWAM(dense_cfg), baselines=False)
    rows = {r["method"]: r["values"] for r in res["planning"]["groups"][0]["rows"]}
    assert list(rows) == ["Dense float32 fusion (trained, no INT8)"]
    assert rows["Dense float32 fusion (trained, no INT8)"][-1] == 4 * 16 * 16 * 4 * 2  # float32, no scales
    assert ([r["method"] for r in res["world"]["groups"][0]["rows"]]
            == ["Dense float32 fusion (trained, no INT8)"])


def test_the_report_holds_the_univ2x_group_beside_ours(result, tmp_path):
    torch.manual_seed(0)
    model = V2XWAM(CFG)                            # the model and batches of the `result` fixture
    loader = [random_batch(CFG, 2, torch.Generator().manual_seed(i)) for i in range(2)]
    res = evaluate_model(model, loader, CFG, univ2x=True)
    for key, protocol in (("planning", UNIV2X_PLANNING), ("world", UNIV2X_WORLD)):
        table, default = res[key], result[key]
        suffix = f", by our protocol and by the UniV2X protocol ({protocol})"
        assert table["title"] == default["title"] + suffix
        ours, univ2x, paper = table["groups"]
        assert ours == default["groups"][0] and paper == default["groups"][1]   # our rows unchanged
        assert univ2x["name"].startswith(ours["name"] + ", UniV2X protocol: " + protocol)
        measured = [r["method"] for r in ours["rows"] if r["values"][0] is not None]
        assert [r["method"] for r in univ2x["rows"]] == measured
    theirs = res["metrics"]["univ2x"]["model"]
    plan_row = res["planning"]["groups"][1]["rows"][0]["values"]
    horizons = ("1s", "2s", "3s", "avg")
    assert plan_row[:8] == [theirs[f"{m}_{h}"] for m in ("l2", "collision") for h in horizons]
    assert all(r["values"][4:] == [None] * 4 for r in res["world"]["groups"][1]["rows"])   # no flow EPE
    files = write_report(res, tmp_path)
    payload = json.loads(files["json"].read_text())
    assert set(payload["metrics"]["univ2x"]) == {"model", "cv", "hold", "extrapolate"}
    md = files["markdown"].read_text()
    assert md.count("UniV2X protocol: ") == 2 and md.count(PAPER_GROUP) == 2
    without = {k: v for k, v in random_batch(CFG, 2).items() if not k.startswith("agents_univ2x")}
    with pytest.raises(ValueError, match="agents_univ2x"):
        evaluate_model(model, [without], CFG, univ2x=True)
