"""Trainer: AdamW groups, warm-up + cosine, EMA, atomic checkpoints, bit-exact resume, DDP."""
from __future__ import annotations

import json
import math
import os
import platform
import socket

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn
from torch.utils.data import Dataset
from utils import random_batch

from v2xwam_lite import AugmentConfig, ModelConfig, TrainConfig
from v2xwam_lite.checkpoint import atomic_torch_save, export_weights, load_checkpoint
from v2xwam_lite.data import collate
from v2xwam_lite.evaluate import joint_criterion, model_from_checkpoint
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.runtime import ResumableSampler, flush_denormal, flushing_denormal, retain_freed_memory
from v2xwam_lite.train import (
    EMA,
    NotResumableError,
    ResumeMismatchError,
    RunExistsError,
    Trainer,
    WarmupCosine,
    build_optimizer,
    build_scheduler,
    train,
)

CFG = ModelConfig.tiny()


class BatchDataset(Dataset):
    """The samples of one random contract batch (tests/utils.random_batch), one per index."""

    def __init__(self, n: int, seed: int = 0):
        self.batch = random_batch(CFG, n, torch.Generator().manual_seed(seed))
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        s = {k: v[i] for k, v in self.batch.items() if k != "meta"}
        s["meta"] = {k: v[i] for k, v in self.batch["meta"].items()}
        return s


def _same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# --------------------------------------------------------------------------- optimizer and schedule
def test_two_parameter_groups_with_the_paper_rates():
    torch.manual_seed(0)
    model = V2XWAM(CFG)
    opt = build_optimizer(model, TrainConfig())
    base, world = opt.param_groups
    assert (base["lr"], base["weight_decay"]) == (2e-4, 1e-2)
    assert world["lr"] == pytest.approx(2e-4 * 1.25) and world["weight_decay"] == 5e-4
    world_ids = {id(p) for p in model.world_parameters()}
    assert {id(p) for p in world["params"]} == world_ids
    assert {id(p) for p in base["params"]}.isdisjoint(world_ids)
    assert len(base["params"]) + len(world["params"]) == len(list(model.parameters()))


def test_warmup_then_cosine_at_known_steps():
    f = WarmupCosine(total_steps=100, warmup_frac=0.06)  # W = 6 warm-up steps
    assert f.warmup_steps == 6
    assert f(0) == pytest.approx(1 / 6) and f(2) == pytest.approx(3 / 6) and f(5) == pytest.approx(1.0)
    assert f(6) == pytest.approx(1.0)  # cosine starts at its peak
    assert f(6 + 47) == pytest.approx(0.5)  # half-way through the 94 cosine steps
    assert f(99) == pytest.approx(0.5 * (1 + math.cos(math.pi * 93 / 94)))
    opt = torch.optim.AdamW([{"params": [nn.Parameter(torch.zeros(1))], "lr": 2e-4},
                             {"params": [nn.Parameter(torch.zeros(1))], "lr": 2.5e-4}])
    sched = build_scheduler(opt, 100, TrainConfig())
    for _ in range(53):
        opt.step()
        sched.step()
    assert sched.get_last_lr() == pytest.approx([1e-4, 1.25e-4])  # both groups at half their base


# --------------------------------------------------------------------------- EMA
def test_ema_update_formula():
    lin = nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema = EMA(lin, decay=0.9, warmup=False)
    for w in (3.0, 5.0):
        with torch.no_grad():
            lin.weight.fill_(w)
        ema.update(lin)
    # 0.9 * (0.9 * 1 + 0.1 * 3) + 0.1 * 5 = 1.58
    assert ema.shadow["weight"].item() == pytest.approx(1.58)
    warm = EMA(lin, decay=0.999, warmup=True)
    assert warm.decay_at(1) == pytest.approx(2 / 11) and warm.decay_at(10 ** 6) == 0.999
    with torch.no_grad():
        lin.weight.fill_(16.0)
    warm.update(lin)  # shadow was 5: 2/11 * 5 + 9/11 * 16 = 14
    assert warm.shadow["weight"].item() == pytest.approx(14.0)
    with warm.applied(lin):
        assert lin.weight.item() == pytest.approx(14.0)
    assert lin.weight.item() == 16.0


