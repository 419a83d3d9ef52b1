"""The shape of the tree, held as tests: imports run one way (docs/DESIGN.md), no function is long,
every public record and function says what it is.

The checks read the sources (``ast``), function-local imports included, so a lazy import cannot hide
an upward arrow or a loop between packages.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geot2v", "controlbench")

#: lowest first; a module may import its own layer and the layers below it, never one above
LAYERS = (
    (
        "records",
        [
            "geot2v",
            "geot2v.errors",
            "geot2v.config",
            "geot2v.check",
            "geot2v.registry",
            "geot2v.geometry",
            "geot2v.records",
            "geot2v.schema",
            "geot2v.clip",
            "geot2v.metrics",
            "geot2v.trajectory",
            "geot2v.families",
        ],
    ),
    (
        "io",
        ["geot2v.io", "geot2v.groundtruth", "geot2v.weights", "geot2v._pycolmap", "geot2v.figures"],
    ),
    ("backends", ["geot2v.camera", "geot2v.flow", "geot2v.splat"]),
    (
        "pipeline",
        ["geot2v.presets", "geot2v.protocols", "geot2v.runspec", "geot2v.stages", "geot2v.profile"],
    ),
    ("panel", ["geot2v.panel"]),
    ("report", ["geot2v.report"]),
    ("cli", ["geot2v.cli"]),
    ("controlbench", ["controlbench"]),
)
MAX_FUNCTION_LINES = 80


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def sources(root: Path = ROOT, packages=PACKAGES) -> dict[str, ast.Module]:
    """Every module of ``packages`` under ``root``, parsed."""
    return {
        module_name(f, root): ast.parse(f.read_text(), str(f))
        for pkg in packages
        for f in sorted((root / pkg).rglob("*.py"))
    }


def imports(tree: ast.Module, packages=PACKAGES) -> set[str]:
    """Every module of ``packages`` that ``tree`` imports, anywhere in it (``from a import b``:
    ``a.b`` too, which is a module when ``b`` is one)."""
    out = set()
    for n in ast.walk(tree):
        if (
            isinstance(n, ast.ImportFrom)
            and n.level == 0
            and n.module
            and n.module.split(".")[0] in packages
        ):
            out.add(n.module)
            out.update(f"{n.module}.{a.name}" for a in n.names)
        elif isinstance(n, ast.Import):
            out.update(a.name for a in n.names if a.name.split(".")[0] in packages)
    return out


def layer_of(module: str, layers=LAYERS) -> int:
    """The layer of ``module``: that of the longest prefix named in ``layers``."""
    best, where = -1, None
    for i, (_, names) in enumerate(layers):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, where = len(name), i
    if where is None:
        raise AssertionError(
            f"{module} is in no layer of tests/test_architecture.py: add it to LAYERS"
        )
    return where


def unit(module: str) -> str:
    """The package unit a module belongs to: ``geot2v.splat.train`` -> ``geot2v.splat``."""
    parts = module.split(".")
    return ".".join(parts[:2])


def upward_imports(mods: dict[str, ast.Module], layers=LAYERS) -> list[str]:
    """``"a -> b (layer x above layer y)"`` for every import of a higher layer."""
    bad = []
    for name, tree in mods.items():
        here = layer_of(name, layers)
        for target in sorted(t for t in imports(tree) if t in mods):
            there = layer_of(target, layers)
            if there > here:
                bad.append(f"{name} -> {target} ({layers[there][0]} above {layers[here][0]})")
    return bad


def unit_cycles(mods: dict[str, ast.Module]) -> list[list[str]]:
    """Loops in the graph of package units (a unit importing itself is fine)."""
    graph: dict[str, set[str]] = {}
    for name, tree in mods.items():
        graph.setdefault(unit(name), set()).update(
            unit(t) for t in imports(tree) if t in mods and unit(t) != unit(name)
        )
    cycles, state = [], {}

    def visit(u, stack):
        state[u] = 1
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                cycles.append(stack[stack.index(v) :] + [v])
            elif v not in state:
                visit(v, stack + [v])
        state[u] = 2

    for u in sorted(graph):
        if u not in state:
            visit(u, [u])
    return cycles


def test_imports_run_one_way():
    assert upward_imports(sources()) == []


def test_no_loops_between_packages():
    # the package root (geot2v/__init__: the version) is a leaf, imported from anywhere
    assert [c for c in unit_cycles(sources()) if "geot2v" not in c] == []


def test_the_import_check_finds_an_upward_import(tmp_path):
    """The check is not vacuous: a metric that imports the report is named."""
    (tmp_path / "geot2v" / "metrics").mkdir(parents=True)
    (tmp_path / "geot2v" / "report").mkdir()
    for f in ("__init__.py", "metrics/__init__.py", "report/__init__.py", "report/build.py"):
        (tmp_path / "geot2v" / f).write_text("")
    (tmp_path / "geot2v" / "metrics" / "flow.py").write_text(
        "def f():\n    from geot2v.report.build import x\n"
    )
    mods = sources(tmp_path, ("geot2v",))
    assert upward_imports(mods) == [
        "geot2v.metrics.flow -> geot2v.report.build (report above records)"
    ]
    (tmp_path / "geot2v" / "report" / "build.py").write_text("import geot2v.metrics.flow\n")
    assert ["geot2v.metrics", "geot2v.report", "geot2v.metrics"] in unit_cycles(
        sources(tmp_path, ("geot2v",))
    )


def _functions(tree):
    for n in ast.walk(tree):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield n


def test_no_long_functions():
    long = [
        f"{m}:{f.lineno} {f.name} ({f.end_lineno - f.lineno + 1} lines)"
        for m, tree in sources().items()
        for f in _functions(tree)
        if f.end_lineno - f.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert long == []


def public_definitions(tree: ast.Module):
    """Module-level public functions and classes, and the public methods of public classes."""
    for n in tree.body:
        if isinstance(n, (ast.FunctionDef, ast.ClassDef)) and not n.name.startswith("_"):
            yield n.name, n
            if isinstance(n, ast.ClassDef):
                for m in n.body:
                    if isinstance(m, ast.FunctionDef) and not m.name.startswith("_"):
                        yield f"{n.name}.{m.name}", m


@pytest.mark.parametrize("package", PACKAGES)
def test_public_definitions_have_docstrings(package):
    missing = [
        f"{m}.{name}"
        for m, tree in sources(packages=(package,)).items()
        for name, node in public_definitions(tree)
        if not ast.get_docstring(node)
    ]
    assert missing == []
