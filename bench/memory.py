"""Memory per process of a long run: who holds keyframe arrays, and how much each process grows per keyframe.

    python bench/memory.py                          # synthetic apartment, 1500 frames vs 300, oracle, multiprocess
    python bench/memory.py --frames 1500 --short 300 --width 224 --height 160 --fps 30

Renders one synthetic sequence with ``online3r-synth`` (``--frames`` frames, fixed ``--seed``, at the demo's
128x96 by default; kept in ``--out/sequence`` and reused), then runs ``online3r-app`` on it twice, headless, in the
same invocation: on its first ``--short`` frames and on all of them, with a keyframe whenever fewer than
``--match-frac-thresh`` of the pixels match the last keyframe (``frontend.tracking.match_frac_thresh``; 0.8 gives
about one keyframe per ten frames on the default sequence, against one per 150 at the default 0.333, so that the
two runs differ by many keyframes). Each worker reports its peaks in ``summary.json`` (``memory``, ``ipc.memory``):
the private (anonymous) peak and the resident peak with shared pages. The table shows both runs per process and the
growth of the private peak per keyframe between them, against the bytes of one keyframe's arrays in the shared
buffer (``rgb`` + ``pointmap`` + ``conf``): a process that keeps its own copy of every keyframe's arrays grows by
about 1x (or more, with derived copies such as the network input), one that reads the shared buffer by much less.
The buffer itself is the shared memory of the tracker (its creator).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from app.config import config_from_dict  # noqa: E402
from app.run import run  # noqa: E402

MB = 1024 * 1024


def render(out: Path, *, frames: int, seed: int, width: int, height: int, family: str, fps: float) -> Path:
    """The sequence folder (rendered once by ``online3r-synth``; a folder with ``groundtruth.txt`` is reused)."""
    if (out / "groundtruth.txt").exists():
        return out
    cmd = [sys.executable, "-m", "synth.cli", "--out", str(out), "--seed", str(seed), "--frames", str(frames),
           "--family", family, "--width", str(width), "--height", str(height), "--fps", str(fps), "--no-video"]
    subprocess.run(cmd, check=True, cwd=REPO)
    return out


def run_once(seq: Path, out: Path, *, frames: int, tuning: str, predictor: str, thresh: float) -> dict:
    """One headless multiprocess run on the first ``frames`` frames; its ``summary.json``."""
    cfg = config_from_dict({
        "source": {"dataset": str(seq), "max_frames": frames},
        "model": {"predictor": predictor, "image_size": 0},  # the sequence's own size (the demo network's)
        "tuning": {"mode": tuning},
        "frontend": {"tracking": {"match_frac_thresh": thresh}},
        "viewer": {"enabled": False},
        "output": {"out": str(out), "keyframe_files": False}})
    code = run(cfg)
    summary = json.loads((out / "summary.json").read_text())
    if code != 0:
        raise SystemExit(f"bench/memory.py: the run on {frames} frames ended with exit code {code}")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=1500, help="frames of the long run (and of the sequence)")
    p.add_argument("--short", type=int, default=300, help="frames of the short run")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the rendered path (walking speed 0.6 m/s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--family", default="apartment")
    p.add_argument("--match-frac-thresh", type=float, default=0.8, help="new keyframe below this match fraction")
    p.add_argument("--tuning", default="off", help="tuning mode of both runs (off: the oracle has no network)")
    p.add_argument("--predictor", default="oracle", choices=("oracle", "network"))
    p.add_argument("--out", type=Path, default=REPO / "runs" / "bench_memory")
    a = p.parse_args(argv)
    if not 0 < a.short < a.frames:
        print("bench/memory.py: need 0 < --short < --frames", file=sys.stderr)
        return 2
    seq = render(a.out / "sequence", frames=a.frames, seed=a.seed, width=a.width, height=a.height, family=a.family,
                 fps=a.fps)
    short = run_once(seq, a.out / f"run_{a.short}", frames=a.short, tuning=a.tuning, predictor=a.predictor,
                     thresh=a.match_frac_thresh)
    long = run_once(seq, a.out / f"run_{a.frames}", frames=a.frames, tuning=a.tuning, predictor=a.predictor,
                    thresh=a.match_frac_thresh)
    kf_bytes = a.width * a.height * (3 + 12 + 4)
    dk = long["keyframes"] - short["keyframes"]
    print(f"\nmemory per process, {a.family} seed {a.seed} {a.width}x{a.height}, predictor {a.predictor}, tuning "
          f"{a.tuning}, multiprocess; keyframes {short['keyframes']} ({a.short} frames) -> {long['keyframes']} "
          f"({a.frames} frames); one keyframe's arrays: {kf_bytes / 1024:.0f} KiB")
    print("| process | private peak MiB (short -> long) | resident peak MiB (short -> long) | shared MiB (long) | "
          "private growth per keyframe KiB | x keyframe arrays |")
    print("|---|---|---|---|---|---|")
    rows = []
    for role in sorted(set(short.get("memory", {})) | set(long.get("memory", {}))):
        s, lg = short["memory"].get(role, {}), long["memory"].get(role, {})
        if not s or not lg:
            continue
        grow = (lg["peak_private_bytes"] - s["peak_private_bytes"]) / dk if dk > 0 else float("nan")
        rows.append({"process": role, "short": s, "long": lg, "growth_per_keyframe_bytes": grow})
        print(f"| {role} | {s['peak_private_bytes'] / MB:.0f} -> {lg['peak_private_bytes'] / MB:.0f} | "
              f"{s.get('peak_rss_bytes', 0) / MB:.0f} -> {lg.get('peak_rss_bytes', 0) / MB:.0f} | "
              f"{lg.get('shared_bytes', 0) / MB:.0f} | {grow / 1024:.0f} | {grow / kf_bytes:.2f} |")
    (a.out / "bench_memory.json").write_text(json.dumps(
        {"frames": [a.short, a.frames], "keyframes": [short["keyframes"], long["keyframes"]],
         "keyframe_bytes": kf_bytes, "rows": rows}, indent=2))
    print(f"results: {a.out / 'bench_memory.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
