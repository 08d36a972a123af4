"""Widgets run headless and redraw on control changes; widgets.py builds controls and never plots."""
import ast
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import v2xwam_lite  # noqa: E402
from v2xwam_lite import widgets  # noqa: E402
from v2xwam_lite.config import GridConfig  # noqa: E402
from v2xwam_lite.geometry import BEVGrid  # noqa: E402
from v2xwam_lite.model.comm import packed_message_nbytes  # noqa: E402

GRID = BEVGrid(GridConfig(nx=16, ny=16))
PACKAGE = Path(v2xwam_lite.__file__).parent


def _type_checking_block(node) -> bool:
    return isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def _runtime_imports(tree: ast.Module) -> list[str]:
    """Modules imported by a source tree, outside ``if TYPE_CHECKING:`` blocks."""
    skip = {id(n) for block in ast.walk(tree) if _type_checking_block(block) for n in ast.walk(block)}
    names = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.append(node.module)
    return names


def test_widgets_never_import_matplotlib_and_no_library_module_sets_its_backend():
    tree = ast.parse((PACKAGE / "widgets.py").read_text())
    assert not [m for m in _runtime_imports(tree) if m.split(".")[0] == "matplotlib"]
    for path in sorted(PACKAGE.rglob("*.py")):
        calls = [n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Call)
                 and isinstance(n.func, ast.Attribute) and n.func.attr == "use"
                 and isinstance(n.func.value, ast.Name) and n.func.value.id == "matplotlib"]
        assert not calls, f"{path.relative_to(PACKAGE)} calls matplotlib.use"


def test_quantization_explorer_redraws_when_the_bit_width_changes():
    msg = torch.randn(3, 8, 8, generator=torch.Generator().manual_seed(0))
    w = widgets.quantization_explorer(msg, GRID)
    first_text, first_fig = w.readout.value, w.figure
    assert isinstance(first_fig, Figure) and "8 bit, 3 channels: 204 B per message" in first_text
    w.controls["bits"].value = 4
    assert w.readout.value != first_text and "4 bit" in w.readout.value and w.figure is not first_fig
    w.controls["channels"].value = 1
    assert f"{packed_message_nbytes(1, 8, 8, 4):,} B per message" in w.readout.value


def test_reliability_explorer_reports_kappa():
    w = widgets.reliability_explorer(np.full((4, 4), 0.5), GRID, dt=0.0, tau_c=0.5, infra_xy=(10.0, 5.0))
    assert "kappa = 1.000" in w.readout.value
    w.controls["dt"].value = 0.5
    assert f"kappa = {math.exp(-1.0):.3f}" in w.readout.value
    assert f"mean R = {0.5 * math.exp(-1.0):.3f}" in w.readout.value
    w.controls["tau_c"].value = 1.0
    assert f"kappa = {math.exp(-0.5):.3f}" in w.readout.value


def test_correlation_explorer_selects_the_displacement():
    r = 1
    corr = torch.stack([torch.full((4, 4), float(k) / 10) for k in range(9)])  # slice k holds k / 10
    w = widgets.correlation_explorer(corr, r, GRID)
    assert "mean K = 0.400" in w.readout.value  # delta (0, 0) is the centre, k = 4
    w.controls["di"].value = 1
    w.controls["dj"].value = -1
    assert "mean K = 0.600" in w.readout.value  # (di, dj) = (1, -1) is k = 6


def test_mode_explorer_splits_candidate_into_prior_and_residual():
    T = 4
    cv = torch.stack([torch.arange(1, T + 1.0), torch.zeros(T)], -1)  # (T, 2)
    modes = torch.stack([1.2 * cv, cv + torch.tensor([0.0, 3.0])])  # (2, T, 2)
    w = widgets.mode_explorer(modes, cv, torch.tensor([1.2, 1.0]), selected=0)
    assert "final residual 0.00 m" in w.readout.value
    w.controls["k"].value = 1
    assert "rho = 1.000, final residual 3.00 m" in w.readout.value


def test_button_mode_redraws_only_on_click():
    import ipywidgets as W

    calls = []

    def draw(a):
        calls.append(a)
        return Figure(), f"a = {a}"

    slider = W.IntSlider(value=1, min=0, max=5)
    box = widgets._live({"a": slider}, draw, button=True)
    assert box.readout.value == "a = 1" and calls == [1]  # built once, headless
    slider.value = 3
    assert box.readout.value == "a = 1"  # no redraw on value change
    box.children[0].children[-1].click()
    assert box.readout.value == "a = 3" and calls == [1, 3]


def test_future_explorer_steps_through_the_horizon_and_scores_each_step():
    T = 3
    occ = torch.zeros(T, 16, 16)
    occ[0, 4:6, 4:6] = 0.9                  # step 1: a 2 x 2 blob, exactly where the truth is
    occ[1, 8:10, 4:6] = 0.9                 # step 2: the blob moved 4 cells; the truth did not
    gt = torch.zeros(T, 16, 16)
    gt[:2, 4:6, 4:6] = 1.0
    out = {"occ": occ, "flow": torch.zeros(T, 2, 16, 16), "traj": torch.zeros(T, 2)}
    w = widgets.future_explorer(out, GRID, gt=gt)
    assert isinstance(w.figure, Figure)
    assert "t = 0.5 s: 4 cells predicted occupied, 4 truly occupied, occupied IoU 100.0 %" in w.readout.value
    first = w.figure
    w.controls["step"].value = 2
    assert "t = 1 s" in w.readout.value and "occupied IoU 0.0 %" in w.readout.value and w.figure is not first
    w.controls["step"].value = 3
    assert "0 cells predicted occupied, none truly occupied" in w.readout.value


def test_fault_explorer_applies_the_fault_and_reports_kappa(spd_folder):
    """A flagged delay d makes kappa_t exp(-|dt - d| / tau_c); a calibration shift leaves it alone."""
    from v2xwam_lite import V2XWAM, ModelConfig
    from v2xwam_lite.data import SPDDataset
    from v2xwam_lite.data.pair import temporal_confidence
    from v2xwam_lite.faults import Fault

    cfg = ModelConfig.tiny()
    ds = SPDDataset(spd_folder, "val", grid=cfg.grid, history=cfg.history, horizon=cfg.horizon,
                    step_dt=cfg.step_dt, img_size=cfg.img_size, tau_c=cfg.tau_c, verbose=False)
    index = next(i for i, s in enumerate(ds.specs) if s.infra is not None)
    torch.manual_seed(0)
    model = V2XWAM(cfg).eval()
    clean = widgets.fault_sample(model, ds, index)
    shifted = widgets.fault_sample(model, ds, index, Fault("calib_m", 2.0))
    assert abs(shifted["kappa"] - clean["kappa"]) < 1e-6
    spec = ds.specs[index]
    dt = ds.layout.timestamp("infrastructure", spec.infra) - ds.layout.timestamp("vehicle", spec.frame)
    assert math.isclose(clean["kappa"], float(temporal_confidence(dt, cfg.tau_c)), rel_tol=1e-5)
    w = widgets.fault_explorer(model, ds, index, kind="delay", magnitude=0.5)
    want = float(temporal_confidence(dt - 0.5, cfg.tau_c))
    assert isinstance(w.figure, Figure)
    assert f"kappa_t {want:.2f} (clean {clean['kappa']:.2f})" in w.readout.value
    w.controls["kind"].value, w.controls["magnitude"].value = "calib_m", 2.0
    w.refresh()
    assert f"kappa_t {clean['kappa']:.2f} (clean" in w.readout.value
    assert f"L2 {shifted['l2']:.2f} m" in w.readout.value
