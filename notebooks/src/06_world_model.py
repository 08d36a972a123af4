# %% [markdown]
# # 06 · The action-conditioned world model
#
# **What this notebook teaches.** How V2X-WAM predicts the future *given the action it is about to
# take* (paper Sec. 3.4, Eq. 22 (`eq:world_base`) to Eq. 31 (`eq:flow_ste`)):
#
# 1. the common world state $\mathbf{U}$ built from the scene features;
# 2. the action embedding of the preliminary plan and the FiLM modulation it drives;
# 3. the same scene under different prospective actions, and how much the predicted future changes
#    (with a widget);
# 4. the joint occupancy-flow decoding with its stop-gradient;
# 5. the motion confidence and the adaptive dead-zone that shrink the flow where the model is unsure
#    anything moves, and how much flow the trained model keeps (with a widget);
# 6. the running example's hidden car in the imagined future, with and without the message.
#
# **Prerequisites.** Notebook 01 (the forward pass) and notebook 05 (the preliminary plan
# $\hat{\mathbf{P}}^{(0)}$ and its actions $\hat{\mathbf{A}}$). Flow-guided transport is notebook 07.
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
import torch.nn.functional as F
from IPython.display import display

from v2xwam_lite import V2XWAM, viz
from v2xwam_lite.config import OCC_THRESHOLD
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.model.planner import action_sequence
from v2xwam_lite.model.world import adaptive_deadzone, flow_shrinkage, flow_ste
from v2xwam_lite import reference
from v2xwam_lite.losses import LossWeights
from v2xwam_lite.notebooks import (actor_probability, example_cells, load_default_model, open_dataset,
                                   running_example_run, show_code)
from v2xwam_lite.widgets import (action_world_explorer, action_world_figure, deadzone_explorer, deadzone_figure,
                                 edit_plan, occupancy_change, world_features, world_under_plan)

# %% [markdown]
# ## 1. One sample and the features the world model reads
#
# We take the running example of notebook 01: a left turn whose logged path meets a car that only the
# roadside unit sees, so that an edit of the ego's action is an edit of how it meets that car. The
# world model $f_{world}$ does not read the scene latents $\mathbf{Z}$ alone: it reads the
# geometry-oriented feature $\mathbf{F}^w$ (64 x 64), the high-resolution feature $\mathbf{F}^h$
# (128 x 128), the pooled latent $\bar{\mathbf{z}}$, and the plan with its actions. `model.scene(batch)`
# returns the scene features; `world_under_plan(model, scene, traj)` feeds $f_{world}$ exactly as the
# forward pass does, but for any plan we choose.

# %%
model, cfg = load_default_model()
world = model.world
grid = BEVGrid(cfg.grid)
run = running_example_run(model, open_dataset("val", cfg))
ex, sample, batch = run["example"], run["sample"], run["batch"]
with torch.no_grad():
    out = model(batch)
    scene = model.scene(batch)
traj = out["traj_prelim"]  # (1, T, 2) the planner's P^(0)
z_bar = scene["Z"].mean(dim=1)  # (1, d)
car_cells = np.any([example_cells(ex, grid, t) for t in range(cfg.horizon + 1)], axis=0)  # the car, now to 5 s
print(f"val sample {ex['index']} (the running example): P(0) at 5 s ({traj[0, -1, 0]:.1f}, {traj[0, -1, 1]:.1f}) m, "
      f"true position ({sample['traj'][-1, 0]:.1f}, {sample['traj'][-1, 1]:.1f}) m; the roadside-only {ex['type']} "
      f"comes within {ex['distance']:.1f} m of the logged path at {ex['step'] * cfg.step_dt:g} s")
print(f"F_w {tuple(scene['F_w'].shape)}, F_h {tuple(scene['F_h'].shape)}, z_bar {tuple(z_bar.shape)}")
with torch.no_grad():
    again = world_under_plan(model, scene, traj)
assert all(torch.allclose(again[k], out[k], atol=1e-5) for k in ("occ", "flow", "world_tokens"))

