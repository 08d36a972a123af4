"""Figures of the experiments: the qualitative panels of Fig. 4 (Sec. 4.5.1) and the ablations (Sec. 4.4).

One sample's drivable area, predicted and true occupancy and planned against true path, in
rows of one model each; an ablation variant beside the full model on one sample; and each
variant's change from the full model with its interval and seed margin, beside the paper's.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ..contract import COMMANDS
from .base import _line, bev_image
from .planning import trajectories
from .world import occupancy_panel

# ------------------------------------------------------------- qualitative panels (Fig. 4, Sec. 4.5.1)
COMMAND_NAMES = dict(enumerate(COMMANDS))  # route command value -> the contract's name


def plot_plan_and_occupancy(ax, sample: dict, outputs: dict, grid, step: int = 6, dt: float = 0.5):
    """BEV of one sample: drivable area, predicted and true occupancy at ``step``, planned vs true path.

    Forward (+x) points up and +y (left) to the left, as a driver sees it.

    Args:
        ax: a matplotlib Axes.
        sample: one sample of the batch contract (no batch dim): drivable (1, X, Y), occ (T, X, Y),
            traj (T, 2), traj_valid (T,), command ().
        outputs: the model outputs of that sample (no batch dim): occ (T, X, Y), traj (T, 2).
        grid: the BEVGrid.
        step: 1-based horizon step to show (default 6: 3 s at dt = 0.5 s). dt: seconds per step.
    """
    ext = (grid.y_min, grid.y_max, grid.x_min, grid.x_max)
    show = dict(origin="lower", extent=ext, aspect="equal", interpolation="nearest")
    ax.imshow(sample["drivable"][0].cpu().numpy(), cmap="Greys", vmin=0, vmax=3, **show)
    occ = outputs["occ"][step - 1].detach().float().cpu().numpy()  # (X, Y) probabilities
    ax.imshow(occ, cmap="Reds", alpha=0.8 * occ.clip(0, 1), vmin=0, vmax=1, **show)  # faint where unlikely
    gt_occ = sample["occ"][step - 1].cpu().numpy()
    if gt_occ.max() > 0.5:  # true occupancy as an outline
        cx, cy = grid.cell_centers_np()
        ax.contour(cy, cx, gt_occ, levels=[0.5], colors="tab:blue", linewidths=0.8)
    valid = sample["traj_valid"].bool().cpu().numpy()
    gt, plan = sample["traj"].cpu().numpy()[valid], outputs["traj"].detach().float().cpu().numpy()
    ax.plot(gt[:, 1], gt[:, 0], "o-", color="tab:green", ms=3, label="ground truth")
    ax.plot(plan[:, 1], plan[:, 0], "o-", color="tab:red", ms=3, label="planned")
    ax.plot([0], [0], "ks", ms=5)
    ax.set_xlim(grid.y_max, grid.y_min)  # +y (left) on the left
    ax.set_ylim(grid.x_min, grid.x_max)
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    command = COMMAND_NAMES.get(int(sample["command"]), "?")
    ax.set_title(f"{command}: occupancy at {step * dt:g} s", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    return ax.figure


def qualitative_figure(rows, grid, step: int = 6, dt: float = 0.5) -> Figure:
    """Rows of :func:`plot_plan_and_occupancy` panels, one row per model, like the paper's Fig. 4.

    Args:
        rows: [(label, panels)]: ``panels`` as :func:`v2xwam_lite.evaluate.qualitative_panels`
            returns them, ``label`` (e.g. the model's name) heads each panel of its row ("" for none).
        grid: the BEVGrid. step, dt: as in :func:`plot_plan_and_occupancy`.
    """
    ncols = max(len(p) for _, p in rows)
    fig = Figure(figsize=(4.2 * ncols, 5.0 * len(rows)))  # no pyplot state: nothing is shown or kept open
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    for ax_row, (label, panels) in zip(axes, rows):
        for ax, (sample, outputs, note) in zip(ax_row, panels):
            plot_plan_and_occupancy(ax, sample, outputs, grid, step=step, dt=dt)
            ax.set_title((f"{label}\n" if label else "") + ax.get_title() + note, fontsize=9)
        for ax in ax_row[len(panels):]:
            ax.set_visible(False)
    fig.tight_layout()
    return fig


def save_qualitative_figure(panels, grid, path, step: int = 6, dt: float = 0.5, rows=None):
    """:func:`qualitative_figure` of one row of panels (or of ``rows``), written as a PNG.

    Args:
        panels: [(sample, outputs, note)] of :func:`v2xwam_lite.evaluate.qualitative_panels`; the
            note is appended to the panel's title.
        grid: the BEVGrid. step, dt: as in :func:`plot_plan_and_occupancy`.
        path: PNG file to write.
        rows: instead of ``panels``, [(label, panels)] drawn one row each.
    Returns:
        ``path``, or None (nothing written) when there is no panel.
    """
    rows = rows if rows is not None else [("", panels)]
    rows = [(label, p) for label, p in rows if p]
    if not rows:
        return None
    qualitative_figure(rows, grid, step=step, dt=dt).savefig(path, dpi=110)
    return path


# --------------------------------------------------------------------------- ablations (Sec. 4.4)
def ablation_compare_figure(ref: dict, var: dict, reference: str, variant: str, diff, sample: dict, grid,
                            step: int, step_dt: float = 0.5) -> Figure:
    """Occupancy at ``step`` of a reference and a variant, their difference ``diff`` (X, Y), and the plans.

    Args:
        ref, var: single-sample outputs (occ (T, X, Y), traj, traj_prelim (T, 2)). sample: the dataset item.
    """
    fig = Figure(figsize=(14.0, 4.0))
    ax = fig.subplots(1, 4)
    for a, name, out in ((ax[0], reference, ref), (ax[1], variant, var)):
        occupancy_panel(a, out["occ"][step - 1], grid, gt=sample["occ"][step - 1],
                        background=sample["drivable"][0], title=f"{name}: occupancy at {step * step_dt:g} s")
    lim = max(float(np.abs(diff).max()), 1e-6)
    bev_image(ax[2], diff, grid, cmap="RdBu_r", vmin=-lim, vmax=lim, colorbar=True,
              title=f"{variant} minus {reference}")
    trajectories(ax[3], gt=sample["traj"], prelim=ref["traj_prelim"], refined=ref["traj"], legend=False,
                 title=f"plans: {reference} (red), {variant} (purple)")
    _line(ax[3], var["traj"], "v-", "tab:purple", f"{variant} refined", lw=1.2)
    ax[3].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def ablation_changes_figure(verdicts: dict, paper_changes: dict, labels: dict, higher_is_better: dict,
                            title: str = "") -> Figure:
    """Each variant's change from the full model with its 95 % interval and seed margin, beside the paper's.

    One panel per metric, one row per variant, oriented so that right is worse than the full model
    (a higher-is-better metric is negated). Ours: a dot at the seed-mean change (filled where the
    paper's direction holds), a thick bar over the paired bootstrap interval, a pale band over
    ± the seed margin around zero. The paper's change: a grey diamond.

    Args:
        verdicts: ``ablate.directions`` ({variant: {metric: {"change", "interval", "margin", "holds"}}}).
        paper_changes: {variant: {metric: the paper's change, variant - full}}.
        labels: {metric: axis label}, in panel order. higher_is_better: {metric: bool}.
    """
    variants = list(verdicts)
    fig = Figure(figsize=(3.6 * len(labels) + 1.8, 0.5 * len(variants) + 1.6))
    axes = np.atleast_1d(fig.subplots(1, len(labels), sharey=True))
    y = np.arange(len(variants))
    for ax, (metric, label) in zip(axes, labels.items()):
        sign = -1.0 if higher_is_better[metric] else 1.0
        for i, v in enumerate(variants):
            d = verdicts[v][metric]
            ax.fill_betweenx([i - 0.3, i + 0.3], -d["margin"], d["margin"], color="0.88", lw=0)
            if d["interval"] is not None:
                lo, hi = sorted(sign * np.asarray(d["interval"], dtype=float))
                ax.plot([lo, hi], [i, i], color="tab:blue", lw=3, solid_capstyle="butt")
            face = "tab:blue" if d["holds"] else "white"
            ax.plot(sign * d["change"], i, "o", color="tab:blue", mfc=face, ms=6)
            ax.plot(sign * paper_changes[v][metric], i + 0.3, "D", color="0.45", ms=4)
        ax.axvline(0.0, color="k", lw=0.8)
        ax.set_xlabel(f"{label}: worse than full →")
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y, variants)
    axes[0].invert_yaxis()
    axes[0].plot([], [], "o", color="tab:blue", label="ours: direction holds")
    axes[0].plot([], [], "o", color="tab:blue", mfc="white", label="ours: does not hold")
    axes[0].plot([], [], color="tab:blue", lw=3, label="95 % paired bootstrap interval")
    axes[0].fill_between([], [], [], color="0.88", label="± seed margin")
    axes[0].plot([], [], "D", color="0.45", ms=4, label="paper (real data)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig
