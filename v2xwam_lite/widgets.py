"""ipywidgets builders for the notebooks, and the teaching computations they vary.

A builder returns a widget (a ``VBox`` of controls, a one-line readout and the figure). Its
callback redraws with a :mod:`v2xwam_lite.viz` function into a fresh Figure (no pyplot state,
so nothing leaks into later cells) and writes the readout. The builder runs the callback
once, so building the widget exercises it; tests set a control's value and check that the
readout and the figure changed. Every returned box carries ``.figure``, ``.readout`` (an
``HTML`` widget) and ``.refresh()``.

Teaching computations: :func:`quantize_symmetric` is the general symmetric b-bit version of the
paper's channel-wise quantizer (eq:quantization); at 8 bits it is exactly
:func:`v2xwam_lite.model.comm.quantize_int8`.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from matplotlib.figure import Figure

from . import viz
from .model.comm import dense_message_nbytes, symmetric_codes

SLIDER_STYLE = {"description_width": "initial"}


# --------------------------------------------------------------------------- teaching computations
def quantize_symmetric(x: torch.Tensor, bits: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Channel-wise symmetric b-bit quantization (eq:quantization with q_max = 2^(b-1) - 1).

    s_c = max_{h,w} |C_c,h,w| / q_max (floored as in ``quantize_int8``) and
    q = clip(round(C / s_c), -q_max, q_max). At ``bits = 8`` this is ``quantize_int8``.

    Args:
        x: (B, C, ...) float message.
        bits: 2 .. 16.
    Returns:
        q: (B, C, ...) int32 codes in [-q_max, q_max]; scales: (B, C) float32.
    """
    if not 2 <= int(bits) <= 16:
        raise ValueError(f"quantize_symmetric: bits must be in 2..16, got {bits}")
    if x.dim() < 2:
        raise ValueError(f"quantize_symmetric: expected (B, C, ...), got {tuple(x.shape)}")
    q, scales = symmetric_codes(x, 2 ** (int(bits) - 1) - 1)  # (B, C, ...), (B, C)
    return q.to(torch.int32), scales


