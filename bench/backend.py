"""Milliseconds per global optimisation (10 iterations) for 50/100/200 keyframes.

Sizes: 128x96 is the demo resolution (the bundled demo sequence, run at its own size), 512x384 the full network
resolution. The backend worker caps the correspondences per directed edge on a CPU
(``backend.worker.CPU_PIXELS_PER_EDGE``); ``--max-pixels`` compares caps (and ``all``).

Synthetic ray-mode graphs (``tests.backend.synthetic.ray_graph``): every keyframe has edges to the two previous ones
(70 % and 40 % image overlap) and every 10th keyframe a loop edge across the ring's seam, i.e. about 2 edges per
keyframe, 10 % of matches invalid, 1 % multiplicative noise on the pointmaps. Poses start perturbed; the solver runs
exactly ``--iters`` iterations (no early exit, so that figures are comparable) on the graph's capped
correspondences (``graph.correspondences(max_per_edge=...)``, what the backend passes). ``ms/opt`` is the best of
``--repeats`` solves: each gathers the pointmap data again (as every backend solve does) but reuses the row layout
built by the first; ``fresh`` is one more solve on a copy of the correspondences without that layout, i.e. what a
backend solve costs right after an edge was added (the layout and its constants are rebuilt). ``dev_vs_all`` is the
largest pose difference (``|log(T_all^-1 T_capped)|``, max over components) between a capped solve and the
all-correspondence solve; ``err_gt`` the same against the truth.

    python bench/backend.py                       # 128x96 and 512x384, caps 1024 and 2048
    python bench/backend.py --sizes 128x96 --keyframes 50 100 200 --max-pixels 1024 2048 --threads 1
    python bench/backend.py --device cuda --sizes 512x384
    python bench/backend.py --reference --max-pixels 1024 2048   # also the first solver, side by side
    python bench/backend.py --threads 1 --clock cpu              # CPU time: steadier when others share the CPU
    python bench/backend.py --step-control both --threads 1      # the default (Marquardt-safeguarded) solve
                                                                 # against plain Gauss-Newton, side by side
    python bench/backend.py --sizes 128x96 --keyframes 100 200 --max-pixels 1024 --window 20 --threads 1
                                                                 # the backend's windowed solve beside the full one

``--window W`` adds, after each full solve, the solve the backend runs with ``solver.window = W`` right after the
last keyframe was added (``backend.window``: the last ``W`` keyframes optimised, the keyframes outside with an edge
into them fixed; its sub-problem renumbered and its maps copied, as ``Backend.optimise`` does): its row shows
``win`` = W, its edges and correspondences, its time (``ms/opt`` = ``fresh``: every windowed solve builds its row
layout anew, as one after a new keyframe does) and ``x_full`` = the full solve's ``fresh`` time over it (its
``err_gt`` and ``dev_vs_all`` are ``-``: the keyframes outside the window keep their perturbed start).
``--loop-pass`` adds a line per graph with the time of the loop pass's pose-graph solve over every keyframe
(``backend.pose_graph.solve_pose_graph``: every edge at its relative pose in the perturbed start, the seam's loop
edges at their true relative pose, ``solver.loop_max_iters`` iterations at most).

``--reference`` times the first implementation (``tests/backend/reference_solver.py``, with its own defaults:
131072-correspondence chunks, dense Cholesky up to 1400 unknowns) on the same problem right after the fast one and
prints ``ref_ms``, the speed-up and the largest pose difference between the two results.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

# This file is named like the package it measures: put the repository root first, not bench/.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from backend.config import SolverConfig  # noqa: E402
from backend.pose_graph import solve_pose_graph  # noqa: E402
from backend.solver import solve  # noqa: E402
from backend.window import plan_window, select_edges  # noqa: E402
from geometry import sim3  # noqa: E402
from tests.backend import reference_solver  # noqa: E402
from tests.backend.synthetic import perturb, ray_graph  # noqa: E402


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must look like 128x96, got {text!r}") from exc
    return w, h


def _timed(fn, init, pts, conf, corr, cfg, repeats, dev, clock=time.perf_counter):  # noqa: ANN001, ANN202
    """``(result, best seconds, first seconds)`` of ``repeats`` solves."""
    best, cold, r = float("inf"), None, None
    for _ in range(max(repeats, 1)):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = clock()
        r = fn(poses=init, points=pts, conf=conf, corr=corr, config=cfg)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, clock() - t0)
        cold = best if cold is None else cold
    return r, best, cold


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=_size, default=[(128, 96), (512, 384)], help="WxH image sizes")
    ap.add_argument("--keyframes", nargs="+", type=int, default=[50, 100, 200])
    ap.add_argument("--max-pixels", nargs="+", default=["1024", "2048"],
                    help="max_pixels_per_edge settings to compare ('all' = every correspondence; list it first so "
                         "that dev_vs_all is filled)")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per setting (the best is reported)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    ap.add_argument("--reference", action="store_true", help="also time the first solver (see above)")
    ap.add_argument("--step-control", choices=["levenberg-marquardt", "gauss-newton", "both"],
                    default="levenberg-marquardt",
                    help="the solver's step control (SolverConfig.step_control); 'both' times Gauss-Newton right "
                         "after the default and prints gn_ms and the ratio lm/gn side by side")
    ap.add_argument("--window", nargs="+", type=int, default=[],
                    help="also time the backend's windowed solve with these window sizes (see above)")
    ap.add_argument("--loop-pass", action="store_true", help="also time the loop pass's pose-graph solve (see above)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="wall time, or this process's CPU time (steadier on a shared machine with --threads 1)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        print("bench/backend.py: --device cuda but CUDA is not available", file=sys.stderr)
        return 2
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    control = "levenberg-marquardt" if args.step_control == "both" else args.step_control
    print(f"device: {name}; torch {torch.__version__}; {args.iters} iterations per optimisation ({control}), "
          f"float32; {args.clock} clock")
    print(f"{'size':>8} {'kf':>4} {'edges':>5} {'corr/iter':>10} {'max_px':>6} {'win':>4} {'ms/opt':>9} {'fresh':>9} "
          f"{'ms/iter':>8} {'err_gt':>8} {'dev_vs_all':>10}"
          + (f" {'ref_ms':>9} {'speedup':>8} {'ref_diff':>9}" if args.reference else "")
          + (f" {'gn_ms':>9} {'lm/gn':>6} {'gn_diff':>9}" if args.step_control == "both" else "")
          + (f" {'x_full':>6}" if args.window else ""))
    for (w, h) in args.sizes:
        for n in args.keyframes:
            sg = ray_graph(n_keyframes=n, width=w, height=h, overlap=0.7, extra_edges=1, loop_every=10, seed=0,
                           dtype=torch.float32)
            init = perturb(sg.poses_gt, generator=torch.Generator().manual_seed(1), rot=0.02, trans=0.02,
                           log_scale=0.02).to(dev)
            noise = 1.0 + 0.01 * torch.randn(sg.points.shape[:2], generator=torch.Generator().manual_seed(2))
            pts, conf = (sg.points * noise[..., None]).to(dev), sg.conf.to(dev)
            ref = None
            for mp in args.max_pixels:
                cap = None if mp == "all" else int(mp)
                corr = sg.graph.correspondences(max_per_edge=cap)
                cfg = replace(SolverConfig(), max_iters=args.iters, delta_norm=0.0, max_pixels_per_edge=cap,
                              step_control=control)
                r, best, _ = _timed(solve, init, pts, conf, corr, cfg, args.repeats, dev, clock)
                _, fresh, _ = _timed(solve, init, pts, conf, replace(corr, cache={}), cfg, 1, dev, clock)
                n_corr = int(corr.k.numel())
                T = r.poses.double().cpu()
                err = float(sim3.log(sim3.relative(T, sg.poses_gt.double())).abs().max())
                if cap is None:
                    ref = T
                dev_all = "-"
                if ref is not None and cap is not None:
                    dev_all = f"{float(sim3.log(sim3.relative(ref, T)).abs().max()):.2e}"
                extra = ""
                if args.reference:
                    rcfg = replace(cfg, chunk_pixels=131_072, dense_solve_max=1400, step_control="gauss-newton")
                    rr, rbest, _ = _timed(reference_solver.solve, init, pts, conf, corr, rcfg, args.repeats, dev,
                                          clock)
                    diff = float(sim3.log(sim3.relative(rr.poses.double().cpu(), T)).abs().max())
                    extra = f" {rbest * 1e3:>9.1f} {rbest / best:>7.1f}x {diff:>9.1e}"
                if args.step_control == "both":
                    gcfg = replace(cfg, step_control="gauss-newton")
                    rg, gbest, _ = _timed(solve, init, pts, conf, corr, gcfg, args.repeats, dev, clock)
                    diff = float(sim3.log(sim3.relative(rg.poses.double().cpu(), T)).abs().max())
                    extra += f" {gbest * 1e3:>9.1f} {best / gbest:>6.2f} {diff:>9.1e}"
                print(f"{w}x{h:<4} {n:>4} {len(sg.graph):>5} {n_corr:>10} {mp:>6} {'all':>4} {best * 1e3:>9.1f} "
                      f"{fresh * 1e3:>9.1f} {best * 1e3 / max(r.n_iters, 1):>8.1f} {err:>8.1e} {dev_all:>10}{extra}",
                      flush=True)
                for win in args.window:
                    plan = plan_window(corr=corr, window=win, new_edges=[(n - 2, n - 1), (n - 3, n - 1)])
                    if plan is None:
                        continue
                    sel = torch.tensor(plan.ids, device=dev)

                    def windowed(poses, points, conf, corr, config, plan=plan, sel=sel):  # noqa: ANN001, ANN202
                        sub = select_edges(corr, plan.edges, ids=plan.ids)
                        return solve(poses=poses[sel], points=points.index_select(0, sel),
                                     conf=conf.index_select(0, sel), corr=sub, config=config,
                                     fixed=plan.local(plan.fixed))

                    rw, wbest, _ = _timed(windowed, init, pts, conf, corr, cfg, args.repeats, dev, clock)
                    n_w = int(select_edges(corr, plan.edges, ids=plan.ids).k.numel())
                    print(f"{w}x{h:<4} {n:>4} {len(plan.edges) // 2:>5} {n_w:>10} {mp:>6} {win:>4} "
                          f"{wbest * 1e3:>9.1f} {wbest * 1e3:>9.1f} {wbest * 1e3 / max(rw.n_iters, 1):>8.1f} "
                          f"{'-':>8} {'-':>10}{' ' * len(extra)} {fresh / wbest:>6.1f}", flush=True)
            if args.loop_pass:
                corr = sg.graph.correspondences()
                n_und = corr.n_edges // 2
                ii, jj = corr.ii[:n_und], corr.jj[:n_und]
                T0 = init.double().cpu()
                Z = sim3.relative(T0[ii], T0[jj])
                seam = (jj - ii) > 2
                Z[seam] = sim3.relative(sg.poses_gt.double()[ii[seam]], sg.poses_gt.double()[jj[seam]])
                t0 = clock()
                pg = solve_pose_graph(poses=T0, ii=ii, jj=jj, measurements=Z, fixed=[0],
                                      max_iters=SolverConfig().loop_max_iters)
                dt = clock() - t0
                print(f"{w}x{h:<4} {n:>4} {n_und:>5} loop pass: {dt * 1e3:.1f} ms, {pg.n_iters} iterations, cost "
                      f"{pg.costs[0]:.3g} -> {pg.costs[-1]:.3g}", flush=True)
            del sg, pts, conf
    return 0


if __name__ == "__main__":
    sys.exit(main())
