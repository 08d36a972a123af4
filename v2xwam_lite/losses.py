"""Joint learning objective of Sec. 3.5.3 (eq:matching_cost .. eq:total_loss).

L = L_plan + L_safe + lambda_world L_world  (eq:total_loss), every weight from
:class:`~v2xwam_lite.config.LossWeights` (Table 1 plus the constants the paper leaves open).

Conventions used throughout (the paper leaves them open):

* ``l_SL1(p, p*)`` between two waypoints is the smooth-L1 (``LossWeights.sl1_beta``) summed over
  x and y, as eq:flow_local_error sums it over the flow components; ``SL1(.)`` of a sequence is
  the mean of that over its valid entries.
* Trajectory steps are 1-based in the paper and in ``LossWeights.anchor_steps``; tensors are
  0-based, so step j lives at index j - 1. ``p_0 = 0`` is the current ego origin.
* ``traj_valid`` masks every trajectory term: invalid steps contribute nothing, anchor weights
  are renormalised over the valid anchors, a term that needs step ``j_max`` skips samples where
  it is invalid, and samples without any valid step leave the batch means.
* Every ``parts`` entry is a weighted contribution, so each group is the sum of its members:
  plan = plan_best + plan_top + plan_mode + plan_act + reg_tail + reg_prog + reg_smooth + reg_div;
  safe = safe_col + safe_road; occ = occ_final + occ_direct + occ_present;
  flow = flow_reg + flow_motion + flow_bg; world = occ + lambda_flow flow;
  total = plan + safe + lambda_world world.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .config import LossWeights
from .contract import validate_targets
from .geometry import BEVGrid, box_overlap_depth, ego_boxes, trajectory_headings
from .model.kernels import topk_mean

# the model outputs the objective reads (a subset of contract.OUTPUT_KEYS)
OUTPUT_KEYS = ("traj", "modes", "mode_logits", "mode_index", "actions_prelim", "occ", "occ_direct",
               "occ_present", "flow", "motion_logits")
INPUT_KEYS = ("drivable",)  # the model input the safety loss reads besides the targets


# --------------------------------------------------------------------------- helpers
def point_sl1(a: torch.Tensor, b: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Waypoint smooth-L1 ``l_SL1``: elementwise smooth-L1 summed over the last (x, y) axis (broadcasts)."""
    a, b = torch.broadcast_tensors(a, b)
    return F.smooth_l1_loss(a, b, reduction="none", beta=beta).sum(-1)


