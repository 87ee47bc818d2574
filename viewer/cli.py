"""``online3r-view OUTDIR``: open a finished run's outputs in the browser viewer.

Serves on 127.0.0.1 (``--host 0.0.0.0`` to expose it; prefer SSH port forwarding, see the README) and prints the URL,
then runs until Ctrl-C. ``--screenshot PNG`` renders the page once in headless Chromium and exits instead.
Exit codes: 0 ok, 1 internal error, 2 bad input, 130 interrupted.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from viewer.browser import map_drawn, screenshot
from viewer.config import ViewerConfig
from viewer.errors import ViewerError
from viewer.run_files import read_run

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    d = ViewerConfig()
    p = argparse.ArgumentParser(prog="online3r-view", description="Open a finished Online3R run in the browser.")
    p.add_argument("outdir", type=Path, help="output folder of an online3r-app run (--out)")
    p.add_argument("--host", default=d.host, help="interface to listen on (default 127.0.0.1; 0.0.0.0 = network)")
    p.add_argument("--port", type=int, default=d.port, help=f"port (default {d.port}; the next free one if busy)")
    p.add_argument("--max-points", type=int, default=d.max_points, help="cap on drawn points")
    p.add_argument("--voxel-size", type=float, default=d.voxel_size, help="voxel thinning edge, world units (0 = off)")
    p.add_argument("--point-size", type=float, default=d.point_size, help="point size, world units")
    p.add_argument("--conf-percentile", type=float, default=d.conf_percentile,
                   help="hide the lowest this-many percent of each keyframe's points by confidence")
    p.add_argument("--colour", choices=("image", "confidence"), default=d.colour_mode, help="point colours")
    p.add_argument("--screenshot", type=Path, default=None,
                   help="save a PNG of the page rendered by headless Chromium, then exit")
    p.add_argument("--size", default="1280x800", help="screenshot size WIDTHxHEIGHT (default 1280x800)")
    return p


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise ViewerError(f"--size must look like 1280x800, got {text!r}") from None
    if not (64 <= w <= 8192 and 64 <= h <= 8192):
        raise ViewerError(f"--size {w}x{h} is out of range (64..8192 per side)")
    return w, h


def open_run(outdir: Path, *, config: ViewerConfig):
    """Start a viewer showing the run in ``outdir``; returns ``(viewer, run_files)``. Raises ``ViewerError``."""
    from viewer.server import Viewer  # lazy: viser is heavy; --help and bad input answer without it

    run = read_run(outdir)
    viewer = Viewer(config=config, title=f"Online3R: {Path(outdir).name}", run_dir=Path(outdir))
    try:
        for kf in run.keyframes:
            viewer.add_keyframe(kf)
        if len(run.trajectory) >= 2:
            viewer.set_trajectory(run.trajectory)
        viewer.set_stats(run.stats)
        last = run.keyframes[-1]
        viewer.panels.set_current_image(last.rgb)  # a finished run: its last keyframe stands for the last frame
        for sample in run.tuning:
            viewer.add_tuning(sample)
        viewer.frame_map()
    except Exception:
        viewer.close()
        raise
    return viewer, run


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``online3r-view``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        size = _size(args.size)
        cfg = ViewerConfig(host=args.host, port=args.port, max_points=args.max_points, voxel_size=args.voxel_size,
                           point_size=args.point_size, conf_percentile=args.conf_percentile,
                           colour_mode=args.colour).validate()
        viewer, run = open_run(args.outdir, config=cfg)
    except ViewerError as e:
        print(f"online3r-view: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    try:
        for note in run.notes:
            print(f"online3r-view: note: {note}", file=sys.stderr)
        print(f"online3r-view: {len(run.keyframes)} keyframes, {viewer.scene.shown_points()} points drawn",
              file=sys.stderr)
        if args.screenshot is not None:
            screenshot(viewer.url, args.screenshot, width=size[0], height=size[1],
                       wait_text=("backend iterations", "last keyframe"), until=map_drawn, clean=True)
            print(f"online3r-view: wrote {args.screenshot}", file=sys.stderr)
            return EXIT_OK
        print(f"online3r-view: open {viewer.url} (Ctrl-C to stop)", flush=True)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        stop.wait()
        return EXIT_OK
    except ViewerError as e:
        print(f"online3r-view: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Exception as e:  # an internal error: one line, exit 1
        print(f"online3r-view: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        viewer.close()


if __name__ == "__main__":
    sys.exit(main())
