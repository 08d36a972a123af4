"""Ablation suite (Sec. 4.4, Table 4): each switch trains, the table pools seeds, runs resume."""
from __future__ import annotations

import json

import pytest
import torch

from v2xwam_lite import ModelConfig
from v2xwam_lite.ablate import (ABLATIONS, FULL, PAPER_TABLE4, mean_spread, run_ablations, slug, summarize,
                                table_markdown, variant_config)
from v2xwam_lite.cli import main
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.losses import total_loss
from v2xwam_lite.model.wam import V2XWAM
from utils import random_batch

TINY = ModelConfig.tiny()


@pytest.fixture(scope="module")
def spd_folder(tmp_path_factory):
    """Two short synthetic scenes (one train, one val sequence) with coarse sensors."""
    from v2xwam_lite.data.synth import synthesize

    root = tmp_path_factory.mktemp("spd") / "data"
    synthesize(root, scenes=2, seed=0, duration_s=7.5, progress=False, ego_beams=8, rsu_beams=8,
               image_width=96, image_height=54)
    return root


@pytest.mark.parametrize("variant", list(ABLATIONS))
def test_each_switch_trains_one_step_on_tiny(variant):
    cfg = variant_config(variant, TINY)
    assert all(getattr(cfg, k) == v for k, v in ABLATIONS[variant].items())
    torch.manual_seed(0)
    model = V2XWAM(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    loss, _ = total_loss(model(random_batch(cfg, 2)), random_batch(cfg, 2), grid=BEVGrid(cfg.grid))
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_variant_names_and_paper_rows():
    assert set(PAPER_TABLE4) == set(ABLATIONS) and ABLATIONS[FULL] == {}
    assert slug("w/o World-Action Coupling") == "wo_world_action_coupling" and slug(FULL) == "v2x_wam_full"
    with pytest.raises(ValueError, match="unknown ablation"):
        variant_config("w/o Everything")


def test_mean_and_spread_over_seeds():
    assert mean_spread([1.0, 3.0]) == (2.0, 1.0)
    assert mean_spread([2.5]) == (2.5, 0.0)
    runs = [{"variant": FULL, "seed": s, "metrics": {m: float(s) for m in
                                                      ("l2_avg", "collision_avg", "iou_avg", "epe_avg")}
             | {f"{m}_{h}s": 0.0 for m in ("l2", "collision", "iou", "epe") for h in (1, 2, 3)}}
            for s in (0, 2)]
    table = summarize(runs)
    assert list(table) == [FULL] and table[FULL]["l2_avg"] == (1.0, 1.0) and table[FULL]["seeds"] == [0, 2]
    md = table_markdown(table, "t")
    assert "1.00 ± 1.00" in md and "not measured here" in md and "Ego Only (paper)" in md


def test_suite_writes_table_and_checkpoints_and_resumes(spd_folder, tmp_path):
    variants = ["Ego Only", FULL]
    res = run_ablations(spd_folder, tmp_path, seeds=(0,), variants=variants, base=TINY, steps=2, log=lambda *_: None)
    assert list(res["table"]) == variants
    for v in variants:
        ck = tmp_path / "checkpoints" / f"{slug(v)}_s0.pt"
        assert ck.is_file()
        stored = torch.load(ck, weights_only=False)["configs"]["model"]
        assert stored["use_infra"] == (v != "Ego Only")
    assert json.loads((tmp_path / "ablation.json").read_text())["budget"]["steps"] == 2
    done = tmp_path / "ego_only_s0" / "metrics.json"
    stamp = done.stat().st_mtime_ns
    run_ablations(spd_folder, tmp_path, seeds=(0,), variants=variants, base=TINY, steps=2, log=lambda *_: None)
    assert done.stat().st_mtime_ns == stamp  # a finished run is read back, not retrained


def test_cli_rejects_an_unknown_variant(spd_folder, tmp_path, capsys):
    assert main(["ablate", "--data", str(spd_folder), "--out", str(tmp_path), "--variant", "w/o Wheels"]) == 2
    assert "unknown --variant" in capsys.readouterr().err
