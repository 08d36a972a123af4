# %% [markdown]
# # 08 · World-aware refinement and gradient routing
#
# **What this notebook teaches.** How the predicted future flows back into the plan, and how the
# gradients between the tasks are kept in check (paper Sec. 3.5.1-2, Eq. 36 (`eq:trajectory_correction`),
# Eq. 37 (`eq:trajectory_refinement`), Eq. 38 (`eq:gradient_routing`)):
#
# 1. the bounded, horizon-shaped correction that turns the preliminary plan into the refined plan;
# 2. how much the predicted world moves it: the same refiner, fed the world tokens of another predicted
#    world, and how far its correction changes (with a widget that edits the preliminary plan);
# 3. the gradient-routing operator $\mathcal{G}_\alpha$: the forward value is unchanged and the gradient
#    is scaled by exactly $\alpha$, on a toy tensor and on the model's three routed connections;
# 4. on the running example, how far the refined plan keeps from a car only the RSU sees.
#
# **Prerequisites.** Notebooks 05 (the preliminary plan and planning tokens), 06 and 07 (the world
# model and its world tokens $\mathbf{W}$).
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and our CPU-trained lite model, not from the paper's real
# > V2X-Seq-SPD data.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from v2xwam_lite import V2XWAM, ModelConfig, viz
from v2xwam_lite.contract import COMMANDS
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.losses import planning_loss, safety_loss, world_loss
from v2xwam_lite.metrics import l2_error
from v2xwam_lite.model.planner import action_sequence
from v2xwam_lite.model.refine import route_gradient
from v2xwam_lite import reference
from v2xwam_lite.notebooks import (batch_of, clearance, load_default_model, open_dataset, running_example_run,
                                   samples_by_command, show_code)
from v2xwam_lite.widgets import refinement_bound, refinement_explorer, refinement_figure, world_under_plan

# %% [markdown]
# ## 1. Three samples, their preliminary and refined plans
#
# One sample per route command, left, follow and right (as in notebook 05). We keep the planner's
# output (`model.planner`), which holds the selected planning tokens $\mathbf{q}_{k^*,\tau}$ the forward
# pass does not return, and the scene features, to run the world model and the refiner ourselves.

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
picks = samples_by_command(cfg, commands=(1, 0, 2))
names = [COMMANDS[c] for c in picks]
batch = batch_of([s for _, _, s in picks.values()])
with torch.no_grad():
    out = model(batch)
    scene = model.scene(batch)
    plan = model.planner(scene["Z"], batch["ego_state"][:, :2])
assert torch.allclose(plan["traj_prelim"], out["traj_prelim"], atol=1e-5)
for name, (split, index, _) in zip(names, picks.values()):
    print(f"{name:8s}: {split} sample {index}")

# %% [markdown]
# ## 2. The bounded correction (Eq. 36 `eq:trajectory_correction`, Eq. 37 `eq:trajectory_refinement`)
#
# $$\Delta\hat{\mathbf{p}}_\tau = \mathbf{s}_{ref}\, h_\tau^{\gamma_r} \odot
# \tanh\big(f_{ref}([\mathbf{q}_{k^*,\tau}; \mathbf{w}_\tau])\big), \qquad
# \hat{\mathbf{p}}_\tau = \mathrm{clip}\big(\hat{\mathbf{p}}^{(0)}_\tau + \Delta\hat{\mathbf{p}}_\tau,
# -\mathbf{s}_p, \mathbf{s}_p\big), \qquad h_\tau = \tau / T$$
#
# Each step pairs the selected planning token with the world token of the same step. The correction is
# at most $\mathbf{s}_{ref} h_\tau^{\gamma_r}$ per axis ($\mathbf{s}_{ref}$ = (2, 2) m and $\gamma_r$ = 1.5
# in our configs; the paper does not give them): a few centimetres after 0.5 s, up to 2 m at 5 s. A
# refinement, not a new manoeuvre. The actions are then recomputed from the refined waypoints.

# %%
with torch.no_grad():
    delta = model.refiner.correction(plan["q_selected"], out["world_tokens"])  # (B, T, 2)