def dequantize_symmetric(q: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """Reconstruction C_bar = s_c q for codes of any bit width: (B, C, ...) float32."""
    return q.float() * scales.reshape(scales.shape + (1,) * (q.dim() - 2))


def packed_message_nbytes(channels: int, height: int, width: int, bits: int = 8) -> int:
    """Bytes of a b-bit message packed tightly: ceil(C H W b / 8) codes + C float32 scales."""
    return math.ceil(channels * height * width * int(bits) / 8) + 4 * channels


def rate_distortion(message: torch.Tensor, bits: int, channels: int | None = None, hz: float = 2.0) -> dict:
    """Bytes and reconstruction error of sending the first ``channels`` channels at ``bits`` bits.

    Channels not sent are reconstructed as zero, so their whole energy counts as error. This
    shows how bytes scale with C_m and b for ONE trained message; a model trained with a
    narrower message would spread its information differently.

    Args:
        message: (C, H, W) or (1, C, H, W) float message C^i.
        bits: bit width b. channels: channels sent (default all). hz: messages per second.
    Returns:
        dict bits, channels, bytes (per message), bytes_per_s, rel_error (||C_bar - C|| / ||C||),
        rmse.
    """
    m = message if message.dim() == 4 else message[None]  # (1, C, H, W)
    c_all, h, w = m.shape[1:]
    c = c_all if channels is None else int(channels)
    if not 1 <= c <= c_all:
        raise ValueError(f"rate_distortion: channels must be in 1..{c_all}, got {channels}")
    recon = torch.zeros_like(m, dtype=torch.float32)
    recon[:, :c] = dequantize_symmetric(*quantize_symmetric(m[:, :c], bits))  # (1, c, H, W)
    err = (recon - m.float()).flatten()
    nbytes = packed_message_nbytes(c, h, w, bits)
    return {"bits": int(bits), "channels": c, "bytes": nbytes, "bytes_per_s": nbytes * hz,
            "rel_error": float(err.norm() / m.float().norm().clamp_min(1e-12)),
            "rmse": float(err.pow(2).mean().sqrt())}


def rate_distortion_table(message: torch.Tensor, bits=(2, 3, 4, 6, 8), channels=None, hz: float = 2.0) -> list[dict]:
    """:func:`rate_distortion` for every (bits, channels) pair; channels default 1..C."""
    c_all = (message if message.dim() == 3 else message[0]).shape[0]
    chans = channels if channels is not None else range(1, c_all + 1)
    return [rate_distortion(message, b, c, hz) for b in bits for c in chans]


# --------------------------------------------------------------------------- widget plumbing
def _live(controls: dict, draw: Callable[..., tuple[Figure, str]], button: bool = False):
    """Controls + readout + figure; ``draw(**values) -> (Figure, readout text)`` on every change.

    Args:
        controls: name -> ipywidgets value widget; names are the keyword arguments of ``draw``.
        button: redraw only when an "Update" button is pressed (for slow callbacks).
    Returns:
        VBox with attributes figure, readout and refresh.
    """
    import ipywidgets as W
    from IPython.display import display

    out, readout = W.Output(), W.HTML()
    box = W.VBox()

    def refresh(*_):
        fig, text = draw(**{k: c.value for k, c in controls.items()})
        box.figure, readout.value = fig, text
        out.clear_output(wait=True)
        with out:
            display(fig)

    trigger = []
    if button:
        go = W.Button(description="Update")
        go.on_click(refresh)
        trigger = [go]
    else:
        for c in controls.values():
            c.observe(refresh, names="value")
    box.children = [W.HBox(list(controls.values()) + trigger), readout, out]
    box.readout, box.refresh, box.controls = readout, refresh, controls
    refresh()
    return box


def _int_slider(description: str, value: int, lo: int, hi: int):
    import ipywidgets as W

    return W.IntSlider(value=value, min=lo, max=hi, step=1, description=description,
                       continuous_update=False, style=SLIDER_STYLE)


def _float_slider(description: str, value: float, lo: float, hi: float, step: float):
    import ipywidgets as W

    return W.FloatSlider(value=value, min=lo, max=hi, step=step, description=description,
                         continuous_update=False, readout_format=".2f", style=SLIDER_STYLE)


# --------------------------------------------------------------------------- builders
def quantization_figure(message: torch.Tensor, grid, bits: int, channels: int, channel: int = 0,
                        hz: float = 2.0) -> tuple[Figure, dict]:
    """Figure for :func:`quantization_explorer`: one channel before/after b-bit quantization and
    the rate-distortion curves with the chosen (bits, channels) point. Returns (Figure, point)."""
    m = message if message.dim() == 3 else message[0]  # (C, H, W)
    c_all, h, w = m.shape
    recon = dequantize_symmetric(*quantize_symmetric(m[None], bits))[0]  # (C, H, W)
    fig = Figure(figsize=(11.0, 3.2))
    ax = fig.subplots(1, 4, gridspec_kw={"width_ratios": [1, 1, 1, 1.6]})
    k = min(channel, c_all - 1)
    lim = float(m[k].abs().max().clamp_min(1e-12))
    viz.bev_image(ax[0], m[k], grid, cmap="RdBu_r", vmin=-lim, vmax=lim, title=f"C^i channel {k}", labels=False)
    viz.bev_image(ax[1], recon[k], grid, cmap="RdBu_r", vmin=-lim, vmax=lim, title=f"{bits}-bit C_bar",
                  labels=False)
    viz.bev_image(ax[2], recon[k] - m[k], grid, cmap="RdBu_r", vmin=-lim / 8, vmax=lim / 8,
                  title="error (x8 colour scale)", labels=False)
    point = rate_distortion(m, bits, channels, hz)
    viz.rate_distortion_plot(ax[3], rate_distortion_table(m, hz=hz), point,
                             dense_bytes=dense_message_nbytes(c_all, h, w) * hz)
    fig.tight_layout()
    return fig, point


def quantization_explorer(message: torch.Tensor, grid, hz: float = 2.0):
    """Widget: bit width b and message channels C_m against reconstruction error and bandwidth.

    Args:
        message: (C, H, W) or (1, C, H, W) float message C^i of one sample.
        grid: BEV grid the message covers. hz: messages per second.
    Returns:
        ipywidgets VBox (attributes figure, readout, refresh, controls).
    """
    c_all = (message if message.dim() == 3 else message[0]).shape[0]
    controls = {"bits": _int_slider("bits b", 8, 2, 8), "channels": _int_slider("channels sent", c_all, 1, c_all),
                "channel": _int_slider("channel shown", 0, 0, c_all - 1)}

    def draw(bits, channels, channel):
        fig, p = quantization_figure(message, grid, bits, channels, channel, hz)
        text = (f"{p['bits']} bit, {p['channels']} channels: {p['bytes']:,} B per message, "
                f"{p['bytes_per_s']:,.0f} B/s, relative error {100 * p['rel_error']:.2f} %")
        return fig, text

    return _live(controls, draw)


def reliability_figure(r_spa, grid, dt: float, tau_c: float, infra_xy=None) -> tuple[Figure, float]:
    """Figure for :func:`reliability_explorer`: kappa(dt) and R = kappa R_spa. Returns (Figure, kappa)."""
    from .model.fusion import temporal_confidence

    kappa = temporal_confidence(float(dt), float(tau_c))
    fig = Figure(figsize=(10.0, 3.6))
    ax = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.3, 1, 1]})
    viz.kappa_curve(ax[0], tau_c, dt_mark=dt)
    viz.reliability_map(ax[1], r_spa, grid, infra_xy, title="R_spa (learned)", colorbar=False)
    viz.reliability_map(ax[2], kappa * viz.as_numpy(r_spa), grid, infra_xy, title="R = kappa R_spa")
    fig.tight_layout()
    return fig, kappa


def reliability_explorer(r_spa, grid, dt: float = 0.1, tau_c: float = 0.5, infra_xy=None):
    """Widget: timestamp offset dt and time constant tau_c against kappa and R = kappa R_spa.

    Args:
        r_spa: (h, w) learned spatial reliability of one sample.
        grid: BEV grid. dt, tau_c: initial values (seconds).
        infra_xy: optional roadside LiDAR position (x, y) in the ego frame.
    """
    controls = {"dt": _float_slider("offset dt (s)", dt, -1.5, 1.5, 0.05),
                "tau_c": _float_slider("tau_c (s)", tau_c, 0.05, 2.0, 0.05)}
    mean_r = float(viz.as_numpy(r_spa).mean())

    def draw(dt, tau_c):
        fig, kappa = reliability_figure(r_spa, grid, dt, tau_c, infra_xy)
        return fig, f"kappa = {kappa:.3f}; mean R = {kappa * mean_r:.3f} (mean R_spa {mean_r:.3f})"

    return _live(controls, draw)


