"""The documents resolve: every cited document is a file of the repository, every cited section a heading.

A reference is a path ending in ``.md`` written in a Python file (docstring, comment or string) or in a
Markdown file of the repository, whose file name is upper case (``README.md``, ``docs/DESIGN.md``) or
which names a folder (``notebooks/solutions/01_quick_tour.md``). It may be followed by ``section N`` or
``, section N`` (N may be dotted: ``section 4.4``). A bare lower-case name (``eval_tables.md``,
``ablation.md``) is a report file the code writes, not a reference.

A reference is a path relative to the repository root (a document under docs/ is written with its
folder: ``docs/DESIGN.md``), except the target of a Markdown link ``[text](target)``, which is relative to the
folder of the page that shows it (a notebook source ``notebooks/src/NAME.py`` is shown as
``notebooks/NAME.ipynb``). A cited section exists when the file has a Markdown heading that starts
with that number: ``## 4. The batch contract`` or ``### 4.4 Infra -> vehicle``.

The design document also keeps two tables true: the batch contract of docs/DESIGN.md section 4 lists
exactly the keys, shapes and dtype kinds of ``v2xwam_lite.contract``, and docs/PAPER_MAP.md lists the
paper's equations in order, each beside modules that cite its label.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import pytest

from v2xwam_lite import contract

ROOT = Path(__file__).resolve().parents[1]
SKIPPED = ("runs", "build", "tests/output")   # run outputs and build folders (as .gitignore)

# a path ending in .md, not glued to a longer word or path, then optionally "section N"
REFERENCE = re.compile(r"(?<![\w./{}$~-])(?P<path>/?(?:[\w.-]+/)*[\w-][\w.-]*\.md)(?![\w-])"
                       r"(?:`?,?[ \t]+section[ \t]+(?P<section>\d+(?:\.\d+)*))?")
DOCUMENT_NAME = re.compile(r"[A-Z][A-Z0-9_]*\.md")
HEADING = re.compile(r"#{1,6}[ \t]+(?P<number>\d+(?:\.\d+)*)\.?[ \t]")
CONTRACT_ROW = re.compile(r"\|\s*`(?P<key>\w+)`\s*\|\s*`(?P<shape>\([^`]*\))`\s*\|\s*(?P<kind>\w+)\s*\|")
MAP_ROW = re.compile(r"\|\s*(?P<number>\d+)\s*\|\s*`eq:(?P<label>\w+)`\s*\|(?P<where>.*)$")


@dataclass(frozen=True)
class Reference:
    """One cited document: where it is cited, the path as written, the section, and if it is a link."""

    file: Path
    line: int
    path: str
    section: str | None
    link: bool


# --------------------------------------------------------------------------- reading
def scanned_files(root: Path) -> list[Path]:
    """Every .py and .md file under ``root``, outside hidden folders, caches and :data:`SKIPPED`."""
    out = []
    for folder, dirs, files in os.walk(root):
        rel = Path(folder).relative_to(root)
        dirs[:] = sorted(d for d in dirs if not (d.startswith(".") or d == "__pycache__"
                                                 or d.endswith(".egg-info")
                                                 or (rel / d).as_posix() in SKIPPED))
        out += [Path(folder) / f for f in sorted(files) if f.endswith((".py", ".md"))]
    return out


def references(path: Path) -> list[Reference]:
    """The document references in one file, in order."""
    text = path.read_text(encoding="utf-8")
    found = []
    for m in REFERENCE.finditer(text):
        ref, link = m.group("path"), text[max(0, m.start() - 2):m.start()] == "]("
        if link or "/" in ref or DOCUMENT_NAME.fullmatch(ref):   # else a report file the code writes
            found.append(Reference(path, text.count("\n", 0, m.start()) + 1, ref, m.group("section"), link))
    return found


def shown_in(path: Path, root: Path) -> Path:
    """The folder of the page that shows ``path``: a notebook source is shown as notebooks/NAME.ipynb."""
    rel = path.relative_to(root)
    if rel.parts[:2] == ("notebooks", "src"):
        return root / "notebooks"
    return path.parent


def markdown_lines(path: Path) -> list[tuple[str, bool]]:
    """Each line of a Markdown file and whether it lies inside a fenced code block."""
    out, fenced = [], False
    for line in path.read_text(encoding="utf-8").splitlines():
        fence = line.lstrip().startswith("```")
        out.append((line, fenced or fence))
        fenced ^= fence
    return out


def heading(line: str, fenced: bool) -> tuple[int, str | None] | None:
    """(level, number or None) of a Markdown heading line, None for any other line."""
    m = re.match(r"(#{1,6})[ \t]", line)
    if fenced or not m:
        return None
    number = HEADING.match(line)
    return len(m.group(1)), number.group("number") if number else None


def headings(path: Path) -> set[str]:
    """Section numbers of a Markdown file's headings (``## 4. Title`` -> "4", ``### 4.4 Title`` -> "4.4")."""
    return {h[1] for h in (heading(*lf) for lf in markdown_lines(path)) if h and h[1]}


