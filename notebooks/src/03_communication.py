# %% [markdown]
# # 03 · Communication: the roadside message, INT8 quantization and its cost
#
# **What this notebook teaches.** What the roadside unit (RSU) actually transmits (paper Sec. 3.2.2):
#
# 1. the message $\mathbf{C}^i$, a 12 x 64 x 64 projection of the RSU feature;
# 2. channel-wise symmetric INT8 quantization and the error it makes (Eq. 7 `eq:quantization`);
# 3. the straight-through estimator that lets training pass gradients through the rounding, checked
#    numerically (Eq. 8 `eq:ste`);
# 4. bytes per message and per second, against sending the dense float32 feature;
# 5. an interactive trade-off between bit width, channels sent, error and bandwidth;
# 6. what the message carries about the running example's hidden car.
#
# **Prerequisites.** Notebooks 01 and 02.
#
# > All numbers in this notebook come from our synthetic benchmark (`data_samples/`, written by our
# > simulator in the V2X-Seq-SPD layout) and our CPU-trained lite model, not from the paper's real
# > V2X-Seq-SPD data.

# %%
from v2xwam_lite.notebooks import setup

setup()

# %%
import matplotlib.pyplot as plt
import torch
from IPython.display import display

from v2xwam_lite import viz
from v2xwam_lite.baselines import dense_fusion_bytes_per_s
from v2xwam_lite.geometry import BEVGrid
from v2xwam_lite.metrics import transmission_cost
from v2xwam_lite.model.comm import (dense_message_nbytes, dequantize_int8, message_nbytes, quantize_int8,
                                    straight_through)
from v2xwam_lite import reference
from v2xwam_lite.notebooks import batch_of, example_cells, load_default_model, open_dataset, running_example_run, show_code
from v2xwam_lite.widgets import quantization_explorer, quantization_figure, rate_distortion

# %% [markdown]
# ## 1. The message $\mathbf{C}^i$
#
# The RSU encodes its own camera and BEV history with the same encoders as the ego (notebook 02),
# gates the two (Eq. 6 `eq:semantic_gate`) into its feature $\mathbf{I}$, and a small message encoder projects
# $\mathbf{I}$ to $C_m = 12$ channels on a 64 x 64 grid that covers the ego BEV area.

# %%
model, cfg = load_default_model()
grid = BEVGrid(cfg.grid)
ds = open_dataset("val", cfg)
index = next(i for i, spec in enumerate(ds.specs) if spec.infra is not None)
sample = ds[index]
batch = batch_of([sample])
scene = model.scene
with torch.no_grad():
    enc = scene.agents(batch["bev_ego"], batch["img_ego"], batch["bev_inf"], batch["img_inf"])
    c_i = scene.channel.encoder(enc["I"])  # (1, C_m, H_m, W_m)
print(f"RSU feature I: {tuple(enc['I'].shape[1:])} -> message C^i: {tuple(c_i.shape[1:])}, {c_i.dtype}")

# %% [markdown]
# The semantic gate (eq:semantic_gate, Eq. 6) mixes the RSU's BEV geometry $\mathbf{G}^i$ with its
# camera-fused feature $\mathbf{I}_{sem}$ through one learned scalar:
#
# $$\mathbf{I} = (1 - \alpha_{sem})\,\mathbf{G}^i + \alpha_{sem}\,\mathbf{I}_{sem}, \qquad \alpha_{sem} = \sigma(\eta_{sem})$$

# %%
agents = scene.agents
with torch.no_grad():
    i_sem = agents.inf_fusion(enc["G_i"], agents.image(batch["img_inf"]))  # I_sem
    gated = reference.semantic_gate(enc["G_i"], i_sem, agents.gate.eta_sem)
print(show_code(reference.semantic_gate))
alpha_sem = float(torch.sigmoid(agents.gate.eta_sem.detach()))
print(f"alpha_sem = {alpha_sem:.3f}: the trained gate keeps {100 * (1 - alpha_sem):.0f} % of the BEV geometry G^i "
      f"and takes {100 * alpha_sem:.0f} % from the camera-fused I_sem")
