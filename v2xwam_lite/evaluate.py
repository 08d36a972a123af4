"""Evaluation loop and report tables shaped like the paper's Tables 2 and 3 (Sec. 4.1.3).

``evaluate_model`` scores a model, and the training-free baselines of
:mod:`v2xwam_lite.baselines`, with one metric implementation (:mod:`v2xwam_lite.metrics`):

* Table 2 (planning): L2 error (m) and collision rate (%) at 1, 2, 3 s and their average,
  transmission cost (B/s);
* Table 3 (world): occupied IoU (%) and dynamic-flow EPE (m) at 1, 2, 3 s and their average.

Every table carries two row groups: our rows, measured on the data the caller passes
(the synthetic benchmark unless pointed at real V2X-Seq-SPD), and the numbers the paper's
authors report on real V2X-Seq-SPD, which are never measured here. With ``univ2x=True`` (the
``evaluate`` command) a third group between them scores the same methods under the UniV2X
evaluation code; :class:`~v2xwam_lite.metrics.UniV2XMetricAccumulator` lists how it differs.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader

from .baselines import (
    constant_velocity_plan,
    dense_fusion_bytes_per_s,
    extrapolate_present_occupancy,
    hold_present_occupancy,
)
from .checkpoint import configs_from_checkpoint, load_checkpoint, load_model_state
from .config import OCC_THRESHOLD, ModelConfig
from .contract import COMMANDS
from .data import EmptySplitError, SPDDataset, collate
from .metrics import MetricAccumulator, UniV2XMetricAccumulator
from .model.wam import V2XWAM
from .report import json_safe as json_safe  # importable from here as before
from .report import table_markdown, write_report_files
from .runtime import move_batch, resolve_device
from .studies.diagnostics import DiagnosticsAccumulator, diagnostics_tables, perception_by_actor
from .studies.diagnostics import target_checks as target_checks  # importable from here as before
from .studies.diagnostics import targets_table as targets_table
from .target_stats import TargetSamples, interval_targets_table, target_intervals

HORIZONS = ("1s", "2s", "3s", "Avg")
FIGURE_COMMANDS = tuple(COMMANDS.index(c) for c in ("left", "follow", "right"))  # figure panels, in order
PAPER_GROUP = "Reported by the paper's authors on real V2X-Seq-SPD; not measured here"
PAPER_PLANNING = {"method": "V2X-WAM (paper, Table 2)", "l2": [0.53, 0.92, 1.45, 0.97],
                  "collision": [0.00, 0.00, 0.04, 0.01], "bytes_per_s": 98400.0}
PAPER_WORLD = {"method": "V2X-WAM (paper, Table 3)", "iou": [27.90, 21.69, 19.63, 23.07],
               "epe": [1.01, 1.09, 1.16, 1.08]}
# the UniV2X protocol (metrics.UniV2XMetricAccumulator) in the titles, and in more detail in its group names
UNIV2X_PLANNING = "per-step L2, 0.5 m axis-aligned raster collisions"
UNIV2X_PLANNING_DETAIL = f"UniV2X protocol: {UNIV2X_PLANNING}, cyclists as obstacles, track gaps interpolated"
UNIV2X_WORLD = "IoU on their 0.5 m raster over [-50, 50] m"
UNIV2X_WORLD_DETAIL = (f"UniV2X protocol: {UNIV2X_WORLD} of vehicles and cyclists, track gaps interpolated, "
                       "Avg pooled over the horizons; no flow EPE")


# --------------------------------------------------------------------------- metrics
def _new_accumulator(cfg: ModelConfig):
    return MetricAccumulator(cfg.report_steps, cfg.step_dt, threshold=OCC_THRESHOLD, hz=cfg.comm_hz)


def _new_univ2x_accumulator(cfg: ModelConfig):
    return UniV2XMetricAccumulator(cfg.report_steps, cfg.step_dt, threshold=OCC_THRESHOLD, hz=cfg.comm_hz,
                                   grid=cfg.grid)


@torch.no_grad()
def evaluate_model(model: nn.Module | None, loader: DataLoader, cfg: ModelConfig, *, device=None,
                   baselines: bool = True, dense_model: nn.Module | None = None,
                   max_batches: int | None = None, label: str = "V2X-WAM-lite (ours, EMA)",
                   data_label: str = "synthetic benchmark", univ2x: bool = False,
                   diagnostics: bool = False, per_sample: bool = False) -> dict:
    """Score ``model`` (and the baselines) over ``loader`` and build the report tables.

    Args:
        model: a V2XWAM in its evaluation weights, or None (baselines only).
        loader: DataLoader of collated batches.
        cfg: the model config (grid, horizons, message size).
        baselines: also score the constant-velocity planner and both occupancy baselines.
        dense_model: optional trained ``ModelConfig(dense_fusion=True)`` model.
        max_batches: stop after this many batches.
        label: row name of ``model``; data_label: what the data is, written in the titles.
        univ2x: also score every method under the UniV2X evaluation code (a second measured
            row group in both tables; the batches must carry ``agents_univ2x``).
        diagnostics: also gather :class:`~v2xwam_lite.studies.diagnostics.DiagnosticsAccumulator`'s
            diagnostics of ``model`` (needs a model); the tables are unchanged.
        per_sample: also keep each sample's share of the targets' sums (needs a model), for the
            targets' bootstrap intervals (:func:`~v2xwam_lite.target_stats.target_intervals`).
    Returns:
        {"metrics": {name: metric dict}, "planning": table, "world": table, "samples": int}
        where a metric dict is :meth:`MetricAccumulator.compute`'s flat table (l2_1s .. l2_avg
        in m, collision_* in %, iou_* in %, epe_* in m, bytes_per_s) and a table is a dict
        (see :func:`planning_table`). Method names: model, dense, cv, hold, extrapolate. With
        ``univ2x``, metrics["univ2x"] holds {name: :meth:`UniV2XMetricAccumulator.compute`}. With
        ``diagnostics``, result["diagnostics"] holds :meth:`DiagnosticsAccumulator.compute`'s dict. With
        ``per_sample``, result["per_sample"] holds the :class:`~v2xwam_lite.target_stats.TargetSamples`.
    """
    if diagnostics and model is None:
        raise ValueError("evaluate_model: diagnostics=True needs a model (got model=None)")
    if per_sample and model is None:
        raise ValueError("evaluate_model: per_sample=True needs a model (got model=None)")
    device = _device_of(model, device)
    scored = _score_loader(model, dense_model, loader, cfg, device, baselines, max_batches, univ2x,
                           diagnostics, per_sample)
    metrics = {name: acc.compute() for name, acc in scored["acc"].items()}
    if "dense" not in metrics:
        metrics["dense_bytes_only"] = {"bytes_per_s": dense_fusion_bytes_per_s(cfg)}
    if univ2x:
        metrics["univ2x"] = {name: acc.compute() for name, acc in scored["univ2x"].items()}
    names = {"model": label}
    titles = _titles(data_label, scored["samples"], univ2x)
    result = {"metrics": metrics, "samples": scored["samples"],
              "planning": planning_table(metrics, names, titles["planning"]),
              "world": world_table(metrics, names, titles["world"])}
    if diagnostics:
        result["diagnostics"] = scored["diagnostics"].compute()
    if per_sample:
        result["per_sample"] = scored["per_sample"]
    return result


def validation_metrics(model: nn.Module, loader: DataLoader, cfg: ModelConfig, device=None,
                       baselines: bool = True) -> dict:
    """{"model": m, "cv": m, "extrapolate": m} metric dicts, for the trainer's joint criterion."""
    out = evaluate_model(model, loader, cfg, device=device, baselines=baselines)["metrics"]
    return {"model": out["model"], "cv": out.get("cv"), "extrapolate": out.get("extrapolate")}


