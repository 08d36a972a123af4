# %% [markdown]
# # 01 · Quick tour: V2X-WAM on one sample
#
# **What this notebook teaches.** The whole V2X-WAM pipeline on one cooperative sample, with the
# trained lite checkpoint: the inputs of the ego vehicle and the roadside unit (RSU), the compressed
# message the RSU sends, the multimodal plan, the predicted future world (occupancy and flow) and the
# refined plan. Later notebooks open each box; this one shows how they fit together. The sample is
# the running example of notebooks 01 to 08: its ego path meets a car that only the RSU sees.
#
# **Prerequisites.** Python and a little PyTorch. Nothing from the other notebooks.
#
# **Frames.** Everything is in the current ego frame: x forward, y left, metres. BEV figures are drawn
# forward-up (x up the page, y to the left), as a driver sees the road.
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and a small CPU-trained model. They are not the paper's
# > results on the real V2X-Seq-SPD data.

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
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import l2_error
from v2xwam_lite.model.comm import dequantize_int8, message_nbytes
from v2xwam_lite.data.visibility import returns_in_boxes
from v2xwam_lite.notebooks import (actor_probability, batch_of, clearance, clouds_in_ego, ground_height,
                                   load_default_model, open_dataset, pick, running_example,
                                   running_example_run)
from v2xwam_lite.widgets import future_explorer

# %% [markdown]
# ## 1. The trained model and one validation sample
#
# `load_default_model` reads the shipped checkpoint (its exponential-moving-average weights) and the
# model configuration stored with it. The lite preset keeps the paper's grid (128 x 128 cells over
# x in [-50, 100] m, y in [-50, 50] m), horizons (H = 4 past frames, T = 10 future steps of 0.5 s)
# and message size, with narrower layers so that it trains on a CPU.

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
ds = open_dataset("val", cfg)
print(f"validation samples: {len(ds)}")
print(f"parameters: {sum(p.numel() for p in model.parameters()):,}")
print(grid)

# %% [markdown]
# We take the **running example** of notebooks 01 to 08: the validation sample whose logged ego path
# comes closest to an actor that only the roadside unit (RSU) sees now. `running_example` chooses it
# from the labels, both LiDAR clouds and the logged path, never from a prediction. Every notebook
# comes back to it and asks what its mechanism does for that actor.

# %%
example = running_example(ds)
assert example is not None, "the validation split has an actor that only the roadside unit sees"
index = example["index"]
sample = ds[index]
batch = batch_of([sample])
print(f"sample {index}: command {COMMANDS[int(sample['command'])]}, "
      f"roadside message present: {bool(sample['infra_valid'])}")

# %% [markdown]
# ## 2. The inputs $\mathcal{X}_t$ (Eq. 1 `eq:input`)
#
# $$\mathcal{X}_t = \{\mathbf{I}^e_t, \mathbf{I}^i_t, \mathbf{B}^e_{t-H+1:t}, \mathbf{B}^i_{t-H+1:t},
# \mathbf{P}^{hist}_t, \mathbf{s}_t, r_t, \mathbf{g}_t, \mathbf{M}^{drv}_t\}$$
#
# Two camera images, two LiDAR BEV histories (both already in the current ego frame), the past ego
# positions, the ego state, the route command, the vehicle-RSU pair geometry and the drivable area.
# `SPDDataset.build_inputs` assembles them from the files; a dataset item adds the training targets.

# %%
inputs = ds.build_inputs(ds.specs[index])  # eq:input
print(", ".join(f"{k} {tuple(v.shape)}" for k, v in inputs.items()))
assert all(torch.equal(v, sample[k]) for k, v in inputs.items())

# %%
fig, ax = plt.subplots(2, 3, figsize=(12, 7.5))
viz.camera_image(ax[0, 0], inputs["img_ego"], "ego camera I^e")
viz.camera_image(ax[0, 1], inputs["img_inf"], "roadside camera I^i")
viz.bev_image(ax[0, 2], inputs["drivable"][0], grid, cmap="Greys", vmin=0, vmax=1.5, title="drivable area $\\mathbf{M}_{drv}$")
viz.bev_image(ax[1, 0], inputs["bev_ego"][-1, 0], grid, cmap="Blues", vmin=0, vmax=1,
              title="ego LiDAR BEV (occupancy, now)")
