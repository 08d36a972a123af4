"""Figures of BEV maps, point clouds, trajectories, occupancy, flow, messages and reliability.

Every function draws into a matplotlib Axes (or an array of Axes) it is given and returns the
Figure, so a notebook cell reads ``fig, ax = plt.subplots(); viz.bev_image(ax, ...)``; the
``*_figure`` functions build a fresh :class:`~matplotlib.figure.Figure` (no pyplot state, so
nothing leaks into later notebook cells) and return it. BEV panels are drawn forward-up
(:mod:`.base`).

One module per part of the paper; every name is importable from ``v2xwam_lite.viz``:

* :mod:`.base`: forward-up BEV axes and arrays, boxes, the ego footprint, zooms, colours;
* :mod:`.inputs`: camera, LiDAR and BEV inputs (Sec. 3.2.1) and the roadside message (Sec. 3.2.2);
* :mod:`.reliability`: kappa and the spatial reliability (Sec. 3.2.2), the cooperative faults;
* :mod:`.planning`: candidates and mode scores (Sec. 3.3), the refinement (Sec. 3.5.1);
* :mod:`.world`: occupancy, flow and their transport (Sec. 3.4);
* :mod:`.corridor`: the space-time corridor of Fig. 5 (Sec. 4.5.2);
* :mod:`.training`: the loss parts (Sec. 3.5.3), training curves, the sizing study;
* :mod:`.evaluation`: the qualitative panels of Fig. 4 (Sec. 4.5.1) and the ablations (Sec. 4.4);
* :mod:`.demo`: the demo's figures, what the roadside message and an edited plan change;
* :mod:`.replay`: the closed-loop replay.
"""
from __future__ import annotations

# The library's own imports that ``v2xwam_lite.viz`` has always exposed, importable from it as before.
import numpy as np  # noqa: F401
import torch  # noqa: F401
from matplotlib.animation import PillowWriter as PillowWriter
from matplotlib.figure import Figure as Figure
from matplotlib.patches import Polygon as Polygon

from ..data.pair import temporal_confidence as temporal_confidence
from ..geometry import EGO_LENGTH as EGO_LENGTH
from ..geometry import EGO_WIDTH as EGO_WIDTH
from ..geometry import BEVGrid as BEVGrid
from ..geometry import box_corners_2d as box_corners_2d
from ..model.world import adaptive_deadzone as adaptive_deadzone
from ..model.world import flow_shrinkage as flow_shrinkage
from .base import (
    COLORS,
    as_numpy,
    bev_axes,
    bev_extent,
    bev_image,
    boxes_bev,
    ego_marker,
    occupied_cells,
    zoom_bev,
    zoom_to_cells,
)
from .base import _figure as _figure
from .base import _grid as _grid
from .base import _line as _line
from .corridor import (
    corridor_bev,
    corridor_outline,
    corridor_row,
    corridor_row_figure,
    outline_segments,
    spacetime_panel,
)
from .demo import (
    coupling_figure,
    difference_limit,
    difference_zoom_panel,
    message_figure,
    occupancy_zoom_panel,
    panel_grid,
    save_demo_figures,
)
from .evaluation import (
    COMMAND_NAMES,
    ablation_changes_figure,
    ablation_compare_figure,
    plot_plan_and_occupancy,
    qualitative_figure,
    save_qualitative_figure,
)
from .inputs import (
    BEV_CHANNEL_NAMES,
    bev_channels,
    bev_history,
    bev_overlay,
    camera_image,
    correlation_slice_figure,
    message_channels,
    points_bev,
    pose_arrow,
    quantization_error_figure,
    rate_distortion_plot,
    running_example_panel,
)
from .inputs import _subsample as _subsample
from .planning import _zoom as _zoom
from .planning import (
    command_plan_figure,
    correction_profile,
    horizon_profile,
    mode_scores,
    mode_split_figure,
    refinement_correction_figure,
    refinement_panel,
    trajectories,
)
from .reliability import (
    FAULT_LABELS,
    FAULT_METRICS,
    FAULT_PANELS,
    fault_curves,
    fault_curves_figure,
    fault_sample_figure,
    kappa_curve,
    reliability_kappa_figure,
    reliability_map,
)
from .replay import (
    REPLAY_COLORS,
    REPLAY_LABELS,
    closed_loop_frame,
    closed_loop_frame_figure,
    replay_frames_at,
    save_replay_gif,
)
from .replay import _replay_axes as _replay_axes
from .training import (
    LOSS_COLORS,
    LOSS_GROUPS,
    loss_contributions,
    loss_curve_figure,
    loss_parts,
    loss_share_figure,
    save_loss_curve,
    sizing_figure,
    training_curves,
)
from .world import (
    action_edit_figure,
    deadzone_maps_figure,
    film_parameters,
    flow_operators,
    flow_panel,
    future_step_figure,
    mixing_weights,
    occupancy_legend,
    occupancy_panel,
    occupancy_paths,
    warp_compare_figure,
)

__all__ = [
    # base
    "COLORS", "as_numpy", "bev_extent", "bev_axes", "bev_image", "ego_marker", "boxes_bev", "zoom_bev",
    "occupied_cells", "zoom_to_cells",
    # inputs and the roadside message
    "BEV_CHANNEL_NAMES", "camera_image", "points_bev", "pose_arrow", "bev_overlay", "bev_channels",
    "bev_history", "correlation_slice_figure", "running_example_panel", "message_channels",
    "rate_distortion_plot", "quantization_error_figure",
    # reliability and faults
    "FAULT_PANELS", "FAULT_METRICS", "FAULT_LABELS", "reliability_map", "kappa_curve",
    "reliability_kappa_figure", "fault_sample_figure", "fault_curves", "fault_curves_figure",
    # planning
    "trajectories", "mode_scores", "horizon_profile", "command_plan_figure", "mode_split_figure",
    "refinement_panel", "correction_profile", "refinement_correction_figure",
    # world model
    "occupancy_legend", "occupancy_panel", "flow_panel", "occupancy_paths", "mixing_weights",
    "future_step_figure", "film_parameters", "flow_operators", "action_edit_figure", "deadzone_maps_figure",
    "warp_compare_figure",
    # space-time corridor
    "corridor_outline", "outline_segments", "spacetime_panel", "corridor_bev", "corridor_row",
    "corridor_row_figure",
    # training
    "LOSS_GROUPS", "LOSS_COLORS", "loss_contributions", "loss_parts", "loss_share_figure", "training_curves",
    "loss_curve_figure", "save_loss_curve", "sizing_figure",
    # evaluation and ablations
    "COMMAND_NAMES", "plot_plan_and_occupancy", "qualitative_figure", "save_qualitative_figure",
    "ablation_compare_figure", "ablation_changes_figure",
    # the demo's figures
    "occupancy_zoom_panel", "difference_zoom_panel", "difference_limit", "panel_grid", "message_figure",
    "coupling_figure", "save_demo_figures",
    # closed-loop replay
    "REPLAY_COLORS", "REPLAY_LABELS", "closed_loop_frame", "closed_loop_frame_figure", "replay_frames_at",
    "save_replay_gif",
]
