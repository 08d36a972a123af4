"""Checkpoint files: atomic save, checked load, float16 export, the configs a checkpoint stores.

A checkpoint written by :class:`v2xwam_lite.train.Trainer` is a dict with at least ``model``
(the raw weights), ``ema`` (``{"shadow": EMA weights, ...}``) and ``configs`` (the model,
train, augment and loss configs as dicts); a full one also holds the optimizer, scheduler,
counters and RNG states a resume needs. Building the model from one is
:func:`v2xwam_lite.evaluate.model_from_checkpoint`.

:func:`load_checkpoint` checks a file before it allocates or builds anything from it, and
names the file and the key in every refusal:

1. The zip archive (torch.save's format): its members may declare at most
   :data:`MAX_UNZIP_RATIO` times the file's size (torch.save stores members uncompressed, a
   ratio of 1; another zip tool's deflate of float weights stays far below 4) and at most
   :data:`MAX_CHECKPOINT_BYTES` in all, so a small file cannot make ``torch.load`` allocate much.
2. ``torch.load(weights_only=True)``, safe from torch 2.6 on (CVE-2025-32434; pyproject.toml
   requires it).
3. The stored configs: each section an object whose keys this version knows, each value of its
   field's type, finite, and the model's sizes within :data:`MODEL_LIMITS` (every other integer
   of the model config at most 4096).
4. The stored tensors: shaped as the model the stored config builds (built on the meta device,
   which allocates nothing), and finite.

:func:`atomic_torch_save` removes the temporary files that earlier saves of the same target
left when they were killed (see :func:`_stale_temporaries` for the rule).
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import re
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.overrides import TorchFunctionMode

from .config import AugmentConfig, GridConfig, LossWeights, ModelConfig, TrainConfig
from .model.wam import V2XWAM

try:                                    # POSIX advisory locks mark a temporary that is being written
    import fcntl
except ImportError:                     # pragma: no cover - not on Windows
    fcntl = None

CHECKPOINT_FORMAT = 1
MAX_UNZIP_RATIO = 4                     # declared uncompressed bytes per byte of the file, at most
MAX_CHECKPOINT_BYTES = 16 << 30         # declared uncompressed bytes of one checkpoint, at most
# (lowest, highest) accepted for the model sizes that set a run's memory. The grid, image, history,
# horizon and message sizes do not all show in the weights' shapes, so only these limits bound them;
# the paper preset uses a small fraction of each (d 256, 128 x 128 grid, 224 px, 64 x 64 message, T 10).
MODEL_LIMITS = {"grid.nx": (1, 1024), "grid.ny": (1, 1024), "img_size": (8, 2048), "history": (1, 64),
                "horizon": (1, 64), "msg_height": (1, 1024), "msg_width": (1, 1024), "d_model": (1, 4096),
                "heads": (1, 64), "n_latents": (1, 4096), "modes": (1, 64), "bev_in": (1, 64),
                "corr_radius": (0, 16), "token_patch": (1, 256), "ms_depth": (1, 8)}
_MODEL_INT_MAX = 4096
_SECTIONS = {"model": ModelConfig, "train": TrainConfig, "augment": AugmentConfig, "loss": LossWeights}


class CheckpointMismatchError(ValueError):
    """A checkpoint's tensors do not fit the model built from the requested config."""


