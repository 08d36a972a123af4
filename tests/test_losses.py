"""The joint objective (Sec. 3.5.3) on inputs with closed-form answers."""
import math
import re

import pytest
import torch

from v2xwam_lite import BEVGrid, GridConfig, LossWeights, losses
from v2xwam_lite.geometry import EGO_LENGTH, EGO_WIDTH
from v2xwam_lite.model.kernels import kth_largest_index

W = LossWeights()
T = 10
GRID = BEVGrid(GridConfig(nx=16, ny=16))


def straight(B=1, speed=1.0):
    """(B, T, 2) constant-velocity path along +x: p_tau = (speed tau, 0)."""
    tau = torch.arange(1, T + 1, dtype=torch.float32)
    return torch.stack([speed * tau, torch.zeros(T)], -1).expand(B, T, 2).clone()


def random_case(B=3, K=4, N=3, X=16, Y=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    u = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    gt = straight(B) + 0.3 * r(B, T, 2)
    modes = gt[:, None] + 2.0 * r(B, K, T, 2)
    logits = r(B, K)
    k = logits.argmax(-1)
    prelim = modes[torch.arange(B), k]
    outputs = {
        "traj": prelim + 0.2 * r(B, T, 2), "traj_prelim": prelim, "modes": modes, "mode_logits": logits,
        "mode_index": k, "actions_prelim": torch.diff(prelim, dim=1, prepend=torch.zeros(B, 1, 2)),
        "occ": u(B, T, X, Y), "occ_direct": u(B, T, X, Y), "occ_present": u(B, X, Y),
        "flow": 0.5 * r(B, T, 2, X, Y), "motion_logits": r(B, T, X, Y),
    }
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 7:] = False
    agents = torch.cat([gt[:, :, None] + 4.0 * r(B, T, N, 2), torch.full((B, T, N, 1), 4.5),
                        torch.full((B, T, N, 1), 1.9), r(B, T, N, 1)], -1)
    occ = (u(B, T, X, Y) > 0.8).float()
    world_valid = torch.ones(B, T, dtype=torch.bool)
    world_valid[0, 9] = False
    batch = {
        "traj": gt, "traj_valid": valid, "agents": agents, "agents_valid": u(B, T, N) > 0.3,
        "drivable": (u(B, 1, X, Y) > 0.3).float(), "occ": occ, "world_valid": world_valid,
        "occ_present": (u(B, X, Y) > 0.8).float(), "flow": r(B, T, 2, X, Y), "flow_valid": occ > 0,
    }
    return outputs, batch


# --------------------------------------------------------------------------- total
def test_every_part_finite_non_negative_and_groups_sum():
    outputs, batch = random_case()
    for v in outputs.values():
        v.requires_grad_(v.is_floating_point())
    loss, parts = losses.total_loss(outputs, batch, W, GRID)
    names = ["plan", "plan_best", "plan_top", "plan_mode", "plan_act", "reg_tail", "reg_prog", "reg_smooth",
             "reg_div", "safe", "safe_col", "safe_road", "occ", "occ_final", "occ_direct", "occ_present",
             "flow", "flow_reg", "flow_motion", "flow_bg", "world", "total"]
    assert set(names) <= set(parts)
    for n in names:
        assert torch.isfinite(parts[n]) and parts[n].item() >= 0.0, n
        assert parts[n].requires_grad == (n == "total"), n
    p = {k: v.item() for k, v in parts.items()}
    groups = {"plan": names[1:9], "safe": ["safe_col", "safe_road"],
              "occ": ["occ_final", "occ_direct", "occ_present"],
              "flow": ["flow_reg", "flow_motion", "flow_bg"]}
    for group, members in groups.items():
        assert p[group] == pytest.approx(sum(p[m] for m in members), rel=1e-5), group
    assert p["world"] == pytest.approx(p["occ"] + W.flow * p["flow"], rel=1e-5)
    assert loss.item() == pytest.approx(p["plan"] + p["safe"] + W.world * p["world"], rel=1e-5)
    loss.backward()
    for key in ("traj", "modes", "mode_logits", "actions_prelim", "occ", "occ_direct", "occ_present", "flow",
                "motion_logits"):
        grad = outputs[key].grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, key