def joint_criterion(model_metrics: dict, cv_metrics: dict, extrap_metrics: dict, eps: float = 1e-6) -> float:
    """Joint validation criterion for model selection (lower is better).

    ``C = L2_avg / L2_avg(constant velocity) + (1 - IoU_avg) / (1 - IoU_avg(velocity extrapolation))``

    The paper says only that the criterion "accounts for both planning and future-world
    prediction quality". Each term is the model's error divided by the same error of a
    training-free baseline on the same split, so the sum is scale-free (metres and IoU
    fractions never meet) and both tasks weigh equally: each term is 1 at baseline parity
    and 0 for a perfect model. IoU enters as its complement, an error. Metrics are flat
    tables of :class:`v2xwam_lite.metrics.MetricAccumulator` (``l2_avg`` in m, ``iou_avg``
    in %). A term that is undefined (nan: e.g. no occupied cell in the split) is left out;
    with both undefined the result is +inf.
    """
    plan = model_metrics["l2_avg"] / max(cv_metrics["l2_avg"], eps)
    world = (1.0 - model_metrics["iou_avg"] / 100.0) / max(1.0 - extrap_metrics["iou_avg"] / 100.0, eps)
    terms = [t for t in (plan, world) if not math.isnan(t)]
    return float(sum(terms)) if terms else math.inf


