"""The closed-loop table: every policy drives the same held-out scenes; open-loop L2 beside it; the replay.

:func:`run_scene` drives one scene with every policy (:func:`~v2xwam_lite.closedloop.episode.run_episode`)
and scores the same policies open loop on that scene's logged expert run (:func:`open_loop_l2`).

Aggregation (:func:`run_table`): each row's per-episode values are averaged, with a seeded 95 %
percentile bootstrap interval over episodes (:func:`~v2xwam_lite.metrics.stats.bootstrap_ci`); open-loop
L2 (avg of 1, 2, 3 s) of the same policies on the same scenes' logged expert runs is reported beside
them, and the first model row is compared with every other model row by paired differences over the
same scenes (:func:`differences`); every policy is also compared with constant velocity the same way
(``differences_vs_cv``), and the table is given per route command (:func:`by_command`).

Options a table is made with (all recorded in it): the controller every policy row goes through
(``controller``: "waypoint", the default, or "pursuit", :mod:`.control`; the privileged expert is
the simulator's own driver and bypasses it by design), ``reset_every`` (the ego put back onto the
log every N seconds, :func:`~v2xwam_lite.closedloop.episode.run_episode`) and ``keyframes`` (each
episode's keyframe log stored in its scene's entry).

Reproducibility: the plans feed back into the next input, so a difference in the last bits of one
forward pass grows into centimetres of trajectory. Every scene therefore runs with the same torch
thread count, :data:`EPISODE_THREADS` unless told otherwise, whether the scenes run one after the
other in this process or in worker processes; the table records that count, the controller
(:func:`~v2xwam_lite.closedloop.sim.controller_settings`) and the re-planning rate it ran with.
"""
from __future__ import annotations

import multiprocessing
import shutil
import tempfile
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..config import ModelConfig
from ..data.samples import CONFIG_FIELDS, SPDDataset, collate
from ..data.synth.options import FRAME_DT, KEYFRAME_STRIDE, make_options
from ..metrics import L2Accumulator
from ..metrics.stats import bootstrap_ci
from ..report import markdown_table, write_report_files
from ..viz import closed_loop_frame_figure, save_replay_gif
from .episode import Policy, run_episode
from .policies import ConstantVelocityPolicy, ExpertPolicy, ModelPolicy
from .sim import EPISODE_S, HELD_OUT_SEED, TAKEOVER_S, controller_settings, initial_scene

EPISODE_THREADS = 1          # torch threads of every episode, in this process or in a worker
REPLAN_HZ = 1.0 / (KEYFRAME_STRIDE * FRAME_DT)   # a new plan at every 2 Hz keyframe


def _check_threads(n) -> int:
    """``n`` as an int when it is a whole number >= 1; else a ValueError naming it."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"threads (torch threads per episode) must be a whole number >= 1, got {n!r}")
    return int(n)


@contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch threads, then restore the count it found."""
    n = _check_threads(n)
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)


# --------------------------------------------------------------------------- open-loop L2 on the log
def _input_config(policies: list[Policy]) -> ModelConfig:
    """The input geometry every policy reads (the models' configs must agree on it)."""
    cfgs = [p.cfg for p in policies if isinstance(p, ModelPolicy)]
    cfgs += [p.cfg for p in policies if isinstance(p, ConstantVelocityPolicy)]
    cfg = cfgs[0] if cfgs else ModelConfig.lite()
    keys = CONFIG_FIELDS
    for p in policies:
        if isinstance(p, ModelPolicy) and any(getattr(p.cfg, k) != getattr(cfg, k) for k in keys):
            raise ValueError(f"policy {p.name!r}: its model reads other inputs ({', '.join(keys)}) than "
                             f"{policies[0].name!r}; run it in a table of its own")
    return cfg


