"""Notebook support: the one-call setup cell, data paths, and the regeneration command.

The teaching notebooks are written as percent-format Python sources in ``notebooks/src/``
(``# %%`` code cells, ``# %% [markdown]`` text cells), which diff and review well. ``build``
turns each into ``notebooks/NN_name.ipynb`` and, with ``execute=True``, runs it in a fresh kernel
so the stored outputs are exactly what nbval will compare against.
"""
from __future__ import annotations

import ast
import inspect
import json
import os
import random
import textwrap
from pathlib import Path

import matplotlib
import numpy as np
import torch

from .config import ModelConfig
from .data import SPDDataset, collate
from .data.index import LEFT, RIGHT
from .data.raster import box_id_raster
from .data.samples import clouds_in_ego, route_command
from .data.visibility import above_ground, ground_height, path_distance, seen_by  # noqa: F401
from .evaluate import FIGURE_COMMANDS, model_from_checkpoint
from .studies.faults import Fault, FaultyDataset
from .viz import as_numpy

REPO = Path(__file__).resolve().parent.parent


# The paper's 53 labelled equations in the order of the text: label eq:NAME is Eq. (index + 1).
PAPER_EQUATIONS = (
    "input", "wam_factorization", "bev_difference", "local_correlation", "temporal_feature",
    "semantic_gate", "quantization", "ste", "pair_geometry", "temporal_confidence", "spatial_reliability",
    "effective_message", "scene_fusion", "world_feature", "scene_resampler", "planning_query", "cv_prior",
    "progress_factor", "trajectory_candidate", "mode_selection", "action_sequence", "world_base",
    "action_embedding", "affine_parameters", "action_time_modulation", "occupancy_flow_fusion", "raw_flow",
    "motion_confidence", "adaptive_deadzone", "flow_shrinkage", "flow_ste", "direct_occupancy",
    "flow_transport", "occupancy_fusion", "world_token", "trajectory_correction", "trajectory_refinement",
    "gradient_routing", "matching_cost", "best_mode", "trajectory_regression", "planning_loss",
    "planning_regularization", "collision_penalty", "safety_loss", "occupancy_criterion", "tversky",
    "occupancy_loss", "flow_local_error", "motion_target", "flow_loss", "world_loss", "total_loss",
)


def equation_number(label: str) -> int:
    """The paper's number of an equation label, e.g. ``"eq:local_correlation"`` -> 4."""
    name = label.removeprefix("eq:")
    if name not in PAPER_EQUATIONS:
        raise KeyError(f"no equation labelled eq:{name} in the paper")
    return PAPER_EQUATIONS.index(name) + 1


def data_root() -> Path:
    """The shipped subset, or the folder named by ``V2XWAM_DATA`` (any SPD-layout folder)."""
    return Path(os.environ.get("V2XWAM_DATA", REPO / "data_samples"))


def checkpoint_path(name: str = "lite_default.pt") -> Path:
    """A shipped checkpoint in ``data_samples/checkpoints/``.

    ``V2XWAM_CHECKPOINT`` overrides the default one.
    """
    if name == "lite_default.pt" and os.environ.get("V2XWAM_CHECKPOINT"):
        return Path(os.environ["V2XWAM_CHECKPOINT"])
    return data_root() / "checkpoints" / name


def setup(seed: int = 0, threads: int = 2) -> None:
    """Seed everything, fix threads, print options and figure defaults; prints nothing.

    In a Jupyter kernel it also selects the inline figure backend, so that figures appear (and
    nbval sees them) whatever ``MPLBACKEND`` the environment exports: with ``MPLBACKEND=Agg`` a
    kernel would otherwise draw every figure off screen.
    """
    try:
        from IPython import get_ipython
    except ImportError:  # plain Python: nothing to display into
        get_ipython = None
    shell = get_ipython() if get_ipython else None
    if shell is not None and getattr(shell, "kernel", None) is not None:
        shell.run_line_magic("matplotlib", "inline")
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    np.set_printoptions(precision=3, suppress=True)
    torch.set_printoptions(precision=3, sci_mode=False)
    matplotlib.rcParams.update({"figure.figsize": (6.0, 4.0), "figure.dpi": 110,
                                "savefig.dpi": 110, "figure.max_open_warning": 0})
    os.environ.setdefault("TQDM_DISABLE", "1")