def _device_of(model, device):
    if device is not None:
        return torch.device(device)
    if model is not None:
        p = next(model.parameters(), None)
        if p is not None:
            return p.device
    return torch.device("cpu")


def _score_loader(model, dense_model, loader, cfg, device, baselines, max_batches, univ2x=False,
                  diagnostics=False, per_sample=False) -> dict:
    """Run every scored method over the loader, feeding one accumulator per method (and protocol)."""
    names = ([] if model is None else ["model"]) + (["dense"] if dense_model is not None else [])
    names += ["cv", "hold", "extrapolate"] if baselines else []
    acc = {n: _new_accumulator(cfg) for n in names}
    acc_univ2x = {n: _new_univ2x_accumulator(cfg) for n in names} if univ2x else {}
    diag = DiagnosticsAccumulator(cfg, threshold=OCC_THRESHOLD) if diagnostics else None
    per = TargetSamples(cfg, threshold=OCC_THRESHOLD) if per_sample else None
    for m in (model, dense_model):
        if m is not None:
            m.eval()
    samples = 0
    for i, batch in enumerate(loader):
        if max_batches is not None and i >= max_batches:
            break
        batch = move_batch(batch, device)
        outputs = dict(_method_outputs(model, dense_model, batch, cfg, baselines))
        for name, out in outputs.items():
            acc[name].update(out, batch)
            if univ2x:
                acc_univ2x[name].update(out, batch)
        if diag is not None:
            diag.update(model, batch, outputs)
        if per is not None:
            per.update(batch, outputs)
        samples += batch["traj"].shape[0]
    return {"acc": acc, "univ2x": acc_univ2x, "samples": samples, "diagnostics": diag, "per_sample": per}


def _method_outputs(model, dense_model, batch, cfg, baselines):
    """(name, outputs) of every scored method on one batch."""
    if model is not None:
        yield "model", model(batch)
    if dense_model is not None:
        yield "dense", dense_model(batch)
    if baselines:
        cv = constant_velocity_plan(batch, cfg)
        hold = hold_present_occupancy(batch, cfg)
        # Each baseline row reads only its own columns; the other keys are filled so that one
        # MetricAccumulator scores every method.
        yield "cv", {**cv, **hold, "message_bytes": 0}
        yield "hold", {**cv, **hold, "message_bytes": 0}
        yield "extrapolate", {**cv, **extrapolate_present_occupancy(batch, cfg), "message_bytes": 0}


def _titles(data_label: str, samples: int, univ2x: bool = False) -> dict:
    where = f"our rows measured on the {data_label} ({samples} samples)"
    plan, world = (f", by our protocol and by the UniV2X protocol ({p})" if univ2x else ""
                   for p in (UNIV2X_PLANNING, UNIV2X_WORLD))
    return {"planning": f"Table 2 -- End-to-end planning and transmission cost; {where}{plan}",
            "world": f"Table 3 -- Future-world prediction; {where}{world}"}


# --------------------------------------------------------------------------- tables
def _four(m: dict, prefix: str) -> list:
    """[1s, 2s, 3s, avg] values of one metric from a flat metric table."""
    return [float(m[f"{prefix}_{h.lower()}"]) for h in HORIZONS]


def planning_table(metrics: dict, names: dict, title: str) -> dict:
    """Table 2: L2 (m) and collision (%) at 1/2/3 s + Avg, transmission cost (B/s).

    ``metrics["univ2x"]`` (when present) adds the same rows under the UniV2X protocol as a second
    measured group, before the paper's group.

    Returns:
        {"title", "columns", "groups": [{"name", "rows": [{"method", "values"}]}]}; a value
        is a float or None (not applicable).
    """
    cols = ["Method"] + [f"L2 {h} (m)" for h in HORIZONS] + [f"Col. {h} (%)" for h in HORIZONS] + [
        "Trans. cost (B/s)"]
    groups = [{"name": _measured_group(title), "rows": _planning_rows(metrics, names)}]
    if "univ2x" in metrics:
        groups.append({"name": f"{_measured_group(title)}, {UNIV2X_PLANNING_DETAIL}",
                       "rows": _planning_rows(metrics["univ2x"], names)})
    p = PAPER_PLANNING
    paper = [{"method": p["method"], "values": p["l2"] + p["collision"] + [p["bytes_per_s"]]}]
    return {"title": title, "columns": cols, "groups": groups + [{"name": PAPER_GROUP, "rows": paper}]}


