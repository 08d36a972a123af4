"""Camera images by pinhole projection of the scene (OpenCV polygons, painter's order by distance).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ...geometry import Transform3D
from .world import Junction, arm_points

_GROUND_COLORS = {"pavement": (150, 148, 140), "asphalt": (72, 74, 78), "white": (235, 235, 235),
                  "yellow": (230, 190, 40)}
_BOX_SIGNS = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                       [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]], dtype=np.float64)
# visible faces of a box (bottom never seen): corner indices and outward normal in the box frame
_BOX_FACES = (((4, 5, 6, 7), (0, 0, 1)), ((0, 1, 5, 4), (1, 0, 0)), ((2, 3, 7, 6), (-1, 0, 0)),
              ((1, 2, 6, 5), (0, -1, 0)), ((3, 0, 4, 7), (0, 1, 0)))
_LIGHT = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])


@dataclass
class Camera:
    """A pinhole camera: intrinsics ``K`` (3, 3) and ``local_to_camera`` (z forward, x right, y down)."""

    K: np.ndarray
    local_to_camera: Transform3D
    width: int
    height: int

    @property
    def position(self) -> np.ndarray:
        return self.local_to_camera.inverse().t


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """(3, 3) K of a square-pixel camera with the principal point at the image centre."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def camera_to_parent(position, yaw: float, pitch: float) -> Transform3D:
    """Camera pose in a parent frame (x forward, z up): heading ``yaw``, ``pitch`` down, radians."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)])
    r = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    return Transform3D(np.column_stack([r, np.cross(f, r), f]), np.asarray(position, dtype=np.float64))


def _clip(poly: np.ndarray, k: int, bound: float, above: bool) -> np.ndarray:
    """Sutherland-Hodgman: the part of a polygon with coordinate k >= bound (above) or <= bound."""
    out = []
    sign = 1.0 if above else -1.0
    for i in range(len(poly)):
        p, q = poly[i], poly[(i + 1) % len(poly)]
        fp, fq = sign * (p[k] - bound), sign * (q[k] - bound)
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            out.append(p + (q - p) * (fp / (fp - fq)))
    return np.array(out).reshape(-1, poly.shape[1])


def project_polygon(cam: Camera, poly: np.ndarray) -> np.ndarray:
    """Local (P, 3) polygon -> image (Q, 2) pixels, clipped at z = 0.3 m and to a guard band."""
    pc = cam.local_to_camera.apply(poly)
    if pc[:, 2].max() <= 0.3:
        return np.zeros((0, 2))
    if pc[:, 2].min() < 0.3:
        pc = _clip(pc, 2, 0.3, True)
    uv = (pc @ cam.K.T)[:, :2] / pc[:, 2:3]
    W, H = cam.width, cam.height
    if uv[:, 0].min() < -W or uv[:, 0].max() > 2 * W or uv[:, 1].min() < -H or uv[:, 1].max() > 2 * H:
        for k, lo, hi in ((0, -W, 2 * W), (1, -H, 2 * H)):      # cv2 needs |coordinates| < 2^15
            uv = _clip(uv, k, lo, True) if len(uv) else uv
            uv = _clip(uv, k, hi, False) if len(uv) else uv
    return uv


def _fill(img: np.ndarray, cam: Camera, poly: np.ndarray, color) -> None:
    uv = project_polygon(cam, poly)
    if len(uv) >= 3:
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], color, cv2.LINE_AA, shift=4)


def box_corners(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a (7,) box: c + Rz(yaw) (+-l/2, +-w/2, +-h/2), bottom four first."""
    c, s = math.cos(box[6]), math.sin(box[6])
    local = _BOX_SIGNS * box[3:6] / 2
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ R.T + box[:3]


def _box_distance(p: np.ndarray, box: np.ndarray) -> float:
    """Distance from point p (3,) to the nearest point of a box."""
    c, s = math.cos(box[6]), math.sin(box[6])
    d = p - box[:3]
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    return float(np.linalg.norm(local - np.clip(local, -box[3:6] / 2, box[3:6] / 2)))


