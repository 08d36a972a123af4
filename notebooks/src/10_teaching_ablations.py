# %% [markdown]
# # 10 · Teaching ablations: what each switch removes
#
# **What this notebook teaches.** The ablation study of paper Sec. 4.4 (Table 4) and how our code
# reproduces each of its variants:
#
# 1. the paper's Table 4;
# 2. the seven switches on `ModelConfig` and exactly what each removes from the model;
# 3. the switches that keep the parameters, flipped on the shipped trained weights: what they do in
#    the forward pass (this is NOT a retrained ablation);
# 4. the switches that change the architecture, checked on a freshly initialised tiny model: what
#    the variant can no longer see;
# 5. the retrained ablation suite: seven models, three seeds each, beside the paper's Table 4, and
#    which of the paper's directions hold on our benchmark.
#
# **Prerequisites.** Notebooks 01 to 08 (each switch removes a part explained there).
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and our CPU-trained lite models, except the paper's Table 4,
# > which is quoted from the paper (real V2X-Seq-SPD data). Our retrained table is a teaching
# > measurement on a synthetic benchmark with a CPU-sized budget; it does not reproduce Table 4.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import math

import matplotlib.pyplot as plt
import torch
from IPython.display import display

from v2xwam_lite.config import ModelConfig
from v2xwam_lite.contract import COMMANDS
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import occupied_iou
from v2xwam_lite.model.comm import config_message_nbytes
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.notebooks import (batch_of, load_default_model, open_dataset, pick, running_example,
                                   sample_commands)
from v2xwam_lite.checkpoint import load_model_state
from v2xwam_lite.widgets import ablation_explorer, ablation_figure, edit_plan, world_under_plan

# %% [markdown]
# ## 1. The paper's Table 4 (real V2X-Seq-SPD, quoted)
#
# Each variant is retrained under the same protocol as the full model; averages over 1-3 s.
#
# | Method | Avg. L2 (m) ↓ | Avg. Collision (%) ↓ | Avg. Occupied IoU (%) ↑ | Avg. Flow EPE (m) ↓ |
# | --- | --- | --- | --- | --- |
# | Ego Only | 1.11 | 0.05 | 19.80 | 1.15 |
# | w/o Action Conditioning | 1.15 | 0.02 | 23.02 | 1.09 |
# | w/o Flow Transport | 1.02 | 0.24 | 22.40 | 1.10 |
# | w/o Reliability | 1.22 | 0.10 | 22.15 | 1.15 |
# | w/o Temporal Modeling | 1.10 | 0.08 | 20.58 | 1.46 |
# | w/o World-Action Coupling | 1.08 | 0.02 | 22.82 | 1.14 |
# | V2X-WAM (full) | **0.97** | **0.01** | **23.07** | **1.08** |
#
# The paper reads it as: cooperative sensing helps planning and the predicted world (Ego Only); the
# reliability mechanism matters most for planning; temporal history matters most for flow; action
# conditioning makes the imagined world relevant to the plan (L2) more than it changes the world
# metrics; flow transport matters most for collisions. The same numbers as bars, each variant's change
# from the full model (positive = worse):

# %%
from v2xwam_lite.ablate import FULL as FULL_NAME, PAPER_TABLE4

TABLE4 = {k: v for k, v in PAPER_TABLE4.items() if k != FULL_NAME}
FULL = PAPER_TABLE4[FULL_NAME]  # V2X-WAM, Table 4 of the paper
fig, axes = plt.subplots(1, 4, figsize=(15, 3.4), sharey=True)
metrics = ("L2 (m)", "collision (%)", "occupied IoU (points)", "flow EPE (m)")
for k, (ax, metric) in enumerate(zip(axes, metrics)):
    worse = [(v[k] - FULL[k]) * (-1 if k == 2 else 1) for v in TABLE4.values()]  # IoU: lower is worse
    ax.barh(list(TABLE4), worse, color=["tab:red" if w > 0 else "tab:green" for w in worse])
    ax.axvline(0, color="k", lw=0.8)
    ax.set_title(f"{metric}: change vs full", fontsize=9)
axes[0].invert_yaxis()
fig.suptitle("Paper Table 4 (real V2X-Seq-SPD, retrained variants), quoted", fontsize=10)
fig.tight_layout()
plt.show()
paper_worse = {m: {v: (row[k] - FULL[k]) * (-1 if k == 2 else 1) for v, row in TABLE4.items()}
               for k, m in enumerate(metrics)}
print("what to see: the longest bar of each panel: " + "; ".join(
    f"{m} {max(w, key=w.get)} ({w[max(w, key=w.get)]:+.2f})" for m, w in paper_worse.items())
    + f"; {sum(x > 0 for w in paper_worse.values() for x in w.values())} of 24 bars are red (worse than full)")

