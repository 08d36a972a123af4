"""viz helpers of notebooks 06-09: zoom, FiLM maps, flow operators, transport, refinement, losses."""
import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from v2xwam_lite import viz  # noqa: E402
from v2xwam_lite.config import GridConfig  # noqa: E402
from v2xwam_lite.geometry import BEVGrid  # noqa: E402

GRID = BEVGrid(GridConfig(nx=32, ny=32))
LEAVES = [k for keys in viz.LOSS_GROUPS.values() for k in keys]


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_zoom_bev_is_forward_up_around_the_point():
    fig, ax = plt.subplots()
    assert viz.zoom_bev(ax, 10.0, -4.0, 5.0) is fig
    assert ax.get_xlim() == (1.0, -9.0)  # +y (left) on the left: y + r, y - r
    assert ax.get_ylim() == (5.0, 15.0)


def test_film_parameters_draws_scale_and_shift_per_horizon():
    T, C = 4, 3
    scale = 1.0 + 0.1 * torch.arange(T * C, dtype=torch.float32).reshape(T, C) / (T * C)
    shift = -torch.ones(T, C)
    fig, ax = plt.subplots(1, 2)
    assert viz.film_parameters(ax, scale, shift, dt=0.5, lambda_gamma=0.5) is fig
    im0, im1 = ax[0].images[0], ax[1].images[0]
    np.testing.assert_allclose(im0.get_array(), scale.numpy(), rtol=1e-6)
    assert im0.get_clim() == (0.5, 1.5)  # 1 +- lambda_gamma
    assert im1.get_clim() == (-1.0, 1.0)  # symmetric around zero shift
    assert im0.get_extent()[2:] == [0.25, 2.25]  # rows centred at tau dt = 0.5 .. 2.0 s


def test_flow_operators_plot_the_closed_forms():
    v_max, d0, d_max = 4.0, 0.1, 0.4
    fig, ax = plt.subplots(1, 2)
    viz.flow_operators(ax, v_max, d0, d_max, confidences=(0.0, 1.0))
    x, v = (np.asarray(a) for a in ax[0].lines[0].get_data())
    np.testing.assert_allclose(v, v_max * np.tanh(x / v_max), atol=1e-9)
    for line, d in zip(ax[1].lines[:2], (d0 + d_max, d0)):  # m = 0: d0 + d_max; m = 1: d0
        r, s = (np.asarray(a) for a in line.get_data())
        np.testing.assert_allclose(s, np.maximum(r - d, 0.0), atol=1e-5)


def test_occupancy_paths_shows_each_branch_at_each_step():
    T = 4
    occ = [torch.full((T, 32, 32), v) for v in (0.1, 0.2, 0.3)]
    for o in occ:
        o[:, 5, 7] = torch.arange(T, dtype=torch.float32) / T  # step-dependent cell
    fig, axes = plt.subplots(3, 2)
    viz.occupancy_paths(axes, *occ, GRID, steps=(2, 4), dt=0.5)
    assert axes[0, 0].get_title() == "direct, 1 s" and axes[2, 1].get_title() == "mixed, 2 s"
    for r, o in enumerate(occ):
        for c, s in enumerate((2, 4)):
            np.testing.assert_allclose(axes[r, c].images[-1].get_array(), o[s - 1].numpy(), rtol=1e-6)


def test_mixing_weights_bars_sum_to_one():
    mu = torch.tensor([0.2, 0.5, 0.9])
    fig, ax = plt.subplots()
    viz.mixing_weights(ax, mu)
    heights = np.array([p.get_height() for p in ax.patches]).reshape(2, 3)
    np.testing.assert_allclose(heights[0], mu.numpy(), rtol=1e-6)
    np.testing.assert_allclose(heights.sum(0), 1.0, rtol=1e-6)


