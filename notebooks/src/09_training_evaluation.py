# %% [markdown]
# # 09 · Training and evaluation
#
# **What this notebook teaches.** How V2X-WAM is trained and scored (paper Sec. 3.5.3, 4.1.2 and 4.1.3):
#
# 1. the loss terms and their weights (Table 1), and every part of the total loss on one batch;
# 2. each term of the objective (Eq. 39–53) as readable code, recomputed and checked against the library;
# 3. how the two joint weights balance planning against the future world (with a widget);
# 4. a short, deterministic training run through the library's `Trainer`, and its loss curve;
# 5. the metric tables of the shipped checkpoint against training-free baselines on the validation
#    split, next to the numbers the paper reports.
#
# **Prerequisites.** Notebooks 01 and 05 to 08 (what each output means).
#
# > All numbers measured in this notebook come from our synthetic benchmark (`data_samples/`, written by
# > our simulator in the V2X-Seq-SPD layout) and our CPU-trained lite model, not from the paper's real
# > V2X-Seq-SPD data. The paper's own numbers appear only in the tables' last group, labelled as such;
# > they were not measured here and are not comparable with ours.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import tempfile

import matplotlib.pyplot as plt
import torch
from IPython.display import display
from torch.utils.data import DataLoader

from v2xwam_lite import LossWeights, ModelConfig, TrainConfig, viz
from v2xwam_lite.baselines import hold_present_occupancy
from v2xwam_lite.contract import COMMANDS
from v2xwam_lite.data import collate
from v2xwam_lite.evaluate import evaluate_model, table_markdown
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.losses import total_loss
from v2xwam_lite.notebooks import batch_of, load_default_model, open_dataset, samples_by_command
from v2xwam_lite.train import Trainer
from v2xwam_lite.widgets import loss_balance_explorer, loss_balance_figure

# %% [markdown]
# ## 1. The loss terms and their weights (Table 1, Eq. 53 (`eq:total_loss`))
#
# $$\mathcal{L} = \mathcal{L}_{plan} + \mathcal{L}_{safe} + \lambda_{world}\,\mathcal{L}_{world}, \qquad
# \mathcal{L}_{world} = \mathcal{L}_{occ} + \lambda_{flow}\,\mathcal{L}_{flow}$$
#
# `LossWeights()` holds Table 1 of the paper; the constants the paper leaves open (anchor horizons,
# Tversky weights, margins, ...) are further fields, each documented in `config.py`.

# %%
weights = LossWeights()
table1 = {"Planning": {"best": 1.00, "top": 1.25, "mode": 0.35, "act": 0.15, "tail": 0.70, "prog": 0.30,
                       "smooth": 0.04, "div": 0.015},
          "Safety": {"col": 4.00, "road": 1.25},
          "Occupancy": {"tv": 0.75, "dir": 0.20, "pres": 0.50},
          "Flow": {"epe": 0.25, "mot": 0.20, "bg": 0.005},
          "Joint": {"world": 1.00, "flow": 2.00}}
for group, values in table1.items():
    print(f"{group:10s}", "  ".join(f"lambda_{k} = {getattr(weights, k):g}" for k in values))
assert all(getattr(weights, k) == v for values in table1.values() for k, v in values.items())

# %% [markdown]
# ## 2. Every part of the total loss on one batch (Eq. 42 `eq:planning_loss` .. Eq. 53 `eq:total_loss`)
#
# `total_loss(outputs, batch, weights, grid)` returns the loss and a dict of named parts. Each part is
# already a weighted contribution, so each group is the sum of its members (documented in `losses.py`):
#
# * plan = plan_best + plan_top + plan_mode + plan_act + reg_tail + reg_prog + reg_smooth + reg_div
# * safe = safe_col + safe_road
# * occ = occ_final + occ_direct + occ_present; flow = flow_reg + flow_motion + flow_bg
# * world = occ + $\lambda_{flow}$ flow; total = plan + safe + $\lambda_{world}$ world
#
# We use the shipped checkpoint on the three validation samples of notebooks 05 and 08 (route
# commands left, follow and right).

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
picks = samples_by_command(cfg, commands=(1, 0, 2))
batch = batch_of([s for _, _, s in picks.values()])
with torch.no_grad():
    out = model(batch)
    loss, parts = total_loss(out, batch, weights, grid)
