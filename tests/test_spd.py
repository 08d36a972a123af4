"""V2X-Seq-SPD reader and writer.

The hand-made folder below is written with json.dump straight from the format document
(docs/V2X_SEQ_SPD_FORMAT.md), not through SPDWriter, so reader and writer are checked
against the document independently.
"""
import json
import math
import re

import cv2
import numpy as np
import pytest

from v2xwam_lite.data import Box3D, Lane, MapData, SPDLayout, SPDWriter, read_pcd
from v2xwam_lite.geometry import Transform3D

ROT90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # yaw +90 deg
ROT180 = [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
EYE = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
T0 = 1626155122000000  # microseconds


def _dump(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _ascii_pcd(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
            f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {len(rows)}\nDATA ascii\n")
    path.write_text(head + "".join(" ".join(map(str, r)) + "\n" for r in rows))


def _vehicle_record(fid, ts_us):
    return {"image_path": f"image/{fid}.jpg", "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "calib_lidar_to_camera_path": f"calib/lidar_to_camera/{fid}.json",
            "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{fid}.json",
            "calib_novatel_to_world_path": f"calib/novatel_to_world/{fid}.json",
            "label_camera_std_path": f"label/camera/{fid}.json",
            "label_lidar_std_path": f"label/lidar/{fid}.json",
            "intersection_loc": "yizhuang10", "image_timestamp": str(ts_us + 79500),
            "pointcloud_timestamp": str(ts_us), "frame_id": fid, "start_frame_id": "000000",
            "end_frame_id": "000002", "num_frames": 3, "sequence_id": "0000"}


def _infra_record(fid, ts_us):
    return {"image_path": f"image/{fid}.jpg", "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{fid}.json",
            "calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{fid}.json",
            "label_camera_std_path": f"label/camera/{fid}.json",
            "label_lidar_std_path": f"label/virtuallidar/{fid}.json", "intersection_loc": "yizhuang10",
            "camera_ip": "172_18_9_20", "camera_id": "0", "lidar_id": "140",
            "image_timestamp": str(ts_us + 11050), "pointcloud_timestamp": str(ts_us), "frame_id": fid,
            "valid_frames_splits": [{"start_frame_id": "000010", "end_frame_id": "000011"}],
            "num_frames": "2", "sequence_id": "0000"}


def _label(track, x, **extra):
    # keys deliberately out of the documented order; 3d_dimensions ordered h, w, l
    rec = {"rotation": 0.5, "3d_location": {"z": -0.8, "x": x, "y": -3.0}, "type": "Car",
           "3d_dimensions": {"h": 1.5, "w": 1.8, "l": 4.4}, "track_id": track, "alpha": -1.5,
           "occluded_state": 1, "truncated_state": 0,
           "2d_box": {"xmin": 812.4, "ymin": 540.2, "xmax": 960.7, "ymax": 640.9},
           "token": f"5b0f2c1e-8d7a-3c4b-9e2f-0a1b2c3d4e{track[-2:]}"}
    rec.update(extra)
    return rec


def make_spd(root):
    """Vehicle frames 000000-000002 (sequence 0000), infra frames 000010-000011.

    Pairs: 000000 <-> 000010 (offset -0.5, 0.25); 000001 <-> 000099 (absent infra frame);
    000002 has no pair. Vehicle LiDAR -> NovAtel: identity rotation, t = (1, 0, 2);
    NovAtel -> world: yaw 90 deg, t = (100, 200, 10); infra -> world: yaw 180 deg,
    t = (110, 205, 16).
    """
    veh, inf = root / "vehicle-side", root / "infrastructure-side"
    times = {"000000": T0, "000001": T0 + 100_000, "000002": T0 + 200_000}
    _dump(veh / "data_info.json", [_vehicle_record(f, t) for f, t in times.items()])
    for f in times:
        _dump(veh / "calib/lidar_to_novatel" / f"{f}.json",
              {"transform": {"rotation": EYE, "translation": [[1.0], [0.0], [2.0]]}})  # nested
        _dump(veh / "calib/novatel_to_world" / f"{f}.json",
              {"rotation": ROT90, "translation": [100.0, 200.0, 10.0]})  # flat
        _dump(veh / "calib/lidar_to_camera" / f"{f}.json",
              {"rotation": [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]],
               "translation": [[0.0], [0.5], [-1.0]]})
        _dump(veh / "calib/camera_intrinsic" / f"{f}.json",
              {"cam_K": [2000.0, 0.0, 960.0, 0.0, 2100.0, 540.0, 0.0, 0.0, 1.0], "cam_D": [0.0] * 5})
        _dump(veh / "label/lidar" / f"{f}.json", [_label("004211", 18.0), _label("004212", 30.0)])
        _dump(veh / "label/camera" / f"{f}.json", [_label("004211", 18.1)])
        _ascii_pcd(veh / "velodyne" / f"{f}.pcd",
                   [[1.5, -2.0, 0.25, 10], [float("nan"), 0, 0, 0], [3, 4, 5, 255]])
        (veh / "image").mkdir(parents=True, exist_ok=True)
        bgr = np.zeros((8, 16, 3), np.uint8)
        bgr[..., 2] = 255  # pure red in OpenCV's BGR order
        cv2.imwrite(str(veh / "image" / f"{f}.jpg"), bgr)
    itimes = {"000010": T0 + 62_900, "000011": T0 + 162_900}
    _dump(inf / "data_info.json", [_infra_record(f, t) for f, t in itimes.items()])
    for f in itimes:
        _dump(inf / "calib/virtuallidar_to_world" / f"{f}.json",
              {"rotation": ROT180, "translation": [[110.0], [205.0], [16.0]],
               "relative_error": {"delta_x": 0.0}})
        _dump(inf / "calib/virtuallidar_to_camera" / f"{f}.json",
              {"rotation": EYE, "translation": [0.0, 0.0, 0.0]})
        _dump(inf / "calib/camera_intrinsic" / f"{f}.json",  # only the 3x4 P fallback
              {"P": [1000.0, 0.0, 640.0, 5.0, 0.0, 1100.0, 360.0, 6.0, 0.0, 0.0, 1.0, 7.0]})
        _dump(inf / "label/virtuallidar" / f"{f}.json", [_label("000733", 40.0)])
        _ascii_pcd(inf / "velodyne" / f"{f}.pcd", [[3.0, 1.0, -6.0, 80]])
    _dump(root / "cooperative/data_info.json", [
        {"vehicle_frame": "000000", "infrastructure_frame": "000010", "vehicle_sequence": "0000",
         "infrastructure_sequence": "0000", "system_error_offset": {"delta_x": -0.5, "delta_y": 0.25}},
        {"infrastructure_sequence": "0000", "system_error_offset": {"delta_y": 0.0, "delta_x": 0.0},
         "vehicle_frame": "000001", "infrastructure_frame": "000099", "vehicle_sequence": "0000"}])
    _dump(root / "cooperative/label/000000.json", [_label(
        "002762", 18.0, from_side="veh", veh_pointcloud_timestamp=str(T0), inf_pointcloud_timestamp="-1",
        veh_frame_id="000000", inf_frame_id="000010", veh_track_id="004211", inf_track_id="-1",
        veh_token="5b0f2c1e-8d7a-3c4b-9e2f-0a1b2c3d4e11", inf_token="-1")])
    _dump(root / "maps/yizhuang10.json", {
        "LANE": {"lane_1": {"lane_type": "CITY_DRIVING", "turn_direction": "LEFT", "is_intersection": True,
                            "has_traffic_control": True, "l_neighbor_id": None, "r_neighbor_id": "lane_2",
                            "predecessors": ["lane_0"], "successors": ["lane_3", "lane_4"],
                            "centerline": ["(2636.5, 1745.25)", "(2640.0, 1750.0)"],
                            "left_boundary": ["(2636.0, 1746.0)", "(2639.5, 1751.0)"],
                            "right_boundary": ["(2637.0, 1744.5)", "(2640.5, 1749.0)"]}},
        "JUNCTION": {"j_1": {"polygon": ["(0.0, 0.0)", "(10.0, 0.0)", "(10.0, 10.0)"]}},
        "CROSSWALK": {"c_1": {"polygon": ["(1.5, -2.5)", "(3.0, -2.5)", "(3.0, 4.0)", "(1.5, 4.0)"]}},
        "STOPLINE": {}})
    _dump(root / "cooperative-split-data-spd.json", {"batch_split": {"train": ["0000"], "val": ["0003"]}})
    return root


@pytest.fixture
def spd(tmp_path):
    return make_spd(tmp_path / "spd")


# --------------------------------------------------------------------------- hand-made folder
def test_hand_made_folder_records_and_pairs(spd):
    lay = SPDLayout(spd)
    assert sorted(lay.vehicle) == ["000000", "000001", "000002"]
    assert lay.sequences() == {"0000": ["000000", "000001", "000002"]}
    assert lay.infra_sequences() == {"0000": ["000010", "000011"]}
    assert lay.infra["000010"]["num_frames"] == 2  # given as the string "2"
    assert lay.timestamp("vehicle", "000001") == pytest.approx(1626155122.1, abs=1e-6)
    assert (lay.timestamp("infrastructure", "000010") - lay.timestamp("vehicle", "000000")
            == pytest.approx(0.0629, abs=1e-6))
    assert lay.pairs["000000"].infrastructure_frame == "000010"
    assert lay.pairs["000000"].offset == (-0.5, 0.25)
    assert "000002" not in lay.pairs
    assert [p.vehicle_frame for p in lay.missing_partners] == ["000001"]
    assert lay.pairs["000001"].infrastructure_frame not in lay.infra
    assert lay.intersection("vehicle", "000000") == "yizhuang10"
    assert lay.split_sequences("train") == ["0000"]
    assert lay.split_sequences("val") == []  # sequence 0003 is not in this folder
    assert lay.split_sequences("all") == ["0000"]


def test_hand_made_labels_points_images_cameras(spd):
    lay = SPDLayout(spd)
    boxes = lay.labels("vehicle", "000000")
    assert [b.track_id for b in boxes] == ["004211", "004212"]
    b = boxes[0]
    assert (b.type, b.x, b.y, b.z, b.l, b.w, b.h, b.yaw) == ("Car", 18.0, -3.0, -0.8, 4.4, 1.8, 1.5, 0.5)
    assert b.token.endswith("4e11") and b.extra["2d_box"]["xmax"] == 960.7 and b.extra["occluded_state"] == 1
    coop = lay.labels("cooperative", "000000")[0]
    assert (coop.track_id == "002762" and coop.extra["veh_track_id"] == "004211"
            and coop.extra["inf_track_id"] == "-1")
    assert lay.labels("infrastructure", "000011")[0].x == 40.0
    np.testing.assert_array_equal(lay.points("vehicle", "000002"), [[1.5, -2.0, 0.25, 10.0], [3, 4, 5, 255]])
    img = lay.image("vehicle", "000000")
    assert img.shape == (8, 16, 3) and img[..., 0].min() > 240 and img[..., 1:].max() < 15  # RGB red
    K, l2c = lay.camera("vehicle", "000000")
    np.testing.assert_array_equal(K, [[2000, 0, 960], [0, 2100, 540], [0, 0, 1]])
    np.testing.assert_allclose(l2c.apply(np.array([[10.0, 0.0, 0.0]])), [[0.0, 0.5, 9.0]])  # 10 m ahead
    K_inf, _ = lay.camera("infrastructure", "000010")
    np.testing.assert_array_equal(K_inf, [[1000, 0, 640], [0, 1100, 360], [0, 0, 1]])  # P[:, :3]


def test_hand_made_map(spd):
    m = SPDLayout(spd).map("yizhuang10")
    lane = m.lanes[0]
    assert isinstance(lane, Lane) and lane.id == "lane_1"
    np.testing.assert_array_equal(lane.centerline, [[2636.5, 1745.25], [2640.0, 1750.0]])
    assert lane.left_boundary.shape == (2, 2) and lane.right_boundary[1, 1] == 1749.0
    assert lane.turn_direction == "LEFT" and lane.is_intersection and lane.successors == ["lane_3", "lane_4"]
    np.testing.assert_array_equal(m.crosswalks[0], [[1.5, -2.5], [3.0, -2.5], [3.0, 4.0], [1.5, 4.0]])
    assert len(m.junctions) == 1 and m.junctions[0].shape == (3, 2)


def test_frame_chain_with_system_error_offset(spd):
    lay = SPDLayout(spd)
    # vehicle LiDAR origin: NovAtel (1, 0, 2), rotated by +90 deg -> (0, 1, 2), + (100, 200, 10)
    np.testing.assert_allclose(lay.vehicle_lidar_to_world("000000").apply(np.zeros((1, 3))), [[100, 201, 12]])
    # infra point (3, 1, -6): yaw 180 -> (-3, -1, -6) + (110, 205, 16) = world (107, 204, 10);
    # world - (100, 200, 10) = (7, 4, 0); yaw -90 -> (4, -7, 0); - (1, 0, 2) -> (3, -7, -2);
    # + system error offset (-0.5, 0.25, 0) in the vehicle-LiDAR frame -> (2.5, -6.75, -2)
    pair = lay.pairs["000000"]
    T = lay.infra_to_vehicle(pair.infrastructure_frame, "000000", pair.offset)
    np.testing.assert_allclose(T.apply(np.array([[3.0, 1.0, -6.0]])), [[2.5, -6.75, -2.0]], atol=1e-9)
    np.testing.assert_allclose(lay.infra_to_vehicle("000010", "000000").apply(np.array([[3.0, 1.0, -6.0]])),
                               [[3.0, -7.0, -2.0]], atol=1e-9)
    assert T.yaw == pytest.approx(math.pi / 2)  # infra heading 180 deg seen from a vehicle heading 90 deg
    pts = lay.points("infrastructure", "000010")
    np.testing.assert_allclose(T.apply(pts), [[2.5, -6.75, -2.0, 80.0]], atol=1e-6)


# --------------------------------------------------------------------------- writer round trip
def _scene_writer(root, finalize=True):
    w = SPDWriter(root)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    img[:, :16] = (200, 30, 10)
    K = np.array([[500.0, 0, 16], [0, 500.0, 12], [0, 0, 1]])
    l2n = Transform3D.from_pose2d(0.9, 0.05, 0.01, z=1.8)
    for k, fid in enumerate(["000005", "000006"]):
        box = Box3D("Car", "000007", 10.0 + k, -2.5, -0.75, 4.5, 1.9, 1.6, 0.25, extra={"occluded_state": 2})
        w.add_vehicle_frame(fid, "0001", points=rng.normal(0, 20, (500, 4)), image=img, K=K,
                            lidar_to_camera=Transform3D.from_pose2d(0, 0, -math.pi / 2),
                            lidar_to_novatel=l2n,
                            novatel_to_world=Transform3D.from_pose2d(2636.0 + k, 1745.0, 0.3, 21.0),
                            labels=[box], image_timestamp_us=T0 + 100_000 * k + 80_000,
                            pointcloud_timestamp_us=T0 + 100_000 * k, intersection="sim00")
    for k, fid in enumerate(["000020", "000021", "000023"]):
        w.add_infra_frame(fid, "0001", points=rng.normal(0, 20, (300, 4)), image=img, K=K,
                          virtuallidar_to_camera=Transform3D.identity(),
                          virtuallidar_to_world=Transform3D.from_pose2d(2650.0, 1740.0, math.pi, 6.0),
                          labels=[], image_timestamp_us=T0 + 100_000 * k + 50_000,
                          pointcloud_timestamp_us=T0 + 100_000 * k + 40_000, intersection="sim00",
                          pcd_data="binary")
    w.add_pair("000005", "000020", "0001", offset=(-0.7, -0.14))
    w.add_pair("000006", "000022", "0001")  # infra frame 000022 was dropped
    w.add_cooperative_labels("000005", [Box3D("Truck", "000100", 15.0, 3.0, -0.5, 8.0, 2.5, 3.0, -1.0,
                                              extra={"from_side": "inf", "inf_track_id": "000042"})])
    w.add_map("sim00", MapData(
        lanes=[Lane("L0", np.array([[0.0, 0.0], [10.0, 0.1]]), np.array([[0.0, 1.75]]), np.zeros((0, 2)),
                    turn_direction="RIGHT", successors=["L1"])],
        junctions=[np.array([[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0]])], crosswalks=[]))
    w.set_split({"train": ["0001"], "val": []})
    if finalize:
        w.finalize()
    return img, K, l2n


def test_writer_round_trip(tmp_path):
    root = tmp_path / "out"
    img, K, l2n = _scene_writer(root)
    lay = SPDLayout(root)
    assert lay.sequences() == {"0001": ["000005", "000006"]}
    rec = lay.vehicle["000006"]
    assert (rec["start_frame_id"], rec["end_frame_id"], rec["num_frames"]) == ("000005", "000006", 2)
    assert lay.infra["000021"]["valid_frames_splits"] == [{"start_frame_id": "000020",
                                                           "end_frame_id": "000021"},
                                                          {"start_frame_id": "000023",
                                                           "end_frame_id": "000023"}]
    box = lay.labels("vehicle", "000006")[0]
    assert (box.type, box.track_id, box.x, box.l, box.yaw) == ("Car", "000007", 11.0, 4.5, 0.25)
    assert box.extra["occluded_state"] == 2 and set(box.extra["2d_box"]) == {"xmin", "ymin", "xmax", "ymax"}
    assert re.fullmatch(r"[0-9a-f]{8}-[0-9a-f]{4}-3[0-9a-f]{3}-[0-9a-f]{4}-[0-9a-f]{12}", box.token)
    coop = lay.labels("cooperative", "000005")[0]
    assert (coop.type == "Truck" and coop.extra["from_side"] == "inf"
            and coop.extra["inf_track_id"] == "000042")
    assert coop.extra["veh_track_id"] == "-1" and coop.extra["inf_frame_id"] == "000020"
    assert coop.extra["veh_pointcloud_timestamp"] == str(T0)
    Kr, l2c = lay.camera("vehicle", "000005")
    np.testing.assert_array_equal(Kr, K)
    T = lay.vehicle_lidar_to_world("000006")
    expected = Transform3D.from_pose2d(2637.0, 1745.0, 0.3, 21.0) @ l2n
    np.testing.assert_allclose(T.matrix(), expected.matrix(), atol=1e-12)
    assert np.abs(lay.image("vehicle", "000005").astype(int) - img).mean() < 30  # JPEG is lossy
    assert np.abs(lay.image("vehicle", "000005")[4:20, 2:12].astype(int) - (200, 30, 10)).max() < 25
    assert lay.pairs["000005"].offset == (-0.7, -0.14)
    assert [p.vehicle_frame for p in lay.missing_partners] == ["000006"]
    lane = lay.map("sim00").lanes[0]
    np.testing.assert_array_equal(lane.centerline, [[0.0, 0.0], [10.0, 0.1]])
    assert (lane.right_boundary.shape == (0, 2) and lane.successors == ["L1"]
            and lane.turn_direction == "RIGHT")
    assert lay.split_sequences("train") == ["0001"] and lay.split_sequences("val") == []
    split = json.loads((root / "cooperative-split-data-spd.json").read_text())
    assert split["vehicle_split"]["train"] == ["000005", "000006"]
    assert split["cooperative_split"]["train"] == ["000005", "000006"]


def test_writer_points_and_json_format(tmp_path):
    root = tmp_path / "out"
    _scene_writer(root)
    lay = SPDLayout(root)
    pcd_path = root / "vehicle-side/velodyne/000005.pcd"
    assert b"DATA binary_compressed" in pcd_path.read_bytes()[:400]
    np.testing.assert_array_equal(lay.points("vehicle", "000005"), read_pcd(pcd_path))
    rng = np.random.default_rng(0)  # the same draws as _scene_writer: image, then frame 000005's points
    rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    np.testing.assert_array_equal(lay.points("vehicle", "000005"),
                                  rng.normal(0, 20, (500, 4)).astype(np.float32))
    l2n = json.loads((root / "vehicle-side/calib/lidar_to_novatel/000005.json").read_text())
    assert set(l2n) == {"transform"} and np.array(l2n["transform"]["translation"]).shape == (3, 1)
    n2w = json.loads((root / "vehicle-side/calib/novatel_to_world/000005.json").read_text())
    assert n2w["translation"] == [[2636.0], [1745.0], [21.0]]
    label = json.loads((root / "vehicle-side/label/lidar/000005.json").read_text())[0]
    for key in ("token", "type", "track_id", "truncated_state", "occluded_state", "alpha", "2d_box",
                "3d_dimensions", "3d_location", "rotation"):
        assert key in label
    coop = json.loads((root / "cooperative/label/000005.json").read_text())[0]
    for key in ("from_side", "veh_pointcloud_timestamp", "inf_pointcloud_timestamp", "veh_frame_id",
                "inf_frame_id", "veh_track_id", "inf_track_id", "veh_token", "inf_token"):
        assert key in coop
    info = json.loads((root / "vehicle-side/data_info.json").read_text())
    assert isinstance(info[0]["num_frames"], int) and isinstance(info[0]["pointcloud_timestamp"], str)


def test_unfinished_writer_leaves_a_rejected_folder_and_refuses_reuse(tmp_path):
    root = tmp_path / "out"
    _scene_writer(root, finalize=False)
    with pytest.raises(FileNotFoundError, match="vehicle-side/data_info.json"):
        SPDLayout(root)
    with pytest.raises(FileExistsError, match="not empty"):
        SPDWriter(root)
    fresh = SPDWriter(root, overwrite=True)
    assert not (root / "vehicle-side").exists()
    fresh.finalize()
    assert SPDLayout(root).vehicle == {}


def test_writer_rejects_backwards_timestamps(tmp_path):
    w = SPDWriter(tmp_path / "out")
    img = np.zeros((4, 4, 3), np.uint8)
    kw = dict(points=np.zeros((1, 4)), image=img, K=np.eye(3), lidar_to_camera=Transform3D.identity(),
              lidar_to_novatel=Transform3D.identity(), novatel_to_world=Transform3D.identity(), labels=[],
              intersection="", pcd_data="ascii")
    w.add_vehicle_frame("000001", "0000", image_timestamp_us=T0, pointcloud_timestamp_us=T0, **kw)
    w.add_vehicle_frame("000002", "0000", image_timestamp_us=T0 - 1, pointcloud_timestamp_us=T0 - 1, **kw)
    with pytest.raises(ValueError, match="vehicle-side/data_info.json.*pointcloud_timestamp"):
        w.finalize()
    assert not (tmp_path / "out/vehicle-side/data_info.json").exists()


@pytest.mark.parametrize("keep", [True, False])
def test_finalize_again_rewrites_cooperative_labels_unless_told_to_forget_them(tmp_path, keep):
    root = tmp_path / "out"
    w = SPDWriter(root)
    kw = dict(points=np.zeros((1, 4)), image=np.zeros((4, 4, 3), np.uint8), K=np.eye(3),
              lidar_to_camera=Transform3D.identity(), lidar_to_novatel=Transform3D.identity(),
              novatel_to_world=Transform3D.identity(), labels=[], intersection="", pcd_data="ascii")
    box = Box3D("Car", "000001", 5.0, 0.0, -1.0, 4.5, 1.8, 1.5, 0.0)
    first = root / "cooperative/label/000001.json"
    for k, fid in enumerate(["000001", "000002"]):      # a folder that grows frame by frame
        w.add_vehicle_frame(fid, "0000", image_timestamp_us=T0 + 100_000 * k,
                            pointcloud_timestamp_us=T0 + 100_000 * k, **kw)
        w.add_cooperative_labels(fid, [box])
        w.finalize(keep_cooperative=keep)
        if k == 0:
            first.write_text("[]")                      # marks whether the next finalize rewrites it
    assert (first.read_text() == "[]") != keep
    assert [b.track_id for b in SPDLayout(root).labels("cooperative", "000002")] == ["000001"]


# --------------------------------------------------------------------------- bad input
def test_not_an_spd_folder(tmp_path):
    with pytest.raises(FileNotFoundError) as err:
        SPDLayout(tmp_path)
    for name in ("vehicle-side/data_info.json", "infrastructure-side/data_info.json",
                 "cooperative/data_info.json"):
        assert name in str(err.value)
    _dump(tmp_path / "vehicle-side/data_info.json", [])
    with pytest.raises(FileNotFoundError) as err:
        SPDLayout(tmp_path)
    assert "vehicle-side" not in str(err.value) and "infrastructure-side/data_info.json" in str(err.value)


def test_missing_calib_and_missing_point_cloud(spd):
    (spd / "vehicle-side/calib/novatel_to_world/000001.json").unlink()
    (spd / "infrastructure-side/velodyne/000011.pcd").unlink()
    lay = SPDLayout(spd)
    with pytest.raises(FileNotFoundError, match="novatel_to_world/000001.json.*calib_novatel_to_world_path"):
        lay.vehicle_lidar_to_world("000001")
    with pytest.raises(FileNotFoundError, match="velodyne/000011.pcd.*pointcloud_path"):
        lay.points("infrastructure", "000011")
    with pytest.raises(KeyError, match="000077"):
        lay.points("vehicle", "000077")


def test_bad_calibration_values(spd):
    _dump(spd / "vehicle-side/calib/lidar_to_novatel/000000.json",
          {"transform": {"rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
                         "translation": [[0.0], [0.0], [0.0]]}})
    # json.dumps writes NaN as a bare token, which json.load reads back as float('nan')
    _dump(spd / "infrastructure-side/calib/virtuallidar_to_world/000010.json",
          {"rotation": EYE, "translation": [[1.0], [float("nan")], [0.0]]})
    _dump(spd / "vehicle-side/calib/camera_intrinsic/000001.json", {"cam_K": [1.0, 2.0, 3.0]})
    lay = SPDLayout(spd)
    with pytest.raises(ValueError, match=r"lidar_to_novatel/000000.json.*'transform.rotation'.*\(2, 3\)"):
        lay.vehicle_lidar_to_world("000000")
    with pytest.raises(ValueError, match="virtuallidar_to_world/000010.json.*'translation'.*non-finite"):
        lay.infra_lidar_to_world("000010")
    with pytest.raises(ValueError, match="camera_intrinsic/000001.json.*'cam_K'"):
        lay.camera("vehicle", "000001")


def test_label_missing_3d_location(spd):
    bad = _label("004211", 18.0)
    del bad["3d_location"]
    _dump(spd / "vehicle-side/label/lidar/000002.json", [_label("004213", 5.0), bad])
    with pytest.raises(ValueError, match=r"label/lidar/000002.json: object 1: missing key '3d_location'"):
        SPDLayout(spd).labels("vehicle", "000002")


def test_timestamps_going_backwards(spd):
    path = spd / "vehicle-side/data_info.json"
    recs = json.loads(path.read_text())
    recs[2]["pointcloud_timestamp"] = str(T0 + 50_000)  # frame 000002 earlier than 000001
    _dump(path, recs)
    with pytest.raises(ValueError, match=r"vehicle-side/data_info.json: key 'pointcloud_timestamp' goes "
                                         r"backwards in sequence 0000: frame 000002"):
        SPDLayout(spd)


def test_garbled_data_info_and_split(spd):
    (spd / "cooperative-split-data-spd.json").unlink()
    with pytest.raises(FileNotFoundError, match="cooperative-split-data-spd.json"):
        SPDLayout(spd).split_sequences("train")
    path = spd / "cooperative/data_info.json"
    recs = json.loads(path.read_text())
    del recs[1]["system_error_offset"]
    _dump(path, recs)
    with pytest.raises(ValueError,
                       match="cooperative/data_info.json: entry 1 lacks key 'system_error_offset'"):
        SPDLayout(spd)
    path.write_text("{not json")
    with pytest.raises(ValueError, match="cooperative/data_info.json: invalid JSON"):
        SPDLayout(spd)


def test_split_file_given_by_path(spd, tmp_path):
    """The real dataset lacks the split file (DAIR-V2X / UniV2X ship it): it may live anywhere."""
    moved = tmp_path / "split_datas" / "cooperative-split-data-spd.json"
    moved.parent.mkdir()
    (spd / "cooperative-split-data-spd.json").rename(moved)
    with pytest.raises(FileNotFoundError) as err:
        SPDLayout(spd).split_sequences("train")
    text = str(err.value)
    assert text.startswith(str(spd / "cooperative-split-data-spd.json") + " does not exist")
    assert "DAIR-V2X and UniV2X" in text and "--split-file PATH" in text
    assert SPDLayout(spd).split_sequences("all") == ["0000"]                   # 'all' needs no split file
    lay = SPDLayout(spd, split_file=moved)
    assert lay.split_file == moved and lay.split_sequences("train") == ["0000"]
    assert lay.split_sequences("val") == []
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "absent.json"))):
        SPDLayout(spd, split_file=tmp_path / "absent.json")


