# %% [markdown]
# # 07 · Flow-guided occupancy transport
#
# **What this notebook teaches.** How V2X-WAM moves occupancy with its own predicted flow and mixes it
# with a direct prediction (paper Sec. 3.4, Eq. 32 (`eq:direct_occupancy`) to Eq. 35 (`eq:world_token`)):
#
# 1. differentiable BEV warping in metric units, on a box whose answer we know (with a widget);
# 2. a check on real targets: transporting the true occupancy with the true flow reproduces the true
#    occupancy on the actor's cells, and leaves a trail where it used to be;
# 3. direct, transported and mixed occupancy over the horizon, and the learned mixing weights
#    $\mu_\tau$, and which branch carries the running example's hidden car;
# 4. the world tokens that summarize each horizon for the refiner (notebook 08).
#
# **Prerequisites.** Notebook 06 (the world model up to the flow $\hat{\mathbf{V}}_\tau$).
#
# **Flow convention.** $\mathbf{V}_\tau(\mathbf{p})$, in metres $(dx, dy)$ of the current ego frame, lives
# at the cell $\mathbf{p}$ where a point is at step $\tau$ and points from where it was at $\tau - 1$.
# Backward warping $O^{tr}_\tau(\mathbf{p}) = O_{\tau-1}(\mathbf{p} - \mathbf{V}_\tau(\mathbf{p}))$ therefore
# moves occupancy forward by $+\mathbf{V}$.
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
from v2xwam_lite.config import OCC_THRESHOLD
from v2xwam_lite.contract import COMMANDS
from v2xwam_lite.data.raster import rasterize_boxes
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import occupied_iou
from v2xwam_lite.model.world import warp_bev
from v2xwam_lite import reference
from v2xwam_lite.notebooks import (actor_probability, batch_of, example_cells, load_default_model, moving_actor,
                                   open_dataset, running_example_run, samples_by_command, show_code)
from v2xwam_lite.widgets import constant_flow, field_centroid, warp_explorer, warp_figure, world_features

# %% [markdown]
# ## 1. Bilinear warping in metric units (Eq. 33 `eq:flow_transport`)
#
# $$\hat{\mathbf{O}}^{tr}_\tau = \mathcal{W}\big(\mathrm{sg}(\hat{\mathbf{O}}_{\tau-1}), \hat{\mathbf{V}}_\tau\big)$$
#
# $\mathcal{W}$ is `warp_bev`: it reads the previous map at $\mathbf{p} - \mathbf{V}(\mathbf{p})$ with
# bilinear interpolation. The flow is in metres; `BEVGrid.sampling_grid` turns metres into `grid_sample`
# coordinates, and the cells are not square (1.171875 m along x, 0.78125 m along y). A 4.5 m x 1.9 m car
# 20 m ahead, moved by exactly 3 cells forward and 2 cells to the right, lands exactly 3 and 2 cells
# away; moved by a fraction of a cell it is spread over neighbouring cells, keeping its mass and moving
# its centroid by exactly the flow.

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
car = torch.from_numpy(rasterize_boxes(np.array([[20.0, 5.0, 4.5, 1.9, 0.0]]), grid))  # (X, Y)
whole = warp_bev(car[None], constant_flow(grid, 3 * grid.dx, -2 * grid.dy), grid)[0]
assert torch.allclose(whole, torch.roll(car, shifts=(3, -2), dims=(0, 1)), atol=1e-5)
part = warp_bev(car[None], constant_flow(grid, 0.5, 0.3), grid)[0]
(x0, y0), (x1, y1) = field_centroid(car, grid), field_centroid(part, grid)
assert abs(float(part.sum()) - float(car.sum())) < 1e-3 and abs(x1 - x0 - 0.5) < 1e-4 and abs(y1 - y0 - 0.3) < 1e-4
print(f"cells {grid.dx:g} m x {grid.dy:g} m; the car covers {int(car.sum())} cells")
print(f"flow (0.50, 0.30) m: mass {float(car.sum()):.2f} -> {float(part.sum()):.2f} cells, "
      f"centroid moved by ({x1 - x0:.3f}, {y1 - y0:.3f}) m, {int((part > 0).sum())} cells touched")

