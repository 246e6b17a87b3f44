"""The packages import one another without a cycle, function-level imports included: a cycle
hidden in a function is still two modules that cannot be read, tested or moved apart."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ml", "tasks", "flows")


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = path
    return modules


def _imported(node: ast.AST, package: str) -> list[str]:
    """The dotted names an import statement may refer to (``from a import b``: ``a.b`` and ``a``)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:
        parts = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join([*parts, *([base] if base else [])])
    return [base, *(f"{base}.{alias.name}" for alias in node.names)]


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports anywhere in its body (a package and its own
    modules are not edges: importing a package's ``__init__`` from inside it is no cycle)."""
    modules = _modules()

    def known(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            for target in map(known, _imported(node, package)):
                if target and not (target == name or name.startswith(target + ".")
                                   or target.startswith(name + ".")):
                    graph[name].add(target)
    return graph


def test_no_module_of_the_project_imports_itself_through_others():
    try:
        graphlib.TopologicalSorter(import_graph()).prepare()
    except graphlib.CycleError as err:
        raise AssertionError(f"import cycle: {' -> '.join(err.args[1])}") from None


def test_the_graph_sees_function_level_imports():
    graph = import_graph()
    # flows.learn_object imports flows.trainer inside a function only
    assert "flows.trainer" in graph["flows.learn_object"]
    assert "ml.config" in graph["flows.registration"]


def _layer(module: str) -> int:
    """0 the library, 1 its Prefect tasks, 2 the flows, 3 the process and the servers around them."""
    if module.startswith(("flows.app", "flows.ops")):
        return 3
    return {"ml": 0, "tasks": 1, "flows": 2}[module.split(".")[0]]


def test_each_layer_imports_only_the_layers_under_it():
    upward = [f"{module} imports {target}" for module, targets in import_graph().items()
              for target in targets if _layer(target) > _layer(module)]
    assert not upward, "\n".join(upward)
