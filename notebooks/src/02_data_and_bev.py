# %% [markdown]
# # 02 · Data and BEV encoding
#
# **What this notebook teaches.** How one cooperative sample is made and what the temporal BEV
# encoder does with it (paper Sec. 3.2.1):
#
# 1. the V2X-Seq-SPD folder layout that the one reader of `v2xwam_lite.data` understands;
# 2. the ego and roadside LiDAR point clouds brought into the current ego frame, and what the ego's
#    own sensor misses that the roadside unit (RSU) sees;
# 3. the three BEV channels (occupancy, maximum height, density);
# 4. the BEV history with its consecutive differences (Eq. 3 `eq:bev_difference`);
# 5. the local correlation volume between the two latest frames (Eq. 4 `eq:local_correlation`) and the
#    temporal feature it feeds (Eq. 5 `eq:temporal_feature`);
# 6. the running example's hidden car in both clouds: why only the RSU sees it.
#
# **Prerequisites.** Notebook 01. Frames: ego frame x forward, y left, metres; BEV tensors are indexed
# `[i, j]` with i along x and j along y; figures are drawn forward-up.
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout), not from the paper's real V2X-Seq-SPD data.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from v2xwam_lite import viz
from v2xwam_lite.data import points_to_bev
from v2xwam_lite.data.raster import box_id_raster
from v2xwam_lite.data.visibility import returns_in_boxes
from v2xwam_lite.geometry import BEVGrid, points_in_boxes_2d
from v2xwam_lite.model.encoder import bev_differences, displacements, local_correlation, temporal_bev_input
from v2xwam_lite import reference
from v2xwam_lite.notebooks import (above_ground, clouds_in_ego, data_root, ground_height, load_default_model,
                                   open_dataset, running_example, show_code)
from v2xwam_lite.widgets import correlation_explorer, correlation_figure, displacement_index

# %% [markdown]
# ## 1. The SPD layout
#
# A V2X-Seq-SPD folder has a `vehicle-side/` and an `infrastructure-side/` tree (point clouds in
# `velodyne/`, images, calibration, labels, and a `data_info.json` indexing every frame), a
# `cooperative/` tree (which vehicle frame is paired with which RSU frame, and the cooperative
# labels), the maps and the split file. Our simulator writes exactly this layout, so the same
# `SPDLayout` reader serves the real dataset.

# %%
ds = open_dataset("val")
layout = ds.layout
root = data_root()
for side in ("vehicle-side", "infrastructure-side", "cooperative"):
    print(f"{side + '/':22s}", sorted(p.name for p in (root / side).iterdir()))
print(f"frames: vehicle {len(layout.vehicle)}, infrastructure {len(layout.infra)}, "
      f"cooperative pairs {len(layout.pairs)}, sequences {len(layout.sequences())}")

# %%
frame = ds.specs[0].frame
record = layout.vehicle[frame]
print(f"vehicle frame {frame}: {record['pointcloud_path']}, sequence {record['sequence_id']}")
print("data_info keys:", ", ".join(sorted(record)))
pair = layout.pairs[frame]
print(f"paired RSU frame {pair.infrastructure_frame}, system_error_offset {pair.offset}")

# %% [markdown]
# ## 2. Both point clouds in the current ego frame
#
# The vehicle cloud is already in the ego LiDAR frame. An RSU point goes through the world frame and
# then the pair's `system_error_offset` $(\delta_x, \delta_y)$ is added in the vehicle frame:
#
# $$\mathbf{p}_{ego} = T_{world \to veh}\, T_{inf \to world}\, \mathbf{p}_{inf} + [\delta_x, \delta_y, 0]^\top .$$
#
# To see occlusion we count, for every labelled object, the returns of each sensor inside its box
# (above the ground). We pick the validation frame where the most objects are seen by the RSU only.

