"""``online3r-synth``: render a procedural indoor sequence with exact ground truth.

    online3r-synth --out DIR [--seed N] [--frames N] [--family NAME] [--width W --height H] [--fps F]
                   [--loop | --no-loop] [--noise S] [--no-video] [--no-cloud] [--list-families]
    online3r-synth --suite shift|indomain --out ROOT [--frames N] [--width W --height H] [--overwrite]

``--suite`` renders a whole named suite of :mod:`synth.suites` (fixed seeds; 150 frames at 128x96 unless
``--frames`` / ``--width`` / ``--height`` say otherwise; no video unless ``--video``) into ``ROOT/<sequence>/``,
keeping sequences already complete there.

Exit codes: 0 ok, 1 internal error, 2 bad input, 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from synth.families import FAMILIES
from synth.sequence import SynthConfig, generate_sequence
from synth.suites import SUITE_FRAMES, SUITE_SIZE, SUITES, suite_configs, write_suite


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    d = SynthConfig(out=Path("."))
    p = _Parser(prog="online3r-synth", description="Procedural indoor scenes with exact ground truth (TUM layout, "
                "mp4, gt.ply).")
    p.add_argument("--out", help="output folder")
    p.add_argument("--seed", type=int, default=d.seed, help="scene and path seed (default 0)")
    p.add_argument("--suite", choices=sorted(SUITES), help="render a named suite of sequences into --out ROOT "
                   "(shift: held-out families and a wide-angle lens; indomain: training families)")
    p.add_argument("--overwrite", action="store_true", help="with --suite: render sequences already complete again")
    p.add_argument("--video", action="store_true", help="with --suite: also write video.mp4")
    p.add_argument("--frames", type=int, default=None,
                   help=f"number of frames (default {d.frames}; {SUITE_FRAMES} with --suite)")
    p.add_argument("--family", default=d.family, help=f"scene family: {', '.join(FAMILIES)} (default apartment)")
    p.add_argument("--width", type=int, default=None, help=f"image width (default {d.width}; {SUITE_SIZE[0]} with "
                   "--suite)")
    p.add_argument("--height", type=int, default=None, help=f"image height (default {d.height}; {SUITE_SIZE[1]} "
                   "with --suite)")
    p.add_argument("--fps", type=float, default=d.fps, help="frame rate (default 30)")
    p.add_argument("--hfov-deg", type=float, default=d.hfov_deg, help="horizontal field of view (default 65)")
    p.add_argument("--noise", type=float, default=d.noise, help="colour noise std in [0, 1] units (default 0)")
    loop = p.add_mutually_exclusive_group()
    loop.add_argument("--loop", dest="loop", action="store_const", const=True, default=None,
                      help="close a loop back to the start")
    loop.add_argument("--no-loop", dest="loop", action="store_const", const=False, help="an open path")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads for rendering (default 1)")
    p.add_argument("--no-video", action="store_true", help="do not write video.mp4")
    p.add_argument("--no-cloud", action="store_true", help="do not write gt.ply")
    p.add_argument("--list-families", action="store_true", help="list the scene families and exit")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    if args.list_families:
        for name, fam in FAMILIES.items():
            print(f"{name:10s} {'held-out' if fam.held_out else 'train   '} {fam.description}")
        return 0
    if not args.out:
        print("online3r-synth: error: --out DIR is required", file=sys.stderr)
        return 2
    if args.suite:
        return _suite(args)
    d = SynthConfig(out=Path("."))
    cfg = SynthConfig(out=Path(args.out), seed=args.seed, family=args.family,
                      frames=d.frames if args.frames is None else args.frames,
                      width=d.width if args.width is None else args.width,
                      height=d.height if args.height is None else args.height, fps=args.fps, loop=args.loop,
                      hfov_deg=args.hfov_deg, noise=args.noise,
                      video=not args.no_video, point_cloud=not args.no_cloud, threads=args.threads)
    try:
        cfg.validate()
        if Path(args.out).exists() and not Path(args.out).is_dir():
            raise ValueError(f"--out {args.out} exists and is not a folder")
        res = generate_sequence(cfg)
    except ValueError as e:
        print(f"online3r-synth: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"online3r-synth: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # noqa: BLE001 - last resort: one line, exit 1
        print(f"online3r-synth: internal error: {e.__class__.__name__}: {e}", file=sys.stderr)
        return 1
    print(f"wrote {res.frames} frames to {res.out} in {res.seconds:.1f} s wall, {res.cpu_seconds:.1f} s CPU "
          f"({res.frames / max(res.seconds, 1e-9):.1f} frames/s overall, "
          f"{res.frames / max(res.render_seconds, 1e-9):.1f} frames/s rendering)")
    return 0


def _suite(args: argparse.Namespace) -> int:
    """``--suite NAME --out ROOT``: every sequence of the suite, skipping those already complete."""
    frames = SUITE_FRAMES if args.frames is None else args.frames
    width = SUITE_SIZE[0] if args.width is None else args.width
    height = SUITE_SIZE[1] if args.height is None else args.height
    try:
        for cfg in suite_configs(args.suite, args.out, frames=frames, width=width, height=height):
            cfg.validate()
        if Path(args.out).exists() and not Path(args.out).is_dir():
            raise ValueError(f"--out {args.out} exists and is not a folder")
        results = write_suite(args.suite, args.out, frames=frames, width=width, height=height, video=args.video,
                              threads=args.threads, overwrite=args.overwrite)
    except (ValueError, OSError) as e:
        print(f"online3r-synth: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    for cfg, res in zip(suite_configs(args.suite, args.out, frames=frames, width=width, height=height), results,
                        strict=True):
        print(f"{cfg.out}: " + ("kept (already complete)" if res is None else
                                f"wrote {res.frames} frames in {res.seconds:.1f} s"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