def _planning_rows(metrics: dict, names: dict) -> list:
    """Measured rows of Table 2 from {method: flat metric table}."""
    rows = []
    for key, label in _measured_rows(metrics, names, world=False):
        m = metrics[key]
        if "l2_avg" not in m:  # byte cost only
            rows.append({"method": label, "values": [None] * 8 + [m["bytes_per_s"]]})
            continue
        cost = m["bytes_per_s"] if key in ("model", "dense") else None
        rows.append({"method": label, "values": _four(m, "l2") + _four(m, "collision") + [cost]})
    return rows


def world_table(metrics: dict, names: dict, title: str) -> dict:
    """Table 3: occupied IoU (%) and dynamic-flow EPE (m) at 1/2/3 s + Avg.

    ``metrics["univ2x"]`` (when present) adds the same rows under the UniV2X protocol as a second
    measured group, before the paper's group (no EPE: their evaluation has none).
    """
    cols = ["Method"] + [f"IoU {h} (%)" for h in HORIZONS] + [f"EPE {h} (m)" for h in HORIZONS]
    groups = [{"name": _measured_group(title), "rows": _world_rows(metrics, names)}]
    if "univ2x" in metrics:
        groups.append({"name": f"{_measured_group(title)}, {UNIV2X_WORLD_DETAIL}",
                       "rows": _world_rows(metrics["univ2x"], names)})
    p = PAPER_WORLD
    paper = [{"method": p["method"], "values": p["iou"] + p["epe"]}]
    return {"title": title, "columns": cols, "groups": groups + [{"name": PAPER_GROUP, "rows": paper}]}


def _world_rows(metrics: dict, names: dict) -> list:
    """Measured rows of Table 3 from {method: flat metric table}; EPE None where not measured."""
    return [{"method": label, "values": _four(metrics[k], "iou")
             + (_four(metrics[k], "epe") if "epe_avg" in metrics[k] else [None] * len(HORIZONS))}
            for k, label in _measured_rows(metrics, names, world=True)]


ROW_LABELS = {"dense": "Dense float32 fusion (trained, no INT8)",
              "dense_bytes_only": "Dense float32 fusion (byte cost only; not trained here)",
              "cv": "Constant velocity (eq:cv_prior, rho = 1)",
              "hold": "Present occupancy held",
              "extrapolate": "Present actors extrapolated by velocity"}


def _measured_rows(metrics: dict, names: dict, world: bool):
    """(metric key, row label) of the measured rows, in table order."""
    order = ["model", "dense", "dense_bytes_only"] + (["hold", "extrapolate"] if world else ["cv"])
    for key in order:
        if key not in metrics or (world and key == "dense_bytes_only"):
            continue
        yield key, names.get(key, ROW_LABELS.get(key, key))


def _measured_group(title: str) -> str:
    return "Measured here, on the synthetic benchmark" if "synthetic" in title else "Measured here"


def diagnostics_markdown(diag: dict) -> str:
    """The "Diagnostics" section: a heading and :func:`~.studies.diagnostics.diagnostics_tables`."""
    return "## Diagnostics\n\n" + "\n".join(table_markdown(t) for t in diagnostics_tables(diag))


def write_report(result: dict, out_dir, stem: str = "eval") -> dict:
    """Write ``{stem}_tables.json`` and ``{stem}_tables.md`` in ``out_dir``; returns their paths.

    A result with "diagnostics" adds them to the JSON and a "Diagnostics" section to the Markdown.
    """
    keys = ("planning", "world", "metrics", "samples", "diagnostics")
    payload = {k: result[k] for k in keys if k in result}
    text = table_markdown(result["planning"]) + "\n" + table_markdown(result["world"])
    if "diagnostics" in result:
        text += "\n" + diagnostics_markdown(result["diagnostics"])
    return write_report_files(out_dir, f"{stem}_tables", payload, text)