def problem(ref: Reference, root: Path) -> str | None:
    """Why a reference does not resolve, or None when it does."""
    if PurePosixPath(ref.path).is_absolute():
        return "an absolute path, outside the repository"
    base = shown_in(ref.file, root) if ref.link else root
    target = (base / ref.path).resolve()
    if not target.is_relative_to(root.resolve()):
        return "outside the repository"
    if not target.is_file():
        folder = base.relative_to(root).as_posix()
        return f"no such file (relative to {'the repository root' if folder == '.' else folder})"
    if ref.section is not None and ref.section not in headings(target):
        return f"{target.relative_to(root.resolve()).as_posix()} has no heading numbered {ref.section}"
    return None


def broken_references(root: Path) -> list[str]:
    """``file:line: path [section N]: why`` for every reference under ``root`` that does not resolve."""
    out = []
    for path in scanned_files(root):
        for ref in references(path):
            why = problem(ref, root)
            if why:
                cited = ref.path + (f" section {ref.section}" if ref.section else "")
                out.append(f"{path.relative_to(root).as_posix()}:{ref.line}: {cited}: {why}")
    return out


def section_text(path: Path, number: str) -> str:
    """Section ``number`` of a Markdown file: its heading up to the next heading of its level or above."""
    lines = markdown_lines(path)
    marks = [heading(*lf) for lf in lines]
    start = next((k for k, h in enumerate(marks) if h and h[1] == number), None)
    if start is None:
        raise ValueError(f"{path}: no heading numbered {number}")
    end = next((k for k in range(start + 1, len(lines)) if marks[k] and marks[k][0] <= marks[start][0]),
               len(lines))
    return "\n".join(line for line, _ in lines[start:end])


def table_rows(text: str, row: re.Pattern) -> list[re.Match]:
    """The lines of ``text`` that ``row`` matches."""
    return [m for m in map(row.match, text.splitlines()) if m]


def shape_text(shape: tuple) -> str:
    """A contract shape as the design document writes it: ``(H, C, X, Y)``, ``(5,)``, ``()``."""
    return "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


# --------------------------------------------------------------------------- the repository
def test_every_cited_document_and_section_exists():
    bad = broken_references(ROOT)
    assert not bad, "document references that do not resolve:\n" + "\n".join(bad)


@pytest.mark.parametrize("number, table", [("4.1", contract.INPUTS), ("4.2", contract.TARGETS)])
def test_the_design_documents_batch_contract_is_contract_py(number, table):
    rows = table_rows(section_text(ROOT / "docs/DESIGN.md", number), CONTRACT_ROW)
    assert [(m.group("key"), m.group("shape"), m.group("kind")) for m in rows] == [
        (key, shape_text(shape), kind) for key, (shape, kind) in table.items()]


def test_the_design_document_lists_the_model_outputs_of_contract_py():
    rows = table_rows(section_text(ROOT / "docs/DESIGN.md", "4.3"), CONTRACT_ROW)
    assert tuple(m.group("key") for m in rows) == contract.OUTPUT_KEYS


