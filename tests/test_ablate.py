"""Ablation suite (Sec. 4.4, Table 4): each switch trains, the table pools seeds, runs resume."""
from __future__ import annotations

import json

import pytest
import torch
from utils import random_batch

from v2xwam_lite import ModelConfig
from v2xwam_lite.ablate import (
    ABLATIONS,
    FULL,
    METRICS,
    MOVING_MIN_STEP,
    PAPER_TABLE4,
    PER_HORIZON,
    RecipeMismatchError,
    direction_counts,
    directions,
    evaluate_checkpoints,
    interaction_samples,
    intervals,
    mean_spread,
    moving_cells,
    recipe_differences,
    run_ablations,
    run_problem,
    run_recipe,
    run_variant,
    score_suite,
    slug,
    summarize,
    table_markdown,
    targeted_directions,
    variant_config,
    verdict,
)
from v2xwam_lite.cli import build_parser, main
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.losses import total_loss
from v2xwam_lite.metrics import SampleTallies
from v2xwam_lite.model.wam import V2XWAM

TINY = ModelConfig.tiny()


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


@pytest.mark.slow  # trains and resumes the suite's runs
def test_suite_writes_table_and_checkpoints_and_resumes(spd_folder, tmp_path):
    variants = ["Ego Only", "w/o Flow Transport", "w/o Reliability", FULL]
    res = run_ablations(spd_folder, tmp_path, seeds=(0,), variants=variants, base=TINY, steps=2,
                        log=lambda *_: None, resamples=20)
    assert list(res["table"]) == variants
    for v in variants:
        ck = tmp_path / "checkpoints" / f"{slug(v)}_s0.pt"
        assert ck.is_file()
        stored = torch.load(ck, weights_only=False)["configs"]["model"]
        assert stored["use_infra"] == (v != "Ego Only")
    table_json = (tmp_path / "ablation.json").read_text()
    assert json.loads(table_json)["budget"]["steps"] == 2
    stored = json.loads(table_json)
    assert set(stored["directions"]) == {"Ego Only", "w/o Flow Transport", "w/o Reliability"}
    assert "decided_by" in stored["directions"]["Ego Only"]["l2_avg"]
    # w/o Flow Transport's targeted rows (horizons) lie on the whole split: its averages keep intervals
    assert all(d["interval"] is not None for per in stored["directions"].values() for d in per.values())
    assert set(stored["targeted"]["w/o Flow Transport"]["all"]) == {"iou_2s", "iou_3s", "epe_2s", "epe_3s"}
    assert stored["counts"]["total"] == 12 and stored["counts"]["either"] <= 12  # 3 variants x 4 metrics
    assert "95 % paired bootstrap interval" in (tmp_path / "ablation.md").read_text()
    assert str(tmp_path) not in table_json and str(spd_folder) not in table_json  # names, not paths
    done = tmp_path / "ego_only_s0" / "metrics.json"
    stamp = done.stat().st_mtime_ns
    run_ablations(spd_folder, tmp_path, seeds=(0,), variants=variants, base=TINY, steps=2,
                  log=lambda *_: None, resamples=20)
    assert done.stat().st_mtime_ns == stamp  # a finished run is read back, not retrained
    with pytest.raises(FileNotFoundError, match="wo_action_conditioning_s0.pt"):
        evaluate_checkpoints(tmp_path / "checkpoints", spd_folder)
    # per-sample tallies of both runs, their paired intervals and the targeted verdicts
    scored = score_suite(tmp_path, spd_folder, seeds=(0,), variants=variants, log=lambda *_: None)
    n = len(scored["tallies"][(FULL, 0)]["all"])
    clean = {"all", "roadside_only", "moving"}
    assert set(scored["tallies"][("Ego Only", 0)]) == clean
    faulted = clean | {"fault delay_0.5s", "fault calib_1m"}    # the full model and w/o Reliability
    assert set(scored["tallies"][(FULL, 0)]) == set(scored["tallies"][("w/o Reliability", 0)]) == faulted
    assert scored["flags"]["interaction"].shape == (n,)
    ref = json.loads(done.read_text())["metrics"]["l2_avg"]
    assert scored["tallies"][("Ego Only", 0)]["all"].table()["l2_avg"] == pytest.approx(ref, rel=1e-6)
    ivals = intervals(scored, seeds=(0,), resamples=50)
    whole = ivals["Ego Only"]["all"]["l2_avg"]
    assert whole["lo"] <= whole["change"] <= whole["hi"] and whole["samples"] == n and whole["margin"] == 0.0
    assert set(targeted_directions(ivals).get("Ego Only", {})) <= {"roadside_critical", "roadside_only"}
    assert set(targeted_directions(ivals)["w/o Reliability"]) == {"fault delay_0.5s", "fault calib_1m"}
    stamp = (tmp_path / "tallies" / "ego_only_s0_all.npz").stat().st_mtime_ns
    score_suite(tmp_path, spd_folder, seeds=(0,), variants=variants, log=lambda *_: None)
    assert (tmp_path / "tallies" / "ego_only_s0_all.npz").stat().st_mtime_ns == stamp  # read back
    # a tally file of another cell mask (an older definition of the subset) is scored anew
    moving = tmp_path / "tallies" / "ego_only_s0_moving.npz"
    moving.write_bytes((tmp_path / "tallies" / "ego_only_s0_all.npz").read_bytes())
    again = score_suite(tmp_path, spd_folder, seeds=(0,), variants=variants, log=lambda *_: None)
    assert again["tallies"][("Ego Only", 0)]["moving"].cells == "occ_moving"
    assert SampleTallies.load(moving).cells == "occ_moving"


