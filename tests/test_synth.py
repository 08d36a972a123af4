"""The scene simulator: files, geometry, occlusion, calibration, timing, determinism and the crop.

One small scene (8 s, sparse beams, small images) is synthesized once per module and read
back through SPDLayout like real data; the geometric tests build their inputs directly.
"""
import json
import math

import numpy as np
import pytest
import torch

from v2xwam_lite.data import synth
from v2xwam_lite.data.samples import INFRA_MATCH_TOL, MATCH_TOL, SPDDataset
from v2xwam_lite.data.spd_read import SIDE_DIRS, SPDLayout
from v2xwam_lite.data.synth import crop, expert, lidar, options, rig, scene, traffic, world
from v2xwam_lite.geometry import Transform3D

FAST = dict(ego_beams=16, ego_az_step_deg=1.5, rsu_beams=20, rsu_az_step_deg=1.5, image_width=160,
            image_height=90, attempts=1, offset_fraction=1.0, calib_error_fraction=0.3)


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "spd"
    summary = synth.synthesize(root, scenes=1, seed=3, duration_s=8.0, progress=False, **FAST)
    return root, summary


@pytest.fixture(scope="module")
def layout(synth_dir):
    return SPDLayout(synth_dir[0])


@pytest.fixture(scope="module")
def meta(synth_dir):
    return json.loads((synth_dir[0] / synth.META_FILE).read_text())


# --------------------------------------------------------------------------- files
def test_every_data_info_path_exists(layout):
    for side, records in (("vehicle", layout.vehicle), ("infrastructure", layout.infra)):
        for fid, rec in records.items():
            for key, value in rec.items():
                if key.endswith("_path"):
                    assert (layout.root / SIDE_DIRS[side] / value).is_file(), (side, fid, key)
    for vf, pair in layout.pairs.items():
        assert pair.infrastructure_frame in layout.infra
        assert (layout.root / "cooperative" / "label" / f"{vf}.json").is_file()
    name = layout.intersection("vehicle", next(iter(layout.vehicle)))
    m = layout.map(name)
    assert name.startswith("synth_cross_") and len(m.junctions) == 1 and len(m.crosswalks) == 4
    assert {ln.turn_direction for ln in m.lanes} == {"NO_TURN", "LEFT_TURN", "RIGHT_TURN"}


def test_keyframes_keep_10hz_ids_and_timestamps(layout):
    (seq, frames), = layout.sequences().items()
    assert len(frames) == 16 and [int(f) for f in frames] == list(range(0, 80, 5))
    t = np.array([layout.timestamp("vehicle", f) for f in frames])
    assert np.allclose(np.diff(t), 0.5, atol=0.004)


def test_calibration_and_camera_geometry(layout):
    vf = next(iter(layout.vehicle))
    rel = layout.vehicle[vf]["calib_lidar_to_novatel_path"]
    t = json.loads((layout.root / "vehicle-side" / rel).read_text())["transform"]["translation"]
    assert np.allclose(np.ravel(t), [options.LIDAR_ON_NOVATEL[0], 0.0, 1.8])  # roof LiDAR 1.8 m above ground
    K, lidar_to_cam = layout.camera("vehicle", vf)
    assert K[0, 2] == pytest.approx(80) and K[1, 2] == pytest.approx(45)
    forward = lidar_to_cam.R @ np.array([1.0, 0.0, 0.0])              # LiDAR x is the camera's depth axis
    assert forward[2] > 0.99
    world = layout.vehicle_lidar_to_world(vf).t
    assert 2200 < world[0] < 3000 and 1300 < world[1] < 2100          # real-data-like world offset
    assert layout.image("vehicle", vf).shape == (90, 160, 3)


# --------------------------------------------------------------------------- labels
def _static_tracks(meta):
    return [a for a in meta["scenes"][0]["actors"] if a["behaviour"] in ("parked", "stand")]