def test_missing_key_and_bad_shape_raise():
    outputs, batch = random_case()
    del outputs["motion_logits"]
    with pytest.raises(ValueError, match="motion_logits"):
        losses.total_loss(outputs, batch)
    outputs, batch = random_case()
    outputs["traj"] = outputs["traj"][:, :5]
    with pytest.raises(ValueError, match="traj"):
        losses.total_loss(outputs, batch)


def test_invalid_steps_and_horizons_do_not_matter():
    outputs, batch = random_case()
    _, p1 = losses.total_loss(outputs, batch, W, GRID)
    batch["traj"][1, 7:] += 100.0           # invalid trajectory steps of sample 1
    batch["occ"][0, 9] = 1.0 - batch["occ"][0, 9]   # invalid world horizon of sample 0
    batch["flow"][0, 9] += 5.0
    _, p2 = losses.total_loss(outputs, batch, W, GRID)
    for k in ("plan", "safe", "occ", "flow", "total"):
        assert p1[k].item() == pytest.approx(p2[k].item(), rel=1e-6), k


# --------------------------------------------------------------------------- planning
def test_matching_cost_picks_the_mode_equal_to_ground_truth():
    gt = straight(2)
    valid = torch.ones(2, T, dtype=torch.bool)
    offsets = torch.tensor([3.0, -1.0, 0.0, 0.5])
    modes = gt[:, None] + torch.stack([offsets, offsets], -1)[None, :, None, :]   # (2, 4, T, 2)
    cost = losses.matching_cost(modes, gt, valid, W)
    assert losses.best_mode(cost).tolist() == [2, 2]
    assert cost[0, 2].item() == pytest.approx(0.0, abs=1e-6)


def test_matching_cost_and_regression_by_hand():
    gt = straight(1)
    valid = torch.ones(1, T, dtype=torch.bool)
    pred = gt + torch.tensor([0.5, 0.0])
    # smooth-L1 (beta 1) of 0.5 is 0.5 * 0.5^2 = 0.125; the L2 error is 0.5 at every anchor
    cost = losses.matching_cost(pred[:, None], gt, valid, W)
    assert cost.item() == pytest.approx(0.125 + W.lambda_e * 0.5)
    assert losses.trajectory_regression(pred, gt, valid, W).item() == pytest.approx(0.125 + 0.5)
    pred = gt + torch.tensor([0.0, 2.0])     # smooth-L1 of 2 is 2 - 0.5 = 1.5
    assert losses.trajectory_regression(pred, gt, valid, W).item() == pytest.approx(1.5 + 2.0)


def test_mean_top():
    v = torch.arange(1.0, 9.0)
    assert losses.mean_top(v, torch.ones(8, dtype=torch.bool), 0.25).item() == pytest.approx(7.5)
    mask = v < 5                      # values 1..4, the top quarter is one value
    assert losses.mean_top(v, mask, 0.25).item() == pytest.approx(4.0)


def test_regularizer_terms_by_hand():
    gt = straight(1)
    valid = torch.ones(1, T, dtype=torch.bool)
    assert losses.smoothness_term(gt, valid).item() == pytest.approx(0.0, abs=1e-7)
    assert losses.progress_term(gt, gt, valid, W).item() == pytest.approx(0.0, abs=1e-7)
    # twice the speed: every step 1 m too long (SL1 0.5), the distance after tau steps tau m too long
    fast = straight(1, 2.0)
    cum = sum((tau - 0.5) for tau in range(1, T + 1)) / T
    assert losses.progress_term(fast, gt, valid, W).item() == pytest.approx(0.5 + 0.5 * cum)
    same = gt[:, None].expand(1, 2, T, 2)
    assert losses.diversity_term(same, 5, W.div_margin).item() == pytest.approx(W.div_margin)
    apart = torch.stack([gt, gt + torch.tensor([0.0, 5.0])], 1)
    assert losses.diversity_term(apart, 5, W.div_margin).item() == 0.0