def print_report(result: dict) -> None:
    """Print Tables 2 and 3, then the "Diagnostics" section when the result has one."""
    print(table_markdown(result["planning"]))
    print(table_markdown(result["world"]))
    if "diagnostics" in result:
        print(diagnostics_markdown(result["diagnostics"]))


# --------------------------------------------------------------------------- checkpoints
def model_from_checkpoint(ckpt, cfg: ModelConfig | None = None, device=None, weights: str = "ema"):
    """Build the model a checkpoint was trained with and load its weights (EMA by default).

    Args:
        ckpt: path of a Trainer checkpoint (``best.pt``/``last.pt``) or its loaded dict.
        cfg: the config to build instead of the stored one; any tensor that does not fit
            raises :class:`~v2xwam_lite.checkpoint.CheckpointMismatchError` listing them.
        weights: "ema" (what evaluation uses) or "model" (the raw training weights).
    Returns:
        (model in eval mode, its ModelConfig).
    """
    name = str(ckpt) if not isinstance(ckpt, dict) else "checkpoint"
    ck = ckpt if isinstance(ckpt, dict) else load_checkpoint(ckpt)
    cfg = cfg or configs_from_checkpoint(ck)[0]
    model = V2XWAM(cfg)
    state = ck["ema"]["shadow"] if weights == "ema" else ck["model"]
    load_model_state(model, state, source=name)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    return model.to(dev).eval(), cfg


def evaluate_checkpoint(ckpt, data_root, split: str = "val", *, cfg: ModelConfig | None = None,
                        dense_ckpt=None, device=None, batch_size: int = 8, num_workers: int = 0,
                        max_batches: int | None = None, out_dir=None, cache_dir=None,
                        data_label: str | None = None, verbose: bool = True, split_file=None,
                        strict: bool = False, diagnostics: bool = True, by_actor: bool = False) -> dict:
    """Evaluate a checkpoint's EMA weights on an SPD-layout folder and report Tables 2 and 3.

    Args:
        ckpt: checkpoint path. data_root: any SPD-layout folder. split: its split name.
        cfg: build this config instead of the stored one (mismatches raise, listing tensors).
        dense_ckpt: optional checkpoint of a ``dense_fusion=True`` model for the dense row.
        out_dir: where to write ``eval_tables.json`` / ``.md`` (None: nothing written).
        data_label: what the data is, for the titles (default "synthetic benchmark (<folder>, <split>)").
        split_file, strict: how the folder is read (see :func:`split_loader`).
        diagnostics: also report :mod:`v2xwam_lite.studies.diagnostics` (printed, and written in the files).
        by_actor: with ``diagnostics``, add the present-frame perception per actor by LiDAR returns
            and by distance (:func:`~v2xwam_lite.studies.diagnostics.perception_by_actor`: a second pass
            that reads the raw clouds).
    Returns:
        the :func:`evaluate_model` result, plus "files" when written.
    """
    dev = resolve_device(device)
    model, cfg = model_from_checkpoint(ckpt, cfg, dev)
    dense = model_from_checkpoint(dense_ckpt, None, dev)[0] if dense_ckpt is not None else None
    loader = split_loader(data_root, cfg, split, batch_size, num_workers, cache_dir, split_file, strict)
    label = data_label or f"synthetic benchmark ({Path(data_root).name}, split {split!r})"
    result = evaluate_model(model, loader, cfg, device=dev, dense_model=dense, max_batches=max_batches,
                            data_label=label, label=f"V2X-WAM, {preset_name(cfg)} preset (ours, EMA)",
                            univ2x=True, diagnostics=diagnostics)
    if diagnostics and by_actor:
        result["diagnostics"]["perception_by_actor"] = perception_by_actor(model, loader, device=dev,
                                                                           max_batches=max_batches)
    if verbose:
        print_report(result)
    if out_dir is not None:
        result["files"] = write_report(result, out_dir)
    return result