def test_static_actor_agrees_between_sides(layout, meta):
    """Vehicle and infra labels of a parked actor land on the same world point (no calib error)."""
    static = _static_tracks(meta)
    checked = injected = 0
    for pair in meta["scenes"][0]["pairs"]:
        vf, inf = pair["vehicle_frame"], pair["infrastructure_frame"]
        veh = {b.track_id: b for b in layout.labels("vehicle", vf)}
        rsu = {b.track_id: b for b in layout.labels("infrastructure", inf)}
        inf_to_veh = layout.infra_to_vehicle(inf, vf, layout.pairs[vf].offset)
        v2w = layout.vehicle_lidar_to_world(vf)
        for a in static:
            if a["veh_track_id"] in veh and a["inf_track_id"] in rsu:
                vb, ib = veh[a["veh_track_id"]], rsu[a["inf_track_id"]]
                p_v = v2w.apply(np.array([[vb.x, vb.y, vb.z]]))[0]
                p_i = (v2w @ inf_to_veh).apply(np.array([[ib.x, ib.y, ib.z]]))[0]
                err = np.linalg.norm(p_v - p_i)
                if pair["calib_error"] is None:
                    assert err < 0.03
                    checked += 1
                else:                           # off by exactly the injected error (Rz - I) R p + e
                    assert err == pytest.approx(_injected(layout, inf, ib, pair["calib_error"]), abs=0.03)
                    injected += 1
    assert checked >= 3 and injected >= 1


def _injected(layout, inf, box, ce):
    """World displacement an injected (dx, dy, dyaw) gives a point of the infra frame."""
    v = layout.infra_lidar_to_world(inf).R @ np.array([box.x, box.y, box.z])   # R_err p = Rz R p
    Rz = Transform3D.from_pose2d(0.0, 0.0, math.radians(ce["dyaw_deg"])).R
    return float(np.linalg.norm(v - Rz.T @ v + np.array([ce["dx"], ce["dy"], 0.0])))


def test_written_calibration_closes_the_chain():
    """chain(written) + offset is the true infra -> vehicle map (docs/V2X_SEQ_SPD_FORMAT.md section 4.4)."""
    true_inf = Transform3D.from_pose2d(2610.0, 1705.0, 0.7, 26.0)
    veh = Transform3D.from_pose2d(2590.0, 1690.0, -1.2, 21.8)
    offset = (0.42, -0.31)
    written = rig.written_infra_calib(true_inf, veh, offset)
    p = np.array([[3.0, -4.0, -5.0], [30.0, 2.0, -6.0]])
    chain = veh.inverse() @ written
    assert np.allclose(chain.apply(p) + [offset[0], offset[1], 0.0], (veh.inverse() @ true_inf).apply(p))
    bad = rig.written_infra_calib(true_inf, veh, offset, (1.0, 0.0, math.radians(3.0)))
    assert abs(bad.yaw - written.yaw - math.radians(3.0)) < 1e-9
    assert np.allclose(bad.t - written.t, [1.0, 0.0, 0.0])


def test_ego_points_lie_on_a_labelled_box(layout):
    best = None
    for vf in layout.vehicle:
        pts = layout.points("vehicle", vf)
        for b in layout.labels("vehicle", vf):
            if b.type in ("Car", "Van", "Truck", "Bus"):
                inside = _in_box(pts, b, 0.5) & (pts[:, 2] > -1.8 + 0.15)   # near the box, above the ground
                if best is None or inside.sum() > best[2].sum():
                    best = (pts, b, inside)
    pts, b, near = best
    assert near.sum() >= 20
    assert _in_box(pts[near], b, 0.1).mean() > 0.99      # 2 cm range noise: every return is on the box


def _in_box(pts, b, margin):
    c, s = math.cos(b.yaw), math.sin(b.yaw)
    dx, dy = pts[:, 0] - b.x, pts[:, 1] - b.y
    lon, lat = c * dx + s * dy, -s * dx + c * dy
    return (np.abs(lon) <= b.l / 2 + margin) & (np.abs(lat) <= b.w / 2 + margin) & \
        (np.abs(pts[:, 2] - b.z) <= b.h / 2 + margin)


def test_ego_never_labelled_on_the_vehicle_side(layout, meta):
    ego = meta["scenes"][0]["actors"][0]
    assert ego["ego"]
    seen_by_rsu = 0
    for vf, pair in layout.pairs.items():
        assert ego["veh_track_id"] not in {b.track_id for b in layout.labels("vehicle", vf)}
        assert ego["coop_track_id"] not in {b.track_id for b in layout.labels("cooperative", vf)}
        seen_by_rsu += ego["inf_track_id"] in {b.track_id for b in layout.labels("infrastructure",
                                                                                 pair.infrastructure_frame)}
    assert seen_by_rsu > 0