# %%
def visibility(spec, min_points=3):
    """Per labelled object: does the ego / the RSU have >= min_points returns above the ground in its box?"""
    ego, rsu = clouds_in_ego(ds, spec)
    boxes = ds.step_labels(spec, spec.frame).boxes
    ground = ground_height(ego)
    seen = [points_in_boxes_2d(p[:, 0], p[:, 1], *boxes.T).sum(0) >= min_points
            for p in (above_ground(ego, ground), above_ground(rsu, ground))]
    return tuple(seen)

paired = [s for s in ds.specs if s.infra is not None]
rsu_only = [int((~e & i).sum()) for e, i in map(visibility, paired)]
spec = paired[int(np.argmax(rsu_only))]
index = ds.specs.index(spec)
seen_ego, seen_rsu = visibility(spec)
boxes = ds.step_labels(spec, spec.frame).boxes
print(f"sample {index} (vehicle frame {spec.frame}): {len(boxes)} labelled objects")
print(f"seen by the ego: {seen_ego.sum()}, by the RSU: {seen_rsu.sum()}, "
      f"by the RSU only: {(~seen_ego & seen_rsu).sum()}")

# %%
ego_pts, rsu_pts = clouds_in_ego(ds, spec)
grid = BEVGrid()
fig, ax = plt.subplots(figsize=(7, 8))
viz.points_bev(ax, ego_pts, rsu_pts, grid, title="LiDAR returns in the ego frame")
viz.boxes_bev(ax, boxes[seen_ego], color="tab:blue", lw=1.2, label="seen by the ego")
viz.boxes_bev(ax, boxes[~seen_ego & seen_rsu], color="magenta", lw=2.0, label="seen by the RSU only")
viz.boxes_bev(ax, boxes[~seen_ego & ~seen_rsu], color="0.5", lw=1.0, label="seen by neither")
ax.legend(loc="upper right", fontsize=7, markerscale=12)
plt.show()
print(f"what to see: the {int((~seen_ego & seen_rsu).sum())} magenta boxes, where red RSU returns reach objects "
      f"that the blue ego returns do not ({len(ego_pts):,} ego and {len(rsu_pts):,} RSU points)")

# %%
assert (~seen_ego & seen_rsu).sum() >= 1, "the chosen frame shows an object only the roadside unit sees"

# %% [markdown]
# ## 3. The three BEV channels
#
# `points_to_bev` turns a cloud into a (3, 128, 128) raster on the BEV grid: channel 0 is 1 where any
# point falls in the cell; channel 1 the maximum height, normalized over the z range [-4, 4] m;
# channel 2 the log-normalized density $\log(1+n)/\log(1+n_{ref})$, clipped to 1 ($n_{ref} = 20$).
# The sample builder uses the same function, so we can compare with the sample's current ego frame.

# %%
sample = ds[index]
bev_now = points_to_bev(ego_pts, grid)  # (3, X, Y)
assert np.allclose(bev_now, sample["bev_ego"][-1].numpy())
fig, ax = plt.subplots(2, 3, figsize=(14, 9.5))
viz.bev_channels(ax[0], sample["bev_ego"][-1], grid)
viz.bev_channels(ax[1], sample["bev_inf"][-1], grid)
ax[0, 0].set_ylabel("ego LiDAR\nx (m, forward)")
ax[1, 0].set_ylabel("RSU LiDAR\nx (m, forward)")
fig.tight_layout()
plt.show()
hit = [int((sample[k][-1, 0] > 0).sum()) for k in ("bev_ego", "bev_inf")]
print(f"what to see: the ego's channels (top) and the RSU's (bottom) on one grid; {hit[0]:,} and {hit[1]:,} cells "
      "hold a return")