viz.bev_image(ax[1, 1], inputs["bev_inf"][-1, 0], grid, cmap="Reds", vmin=0, vmax=1,
              title="RSU LiDAR BEV in the ego frame")
viz.trajectories(ax[1, 2], gt=inputs["ego_hist"][:-1], title="past ego positions $\\mathbf{P}_{hist}$", legend=False)
fig.tight_layout()
plt.show()
cells = {name: int((inputs[key][-1, 0] > 0).sum()) for name, key in (("ego", "bev_ego"), ("RSU", "bev_inf"))}
print(f"what to see: the two LiDAR views of one junction; {cells['ego']:,} BEV cells hold an ego return now, "
      f"{cells['RSU']:,} an RSU return")

# %%
vx, vy, ax_, ay, yaw_rate = sample["ego_state"].tolist()
dx, dy, sin_p, cos_p, dt, kappa = sample["pair_geometry"].tolist()
print(f"ego state s_t: v = ({vx:.2f}, {vy:.2f}) m/s, a = ({ax_:.2f}, {ay:.2f}) m/s^2, yaw rate {yaw_rate:.3f} rad/s")
print(f"pair geometry g_t: RSU at ({dx:.1f}, {dy:.1f}) m, dt = {dt:.3f} s, kappa = {kappa:.3f}")

# %% [markdown]
# ## 3. One forward pass (Eq. 2 `eq:wam_factorization`)
#
# $$\mathbf{Z} = f_{scene}(\mathcal{X}_t), \quad
# (\hat{\mathbf{P}}^{(0)}, \hat{\mathbf{A}}, \mathbf{Q}) = f_{plan}(\mathbf{Z}, \mathbf{s}_t), \quad
# (\hat{\mathbf{O}}, \hat{\mathbf{V}}, \mathbf{W}) = f_{world}(\mathbf{Z}, \hat{\mathbf{P}}^{(0)}, \hat{\mathbf{A}}), \quad
# \hat{\mathbf{P}} = f_{ref}(\hat{\mathbf{P}}^{(0)}, \mathbf{Q}, \mathbf{W})$$
#
# The scene encoder builds shared latents; the planner proposes K candidate trajectories and selects
# one; the world model predicts the future *given that action*; the refiner corrects the action from
# its predicted consequences. `V2XWAM.forward` runs all four and returns one dictionary.

# %%
with torch.no_grad():
    out = model(batch)
one = pick(out)
for key in ("modes", "traj_prelim", "traj", "occ", "flow", "reliability", "message_q"):
    print(f"{key:12s} {tuple(out[key].shape)}")

# %% [markdown]
# The whole model as a block diagram, with the shape of every tensor that crosses a block boundary
# (batch of 1, read from this forward pass; $H$ = 4 history frames, $K$ = 6 modes, $T$ = 10 steps
# of 0.5 s, the 128 x 128 BEV grid and its 64 x 64 feature grid):

# %%
with torch.no_grad():
    feats = model.scene(batch)  # the scene encoder's outputs alone


def shape(t):
    return "x".join(str(n) for n in t.shape[1:])