# --------------------------------------------------------------------------- bad values, paths, encodings
def _edit_record(path, index, **changes):
    recs = json.loads(path.read_text())
    recs[index].update(changes)
    _dump(path, recs)
    return recs


@pytest.mark.parametrize("value", [float("inf"), -float("inf"), float("nan"), 2.5, -1, 0, True, "3 frames",
                                   [3]])
def test_num_frames_that_is_not_a_positive_whole_number_names_file_frame_and_key(spd, value):
    path = spd / "vehicle-side/data_info.json"
    _edit_record(path, 1, num_frames=value)  # json.dumps writes inf as the token Infinity
    with pytest.raises(ValueError, match=re.escape(f"{path}: frame 000001 key 'num_frames'")):
        SPDLayout(spd)


def test_num_frames_given_as_a_whole_float_or_digit_string_is_read(spd):
    path = spd / "vehicle-side/data_info.json"
    _edit_record(path, 1, num_frames=3.0)
    _edit_record(path, 2, num_frames=" 3")
    lay = SPDLayout(spd)
    assert [lay.vehicle[f]["num_frames"] for f in ("000000", "000001", "000002")] == [3, 3, 3]


@pytest.mark.parametrize("value", [None, "0000", {"0000": 1}, 7, [0], ["0000", None]])
def test_split_whose_sequence_list_has_the_wrong_type_names_the_split_and_key(spd, value):
    path = spd / "cooperative-split-data-spd.json"
    _dump(path, {"batch_split": {"train": value, "val": ["0003"]}})
    lay = SPDLayout(spd)
    with pytest.raises(ValueError, match=re.escape(f"{path}: key 'batch_split.train")):
        lay.split_sequences("train")
    assert lay.split_sequences("val") == []                  # the other split is still read