# %% [markdown]
# `warp_bev` in readable form (`v2xwam_lite.reference`): each cell's centre in metres, moved back by the
# flow, converted to a continuous cell index (metres divided by the cell size, differently along x and
# y), then the bilinear weights of the four nearest cell centres; outside the map reads 0 (free space).
# The library does the same with one `grid_sample` call. The loop visits every cell, so we run it on
# a 16 x 16-cell window around the car, a grid of its own with the same cells.

# %%
print(show_code(reference.warp_bev))
i0, j0 = (int(k.min()) - 4 for k in torch.nonzero(car, as_tuple=True))  # window corner, cells
window = BEVGrid(grid.cfg.replace(x_min=grid.x_min + i0 * grid.dx, x_max=grid.x_min + (i0 + 16) * grid.dx,
                                  y_min=grid.y_min + j0 * grid.dy, y_max=grid.y_min + (j0 + 16) * grid.dy,
                                  nx=16, ny=16))
readable = reference.warp_bev(car[i0:i0 + 16, j0:j0 + 16], constant_flow(window, 0.5, 0.3)[0], window)
assert torch.allclose(readable, part[i0:i0 + 16, j0:j0 + 16], atol=1e-6)
assert abs(float(readable.sum()) - float(part.sum())) < 1e-3  # the whole moved car is inside the window

# %% [markdown]
# Whole cells: the car and its copy moved by (3 dx, -2 dy) = (3.52, -1.56) m.

# %%
fig, ax = plt.subplots(1, 2, figsize=(8.4, 4.2))
viz.occupancy_panel(ax[0], car, grid, title="$\\mathbf{O}_{prev}$")
viz.occupancy_panel(ax[1], whole, grid, gt=car, title="moved by 3 cells along x, -2 along y")
for a in ax:
    viz.zoom_bev(a, 20.0, 5.0, 8.0)
fig.tight_layout()
plt.show()
(wx, wy) = field_centroid(whole, grid)
print(f"what to see: the moved car is the same {int(whole.round().sum())} cells, its centroid moved by "
      f"({wx - x0:.2f}, {wy - y0:.2f}) m and no cell is blurred: {int(((whole > 1e-6) & (whole < 1 - 1e-6)).sum())} "
      "cells hold a fraction")

# %% [markdown]
# A fraction of a cell, (0.5, 0.3) m: bilinear interpolation spreads the car over its neighbours.

# %%
fig, stats = warp_figure(car, grid, 0.5, 0.3, center=(20.0, 5.0), radius=8.0)
display(fig)
print(f"what to see: the car's centroid moved by ({stats['shift'][0]:.2f}, {stats['shift'][1]:.2f}) m and its mass "
      f"went from {stats['mass_before']:.1f} to {stats['mass_after']:.1f} cells: blurred, not lost")

# %% [markdown]
# **Widget.** Move the car by any metric flow and read the centroid shift and the mass. Its two
# controls at a second value, the widget's start (dx, dy) = (2, 1) m, beside the (0.5, 0.3) m above:

# %%
fig2, stats2 = warp_figure(car, grid, 2.0, 1.0, center=(20.0, 5.0), radius=8.0)
display(fig2)
assert abs(stats2["shift"][0] - 2.0) < 1e-3 and abs(stats2["shift"][1] - 1.0) < 1e-3
blur = {v: int(((f > 1e-6) & (f < 1 - 1e-6)).sum()) for v, f in
        (((0.5, 0.3), part), ((2.0, 1.0), warp_bev(car[None], constant_flow(grid, 2.0, 1.0), grid)[0]))}
