# %% [markdown]
# # 04 · Reliability and cooperative fusion
#
# **What this notebook teaches.** How the ego decides how much to trust the roadside message
# (paper Sec. 3.2.2, Eq. 9 (`eq:pair_geometry`) to Eq. 14 (`eq:world_feature`)):
#
# 1. the pair geometry $\mathbf{g}_t$ between the ego and the roadside unit (RSU);
# 2. the temporal confidence $\kappa_t$, which falls with the timestamp offset;
# 3. what a calibration error does to the RSU point cloud;
# 4. the learned spatial reliability map $\mathbf{R}_{spa}$ on that frame;
# 5. the effective message $\widetilde{\mathbf{C}}^i = \kappa_t \mathbf{R}_{spa} \odot \mathbf{C}^d$;
# 6. the cooperative scene feature $\mathbf{F}^c$ and the geometry feature $\mathbf{F}^w$ built from it;
# 7. the model under delayed, hidden-delay and misplaced messages over the validation split;
# 8. the running example: how much of the message about a hidden car the reliability lets through;
# 9. a widget that puts a delay or a calibration error on one sample and re-runs the model.
#
# **Prerequisites.** Notebooks 01 to 03.
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and our CPU-trained lite model, not from the paper's real
# > V2X-Seq-SPD data. The simulator's record `synth_meta.json` tells us which RSU frames carry an
# > injected calibration error.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import dataclasses
import math

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from v2xwam_lite import viz
from v2xwam_lite.data import points_to_bev
from v2xwam_lite.data.pair import pair_geometry, temporal_confidence
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.model.fusion import effective_message
from v2xwam_lite.notebooks import (above_ground, batch_of, calibration_errors, clouds_in_ego, example_cells,
                                   ground_height, load_default_model, open_dataset, running_example_run)
from v2xwam_lite.widgets import fault_explorer, fault_sample

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
ds = open_dataset("val", cfg)
layout = ds.layout
errors = calibration_errors()
index = next((i for i, s in enumerate(ds.specs) if s.infra is not None and s.frame in errors), None)
assert index is not None, "a validation frame carries an injected RSU calibration error"
spec = ds.specs[index]
sample = ds[index]
batch = batch_of([sample])
e = errors[spec.frame]
print(f"sample {index} (vehicle frame {spec.frame}): injected RSU calibration error "
      f"dx {e['dx']:.2f} m, dy {e['dy']:.2f} m, dyaw {e['dyaw_deg']:.2f} deg")

# %% [markdown]
# ## 1. Pair geometry (Eq. 9 `eq:pair_geometry`)
#
# $$\mathbf{g}_t = [\Delta x, \Delta y, \sin\Delta\psi, \cos\Delta\psi, \Delta t, \kappa_t]$$
#
# $(\Delta x, \Delta y)$ and $\Delta\psi$ are the RSU LiDAR's position and heading in the current ego
# frame (from the calibration chain and the pair's offset), $\Delta t = t_{inf} - t_{veh}$ the
# timestamp difference. The sample builder computes it; we recompute it from the layout.

# %%
inf_to_ego = layout.infra_to_vehicle(spec.infra, spec.frame, spec.offset)
dt = layout.timestamp("infrastructure", spec.infra) - layout.timestamp("vehicle", spec.frame)
g = pair_geometry(inf_to_ego.t[0], inf_to_ego.t[1], inf_to_ego.yaw, dt, cfg.tau_c)
print("g_t =", " ".join(f"{v:.3f}" for v in g.tolist()))
assert torch.allclose(g, sample["pair_geometry"], atol=1e-4)

# %%
ego_pts, rsu_pts = clouds_in_ego(ds, spec)
fig, ax = plt.subplots(figsize=(6, 7))
viz.points_bev(ax, ego_pts, rsu_pts, grid, title="ego and RSU; the RSU pose in the ego frame")
viz.pose_arrow(ax, float(g[0]), float(g[1]), inf_to_ego.yaw, length=12.0)
plt.show()
print(f"what to see: the red arrow is the RSU at ({float(g[0]):.1f}, {float(g[1]):.1f}) m, "
      f"{float(torch.hypot(g[0], g[1])):.1f} m from the ego, heading {math.degrees(inf_to_ego.yaw):.0f} deg in the ego frame")

