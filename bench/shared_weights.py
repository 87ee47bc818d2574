"""Memory per process with one shared copy of the frozen network against one copy per user, side by side.

    python bench/shared_weights.py                                   # the bundled demo network
    python bench/shared_weights.py --vitl /tmp/vitl_random.pth       # and an official-format ViT-L checkpoint
    python bench/random_official.py /tmp/vitl_random.pth             # (writes such a file, random weights, 2.7 GB)

Runs ``online3r-app`` headless on the demo sequence, tuning full, with the network predictor, once with
``--model.share_weights false`` (the tracker, the backend and the tuner each load their own copy) and once with the
default (one copy: shared memory between processes, one module in ``--single-process``), in multiprocess and
single-process mode (``--modes``), and prints each process's private (anonymous) memory peak and resident peak from
``summary.json`` (``memory``, ``ipc.memory``) for both, and their sums. Shared pages (the weights' segment, the
keyframe buffer) are not private: a process that maps the shared weights holds no copy of its own. The ViT-L runs use
``--image-size 224`` (``--vitl-size``). The matching kernels run eagerly (``ONLINE3R_KERNELS=eager``: this measures
memory, and torch.compile's start-up would take minutes with a large network on a small CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MB = 1024 * 1024
DEMO_NET = REPO / "model" / "weights" / "demo.safetensors"


def run_app(out: Path, *, checkpoint: Path, share: bool, single: bool, frames: int, image_size: int | None,
            timeout_s: float) -> dict:
    """One headless run of the app; its ``summary.json`` (exit code checked)."""
    cmd = [sys.executable, "-m", "app.cli", "--demo", "--checkpoint", str(checkpoint), "--predictor", "network",
           "--tuning", "full", "--no-viewer", "--max-frames", str(frames), "--out", str(out),
           "--model.share_weights", "true" if share else "false", "--runtime.worker_timeout_s", "3000",
           "--runtime.stop_timeout_s", "1200", "--runtime.startup_timeout_s", "3000"]
    if image_size is not None:
        cmd += ["--image-size", str(image_size)]
    if single:
        cmd.append("--single-process")
    env = {**os.environ, "ONLINE3R_KERNELS": "eager", "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)
    if proc.returncode != 0:
        raise SystemExit(f"bench/shared_weights.py: {' '.join(cmd)} ended with exit code {proc.returncode}:\n"
                         f"{proc.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    summary["_bench_seconds"] = time.perf_counter() - t0
    return summary


def _mib(x: float | None) -> str:
    return "-" if x is None else f"{x / MB:.0f}"


def table(name: str, mode: str, own: dict, shared: dict) -> list[dict]:
    """Print one network's and mode's rows; return them."""
    print(f"\n{name}, {mode}, tuning full, {own['frames']} frames (own copies: {own['_bench_seconds']:.0f} s; "
          f"shared: {shared['_bench_seconds']:.0f} s)")
    print("| process | private peak MiB: own copies | shared weights | resident peak MiB: own copies | shared "
          "weights | shared MiB (shared run) |")
    print("|---|---|---|---|---|---|")
    rows = []
    roles = sorted(set(own["memory"]) | set(shared["memory"]))
    tot = [0.0, 0.0, 0.0, 0.0]
    for role in roles:
        a, b = own["memory"].get(role, {}), shared["memory"].get(role, {})
        vals = [a.get("peak_private_bytes"), b.get("peak_private_bytes"), a.get("peak_rss_bytes"),
                b.get("peak_rss_bytes")]
        for k, v in enumerate(vals):
            tot[k] += v or 0
        print(f"| {role} | {_mib(vals[0])} | {_mib(vals[1])} | {_mib(vals[2])} | {_mib(vals[3])} | "
              f"{_mib(b.get('shared_bytes'))} |")
        rows.append({"process": role, "own": a, "shared": b})
    print(f"| **all** | {_mib(tot[0])} | {_mib(tot[1])} | {_mib(tot[2])} | {_mib(tot[3])} | |")
    info = shared.get("worker_info", {})
    inodes = {r: (v.get("weights") or {}).get("mapping", {}).get("inode") for r, v in info.items()
              if isinstance(v, dict) and v.get("weights")}
    if inodes:
        print(f"shared segment (inode) per worker: {inodes}")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vitl", type=Path, help="an official-format ViT-L .pth (bench/random_official.py writes one)")
    p.add_argument("--vitl-size", type=int, default=224, choices=(224, 512), help="--image-size of the ViT-L runs")
    p.add_argument("--frames", type=int, default=3, help="frames per run")
    p.add_argument("--modes", nargs="+", default=["multiprocess", "single-process"],
                   choices=("multiprocess", "single-process"))
    p.add_argument("--vitl-modes", nargs="+", choices=("multiprocess", "single-process"),
                   help="modes of the ViT-L runs (default: --modes)")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "bench_shared_weights")
    a = p.parse_args(argv)
    if a.vitl is not None and not a.vitl.is_file():
        print(f"bench/shared_weights.py: {a.vitl} is not a file", file=sys.stderr)
        return 2
    nets = [("demo network", DEMO_NET, None, a.modes)]
    if a.vitl is not None:
        nets.append((f"ViT-L ({a.vitl.name}) at {a.vitl_size}", a.vitl, a.vitl_size, a.vitl_modes or a.modes))
    results = []
    for name, ckpt, size, modes in nets:
        for mode in modes:
            single = mode == "single-process"
            runs = {}
            for share in (False, True):
                tag = f"{ckpt.stem}_{mode}_{'shared' if share else 'own'}"
                runs[share] = run_app(a.out / tag, checkpoint=ckpt, share=share, single=single, frames=a.frames,
                                      image_size=size, timeout_s=a.timeout)
            results.append({"network": name, "mode": mode,
                            "rows": table(name, mode, runs[False], runs[True])})
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bench_shared_weights.json").write_text(json.dumps(results, indent=2))
    print(f"results: {a.out / 'bench_shared_weights.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