def correlation_figure(corr, radius: int, grid, di: int, dj: int) -> Figure:
    """One displacement slice K(x, delta) of a local correlation volume ((2r+1)^2, h, w)."""
    c = viz.as_numpy(corr)
    k = (di + radius) * (2 * radius + 1) + (dj + radius)  # index in displacements(radius)
    fig = Figure(figsize=(4.2, 4.2))
    ax = fig.subplots()
    viz.bev_image(ax, c[k], grid, cmap="RdBu_r", vmin=-1, vmax=1, colorbar=True, label="cosine",
                  title=f"K(x, delta = ({di}, {dj}) cells)")
    fig.tight_layout()
    return fig


def correlation_explorer(corr, radius: int, grid):
    """Widget: browse the displacements delta of a correlation volume (eq:local_correlation).

    Args:
        corr: ((2r+1)^2, h, w) correlation of one sample, ordered as ``encoder.displacements``.
        radius: r.
    """
    controls = {"di": _int_slider("delta along x (cells)", 0, -radius, radius),
                "dj": _int_slider("delta along y (cells)", 0, -radius, radius)}
    c = viz.as_numpy(corr)

    def draw(di, dj):
        k = (di + radius) * (2 * radius + 1) + (dj + radius)
        return correlation_figure(corr, radius, grid, di, dj), f"mean K = {c[k].mean():.3f}"

    return _live(controls, draw)


def mode_figure(modes, cv_prior, rho, k: int, selected: int | None = None) -> Figure:
    """Candidate k split into its two parts: rho_k p^cv and the residual (eq:trajectory_candidate)."""
    m, cv = viz.as_numpy(modes), viz.as_numpy(cv_prior)
    r = float(viz.as_numpy(rho).reshape(-1)[k])
    fig = Figure(figsize=(4.6, 4.6))
    ax = fig.subplots()
    viz.trajectories(ax, modes=m, selected=selected, cv_prior=cv, legend=False)
    viz._line(ax, r * cv, ":", "k", f"rho_k p_cv (rho = {r:.2f})", lw=1.5)
    viz._line(ax, m[k], "o-", viz.COLORS["refined"], f"candidate {k}", lw=1.8)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def mode_explorer(modes, cv_prior, rho, selected: int | None = None):
    """Widget: pick a candidate k and see rho_k p^cv and the residual it adds.

    Args:
        modes: (K, T, 2) candidates of one sample; cv_prior: (T, 2); rho: (K,).
    """
    K = viz.as_numpy(modes).shape[0]
    controls = {"k": _int_slider("mode k", 0 if selected is None else int(selected), 0, K - 1)}
    m, cv, r = viz.as_numpy(modes), viz.as_numpy(cv_prior), viz.as_numpy(rho).reshape(-1)

    def draw(k):
        resid = np.linalg.norm(m[k, -1] - r[k] * cv[-1])
        text = f"mode {k}: rho = {r[k]:.3f}, final residual {resid:.2f} m"
        return mode_figure(modes, cv_prior, rho, k, selected), text

    return _live(controls, draw)


# --------------------------------------------------------------------------- space-time corridor (Sec. 4.5.2)
def _dropdown(description: str, options, value):
    import ipywidgets as W

    return W.Dropdown(options=options, value=value, description=description, style=SLIDER_STYLE)


def draw_corridor_row(axes, corridor, lanes: dict, grid, occ_full, occ_muted, gt, steps=None, world_valid=None,
                      rsu_boxes=None, step_dt: float = 0.5) -> dict:
    """One sample in three Axes: the corridor on the BEV, then the space-time slices muted and full.

    Args:
        axes: three Axes. corridor: a :class:`~v2xwam_lite.corridor.Corridor`.
        lanes: lane id -> (N, 2) centreline in the ego frame, drawn (``corridor.sample_lanes``).
        occ_full, occ_muted: (T, X, Y) predicted occupancy with and without the world-branch message.
        gt: (T, X, Y) true occupancy. steps: 1-based steps (default 0.5-3.0 s).
        world_valid: (T,) bool. rsu_boxes: (N, 5) actors only the roadside unit labels, drawn red.
    Returns:
        dict view_full, view_muted, iou_full, iou_muted (percent, this sample), rsu_in_corridor.
    """
    from . import corridor as C

    steps = tuple(steps) if steps is not None else C.horizon_steps(step_dt)
    full = C.corridor_slice(corridor, grid, occ_full, gt, steps, step_dt=step_dt)
    muted = C.corridor_slice(corridor, grid, occ_muted, gt, steps, step_dt=step_dt)
    mask, idx = C.corridor_bins(corridor, grid) >= 0, [s - 1 for s in steps]
    valid = None if world_valid is None else viz.as_numpy(world_valid)[idx] > 0.5
    iou = {name: C.pooled_iou(*C.iou_counts(viz.as_numpy(o)[idx], viz.as_numpy(gt)[idx] > 0.5, mask, valid))
           for name, o in (("full", occ_full), ("muted", occ_muted))}
    _corridor_bev(axes[0], lanes, grid, corridor, gt, steps[-1], step_dt, rsu_boxes)
    viz.spacetime_panel(axes[1], muted, title="roadside message muted in the world branch", colorbar=False)
    viz.spacetime_panel(axes[2], full, title="full cooperative message")
    inside = int(C.boxes_in_corridor(corridor, rsu_boxes, grid).sum()) if rsu_boxes is not None else 0
    return {"view_full": full, "view_muted": muted, "iou_full": iou["full"], "iou_muted": iou["muted"],
            "rsu_in_corridor": inside}