def test_cli_rejects_an_unknown_variant(spd_folder, tmp_path, capsys):
    assert main(["ablate", "--data", str(spd_folder), "--out", str(tmp_path), "--variant", "w/o Wheels"]) == 2
    assert "unknown --variant" in capsys.readouterr().err


def test_directions_compare_signs_beyond_the_spread():
    def row(l2, iou, spread=0.0):
        return {"l2_avg": (l2, spread), "collision_avg": (0.0, 0.0), "iou_avg": (iou, spread),
                "epe_avg": (1.0, 0.0), "seeds": [0, 1]}

    # paper: Ego Only is worse than the full model on L2 (1.11 > 0.97) and IoU (19.80 < 23.07)
    table = {"Ego Only": row(1.5, 30.0), FULL: row(1.0, 20.0, spread=0.1)}
    d = directions(table)["Ego Only"]
    assert d["l2_avg"]["paper"] == "worse" and d["l2_avg"]["ours"] == "worse" and d["l2_avg"]["holds"]
    assert d["iou_avg"]["paper"] == "worse" and d["iou_avg"]["ours"] == "better" and not d["iou_avg"]["holds"]
    assert d["l2_avg"]["change"] == pytest.approx(0.5) and d["l2_avg"]["margin"] == pytest.approx(0.1)
    table["Ego Only"] = row(1.05, 20.0)  # 0.05 m worse, inside the 0.1 m spread
    assert directions(table)["Ego Only"]["l2_avg"]["ours"] == "within spread"
    # exactly as large as the spread: 1.2 - 1.3 rounds to -0.10000000000000009 > 0.05 + 0.05
    table = {"Ego Only": row(1.2, 20.0, spread=0.05), FULL: row(1.3, 20.0, spread=0.05)}
    assert abs(1.2 - 1.3) > 0.05 + 0.05
    assert directions(table)["Ego Only"]["l2_avg"]["ours"] == "within spread"


def test_verdict_needs_both_the_spread_and_the_interval_to_exclude_zero():
    # paper: Ego Only has a higher L2 than the full model (worse)
    assert verdict("Ego Only", "l2_avg", 0.3, 0.1, (0.1, 0.5))["decided_by"] == "both"
    assert verdict("Ego Only", "l2_avg", 0.3, 0.1, (0.1, 0.5))["holds"]
    inside = verdict("Ego Only", "l2_avg", 0.3, 0.1, (-0.05, 0.5))
    assert inside["ours"] == "within interval" and not inside["holds"] and inside["decided_by"] == "interval"
    spread = verdict("Ego Only", "l2_avg", 0.3, 0.4, (0.1, 0.5))
    assert spread["ours"] == "within spread" and spread["decided_by"] == "seed spread"
    reversed_ = verdict("Ego Only", "l2_2s", -0.3, 0.1, (-0.5, -0.1))  # a horizon takes the avg's direction
    assert reversed_["ours"] == "better" and reversed_["paper"] == "worse" and not reversed_["holds"]
    higher = verdict("Ego Only", "iou_avg", -2.0, 0.5, (-3.0, -1.0))  # lower IoU is worse
    assert higher["ours"] == "worse" and higher["holds"]


