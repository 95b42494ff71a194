"""The package's import graph: no cycles, and no module imports a layer above its own.

Read with the standard library's ``ast`` from the source files (lazy imports inside functions
count too), so the test needs nothing to be importable.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "momp_opt"

# Lowest first: the paper's structure, models -> estimator -> objectives and criteria -> planners ->
# mission loop -> study engine -> figures and report -> command line.
LAYERS: list[tuple[str, ...]] = [
    ("process", "io", "registry", "_linalg_kernels"),
    ("config",),
    ("models",),
    ("estimation",),
    ("belief", "symbolic"),
    ("objectives", "criteria", "_criteria_kernels"),
    ("strategies",),
    ("solvers",),
    ("mission",),
    ("study",),
    ("plots",),
    ("report",),
    ("studies",),
    ("cli",),
]
RANK = {unit: i for i, units in enumerate(LAYERS) for unit in units}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imports_of(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """momp_opt modules that ``path`` imports (a ``from pkg import sub`` counts as ``pkg.sub``)."""
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                mod = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t.startswith("momp_opt") and t != name:
                found.add(t)
    return found


def unit_of(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def graph() -> dict[str, set[str]]:
    modules = all_modules()
    return {name: imports_of(path, name, modules) for name, path in modules.items()}


def test_every_module_has_a_layer():
    units = {unit_of(m) for m in all_modules()} - {""}
    assert units <= set(RANK), f"modules without a layer: {sorted(units - set(RANK))}"


def test_no_module_imports_a_layer_above_its_own():
    upward = []
    for name, deps in graph().items():
        if name == "momp_opt":  # the package root only re-exports, lazily
            continue
        for dep in deps:
            if dep == "momp_opt":  # the root holds only __version__ and lazy re-exports
                continue
            if RANK[unit_of(dep)] > RANK[unit_of(name)]:
                upward.append((name, dep))
    assert not upward, "upward imports:\n" + "\n".join(f"  {a} -> {b}" for a, b in sorted(upward))


def test_import_graph_has_no_cycles():
    g = graph()
    g.pop("momp_opt", None)
    for deps in g.values():
        deps.discard("momp_opt")
    # a package's __init__ re-exports its submodules; a submodule reaching its package for a sibling
    # is resolved to the sibling above, so package -> submodule edges cannot close a circle alone
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(g.get(n, ())):
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles:\n" + "\n".join("  " + " -> ".join(c) for c in cycles)


def test_importing_the_package_has_no_side_effects():
    import subprocess
    import sys

    code = ("import os, sys; before = dict(os.environ); import momp_opt; "
            "assert 'numpy' not in sys.modules, 'numpy imported'; "
            "assert dict(os.environ) == before, 'environment changed'; "
            "from momp_opt import run_mission; assert callable(run_mission)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


REMOVED_SHIMS = ("simulation", "lockstep", "montecarlo", "sweep")


def test_the_old_top_level_reexports_are_gone():
    """momp_opt.simulation, .lockstep, .montecarlo and .sweep re-exported momp_opt.mission and
    momp_opt.study under paths no released version had; they are removed, and nothing imports them."""
    for name in REMOVED_SHIMS:
        assert not (PACKAGE / f"{name}.py").exists(), name
    root = PACKAGE.parent
    for path in [*PACKAGE.rglob("*.py"), *(root / "tests").rglob("*.py"), *(root / "studies").rglob("*.py"),
                 *(root / "benchmarks").rglob("*.py"), *(root / "examples").rglob("*.py")]:
        text = path.read_text()
        for name in REMOVED_SHIMS:
            for form in (f"from momp_opt.{name} import", f"import momp_opt.{name}\n", f"from momp_opt import {name}\n"):
                assert form not in text, (path.name, form)