for group, keys in viz.LOSS_GROUPS.items():
    print(f"{group:5s} = {float(parts[group]):7.3f} = " + " + ".join(f"{k} {float(parts[k]):.3f}" for k in keys))
print(f"world = {float(parts['world']):.3f}; total = {float(loss):.3f}")

# %%
fig, ax = plt.subplots(figsize=(6, 4.2))
viz.loss_parts(ax, parts, weights.world, weights.flow)
ax.set_title("each part's contribution to the total (log scale)", fontsize=9)
plt.show()
contrib = viz.loss_contributions(parts, weights.world, weights.flow)
top = sorted(contrib, key=contrib.get, reverse=True)[:3]
print("what to see: the longest bars; the three largest parts are " + ", ".join(f"{k} ({contrib[k]:.2f})" for k in top))

# %%
for group, keys in viz.LOSS_GROUPS.items():
    assert torch.allclose(parts[group], sum(parts[k] for k in keys), rtol=1e-5)
assert torch.allclose(parts["world"], parts["occ"] + weights.flow * parts["flow"], rtol=1e-5)
assert torch.allclose(loss, parts["plan"] + parts["safe"] + weights.world * parts["world"], rtol=1e-5)
assert abs(sum(viz.loss_contributions(parts, weights.world, weights.flow).values()) - float(loss)) < 1e-3 * float(loss)

# %% [markdown]
# ## 3. The objective term by term, in readable code (Sec. 3.5.3, Eq. 39–53)
#
# `losses.py` computes every term in one vectorized, masked pass. `v2xwam_lite.reference` writes each
# term out the way the paper does, and its tests check it against `losses.py`. Here we print the short
# ones and recompute every group on the batch above.
#
# **Planning: winner-takes-all (Eq. 39–42).** Each candidate $k$ is compared with the ground truth
# $\mathbf{P}^\star$ at the anchor horizons $\mathcal{A}$ (1, 2 and 3 s):
#
# $$\mathcal{C}(\hat{\mathbf{P}}^{(k)}, \mathbf{P}^\star) = \frac{\sum_{j\in\mathcal{A}} w^a_j\,
# \ell_{SL1}(\hat{\mathbf{p}}^{(k)}_j, \mathbf{p}^\star_j)}{\sum_{j\in\mathcal{A}} w^a_j} + \lambda_e
# \big\|\hat{\mathbf{p}}^{(k)}_{j_{max}} - \mathbf{p}^\star_{j_{max}}\big\|_2 \quad\text{(Eq. 39)},
# \qquad k^\dagger = \arg\min_k \mathcal{C}(\hat{\mathbf{P}}^{(k)}, \mathbf{P}^\star) \quad\text{(Eq. 40)}$$
#
# $$\mathcal{L}_{plan} = \lambda_{best}\Phi_{traj}(\hat{\mathbf{P}}^{(k^\dagger)}, \mathbf{P}^\star)
# + \lambda_{top}\Phi_{traj}(\hat{\mathbf{P}}^{(k^*)}, \mathbf{P}^\star)
# + \lambda_{mode}\,\mathrm{CE}(\boldsymbol\ell, k^\dagger) + \lambda_{act}\,\mathrm{SL1}(\hat{\mathbf{A}}, \mathbf{A}^\star)
# + \mathcal{R}_{plan} \quad\text{(Eq. 42)}$$
#
# with the trajectory regression operator (Eq. 41) and the regularizer (Eq. 43)
#
# $$\Phi_{traj}(\hat{\mathbf{P}}, \mathbf{P}^\star) = \frac{1}{T}\sum_{\tau=1}^{T} w^d_\tau\,\ell_{SL1}(\hat{\mathbf{p}}_\tau, \mathbf{p}^\star_\tau)
# + \frac{\sum_{j\in\mathcal{A}} w^a_j \|\hat{\mathbf{p}}_j - \mathbf{p}^\star_j\|_2}{\sum_{j\in\mathcal{A}} w^a_j},$$
#
# $$\mathcal{R}_{plan} = \lambda_{tail}\,\mathrm{MeanTop}_q\big(\|\hat{\mathbf{p}}^{(k^*)}_{j_{max}} - \mathbf{p}^\star_{j_{max}}\|_2\big)
# + \lambda_{prog}\big[\mathrm{SL1}(\|\Delta\hat{\mathbf{P}}\|_2, \|\Delta\mathbf{P}^\star\|_2) + \tfrac12\mathrm{SL1}(\hat{\mathbf{D}}, \mathbf{D}^\star)\big]
# + \lambda_{smooth}\big(\mathrm{Mean}\|\Delta^2\hat{\mathbf{P}}\|_1 + \tfrac14\mathrm{Mean}\|\Delta^3\hat{\mathbf{P}}\|_1\big)
# + \lambda_{div}\,\mathcal{R}_{div},$$
#
# where $\mathcal{R}_{div}$ is a hinge on the endpoint separation of the modes below the margin $m_{div}$.
#
# Only the winner $k^\dagger$ is regressed, and the mode logits $\boldsymbol\ell$ learn to pick it. A
# candidate that never wins gets no regression gradient at all: that is how modes stay unused or
# collapse onto one another (`python -m v2xwam_lite evaluate` reports how often each mode is selected).