def test_direction_counts_map_targeted_rows_to_their_average_metric():
    # paper: w/o Flow Transport is worse on L2, IoU and EPE; Ego Only worse on L2 and IoU
    holds = verdict("w/o Flow Transport", "l2_avg", 0.3, 0.1, (0.1, 0.5))
    fails = verdict("w/o Flow Transport", "iou_avg", 0.3, 0.1, (0.1, 0.5))  # a higher IoU: not worse
    assert holds["holds"] and not fails["holds"]
    verdicts = {"w/o Flow Transport": {"l2_avg": holds, "iou_avg": fails},
                "Ego Only": {"l2_avg": verdict("Ego Only", "l2_avg", 0.0, 0.1), "iou_avg": fails}}
    ft = "w/o Flow Transport"
    targeted = {ft: {"all": {"iou_2s": verdict(ft, "iou_2s", -2.0, 0.5, (-3, -1)),
                             "iou_3s": verdict(ft, "iou_3s", -2.0, 0.5, (-3, 1)), "l2_avg": holds}},
                "Ego Only": {"roadside_critical": {"l2_avg": verdict("Ego Only", "l2_avg", 0.05, 0.1)}}}
    n = direction_counts(verdicts, targeted)
    # whole: flow-transport L2; targeted: its IoU (from iou_2s, iou_3s failing does not undo it) and L2
    assert (n["whole"], n["targeted"], n["either"], n["targeted_tested"], n["total"]) == (1, 2, 2, 3, 4)
    assert n["held"]["targeted"] == [["w/o Flow Transport", "iou_avg"], ["w/o Flow Transport", "l2_avg"]]


def test_moving_cells_are_matched_cells_displaced_beyond_the_static_threshold():
    b = random_batch(TINY, 1)
    b["flow"] = torch.zeros_like(b["flow"])                      # (B, T, 2, X, Y) metres per step
    b["flow_valid"] = torch.zeros_like(b["flow_valid"], dtype=torch.bool)
    b["flow_valid"][0, 0, 1:4, 2] = True                         # three matched cells at step 1 ...
    b["flow"][0, 0, 0, 2, 2] = MOVING_MIN_STEP * 3.0             # ... one moves along x,
    b["flow"][0, 0, :, 3, 2] = torch.tensor([0.6, 0.8]) * MOVING_MIN_STEP * 0.5  # one creeps (half of it)
    b["flow"][0, 1, 1, 5, 5] = 1.0                               # a moving cell that is not matched
    moving = moving_cells(b)
    assert moving.shape == b["flow_valid"].shape
    assert moving.nonzero().tolist() == [[0, 0, 2, 2]]


def test_interaction_samples_by_hand():
    b = random_batch(TINY, 3, agents=2)
    b["traj"] = torch.zeros_like(b["traj"])
    b["traj"][..., 0] = torch.arange(1, b["traj"].shape[1] + 1, dtype=torch.float32) * 2.0  # 2 m per step
    b["traj_valid"] = torch.ones_like(b["traj_valid"])
    b["agents"] = torch.zeros_like(b["agents"])
    b["agents"][..., 1] = 40.0                       # every actor far to the left ...
    b["agents_valid"] = torch.ones_like(b["agents_valid"])
    b["agents"][0, 1, 0, :2] = torch.tensor([4.0, 3.0])   # sample 0: 3 m beside the ego at step 2
    b["agents"][1, 7, 0, :2] = torch.tensor([16.0, 1.0])  # sample 1: close, but at step 8 (after 3 s)
    b["agents"][2, 1, 0, :2] = torch.tensor([4.0, 1.0])   # sample 2: close, but an invalid entry
    b["agents_valid"][2, 1, 0] = False
    assert interaction_samples(b).tolist() == [True, False, False]


