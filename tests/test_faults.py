"""Cooperative faults on a hand-made SPD folder whose answers are known in closed form.

The scene (flat ground at world z = 0, 2 Hz keyframes only): the ego drives along world +x at
5 m/s; a car crosses along world +y at 6 m/s, another is parked; the roadside LiDAR stands on a
6 m pole with yaw -2 rad. Each roadside sweep holds points filling both car boxes and a ground
grid. Vehicle frames 000000..000015, roadside frames 000100.. 0.1 s older (dt = -0.1 s).
"""
from __future__ import annotations

import json
import math

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from matplotlib.figure import Figure

from v2xwam_lite import ModelConfig
from v2xwam_lite.cli import main
from v2xwam_lite.config import AugmentConfig, LossWeights, TrainConfig
from v2xwam_lite.data import Box3D, SPDWriter
from v2xwam_lite.data.samples import SPDDataset, collate
from v2xwam_lite.faults import (
    CodeCorruption,
    Fault,
    FaultyDataset,
    channel_fault,
    corrupt_codes,
    default_faults,
    fault_curves,
    plot_fault_curves,
)
from v2xwam_lite.geometry import Transform3D, points_in_boxes_2d
from v2xwam_lite.model.wam import V2XWAM

matplotlib.use("Agg")
CFG = ModelConfig.tiny()
N_FRAMES, T0, DT_INF = 16, 1_626_000_000.0, -0.1
EGO_V, CAR_V = 5.0, np.array([0.0, 6.0])
INFRA = Transform3D.from_pose2d(30.0, 15.0, -2.0, z=6.0)          # roadside LiDAR -> world
MOVING = ("Car", "000001", 4.5, 1.9, 1.5, math.pi / 2)             # type, track, l, w, h, yaw (world)
PARKED = ("Car", "000002", 4.2, 1.8, 1.5, 0.3)
N_CAR = 9 * 5 * 3                                                   # points per car


# --------------------------------------------------------------------------- the scene
def ego_pose(t: float) -> Transform3D:
    return Transform3D.from_pose2d(EGO_V * (t - T0), 0.0, 0.0, z=1.8)


def actors(t: float) -> list:
    """(spec, world centre (3,)) of both cars at time t."""
    moving = np.array([40.0, -20.0 + CAR_V[1] * (t - T0), 0.75])
    return [(MOVING, moving), (PARKED, np.array([20.0, 25.0, 0.75]))]


