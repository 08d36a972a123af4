"""The demo's figures and targets table: the sample rule, the zoom window, the captions' geometry, the
edited-plan world, the rendered panels (predicted occupancy drawn where it is, inside the window), and
the targets' bootstrap intervals and ties."""
import dataclasses
import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib import colormaps  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402

from v2xwam_lite import qualitative, target_stats, viz  # noqa: E402
from v2xwam_lite.config import GridConfig, ModelConfig  # noqa: E402
from v2xwam_lite.contract import random_batch  # noqa: E402
from v2xwam_lite.evaluate import evaluate_model  # noqa: E402
from v2xwam_lite.geometry import BEVGrid  # noqa: E402
from v2xwam_lite.metrics import SampleTallies, resample_indices  # noqa: E402
from v2xwam_lite.model.wam import V2XWAM  # noqa: E402
from v2xwam_lite.report import table_markdown  # noqa: E402
from v2xwam_lite.studies.diagnostics import target_checks  # noqa: E402
from v2xwam_lite.viz.demo import DIFF_FLOOR, OCC_CMAP  # noqa: E402

# 1 m cells: x (forward) in [-10, 30] m, y (left) in [-10, 10] m
GRID = BEVGrid(GridConfig(x_min=-10.0, x_max=30.0, y_min=-10.0, y_max=10.0, nx=40, ny=20))
STEPS, T = (2, 4, 6), 6


def _cells(x0, x1, y0, y1, grid=GRID) -> np.ndarray:
    """(X, Y) bool: the cells whose centre lies in [x0, x1] x [y0, y1] metres."""
    cx, cy = grid.cell_centers_np()
    return (cx >= x0) & (cx <= x1) & (cy >= y0) & (cy <= y1)


def _sample(road=(), occ=(), command: int = 1) -> dict:
    """A sample driving straight ahead at 2 m per step, with roadside-only and other occupied boxes."""
    traj = torch.stack([2.0 * torch.arange(1, T + 1, dtype=torch.float32), torch.zeros(T)], -1)
    ro = torch.zeros(T, *GRID.shape, dtype=torch.bool)
    for box in road:
        ro[:] |= torch.from_numpy(_cells(*box))
    gt = ro.clone()
    for box in occ:
        gt[:] |= torch.from_numpy(_cells(*box))
    return {"traj": traj, "traj_valid": torch.ones(T, dtype=torch.bool), "occ": gt.float(),
            "occ_roadside_only": ro, "world_valid": torch.ones(T, dtype=torch.bool),
            "drivable": torch.from_numpy(_cells(-10, 30, -3, 3)).float()[None],
            "command": torch.tensor(command),
            "meta": {"sequence": "0001", "vehicle_frame": "000110"}}


# --------------------------------------------------------------------------- the rules
def test_zoom_window_grows_to_the_minimum_and_its_aspect_and_stays_in_the_grid():
    pts = np.array([[0.0, 0.0], [10.0, 2.0]])
    # box [-5, 15] x [-5, 7] grows about its centre to 30 x 24 (ratio 1.25 already)
    assert qualitative.zoom_window(pts, margin=5.0, min_size=(30.0, 24.0)) == (-10.0, 20.0, -11.0, 13.0)
    # 60 m long and 0 m wide: the y extent grows to 60 / (40 / 30) = 45 m
    assert qualitative.zoom_window(np.array([[0.0, 0.0], [60.0, 0.0]]), margin=0.0) == (
        0.0, 60.0, -22.5, 22.5)
    # a window past the grid's far end moves back inside it; one wider than the grid is cut to it
    big = BEVGrid(GridConfig())                                     # x in [-50, 100], y in [-50, 50]
    assert qualitative.zoom_window(np.array([[95.0, 0.0]]), margin=0.0, grid=big) == (
        60.0, 100.0, -15.0, 15.0)
    assert qualitative.zoom_window(np.array([[0.0, 0.0], [12.0, 3.0]]), min_size=(20.0, 15.0), grid=GRID) == (
        -6.0, 18.0, -8.0, 10.0)                                     # y: [-7.5, 10.5] shifted by -0.5
    with pytest.raises(ValueError, match="non-empty finite"):
        qualitative.zoom_window(np.zeros((0, 2)))