def test_cooperative_ids_are_consistent(layout, meta):
    by_coop = {a["coop_track_id"]: a for a in meta["scenes"][0]["actors"]}
    sides = set()
    for vf, pair in layout.pairs.items():
        veh = {b.track_id for b in layout.labels("vehicle", vf)}
        inf = {b.track_id for b in layout.labels("infrastructure", pair.infrastructure_frame)}
        for b in layout.labels("cooperative", vf):
            a, ex = by_coop[b.track_id], b.extra
            assert (ex["veh_track_id"] in (a["veh_track_id"], "-1")
                    and ex["inf_track_id"] in (a["inf_track_id"], "-1"))
            assert (ex["veh_track_id"] != "-1") == (ex["from_side"] != "inf") == (ex["veh_track_id"] in veh)
            assert (ex["inf_track_id"] != "-1") == (ex["from_side"] != "veh") == (ex["inf_track_id"] in inf)
            assert b.token == (ex["veh_token"] if ex["veh_token"] != "-1" else ex["inf_token"])
            sides.add(ex["from_side"])
    assert sides >= {"coop", "inf"}


# --------------------------------------------------------------------------- sensors
def _car(x, y, yaw):
    return [x, y, 0.75, 4.5, 1.9, 1.5, yaw]


def test_building_hides_a_car_from_the_ego_but_not_from_the_rsu():
    """A corner block between the ego's arm and the crossing arm blocks every ray to the car."""
    opt = synth.SynthOptions()
    j = world.build_junction("cross", np.random.default_rng(0), opt, "t")
    j.rsu_xy, j.rsu_yaw = np.array([8.5, 8.5]), -0.75 * math.pi          # north-east corner,
                                                                         # facing the centre
    car = _car(30.0, 1.75, math.pi)                                      # east arm, driving west
    block = [25.0, -25.0, 6.0, 28.0, 28.0, 12.0, 0.0]                    # x 11..39, y -39..-11, 12 m tall
    ego = rig.ego_lidar_pose(1.75, -30.0, math.pi / 2, opt)               # south arm, 30 m out, heading north
    # every sight line from the ego LiDAR to the car crosses x = 11 at y in -20..-18: inside the block
    rsu = rig.rsu_lidar_pose(j)
    intens = np.array([80.0, 70.0])

    def hits_on_car(pose, dirs, boxes):
        _, hit = lidar.lidar_scan(pose.t, pose.yaw, dirs, np.array(boxes), intens[:len(boxes)], j,
                                  np.random.default_rng(1), 120.0)
        return int((hit == 0).sum())
    assert hits_on_car(ego, lidar.ego_beam_dirs(opt), [car, block]) == 0
    assert hits_on_car(ego, lidar.ego_beam_dirs(opt), [car]) > 2             # the block is what hides it
    assert hits_on_car(rsu, lidar.rsu_beam_dirs(opt), [car, block]) > 10


def test_ego_beams_crowd_into_the_dense_band():
    even = lidar.ego_beam_elevations(options.SynthOptions(ego_beams=8, ego_dense_fraction=0.0))
    assert np.allclose(even, np.linspace(-25.0, 10.0, 8))
    opt = options.SynthOptions(ego_beams=32, ego_dense_fraction=0.6, ego_dense_band_deg=(-8.0, 2.0))
    el = lidar.ego_beam_elevations(opt)
    assert len(el) == 32 and np.all(np.diff(el) > 0)
    assert el[0] == -25.0 and el[-1] == 10.0                                 # the field keeps its ends
    band = (el >= -8.0) & (el <= 2.0)
    assert band.sum() == round(0.6 * 32)
    assert np.allclose(np.diff(el[band]), 10.0 / (band.sum() - 1))           # evenly inside the band
    below, above = (el < -8.0).sum(), (el > 2.0).sum()
    assert below + above == 32 - band.sum() and below == round((32 - band.sum()) * 17 / 25)
    assert lidar.ego_beam_dirs(opt).shape == (32 * round(360 / opt.ego_az_step_deg), 3)


