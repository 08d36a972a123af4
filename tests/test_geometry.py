"""Frames, the BEV grid and oriented boxes on inputs with closed-form answers."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from v2xwam_lite import BEVGrid, GridConfig, ModelConfig
from v2xwam_lite.geometry import (
    Transform3D,
    box_corners_2d,
    points_in_boxes_2d,
    points_in_polygon,
    wrap_angle,
)


def test_paper_grid_cell_sizes():
    g = BEVGrid(GridConfig())
    assert g.shape == (128, 128)
    assert g.dx == pytest.approx(1.171875) and g.dy == pytest.approx(0.78125)


def test_cell_index_and_centres():
    g = BEVGrid(GridConfig())
    i, j, inside = g.cell_index(np.array([-50.0, 99.99, 100.0, 0.0]), np.array([-50.0, 49.99, 0.0, 0.0]))
    assert list(i[:2]) == [0, 127] and list(j[:2]) == [0, 127]
    assert list(inside) == [True, True, False, True]
    cx, cy = g.cell_centers()
    assert cx[0, 0].item() == pytest.approx(-50 + 0.5 * g.dx)
    assert cy[0, 5].item() == pytest.approx(-50 + 5.5 * g.dy)


def test_sampling_grid_reads_shifted_cells():
    """grid_sample with a one-cell metric offset along x reads the neighbouring i cell."""
    g = BEVGrid(GridConfig(nx=8, ny=6))
    img = torch.arange(48, dtype=torch.float32).reshape(1, 1, 8, 6)
    grid = g.sampling_grid(offset_x=torch.full((1, 8, 6), g.dx), offset_y=torch.zeros(1, 8, 6))
    out = F.grid_sample(img, grid, align_corners=False, padding_mode="zeros")
    assert torch.allclose(out[0, 0, :7], img[0, 0, 1:])
    ident = F.grid_sample(img, g.sampling_grid(), align_corners=False)
    assert torch.allclose(ident, img)


def test_transform_compose_and_inverse():
    a = Transform3D.from_pose2d(1.0, 2.0, math.pi / 2)
    p = np.array([[1.0, 0.0, 0.0]])
    assert np.allclose(a.apply(p), [[1.0, 3.0, 0.0]])
    assert np.allclose((a.inverse() @ a).matrix(), np.eye(4))
    b = Transform3D.from_rt([[1, 0, 0], [0, 1, 0], [0, 0, 1]], [[5.0], [0.0], [0.0]])
    assert np.allclose((a @ b).apply(p), a.apply(b.apply(p)))
    assert a.yaw == pytest.approx(math.pi / 2)


@settings(max_examples=30, deadline=None)
@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(-math.pi, math.pi))
def test_transform_inverts_exactly(x, y, yaw):
    t = Transform3D.from_pose2d(x, y, yaw, z=1.5)
    pts = np.array([[3.0, -2.0, 0.5], [0.0, 0.0, 0.0]])
    assert np.allclose(t.inverse().apply(t.apply(pts)), pts, atol=1e-9)


def test_box_corners_and_containment():
    c = box_corners_2d(np.array([0.0]), np.array([0.0]), np.array([4.0]), np.array([2.0]),
                       np.array([math.pi / 2]))
    assert (np.allclose(np.sort(c[0, :, 0]), [-1, -1, 1, 1])
            and np.allclose(np.sort(c[0, :, 1]), [-2, -2, 2, 2]))
    inside = points_in_boxes_2d(torch.tensor([0.0, 1.5]), torch.tensor([1.9, 0.0]), torch.tensor([0.0]),
                                torch.tensor([0.0]), torch.tensor([4.0]), torch.tensor([2.0]),
                                torch.tensor([math.pi / 2]))
    assert inside[:, 0].tolist() == [True, False]
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)


def test_presets_and_config_round_trip():
    for name in ("paper", "lite", "tiny"):
        cfg = ModelConfig.preset(name)
        assert cfg.grid.nx == 2 * cfg.msg_height, "encoder features sit at half the grid resolution"
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert ModelConfig.paper().report_steps == (2, 4, 6)
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        ModelConfig.preset("huge")


def test_points_in_polygon_of_a_concave_l_shape():
    # L-shape: the unit-2 square minus its top-right unit square.
    poly = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    px = np.array([0.5, 1.5, 0.5, 1.5, -0.5, 2.5, 0.5])
    py = np.array([0.5, 0.5, 1.5, 1.5, 0.5, 0.5, 2.5])
    inside = points_in_polygon(px, py, poly)
    np.testing.assert_array_equal(inside, [True, True, True, False, False, False, False])


def test_points_in_polygon_agrees_with_matplotlib_on_random_star_polygons():
    from matplotlib.path import Path
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(0.3, 3.0, n)
        poly = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)]) + rng.normal(size=2)
        pts = rng.uniform(-4, 4, size=(500, 2))
        expected = Path(poly).contains_points(pts)
        np.testing.assert_array_equal(points_in_polygon(pts[:, 0], pts[:, 1], poly), expected)