def safe_norm(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Euclidean norm over ``dim`` with a zero (not NaN) gradient at 0.

    Written out because ``torch.linalg.vector_norm`` over a non-last axis is ~50x slower on CPU.
    """
    sq = (x * x).sum(dim)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over ``mask`` (broadcast); 0, still attached to the graph, when it is empty."""
    m = mask.to(x.dtype).expand_as(x)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def mean_top(values: torch.Tensor, mask: torch.Tensor, q: float) -> torch.Tensor:
    """``MeanTop_q``: mean of the largest ceil(q n) of the n valid values (at least one)."""
    v = values[mask]                                                 # (n,)
    if v.numel() == 0:
        return values.sum() * 0.0
    k = max(1, math.ceil(q * v.numel()))
    return v.topk(k).values.mean()


def increments(traj: torch.Tensor, valid: torch.Tensor):
    """Consecutive waypoint increments with ``p_0 = 0`` and their validity.

    Args:
        traj: (B, T, 2) metres; valid: (B, T) bool.
    Returns:
        (B, T, 2) increments ``p_tau - p_{tau-1}`` and (B, T) bool (both endpoints valid).
    """
    prev = torch.cat([torch.zeros_like(traj[:, :1]), traj[:, :-1]], dim=1)   # (B, T, 2)
    prev_valid = torch.cat([torch.ones_like(valid[:, :1]), valid[:, :-1]], dim=1)
    return traj - prev, valid & prev_valid


def anchor_index(weights: LossWeights, horizon: int, device=None) -> torch.Tensor:
    """0-based indices of the anchor horizons A (``LossWeights.anchor_steps`` are 1-based)."""
    steps = tuple(weights.anchor_steps)
    if len(steps) == 0 or min(steps) < 1 or max(steps) > horizon:
        raise ValueError(f"LossWeights.anchor_steps={steps} must be 1-based steps within 1..{horizon}")
    if len(weights.anchor_weights) != len(steps):
        raise ValueError(f"LossWeights.anchor_weights has {len(weights.anchor_weights)} entries, "
                         f"anchor_steps has {len(steps)}")
    return torch.tensor(steps, device=device, dtype=torch.long) - 1


def time_weights(values: tuple, horizon: int, name: str, like: torch.Tensor) -> torch.Tensor:
    """The first ``horizon`` entries of a per-step weight tuple as a tensor like ``like``."""
    if len(values) < horizon:
        raise ValueError(f"LossWeights.{name} has {len(values)} entries; the horizon needs {horizon}")
    return torch.tensor(values[:horizon], dtype=like.dtype, device=like.device)


def _anchor_weights(weights: LossWeights, valid_a: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Anchor weights w^a times anchor validity, (B, |A|)."""
    wa = torch.tensor(weights.anchor_weights, dtype=like.dtype, device=like.device)
    return wa * valid_a.to(like.dtype)


# --------------------------------------------------------------------------- planning
def matching_cost(modes: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                  weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Matching cost C(P^(k), P*) of every candidate (eq:matching_cost).

    Args:
        modes: (B, K, T, 2) candidates, metres. gt: (B, T, 2). valid: (B, T) bool.
    Returns:
        (B, K) cost: anchor-weighted smooth-L1 + lambda_e ||p^(k)_jmax - p*_jmax||.
    """
    idx = anchor_index(weights, gt.shape[1], gt.device)
    jmax = int(idx.max())
    wv = _anchor_weights(weights, valid[:, idx], gt)                            # (B, |A|)
    sl1 = point_sl1(modes[:, :, idx], gt[:, None, idx], weights.sl1_beta)      # (B, K, |A|)
    anchor = (sl1 * wv[:, None]).sum(-1) / wv.sum(-1, keepdim=True).clamp_min(weights.eps)
    end = torch.linalg.vector_norm(modes[:, :, jmax] - gt[:, None, jmax], dim=-1)   # (B, K)
    return anchor + weights.lambda_e * end * valid[:, None, jmax].to(gt.dtype)


def best_mode(cost: torch.Tensor) -> torch.Tensor:
    """Best-matching mode k-dagger = argmin_k C (eq:best_mode). cost (B, K) -> (B,) long."""
    return cost.argmin(dim=-1)


def trajectory_regression(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                          weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Trajectory regression operator Phi_traj per sample (eq:trajectory_regression).

    Dense term ``1/T sum_tau w^d_tau l_SL1`` (1/T becomes 1/#valid steps under the mask) plus the
    anchor-weighted mean L2 error.

    Args:
        pred, gt: (B, T, 2) metres. valid: (B, T) bool.
    Returns:
        (B,) Phi_traj.
    """
    T = gt.shape[1]
    wd = time_weights(weights.dense_weights, T, "dense_weights", gt)           # (T,)
    v = valid.to(gt.dtype)
    dense = (point_sl1(pred, gt, weights.sl1_beta) * wd * v).sum(-1) / v.sum(-1).clamp_min(1.0)
    idx = anchor_index(weights, T, gt.device)
    wv = _anchor_weights(weights, valid[:, idx], gt)                            # (B, |A|)
    err = torch.linalg.vector_norm(pred[:, idx] - gt[:, idx], dim=-1)          # (B, |A|)
    return dense + (wv * err).sum(-1) / wv.sum(-1).clamp_min(weights.eps)


def _select(modes: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Candidate k[b] of each sample: (B, K, T, 2), (B,) -> (B, T, 2)."""
    return modes[torch.arange(modes.shape[0], device=modes.device), k]


def progress_term(traj: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                  weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Progress consistency SL1(||dP||, ||dP*||) + 1/2 SL1(D, D*) (in eq:planning_regularization).

    D is the cumulative travelled distance; it is compared only on the valid prefix.
    """
    d_hat, v_inc = increments(traj, valid)
    d_gt, _ = increments(gt, valid)
    s_hat = torch.linalg.vector_norm(d_hat, dim=-1)                            # (B, T)
    s_gt = torch.linalg.vector_norm(d_gt, dim=-1)
    step = masked_mean(F.smooth_l1_loss(s_hat, s_gt, reduction="none", beta=weights.sl1_beta), v_inc)
    v_cum = torch.cumprod(v_inc.to(traj.dtype), dim=1).bool()                  # (B, T) valid prefix
    dist = F.smooth_l1_loss(s_hat.cumsum(1), s_gt.cumsum(1), reduction="none", beta=weights.sl1_beta)
    return step + 0.5 * masked_mean(dist, v_cum)


def smoothness_term(traj: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Smoothness Mean||d^2 P||_1 + 1/4 Mean||d^3 P||_1 (in eq:planning_regularization).

    Differences are taken on [p_0 = 0, p_1..p_T].
    """
    full = torch.cat([torch.zeros_like(traj[:, :1]), traj], dim=1)             # (B, T+1, 2)
    v = torch.cat([torch.ones_like(valid[:, :1]), valid], dim=1)               # (B, T+1)
    d2 = torch.diff(full, n=2, dim=1).abs().sum(-1)                            # (B, T-1)
    d3 = torch.diff(full, n=3, dim=1).abs().sum(-1)                            # (B, T-2)
    v2 = v[:, :-2] & v[:, 1:-1] & v[:, 2:]
    v3 = v2[:, :-1] & v2[:, 1:]
    return masked_mean(d2, v2) + 0.25 * masked_mean(d3, v3)


def diversity_term(modes: torch.Tensor, jmax: int, margin: float) -> torch.Tensor:
    """Mode diversity (in eq:planning_regularization).

    Mean_{m != n} [m_div - ||p^(m)_jmax - p^(n)_jmax||]_+.
    """
    ends = modes[:, :, jmax]                                                   # (B, K, 2)
    K = ends.shape[1]
    if K < 2:
        return modes.sum() * 0.0
    dist = torch.linalg.vector_norm(ends[:, :, None] - ends[:, None], dim=-1)  # (B, K, K)
    off = ~torch.eye(K, dtype=torch.bool, device=modes.device)
    return torch.relu(margin - dist)[:, off].mean()


def planning_regularization(top: torch.Tensor, traj: torch.Tensor, modes: torch.Tensor,
                            gt: torch.Tensor, valid: torch.Tensor,
                            weights: LossWeights = LossWeights()) -> dict:
    """Planning regularizer R_plan, as weighted parts (eq:planning_regularization).

    The tail term uses the selected candidate P^(k*) as the paper writes it. Progress and
    smoothness use the refined trajectory ``traj``: it is the planner's final, executed and
    evaluated output, the paper names that term's trajectory P-hat (no mode superscript), and
    its gradient still reaches the selected candidate through traj = P^(0) + correction.

    Args:
        top: (B, T, 2) P^(k*). traj: (B, T, 2) refined. modes: (B, K, T, 2). gt: (B, T, 2).
        valid: (B, T) bool.
    Returns:
        dict reg_tail, reg_prog, reg_smooth, reg_div (scalars, already weighted).
    """
    jmax = int(anchor_index(weights, gt.shape[1], gt.device).max())
    tail_err = torch.linalg.vector_norm(top[:, jmax] - gt[:, jmax], dim=-1)   # (B,)
    return {
        "reg_tail": weights.tail * mean_top(tail_err, valid[:, jmax], weights.tail_q),
        "reg_prog": weights.prog * progress_term(traj, gt, valid, weights),
        "reg_smooth": weights.smooth * smoothness_term(traj, valid),
        "reg_div": weights.div * diversity_term(modes, jmax, weights.div_margin),
    }


def planning_loss(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """Multimodal planning loss L_plan, as weighted parts (eq:planning_loss).

    lambda_best Phi(P^(k-dagger)) + lambda_top Phi(P^(k*)) + lambda_mode CE(l, k-dagger)
    + lambda_act SL1(A-hat, A*) + R_plan. k-dagger is chosen without gradient; A-hat is
    ``outputs["actions_prelim"]`` (the preliminary plan's actions, eq:action_sequence) and A*
    the ground-truth waypoint increments.

    Returns:
        dict plan_best, plan_top, plan_mode, plan_act, reg_tail, reg_prog, reg_smooth, reg_div, plan.
    """
    gt, valid, modes = batch["traj"], batch["traj_valid"].bool(), outputs["modes"]
    has = valid.any(-1)                                                        # (B,)
    with torch.no_grad():
        k_dag = best_mode(matching_cost(modes, gt, valid, weights))           # (B,)
    top = _select(modes, outputs["mode_index"].long())                         # (B, T, 2)
    a_gt, v_inc = increments(gt, valid)
    phi_best = trajectory_regression(_select(modes, k_dag), gt, valid, weights)   # (B,)
    phi_top = trajectory_regression(top, gt, valid, weights)                       # (B,)
    ce = F.cross_entropy(outputs["mode_logits"], k_dag, reduction="none")          # (B,)
    act = point_sl1(outputs["actions_prelim"], a_gt, weights.sl1_beta)             # (B, T)
    parts = {
        "plan_best": weights.best * masked_mean(phi_best, has),
        "plan_top": weights.top * masked_mean(phi_top, has),
        "plan_mode": weights.mode * masked_mean(ce, has),
        "plan_act": weights.act * masked_mean(act, v_inc),
    }
    parts.update(planning_regularization(top, outputs["traj"], modes, gt, valid, weights))
    parts["plan"] = sum(parts.values())
    return parts


# --------------------------------------------------------------------------- safety
def collision_risk(traj: torch.Tensor, agents: torch.Tensor, agents_valid: torch.Tensor,
                   sharpness: float = LossWeights.col_sharpness) -> torch.Tensor:
    """Differentiable oriented-box collision risk r_{b,j}(P) at every step (used by eq:collision_penalty).

    The ego footprint (4.084 x 1.85 m, centred 0.5 m ahead of the waypoint along the heading,
    :func:`~v2xwam_lite.geometry.ego_boxes`) is compared with every valid future agent box of the
    same step by separating-axis penetration depth (the smallest overlap over the four box axes,
    positive exactly when the boxes intersect), passed through ``sigmoid(sharpness * depth)``:
    0.5 at touching, ~1 for a metre of penetration, ~0 a few metres apart. Max over agents.

    Args:
        traj: (B, T, 2) metres. agents: (B, T, N, 5) x, y, length, width, yaw.
        agents_valid: (B, T, N) bool. sharpness: 1/m.
    Returns:
        (B, T) risk in [0, 1] (0 where no agent is valid).
    """
    if agents.shape[2] == 0:
        return traj[..., 0] * 0.0
    ego = ego_boxes(traj)                                                      # (B, T, 5)
    depth = box_overlap_depth(ego[:, :, None], agents)                         # (B, T, N)
    risk = torch.sigmoid(sharpness * depth) * agents_valid.to(traj.dtype)
    return risk.amax(dim=-1)


def collision_penalty(r_hat: torch.Tensor, r_gt: torch.Tensor, valid_a: torch.Tensor,
                      weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Per-sample collision penalty c_b (eq:collision_penalty).

    Args:
        r_hat, r_gt: (B, |A|) risks of the prediction and of the ground truth at the anchors.
        valid_a: (B, |A|) bool anchor validity.
    Returns:
        (B,) c_b: anchor-weighted (r_hat - r_gt)_+ + lambda_abs r_hat 1(r_gt < delta_c).
    """
    term = torch.relu(r_hat - r_gt) + weights.col_abs * r_hat * (r_gt < weights.col_delta).to(r_hat.dtype)
    wv = _anchor_weights(weights, valid_a, r_hat)                              # (B, |A|)
    return (wv * term).sum(-1) / wv.sum(-1).clamp_min(weights.eps)


def footprint_points(traj: torch.Tensor, lateral: tuple) -> torch.Tensor:
    """Laterally displaced footprint points of each waypoint, perpendicular to the heading.

    Args:
        traj: (B, T, 2) metres. lateral: S offsets in metres (positive to the left).
    Returns:
        (B, T, S, 2) points in metres.
    """
    yaw = trajectory_headings(traj)                                            # (B, T)
    normal = torch.stack([-torch.sin(yaw), torch.cos(yaw)], dim=-1)            # (B, T, 2)
    s = torch.tensor(lateral, dtype=traj.dtype, device=traj.device)            # (S,)
    return traj[:, :, None] + s[:, None] * normal[:, :, None]


def road_cost(traj: torch.Tensor, drivable: torch.Tensor, lateral: tuple = LossWeights.footprint_lateral,
              grid: BEVGrid | None = None) -> torch.Tensor:
    """Off-road cost d_{b,tau,s}(P) (used by eq:safety_loss).

    d = 1 - bilinear drivable value at the footprint points.

    Points outside the grid read 0 drivable (``grid_sample`` zero padding), i.e. count as off-road.

    Args:
        traj: (B, T, 2) metres. drivable: (B, 1, X, Y) in [0, 1]. grid: bounds (default paper grid;
            the normalized coordinates depend only on the bounds, not on X, Y).
    Returns:
        (B, T, S) cost in [0, 1].
    """
    grid = grid or BEVGrid()
    pts = footprint_points(traj, lateral)                                      # (B, T, S, 2)
    B, T, S, _ = pts.shape
    u_y, u_x = grid.metric_to_normalized(pts[..., 0], pts[..., 1])
    g = torch.stack([u_y, u_x], dim=-1).reshape(B, T * S, 1, 2)
    val = F.grid_sample(drivable.to(traj.dtype), g, mode="bilinear", padding_mode="zeros",
                        align_corners=False)                                   # (B, 1, T*S, 1)
    return 1.0 - val.reshape(B, T, S).clamp(0.0, 1.0)


def safety_loss(outputs: dict, batch: dict, weights: LossWeights = LossWeights(),
                grid: BEVGrid | None = None) -> dict:
    """Safety loss L_safe on the refined trajectory ``outputs["traj"]``, as weighted parts (eq:safety_loss).

    lambda_col [1/(2B) sum_b c_b + 1/2 MeanTop_{q_c}(c)] + lambda_road mean_{b,tau,s}
    [(d(P-hat) - d(P*))_+ + lambda^r_abs d(P-hat) 1(d(P*) < delta_r)]. B counts the samples with
    at least one valid anchor; the road mean runs over valid steps. Ground-truth risks and costs
    carry no gradient.

    Returns:
        dict safe_col, safe_road, safe.
    """
    traj, gt, valid = outputs["traj"], batch["traj"], batch["traj_valid"].bool()
    agents, agents_valid = batch["agents"].to(traj.dtype), batch["agents_valid"].bool()
    idx = anchor_index(weights, gt.shape[1], gt.device)
    r_hat = collision_risk(traj, agents, agents_valid, weights.col_sharpness)[:, idx]     # (B, |A|)
    with torch.no_grad():
        r_gt = collision_risk(gt, agents, agents_valid, weights.col_sharpness)[:, idx]
        d_gt = road_cost(gt, batch["drivable"], weights.footprint_lateral, grid)         # (B, T, S)
    c = collision_penalty(r_hat, r_gt, valid[:, idx], weights)                           # (B,)
    has = valid[:, idx].any(-1)
    col = weights.col * (0.5 * masked_mean(c, has) + 0.5 * mean_top(c, has, weights.col_q))
    d_hat = road_cost(traj, batch["drivable"], weights.footprint_lateral, grid)          # (B, T, S)
    term = torch.relu(d_hat - d_gt) + weights.road_abs * d_hat * (d_gt < weights.road_delta).to(d_hat.dtype)
    road = weights.road * masked_mean(term, valid[:, :, None])
    return {"safe_col": col, "safe_road": road, "safe": col + road}


# --------------------------------------------------------------------------- occupancy
def _valid_cells(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None):
    """The valid cells of ``pred`` and ``target`` as flat vectors (views when every cell is valid).

    Selecting once, before the loss, lets every per-cell operation run without a mask.
    """
    if mask is None or bool(mask.all()):
        return pred.reshape(-1), target.reshape(-1)
    lead = mask.dim()
    while lead > 1 and mask.shape[lead - 1] == 1:  # trailing singleton dims: whole planes
        lead -= 1
    if lead < mask.dim():                          # e.g. (B, T, 1, 1): select planes, no cell mask
        keep = mask.reshape(mask.shape[:lead])
        return pred[keep].reshape(-1), target[keep].reshape(-1)
    mask = mask.expand_as(pred)
    return pred[mask], target[mask]


def _hard_mean(values: torch.Tensor, fraction: float) -> torch.Tensor | None:
    """Mean of the largest k = ``ceil(fraction n)`` of the n values of a flat vector (None when n = 0).

    The top-k mean ``values.topk(k).values.mean()``, computed by
    :func:`~v2xwam_lite.model.kernels.topk_mean` from the k-th largest value (``torch.kthvalue``):
    equal to it in value, and in gradient unless the k-th largest value is tied.
    """
    n = values.numel()
    if n == 0:
        return None
    return topk_mean(values, max(1, math.ceil(fraction * n)))


def hbce(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
         hard_fraction: float = LossWeights.hbce_hard_fraction,
         pos_weight: float = LossWeights.hbce_pos_weight, eps: float = LossWeights.eps) -> torch.Tensor:
    """Hard-pixel balanced binary cross-entropy HBCE (the first term of eq:occupancy_criterion).

    The paper names HBCE without defining it. Here, as the top-k segmentation loss of the BEV
    forecasting work the paper compares with (FIERY, PowerBEV): the per-cell BCE of the clamped
    probabilities, with occupied cells weighted by ``pos_weight`` (the class balancing), averaged
    over the hardest ``hard_fraction`` of the valid cells (largest weighted BCE, at least one),
    pooled over the batch. A per-class balance by frequency was rejected: with ~0.5% occupied
    cells it makes the optimal probability of any cell with a 0.3% chance of occupancy exceed the
    0.30 decision threshold.

    Args:
        pred: (...) probabilities. target: (...) in [0, 1]. mask: (...) bool valid cells, or
            None (every cell valid).
    Returns:
        scalar.
    """
    p, t = _valid_cells(pred, target, mask)
    p = p.clamp(eps, 1.0 - eps)
    bce = -(pos_weight * t * torch.log(p) + (1.0 - t) * torch.log1p(-p))  # (n,)
    hard = _hard_mean(bce, hard_fraction)
    return pred.sum() * 0.0 if hard is None else hard


def tversky(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
            alpha: float = LossWeights.tv_alpha, beta: float = LossWeights.tv_beta,
            eps: float = LossWeights.eps) -> torch.Tensor:
    """Tversky loss 1 - (TP + eps) / (TP + alpha FP + beta FN + eps) over the valid cells (eq:tversky).

    Soft counts from probabilities, pooled over the batch. pred, target, mask: (...); mask None
    means every cell is valid. FP = sum p (1 - t) = sum p - TP and FN = sum (1 - p) t = sum t - TP.
    """
    p, t = _valid_cells(pred, target, mask)
    tp = (p * t).sum()
    fp, fn = p.sum() - tp, t.sum() - tp
    return 1.0 - (tp + eps) / (tp + alpha * fp + beta * fn + eps)


def occupancy_criterion(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
                        weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Occupancy criterion Phi_occ = HBCE + lambda_Tv Tv (eq:occupancy_criterion)."""
    p, t = _valid_cells(pred, target, mask)
    return (hbce(p, t, None, weights.hbce_hard_fraction, weights.hbce_pos_weight, weights.eps)
            + weights.tv * tversky(p, t, None, weights.tv_alpha, weights.tv_beta, weights.eps))


def occupancy_loss(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """Occupancy loss L_occ, as weighted parts (eq:occupancy_loss).

    Phi(O, O*) + lambda_dir Phi(O_dir, O*) on the world-valid horizons, + lambda_pres
    Phi(O_pres, O*_pres) on every sample (the present frame is always annotated).

    Returns:
        dict occ_final, occ_direct, occ_present, occ.
    """
    target = batch["occ"].to(outputs["occ"].dtype)                             # (B, T, X, Y)
    mask = batch["world_valid"].bool()[:, :, None, None]                       # (B, T, 1, 1)
    pres_t = batch["occ_present"].to(outputs["occ_present"].dtype)             # (B, X, Y)
    parts = {
        "occ_final": occupancy_criterion(outputs["occ"], target, mask, weights),
        "occ_direct": weights.dir * occupancy_criterion(outputs["occ_direct"], target, mask, weights),
        "occ_present": weights.pres * occupancy_criterion(outputs["occ_present"], pres_t, None, weights),
    }
    parts["occ"] = sum(parts.values())
    return parts


# --------------------------------------------------------------------------- flow
def flow_local_error(pred: torch.Tensor, gt: torch.Tensor, weights: LossWeights = LossWeights(),
                     dim: int = 2) -> torch.Tensor:
    """Local flow error e_flow = sum_d SL1(V_d, V*_d) + lambda_EPE ||V - V*|| (eq:flow_local_error).

    Args:
        pred, gt: flow in metres with the (dx, dy) axis at ``dim``: (B, T, 2, X, Y) maps
            (dim 2) or (n, 2) cells (dim -1).
    Returns:
        the error with ``dim`` removed, e.g. (B, T, X, Y).
    """
    sl1 = F.smooth_l1_loss(pred, gt, reduction="none", beta=weights.sl1_beta).sum(dim)
    return sl1 + weights.epe * safe_norm(pred - gt, dim=dim)


def motion_target(gt: torch.Tensor, delta_m: float = LossWeights.motion_delta,
                  s_m: float = LossWeights.motion_scale, dim: int = 2) -> torch.Tensor:
    """Soft motion target m* = clip((||V*|| - delta_m) / s_m, 0, 1) (eq:motion_target).

    Args:
        gt: flow in metres per step with the (dx, dy) axis at ``dim``, e.g. (B, T, 2, X, Y).
    Returns:
        ``gt`` without ``dim``, e.g. (B, T, X, Y), in [0, 1].
    """
    return ((safe_norm(gt, dim=dim) - delta_m) / s_m).clamp(0.0, 1.0)


def flow_loss(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """Flow loss L_flow, as weighted parts (eq:flow_loss).

    Gamma = flow_valid at world-valid horizons (weighted by omega_tau); Gamma-bar = the remaining
    cells of world-valid horizons. flow_reg is the weighted local error over Gamma; flow_motion
    is lambda_mot times the motion-confidence BCE over Gamma; flow_bg is lambda_mot lambda_bg
    BCE(z, 0) plus lambda_bg ||V|| over Gamma-bar. Only ``flow`` and ``motion_logits`` are read.
    Gamma holds a few hundred cells per sample, so its terms are computed on those cells only.

    Returns:
        dict flow_reg, flow_motion, flow_bg, flow.
    """
    pred, z = outputs["flow"], outputs["motion_logits"]                        # (B, T, 2, X, Y), (B, T, X, Y)
    gt = batch["flow"].to(pred.dtype)
    wv = batch["world_valid"].bool()[:, :, None, None]                         # (B, T, 1, 1)
    fv = batch["flow_valid"].bool()
    omega = time_weights(weights.flow_time_weights, pred.shape[1], "flow_time_weights", pred)
    cells = (fv & wv).nonzero(as_tuple=True)                                   # Gamma: b, t, x, y (n,)
    w = omega[cells[1]]                                                        # (n,)
    p_c, g_c = pred.movedim(2, -1)[cells], gt.movedim(2, -1)[cells]            # (n, 2) each
    den = w.sum() + weights.eps
    bce_m = F.binary_cross_entropy_with_logits(
        z[cells], motion_target(g_c, weights.motion_delta, weights.motion_scale, dim=-1), reduction="none")
    bg = (~fv & wv).to(pred.dtype)                                             # Gamma-bar, (B, T, X, Y)
    den_bg = bg.sum() + weights.eps
    parts = {
        "flow_reg": (w * flow_local_error(p_c, g_c, weights, dim=-1)).sum() / den,
        "flow_motion": weights.mot * (w * bce_m).sum() / den,
        # BCE(z, 0) = log(1 + e^z) = softplus(z)
        "flow_bg": (weights.mot * weights.bg * (bg * F.softplus(z)).sum() / den_bg
                    + weights.bg * (bg * safe_norm(pred, dim=2)).sum() / den_bg),
    }
    parts["flow"] = sum(parts.values())
    return parts


def world_loss(outputs: dict, batch: dict, weights: LossWeights = LossWeights()) -> dict:
    """Future-world loss L_world = L_occ + lambda_flow L_flow, with its parts (eq:world_loss)."""
    parts = occupancy_loss(outputs, batch, weights)
    parts.update(flow_loss(outputs, batch, weights))
    parts["world"] = parts["occ"] + weights.flow * parts["flow"]
    return parts


# --------------------------------------------------------------------------- total
def check_inputs(outputs: dict, batch: dict) -> None:
    """Raise ValueError naming a missing key, or a shape, dtype or value outside the batch contract.

    The targets (and ``drivable``) are checked by :func:`~v2xwam_lite.contract.validate_targets`;
    the outputs the objective reads must be present and agree with the targets' shapes.
    """
    missing = [k for k in OUTPUT_KEYS if k not in outputs]
    if missing:
        raise ValueError(f"total_loss: outputs lacks key(s) {missing}")
    validate_targets(batch, inputs=INPUT_KEYS)
    B, T = batch["traj"].shape[:2]
    expect = {"traj": (B, T, 2), "actions_prelim": (B, T, 2), "occ": tuple(batch["occ"].shape),
              "flow": tuple(batch["flow"].shape)}
    for key, shape in expect.items():
        got = tuple(outputs[key].shape)
        if got != shape:
            raise ValueError(f"total_loss: outputs[{key!r}] has shape {got}, expected {shape}")
    m = tuple(outputs["modes"].shape)
    if len(m) != 4 or m[0] != B or m[2] != T or m[3] != 2:
        raise ValueError(f"total_loss: outputs['modes'] has shape {tuple(outputs['modes'].shape)}, "
                         f"expected ({B}, K, {T}, 2)")


def total_loss(outputs: dict, batch: dict, weights: LossWeights = LossWeights(),
               grid: BEVGrid | None = None):
    """Complete training objective L = L_plan + L_safe + lambda_world L_world (eq:total_loss).

    Args:
        outputs: the model's output dict (docs/DESIGN.md section 4.3: traj, modes, mode_logits, mode_index,
            actions_prelim, occ, occ_direct, occ_present, flow, motion_logits).
        batch: the collated batch (traj, traj_valid, agents, agents_valid, drivable, occ,
            world_valid, occ_present, flow, flow_valid), checked against the target contract
            before any loss runs (ValueError naming the key).
        weights: loss weights. grid: BEV bounds for the drivable-map lookup (default paper grid).
    Returns:
        (loss, parts): the scalar loss with its graph, and every named part detached
        (``parts["total"]`` is the loss itself, not detached).
    """
    check_inputs(outputs, batch)
    parts = planning_loss(outputs, batch, weights)
    parts.update(safety_loss(outputs, batch, weights, grid))
    parts.update(world_loss(outputs, batch, weights))
    loss = parts["plan"] + parts["safe"] + weights.world * parts["world"]
    logged = {k: v.detach() for k, v in parts.items()}
    logged["total"] = loss
    return loss, logged
