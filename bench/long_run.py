"""A long run in bounded memory and time: thousands of frames of a synthetic loop, per-block figures while it runs.

    python bench/long_run.py                       # 3000 frames at 128x96, oracle, multiprocess, tuning off
    python bench/long_run.py --frames 600 --out runs/long_run/short --compare-first 300

The sequence: one closed loop around a synthetic apartment (``online3r-synth --loop``, fixed ``--seed``, ``--lap``
frames at ``--fps``), walked again and again until ``--frames`` frames (the images of lap 2, 3, ... are lap 1's,
timestamps and ground truth continue), so that later laps revisit mapped places (loop closures read old keyframes).
Rendered once into ``<cache>/<name>/lap`` and tiled into ``<cache>/<name>/seq_<frames>`` (symbolic links;
``--cache`` default ``runs/long_run``); both are reused while they exist.

The run: ``online3r-app`` in this process (``app.run.run``), multiprocess, headless (no viewer), the oracle predictor
(depth + ground truth: no network, so the figures are the SLAM system's own), tuning off, a keyframe whenever fewer
than ``--match-frac-thresh`` of the pixels match the last keyframe (0.8: about one per ten frames here), and
``output.telemetry_every`` = ``--every`` (``app/telemetry.py``: every 100 frames by default, a line with every
process's private memory from its newest heartbeat and the backend's solve seconds).

Printed: a table per ``--block`` frames (frames/s over the block, backend solves in it and their mean / max seconds,
each process's private memory at the block's end, the keyframe buffer's bytes), then the growth: all processes'
private memory together (the sum of their ``RssAnon``) against keyframes, fitted by least squares over the lines from
frame ``--compare-first`` on and compared with that frame's figure, in KiB per added keyframe (also per process); the
frames/s after ``--compare-first`` over the frames/s before; solves against keyframes; and whether the app had to cut
the backend's drain at the end. The keyframe buffer is counted apart: its pages are shared by every process that
maps them (``RssShmem``), in no process's private memory; ``buffer`` is what its files hold.
Results also go to ``--out/long_run.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from app.config import config_from_dict  # noqa: E402
from app.run import run  # noqa: E402
from app.telemetry import read_telemetry  # noqa: E402

MIB = 2**20


def render_lap(out: Path, *, frames: int, seed: int, width: int, height: int, family: str, fps: float) -> Path:
    """One closed loop rendered by ``online3r-synth`` into ``out`` (kept and reused once ``groundtruth.txt`` exists)."""
    if (out / "groundtruth.txt").exists():
        return out
    cmd = [sys.executable, "-m", "synth.cli", "--out", str(out), "--seed", str(seed), "--frames", str(frames),
           "--family", family, "--width", str(width), "--height", str(height), "--fps", str(fps), "--loop",
           "--no-video", "--no-cloud"]
    subprocess.run(cmd, check=True, cwd=REPO)
    return out


def _rows(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def tile(lap: Path, out: Path, *, frames: int, fps: float) -> Path:
    """The sequence of ``frames`` frames that walks ``lap`` again and again (made once, reused): TUM lists and ground
    truth with continuing timestamps, images as relative symbolic links to the lap's."""
    if (out / "groundtruth.txt").exists():
        return out
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        for p in sorted(tmp.rglob("*"), reverse=True):
            p.unlink() if not p.is_dir() or p.is_symlink() else p.rmdir()
    (tmp / "rgb").mkdir(parents=True)
    (tmp / "depth").mkdir()
    rgb, depth, gt = _rows(lap / "rgb.txt"), _rows(lap / "depth.txt"), _rows(lap / "groundtruth.txt")
    n = len(rgb)
    if not n or len(depth) != n or len(gt) != n:
        raise SystemExit(f"bench/long_run.py: {lap} is not a complete sequence; delete it and run again")
    lines = {"rgb": ["# color images", "# timestamp filename"],
             "depth": ["# depth maps (uint16, 5000 per metre)", "# timestamp filename"],
             "gt": ["# ground truth trajectory (T_world_cam)", "# timestamp tx ty tz qx qy qz qw"]}
    for f in range(frames):
        k = f % n
        ts = f"{f / fps:.6f}"
        for kind, src in (("rgb", rgb[k][1]), ("depth", depth[k][1])):
            name = f"{kind}/{ts}.png"
            os.symlink(os.path.relpath(lap / src, (tmp / name).parent), tmp / name)
            lines[kind].append(f"{ts} {name}")
        lines["gt"].append(" ".join([ts, *gt[k][1:]]))
    (tmp / "rgb.txt").write_text("\n".join(lines["rgb"]) + "\n")
    (tmp / "depth.txt").write_text("\n".join(lines["depth"]) + "\n")
    for extra in ("calibration.yaml", "scene.yaml"):
        if (lap / extra).exists():
            (tmp / extra).write_text((lap / extra).read_text())
    (tmp / "groundtruth.txt").write_text("\n".join(lines["gt"]) + "\n")
    tmp.rename(out)
    return out


