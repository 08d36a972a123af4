"""V2X-Seq-SPD on-disk layout, read side: :class:`SPDLayout` and the records it returns.

The reader follows docs/V2X_SEQ_SPD_FORMAT.md and is used unchanged for the real
dataset and for the synthetic scenes the simulator writes through
:class:`~v2xwam_lite.data.spd_write.SPDWriter`.

Conventions (format doc sections 4-5):

* A calibration file ``A_to_B`` maps a point from A into B: ``p_B = R p_A + t``; it is
  read into a :class:`~v2xwam_lite.geometry.Transform3D`. Translations may be nested
  ``[[tx], [ty], [tz]]`` or flat; ``lidar_to_novatel`` is wrapped in ``"transform"``.
* Vehicle LiDAR -> world is ``novatel_to_world @ lidar_to_novatel``; infrastructure
  virtual LiDAR -> world is ``virtuallidar_to_world``.
* Infrastructure -> vehicle (section 4.4): the chain inf-LiDAR -> world -> veh-LiDAR,
  then the pair's ``system_error_offset`` ``[delta_x, delta_y, 0]`` added in the
  vehicle-LiDAR frame.
* Labels: ``3d_location`` is the box's geometric centre in the label file's LiDAR frame,
  ``rotation`` the yaw about +z, ``3d_dimensions`` keyed by name (l along the heading).
* Timestamps are strings of integer microseconds; :meth:`SPDLayout.timestamp` returns seconds.

What the reader refuses (every error names the file and, where there is one, the key):

* JSON that is not UTF-8, nested deeper than Python's recursion limit, or has an object with a
  repeated key; a JSON ``true``/``false`` where a number belongs.
* A ``*_path`` in data_info.json that is absolute or holds a ``..`` part (or a backslash): every
  file the dataset names lies under its side folder. Frame, sequence and map names (they become
  file names: labels, maps, cache entries) must be printable ASCII without ``/`` or ``\\``.
* Timestamps that are not ASCII digits (``"²"`` and other Unicode digits included); a
  ``num_frames`` that is not a positive whole number; a split list that is not a list of
  sequence id strings.
* A pose rotation (``lidar_to_novatel``, ``novatel_to_world``, ``virtuallidar_to_world``) that
  is not orthonormal. Accepted: ``max |R^T R - I| <= ORTHONORMAL_TOL`` (0.01, a scale or shear
  error under 1 %, i.e. under 1 m at 100 m; rounded real calibration values sit far below) and
  determinant +1. Camera extrinsics keep the determinant check only: the real dataset's
  ``virtuallidar_to_camera`` comes from a secondary calibration fitted without the orthogonality
  constraint (as the dataset's authors state), and it maps points into the image, where any
  3 x 3 is a valid projection.
* A box dimension above ``MAX_BOX_SIZE_M`` (50 m: an articulated truck is about 25 m), or
  negative, or not finite; a label ``type`` that is not a non-empty string.
"""
from __future__ import annotations

import codecs
import json
import math
from dataclasses import dataclass, field
from pathlib import Path, PureWindowsPath

import cv2
import numpy as np

from ..geometry import Transform3D
from .pcd import read_pcd

SIDE_DIRS = {"vehicle": "vehicle-side", "infrastructure": "infrastructure-side"}
DATA_INFO = {"vehicle": "vehicle-side/data_info.json",
             "infrastructure": "infrastructure-side/data_info.json",
             "cooperative": "cooperative/data_info.json"}
SPLIT_FILE = "cooperative-split-data-spd.json"
LABEL_KINDS = ("vehicle", "infrastructure", "cooperative")
_REQUIRED = {"vehicle": ("frame_id", "sequence_id", "pointcloud_timestamp"),
             "infrastructure": ("frame_id", "sequence_id", "pointcloud_timestamp"),
             "cooperative": ("vehicle_frame", "infrastructure_frame", "vehicle_sequence",
                             "infrastructure_sequence", "system_error_offset")}
_TO_CAMERA_KEY = {"vehicle": "calib_lidar_to_camera_path",
                  "infrastructure": "calib_virtuallidar_to_camera_path"}
