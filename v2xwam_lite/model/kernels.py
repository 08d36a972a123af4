"""Fast kernels of the model and the losses, each equal to a plain formulation written beside it.

The paper modules state every equation in its plain form and call the kernel here that computes
it. Each kernel names the expression it equals, and a ``*_reference`` function beside it writes that
expression in plain torch: same values to float32 rounding, same gradients (tests/test_kernels.py
checks both). What each kernel saves is measured by ``benchmarks/step_kernels.py``; the figures are
in benchmarks/README.md.

By caller:

* encoder.py: :func:`space_to_depth` (``F.pixel_unshuffle``), :func:`channel_normalize`
  (``F.normalize(x, dim=1)``), :func:`shifted_inner_products` (the correlation volume of
  eq:local_correlation); encoder.py and fusion.py: :func:`upsample_bilinear` (``F.interpolate``);
* world.py: :func:`channels_last` (a layout, the same values), :func:`planes_linear` and
  :func:`planes_heads` (1 x 1 maps of full-grid planes), :func:`modulated_projection` (a 1 x 1 map
  of the modulated state U_tau of eq:action_time_modulation, with the modulation folded into the
  weights);
* losses.py: :func:`kth_largest_index` (``torch.kthvalue``) and :func:`topk_mean`
  (``values.topk(k).values.mean()``), the hard-cell mean of HBCE.

This module imports only torch, so any layer may use it.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable


# --------------------------------------------------------------------------- space-to-depth
def space_to_depth(x: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, C, X, Y) -> (B, C k^2, X / k, Y / k) with k = ``factor``: ``F.pixel_unshuffle(x, k)``.

    Output channel ``c k^2 + a k + b`` holds ``x[:, c, a::k, b::k]``; written as a view, a permute
    and a reshape. Reference: :func:`space_to_depth_reference`.
    """
    b, c, x_, y_ = x.shape
    if x_ % factor or y_ % factor:
        raise ValueError(f"space_to_depth: size {x_}x{y_} is not divisible by {factor}")
    x = x.reshape(b, c, x_ // factor, factor, y_ // factor, factor).permute(0, 1, 3, 5, 2, 4)
    return x.reshape(b, c * factor * factor, x_ // factor, y_ // factor)


def space_to_depth_reference(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Plain form of :func:`space_to_depth`."""
    return F.pixel_unshuffle(x, factor)


# --------------------------------------------------------------------------- bilinear upsampling
def _upsample2x_adjoint(g: torch.Tensor, dim: int) -> torch.Tensor:
    """Adjoint of 1-D x2 bilinear upsampling (align_corners=False) along ``dim``: 2n -> n cells.

    Output n receives 3/4 of g[2n], g[2n+1] and 1/4 of g[2n-1], g[2n+2]; a border cell's missing
    outer neighbour is the border sample itself (the forward clamps there).
    """
    def sl(s):
        idx = [slice(None)] * g.dim()
        idx[dim] = s
        return tuple(idx)

    even, odd = g[sl(slice(0, None, 2))], g[sl(slice(1, None, 2))]  # g[2n], g[2n+1]
    out = (even + odd).mul_(0.75)
    out[sl(slice(1, None))].add_(odd[sl(slice(None, -1))], alpha=0.25)    # g[2n-1]
    out[sl(slice(None, -1))].add_(even[sl(slice(1, None))], alpha=0.25)   # g[2n+2]
    out[sl(slice(0, 1))].add_(even[sl(slice(0, 1))], alpha=0.25)          # border: g[-1] := g[0]
    out[sl(slice(-1, None))].add_(odd[sl(slice(-1, None))], alpha=0.25)   # border: g[2N] := g[2N-1]
    return out


class _Upsample2x(torch.autograd.Function):
    """x2 bilinear upsampling: ``F.interpolate``'s forward, the separable adjoint as backward.

    The adjoint of x2 bilinear upsampling filters the gradient with [1, 3, 3, 1] / 4 at stride 2
    along each axis (:func:`_upsample2x_adjoint`).
    """

    @staticmethod
    def forward(ctx, x):
        return F.interpolate(x, size=(2 * x.shape[-2], 2 * x.shape[-1]), mode="bilinear", align_corners=False)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        return _upsample2x_adjoint(_upsample2x_adjoint(grad, -1), -2)  # (N, C, h, w)


def upsample_bilinear(x: torch.Tensor, size) -> torch.Tensor:
    """Bilinear resize of (N, C, h, w) to ``size`` (align_corners=False): :func:`upsample_bilinear_reference`.

    An exact x2 resize runs ``F.interpolate`` forward and the separable adjoint backward; any other
    size is ``F.interpolate`` itself.
    """
    if tuple(size) == (2 * x.shape[-2], 2 * x.shape[-1]):
        return _Upsample2x.apply(x)
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def upsample_bilinear_reference(x: torch.Tensor, size) -> torch.Tensor:
    """Plain form of :func:`upsample_bilinear`."""
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


# --------------------------------------------------------------------------- correlation
def _padding(offsets: Sequence[tuple[int, int]]) -> int:
    """The zero padding that keeps every offset window inside the padded map: max |di|, |dj|."""
    return max((max(abs(di), abs(dj)) for di, dj in offsets), default=0)


class _ShiftedInnerProducts(torch.autograd.Function):
    """Forward and backward of :func:`shifted_inner_products`.

    The backward accumulates both gradients in place over the offsets, instead of autograd's one
    zero-padded gradient per slice.
    """

    @staticmethod
    def forward(ctx, a, b, offsets):
        r, (h, w) = _padding(offsets), a.shape[-2:]
        padded = F.pad(b, (r, r, r, r))  # (B, C, h+2r, w+2r)
        out = a.new_empty(a.shape[0], len(offsets), h, w)  # (B, n, h, w)
        for k, (di, dj) in enumerate(offsets):
            shifted = padded[..., r + di:r + di + h, r + dj:r + dj + w]  # b(x + delta)
            torch.sum(a * shifted, dim=1, out=out[:, k])
        ctx.save_for_backward(a, padded)
        ctx.offsets, ctx.pad = offsets, r
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        a, padded = ctx.saved_tensors
        r, (h, w) = ctx.pad, a.shape[-2:]
        grad_a, grad_padded = torch.zeros_like(a), torch.zeros_like(padded)
        for k, (di, dj) in enumerate(ctx.offsets):
            window = (Ellipsis, slice(r + di, r + di + h), slice(r + dj, r + dj + w))
            grad_a.addcmul_(grad[:, k:k + 1], padded[window])
            grad_padded[window].addcmul_(grad[:, k:k + 1], a)
        return grad_a, grad_padded[..., r:r + h, r:r + w], None


def shifted_inner_products(a: torch.Tensor, b: torch.Tensor,
                           offsets: Sequence[tuple[int, int]]) -> torch.Tensor:
    """S(x, k) = sum_c a_c(x) b_c(x + delta_k) for every offset delta_k, b read as zero outside the map.

    Args:
        a, b: (B, C, h, w).
        offsets: the offsets delta_k = (di, dj), in cells along the two map axes.
    Returns:
        (B, len(offsets), h, w); channel k is offset k. Reference: :func:`shifted_inner_products_reference`.
    """
    return _ShiftedInnerProducts.apply(a, b, tuple(tuple(o) for o in offsets))


def shifted_inner_products_reference(a: torch.Tensor, b: torch.Tensor,
                                     offsets: Sequence[tuple[int, int]]) -> torch.Tensor:
    """Plain form of :func:`shifted_inner_products`: one channel sum per offset, through autograd."""
    r, (h, w) = _padding(offsets), a.shape[-2:]
    padded = F.pad(b, (r, r, r, r))  # (B, C, h+2r, w+2r)
    return torch.stack([(a * padded[..., r + di:r + di + h, r + dj:r + dj + w]).sum(dim=1)
                        for di, dj in offsets], dim=1)  # (B, n, h, w)


def channel_normalize(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """N(x) = x / max(||x||_2, eps) over the channel axis of (B, C, h, w): ``F.normalize(x, dim=1)``.

    The norm is the square root of the channel sum of squares, clamped before the root
    (sqrt(max(s, eps^2)) = max(sqrt(s), eps)): an all-zero cell maps to 0 with the finite gradient
    of x / eps, as in ``F.normalize``, not the 0 / 0 of the root's derivative at 0.
    Reference: :func:`channel_normalize_reference`.
    """
    return x / x.square().sum(dim=1, keepdim=True).clamp_min(eps * eps).sqrt()


def channel_normalize_reference(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Plain form of :func:`channel_normalize`."""
    return F.normalize(x, dim=1, eps=eps)


# --------------------------------------------------------------------------- 1 x 1 maps of planes
def channels_last(x: torch.Tensor) -> torch.Tensor:
    """The same values as ``x`` (N, C, X, Y), stored channels-last (the layout few-channel convs prefer)."""
    return x.contiguous(memory_format=torch.channels_last)


def planes_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """A 1 x 1 map ``W x + b`` over the channels of planes (N, C, X, Y) -> (N, O, X, Y).

    ``weight`` is an ``nn.Linear``'s (O, C) or a 1 x 1 ``nn.Conv2d``'s (O, C, 1, 1); ``x`` may be
    contiguous or channels-last. Evaluated as one batched product W (O x C) x_n (C x XY) per
    sample. Reference: :func:`planes_linear_reference`.
    """
    N, C, X, Y = x.shape
    w = weight.reshape(weight.shape[0], C).expand(N, -1, C)  # (N, O, C)
    xs = x.flatten(2)  # (N, C, XY), a view in either layout
    out = torch.bmm(w, xs) if bias is None else torch.baddbmm(bias.view(1, -1, 1).expand(N, -1, 1), w, xs)
    return out.view(N, -1, X, Y)


def planes_linear_reference(x: torch.Tensor, weight: torch.Tensor,
                            bias: torch.Tensor | None = None) -> torch.Tensor:
    """Plain form of :func:`planes_linear`: the 1 x 1 convolution."""
    return F.conv2d(x, weight.reshape(weight.shape[0], x.shape[1], 1, 1), bias)


def planes_heads(x: torch.Tensor, *heads) -> tuple[torch.Tensor, ...]:
    """Several 1 x 1 heads on the same planes (N, C, X, Y): ``planes_linear(x, h.weight, h.bias)`` each.

    ``heads`` are ``nn.Linear`` (or 1 x 1 ``nn.Conv2d``) layers. One product with their stacked
    weights, split into one (N, O_h, X, Y) view per head. Reference: :func:`planes_heads_reference`.
    """
    out = planes_linear(x, torch.cat([h.weight for h in heads]), torch.cat([h.bias for h in heads]))
    return out.split([h.weight.shape[0] for h in heads], dim=1)


def planes_heads_reference(x: torch.Tensor, *heads) -> tuple[torch.Tensor, ...]:
    """Plain form of :func:`planes_heads`: each head's 1 x 1 convolution."""
    return tuple(planes_linear_reference(x, h.weight, h.bias) for h in heads)


def modulated_projection(U: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor, weight: torch.Tensor,
                         bias: torch.Tensor) -> torch.Tensor:
    """The 1 x 1 map ``W U_tau + b`` of U_tau = U * scale_tau + shift_tau, for all T steps.

    U_tau is a per-channel affine map of U, constant over the plane, so
    ``W U_tau + b = (W diag(scale_tau)) U + (W shift_tau + b)``: one product of U with T folded
    weight matrices, and the T copies U_tau are never built. Reference:
    :func:`modulated_projection_reference`.

    Args:
        U: (B, C, h, w). scale, shift: (B, T, C). weight: (O, C, 1, 1), bias: (O,) of a 1 x 1 conv.
    Returns:
        (B*T, O, h, w), row b T + tau for sample b and step tau, channels-last.
    """
    (B, C, h, w), T = U.shape, scale.shape[1]
    W = weight[:, :, 0, 0].t()  # (C, O)
    w_t = (scale[..., None] * W).permute(0, 2, 1, 3).reshape(B, C, -1)  # (B, C, T*O)
    b_t = (shift @ W + bias).reshape(B, 1, -1)  # (B, 1, T*O)
    u = U.permute(0, 2, 3, 1).reshape(B, h * w, C)  # (B, hw, C)
    out = torch.baddbmm(b_t, u, w_t).view(B, h * w, T, -1)  # (B, hw, T, O)
    out = out.transpose(1, 2).reshape(B * T, h, w, -1)  # (B*T, h, w, O)
    return out.permute(0, 3, 1, 2)  # (B*T, O, h, w), channels-last


def modulated_projection_reference(U: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor,
                                   weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Plain form of :func:`modulated_projection`: build U_tau (B, T, C, h, w), then the 1 x 1 conv."""
    U_tau = U[:, None] * scale[..., None, None] + shift[..., None, None]  # (B, T, C, h, w)
    return F.conv2d(U_tau.flatten(0, 1), weight, bias)  # (B*T, O, h, w)


# --------------------------------------------------------------------------- k-th largest
def kth_largest_index(values: torch.Tensor, k: int, stride: int = 131) -> torch.Tensor:
    """Index of an entry of a flat vector holding its k-th largest value (a 0-d long tensor).

    ``values[i]`` equals ``values.kthvalue(n - k + 1).values`` (:func:`kth_largest_index_reference`).
    Every ``stride``-th value (a prime, so the sample covers every column of a grid) brackets the
    k-th largest between two of its quantiles, ``lo <= v_k <= hi``. When the counts confirm it
    (fewer than k entries above ``hi``, at least k from ``lo`` up), ``kthvalue`` runs only on the
    entries inside the bracket and the first entry holding v_k is returned; otherwise ``kthvalue``
    runs on the whole vector.
    """
    values, n = values.detach(), values.numel()
    m = -(-n // stride)
    if m >= 256:
        sub = values[::stride].sort().values                        # (m,) ascending
        r = m - k * m / n                                           # where v_k falls in sub
        d = max(32.0, 0.02 * m)                                     # bracket half-width in ranks
        lo, hi = sub[max(0, int(r - d))], sub[min(m - 1, int(r + d))]
        n_above, n_from_lo = int(torch.count_nonzero(values > hi)), int(torch.count_nonzero(values >= lo))
        if n_above < k <= n_from_lo:
            band = values[(values >= lo) & (values <= hi)]          # the k-th largest lies here
            thr = band.kthvalue(band.numel() - (k - n_above) + 1).values
            return (values == thr).nonzero()[0, 0]                  # first entry holding it
    return values.kthvalue(n - k + 1).indices


def kth_largest_index_reference(values: torch.Tensor, k: int) -> torch.Tensor:
    """Plain form of :func:`kth_largest_index` (an entry holding the same value; ties may pick another)."""
    return values.detach().kthvalue(values.numel() - k + 1).indices


def topk_mean(values: torch.Tensor, k: int) -> torch.Tensor:
    """Mean of the k largest entries of a flat vector: ``values.topk(k).values.mean()``.

    From the k-th largest value v_k (:func:`kth_largest_index`): the sum of the entries above v_k
    plus as many copies of v_k as complete k, over k; no copy of the selected entries is made. The
    gradient is 1/k on each entry above v_k, and the remaining weight goes to one entry holding
    v_k. Reference: :func:`topk_mean_reference`.
    """
    thr = values[kth_largest_index(values, k)]                                # k-th largest
    above = values > thr
    return (torch.where(above, values, torch.zeros_like(values)).sum() + (k - above.sum()) * thr) / k


def topk_mean_reference(values: torch.Tensor, k: int) -> torch.Tensor:
    """Plain form of :func:`topk_mean`."""
    return values.topk(k).values.mean()
