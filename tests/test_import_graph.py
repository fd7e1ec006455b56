"""The import graph: layers point one way and no module imports itself back through others.

Layers, from the bottom: the core modules of ``swarmslam.common``, ``common.runtime`` (the bus
loop, launcher, resume), ``services``, ``common.tools``, ``common.studies``, ``common.cli``
(README, "Layout"). A module may import from its own layer or a lower one, never a higher one.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = [
    "swarmslam.common",
    "swarmslam.common.runtime",
    "swarmslam.services",
    "swarmslam.common.tools",
    "swarmslam.common.studies",
    "swarmslam.common.cli",
]


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["swarmslam", *parts])


def modules() -> dict[str, Path]:
    found = {}
    for top in ("common", "services"):
        for path in (ROOT / top).rglob("*.py"):
            found[module_name(path)] = path
    return found


def imports(path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules ``path`` imports, at any depth of its body."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name.startswith("swarmslam.") and name in known:
                out.add(name)
    return out


def layer(module: str) -> int:
    return max(i for i, prefix in enumerate(LAYERS) if module == prefix or module.startswith(prefix + "."))


def graph() -> dict[str, set[str]]:
    known = modules()
    return {m: imports(p, known) - {m} for m, p in known.items()}


def test_no_import_from_a_higher_layer():
    bad = [
        f"{m} ({LAYERS[layer(m)]}) imports {d} ({LAYERS[layer(d)]})"
        for m, deps in graph().items()
        for d in deps
        if layer(d) > layer(m) and not m.endswith("__init__")
    ]
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycle():
    g = graph()
    # a package's __init__ is not an edge to its children: importing swarmslam.common.x runs it first
    g = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in g.items()}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g.get(m, ())):
            if state.get(d) == 1:
                cycles.append(" -> ".join([*stack[stack.index(d) :], d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


def test_the_checker_sees_a_violation(tmp_path):
    """The graph is read from real imports: a lower module importing the CLI is caught."""
    known = modules()
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from swarmslam.common.cli import main\n")
    assert "swarmslam.common.cli.main" in imports(bad, known)
    assert layer("swarmslam.common.cli.main") > layer("swarmslam.common.models")
