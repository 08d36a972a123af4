"""The training recipe of Sec. 4.1.2: AdamW groups, warm-up + cosine, clipping, EMA, early stop.

One :class:`Trainer` runs on CPU, on one GPU, or under ``torchrun --nproc_per_node=N``
(DistributedDataParallel; gloo on CPU, nccl on GPU; detected from ``RANK``/``WORLD_SIZE``,
see :mod:`v2xwam_lite.runtime`).

Reproducibility contract: on CPU, a run that is interrupted and resumed from ``last.pt``
ends with bit-identical weights to an uninterrupted run. That holds because

* the data order of epoch ``e`` is a permutation drawn from a generator seeded with
  ``seed + e`` (:class:`~v2xwam_lite.runtime.ResumableSampler`), so a mid-epoch resume skips
  the batches already seen and replays the rest in the same order;
* the checkpoint holds every piece of mutable state: weights, EMA, AdamW moments, the
  scheduler, the step/epoch/position counters, the early-stop state, and the Python, NumPy,
  torch and augmentation RNG states of every rank.

Model selection (the paper: "a joint validation criterion that accounts for both planning
and future-world prediction quality") uses :func:`v2xwam_lite.evaluate.joint_criterion`.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from .checkpoint import (
    CHECKPOINT_FORMAT,
    atomic_torch_save,
    configs_from_checkpoint,
    load_checkpoint,
    load_model_state,
    state_mismatches,
)
from .config import AugmentConfig, LossWeights, ModelConfig, TrainConfig
from .data import EmptySplitError, SPDDataset, collate
from .data.augment import augment_batch
from .evaluate import joint_criterion, validation_metrics
from .geometry import BEVGrid
from .losses import total_loss
from .model.wam import V2XWAM
from .runs import (  # the errors are importable from here too, where train() raises them
    NotResumableError,  # noqa: F401
    ResumeMismatchError,
    RunExistsError,  # noqa: F401
    check_resumable,
    check_resume,
    check_run_folder,
    resume_differences,
    schedule_differences,
)
from .runtime import (
    ResumableSampler,
    barrier,
    flush_denormal,
    init_distributed,
    move_batch,
    resolve_device,
    retain_freed_memory,
    rng_state,
    seed_everything,
    set_rng_state,
)


# --------------------------------------------------------------------------- lr schedule
class WarmupCosine:
    """Linear warm-up over the first ``warmup_frac`` of the steps, then cosine decay to 0 (Sec. 4.1.2).

    ``factor(s)`` multiplies each group's base lr at optimizer step ``s`` (0-based):
    ``(s + 1) / W`` for ``s < W``, then ``0.5 (1 + cos(pi (s - W) / (S - W)))``, with
    ``W = max(1, ceil(warmup_frac * S))`` warm-up steps out of ``S`` in total.
    A callable object (not a lambda) so that ``LambdaLR.state_dict`` stores it.
    """

    def __init__(self, total_steps: int, warmup_frac: float):
        if total_steps < 1:
            raise ValueError(f"total_steps must be >= 1, got {total_steps}")
        self.total_steps = int(total_steps)
        self.warmup_steps = max(1, math.ceil(warmup_frac * total_steps))

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        span = max(1, self.total_steps - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / span)
        return 0.5 * (1.0 + math.cos(math.pi * progress))


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with two groups: world-model parameters (lr x world_lr_mult, wd 5e-4) and the rest (Sec. 4.1.2).

    Args:
        model: a module with ``world_parameters()`` (the unwrapped :class:`V2XWAM`).
    Returns:
        AdamW whose ``param_groups[0]`` is "base" and ``param_groups[1]`` is "world".
    """
    world = [p for p in model.world_parameters() if p.requires_grad]
    world_ids = {id(p) for p in world}
    base = [p for p in model.parameters() if p.requires_grad and id(p) not in world_ids]
    groups = [
        {"params": base, "lr": cfg.lr, "weight_decay": cfg.weight_decay, "name": "base"},
        {"params": world, "lr": cfg.lr * cfg.world_lr_mult, "weight_decay": cfg.world_weight_decay,
         "name": "world"},
    ]
    return torch.optim.AdamW(groups, lr=cfg.lr)