def car_points(spec, centre) -> np.ndarray:
    """(135, 3) world points filling a box (9 along, 5 across, 3 heights 0.3 / 0.8 / 1.3 m)."""
    _, _, ln, wd, _, yaw = spec
    lon, lat, z = np.meshgrid(np.linspace(-ln / 2 + 0.1, ln / 2 - 0.1, 9),
                              np.linspace(-wd / 2 + 0.1, wd / 2 - 0.1, 5), [0.3, 0.8, 1.3], indexing="ij")
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = centre[0] + c * lon - s * lat, centre[1] + s * lon + c * lat
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def ground_points() -> np.ndarray:
    x, y = np.meshgrid(np.arange(0.0, 61.0, 4.0), np.arange(-30.0, 31.0, 4.0), indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def infra_cloud(t: float) -> np.ndarray:
    """(N, 4) roadside sweep: moving car rows [0, 135), parked car [135, 270), then ground."""
    world = np.concatenate([car_points(s, c) for s, c in actors(t)] + [ground_points()])
    return np.column_stack([INFRA.inverse().apply(world), np.full(len(world), 50.0)]).astype(np.float32)


def boxes_in(frame_to_world: Transform3D, t: float) -> list:
    to_frame = frame_to_world.inverse()
    return [Box3D(typ, tid, *to_frame.apply(c[None])[0], ln, wd, h, yaw - frame_to_world.yaw)
            for (typ, tid, ln, wd, h, yaw), c in actors(t)]


def write_scene(root) -> None:
    w = SPDWriter(root)
    K, cam = np.array([[30.0, 0, 30], [0, 30.0, 20], [0, 0, 1]]), Transform3D.identity()
    img = (np.arange(40 * 60 * 3).reshape(40, 60, 3) % 251).astype(np.uint8)
    for k in range(N_FRAMES):
        vf, inf, tv = f"{k:06d}", f"{100 + k:06d}", T0 + 0.5 * k
        ti, pose = tv + DT_INF, ego_pose(tv)
        veh_pts = np.column_stack([pose.inverse().apply(ground_points()),
                                   np.full(256, 30.0)]).astype(np.float32)
        w.add_vehicle_frame(vf, "0000", points=veh_pts, image=img, K=K, lidar_to_camera=cam,
                            lidar_to_novatel=Transform3D.identity(), novatel_to_world=pose, labels=[],
                            image_timestamp_us=round(tv * 1e6), pointcloud_timestamp_us=round(tv * 1e6),
                            intersection="none", pcd_data="binary")
        w.add_infra_frame(inf, "0000", points=infra_cloud(ti), image=img[::-1].copy(), K=K,
                          virtuallidar_to_camera=cam, virtuallidar_to_world=INFRA, labels=boxes_in(INFRA, ti),
                          image_timestamp_us=round(ti * 1e6), pointcloud_timestamp_us=round(ti * 1e6),
                          intersection="none", pcd_data="binary")
        w.add_pair(vf, inf, "0000", offset=(0.3, -0.2))
        w.add_cooperative_labels(vf, boxes_in(pose, tv))
    w.set_split({"train": [], "val": ["0000"]})
    w.finalize()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults") / "spd"
    write_scene(root)
    return root


@pytest.fixture(scope="module")
def ds(scene):
    return SPDDataset(scene, split="val", grid=CFG.grid, img_size=CFG.img_size, tau_c=CFG.tau_c,
                      verbose=False)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return V2XWAM(CFG).eval()


def faulted(ds, kind, magnitude=0.0, seed=0):
    return FaultyDataset.from_dataset(ds, Fault(kind, magnitude, seed))


def assert_only_infra_changed(clean: dict, sample: dict, changed: tuple) -> None:
    """Every key outside ``changed`` is identical to the clean sample."""
    for key, value in clean.items():
        if key != "meta" and key not in changed:
            assert torch.equal(value, sample[key]), key


# --------------------------------------------------------------------------- the fault description
def test_fault_names_and_validation():
    assert Fault("delay", 0.3).name == "delay 0.3 s" and Fault("corrupt", 0.05).name == "corrupt 5% of cells"
    with pytest.raises(ValueError, match="'lag'"):
        Fault("lag", 0.1)
    with pytest.raises(ValueError, match="fraction"):
        Fault("corrupt", 1.5)
    kinds = [f.kind for f in default_faults()]
    assert kinds.count("delay") == 4 and kinds.count("calib_m") == 3 and kinds.count("corrupt") == 3


def test_without_a_fault_the_builder_is_reproduced_exactly(ds):
    assert len(ds) == 3
    for kind in ("none", "delay", "calib_m"):   # magnitude 0: no change
        f = faulted(ds, kind)
        for i in range(len(ds)):
            assert_only_infra_changed(ds[i], f[i], changed=())
    assert faulted(ds, "none").cache_dir is None


# --------------------------------------------------------------------------- delay
def test_delay_moves_points_inside_the_moving_box_by_minus_v_d(ds):
    d, spec = 0.3, ds.specs[1]
    f = faulted(ds, "delay", d)
    v_inf = INFRA.R[:2, :2].T @ CAR_V                                   # world velocity in the roadside frame
    for frame in spec.infra_history:
        before, after = ds.layout.points("infrastructure", frame), f.infra_points(spec, frame)
        assert np.allclose(after[:N_CAR, :2], before[:N_CAR, :2] - v_inf * d, atol=1e-4)
        assert np.array_equal(after[N_CAR:], before[N_CAR:])            # parked car and ground stay
        assert np.array_equal(after[:, 2:], before[:, 2:])
    # a ground point lies under the moving car: it is not moved
    box = f.actor_motion(spec.infra)[0][0]
    ground = before[2 * N_CAR:]
    under = points_in_boxes_2d(ground[:, 0], ground[:, 1], box[None, 0], box[None, 1], box[None, 3],
                               box[None, 4], box[None, 6])[:, 0]
    assert under.any()


def test_delay_lowers_dt_by_d_and_kappa_by_eq_temporal_confidence(ds):
    d, clean = 0.5, ds[0]
    delayed, hidden = faulted(ds, "delay", d)[0], faulted(ds, "delay_hidden", d)[0]
    g0, g = clean["pair_geometry"].double(), delayed["pair_geometry"].double()
    assert g0[4] == pytest.approx(DT_INF, abs=1e-6)
    assert g[4] == pytest.approx(DT_INF - d, abs=1e-6)
    assert g[5] == pytest.approx(math.exp(-abs(DT_INF - d) / CFG.tau_c), abs=1e-6)
    assert g[5] < g0[5] and torch.equal(g[:4], g0[:4])
    assert not torch.equal(delayed["bev_inf"], clean["bev_inf"])
    assert_only_infra_changed(clean, delayed, changed=("bev_inf", "pair_geometry"))
    # the hidden delay: the same stale content, the clean timestamps
    assert torch.equal(hidden["bev_inf"], delayed["bev_inf"])
    assert torch.equal(hidden["pair_geometry"], clean["pair_geometry"])


# --------------------------------------------------------------------------- calibration
def test_translation_error_shifts_every_roadside_point_by_m_metres(ds):
    m, spec = 2.0, ds.specs[0]
    f, clean = faulted(ds, "calib_m", m, seed=3), ds[0]
    pts = ds.layout.points("infrastructure", spec.infra)[:, :3].astype(np.float64)
    true = ds.layout.infra_to_vehicle(spec.infra, spec.frame, spec.offset)
    shift = f.believed_infra_to_ego(spec, spec.infra).apply(pts) - true.apply(pts)   # (N, 3)
    assert np.allclose(shift, shift[0], atol=1e-9)
    assert np.linalg.norm(shift[0]) == pytest.approx(m) and shift[0, 2] == pytest.approx(0.0, abs=1e-12)
    g0, g = clean["pair_geometry"].double(), f[0]["pair_geometry"].double()
    assert (torch.allclose(g[:2] - g0[:2], torch.tensor(shift[0, :2]), atol=1e-4)
            and torch.equal(g[2:], g0[2:]))
    assert_only_infra_changed(clean, f[0], changed=("bev_inf", "pair_geometry"))
    other = faulted(ds, "calib_m", m, seed=3).believed_infra_to_ego(spec, spec.infra)
    assert np.allclose(other.t, f.believed_infra_to_ego(spec, spec.infra).t)         # seeded: reproducible


def test_rotation_error_turns_roadside_points_about_the_roadside_lidar(ds):
    deg, spec = 5.0, ds.specs[2]
    f, clean = faulted(ds, "calib_deg", deg), ds[2]
    pts = ds.layout.points("infrastructure", spec.infra)[:, :3].astype(np.float64)
    true = ds.layout.infra_to_vehicle(spec.infra, spec.frame, spec.offset)
    a = true.apply(pts)[:, :2] - true.t[:2]                             # relative to the roadside LiDAR
    b = f.believed_infra_to_ego(spec, spec.infra).apply(pts)[:, :2] - true.t[:2]
    assert np.allclose(np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1))
    turn = np.angle(np.exp(1j * (np.arctan2(b[:, 1], b[:, 0]) - np.arctan2(a[:, 1], a[:, 0]))))
    assert np.allclose(np.abs(turn), math.radians(deg)) and np.allclose(turn, turn[0])
    g0, g = clean["pair_geometry"].double(), f[2]["pair_geometry"].double()
    dpsi = math.atan2(g[2], g[3]) - math.atan2(g0[2], g0[3])
    assert dpsi == pytest.approx(turn[0], abs=1e-5) and torch.allclose(g[:2], g0[:2], atol=1e-5)