def test_the_sample_with_most_roadside_only_cells_near_its_path_is_picked_first_on_a_tie():
    far = _sample(road=[(10, 12, 8, 10)])                           # 8.5 m left of the path: > 5 m
    near = _sample(road=[(4, 6, 1, 3)])                             # 2 x 2 cells beside the path
    also = _sample(road=[(8, 10, -3, -1)])                          # as many cells, later
    radius = 5.0
    assert qualitative.roadside_presence(near, GRID, STEPS, radius) == (12, 12)  # 4 cells x 3 horizons
    assert qualitative.roadside_presence(far, GRID, STEPS, radius) == (0, 0)
    pick = qualitative.pick_message_sample([far, near, also], GRID, STEPS, radius=radius)
    assert (pick["index"], pick["roadside_cells"]) == (1, 12) and "roadside-only" in pick["rule"]
    # without any roadside-only actor near a path: the most occupied cells near it
    plain = [_sample(occ=[(4, 5, 1, 2)]), _sample(occ=[(4, 6, 1, 3)])]
    pick = qualitative.pick_message_sample(plain, GRID, STEPS, radius=radius)
    assert (pick["index"], pick["roadside_cells"], pick["occupied_cells"]) == (1, 0, 12)
    assert pick["rule"].startswith("no sample has a roadside-only actor")


def test_box_gap_clearance_and_along_track_offset_in_closed_form():
    unit = [0.0, 0.0, 1.0, 1.0, 0.0]
    assert qualitative.box_gap(unit, [3.0, 0.0, 1.0, 1.0, 0.0]) == pytest.approx(2.0)
    # a 45-degree box reaches half its diagonal towards the other
    assert qualitative.box_gap(unit, [3.0, 0.0, 1.0, 1.0, math.pi / 4]) == pytest.approx(
        3.0 - 0.5 - math.sqrt(0.5))
    assert qualitative.box_gap(unit, [0.5, 0.5, 1.0, 1.0, 0.3]) == 0.0                 # overlapping
    # the ego (4.084 x 1.85 m, centred 0.5 m ahead of the waypoint) drives along x at 1 m per step
    # past a 4 x 2 m box centred at (10, 4): side by side the gap is 4 - 1 - 0.925 m
    traj = torch.stack([torch.arange(1.0, 11.0), torch.zeros(10)], -1)
    agents = torch.tensor([10.0, 4.0, 4.0, 2.0, 0.0]).expand(10, 1, 5)
    valid = torch.ones(10, 1, dtype=torch.bool)
    assert qualitative.clearance(traj, agents, valid, 10) == pytest.approx(2.075)
    front = 3.0 + 0.5 + 4.084 / 2                                            # the ego's front at step 3
    assert qualitative.clearance(traj, agents, valid, 3) == pytest.approx(math.hypot(8.0 - front, 2.075))
    assert qualitative.clearance(traj, agents, torch.zeros(10, 1, dtype=torch.bool), 10) == math.inf
    gt = torch.stack([2.0 * torch.arange(1.0, 7.0), torch.zeros(6)], -1)
    assert qualitative.along_track(gt + torch.tensor([1.0, 0.0]), gt, 6) == pytest.approx(1.0)
    assert qualitative.along_track(gt - torch.tensor([1.5, 0.0]), gt, 6) == pytest.approx(-1.5)
    assert qualitative.along_track(gt + torch.tensor([0.0, 3.0]), gt, 6) == pytest.approx(0.0)


# --------------------------------------------------------------------------- the figures
def _render(fig) -> np.ndarray:
    """The figure's pixels, (rows, cols, 3) RGB in 0..255, drawn once."""
    FigureCanvasAgg(fig)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float)


