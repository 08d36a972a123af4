"""Teaching computations and widgets of notebooks 06-09.

Edited plans, world rollouts, dead-zone, warp, refinement.
"""
import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from utils import random_batch  # noqa: E402

from v2xwam_lite import V2XWAM, ModelConfig, viz, widgets  # noqa: E402
from v2xwam_lite.geometry import BEVGrid  # noqa: E402
from v2xwam_lite.model.planner import action_sequence  # noqa: E402

TINY = ModelConfig.tiny()
GRID = BEVGrid(TINY.grid)  # 32 x 32: 4.6875 m along x, 3.125 m along y
LEAVES = [k for keys in viz.LOSS_GROUPS.values() for k in keys]


@pytest.fixture(scope="module")
def run():
    """A tiny model (random weights), one sample, its scene encoding, plan and outputs."""
    torch.manual_seed(0)
    model = V2XWAM(TINY).eval()
    batch = random_batch(TINY, 1, torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(batch)
        scene = model.scene(batch)
        plan = model.planner(scene["Z"], batch["ego_state"][:, :2])
    return model, batch, out, scene, plan


def test_edit_plan_scales_and_offsets_from_the_origin():
    T = 4
    traj = torch.stack([torch.arange(1, T + 1.0), torch.zeros(T)], -1)  # (T, 2): 1 m per step
    assert torch.equal(widgets.edit_plan(traj), traj)
    half = widgets.edit_plan(traj[None], speed_scale=0.5)
    assert torch.allclose(half[0, :, 0], 0.5 * torch.arange(1, T + 1.0))
    side = widgets.edit_plan(traj, lateral_offset=2.0)
    assert torch.allclose(side[:, 1], torch.tensor([0.5, 1.0, 1.5, 2.0]))  # h_tau = tau / T times 2 m
    assert torch.equal(side[:, 0], traj[:, 0])


def test_world_under_plan_reproduces_the_forward_pass(run):
    model, _, out, scene, _ = run
    with torch.no_grad():
        w = widgets.world_under_plan(model, scene, out["traj_prelim"])
    for key in ("occ", "occ_direct", "flow", "world_tokens"):
        assert torch.allclose(w[key], out[key], atol=1e-5), key


def test_world_features_are_the_world_models_own_features(run):
    model, _, out, scene, _ = run
    traj = out["traj_prelim"]
    with torch.no_grad():
        f = widgets.world_features(model.world, scene, traj)
        args = (scene["F_w"], scene["F_h"], scene["Z"].mean(dim=1), traj, action_sequence(traj))
        g, again = model.world.features(*args), model.world(*args)
    assert set(f) == set(g) == {"U", "e_a", "gamma", "beta", "scale", "shift", "H_o", "H_v"}
    assert all(torch.equal(f[k], g[k]) for k in f)
    assert torch.equal(model.world.decode_occupancy(f["H_o"], 1)[1], again["occ_direct"])


def test_world_features_decode_to_the_direct_occupancy(run):
    model, _, out, scene, _ = run
    with torch.no_grad():
        f = widgets.world_features(model.world, scene, out["traj_prelim"])
        _, occ_direct = model.world.decode_occupancy(f["H_o"], 1)
    assert torch.allclose(occ_direct, out["occ_direct"], atol=1e-5)
    lam = TINY.lambda_gamma * torch.sigmoid(model.world.eta_a)
    assert bool(((f["scale"] - 1).abs() <= lam + 1e-6).all())  # |scale - 1| <= lambda_gamma alpha_a


def test_edited_action_changes_the_world_only_with_action_conditioning(run):
    model, _, out, scene, _ = run
    edited = widgets.edit_plan(out["traj_prelim"], 0.5, 3.0)
    blind = V2XWAM(TINY.replace(action_conditioning=False)).eval()
    blind.load_state_dict(model.state_dict())
    with torch.no_grad():
        on = [widgets.world_under_plan(model, scene, t)["occ"] for t in (out["traj_prelim"], edited)]
        off = [widgets.world_under_plan(blind, scene, t)["occ"] for t in (out["traj_prelim"], edited)]
    assert float((on[1] - on[0]).abs().max()) > 1e-6
    assert torch.equal(off[0], off[1])


def test_occupancy_change_counts():
    a, b = torch.zeros(4, 4), torch.zeros(4, 4)
    a[0, 0], b[1, 1], b[2, 2] = 1.0, 0.5, 0.2
    s = widgets.occupancy_change(a, b, threshold=0.3)
    assert s == {"changed": pytest.approx(1.7), "max_change": 1.0, "occupied_before": 1, "occupied_after": 1}


def test_action_world_explorer_redraws_on_an_edit(run):
    model, batch, out, scene, _ = run
    w = widgets.action_world_explorer(model, scene, out["traj_prelim"], GRID, step=2, gt=batch["occ"][0])
    assert isinstance(w.figure, Figure) and "total |dO| = 0.000 cells" in w.readout.value  # unedited plan
    first = w.figure
    w.controls["speed_scale"].value = 0.0
    assert w.figure is not first and "speed x0.00, lateral +0.0 m" in w.readout.value
    _, s = widgets.action_world_figure(model, scene, out["traj_prelim"], GRID, 0.0, 0.0, step=2)
    assert s["changed"] > 0.0 and s["end"] == (0.0, 0.0)  # standing still: the edited plan ends at the origin


def test_deadzone_figure_closed_form():
    raw = torch.zeros(2, 32, 32)
    raw[0] = 1.0  # 1 m along x everywhere
    conf = torch.ones(32, 32)  # m = 1: d = d0
    _, s = widgets.deadzone_figure(raw, conf, GRID, d0=0.25, d_max=0.5)
    assert s["kept"] == 1.0 and s["mean_raw"] == pytest.approx(1.0)
    assert s["mean_shrunk"] == pytest.approx(0.75, abs=1e-5)  # ||V^s|| = ||V^r|| - d
    _, s = widgets.deadzone_figure(raw, torch.zeros(32, 32), GRID, d0=0.25, d_max=1.0)  # d = 1.25 m > 1 m
    assert s["kept"] == 0.0 and s["mean_shrunk"] == 0.0
    w = widgets.deadzone_explorer(raw, conf, GRID, d0=0.25, d_max=0.5)
    assert "100.0 %" in w.readout.value
    w.controls["d0"].value = 1.0
    assert "0.0 %" in w.readout.value and "-> 0.000 m" in w.readout.value


@pytest.mark.parametrize("cells", [(2.0, -1.0), (0.5, 0.25)])
def test_warp_figure_moves_the_centroid_by_the_flow(cells):
    box = torch.zeros(32, 32)
    box[12:15, 14:18] = 1.0  # interior: nothing leaves the grid
    dx, dy = cells[0] * GRID.dx, cells[1] * GRID.dy  # metres
    _, s = widgets.warp_figure(box, GRID, dx, dy, center=(10.0, 0.0))
    assert s["mass_after"] == pytest.approx(s["mass_before"], rel=1e-5)  # bilinear warping
                                                                         # keeps interior mass
    assert s["shift"][0] == pytest.approx(dx, abs=1e-4) and s["shift"][1] == pytest.approx(dy, abs=1e-4)
    assert torch.equal(widgets.constant_flow(GRID, dx, dy, batch=2)[1, :, 3, 4], torch.tensor([dx, dy]))


def test_warp_explorer_reports_the_shift():
    box = torch.zeros(32, 32)
    box[12:15, 14:18] = 1.0
    w = widgets.warp_explorer(box, GRID, center=(10.0, 0.0))
    w.controls["dx"].value, w.controls["dy"].value = GRID.dx, 0.0
    assert f"centroid moved by ({GRID.dx:+.2f}, +0.00) m" in w.readout.value


def test_refinement_bound_and_figure(run):
    model, _, _, scene, plan = run
    bound = widgets.refinement_bound(model.refiner, TINY.horizon)
    h = torch.arange(1, TINY.horizon + 1.0) / TINY.horizon
    assert torch.allclose(bound, torch.tensor(TINY.s_ref) * h[:, None] ** TINY.gamma_r)
    _, s = widgets.refinement_figure(model, scene, plan, GRID)
    assert s["max_correction"] == 0.0  # f_ref's output layer starts at zero: refinement is the identity
    torch.manual_seed(1)
    torch.nn.init.normal_(model.refiner.f_ref[-1].weight, std=5.0)
    try:
        _, s = widgets.refinement_figure(model, scene, plan, GRID, speed_scale=0.5)
        w = widgets.refinement_explorer(model, scene, plan, GRID)
    finally:
        torch.nn.init.zeros_(model.refiner.f_ref[-1].weight)
    assert 0.0 < s["max_correction"] <= float(bound.max()) + 1e-6
    assert 1 <= s["max_step"] <= TINY.horizon
    assert s["max_correction"] <= float(bound[s["max_step"] - 1].max()) + 1e-6  # the bound of its own step
    assert all(abs(v) <= float(bound[-1].max()) + 1e-6 for v in s["final"])
    assert "largest correction" in w.readout.value


def test_loss_balance_shares():
    parts = {k: 1.0 for k in LEAVES}
    _, s = widgets.loss_balance_figure(parts, world=1.0, flow=2.0)
    assert s["total"] == pytest.approx(10 + 3 + 6)
    assert s["plan"] == pytest.approx(8 / 19) and s["flow"] == pytest.approx(6 / 19)
    w = widgets.loss_balance_explorer(parts)
    w.controls["world"].value = 0.0
    assert "total 10.000" in w.readout.value and "occ 0.0 %" in w.readout.value


def test_with_condition_replaces_the_command_and_scales_the_ego_state(run):
    _, batch, *_ = run
    edited = widgets.with_condition(batch, 3, 2.0)
    assert torch.equal(edited["command"], torch.full_like(batch["command"], 3))
    assert torch.equal(edited["ego_state"], 2.0 * batch["ego_state"])
    assert edited["bev_ego"] is batch["bev_ego"]                 # the sensors are left as they are


def test_command_explorer_reruns_the_model_with_the_command(run):
    model, batch, *_ = run
    w = widgets.command_explorer(model, batch, command=0)
    with torch.no_grad():
        want = model(widgets.with_condition(batch, 0))["traj"][0, -1]
    assert isinstance(w.figure, Figure)
    assert f"({float(want[0]):+.1f}, {float(want[1]):+.1f}) m" in w.readout.value
    first = w.figure
    w.controls["speed_scale"].value = 0.0
    with torch.no_grad():
        still = model(widgets.with_condition(batch, 0, 0.0))["traj"][0, -1]
    assert f"({float(still[0]):+.1f}, {float(still[1]):+.1f}) m" in w.readout.value and w.figure is not first