print(f"response ((dx, dy) = (0.5, 0.3) -> (2, 1) m): the centroid shift goes from ({stats['shift'][0]:.2f}, "
      f"{stats['shift'][1]:.2f}) to ({stats2['shift'][0]:.2f}, {stats2['shift'][1]:.2f}) m, exactly the flow; the "
      f"mass stays {stats2['mass_after']:.1f} cells; cells holding a fraction: {blur[(0.5, 0.3)]} -> {blur[(2.0, 1.0)]}")

# %%
# NBVAL_IGNORE_OUTPUT
warp_explorer(car, grid, center=(20.0, 5.0), radius=8.0)

# %% [markdown]
# ## 2. A check on real targets: the true flow transports the true occupancy
#
# We take three validation samples (route commands left, follow and right, as in notebook 05) and, at 2 s,
# the future vehicle whose target flow is longest. Warping the true occupancy at 1.5 s with the true
# flow at 2 s must reproduce the true occupancy at 2 s on that actor's cells. Warping with the opposite
# sign must not: it reads the previous map ahead of the actor instead of behind it.

# %%
picks = samples_by_command(cfg, commands=(1, 0, 2))
samples = [s for _, _, s in picks.values()]
step = 4  # 2 s
actors = [moving_actor(s, step, grid) for s in samples]
b = max((k for k in range(len(samples)) if actors[k] is not None), key=lambda k: actors[k]["speed"])
s, actor = samples[b], actors[b]
prev, target, flow = s["occ"][step - 2], s["occ"][step - 1], s["flow"][step - 1]  # O*_{tau-1}, O*_tau, V*_tau
moved = warp_bev(prev[None], flow[None], grid)[0]  # (X, Y)
wrong = warp_bev(prev[None], -flow[None], grid)[0]
cells = actor["cells"]


def iou_on(pred, gt, mask):
    """IoU of (pred >= 0.5) and (gt > 0.5) counted only on the cells of mask."""
    p, g = (pred >= 0.5) & mask, (gt > 0.5) & mask
    return float((p & g).sum()) / max(float((p | g).sum()), 1.0)


x, y = float(actor["box"][0]), float(actor["box"][1])
split, index, _ = list(picks.values())[b]
print(f"{split} sample {index}: actor at ({x:.1f}, {y:.1f}) m at 2 s, target flow {actor['speed']:.2f} m per step, "
      f"{int(cells.sum())} actor cells")
print(f"IoU on the actor cells: transported {iou_on(moved, target, cells):.3f}, "
      f"wrong sign {iou_on(wrong, target, cells):.3f}")
print(f"IoU over the whole grid: transported {iou_on(moved, target, torch.ones_like(cells)):.3f}")

# %%
assert iou_on(moved, target, cells) >= 0.8, "the true flow moves the actor onto its true cells"
assert float(moved[cells].mean()) >= 0.8
assert iou_on(wrong, target, cells) < iou_on(moved, target, cells)

# %% [markdown]
# On the actor's cells the transport is right. Over the whole grid it is not: the flow target lives
# only where an actor *is* at step $\tau$, so the cells it has just left keep $V = 0$ and copy their old
# occupancy, a trail behind every moving actor. Transport alone cannot empty a cell; the direct branch
# and the mixing weight $\mu_\tau$ of section 3 are what clear it.

# %%
fig, ax = plt.subplots(1, 3, figsize=(12, 4.4))
viz.flow_panel(ax[0], flow, grid, mask=s["flow_valid"][step - 1], stride=1, background=prev,
               title="O* at 1.5 s and V* at 2 s")
viz.occupancy_panel(ax[1], moved, grid, gt=target, title="W(O* 1.5 s, V* 2 s)")
viz.occupancy_panel(ax[2], target, grid, title="O* at 2 s")
for a in ax:
    viz.zoom_bev(a, x, y, 12.0)
