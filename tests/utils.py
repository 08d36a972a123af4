"""Shared test helpers: a random batch of the full contract (docs/DESIGN.md section 4), coarse sensors.

Import from a test file as ``from utils import random_batch`` (pytest puts ``tests/`` on
``sys.path`` because the folder has no ``__init__.py``). The batch is the library's own
:func:`v2xwam_lite.contract.random_batch`, so the tests and the library share one contract.
"""
from __future__ import annotations

from v2xwam_lite.contract import random_batch

# Coarse simulated sensors, every one named, so that the tests' scenes stay small and fast
# whatever the simulator's default sensors are.
COARSE_SENSORS = {"ego_beams": 8, "ego_az_step_deg": 2.0, "ego_dense_fraction": 0.0, "rsu_beams": 8,
                  "rsu_az_step_deg": 2.0, "image_width": 96, "image_height": 54}

__all__ = ["COARSE_SENSORS", "random_batch"]
