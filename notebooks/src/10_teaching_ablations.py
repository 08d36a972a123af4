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
# 5. how the retrained ablation table is made.
#
# **Prerequisites.** Notebooks 01 to 08 (each switch removes a part explained there).
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and our CPU-trained lite model, except the paper's Table 4,
# > which is quoted from the paper (real V2X-Seq-SPD data). Nothing here reproduces Table 4.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import matplotlib.pyplot as plt
import torch
from IPython.display import display

from v2xwam_lite.config import ModelConfig
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import occupied_iou
from v2xwam_lite.model.comm import config_message_nbytes
from v2xwam_lite.model.wam import V2XWAM
from v2xwam_lite.notebooks import batch_of, load_default_model, open_dataset, pick, sample_commands
from v2xwam_lite.train import load_model_state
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
TABLE4 = {"Ego Only": (1.11, 0.05, 19.80, 1.15), "w/o Action Conditioning": (1.15, 0.02, 23.02, 1.09),
          "w/o Flow Transport": (1.02, 0.24, 22.40, 1.10), "w/o Reliability": (1.22, 0.10, 22.15, 1.15),
          "w/o Temporal Modeling": (1.10, 0.08, 20.58, 1.46), "w/o World-Action Coupling": (1.08, 0.02, 22.82, 1.14)}
FULL = (0.97, 0.01, 23.07, 1.08)  # V2X-WAM, Table 4 of the paper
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

# %% [markdown]
# ## 2. The switches, and what each removes in our code
#
# | switch (default) | Table 4 row | what is removed |
# | --- | --- | --- |
# | `use_infra` (True) | Ego Only | the whole infrastructure branch: the RSU is not encoded, no message is sent (`message_q` None, 0 bytes), no reliability; scene fusion reads $[\mathbf{E}; \mathbf{F}^{map}]$, $\mathbf{F}^w$ reads $\mathbf{G}^e$ only, $\mathbf{F}^h$ has no message term, the pair-geometry condition token is zero; the infrastructure inputs are not read |
# | `action_conditioning` (True) | w/o Action Conditioning | the action embedding $\mathbf{e}^a_\tau$ in the world model's modulation (eq:affine_parameters uses $\mathbf{e}^t_\tau$ alone), so the predicted world no longer depends on the preliminary plan; refinement stays |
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
#   model's $\kappa_t = \exp(-|\Delta t| / \tau_c)$ (eq:temporal_confidence) comes from the pair geometry;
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
# evaluation as the full model, and compared over several seeds (a single short run cannot separate
# variants whose differences are a few tenths of a metre or a point of IoU). That does not fit a
# notebook that must run in 90 s on a CPU, so nothing above is such a comparison. One variant can be
# trained and scored with the command-line tools:
#
# ```bash
# python -m v2xwam_lite train --data data_samples --set use_infra=false --out runs/ego_only
# python -m v2xwam_lite evaluate --ckpt runs/ego_only/best.pt --split val
# ```
#
# The full retrained ablation table (seven models, several seeds) is produced by a separate command
# that is not part of this notebook yet.

# %% [markdown]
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
# * None of this is Table 4: those rows are retrained models.
#
# ## Exercises
#
# 1. Flip `flow_transport` off on the shipped weights and compare the IoU at 3 s over the whole
#    validation split (`v2xwam_lite.evaluate.evaluate_model`). Why would a model retrained without
#    transport not show the same difference?
# 2. Which outputs of the Ego Only tiny model still depend on `ego_hist`? Check by perturbing it.
# 3. Train the tiny preset with and without `use_infra` for a few hundred steps (`--preset tiny --set
#    use_infra=false`) with two seeds each. Is the difference between the variants larger than the
#    difference between the seeds?
