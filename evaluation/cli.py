"""``online3r-eval``: trajectory (``ate``) and reconstruction (``recon``) metrics from files.

    online3r-eval ate --gt GT.txt --est EST.txt [--align sim3|se3|none] [--max-diff 0.01] [--json] [--plot DIR]
    online3r-eval recon --gt GT.ply --est EST.ply [--threshold 0.5] [--est-traj EST.txt --gt-traj GT.txt] [--json]

Exit codes: 0 ok, 1 internal error, 2 bad input, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from evaluation.plots import plot_trajectory
from evaluation.ply import PlyError, read_ply
from evaluation.reconstruction import reconstruction_metrics
from evaluation.trajectory import ALIGNMENTS, TrajectoryEvalError, evaluate_files
from evaluation.tum_io import TrajectoryFileError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="online3r-eval", description="Trajectory and reconstruction metrics.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    a = sub.add_parser("ate", help="ATE / RPE of a TUM trajectory against ground truth (evo; Umeyama alignment)")
    a.add_argument("--gt", required=True, help="ground-truth TUM file (timestamp tx ty tz qx qy qz qw)")
    a.add_argument("--est", required=True, help="estimated TUM file (same timestamp units)")
    a.add_argument("--align", default="sim3", choices=ALIGNMENTS, help="alignment before the error (default sim3)")
    a.add_argument("--max-diff", type=float, default=0.01, help="max timestamp difference for association")
    a.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    a.add_argument("--plot", metavar="DIR", help="write trajectory_top.png and ate_over_time.png into DIR")
    r = sub.add_parser("recon", help="Accuracy / Completion / Chamfer between two point clouds (PLY)")
    r.add_argument("--gt", required=True, help="ground-truth point cloud (PLY)")
    r.add_argument("--est", required=True, help="estimated point cloud (PLY), same frame as the ground truth")
    r.add_argument("--threshold", type=float, default=0.5, help="outlier distance, metres (default 0.5)")
    r.add_argument("--est-traj", help="estimated TUM trajectory in the cloud's frame: with --gt-traj, the cloud is "
                   "first moved by the Sim(3) that aligns this trajectory to the ground truth")
    r.add_argument("--gt-traj", help="ground-truth TUM trajectory (see --est-traj)")
    r.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    return p


def _run(args: argparse.Namespace) -> dict:
    if args.command == "ate":
        if not args.max_diff > 0:
            raise TrajectoryEvalError(f"--max-diff must be > 0, got {args.max_diff}")
        res = evaluate_files(args.gt, args.est, align=args.align, max_diff=args.max_diff)
        out = res.summary()
        if args.plot:
            out["plots"] = [str(p) for p in plot_trajectory(res, args.plot)]
        return out
    gt, _ = read_ply(args.gt)
    est, _ = read_ply(args.est)
    if (args.est_traj is None) != (args.gt_traj is None):
        raise TrajectoryEvalError("--est-traj and --gt-traj go together")
    extra = {}
    if args.est_traj is not None:
        res = evaluate_files(args.gt_traj, args.est_traj, align="sim3")
        est = res.scale * est @ res.rotation.T + res.translation
        extra = {"alignment_scale": res.scale, "ate_rmse": res.ate_rmse}
    return {**reconstruction_metrics(est, gt, threshold=args.threshold).summary(), **extra}


def _print(out: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(out))
        return
    for k, v in out.items():
        print(f"{k:20s} {v:.6f}" if isinstance(v, float) else f"{k:20s} {v}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        _print(_run(args), args.json)
    except (TrajectoryFileError, TrajectoryEvalError, PlyError, ValueError, OSError) as e:
        print(f"online3r-eval: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # noqa: BLE001 - last resort: one line, exit 1
        print(f"online3r-eval: internal error: {e.__class__.__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