def test_parse_options_types_each_value_by_its_field():
    parsed = options.parse_options(["ego_beams=32", "rsu_az_step_deg=0.5", "ego_dense_band_deg=-6,2",
                                    "pcd_crop=true", "pcd_data=binary"])
    assert parsed == {"ego_beams": 32, "rsu_az_step_deg": 0.5, "ego_dense_band_deg": (-6.0, 2.0),
                      "pcd_crop": True, "pcd_data": "binary"}
    assert isinstance(parsed["ego_beams"], int)
    with pytest.raises(ValueError, match="'ego_bems' is unknown"):
        options.parse_options(["ego_bems=3"])
    with pytest.raises(ValueError, match="'ego_beams': cannot read '3.5' as int"):
        options.parse_options(["ego_beams=3.5"])
    with pytest.raises(ValueError, match="expected name=value"):
        options.parse_options(["ego_beams"])


def test_ray_box_distances_closed_form():
    origin = np.zeros(3)
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=np.float32)
    boxes = np.array([[5.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], [5.0, 0.0, 0.0, 1.0, 1.0, 1.0, math.pi / 4]])
    t = lidar.ray_box_distances(origin, dirs, boxes)
    assert t[0, 0] == pytest.approx(4.5, abs=1e-5)
    assert t[1, 0] == pytest.approx(5.0 - math.sqrt(0.5), abs=1e-5)  # the rotated box's corner
    assert np.isinf(t[:, 1]).all()


def test_ground_material_and_intensity_by_material():
    j = world.build_junction("cross", np.random.default_rng(0), synth.SynthOptions(), "t")
    stripe_q = -j.opt.half_road + 0.3                   # inside the first zebra stripe
    xy = np.array([[50.0, 1.75], [50.0, 9.0], [11.5, stripe_q]])      # lane, sidewalk, crosswalk stripe
    assert list(j.ground_material(xy)) == [0, 1, 2]
    pts, hit = lidar.lidar_scan(np.array([1.75, -40.0, 1.8]), math.pi / 2, lidar.ego_beam_dirs(j.opt),
                                np.zeros((0, 7)), np.zeros(0), j, np.random.default_rng(0), 90.0)
    assert (hit == -1).all() and 0 <= pts[:, 3].min() and pts[:, 3].max() <= 255
    assert np.allclose(pts[:, 2], -1.8, atol=0.1)        # every return is on the ground 1.8 m below


# --------------------------------------------------------------------------- traffic and time
def test_ego_waits_for_hidden_cross_traffic():
    """The privileged expert yields to a car it cannot see; without the car it goes earlier."""
    opt = synth.SynthOptions()
    j = world.build_junction("cross", np.random.default_rng(0), opt, "t")

    def enter_time(with_car: bool) -> float:
        rng = np.random.default_rng(5)
        ego = traffic._new_actor(rng, 0, "Car", "drive", is_ego=True, arm_in=3, path=j.route(3, 1))
        ego.size, ego.driver = options.EGO_SIZE, (10.0, 1.8, 2.0, 1.4, 2.0, 2.0)
        ego.s, ego.v = opt.arm_length - opt.stop_r - 35.0, 8.0
        actors = [ego]
        if with_car:
            car = traffic._new_actor(rng, 1, "Car", "drive", arm_in=0, path=j.route(0, 2))
            car.driver = (11.0, 2.0, 2.0, 1.3, 2.0, 2.2)
            car.s, car.v = opt.arm_length - opt.stop_r - 42.0, 11.0
            actors.append(car)
        traffic._prepare(j, actors)
        sim = traffic.Scene(0, j, "follow", "follow", 3, actors, 12.0)
        return expert.ego_timing(sim, expert.simulate(sim, 12.0))["enter_s"]
    alone, yielding = enter_time(False), enter_time(True)
    assert alone < 5.0 and yielding > alone + 1.0


def test_infra_time_offsets_distribution():
    dt = rig.infra_time_offsets(np.random.default_rng(0), 20000, 0.15)
    stale = np.abs(dt) >= 0.15
    assert 0.08 < stale.mean() < 0.22 and np.abs(dt).max() <= 0.6 + 1e-9
    assert np.median(np.abs(dt[~stale])) < 0.09
    t_inf = np.arange(len(dt)) * synth.FRAME_DT + dt
    assert np.diff(t_inf).min() >= 0.05 - 1e-9           # infra timestamps keep increasing


def test_scene_plan_and_splits_cover_kinds_and_commands():
    plans = [scene.scene_plan(i) for i in range(8)]
    assert len(set(plans)) == 8                          # all 2 x 4 (junction, command) pairs
    split = scene.assign_splits(plans, 0.25, seed=0)
    assert len(split["val"]) == 2 and sorted(split["train"] + split["val"]) == list(range(8))
    for name in ("train", "val"):
        assert {plans[i][0] for i in split[name]} == {"cross", "tee"}
    assert {plans[i][1] for i in split["train"]} == set(synth.COMMANDS)
    assert len({plans[i][1] for i in split["val"]}) == 2