# %% [markdown]
# ## 2. Temporal confidence (Eq. 10 `eq:temporal_confidence`)
#
# $$\kappa_t = \exp\Big(-\frac{|\Delta t|}{\tau_c}\Big)$$
#
# The paper does not give $\tau_c$; our configs use $\tau_c = 0.5$ s, so a message 0.1 s old keeps
# $\kappa = 0.82$ and one 0.5 s old $0.37$. In our data most RSU frames are a few tens of milliseconds
# off; the simulator also writes stale episodes whose lag it draws between 150 and 600 ms, and the cell
# prints the largest lag that occurs in this small subset.

# %%
offsets = np.array([layout.timestamp("infrastructure", p.infrastructure_frame) - layout.timestamp("vehicle", v)
                    for v, p in layout.pairs.items()])
kappas = temporal_confidence(offsets, cfg.tau_c)
print(f"{len(offsets)} pairs: |dt| median {np.median(np.abs(offsets)):.3f} s, max {np.abs(offsets).max():.3f} s; "
      f"kappa < 0.5 in {np.mean(kappas < 0.5):.3f} of them")
assert abs(temporal_confidence(dt, cfg.tau_c) - float(sample["pair_geometry"][5])) < 1e-5
assert cfg.tau_c == 0.5 and (round(temporal_confidence(0.1, 0.5), 2), round(temporal_confidence(0.5, 0.5), 2)) == (0.82, 0.37)

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
ax[0].hist(offsets, bins=40, color="tab:blue")
ax[0].set_xlabel("t_inf - t_veh (s)")
ax[0].set_ylabel("pairs")
viz.kappa_curve(ax[1], cfg.tau_c, dt_max=0.8, dt_mark=dt)
fig.tight_layout()
plt.show()
print(f"what to see: the offsets span {offsets.min():.2f} to {offsets.max():.2f} s; this frame's "
      f"{dt:.2f} s sits at kappa = {temporal_confidence(dt, cfg.tau_c):.2f} on the curve")

# %% [markdown]
# ## 3. A frame with a calibration error
#
# In this frame the RSU calibration written to disk is wrong by the error printed above, so the RSU
# returns land displaced from the ego's returns of the same walls and cars. We draw the cells holding
# returns at least 0.5 m above the ground: magenta where both sensors agree, blue (ego) and red (RSU)
# copies of one structure where they do not. On the right, a frame of the same scene whose
# calibration is correct.

# %%
def elevated_bev(spec):
    """Occupancy of returns 0.5 m above the ground, (ego, RSU) in the ego frame of ``spec``."""
    ego, rsu = clouds_in_ego(ds, spec)
    ground = ground_height(ego)
    return tuple(points_to_bev(above_ground(p, ground, 0.5), grid)[0] for p in (ego, rsu))

same_scene = [s for s in ds.specs if s.sequence == spec.sequence and s.infra is not None]
clean = next((s for s in same_scene if s.frame not in errors), None)
assert clean is not None, "the scene of the chosen frame also has a frame with a correct calibration"
bev_wrong, bev_right = elevated_bev(spec), elevated_bev(clean)
fig, ax = plt.subplots(1, 2, figsize=(10, 6))
viz.bev_overlay(ax[0], *bev_wrong, grid, title=f"frame {spec.frame}: calibration error")
viz.bev_overlay(ax[1], *bev_right, grid, title=f"frame {clean.frame}: correct calibration")
for a in ax:
    a.set_xlim(40, -40)
    a.set_ylim(-30, 70)
fig.tight_layout()
plt.show()


def agreement(bevs):
    """Share of the RSU's elevated cells that also hold an ego elevated return (the magenta share)."""
    ego, rsu = (viz.as_numpy(b) > 0 for b in bevs)
    return float((ego & rsu).sum() / rsu.sum())


print(f"what to see: {100 * agreement(bev_wrong):.0f} % of the RSU's elevated cells are magenta with the "
      f"calibration error, {100 * agreement(bev_right):.0f} % with the correct calibration")

# %% [markdown]
# ## 4. Learned spatial reliability (Eq. 11 `eq:spatial_reliability`)
#
# $$\mathbf{R}_{spa} = \sigma\big(f_{rel}([\mathbf{G}^e; \mathbf{C}^d])\big)$$
#
# A small convolutional head compares the ego temporal feature $\mathbf{G}^e$ with the decoded
# message $\mathbf{C}^d$ at every location of the 64 x 64 feature grid. We run the encoders, the
# message channel and $f_{rel}$ one by one, and compare with the full model's output.

