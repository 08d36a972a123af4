"""V2X-WAM wiring (eq:wam_factorization): contract shapes, ablations, routing, batch checks."""
import pytest
import torch
from utils import random_batch

from v2xwam_lite import ModelConfig
from v2xwam_lite.model.wam import V2XWAM, validate_batch

TINY = ModelConfig.tiny()
INFRA_INPUTS = ("img_inf", "bev_inf", "pair_geometry")


def contract_shapes(cfg: ModelConfig, b: int) -> dict:
    """Output shapes of docs/DESIGN.md section 4.3 for a config and batch size."""
    T, K, d, X, Y = cfg.horizon, cfg.modes, cfg.d_model, cfg.grid.nx, cfg.grid.ny
    (h, w), m = cfg.feat_size, (cfg.msg_channels, cfg.msg_height, cfg.msg_width)
    bt2, btxy = (b, T, 2), (b, T, X, Y)
    return {"traj": bt2, "traj_prelim": bt2, "traj_delta": bt2, "modes": (b, K, T, 2), "mode_logits": (b, K),
            "mode_index": (b,), "rho": (b, K), "cv_prior": bt2, "actions_prelim": bt2, "actions": bt2,
            "occ": btxy, "occ_direct": btxy, "occ_transport": btxy, "occ_present": (b, X, Y), "mu_mix": (T,),
            "flow": (b, T, 2, X, Y), "flow_raw": (b, T, 2, X, Y), "motion_logits": btxy, "motion_conf": btxy,
            "world_tokens": (b, T, d), "reliability": (b, 1, h, w), "reliability_total": (b, 1, h, w),
            "kappa": (b,), "message_q": (b,) + m, "message_scales": (b, m[0])}


def _batch(cfg=TINY, b=2, seed=0):
    return random_batch(cfg, b, torch.Generator().manual_seed(seed))


def _model(cfg=TINY, seed=0):
    torch.manual_seed(seed)
    return V2XWAM(cfg)


def _check_outputs(out, cfg, b):
    for key, shape in contract_shapes(cfg, b).items():
        assert tuple(out[key].shape) == shape, key
        if out[key].is_floating_point():
            assert torch.isfinite(out[key]).all(), key
    assert out["message_q"].dtype == torch.int8 and out["message_scales"].dtype == torch.float32
    assert out["mode_index"].dtype == torch.long
    assert isinstance(out["message_bytes"], int)


def _backward(model, out):
    loss = (out["traj"].square().mean() + out["occ"].mean() + out["flow"].square().mean()
            + out["mode_logits"].mean())
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_tiny_forward_backward_contract():
    model = _model()
    out = model(_batch())
    _check_outputs(out, TINY, 2)
    assert out["message_bytes"] == 4 * 16 * 16 + 4 * 4
    _backward(model, out)
    assert model.scene.agents.bev.stem[0].proj.weight.grad.abs().sum() > 0  # the encoders are trained


def test_lite_forward_backward_contract():
    cfg = ModelConfig.lite()
    model = _model(cfg)
    out = model(_batch(cfg, b=1))
    _check_outputs(out, cfg, 1)
    assert out["message_bytes"] == 49_200
    _backward(model, out)


def test_paper_builds_and_runs_at_batch_one():
    cfg = ModelConfig.paper()
    with torch.no_grad():
        out = _model(cfg)(_batch(cfg, b=1))
    _check_outputs(out, cfg, 1)
    assert out["message_bytes"] == 49_200


def test_ego_only_ignores_infrastructure_inputs():
    cfg = TINY.replace(use_infra=False)
    model = _model(cfg)
    assert not hasattr(model.scene, "channel") and not hasattr(model.scene.agents, "gate")
    batch = _batch(cfg)
    out = model(batch)
    assert out["message_bytes"] == 0 and out["message_q"] is None and out["message_scales"] is None
    other = dict(batch, infra_valid=~batch["infra_valid"])
    for key in INFRA_INPUTS:
        other[key] = torch.rand_like(batch[key])
    out2 = model(other)
    for key in ("traj", "traj_prelim", "occ", "flow", "world_tokens"):
        assert torch.equal(out[key], out2[key]), key
    no_infra = {k: v for k, v in batch.items() if k not in INFRA_INPUTS + ("infra_valid",)}
    assert torch.equal(model(no_infra)["traj"], out["traj"])


def test_absent_infrastructure_frame_contributes_nothing():
    model = _model()
    batch = _batch()
    batch["infra_valid"] = torch.zeros(2, dtype=torch.bool)
    out = model(batch)
    other = dict(batch)
    for key in INFRA_INPUTS:
        other[key] = torch.rand_like(batch[key])
    out2 = model(other)
    for key in ("traj", "occ", "flow"):
        assert torch.equal(out[key], out2[key]), key
    assert torch.all(out["reliability_total"] == 0)


