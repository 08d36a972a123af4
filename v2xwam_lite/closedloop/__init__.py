"""Closed-loop driving in the simulator: a policy drives the ego, the traffic reacts to it.

Open-loop planning scores (L2 to the logged trajectory, collisions with logged boxes) reward
imitation of the log. Here the ego's expert is replaced by a policy and the scene runs on. In short:
a held-out scene of the simulator starts as ``synthesize`` draws it; the expert drives until the
first keyframe with a full input history (1.5 s); from then on, at every 2 Hz keyframe, the policy
plans from the sensors simulated again from the executed state (through the training sample
builder), the ego follows the plan's first 0.5 s step under kinematic limits, and every other actor
reacts to the ego's true state. Each episode is scored by collision, off-road, route completion,
time to clear the junction, progress and comfort; the table averages them over scenes with
bootstrap intervals, beside the same policies' open-loop L2.

One module per part, each documenting its own:

* :mod:`.sim`: the simulation: initial scene, the ego as a free actor, the controller
  (:func:`~.sim.track_waypoint`, :class:`~.sim.KinematicLimits`), the world stepped against the
  ego, the episode's sensors and the model's input built from them;
* :mod:`.control`: the tracking controllers, ``"waypoint"`` (the default) and ``"pursuit"``
  (:class:`~.control.PursuitController`), chosen by name (:func:`~.control.make_controller`);
* :mod:`.episode`: what the loop asks of a policy (:class:`~.episode.Plan`, :class:`~.episode.Policy`),
  one episode (:func:`~.episode.run_episode`), its replay frames and every metric of an episode;
* :mod:`.policies`: the model, constant velocity, the privileged expert, the log replay;
* :mod:`.table`: open-loop L2, the closed-loop table, its Markdown and JSON, the replay; and how
  every episode runs with the same torch thread count, serially or in worker processes;
* :mod:`.diagnostics`: rows and figures that separate the controller, the model and the data (the
  log replayed with noise, preliminary against refined plan, the copycat probe, the keyframe log,
  resets onto the log).

Every name is importable from ``v2xwam_lite.closedloop`` itself.
"""
from __future__ import annotations

# The standard-library, numpy, torch and project names the single closed-loop module exposed,
# importable from here as before.
import copy as copy
import json as json
import math as math
import multiprocessing as multiprocessing
import shutil as shutil
import tempfile as tempfile
from concurrent.futures import ProcessPoolExecutor as ProcessPoolExecutor
from dataclasses import dataclass as dataclass
from dataclasses import field as field
from dataclasses import fields as fields
from dataclasses import replace as replace
from pathlib import Path as Path

import numpy as np  # noqa: F401
import torch  # noqa: F401
from tqdm import tqdm as tqdm

from ..baselines import constant_velocity_plan as constant_velocity_plan
from ..config import ModelConfig as ModelConfig
from ..data.samples import (
    CONFIG_FIELDS,
    SampleSpec,
    SPDDataset,
    collate,
    config_options,
    ego_state_from_poses,
    nearest_frame,
)
from ..data.spd_read import SPDLayout as SPDLayout
from ..data.spd_write import SPDWriter as SPDWriter
from ..data.synth.expert import Recording, activate_inflow, step_traffic
from ..data.synth.options import FRAME_DT, KEYFRAME_STRIDE, SIM_START, SynthOptions, make_options
from ..data.synth.rig import ego_lidar_pose as ego_lidar_pose
from ..data.synth.scene import SceneRun, build_scene, write_pair
from ..data.synth.traffic import Actor, Scene
from ..data.synth.world import Polyline as Polyline
from ..evaluate import model_from_checkpoint as model_from_checkpoint
from ..geometry import Transform3D, box_corners_2d, box_overlap_depth, wrap_angle
from ..metrics import L2Accumulator as L2Accumulator
from ..metrics.stats import bootstrap_ci as bootstrap_ci
from ..report import json_safe, markdown_table, write_report_files
from ..viz import closed_loop_frame_figure, save_replay_gif
from .control import CONTROLLERS, PursuitController, WaypointController, make_controller
from .diagnostics import (
    compounding_rows,
    copycat_policies,
    keyframe_log_figure,
    noisy_log_row,
    plan_choice_policies,
)
from .episode import (
    GOAL_PAST_JUNCTION,
    ROUTE_TOL,
    STOPPED_V,
    Episode,
    Plan,
    Policy,
    collision_fault,
    contact_point,
    episode_metrics,
    in_one_lane,
    kinematic_extremes,
    replay_frame,
    run_episode,
)
from .episode import _drive as _drive
from .episode import _route_goal as _route_goal
from .episode import _steps_of as _steps_of
from .policies import (
    PLANS,
    ConstantVelocityPolicy,
    ExpertPolicy,
    LogReplayPolicy,
    ModelPolicy,
    default_policies,
    noisy_waypoints,
    probe_inputs,
)
from .sim import _DESTINATION as _DESTINATION
from .sim import (
    EPISODE_S,
    HELD_OUT_SEED,
    LIDAR_AHEAD,
    MAX_STEER_DEG,
    PLAN_DT,
    TAKEOVER_S,
    WHEELBASE,
    ClosedLoopWorld,
    EpisodeInputs,
    EpisodeSensors,
    FreeEgo,
    KinematicLimits,
    advance,
    controller_settings,
    destination_pose,
    initial_scene,
    route_position,
    track_waypoint,
)
from .table import (
    BY_COMMAND,
    COUNTED,
    EPISODE_THREADS,
    METRICS,
    REPLAN_HZ,
    aggregate,
    by_command,
    differences,
    open_loop_l2,
    run_scene,
    run_table,
    table_markdown,
    torch_threads,
    write_replay,
)
from .table import _check_threads as _check_threads
from .table import _input_config as _input_config
from .table import _outcome_gap as _outcome_gap
from .table import _scene_jobs as _scene_jobs

__all__ = [
    # sim
    "HELD_OUT_SEED", "EPISODE_S", "TAKEOVER_S", "PLAN_DT", "WHEELBASE", "MAX_STEER_DEG", "LIDAR_AHEAD",
    "initial_scene", "KinematicLimits", "track_waypoint", "controller_settings", "advance", "route_position",
    "FreeEgo", "ClosedLoopWorld", "EpisodeInputs", "destination_pose", "EpisodeSensors",
    # control
    "CONTROLLERS", "WaypointController", "PursuitController", "make_controller",
    # episode
    "ROUTE_TOL", "GOAL_PAST_JUNCTION", "Plan", "Policy", "Episode", "run_episode", "replay_frame",
    "kinematic_extremes", "episode_metrics", "STOPPED_V", "collision_fault", "contact_point", "in_one_lane",
    # policies
    "ExpertPolicy", "ConstantVelocityPolicy", "LogReplayPolicy", "ModelPolicy", "default_policies",
    "PLANS", "noisy_waypoints", "probe_inputs",
    # table
    "EPISODE_THREADS", "REPLAN_HZ", "METRICS", "torch_threads", "open_loop_l2", "run_scene", "aggregate",
    "differences", "table_markdown", "run_table", "write_replay", "COUNTED", "BY_COMMAND", "by_command",
    # diagnostics
    "noisy_log_row", "plan_choice_policies", "copycat_policies", "keyframe_log_figure", "compounding_rows",
    # names of other modules, importable from here as before
    "constant_velocity_plan", "ModelConfig", "CONFIG_FIELDS", "SampleSpec", "SPDDataset", "collate",
    "config_options", "ego_state_from_poses", "nearest_frame", "SPDLayout", "SPDWriter", "Recording",
    "activate_inflow", "step_traffic", "FRAME_DT", "KEYFRAME_STRIDE", "SIM_START", "SynthOptions",
    "make_options", "ego_lidar_pose", "SceneRun", "build_scene", "write_pair", "Actor", "Scene", "Polyline",
    "json_safe", "model_from_checkpoint", "Transform3D", "box_corners_2d", "box_overlap_depth", "wrap_angle",
    "L2Accumulator", "bootstrap_ci", "markdown_table", "write_report_files", "closed_loop_frame_figure",
    "save_replay_gif",
]
