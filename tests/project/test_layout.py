"""The package's layout rules (docs/ARCHITECTURE.md): one way down from the commands to the
geometry, no import circle, small modules. Read from the source (every import, at module level
or inside a function), so a new import that breaks a rule fails here, not in a reviewer's head."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.helpers.paths import REPO

PACKAGE = REPO / "dvlo4d"
MAX_LINES = 450
MAX_TOP_LEVEL_MODULES = 8  # .py files directly under dvlo4d/, __init__.py included
LIT_MAX_LINES, LIT_MAX_METHOD_LINES = 250, 40  # training/lit.py


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    """``{module: the package modules it imports}``; ``from pkg import name`` counts as the
    submodule ``pkg.name`` where there is one, else as ``pkg``."""
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                candidates = [f"{base}.{alias.name}" for alias in node.names] + [base]
                candidates = [c for c in candidates[:-1] if c in modules] or [base]
            else:
                continue
            for target in candidates:
                while target not in modules and "." in target:
                    target = target.rpartition(".")[0]
                if target in modules and target != name:
                    targets.add(target)
        graph[name] = targets
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_checker_sees_a_circle_and_a_lazy_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    modules = _modules()
    imports = _imports(modules)
    # a function-local import counts: odometry imports the checkpoint loader inside a classmethod
    assert "dvlo4d.checkpoint" in imports["dvlo4d.odometry"]


def test_no_import_circle_inside_the_package():
    assert _cycles(_imports(_modules())) == []


def test_evaluation_and_the_network_do_not_reach_up_into_training_or_the_commands():
    imports = _imports(_modules())
    rules = {  # a layer never imports the layers above it
        "dvlo4d.evaluation": ("dvlo4d.training", "dvlo4d.cli", "dvlo4d.demo", "dvlo4d.benchmarks", "dvlo4d.study"),
        "dvlo4d.model": ("dvlo4d.data", "dvlo4d.training", "dvlo4d.evaluation", "dvlo4d.cli"),
        "dvlo4d.data": ("dvlo4d.model", "dvlo4d.training", "dvlo4d.evaluation", "dvlo4d.cli"),
        "dvlo4d.training": ("dvlo4d.cli", "dvlo4d.demo", "dvlo4d.benchmarks", "dvlo4d.study"),
        "dvlo4d.runtime": ("dvlo4d.data", "dvlo4d.model", "dvlo4d.training", "dvlo4d.evaluation", "dvlo4d.cli"),
    }
    broken = [
        f"{m} imports {t}"
        for layer, above in rules.items()
        for m, targets in imports.items()
        if m == layer or m.startswith(layer + ".")
        for t in targets
        if t.startswith(above)
    ]
    assert broken == []


def test_modules_are_small_and_few_at_the_top():
    long = {
        str(p.relative_to(PACKAGE.parent)): n
        for p in PACKAGE.rglob("*.py")
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert long == {}
    top = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(top) <= MAX_TOP_LEVEL_MODULES, top


def _long_functions(source: str, limit: int) -> dict[str, int]:
    """``{function or method: its lines}`` of those over ``limit`` lines, docstrings included."""
    return {
        node.name: n
        for node in ast.walk(ast.parse(source))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and (n := node.end_lineno - node.lineno + 1) > limit
    }


def test_the_lightning_module_is_short_with_short_methods():
    """The LightningModule reads like Section III-E: the step's parts (sub-clip groups, the
    optimizer step's helpers, validation, its report) live in their own modules."""
    source = (PACKAGE / "training" / "lit.py").read_text()
    assert len(source.splitlines()) <= LIT_MAX_LINES
    assert _long_functions(source, LIT_MAX_METHOD_LINES) == {}
    assert _long_functions("def f():\n" + "    x = 1\n" * 40, LIT_MAX_METHOD_LINES) == {"f": 41}


def _test_module_imports(source: str) -> list[str]:
    """The test modules (``test_*``) that a test file's source imports, absolutely or relatively."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module:
            if any(part.startswith("test_") for part in node.module.split(".")):
                found.append("." * node.level + node.module)
        elif isinstance(node, ast.ImportFrom) and node.level:  # from . import test_x
            found += ["." + a.name for a in node.names if a.name.startswith("test_")]
    return found


def test_tests_mirror_the_package_and_share_helpers_not_each_others_modules():
    tests = REPO / "tests"
    folders = sorted(p.name for p in tests.iterdir() if p.is_dir() and (p / "__init__.py").is_file())
    assert {"model", "data", "training", "evaluation", "cli", "helpers"} <= set(folders), folders
    assert not list(tests.glob("test_*.py")), "test modules belong in a sub-folder"
    crossing = {
        str(p.relative_to(tests)): got for p in tests.rglob("*.py") if (got := _test_module_imports(p.read_text()))
    }
    assert crossing == {}, "put what tests share in tests/helpers/"
    # the check can fail
    assert _test_module_imports("from tests.data.test_shards import make_kitti") == ["tests.data.test_shards"]
    assert _test_module_imports("from .test_training import TINY\nfrom . import test_x") == [
        ".test_training",
        ".test_x",
    ]
    assert _test_module_imports("from tests.helpers.kitti_files import make_kitti") == []