_BOX_KEYS = ("token", "type", "track_id", "3d_dimensions", "3d_location", "rotation")
_POSE_KEYS = ("calib_lidar_to_novatel_path", "calib_novatel_to_world_path",
              "calib_virtuallidar_to_world_path")
ORTHONORMAL_TOL = 1e-2   # max |R^T R - I| of a pose rotation (see the module docstring)
MAX_BOX_SIZE_M = 50.0    # longest box side accepted, metres (see the module docstring)


# --------------------------------------------------------------------------- records
@dataclass
class Box3D:
    """One labelled object in the label file's LiDAR frame.

    Attributes:
        type: SPD class name (Car, Truck, Van, Bus, Pedestrian, Cyclist, ...).
        track_id: tracking id string ("-1" when the file has none).
        x, y, z: geometric centre, metres. l, w, h: length (along the heading), width,
            height, metres. yaw: rotation about +z, radians (0 = length along +x).
        token: the object's UUID string ("" when absent).
        extra: every other key of the record (truncated_state, 2d_box, from_side, ...).
    """

    type: str
    track_id: str
    x: float
    y: float
    z: float
    l: float  # noqa: E741 -- the format's own name
    w: float
    h: float
    yaw: float
    token: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class Lane:
    """One map lane, world frame, metres. Polylines are (N, 2) float64 arrays."""

    id: str
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    lane_type: str = "CITY_DRIVING"
    turn_direction: str = "NONE"
    is_intersection: bool = False
    predecessors: list = field(default_factory=list)
    successors: list = field(default_factory=list)


@dataclass
class MapData:
    """A vector map: lanes and (N, 2) junction and crosswalk polygons, world frame, metres."""

    lanes: list = field(default_factory=list)
    junctions: list = field(default_factory=list)
    crosswalks: list = field(default_factory=list)


@dataclass
class CoopPair:
    """A cooperative/data_info.json record: vehicle frame, its infra partner, offset (dx, dy) m."""

    vehicle_frame: str
    infrastructure_frame: str
    vehicle_sequence: str
    infrastructure_sequence: str
    offset: tuple = (0.0, 0.0)


# --------------------------------------------------------------------------- small parsers
def _digits(text: str) -> bool:
    """Only ASCII 0-9 (``str.isdigit`` also takes "²" and other Unicode digits)."""
    return text.isascii() and text.isdigit()


def frame_key(frame_id: str):
    """Sort key of a frame id: numeric for digit strings, else lexical after them."""
    return (0, int(frame_id), frame_id) if _digits(frame_id) else (1, 0, frame_id)


class _RepeatedKey(ValueError):
    """A JSON object holds a key twice (json.load would keep the last value silently)."""


def _unique_keys(pairs: list) -> dict:
    """``object_pairs_hook`` of :func:`_read_json`: the object, or _RepeatedKey naming the repeated key."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        for key, _ in pairs:
            if key in seen:
                raise _RepeatedKey(key)
            seen.add(key)
    return out


def _read_json(path: Path):
    """A UTF-8 JSON file; every error names the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    raw = path.read_bytes()
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise ValueError(f"{path}: UTF-16 text (it starts with the byte-order mark {raw[:2].hex()}); "
                         "JSON files of the dataset are UTF-8: save it as UTF-8")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text (byte {err.start} is {raw[err.start:err.start + 1]!r}); "
                         "save it as UTF-8") from None
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: invalid JSON ({err})") from None
    except _RepeatedKey as err:
        raise ValueError(f"{path}: key {err.args[0]!r} appears twice in one JSON object") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply to read (deeper than Python's recursion "
                         "limit)") from None


def _micros(value, where: str) -> int:
    """A timestamp of integer microseconds given as a string (or an int)."""
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise ValueError(f"{where}: timestamp must be a string of microseconds, got {value!r}")
    text = str(value).strip()
    if not _digits(text):
        raise ValueError(f"{where}: timestamp must be a string of microseconds (ASCII digits), got {value!r}")
    return int(text)