def open_loop_l2(folder, policies: list[Policy], batch_size: int = 16) -> dict[str, float]:
    """Open-loop avg L2 (1, 2, 3 s; metres) of each policy on every sample of a logged SPD folder.

    Every sample (H history and T future keyframes) is built by the ordinary sample builder; the
    target is the logged future (``traj``). A ``drop_message`` model gets the same samples without
    their infrastructure partner.
    """
    cfg = _input_config(policies)
    ds = SPDDataset.from_config(cfg, folder, "all", verbose=False)
    acc = {p.name: L2Accumulator(dt=cfg.step_dt) for p in policies}
    drop = any(getattr(p, "drop_message", False) for p in policies)
    for i in range(0, len(ds.specs), batch_size):
        specs = ds.specs[i:i + batch_size]
        gt = torch.tensor(np.array([[ds.to_ego(sp, f).t[:2] for f in sp.future] for sp in specs]),
                          dtype=torch.float32)                                  # (B, T, 2)
        full = collate([ds.build_inputs(sp) for sp in specs])
        dropped = collate([ds.build_inputs(replace(sp, infra=None)) for sp in specs]) if drop else None
        for p in policies:
            batch = dropped if getattr(p, "drop_message", False) else full
            acc[p.name].update(p.open_loop(batch, gt), gt)
    return {name: float(a.compute()["avg"]) for name, a in acc.items()}


# --------------------------------------------------------------------------- the table
METRICS = (("collision", "collision %", 100.0), ("offroad", "off-road %", 100.0),
           ("route_completion", "route completion %", 100.0), ("cleared", "junction cleared %", 100.0),
           ("time_to_clear_s", "time to clear (s)", 1.0), ("progress_m", "progress (m)", 1.0),
           ("max_jerk", "max abs jerk (m/s^3)", 1.0), ("max_lat_acc", "max abs lat. acc. (m/s^2)", 1.0),
           ("open_loop_l2", "open-loop L2 avg (m)", 1.0),
           # added later: results written before them lack these keys, and every function skips them there
           ("collision_at_fault", "at-fault collision %", 100.0),
           ("collision_not_at_fault", "not-at-fault collision %", 100.0),
           ("route_completed", "routes completed %", 100.0),
           ("progress_on_route_m", "progress on route (m)", 1.0))
COUNTED = ("collision_at_fault", "collision_not_at_fault", "route_completed")   # a count beside the %
BY_COMMAND = ("collision_at_fault", "route_completed", "route_completion", "progress_on_route_m", "offroad")


def run_scene(index: int, policies: list[Policy], seed: int = HELD_OUT_SEED, duration: float = EPISODE_S,
              options: dict | None = None, threads: int = EPISODE_THREADS, controller: str = "waypoint",
              reset_every: float | None = None, keyframes: bool = False) -> dict:
    """Every policy's episode on scene ``index``, and their open-loop L2 on its logged expert run.

    All of it runs with ``threads`` torch threads (:func:`torch_threads`), in whichever process.
    ``controller`` and ``reset_every`` go to every non-expert episode (:func:`run_episode`).

    Returns:
        dict: scene, command, route, junction, threads (the torch thread count it ran with), and
        rows: policy name -> episode metrics plus ``open_loop_l2``; with ``keyframes`` also
        keyframes: policy name -> the episode's keyframe log.
    """
    with torch_threads(threads):
        scene, logged, _ = initial_scene(seed, index, duration, make_options(**(options or {})))
        tmp = Path(tempfile.mkdtemp(prefix="v2xwam_log_"))
        try:
            log = run_episode(scene, ExpertPolicy(), seed=seed, logged=logged, folder=tmp / "log",
                              write_sensors=True)
            l2 = open_loop_l2(tmp / "log", policies)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        rows, logs = {}, {}
        for p in policies:
            ep = log if p.expert else run_episode(scene, p, seed=seed, logged=logged, controller=controller,
                                                  reset_every=reset_every)
            rows[p.name] = {**ep.metrics, "open_loop_l2": l2[p.name]}
            logs[p.name] = ep.keyframes
        ran_with = torch.get_num_threads()
    out = {"scene": index, "command": scene.command, "route": scene.variant, "junction": scene.junction.kind,
           "threads": ran_with, "rows": rows}
    return {**out, "keyframes": logs} if keyframes else out


def _present(scenes: list[dict], names: list[str]) -> list[tuple[str, str, float]]:
    """The METRICS entries every row of every scene has (results written earlier lack the later keys)."""
    return [m for m in METRICS if all(m[0] in r["rows"][n] for r in scenes for n in names)]


