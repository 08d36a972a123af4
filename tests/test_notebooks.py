"""Notebook support: source parsing, data lookup and the shipped-data helpers."""
import re

import numpy as np
import pytest

from v2xwam_lite import notebooks as nb
from v2xwam_lite.notebooks import REPO


def test_percent_source_splits_into_markdown_and_code_cells():
    src = "# %% [markdown]\n# # Title\n# text $x$\n\n# %%\nx = 1\nprint(x)\n# %%\n\n# %% [markdown]\n# end\n"
    cells = nb._cells_from_source(src)
    assert cells == [("markdown", "# Title\ntext $x$"), ("code", "x = 1\nprint(x)"), ("markdown", "end")]


def test_to_notebook_keeps_cell_kinds(tmp_path):
    path = tmp_path / "00_demo.py"
    path.write_text("# %% [markdown]\n# hello\n# %%\nprint(2)\n")
    book = nb.to_notebook(path)
    assert [c.cell_type for c in book.cells] == ["markdown", "code"] and book.cells[1].source == "print(2)"


def test_data_and_checkpoint_paths_follow_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("V2XWAM_DATA", str(tmp_path))
    monkeypatch.delenv("V2XWAM_CHECKPOINT", raising=False)
    assert nb.data_root() == tmp_path
    assert nb.checkpoint_path() == tmp_path / "checkpoints" / "lite_default.pt"
    with pytest.raises(FileNotFoundError, match="lite_default.pt"):
        nb.load_default_model()
    monkeypatch.setenv("V2XWAM_CHECKPOINT", str(tmp_path / "x.pt"))
    assert nb.checkpoint_path() == tmp_path / "x.pt"


def test_ground_height_and_points_above_it():
    pts = np.zeros((100, 4))
    pts[:, 2] = -1.8
    pts[:10, 2] = 0.5                       # ten returns on an object
    g = nb.ground_height(pts)
    assert g == pytest.approx(-1.8)
    assert len(nb.above_ground(pts, g)) == 10


def test_shipped_subset_has_the_simulator_record_and_calibration_errors():
    errors = nb.calibration_errors()
    assert errors, "the shipped subset should contain frames with an injected calibration error"
    assert all({"dx", "dy"} <= set(e) for e in errors.values())


def test_stored_notebooks_match_their_sources():
    """Each stored notebook holds exactly the cells of its percent-format source (regenerate otherwise)."""
    import nbformat

    sources = sorted((nb.REPO / "notebooks" / "src").glob("*.py"))
    assert sources
    for src in sources:
        stored = nbformat.read(nb.REPO / "notebooks" / f"{src.stem}.ipynb", as_version=4)
        want = [(c.cell_type, c.source) for c in nb.to_notebook(src).cells]
        assert [(c.cell_type, c.source) for c in stored.cells] == want, (
            f"notebooks/{src.stem}.ipynb differs from {src.name}: run `python -m v2xwam_lite notebooks "
            f"--execute {src.stem}`")


FIGURE_CALL = re.compile(r"plt\.show\(\)|display\([^)]*(figure|plot_)\w*\(")


def test_every_stored_figure_cell_shows_a_figure():
    """A cell that shows a figure stores a PNG (a pyplot-free Figure given to plt.show() draws nothing)."""
    import nbformat

    for path in sorted((nb.REPO / "notebooks").glob("[0-9]*.ipynb")):
        for i, cell in enumerate(nbformat.read(path, as_version=4).cells):
            shown = cell.cell_type == "code" and FIGURE_CALL.search(cell.source)
            if not shown or "NBVAL_IGNORE_OUTPUT" in cell.source:
                continue
            assert any("image/png" in o.get("data", {}) for o in cell.outputs), (
                f"{path.name} cell {i} shows a figure but stored none: display() a pyplot-free Figure")


def _documented(x):
    """A docstring
    over two lines."""
    y = x + 1          # a comment stays
    return y


def _undocumented(x):
    return x


def test_show_code_drops_only_the_docstring():
    from v2xwam_lite.notebooks import show_code

    lines = show_code(_documented).splitlines()
    assert lines == ["def _documented(x):", "    y = x + 1          # a comment stays", "    return y"]
    assert show_code(_undocumented) == "def _undocumented(x):\n    return x"


def _markdown_of_sources() -> str:
    """The Markdown cells of every notebook source, joined."""
    text = []
    for path in sorted((REPO / "notebooks" / "src").glob("*.py")):
        md = False
        for line in path.read_text().splitlines():
            if line.startswith("# %%"):
                md = "[markdown]" in line
            elif md:
                text.append(line)
    return "\n".join(text)


