"""Does the viewer slow the tracker? A side-by-side measurement: ``python -m viewer.overhead``.

A stand-in tracker process does a fixed amount of CPU work per frame (matrix products on every core, like the
network would) and publishes what the real tracker publishes: a ``TrackingState`` per frame and, every
``--kf-every`` frames, a ``KeyframeAdded`` with its image, pointmap and confidence and a ``PosesUpdated`` for all
keyframes. Rounds alternate between viewer off (nobody subscribes) and viewer on (the viewer process, as
``online3r-app`` starts it, plus one headless Chromium showing the page). The printed figure is the ratio of the
median frames/s, viewer on over viewer off, measured in the same run.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ipc.schema import Hello, KeyframeAdded, PosesUpdated, Ready, Shutdown, TrackingState
from ipc.transport import Broker, BusClient, Endpoints, make_runtime_dir
from ipc.worker_link import WorkerSpec
from viewer.browser import Browser
from viewer.config import ViewerConfig
from viewer.worker import run_worker


def _tracker(endpoints: Endpoints, seconds: float, work: int, kf_every: int, size: tuple[int, int],
             result: mp.Queue) -> None:
    """Fixed CPU work per frame plus the tracker's messages; puts the frames/s achieved into ``result``."""
    bus = BusClient(endpoints, subscribe=[])
    time.sleep(0.5)  # let the PUB socket connect before timing
    h, w = size
    rng = np.random.default_rng(0)
    a = rng.standard_normal((256, 256)).astype(np.float32)
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    poses = []
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        x = a
        for _ in range(work):
            x = np.tanh(x @ a)
        T = np.array([0.01 * n, 0, 0, 0, 0, 0, 1, 1.0])
        bus.publish(TrackingState(index=n, timestamp=n / 30, state="tracking", T_world_cam=T, kf_id=len(poses) - 1,
                                  T_kf_cam=np.r_[0, 0, 0, 0, 0, 0, 1, 1.0], is_keyframe=n % kf_every == 0,
                                  n_keyframes=len(poses)))
        if n % kf_every == 0:
            z = 2.0 + 0.1 * np.sin(u / 9.0 + n)
            pm = np.stack([(u - w / 2) / 200 * z, (v - h / 2) / 200 * z, z], -1).astype(np.float32)
            rgb = np.full((h, w, 3), (40 * len(poses)) % 255, np.uint8)
            bus.publish(KeyframeAdded(kf_id=len(poses), frame_index=n, timestamp=n / 30, T_world_cam=T, rgb=rgb,
                                      pointmap=pm, conf=np.full((h, w), 2.0, np.float32)))
            poses.append(T)
            bus.publish(PosesUpdated(version=len(poses), kf_ids=np.arange(len(poses)),
                                     T_world_cam=np.stack(poses)))
        n += 1
    result.put(n / (time.perf_counter() - t0))
    bus.close()