def _corridor_bev(ax, lanes: dict, grid, cor, gt, step: int, step_dt: float, rsu_boxes=None) -> None:
    """Lanes (grey, the corridor's lane darker), the corridor, true occupancy at ``step``, RSU-only actors."""
    g = viz._grid(grid)
    for name, line in lanes.items():
        strong = name == cor.lane_id
        ax.plot(line[:, 1], line[:, 0], "-", color="0.3" if strong else "0.75", lw=1.4 if strong else 0.7)
    o = viz.as_numpy(gt)[step - 1]
    if o.max() > 0.5:
        cx, cy = g.cell_centers_np()
        ax.contour(cy, cx, o, levels=[0.5], colors="tab:blue", linewidths=0.8)
    if rsu_boxes is not None and len(rsu_boxes):
        viz.boxes_bev(ax, rsu_boxes, color="tab:red", lw=1.0, label="seen by the RSU only (now)")
    viz.corridor_outline(ax, cor)
    viz.bev_axes(ax, g, f"lane {cor.lane_id or cor.lane}; true occupancy at {step * step_dt:g} s (blue)")
    viz.ego_marker(ax)
    ax.legend(loc="lower right", fontsize=6)


def corridor_figure(corridor, lanes: dict, grid, occ_full, occ_muted, gt, **kw) -> tuple[Figure, dict]:
    """:func:`draw_corridor_row` in a fresh 1 x 3 Figure. Returns (Figure, its info dict)."""
    fig = Figure(figsize=(14.0, 4.2))
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.0, 1.25, 1.45]})
    info = draw_corridor_row(axes, corridor, lanes, grid, occ_full, occ_muted, gt, **kw)
    fig.tight_layout()
    return fig, info


def corridor_explorer(dataset, runs: dict, grid, sample: int | None = None, lane_id: str | None = None,
                      step_dt: float = 0.5):
    """Widget: pick a sample and a lane; the corridor and its space-time slices, muted and full.

    Args:
        dataset: the SPDDataset the runs were computed on.
        runs: :func:`v2xwam_lite.corridor.muted_message_outputs` result.
        grid: the BEV grid. sample, lane_id: initial choice (lane "" or None: the lane nearest the ego).
    Returns:
        ipywidgets VBox (attributes figure, readout, refresh, controls).
    """
    from . import corridor as C

    order = [int(i) for i in runs["indices"]]
    first = order[0] if sample is None else int(sample)

    def lane_options(i):
        return [("nearest to the ego", "")] + [(k, k) for k in C.sample_lanes(dataset, i)]

    controls = {"index": _dropdown("val sample", [(f"sample {i}", i) for i in order], first),
                "lane": _dropdown("lane", lane_options(first), lane_id or "")}

    def new_sample(change):
        keep, options = controls["lane"].value, lane_options(change["new"])
        controls["lane"].options = options
        controls["lane"].value = keep if keep in [v for _, v in options] else ""

    controls["index"].observe(new_sample, names="value")  # before _live's redraw observer

    def draw(index, lane):
        n = order.index(index)
        cor = C.sample_corridor(dataset, index, lane or None)
        fig, info = corridor_figure(cor, C.sample_lanes(dataset, index), grid, runs["occ_full"][n],
                                    runs["occ_muted"][n], runs["gt"][n], steps=runs["steps"],
                                    world_valid=runs["world_valid"][n], rsu_boxes=C.rsu_only_boxes(dataset, index),
                                    step_dt=step_dt)
        text = (f"sample {index}, lane {cor.lane_id}: corridor IoU {info['iou_full']:.2f} % with the message, "
                f"{info['iou_muted']:.2f} % muted; roadside-only actors in the corridor now: "
                f"{info['rsu_in_corridor']}")
        return fig, text

    return _live(controls, draw)