def aggregate(scenes: list[dict], names: list[str], seed: int = 0) -> dict:
    """Per row and metric: mean, 95 % bootstrap interval over episodes, and the episodes counted.

    Metrics some row of some scene lacks (results written before they were added) are left out; the
    :data:`COUNTED` ones (at-fault and not-at-fault collisions, routes completed) also give ``count``,
    the number of episodes where they hold.
    """
    out = {}
    present = _present(scenes, names)
    for name in names:
        out[name] = {}
        for key, _, scale in present:
            vals = [r["rows"][name][key] for r in scenes]
            vals = [None if v is None else scale * float(v) for v in vals]
            mean, lo, hi = bootstrap_ci(vals, seed=seed)
            out[name][key] = {"mean": mean, "lo": lo, "hi": hi, "n": sum(v is not None for v in vals)}
            if key in COUNTED:
                out[name][key]["count"] = int(sum(bool(r["rows"][name][key]) for r in scenes))
    return out


def by_command(scenes: list[dict], names: list[str], seed: int = 0) -> dict:
    """:func:`aggregate` over the scenes of each route command (follow, left, right, ..., as they occur).

    Returns:
        {command: {"episodes": n, "table": aggregate of those scenes}}.
    """
    commands = list(dict.fromkeys(r["command"] for r in scenes))
    return {c: {"episodes": sum(r["command"] == c for r in scenes),
                "table": aggregate([r for r in scenes if r["command"] == c], names, seed)} for c in commands}


def differences(scenes: list[dict], pairs: list[tuple[str, str]], seed: int = 0) -> dict:
    """Paired per-episode differences ``a - b`` of every metric, with a bootstrap interval.

    The two policies of a pair drove the same scenes, so each scene gives one difference (where
    both values are defined); the interval is :func:`bootstrap_ci`'s over those differences, which
    is narrower than comparing the two rows' own intervals when the scenes vary more than the
    policies do.

    Returns:
        {"a - b": {metric: {"mean", "lo", "hi", "n"}}} in the units of :func:`aggregate`.
    """
    out = {}
    for a, b in pairs:
        out[f"{a} - {b}"] = {}
        for key, _, scale in _present(scenes, [a, b]):
            vals = [None if r["rows"][a][key] is None or r["rows"][b][key] is None
                    else scale * (float(r["rows"][a][key]) - float(r["rows"][b][key])) for r in scenes]
            mean, lo, hi = bootstrap_ci(vals, seed=seed)
            out[f"{a} - {b}"][key] = {"mean": mean, "lo": lo, "hi": hi, "n": sum(v is not None for v in vals)}
    return out


