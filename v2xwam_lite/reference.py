"""Readable reference implementations of the paper's key operators and of every training-loss term.

Plain PyTorch, loops where they make the mechanism visible, each written from the paper's
equation (label and number cited) and checked against the library's fast implementation in
tests/test_reference.py, so that a notebook can show a mechanism in a few lines and call it.

Equation numbers count the 53 numbered equations of the paper (eq:input is Eq. 1). The operators
come first, in paper order (Sec. 3.2-3.5.2), then the objective of Sec. 3.5.3, Eq. (39)-(53),
with the Table 1 weights and the constants the paper leaves open taken from
:class:`~v2xwam_lite.config.LossWeights`.

The objective terms here are the paper's unmasked form: every trajectory step and every future
horizon is taken as annotated unless a docstring says otherwise. The library masks with
``traj_valid`` / ``world_valid`` (the paper's 1/T, 1/B and 1/(BTS) become means over the valid
entries); with every entry valid the values are the same.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import LossWeights, ModelConfig
from .geometry import EGO_CENTER_AHEAD, EGO_LENGTH, EGO_WIDTH, BEVGrid


# --------------------------------------------------------------------------- operators
def local_correlation(u_plus: torch.Tensor, u_minus: torch.Tensor, r: int) -> torch.Tensor:
    """Local correlation (cost volume) of the temporal BEV encoder (eq:local_correlation, Eq. 4, Sec. 3.2.1).

    K_a(x, delta) = < N(U_a^+(x)), N(U_a^-(x + delta)) >, delta in Omega = [-r, r]^2, with N the
    channel-wise L2 normalization. The channel order is the library's Omega ordering: di outer,
    dj inner (``encoder.displacements``). A shift that leaves the map reads zero.

    Args:
        u_plus, u_minus: (B, C, h, w) features. r: correlation radius in cells.
    Returns:
        (B, (2r+1)^2, h, w): one cosine-similarity channel per shift (di, dj).
    """
    n_plus = u_plus / u_plus.norm(dim=1, keepdim=True).clamp_min(1e-12)     # N(U^+): unit vector per cell
    n_minus = u_minus / u_minus.norm(dim=1, keepdim=True).clamp_min(1e-12)  # N(U^-)
    h, w = u_plus.shape[-2:]
    i = torch.arange(h, device=u_plus.device)[:, None]   # row index of every cell x = (i, j)
    j = torch.arange(w, device=u_plus.device)[None, :]   # column index
    volume = []
    for di in range(-r, r + 1):                      # shift along the map's first axis (x, forward)
        for dj in range(-r, r + 1):                  # shift along the second axis (y, left)
            # n_minus read at x + delta: roll by -delta brings cell (i+di, j+dj) to (i, j) ...
            shifted = torch.roll(n_minus, shifts=(-di, -dj), dims=(-2, -1))
            # ... but roll wraps around: cells whose x + delta leaves the map must read zero
            inside = (i + di >= 0) & (i + di < h) & (j + dj >= 0) & (j + dj < w)
            volume.append((n_plus * shifted).sum(dim=1) * inside)   # cosine similarity per cell
    return torch.stack(volume, dim=1)


def semantic_gate(g_inf: torch.Tensor, i_sem: torch.Tensor, eta_sem: torch.Tensor) -> torch.Tensor:
    """Semantic gate of the infrastructure branch (eq:semantic_gate, Eq. 6, Sec. 3.2.1).

    I = (1 - alpha_sem) G^i + alpha_sem I_sem, alpha_sem = sigmoid(eta_sem), a learned scalar.

    Args:
        g_inf: G^i, the BEV geometry feature, (B, C, h, w). i_sem: I_sem, BEV fused with the
            camera, (B, C, h, w). eta_sem: the gate logit, a scalar tensor.
    Returns:
        I, (B, C, h, w).
    """
    alpha = 1.0 / (1.0 + torch.exp(-eta_sem))     # sigmoid: the gate is always in (0, 1)
    # per cell and channel: a convex mix, alpha = 0 keeps pure BEV geometry, 1 the fused semantics
    return (1.0 - alpha) * g_inf + alpha * i_sem


def quantize_int8_ste(msg: torch.Tensor, q_max: int = 127):
    """INT8 message quantization with per-channel scales, and its straight-through estimator.

    eq:quantization (Eq. 7) and eq:ste (Eq. 8), Sec. 3.2.2:
    s_c = max_{h,w} |C^i_{c,h,w}| / q_max, q = clip(round(C^i / s_c), -q_max, q_max), C_bar = s_c q;
    C^q = C^i + sg(C_bar - C^i): the forward value is the quantized message, the gradient the identity.
    An all-zero channel gets the scale 1e-12 (its codes are 0).

    Args:
        msg: C^i, (B, C, H, W) float32.
    Returns:
        codes (B, C, H, W) int8, scales (B, C) float32, and C^q (B, C, H, W) with the
        straight-through gradient.
    """
    B, C = msg.shape[:2]
    codes = torch.zeros(msg.shape, dtype=torch.int8, device=msg.device)
    scales = torch.zeros(B, C, device=msg.device)
    x = msg.detach()                                       # the quantizer itself has no gradient
    for b in range(B):
        for c in range(C):                                 # one scale per sample and channel
            s = (x[b, c].abs().max() / q_max).clamp_min(1e-12)  # largest |value| maps to q_max
            codes[b, c] = torch.round(x[b, c] / s).clamp(-q_max, q_max).to(torch.int8)
            scales[b, c] = s
    c_bar = codes.float() * scales[:, :, None, None]       # what the ego side reconstructs
    c_q = msg + (c_bar - msg).detach()                     # STE: value c_bar, d c_q / d msg = 1
    return codes, scales, c_q


def _layer_norm(x: torch.Tensor, norm: nn.LayerNorm) -> torch.Tensor:
    """LayerNorm ``norm`` applied from its own parameters."""
    return F.layer_norm(x, norm.normalized_shape, norm.weight, norm.bias, norm.eps)


def _split_heads(t: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, d) -> (B, heads, N, d / heads)."""
    return t.unflatten(-1, (heads, t.shape[-1] // heads)).transpose(1, 2)


def scene_resampler(tokens: torch.Tensor, res: nn.Module, heads: int) -> torch.Tensor:
    """Scene resampler: N_z learned latent queries cross-attend to the tokens (eq:scene_resampler, Eq. 15).

    Sec. 3.2.3: Z^(l+1) = A_l(Z^(l), T, T), l = 0 .. L_r - 1, Z = Z^(L_r). Every block of the
    library's :class:`~v2xwam_lite.model.latent.SceneResampler` is recomputed from its weights:
    pre-norm cross-attention (LayerNorm, Q/K/V projections, per-head softmax(Q K^T / sqrt(d_h)) V,
    output projection) and a pre-norm MLP, each with a residual.

    Args:
        tokens: T, (B, N_t, d) scene + condition tokens. res: a ``SceneResampler``.
        heads: attention heads (``ModelConfig.heads``).
    Returns:
        Z, (B, N_z, d).
    """
    B, _, d = tokens.shape
    z = res.queries.expand(B, -1, -1)                                     # Z^(0): learned queries
    for blk in res.blocks:                                                # one A_l per layer
        Wq, Wk, Wv = blk.attn.in_proj_weight.chunk(3)                     # (d, d) each
        bq, bk, bv = blk.attn.in_proj_bias.chunk(3)
        q = _split_heads(_layer_norm(z, blk.norm_q) @ Wq.T + bq, heads)   # queries from the latents
        k = _split_heads(_layer_norm(tokens, blk.norm_kv) @ Wk.T + bk, heads)   # keys and values from T
        v = _split_heads(_layer_norm(tokens, blk.norm_kv) @ Wv.T + bv, heads)   # (B, heads, N, d_h)
        attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // heads), dim=-1)  # (B, h, N_z, N_t)
        o = (attn @ v).transpose(1, 2).flatten(2)                         # heads side by side (B, N_z, d)
        z = z + o @ blk.attn.out_proj.weight.T + blk.attn.out_proj.bias   # residual 1
        m = blk.mlp
        z = z + m[2](F.gelu(m[0](_layer_norm(z, blk.norm_mlp))))          # residual 2: pre-norm MLP
    return z


def _mlp(x: torch.Tensor, seq: nn.Sequential) -> torch.Tensor:
    """A Linear-GELU-Linear ``nn.Sequential``, written out from its weights."""
    return F.linear(F.gelu(F.linear(x, seq[0].weight, seq[0].bias)), seq[2].weight, seq[2].bias)


def action_time_modulation(U: torch.Tensor, traj: torch.Tensor, actions: torch.Tensor,
                           wm: nn.Module) -> torch.Tensor:
    """FiLM action-time conditioning of the world state, one future step at a time.

    eq:action_embedding (Eq. 23), eq:affine_parameters (Eq. 24), eq:action_time_modulation (Eq. 25),
    Sec. 3.4 "Action-Time Conditioned World State":
    e^a_tau = f_a([a_tau / s_a; p^(0)_tau / s_p]), [gamma_tau; beta_tau] = f_mod(e^a_tau + e^t_tau),
    U_tau = U (1 + lambda_gamma alpha_a tanh(gamma_tau)) + alpha_a beta_tau, alpha_a = sigmoid(eta_a).
    The library keeps U_tau factored (``WorldModel.modulate``) and folds scale and shift into the
    first 1 x 1 convolution (``model.kernels.modulated_projection``); this builds U_tau densely.

    Args:
        U: world base state, (B, C, h, w). traj: P^(0), (B, T, 2) metres. actions: A-hat,
            (B, T, 2) metres per step. wm: a :class:`~v2xwam_lite.model.world.WorldModel`
            (its ``f_a``, ``f_mod``, ``time_emb``, ``eta_a`` and config ``s_act``, ``s_plan``,
            ``lambda_gamma``).
    Returns:
        U_tau, (B, T, C, h, w).
    """
    s_a = torch.tensor(wm.cfg.s_act, dtype=U.dtype, device=U.device)    # metres per step
    s_p = torch.tensor(wm.cfg.s_plan, dtype=U.dtype, device=U.device)   # metres
    alpha_a = torch.sigmoid(wm.eta_a)                          # overall conditioning strength
    out = []
    for tau in range(traj.shape[1]):                           # one modulation per future step
        e_a = _mlp(torch.cat([actions[:, tau] / s_a, traj[:, tau] / s_p], dim=-1), wm.f_a)  # (B, d)
        gamma, beta = _mlp(e_a + wm.time_emb[tau], wm.f_mod).chunk(2, dim=-1)  # (B, C) each
        scale = 1 + wm.cfg.lambda_gamma * alpha_a * torch.tanh(gamma)  # in [1 - lambda, 1 + lambda]
        shift = alpha_a * beta
        out.append(U * scale[:, :, None, None] + shift[:, :, None, None])  # same for every cell
    return torch.stack(out, dim=1)


def deadzone_flow(flow_raw: torch.Tensor, motion_conf: torch.Tensor, d0: float = ModelConfig.d0,
                  d_max: float = ModelConfig.d_max, eps: float = ModelConfig.flow_eps):
    """Adaptive dead-zone, radial flow shrinkage and the flow straight-through estimator.

    eq:adaptive_deadzone (Eq. 29), eq:flow_shrinkage (Eq. 30), eq:flow_ste (Eq. 31), Sec. 3.4
    "Joint Occupancy-Flow Decoding":
    d_tau = d_0 + d_max (1 - m_tau), V^s_tau = (1 - d_tau / (||V^r_tau||_2 + eps))_+ V^r_tau,
    V_hat_tau = V^r_tau + sg(V^s_tau - V^r_tau).

    Args:
        flow_raw: V^r, (N, 2, X, Y) metres. motion_conf: m, (N, X, Y) in [0, 1].
        d0, d_max: metres (``ModelConfig.d0``, ``d_max``). eps: ``ModelConfig.flow_eps``.
    Returns:
        the dead-zone d, (N, X, Y) metres, and V_hat, (N, 2, X, Y) metres, whose gradient with
        respect to V^r is the identity.
    """
    d = d0 + d_max * (1.0 - motion_conf)          # unsure of motion (m -> 0): wide dead-zone, d0 + d_max
    dx, dy = flow_raw[:, 0], flow_raw[:, 1]
    length = torch.sqrt(dx * dx + dy * dy)         # ||V^r|| per cell, metres
    gain = torch.clamp(1.0 - d / (length + eps), min=0.0)   # (.)_+ : short vectors get gain 0
    shrunk = gain[:, None] * flow_raw              # same direction, length reduced by ~d
    # straight-through: forward uses the shrunk flow, backward sees the raw flow (identity)
    return d, flow_raw + (shrunk - flow_raw).detach()


def warp_bev(field: torch.Tensor, flow: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Metric backward warp of one BEV field with bilinear sampling (eq:flow_transport, Eq. 33, Sec. 3.4).

    O^tr_tau(p) = W(sg(O_{tau-1}), V_tau)(p) = O_{tau-1}(p - V_tau(p)), V in metres (dx, dy).
    Written as the explicit metres -> cell-index conversion and the bilinear gather over the four
    neighbouring cell centres (no ``grid_sample``); a point outside the grid reads 0 (free space).

    Args:
        field: (X, Y) map. flow: (2, X, Y) metres. grid: the :class:`BEVGrid` of the map.
    Returns:
        (X, Y): out[p] = field[p - V(p)].
    """
    out = torch.zeros_like(field)
    for i in range(grid.nx):
        for j in range(grid.ny):
            # metric centre of destination cell p = (i, j), moved back along the flow
            x = grid.x_min + (i + 0.5) * grid.dx - flow[0, i, j]
            y = grid.y_min + (j + 0.5) * grid.dy - flow[1, i, j]
            # continuous index in which cell centres sit on integers
            fi, fj = (x - grid.x_min) / grid.dx - 0.5, (y - grid.y_min) / grid.dy - 0.5
            i0, j0 = math.floor(fi), math.floor(fj)
            wi, wj = fi - i0, fj - j0                       # fractional position between centres
            for ii, jj, wgt in ((i0, j0, (1 - wi) * (1 - wj)), (i0 + 1, j0, wi * (1 - wj)),
                                (i0, j0 + 1, (1 - wi) * wj), (i0 + 1, j0 + 1, wi * wj)):
                if 0 <= ii < grid.nx and 0 <= jj < grid.ny:  # outside the grid reads 0 (free space)
                    out[i, j] += wgt * field[ii, jj]
    return out


def route_gradient(x: torch.Tensor, alpha: float) -> torch.Tensor:
    """Cross-task gradient routing G_alpha(x) = sg(x) + alpha [x - sg(x)] (eq:gradient_routing, Eq. 38).

    Sec. 3.5.2; the coefficients of Sec. 4.1.2 are alpha = 0.03 scene -> planner, 0.05
    action -> world, 0.05 world -> action (``ModelConfig.alpha_*``). Forward: exactly x
    (x - sg(x) is exactly 0). Backward: sg(x) passes nothing, the bracket passes alpha.

    Args:
        x: any tensor. alpha: gradient scale (0 cuts the path, 1 leaves it unchanged).
    Returns:
        a tensor equal to x whose gradient is alpha times the incoming one.
    """
    stopped = x.detach()                # sg(x): same numbers, cut from the graph
    return stopped + alpha * (x - stopped)


# --------------------------------------------------------------------------- objective: planning
def _sl1_xy(a: torch.Tensor, b: torch.Tensor, beta: float) -> torch.Tensor:
    """l_SL1 between waypoints: smooth-L1 of dx plus smooth-L1 of dy (last axis = x, y)."""
    return F.smooth_l1_loss(a, b.expand_as(a), reduction="none", beta=beta).sum(-1)


def matching_cost(modes: torch.Tensor, gt: torch.Tensor,
                  weights: LossWeights = LossWeights()) -> torch.Tensor:
    """How well each of the K modes matches the ground truth (eq:matching_cost, Eq. 39, Sec. 3.5.3).

    C(P^(k), P*) = sum_{j in A} w^a_j l_SL1(p^(k)_j, p*_j) / sum_j w^a_j + lambda_e ||p^(k)_jmax - p*_jmax||.
    The paper leaves l_SL1 open: the library sums a smooth-L1 (beta = ``sl1_beta`` = 1 m) over x
    and y. The anchors A = steps (2, 4, 6) (1, 2, 3 s), w^a = 1 and lambda_e = 0.5 are the
    library's choices.

    Args:
        modes: (B, K, T, 2) metres. gt: P*, (B, T, 2) metres.
    Returns:
        (B, K) cost.
    """
    A = [j - 1 for j in weights.anchor_steps]       # anchor steps (1-based in the paper) as 0-based indices
    wa = torch.tensor(weights.anchor_weights, device=gt.device)   # w^a_j
    anchor = (_sl1_xy(modes[:, :, A], gt[:, None, A], weights.sl1_beta) * wa).sum(-1) / wa.sum()
    j_max = max(A)                                  # the longest anchor horizon
    end = (modes[:, :, j_max] - gt[:, None, j_max]).norm(dim=-1)                  # endpoint L2 error
    return anchor + weights.lambda_e * end


def trajectory_regression(pred: torch.Tensor, gt: torch.Tensor,
                          weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Phi_traj: dense SL1 plus the anchor-weighted L2 error (eq:trajectory_regression, Eq. 41).

    Phi_traj(P) = 1/T sum_tau w^d_tau l_SL1(p_tau, p*_tau) + sum_{j in A} w^a_j ||p_j - p*_j|| / sum_j w^a_j,
    with w^d = 1 (the library's choice). The paper does not say how Phi_traj is averaged over the
    batch; the library takes a plain mean over samples, so this returns it per sample.

    Args:
        pred, gt: (B, T, 2) metres.
    Returns:
        (B,) Phi_traj per sample.
    """
    T = gt.shape[1]
    A = [j - 1 for j in weights.anchor_steps]
    wa = torch.tensor(weights.anchor_weights, device=gt.device)      # w^a_j
    wd = torch.tensor(weights.dense_weights[:T], device=gt.device)   # w^d_tau
    dense = (wd * _sl1_xy(pred, gt, weights.sl1_beta)).mean(-1)        # 1/T sum_tau w^d_tau l_SL1
    anchors = ((pred[:, A] - gt[:, A]).norm(dim=-1) * wa).sum(-1) / wa.sum()
    return dense + anchors


def wta_planning_terms(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """Winner-takes-all matching and mode classification, unweighted (Eq. 40 and two terms of Eq. 42).

    eq:best_mode (Eq. 40): k_dagger = argmin_k C(P^(k), P*). Of eq:planning_loss (Eq. 42): the
    lambda_best term Phi_traj(P^(k_dagger)) and the lambda_mode term CE(logits, k_dagger). Only the
    winner is regressed, so a mode that is never best receives no gradient from these terms.
    The library finds k_dagger under ``torch.no_grad()``; argmin has no gradient anyway. The
    library masks with ``traj_valid``: 1/T becomes 1/#valid steps, the anchor weights are
    renormalised over the valid anchors, the endpoint term is dropped when step j_max is
    invalid, and samples with no valid step leave the batch mean. This is the unmasked form:
    every step of ``batch["traj"]`` is taken as valid.

    Args:
        outputs: ``modes`` (B, K, T, 2) metres and ``mode_logits`` (B, K).
        batch: ``traj`` P*, (B, T, 2) metres.
    Returns:
        ``best`` (Phi_traj of the winner, batch mean), ``mode`` (cross-entropy) and ``k_best`` (B,).
    """
    modes, gt = outputs["modes"], batch["traj"]
    k_best = matching_cost(modes, gt, weights).argmin(dim=1)     # Eq. (40): the "winner" of each sample
    best = modes[torch.arange(modes.shape[0]), k_best]           # (B,T,2): only the winner is regressed
    return {"best": trajectory_regression(best, gt, weights).mean(),    # the loss of only that mode
            "mode": F.cross_entropy(outputs["mode_logits"], k_best),    # teach the scorer to pick the winner
            "k_best": k_best}


def _increments(traj: torch.Tensor) -> torch.Tensor:
    """Delta P: p_tau - p_{tau-1} with p_0 = 0 (the ego is at the origin now). (B,T,2) -> (B,T,2)."""
    return traj - torch.cat([torch.zeros_like(traj[:, :1]), traj[:, :-1]], dim=1)


def other_planning_terms(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """The unweighted planning terms besides best-mode regression and mode classification.

    Of eq:planning_loss (Eq. 42): lambda_top Phi_traj(P^(k*)) and lambda_act SL1(A-hat, A*), with
    k* of eq:mode_selection (Eq. 20) and A-hat of eq:action_sequence (Eq. 21). All of
    eq:planning_regularization (Eq. 43), R_plan: tail MeanTop_q, progress, smoothness, diversity.

    Paper vs library: the paper writes P-hat (no mode superscript) in the progress and smoothness
    terms and uses P-hat for the refined trajectory in the safety section; the library reads it as
    the refined ``outputs["traj"]``. The tail term uses the selected candidate P^(k*), as the paper
    writes it. The paper leaves open: MeanTop_q keeps the largest ceil(q n) values, at least one,
    q = 0.25; m_div = 2 m; j_max = step 6; SL1 of a sequence is the mean over steps of a smooth-L1
    (beta 1 m) summed over x and y. Delta^2 and Delta^3 are taken on [p_0 = 0, p_1 .. p_T], so the
    current ego origin counts. Mean_{m != n} runs over the ordered pairs of each sample and then over
    the batch (the same value as the unordered pairs). The library masks every term with
    ``traj_valid`` and compares D / D* on the valid prefix; this is the unmasked form.

    Args:
        outputs: ``modes`` (B, K, T, 2), ``mode_index`` k* (B,), ``actions_prelim`` A-hat (B, T, 2)
            metres per step, ``traj`` refined P-hat (B, T, 2) metres.
        batch: ``traj`` P*, (B, T, 2) metres.
    Returns:
        ``top``, ``act``, ``tail``, ``prog``, ``smooth``, ``div`` (scalars).
    """
    gt, modes, traj = batch["traj"], outputs["modes"], outputs["traj"]
    B, K = modes.shape[:2]
    top = modes[torch.arange(B), outputs["mode_index"]]        # P^(k*): the mode the scorer picked (Eq. 20)
    j_max = max(weights.anchor_steps) - 1                      # longest anchor horizon, 0-based
    t = {"top": trajectory_regression(top, gt, weights).mean(),   # also regress the mode that is driven
         "act": _sl1_xy(outputs["actions_prelim"], _increments(gt), weights.sl1_beta).mean()}  # A-hat vs A*
    # tail: mean of the worst ceil(q*B) endpoint errors of the picked mode in the batch (MeanTop_q)
    tail_err = (top[:, j_max] - gt[:, j_max]).norm(dim=-1)     # (B,)
    t["tail"] = tail_err.topk(max(1, math.ceil(weights.tail_q * B))).values.mean()
    # progress: per-step travelled distance, and the cumulative distance D (weight 1/2), of the refined plan
    s_hat, s_gt = _increments(traj).norm(dim=-1), _increments(gt).norm(dim=-1)        # (B,T) metres per step
    t["prog"] = (F.smooth_l1_loss(s_hat, s_gt, beta=weights.sl1_beta)
                 + 0.5 * F.smooth_l1_loss(s_hat.cumsum(1), s_gt.cumsum(1), beta=weights.sl1_beta))
    # smoothness: L1 size of the 2nd and 3rd differences (acceleration and jerk) along [0, p_1..p_T]
    full = torch.cat([torch.zeros_like(traj[:, :1]), traj], dim=1)                    # (B,T+1,2)
    t["smooth"] = (full.diff(n=2, dim=1).abs().sum(-1).mean()
                   + 0.25 * full.diff(n=3, dim=1).abs().sum(-1).mean())
    # diversity: a hinge that pushes two mode endpoints apart while they are closer than m_div
    ends = modes[:, :, j_max]                                                          # (B,K,2)
    dist = (ends[:, :, None] - ends[:, None]).norm(dim=-1)                             # (B,K,K) pairwise
    off_diag = ~torch.eye(K, dtype=torch.bool, device=modes.device)                    # pairs m != n
    t["div"] = torch.relu(weights.div_margin - dist)[:, off_diag].mean()
    return t


# --------------------------------------------------------------------------- objective: safety
def _headings(traj: torch.Tensor) -> torch.Tensor:
    """Yaw of each waypoint = direction of the step that reached it (p_0 = 0). (B,T,2) -> (B,T) radians.

    The library keeps the previous heading where a step is shorter than
    ``geometry.HEADING_MIN_STEP`` (5 cm), which handles a standing vehicle; this is atan2 of every
    step, the same value whenever every step is longer than that.
    """
    d = _increments(traj)
    return torch.atan2(d[..., 1], d[..., 0])


def ego_boxes(traj: torch.Tensor) -> torch.Tensor:
    """The ego footprint at every waypoint as an oriented box (x, y, length, width, yaw).

    The 4.084 x 1.85 m footprint is centred 0.5 m ahead of the waypoint along its heading.

    Args:
        traj: (B, T, 2) metres (every step longer than 5 cm, see :func:`_headings`).
    Returns:
        (B, T, 5): metres, metres, metres, metres, radians.
    """
    yaw = _headings(traj)
    centre = traj + EGO_CENTER_AHEAD * torch.stack([yaw.cos(), yaw.sin()], -1)
    return torch.cat([centre, torch.full_like(yaw, EGO_LENGTH)[..., None],
                      torch.full_like(yaw, EGO_WIDTH)[..., None], yaw[..., None]], -1)


def box_overlap_depth(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis test: the smallest overlap of two boxes' shadows over the 4 box axes.

    Args:
        a, b: (..., 5) boxes (x, y, length, width, yaw), metres and radians (broadcast).
    Returns:
        (...) depth in metres, positive exactly when the boxes intersect.
    """
    def axes(box):  # length and width directions of a box
        c, s = box[..., 4].cos(), box[..., 4].sin()
        return torch.stack([c, s], -1), torch.stack([-s, c], -1)
    (ua, va), (ub, vb) = axes(a), axes(b)
    gap = b[..., :2] - a[..., :2]                                    # centre-to-centre vector
    depths = []
    for n in (ua, va, ub, vb):                                       # project everything on axis n
        ra = a[..., 2] / 2 * (ua * n).sum(-1).abs() + a[..., 3] / 2 * (va * n).sum(-1).abs()
        rb = b[..., 2] / 2 * (ub * n).sum(-1).abs() + b[..., 3] / 2 * (vb * n).sum(-1).abs()
        depths.append(ra + rb - (gap * n).sum(-1).abs())             # shadow overlap along n
    return torch.stack(depths, -1).amin(-1)


def collision_risk(traj: torch.Tensor, agents: torch.Tensor, agents_valid: torch.Tensor,
                   weights: LossWeights = LossWeights()) -> torch.Tensor:
    """r_{b,tau}(P): a soft "is the ego box hitting any valid agent box at this step" (used by Eq. 44).

    The paper names a differentiable oriented-box collision risk but does not define it. The
    library's choice: the ego footprint (:func:`ego_boxes`) against every valid agent box of the
    same step by separating-axis overlap depth, r = max over agents of sigmoid(4/m * depth), which
    is 0.5 when the boxes just touch.

    Args:
        traj: (B, T, 2) metres, every step longer than 5 cm. agents: (B, T, N, 5) boxes
            (x, y, length, width, yaw). agents_valid: (B, T, N) bool.
    Returns:
        (B, T) risk in [0, 1].
    """
    depth = box_overlap_depth(ego_boxes(traj)[:, :, None], agents)    # (B,T,N): ego vs every agent
    return (torch.sigmoid(weights.col_sharpness * depth) * agents_valid).amax(-1)


def road_cost(traj: torch.Tensor, drivable: torch.Tensor, grid: BEVGrid,
              weights: LossWeights = LossWeights()) -> torch.Tensor:
    """d_{b,tau,s}(P) = 1 - drivable value at three points across the car (used by Eq. 45).

    The paper says "three laterally displaced footprint points"; the library samples them at
    -0.925, 0, +0.925 m perpendicular to the heading, bilinearly. A point outside the grid reads 0
    drivable, so it counts as off-road.

    Args:
        traj: (B, T, 2) metres, every step longer than 5 cm. drivable: (B, 1, X, Y) in [0, 1].
        grid: the bounds of the drivable map.
    Returns:
        (B, T, S) cost in [0, 1].
    """
    yaw = _headings(traj)
    normal = torch.stack([-yaw.sin(), yaw.cos()], -1)                # unit vector to the car's left
    s = torch.tensor(weights.footprint_lateral, device=traj.device)  # (S,) lateral offsets in metres
    pts = traj[:, :, None] + s[:, None] * normal[:, :, None]         # (B,T,S,2)
    u_x = 2 * (pts[..., 0] - grid.x_min) / (grid.x_max - grid.x_min) - 1   # metres -> [-1, 1] for grid_sample
    u_y = 2 * (pts[..., 1] - grid.y_min) / (grid.y_max - grid.y_min) - 1
    B, T, S = u_x.shape                                    # grid_sample: [..., 0] indexes the LAST axis (y)
    val = F.grid_sample(drivable, torch.stack([u_y, u_x], -1).reshape(B, T * S, 1, 2),
                        mode="bilinear", padding_mode="zeros", align_corners=False)
    return 1 - val.reshape(B, T, S).clamp(0, 1)


def safety_terms(outputs: dict, batch: dict, grid: BEVGrid, weights: LossWeights = LossWeights()) -> dict:
    """The unweighted collision and road terms of the safety loss, on the refined trajectory.

    eq:collision_penalty (Eq. 44): c_b = sum_{j in A} w^a_j [(r_j(P-hat) - r_j(P*))_+
    + lambda_abs r_j(P-hat) 1(r_j(P*) < delta_c)] / sum_j w^a_j. eq:safety_loss (Eq. 45): collision
    part 1/(2B) sum_b c_b + 1/2 MeanTop_{q_c}(c), road part 1/(BTS) sum [(d(P-hat) - d(P*))_+
    + lambda^r_abs d(P-hat) 1(d(P*) < delta_r)]. The paper leaves open lambda_abs = lambda^r_abs = 0.1,
    delta_c = delta_r = 0.05, q_c = 0.25 and the anchors A = steps 2, 4, 6 with w^a = 1. The library
    masks with ``traj_valid`` (B in 1/(2B) counts the samples with a valid anchor, the road mean runs
    over valid steps) and takes r(P*), d(P*) without gradient, which changes no value; this is the
    unmasked form, and both trajectories must move more than 5 cm every step (see :func:`_headings`).

    Args:
        outputs: ``traj`` P-hat, (B, T, 2) metres.
        batch: ``traj`` P* (B, T, 2), ``agents`` (B, T, N, 5), ``agents_valid`` (B, T, N),
            ``drivable`` (B, 1, X, Y).
        grid: the bounds of the drivable map.
    Returns:
        ``col`` and ``road`` (scalars) and ``c``, the per-sample c_b (B,).
    """
    traj, gt = outputs["traj"], batch["traj"]
    A = [j - 1 for j in weights.anchor_steps]
    wa = torch.tensor(weights.anchor_weights, device=traj.device)                 # w^a_j
    agents, valid = batch["agents"], batch["agents_valid"]
    r_hat = collision_risk(traj, agents, valid, weights)[:, A]                    # (B,|A|) at the anchors
    r_gt = collision_risk(gt, agents, valid, weights)[:, A]                       # risk the human also took
    # the extra risk over the human's, plus a weak absolute penalty where the human was safe
    per_anchor = torch.relu(r_hat - r_gt) + weights.col_abs * r_hat * (r_gt < weights.col_delta)
    c = (per_anchor * wa).sum(-1) / wa.sum()                                      # Eq. (44): c_b, (B,)
    worst = c.topk(max(1, math.ceil(weights.col_q * len(c)))).values.mean()     # MeanTop_{q_c}: worst samples
    col = 0.5 * c.mean() + 0.5 * worst
    d_hat = road_cost(traj, batch["drivable"], grid, weights)
    d_gt = road_cost(gt, batch["drivable"], grid, weights)
    # 1/(BTS) sum: the extra off-road cost, plus a weak absolute penalty where the human stayed on the road
    road = (torch.relu(d_hat - d_gt) + weights.road_abs * d_hat * (d_gt < weights.road_delta)).mean()
    return {"col": col, "road": road, "c": c}


# --------------------------------------------------------------------------- objective: occupancy
def hbce(p: torch.Tensor, t: torch.Tensor, weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Hard-pixel balanced BCE: the mean of the hardest 25 % of the cells' pos-weighted BCE (in Eq. 46).

    The paper names HBCE ("hard-pixel balanced binary cross-entropy") but does not define it. The
    library follows the top-k loss of FIERY and PowerBEV: the per-cell BCE of the probabilities
    clamped to [eps, 1 - eps], occupied cells weighted by pos_weight = 2 (the "balanced" part), and
    only the hardest 25 % of the cells averaged ("hard-pixel"), pooled over the whole batch.
    pos_weight, the 25 % and eps are the library's choices (it takes the top-k mean with kthvalue
    instead of topk, the same value).

    Args:
        p: occupancy probabilities, any shape. t: targets in {0, 1}, the same shape.
    Returns:
        scalar loss.
    """
    p, t = p.flatten().clamp(weights.eps, 1 - weights.eps), t.flatten()
    # occupied cells count double
    bce = -(weights.hbce_pos_weight * t * torch.log(p) + (1 - t) * torch.log(1 - p))
    k = max(1, math.ceil(weights.hbce_hard_fraction * bce.numel()))   # how many "hard" cells
    return bce.topk(k).values.mean()                                   # easy cells get no gradient


def tversky(p: torch.Tensor, t: torch.Tensor, weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Tversky loss 1 - TP / (TP + alpha FP + beta FN) with soft counts (eq:tversky, Eq. 47).

    beta > alpha punishes misses more (alpha_Tv = 0.3, beta_Tv = 0.7 and eps are the library's
    choices). It works on the raw (unclamped) probabilities; TP / FP / FN are pooled over every
    cell given (the batch and the valid horizons), not computed per sample.

    Args:
        p: occupancy probabilities, any shape. t: targets in {0, 1}, the same shape.
    Returns:
        scalar loss.
    """
    tp = (p * t).sum()                  # predicted occupied and really occupied
    fp = (p * (1 - t)).sum()            # predicted occupied but empty
    fn = ((1 - p) * t).sum()            # occupied but predicted empty
    return 1 - (tp + weights.eps) / (tp + weights.tv_alpha * fp + weights.tv_beta * fn + weights.eps)


def occupancy_criterion(p: torch.Tensor, t: torch.Tensor,
                        weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Phi_occ = HBCE + lambda_Tv Tv, the common occupancy criterion (eq:occupancy_criterion, Eq. 46)."""
    return hbce(p, t, weights) + weights.tv * tversky(p, t, weights)


def occupancy_terms(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """The unweighted criteria of the occupancy loss: final, direct and present (eq:occupancy_loss, Eq. 48).

    L_occ = Phi_occ(O-hat) + lambda_dir Phi_occ(O-hat^dir) + lambda_pres Phi_occ(O-hat^pres). The
    future terms use only the horizons where ``batch["world_valid"]`` is True (whole B x T planes);
    the present occupancy has no mask, because the present frame is always annotated. The loss reads
    the probabilities O-hat (Eq. 34) and O-hat^dir (Eq. 32), not the logits.

    Args:
        outputs: ``occ``, ``occ_direct`` (B, T, X, Y) and ``occ_present`` (B, X, Y) probabilities.
        batch: ``occ`` (B, T, X, Y), ``occ_present`` (B, X, Y) targets, ``world_valid`` (B, T) bool.
    Returns:
        ``final``, ``direct``, ``present`` (scalars, before lambda_dir / lambda_pres).
    """
    wv = batch["world_valid"]                    # (B,T) bool: keep only annotated future horizons
    return {"final": occupancy_criterion(outputs["occ"][wv], batch["occ"][wv], weights),   # (n_valid, X, Y)
            "direct": occupancy_criterion(outputs["occ_direct"][wv], batch["occ"][wv], weights),
            "present": occupancy_criterion(outputs["occ_present"], batch["occ_present"], weights)}


# --------------------------------------------------------------------------- objective: flow
def flow_local_error(V: torch.Tensor, V_gt: torch.Tensor,
                     weights: LossWeights = LossWeights()) -> torch.Tensor:
    """e_flow = sum_d SL1(V_d, V*_d) + lambda_EPE ||V - V*||_2 (eq:flow_local_error, Eq. 49).

    The smooth-L1 beta (1 m) is the library's choice.

    Args:
        V, V_gt: (B, T, 2, X, Y) metres per step.
    Returns:
        (B, T, X, Y).
    """
    return (F.smooth_l1_loss(V, V_gt, reduction="none", beta=weights.sl1_beta).sum(2)   # SL1 on dx + dy
            + weights.epe * (V - V_gt).norm(dim=2))                                     # + lambda_EPE * EPE


def motion_target(v: torch.Tensor, weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Soft "is it moving" target m* = clip((||V*|| - delta_m) / s_m, 0, 1) (eq:motion_target, Eq. 50).

    0 for (near-)static cells, rising linearly to 1 for clearly moving ones. The paper leaves
    delta_m = 0.1 m/step and s_m = 0.5 m/step open.

    Args:
        v: V*, (..., 2, X, Y) metres per step.
    Returns:
        (..., X, Y) in [0, 1].
    """
    return ((v.norm(dim=-3) - weights.motion_delta) / weights.motion_scale).clamp(0, 1)


def flow_terms(outputs: dict, batch: dict, weights: LossWeights = LossWeights(),
               paper_literal_background: bool = False) -> dict:
    """The unweighted pieces of the flow loss (eq:flow_loss, Eq. 51).

    L_flow = sum omega Gamma e_flow / sum omega Gamma
    + lambda_mot [sum omega Gamma BCE(z, m*) / sum omega Gamma
    + lambda_bg sum Gamma-bar BCE(z, 0) / sum Gamma-bar] + lambda_bg sum Gamma-bar ||V|| / sum Gamma-bar.

    Background mask, paper vs library: the paper writes Gamma-bar = 1 - Gamma. The library uses
    Gamma = flow_valid AND world_valid and Gamma-bar = (NOT flow_valid) AND world_valid, so horizons
    without a world annotation are in neither mask, whereas the paper's literal 1 - Gamma counts
    them as background. With every horizon valid the two agree; ``paper_literal_background=True``
    gives the paper-literal value. omega_tau = 1, the smooth-L1 beta (1 m) and eps (1e-6) are the
    library's choices. The supervised flow is V-hat of eq:flow_ste (Eq. 31) and z the motion logits
    (BCE on logits). The library's norm has a zero gradient at 0 and otherwise equals ||.||_2; it
    gathers the Gamma cells before summing, the same value as these full-map sums.

    Args:
        outputs: ``flow`` V-hat (B, T, 2, X, Y) metres per step, ``motion_logits`` z (B, T, X, Y).
        batch: ``flow`` V* (B, T, 2, X, Y), ``flow_valid`` (B, T, X, Y) bool, ``world_valid`` (B, T) bool.
        paper_literal_background: use Gamma-bar = 1 - Gamma.
    Returns:
        ``reg``, ``mot``, ``bg_bce``, ``bg_norm`` (scalars).
    """
    V, V_gt, z = outputs["flow"], batch["flow"], outputs["motion_logits"]
    wv = batch["world_valid"][:, :, None, None]                    # (B,T,1,1) annotated horizons
    fg = (batch["flow_valid"] & wv).float()                        # Gamma: cells of matched, moving actors
    bg = 1 - fg if paper_literal_background else (~batch["flow_valid"] & wv).float()   # Gamma-bar
    omega = torch.tensor(weights.flow_time_weights[:V.shape[1]], device=V.device)     # omega_tau per horizon
    omega = omega[None, :, None, None]                                                 # (1,T,1,1)
    e = flow_local_error(V, V_gt, weights)                                             # Eq. (49)
    den, den_bg = (omega * fg).sum() + weights.eps, bg.sum() + weights.eps
    bce_fg = F.binary_cross_entropy_with_logits(z, motion_target(V_gt, weights), reduction="none")  # moving?
    bce_bg = F.binary_cross_entropy_with_logits(z, torch.zeros_like(z), reduction="none")  # background:static
    return {"reg": (omega * fg * e).sum() / den,                   # regress flow only where it is supervised
            "mot": (omega * fg * bce_fg).sum() / den,
            "bg_bce": (bg * bce_bg).sum() / den_bg,
            "bg_norm": (bg * V.norm(dim=2)).sum() / den_bg}        # no spurious motion in the background


def flow_parts(terms: dict, weights: LossWeights = LossWeights()) -> dict:
    """The terms of :func:`flow_terms` weighted and grouped as the library's ``total_loss`` parts (Eq. 51).

    ``flow_bg`` groups the two background terms: the paper puts lambda_bg BCE(z, 0) inside the
    lambda_mot bracket, so its weight is lambda_mot lambda_bg.
    """
    return {"flow_reg": terms["reg"], "flow_motion": weights.mot * terms["mot"],
            "flow_bg": weights.mot * weights.bg * terms["bg_bce"] + weights.bg * terms["bg_norm"]}


# --------------------------------------------------------------------------- objective: total
def total_objective(t: dict, weights: LossWeights = LossWeights()) -> dict:
    """The complete objective from the unweighted terms, with the Table 1 weights (Eq. 42-53).

    eq:world_loss (Eq. 52): L_world = L_occ + lambda_flow L_flow; eq:total_loss (Eq. 53):
    L = L_plan + L_safe + lambda_world L_world, with L_plan of Eq. (42) + (43), L_safe of Eq. (45),
    L_occ of Eq. (48) and L_flow of Eq. (51).

    Args:
        t: the union of :func:`wta_planning_terms`, :func:`other_planning_terms`,
            :func:`safety_terms`, :func:`occupancy_terms` and :func:`flow_terms`.
    Returns:
        ``plan``, ``safe``, ``occ``, ``flow``, ``world`` and ``total`` (scalars).
    """
    w = weights
    plan = (w.best * t["best"] + w.top * t["top"] + w.mode * t["mode"] + w.act * t["act"]          # Eq. 42
            + w.tail * t["tail"] + w.prog * t["prog"] + w.smooth * t["smooth"] + w.div * t["div"])  # Eq. 43
    safe = w.col * t["col"] + w.road * t["road"]                                                # Eq. 45
    occ = t["final"] + w.dir * t["direct"] + w.pres * t["present"]     # Eq. 48 (lambda_Tv is inside Phi_occ)
    flow = t["reg"] + w.mot * (t["mot"] + w.bg * t["bg_bce"]) + w.bg * t["bg_norm"]  # Eq. 51 (EPE is in e)
    world = occ + w.flow * flow                                                                 # Eq. 52
    return {"plan": plan, "safe": safe, "occ": occ, "flow": flow, "world": world,
            "total": plan + safe + w.world * world}                                             # Eq. 53