# %%
from v2xwam_lite import reference
from v2xwam_lite.notebooks import show_code

print(show_code(reference.matching_cost))
print(show_code(reference.wta_planning_terms))

# %%
cost = reference.matching_cost(out["modes"], batch["traj"], weights)  # (B, K)
wta = reference.wta_planning_terms(out, batch, weights)
for b, name in enumerate(COMMANDS[c] for c in picks):
    print(f"{name:8s} C per mode: " + " ".join(f"{c:5.2f}" for c in cost[b].tolist())
          + f"  -> winner k+ = {int(wta['k_best'][b])}, selected k* = {int(out['mode_index'][b])}")
assert torch.equal(wta["k_best"], cost.argmin(1))
assert torch.allclose(weights.best * wta["best"], parts["plan_best"], rtol=1e-4)
assert torch.allclose(weights.mode * wta["mode"], parts["plan_mode"], rtol=1e-4)

# %% [markdown]
# **Safety (Eq. 44–45)** acts on the refined plan $\hat{\mathbf{P}}$ and charges only the collision risk
# and off-road cost it adds beyond the logged trajectory's,
#
# $$c_b = \frac{\sum_{j\in\mathcal{A}} w^a_j\big[(r_{b,j}(\hat{\mathbf{P}}) - r_{b,j}(\mathbf{P}^\star))_+ + \lambda_{abs}\, r_{b,j}(\hat{\mathbf{P}})\,
# \mathbb{I}(r_{b,j}(\mathbf{P}^\star) < \delta_c)\big]}{\sum_{j\in\mathcal{A}} w^a_j} \quad\text{(Eq. 44)},$$
#
# $$\mathcal{L}_{safe} = \lambda_{col}\Big[\frac{1}{2B}\sum_b c_b + \tfrac12\mathrm{MeanTop}_{q_c}(\{c_b\})\Big]
# + \lambda_{road}\frac{1}{BTS}\sum_{b,\tau,s}\big[(d_{b,\tau,s}(\hat{\mathbf{P}}) - d_{b,\tau,s}(\mathbf{P}^\star))_+
# + \lambda^r_{abs}\, d_{b,\tau,s}(\hat{\mathbf{P}})\,\mathbb{I}(d_{b,\tau,s}(\mathbf{P}^\star) < \delta_r)\big] \quad\text{(Eq. 45)},$$
#
# with $r$ a soft oriented-box collision risk against the future agents and $d$ the off-road cost of
# three points across the car.
#
# **Occupancy (Eq. 46–48).** One criterion for the final, the direct and the present occupancy,
# $\Phi_{occ} = \mathrm{HBCE} + \lambda_{Tv}\,\mathrm{Tv}$ (Eq. 46), with the Tversky term
# $\mathrm{Tv} = 1 - \frac{TP + \epsilon}{TP + \alpha_{Tv} FP + \beta_{Tv} FN + \epsilon}$ (Eq. 47), so that
#
# $$\mathcal{L}_{occ} = \Phi_{occ}(\hat{\mathbf{O}}, \mathbf{O}^\star) + \lambda_{dir}\Phi_{occ}(\hat{\mathbf{O}}^{dir}, \mathbf{O}^\star)
# + \lambda_{pres}\Phi_{occ}(\hat{\mathbf{O}}^{pres}, \mathbf{O}^{\star,pres}) \quad\text{(Eq. 48)}.$$
#
# The
# paper names HBCE without defining it; the library's choice is the mean of the hardest 25 % of the
# cells' BCE, occupied cells weighted 2:

# %%
print(show_code(reference.tversky))
print(show_code(reference.hbce))

# %% [markdown]
# **Flow (Eq. 49–51).** Flow is regressed only on the cells of matched actors ($\Gamma$), with the local
# error $e_{flow} = \sum_{d\in\{x,y\}}\ell_{SL1}(\hat V_d, V^\star_d) + \lambda_{EPE}\|\hat{\mathbf{V}} - \mathbf{V}^\star\|_2$
# (Eq. 49); a motion logit $z$ learns the soft target $m^\star = \mathrm{clip}((\|\mathbf{V}^\star\|_2 - \delta_m)/s_m, 0, 1)$
# (Eq. 50); and the background $\bar\Gamma$ is pushed towards zero motion:
#
# $$\mathcal{L}_{flow} = \frac{\sum \omega_\tau\Gamma_\tau e_{flow}}{\sum \omega_\tau\Gamma_\tau + \epsilon}
# + \lambda_{mot}\Big[\frac{\sum \omega_\tau\Gamma_\tau \mathrm{BCE}(z_\tau, m^\star_\tau)}{\sum \omega_\tau\Gamma_\tau + \epsilon}
# + \lambda_{bg}\frac{\sum \bar\Gamma_\tau \mathrm{BCE}(z_\tau, 0)}{\sum\bar\Gamma_\tau + \epsilon}\Big]
# + \lambda_{bg}\frac{\sum \bar\Gamma_\tau \|\hat{\mathbf{V}}_\tau\|_2}{\sum\bar\Gamma_\tau + \epsilon} \quad\text{(Eq. 51)}.$$
#
# (The library's $\bar\Gamma$ leaves out horizons without a world annotation, where the paper's
# $1 - \Gamma$ would count them as background; `reference.flow_terms` documents both.) Then all of
# Eq. 42–53, recomputed from the readable terms, against the library's `total_loss`:

# %%
print(show_code(reference.motion_target))
terms = {**wta, **reference.other_planning_terms(out, batch, weights),
         **reference.safety_terms(out, batch, grid, weights), **reference.occupancy_terms(out, batch, weights),
         **reference.flow_terms(out, batch, weights)}
readable = reference.total_objective(terms, weights)
for group in ("plan", "safe", "occ", "flow", "world", "total"):
    library = float(loss if group == "total" else parts[group])
    print(f"{group:5s} readable {float(readable[group]):8.4f}   library {library:8.4f}")
assert batch["traj_valid"].all()  # the readable terms are the unmasked form
for group in ("plan", "safe", "occ", "flow", "world"):
    assert torch.allclose(readable[group], parts[group], rtol=1e-4, atol=1e-6), group
assert torch.allclose(readable["total"], loss, rtol=1e-4)

# %% [markdown]
# ## 4. Balancing planning and the world
#
# The share of each group in the total, and its contribution. The widget changes $\lambda_{world}$ and
# $\lambda_{flow}$; the group losses do not depend on them, so the new total is exact without rerunning
# the model.