def test_refinement_panel_zooms_to_the_plans():
    prelim = torch.stack([torch.arange(1, 6.0) * 4, torch.zeros(5)], -1)  # 4 .. 20 m ahead
    refined = prelim + torch.tensor([0.0, 1.0])
    fig, ax = plt.subplots()
    viz.refinement_panel(ax, prelim, refined, GRID, occ=torch.zeros(32, 32), margin=2.0)
    (left, right), (bottom, top) = ax.get_xlim(), ax.get_ylim()
    assert left > right  # forward-up: +y on the left
    assert bottom <= -2.0 and top >= 22.0  # ego origin and the farthest waypoint with the margin
    assert math.isclose(top - bottom, left - right)  # a square window in metres


def test_correction_profile_draws_delta_and_bound():
    delta = torch.tensor([[0.1, -0.2], [0.3, 0.4]])
    bound = torch.full((2, 2), 2.0)
    fig, ax = plt.subplots()
    viz.correction_profile(ax, delta, bound, dt=0.5)
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [0.1, 0.3], rtol=1e-6)  # dx
    np.testing.assert_allclose(ax.lines[1].get_ydata(), [2.0, 2.0])  # its +bound
    np.testing.assert_allclose(ax.lines[3].get_ydata(), [-0.2, 0.4], rtol=1e-6)  # dy
    np.testing.assert_allclose(ax.lines[0].get_xdata(), [0.5, 1.0])


def test_loss_contributions_sum_to_the_total_formula():
    parts = {k: 1.0 for k in LEAVES}
    world, flow = 0.5, 3.0
    c = viz.loss_contributions(parts, world, flow)
    # 8 plan + 2 safe leaves count once, 3 occupancy leaves
    # lambda_world, 3 flow leaves lambda_world lambda_flow
    assert sum(c.values()) == pytest.approx(10 + 3 * world + 3 * world * flow)
    assert c["flow_reg"] == pytest.approx(world * flow) and c["occ_final"] == pytest.approx(world)


def test_loss_parts_has_one_bar_per_leaf():
    parts = {k: torch.tensor(float(i + 1)) for i, k in enumerate(LEAVES)}
    fig, ax = plt.subplots()
    viz.loss_parts(ax, parts, world=1.0, flow=2.0, log=False)
    widths = {t.get_text(): p.get_width() for t, p in zip(ax.get_yticklabels(), ax.patches)}
    assert len(ax.patches) == len(LEAVES) == 16
    assert ax.get_yticklabels()[-1].get_text() == LEAVES[0]  # first part on top
    assert widths["plan_best"] == pytest.approx(1.0) and widths["flow_bg"] == pytest.approx(2.0 * 16)


def test_training_curves_plot_the_logged_rows():
    rows = [{"step": s, "loss": 10.0 / s, "plan": 1.0} for s in (1, 2, 4)]
    fig, ax = plt.subplots()
    assert isinstance(viz.training_curves(ax, rows, keys=("loss", "plan"), log=True), Figure)
    np.testing.assert_allclose(ax.lines[0].get_xdata(), [1, 2, 4])
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [10.0, 5.0, 2.5])
    assert ax.get_yscale() == "log" and len(ax.lines) == 2


def test_loss_curve_figure_draws_the_loss_and_its_running_mean(tmp_path):
    rows = [{"step": s, "loss": float(s)} for s in range(1, 7)]  # loss 1..6: a 3-step mean is 2..5
    fig = viz.loss_curve_figure(rows, title="short run", window=3)
    ax = fig.axes[0]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [1, 2, 3, 4, 5, 6])
    np.testing.assert_allclose(ax.lines[1].get_xdata(), [3, 4, 5, 6])
    np.testing.assert_allclose(ax.lines[1].get_ydata(), [2, 3, 4, 5])
    assert ax.lines[1].get_label() == "mean of 3 steps" and ax.get_title() == "short run"
    # fewer rows than the window: one mean over all of them
    ax1 = viz.loss_curve_figure(rows[:2], window=5).axes[0]
    np.testing.assert_allclose(ax1.lines[1].get_ydata(), [1.5])
    path = viz.save_loss_curve(rows, tmp_path / "loss.png")
    assert path == tmp_path / "loss.png" and path.stat().st_size > 0
    with pytest.raises(ValueError, match="rows is empty"):
        viz.loss_curve_figure([])
    with pytest.raises(ValueError, match="window must be at least 1"):
        viz.loss_curve_figure(rows, window=0)
