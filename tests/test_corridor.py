"""Space-time corridor: lane tangent, binning, band slope = speed, outside cells ignored, sample functions."""
import math
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from utils import random_batch  # noqa: E402

from v2xwam_lite import corridor, viz, widgets  # noqa: E402
from v2xwam_lite.config import GridConfig, ModelConfig  # noqa: E402
from v2xwam_lite.data.raster import rasterize_boxes  # noqa: E402
from v2xwam_lite.data.spd_read import Box3D, Lane, MapData  # noqa: E402
from v2xwam_lite.geometry import BEVGrid, Transform3D  # noqa: E402

GRID = BEVGrid()  # the paper grid: 1.171875 x 0.78125 m cells
DT = 0.5


def straight_lane(point, angle, half=120.0, n=25):
    """(n, 2) centreline through ``point`` with direction ``angle`` (rad), in order of travel."""
    t = np.array([math.cos(angle), math.sin(angle)])
    return np.asarray(point, float) + np.linspace(-half, half, n)[:, None] * t


def moving_box_occupancy(point, angle, s0, speed, steps=10, grid=GRID, lateral=0.0):
    """(T, X, Y) occupancy of a 4.5 x 1.8 m car driving along a lane at ``speed`` m/s from s0."""
    t, n = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
    occ = []
    for k in range(1, steps + 1):
        c = np.asarray(point, float) + (s0 + speed * k * DT) * t + lateral * n
        occ.append(rasterize_boxes(np.array([[c[0], c[1], 4.5, 1.8, angle]]), grid))
    return np.stack(occ)


# --------------------------------------------------------------------------- geometry
def test_nearest_on_polyline_projects_onto_the_right_segment():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    q, t, d = corridor.nearest_on_polyline(line, (13.0, 4.0))
    assert np.allclose(q, [10.0, 4.0]) and np.allclose(t, [0.0, 1.0]) and d == pytest.approx(3.0)
    q, t, d = corridor.nearest_on_polyline(line, (-2.0, 0.0))  # beyond the first vertex: clipped to it
    assert np.allclose(q, [0.0, 0.0]) and np.allclose(t, [1.0, 0.0]) and d == pytest.approx(2.0)
    with pytest.raises(ValueError, match="two distinct points"):
        corridor.nearest_on_polyline(np.zeros((3, 2)), (0.0, 0.0))


def test_lane_corridor_takes_the_nearest_lane_and_its_direction():
    east = np.array([[-50.0, 0.0], [50.0, 0.0]])
    west = np.array([[50.0, 5.0], [-50.0, 5.0]])  # travelled towards -x
    cor = corridor.lane_corridor([east, west], anchor_xy=(3.0, 4.0), lane_ids=["east", "west"])
    assert cor.lane == 1 and cor.lane_id == "west" and cor.distance == pytest.approx(1.0)
    assert np.allclose(cor.origin, [3.0, 5.0]) and np.allclose(cor.tangent, [-1.0, 0.0])
    assert np.allclose(cor.normal, [0.0, -1.0])  # left of travelling -x is -y
    assert cor.width == 6.0 and cor.half_length == 40.0
    with pytest.raises(ValueError, match="no lane"):
        corridor.lane_corridor([], (0.0, 0.0))


def test_bins_cover_the_corridor_area_and_every_bin():
    for angle in (0.0, 0.4, math.pi / 2, -2.2):
        cor = corridor.lane_corridor([straight_lane((10.0, 2.0), angle)], (10.0, 2.0))
        bins = corridor.corridor_bins(cor, GRID)
        counts = corridor.bin_cell_counts(bins, cor.n_bins())
        area = cor.width * 2 * cor.half_length / (GRID.dx * GRID.dy)  # expected number of cell centres
        assert cor.n_bins() == 40 and (counts > 0).all()
        boundary_row = 2 * cor.half_length / min(GRID.dx, GRID.dy)  # one lattice row along the long sides
        assert abs((bins >= 0).sum() - area) <= boundary_row
        cx, cy = GRID.cell_centers_np()
        s, l = cor.coordinates(cx, cy)
        inside = bins >= 0
        assert (np.abs(l[inside]) <= 3.0).all() and np.allclose(np.floor((s[inside] + 40) / 2), bins[inside])


def test_spacetime_is_the_max_over_each_bin():
    bins = np.array([[0, 0, -1], [1, 2, 2], [-1, 1, 0]])
    occ = np.arange(2 * 9, dtype=float).reshape(2, 3, 3) / 20
    img = corridor.spacetime(occ, bins, steps=(2, 1), n_bins=4, fill=-1.0)
    for row, step in enumerate((2, 1)):
        for b in range(3):
            assert img[row, b] == occ[step - 1][bins == b].max()
    assert (img[:, 3] == -1.0).all()  # a bin without cells takes the fill value
    with pytest.raises(ValueError, match="1-based"):
        corridor.spacetime(occ, bins, steps=(3,))