def table_markdown(result: dict) -> str:
    """The closed-loop table (mean [95 % bootstrap interval]) as Markdown, then the paired differences."""
    cell = "{mean:.1f} [{lo:.1f}, {hi:.1f}]"
    intro = (f"Closed loop, {result['episodes']} held-out scenes (synth seed {result['seed']}, "
             f"{result['duration_s']:g} s, policy from {TAKEOVER_S} s); mean [95 % bootstrap interval "
             "over episodes]; time to clear over the episodes that cleared.")
    first = next(iter(result["table"].values()))
    cols = [m for m in METRICS if m[0] in first]            # a table written earlier lacks the later keys
    rows = [[name] + [cell.format(**row[k]) if row[k]["n"] else "-" for k, _, _ in cols]
            for name, row in result["table"].items()]
    diffs = {**(result.get("differences") or {}), **(result.get("differences_vs_cv") or {})}
    if diffs:
        rows.append("*paired differences over the same scenes (mean [95 % bootstrap interval])*")
        rows += [[name] + [cell.format(**row[k]) if row.get(k, {}).get("n") else "-" for k, _, _ in cols]
                 for name, row in diffs.items()]
    text = intro + "\n\n" + markdown_table(["policy"] + [label for _, label, _ in cols], rows)
    if result.get("by_command"):
        labels = dict((k, label) for k, label, _ in METRICS)
        keys = [k for k in BY_COMMAND if k in first]
        per = [[f"{name} ({command}, {part['episodes']})"]
               + [cell.format(**part["table"][name][k]) if part["table"][name][k]["n"] else "-" for k in keys]
               for command, part in result["by_command"].items() for name in part["table"]]
        text += ("\n\nPer route command (policy (command, episodes)):\n\n"
                 + markdown_table(["policy"] + [labels[k] for k in keys], per))
    if "threads" in result:                                      # what the episodes ran with
        c, n = result["controller"], result["threads"]
        if c.get("name", "waypoint") == "waypoint":
            how = (f"the ego follows the first waypoint of each plan ({c['law']}: constant-curvature arc at "
                   f"constant acceleration, ")
        else:
            how = (f"every policy but the privileged expert tracks each plan with {c['law']} (pure pursuit "
                   f"{c['lookahead_s']:g} s ahead, within {c['lookahead_min_m']:g}-"
                   f"{c['lookahead_max_m']:g} m, "
                   f"and a speed loop, jerk within {c['jerk_max_mps3']:g} m/s^3, at every {c['step_s']:g} s "
                   "step; ")
        text += (f"\n\nEvery episode ran with {n} torch thread{'' if n == 1 else 's'}; {how}"
                 f"{c['max_steer_deg']:g} deg steering lock at a {c['wheelbase_m']:g} m wheelbase, braking "
                 f"to {c['a_min_mps2']:g} m/s^2), re-planning at {result['replan_hz']:g} Hz.")
    if result.get("reset_every_s") is not None:
        text += (f" The ego was put back onto the logged state every {result['reset_every_s']:g} s "
                 "(the privileged expert drives the log itself).")
    return text


def _scene_jobs(indices, policies, seed, duration, options, workers: int, threads: int = EPISODE_THREADS,
                controller: str = "waypoint", reset_every: float | None = None, keyframes: bool = False):
    """Per-scene results in order; ``workers`` > 1 runs scenes in that many processes.

    Either way every scene runs with ``threads`` torch threads (:func:`run_scene` sets them).
    """
    if workers <= 1:
        for i in indices:
            yield run_scene(i, policies, seed, duration, options, threads, controller, reset_every, keyframes)
        return
    ctx = multiprocessing.get_context("spawn")
    n = len(indices)
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=torch.set_num_threads,
                               initargs=(threads,))
    with pool:
        yield from pool.map(run_scene, indices, [policies] * n, [seed] * n, [duration] * n, [options] * n,
                            [threads] * n, [controller] * n, [reset_every] * n, [keyframes] * n)