def run_sequence(seq: Path, out: Path, *, frames: int, thresh: float, every: int) -> dict:
    """One headless multiprocess oracle run over ``frames`` frames of ``seq``; its ``summary.json``."""
    cfg = config_from_dict({
        "source": {"dataset": str(seq), "max_frames": frames},
        "model": {"predictor": "oracle", "image_size": 0},  # the sequence's own size
        "tuning": {"mode": "off"},
        "frontend": {"tracking": {"match_frac_thresh": thresh}},
        "viewer": {"enabled": False},
        "output": {"out": str(out), "keyframe_files": False, "telemetry_every": every}})
    code = run(cfg)
    if not (out / "summary.json").exists():
        raise SystemExit(f"bench/long_run.py: the run ended with exit code {code} and wrote no summary")
    summary = json.loads((out / "summary.json").read_text())
    summary["exit_code_seen"] = code
    return summary


def total_private(line: dict) -> int:
    """All processes' private memory together in one telemetry line."""
    return int(sum(line["private_bytes"].values()))


def blocks(lines: list[dict], *, block: int) -> list[dict]:
    """Per ``block`` frames: frames/s, solves and their mean / max seconds, private memory per process at its end."""
    out, prev = [], {"frames": 0, "t_s": 0.0}
    solve_s: list[float] = []
    for ln in lines:
        solve_s += ln["solve_s"]
        if ln["frames"] % block and ln is not lines[-1]:
            continue
        dt = ln["t_s"] - prev["t_s"]
        out.append({"frames": ln["frames"], "keyframes": ln["keyframes"],
                    "fps": (ln["frames"] - prev["frames"]) / dt if dt > 0 else float("nan"),
                    "solves": len(solve_s), "solve_mean_s": float(np.mean(solve_s)) if solve_s else float("nan"),
                    "solve_max_s": float(np.max(solve_s)) if solve_s else float("nan"),
                    "private_bytes": dict(ln["private_bytes"]), "total_private_bytes": total_private(ln),
                    "buffer_bytes": ln.get("buffer_bytes", 0)})
        prev, solve_s = ln, []
    return out