# %% [markdown]
# ## 4. History and consecutive differences (Eq. 3 `eq:bev_difference`)
#
# $$\Delta\mathbf{B}^a_j = \mathbf{B}^a_j - \mathbf{B}^a_{j-1}$$
#
# The history holds H = 4 frames, 0.5 s apart, all in the current ego frame, so a static object
# stays in place and a moving object leaves a red (new) and blue (vacated) pair in the differences.
# But the sensor moves too: the rings its beams draw on the road move with it, and walls come into
# and out of view. We measure below which of the two the differences mostly show. The encoder input
# is the channel concatenation of the frames and their differences.
#
# For motion we leave the occlusion example and take the validation sample with the most actors
# that move faster than 2 m/s and that the ego's LiDAR sees now (3 or more returns above the ground
# in the box). Speeds come from the cooperative labels of now and 0.5 s ago, matched by track id.

# %%
def ego_seen_movers(spec, min_speed=2.0):
    """Indices of the labelled actors moving faster than min_speed (m/s) that the ego sees now, and all speeds."""
    now, before = ds.step_labels(spec, spec.history[-1]), ds.step_labels(spec, spec.history[-2])
    was = dict(zip(before.tracks, before.boxes))
    speed = np.array([np.hypot(*(b[:2] - was[t][:2])) / 0.5 if t in was else np.nan
                      for t, b in zip(now.tracks, now.boxes)])
    ego = clouds_in_ego(ds, spec)[0]
    returns = returns_in_boxes(ego, now.boxes, ground_height(ego))
    on_grid = np.array([(box_id_raster(b[None], grid) >= 0).any() for b in now.boxes], bool)
    return np.flatnonzero((np.nan_to_num(speed) > min_speed) & (returns >= 3) & on_grid), speed

counts = [len(ego_seen_movers(s)[0]) for s in ds.specs]
index = int(np.argmax(counts))
spec, sample = ds.specs[index], ds[index]
ego_pts = clouds_in_ego(ds, spec)[0]
movers, speed = ego_seen_movers(spec)
print(f"sample {index}: {len(movers)} actors faster than 2 m/s that the ego sees "
      f"(the split's samples have {min(counts)} to {max(counts)})")
assert len(movers) >= 1

# %%
bev = sample["bev_ego"][None]  # (1, H, 3, X, Y)
diff = bev_differences(bev)  # (1, H-1, 3, X, Y)
assert torch.equal(diff[0, -1], bev[0, -1] - bev[0, -2])
x_in = temporal_bev_input(bev)
print(f"history {tuple(bev.shape[1:])} -> differences {tuple(diff.shape[1:])} -> encoder input {tuple(x_in.shape[1:])}")
changed = [(diff[0, j, 0] != 0).float().mean().item() for j in range(diff.shape[1])]
print("share of cells whose occupancy changed:", ", ".join(f"{c:.3f}" for c in changed))

# %%
fig, axes = plt.subplots(2, 4, figsize=(15, 8))
viz.bev_history(axes, sample["bev_ego"], grid, channel=0)
fig.tight_layout()
plt.show()
print("what to see: the red and blue of the bottom row; " + ", ".join(f"{100 * c:.1f} %" for c in changed)
      + " of the cells change from frame to frame (the next cells measure where)")

# %% [markdown]
# Where do the changes lie? The labelled boxes of now and of 0.5 s ago (the cooperative labels, matched
# by track id) tell us which actors moved and where. A cell counts as *above the ground* when its
# highest return lies more than 0.3 m above the road (channel 1, the normalized height).

# %%
now, before = ds.step_labels(spec, spec.history[-1]), ds.step_labels(spec, spec.history[-2])
was = dict(zip(before.tracks, before.boxes))
in_box = (box_id_raster(now.boxes, grid) >= 0) | (box_id_raster(before.boxes, grid) >= 0)
height_cut = (ground_height(ego_pts) + 0.3 + 4.0) / 8.0           # channel 1 maps z in [-4, 4] m to [0, 1]
changed_now = diff[0, -1, 0].numpy() != 0
above = ((bev[0, -1, 1] > height_cut) | (bev[0, -2, 1] > height_cut)).numpy()
print(f"changed cells between the two latest frames: {int(changed_now.sum())}; "
      f"above the ground: {int((changed_now & above).sum())}; inside an actor's box: {int((changed_now & in_box).sum())}")
