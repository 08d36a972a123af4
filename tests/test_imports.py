"""The import graph of v2xwam_lite: no cycle, the layer directions of DESIGN.md, module-level imports.

Every ``import`` statement of the package (module level and inside functions, relative ones
resolved) is read with ``ast``. An edge A -> B means module A imports module B; a name imported
from a package (``from .data import SPDDataset``) also counts as an import of the module that
defines it (``v2xwam_lite.data.samples``), since the package loads that module to hand it over.
"""
from __future__ import annotations

import ast
import importlib
from dataclasses import dataclass
from pathlib import Path

import pytest

import v2xwam_lite

PKG = "v2xwam_lite"
ROOT = Path(v2xwam_lite.__file__).resolve().parent

# layer -> what it must not import, directly or through other modules of ours (DESIGN.md section 2)
FORBIDDEN = {
    f"{PKG}.data": ("model", "train", "evaluate", "checkpoint", "runtime", "losses", "viz", "widgets"),
    f"{PKG}.model": ("data", "train", "evaluate", "losses", "viz", "widgets"),
    f"{PKG}.metrics": ("model",),
}
NO_MATPLOTLIB = (f"{PKG}.data", f"{PKG}.model")
# the base layer: config imports nothing of ours; the batch contract and geometry only config
BASE = {f"{PKG}.config": (), f"{PKG}.contract": (f"{PKG}.config",), f"{PKG}.geometry": (f"{PKG}.config",)}
FUNCTION_IMPORTS_ALLOWED = (f"{PKG}.cli",)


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


# --------------------------------------------------------------------------- the package
@pytest.fixture(scope="module")
def package_imports():
    return read_imports(ROOT, PKG)


def test_the_import_graph_has_no_cycle(package_imports):
    found = cycles(graph(package_imports))
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_imports_only_what_is_below_it(package_imports, layer):
    bad = forbidden_paths(graph(package_imports), package_imports, layer, FORBIDDEN[layer],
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