# --------------------------------------------------------------------------- the band of a moving car
@pytest.mark.parametrize("angle,point,speed", [(0.0, (0.0, 0.0), 8.0), (math.radians(30), (5.0, -3.0), 10.0),
                                               (math.radians(-57), (12.0, 4.0), 6.0),
                                               (math.radians(135), (20.0, 10.0), 9.0)])
def test_band_slope_equals_speed(angle, point, speed):
    lane = straight_lane(point, angle)
    cor = corridor.lane_corridor([lane], anchor_xy=(0.0, 0.0))
    s_anchor, _ = cor.coordinates(*point)  # the car's s is measured from the corridor origin
    occ = moving_box_occupancy(point, angle, s0=-15.0 - float(s_anchor), speed=speed)
    view = corridor.corridor_slice(cor, GRID, occ, occ)
    assert view.steps == (1, 2, 3, 4, 5, 6) and view.pred.shape == (6, 40)
    assert np.array_equal(view.pred > 0.5, view.gt)  # a binary map and its outline agree
    centre = corridor.band_centres(view.pred, cor.bin_centres())
    slope = np.polyfit(view.times, centre, 1)[0]
    assert slope == pytest.approx(speed, rel=0.10)
    expected = -15.0 + speed * view.times  # where the car's centre is along the corridor
    assert np.abs(centre - expected).max() < 1.5


def test_a_car_against_the_lane_direction_has_negative_slope():
    lane = straight_lane((0.0, 0.0), math.radians(20))
    cor = corridor.lane_corridor([lane], (0.0, 0.0))
    occ = moving_box_occupancy((0.0, 0.0), math.radians(20), s0=20.0, speed=-7.0)
    view = corridor.corridor_slice(cor, GRID, occ)
    slope = np.polyfit(view.times, corridor.band_centres(view.pred, cor.bin_centres()), 1)[0]
    assert slope == pytest.approx(-7.0, rel=0.10)


def test_cells_outside_the_corridor_never_contribute():
    cor = corridor.lane_corridor([straight_lane((0.0, 0.0), 0.7)], (0.0, 0.0))
    bins = corridor.corridor_bins(cor, GRID)
    rng = np.random.default_rng(0)
    occ = rng.random((10, GRID.nx, GRID.ny))
    other = occ.copy()
    other[:, bins < 0] = rng.random((10, int((bins < 0).sum())))
    assert np.array_equal(corridor.spacetime(occ, bins, range(1, 7), 40),
                          corridor.spacetime(other, bins, range(1, 7), 40))
    # a car on a parallel lane 9 m to the side leaves the slice empty
    side = moving_box_occupancy((0.0, 0.0), 0.7, s0=-10.0, speed=8.0, lateral=9.0)
    assert side.sum() > 0 and corridor.corridor_slice(cor, GRID, side).pred.max() == 0.0


def test_bins_outside_the_grid_hold_no_cells():
    # runs off the y = 50 edge
    cor = corridor.lane_corridor([straight_lane((0.0, 40.0), math.pi / 2)], (0.0, 40.0))
    view = corridor.corridor_slice(cor, GRID, np.ones((10, GRID.nx, GRID.ny)))
    centres = cor.bin_centres()
    assert (view.cells[centres > 11.0] == 0).all() and (view.cells[centres < 8.0] > 0).all()
    assert (view.pred[:, view.cells == 0] == 0.0).all() and (view.pred[:, view.cells > 0] == 1.0).all()


# --------------------------------------------------------------------------- IoU and the verdict
def test_iou_counts_in_a_region():
    occ = np.zeros((2, 4, 4))
    gt = np.zeros((2, 4, 4), bool)
    occ[0, 0, :2] = 0.30  # at the threshold counts as occupied
    gt[0, 0, 1:3] = True
    mask = np.ones((4, 4), bool)
    inter, union = corridor.iou_counts(occ, gt, mask)
    assert inter.tolist() == [1.0, 0.0] and union.tolist() == [3.0, 0.0]
    mask[0, 0] = False
    assert corridor.iou_counts(occ, gt, mask)[1].tolist() == [2.0, 0.0]
    assert corridor.iou_counts(occ, gt, mask, valid=[False, True])[1].tolist() == [0.0, 0.0]
    assert corridor.pooled_iou([1, 1], [2, 2]) == 50.0 and math.isnan(corridor.pooled_iou([0], [0]))