diagram = f"""
 ego:  B^e {shape(batch['bev_ego'])}, I^e {shape(batch['img_ego'])} --> temporal BEV + image encoders
 RSU:  B^i {shape(batch['bev_inf'])}, I^i {shape(batch['img_inf'])} --> encoders --> message C^i
         --> INT8 codes {shape(out['message_q'])} + {out['message_scales'].shape[1]} scales ({out['message_bytes']:,} B)
         --> reliability R = kappa_t R_spa {shape(out['reliability_total'])} --> effective message
 map M_drv {shape(batch['drivable'])}, P_hist {shape(batch['ego_hist'])}, s_t {shape(batch['ego_state'])}, \
g_t {shape(batch['pair_geometry'])}, command
   |
   v  f_scene: fusion F^c {shape(feats['F_c'])}, world feature F^w {shape(feats['F_w'])}, \
high-res F^h {shape(feats['F_h'])}
   v  tokens + condition tokens --> resampler --> scene latents Z {shape(feats['Z'])}
   |
   v  f_plan:  K candidates {shape(out['modes'])}, mode logits {shape(out['mode_logits'])} \
--> P^(0) {shape(out['traj_prelim'])}, A-hat {shape(out['actions_prelim'])}
   v  f_world(F^w, F^h, Z, P^(0), A-hat): occupancy O-hat {shape(out['occ'])}, \
flow V-hat {shape(out['flow'])}, world tokens W {shape(out['world_tokens'])}
   v  f_ref(P^(0), W): correction {shape(out['traj_delta'])} --> refined plan P-hat {shape(out['traj'])}
"""
print(diagram)

# %% [markdown]
# ## 4. The roadside message
#
# The RSU does not send its point cloud. It sends a 12 x 64 x 64 feature map quantized to INT8, one
# float32 scale per channel (notebook 03). Here are four of its channels after dequantization,
# drawn over the area of the BEV grid they cover.

# %%
received = dequantize_int8(out["message_q"], out["message_scales"])[0]  # (C_m, H_m, W_m)
fig, axes = plt.subplots(1, 4, figsize=(15, 4.2))
viz.message_channels(axes, received, grid, label="dequantized value")
fig.tight_layout()
plt.show()
spread = received.flatten(1).std(dim=1)  # (C_m,) per-channel spread over the map
print(f"what to see: features, not points; the channels' spatial spread ranges from {float(spread.min()):.2f} "
      f"to {float(spread.max()):.2f}")
nbytes = out["message_bytes"]
print(f"bytes per message: {nbytes:,}; at {cfg.comm_hz:g} Hz: {nbytes * cfg.comm_hz:,.0f} B/s")

# %% [markdown]
# ## 5. The plan: candidates, preliminary plan, refined plan
#
# The planner's six candidates are built around a constant-velocity prior (notebook 05). The
# highest-scoring one is the preliminary plan $\hat{\mathbf{P}}^{(0)}$; the refiner adds a bounded
# correction from the predicted world to give $\hat{\mathbf{P}}$ (notebook 08 gives the bound).

# %%
fig, ax = plt.subplots(figsize=(5.5, 6))
viz.trajectories(ax, gt=sample["traj"], prelim=one["traj_prelim"], refined=one["traj"], modes=one["modes"],
                 cv_prior=one["cv_prior"], selected=int(one["mode_index"]), title="plans, ego frame")
plt.show()
end = one["traj"][-1]
print(f"what to see: the refined plan (red) ends at ({float(end[0]):.1f}, {float(end[1]):.1f}) m at 5 s, the logged "
      f"future (green) at ({float(sample['traj'][-1, 0]):.1f}, {float(sample['traj'][-1, 1]):.1f}) m")

# %%
valid = batch["traj_valid"]
l2 = {}
for name, key in (("preliminary", "traj_prelim"), ("refined", "traj")):
    l2[name] = l2_error(out[key], batch["traj"], valid)
    print(f"{name:12s} L2: 1 s {l2[name]['1s']:.2f} m, 2 s {l2[name]['2s']:.2f} m, 3 s {l2[name]['3s']:.2f} m")
print(f"largest refinement correction: {one['traj_delta'].abs().max():.3f} m")
closer = l2["refined"]["3s"] < l2["preliminary"]["3s"]
print(f"on this sample the trained model's refinement moves the plan {'closer to' if closer else 'away from'} "
      "the logged path at 3 s")