@pytest.mark.slow  # trains, with loader worker processes
def test_loader_workers_do_not_change_what_a_run_trains(spd_folder, tmp_path):
    """Workers only read samples: the order and the augmentation are drawn in the trainer."""
    weights = []
    for workers in (0, 1):
        run_variant(FULL, 0, spd_folder, tmp_path / f"w{workers}", base=TINY, steps=2, num_workers=workers)
        weights.append(torch.load(tmp_path / f"w{workers}" / "checkpoints" / f"{slug(FULL)}_s0.pt",
                                  weights_only=False)["model"])
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


# --------------------------------------------------------------------------- reusing a finished run
def _finished(folder, recipe: dict | None, steps: int) -> None:
    """A finished run's metrics.json as run_variant writes it (without ``recipe``: an older run's)."""
    folder.mkdir(parents=True)
    metrics = {m: 1.0 for m in METRICS + PER_HORIZON}
    record = {"variant": "Ego Only", "seed": 0, "steps": steps, "metrics": metrics,
              "checkpoint": "ego_only_s0.pt"} | ({"recipe": recipe} if recipe else {})
    (folder / "metrics.json").write_text(json.dumps(record))


def test_a_finished_run_is_reused_only_for_its_own_recipe(tmp_path):
    data = tmp_path / "sim"
    recorded = run_recipe("Ego Only", 0, data, base=TINY, steps=2)
    assert recorded == {"variant": "Ego Only", "seed": 0, "steps": 2, "batch_size": 8, "lr": 2e-3,
                        "data": "sim", "val_split": "val", "model_config": recorded["model_config"],
                        "training": recorded["training"], "version": recorded["version"]}
    _finished(tmp_path / "out" / "ego_only_s0", recorded, steps=2)
    same = run_variant("Ego Only", 0, data, tmp_path / "out", base=TINY, steps=2)  # read back, not trained
    assert same["recipe"] == recorded and same["steps"] == 2
    with pytest.raises(RecipeMismatchError, match=r"metrics\.json was made with steps 2 \(requested 5\);"
                                                  r".*--out.*--retrain"):
        run_variant("Ego Only", 0, data, tmp_path / "out", base=TINY, steps=5)
    # each field of the recipe is compared; only those that differ are named
    def differences(data_root=data, **kw):
        return recipe_differences(recorded, run_recipe("Ego Only", 0, data_root, **{"base": TINY, "steps": 2,
                                                                                    **kw}))

    assert differences(lr=1e-3) == ["lr 0.002 (requested 0.001)"]
    assert differences(tmp_path / "other") == ["data 'sim' (requested 'other')"]
    assert differences(val_split="train") == ["val_split 'val' (requested 'train')"]
    wider = run_recipe("Ego Only", 0, data, base=TINY.replace(d_model=TINY.d_model * 2), steps=2)
    assert [d.split(" ")[0] for d in recipe_differences(recorded, wider)] == ["model_config"]
    other_seed = run_recipe("Ego Only", 1, data, base=TINY, steps=2)
    assert [d.split(" ")[0] for d in recipe_differences(recorded, other_seed)] == ["seed"]
    older = {k: v for k, v in recorded.items() if k != "version"}
    assert recipe_differences(older, recorded) == [
        f"version not recorded (requested {recorded['version']!r})"]