# --------------------------------------------------------------------------- ablation switches (Sec. 4.4)
def ablation_figure(outputs: dict, variant: str, sample: dict, grid, step: int = 6, reference: str = "default",
                    threshold: float = 0.30, step_dt: float = 0.5) -> tuple[Figure, dict]:
    """Occupancy at one step for the reference and a variant, their difference, and the plans.

    Args:
        outputs: variant name -> single-sample output dict (occ (T, X, Y), traj, traj_prelim (T, 2)).
        variant: which variant to compare. sample: the dataset item (occ, traj, drivable).
        step: 1-based horizon step.
    Returns:
        (Figure, dict max_abs_occ_diff, traj_shift_m (at the last step), iou_reference, iou_variant).
    """
    from .metrics import occupied_iou

    ref, var = outputs[reference], outputs[variant]
    fig = Figure(figsize=(14.0, 4.0))
    ax = fig.subplots(1, 4)
    for a, name, out in ((ax[0], reference, ref), (ax[1], variant, var)):
        viz.occupancy_panel(a, out["occ"][step - 1], grid, gt=sample["occ"][step - 1],
                            background=sample["drivable"][0], title=f"{name}: occupancy at {step * step_dt:g} s")
    diff = viz.as_numpy(var["occ"][step - 1]) - viz.as_numpy(ref["occ"][step - 1])
    lim = max(float(np.abs(diff).max()), 1e-6)
    viz.bev_image(ax[2], diff, grid, cmap="RdBu_r", vmin=-lim, vmax=lim, colorbar=True,
                  title=f"{variant} minus {reference}")
    viz.trajectories(ax[3], gt=sample["traj"], prelim=ref["traj_prelim"], refined=ref["traj"], legend=False,
                     title=f"plans: {reference} (red), {variant} (purple)")
    viz._line(ax[3], var["traj"], "v-", "tab:purple", f"{variant} refined", lw=1.2)
    ax[3].legend(fontsize=7, loc="best")
    fig.tight_layout()
    valid = torch.ones(1, ref["occ"].shape[0], dtype=torch.bool)
    iou = {name: occupied_iou(o["occ"][None], sample["occ"][None], valid, threshold, steps=(step,))["avg"]
           for name, o in (("ref", ref), ("var", var))}
    shift = float(np.linalg.norm(viz.as_numpy(var["traj"])[-1] - viz.as_numpy(ref["traj"])[-1]))
    return fig, {"max_abs_occ_diff": float(np.abs(diff).max()), "traj_shift_m": shift,
                 "iou_reference": iou["ref"], "iou_variant": iou["var"]}


def ablation_explorer(outputs: dict, sample: dict, grid, reference: str = "default", step: int = 6,
                      step_dt: float = 0.5):
    """Widget: pick a switched variant and a horizon; see what the switch changes in the outputs.

    Args:
        outputs: variant name -> single-sample output dict (see :func:`ablation_figure`).
        sample: the dataset item. grid: BEV grid. reference: the name to compare against.
    """
    names = [k for k in outputs if k != reference]
    T = int(viz.as_numpy(outputs[reference]["occ"]).shape[0])
    controls = {"variant": _dropdown("variant", names, names[0]), "step": _int_slider("step", step, 1, T)}

    def draw(variant, step):
        fig, info = ablation_figure(outputs, variant, sample, grid, step, reference, step_dt=step_dt)
        text = (f"{variant} at {step * step_dt:g} s: max |occupancy change| {info['max_abs_occ_diff']:.3f}; "
                f"IoU {info['iou_reference']:.2f} % -> {info['iou_variant']:.2f} %; final waypoint moves "
                f"{info['traj_shift_m']:.2f} m")
        return fig, text

    return _live(controls, draw)


# --------------------------------------------------------------------------- world model, transport, refinement
def edit_plan(traj: torch.Tensor, speed_scale: float = 1.0, lateral_offset: float = 0.0) -> torch.Tensor:
    """An edited prospective plan p'_tau = s p_tau + h_tau [0, lateral_offset], h_tau = tau / T.

    ``speed_scale`` s stretches every waypoint along the plan (s = 0.5 covers half the distance in
    the same time, 0 stands still); ``lateral_offset`` (metres, + left) grows linearly to its full
    value at the last step, so the edited plan still starts at the ego origin.

    Args:
        traj: (..., T, 2) waypoints, metres.
    Returns:
        (..., T, 2) edited waypoints, metres.
    """
    from .model.planner import horizon_fraction

    h = horizon_fraction(traj.shape[-2], traj.device, traj.dtype)  # (T,)
    return speed_scale * traj + torch.stack([torch.zeros_like(h), lateral_offset * h], dim=-1)  # (..., T, 2)


def world_under_plan(model, scene: dict, traj: torch.Tensor) -> dict:
    """f_world for a chosen plan: F^w, F^h, z_bar = mean_n z_n, the plan and its actions (eq:action_sequence).

    ``V2XWAM.forward`` feeds the world model the same way with the planner's own P^(0).

    Args:
        model: a V2XWAM. scene: ``model.scene(batch)`` (keys Z, F_w, F_h). traj: (B, T, 2) metres.
    Returns:
        the world model's output dict (occ, flow, motion_conf, world_tokens, ...).
    """
    from .model.planner import action_sequence

    return model.world(scene["F_w"], scene["F_h"], scene["Z"].mean(dim=1), traj, action_sequence(traj))


def world_features(world, scene: dict, traj: torch.Tensor) -> dict:
    """The world model's intermediate maps for a plan, as ``WorldModel.forward`` computes them.

    U (eq:world_base), e^a (eq:action_embedding; None without action conditioning), gamma and beta
    (eq:affine_parameters), the FiLM scale and shift (eq:action_time_modulation), and the decoded
    features H^o, H^v (B*T, Cd, X, Y).

    Args:
        world: a WorldModel. scene: ``model.scene(batch)``. traj: (B, T, 2) metres.
    """
    from .model.planner import action_sequence

    F_w, F_h, z_bar = scene["F_w"], scene["F_h"], scene["Z"].mean(dim=1)
    U = world.world_base(F_w, z_bar)  # (B, C, h, w)
    e_a = world.action_embedding(traj, action_sequence(traj)) if world.uses_action else None  # (B, T, d)
    gamma, beta = world.affine_parameters(e_a, F_w.shape[0])  # (B, T, C) each
    scale, shift = world.modulation(gamma, beta)  # (B, T, C) each
    H_o = world.occ_fuse(world.occ_core(U, scale, shift), F_h)  # (B*T, Cd, X, Y)
    H_v = world.flow_fuse(world.flow_core(U, scale, shift), F_h)  # (B*T, Cd, X, Y)
    return dict(U=U, e_a=e_a, gamma=gamma, beta=beta, scale=scale, shift=shift, H_o=H_o, H_v=H_v)


