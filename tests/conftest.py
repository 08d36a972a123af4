"""Fixtures shared by several test files."""
from __future__ import annotations

import pytest
from utils import COARSE_SENSORS

from v2xwam_lite.data.synth import synthesize


@pytest.fixture(scope="session")
def spd_folder(tmp_path_factory):
    """Two short synthetic scenes (one train, one val sequence) with coarse sensors."""
    root = tmp_path_factory.mktemp("spd") / "data"
    synthesize(root, scenes=2, seed=0, duration_s=7.5, progress=False, **COARSE_SENSORS)
    return root


@pytest.fixture(scope="session")
def spd8_folder(tmp_path_factory):
    """Two synthetic 8 s scenes (sequences 0000 and 0001, 3 samples each at H = 4, T = 10), coarse sensors.

    Read-only: a test that damages files works on a copy.
    """
    root = tmp_path_factory.mktemp("spd8") / "spd"
    synthesize(root, scenes=2, seed=0, duration_s=8.0, progress=False, **COARSE_SENSORS)
    return root