def test_describe_effect_states_the_direction_of_the_numbers():
    assert "raises it by 2.00" in corridor.describe_effect("corridor", 12.0, 10.0)
    assert "lowers it by 1.50" in corridor.describe_effect("corridor", 8.5, 10.0)
    assert "unchanged" in corridor.describe_effect("grid", 10.01, 10.0)
    assert "undefined" in corridor.describe_effect("grid", float("nan"), 10.0)


def test_horizon_steps():
    assert corridor.horizon_steps(0.5) == (1, 2, 3, 4, 5, 6)
    assert corridor.horizon_steps(1.0) == (1, 2, 3)


# --------------------------------------------------------------------------- a dataset sample (duck-typed)
class FakeLayout:
    """Ego LiDAR at world (100, 50) heading +y; one lane along world +y through x = 100, one along -x."""

    def __init__(self, labels):
        self.pose = Transform3D.from_pose2d(100.0, 50.0, math.pi / 2, z=2.0)
        north = np.column_stack([np.full(5, 100.0), np.linspace(0.0, 200.0, 5)])
        west = np.column_stack([np.linspace(150.0, 50.0, 5), np.full(5, 70.0)])
        lane = lambda i, c, j: Lane(i, c, c, c, "CITY_DRIVING", "NO_TURN", j, [], [])  # noqa: E731
        self.map_data = MapData([lane("north", north, False), lane("west", west, False),
                                 lane("junction_x", west[:2], True)], [], [])
        self._labels = labels  # None: no label file

    def vehicle_lidar_to_world(self, frame):
        return self.pose

    def map(self, name):
        return self.map_data

    def labels(self, kind, frame):
        if self._labels is None:
            raise FileNotFoundError(f"cooperative/label/{frame}.json does not exist")
        return self._labels


def fake_dataset(labels=()):
    spec = SimpleNamespace(frame="000000", sequence="0000", map_name="m")
    return SimpleNamespace(specs=[spec], layout=FakeLayout(None if labels is None else list(labels)),
                           to_ego=lambda spec, frame: Transform3D.identity())


def box(x, y, veh, inf, kind="Car"):
    return Box3D(kind, "1", x, y, 0.0, 4.5, 1.8, 1.5, 0.0, extra={"veh_track_id": veh, "inf_track_id": inf})


def test_sample_lanes_are_in_the_ego_frame():
    ds = fake_dataset()
    lanes = corridor.sample_lanes(ds, 0)
    assert list(lanes) == ["north", "west", "junction_x"]
    assert np.allclose(lanes["north"][:, 1], 0.0, atol=1e-9)  # along the ego's own x axis
    assert np.all(np.diff(lanes["north"][:, 0]) > 0)          # travelled forward
    assert np.allclose(lanes["west"][:, 0], 20.0)             # 20 m ahead, crossing from right to left
    assert "junction_x" not in corridor.sample_lanes(ds, 0, include_intersection=False)
    cor = corridor.sample_corridor(ds, 0)
    assert (cor.lane_id == "north" and np.allclose(cor.origin, 0.0, atol=1e-9)
            and np.allclose(cor.tangent, [1, 0]))
    cross = corridor.sample_corridor(ds, 0, lane_id="west")
    assert np.allclose(cross.origin, [20.0, 0.0]) and np.allclose(cross.tangent, [0.0, 1.0])
    with pytest.raises(ValueError, match="lane 'east' is not in map"):
        corridor.sample_corridor(ds, 0, lane_id="east")


def test_rsu_only_boxes_and_the_selection_rule():
    labels = [box(20.0, 10.0, "-1", "7"),            # only the RSU: kept
              box(20.0, -12.0, "-1", "8"),           # only the RSU: kept
              box(40.0, 0.0, "3", "9"),              # both agents: dropped
              box(0.2, 0.0, "-1", "5"),              # the ego itself, seen by the RSU: dropped
              box(20.0, 5.0, "-1", "6", "TrafficCone")]  # not a dynamic class: dropped
    ds = fake_dataset(labels)
    rsu = corridor.rsu_only_boxes(ds, 0)
    assert np.allclose(rsu[:, :2], [[20.0, 10.0], [20.0, -12.0]])
    counts = corridor.rsu_only_lane_counts(ds, 0, GRID)
    assert {k: n for k, (n, _) in counts.items()} == {"north": 0, "west": 2}
    assert corridor.rsu_corridor_choices(ds, GRID) == [(0, "west", 2)]
    assert corridor.select_rsu_corridors(ds, k=2, grid=GRID) == [(0, "west", 2)]
    alone = fake_dataset(labels[2:])  # nobody only the RSU sees: a tie at 0, the lane through the ego wins
    assert corridor.rsu_corridor_choices(alone, GRID) == [(0, "north", 0)]
    assert corridor.select_rsu_corridors(alone) == []
    assert corridor.rsu_only_boxes(fake_dataset(None), 0).shape == (0, 5)  # no label file: no known actor


