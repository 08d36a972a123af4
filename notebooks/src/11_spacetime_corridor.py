# %% [markdown]
# # 11 · The space-time corridor: what the roadside message adds to the predicted future
#
# **What this notebook teaches.** The controlled analysis of paper Sec. 4.5.2 (Fig. 5):
#
# 1. the controlled comparison: ONE trained model and ONE preliminary action, with the decoded
#    roadside message entering the world branch, and with it muted there only;
# 2. the road-aligned corridor built from the nearest HD-map lane tangent, and its space-time image;
# 3. how we choose the samples where the roadside unit (RSU) sees traffic the ego does not, from the
#    data alone;
# 4. the two conditions side by side, and one number over the validation split;
# 5. a widget to pick the sample and the lane.
#
# **Prerequisites.** Notebooks 01 (the forward pass), 04 (the fused features $\mathbf{F}^w$, $\mathbf{F}^h$)
# and 06 (the world model).
#
# **Frames.** Everything is in the current ego frame: x forward, y left, metres; BEV panels are drawn
# forward-up.
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and our CPU-trained lite model, not from the paper's real
# > V2X-Seq-SPD data. The paper shows Fig. 5 qualitatively and gives no number for it.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display

from v2xwam_lite import viz
from v2xwam_lite.config import OCC_THRESHOLD
from v2xwam_lite.corridor import (corridor_bins, describe_effect, muted_comparison, muted_message_outputs,
                                  rsu_corridor_choices, rsu_only_boxes, sample_corridor, sample_iou, sample_lanes,
                                  select_rsu_corridors)
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import OccupiedIoUAccumulator
from v2xwam_lite.notebooks import load_default_model, open_dataset
from v2xwam_lite.widgets import corridor_explorer, corridor_figure, draw_corridor_row

# %% [markdown]
# ## 1. The controlled comparison (Sec. 4.5.2)
#
# The roadside message reaches the world model through the two spatial features built from the
# effective message $\widetilde{\mathbf{C}}^i = \kappa_t \mathbf{R}_{spa} \odot \mathbf{C}^d$ (notebook 04):
#
# $$\mathbf{F}^w = f_{geo}\big([\mathbf{G}^e; \widetilde{\mathbf{C}}^i]\big) + \alpha_w \mathbf{F}^c
# \quad \text{(Eq. 14)}, \qquad
# \mathbf{F}^h = \mathrm{GELU}\big(W_e\, \mathbf{h}^e + \mathrm{up}(W_c \widetilde{\mathbf{C}}^i + W_w \mathbf{F}^w)\big).$$
#
# `model(batch, mute_world_message=True)` sets $\widetilde{\mathbf{C}}^i = 0$ in these two places
# only. The scene latents $\mathbf{Z}$ keep the message, so the planner, the preliminary plan
# $\hat{\mathbf{P}}^{(0)}$ and its actions $\hat{\mathbf{A}}$ are the same in both conditions: the
# world model imagines the future of the same prospective action, once without the roadside message
# entering its spatial features. (The message still reaches it indirectly, through
# $\alpha_w \mathbf{F}^c$ and the pooled latent $\bar{\mathbf{z}}$; what is muted is the decoded
# message entering the world branch, as in the paper.) The refined plan may differ, because the
# refiner reads the world tokens.
#
# `muted_message_outputs` runs both conditions on every validation sample.

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
ds = open_dataset("val", cfg)
runs = muted_message_outputs(model, ds)
steps = runs["steps"]
print(f"validation samples: {len(runs['indices'])}, with a roadside message: {int(runs['infra_valid'].sum())}")
print(f"horizons of the space-time view: {', '.join(f'{s * cfg.step_dt:g} s' for s in steps)} (steps {steps})")

# %% [markdown]
# What must hold by construction: the same preliminary plan and actions in both conditions, bit for
# bit. What changes is the predicted future; how much it changes is measured below, not assumed.

# %%
assert np.array_equal(runs["traj_prelim_full"], runs["traj_prelim_muted"])
occ_change = np.abs(runs["occ_full"] - runs["occ_muted"])[:, [s - 1 for s in steps]]
refined_change = np.linalg.norm(runs["traj_full"] - runs["traj_muted"], axis=-1)
print(f"preliminary plans identical in all {len(runs['indices'])} samples")
print(f"largest change of a predicted occupancy probability (0.5-3 s): {occ_change.max():.3f}")
print(f"largest change of a refined waypoint: {refined_change.max():.3f} m")