# %% [markdown]
# ## 2. The switches, and what each removes in our code
#
# | switch (default) | Table 4 row | what is removed |
# | --- | --- | --- |
# | `use_infra` (True) | Ego Only | the whole infrastructure branch: the RSU is not encoded, no message is sent (`message_q` None, 0 bytes), no reliability; scene fusion reads $[\mathbf{E}; \mathbf{F}^{map}]$, $\mathbf{F}^w$ reads $\mathbf{G}^e$ only, $\mathbf{F}^h$ has no message term, the pair-geometry condition token is zero; the infrastructure inputs are not read |
# | `action_conditioning` (True) | w/o Action Conditioning | the action embedding $\mathbf{e}^a_\tau$ in the world model's modulation (Eq. 24 (`eq:affine_parameters`) uses $\mathbf{e}^t_\tau$ alone), so the predicted world no longer depends on the preliminary plan; refinement stays |
# | `flow_transport` (True) | w/o Flow Transport | the transport and the mixing: $\hat{\mathbf{O}}_\tau = \hat{\mathbf{O}}^{dir}_\tau$ ($\mu_\tau$ = 1; `occ_transport` mirrors the direct occupancy); flow is still predicted and supervised |
# | `reliability` (True) | w/o Reliability | $\kappa_t$ and the learned $\mathbf{R}_{spa}$: $\mathbf{R}$ = 1 where a message arrived, $\widetilde{\mathbf{C}}^i = \mathbf{C}^d$ |
# | `temporal` (True) | w/o Temporal Modeling | the BEV history: the encoder sees $\mathbf{B}_t$ only (3 channels), no differences, no local correlation and no $f_{mot}$; the high-resolution stem sees $\mathbf{B}_t$ only. The ego position history (a condition token) is kept |
# | `coupling` (True) | w/o World-Action Coupling | both directions: no refinement ($\hat{\mathbf{P}} = \hat{\mathbf{P}}^{(0)}$) and no action conditioning |
# | `dense_fusion` (False) | (the communication baseline, not in Table 4) | True removes the INT8 quantization: the message is sent as dense float32 |
#
# Which switches change the set of parameters decides what we can show without retraining. We build
# each variant of the shipped model's configuration (the lite preset) and compare its parameters;
# the message bytes follow from the configuration alone.

# %%
model, cfg = load_default_model()
SWITCHES = {"Ego Only": {"use_infra": False}, "w/o Action Conditioning": {"action_conditioning": False},
            "w/o Flow Transport": {"flow_transport": False}, "w/o Reliability": {"reliability": False},
            "w/o Temporal Modeling": {"temporal": False}, "w/o World-Action Coupling": {"coupling": False},
            "dense float32 message": {"dense_fusion": True}}
full_shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
same_params = {}
print(f"{'variant':28s}{'parameters':>12s}{'same set':>10s}{'B/message':>11s}")
print(f"{'V2X-WAM (full)':28s}{sum(p.numel() for p in model.parameters()):12,d}{'':>10s}"
      f"{config_message_nbytes(cfg):11,d}")
for name, switch in SWITCHES.items():
    variant = V2XWAM(cfg.replace(**switch))
    same_params[name] = {k: tuple(v.shape) for k, v in variant.state_dict().items()} == full_shapes
    n = sum(p.numel() for p in variant.parameters())
    print(f"{name:28s}{n:12,d}{'yes' if same_params[name] else 'no':>10s}{config_message_nbytes(variant.cfg):11,d}")

# %%
assert [k for k, v in same_params.items() if v] == ["w/o Action Conditioning", "w/o Flow Transport",
                                                   "w/o World-Action Coupling", "dense float32 message"]
assert config_message_nbytes(cfg.replace(use_infra=False)) == 0
assert config_message_nbytes(cfg.replace(dense_fusion=True)) == 4 * cfg.msg_channels * cfg.msg_height * cfg.msg_width

# %% [markdown]
# ## 3. Switches that keep the parameters, on the shipped weights
#
# For four switches the shipped trained weights load unchanged, so we can flip the switch on them and
# watch what changes in one forward pass. **This is not the ablation of Table 4**: a Table-4 variant
# is trained from scratch with the switch, and learns to do without the part it lacks. Flipping a
# switch on weights trained with the part shows what the part contributes to *this* trained model,
# nothing more.
#
# We take the running example of notebooks 01-08 (`running_example`: the validation sample whose
# logged path comes closest to an actor that only the roadside unit sees).

# %%
grid = BEVGrid(cfg.grid)
ds = open_dataset("val", cfg)
example = running_example(ds)
index = example["index"]
sample = ds[index]
batch = batch_of([sample])
print(f"the running example: validation sample {index}, route command {COMMANDS[sample_commands(ds)[index]]}; "
      f"a {example['type']} only the roadside unit sees comes within {example['distance']:.1f} m of the logged "
      f"path at {example['step'] * cfg.step_dt:g} s")


def same_weights(**switch):
    """The shipped weights in a model built with switches flipped (only where the parameters agree)."""
    variant = V2XWAM(cfg.replace(**switch)).eval()
    load_model_state(variant, model.state_dict())
    return variant


kept = {name: sw for name, sw in SWITCHES.items() if same_params[name]}
variants = {name: same_weights(**sw) for name, sw in kept.items()}
with torch.no_grad():
    raw = {"default": model(batch), **{name: m(batch) for name, m in variants.items()}}
outputs = {name: pick(out) for name, out in raw.items()}
print(f"sample {index}; variants on the shipped weights: {', '.join(kept)}")

