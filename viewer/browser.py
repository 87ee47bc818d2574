"""Headless Chromium driven over the DevTools protocol: open the viewer page, wait until it has settled, screenshot.

Uses Debian's ``chromium`` (or ``chromium-browser`` / ``google-chrome``, or the path in ``$ONLINE3R_CHROMIUM``) with
flags that give WebGL2 through SwiftShader on a machine with no GPU. A ``Browser`` stays connected until closed (one
viewer client), so it also serves benchmarks that need "one browser connected". Used by the tests and by
``online3r-view --screenshot``.

A screenshot is taken once the page shows an expected text (e.g. a panel label) and two consecutive captures are
identical, so it does not depend on how fast this machine renders.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from websockets.sync.client import connect

from viewer.errors import ViewerError

_CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-features=AutofillServerCommunication,NetworkTimeServiceQuerying,OptimizationHints,MediaRouter",
         "--hide-scrollbars", "--mute-audio", "--disable-background-timer-throttling",
         "--disable-renderer-backgrounding")
"""Flags known to work headless with no GPU (WebGL2 on SwiftShader). Never add ``--use-gl=swiftshader`` (it breaks
WebGL) nor ``--host-resolver-rules`` (page loads then hang)."""


_DISMISS_JS = """(() => {
  let n = 0;
  for (const el of document.querySelectorAll('[role=alert], .mantine-Notification-root')) {
    if ((el.innerText || '').includes(NEEDLE)) {
      const b = el.querySelector('button');
      if (b) { b.click(); n++; }
    }
  }
  return n;
})()"""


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


class Browser:
    """One headless Chromium with one page. Use as a context manager, or call :meth:`close`."""

    def __init__(self, *, width: int = 1280, height: int = 800, chromium: str | None = None,
                 start_timeout_s: float = 30.0, nice: int = 0) -> None:
        """Start the browser (``width x height`` CSS pixels, device scale 1); raises ``ViewerError`` on failure.

        ``nice`` > 0 runs the browser at a lower CPU priority (for benchmarks that share the machine with it); as
        root it also drops CAP_SYS_NICE (``setpriv``), so Chromium cannot raise its own processes above it.
        """
        exe = chromium or find_chromium()
        if exe is None:
            raise ViewerError("no Chromium found; install Debian's 'chromium' package or set ONLINE3R_CHROMIUM")
        self.width, self.height = int(width), int(height)
        self._profile = tempfile.TemporaryDirectory(prefix="online3r-chromium-")
        cmd = [exe, *FLAGS, f"--user-data-dir={self._profile.name}", f"--window-size={width},{height}",
               "--remote-debugging-port=0", "--remote-debugging-address=127.0.0.1", "about:blank"]
        if nice:
            cmd = ["nice", "-n", str(int(nice)), *cmd]
            if os.geteuid() == 0 and shutil.which("setpriv"):
                # as root, Chromium raises its GPU process to nice -8 (CAP_SYS_NICE), undoing ``nice``; without
                # that capability it runs as it would for a normal user, who cannot raise priorities
                cmd = ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice", *cmd]
        # its own process group (so close() can stop all of it) but the same session: a new session would put it
        # in its own scheduler autogroup, where ``nice`` no longer yields to our other processes
        self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, process_group=0)
        self._ws = None
        self._id = 0
        try:
            port = self._wait_port(start_timeout_s)
            self._ws = connect(self._page_ws_url(port, start_timeout_s), max_size=None, open_timeout=10)
            self.call("Page.enable")
            self.call("Emulation.setDeviceMetricsOverride",
                      width=self.width, height=self.height, deviceScaleFactor=1, mobile=False)
        except Exception:
            self.close()
            raise

    @property
    def pid(self) -> int:
        """Process id of the browser, which is also the id of its process group (all its helper processes)."""
        return int(self._proc.pid)

    # ------------------------------------------------------------------------------------------- protocol

    def cpu_seconds(self) -> float:
        """CPU time (user + system, seconds) used so far by the browser's live processes (Linux ``/proc``; the
        browser runs in its own process group, so its renderer and GPU helpers are counted too)."""
        tick = os.sysconf("SC_CLK_TCK")
        total = 0
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:  # the process exited meanwhile
                continue
            if int(fields[2]) == self._proc.pid:  # fields[2] = process group (field 5 of proc(5))
                total += int(fields[11]) + int(fields[12])  # utime, stime
        return total / tick

    def _wait_port(self, timeout_s: float) -> int:
        f = Path(self._profile.name) / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                raise ViewerError(f"chromium exited at start (code {self._proc.returncode})")
            if f.exists():
                lines = f.read_text().split()
                if lines:
                    return int(lines[0])
            time.sleep(0.05)
        raise ViewerError(f"chromium did not open its DevTools port within {timeout_s:.0f} s")

    @staticmethod
    def _page_ws_url(port: int, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError, ValueError):
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                    pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
                if pages:
                    return pages[0]["webSocketDebuggerUrl"]
            time.sleep(0.05)
        raise ViewerError("chromium shows no page to drive")

    def call(self, method: str, *, timeout_s: float = 60.0, **params) -> dict:
        """Send one DevTools command and return its result (events received meanwhile are dropped)."""
        if self._ws is None:
            raise ViewerError("the browser is closed")
        self._id += 1
        my_id = self._id
        self._ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ViewerError(f"chromium did not answer {method} within {timeout_s:.0f} s")
            msg = json.loads(self._ws.recv(timeout=left))
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise ViewerError(f"chromium refused {method}: {msg['error'].get('message')}")
                return msg.get("result", {})

    # ------------------------------------------------------------------------------------------- page

    def open(self, url: str) -> None:
        """Navigate the page to ``url`` (returns once navigation started; the page keeps loading)."""
        res = self.call("Page.navigate", url=url)
        if res.get("errorText"):
            raise ViewerError(f"chromium cannot open {url}: {res['errorText']}")

    def allow_downloads(self, folder: Path) -> None:
        """Save files the page downloads (e.g. "Export PLY") into ``folder``."""
        Path(folder).mkdir(parents=True, exist_ok=True)
        self.call("Page.setDownloadBehavior", behavior="allow", downloadPath=str(Path(folder).resolve()))

    def click_button(self, label: str) -> bool:
        """Click the first enabled button whose text is ``label``; False when there is none."""
        js = ("(() => { const b = [...document.querySelectorAll('button')].find(x => x.innerText.trim() === "
              + json.dumps(label) + "); if (!b || b.disabled) return false; b.click(); return true; })()")
        return bool(self.call("Runtime.evaluate", expression=js, returnByValue=True).get("result", {}).get("value"))

    def text(self) -> str:
        """The page's visible text."""
        res = self.call("Runtime.evaluate", expression="document.body ? document.body.innerText : ''",
                        returnByValue=True)
        return str(res.get("result", {}).get("value", ""))

    def capture(self) -> bytes:
        """A PNG of the page as it is now."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def dismiss_notice(self, text: str = "Software WebGL rendering") -> int:
        """Close the page's notifications that start with ``text`` (viser warns about software WebGL); returns how
        many were closed."""
        js = _DISMISS_JS.replace("NEEDLE", json.dumps(text))
        res = self.call("Runtime.evaluate", expression=js, returnByValue=True)
        return int(res.get("result", {}).get("value", 0) or 0)

    def screenshot(self, out: Path, *, wait_text: tuple[str, ...] = (), until: Callable[[bytes], bool] | None = None,
                   timeout_s: float = 90.0, interval_s: float = 0.7, clean: bool = False) -> Path:
        """Save a PNG at ``out`` once every string of ``wait_text`` is on the page, ``until(png)`` (if given) holds
        for a capture, and the next capture is identical (the page settled).

        Raises ``ViewerError`` when the texts do not appear or ``until`` never holds within ``timeout_s``; if the
        image still changes at the deadline (e.g. a live run), the last capture that satisfied ``until`` is saved.
        ``clean`` closes viser's software-WebGL notice first.
        """
        out = Path(out)
        deadline = time.monotonic() + timeout_s
        missing = list(wait_text)
        while missing:
            page = self.text()
            missing = [t for t in wait_text if t not in page]
            if not missing:
                break
            if time.monotonic() > deadline:
                raise ViewerError(f"the page never showed {missing!r} within {timeout_s:.0f} s")
            time.sleep(0.2)
        if clean:
            self.dismiss_notice()
        good: bytes | None = None
        last = b""
        while True:
            png = self.capture()
            ok = until is None or until(png)
            if ok and png == last:
                good = png
                break
            if ok:
                good = png
            last = png
            if time.monotonic() > deadline:
                break
            time.sleep(interval_s)
        if good is None:
            raise ViewerError(f"the page never looked ready within {timeout_s:.0f} s")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(good)
        return out

    def close(self) -> None:
        """Stop this browser (its own process group only) and remove its profile."""
        if self._ws is not None:
            with contextlib.suppress(Exception):
                self._ws.close()
            self._ws = None
        if self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self._proc.pid, signal.SIGTERM)
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self._proc.pid, signal.SIGKILL)
                self._proc.wait(timeout=10)
        self._profile.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def screenshot(url: str, out: Path, *, width: int = 1280, height: int = 800, wait_text: tuple[str, ...] = (),
               until: Callable[[bytes], bool] | None = None, timeout_s: float = 90.0, chromium: str | None = None,
               clean: bool = False) -> Path:
    """Open ``url`` in a fresh headless Chromium and save a settled screenshot at ``out`` (see ``Browser``)."""
    with Browser(width=width, height=height, chromium=chromium) as b:
        b.open(url)
        return b.screenshot(out, wait_text=wait_text, until=until, timeout_s=timeout_s, clean=clean)


def png_to_rgb(png: bytes) -> np.ndarray:
    """Decode PNG bytes to an RGB ``uint8 [H, W, 3]`` array."""
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ViewerError("not a PNG image")
    return np.ascontiguousarray(img[..., ::-1])


def map_drawn(png: bytes, *, panel_width: int = 440, fraction: float = 0.05) -> bool:
    """True when at least ``fraction`` of the 3D view (left of the side panel) differs clearly from the white
    background, i.e. the map has been rendered."""
    img = png_to_rgb(png)
    h, w = img.shape[:2]
    view = img[h // 5:, : max(w - panel_width, w // 2)].astype(np.int16)
    return float((np.abs(view - 255).max(axis=-1) > 30).mean()) >= fraction
