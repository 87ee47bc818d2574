"""Headless Chromium helpers: a screenshot of the viewer page, and a browser kept connected in the background.

Uses Debian's ``chromium`` (or ``chromium-browser`` / ``google-chrome``, or the path in ``$ONLINE3R_CHROMIUM``) with
the flags that give WebGL2 through SwiftShader with no GPU. Used by the tests, by ``online3r-view --screenshot``
and by benchmarks that need "one browser connected".
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from viewer.errors import ViewerError

_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-features=AutofillServerCommunication,NetworkTimeServiceQuerying,OptimizationHints,MediaRouter",
         "--hide-scrollbars", "--mute-audio")
"""Flags known to work headless on a machine with no GPU (WebGL2 on SwiftShader). Never add --use-gl=swiftshader
(it breaks WebGL) nor --host-resolver-rules (the screenshot run then hangs)."""


def find_chromium() -> str | None:
    """Path of a Chromium-like browser, or None when none is installed."""
    env = os.environ.get("ONLINE3R_CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    for name in _CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


def screenshot(url: str, out: Path, *, width: int = 1280, height: int = 800, budget_ms: int = 8000,
               timeout_s: float = 90.0, chromium: str | None = None) -> Path:
    """Open ``url`` in headless Chromium, let the page run ``budget_ms`` of virtual time, and save a PNG at ``out``.

    Raises ``ViewerError`` when no browser is installed, or it fails or times out.
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise ViewerError("no Chromium found; install Debian's 'chromium' package or set ONLINE3R_CHROMIUM")
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    with tempfile.TemporaryDirectory(prefix="online3r-chromium-") as profile:
        cmd = [exe, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={out}", f"--window-size={width},{height}",
               f"--virtual-time-budget={int(budget_ms)}", url]
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired as e:
            raise ViewerError(f"chromium did not finish the screenshot of {url} within {timeout_s:.0f} s") from e
    if res.returncode != 0 or not out.exists():
        tail = (res.stderr or "").strip().splitlines()[-3:]
        raise ViewerError(f"chromium failed to screenshot {url} (exit {res.returncode}): {' | '.join(tail)}")
    return out


class BackgroundBrowser:
    """A headless Chromium that keeps ``url`` open (one connected viewer client) until :meth:`close`."""

    def __init__(self, url: str, *, width: int = 1280, height: int = 800, chromium: str | None = None) -> None:
        """Start the browser; raises ``ViewerError`` when none is installed."""
        exe = chromium or find_chromium()
        if exe is None:
            raise ViewerError("no Chromium found; install Debian's 'chromium' package or set ONLINE3R_CHROMIUM")
        self._profile = tempfile.TemporaryDirectory(prefix="online3r-chromium-")
        cmd = [exe, *FLAGS, f"--user-data-dir={self._profile.name}", f"--window-size={width},{height}",
               "--remote-debugging-port=0", url]
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      start_new_session=True)

    @property
    def running(self) -> bool:
        """True while the browser process is alive."""
        return self._proc.poll() is None

    def close(self) -> None:
        """Stop this browser (its own process group only) and remove its profile."""
        if self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self._proc.pid, 15)
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self._proc.pid, 9)
                self._proc.wait(timeout=10)
        self._profile.cleanup()

    def __enter__(self) -> BackgroundBrowser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
