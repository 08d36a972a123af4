"""ipywidgets builders for the notebooks, and the teaching computations they vary.

A builder returns a widget (a ``VBox`` of controls, a one-line readout and the figure). Its
callback computes with the library and draws with a :mod:`v2xwam_lite.viz` function into a fresh
Figure (no pyplot state, so nothing leaks into later cells), and writes the readout. The builder
runs the callback once, so building the widget exercises it; tests set a control's value and
check that the readout and the figure changed. Every returned box carries ``.figure``,
``.readout`` (an ``HTML`` widget) and ``.refresh()``. Each ``*_figure`` function is the static
view of one widget: it returns the Figure, and most also return the numbers the readout prints.

Nothing here draws: plotting is :mod:`v2xwam_lite.viz`; the b-bit teaching quantizer and its
rate-distortion counts are :mod:`v2xwam_lite.model.comm` (:func:`rate_distortion` is used here).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch

from . import contract, viz
from .config import OCC_THRESHOLD
from .corridor import (
    boxes_in_corridor,
    corridor_bins,
    corridor_slice,
    horizon_steps,
    iou_counts,
    pooled_iou,
    rsu_only_boxes,
    sample_corridor,
    sample_lanes,
)
from .data import collate
from .data.pair import temporal_confidence
from .metrics import l2_error, occupied_iou
from .model.comm import (
    dense_message_nbytes,
    dequantize_symmetric,
    quantize_symmetric,
    rate_distortion,
    rate_distortion_table,
)
from .model.planner import action_sequence, edit_plan, horizon_fraction
from .model.wam import world_under_plan
from .model.world import adaptive_deadzone, flow_shrinkage, warp_bev
from .studies.faults import Fault, FaultyDataset

if TYPE_CHECKING:
    from matplotlib.figure import Figure

SLIDER_STYLE = {"description_width": "initial"}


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
    k = min(channel, c_all - 1)
    point = rate_distortion(m, bits, channels, hz)
    fig = viz.quantization_error_figure(m[k], recon[k], grid, k, bits, rate_distortion_table(m, hz=hz), point,
                                dense_bytes=dense_message_nbytes(c_all, h, w) * hz)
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
    controls = {"bits": _int_slider("bits b", 8, 2, 8),
                "channels": _int_slider("channels sent", c_all, 1, c_all),
                "channel": _int_slider("channel shown", 0, 0, c_all - 1)}

    def draw(bits, channels, channel):
        fig, p = quantization_figure(message, grid, bits, channels, channel, hz)
        text = (f"{p['bits']} bit, {p['channels']} channels: {p['bytes']:,} B per message, "
                f"{p['bytes_per_s']:,.0f} B/s, relative error {100 * p['rel_error']:.2f} %")
        return fig, text

    return _live(controls, draw)


def reliability_figure(r_spa, grid, dt: float, tau_c: float, infra_xy=None) -> tuple[Figure, float]:
    """Figure for :func:`reliability_explorer`: kappa(dt) and R = kappa R_spa. Returns (Figure, kappa)."""
    kappa = temporal_confidence(float(dt), float(tau_c))
    fig = viz.reliability_kappa_figure(r_spa, kappa * viz.as_numpy(r_spa), grid, tau_c, dt, infra_xy)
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


FAULT_CHOICES = (("delay, flagged (s)", "delay"), ("delay, hidden (s)", "delay_hidden"),
                 ("calibration shift (m)", "calib_m"), ("calibration rotation (deg)", "calib_deg"))


def fault_sample(model, dataset, index: int, fault=None, step: int = 3,
                 threshold: float = OCC_THRESHOLD) -> dict:
    """One sample of ``dataset`` with its roadside input under ``fault``, the model's answer and its scores.

    The fault is applied by :class:`~v2xwam_lite.studies.faults.FaultyDataset` (only the roadside inputs
    change). Returns:
        dict: kappa (the faulted input's temporal confidence), reliability ((h, w) R = kappa R_spa),
        occ and gt ((X, Y) at ``step``), plan and gt_traj ((T, 2)), infra_xy (the believed roadside
        position), iou and l2: the sample's occupied IoU (%, at ``threshold``) and L2 (m), each the
        average over 1, 2 and 3 s of :mod:`v2xwam_lite.metrics`, as in the evaluation tables.
    """
    ds = dataset if fault is None else FaultyDataset.from_dataset(dataset, fault)
    sample = ds[index]
    batch = collate([sample])
    with torch.no_grad():
        out = model(batch)
    kappa = float(batch["pair_geometry"][0, 5])
    dt = model.cfg.step_dt
    iou = occupied_iou(out["occ"], batch["occ"], batch["world_valid"], threshold, dt=dt)["avg"]
    l2 = l2_error(out["traj"], batch["traj"], batch["traj_valid"], dt=dt)["avg"]
    return {"kappa": kappa, "reliability": out["reliability_total"][0, 0], "occ": out["occ"][0, step - 1],
            "gt": sample["occ"][step - 1], "plan": out["traj"][0], "gt_traj": sample["traj"],
            "infra_xy": batch["pair_geometry"][0, :2],
            "iou": float(iou), "l2": float(l2)}


def fault_explorer(model, dataset, index: int, kind: str = "calib_m", magnitude: float = 1.0, step: int = 3):
    """Widget: put a delay or a calibration error on one sample's roadside input and watch the model answer.

    Every change re-reads the sample through :class:`~v2xwam_lite.studies.faults.FaultyDataset` and runs the
    model again (press "Update"): the reliability map, the predicted occupancy at ``step`` and the plan
    change, and the readout gives kappa_t, the sample's IoU and L2 beside the clean input's.
    """
    controls = {"kind": _dropdown("fault", list(FAULT_CHOICES), kind),
                "magnitude": _float_slider("magnitude", magnitude, 0.0, 3.0, 0.25)}
    clean = fault_sample(model, dataset, index, None, step)
    dt = model.cfg.step_dt

    def draw(kind, magnitude):
        fault = Fault(kind, float(magnitude))
        r = fault_sample(model, dataset, index, fault, step)
        fig = viz.fault_sample_figure(r["reliability"], r["occ"], dataset.grid, r["gt"], r["plan"],
                                      r["gt_traj"], r["infra_xy"], fault.name, step, dt)
        return fig, (f"{fault.name}: kappa_t {r['kappa']:.2f} (clean {clean['kappa']:.2f}); "
                     f"IoU {r['iou']:.1f} % (clean {clean['iou']:.1f} %); "
                     f"L2 {r['l2']:.2f} m (clean {clean['l2']:.2f} m)")

    return _live(controls, draw, button=True)


def displacement_index(radius: int, di: int, dj: int) -> int:
    """Index of the displacement (di, dj) in ``encoder.displacements(radius)`` (di outer, dj inner)."""
    return (di + radius) * (2 * radius + 1) + (dj + radius)


def correlation_figure(corr, radius: int, grid, di: int, dj: int) -> Figure:
    """One displacement slice K(x, delta) of a local correlation volume ((2r+1)^2, h, w)."""
    return viz.correlation_slice_figure(viz.as_numpy(corr)[displacement_index(radius, di, dj)], grid, di, dj)


def future_explorer(out: dict, grid, gt=None, background=None, dt: float = 0.5,
                    threshold: float = OCC_THRESHOLD):
    """Widget: step through the predicted future of one sample (Eq. 2's world output).

    Args:
        out: one sample's outputs (``notebooks.pick``): ``occ`` (T, X, Y), ``flow`` (T, 2, X, Y), ``traj``.
        gt: (T, X, Y) true occupancy (optional). background: (X, Y) map underneath.
    """
    occ, flow = viz.as_numpy(out["occ"]), viz.as_numpy(out["flow"])
    truth = None if gt is None else viz.as_numpy(gt)
    controls = {"step": _int_slider("future step tau", 1, 1, occ.shape[0])}

    def draw(step):
        o = occ[step - 1]
        text = f"t = {step * dt:g} s: {int((o > threshold).sum())} cells predicted occupied"
        if truth is not None:
            g = truth[step - 1] > 0.5
            p = o > threshold
            union = int((g | p).sum())
            text += (f", {int(g.sum())} truly occupied, occupied IoU "
                     f"{100 * (g & p).sum() / union:.1f} %" if union else ", none truly occupied")
        now = None if truth is None else truth[step - 1]
        fig = viz.future_step_figure(o, flow[step - 1], grid, step, now, background, dt, threshold,
                                     plan=out.get("traj"))
        return fig, text

    return _live(controls, draw)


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
        k = displacement_index(radius, di, dj)
        return correlation_figure(corr, radius, grid, di, dj), f"mean K = {c[k].mean():.3f}"

    return _live(controls, draw)


def mode_figure(modes, cv_prior, rho, k: int, selected: int | None = None) -> Figure:
    """Candidate k split into its two parts: rho_k p^cv and the residual (eq:trajectory_candidate)."""
    m, cv = viz.as_numpy(modes), viz.as_numpy(cv_prior)
    r = float(viz.as_numpy(rho).reshape(-1)[k])
    return viz.mode_split_figure(m, cv, r * cv, r, k, selected)


COMMANDS = tuple((f"{name} ({i})", i) for i, name in enumerate(contract.COMMANDS))  # (dropdown label, value)


def with_condition(batch: dict, command: int | None = None, speed_scale: float = 1.0) -> dict:
    """A copy of a one-sample batch with its route command replaced and its ego state scaled.

    ``speed_scale`` multiplies the whole ego state (velocity, acceleration, yaw rate), as if the
    ego moved that much faster on the same path; the sensor history is left as it is.
    """
    edited = dict(batch)
    if command is not None:
        edited["command"] = torch.full_like(batch["command"], int(command))
    edited["ego_state"] = batch["ego_state"] * float(speed_scale)
    return edited


def command_explorer(model, batch: dict, command: int | None = None):
    """Widget: change the route command and the ego's speed, and watch the candidates and the plan move.

    Args:
        batch: a collated batch of one sample. command: the initial command (default the sample's).
    """
    start = int(batch["command"][0]) if command is None else int(command)
    controls = {"command": _dropdown("command", list(COMMANDS), start),
                "speed_scale": _float_slider("ego speed scale", 1.0, 0.0, 2.0, 0.25)}
    names = dict((v, k) for k, v in COMMANDS)

    def draw(command, speed_scale):
        with torch.no_grad():
            out = model(with_condition(batch, command, speed_scale))
        p = torch.softmax(out["mode_logits"][0], 0)
        end = out["traj"][0, -1]
        title = f"command {names[command]}, speed x{speed_scale:g}"
        fig = viz.command_plan_figure(out, batch["traj"][0], title)
        return fig, (f"k* = {int(out['mode_index'][0])} (p = {float(p.max()):.2f}); refined plan at 5 s "
                     f"({float(end[0]):+.1f}, {float(end[1]):+.1f}) m")

    return _live(controls, draw)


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


def corridor_comparison(corridor, grid, occ_full, occ_muted, gt, steps=None, world_valid=None, rsu_boxes=None,
                         step_dt: float = 0.5) -> dict:
    """One sample's corridor views and IoUs with the full and the muted message.

    Args: as :func:`draw_corridor_row`.
    Returns:
        dict view_full, view_muted, iou_full, iou_muted (percent, this sample), rsu_in_corridor, and
        steps (the 1-based steps used).
    """
    steps = tuple(steps) if steps is not None else horizon_steps(step_dt)
    full = corridor_slice(corridor, grid, occ_full, gt, steps, step_dt=step_dt)
    muted = corridor_slice(corridor, grid, occ_muted, gt, steps, step_dt=step_dt)
    mask, idx = corridor_bins(corridor, grid) >= 0, [s - 1 for s in steps]
    valid = None if world_valid is None else viz.as_numpy(world_valid)[idx] > 0.5
    iou = {name: pooled_iou(*iou_counts(viz.as_numpy(o)[idx], viz.as_numpy(gt)[idx] > 0.5, mask, valid))
           for name, o in (("full", occ_full), ("muted", occ_muted))}
    inside = int(boxes_in_corridor(corridor, rsu_boxes, grid).sum()) if rsu_boxes is not None else 0
    return {"view_full": full, "view_muted": muted, "iou_full": iou["full"], "iou_muted": iou["muted"],
            "rsu_in_corridor": inside, "steps": steps}


def draw_corridor_row(axes, corridor, lanes: dict, grid, occ_full, occ_muted, gt, steps=None,
                      world_valid=None, rsu_boxes=None, step_dt: float = 0.5) -> dict:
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
    info = corridor_comparison(corridor, grid, occ_full, occ_muted, gt, steps, world_valid, rsu_boxes,
                               step_dt)
    last = info.pop("steps")[-1]
    viz.corridor_row(axes, lanes, grid, corridor, gt, last, info["view_muted"], info["view_full"], rsu_boxes,
                     step_dt)
    return info


def corridor_figure(corridor, lanes: dict, grid, occ_full, occ_muted, gt, steps=None, world_valid=None,
                    rsu_boxes=None, step_dt: float = 0.5) -> tuple[Figure, dict]:
    """:func:`draw_corridor_row` in a fresh 1 x 3 Figure. Returns (Figure, its info dict)."""
    info = corridor_comparison(corridor, grid, occ_full, occ_muted, gt, steps, world_valid, rsu_boxes,
                               step_dt)
    last = info.pop("steps")[-1]
    fig = viz.corridor_row_figure(lanes, grid, corridor, gt, last, info["view_muted"], info["view_full"],
                                  rsu_boxes, step_dt)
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
    order = [int(i) for i in runs["indices"]]
    first = order[0] if sample is None else int(sample)

    def lane_options(i):
        return [("nearest to the ego", "")] + [(k, k) for k in sample_lanes(dataset, i)]

    controls = {"index": _dropdown("val sample", [(f"sample {i}", i) for i in order], first),
                "lane": _dropdown("lane", lane_options(first), lane_id or "")}

    def new_sample(change):
        keep, options = controls["lane"].value, lane_options(change["new"])
        controls["lane"].options = options
        controls["lane"].value = keep if keep in [v for _, v in options] else ""

    controls["index"].observe(new_sample, names="value")  # before _live's redraw observer

    def draw(index, lane):
        n = order.index(index)
        cor = sample_corridor(dataset, index, lane or None)
        fig, info = corridor_figure(cor, sample_lanes(dataset, index), grid, runs["occ_full"][n],
                                    runs["occ_muted"][n], runs["gt"][n], steps=runs["steps"],
                                    world_valid=runs["world_valid"][n],
                                    rsu_boxes=rsu_only_boxes(dataset, index), step_dt=step_dt)
        text = (f"sample {index}, lane {cor.lane_id}: corridor IoU {info['iou_full']:.2f} % with the "
                f"message, {info['iou_muted']:.2f} % muted; roadside-only actors in the corridor now: "
                f"{info['rsu_in_corridor']}")
        return fig, text

    return _live(controls, draw)

# --------------------------------------------------------------------------- ablation switches (Sec. 4.4)
def ablation_figure(outputs: dict, variant: str, sample: dict, grid, step: int = 6,
                    reference: str = "default",
                    threshold: float = OCC_THRESHOLD, step_dt: float = 0.5) -> tuple[Figure, dict]:
    """Occupancy at one step for the reference and a variant, their difference, and the plans.

    Args:
        outputs: variant name -> single-sample output dict (occ (T, X, Y), traj, traj_prelim (T, 2)).
        variant: which variant to compare. sample: the dataset item (occ, traj, drivable).
        step: 1-based horizon step.
    Returns:
        (Figure, dict max_abs_occ_diff, traj_shift_m (at the last step), iou_reference, iou_variant).
    """
    ref, var = outputs[reference], outputs[variant]
    diff = viz.as_numpy(var["occ"][step - 1]) - viz.as_numpy(ref["occ"][step - 1])  # (X, Y)
    fig = viz.ablation_compare_figure(ref, var, reference, variant, diff, sample, grid, step, step_dt)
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


# ------------------------------------------------------------------------- world model, transport, refinement
def world_features(world, scene: dict, traj: torch.Tensor) -> dict:
    """The world model's intermediate maps for a plan: ``WorldModel.features``, with the inputs of
    :func:`world_under_plan`.

    U (eq:world_base), e^a (eq:action_embedding; None without action conditioning), gamma and beta
    (eq:affine_parameters), the FiLM scale and shift (eq:action_time_modulation), and the decoded
    features H^o, H^v (B*T, Cd, X, Y).

    Args:
        world: a WorldModel. scene: ``model.scene(batch)``. traj: (B, T, 2) metres.
    """
    return world.features(scene["F_w"], scene["F_h"], scene["Z"].mean(dim=1), traj, action_sequence(traj))


def occupancy_change(base: torch.Tensor, edited: torch.Tensor, threshold: float = OCC_THRESHOLD) -> dict:
    """How much an occupancy map (X, Y) moved.

    Total |dO| (cells), largest |dO|, occupied cells before and after.
    """
    diff = (edited - base).abs()
    return {"changed": float(diff.sum()), "max_change": float(diff.max()),
            "occupied_before": int((base >= threshold).sum()),
            "occupied_after": int((edited >= threshold).sum())}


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
    fig = viz.action_edit_figure(o0, o1, viz.as_numpy(o1 - o0), traj[0], edited[0], grid, gt, background,
                                f"planner's plan, {step * dt:g} s",
                                f"speed x{speed_scale:.2f}, lateral {lateral_offset:+.1f} m")
    stats = occupancy_change(o0, o1)
    stats["end"] = tuple(float(v) for v in edited[0, -1])
    return fig, stats


def action_world_explorer(model, scene: dict, traj: torch.Tensor, grid, step: int = 6, gt=None,
                          background=None, dt: float = 0.5):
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
        text = (f"speed x{speed_scale:.2f}, lateral {lateral_offset:+.1f} m, at {step * dt:g} s: total |dO| "
                f"= {s['changed']:.3f} cells, largest {s['max_change']:.4f}; occupied cells "
                f"{s['occupied_before']} -> {s['occupied_after']}")
        return fig, text

    return _live(controls, draw)


def deadzone_figure(flow_raw, motion_conf, grid, d0: float, d_max: float,
                    eps: float = 1e-6) -> tuple[Figure, dict]:
    """Raw flow, dead-zone and shrunk flow lengths of one horizon (eq:adaptive_deadzone, eq:flow_shrinkage).

    Args:
        flow_raw: (2, X, Y) V^r in metres. motion_conf: (X, Y) m in [0, 1]. d0, d_max: metres.
    Returns:
        (Figure, stats): kept (fraction of moving raw cells whose flow survives), mean_raw and
        mean_shrunk (mean lengths over the grid, metres).
    """
    raw, m = torch.as_tensor(flow_raw).float(), torch.as_tensor(motion_conf).float()
    dead = adaptive_deadzone(m, d0, d_max)  # (X, Y)
    shrunk = flow_shrinkage(raw, dead, eps)  # (2, X, Y)
    n_raw, n_s = raw.norm(dim=0), shrunk.norm(dim=0)  # (X, Y)
    fig = viz.deadzone_maps_figure(m, dead, n_raw, n_s, grid, d0 + d_max)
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
    return (torch.tensor([float(dx), float(dy)])[None, :, None, None]
            .expand(batch, 2, *grid.shape).contiguous())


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
    f = torch.as_tensor(field).float()
    out = warp_bev(f[None], constant_flow(grid, dx, dy), grid)[0]  # (X, Y)
    fig = viz.warp_compare_figure(f, out, constant_flow(grid, dx, dy)[0], f > 0.5, grid,
                        f"W(O_prev, V), V = ({dx:+.2f}, {dy:+.2f}) m", center, radius)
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
    h = horizon_fraction(T, refiner.s_ref.device, refiner.s_ref.dtype)  # (T,)
    return refiner.s_ref * h[:, None] ** refiner.cfg.gamma_r


@torch.no_grad()
def refinement_figure(model, scene: dict, plan: dict, grid, speed_scale: float = 1.0,
                      lateral_offset: float = 0.0, step: int = 6, dt: float = 0.5) -> tuple[Figure, dict]:
    """Refine an edited preliminary plan of one sample with the world it leads to (eq:trajectory_correction).

    The planning tokens q_{k*} stay those of the planner; the world tokens come from the world
    model run under the edited plan, so the correction is the refiner's answer to that world.

    Args:
        model: V2XWAM. scene: ``model.scene(batch)``. plan: ``model.planner(...)`` output (traj_prelim,
            q_selected). speed_scale, lateral_offset: the edit (:func:`edit_plan`). step: occupancy shown.
    Returns:
        (Figure, stats): max_correction (m, the largest component of Delta p), max_step (the 1-based
        step where it is), final (Delta p at the last step, metres).
    """
    prelim = edit_plan(plan["traj_prelim"], speed_scale, lateral_offset)  # (1, T, 2)
    world = world_under_plan(model, scene, prelim)
    ref = model.refiner(prelim, plan["q_selected"], world["world_tokens"])
    delta = ref["traj_delta"][0]  # (T, 2)
    fig = viz.refinement_correction_figure(prelim[0], ref["traj"][0], world["occ"][0, step - 1], delta,
                              refinement_bound(model.refiner, prelim.shape[1]), grid,
                              f"occupancy at {step * dt:g} s under the edited P(0)", dt)
    per_step = delta.abs().amax(-1)  # (T,)
    return fig, {"max_correction": float(per_step.max()), "max_step": int(per_step.argmax()) + 1,
                 "final": tuple(float(v) for v in delta[-1])}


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
    """Shares of plan, safe, occupancy and flow in the total loss.

    L = L_plan + L_safe + lambda_world (L_occ + lambda_flow L_flow).

    Args:
        parts: :func:`v2xwam_lite.losses.total_loss` parts (their groups do not depend on the two weights).
        world, flow: lambda_world and lambda_flow to evaluate.
    Returns:
        (Figure, stats): total and the share (fraction) of each group.
    """
    contrib = viz.loss_contributions(parts, world, flow)
    sums = {g: sum(contrib[k] for k in keys) for g, keys in viz.LOSS_GROUPS.items()}
    total = sum(sums.values())
    shares = {g: v / max(total, 1e-12) for g, v in sums.items()}
    fig = viz.loss_share_figure(sums, shares, total, f"lambda_world = {world:.2f}, lambda_flow = {flow:.2f}")
    return fig, {"total": total, **shares}


def loss_balance_explorer(parts: dict, world: float = 1.0, flow: float = 2.0):
    """Widget: the two joint weights lambda_world and lambda_flow against the balance of the loss."""
    controls = {"world": _float_slider("lambda_world", world, 0.0, 3.0, 0.05),
                "flow": _float_slider("lambda_flow", flow, 0.0, 4.0, 0.05)}

    def draw(world, flow):
        fig, s = loss_balance_figure(parts, world, flow)
        text = f"total {s['total']:.3f}: " + ", ".join(f"{g} {100 * s[g]:.1f} %" for g in viz.LOSS_GROUPS)
        return fig, text

    return _live(controls, draw)
