"""Simulator settings (:class:`SynthOptions`) and the constants its modules share.

Every field of :class:`SynthOptions` may be passed to :func:`~v2xwam_lite.data.synth.synthesize`
as a keyword; ``synth_meta.json`` records them.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

from ...contract import COMMANDS as COMMANDS  # the route commands a scene's ego drives, by contract index
from ..pcd import ENCODINGS

JUNCTION_KINDS = ("cross", "tee")
EGO_SIZE = (4.084, 1.85, 1.55)                     # length, width, height of the ego, metres
LIDAR_ON_NOVATEL = (0.3, 0.0)                      # ego LiDAR x, y in the NovAtel (box-centre) frame, metres
FRAME_DT = 0.1                                     # source frame period, seconds (10 Hz)
KEYFRAME_STRIDE = 5                                # 2 Hz keyframes: every 5th source frame
SIM_START = -2.0                                   # seconds before the first frame: traffic settles
SIM_TAIL = 1.0                                     # seconds simulated after the last frame
META_FILE = "synth_meta.json"
IDS_PER_SCENE = 500                                # track-id block of one scene (6-digit ids)
MAX_SCENES = 1999                                  # keeps track and frame ids at 6 digits


# --------------------------------------------------------------------------- options
@dataclass(frozen=True)
class SynthOptions:
    """Simulator settings; every field may be passed to :func:`synthesize` as a keyword."""

    # road geometry, metres
    lane_width: float = 3.5
    shoulder_width: float = 3.0
    sidewalk_width: float = 4.0
    junction_half: float = 9.0        # half size of the junction square; crosswalks lie just outside
    arm_length: float = 260.0         # inflow appears / traffic leaves beyond every sensor's reach
    # traffic
    traffic_density: float = 1.0      # scales every vehicle count and inflow rate
    max_pedestrians: int = 7
    ego_gap_s: float = 4.0            # the expert does not claim the junction
                                      # while a conflicting car is this close
    # ego LiDAR (roof)
    # The defaults are the sensors the default model was trained on (benchmarks/results/default_run):
    # 32 roof channels, 60 % of them crowded into the -8..2 degree band as on a rotating LiDAR, at
    # 1 degree azimuth steps; the pole LiDAR 40 channels at 0.5 degrees.
    ego_beams: int = 32
    ego_elevation_deg: tuple = (-25.0, 10.0)
    ego_dense_band_deg: tuple = (-8.0, 2.0)   # where the channels crowd (lidar.ego_beam_elevations)
    ego_dense_fraction: float = 0.6           # share of the beams inside that band; 0: evenly spaced
    ego_az_step_deg: float = 1.0
    ego_range: float = 90.0
    ego_lidar_height: float = 1.8
    # roadside LiDAR (pole)
    rsu_beams: int = 40
    rsu_fov_deg: float = 280.0        # horizontal field of view centred on the junction
    rsu_az_step_deg: float = 0.5
    rsu_range: float = 120.0
    rsu_height: float = 6.0
    range_noise: float = 0.02         # metres, one sigma along the ray
    dropout: float = 0.03             # fraction of returns lost
    # cameras
    image_width: int = 320            # resized to 224 x 224 by the sample builder anyway
    image_height: int = 180
    ego_hfov_deg: float = 70.0
    rsu_hfov_deg: float = 90.0
    # labels
    min_label_points: int = 3
    # time and calibration
    stale_fraction: float = 0.15      # share of frames in stale (150-600 ms) episodes
    calib_error_fraction: float = 0.2
    offset_fraction: float = 0.5      # share of scenes whose pairs carry a system_error_offset
    pcd_data: str = "binary_compressed"
    # write only the points that can reach a BEV raster of the default sample builder (see synth.crop)
    pcd_crop: bool = False
    pcd_crop_margin: float = 15.0     # metres around each grid box: the default calibration and delay faults
    attempts: int = 4                 # scene re-samples until the ego crosses the junction in time

    def __post_init__(self):
        positive = ("lane_width", "shoulder_width", "sidewalk_width", "junction_half", "arm_length",
                    "ego_az_step_deg", "ego_range", "ego_lidar_height", "rsu_az_step_deg", "rsu_range",
                    "rsu_height", "ego_hfov_deg", "rsu_hfov_deg", "rsu_fov_deg", "ego_gap_s")
        for name in positive:
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"synth option {name!r} must be > 0, got {getattr(self, name)!r}")
        for name in ("ego_beams", "rsu_beams", "image_width", "image_height", "attempts"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"synth option {name!r} must be >= 1, got {getattr(self, name)!r}")
        for name in ("dropout", "ego_dense_fraction", "stale_fraction", "calib_error_fraction",
                     "offset_fraction"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"synth option {name!r} must lie in [0, 1], got {getattr(self, name)!r}")
        if self.traffic_density < 0 or self.max_pedestrians < 0 or self.min_label_points < 0:
            raise ValueError("synth options 'traffic_density', 'max_pedestrians', 'min_label_points' "
                             "must be >= 0")
        if len(self.ego_elevation_deg) != 2 or not self.ego_elevation_deg[0] < self.ego_elevation_deg[1]:
            raise ValueError("synth option 'ego_elevation_deg' must be (low, high), got "
                             f"{self.ego_elevation_deg!r}")
        lo, hi = self.ego_dense_band_deg if len(self.ego_dense_band_deg) == 2 else (1.0, 0.0)
        if not self.ego_elevation_deg[0] <= lo < hi <= self.ego_elevation_deg[1]:
            raise ValueError("synth option 'ego_dense_band_deg' must be (low, high) inside "
                             "ego_elevation_deg, "
                             f"got {self.ego_dense_band_deg!r}")
        if self.junction_half <= self.half_road:
            raise ValueError("synth option 'junction_half' must exceed lane_width + shoulder_width")
        if not float(self.pcd_crop_margin) >= 0:
            raise ValueError(f"synth option 'pcd_crop_margin' must be >= 0, got {self.pcd_crop_margin!r}")
        if self.pcd_data not in ENCODINGS:
            raise ValueError(f"synth option 'pcd_data' must be one of {ENCODINGS}, got {self.pcd_data!r}")

    @property
    def half_road(self) -> float:
        """Road centre line to kerb, metres."""
        return self.lane_width + self.shoulder_width

    @property
    def building_line(self) -> float:
        """Road centre line to the back of the sidewalk, metres."""
        return self.half_road + self.sidewalk_width

    @property
    def crosswalk_r(self) -> tuple[float, float]:
        """Crosswalk band, distance from the junction centre along an arm, metres."""
        return self.junction_half + 0.5, self.junction_half + 4.5

    @property
    def stop_r(self) -> float:
        """Stop line, 1 m before the crosswalk, metres from the junction centre."""
        return self.junction_half + 5.5

    @property
    def shoulder_offset(self) -> float:
        """Lateral distance from a lane centre to its shoulder centre, metres."""
        return self.lane_width / 2 + self.shoulder_width / 2


def make_options(**options) -> SynthOptions:
    """SynthOptions from keywords; an unknown keyword raises ValueError naming it."""
    if "pcd_precision" in options:
        raise ValueError("synthesize: option 'pcd_precision' was removed: PCD floats are 4 or 8 bytes, so "
                         "clouds are written as float32; pass pcd_crop=True for smaller files")
    known = {f.name for f in fields(SynthOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"synthesize: unknown option(s) {unknown}; known options are {sorted(known)}")
    return SynthOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})


def parse_options(items) -> dict:
    """``"name=value"`` strings -> :class:`SynthOptions` keywords, each value of its field's type.

    Tuples are written as comma lists (``ego_elevation_deg=-25,10``), booleans as true/false.
    An unknown name or a value that does not parse raises ValueError naming it.
    """
    defaults = {f.name: f.default for f in fields(SynthOptions)}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not value:
            raise ValueError(f"synth option {item!r}: expected name=value")
        if name not in defaults:
            raise ValueError(f"synth option {name!r} is unknown; known options are {sorted(defaults)}")
        kind = type(defaults[name])
        try:
            if kind is tuple:
                out[name] = tuple(float(v) for v in value.split(","))
            elif kind is bool:
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                out[name] = value.lower() in ("true", "1")
            else:
                out[name] = kind(value)
        except ValueError:
            raise ValueError(f"synth option {name!r}: cannot read {value!r} as {kind.__name__}") from None
    return out
