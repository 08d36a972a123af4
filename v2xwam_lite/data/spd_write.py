"""V2X-Seq-SPD on-disk layout, write side: :class:`SPDWriter` (used by the simulator and by tests).

It writes every file in the layout that :class:`~v2xwam_lite.data.spd_read.SPDLayout` reads
(docs/V2X_SEQ_SPD_FORMAT.md): calibration ``{"rotation", "translation"}`` with nested
``[[tx], [ty], [tz]]`` translations (``lidar_to_novatel`` wrapped in ``"transform"``), side
and cooperative labels with every documented key, timestamps as strings of integer
microseconds, maps with ``"(x, y)"`` point strings, the split file and the three
data_info.json files.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Transform3D
from .pcd import write_pcd
from .spd_read import (
    DATA_INFO,
    SIDE_DIRS,
    SPLIT_FILE,
    Box3D,
    MapData,
    check_time_order,
    finite_array,
    finite_number,
    frame_key,
)

_COOP_KEYS = ("from_side", "veh_pointcloud_timestamp", "inf_pointcloud_timestamp", "veh_frame_id",
              "inf_frame_id", "veh_track_id", "inf_track_id", "veh_token", "inf_token")
_TOKEN_NAMESPACE = uuid.UUID("6ba7b811-9dad-11d1-80b4-00c04fd430c8")  # uuid.NAMESPACE_URL


def _check_id(value, what: str) -> str:
    if not isinstance(value, str) or not value.isdigit():
        raise ValueError(f"{what} must be a string of digits (e.g. '000009'), got {value!r}")
    return value


def _rt_json(T: Transform3D) -> dict:
    """{"rotation": 3x3, "translation": [[tx], [ty], [tz]]} as in the real calibration files."""
    return {"rotation": np.asarray(T.R, dtype=float).tolist(),
            "translation": [[float(v)] for v in np.asarray(T.t, dtype=float).reshape(3)]}


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f)


def _write_atomic(path: Path, obj) -> None:
    """Write JSON to a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_image(path: Path, rgb) -> None:
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"{path}: image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90]):
        raise OSError(f"{path}: could not write the JPEG image")


def _label_json(box: Box3D, token_seed: str) -> dict:
    """A side-label record with every key of format doc 5.1 (zeros where ``extra`` has none)."""
    ex = box.extra
    rec = {"token": box.token or str(uuid.uuid3(_TOKEN_NAMESPACE, token_seed)),
           "type": box.type, "track_id": str(box.track_id),
           "truncated_state": ex.get("truncated_state", 0), "occluded_state": ex.get("occluded_state", 0),
           "alpha": ex.get("alpha", 0.0),
           "2d_box": ex.get("2d_box", {"xmin": 0.0, "ymin": 0.0, "xmax": 0.0, "ymax": 0.0}),
           "3d_dimensions": {"l": float(box.l), "w": float(box.w), "h": float(box.h)},
           "3d_location": {"x": float(box.x), "y": float(box.y), "z": float(box.z)},
           "rotation": float(box.yaw)}
    rec.update({k: v for k, v in ex.items() if k not in rec})
    return rec


def _split_ranges(fids: list[str]) -> list[dict]:
    """Contiguous runs of consecutive frame ids -> valid_frames_splits entries."""
    runs: list[list[str]] = []
    for f in fids:
        if runs and int(f) == int(runs[-1][-1]) + 1:
            runs[-1].append(f)
        else:
            runs.append([f])
    return [{"start_frame_id": r[0], "end_frame_id": r[-1]} for r in runs]


def _map_json(map_data: MapData) -> dict:
    """MapData -> maps/*.json content with "(x, y)" point strings."""
    def pts(a):
        return [f"({float(x)!r}, {float(y)!r})" for x, y in np.asarray(a, dtype=float).reshape(-1, 2)]
    lanes = {ln.id: {"lane_type": ln.lane_type, "turn_direction": ln.turn_direction,
                     "is_intersection": bool(ln.is_intersection), "has_traffic_control": False,
                     "l_neighbor_id": None, "r_neighbor_id": None,
                     "predecessors": list(ln.predecessors), "successors": list(ln.successors),
                     "centerline": pts(ln.centerline), "left_boundary": pts(ln.left_boundary),
                     "right_boundary": pts(ln.right_boundary)} for ln in map_data.lanes}
    return {"LANE": lanes,
            "JUNCTION": {str(k): {"polygon": pts(p)} for k, p in enumerate(map_data.junctions)},
            "CROSSWALK": {str(k): {"polygon": pts(p)} for k, p in enumerate(map_data.crosswalks)},
            "STOPLINE": {}}