share_box = (changed_now & in_box).sum() / max(changed_now.sum(), 1)
where = "outside" if share_box < 0.5 else "inside"
print(f"-> {100 * share_box:.1f} % of the changes lie in an actor's box: most lie {where} the actors' boxes"
      + (", in the moving sensor's view of the road and of static structure" if where == "outside" else ""))
assert (where == "outside") == (2 * (changed_now & in_box).sum() < changed_now.sum())

# %% [markdown]
# Zoomed onto the fastest of those actors: its box now (solid) and 0.5 s ago (dashed), over the raw
# difference (left) and over the difference of the above-ground cells only (right).

# %%
returns = returns_in_boxes(ego_pts, now.boxes, ground_height(ego_pts))
fast = int(movers[np.argmax(speed[movers])])
box_now, box_before = now.boxes[fast], was[now.tracks[fast]]
above_diff = ((bev[0, -1, 0] > 0) & (bev[0, -1, 1] > height_cut)).float() - \
             ((bev[0, -2, 0] > 0) & (bev[0, -2, 1] > height_cut)).float()
fig, ax = plt.subplots(1, 2, figsize=(9.5, 4.8))
for a, field, title in ((ax[0], diff[0, -1, 0], r"$\Delta B_t$ (occupancy)"),
                        (ax[1], above_diff, r"$\Delta B_t$, above-ground cells only")):
    viz.bev_image(a, field, grid, cmap="RdBu_r", vmin=-1, vmax=1, title=title, colorbar=a is ax[1],
                  label="new (+1) / vacated (-1)")
    viz.boxes_bev(a, box_now[None], color="k", lw=1.4, label="box now")
    viz.boxes_bev(a, box_before[None], color="0.45", lw=1.0, label="box 0.5 s ago", ls="--")
    viz.zoom_bev(a, float(box_now[0]), float(box_now[1]), 12.0)
ax[0].legend(loc="lower left", fontsize=7)
fig.tight_layout()
plt.show()
footprint = box_id_raster(np.stack([box_now, box_before]), grid) >= 0
print(f"what to see: a {now.types[fast]} at {speed[fast]:.1f} m/s with {int(returns[fast])} ego returns; "
      f"{int(changed_now[footprint].sum())} of the "
      f"{int(footprint.sum())} cells under its two boxes changed")

# %% [markdown]
# ## 5. Local correlation between the two latest frames (Eq. 4 `eq:local_correlation`)
#
# Each of the two latest BEV frames is encoded by a shared small network into $\mathbf{U}^-$ and
# $\mathbf{U}^+$ (64 x 64 cells, each 2 x 2 grid cells). For every location and every displacement
# $\boldsymbol\delta$ in a $(2r+1)^2$ window,
#
# $$\mathcal{K}^a(\mathbf{x}, \boldsymbol\delta) = \big\langle \mathcal{N}(\mathbf{U}^+_a(\mathbf{x})),
# \mathcal{N}(\mathbf{U}^-_a(\mathbf{x}+\boldsymbol\delta)) \big\rangle, \qquad \boldsymbol\delta \in \Omega,$$
#
# with $\mathcal{N}$ the channel-wise $\ell_2$ normalization. First a case whose answer we know: a
# feature vector at cell (5, 5) in $\mathbf{U}^-$ moves to cell (7, 6) in $\mathbf{U}^+$. At the new
# cell the correlation must peak, with value 1, at $\boldsymbol\delta = (-2, -1)$, pointing back to
# where the feature came from.