# %% [markdown]
# ## 2. The corridor and its space-time image
#
# As the paper builds it: take the lane centreline point $\mathbf{o}$ nearest an anchor $\mathbf{a}$
# (here the ego, $\mathbf{a} = \mathbf{0}$) among the lanes of the sample's HD map, in the current ego
# frame, and the lane's direction of travel $\mathbf{t}$ there (normal $\mathbf{n}$, to the left). A
# native BEV cell with centre $\mathbf{c}$ has the signed longitudinal and lateral coordinates
#
# $$s = (\mathbf{c} - \mathbf{o}) \cdot \mathbf{t}, \qquad \ell = (\mathbf{c} - \mathbf{o}) \cdot \mathbf{n},$$
#
# and lies in the corridor when $|\ell| \le w/2$ and $-L \le s < L$, with $w$ = 6 m and $L$ = 40 m
# (paper). It falls in the longitudinal bin $k = \lfloor (s + L) / \Delta s \rfloor$; we take
# $\Delta s$ = 2 m (the paper does not give it; it exceeds the grid's largest cell pitch, 1.17 m, so
# every bin holds cells at any orientation). The space-time image and its ground truth are
#
# $$S_{\tau, k} = \max_{\mathbf{c} \in \text{bin } k} \hat{O}_\tau(\mathbf{c}), \qquad
# G_{\tau, k} = \max_{\mathbf{c} \in \text{bin } k} O^*_\tau(\mathbf{c}), \qquad \tau \Delta t \in [0.5, 3.0] \text{ s}.$$
#
# Only the map and the anchor choose the corridor. `sample_corridor` reads the lanes of the sample's
# intersection map (`SPDLayout.map`) and places them in the ego frame with the drivable raster's
# world-to-ego transform; `corridor_bins` gives each cell its bin (-1 outside).

# %%
index = 0
lanes = sample_lanes(ds, index)
corridor = sample_corridor(ds, index)
bins = corridor_bins(corridor, grid)
print(f"sample {index}: {len(lanes)} lanes in map {ds.specs[index].map_name}; nearest to the ego: {corridor.lane_id}")
print(f"tangent point ({corridor.origin[0]:.2f}, {corridor.origin[1]:.2f}) m, "
      f"direction ({corridor.tangent[0]:.3f}, {corridor.tangent[1]:.3f}), {corridor.distance:.2f} m from the ego")
print(f"cells in the corridor: {int((bins >= 0).sum())} in {corridor.n_bins()} bins of 2 m")

# %%
cx, cy = grid.cell_centers_np()
s, l = corridor.coordinates(cx, cy)
inside = bins >= 0
assert corridor.n_bins() == 40 and (np.abs(l[inside]) <= 3.0).all() and (np.abs(s[inside]) <= 40.0).all()
assert np.array_equal(bins[inside], np.floor((s[inside] + 40.0) / 2.0).astype(int))

# %% [markdown]
# The cells of the corridor coloured by their bin, over the lanes of the map (grey; the chosen lane
# darker). Bin 0 is 40 m behind the tangent point, bin 39 40 m ahead of it along the lane.

# %%
fig, ax = plt.subplots(figsize=(5.5, 6))
for name, line in lanes.items():
    ax.plot(line[:, 1], line[:, 0], "-", color="0.3" if name == corridor.lane_id else "0.75", lw=1)
viz.bev_image(ax, np.where(bins >= 0, bins, np.nan), grid, cmap="viridis", vmin=0, vmax=39, colorbar=True,
              label="bin k", title=f"corridor bins, sample {index}, lane {corridor.lane_id}")
viz.corridor_outline(ax, corridor)
viz.ego_marker(ax)
plt.show()
print(f"what to see: the colour runs from bin 0 to bin {corridor.n_bins() - 1} along lane {corridor.lane_id}, "
      f"over the {int((bins >= 0).sum())} cells within 3 m of its tangent")

# %% [markdown]
# ## 3. Samples where the roadside unit sees traffic the ego does not
#
# The ego's own lane is the one traffic the ego sees best, so Fig. 5's corridors are where the RSU has
# the clearer view. We choose them by a rule on the data, never on the predictions: an actor is
# *roadside-only* when its current cooperative label has `veh_track_id == "-1"` and
# `inf_track_id != "-1"` (the vehicle side did not label it, the roadside did). For each sample and each
# through lane of its map, the lane's corridor is its tangent at its point nearest the ego (map only);
# we count the roadside-only actors whose centre lies in it now. Each sample keeps its lane with the
# most (ties: the lane nearest the ego), and the figure shows the two samples with the largest counts,
# one per sequence. The future occupancy the figure outlines and the predictions are not read.

