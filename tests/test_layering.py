"""The import direction of design.md: allocation/ and control/ import none of our other
packages, sim/ only control/, and nothing imports app/ but app/ itself."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"allocation", "control", "sim", "app", "scenarios"}
ALLOWED = {
    "allocation": set(),
    "control": set(),
    "sim": {"control"},
    "scenarios": set(),
    "app": {"allocation", "control", "sim", "scenarios"},
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & OURS


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_follow_the_layering(package: str) -> None:
    """Every module of ``package`` imports only itself and the packages below it."""
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package} has no modules"
    bad = {
        str(f.relative_to(ROOT)): sorted(_imports(f) - ALLOWED[package] - {package})
        for f in files
    }
    assert {k: v for k, v in bad.items() if v} == {}


def _optional(tree: ast.AST) -> set[int]:
    """Ids of the import nodes inside a ``try`` that catches ImportError: an
    optional accelerator the module runs without."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Try):
            continue
        caught = [ast.unparse(h.type) for h in node.handlers if h.type is not None]
        if any("ImportError" in c or "ModuleNotFoundError" in c for c in caught):
            for inner in node.body:
                out.update(id(n) for n in ast.walk(inner))
    return out


def test_pure_libraries_need_only_numeric_packages() -> None:
    """allocation/ and control/ import no third party but numpy, scipy and osqp,
    except an optional accelerator imported where its absence is caught."""
    allowed_third_party = {"numpy", "scipy", "osqp"}
    import sys

    stdlib = set(sys.stdlib_module_names)
    for package in ("allocation", "control"):
        for f in (ROOT / package).rglob("*.py"):
            tree = ast.parse(f.read_text(encoding="utf-8"))
            optional = _optional(tree)
            for node in ast.walk(tree):
                if id(node) in optional:
                    continue
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name.split(".")[0] for a in node.names]
                elif (
                    isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                ):
                    names = [node.module.split(".")[0]]
                for name in names:
                    assert name in stdlib | allowed_third_party | {package}, (f, name)


def _package_imports(path: Path, package: str) -> set[str]:
    """Modules of ``package`` (dotted) that ``path`` imports."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == package:
                found.update(f"{package}.{a.name}" for a in node.names)
            elif node.module.startswith(package + "."):
                found.add(node.module)
    return found


def test_executor_behaviours_do_not_import_the_executor_back() -> None:
    """sim/executor/'s modules form no import circle, and only the package's
    ``__init__`` imports ``core``, where the Executor lives."""
    pkg = ROOT / "sim" / "executor"
    graph = {
        f"sim.executor.{f.stem}": _package_imports(f, "sim.executor")
        for f in pkg.glob("*.py")
        if f.stem != "__init__"
    }
    assert {m for m, deps in graph.items() if "sim.executor.core" in deps} == set()
    done: set[str] = set()

    def visit(module: str, trail: tuple[str, ...]) -> None:
        assert module not in trail, " -> ".join((*trail, module))
        if module in done:
            return
        for dep in graph.get(module, ()):
            visit(dep, (*trail, module))
        done.add(module)

    for module in graph:
        visit(module, ())


def _module_graph() -> dict[str, set[str]]:
    """Each of our modules (a package as its ``__init__``) and the modules of ours
    it imports, TYPE_CHECKING ones too; ``from a.b import c`` names ``a.b.c`` when
    that is a module, else ``a.b``. A parent package imported on the way to its
    module is not counted, as import-linter does not count it."""
    files = {
        ".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
        for top in sorted(OURS)
        for f in (ROOT / top).rglob("*.py")
    }
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name in files)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in files:
                        deps.add(sub)
                    elif node.module in files:
                        deps.add(node.module)
        graph[module] = deps - {module}
    return graph


def test_no_import_circle_anywhere() -> None:
    """The import graph of our modules is a DAG: a circle (allocation.cost and
    allocation.energy importing each other was one) names its modules."""
    graph = _module_graph()
    assert "allocation.energy" in graph["allocation.cost"]  # the graph sees imports
    done: set[str] = set()

    def visit(module: str, trail: tuple[str, ...]) -> None:
        assert module not in trail, " -> ".join((*trail[trail.index(module) :], module))
        if module in done:
            return
        for dep in sorted(graph.get(module, ())):
            visit(dep, (*trail, module))
        done.add(module)

    for module in sorted(graph):
        visit(module, ())


def test_every_package_is_installed() -> None:
    """pyproject.toml lists packages by name: a new sub-package missing there would
    import in the editable test install but not from ``pip install .``."""
    import tomllib

    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
            "packages"
        ]
    )
    found = {
        ".".join(init.parent.relative_to(ROOT).parts)
        for top in sorted(OURS | {"migrations"})
        for init in (ROOT / top).rglob("__init__.py")
    }
    assert found - listed == set()


def test_the_service_layer_speaks_no_http() -> None:
    """app/service.py raises the project's own errors (app/errors.py) and
    app/api/errors.py alone maps them to HTTP: neither imports FastAPI."""
    for name in ("service.py", "errors.py"):
        tree = ast.parse((ROOT / "app" / name).read_text(encoding="utf-8"))
        mods = {
            (n.module or "").split(".")[0]
            for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom)
        } | {
            a.name.split(".")[0]
            for n in ast.walk(tree)
            if isinstance(n, ast.Import)
            for a in n.names
        }
        assert not mods & {"fastapi", "starlette"}, name


def test_traffic_algorithms_import_nothing_of_the_executor() -> None:
    """``sim/traffic/`` (PIBT, the space-time planner, the dependency graph) is pure
    of the executor; only ``sim/executor/traffic.py`` binds it to the run state."""
    bad = {
        f.name: sorted(_package_imports(f, "sim.executor"))
        for f in sorted((ROOT / "sim" / "traffic").glob("*.py"))
    }
    assert {k: v for k, v in bad.items() if v} == {}


def test_the_vda5050_protocol_imports_nothing_else_of_ours() -> None:
    """app/vda5050/ is the protocol, kept pure: it imports no module of ours but
    its own (the driver that wires it in sits beside it, in app/drivers.py)."""
    pkg = ROOT / "app" / "vda5050"
    bad = {}
    for f in sorted(pkg.rglob("*.py")):
        tree = ast.parse(f.read_text(encoding="utf-8"))
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module)
        ours = {m for m in found if m.split(".")[0] in OURS}
        outside = {m for m in ours if not m.startswith("app.vda5050")}
        if outside:
            bad[f.name] = sorted(outside)
    assert bad == {}