# --------------------------------------------------------------------------- lost points
def test_half_the_current_sweep_is_lost_and_the_history_is_intact(ds):
    spec, f, clean = ds.specs[1], faulted(ds, "points_half", 0.5), ds[1]
    full, thin = ds.layout.points("infrastructure", spec.infra), f.infra_points(spec, spec.infra)
    assert len(thin) == len(full) - len(full) // 2
    rows = {tuple(r) for r in full.tolist()}
    assert (all(tuple(r) in rows for r in thin.tolist())
            and len({tuple(r) for r in thin.tolist()}) == len(thin))
    for frame in spec.infra_history[:-1]:
        assert np.array_equal(f.infra_points(spec, frame), ds.layout.points("infrastructure", frame))
    s = f[1]
    assert torch.equal(s["bev_inf"][:-1], clean["bev_inf"][:-1])
    assert not torch.equal(s["bev_inf"][-1], clean["bev_inf"][-1])
    assert_only_infra_changed(clean, s, changed=("bev_inf",))


# --------------------------------------------------------------------------- message faults
def test_corrupt_codes_replaces_exactly_the_stated_fraction():
    q = torch.randint(-127, 128, (3, 4, 16, 16), generator=torch.Generator().manual_seed(1)).to(torch.int8)
    out = corrupt_codes(q, 0.2, torch.Generator().manual_seed(0))
    changed = (out != q).flatten(1).sum(1)
    assert changed.tolist() == [round(0.2 * 1024)] * 3
    assert out.dtype == torch.int8 and int(out.min()) >= -127 and int(out.max()) <= 127
    assert torch.equal(corrupt_codes(q, 0.0, torch.Generator()), q)


