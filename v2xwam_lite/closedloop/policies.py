"""The closed loop's driving policies: the model, constant velocity, the privileged expert, the log.

Each answers :meth:`~v2xwam_lite.closedloop.episode.Policy.plan` at every keyframe after the takeover
with a :class:`~v2xwam_lite.closedloop.episode.Plan` in the current ego-LiDAR frame, and
``open_loop`` on a collated batch of logged samples (the table's open-loop L2):

* :class:`ModelPolicy`: the refined plan ``traj`` of a checkpoint; ``drop_message`` builds the input
  of a vehicle frame without an infrastructure partner, as the ``drop`` fault does.
* :class:`ConstantVelocityPolicy`: ``baselines.constant_velocity_plan`` on the ego state the sample
  builder would compute.
* :class:`ExpertPolicy`: the simulator's privileged expert (it reacts to every actor's true state):
  the ceiling.
* :class:`LogReplayPolicy`: the logged expert's future as the plan; a check of the controller.
  ``noise_m`` adds noise to it (:func:`noisy_waypoints`): what the controller alone costs a plan
  whose error at every step matches a model's open-loop error there.

Diagnostic options of :class:`ModelPolicy`: ``plan="prelim"`` drives the preliminary plan P^(0)
(``traj_prelim``) instead of the refined one; the copycat probe ``zero_dynamics`` zeroes the ego's
acceleration and yaw-rate inputs (``ego_state`` entries ax, ay, yaw rate of the batch contract) and
``swap_turns`` swaps the left and right commands (:func:`probe_inputs`).

:func:`default_policies` gives the rows of the closed-loop table.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..baselines import constant_velocity_plan
from ..config import ModelConfig
from ..contract import COMMANDS
from ..data.samples import collate, ego_state_from_poses
from ..data.synth.expert import Recording
from ..data.synth.options import FRAME_DT
from ..data.synth.rig import ego_lidar_pose
from ..evaluate import model_from_checkpoint
from .episode import Episode, Plan, Policy
from .sim import PLAN_DT


class ExpertPolicy(Policy):
    """The privileged expert of the simulator (reacts to every actor's true state): the ceiling."""

    name = "privileged expert"
    expert = True

    def open_loop(self, batch: dict, gt: torch.Tensor) -> torch.Tensor:
        return gt                                     # the log is the expert's own plan


class ConstantVelocityPolicy(Policy):
    """``baselines.constant_velocity_plan`` on the ego state the sample builder computes.

    The ego state is :func:`~v2xwam_lite.data.samples.ego_state_from_poses` of the ego-LiDAR poses
    1 s and 0.5 s ago and now, in the current ego frame (the builder's ``state`` frames).
    """

    name = "constant velocity"

    def __init__(self, cfg: ModelConfig | None = None):
        self.cfg = cfg or ModelConfig.lite()

    def plan(self, episode: Episode) -> Plan:
        w, k, stride = episode.world, episode.k, int(round(PLAN_DT / FRAME_DT))
        now = w.lidar_to_local(k).inverse()
        past = [now @ w.lidar_to_local(max(k - j * stride, 0)) for j in (2, 1, 0)]
        state = ego_state_from_poses([-2 * PLAN_DT, -PLAN_DT, 0.0], [p.t[:2] for p in past],
                                     [p.yaw for p in past])
        return Plan(self.open_loop({"ego_state": torch.from_numpy(state)[None]}, None)[0].numpy())

    def open_loop(self, batch: dict, gt) -> torch.Tensor:
        return constant_velocity_plan(batch, self.cfg)["traj"]


def noisy_waypoints(traj: np.ndarray, noise_m, rng: np.random.Generator) -> np.ndarray:
    """``traj`` (T, 2) plus independent Gaussian noise whose mean norm at step tau is ``noise_m[tau]``.

    A 2-D isotropic Gaussian of per-axis standard deviation sigma has mean norm sigma sqrt(pi / 2),
    so sigma = noise_m sqrt(2 / pi): the mean L2 of the noisy plan to the clean one is ``noise_m``.

    Args:
        noise_m: metres, a number (every step) or (T,) per step.
    """
    traj = np.asarray(traj, dtype=np.float64)
    size = np.broadcast_to(np.asarray(noise_m, dtype=np.float64), (len(traj),))
    if (size < 0).any() or not np.isfinite(size).all():
        raise ValueError(f"noise_m must be finite and >= 0, got {noise_m!r}")
    return traj + rng.normal(size=traj.shape) * (size * math.sqrt(2.0 / math.pi))[:, None]


class LogReplayPolicy(Policy):
    """The logged expert's future ego-LiDAR positions, in the current ego frame, as the plan.

    ``noise_m`` (metres, a number or one per plan step): add :func:`noisy_waypoints` noise of that
    mean size, drawn from ``noise_seed`` and the step index, so an episode is reproducible.
    """

    name = "log replay"

    def __init__(self, logged: Recording, horizon: int = 10, noise_m=None, noise_seed: int = 0):
        self.logged, self.horizon = logged, horizon
        self.noise_m, self.noise_seed = noise_m, noise_seed
        if noise_m is not None:
            noisy_waypoints(np.zeros((horizon, 2)), noise_m, np.random.default_rng(0))   # checks it

    def plan(self, episode: Episode) -> Plan:
        w, t = episode.world, episode.t
        now = w.lidar_to_local(episode.k).inverse()
        pts = []
        for tau in range(1, self.horizon + 1):
            x, y, yaw, _ = self.logged.state(t + tau * PLAN_DT)
            pts.append((now @ ego_lidar_pose(x[0], y[0], yaw[0], w.scene.junction.opt)).t[:2])
        if self.noise_m is None:
            return Plan(np.array(pts))
        rng = np.random.default_rng([self.noise_seed, episode.k])
        return Plan(noisy_waypoints(np.array(pts), self.noise_m, rng))


PLANS = {"refined": "traj", "prelim": "traj_prelim"}     # ModelPolicy(plan=...) -> the output it drives
_LEFT, _RIGHT = COMMANDS.index("left"), COMMANDS.index("right")


def probe_inputs(batch: dict, zero_dynamics: bool = False, swap_turns: bool = False) -> dict:
    """The copycat probe's inputs: a copy of ``batch`` with its ego dynamics zeroed and/or turns swapped.

    ``zero_dynamics``: ``ego_state`` entries 2, 3, 4 (ax, ay, yaw rate) set to 0; the velocity stays.
    ``swap_turns``: ``command`` left <-> right; follow and stop stay. Works on one sample or a batch.
    """
    out = dict(batch)
    if zero_dynamics:
        state = batch["ego_state"].clone()
        state[..., 2:5] = 0.0
        out["ego_state"] = state
    if swap_turns:
        c = batch["command"]
        out["command"] = torch.where(c == _LEFT, torch.full_like(c, _RIGHT),
                                     torch.where(c == _RIGHT, torch.full_like(c, _LEFT), c))
    return out


class ModelPolicy(Policy):
    """The refined plan ``traj`` of a V2X-WAM checkpoint, fed the batch built from the episode's files.

    ``drop_message``: the roadside message never arrives (the input of a vehicle frame without an
    infrastructure partner: zero roadside inputs, ``infra_valid`` False). ``plan``: "refined" (the
    default, ``traj``) or "prelim" (the preliminary plan ``traj_prelim``). ``zero_dynamics`` and
    ``swap_turns``: the copycat probe (:func:`probe_inputs`), in closed and open loop alike.
    """

    needs_sensors = True

    def __init__(self, model, cfg: ModelConfig, name: str, drop_message: bool = False, plan: str = "refined",
                 zero_dynamics: bool = False, swap_turns: bool = False):
        if plan not in PLANS:
            raise ValueError(f"ModelPolicy {name!r}: plan must be one of {', '.join(PLANS)}, got {plan!r}")
        self.model, self.cfg, self.name, self.drop_message = model, cfg, name, drop_message
        self.plan_key, self.zero_dynamics, self.swap_turns = PLANS[plan], zero_dynamics, swap_turns

    @staticmethod
    def from_checkpoint(path, name: str, drop_message: bool = False, device=None,
                        plan: str = "refined") -> ModelPolicy:
        if not Path(path).is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist (policy {name!r})")
        model, cfg = model_from_checkpoint(path, device=device)
        return ModelPolicy(model, cfg, name, drop_message, plan=plan)

    def _probed(self, batch: dict) -> dict:
        if not (self.zero_dynamics or self.swap_turns):
            return batch
        return probe_inputs(batch, self.zero_dynamics, self.swap_turns)

    @torch.no_grad()
    def _forward(self, batch: dict) -> dict:
        dev = next(self.model.parameters()).device
        return self.model({k: v.to(dev) for k, v in batch.items() if isinstance(v, torch.Tensor)})

    def plan(self, episode: Episode) -> Plan:
        inputs = episode.dataset(self.cfg).latest(self.drop_message)
        batch = self._probed(collate([inputs]))
        out = self._forward(batch)
        occ = out["occ"][0, :6].amax(0).float().cpu().numpy()                 # (X, Y) next 3 s
        k = int(out["mode_index"][0])
        info = {"mode_index": k, "rho": float(out["rho"][0, k]),
                "command": COMMANDS[int(batch["command"][0])]}
        return Plan(out[self.plan_key][0].float().cpu().numpy(), occ, inputs["drivable"][0].numpy(), info)

    def open_loop(self, batch: dict, gt) -> torch.Tensor:
        return self._forward(self._probed(batch))[self.plan_key].float().cpu()



def default_policies(ckpt, ego_only_ckpt=None, device=None, plan: str = "refined") -> list[Policy]:
    """The table's rows: the model with and without the message, the ego-only twin (when given),
    constant velocity, the privileged expert. ``plan``: which plan the model rows drive ("refined",
    the default, or "prelim")."""
    full = ModelPolicy.from_checkpoint(ckpt, "V2X-WAM (message)", device=device, plan=plan)
    dropped = ModelPolicy(full.model, full.cfg, "V2X-WAM (message dropped)", drop_message=True, plan=plan)
    rows = [full, dropped]
    if ego_only_ckpt is not None:
        rows.append(ModelPolicy.from_checkpoint(ego_only_ckpt, "ego-only twin", device=device, plan=plan))
    return rows + [ConstantVelocityPolicy(full.cfg), ExpertPolicy()]
