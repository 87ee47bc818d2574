"""Imports flow one way (DEVELOPERS.md, "Layering").

Every module of the project is parsed with `ast` (nothing is imported), and the test fails when
(a) a package imports a package of its own layer or of a layer above it,
(b) a runtime module outside `app/` imports `app`, or any runtime module imports `tests`,
(c) an import inside a function has no comment on its line or above its block of imports saying why it is
    not at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The layering of DEVELOPERS.md: a package imports only packages of a lower layer. Packages of one layer are
# independent of each other (the three components never import one another).
LAYERS: dict[str, int] = {
    "geometry": 0,
    "model": 1,
    "ipc": 1,
    "frontend": 2,
    "evaluation": 3,
    "synth": 4,
    "export": 4,
    "backend": 5,
    "tuner": 5,
    "viewer": 5,
    "training": 5,
    "app": 6,
    "bench": 7,
}
# not shipped: benchmark scripts may use test helpers, and `app` (the CLI and orchestration) is only theirs to import
NON_RUNTIME = {"bench"}


def _modules() -> list[tuple[str, Path]]:
    found = []
    for package in LAYERS:
        for path in sorted((ROOT / package).rglob("*.py")):
            found.append((package, path))
    return found


def _imports(tree: ast.AST) -> list[tuple[ast.stmt, str, bool]]:
    """(node, imported top-level name, inside a function) for every absolute import of a module."""
    found: list[tuple[ast.stmt, str, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                found.extend((child, alias.name.split(".")[0], in_function) for alias in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                found.append((child, child.module.split(".")[0], in_function))
            visit(child, in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda))

    visit(tree, False)
    return found


def layering_violations(modules: list[tuple[str, Path]] | None = None) -> list[str]:
    """Every import that breaks rules (a) or (b), as 'path:line: message'."""
    problems = []
    for package, path in modules if modules is not None else _modules():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node, name, _ in _imports(tree):
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            if name == "tests" and package not in NON_RUNTIME:
                problems.append(f"{where}: runtime package {package} imports tests")
            if name == package or name not in LAYERS:
                continue
            if name == "app" and package not in NON_RUNTIME:
                problems.append(f"{where}: {package} imports app (no component imports app)")
            elif LAYERS[name] >= LAYERS[package]:
                problems.append(
                    f"{where}: {package} (layer {LAYERS[package]}) imports {name} (layer {LAYERS[name]})"
                )
    return problems


def uncommented_local_imports(modules: list[tuple[str, Path]] | None = None) -> list[str]:
    """Every import inside a function without a comment on its line or the line above (rule c)."""
    problems = []
    for _, path in modules if modules is not None else _modules():
        source = path.read_text()
        lines = source.splitlines()
        tree = ast.parse(source, filename=str(path))
        seen = set()
        for node, _, in_function in _imports(tree):
            if not in_function or node.lineno in seen:
                continue
            seen.add(node.lineno)
            line = lines[node.lineno - 1]
            k = node.lineno - 2  # the line above; a comment above a block of imports covers the whole block
            while k >= 0 and lines[k].strip().startswith(("import ", "from ")) and "#" not in lines[k]:
                k -= 1
            above = lines[k].strip() if k >= 0 else ""
            if "#" not in line and not above.startswith("#"):
                problems.append(f"{path.relative_to(ROOT)}:{node.lineno}: {line.strip()}")
    return problems


def test_every_package_has_a_layer():
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests"}
    assert packages <= set(LAYERS), f"add {sorted(packages - set(LAYERS))} to LAYERS and DEVELOPERS.md"


def test_imports_flow_downward():
    problems = layering_violations()
    assert not problems, "imports against the layering of DEVELOPERS.md:\n" + "\n".join(problems)


def test_function_local_imports_say_why():
    problems = uncommented_local_imports()
    assert not problems, (
        "imports inside functions go to the top of the module, or say why not in a comment "
        "(an optional or heavy dependency, an import cycle, a process that must start fast):\n" + "\n".join(problems)
    )


@pytest.mark.parametrize(
    ("package", "source", "rule"),
    [
        ("geometry", "from frontend.keyframes import Frame\n", "layer"),
        ("backend", "import tuner.config\n", "layer"),
        ("tuner", "def f():\n    # lazy: a reason\n    from app.demo import demo_sequence\n", "app"),
        ("frontend", "from evaluation.tum_io import read_tum\n", "layer"),
        ("model", "from tests.conftest import x\n", "tests"),
        ("frontend", "def f():\n    import torch\n", "comment"),
    ],
)
def test_the_checks_catch_a_violation(package, source, rule):
    modules = [(package, _Probe(ROOT / package / "probe.py", source))]  # never written: the checks read its text
    if rule == "comment":
        assert uncommented_local_imports(modules)
        assert not layering_violations(modules)
    else:
        problems = layering_violations(modules)
        assert problems and rule in problems[0]


class _Probe:
    """A stand-in for a module path whose text is given (the checks only read and name it)."""

    def __init__(self, path: Path, text: str) -> None:
        self._path = path
        self._text = text

    def read_text(self) -> str:
        return self._text

    def relative_to(self, other: Path) -> Path:
        return self._path.relative_to(other)

    def __str__(self) -> str:
        return str(self._path)