# --------------------------------------------------------------------------- safety
def _agent_at(traj, dx=0.5, dy=0.0, length=EGO_LENGTH, width=EGO_WIDTH):
    """One agent per step at the footprint centre of a +x trajectory, shifted by (dx - 0.5, dy)."""
    B = traj.shape[0]
    box = torch.stack([traj[..., 0] + dx, traj[..., 1] + dy, torch.full((B, T), length),
                       torch.full((B, T), width), torch.zeros(B, T)], -1)
    return box[:, :, None], torch.ones(B, T, 1, dtype=torch.bool)


def test_collision_risk_deep_far_and_differentiable():
    traj = straight(1)
    agents, av = _agent_at(traj)
    deep = losses.collision_risk(traj, agents, av, W.col_sharpness)
    assert deep.min().item() > 0.99       # sigmoid(4 * 1.85)
    agents, av = _agent_at(traj, dy=30.0)
    assert losses.collision_risk(traj, agents, av, W.col_sharpness).max().item() < 1e-6
    # lateral offset 1.7 m: overlap 1.85 - 1.7 = 0.15 m
    traj = traj.clone().requires_grad_(True)
    agents, av = _agent_at(traj.detach(), dy=1.7)
    risk = losses.collision_risk(traj, agents, av, W.col_sharpness)
    assert risk[0, 3].item() == pytest.approx(1 / (1 + math.exp(-W.col_sharpness * 0.15)), rel=1e-4)
    risk[0, 3].backward()
    assert traj.grad[0, 3, 1].item() > 0   # moving towards the agent (+y) raises the risk


def test_collision_part_by_hand():
    gt = straight(1)
    pred = gt + torch.tensor([0.0, 10.0])          # the agents sit on the prediction only
    agents, av = _agent_at(pred)
    outputs = {"traj": pred}
    batch = {"traj": gt, "traj_valid": torch.ones(1, T, dtype=torch.bool), "agents": agents,
             "agents_valid": av, "drivable": torch.ones(1, 1, 16, 16)}
    parts = losses.safety_loss(outputs, batch, W, GRID)
    r = 1 / (1 + math.exp(-W.col_sharpness * EGO_WIDTH))
    # c = (r - 0) + lambda_abs r; one sample: mean and MeanTop are both c
    assert parts["safe_col"].item() == pytest.approx(W.col * r * (1 + W.col_abs), rel=1e-4)
    assert parts["safe_road"].item() == pytest.approx(0.0, abs=1e-7)


def test_road_cost_on_and_off_map():
    traj = straight(2)
    ones = torch.ones(2, 1, 16, 16)
    assert losses.road_cost(traj, ones, W.footprint_lateral, GRID).abs().max().item() < 1e-6
    off = traj + torch.tensor([200.0, 0.0])
    assert torch.allclose(losses.road_cost(off, ones, W.footprint_lateral, GRID), torch.ones(2, T, 3))
    # the three points sit at -0.925, 0, +0.925 m perpendicular to the heading
    pts = losses.footprint_points(torch.tensor([[[0.0, 1.0], [0.0, 2.0]]]), W.footprint_lateral)
    assert torch.allclose(pts[0, 1, :, 0], torch.tensor([0.925, 0.0, -0.925]), atol=1e-6)


