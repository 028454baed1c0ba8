"""The house rules (docs/architecture.md), checked on the import graph.

* Stage packages rest on ``vpcalib.core``; imports point only downwards
  (:data:`ALLOWED`), core imports no stage, and no module imports itself
  back through a circle.
* No in-function import of a vpcalib module, except in ``vpcalib/cli`` where
  a command may defer a heavy stage that only one of its modes needs; such
  an import carries a ``# lazy:`` comment saying so.
"""
import ast
from pathlib import Path

import grimp
import pytest

PKG = Path(__file__).resolve().parent.parent / "vpcalib"

#: Which vpcalib packages each package may import (directly or not).
ALLOWED = {
    "core": set(),
    "photos": {"core"},
    "measure": {"core", "photos"},
    "annotate": {"core", "photos", "measure"},
    "calibration": {"core"},
    "sampling": {"core"},
    "posterior": {"core", "calibration", "sampling"},
    "motion": {"core", "photos"},
    "voicing": {"core", "photos", "motion"},
    "live": {"core", "photos", "motion"},
    "export": {"core", "photos", "motion"},
    "report": {"core", "photos", "calibration", "sampling", "posterior", "motion"},
    "demo": {"core", "photos", "measure", "calibration", "sampling", "posterior", "motion", "report"},
    "study": {"core", "photos", "measure", "calibration", "sampling", "posterior", "motion", "report",
              "demo", "voicing"},
    "cli": {"core", "photos", "measure", "annotate", "calibration", "sampling", "posterior", "motion",
            "report", "demo", "voicing", "live", "export", "study"},
}


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph("vpcalib")


def test_every_package_is_placed():
    found = {p.name for p in PKG.iterdir() if (p / "__init__.py").exists()}
    assert found == set(ALLOWED), found ^ set(ALLOWED)
    # nothing but the entry point and the version live beside the packages
    assert {p.name for p in PKG.glob("*.py")} == {"__init__.py", "__main__.py"}


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_imports_point_downwards(graph, pkg):
    bad = []
    for other in sorted(set(ALLOWED) - {pkg} - ALLOWED[pkg]):
        chain = graph.find_shortest_chain(importer=f"vpcalib.{pkg}", imported=f"vpcalib.{other}",
                                          as_packages=True)
        if chain:
            bad.append(" -> ".join(chain))
    assert not bad, "\n".join(bad)


def _cycles(graph) -> list:
    # Tarjan's strongly connected components over direct module imports.
    mods = sorted(m for m in graph.modules if m.startswith("vpcalib"))
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.find_modules_directly_imported_by(v):
            if not w.startswith("vpcalib"):
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for m in mods:
        if m not in index:
            visit(m)
    return out


def test_no_import_circles(graph):
    cycles = _cycles(graph)
    assert not cycles, cycles


def _in_function_imports(path: Path):
    src = path.read_text()
    lines = src.split("\n")
    for fn in ast.walk(ast.parse(src)):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                        and node.module.split(".")[0] == "vpcalib":
                    yield node.lineno, node.module, lines[node.lineno - 1]
                elif isinstance(node, ast.ImportFrom) and node.level > 0:
                    yield node.lineno, "." * node.level + (node.module or ""), lines[node.lineno - 1]
                elif isinstance(node, ast.Import) and any(a.name.split(".")[0] == "vpcalib"
                                                          for a in node.names):
                    yield node.lineno, node.names[0].name, lines[node.lineno - 1]


def test_no_in_function_imports_of_vpcalib():
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG.parent)
        for lineno, mod, text in _in_function_imports(path):
            allowed = rel.parts[1] == "cli" and "# lazy:" in text
            if not allowed:
                bad.append(f"{rel}:{lineno}: {mod}")
    assert not bad, "\n".join(bad)


def test_relative_imports_are_not_used():
    # one spelling of a module's name everywhere: vpcalib.core.energy, not ..energy
    bad = [f"{p.relative_to(PKG.parent)}:{n.lineno}" for p in sorted(PKG.rglob("*.py"))
           for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.ImportFrom) and n.level]
    assert not bad, bad


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_package_states_its_public_names(pkg):
    import importlib

    mod = importlib.import_module(f"vpcalib.{pkg}")
    assert mod.__doc__ and len(mod.__doc__.strip()) > 40, f"vpcalib.{pkg} has no docstring"
    assert isinstance(getattr(mod, "__all__", None), list) and mod.__all__, f"vpcalib.{pkg}.__all__"
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"vpcalib.{pkg}.{name}"