def run_table(policies: list[Policy], episodes: int = 24, seed: int = HELD_OUT_SEED,
              duration: float = EPISODE_S, options: dict | None = None, out_dir=None, replay: bool = True,
              workers: int = 1, progress: bool = True, threads: int = EPISODE_THREADS,
              controller: str = "waypoint", reset_every: float | None = None,
              keyframes: bool = False) -> dict:
    """Closed-loop table over scenes 0 .. episodes - 1 of ``seed``, one episode per policy and scene.

    Args:
        policies: the rows (distinct names). episodes: scenes per policy. seed: synth seed of the
            held-out scenes. duration: seconds per scene. options: SynthOptions keywords.
        out_dir: where closed_loop.json / .md (and the replay) go; None writes nothing.
        replay: write the BEV replay of the scene where the message changes the outcome most.
        workers: processes running scenes in parallel.
        threads: torch threads of every episode, with any number of workers (the same arithmetic,
            so the same episodes).
        controller: "waypoint" (default) or "pursuit", for every policy row but the expert.
        reset_every: seconds between resets of the ego onto the log (None: never).
        keyframes: store every episode's keyframe log in its scene's entry.
    Returns:
        dict: seed, episodes, duration_s, takeover_s, threads, controller
        (:func:`~v2xwam_lite.closedloop.sim.controller_settings`, with its name), replan_hz, scenes
        (per-scene rows, each with the thread count it ran with), table (:func:`aggregate`),
        differences (:func:`differences` of the first model row against every other model row),
        differences_vs_cv (every other row minus constant velocity, where that row is in the table),
        by_command (:func:`by_command`), reset_every_s (when set), markdown, files (when written),
        replay (the scene chosen, when written).
    """
    names = [p.name for p in policies]
    if len(set(names)) != len(names):
        raise ValueError(f"run_table: policy names must differ, got {names}")
    if episodes < 1:
        raise ValueError(f"run_table: episodes must be >= 1, got {episodes}")
    threads = _check_threads(threads)
    settings = controller_settings(controller)                       # a bad name fails before any episode
    scenes = []
    bar = tqdm(total=episodes, desc="drive", unit="scene", disable=not progress)
    for res in _scene_jobs(list(range(episodes)), policies, seed, duration, options, workers, threads,
                           controller, reset_every, keyframes):
        scenes.append(res)
        bar.update(1)
    bar.close()
    models = [p.name for p in policies if isinstance(p, ModelPolicy)]
    cv = ConstantVelocityPolicy.name
    vs_cv = [(n, cv) for n in names if n != cv] if cv in names else []
    result = {"seed": seed, "episodes": episodes, "duration_s": duration, "takeover_s": TAKEOVER_S,
              "threads": threads, "controller": settings, "replan_hz": REPLAN_HZ,
              "scenes": scenes, "table": aggregate(scenes, names),
              "differences": differences(scenes, [(models[0], m) for m in models[1:]]),
              "differences_vs_cv": differences(scenes, vs_cv),
              "by_command": by_command(scenes, names)}
    if reset_every is not None:
        result["reset_every_s"] = float(reset_every)
    result["markdown"] = table_markdown(result)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = []
        if replay:
            result["replay"] = write_replay(scenes, policies, out, seed, duration, options, threads,
                                            controller)
            files += result["replay"]["files"]
        written = write_report_files(out, "closed_loop", result, result["markdown"] + "\n", indent=1)
        result["files"] = [str(written["markdown"]), str(written["json"]), *files]
    return result


# --------------------------------------------------------------------------- replay
def _outcome_gap(a: dict, b: dict) -> float:
    """How differently two episodes of one scene ended: collision counts 2, off-road 1, plus the
    difference of route completion."""
    return (2.0 * abs(a["collision"] - b["collision"]) + abs(a["offroad"] - b["offroad"])
            + abs(a["route_completion"] - b["route_completion"]))


def write_replay(scenes: list[dict], policies: list[Policy], out: Path, seed: int = HELD_OUT_SEED,
                 duration: float = EPISODE_S, options: dict | None = None,
                 threads: int = EPISODE_THREADS, controller: str = "waypoint") -> dict:
    """BEV replay (GIF and PNG) of the scene where dropping the message changes the outcome most.

    Compares the first model row with the message against the first without it; without such a
    pair, the first model row alone is replayed on scene 0. The two episodes are run again with
    their frames recorded (they are deterministic, and run with the table's ``threads``) and drawn
    side by side.

    Returns:
        dict: scene, gap (:func:`_outcome_gap`, 0: no episode changed), files.
    """
    models = [p for p in policies if isinstance(p, ModelPolicy)]
    with_msg = next((p for p in models if not p.drop_message), None)
    without = next((p for p in models if p.drop_message), None)
    pair = [p for p in (with_msg, without) if p is not None] or [policies[0]]
    gaps = [_outcome_gap(r["rows"][pair[0].name], r["rows"][pair[-1].name]) for r in scenes]
    best = int(np.argmax(gaps))
    index = scenes[best]["scene"]
    scene, logged, _ = initial_scene(seed, index, duration, make_options(**(options or {})))
    panels = []
    with torch_threads(threads):
        for p in pair:
            ep = run_episode(scene, p, seed=seed, logged=logged, write_sensors=True, record_frames=True,
                             controller=controller)
            panels.append(ep.frames)
    grid = pair[0].cfg.grid if isinstance(pair[0], ModelPolicy) else ModelConfig.lite().grid
    gif, png = out / "closed_loop_replay.gif", out / "closed_loop_replay.png"
    save_replay_gif(panels, grid, gif)
    last = min(len(f) for f in panels) - 1
    closed_loop_frame_figure([f[last] for f in panels], grid).savefig(png, dpi=100)
    return {"scene": index, "gap": float(gaps[best]), "files": [str(gif), str(png)]}
