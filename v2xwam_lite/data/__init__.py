"""Data: PCD I/O, the V2X-Seq-SPD layout (reader and writer), simulator, rasters, samples.

The dataset a model reads is ``SPDDataset.from_config(cfg, root, split, **options)``: the grid,
H, T, step_dt, img_size and tau_c come from the model config (``CONFIG_FIELDS``). Its frame index,
targets and cache are the modules ``index``, ``targets`` and ``cache``.

``SPDDataset``, ``collate``, ``points_to_bev`` and ``synthesize`` are loaded on first
use (module ``__getattr__``), so ``import v2xwam_lite.data`` stays light and the PCD and
SPD tools work without the torch-heavy modules.
"""
from importlib import import_module

from .pcd import read_pcd, write_pcd
from .spd_read import Box3D, CoopPair, Lane, MapData, SPDLayout
from .spd_write import SPDWriter

_LAZY = {"SPDDataset": "samples", "collate": "samples", "EmptySplitError": "samples",
         "CONFIG_FIELDS": "samples", "config_options": "samples",
         "points_to_bev": "raster", "synthesize": "synth"}

__all__ = ["read_pcd", "write_pcd", "SPDLayout", "SPDWriter", "Box3D", "Lane", "MapData", "CoopPair",
           *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