# %%
scene = model.scene
with torch.no_grad():
    enc = scene.agents(batch["bev_ego"], batch["img_ego"], batch["bev_inf"], batch["img_inf"])
    c_dec = scene.channel(enc["I"])["C_d"]  # (1, C_b, h, w) decoded message
    r_spa_map = scene.spatial_reliability(enc["G_e"], c_dec)  # (1, 1, h, w)
    out = model(batch)
r_spa = r_spa_map[0, 0]  # (h, w)
print(f"R_spa: {tuple(r_spa.shape)}, mean {r_spa.mean():.3f}, min {r_spa.min():.3f}, max {r_spa.max():.3f}")
assert torch.allclose(r_spa_map, out["reliability"], atol=1e-5)
assert 0.0 <= float(r_spa.min()) and float(r_spa.max()) <= 1.0

# %% [markdown]
# A controlled experiment on the same frame: we add a known extra translation to the pair's
# `system_error_offset` (which moves every RSU point by that much in the ego frame), rebuild the
# inputs and read the mean of $\mathbf{R}_{spa}$. Whether, and how strongly, it falls with the
# misalignment is what $f_{rel}$ has learned from the calibration errors in the training data.

# %%
def mean_reliability(extra_x):
    shifted = dataclasses.replace(spec, offset=(spec.offset[0] + extra_x, spec.offset[1]))
    with torch.no_grad():
        return float(model(batch_of([ds.build_inputs(shifted)]))["reliability"].mean())

shifts = [0.0, 1.0, 2.0, 4.0, 8.0]
means = [mean_reliability(s) for s in shifts]
print("extra shift (m):   ", "  ".join(f"{s:5.1f}" for s in shifts))
print("mean R_spa:        ", "  ".join(f"{m:5.3f}" for m in means))

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 4.6))
viz.reliability_map(ax[0], r_spa, grid, infra_xy=g[:2], title="$\\mathbf{R}_{spa}$ on the frame with a calibration error")
ax[1].plot(shifts, means, "o-")
for sx, m in zip(shifts, means):
    ax[1].annotate(f"{m:.3f}", (sx, m), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=7)
ax[1].set_ylim(0, 1)  # R_spa lives in [0, 1]: the axis shows the whole range, so the fall is seen at its true size
ax[1].set_xlabel("extra RSU shift along x (m)")
ax[1].set_ylabel("mean R_spa (0 to 1)")
fig.tight_layout()
plt.show()
trend = "falls" if means[-1] < means[0] else "does not fall"
print(f"what to see: the mean of R_spa {trend} with the extra shift, from {means[0]:.3f} to {means[-1]:.3f} at "
      f"{shifts[-1]:g} m, a change of {means[-1] - means[0]:+.3f} ({100 * (means[-1] / means[0] - 1):+.1f} %): on the "
      "full [0, 1] axis the learned reliability "
      + ("barely reacts to this misalignment" if abs(means[-1] - means[0]) < 0.05 else "reacts to this misalignment"))

# %% [markdown]
# ## 5. Effective message (Eq. 12 `eq:effective_message`)
#
# $$\mathbf{R} = \kappa_t \mathbf{R}_{spa}, \qquad \widetilde{\mathbf{C}}^i = \mathbf{R} \odot \mathbf{C}^d$$
#
# The library's `effective_message` applies both reliabilities to the decoded message; the total
# reliability must equal the model's `reliability_total`.

# %%
kappa = batch["pair_geometry"][:, 5]
c_eff, r_total = effective_message(c_dec, r_spa_map, kappa, batch["infra_valid"])
print(f"kappa_t = {float(kappa):.3f}; ||C~|| / ||C^d|| = {c_eff.norm() / c_dec.norm():.3f}")
assert torch.allclose(r_total, out["reliability_total"], atol=1e-6)
assert torch.allclose(r_total, kappa * out["reliability"], atol=1e-6)

# %% [markdown]
# ## 6. Scene fusion and the world feature (Eq. 13 `eq:scene_fusion`, Eq. 14 `eq:world_feature`)
#
# $$\mathbf{F}^c = \mathbf{E} + f_{fus}([\mathbf{E}; \widetilde{\mathbf{C}}^i; \mathbf{F}^{map}]), \qquad
# \mathbf{F}^w = f_{geo}([\mathbf{G}^e; \widetilde{\mathbf{C}}^i]) + \alpha_w \mathbf{F}^c, \quad \alpha_w = \sigma(\eta_w)$$
#
# $\mathbf{F}^c$ feeds the tokens the planner reads; $\mathbf{F}^w$ keeps geometry for the world
# model. To see where the message matters we build both with $\widetilde{\mathbf{C}}^i$ and with it
# set to zero, and map the size of the difference.

