"""The viewer process: the standard worker loop (``ipc.worker_link.run_node``) around ``LiveViewer``.

``run_worker(spec)`` is started by ``online3r-app`` in its own process (``spec.role == "viewer"``), at a lower CPU
priority (``ViewerConfig.nice``). It serves the page, answers the readiness handshake with its URL in the Ready
message (the app prints it), then loops: hand every waiting message to the component, let it draw the newest state
(rate-limited) and publish the browsers' ``Control`` requests, heartbeat.
``--single-process`` runs use ``make_node`` and drive the same component themselves. Exit codes: 0 ok, 1 internal
error, 2 bad input (e.g. bad viewer options), 130 interrupted.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

from ipc.config import report
from ipc.worker_link import WorkerLink, WorkerSpec, run_node
from viewer.config import ViewerConfig
from viewer.errors import ViewerError
from viewer.live import LiveViewer
from viewer.server import Viewer

log = logging.getLogger("online3r.viewer")


def make_node(spec: WorkerSpec) -> LiveViewer:
    """Build the viewer component, already serving, for ``spec`` (the run's ``viewer`` section, a
    ``viewer.config.ViewerConfig``, and the keyframe buffer).

    Used by ``run_worker`` and by ``online3r-app --single-process``. Raises ``ViewerError`` for bad viewer options.
    """
    holder: list[LiveViewer] = []
    vcfg: ViewerConfig = spec.config.viewer
    out = getattr(getattr(spec.config, "output", None), "out", None)  # the run's output folder: the export button
    viewer = Viewer(config=vcfg.validate(), on_command=lambda c: holder[0].on_command(c) if holder else None,
                    run_dir=None if out is None else Path(out))
    node = LiveViewer(viewer, keyframe_buffer=spec.keyframe_dir, owns_viewer=True)
    node.config_report = report(spec.config, "runtime")
    holder.append(node)
    return node


def run_worker(spec: WorkerSpec) -> int:
    """Run the viewer process until the app sends Shutdown; returns the exit code (2 for bad viewer options)."""
    try:
        node = make_node(spec)
    except ViewerError as e:
        link = WorkerLink(spec, subscribe=())
        link.error(str(e), bad_input=True)
        link.close()
        return 2
    if node.viewer.config.nice:
        with contextlib.suppress(OSError):  # lower priority: the tracker gets the CPU first
            os.nice(node.viewer.config.nice)
    log.info("viewer serving at %s", node.viewer.url)  # the app prints the URL from our Ready message
    try:
        return run_node(spec, node, info=node.info)
    except KeyboardInterrupt:
        node.close()
        return 130
