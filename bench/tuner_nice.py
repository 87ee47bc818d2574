"""Tracking frames/s and ATE with tuning full vs off, the tuner at niceness 0 vs ``runtime.tuner_nice``, side by side.

    python bench/tuner_nice.py ROOT [--suite shift|indomain] [--sequences A B ...] [--nice 10] [--rounds 1]

Per sequence (of the synthetic suite under ROOT, ``online3r-synth --suite``; the in-domain suite includes the demo
sequence) and round, three multiprocess app runs one after the other with the network predictor, calibrated:
``off``, ``full`` with the tuner at niceness 0, ``full`` with ``--nice``; so that load on the machine affects the
three alike. Prints per run ATE (% of the path), frames/s and its ratio to ``off``, and the means over the runs;
writes ``OUT/bench_tuner_nice.json`` (``--out``, default ``runs/bench_tuner_nice``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from app.bench import SUITES, _run_one, find_sequences  # noqa: E402
from app.config import RunConfig, config_from_dict  # noqa: E402
from app.demo import demo_checkpoint  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("root", type=Path, help="suite root (online3r-synth --suite NAME --out ROOT)")
    p.add_argument("--suite", default="indomain", choices=("shift", "indomain"))
    p.add_argument("--sequences", nargs="+", help="only these sequences")
    p.add_argument("--nice", type=int, default=10, help="runtime.tuner_nice of the niced case (default 10)")
    p.add_argument("--rounds", type=int, default=1, help="rounds over the sequences (default 1)")
    p.add_argument("--max-frames", type=int, default=None, help="at most N frames per run")
    p.add_argument("--checkpoint", default=None, help="network (default: the bundled demo network)")
    p.add_argument("--image-size", type=int, default=0,
                   help="network input size (default 0: the sequences' own 128x96, the demo network's, as "
                        "online3r-bench feeds these suites; 512 would upscale them four times)")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "bench_tuner_nice")
    args = p.parse_args(argv)
    suite = SUITES[args.suite]
    present, _ = find_sequences(suite, args.root, args.sequences)
    ckpt = args.checkpoint or str(demo_checkpoint())
    cases = [("off", "off", 0), ("full/nice0", "full", 0), (f"full/nice{args.nice}", "full", args.nice)]
    rows = []
    for rnd in range(args.rounds):
        for name, path in present:
            fps_off = None
            for label, mode, nice in cases:
                cfg = config_from_dict({"source": {"dataset": str(path), "dataset_format": suite.fmt,
                                                   "max_frames": args.max_frames},
                                        "model": {"predictor": "network", "checkpoint": ckpt,
                                                  "image_size": args.image_size},
                                        "tuning": {"mode": mode}, "runtime": {"tuner_nice": nice},
                                        "calibrated": True}, base=RunConfig())
                print(f"bench/tuner_nice: round {rnd} {name} {label} ...", file=sys.stderr, flush=True)
                r = _run_one(cfg, name=name, path=path, out=args.out / f"r{rnd}" / name / label.replace("/", "_"),
                             geometry=False)
                r.update(case=label, round=rnd)
                if mode == "off":
                    fps_off = r.get("fps")
                if fps_off and r.get("fps"):
                    r["fps_vs_off"] = r["fps"] / fps_off
                rows.append(r)
                print(f"  {name:18s} {label:12s} ATE {r.get('ate_pct', float('nan')):6.2f} %  "
                      f"{r.get('fps') or 0:5.2f} frames/s  x{r.get('fps_vs_off', float('nan')):.3f} of off  "
                      f"tuner nice {r.get('tuner_nice', '-')}", flush=True)
    print("\n| case | runs | ATE (% path), mean | frames/s, mean | frames/s / off, mean |\n|---|---|---|---|---|")
    summary = {}
    for label, _, _ in cases:
        rs = [r for r in rows if r["case"] == label and r.get("fps")]
        ate = [r["ate_pct"] for r in rs if r.get("ate_pct") is not None]
        ratio = [r["fps_vs_off"] for r in rs if r.get("fps_vs_off")]
        summary[label] = {"runs": len(rs), "ate_pct": sum(ate) / len(ate) if ate else None,
                          "fps": sum(r["fps"] for r in rs) / len(rs) if rs else None,
                          "fps_vs_off": sum(ratio) / len(ratio) if ratio else None}
        s = summary[label]
        print(f"| {label} | {s['runs']} | {s['ate_pct'] or float('nan'):.2f} | {s['fps'] or float('nan'):.2f} | "
              f"{s['fps_vs_off'] or float('nan'):.3f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_tuner_nice.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