# %% [markdown]
# What each switch must do by construction:
#
# * **w/o Flow Transport**: $\hat{\mathbf{O}} = \hat{\mathbf{O}}^{dir}$ and $\mu_\tau = 1$; the direct
#   occupancy itself is the default model's (the transport comes after it).
# * **w/o World-Action Coupling**: $\hat{\mathbf{P}} = \hat{\mathbf{P}}^{(0)}$ exactly; the preliminary plan
#   is the default one (the planner is upstream of the world model).
# * **w/o Action Conditioning** and **w/o Coupling**: the world model gives the same future for any
#   plan. We feed it the planner's $\hat{\mathbf{P}}^{(0)}$ and a plan at half the speed (`edit_plan`).
# * **dense float32 message**: nothing is quantized (`message_q` None, 196,608 bytes).

# %%
d, nft, nco = outputs["default"], outputs["w/o Flow Transport"], outputs["w/o World-Action Coupling"]
assert torch.equal(nft["occ"], nft["occ_direct"]) and bool((raw["w/o Flow Transport"]["mu_mix"] == 1).all())
assert torch.allclose(nft["occ_direct"], d["occ_direct"], atol=1e-6)
assert torch.equal(nco["traj"], nco["traj_prelim"]) and float(nco["traj_delta"].abs().max()) == 0.0
assert torch.allclose(nco["traj_prelim"], d["traj_prelim"], atol=1e-6)
dense = raw["dense float32 message"]
assert dense["message_q"] is None and dense["message_bytes"] == config_message_nbytes(cfg.replace(dense_fusion=True))

with torch.no_grad():
    scene = model.scene(batch)  # identical for these variants: none of their switches acts on the scene
    p0, slow = raw["default"]["traj_prelim"], edit_plan(raw["default"]["traj_prelim"], speed_scale=0.5)
    plan_effect = {}
    for name, m in (("default", model), ("w/o Action Conditioning", variants["w/o Action Conditioning"]),
                    ("w/o World-Action Coupling", variants["w/o World-Action Coupling"])):
        plan_effect[name] = float((world_under_plan(m, scene, p0)["occ"] - world_under_plan(m, scene, slow)["occ"])
                                  .abs().max())
for name, v in plan_effect.items():
    print(f"{name:28s} max |occupancy change| when the plan is slowed to half speed: {v:.4f}")
assert plan_effect["w/o Action Conditioning"] == 0.0 and plan_effect["w/o World-Action Coupling"] == 0.0

# %% [markdown]
# How far each flipped switch moves this sample's outputs from the default: the largest change of an
# occupancy probability, the IoU at threshold 0.30 against the true occupancy at 1, 2 and 3 s, and how
# far the last refined waypoint moves.

# %%
valid = batch["world_valid"]
print(f"{'':28s}{'max |dO|':>9s}{'IoU 1s':>8s}{'IoU 2s':>8s}{'IoU 3s':>8s}{'dP_T':>9s}")
for name, out in outputs.items():
    iou = occupied_iou(out["occ"][None], batch["occ"], valid)
    shift = float((out["traj"][-1] - d["traj"][-1]).norm())
    change = float((out["occ"] - d["occ"]).abs().max())
    print(f"{name:28s}{change:9.4f}{iou['1s']:8.2f}{iou['2s']:8.2f}{iou['3s']:8.2f}{shift:8.2f}m")

# %% [markdown]
# The static figure: the flow-transport switch at 3 s (left the default, then the variant, their
# difference and the plans). The widget lets you pick the variant and the horizon.

# %%
fig, info = ablation_figure(outputs, "w/o Flow Transport", sample, grid, step=6, step_dt=cfg.step_dt)
display(fig)
print(f"what to see: switching transport off on these weights changes an occupancy probability by "
      f"{info['max_abs_occ_diff']:.3f} at most at 3 s; the IoU goes from {info['iou_reference']:.2f} % to "
      f"{info['iou_variant']:.2f} % and the final waypoint moves {info['traj_shift_m']:.2f} m")

# %% [markdown]
# What the widget's controls do, shown at two values without a kernel: the same variant at the first
# horizon step (0.5 s) against the 3 s above, then another variant at 3 s.

# %%
fig1, info1 = ablation_figure(outputs, "w/o Flow Transport", sample, grid, step=1, step_dt=cfg.step_dt)
display(fig1)
fig2, info2 = ablation_figure(outputs, "w/o World-Action Coupling", sample, grid, step=6, step_dt=cfg.step_dt)
display(fig2)
print(f"response (step slider, w/o Flow Transport): max |occupancy change| {info1['max_abs_occ_diff']:.3f} at "
      f"0.5 s against {info['max_abs_occ_diff']:.3f} at 3 s; IoU {info1['iou_reference']:.2f} % -> "
      f"{info1['iou_variant']:.2f} % at 0.5 s")
print(f"response (variant menu, at 3 s): w/o World-Action Coupling changes an occupancy probability by "
      f"{info2['max_abs_occ_diff']:.3f} at most and moves the final waypoint {info2['traj_shift_m']:.2f} m, against "
      f"{info['max_abs_occ_diff']:.3f} and {info['traj_shift_m']:.2f} m without flow transport")

# %%
# NBVAL_IGNORE_OUTPUT
ablation_explorer(outputs, sample, grid, step=6, step_dt=cfg.step_dt)

