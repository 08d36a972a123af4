"""Command line: ``python -m v2xwam_lite demo | train | evaluate | synth | info | drive`` (``v2xwam-lite``).

Every subcommand explains its options with ``--help``. ``--data`` accepts any folder in the
V2X-Seq-SPD layout (the shipped ``data_samples/``, one made by ``synth``, or the real
dataset). Mistakes in the input (a folder that is not SPD layout, a checkpoint of another
config, an unknown preset, an output folder that cannot be written, a split without
samples) end with one line ``error: ...`` on stderr and exit code 2; set
``V2XWAM_DEBUG=1`` to see the traceback instead.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from .checkpoint import (
    CheckpointMismatchError,
    configs_from_checkpoint,
    load_checkpoint,
    mismatch_message,
    state_mismatches,
)
from .config import AugmentConfig, ModelConfig, TrainConfig
from .data import EmptySplitError, SPDLayout
from .demo import DEMO_BATCH, DEMO_STEPS, EGO_TWIN, TwinCheckpointError, run_demo, save_checkpoint_figure
from .evaluate import evaluate_checkpoint, evaluate_twins
from .info import format_info, preset_info
from .info import step_flops as step_flops  # importable from here as before
from .model.wam import V2XWAM
from .report import write_json
from .runtime import resolve_device
from .studies.ablate import (
    ABLATIONS,
    DEFAULT_LR,
    DEFAULT_SEEDS,
    DEFAULT_STEPS,
    RecipeMismatchError,
    run_ablations,
)
from .train import train

# The subcommand modules that load the simulator, the closed loop or the Jupyter packages (data.synth,
# closedloop, notebooks) are imported inside the commands that use them, so that --help and the
# other commands start without them.

EXIT_USER_ERROR = 2
PRESETS = ("paper", "lite", "tiny")


class UserError(Exception):
    """A mistake in the command's input: reported as one ``error:`` line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line on stderr, like every other user error."""

    def error(self, message):
        sys.stderr.write(f"error: {message} (see: {self.prog} --help)\n")
        sys.exit(EXIT_USER_ERROR)


# --------------------------------------------------------------------------- input checks
def _preset(name: str | None, overrides: list[str] | None = None, base=None):
    """ModelConfig of a preset name (else ``base``) with ``--set`` overrides; None if neither is given."""
    if name is not None:
        try:
            base = ModelConfig.preset(name)
        except ValueError as e:
            raise UserError(f"{e}") from None
    if base is None:
        if overrides:
            raise UserError("--set needs a base config: pass --preset")
        return None
    return _apply_overrides(base, overrides or [])


def _apply_overrides(cfg, pairs: list[str]):
    """``KEY=VALUE`` overrides of ModelConfig fields, typed like each field's current value."""
    known = {f.name for f in dataclasses.fields(cfg)}
    kw = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or key not in known or key == "grid":
            raise UserError(f"--set {pair!r}: expected KEY=VALUE with KEY one of the ModelConfig fields "
                            f"({', '.join(sorted(known - {'grid'}))})")
        kw[key] = _typed(getattr(cfg, key), raw, key)
    return cfg.replace(**kw)


def _typed(current, raw: str, key: str):
    try:
        if isinstance(current, bool):
            if raw.lower() not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            return raw.lower() in ("true", "1")
        if isinstance(current, tuple):
            return tuple(float(v) for v in raw.split(","))
        return type(current)(raw)
    except ValueError:
        raise UserError(f"--set {key}={raw}: cannot read {raw!r} as {type(current).__name__}") from None


