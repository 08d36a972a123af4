"""Every number a notebook's takeaways state is backed by a computation in the same notebook.

The rule, on the stored notebooks (their outputs are what a reader sees):

* The takeaways are the lines of a markdown cell from a heading whose text contains "Takeaway" or
  "What we learned" down to the next heading (the notebooks end with "## Takeaways", then
  "## What we checked" and "## Exercises", which are not takeaways).
* A number is a run of digits, with thousands commas and a decimal part allowed ("6,480", "0.35").
  Numbers inside inline code (`...`), inline math ($...$) and link targets are not claims, nor are
  references: the number after "Eq.", "Eqs.", "Table", "Sec.", "Section", "Fig.", "notebook(s)" and
  "step(s)".
* A typed number is backed when a code cell of the same notebook prints it, to the precision it is
  typed with (``24`` by a printed 24 or 24.0, ``0.35`` by 0.35 or 0.349; signs are ignored: "loses
  5.9 points" is backed by a printed -5.92), or when the number is a literal of an ``assert``
  statement in a code cell. A takeaway printed by a code cell instead of typed passes by construction.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("[0-9][0-9]_*.ipynb"))

HEADING = re.compile(r"^\s{0,3}#{1,6}\s")
TAKEAWAY = re.compile(r"takeaway|what we learned", re.IGNORECASE)
NUMBER = re.compile(r"(?<![\w.])\d{1,3}(?:,\d{3})+(?:\.\d+)?(?![\w])|(?<![\w.,])\d+(?:\.\d+)?(?![\w])")
NOT_CLAIMS = (re.compile(r"`[^`]*`"), re.compile(r"\$\$.*?\$\$", re.S), re.compile(r"\$[^$]*\$"),
              re.compile(r"\]\([^)]*\)"))
REFERENCE = re.compile(r"\b(?:Eqs?\.|Table|Sec\.|Section|Fig\.|notebooks?|steps?)\s*\d[\d.,]*"
                       r"(?:\s*(?:[-–]|,|and|to)\s*\d[\d.]*)*", re.IGNORECASE)


def claimed_numbers(text: str) -> list[str]:
    """The numbers a piece of markdown states, without code, math, links and references."""
    for pattern in NOT_CLAIMS + (REFERENCE,):
        text = pattern.sub(" ", text)
    return NUMBER.findall(text)


def takeaway_sections(markdown: str) -> list[str]:
    """The lines of each takeaway section of one markdown cell, joined."""
    sections, current = [], None
    for line in markdown.splitlines():
        if HEADING.match(line):
            if current is not None:
                sections.append("\n".join(current))
            current = [] if TAKEAWAY.search(line) else None
        elif current is not None:
            current.append(line)
    if current is not None:
        sections.append("\n".join(current))
    return sections


def _text(value) -> str:
    return "".join(value) if isinstance(value, list) else str(value)


def printed_text(cell: dict) -> str:
    """Everything a code cell shows as text: streams, results and displayed text or Markdown."""
    parts = []
    for out in cell.get("outputs", []):
        if "text" in out:
            parts.append(_text(out["text"]))
        for kind in ("text/plain", "text/markdown"):
            if kind in out.get("data", {}):
                parts.append(_text(out["data"][kind]))
    return "\n".join(parts)


def assert_literals(source: str) -> set[str]:
    """The numeric literals of the assert statements of a code cell's source."""
    out = set()
    for statement in re.findall(r"^\s*assert\b.*(?:\n[ \t]+\S.*)*", source, re.MULTILINE):
        out.update(n.replace("_", "") for n in re.findall(r"(?<![\w.])\d[\d_]*(?:\.\d+)?", statement))
    return out


def _value(token: str) -> float:
    return abs(float(token.replace(",", "").replace("_", "")))


def backed(token: str, printed: list[float], literals: set[str]) -> bool:
    """Whether a typed number is printed to its precision or is a literal of an assert."""
    decimals = len(token.split(".")[1]) if "." in token else 0
    typed = f"{_value(token):.{decimals}f}"
    if any(_value(lit) == _value(token) for lit in literals):
        return True
    return any(f"{y:.{decimals}f}" == typed for y in printed)


def unbacked_numbers(notebook: dict) -> list[str]:
    """The typed takeaway numbers of a notebook that no output prints and no assert states."""
    code = [c for c in notebook["cells"] if c["cell_type"] == "code"]
    printed = [_value(n) for c in code for n in NUMBER.findall(printed_text(c))]
    literals = set().union(*(assert_literals(_text(c["source"])) for c in code)) if code else set()
    missing = []
    for cell in notebook["cells"]:
        if cell["cell_type"] != "markdown":
            continue
        for section in takeaway_sections(_text(cell["source"])):
            missing += [n for n in claimed_numbers(section) if not backed(n, printed, literals)]
    return missing


def test_claimed_numbers_skip_code_math_links_and_references():
    text = ("* loses 5.9 points of IoU over 6,480 steps (Eq. 53, Table 1, notebooks 01-08, step 6); "
            "`python -m x --steps 30` with $\\lambda = 2$ [doc](" + "solutions/09_x" + ".md) at 0.35 m")
    assert claimed_numbers(text) == ["5.9", "6,480", "0.35"]


def test_takeaway_sections_stop_at_the_next_heading():
    md = "## Takeaways\n\n* a 3 m gap\n\n## What we checked\n\n* 7 things\n\n### What we learned\n* 2.5 s"
    assert takeaway_sections(md) == ["\n* a 3 m gap\n", "* 2.5 s"]


def test_a_number_is_backed_by_a_print_to_its_precision_or_by_an_assert():
    nb = {"cells": [
        {"cell_type": "code", "source": "assert n == 24\n",
         "outputs": [{"text": "IoU -5.92 %, L2 0.349 m\n"}]},
        {"cell_type": "markdown",
         "source": "## Takeaways\n* 5.9 points, 0.35 m, 24 scenes, 0.4 m, 7 runs\n"}]}
    assert unbacked_numbers(nb) == ["0.4", "7"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_every_takeaway_number_is_computed_in_its_notebook(path):
    missing = unbacked_numbers(json.loads(path.read_text()))
    assert not missing, (f"{path.name}: the takeaways state {missing}, which no code cell prints or asserts; "
                         "print the takeaway from the computed value or assert it")