# --------------------------------------------------------------------------- loaders
def load_default_model(name: str = "lite_default.pt", device=None):
    """The trained model shipped in ``checkpoints/`` (EMA weights, eval mode) and its ModelConfig.

    Args:
        name: checkpoint file name in ``checkpoint_path()``'s folder.
        device: where to put it (default CPU).
    Returns:
        (V2XWAM in eval mode, ModelConfig).
    """
    path = checkpoint_path(name)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist: the notebooks need the shipped "
                                f"checkpoint, set V2XWAM_CHECKPOINT to a checkpoint file, or set V2XWAM_DATA "
                                f"to a folder with checkpoints/{name}")
    return model_from_checkpoint(path, device=device)


def open_dataset(split: str = "val", cfg=None):
    """The samples of one split of ``data_root()``, built with the model config's grid, H, T and tau_c.

    Prints nothing (the dataset summary names a path).
    """
    cfg = cfg or ModelConfig.lite()
    return SPDDataset.from_config(cfg, data_root(), split, verbose=False)


def batch_of(samples) -> dict:
    """Collate a list of samples (dataset items) into a batch."""
    return collate(list(samples))


def pick(outputs: dict, k: int = 0) -> dict:
    """Sample ``k`` of a batched output or batch dict: every tensor with a batch axis, indexed."""
    b = next(v.shape[0] for v in outputs.values() if isinstance(v, torch.Tensor) and v.dim() > 1)
    return {key: v[k] for key, v in outputs.items()
            if isinstance(v, torch.Tensor) and v.dim() >= 1 and v.shape[0] == b and key not in _UNBATCHED}


_UNBATCHED = ("mu_mix",)  # (T,) mixing weights shared by the whole batch


def show_code(fn) -> str:
    """The source of a function without its docstring, as a notebook prints it beside the equation."""
    src = textwrap.dedent(inspect.getsource(fn))
    node, lines = ast.parse(src).body[0], src.splitlines()
    if ast.get_docstring(node, clean=False) is not None:  # then the docstring is the first statement
        del lines[node.body[0].lineno - 1:node.body[0].end_lineno]
    return "\n".join(lines)


def sample_commands(dataset) -> list[int]:
    """Route command of every sample of a dataset, from the poses only (no point cloud is read)."""
    out = []
    for spec in dataset.specs:
        dest = dataset.to_ego(spec, spec.destination)
        out.append(route_command(dest.t[:2], dest.yaw))
    return out


def samples_by_command(cfg=None, commands=FIGURE_COMMANDS, splits=("val", "train")) -> dict[int, tuple]:
    """One telling sample per route command, searched split by split (from poses, then built).

    A turn takes the sample whose true final waypoint lies farthest to the side (the manoeuvre
    happens within the horizon); follow and stop take the one that drives farthest ahead.

    Returns:
        command -> (split, index, sample); commands found in no split are absent.
    """
    found = {}
    for split in splits:
        ds = open_dataset(split, cfg)
        cmds = sample_commands(ds)
        end = [ds.to_ego(spec, spec.future[-1]).t[:2] for spec in ds.specs]  # true final waypoints
        for c in (c for c in commands if c not in found):
            pool = [i for i, k in enumerate(cmds) if k == c]
            if pool:
                best = max(pool, key=lambda i: abs(end[i][1]) if c in (LEFT, RIGHT) else end[i][0])
                found[c] = (split, best, ds[best])
    return {c: found[c] for c in commands if c in found}


