"""Nothing is lost: killed training runs, stale or corrupt cache entries, killed ``synth`` runs.

The training test runs the real command line in subprocesses and sends SIGKILL at seeded random
moments, so a kill can land in a step, in a validation, or while a checkpoint is written.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch.utils.data import Dataset
from utils import COARSE_SENSORS, random_batch

from v2xwam_lite.checkpoint import load_checkpoint
from v2xwam_lite.cli import main
from v2xwam_lite.config import ModelConfig, TrainConfig
from v2xwam_lite.data import SPDLayout
from v2xwam_lite.data.samples import CACHE_VERSION, SPDDataset, collate
from v2xwam_lite.data.spd_read import DATA_INFO
from v2xwam_lite.train import Trainer

TINY = ModelConfig.tiny()
COARSE = dict(progress=False, **COARSE_SENSORS)
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1")
WAIT_S = 120.0  # a generous limit for any one wait on a loaded machine


@pytest.fixture(scope="module")
def scenes(spd8_folder):
    """conftest.spd8_folder: two 8 s scenes, 3 training and 3 validation samples at H = 4, T = 10."""
    return spd8_folder


# --------------------------------------------------------------------------- killed training
def _train_cmd(data: Path, out: Path) -> list[str]:
    """4 epochs of 3 steps (batch 1 of 3 samples), last.pt after every step: mid-epoch checkpoints."""
    return [sys.executable, "-m", "v2xwam_lite", "train", "--data", str(data), "--preset", "tiny",
            "--out", str(out), "--epochs", "4", "--batch-size", "1", "--log-every", "1",
            "--checkpoint-every", "1", "--seed", "3", "--no-progress"]


def _file_id(path: Path):
    """(inode, mtime) of a file, None when absent: a checkpoint renamed into place changes it."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    """Run a command line in the background, stderr to ``log`` (a file: a pipe could fill and block)."""
    with open(log, "ab") as err:
        return subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=err)


def _wait_for_new_checkpoint(proc: subprocess.Popen, path: Path, old, log: Path) -> None:
    t0 = time.monotonic()
    while _file_id(path) in (None, old):
        assert proc.poll() is None, f"training exited with {proc.returncode}: {log.read_text()[-2000:]}"
        assert time.monotonic() - t0 < WAIT_S, f"no new {path.name} within {WAIT_S} s"
        time.sleep(0.01)


def _tensors(ckpt: dict) -> dict:
    return {**{f"model.{k}": v for k, v in ckpt["model"].items()},
            **{f"ema.{k}": v for k, v in ckpt["ema"]["shadow"].items()}}


def _kill_three_times(data: Path, out: Path, log: Path) -> None:
    """Start, wait for a new last.pt, SIGKILL after a seeded random delay; three times, resuming each time."""
    rng = random.Random(2024)
    saved = (0, 0)                                                      # (step, epoch) of last.pt
    for kill in range(3):
        old = _file_id(out / "last.pt")
        proc = _start(_train_cmd(data, out) + (["--resume"] if kill else []), log)
        try:
            _wait_for_new_checkpoint(proc, out / "last.pt", old, log)  # every run gets at
                                                                       # least one step further
            time.sleep(rng.uniform(0.0, 0.3))                          # then a kill at a random moment
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=WAIT_S)
        assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
        ck = load_checkpoint(out / "last.pt")                          # always loadable
        # later than the one resumed from: a further step, or the same step after its epoch's validation
        assert (ck["step"], ck["epoch"]) > saved and ck["total_steps"] == 12
        saved = (ck["step"], ck["epoch"])
    assert saved[0] < 12


@pytest.mark.slow
def test_sigkilled_training_leaves_a_loadable_checkpoint_and_resumes_to_the_same_weights(scenes, tmp_path):
    straight_out, broken_out, log = tmp_path / "straight", tmp_path / "broken", tmp_path / "stderr.txt"
    straight = _start(_train_cmd(scenes, straight_out), tmp_path / "straight_stderr.txt")  # runs alongside
    try:
        _kill_three_times(scenes, broken_out, log)
        finish = subprocess.run(_train_cmd(scenes, broken_out) + ["--resume"], env=ENV, capture_output=True,
                                timeout=WAIT_S)
        assert finish.returncode == 0, finish.stderr.decode()[-2000:]
        assert straight.wait(timeout=WAIT_S) == 0, (tmp_path / "straight_stderr.txt").read_text()[-2000:]
    finally:
        if straight.poll() is None:
            straight.kill()
            straight.wait()
    a, b = load_checkpoint(straight_out / "last.pt"), load_checkpoint(broken_out / "last.pt")
    assert a["step"] == b["step"] == 12 and a["epoch"] == b["epoch"] == 4
    ta, tb = _tensors(a), _tensors(b)
    assert ta.keys() == tb.keys()
    different = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert not different, different[:5]
    # the logs hold every step and every validation once, with the same values
    rows = [[json.loads(line) for line in (out / f"{name}.jsonl").read_text().splitlines()]
            for out in (straight_out, broken_out) for name in ("train_log", "val_log")]
    assert [r["step"] for r in rows[2]] == list(range(1, 13))
    assert [r["loss"] for r in rows[0]] == [r["loss"] for r in rows[2]]
    assert [(r["step"], r["criterion"]) for r in rows[1]] == [(r["step"], r["criterion"]) for r in rows[3]]
    assert [r["step"] for r in rows[3]] == [3, 6, 9, 12]


class _Samples(Dataset):
    """The samples of one random contract batch (tests/utils.random_batch), one per index."""

    def __init__(self, n: int, seed: int):
        self.batch, self.n = random_batch(TINY, n, torch.Generator().manual_seed(seed)), n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {**{k: v[i] for k, v in self.batch.items() if k != "meta"},
                "meta": {k: v[i] for k, v in self.batch["meta"].items()}}


class _Killed(Exception):
    """Stands for SIGKILL at one exact place."""


def _trainer(out):
    """2 epochs of 2 steps; last.pt every 2 steps, so also at each epoch's last step, before validation."""
    return Trainer(TINY, TrainConfig(batch_size=2, epochs=2, log_every=1, seed=1), _Samples(4, 0),
                   _Samples(2, 9), out, collate_fn=collate, progress=False, checkpoint_every=2)