assert torch.allclose(gated, enc["I"], atol=1e-5)

# %%
fig, axes = plt.subplots(3, 4, figsize=(15, 12))
viz.message_channels(axes, c_i[0], grid, label="value of C^i")
fig.tight_layout()
plt.show()
peak = c_i[0].abs().flatten(1).amax(dim=1)  # (C_m,)
print(f"what to see: twelve learned maps over the ego's grid, each with its own range: the largest |C^i| per "
      f"channel runs from {float(peak.min()):.2f} to {float(peak.max()):.2f}, so each needs its own scale s_c")

# %% [markdown]
# ## 2. Channel-wise symmetric INT8 quantization (Eq. 7 `eq:quantization`)
#
# With $q_{max} = 2^7 - 1 = 127$, each channel $c$ gets its own scale, and every value is rounded to
# one of 255 levels:
#
# $$s_c = \frac{\max_{h,w} |C^i_{c,h,w}|}{q_{max}}, \qquad
# \bar C^i_{c,h,w} = s_c \operatorname{clip}\Big[\operatorname{round}\Big(\frac{C^i_{c,h,w}}{s_c}\Big), -q_{max}, q_{max}\Big].$$
#
# `quantize_int8` returns what is transmitted (the int8 codes and the float32 scales);
# `dequantize_int8` is the receiver's $s_c \cdot q$.

# %%
q, scales = quantize_int8(c_i)
c_bar = dequantize_int8(q, scales)  # (1, C_m, H_m, W_m)
err = c_bar - c_i
print(f"codes: {q.dtype}, range [{int(q.min())}, {int(q.max())}]; scales: {tuple(scales.shape)} {scales.dtype}")
print("scales s_c:", " ".join(f"{s:.4f}" for s in scales[0].tolist()))
print(f"relative error ||C_bar - C|| / ||C|| = {err.norm() / c_i.norm():.5f}")

# %% [markdown]
# Rounding moves each value by at most half a step, $|\bar C - C| \le s_c / 2$. Divided by its
# channel's step, the error is spread over $[-\tfrac12, \tfrac12]$; for values spread over many steps
# it is close to uniform, whose standard deviation is $1/\sqrt{12} \approx 0.289$ steps.

# %%
step_err = err / scales[..., None, None]  # error in units of s_c
assert float(step_err.abs().max()) <= 0.5 + 1e-4
print(f"error in steps: max {step_err.abs().max():.3f}, standard deviation {step_err.std():.3f} (uniform: 0.289)")
fig, ax = plt.subplots(figsize=(5, 3))
ax.hist(step_err.flatten().numpy(), bins=50, range=(-0.5, 0.5), color="tab:blue")
ax.set_xlabel("(C_bar - C) / s_c")
ax.set_ylabel("values")
plt.show()
flat = abs(float(step_err.std()) - 12 ** -0.5) < 0.03
print("what to see: every error lies within half a step; the histogram is "
      + ("close to flat, as for a uniform error" if flat else "not flat: the values bunch within their steps"))

# %% [markdown]
# ## 3. The straight-through estimator (Eq. 8 `eq:ste`)
#
# Rounding has zero derivative almost everywhere, so gradients cannot reach the message encoder
# through it. Here is the staircase: one value of channel 0 swept over a few steps (the channel
# maximum is elsewhere, so $s_0$ stays fixed).

# %%
c0 = c_i[0, 0]
cell = divmod(int(c0.abs().flatten().argmin()), c0.shape[1])  # the value nearest zero in channel 0
sweep = torch.linspace(-3.0, 3.0, 241) * scales[0, 0]
stairs = []
for value in sweep:
    x = c_i.clone()
    x[0, 0, cell[0], cell[1]] = value
    stairs.append(float(dequantize_int8(*quantize_int8(x))[0, 0, cell[0], cell[1]]))