def _draw_box(img: np.ndarray, cam: Camera, box: np.ndarray, color) -> None:
    """Filled visible faces of a box, shaded by a fixed sun direction, with darker edges."""
    corners = box_corners(box)
    c, s = math.cos(box[6]), math.sin(box[6])
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    eye = cam.position
    for idx, normal in _BOX_FACES:
        face = corners[list(idx)]
        n = R @ np.array(normal, dtype=np.float64)
        if n @ (face.mean(0) - eye) >= 0:                      # back face
            continue
        shade = 0.55 + 0.45 * max(0.0, float(n @ _LIGHT))
        _fill(img, cam, face, tuple(int(v * shade) for v in color))
        uv = project_polygon(cam, face)
        if len(uv) >= 3:
            edge = tuple(int(v * shade * 0.6) for v in color)
            cv2.polylines(img, [np.round(uv * 16).astype(np.int32)], True, edge, 1, cv2.LINE_AA, shift=4)


def ground_layers(j: Junction) -> list[tuple[np.ndarray, tuple]]:
    """Ground polygons (local, z = 0) in drawing order: pavement, roads, lane marks, crosswalks."""
    o = j.opt
    L, hw, w = o.arm_length, o.half_road, o.lane_width
    r0, r1 = o.crosswalk_r
    far = L + 30.0
    polys = [(np.array([[-far, -far], [far, -far], [far, far], [-far, far]]), _GROUND_COLORS["pavement"]),
             (j.junction_polygon(), _GROUND_COLORS["asphalt"])]
    for a in j.arms:
        polys.append((arm_points(a, [o.junction_half, L, L, o.junction_half], [-hw, -hw, hw, hw]),
                      _GROUND_COLORS["asphalt"]))
        strips = [(0.1, 0.25, "yellow"), (-0.25, -0.1, "yellow"), (w - 0.075, w + 0.075, "white"),
                  (-w - 0.075, -w + 0.075, "white")]
        for q0, q1, col in strips:
            polys.append((arm_points(a, [r1 + 1.0, L, L, r1 + 1.0], [q0, q0, q1, q1]), _GROUND_COLORS[col]))
        polys.append((arm_points(a, [o.stop_r, o.stop_r + 0.4, o.stop_r + 0.4, o.stop_r], [0, 0, w, w]),
                      _GROUND_COLORS["white"]))
        for q0 in np.arange(-hw, hw - 1e-6, 1.2):
            q1 = min(q0 + 0.6, hw)
            polys.append((arm_points(a, [r0, r1, r1, r0], [q0, q0, q1, q1]), _GROUND_COLORS["white"]))
    return [(np.column_stack([p, np.zeros(len(p))]), c) for p, c in polys]


def _sky(width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 sky gradient, deeper blue at the top."""
    u = np.linspace(0.0, 1.0, height)[:, None]
    top, horizon = np.array([110, 160, 225]), np.array([205, 222, 240])
    rows = (top * (1 - u) + horizon * u).astype(np.uint8)                    # (H, 3)
    return np.repeat(rows[:, None, :], width, axis=1)


def render(cam: Camera, layers: list, solids: list) -> np.ndarray:
    """(H, W, 3) uint8 RGB image: sky, ground layers, then boxes far to near (painter's order).

    Args:
        cam: the camera; layers: :func:`ground_layers`; solids: (box (7,), colour) pairs.
    """
    img = _sky(cam.width, cam.height)
    for poly, color in layers:
        _fill(img, cam, poly, color)
    eye = cam.position
    for box, color in sorted(solids, key=lambda bc: -_box_distance(eye, bc[0])):
        _draw_box(img, cam, box, color)
    return img


def box_2d(cam: Camera, box: np.ndarray) -> tuple[dict | None, int]:
    """Image bounding box of a 3-D box (clipped to the image) and its truncation flag (0/1)."""
    corners = cam.local_to_camera.apply(box_corners(box))                     # (8, 3)
    pts = [p for p in corners if p[2] > 0.3]
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for i, k in edges:
        p, q = corners[i], corners[k]
        if (p[2] > 0.3) != (q[2] > 0.3):
            pts.append(p + (q - p) * ((0.3 - p[2]) / (q[2] - p[2])))
    if not pts:
        return None, 0
    pc = np.array(pts)
    uv = (pc @ cam.K.T)[:, :2] / pc[:, 2:3]
    lo, hi = uv.min(0), uv.max(0)
    clo, chi = np.clip(lo, 0, [cam.width, cam.height]), np.clip(hi, 0, [cam.width, cam.height])
    if np.any(chi - clo <= 0):
        return None, 0
    trunc = int(len(pts) < 8 or np.any(clo != lo) or np.any(chi != hi))
    return {"xmin": float(clo[0]), "ymin": float(clo[1]), "xmax": float(chi[0]), "ymax": float(chi[1])}, trunc