# --------------------------------------------------------------------------- determinism and safety
@pytest.mark.slow  # synthesizes
def test_same_seed_gives_the_same_bytes(synth_dir, tmp_path):
    root = synth_dir[0]
    again = tmp_path / "again"
    synth.synthesize(again, scenes=1, seed=3, duration_s=8.0, progress=False, **FAST)
    for rel in ("vehicle-side/velodyne/000035.pcd", "infrastructure-side/label/virtuallidar/000038.json",
                "cooperative/label/000035.json", "vehicle-side/image/000035.jpg"):
        assert (again / rel).read_bytes() == (root / rel).read_bytes(), rel
    rel = "vehicle-side/velodyne/000000.pcd"
    assert (again / rel).read_bytes() != _other_seed(tmp_path)


@pytest.mark.slow  # simulates scenes
def test_build_scene_start_returns_the_chosen_attempt_before_its_simulation():
    opt = options.make_options()
    _, rec, timing, attempts = scene.build_scene(3, 1, 8.0, opt)
    start, rec_s, timing_s, attempts_s = scene.build_scene(3, 1, 8.0, opt, start=True)
    assert attempts == attempts_s > 1 and timing == timing_s      # same draws, re-sampled at least once
    again = expert.simulate(start, 8.0 + options.SIM_TAIL)         # the start state runs to the same log
    for name in ("x", "y", "yaw", "v", "alive", "ego_s"):
        np.testing.assert_array_equal(getattr(rec_s, name), getattr(rec, name))
        np.testing.assert_array_equal(getattr(again, name), getattr(rec, name))


def _other_seed(tmp_path):
    synth.synthesize(tmp_path / "seed4", scenes=1, seed=4, duration_s=1.0, progress=False, **FAST)
    return (tmp_path / "seed4" / "vehicle-side/velodyne/000000.pcd").read_bytes()


@pytest.mark.slow  # synthesizes
def test_keyframe_files_equal_those_of_the_full_rate_run(tmp_path):
    key, full = tmp_path / "key", tmp_path / "full"
    synth.synthesize(key, scenes=1, seed=2, duration_s=2.0, progress=False, **FAST)
    synth.synthesize(full, scenes=1, seed=2, duration_s=2.0, keyframes_only=False, progress=False, **FAST)
    assert sorted(SPDLayout(full).vehicle) == [f"{k:06d}" for k in range(20)]
    assert sorted(SPDLayout(key).vehicle) == ["000000", "000005", "000010", "000015"]
    for rel in ("vehicle-side/velodyne/000010.pcd", "infrastructure-side/velodyne/000013.pcd",
                "cooperative/label/000015.json"):
        assert (full / rel).read_bytes() == (key / rel).read_bytes(), rel


def test_refuses_a_non_empty_folder_unless_overwrite(tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError):
        synth.synthesize(tmp_path, scenes=1, duration_s=1.0, progress=False, **FAST)
    summary = synth.synthesize(tmp_path, scenes=1, duration_s=1.0, overwrite=True, progress=False, **FAST)
    assert summary["vehicle_frames"] == 2 and len(SPDLayout(tmp_path).pairs) == 2


def test_bad_options_raise_naming_the_key(tmp_path):
    with pytest.raises(ValueError, match="ego_bems"):
        synth.synthesize(tmp_path / "a", scenes=1, ego_bems=8)
    with pytest.raises(ValueError, match="dropout"):
        synth.synthesize(tmp_path / "b", scenes=1, dropout=1.5)
    with pytest.raises(ValueError, match="'pcd_precision' was removed.*pcd_crop"):
        synth.synthesize(tmp_path / "c", scenes=1, pcd_precision="half")
    with pytest.raises(ValueError, match="pcd_crop_margin"):
        synth.synthesize(tmp_path / "d", scenes=1, pcd_crop=True, pcd_crop_margin=-1.0)
    with pytest.raises(ValueError, match="ego_dense_band_deg"):
        synth.synthesize(tmp_path / "e", scenes=1, ego_dense_band_deg=(-30.0, 2.0))
    with pytest.raises(ValueError, match="ego_dense_fraction"):
        synth.synthesize(tmp_path / "f", scenes=1, ego_dense_fraction=1.5)


