"""The lite training step's kernels (v2xwam_lite/model/kernels.py) against the plain formulations.

Each pair runs on the lite preset's shapes at batch 8, forward and backward, in one process, is
checked to agree, and is timed side by side (median of ``--repeat`` interleaved runs); the
measured figures are in benchmarks/README.md:

* the k-th largest of the 1.3 M HBCE cells: ``kth_largest_index`` against ``torch.kthvalue``;
* channel normalization of the correlation features (16, 6, 64, 64): ``channel_normalize``
  against ``F.normalize(x, dim=1)``;
* the flow and motion heads on the full-grid features (80 planes of 128 x 128, 4 channels):
  ``planes_linear`` against ``nn.Linear`` on pixel-major rows and the copy to planes;
* x2 bilinear upsampling (80, 4, 64, 64) -> 128 x 128: ``upsample_bilinear`` against
  ``F.interpolate``.

    python benchmarks/step_kernels.py [--repeat 15]
"""
from __future__ import annotations

import argparse
import math
import time

import torch
import torch.nn.functional as F

from v2xwam_lite.model.kernels import channel_normalize, kth_largest_index, planes_linear, upsample_bilinear


def median_ms(fns, repeat: int) -> list[float]:
    """Median milliseconds of each closure, the runs interleaved so that drift hits all alike."""
    times = [[] for _ in fns]
    for fn in fns:
        fn()  # warm-up
    for _ in range(repeat):
        for fn, ts in zip(fns, times):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
    return [1e3 * sorted(ts)[len(ts) // 2] for ts in times]


def forward_backward(fn, *inputs, grad=None):
    """A closure running ``fn(*inputs)`` and its backward (into the inputs that require grad)."""
    def run():
        out = fn(*inputs)
        out.backward(torch.ones_like(out) if grad is None else grad)
        return out
    return run


def cases(gen: torch.Generator) -> list[tuple[str, object, object, float]]:
    """(name, ours, straightforward, tolerance) per kernel; each closure returns its result."""
    bce = torch.rand(8 * 10 * 128 * 128, generator=gen) ** 4  # BCE-like: most cells small
    k = math.ceil(0.25 * bce.numel())
    kth = ("k-th largest of 1.3 M cells", lambda: bce[kth_largest_index(bce, k)],
           lambda: bce.kthvalue(bce.numel() - k + 1).values, 0.0)

    u = torch.randn(32, 6, 64, 64, generator=gen).unflatten(0, (16, 2))[:, 1].requires_grad_()
    norm = ("channel normalize (16, 6, 64, 64)", forward_backward(channel_normalize, u),
            forward_backward(lambda x: F.normalize(x, dim=1), u), 1e-6)

    H = torch.randn(80, 4, 128, 128, generator=gen).requires_grad_()
    head = torch.nn.Linear(4, 3)
    H_rows = H.detach().permute(0, 2, 3, 1).contiguous().requires_grad_()  # the pixel-major input
    heads = ("3 heads on 80 x 4 x 128 x 128",
             forward_backward(lambda x: planes_linear(x, head.weight, head.bias), H),
             forward_backward(lambda x: head(x).permute(0, 3, 1, 2).contiguous(), H_rows), 1e-5)

    low = torch.randn(80, 4, 64, 64, generator=gen).requires_grad_()
    g = torch.randn(80, 4, 128, 128, generator=gen)
    up = ("x2 upsampling (80, 4, 64, 64)",
          forward_backward(lambda x: upsample_bilinear(x, (128, 128)), low, grad=g),
          forward_backward(lambda x: F.interpolate(x, size=(128, 128), mode="bilinear", align_corners=False),
                           low, grad=g), 1e-5)
    return [kth, norm, heads, up]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=15, help="timed runs per formulation")
    args = p.parse_args(argv)
    rows = []
    print(f"{torch.get_num_threads()} threads; forward + backward where there is a gradient")
    for name, ours, plain, tol in cases(torch.Generator().manual_seed(0)):
        a, b = ours(), plain()
        if not torch.allclose(a, b, rtol=0, atol=tol):
            raise AssertionError(f"{name}: the two formulations differ by {(a - b).abs().max().item():.3g}")
        t_ours, t_plain = median_ms([ours, plain], args.repeat)
        rows.append({"kernel": name, "ours_ms": t_ours, "plain_ms": t_plain, "speedup": t_plain / t_ours})
        print(f"{name:36s} {t_ours:7.2f} ms vs {t_plain:7.2f} ms straightforward: {t_plain / t_ours:5.2f}x")
    return rows


if __name__ == "__main__":
    main()
