"""Sample builder on hand-made SPD folders written with SPDWriter (answers known in closed form).

The scene: the ego drives straight at 6 m/s along world heading 0.3 rad; a car crosses
at 4 m/s, a pedestrian walks at 1 m/s, a traffic cone stands still and the roadside
unit also labels the ego itself. A pole is seen by both LiDARs. Vehicle frames
000000..000075 at 10 Hz (timestamps jittered by up to 10 ms), infrastructure frames
000100.. 30 ms later; vehicle frame 000020 has no partner.
"""
from __future__ import annotations

import math
import re
import shutil

import numpy as np
import pytest
import torch

from v2xwam_lite.config import GridConfig
from v2xwam_lite.data import Box3D, Lane, MapData, SPDWriter
from v2xwam_lite.data.pair import temporal_confidence
from v2xwam_lite.data.raster import box_id_raster, rasterize_boxes
from v2xwam_lite.data.samples import (
    FOLLOW,
    LEFT,
    RIGHT,
    STOP,
    SPDDataset,
    collate,
    ego_state_from_poses,
    route_command,
)
from v2xwam_lite.geometry import BEVGrid, Transform3D

N_FRAMES, V, HEADING = 76, 6.0, 0.3
P0 = np.array([2000.0, 1000.0])
T0 = 1_626_000_000.0
CAR0, CAR_V = np.array([2049.0, 996.0]), 4.0 * np.array([math.cos(1.9), math.sin(1.9)])
PED0, PED_V = np.array([2025.0, 1012.0]), np.array([-1.0, 0.0])
CONE = np.array([2012.0, 1002.0])
POLE = P0 + np.array([30.0, 20.0])
OFFSET = (0.2, -0.1)
INFRA_POSE = Transform3D.from_pose2d(P0[0] + 40.0, P0[1] + 5.0, 2.5, z=26.0)
LIDAR_TO_NOVATEL = Transform3D.from_pose2d(-0.9, 0.1, 0.02, z=-1.6)
UNPAIRED = "000020"
SHAPES_H4_T10 = {
    "img_ego": (3, 224, 224), "img_inf": (3, 224, 224), "bev_ego": (4, 3, 128, 128),
    "bev_inf": (4, 3, 128, 128), "ego_hist": (4, 2), "ego_state": (5,), "command": (),
    "pair_geometry": (6,), "drivable": (1, 128, 128), "infra_valid": (), "traj": (10, 2),
    "traj_valid": (10,), "occ_present": (128, 128), "occ": (10, 128, 128), "world_valid": (10,),
    "flow": (10, 2, 128, 128), "flow_valid": (10, 128, 128), "agents": (10, 1, 5),
    "agents_valid": (10, 1), "agents_present": (1, 7), "agents_present_valid": (1,),
    "agents_univ2x": (11, 1, 5), "agents_univ2x_valid": (11, 1), "occ_ego_seen": (10, 128, 128),
    "occ_roadside_only": (10, 128, 128), "roadside_critical": ()}


# --------------------------------------------------------------------------- the scene
def vtime(k: int) -> float:
    return T0 + 0.1 * k + 0.01 * math.sin(1.7 * k)


def itime(k: int) -> float:
    return vtime(k) + 0.03 + 0.005 * math.cos(k)


def ego_pose(t: float) -> Transform3D:
    """Vehicle LiDAR -> world at time t."""
    p = P0 + V * (t - T0) * np.array([math.cos(HEADING), math.sin(HEADING)])
    return Transform3D.from_pose2d(p[0], p[1], HEADING, z=20.0)


def actors(t: float) -> list[tuple[str, str, np.ndarray, float, float, float]]:
    """(type, track id, world xy, length, width, yaw) of every labelled object at time t."""
    ego = ego_pose(t)
    return [("Car", "000007", CAR0 + CAR_V * (t - T0), 4.5, 1.9, 1.9),
            ("Pedestrian", "000008", PED0 + PED_V * (t - T0), 0.6, 0.6, math.pi),
            ("TrafficCone", "-1", CONE, 0.4, 0.4, 0.0),
            ("Car", "000009", ego.t[:2], 4.6, 1.9, HEADING)]              # the ego, seen from the roadside


