"""Run folders: what a new training run may replace, and which settings a resumed run may change.

:func:`v2xwam_lite.train.train` applies both before it reads any data, except the schedule length
(it depends on the data), which :meth:`v2xwam_lite.train.Trainer.resume_from` checks.

Run folder. A run writes ``best.pt``, ``last.pt`` and the logs ``train_log.{csv,jsonl}`` and
``val_log.{csv,jsonl}`` (:data:`RUN_FILES`). A run that does not continue the one in its folder
(no resume, or a resume from a checkpoint in another folder) refuses a folder that holds a
``best.pt`` or ``last.pt`` (:class:`RunExistsError`, naming each checkpoint's step, model config and
time) unless asked to overwrite: then the old checkpoints and logs are removed when the new run
starts. Logs without any checkpoint (a run killed before its first save: there is nothing to
continue) are removed as well, so the new run's logs never continue another run's rows.

Resume. A resumed run must compute what the interrupted one would have: every setting that
changes a step must equal the stored one (:func:`resume_differences`): every model config field,
every loss weight, the augmentation config (None: none), and every TrainConfig field except
:data:`RESUME_MAY_CHANGE`, which decide when to stop, what is logged and how data is loaded
(``epochs``, ``max_steps``, ``patience``, ``num_workers``, ``log_every``). ``epochs`` and
``max_steps`` may change only while the schedule length (total steps, which the batch size and
the data also set) stays the same: the warm-up + cosine schedule is fixed when a run starts, so a
longer one would not continue the same run (train longer with a new run in another folder). The
call's own options (device, progress, checkpoint interval, cache, data folder, split names) may
change. Any other difference raises :class:`ResumeMismatchError` listing (key, stored, requested).
"""
from __future__ import annotations

import time
from pathlib import Path

from .checkpoint import CheckpointMismatchError, configs_from_checkpoint, load_checkpoint, model_shapes
from .config import ModelConfig

CHECKPOINTS = ("last.pt", "best.pt")
LOGS = ("train_log.csv", "train_log.jsonl", "val_log.csv", "val_log.jsonl")
RUN_FILES = CHECKPOINTS + LOGS
RESUME_MAY_CHANGE = ("epochs", "max_steps", "patience", "num_workers", "log_every")
# what a resume reads besides the configs (Trainer.state); a weights-only file lacks them
RESUME_KEYS = ("model", "ema", "optimizer", "scheduler", "step", "epoch", "pos", "total_steps",
               "best_criterion", "bad_epochs", "baselines", "world_size", "rng")
_SHOWN = 8                               # differences named in a message, then a count


class RunExistsError(FileExistsError):
    """The output folder holds another run's checkpoints; ``found`` describes them in words."""

    def __init__(self, out_dir, found: str):
        self.out_dir, self.found = Path(out_dir), found
        super().__init__(f"{self.out_dir} already holds a training run ({found}); continue it with "
                         f"resume={self.out_dir / 'last.pt'}, write to another out_dir, or replace it with "
                         "overwrite=True (its checkpoints and logs are removed)")


class ResumeMismatchError(CheckpointMismatchError):
    """A resume asks for settings the checkpoint was not made with (see the module docstring).

    Attributes:
        path: the checkpoint. differences: ``(key, stored, requested)`` for each differing setting.
    """

    def __init__(self, path, differences: list[tuple], tensors: list[str] | None = None):
        self.path, self.differences = Path(path), list(differences)
        shown = "; ".join(f"{k}: stored {_show(s)}, requested {_show(r)}" for k, s, r in differences[:_SHOWN])
        more = f"; ... and {len(differences) - _SHOWN} more" if len(differences) > _SHOWN else ""
        if any(k == "total_steps" for k, _, _ in differences):
            more += ("; total_steps is the length of the lr schedule, set by epochs, max_steps, the "
                     "batch size and the data")
        weights = ""
        if tensors:
            cut = f"; ... and {len(tensors) - 3} more" if len(tensors) > 3 else ""
            weights = (f"; its weights do not fit either ({len(tensors)} tensors differ: "
                       f"{'; '.join(tensors[:3])}{cut})")
        super().__init__(f"checkpoint {path} was made with other settings than this run asks for "
                         f"({shown}{more}){weights}; a resumed run must compute what the interrupted one "
                         "would have: resume with the stored values, or start a new run in another folder")


class NotResumableError(ValueError):
    """A checkpoint without the optimizer, scheduler and counters a resume needs (weights only)."""


def _show(value) -> str:
    return "none" if value is None else str(value)


def _flat(cfg, prefix: str) -> dict:
    """``{prefix.field: value}`` of a config dataclass, nested configs as ``prefix.field.sub``."""
    out = {}
    for k, v in cfg.to_dict().items():
        if isinstance(v, dict):
            out.update({f"{prefix}.{k}.{kk}": vv for kk, vv in v.items()})
        else:
            out[f"{prefix}.{k}"] = tuple(v) if isinstance(v, list) else v
    return out


def _section_differences(stored, requested, prefix: str, skip=()) -> list[tuple]:
    if stored is None or requested is None:
        return [] if stored is requested else [(prefix, "off" if stored is None else "on",
                                                "off" if requested is None else "on")]
    a, b = _flat(stored, prefix), _flat(requested, prefix)
    return [(k, a.get(k), b.get(k)) for k in dict.fromkeys([*a, *b])
            if k.split(".")[1] not in skip and a.get(k) != b.get(k)]