def build_scheduler(optimizer, total_steps: int, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """The same warm-up + cosine factor for both groups."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(total_steps, cfg.warmup_frac))


# --------------------------------------------------------------------------- EMA
class EMA:
    """Exponential moving average of the weights (decay 0.999, Sec. 4.1.2).

    After the ``n``-th update (n = 1, 2, ...) every floating-point tensor follows
    ``shadow <- d_n * shadow + (1 - d_n) * param`` with ``d_n = decay`` (the paper), or,
    with the opt-in ``warmup``, ``d_n = min(decay, (1 + n) / (10 + n))``. The warm-up is not
    given in the paper; it serves short CPU runs: with a fixed 0.999 the weights of a
    200-step run are still 0.999^200 = 82% the random initialization. Integer buffers are copied.
    """

    def __init__(self, model: nn.Module, decay: float = 0.999, warmup: bool = False):
        self.decay, self.warmup, self.updates = float(decay), bool(warmup), 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def decay_at(self, n: int) -> float:
        """The decay used by the n-th update (1-based)."""
        return min(self.decay, (1.0 + n) / (10.0 + n)) if self.warmup else self.decay

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay_at(self.updates)
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.is_floating_point():
                s.mul_(d).add_(v.detach().to(s.dtype), alpha=1.0 - d)
            else:
                s.copy_(v)

    def copy_to(self, model: nn.Module) -> None:
        model.load_state_dict(self.shadow)

    @contextlib.contextmanager
    def applied(self, model: nn.Module):
        """Temporarily load the EMA weights into ``model`` (restored on exit)."""
        backup = {k: v.detach().clone() for k, v in model.state_dict().items()}
        self.copy_to(model)
        try:
            yield model
        finally:
            model.load_state_dict(backup)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "warmup": self.warmup, "updates": self.updates,
                "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay, self.warmup, self.updates = state["decay"], state["warmup"], state["updates"]
        for k, v in state["shadow"].items():
            self.shadow[k].copy_(v)


# --------------------------------------------------------------------------- logs
class RunLog:
    """Append-only CSV + JSON-lines logs (``train_log.*`` per logged step, ``val_log.*`` per epoch).

    The CSV header is fixed by the first row; later keys that were not in it are kept in
    the JSON lines only. :meth:`truncate` drops rows past a step (used by ``--resume``).
    """

    def __init__(self, out_dir, name: str):
        self.csv_path = Path(out_dir) / f"{name}.csv"
        self.jsonl_path = Path(out_dir) / f"{name}.jsonl"

    def write(self, row: dict) -> None:
        row = {k: _plain(v) for k, v in row.items()}
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        header = self._header()
        with open(self.csv_path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=header or list(row), extrasaction="ignore")
            if header is None:
                w.writeheader()
            w.writerow(row)

    def _header(self):
        if not self.csv_path.exists() or self.csv_path.stat().st_size == 0:
            return None
        with open(self.csv_path, newline="") as f:
            return next(csv.reader(f))

    def rows(self) -> list[dict]:
        """The JSON-lines rows; a line cut short by a killed process is left out."""
        if not self.jsonl_path.exists():
            return []
        out = []
        for line in self.jsonl_path.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def truncate(self, step: int) -> None:
        """Keep only the rows with ``row["step"] <= step`` (both files, each replaced atomically)."""
        kept = [r for r in self.rows() if r.get("step", 0) <= step]
        buf = io.StringIO()
        if kept:
            w = csv.DictWriter(buf, fieldnames=list(kept[0]), extrasaction="ignore")
            w.writeheader()
            w.writerows(kept)
        for path, text in ((self.jsonl_path, "".join(json.dumps(r) + "\n" for r in kept)),
                           (self.csv_path, buf.getvalue())):
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            with open(tmp, "w", newline="") as f:
                f.write(text)
            os.replace(tmp, path)  # a kill here leaves the old or the new file, never a half-written one


def _plain(v):
    if isinstance(v, torch.Tensor):
        return v.item() if v.numel() == 1 else v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _default_loss(cfg: ModelConfig):
    """:func:`v2xwam_lite.losses.total_loss` on the config's grid (its drivable lookup needs the grid)."""
    return partial(total_loss, grid=BEVGrid(cfg.grid))


# --------------------------------------------------------------------------- trainer
class Trainer:
    """Trains a :class:`V2XWAM` with the Sec. 4.1.2 recipe and writes ``out_dir``.

    ``out_dir`` receives ``last.pt`` (every ``checkpoint_every`` steps and at each epoch end),
    ``best.pt`` (lowest :func:`joint_criterion`), ``train_log.{csv,jsonl}`` and
    ``val_log.{csv,jsonl}``.

    Args:
        model_cfg, train_cfg, loss_weights: configs (stored in every checkpoint).
        train_set, val_set: datasets of single samples (the batch contract before collate).
        aug_cfg: training augmentations; ``None`` trains without augmentation.
        device: "cpu", "cuda", "cuda:1" or None (CUDA when present).
        bf16: bfloat16 autocast of forward and loss (CUDA only).
        checkpoint_every: also write ``last.pt`` every N optimizer steps (0: epoch ends only).
        progress: tqdm bar; None follows ``TQDM_DISABLE``.
        model, loss_fn, collate_fn, augment_fn: injectable parts (defaults: V2XWAM(model_cfg),
            losses.total_loss, data.collate, data.augment.augment_batch).
        evaluate_fn: ``f(model, loader, cfg=, device=, baselines=) -> {"model": m, "cv": m,
            "extrapolate": m}`` flat metric tables; ``baselines`` False means the baseline
            entries may be None (they are computed once, at the first validation).
            Default: :func:`v2xwam_lite.evaluate.validation_metrics`.
    """

    def __init__(self, model_cfg: ModelConfig, train_cfg: TrainConfig, train_set: Dataset,
                 val_set: Dataset | None, out_dir, *, aug_cfg: AugmentConfig | None = AugmentConfig(),
                 loss_weights: LossWeights = LossWeights(), device=None, bf16: bool = False,
                 checkpoint_every: int = 0, progress: bool | None = None, model: nn.Module | None = None,
                 loss_fn=None, collate_fn=None, augment_fn=None, evaluate_fn=None):
        self.model_cfg, self.cfg, self.aug_cfg, self.loss_weights = (model_cfg, train_cfg, aug_cfg,
                                                                     loss_weights)
        self.out_dir = Path(out_dir)
        self.checkpoint_every, self.bf16 = int(checkpoint_every), bool(bf16)
        self.dist = init_distributed(resolve_device(device).type)
        self.device = resolve_device(device, self.dist)
        if self.device.type == "cpu":
            retain_freed_memory()
        if self.bf16 and self.device.type != "cuda":
            raise ValueError("--bf16 needs a CUDA device (bfloat16 autocast is used on CUDA only)")
        self.progress = (os.environ.get("TQDM_DISABLE", "0") in ("", "0")) if progress is None else progress
        self.progress = self.progress and self.dist.is_main
        self.loss_fn = loss_fn or _default_loss(model_cfg)
        self.collate_fn = collate_fn or collate
        self.augment_fn = augment_fn or (augment_batch if aug_cfg is not None else None)
        self.evaluate_fn = evaluate_fn or validation_metrics
        self.train_set, self.val_set = train_set, val_set
        seed_everything(train_cfg.seed)  # the same initialization on every rank
        self._build_model(model)
        seed_everything(train_cfg.seed + self.dist.rank)  # then per-rank streams (dropout, ...)
        self._build_data()
        self._build_optim()
        self.step = self.epoch = self.pos = self.bad_epochs = 0
        self.best = math.inf
        self.baselines = None
        self.validated_step = -1  # step of the latest validation (its val_log row precedes later checkpoints)
        self.last_val: dict | None = None
        if self.dist.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self.train_log, self.val_log = RunLog(self.out_dir, "train_log"), RunLog(self.out_dir, "val_log")

    # ----- construction
    def _build_model(self, model):
        if model is None:
            model = V2XWAM(self.model_cfg)
        self.module = model.to(self.device)
        self.model = self.module
        if self.dist.enabled:  # DDP broadcasts rank 0's weights, so the EMA starts after it
            ids = [self.device.index] if self.device.type == "cuda" else None
            # find_unused_parameters: ablation switches leave some submodules without gradient.
            self.model = nn.parallel.DistributedDataParallel(self.module, device_ids=ids,
                                                             find_unused_parameters=True)
        self.ema = EMA(self.module, self.cfg.ema_decay, warmup=self.cfg.ema_warmup)

    def _build_data(self):
        n_rank = math.ceil(len(self.train_set) / self.dist.world_size)
        if n_rank == 0:
            raise ValueError("the training set has no samples")
        drop_last = n_rank >= self.cfg.batch_size  # equal-sized steps when the data allows
        self.sampler = ResumableSampler(self.train_set, self.dist.world_size, self.dist.rank,
                                        shuffle=True, seed=self.cfg.seed)
        self.loader = DataLoader(self.train_set, batch_size=self.cfg.batch_size, sampler=self.sampler,
                                 num_workers=self.cfg.num_workers, collate_fn=self.collate_fn,
                                 drop_last=drop_last, pin_memory=self.device.type == "cuda")
        per_epoch = self.sampler.num_samples
        self.steps_per_epoch = per_epoch // self.cfg.batch_size if drop_last else math.ceil(
            per_epoch / self.cfg.batch_size)
        self.aug_gen = torch.Generator().manual_seed(self.cfg.seed * 7919 + self.dist.rank)

    def _build_optim(self):
        total = self.steps_per_epoch * self.cfg.epochs
        if self.cfg.max_steps > 0:
            total = min(total, self.cfg.max_steps)
        self.total_steps = total
        self.optimizer = build_optimizer(self.module, self.cfg)
        self.scheduler = build_scheduler(self.optimizer, total, self.cfg)

    # ----- one optimizer step
    def train_step(self, batch: dict) -> tuple[torch.Tensor, dict, float]:
        """Augment, forward, loss, backward, clip, AdamW, scheduler, EMA. Returns (loss, parts, grad_norm)."""
        self.model.train()
        batch = move_batch(batch, self.device)
        if self.augment_fn is not None:
            batch = self.augment_fn(batch, self.aug_cfg, self.aug_gen)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            outputs = self.model(batch)
            loss, parts = self.loss_fn(outputs, batch, self.loss_weights)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {loss.item()} at step {self.step} "
                                     f"(parts: { {k: float(v) for k, v in parts.items()} })")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.module.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.module)
        return loss.detach(), parts, float(grad_norm)

    # ----- loop
    def fit(self, resume=None, stop_after: int | None = None) -> dict:
        """Train until ``epochs``, ``max_steps`` or early stopping.

        Args:
            resume: a ``last.pt`` to continue from (bit-exact on CPU).
            stop_after: return as soon as the global step reaches this value, without
                saving (simulates an interruption; the schedule is unchanged).
        Returns:
            summary dict: step, epoch, best criterion, stopped_early, paths.
        """
        # On CPU, subnormal floats are flushed to zero while training: a trained lite model's step ran
        # 1.07x faster with it (benchmarks/train_throughput.py --speed-options --ckpt), where bf16 autocast
        # and channels-last were slower on a CPU without bfloat16 units. The previous mode is restored.
        with flush_denormal(self.device.type == "cpu"):
            return self._fit(resume, stop_after)

    def _fit(self, resume, stop_after) -> dict:
        """:meth:`fit`'s loop."""
        if resume is not None:
            self.resume_from(resume)
        bar = self._bar()
        stopped_early, t_log, n_log = False, time.perf_counter(), 0
        while self.step < self.total_steps and self.epoch < self.cfg.epochs and not stopped_early:
            self.sampler.set_epoch(self.epoch, skip=self.pos * self.cfg.batch_size)
            for batch in self.loader:
                loss, parts, gnorm = self.train_step(batch)
                self.step, self.pos, n_log = self.step + 1, self.pos + 1, n_log + 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss.item():.3f}", lr=f"{self.scheduler.get_last_lr()[0]:.2e}")
                if self.step % max(1, self.cfg.log_every) == 0 or self.step == self.total_steps:
                    rate = n_log * self.cfg.batch_size * self.dist.world_size / (time.perf_counter() - t_log)
                    self._log_step(loss, parts, gnorm, rate)
                    t_log, n_log = time.perf_counter(), 0
                if stop_after is not None and self.step >= stop_after:
                    return self._summary(stopped_early, interrupted=True)
                if self.checkpoint_every and self.step % self.checkpoint_every == 0:
                    self.save("last.pt")
                if self.step >= self.total_steps:
                    break
            stopped_early = self._end_epoch()
        if bar is not None:
            bar.close()
        return self._summary(stopped_early)

    def _end_epoch(self) -> bool:
        """Validate with the EMA weights, keep best.pt, update early stopping, write last.pt."""
        complete = self.pos >= self.steps_per_epoch
        crit = self.validate()
        improved = crit < self.best or math.isinf(self.best)  # the first validation always counts
        self.best = min(self.best, crit)
        self.bad_epochs = 0 if improved else self.bad_epochs + 1
        if complete:
            self.epoch, self.pos = self.epoch + 1, 0
        if improved:
            self.save("best.pt")
        self.save("last.pt")
        return self.bad_epochs >= self.cfg.patience

    def validate(self) -> float:
        """Joint criterion of the EMA model on the validation set (rank 0 computes, all ranks get it)."""
        crit = [math.nan]
        if self.dist.is_main:
            if self.val_set is None or len(self.val_set) == 0:
                crit = [-float(self.step)]  # no validation data: the newest weights count as best
            else:
                crit = [self._validate_main()]
        if self.dist.enabled:
            dist.broadcast_object_list(crit, src=0)
        self.validated_step = self.step
        return float(crit[0])

    def _validate_main(self) -> float:
        loader = DataLoader(self.val_set, batch_size=self.cfg.batch_size, shuffle=False,
                            num_workers=self.cfg.num_workers, collate_fn=self.collate_fn)
        with self.ema.applied(self.module):
            m = self.evaluate_fn(self.module, loader, cfg=self.model_cfg, device=self.device,
                            baselines=self.baselines is None)
        if self.baselines is None:
            self.baselines = {"cv": m["cv"], "extrapolate": m["extrapolate"]}
        crit = joint_criterion(m["model"], self.baselines["cv"], self.baselines["extrapolate"])
        row = {"step": self.step, "epoch": self.epoch, "criterion": crit, **m["model"],
               "cv_l2_avg": self.baselines["cv"]["l2_avg"],
               "extrapolate_iou_avg": self.baselines["extrapolate"]["iou_avg"]}
        self.val_log.write(row)
        self.last_val = row
        return crit

    def _log_step(self, loss, parts, gnorm, rate):
        keys = sorted(parts)
        vals = torch.stack([loss.float()] + [torch.as_tensor(parts[k], dtype=torch.float32,
                                                             device=loss.device).detach() for k in keys])
        if self.dist.enabled:  # the logged loss is the mean over ranks, as a global batch would give
            dist.all_reduce(vals)
            vals /= self.dist.world_size
        if not self.dist.is_main:
            return
        lrs = self.scheduler.get_last_lr()
        row = {"step": self.step, "epoch": self.epoch, "lr": lrs[0], "lr_world": lrs[1],
               "loss": vals[0].item(), **{k: v.item() for k, v in zip(keys, vals[1:])},
               "grad_norm": gnorm, "samples_per_s": rate}
        self.train_log.write(row)

    def _bar(self):
        if not self.progress:
            return None
        return tqdm(total=self.total_steps, initial=self.step, desc="train", unit="step", dynamic_ncols=True)

    def _summary(self, stopped_early, interrupted=False) -> dict:
        return {"step": self.step, "epoch": self.epoch, "total_steps": self.total_steps,
                "best_criterion": self.best, "stopped_early": stopped_early, "interrupted": interrupted,
                "last_validation": self.last_val, "out_dir": str(self.out_dir),
                "best": str(self.out_dir / "best.pt"), "last": str(self.out_dir / "last.pt")}

    def close(self) -> None:
        """Leave the process group (DDP runs); the trainer's state stays readable."""
        if self.dist.enabled and dist.is_initialized():
            dist.destroy_process_group()

    # ----- checkpoints
    def state(self, rng: list) -> dict:
        """Everything a resume needs (see the module docstring)."""
        return {"format": CHECKPOINT_FORMAT, "model": self.module.state_dict(), "ema": self.ema.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "step": self.step, "epoch": self.epoch, "pos": self.pos, "total_steps": self.total_steps,
                "best_criterion": self.best, "bad_epochs": self.bad_epochs, "baselines": self.baselines,
                "validated_step": self.validated_step,
                "world_size": self.dist.world_size, "rng": rng,
                # the shuffle generator of epoch e is torch.Generator().manual_seed(seed + e)
                "sampler": {"seed": self.cfg.seed, "epoch": self.epoch,
                            "skip": self.pos * self.cfg.batch_size},
                "configs": {"model": self.model_cfg.to_dict(), "train": self.cfg.to_dict(),
                            "augment": self.aug_cfg.to_dict() if self.aug_cfg is not None else None,
                            "loss": self.loss_weights.to_dict()}}

    def save(self, name: str) -> Path | None:
        """Write ``out_dir/name`` atomically on rank 0; the other ranks wait at a barrier."""
        rng = [rng_state(self.aug_gen)]
        if self.dist.enabled:
            rng = [None] * self.dist.world_size
            dist.all_gather_object(rng, rng_state(self.aug_gen))
        path = None
        if self.dist.is_main:
            path = atomic_torch_save(self.state(rng), self.out_dir / name)
        barrier(self.dist)
        return path

    def resume_from(self, path) -> None:
        """Restore every piece of state saved by :meth:`save` (see the module docstring).

        Raises:
            NotResumableError: a weights-only checkpoint. ResumeMismatchError: this trainer's configs
                or schedule length differ from the checkpoint's where a resume may not change them
                (the rule: :mod:`v2xwam_lite.runs`); nothing is restored.
        """
        ckpt = load_checkpoint(path, map_location=self.device)
        differences = resume_differences(ckpt, model=self.model_cfg, train=self.cfg, augment=self.aug_cfg,
                                         loss=self.loss_weights)
        differences += schedule_differences(ckpt, self.cfg, self.total_steps)
        if differences:
            raise ResumeMismatchError(path, differences, state_mismatches(self.module, ckpt["model"]))
        check_resumable(ckpt, path)
        load_model_state(self.module, ckpt["model"], source=f"checkpoint {path}")
        self.ema.load_state_dict(ckpt["ema"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.step, self.epoch, self.pos = ckpt["step"], ckpt["epoch"], ckpt["pos"]
        self.best, self.bad_epochs, self.baselines = (ckpt["best_criterion"], ckpt["bad_epochs"],
                                                      ckpt["baselines"])
        # a checkpoint written at an epoch's last step but before its validation must drop that
        # validation's row (a run killed in between validates again on resume)
        self.validated_step = ckpt.get("validated_step", self.step)
        self._restore_rng(path, ckpt)
        if self.dist.is_main:
            self.train_log.truncate(self.step)
            self.val_log.truncate(self.validated_step)
        barrier(self.dist)

    def _restore_rng(self, path, ckpt):
        if ckpt["world_size"] == self.dist.world_size:
            set_rng_state(ckpt["rng"][self.dist.rank], self.aug_gen)
            return
        if self.pos != 0:
            raise ValueError(f"checkpoint {path} stopped mid-epoch with {ckpt['world_size']} processes; "
                             f"resume it with the same number of processes (now {self.dist.world_size})")
        # At an epoch boundary another world size can continue, with fresh per-rank RNG streams.
        seed_everything(self.cfg.seed + 1000 * self.epoch + self.dist.rank)


# --------------------------------------------------------------------------- entry point
_DEFAULT_AUGMENT = AugmentConfig()      # train()'s default: the stored augmentation when resuming
def build_datasets(data_root, model_cfg: ModelConfig, train_split="train", val_split="val", cache_dir=None,
                   split_file=None, strict: bool = False):
    """SPDDataset for training and validation over any SPD-layout folder.

    ``split_file``: the cooperative split JSON to read the splits from, when it is not
    ``cooperative-split-data-spd.json`` inside ``data_root`` (the real V2X-Seq-SPD ships without it).
    ``strict``: a missing calibration, cloud, image or label file raises instead of skipping its sample.
    """
    kw = dict(cache_dir=cache_dir, split_file=split_file, strict=strict)
    train_set = SPDDataset.from_config(model_cfg, data_root, train_split, **kw)
    if len(train_set) == 0:
        raise EmptySplitError(f"split {train_split!r} of {data_root} has no samples (each needs "
                              f"{model_cfg.history} history and {model_cfg.horizon} future keyframes)")
    val_set = SPDDataset.from_config(model_cfg, data_root, val_split, **kw) if val_split else None
    return train_set, val_set


def train(data_root, out_dir, model_cfg: ModelConfig | None = None, train_cfg: TrainConfig | None = None,
          aug_cfg: AugmentConfig | None = _DEFAULT_AUGMENT, loss_weights: LossWeights | None = None, *,
          device=None, bf16: bool = False, resume=None, checkpoint_every: int = 0,
          progress: bool | None = None, train_split: str = "train", val_split: str = "val",
          cache_dir=None, split_file=None, strict: bool = False, overwrite: bool = False) -> dict:
    """Train V2X-WAM on an SPD-layout folder; see :class:`Trainer`. Returns its summary dict.

    Without ``train_cfg``, the paper model trains with the paper recipe ``TrainConfig()`` and any
    other model with ``TrainConfig.lite()`` (the same recipe with the EMA warm-up of short runs).
    ``split_file``, ``strict``: see :func:`build_datasets`.

    Run folder (the rule: :mod:`v2xwam_lite.runs`): ``out_dir`` may not hold the ``best.pt`` or
    ``last.pt`` of a run that this one does not continue; :class:`~v2xwam_lite.runs.RunExistsError`
    names each (step, model config, time written) and the ways on. With ``overwrite``, that run's
    checkpoints and logs are removed when training starts (after the data is indexed). Logs without
    any checkpoint are removed in any case, so a new run's logs never continue another run's rows.

    Resume: ``resume`` is a full checkpoint (``last.pt``) to continue from; a run continues its own
    folder when the checkpoint lies in ``out_dir``. The configs not given are the checkpoint's
    (``aug_cfg`` left at its default too); those given must agree with the stored ones in every
    setting that changes what a step computes: every model config field, every loss weight, the
    augmentation config, and every TrainConfig field except ``epochs``, ``max_steps``, ``patience``,
    ``num_workers`` and ``log_every``; ``epochs`` and ``max_steps`` may change only while the
    schedule length (total steps) stays the same. Otherwise
    :class:`~v2xwam_lite.runs.ResumeMismatchError` (a
    :class:`~v2xwam_lite.checkpoint.CheckpointMismatchError`) lists each key with its stored and
    requested value, before any data is read (the schedule length, which needs the data, is
    checked when the trainer resumes); a weights-only checkpoint raises
    :class:`~v2xwam_lite.runs.NotResumableError`.
    """
    replaced = check_run_folder(out_dir, resume, overwrite)
    if resume is not None:
        ckpt = load_checkpoint(resume)
        given = {k: v for k, v in (("model", model_cfg), ("train", train_cfg), ("loss", loss_weights))
                 if v is not None}
        if aug_cfg is not _DEFAULT_AUGMENT:
            given["augment"] = aug_cfg
        check_resume(ckpt, resume, **given)
        ck_model, ck_train, ck_aug, ck_loss = configs_from_checkpoint(ckpt)
        model_cfg, train_cfg = model_cfg or ck_model, train_cfg or ck_train
        loss_weights = loss_weights or ck_loss
        aug_cfg = ck_aug if aug_cfg is _DEFAULT_AUGMENT else aug_cfg
    model_cfg = model_cfg or ModelConfig.lite()
    train_cfg = train_cfg or (TrainConfig() if model_cfg == ModelConfig.paper() else TrainConfig.lite())
    train_set, val_set = build_datasets(data_root, model_cfg, train_split, val_split, cache_dir, split_file,
                                        strict)
    trainer = Trainer(model_cfg, train_cfg, train_set, val_set, out_dir, aug_cfg=aug_cfg,
                      loss_weights=loss_weights or LossWeights(), device=device, bf16=bf16,
                      checkpoint_every=checkpoint_every, progress=progress)
    if trainer.dist.is_main:
        for path in replaced:   # another run's files (see above): this run's own start empty
            path.unlink(missing_ok=True)
    try:
        summary = trainer.fit(resume=resume)
    finally:
        trainer.close()
    summary["trainer"] = trainer
    return summary