def boxes_in(frame_to_world: Transform3D, t: float) -> list[Box3D]:
    to_frame = frame_to_world.inverse()
    out = []
    for typ, tid, xy, ln, wd, yaw in actors(t):
        c = to_frame.apply(np.array([[xy[0], xy[1], 19.0]]))[0]
        out.append(Box3D(typ, tid, *c, ln, wd, 1.6, yaw - frame_to_world.yaw))
    return out


def pole_points(frame_to_world: Transform3D) -> np.ndarray:
    z = np.linspace(18.6, 21.0, 25)
    world = np.column_stack([np.full(25, POLE[0]), np.full(25, POLE[1]), z])
    return np.column_stack([frame_to_world.inverse().apply(world), np.full(25, 100.0)]).astype(np.float32)


def image(seed: int) -> np.ndarray:
    yy, xx = np.mgrid[0:40, 0:60]
    return np.stack([(xx * 4 + seed) % 256, (yy * 6) % 256, (xx + yy + 3 * seed) % 256], -1).astype(np.uint8)


def lane_map() -> MapData:
    s = np.linspace(-60.0, 160.0, 12)
    u, n = np.array([math.cos(HEADING), math.sin(HEADING)]), np.array([-math.sin(HEADING), math.cos(HEADING)])
    centre = P0 + s[:, None] * u
    return MapData(lanes=[Lane("1", centre, centre + 2.0 * n, centre - 2.0 * n)])


def write_scene(root, keep=lambda k: True, with_split=True) -> None:
    w = SPDWriter(root)
    K = np.array([[50.0, 0, 30], [0, 50.0, 20], [0, 0, 1]])
    cam = Transform3D.identity()
    for k in filter(keep, range(N_FRAMES)):
        vf, inf = f"{k:06d}", f"{100 + k:06d}"
        tv, ti = vtime(k), itime(k)
        pose = ego_pose(tv)
        w.add_vehicle_frame(vf, "0000", points=pole_points(pose), image=image(1), K=K, lidar_to_camera=cam,
                            lidar_to_novatel=LIDAR_TO_NOVATEL,
                            novatel_to_world=pose @ LIDAR_TO_NOVATEL.inverse(), labels=[],
                            image_timestamp_us=round(tv * 1e6), pointcloud_timestamp_us=round(tv * 1e6),
                            intersection="testmap", pcd_data="binary")
        w.add_infra_frame(inf, "0000", points=pole_points(INFRA_POSE), image=image(2), K=K,
                          virtuallidar_to_camera=cam, virtuallidar_to_world=INFRA_POSE, labels=[],
                          image_timestamp_us=round(ti * 1e6), pointcloud_timestamp_us=round(ti * 1e6),
                          intersection="testmap", pcd_data="binary")
        if vf != UNPAIRED:
            w.add_pair(vf, inf, "0000", offset=OFFSET)
        w.add_cooperative_labels(vf, boxes_in(pose, tv))
    w.add_map("testmap", lane_map())
    if with_split:
        w.set_split({"train": ["0000"], "val": []})
    w.finalize()


@pytest.fixture(scope="module")
def scene10(tmp_path_factory):
    root = tmp_path_factory.mktemp("spd10")
    write_scene(root)
    return root


@pytest.fixture(scope="module")
def scene2(tmp_path_factory):
    root = tmp_path_factory.mktemp("spd2")
    write_scene(root, keep=lambda k: k % 5 == 0)
    return root


@pytest.fixture(scope="module")
def ds10(scene10):
    return SPDDataset(scene10, split="train", verbose=False)


def sample_of(ds: SPDDataset, frame: str) -> dict:
    return ds[[s.frame for s in ds.specs].index(frame)]


def to_current(k_now: int, xy) -> np.ndarray:
    """World xy -> the ego frame of vehicle frame k_now."""
    p = ego_pose(vtime(k_now)).inverse().apply(np.array([[xy[0], xy[1], 20.0]]))
    return p[0, :2]


def expected_occupancy(k_now: int, k: int, grid: BEVGrid) -> np.ndarray:
    """Car and pedestrian (not the cone, not the ego) at frame k, ego footprint zeroed."""
    boxes = [[*to_current(k_now, xy), ln, wd, yaw - HEADING]
             for typ, _, xy, ln, wd, yaw in actors(vtime(k))[:2]]
    occ = rasterize_boxes(np.array(boxes), grid)
    ego = to_current(k_now, ego_pose(vtime(k)).t[:2])
    occ[box_id_raster([[*ego, 4.084, 1.85, 0.0]], grid) >= 0] = 0
    return occ