# %%
choices = rsu_corridor_choices(ds, grid)
picks = select_rsu_corridors(ds, k=2, grid=grid)
with_rsu = [c for c in choices if c[2] > 0]
print(f"samples with a roadside-only actor in one of their lane corridors: {len(with_rsu)} of {len(choices)}")
for i, lane, n in picks:
    print(f"sample {i} (sequence {ds.specs[i].sequence}, map {ds.specs[i].map_name}): lane {lane}, "
          f"{n} roadside-only actor(s) in the corridor now")
assert len(picks) >= 2, "the validation split has two sequences with roadside-only traffic in a lane corridor"

# %% [markdown]
# ## 4. Muted and full, side by side (Fig. 5)
#
# Left: the corridor on the BEV with the roadside-only actors now (red boxes) and the true occupancy at
# 3 s (blue). Middle: the space-time image with the message muted in the world branch. Right: with
# the full cooperative message. Colour is the maximum predicted occupancy per 2 m bin; red outlines
# are the true occupied bins; grey bins lie outside the BEV grid. A car driving along the corridor
# draws a slanted band whose slope is its speed.

# %%
fig, axes = plt.subplots(len(picks), 3, figsize=(15, 4.4 * len(picks)),
                         gridspec_kw={"width_ratios": [1.0, 1.25, 1.45]})
rows = []
for row, (i, lane, _) in zip(axes, picks):
    n = list(runs["indices"]).index(i)
    info = draw_corridor_row(row, sample_corridor(ds, i, lane), sample_lanes(ds, i), grid, runs["occ_full"][n],
                             runs["occ_muted"][n], runs["gt"][n], steps, runs["world_valid"][n],
                             rsu_only_boxes(ds, i), cfg.step_dt)
    rows.append((i, lane, info))
fig.tight_layout()
plt.show()
print("what to see: how the middle (muted) and right (full message) panels differ on the red true bins; the IoUs "
      "below give the difference")

# %%
for i, lane, info in rows:
    print(f"sample {i}, lane {lane}: corridor IoU at {OCC_THRESHOLD:.2f} over 0.5-3 s: {info['iou_full']:.2f} % "
          f"with the message, {info['iou_muted']:.2f} % muted")

# %% [markdown]
# ## 5. Over the validation split
#
# One number per condition: the occupied IoU at threshold 0.30 (prediction $\ge$ 0.30 against true
# occupancy, Sec. 4.1.3), with intersections and unions summed over samples and the six horizons
# 0.5-3.0 s before dividing, in three regions:
#
# * **ego-lane corridor**: every sample's corridor from the lane nearest the ego (map and anchor only);
# * **roadside-only corridors**: the corridor chosen in section 3, for the samples with at least one
#   roadside-only actor in it;
# * **whole grid**: all cells.

# %%
empty = np.zeros(grid.shape, bool)
ego_masks = np.stack([corridor_bins(sample_corridor(ds, i), grid) >= 0 for i in runs["indices"]])
chosen = {i: lane for i, lane, _ in with_rsu}
rsu_masks = np.stack([corridor_bins(sample_corridor(ds, i, chosen[i]), grid) >= 0 if i in chosen else empty
                      for i in runs["indices"]])
ego_table, rsu_table = muted_comparison(runs, ego_masks), muted_comparison(runs, rsu_masks)
table = {"ego-lane corridor": ego_table["corridor"], "roadside-only corridors": rsu_table["corridor"],
         "whole grid": ego_table["grid"]}
print(f"{'region':26s}{'with message':>14s}{'muted':>10s}")
for region, v in table.items():
    print(f"{region:26s}{v['full']:13.2f}%{v['muted']:9.2f}%")

# %% [markdown]
# A check of the bookkeeping: over the whole grid, our per-step counts are the library's occupied-IoU
# accumulator's, step by step.

# %%
acc = OccupiedIoUAccumulator(steps, cfg.step_dt, threshold=OCC_THRESHOLD)
acc.update(runs["occ_full"], runs["gt"].astype(np.float32), runs["world_valid"])
per_sample = [sample_iou(runs, n, "full", ~empty) for n in range(len(runs["indices"]))]
inter, union = np.sum([c[0] for c in per_sample], 0), np.sum([c[1] for c in per_sample], 0)
assert np.allclose(inter, [acc.inter[s] for s in steps]) and np.allclose(union, [acc.union[s] for s in steps])
assert abs(100 * inter.sum() / union.sum() - table["whole grid"]["full"]) < 1e-9

# %% [markdown]
# What the numbers say, written from them (these sentences are computed, so they stay true when the
# notebook is regenerated with other weights or data):

# %%
for region, v in table.items():
    print(describe_effect(region, v["full"], v["muted"]))

