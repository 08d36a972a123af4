"""The ego's tracking controllers: from a plan to (acceleration, curvature) at every 0.1 s step.

Two controllers, chosen by name (:data:`CONTROLLERS`, :func:`make_controller`), both within the
same :class:`~v2xwam_lite.closedloop.sim.KinematicLimits`:

* ``"waypoint"`` (:class:`WaypointController`, the default): the old law,
  :func:`~v2xwam_lite.closedloop.sim.track_waypoint` on the plan's FIRST waypoint, computed once per
  re-plan and held for the 0.5 s until the next. It is deadbeat on that one waypoint, so every
  centimetre of a plan's noise at 0.5 s becomes a control (a longitudinal error e is a speed error
  of 4 e m/s), while a constant-velocity plan is its fixed point.
* ``"pursuit"`` (:class:`PursuitController`): pure pursuit plus a speed loop, run at every 0.1 s step
  against the plan frozen in the local (world) frame between re-plans. The plan's waypoints,
  with the ego-LiDAR point where it was made as the point at time 0, form a polyline with times
  0, 0.5, 1, .. s. At each step the ego's LiDAR point is projected onto it (arc length s_p, plan
  time t_p); the look-ahead point lies ``clip(lookahead_s * v, lookahead_min, lookahead_max)``
  metres further along (extended straight past the plan's end), and the curvature is pure
  pursuit's ``kappa = 2 y / (x^2 + y^2)`` with (x, y) that point in the ego frame. The speed loop
  asks ``a = (v_plan - v) / speed_tau`` for the speed the plan implies at the look-ahead time
  t_p + ``speed_tau`` (a first-order loop of time constant tau, fed its target tau ahead, follows a
  speed ramp without lag). The plan's speed is its segment speeds |p_i - p_{i-1}| / 0.5 s at the
  segments' mid-times, linearly interpolated, held beyond the ends; a plan speed below
  :data:`STOP_V` adds :data:`STOP_BRAKE` of braking, so that the car stops in finite time instead
  of creeping. The acceleration then moves at most ``jerk_max * dt`` from the one of the last step
  and stays within [a_min, a_max]; the curvature within +-kappa_max. A stopped car holds still with
  zero acceleration (the next start is not delayed by a remembered brake). The defaults
  (look-ahead 0.7 s within 2.5-15 m, tau 0.5 s) follow the logged expert's turns within about
  0.3 m laterally when its own future is the plan.

Every policy row of a table goes through the same controller; the privileged expert is the
simulator's own driver and bypasses control by design (it is the ceiling, not a plan).
"""
from __future__ import annotations

import math

import numpy as np

from .sim import (
    LOOKAHEAD_MAX,
    LOOKAHEAD_MIN,
    LOOKAHEAD_S,
    PLAN_DT,
    SPEED_TAU,
    KinematicLimits,
    nearest_segment,
    track_waypoint,
)

CONTROLLERS = ("waypoint", "pursuit")
STOP_V = 0.1                   # m/s: a plan speed below this asks to stop
STOP_BRAKE = 0.5               # m/s^2 of braking added to the speed loop when the plan asks to stop


def _to_local(traj, pose) -> np.ndarray:
    """(T, 2) ego-frame points -> local frame, for the ego-LiDAR pose (x, y, yaw)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    traj = np.asarray(traj, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([x + c * traj[:, 0] - s * traj[:, 1], y + s * traj[:, 0] + c * traj[:, 1]])


class WaypointController:
    """The old law: :func:`track_waypoint` on the plan's first waypoint, held between re-plans."""

    name = "waypoint"

    def __init__(self, limits: KinematicLimits, dt: float = PLAN_DT):
        self.limits, self.dt = limits, dt
        self.control: tuple[float, float] | None = None

    def replan(self, traj, pose, v: float) -> None:
        """A new plan (T, 2) in the ego-LiDAR frame at ``pose`` (x, y, yaw) and speed ``v``."""
        self.control = track_waypoint(np.asarray(traj)[0], v, self.limits, self.dt)

    def step(self, pose, v: float) -> tuple[float, float]:
        """(acceleration, curvature) for the next 0.1 s step."""
        if self.control is None:
            raise ValueError("WaypointController.step: no plan yet (call replan first)")
        return self.control

    def reset(self) -> None:
        """Forget the plan (the ego was put back onto the log)."""
        self.control = None