def _writable_dir(path) -> Path:
    """Create ``path`` if needed and check that files can be written in it."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(f"cannot write to output folder {p} ({e.strerror or e}); "
                        "choose another with --out") from None
    return p


def _check_data(root, split: str | None = None, split_file=None) -> Path:
    """Fail early, in one line, when ``root`` is not an SPD-layout folder (or a split is empty).

    ``split_file``: the ``--split-file`` given (the split JSON when it is not inside ``root``).
    """
    if split_file is not None and not Path(split_file).is_file():
        raise UserError(f"--split-file {split_file} does not exist; pass the cooperative split JSON "
                        "(cooperative-split-data-spd.json, shipped with the DAIR-V2X / UniV2X code)")
    p = Path(root)
    if not p.is_dir():
        raise UserError(f"data folder {p} does not exist; pass --data DIR with a V2X-Seq-SPD layout "
                        "folder (make one with: v2xwam-lite synth --out DIR)")
    try:
        layout = SPDLayout(p, split_file=split_file)
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise UserError(f"{_first_line(e)} (pass --data with a V2X-Seq-SPD layout folder; make one with: "
                        "v2xwam-lite synth --out DIR)") from None
    try:
        seqs = layout.split_sequences(split) if split else list(layout.sequences())
    except (FileNotFoundError, ValueError, KeyError) as e:
        raise UserError(f"{_first_line(e)}; choose an existing split (or 'all')") from None
    if not seqs or not layout.vehicle:
        raise UserError(f"{p} has no samples{f' in split {split!r}' if split else ''}; "
                        "point --data at a folder with cooperative frames")
    return p


def _first_line(e: BaseException) -> str:
    text = (e.args[0] if isinstance(e, KeyError) and e.args else str(e))  # KeyError's str() adds quotes
    lines = str(text).strip().splitlines()
    return lines[0] if lines else type(e).__name__


def _load_ckpt(path):
    try:
        return load_checkpoint(path)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(f"{_first_line(e)}; pass --ckpt with a best.pt or last.pt written by train") from None


def _stored_model_config(ckpt: Path):
    return configs_from_checkpoint(_load_ckpt(ckpt))[0]


def _check_fits(ckpt: Path, cfg) -> None:
    """The checkpoint exists, is ours, and its weights fit ``cfg`` (default: its stored config)."""
    ck = _load_ckpt(ckpt)
    cfg = cfg or configs_from_checkpoint(ck)[0]
    bad = state_mismatches(V2XWAM(cfg), ck["model"])
    if bad:
        raise UserError(mismatch_message(bad, f"checkpoint {ckpt}")
                        + "; drop --preset/--set to use the checkpoint's own config")


def _device(name):
    try:
        return resolve_device(name)
    except (ValueError, RuntimeError) as e:
        raise UserError(f"--device {name}: {_first_line(e)}") from None


# --------------------------------------------------------------------------- subcommands
def cmd_train(args) -> int:
    data = _check_data(args.data, args.train_split, args.split_file)
    out = _writable_dir(args.out)
    resume = _resume_path(args.resume, out)
    stored = configs_from_checkpoint(_load_ckpt(resume)) if resume else None
    preset = args.preset if (args.preset or stored) else "lite"
    model_cfg = _preset(preset, args.set, base=stored[0] if stored else None)
    # the recipe of the preset: Sec. 4.1.2 exactly for paper, with the EMA warm-up for lite and tiny
    base = stored[1] if stored else TrainConfig.preset(preset)
    train_cfg = base.replace(**{k: v for k, v in _train_overrides(args).items() if v is not None})
    aug = None if args.no_augment else (stored[2] if stored else AugmentConfig())
    _device(args.device)
    if args.val_split:
        _check_data(data, args.val_split, args.split_file)
    from .runs import NotResumableError, ResumeMismatchError, RunExistsError

    def run(*a, **kw):  # the run-folder and resume refusals, in the command's own options
        try:
            return train(*a, **kw)
        except RunExistsError as e:
            raise UserError(f"--out {e.out_dir} already holds a training run ({e.found}); continue it with "
                            "--resume, choose another folder with --out, or replace it with --overwrite (its "
                            "checkpoints and logs are removed)") from None
        except ResumeMismatchError as e:
            flags = {"model": "--preset/--set", "augment": "--no-augment", "train": None}
            named = dict.fromkeys(flags[k.split(".")[0]] or "--" + k.split(".")[1].replace("_", "-")
                                  for k, _, _ in e.differences if k.split(".")[0] in flags)
            hint = f"; drop {', '.join(named)} to continue with the stored values" if named else ""
            raise UserError(f"{e}{hint}") from None
        except NotResumableError as e:
            raise UserError(str(e)) from None

    summary = _guarded(run, data, out, model_cfg, train_cfg, aug, device=args.device, bf16=args.bf16,
                       resume=resume, checkpoint_every=args.checkpoint_every, progress=_progress(args),
                       train_split=args.train_split, val_split=args.val_split or None,
                       cache_dir=args.cache_dir, split_file=args.split_file, strict=args.strict,
                       overwrite=args.overwrite)
    trainer = summary.pop("trainer")
    if trainer.dist.is_main:
        print(f"trained {summary['step']} steps ({summary['epoch']} epochs); best criterion "
              f"{summary['best_criterion']:.4f}\ncheckpoints: {summary['best']}, {summary['last']}\n"
              f"logs: {out / 'train_log.csv'}, {out / 'val_log.csv'}")
    return 0


def _guarded(fn, *args, **kw):
    """Run ``fn``; a config mismatch or an empty split found on the way becomes a UserError."""
    try:
        return fn(*args, **kw)
    except CheckpointMismatchError as e:
        raise UserError(f"{e}; drop --preset/--set to use the checkpoint's own config") from None
    except EmptySplitError as e:
        raise UserError(f"{e}; choose another split or a folder with longer sequences") from None
    except FileNotFoundError as e:  # a missing file under --strict
        raise UserError(_first_line(e)) from None


def _progress(args):
    """False when --no-progress or TQDM_DISABLE is set; otherwise None (the trainer decides)."""
    if args.no_progress or os.environ.get("TQDM_DISABLE", "0") not in ("", "0"):
        return False
    return None


def _resume_path(resume, out: Path):
    if resume is None:
        return None
    path = out / "last.pt" if resume == "auto" else Path(resume)
    if not path.is_file():
        raise UserError(f"--resume: checkpoint {path} does not exist")
    return path


def _train_overrides(args) -> dict:
    return {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "max_steps": args.max_steps,
            "patience": args.patience, "seed": args.seed, "num_workers": args.num_workers,
            "log_every": args.log_every}


def cmd_evaluate(args) -> int:
    from .notebooks import data_root

    ckpt = Path(args.ckpt)
    stored = _stored_model_config(ckpt) if args.set and args.preset is None else None
    cfg = _preset(args.preset, args.set, base=stored)
    _check_fits(ckpt, cfg)
    if args.dense_ckpt:
        _check_fits(Path(args.dense_ckpt), None)
    data = _check_data(args.data or data_root(), args.split, args.split_file)
    out = _writable_dir(args.out or ckpt.parent)
    if getattr(args, "faults", False):
        return _evaluate_faults(args, ckpt, cfg, data, out)
    if getattr(args, "ego_only_ckpt", None):
        if args.dense_ckpt or args.by_actor or args.set or args.preset:
            raise UserError("--ego-only-ckpt scores both checkpoints with their stored configs; it does not "
                            "combine with --dense-ckpt, --by-actor, --preset or --set")
        _check_fits(Path(args.ego_only_ckpt), None)
        res = _guarded(_twins, ckpt, args.ego_only_ckpt, data, args.split, device=_device(args.device),
                       batch_size=args.batch_size, max_batches=args.max_batches, out_dir=out,
                       cache_dir=args.cache_dir, data_label=args.data_label, split_file=args.split_file,
                       strict=args.strict)
        print("tables: " + ", ".join(str(f["markdown"]) for f in res["files"].values()))
        if not args.no_figures:
            _figure(ckpt, cfg, data, args.split, out, args.cache_dir, args.figure_fallback, args.split_file)
        return 0
    res = _guarded(evaluate_checkpoint, ckpt, data, args.split, cfg=cfg, dense_ckpt=args.dense_ckpt,
                   device=_device(args.device), batch_size=args.batch_size, max_batches=args.max_batches,
                   out_dir=out, cache_dir=args.cache_dir, data_label=args.data_label,
                   split_file=args.split_file, strict=args.strict, by_actor=args.by_actor)
    print(f"tables: {res['files']['markdown']}, {res['files']['json']}")
    if not args.no_figures:
        _figure(ckpt, cfg, data, args.split, out, args.cache_dir, args.figure_fallback, args.split_file)
    return 0


def _evaluate_faults(args, ckpt, cfg, data, out: Path) -> int:
    """The fault-injection evaluation (v2xwam_lite.studies.faults); exit 1 if any output is non-finite."""
    from .studies.faults import evaluate_faults

    res = _guarded(evaluate_faults, ckpt, data, args.split, cfg=cfg, device=_device(args.device),
                   batch_size=args.batch_size, max_batches=args.max_batches, out_dir=out,
                   split_file=args.split_file)
    files = res["files"]
    print(f"fault tables: {files['markdown']}, {files['json']}\nplot: {files['plot']}")
    bad = res["summary"]["nonfinite"]
    if bad:
        sys.stderr.write(f"error: non-finite outputs or metrics under: {', '.join(bad)}\n")
        return 1
    return 0


def _figure(ckpt, cfg, data, split, out: Path, cache_dir, fallback_split=None, split_file=None) -> None:
    """:func:`~v2xwam_lite.demo.save_checkpoint_figure` of ``evaluate``, and the line that names it."""
    path = save_checkpoint_figure(ckpt, cfg, data, split, out, cache_dir, fallback_split, split_file)
    print(f"figure: {path}" if path else "figure: no left, follow or right sample in this split")


def cmd_demo(args) -> int:
    from .notebooks import checkpoint_path, data_root

    data = _check_data(args.data or data_root(), "train", args.split_file)
    _check_data(data, "val", args.split_file)
    out = _writable_dir(args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S"))
    twin = _twin_checkpoint(args.ego_only_ckpt)
    ckpts = [Path(args.ckpt or checkpoint_path())] + ([twin] if twin else [])
    if twin is None:
        print(f"no ego-only twin at {checkpoint_path(EGO_TWIN)}: the V2X vs ego-only contrast is left out")
    for c in ckpts:
        _check_fits(c, None)
    _device(args.device)
    cfg = _preset(args.preset, args.set)
    try:
        _guarded(run_demo, data, out, ckpts[0], twin, model_cfg=cfg, steps=args.steps,
                 batch_size=args.batch_size, lr=args.lr, seed=args.seed, device=args.device,
                 progress=_progress(args), split_file=args.split_file)
    except TwinCheckpointError as e:
        raise UserError(f"--ego-only-ckpt: {_first_line(e)}") from None
    return 0


def _twins(ckpt, ego_ckpt, *args, **kw):
    """:func:`~v2xwam_lite.evaluate.evaluate_twins`; a checkpoint that is not the twin is a UserError."""
    try:
        return evaluate_twins(ckpt, ego_ckpt, *args, **kw)
    except ValueError as e:
        raise UserError(f"--ego-only-ckpt: {_first_line(e)}") from None


def cmd_synth(args) -> int:
    out = Path(args.out)
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise UserError(f"output folder {out} is not empty; pass --overwrite to replace it")
    _writable_dir(out)
    if args.scenes < 1:
        raise UserError(f"--scenes must be at least 1, got {args.scenes}")
    from .data.synth import synthesize
    from .data.synth.options import parse_options

    try:
        options = parse_options(args.option)
        summary = synthesize(out, scenes=args.scenes, seed=args.seed, duration_s=args.duration,
                             keyframes_only=not args.all_frames, overwrite=args.overwrite,
                             progress=_progress(args) is not False, val_fraction=args.val_fraction,
                             **{"pcd_crop": args.pcd_crop, "pcd_crop_margin": args.pcd_crop_margin,
                                **options})
    except (FileExistsError, PermissionError, ValueError) as e:
        raise UserError(f"{_first_line(e)}") from None
    print(f"wrote {summary.get('scenes', args.scenes)} synthetic scenes (seed {args.seed}) in the "
          f"V2X-Seq-SPD layout to {out}")
    return 0


def cmd_info(args) -> int:
    names = args.preset or list(PRESETS)
    rows = []
    for name in names:
        cfg = _preset(name)
        rows.append(preset_info(name, cfg, args.batch_size, flops=not args.no_flops, exact=args.exact))
    print(format_info(rows, args.batch_size))
    if args.json:
        write_json(args.json, rows, indent=2, strict=False)
    return 0


# --------------------------------------------------------------------------- parser
def _common(p, data_required=False, data_help="V2X-Seq-SPD layout folder (real or synthetic)"):
    p.add_argument("--data", required=data_required, default=None, help=data_help)
    p.add_argument("--split-file", default=None, metavar="PATH",
                   help="cooperative split JSON to read the splits from (default: "
                        "cooperative-split-data-spd.json in --data; the real V2X-Seq-SPD ships without it, "
                        "it comes with the DAIR-V2X / UniV2X code)")
    p.add_argument("--device", default=None,
                   help="cpu, cuda or cuda:N (default: CUDA when present, else CPU)")
    p.add_argument("--cache-dir", default=None, help="folder for cached preprocessed samples (default: none)")


def _model_opts(p, default_help="lite"):
    p.add_argument("--preset", default=None,
                   help=f"model preset: paper, lite or tiny (default: {default_help})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a ModelConfig field, e.g. --set use_infra=false or --set dense_fusion=true "
                        "(repeatable)")


def _add_train(sub):
    p = sub.add_parser("train", help="train V2X-WAM on an SPD-layout folder",
                       description="Train with the Sec. 4.1.2 recipe (AdamW groups, warm-up + cosine, "
                                   "clipping, EMA, early stopping). --preset paper follows Sec. 4.1.2 "
                                   "exactly (EMA 0.999 from the first step); the lite and tiny presets warm "
                                   "the EMA decay up (min(0.999, (1+n)/(10+n))) for short CPU runs. Runs "
                                   "under torchrun for DistributedDataParallel.")
    _common(p, data_required=True)
    _model_opts(p, "lite, or the checkpoint's when resuming")
    p.add_argument("--out", default="runs/train",
                   help="run folder for checkpoints and logs (default: runs/train)")
    p.add_argument("--resume", nargs="?", const="auto", default=None, metavar="CKPT",
                   help="continue from CKPT (default when given without a path: OUT/last.pt); the settings "
                        "that change what a step computes must stay as stored (--patience, --log-every, "
                        "--num-workers may change)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out: its checkpoints and logs are removed when "
                        "training starts (without it, a folder holding another run's best.pt or last.pt is "
                        "refused)")
    p.add_argument("--epochs", type=int, default=None, help="at most this many epochs (default 40)")
    p.add_argument("--batch-size", type=int, default=None, help="samples per step and process (default 8)")
    p.add_argument("--lr", type=float, default=None, help="base learning rate (default 2e-4)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many steps (default 0: no cap)")
    p.add_argument("--patience", type=int, default=None, help="early-stop patience in epochs (default 8)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of initialization, data order, augmentation (0)")
    p.add_argument("--num-workers", type=int, default=None, help="DataLoader worker processes (default 0)")
    p.add_argument("--log-every", type=int, default=None, help="log every N steps (default 10)")
    p.add_argument("--checkpoint-every", type=int, default=0,
                   help="also write last.pt every N steps (0: epoch ends)")
    p.add_argument("--train-split", default="train", help="split used for training (default: train)")
    p.add_argument("--val-split", default="val", help="split used for validation; '' for none (default: val)")
    p.add_argument("--no-augment", action="store_true", help="train without the Sec. 4.1.2 augmentations")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast (CUDA only)")
    p.add_argument("--strict", action="store_true",
                   help="fail on the first missing calibration, cloud, image or label file, naming it "
                        "(default: skip its sample and name the first few in the dataset summary)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (also: TQDM_DISABLE=1)")
    p.set_defaults(func=cmd_train)


def _add_evaluate(sub):
    p = sub.add_parser("evaluate", help="evaluate a checkpoint: Tables 2 and 3 with baselines",
                       description="Score a checkpoint's EMA weights and the baselines with the Sec. 4.1.3 "
                                   "metrics; print and write the tables (JSON and Markdown) and a "
                                   "qualitative figure.")
    _common(p, data_help="V2X-Seq-SPD layout folder (default: data_samples or $V2XWAM_DATA)")
    _model_opts(p, "the checkpoint's")
    p.add_argument("--ckpt", required=True, help="checkpoint written by train (best.pt or last.pt)")
    p.add_argument("--split", default="val", help="split to evaluate (default: val)")
    p.add_argument("--out", default=None, help="folder for the tables and figure (default: the checkpoint's)")
    p.add_argument("--dense-ckpt", default=None,
                   help="checkpoint of a dense_fusion=true model for the dense row")
    p.add_argument("--ego-only-ckpt", default=None,
                   help="also evaluate this ego-only twin of --ckpt (use_infra=false, otherwise the same "
                        "config) on the same samples: adds the V2X vs ego-only table and the targets "
                        "(targets_tables.md/.json, eval_ego_only_tables.md/.json)")
    p.add_argument("--batch-size", type=int, default=8, help="evaluation batch size (default 8)")
    p.add_argument("--max-batches", type=int, default=None, help="evaluate only the first N batches")
    p.add_argument("--strict", action="store_true",
                   help="fail on the first missing calibration, cloud, image or label file, naming it "
                        "(default: skip its sample and name the first few in the dataset summary)")
    p.add_argument("--no-figures", action="store_true", help="skip the qualitative figure")
    p.add_argument("--by-actor", action="store_true",
                   help="add present-frame perception per actor by LiDAR returns in its box and by distance "
                        "(a second pass that reads the raw clouds)")
    p.add_argument("--figure-fallback", default=None, metavar="SPLIT",
                   help="take turn directions missing from --split from this split for the figure "
                        "(e.g. train)")
    p.add_argument("--data-label", default=None,
                   help="what --data is, for the table titles "
                        "(default: 'synthetic benchmark (<folder>, <split>)')")
    p.add_argument("--faults", action="store_true",
                   help="instead of Tables 2 and 3, run the cooperative fault suite: the clean split, the "
                        "message dropped (ego-only), delayed 0.1/0.3/0.5/1.0 s (flagged: kappa_t falls; "
                        "hidden: it does not), calibration errors of 0.5/1/2 m and 2/5 deg, 1/5/20%% of the "
                        "INT8 codes corrupted and half the current roadside points lost; writes "
                        "faults_tables.json/.md (L2, collision, IoU and their deltas vs clean and vs "
                        "ego-only) and fault_curves.png to --out")
    p.set_defaults(func=cmd_evaluate)


def _add_demo(sub):
    p = sub.add_parser("demo",
                       help="evaluate the trained default and its ego-only twin, and train a short run, "
                            "on data_samples in a few minutes",
                       description="Evaluate the shipped default (lite_default.pt) and its ego-only twin "
                                   "(lite_default_ego_only.pt) on the val split of data_samples (or --data): "
                                   "the V2X vs ego-only table, the targets, a figure of what the message "
                                   "changes on one sample and one of how the predicted world answers a "
                                   "slower plan; then train a short run from scratch and plot its loss. "
                                   "Everything goes into one run folder.")
    _common(p, data_help="V2X-Seq-SPD layout folder (default: data_samples or $V2XWAM_DATA)")
    _model_opts(p, "lite; of the short run")
    p.set_defaults(preset="lite")
    p.add_argument("--ckpt", default=None,
                   help="the default to evaluate (default: data_samples/checkpoints/lite_default.pt)")
    p.add_argument("--ego-only-ckpt", default=None,
                   help=f"its ego-only twin (default: data_samples/checkpoints/{EGO_TWIN})")
    p.add_argument("--out", default=None, help="run folder (default: runs/demo-<timestamp>)")
    p.add_argument("--steps", type=int, default=DEMO_STEPS,
                   help=f"steps of the short run (default {DEMO_STEPS})")
    p.add_argument("--batch-size", type=int, default=DEMO_BATCH, help=f"batch size (default {DEMO_BATCH})")
    p.add_argument("--lr", type=float, default=DEFAULT_LR,
                   help=f"learning rate of the short run (default {DEFAULT_LR}, the default's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the short run (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (also: TQDM_DISABLE=1)")
    p.set_defaults(func=cmd_demo)


def _add_synth(sub):
    p = sub.add_parser("synth", help="simulate cooperative scenes and write them in the V2X-Seq-SPD layout",
                       description="Simulate unsignalized-intersection scenes (ego vehicle, roadside unit, "
                                   "traffic) and write them in the V2X-Seq-SPD on-disk layout.")
    p.add_argument("--out", required=True, help="output folder (must be empty unless --overwrite)")
    p.add_argument("--scenes", type=int, default=4, help="number of scenes (sequences) (default 4)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing non-empty folder")
    p.add_argument("--all-frames", action="store_true",
                   help="write every 10 Hz frame, not only the 2 Hz keyframes the model uses")
    p.add_argument("--duration", type=float, default=20.0, help="seconds simulated per scene (default 20)")
    p.add_argument("--val-fraction", type=float, default=0.25,
                   help="share of scenes in the 'val' split; the rest are 'train' (default 0.25)")
    p.add_argument("--pcd-crop", action="store_true",
                   help="write only the points the default sample builder can put in a BEV raster "
                        "(clouds of the last 5 s of a scene empty), for small shipped subsets")
    p.add_argument("--pcd-crop-margin", type=float, default=15.0,
                   help="metres kept around the BEV grid with --pcd-crop (default 15: enough for the "
                        "default calibration and delay faults)")
    p.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                   help="any simulator setting (a SynthOptions field, e.g. rsu_az_step_deg=0.5; tuples as "
                        "comma lists); repeatable")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (also: TQDM_DISABLE=1)")
    p.set_defaults(func=cmd_synth)


def _add_info(sub):
    p = sub.add_parser("info", help="parameter counts and per-step FLOPs of each preset",
                       description="Parameters, message size and forward+backward FLOPs per training step "
                                   "(torch.utils.flop_counter) of each preset.")
    p.add_argument("--preset", action="append", default=None,
                   help="preset to report (repeatable; default all)")
    p.add_argument("--batch-size", type=int, default=8, help="batch size of the FLOP count (default 8)")
    p.add_argument("--exact", action="store_true",
                   help="count the paper preset at the full batch (slow on CPU; default: batch 1 scaled)")
    p.add_argument("--no-flops", action="store_true", help="parameter counts only")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    p.set_defaults(func=cmd_info)


def cmd_notebooks(args) -> int:
    from .notebooks import build

    written = build(args.names or None, execute=args.execute)
    if not written:
        raise UserError(f"no notebook source in notebooks/src matches {args.names}")
    for path in written:
        print(f"{'executed' if args.execute else 'built'} {path}")
    return 0


def _add_notebooks(sub):
    p = sub.add_parser("notebooks", help="rebuild the teaching notebooks from notebooks/src",
                       description="Build notebooks/NN_*.ipynb from the percent-format sources in "
                                   "notebooks/src and, with --execute, run each in a fresh kernel so "
                                   "the stored outputs are what nbval compares against.")
    p.add_argument("names", nargs="*", help="substrings selecting notebooks (default: all)")
    p.add_argument("--execute", action="store_true",
                   help="execute and store outputs (the regression baseline)")
    p.set_defaults(func=cmd_notebooks)


def cmd_ablate(args) -> int:
    data = _check_data(_check_data(args.data, "train", args.split_file), args.split, args.split_file)
    out = _writable_dir(args.out)
    unknown = [v for v in args.variant if v not in ABLATIONS]
    if unknown:
        raise UserError(f"unknown --variant {unknown}; choose from: {', '.join(ABLATIONS)}")
    if args.steps < 1:
        raise UserError(f"--steps must be >= 1, got {args.steps}")
    if args.num_workers < 0:
        raise UserError(f"--num-workers must be >= 0, got {args.num_workers}")
    _device(args.device)
    t0 = time.perf_counter()
    try:
        result = _guarded(run_ablations, data, out, seeds=args.seeds, variants=args.variant or None,
                          base=_preset(args.preset, args.set), steps=args.steps, lr=args.lr,
                          val_split=args.split, cache_dir=args.cache_dir, device=args.device,
                          progress=_progress(args), split_file=args.split_file, num_workers=args.num_workers,
                          retrain=args.retrain)
    except RecipeMismatchError as e:
        raise UserError(_first_line(e)) from None
    print((out / "ablation.md").read_text())
    print(f"tables: {', '.join(result['files'])}\ncheckpoints: {out / 'checkpoints'}\n"
          f"total time {time.perf_counter() - t0:.0f} s")
    return 0


def _twin_checkpoint(path) -> Path | None:
    """--ego-only-ckpt, else the shipped ego-only twin where it exists; None when there is neither."""
    from .notebooks import checkpoint_path

    if path is not None:
        return Path(path)
    shipped = checkpoint_path(EGO_TWIN)
    return shipped if shipped.is_file() else None


def _drive_checkpoint(path, flag: str) -> Path:
    """A checkpoint for ``drive`` that exists and loads; else a one-line UserError naming it and ``flag``."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{flag} {p}: checkpoint does not exist; pass a best.pt or last.pt written by train")
    try:
        load_checkpoint(p)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(f"{flag} {p}: {_first_line(e)}") from None
    return p


