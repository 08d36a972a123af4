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
#    temporal feature it feeds (Eq. 5 `eq:temporal_feature`).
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
from v2xwam_lite.geometry import BEVGrid, points_in_boxes_2d
from v2xwam_lite.model.encoder import bev_differences, displacements, local_correlation, temporal_bev_input
from v2xwam_lite import reference
from v2xwam_lite.notebooks import (above_ground, clouds_in_ego, data_root, ground_height, load_default_model,
                                   open_dataset, show_code)
from v2xwam_lite.widgets import correlation_explorer, correlation_figure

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
fig, ax = plt.subplots(2, 3, figsize=(11, 7.5))
viz.bev_channels(ax[0], sample["bev_ego"][-1], grid)
viz.bev_channels(ax[1], sample["bev_inf"][-1], grid)
ax[0, 0].set_ylabel("ego")
ax[1, 0].set_ylabel("RSU")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 4. History and consecutive differences (Eq. 3 `eq:bev_difference`)
#
# $$\Delta\mathbf{B}^a_j = \mathbf{B}^a_j - \mathbf{B}^a_{j-1}$$
#
# The history holds H = 4 frames, 0.5 s apart, all in the current ego frame: static structure stays
# in place and moving objects leave a red (new) and blue (vacated) pair in the differences. The
# encoder input is the channel concatenation of the frames and their differences.

# %%
bev = sample["bev_ego"][None]  # (1, H, 3, X, Y)
diff = bev_differences(bev)  # (1, H-1, 3, X, Y)
assert torch.equal(diff[0, -1], bev[0, -1] - bev[0, -2])
x_in = temporal_bev_input(bev)
print(f"history {tuple(bev.shape[1:])} -> differences {tuple(diff.shape[1:])} -> encoder input {tuple(x_in.shape[1:])}")
changed = [(diff[0, j, 0] != 0).float().mean().item() for j in range(diff.shape[1])]
print("share of cells whose occupancy changed:", ", ".join(f"{c:.3f}" for c in changed))

# %%
fig, axes = plt.subplots(2, 4, figsize=(13, 7))
viz.bev_history(axes, sample["bev_ego"], grid, channel=0)
fig.tight_layout()
plt.show()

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
# Now with the trained model's per-frame encoder on our sample. $\mathcal{K}(\mathbf{x}, \mathbf{0})$
# is high where the scene did not change; its maximum over $\Omega$ is high wherever *some* nearby
# displacement explains the new frame, which is how motion shows up.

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

# %%
fig, ax = plt.subplots(1, 2, figsize=(9, 4.6))
viz.bev_image(ax[0], corr[centre], grid, cmap="RdBu_r", vmin=-1, vmax=1, title="K(x, delta = 0)")
viz.bev_image(ax[1], corr.max(0).values, grid, cmap="RdBu_r", vmin=-1, vmax=1, title="max over delta of K(x, delta)",
              colorbar=True, label="cosine")
fig.tight_layout()
plt.show()

# %% [markdown]
# Each slider picks one displacement $\boldsymbol\delta$ (in 64 x 64 feature cells; one cell is
# 2.34 m along x and 1.56 m along y). The static figure first shows $\boldsymbol\delta = (1, 0)$.

# %%
display(correlation_figure(corr, cfg.corr_radius, grid, 1, 0))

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
viz.bev_image(ax[0], diff[0, -1, 0].abs(), grid, cmap="Greys", vmin=0, vmax=1, title="|dB_t| (occupancy)")
viz.bev_image(ax[1], motion, grid, cmap="magma", title="||f_mot(...)|| per location", colorbar=True)
fig.tight_layout()
plt.show()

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
#   exactly, so its arg-max over shifts points back to where a feature came from.
#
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