fig, ax = plt.subplots(figsize=(5, 3.5))
ax.plot(sweep / scales[0, 0], torch.tensor(stairs) / scales[0, 0], label="forward: C_bar (quantized)")
ax.plot(sweep / scales[0, 0], sweep / scales[0, 0], "--", label="backward of the STE: slope 1")
ax.set_xlabel("C / s_0")
ax.set_ylabel("value / s_0")
ax.legend(fontsize=8)
plt.show()
levels = len(set(round(v / float(scales[0, 0])) for v in stairs))
print(f"what to see: the forward pass takes {levels} flat steps over the sweep of 6 s_0; the straight-through "
      "backward pass treats it as the dashed line of slope 1")

# %% [markdown]
# Training therefore uses the straight-through estimator
#
# $$\mathbf{C}^q = \mathbf{C}^i + \operatorname{sg}\big(\bar{\mathbf{C}}^i - \mathbf{C}^i\big),$$
#
# whose forward value is $\bar{\mathbf{C}}^i$ and whose gradient with respect to $\mathbf{C}^i$ is the
# identity (the dashed line above). A numerical check: for a loss $L$ of the received message,
# the STE promises $\partial L(\mathbf{C}^q) / \partial \mathbf{C}^i = \nabla L(\bar{\mathbf{C}}^i)$: the gradient of $L$
# evaluated at the quantized value, passed straight through. We compare the autograd gradient with a
# central finite difference of $L$ around $\bar{\mathbf{C}}^i$ along a random direction (in float64),
# and with the finite difference of the true quantized loss, which is zero or a jump.

# %%
gen = torch.Generator().manual_seed(0)
target = torch.randn(c_i.shape, generator=gen, dtype=torch.float64)
direction = torch.randn(c_i.shape, generator=gen, dtype=torch.float64)


def loss(y):
    return 0.5 * ((y - target) ** 2).sum()


c = c_i.double().requires_grad_()
c_q = straight_through(c, c_bar.double())  # forward value C_bar, identity gradient
loss(c_q).backward()
eps = 1e-4
autograd = float((c.grad * direction).sum())
numeric = float((loss(c_bar.double() + eps * direction) - loss(c_bar.double() - eps * direction)) / (2 * eps))
print(f"directional derivative: autograd through the STE {autograd:.4f}, finite difference at C_bar {numeric:.4f}")
assert torch.equal(c_q.detach(), c_bar.double())
assert abs(autograd - numeric) <= 1e-6 * max(1.0, abs(numeric))

# %%
def quantized_loss(x):
    return loss(dequantize_int8(*quantize_int8(x)).double())


one = torch.zeros_like(direction)
one[0, 0, cell[0], cell[1]] = 1.0  # perturb the single value of the staircase above
small = 0.01 * float(scales[0, 0])
true_fd = float((quantized_loss(c_i.double() + small * one) - quantized_loss(c_i.double() - small * one)) / (2 * small))
print(f"finite difference of the quantized loss along that value: {true_fd:.4f} "
      f"(the STE uses {float(c.grad[0, 0, cell[0], cell[1]]):.4f})")

# %% [markdown]
# Both equations written out with a loop over channels (`v2xwam_lite.reference`), against the library's
# vectorized `quantize_int8` and `straight_through`: the same codes, the same scales, the same $\mathbf{C}^q$.

# %%
print(show_code(reference.quantize_int8_ste))
codes, s_readable, c_q_readable = reference.quantize_int8_ste(c_i)
assert torch.equal(codes, q) and torch.equal(s_readable, scales)
assert torch.equal(c_q_readable, straight_through(c_i, c_bar))

# %% [markdown]
# ## 4. Bytes per message and per second
#
# The RSU sends $C_m H_m W_m$ int8 codes and $C_m$ float32 scales. The dense float32 baseline sends
# the same tensor without quantization, 4 bytes per value and no scales. The paper's communication
# frequency is 2 Hz. For comparison: the RSU point cloud of this frame as x, y, z, intensity in
# float32.

# %%
cm, hm, wm = cfg.msg_channels, cfg.msg_height, cfg.msg_width
int8_bytes, dense_bytes = message_nbytes(cm, hm, wm), dense_message_nbytes(cm, hm, wm)
cloud_bytes = 16 * len(ds.layout.points("infrastructure", ds.specs[index].infra))
print(f"{'':22s}{'B/message':>12s}{'B/s':>12s}")
rows = (("INT8 message", int8_bytes), ("dense float32 message", dense_bytes), ("raw RSU point cloud", cloud_bytes))
for name, nbytes in rows:
    print(f"{name:22s}{nbytes:12,d}{transmission_cost(nbytes, cfg.comm_hz):12,.0f}")
