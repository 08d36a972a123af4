"""One frame of each side, whole scenes and splits, and :func:`synthesize`, which writes them.

``synth_meta.json`` beside the layout records, per scene, the command, junction, the
actors' ids and behaviours and, per pair, the time offset, system offset and injected
calibration error (ground truth for notebooks and tests; the reader ignores it).
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ...geometry import Transform3D
from ..spd_write import SPDWriter
from .camera import Camera, render
from .crop import CropPlan
from .expert import Recording, ego_timing, lateness, simulate
from .labels import SceneIds, actor_boxes, cooperative_labels, side_labels
from .lidar import lidar_scan
from .options import (
    COMMANDS,
    FRAME_DT,
    JUNCTION_KINDS,
    KEYFRAME_STRIDE,
    MAX_SCENES,
    META_FILE,
    SIM_TAIL,
    SynthOptions,
    make_options,
)
from .rig import (
    Rig,
    calibration_errors,
    ego_lidar_pose,
    infra_time_offsets,
    make_rig,
    rsu_lidar_pose,
    scene_offset,
    written_infra_calib,
)
from .traffic import Scene, sample_scene
from .world import Junction, build_junction

_BASE_TIME_US = 1_626_155_122_000_000              # 2021-07-13, the epoch of the real recordings


# --------------------------------------------------------------------------- frames
def _solids(scene: Scene, idx: np.ndarray, boxes: np.ndarray, with_pole: bool) -> list:
    """(box, colour) pairs drawn by a camera: actors, buildings and optionally the pole."""
    j = scene.junction
    out = [(boxes[k], scene.actors[i].color) for k, i in enumerate(idx)]
    out += [(b, tuple(int(v) for v in c)) for b, c in zip(j.buildings, j.building_colors)]
    if with_pole:
        out.append((j.pole_box(), (120, 120, 125)))
    return out


def _static_boxes(j: Junction, with_pole: bool) -> tuple[np.ndarray, np.ndarray]:
    """(S, 7) static boxes a LiDAR sees (buildings, pole) and their (S,) intensities."""
    boxes = [j.buildings] + ([j.pole_box()[None]] if with_pole else [])
    intens = [np.full(len(j.buildings), 70.0)] + ([np.array([140.0])] if with_pole else [])
    return np.concatenate(boxes), np.concatenate(intens)


def _sweep(scene: Scene, rig_dirs, pose: Transform3D, state, skip, rng, max_range, with_pole):
    """One LiDAR sweep: (points, hits, live actor indices, their boxes)."""
    x, y, yaw, alive = state
    idx, boxes = actor_boxes(scene.actors, x, y, yaw, alive, skip)
    static, s_int = _static_boxes(scene.junction, with_pole)
    all_boxes = np.concatenate([boxes, static])
    intens = np.concatenate([np.array([scene.actors[i].intensity for i in idx]), s_int])
    pts, hits = lidar_scan(pose.t, pose.yaw, rig_dirs, all_boxes, intens, scene.junction, rng, max_range)
    return pts, hits, idx, boxes


def vehicle_frame(scene: Scene, rig: Rig, rec: Recording, t: float, rng, ids: SceneIds, fid: str) -> dict:
    """Simulate the ego sensors at time t: points, image, labels and calibration."""
    o, j = scene.junction.opt, scene.junction
    state = rec.state(t)
    ex, ey, eyaw = state[0][0], state[1][0], state[2][0]
    lidar = ego_lidar_pose(ex, ey, eyaw, o)
    pts, hits, idx, boxes = _sweep(scene, rig.ego_dirs, lidar, state, 0, rng, o.ego_range, True)
    cam = Camera(rig.ego_K, (lidar @ rig.ego_cam_to_lidar).inverse(), o.image_width, o.image_height)
    labels = side_labels(scene, lidar, cam, idx, boxes, hits, o.ego_range, ids.veh,
                         lambda i: ids.token("veh", fid, i))
    return {"points": pts, "image": render(cam, rig.layers, _solids(scene, idx, boxes, True)),
            "labels": labels, "lidar_to_local": lidar, "state": state,
            "novatel_to_world": j.local_to_world @ Transform3D.from_pose2d(ex, ey, eyaw)}


def infra_frame(scene: Scene, rig: Rig, rec: Recording, t: float, rng, ids: SceneIds, fid: str) -> dict:
    """Simulate the RSU sensors at ITS time t (the ego is a visible actor here)."""
    o, j = scene.junction.opt, scene.junction
    state = rec.state(t)
    lidar = rsu_lidar_pose(j)
    pts, hits, idx, boxes = _sweep(scene, rig.rsu_dirs, lidar, state, None, rng, o.rsu_range, False)
    cam = Camera(rig.rsu_K, (lidar @ rig.rsu_cam_to_lidar).inverse(), o.image_width, o.image_height)
    labels = side_labels(scene, lidar, cam, idx, boxes, hits, o.rsu_range, ids.inf,
                         lambda i: ids.token("inf", fid, i))
    return {"points": pts, "image": render(cam, rig.layers, _solids(scene, idx, boxes, False)),
            "labels": labels, "true_to_world": j.local_to_world @ lidar}


# --------------------------------------------------------------------------- scenes and splits
def scene_plan(index: int) -> tuple[str, str]:
    """(junction kind, command) of scene ``index``: every 8 consecutive scenes cover all 8 pairs."""
    return JUNCTION_KINDS[(index // 4 + index) % 2], COMMANDS[index % 4]


def assign_splits(plans: list, val_fraction: float, seed: int) -> dict[str, list[int]]:
    """Scene indices per split; val greedily covers new junction kinds and commands first.

    A scene is moved to val only if train keeps every kind and command it had.
    """
    n = len(plans)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction!r}")
    n_val = 0 if n < 2 or val_fraction == 0 else int(np.clip(round(val_fraction * n), 2 if n >= 8 else 1,
                                                             n - 1))
    order = list(np.random.default_rng([seed, 7919]).permutation(n))
    val: list[int] = []
    for _ in range(n_val):
        train = [i for i in range(n) if i not in val]
        best, best_score = None, -1
        for i in order:
            if i in val:
                continue
            rest = [plans[k] for k in train if k != i]
            keeps = {p[0] for p in rest} >= {plans[k][0] for k in train} and \
                {p[1] for p in rest} >= {plans[k][1] for k in train}
            score = ((plans[i][0] not in {plans[k][0] for k in val})
                     + (plans[i][1] not in {plans[k][1] for k in val}))
            score += 10 * keeps
            if score > best_score:
                best, best_score = i, score
        val.append(best)
    return {"train": sorted(i for i in range(n) if i not in val), "val": sorted(int(i) for i in val)}


def build_scene(seed: int, index: int, duration: float, opt: SynthOptions, start: bool = False):
    """Junction, actors and traffic recording of scene ``index`` (re-sampled until the ego is on time).

    ``simulate`` moves the actors of the scene it runs. With ``start`` the scene returned is a copy
    of the chosen attempt taken before its simulation, its state at SIM_START (where closed-loop
    driving starts), instead of its state at the end of the recording; the draws are the same.

    Returns:
        (scene, recording, ego timing dict, attempts used).
    """
    rng = np.random.default_rng([seed, index])
    kind, command = scene_plan(index)
    junction = build_junction(kind, rng, opt, f"synth_{kind}_{index:02d}")
    best = None
    for attempt in range(opt.attempts):
        density = opt.traffic_density * 0.7 ** attempt
        scene = sample_scene(rng, index, junction, command, duration, density)
        kept = copy.deepcopy(scene) if start else scene
        rec = simulate(scene, duration + SIM_TAIL)
        timing = ego_timing(scene, rec)
        late = lateness(scene, timing)
        if best is None or late < best[0]:
            best = (late, kept, rec, timing, attempt + 1)
        if late == 0.0:
            break
    return best[1], best[2], best[3], best[4]


@dataclass
class _Counters:
    vehicle: int = 0
    infra: int = 0


@dataclass
class SceneTiming:
    """Per 10 Hz frame draws of a scene: infra time offsets (s), injected calibration errors,
    the base system_error_offset (m, or None) and the scene's first timestamp (us)."""

    dts: np.ndarray
    errors: list
    base_offset: tuple | None
    base_us: int

    @staticmethod
    def draw(seed: int, index: int, n10: int, opt: SynthOptions) -> SceneTiming:
        # a generator of its own, so timing draws never shift the traffic of the scene
        rng = np.random.default_rng([seed, 1_000_003 + index])
        return SceneTiming(infra_time_offsets(rng, n10, opt.stale_fraction),
                           calibration_errors(rng, n10, opt.calib_error_fraction),
                           scene_offset(rng, opt.offset_fraction),
                           _BASE_TIME_US + index * 100_000_000 + int(rng.integers(0, 1_000_000)))


