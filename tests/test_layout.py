"""The package's layering: what may import what, no import cycles, a lazy public API."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "forge_tree"

# A package may import itself and the packages listed after it, never one before it.
LAYERS = ("evaluation", "envs", "training", "data", "modules")
# Inside modules/: the same rule, from the top of the stack down.
MODULE_LAYERS = ("policy", "planning", "scene", "diffusion", "robot")


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every forge_tree module that ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("forge_tree")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("forge_tree"):
            found.add(node.module)
            # `from forge_tree.modules.scene import scoring` imports a module
            for alias in node.names:
                candidate = PACKAGE.parent / (node.module.replace(".", "/") + f"/{alias.name}.py")
                if candidate.is_file():
                    found.add(f"{node.module}.{alias.name}")
    return found


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in PACKAGE.rglob("*.py")}


def _layer(name: str, layers: tuple[str, ...], depth: int) -> int | None:
    parts = name.split(".")
    return layers.index(parts[depth]) if len(parts) > depth and parts[depth] in layers else None


def test_no_package_imports_one_above_it():
    wrong = []
    for module, imported in _graph().items():
        for target in imported:
            src, dst = _layer(module, LAYERS, 1), _layer(target, LAYERS, 1)
            if src is not None and dst is not None and dst < src:
                wrong.append(f"{module} -> {target}")
            if module.startswith("forge_tree.modules.") and target.startswith("forge_tree.modules."):
                src, dst = _layer(module, MODULE_LAYERS, 2), _layer(target, MODULE_LAYERS, 2)
                if src is not None and dst is not None and dst < src:
                    wrong.append(f"{module} -> {target}")
    assert not wrong, "imports that run up the layers:\n" + "\n".join(sorted(wrong))


def test_no_import_cycles():
    graph = _graph()
    # a package's __init__ re-exports its modules; the edges that matter run between modules
    edges = {m: {t for t in ts if t in graph and not m.startswith(t + ".")} for m, ts in graph.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in edges[node]:
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]) if nxt in stack else f"{node} -> {nxt}")
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_the_public_api_is_lazy_and_complete():
    code = (
        "import sys, forge_tree\n"
        "assert not any(m == 'torch' or m.startswith('torch.') for m in sys.modules), 'import forge_tree loaded torch'\n"
        "missing = [n for n in forge_tree.__all__ if getattr(forge_tree, n, None) is None]\n"
        "assert not missing, missing\n"
        "assert 'mani_skill.envs' not in sys.modules, 'the public names imported ManiSkill tasks'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=PACKAGE.parent)


def test_an_unknown_public_name_is_an_attribute_error():
    import forge_tree

    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        forge_tree.Nope  # noqa: B018