def running_example(dataset) -> dict:
    """The running example of notebooks 01-08: the sample whose true ego path comes closest to an
    actor that only the roadside unit sees now.

    Chosen from the data alone (labels, both LiDAR clouds, the logged ego path), never from a
    prediction. An actor is roadside-only when the RSU's current cloud sees it and the ego's does not
    (:func:`~v2xwam_lite.data.visibility.seen_by`); it is followed into the future by its track id.
    Among the samples with such an actor, the one with the smallest distance between the actor's
    centre and the true ego path (now, then the future waypoints), at any step, is chosen.

    Returns:
        dict: index (in ``dataset``), track, type (class), distance (metres, the closest approach),
        step (0 = now, tau = tau * step_dt s ahead), boxes ((T + 1, 5) the actor's box at each step in
        the current ego frame, NaN where it is not labelled); None when no sample has such an actor.
    """
    best = None
    for index, spec in enumerate(dataset.specs):
        if spec.infra is None:
            continue
        now = dataset.step_labels(spec, spec.frame)
        if now is None or not len(now.boxes):
            continue
        ego_pts, rsu_pts = clouds_in_ego(dataset, spec)
        ground = ground_height(ego_pts)
        only = seen_by(rsu_pts, now.boxes, ground) & ~seen_by(ego_pts, now.boxes, ground)
        if not only.any():
            continue
        steps = [now] + [dataset.step_labels(spec, f) for f in spec.future]
        path = np.concatenate([np.zeros((1, 2)), [dataset.to_ego(spec, f).t[:2] for f in spec.future]])
        for k in np.flatnonzero(only):
            track = now.tracks[k]
            boxes = np.full((len(steps), 5), np.nan)
            for s, lab in enumerate(steps):
                if lab is not None and track in lab.tracks:
                    boxes[s] = lab.boxes[lab.tracks.index(track)]
            ok = ~np.isnan(boxes[:, 0])
            dist = np.where(ok, path_distance(np.nan_to_num(boxes[:, :2]), path), np.inf)
            step = int(np.argmin(dist))
            if best is None or dist[step] < best["distance"]:
                best = {"index": index, "track": track, "type": now.types[k], "distance": float(dist[step]),
                        "step": step, "boxes": boxes}
    return best


def example_cells(example: dict, grid, step: int) -> np.ndarray:
    """(X, Y) bool: the cells under the running example's actor at ``step`` (0 = now; none if unlabelled)."""
    box = example["boxes"][step]
    if np.isnan(box[0]):
        return np.zeros(grid.shape, bool)
    return box_id_raster(box[None], grid) >= 0


def clearance(traj, example: dict) -> np.ndarray:
    """(T,) metres from each waypoint (T, 2) of a plan to the actor's centre at the same future step."""
    plan = as_numpy(traj)
    return np.linalg.norm(plan.reshape(-1, 2) - example["boxes"][1:len(plan) + 1, :2], axis=-1)


def actor_probability(occ, example: dict, grid) -> np.ndarray:
    """(T,) mean predicted occupancy (T, X, Y) on the running example's actor's true cells at each
    future step (NaN where it is not labelled or off the grid)."""
    o = as_numpy(occ)
    out = np.full(len(o), np.nan)
    for tau in range(1, len(o) + 1):
        cells = example_cells(example, grid, tau)
        if cells.any():
            out[tau - 1] = float(o[tau - 1][cells].mean())
    return out


def running_example_run(model, dataset) -> dict:
    """The running example (:func:`running_example`), its sample, and the model's outputs for it with
    the roadside message and with the message dropped (the input of a frame without a partner).

    Returns:
        dict: example, sample, batch (of one), out and out_dropped (one sample's outputs, ``pick``).
    """
    ex = running_example(dataset)
    if ex is None:
        raise ValueError(f"no sample of {dataset.root} has an actor that only the roadside unit sees")
    sample = dataset[ex["index"]]
    dropped = FaultyDataset.from_dataset(dataset, Fault("drop"))[ex["index"]]
    batch = collate([sample])
    with torch.no_grad():
        out, out_dropped = model(batch), model(collate([dropped]))
    return {"example": ex, "sample": sample, "batch": batch, "out": pick(out),
            "out_dropped": pick(out_dropped)}