@pytest.mark.parametrize("rotation", [[[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],    # shear, det 1
                                      [[2.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.0]]])   # scale, det 1
def test_pose_calibration_with_determinant_one_that_is_not_a_rotation(spd, rotation):
    path = spd / "vehicle-side/calib/novatel_to_world/000000.json"
    _dump(path, {"rotation": rotation, "translation": [100.0, 200.0, 10.0]})
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    with pytest.raises(ValueError,
                       match=re.escape(f"{path}: key 'rotation' is not a rotation (not orthonormal")):
        SPDLayout(spd).vehicle_lidar_to_world("000000")


def test_pose_calibration_rounded_to_four_decimals_is_accepted(spd):
    c, s = math.cos(0.3), math.sin(0.3)
    rounded = [[round(c, 4), round(-s, 4), 0.0], [round(s, 4), round(c, 4), 0.0], [0.0, 0.0, 1.0]]
    _dump(spd / "vehicle-side/calib/novatel_to_world/000000.json",
          {"rotation": rounded, "translation": [0.0, 0.0, 0.0]})
    T = SPDLayout(spd).vehicle_lidar_to_world("000000")
    np.testing.assert_allclose(T.R, rounded, atol=0)


@pytest.mark.parametrize("key, value", [
    ("pointcloud_path", "../../outside.pcd"),
    ("calib_novatel_to_world_path", "calib/../../../outside.json"),
    ("image_path", "..\\..\\outside.jpg"),
    ("label_lidar_std_path", "ABSOLUTE"),
])
def test_data_info_path_outside_the_dataset_folder_is_refused(spd, key, value):
    outside = spd.parent / "outside.pcd"
    outside.write_bytes((spd / "vehicle-side/velodyne/000000.pcd").read_bytes())   # there is a file to read
    value = str(outside) if value == "ABSOLUTE" else value
    path = spd / "vehicle-side/data_info.json"
    _edit_record(path, 0, **{key: value})
    with pytest.raises(ValueError, match=re.escape(f"{path}: frame 000000 key '{key}'") + ".*outside"):
        SPDLayout(spd)


@pytest.mark.parametrize("key, value", [("intersection_loc", "../../outside"), ("sequence_id", "../0000"),
                                        ("sequence_id", "/tmp/0000")])
def test_names_that_become_file_names_must_not_hold_path_separators(spd, key, value):
    path = spd / "vehicle-side/data_info.json"
    _edit_record(path, 0, **{key: value})
    with pytest.raises(ValueError, match=re.escape(f"{path}: frame 000000 key '{key}'")):
        SPDLayout(spd)


def test_cooperative_frame_id_with_a_path_separator_is_refused(spd):
    path = spd / "cooperative/data_info.json"
    _edit_record(path, 1, vehicle_frame="../../000001")
    with pytest.raises(ValueError, match=re.escape(f"{path}: entry 1 key 'vehicle_frame'")):
        SPDLayout(spd)


@pytest.mark.parametrize("dims", [{"l": 1e9, "w": 1.8, "h": 1.5}, {"l": 4.4, "w": 60.0, "h": 1.5},
                                  {"l": 4.4, "w": 1.8, "h": 51.0}])
def test_box_larger_than_any_road_object_is_refused(spd, dims):
    path = spd / "cooperative/label/000000.json"
    _dump(path, [_label("002762", 18.0, **{"3d_dimensions": dims})])
    name = next(n for n in "lwh" if dims[n] > 50)
    with pytest.raises(ValueError,
                       match=re.escape(f"{path}: object 0: key '3d_dimensions.{name}'") + ".*50 m"):
        SPDLayout(spd).labels("cooperative", "000000")


@pytest.mark.parametrize("text", [str(T0 + 100_000)[:-1] + "\u00b2",                    # superscript two
                                  "\u0661\u0666\u0662\u0666\u0661\u0665\u0665\u0661\u0662\u0662\u0661"
                                  "\u0660\u0660\u0660\u0660\u0660"])                    # Arabic-Indic digits
def test_timestamp_with_non_ascii_digits_names_file_frame_and_key(spd, text):
    path = spd / "vehicle-side/data_info.json"
    _edit_record(path, 1, pointcloud_timestamp=text)
    with pytest.raises(ValueError, match=re.escape(f"{path}: frame 000001 key 'pointcloud_timestamp'")):
        SPDLayout(spd)


def test_frame_id_with_a_non_ascii_digit_names_the_file(spd):
    path = spd / "vehicle-side/data_info.json"
    _edit_record(path, 1, frame_id="00000\u00b2")
    with pytest.raises(ValueError, match=re.escape(f"{path}: entry 1 key 'frame_id'") + ".*ASCII"):
        SPDLayout(spd)


def test_utf16_data_info_and_latin1_label_name_the_file(spd):
    path = spd / "vehicle-side/data_info.json"
    path.write_text(path.read_text(), encoding="utf-16")
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": .*UTF-16.*UTF-8"):
        SPDLayout(spd)
    make_spd(spd)
    label = spd / "vehicle-side/label/lidar/000000.json"
    label.write_bytes(label.read_bytes().replace(b'"Car"', '"Caf\u00e9"'.encode("latin-1")))
    with pytest.raises(ValueError, match=re.escape(str(label)) + ": not UTF-8"):
        SPDLayout(spd).labels("vehicle", "000000")


