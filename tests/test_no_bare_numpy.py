"""No bare ``.numpy()`` in the runtime packages: a tensor leaves torch through ``geometry.host.to_numpy``.

``Tensor.numpy()`` raises ``TypeError`` on a CUDA tensor, so a bare call is a crash waiting for the first GPU user
(the tracker died at its first keyframe that way). A call's receiver cannot be typed from the syntax, so every
``.numpy()`` attribute call is rejected except the helper's own and the few listed in ``ALLOWED`` (with the reason
the receiver is always a CPU tensor). Every module is parsed with ``ast``; nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ("app", "frontend", "backend", "tuner", "viewer", "model", "geometry", "ipc", "export")

ALLOWED: dict[str, str] = {
    "geometry/host.py": "the helper itself (.detach().cpu() first)",
}
"""Files (relative to the repository) allowed a ``.numpy()`` call, and why."""


def bare_numpy_calls(source: str) -> list[int]:
    """Line numbers of ``<expr>.numpy()`` calls in ``source``."""
    return [node.lineno for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "numpy"]


def test_detector_finds_calls():
    assert bare_numpy_calls("x = t.numpy()\ny = to_numpy(t)\nz = a.b().numpy().copy()\n") == [1, 3]
    assert bare_numpy_calls("import numpy\nn = numpy\n") == []


def test_no_bare_numpy_in_runtime_packages():
    found = []
    for package in RUNTIME:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel in ALLOWED:
                continue
            found += [f"{rel}:{line}" for line in bare_numpy_calls(path.read_text())]
    assert not found, ("bare .numpy() calls (a CUDA tensor raises TypeError); use geometry.host.to_numpy: "
                       + ", ".join(found))


def test_allow_list_is_current():
    for rel in ALLOWED:
        assert bare_numpy_calls((ROOT / rel).read_text()), f"{rel} no longer needs its exemption"