def _occupancy_pixels(rgb, ax, threshold: float = 0.30, tol: float = 10.0) -> np.ndarray:
    """(P, 2) ego-frame (x, y) metres of the pixels of ``ax`` drawn in the occupancy colours >= threshold.

    ``rgb``: :func:`_render` of the Axes' figure.
    """
    height = rgb.shape[0]
    box = ax.get_window_extent()
    c0, c1 = int(math.ceil(box.x0)) + 2, int(box.x1) - 2                     # the frame's inside
    r0, r1 = height - int(box.y1) + 2, height - int(math.ceil(box.y0)) - 2
    crop = rgb[r0:r1, c0:c1]
    colours = 255.0 * colormaps[OCC_CMAP](np.linspace(threshold, 1.0, 64))[:, :3]      # (64, 3)
    code = crop.astype(np.int64) @ np.array([65536, 256, 1])                       # one int per colour
    unique, which = np.unique(code, return_inverse=True)                           # few colours: test those
    rgb_unique = np.stack([unique // 65536, unique // 256 % 256, unique % 256], -1).astype(float)
    match = np.linalg.norm(rgb_unique[:, None] - colours, axis=-1).min(-1) < tol
    near = match[which.reshape(-1)].reshape(crop.shape[:2])                        # (rows, cols)
    rows, cols = np.nonzero(near)
    display = np.stack([cols + c0 + 0.5, height - (rows + r0 + 0.5)], -1)
    yx = ax.transData.inverted().transform(display)
    return yx[:, ::-1]


def _analytic_view() -> dict:
    """A message view of one model whose occupancy is a 0.9 blob on [10, 13] x [2, 4] m at every step."""
    sample = _sample(occ=[(5, 7, -5, -3)])
    occ = torch.zeros(T, *GRID.shape)
    occ[:, torch.from_numpy(_cells(10, 13, 2, 4))] = 0.9
    window = qualitative.zoom_window(np.array([[0.0, 0.0], [12.0, 3.0]]), min_size=(20.0, 15.0), grid=GRID)
    return {"grid": GRID, "window": window, "steps": STEPS, "dt": 0.5, "sample": sample, "threshold": 0.30,
            "outputs": {"v2x": {"occ": occ, "traj": sample["traj"]}}, "captions": {"v2x": "the blob"},
            "names": {"v2x": "V2X-WAM"}, "rule": "the only sample", "index": 0}


def test_message_figure_draws_the_predicted_occupancy_where_it_is_inside_the_window():
    view = _analytic_view()
    fig = viz.message_figure(view)
    axes = [a for a in fig.axes if a.get_title() in ("1 s", "2 s", "3 s")]
    assert len(axes) == 3
    rgb = _render(fig)
    for ax in axes:
        assert (ax.get_ylim(), ax.get_xlim()) == ((-6.0, 18.0), (10.0, -8.0))      # the window, forward-up
        xy = _occupancy_pixels(rgb, ax)
        assert len(xy) > 100                                                      # the blob, not blank
        # every occupancy pixel lies on the blob's cells (centres 10.5..12.5, 2.5..3.5: edges +-0.5 m)
        assert xy[:, 0].min() > 9.8 and xy[:, 0].max() < 13.2
        assert xy[:, 1].min() > 1.8 and xy[:, 1].max() < 4.2
    assert "the blob" in [t.get_text() for t in fig.texts]


def test_tiny_models_view_and_the_edited_plan_world():
    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    models = {"v2x": V2XWAM(cfg).eval(), "ego_only": V2XWAM(dataclasses.replace(cfg, use_infra=False)).eval()}
    batch = random_batch(cfg, 3, seed=1)
    samples = [{k: v[i] if isinstance(v, torch.Tensor) else {m: v[m][i] for m in v}
                for k, v in batch.items()} for i in range(3)]
    grid = BEVGrid(cfg.grid)
    view = qualitative.message_view(models, samples, cfg)
    counts = [qualitative.roadside_presence(s, grid, cfg.report_steps)[0] for s in samples]
    assert view["index"] == int(np.argmax(counts)) and list(view["outputs"]) == ["v2x", "ego_only"]
    x0, x1, y0, y1 = view["window"]
    path = qualitative.true_path(view["sample"])[:max(cfg.report_steps) + 1]
    assert (path[:, 0] >= x0).all() and (path[:, 0] <= x1).all() and (path[:, 1] >= y0).all()
    assert (path[:, 1] <= y1).all()
    assert x1 - x0 >= qualitative.ZOOM_MIN[0] and y1 - y0 >= qualitative.ZOOM_MIN[1]
    scores = view["scores"]["v2x"]
    assert scores["l2_end"] == pytest.approx(float(torch.linalg.vector_norm(
        view["outputs"]["v2x"]["traj"][5] - view["sample"]["traj"][5])), rel=1e-5)
    assert f"L2 up to 3 s {scores['l2']:.2f} m" in view["captions"]["v2x"]
    assert "occupied IoU at 1/2/3 s" in view["captions"]["ego_only"]
    plan = view["outputs"]["v2x"]["traj_prelim"]
    # the unedited plan changes nothing; the edit at x0.5 halves every waypoint
    same = qualitative.coupling_view(models["v2x"], view["sample"], cfg, speed_scale=1.0, plan=plan)
    assert float(same["diff"].abs().max()) == 0.0 and set(same["max_change"].values()) == {0.0}
    half = qualitative.coupling_view(models["v2x"], view["sample"], cfg, window=view["window"])
    assert torch.allclose(half["edited"], 0.5 * half["plan"])
    assert torch.allclose(half["plan"], plan, atol=1e-6)
    assert torch.allclose(half["diff"], half["occ_edit"] - half["occ_plan"])
    assert half["max_change"]["3s"] == pytest.approx(float(half["diff"][5].abs().max()))
    assert half["max_change_window"]["3s"] <= half["max_change"]["3s"]
    # the figures carry the numbers: the largest change and the scale (built, not drawn)
    texts = [t.get_text() for t in viz.coupling_figure(view, half).texts]
    sizes = " / ".join(f"{v:.3f}" for v in half["max_change"].values())
    assert any(f"max |change| of O at 1/2/3 s {sizes}" in t for t in texts)
    lim = viz.difference_limit(half["diff"], grid, view["window"], cfg.report_steps)
    assert lim >= DIFF_FLOOR and any(f"\u00b1{lim:.3f}" in t for t in texts)
    texts = [t.get_text() for t in viz.message_figure(view).texts]
    assert view["captions"]["v2x"] in texts and view["captions"]["ego_only"] in texts
    names = qualitative.MODEL_NAMES
    assert any(t.startswith(f"{names['v2x']} minus {names['ego_only']}") for t in texts)
    with pytest.raises(ValueError, match="'v2x'"):
        qualitative.message_view({"ego_only": models["ego_only"]}, samples, cfg)


@pytest.mark.slow
def test_shipped_models_figures_show_occupancy_around_the_ego(tmp_path):
    from v2xwam_lite.evaluate import model_from_checkpoint, split_loader
    from v2xwam_lite.notebooks import checkpoint_path, data_root

    model, cfg = model_from_checkpoint(checkpoint_path())
    ego, _ = model_from_checkpoint(checkpoint_path("lite_default_ego_only.pt"))
    loader = split_loader(data_root(), cfg, "val", cache_dir=tmp_path / "cache")
    view = qualitative.message_view({"v2x": model, "ego_only": ego}, loader.dataset, cfg)
    coupling = qualitative.coupling_view(model, view["sample"], cfg, window=view["window"],
                               plan=view["outputs"]["v2x"]["traj_prelim"])
    paths = viz.save_demo_figures(view, coupling, tmp_path / "message.png", tmp_path / "coupling.png")
    assert all(p.stat().st_size > 50_000 for p in paths)
    fig = viz.message_figure(view)
    x0, x1, y0, y1 = view["window"]
    rgb = _render(fig)
    for ax in fig.axes[:3] + fig.axes[4:7]:        # the two models' rows of predicted occupancy
        assert ax.get_title() in ("1 s", "2 s", "3 s")
        xy = _occupancy_pixels(rgb, ax)
        assert len(xy) > 50
        assert (xy[:, 0] >= x0).all() and (xy[:, 0] <= x1).all() and (xy[:, 1] >= y0).all()
        assert (xy[:, 1] <= y1).all()
    # the targets on the shipped val split: every tie is a 0 against a 0, the title counts the samples
    runs = [evaluate_model(m, loader, c, diagnostics=True, per_sample=True)
            for m, c in ((model, cfg), (ego, dataclasses.replace(cfg, use_infra=False)))]
    res = target_stats.target_intervals(runs[0], runs[0]["per_sample"], runs[1], runs[1]["per_sample"])
    table = target_stats.interval_targets_table(res, "shipped val split")
    assert f"{len(loader.dataset)} samples" in table["title"]
    assert all(c["measured"] == c["reference"] == 0 for c in res["checks"] if c["tie"])


# --------------------------------------------------------------------------- the targets' intervals and ties
def test_is_tie_only_when_met_with_both_sides_zero():
    check = {"measured": 0.0, "reference": 0.0, "met": True}
    assert target_stats.is_tie(check)
    assert not target_stats.is_tie({**check, "reference": 0.5})
    assert not target_stats.is_tie({**check, "met": False})
    assert not target_stats.is_tie({"measured": 3, "reference": 3.0, "met": True})      # met at a threshold


def test_split_tables_are_the_sample_tallies_tables_of_every_resample_and_subset():
    cfg = ModelConfig.tiny()
    batch = random_batch(cfg, 6, seed=3)
    gen = torch.Generator().manual_seed(0)
    out = {"traj": batch["traj"] + 0.5 * torch.randn(batch["traj"].shape, generator=gen),
           "occ": torch.rand(batch["occ"].shape, generator=gen), "flow": batch["flow"]}
    out["traj"][:3] = batch["traj"][:3] + torch.tensor([0.0, 3.0])           # three plans 3 m to the left
    size = torch.tensor([4.0, 1.8, 0.0]).expand(3, cfg.horizon, 3)          # length, width, yaw
    batch["agents"][:3, :, 0] = torch.cat([out["traj"][:3], size], -1)
    batch["agents_valid"][:3, :, 0] = True                       # ... run into an actor the truth passes
    tallies = SampleTallies(cfg.report_steps, cfg.step_dt)
    tallies.update(out, batch)
    idx = resample_indices(6, 5, seed=2)
    subset = np.array([True, False, True, True, False, True])
    got = target_stats.split_tables(tallies, target_stats._weights(idx, 6))
    got_subset = target_stats.split_tables(tallies, target_stats._weights(idx, 6) * subset)
    assert float(np.nanmax(got["collision_avg"])) > 0
    for r, row in enumerate(idx):
        want, want_subset = tallies.table(row), tallies.table(row[subset[row]])
        for key in ("l2_avg", "collision_avg", "iou_avg"):
            assert got[key][r] == pytest.approx(want[key], rel=1e-12, nan_ok=True)
            assert got_subset[key][r] == pytest.approx(want_subset[key], rel=1e-12, nan_ok=True)


def _scrambled(cfg: ModelConfig) -> V2XWAM:
    """A tiny model whose weights are all moved off their initial values (zero-initialised heads
    included), so its plans, refinements and occupancies differ from sample to sample."""
    model = V2XWAM(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return model.eval()


@pytest.fixture(scope="module")
def tiny_runs():
    """The tiny default and its ego-only twin scored on six distinct and on four identical samples."""
    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    ego_cfg = dataclasses.replace(cfg, use_infra=False)
    models = [(_scrambled(cfg), cfg), (_scrambled(ego_cfg), ego_cfg)]
    distinct = random_batch(cfg, 6, seed=4)
    one = random_batch(cfg, 1, seed=5)
    one["agents_valid"][:] = False                       # no actor to hit: 0 % collisions for every planner
    same = {k: v.expand(4, *v.shape[1:]).clone() if isinstance(v, torch.Tensor) else {m: v[m] * 4 for m in v}
            for k, v in one.items()}
    return {name: [evaluate_model(m, [b], c, diagnostics=True, per_sample=True) for m, c in models]
            for name, b in (("distinct", distinct), ("same", same))}


def test_identical_samples_give_intervals_of_no_width_and_the_ties_are_marked(tiny_runs):
    v2x, ego = tiny_runs["same"]
    res = target_stats.target_intervals(v2x, v2x["per_sample"], ego, ego["per_sample"], resamples=50)
    checks = target_checks(v2x, ego)
    assert [c["target"] for c in res["checks"]] == [c["target"] for c in checks] and res["samples"] == 4
    for c, want in zip(res["checks"], checks):
        assert c["met"] == want["met"] and c["measured"] == pytest.approx(want["measured"], nan_ok=True)
        if math.isfinite(c["measured"]):                     # every resample is the split itself
            assert c["interval"] == pytest.approx([c["measured"]] * 2)
            assert c["reference_interval"] is None
        assert c["tie"] == (c["met"] and c["measured"] == 0 and c["reference"] == 0)
    table = target_stats.interval_targets_table(res, "random batch")
    text = table_markdown(table)
    assert "4 samples" in table["title"] and "95 % interval" in table["columns"]
    ties = sum(c["tie"] for c in res["checks"])
    assert ties >= 1 and res["checks"][3]["target"].startswith("collision rate") and res["checks"][3]["tie"]
    assert text.count("| tie (both 0) |") == ties and f"{ties} of them" in table["groups"][0]["name"]


def test_intervals_are_the_bootstrap_of_the_targets_recomputed_per_resample(tiny_runs):
    v2x, ego = tiny_runs["distinct"]
    res = target_stats.target_intervals(v2x, v2x["per_sample"], ego, ego["per_sample"], resamples=40, seed=7)
    first = res["checks"][0]
    assert first["target"] == "avg L2 / constant velocity"
    tallies = v2x["per_sample"].tallies
    ratios = [tallies["model"].table(row)["l2_avg"] / tallies["cv"].table(row)["l2_avg"]
              for row in resample_indices(6, 40, seed=7)]
    assert first["interval"] == pytest.approx(list(np.quantile(ratios, [0.025, 0.975])), rel=1e-9)
    # the message gain is paired: both models' IoUs on the same draws
    gain = next(c for c in res["checks"] if c["target"].startswith("IoU gain"))
    ego_t = ego["per_sample"].tallies["model"]
    gains = [tallies["model"].table(row)["iou_avg"] - ego_t.table(row)["iou_avg"]
             for row in resample_indices(6, 40, seed=7)]
    assert gain["interval"] == pytest.approx(list(np.quantile(gains, [0.025, 0.975])), rel=1e-9)


def test_per_sample_values_of_other_samples_are_refused(tiny_runs):
    (v2x, ego), (same, _) = tiny_runs["distinct"], tiny_runs["same"]
    with pytest.raises(ValueError, match="per-sample values give"):
        target_stats.target_intervals(v2x, same["per_sample"])
    with pytest.raises(ValueError, match="same samples"):
        target_stats.target_intervals(v2x, v2x["per_sample"], ego, same["per_sample"])
    with pytest.raises(ValueError, match="together"):
        target_stats.target_intervals(v2x, v2x["per_sample"], ego)
    with pytest.raises(ValueError, match="per_sample=True needs a model"):
        evaluate_model(None, [], ModelConfig.tiny(), per_sample=True)