# %% [markdown]
# ## 2. The common world state (Eq. 22 `eq:world_base`)
#
# $$\mathbf{U} = f_{ms}(\mathbf{F}^w) + \alpha_z f_z(\bar{\mathbf{z}}), \qquad \alpha_z = \sigma(\eta_z)$$
#
# A multi-scale core enlarges the receptive field of $\mathbf{F}^w$; the pooled latent is projected to the
# world channels and broadcast over the plane, so the second term is the same at every cell.

# %%
with torch.no_grad():
    U = world.world_base(scene["F_w"], z_bar)  # (1, C, h, w)
    context = U - world.f_ms(scene["F_w"])  # alpha_z f_z(z_bar), broadcast
    alpha_z = torch.sigmoid(world.eta_z)
    assert torch.allclose(context, (alpha_z * world.f_z(z_bar))[:, :, None, None].expand_as(U), atol=1e-5)
print(f"U {tuple(U.shape)}, alpha_z = {float(alpha_z):.3f}")

# %% [markdown]
# ## 3. The action embedding (Eq. 23 `eq:action_embedding`)
#
# $$\mathbf{e}^a_\tau = f_a\big([\hat{\mathbf{a}}_\tau \oslash \mathbf{s}_a;\ \hat{\mathbf{p}}^{(0)}_\tau \oslash \mathbf{s}_p]\big)$$
#
# Each step's action increment and waypoint, divided by fixed scales ($\mathbf{s}_a$ = (8, 4) m per step,
# $\mathbf{s}_p$ = (100, 50) m in our configs; the paper does not give them), go through a small MLP.

# %%
actions = action_sequence(traj)  # (1, T, 2) metres per step
with torch.no_grad():
    e_a = world.action_embedding(traj, actions)  # (1, T, d)
    x_in = torch.cat([actions / world.s_act, traj / world.s_plan], dim=-1)  # (1, T, 4)
    assert torch.allclose(e_a, world.f_a(x_in))
for step in cfg.report_steps:
    a, p = x_in[0, step - 1, :2], x_in[0, step - 1, 2:]
    print(f"{step * cfg.step_dt:g} s: a / s_a = ({a[0]:.3f}, {a[1]:.3f}), p / s_p = ({p[0]:.3f}, {p[1]:.3f})")

# %% [markdown]
# ## 4. FiLM modulation by action and time (Eq. 24 `eq:affine_parameters`, Eq. 25 `eq:action_time_modulation`)
#
# $$[\boldsymbol{\gamma}_\tau; \boldsymbol{\beta}_\tau] = f_{mod}(\mathbf{e}^a_\tau + \mathbf{e}^t_\tau), \qquad
# \mathbf{U}_\tau = \mathbf{U} \odot \big[\mathbf{1} + \lambda_\gamma \alpha_a \tanh(\boldsymbol{\gamma}_\tau)\big]
# + \alpha_a \boldsymbol{\beta}_\tau, \qquad \alpha_a = \sigma(\eta_a)$$
#
# One scale and one shift per channel and horizon: the spatial world state is shared, each horizon
# sees it re-weighted by the action and the elapsed time. The scale stays within
# $1 \pm \lambda_\gamma \alpha_a$. The forward pass never builds the T copies $\mathbf{U}_\tau$: the
# first 1 x 1 projection of each core is evaluated with the modulation folded into its weights, which
# is exactly the same as projecting $\mathbf{U}_\tau$ (checked below).

# %%
with torch.no_grad():
    gamma, beta = world.affine_parameters(e_a, 1)  # (1, T, C) each
    scale, shift = world.modulation(gamma, beta)  # (1, T, C) each
    U_tau = world.modulate(U, gamma, beta).dense()  # (1, T, C, h, w)
    proj = world.occ_core.proj
    folded = proj(U, scale, shift)  # (T, C_core, h, w)
    unfolded = F.conv2d(U_tau.flatten(0, 1), proj.proj.weight, proj.proj.bias)
