"""Multimodal action proposal (Sec. 3.3) on inputs with closed-form answers."""
import pytest
import torch

from v2xwam_lite import ModelConfig
from v2xwam_lite.model.planner import MultimodalPlanner, action_sequence, cv_prior

CFG = ModelConfig.tiny()
B = 3


def make_planner(seed=0, cfg=CFG):
    torch.manual_seed(seed)
    return MultimodalPlanner(cfg)


def latents(seed=1, b=B, cfg=CFG):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, cfg.n_latents, cfg.d_model, generator=g)


def saturate(layer: torch.nn.Linear, value: float):
    """Make a head's output layer emit ``value`` on every output (zero weights, constant bias)."""
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.fill_(value)


def test_cv_prior_closed_form():
    v = torch.tensor([[2.0, -1.0], [0.0, 0.0]])
    p = cv_prior(v, T=4, dt=0.5)
    tau = torch.arange(1, 5, dtype=torch.float32)
    assert p.shape == (2, 4, 2)
    torch.testing.assert_close(p[0], torch.stack([1.0 * tau, -0.5 * tau], -1))
    assert torch.count_nonzero(p[1]) == 0


def test_action_sequence_increments_and_sum():
    traj = torch.tensor([[[1.0, 0.0], [3.0, 1.0], [6.0, 3.0]]])
    a = action_sequence(traj)
    torch.testing.assert_close(a, torch.tensor([[[1.0, 0.0], [2.0, 1.0], [3.0, 2.0]]]))
    rand = torch.randn(2, 5, 7, 2)  # (B, K, T, 2)
    torch.testing.assert_close(action_sequence(rand).sum(dim=-2), rand[..., -1, :])


def test_zero_init_candidates_equal_cv_prior():
    planner = make_planner()
    v = torch.tensor([[8.0, 0.5], [3.0, -2.0], [0.0, 0.0]])
    out = planner(latents(), v)
    torch.testing.assert_close(out["rho"], torch.ones(B, CFG.modes))
    expected = cv_prior(v, CFG.horizon, CFG.step_dt)[:, None].expand(-1, CFG.modes, -1, -1)
    torch.testing.assert_close(out["modes"], expected)
    torch.testing.assert_close(out["cv_prior"], expected[:, 0])


def test_output_shapes_and_actions():
    out = make_planner()(latents(), torch.randn(B, 2))
    K, T, d = CFG.modes, CFG.horizon, CFG.d_model
    shapes = {"modes": (B, K, T, 2), "mode_logits": (B, K), "mode_index": (B,), "rho": (B, K),
              "cv_prior": (B, T, 2), "traj_prelim": (B, T, 2), "actions_prelim": (B, T, 2),
              "queries": (B, K, T, d), "q_selected": (B, T, d)}
    assert {k: tuple(v.shape) for k, v in out.items()} == shapes
    assert out["mode_index"].dtype == torch.long
    torch.testing.assert_close(out["actions_prelim"].sum(1), out["traj_prelim"][:, -1])


def test_candidates_stay_within_planning_range():
    planner = make_planner()
    saturate(planner.f_res[-1], 50.0)   # tanh -> 1: residual at its bound s_res h^gamma_p
    saturate(planner.f_rho[-1], 50.0)   # rho -> 1 + lambda_rho
    v = torch.tensor([[300.0, -200.0], [-300.0, 150.0], [10.0, 1.0]])  # far beyond the grid
    modes = planner(latents(), v)["modes"]
    s_p = torch.tensor(CFG.s_plan)
    assert (modes.abs() <= s_p).all()
    assert torch.isclose(modes[0, :, -1].abs(), s_p).all()  # the clip is active at the horizon


def test_progress_factor_and_residual_bounds():
    planner = make_planner()
    for p in list(planner.f_res[-1].parameters()) + list(planner.f_rho[-1].parameters()):
        torch.nn.init.normal_(p, std=5.0)
    v = torch.tensor([[4.0, 0.5], [2.0, -1.0], [6.0, 0.0]])
    out = planner(latents(), v)
    lam = CFG.lambda_rho
    assert ((out["rho"] >= 1 - lam) & (out["rho"] <= 1 + lam)).all()
    h = torch.arange(1, CFG.horizon + 1) / CFG.horizon
    bound = torch.tensor(CFG.s_res) * h[:, None] ** CFG.gamma_p  # (T, 2)
    residual = out["modes"] - out["rho"][..., None, None] * out["cv_prior"][:, None]
    assert (residual.abs() <= bound + 1e-4).all()
    assert (residual.abs() > 0.5 * bound).any()  # the heads are active, the bound is not trivial


def test_progress_factor_saturates_at_one_plus_lambda():
    planner = make_planner()
    saturate(planner.f_rho[-1], 50.0)
    v = torch.tensor([[4.0, 1.0]] * B)
    out = planner(latents(), v)
    torch.testing.assert_close(out["rho"], torch.full((B, CFG.modes), 1 + CFG.lambda_rho))
    torch.testing.assert_close(out["modes"][:, 0], (1 + CFG.lambda_rho) * out["cv_prior"])


def test_selection_picks_the_argmax_logit():
    modes = torch.arange(2 * 3 * 4 * 2, dtype=torch.float32).reshape(2, 3, 4, 2)
    q = torch.randn(2, 3, 4, 5)
    logits = torch.tensor([[0.1, 2.0, -1.0], [5.0, 0.0, 1.0]])
    k, traj, q_sel = MultimodalPlanner.select(modes, logits, q)
    assert k.tolist() == [1, 0]
    torch.testing.assert_close(traj, torch.stack([modes[0, 1], modes[1, 0]]))
    torch.testing.assert_close(q_sel, torch.stack([q[0, 1], q[1, 0]]))


def test_forward_selection_is_consistent():
    out = make_planner()(latents(), torch.randn(B, 2))
    assert torch.equal(out["mode_index"], out["mode_logits"].argmax(1))
    idx = torch.arange(B)
    torch.testing.assert_close(out["traj_prelim"], out["modes"][idx, out["mode_index"]])
    torch.testing.assert_close(out["q_selected"], out["queries"][idx, out["mode_index"]])


def test_gradients_reach_the_residual_head_at_init():
    planner = make_planner()
    out = planner(latents(), torch.randn(B, 2))
    out["modes"].square().sum().backward()
    assert planner.f_res[-1].weight.grad.abs().sum() > 0  # zero init still learns
    emb_grad = planner.mode_emb.grad  # the zero output layers pass no gradient further back
    assert emb_grad is None or emb_grad.abs().sum() == 0


def test_bad_inputs_raise():
    planner = make_planner()
    with pytest.raises(ValueError, match="Z must be"):
        planner(torch.randn(B, 4, CFG.d_model + 1), torch.randn(B, 2))
    with pytest.raises(ValueError, match="velocity"):
        planner(latents(), torch.randn(B, 3))
    with pytest.raises(ValueError, match="velocity"):
        cv_prior(torch.randn(B), 4, 0.5)