def growth(lines: list[dict], *, first: int) -> dict:
    """Private memory growth per keyframe after frame ``first`` (see the module docstring), in bytes."""
    base = next((ln for ln in lines if ln["frames"] >= first), None)
    later = [ln for ln in lines if ln["frames"] >= first]
    if base is None or len(later) < 2:
        raise SystemExit(f"bench/long_run.py: the run has no telemetry past frame {first}; use a larger --frames "
                         "or a smaller --compare-first")
    kf = np.array([ln["keyframes"] for ln in later], np.float64)
    roles = sorted({r for ln in later for r in ln["private_bytes"]})

    def slope(y: np.ndarray) -> float:
        return float(np.polyfit(kf, y, 1)[0]) if np.ptp(kf) > 0 else float("nan")

    end = later[-1]
    dk = end["keyframes"] - base["keyframes"]
    tot = np.array([total_private(ln) for ln in later], np.float64)
    per_role = {r: slope(np.array([ln["private_bytes"].get(r, 0) for ln in later], np.float64)) for r in roles}
    buf = np.array([ln.get("buffer_bytes", 0) for ln in later], np.float64)
    fps_first = base["frames"] / base["t_s"] if base["t_s"] > 0 else float("nan")
    dt = end["t_s"] - base["t_s"]
    fps_after = (end["frames"] - base["frames"]) / dt if dt > 0 else float("nan")
    return {"first_frames": base["frames"], "first_keyframes": base["keyframes"], "end_frames": end["frames"],
            "end_keyframes": end["keyframes"], "total_private_first_bytes": total_private(base),
            "total_private_end_bytes": total_private(end),
            "fit_bytes_per_keyframe": slope(tot),
            "end_vs_first_bytes_per_keyframe": (total_private(end) - total_private(base)) / dk if dk > 0 else
            float("nan"),
            "per_process_fit_bytes_per_keyframe": per_role, "buffer_fit_bytes_per_keyframe": slope(buf),
            "fps_first": fps_first, "fps_after": fps_after, "fps_ratio": fps_after / fps_first}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=3000, help="frames of the run (default 3000)")
    p.add_argument("--compare-first", type=int, default=600,
                   help="growth and frames/s after this many frames against the figures at it (default 600)")
    p.add_argument("--block", type=int, default=500, help="frames per table row (default 500)")
    p.add_argument("--lap", type=int, default=900, help="frames of one loop (default 900)")
    p.add_argument("--every", type=int, default=100,
                   help="frames between two telemetry lines (--block and --compare-first are multiples of it)")
    p.add_argument("--cache", type=Path, default=REPO / "runs" / "long_run",
                   help="folder of the rendered sequences (reused; default runs/long_run)")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the rendered path (walking speed 0.6 m/s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--family", default="apartment")
    p.add_argument("--match-frac-thresh", type=float, default=0.8, help="new keyframe below this match fraction")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder (default <cache>/<name>/run_<frames>; its files are replaced)")
    a = p.parse_args(argv)
    for name in ("frames", "lap", "block", "width", "height", "every"):
        if getattr(a, name) < 1:
            print(f"bench/long_run.py: --{name} must be >= 1", file=sys.stderr)
            return 2
    if a.compare_first % a.every or a.block % a.every or not 0 < a.compare_first < a.frames:
        print(f"bench/long_run.py: --compare-first and --block must be multiples of --every ({a.every}), and "
              "0 < --compare-first < --frames", file=sys.stderr)
        return 2
    name = f"{a.family}-s{a.seed}-{a.width}x{a.height}-lap{a.lap}-fps{a.fps:g}"
    root = a.cache / name
    lap = render_lap(root / "lap", frames=a.lap, seed=a.seed, width=a.width, height=a.height, family=a.family,
                     fps=a.fps)
    seq = tile(lap, root / f"seq_{a.frames}", frames=a.frames, fps=a.fps)
    out = a.out or root / f"run_{a.frames}"
    s = run_sequence(seq, out, frames=a.frames, thresh=a.match_frac_thresh, every=a.every)
    lines = read_telemetry(out)
    rows = blocks(lines, block=a.block)
    g = growth(lines, first=a.compare_first)
    bk = (s.get("workers") or {}).get("backend") or {}
    log_text = (out / "run.log").read_text() if (out / "run.log").exists() else ""
    drain_cut = "still draining" in log_text
    roles = sorted({r for row in rows for r in row["private_bytes"]})
    print(f"\nlong run: {name}, {a.frames} frames, oracle, multiprocess, tuning off, no viewer; exit code "
          f"{s['exit_code_seen']}; {s['keyframes']} keyframes, ATE {s.get('ate_rmse', float('nan')):.4f} m")
    print("| frames | keyframes | frames/s | solves | solve mean / max s | " +
          " | ".join(f"{r} MiB" for r in roles) + " | all private MiB | buffer MiB |")
    print("|" + "---|" * (7 + len(roles)))
    for row in rows:
        mem = " | ".join(f"{row['private_bytes'].get(r, 0) / MIB:.0f}" for r in roles)
        print(f"| {row['frames']} | {row['keyframes']} | {row['fps']:.1f} | {row['solves']} | "
              f"{row['solve_mean_s']:.3f} / {row['solve_max_s']:.3f} | {mem} | {row['total_private_bytes'] / MIB:.0f}"
              f" | {row['buffer_bytes'] / MIB:.1f} |")
    per = ", ".join(f"{r} {v / 1024:.0f}" for r, v in g["per_process_fit_bytes_per_keyframe"].items())
    print(f"\nall processes' private memory: {g['total_private_first_bytes'] / MIB:.0f} MiB at frame "
          f"{g['first_frames']} ({g['first_keyframes']} keyframes) -> {g['total_private_end_bytes'] / MIB:.0f} MiB at "
          f"frame {g['end_frames']} ({g['end_keyframes']} keyframes): growth {g['fit_bytes_per_keyframe'] / 1024:.0f} "
          f"KiB per added keyframe (least-squares fit from frame {g['first_frames']} on; end vs frame "
          f"{g['first_frames']}: {g['end_vs_first_bytes_per_keyframe'] / 1024:.0f} KiB)")
    print(f"per process (fit, KiB per keyframe): {per}; keyframe buffer (shared, in no process's private memory): "
          f"{g['buffer_fit_bytes_per_keyframe'] / 1024:.0f} KiB per keyframe")
    print(f"frames/s: {g['fps_first']:.1f} over the first {g['first_frames']} frames, {g['fps_after']:.1f} after "
          f"(ratio {g['fps_ratio']:.2f})")
    solves, kfs = s.get("backend_solves", 0), s.get("keyframes", 0)
    print(f"backend: {solves} solves for {kfs} keyframes ({solves / max(kfs, 1):.2f} per keyframe); joined "
          f"{bk.get('keyframes', 0)} of {bk.get('keyframes_received', 0)} received; drain cut at the end: "
          f"{'yes' if drain_cut else 'no'}")
    result = {"name": name, "frames": a.frames, "keyframes": kfs, "solves": solves, "ate_rmse": s.get("ate_rmse"),
              "exit_code": s["exit_code_seen"], "blocks": rows, "growth": g, "drain_cut": drain_cut,
              "backend_keyframes_joined": bk.get("keyframes"), "backend_keyframes_received":
              bk.get("keyframes_received"), "memory_peaks": s.get("memory")}
    (out / "long_run.json").write_text(json.dumps(result, indent=2))
    print(f"results: {out / 'long_run.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