def cmd_drive(args) -> int:
    from .closedloop import TAKEOVER_S, default_policies, run_table
    from .data.synth.options import parse_options
    from .notebooks import checkpoint_path

    ckpt = _drive_checkpoint(args.ckpt or checkpoint_path(), "--ckpt")
    twin = _twin_checkpoint(args.ego_only_ckpt)
    ego_only = _drive_checkpoint(twin, "--ego-only-ckpt") if twin else None
    for name in ("episodes", "workers"):
        if getattr(args, name) < 1:
            raise UserError(f"--{name} must be at least 1, got {getattr(args, name)}")
    if not args.duration >= 2 * TAKEOVER_S:
        raise UserError(f"--duration must be at least {2 * TAKEOVER_S:g} s, got {args.duration}")
    if args.reset_every is not None and not (args.reset_every > 0 and (2 * args.reset_every).is_integer()):
        raise UserError(f"--reset-every must be a positive multiple of 0.5 s, got {args.reset_every}")
    out = _writable_dir(args.out)
    _device(args.device)
    try:
        options = parse_options(args.option)
    except ValueError as e:
        raise UserError(_first_line(e)) from None
    t0 = time.perf_counter()
    policies = _guarded(default_policies, ckpt, ego_only, device=args.device, plan=args.plan)
    result = _guarded(run_table, policies, episodes=args.episodes, seed=args.seed, duration=args.duration,
                      options=options, out_dir=out, replay=not args.no_replay, workers=args.workers,
                      progress=_progress(args) is not False, controller=args.controller,
                      reset_every=args.reset_every, keyframes=args.keyframe_log)
    print(result["markdown"])
    if ego_only is None:
        print(f"(no --ego-only-ckpt and no {checkpoint_path(EGO_TWIN)}: the ego-only twin row is left out)")
    if "replay" in result:
        print(f"replay of scene {result['replay']['scene']} (outcome gap {result['replay']['gap']:.2f})")
    if args.json:
        Path(args.json).write_text((out / "closed_loop.json").read_text())
    print(f"files: {', '.join(result['files'] + ([args.json] if args.json else []))}\n"
          f"total time {time.perf_counter() - t0:.0f} s")
    return 0