# %%
radius = 3
u_minus, u_plus = torch.zeros(1, 4, 16, 16), torch.zeros(1, 4, 16, 16)
v = torch.tensor([0.3, -1.0, 2.0, 0.5])
u_minus[0, :, 5, 5], u_plus[0, :, 7, 6] = v, v
k_toy = local_correlation(u_plus, u_minus, radius)  # (1, 49, 16, 16)
best = int(k_toy[0, :, 7, 6].argmax())
print(f"{k_toy.shape[1]} displacements; best at (7, 6): delta = {displacements(radius)[best]}, "
      f"K = {k_toy[0, best, 7, 6]:.3f}")
assert displacements(radius)[best] == (-2, -1) and abs(float(k_toy[0, best, 7, 6]) - 1.0) < 1e-6

# %% [markdown]
# Now with the trained model's per-frame encoder on our sample. In the ideal case
# $\mathcal{K}(\mathbf{x}, \mathbf{0})$ is high where the scene did not change, and at a moving
# actor the best displacement $\boldsymbol\delta^*(\mathbf{x}) = \arg\max_{\boldsymbol\delta}
# \mathcal{K}(\mathbf{x}, \boldsymbol\delta)$ points back to where its features were, so
# $-\boldsymbol\delta^*$ is its motion. We check below how far the trained features follow that.

# %%
model, cfg = load_default_model()
encoder = model.scene.agents.bev  # the temporal BEV encoder shared by both agents
with torch.no_grad():
    u = encoder.frame(sample["bev_ego"][-2:])  # (2, C_u, 64, 64): U^-, U^+
    corr = local_correlation(u[1:], u[:1], cfg.corr_radius)[0]  # ((2r+1)^2, 64, 64)
centre = displacements(cfg.corr_radius).index((0, 0))
print(f"U: {tuple(u.shape[1:])}, correlation volume: {tuple(corr.shape)}")
print(f"mean K at delta = 0: {corr[centre].mean():.3f}; "
      f"mean of the maximum over Omega: {corr.max(0).values.mean():.3f}")

# %% [markdown]
# The library computes $\mathcal{K}$ with a fused kernel and a hand-written backward pass
# (`model/encoder.py`). Written the way the equation reads, it is one loop over the displacements
# (`v2xwam_lite.reference`), and it gives the same volume:

# %%
print(show_code(reference.local_correlation))
with torch.no_grad():
    readable = reference.local_correlation(u[1:], u[:1], cfg.corr_radius)[0]
print(f"largest difference from the library's kernel: {float((readable - corr).abs().max()):.1e}")
assert torch.allclose(readable, corr, atol=1e-5)

# %% [markdown]
# The maximum over $\Omega$ is close to 1 almost everywhere (printed above): with 49 displacements,
# some shift of the previous frame always resembles the new one, so the maximum alone cannot single out
# motion. The best displacement and the drop of $\mathcal{K}(\mathbf{x}, \mathbf{0})$ are what to
# read. We compare the feature cells of the moving actors the ego sees (their boxes now, on the
# 64 x 64 feature grid) with the other cells that hold an above-ground return.

# %%
pitch = np.array([2 * grid.dx, 2 * grid.dy])                  # metres per feature cell (U is 64 x 64)
shifts = np.array(displacements(cfg.corr_radius))             # (49, 2) delta in feature cells
motion_m = -shifts[corr.argmax(0).numpy()] * pitch            # (64, 64, 2): -delta* in metres
k_zero = corr[centre].numpy()
feat = lambda m: m.reshape(64, 2, 64, 2).any(axis=(1, 3))     # noqa: E731  grid mask -> feature cells
mover64 = feat(box_id_raster(now.boxes[movers], grid) >= 0)
other64 = feat(above & ~in_box)
print(f"K(x, 0): {k_zero[mover64].mean():.2f} on the {int(mover64.sum())} feature cells of the {len(movers)} moving "
      f"actors the ego sees, {k_zero[other64].mean():.2f} on {int(other64.sum())} other above-ground cells")