def test_coupling_off_returns_the_preliminary_plan():
    model = _model(TINY.replace(coupling=False))
    out = model(_batch())
    assert torch.equal(out["traj"], out["traj_prelim"])
    assert torch.equal(out["actions"], out["actions_prelim"])
    assert torch.all(out["traj_delta"] == 0)


def test_mute_world_message_keeps_the_plan_and_changes_the_world():
    model = _model()
    batch = _batch()
    full, muted = model(batch), model(batch, mute_world_message=True)
    assert torch.equal(full["traj_prelim"], muted["traj_prelim"])
    assert torch.equal(full["mode_logits"], muted["mode_logits"])
    assert not torch.allclose(full["occ"], muted["occ"])


def test_reliability_off_and_dense_fusion():
    out = _model(TINY.replace(reliability=False))(_batch())
    assert torch.all(out["reliability_total"] == 1) and torch.all(out["kappa"] == 1)
    dense = _model(TINY.replace(dense_fusion=True))(_batch())
    assert dense["message_q"] is None and dense["message_bytes"] == 4 * 4 * 16 * 16


def test_without_temporal_modeling_runs():
    out = _model(TINY.replace(temporal=False))(_batch())
    assert out["occ"].shape == (2, TINY.horizon, 32, 32)


def _grad_ratio(field, output, params, prepare=None):
    """Gradient of ``output`` w.r.t. ``params`` with ``field`` at its config value over field = 1."""
    grads = []
    for alpha in (getattr(TINY, field), 1.0):
        model = _model(TINY.replace(**{field: alpha}))
        if prepare is not None:
            prepare(model)
        out = model(_batch())
        output(out).backward()
        grads.append(torch.cat([p.grad.flatten() for p in params(model)]))
    assert grads[1].abs().sum() > 0
    return grads[0], grads[1]


def test_gradient_routing_scene_to_planner():
    routed, full = _grad_ratio("alpha_scene_plan", lambda o: o["mode_logits"].sum(),
                               lambda m: [m.scene.resampler.queries])
    assert torch.allclose(routed, TINY.alpha_scene_plan * full, rtol=1e-3, atol=1e-6 * full.abs().max())


def test_gradient_routing_action_to_world():
    routed, full = _grad_ratio("alpha_action_world", lambda o: o["occ_direct"].sum(),
                               lambda m: [m.planner.f_res[-1].weight])
    assert torch.allclose(routed, TINY.alpha_action_world * full, rtol=1e-3, atol=1e-6 * full.abs().max())


def test_gradient_routing_world_to_action():
    def open_refiner(model):
        with torch.no_grad():
            model.refiner.f_ref[-1].weight.normal_(0.0, 0.1)  # zero-initialised: give it a path
    routed, full = _grad_ratio("alpha_world_action", lambda o: o["traj_delta"].sum(),
                               lambda m: [m.world.f_w[-1].weight], open_refiner)
    assert torch.allclose(routed, TINY.alpha_world_action * full, rtol=1e-3, atol=1e-6 * full.abs().max())


def test_world_parameters_are_a_separate_group():
    model = _model()
    world = {id(p) for p in model.world_parameters()}
    assert {id(p) for p in model.world.parameters()} <= world
    assert not world & {id(p) for p in model.planner.parameters()}
    assert not world & {id(p) for p in model.scene.resampler.parameters()}


def test_validate_batch_names_the_key():
    batch = _batch()
    validate_batch(batch, TINY)
    with pytest.raises(ValueError, match="bev_ego"):
        validate_batch({k: v for k, v in batch.items() if k != "bev_ego"}, TINY)
    with pytest.raises(ValueError, match="drivable"):
        validate_batch(dict(batch, drivable=batch["drivable"][:, :, :16]), TINY)
    nan = batch["ego_state"].clone()
    nan[0, 2] = float("nan")
    with pytest.raises(ValueError, match="ego_state.*non-finite"):
        validate_batch(dict(batch, ego_state=nan), TINY)
    with pytest.raises(ValueError, match="infra_valid"):
        validate_batch(dict(batch, infra_valid=batch["infra_valid"].float()), TINY)
    with pytest.raises(ValueError, match="command"):
        validate_batch(dict(batch, command=torch.tensor([0, 4])), TINY)
    with pytest.raises(ValueError, match="img_inf"):
        validate_batch({k: v for k, v in batch.items() if k != "img_inf"}, TINY)
    ego_only = TINY.replace(use_infra=False)
    validate_batch({k: v for k, v in batch.items() if k != "img_inf"}, ego_only)


def test_forward_validates_before_computing():
    model = _model()
    batch = _batch()
    batch["pair_geometry"] = batch["pair_geometry"][:, :5]
    with pytest.raises(ValueError, match="pair_geometry"):
        model(batch)
