"""The experiments package (jaxtma.experiments): built on the library, never imported by it."""

import ast
from pathlib import Path

import jaxtma
from jaxtma import experiments

PACKAGE = Path(jaxtma.__file__).parent


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)


def test_the_library_never_imports_the_experiments():
    # Only the CLI (the edge) and the package's own re-export may name them.
    library = [
        p
        for p in PACKAGE.rglob("*.py")
        if not {"experiments", "cli"} & set(p.relative_to(PACKAGE).parts)
        and p != PACKAGE / "__init__.py"
    ]
    assert len(library) > 10
    offenders = {
        str(p.relative_to(PACKAGE))
        for p in library
        for name in _imports(p)
        if name == "jaxtma.experiments" or name.startswith("jaxtma.experiments.")
    }
    assert not offenders
    assert set(experiments.__all__) == {"compare", "paper", "tuning_study"}
