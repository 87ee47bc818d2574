"""After the run: the viewer keeps serving the final map until Ctrl-C when someone may be watching (``viewer.keep``).

The run ends as always (workers stopped, outputs written, summary printed); then, when :func:`should_keep` says so,
:func:`serve_final_map` serves the run's outputs the way ``online3r-view OUTDIR`` does, on the live viewer's port, so
that an open page reconnects to the finished map. Ctrl-C (or SIGTERM) ends it; the run was complete, so the exit
code stays the run's own (0). Every run whose outputs were written ends by naming ``online3r-view OUTDIR``
(:func:`look_again_line`).
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any, TextIO
from urllib.parse import urlparse

from app.config import RunConfig
from app.lifecycle import EXIT_OK

log = logging.getLogger("online3r.app")


def interactive(stdin: TextIO | None = None, stdout: TextIO | None = None) -> bool:
    """Whether someone may be watching: stdin and stdout are both terminals."""
    streams = (stdin or sys.stdin, stdout or sys.stdout)
    try:
        return all(s is not None and s.isatty() for s in streams)
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def should_keep(cfg: RunConfig, *, roles: list[str], code: int) -> bool:
    """Keep serving after the run: the viewer ran here, the run ended normally, and ``viewer.keep`` is true (or
    null and the terminal is interactive)."""
    if "viewer" not in roles or code != EXIT_OK:
        return False
    keep = cfg.viewer.keep
    return interactive() if keep is None else bool(keep)


def live_port(info: dict[str, Any], default: int) -> int:
    """The port the live viewer served on (its Ready info's ``url``), else ``default``."""
    url = (info.get("viewer") or {}).get("url")
    try:
        port = urlparse(str(url)).port if url else None
    except ValueError:
        port = None
    return default if port is None else port


def look_again_line(out_dir: Path) -> str:
    """The last line of a run: how to look at it again."""
    return f"online3r: to look at this run again: online3r-view {out_dir}"


def serve_final_map(cfg: RunConfig, *, out_dir: Path, port: int) -> None:
    """Serve the finished run in ``out_dir`` on ``port`` (the next free one if it is taken) until SIGINT or
    SIGTERM. A run without keyframes, or a viewer that cannot start, is one line and no wait."""
    from viewer.cli import open_run  # lazy: viser is heavy and only needed here
    from viewer.errors import ViewerError  # lazy: with the line above

    try:
        viewer, _ = open_run(out_dir, config=replace(cfg.viewer, port=port).validate())
    except (ViewerError, OSError) as exc:
        print(f"online3r: the viewer cannot show the finished run ({exc})", flush=True)
        log.warning("the viewer cannot show the finished run: %s", exc)
        return
    stop = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        msg = (f"online3r: the viewer keeps serving the final map at {viewer.url} until Ctrl-C (--no-viewer-keep "
               "ends the run at once)")
        print(msg, flush=True)
        log.info("%s", msg)
        while not stop.wait(0.5):
            pass
        log.info("viewer stopped after the run")
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        viewer.close()


__all__ = ["interactive", "live_port", "look_again_line", "serve_final_map", "should_keep"]
