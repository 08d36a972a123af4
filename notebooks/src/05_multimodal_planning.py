# %% [markdown]
# # 05 · Multimodal planning
#
# **What this notebook teaches.** How V2X-WAM proposes several plans and picks one (paper Sec. 3.3,
# Eq. 16 (`eq:planning_query`) to Eq. 21 (`eq:action_sequence`)):
#
# 1. the planning queries, one per mode and future step;
# 2. the constant-velocity prior every candidate starts from;
# 3. the progress factor that stretches or shrinks the prior per mode;
# 4. the horizon-shaped residual that bends it into a manoeuvre;
# 5. the mode scores, the selected preliminary plan and its action sequence;
# 6. a widget that changes the route command and the ego's speed and re-runs the model;
#
# on one sample per route command: left, follow and right.
#
# **Prerequisites.** Notebook 01 (the forward pass). The scene latents $\mathbf{Z}$ come from the
# scene encoder of notebooks 02 to 04.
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

from v2xwam_lite import viz
from v2xwam_lite.model.planner import action_sequence, cv_prior, horizon_fraction
from v2xwam_lite import contract, reference
from v2xwam_lite.geometry import box_overlap_depth, ego_boxes
from v2xwam_lite.notebooks import (batch_of, clearance, load_default_model, open_dataset, running_example_run,
                                   samples_by_command, show_code)
from v2xwam_lite.widgets import COMMANDS, command_explorer, with_condition

# %% [markdown]
# ## 1. Three samples and their scene latents
#
# We take one sample per route command, left (1), follow (0) and right (2): for the turns the one
# whose true path ends farthest to the side, so that the manoeuvre happens within the 5 s horizon.

# %%
model, cfg = load_default_model()
planner = model.planner
picks = samples_by_command(cfg, commands=(1, 0, 2))
assert set(picks) == {0, 1, 2}, "the data holds a left, a follow and a right sample"
names = [contract.COMMANDS[c] for c in picks]  # the contract's names: left, follow, right
for name, (split, index, s) in zip(names, picks.values()):
    print(f"{name:8s}: {split} sample {index}, true position at 5 s ({s['traj'][-1, 0]:.1f}, {s['traj'][-1, 1]:.1f}) m")
batch = batch_of([s for _, _, s in picks.values()])
with torch.no_grad():
    out = model(batch)
    Z = model.scene(batch)["Z"]  # (B, N_z, d)
print(f"scene latents Z: {tuple(Z.shape)}")

# %% [markdown]
# $\mathbf{Z}$ comes from the scene resampler (eq:scene_resampler, Eq. 15, Sec. 3.2.3): $N_z$ learned
# queries $\mathbf{Z}^{(0)}$ cross-attend, layer by layer, to the sequence $\mathbf{T}$ of scene tokens
# (patches of $\mathbf{F}^c$) and the three condition tokens (ego history, ego state with the pair
# geometry, route command):
#
# $$\mathbf{Z}^{(\ell+1)} = \mathcal{A}_\ell\big(\mathbf{Z}^{(\ell)}, \mathbf{T}, \mathbf{T}\big)$$
#
# with $\mathcal{A}_\ell$ multi-head attention followed by an MLP, each with a residual connection.
# Written out from the module's weights, it gives the same latents:

# %%
scene = model.scene
with torch.no_grad():
    f_c = scene(batch)["F_c"]
    cond = scene.conditions(batch["ego_hist"], batch["ego_state"], scene.geometry_condition(batch),
                            batch["command"].long())  # (B, 3, d)
    tokens = torch.cat([scene.tokenizer(f_c), cond], dim=1)  # T: (B, N_s + 3, d)
    readable = reference.scene_resampler(tokens, scene.resampler, cfg.heads)
print(show_code(reference.scene_resampler))
print(f"tokens T {tuple(tokens.shape)} -> Z {tuple(readable.shape)}; "
      f"largest difference from the module: {float((readable - Z).abs().max()):.1e}")
assert torch.allclose(readable, Z, atol=1e-4)

# %% [markdown]
# ## 2. Planning queries (Eq. 16 `eq:planning_query`)
#
# $$\mathbf{q}^{(0)}_{k,\tau} = \mathbf{e}^{mode}_k + \mathbf{e}^{time}_\tau + \lambda_z \bar{\mathbf{z}}, \qquad
# \bar{\mathbf{z}} = \frac{1}{N_z}\sum_n \mathbf{z}_n$$
#
# K x T = 60 queries per sample. They differ between modes only by the learned mode embeddings, so
# the difference of two modes' queries is the same for every sample and every step. Self-attention
# over all 60 queries and cross-attention to $\mathbf{Z}$ then give the planning tokens $\mathbf{q}_{k,\tau}$.