def _pair_meta(vfid: str, ifid: str, dt: float, offset, err) -> dict:
    cal = None if err is None else {"dx": round(err[0], 4), "dy": round(err[1], 4),
                                    "dyaw_deg": round(math.degrees(err[2]), 4)}
    return {"vehicle_frame": vfid, "infrastructure_frame": ifid, "dt_s": round(float(dt), 6),
            "system_error_offset": list(offset), "calib_error": cal}


def _pair_draws(timing: SceneTiming, seed: int, index: int, k: int) -> tuple:
    """(frame generator, vehicle and infra point-cloud timestamps (us), system_error_offset (m)) of pair k.

    The generator goes on to draw the image timestamps in :func:`write_pair`.
    """
    t, dt = k * FRAME_DT, float(timing.dts[k])
    fr_rng = np.random.default_rng([seed, index, k])
    v_us = timing.base_us + int(round(t * 1e6)) + int(fr_rng.integers(-1500, 1501))
    i_us = timing.base_us + int(round((t + dt) * 1e6))
    offset = (0.0, 0.0) if timing.base_offset is None else \
        tuple(round(b + fr_rng.normal(0, 0.02), 2) for b in timing.base_offset)
    return fr_rng, v_us, i_us, offset


@dataclass
class SceneRun:
    """What every pair of one scene is simulated and written with (``crop`` None: whole clouds).

    ``rec`` holds the actors' states the sensors are simulated from: the scene's recording in
    :func:`synthesize`, the states driven so far in closed-loop driving (which replaces it as the
    episode goes on).
    """

    scene: Scene
    rec: Recording
    rig: Rig
    ids: SceneIds
    timing: SceneTiming
    seed: int
    crop: CropPlan | None

    @staticmethod
    def of(scene: Scene, rec: Recording, seed: int, crop: bool = True) -> SceneRun:
        """The run of a scene as :func:`synthesize` writes it: timing draws, track ids, rig, crop plan.

        The timing draws and track ids come from generators of their own, so they never shift the
        traffic. The crop plan (``pcd_crop`` option) needs the ego poses of every frame of ``rec``;
        ``crop`` False leaves it out (closed-loop driving, whose later frames are not driven yet).
        """
        j = scene.junction
        timing = SceneTiming.draw(seed, scene.index, int(round(scene.duration / FRAME_DT)), j.opt)
        ids = SceneIds.make(np.random.default_rng([seed, 2_000_003 + scene.index]), seed, scene.index,
                            len(scene.actors))
        plan = crop_plan(scene, rec, timing, seed) if crop and j.opt.pcd_crop else None
        return SceneRun(scene, rec, make_rig(j), ids, timing, seed, plan)


