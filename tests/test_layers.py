"""The package's import graph: no cycle, and no import from a higher layer (README,
"Architecture"). Built with ``ast`` from the source, so it needs no JAX; every import counts
(module level, inside functions, under ``TYPE_CHECKING``): a lazy import is still a dependency.
Layers match module prefixes, so ``jaxtma.io`` covers a package ``jaxtma/io/`` and its modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxtma"

#: Lowest first; a module may import its own layer and those below. Names are module prefixes.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("_checks", "_limits", "checkpoint", "geometry", "models", "runtime", "presets"),
    ("scenario", "families", "batch_sim"),
    ("metrics", "summary"),
    ("detect",),
    ("params",),
    ("filters",),
    ("montecarlo", "stats"),
    ("tune",),
    ("crlb", "consistency"),
    ("io",),
    ("plots",),
    ("experiments", "paper", "compare", "tuning_study"),
    ("cli", "__main__"),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, name: str, modules) -> set[str]:
    """The package modules ``name`` imports (``from pkg import sub`` counts as ``pkg.sub``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                source = f"{base}.{node.module}" if node.module else base
            else:
                source = node.module or ""
            targets = [f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source
                       for a in node.names]  # fmt: skip
        else:
            continue
        for t in targets:
            while t and t not in modules:
                t = t.rpartition(".")[0]
            if t.startswith("jaxtma") and t != name and t != "jaxtma":
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, name, modules) for name, path in modules.items()}


def layer_of(module: str) -> int:
    """Index in :data:`LAYERS` of a module ``jaxtma.x[.y]``; ``ValueError`` if none matches."""
    rest = module.removeprefix("jaxtma.")
    for i, layer in enumerate(LAYERS):
        if any(rest == p or rest.startswith(p + ".") for p in layer):
            return i
    raise ValueError(f"{module} is in no layer of LAYERS: add it")


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_is_read():
    graph = _graph()
    assert "jaxtma.filters.scaffold" in graph["jaxtma.filters.ukf"]
    assert "jaxtma._checks" in graph["jaxtma.scenario"]


def test_no_import_cycle():
    assert cycles(_graph()) == []


def test_no_upward_import():
    upward = [
        f"{m} (layer {layer_of(m)}) imports {d} (layer {layer_of(d)})"
        for m, deps in sorted(_graph().items()) if m != "jaxtma"
        for d in sorted(deps) if layer_of(d) > layer_of(m)
    ]  # fmt: skip
    assert upward == []


def test_every_module_has_a_layer():
    for m in _modules():
        if m != "jaxtma":
            layer_of(m)


def test_the_checks_catch_what_they_are_for():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert layer_of("jaxtma.io.files") == layer_of("jaxtma.io")
    assert layer_of("jaxtma.experiments.paper") == layer_of("jaxtma.paper")
    assert layer_of("jaxtma.families.paper") == layer_of("jaxtma.families")
    with pytest.raises(ValueError, match="in no layer"):
        layer_of("jaxtma.iolike")
    assert layer_of("jaxtma.params") > layer_of("jaxtma.detect") > layer_of("jaxtma.summary")


# What a plain `pip install .` provides (pyproject's dependencies): a module of the package that
# imports anything else at run time fails for every user without the test extra (jaxtyping, an
# annotation-only import, once did).
_RUNTIME = {"jaxtma", "jax", "jaxlib", "numpy", "optax", "matplotlib", "scipy", "tqdm", "tomli"}


def _runtime_imports(tree: ast.AST):
    """Top-level package names imported outside ``if TYPE_CHECKING:`` blocks."""

    def visit(node, guarded):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.orelse:
                yield from visit(child, guarded)
            return
        if isinstance(node, ast.Import) and not guarded:
            for alias in node.names:
                yield alias.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom) and not guarded and node.level == 0:
            yield (node.module or "").split(".")[0], node.lineno
        for child in ast.iter_child_nodes(node):
            yield from visit(child, guarded)

    yield from visit(tree, False)


def test_the_package_imports_only_its_runtime_dependencies():
    import sys

    root = Path(__file__).resolve().parents[1] / "jaxtma"
    bad = []
    for path in sorted(root.rglob("*.py")):
        for name, line in _runtime_imports(ast.parse(path.read_text())):
            if name not in _RUNTIME and name not in sys.stdlib_module_names:
                bad.append(f"{path.relative_to(root.parent)}:{line} imports {name}")
    assert not bad, "\n".join(bad)
    # The check sees an unguarded import (a test that cannot fail is a defect).
    assert [n for n, _ in _runtime_imports(ast.parse("import jaxtyping"))] == ["jaxtyping"]
    guarded = "if TYPE_CHECKING:\n    import jaxtyping\n"
    assert list(_runtime_imports(ast.parse(guarded))) == []