def _add_drive(sub):
    p = sub.add_parser("drive", help="closed-loop driving in the simulator: the model drives, traffic reacts",
                       description="Replace the ego's expert with a policy on held-out simulator scenes and "
                                   "let the traffic react: the model with and without the roadside message, "
                                   "the ego-only twin, constant velocity and the privileged expert, one "
                                   "20 s episode each per scene. Writes closed_loop.md/.json (collision, "
                                   "off-road, route completion, time to clear the junction, progress, jerk, "
                                   "lateral acceleration, open-loop L2; 95% bootstrap intervals over "
                                   "episodes) and a BEV replay GIF of the scene where the message changes "
                                   "the outcome most.")
    p.add_argument("--ckpt", default=None,
                   help="checkpoint of the model rows (default: data_samples/checkpoints/lite_default.pt "
                        "or $V2XWAM_CHECKPOINT)")
    p.add_argument("--ego-only-ckpt", default=None,
                   help="checkpoint of the ego-only twin (use_infra=false) for its row "
                        f"(default: data_samples/checkpoints/{EGO_TWIN} where it exists, else that row "
                        "is left out)")
    p.add_argument("--episodes", type=int, default=24,
                   help="held-out scenes, one episode per policy each (default 24: three of every junction "
                        "kind x command)")
    p.add_argument("--seed", type=int, default=101,
                   help="synth seed of the held-out scenes (default 101; training used 0, 1 and 11)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds per episode (default 20)")
    p.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                   help="simulator setting of the scenes (a SynthOptions field, as in synth --option); "
                        "repeatable")
    p.add_argument("--workers", type=int, default=1,
                   help="processes running scenes in parallel, one thread each (default 1)")
    p.add_argument("--controller", choices=("waypoint", "pursuit"), default="waypoint",
                   help="how every policy but the privileged expert follows its plan: waypoint (the first "
                        "waypoint's arc, held for 0.5 s; default) or pursuit (pure pursuit and a speed loop "
                        "at 10 Hz, jerk-limited)")
    p.add_argument("--plan", choices=("refined", "prelim"), default="refined",
                   help="which plan the model rows drive: the refined one (default) or the preliminary P^(0)")
    p.add_argument("--reset-every", type=float, default=None, metavar="SECONDS",
                   help="put the ego back onto the logged state every SECONDS (a multiple of 0.5) to "
                        "measure how errors compound (default: never)")
    p.add_argument("--keyframe-log", action="store_true",
                   help="store every episode's keyframe log (mode index, rho, first waypoint, speed, "
                        "command) in closed_loop.json")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N for the models (default: CPU)")
    p.add_argument("--out", default="runs/drive", help="output folder (default: runs/drive)")
    p.add_argument("--json", default=None, help="also copy the results JSON to this file")
    p.add_argument("--no-replay", action="store_true", help="skip the BEV replay GIF and PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (also: TQDM_DISABLE=1)")
    p.set_defaults(func=cmd_drive)