# %%
fig, shares = loss_balance_figure(parts, weights.world, weights.flow)
display(fig)
print("shares of the total:", ", ".join(f"{g} {100 * shares[g]:.1f} %" for g in viz.LOSS_GROUPS))
_, doubled = loss_balance_figure(parts, 2 * weights.world, weights.flow)
top = max(viz.LOSS_GROUPS, key=lambda g: shares[g])
print(f"what to see: the largest bar is {top} ({100 * shares[top]:.1f} %); the world terms (occ + flow) hold "
      f"{100 * (shares['occ'] + shares['flow']):.1f} % of the total, and doubling lambda_world would raise that "
      f"to {100 * (doubled['occ'] + doubled['flow']):.1f} %")

# %% [markdown]
# What the widget's $\lambda_{world}$ slider does, shown at two values without a kernel: the Table 1
# value (above) and twice it (below).

# %%
fig2, doubled = loss_balance_figure(parts, 2 * weights.world, weights.flow)
display(fig2)
world_share = {w: 100 * (s["occ"] + s["flow"]) for w, s in ((weights.world, shares), (2 * weights.world, doubled))}
print(f"response: lambda_world {weights.world:g} -> {2 * weights.world:g} raises the total from {shares['total']:.3f} "
      f"to {doubled['total']:.3f} and the world share from {world_share[weights.world]:.1f} % to "
      f"{world_share[2 * weights.world]:.1f} %; plan falls from {100 * shares['plan']:.1f} % to "
      f"{100 * doubled['plan']:.1f} %")
assert doubled["total"] > shares["total"] and world_share[2 * weights.world] > world_share[weights.world]

# %%
# NBVAL_IGNORE_OUTPUT
loss_balance_explorer(parts, weights.world, weights.flow)

# %% [markdown]
# ## 5. A short training run (Sec. 4.1.2)
#
# `Trainer` is the recipe of the paper: AdamW with a separate world-model group (learning rate x1.25,
# weight decay 5e-4), linear warm-up over the first 6 % of the steps then cosine decay, gradient clipping
# at 2.0, an EMA of the weights, the Sec. 4.1.2 augmentations, and checkpoints with every piece of state
# needed for a bit-exact resume. The real recipe is `python -m v2xwam_lite train --data ...`.
#
# Here we train the `tiny` preset (a 32 x 32 grid) for 30 steps on four training samples, with a higher
# learning rate (1e-3) than the paper's 2e-4. This is the classic first check of a training loop: it must
# be able to fit a handful of samples. It is not a useful model. Everything is seeded, so on the same
# machine the run repeats exactly; the progress bar is off (`TQDM_DISABLE`, set by `setup()`).

