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
# 5. the retrained ablation suite: seven models, two seeds, beside the paper's Table 4, and which of
#    the paper's directions hold on our benchmark.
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
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import occupied_iou
from v2xwam_lite.model.comm import config_message_nbytes
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.notebooks import batch_of, load_default_model, open_dataset, pick, sample_commands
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
# We take the validation left turn of notebook 01.

# %%
grid = BEVGrid(cfg.grid)
ds = open_dataset("val", cfg)
index = next((i for i, c in enumerate(sample_commands(ds)) if c == 1), 0)
sample = ds[index]
batch = batch_of([sample])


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
# evaluation as the full model, compared over several seeds: a single short run cannot separate
# variants whose differences are a few tenths of a metre or a point of IoU. One command retrains all
# seven and writes the table (`v2xwam_lite/ablate.py`):
#
# ```bash
# python -m v2xwam_lite synth --out train48 --scenes 48 --seed 1 --duration 20
# python -m v2xwam_lite ablate --data train48 --cache-dir cache48 --out runs/ablate --seeds 0 1
# ```
#
# Every variant gets the same 972 training samples, the same seeds (0 and 1: initialisation, data
# order, augmentation), the same number of steps and the same optimizer and schedule, and is scored
# with its final EMA weights on the 324 validation samples of that set. The budget (below) is what
# fits 90 minutes on a 2-core CPU: about 4 epochs of our small training set, against the paper's 40
# epochs of the real one (the suite took 76 minutes here). We ship the seed-0
# checkpoints and the table in `data_samples/checkpoints/ablations/`.

# %%
import json

from v2xwam_lite.ablate import ABLATIONS, HIGHER_IS_BETTER, METRICS, directions, evaluate_checkpoints
from v2xwam_lite.notebooks import data_root

ABL = data_root() / "checkpoints" / "ablations"
suite = json.loads((ABL / "ablation.json").read_text())
budget = suite["budget"]
table = suite["table"]  # {variant: {metric: [mean, spread], "seeds": [...]}}
print(f"budget: {budget['steps']} steps x batch {budget['batch_size']}, lr {budget['lr']}, seeds {budget['seeds']}, "
      f"scored on {budget['data']} split {budget['val_split']!r}")
print(f"{'variant':28s}{'L2 (m)':>14s}{'col. (%)':>14s}{'IoU (%)':>14s}{'EPE (m)':>14s}   paper: L2 / col. / IoU / EPE")
for v, row in table.items():
    cells = "".join(f"{row[m][0]:8.2f} ± {row[m][1]:.2f}" for m in METRICS)
    print(f"{v:28s}{cells}   " + " / ".join(f"{x:.2f}" for x in PAPER_TABLE4[v]))

# %%
verdicts = directions(table)  # per variant and metric: our change from the full model and its spread
fig, axes = plt.subplots(1, 4, figsize=(15, 3.6), sharey=True)
variants = list(verdicts)
for k, (ax, metric, label) in enumerate(zip(axes, METRICS, metrics)):
    sign = -1 if HIGHER_IS_BETTER[metric] else 1  # plotted as "worse than full" > 0
    paper = [sign * (PAPER_TABLE4[v][k] - FULL[k]) for v in variants]
    ours = [sign * verdicts[v][metric]["change"] for v in variants]
    spread = [verdicts[v][metric]["margin"] for v in variants]
    y = range(len(variants))
    ax.barh([i - 0.2 for i in y], paper, height=0.4, color="0.6", label="paper (real data)")
    ax.barh([i + 0.2 for i in y], ours, height=0.4, xerr=spread, color="tab:blue", label="ours (synthetic)")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_title(f"{label}: worse than full →", fontsize=9)
axes[0].set_yticks(list(range(len(variants))), variants)
axes[0].invert_yaxis()
axes[0].legend(fontsize=7)
fig.suptitle("Change from the full model: paper Table 4 vs our retrained suite (bars ± summed seed spreads)",
             fontsize=10)
fig.tight_layout()
plt.show()
worse_than_full = sum(verdicts[v][m]["change"] * (-1 if HIGHER_IS_BETTER[m] else 1) > 0
                      for v in variants for m in METRICS)