fig.tight_layout()
plt.show()
trail = (moved >= 0.5) & (target <= 0.5)  # occupied after the warp, free in truth
assert int(trail.sum()) > 0, "transport alone leaves a trail"
print(f"what to see: the warped field (middle) covers the blue outline of the true 2 s occupancy on the actor's "
      f"{int(cells.sum())} cells, and leaves a trail of {int(trail.sum())} cells that hold occupancy the truth does "
      "not")

# %% [markdown]
# ## 3. Direct, transported and mixed occupancy (Eq. 32 `eq:direct_occupancy`, Eq. 34 `eq:occupancy_fusion`)
#
# $$\hat{\mathbf{O}}^{dir}_\tau = \sigma(\mathbf{L}^{dir}_\tau), \qquad
# \hat{\mathbf{O}}_\tau = \mu_\tau \hat{\mathbf{O}}^{dir}_\tau + (1 - \mu_\tau)\hat{\mathbf{O}}^{tr}_\tau, \qquad
# \mu_\tau = \sigma(\eta^{mix}_\tau)$$
#
# The recursion starts from a present-occupancy head, $\hat{\mathbf{O}}_0 = \hat{\mathbf{O}}^{pres}$, so
# $\hat{\mathbf{O}}^{tr}_1 = \mathcal{W}(\hat{\mathbf{O}}^{pres}, \hat{\mathbf{V}}_1)$. We recompute the
# whole chain from the model's outputs for the three samples.

# %%
batch = batch_of(samples)
with torch.no_grad():
    out = model(batch)
mu = out["mu_mix"]  # (T,)
assert torch.allclose(out["occ_direct"], torch.sigmoid(out["occ_direct_logits"]), atol=1e-6)
previous = torch.cat([out["occ_present"][:, None], out["occ"][:, :-1]], dim=1)  # O_{tau-1}, (B, T, X, Y)
for t in range(cfg.horizon):
    assert torch.allclose(out["occ_transport"][:, t], warp_bev(previous[:, t], out["flow"][:, t], grid), atol=1e-5)
mixed = mu[:, None, None] * out["occ_direct"] + (1 - mu[:, None, None]) * out["occ_transport"]
assert torch.allclose(mixed, out["occ"], atol=1e-6)
print("mu_tau (share of the direct branch):", " ".join(f"{v:.3f}" for v in mu.tolist()))

# %%
fig, ax = plt.subplots(figsize=(5.5, 3.2))
viz.mixing_weights(ax, mu, cfg.step_dt)
plt.show()
print(f"what to see: mu_tau goes from {float(mu[0]):.2f} at 0.5 s to {float(mu[-1]):.2f} at 5 s "
      f"({'rising' if mu[-1] > mu[0] else 'falling'}: the direct branch gets {'more' if mu[-1] > mu[0] else 'less'} "
      "weight further ahead)")

# %% [markdown]
# The three maps of the running example (notebook 01: a left turn whose logged path meets a car only
# the roadside unit sees) at 1, 2 and 3 s, with the true occupancy in blue, all nine panels zoomed
# onto the same window around the ego and that car.

# %%
val = open_dataset("val", cfg)
run = running_example_run(model, val)
ex, one, example = run["example"], run["out"], run["sample"]
fig, axes = plt.subplots(3, 3, figsize=(10, 10.5))
viz.occupancy_paths(axes, one["occ_direct"], one["occ_transport"], one["occ"], grid, cfg.report_steps,
                    gt=example["occ"], dt=cfg.step_dt, background=example["drivable"][0])
car_cells = np.any([example_cells(ex, grid, t) for t in range(cfg.report_steps[-1] + 1)], axis=0)  # now to 3 s
for a in axes.flat:
    viz.zoom_to_cells(a, car_cells, grid)  # the same window in every panel: the ego and the car
fig.tight_layout()
plt.show()
sample_iou = {name: occupied_iou(one[key][None], example["occ"][None], example["world_valid"][None], OCC_THRESHOLD,
                                 cfg.report_steps, cfg.step_dt)
              for name, key in (("direct", "occ_direct"), ("transported", "occ_transport"), ("mixed", "occ"))}
