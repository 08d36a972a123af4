"""Action-conditioned world model (model/world.py, Sec. 3.4) on inputs with closed-form answers."""
import pytest
import torch

from v2xwam_lite import BEVGrid, GridConfig, ModelConfig
from v2xwam_lite.model.world import (
    ModulatedState,
    WorldModel,
    adaptive_deadzone,
    flow_shrinkage,
    flow_ste,
    warp_bev,
)

CFG = ModelConfig.tiny()
B = 2
PAPER_GRID = BEVGrid(GridConfig())  # 1.171875 m x 0.78125 m cells


def make_world(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    return WorldModel(cfg)


def world_inputs(cfg=CFG, seed=1, b=B):
    """(F_w, F_h, z_bar, traj, actions) built directly, independent of the scene encoder."""
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.feat_size
    F_w = torch.randn(b, cfg.world_channels, h, w, generator=g)
    F_h = torch.randn(b, cfg.hr_channels, cfg.grid.nx, cfg.grid.ny, generator=g)
    z_bar = torch.randn(b, cfg.d_model, generator=g)
    traj = torch.cumsum(torch.rand(b, cfg.horizon, 2, generator=g) * torch.tensor([4.0, 0.5]), dim=1)
    actions = torch.diff(traj, dim=1, prepend=torch.zeros(b, 1, 2))
    return F_w, F_h, z_bar, traj, actions


def blob(grid: BEVGrid, x0: float, y0: float, sigma: float = 3.0) -> torch.Tensor:
    """(1, X, Y) Gaussian bump centred at metric (x0, y0)."""
    cx, cy = grid.cell_centers()
    return torch.exp(-((cx - x0) ** 2 + (cy - y0) ** 2) / (2 * sigma ** 2))[None]


def centroid(occ: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Metric centroid (x, y) of a (1, X, Y) field."""
    cx, cy = grid.cell_centers()
    m = occ[0]
    return torch.stack([(m * cx).sum() / m.sum(), (m * cy).sum() / m.sum()])


def constant_flow(grid: BEVGrid, dx: float, dy: float) -> torch.Tensor:
    """(1, 2, X, Y) constant metric flow."""
    return torch.tensor([dx, dy]).view(1, 2, 1, 1).expand(1, 2, grid.nx, grid.ny).clone()


# --------------------------------------------------------------------------- flow operators
def test_deadzone_endpoints():
    m = torch.tensor([0.0, 0.5, 1.0])
    torch.testing.assert_close(adaptive_deadzone(m, 0.05, 0.5), torch.tensor([0.55, 0.3, 0.05]))


def test_shrinkage_zeroes_short_and_shortens_long_vectors_by_d():
    flow = torch.tensor([[0.3, 0.0], [0.0, -0.4], [3.0, 4.0], [-6.0, 8.0]]).t().reshape(1, 2, 2, 2)
    dead = torch.tensor([[0.5, 0.5], [1.0, 2.5]]).reshape(1, 2, 2)
    out = flow_shrinkage(flow, dead, eps=1e-9)
    vec, orig = out.reshape(2, 4).t(), flow.reshape(2, 4).t()
    assert torch.count_nonzero(vec[:2]) == 0  # |V| = 0.3, 0.4 < d = 0.5
    torch.testing.assert_close(vec[2], torch.tensor([2.4, 3.2]))  # 5 m -> 4 m along (0.6, 0.8)
    torch.testing.assert_close(vec[3], torch.tensor([-4.5, 6.0]))  # 10 m -> 7.5 m along (-0.6, 0.8)
    lengths = vec.norm(dim=1)[2:]
    torch.testing.assert_close(lengths, orig.norm(dim=1)[2:] - dead.reshape(4)[2:])


def test_shrinkage_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="flow_shrinkage"):
        flow_shrinkage(torch.zeros(1, 2, 4, 4), torch.zeros(1, 4, 5))


def test_flow_ste_forward_is_shrunk_and_gradient_is_raw():
    raw = torch.randn(2, 2, 5, 5, requires_grad=True)
    dead = torch.full((2, 5, 5), 0.7, requires_grad=True)
    shrunk = flow_shrinkage(raw, dead)
    out = flow_ste(raw, shrunk)
    torch.testing.assert_close(out, shrunk)
    weight = torch.randn_like(raw)
    (weight * out).sum().backward()
    torch.testing.assert_close(raw.grad, weight)  # d V-hat / d V^r = identity
    assert dead.grad is None  # no gradient reaches the dead-zone through V-hat


# --------------------------------------------------------------------------- transport
def test_warp_zero_flow_is_identity():
    occ = torch.rand(2, 3, PAPER_GRID.nx, PAPER_GRID.ny)
    out = warp_bev(occ, torch.zeros(2, 2, PAPER_GRID.nx, PAPER_GRID.ny), PAPER_GRID)
    torch.testing.assert_close(out, occ, atol=1e-6, rtol=0)


def test_warp_integer_cell_shift_on_non_square_cells():
    occ = torch.zeros(1, PAPER_GRID.nx, PAPER_GRID.ny)
    occ[0, 40, 60] = 1.0
    flow = constant_flow(PAPER_GRID, 2 * PAPER_GRID.dx, -3 * PAPER_GRID.dy)  # 2.34375 m, -2.34375 m
    out = warp_bev(occ, flow, PAPER_GRID)
    assert out[0, 42, 57] == pytest.approx(1.0, abs=1e-5)
    assert out.sum() == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("dx, dy", [(3.7, 0.0), (0.0, -2.2), (-4.3, 5.1)])
def test_warp_moves_blob_by_metric_flow(dx, dy):
    occ = blob(PAPER_GRID, 20.0, 5.0)
    out = warp_bev(occ, constant_flow(PAPER_GRID, dx, dy), PAPER_GRID)
    moved = centroid(out, PAPER_GRID) - centroid(occ, PAPER_GRID)
    torch.testing.assert_close(moved, torch.tensor([dx, dy]), atol=2e-3, rtol=0)


def test_warp_pads_with_zero_outside_grid():
    occ = torch.ones(1, PAPER_GRID.nx, PAPER_GRID.ny)
    out = warp_bev(occ, constant_flow(PAPER_GRID, 10 * PAPER_GRID.dx, 0.0), PAPER_GRID)
    assert torch.count_nonzero(out[0, :10]) == 0  # the first 10 rows read from beyond x_min
    torch.testing.assert_close(out[0, 10:], torch.ones(PAPER_GRID.nx - 10, PAPER_GRID.ny))


def test_warp_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="warp_bev"):
        warp_bev(torch.zeros(1, 8, 8), torch.zeros(1, 2, 8, 8), PAPER_GRID)
    with pytest.raises(ValueError, match="warp_bev"):
        warp_bev(torch.zeros(1, 128, 128), torch.zeros(2, 2, 128, 128), PAPER_GRID)


# --------------------------------------------------------------------------- world model
def test_output_shapes_and_ranges():
    out = make_world()(*world_inputs())
    T, X, Y, d = CFG.horizon, CFG.grid.nx, CFG.grid.ny, CFG.d_model
    for k in ("occ", "occ_direct", "occ_transport", "motion_logits", "motion_conf", "occ_direct_logits"):
        assert out[k].shape == (B, T, X, Y), k
    assert out["flow"].shape == out["flow_raw"].shape == (B, T, 2, X, Y)
    assert out["occ_present"].shape == (B, X, Y) and out["mu_mix"].shape == (T,)
    assert out["world_tokens"].shape == (B, T, d)
    for k in ("occ", "occ_direct", "occ_transport", "occ_present", "motion_conf"):
        assert ((out[k] >= 0) & (out[k] <= 1)).all(), k
    assert (out["flow_raw"].abs() <= CFG.v_max).all()
    assert (out["flow"].norm(dim=2) <= out["flow_raw"].norm(dim=2) + 1e-6).all()


def test_occupancy_is_the_mix_of_direct_and_transported():
    out = make_world()(*world_inputs())
    mu = out["mu_mix"]
    tr1 = warp_bev(out["occ_present"], out["flow"][:, 0], BEVGrid(CFG.grid))
    torch.testing.assert_close(out["occ_transport"][:, 0], tr1)
    tr2 = warp_bev(out["occ"][:, 0], out["flow"][:, 1], BEVGrid(CFG.grid))
    torch.testing.assert_close(out["occ_transport"][:, 1], tr2)
    expected = mu[:, None, None] * out["occ_direct"] + (1 - mu[:, None, None]) * out["occ_transport"]
    torch.testing.assert_close(out["occ"], expected)


def test_flow_loss_sends_no_gradient_into_occupancy_branch():
    world = make_world()
    out = world(*world_inputs())
    (out["flow_raw"].square().sum() + out["motion_logits"].sum()).backward()
    occ_params = list(world.occ_core.parameters()) + list(world.occ_fuse.parameters())
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in occ_params)
    assert world.flow_core.proj.proj.weight.grad.abs().sum() > 0
    assert world.eta_ov.grad.abs() > 0  # the residual gate itself still learns


def test_occupancy_loss_reaches_occupancy_branch():
    world = make_world()
    world(*world_inputs())["occ_direct"].sum().backward()
    assert world.occ_core.proj.proj.weight.grad.abs().sum() > 0


def test_flow_gradient_does_not_reach_motion_head_through_ste():
    world = make_world(CFG.replace(flow_transport=False))
    world(*world_inputs())["flow"].square().sum().backward()
    assert world.f_m.weight.grad is None or world.f_m.weight.grad.abs().max() == 0
    assert world.f_v.weight.grad.abs().sum() > 0


def test_modulation_vanishes_when_alpha_a_goes_to_zero():
    world = make_world()
    with torch.no_grad():
        world.eta_a.fill_(-1e4)  # alpha_a = sigma(eta_a) = 0
    U = torch.randn(B, CFG.world_channels, 6, 5)
    gamma, beta = 3 * torch.randn(2, B, CFG.horizon, CFG.world_channels)
    expected = U[:, None].expand(-1, CFG.horizon, -1, -1, -1)
    torch.testing.assert_close(world.modulate(U, gamma, beta).dense(), expected)


def test_modulation_scale_is_bounded_by_lambda_gamma():
    world = make_world()
    with torch.no_grad():
        world.eta_a.fill_(1e4)  # alpha_a = 1
    U = torch.ones(1, CFG.world_channels, 2, 2)
    big = torch.full((1, CFG.horizon, CFG.world_channels), 50.0)
    out = world.modulate(U, big, torch.zeros_like(big)).dense()
    torch.testing.assert_close(out, torch.full_like(out, 1 + CFG.lambda_gamma))


def test_folded_projection_equals_projection_of_modulated_state():
    world = make_world()
    U = torch.randn(B, CFG.world_channels, 6, 5)
    gamma, beta = torch.randn(2, B, CFG.horizon, CFG.world_channels)
    direct = world.occ_core.proj.proj(world.modulate(U, gamma, beta).dense().flatten(0, 1))
    folded = world.occ_core.proj(U, *world.modulation(gamma, beta))
    torch.testing.assert_close(folded, direct, atol=1e-5, rtol=1e-5)


def test_modulate_holds_the_modulated_state_factored():
    world = make_world()
    U = torch.randn(B, CFG.world_channels, 6, 5)
    gamma, beta = torch.randn(2, B, CFG.horizon, CFG.world_channels)
    state = world.modulate(U, gamma, beta)
    scale, shift = world.modulation(gamma, beta)
    assert isinstance(state, ModulatedState) and state.U is U
    assert torch.equal(state.scale, scale) and torch.equal(state.shift, shift)
    tau = CFG.horizon - 1  # U_tau = U (1 + lambda_gamma alpha_a tanh gamma_tau) + alpha_a beta_tau, by hand
    alpha_a = torch.sigmoid(world.eta_a)
    by_hand = U * (1 + CFG.lambda_gamma * alpha_a * torch.tanh(gamma[:, tau]))[..., None, None] \
        + (alpha_a * beta[:, tau])[..., None, None]
    torch.testing.assert_close(state.dense()[:, tau], by_hand)


def test_forward_runs_features_and_modulate(monkeypatch):
    world = make_world()
    inputs = world_inputs()
    calls = []
    modulate = world.modulate
    monkeypatch.setattr(world, "modulate", lambda *a: calls.append(len(a)) or modulate(*a))
    out = world(*inputs)
    assert calls == [3]  # forward modulates U once, through features
    f = world.features(*inputs)
    assert set(f) == {"U", "e_a", "gamma", "beta", "scale", "shift", "H_o", "H_v"}
    assert f["H_o"].shape == f["H_v"].shape == (B * CFG.horizon, CFG.decoder_channels or CFG.hr_channels,
                                                CFG.grid.nx, CFG.grid.ny)
    assert torch.equal(world.decode_occupancy(f["H_o"], B)[1], out["occ_direct"])
    assert torch.equal(world.world_tokens(f["H_o"], f["H_v"], B), out["world_tokens"])
    flow = world.decode_flow(f["H_o"], f["H_v"])["flow"].unflatten(0, (B, CFG.horizon))
    assert torch.equal(flow, out["flow"])


@pytest.mark.parametrize("switch", ["action_conditioning", "coupling"])
def test_switching_off_action_makes_output_independent_of_action(switch):
    world = make_world(CFG.replace(**{switch: False}))
    F_w, F_h, z_bar, traj, actions = world_inputs()
    a = world(F_w, F_h, z_bar, traj, actions)
    b = world(F_w, F_h, z_bar, -3 * traj + 5, 2 * actions - 1)
    for k in ("occ", "flow", "world_tokens"):
        assert torch.equal(a[k], b[k]), k


def test_action_conditioning_on_changes_the_output():
    world = make_world()
    F_w, F_h, z_bar, traj, actions = world_inputs()
    a = world(F_w, F_h, z_bar, traj, actions)
    b = world(F_w, F_h, z_bar, -3 * traj + 5, 2 * actions - 1)
    assert not torch.allclose(a["occ_direct"], b["occ_direct"])


def test_flow_transport_off_gives_direct_occupancy():
    out = make_world(CFG.replace(flow_transport=False))(*world_inputs())
    assert torch.equal(out["occ"], out["occ_direct"])
    torch.testing.assert_close(out["mu_mix"], torch.ones(CFG.horizon))


def test_world_model_rejects_wrong_shapes():
    world = make_world()
    F_w, F_h, z_bar, traj, actions = world_inputs()
    with pytest.raises(ValueError, match="F_h"):
        world(F_w, F_h[:, :, :-1], z_bar, traj, actions)
    with pytest.raises(ValueError, match="F_w"):
        world(F_w[:, :-1], F_h, z_bar, traj, actions)
    with pytest.raises(ValueError, match="actions"):
        world(F_w, F_h, z_bar, traj, actions[:, :-1])