def _count(value, where: str) -> int:
    """A positive whole number given as an int, a whole float or a string of ASCII digits."""
    n = None
    if isinstance(value, str) and _digits(value.strip()):
        n = int(value.strip())
    elif isinstance(value, float) and math.isfinite(value) and value.is_integer():
        n = int(value)
    elif isinstance(value, int) and not isinstance(value, bool):
        n = value
    if n is None or n < 1:
        raise ValueError(f"{where} must be a positive whole number of frames, got {value!r}")
    return n


def _name(value, where: str, empty_ok: bool = False) -> str:
    """A frame, sequence or map name: a string (or int) of printable ASCII without / or \\.

    These names become file names (cooperative labels, maps, cache entries), so one must not
    leave its folder. ``empty_ok``: "" is accepted (it names no file).
    """
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise ValueError(f"{where} must be a string, got {value!r}")
    text = str(value)
    if text == "" and empty_ok:
        return text
    if not text or not all(" " <= c <= "~" for c in text):
        raise ValueError(f"{where}: {text!r} is not a name of printable ASCII characters")
    if "/" in text or "\\" in text or text in (".", ".."):
        raise ValueError(f"{where}: {text!r} is a path, not a name (it would point outside its folder)")
    return text


def _relative_path(value, where: str, folder: str) -> None:
    """A data_info ``*_path``: relative to the side folder, with / separators and no ``..`` part.

    Symbolic links inside the dataset are followed as the file system resolves them.
    """
    if not isinstance(value, str):
        raise ValueError(f"{where} must be a path string relative to {folder}, got {value!r}")
    problem = ("is absolute" if value.startswith("/") or PureWindowsPath(value).drive else
               "holds a '..' part" if ".." in value.split("/") else
               "holds a backslash" if "\\" in value else
               "holds a NUL character" if "\0" in value else None)
    if problem:
        raise ValueError(f"{where}: {value!r} {problem}, so it can point outside {folder} (a path must be "
                         f"relative to {folder}, with / separators and no '..')")


def finite_number(value, where: str) -> float:
    """A finite float, or a ValueError naming ``where`` (a JSON true/false is not a number)."""
    if isinstance(value, bool):
        raise ValueError(f"{where}: expected a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{where}: value {value!r} is not finite")
    return out


