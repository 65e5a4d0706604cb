"""The package's rooms: the arrows run experiments -> zoo -> sb3 -> optim, and the core needs only
torch, numpy and stable-baselines3 (with what they bring: gymnasium)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_damsgrad"
#: rooms by how far down the arrows they sit: a room may import only from its own level or lower
LEVELS = {"optim": 0, "envs": 1, "sb3": 1, "zoo": 2, "optax": 2, "experiments": 3}
#: what the core's modules may import beside the standard library and the package itself
CORE_THIRD_PARTY = {"torch", "numpy", "stable_baselines3", "gymnasium"}
#: the core's rooms and top-level modules
CORE = ("optim", "sb3", "envs")
MOST_LINES = 650


def _room(path: Path) -> str:
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else "top"


def _imports(path: Path, module_level: bool = False) -> list[str]:
    """The modules a file imports; with ``module_level``, only those imported when it is imported (not
    inside a function, where an optional dependency is imported when that function runs)."""
    tree = ast.parse(path.read_text())
    nodes = _module_level(tree.body) if module_level else list(ast.walk(tree))
    names = []
    for node in nodes:
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


def _module_level(body: list[ast.stmt]) -> list[ast.stmt]:
    nodes: list[ast.stmt] = []
    for node in body:
        nodes.append(node)
        if isinstance(node, ast.If):
            nodes += _module_level(node.body) + _module_level(node.orelse)
        elif isinstance(node, ast.Try):
            nodes += _module_level(node.body)
    return nodes


MODULES = sorted(PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_run_down_the_arrows(path: Path) -> None:
    room = _room(path)
    level = LEVELS.get(room, -1)
    for name in _imports(path):
        parts = name.split(".")
        if parts[0] != "sb3_damsgrad" or len(parts) < 2 or parts[1] not in LEVELS:
            continue
        if room == "top" and path.name in ("__init__.py",):
            assert parts[1] in CORE, f"the top-level __init__ re-exports the core only, not {name}"
            continue
        if room == "top":
            continue  # __main__ runs the command line
        assert LEVELS[parts[1]] <= level or parts[1] == room, f"{path.name} ({room}) imports {name}, up the arrows"


@pytest.mark.parametrize("path", [p for p in MODULES if _room(p) in (*CORE, "top")], ids=lambda p: str(p.relative_to(PACKAGE)))
def test_the_core_imports_only_torch_numpy_and_sb3(path: Path) -> None:
    if _room(path) == "top" and path.name == "__main__.py":
        return  # the command line, which names the extra it lacks
    for name in _imports(path, module_level=True):
        top = name.split(".")[0]
        if top in sys.stdlib_module_names or top == "sb3_damsgrad" or top == "__future__":
            continue
        assert top in CORE_THIRD_PARTY, f"{path.relative_to(PACKAGE)} imports {name}, which the core install lacks"


@pytest.mark.parametrize("path", [p for p in MODULES if _room(p) in (*CORE, "top")], ids=lambda p: str(p.relative_to(PACKAGE)))
def test_core_modules_stay_small(path: Path) -> None:
    lines = len(path.read_text().splitlines())
    assert lines <= MOST_LINES, f"{path.relative_to(PACKAGE)} has {lines} lines"