# %% [markdown]
# ## 4. Switches that change the architecture, on an untrained tiny model
#
# Ego Only, w/o Reliability and w/o Temporal Modeling build a different set of modules, so the shipped
# weights do not fit them. What these variants can no longer see does not depend on training, so we
# check it on freshly initialised (seeded) tiny models and one real validation sample rebuilt on the
# tiny preset's 32 x 32 grid:
#
# * **Ego Only**: the output is the same whatever the infrastructure inputs hold; the full model's is not;
# * **w/o Reliability**: $\mathbf{R} = 1$ and $\kappa_t = 1$ where a message arrived, while the full
#   model's $\kappa_t = \exp(-|\Delta t| / \tau_c)$ (Eq. 10 `eq:temporal_confidence`) comes from the pair geometry;
# * **w/o Temporal Modeling**: the output is the same whatever the past BEV frames hold; the full model's
#   is not.

# %%
tiny = ModelConfig.tiny()
tiny_batch = batch_of([open_dataset("val", tiny)[index]])
gen = torch.Generator().manual_seed(0)
other_infra = {**tiny_batch, "img_inf": torch.rand(tiny_batch["img_inf"].shape, generator=gen),
               "bev_inf": torch.rand(tiny_batch["bev_inf"].shape, generator=gen),
               "pair_geometry": tiny_batch["pair_geometry"] * 0.5}
other_past = dict(tiny_batch)
for key in ("bev_ego", "bev_inf"):
    x = tiny_batch[key].clone()
    x[:, :-1] = torch.rand(x[:, :-1].shape, generator=gen)  # every frame but the current one
    other_past[key] = x


def tiny_model(**switch):
    torch.manual_seed(0)
    return V2XWAM(tiny.replace(**switch)).eval()


def max_change(m, a, b, key="occ"):
    with torch.no_grad():
        return float((m(a)[key] - m(b)[key]).abs().max())


full_t, ego_t, norel_t, notemp_t = tiny_model(), tiny_model(use_infra=False), tiny_model(reliability=False), \
    tiny_model(temporal=False)
rows = {"Ego Only: other infrastructure inputs": (max_change(full_t, tiny_batch, other_infra),
                                                  max_change(ego_t, tiny_batch, other_infra)),
        "w/o Temporal: other past BEV frames": (max_change(full_t, tiny_batch, other_past),
                                                max_change(notemp_t, tiny_batch, other_past))}
print(f"{'max |occupancy change| for':40s}{'full':>9s}{'variant':>9s}")
for name, (f, v) in rows.items():
    print(f"{name:40s}{f:9.4f}{v:9.4f}")
assert all(v == 0.0 and f > 0.0 for f, v in rows.values())

# %%
with torch.no_grad():
    out_full, out_norel, out_ego = full_t(tiny_batch), norel_t(tiny_batch), ego_t(tiny_batch)
dt = float(tiny_batch["pair_geometry"][0, 4])
print(f"pair offset dt = {dt:.3f} s: kappa full {float(out_full['kappa'][0]):.3f}, w/o reliability "
      f"{float(out_norel['kappa'][0]):.3f}; mean R full {float(out_full['reliability_total'].mean()):.3f}, "
      f"w/o reliability {float(out_norel['reliability_total'].mean()):.3f}")
assert abs(float(out_full["kappa"][0]) - float(torch.exp(torch.tensor(-abs(dt) / tiny.tau_c)))) < 1e-5
assert bool(tiny_batch["infra_valid"][0]) and bool((out_norel["reliability_total"] == 1).all())
assert out_ego["message_bytes"] == 0 and out_ego["message_q"] is None

# %% [markdown]
# ## 5. The retrained ablations
#
# A row of Table 4 is a model trained from scratch with its switch, under the same recipe, data and
# evaluation as the full model, compared over several seeds. One command retrains all seven, three
# seeds each, and writes the table (`v2xwam_lite/ablate.py`):
#
# ```bash
# python -m v2xwam_lite synth --out sim272 --scenes 272 --seed 11 --duration 20 --val-fraction 0.1177
# python -m v2xwam_lite ablate --data sim272 --cache-dir cache272 --out runs/ablate
# ```
#
# Every variant gets the shipped default's own training set (6,480 samples of 240 scenes), the same
# seeds (0, 1 and 2: initialisation, data order, augmentation), 1,464 steps of batch 8 (the lite width's
# budget in the sizing study, `benchmarks/results/sizing/`: 20 minutes of optimizer steps on 2 cores),
# the same optimizer and schedule, and is scored with its final EMA weights on the 864 validation
# samples of 32 held-out scenes. The 21 runs took about 12 process-hours on this 2-core CPU, two
# one-thread runs side by side (about 30 minutes of wall time each, about 6 h 40 min in all). The table and
# the seed-0 checkpoints are shipped in `data_samples/checkpoints/ablations/`; its README gives the
# details.

# %%
import json

from v2xwam_lite import viz
from v2xwam_lite.ablate import ABLATIONS, HIGHER_IS_BETTER, METRICS, SUBSET_NOTES, evaluate_checkpoints, slug
from v2xwam_lite.evaluate import joint_criterion, model_from_checkpoint
from v2xwam_lite.notebooks import REPO, data_root

ABL = data_root() / "checkpoints" / "ablations"
suite = json.loads((ABL / "ablation.json").read_text())
budget, table = suite["budget"], suite["table"]  # table: {variant: {metric: [mean, half-range], "seeds"}}
print(f"budget: {budget['steps']} steps x batch {budget['batch_size']}, lr {budget['lr']}, seeds {budget['seeds']}, "
      f"scored on {budget['data']} split {budget['val_split']!r}; mean ± half-range over the seeds")
