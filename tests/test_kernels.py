"""Every kernel of model/kernels.py against its plain formulation: values and gradients."""
import math

import pytest
import torch
import torch.nn.functional as F

from v2xwam_lite.model import kernels
from v2xwam_lite.model.encoder import displacements


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def grads(fn, inputs, out_grad):
    """Gradients of <fn(*inputs), out_grad> with respect to every input."""
    return torch.autograd.grad(fn(*inputs), inputs, out_grad)


def assert_same_values_and_gradients(fast, plain, inputs, atol=1e-12):
    """fast(*inputs) == plain(*inputs) and so are their gradients under a random output gradient."""
    ref = plain(*inputs)
    assert torch.allclose(fast(*inputs), ref, rtol=0, atol=atol)
    g = torch.randn(ref.shape, dtype=ref.dtype, generator=gen(99))
    for a, b in zip(grads(fast, inputs, g), grads(plain, inputs, g)):
        assert torch.allclose(a, b, rtol=0, atol=atol)


def leaf(*shape, seed=0, channels_last=False):
    x = torch.randn(*shape, dtype=torch.float64, generator=gen(seed))
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    return x.requires_grad_()


# --------------------------------------------------------------------------- space-to-depth
@pytest.mark.parametrize("factor", [1, 2, 4])
def test_space_to_depth_is_pixel_unshuffle(factor):
    x = leaf(2, 3, 8, 12)
    assert torch.equal(kernels.space_to_depth(x, factor), kernels.space_to_depth_reference(x, factor))
    assert_same_values_and_gradients(lambda t: kernels.space_to_depth(t, factor),
                                     lambda t: kernels.space_to_depth_reference(t, factor), (x,), atol=0)


def test_space_to_depth_channel_order_by_hand():
    x = torch.arange(16.0).reshape(1, 1, 4, 4)
    out = kernels.space_to_depth(x, 2)  # channel a k + b holds x[a::2, b::2]
    assert torch.equal(out[0, 0], torch.tensor([[0.0, 2.0], [8.0, 10.0]]))
    assert torch.equal(out[0, 3], torch.tensor([[5.0, 7.0], [13.0, 15.0]]))
    with pytest.raises(ValueError, match="space_to_depth"):
        kernels.space_to_depth(torch.zeros(1, 1, 5, 4), 2)


# --------------------------------------------------------------------------- bilinear upsampling
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("size", [(5, 7), (1, 1), (1, 6), (2, 2)])
def test_upsample_bilinear_x2_equals_interpolate_with_its_gradient(channels_last, size):
    x = leaf(3, 2, *size, channels_last=channels_last)
    out_size = (2 * size[0], 2 * size[1])
    assert torch.equal(kernels.upsample_bilinear(x, out_size),
                       kernels.upsample_bilinear_reference(x, out_size))
    assert_same_values_and_gradients(lambda t: kernels.upsample_bilinear(t, out_size),
                                     lambda t: kernels.upsample_bilinear_reference(t, out_size), (x,))


