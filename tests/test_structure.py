"""The package's structure, checked from its source (issue 21's code targets).

* no import circle between the package's modules (module-level imports; an import
  inside a function is counted too, so a circle cannot hide in one; an import for the
  type checker only, under ``if TYPE_CHECKING:``, is not an import at run time);
* no module imports another module's private names (``from .x import _y``);
* no function takes more than 20 parameters;
* :func:`dsmc_pin.simulation.simulate_batch` is at most 60 lines (its cyclomatic
  complexity is ruff's C901 rule, max 15 for every function: tests/test_lint.py).
"""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import dsmc_pin
from dsmc_pin import simulation

PACKAGE = Path(dsmc_pin.__file__).resolve().parent


def _modules() -> dict[str, ast.Module]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return out


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(mods: dict[str, ast.Module]):
    """module -> {imported package module: [names]} for every import statement."""
    edges: dict[str, dict[str, list[str]]] = {}
    for name, tree in mods.items():
        is_pkg = (PACKAGE.parent / name.replace(".", "/") / "__init__.py").exists()
        dep: dict[str, list[str]] = {}
        typing_only = {id(n) for stmt in ast.walk(tree) if isinstance(stmt, ast.If)
                       and "TYPE_CHECKING" in ast.unparse(stmt.test) for n in ast.walk(stmt)}
        for node in ast.walk(tree):
            if id(node) in typing_only:       # imports for the type checker only: not at run time
                continue
            if isinstance(node, ast.ImportFrom):
                target = _resolve(name, node, is_pkg)
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    dep.setdefault(sub if sub in mods else target, []).append(alias.name)
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    dep.setdefault(alias.name, []).append("*")
        edges[name] = {k: v for k, v in dep.items() if k in mods and k != name}
    return edges


def test_no_import_circles():
    mods = _modules()
    edges = _imports(mods)
    # the package face (dsmc_pin/__init__.py, a subpackage's __init__) imports its parts:
    # an arrow into a package's __init__ from inside it is the way Python resolves
    # ``from . import x``, not a circle of the design
    graph = {m: {d for d in deps if not (m.startswith(d + ".") and d in mods)} for m, deps in edges.items()}
    state: dict[str, int] = {}
    circles = []

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                circles.append(stack[stack.index(d):] + [d])
            elif state.get(d) is None:
                visit(d, stack)
        stack.pop()
        state[m] = 2
    for m in sorted(graph):
        if state.get(m) is None:
            visit(m, [])
    assert not circles, "import circles: " + "; ".join(" -> ".join(c) for c in circles)


def test_no_module_imports_another_modules_private_names():
    mods = _modules()
    found = []
    for m, deps in _imports(mods).items():
        for d, names in deps.items():
            private = [x for x in names if x.startswith("_") and not x.startswith("__")]
            if private:
                found.append(f"{m} imports {', '.join(private)} from {d}")
    assert not found, found


def test_no_function_takes_more_than_twenty_parameters():
    too_many = []
    for name, tree in _modules().items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                count = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg)
                if count > 20:
                    too_many.append(f"{name}.{node.name}: {count}")
    assert not too_many, too_many


def test_simulate_batch_is_short():
    lines = inspect.getsource(inspect.unwrap(simulation.simulate_batch)).splitlines()
    assert len(lines) <= 60, len(lines)