# %%
with torch.no_grad():
    f_map = scene.map_encoder(batch["drivable"])
    f_c = scene.fusion(enc["E"], f_map, c_eff)  # eq:scene_fusion
    f_w = scene.world_feature(enc["G_e"], f_c, c_eff)  # eq:world_feature
    f_c0 = scene.fusion(enc["E"], f_map, torch.zeros_like(c_eff))
    f_w0 = scene.world_feature(enc["G_e"], f_c0, torch.zeros_like(c_eff))
    reference = scene(batch)
assert torch.allclose(f_c, reference["F_c"], atol=1e-5) and torch.allclose(f_w, reference["F_w"], atol=1e-5)
print(f"alpha_w = {float(scene.world_feature.alpha.detach()):.3f}")
print(f"message share: ||F^c - F^c(0)|| / ||F^c|| = {(f_c - f_c0).norm() / f_c.norm():.3f}, "
      f"||F^w - F^w(0)|| / ||F^w|| = {(f_w - f_w0).norm() / f_w.norm():.3f}")

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 4.6))
viz.bev_image(ax[0], (f_c - f_c0)[0].norm(dim=0), grid, cmap="magma", title="$\\|\\mathbf{F}^c - \\mathbf{F}^c(\\tilde{\\mathbf{C}} = 0)\\|$", colorbar=True)
viz.bev_image(ax[1], (f_w - f_w0)[0].norm(dim=0), grid, cmap="magma", title="$\\|\\mathbf{F}^w - \\mathbf{F}^w(\\tilde{\\mathbf{C}} = 0)\\|$", colorbar=True)
fig.tight_layout()
plt.show()
print(f"what to see: where the message changes the fused features; the largest change is "
      f"{float((f_c - f_c0)[0].norm(dim=0).max()):.2f} in F^c and {float((f_w - f_w0)[0].norm(dim=0).max()):.2f} in F^w")

# %% [markdown]
# ## 7. The message under faults, over the validation split
#
# The same library code as `python -m v2xwam_lite evaluate --faults` (module `v2xwam_lite.faults`)
# scores the model with a degraded message, here on a subset of its suite:
#
# * **delay** $d$: the roadside content is $d$ seconds staler (points inside each moving actor's box
#   moved back by $-\mathbf{v}d$) and the timestamps say so, so $\kappa_t$ falls;
# * **delay, hidden**: the same stale content with the clean timestamps, so $\kappa_t$ does not
#   fall. The gap between the two is what the attenuation by $\kappa_t$ buys (or costs);
# * **calibration error** of $m$ metres or a yaw error in degrees: the ego places the roadside data
#   with a wrong transform, and $\mathbf{g}_t$ is built from that believed transform;
# * the **ego-only** level: the message dropped, as for a frame without a roadside partner.

# %%
from v2xwam_lite.faults import Fault, evaluate_model_faults, plot_fault_curves

faults = ([Fault(kind, d) for kind in ("delay", "delay_hidden") for d in (0.3, 1.0)]
          + [Fault("calib_m", m) for m in (1.0, 2.0)] + [Fault("calib_deg", 5.0)])
fault_result = evaluate_model_faults(model, cfg, ds, faults)
rows = {r["name"]: r for r in fault_result["rows"]}
for name, r in rows.items():
    m = r["metrics"]
    print(f"{name:30s} kappa {r['kappa']:.2f}  L2 {m['l2_avg']:.2f} m  IoU {m['iou_avg']:.1f} %")
display(plot_fault_curves(fault_result))
ego_row = "ego-only (message dropped)"
faulted = {n: r["metrics"] for n, r in rows.items() if n not in ("clean", ego_row)}
worst = min(faulted, key=lambda n: faulted[n]["iou_avg"])
below = [n for n, m in faulted.items() if m["iou_avg"] < rows[ego_row]["metrics"]["iou_avg"]]
print(f"what to see: the IoU curves fall from {rows['clean']['metrics']['iou_avg']:.1f} % (clean) to "
      f"{faulted[worst]['iou_avg']:.1f} % at the worst fault ({worst}); below the ego-only level "
      f"({rows[ego_row]['metrics']['iou_avg']:.1f} %): {', '.join(below) or 'none of them'}")