# %% [markdown]
# ## 6. The predicted future world
#
# Occupancy probabilities $\hat{\mathbf{O}}_\tau$ at 1, 2 and 3 s (red; black outline at the occupancy
# threshold `OCC_THRESHOLD` of `v2xwam_lite.config`, the one every metric uses) against the true
# occupancy (blue outline), and the predicted flow $\hat{\mathbf{V}}_\tau$ (metres moved in the last
# 0.5 s) on every cell the model predicts occupied, zoomed onto the moving actor (over the whole
# 150 x 100 m grid an arrow of a few metres is too short to see), at the report step where the most
# predicted cells move: later, the moving car's predicted occupancy thins out.

# %%
def moving_cells(step):
    """(X, Y) bool: cells predicted occupied at ``step`` whose flow exceeds 0.5 m per step, and the speeds."""
    speed = np.linalg.norm(viz.as_numpy(one["flow"][step - 1]), axis=0)  # metres per 0.5 s step
    return (viz.as_numpy(one["occ"][step - 1]) > OCC_THRESHOLD) & (speed > 0.5), speed


flow_step = max(cfg.report_steps, key=lambda s: int(moving_cells(s)[0].sum()))
last = flow_step - 1
occ_last = viz.as_numpy(one["occ"][last])
moving_last, speed_last = moving_cells(flow_step)
assert moving_last.any(), "the running example has a predicted actor moving more than 0.5 m per step"
fig, ax = plt.subplots(1, 4, figsize=(17, 4.8))
for a, step in zip(ax[:3], cfg.report_steps):
    viz.occupancy_panel(a, one["occ"][step - 1], grid, gt=sample["occ"][step - 1], background=sample["drivable"][0],
                        title=f"occupancy at {step * cfg.step_dt:g} s", colorbar=a is ax[2])
viz.bev_image(ax[3], occ_last, grid, cmap="Greys", vmin=0, vmax=1, colorbar=True, label="occupancy probability")
viz.flow_panel(ax[3], one["flow"][last], grid, mask=occ_last > OCC_THRESHOLD, stride=1,
               title=f"flow at {flow_step * cfg.step_dt:g} s (m per {cfg.step_dt:g} s), zoomed\n")
viz.zoom_to_cells(ax[3], moving_last, grid)
fig.tight_layout()
plt.show()
counts = [(int((one["occ"][s - 1] > OCC_THRESHOLD).sum()), int((sample["occ"][s - 1] > 0.5).sum()))
          for s in cfg.report_steps]
print(f"what to see: predicted (red, above {OCC_THRESHOLD:.2f}) against true (blue) occupied cells at 1, 2, 3 s: "
      + ", ".join(f"{p} vs {t}" for p, t in counts))
mx, my = (c[moving_last] for c in grid.cell_centers_np())
print(f"flow panel at {flow_step * cfg.step_dt:g} s (moving cells at 1, 2, 3 s: "
      + ", ".join(str(int(moving_cells(s)[0].sum())) for s in cfg.report_steps)
      + f"): an arrow on each of the {int((occ_last > OCC_THRESHOLD).sum())} cells predicted occupied; "
      f"{int(moving_last.sum())} of them move more than 0.5 m per step (up to {speed_last[moving_last].max():.1f} m), "
      f"around (x, y) = ({mx.mean():.0f}, {my.mean():.0f}) m; the others stand (arrows too short to see)")

# %% [markdown]
# **Widget.** Step through the ten future steps: the predicted occupancy with the true occupancy
# outlined, and the flow where the model predicts occupancy, both zoomed onto the actors, with the
# refined plan up to that step. The readout scores the step. The static figures show the slider at
# two values, 0.5 s and 3 s, and the line under them measures what changes between the two.

# %%
def step_score(step):
    """Predicted and true occupied cells, occupied IoU (%) and the moving cells' centre at one step."""
    o, t = viz.as_numpy(one["occ"][step - 1]) > OCC_THRESHOLD, viz.as_numpy(sample["occ"][step - 1]) > 0.5
    moving = o & (np.linalg.norm(viz.as_numpy(one["flow"][step - 1]), axis=0) > 0.5)
    mx, my = (float(c[moving].mean()) if moving.any() else float("nan") for c in grid.cell_centers_np())
    return {"pred": int(o.sum()), "true": int(t.sum()), "iou": 100 * (o & t).sum() / max((o | t).sum(), 1),
            "moving": int(moving.sum()), "centre": (mx, my)}