# %%
with torch.no_grad():
    q0 = planner.initial_queries(Z.mean(dim=1))  # (B, K, T, d)
    q = planner.plan_tokens(Z)  # (B, K, T, d)
d01 = q0[:, 0] - q0[:, 1]  # (B, T, d)
assert torch.allclose(d01, (planner.mode_emb[0] - planner.mode_emb[1]).expand_as(d01), atol=1e-5)
print(f"initial queries {tuple(q0.shape)} -> planning tokens {tuple(q.shape)}")

# %% [markdown]
# ## 3. Constant-velocity prior (Eq. 17 `eq:cv_prior`)
#
# $$\mathbf{p}^{cv}_\tau = \tau \Delta t\, \mathbf{v}_t$$
#
# The prior continues the current velocity for T = 10 steps of $\Delta t$ = 0.5 s: a straight line,
# which is exactly wrong for a turn. The candidates start from it.

# %%
v = batch["ego_state"][:, :2]  # (B, 2) m/s
prior = cv_prior(v, cfg.horizon, cfg.step_dt)  # (B, T, 2)
tau = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
assert torch.allclose(prior, tau[None, :, None] * cfg.step_dt * v[:, None, :])
assert torch.allclose(prior, out["cv_prior"])
for name, vel in zip(names, v):
    print(f"{name:8s}: v = ({vel[0]:.2f}, {vel[1]:.2f}) m/s -> prior at 5 s: ({5 * vel[0]:.1f}, {5 * vel[1]:.1f}) m")

# %% [markdown]
# ## 4. Progress factors (Eq. 18 `eq:progress_factor`)
#
# $$\rho_k = 1 + \lambda_\rho \tanh\big(f_\rho(\bar{\mathbf{q}}_k)\big), \qquad \bar{\mathbf{q}}_k = \frac1T \sum_\tau \mathbf{q}_{k,\tau}$$
#
# Each mode scales the prior: $\rho_k < 1$ brakes, $\rho_k > 1$ speeds up, always within
# $1 \pm \lambda_\rho$ ($\lambda_\rho = 0.5$ in our configs; the paper does not give it).

# %%
with torch.no_grad():
    rho = planner.progress_factor(q)  # (B, K)
for name, r in zip(names, rho):
    print(f"{name:8s}: rho =", " ".join(f"{x:.3f}" for x in r.tolist()))
assert float((rho - 1).abs().max()) <= cfg.lambda_rho
assert torch.allclose(rho, out["rho"], atol=1e-5)

# %% [markdown]
# ## 5. Candidates with horizon-shaped residuals (Eq. 19 `eq:trajectory_candidate`)
#
# $$\hat{\mathbf{p}}^{(k)}_\tau = \rho_k \mathbf{p}^{cv}_\tau + \mathbf{s}_{res}\, h_\tau^{\gamma_p} \odot
# \tanh\big(f_{res}(\mathbf{q}_{k,\tau})\big), \qquad h_\tau = \tau / T$$
#
# The residual is bounded by $\mathbf{s}_{res} h_\tau^{\gamma_p}$: with $\gamma_p = 1.5 > 1$ it may
# be at most $20 \cdot 0.1^{1.5} = 0.63$ m after 0.5 s and up to $\mathbf{s}_{res}$ = (20, 20) m at 5 s, so early
# waypoints stay near the physical prior and late ones may depart from it. Each candidate is then
# clipped to the planning range.

# %%
with torch.no_grad():
    modes = planner.candidates(q, rho, prior)  # (B, K, T, 2)