def evaluate_twins(ckpt, ego_ckpt, data_root, split: str = "val", *, device=None, batch_size: int = 8,
                   max_batches: int | None = None, out_dir=None, cache_dir=None,
                   data_label: str | None = None, verbose: bool = True, split_file=None,
                   strict: bool = False) -> dict:
    """Evaluate a checkpoint and its ego-only twin (``use_infra=False``) on one split, and the targets.

    Both are scored on the same samples, with diagnostics, as :func:`evaluate_checkpoint` does.
    ``ego_ckpt=None`` scores the default alone (its targets then leave out the message's).
    Returns {"v2x": result, "ego_only": result or None, "contrast": table, "targets": [check],
    "targets_table": table} (see :func:`~v2xwam_lite.studies.diagnostics.target_checks`), plus "files" when
    ``out_dir`` is given: ``eval_tables.*`` (the default), ``eval_ego_only_tables.*`` and
    ``targets_tables.*`` (the contrast and the targets).
    """
    dev = resolve_device(device)
    model, cfg = model_from_checkpoint(ckpt, None, dev)
    models = [("v2x", model, cfg, "V2X-WAM")]
    if ego_ckpt is not None:
        ego, ego_cfg = model_from_checkpoint(ego_ckpt, None, dev)
        if ego_cfg.use_infra:
            raise ValueError(f"{ego_ckpt}: not an ego-only model (its config has use_infra=True)")
        same = dataclasses.replace(ego_cfg, use_infra=True)
        if same != cfg:
            diff = [f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(same, f.name)]
            raise ValueError(f"{ego_ckpt} is not the ego-only twin of {ckpt}: their configs also differ in "
                             f"{', '.join(diff)}")
        models.append(("ego_only", ego, ego_cfg, "V2X-WAM ego-only twin"))
    loader = split_loader(data_root, cfg, split, batch_size, 0, cache_dir, split_file, strict)
    label = data_label or f"synthetic benchmark ({Path(data_root).name}, split {split!r})"
    runs = {"ego_only": None}
    for key, m, c, name in models:
        runs[key] = evaluate_model(m, loader, c, device=dev, max_batches=max_batches, data_label=label,
                                   label=f"{name}, {preset_name(c)} preset (ours, EMA)", univ2x=True,
                                   diagnostics=True, per_sample=True)
    ego_run = runs["ego_only"]
    intervals = target_intervals(runs["v2x"], runs["v2x"].pop("per_sample"), ego_run,
                                 None if ego_run is None else ego_run.pop("per_sample"))
    checks = intervals["checks"]
    n = runs["v2x"]["samples"]
    out = {**runs, "contrast": contrast_table(runs["v2x"], runs["ego_only"], f"{label}, {n} samples"),
           "targets": checks, "targets_table": interval_targets_table(intervals, label)}
    if verbose:
        print_report(runs["v2x"])
        print(table_markdown(out["contrast"]))
        print(table_markdown(out["targets_table"]))
    if out_dir is not None:
        files = {"v2x": write_report(runs["v2x"], out_dir)}
        if runs["ego_only"] is not None:
            files["ego_only"] = write_report(runs["ego_only"], out_dir, "eval_ego_only")
        files["targets"] = write_report_files(out_dir, "targets_tables",
                                              {"contrast": out["contrast"], "targets": checks},
                                              table_markdown(out["contrast"]) + "\n"
                                              + table_markdown(out["targets_table"]))
        out["files"] = files
    return out


def contrast_table(v2x: dict, ego_only: dict | None, where: str) -> dict:
    """The default, its ego-only twin (when given) and the baselines: one row each, headline metrics."""
    cols = ["Method", "L2 Avg (m)", "Col. Avg (%)", "IoU Avg (%)", "IoU present (%)",
            "Roadside-critical L2 Avg (m)", "Roadside-critical Col. Avg (%)"]

    def model_row(name, res):
        m, d = res["metrics"]["model"], res["diagnostics"]
        crit = d["roadside_critical"]["model"]
        return {"method": name, "values": [m["l2_avg"], m["collision_avg"], m["iou_avg"],
                                           d["present_iou"]["model"]["present"], crit["l2_avg"],
                                           crit["collision_avg"]]}

    m, d = v2x["metrics"], v2x["diagnostics"]
    cv = d["roadside_critical"]["cv"]
    rows = [model_row("V2X-WAM (ours, with the roadside message)", v2x)]
    if ego_only is not None:
        rows.append(model_row("V2X-WAM ego-only twin (ours, use_infra=False)", ego_only))
    rows += [{"method": "Constant velocity (eq:cv_prior, rho = 1)",
              "values": [m["cv"]["l2_avg"], m["cv"]["collision_avg"], None, None, cv["l2_avg"],
                         cv["collision_avg"]]},
             {"method": "Present occupancy held",
              "values": [None, None, m["hold"]["iou_avg"], None, None, None]},
             {"method": "Present actors extrapolated by velocity",
              "values": [None, None, m["extrapolate"]["iou_avg"], d["present_iou"]["extrapolate"]["present"],
                         None, None]}]
    title = ("V2X vs ego-only -- the trained default and its ego-only twin" if ego_only is not None
             else "The trained default and the baselines")
    return {"title": f"{title} ({where})",
            "columns": cols, "groups": [{"name": "Measured here, on the synthetic benchmark", "rows": rows}]}