reach = cfg.corr_radius * pitch                                # the window's half-size in metres (x, y)
errors, floors, outside = [], [], []
for n in movers:
    cells = feat(box_id_raster(now.boxes[n][None], grid) >= 0)
    est, true_move = motion_m[cells].mean(0), now.boxes[n, :2] - was[now.tracks[n]][:2]
    errors.append(np.linalg.norm(est - true_move))
    floors.append(np.linalg.norm(-shifts * pitch - true_move, axis=1).min())  # the best any delta in Omega can do
    outside.append(bool((np.abs(true_move) > reach).any()))
    print(f"  {now.types[n]:10s} {speed[n]:4.1f} m/s: mean -delta* ({est[0]:+.1f}, {est[1]:+.1f}) m, "
          f"true motion in 0.5 s ({true_move[0]:+.1f}, {true_move[1]:+.1f}) m, "
          f"{'outside' if outside[-1] else 'inside'} the window; off by {errors[-1]:.1f} m, "
          f"the best delta in Omega {floors[-1]:.1f} m")
lower = k_zero[mover64].mean() < k_zero[other64].mean()
print(f"-> K(x, 0) is {'lower' if lower else 'not lower'} on the moving actors than on the static scene; their mean "
      f"best displacement is {np.mean(errors):.1f} m from the true motion on average (one feature cell is "
      f"{pitch[0]:.2f} x {pitch[1]:.2f} m; the window reaches +-{reach[0]:.1f} m along x and "
      f"+-{reach[1]:.1f} m along y)")
print(f"-> the window: {sum(outside)} of the {len(movers)} moving actors moved farther in 0.5 s than it reaches, so "
      f"no delta in Omega matches them exactly; but the nearest delta comes within "
      f"{', '.join(f'{f:.1f}' for f in floors)} m of the actors' motions, while the arg-max misses by "
      f"{', '.join(f'{e:.1f}' for e in errors)} m: the window accounts for at most {max(floors):.1f} m of the error, "
      "the rest is the trained features not peaking at the motion")

# %%
fig, ax = plt.subplots(1, 2, figsize=(9.5, 4.8))
viz.bev_image(ax[0], corr[centre], grid, cmap="RdBu_r", vmin=-1, vmax=1, title=r"$\mathcal{K}(\mathbf{x}, \mathbf{0})$",
              colorbar=True, label="cosine")
viz.bev_image(ax[1], corr.max(0).values - corr[centre], grid, cmap="viridis", vmin=0, vmax=1,
              title=r"$-\boldsymbol{\delta}^*$ over $\max_{\delta} \mathcal{K} - \mathcal{K}(\mathbf{x}, \mathbf{0})$",
              colorbar=True, label="gain of the best shift")
cx, cy = grid.cell_centers_np()
fx, fy = cx.reshape(64, 2, 64, 2).mean(axis=(1, 3)), cy.reshape(64, 2, 64, 2).mean(axis=(1, 3))
show = (mover64 | other64) & (np.abs(fx - box_now[0]) < 14) & (np.abs(fy - box_now[1]) < 14)
ax[1].quiver(fy[show], fx[show], motion_m[show][:, 1], motion_m[show][:, 0], color="w", angles="xy",
             scale_units="xy", scale=1.0, width=0.006)
for a in ax:
    viz.boxes_bev(a, box_now[None], color="k", lw=1.4)
    viz.boxes_bev(a, box_before[None], color="0.45", lw=1.0, ls="--")
    viz.zoom_bev(a, float(box_now[0]), float(box_now[1]), 12.0)
fig.tight_layout()
plt.show()
print("what to see: arrows are -delta* in metres (where each feature moved); the fast actor's boxes now (solid) "
      "and 0.5 s ago (dashed)")

# %% [markdown]
# Each slider picks one displacement $\boldsymbol\delta$ (in 64 x 64 feature cells; one cell is
# 2.34 m along x and 1.56 m along y). The static figures show the sliders at two values,
# $\boldsymbol\delta = (0, 0)$ and $(1, 0)$, and the line under them measures what changes.