s1, s3 = 1, cfg.report_steps[-1]
for s in (s1, s3):
    display(viz.future_step_figure(one["occ"][s - 1], one["flow"][s - 1], grid, s, gt=sample["occ"][s - 1],
                                   background=sample["drivable"][0], dt=cfg.step_dt, plan=one["traj"]))
a, b = step_score(s1), step_score(s3)
shift_m = float(np.hypot(b["centre"][0] - a["centre"][0], b["centre"][1] - a["centre"][1]))
print(f"response of the slider, {s1 * cfg.step_dt:g} s -> {s3 * cfg.step_dt:g} s: predicted occupied cells "
      f"{a['pred']} -> {b['pred']} (true {a['true']} -> {b['true']}), occupied IoU {a['iou']:.1f} % -> {b['iou']:.1f} %; "
      f"the moving cells' centre goes from ({a['centre'][0]:.0f}, {a['centre'][1]:.0f}) m to "
      f"({b['centre'][0]:.0f}, {b['centre'][1]:.0f}) m, {shift_m:.1f} m, and the plan is drawn {s1} -> {s3} steps long")
pred3 = viz.as_numpy(one["occ"][s3 - 1]) > OCC_THRESHOLD
moved3 = np.linalg.norm(viz.as_numpy(one["flow"][s3 - 1]), axis=0)[pred3]  # metres per step, predicted cells
fast = moved3 > 0.5
assert fast.any() and (~fast).any(), "the running example has moving and standing predicted actors at 3 s"
cx, cy = (c[pred3][fast] for c in grid.cell_centers_np())
print(f"what to see: {int(fast.sum())} of the {int(pred3.sum())} predicted cells move more than 0.5 m per step "
      f"(up to {moved3.max():.1f} m), around (x, y) = ({cx.mean():.0f}, {cy.mean():.0f}) m; the other "
      f"{int((~fast).sum())} move {moved3[~fast].mean():.2f} m on average")

# %%
# NBVAL_IGNORE_OUTPUT
future_explorer(one, grid, gt=sample["occ"], background=sample["drivable"][0], dt=cfg.step_dt)

# %% [markdown]
# ## 7. The running example: a car only the roadside unit sees
#
# The actor of this sample that the ego's LiDAR does not see now (no return above the ground in its
# box) and the RSU's does. Its box is drawn now and at every future step (magenta), solid at the step
# where it comes closest to the ego's logged path. The model runs twice: with the roadside message,
# and with the message dropped (the input of a frame without a roadside partner). The mean predicted
# occupancy on the actor's true cells, per step, says whether the model knows the actor is there.

# %%
run = running_example_run(model, ds)
assert run["example"]["index"] == index and torch.equal(run["out"]["traj"], one["traj"])
spec = ds.specs[index]
ego_pts, rsu_pts = clouds_in_ego(ds, spec)
ground = ground_height(ego_pts)
now_box = example["boxes"][:1]
print(f"a {example['type']} (track {example['track']}): returns above the ground in its box now: "
      f"ego {int(returns_in_boxes(ego_pts, now_box, ground)[0])}, RSU {int(returns_in_boxes(rsu_pts, now_box, ground)[0])}")
