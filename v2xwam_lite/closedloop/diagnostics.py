"""Closed-loop diagnostics: rows and figures that separate what the controller, the model and the data cost.

Each function gives one row (a dict of episode metrics) or one figure of the closed-loop output:

* :func:`noisy_log_row`: the logged expert's plan replayed with noise on the executed waypoints,
  its size a parameter (matched by the caller to the model's open-loop error at each step), through
  a chosen controller: what tracking a plan of that accuracy costs, with no model involved.
* :func:`plan_choice_policies`: the model driving its preliminary plan P^(0) beside its refined plan,
  as two rows of one table (``ModelPolicy(plan="prelim" | "refined")``).
* :func:`copycat_policies`: the copycat probe, the model as built, with the ego's acceleration and
  yaw-rate inputs zeroed, and with left and right commands swapped (:func:`~.policies.probe_inputs`).
  A model that copies the ego's past motion barely changes when the command flips.
* :func:`keyframe_log_figure`: an episode's keyframe log (mode index, rho, first waypoint, speed,
  command) against time, where mode flips and a slowing ratchet show.
* :func:`compounding_rows`: one policy driven with the ego put back onto the log every N seconds,
  one row per N: how the distance from the log grows with N.
"""
from __future__ import annotations

import numpy as np

from ..config import ModelConfig
from ..data.synth.expert import Recording
from ..data.synth.traffic import Scene
from .episode import Policy, run_episode
from .policies import LogReplayPolicy, ModelPolicy


def noisy_log_row(scene: Scene, logged: Recording, seed: int, noise_m, controller: str = "waypoint",
                  duration: float | None = None, noise_seed: int = 0) -> dict:
    """Metrics of the log replayed with noise of mean size ``noise_m`` on its waypoints (one row).

    Args:
        scene, logged: from :func:`~.sim.initial_scene`. seed: the scene's synth seed.
        noise_m: metres, a number or one per plan step (e.g. a model's open-loop L2 at 0.5, 1, .. s).
        controller: the controller that tracks the noisy plans. duration: seconds of scene clock.
    Returns:
        dict: name, controller, noise_m (per step), and the episode metrics.
    """
    policy = LogReplayPolicy(logged, noise_m=noise_m, noise_seed=noise_seed)
    ep = run_episode(scene, policy, seed=seed, logged=logged, duration=duration, controller=controller)
    noise = np.broadcast_to(np.asarray(noise_m, dtype=np.float64), (policy.horizon,))
    return {"name": "log replay with noise", "controller": controller,
            "noise_m": [float(v) for v in noise], **ep.metrics}


def plan_choice_policies(model, cfg: ModelConfig, name: str = "V2X-WAM", drop_message: bool = False) -> list:
    """Two rows for one table: the model driving its refined plan and its preliminary plan P^(0)."""
    return [ModelPolicy(model, cfg, f"{name} (refined plan)", drop_message, plan="refined"),
            ModelPolicy(model, cfg, f"{name} (preliminary plan)", drop_message, plan="prelim")]


def copycat_policies(model, cfg: ModelConfig, name: str = "V2X-WAM", plan: str = "refined") -> list:
    """The copycat probe's rows: as built, ego acceleration and yaw rate zeroed, left and right swapped."""
    return [ModelPolicy(model, cfg, name, plan=plan),
            ModelPolicy(model, cfg, f"{name} (ego acceleration, yaw rate zeroed)", plan=plan,
                        zero_dynamics=True),
            ModelPolicy(model, cfg, f"{name} (left, right swapped)", plan=plan, swap_turns=True)]


def compounding_rows(scene: Scene, logged: Recording, policy: Policy, seed: int, every=(1.0, 2.0, 4.0),
                     controller: str = "waypoint", duration: float | None = None) -> list[dict]:
    """One row per reset period N (s, multiples of 0.5): the policy's episode reset onto the log every N s.

    Returns:
        list of dicts: reset_every_s, resets, drift_m (mean distance from the log just before a
        reset), drift_max_m, and the episode's other metrics.
    """
    rows = []
    for n in every:
        ep = run_episode(scene, policy, seed=seed, logged=logged, duration=duration, controller=controller,
                         reset_every=n)
        rows.append({"name": policy.name, "controller": controller, **ep.metrics})
    return rows


def keyframe_log_figure(keyframes: list[dict], title: str | None = None):
    """Speed, rho of the chosen mode, mode index and the first waypoint of every keyframe, against time.

    Args:
        keyframes: ``Episode.keyframes`` (or a stored table's ``keyframes`` entry of one policy).
    Returns:
        the matplotlib Figure (4 panels sharing the time axis; the command is written over the first).
    """
    import matplotlib.pyplot as plt

    if not keyframes:
        raise ValueError("keyframe_log_figure: the keyframe log is empty (the policy never planned)")
    t = np.array([k["t"] for k in keyframes])

    def series(key):
        return np.array([np.nan if k.get(key) is None else float(k[key]) for k in keyframes])

    wp = np.array([k["first_waypoint"] for k in keyframes], dtype=np.float64)    # (K, 2)
    fig, axes = plt.subplots(4, 1, figsize=(6.0, 6.4), sharex=True)
    axes[0].plot(t, series("speed"), "o-", ms=3)
    axes[0].set_ylabel("speed (m/s)")
    axes[1].plot(t, series("rho"), "o-", ms=3, color="tab:purple")
    axes[1].set_ylabel("rho")
    axes[2].step(t, series("mode_index"), where="post", color="tab:green")
    axes[2].set_ylabel("mode")
    axes[3].plot(t, wp[:, 0], "o-", ms=3, label="x (forward)")
    axes[3].plot(t, wp[:, 1], "o-", ms=3, label="y (left)")
    axes[3].set_ylabel("1st waypoint (m)")
    axes[3].set_xlabel("scene time (s)")
    axes[3].legend(fontsize=7, loc="best")
    commands = [k.get("command") for k in keyframes]
    changes = [i for i, c in enumerate(commands) if i == 0 or c != commands[i - 1]]
    for i in changes:
        if commands[i] is not None:
            axes[0].annotate(commands[i], (t[i], axes[0].get_ylim()[1]), fontsize=7, va="top")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    return fig
