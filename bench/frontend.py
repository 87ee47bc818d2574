"""Frontend speed: ms per frame for matching, refinement, tracking and fusion, at several resolutions side by side.

Usage::

    python bench/frontend.py                       # 512x384 and 224x160 on the CPU
    python bench/frontend.py --device cuda         # the same on a GPU
    python bench/frontend.py --sizes 512x384 --repeats 5 --threads 2
    python bench/frontend.py --reference --threads 1,2  # also the straightforward reference kernels, 1 and 2 threads

Inputs are analytic two-view pointmaps (``frontend.synthetic``: a smooth surface seen from two poses ~6 cm and a
few degrees apart) with smooth 24-D descriptors, so every stage does the work it does on real data. Timings are
medians over ``--repeats`` runs after one warm-up; all resolutions run in the same process, one after the other.
Stages: *matching* = ray image + 10 projective LM iterations + distance test; *refinement* = descriptor search
(5 levels x 49 candidates); *tracking* = Gauss-Newton until convergence (the iteration count is printed);
*fusion* = one weighted-pointmap update of the keyframe map. ``--reference`` times the straightforward reference
implementations that the tests compare the fast kernels against (``frontend.matching._projective_match_reference``,
``_refine_matches_reference``, ``frontend.tracking._optimize_sim3(fast=False)``) in the same process, right after the
fast ones, and prints the speed-up of each stage.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# This script is named like the package it measures: make ``import frontend`` find the package, not this file.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

import frontend.matching as fm  # noqa: E402
from frontend.config import MatchingConfig, TrackingConfig  # noqa: E402
from frontend.fusion import fuse, init_map  # noqa: E402
from frontend.matching import match, match_quality, refine_matches  # noqa: E402
from frontend.synthetic import camera_points, default_intrinsics, fourier_descriptors  # noqa: E402
from frontend.tracking import _optimize_sim3  # noqa: E402
from geometry import sim3  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    fn()
    _sync(device)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        _sync(device)
        out.append((time.perf_counter() - t) * 1000.0)
    return statistics.median(out)


@contextlib.contextmanager
def _reference_matcher(on: bool):
    """Inside, ``frontend.matching.match`` runs the reference projective matcher (module attribute swapped)."""
    fast = fm.projective_match
    if on:
        fm.projective_match = fm._projective_match_reference
    try:
        yield
    finally:
        fm.projective_match = fast


def bench_size(W: int, H: int, *, repeats: int, device: torch.device, compile_backend: str | None = None,
               reference: bool = False) -> dict[str, float]:
    """Median milliseconds of each stage at ``W x H`` (with ``reference``: the reference kernels, keys ``ref_*``)."""
    K = default_intrinsics(W, H)
    T1 = sim3.identity(dtype=torch.float64)
    T2 = sim3.exp(torch.tensor([0.06, -0.02, 0.02, 0.02, 0.04, -0.01, 0.0], dtype=torch.float64))
    X1 = camera_points(K, T1)
    X2 = camera_points(K, T2)
    X21 = sim3.act(sim3.relative(T1, T2), X2)
    D1 = fourier_descriptors(sim3.act(T1, X1), wavelength=1.0).float()
    D2 = fourier_descriptors(sim3.act(T2, X2), wavelength=1.0).float()
    X11 = X1.float().reshape(1, H, W, 3).to(device)
    X21f = X21.float().reshape(1, H, W, 3).to(device)
    D11 = D1.reshape(1, H, W, -1).to(device)
    D21 = D2.reshape(1, H * W, -1).to(device)
    mcfg = MatchingConfig(refine_compile=compile_backend)
    no_refine = MatchingConfig(radius=0)
    res = match(X11, X21f, None, None, config=no_refine)
    t_match = _time(lambda: match(X11, X21f, None, None, config=no_refine), repeats, device)
    t_refine = _time(lambda: refine_matches(D11, D21, res.idx_proj, radius=mcfg.radius,
                                            dilation_max=mcfg.dilation_max, chunk=mcfg.refine_chunk,
                                            compile_backend=compile_backend),
                     repeats, device)
    out: dict[str, float] = {}
    if reference:
        with _reference_matcher(True):
            ref = match(X11, X21f, None, None, config=no_refine)
            out["ref_matching"] = _time(lambda: match(X11, X21f, None, None, config=no_refine), repeats, device)
        out["same_matches"] = float(torch.equal(ref.idx_proj, res.idx_proj) and torch.equal(ref.valid, res.valid))
        out["ref_refinement"] = _time(lambda: fm._refine_matches_reference(
            D11, D21, res.idx_proj, radius=mcfg.radius, dilation_max=mcfg.dilation_max, chunk=mcfg.refine_chunk),
            repeats, device)
    idx = refine_matches(D11, D21, res.idx_proj, radius=mcfg.radius, dilation_max=mcfg.dilation_max,
                         chunk=mcfg.refine_chunk)[0]
    Q = torch.full((1, H * W), 4.0, device=device)
    q = match_quality(Q, Q, idx[None])[0]
    Xf = X11.reshape(-1, 3)[idx]  # frame = view 1, keyframe = view 2 (here: the roles of a tracking pair)
    Xk = sim3.act(sim3.inverse(sim3.relative(T1, T2)).float().to(device), X21f.reshape(-1, 3))
    valid = res.valid[0]
    tcfg = TrackingConfig()

    def track(fast: bool):
        return _optimize_sim3(Xf, Xk, q, valid, sim3.identity(dtype=torch.float64), config=tcfg, mode="ray", K=None,
                              fast=fast)

    gn = track(True)
    t_track = _time(lambda: track(True), repeats, device)
    if reference:
        out["ref_tracking"] = _time(lambda: track(False), repeats, device)
    state = init_map(Xk, torch.full((H * W,), 2.0, device=device))
    C_new = torch.full((H * W,), 3.0, device=device)
    t_fuse = _time(lambda: fuse(state, Xk, C_new), repeats, device)
    out.update({"matching": t_match, "refinement": t_refine, "tracking": t_track, "fusion": t_fuse,
                "gn_iters": float(gn.iters), "valid_frac": float(valid.float().mean())})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="512x384,224x160", help="comma-separated WxH list (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median reported)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", default="0",
                   help="torch intra-op threads, or a comma-separated list run one after the other (0 = default)")
    p.add_argument("--reference", action="store_true",
                   help="also time the straightforward reference kernels and print the speed-ups")
    p.add_argument("--compile", default=None, metavar="BACKEND",
                   help="torch.compile backend for the refinement's fused gather-dot (e.g. inductor); the first "
                        "(untimed) call compiles")
    args = p.parse_args(argv)
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
        if any(len(s) != 2 or min(s) < 8 for s in sizes):
            raise ValueError
    except ValueError:
        print(f"error: --sizes must look like 512x384,224x160 (each side >= 8), got {args.sizes!r}", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print("error: --repeats must be >= 1", file=sys.stderr)
        return 2
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("error: --device cuda but no CUDA device is available", file=sys.stderr)
        return 2
    try:
        threads = [int(t) for t in args.threads.split(",")]
        if any(t < 0 for t in threads):
            raise ValueError
    except ValueError:
        print(f"error: --threads must be a number or a list like 1,2 (>= 0), got {args.threads!r}", file=sys.stderr)
        return 2
    device = torch.device(args.device)
    default_threads = torch.get_num_threads()
    for nt in threads:
        torch.set_num_threads(nt if nt > 0 else default_threads)
        name = (torch.cuda.get_device_name(device) if device.type == "cuda"
                else f"cpu ({torch.get_num_threads()} threads)")
        print(f"frontend bench on {name}, torch {torch.__version__}, median of {args.repeats}, "
              f"refinement {'compiled with ' + args.compile if args.compile else 'eager'}")
        print(f"{'size':>9} | {'matching':>9} | {'refinement':>10} | {'tracking':>9} | {'fusion':>7} | "
              f"{'match+ref+track':>15} | GN iters")
        with torch.inference_mode():
            for W, H in sizes:
                r = bench_size(W, H, repeats=args.repeats, device=device, compile_backend=args.compile,
                               reference=args.reference)
                tot = r["matching"] + r["refinement"] + r["tracking"]
                print(f"{W:>4}x{H:<4} | {r['matching']:>7.1f}ms | {r['refinement']:>8.1f}ms | "
                      f"{r['tracking']:>7.1f}ms | {r['fusion']:>5.1f}ms | {tot:>13.1f}ms | {int(r['gn_iters'])}",
                      flush=True)
                if args.reference:
                    rt = r["ref_matching"] + r["ref_refinement"] + r["ref_tracking"]
                    print(f"{'reference':>9} | {r['ref_matching']:>7.1f}ms | {r['ref_refinement']:>8.1f}ms | "
                          f"{r['ref_tracking']:>7.1f}ms | {'':>7} | {rt:>13.1f}ms |", flush=True)
                    print(f"{'speed-up':>9} | {r['ref_matching'] / r['matching']:>8.1f}x | "
                          f"{r['ref_refinement'] / r['refinement']:>9.1f}x | {r['ref_tracking'] / r['tracking']:>8.1f}x"
                          f" | {'':>7} | {rt / tot:>14.1f}x | projective matches identical: "
                          f"{'yes' if r['same_matches'] else 'NO'}", flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