def crop_plan(scene: Scene, rec: Recording, timing: SceneTiming, seed: int) -> CropPlan:
    """Ego LiDAR poses, pair times and offsets of every 10 Hz frame of a scene (see :mod:`.crop`)."""
    o, n10 = scene.junction.opt, len(timing.dts)
    poses, offsets = [], []
    for k in range(n10):
        x, y, yaw, _ = rec.state(k * FRAME_DT)
        poses.append(ego_lidar_pose(x[0], y[0], yaw[0], o))
        offsets.append(_pair_draws(timing, seed, scene.index, k)[3])
    t = np.arange(n10) * FRAME_DT
    return CropPlan(poses, t, t + timing.dts, offsets, scene.junction.local_to_world,
                    float(o.pcd_crop_margin))


def write_pair(writer: SPDWriter, run: SceneRun, k: int, fids: tuple[str, str]) -> tuple[dict, int, int]:
    """Simulate and write vehicle frame k, its infra partner, the pair and its cooperative labels.

    Frame k is the scene's 10 Hz frame index (its draws and time offsets); ``fids`` are the
    (vehicle, infrastructure) frame ids written. The cooperative labels are handed to ``writer``,
    which writes them at its next :meth:`~v2xwam_lite.data.spd_write.SPDWriter.finalize`.

    Returns:
        (pair metadata, vehicle points written, infrastructure points written).
    """
    scene, rec, rig, ids, timing, seed = run.scene, run.rec, run.rig, run.ids, run.timing, run.seed
    j, o, idx = scene.junction, scene.junction.opt, scene.index
    (vfid, ifid), seq, t, dt = fids, f"{idx:04d}", k * FRAME_DT, float(timing.dts[k])
    fr_rng, v_us, i_us, offset = _pair_draws(timing, seed, idx, k)
    veh = vehicle_frame(scene, rig, rec, t, np.random.default_rng([seed, idx, k, 0]), ids, vfid)
    inf = infra_frame(scene, rig, rec, t + dt, np.random.default_rng([seed, idx, k, 1]), ids, ifid)
    v2w = j.local_to_world @ veh["lidar_to_local"]
    inf_to_world = written_infra_calib(inf["true_to_world"], v2w, offset, timing.errors[k])
    veh_points, inf_points = veh["points"], inf["points"]
    if run.crop is not None:
        veh_points = run.crop.vehicle_points(k, veh_points)
        inf_points = run.crop.infra_points(k, inf_points, inf_to_world)
    writer.add_vehicle_frame(
        vfid, seq, points=veh_points, image=veh["image"], K=rig.ego_K,
        lidar_to_camera=rig.ego_cam_to_lidar.inverse(), lidar_to_novatel=rig.lidar_to_novatel,
        novatel_to_world=veh["novatel_to_world"], labels=list(veh["labels"].values()),
        image_timestamp_us=(v_us + int(fr_rng.integers(10_000, 80_000))) // 1000 * 1000,
        pointcloud_timestamp_us=v_us, intersection=j.name, pcd_data=o.pcd_data)
    writer.add_infra_frame(
        ifid, seq, points=inf_points, image=inf["image"], K=rig.rsu_K,
        virtuallidar_to_camera=rig.rsu_cam_to_lidar.inverse(), virtuallidar_to_world=inf_to_world,
        labels=list(inf["labels"].values()), image_timestamp_us=i_us + int(fr_rng.integers(-20, 21)) * 1000,
        pointcloud_timestamp_us=i_us, intersection=j.name, pcd_data=o.pcd_data)
    writer.add_pair(vfid, ifid, seq, offset)
    coop = cooperative_labels(scene, veh["labels"], inf["labels"], ids, veh["lidar_to_local"], veh["state"],
                              (vfid, ifid, str(v_us), str(i_us)))
    writer.add_cooperative_labels(vfid, coop)
    return _pair_meta(vfid, ifid, dt, offset, timing.errors[k]), len(veh_points), len(inf_points)


