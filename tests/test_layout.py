"""The package's layout rules (ARCHITECTURE.md), read from the source with `ast`:

- imports run one way, bottom up: maps -> planning -> world -> learning -> config -> records ->
  the commands (the top-level modules); `hybridq.conf` (the YAML files) is read from anywhere;
- the module import graph has no cycle, lazy imports inside functions included;
- no module reads another's private attributes (`obj._name` only on `self`/`cls`, or on a name
  the same module defines), and no module imports a private name from another;
- the config schema and the `train` and `sweep` commands import no torch at start.

Imports under `if TYPE_CHECKING:` are type hints only and do not count.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hybridq"
LAYERS = ("maps", "planning", "world", "learning", "config", "records")  # bottom first
COMMANDS_LAYER = len(LAYERS)


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {
    _module_name(p): p for p in sorted(PACKAGE.rglob("*.py")) if "__pycache__" not in p.parts
}


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _nodes(tree: ast.AST):
    """Every node, skipping the bodies of `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                stack.extend(child.orelse)
            else:
                stack.append(child)


def _resolve(target: str) -> str | None:
    """The hybridq module an import names (a `from m import name` may name a submodule)."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _imports(name: str) -> list[tuple[str, list[str]]]:
    """(imported hybridq module, names imported from it) for each import in module `name`."""
    tree = ast.parse(MODULES[name].read_text())
    out = []
    for node in _nodes(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names if a.name.startswith("hybridq")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.startswith("hybridq"):
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    out.append((sub, []) if sub in MODULES else (node.module, [a.name]))
    return [(m, names) for m, names in out if not m.startswith("hybridq.conf")]


def _layer(module: str) -> int:
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in LAYERS:
        return LAYERS.index(parts[1])
    return COMMANDS_LAYER


def test_every_module_is_in_a_layer_or_a_command():
    assert "hybridq.world.batched" in MODULES and "hybridq.train" in MODULES
    folders = {p.parent.name for p in PACKAGE.rglob("*.py")} - {"hybridq", "__pycache__"}
    assert folders <= set(LAYERS), f"folders outside the layers: {sorted(folders - set(LAYERS))}"


def test_imports_run_bottom_up():
    wrong = []
    for name in MODULES:
        for target, _ in _imports(name):
            resolved = _resolve(target)
            if resolved and _layer(resolved) > _layer(name):
                wrong.append(f"{name} imports {resolved}")
    assert not wrong, "imports that run up the layers:\n" + "\n".join(wrong)


def test_import_graph_has_no_cycle():
    graph = {
        name: {r for t, _ in _imports(name) if (r := _resolve(t)) and r != name} for name in MODULES
    }
    # A package's __init__ is imported before its modules; ignore the edge module -> its parent.
    for name, targets in graph.items():
        targets -= {p for p in targets if name.startswith(p + ".")}
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = 2
        path.pop()
        return None

    for name in sorted(graph):
        if name not in state and (cycle := visit(name)):
            pytest.fail("import cycle: " + " -> ".join(cycle))


def _own_names(tree: ast.AST) -> set[str]:
    """Private names the module itself defines (functions, classes, attributes it assigns)."""
    own = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            own.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            own.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            own.add(node.target.id)
    return {n for n in own if n.startswith("_")}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


# documented public names of the standard library that start with an underscore
STDLIB_PUBLIC = {("os", "_exit")}


def test_no_module_reads_another_modules_private_attributes():
    wrong = []
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        own = _own_names(tree)
        for node in _nodes(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr):
                base = node.value
                if isinstance(base, ast.Name) and base.id in ("self", "cls"):
                    continue
                if isinstance(base, ast.Name) and (base.id, node.attr) in STDLIB_PUBLIC:
                    continue
                if node.attr in own:
                    continue
                wrong.append(f"{name}:{node.lineno} reads .{node.attr}")
        for target, names in _imports(name):
            wrong += [f"{name} imports {n} from {target}" for n in names if _private(n)]
    assert not wrong, "private reads across modules:\n" + "\n".join(wrong)


@pytest.mark.parametrize("module", ["hybridq.config.schema", "hybridq.train", "hybridq.sweep"])
def test_the_command_line_imports_no_torch(module):
    # `--help`, config errors and a busy run folder are answered before torch (1.2 s) and numpy
    # load: the schema reads the choices.py modules, which import neither.
    code = f"import sys, {module}; print('torch' in sys.modules, 'numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"
