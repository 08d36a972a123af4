"""Figures of training: the joint objective's parts (Sec. 3.5.3, eq:total_loss) and the training curves.

Every leaf loss part's contribution to the total, each group's share, the logged values
against the optimizer step (with a running mean for the demo's short run), and the sizing
study at fixed compute.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

LOSS_GROUPS = {"plan": ("plan_best", "plan_top", "plan_mode", "plan_act", "reg_tail", "reg_prog",
                        "reg_smooth", "reg_div"),
               "safe": ("safe_col", "safe_road"), "occ": ("occ_final", "occ_direct", "occ_present"),
               "flow": ("flow_reg", "flow_motion", "flow_bg")}
LOSS_COLORS = {"plan": "tab:red", "safe": "tab:orange", "occ": "tab:blue", "flow": "tab:purple"}


def loss_contributions(parts: dict, world: float = 1.0, flow: float = 2.0) -> dict:
    """Each ``total_loss`` leaf part's contribution to the total: occupancy parts times lambda_world,
    flow parts times lambda_world lambda_flow (eq:world_loss, eq:total_loss); the values sum to the total."""
    factor = {"plan": 1.0, "safe": 1.0, "occ": world, "flow": world * flow}
    return {k: factor[g] * float(parts[k]) for g, keys in LOSS_GROUPS.items() for k in keys}


def loss_parts(ax, parts: dict, world: float = 1.0, flow: float = 2.0, log: bool = True):
    """Horizontal bars of every leaf loss part's contribution to the total, coloured by group.

    Args:
        parts: the parts dict of :func:`v2xwam_lite.losses.total_loss` (tensors or floats).
        world, flow: lambda_world and lambda_flow (LossWeights.world, LossWeights.flow).
        log: logarithmic axis (the parts span several orders of magnitude).
    """
    contrib = loss_contributions(parts, world, flow)
    names = list(contrib)[::-1]  # first part on top
    group = {k: g for g, keys in LOSS_GROUPS.items() for k in keys}
    values = [max(contrib[k], 1e-6) for k in names] if log else [contrib[k] for k in names]
    ax.barh(np.arange(len(names)), values, color=[LOSS_COLORS[group[k]] for k in names])
    ax.set_yticks(np.arange(len(names)))
    ax.set_yticklabels(names, fontsize=7)
    if log:
        ax.set_xscale("log")
    ax.set_xlabel("contribution to the total loss")
    return ax.figure


def loss_share_figure(sums: dict, shares: dict, total: float, title: str) -> Figure:
    """Each loss group's share of the total and its contribution, as two bar charts.

    Args:
        sums, shares: group (plan, safe, occ, flow) -> contribution and fraction of ``total``.
    """
    fig = Figure(figsize=(8.0, 3.2))
    ax = fig.subplots(1, 2)
    colors = [LOSS_COLORS[g] for g in sums]
    ax[0].bar(list(sums), [shares[g] for g in sums], color=colors)
    ax[0].set_ylabel("share of the total")
    ax[0].set_ylim(0, 1)
    ax[0].set_title(title, fontsize=9)
    ax[1].bar(list(sums), list(sums.values()), color=colors)
    ax[1].set_ylabel("contribution to the total")
    ax[1].set_title(f"total {total:.3f}", fontsize=9)
    fig.tight_layout()
    return fig


def training_curves(ax, rows, keys=("loss",), log: bool = False):
    """Logged training values against the optimizer step, one line per key.

    Args:
        rows: dicts with a ``step`` key (``Trainer.train_log.rows()``, the run's ``train_log.jsonl``).
        keys: logged names to draw (e.g. "loss", "plan", "world").
    """
    steps = [r["step"] for r in rows]
    for k in keys:
        ax.plot(steps, [r[k] for r in rows], "o-", ms=2.5, lw=1, label=k)
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("loss")
    if log:
        ax.set_yscale("log")
    ax.legend(fontsize=7)
    return ax.figure


def loss_curve_figure(rows, title: str = "", window: int = 5) -> Figure:
    """The training loss per optimizer step and its running mean over ``window`` steps, in a new Figure.

    Args:
        rows: dicts with ``step`` and ``loss`` keys (``Trainer.train_log.rows()``), at least one.
        title: the panel's title. window: steps per running mean (all of them when fewer are logged).
    """
    if not rows:
        raise ValueError("loss_curve_figure: rows is empty, there is no logged step to draw")
    if window < 1:
        raise ValueError(f"loss_curve_figure: window must be at least 1 step, got {window}")
    fig = Figure(figsize=(5.0, 3.2))
    ax = fig.subplots()
    training_curves(ax, rows, keys=("loss",))
    loss = np.array([r["loss"] for r in rows])
    k = min(window, len(loss))
    mean = np.convolve(loss, np.ones(k) / k, mode="valid")                # running mean of k steps
    ax.plot([r["step"] for r in rows][k - 1:], mean, "-", lw=2, color="k", label=f"mean of {k} steps")
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def save_loss_curve(rows, path, title: str = "", window: int = 5, dpi: int = 110):
    """:func:`loss_curve_figure` written as a PNG at ``path``; returns ``path``."""
    loss_curve_figure(rows, title, window).savefig(path, dpi=dpi)
    return path


def sizing_figure(runs: list[dict]):
    """A new Figure of a sizing study at fixed compute (``benchmarks/sizing.py`` results).

    Left: the joint validation criterion against training hours (step x calibrated step time),
    one line per run, colour by width, line style by seed. Middle and right: L2 and IoU at the
    last validation against the width, one dot per seed.
    """
    fig = Figure(figsize=(13, 3.8))
    axes = fig.subplots(1, 3)
    widths = sorted({r["width"] for r in runs})
    colors = {w: f"C{i}" for i, w in enumerate(widths)}
    seeds = sorted({r["seed"] for r in runs})
    for r in runs:
        hours = [v["step"] * r["step_s"] / 3600 for v in r["val"]]
        style = ("-", "--", ":")[seeds.index(r["seed"]) % 3]
        axes[0].plot(hours, [v["criterion"] for v in r["val"]], "o", ls=style,
                     color=colors[r["width"]], ms=3, label=f"x{r['width']} seed {r['seed']}")
        for ax, key in ((axes[1], "l2_avg"), (axes[2], "iou_avg")):
            ax.plot(widths.index(r["width"]), r["val"][-1][key], "o", color=colors[r["width"]])
    axes[0].set_xlabel("training time (h, fixed budget)")
    axes[0].set_ylabel("joint criterion (lower is better)")
    axes[0].legend(fontsize=7)
    for ax, name in ((axes[1], "val L2 avg (m)"), (axes[2], "val IoU avg (%)")):
        ax.set_xticks(range(len(widths)))
        ax.set_xticklabels([f"x{w}" for w in widths])
        ax.set_xlabel("width of the narrow parts")
        ax.set_ylabel(name)
    fig.suptitle("Sizing at fixed compute (synthetic benchmark, not the paper's data)", fontsize=10)
    fig.tight_layout()
    return fig