def finite_array(value, shapes: tuple, where: str) -> np.ndarray:
    """A finite float64 array whose shape is one of ``shapes``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: not a numeric matrix: {value!r}") from None
    if arr.shape not in shapes:
        want = " or ".join("x".join(map(str, s)) for s in shapes)
        raise ValueError(f"{where}: shape {arr.shape} is not {want}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: holds non-finite values")
    return arr


def _transform(obj, path: Path, pose: bool = True) -> Transform3D:
    """A Transform3D from a calibration object (``transform`` wrapper optional).

    Accepts ``rotation`` 3x3 with ``translation`` 3x1, (3,) or 1x3, or a 12-value
    ``Tr_velo_to_cam`` (3x4, row-major). The rotation's determinant must be about +1; a pose
    (``pose=True``) must also be orthonormal within :data:`ORTHONORMAL_TOL`.
    """
    prefix = ""
    if isinstance(obj, dict) and isinstance(obj.get("transform"), dict):
        obj, prefix = obj["transform"], "transform."
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: calibration must be a JSON object")
    if "rotation" in obj and "translation" in obj:
        R = finite_array(obj["rotation"], ((3, 3),), f"{path}: key '{prefix}rotation'")
        t = finite_array(obj["translation"], ((3, 1), (3,), (1, 3)), f"{path}: key '{prefix}translation'")
    elif "Tr_velo_to_cam" in obj:
        m = finite_array(obj["Tr_velo_to_cam"], ((12,), (3, 4)), f"{path}: key '{prefix}Tr_velo_to_cam'")
        R, t = m.reshape(3, 4)[:, :3], m.reshape(3, 4)[:, 3]
    else:
        raise ValueError(f"{path}: missing key '{prefix}rotation' or '{prefix}translation'")
    det = np.linalg.det(R)
    if abs(det - 1.0) > 0.1:
        raise ValueError(f"{path}: key '{prefix}rotation' is not a rotation (determinant {det:.3f})")
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if pose and off > ORTHONORMAL_TOL:
        raise ValueError(f"{path}: key '{prefix}rotation' is not a rotation (not orthonormal: "
                         f"max |R^T R - I| = {off:.3g}, at most {ORTHONORMAL_TOL:g} accepted; "
                         f"determinant {det:.3f})")
    return Transform3D.from_rt(R, t)


def _intrinsics(obj, path: Path) -> np.ndarray:
    """(3, 3) K from ``cam_K`` (9 floats, row-major) or, failing that, ``P`` (12 floats, 3x4)."""
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: camera intrinsics must be a JSON object")
    if "cam_K" in obj:
        return finite_array(obj["cam_K"], ((9,), (3, 3)), f"{path}: key 'cam_K'").reshape(3, 3)
    if "P" in obj:
        return finite_array(obj["P"], ((12,), (3, 4)), f"{path}: key 'P'").reshape(3, 4)[:, :3].copy()
    raise ValueError(f"{path}: missing key 'cam_K' (or 'P')")


def _box(obj, where: str) -> Box3D:
    """One label record -> Box3D; keys by name, any order."""
    if not isinstance(obj, dict):
        raise ValueError(f"{where}: label must be a JSON object")
    for key in ("type", "3d_dimensions", "3d_location", "rotation"):
        if key not in obj:
            raise ValueError(f"{where}: missing key '{key}'")
    dims, loc = obj["3d_dimensions"], obj["3d_location"]
    for key, sub, names in (("3d_dimensions", dims, "lwh"), ("3d_location", loc, "xyz")):
        if not isinstance(sub, dict) or any(n not in sub for n in names):
            raise ValueError(f"{where}: key '{key}' must hold {', '.join(names)}, got {sub!r}")
    l, w, h = (finite_number(dims[n], f"{where}: key '3d_dimensions.{n}'") for n in "lwh")
    if min(l, w, h) < 0:
        raise ValueError(f"{where}: key '3d_dimensions' has a negative size {dims!r}")
    for n, size in zip("lwh", (l, w, h)):
        if size > MAX_BOX_SIZE_M:
            raise ValueError(f"{where}: key '3d_dimensions.{n}' is {size:g} m, more than the "
                             f"{MAX_BOX_SIZE_M:g} m that any road object stays under")
    x, y, z = (finite_number(loc[n], f"{where}: key '3d_location.{n}'") for n in "xyz")
    yaw = finite_number(obj["rotation"], f"{where}: key 'rotation'")
    kind = obj["type"]
    if not isinstance(kind, str) or not kind:
        raise ValueError(f"{where}: key 'type' must be a class name string (Car, Pedestrian, ...), "
                         f"got {kind!r}")
    track = obj.get("track_id", "-1")
    if isinstance(track, bool) or not isinstance(track, (str, int)):
        raise ValueError(f"{where}: key 'track_id' must be a string, got {track!r}")
    extra = {k: v for k, v in obj.items() if k not in _BOX_KEYS}
    return Box3D(kind, str(track), x, y, z, l, w, h, yaw, str(obj.get("token", "")), extra)


def _points2d(seq, where: str) -> np.ndarray:
    """A polyline of "(x, y)" strings (or [x, y] pairs) -> (N, 2) float64."""
    if seq is None:
        return np.zeros((0, 2))
    if not isinstance(seq, list):
        raise ValueError(f"{where}: expected a list of points, got {type(seq).__name__}")
    out = np.zeros((len(seq), 2))
    for k, p in enumerate(seq):
        parts = p.strip().strip("()").split(",") if isinstance(p, str) else p
        if not isinstance(parts, (list, tuple)) or len(parts) < 2:
            raise ValueError(f"{where}[{k}]: not an \"(x, y)\" point: {p!r}")
        out[k] = [finite_number(parts[0], f"{where}[{k}]"), finite_number(parts[1], f"{where}[{k}]")]
    return out


def _flag(value) -> bool:
    if isinstance(value, str):
        return value.strip().lower() in ("true", "1", "yes")
    return bool(value)


def _elements(obj, key: str, path: Path) -> list[tuple[str, dict]]:
    """(id, element) pairs of a map layer stored as {id: element} (or a list with "id")."""
    layer = obj.get(key) or {}
    if isinstance(layer, list):
        layer = {str(e.get("id", k)) if isinstance(e, dict) else str(k): e for k, e in enumerate(layer)}
    if not isinstance(layer, dict):
        raise ValueError(f"{path}: key '{key}' must be an object of elements")
    for k, e in layer.items():
        if not isinstance(e, dict):
            raise ValueError(f"{path}: key '{key}.{k}' must be an object")
    return [(str(k), e) for k, e in layer.items()]


def _lane(lane_id: str, e: dict, where: str) -> Lane:
    return Lane(id=lane_id,
                centerline=_points2d(e.get("centerline"), f"{where}.centerline"),
                left_boundary=_points2d(e.get("left_boundary"), f"{where}.left_boundary"),
                right_boundary=_points2d(e.get("right_boundary"), f"{where}.right_boundary"),
                lane_type=str(e.get("lane_type", "")), turn_direction=str(e.get("turn_direction", "")),
                is_intersection=_flag(e.get("is_intersection", False)),
                predecessors=[str(p) for p in e.get("predecessors") or []],
                successors=[str(s) for s in e.get("successors") or []])


def _polygons(obj, key: str, path: Path) -> list[np.ndarray]:
    out = []
    for k, e in _elements(obj, key, path):
        if "polygon" not in e:
            raise ValueError(f"{path}: key '{key}.{k}' lacks 'polygon'")
        out.append(_points2d(e["polygon"], f"{path}: key '{key}.{k}.polygon'"))
    return out


def parse_map(obj, path: Path) -> MapData:
    """maps/*.json content -> MapData (LANE, JUNCTION, CROSSWALK layers; others ignored)."""
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: a map file must be a JSON object")
    lanes = [_lane(k, e, f"{path}: key 'LANE.{k}'") for k, e in _elements(obj, "LANE", path)]
    return MapData(lanes, _polygons(obj, "JUNCTION", path), _polygons(obj, "CROSSWALK", path))


def check_time_order(records: dict[str, dict], where: str) -> None:
    """Within each sequence, timestamps must not decrease with the frame id.

    Args:
        records: frame_id -> data_info record (``sequence_id``, ``*_timestamp`` strings).
        where: the data_info file, for messages.
    Raises:
        ValueError naming the file, the key, the sequence and the two frames.
    """
    by_seq: dict[str, list[str]] = {}
    for fid, rec in records.items():
        by_seq.setdefault(str(rec["sequence_id"]), []).append(fid)
    for seq, fids in by_seq.items():
        fids.sort(key=frame_key)
        for key in ("pointcloud_timestamp", "image_timestamp"):
            if any(key not in records[f] for f in fids):
                continue
            times = [_micros(records[f][key], f"{where}: frame {f} key '{key}'") for f in fids]
            for k in range(1, len(fids)):
                if times[k] < times[k - 1]:
                    raise ValueError(
                        f"{where}: key '{key}' goes backwards in sequence {seq}: frame {fids[k]} "
                        f"({times[k]}) is earlier than frame {fids[k - 1]} ({times[k - 1]})")


# --------------------------------------------------------------------------- reader
class SPDLayout:
    """Read access to a folder in the V2X-Seq-SPD layout (real or synthetic).

    Args:
        root: the dataset folder.
        split_file: the split JSON (``batch_split`` of sequence ids per split name); default
            root/cooperative-split-data-spd.json. The real V2X-Seq-SPD does not contain it: it
            ships with the DAIR-V2X and UniV2X code (data/split_datas/).

    Attributes:
        root: the dataset folder.
        split_file: the split JSON that :meth:`split_sequences` reads.
        vehicle, infra: frame_id -> data_info record (``num_frames`` normalized to int).
        pairs: vehicle frame id -> :class:`CoopPair`, every record of
            cooperative/data_info.json. A pair whose ``infrastructure_frame`` is not in
            ``infra`` stays here; the sample builder checks
            ``pair.infrastructure_frame in layout.infra`` and treats such a pair as
            ``infra_valid=False``.
        missing_partners: those pairs (sorted by vehicle frame), ``len()`` counts them.
    """

    def __init__(self, root, split_file=None):
        self.root = Path(root)
        self.split_file = self.root / SPLIT_FILE if split_file is None else Path(split_file)
        if split_file is not None and not self.split_file.is_file():
            raise FileNotFoundError(f"split file {self.split_file} does not exist")
        missing = [DATA_INFO[k] for k in DATA_INFO if not (self.root / DATA_INFO[k]).is_file()]
        if missing:
            unfinished = any((self.root / d).is_dir() for d in (*SIDE_DIRS.values(), "cooperative"))
            hint = (" (it holds sensor folders without their data_info.json, which a writer writes last: "
                    "an interrupted or unfinished write; write it again)") if unfinished else ""
            raise FileNotFoundError(f"{self.root} is not a V2X-Seq-SPD folder: missing "
                                    f"{', '.join(missing)}{hint}")
        self.vehicle = self._load_side("vehicle")
        self.infra = self._load_side("infrastructure")
        self.pairs = self._load_pairs()
        self.missing_partners = [p for v, p in sorted(self.pairs.items(), key=lambda kv: frame_key(kv[0]))
                                 if p.infrastructure_frame not in self.infra]
        self._cache: dict = {}
        self._maps: dict[str, MapData] = {}

    def __repr__(self) -> str:
        return (f"SPDLayout({str(self.root)!r}: {len(self.vehicle)} vehicle, {len(self.infra)} infra frames, "
                f"{len(self.pairs)} pairs, {len(self.missing_partners)} without infra frame)")

    # --- data_info
    def _records(self, kind: str) -> list[dict]:
        path = self.root / DATA_INFO[kind]
        data = _read_json(path)
        if not isinstance(data, list):
            raise ValueError(f"{path}: data_info must be a JSON array of objects")
        for k, rec in enumerate(data):
            if not isinstance(rec, dict):
                raise ValueError(f"{path}: entry {k} is not an object")
            for key in _REQUIRED[kind]:
                if key not in rec:
                    raise ValueError(f"{path}: entry {k} lacks key '{key}'")
        return data

    def _load_side(self, side: str) -> dict[str, dict]:
        path = self.root / DATA_INFO[side]
        out: dict[str, dict] = {}
        for k, rec in enumerate(self._records(side)):
            fid = rec["frame_id"]
            if not isinstance(fid, str) or not fid:
                raise ValueError(f"{path}: entry {k} key 'frame_id' must be a non-empty string, got {fid!r}")
            _name(fid, f"{path}: entry {k} key 'frame_id'")
            if fid in out:
                raise ValueError(f"{path}: frame_id {fid} appears twice")
            where = f"{path}: frame {fid} key"
            rec = dict(rec, sequence_id=_name(rec["sequence_id"], f"{where} 'sequence_id'", empty_ok=True))
            for key in ("pointcloud_timestamp", "image_timestamp"):
                if key in rec:
                    _micros(rec[key], f"{where} '{key}'")
            if "num_frames" in rec:
                rec["num_frames"] = _count(rec["num_frames"], f"{where} 'num_frames'")
            if rec.get("intersection_loc"):
                _name(rec["intersection_loc"], f"{where} 'intersection_loc'")
            for key, value in rec.items():
                if key.endswith("_path"):
                    _relative_path(value, f"{where} '{key}'", SIDE_DIRS[side])
            out[fid] = rec
        check_time_order(out, str(path))
        return out

    def _load_pairs(self) -> dict[str, CoopPair]:
        path = self.root / DATA_INFO["cooperative"]
        out: dict[str, CoopPair] = {}
        for k, rec in enumerate(self._records("cooperative")):
            off = rec["system_error_offset"]
            if not isinstance(off, dict) or "delta_x" not in off or "delta_y" not in off:
                raise ValueError(f"{path}: entry {k} key 'system_error_offset' must hold delta_x, delta_y")
            where = f"{path}: entry {k} key 'system_error_offset"
            names = [_name(rec[key], f"{path}: entry {k} key '{key}'", empty_ok=True)
                     for key in ("vehicle_frame", "infrastructure_frame", "vehicle_sequence",
                                 "infrastructure_sequence")]
            pair = CoopPair(*names,
                            (finite_number(off["delta_x"], where + ".delta_x'"),
                             finite_number(off["delta_y"], where + ".delta_y'")))
            if pair.vehicle_frame in out:
                raise ValueError(f"{path}: vehicle_frame {pair.vehicle_frame} is paired twice")
            out[pair.vehicle_frame] = pair
        return out

    def _side(self, side: str) -> dict[str, dict]:
        if side not in SIDE_DIRS:
            raise ValueError(f"side must be 'vehicle' or 'infrastructure', got {side!r}")
        return self.vehicle if side == "vehicle" else self.infra

    def _record(self, side: str, frame_id: str) -> dict:
        records = self._side(side)
        if frame_id not in records:
            raise KeyError(f"frame {frame_id!r} is not in {self.root / DATA_INFO[side]}")
        return records[frame_id]

    def _file(self, side: str, frame_id: str, key: str) -> Path:
        """The file a data_info entry points at (FileNotFoundError naming it when absent)."""
        rec = self._record(side, frame_id)
        info = self.root / DATA_INFO[side]
        if key not in rec:
            raise ValueError(f"{info}: frame {frame_id} lacks key '{key}'")
        path = self.root / SIDE_DIRS[side] / str(rec[key])
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist (key '{key}' of frame {frame_id} in {info})")
        return path

    # --- sequences and time
    @staticmethod
    def _by_sequence(records: dict[str, dict]) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for fid, rec in records.items():
            out.setdefault(rec["sequence_id"], []).append(fid)
        for fids in out.values():
            fids.sort(key=lambda f: (int(records[f]["pointcloud_timestamp"]), frame_key(f)))
        return dict(sorted(out.items()))

    def sequences(self) -> dict[str, list[str]]:
        """sequence_id -> vehicle frame ids sorted by point-cloud time."""
        return self._by_sequence(self.vehicle)

    def infra_sequences(self) -> dict[str, list[str]]:
        """sequence_id -> infrastructure frame ids sorted by point-cloud time."""
        return self._by_sequence(self.infra)

    def timestamp(self, side: str, frame_id: str) -> float:
        """Point-cloud timestamp of a frame in seconds (microseconds / 1e6)."""
        return int(self._record(side, frame_id)["pointcloud_timestamp"]) / 1e6

    def intersection(self, side: str, frame_id: str) -> str:
        """The frame's ``intersection_loc`` ("" when empty or absent)."""
        return str(self._record(side, frame_id).get("intersection_loc") or "")

    # --- calibration
    def _calib(self, side: str, frame_id: str, key: str) -> Transform3D:
        ck = (side, frame_id, key)
        if ck not in self._cache:
            path = self._file(side, frame_id, key)
            self._cache[ck] = _transform(_read_json(path), path, pose=key in _POSE_KEYS)
        return self._cache[ck]

    def vehicle_lidar_to_world(self, frame_id: str) -> Transform3D:
        """Vehicle LiDAR -> world: ``p_w = R_nw (R_ln p + t_ln) + t_nw`` (format doc 4.3)."""
        lidar_to_novatel = self._calib("vehicle", frame_id, "calib_lidar_to_novatel_path")
        novatel_to_world = self._calib("vehicle", frame_id, "calib_novatel_to_world_path")
        return novatel_to_world @ lidar_to_novatel

    def infra_lidar_to_world(self, frame_id: str) -> Transform3D:
        """Infrastructure virtual LiDAR -> world (``virtuallidar_to_world``)."""
        return self._calib("infrastructure", frame_id, "calib_virtuallidar_to_world_path")

    def infra_to_vehicle(self, infra_frame: str, vehicle_frame: str, offset=(0.0, 0.0)) -> Transform3D:
        """Infra LiDAR -> vehicle LiDAR with the SPD system error offset (format doc 4.4).

        ``p_veh = T_world->veh(T_inf->world(p_inf)) + [dx, dy, 0]``: the offset is added in
        the vehicle-LiDAR frame after the whole chain.
        """
        chain = self.vehicle_lidar_to_world(vehicle_frame).inverse() @ self.infra_lidar_to_world(infra_frame)
        shift = np.array([float(offset[0]), float(offset[1]), 0.0])
        return Transform3D(chain.R, chain.t + shift)

    def camera(self, side: str, frame_id: str) -> tuple[np.ndarray, Transform3D]:
        """(K (3, 3) float64 pixels, LiDAR -> camera transform) of a frame's camera."""
        path = self._file(side, frame_id, "calib_camera_intrinsic_path")
        K = _intrinsics(_read_json(path), path)
        return K, self._calib(side, frame_id, _TO_CAMERA_KEY[side])

    # --- sensor data
    def points(self, side: str, frame_id: str) -> np.ndarray:
        """(N, 4) float32 x, y, z, intensity in the side's LiDAR frame."""
        return read_pcd(self._file(side, frame_id, "pointcloud_path"))

    def image(self, side: str, frame_id: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB camera image."""
        path = self._file(side, frame_id, "image_path")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{path}: not a readable image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def labels(self, kind: str, frame_id: str) -> list[Box3D]:
        """Boxes of a frame: ``vehicle`` (label/lidar), ``infrastructure`` (label/virtuallidar)
        or ``cooperative`` (cooperative/label/{vehicle_frame}.json), in that file's LiDAR frame.

        Duplicate track ids (format doc 5.3) are returned as stored.
        """
        if kind == "cooperative":
            frame_id = _name(frame_id, f"{self.root / 'cooperative' / 'label'}: frame id")
            path = self.root / "cooperative" / "label" / f"{frame_id}.json"
        elif kind in SIDE_DIRS:
            path = self._file(kind, frame_id, "label_lidar_std_path")
        else:
            raise ValueError(f"label kind must be one of {LABEL_KINDS}, got {kind!r}")
        data = _read_json(path)
        if not isinstance(data, list):
            raise ValueError(f"{path}: a label file must be a JSON array of objects")
        return [_box(obj, f"{path}: object {k}") for k, obj in enumerate(data)]

    # --- maps and splits
    def map(self, name: str) -> MapData:
        """maps/{name}.json as MapData (world frame), cached."""
        if not name:
            raise ValueError(f"{self.root / 'maps'}: empty map name (the frame has no intersection_loc)")
        if name not in self._maps:
            path = self.root / "maps" / f"{_name(name, str(self.root / 'maps') + ': map name')}.json"
            self._maps[name] = parse_map(_read_json(path), path)
        return self._maps[name]

    def split_sequences(self, split: str) -> list[str]:
        """Sorted sequence ids of a split that are present in this folder.

        ``"all"`` gives every vehicle sequence; other names are read from ``batch_split``
        of :attr:`split_file`. Sequences the split lists but this folder lacks are left out,
        so a subset of the dataset works with the full split file.
        """
        present = self.sequences()
        if split == "all":
            return sorted(present)
        path = self.split_file
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} does not exist (needed for split {split!r}; split 'all' needs none). The real "
                f"V2X-Seq-SPD does not contain {SPLIT_FILE}: it ships with the DAIR-V2X and UniV2X code "
                "(data/split_datas/); pass its path with --split-file PATH (split_file= in Python)")
        content = _read_json(path)
        batch = content.get("batch_split") if isinstance(content, dict) else None
        if not isinstance(batch, dict):
            raise ValueError(f"{path}: missing object key 'batch_split'")
        if split not in batch:
            raise KeyError(f"{path}: key 'batch_split' has no split {split!r} (has {sorted(batch)})")
        seqs = batch[split]
        if not isinstance(seqs, list):
            raise ValueError(f"{path}: key 'batch_split.{split}' must be a list of sequence ids, "
                             f"got {seqs!r:.80}")
        for k, s in enumerate(seqs):
            if not isinstance(s, str):
                raise ValueError(f"{path}: key 'batch_split.{split}[{k}]' must be a sequence id string, "
                                 f"got {s!r}")
        return sorted(s for s in seqs if s in present)
