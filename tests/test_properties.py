"""Properties of pure functions that hold for any input (hypothesis).

Complements the property tests in test_comm.py (quantization of scaled normal tensors),
test_geometry.py (planar poses), test_metrics.py (metric table vs sample order and batching)
and test_widgets.py: here the inputs are arbitrary finite tensors, arbitrary grids, general
3-D rotations, and the UniV2X collision protocol and actor order.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from v2xwam_lite import metrics
from v2xwam_lite.config import GridConfig
from v2xwam_lite.data.raster import points_to_bev
from v2xwam_lite.geometry import BEVGrid, Transform3D
from v2xwam_lite.model.comm import dequantize_int8, quantize_int8
from v2xwam_lite.model.world import warp_bev

SETTINGS = settings(max_examples=40, deadline=None)


# --------------------------------------------------------------------------- quantization
# Any finite float32 value up to 1e38: above about 3.40e38 the reconstruction s_c * 127 itself
# exceeds the largest float32 and becomes inf (a limit of the number format, not of the quantizer).
FINITE32 = st.floats(float(np.float32(-1e38)), float(np.float32(1e38)), allow_nan=False, allow_infinity=False,
                     width=32)


@st.composite
def messages(draw):
    """(B, C, H, W) float32 tensor of arbitrary finite values, some channels all zero."""
    b, c, h, w = (draw(st.integers(1, 2)), draw(st.integers(1, 4)), draw(st.integers(1, 4)),
                  draw(st.integers(1, 4)))
    x = draw(arrays(np.float32, (b, c, h, w), elements=FINITE32))
    zero = draw(arrays(np.bool_, (b, c)))
    x[zero] = 0.0
    return torch.from_numpy(x), torch.from_numpy(zero)


@SETTINGS
@given(messages())
def test_quantization_error_bound_for_any_finite_tensor(msg):
    x, zero = msg
    q, s = quantize_int8(x)
    assert q.dtype == torch.int8 and int(q.abs().max()) <= 127 and torch.isfinite(s).all() and (s > 0).all()
    rec = dequantize_int8(q, s)
    assert torch.isfinite(rec).all()
    err = (rec.double() - x.double()).abs()  # (B, C, H, W)
    # s_c / 2 from rounding, plus the float32 rounding of s_c * q (at most 1e-6 of s_c)
    bound = s.double()[..., None, None] / 2 * (1 + 1e-5)
    assert torch.all(err <= bound)
    assert torch.all(q[zero] == 0) and torch.all(rec[zero] == 0)


# --------------------------------------------------------------------------- BEV rasterization
@st.composite
def grids(draw):
    """A GridConfig with arbitrary origin, extent and cell counts (cells need not be square)."""
    x0, y0, z0 = draw(st.floats(-100, 0)), draw(st.floats(-100, 0)), draw(st.floats(-5, 0))
    return GridConfig(x_min=x0, x_max=x0 + draw(st.floats(5, 200)), y_min=y0,
                      y_max=y0 + draw(st.floats(5, 200)),
                      z_min=z0, z_max=z0 + draw(st.floats(0.5, 10)), nx=draw(st.integers(1, 24)),
                      ny=draw(st.integers(1, 24)), density_ref=1e9)  # density_ref 1e9: counts never saturate


def _inside_points(rng, g: BEVGrid, n: int):
    """n points placed inside known cells (never within 1% of a cell edge); z spans [z_min, z_max]."""
    i, j = rng.integers(0, g.nx, n), rng.integers(0, g.ny, n)
    fx, fy, fz = rng.uniform(0.01, 0.99, n), rng.uniform(0.01, 0.99, n), rng.uniform(0.0, 1.0, n)
    z = g.z_min + fz * (g.z_max - g.z_min)
    z[: n // 4] = g.z_max                                                 # the closed upper end counts
    z[n // 4: n // 2] = g.z_min                                           # and the lower end
    return np.column_stack([g.x_min + (i + fx) * g.dx, g.y_min + (j + fy) * g.dy, z]), i, j, z


def _outside_points(rng, g: BEVGrid, n: int) -> np.ndarray:
    """n points each outside the grid in one coordinate (beyond the edge, huge, inf or nan)."""
    inside, _, _, _ = _inside_points(rng, g, n)
    pts = inside.copy()
    bad = rng.integers(0, 6, n)
    lo = [g.x_min, g.y_min, g.z_min]
    hi = [g.x_max, g.y_max, g.z_max]
    for k in range(n):
        axis = bad[k] // 2
        far = rng.choice([rng.uniform(1e-3, 50.0), 1e30, np.inf])
        pts[k, axis] = lo[axis] - far if bad[k] % 2 == 0 else hi[axis] + far
    pts[rng.uniform(size=n) < 0.1, 0] = np.nan
    return pts


@SETTINGS
@given(cfg=grids(), n_in=st.integers(0, 60), n_out=st.integers(0, 30), seed=st.integers(0, 2**31 - 1))
def test_bev_counts_every_in_range_point_and_nothing_else(cfg, n_in, n_out, seed):
    g = BEVGrid(cfg)
    rng = np.random.default_rng(seed)
    inside, i, j, z = _inside_points(rng, g, n_in)
    pts = np.concatenate([inside, _outside_points(rng, g, n_out)])[rng.permutation(n_in + n_out)]
    with np.errstate(invalid="ignore"):                                   # inf / nan coordinates
        bev = points_to_bev(pts, cfg)
    assert bev.shape == (3, cfg.nx, cfg.ny) and np.all(np.isfinite(bev))
    count = np.zeros(g.shape)
    np.add.at(count, (i, j), 1)
    height = np.zeros(g.shape)
    np.maximum.at(height, (i, j), (z - g.z_min) / (g.z_max - g.z_min))
    recovered = np.expm1(bev[2].astype(np.float64) * math.log1p(cfg.density_ref))
    assert np.all(np.abs(recovered - count) <= 1e-3 * (1 + count))        # every in-range point, once
    assert np.array_equal(bev[0], (count > 0).astype(np.float32))          # and nothing outside the range
    np.testing.assert_allclose(bev[1], height, atol=1e-6)
    assert bev.min() >= 0.0 and bev.max() <= 1.0


# --------------------------------------------------------------------------- frame transforms
@st.composite
def rigid_transforms(draw):
    """A general 3-D rigid transform: rotation from a random unit quaternion, translation up to 1 km."""
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    t = [draw(st.floats(-1000, 1000)) for _ in range(3)]
    return Transform3D.from_rt(R, t)


@SETTINGS
@given(a=rigid_transforms(), b=rigid_transforms())
def test_inverse_composes_to_identity_for_any_rigid_transform(a, b):
    eye = np.eye(4)
    np.testing.assert_allclose((a.inverse() @ a).matrix(), eye, atol=1e-9)
    np.testing.assert_allclose((a @ a.inverse()).matrix(), eye, atol=1e-9)
    chain = a @ b                                         # e.g. novatel->world @ lidar->novatel
    np.testing.assert_allclose((b.inverse() @ a.inverse() @ chain).matrix(), eye, atol=1e-9)
    pts = np.array([[3.0, -2.0, 0.5, 7.0], [0.0, 0.0, 0.0, 1.0], [120.0, 40.0, -3.0, 0.0]])
    back = chain.inverse().apply(chain.apply(pts))
    np.testing.assert_allclose(back[:, :3], pts[:, :3], atol=1e-9)
    assert np.array_equal(back[:, 3], pts[:, 3])                           # extra columns pass through


# --------------------------------------------------------------------------- flow transport
@SETTINGS
@given(cfg=grids(), b=st.integers(1, 2), c=st.integers(1, 3),
       dtype=st.sampled_from([torch.float32, torch.float64]), seed=st.integers(0, 2**31 - 1))
def test_warp_with_zero_flow_is_the_identity_on_any_grid(cfg, b, c, dtype, seed):
    g = BEVGrid(cfg)
    gen = torch.Generator().manual_seed(seed)
    occ = torch.rand(b, c, g.nx, g.ny, generator=gen, dtype=dtype) * 10 - 5
    zero = torch.zeros(b, 2, g.nx, g.ny, dtype=dtype)
    # Cell centres are metric coordinates in ``dtype``: each carries a rounding error of about
    # eps * |coordinate|, i.e. eps * R / cell of a cell, which bilinear sampling turns into a leak
    # of that fraction of the neighbour difference (at most 10 here).
    reach = max(abs(cfg.x_min), abs(cfg.x_max), abs(cfg.y_min), abs(cfg.y_max)) / min(g.dx, g.dy) + 1
    tol = 8 * torch.finfo(dtype).eps * reach * 10
    torch.testing.assert_close(warp_bev(occ, zero, g), occ, atol=tol, rtol=0)
    torch.testing.assert_close(warp_bev(occ[:, 0], zero, g), occ[:, 0], atol=tol, rtol=0)


# --------------------------------------------------------------------------- metrics and order
def _planning_split(B: int, N: int, seed: int):
    """Ground truth, a noisy plan and N actor boxes per step, some of them on the path."""
    g = torch.Generator().manual_seed(seed)
    tau = torch.arange(1, 7, dtype=torch.float32)[None, :, None]          # (1, T, 1)
    gt = tau * torch.tensor([2.0, 0.0]) + 0.5 * torch.randn(B, 6, 2, generator=g)
    pred = gt + torch.randn(B, 6, 2, generator=g)
    centre = gt[:, :, None] + 4 * torch.randn(B, 6, N, 2, generator=g)
    agents = torch.cat([centre, torch.full((B, 6, N, 1), 4.0), torch.full((B, 6, N, 1), 2.0),
                        torch.randn(B, 6, N, 1, generator=g)], -1)         # (B, T, N, 5)
    return pred, gt, agents, torch.rand(B, 6, N, generator=g) > 0.3, torch.rand(B, 6, generator=g) > 0.2


@settings(max_examples=25, deadline=None)
@given(B=st.integers(1, 6), N=st.integers(1, 4), seed=st.integers(0, 10_000), perm_seed=st.integers(0, 100),
       protocol=st.sampled_from(["ours", "univ2x"]))
def test_collision_rate_ignores_sample_order_and_actor_order(B, N, seed, perm_seed, protocol):
    pred, gt, agents, av, valid = _planning_split(B, N, seed)
    ref = metrics.collision_rate(pred, gt, agents, av, protocol=protocol, valid=valid)
    pg = torch.Generator().manual_seed(perm_seed)
    s, a = torch.randperm(B, generator=pg), torch.randperm(N, generator=pg)
    by_sample = metrics.collision_rate(pred[s], gt[s], agents[s], av[s], protocol=protocol, valid=valid[s])
    by_actor = metrics.collision_rate(pred, gt, agents[:, :, a], av[:, :, a], protocol=protocol, valid=valid)
    for got in (by_sample, by_actor):
        for k, v in ref.items():
            if k == "per_step":
                assert got[k] == pytest.approx(v, nan_ok=True), k
            elif math.isnan(v):
                assert math.isnan(got[k]), k
            else:
                assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