alpha_a = float(torch.sigmoid(world.eta_a.detach()))
bound = cfg.lambda_gamma * alpha_a
assert float((scale - 1).abs().max()) <= bound + 1e-6
assert torch.allclose(U_tau, U[:, None] * scale[..., None, None] + shift[..., None, None], atol=1e-6)
assert torch.allclose(folded, unfolded, rtol=1e-4, atol=1e-4)
print(f"alpha_a = {alpha_a:.3f}: scale within 1 +- {bound:.3f}; "
      f"observed {float(scale.min()):.3f} .. {float(scale.max()):.3f}")

# %% [markdown]
# The same modulation written out one horizon at a time (`v2xwam_lite.reference`), building every
# $\mathbf{U}_\tau$ that the fast path never builds:

# %%
print(show_code(reference.action_time_modulation))
with torch.no_grad():
    readable = reference.action_time_modulation(U, traj, actions, world)  # (1, T, C, h, w)
assert torch.allclose(readable, U_tau, atol=1e-5)

# %% [markdown]
# The heatmaps show scale and shift for the planner's plan (top) and for the same scene if the ego stood
# still (bottom). Rows are horizons, columns channels: what differs between the two rows is the action.

# %%
standing = edit_plan(traj, speed_scale=0.0)  # (1, T, 2) zeros
with torch.no_grad():
    e_still = world.action_embedding(standing, action_sequence(standing))
    s_still, b_still = world.modulation(*world.affine_parameters(e_still, 1))
fig, ax = plt.subplots(2, 2, figsize=(11, 6))
viz.film_parameters(ax[0], scale[0], shift[0], cfg.step_dt, lambda_gamma=bound)
viz.film_parameters(ax[1], s_still[0], b_still[0], cfg.step_dt, lambda_gamma=bound)
ax[0, 0].set_title("planner's plan: scale", fontsize=9)
ax[1, 0].set_title("standing still: scale", fontsize=9)
fig.tight_layout()
plt.show()
print(f"what to see: how far the two rows differ; the largest scale difference between the two actions is "
      f"{float((scale - s_still).abs().max()):.3f}")

# %% [markdown]
# ## 5. The same scene, different actions, different futures
#
# We edit the prospective action and run the world model again on the *same* scene features: a speed
# scale $s$ stretches the plan ($\mathbf{p}'_\tau = s\,\mathbf{p}_\tau$) and a lateral offset shifts it
# sideways, growing linearly to its full value at 5 s (`edit_plan`). Only the conditioning changes, so
# every difference in the predicted occupancy is the model's answer to "what if I drove like this?".

# %%
step = cfg.report_steps[-1]  # 3 s
edits = [(1.0, 0.0), (0.0, 0.0), (0.5, 0.0), (1.5, 0.0), (1.0, 4.0), (1.0, -4.0)]
base_occ = out["occ"][0, step - 1]  # (X, Y) under the planner's plan
changes = {}
with torch.no_grad():
    for s, lat in edits:
        occ = world_under_plan(model, scene, edit_plan(traj, s, lat))["occ"][0, step - 1]
        changes[(s, lat)] = occupancy_change(base_occ, occ, threshold=OCC_THRESHOLD)
for (s, lat), c in changes.items():
    print(f"speed x{s:.1f}, lateral {lat:+.0f} m: total |dO| at 3 s = {c['changed']:8.3f} cells, "
          f"largest {c['max_change']:.3f}, occupied cells {c['occupied_before']} -> {c['occupied_after']}")
largest = max(c["max_change"] for c in changes.values())
moved = sum(c["occupied_before"] != c["occupied_after"] for c in changes.values())
print(f"what this trained model does: over these edits no cell's occupancy probability moves by more than "
      f"{largest:.3f}, and {moved} of the {len(edits) - 1} edits change the number of cells above the {OCC_THRESHOLD:.2f} "
      f"threshold"
      f": the predicted world depends on the action {'only weakly' if largest < OCC_THRESHOLD else 'visibly'}")