bound = refinement_bound(model.refiner, cfg.horizon)  # (T, 2)
s_p = torch.tensor(cfg.s_plan)
assert torch.allclose(delta, out["traj_delta"], atol=1e-5)
assert bool((delta.abs() <= bound + 1e-6).all())
assert torch.allclose(out["traj"], torch.maximum(torch.minimum(out["traj_prelim"] + delta, s_p), -s_p), atol=1e-5)
assert torch.allclose(out["actions"], action_sequence(out["traj"]), atol=1e-5)
print("bound at 0.5 s, 1 s, 3 s, 5 s (m):", " ".join(f"{bound[t, 0]:.3f}" for t in (0, 1, 5, 9)))
for b, name in enumerate(names):
    pre, ref = (l2_error(out[k][b:b + 1], batch["traj"][b:b + 1]) for k in ("traj_prelim", "traj"))
    print(f"{name:8s}: largest |delta| {delta[b].abs().max():.3f} m, at 5 s ({delta[b, -1, 0]:+.3f}, "
          f"{delta[b, -1, 1]:+.3f}) m; L2 at 3 s: preliminary {pre['3s']:.2f} m, refined {ref['3s']:.2f} m")

# %% [markdown]
# What the trained refiner does, on these three samples and over the whole validation split:

# %%
val = open_dataset("val", cfg)
pre_all, ref_all, gt_all = [], [], []
with torch.no_grad():
    for start in range(0, len(val), 8):
        part = batch_of([val[i] for i in range(start, min(start + 8, len(val)))])
        part_out = model(part)
        pre_all.append(part_out["traj_prelim"])
        ref_all.append(part_out["traj"])
        gt_all.append(part["traj"])
gt_all = torch.cat(gt_all)
pre_l2, ref_l2 = (l2_error(torch.cat(t), gt_all) for t in (pre_all, ref_all))
better = sum(float(l2_error(out["traj"][b:b + 1], batch["traj"][b:b + 1])["3s"])
             < float(l2_error(out["traj_prelim"][b:b + 1], batch["traj"][b:b + 1])["3s"]) for b in range(3))
print(f"* the refinement lowers the L2 at 3 s on {better} of the 3 samples above")
print(f"* over the {len(val)} validation samples: avg L2 {pre_l2['avg']:.3f} m preliminary, {ref_l2['avg']:.3f} m "
      f"refined: the trained refiner makes the plan {'better' if ref_l2['avg'] < pre_l2['avg'] else 'worse'} "
      "on average")

# %% [markdown]
# Top: the preliminary (orange) and refined (red) plans over the occupancy predicted at 3 s under the
# preliminary plan, with the true path in green. Bottom: the correction per axis against its bound.

# %%
fig, ax = plt.subplots(2, 3, figsize=(14, 8))
step = cfg.report_steps[-1]
for b, name in enumerate(names):
    viz.refinement_panel(ax[0, b], out["traj_prelim"][b], out["traj"][b], grid, occ=out["occ"][b, step - 1],
                         gt=batch["traj"][b], title=name)
    viz.correction_profile(ax[1, b], delta[b], bound, cfg.step_dt)
fig.tight_layout()
plt.show()
print("what to see: the correction (bottom) stays inside its bound; its largest size per sample: "
      + ", ".join(f"{float(delta[b].norm(dim=-1).max()):.2f} m ({name})" for b, name in enumerate(names)))

# %% [markdown]
# ## 3. How much the predicted world moves it
#
# The correction is a function of the world tokens. Feed the refiner the tokens of another predicted
# world, keeping the preliminary plan and the planning tokens, and measure how far the correction
# changes:
#
# * **RSU message muted in the world branch** (`mute_world_message=True`, the paper's Sec. 4.5.2
#   analysis): the planner still sees the message, so $\hat{\mathbf{P}}^{(0)}$ is unchanged, but the world
#   model predicts without it;
# * **a world in which the ego stands still**: the world model run under a zero plan.
#
# With world-action coupling switched off (`coupling=False`, same weights), there is no refinement at
# all: $\hat{\mathbf{P}} = \hat{\mathbf{P}}^{(0)}$.

# %%
with torch.no_grad():
    muted = model(batch, mute_world_message=True)
    still_tokens = world_under_plan(model, scene, torch.zeros_like(plan["traj_prelim"]))["world_tokens"]
    delta_still = model.refiner.correction(plan["q_selected"], still_tokens)  # (B, T, 2)
assert torch.allclose(muted["traj_prelim"], out["traj_prelim"], atol=1e-5)
for b, name in enumerate(names):
    dm = (muted["traj_delta"][b] - delta[b]).abs().max()
    ds = (delta_still[b] - delta[b]).abs().max()
    print(f"{name:8s}: correction changes by up to {dm:.3f} m with the message muted, {ds:.3f} m in the "
          f"standing-still world")
uncoupled = V2XWAM(cfg.replace(coupling=False)).eval()
uncoupled.load_state_dict(model.state_dict())
with torch.no_grad():
    plain = uncoupled(batch)