# --------------------------------------------------------------------------- crop
def test_crop_windows_cover_the_builder_tolerances():
    assert crop.VEHICLE_TOL > MATCH_TOL and crop.INFRA_TOL > INFRA_MATCH_TOL
    assert (crop.HISTORY_S, crop.PAST_S, crop.FUTURE_S) == (1.5, 1.5, 5.0)


def test_crop_keeps_the_union_of_the_grid_boxes_of_the_samples_using_a_cloud():
    """Ego driving along +x at 10 m/s, 10 Hz frames 0 .. 10.9 s: closed-form crop of frame 1.0 s.

    Samples exist at 1.5 .. 5.9 s (1.5 s of past, 5 s of future), 1.4 .. 6.0 s with the 0.1 s window;
    the cloud of t = 1.0 s is history of those at 1.5 .. 2.5 s, 1.4 .. 2.6 s with the window, whose
    grid boxes x in [-50, 100] m reach x in [-46, 116] m of frame 1.0 s (ego 4 .. 16 m further on);
    y in [-50, 50] m, z in [-4, 4] m; margin 0.5 m.
    """
    t = np.arange(110) * 0.1
    poses = [Transform3D.from_pose2d(10.0 * tk, 0.0, 0.0, 1.8) for tk in t]
    plan = crop.CropPlan(poses, t, t + 0.05, [(0.0, 0.0)] * len(t), Transform3D.identity(), margin=0.5)
    assert np.flatnonzero(plan.sample_frames(t)).tolist() == list(range(14, 61))
    pts = np.array([[-46.4, 0, 0], [-46.6, 0, 0], [116.4, 0, 0], [116.6, 0, 0], [0, 50.4, 0], [0, -50.6, 0],
                    [0, 0, 4.4], [0, 0, -4.6], [30.0, 20.0, -1.8]], dtype=np.float32)
    kept = plan.vehicle_points(10, pts)
    assert kept.tolist() == pts[[0, 2, 4, 6, 8]].tolist()
    assert len(plan.vehicle_points(61, pts)) == 0                          # no sample holds frame 6.1 s
    # the infra cloud of frame 10, with the LiDAR at the local origin and a 1 m offset along +y
    offsets = [(0.0, 1.0)] * len(t)
    plan = crop.CropPlan(poses, t, t + 0.05, offsets, Transform3D.identity(), margin=0.5)
    world_pts = np.array([[35.0, -51.4, 1.8], [35.0, -51.6, 1.8]], dtype=np.float32)
    assert plan.infra_points(10, world_pts, Transform3D.identity()).tolist() == world_pts[:1].tolist()


@pytest.mark.slow  # synthesizes
def test_crop_leaves_every_bev_raster_of_the_samples_unchanged(synth_dir, tmp_path):
    """pcd_crop writes fewer points, but the sample builder's BEV inputs are the same, bit for bit."""
    whole, cropped = synth_dir[0], tmp_path / "cropped"
    synth.synthesize(cropped, scenes=1, seed=3, duration_s=8.0, progress=False, pcd_crop=True,
                     pcd_crop_margin=0.5, **FAST)
    a, b = SPDDataset(whole, split="all", verbose=False), SPDDataset(cropped, split="all", verbose=False)
    assert [s.frame for s in a.specs] == [s.frame for s in b.specs] == ["000015", "000020", "000025"]
    for spec_a, spec_b in zip(a.specs, b.specs):
        assert spec_a.infra_history == spec_b.infra_history and spec_a.infra is not None
        inputs_a, inputs_b = a.build_inputs(spec_a), b.build_inputs(spec_b)
        for key in ("bev_ego", "bev_inf"):
            assert inputs_a[key].any() and torch.equal(inputs_a[key], inputs_b[key]), (spec_a.frame, key)
    for side in ("vehicle", "infrastructure"):
        frames = sorted(a.layout.vehicle if side == "vehicle" else a.layout.infra)
        n_whole = [len(a.layout.points(side, f)) for f in frames]
        n_crop = [len(b.layout.points(side, f)) for f in frames]
        assert all(c <= w for c, w in zip(n_crop, n_whole)) and sum(n_crop) < 0.5 * sum(n_whole), side
        assert n_crop[-1] == 0 and n_crop[0] < n_whole[0], side           # unused, and cropped