@pytest.mark.parametrize("channels_last", [False, True])
def test_upsample_x2_forward_is_interpolate_and_every_cell_gets_total_weight_four(channels_last):
    x = torch.randn(3, 2, 5, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    up = kernels.upsample_bilinear(x, (10, 14))
    ref = torch.nn.functional.interpolate(x, size=(10, 14), mode="bilinear", align_corners=False)
    assert torch.equal(up, ref)
    up.sum().backward()  # each input cell's bilinear weights over the output sum to 2 x 2
    assert torch.allclose(x.grad, torch.full_like(x, 4.0), rtol=0, atol=1e-12)
    g = torch.randn(3, 2, 10, 14, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ours, = torch.autograd.grad(kernels.upsample_bilinear(x, (10, 14)), x, g)
    theirs, = torch.autograd.grad(ref, x, g)
    assert torch.allclose(ours, theirs, rtol=0, atol=1e-12)


@pytest.mark.parametrize("size", [(8, 9), (3, 6), (16, 24)])
def test_upsample_bilinear_other_sizes_are_interpolate(size):
    x = leaf(2, 3, 4, 6)
    assert_same_values_and_gradients(lambda t: kernels.upsample_bilinear(t, size),
                                     lambda t: kernels.upsample_bilinear_reference(t, size), (x,), atol=0)


# --------------------------------------------------------------------------- correlation
@pytest.mark.parametrize("radius", [0, 1, 2, 4])
def test_shifted_inner_products_over_omega(radius):
    a, b = leaf(2, 3, 5, 6, seed=1), leaf(2, 3, 5, 6, seed=2)  # r = 4 reaches past the 5 x 6 map
    omega = displacements(radius)
    assert_same_values_and_gradients(lambda s, t: kernels.shifted_inner_products(s, t, omega),
                                     lambda s, t: kernels.shifted_inner_products_reference(s, t, omega),
                                     (a, b))


def test_shifted_inner_products_of_arbitrary_offsets_and_by_hand():
    a, b = leaf(1, 2, 4, 3, seed=3), leaf(1, 2, 4, 3, seed=4)
    offsets = [(0, 0), (2, -1), (-3, 0), (0, 5)]  # the last leaves the map: all zero
    assert_same_values_and_gradients(lambda s, t: kernels.shifted_inner_products(s, t, offsets),
                                     lambda s, t: kernels.shifted_inner_products_reference(s, t, offsets),
                                     (a, b))
    out = kernels.shifted_inner_products(a, b, offsets)
    assert torch.allclose(out[0, 0], (a * b).sum(1)[0])
    assert torch.allclose(out[0, 1, 0, 1], (a[0, :, 0, 1] * b[0, :, 2, 0]).sum())  # b(x + (2, -1))
    assert torch.equal(out[0, 1, 2:], torch.zeros(2, 3, dtype=out.dtype))  # x + 2 leaves the 4 rows
    assert torch.equal(out[0, 3], torch.zeros(4, 3, dtype=out.dtype))


def test_shifted_inner_products_pass_gradcheck():
    a, b = leaf(1, 2, 3, 3, seed=5), leaf(1, 2, 3, 3, seed=6)
    assert torch.autograd.gradcheck(lambda s, t: kernels.shifted_inner_products(s, t, displacements(1)),
                                    (a, b))


def test_channel_normalize_is_f_normalize_also_on_an_all_zero_cell():
    x = leaf(2, 6, 4, 4, seed=7)
    with torch.no_grad():
        x[1, :, 2, 3] = 0.0
    assert_same_values_and_gradients(kernels.channel_normalize, kernels.channel_normalize_reference, (x,),
                                     atol=1e-9)
    assert torch.equal(kernels.channel_normalize(x)[1, :, 2, 3], torch.zeros(6, dtype=x.dtype))


def test_channel_normalize_gives_unit_vectors_and_a_zero_cell_stays_zero_with_a_finite_gradient():
    x = torch.zeros(1, 2, 1, 2)
    x[0, :, 0, 0] = torch.tensor([3.0, 4.0])  # norm 5; the second cell is all zero
    x.requires_grad_()
    n = kernels.channel_normalize(x)
    assert torch.allclose(n[0, :, 0, 0], torch.tensor([0.6, 0.8]))
    assert torch.equal(n[0, :, 0, 1], torch.zeros(2))
    n.sum().backward()
    # d/dx of sum(x / |x|) at (3, 4): (1 - 0.6 (0.6 + 0.8)) / 5 and (1 - 0.8 (0.6 + 0.8)) / 5
    assert torch.allclose(x.grad[0, :, 0, 0], torch.tensor([0.032, -0.024]), atol=1e-6)
    assert torch.isfinite(x.grad).all()
    y = torch.randn(2, 6, 4, 4, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(kernels.channel_normalize(y), torch.nn.functional.normalize(y, dim=1), atol=1e-6)


# --------------------------------------------------------------------------- 1 x 1 maps of planes
def test_channels_last_keeps_values_and_passes_the_gradient_through():
    x = leaf(2, 3, 4, 5)
    y = kernels.channels_last(x)
    assert torch.equal(y, x) and y.is_contiguous(memory_format=torch.channels_last)
    assert kernels.channels_last(y) is y
    g = torch.randn(2, 3, 4, 5, dtype=x.dtype, generator=gen(1))
    assert torch.equal(torch.autograd.grad(y, x, g)[0], g)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("conv_weight", [False, True])
@pytest.mark.parametrize("with_bias", [False, True])
def test_planes_linear_is_a_1x1_convolution(channels_last, conv_weight, with_bias):
    x = leaf(3, 4, 5, 6, channels_last=channels_last)
    w = leaf(*((2, 4, 1, 1) if conv_weight else (2, 4)), seed=1)
    b = leaf(2, seed=2) if with_bias else None
    inputs = (x, w) if b is None else (x, w, b)
    assert_same_values_and_gradients(kernels.planes_linear, kernels.planes_linear_reference, inputs)


@pytest.mark.parametrize("channels_last", [False, True])
def test_planes_linear_is_a_per_cell_channel_map(channels_last):
    x = torch.zeros(2, 2, 3, 4)
    x[:, 0], x[:, 1] = 1.0, 10.0
    x[1, :, 2, 3] = torch.tensor([2.0, 3.0])
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    w, b = torch.tensor([[1.0, 2.0], [0.0, -1.0], [1.0, 1.0]]), torch.tensor([0.5, 0.0, -1.0])
    out = kernels.planes_linear(x, w, b)
    assert out.shape == (2, 3, 3, 4)
    assert torch.equal(out[0, :, 0, 0], torch.tensor([21.5, -10.0, 10.0]))
    assert torch.equal(out[1, :, 2, 3], torch.tensor([8.5, -3.0, 4.0]))
    conv = torch.nn.Conv2d(2, 3, 1)
    assert torch.allclose(kernels.planes_linear(x, conv.weight, conv.bias), conv(x), atol=1e-6)


def test_planes_heads_are_the_separate_heads():
    torch.manual_seed(0)
    heads = [torch.nn.Linear(4, 2).double(), torch.nn.Linear(4, 1).double(), torch.nn.Linear(4, 3).double()]
    x = leaf(2, 4, 3, 5)
    fast, plain = kernels.planes_heads(x, *heads), kernels.planes_heads_reference(x, *heads)
    assert [t.shape[1] for t in fast] == [2, 1, 3]
    params = [x] + [p for h in heads for p in (h.weight, h.bias)]
    gs = [torch.randn(t.shape, dtype=t.dtype, generator=gen(i)) for i, t in enumerate(plain)]
    for a, b in zip(fast, plain):
        assert torch.allclose(a, b, rtol=0, atol=1e-12)
    ours = torch.autograd.grad(fast, params, gs)
    theirs = torch.autograd.grad(plain, params, gs)
    for a, b in zip(ours, theirs):
        assert torch.allclose(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("T", [1, 3])
def test_modulated_projection_is_the_1x1_conv_of_the_modulated_state(T):
    B, C, O, h, w = 2, 4, 3, 5, 6
    inputs = (leaf(B, C, h, w), leaf(B, T, C, seed=1), leaf(B, T, C, seed=2), leaf(O, C, 1, 1, seed=3),
              leaf(O, seed=4))
    out = kernels.modulated_projection(*inputs)
    assert out.shape == (B * T, O, h, w) and out.is_contiguous(memory_format=torch.channels_last)
    assert_same_values_and_gradients(kernels.modulated_projection, kernels.modulated_projection_reference,
                                     inputs)


def test_modulated_projection_without_modulation_is_the_plain_projection():
    U, W, b = leaf(2, 4, 3, 3), leaf(5, 4, 1, 1, seed=1), leaf(5, seed=2)
    ones, zeros = torch.ones(2, 2, 4, dtype=U.dtype), torch.zeros(2, 2, 4, dtype=U.dtype)
    out = kernels.modulated_projection(U, ones, zeros, W, b).unflatten(0, (2, 2))  # (B, T, O, h, w)
    for tau in range(2):
        assert torch.allclose(out[:, tau], F.conv2d(U, W, b), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- k-th largest
def _ties(n: int, copies: int, seed: int) -> torch.Tensor:
    perm = torch.randperm(n, generator=gen(seed)).to(torch.float64)
    return torch.div(perm, copies, rounding_mode="floor")


@pytest.mark.parametrize("n", [10, 300, 40_000])  # 40,000 > 256 x 131: the bracketed search
@pytest.mark.parametrize("where", ["first", "quarter", "middle", "last"])
def test_kth_largest_index_holds_the_kthvalue_with_and_without_ties(n, where):
    k = {"first": 1, "quarter": math.ceil(0.25 * n), "middle": n // 2, "last": n}[where]
    for values in (torch.rand(n, generator=gen(n), dtype=torch.float64), _ties(n, 7, n),
                   torch.full((n,), 2.5, dtype=torch.float64)):
        fast = kernels.kth_largest_index(values, k)
        assert fast.dim() == 0 and fast.dtype == torch.long
        assert values[fast] == values[kernels.kth_largest_index_reference(values, k)]
        assert values[fast] == values.sort(descending=True).values[k - 1]


def test_kth_largest_index_of_a_tied_value_and_of_a_vector_that_requires_grad():
    values = torch.tensor([0.0, 3.0, 1.0, 3.0, 2.0], requires_grad=True)
    assert int(kernels.kth_largest_index(values, 1)) in (1, 3)
    big = _ties(40_000, 1000, 0).requires_grad_()  # 0 .. 39, 1000 copies each
    idx = int(kernels.kth_largest_index(big, 10_000))  # 39 .. 30 fill the top 10,000
    assert big[idx] == 30.0 and idx == int((big.detach() == 30.0).nonzero()[0, 0])  # the bracket: first copy


@pytest.mark.parametrize("n", [10, 300, 40_000])
@pytest.mark.parametrize("fraction", [0.0, 0.25, 0.5, 1.0])
def test_topk_mean_equals_topk_then_mean_in_value_and_gradient(n, fraction):
    k = max(1, math.ceil(fraction * n))
    values = torch.randperm(n, generator=gen(n)).to(torch.float64).requires_grad_()  # distinct values
    fast, plain = kernels.topk_mean(values, k), kernels.topk_mean_reference(values, k)
    assert torch.allclose(fast, plain, rtol=1e-12, atol=0)
    assert torch.equal(torch.autograd.grad(fast, values)[0], torch.autograd.grad(plain, values)[0])


@pytest.mark.parametrize("n", [300, 40_000])
@pytest.mark.parametrize("k", [1, 150, 300])
def test_topk_mean_with_ties_at_the_kth_value(n, k):
    values = _ties(n, 10, k).requires_grad_()  # every value 10 times
    fast, plain = kernels.topk_mean(values, k), kernels.topk_mean_reference(values, k)
    assert torch.allclose(fast, plain, rtol=1e-12, atol=0)
    g_fast, g_plain = torch.autograd.grad(fast, values)[0], torch.autograd.grad(plain, values)[0]
    thr = values.detach().sort(descending=True).values[k - 1]
    above = values.detach() > thr
    assert torch.equal(g_fast[above], g_plain[above]) and torch.all(g_fast[above] == 1.0 / k)
    assert float(g_fast.sum()) == pytest.approx(1.0) and float(g_plain.sum()) == pytest.approx(1.0)
    assert torch.all(g_fast[values.detach() < thr] == 0)
