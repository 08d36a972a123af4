"""The limits of the package's modules: the import graph of v2xwam_lite has no cycle, its modules
import in the layer direction of docs/DESIGN.md section 2.1 and at module level, and none is longer
than 800 lines.

Every ``import`` statement of the package (module level and inside functions, relative ones
resolved) is read with ``ast``. An edge A -> B means module A imports module B; a name imported
from a package (``from .data import SPDDataset``) also counts as an import of the module that
defines it (``v2xwam_lite.data.samples``), since the package loads that module to hand it over.

An alias module (an old module path kept importable, such as ``v2xwam_lite/ablate.py``) imports
its real module and puts it in ``sys.modules`` under its own name: the graph reads an import of
the alias as an import of the real module, and the alias itself adds no edge.
"""
from __future__ import annotations

import ast
import importlib
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

import v2xwam_lite

PKG = "v2xwam_lite"
ROOT = Path(v2xwam_lite.__file__).resolve().parent

# layer -> what it must not import, directly or through other modules of ours (docs/DESIGN.md section 2.1)
FORBIDDEN = {
    f"{PKG}.data": ("model", "train", "evaluate", "checkpoint", "runtime", "losses", "viz", "widgets"),
    f"{PKG}.model": ("data", "train", "evaluate", "losses", "viz", "widgets"),
    f"{PKG}.metrics": ("model",),
}
NO_MATPLOTLIB = (f"{PKG}.data", f"{PKG}.model")
# the base layer: config imports nothing of ours; the batch contract and geometry only config; the
# runtime, the report writers and the fast kernels nothing of ours
BASE = {f"{PKG}.config": (), f"{PKG}.contract": (f"{PKG}.config",), f"{PKG}.geometry": (f"{PKG}.config",),
        f"{PKG}.runtime": (), f"{PKG}.report": (), f"{PKG}.model.kernels": ()}
# scoring: what the joint objective and the metrics may import besides their own package
SCORING = {f"{PKG}.losses": ("config", "contract", "geometry", "model.kernels"),
           f"{PKG}.metrics": ("config", "geometry")}
FUNCTION_IMPORTS_ALLOWED = (f"{PKG}.cli",)

# The layers of docs/DESIGN.md section 2.1, from the bottom: a module imports only modules of its own
# layer or below. Names are relative to the package, dotted; a package stands for all its modules
# except those listed on their own ("studies" is layer 5, "studies.diagnostics" layer 4), and
# "__init__" is the package's own __init__.py. The document's table lists the same names.
ROOT_MODULE = "__init__"
LAYERS = (
    ("config", "contract", "geometry", "runtime", "report", "model.kernels"),
    (ROOT_MODULE, "data", "model"),
    ("losses", "metrics", "baselines", "checkpoint", "runs"),
    ("train", "evaluate", "target_stats", "studies.diagnostics"),
    ("studies", "corridor", "closedloop", "viz", "widgets", "reference", "notebooks", "demo", "info",
     "qualitative"),
    ("cli", "__main__"),
)
DESIGN = ROOT.parent / "docs/DESIGN.md"
MAX_LINES = 800


@dataclass(frozen=True)
class Import:
    """One imported module: who imports it, where, and whether the statement is inside a function."""

    source: str
    target: str
    line: int
    in_function: bool