# %%
k0, k1 = corr[centre].numpy(), corr[displacement_index(cfg.corr_radius, 1, 0)].numpy()
for di in (0, 1):
    display(correlation_figure(corr, cfg.corr_radius, grid, di, 0))
fell, rose = 100 * (k1 < k0 - 0.1).mean(), 100 * (k1 > k0 + 0.1).mean()
print(f"response of the sliders, delta (0, 0) -> (1, 0): mean K {k0.mean():.3f} -> {k1.mean():.3f}; K falls by more "
      f"than 0.1 on {fell:.0f} % of the cells and rises by more than 0.1 on {rose:.0f} % (the largest fall "
      f"{float((k0 - k1).max()):.2f}); on the other {100 - fell - rose:.0f} % a one-cell "
      "(2.34 m) shift along x changes K by less than 0.1: the features vary slowly over most of the map")

# %%
# NBVAL_IGNORE_OUTPUT
correlation_explorer(corr, cfg.corr_radius, grid)

# %% [markdown]
# ## 6. The temporal feature (Eq. 5 `eq:temporal_feature`)
#
# $$\mathbf{G}^a = \mathbf{G}^a_{base} + f_{mot}\big([\mathcal{K}^a; \mathbf{U}^+_a; \Delta\mathbf{U}_a; |\Delta\mathbf{U}_a|]\big),
# \qquad \Delta\mathbf{U}_a = \mathbf{U}^+_a - \mathbf{U}^-_a$$
#
# $\mathbf{G}_{base}$ encodes the stacked history and differences; the motion branch adds what the
# correlation found. We compute both parts with the trained encoder and show how large the motion
# term is at every location, next to where the occupancy changed in the last 0.5 s.

# %%
with torch.no_grad():
    g_base = encoder.base(encoder.stem(x_in))  # (1, C_b, 64, 64)
    g, _ = encoder(bev)  # G = G_base + f_mot(...)
motion = (g - g_base)[0].norm(dim=0)  # (64, 64)
print(f"G: {tuple(g.shape[1:])}; motion term / G_base (mean norms): {motion.mean() / g_base[0].norm(dim=0).mean():.3f}")

# %%
fig, ax = plt.subplots(1, 2, figsize=(9, 4.6))
viz.bev_image(ax[0], diff[0, -1, 0].abs(), grid, cmap="Greys", vmin=0, vmax=1, title="$|d\\mathbf{B}_t|$ (occupancy)")
viz.bev_image(ax[1], motion, grid, cmap="magma", title="$\\|f_{mot}(\\cdot)\\|$ per location", colorbar=True)
fig.tight_layout()
plt.show()
pooled = diff[0, -1, 0].abs().reshape(64, 2, 64, 2).mean(dim=(1, 3))  # |dB_t| on the 64 x 64 feature grid
r = float(torch.corrcoef(torch.stack([pooled.flatten(), motion.flatten()]))[0, 1])
print(f"what to see: whether the bright places agree; the correlation between the two maps is {r:.2f}")

# %% [markdown]
# ## 7. The running example: why the ego cannot see the car
#
# Notebook 01's running example is a car that only the roadside unit sees now. Here are both clouds
# around it: the ego's returns (blue) stop at whatever stands between the ego and the car; the RSU,
# mounted high at the junction, looks over it (red). The car's boxes over the next 5 s are dotted.

# %%
example = running_example(ds)
ex_spec = ds.specs[example["index"]]
ex_ego, ex_rsu = clouds_in_ego(ds, ex_spec)
ex_ground = ground_height(ex_ego)
car = example["boxes"][:1]
counts = {name: int(points_in_boxes_2d(q[:, 0], q[:, 1], *car.T).sum()) for name, q in
          (("ego", above_ground(ex_ego, ex_ground)), ("RSU", above_ground(ex_rsu, ex_ground)))}
print(f"sample {example['index']}: a {example['type']} at ({car[0, 0]:.1f}, {car[0, 1]:.1f}) m; returns above the "
      f"ground in its box: ego {counts['ego']}, RSU {counts['RSU']}")
