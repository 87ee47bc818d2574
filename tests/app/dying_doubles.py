"""Test doubles of ``tests.app.app_doubles`` whose backend dies after the input has ended: its first solve takes
``DELAY_S`` and then raises, so the tracker's EndOfStream reaches the app first and the backend fails while the run
drains (the backend that died with a traceback in a run that exited 0). Tracker and tuner: the usual doubles."""

from __future__ import annotations

import time
from typing import Any

from ipc.schema import Message
from tests.app import app_doubles
from tests.app.app_doubles import EchoBackend

DELAY_S = 4.0


class DyingBackend(EchoBackend):
    """Fails (raises) in its first solve, after ``DELAY_S``."""

    def step(self) -> list[Message]:
        if self.pending:
            time.sleep(DELAY_S)
            raise RuntimeError("backend double: solve failed")
        return []


def make_node(spec: Any) -> Any:
    node = app_doubles.make_node(spec)
    if spec.role == "backend":
        info = node.info
        node = DyingBackend()
        node.info = info
    return node


def run_worker(spec: Any) -> int:
    node = make_node(spec)
    if spec.role == "tracker":
        return app_doubles.run_tracker_loop(spec, node, info=node.info)
    return app_doubles.run_node(spec, node, info=node.info)