# %% [markdown]
# Two checks: the unedited plan reproduces the forward pass, and a model with the *same weights* but
# action conditioning switched off (`action_conditioning=False`, the "w/o Action Conditioning"
# ablation) predicts exactly the same future whatever the action.

# %%
assert changes[(1.0, 0.0)]["changed"] < 1e-2  # the unedited plan: the forward pass again
assert max(c["changed"] for c in changes.values()) > 0.0, "an edited action changes the predicted future"
blind = V2XWAM(cfg.replace(action_conditioning=False)).eval()
blind.load_state_dict(model.state_dict())
with torch.no_grad():
    blind_occ = [world_under_plan(blind, scene, edit_plan(traj, s, 0.0))["occ"] for s in (1.0, 0.0)]
assert torch.equal(blind_occ[0], blind_occ[1])

# %% [markdown]
# The figures compare the planner's plan with an edited one: the occupancy under each, and their
# difference (red: more likely occupied under the edit, blue: less), zoomed onto the ego and the car.
# They are the widget below at two values of its speed-scale control: standing still (0) and twice
# the planned speed (2).

# %%
edit_stats, on_car_edit = {}, {}
for s_edit in (0.0, 2.0):
    fig, edit_stats[s_edit] = action_world_figure(model, scene, traj, grid, speed_scale=s_edit, lateral_offset=0.0,
                                                  step=step, gt=sample["occ"][step - 1],
                                                  background=sample["drivable"][0], dt=cfg.step_dt)
    for a in fig.axes[:3]:  # the three BEV panels (the rest are colorbars)
        viz.zoom_to_cells(a, car_cells, grid)
    display(fig)
    with torch.no_grad():
        edited_occ = world_under_plan(model, scene, edit_plan(traj, s_edit, 0.0))["occ"][0]
    on_car_edit[s_edit] = actor_probability(edited_occ, ex, grid)[step - 1]
on_car_plan = actor_probability(out["occ"][0], ex, grid)[step - 1]
stats = edit_stats[0.0]
print(f"what to see: the red and blue of the difference panel; standing still changes the occupancy at 3 s by "
      f"{stats['changed']:.3f} cells in total")
print(f"response (speed scale 0 -> 2): total |dO| at 3 s {edit_stats[0.0]['changed']:.3f} -> "
      f"{edit_stats[2.0]['changed']:.3f} cells, largest change {edit_stats[0.0]['max_change']:.3f} -> "
      f"{edit_stats[2.0]['max_change']:.3f}; the mean occupancy on the car's cells at 3 s is {on_car_edit[0.0]:.2f} "
      f"standing still, {on_car_plan:.2f} under the plan, {on_car_edit[2.0]:.2f} at twice the speed")

# %% [markdown]
# **Widget.** Move the sliders: speed scale, lateral offset at 5 s, and the horizon step shown.

# %%
# NBVAL_IGNORE_OUTPUT
action_world_explorer(model, scene, traj, grid, step=step, gt=sample["occ"], background=sample["drivable"][0],
                      dt=cfg.step_dt)

# %% [markdown]
# ## 6. Joint occupancy-flow decoding (Eq. 26 `eq:occupancy_flow_fusion`, Eq. 27 `eq:raw_flow`)
#
# Each horizon's $\mathbf{U}_\tau$ goes through separate occupancy and flow cores, is upsampled to the
# full grid and fused with $\mathbf{F}^h$ into $\mathbf{H}^o_\tau$ and $\mathbf{H}^v_\tau$. The flow feature
# borrows the occupancy feature through a stop-gradient, and the raw flow is bounded by $v_{max}$:
#
# $$\widetilde{\mathbf{H}}^v_\tau = \mathbf{H}^v_\tau + \alpha_{ov}\, \mathrm{sg}(\mathbf{H}^o_\tau), \qquad
# \mathbf{V}^r_\tau = v_{max} \tanh\!\big(f_v(\widetilde{\mathbf{H}}^v_\tau) / v_{max}\big)$$
#
# `world_features` recomputes $\mathbf{H}^o, \mathbf{H}^v$ as the forward pass does; `decode_flow` is the
# flow head. The stop-gradient means a flow loss cannot reach the occupancy decoder: backpropagating the
# raw flow gives $\mathbf{H}^v$ a gradient and $\mathbf{H}^o$ none.