def occupancy_change(base: torch.Tensor, edited: torch.Tensor, threshold: float = 0.30) -> dict:
    """How much an occupancy map (X, Y) moved: total |dO| (cells), largest |dO|, occupied cells before/after."""
    diff = (edited - base).abs()
    return {"changed": float(diff.sum()), "max_change": float(diff.max()),
            "occupied_before": int((base >= threshold).sum()), "occupied_after": int((edited >= threshold).sum())}


@torch.no_grad()
def action_world_figure(model, scene: dict, traj: torch.Tensor, grid, speed_scale: float = 1.0,
                        lateral_offset: float = 0.0, step: int = 6, base: dict | None = None, gt=None,
                        background=None, dt: float = 0.5) -> tuple[Figure, dict]:
    """The same scene under the planner's plan and under an edited plan: occupancy at ``step``.

    Args:
        model: V2XWAM. scene: ``model.scene(batch)`` of ONE sample. traj: (1, T, 2) the planner's P^(0).
        speed_scale, lateral_offset: the edit (:func:`edit_plan`). step: 1-based horizon.
        base: optional ``world_under_plan(model, scene, traj)`` (computed when absent).
        gt, background: optional (X, Y) true occupancy (outlined) and drivable area.
    Returns:
        (Figure, :func:`occupancy_change` of the two maps plus ``end``, the edited final waypoint).
    """
    base = base if base is not None else world_under_plan(model, scene, traj)
    edited = edit_plan(traj, speed_scale, lateral_offset)  # (1, T, 2)
    o0, o1 = base["occ"][0, step - 1], world_under_plan(model, scene, edited)["occ"][0, step - 1]  # (X, Y)
    fig = Figure(figsize=(12.0, 4.6))
    ax = fig.subplots(1, 3)
    viz.occupancy_panel(ax[0], o0, grid, gt=gt, background=background, title=f"planner's plan, {step * dt:g} s")
    viz.occupancy_panel(ax[1], o1, grid, gt=gt, background=background,
                        title=f"speed x{speed_scale:.2f}, lateral {lateral_offset:+.1f} m")
    diff = viz.as_numpy(o1 - o0)
    lim = max(float(np.abs(diff).max()), 1e-3)
    viz.bev_image(ax[2], diff, grid, cmap="RdBu_r", vmin=-lim, vmax=lim, title="edited - planner's", colorbar=True,
                  label="dO")
    for a in ax:
        viz._line(a, traj[0], "s-", viz.COLORS["prelim"], "planner's P(0)", lw=1.2)
    for a in ax[1:]:
        viz._line(a, edited[0], "^-", viz.COLORS["refined"], "edited plan", lw=1.2)
    ax[2].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    stats = occupancy_change(o0, o1)
    stats["end"] = tuple(float(v) for v in edited[0, -1])
    return fig, stats


def action_world_explorer(model, scene: dict, traj: torch.Tensor, grid, step: int = 6, gt=None, background=None,
                          dt: float = 0.5):
    """Widget: edit the prospective action (speed scale, lateral offset) and redraw the predicted occupancy.

    Args: as :func:`action_world_figure` (one sample); ``gt`` (T, X, Y) true occupancy, optional.
    Returns:
        ipywidgets VBox (attributes figure, readout, refresh, controls).
    """
    T = traj.shape[1]
    with torch.no_grad():
        base = world_under_plan(model, scene, traj)
    controls = {"speed_scale": _float_slider("speed scale", 1.0, 0.0, 2.0, 0.1),
                "lateral_offset": _float_slider("lateral offset at 5 s (m)", 0.0, -6.0, 6.0, 0.5),
                "step": _int_slider("horizon step", step, 1, T)}

    def draw(speed_scale, lateral_offset, step):
        g = None if gt is None else gt[step - 1]
        fig, s = action_world_figure(model, scene, traj, grid, speed_scale, lateral_offset, step, base, g,
                                     background, dt)
        text = (f"speed x{speed_scale:.2f}, lateral {lateral_offset:+.1f} m, at {step * dt:g} s: total |dO| = "
                f"{s['changed']:.3f} cells, largest {s['max_change']:.4f}; occupied cells "
                f"{s['occupied_before']} -> {s['occupied_after']}")
        return fig, text

    return _live(controls, draw)