def _write_scene(writer: SPDWriter, scene: Scene, rec: Recording, seed: int, keyframes_only: bool,
                 counters: _Counters, stats: dict) -> tuple[list, SceneIds]:
    """Render and write every frame of a scene; returns the per-pair metadata and the scene's ids.

    Vehicle frame ids are the 10 Hz frame counter; infra ids live in their own space
    (offset by 3 and a gap of 7 per scene), like the real dataset's separate numbering.
    """
    run = SceneRun.of(scene, rec, seed)
    j, n10 = scene.junction, len(run.timing.dts)
    writer.add_map(j.name, j.map_data())
    meta = []
    for k in range(0, n10, KEYFRAME_STRIDE if keyframes_only else 1):
        fids = (f"{counters.vehicle + k:06d}", f"{counters.infra + k + 3:06d}")
        pair, n_veh, n_inf = write_pair(writer, run, k, fids)
        meta.append(pair)
        stats["vehicle_points"].append(n_veh)
        stats["infra_points"].append(n_inf)
    counters.vehicle += n10
    counters.infra += n10 + 7
    return meta, run.ids


def _scene_meta(scene: Scene, timing: dict, attempts: int, ids: SceneIds, pairs: list) -> dict:
    j = scene.junction

    def finite(v):
        return None if math.isinf(v) else round(v, 3)
    actors = [{"index": a.index, "type": a.type, "behaviour": a.behaviour, "ego": a.is_ego,
               "veh_track_id": ids.veh[a.index], "inf_track_id": ids.inf[a.index],
               "coop_track_id": ids.coop[a.index]} for a in scene.actors]
    return {"sequence": f"{scene.index:04d}", "intersection": j.name, "junction": j.kind,
            "command": scene.command,
            "route": scene.variant, "ego_arm": scene.ego_arm, "arms": list(j.arms), "attempts": attempts,
            "ego_enter_junction_s": finite(timing["enter_s"]),
            "ego_exit_junction_s": finite(timing["exit_s"]),
            "ego_stopped_s": finite(timing["stop_s"]), "actors": actors, "pairs": pairs}