def test_corrupted_message_reaches_the_model_and_the_hook_is_removed(ds, model):
    batch = collate([ds[i] for i in range(len(ds))])
    with torch.no_grad():
        clean = model(batch)
        with channel_fault(model, CodeCorruption(0.05, seed=0)):
            bad = model(batch)
        again = model(batch)
    cells = CFG.msg_channels * CFG.msg_height * CFG.msg_width
    assert (bad["message_q"] != clean["message_q"]).flatten(1).sum(1).tolist() == [round(0.05 * cells)] * 3
    assert torch.equal(bad["message_scales"], clean["message_scales"])
    assert torch.isfinite(bad["traj"]).all() and torch.isfinite(bad["occ"]).all()
    assert not torch.equal(bad["occ"], clean["occ"])
    assert torch.equal(again["message_q"], clean["message_q"]) and torch.equal(again["occ"], clean["occ"])


def test_drop_gives_the_ego_only_output(ds, model):
    clean = collate([ds[i] for i in range(len(ds))])
    dropped = collate([faulted(ds, "drop")[i] for i in range(len(ds))])
    assert not dropped["infra_valid"].any() and dropped["bev_inf"].abs().sum() == 0
    assert dropped["pair_geometry"].abs().sum() == 0
    invalid = {**clean, "infra_valid": torch.zeros_like(clean["infra_valid"])}
    with torch.no_grad():
        a, b = model(dropped), model(invalid)
    for key in ("traj", "occ", "flow"):
        assert torch.allclose(a[key], b[key], atol=1e-6), key