# %%
T = cfg.horizon
with torch.no_grad():
    feats = world_features(world, scene, traj)
    dec = {k: v.unflatten(0, (1, T)) for k, v in world.decode_flow(feats["H_o"], feats["H_v"]).items()}
assert torch.allclose(dec["flow"], out["flow"], atol=1e-5)
assert float(out["flow_raw"].abs().max()) <= cfg.v_max
H_o = feats["H_o"][:1].clone().requires_grad_()  # first horizon, as leaves
H_v = feats["H_v"][:1].clone().requires_grad_()
world.decode_flow(H_o, H_v)["flow_raw"].sum().backward()
assert H_o.grad is None and float(H_v.grad.abs().sum()) > 0
model.zero_grad(set_to_none=True)
print(f"alpha_ov = {float(torch.sigmoid(world.eta_ov.detach())):.3f}; v_max = {cfg.v_max:g} m per step; "
      f"largest |V^r| component {float(out['flow_raw'].abs().max()):.2f} m")

# %% [markdown]
# Left: the saturation of Eq. 27 (`eq:raw_flow`). Right: the dead-zone shrinkage of section 7 for three motion
# confidences. Both curves are drawn by calling the library's own functions.

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
viz.flow_operators(ax, cfg.v_max, cfg.d0, cfg.d_max)
fig.tight_layout()
plt.show()
print(f"what to see: the raw flow saturates at v_max = {cfg.v_max:g} m; the dead-zone d = d0 + d_max (1 - m) grows from "
      f"{cfg.d0:g} m at full confidence to {cfg.d0 + cfg.d_max:g} m at none, and flow shorter than d is shrunk to 0")

# %% [markdown]
# Predicted flow (arrows where the model predicts occupancy) and the target flow (where the target has
# a moving actor) at 1 s, over the corresponding occupancy, on the running example, zoomed onto its
# moving actors.

# %%
ex_out, ex_sample = run["out"], run["sample"]
s1 = cfg.report_steps[0]
moving_all = ex_sample["flow_valid"].bool() & (ex_sample["flow"].norm(dim=1) > 0.1)  # (T, X, Y) truly moving cells
moving = moving_all[s1 - 1]
fig, ax = plt.subplots(1, 2, figsize=(10, 5))
viz.flow_panel(ax[0], ex_out["flow"][s1 - 1], grid, mask=ex_out["occ"][s1 - 1] > OCC_THRESHOLD, stride=1,
               background=ex_out["occ"][s1 - 1], title=r"predicted flow $\hat{\mathbf{V}}$, 1 s")
viz.flow_panel(ax[1], ex_sample["flow"][s1 - 1], grid, mask=moving, stride=1,
               background=ex_sample["occ"][s1 - 1], title=r"target flow $\mathbf{V}^*$, 1 s")
for a in ax:
    viz.zoom_to_cells(a, moving, grid)  # the same window, around the moving actors
fig.tight_layout()
plt.show()
pred_len = ex_out["flow"][s1 - 1].norm(dim=0)[moving]
true_len = ex_sample["flow"][s1 - 1].norm(dim=0)[moving]
print(f"what to see: on the {int(moving.sum())} cells of moving actors the target flow is {float(true_len.mean()):.2f} m "
      f"per 0.5 s on average, the predicted flow {float(pred_len.mean()):.2f} m")

