"""Parameter counts, message size and FLOPs of one training step of each preset (``v2xwam-lite info``).

The FLOPs are counted with :class:`torch.utils.flop_counter.FlopCounterMode` on real tensors: one
forward pass, the loss and the backward pass on a random batch of the batch contract.
"""
from __future__ import annotations

from torch.utils.flop_counter import FlopCounterMode

from .contract import random_batch
from .geometry import BEVGrid
from .losses import total_loss
from .model.comm import config_message_nbytes
from .model.wam import V2XWAM
from .runtime import move_batch


def preset_info(name: str, cfg, batch_size: int = 8, flops: bool = True, exact: bool = False) -> dict:
    """Parameter counts and forward+backward FLOPs of one training step of a preset."""
    model = V2XWAM(cfg)
    world = sum(p.numel() for p in model.world_parameters())
    row = {"preset": name, "params": sum(p.numel() for p in model.parameters()), "world_params": world,
           "message_bytes": config_message_nbytes(cfg),
           "bytes_per_s": config_message_nbytes(cfg) * cfg.comm_hz}
    if flops:
        measured_b = batch_size if (exact or name != "paper") else 1
        row["flops_per_step"] = step_flops(model, cfg, measured_b) * batch_size / measured_b
        row["flops_batch_measured"] = measured_b
    return row


def step_flops(model, cfg, batch_size: int) -> float:
    """FLOPs of forward + loss + backward at ``batch_size`` (torch.utils.flop_counter, real tensors)."""
    batch = random_batch(cfg, batch_size, agents=4, valid_fraction=1.0)
    batch = move_batch(batch, next(model.parameters()).device)
    with FlopCounterMode(display=False) as counter:
        loss, _ = total_loss(model(batch), batch, grid=BEVGrid(cfg.grid))
        loss.backward()
    model.zero_grad(set_to_none=True)
    return float(counter.get_total_flops())


def format_info(rows: list[dict], batch_size: int) -> str:
    """The ``info`` table of :func:`preset_info` rows, one line per preset."""
    lines = [f"{'preset':8} {'params':>12} {'world params':>13} {'message B':>10} {'B/s':>9} "
             f"{'GFLOP/step (fwd+bwd, batch ' + str(batch_size) + ')':>36}"]
    for r in rows:
        fl = "--" if "flops_per_step" not in r else f"{r['flops_per_step'] / 1e9:,.1f}" + (
            "" if r["flops_batch_measured"] == batch_size
            else f" (batch {r['flops_batch_measured']} x {batch_size})")
        lines.append(f"{r['preset']:8} {r['params']:>12,} {r['world_params']:>13,} {r['message_bytes']:>10,} "
                     f"{r['bytes_per_s']:>9,.0f} {fl:>36}")
    return "\n".join(lines)
