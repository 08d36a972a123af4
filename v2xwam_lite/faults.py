"""The old path of :mod:`v2xwam_lite.studies.faults`: the same module object under this name too.

``import v2xwam_lite.faults`` and ``from v2xwam_lite.faults import ...`` reach the study's code
itself, so that a patched attribute is seen by its functions.
"""
import sys

from .studies import faults as _m

sys.modules[__name__] = _m