# %% [markdown]
# ## 7. Motion confidence and the adaptive dead-zone (Eq. 28 `eq:motion_confidence` .. Eq. 31 `eq:flow_ste`)
#
# $$\mathbf{m}_\tau = \sigma\big(f_m(\widetilde{\mathbf{H}}^v_\tau)\big), \qquad
# \mathbf{d}_\tau = d_0 + d_{max}(1 - \mathbf{m}_\tau), \qquad
# \mathbf{V}^s_\tau = \Big(1 - \frac{\mathbf{d}_\tau}{\|\mathbf{V}^r_\tau\|_2 + \epsilon}\Big)_+ \mathbf{V}^r_\tau, \qquad
# \hat{\mathbf{V}}_\tau = \mathbf{V}^r_\tau + \mathrm{sg}(\mathbf{V}^s_\tau - \mathbf{V}^r_\tau)$$
#
# (Eq. 28, Eq. 29, Eq. 30 and Eq. 31, from left to right.)
# By construction, where the model is unsure that anything moves (small $m$), the dead-zone is wide
# ($d_0 + d_{max}$ = 0.55 m) and flow vectors shorter than it vanish; where it is confident it shrinks
# to $d_0$ = 0.05 m. A vector longer than $d$ keeps its direction and loses exactly $d$ metres of length.
# The straight-through form uses the shrunk flow forward and the raw flow's gradient backward. Whether
# the trained model's $m$ tells moving cells from the rest, and how much flow it keeps, is measured
# below.

# %%
m = out["motion_conf"][0]  # (T, X, Y)
assert torch.allclose(m, torch.sigmoid(out["motion_logits"][0]), atol=1e-6)
d = adaptive_deadzone(m, cfg.d0, cfg.d_max)  # (T, X, Y) metres
shrunk = flow_shrinkage(out["flow_raw"][0], d, cfg.flow_eps)  # (T, 2, X, Y)
assert torch.allclose(shrunk, out["flow"][0], atol=1e-5)
n_raw, n_s = out["flow_raw"][0].norm(dim=1), shrunk.norm(dim=1)  # (T, X, Y)
assert torch.allclose(n_s, (n_raw - d).clamp_min(0.0), atol=1e-4)  # ||V^s|| = (||V^r|| - d)_+
for step in cfg.report_steps:
    kept = float((n_s[step - 1] > 0).float().mean())
    print(f"{step * cfg.step_dt:g} s: mean m = {float(m[step - 1].mean()):.3f}, flow kept on {100 * kept:.1f} % "
          f"of the cells, mean length {float(n_raw[step - 1].mean()):.3f} m -> {float(n_s[step - 1].mean()):.3f} m")
for step in cfg.report_steps:
    mv = moving_all[step - 1]
    print(f"{step * cfg.step_dt:g} s: mean m on the {int(mv.sum())} truly moving cells "
          f"{float(m[step - 1][mv].mean()):.3f}, on the other cells {float(m[step - 1][~mv].mean()):.3f}")

# %%
raw = out["flow_raw"][0, 0].clone().requires_grad_()  # (2, X, Y) first horizon
v_hat = flow_ste(raw, flow_shrinkage(raw.detach(), d[0], cfg.flow_eps))
v_hat.sum().backward()
assert torch.allclose(v_hat, out["flow"][0, 0], atol=1e-5)  # forward: the shrunk flow
assert torch.equal(raw.grad, torch.ones_like(raw))  # backward: the identity, the raw flow's gradient

# %%
print(show_code(reference.deadzone_flow))
d_readable, v_readable = reference.deadzone_flow(out["flow_raw"][0], m, cfg.d0, cfg.d_max, cfg.flow_eps)
assert torch.allclose(d_readable, d, atol=1e-6) and torch.allclose(v_readable, out["flow"][0], atol=1e-5)

# %% [markdown]
# The dead-zone at 1 s with the configured constants: motion confidence, dead-zone, raw and shrunk flow
# lengths. The widget varies $d_0$ and $d_{max}$ on the same raw flow and confidence.

# %%
fig, stats = deadzone_figure(out["flow_raw"][0, s1 - 1], m[s1 - 1], grid, cfg.d0, cfg.d_max)
display(fig)
print(f"what to see: where the shrunk flow survives; with d0 = {cfg.d0:g} m and d_max = {cfg.d_max:g} m the flow is "
      f"kept on {100 * stats['kept']:.1f} % of the cells")