assert torch.equal(plain["traj"], plain["traj_prelim"])
largest_muted = float((muted["traj_delta"] - delta).abs().max())
largest_still = float((delta_still - delta).abs().max())
largest_delta = float(delta.abs().max())
assert largest_muted > 0 and largest_still > 0  # another world gives another correction, however slightly
print(f"the correction itself reaches {largest_delta:.3f} m; another world changes it by at most "
      f"{max(largest_muted, largest_still):.3f} m ({100 * max(largest_muted, largest_still) / largest_delta:.0f} %)")
print(f"with the message muted the correction changes by at most {largest_muted:.3f} m"
      + (": the trained refiner barely reads the roadside part of the predicted world, and in the figure "
         "below the two refined plans lie on top of each other" if largest_muted < 0.1 else ""))

# %% [markdown]
# The refined plans with the full world (red) and with the world predicted without the RSU message
# (purple, dashed), over the full world's occupancy at 3 s.

# %%
fig, ax = plt.subplots(1, 3, figsize=(14, 4.8))
for b, name in enumerate(names):
    viz.refinement_panel(ax[b], out["traj_prelim"][b], out["traj"][b], grid, occ=out["occ"][b, step - 1],
                         alt=muted["traj"][b], alt_label="refined, message muted", title=name)
fig.tight_layout()
plt.show()
apart = (out["traj"] - muted["traj"]).norm(dim=-1).amax(dim=-1)
print("what to see: where the purple dashed plan leaves the red one; they differ by at most "
      + ", ".join(f"{float(d):.2f} m ({name})" for d, name in zip(apart, names)))

# %% [markdown]
# **Widget.** Edit the preliminary plan of the left-turn sample (speed scale, lateral offset): the world
# model predicts the world under the edited plan and the refiner answers with its correction. The
# static figures show the speed-scale control at two values: the plan as planned (1.0) and driven at
# half speed (0.5).

# %%
one_scene = {k: scene[k][:1] for k in ("Z", "F_w", "F_h")}
one_plan = {k: plan[k][:1] for k in ("traj_prelim", "q_selected")}
fig_planned, as_planned = refinement_figure(model, one_scene, one_plan, grid, step=step, dt=cfg.step_dt)
display(fig_planned)
fig, stats = refinement_figure(model, one_scene, one_plan, grid, speed_scale=0.5, step=step, dt=cfg.step_dt)
display(fig)
print(f"what to see: at half speed the largest correction is {stats['max_correction']:.3f} m, at "
      f"{stats['max_step'] * cfg.step_dt:g} s; for the plan as planned it is {as_planned['max_correction']:.3f} m "
      f"(at {as_planned['max_step'] * cfg.step_dt:g} s)")
turn = float(np.hypot(stats["final"][0] - as_planned["final"][0], stats["final"][1] - as_planned["final"][1]))
print(f"response (speed scale 1.0 -> 0.5): the correction at 5 s goes from ({as_planned['final'][0]:+.3f}, "
      f"{as_planned['final'][1]:+.3f}) m to ({stats['final'][0]:+.3f}, {stats['final'][1]:+.3f}) m, a change of "
      f"{turn:.3f} m" + (": halving the plan's speed barely changes what the refiner adds"
                          if turn < 0.1 * as_planned["max_correction"] else ""))

# %%
# NBVAL_IGNORE_OUTPUT
refinement_explorer(model, one_scene, one_plan, grid, step=step, dt=cfg.step_dt)

# %% [markdown]
# ### The running example: does refinement keep the ego clear of the hidden car?
#
# The running example (notebook 01): a left turn whose logged path meets a car only the roadside unit
# sees. Below: the distance (centre to centre) of the preliminary and the refined plan to the car at
# each future step, with the message and with it dropped, and how the refiner changed it. With the
# message dropped, the planner and the world model both lose the car.

# %%
run = running_example_run(model, open_dataset("val", cfg))
ex = run["example"]
rows = {"preliminary": run["out"]["traj_prelim"], "refined": run["out"]["traj"],
        "refined, message dropped": run["out_dropped"]["traj"], "logged path": run["sample"]["traj"]}
print("step (s):                 ", " ".join(f"{(t + 1) * cfg.step_dt:5g}" for t in range(cfg.horizon)))
for name, traj in rows.items():
    print(f"{name:26s}", " ".join(f"{v:5.1f}" for v in clearance(traj, ex)))
