"""Command line: --help of every subcommand, and one-line user errors with exit code 2."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import pytest
import torch

from v2xwam_lite import AugmentConfig, LossWeights, ModelConfig, TrainConfig
from v2xwam_lite.checkpoint import load_checkpoint
from v2xwam_lite.cli import build_parser, main
from v2xwam_lite.data.spd_read import SPLIT_FILE
from v2xwam_lite.model.wam import V2XWAM

SUBCOMMANDS = ("demo", "train", "evaluate", "synth", "info", "notebooks", "ablate", "drive")


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_help_of_each_subcommand_explains_every_option(name, capsys):
    with pytest.raises(SystemExit) as done:
        main([name, "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    sub = build_parser()._subparsers._group_actions[0].choices[name]
    for action in sub._actions:
        if action.option_strings and action.dest != "help":
            assert action.option_strings[-1] in text and action.help, (name, action.dest)


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_unknown_preset_is_one_line_exit_2(capsys):
    assert main(["info", "--preset", "huge", "--no-flops"]) == 2
    line = _one_error_line(capsys)
    assert "huge" in line and "lite" in line and "paper" in line


def test_data_folder_that_is_not_spd_layout(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not a dataset")
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run")]) == 2
    line = _one_error_line(capsys)
    assert str(tmp_path) in line and "data_info.json" in line


def test_missing_data_folder(tmp_path, capsys):
    assert main(["evaluate", "--ckpt", str(tmp_path / "none.pt")]) == 2
    assert "none.pt" in _one_error_line(capsys)


def _tiny_checkpoint(path):
    cfg = ModelConfig.tiny()
    state = V2XWAM(cfg).state_dict()
    torch.save({"model": state, "ema": {"shadow": state},
                "configs": {"model": cfg.to_dict(), "train": TrainConfig().to_dict(),
                            "augment": AugmentConfig().to_dict(), "loss": LossWeights().to_dict()}}, path)
    return path


def test_checkpoint_from_another_config_lists_the_mismatches(tmp_path, capsys):
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt")
    assert main(["evaluate", "--ckpt", str(ckpt), "--preset", "tiny", "--set", "d_model=16"]) == 2
    line = _one_error_line(capsys)
    assert "tiny.pt" in line and "tensors differ" in line
    assert "checkpoint (32," in line and "vs model (16," in line  # names and shapes, compactly
    assert len(line) < 1200


def test_bad_override_and_unwritable_output(tmp_path, capsys):
    assert main(["info", "--preset", "tiny", "--no-flops"]) == 0
    assert "tiny" in capsys.readouterr().out
    (tmp_path / "file").write_text("")
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt")
    assert main(["evaluate", "--ckpt", str(ckpt), "--set", "nonsense=1"]) == 2
    assert "nonsense" in _one_error_line(capsys)
    assert main(["synth", "--out", str(tmp_path / "file" / "sub")]) == 2
    assert "output folder" in _one_error_line(capsys)
    assert main(["synth", "--out", str(tmp_path / "s"), "--option", "ego_beams=many"]) == 2
    assert "'ego_beams': cannot read 'many' as int" in _one_error_line(capsys)


@pytest.mark.slow  # synthesizes a scene
def test_synth_option_reaches_the_simulator(tmp_path, capsys):
    out = tmp_path / "spd"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--duration", "7", "--no-progress",
                 "--option", "ego_beams=6", "--option", "rsu_beams=6", "--option", "image_width=48",
                 "--option", "image_height=27", "--option", "ego_dense_band_deg=-6,1"]) == 0
    recorded = json.loads((out / "synth_meta.json").read_text())["options"]
    assert recorded["ego_beams"] == 6 and recorded["ego_dense_band_deg"] == [-6.0, 1.0]


@pytest.mark.slow  # starts python -m v2xwam_lite
def test_module_entry_point_exits_2_without_traceback():
    run = subprocess.run([sys.executable, "-m", "v2xwam_lite", "train", "--preset", "nope", "--data",
                          "/nonexistent"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and run.stderr.startswith("error: ")
    assert "Traceback" not in run.stderr


@pytest.mark.slow  # trains
def test_train_then_evaluate_on_a_synthetic_spd_folder(spd_folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(spd_folder), "--preset", "tiny", "--out", str(run), "--epochs", "2",
                 "--batch-size", "2", "--log-every", "1", "--no-progress"]) == 0
    assert {"best.pt", "last.pt", "train_log.csv", "val_log.jsonl"} <= {p.name for p in run.iterdir()}
    # a tiny (CPU) run keeps the EMA warm-up of short runs; --preset paper trains with TrainConfig()
    assert load_checkpoint(run / "best.pt")["configs"]["train"] == TrainConfig.lite().replace(
        epochs=2, batch_size=2, log_every=1).to_dict()
    assert main(["evaluate", "--ckpt", str(run / "best.pt"), "--data", str(spd_folder), "--no-figures"]) == 0
    md = (run / "eval_tables.md").read_text()
    assert "tiny preset (ours, EMA)" in md and "not measured here" in md
    capsys.readouterr()
    # resuming a tiny run with the lite preset is a config mismatch: one line, exit 2
    assert main(["train", "--data", str(spd_folder), "--out", str(run), "--resume", "--preset", "lite"]) == 2
    assert "tensors differ" in _one_error_line(capsys)


@pytest.mark.slow  # trains two models
def test_demo_evaluates_a_default_and_its_ego_only_twin(spd_folder, tmp_path, capsys, monkeypatch):
    runs = {}
    for name, extra in (("v2x", []), ("ego", ["--set", "use_infra=false"])):
        runs[name] = tmp_path / name
        assert main(["train", "--data", str(spd_folder), "--preset", "tiny", "--out", str(runs[name]),
                     "--max-steps", "2", "--batch-size", "2", "--val-split", "", "--no-progress",
                     *extra]) == 0
    v2x, ego = runs["v2x"] / "last.pt", runs["ego"] / "last.pt"
    capsys.readouterr()
    out = tmp_path / "demo"
    assert main(["demo", "--data", str(spd_folder), "--ckpt", str(v2x), "--ego-only-ckpt", str(ego),
                 "--preset", "tiny", "--steps", "2", "--batch-size", "2", "--out", str(out),
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    lead = [line for line in printed.splitlines() if not line.startswith("SPDDataset(")][0]
    assert lead.startswith("The trained default (last.pt, 2 steps) and its ego-only twin (last.pt, 2 steps)")
    assert "V2X vs ego-only" in printed and "IoU gain of the message" in printed
    assert "short run: 2 steps of batch 2 from scratch" in printed
    names = {p.name for p in out.iterdir()}
    assert {"eval_tables.md", "eval_ego_only_tables.md", "targets_tables.json", "targets_tables.md",
            "qualitative.png", "coupling.png", "short_run_loss.png", "short_run"} <= names
    assert f"figures: {out / 'qualitative.png'}, {out / 'coupling.png'}; " in printed
    targets = json.loads((out / "targets_tables.json").read_text())["targets"]
    assert len(targets) == 12 and all(isinstance(t["met"], bool) for t in targets)
    rows = json.loads((out / "targets_tables.json").read_text())["contrast"]["groups"][0]["rows"]
    assert [r["method"].split(" (")[0] for r in rows[:2]] == ["V2X-WAM", "V2X-WAM ego-only twin"]
    # without a twin in the data folder's checkpoints/, the default is scored alone
    monkeypatch.setenv("V2XWAM_DATA", str(spd_folder))
    assert main(["demo", "--ckpt", str(v2x), "--preset", "tiny", "--steps", "1", "--batch-size", "2",
                 "--out", str(tmp_path / "alone"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "no ego-only twin at" in printed and "ego-only twin (ours" not in printed
    assert not (tmp_path / "alone" / "eval_ego_only_tables.md").exists()
    # a twin that is not ego-only, or whose config differs in more than use_infra: one line, exit 2
    assert main(["demo", "--data", str(spd_folder), "--ckpt", str(v2x), "--ego-only-ckpt", str(v2x),
                 "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "not an ego-only model" in _one_error_line(capsys)
    assert main(["evaluate", "--data", str(spd_folder), "--ckpt", str(v2x), "--ego-only-ckpt", str(ego),
                 "--out", str(tmp_path / "ev"), "--no-figures", "--by-actor"]) == 2
    assert "does not combine" in _one_error_line(capsys)


def test_split_without_samples(spd_folder, tmp_path, capsys):
    assert main(["train", "--data", str(spd_folder), "--train-split", "test", "--out", str(tmp_path)]) == 2
    assert "test" in _one_error_line(capsys)


def test_split_file_outside_the_data_folder(spd_folder, tmp_path, capsys):
    """The real V2X-Seq-SPD has no split file: --split-file names the one shipped with the UniV2X code."""
    data, split = tmp_path / "spd", tmp_path / "elsewhere" / "split.json"
    shutil.copytree(spd_folder, data)
    split.parent.mkdir()
    (data / SPLIT_FILE).rename(split)
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt")
    args = ["evaluate", "--ckpt", str(ckpt), "--data", str(data), "--out", str(tmp_path / "out"),
            "--batch-size", "1", "--max-batches", "1"]
    assert main(args) == 2
    assert SPLIT_FILE in _one_error_line(capsys)
    open_figures = plt.get_fignums()
    assert main(args + ["--split-file", str(split)]) == 0
    assert json.loads((tmp_path / "out" / "eval_tables.json").read_text())["samples"] == 1
    printed = capsys.readouterr().out
    assert f"figure: {tmp_path / 'out' / 'qualitative.png'}" in printed
    assert (tmp_path / "out" / "qualitative.png").stat().st_size > 10_000
    assert plt.get_fignums() == open_figures  # drawn on a Figure of its own, no pyplot state
    assert main(args + ["--split-file", str(tmp_path / "none.json")]) == 2
    assert "none.json" in _one_error_line(capsys)


def test_strict_names_the_missing_file_where_the_default_counts_it(spd_folder, tmp_path, capsys):
    data = tmp_path / "spd"
    shutil.copytree(spd_folder, data)
    cloud = sorted((data / "vehicle-side" / "velodyne").glob("*.pcd"))[3]      # a history frame
    cloud.unlink()
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt")
    args = ["evaluate", "--ckpt", str(ckpt), "--data", str(data), "--out", str(tmp_path / "out"),
            "--batch-size", "1", "--max-batches", "1", "--no-figures"]
    assert main(args) == 2                            # its only val sample is skipped; the summary names why
    assert f"missing files (1): {cloud}" in _one_error_line(capsys)
    assert main(args + ["--strict"]) == 2
    line = _one_error_line(capsys)
    assert f"{cloud} does not exist" in line and "missing files" not in line


def test_the_shipped_twin_is_the_default_twin(tmp_path, monkeypatch):
    """demo and drive take checkpoints/lite_default_ego_only.pt when no --ego-only-ckpt is given."""
    from v2xwam_lite.cli import EGO_TWIN, _twin_checkpoint

    monkeypatch.setenv("V2XWAM_DATA", str(tmp_path))
    assert _twin_checkpoint(None) is None
    assert _twin_checkpoint("elsewhere.pt") == Path("elsewhere.pt")
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / EGO_TWIN).write_bytes(b"")
    assert _twin_checkpoint(None) == tmp_path / "checkpoints" / EGO_TWIN


def _train_args(data, run, *extra) -> list[str]:
    return ["train", "--data", str(data), "--preset", "tiny", "--out", str(run), "--batch-size", "2",
            "--log-every", "1", "--val-split", "", "--no-progress", *extra]


def _run_files(run) -> dict:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir()) if p.is_file()}


@pytest.mark.slow  # trains
def test_train_into_a_run_folder_is_refused_and_overwrite_replaces_it(spd_folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(_train_args(spd_folder, run, "--max-steps", "2")) == 0
    before = _run_files(run)
    capsys.readouterr()
    assert main(_train_args(spd_folder, run, "--max-steps", "1")) == 2
    line = _one_error_line(capsys)
    assert f"--out {run} already holds a training run" in line and "last.pt: step 2 of 2" in line
    assert "model config tiny" in line and all(w in line for w in ("--resume", "--out", "--overwrite"))
    assert _run_files(run) == before
    assert main(_train_args(spd_folder, run, "--max-steps", "1", "--overwrite")) == 0
    rows = [json.loads(x) for x in (run / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1] and load_checkpoint(run / "last.pt")["step"] == 1


@pytest.mark.slow  # trains
def test_resume_with_other_settings_names_them_and_allows_the_harmless_ones(spd_folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(_train_args(spd_folder, run, "--max-steps", "2")) == 0
    before = _run_files(run)
    capsys.readouterr()
    assert main(_train_args(spd_folder, run, "--resume", "--lr", "0.001", "--seed", "5")) == 2
    line = _one_error_line(capsys)
    assert ("train.lr: stored 0.0002, requested 0.001" in line and "train.seed: stored 0, requested 5" in line
            and "drop --lr, --seed" in line)
    assert main(_train_args(spd_folder, run, "--resume", "--batch-size", "1")) == 2
    assert "train.batch_size: stored 2, requested 1" in _one_error_line(capsys)
    assert main(_train_args(spd_folder, run, "--resume", "--no-augment")) == 2
    assert "augment: stored on, requested off" in _one_error_line(capsys)
    assert _run_files(run) == before
    assert main(_train_args(spd_folder, run, "--resume", "--log-every", "5", "--patience", "3")) == 0
