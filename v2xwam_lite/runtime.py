"""Where a run executes: device, DistributedDataParallel set-up, data order, RNG state, batches.

A leaf module (it imports nothing of ours), shared by the trainer, the evaluation and the
studies. Under ``torchrun --nproc_per_node=N`` the process group is described by ``RANK``,
``WORLD_SIZE`` and ``LOCAL_RANK``; gloo serves CPU runs, nccl GPU runs.
"""
from __future__ import annotations

import ctypes
import os
import random
import sys
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DistributedSampler


# --------------------------------------------------------------------------- distributed
@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in a (possibly single-process) job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_type: str) -> DistInfo:
    """Join the process group that ``torchrun`` describes in ``RANK``/``WORLD_SIZE`` (if any).

    Args:
        device_type: "cpu" (gloo backend) or "cuda" (nccl backend).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    info = DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        if device_type == "cuda":
            torch.cuda.set_device(info.local_rank)
        dist.init_process_group("nccl" if device_type == "cuda" else "gloo")
    return info


def barrier(info: DistInfo) -> None:
    """Wait for every rank (a no-op in a single-process job)."""
    if info.enabled:
        dist.barrier()


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


# --------------------------------------------------------------------------- device
def resolve_device(name: str | None = None, info: DistInfo | None = None) -> torch.device:
    """``None``/"auto": CUDA when present, else CPU; under DDP on CUDA, ``cuda:LOCAL_RANK``."""
    if name is None or (isinstance(name, str) and name == "auto"):
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device {name!r} is not a torch device (use cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but CUDA is not available")
        if info is not None and info.enabled:
            dev = torch.device("cuda", info.local_rank)
    return dev


def move_batch(batch: dict, device: torch.device) -> dict:
    """Tensors of a collated batch to ``device`` (``meta`` and other values untouched)."""
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
            for k, v in batch.items()}


def flushing_denormal() -> bool:
    """Whether this thread's CPU float arithmetic flushes subnormal numbers to zero now."""
    return bool((torch.tensor([1e-40], dtype=torch.float32) * 1.0).item() == 0.0)


@contextmanager
def flush_denormal(enabled: bool = True):
    """Flush subnormal floats to zero (``torch.set_flush_denormal``) inside the block, then restore
    the previous mode; ``enabled=False`` changes nothing."""
    before = flushing_denormal()
    if enabled:
        torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if enabled:
            torch.set_flush_denormal(before)


def retain_freed_memory() -> bool:
    """Let glibc's malloc keep freed memory for reuse instead of handing it back to the OS.

    Raises glibc's mmap and trim thresholds (``mallopt``), so the full-grid tensors of a
    training step reuse the process's already mapped memory instead of fresh pages (the
    effect is measured by ``benchmarks/train_throughput.py``; see benchmarks/README.md).
    Affects the whole process. Returns False, changing nothing, where the C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_threshold, limit = -1, -3, 2 ** 31 - 1  # malloc.h; mallopt takes an int
    return bool(mallopt(m_mmap_threshold, limit)) and bool(mallopt(m_trim_threshold, limit))


# --------------------------------------------------------------------------- data order
class ResumableSampler(DistributedSampler):
    """``DistributedSampler`` (seeded, ``set_epoch``) that can start part-way into an epoch.

    The permutation of epoch ``e`` comes from ``torch.Generator().manual_seed(seed + e)``;
    ``skip`` drops the first samples of this rank's share, so a resume replays exactly the
    batches an uninterrupted run would still see. Works with ``num_replicas=1``.
    """

    def __init__(self, dataset, num_replicas=1, rank=0, shuffle=True, seed=0, drop_last=False):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle,
                         seed=seed, drop_last=drop_last)
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        super().set_epoch(epoch)
        self.skip = int(skip)

    def __iter__(self):
        return iter(list(super().__iter__())[self.skip:])

    def __len__(self) -> int:
        return max(0, self.num_samples - self.skip)


# --------------------------------------------------------------------------- RNG
def rng_state(aug_gen: torch.Generator | None) -> dict:
    """Python, NumPy, torch (and CUDA) and augmentation RNG states of this process."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {"python": random.getstate(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": pos,
                       "has_gauss": has_gauss, "gauss": gauss},
             "torch": torch.get_rng_state(),
             "augment": aug_gen.get_state() if aug_gen is not None else None}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict, aug_gen: torch.Generator | None) -> None:
    """Inverse of :func:`rng_state`."""
    random.setstate(_as_tuple(state["python"]))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["gauss"]))
    torch.set_rng_state(state["torch"])
    if aug_gen is not None and state.get("augment") is not None:
        aug_gen.set_state(state["augment"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuple(x):
    return tuple(_as_tuple(v) for v in x) if isinstance(x, (list, tuple)) else x


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
