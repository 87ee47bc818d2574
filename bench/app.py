"""End-to-end frames/s of online3r-app: tuning off vs full, viewer off vs on, measured side by side in one run.

    python bench/app.py                       # the bundled demo (or the 7-Scenes excerpt in ../shared), 30 frames
    python bench/app.py --dataset DIR --max-frames 100 --checkpoint net.pth --device cuda

Each case is one full multiprocess run of the app (``--single-process`` to compare the in-process driver); the
figure is the tracked frames per second between the first and the last tracked frame (``summary.json`` ``fps``),
so process start-up is excluded; the wall time including start-up is printed too. Ratios are relative to the first
case. Results also go to ``--out/bench_app.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _default_dataset() -> Path | None:
    from app.demo import demo_sequence

    seq = demo_sequence()
    if seq is not None:
        return seq
    shared = Path(os.environ.get("ONLINE3R_SHARED", REPO.parent / "shared"))
    p = shared / "data" / "7scenes_redkitchen"
    return p if p.is_dir() else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", type=Path, help="sequence folder (default: demo, else the shared 7-Scenes excerpt)")
    p.add_argument("--max-frames", type=int, default=30)
    p.add_argument("--predictor", choices=("network", "oracle"), default=None,
                   help="default: network when a checkpoint is available, else oracle")
    p.add_argument("--checkpoint", help="network checkpoint (default: the demo network)")
    p.add_argument("--device", default="auto")
    p.add_argument("--image-size", type=int, default=None, choices=(0, 224, 512),
                   help="network input (0 = the source's own size); default 0 on the bundled demo, else 512")
    p.add_argument("--single-process", action="store_true")
    p.add_argument("--cases", nargs="+", default=["off/noviewer", "full/noviewer", "off/viewer", "full/viewer"],
                   help="tuning/viewer cases to run, e.g. off/noviewer full/viewer")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)

    from app.config import RunConfig
    from app.demo import demo_checkpoint
    from app.run import run

    dataset = args.dataset or _default_dataset()
    if dataset is None:
        print("bench/app.py: no sequence: pass --dataset DIR", file=sys.stderr)
        return 2
    from app.demo import DEMO_NETWORK_TRACKS, demo_sequence

    on_demo = demo_sequence() is not None and Path(dataset).resolve() == demo_sequence().resolve()
    if args.image_size is None:
        args.image_size = 0 if on_demo else 512
    # the network only when one is named, or the bundled one tracks (else its frames are all lost: no figure)
    use_net = args.checkpoint is not None or (DEMO_NETWORK_TRACKS and demo_checkpoint() is not None)
    predictor = args.predictor or ("network" if use_net else "oracle")
    out_root = args.out or Path(tempfile.mkdtemp(prefix="bench-app-"))
    rows = []
    for case in args.cases:
        tuning, viewer = case.split("/")
        cfg = RunConfig()
        cfg.source.dataset = str(dataset)
        cfg.source.max_frames = args.max_frames
        cfg.model.predictor = predictor
        cfg.model.checkpoint = args.checkpoint
        cfg.model.device = args.device
        cfg.model.image_size = args.image_size
        cfg.tuning.mode = tuning
        cfg.viewer.enabled = viewer == "viewer"
        cfg.viewer.port = 0
        cfg.runtime.single_process = args.single_process
        cfg.output.out = str(out_root / case.replace("/", "_"))
        t0 = time.perf_counter()
        code = run(cfg)
        wall = time.perf_counter() - t0
        s = json.loads((Path(cfg.output.out) / "summary.json").read_text())
        rows.append({"case": case, "exit_code": code, "fps": s["fps"], "frames": s["frames"],
                     "keyframes": s["keyframes"], "wall_s": round(wall, 2), "roles": s["roles"],
                     "ms_per_frame": s["stage_ms_per_frame"], "device": s["device"], "tuning_steps":
                     s["tuning"]["steps"], "ate_rmse": s.get("ate_rmse")})
    base = rows[0]["fps"] or float("nan")
    print(f"\nonline3r-app end to end on {dataset} ({args.max_frames} frames, predictor {predictor}, "
          f"{args.image_size} px, {'single-process' if args.single_process else 'multiprocess'}, "
          f"device {rows[0]['device']})")
    print("| case | frames/s | ratio | frames | keyframes | tuning steps | wall s (incl. start-up) | workers |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = r["fps"] / base if base == base and base > 0 else float("nan")
        print(f"| {r['case']} | {r['fps']:.2f} | {ratio:.2f} | {r['frames']} | {r['keyframes']} | "
              f"{r['tuning_steps']} | {r['wall_s']:.1f} | {'+'.join(r['roles'])} |")
    (out_root / "bench_app.json").write_text(json.dumps(rows, indent=2))
    print(f"\nper-stage ms/frame of the first case: {rows[0]['ms_per_frame']}")
    print(f"results: {out_root / 'bench_app.json'}")
    return 0 if all(r["exit_code"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