on_car = {name: actor_probability(one[key], ex, grid) for name, key in
          (("direct", "occ_direct"), ("transported", "occ_transport"), ("mixed", "occ"))}
print("what to see: on this sample the IoU at 1, 2, 3 s is "
      + "; ".join(f"{name} " + "/".join(f"{r[f'{s * cfg.step_dt:g}s']:.0f}" for s in cfg.report_steps)
                  for name, r in sample_iou.items()) + " %; the mean probability on the car's true cells at 1, 2, 3 s "
      + "; ".join(f"{name} " + "/".join(f"{p[s - 1]:.2f}" for s in cfg.report_steps) for name, p in on_car.items()))

# %% [markdown]
# How well does each branch match the true occupancy, horizon by horizon? Occupied IoU (threshold
# `v2xwam_lite.config.OCC_THRESHOLD`, counts summed over all samples of the validation split before
# dividing) of the direct, transported and mixed maps.

# %%
keys = {"direct": "occ_direct", "transported": "occ_transport", "mixed": "occ"}
print(f"occupied IoU at threshold {OCC_THRESHOLD:g}")
maps, targets, valid = {k: [] for k in keys}, [], []
with torch.no_grad():
    for start in range(0, len(val), 8):
        part_batch = batch_of([val[i] for i in range(start, min(start + 8, len(val)))])
        part_out = model(part_batch)
        for name, key in keys.items():
            maps[name].append(part_out[key])
        targets.append(part_batch["occ"])
        valid.append(part_batch["world_valid"])
steps = tuple(range(1, cfg.horizon + 1))
iou = {name: occupied_iou(torch.cat(maps[name]), torch.cat(targets), torch.cat(valid), OCC_THRESHOLD, steps,
                          cfg.step_dt) for name in keys}
for name, table in iou.items():
    print(f"{name:12s} IoU (%):", " ".join(f"{table[f'{s * cfg.step_dt:g}s']:5.1f}" for s in steps))
fig, ax = plt.subplots(figsize=(6, 3.4))
viz.horizon_profile(ax, [[table[f"{s * cfg.step_dt:g}s"] for s in steps] for table in iou.values()],
                    dt=cfg.step_dt, labels=list(iou), ylabel="occupied IoU (%)")
ax.set_ylim(0, 100)
ax.set_title(f"{len(val)} validation samples", fontsize=9)
plt.show()
at = {s: max(iou, key=lambda name: iou[name][f"{s * cfg.step_dt:g}s"]) for s in (steps[0], steps[-1])}
print(f"what to see: the mixed map goes from {iou['mixed'][f'{steps[0] * cfg.step_dt:g}s']:.1f} % at "
      f"{steps[0] * cfg.step_dt:g} s to {iou['mixed'][f'{steps[-1] * cfg.step_dt:g}s']:.1f} % at "
      f"{steps[-1] * cfg.step_dt:g} s; the highest line is {at[steps[0]]} at the first horizon and "
      f"{at[steps[-1]]} at the last")

# %% [markdown]
# What this trained model does with the two branches, computed from the numbers above:

# %%
wins = sum(iou["transported"][f"{s * cfg.step_dt:g}s"] > iou["direct"][f"{s * cfg.step_dt:g}s"] for s in steps)
print(f"* the learned mix gives the direct branch {float(mu[0]):.0%} of the weight at 0.5 s and "
      f"{float(mu[-1]):.0%} at 5 s: it leans on flow transport {'early' if mu[0] < mu[-1] else 'late'}")
print(f"* the transported map scores a higher IoU than the direct one at {wins} of the {len(steps)} horizons")

# %% [markdown]
# ### The running example: which branch carries the hidden car
#
# The running example (notebook 01): a car only the roadside unit sees, crossing the ego's turn. The
# transported branch can only move what the present-occupancy head put on the map; the direct
# branch can place the car anew at every step. The mean predicted occupancy on the car's true cells,
# per branch and step:

# %%
branch = {name: actor_probability(run["out"][key], ex, grid) for name, key in keys.items()}
print("step (s):      ", " ".join(f"{s * cfg.step_dt:5g}" for s in steps))
for name, p in branch.items():
    print(f"{name:14s}", " ".join(f"{v:5.2f}" for v in p))
mix_check = mu.numpy() * branch["direct"] + (1 - mu.numpy()) * branch["transported"]
assert np.allclose(mix_check, branch["mixed"], atol=1e-5)  # the mix is linear, so is its mean on the cells
carrier = ["transported" if t > d else "direct" for t, d in zip(branch["transported"], branch["direct"])]
print("-> the branch that holds more of the car, step by step:", ", ".join(carrier))

# %% [markdown]
# ## 4. World tokens (Eq. 35 `eq:world_token`)
#
# $$\mathbf{w}_\tau = f_w\Big(\tfrac12 \mathrm{GAP}\big(\mathbf{H}^o_\tau + \mathbf{H}^v_\tau\big)\Big), \qquad
# \mathbf{W} = [\mathbf{w}_1, \dots, \mathbf{w}_T]$$
#
# One d-dimensional token per horizon, pooled from the decoded occupancy and flow features of that
# horizon: a compact summary of the predicted consequence of the preliminary action, which the refiner
# reads in notebook 08.

# %%
with torch.no_grad():
    scene = model.scene(batch)
    feats = world_features(model.world, scene, out["traj_prelim"])
    pooled = 0.5 * (feats["H_o"] + feats["H_v"]).mean(dim=(2, 3))  # (B*T, Cd) GAP over the grid
    tokens = model.world.f_w(pooled).unflatten(0, (len(samples), cfg.horizon))  # (B, T, d)
assert torch.allclose(tokens, out["world_tokens"], atol=1e-5)
norms = out["world_tokens"].norm(dim=-1)  # (B, T)
print(f"world tokens W {tuple(out['world_tokens'].shape)}")
for name, row in zip((COMMANDS[c] for c in picks), norms):
    print(f"{name:8s}: |w_tau| at 1, 2, 3 s = " + ", ".join(f"{row[s - 1]:.2f}" for s in cfg.report_steps))

# %% [markdown]
# ## Takeaways
#
# * Flow transport warps the previous occupancy by the predicted flow in metres (Eq. 33); whole-cell flows
#   move a map exactly, fractional ones spread it bilinearly and keep its mass.
# * The final occupancy mixes the transported and the directly decoded occupancy with learned per-horizon
#   weights $\mu_\tau$ (Eq. 34).
# * World tokens (Eq. 35) summarize each predicted horizon for the refiner.
#
# ## What we checked
#
# * `warp_bev` moves a map by exactly the metric flow: whole cells exactly, fractions of a cell with the
#   mass kept and the centroid moved by the flow.
# * On real targets, the true flow transports the true occupancy onto the actor's true cells (IoU at
#   least 0.8 there); the opposite sign does worse; over the whole grid a trail stays behind.
# * The model's transported occupancy is the recursive warp of its own previous occupancy, starting from
#   the present-occupancy head, and its final occupancy is the $\mu_\tau$ mixture of the two branches.
# * The world tokens are $f_w$ of the pooled decoded features.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/07_flow_transport.md`](solutions/07_flow_transport.md).
#
# 1. Warp the true occupancy recursively from the present (`s["occ_present"]`) with the true flow for
#    all ten steps: how does the whole-grid IoU with `s["occ"]` fall with the horizon, and why?
# 2. Set all $\mu_\tau$ to 1 (direct only) and to 0 (transport only) and recompute the mixed IoU table
#    from `out["occ_direct"]` and a recursive transport.
# 3. With the widget, move the car by half a cell along x and along y: which direction spreads it more,
#    and what does that have to do with the cell sizes?
