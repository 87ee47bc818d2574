"""The tracker double of :mod:`tests.app.stall_doubles` that loses one frame on the way (a replay whose sent and
received counts differ), selected through ``runtime.worker_modules``."""

from __future__ import annotations

from tests.app.stall_doubles import make_node, run_losing_one

run_worker = run_losing_one

__all__ = ["make_node", "run_worker"]
