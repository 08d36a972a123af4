"""The readable reference implementations of v2xwam_lite.reference equal the library's fast code.

One test per operator and per objective term: the same seeded small inputs are fed to the
readable version and to the library, values (and gradients, where the library has its own
backward or a straight-through path) are compared at the stated tolerance, and analytic facts
with a closed-form answer are checked alongside.
"""
import copy
import math

import pytest
import torch
import torch.nn.functional as F

from v2xwam_lite import losses
from v2xwam_lite import reference as ref
from v2xwam_lite.config import GridConfig, LossWeights, ModelConfig
from v2xwam_lite.contract import random_batch
from v2xwam_lite.geometry import HEADING_MIN_STEP, BEVGrid
from v2xwam_lite.model.comm import V2XChannel, dequantize_int8, quantize_int8, straight_through
from v2xwam_lite.model.encoder import AgentEncoder, SemanticGate, displacements, local_correlation
from v2xwam_lite.model.latent import SceneResampler
from v2xwam_lite.model.refine import route_gradient
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.model.world import WorldModel, adaptive_deadzone, flow_shrinkage, flow_ste, warp_bev

W = LossWeights()
TOL = dict(rtol=1e-5, atol=1e-6)       # objective terms: float32 sums in a different order
EXACT64 = dict(rtol=0, atol=1e-12)     # operators in float64


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def tiny_forward():
    """A seeded tiny V2X-WAM forward on a random batch, with the K modes spread apart.

    An untrained planner's modes are nearly identical, and with near-ties the best mode would be
    an arbitrary pick; the seeded spread grows along the horizon.
    """
    torch.manual_seed(0)
    cfg = ModelConfig.tiny()
    batch = random_batch(cfg, batch_size=2, seed=0)
    with torch.no_grad():
        out = V2XWAM(cfg)(batch)
    g = torch.Generator().manual_seed(1)
    B, K, T, _ = out["modes"].shape
    fan = torch.linspace(0.1, 1.0, T)[None, None, :, None]
    out["modes"] = out["modes"] + 4.0 * torch.randn(B, K, 1, 2, generator=g) * fan
    out["mode_logits"] = out["mode_logits"] + torch.randn(B, K, generator=g)
    return cfg, batch, out


@pytest.fixture
def example(tiny_forward):
    """A private copy of the tiny forward that a test may perturb."""
    return copy.deepcopy(tiny_forward)


def jitter_refined_plan(out):
    """The untrained refined plan is a straight constant-velocity line (smoothness ~1e-8): add 0.3 m noise."""
    g = torch.Generator().manual_seed(7)
    out["traj"] = out["traj"] + 0.3 * torch.randn(out["traj"].shape, generator=g)


def bring_modes_together(out):
    """Mode 1 within m_div of mode 0, so the diversity hinge is active but not saturated."""
    out["modes"][:, 1] = out["modes"][:, 0] + 0.8


def put_agent_on_path(out, batch):
    """Agent slot 0 drives 4.5 m ahead of and 1 m beside the refined plan (random agents are far away)."""
    batch["agents"][:, :, 0, :2] = out["traj"] + torch.tensor([4.5, 1.0])
    batch["agents"][:, :, 0, 4] = 0.0
    batch["agents_valid"][:, :, 0] = True


def drop_last_horizons(batch):
    """Sample 1 lacks world annotations for its last 3 horizons (exercises the world_valid mask)."""
    batch["world_valid"][1, 7:] = False


def add_flow_noise(out):
    """An untrained model predicts ~0 flow; 0.3 m/step noise makes the background terms visible."""
    g = torch.Generator().manual_seed(3)
    out["flow"] = out["flow"] + 0.3 * torch.randn(out["flow"].shape, generator=g)


def assert_moving(*trajs):
    """The readable headings are atan2 of every step: they equal the library's for steps over 5 cm."""
    for traj in trajs:
        steps = torch.diff(traj, dim=1, prepend=torch.zeros_like(traj[:, :1]))
        assert (steps.norm(dim=-1) > HEADING_MIN_STEP).all()