def _folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def synthesize(out_dir, scenes: int = 8, seed: int = 0, duration_s: float = 20.0, keyframes_only: bool = True,
               overwrite: bool = False, progress: bool = True, val_fraction: float = 0.25, **options) -> dict:
    """Simulate ``scenes`` cooperative scenes and write them in the V2X-Seq-SPD layout.

    Args:
        out_dir: output folder (must be empty or absent unless ``overwrite``).
        scenes: number of scenes (one sequence each). seed: master seed; scene i uses
            ``default_rng([seed, i])``. duration_s: seconds of 10 Hz frames per scene.
        keyframes_only: write only every 5th frame (the 2 Hz frames the model uses);
            frame ids and timestamps stay those of the 10 Hz stream (ids advance by 5).
        overwrite: replace an existing SPD layout in ``out_dir``.
        progress: tqdm progress bar over scenes.
        val_fraction: share of scenes in the "val" split (the rest are "train").
        **options: any :class:`SynthOptions` field (beams, ranges, image size, ...).
    Returns:
        Summary dict: out_dir, scenes, seed, frame and pair counts, commands and junction
        kinds per split, mean points per cloud, bytes written, per-scene ego timing.
    """
    opt = make_options(**options)
    if not 1 <= int(scenes) <= MAX_SCENES:
        raise ValueError(f"scenes must lie in [1, {MAX_SCENES}], got {scenes!r}")
    if not duration_s >= 1.0:
        raise ValueError(f"duration_s must be at least 1 s, got {duration_s!r}")
    plans = [scene_plan(i) for i in range(int(scenes))]
    split = assign_splits(plans, val_fraction, seed)
    writer = SPDWriter(out_dir, overwrite=overwrite)
    counters, stats, metas = _Counters(), {"vehicle_points": [], "infra_points": []}, []
    for i in tqdm(range(int(scenes)), desc="synthesize", unit="scene", disable=not progress):
        scene, rec, timing, attempts = build_scene(seed, i, float(duration_s), opt)
        pairs, ids = _write_scene(writer, scene, rec, seed, keyframes_only, counters, stats)
        metas.append(_scene_meta(scene, timing, attempts, ids, pairs))
    writer.set_split({name: [f"{i:04d}" for i in idx] for name, idx in split.items()})
    root = Path(out_dir)
    meta = {"generator": "v2xwam_lite.data.synth", "seed": int(seed), "duration_s": float(duration_s),
            "keyframes_only": bool(keyframes_only), "options": _options_json(opt), "scenes": metas}
    (root / META_FILE).write_text(json.dumps(meta, indent=1))
    writer.finalize()
    return _summary(root, metas, split, stats, seed)


def _options_json(opt: SynthOptions) -> dict:
    return {f.name: list(v) if isinstance(v := getattr(opt, f.name), tuple) else v for f in fields(opt)}


def _summary(root: Path, metas: list, split: dict, stats: dict, seed: int) -> dict:
    def count(key, idx):
        out = {}
        for i in idx:
            out[metas[i][key]] = out.get(metas[i][key], 0) + 1
        return dict(sorted(out.items()))
    all_idx = range(len(metas))
    crossed = sum(m["ego_enter_junction_s"] is not None for m in metas if m["route"] != "stop_before")
    return {"out_dir": str(root), "scenes": len(metas), "seed": int(seed),
            "vehicle_frames": sum(len(m["pairs"]) for m in metas),
            "infrastructure_frames": sum(len(m["pairs"]) for m in metas),
            "pairs": sum(len(m["pairs"]) for m in metas),
            "commands": count("command", all_idx), "junctions": count("junction", all_idx),
            "split": {k: [f"{i:04d}" for i in v] for k, v in split.items()},
            "split_commands": {k: count("command", v) for k, v in split.items()},
            "split_junctions": {k: count("junction", v) for k, v in split.items()},
            "ego_crossed_junction": crossed,
            "mean_points": {"vehicle": float(np.mean(stats["vehicle_points"])),
                            "infrastructure": float(np.mean(stats["infra_points"]))},
            "bytes": _folder_bytes(root),
            "ego_timing": [{k: m[k] for k in ("sequence", "command", "route", "ego_enter_junction_s",
                                               "ego_exit_junction_s", "ego_stopped_s", "attempts")}
                           for m in metas]}