print(f"{'variant':28s}{'L2 (m)':>13s}{'col. (%)':>13s}{'IoU (%)':>14s}{'EPE (m)':>13s}   paper: L2 / col. / IoU / EPE")
for v, row in table.items():
    cells = "".join(f"{row[m][0]:7.2f} ± {row[m][1]:.2f}" for m in METRICS)
    print(f"{v:28s}{cells}   " + " / ".join(f"{x:.2f}" for x in PAPER_TABLE4[v]))

# %% [markdown]
# Is the budget long enough? We measure it on the joint validation criterion of notebook 09 (lower is
# better) on this validation split: the untrained lite model scores 3.18 and the shipped default,
# trained 6,480 steps, 1.90. The full model of the suite should cover at least 70 % of that way.

# %%
untrained = json.loads((REPO / "benchmarks/results/sizing/untrained.json").read_text())["0"]["criterion"]
val_log = (REPO / "benchmarks/results/default_run/val_log.csv").read_text().split()
default = dict(zip(val_log[0].split(","), map(float, val_log[-1].split(","))))  # the shipped default's last row
cv, extrapolate = {"l2_avg": default["cv_l2_avg"]}, {"iou_avg": default["extrapolate_iou_avg"]}
progress = {r["seed"]: (untrained - joint_criterion(r["metrics"], cv, extrapolate))
            / (untrained - default["criterion"]) for r in suite["runs"] if r["variant"] == FULL_NAME}
mean_progress = sum(progress.values()) / len(progress)
print(f"criterion: untrained {untrained:.3f}, default {default['criterion']:.3f}; the suite's full model covers "
      + ", ".join(f"{100 * p:.0f} % (seed {s})" for s, p in progress.items())
      + f" of the way, {100 * mean_progress:.0f} % on average")

# %%
assert mean_progress >= 0.70

# %% [markdown]
# **When is a change an effect?** Two kinds of noise sit between a variant's row and the full model's:
# the seeds (another initialisation and data order gives another model) and the samples (another
# validation set gives other numbers). We report both for every change:
#
# * the **seed margin**: the two rows' half-ranges over the three seeds, summed;
# * a **95 % paired bootstrap interval** over the validation samples: 1,000 times, draw 864 samples with
#   replacement, the same draw for both models, and recompute the seed-averaged change; the interval
#   holds the middle 95 % of the draws.
#
# A paper direction **holds** only when our change has the paper's sign and both the interval and the
# seed margin exclude zero. In the figure each dot is our change, its bar the interval and the grey band
# the seed margin; the grey diamond is the paper's change. Right is worse than the full model on every
# panel.

# %%
verdicts, targeted, counts = suite["directions"], suite["targeted"], suite["counts"]
paper_changes = {v: {m: PAPER_TABLE4[v][k] - FULL[k] for k, m in enumerate(METRICS)} for v in verdicts}
display(viz.ablation_changes_figure(verdicts, paper_changes, dict(zip(METRICS, metrics)), HIGHER_IS_BETTER,
                                    title="Change from the full model: our retrained suite (synthetic) beside "
                                          "the paper's Table 4 (real data)"))
worse = sum(d["change"] * (-1 if HIGHER_IS_BETTER[m] else 1) > 0 for per in verdicts.values() for m, d in per.items())
print(f"what to see: {worse} of our {counts['total']} dots lie right of zero (worse than full), like all of the "
      f"paper's diamonds; {counts['whole']} dots are filled: the direction holds, its bar and band both clear zero")

# %%
OURS = {"worse": "worse", "better": "better", "within spread": "noise", "within interval": "noise"}
print(f"{'variant':27s}{'metric':15s}{'change':>8s}  {'95 % interval':17s}{'margin':>7s}  {'paper':7s}{'ours':16s}"
      "decided by")
for v, per in verdicts.items():
    for m, d in per.items():
        lo, hi = d["interval"]
        print(f"{v:27s}{m:15s}{d['change']:+8.2f}  [{lo:+6.2f}, {hi:+6.2f}]  {d['margin']:6.2f}  {d['paper']:7s}"
              f"{d['ours']:16s}{d['decided_by']}")
print(f"\n{counts['whole']} of the paper's {counts['total']} directions hold on the whole split")
for v, per in verdicts.items():
    by = {k: [m[:-4] for m, d in per.items() if OURS[d["ours"]] == k] for k in ("worse", "better", "noise")}
    print(f"  {v:27s} worse: {', '.join(by['worse']) or '-':24s} better: {', '.join(by['better']) or '-':14s} "
          f"within the noise: {', '.join(by['noise']) or '-'}")

# %% [markdown]
# **Why the seed margin decides almost every row.** The bootstrap interval excludes zero for most
# changes: 864 samples pin down the average of *these* 21 models well. What they cannot pin down is
# how another seed would have trained. Compare each variant with the full model of the same seed (same
# data order and augmentation): one row per variant, the three seeds' changes per metric, positive =
# worse, and the full model's own three values on top.

# %%
runs = {(r["variant"], r["seed"]): r["metrics"] for r in suite["runs"]}
seeds = budget["seeds"]
print(f"{'':27s}" + "".join(f"{m:>23s}" for m in METRICS))
print(f"{'full model, seeds ' + ', '.join(map(str, seeds)):27s}"
      + "".join(f"{' '.join(f'{runs[FULL_NAME, s][m]:6.2f}' for s in seeds):>23s}" for m in METRICS))