# --------------------------------------------------------------------------- operators
def test_local_correlation_matches_the_kernel_in_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    u_plus = torch.randn(2, 5, 6, 7, dtype=torch.float64, generator=g).requires_grad_()
    u_minus = torch.randn(2, 5, 6, 7, dtype=torch.float64, generator=g).requires_grad_()
    r = 2
    ours = ref.local_correlation(u_plus, u_minus, r)
    lib = local_correlation(u_plus, u_minus, r)
    assert lib.shape == ours.shape == (2, (2 * r + 1) ** 2, 6, 7)
    assert displacements(r)[0] == (-r, -r) and displacements(r)[1] == (-r, -r + 1)   # di outer, dj inner
    assert torch.allclose(ours, lib, **EXACT64)
    # the library's backward is hand-written, so both input gradients are compared too
    w_out = torch.randn(lib.shape, dtype=torch.float64, generator=g)
    g_ours = torch.autograd.grad((ours * w_out).sum(), (u_plus, u_minus))
    g_lib = torch.autograd.grad((lib * w_out).sum(), (u_plus, u_minus))
    for a, b in zip(g_ours, g_lib):
        assert torch.allclose(a, b, **EXACT64)
    # the zero shift of a map with itself is 1 everywhere
    same = ref.local_correlation(u_plus.detach(), u_plus.detach(), r)[:, len(displacements(r)) // 2]
    assert torch.allclose(same, torch.ones_like(same), atol=1e-12)


def test_semantic_gate_matches_the_module_its_gradient_and_the_agent_encoder():
    g = torch.Generator().manual_seed(0)
    gate = SemanticGate(eta_init=0.8).double()
    G_i, I_sem = torch.randn(2, 2, 6, 5, 4, dtype=torch.float64, generator=g)
    lib, ours = gate(G_i, I_sem), ref.semantic_gate(G_i, I_sem, gate.eta_sem)
    assert torch.allclose(ours, lib, **EXACT64)
    # dI / d eta = sigmoid'(eta) (I_sem - G^i)
    w = torch.randn(lib.shape, dtype=torch.float64, generator=g)
    g_lib, = torch.autograd.grad((lib * w).sum(), gate.eta_sem)
    g_ours, = torch.autograd.grad((ours * w).sum(), gate.eta_sem)
    a = torch.sigmoid(gate.eta_sem.detach())
    g_formula = (a * (1 - a) * (I_sem - G_i) * w).sum()
    assert torch.allclose(g_lib, g_ours, **EXACT64) and torch.allclose(g_lib, g_formula, **EXACT64)
    # where the library uses it: the infrastructure output I of the tiny AgentEncoder (float32)
    torch.manual_seed(0)
    cfg = ModelConfig.tiny()
    enc = AgentEncoder(cfg).eval()
    with torch.no_grad():
        enc.gate.eta_sem.fill_(-0.4)
        bev = torch.rand(2, cfg.history, 3, 32, 32, generator=g)
        img = torch.rand(2, 3, cfg.img_size, cfg.img_size, generator=g)
        out = enc(bev[:1], img[:1], bev[1:], img[1:])
        i_sem = enc.inf_fusion(out["G_i"], enc.image(img[1:]))          # I_sem of the infrastructure
        readable = ref.semantic_gate(out["G_i"], i_sem, enc.gate.eta_sem)
    assert torch.allclose(readable, out["I"], rtol=0, atol=1e-6)


def test_quantization_and_straight_through_are_bit_identical():
    g = torch.Generator().manual_seed(0)
    msg = torch.randn(2, 3, 4, 5, generator=g) * torch.tensor([0.01, 1.0, 30.0])[None, :, None, None]
    msg[1, 0] = 0.0                                            # one all-zero channel
    msg.requires_grad_()
    q_ours, s_ours, cq_ours = ref.quantize_int8_ste(msg)
    q_lib, s_lib = quantize_int8(msg)
    cq_lib = straight_through(msg, dequantize_int8(q_lib, s_lib))
    assert q_lib.dtype == torch.int8 and torch.equal(q_ours, q_lib) and torch.equal(s_ours, s_lib)
    assert torch.equal(cq_ours, cq_lib)
    assert q_lib.abs().amax(dim=(2, 3))[0].eq(127).all()        # each non-zero channel uses the full range
    assert (cq_lib - msg).abs().le(s_lib[:, :, None, None] / 2 + 1e-6).all()  # error <= half a step
    # the gradient passes straight through: d<w, C^q> / d msg = w (the rounding is invisible)
    w = torch.randn(msg.shape, generator=g)
    g_ours, = torch.autograd.grad((cq_ours * w).sum(), msg)
    g_lib, = torch.autograd.grad((cq_lib * w).sum(), msg)
    assert torch.equal(g_ours, w) and torch.equal(g_lib, w)
    # the same on the library's link module (tiny config: a 4 x 16 x 16 message)
    torch.manual_seed(0)
    link = V2XChannel(ModelConfig.tiny())
    out = link(torch.randn(1, 16, 16, 16, generator=g))
    _, _, cq_mod = ref.quantize_int8_ste(out["C_i"])
    assert torch.equal(cq_mod, out["C_q"]) and out["nbytes"] == 4 * 16 * 16 + 4 * 4
    w2 = torch.randn(out["C_q"].shape, generator=g)
    ga, = torch.autograd.grad((out["C_q"] * w2).sum(), out["C_i"], retain_graph=True)
    gb, = torch.autograd.grad((cq_mod * w2).sum(), out["C_i"])
    assert torch.equal(ga, w2) and torch.equal(gb, w2)


def test_scene_resampler_matches_the_module_in_train_and_eval_mode():
    torch.manual_seed(0)
    cfg = ModelConfig.tiny().replace(resampler_layers=2)
    res = SceneResampler(cfg).double()
    for p in res.parameters():            # move LayerNorm / biases off their trivial init (1, 0)
        p.data.add_(0.1 * torch.randn_like(p))
    tokens = torch.randn(2, 11, cfg.d_model, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for mode in (True, False):            # eval may take PyTorch's fused attention fast path
        res.train(mode)
        with torch.no_grad():
            lib, ours = res(tokens), ref.scene_resampler(tokens, res, cfg.heads)
        assert lib.shape == (2, cfg.n_latents, cfg.d_model)
        assert torch.allclose(ours, lib, **EXACT64), mode


def test_action_time_modulation_matches_the_factored_state_and_the_folded_projection():
    torch.manual_seed(0)
    cfg = ModelConfig.tiny().replace(horizon=3)
    wm = WorldModel(cfg).double()
    with torch.no_grad():
        wm.eta_a.fill_(0.7)
    g = torch.Generator().manual_seed(1)
    B, T, C = 2, cfg.horizon, cfg.world_channels
    U = torch.randn(B, C, 5, 4, dtype=torch.float64, generator=g).requires_grad_()
    traj = torch.cumsum(torch.randn(B, T, 2, dtype=torch.float64, generator=g) * 4, dim=1)
    actions = torch.diff(traj, dim=1, prepend=torch.zeros(B, 1, 2, dtype=torch.float64))
    ours = ref.action_time_modulation(U, traj, actions, wm)               # (B, T, C, h, w)
    gamma, beta = wm.affine_parameters(wm.action_embedding(traj, actions), B)
    state = wm.modulate(U, gamma, beta)                                   # factored U_tau
    assert torch.allclose(ours, state.dense(), **EXACT64)
    # the speed-optimized path: the first 1 x 1 conv of the occupancy core on the factored state
    proj = wm.occ_core.proj.proj
    fast = wm.occ_core.proj(state.U, state.scale, state.shift)            # (B*T, Cc, h, w)
    plain = F.conv2d(ours.flatten(0, 1), proj.weight, proj.bias)
    assert torch.allclose(fast, plain, rtol=0, atol=1e-10)
    w = torch.randn(plain.shape, dtype=torch.float64, generator=g)
    g_fast, = torch.autograd.grad((fast * w).sum(), U)
    g_plain, = torch.autograd.grad((plain * w).sum(), U)
    assert torch.allclose(g_fast, g_plain, rtol=0, atol=1e-10)


def test_deadzone_shrinkage_and_flow_ste_match_the_library_and_the_flow_head():
    cfg = ModelConfig()
    g = torch.Generator().manual_seed(0)
    flow_raw = (0.4 * torch.randn(2, 2, 5, 6, dtype=torch.float64, generator=g)).requires_grad_()
    m = torch.rand(2, 5, 6, dtype=torch.float64, generator=g)
    d_ours, v_ours = ref.deadzone_flow(flow_raw, m, cfg.d0, cfg.d_max, cfg.flow_eps)
    d_lib = adaptive_deadzone(m, cfg.d0, cfg.d_max)
    v_lib = flow_ste(flow_raw, flow_shrinkage(flow_raw.detach(), d_lib, cfg.flow_eps))
    assert torch.allclose(d_ours, d_lib, **EXACT64) and torch.allclose(v_ours, v_lib, **EXACT64)
    # vectors inside the dead-zone vanish, the others lose d metres of length
    len_raw, len_out = flow_raw.detach().norm(dim=1), v_lib.detach().norm(dim=1)
    inside = len_raw <= d_lib
    assert inside.any() and (~inside).any()        # the input exercises both branches
    assert (len_out[inside] == 0).all()
    assert torch.allclose(len_out[~inside], len_raw[~inside] - d_lib[~inside], atol=1e-5)
    # straight-through: the gradient with respect to the raw flow is the identity
    w = torch.randn(flow_raw.shape, dtype=torch.float64, generator=g)
    g_ours, = torch.autograd.grad((v_ours * w).sum(), flow_raw)
    g_lib, = torch.autograd.grad((v_lib * w).sum(), flow_raw)
    assert torch.equal(g_ours, w) and torch.equal(g_lib, w)
    # inside the library's flow head (tiny WorldModel, float32), with the default constants
    torch.manual_seed(0)
    wm = WorldModel(ModelConfig.tiny())
    H_o, H_v = torch.randn(2, 2, 4, 32, 32, generator=g)
    with torch.no_grad():
        out = wm.decode_flow(H_o, H_v)
        _, v_head = ref.deadzone_flow(out["flow_raw"], out["motion_conf"])
    assert torch.allclose(v_head, out["flow"], rtol=0, atol=1e-6)


def test_metric_warp_matches_grid_sample_and_moves_a_blob_one_cell():
    # a non-square grid: x in [-4, 8] m with 6 cells (2 m), y in [-3, 3] m with 5 cells (1.2 m)
    grid = BEVGrid(GridConfig(x_min=-4.0, x_max=8.0, y_min=-3.0, y_max=3.0, nx=6, ny=5))
    g = torch.Generator().manual_seed(0)
    field = torch.rand(2, 6, 5, dtype=torch.float64, generator=g)
    flow = 3.0 * torch.randn(2, 2, 6, 5, dtype=torch.float64, generator=g)   # metres, some leave the grid
    lib = warp_bev(field, flow, grid)
    ours = torch.stack([ref.warp_bev(field[b], flow[b], grid) for b in range(2)])
    assert torch.allclose(ours, lib, **EXACT64)
    # a flow of exactly one cell forward (+dx metres in x) moves a blob one cell in i
    blob = torch.zeros(1, 6, 5, dtype=torch.float64)
    blob[0, 2, 3] = 1.0
    one_cell = torch.zeros(1, 2, 6, 5, dtype=torch.float64)
    one_cell[:, 0] = grid.dx
    expected = torch.zeros_like(blob)
    expected[0, 3, 3] = 1.0
    assert torch.allclose(warp_bev(blob, one_cell, grid), expected, **EXACT64)
    assert torch.allclose(ref.warp_bev(blob[0], one_cell[0], grid), expected[0], **EXACT64)


def test_gradient_routing_keeps_the_value_and_scales_the_gradient():
    cfg = ModelConfig.paper()
    coeffs = [cfg.alpha_scene_plan, cfg.alpha_action_world, cfg.alpha_world_action]
    assert coeffs == [0.03, 0.05, 0.05]                        # Sec. 4.1.2

    def downstream(y):                                         # a non-linear consumer of the routed value
        return (torch.sin(y) ** 2 * torch.arange(1.0, y.numel() + 1, dtype=y.dtype).view_as(y)).sum()

    x = torch.randn(3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_()
    plain_grad, = torch.autograd.grad(downstream(x), x)
    for alpha in [*coeffs, 0.0, 1.0]:
        ours, lib = ref.route_gradient(x, alpha), route_gradient(x, alpha)
        assert torch.equal(ours, x) and torch.equal(lib, x)    # forward unchanged, bit for bit
        for routed in (ours, lib):
            gr, = torch.autograd.grad(downstream(routed), x)
            assert torch.allclose(gr, alpha * plain_grad, rtol=0, atol=1e-15), alpha


# --------------------------------------------------------------------------- objective
def test_winner_takes_all_terms_match_the_library(example):
    cfg, batch, out = example
    assert batch["traj_valid"].all()                           # the readable terms are the unmasked form
    mine = ref.wta_planning_terms(out, batch, W)
    _, parts = losses.total_loss(out, batch, W)
    lib_k = losses.best_mode(losses.matching_cost(out["modes"], batch["traj"], batch["traj_valid"].bool(), W))
    assert torch.equal(mine["k_best"], lib_k)                  # the same winner for every sample
    assert torch.allclose(W.best * mine["best"], parts["plan_best"], **TOL)
    assert torch.allclose(W.mode * mine["mode"], parts["plan_mode"], **TOL)


def test_mode_collapse_a_never_best_mode_gets_exactly_zero_gradient():
    T = 10
    tau = torch.arange(1, T + 1, dtype=torch.float32)
    gt = torch.stack([3.0 * tau, torch.zeros(T)], -1)[None]          # (1, T, 2): 3 m per step, straight ahead
    modes = torch.stack([gt[0] + torch.tensor([0.0, 0.5]),           # mode 0: 0.5 m to the left -> the winner
                         gt[0] + torch.tensor([0.0, 4.0]),           # mode 1: 4 m to the left
                         gt[0] * 0.3], 0)[None].clone()              # mode 2: brakes hard -> never the winner
    modes.requires_grad_(True)
    logits = torch.zeros(1, 3, requires_grad=True)
    k = ref.matching_cost(modes, gt, W).argmin(1)
    valid = torch.ones(1, T, dtype=torch.bool)
    assert k.item() == 0 and torch.equal(k, losses.best_mode(losses.matching_cost(modes, gt, valid, W)))
    (W.best * ref.trajectory_regression(modes[torch.arange(1), k], gt, W).mean()).backward()
    grad = modes.grad[0]                                             # (K, T, 2)
    assert grad[0].abs().sum() > 0 and torch.equal(grad[1:], torch.zeros_like(grad[1:]))   # exactly zero
    # the library's plan_best + plan_mode; mode_index = 0, so plan_top and reg_tail act on mode 0 only
    modes.grad = None
    outs = {"modes": modes, "mode_logits": logits, "mode_index": torch.tensor([0]),
            "actions_prelim": torch.zeros(1, T, 2), "traj": gt.clone()}
    parts = losses.planning_loss(outs, {"traj": gt, "traj_valid": valid}, W)
    (parts["plan_best"] + parts["plan_mode"]).backward(retain_graph=True)
    assert torch.equal(modes.grad[0, 1:], torch.zeros_like(modes.grad[0, 1:]))
    # even the whole planning loss: modes 1 and 2 end more than m_div = 2 m from every other endpoint,
    # so the diversity hinge is flat there too
    modes.grad = None
    parts["plan"].backward()
    assert torch.equal(modes.grad[0, 1:], torch.zeros_like(modes.grad[0, 1:]))
    # the classifier, by contrast, lowers the logits of modes 1 and 2: the scorer learns never to pick them
    assert (logits.grad[0, 1:] > 0).all() and logits.grad[0, 0] < 0
    # 200 plain gradient-descent steps (lr 0.5) on the WTA loss: the winner converges, modes 1 and 2 stay
    # bit for bit where they were
    m = modes.detach().clone().requires_grad_(True)
    start = m.detach().clone()
    for _ in range(200):
        k = ref.matching_cost(m, gt, W).argmin(1)
        wta = W.best * ref.trajectory_regression(m[torch.arange(1), k], gt, W).mean()
        grad_m, = torch.autograd.grad(wta, m)
        with torch.no_grad():
            m -= 0.5 * grad_m
    assert torch.equal(m.detach()[0, 1:], start[0, 1:])
    assert (m.detach()[0, 0] - gt[0]).norm(dim=-1).max() < (start[0, 0] - gt[0]).norm(dim=-1).max()


def test_other_planning_terms_match_the_library(example):
    cfg, batch, out = example
    jitter_refined_plan(out)
    bring_modes_together(out)
    assert batch["traj_valid"].all()
    mine = ref.other_planning_terms(out, batch, W)
    _, parts = losses.total_loss(out, batch, W)
    for key, part, w in [("top", "plan_top", W.top), ("act", "plan_act", W.act), ("tail", "reg_tail", W.tail),
                         ("prog", "reg_prog", W.prog), ("smooth", "reg_smooth", W.smooth),
                         ("div", "reg_div", W.div)]:
        assert torch.allclose(w * mine[key], parts[part], **TOL), part
    assert float(mine["div"]) > 0                  # two endpoints within m_div: the hinge is active


def test_safety_terms_match_the_library(example):
    cfg, batch, out = example
    put_agent_on_path(out, batch)
    grid = BEVGrid(cfg.grid)                                   # what training passes
    assert batch["traj_valid"].all()
    assert_moving(out["traj"], batch["traj"])
    mine = ref.safety_terms(out, batch, grid, W)
    _, parts = losses.total_loss(out, batch, W, grid=grid)
    assert torch.allclose(W.col * mine["col"], parts["safe_col"], **TOL)
    assert torch.allclose(W.road * mine["road"], parts["safe_road"], **TOL)
    assert torch.allclose(W.col * mine["col"] + W.road * mine["road"], parts["safe"], **TOL)
    assert mine["c"].max() > 0                                 # the agent on the path makes c_b informative
    # the two functions the paper leaves undefined, against the library's directly
    risk = ref.collision_risk(out["traj"], batch["agents"], batch["agents_valid"], W)
    lib_risk = losses.collision_risk(out["traj"], batch["agents"], batch["agents_valid"], W.col_sharpness)
    assert torch.allclose(risk, lib_risk, **TOL)
    cost = ref.road_cost(out["traj"], batch["drivable"], grid, W)
    lib_cost = losses.road_cost(out["traj"], batch["drivable"], W.footprint_lateral, grid)
    assert torch.allclose(cost, lib_cost, **TOL)


def test_occupancy_terms_match_the_library(example):
    cfg, batch, out = example
    drop_last_horizons(batch)
    mine = ref.occupancy_terms(out, batch, W)
    _, parts = losses.total_loss(out, batch, W)
    total = 0.0
    for key, part, w in [("final", "occ_final", 1.0), ("direct", "occ_direct", W.dir),
                         ("present", "occ_present", W.pres)]:
        assert torch.allclose(w * mine[key], parts[part], **TOL), part
        total = total + w * mine[key]
    assert torch.allclose(total, parts["occ"], **TOL)
    # the two pieces of Phi_occ are each in their range
    wv = batch["world_valid"]
    assert 0 < float(ref.tversky(out["occ"][wv], batch["occ"][wv], W)) < 1
    assert float(ref.hbce(out["occ"][wv], batch["occ"][wv], W)) > 0


def test_motion_target_on_hand_picked_speeds():
    # 0.05 and 0.1 m/step are static, 0.35 half-moving, >= 0.6 moving
    speeds = torch.tensor([0.05, 0.1, 0.35, 0.6, 1.0])
    v = torch.stack([speeds, torch.zeros(5)], 0)[..., None]     # (2, 5, 1): dx, dy per cell
    m = ref.motion_target(v, W)[:, 0]
    assert torch.allclose(m, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]), atol=1e-6)
    assert torch.allclose(m, losses.motion_target(v, W.motion_delta, W.motion_scale, dim=0)[:, 0], atol=1e-7)


def test_flow_terms_match_the_library_and_the_background_mask_differs_from_the_paper(example):
    cfg, batch, out = example
    drop_last_horizons(batch)
    add_flow_noise(out)
    terms = ref.flow_terms(out, batch, W)
    mine = ref.flow_parts(terms, W)
    _, parts = losses.total_loss(out, batch, W)
    for part in ("flow_reg", "flow_motion", "flow_bg"):
        assert torch.allclose(mine[part], parts[part], **TOL), part
    assert torch.allclose(sum(mine.values()), parts["flow"], **TOL)
    e = ref.flow_local_error(out["flow"], batch["flow"], W)
    assert torch.allclose(e, losses.flow_local_error(out["flow"], batch["flow"], W), **TOL)
    # the paper-literal Gamma-bar = 1 - Gamma counts the 3 unannotated horizons as background: a large
    # flow predicted there raises its background term, while the library's excludes those horizons
    out["flow"][1, 7:] += 5.0
    _, moved = losses.total_loss(out, batch, W)
    readable = ref.flow_parts(ref.flow_terms(out, batch, W), W)
    assert torch.allclose(readable["flow_bg"], moved["flow_bg"], **TOL)
    assert torch.allclose(moved["flow_bg"], parts["flow_bg"], **TOL)
    literal = ref.flow_parts(ref.flow_terms(out, batch, W, paper_literal_background=True), W)
    assert literal["flow_bg"] > 1.5 * moved["flow_bg"]
    # with every horizon annotated the two background masks are the same
    batch["world_valid"][:] = True
    _, parts = losses.total_loss(out, batch, W)
    literal = ref.flow_parts(ref.flow_terms(out, batch, W, paper_literal_background=True), W)
    assert torch.allclose(literal["flow_bg"], parts["flow_bg"], **TOL)


def test_total_objective_uses_table_1_and_matches_the_library(example):
    table1 = {  # paper Table 1, as printed
        "best": 1.00, "top": 1.25, "mode": 0.35, "act": 0.15, "tail": 0.70, "prog": 0.30, "smooth": 0.04,
        "div": 0.015, "col": 4.00, "road": 1.25, "tv": 0.75, "dir": 0.20, "pres": 0.50,
        "epe": 0.25, "mot": 0.20, "bg": 0.005, "world": 1.00, "flow": 2.00,
    }
    for name, value in table1.items():
        assert getattr(W, name) == value, name
    cfg, batch, out = example
    jitter_refined_plan(out)
    bring_modes_together(out)
    put_agent_on_path(out, batch)
    drop_last_horizons(batch)
    add_flow_noise(out)
    assert batch["traj_valid"].all()
    assert_moving(out["traj"], batch["traj"])
    grid = BEVGrid(cfg.grid)
    t = {**ref.wta_planning_terms(out, batch, W), **ref.other_planning_terms(out, batch, W),
         **ref.safety_terms(out, batch, grid, W), **ref.occupancy_terms(out, batch, W),
         **ref.flow_terms(out, batch, W)}
    mine = ref.total_objective(t, LossWeights(**table1))
    loss, parts = losses.total_loss(out, batch, W, grid=grid)
    assert torch.equal(loss, parts["total"])
    for name in ("plan", "safe", "occ", "flow", "world", "total"):
        assert torch.allclose(mine[name], parts[name].detach(), rtol=1e-5, atol=1e-5), name
    assert math.isfinite(float(mine["total"])) and float(mine["total"]) > 0
