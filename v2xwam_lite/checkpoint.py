"""Checkpoint files: atomic save, checked load, float16 export, the configs a checkpoint stores.

A checkpoint written by :class:`v2xwam_lite.train.Trainer` is a dict with at least ``model``
(the raw weights), ``ema`` (``{"shadow": EMA weights, ...}``) and ``configs`` (the model,
train, augment and loss configs as dicts); a full one also holds the optimizer, scheduler,
counters and RNG states a resume needs. Building the model from one is
:func:`v2xwam_lite.evaluate.model_from_checkpoint`.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path

import torch
from torch import nn

from .config import AugmentConfig, LossWeights, ModelConfig, TrainConfig

CHECKPOINT_FORMAT = 1


class CheckpointMismatchError(ValueError):
    """A checkpoint's tensors do not fit the model built from the requested config."""


def atomic_torch_save(obj, path) -> Path:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``.

    A crash at any point leaves either the old file or the new one at ``path``, never a
    truncated file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    with contextlib.suppress(OSError):  # make the rename itself durable (POSIX)
        fd = os.open(path.parent, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    return path


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a checkpoint written by the trainer (or :func:`export_weights`); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint "
                         f"({type(e).__name__})") from e
    if not isinstance(ckpt, dict) or "model" not in ckpt or "configs" not in ckpt:
        raise ValueError(f"checkpoint {path} is not a v2xwam_lite checkpoint (no 'model'/'configs' keys)")
    return ckpt


def export_weights(src, dst, half: bool = True) -> Path:
    """Write a small inference checkpoint: the EMA weights (float16 if ``half``) and the configs.

    The result loads with :func:`v2xwam_lite.evaluate.model_from_checkpoint` like a full one
    (weights are cast back to float32 on load) but has no optimizer, scheduler or RNG state, so
    it cannot be resumed. Written atomically.
    """
    ck = load_checkpoint(src)
    weights = {k: (v.half() if half and v.is_floating_point() else v) for k, v in ck["ema"]["shadow"].items()}
    slim = {"model": weights, "ema": {"shadow": weights}, "configs": ck["configs"],
            "step": ck.get("step"), "epoch": ck.get("epoch"), "exported_from": Path(src).name}
    return atomic_torch_save(slim, dst)


def configs_from_checkpoint(ckpt: dict):
    """(ModelConfig, TrainConfig, AugmentConfig or None, LossWeights) stored in a checkpoint."""
    c = ckpt["configs"]
    aug = AugmentConfig.from_dict(c["augment"]) if c.get("augment") is not None else None
    return (ModelConfig.from_dict(c["model"]), TrainConfig.from_dict(c["train"]), aug,
            LossWeights.from_dict(c["loss"]))


def state_mismatches(model: nn.Module, state: dict) -> list[str]:
    """Compact descriptions of the tensors in which ``state`` and ``model`` disagree."""
    own = model.state_dict()
    out = [f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(own[k].shape)}"
           for k, v in state.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    out += [f"{k}: missing in checkpoint" for k in own if k not in state]
    out += [f"{k}: not in model" for k in state if k not in own]
    return out


def mismatch_message(bad: list[str], source: str = "checkpoint", limit: int = 3) -> str:
    """One line naming the first ``limit`` differing tensors and how many more there are."""
    more = f"; ... and {len(bad) - limit} more" if len(bad) > limit else ""
    return (f"{source} was trained with another model config ({len(bad)} tensors differ: "
            + "; ".join(bad[:limit]) + more + ")")


def load_model_state(model: nn.Module, state: dict, source="checkpoint") -> None:
    """``load_state_dict`` that, on any mismatch, raises one error listing the differing tensors."""
    bad = state_mismatches(model, state)
    if bad:
        raise CheckpointMismatchError(mismatch_message(bad, source))
    model.load_state_dict(state)