# --------------------------------------------------------------------------- reading the package
def module_names(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file under ``root``.

    A package's ``__init__`` names the package.
    """
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join([package, *parts])] = path
    return out


def _base_package(module: str, path: Path, level: int) -> str:
    """The package a relative import of ``level`` dots starts from."""
    parts = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    return ".".join(parts[: len(parts) - (level - 1)])


def _defining_module(package: str, name: str, resolve: bool) -> str | None:
    """Module that defines ``name`` when it is imported from ``package`` (None: unknown or a constant)."""
    if not resolve:
        return None
    try:
        obj = getattr(importlib.import_module(package), name)
    except (ImportError, AttributeError):
        return None
    owner = getattr(obj, "__module__", None)
    return owner if isinstance(owner, str) else None


def _targets(node, module: str, path: Path, known: dict, resolve: bool) -> list[str]:
    """Absolute module names an Import/ImportFrom node loads."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = _base_package(module, path, node.level) if node.level else ""
    mod = ".".join(p for p in (base, node.module or "") if p)
    out = [] if node.module is None else [mod]
    for alias in node.names:
        sub = f"{mod}.{alias.name}"
        if sub in known:
            out.append(sub)  # a submodule: from . import viz
        else:
            owner = _defining_module(mod, alias.name, resolve and mod.startswith(PKG))
            out += [mod] if node.module is None else []
            out += [owner] if owner and owner != mod else []
    return list(dict.fromkeys(out))


def aliases(root: Path, package: str) -> dict[str, str]:
    """Alias module -> the module it stands for: a module that sets ``sys.modules[__name__]`` to a module
    it imported (``from .studies import ablate as _m`` ... ``sys.modules[__name__] = _m``)."""
    known = module_names(root, package)
    out = {}
    for module, path in known.items():
        text = path.read_text()
        if "sys.modules[__name__]" not in text:
            continue
        body = ast.parse(text, filename=str(path)).body
        bound = {}
        for node in body:
            if isinstance(node, ast.Import):
                bound.update({a.asname: a.name for a in node.names if a.asname})
            elif isinstance(node, ast.ImportFrom):
                base = _base_package(module, path, node.level) if node.level else ""
                mod = ".".join(p for p in (base, node.module or "") if p)
                bound.update({a.asname or a.name: f"{mod}.{a.name}" for a in node.names
                              if f"{mod}.{a.name}" in known})
        for node in body:
            if (isinstance(node, ast.Assign) and isinstance(node.value, ast.Name) and node.value.id in bound
                    and any(_is_own_sys_modules_entry(t) for t in node.targets)):
                out[module] = bound[node.value.id]
    return out


def _is_own_sys_modules_entry(node) -> bool:
    """``sys.modules[__name__]``."""
    return (isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Name)
            and node.slice.id == "__name__"
            and isinstance(node.value, ast.Attribute) and node.value.attr == "modules"
            and isinstance(node.value.value, ast.Name) and node.value.value.id == "sys")


def read_imports(root: Path, package: str, resolve: bool = True) -> list[Import]:
    """Every import statement of every module of the package, with its resolved targets."""
    known = module_names(root, package)
    found = []
    for module, path in known.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        stack = [(tree, False)]
        while stack:
            node, in_function = stack.pop()
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found += [Import(module, t, node.lineno, in_function)
                          for t in _targets(node, module, path, known, resolve)]
            inner = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            stack += [(child, inner) for child in ast.iter_child_nodes(node)]
    return found


def ours(name: str, package: str = PKG) -> bool:
    return name == package or name.startswith(package + ".")


def graph(imports: list[Import], package: str = PKG) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (a module importing itself is left out)."""
    g: dict[str, set[str]] = {}
    for imp in imports:
        g.setdefault(imp.source, set())
        if ours(imp.target, package) and imp.target != imp.source:
            g[imp.source].add(imp.target)
    return g


def without_aliases(g: dict[str, set[str]], alias: dict[str, str]) -> dict[str, set[str]]:
    """The graph with every import of an alias read as an import of its module, and the aliases left out.

    An alias's own statement imports its module (and that module's packages, which any import of
    the module loads anyway): the module under another name, not a further dependency.
    """
    return {m: {alias.get(t, t) for t in targets} - {m} for m, targets in g.items() if m not in alias}


# --------------------------------------------------------------------------- graph checks
def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """One closed path (first module repeated at the end) per strongly connected component of >1 module."""
    index, low, on_stack, stack, comps = {}, {}, set(), [], []

    def visit(v):  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(g.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(g):
        if v not in index:
            visit(v)
    return [_cycle_in(g, comp) for comp in comps]


def _cycle_in(g: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A closed path through the first module of a strongly connected component."""
    start = min(comp)
    back = _path(g, start, lambda n: start in g.get(n, ()), within=comp)
    return back + [start]


