"""The demo workflow (``v2xwam-lite demo``) and the qualitative figure of a checkpoint (``evaluate``).

:func:`run_demo` evaluates the trained default and its ego-only twin on the val split (the V2X vs
ego-only table and the targets, each with a bootstrap interval over the samples), draws what the
message changes on one sample and how the predicted world answers an edited plan, then trains a
short run from scratch and plots its loss, all into one run folder, printing what it finds on the
way. :func:`save_checkpoint_figure` draws a Fig. 4-like figure of one sample per route command
``left``, ``follow`` and ``right`` for one checkpoint (``evaluate``; ``--no-figures`` skips it).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from .checkpoint import load_checkpoint
from .config import ModelConfig, TrainConfig
from .data import EmptySplitError
from .evaluate import evaluate_twins, model_from_checkpoint, qualitative_panels, split_loader
from .geometry import BEVGrid
from .qualitative import coupling_view, message_view
from .report import table_markdown
from .runtime import resolve_device
from .studies.ablate import DEFAULT_LR
from .train import train
from .viz import save_demo_figures, save_loss_curve, save_qualitative_figure

# The demo's short training run: 24 lite steps of batch 4 at the default's learning rate, no
# validation. On data_samples the whole demo (both evaluations, both figures, the run) took 29 s of
# wall time (41 s of CPU time) on a 2-core machine.
DEMO_STEPS = 24
DEMO_BATCH = 4
EGO_TWIN = "lite_default_ego_only.pt"  # the shipped default's ego-only twin (use_infra=False)


class TwinCheckpointError(ValueError):
    """The checkpoint given as the ego-only twin is not one (or the pair cannot be scored together)."""


def save_checkpoint_figure(ckpt, cfg: ModelConfig | None, data, split: str, out, cache_dir=None,
                           fallback_split: str | None = None, split_file=None) -> Path | None:
    """One sample per route command left, follow and right, its plans and occupancy: ``out/qualitative.png``.

    ``cfg``: the model config (None: the checkpoint's). ``fallback_split``: a split to take the turn
    directions missing from ``split`` from (none when it cannot be read). Returns the PNG's path, or
    None when neither split has a left, follow or right sample.
    """
    model, cfg = model_from_checkpoint(ckpt, cfg)
    dataset = split_loader(data, cfg, split, cache_dir=cache_dir, split_file=split_file).dataset
    try:
        fallback = None if not fallback_split else split_loader(
            data, cfg, fallback_split, cache_dir=cache_dir, split_file=split_file).dataset
    except (EmptySplitError, FileNotFoundError, KeyError, ValueError):
        fallback = None
    panels = qualitative_panels(model, dataset, fallback=fallback)
    return save_qualitative_figure(panels, BEVGrid(cfg.grid), Path(out) / "qualitative.png",
                                   step=cfg.report_steps[-1], dt=cfg.step_dt)


def run_demo(data, out, ckpt, ego_ckpt=None, *, model_cfg: ModelConfig | None = None, steps: int = DEMO_STEPS,
             batch_size: int = DEMO_BATCH, lr: float = DEFAULT_LR, seed: int = 0, device=None,
             progress: bool | None = None, split_file=None, log=print) -> dict:
    """Evaluate ``ckpt`` (and its ego-only twin ``ego_ckpt``), draw their figure, train a short run.

    1. Both checkpoints on the val split of ``data`` (:func:`~v2xwam_lite.evaluate.evaluate_twins`):
       ``eval_tables.md``, ``eval_ego_only_tables.md`` and ``targets_tables.md`` (and .json) in ``out``;
       the contrast and the targets tables are printed.
    2. ``qualitative.png``: what the message changes. One val sample, chosen by a fixed rule
       (:func:`~v2xwam_lite.qualitative.pick_message_sample`: the most roadside-only occupancy near the
       ego's true path), zoomed on the ego's path: predicted occupancy against the truth at 1, 2 and
       3 s for the default and its twin, and their difference, with computed captions (occupied IoU,
       L2, clearance). ``coupling.png``: the default's predicted occupancy under its plan and under
       the plan slowed to half speed, and the change (:func:`~v2xwam_lite.qualitative.coupling_view`).
    3. A short run from scratch (``model_cfg``, default lite; :meth:`TrainConfig.lite` with ``steps``,
       ``batch_size``, ``lr``, ``seed``, no validation) in ``out/short_run`` and its loss curve
       ``short_run_loss.png``; a short run already in ``out`` (an earlier demo's) is replaced, as
       the tables and figures are.

    Samples are cached in a temporary folder, removed at the end. Every line goes to ``log``.
    ``device``: for the evaluation and the run (default: CUDA when present). A twin that is not the
    ego-only twin of ``ckpt`` raises :class:`TwinCheckpointError`.

    Returns:
        {"evaluation": evaluate_twins' result, "figure": the figure's path or None, "short_run": the
        trainer's summary, "loss_curve": its path}.
    """
    out = Path(out)
    ckpts = [Path(ckpt)] + ([Path(ego_ckpt)] if ego_ckpt is not None else [])
    t0 = time.perf_counter()
    dev = resolve_device(device)
    with tempfile.TemporaryDirectory(prefix="v2xwam-demo-cache-") as cache:  # ~5 MB per sample, removed after
        # 1. the trained default and its ego-only twin on the val split
        try:
            res = evaluate_twins(ckpts[0], ckpts[1] if len(ckpts) > 1 else None, data, "val", device=dev,
                                 batch_size=batch_size, out_dir=out, cache_dir=cache, verbose=False,
                                 split_file=split_file)
        except ValueError as e:
            raise TwinCheckpointError(str(e)) from e
        names = [f"{c.name}, {load_checkpoint(c)['step']:,d} steps" for c in ckpts]
        log(f"The trained default ({names[0]})" + (f" and its ego-only twin ({names[1]})" if len(names) > 1
                                                   else "") + f" on the val split of {data}:\n")
        log(table_markdown(res["contrast"]))
        log(table_markdown(res["targets_table"]))
        # 2. what the message changes (the default beside its twin on one sample, zoomed on the ego's
        #    path) and the world-action coupling (the default's world under its plan and a slower one)
        models = {k: model_from_checkpoint(c, None, dev)[0] for k, c in zip(("v2x", "ego_only"), ckpts)}
        cfg = models["v2x"].cfg
        val = split_loader(data, cfg, "val", cache_dir=cache, split_file=split_file).dataset
        view = message_view(models, val, cfg)
        coupling = coupling_view(models["v2x"], view["sample"], cfg, window=view["window"],
                                 plan=view["outputs"]["v2x"]["traj_prelim"])
        figs = save_demo_figures(view, coupling, out / "qualitative.png", out / "coupling.png")
        log(f"figures: {', '.join(map(str, figs))}; {coupling['caption']}")
        fig = figs[0]
        t1 = time.perf_counter()
        log(f"evaluated in {t1 - t0:.0f} s\n")
        # 3. a short training run from scratch, to show the loop and its loss curve
        train_cfg = TrainConfig.lite().replace(batch_size=batch_size, max_steps=steps, log_every=1, seed=seed,
                                               lr=lr)
        summary = train(data, out / "short_run", model_cfg, train_cfg, device=device, val_split="",
                        progress=progress, cache_dir=cache, split_file=split_file, overwrite=True)
        rows = summary.pop("trainer").train_log.rows()
        curve = save_loss_curve(rows, out / "short_run_loss.png",
                                f"short run from scratch: training loss per step (batch of {batch_size})")
        first, last = (float(np.mean([r["loss"] for r in part])) for part in (rows[:5], rows[-5:]))
        log(f"short run: {summary['step']} steps of batch {batch_size} from scratch in "
            f"{time.perf_counter() - t1:.0f} s, training loss {first:.2f} over the first 5 steps, "
            f"{last:.2f} over the last 5 (plot: {curve}). It shows the training loop; the trained model is "
            "the one above.")
    tables = "eval_tables.md (default), " + ("eval_ego_only_tables.md, " if len(ckpts) > 1 else "")
    log(f"run folder: {out}\n  tables: {tables}targets_tables.md (and .json)\n"
        "  figures: qualitative.png, coupling.png, short_run_loss.png\n"
        f"  short run: short_run/ (last.pt, train_log.csv)\n  total time {time.perf_counter() - t0:.0f} s")
    return {"evaluation": res, "figure": fig, "short_run": summary, "loss_curve": curve}
