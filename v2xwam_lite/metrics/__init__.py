"""Evaluation metrics of Sec. 4.1.3: L2 error, collision rate, occupied IoU, flow EPE, transmission cost.

- :mod:`~v2xwam_lite.metrics.protocol`: the project's own protocol, its accumulators and the
  per-sample :class:`SampleTallies`;
- :mod:`~v2xwam_lite.metrics.univ2x`: the UniV2X evaluation code reproduced (``univ2x_*``
  functions and :class:`UniV2XMetricAccumulator`, which lists how it differs from the project's
  own protocol), for a second measured row group of the report tables (its occupied IoU's
  ``avg`` pools the horizons);
- :mod:`~v2xwam_lite.metrics.stats`: the bootstrap (:func:`paired_bootstrap` of two models'
  tallies, :func:`bootstrap_ci` of a mean);
- :mod:`~v2xwam_lite.metrics.base`: what both protocols share.

Every metric is a small accumulator (``update`` per batch, ``compute`` at the end of the split)
holding float64 sums and counts, so the result does not depend on batch size or sample order;
each pure function (``l2_error``, ...) is one accumulator fed one batch. Horizons are 1-based
steps (2, 4, 6 at 0.5 s = 1, 2, 3 s); results are keyed ``"1s"``, ``"2s"``, ``"3s"``, ``"avg"``
(the arithmetic mean of the horizons) and ``"per_step"`` where it applies. A value without any
valid sample is ``nan``.

Every name is importable from ``v2xwam_lite.metrics`` itself.
"""
from __future__ import annotations

# the config and geometry names the metrics build on, importable from here too
from ..config import GridConfig
from ..geometry import (
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    EGO_WIDTH,
    BEVGrid,
    box_corners_2d,
    box_overlap_depth,
    ego_boxes,
    points_in_boxes_2d,
    wrap_angle,
)
from .base import DEFAULT_STEPS, horizon_label, transmission_cost
from .base import _check_steps as _check_steps
from .base import _f64 as _f64
from .base import _ratio as _ratio
from .base import _shape as _shape
from .base import _table as _table
from .protocol import (
    TALLY_KEYS,
    CollisionAccumulator,
    FlowEPEAccumulator,
    L2Accumulator,
    MetricAccumulator,
    OccupiedIoUAccumulator,
    SampleTallies,
    SubsetIoUAccumulator,
    collision_rate,
    flow_epe,
    footprint_collisions,
    l2_error,
    occupied_iou,
)
from .stats import bootstrap, bootstrap_ci, paired_bootstrap, percentile_interval, resample_indices
from .univ2x import (
    UNIV2X_CELLS,
    UNIV2X_GRID,
    UNIV2X_NEAR,
    UNIV2X_RANGE,
    UNIV2X_RES,
    UniV2XCollisionAccumulator,
    UniV2XL2Accumulator,
    UniV2XMetricAccumulator,
    UniV2XOccupancyAccumulator,
    interpolate_track_gaps,
    to_univ2x_lattice,
    univ2x_box_raster,
    univ2x_collision_rate,
    univ2x_footprint_collisions,
    univ2x_ground_truth,
    univ2x_l2_error,
    univ2x_raster_collisions,
)
from .univ2x import _univ2x_footprint_cells as _univ2x_footprint_cells
from .univ2x import _univ2x_offsets as _univ2x_offsets

__all__ = [
    # base
    "DEFAULT_STEPS", "horizon_label", "transmission_cost",
    # our protocol
    "L2Accumulator", "l2_error", "footprint_collisions", "CollisionAccumulator", "collision_rate",
    "OccupiedIoUAccumulator", "occupied_iou", "SubsetIoUAccumulator", "FlowEPEAccumulator", "flow_epe",
    "MetricAccumulator", "TALLY_KEYS", "SampleTallies",
    # statistics
    "resample_indices", "percentile_interval", "bootstrap", "bootstrap_ci", "paired_bootstrap",
    # the UniV2X protocol
    "UNIV2X_RES", "UNIV2X_RANGE", "UNIV2X_CELLS", "UNIV2X_GRID", "UNIV2X_NEAR", "univ2x_footprint_collisions",
    "interpolate_track_gaps", "univ2x_box_raster", "univ2x_raster_collisions", "univ2x_ground_truth",
    "to_univ2x_lattice", "UniV2XL2Accumulator", "univ2x_l2_error", "UniV2XCollisionAccumulator",
    "univ2x_collision_rate", "UniV2XOccupancyAccumulator", "UniV2XMetricAccumulator",
    # re-exported from config and geometry
    "GridConfig", "BEVGrid", "EGO_CENTER_AHEAD", "EGO_LENGTH", "EGO_WIDTH", "box_corners_2d",
    "box_overlap_depth", "ego_boxes", "points_in_boxes_2d", "wrap_angle",
]