# --------------------------------------------------------------------------- occupancy
@pytest.mark.parametrize("k", [1, 7, 12_500, 49_999, 50_000])
def test_kth_largest_index_on_a_permutation_with_ties_and_a_misleading_subsample(k):
    n = 50_000  # large enough for the bracketed search (>= 256 subsampled values)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(k)).float()
    assert perm[kth_largest_index(perm, k)].item() == n - k            # values 0 .. n-1
    ties = torch.div(perm, 1000, rounding_mode="floor")                   # 50 values, 1000 copies each
    assert ties[kth_largest_index(ties, k)].item() == (n - k) // 1000
    skewed = perm.clone()
    skewed[::131] += n                   # every sampled entry is larger than all others: bracket fails
    expected = skewed.sort(descending=True).values[k - 1]
    assert skewed[kth_largest_index(skewed, k)] == expected


def test_hbce_hard_mean_gradient_is_one_over_k_on_the_hardest_cells():
    values = torch.randperm(40_000, generator=torch.Generator().manual_seed(0)).float().requires_grad_()
    k = 10_000                                               # a quarter of the cells
    hard = losses._hard_mean(values, 0.25)
    assert hard.item() == pytest.approx((40_000 - 1 + 30_000) / 2)     # mean of 30,000 .. 39,999
    hard.backward()
    top = values.detach() >= 30_000
    assert torch.all(values.grad[top] == 1.0 / k) and torch.all(values.grad[~top] == 0)


def test_hbce_and_tversky_near_zero_for_a_perfect_prediction():
    target = (torch.rand(2, 4, 8, 8, generator=torch.Generator().manual_seed(1)) > 0.7).float()
    mask = torch.ones_like(target, dtype=torch.bool)
    assert losses.hbce(target, target, mask).item() < 1e-4
    assert losses.tversky(target, target, mask).item() < 1e-4
    assert losses.occupancy_criterion(target, target, mask, W).item() < 1e-4


def test_hbce_and_tversky_by_hand():
    target = torch.tensor([1.0] * 4 + [0.0] * 12)
    mask = torch.ones(16, dtype=torch.bool)
    # at p = 0.5 the four positives cost 2 log 2 (weight 2) and are the hardest ceil(0.25 * 16) = 4
    assert (losses.hbce(torch.full((16,), 0.5), target, mask, 0.25, 2.0).item()
            == pytest.approx(2 * math.log(2), rel=1e-5))
    pred = target.clone()
    pred[4] = 0.9                     # one confident false positive among 12 negatives
    # the hardest 4 cells: -log(0.1) and three ~0
    assert losses.hbce(pred, target, mask, 0.25, 2.0).item() == pytest.approx(math.log(10) / 4, rel=1e-4)
    p = torch.tensor([1.0, 1.0, 0.0, 0.0])
    t = torch.tensor([1.0, 0.0, 1.0, 0.0])
    value = losses.tversky(p, t, torch.ones(4, dtype=torch.bool), 0.3, 0.7).item()
    assert value == pytest.approx(0.5, rel=1e-5)


# --------------------------------------------------------------------------- flow
def test_motion_target_formula():
    mag = torch.tensor([0.0, 0.1, 0.35, 0.6, 2.0])
    v = torch.stack([mag * 0.6, mag * 0.8], 0)[None, None, :, :, None]   # (1, 1, 2, 5, 1)
    m = losses.motion_target(v, 0.1, 0.5)[0, 0, :, 0]
    assert torch.allclose(m, torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]), atol=1e-6)


def test_flow_loss_by_hand():
    B, X, Y = 1, 4, 4
    gt = torch.zeros(B, T, 2, X, Y)
    gt[:, :, 0, :2] = 1.0
    fv = torch.zeros(B, T, X, Y, dtype=torch.bool)
    fv[:, :, :2] = True
    pred = gt.clone()
    pred[:, :, 1, 2:] = 1.0             # 1 m of spurious flow on every background cell
    z = torch.where(fv, torch.tensor(30.0), torch.tensor(-30.0))
    outputs = {"flow": pred, "motion_logits": z}
    batch = {"flow": gt, "flow_valid": fv, "world_valid": torch.ones(B, T, dtype=torch.bool)}
    p = losses.flow_loss(outputs, batch, W)
    assert p["flow_reg"].item() == pytest.approx(0.0, abs=1e-6)
    assert p["flow_motion"].item() == pytest.approx(0.0, abs=1e-6)   # m* = 1 at 1 m, z = 30
    assert p["flow_bg"].item() == pytest.approx(W.bg * 1.0, rel=1e-4)