# --------------------------------------------------------------------------- contract
def test_every_contract_key_and_shape(ds10):
    s = sample_of(ds10, "000015")
    assert set(s) == set(SHAPES_H4_T10) | {"meta"}
    for key, shape in SHAPES_H4_T10.items():
        assert tuple(s[key].shape) == shape, key
    assert s["command"].dtype == torch.long
    for key in ("infra_valid", "traj_valid", "world_valid", "flow_valid", "agents_valid",
                "agents_present_valid", "occ_ego_seen", "occ_roadside_only", "roadside_critical"):
        assert s[key].dtype == torch.bool, key
    assert s["img_ego"].min() >= 0 and s["img_ego"].max() <= 1
    assert s["meta"]["sequence"] == "0000" and s["meta"]["vehicle_frame"] == "000015"
    assert s["meta"]["infrastructure_frame"] == "000115"
    assert s["meta"]["timestamp"] == pytest.approx(vtime(15), abs=1e-6)


def test_index_counts_and_skips(ds10):
    assert [s.frame for s in ds10.specs] == [f"{k:06d}" for k in range(15, 26)]
    assert ds10.skipped == {"history": 15, "future": 50, "missing_files": 0}
    assert ds10.missing_infra == 1 and ds10.missing_map == 0


def test_ego_history_trajectory_state_and_command(ds10):
    s = sample_of(ds10, "000015")
    hist = [V * (vtime(k) - vtime(15)) for k in (0, 5, 10, 15)]
    assert np.allclose(s["ego_hist"].numpy(), np.column_stack([hist, np.zeros(4)]), atol=1e-4)
    fut = [V * (vtime(15 + 5 * m) - vtime(15)) for m in range(1, 11)]
    assert np.allclose(s["traj"].numpy(), np.column_stack([fut, np.zeros(10)]), atol=1e-4)
    assert s["traj_valid"].all()
    assert np.allclose(s["ego_state"].numpy(), [V, 0, 0, 0, 0], atol=1e-3)
    assert s["command"].item() == FOLLOW                                   # destination 60 m straight ahead


def test_pair_geometry_from_poses(ds10):
    s = sample_of(ds10, "000015")
    inf_in_ego = ego_pose(vtime(15)).inverse() @ INFRA_POSE
    dt = itime(15) - vtime(15)
    dpsi = 2.5 - HEADING
    expected = [inf_in_ego.t[0] + OFFSET[0], inf_in_ego.t[1] + OFFSET[1], math.sin(dpsi), math.cos(dpsi),
                dt, math.exp(-abs(dt) / 0.5)]
    assert np.allclose(s["pair_geometry"].numpy(), expected, atol=1e-4)
    assert s["infra_valid"].item()


def test_bev_histories_align_static_pole_in_current_frame(ds10):
    s = sample_of(ds10, "000015")
    g = ds10.grid
    for bev, shift in ((s["bev_ego"], (0.0, 0.0)), (s["bev_inf"], OFFSET)):
        p = to_current(15, POLE) + np.array(shift)
        i, j, inside = g.cell_index(p[0], p[1])
        assert inside
        for h in range(4):
            occ = bev[h, 0].numpy()
            assert occ.sum() == 1.0 and occ[i, j] == 1.0                   # the same cell in every frame
            assert bev[h, 2, i, j].item() == 1.0                           # 25 returns saturate n_ref = 20
            # the pole top at world z 21.0 is 1.0 m above the LiDAR: (1.0 - (-4)) / 8
            assert bev[h, 1, i, j].item() == pytest.approx(5.0 / 8.0, abs=1e-3)


def test_occupancy_excludes_cone_and_ego_and_follows_actors(ds10):
    s = sample_of(ds10, "000015")
    g = ds10.grid
    assert np.array_equal(s["occ_present"].numpy(), expected_occupancy(15, 15, g))
    for tau in range(1, 11):
        assert np.array_equal(s["occ"][tau - 1].numpy(), expected_occupancy(15, 15 + 5 * tau, g)), tau
    assert s["world_valid"].all()
    assert s["occ_present"][g.cell_index(0.0, 0.0)[:2]].item() == 0        # ego footprint empty