moved = float((run["out"]["traj"] - run["out"]["traj_prelim"]).norm(dim=-1).max())
gain = np.nanmin(clearance(rows["refined"], ex)) - np.nanmin(clearance(rows["preliminary"], ex))
print(f"-> the refiner moves the plan by {moved:.2f} m at most, and changes its closest distance to the car by "
      f"{gain:+.2f} m ({'away from' if gain > 0 else 'towards'} it)")
closest = {name: float(np.nanmin(clearance(traj, ex))) for name, traj in rows.items()}
message_gain = closest["refined"] - closest["refined, message dropped"]
print(f"-> with the message the refined plan keeps {closest['refined']:.1f} m from the car at closest, with it "
      f"dropped {closest['refined, message dropped']:.1f} m: the message "
      + (f"keeps the plan {message_gain:.1f} m farther away" if message_gain > 0 else
         f"does not keep the plan farther away; without it the plan passes {-message_gain:.1f} m farther off")
      + f" (the logged path: {closest['logged path']:.1f} m)")
assert torch.allclose(run["out"]["traj"], (run["out"]["traj_prelim"] + run["out"]["traj_delta"]).clamp(-100, 100), atol=1e-5)

# %% [markdown]
# ## 4. Gradient routing (Eq. 38 `eq:gradient_routing`)
#
# $$\mathcal{G}_\alpha(\mathbf{x}) = \mathrm{sg}(\mathbf{x}) + \alpha\,[\mathbf{x} - \mathrm{sg}(\mathbf{x})]$$
#
# Forward, $\mathbf{x} - \mathrm{sg}(\mathbf{x})$ is exactly zero, so $\mathcal{G}_\alpha(\mathbf{x}) = \mathbf{x}$
# bit for bit; backward, only the second term has a gradient, $\alpha$ times the incoming one. The model
# uses three coefficients (Sec. 4.1.2): scene to planner 0.03 (on $\mathbf{Z}$ entering the planner),
# action to world 0.05 (on $\hat{\mathbf{P}}^{(0)}, \hat{\mathbf{A}}$ entering the world model), world to
# action 0.05 (on $\mathbf{W}$ entering the refiner). Inference is untouched; only how strongly each task's
# loss pushes on the other's inputs changes.

# %%
alphas = {"scene -> planner": cfg.alpha_scene_plan, "action -> world": cfg.alpha_action_world,
          "world -> action": cfg.alpha_world_action}
paper = ModelConfig.paper()
assert tuple(alphas.values()) == (0.03, 0.05, 0.05)
assert (paper.alpha_scene_plan, paper.alpha_action_world, paper.alpha_world_action) == (0.03, 0.05, 0.05)
x = torch.linspace(-2.0, 2.0, 9, requires_grad=True)
upstream = torch.arange(1.0, 10.0)  # an arbitrary incoming gradient
for name, alpha in alphas.items():
    y = route_gradient(x, alpha)
    (g,) = torch.autograd.grad(y, x, grad_outputs=upstream)
    assert torch.equal(y, x)  # the forward value is exactly x
    assert torch.equal(g, alpha * upstream)  # the gradient is exactly alpha times the incoming one
    print(f"{name:16s}: alpha = {alpha:.2f}; forward unchanged, gradient = {alpha:.2f} x incoming")

# %%
print(show_code(reference.route_gradient))
for alpha in alphas.values():
    ours = reference.route_gradient(x, alpha)
    (g_ours,) = torch.autograd.grad(ours, x, grad_outputs=upstream)
    assert torch.equal(ours, route_gradient(x, alpha)) and torch.equal(g_ours, alpha * upstream)

# %% [markdown]
# The same inside the model. For each routed connection we make the tensor that crosses it a leaf,
# pass it through $\mathcal{G}_\alpha$ into the downstream module, backpropagate that module's loss, and
# compare with $\alpha = 1$: the gradient reaching the leaf is $\alpha$ times smaller, the loss itself is
# the same.

# %%
def routed_gradient(alpha, leaf, downstream):
    """Gradient at ``leaf`` of ``downstream(G_alpha(leaf))``, and that loss value."""
    leaf = leaf.detach().requires_grad_()
    loss = downstream(route_gradient(leaf, alpha))
    (g,) = torch.autograd.grad(loss, leaf)
    return g, float(loss.detach())


def planner_loss(Z):
    """scene -> planner: the planning loss of the plan made from the latents Z."""
    p = model.planner(Z, batch["ego_state"][:, :2])
    return planning_loss({**p, "traj": p["traj_prelim"]}, batch)["plan"]


def world_model_loss(P):
    """action -> world: the world loss of the future predicted under the plan P and its actions."""
    w = model.world(scene["F_w"], scene["F_h"], scene["Z"].mean(dim=1), P, action_sequence(P))
    return world_loss(w, batch)["world"]