def _add_ablate(sub):
    p = sub.add_parser("ablate", help="retrain the Table 4 ablations and write their table",
                       description="Retrain the full model and the six Table 4 variants (paper Sec. 4.4) "
                                   "with identical data, seeds, step budget and optimizer, score each on the "
                                   "validation split, and write ablation.md / ablation.json (mean and "
                                   "half-range over seeds) and float16 checkpoints. Finished runs are "
                                   "kept, so an interrupted suite resumes; a run is reused only when its "
                                   "recorded recipe (steps, batch, lr, data, split, seed, variant, model "
                                   "and library version) is the one requested.")
    _common(p, data_required=True)
    _model_opts(p)
    p.add_argument("--out", default="runs/ablate", help="output folder (default: runs/ablate)")
    p.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS),
                   help=f"seeds, one run each per variant (default {' '.join(map(str, DEFAULT_SEEDS))})")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"training steps per run, batch 8 (default {DEFAULT_STEPS}: about 28 min of the lite "
                        "model on 2 CPU cores; the 21 runs take about 10 hours and resume)")
    p.add_argument("--lr", type=float, default=DEFAULT_LR, help=f"base learning rate (default {DEFAULT_LR})")
    p.add_argument("--split", default="val", help="split every variant is scored on (default: val)")
    p.add_argument("--num-workers", type=int, default=0,
                   help="DataLoader processes per run (default 0; they only read samples: the training "
                        "is the same for any number)")
    p.add_argument("--variant", action="append", default=[], metavar="NAME",
                   help=f"only this Table 4 row (repeatable; default all: {'; '.join(ABLATIONS)})")
    p.add_argument("--retrain", action="store_true",
                   help="train anew, replacing them, the runs in --out made with another recipe or recording "
                        "none (default: stop and name them); runs of the requested recipe are still reused")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (also: TQDM_DISABLE=1)")
    p.set_defaults(func=cmd_ablate)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="v2xwam-lite", description="V2X-WAM lite: train, evaluate and inspect the model.")
    sub = parser.add_subparsers(dest="command", required=True,
                                metavar="{demo,train,evaluate,synth,info,notebooks,ablate,drive}",
                                parser_class=_Parser)
    for add in (_add_demo, _add_train, _add_evaluate, _add_synth, _add_info, _add_notebooks, _add_ablate,
                _add_drive):
        add(sub)
    return parser


def main(argv=None) -> int:
    """Entry point of ``python -m v2xwam_lite`` and ``v2xwam-lite``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        if os.environ.get("V2XWAM_DEBUG"):
            raise
        sys.stderr.write(f"error: {e}\n")
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