residual = modes - rho[:, :, None, None] * prior[:, None]  # (B, K, T, 2)
h = horizon_fraction(cfg.horizon)
bound = torch.tensor(cfg.s_res)[None, :] * h[:, None] ** cfg.gamma_p  # (T, 2)
assert bool((residual.abs() <= bound + 1e-4).all())
assert torch.allclose(modes, out["modes"], atol=1e-5)
print("bound at 0.5 s, 2.5 s, 5 s (m):", " ".join(f"{bound[t, 0]:.2f}" for t in (0, 4, 9)))

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
for a, axis, label in ((ax[0], 0, "x (forward)"), (ax[1], 1, "y (left)")):
    viz.horizon_profile(a, residual[0, :, :, axis].abs(), dt=cfg.step_dt, ylabel=f"|residual| along {label} (m)")
    a.plot(cfg.step_dt * tau, bound[:, axis], "k--", label="bound s_res h^gamma_p")
    a.legend(fontsize=7)
    a.set_title(f"left-turn sample, all {cfg.modes} modes", fontsize=9)
fig.tight_layout()
plt.show()
use = (residual[0].abs() / bound.clamp_min(1e-9)).amax(dim=(0, 1))  # (2,) largest share of the bound used
print(f"what to see: no curve rises above its dashed bound; the modes use at most {100 * float(use[0]):.0f} % "
      f"of it along x and {100 * float(use[1]):.0f} % along y")

# %% [markdown]
# ## 6. Mode scores and the selected plan (Eq. 20 `eq:mode_selection`)
#
# $$k^* = \arg\max_k \ell_k, \qquad \hat{\mathbf{P}}^{(0)} = \hat{\mathbf{P}}^{(k^*)}$$
#
# A scoring head turns each mode's pooled token into a logit $\ell_k$. The bars show
# $\mathrm{softmax}(\ell)$ with each mode's $\rho_k$; the red bar is the selected mode.

# %%
with torch.no_grad():
    logits = planner.f_score(q.mean(dim=2)).squeeze(-1)  # (B, K)
k_star, p0, _ = planner.select(modes, logits, q)
assert torch.equal(k_star, out["mode_index"]) and torch.allclose(p0, out["traj_prelim"], atol=1e-5)
fig, ax = plt.subplots(1, 3, figsize=(12, 3.2))
for b, name in enumerate(names):
    viz.mode_scores(ax[b], logits[b], rho[b], selected=k_star[b])
    ax[b].set_title(f"{name}: k* = {int(k_star[b])}", fontsize=9)
fig.tight_layout()
plt.show()
p_top = torch.softmax(logits, dim=-1).amax(dim=-1)
print("what to see: the red bar is the selected mode; its probability is "
      + ", ".join(f"{float(p):.2f} ({name})" for p, name in zip(p_top, names)))

# %% [markdown]
# ## 7. The action sequence (Eq. 21 `eq:action_sequence`)
#
# $$\hat{\mathbf{a}}_\tau = \hat{\mathbf{p}}^{(0)}_\tau - \hat{\mathbf{p}}^{(0)}_{\tau-1}, \qquad \hat{\mathbf{p}}^{(0)}_0 = \mathbf{0}$$
#
# The increments are what the world model is conditioned on (notebook 06). Summed they give back the
# plan; divided by $\Delta t$ they are the planned velocities.

# %%
actions = action_sequence(p0)  # (B, T, 2)
assert torch.allclose(actions.cumsum(dim=1), p0, atol=1e-4)
assert torch.allclose(actions, out["actions_prelim"], atol=1e-5)
speed = actions.norm(dim=-1) / cfg.step_dt  # (B, T) m/s
for name, s in zip(names, speed):
    print(f"{name:8s}: planned speed (m/s)", " ".join(f"{x:.1f}" for x in s.tolist()))

# %% [markdown]
# ## 8. All together
#
# Candidates (blue; the selected one thicker), the constant-velocity prior, the preliminary plan, the
# refined plan (notebook 08) and the true future path. The table compares the selected plan with the
# best candidate in hindsight.

# %%
fig, ax = plt.subplots(1, 3, figsize=(14, 5.2))
for b, name in enumerate(names):
    viz.trajectories(ax[b], gt=batch["traj"][b], prelim=p0[b], refined=out["traj"][b], modes=modes[b],
                     cv_prior=prior[b], selected=int(k_star[b]), title=name, legend=b == 0)
fig.tight_layout()
plt.show()
final = (out["traj"][:, -1] - batch["traj"][:, -1]).norm(dim=-1)
print("what to see: how far the refined plan (red) ends from the true path (green) at 5 s: "
      + ", ".join(f"{float(d):.1f} m ({name})" for d, name in zip(final, names)))