def test_visibility_masks_and_roadside_critical_flag(ds10):
    """Only the pole has LiDAR returns, so no actor is seen; the hidden pedestrian passes about 4.5 m
    beside the ego's path (17 m ahead at frame 15), within the 10 m of a roadside-critical sample."""
    s = sample_of(ds10, "000015")
    assert s["occ"].sum() > 0
    assert not s["occ_ego_seen"].any() and not s["occ_roadside_only"].any()
    assert bool(s["roadside_critical"])


def test_flow_is_actor_displacement_on_actor_cells(ds10):
    s = sample_of(ds10, "000015")
    g = ds10.grid
    rot = np.array([[math.cos(HEADING), math.sin(HEADING)], [-math.sin(HEADING), math.cos(HEADING)]])
    for tau in (1, 4, 10):
        dt = vtime(15 + 5 * tau) - vtime(15 + 5 * (tau - 1))
        car = to_current(15, CAR0 + CAR_V * (vtime(15 + 5 * tau) - T0))
        cells = rasterize_boxes([[*car, 4.5, 1.9, 1.9 - HEADING]], g) > 0
        flow, valid = s["flow"][tau - 1].numpy(), s["flow_valid"][tau - 1].numpy()
        assert valid[cells].all()
        assert np.allclose(flow[:, cells], (rot @ CAR_V * dt)[:, None], atol=1e-4)
        ped = to_current(15, PED0 + PED_V * (vtime(15 + 5 * tau) - T0))
        ped_cells = box_id_raster([[*ped, 0.6, 0.6, 0.0]], g) >= 0
        assert np.allclose(flow[:, ped_cells], (rot @ PED_V * dt)[:, None], atol=1e-4)
        assert valid.sum() == cells.sum() + ped_cells.sum()
        assert np.all(flow[:, ~valid] == 0)


def test_agents_are_future_vehicles_without_ego(ds10):
    s = sample_of(ds10, "000015")
    assert s["agents_valid"].all()                                         # only the car: N = 1
    for tau in range(1, 11):
        car = to_current(15, CAR0 + CAR_V * (vtime(15 + 5 * tau) - T0))
        assert np.allclose(s["agents"][tau - 1, 0].numpy(), [*car, 4.5, 1.9, 1.9 - HEADING], atol=1e-4)
    rot = np.array([[math.cos(HEADING), math.sin(HEADING)], [-math.sin(HEADING), math.cos(HEADING)]])
    car_now = to_current(15, CAR0 + CAR_V * (vtime(15) - T0))
    assert np.allclose(s["agents_present"][0].numpy(), [*car_now, 4.5, 1.9, 1.9 - HEADING, *(rot @ CAR_V)],
                       atol=1e-3)


def test_drivable_lane_under_the_ego(ds10):
    d = sample_of(ds10, "000015")["drivable"][0].numpy()
    g = ds10.grid
    for (x, y), want in (((0.0, 0.0), 1.0), ((50.0, 1.0), 1.0), ((20.0, 8.0), 0.0), ((20.0, -30.0), 0.0)):
        i, j, _ = g.cell_index(x, y)
        assert d[i, j] == want, (x, y)


def test_frame_without_partner_gives_zeros(ds10):
    s = sample_of(ds10, UNPAIRED)
    assert not s["infra_valid"].item() and s["meta"]["infrastructure_frame"] is None
    for key in ("img_inf", "bev_inf", "pair_geometry"):
        assert torch.count_nonzero(s[key]) == 0, key


