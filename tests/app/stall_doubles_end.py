"""The tracker double of :mod:`tests.app.stall_doubles` that tracks every frame but never forwards the EndOfStream,
so ingestion waits for the end acknowledgement forever (selected through ``runtime.worker_modules``)."""

from __future__ import annotations

from tests.app.stall_doubles import make_node, run_swallowing_end

run_worker = run_swallowing_end

__all__ = ["make_node", "run_worker"]