# %%
tiny = ModelConfig.tiny()
train_set = open_dataset("train", tiny)
few = [train_set[i] for i in range(0, len(train_set), len(train_set) // 4)][:4]
recipe = TrainConfig(batch_size=4, lr=1e-3, max_steps=30, log_every=1, seed=0)
with tempfile.TemporaryDirectory() as run_dir:
    trainer = Trainer(tiny, recipe, few, None, run_dir, progress=False)
    summary = trainer.fit()
    rows = trainer.train_log.rows()  # the run's train_log.jsonl, one row per step
    again = Trainer(tiny, recipe, few, None, run_dir + "/again", progress=False)
    again.fit(stop_after=3)
    rows_again = again.train_log.rows()
print(f"{summary['step']} optimizer steps, {summary['epoch']} epochs of {len(few)} samples")
for r in rows[::6] + rows[-1:]:
    print(f"step {r['step']:2d}: loss {r['loss']:.3f} (plan {r['plan']:.3f}, safe {r['safe']:.3f}, "
          f"world {r['world']:.3f}), lr {r['lr']:.2e}")

# %% [markdown]
# Checks: a second trainer with the same seed repeats the first steps bit for bit, and the loss falls.

# %%
assert [r["loss"] for r in rows_again] == [r["loss"] for r in rows[:3]]
first, last = (sum(r["loss"] for r in part) / len(part) for part in (rows[:5], rows[-5:]))
assert last < 0.9 * first, "30 steps on four samples lower the loss"
print(f"mean loss of the first five steps {first:.3f}, of the last five {last:.3f}")
for group in ("plan", "safe", "world"):
    a, b = (sum(r[group] for r in part) / len(part) for part in (rows[:5], rows[-5:]))
    print(f"{group:5s}: {a:.3f} -> {b:.3f}" + (f" ({100 * (b - a) / a:+.0f} %)" if a > 1e-3 else ""))

# %%
safe_max = max(r["safe"] for r in rows)
fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
viz.training_curves(ax[0], rows, keys=("loss",))
viz.training_curves(ax[1], rows, keys=("plan", "world"))
for a in ax:
    a.set_ylabel("loss (dimensionless)")
    a.set_ylim(bottom=0)
ax[0].set_title("total loss", fontsize=9)
ax[1].set_title(f"plan and world groups (safe, at most {safe_max:.1e}, not drawn)", fontsize=9)
fig.tight_layout()
plt.show()
drops = {g: sum(r[g] for r in rows[:5]) / 5 - sum(r[g] for r in rows[-5:]) / 5 for g in ("plan", "safe", "world")}
print(f"what to see: the total falls from {rows[0]['loss']:.2f} to {rows[-1]['loss']:.2f} over {len(rows)} steps; "
      f"the group that falls most is {max(drops, key=drops.get)} ({max(drops.values()):.2f}, first five steps against "
      f"the last five); world ends at {rows[-1]['world']:.2f}; safe never exceeds {safe_max:.1e}")

# %% [markdown]
# ## 6. Evaluation: the shipped checkpoint against the baselines (Sec. 4.1.3, Tables 2 and 3)
#
# `evaluate_model` runs the model and three training-free baselines over the validation split with one
# metric implementation (`metrics.py`): L2 error averaged from now up to each horizon, collision rate
# against the future vehicles (collisions the true path also has are excluded), occupied IoU at the
# 0.30 threshold, dynamic-flow end-point error, and the transmission cost in bytes per second. The
# baselines: the constant-velocity plan (the planner's own prior with $\rho = 1$), the present occupancy
# held still, and the present vehicles moved by their current velocity.
#
# **The two world baselines read the ground truth.** "Present held" copies the true present occupancy
# (`occ_present`, rasterised from the cooperative labels, occluded actors included) and "extrapolated"
# moves the true present boxes by their true velocities (`agents_present`). They know every actor's
# box now, which the model has to infer from two LiDAR sweeps; they are oracles of the present, and
# beating them is harder than beating a baseline that sees only the sensors. The constant-velocity plan
# reads the ego's own velocity (`ego_state`), an input the model has too.
#
# Each table has two groups. The first is measured here, on the synthetic benchmark. The second holds the
# numbers the paper's authors report on real V2X-Seq-SPD: copied from the paper, never measured here,
# and not comparable with the first group (other data, another scale of model and training).

# %%
loader = DataLoader(open_dataset("val", cfg), batch_size=8, shuffle=False, collate_fn=collate)
result = evaluate_model(model, loader, cfg, label="V2X-WAM, lite preset (ours, EMA)",
                        data_label="synthetic benchmark (validation split)")
print(table_markdown(result["planning"]))
print(table_markdown(result["world"]))

# %%
m = result["metrics"]
assert result["samples"] == len(loader.dataset)
assert m["model"]["bytes_per_s"] == 2 * 49_200 == 98_400  # 12 x 64 x 64 INT8 + 12 float32 scales at 2 Hz
groups = [g["name"] for g in result["planning"]["groups"]]
assert groups[0].startswith("Measured here") and "not measured here" in groups[1]
assert all(0.0 <= m[k]["iou_avg"] <= 100.0 for k in ("model", "hold", "extrapolate"))
held = hold_present_occupancy(batch, cfg)["occ"]  # (B, T, X, Y): the true present at every step
assert all(torch.equal(held[:, t], batch["occ_present"].float()) for t in range(cfg.horizon))
print(f"the held baseline is the true present occupancy at every step ({int(batch['occ_present'].sum())} "
      f"occupied cells in the three samples above)")

# %% [markdown]
# What the shipped model does on this split, computed from the tables (synthetic benchmark):

# %%
ratio = m["model"]["l2_avg"] / m["cv"]["l2_avg"]
print(f"* planning: avg L2 {m['model']['l2_avg']:.2f} m, {ratio:.2f} x the constant-velocity planner's "
      f"{m['cv']['l2_avg']:.2f} m; collisions {m['model']['collision_avg']:.2f} % against "
      f"{m['cv']['collision_avg']:.2f} %")
for key, name in (("hold", "holding the present occupancy"), ("extrapolate", "velocity extrapolation")):
    side = "above" if m["model"]["iou_avg"] > m[key]["iou_avg"] else "below"
    print(f"* the future world: occupied IoU {m['model']['iou_avg']:.1f} %, {side} {name} "
          f"({m[key]['iou_avg']:.1f} %, from the true present)")

# %%
fig, ax = plt.subplots(1, 2, figsize=(11, 3.4))
hz = ("1s", "2s", "3s")
for key, label in (("model", "V2X-WAM lite"), ("cv", "constant velocity")):
    ax[0].plot([1, 2, 3], [m[key][f"l2_{h}"] for h in hz], "o-", label=label)
for key, label in (("model", "V2X-WAM lite"), ("hold", "present held"), ("extrapolate", "extrapolated")):
    ax[1].plot([1, 2, 3], [m[key][f"iou_{h}"] for h in hz], "o-", label=label)
for a, name in zip(ax, ("L2 error (m)", "occupied IoU (%)")):
    a.set_xlabel("horizon (s)")
    a.set_ylabel(name)
    a.set_xticks([1, 2, 3])
    a.legend(fontsize=7)
fig.suptitle("measured on the synthetic benchmark (validation split)", fontsize=9)
fig.tight_layout()
plt.show()
below_cv = sum(m["model"][f"l2_{h}"] < m["cv"][f"l2_{h}"] for h in hz)
above_hold = sum(m["model"][f"iou_{h}"] > m["hold"][f"iou_{h}"] for h in hz)
above_extrap = sum(m["model"][f"iou_{h}"] > m["extrapolate"][f"iou_{h}"] for h in hz)
print(f"what to see: the model's L2 lies below constant velocity's at {below_cv} of 3 horizons; its IoU lies above "
      f"the held present occupancy at {above_hold} and above the extrapolation at {above_extrap} of 3 horizons")

# %% [markdown]
# ## Takeaways
#
# * The objective is planning + safety + $\lambda_{world}$ (occupancy + $\lambda_{flow}$ flow) (Eq. 53),
#   with the Table 1 weights; each term is a few readable lines (`v2xwam_lite.reference`).
# * Safety terms charge only the risk a plan adds beyond the logged trajectory's; Tversky weighs missed
#   occupied cells more than false alarms.
# * A training loop is first checked by fitting a handful of samples deterministically; a useful model
#   needs the long run described in `benchmarks/results/default_run/`.
# * Open-loop metrics compare the model with training-free baselines (constant velocity, occupancy held,
#   actors extrapolated) scored by the same code. The two world baselines read the ground truth of the
#   present (every actor's true box and velocity now), which the model must infer from its sensors.
#
# ## What we checked
#
# * `LossWeights()` is Table 1; every group of `total_loss` is the sum of its parts and the total is
#   $\mathcal{L}_{plan} + \mathcal{L}_{safe} + \lambda_{world}(\mathcal{L}_{occ} + \lambda_{flow}\mathcal{L}_{flow})$.
# * The `Trainer` run is deterministic (a second run repeats the first steps exactly) and its loss falls on
#   four samples; the printout says which groups fall, and by how much, in 30 steps.
# * The evaluation scores the model and the baselines on every validation sample with one metric code,
#   the transmission cost is 98,400 B/s, and the paper's numbers sit in their own, labelled group.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/09_training_evaluation.md`](solutions/09_training_evaluation.md).
#
# 1. Train the tiny model with `TrainConfig(lr=2e-4)` (the paper's value) for the same 30 steps: how
#    much of the drop in the loss is left?
# 2. Set $\lambda_{world} = 0$ with the widget: which share takes over? What would you expect of the
#    world metrics of a model trained that way?
# 3. On which horizon is the gap between the model and the constant-velocity baseline largest, and
#    which route commands contribute most to it (`samples_by_command`, notebook 05)?