def _path(g: dict[str, set[str]], start: str, goal, within=None) -> list[str] | None:
    """Shortest import chain from ``start`` to the first module satisfying ``goal`` (breadth first)."""
    prev, queue = {start: None}, [start]
    for node in queue:
        if goal(node):
            chain = [node]
            while prev[chain[-1]] is not None:
                chain.append(prev[chain[-1]])
            return chain[::-1]
        for nxt in sorted(g.get(node, ())):
            if nxt not in prev and (within is None or nxt in within):
                prev[nxt] = node
                queue.append(nxt)
    return None


def in_layer(module: str, layer: str) -> bool:
    return module == layer or module.startswith(layer + ".")


def forbidden_paths(g, imports, layer: str, banned: tuple, matplotlib: bool) -> list[str]:
    """Import chains from a module of ``layer`` to a banned module of ours (or to matplotlib)."""
    external = {}
    for imp in imports:
        external.setdefault(imp.source, set()).add(imp.target)
    bad = [f"{PKG}.{b}" for b in banned]
    out = []
    for module in sorted(m for m in g if in_layer(m, layer)):
        chain = _path(g, module, lambda n: any(in_layer(n, b) for b in bad))
        if chain:
            out.append(" -> ".join(chain))
        if matplotlib:
            chain = _path(g, module, lambda n: any(t.split(".")[0] == "matplotlib"
                                                   for t in external.get(n, ())))
            if chain:
                out.append(" -> ".join(chain) + " -> matplotlib")
    return out


def relative_name(module: str, package: str = PKG) -> str:
    """``v2xwam_lite.data.pcd`` -> ``data.pcd``; the package itself -> ``__init__``."""
    return ROOT_MODULE if module == package else module[len(package) + 1:]


def layer_of(module: str, layers=LAYERS, package: str = PKG) -> int | None:
    """1-based layer of a module: the layer of the longest entry that names it or a package above it."""
    rel = relative_name(module, package)
    best = None
    for number, names in enumerate(layers, start=1):
        for name in names:
            if rel == name or (name != ROOT_MODULE and rel.startswith(name + ".")):
                if best is None or len(name) > len(best[1]):
                    best = (number, name)
    return None if best is None else best[0]


def upward_imports(g: dict[str, set[str]], imports: list[Import], layers=LAYERS, package: str = PKG,
                   alias: dict | None = None) -> list[str]:
    """``source:line (layer a) imports target (layer b)`` for every import of a higher layer's module."""
    alias = alias or {}
    lines = {}
    for imp in imports:
        lines.setdefault((imp.source, alias.get(imp.target, imp.target)), imp.line)
    out = []
    for source in sorted(g):
        for target in sorted(g[source]):
            a, b = layer_of(source, layers, package), layer_of(target, layers, package)
            if a is not None and b is not None and b > a:
                line = lines.get((source, target), "?")
                out.append(f"{source}:{line} (layer {a}) imports {target} (layer {b})")
    return out


def document_layers(text: str) -> list[tuple[int, tuple[str, ...]]]:
    """The layer table of docs/DESIGN.md section 2.1: (layer, module names as LAYERS spells them) per row.

    A row reads ``| 2 | `__init__`, `data/`, `model/` |``: a folder is a package (``data/`` -> ``data``),
    a path a dotted name (``model/kernels`` -> ``model.kernels``).
    """
    start = text.index("\n### 2.1 ")
    end = re.search(r"\n#{1,3} ", text[start + 1:])
    section = text[start: start + 1 + end.start()] if end else text[start:]
    rows = []
    for m in re.finditer(r"^\| *(\d+) *\|([^|]*)\|", section, flags=re.M):
        names = tuple(n.removesuffix(".py").rstrip("/").replace("/", ".")
                      for n in re.findall(r"`([^`]+)`", m.group(2)))
        rows.append((int(m.group(1)), names))
    return rows


# --------------------------------------------------------------------------- the package
@pytest.fixture(scope="module")
def package_imports():
    return read_imports(ROOT, PKG)


@pytest.fixture(scope="module")
def package_aliases():
    return aliases(ROOT, PKG)


@pytest.fixture(scope="module")
def package_graph(package_imports, package_aliases):
    return without_aliases(graph(package_imports), package_aliases)