def check_resumable(ckpt: dict, path) -> None:
    """Raise :class:`NotResumableError` when ``ckpt`` lacks what a resume reads (:data:`RESUME_KEYS`)."""
    missing = [k for k in RESUME_KEYS if k not in ckpt]
    if missing:
        raise NotResumableError(f"checkpoint {path} cannot be resumed: it lacks {', '.join(missing)} (a "
                                "weights-only file, such as export_weights writes); resume from the run's "
                                "last.pt, or start a new run")


def resume_differences(ckpt: dict, **requested) -> list[tuple]:
    """``(key, stored, requested)`` of each setting that differs from ``ckpt``'s and may not (module doc).

    Args:
        ckpt: a loaded checkpoint. requested: any of ``model`` (ModelConfig), ``train``
            (TrainConfig), ``augment`` (AugmentConfig or None: no augmentation), ``loss``
            (LossWeights); only the sections given are compared.
    Returns:
        in the order model, train, augment, loss; keys such as ``train.lr`` or ``model.grid.nx``.
    """
    stored = dict(zip(("model", "train", "augment", "loss"), configs_from_checkpoint(ckpt)))
    out = []
    for name in ("model", "train", "augment", "loss"):
        if name in requested:
            skip = RESUME_MAY_CHANGE if name == "train" else ()
            out += _section_differences(stored[name], requested[name], name, skip)
    return out


def schedule_differences(ckpt: dict, train_cfg, total_steps: int) -> list[tuple]:
    """The epochs/max_steps changes and the total-steps change, when the schedule length differs."""
    if "total_steps" not in ckpt or ckpt["total_steps"] == total_steps:   # (a weights-only file: no schedule)
        return []
    old = configs_from_checkpoint(ckpt)[1]
    out = [(f"train.{k}", getattr(old, k), getattr(train_cfg, k)) for k in ("epochs", "max_steps")
           if getattr(old, k) != getattr(train_cfg, k)]
    return out + [("total_steps", ckpt.get("total_steps"), total_steps)]


def tensor_differences(cfg: ModelConfig, state: dict) -> list[str]:
    """The tensors of ``state`` whose shapes the model of ``cfg`` does not have (built on no memory)."""
    try:
        own = model_shapes(cfg)
    except Exception:  # a config the model does not build from: its settings are named all the same
        return []
    out = [f"{k}: checkpoint {tuple(v.shape)} vs model {own[k]}"
           for k, v in state.items() if k in own and tuple(v.shape) != own[k]]
    out += [f"{k}: missing in checkpoint" for k in own if k not in state]
    return out + [f"{k}: not in model" for k in state if k not in own]


def check_resume(ckpt: dict, path, **requested) -> None:
    """Raise :class:`ResumeMismatchError` for any :func:`resume_differences`, then :func:`check_resumable`."""
    differences = resume_differences(ckpt, **requested)
    if differences:
        model = requested.get("model")
        tensors = tensor_differences(model, ckpt["model"]) if model is not None else None
        raise ResumeMismatchError(path, differences, tensors)
    check_resumable(ckpt, path)


# --------------------------------------------------------------------------- run folders
def continues_in(out_dir, resume) -> bool:
    """Does resuming from ``resume`` continue the run of ``out_dir`` (the checkpoint lies in it)?"""
    if resume is None:
        return False
    return Path(resume).resolve().parent == Path(out_dir).resolve()


def previous_run(out_dir, resume=None) -> list[Path]:
    """The files of another run in ``out_dir`` that a run resuming from ``resume`` would replace."""
    out_dir = Path(out_dir)
    if continues_in(out_dir, resume):
        return []
    return [out_dir / name for name in RUN_FILES if (out_dir / name).is_file()]


def preset_name(cfg: ModelConfig) -> str:
    """The preset's name (``tiny``), else the nearest preset and what differs (``lite with d_model=96``)."""
    best = None
    for name in ("paper", "lite", "tiny"):
        mine, ref = _flat(cfg, "model"), _flat(ModelConfig.preset(name), "model")
        diff = [f"{k.removeprefix('model.')}={v}" for k, v in mine.items() if v != ref.get(k)]
        if not diff:
            return name
        if best is None or len(diff) < len(best[1]):
            best = (name, diff)
    name, diff = best
    more = f" and {len(diff) - 3} more changes" if len(diff) > 3 else ""
    return f"{name} with {', '.join(diff[:3])}{more}"


def describe_checkpoint(path: Path) -> str:
    """``last.pt: step 6 of 6, model config tiny, written 2025-01-02 10:11:12`` (or why it is unreadable)."""
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(path.stat().st_mtime))
    try:
        ck = load_checkpoint(path)
        cfg = configs_from_checkpoint(ck)[0]
    except (ValueError, OSError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        return f"{path.name}: unreadable ({reason}), written {when}"
    total = f" of {ck['total_steps']}" if isinstance(ck.get("total_steps"), int) else ""
    return f"{path.name}: step {ck.get('step')}{total}, model config {preset_name(cfg)}, written {when}"


def check_run_folder(out_dir, resume=None, overwrite: bool = False) -> list[Path]:
    """The files a new run in ``out_dir`` removes when it starts; refuses another run's checkpoints.

    Raises:
        RunExistsError: ``out_dir`` holds ``best.pt`` or ``last.pt`` of a run that this one does
            not continue, and ``overwrite`` is False.
    """
    found = previous_run(out_dir, resume)
    checkpoints = [p for p in found if p.name in CHECKPOINTS]
    if checkpoints and not overwrite:
        raise RunExistsError(out_dir, "; ".join(describe_checkpoint(p) for p in checkpoints))
    return found