def deadzone_figure(flow_raw, motion_conf, grid, d0: float, d_max: float, eps: float = 1e-6) -> tuple[Figure, dict]:
    """Raw flow, dead-zone and shrunk flow lengths of one horizon (eq:adaptive_deadzone, eq:flow_shrinkage).

    Args:
        flow_raw: (2, X, Y) V^r in metres. motion_conf: (X, Y) m in [0, 1]. d0, d_max: metres.
    Returns:
        (Figure, stats): kept (fraction of moving raw cells whose flow survives), mean_raw and
        mean_shrunk (mean lengths over the grid, metres).
    """
    from .model.world import adaptive_deadzone, flow_shrinkage

    raw, m = torch.as_tensor(flow_raw).float(), torch.as_tensor(motion_conf).float()
    dead = adaptive_deadzone(m, d0, d_max)  # (X, Y)
    shrunk = flow_shrinkage(raw, dead, eps)  # (2, X, Y)
    n_raw, n_s = raw.norm(dim=0), shrunk.norm(dim=0)  # (X, Y)
    vmax = max(float(n_raw.max()), 1e-3)
    fig = Figure(figsize=(13.0, 3.6))
    ax = fig.subplots(1, 4)
    viz.bev_image(ax[0], m, grid, cmap="viridis", vmin=0, vmax=1, title="motion confidence m", labels=False)
    viz.bev_image(ax[1], dead, grid, cmap="viridis", vmin=0, vmax=d0 + d_max, title="dead-zone d (m)",
                  colorbar=True, labels=False)
    viz.bev_image(ax[2], n_raw, grid, cmap="magma", vmin=0, vmax=vmax, title="||V^r|| (m)", labels=False)
    viz.bev_image(ax[3], n_s, grid, cmap="magma", vmin=0, vmax=vmax, title="||V^s|| (m)", colorbar=True,
                  labels=False)
    fig.tight_layout()
    moving = n_raw > 0
    kept = float((n_s[moving] > 0).float().mean()) if bool(moving.any()) else 0.0
    return fig, {"kept": kept, "mean_raw": float(n_raw.mean()), "mean_shrunk": float(n_s.mean())}


def deadzone_explorer(flow_raw, motion_conf, grid, d0: float = 0.05, d_max: float = 0.5):
    """Widget: the dead-zone constants d0 and d_max against how much of the raw flow survives.

    Args:
        flow_raw: (2, X, Y) V^r of one horizon, metres. motion_conf: (X, Y) m.
    """
    controls = {"d0": _float_slider("d0 (m)", d0, 0.0, 1.0, 0.05),
                "d_max": _float_slider("d_max (m)", d_max, 0.0, 2.0, 0.05)}

    def draw(d0, d_max):
        fig, s = deadzone_figure(flow_raw, motion_conf, grid, d0, d_max)
        text = (f"flow kept on {100 * s['kept']:.1f} % of the cells with raw flow; mean length "
                f"{s['mean_raw']:.3f} m -> {s['mean_shrunk']:.3f} m")
        return fig, text

    return _live(controls, draw)


def constant_flow(grid, dx: float, dy: float, batch: int = 1) -> torch.Tensor:
    """A constant metric flow field (batch, 2, X, Y): every cell moves by (dx, dy) metres."""
    return torch.tensor([float(dx), float(dy)])[None, :, None, None].expand(batch, 2, *grid.shape).contiguous()


def field_centroid(field: torch.Tensor, grid) -> tuple[float, float]:
    """Mass-weighted centre (x, y) in metres of a non-negative BEV field (X, Y)."""
    cx, cy = grid.cell_centers(dtype=torch.float64)
    f = field.double()
    mass = f.sum().clamp_min(1e-12)
    return float((f * cx).sum() / mass), float((f * cy).sum() / mass)


def warp_figure(field: torch.Tensor, grid, dx: float, dy: float, center=(0.0, 0.0),
                radius: float = 15.0) -> tuple[Figure, dict]:
    """A field (X, Y) before and after warp_bev with a constant flow (dx, dy) metres (eq:flow_transport).

    Returns:
        (Figure, stats): mass_before, mass_after (cell sums), shift (dx, dy) of the centroid, metres.
    """
    from .model.world import warp_bev

    f = torch.as_tensor(field).float()
    out = warp_bev(f[None], constant_flow(grid, dx, dy), grid)[0]  # (X, Y)
    fig = Figure(figsize=(8.4, 4.2))
    ax = fig.subplots(1, 2)
    viz.bev_image(ax[0], f, grid, cmap="Reds", vmin=0, vmax=1, title="O_prev")
    viz.bev_image(ax[1], out, grid, cmap="Reds", vmin=0, vmax=1, title=f"W(O_prev, V), V = ({dx:+.2f}, {dy:+.2f}) m")
    viz.flow_panel(ax[1], constant_flow(grid, dx, dy)[0], grid, mask=f > 0.5, stride=2)
    for a in ax:
        viz.zoom_bev(a, center[0], center[1], radius)
    fig.tight_layout()
    (x0, y0), (x1, y1) = field_centroid(f, grid), field_centroid(out, grid)
    return fig, {"mass_before": float(f.sum()), "mass_after": float(out.sum()), "shift": (x1 - x0, y1 - y0)}


def warp_explorer(field: torch.Tensor, grid, center=(0.0, 0.0), radius: float = 15.0):
    """Widget: move a field by a constant metric flow (dx, dy) and read the centroid shift and mass."""
    controls = {"dx": _float_slider("dx (m)", 2.0, -8.0, 8.0, 0.25),
                "dy": _float_slider("dy (m)", 1.0, -8.0, 8.0, 0.25)}

    def draw(dx, dy):
        fig, s = warp_figure(field, grid, dx, dy, center, radius)
        text = (f"centroid moved by ({s['shift'][0]:+.2f}, {s['shift'][1]:+.2f}) m; mass "
                f"{s['mass_before']:.2f} -> {s['mass_after']:.2f} cells")
        return fig, text

    return _live(controls, draw)


