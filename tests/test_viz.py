"""viz: forward-up orientation, metric extents, and a Figure from every function."""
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

GRID = BEVGrid(GridConfig(nx=32, ny=32))  # x in [-50, 100] m (4.6875 m cells), y in [-50, 50] m


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _display(ax, x, y):
    """Display (pixel) coordinates of the ego-frame point (x, y) on a BEV Axes."""
    ax.figure.canvas.draw()
    return ax.transData.transform((y, x))


def _brightest_pixel(fig):
    """(column, row-from-bottom) of the brightest pixel of a rendered figure."""
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float)
    row, col = np.unravel_index(rgba.sum(-1).argmax(), rgba.shape[:2])
    return col, rgba.shape[0] - 1 - row


def test_bev_axes_limits_are_metric_and_forward_up():
    fig, ax = plt.subplots()
    assert isinstance(viz.bev_axes(ax, GRID), Figure)
    assert ax.get_xlim() == (50.0, -50.0)  # +y (left) on the left
    assert ax.get_ylim() == (-50.0, 100.0)  # +x (forward) up


def test_point_ahead_is_above_and_point_left_is_left_of_origin():
    fig, ax = plt.subplots()
    viz.points_bev(ax, np.array([[40.0, 0.0, 0.0], [0.0, 20.0, 0.0]]), grid=GRID)
    origin, ahead, left = _display(ax, 0, 0), _display(ax, 40, 0), _display(ax, 0, 20)
    assert ahead[1] > origin[1] + 10 and abs(ahead[0] - origin[0]) < 1e-6
    assert left[0] < origin[0] - 10 and abs(left[1] - origin[1]) < 1e-6


def test_bev_image_draws_cell_ahead_left_in_the_upper_left():
    img = np.zeros(GRID.shape)
    i, j, _ = GRID.cell_index(np.array([80.0]), np.array([40.0]))  # far ahead, far left
    img[i[0], j[0]] = 1.0
    fig, ax = plt.subplots(figsize=(4, 4), dpi=60)
    viz.bev_image(ax, img, GRID, cmap="gray", vmin=0, vmax=1)
    ax.set_axis_off()
    fig.patch.set_facecolor("black")
    col, row = _brightest_pixel(fig)
    centre = _display(ax, 80.0, 40.0)
    assert abs(col - centre[0]) < 6 and abs(row - centre[1]) < 6
    origin = _display(ax, 0.0, 0.0)
    assert row > origin[1] and col < origin[0]


def test_bev_image_extent_matches_grid_for_coarser_maps():
    fig, ax = plt.subplots()
    viz.bev_image(ax, torch.rand(8, 8), GRID)
    left, right, bottom, top = ax.images[0].get_extent()
    assert (left, right, bottom, top) == (GRID.y_min, GRID.y_max, GRID.x_min, GRID.x_max)
    with pytest.raises(ValueError, match="2-D"):
        viz.bev_image(ax, np.zeros((2, 3, 4)), GRID)