# --------------------------------------------------------------------------- the whole evaluation
def _tiny_checkpoint(path):
    torch.manual_seed(0)
    state = V2XWAM(CFG).state_dict()
    torch.save({"model": state, "ema": {"shadow": state},
                "configs": {"model": CFG.to_dict(), "train": TrainConfig().to_dict(),
                            "augment": AugmentConfig().to_dict(), "loss": LossWeights().to_dict()}}, path)
    return path


@pytest.mark.slow  # runs the fault suite
def test_fault_evaluation_runs_end_to_end_without_nan(scene, tmp_path, capsys):
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "faults"
    assert main(["evaluate", "--ckpt", str(ckpt), "--data", str(scene), "--faults", "--out", str(out)]) == 0
    assert "fault_curves.png" in capsys.readouterr().out
    res = json.loads((out / "faults_tables.json").read_text())
    rows = res["rows"]
    assert [r["name"] for r in rows[:2]] == ["clean", "ego-only (message dropped)"]
    assert len(rows) == 2 + len(default_faults()) - 1 and res["summary"]["nonfinite"] == []
    for r in rows:
        assert r["finite"] and r["samples"] == 3 and r["nonfinite"] == 0
        assert all(v is not None and math.isfinite(v) for k, v in r["metrics"].items() if k != "bytes_per_s")
        assert r["delta_ego"]["l2_avg"] == pytest.approx(r["metrics"]["l2_avg"]
                                                         - rows[1]["metrics"]["l2_avg"])
        assert r["delta_clean"]["iou_avg"] == pytest.approx(r["metrics"]["iou_avg"]
                                                            - rows[0]["metrics"]["iou_avg"])
    by_name = {r["name"]: r for r in rows}
    assert by_name["delay 1 s"]["kappa"] == pytest.approx(math.exp(-1.1 / CFG.tau_c), abs=1e-5)
    assert by_name["delay_hidden 1 s"]["kappa"] == pytest.approx(math.exp(-0.1 / CFG.tau_c), abs=1e-5)
    assert rows[1]["with_message"] == 0 and by_name["delay 0.5 s"]["unmatched_tracks"] == 0
    assert "ego-only" in (out / "faults_tables.md").read_text()
    assert (out / "fault_curves.png").stat().st_size > 10_000


def _row(kind: str, magnitude: float, l2: float, iou: float) -> dict:
    return {"fault": Fault(kind, magnitude).to_dict(), "metrics": {"l2_avg": l2, "iou_avg": iou}}


def test_fault_curves_are_computed_here_and_drawn_without_pyplot(tmp_path):
    rows = [_row("none", 0.0, 1.0, 20.0), _row("drop", 0.0, 1.5, 10.0), _row("delay", 0.5, 1.2, 15.0),
            _row("delay", 0.1, 1.1, 18.0), _row("calib_m", 1.0, 1.3, 12.0)]
    result = {"rows": rows, "ego_only": rows[1], "samples": 3}
    curves = fault_curves(result)
    # the clean run at magnitude 0, then the kind's rows by magnitude; a kind without rows is the clean run
    assert curves["series"]["l2_avg"]["delay"] == ([0.0, 0.1, 0.5], [1.0, 1.1, 1.2])
    assert curves["series"]["iou_avg"]["calib_m"] == ([0.0, 1.0], [20.0, 12.0])
    assert curves["series"]["l2_avg"]["calib_deg"] == ([0.0], [1.0])
    assert curves["ego"] == {"l2_avg": 1.5, "iou_avg": 10.0} and curves["samples"] == 3
    backend, open_figures = matplotlib.get_backend(), plt.get_fignums()
    fig = plot_fault_curves(result)
    assert isinstance(fig, Figure) and len(fig.axes) == 6
    assert plt.get_fignums() == open_figures and matplotlib.get_backend() == backend  # no pyplot state
    delay_l2 = fig.axes[0].get_lines()[0].get_xydata()
    assert delay_l2.tolist() == [[0.0, 1.0], [0.1, 1.1], [0.5, 1.2]]
    plot_fault_curves(result, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 10_000