@pytest.mark.slow  # trains three runs
def test_kill_between_validation_and_its_checkpoint_keeps_each_log_row_once(tmp_path):
    torch.set_num_threads(1)
    straight = _trainer(tmp_path / "a")
    straight.fit()
    broken = _trainer(tmp_path / "b")
    real_save = broken.save

    def save(name):
        if name == "best.pt":   # the epoch-1 validation row is written, its checkpoint is not
            raise _Killed
        return real_save(name)

    broken.save = save
    with pytest.raises(_Killed):
        broken.fit()
    with open(tmp_path / "b" / "train_log.jsonl", "a") as f:
        f.write('{"step": 3, "lo')                                       # a line cut short by the kill
    assert load_checkpoint(tmp_path / "b" / "last.pt")["step"] == 2
    resumed = _trainer(tmp_path / "b")
    resumed.fit(resume=tmp_path / "b" / "last.pt")
    assert [r["step"] for r in resumed.val_log.rows()] == [2, 4]        # validated again, logged once
    assert ([r["criterion"] for r in resumed.val_log.rows()]
            == [r["criterion"] for r in straight.val_log.rows()])
    assert [r["loss"] for r in resumed.train_log.rows()] == [r["loss"] for r in straight.train_log.rows()]
    a, b = straight.module.state_dict(), resumed.module.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- sample cache
def _cached_dataset(root, cache):
    return SPDDataset(root, split="all", grid=TINY.grid, img_size=TINY.img_size, cache_dir=cache,
                      verbose=False)