kept_cells = n_s[s1 - 1] > 0  # (X, Y) the shrunk flow survives
static_kept = kept_cells & ~moving_all[s1 - 1]  # ... where no actor truly moves
drive = sample["drivable"][0] > 0.5  # (X, Y) the drivable area
length, carried = n_s[s1 - 1], out["occ_transport"][0, s1 - 1]  # surviving flow length, transported occupancy
print(f"of the {int(kept_cells.sum())} cells whose flow survives at 1 s, {int(static_kept.sum())} hold no moving actor:")
region = {"on the drivable area": static_kept & drive, "off it": static_kept & ~drive}
for name, cells_r in region.items():
    print(f"  {name:21s}: {int(cells_r.sum()):5d} cells, {100 * float(length[cells_r].sum() / length[static_kept].sum()):3.0f} % "
          f"of their flow length; motion confidence {float(m[s1 - 1][cells_r].mean()):.2f}, dead-zone "
          f"{float(d[s1 - 1][cells_r].mean()):.2f} m, raw flow {float(n_raw[s1 - 1][cells_r].mean()):.2f} m, "
          f"transported occupancy {float(carried[cells_r].mean()):.3f}")
road = region["on the drivable area"]
m_road = float(m[s1 - 1][road].mean())
assert float(carried[road].mean()) < 0.05  # the flow on empty road cells moves (almost) nothing
print(f"why the flow survives along the roads: the motion confidence there is {m_road:.2f}, "
      + ("high although no vehicle is there, so the dead-zone stays near d0 and the long raw flow passes it. "
         if m_road > 0.5 else "low, yet the raw flow is longer than the dead-zone. ")
      + "With backward warping (Eq. 33) a cell receives occupancy only through its own flow, pointing back to "
      "where a vehicle was, so the model predicts driving-direction flow wherever a vehicle may arrive; on a cell "
      f"with nothing upstream that flow moves nothing (transported occupancy {float(carried[road].mean()):.3f} "
      f"on these cells). The flow loss pushes it toward zero only through its weak background term "
      f"(lambda_bg = {LossWeights().bg:g}, on cells without a flow target; notebook 09)")

# %% [markdown]
# The widget's $d_0$ control at a second value, 0.5 m instead of 0.05 m (the same raw flow and confidence):

# %%
fig, wide = deadzone_figure(out["flow_raw"][0, s1 - 1], m[s1 - 1], grid, 0.5, cfg.d_max)
display(fig)
print(f"response (d0 = {cfg.d0:g} m -> 0.5 m): the flow is kept on {100 * stats['kept']:.1f} % -> "
      f"{100 * wide['kept']:.1f} % of the cells with raw flow, its mean length {stats['mean_shrunk']:.3f} m -> "
      f"{wide['mean_shrunk']:.3f} m")

# %%
# NBVAL_IGNORE_OUTPUT
deadzone_explorer(out["flow_raw"][0, s1 - 1], m[s1 - 1], grid, cfg.d0, cfg.d_max)

# %% [markdown]
# ## 8. The running example: the hidden car in the imagined future
#
# The running example (notebook 01): a car only the roadside unit sees, crossing the ego's left turn.
# The world model imagines its future from $\mathbf{F}^w$, $\mathbf{F}^h$ and $\bar{\mathbf{z}}$, which
# carry the message, and from the prospective action. We read the mean predicted occupancy on the
# car's true cells at each step in three conditions: the planner's own $\hat{\mathbf{P}}^{(0)}$; the
# same scene with the ego's plan slowed to half speed (`edit_plan`); and the message dropped.

# %%
with torch.no_grad():
    ex_scene = model.scene(run["batch"])
    own = world_under_plan(model, ex_scene, run["out"]["traj_prelim"][None])
    slow = world_under_plan(model, ex_scene, edit_plan(run["out"]["traj_prelim"][None], 0.5, 0.0))
conditions = {"P(0), with the message": own["occ"][0], "half-speed plan": slow["occ"][0],
              "message dropped": run["out_dropped"]["occ"]}