def test_a_run_that_records_no_recipe_is_refused_naming_it(tmp_path):
    data, out = tmp_path / "sim", tmp_path / "out"
    _finished(out / "ego_only_s0", None, steps=1464)
    wanted = run_recipe("Ego Only", 0, data, base=TINY, steps=1464)
    assert "records no recipe" in run_problem(out / "ego_only_s0", wanted)
    with pytest.raises(RecipeMismatchError, match=r"ego_only_s0/metrics\.json records no recipe"):
        run_ablations(data, out, seeds=(0,), variants=["Ego Only"], base=TINY, steps=1464,
                      log=lambda *_: None)
    # an interrupted run is checked against the recipe.json written before it trained
    run = out / "wo_reliability_s0"
    run.mkdir()
    (run / "last.pt").write_bytes(b"")
    assert run_problem(run, wanted).startswith(f"{run / 'last.pt'} records no recipe")
    (run / "recipe.json").write_text(json.dumps(run_recipe("w/o Reliability", 0, data, base=TINY, steps=9)))
    assert run_problem(run, run_recipe("w/o Reliability", 0, data, base=TINY, steps=9)) is None
    assert run_problem(run, run_recipe("w/o Reliability", 0, data, base=TINY, steps=8)) == (
        f"{run / 'recipe.json'} was made with steps 9 (requested 8)")
    assert run_problem(out / "wo_flow_transport_s0", wanted) is None   # no run: nothing to reuse
    (run / "recipe.json").write_text("[1, 2")
    assert run_problem(run, wanted).startswith(f"{run / 'recipe.json'}: not readable as JSON")
    (run / "recipe.json").write_text("[1, 2]")
    assert run_problem(run, wanted) == f"{run / 'recipe.json'}: expected a JSON object, found list"


def test_cli_ablate_stops_on_runs_of_another_budget_before_training(spd_folder, tmp_path, capsys):
    """``ablate --steps 5`` over a folder of 1,464-step runs: no "5 steps" table of 1,464-step numbers."""
    out = tmp_path / "out"
    _finished(out / "ego_only_s0", run_recipe("Ego Only", 0, spd_folder), steps=1464)
    args = ["ablate", "--data", str(spd_folder), "--out", str(out), "--variant", "Ego Only", "--seeds", "0"]
    assert main(args + ["--steps", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert f"{out / 'ego_only_s0' / 'metrics.json'} was made with steps 1464 (requested 5)" in err
    assert "--out" in err and "--retrain" in err
    assert not (out / "ablation.md").exists()
    assert main(args + ["--steps", "1464", "--lr", "1e-3", "--split", "train"]) == 2
    assert "lr 0.002 (requested 0.001), val_split 'val' (requested 'train')" in capsys.readouterr().err
    # the recipe it was made with reads it back and writes the table (nothing trains)
    assert main(args + ["--no-progress"]) == 0
    assert "| Ego Only | 1.00 ± 0.00 |" in capsys.readouterr().out
    assert json.loads((out / "ablation.json").read_text())["runs"][0]["steps"] == 1464
    assert build_parser().parse_args(args + ["--retrain"]).retrain


@pytest.mark.slow
def test_retrain_replaces_a_run_of_another_recipe_with_its_checkpoint_and_tallies(spd_folder, tmp_path):
    out = tmp_path / "out"
    _finished(out / "v2x_wam_full_s0", None, steps=1464)
    (out / "v2x_wam_full_s0" / "train_log.jsonl").write_text('{"step": 1464, "loss": 9.0}\n')
    (out / "tallies").mkdir()
    stale = [out / "tallies" / "v2x_wam_full_s0_all.npz", out / "tallies" / "flags.npz"]
    kept = out / "tallies" / "ego_only_s0_all.npz"          # another run's tallies stay
    for f in [*stale, kept]:
        f.write_bytes(b"")
    res = run_variant(FULL, 0, spd_folder, out, base=TINY, steps=1, retrain=True)
    wanted = run_recipe(FULL, 0, spd_folder, base=TINY, steps=1)
    assert res["steps"] == 1 and res["recipe"] == wanted
    assert json.loads((out / "v2x_wam_full_s0" / "metrics.json").read_text())["recipe"] == wanted
    assert json.loads((out / "v2x_wam_full_s0" / "recipe.json").read_text()) == wanted
    log = (out / "v2x_wam_full_s0" / "train_log.jsonl").read_text()
    rows = [json.loads(line) for line in log.splitlines()]
    assert [r["step"] for r in rows] == [1]                  # the old run's log is gone with it
    assert not any(f.exists() for f in stale) and kept.exists()
    assert run_problem(out / "v2x_wam_full_s0", wanted) is None