def test_missing_partner_files_give_zeros(scene2, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(scene2, root)
    (root / "infrastructure-side" / "velodyne" / "000115.pcd").unlink()
    ds = SPDDataset(root, split="all", verbose=False)
    s = sample_of(ds, "000015")
    assert not s["infra_valid"].item() and torch.count_nonzero(s["bev_inf"]) == 0
    assert s["pair_geometry"][5].item() == 0.0 and ds.missing_infra == 2   # 000015 and 000020


def test_missing_vehicle_history_cloud_is_counted(scene2, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(scene2, root)
    (root / "vehicle-side" / "velodyne" / "000005.pcd").unlink()        # history of 000015 and 000020
    ds = SPDDataset(root, split="all", verbose=False)
    assert [s.frame for s in ds.specs] == ["000025"] and ds.skipped["missing_files"] == 2
    assert "missing_files': 2" in ds.summary()
    cloud = root / "vehicle-side" / "velodyne" / "000005.pcd"
    assert ds.missing_files == [str(cloud)] and f"missing files (1): {cloud}" in ds.summary()


def test_summary_names_the_first_missing_files(scene2, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(scene2, root)
    gone = [root / "vehicle-side/calib/novatel_to_world/000005.json",       # a past pose of 000015, 000020
            root / "cooperative/label/000050.json",                        # a future step's labels
            root / "infrastructure-side/velodyne/000110.pcd",              # an infra history cloud
            root / "cooperative/label/000060.json"]
    for path in gone:
        path.unlink()
    ds = SPDDataset(root, split="all", verbose=False)
    assert sorted(ds.missing_files) == sorted(map(str, gone))
    summary = ds.summary()
    assert "missing files (4): " in summary and summary.endswith(", ...")
    assert sum(str(path) in summary for path in gone) == 3                  # the first three are named
    assert [s.frame for s in ds.specs] == ["000025"] and ds.skipped["missing_files"] == 2


@pytest.mark.parametrize("rel, key", [
    ("vehicle-side/velodyne/000005.pcd", "key 'pointcloud_path' of vehicle"),
    ("vehicle-side/calib/lidar_to_novatel/000005.json", "key 'calib_lidar_to_novatel_path' of vehicle"),
    ("infrastructure-side/image/000115.jpg", "key 'image_path' of infrastructure"),
    ("cooperative/label/000035.json", "cooperative labels of vehicle frame")])
def test_strict_raises_naming_the_first_missing_file(scene2, tmp_path, rel, key):
    root = tmp_path / "copy"
    shutil.copytree(scene2, root)
    (root / rel).unlink()
    SPDDataset(root, split="all", verbose=False)                           # skips or degrades, no error
    with pytest.raises(FileNotFoundError, match=re.escape(str(root / rel)) + " does not exist.*" + key):
        SPDDataset(root, split="all", verbose=False, strict=True)


def test_split_file_outside_the_folder(scene2, tmp_path):
    root, split = tmp_path / "copy", tmp_path / "elsewhere" / "split.json"
    shutil.copytree(scene2, root)
    split.parent.mkdir()
    (root / "cooperative-split-data-spd.json").rename(split)
    with pytest.raises(FileNotFoundError) as err:
        SPDDataset(root, split="train", verbose=False)
    text = str(err.value)
    assert str(root / "cooperative-split-data-spd.json") in text and "--split-file PATH" in text
    assert "DAIR-V2X" in text and "UniV2X" in text
    ds = SPDDataset(root, split="train", verbose=False, split_file=split)
    assert [s.frame for s in ds.specs] == ["000015", "000020", "000025"] and ds.layout.split_file == split
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "absent.json"))):
        SPDDataset(root, split="train", verbose=False, split_file=tmp_path / "absent.json")


def test_keyframe_folder_gives_the_same_samples(ds10, scene2):
    ds2 = SPDDataset(scene2, split="train", verbose=False)
    assert [s.frame for s in ds2.specs] == ["000015", "000020", "000025"]
    for frame in ("000015", "000020", "000025"):
        a, b = sample_of(ds10, frame), sample_of(ds2, frame)
        assert a["meta"] == b["meta"]
        for key in SHAPES_H4_T10:
            assert torch.equal(a[key], b[key]), (frame, key)


def test_empty_split_raises_naming_root_and_split(scene2):
    with pytest.raises(ValueError, match=r"spd2.*'val'"):
        SPDDataset(scene2, split="val", verbose=False)


def test_small_history_horizon_and_grid(scene2):
    ds = SPDDataset(scene2, split="all", grid=GridConfig(nx=32, ny=16), history=2, horizon=3,
                    img_size=16, verbose=False)
    s = ds[0]
    assert s["bev_ego"].shape == (2, 3, 32, 16) and s["occ"].shape == (3, 32, 16)
    assert s["img_ego"].shape == (3, 16, 16) and s["ego_hist"].shape == (2, 2)
    # H = 2 still needs the pose at t - 1 s for the ego state: frames 000010.. have it
    assert ds.specs[0].frame == "000010"