probs = {name: actor_probability(o, ex, grid) for name, o in conditions.items()}
print("mean predicted occupancy on the car's cells at " + ", ".join(f"{t * cfg.step_dt:g}" for t in (1, 2, 4, 6)) + " s:")
for name, p in probs.items():
    print(f"  {name:24s}", "  ".join(f"{p[t - 1]:.2f}" for t in (1, 2, 4, 6)))
assert torch.allclose(own["occ"][0], run["out"]["occ"], atol=1e-5)
lead = probs["P(0), with the message"][:2].mean() - probs["message dropped"][:2].mean()
print(f"-> over the first second the message adds {lead:+.2f} to the car's predicted occupancy; halving the ego's "
      f"speed changes it by {float(np.nanmax(np.abs(probs['half-speed plan'] - probs['P(0), with the message']))):.3f} at most")

# %% [markdown]
# ## Takeaways
#
# * The world model reads the plan: one shared world state is modulated per horizon by FiLM parameters
#   computed from the action and the elapsed time (Eq. 24-25).
# * Occupancy and flow are decoded jointly, and an adaptive dead-zone (Eq. 29-31) shrinks flow vectors by
#   a length that grows where the model is unsure anything moves.
#
# What this trained world model does, from the measurements above:

# %%
print(f"* editing the prospective action moves no cell's occupancy at 3 s by more than {largest:.3f}, and {moved} of "
      f"the {len(edits) - 1} edits change which cells are above the threshold: the predicted future depends on "
      f"the action {'only weakly' if largest < OCC_THRESHOLD else 'visibly'}; on the car's cells, halving the speed "
      f"changes the occupancy by at most "
      f"{float(np.nanmax(np.abs(probs['half-speed plan'] - probs['P(0), with the message']))):.3f}")
print(f"* the dead-zone keeps the flow on {100 * stats['kept']:.1f} % of the cells at 1 s, {int(static_kept.sum())} of "
      f"them with no moving actor: the motion confidence is {float(m[s1 - 1][moving_all[s1 - 1]].mean()):.2f} on moving "
      f"cells and {float(m[s1 - 1][~moving_all[s1 - 1]].mean()):.2f} elsewhere, so the dead-zone "
      + ("does not silence the flow away from the actors" if int(static_kept.sum()) > 0.1 * int(kept_cells.sum())
         else "silences most of the flow away from the actors"))
print(f"* dropping the roadside message changes the hidden car's predicted occupancy over the first second by "
      f"{-lead:+.2f}" + (": the message carries the car into the imagined future" if lead > 0.1 else ""))
#
# ## What we checked
#
# * `world_under_plan` with the planner's own plan reproduces the forward pass; the latent term of
#   $\mathbf{U}$ is the same at every cell.
# * The action embedding is $f_a$ of the scaled actions and waypoints; the FiLM scale stays within
#   $1 \pm \lambda_\gamma \alpha_a$; folding the modulation into the first projection equals projecting
#   $\mathbf{U}_\tau$.
# * Editing the action changes the predicted future; the same weights without action conditioning give
#   exactly the same future for every action.
# * The flow head's stop-gradient keeps flow gradients out of $\mathbf{H}^o$; $|\mathbf{V}^r| \le v_{max}$;
#   the final flow is the dead-zone shrinkage of the raw flow, $\|\mathbf{V}^s\| = (\|\mathbf{V}^r\| - d)_+$,
#   and its gradient is the identity.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/06_world_model.md`](solutions/06_world_model.md).
#
# 1. With the widget, find the edit that changes the 3 s occupancy most. Is it near the ego's path or
#    near other actors?
# 2. Set `lambda_gamma` to 0 (`cfg.replace(lambda_gamma=0.0)`, load the same weights): what is left of
#    the action conditioning, and through which term of Eq. 25 (`eq:action_time_modulation`)?
# 3. Which value of $d_0$ would remove all predicted flow at 3 s? Check with `deadzone_figure`.