def test_flow_and_occupancy_losses_touch_only_their_outputs():
    outputs, batch = random_case()
    for k in ("occ", "occ_direct", "occ_present", "flow", "motion_logits"):
        outputs[k].requires_grad_(True)
    losses.flow_loss(outputs, batch, W)["flow"].backward()
    for k in ("occ", "occ_direct", "occ_present"):
        assert outputs[k].grad is None, k
    assert outputs["flow"].grad.abs().sum() > 0 and outputs["motion_logits"].grad.abs().sum() > 0
    outputs, batch = random_case()
    for k in ("occ", "occ_direct", "occ_present", "flow", "motion_logits"):
        outputs[k].requires_grad_(True)
    losses.occupancy_loss(outputs, batch, W)["occ"].backward()
    assert outputs["flow"].grad is None and outputs["motion_logits"].grad is None
    assert all(outputs[k].grad.abs().sum() > 0 for k in ("occ", "occ_direct", "occ_present"))


# --------------------------------------------------------------------------- target contract
LOSS_TARGETS = ("traj", "traj_valid", "occ", "occ_present", "world_valid", "flow", "flow_valid", "agents",
                "agents_valid", "drivable")


def _names(key: str) -> str:
    return re.escape(f"batch[{key!r}]")


@pytest.mark.parametrize("key", LOSS_TARGETS)
def test_missing_target_names_the_key(key):
    outputs, batch = random_case()
    del batch[key]
    with pytest.raises(ValueError, match=re.escape(f"missing key(s) [{key!r}] of the target contract")):
        losses.total_loss(outputs, batch, W, GRID)


@pytest.mark.parametrize("key, damage", [
    ("traj", lambda x: x[..., :1]),                 # one coordinate
    ("occ", lambda x: x[:, :, :8]),
    ("occ_present", lambda x: x[:, None]),
    ("flow", lambda x: x[:, :, :1]),
    ("flow_valid", lambda x: x[:, :5]),
    ("agents", lambda x: x[..., :4]),
    ("agents_valid", lambda x: x[:, :, :2]),        # N disagrees with agents
    ("drivable", lambda x: x[:, 0]),
])
def test_target_of_the_wrong_shape_names_the_key(key, damage):
    outputs, batch = random_case()
    batch[key] = damage(batch[key])
    with pytest.raises(ValueError, match=_names(key) + " must have shape"):
        losses.total_loss(outputs, batch, W, GRID)


@pytest.mark.parametrize("key, dtype", [("traj", torch.long), ("traj_valid", torch.float32),
                                        ("occ", torch.bool), ("world_valid", torch.float32),
                                        ("flow_valid", torch.uint8), ("agents_valid", torch.float32)])
def test_target_of_the_wrong_dtype_names_the_key(key, dtype):
    outputs, batch = random_case()
    batch[key] = batch[key].to(dtype)
    with pytest.raises(ValueError, match=_names(key) + " must be a (float|bool) tensor"):
        losses.total_loss(outputs, batch, W, GRID)


@pytest.mark.parametrize("key, value", [("traj", float("nan")), ("occ", float("nan")),
                                        ("occ_present", float("inf")), ("flow", float("nan")),
                                        ("agents", float("nan")), ("drivable", -float("inf"))])
def test_non_finite_target_names_the_key(key, value):
    outputs, batch = random_case()
    bad = batch[key].clone()
    bad.view(-1)[bad.numel() // 2] = value
    batch[key] = bad
    with pytest.raises(ValueError, match=_names(key) + " contains non-finite values"):
        losses.total_loss(outputs, batch, W, GRID)
