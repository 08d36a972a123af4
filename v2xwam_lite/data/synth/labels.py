"""Side and cooperative labels (docs/V2X_SEQ_SPD_FORMAT.md section 5) with consistent track ids and tokens.

A side label holds every actor within that sensor's range with at least
``min_label_points`` returns in that frame's cloud; the ego is never in the vehicle-side
or cooperative labels (the RSU labels it). ``SPDWriter`` writes the same boxes to
label/lidar and label/camera. Cooperative labels are the union of both sides' sets, posed
at the vehicle point-cloud time in the vehicle-LiDAR frame, with ``from_side`` "veh",
"inf" or "coop" and consistent cooperative track ids.
"""
from __future__ import annotations

import math
import uuid
from dataclasses import dataclass

import numpy as np

from ...geometry import Transform3D, wrap_angle
from ..spd_read import Box3D
from .camera import Camera, box_2d
from .options import IDS_PER_SCENE
from .traffic import Scene

_TOKEN_NS = uuid.UUID("6ba7b812-9dad-11d1-80b4-00c04fd430c8")  # uuid.NAMESPACE_OID


@dataclass
class SceneIds:
    """Per-actor track ids of the three id spaces, and the token namespace of a scene."""

    veh: list
    inf: list
    coop: list
    seed: int
    index: int

    @staticmethod
    def make(rng, seed: int, index: int, n: int) -> SceneIds:
        base = 1 + IDS_PER_SCENE * index
        ids = [[f"{base + int(k):06d}" for k in rng.permutation(IDS_PER_SCENE - 1)[:n]] for _ in range(3)]
        return SceneIds(*ids, seed, index)

    def token(self, side: str, frame_id: str, actor: int) -> str:
        return str(uuid.uuid3(_TOKEN_NS, f"{self.seed}/{self.index}/{side}/{frame_id}/{actor}"))


def actor_boxes(actors: list, x, y, yaw, alive, skip: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(K,) actor indices and (K, 7) boxes of the live actors at one time (local frame)."""
    idx = np.array([i for i in range(len(actors)) if alive[i] and i != skip], dtype=np.int64)
    boxes = np.array([[x[i], y[i], actors[i].h / 2, actors[i].l, actors[i].w, actors[i].h, yaw[i]]
                      for i in idx]).reshape(-1, 7)
    return idx, boxes


def _occlusion(n_points: int) -> int:
    """DAIR occluded_state from the return count: 0 (>= 40), 1 (>= 10), 2 (fewer)."""
    return 0 if n_points >= 40 else 1 if n_points >= 10 else 2


def _alpha(cam: Camera, box: np.ndarray) -> float:
    """KITTI observation angle: rotation_y minus the viewing ray angle, in the camera frame."""
    T = cam.local_to_camera
    centre = T.apply(box[None, :3])[0]
    heading = T.R @ np.array([math.cos(box[6]), math.sin(box[6]), 0.0])
    ry = math.atan2(-heading[2], heading[0])
    return float(wrap_angle(ry - math.atan2(centre[0], centre[2])))


def side_labels(scene: Scene, sensor_to_local: Transform3D, cam: Camera, idx: np.ndarray, boxes: np.ndarray,
                hits: np.ndarray, max_range: float, track_ids: list, token) -> dict[int, Box3D]:
    """Boxes of actors with >= min_label_points returns within ``max_range``, in the sensor frame.

    Args:
        idx, boxes: live actors and their (K, 7) local boxes; hits: (N,) index into them
        (-1 ground, >= K static objects); track_ids: per-actor track id of this side;
        token: callable actor index -> token.
    Returns:
        actor index -> Box3D.
    """
    counts = np.bincount(hits[(hits >= 0) & (hits < len(idx))], minlength=len(idx))
    to_sensor = sensor_to_local.inverse()
    out = {}
    for k, i in enumerate(idx):
        if counts[k] < max(1, scene.junction.opt.min_label_points):
            continue
        centre = to_sensor.apply(boxes[k:k + 1, :3])[0]
        if math.hypot(centre[0], centre[1]) > max_range:
            continue
        a = scene.actors[i]
        box2d, trunc = box_2d(cam, boxes[k])
        extra = {"truncated_state": trunc, "occluded_state": _occlusion(int(counts[k])),
                 "alpha": _alpha(cam, boxes[k]) if box2d else 0.0,
                 "2d_box": box2d or {"xmin": 0.0, "ymin": 0.0, "xmax": 0.0, "ymax": 0.0}}
        yaw = float(wrap_angle(boxes[k, 6] - sensor_to_local.yaw))
        out[int(i)] = Box3D(a.type, track_ids[i], *map(float, centre), a.l, a.w, a.h, yaw, token(int(i)),
                            extra)
    return out


def cooperative_labels(scene: Scene, veh: dict, inf: dict, ids: SceneIds, veh_to_local: Transform3D,
                       state, frames: tuple) -> list[Box3D]:
    """Union of both sides' labelled actors, true poses at the vehicle time, vehicle-LiDAR frame.

    Args:
        veh, inf: actor index -> Box3D of the two sides (inf posed at the infra time);
        state: (x, y, yaw, alive) at the vehicle point-cloud time; frames: (vehicle frame,
        infra frame, vehicle pc timestamp, infra pc timestamp) strings.
    """
    x, y, yaw, alive = state
    to_veh = veh_to_local.inverse()
    out = []
    for i in sorted(set(veh) | set(inf)):
        if i == 0 or not alive[i]:
            continue
        a = scene.actors[i]
        centre = to_veh.apply(np.array([[x[i], y[i], a.h / 2]]))[0]
        side = "coop" if i in veh and i in inf else "veh" if i in veh else "inf"
        vb, ib = veh.get(i), inf.get(i)
        ref = vb or ib
        extra = {k: ref.extra[k] for k in ("truncated_state", "occluded_state", "alpha", "2d_box")}
        extra.update({"from_side": side, "veh_frame_id": frames[0], "inf_frame_id": frames[1],
                      "veh_pointcloud_timestamp": frames[2], "inf_pointcloud_timestamp": frames[3],
                      "veh_track_id": vb.track_id if vb else "-1",
                      "inf_track_id": ib.track_id if ib else "-1",
                      "veh_token": vb.token if vb else "-1", "inf_token": ib.token if ib else "-1"})
        rel_yaw = float(wrap_angle(yaw[i] - veh_to_local.yaw))
        out.append(Box3D(a.type, ids.coop[i], *map(float, centre), a.l, a.w, a.h, rel_yaw, ref.token, extra))
    return out
