"""Training throughput of the lite and paper presets, and how close it comes to the machine's peak.

For each preset: samples/s of full training steps (forward, loss, backward, clipping, AdamW,
on a random batch of the contract's shapes), the step's FLOPs (torch.utils.flop_counter),
the achieved FLOP/s, and that as a fraction of the FLOP/s of a large float32 matmul measured
in the same run. Then a torch.profiler table of one lite step (top operators by self time).
The lite preset is timed twice, first with the C library's default allocation and then after
:func:`~v2xwam_lite.runtime.retain_freed_memory` (as the trainer runs on CPU), with the ratio.

    python benchmarks/train_throughput.py                 # lite batch 8, paper batch 2, 3 steps each
    python benchmarks/train_throughput.py --steps 5 --json out.json
    python benchmarks/train_throughput.py --speed-options --widths 1 2 4 [--compile]

``--speed-options`` times the lite step at each width of the sizing study (``benchmarks/sizing.py``:
the narrow widths of ``ModelConfig.lite()`` times 1, 2, 4) in float32, under bfloat16 autocast
(float32 master weights), with the model and its BEV inputs in channels-last layout, with
subnormal floats flushed to zero, and, with ``--compile``, after ``torch.compile`` (its warm-up
reported apart), each as a ratio to float32 measured in the same run, and each step's FLOP/s as a
fraction of both a float32 (2048^2) and a bfloat16 (1024^2) matmul. The losses of the first
float32 and bfloat16 steps are printed side by side.

Timings on a shared machine are noisy; the matmul reference is taken in the same run so the
fraction is comparable across machines.
"""
from __future__ import annotations

import argparse
import json
import time

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile

from v2xwam_lite import ModelConfig, TrainConfig
from v2xwam_lite.checkpoint import load_checkpoint, load_model_state
from v2xwam_lite.cli import step_flops
from v2xwam_lite.contract import random_batch
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.losses import total_loss
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.runtime import move_batch, retain_freed_memory
from v2xwam_lite.train import build_optimizer


def matmul_flops_per_s(n: int = 2048, repeats: int = 5, device="cpu", dtype=torch.float32) -> float:
    """FLOP/s of an n x n matmul in ``dtype`` (2 n^3 FLOPs), best of ``repeats``."""
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    a @ b  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        if a.is_cuda:
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best


def make_step(cfg: ModelConfig, batch: dict, variant: str = "fp32", state: dict | None = None):
    """A closure running one full training step of a fresh model (or of ``state``'s weights) on ``batch``.

    ``variant``: "fp32"; "bf16" (bfloat16 autocast of forward and loss, float32 weights);
    "channels_last" (model and BEV inputs in channels-last layout); "flush_denormal" (float32 with
    subnormal numbers flushed to zero, ``torch.set_flush_denormal``); "compile" (``torch.compile``).
    """
    torch.set_flush_denormal(variant == "flush_denormal")
    torch.manual_seed(0)
    model = V2XWAM(cfg)
    if state is not None:
        load_model_state(model, state, source="--ckpt")
    model = model.to(batch["bev_ego"].device)
    opt = build_optimizer(model, TrainConfig())
    grid = BEVGrid(cfg.grid)
    if variant == "channels_last":
        model = model.to(memory_format=torch.channels_last)
        batch = {k: v.contiguous(memory_format=torch.channels_last) if k.startswith("bev") and v.dim() == 4
                 else v for k, v in batch.items()}
    forward = torch.compile(model) if variant == "compile" else model
    autocast = variant == "bf16"

    def step():
        with torch.autocast(batch["bev_ego"].device.type, dtype=torch.bfloat16, enabled=autocast):
            loss, _ = total_loss(forward(batch), batch, grid=grid)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), 2.0)
        opt.step()
        return loss

    return model, step


def measure(name: str, batch_size: int, steps: int, device, peak: float) -> dict:
    cfg = ModelConfig.preset(name)
    batch = move_batch(random_batch(cfg, batch_size, agents=4, valid_fraction=1.0), device)
    model, step = make_step(cfg, batch)
    step()  # warm-up (allocations, first-call overheads)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    sec = sorted(times)[len(times) // 2]  # median step
    flops = step_flops(model, cfg, batch_size)  # forward + loss + backward (AdamW's
                                                # elementwise work not counted)
    return {"preset": name, "batch": batch_size, "step_s": sec, "samples_per_s": batch_size / sec,
            "gflop_per_step": flops / 1e9, "achieved_gflop_s": flops / sec / 1e9,
            "fraction_of_matmul": flops / sec / peak, "params": sum(p.numel() for p in model.parameters())}