every_seed = []  # directions worse than the same-seed full model in every seed
for v in verdicts:
    cells = []
    for m in METRICS:
        sign = -1 if HIGHER_IS_BETTER[m] else 1
        pair = [sign * (runs[v, s][m] - runs[FULL_NAME, s][m]) for s in seeds]
        if all(c > 0 for c in pair):
            every_seed.append((v, m))
        cells.append(" ".join(f"{c:+6.2f}" for c in pair))
    print(f"{v:27s}" + "".join(f"{c:>23s}" for c in cells))
by_chance = counts["total"] / 2 ** len(seeds)
print(f"\n{len(every_seed)} of the {counts['total']} directions are worse in all {len(seeds)} same-seed pairs: "
      + ", ".join(f"{v} {m[:-4]}" for v, m in every_seed)
      + f". If no variant changed anything, a direction would be so with probability 1/{2 ** len(seeds)}: "
      f"{by_chance:.0f} of {counts['total']} by chance alone")

# %%
assert {tuple(d) for d in counts["held"]["whole"]} <= set(every_seed)  # what holds is worse in every seed

# %% [markdown]
# ### Where each mechanism should matter: targeted subsets
#
# An average over every sample can hide a part that acts on a few of them. Each variant is also scored
# where its part should matter. The subsets were fixed before the runs (`ablate.TARGETED`):
#
# * Ego Only: the roadside-critical samples, and IoU on the actors that only the roadside unit sees;
# * w/o Temporal Modeling: IoU on moving actors;
# * w/o Flow Transport: IoU and EPE at 2 s and 3 s;
# * w/o Action Conditioning and w/o World-Action Coupling: samples where another actor comes within
#   5 m of the ego's true path within 3 s;
# * w/o Reliability: under a 0.5 s delay and a 1 m calibration error (the fault suite of notebook 04),
#   where the reliability weights are meant to help.

# %%
print(f"{'variant':27s}{'subset':18s}{'n':>4s} {'metric':15s}{'change':>7s}  {'95 % interval':17s}{'margin':>6s}  "
      f"{'paper':7s}ours")
for v, subsets in targeted.items():
    for subset, per in subsets.items():
        n = suite["intervals"][v][subset][next(iter(per))]["samples"]
        for m, d in per.items():
            lo, hi = d["interval"]
            print(f"{v:27s}{subset:18s}{n:4d} {m:15s}{d['change']:+7.2f}  [{lo:+6.2f}, {hi:+6.2f}]  "
                  f"{d['margin']:5.2f}  {d['paper']:7s}{d['ours']}")
print(f"\n{counts['whole']} of the paper's {counts['total']} directions hold on the whole split, {counts['targeted']} "
      f"on the targeted subsets ({counts['targeted_tested']} directions are tested there), {counts['either']} on "
      "one or the other")
for k in ("roadside_critical", "roadside_only", "moving", "interaction"):
    print(f"{k}: {SUBSET_NOTES[k]}")

# %% [markdown]
# w/o Flow Transport is worse at 2 s and better at 3 s (neither beyond the spread). The full model's
# learned mix $\mu_\tau$ (Eq. 34 `eq:occupancy_fusion`, the weight of the direct occupancy) shows how
# much of each step it takes from the transported occupancy, $1 - \mu_\tau$:

# %%
full_s0, _ = model_from_checkpoint(ABL / f"{slug(FULL_NAME)}_s0.pt")
mix = torch.sigmoid(full_s0.world.eta_mix.detach().float())
print("step (s)      " + "".join(f"{cfg.step_dt * (k + 1):6.1f}" for k in range(len(mix))))
print("1 - mu (seed 0)" + "".join(f"{1 - float(m):6.2f}" for m in mix))

# %% [markdown]
# **The reversal under a delay.** A delay does two things to the full model: the roadside content is
# stale, and $\kappa_t = \exp(-|\Delta t| / \tau_c)$ falls with the larger time gap and turns the
# message down. `benchmarks/reliability_delay.py` separates the two with the fault suite's hidden delay
# (notebook 04): the same stale content with clean timestamps, so $\kappa_t$ keeps its clean value. It
# scored both models of every seed on the suite's 288 fault samples; it needs the suite's data, so we
# read its shipped result (`benchmarks/results/reliability_delay/`).

# %%
rd = json.loads((REPO / "benchmarks/results/reliability_delay/reliability_delay.json").read_text())
conditions = {"none": "clean", "delay_hidden": "hidden", "delay": "delay"}
pair = (FULL_NAME, "w/o Reliability")
rd_mean = {(v, c, k): sum(r[k] for r in rd["rows"] if (r["variant"], r["condition"]) == (v, c)) / len(rd["seeds"])
           for v in pair for c in conditions for k in ("epe_avg", "iou_avg")}
print(f"{rd['samples']} samples, seeds {rd['seeds']}, delay {rd['delay_s']:g} s; the full model's mean kappa: "
      + ", ".join(f"{name} {rd['kappa_full'][c]:.3f}" for c, name in conditions.items()))
