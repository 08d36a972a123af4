"""Shared test helpers: a random batch of the full contract (DESIGN.md section 4).

Import from a test file as ``from utils import random_batch`` (pytest puts ``tests/`` on
``sys.path`` because the folder has no ``__init__.py``). The batch is the library's own
:func:`v2xwam_lite.contract.random_batch`, so the tests and the library share one contract.
"""
from __future__ import annotations

from v2xwam_lite.contract import random_batch

__all__ = ["random_batch"]