class PursuitController:
    """Pure pursuit on a look-ahead point along the frozen plan, a speed loop, jerk-limited (module doc).

    Attributes:
        limits: KinematicLimits (a_min, a_max, kappa_max, jerk_max). dt: the control step, s.
        lookahead_s: seconds of look-ahead of the steering (distance = lookahead_s * v).
        lookahead_min, lookahead_max: bounds of the look-ahead distance, metres.
        speed_tau: time constant of the speed loop, s.
        a: the acceleration of the last step (the jerk limit's reference).
    """

    name = "pursuit"

    def __init__(self, limits: KinematicLimits, dt: float = 0.1, lookahead_s: float = LOOKAHEAD_S,
                 lookahead_min: float = LOOKAHEAD_MIN, lookahead_max: float = LOOKAHEAD_MAX,
                 speed_tau: float = SPEED_TAU,
                 plan_dt: float = PLAN_DT):
        for name, value in (("dt", dt), ("lookahead_s", lookahead_s), ("lookahead_min", lookahead_min),
                            ("speed_tau", speed_tau), ("plan_dt", plan_dt)):
            if not value > 0:
                raise ValueError(f"PursuitController: {name} must be > 0, got {value}")
        if lookahead_max < lookahead_min:
            raise ValueError(f"PursuitController: lookahead_max ({lookahead_max}) must be >= lookahead_min "
                             f"({lookahead_min})")
        self.limits, self.dt, self.plan_dt = limits, dt, plan_dt
        self.lookahead_s, self.lookahead_min, self.lookahead_max = lookahead_s, lookahead_min, lookahead_max
        self.speed_tau = speed_tau
        self.a = 0.0
        self.pts: np.ndarray | None = None

    # ----------------------------------------------------------------- the frozen plan
    def replan(self, traj, pose, v: float) -> None:
        """Freeze plan ``traj`` (T, 2), in the ego-LiDAR frame at ``pose`` (x, y, yaw), in the local frame."""
        traj = np.asarray(traj, dtype=np.float64)
        if traj.ndim != 2 or traj.shape[1] != 2 or not len(traj):
            raise ValueError(f"PursuitController.replan: the plan must be (T, 2), got {traj.shape}")
        start = np.asarray(pose[:2], dtype=np.float64)[None]
        self.pts = np.vstack([start, _to_local(traj, pose)])                    # (T+1, 2)
        seg = np.hypot(*np.diff(self.pts, axis=0).T)                           # (T,)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])                        # (T+1,) arc length
        self.times = np.arange(len(self.pts)) * self.plan_dt                    # (T+1,)
        self.seg_speed = seg / self.plan_dt                                     # (T,)
        moving = np.flatnonzero(seg > 1e-6)
        last = int(moving[-1]) if moving.size else None
        self.end_dir = None if last is None else (self.pts[last + 1] - self.pts[last]) / seg[last]

    def reset(self) -> None:
        """Forget the plan and the last acceleration (the ego was put back onto the log)."""
        self.pts, self.a = None, 0.0

    def project(self, xy) -> tuple[float, float]:
        """(arc length, plan time) of point ``xy`` projected onto the frozen plan."""
        k, u, _ = nearest_segment(self.pts, xy)
        return float(self.s[k] + u * (self.s[k + 1] - self.s[k])), float(self.times[k] + u * self.plan_dt)

    def point_at(self, s: float) -> np.ndarray:
        """The plan's point at arc length ``s`` (past the end: straight on along its last direction)."""
        total = float(self.s[-1])
        if s >= total:
            end = self.pts[-1]
            return end if self.end_dir is None else end + (s - total) * self.end_dir
        k = min(int(np.searchsorted(self.s, s, side="right")) - 1, len(self.s) - 2)
        seg = self.s[k + 1] - self.s[k]
        u = 0.0 if seg <= 0 else (s - self.s[k]) / seg
        return self.pts[k] + u * (self.pts[k + 1] - self.pts[k])

    def plan_speed(self, t: float) -> float:
        """The speed the plan implies at plan time ``t``, m/s (segment speeds at their mid-times)."""
        mids = (np.arange(len(self.seg_speed)) + 0.5) * self.plan_dt
        return float(np.interp(t, mids, self.seg_speed))

    def lookahead(self, v: float) -> float:
        """Look-ahead distance at speed ``v``, metres."""
        return float(np.clip(self.lookahead_s * v, self.lookahead_min, self.lookahead_max))

    # ----------------------------------------------------------------- one step
    def step(self, pose, v: float) -> tuple[float, float]:
        """(acceleration, curvature) for the next ``dt`` step from the ego-LiDAR ``pose`` and speed ``v``."""
        if self.pts is None:
            raise ValueError("PursuitController.step: no plan yet (call replan first)")
        lim = self.limits
        x, y, yaw = pose
        s_p, t_p = self.project(np.array([x, y]))
        if self.end_dir is None:                        # a plan that stays where it is: stop, straight
            kappa, v_goal = 0.0, 0.0
        else:
            px, py = self.point_at(s_p + self.lookahead(v)) - np.array([x, y])
            c, s = math.cos(yaw), math.sin(yaw)
            lx, ly = c * px + s * py, -s * px + c * py                            # ego frame
            d2 = lx * lx + ly * ly
            kappa = 0.0 if d2 < 1e-12 else 2.0 * ly / d2
            v_goal = self.plan_speed(t_p + self.speed_tau)
        a_want = (v_goal - v) / self.speed_tau
        if v_goal < STOP_V:
            a_want -= STOP_BRAKE                        # reach zero in finite time, not asymptotically
        if v <= 0.0 and a_want <= 0.0:
            a = 0.0                                     # stopped and asked to stay: hold still
        else:
            ref = max(self.a, 0.0) if v <= 0.0 else self.a
            step = lim.jerk_max * self.dt
            a = float(np.clip(np.clip(a_want, ref - step, ref + step), lim.a_min, lim.a_max))
        self.a = a
        return a, float(np.clip(kappa, -lim.kappa_max, lim.kappa_max))


def make_controller(name: str, limits: KinematicLimits):
    """The controller called ``name`` (one of :data:`CONTROLLERS`) within ``limits``."""
    if name == "waypoint":
        return WaypointController(limits)
    if name == "pursuit":
        return PursuitController(limits)
    raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
