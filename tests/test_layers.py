"""The house rules of `src/`: the layer table of docs/architecture.md holds for every import
(top-level or inside a function), no import cycle, and no source file over 500 lines.

An import of `a.b.c` runs the package files `a` and `a.b` first, so it counts as an import of
each of them too (except the importing module's own packages, which are running already): that is
what makes a cycle through a package's `__init__` real at run time.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parent.parent / "src"
ARCHITECTURE = SRC.parent / "docs" / "architecture.md"
MAX_LINES = 500

LAYERS: list[tuple[str, ...]] = [
    ("mobody.__init__", "mobody.errors", "mobody.checks", "mobody.locks", "mobody.versions",
     "mobody.progress", "mobody.compile_cache"),
    ("mobody.envs",),
    ("mobody.nets", "mobody.sac", "mobody.evaluate", "mobody.model_buffer", "mobody.offline_eval"),
    ("mobody.data", "mobody.model_files"),
    ("mobody.artifacts",),
    ("mobody.dynamics", "mobody.cvae", "mobody.target_cvae", "mobody.optimal_transport"),
    ("mobody.algos.__init__", "mobody.algos.base", "mobody.algos.protocol"),
    ("mobody.chunks",),
    ("mobody.algos",),
    ("mobody.train",),
    ("mobody.bench",),
    ("mobody.cli",),
]  # fmt: skip
"""Bottom to top: a module imports only modules of its own layer or below. A name stands for the
module and everything under it; the longest name that matches a module decides its layer
(`mobody.algos.__init__` is the algorithms' package file alone, `mobody.__init__` the root's)."""


def modules() -> dict[str, Path]:
    """Dotted name -> file of every module in src/ (a package by its dotted name)."""
    found = {}
    for path in SRC.rglob("*.py"):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def imports(known: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the mobody modules it imports anywhere in its file (package files included)."""
    graph = {}
    for name, path in known.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                wanted = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    origin = ".".join(base + ([node.module] if node.module else []))
                else:
                    origin = node.module or ""
                wanted = [f"{origin}.{alias.name}" for alias in node.names] or [origin]
            else:
                continue
            for target in wanted:
                if target == "mobody" or target.startswith("mobody."):
                    resolved = _resolve(target, known)
                    targets.update(_with_parents(resolved) if resolved else [])
        graph[name] = targets - set(_with_parents(name))  # itself and its own (running) packages
    return graph


def layer_of(name: str, path: Path) -> int:
    """The layer index of a module (the longest matching name of `LAYERS`)."""
    best, best_length = None, -1
    key = f"{name}.__init__" if path.name == "__init__.py" else name
    for index, layer in enumerate(LAYERS):
        for prefix in layer:
            matches = key == prefix or key.startswith(prefix + ".") or name == prefix
            if matches and len(prefix) > best_length:
                best, best_length = index, len(prefix)
    if best is None:
        raise AssertionError(f"{name} is in no layer of LAYERS (tests/test_layers.py, docs/architecture.md)")
    return best


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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


def test_no_import_cycle():
    assert cycles(imports(modules())) == []


def test_every_import_keeps_to_the_layers():
    known = modules()
    violations = []
    for name, targets in imports(known).items():
        mine = layer_of(name, known[name])
        for target in sorted(targets):
            theirs = layer_of(target, known[target])
            if theirs > mine:
                violations.append(f"{name} (layer {mine}) imports {target} (layer {theirs})")
    assert violations == []


def test_the_checks_find_a_cycle_and_an_upward_import(tmp_path):
    """The two checks above can fail: a cycle through a package file, and an upward arrow."""
    graph = {
        "mobody.algos": {"mobody.algos.x"},
        "mobody.algos.x": {"mobody.chunks"},
        "mobody.chunks": {"mobody.algos.protocol", "mobody.algos"},
        "mobody.algos.protocol": set(),
    }
    assert cycles(graph) == [["mobody.algos", "mobody.algos.x", "mobody.chunks"]]
    package = tmp_path / "p" / "__init__.py"
    package.parent.mkdir()
    package.write_text("")
    assert layer_of("mobody.algos", package) < layer_of("mobody.chunks", tmp_path / "c.py")
    assert layer_of("mobody.algos.td3bc", tmp_path / "t.py") > layer_of("mobody.chunks", tmp_path / "c.py")
    model = layer_of("mobody.dynamics.latent.model", tmp_path / "m.py")
    assert model == layer_of("mobody.cvae", tmp_path / "c.py")


def test_the_architecture_doc_states_the_same_layers():
    """docs/architecture.md's layer table lists, bottom row first, the names of `LAYERS`."""
    text = ARCHITECTURE.read_text()
    rows = [line for line in text.splitlines() if re.match(r"\| \d+ \|", line)]
    stated = [tuple(re.findall(r"`([\w.]+)`", row.split("|")[2])) for row in rows]
    assert stated == LAYERS


@pytest.mark.parametrize("path", sorted(SRC.rglob("*.py")), ids=lambda p: str(p.relative_to(SRC)))
def test_no_source_file_over_500_lines(path):
    assert len(path.read_text().splitlines()) <= MAX_LINES
