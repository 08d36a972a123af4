"""How the studies write their reports: strict JSON, Markdown tables, and the .json/.md pair of a study.

A study (evaluation, fault suite, ablations, closed loop, diagnostics) decides what its report
holds: which rows, which titles, which notes. This module holds how it is written, the same for
all of them:

- :func:`json_safe`: NaN and infinities (a metric without any valid sample) become null, numpy
  and torch values become Python numbers and lists, so the file is strict JSON;
- :func:`write_text` and :func:`write_json`: atomic writes (a reader never sees half a file);
- :func:`markdown_table`: a Markdown table from a header and rows of cells;
- :func:`table_markdown`: the grouped table of the evaluation report (a title, columns, groups
  of rows), which the fault suite and the diagnostics also use;
- :func:`write_report_files`: the ``{stem}.json`` / ``{stem}.md`` pair of a study.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

ALIGN = {"l": "---", "r": "---:"}   # markdown_table's alignment letters and their separator cells


def json_safe(x):
    """NaN/inf (a metric without any valid sample) become null, so the file is strict JSON.

    Dicts, lists and tuples are walked (tuples become lists); numpy arrays and scalars and torch
    tensors become the Python numbers and nested lists of their values. Anything else is returned
    as it is.
    """
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic, torch.Tensor)):
        return json_safe(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (a temporary file beside it, then a rename); returns the path."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def write_json(path, obj, indent: int = 2, strict: bool = True) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; returns the path.

    ``strict``: pass the object through :func:`json_safe` first (NaN and infinities become null).
    With ``strict=False`` it is written as ``json.dumps`` writes it (NaN stays ``NaN``, and reads
    back as nan), for files only this package reads back.
    """
    return write_text(path, json.dumps(json_safe(obj) if strict else obj, indent=indent))


def write_report_files(out_dir, stem: str, payload, markdown: str, indent: int = 2) -> dict:
    """Write ``{stem}.json`` (strict JSON of ``payload``) and ``{stem}.md`` (``markdown``) in ``out_dir``.

    The folder is created when missing.

    Returns:
        {"json": Path, "markdown": Path}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {"json": write_json(out / f"{stem}.json", payload, indent=indent),
            "markdown": write_text(out / f"{stem}.md", markdown)}


def _markdown_row(cells) -> str:
    """``| a | b |``; a None cell is blank (``| a | |``)."""
    return "|" + "".join(" |" if c is None else f" {c} |" for c in cells)


def markdown_table(header, rows, align: str | None = None) -> str:
    """A Markdown table: the header, the alignment row, one line per row (no newline at the end).

    Args:
        header: the column names.
        rows: each a sequence of at most one cell per column, written as given: a string, or
            None for a blank cell (``| a | |``); or a single string, a section heading across the
            table (``| *label* | | |``: the string, then blank cells).
        align: one letter per column, ``"l"`` (``---``) or ``"r"`` (``---:``); None: all ``"l"``.
    Returns:
        the table's lines joined by newlines.
    """
    header = [str(h) for h in header]
    width = len(header)
    align = "l" * width if align is None else align
    if len(align) != width or any(a not in ALIGN for a in align):
        raise ValueError(f"markdown_table: align={align!r} must give one of {sorted(ALIGN)} per column "
                         f"({width} columns: {header})")
    lines = [_markdown_row(header), "|" + "|".join(ALIGN[a] for a in align) + "|"]
    for k, row in enumerate(rows):
        row = [row] + [None] * (width - 1) if isinstance(row, str) else list(row)
        if len(row) > width:
            raise ValueError(f"markdown_table: row {k} has {len(row)} cells for {width} columns: {row}")
        bad = [c for c in row if c is not None and not isinstance(c, str)]
        if bad:
            raise TypeError(f"markdown_table: row {k} holds cells that are neither strings nor None: {bad!r}")
        lines.append(_markdown_row(row))
    return "\n".join(lines)


def format_cell(v, column: str) -> str:
    """One value of :func:`table_markdown`: None as ``--``, a string as is, an int with thousands
    separators, a float with 2 decimals (no decimals in a ``B/s`` column)."""
    if v is None:
        return "--"
    if isinstance(v, str):
        return v
    if isinstance(v, int):
        return f"{v:,d}"
    if "B/s" in column:
        return f"{v:,.0f}"
    return f"{v:.2f}"


def table_markdown(table: dict) -> str:
    """A Markdown rendering: title, header, one bold separator row per group.

    ``table``: {"title", "columns": [first column, value columns...], "groups": [{"name", "rows":
    [{"method", "values": one per value column}]}]}.
    """
    for key in ("title", "columns", "groups"):
        if key not in table:
            raise ValueError(f"table_markdown: the table lacks key {key!r} (it has {sorted(table)})")
    cols = table["columns"]
    rows = []
    for g in table["groups"]:
        rows.append(f"*{g['name']}*")
        for r in g["rows"]:
            rows.append([r["method"]] + [format_cell(v, c) for v, c in zip(r["values"], cols[1:])])
    return f"**{table['title']}**\n\n" + markdown_table(cols, rows, "l" + "r" * (len(cols) - 1)) + "\n"