print(f"dense / INT8 = {dense_bytes / int8_bytes:.3f}")

# %%
with torch.no_grad():
    out = model(batch)
assert q.numel() * 1 + scales.numel() * 4 == int8_bytes == out["message_bytes"] == 49_200
assert transmission_cost(out["message_bytes"], cfg.comm_hz) == 98_400.0
assert dense_fusion_bytes_per_s(cfg) == 4 * cm * hm * wm * cfg.comm_hz
assert cfg.comm_hz == 2 and abs(dense_bytes / int8_bytes - 4) < 0.01  # a quarter of the dense message at 2 Hz
assert torch.equal(out["message_q"], q)  # the model transmits exactly these codes

# %% [markdown]
# ## 5. Bit width, channels and bandwidth
#
# The paper fixes 8 bits and 12 channels. What do fewer bits or fewer channels cost? A general
# symmetric b-bit quantizer uses $q_{max} = 2^{b-1} - 1$ (at b = 8 it is exactly `quantize_int8`),
# and packing codes tightly takes $\lceil C H W b / 8 \rceil$ bytes plus the scales. Channels not sent
# are received as zero. This is the trade-off for *this trained* message: a model trained with a
# narrower message would spread its information over its channels differently.

# %%
for bits in (2, 4, 8):
    p = rate_distortion(c_i[0], bits, hz=cfg.comm_hz)
    print(f"{bits} bit, 12 channels: {p['bytes']:7,d} B/message, relative error {p['rel_error']:.4f}")
for channels in (3, 6):
    p = rate_distortion(c_i[0], 8, channels, hz=cfg.comm_hz)
    print(f"8 bit, {channels:2d} channels: {p['bytes']:7,d} B/message, relative error {p['rel_error']:.4f}")

# %%
errors = [rate_distortion(c_i[0], b)["rel_error"] for b in (2, 4, 8)]
assert errors[0] > errors[1] > errors[2]
assert rate_distortion(c_i[0], 8)["bytes"] == int8_bytes

# %% [markdown]
# The widget below lets you move the bit width, the number of channels sent and the channel shown.
# The star on the right is the chosen point; the dashed line the dense float32 message. The static
# figures show the bit-width slider at two values, 4 and 8 bits (all 12 channels, channel 0), and the
# line under them measures what changes.

# %%
states = {}
for bits in (4, 8):
    fig, states[bits] = quantization_figure(c_i[0], grid, bits=bits, channels=cm, channel=0, hz=cfg.comm_hz)
    display(fig)
p4, p8 = states[4], states[8]
print(f"what to see: the star at 4 bits, {p4['bytes']:,} B per message and relative error {p4['rel_error']:.3f}, "
      "on the curve between 2 and 8 bits")
print(f"response of the bits slider, 4 -> 8 bits: {p4['bytes']:,} -> {p8['bytes']:,} B per message "
      f"({p8['bytes'] / p4['bytes']:.2f} x), {p4['bytes_per_s']:,.0f} -> {p8['bytes_per_s']:,.0f} B/s, relative error "
      f"{p4['rel_error']:.3f} -> {p8['rel_error']:.4f} ({p4['rel_error'] / p8['rel_error']:.0f} x smaller): the error panel "
      "(third) fades on its fixed colour scale, the star moves down and right")
assert p8["rel_error"] < p4["rel_error"] and p8["bytes"] > p4["bytes"]

# %%
# NBVAL_IGNORE_OUTPUT
quantization_explorer(c_i[0], grid, hz=cfg.comm_hz)

# %% [markdown]
# ## 6. The running example: what the message carries about the hidden car
#
# The running example's car (notebook 01) is in the RSU's view only, so whatever the ego learns of
# it travels in these 49,200 bytes. We compare the message's magnitude $\|\mathbf{C}^i(\mathbf{x})\|$
# (the channel norm) on the car's message cells (its box now, on the 64 x 64 message grid) with the
# rest of the grid, and the INT8 round trip's error there.