def test_notebooks_cite_every_equation_by_its_paper_number():
    from v2xwam_lite.notebooks import PAPER_EQUATIONS, equation_number

    assert len(PAPER_EQUATIONS) == len(set(PAPER_EQUATIONS)) == 53
    assert equation_number("eq:local_correlation") == 4 and equation_number("total_loss") == 53
    with pytest.raises(KeyError, match="eq:nope"):
        equation_number("eq:nope")
    md = _markdown_of_sources()
    # a number written beside a label is that label's number
    pairs = re.findall(r"Eq\. (\d+) \(?`eq:(\w+)`", md)
    assert pairs and all(int(n) == equation_number(lab) for n, lab in pairs)
    cited = {int(n) for n in re.findall(r"Eq\. (\d+)", md)}
    for a, b in re.findall(r"Eq\. (\d+)\s*(?:–|-|\.\.)\s*(?:Eq\. )?(\d+)", md):
        cited |= set(range(int(a), int(b) + 1))
    assert set(range(1, 54)) <= cited, sorted(set(range(1, 54)) - cited)
    # every label the library names exists in the paper
    code = "".join(p.read_text() for p in (REPO / "v2xwam_lite").rglob("*.py"))
    assert set(re.findall(r"eq:([a-z_]+[a-z])", code)) <= set(PAPER_EQUATIONS)


@pytest.mark.slow  # starts a Jupyter kernel
def test_setup_shows_figures_inline_even_when_the_environment_exports_agg(monkeypatch):
    """With MPLBACKEND=Agg a kernel draws off screen unless setup() selects the inline backend."""
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("MPLBACKEND", "Agg")
    book = nbformat.v4.new_notebook()
    book.cells = [nbformat.v4.new_code_cell("from v2xwam_lite.notebooks import setup\nsetup()"),
                  nbformat.v4.new_code_cell("import matplotlib.pyplot as plt\nplt.plot([0, 1])\nplt.show()")]
    NotebookClient(book, timeout=120, kernel_name="python3").execute()
    outputs = book.cells[1].outputs
    assert any("image/png" in o.get("data", {}) for o in outputs), outputs


def test_clearance_and_actor_probability_of_a_hand_made_example():
    """An actor 10 m ahead, moving 1 m per step along +x; a plan that stands still at the origin."""
    from v2xwam_lite.geometry import BEVGrid

    grid = BEVGrid()
    T = 4
    boxes = np.array([[10.0 + s, 0.0, 4.0, 2.0, 0.0] for s in range(T + 1)])
    boxes[3] = np.nan                                            # not labelled at step 3
    example = {"boxes": boxes}
    gap = nb.clearance(np.zeros((T, 2)), example)
    assert np.allclose(gap[[0, 1, 3]], [11.0, 12.0, 14.0]) and np.isnan(gap[2])
    occ = np.zeros((T,) + grid.shape, np.float32)
    cells1 = nb.example_cells(example, grid, 1)
    occ[0][cells1] = 0.8                                          # the actor's cells at step 1
    prob = nb.actor_probability(occ, example, grid)
    assert cells1.sum() > 0 and prob[0] == pytest.approx(0.8) and prob[1] == 0.0 and np.isnan(prob[2])
    assert not nb.example_cells(example, grid, 3).any()


def test_running_example_is_roadside_only_and_its_distance_is_to_the_logged_path(spd_folder):
    from v2xwam_lite.data import SPDDataset
    from v2xwam_lite.data.visibility import clouds_in_ego, ground_height, path_distance, seen_by

    ds = SPDDataset(spd_folder, "all", verbose=False)
    ex = nb.running_example(ds)
    assert ex is not None, "the fixture's scenes hold an actor only the roadside unit sees"
    spec = ds.specs[ex["index"]]
    now = ds.step_labels(spec, spec.frame)
    k = now.tracks.index(ex["track"])
    ego, rsu = clouds_in_ego(ds, spec)
    g = ground_height(ego)
    assert seen_by(rsu, now.boxes[k:k + 1], g)[0] and not seen_by(ego, now.boxes[k:k + 1], g)[0]
    path = np.concatenate([np.zeros((1, 2)), [ds.to_ego(spec, f).t[:2] for f in spec.future]])
    assert np.allclose(ex["boxes"][0], now.boxes[k])
    assert ex["distance"] == pytest.approx(float(path_distance(ex["boxes"][ex["step"], :2], path)))