def _pid_alive(pid: int) -> bool:
    """Is ``pid`` a running process here (POSIX; a process of another user counts as running)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):  # not a process id at all
        return False
    return True


def _unlocked(path: Path) -> bool:
    """Can an exclusive lock on ``path`` be taken now (no live writer holds it)?"""
    try:
        with open(path, "rb") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
    except OSError:
        return False


def _stale_temporaries(path: Path) -> list[Path]:
    """Temporary files of ``path`` left by saves that were killed (SIGKILL, power loss).

    The rule: a file in the same folder named exactly ``.{name}.tmp-{pid}`` (what
    :func:`atomic_torch_save` writes), whose pid is not this process and not a running process,
    and on which no process holds the lock that every save holds while it writes (this covers a
    writer in another pid namespace sharing the folder). A file of another target, another name,
    or a live or locked writer is left alone. POSIX only: elsewhere nothing is removed.
    """
    if os.name != "posix" or fcntl is None:
        return []
    pattern = re.compile(rf"\.{re.escape(path.name)}\.tmp-(\d+)")
    out = []
    with contextlib.suppress(OSError):
        for p in path.parent.iterdir():
            m = pattern.fullmatch(p.name)
            if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))) and _unlocked(p):
                out.append(p)
    return out


def atomic_torch_save(obj, path) -> Path:
    """``torch.save`` to a temporary file in the same folder, fsync, then ``os.replace``.

    A crash at any point leaves either the old file or the new one at ``path``, never a
    truncated file. The temporary ``.{name}.tmp-{pid}`` is locked while it is written; the
    temporaries that killed saves of the same target left are removed first
    (:func:`_stale_temporaries`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in _stale_temporaries(path):
        with contextlib.suppress(OSError):
            stale.unlink()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            if fcntl is not None:
                fcntl.flock(f, fcntl.LOCK_EX)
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


def _check_archive(path: Path) -> None:
    """The zip members' declared sizes fit the file (see the module docstring, step 1)."""
    size = path.stat().st_size
    try:
        with zipfile.ZipFile(path) as z:
            declared = sum(info.file_size for info in z.infolist())
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as e:
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint (not a whole zip archive, "
                         f"the format torch.save writes: {e})") from None
    limit = min(MAX_UNZIP_RATIO * size + (1 << 20), MAX_CHECKPOINT_BYTES)
    if declared > limit:
        raise ValueError(f"checkpoint {path}: its zip members declare {declared} bytes uncompressed in a "
                         f"{size}-byte file, more than the {limit} it may declare ({MAX_UNZIP_RATIO}x its "
                         f"size + 1 MiB, at most {MAX_CHECKPOINT_BYTES >> 30} GiB; torch.save stores members "
                         "uncompressed); refused before reading them")


def _check_value(default, value, key: str, source: str, limits=None) -> None:
    """One stored config value against its field's default type (and ``limits`` for integers)."""
    def bad(what):
        raise ValueError(f"{source}: key '{key}' {what}, got {value!r}")

    if isinstance(default, bool):
        if not isinstance(value, bool):
            bad("must be true or false")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            bad("must be an integer")
        if limits is not None and not limits[0] <= value <= limits[1]:
            word = "more" if value > limits[1] else "less"
            raise ValueError(f"{source}: key '{key}' is {value}, {word} than this version accepts "
                             f"({limits[0]} to {limits[1]}); refused before building a model")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            bad("must be a finite number")
    elif isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or len(value) > 1024:
            bad("must be a list of numbers")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad("must be a list of finite numbers")


def _check_section(cls, values, key: str, source: str) -> None:
    """A stored config section: an object of known fields with values of the right types."""
    if not isinstance(values, dict):
        raise ValueError(f"{source}: key '{key}' must be an object of {cls.__name__} values, "
                         f"got {type(values).__name__}")
    defaults = cls()
    names = {f.name for f in dataclasses.fields(cls)}
    model = key.startswith("configs.model")
    for name, value in values.items():
        sub = f"{key}.{name}"
        if name not in names:
            raise ValueError(f"{source}: key '{sub}' is not a {cls.__name__} field in this version of "
                             "v2xwam_lite (the checkpoint comes from another version)")
        default = getattr(defaults, name)
        if isinstance(default, GridConfig):
            _check_section(GridConfig, value, sub, source)
            continue
        field = sub.removeprefix("configs.model.")
        limits = MODEL_LIMITS.get(field, (0, _MODEL_INT_MAX)) if model else None
        _check_value(default, value, sub, source, limits)


def _check_configs(configs, source: str) -> None:
    if not isinstance(configs, dict):
        raise ValueError(f"{source}: key 'configs' must be an object of config sections, "
                         f"got {type(configs).__name__}")
    for name, cls in _SECTIONS.items():
        if name not in configs:
            if name == "augment":
                continue
            raise ValueError(f"{source}: key 'configs.{name}' is missing")
        if name == "augment" and configs[name] is None:
            continue
        _check_section(cls, configs[name], f"configs.{name}", source)


def _check_tensors(state, key: str, source: str) -> dict:
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{source}: key '{key}' must be an object of tensors")
    for name, v in state.items():
        if v.is_floating_point() or v.is_complex():
            bad = int((~torch.isfinite(v)).sum())
            if bad:
                raise ValueError(f"{source}: tensor '{key}.{name}' holds {bad} non-finite value"
                                 f"{'s' if bad > 1 else ''} (NaN or infinity)")
    return state


def check_checkpoint(ckpt: dict, source: str = "checkpoint") -> None:
    """Check a loaded checkpoint's configs and tensors (the module docstring, steps 3 and 4).

    Raises:
        ValueError naming ``source`` and the key; :class:`CheckpointMismatchError` when the
        tensors do not fit the model the stored config builds.
    """
    _check_configs(ckpt["configs"], source)
    ema = ckpt.get("ema")
    if not isinstance(ema, dict) or "shadow" not in ema:
        raise ValueError(f"{source}: key 'ema.shadow' (the EMA weights evaluation uses) is missing")
    states = {"model": _check_tensors(ckpt["model"], "model", source),
              "ema.shadow": _check_tensors(ema["shadow"], "ema.shadow", source)}
    try:
        cfg = configs_from_checkpoint(ckpt)[0]
        shapes = model_shapes(cfg)
    except Exception as e:  # a combination of values the model does not build from
        raise ValueError(f"{source}: its stored model config does not build a model ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    for key, state in states.items():
        bad = _shape_mismatches(shapes, state)
        if bad:
            raise CheckpointMismatchError(f"{source}: its stored model config does not fit its own tensors "
                                          f"(key '{key}'; {_differ(bad)})")


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a checkpoint written by the trainer (or :func:`export_weights`); errors name the file.

    The archive, the stored configs and the stored tensors are checked before anything is built
    from them (the module docstring lists the checks).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    _check_archive(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint "
                         f"({type(e).__name__})") from e
    if not isinstance(ckpt, dict) or "model" not in ckpt or "configs" not in ckpt:
        raise ValueError(f"checkpoint {path} is not a v2xwam_lite checkpoint (no 'model'/'configs' keys)")
    check_checkpoint(ckpt, f"checkpoint {path}")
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


# --------------------------------------------------------------------------- model shapes
_FACTORIES = (torch.empty, torch.zeros, torch.ones, torch.full, torch.tensor, torch.as_tensor, torch.eye,
              torch.randn, torch.rand, torch.arange, torch.linspace, torch.logspace)
_ON_CPU = (torch.arange, torch.linspace, torch.logspace)
_ARITHMETIC = {"mul", "add", "sub", "div", "__mul__", "__rmul__", "__add__", "__radd__", "__sub__",
               "__rsub__", "__truediv__", "__rtruediv__"}


class _ShapesOnly(TorchFunctionMode):
    """Build modules for their tensor shapes alone: nothing of the parameters' size is allocated.

    Factories make meta tensors; in-place initializers on a meta tensor do nothing; arithmetic on
    meta tensors returns a meta tensor of the broadcast shape. ``torch.device("meta")`` gives the
    same shapes, but its kernels for random initialization and arithmetic are Python references
    that import torch._dynamo and sympy on first use (2-3 s). ``arange`` and its kin stay on the
    CPU: the model builds its token grid with them, sized by the grid :data:`MODEL_LIMITS` bound.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        name = getattr(func, "__name__", "")
        if func in _FACTORIES and kwargs.get("device") is None:
            if func in (torch.randn, torch.rand):
                return torch.empty(*args, dtype=kwargs.get("dtype"), device="meta")
            kwargs["device"] = "cpu" if func in _ON_CPU else "meta"
            return func(*args, **kwargs)
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)]
        if tensors and tensors[0].is_meta and name.endswith("_") and not name.startswith("__"):
            return tensors[0]
        if name in _ARITHMETIC and len(args) == 2 and not kwargs and any(t.is_meta for t in tensors):
            shape = np.broadcast_shapes(*(tuple(t.shape) for t in tensors))
            return torch.empty(shape, dtype=torch.result_type(*args), device="meta")
        return func(*args, **kwargs)


def model_shapes(cfg: ModelConfig) -> dict[str, tuple]:
    """Name -> shape of every tensor in ``V2XWAM(cfg).state_dict()``, without allocating them."""
    try:
        with _ShapesOnly():
            model = V2XWAM(cfg)
    except Exception:  # an operation the shape-only build does not cover: the plain meta device
        with torch.device("meta"):
            model = V2XWAM(cfg)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def _shape_mismatches(own: dict, state: dict) -> list[str]:
    out = [f"{k}: checkpoint {tuple(v.shape)} vs model {own[k]}"
           for k, v in state.items() if k in own and tuple(v.shape) != own[k]]
    out += [f"{k}: missing in checkpoint" for k in own if k not in state]
    out += [f"{k}: not in model" for k in state if k not in own]
    return out


def state_mismatches(model: nn.Module, state: dict) -> list[str]:
    """Compact descriptions of the tensors in which ``state`` and ``model`` disagree."""
    return _shape_mismatches({k: tuple(v.shape) for k, v in model.state_dict().items()}, state)


def _differ(bad: list[str], limit: int = 3) -> str:
    """"N tensors differ: " and the first ``limit`` of them, then how many more there are."""
    more = f"; ... and {len(bad) - limit} more" if len(bad) > limit else ""
    return f"{len(bad)} tensors differ: " + "; ".join(bad[:limit]) + more


def mismatch_message(bad: list[str], source: str = "checkpoint", limit: int = 3) -> str:
    """One line naming the first ``limit`` differing tensors and how many more there are."""
    return f"{source} was trained with another model config ({_differ(bad, limit)})"


def load_model_state(model: nn.Module, state: dict, source="checkpoint") -> None:
    """``load_state_dict`` that, on any mismatch, raises one error listing the differing tensors."""
    bad = state_mismatches(model, state)
    if bad:
        raise CheckpointMismatchError(mismatch_message(bad, source))
    model.load_state_dict(state)