# %%
run = running_example_run(model, ds)
ex_batch = run["batch"]
with torch.no_grad():
    ex_enc = scene.agents(ex_batch["bev_ego"], ex_batch["img_ego"], ex_batch["bev_inf"], ex_batch["img_inf"])
    ex_msg = scene.channel.encoder(ex_enc["I"])[0]  # (C_m, 64, 64)
ex_q, ex_scales = quantize_int8(ex_msg[None])
ex_rec = dequantize_int8(ex_q, ex_scales)[0]
norm = ex_msg.norm(dim=0)  # (64, 64)
car_cells = torch.from_numpy(example_cells(run["example"], grid, 0).reshape(64, 2, 64, 2).any(axis=(1, 3)))
print(f"message cells under the car now: {int(car_cells.sum())}")
print(f"||C^i|| on them: {float(norm[car_cells].mean()):.3f}; elsewhere: {float(norm[~car_cells].mean()):.3f} "
      f"(rank of the car's mean among all cells: top {100 * float((norm > norm[car_cells].mean()).float().mean()):.0f} %)")
err = (ex_rec - ex_msg).norm(dim=0)
print(f"INT8 round-trip error on the car's cells: {float(err[car_cells].mean()):.4f} "
      f"({100 * float(err[car_cells].mean() / norm[car_cells].mean()):.2f} % of the message there)")
assert bool(((ex_rec - ex_msg).abs() <= ex_scales[0, :, None, None] / 2 + 1e-6).all())  # at most half a step s_c / 2

# %%
fig, ax = plt.subplots(1, 2, figsize=(10, 5))
viz.bev_image(ax[0], norm, grid, cmap="magma", title=r"$\|\mathbf{C}^i(\mathbf{x})\|$, the message's norm",
              colorbar=True, label="channel norm")
viz.running_example_panel(ax[0], run["example"], grid, step=0)
viz.bev_image(ax[1], err, grid, cmap="magma", title="INT8 round-trip error", colorbar=True, label="channel norm")
viz.running_example_panel(ax[1], run["example"], grid, step=0)
fig.tight_layout()
plt.show()
print("what to see: the message over the hidden car (magenta box now) against its surroundings")

# %% [markdown]
# ## Takeaways
#
# * Channel-wise symmetric INT8 quantization (Eq. 7) keeps each value within half a step of the original;
#   the step is each channel's largest magnitude over 127.
# * The straight-through estimator (Eq. 8) transmits the quantized value but passes the gradient through
#   unchanged, so the roadside encoder still learns.
# * The message costs 98,400 B/s at 2 Hz, a quarter of the dense float32 feature; fewer bits or channels
#   save bandwidth at a measurable reconstruction error.
#
# ## What we checked
#
# * Quantized values are within half a step $s_c/2$ of the message, channel by channel.
# * The straight-through estimator's forward value is $\bar{\mathbf{C}}^i$ and its gradient equals the
#   finite-difference gradient of the loss at $\bar{\mathbf{C}}^i$; the quantizer itself has zero
#   slope between its steps.
# * One message is 12 x 64 x 64 int8 codes plus 12 float32 scales = 49,200 B, 98,400 B/s at 2 Hz,
#   about a quarter of the dense float32 message; the model's output reports the same bytes and
#   transmits the same codes.
# * Fewer bits give a larger reconstruction error.
#
# ## Exercises
#
# Hints and worked solutions: [`notebooks/solutions/03_communication.md`](solutions/03_communication.md).
#
# 1. At how many bits does the relative error fall below 1 %? How many bytes per second is that?
# 2. Replace the channel-wise scales with one scale for the whole message (take the maximum over all
#    channels). How much larger is the error, and why?
# 3. Feed a 4-bit message to the model: quantize `c_i` with `quantize_symmetric(c_i, 4)`, decode it
#    with `scene.channel.decoder`, and compare the decoded feature with the 8-bit one.