def test_json_nested_too_deeply_names_the_file(spd):
    path = spd / "vehicle-side/label/lidar/000000.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": .*nested"):
        SPDLayout(spd).labels("vehicle", "000000")


def test_json_object_with_a_repeated_key_names_file_and_key(spd):
    path = spd / "vehicle-side/calib/novatel_to_world/000000.json"
    path.write_text(f'{{"rotation": {json.dumps(EYE)}, "translation": [0, 0, 0], '
                    f'"rotation": {json.dumps(ROT90)}}}')
    with pytest.raises(ValueError, match=re.escape(f"{path}: key 'rotation' appears twice")):
        SPDLayout(spd).vehicle_lidar_to_world("000000")


@pytest.mark.parametrize("value", [None, 5, ["Car"], ""])
def test_label_type_that_is_not_a_class_name_names_file_and_key(spd, value):
    path = spd / "vehicle-side/label/lidar/000000.json"
    _dump(path, [_label("004211", 18.0, type=value)])
    with pytest.raises(ValueError, match=re.escape(f"{path}: object 0: key 'type'")):
        SPDLayout(spd).labels("vehicle", "000000")


def test_true_or_false_where_a_number_belongs_names_file_and_key(spd):
    label = spd / "vehicle-side/label/lidar/000000.json"
    _dump(label, [_label("004211", 18.0, **{"3d_dimensions": {"l": True, "w": 1.8, "h": 1.5}})])
    with pytest.raises(ValueError, match=re.escape(f"{label}: object 0: key '3d_dimensions.l'") + ".*True"):
        SPDLayout(spd).labels("vehicle", "000000")
    coop = spd / "cooperative/data_info.json"
    recs = json.loads(coop.read_text())
    recs[0]["system_error_offset"]["delta_x"] = False
    _dump(coop, recs)
    with pytest.raises(ValueError, match=re.escape(f"{coop}: entry 0 key 'system_error_offset.delta_x'")):
        SPDLayout(spd)