stale, fall = {}, {}
for k, label in (("epe_avg", "flow EPE (m)"), ("iou_avg", "occupied IoU (%)")):
    print(f"{label:27s}" + "".join(f"{name:>8s}" for name in conditions.values())
          + f"{'stale content':>15s}{'kappa falls':>13s}")
    for v in pair:
        e = [rd_mean[v, c, k] for c in conditions]
        stale[v, k], fall[v, k] = e[1] - e[0], e[2] - e[1]
        print(f"{v:27s}" + "".join(f"{x:8.3f}" for x in e) + f"{stale[v, k]:+15.3f}{fall[v, k]:+13.3f}")

# %%
assert abs(stale[pair[0], "epe_avg"] - stale[pair[1], "epe_avg"]) < 0.005  # the stale content: the same cost
assert fall[pair[0], "epe_avg"] > 0.02 and abs(fall[pair[1], "epe_avg"]) < 0.002  # kappa: only the full model
assert fall[pair[0], "iou_avg"] > 0.5 and abs(fall[pair[1], "iou_avg"]) < 0.05

# %% [markdown]
# **What this says.** On our benchmark, at this budget and with three seeds, 3 of the paper's 24
# directions hold on the whole split, 2 on the targeted subsets (19 directions are tested there) and 3
# on one or the other: the 2 that hold on the targeted subsets (Ego Only's IoU and EPE) hold on the whole
# split too. That is far from the 12 the suite was built to reach; it is the result, and the
# recipe, the data and the subsets were fixed before the runs. One direction is reversed.
#
# * **Ego Only** is the clearest row. Without the roadside unit the predicted world loses 5.9 points of
#   occupied IoU and 0.07 m of flow EPE, in every seed, and about as much on the roadside-critical
#   samples (−5.3 points) and on the actors only the roadside LiDAR sees (−5.6 points). Its plans are
#   worse too (L2 +0.09 m, every seed), but by less than the seed margin (0.16 m); its collisions do
#   not change.
# * **w/o Temporal Modeling** loses 1.7 points of IoU without history, in every seed. Its flow EPE is
#   worse by 0.08 m on average, but almost all of it is one seed (seed 1, +0.23 m), so it stays within
#   the margin. On the moving actors' cells it is not worse (+0.50 points): there the seeds disagree
#   most, and its seed margin (2.57 points) is the largest of the suite.
# * **w/o Flow Transport** loses 1.4 points of IoU on average and in every seed, but seed 0 loses only
#   0.5, so the margin (2.0) covers it. The learned mix above uses transport most at the first steps,
#   where it is worse without it (2 s), and about half-and-half by 3 s, where it is slightly better.
# * **w/o Reliability** and **w/o World-Action Coupling** plan worse on average (L2 +0.10 and +0.04 m,
#   collisions +0.68 and +0.46 points; coupling +1.14 on the interaction samples), but not in every seed.
#   The full model's seed-1 run is its weakest (L2 0.66 m against 0.50 and 0.49), and most variants
#   beat it: the full model's half-range alone is 0.08 m.
# * **The reversal**: under a 0.5 s message delay, w/o Reliability predicts better flow (EPE −0.04 m,
#   beyond both the interval and the margin). The table above traces it. The stale content costs both
#   models the same (+0.020 m); the fall of $\kappa_t$ costs the full model another 0.029 m of EPE while
#   it gains 0.64 points of IoU. Turning a stale message down helps where the actors are and hurts how
#   they move; the variant, with $\kappa_t$ = 1, keeps the message's motion.
# * **w/o Action Conditioning** changes nothing beyond the noise: its IoU and EPE are even slightly
#   better on average. Even the shipped default, trained 4.4 times longer, moves an occupancy
#   probability by less than 0.1 when its plan is slowed to half speed (section 3 prints by how much, on
#   the running example): the world model reads the plan only a little.
# * **Seed by seed**, 6 of the 24 directions are worse than the same-seed full model in all three
#   pairs, twice the 3 that chance alone would give if no variant changed anything; the 3 that hold are
#   among them.
#
# The lesson is the method: a paper direction is a claim about models trained with other seeds too,
# and here the seed-to-seed spread of a 1,464-step run is as large as most of the effects.


# %% [markdown]
# The shipped seed-0 checkpoints, re-scored here on the shipped validation split. It holds 20 samples of
# five short scenes (the table above uses 864 of 32 scenes), so one sample moves these numbers a lot:
# read the table above, not this one.

# %%
shipped = evaluate_checkpoints(ABL, data_root(), "val")
print(f"{'variant':28s}{'L2 (m)':>9s}{'col. (%)':>10s}{'IoU (%)':>9s}{'EPE (m)':>9s}{'B/s':>9s}")
for v, m in shipped.items():
    print(f"{v:28s}{m['l2_avg']:9.2f}{m['collision_avg']:10.2f}{m['iou_avg']:9.2f}{m['epe_avg']:9.2f}"
          f"{m['bytes_per_s']:9,.0f}")

# %%
assert list(shipped) == list(ABLATIONS) and list(table) == list(ABLATIONS)
assert all(math.isfinite(m[k]) for m in shipped.values() for k in METRICS)
assert shipped["Ego Only"]["bytes_per_s"] == 0 and shipped[FULL_NAME]["bytes_per_s"] == 98_400
assert all(row["seeds"] == budget["seeds"] == [0, 1, 2] for row in table.values())
# the statements of "What this says", checked against the table
assert (counts["whole"], counts["targeted"], counts["either"], counts["targeted_tested"]) == (3, 2, 3, 19)
assert {tuple(d) for d in counts["held"]["targeted"]} == {("Ego Only", "iou_avg"), ("Ego Only", "epe_avg")}
assert {tuple(d) for d in counts["held"]["whole"]} == {("Ego Only", "iou_avg"), ("Ego Only", "epe_avg"),
                                                       ("w/o Temporal Modeling", "iou_avg")}
