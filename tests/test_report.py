"""The report writers of report.py: strict JSON, atomic files, Markdown tables, the .json/.md pair."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from v2xwam_lite import ablate, closedloop, evaluate, faults, report


def test_json_safe_makes_nan_inf_numpy_and_torch_values_strict_json():
    x = {"a": [1.0, math.nan, (math.inf, -math.inf, 2)], "b": {"c": np.float64(math.nan), "d": "x"},
         "e": None, "f": True,
         "np": [np.float32(1.5), np.int64(3), np.bool_(True), np.array([[1.0, np.nan], [np.inf, 2.0]])],
         "torch": [torch.tensor(0.25), torch.tensor([1, 2]), torch.tensor([math.nan, 4.0])]}
    out = report.json_safe(x)
    assert out == {"a": [1.0, None, [None, None, 2]], "b": {"c": None, "d": "x"}, "e": None, "f": True,
                   "np": [1.5, 3, True, [[1.0, None], [None, 2.0]]],
                   "torch": [0.25, [1, 2], [None, 4.0]]}
    assert type(out["np"][1]) is int and type(out["np"][2]) is bool and type(out["torch"][0]) is float
    json.dumps(out, allow_nan=False)                            # strict JSON: no NaN token left


def test_write_json_is_atomic_and_strict_unless_told_otherwise(tmp_path):
    path = report.write_json(tmp_path / "a.json", {"x": math.nan, "y": (1, 2)}, indent=1)
    assert path.read_text() == '{\n "x": null,\n "y": [\n  1,\n  2\n ]\n}'
    loose = report.write_json(tmp_path / "b.json", {"x": math.nan}, indent=None, strict=False)
    assert loose.read_text() == '{"x": NaN}' and math.isnan(json.loads(loose.read_text())["x"])
    report.write_json(tmp_path / "a.json", [1])                  # replaces the file whole
    assert (tmp_path / "a.json").read_text() == "[\n  1\n]"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]   # no temporary file left


def test_write_report_files_writes_the_pair_in_a_new_folder(tmp_path):
    files = report.write_report_files(tmp_path / "new" / "run", "t_tables", {"v": [math.inf]}, "**t**\n")
    assert files == {"json": tmp_path / "new" / "run" / "t_tables.json",
                     "markdown": tmp_path / "new" / "run" / "t_tables.md"}
    assert files["json"].read_text() == '{\n  "v": [\n    null\n  ]\n}'
    assert files["markdown"].read_text() == "**t**\n"


def test_markdown_table_of_known_rows():
    text = report.markdown_table(["a", "b", "c"], [["1", "2", "3"], "*section*", ["x", None, ""], ["y"]],
                                 align="lrr")
    assert text == ("| a | b | c |\n"
                    "|---|---:|---:|\n"
                    "| 1 | 2 | 3 |\n"
                    "| *section* | | |\n"
                    "| x | |  |\n"
                    "| y |")
    assert report.markdown_table(["p", "q"], []) == "| p | q |\n|---|---|"


def test_markdown_table_names_what_is_wrong():
    with pytest.raises(ValueError, match="align='lx'"):
        report.markdown_table(["a", "b"], [], align="lx")
    with pytest.raises(ValueError, match="align='l'"):
        report.markdown_table(["a", "b"], [], align="l")
    with pytest.raises(ValueError, match="row 1 has 3 cells for 2 columns"):
        report.markdown_table(["a", "b"], [["1"], ["1", "2", "3"]])
    with pytest.raises(TypeError, match=r"row 0 .*\[1\.5\]"):
        report.markdown_table(["a", "b"], [["x", 1.5]])


def test_grouped_table_of_known_values():
    table = {"title": "Planning", "columns": ["Method", "L2 (m)", "samples", "Comm. (B/s)"],
             "groups": [{"name": "Measured", "rows": [{"method": "ours", "values": [0.123, 1234, 98400.4]},
                                                      {"method": "none", "values": [None, "n/a", None]}]}]}
    assert report.table_markdown(table) == ("**Planning**\n\n"
                                            "| Method | L2 (m) | samples | Comm. (B/s) |\n"
                                            "|---|---:|---:|---:|\n"
                                            "| *Measured* | | | |\n"
                                            "| ours | 0.12 | 1,234 | 98,400 |\n"
                                            "| none | -- | n/a | -- |\n")
    with pytest.raises(ValueError, match="lacks key 'groups'"):
        report.table_markdown({"title": "t", "columns": ["a"]})


def test_the_studies_tables_keep_their_shape():
    runs = [{"variant": ablate.FULL, "seed": s,
             "metrics": {m: 1.0 + s for m in ablate.METRICS + ablate.PER_HORIZON}} for s in (0, 2)]
    md = ablate.table_markdown(ablate.summarize(runs), "t").splitlines()
    assert md[:5] == ["**t**", "",
                      "| Method | Avg. L2 (m) | Avg. Collision (%) | Avg. Occupied IoU (%) "
                      "| Avg. Flow EPE (m) | seeds |", "|---|---:|---:|---:|---:|---|",
                      "| *Measured here, on the synthetic benchmark* | | | | | |"]
    assert md[5] == f"| {ablate.FULL} | " + " | ".join(["2.00 ± 1.00"] * 4) + " | 0, 2 |"
    assert md[-1] == f"| {ablate.FULL} (paper) | 0.97 | 0.01 | 23.07 | 1.08 | |"
    row = {k: {"mean": 50.0, "lo": 25.0, "hi": 75.0, "n": 2} for k, _, _ in closedloop.METRICS}
    cl = closedloop.table_markdown({"episodes": 2, "seed": 1, "duration_s": 20.0, "table": {"p": row},
                                    "differences": {"p - q": row}}).splitlines()
    assert cl[1] == "" and cl[2].startswith("| policy | collision % |")
    assert cl[3] == "|---" * (len(closedloop.METRICS) + 1) + "|"
    assert cl[4] == "| p | " + " | ".join(["50.0 [25.0, 75.0]"] * len(closedloop.METRICS)) + " |"
    assert cl[5] == ("| *paired differences over the same scenes (mean [95 % bootstrap interval])* |"
                     + " |" * len(closedloop.METRICS))


def test_moved_writers_stay_importable_from_their_old_modules():
    assert evaluate.json_safe is report.json_safe and evaluate.table_markdown is report.table_markdown
    assert faults.table_markdown is report.table_markdown