clean_iou = rows["clean"]["metrics"]["iou_avg"]
above = [n for n, m in faulted.items() if m["iou_avg"] > clean_iou]
print("not every fault costs IoU: " + (", ".join(f"{n} scores {faulted[n]['iou_avg']:.1f} % against "
                                                  f"{clean_iou:.1f} % clean ({faulted[n]['iou_avg'] - clean_iou:+.1f} "
                                                  "points)" for n in above)
                                       + "; stale content cannot carry more of the present than the fresh message, "
                                       "so on 20 samples read such a gain as noise of the split, not as a benefit"
                                       if above else "no fault scores above the clean message"))
print(f"kappa_t under the hidden delays: {rows['delay_hidden 0.3 s']['kappa']:.2f} and "
      f"{rows['delay_hidden 1 s']['kappa']:.2f}, the clean pairs' own mean {rows['clean']['kappa']:.2f} (not 1: the "
      "pairs already have small timestamp offsets)")

# %%
assert all(r["finite"] for r in fault_result["rows"]), "no fault may produce NaN or inf"
clean, ego = rows["clean"]["metrics"], rows["ego-only (message dropped)"]["metrics"]
assert rows["delay 1 s"]["kappa"] < rows["delay 0.3 s"]["kappa"] < rows["clean"]["kappa"]
assert abs(rows["delay_hidden 1 s"]["kappa"] - rows["clean"]["kappa"]) < 1e-6
assert clean["iou_avg"] > ego["iou_avg"], "the clean message improves the predicted world"
assert rows["calib_m 2 m"]["metrics"]["iou_avg"] < rows["calib_m 1 m"]["metrics"]["iou_avg"] < clean["iou_avg"]

# %% [markdown]
# **What this checkpoint does under faults** (computed from the rows above, on our benchmark). The
# clean message should lift occupied IoU above the ego-only level and every fault should give some of
# that back; the cell states where this trained model stands on each, good or bad.

# %%
def delta(a, b):
    return f"{a:.1f} % against {b:.1f} % ({a - b:+.1f} points)"


flagged, hidden = rows["delay 1 s"], rows["delay_hidden 1 s"]
f_iou, h_iou = flagged["metrics"]["iou_avg"], hidden["metrics"]["iou_avg"]
yaw = rows["calib_deg 5 deg"]["metrics"]["iou_avg"]
print(f"* the clean message: IoU {delta(clean['iou_avg'], ego['iou_avg'])} with the message dropped")
print(f"* a 5 deg yaw error: IoU {delta(yaw, ego['iou_avg'])} ego-only, "
      + ("worse than no message at all" if yaw < ego["iou_avg"] else "still better than no message"))
print(f"* a 1 s delay, flagged (kappa {flagged['kappa']:.2f}) against hidden (kappa {hidden['kappa']:.2f}): "
      f"IoU {delta(f_iou, h_iou)}; "
      + ("attenuating by kappa helps: the stale content is worth less than the clean timestamps claim"
         if f_iou > h_iou else "attenuating by kappa costs IoU: with tau_c = 0.5 s the temporal confidence "
         "is more pessimistic than this model needs"))
better = "helps" if clean["l2_avg"] < ego["l2_avg"] else "does not help"
print(f"* planning: avg L2 {clean['l2_avg']:.2f} m with the message, {ego['l2_avg']:.2f} m without: "
      f"on this split the message {better} the planner")

# %% [markdown]
# None of this is a statement about the paper's model on real data. The validation split is small
# (20 samples), so differences of a few hundredths of a metre are within what one sample can move;
# `python -m v2xwam_lite evaluate --faults --data ...` runs the whole suite on a larger set.

# %% [markdown]
# ## 8. The running example: how much of the message about the hidden car gets through
#
# The running example's car (notebook 01) reaches the ego only through the message. How much of it
# gets through is $\mathbf{R} = \kappa_t \mathbf{R}_{spa}$ at the car's cells: we compare it there
# with the rest of the grid, and the effective message $\widetilde{\mathbf{C}}^i = \mathbf{R} \odot
# \mathbf{C}^d$ likewise.

