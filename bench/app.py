"""End-to-end frames/s of online3r-app: tuning off vs full, viewer off vs on, measured side by side in one run.

    python bench/app.py                       # the bundled demo (or the 7-Scenes excerpt in ../shared), 30 frames
    python bench/app.py --dataset DIR --max-frames 100 --checkpoint net.pth --device cuda
    # issue 18's two figures: the demo on the network with tuning full, the compiled (default) against the eager
    # kernels; the 7-Scenes oracle run at 512, tuning off (seconds per frame)
    python bench/app.py --checkpoint model/weights/demo.safetensors --max-frames 150 --rounds 3 \
        --cases full/noviewer/eager full/noviewer
    python bench/app.py --dataset ../shared/data/7scenes_redkitchen/seq-01 --predictor oracle --max-frames 60 \
        --rounds 1 --cases off/noviewer/eager off/noviewer

A case is ``TUNING/VIEWER``, then optionally ``/eager`` (the matcher's eager kernels instead of the default compiled
ones) and any number of ``/LEAF=VALUE`` run-config overrides (VALUE in YAML syntax), e.g.
``full/noviewer/tuning.duty_cycle=0.3/runtime.tuner_sched=idle``; the tuning schedule's levers, side by side:

    python bench/app.py --checkpoint model/weights/demo.safetensors --max-frames 150 --rounds 2 \
        --cases off/noviewer full/noviewer full/noviewer/tuning.duty_cycle=1.0 full/noviewer/runtime.tuner_sched=idle
 Each case is one full multiprocess run of the app (``--single-process`` to compare the in-process driver);
the figure is the tracked frames per second between the first and the last tracked frame (``summary.json`` ``fps``),
so process start-up is excluded; the wall time including start-up is printed too. Cases run in turn, ``--rounds``
times (alternating, so a change in the machine's load hits every case alike); the table shows the median over the
rounds and the ratio to the first case, and "viewer on / off" pairs each ``X/viewer`` case with ``X/noviewer``.

In the viewer cases one headless Chromium (``viewer.browser``; Debian's ``chromium``) has the viewer page open for
the whole run, as a user watching would; it is started before the run and the run waits until it has the page
open (``--browser-wait``, the app's ``--viewer-wait``), so neither its start-up nor the page load is timed. It runs
at ``nice`` ``--browser-nice``, since on a machine that also renders the page in software the browser would
otherwise take the tracker's cores; the CPU seconds the browser used during each run are shown beside the
figures. ``--no-browser`` measures the viewer process alone, ``--viewer-hz`` sets the viewer's refresh cap.
After the table, per case: the tracker's milliseconds per frame by stage (``summary.json`` ``stage_ms_per_frame``)
and the peak private memory of every process in MiB (``summary.json`` ``memory``, ``ipc.memory``). Results also go
to ``--out/bench_app.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from app.bench import summary_row  # noqa: E402
from app.config import config_from_dict  # noqa: E402
from app.demo import DEMO_NETWORK_TRACKS, demo_checkpoint, demo_sequence  # noqa: E402
from app.run import run  # noqa: E402
from viewer.browser import Browser  # noqa: E402


def _default_dataset() -> Path | None:
    seq = demo_sequence()
    if seq is not None:
        return seq
    shared = Path(os.environ.get("ONLINE3R_SHARED", REPO.parent / "shared"))
    p = shared / "data" / "7scenes_redkitchen"
    return p if p.is_dir() else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _open_when_up(browser, port: int, stop: threading.Event) -> None:
    """Point ``browser`` at the viewer as soon as its port accepts connections (the page then stays open)."""
    url = f"http://127.0.0.1:{port}"
    while not stop.is_set():
        try:  # an HTTP request, not a bare connect: viser logs a bare connect as a bad websocket handshake
            with urllib.request.urlopen(url, timeout=1.0):
                break
        except OSError:
            time.sleep(0.1)
    if not stop.is_set():
        browser.open(url)


def _parse_case(case: str) -> tuple[str, str, bool, dict[str, object]] | None:
    """``TUNING/VIEWER[/eager][/LEAF=VALUE...]`` as (tuning, viewer, eager, {leaf: value}); None when malformed."""
    parts = case.split("/")
    if len(parts) < 2:
        return None
    tuning, viewer, *rest = parts
    eager = bool(rest) and rest[0] == "eager"
    overrides: dict[str, object] = {}
    for part in rest[1:] if eager else rest:
        leaf, eq, text = part.partition("=")
        if not eq or not leaf or "." not in leaf:
            return None
        try:
            overrides[leaf] = yaml.safe_load(text)
        except yaml.YAMLError:
            return None
    if tuning not in ("off", "local", "global", "full") or viewer not in ("viewer", "noviewer"):
        return None
    return tuning, viewer, eager, overrides


def _merge(tree: dict, leaf: str, value: object) -> None:
    """Set the dotted ``leaf`` in the nested config dict ``tree``."""
    *parents, last = leaf.split(".")
    node = tree
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value


def _median_or_dash(rows: list[dict], key: str, digits: int = 1) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return f"{statistics.median(vals):.{digits}f}" if vals else "-"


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
                   help="TUNING/VIEWER[/eager] cases to run, e.g. off/noviewer full/viewer full/noviewer/eager "
                        "(eager: the matcher's eager kernels, the path before compiled kernels were the default)")
    p.add_argument("--tracker-threads", type=int, default=None,
                   help="torch threads of the tracker (default: the app's, 0 = every core)")
    p.add_argument("--rounds", type=int, default=2, help="runs of every case (alternating); medians are shown")
    p.add_argument("--no-browser", dest="browser", action="store_false",
                   help="viewer cases without a connected browser")
    p.add_argument("--browser-nice", type=int, default=10, help="nice level of the headless Chromium")
    p.add_argument("--browser-wait", type=float, default=60.0,
                   help="viewer cases with a browser start tracking once it has the page open, waiting at most this "
                        "many seconds (the app's --viewer-wait); 0 = start at once (the page load is then timed)")
    p.add_argument("--viewer-hz", type=float, default=None,
                   help="viewer max_update_hz (default: the viewer's own default)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)

    dataset = args.dataset or _default_dataset()
    if dataset is None:
        print("bench/app.py: no sequence: pass --dataset DIR", file=sys.stderr)
        return 2

    on_demo = demo_sequence() is not None and Path(dataset).resolve() == demo_sequence().resolve()
    if args.image_size is None:
        args.image_size = 0 if on_demo else 512
    # the network only when one is named, or the bundled one tracks (else its frames are all lost: no figure)
    use_net = args.checkpoint is not None or (DEMO_NETWORK_TRACKS and demo_checkpoint() is not None)
    predictor = args.predictor or ("network" if use_net else "oracle")

    def config_for(case: str, out: Path):
        tuning, viewer, eager, overrides = _parse_case(case)  # eager: the matcher's eager kernels
        on = viewer == "viewer"
        # the demo as online3r-app --demo runs it (calibrated, its sequence's intrinsics); any other dataset as given
        source = {"demo": True} if on_demo else {"dataset": str(dataset)}
        tree = {
            "source": {**source, "max_frames": args.max_frames},
            "model": {"predictor": predictor, "checkpoint": args.checkpoint, "device": args.device,
                      "image_size": args.image_size},
            "tuning": {"mode": tuning},
            **({"frontend": {"matching": {"refine_compile": None, "match_compile": None}}} if eager else {}),
            "viewer": {"enabled": on, "port": _free_port() if on else 0,
                       **({} if args.viewer_hz is None else {"max_update_hz": float(args.viewer_hz)})},
            "runtime": {"single_process": bool(args.single_process),
                        **({} if args.tracker_threads is None else {"tracker_threads": args.tracker_threads})},
            "output": {"out": str(out)}}
        for leaf, value in overrides.items():
            _merge(tree, leaf, value)
        return config_from_dict(tree)

    for case in args.cases:  # every case checked before anything runs
        if _parse_case(case) is None:
            print(f"bench/app.py: bad case {case!r}: use TUNING/VIEWER[/eager][/LEAF=VALUE...], TUNING one of off, "
                  "local, global, full, VIEWER viewer or noviewer, LEAF a dotted run-config leaf (e.g. "
                  "full/noviewer/eager or full/noviewer/tuning.duty_cycle=0.3)", file=sys.stderr)
            return 2
        try:
            config_for(case, Path("unused")).validate()
        except ValueError as exc:  # ConfigError: an override names an unknown leaf or a bad value
            print(f"bench/app.py: case {case!r}: {exc}", file=sys.stderr)
            return 2
    out_root = args.out or Path(tempfile.mkdtemp(prefix="bench-app-"))
    runs = []
    for rnd, case in [(r, c) for r in range(args.rounds) for c in args.cases]:
        cfg = config_for(case, out_root / f"{case.replace('/', '_')}_r{rnd}")
        browser, opener, stop = None, None, threading.Event()
        if cfg.viewer.enabled and args.browser:
            cfg.viewer.wait_for_browser_s = args.browser_wait

            browser = Browser(nice=args.browser_nice)
            opener = threading.Thread(target=_open_when_up, args=(browser, cfg.viewer.port, stop), daemon=True)
            opener.start()
        browser_cpu = None
        try:
            cpu0 = browser.cpu_seconds() if browser is not None else 0.0  # start-up excluded
            t0 = time.perf_counter()
            code = run(cfg)
            wall = time.perf_counter() - t0
            if browser is not None:
                browser_cpu = browser.cpu_seconds() - cpu0
        finally:
            stop.set()
            if opener is not None:
                opener.join(5)
            if browser is not None:
                browser.close()
        s = json.loads((Path(cfg.output.out) / "summary.json").read_text())
        runs.append({"case": case, "round": rnd, "exit_code": code, "fps": s["fps"], "frames": s["frames"],
                     "keyframes": s["keyframes"], "wall_s": round(wall, 2), "roles": s["roles"],
                     "browser": browser is not None,
                     "browsers_seen": (s.get("workers", {}).get("viewer") or {}).get("clients_max"),
                     "ms_per_frame": s["stage_ms_per_frame"], "device": s["device"],
                     "tuning_steps": s["tuning"]["steps"], "ate_rmse": s.get("ate_rmse"),
                     "tuned_frame_share": s["tuning"].get("tuned_frame_share"),
                     "final_prompt_version": s["tuning"].get("final_prompt_version"),
                     "tuner_busy_share": (s.get("workers", {}).get("tuner") or {}).get("busy_share"),
                     "tuner_sched_policy": (s.get("workers", {}).get("tuner") or {}).get("sched_policy"),
                     "tuner_mean_iters": (s.get("workers", {}).get("tuner") or {}).get("mean_iters"),
                     "browser_cpu_s": None if browser_cpu is None else round(browser_cpu, 2),
                     "peak_private_mib": summary_row(s)["peak_private_mib"]})
        print(f"round {rnd} {case}: {s['fps']:.2f} frames/s, exit {code}, ATE {s.get('ate_rmse')}, "
              f"tuned frames {runs[-1]['tuned_frame_share']}, tuner busy share {runs[-1]['tuner_busy_share']}, "
              f"final prompt versions "
              f"{runs[-1]['final_prompt_version']}"
              + (f", browsers seen by the viewer: {runs[-1]['browsers_seen']}" if cfg.viewer.enabled else "")
              + (f", browser CPU {browser_cpu:.1f} s in {wall:.1f} s" if browser_cpu is not None else ""),
              flush=True)
        if browser is not None and not runs[-1]["browsers_seen"]:
            print(f"bench/app.py: the browser never reached the viewer in {case} (round {rnd})", file=sys.stderr)
            return 1
    fps = {c: statistics.median(r["fps"] for r in runs if r["case"] == c) for c in args.cases}
    base = fps[args.cases[0]] or float("nan")
    browser_note = f"connected (nice {args.browser_nice})" if args.browser else "none"
    print(f"\nonline3r-app end to end on {dataset} ({args.max_frames} frames, predictor {predictor}, "
          f"{args.image_size} px, {'single-process' if args.single_process else 'multiprocess'}, "
          f"device {runs[0]['device']}, {args.rounds} round(s), browser "
          f"{browser_note})")
    print("| case | frames/s (median) | per round | ratio | s/frame | ATE m (median) | tuned frames (median) | "
          "tuner busy share (median) | frames | keyframes | tuning steps | wall s | browser CPU s | workers |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for c in args.cases:
        rs = [r for r in runs if r["case"] == c]
        ratio = fps[c] / base if base == base and base > 0 else float("nan")
        per_round = " ".join(f"{r['fps']:.2f}" for r in rs)
        spf = f"{1.0 / fps[c]:.3f}" if fps[c] > 0 else "-"
        print(f"| {c} | {fps[c]:.2f} | {per_round} | {ratio:.2f} | {spf} | {_median_or_dash(rs, 'ate_rmse', 4)} | "
              f"{_median_or_dash(rs, 'tuned_frame_share', 2)} | {_median_or_dash(rs, 'tuner_busy_share', 2)} | "
              f"{rs[-1]['frames']} | {rs[-1]['keyframes']} | {rs[-1]['tuning_steps']} | "
              f"{statistics.median(r['wall_s'] for r in rs):.1f} | {_median_or_dash(rs, 'browser_cpu_s')} | "
              f"{'+'.join(rs[-1]['roles'])} |")
    pairs = [(c, c.replace("/viewer", "/noviewer")) for c in args.cases
             if c.endswith("/viewer") and c.replace("/viewer", "/noviewer") in fps]
    for on, off in pairs:
        print(f"viewer on / off, tuning {on.split('/')[0]}: {fps[on] / fps[off]:.3f}"
              f" ({fps[on]:.2f} / {fps[off]:.2f} frames/s)")
    (out_root / "bench_app.json").write_text(json.dumps(runs, indent=2))
    print("\nper case (medians over the rounds): tracker ms per frame by stage; peak private memory per process")
    for c in args.cases:
        rs = [r for r in runs if r["case"] == c]
        stages = sorted({k for r in rs for k in r["ms_per_frame"]})
        ms = " ".join(f"{k} {statistics.median(r['ms_per_frame'].get(k, 0.0) for r in rs):.1f}" for k in stages)
        roles = sorted({k for r in rs for k in r["peak_private_mib"]})
        mem = " ".join(f"{k} {statistics.median(r['peak_private_mib'].get(k, 0) for r in rs):.0f}" for k in roles)
        print(f"  {c}: ms/frame {ms or '-'}; MiB {mem or '-'}")
    print(f"results: {out_root / 'bench_app.json'}")
    return 0 if all(r["exit_code"] == 0 for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