def refined_plan_loss(W):
    """world -> action: planning and safety losses of the plan refined with the world tokens W."""
    r = model.refiner(out["traj_prelim"], plan["q_selected"], W)
    return planning_loss({**out, "traj": r["traj"]}, batch)["plan"] + safety_loss(r, batch, grid=grid)["safe"]


downstream = {"scene -> planner": (scene["Z"], planner_loss),
              "action -> world": (out["traj_prelim"], world_model_loss),
              "world -> action": (out["world_tokens"], refined_plan_loss)}
norms = {}
for name, (leaf, f) in downstream.items():
    g_routed, loss_routed = routed_gradient(alphas[name], leaf, f)
    g_full, loss_full = routed_gradient(1.0, leaf, f)
    assert loss_routed == loss_full
    assert torch.allclose(g_routed, alphas[name] * g_full, rtol=1e-5, atol=1e-12)
    norms[name] = (float(g_full.norm()), float(g_routed.norm()))
    print(f"{name:16s}: loss {loss_full:.3f}; |grad| without routing {norms[name][0]:.2e}, "
          f"with G_alpha {norms[name][1]:.2e} (ratio {norms[name][1] / max(norms[name][0], 1e-30):.3f})")
model.zero_grad(set_to_none=True)

# %%
fig, ax = plt.subplots(figsize=(6, 3.2))
pos = torch.arange(len(norms), dtype=torch.float32)
ax.bar(pos - 0.2, [n[0] for n in norms.values()], width=0.4, label="alpha = 1")
ax.bar(pos + 0.2, [n[1] for n in norms.values()], width=0.4, label="alpha of the paper")
ax.set_xticks(pos, list(norms), fontsize=8)
ax.set_yscale("log")
ax.set_ylabel("|gradient at the connection|")
ax.legend(fontsize=7)
plt.show()
print("what to see: within each pair the right bar is the left one times that connection's alpha (the ratios "
      "printed above), a constant step on the log scale")

# %% [markdown]
# ## Takeaways
#
# * The refiner adds a bounded, horizon-shaped correction to the preliminary plan (Eq. 36-37), computed
#   from the planning tokens and the world tokens.
# * Gradient routing (Eq. 38) leaves every forward value unchanged and scales the gradient crossing a task
#   boundary by exactly $\alpha$ (0.03 or 0.05).
#
# What this trained refiner does, from the measurements above:

# %%
print(f"* another predicted world (message muted, ego standing still) changes the correction by at most "
      f"{max(largest_muted, largest_still):.3f} m, against corrections of up to {largest_delta:.3f} m: the trained "
      f"refiner {'barely reads' if max(largest_muted, largest_still) < 0.1 else 'reads'} the predicted world")
print(f"* over the {len(val)} validation samples the refinement makes the average L2 "
      f"{'lower' if ref_l2['avg'] < pre_l2['avg'] else 'higher'} ({pre_l2['avg']:.3f} m -> {ref_l2['avg']:.3f} m)")
print(f"* on the running example the refiner moves the plan {gain:+.2f} m {'away from' if gain > 0 else 'towards'} "
      f"the hidden car, but not because of the message: without it the refined plan passes "
      f"{closest['refined, message dropped']:.1f} m off, with it {closest['refined']:.1f} m"
      if message_gain <= 0 else
      f"* on the running example the message keeps the refined plan {message_gain:.1f} m farther from the car")
#
# ## What we checked
#
# * The correction is $\mathbf{s}_{ref} h_\tau^{\gamma_r} \tanh(f_{ref}(\cdot))$, within its bound; the refined
#   plan is the clipped sum and its actions are recomputed from it; the forward pass returns exactly these.
# * The correction depends on the predicted world: other world tokens (message muted, ego standing still)
#   give another correction; without world-action coupling the refined plan is the preliminary one.
# * $\mathcal{G}_\alpha$ leaves values bit-identical and multiplies gradients by exactly $\alpha$; in the
#   model, the gradient crossing each of the three connections is $\alpha$ = 0.03, 0.05, 0.05 times the
#   unrouted one while the loss is unchanged.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/08_refinement_routing.md`](solutions/08_refinement_routing.md).
#
# 1. With the widget, find an edit of the preliminary plan that the refiner corrects most. Does the
#    correction point back toward the planner's plan?
# 2. Replace the world tokens by zeros in `model.refiner.correction`: how much of the correction is left?
# 3. Why does the scene-to-planner connection get the smallest coefficient? Compare the three unrouted
#    gradient norms above.