def test_the_paper_map_lists_every_equation_beside_modules_that_cite_it():
    from v2xwam_lite.notebooks import PAPER_EQUATIONS

    rows = table_rows((ROOT / "docs/PAPER_MAP.md").read_text(encoding="utf-8"), MAP_ROW)
    assert [(int(m.group("number")), m.group("label")) for m in rows] == list(enumerate(PAPER_EQUATIONS, 1))
    for m in rows:
        modules = re.findall(r"`([\w/]+\.py)`", m.group("where"))
        assert modules, f"eq:{m.group('label')}: no module named"
        for module in modules:
            source = (ROOT / "v2xwam_lite" / module).read_text(encoding="utf-8")
            label = f"eq:{m.group('label')}"
            assert re.search(rf"{label}\b", source), f"v2xwam_lite/{module} does not cite {label}"


def test_every_label_the_code_cites_is_an_equation_of_the_paper():
    from v2xwam_lite.notebooks import PAPER_EQUATIONS

    cited = {label for path in (ROOT / "v2xwam_lite").rglob("*.py")
             for label in re.findall(r"eq:([a-z_]+)", path.read_text(encoding="utf-8"))}
    assert cited <= set(PAPER_EQUATIONS), f"labels not in the paper: {sorted(cited - set(PAPER_EQUATIONS))}"


# --------------------------------------------------------------------------- the checker itself
def md(stem: str) -> str:
    """A document name built at run time, so that this file's examples are not references themselves."""
    return stem + ".md"


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_checker_resolves_paths_from_the_root_and_checks_sections(tmp_path):
    guide = md("docs/GUIDE")
    _write(tmp_path, {
        guide: "# Guide\n\n## 2. Two\n\n### 2.1 Sub\n",
        md("README"): f"See `{guide}` section 2, {guide}, section 2.1 and {guide} section 3.\n",
        "pkg/mod.py": f'"""Frames ({md("GUIDE")} section 2).\n\nTables go to ``{md("eval_tables")}``."""\n'
                      f"# {md('/elsewhere/GUIDE')}\n",
    })
    assert broken_references(tmp_path) == [
        f"{md('README')}:1: {guide} section 3: {guide} has no heading numbered 3",
        f"pkg/mod.py:1: {md('GUIDE')} section 2: no such file (relative to the repository root)",
        f"pkg/mod.py:4: {md('/elsewhere/GUIDE')}: an absolute path, outside the repository"]


def test_checker_resolves_link_targets_from_the_page_that_shows_them(tmp_path):
    page = md("notebooks/solutions/01_intro")
    _write(tmp_path, {
        page: "## Exercises\n",
        "notebooks/src/01_intro.py": f"# Solutions: [`{page}`]({md('solutions/01_intro')}).\n",
        md("notebooks/solutions/README"): f"Back: [intro]({md('01_intro')}), [up]({md('../../OTHER')}).\n",
        md("docs/NOTES"): f"[design]({md('DESIGN')}), [outside]({md('../../../x/NOTES')}).\n",
    })
    assert broken_references(tmp_path) == [
        f"{md('docs/NOTES')}:1: {md('DESIGN')}: no such file (relative to docs)",
        f"{md('docs/NOTES')}:1: {md('../../../x/NOTES')}: outside the repository",
        f"{md('notebooks/solutions/README')}:1: {md('../../OTHER')}: "
        "no such file (relative to notebooks/solutions)"]


@pytest.mark.parametrize("text, found", [
    (f"({md('docs/DESIGN')} section 4)", [(md("docs/DESIGN"), "4")]),
    (f"{md('DESIGN')}, section 6.", [(md("DESIGN"), "6")]),
    (f"{md('V2X_SEQ_SPD_FORMAT')} section 4.4:", [(md("V2X_SEQ_SPD_FORMAT"), "4.4")]),
    (f"`{md('benchmarks/README')}`); {md('closed_loop')}/.json", [(md("benchmarks/README"), None)]),
    (f"``{md('{stem}_tables')}``, {md('ablation')}, x{md('README')}, {md('README')}x", []),
])
def test_checker_reads_names_and_sections(tmp_path, text, found):
    path = tmp_path / "m.py"
    path.write_text(text)
    assert [(r.path, r.section) for r in references(path)] == found