def test_the_import_graph_has_no_cycle(package_graph):
    found = cycles(package_graph)
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_the_old_module_paths_are_aliases_of_the_studies(package_aliases):
    assert package_aliases == {f"{PKG}.{name}": f"{PKG}.studies.{name}"
                                  for name in ("ablate", "diagnostics", "faults")}


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_imports_only_what_is_below_it(package_imports, package_graph, layer):
    bad = forbidden_paths(package_graph, package_imports, layer, FORBIDDEN[layer],
                          matplotlib=layer in NO_MATPLOTLIB)
    assert not bad, f"{layer} must not import {', '.join(FORBIDDEN[layer])}" + (
        " or matplotlib" if layer in NO_MATPLOTLIB else "") + ":\n" + "\n".join(bad)


@pytest.mark.parametrize("module", sorted(BASE))
def test_base_modules_import_nothing_above_config(package_imports, module):
    if module not in module_names(ROOT, PKG):
        pytest.skip(f"{module} does not exist")
    bad = sorted({f"{i.source}:{i.line} imports {i.target}" for i in package_imports
                  if i.source == module and ours(i.target) and i.target not in BASE[module]})
    allowed = ", ".join(BASE[module]) or "nothing of ours"
    assert not bad, f"{module} may import {allowed}:\n" + "\n".join(bad)


@pytest.mark.parametrize("scoring", sorted(SCORING))
def test_losses_and_metrics_import_only_what_the_design_document_names(package_graph, scoring):
    allowed = [f"{PKG}.{name}" for name in SCORING[scoring]] + [scoring]
    bad = sorted(f"{m} imports {t}" for m in package_graph if in_layer(m, scoring) for t in package_graph[m]
                 if not any(in_layer(t, a) for a in allowed))
    assert not bad, f"{scoring} may import {', '.join(SCORING[scoring])}:\n" + "\n".join(bad)


def test_every_module_has_a_layer_and_every_layer_name_a_module(package_aliases):
    modules = [m for m in module_names(ROOT, PKG) if m not in package_aliases]
    unplaced = sorted(m for m in modules if layer_of(m) is None)
    assert not unplaced, "modules without a layer (docs/DESIGN.md section 2.1):\n" + "\n".join(unplaced)
    rels = {relative_name(m) for m in modules}
    stale = sorted(name for names in LAYERS for name in names
                   if name not in rels and not any(r.startswith(name + ".") for r in rels))
    assert not stale, f"layer entries that name no module: {stale}"


def test_modules_import_only_their_own_layer_or_below(package_imports, package_graph, package_aliases):
    bad = upward_imports(package_graph, package_imports, alias=package_aliases)
    assert not bad, "imports against the layer direction (docs/DESIGN.md section 2.1):\n" + "\n".join(bad)


def test_the_design_document_lists_the_layers_this_test_checks():
    rows = document_layers(DESIGN.read_text(encoding="utf-8"))
    assert [number for number, _ in rows] == list(range(1, len(LAYERS) + 1)), rows
    for (number, named), names in zip(rows, LAYERS):
        assert sorted(named) == sorted(names), (
            f"layer {number}: docs/DESIGN.md lists {named}, this test {names}")


def test_no_module_is_longer_than_the_limit():
    lengths = {m: len(p.read_text().splitlines()) for m, p in module_names(ROOT, PKG).items()}
    over = sorted(f"{m}: {n} lines" for m, n in lengths.items() if n > MAX_LINES)
    assert not over, f"modules over {MAX_LINES} lines (split each into a package):\n" + "\n".join(over)


def test_modules_of_ours_are_imported_at_module_level(package_imports):
    bad = sorted({f"{i.source}:{i.line} imports {i.target} inside a function" for i in package_imports
                  if i.in_function and ours(i.target) and i.source not in FUNCTION_IMPORTS_ALLOWED})
    assert not bad, "imports of v2xwam_lite modules belong at module level:\n" + "\n".join(bad)


