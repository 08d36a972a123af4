"""The old path of :mod:`v2xwam_lite.studies.ablate`: the same module object under this name too.

``import v2xwam_lite.ablate`` and ``from v2xwam_lite.ablate import ...`` reach the study's code
itself, so that a patched attribute is seen by its functions.
"""
import sys

from .studies import ablate as _m

sys.modules[__name__] = _m