def test_flow_arrows_point_along_the_metric_flow():
    flow = np.zeros((2,) + GRID.shape)
    flow[1] = 5.0  # 5 m to the left everywhere
    fig, ax = plt.subplots()
    viz.flow_panel(ax, flow, GRID, stride=8)
    q = next(c for c in ax.collections if hasattr(c, "U"))  # the Quiver
    assert np.allclose(q.U, 5.0) and np.allclose(q.V, 0.0)
    base = q.get_offsets()[0]
    ax.figure.canvas.draw()
    tail, tip = ax.transData.transform(base), ax.transData.transform(base + [5.0, 0.0])
    assert tip[0] < tail[0]  # drawn towards the left of the page
    assert len(q.U) == (GRID.nx // 8) * (GRID.ny // 8)  # subsampled


def test_trajectories_start_at_origin_and_show_every_mode():
    T = 5
    tau = torch.arange(1, T + 1, dtype=torch.float32)[:, None]
    straight = torch.cat([3 * tau, 0 * tau], 1)  # (T, 2)
    modes = torch.stack([straight + torch.tensor([0.0, k - 1.0]) * tau for k in range(3)])  # (3, T, 2)
    fig, ax = plt.subplots()
    out = viz.trajectories(ax, gt=straight, prelim=modes[1], refined=modes[1], modes=modes, cv_prior=straight,
                           selected=1, grid=GRID)
    assert isinstance(out, Figure)
    lines = [ln for ln in ax.lines if ln.get_label() != "_nolegend_"]
    assert len(lines) >= 3 + 4  # three candidates, four named curves (plus the ego marker)
    for ln in ax.lines[:7]:
        assert tuple(ln.get_xydata()[0]) == (0.0, 0.0)
    assert max(ln.get_linewidth() for ln in ax.lines[:3]) == ax.lines[1].get_linewidth()


def test_trajectories_zoom_keeps_forward_up():
    fig, ax = plt.subplots()
    viz.trajectories(ax, gt=np.array([[5.0, 0.0], [10.0, 2.0]]))
    (l, r), (b, t) = ax.get_xlim(), ax.get_ylim()
    assert l > r and t > b and t >= 10.0


def test_message_channels_one_panel_per_channel_and_symmetric_colours():
    msg = torch.zeros(3, 8, 8)
    msg[1, 2, 3] = -2.0
    fig, axes = plt.subplots(1, 4)
    viz.message_channels(axes, msg, GRID)
    assert [len(a.images) for a in axes] == [1, 1, 1, 0] and not axes[3].axison
    assert axes[1].images[0].get_clim() == (-2.0, 2.0)


def test_mode_scores_are_probabilities():
    fig, ax = plt.subplots()
    viz.mode_scores(ax, torch.tensor([0.0, 1.0, 2.0]), rho=[1.0, 1.1, 0.9], selected=2)
    heights = np.array([p.get_height() for p in ax.patches])
    assert heights.sum() == pytest.approx(1.0) and heights.argmax() == 2


def test_kappa_curve_matches_the_equation():
    fig, ax = plt.subplots()
    viz.kappa_curve(ax, tau_c=0.5, dt_mark=0.5)
    dt, kappa = ax.lines[0].get_xydata().T
    assert np.allclose(kappa, np.exp(-np.abs(dt) / 0.5))
    assert ax.lines[1].get_xydata()[0, 1] == pytest.approx(np.exp(-1.0))


def test_every_plot_function_returns_a_figure_on_small_inputs():
    rng = np.random.default_rng(0)
    bev = (rng.random((3, 3) + GRID.shape) < 0.2).astype(float)  # (H, 3, X, Y)
    boxes = np.array([[10.0, 5.0, 4.0, 2.0, 0.3]])
    fig, ax = plt.subplots(2, 3)
    results = [
        viz.bev_channels(ax[0], bev[-1], GRID), viz.bev_history(ax, bev, GRID),
        viz.occupancy_panel(ax[0, 0], rng.random(GRID.shape), GRID, gt=rng.random(GRID.shape) > 0.9,
                            background=np.ones(GRID.shape)),
        viz.reliability_map(ax[0, 1], rng.random((8, 8)), GRID, infra_xy=(20.0, 10.0)),
        viz.camera_image(ax[0, 2], torch.rand(3, 16, 16)),
        viz.camera_image(ax[0, 2], np.zeros((8, 8, 3), np.uint8)),
        viz.boxes_bev(ax[1, 0], boxes), viz.ego_marker(ax[1, 0]),
        viz.points_bev(ax[1, 1], rng.random((50, 4)) * 40, rng.random((50, 4)) * 40, GRID, max_points=10),
        viz.horizon_profile(ax[1, 2], np.ones((2, 4)), labels=["a", "b"]),
        viz.rate_distortion_plot(ax[1, 2], [{"bits": 8, "channels": 1, "bytes_per_s": 10.0,
                                             "rel_error": 0.1}],
                                 dense_bytes=100.0),
    ]
    assert all(r is fig for r in results)
    assert not ax[1, 0].axison  # the first difference panel of bev_history has no predecessor


def test_points_bev_subsampling_is_seeded():
    pts = np.random.default_rng(1).random((500, 3)) * 30
    a = viz._subsample(pts, 50, seed=3)
    assert len(a) == 50 and np.array_equal(a, viz._subsample(pts, 50, seed=3))


def test_bev_overlay_colours_ego_infra_and_both():
    ego, inf = np.zeros(GRID.shape), np.zeros(GRID.shape)
    ego[3, 4] = inf[10, 20] = 1.0
    ego[20, 8] = inf[20, 8] = 1.0
    fig, ax = plt.subplots()
    viz.bev_overlay(ax, ego, inf, GRID)
    rgb = ax.images[0].get_array()  # (X, Y, 3), row i along x
    assert rgb[3, 4].argmax() == 2 and rgb[3, 4, 0] < 0.5  # ego only: blue
    assert rgb[10, 20].argmax() == 0 and rgb[10, 20, 2] < 0.5  # roadside only: red
    assert rgb[20, 8, 0] > 0.9 and rgb[20, 8, 2] > 0.9 and rgb[20, 8, 1] < 0.5  # both: magenta
    assert np.allclose(rgb[0, 0], 1.0)  # neither: white


def test_pose_arrow_points_along_the_heading():
    fig, ax = plt.subplots()
    viz.bev_axes(ax, GRID)
    viz.pose_arrow(ax, 10.0, 5.0, np.pi / 2, length=8.0)  # heading +y: to the left
    arrow = ax.texts[-1]
    assert np.allclose(arrow.xy, (13.0, 10.0)) and np.allclose(arrow.xyann, (5.0, 10.0))


def test_sizing_figure_draws_each_run_against_its_training_hours():
    runs = [{"width": w, "seed": s, "step_s": 0.5 * w,
             "val": [{"step": 100, "criterion": 2.0, "l2_avg": 1.0, "iou_avg": 10.0},
                     {"step": 200, "criterion": 1.5 + 0.1 * s, "l2_avg": 0.8, "iou_avg": 20.0 + w}]}
            for w in (1, 2) for s in (0, 1)]
    fig = viz.sizing_figure(runs)
    curves = fig.axes[0].get_lines()
    assert isinstance(fig, Figure) and len(fig.axes) == 3 and len(curves) == 4
    x2_s1 = curves[3]
    assert np.allclose(x2_s1.get_xdata(), [100 * 1.0 / 3600, 200 * 1.0 / 3600])      # step x 1.0 s/step
    assert np.allclose(x2_s1.get_ydata(), [2.0, 1.6])
    assert [line.get_ydata()[0] for line in fig.axes[2].get_lines()] == [21.0, 21.0, 22.0, 22.0]


def test_ablation_changes_figure_orients_worse_to_the_right():
    def d(change, lo, hi, margin, holds):
        return {"change": change, "interval": [lo, hi], "margin": margin, "holds": holds}

    verdicts = {"A": {"l2_avg": d(0.3, 0.1, 0.5, 0.05, True), "iou_avg": d(-2.0, -3.0, -1.0, 0.5, True)},
                "B": {"l2_avg": d(-0.1, -0.2, 0.1, 0.2, False), "iou_avg": d(1.0, 0.5, 1.5, 0.1, False)}}
    paper = {"A": {"l2_avg": 0.14, "iou_avg": -3.27}, "B": {"l2_avg": 0.05, "iou_avg": -0.5}}
    fig = viz.ablation_changes_figure(verdicts, paper, {"l2_avg": "L2 (m)", "iou_avg": "IoU (points)"},
                                      {"l2_avg": False, "iou_avg": True})
    l2, iou = fig.axes[:2]
    dots = [ln for ln in iou.get_lines() if ln.get_marker() == "o" and len(ln.get_xdata())]
    assert [float(ln.get_xdata()[0]) for ln in dots] == [2.0, -1.0]  # a lower IoU is worse: drawn right
    bars = [ln for ln in l2.get_lines() if ln.get_linewidth() == 3 and len(ln.get_xdata())]
    assert np.allclose(bars[0].get_xdata(), [0.1, 0.5]) and np.allclose(bars[1].get_xdata(), [-0.2, 0.1])
    diamonds = [ln for ln in iou.get_lines() if ln.get_marker() == "D" and len(ln.get_xdata())]
    assert [float(ln.get_xdata()[0]) for ln in diamonds] == [3.27, 0.5]
    assert [t.get_text() for t in l2.get_yticklabels()] == ["A", "B"]


def test_occupancy_panel_has_the_standard_legend_and_an_optional_colorbar():
    occ = np.zeros(GRID.shape)
    occ[10:14, 20:24] = 0.9
    fig, ax = plt.subplots()
    viz.occupancy_panel(ax, occ, GRID, gt=occ > 0.5, colorbar=True)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["predicted O (shade = probability)", "O = 0.30 contour", "ground truth"]
    assert len(fig.axes) == 2 and fig.axes[1].get_ylabel() == "occupancy probability O"
    _, ax2 = plt.subplots()
    viz.occupancy_panel(ax2, occ, GRID, legend=False)
    assert ax2.get_legend() is None
    plt.close("all")


def test_fault_curve_panels_start_at_zero():
    # IoU 79.5-79.7 %: a value axis from zero keeps a 0.2-point change small on the page
    values = {"l2_avg": [0.50, 0.51, 0.52], "iou_avg": [79.7, 79.6, 79.5]}
    series = {k: {kind: ([0.1, 0.5, 1.0], v) for kind in ("delay", "delay_hidden", "calib_m", "calib_deg")}
              for k, v in values.items()}
    fig = viz.fault_curves_figure({"series": series, "ego": {"l2_avg": 0.55, "iou_avg": 70.0}, "samples": 4})
    for ax in fig.axes:
        low, high = ax.get_ylim()
        assert low == 0.0 and high > (79.7 if ax.get_ylabel().startswith("occupied") else 0.55)


def test_zoom_to_cells_frames_the_cells_and_the_ego():
    cx, cy = GRID.cell_centers_np()
    mask = np.zeros(GRID.shape, bool)
    i, j = np.unravel_index(np.argmin(np.hypot(cx - 30.0, cy - 10.0)), GRID.shape)  # a cell near (30, 10) m
    mask[i, j] = True
    fig, ax = plt.subplots()
    viz.bev_axes(ax, GRID)
    viz.zoom_to_cells(ax, mask, GRID, margin=5.0, min_radius=1.0)
    (left, right), (bottom, top) = ax.get_xlim(), ax.get_ylim()
    x, y = cx[i, j], cy[i, j]                 # about (30, 10): x spans more, so it sets the half-size
    assert (bottom, top) == pytest.approx((-5.0, x + 5.0))                  # ego and cell, 5 m margin
    assert (left, right) == pytest.approx((y / 2 + x / 2 + 5.0, y / 2 - x / 2 - 5.0))  # +y on the left
    before = (ax.get_xlim(), ax.get_ylim())
    viz.zoom_to_cells(ax, np.zeros(GRID.shape), GRID)
    assert (ax.get_xlim(), ax.get_ylim()) == before
    plt.close("all")


def test_command_names_are_the_contract_spelling():
    from v2xwam_lite.contract import COMMANDS

    assert viz.COMMAND_NAMES == {0: "follow", 1: "left", 2: "right", 3: "stop"}
    assert tuple(viz.COMMAND_NAMES.values()) == COMMANDS


def test_replay_frames_at_draws_a_collision_frame_from_the_keyframe_before_it():
    def frame(t, event=None, inputs=True):
        return {"t": t, "event": event, "drivable": np.ones((4, 4)) if inputs else None,
                "occ": np.zeros((4, 4)) if inputs else None, "plan": np.zeros((10, 2)) if inputs else None}

    crashed = [frame(1.5), frame(2.0), frame(2.3, "collision with a Car", inputs=False)]
    drove_on = [frame(1.5), frame(2.0), frame(2.5), frame(3.0)]
    first, second = viz.replay_frames_at([crashed, drove_on], 3)
    assert first["t"] == 2.0 and first["drivable"] is not None
    assert first["event"] == "collision with a Car at t = 2.3 s"
    assert second["t"] == 3.0 and second["event"] is None
    assert viz.replay_frames_at([crashed], 1)[0] is crashed[1]