def refinement_bound(refiner, T: int) -> torch.Tensor:
    """The correction bound s_ref h_tau^gamma_r per axis (eq:trajectory_correction): (T, 2) metres."""
    from .model.planner import horizon_fraction

    h = horizon_fraction(T, refiner.s_ref.device, refiner.s_ref.dtype)  # (T,)
    return refiner.s_ref * h[:, None] ** refiner.cfg.gamma_r


@torch.no_grad()
def refinement_figure(model, scene: dict, plan: dict, grid, speed_scale: float = 1.0, lateral_offset: float = 0.0,
                      step: int = 6, dt: float = 0.5) -> tuple[Figure, dict]:
    """Refine an edited preliminary plan of one sample with the world it leads to (eq:trajectory_correction).

    The planning tokens q_{k*} stay those of the planner; the world tokens come from the world
    model run under the edited plan, so the correction is the refiner's answer to that world.

    Args:
        model: V2XWAM. scene: ``model.scene(batch)``. plan: ``model.planner(...)`` output (traj_prelim,
            q_selected). speed_scale, lateral_offset: the edit (:func:`edit_plan`). step: occupancy shown.
    Returns:
        (Figure, stats): max_correction (m), final (Delta p at the last step, metres).
    """
    prelim = edit_plan(plan["traj_prelim"], speed_scale, lateral_offset)  # (1, T, 2)
    world = world_under_plan(model, scene, prelim)
    ref = model.refiner(prelim, plan["q_selected"], world["world_tokens"])
    fig = Figure(figsize=(10.0, 4.6))
    ax = fig.subplots(1, 2)
    viz.refinement_panel(ax[0], prelim[0], ref["traj"][0], grid, occ=world["occ"][0, step - 1],
                         title=f"occupancy at {step * dt:g} s under the edited P(0)")
    viz.correction_profile(ax[1], ref["traj_delta"][0], refinement_bound(model.refiner, prelim.shape[1]), dt)
    fig.tight_layout()
    delta = ref["traj_delta"][0]
    return fig, {"max_correction": float(delta.abs().max()), "final": tuple(float(v) for v in delta[-1])}


def refinement_explorer(model, scene: dict, plan: dict, grid, step: int = 6, dt: float = 0.5):
    """Widget: edit the preliminary plan and watch the refiner's correction answer the new world."""
    controls = {"speed_scale": _float_slider("speed scale", 1.0, 0.0, 2.0, 0.1),
                "lateral_offset": _float_slider("lateral offset at 5 s (m)", 0.0, -6.0, 6.0, 0.5)}

    def draw(speed_scale, lateral_offset):
        fig, s = refinement_figure(model, scene, plan, grid, speed_scale, lateral_offset, step, dt)
        return fig, (f"largest correction {s['max_correction']:.3f} m; at the last step "
                     f"({s['final'][0]:+.3f}, {s['final'][1]:+.3f}) m")

    return _live(controls, draw)


# --------------------------------------------------------------------------- training
def loss_balance_figure(parts: dict, world: float = 1.0, flow: float = 2.0) -> tuple[Figure, dict]:
    """Shares of plan, safe, occupancy and flow in L = L_plan + L_safe + lambda_world (L_occ + lambda_flow L_flow).

    Args:
        parts: :func:`v2xwam_lite.losses.total_loss` parts (their groups do not depend on the two weights).
        world, flow: lambda_world and lambda_flow to evaluate.
    Returns:
        (Figure, stats): total and the share (fraction) of each group.
    """
    contrib = viz.loss_contributions(parts, world, flow)
    sums = {g: sum(contrib[k] for k in keys) for g, keys in viz.LOSS_GROUPS.items()}
    total = sum(sums.values())
    fig = Figure(figsize=(8.0, 3.2))
    ax = fig.subplots(1, 2)
    colors = [viz.LOSS_COLORS[g] for g in sums]
    ax[0].bar(list(sums), [v / max(total, 1e-12) for v in sums.values()], color=colors)
    ax[0].set_ylabel("share of the total")
    ax[0].set_ylim(0, 1)
    ax[0].set_title(f"lambda_world = {world:.2f}, lambda_flow = {flow:.2f}", fontsize=9)
    ax[1].bar(list(sums), list(sums.values()), color=colors)
    ax[1].set_ylabel("contribution to the total")
    ax[1].set_title(f"total {total:.3f}", fontsize=9)
    fig.tight_layout()
    return fig, {"total": total, **{g: v / max(total, 1e-12) for g, v in sums.items()}}


def loss_balance_explorer(parts: dict, world: float = 1.0, flow: float = 2.0):
    """Widget: the two joint weights lambda_world and lambda_flow against the balance of the loss."""
    controls = {"world": _float_slider("lambda_world", world, 0.0, 3.0, 0.05),
                "flow": _float_slider("lambda_flow", flow, 0.0, 4.0, 0.05)}

    def draw(world, flow):
        fig, s = loss_balance_figure(parts, world, flow)
        text = f"total {s['total']:.3f}: " + ", ".join(f"{g} {100 * s[g]:.1f} %" for g in viz.LOSS_GROUPS)
        return fig, text

    return _live(controls, draw)