def speed_options(widths, variants, batch_size: int, steps: int, device, peaks: dict,
                  state: dict | None = None) -> list[dict]:
    """Median step time of every variant at every width, with its ratio to float32 (same run).

    ``state``: trained weights to start every variant from (a trained model's small values can be
    subnormal, which a fresh one's are not); only for a single width that fits them.
    """
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from sizing import lite_width

    rows = []
    for w in widths:
        cfg = lite_width(w)
        batch = move_batch(random_batch(cfg, batch_size, agents=4, valid_fraction=1.0), device)
        flops = step_flops(V2XWAM(cfg).to(device), cfg, batch_size)
        base = None
        for v in variants:
            model, step = make_step(cfg, batch, v, state)
            t = time.perf_counter()
            first = float(step())                      # warm-up; for compile, the compilation
            warm = time.perf_counter() - t
            times = []
            for _ in range(steps):
                t = time.perf_counter()
                step()
                times.append(time.perf_counter() - t)
            sec = sorted(times)[len(times) // 2]
            base = sec if v == "fp32" else base
            row = {"width": w, "variant": v, "step_s": sec, "warmup_s": warm, "first_loss": first,
                   "vs_fp32": (base / sec) if base else float("nan"), "gflop_per_step": flops / 1e9,
                   **{f"fraction_of_{k}_matmul": flops / sec / p for k, p in peaks.items()}}
            rows.append(row)
            print(f"x{w} {v:13} {sec:.3f} s/step ({row['vs_fp32']:.2f}x fp32 speed), warm-up {warm:.1f} s, "
                  f"first loss {first:.5f}, {100 * row['fraction_of_fp32_matmul']:.1f}% of the fp32 and "
                  f"{100 * row['fraction_of_bf16_matmul']:.1f}% of the bf16 matmul", flush=True)
    return rows


def profile_step(batch_size: int, device, rows: int = 15) -> str:
    """torch.profiler table of one lite training step, sorted by self CPU time."""
    cfg = ModelConfig.lite()
    batch = move_batch(random_batch(cfg, batch_size, agents=4, valid_fraction=1.0), device)
    _, step = make_step(cfg, batch)
    step()
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        step()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=3, help="timed steps per preset (after one warm-up)")
    p.add_argument("--lite-batch", type=int, default=8, help="lite batch size (default 8, the paper's)")
    p.add_argument("--paper-batch", type=int, default=2,
                   help="paper batch size (default 2: batch 8 is minutes on CPU)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--no-paper", action="store_true", help="skip the paper preset")
    p.add_argument("--json", default=None, help="write the numbers to this file")
    p.add_argument("--speed-options", action="store_true",
                   help="time float32, bf16 autocast and channels-last (and --compile) at each --widths")
    p.add_argument("--widths", type=int, nargs="+", default=[1, 2, 4], help="sizing widths (--speed-options)")
    p.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of warm-up)")
    p.add_argument("--ckpt", default=None,
                   help="--speed-options: start every variant from this checkpoint's trained weights "
                        "(one --widths value that fits them) instead of a fresh model")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    peak = matmul_flops_per_s(device=device)
    # 1024^2 for bfloat16: a CPU without bfloat16 units (no AMX or AVX512-BF16) emulates it ~50x slower
    peak_bf16 = matmul_flops_per_s(1024, 3, device=device, dtype=torch.bfloat16)
    print(f"device {device} ({torch.backends.cpu.get_cpu_capability()}), {torch.get_num_threads()} threads; "
          f"matmul: 2048^2 float32 {peak / 1e9:.1f} GFLOP/s, 1024^2 bfloat16 {peak_bf16 / 1e9:.1f} GFLOP/s "
          f"({peak_bf16 / peak:.2f}x)")
    if args.speed_options:
        retain_freed_memory()                          # as the trainer runs on CPU
        variants = ["fp32", "bf16", "channels_last", "flush_denormal"] + (["compile"] if args.compile else [])
        state = load_checkpoint(args.ckpt)["model"] if args.ckpt else None
        if state is not None and len(args.widths) != 1:
            p.error("--ckpt needs exactly one --widths value, the checkpoint's")
        rows = speed_options(args.widths, variants, args.lite_batch, args.steps, device,
                             {"fp32": peak, "bf16": peak_bf16}, state)
        result = {"matmul_gflop_s": peak / 1e9, "matmul_bf16_gflop_s": peak_bf16 / 1e9,
                  "threads": torch.get_num_threads(), "ckpt": args.ckpt, "speed_options": rows}
        if args.json:
            with open(args.json, "w") as f:
                json.dump(result, f, indent=2)
        return result
    default_alloc = measure("lite", args.lite_batch, args.steps, device, peak)
    retained = retain_freed_memory()
    runs = [("lite", args.lite_batch)] + ([] if args.no_paper else [("paper", args.paper_batch)])
    rows = [measure(n, b, args.steps, device, peak) for n, b in runs]
    if retained:
        print(f"lite step with freed memory retained (as the trainer runs): {rows[0]['step_s']:.2f} s "
              f"vs {default_alloc['step_s']:.2f} s with the default allocation "
              f"({default_alloc['step_s'] / rows[0]['step_s']:.2f}x)")
    for r in rows:
        print(f"{r['preset']:6} batch {r['batch']:2d}: {r['step_s']:.2f} s/step, {r['samples_per_s']:.2f} "
              f"samples/s, {r['gflop_per_step']:.1f} GFLOP/step, {r['achieved_gflop_s']:.1f} GFLOP/s = "
              f"{100 * r['fraction_of_matmul']:.0f}% of the matmul")
    table = profile_step(args.lite_batch, device)
    print(f"\ntorch.profiler, one lite training step (batch {args.lite_batch}):\n{table}")
    result = {"matmul_gflop_s": peak / 1e9, "threads": torch.get_num_threads(), "runs": rows,
              "lite_default_allocation": default_alloc, "freed_memory_retained": retained, "profile": table}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