# --------------------------------------------------------------------------- checkpoints
def test_crash_before_rename_leaves_the_old_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    atomic_torch_save({"step": 1, "w": torch.ones(3)}, path)

    def crash(src, dst):
        raise OSError("killed between the temporary write and the rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        atomic_torch_save({"step": 2, "w": torch.zeros(3)}, path)
    old = torch.load(path, weights_only=True)
    assert old["step"] == 1 and torch.equal(old["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_checkpoint_that_is_not_ours_is_rejected_with_its_name(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="x.pt"):
        load_checkpoint(bad)


def test_resumable_sampler_skips_into_the_same_epoch_order():
    ds = list(range(10))
    full = ResumableSampler(ds, seed=3)
    full.set_epoch(2)
    part = ResumableSampler(ds, seed=3)
    part.set_epoch(2, skip=4)
    assert list(part) == list(full)[4:] and len(part) == 6
    other = ResumableSampler(ds, seed=3)
    other.set_epoch(3)
    assert list(other) != list(full) and sorted(other) == ds


# --------------------------------------------------------------------------- resume
def _trainer(out, **kw):
    tc = TrainConfig(batch_size=2, epochs=2, log_every=1, seed=1)
    return Trainer(CFG, tc, BatchDataset(6), BatchDataset(2, seed=9), out, collate_fn=collate,
                   progress=False, **kw)


def test_training_flushes_subnormals_only_while_it_runs(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(Trainer, "_fit", lambda self, *a: seen.append(flushing_denormal()) or {})
    assert not flushing_denormal()
    _trainer(tmp_path / "a").fit()
    assert seen == [True] and not flushing_denormal()   # restored: other code keeps IEEE subnormals
    with flush_denormal():
        assert flushing_denormal() and torch.tensor([1e-40]).mul(1.0).item() == 0.0
        with flush_denormal(False):
            assert flushing_denormal()                  # disabled: the mode is left alone
    assert not flushing_denormal() and torch.tensor([1e-40]).mul(1.0).item() > 0.0


@pytest.mark.slow  # trains
def test_interrupted_and_resumed_run_ends_bit_identical(tmp_path):
    """3 steps per epoch; the run is killed at step 5 and resumed from step 4 (mid-epoch 2)."""
    torch.set_num_threads(1)
    straight = _trainer(tmp_path / "a")
    straight.fit()
    assert straight.step == 6 and (tmp_path / "a" / "best.pt").is_file()
    broken = _trainer(tmp_path / "b", checkpoint_every=2)
    assert broken.fit(stop_after=5)["interrupted"]
    ck = load_checkpoint(tmp_path / "b" / "last.pt")
    assert (ck["step"], ck["epoch"], ck["pos"]) == (4, 1, 1)  # saved mid-epoch
    resumed = _trainer(tmp_path / "b", checkpoint_every=2)
    resumed.fit(resume=tmp_path / "b" / "last.pt")
    assert resumed.step == 6
    assert _same_state(straight.module.state_dict(), resumed.module.state_dict())
    assert _same_state(straight.ema.shadow, resumed.ema.shadow)
    steps = [r["step"] for r in resumed.train_log.rows()]
    assert steps == [1, 2, 3, 4, 5, 6]  # the interrupted run's step 5 row was dropped on resume
    a_loss = [r["loss"] for r in straight.train_log.rows()]
    assert a_loss == [r["loss"] for r in resumed.train_log.rows()]
    vals = resumed.val_log.rows()
    assert [r["epoch"] for r in vals] == [0, 1] and all(math.isfinite(r["criterion"]) for r in vals)


def test_joint_criterion_is_the_sum_of_baseline_normalized_errors():
    model = {"l2_avg": 0.5, "iou_avg": 50.0}
    # 0.5 / 1.0 + (1 - 0.5) / (1 - 0.2) = 1.125
    assert joint_criterion(model, {"l2_avg": 1.0}, {"iou_avg": 20.0}) == pytest.approx(1.125)
    assert joint_criterion({"l2_avg": 1.0, "iou_avg": 20.0}, {"l2_avg": 1.0}, {"iou_avg": 20.0}) == 2.0
    assert joint_criterion({"l2_avg": 0.5, "iou_avg": math.nan}, {"l2_avg": 1.0}, {"iou_avg": 20.0}) == 0.5


# --------------------------------------------------------------------------- DDP
def per_sample_loss(outputs, batch, weights):
    """A loss that is a plain mean over samples, so b per rank x 2 ranks equals one batch of 2b."""
    parts = {"plan": ((outputs["traj"] - batch["traj"]) ** 2).mean(),
             "occ": nn.functional.binary_cross_entropy(outputs["occ"].clamp(1e-6, 1 - 1e-6), batch["occ"]),
             "flow": ((outputs["flow"] - batch["flow"]) ** 2).mean()}
    loss = parts["plan"] + parts["occ"] + parts["flow"]
    return loss, {k: v.detach() for k, v in parts.items()}


def _fit(out, batch_size, loss_fn=per_sample_loss, aug_cfg=None):
    tc = TrainConfig(batch_size=batch_size, epochs=1, log_every=1, seed=2)
    t = Trainer(CFG, tc, BatchDataset(8), None, out, aug_cfg=aug_cfg, collate_fn=collate, progress=False,
                loss_fn=loss_fn)
    t.fit()
    return t


def _ddp_worker(rank, port, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2",
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    t = _fit(os.path.join(out, "ddp"), batch_size=2)
    # The paper's loss (batch-coupled terms) with augmentation: replicas must still agree.
    full = _fit(os.path.join(out, "ddp_full"), batch_size=2, loss_fn=None, aug_cfg=AugmentConfig())
    torch.save({"state": t.module.state_dict(), "rows": t.train_log.rows() if rank == 0 else None,
                "steps": t.step, "full": full.module.state_dict()}, os.path.join(out, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_ddp_matches_one_process_over_the_same_global_batch(tmp_path):
    mp.spawn(_ddp_worker, args=(_free_port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert r0["steps"] == r1["steps"] == 2
    assert _same_state(r0["state"], r1["state"])  # replicas hold identical weights
    assert _same_state(r0["full"], r1["full"])
    torch.set_num_threads(1)
    single = _fit(tmp_path / "single", batch_size=4)
    # AdamW divides by sqrt(v): a gradient that is zero up to rounding (a conv bias in front of a
    # GroupNorm) turns summation-order noise into an update of up to one learning rate (2e-4) per
    # step in either direction, so over two steps the weights agree to 2 x lr, not to float
    # precision. The losses below, which depend on every weight, agree to 1e-5.
    for k, v in single.module.state_dict().items():
        assert torch.allclose(r0["state"][k], v, atol=2 * 2e-4, rtol=0), k
    ddp_loss = [r["loss"] for r in r0["rows"]]
    assert ddp_loss == pytest.approx([r["loss"] for r in single.train_log.rows()], rel=1e-5)
    assert os.listdir(tmp_path / "ddp") and (tmp_path / "ddp" / "last.pt").is_file()


@pytest.mark.slow  # trains
def test_exported_half_precision_weights_load_like_the_full_checkpoint(tmp_path):
    _fit(tmp_path / "run", batch_size=4)
    full, _ = model_from_checkpoint(tmp_path / "run" / "last.pt")
    slim_path = export_weights(tmp_path / "run" / "last.pt", tmp_path / "slim.pt")
    slim, cfg = model_from_checkpoint(slim_path)
    assert cfg == CFG and slim_path.stat().st_size < (tmp_path / "run" / "last.pt").stat().st_size / 2
    for (k, a), b in zip(full.state_dict().items(), slim.state_dict().values()):
        assert b.dtype == a.dtype and torch.allclose(a, b, atol=1e-3 * (1 + a.abs().max()), rtol=0), k


def test_retain_freed_memory_takes_effect_under_glibc():
    result = retain_freed_memory()
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert result is True
    else:
        assert result is False


def test_bf16_autocast_loss_stays_within_tolerance_of_float32():
    """The forward and loss of ``--bf16`` (bfloat16 autocast, float32 weights) track the float32 step."""
    from v2xwam_lite.losses import total_loss

    torch.manual_seed(0)
    model = V2XWAM(CFG).train()
    batch = random_batch(CFG, 2, torch.Generator().manual_seed(3))
    full, _ = total_loss(model(batch), batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half, parts = total_loss(model(batch), batch)
    assert all(p.dtype == torch.float32 for p in model.parameters())           # master weights stay float32
    assert torch.isfinite(half) and half.item() == pytest.approx(full.item(), rel=1e-2)


# --------------------------------------------------------------------------- run folders
SHORT = TrainConfig.lite().replace(batch_size=2, max_steps=1, log_every=1)  # one step on spd_folder


def _files(out) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def _old_run(out) -> dict:
    """A finished 6-step run of the tiny model in ``out`` (best.pt, last.pt, both logs); its files."""
    _trainer(out).fit()
    return _files(out)


@pytest.mark.slow  # trains
def test_train_refuses_a_folder_that_holds_another_run(spd_folder, tmp_path):
    out = tmp_path / "run"
    before = _old_run(out)
    with pytest.raises(RunExistsError) as err:
        train(spd_folder, out, CFG, SHORT, val_split=None, progress=False)
    text = str(err.value)
    assert f"{out} already holds a training run" in text
    assert "last.pt: step 6 of 6, model config tiny, written 2" in text and "best.pt: step " in text
    assert f"resume={out / 'last.pt'}" in text and "overwrite=True" in text
    assert _files(out) == before                             # nothing replaced, nothing appended


@pytest.mark.slow  # trains
def test_overwrite_replaces_the_old_runs_checkpoints_and_logs(spd_folder, tmp_path):
    out = tmp_path / "run"
    _old_run(out)
    summary = train(spd_folder, out, CFG, SHORT, val_split=None, progress=False, overwrite=True)
    assert summary["step"] == 1
    assert [r["step"] for r in summary["trainer"].train_log.rows()] == [1]
    assert len((out / "train_log.csv").read_text().splitlines()) == 2      # header and one row
    assert not (out / "val_log.jsonl").exists() and not (out / "val_log.csv").exists()
    assert load_checkpoint(out / "last.pt")["step"] == 1 and load_checkpoint(out / "best.pt")["step"] == 1


def test_logs_of_a_run_without_checkpoint_are_replaced_not_appended_to(spd_folder, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "train_log.jsonl").write_text("".join(json.dumps({"step": s, "loss": 9.0}) + "\n" for s in (1, 2)))
    (out / "train_log.csv").write_text("step,loss\n1,9.0\n2,9.0\n")
    summary = train(spd_folder, out, CFG, SHORT, val_split=None, progress=False)
    rows = summary["trainer"].train_log.rows()
    assert [r["step"] for r in rows] == [1] and rows[0]["loss"] != 9.0
    assert len((out / "train_log.csv").read_text().splitlines()) == 2


@pytest.mark.slow  # trains
def test_resume_from_another_folder_into_a_run_folder_is_refused(spd_folder, tmp_path):
    train(spd_folder, tmp_path / "a", CFG, SHORT, val_split=None, progress=False)
    before = _old_run(tmp_path / "b")
    with pytest.raises(RunExistsError, match="last.pt: step 6 of 6"):
        train(spd_folder, tmp_path / "b", resume=tmp_path / "a" / "last.pt", val_split=None, progress=False)
    assert _files(tmp_path / "b") == before


# --------------------------------------------------------------------------- resume rules
@pytest.fixture
def interrupted(tmp_path):
    """A 6-step run stopped after step 3, its last.pt written at step 2 (``_trainer`` settings)."""
    _trainer(tmp_path / "run", checkpoint_every=2).fit(stop_after=3)
    return tmp_path / "run" / "last.pt"


TC = TrainConfig(batch_size=2, epochs=2, log_every=1, seed=1)       # the recipe of _trainer


@pytest.mark.slow  # each case trains (interrupted)
@pytest.mark.parametrize("model, tc, aug, shown", [
    (CFG, TC.replace(lr=1e-3), AugmentConfig(), ["train.lr: stored 0.0002, requested 0.001"]),
    (CFG, TC.replace(seed=4, warmup_frac=0.5), AugmentConfig(),
     ["train.warmup_frac: stored 0.06, requested 0.5", "train.seed: stored 1, requested 4"]),
    (CFG.replace(tau_c=0.25), TC, AugmentConfig(), ["model.tau_c: stored 0.5, requested 0.25"]),
    (CFG, TC, None, ["augment: stored on, requested off"]),
    (CFG, TC.replace(batch_size=3), AugmentConfig(), ["train.batch_size: stored 2, requested 3",
                                                      "total_steps: stored 6, requested 4"]),
    (CFG, TC.replace(epochs=3), AugmentConfig(), ["train.epochs: stored 2, requested 3",
                                                  "total_steps: stored 6, requested 9"]),
])
def test_resume_with_settings_that_change_the_run_names_each_and_stops(interrupted, model, tc, aug, shown):
    before = interrupted.read_bytes()
    t = Trainer(model, tc, BatchDataset(6), BatchDataset(2, seed=9), interrupted.parent, aug_cfg=aug,
                collate_fn=collate, progress=False)
    with pytest.raises(ResumeMismatchError) as err:
        t.fit(resume=interrupted)
    assert all(s in str(err.value) for s in shown), str(err.value)
    assert [k for k, _, _ in err.value.differences] == [s.split(":")[0] for s in shown]
    assert t.step == 0 and interrupted.read_bytes() == before


@pytest.mark.slow  # trains
def test_resume_may_change_what_decides_when_to_stop_and_what_is_logged(interrupted, tmp_path):
    """patience, log_every, and epochs under a max_steps cap that keeps 6 steps: same weights as straight."""
    torch.set_num_threads(1)
    straight = _trainer(tmp_path / "straight")
    straight.fit()
    tc = TC.replace(epochs=5, max_steps=6, patience=20, log_every=2)
    resumed = Trainer(CFG, tc, BatchDataset(6), BatchDataset(2, seed=9), interrupted.parent,
                      collate_fn=collate, progress=False)
    resumed.fit(resume=interrupted)
    assert resumed.step == 6 and _same_state(straight.module.state_dict(), resumed.module.state_dict())
    assert [r["step"] for r in resumed.train_log.rows()] == [1, 2, 4, 6]


def test_train_checks_the_resume_settings_before_reading_any_data(interrupted, tmp_path):
    with pytest.raises(ResumeMismatchError, match="train.lr: stored 0.0002, requested 0.001"):
        train(tmp_path / "none", interrupted.parent, train_cfg=TC.replace(lr=1e-3), resume=interrupted)
    with pytest.raises(ResumeMismatchError, match=r"model.d_model: stored 32, requested 16.*tensors differ"):
        train(tmp_path / "none", interrupted.parent, CFG.replace(d_model=16), resume=interrupted)


def test_resume_from_a_weights_only_file_says_so(interrupted, tmp_path):
    slim = export_weights(interrupted, tmp_path / "slim.pt")
    with pytest.raises(NotResumableError, match=f"checkpoint {slim} cannot be resumed: it lacks optimizer"):
        _trainer(tmp_path / "run").fit(resume=slim)


def test_the_refusal_names_an_unreadable_checkpoint_and_a_config_off_the_presets(tmp_path):
    from v2xwam_lite.runs import check_run_folder, preset_name

    out = tmp_path / "run"
    out.mkdir()
    (out / "last.pt").write_bytes(b"half a checkpoint")
    with pytest.raises(RunExistsError, match=r"last.pt: unreadable \(checkpoint .*last.pt cannot be read"):
        check_run_folder(out)
    assert check_run_folder(out, overwrite=True) == [out / "last.pt"]
    assert check_run_folder(out, resume=out / "last.pt") == []                # continuing its own run
    assert preset_name(CFG) == "tiny" and preset_name(CFG.replace(d_model=16)) == "tiny with d_model=16"