# %%
err = (modes - batch["traj"][:, None]).norm(dim=-1)  # (B, K, T) metres
for b, name in enumerate(names):
    per_mode = err[b, :, :6].mean(dim=-1)  # mean over the first 3 s
    print(f"{name:8s}: mean error over 3 s, selected mode {per_mode[k_star[b]]:.2f} m, "
          f"best mode {per_mode.min():.2f} m (mode {int(per_mode.argmin())})")

# %% [markdown]
# ## 9. Widget: the route command and the ego's speed
#
# The route command enters the scene latents as one of the three condition tokens (Sec. 3.2.3), so
# the planner can only follow it through $\mathbf{Z}$. Here we give the left-turn sample each command
# in turn, with its sensors unchanged, and see whether the plan follows. First the numbers: where the
# refined plan is at 5 s, and which mode is selected, under each command.

# %%
one = batch_of([picks[1][2]])
ends = {}
for label, c in COMMANDS:
    with torch.no_grad():
        o = model(with_condition(one, c))
    ends[c] = o["traj"][0, -1]
    print(f"command {label:11s}: k* = {int(o['mode_index'][0])}, refined plan at 5 s "
          f"({float(ends[c][0]):+5.1f}, {float(ends[c][1]):+5.1f}) m")
spread = float((ends[1] - ends[2]).norm())
pairs = [(a, b) for a in ends for b in ends if a < b]
far = max(pairs, key=lambda ab: float((ends[ab[0]] - ends[ab[1]]).norm()))
print(f"-> left against right moves the 5 s point by {spread:.1f} m: the plan "
      + ("turns as it is told" if spread > 2.0 else "does not turn the way it is told; it follows the scene")
      + f". The two commands that differ most ({dict((c, l) for l, c in COMMANDS)[far[0]]} and "
      f"{dict((c, l) for l, c in COMMANDS)[far[1]]}) move it by {float((ends[far[0]] - ends[far[1]]).norm()):.1f} m")
with torch.no_grad():
    assert torch.equal(model(with_condition(one, int(one["command"][0])))["traj"], model(one)["traj"])

# %% [markdown]
# The static figures show the widget at two values of its command control: the left-turn sample with
# its own command, left (1), and told to turn right (2). The widget changes the command and scales the
# ego's speed (the whole ego state, as if it drove that much faster on the same path): the six
# candidates (blue), the constant-velocity prior, the selected and refined plans and the mode scores
# are recomputed by the model each time.

# %%
with torch.no_grad():
    told = {c: model(with_condition(one, c)) for c in (1, 2)}
for c, title in ((1, "left-turn sample, command left (1), as logged"), (2, "left-turn sample, command right (2)")):
    display(viz.command_plan_figure(told[c], one["traj"][0], title))
end, logged_end = told[2]["traj"][0, -1], one["traj"][0, -1]
p_top = float(told[2]["mode_logits"][0].softmax(-1).max())
k_left, k_right = int(told[1]["mode_index"][0]), int(told[2]["mode_index"][0])
print(f"what to see: told to turn right, the refined plan ends {float((end - logged_end).norm()):.1f} m from the "
      f"logged left turn's 5 s point, at y = {float(end[1]):+.1f} m (left is +y; the logged path ends at "
      f"{float(logged_end[1]):+.1f} m); the selected mode k* = {k_right} holds {100 * p_top:.0f} % of the mode "
      "probability")
print(f"response (command left -> right): the refined plan's 5 s point moves by "
      f"{float((told[2]['traj'][0, -1] - told[1]['traj'][0, -1]).norm()):.1f} m, its y from "
      f"{float(told[1]['traj'][0, -1, 1]):+.1f} m to {float(end[1]):+.1f} m; the selected mode "
      + (f"stays k* = {k_left}" if k_left == k_right else f"changes from k* = {k_left} to {k_right}"))

# %%
# NBVAL_IGNORE_OUTPUT
command_explorer(model, one)

# %% [markdown]
# ## 10. The running example: which candidates pass the hidden car
#
# The running example (notebook 01) is a left turn whose logged path meets a car that only the
# roadside unit sees. For each of the six candidates: its smallest distance to the car at the same
# future time (centre to centre; the footprints follow in the next cell), and when.