def preset_name(cfg: ModelConfig) -> str:
    """The nearest preset and the fields that differ from it.

    E.g. ``"lite"`` or ``"lite, use_infra=False"``.
    """
    def diff(name):
        ref = ModelConfig.preset(name)
        return [f"{f.name}={getattr(cfg, f.name)}" for f in dataclasses.fields(cfg)
                if getattr(cfg, f.name) != getattr(ref, f.name)]

    best = min(("paper", "lite", "tiny"), key=lambda n: len(diff(n)))
    return ", ".join([best] + diff(best))


def split_loader(data_root, cfg: ModelConfig, split: str, batch_size: int = 8, num_workers: int = 0,
                 cache_dir=None, split_file=None, strict: bool = False) -> DataLoader:
    """An ordered DataLoader over one split of an SPD-layout folder (errors name the folder).

    ``split_file``: the cooperative split JSON to read ``split`` from, when it is not
    ``cooperative-split-data-spd.json`` inside ``data_root`` (the real V2X-Seq-SPD ships without it).
    ``strict``: a missing calibration, cloud, image or label file raises instead of skipping its sample.
    """
    ds = SPDDataset.from_config(cfg, data_root, split, cache_dir=cache_dir, split_file=split_file,
                                strict=strict)
    if len(ds) == 0:
        raise EmptySplitError(f"split {split!r} of {data_root} has no samples (each needs {cfg.history} "
                              f"history and {cfg.horizon} future keyframes)")
    return DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate)


# --------------------------------------------------------------------------- qualitative samples
def pick_by_command(dataset, commands=FIGURE_COMMANDS, limit: int = 400) -> dict:
    """Index of the first sample of each route command (left, follow, right) found in ``dataset``."""
    found = {}
    for i in range(min(len(dataset), limit)):
        c = int(dataset[i]["command"])
        if c in commands and c not in found:
            found[c] = i
        if len(found) == len(commands):
            break
    return {c: found[c] for c in commands if c in found}


@torch.no_grad()
def qualitative_panels(model: nn.Module, dataset, fallback=None) -> list[tuple[dict, dict, str]]:
    """One sample per route command left, follow and right (those present) and the model's outputs on it.

    Args:
        model: a V2XWAM in its evaluation weights.
        dataset: the evaluated split. fallback: another dataset (the training split) searched
            for the commands ``dataset`` lacks.
    Returns:
        [(sample, outputs, note)] in the order left, follow, right: one sample of the batch
        contract and the model outputs of that sample (no batch dim); ``note`` is
        " (training sample)" for a sample taken from ``fallback``, else "". Empty when no
        sample has one of the three commands. :func:`v2xwam_lite.viz.save_qualitative_figure`
        draws them.
    """
    picks = [(dataset, i, "") for i in pick_by_command(dataset).values()]
    if fallback is not None and len(picks) < 3:
        have = {int(dataset[i]["command"]) for _, i, _ in picks}
        more = pick_by_command(fallback, tuple(c for c in FIGURE_COMMANDS if c not in have))
        picks += [(fallback, i, " (training sample)") for i in more.values()]
    if not picks:
        return []
    picks.sort(key=lambda p: FIGURE_COMMANDS.index(int(p[0][p[1]]["command"])))
    samples = [ds[i] for ds, i, _ in picks]
    outputs = model.eval()(move_batch(collate(samples), _device_of(model, None)))
    per_sample = [{key: v[k] for key, v in outputs.items() if isinstance(v, torch.Tensor) and v.dim() > 1}
                  for k in range(len(samples))]
    return [(s, o, note) for s, o, (_, _, note) in zip(samples, per_sample, picks)]
