"""The frame index: which frames of an SPD-layout folder make each sample (metadata only).

One sample per current vehicle frame t that has H history frames and T future frames
at ``step_dt`` (0.5 s). Frames are chosen BY TIMESTAMP: for an offset k * step_dt the
frame of the same sequence whose point-cloud timestamp is nearest is taken if it lies
within 0.06 s, so a full 10 Hz folder and a 2 Hz keyframe-only folder give the same
sample for the same vehicle frame. Roadside history frames are matched the same way
within half a step (``INFRA_MATCH_TOL``).

The index also checks, once per file, that every file a sample needs exists: a missing
vehicle file skips the sample, a missing infrastructure file makes it infra_valid False
or leaves a history slot zero, a missing cooperative label file makes those steps
world_valid False (in ``strict`` mode each raises FileNotFoundError naming the file).

The route command (Sec. 4.1.1 says only "from the sequence-level navigation destination,
never from future waypoints"): the destination is the LAST pose of the sequence, expressed
in the current ego frame. Its heading change above +35 deg is ``left`` (1), below -35 deg
``right`` (2); otherwise a destination closer than 15 m is ``stop`` (3), else ``follow`` (0).
See :func:`route_command`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..contract import COMMANDS
from ..geometry import wrap_angle
from .spd_read import DATA_INFO, SIDE_DIRS, SPDLayout

MATCH_TOL = 0.06                        # seconds: a frame within this of the wanted time is taken
# Roadside frames arrive with their own latency, which drifts from frame to frame (tens to hundreds
# of ms), so their history is matched within half a step: the nearest roadside sweep to each wanted
# time, as a receiver buffering messages would use. Each is placed in the ego frame by its own pose.
INFRA_MATCH_TOL = 0.25
FOLLOW, LEFT, RIGHT, STOP = (COMMANDS.index(c) for c in ("follow", "left", "right", "stop"))  # r_t values
TURN_DEG = 35.0                         # heading change that makes a turn command
STOP_DIST = 15.0                        # metres: a destination this close means stop
_POSE_KEYS = ("calib_lidar_to_novatel_path", "calib_novatel_to_world_path")
_INFRA_KEYS = ("pointcloud_path", "image_path", "calib_virtuallidar_to_world_path")


class EmptySplitError(ValueError):
    """A data split that yields no sample (the command line reports it in one line)."""


def route_command(dest_xy, dest_yaw: float, turn_deg: float = TURN_DEG, stop_dist: float = STOP_DIST) -> int:
    """High-level command from the sequence destination in the current ego frame.

    Heading change > +turn_deg -> LEFT (1); < -turn_deg -> RIGHT (2); otherwise a
    destination closer than ``stop_dist`` metres -> STOP (3); else FOLLOW (0).

    Args:
        dest_xy: (2,) destination position in the ego frame, metres.
        dest_yaw: destination heading in the ego frame, radians.
    """
    dpsi = float(wrap_angle(dest_yaw))
    if dpsi > math.radians(turn_deg):
        return LEFT
    if dpsi < -math.radians(turn_deg):
        return RIGHT
    if math.hypot(float(dest_xy[0]), float(dest_xy[1])) < stop_dist:
        return STOP
    return FOLLOW


def nearest_frame(times: np.ndarray, frames: list[str], target: float, tol: float = MATCH_TOL):
    """The frame whose timestamp (sorted ``times``, seconds) is nearest ``target``, or None beyond ``tol``."""
    if len(frames) == 0:
        return None
    k = int(np.searchsorted(times, target))
    best = min((c for c in (k - 1, k) if 0 <= c < len(frames)), key=lambda c: abs(times[c] - target))
    return frames[best] if abs(times[best] - target) <= tol else None


@dataclass
class SampleSpec:
    """Everything a sample needs, resolved from metadata when the dataset is indexed."""

    sequence: str
    frame: str
    history: list          # H vehicle frames, oldest first, last == frame
    state: list            # vehicle frames at t - 2 dt, t - dt, t (ego state)
    future: list           # T vehicle frames at t + dt ... t + T dt
    destination: str       # last vehicle frame of the sequence
    infra: str | None      # paired infrastructure frame (None: infra_valid False)
    offset: tuple
    infra_history: list    # H infrastructure frames or None, oldest first
    map_name: str          # "" when no map file is available


class FrameIndex:
    """The frames of each sample of an SPD folder, and what indexing skipped or found missing.

    Args:
        layout: the folder's :class:`~v2xwam_lite.data.spd_read.SPDLayout`.
        history: H. horizon: T. step_dt: seconds between steps.
        strict: raise FileNotFoundError naming the first missing file (calibration, point cloud,
            image or label) instead of skipping or degrading the samples that need it.

    Attributes:
        skipped: counts of current frames that give no sample: ``history`` (too short),
            ``future`` (too short), ``missing_files`` (a needed point cloud, image or pose file absent).
        missing_files: the path of every missing file met, in order.
        short_sequences: ids of the sequences in which no frame has H history and T future steps.
        missing_infra: samples with infra_valid False. missing_map: samples without a map.
        partial_infra_history: samples with infra whose infra history has a zero slot.
    """

    def __init__(self, layout: SPDLayout, history: int, horizon: int, step_dt: float, strict: bool = False):
        self.layout, self.root = layout, layout.root
        self.history, self.horizon, self.step_dt, self.strict = history, horizon, step_dt, strict
        self.missing_files: list[str] = []
        self.skipped = {"history": 0, "future": 0, "missing_files": 0}
        self.missing_infra = self.missing_map = self.partial_infra_history = 0
        self.short_sequences: list[str] = []
        self._file_ok: dict = {}
        self._infra_seqs: dict | None = None

    # --- timestamps
    def times(self, side: str, frames: list[str]) -> np.ndarray:
        """Point-cloud timestamps (seconds) of ``frames`` of one side."""
        return np.array([self.layout.timestamp(side, f) for f in frames])

    def infra_sequences(self) -> dict:
        """Infrastructure sequence id -> (its frames sorted by time, their timestamps in seconds)."""
        if self._infra_seqs is None:
            self._infra_seqs = {s: (f, self.times("infrastructure", f))
                                for s, f in self.layout.infra_sequences().items()}
        return self._infra_seqs

    # --- the samples
    def split_specs(self, split: str) -> list[SampleSpec]:
        """One spec per vehicle frame of the split's sequences that has H history and T future steps."""
        seqs = self.layout.sequences()
        self.infra_sequences()
        specs = []
        for seq in self.layout.split_sequences(split):
            frames = seqs[seq]
            times = self.times("vehicle", frames)
            too_short = self.skipped["history"] + self.skipped["future"]
            for frame in frames:
                spec = self.sample_spec(seq, frame, frames, times)
                if spec is not None:
                    specs.append(spec)
            if self.skipped["history"] + self.skipped["future"] - too_short == len(frames):
                self.short_sequences.append(seq)  # no frame has both H history and T future steps
        return specs

    def sample_spec(self, seq: str, frame: str, frames: list[str], times=None, *, future: bool = True,
                    destination: str | None = None) -> SampleSpec | None:
        """The spec of vehicle frame ``frame`` of sequence ``seq``, or None (counted in ``skipped``).

        Args:
            seq: the sequence id. frame: the current vehicle frame. frames: the sequence's vehicle
                frames sorted by time; times: their timestamps in seconds (default: read).
            future: False for a sample of inputs only (an episode still running): no future
                frames are wanted and no label file is checked.
            destination: the frame that gives the route command (default the sequence's last frame).
        Returns:
            None when the frame lacks the history (or the future) steps or a vehicle file.
        """
        times = self.times("vehicle", frames) if times is None else times
        t0, dt = self.layout.timestamp("vehicle", frame), self.step_dt
        past = [nearest_frame(times, frames, t0 - k * dt) for k in range(max(self.history, 3) - 1, -1, -1)]
        steps = self.horizon if future else 0
        ahead = [nearest_frame(times, frames, t0 + k * dt) for k in range(1, steps + 1)]
        if None in past:
            self.skipped["history"] += 1
            return None
        if None in ahead:
            self.skipped["future"] += 1
            return None
        history = past[-self.history:]
        posed = past + ahead + [frames[-1] if destination is None else frame]
        if not self.vehicle_files_ok(frame, history, posed):
            self.skipped["missing_files"] += 1
            return None
        if future:
            self.has_labels([frame, past[-2]] + ahead)
        infra, offset, infra_history = self.infra_spec(frame)
        map_name = self.map_name(frame, infra)
        self.missing_map += map_name == ""
        destination = frames[-1] if destination is None else destination
        return SampleSpec(seq, frame, history, past[-3:], ahead, destination, infra, offset, infra_history,
                          map_name)

    def infra_spec(self, frame: str) -> tuple:
        """(infra frame or None, offset, H infra history frames) of a vehicle frame."""
        none = (None, (0.0, 0.0), [None] * self.history)
        pair = self.layout.pairs.get(frame)
        infra_seqs = self.infra_sequences()
        if pair is None or not self.has_files("infrastructure", pair.infrastructure_frame, _INFRA_KEYS) \
                or pair.infrastructure_sequence not in infra_seqs:
            self.missing_infra += 1
            return none
        frames, times = infra_seqs[pair.infrastructure_sequence]
        t_inf = self.layout.timestamp("infrastructure", pair.infrastructure_frame)
        hist = [nearest_frame(times, frames, t_inf - k * self.step_dt, INFRA_MATCH_TOL)
                for k in range(self.history - 1, -1, -1)]
        keys = (_INFRA_KEYS[0], _INFRA_KEYS[2])
        hist = [f if f is not None and self.has_files("infrastructure", f, keys) else None for f in hist]
        hist[-1] = pair.infrastructure_frame
        self.partial_infra_history += None in hist
        return pair.infrastructure_frame, tuple(pair.offset), hist

    def map_name(self, frame: str, infra: str | None) -> str:
        """The vehicle frame's intersection map (else its infra partner's), "" if no file."""
        names = [self.layout.intersection("vehicle", frame)]
        if infra is not None:
            names.append(self.layout.intersection("infrastructure", infra))
        for name in names:
            if name and (self.root / "maps" / f"{name}.json").is_file():
                return name
        return ""

    # --- file checks
    def vehicle_files_ok(self, frame: str, history: list, posed: list) -> bool:
        """Current image, history point clouds and the pose files of every frame in ``posed`` exist."""
        return (self.has_files("vehicle", frame, ("image_path",))
                and all(self.has_files("vehicle", f, ("pointcloud_path",)) for f in history)
                and all(self.has_files("vehicle", f, _POSE_KEYS) for f in dict.fromkeys(posed)))

    def has_files(self, side: str, frame: str, keys: tuple) -> bool:
        """Do the files that a frame's data_info record names under ``keys`` exist? (memoized)

        A frame absent from data_info has no files (a missing partner, not a missing file).
        """
        rec = (self.layout.vehicle if side == "vehicle" else self.layout.infra).get(frame)
        if rec is None:
            return False
        for key in keys:
            if (side, frame, key) in self._file_ok:
                continue
            path = self.root / SIDE_DIRS[side] / str(rec.get(key, ""))
            self._file_ok[side, frame, key] = ok = key in rec and path.is_file()
            info = self.root / DATA_INFO[side]
            if key not in rec:
                text = f"{info}: {side} frame {frame} lacks key '{key}'"
                self._missing(text, ValueError(text))
            elif not ok:
                self._missing(str(path), FileNotFoundError(
                    f"{path} does not exist (key '{key}' of {side} frame {frame} in {info})"))
        return all(self._file_ok[side, frame, key] for key in keys)

    def has_labels(self, frames: list) -> None:
        """Name the cooperative label files of ``frames`` that are missing (memoized)."""
        for frame in dict.fromkeys(frames):
            if ("cooperative", frame, "label") not in self._file_ok:
                path = self.root / "cooperative" / "label" / f"{frame}.json"
                self._file_ok["cooperative", frame, "label"] = ok = path.is_file()
                if not ok:
                    self._missing(str(path), FileNotFoundError(
                        f"{path} does not exist (the cooperative labels of vehicle frame {frame})"))

    def _missing(self, entry: str, error: Exception) -> None:
        """A needed file is missing: raise ``error`` in strict mode, else keep ``entry`` for the summary."""
        if self.strict:
            raise error
        self.missing_files.append(entry)

    # --- in words
    def span_text(self) -> str:
        """How many sequences are too short for H history and T future steps, in words."""
        ids = ", ".join(self.short_sequences[:5]) + (", ..." if len(self.short_sequences) > 5 else "")
        return (f"{len(self.short_sequences)} sequence(s) too short for {self.history} history and "
                f"{self.horizon} future steps at {self.step_dt} s" + (f" ({ids})" if ids else ""))

    def missing_text(self, first: int = 3) -> str:
        """"; missing files (n): the first few", or "" when none is missing."""
        if not self.missing_files:
            return ""
        more = ", ..." if len(self.missing_files) > first else ""
        return f"; missing files ({len(self.missing_files)}): {', '.join(self.missing_files[:first])}{more}"