# --------------------------------------------------------------------------- the checker itself
def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_checker_resolves_relative_imports_and_finds_a_cycle_and_a_function_import(tmp_path):
    _write(tmp_path, {"__init__.py": "", "a.py": "from .sub import b\n", "sub/__init__.py": "",
                      "sub/b.py": "def f():\n    from ..c import g\n",
                      "c.py": "from . import a\nimport os\n"})
    imports = read_imports(tmp_path, PKG, resolve=False)
    g = graph(imports)
    assert g[f"{PKG}.a"] == {f"{PKG}.sub", f"{PKG}.sub.b"}
    assert g[f"{PKG}.sub.b"] == {f"{PKG}.c"} and g[f"{PKG}.c"] == {f"{PKG}.a"}
    assert cycles(g) == [[f"{PKG}.a", f"{PKG}.sub.b", f"{PKG}.c", f"{PKG}.a"]]
    inside = [(i.source, i.target) for i in imports if i.in_function]
    assert inside == [(f"{PKG}.sub.b", f"{PKG}.c")]


def test_checker_reports_a_forbidden_import_through_another_module(tmp_path):
    _write(tmp_path, {"__init__.py": "", "data/__init__.py": "", "data/x.py": "from .. import helpers\n",
                      "helpers.py": "from .model import net\n", "model/__init__.py": "",
                      "model/net.py": "import matplotlib.pyplot as plt\n"})
    imports = read_imports(tmp_path, PKG, resolve=False)
    g = graph(imports)
    assert forbidden_paths(g, imports, f"{PKG}.data", ("model",), matplotlib=True) == [
        f"{PKG}.data.x -> {PKG}.helpers -> {PKG}.model",
        f"{PKG}.data.x -> {PKG}.helpers -> {PKG}.model.net -> matplotlib"]
    assert cycles(g) == []


def test_checker_reads_an_alias_as_its_module_and_still_finds_a_cycle_through_it(tmp_path):
    files = {"__init__.py": "",
             "old.py": "import sys\n\nfrom .new import mod as _m\n\nsys.modules[__name__] = _m\n",
             "new/__init__.py": "", "new/mod.py": "import os\n", "user.py": "from .old import f\n"}
    _write(tmp_path, files)
    alias = aliases(tmp_path, PKG)
    assert alias == {f"{PKG}.old": f"{PKG}.new.mod"}
    g = without_aliases(graph(read_imports(tmp_path, PKG, resolve=False)), alias)
    assert f"{PKG}.old" not in g and g[f"{PKG}.user"] == {f"{PKG}.new.mod"}
    assert cycles(g) == []                                   # the alias importing its module is no cycle
    _write(tmp_path, {"new/mod.py": "from .. import user\n"})
    g = without_aliases(graph(read_imports(tmp_path, PKG, resolve=False)), alias)
    assert cycles(g) == [[f"{PKG}.new.mod", f"{PKG}.user", f"{PKG}.new.mod"]]


def test_checker_places_modules_by_their_longest_entry_and_reports_an_upward_import(tmp_path):
    _write(tmp_path, {"__init__.py": "", "base.py": "from .top import run\n", "pkg/__init__.py": "",
                      "pkg/low.py": "from .. import base\n", "pkg/high.py": "from . import low\n",
                      "top.py": "from .pkg import high\n"})
    layers = (("base", "pkg.low"), ("pkg", ROOT_MODULE), ("top",))
    assert [layer_of(f"{PKG}.{m}", layers) for m in ("base", "pkg.low", "pkg.high", "pkg", "top")] == [
        1, 1, 2, 2, 3]
    assert layer_of(PKG, layers) == 2 and layer_of(f"{PKG}.other", layers) is None
    imports = read_imports(tmp_path, PKG, resolve=False)
    assert upward_imports(graph(imports), imports, layers) == [
        f"{PKG}.base:1 (layer 1) imports {PKG}.top (layer 3)"]


def test_checker_reads_the_layer_table_of_the_design_document():
    text = ("## 2. Layout\n\n### 2.1 Import direction\n\nProse naming `cli`.\n\n| layer | modules |\n"
            "| --- | --- |\n| 1 | `config`, `model/kernels` |\n"
            "| 2 | `__init__`, `data/`, `studies/diagnostics.py` |\n"
            "\n## 3. Frames\n\n| 3 | `not_read` |\n")
    assert document_layers(text) == [(1, ("config", "model.kernels")),
                                      (2, ("__init__", "data", "studies.diagnostics"))]
