"""Synthetic cooperative intersection scenes, written in the V2X-Seq-SPD layout.

:func:`synthesize` simulates unsignalized junctions seen by an ego vehicle and a roadside
unit (RSU) and writes every scene through :class:`~v2xwam_lite.data.spd_write.SPDWriter`, so
training, notebooks and tests read it with :class:`~v2xwam_lite.data.spd_read.SPDLayout`
exactly like the real dataset (docs/DESIGN.md section 5: one loading path).

The paper uses real data; the decisions the simulator takes instead are written down in the
module that takes them:

* :mod:`.options` -- every setting (:class:`SynthOptions`) and the shared constants;
* :mod:`.world` -- road geometry: junctions, lanes, crosswalks, buildings, the RSU pole;
* :mod:`.traffic` -- the actors of a scene and where they start, the ego and its route;
* :mod:`.expert` -- driving: car following, right of way, yielding, the privileged ego expert;
* :mod:`.lidar` -- LiDAR ray casting; :mod:`.camera` -- pinhole rendering;
* :mod:`.rig` -- sensor mounting, RSU timing and calibration errors;
* :mod:`.labels` -- side and cooperative labels and their track ids;
* :mod:`.crop` -- the optional crop of the written clouds to the BEV grid regions they feed;
* :mod:`.scene` -- one frame of each side, whole scenes, splits and :func:`synthesize`.

Determinism: scene ``i`` draws from ``np.random.default_rng([seed, i])`` and each frame's
sensor noise from ``np.random.default_rng([seed, i, frame, side])``, so a keyframe-only
folder holds byte-identical copies of the corresponding files of a full 10 Hz folder.
"""
from .options import (
    COMMANDS,
    FRAME_DT,
    JUNCTION_KINDS,
    KEYFRAME_STRIDE,
    META_FILE,
    SynthOptions,
    make_options,
)
from .scene import synthesize

__all__ = ["synthesize", "SynthOptions", "make_options", "COMMANDS", "JUNCTION_KINDS", "FRAME_DT",
           "KEYFRAME_STRIDE", "META_FILE"]