class SPDWriter:
    """Writes the V2X-Seq-SPD layout (used by the simulator and by tests).

    Frames, maps and the PCD/JPEG/calibration/label files are written as they are
    added; :meth:`finalize` writes cooperative labels and the split file, then the three
    data_info.json files last, each atomically (temporary file + rename). A writer
    killed before :meth:`finalize` therefore leaves a folder :class:`SPDLayout` rejects.
    """

    def __init__(self, root, overwrite: bool = False):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise NotADirectoryError(f"{self.root} exists and is not a folder")
        if self.root.is_dir() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{self.root} is not empty (pass overwrite=True to replace its SPD "
                                      "layout)")
            self._clear()
        self.root.mkdir(parents=True, exist_ok=True)
        self._vehicle: dict[str, dict] = {}
        self._infra: dict[str, dict] = {}
        self._pairs: dict[str, dict] = {}
        self._coop: dict[str, list[Box3D]] = {}
        self._split: dict[str, list[str]] | None = None

    def _clear(self) -> None:
        """Remove an earlier SPD layout (data_info files first); other files stay."""
        for rel in DATA_INFO.values():
            (self.root / rel).unlink(missing_ok=True)
        (self.root / SPLIT_FILE).unlink(missing_ok=True)
        for name in (*SIDE_DIRS.values(), "cooperative", "maps"):
            shutil.rmtree(self.root / name, ignore_errors=True)

    def _frame_files(self, side_dir: str, fid: str, points, image, pcd_data: str) -> Path:
        base = self.root / side_dir
        _write_image(base / "image" / f"{fid}.jpg", image)
        (base / "velodyne").mkdir(parents=True, exist_ok=True)
        write_pcd(base / "velodyne" / f"{fid}.pcd", points, data=pcd_data)
        return base

    @staticmethod
    def _labels(base: Path, fid: str, folder: str, labels, side: str) -> None:
        recs = [_label_json(b, f"{side}/{fid}/{k}/{b.type}/{b.track_id}") for k, b in enumerate(labels)]
        _write_json(base / "label" / folder / f"{fid}.json", recs)
        _write_json(base / "label" / "camera" / f"{fid}.json", recs)

    @staticmethod
    def _intrinsic_json(K) -> dict:
        K = finite_array(K, ((3, 3),), "camera matrix K")
        return {"cam_K": K.reshape(9).tolist(), "cam_D": [0.0, 0.0, 0.0, 0.0, 0.0]}

    def _new_frame(self, records: dict, fid: str, seq: str, what: str) -> None:
        _check_id(fid, f"{what} frame_id")
        _check_id(seq, f"{what} sequence_id")
        if fid in records:
            raise ValueError(f"{what} frame {fid} was already added")

    def add_vehicle_frame(self, frame_id, sequence_id, *, points, image, K, lidar_to_camera: Transform3D,
                          lidar_to_novatel: Transform3D, novatel_to_world: Transform3D, labels,
                          image_timestamp_us: int, pointcloud_timestamp_us: int, intersection: str,
                          pcd_data: str = "binary_compressed") -> None:
        """Write one vehicle frame and record it for vehicle-side/data_info.json.

        Args:
            points: (N, 3) or (N, 4) vehicle-LiDAR points; image: (H, W, 3) uint8 RGB;
            K: (3, 3) intrinsics; labels: Box3D in the vehicle-LiDAR frame, written to both
            label/lidar and label/camera; timestamps: integer microseconds.
        """
        self._new_frame(self._vehicle, frame_id, sequence_id, "vehicle")
        fid, intrinsic = frame_id, self._intrinsic_json(K)
        base = self._frame_files("vehicle-side", fid, points, image, pcd_data)
        _write_json(base / "calib" / "camera_intrinsic" / f"{fid}.json", intrinsic)
        _write_json(base / "calib" / "lidar_to_camera" / f"{fid}.json", _rt_json(lidar_to_camera))
        _write_json(base / "calib" / "lidar_to_novatel" / f"{fid}.json",
                    {"transform": _rt_json(lidar_to_novatel)})
        _write_json(base / "calib" / "novatel_to_world" / f"{fid}.json", _rt_json(novatel_to_world))
        self._labels(base, fid, "lidar", labels, "vehicle")
        self._vehicle[fid] = {
            "image_path": f"image/{fid}.jpg", "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "calib_lidar_to_camera_path": f"calib/lidar_to_camera/{fid}.json",
            "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{fid}.json",
            "calib_novatel_to_world_path": f"calib/novatel_to_world/{fid}.json",
            "label_camera_std_path": f"label/camera/{fid}.json",
            "label_lidar_std_path": f"label/lidar/{fid}.json",
            "intersection_loc": str(intersection), "image_timestamp": str(int(image_timestamp_us)),
            "pointcloud_timestamp": str(int(pointcloud_timestamp_us)), "frame_id": fid,
            "start_frame_id": fid, "end_frame_id": fid, "num_frames": 1, "sequence_id": sequence_id}

    def add_infra_frame(self, frame_id, sequence_id, *, points, image, K, virtuallidar_to_camera: Transform3D,
                        virtuallidar_to_world: Transform3D, labels, image_timestamp_us: int,
                        pointcloud_timestamp_us: int, intersection: str,
                        pcd_data: str = "binary_compressed") -> None:
        """Write one infrastructure frame and record it (labels go to label/virtuallidar and label/camera)."""
        self._new_frame(self._infra, frame_id, sequence_id, "infrastructure")
        fid, intrinsic = frame_id, self._intrinsic_json(K)
        base = self._frame_files("infrastructure-side", fid, points, image, pcd_data)
        _write_json(base / "calib" / "camera_intrinsic" / f"{fid}.json", intrinsic)
        _write_json(base / "calib" / "virtuallidar_to_camera" / f"{fid}.json",
                    _rt_json(virtuallidar_to_camera))
        _write_json(base / "calib" / "virtuallidar_to_world" / f"{fid}.json", _rt_json(virtuallidar_to_world))
        self._labels(base, fid, "virtuallidar", labels, "infrastructure")
        # one simulated roadside unit: camera/LiDAR identifiers are fixed strings
        self._infra[fid] = {
            "image_path": f"image/{fid}.jpg", "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{fid}.json",
            "calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{fid}.json",
            "label_camera_std_path": f"label/camera/{fid}.json",
            "label_lidar_std_path": f"label/virtuallidar/{fid}.json",
            "intersection_loc": str(intersection), "camera_ip": "127_0_0_1", "camera_id": "0",
            "lidar_id": "0", "image_timestamp": str(int(image_timestamp_us)),
            "pointcloud_timestamp": str(int(pointcloud_timestamp_us)),
            "frame_id": fid, "valid_frames_splits": [], "num_frames": 1, "sequence_id": sequence_id}

    def add_pair(self, vehicle_frame, infrastructure_frame, sequence_id, offset=(0.0, 0.0)) -> None:
        """Record a cooperative pair; ``offset`` is the system error (dx, dy) in metres."""
        _check_id(vehicle_frame, "vehicle_frame")
        _check_id(infrastructure_frame, "infrastructure_frame")
        _check_id(sequence_id, "pair sequence_id")
        if vehicle_frame in self._pairs:
            raise ValueError(f"vehicle frame {vehicle_frame} was already paired")
        dx, dy = (finite_number(v, f"system_error_offset of pair {vehicle_frame}") for v in offset)
        self._pairs[vehicle_frame] = {
            "vehicle_frame": vehicle_frame, "infrastructure_frame": infrastructure_frame,
            "vehicle_sequence": sequence_id, "infrastructure_sequence": sequence_id,
            "system_error_offset": {"delta_x": dx, "delta_y": dy}}

    def add_cooperative_labels(self, vehicle_frame, boxes) -> None:
        """Cooperative boxes of a vehicle frame (vehicle-LiDAR frame); written by :meth:`finalize`.

        ``Box3D.extra`` may hold from_side, veh_/inf_ track ids, tokens, frame ids and
        timestamps; missing ones are filled from the frame and its pair ("-1" when absent).
        """
        _check_id(vehicle_frame, "vehicle_frame")
        self._coop[vehicle_frame] = list(boxes)

    def add_map(self, name: str, map_data: MapData) -> None:
        """Write maps/{name}.json."""
        if not name or "/" in name or "\\" in name:
            raise ValueError(f"map name must be a plain file stem, got {name!r}")
        _write_json(self.root / "maps" / f"{name}.json", _map_json(map_data))

    def set_split(self, split: dict) -> None:
        """Sequence ids per split name, written as ``batch_split`` by :meth:`finalize`."""
        if not isinstance(split, dict):
            raise ValueError("split must be a dict of split name -> sequence ids, "
                             f"got {type(split).__name__}")
        self._split = {str(k): [_check_id(s, f"split {k!r} sequence id") for s in v]
                       for k, v in split.items()}

    # --- finalize
    def _coop_json(self, vf: str, boxes: list[Box3D]) -> list[dict]:
        pair = self._pairs.get(vf, {})
        inf = pair.get("infrastructure_frame", "-1")
        veh_ts = self._vehicle[vf]["pointcloud_timestamp"]
        inf_ts = self._infra[inf]["pointcloud_timestamp"] if inf in self._infra else "-1"
        out = []
        for k, b in enumerate(boxes):
            rec = _label_json(b, f"cooperative/{vf}/{k}/{b.type}/{b.track_id}")
            seen_by_vehicle = b.extra.get("from_side", "veh") != "inf"
            defaults = {"from_side": "veh", "veh_pointcloud_timestamp": veh_ts,
                        "inf_pointcloud_timestamp": inf_ts, "veh_frame_id": vf, "inf_frame_id": inf,
                        "veh_track_id": rec["track_id"] if seen_by_vehicle else "-1", "inf_track_id": "-1",
                        "veh_token": rec["token"] if seen_by_vehicle else "-1", "inf_token": "-1"}
            for key in _COOP_KEYS:
                rec[key] = b.extra.get(key, defaults[key])
            out.append(rec)
        return out

    @staticmethod
    def _fill_sequences(records: dict[str, dict], infra: bool) -> list[dict]:
        """data_info records sorted by frame id with start/end_frame_id, num_frames filled."""
        by_seq: dict[str, list[str]] = {}
        for fid, rec in records.items():
            by_seq.setdefault(rec["sequence_id"], []).append(fid)
        for fids in by_seq.values():
            fids.sort(key=frame_key)
            for fid in fids:
                rec = records[fid]
                rec["num_frames"] = len(fids)
                if infra:
                    rec["valid_frames_splits"] = _split_ranges(fids)
                else:
                    rec["start_frame_id"], rec["end_frame_id"] = fids[0], fids[-1]
        return [records[f] for f in sorted(records, key=frame_key)]

    def _split_json(self) -> dict:
        """The split file: batch_split plus the frame lists of its sequences (real file schema)."""
        def frames(records, split_seqs):
            return sorted((f for f, r in records.items() if r["sequence_id"] in split_seqs), key=frame_key)
        out = {"batch_split": self._split, "vehicle_split": {}, "infrastructure_split": {},
               "cooperative_split": {}}
        for name, seqs in self._split.items():
            seqs = set(seqs)
            out["vehicle_split"][name] = frames(self._vehicle, seqs)
            out["infrastructure_split"][name] = frames(self._infra, seqs)
            out["cooperative_split"][name] = sorted(
                (v for v, p in self._pairs.items() if p["vehicle_sequence"] in seqs), key=frame_key)
        return out

    def finalize(self, keep_cooperative: bool = True) -> None:
        """Write cooperative labels, the split file, then the three data_info.json files (last, atomic).

        A writer may be finalized again after adding more frames (a folder that grows keyframe by
        keyframe, as in closed-loop driving); every cooperative label file it holds is then written
        again. ``keep_cooperative`` False forgets the cooperative labels once written, so that each
        label file is written once instead of at every call.
        """
        for what, frames in (("pair", self._pairs), ("cooperative labels", self._coop)):
            unknown = sorted(set(frames) - set(self._vehicle), key=frame_key)
            if unknown:
                raise ValueError(f"{what} given for vehicle frames never added: {unknown[:5]}")
        check_time_order(self._vehicle, str(self.root / DATA_INFO["vehicle"]))
        check_time_order(self._infra, str(self.root / DATA_INFO["infrastructure"]))
        for vf, boxes in self._coop.items():
            _write_json(self.root / "cooperative" / "label" / f"{vf}.json", self._coop_json(vf, boxes))
        if not keep_cooperative:
            self._coop.clear()
        if self._split is not None:
            _write_json(self.root / SPLIT_FILE, self._split_json())
        pairs = [self._pairs[v] for v in sorted(self._pairs, key=frame_key)]
        _write_atomic(self.root / DATA_INFO["vehicle"], self._fill_sequences(self._vehicle, infra=False))
        _write_atomic(self.root / DATA_INFO["infrastructure"], self._fill_sequences(self._infra, infra=True))
        _write_atomic(self.root / DATA_INFO["cooperative"], pairs)