beyond = sum(verdicts[v][m]["holds"] for v in variants for m in METRICS)
print(f"what to see: whether each blue bar points the way of its grey one; {worse_than_full} of our "
      f"{len(variants) * len(METRICS)} blue bars point right (worse than full), {beyond} of them with an error "
      "bar that clears zero")

# %% [markdown]
# **Which of the paper's directions hold here?** A direction "holds" when our change from the full
# model has the paper's sign and is larger than the two rows' summed seed spreads; a smaller change
# is "within spread" and is not read as an effect.

# %%
for v, per_metric in verdicts.items():
    print(f"{v:28s}" + "  ".join(f"{m[:-4]}: paper {d['paper']}, ours {d['ours']}" for m, d in per_metric.items()))
held = sum(d["holds"] for per_metric in verdicts.values() for d in per_metric.values())
print(f"{held} of {4 * len(verdicts)} paper directions hold beyond the spread on our benchmark")

# %% [markdown]
# **What this says, on our benchmark and at this budget.** In the paper every variant is worse than
# the full model on every metric. Here:
#
# * *Holds:* without temporal modelling the plan is worse in L2 and in collisions, beyond the spread:
#   with only the present frame, the model cannot tell where the other actors are going.
# * *Holds, by a few centimetres:* flow EPE is worse without flow transport, without reliability and
#   without world–action coupling; the full model has the lowest EPE of all seven rows.
# * *Within the spread:* every occupied-IoU difference, and most L2 differences. At 500 steps every
#   variant's IoU is between about 4 and 11 %, far below the shipped default's 29 % (6,480 steps on a
#   240-scene set, `benchmarks/results/default_run/`), and the two seeds of one variant differ by up
#   to 11 points. The world model has only
#   begun to learn occupancy, so this table cannot rank the parts that serve it; that is a property of
#   the budget, not evidence against the paper.
# * *Opposite:* without action conditioning the plans collide less than the full model's, beyond
#   the spread. Collision rates here are 0.5–2 %, rare events on 324 samples, and two seeds are a
#   thin estimate of their spread. Ego Only's collision change equals its spread
#   exactly and is not counted.
#
# The likely reasons are the budget (500 steps, about 4 epochs, against the paper's 40), the two
# seeds, and a benchmark on which even the full model is still far from the physical baselines
# (notebook 09). We did not tune the benchmark or the variants to make a direction appear.
# A longer schedule with more seeds is one command (`ablate --steps ... --seeds ...`).

# %%
def verdict(variant, metric):
    return verdicts[variant][metric]["ours"]


assert verdict("w/o Temporal Modeling", "l2_avg") == verdict("w/o Temporal Modeling", "collision_avg") == "worse"
assert all(verdict(v, "epe_avg") == "worse" for v in ("w/o Flow Transport", "w/o Reliability", "w/o World-Action Coupling"))
assert min(table, key=lambda v: table[v]["epe_avg"][0]) == FULL_NAME
assert all(verdict(v, "iou_avg") == "within spread" for v in verdicts)
assert all(3.5 <= row["iou_avg"][0] <= 11.5 for row in table.values())
assert max(2 * row["iou_avg"][1] for row in table.values()) > 10.0
assert verdict("w/o Action Conditioning", "collision_avg") == "better"
assert verdict("Ego Only", "collision_avg") == "within spread"
assert held == 5

# %% [markdown]
# The shipped seed-0 checkpoints, re-scored here on the shipped validation split. It holds 20 samples
# (the table above uses 324), and it was simulated with denser LiDARs than the 48-scene set these
# checkpoints were trained on (`data_samples/README.md`), so these numbers are both noisier and out of
# the checkpoints' training distribution: read the table above, not this one.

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
assert all(row["seeds"] == budget["seeds"] for row in table.values())

# %% [markdown]
# ## Takeaways
#
# * Each ablation switch removes exactly one part of the model; the paper's Table 4 compares models
#   retrained without it, not switches flipped on trained weights.
# * A direction 'holds' only when it is larger than the noise: the seed spread and a paired bootstrap
#   interval over the same samples.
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
# * Sections 1 to 4 are not Table 4. Section 5 is: seven models retrained under one budget and two
#   seeds, where 5 of the paper's 24 directions hold beyond the seed spread (temporal modelling for
#   planning; flow transport, reliability and coupling for flow EPE), one is reversed (collisions
#   without action conditioning) and the rest, every occupied-IoU row among them, are within it.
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