assert {(v, m) for v, m in every_seed if v == "Ego Only"} == {("Ego Only", m) for m in ("l2_avg", "iou_avg", "epe_avg")}
assert not verdicts["Ego Only"]["l2_avg"]["holds"] and not verdicts["Ego Only"]["collision_avg"]["holds"]
assert targeted["Ego Only"]["roadside_only"]["iou_avg"]["holds"]
assert all(targeted["Ego Only"]["roadside_critical"][m]["holds"] for m in ("iou_avg", "epe_avg"))
temporal_epe = {s: runs["w/o Temporal Modeling", s]["epe_avg"] - runs[FULL_NAME, s]["epe_avg"] for s in seeds}
assert max(temporal_epe, key=temporal_epe.get) == 1 and temporal_epe[1] > 0.8 * sum(temporal_epe.values())
moving = targeted["w/o Temporal Modeling"]["moving"]["iou_avg"]
margins = [d["margin"] for per in verdicts.values() for d in per.values()] + \
    [d["margin"] for subsets in targeted.values() for per in subsets.values() for d in per.values()]
assert moving["ours"] == "within spread" and moving["change"] > 0 and moving["margin"] == max(margins)
assert ("w/o Flow Transport", "iou_avg") in every_seed and not verdicts["w/o Flow Transport"]["iou_avg"]["holds"]
by_horizon = targeted["w/o Flow Transport"]["all"]
assert by_horizon["iou_2s"]["change"] < 0 < by_horizon["iou_3s"]["change"]
assert float(1 - mix[0]) > 0.5 > float(1 - mix[5])  # transport weighs more at 0.5 s than at 3 s
for v in ("w/o Reliability", "w/o World-Action Coupling"):
    assert all(verdicts[v][m]["change"] > 0 and not verdicts[v][m]["holds"] for m in ("l2_avg", "collision_avg"))
assert max(seeds, key=lambda s: runs[FULL_NAME, s]["l2_avg"]) == 1
assert sum(runs[v, 1]["l2_avg"] < runs[FULL_NAME, 1]["l2_avg"] for v in verdicts) >= len(verdicts) / 2
assert targeted["w/o Reliability"]["fault delay_0.5s"]["epe_avg"]["ours"] == "better"
assert len(every_seed) == 6 and by_chance == 3
assert not any(d["holds"] for d in verdicts["w/o Action Conditioning"].values())
assert plan_effect["default"] < 0.1

# %% [markdown]
# ## Takeaways
#
# * Each ablation switch removes exactly one part of the model; the paper's Table 4 compares models
#   retrained without it, not switches flipped on trained weights.
# * A direction 'holds' only when it is larger than the noise: the seed spread and a paired bootstrap
#   interval over the same samples. On our benchmark the seed spread is the larger of the two: with 864
#   validation samples the interval is narrow, and another seed trains another model.
# * Results on our small synthetic benchmark and CPU budget are not the paper's results; read them as a
#   lesson in how to test a claim.
#
# ## What we checked
#
# * Four switches (action conditioning, flow transport, coupling, dense message) keep the parameter
#   set; Ego Only, w/o Reliability and w/o Temporal Modeling change it. Ego Only sends 0 bytes, the
#   dense message 196,608 bytes.
# * On the shipped weights: without flow transport the occupancy is the direct occupancy; without
#   coupling the refined plan is the preliminary plan; without action conditioning (or coupling) the
#   predicted world is the same for any plan.
# * On untrained tiny models: the Ego Only output does not depend on the infrastructure inputs, the
#   w/o Temporal output does not depend on the past BEV frames, and without reliability R = 1.
# * Sections 1 to 4 are not Table 4. Section 5 is: seven models retrained under one budget with three
#   seeds each, where 3 of the paper's 24 directions hold beyond both the seed spread and the paired
#   bootstrap interval on the whole split (Ego Only for occupied IoU and flow EPE, temporal modelling for
#   IoU), 2 on the targeted subsets (Ego Only on roadside-critical samples), one is reversed on a
#   targeted subset (flow EPE without reliability under a 0.5 s delay, traced to the fall of
#   $\kappa_t$), and the rest are within the seed spread.
# * The shipped seed-0 checkpoints load, score finitely on the shipped split, and send 0 bytes
#   (Ego Only) or 98,400 B/s (the full model).
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/10_teaching_ablations.md`](solutions/10_teaching_ablations.md).
#
# 1. Flip `flow_transport` off on the shipped weights and compare the IoU at 3 s over the whole
#    validation split (`v2xwam_lite.evaluate.evaluate_model`). Why would a model retrained without
#    transport not show the same difference?
# 2. Which outputs of the Ego Only tiny model still depend on `ego_hist`? Check by perturbing it.
# 3. Train the tiny preset with and without `use_infra` for a few hundred steps (`--preset tiny --set
#    use_infra=false`) with two seeds each. Is the difference between the variants larger than the
#    difference between the seeds?