def cpu_seconds(*, pid: int | None = None, pgid: int | None = None) -> float:
    """User + system CPU seconds used so far by process ``pid`` or by every live process of group ``pgid`` (Linux
    ``/proc``; 0.0 elsewhere)."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    total = 0
    for d in Path("/proc").iterdir() if Path("/proc/self/stat").exists() else []:
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        # fields after the command: state(0) ppid(1) pgrp(2) ... utime(11) stime(12)
        if (pid is not None and int(d.name) == pid) or (pgid is not None and int(fields[2]) == pgid):
            total += int(fields[11]) + int(fields[12])
    return total / tick


def _viewer_entry(spec: WorkerSpec) -> None:
    raise SystemExit(run_worker(spec))


def _round(*, viewer: bool, args, tmp: str) -> tuple[float, float, float]:
    """One round: (tracker frames/s, viewer-process CPU seconds per second, browser CPU seconds per second)."""
    eps = Endpoints.ipc(make_runtime_dir(tmp))
    broker = Broker(eps)
    app = BusClient(eps, subscribe=[Ready])
    ctx = mp.get_context("spawn")
    proc = browser = None
    try:
        if viewer:
            spec = WorkerSpec(role="viewer", run_id="bench", endpoints=eps, handshake_timeout_s=60,
                              config=SimpleNamespace(viewer=ViewerConfig(port=0, nice=args.viewer_nice)))
            proc = ctx.Process(target=_viewer_entry, args=(spec,))
            proc.start()
            url = None
            deadline = time.monotonic() + 60
            while url is None and time.monotonic() < deadline:
                app.publish(Hello(run_id="bench"))
                m = app.recv(0.1)
                if isinstance(m, Ready) and m.role == "viewer":
                    url = m.info["url"]
            if url is None:
                raise RuntimeError("the viewer process did not start")

            browser = Browser(width=1280, height=800, nice=args.browser_nice)
            browser.open(url)
            browser.screenshot(f"{tmp}/page.png", wait_text=("last keyframe",), timeout_s=90)  # page is live
        result = ctx.Queue()
        t = ctx.Process(target=_tracker, args=(eps, args.seconds, args.work, args.kf_every, (192, 256), result))
        cpu0 = (cpu_seconds(pid=proc.pid), cpu_seconds(pgid=browser.pid)) if viewer else (0.0, 0.0)
        w0 = time.perf_counter()
        t.start()
        fps = result.get(timeout=args.seconds + 120)
        wall = time.perf_counter() - w0
        cpu1 = (cpu_seconds(pid=proc.pid), cpu_seconds(pgid=browser.pid)) if viewer else (0.0, 0.0)
        t.join(30)
        return fps, (cpu1[0] - cpu0[0]) / wall, (cpu1[1] - cpu0[1]) / wall
    finally:
        if proc is not None:
            app.publish(Shutdown(reason="bench done"))
            proc.join(20)
            if proc.is_alive():
                proc.terminate()
        if browser is not None:
            browser.close()
        app.close()
        broker.close()


def main(argv: list[str] | None = None) -> int:
    """Run the rounds and print frames/s per round and the on/off ratio."""
    p = argparse.ArgumentParser(prog="python -m viewer.overhead", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=15.0, help="length of one round (default 15 s)")
    p.add_argument("--rounds", type=int, default=3, help="rounds per setting, interleaved (default 3)")
    p.add_argument("--work", type=int, default=40, help="matrix products per frame (sets the tracker's speed)")
    p.add_argument("--kf-every", type=int, default=8, help="a keyframe every N frames (default 8)")
    p.add_argument("--viewer-nice", type=int, default=10, help="niceness of the viewer process (default 10)")
    p.add_argument("--browser-nice", type=int, default=10,
                   help="niceness of the headless browser (default 10; a browser on another machine costs nothing)")
    args = p.parse_args(argv)
    off: list[float] = []
    on: list[float] = []
    cpu: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory(prefix="online3r-overhead-") as tmp:
        for r in range(args.rounds):
            for viewer, bucket in ((False, off), (True, on)):
                fps, cpu_v, cpu_b = _round(viewer=viewer, args=args, tmp=tmp)
                bucket.append(fps)
                extra = f"  (viewer process {cpu_v:.2f} CPU-s/s, browser {cpu_b:.2f} CPU-s/s)" if viewer else ""
                print(f"round {r + 1}: viewer {'on ' if viewer else 'off'} {fps:7.2f} frames/s{extra}", flush=True)
                if viewer:
                    cpu.append((cpu_v, cpu_b))
    ratio = statistics.median(on) / statistics.median(off)
    print(f"median frames/s: viewer off {statistics.median(off):.2f}, viewer on + 1 browser "
          f"{statistics.median(on):.2f}; ratio on/off = {ratio:.3f}")
    print(f"median CPU use while on: viewer process {statistics.median(c[0] for c in cpu):.2f} CPU-s/s, "
          f"browser {statistics.median(c[1] for c in cpu):.2f} CPU-s/s (of {os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
