"""World-aware refinement and gradient routing (Sec. 3.5.1-2) on inputs with closed-form answers."""
import pytest
import torch

from v2xwam_lite import ModelConfig
from v2xwam_lite.model.planner import action_sequence
from v2xwam_lite.model.refine import Refiner, route_gradient

CFG = ModelConfig.tiny()
B, T, D = 3, CFG.horizon, CFG.d_model
H = torch.arange(1, T + 1) / T
BOUND = torch.tensor(CFG.s_ref) * H[:, None] ** CFG.gamma_r  # (T, 2) s_ref h^gamma_r


def make_refiner(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    return Refiner(cfg)


def inputs(seed=1):
    g = torch.Generator().manual_seed(seed)
    traj = torch.cumsum(torch.rand(B, T, 2, generator=g) * torch.tensor([4.0, 0.6]), dim=1)
    return traj, torch.randn(B, T, D, generator=g), torch.randn(B, T, D, generator=g)


def set_output_layer(ref: Refiner, std: float = 0.0, bias: float = 0.0):
    """Overwrite f_ref's output layer: normal weights of ``std`` (0: zero), constant ``bias``."""
    with torch.no_grad():
        ref.f_ref[-1].weight.copy_(std * torch.randn_like(ref.f_ref[-1].weight))
        ref.f_ref[-1].bias.fill_(bias)


@pytest.mark.parametrize("alpha", [0.0, 0.05, 0.5, 1.0])
def test_route_gradient_keeps_value_and_scales_gradient(alpha):
    x = torch.randn(4, 5, requires_grad=True)
    y = route_gradient(x, alpha)
    assert torch.equal(y, x)
    w = torch.randn(4, 5)
    (w * y).sum().backward()
    torch.testing.assert_close(x.grad, alpha * w, rtol=1e-6, atol=0)


def test_route_gradient_through_a_chain():
    x = torch.tensor([2.0], requires_grad=True)
    (route_gradient(x ** 2, 0.03) * 3).sum().backward()  # d/dx = 0.03 * 3 * 2x
    torch.testing.assert_close(x.grad, torch.tensor([0.03 * 3 * 4.0]))


def test_zero_init_refinement_is_identity():
    traj, q, w = inputs()
    out = make_refiner()(traj, q, w)
    assert torch.count_nonzero(out["traj_delta"]) == 0
    torch.testing.assert_close(out["traj"], traj)


def test_correction_is_bounded_by_s_ref_h_gamma():
    ref = make_refiner()
    set_output_layer(ref, std=10.0)
    traj, q, w = inputs()
    delta = ref(traj, q, w)["traj_delta"]
    assert (delta.abs() <= BOUND + 1e-6).all()
    assert (delta.abs() > 0.5 * BOUND).any()


def test_saturated_correction_reaches_the_bound():
    ref = make_refiner()
    set_output_layer(ref, bias=-50.0)  # tanh -> -1
    traj, q, w = inputs()
    out = ref(traj, q, w)
    torch.testing.assert_close(out["traj_delta"], -BOUND.expand(B, T, 2))
    torch.testing.assert_close(out["traj"], traj - BOUND)


def test_refined_trajectory_is_clipped_to_planning_range():
    ref = make_refiner()
    set_output_layer(ref, bias=50.0)  # +s_ref h^gamma_r on both axes
    s_p = torch.tensor(CFG.s_plan)
    traj = s_p.expand(B, T, 2) - 0.1  # just inside the range
    out = ref(traj, *inputs()[1:])
    assert (out["traj"] <= s_p).all()
    torch.testing.assert_close(out["traj"][:, -1], s_p.expand(B, 2))


def test_actions_are_recomputed_from_refined_trajectory():
    ref = make_refiner()
    set_output_layer(ref, std=1.0)
    out = ref(*inputs())
    torch.testing.assert_close(out["actions"], action_sequence(out["traj"]))
    torch.testing.assert_close(out["actions"].sum(1), out["traj"][:, -1])


def test_world_tokens_steer_the_correction():
    ref = make_refiner()
    set_output_layer(ref, std=1.0)
    traj, q, w = inputs()
    assert not torch.allclose(ref(traj, q, w)["traj"], ref(traj, q, -w)["traj"])


def test_coupling_off_keeps_the_preliminary_trajectory():
    ref = make_refiner(CFG.replace(coupling=False))
    set_output_layer(ref, bias=50.0)
    traj, q, w = inputs()
    out = ref(traj, q, w)
    torch.testing.assert_close(out["traj"], traj)
    assert torch.count_nonzero(out["traj_delta"]) == 0


def test_bad_shapes_raise():
    traj, q, w = inputs()
    with pytest.raises(ValueError, match="world_tokens"):
        make_refiner()(traj, q, w[:, :-1])
    with pytest.raises(ValueError, match="traj_prelim"):
        make_refiner()(traj[0], q, w)