# --------------------------------------------------------------------------- helpers
@pytest.mark.parametrize("xy, yaw, cmd", [
    ((30.0, 20.0), math.radians(90), LEFT), ((30.0, -20.0), math.radians(-60), RIGHT),
    ((10.0, 0.0), 0.0, STOP), ((60.0, 2.0), math.radians(10), FOLLOW),
    ((8.0, 5.0), math.radians(40), LEFT),                                  # a turn outranks stop
    ((40.0, 0.0), math.radians(34), FOLLOW), ((-30.0, 1.0), math.radians(179), LEFT)])
def test_route_command_rule(xy, yaw, cmd):
    assert route_command(xy, yaw) == cmd


def test_ego_state_of_constant_acceleration_turn():
    t = np.array([-1.0, -0.5, 0.0])
    x, y = 3.0 * t + 0.5 * 2.0 * t ** 2, -1.0 * t + 0.5 * 0.4 * t ** 2
    yaw = 0.2 * t + 3.1                                                    # crosses +pi: unwrapped
    yaw = np.arctan2(np.sin(yaw), np.cos(yaw))
    assert np.allclose(ego_state_from_poses(t, np.column_stack([x, y]), yaw), [3.0, -1.0, 2.0, 0.4, 0.2],
                       atol=1e-5)


def test_temporal_confidence_values():
    assert temporal_confidence(0.0, 0.5) == 1.0
    assert temporal_confidence(-0.5, 0.5) == pytest.approx(math.exp(-1))


def test_collate_pads_agents(ds10):
    a = sample_of(ds10, "000015")
    b = dict(a, agents=torch.ones(10, 3, 5), agents_valid=torch.ones(10, 3, dtype=torch.bool),
             agents_present=torch.zeros(0, 7), agents_present_valid=torch.zeros(0, dtype=torch.bool))
    batch = collate([a, b])
    assert batch["agents"].shape == (2, 10, 3, 5) and batch["agents_valid"].shape == (2, 10, 3)
    assert batch["agents_valid"][0, :, 0].all() and not batch["agents_valid"][0, :, 1:].any()
    assert (batch["agents_present"].shape == (2, 1, 7)
            and batch["agents_present_valid"].tolist() == [[True], [False]])
    assert batch["bev_ego"].shape == (2, 4, 3, 128, 128) and batch["command"].shape == (2,)
    assert batch["meta"]["vehicle_frame"] == ["000015", "000015"]
    empty = dict(b, agents=torch.zeros(10, 0, 5), agents_valid=torch.zeros(10, 0, dtype=torch.bool))
    assert collate([empty, empty])["agents"].shape == (2, 10, 1, 5)


# --------------------------------------------------------------------------- cache
def test_cache_second_load_identical_and_corrupt_entry_rebuilt(scene2, tmp_path):
    cache = tmp_path / "cache"
    ds = SPDDataset(scene2, split="all", cache_dir=cache, verbose=False)
    first = ds[0]
    path = ds.cache_path(0)
    assert path.is_file()
    again = SPDDataset(scene2, split="all", cache_dir=cache, verbose=False)[0]
    for key in SHAPES_H4_T10:
        assert torch.equal(first[key], again[key]), key
    assert again["meta"] == first["meta"]
    path.write_bytes(b"not a torch file")
    rebuilt = ds[0]
    assert torch.equal(rebuilt["occ"], first["occ"]) and path.stat().st_size > 1000
    assert torch.load(path, weights_only=True)["key"] == ["0000", "000015"]
    assert not list(cache.glob("*.tmp"))


def test_cache_entry_for_another_config_is_not_used(scene2, tmp_path):
    cache = tmp_path / "cache"
    a = SPDDataset(scene2, split="all", cache_dir=cache, tau_c=0.5, verbose=False)
    b = SPDDataset(scene2, split="all", cache_dir=cache, tau_c=0.1, verbose=False)
    assert a.cache_path(0) != b.cache_path(0)
    ka, kb = a[0]["pair_geometry"][5].item(), b[0]["pair_geometry"][5].item()
    dt = itime(15) - vtime(15)
    assert (ka == pytest.approx(math.exp(-dt / 0.5), abs=1e-5)
            and kb == pytest.approx(math.exp(-dt / 0.1), abs=1e-5))
    # an entry renamed onto another config's path (stale hash inside) is rebuilt, not used
    shutil.copy(a.cache_path(0), b.cache_path(0))
    assert b[0]["pair_geometry"][5].item() == pytest.approx(kb, abs=1e-6)