# --------------------------------------------------------------------------- the controlled comparison
class RandomSamples:
    """A dataset of random single samples of the batch contract (tiny grid)."""

    def __init__(self, cfg, n, infra_valid=True):
        batch = random_batch(cfg, n, torch.Generator().manual_seed(1))
        batch["infra_valid"][:] = infra_valid
        self.items = [{k: v[i] for k, v in batch.items() if isinstance(v, torch.Tensor)} for i in range(n)]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


@pytest.mark.parametrize("infra_valid", [True, False])
def test_muted_runs_share_the_preliminary_plan(infra_valid):
    from v2xwam_lite.model.wam import V2XWAM

    cfg = ModelConfig.tiny()
    torch.manual_seed(0)
    model = V2XWAM(cfg).eval()
    runs = corridor.muted_message_outputs(model, RandomSamples(cfg, 3, infra_valid), batch_size=2)
    assert runs["occ_full"].shape == (3, cfg.horizon, cfg.grid.nx, cfg.grid.ny)
    assert runs["steps"] == (1, 2, 3, 4, 5, 6)
    assert np.array_equal(runs["traj_prelim_full"], runs["traj_prelim_muted"])
    if infra_valid:
        assert np.abs(runs["occ_full"] - runs["occ_muted"]).max() > 0  # the message reaches the world branch
    else:  # no message arrived: muting it changes nothing
        assert np.array_equal(runs["occ_full"], runs["occ_muted"])
    masks = np.ones((3, cfg.grid.nx, cfg.grid.ny), bool)
    table = corridor.muted_comparison(runs, masks)
    assert table["corridor"] == pytest.approx(table["grid"], nan_ok=True)  # a corridor that covers the grid


# --------------------------------------------------------------------------- figures and widgets, headless
def test_corridor_figure_and_explorer_run_headless():
    ds = fake_dataset([box(20.0, 10.0, "-1", "7")])
    occ = moving_box_occupancy((20.0, 0.0), math.pi / 2, s0=-10.0, speed=5.0)
    runs = {"indices": np.array([0]), "steps": (1, 2, 3, 4, 5, 6), "occ_full": occ[None],
            "occ_muted": 0.5 * occ[None], "gt": occ[None] > 0.5, "world_valid": np.ones((1, 10), bool)}
    cor = corridor.sample_corridor(ds, 0, "west")
    fig, info = widgets.corridor_figure(cor, corridor.sample_lanes(ds, 0), GRID, occ, 0.5 * occ, occ > 0.5,
                                        rsu_boxes=corridor.rsu_only_boxes(ds, 0))
    assert isinstance(fig, Figure) and info["rsu_in_corridor"] == 1
    assert info["iou_full"] == pytest.approx(100.0) and info["iou_muted"] == pytest.approx(100.0)
    box_ = widgets.corridor_explorer(ds, runs, GRID, lane_id="west")
    assert "lane west" in box_.readout.value and "actors in the corridor now: 1" in box_.readout.value
    box_.controls["lane"].value = "north"
    assert "lane north" in box_.readout.value and "now: 0" in box_.readout.value


def test_outline_segments_of_a_block():
    segs = viz.outline_segments(np.array([[True, True], [False, True]]), np.arange(3.0), np.arange(3.0))
    assert len(segs) == 8  # an L of three unit squares has a perimeter of 8 unit edges


def test_ablation_explorer_headless():
    T, X = 4, 8
    grid = BEVGrid(GridConfig(nx=X, ny=X))
    occ = torch.zeros(T, X, X)
    occ[:, 2, 3] = 1.0
    sample = {"occ": occ, "traj": torch.ones(T, 2), "drivable": torch.ones(1, X, X)}
    outputs = {"default": {"occ": occ, "traj": torch.ones(T, 2), "traj_prelim": torch.ones(T, 2)},
               "w/o x": {"occ": 0.2 * occ, "traj": 2 * torch.ones(T, 2), "traj_prelim": torch.ones(T, 2)}}
    fig, info = widgets.ablation_figure(outputs, "w/o x", sample, grid, step=2)
    assert info["max_abs_occ_diff"] == pytest.approx(0.8) and info["iou_variant"] == 0.0
    assert info["iou_reference"] == 100.0 and info["traj_shift_m"] == pytest.approx(math.sqrt(2))
    box_ = widgets.ablation_explorer(outputs, sample, grid, step=2)
    assert "max |occupancy change| 0.800" in box_.readout.value