# %%
run = running_example_run(model, ds)
ex_batch = run["batch"]
with torch.no_grad():
    ex_enc = scene.agents(ex_batch["bev_ego"], ex_batch["img_ego"], ex_batch["bev_inf"], ex_batch["img_inf"])
    ex_cd = scene.channel(ex_enc["I"])["C_d"]
ex_c, ex_r = effective_message(ex_cd, run["out"]["reliability"][None], ex_batch["pair_geometry"][:, 5],
                               ex_batch["infra_valid"])
assert torch.allclose(ex_r[0], run["out"]["reliability_total"], atol=1e-6)
car = torch.from_numpy(example_cells(run["example"], grid, 0).reshape(64, 2, 64, 2).any(axis=(1, 3)))
r_ex, c_norm = ex_r[0, 0], ex_c[0].norm(dim=0)  # (64, 64) each
print(f"kappa_t of the pair: {float(ex_batch['pair_geometry'][0, 5]):.3f}")
print(f"R = kappa R_spa on the car's {int(car.sum())} cells: {float(r_ex[car].mean()):.3f}; on the whole grid "
      f"{float(r_ex.mean()):.3f}")
print(f"||C~|| on the car's cells: {float(c_norm[car].mean()):.3f}; elsewhere {float(c_norm[~car].mean()):.3f}")
cd_norm = ex_cd[0].norm(dim=0)  # (64, 64) ||C^d||
print(f"||C^d|| on the car's cells: {float(cd_norm[car].mean()):.3f}; elsewhere {float(cd_norm[~car].mean()):.3f}")
passes = "more" if r_ex[car].mean() > r_ex.mean() else "less"
larger = "larger" if c_norm[car].mean() > c_norm[~car].mean() else "smaller"
cd_ratio = float(cd_norm[car].mean() / cd_norm[~car].mean())
print(f"-> the learned reliability lets {passes} of the message through at the hidden car than on average; the "
      f"effective message there is {larger} than elsewhere, because the decoded message C^d is "
      f"{cd_ratio:.1f} times as large on the car's cells as elsewhere, "
      + ("which outweighs the lower reliability" if passes == "less" and larger == "larger"
         else "and the reliability scales it further" if passes == "more" else "and the reliability scales it down"))

# %% [markdown]
# ## 9. Widget: put a fault on one sample and watch the model answer
#
# Section 7 averaged each fault over the split. Here it acts on one sample: the frame of section 3
# with a correct calibration, so the fault you choose is its only error. Each choice re-reads the
# sample through `FaultyDataset` and runs the model again: the left panel is the total reliability
# $\mathbf{R} = \kappa_t \mathbf{R}_{spa}$ the model computes for the faulted input (the star is where
# the ego believes the roadside unit is), the right panel the predicted occupancy at 1.5 s (truth in
# blue) with the refined plan and the logged future. A flagged delay lowers $\kappa_t$ and dims the
# whole map; a hidden delay or a calibration error leaves $\kappa_t$ alone, and only $\mathbf{R}_{spa}$
# can react. The static figures show the widget at two values of its magnitude slider for the flagged
# delay (0 s, the clean input, and 1 s); the lines under them measure the response, and add a 2 m
# calibration shift for comparison.

# %%
clean_index = ds.specs.index(next(s for s in same_scene if s.frame not in errors))  # section 3's clean frame
base = fault_sample(model, ds, clean_index)
late = fault_sample(model, ds, clean_index, Fault("delay", 1.0))
shift = fault_sample(model, ds, clean_index, Fault("calib_m", 2.0))
for r, name in ((base, "delay, flagged 0 s (clean)"), (late, "delay, flagged 1 s")):
    display(viz.fault_sample_figure(r["reliability"], r["occ"], grid, r["gt"], r["plan"], r["gt_traj"],
                                    r["infra_xy"], name))
for name, r in (("clean", base), ("delay, flagged 1 s", late), ("calibration shift 2 m", shift)):
    print(f"{name:22s} kappa_t {r['kappa']:.2f}  mean R {float(r['reliability'].mean()):.3f}  "
          f"IoU {r['iou']:.1f} %  L2 {r['l2']:.2f} m")
assert late["kappa"] < base["kappa"], "a flagged delay lowers kappa_t"
assert abs(shift["kappa"] - base["kappa"]) < 1e-6, "a calibration error does not change the timestamps"
print(f"response of the magnitude slider, flagged delay 0 s -> 1 s: kappa_t {base['kappa']:.2f} -> {late['kappa']:.2f}, "
      f"mean R {float(base['reliability'].mean()):.3f} -> {float(late['reliability'].mean()):.3f} (the whole left map "
      f"dims), IoU {base['iou']:.1f} % -> {late['iou']:.1f} %, L2 {base['l2']:.2f} -> {late['l2']:.2f} m; the "
      f"occupancy moves by {float((late['occ'] - base['occ']).abs().max()):.2f} at most in one cell")