def synth_meta() -> dict:
    """The simulator's ground-truth record ``synth_meta.json`` of ``data_root()``."""
    path = data_root() / "synth_meta.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: this folder was not written by "
                                "v2xwam_lite.data.synth")
    return json.loads(path.read_text())


def calibration_errors() -> dict[str, dict]:
    """Vehicle frame id -> injected RSU calibration error {dx, dy (m), dyaw_deg}, from synth_meta.json."""
    return {p["vehicle_frame"]: p["calib_error"] for scene in synth_meta()["scenes"]
            for p in scene["pairs"] if p["calib_error"] is not None}


# --------------------------------------------------------------------------- build
def _cells_from_source(text: str):
    """Split percent-format source into (kind, source) cells."""
    cells, kind, lines = [], None, []
    for line in text.splitlines():
        if line.startswith("# %%"):
            if kind is not None:
                cells.append((kind, "\n".join(lines).strip("\n")))
            kind = "markdown" if "[markdown]" in line else "code"
            lines = []
            continue
        if kind == "markdown":
            line = line[2:] if line.startswith("# ") else line.lstrip("#")
        lines.append(line)
    if kind is not None:
        cells.append((kind, "\n".join(lines).strip("\n")))
    return [c for c in cells if c[1]]


def to_notebook(source: Path):
    """Build an nbformat notebook from a percent-format source file."""
    import nbformat  # the Jupyter packages are needed only to build notebooks

    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    for kind, src in _cells_from_source(Path(source).read_text()):
        nb.cells.append(nbformat.v4.new_markdown_cell(src) if kind == "markdown"
                        else nbformat.v4.new_code_cell(src))
    return nb


def build(names=None, execute: bool = True, timeout: int = 600) -> list[Path]:
    """Regenerate ``notebooks/*.ipynb`` from ``notebooks/src/*.py`` (and execute them).

    Args:
        names: optional substrings selecting which notebooks to build.
        execute: run each notebook top to bottom in a fresh kernel and store its outputs.
    Returns:
        the written notebook paths.
    """
    import nbformat
    from nbclient import NotebookClient

    src_dir, out_dir = REPO / "notebooks" / "src", REPO / "notebooks"
    written = []
    for src in sorted(src_dir.glob("*.py")):
        if names and not any(n in src.stem for n in names):
            continue
        nb = to_notebook(src)
        if execute:
            os.environ["TQDM_DISABLE"] = "1"
            NotebookClient(nb, timeout=timeout, kernel_name="python3",
                           resources={"metadata": {"path": str(out_dir)}}).execute()
        path = out_dir / f"{src.stem}.ipynb"
        nbformat.write(nb, path)
        written.append(path)
    return written


def moving_actor(sample: dict, step: int, grid) -> dict | None:
    """The future vehicle of one sample that moves farthest into ``step`` (1-based), from its targets.

    Among the valid boxes ``agents[step - 1]``, the one whose cells carry the longest mean target
    flow ``flow[step - 1]``; only its cells inside the flow mask ``flow_valid[step - 1]`` count.

    Returns:
        dict index (actor slot n), box ((5,) x, y, length, width, yaw), cells ((X, Y) bool: the
        box's cells with a valid target flow), speed (mean flow length on them, metres per step);
        None when no box of that step has a valid flow.
    """
    k, best = step - 1, None
    norm = sample["flow"][k].norm(dim=0)  # (X, Y) metres per step
    for n in torch.nonzero(sample["agents_valid"][k]).flatten().tolist():
        box = sample["agents"][k, n]  # (5,)
        cells = torch.from_numpy(box_id_raster(box[None].numpy(), grid) >= 0) & sample["flow_valid"][k].bool()
        if cells.any() and (best is None or float(norm[cells].mean()) > best["speed"]):
            best = {"index": n, "box": box, "cells": cells, "speed": float(norm[cells].mean())}
    return best
