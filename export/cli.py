"""``online3r-export RUN_DIR --format colmap|nerfstudio --out DIR``: a run's poses, images and points for COLMAP-based
tools (Gaussian splatting, MVS) or nerfstudio. See ``docs/export.md``.

Exit codes: 0 ok, 1 internal error, 2 bad input (not a run folder, no keyframes, pycolmap missing, the input gone),
130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from export import FORMATS
from export.errors import ExportError
from export.run_export import DEFAULT_MAX_POINTS, export_run

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = argparse.ArgumentParser(prog="online3r-export",
                                description="Export an Online3R run as a COLMAP model or a nerfstudio dataset.")
    p.add_argument("run_dir", type=Path, help="output folder of an online3r-app run (its --out)")
    p.add_argument("--format", required=True, choices=FORMATS, help="colmap: sparse/0 + images/ (needs pycolmap); "
                   "nerfstudio: transforms.json + images/ + sparse_pc.ply")
    p.add_argument("--out", required=True, type=Path, help="folder to write (new, empty, or an earlier export)")
    p.add_argument("--frames", choices=("keyframes", "all"), default="keyframes",
                   help="keyframes (default), or every tracked frame (read again from the run's input)")
    p.add_argument("--images", choices=("working", "source"), default="working",
                   help="working: the tracker's resolution (default); source: the input's resolution, intrinsics "
                   "scaled to it (read again from the run's input)")
    p.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS,
                   help=f"cap on exported points, by voxel downsampling (default {DEFAULT_MAX_POINTS})")
    p.add_argument("--text", action="store_true", help="COLMAP text files instead of binary")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``online3r-export``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        result = export_run(args.run_dir, out=args.out, format=args.format, frames=args.frames,
                            images=args.images, max_points=args.max_points, text=args.text)
    except ExportError as e:
        print(f"online3r-export: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except Exception as e:  # an internal error: one line, exit 1
        print(f"online3r-export: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_ERROR
    for note in result.notes:
        print(f"online3r-export: note: {note}", file=sys.stderr)
    print(f"online3r-export: {result.message()}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