print("with a 2 m calibration shift instead: kappa_t is unchanged; any change of R comes from the learned R_spa, and the "
      f"occupancy moves by {float((shift['occ'] - base['occ']).abs().max()):.2f} at most in one cell")

# %%
# NBVAL_IGNORE_OUTPUT
fault_explorer(model, ds, clean_index, kind="delay", magnitude=0.5)

# %% [markdown]
# ## Takeaways
#
# * The ego trusts the message through two factors: the temporal confidence $\kappa_t$, computed from the
#   timestamp offset alone (Eq. 10), and a learned spatial reliability map $\mathbf{R}_{spa}$ (Eq. 11).
# * The effective message is the decoded message scaled cell by cell by $\kappa_t \mathbf{R}_{spa}$ (Eq.
#   12); fusion adds it to the ego's features (Eq. 13-14).
# * Delays and calibration errors are faults the model can only partly detect: a hidden delay leaves
#   $\kappa_t$ at the value the clean timestamps give, and a calibration error moves the roadside
#   content to the wrong place. What this checkpoint measured (cell below):

# %%
print(f"* a hidden 1 s delay leaves kappa_t at {rows['delay_hidden 1 s']['kappa']:.2f}, the clean pairs' mean "
      f"(a flagged one lowers it to {rows['delay 1 s']['kappa']:.2f})")
print(f"* the clean message lifts occupied IoU from {ego['iou_avg']:.1f} % (ego-only) to {clean['iou_avg']:.1f} %; "
      f"a 5 deg yaw error brings it to {yaw:.1f} %")
print(f"* the hidden 1 s delay scores {h_iou:.1f} % against {clean['iou_avg']:.1f} % clean: "
      + ("higher, within what a 20-sample split can move" if h_iou > clean["iou_avg"] else "lower, as stale content should"))
print(f"* R_spa moves from {means[0]:.3f} to {means[-1]:.3f} under an extra {shifts[-1]:g} m shift: the learned "
      "reliability " + ("barely reacts" if abs(means[-1] - means[0]) < 0.05 else "reacts") + " to the misalignment")
assert abs(rows["delay_hidden 1 s"]["kappa"] - rows["clean"]["kappa"]) < 1e-6 and len(ds) == 20

# %% [markdown]
# ## What we checked
#
# * The sample's $\mathbf{g}_t$ equals `pair_geometry` recomputed from the calibration chain, and its
#   $\kappa_t$ equals $\exp(-|\Delta t|/\tau_c)$.
# * $\mathbf{R}_{spa}$ is a map in [0, 1]; the model's total reliability is exactly
#   $\kappa_t \mathbf{R}_{spa}$, and `effective_message` reproduces it.
# * Recomputing $\mathbf{F}^c$ and $\mathbf{F}^w$ with the library's fusion modules gives the scene
#   encoder's own features.
# * Under every fault the outputs stay finite; $\kappa_t$ falls with the flagged delay and not with
#   the hidden one; the clean message beats ego-only on IoU and a larger calibration error costs more.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/04_reliability_and_fusion.md`](solutions/04_reliability_and_fusion.md).
#
# 1. Repeat the shift experiment on a frame *without* an injected calibration error, and with shifts
#    along y. Is the learned reliability more sensitive along one axis?
# 2. With the widget's flagged delay, find the delay at which $\kappa_t$ halves for $\tau_c = 0.5$ s.
#    Check it against $\tau_c \ln 2$ (mind the frame's own offset).
# 3. Train a short model with `ModelConfig.lite().replace(reliability=False)` (R = 1) and compare how
#    much of $\mathbf{F}^w$ the message changes on this frame.
# 4. Run `python -m v2xwam_lite evaluate --ckpt data_samples/checkpoints/lite_default.pt --faults` for
#    the whole suite (corrupted codes, half the roadside points). Which fault costs the most IoU per
#    unit of damage? Rebuild the model with a larger $\tau_c$ (`cfg.replace(tau_c=1.0)`, same weights):
#    does the flagged delay now keep as much IoU as the hidden one?