# %% [markdown]
# The paper reports that restoring the message gives "stronger and more structured" occupancy along
# its corridors. Our numbers are for a small CPU-trained model on a small synthetic split: read them
# with that in mind. Two of the three regions pool only a few hundred cells per step, so a handful of
# cells moves the IoU by points.

# %% [markdown]
# ## 6. Widget: any sample, any lane
#
# The static figure shows the first chosen sample with the corridor of the lane nearest the ego, its
# own lane, for comparison with the roadside-only corridor above. The widget lets you pick any
# validation sample and any lane of its map ("nearest to the ego" is the paper's construction with the
# ego as anchor); the readout gives that sample's corridor IoU in both conditions.

# %%
i0 = picks[0][0]
n0 = list(runs["indices"]).index(i0)
fig, info = corridor_figure(sample_corridor(ds, i0), sample_lanes(ds, i0), grid, runs["occ_full"][n0],
                            runs["occ_muted"][n0], runs["gt"][n0], steps=steps, world_valid=runs["world_valid"][n0],
                            rsu_boxes=rsu_only_boxes(ds, i0), step_dt=cfg.step_dt)
display(fig)
gap = info["iou_full"] - info["iou_muted"]
print(f"what to see: sample {i0}, own lane: corridor IoU {info['iou_full']:.2f} % with the message, "
      f"{info['iou_muted']:.2f} % muted ("
      + ("the two rows agree" if abs(gap) < 0.005 else f"the message {'adds' if gap > 0 else 'costs'} {abs(gap):.2f} points")
      + f"); roadside-only actors in the corridor now: {info['rsu_in_corridor']}")

# %% [markdown]
# What the widget's lane menu does, shown at two values without a kernel: the same sample with the
# lane of the roadside-only corridor of section 3 (the widget's initial choice) instead of its own lane.

# %%
cor1 = sample_corridor(ds, i0, picks[0][1])
fig1, info1 = corridor_figure(cor1, sample_lanes(ds, i0), grid, runs["occ_full"][n0], runs["occ_muted"][n0],
                              runs["gt"][n0], steps=steps, world_valid=runs["world_valid"][n0],
                              rsu_boxes=rsu_only_boxes(ds, i0), step_dt=cfg.step_dt)
display(fig1)
own = sample_corridor(ds, i0).lane_id
print(f"response (lane {own} -> {cor1.lane_id}): roadside-only actors in the corridor now "
      f"{info['rsu_in_corridor']} -> {info1['rsu_in_corridor']}; corridor IoU with the message "
      f"{info['iou_full']:.2f} % -> {info1['iou_full']:.2f} %, muted {info['iou_muted']:.2f} % -> "
      f"{info1['iou_muted']:.2f} %")

# %%
# NBVAL_IGNORE_OUTPUT
corridor_explorer(ds, runs, grid, sample=i0, lane_id=picks[0][1], step_dt=cfg.step_dt)

# %% [markdown]
# ## Takeaways
#
# * The controlled comparison keeps one model and one preliminary action and mutes the roadside message in
#   the world branch only, so any change in the predicted future is the message's.
# * A road-aligned corridor turns the predicted occupancy along a lane into a space-time image: distance
#   along the lane against the future horizon.
# * The samples where the message should matter are chosen from the data alone: actors that the roadside
#   unit sees and the ego does not.
#
# ## What we checked
#
# * Muting the message in the world branch leaves the preliminary plan identical in every validation
#   sample (the planner reads the full cooperative scene); only the world branch's input changes.
# * Every cell of a corridor lies within 3 m of the lane tangent and 40 m of the tangent point, and
#   its bin is $\lfloor (s + 40) / 2 \rfloor$.
# * The samples and lanes of the figure are chosen from the map and the current labels only.
# * The whole-grid IoU counts agree with the library's occupied-IoU accumulator.
# * The unit tests (`tests/test_corridor.py`) check that a car driving along a straight lane at
#   constant speed, at any angle, draws a band of slope equal to its speed (within 10 %), and that cells
#   outside the corridor never contribute.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/11_spacetime_corridor.md`](solutions/11_spacetime_corridor.md).
#
# 1. Use the roadside unit as the anchor: `sample_corridor(ds, i, anchor_xy=...)` with the RSU position
#    (`ds.layout.infra_to_vehicle(spec.infra, spec.frame, spec.offset).t[:2]`). Which lane does it pick?
# 2. Estimate the speed of the car in one band from its slope, and compare it with the cooperative
#    labels of the next frames.
# 3. Recompute the table at thresholds 0.2 and 0.5 (`muted_comparison(..., threshold=...)`): does the
#    direction of the effect depend on the threshold?
# 4. Mute the message everywhere instead (set `batch["infra_valid"][:] = False`): the planner then changes
#    too. Why is that no longer a controlled comparison?
