"""The packages' structure: small interfaces, no private names across modules, no import cycles,
modules a reader can hold, and the control steps written once (both backends run one source)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("panda_ilc_env", "safety_filter", "agents")
MAX_PARAMETERS = 12
"""A function's parameters (self excluded), keyword-only included."""
MAX_CONSTRUCTOR_OPTIONS = 30
"""A constructor that takes keyword options may take this many in all."""
MAX_LINES = 800


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).glob("*.py")):
            out[pkg if path.stem == "__init__" else f"{pkg}.{path.stem}"] = path
    return out


MODULES = _modules()


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _imports(name: str, tree: ast.Module) -> list[tuple[str, list[str]]]:
    """(module imported, names taken) for every import of a project module, at any depth."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            if node.module.split(".")[0] in PACKAGES:
                out.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names if a.name.split(".")[0] in PACKAGES]
    return out


@pytest.mark.parametrize("name", sorted(MODULES))
def test_functions_take_few_parameters(name: str) -> None:
    for node in ast.walk(_tree(MODULES[name])):
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        a = node.args
        positional = [x.arg for x in a.posonlyargs + a.args if x.arg not in ("self", "cls")]
        total = len(positional) + len(a.kwonlyargs)
        if node.name == "__init__" and len(positional) <= MAX_PARAMETERS:
            assert total <= MAX_CONSTRUCTOR_OPTIONS, (name, node.name, total)
        else:
            assert total <= MAX_PARAMETERS, (name, node.name, total)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_private_names_cross_modules(name: str) -> None:
    for module, names in _imports(name, _tree(MODULES[name])):
        private = [n for n in names if n.startswith("_")]
        assert not private, f"{name} imports {private} from {module}"


def test_no_import_cycles_between_modules() -> None:
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        deps = set()
        for module, names in _imports(name, _tree(path)):
            # "from pkg import mod" imports the module pkg.mod, else the package itself
            subs = [f"{module}.{n}" for n in names if f"{module}.{n}" in MODULES]
            deps |= set(subs) or {module}
        graph[name] = {d for d in deps if d in MODULES and d != name}

    def cycle_from(start: str) -> list[str] | None:
        stack, seen = [(start, [start])], set()
        while stack:
            node, path = stack.pop()
            for nxt in graph[node]:
                if nxt == start:
                    return [*path, start]
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, [*path, nxt]))
        return None

    cycles = [c for c in map(cycle_from, graph) if c]
    assert not cycles, cycles[0]


@pytest.mark.parametrize("name", sorted(MODULES))
def test_modules_stay_readable(name: str) -> None:
    lines = MODULES[name].read_text().count("\n")
    assert lines <= MAX_LINES, f"{name}: {lines} lines"


@pytest.mark.parametrize(
    ("module", "function"),
    [
        ("safety_filter.step", "filter_step"),
        ("safety_filter.step", "observe"),
        ("safety_filter.step", "filter_rows"),
        ("safety_filter.step", "filter_commit"),
        ("safety_filter.step", "row_plan"),
        ("panda_ilc_env.steps", "apply_input"),
        ("panda_ilc_env.steps", "record_sample"),
        ("agents.law", "law_input"),
        ("safety_filter.paper_step", "paper_step"),
    ],
)
def test_the_compiled_step_is_the_python_steps_own_code(module: str, function: str) -> None:
    """The compiled backend compiles the very code object the Python backend runs."""
    pytest.importorskip("numba", reason="the compiled backend needs the extra panda-ilc[fast]")
    from safety_filter.compilation import compiled

    f = getattr(importlib.import_module(module), function)
    assert compiled(f).py_func.__code__ is f.__code__