# %%
run = running_example_run(model, open_dataset("val", cfg))
ex, ex_out = run["example"], run["out"]
gaps = np.stack([clearance(m, ex) for m in ex_out["modes"]])  # (K, T) metres
k_sel = int(ex_out["mode_index"])
p_mode = torch.softmax(ex_out["mode_logits"], 0)
for k in range(gaps.shape[0]):
    mark = "  <- selected" if k == k_sel else ""
    print(f"mode {k}: p = {float(p_mode[k]):.2f}, closest {np.nanmin(gaps[k]):5.1f} m at "
          f"{(np.nanargmin(gaps[k]) + 1) * cfg.step_dt:g} s{mark}")
truth = clearance(run["sample"]["traj"], ex)
print(f"logged ego path: closest {np.nanmin(truth):.1f} m at {(np.nanargmin(truth) + 1) * cfg.step_dt:g} s")
assert torch.equal(ex_out["traj_prelim"], ex_out["modes"][k_sel])

# %% [markdown]
# Centre distances hide the footprints. We place the ego's 4.084 m x 1.85 m box along each path
# (`geometry.ego_boxes`, heading from consecutive waypoints) and the car's labelled box at the same
# step, and measure their separating-axis overlap (`geometry.box_overlap_depth`: positive is a
# penetration depth, negative a gap).

# %%
car = torch.from_numpy(ex["boxes"][1:cfg.horizon + 1]).float()  # (T, 5) the car's box at each future step
labelled = ~torch.isnan(car[:, 0])
depth = {name: box_overlap_depth(ego_boxes(torch.as_tensor(path, dtype=torch.float32)[None])[0][labelled],
                                 car[labelled])
         for name, path in (("selected plan", ex_out["traj_prelim"]), ("refined plan", ex_out["traj"]),
                            ("logged path", run["sample"]["traj"]))}
t_lab = (torch.nonzero(labelled).flatten() + 1) * cfg.step_dt  # seconds of the labelled steps
for name, dep in depth.items():
    k = int(dep.argmax())
    print(f"{name:13s}: largest box overlap {float(dep[k]):+.2f} m at {float(t_lab[k]):g} s "
          + ("(the boxes intersect)" if float(dep[k]) > 0 else f"(the boxes stay at least {-float(dep[k]):.2f} m apart)"))
sel_gap, log_gap = float(np.nanmin(gaps[k_sel])), float(np.nanmin(truth))
ref_gap = float(np.nanmin(clearance(ex_out["traj"], ex)))
hit = {name: float(dep.max()) > 0 for name, dep in depth.items()}
print(f"-> the selected plan passes the roadside-only car at {sel_gap:.1f} m centre to centre, "
      f"{abs(log_gap - sel_gap):.1f} m {'closer' if sel_gap < log_gap else 'farther'} than the logged "
      f"path ({log_gap:.1f} m): its box "
      + ("overlaps the car's, a collision if the ego drove it" if hit["selected plan"] else
         f"misses the car's by at least {-float(depth['selected plan'].max()):.2f} m, a near miss")
      + f". The refined plan (notebook 08) passes at {ref_gap:.1f} m and its box "
      + ("still overlaps the car's" if hit["refined plan"] else "stays clear"))

# %% [markdown]
# ## Takeaways
#
# * Every candidate starts from the same constant-velocity prior (Eq. 17); a per-mode progress factor
#   stretches it (Eq. 18) and a horizon-shaped residual bends it (Eq. 19).
# * The planner scores the K candidates and drives the best-scoring one (Eq. 20); the loss regresses a
#   candidate only when it is that selected one or the one closest to the ground truth.
# * Winner-takes-all training (Eq. 39-42, notebook 09) regresses only the best-matching mode, which is why
#   modes can stay unused or collapse onto one another.
#
# ## What we checked
#
# * The initial queries of two modes differ exactly by their mode embeddings.
# * The prior is $\tau \Delta t \mathbf{v}_t$; every $\rho_k$ lies in $1 \pm \lambda_\rho$; every
#   residual lies within $\mathbf{s}_{res} h_\tau^{\gamma_p}$.
# * Recomputing the candidates, the scores, the selection and the actions step by step gives the
#   model's own outputs; the actions sum back to the plan.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/05_multimodal_planning.md`](solutions/05_multimodal_planning.md).
#
# 1. Set `gamma_p` to 1.0 and to 3.0 (`cfg.replace(gamma_p=...)`, then recompute the bound): how does
#    the allowed residual at 1 s change?
# 2. How often is the selected mode also the best mode in hindsight over the whole validation split?
# 3. Replace the velocity by zero (a standing ego) and recompute the candidates: what is left of them?