assert counts["ego"] < 3 <= counts["RSU"], "seen by the roadside unit only (at least 3 returns, notebook 04's rule)"
fig, ax = plt.subplots(figsize=(6, 6))
viz.points_bev(ax, above_ground(ex_ego, ex_ground), above_ground(ex_rsu, ex_ground), grid, size=1.5,
               title="returns above the ground near the running example's car")
viz.running_example_panel(ax, example, grid, step=0)
ax.legend(loc="lower left", fontsize=6, markerscale=6)
plt.show()
print("what to see: red RSU returns on the car's box now, no blue ego returns there")

# %% [markdown]
# ## Takeaways
#
# * One reader turns the V2X-Seq-SPD layout (ours or the real dataset) into samples; both LiDARs are
#   rasterized into the current ego frame with the same function.
# * The roadside LiDAR sees actors that the ego's own sensor misses: that occlusion is what cooperation
#   removes.
# * Temporal BEV encoding feeds the network the frames, their differences (Eq. 3) and a local correlation
#   volume (Eq. 4) that matches features of the two latest frames over small shifts.
# * The local correlation is a cosine similarity per shift: it is 1 where a shift explains the new frame
#   exactly, so on a moved feature vector its arg-max over shifts points back to where the feature came
#   from (asserted on the toy case). On the trained features of a real sample it need not: the cell
#   below prints what section 5 measured.

# %%
fast_n = int(movers[np.argmax(speed[movers])])
fast_move = now.boxes[fast_n, :2] - was[now.tracks[fast_n]][:2]
print(f"* on sample {index}, the arg-max of K is {np.mean(errors):.1f} m from the true motion of the {len(movers)} "
      f"moving actors the ego sees, on average. The window Omega reaches +-{reach[0]:.1f} m along x and "
      f"+-{reach[1]:.1f} m along y (r = {cfg.corr_radius} feature cells); the fastest actor ({speed[fast_n]:.1f} m/s) "
      f"moved ({fast_move[0]:+.1f}, {fast_move[1]:+.1f}) m, "
      + ("outside the window, so no shift matches it exactly" if outside[list(movers).index(fast_n)]
         else "inside the window")
      + f". The nearest shift in the window still comes within {max(floors):.1f} m of every actor's motion, so "
      + ("the window explains little of the error: the trained features do not peak at the motion, and the arg-max "
         "does not recover it here (the motion branch of section 6 reads the whole volume, not its arg-max)"
         if np.mean(errors) > 2 * max(floors) + pitch.max() else "the arg-max recovers the motion about as well as "
         "the window allows"))
print(f"* K(x, 0) is {'lower' if lower else 'not lower'} on the moving actors ({k_zero[mover64].mean():.2f}) than on "
      f"the static above-ground cells ({k_zero[other64].mean():.2f})")
assert len(errors) == len(movers) >= 1 and all(f > 0 for f, o in zip(floors, outside) if o)

# %% [markdown]
# ## What we checked
#
# * The sample's current ego BEV equals `points_to_bev` of the raw vehicle cloud: one rasterizer for
#   both.
# * In the chosen frame at least one labelled object has returns from the RSU and none from the ego:
#   the occlusion the roadside view removes.
# * The differences are frame-to-frame subtractions, and the encoder input has 3H + 3(H-1) = 21
#   channels.
# * On a moved feature vector the correlation peaks at the displacement pointing back to its old
#   cell, with cosine 1.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/02_data_and_bev.md`](solutions/02_data_and_bev.md).
#
# 1. Change `min_points` in `visibility` to 10. How many objects does the ego still see, and which
#    class loses the most?
# 2. Shift $\mathbf{U}^-$ by two cells along y with `torch.roll` and recompute the correlation on the
#    real sample. Where does the maximum over $\Omega$ move to?
# 3. Compare the motion-term map of a sample where the ego stands still with one where it drives.
