"""The old path of :mod:`v2xwam_lite.studies.diagnostics`: the same module object under this name too.

``import v2xwam_lite.diagnostics`` and ``from v2xwam_lite.diagnostics import ...`` reach the study's code
itself, so that a patched attribute is seen by its functions.
"""
import sys

from .studies import diagnostics as _m

sys.modules[__name__] = _m
