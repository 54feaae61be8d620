"""The package's layers: the learned part (scr) and the classical geometry (sfm) import only the shared
layer (common, io), never each other; no import cycles; no module imports another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("ace0_core", "ace0_nerfstudio", "benchmark")


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            parts = path.relative_to(REPO).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, imported names) of every `import` / `from ... import` in the file, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, [alias.name for alias in node.names]))
        elif isinstance(node, ast.Import):
            out.extend((alias.name, []) for alias in node.names)
    return out


def _internal(module: str, modules: dict[str, Path]) -> str | None:
    while module and module not in modules:
        module = module.rpartition(".")[0]
    return module or None


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        targets = set()
        for module, names in _imports(path):
            for candidate in [f"{module}.{n}" for n in names] + [module]:
                target = _internal(candidate, modules)
                if target and target != name:
                    targets.add(target)
                    break
        graph[name] = targets
    return graph


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if parts[0] == "ace0_core" and len(parts) > 2 else parts[0] if parts[0] != "ace0_core" else "loop"


def test_the_learned_part_and_the_geometry_import_only_the_shared_layer():
    allowed = {
        "common": {"common", "io"},
        "io": {"common", "io"},
        "scr": {"common", "io", "scr"},
        "sfm": {"common", "io", "sfm"},
    }
    wrong = [
        (a, b)
        for a, targets in _graph().items()
        for b in targets
        if _layer(a) in allowed and _layer(b) not in allowed[_layer(a)]
    ]
    assert not wrong, f"layer violations: {wrong}"


def test_the_engine_never_imports_nerfstudio_or_the_benchmark():
    for name, path in _modules().items():
        if name.startswith("ace0_core"):
            for module, _ in _imports(path):
                assert not module.startswith(("nerfstudio", "ace0_nerfstudio", "benchmark")), (name, module)


def test_there_are_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(nxt) :] + [nxt]))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])


def test_no_module_imports_another_modules_private_names():
    modules = _modules()
    private = [
        (name, module, n)
        for name, path in modules.items()
        for module, names in _imports(path)
        if _internal(module, modules)
        for n in names
        if n.startswith("_") and not n.startswith("__")
    ]
    assert not private, f"private names imported across modules: {private}"