# --------------------------------------------------------------------------- built from the model config
def small_config(step_dt: float):
    """A preset with a small grid, H = 2, T = 3 and the given step (the tiny preset's other values)."""
    from v2xwam_lite.config import ModelConfig
    return ModelConfig.tiny().replace(grid=GridConfig(nx=32, ny=16), history=2, horizon=3, img_size=16,
                                      step_dt=step_dt)


def test_step_dt_of_the_config_reaches_every_dataset_built_from_it(scene10, monkeypatch):
    """At 0.4 s a step is 4 frames of the 10 Hz folder. H = 2 still needs the pose two steps back for the
    ego state, so the first sample is frame 8; T = 3 needs the frame 1.2 s ahead, so the last is 63. The
    frames of sample k are then k - 8, k - 4, k (state), k - 4, k (history), k + 4, k + 8, k + 12 (future)."""
    from v2xwam_lite.closedloop import EpisodeInputs
    from v2xwam_lite.evaluate import split_loader
    from v2xwam_lite.notebooks import open_dataset
    from v2xwam_lite.train import build_datasets

    monkeypatch.setenv("V2XWAM_DATA", str(scene10))
    for step_dt, stride in ((0.4, 4), (0.5, 5)):
        cfg = small_config(step_dt)
        built = {"from_config": SPDDataset.from_config(cfg, scene10, "train", verbose=False),
                 "train": build_datasets(scene10, cfg, val_split=None)[0],
                 "evaluate": split_loader(scene10, cfg, "train").dataset,
                 "notebooks": open_dataset("train", cfg)}
        first, last = 2 * stride, N_FRAMES - 1 - 3 * stride
        for name, ds in built.items():
            assert ds.step_dt == step_dt and ds.grid.shape == (32, 16) and ds.img_size == 16, name
            assert [s.frame for s in ds.specs] == [f"{k:06d}" for k in range(first, last + 1)], name
            spec = ds.specs[0]
            assert spec.state == [f"{k * stride:06d}" for k in (0, 1, 2)], name
            assert spec.history == spec.state[1:], name
            assert spec.future == [f"{k * stride:06d}" for k in (3, 4, 5)], name
        # the closed loop's input builder: the latest frame (75) and its history, one step apart
        latest = EpisodeInputs(scene10, ego_pose(vtime(N_FRAMES - 1)), cfg).specs[0]
        assert latest.frame == f"{N_FRAMES - 1:06d}" and latest.future == []
        assert latest.state == [f"{N_FRAMES - 1 - k * stride:06d}" for k in (2, 1, 0)]


def test_from_config_refuses_an_argument_the_config_fixes(scene2):
    with pytest.raises(TypeError, match="step_dt.*model config"):
        SPDDataset.from_config(small_config(0.5), scene2, "all", step_dt=0.4, verbose=False)


def test_a_subclass_changes_the_received_message_through_the_public_hooks(ds10):
    """No message arrives: the roadside inputs are those of a frame without a partner, the targets stay."""

    class NoMessage(SPDDataset):
        def infra_frame(self, spec):
            return None

    quiet = ds10.derived(NoMessage)
    assert isinstance(quiet, NoMessage) and quiet.specs is ds10.specs
    index = [s.frame for s in ds10.specs].index("000015")
    clean, dropped = ds10[index], quiet[index]
    assert not dropped["infra_valid"].item() and clean["infra_valid"].item()
    for key in ("img_inf", "bev_inf", "pair_geometry"):
        assert torch.count_nonzero(dropped[key]) == 0, key
    for key in set(SHAPES_H4_T10) - {"img_inf", "bev_inf", "pair_geometry", "infra_valid"}:
        assert torch.equal(clean[key], dropped[key]), key
    present = quiet.present_step(index)                           # the targets' view keeps the true clouds
    assert present.labels is not None and present.rsu_points is not None
    assert np.array_equal(present.rsu_points, quiet.clouds_in_ego(ds10.specs[index])[1])