def _same_sample(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and a["meta"] == b["meta"] and all(
        torch.equal(a[k], b[k]) for k in a if k != "meta")


def test_cache_entry_carries_version_and_config_hash(scenes, tmp_path):
    ds = _cached_dataset(scenes, tmp_path / "cache")
    ds[0]
    entry = torch.load(ds.cache_path(0), weights_only=True)
    assert entry["version"] == CACHE_VERSION and entry["config_hash"] == ds.config_hash()
    assert entry["key"] == [ds.specs[0].sequence, ds.specs[0].frame]
    other = SPDDataset(scenes, split="all", grid=TINY.grid, img_size=16, cache_dir=tmp_path / "cache",
                       verbose=False)
    assert other.config_hash() != ds.config_hash() and other.cache_path(0) != ds.cache_path(0)


@pytest.mark.parametrize("damage", ["truncated", "other_version", "other_hash"])
def test_stale_or_corrupt_cache_entry_is_rebuilt_not_used(scenes, tmp_path, damage):
    cache = tmp_path / "cache"
    fresh = _cached_dataset(scenes, None)[0]                              # built without any cache
    ds = _cached_dataset(scenes, cache)
    assert _same_sample(ds[0], fresh)
    path = ds.cache_path(0)
    if damage == "truncated":
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    else:
        entry = torch.load(path, weights_only=True)
        entry["sample"]["occ"] = torch.ones_like(entry["sample"]["occ"])  # a poisoned entry would show
        if damage == "other_version":
            entry["version"] = CACHE_VERSION - 1
        else:
            entry["config_hash"] = "0123456789abcdef"
        torch.save(entry, path)
    again = _cached_dataset(scenes, cache)[0]
    assert _same_sample(again, fresh)
    rewritten = torch.load(path, weights_only=True)                       # and the entry is whole again
    assert rewritten["version"] == CACHE_VERSION and rewritten["config_hash"] == ds.config_hash()
    assert torch.equal(rewritten["sample"]["occ"], fresh["occ"])
    assert not list(cache.glob("*.tmp"))


# --------------------------------------------------------------------------- synth
def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_synth_refuses_an_existing_folder_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "spd"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert main(["synth", "--out", str(out), "--scenes", "1", "--duration", "1", "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert str(out) in line and "not empty" in line and "--overwrite" in line
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert main(["synth", "--out", str(out), "--scenes", "1", "--duration", "1", "--no-progress",
                 "--overwrite"]) == 0
    assert len(SPDLayout(out).vehicle) == 2 and (out / "notes.txt").read_text() == "keep me"


def _kill_synth(out: Path, extra=()) -> None:
    """Start ``synth`` (3 scenes of 10 s) and SIGKILL it once a few point clouds are written."""
    log = out.with_name(out.name + "_stderr.txt")
    proc = _start([sys.executable, "-m", "v2xwam_lite", "synth", "--out", str(out), "--scenes", "3",
                   "--duration", "10", "--no-progress", *extra], log)
    clouds, t0 = out / "vehicle-side" / "velodyne", time.monotonic()
    infos = [out / rel for rel in DATA_INFO.values()]
    try:  # an old layout loses its three data_info files first, then new clouds are written
        while any(p.exists() for p in infos) or not (clouds.is_dir() and len(list(clouds.iterdir())) >= 3):
            assert proc.poll() is None, log.read_text()[-2000:]
            assert time.monotonic() - t0 < WAIT_S
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=WAIT_S)
    assert proc.returncode == -signal.SIGKILL, "synth ended before it could be killed"


@pytest.mark.slow
def test_killed_synth_leaves_a_folder_the_reader_rejects(tmp_path, capsys):
    out = tmp_path / "spd"
    _kill_synth(out)
    with pytest.raises(FileNotFoundError,
                       match="vehicle-side/data_info.json.*interrupted or unfinished write"):
        SPDLayout(out)
    assert main(["train", "--data", str(out), "--out", str(tmp_path / "run")]) == 2
    assert "is not a V2X-Seq-SPD folder" in _one_error_line(capsys)
    # a complete folder overwritten by a run that is killed is rejected too, not taken for the old one
    from v2xwam_lite.data.synth import synthesize

    done = tmp_path / "done"
    synthesize(done, scenes=1, seed=0, duration_s=2.0, **COARSE)
    assert SPDLayout(done).vehicle
    _kill_synth(done, ["--overwrite"])
    with pytest.raises(FileNotFoundError, match="cooperative/data_info.json"):
        SPDLayout(done)