print(f"closest approach to the logged ego path: {example['distance']:.1f} m, {example['step'] * cfg.step_dt:g} s ahead")
p_msg, p_drop = (actor_probability(o["occ"], example, grid) for o in (run["out"], run["out_dropped"]))
print("predicted occupancy on its cells, 0.5 s .. 5 s:")
print("  with the message   ", " ".join(f"{p:.2f}" for p in p_msg))
print("  message dropped    ", " ".join(f"{p:.2f}" for p in p_drop))
gap = clearance(one["traj"], example)
print(f"the refined plan passes it at {np.nanmin(gap):.1f} m ({(np.nanargmin(gap) + 1) * cfg.step_dt:g} s ahead)")
sees = p_msg[0] > OCC_THRESHOLD and p_drop[0] < OCC_THRESHOLD
print("-> at 0.5 s the model " + ("predicts the car only with the message" if sees else
      "does not predict the car better with the message than without it"))

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 5))
step = 1
for a, o, name in ((ax[0], run["out"], "with the message"), (ax[1], run["out_dropped"], "message dropped")):
    viz.running_example_panel(a, example, grid, occ=o["occ"][step - 1], gt=sample["occ"][step - 1], plan=o["traj"],
                              gt_traj=sample["traj"], step=step, title=f"{name}: occupancy at {step * cfg.step_dt:g} s")
fig.tight_layout()
plt.show()
print(f"what to see: the red occupancy on the magenta box at 0.5 s: mean {p_msg[0]:.2f} with the message, "
      f"{p_drop[0]:.2f} with it dropped (threshold {OCC_THRESHOLD:.2f}): "
      + ("present with the message and absent without it" if sees else "no clear difference between the two"))

# %% [markdown]
# ## 8. Checks
#
# The output keeps the interfaces the rest of the library relies on.

# %%
T, K = cfg.horizon, cfg.modes
assert (cfg.history, T, K, cfg.step_dt) == (4, 10, 6, 0.5) and grid.shape == (128, 128)
assert out["modes"].shape == (1, K, T, 2) and out["traj"].shape == (1, T, 2)
assert torch.equal(out["traj_prelim"][0], out["modes"][0, out["mode_index"][0]])  # P(0) is the selected candidate
assert torch.allclose(out["traj"], (out["traj_prelim"] + out["traj_delta"]).clamp(-100.0, 100.0), atol=1e-5)
assert 0.0 <= float(out["occ"].min()) and float(out["occ"].max()) <= 1.0
assert out["message_bytes"] == message_nbytes(12, 64, 64) == 49_200
assert out["message_q"].dtype == torch.int8
assert out["message_q"].shape[1:] == (12, 64, 64) and out["message_scales"].shape[1:] == (12,)
assert int(returns_in_boxes(ego_pts, now_box, ground)[0]) == 0, "the running example's car has no ego LiDAR return"

# %% [markdown]
# ## Takeaways
#
# * V2X-WAM factorizes driving into four learned functions (Eq. 2): scene encoding, multimodal planning,
#   an action-conditioned world model and a world-aware refiner, run in that order in one forward pass.
# * The roadside unit never sends points: it sends a 12 x 64 x 64 INT8 feature map with 12 float32 scales,
#   49,200 bytes per message.
# * The world model predicts the future *for the plan the planner proposed*, and the refiner corrects that
#   plan from the predicted consequences.
# * Every tensor is in the current ego frame (x forward, y left, metres) on one 128 x 128 BEV grid.
# * The running example's car is invisible to the ego's LiDAR (no return in its box, asserted above);
#   whatever the model knows of it comes through the roadside message, which section 7 measures by
#   dropping the message.
#
# ## What we checked
#
# * The model reads the nine inputs of Eq. 1 (`eq:input`), all in the current ego frame.
# * One forward pass gives K = 6 candidates, a preliminary plan equal to the selected candidate, a
#   refined plan equal to the preliminary plan plus a bounded correction, occupancy probabilities in
#   [0, 1] and flow for T = 10 steps.
# * The roadside message is an INT8 tensor of 12 x 64 x 64 values plus 12 scales: 49,200 bytes.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/01_quick_tour.md`](solutions/01_quick_tour.md).
#
# 1. Pick a right turn (`command == 2`) and a stop sample and compare their candidate fans.
# 2. Set `batch["infra_valid"][:] = False` and run the model again: which outputs change, and by how
#    much does the 3 s occupancy change near the junction?
# 3. Run `model(batch, mute_world_message=True)`: the planner still sees the message, the world
#    model does not. Compare the preliminary and refined plans with those above.
