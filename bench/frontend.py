"""Frontend speed: ms per frame for matching, refinement, tracking and fusion, at several resolutions side by side.

Usage::

    python bench/frontend.py                       # 512x384 and the demo's 128x96 on the CPU
    python bench/frontend.py --device cuda         # the same on a GPU
    python bench/frontend.py --sizes 512x384 --repeats 5 --threads 2
    python bench/frontend.py --reference --threads 1,2  # also the straightforward reference kernels, 1 and 2 threads
    python bench/frontend.py --refine-compile inductor --match-compile inductor --track-subsample 2
                                                   # speed options, timed against the default path side by side
    python bench/frontend.py --tracker             # whole Tracker.step per frame on the demo sequence (oracle)

Inputs are analytic two-view pointmaps (``frontend.synthetic``: a smooth surface seen from two poses ~6 cm and a
few degrees apart) with smooth 24-D descriptors, so every stage does the work it does on real data. Timings are
medians over ``--repeats`` runs after one warm-up; all resolutions run in the same process, one after the other.
Stages: *matching* = ray image + 10 projective LM iterations + distance test; *refinement* = descriptor search
(5 levels x 49 candidates); *tracking* = Gauss-Newton until convergence (the iteration count is printed);
*fusion* = one weighted-pointmap update of the keyframe map. ``--reference`` times the straightforward reference
implementations that the tests compare the fast kernels against (``frontend.matching._projective_match_reference``,
``_refine_matches_reference``, ``frontend.tracking._optimize_sim3(fast=False)``) in the same process, right after the
fast ones, and prints the speed-up of each stage.

The first row of every size is the matcher on its **eager** kernels (``refine_compile`` and ``match_compile`` None):
the app's default ``auto`` compiles them where a C++ compiler is found, which ``--refine-compile inductor
--match-compile inductor`` times against it.

Speed options (``--refine-compile``, ``--match-compile``, ``--refine-precision``, ``--radius``/``--dilation-max``,
``--max-iter``, ``--track-subsample``: the ``MatchingConfig``/``TrackingConfig`` fields of the same names) are timed
in the same process right after the default path, and their effect is printed: the fraction of pixels whose final match
(``idx``) and projective match equal the default path's, and the tracking pose difference. ``torch.compile``
backends compile on the first (untimed) call; the compile time is printed.

``--tracker`` runs :class:`frontend.tracker.Tracker` over the first ``--frames`` frames of a sequence (default: the
bundled demo, 128x96) with the oracle predictor, its predictions computed beforehand so that only the frontend is
timed, and prints ms per frame split into matching, refinement, tracking, fusion and the rest of ``Tracker.step``
(keyframe bookkeeping, gathers, conversions), for the default config and, if options are given, for the options.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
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
import frontend.tracker as ftr  # noqa: E402
from app.demo import demo_sequence  # noqa: E402
from frontend.config import FrontendConfig, MatchingConfig, TrackingConfig  # noqa: E402
from frontend.fusion import fuse, init_map  # noqa: E402
from frontend.matching import match, match_quality, refine_matches  # noqa: E402
from frontend.predictor import (
    OracleConfig,  # noqa: E402
    OraclePredictor,  # noqa: E402
)
from frontend.prepare import prepare_frame  # noqa: E402
from frontend.sources import open_source  # noqa: E402
from frontend.synthetic import camera_points, default_intrinsics, fourier_descriptors  # noqa: E402
from frontend.tracking import _optimize_sim3, subsample_mask  # noqa: E402
from geometry import sim3  # noqa: E402
from geometry.align import alignment_residuals, umeyama  # noqa: E402

_CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = time.perf_counter
"""The timer (``--clock``): wall time, or this process's CPU time (steadier on a machine shared with other jobs)."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    fn()
    _sync(device)
    out = []
    for _ in range(repeats):
        t = _clock()
        fn()
        _sync(device)
        out.append((_clock() - t) * 1000.0)
    return statistics.median(out)


@contextlib.contextmanager
def _reference_matcher(on: bool):
    """Inside, ``frontend.matching.match`` runs the reference projective matcher (module attribute swapped)."""
    fast = fm.projective_match
    if on:
        def ref(*args, compile_backend=None, **kwargs):  # the reference has no compiled variant
            return fm._projective_match_reference(*args, **kwargs)

        fm.projective_match = ref
    try:
        yield
    finally:
        fm.projective_match = fast


@dataclasses.dataclass
class Options:
    """Speed options to time against the default path (None / 1 / "full" = not set)."""

    refine_compile: str | None = None
    """MatchingConfig.refine_compile."""
    match_compile: str | None = None
    """MatchingConfig.match_compile."""
    refine_precision: str = "full"
    """MatchingConfig.refine_precision."""
    radius: int | None = None
    """MatchingConfig.radius (None = default)."""
    dilation_max: int | None = None
    """MatchingConfig.dilation_max (None = default)."""
    track_subsample: int = 1
    """TrackingConfig.subsample."""
    max_iter: int | None = None
    """MatchingConfig.max_iter (None = default, 10)."""

    def any(self) -> bool:
        """True if any option differs from the default path."""
        return self != Options()

    def configs(self) -> tuple[MatchingConfig, TrackingConfig]:
        """The matching and tracking configs of these options."""
        m = MatchingConfig(refine_compile=self.refine_compile, match_compile=self.match_compile,
                           refine_precision=self.refine_precision)  # type: ignore[arg-type]
        if self.radius is not None:
            m.radius = self.radius
        if self.dilation_max is not None:
            m.dilation_max = self.dilation_max
        if self.max_iter is not None:
            m.max_iter = self.max_iter
        m.__post_init__()
        return m.resolved(), TrackingConfig(subsample=self.track_subsample)

    def describe(self) -> str:
        """A one-line description of the options that are set."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        base = {f.name: getattr(Options(), f.name) for f in dataclasses.fields(self)}
        return ", ".join(f"{k}={v}" for k, v in d.items() if v != base[k]) or "eager kernels"


def _pair(W: int, H: int, device: torch.device):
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
    Xk = sim3.act(sim3.inverse(sim3.relative(T1, T2)).float().to(device), X21f.reshape(-1, 3))
    return X11, X21f, D11, D21, Xk


def _stages(X11, X21f, D11, D21, Xk, mcfg: MatchingConfig, tcfg: TrackingConfig, *, repeats: int,
            device: torch.device, prefix: str = "") -> dict:
    """Median ms of matching, refinement, tracking and fusion with these configs (+ results for comparisons)."""
    H, W = X11.shape[1:3]
    no_refine = dataclasses.replace(mcfg, radius=0)
    t0 = _clock()
    res = match(X11, X21f, None, None, config=no_refine)
    first_match = _clock() - t0
    t_match = _time(lambda: match(X11, X21f, None, None, config=no_refine), repeats, device)

    def refine():
        return refine_matches(D11, D21, res.idx_proj, radius=mcfg.radius, dilation_max=mcfg.dilation_max,
                              chunk=mcfg.refine_chunk, compile_backend=mcfg.refine_compile,
                              table_dtype=fm._PRECISION[mcfg.refine_precision])

    t0 = _clock()
    idx = refine()[0]
    first_refine = _clock() - t0
    t_refine = _time(refine, repeats, device)
    Q = torch.full((1, H * W), 4.0, device=device)
    q = match_quality(Q, Q, idx[None])[0]
    Xf = X11.reshape(-1, 3)[idx]  # frame = view 1, keyframe = view 2 (here: the roles of a tracking pair)
    valid = res.valid[0]
    sample = subsample_mask(H, W, tcfg.subsample, device=device) if tcfg.subsample > 1 else None

    def track(fast: bool = True):
        return _optimize_sim3(Xf, Xk, q, valid, sim3.identity(dtype=torch.float64), config=tcfg, mode="ray", K=None,
                              fast=fast, sample=sample)

    gn = track()
    t_track = _time(track, repeats, device)
    state = init_map(Xk, torch.full((H * W,), 2.0, device=device))
    C_new = torch.full((H * W,), 3.0, device=device)
    t_fuse = _time(lambda: fuse(state, Xk, C_new), repeats, device)
    return {f"{prefix}matching": t_match, f"{prefix}refinement": t_refine, f"{prefix}tracking": t_track,
            f"{prefix}fusion": t_fuse, f"{prefix}gn_iters": float(gn.iters), f"{prefix}valid_frac":
            float(valid.float().mean()), f"{prefix}first_s": first_match + first_refine,
            "_res": res, "_idx": idx, "_gn": gn, "_track": track}


def bench_size(W: int, H: int, *, repeats: int, device: torch.device, reference: bool = False,
               options: Options | None = None) -> dict[str, float]:
    """Median milliseconds of each stage at ``W x H`` (with ``reference``: the reference kernels, keys ``ref_*``;
    with ``options``: the options path, keys ``opt_*``, and its agreement with the default path)."""
    X11, X21f, D11, D21, Xk = _pair(W, H, device)
    mcfg, tcfg = MatchingConfig().resolved(), TrackingConfig()
    base = _stages(X11, X21f, D11, D21, Xk, mcfg, tcfg, repeats=repeats, device=device)
    res, idx, track = base.pop("_res"), base.pop("_idx"), base.pop("_track")
    gn = base.pop("_gn")
    out: dict[str, float] = dict(base)
    if reference:
        no_refine = MatchingConfig(radius=0)
        with _reference_matcher(True):
            ref = match(X11, X21f, None, None, config=no_refine)
            out["ref_matching"] = _time(lambda: match(X11, X21f, None, None, config=no_refine), repeats, device)
        out["same_matches"] = float(torch.equal(ref.idx_proj, res.idx_proj) and torch.equal(ref.valid, res.valid))
        out["ref_refinement"] = _time(lambda: fm._refine_matches_reference(
            D11, D21, res.idx_proj, radius=mcfg.radius, dilation_max=mcfg.dilation_max, chunk=mcfg.refine_chunk),
            repeats, device)
        out["ref_tracking"] = _time(lambda: track(False), repeats, device)
    if options is not None and options.any():
        om, ot = options.configs()
        o = _stages(X11, X21f, D11, D21, Xk, om, ot, repeats=repeats, device=device, prefix="opt_")
        ores, oidx, ogn = o.pop("_res"), o.pop("_idx"), o.pop("_gn")
        o.pop("_track")
        out.update(o)
        out["agree_idx"] = float((oidx == idx).float().mean())
        out["agree_proj"] = float((ores.idx_proj == res.idx_proj).float().mean())
        out["agree_valid"] = float((ores.valid == res.valid).float().mean())
        dT = sim3.compose(sim3.inverse(gn.T), ogn.T)
        out["pose_dt_mm"] = float(dT[:3].norm()) * 1000.0
        out["pose_drot_deg"] = math.degrees(2 * math.asin(min(1.0, float(dT[3:6].norm()))))
    return out


REALISTIC = OracleConfig(depth_noise=0.01, scale_error=0.02, dropout=0.05, rot_noise_deg=0.1, trans_noise=0.002,
                         desc_wavelength=1.0)
"""``--realistic``: the oracle noise of the 7-Scenes ATE test (tests/frontend/test_sevenscenes_oracle.py)."""


def bench_tracker(*, dataset: Path | None, frames: int, options: Options | None, size: tuple[int, int] | None = None,
                  realistic: bool = False, base: Options | None = None) -> list[tuple[str, dict]]:
    """ms/frame of ``Tracker.step`` by stage on a sequence with the oracle predictor (predictions precomputed).

    ``size`` ``(W, H)`` resizes the frames (default: the sequence's own size); ``base`` replaces the default config
    of the first row (e.g. the 7-Scenes test's one-level 3x3 refinement), ``options`` apply on top of it."""
    if dataset is None:
        dataset = demo_sequence()
        if dataset is None:
            raise SystemExit("error: no demo sequence installed: pass --dataset DIR")
    src = open_source(dataset)
    seq, K = [], None
    for i, rec in enumerate(src):
        if i >= frames:
            break
        f, K = prepare_frame(rec, size=size or (int(rec.rgb.shape[1]), int(rec.rgb.shape[0])))
        seq.append(f)
    if K is None or seq[0].depth is None:
        raise SystemExit(f"error: {dataset} has no intrinsics/depth/ground truth for the oracle predictor")
    oracle = OraclePredictor(K, config=REALISTIC if realistic else None)

    class Cached:
        """The oracle's predictions, computed once per pair (so that only the frontend is timed)."""

        def __init__(self) -> None:
            self.pairs: dict = {}
            self.monos: dict = {}

        def mono(self, view):
            if view.frame_id not in self.monos:
                self.monos[view.frame_id] = oracle.mono(view)
            return self.monos[view.frame_id]

        def pair(self, a, b):
            key = (a.frame_id, b.frame_id)
            if key not in self.pairs:
                self.pairs[key] = oracle.pair(a, b)
            return self.pairs[key]

    pred = Cached()
    acc: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            t = _clock()
            try:
                return fn(*a, **k)
            finally:
                acc[name] = acc.get(name, 0.0) + _clock() - t
        return wrapper

    base = base or Options()
    bm, bt = base.configs()
    cases = [(base.describe(), FrontendConfig(matching=bm, tracking=bt))]
    if options is not None and options.any():
        merged = dataclasses.replace(base, **{f.name: getattr(options, f.name) for f in dataclasses.fields(options)
                                              if getattr(options, f.name) != getattr(Options(), f.name)})
        om, ot = merged.configs()
        cases.append((merged.describe(), FrontendConfig(matching=om, tracking=ot)))
    orig = (ftr.match, fm.refine_matches, ftr.optimize_sim3, ftr.fuse)
    rows = []
    try:
        ftr.match, fm.refine_matches = timed("match", ftr.match), timed("refine", fm.refine_matches)
        ftr.optimize_sim3, ftr.fuse = timed("track", ftr.optimize_sim3), timed("fuse", ftr.fuse)
        for name, cfg in cases:
            for _warm in (True, False):  # a warm-up pass fills the prediction cache (and compiles)
                acc.clear()
                tr = ftr.Tracker(pred, config=cfg)
                t0 = _clock()
                for f in seq:
                    tr.step(f)
                total = _clock() - t0
            n = len(seq)
            ms = {k: 1000.0 * v / n for k, v in acc.items()}
            ms["matching"] = ms.pop("match", 0.0) - ms.get("refine", 0.0)
            ms["refinement"] = ms.pop("refine", 0.0)
            ms["tracking"] = ms.pop("track", 0.0)
            ms["fusion"] = ms.pop("fuse", 0.0)
            ms["total"] = 1000.0 * total / n
            ms["rest"] = ms["total"] - ms["matching"] - ms["refinement"] - ms["tracking"] - ms["fusion"]
            ids, _, est = tr.trajectory()
            gt = torch.stack([seq[i].T_WC_gt for i in ids])
            ms["keyframes"] = float(len(tr.keyframes))
            ms["ate_cm"] = _ate(gt, est) * 100.0
            rows.append((name, ms))
    finally:
        ftr.match, fm.refine_matches, ftr.optimize_sim3, ftr.fuse = orig
    return rows


def _ate(gt: torch.Tensor, est: torch.Tensor) -> float:
    """RMSE (m) of positions after Sim(3) Umeyama alignment of ``est [n, 8]`` onto ``gt [n, 8]``."""
    src, dst = est[:, :3].double(), gt[:, :3].double()
    R, t, s = umeyama(src, dst, with_scale=True)
    return float((alignment_residuals(src, dst, R, t, s) ** 2).mean().sqrt())


def _row(label: str, r: dict, p: str = "") -> str:
    tot = r[p + "matching"] + r[p + "refinement"] + r[p + "tracking"]
    return (f"{label:>9} | {r[p + 'matching']:>7.1f}ms | {r[p + 'refinement']:>8.1f}ms | {r[p + 'tracking']:>7.1f}ms | "
            f"{r[p + 'fusion']:>5.1f}ms | {tot:>13.1f}ms | {int(r[p + 'gn_iters'])}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", default="512x384,128x96", help="comma-separated WxH list (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median reported)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", default="0",
                   help="torch intra-op threads, or a comma-separated list run one after the other (0 = default)")
    p.add_argument("--reference", action="store_true",
                   help="also time the straightforward reference kernels and print the speed-ups")
    p.add_argument("--refine-compile", "--compile", dest="refine_compile", default=None, metavar="BACKEND",
                   help="option: torch.compile backend of the fused refinement (e.g. inductor)")
    p.add_argument("--match-compile", default=None, metavar="BACKEND",
                   help="option: torch.compile backend of the fused projective LM step (e.g. inductor)")
    p.add_argument("--refine-precision", default="full", choices=("full", "float16", "bfloat16"),
                   help="option: descriptor table precision of the refinement")
    p.add_argument("--radius", type=int, default=None, help="option: refinement radius (default path: 3)")
    p.add_argument("--dilation-max", type=int, default=None, help="option: refinement levels (default path: 5)")
    p.add_argument("--track-subsample", type=int, default=1, help="option: Gauss-Newton on every k-th row/column")
    p.add_argument("--max-iter", type=int, default=None, help="option: projective LM iterations (default path: 10)")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="wall time, or this process's CPU time (user+sys; steadier when other jobs share the CPU)")
    p.add_argument("--tracker", action="store_true",
                   help="time the whole Tracker.step on a sequence (oracle predictor) instead of the synthetic pair")
    p.add_argument("--dataset", type=Path, default=None, help="--tracker: sequence folder (default: the demo)")
    p.add_argument("--frames", type=int, default=60, help="--tracker: frames to run (default: %(default)s)")
    p.add_argument("--size", default=None, help="--tracker: resize frames to WxH (default: the sequence's size)")
    p.add_argument("--realistic", action="store_true",
                   help="--tracker: the oracle noise of the 7-Scenes ATE test (else the oracle's defaults)")
    p.add_argument("--base", default=None, metavar="R,D",
                   help="--tracker: refinement radius,dilation_max of the first row (e.g. 1,1 as the 7-Scenes test)")
    args = p.parse_args(argv)
    try:
        sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
        if any(len(s) != 2 or min(s) < 8 for s in sizes):
            raise ValueError
    except ValueError:
        print(f"error: --sizes must look like 512x384,128x96 (each side >= 8), got {args.sizes!r}", file=sys.stderr)
        return 2
    if args.repeats < 1 or args.frames < 2:
        print("error: --repeats must be >= 1 and --frames >= 2", file=sys.stderr)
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
    try:
        options = Options(refine_compile=args.refine_compile, match_compile=args.match_compile,
                          refine_precision=args.refine_precision, radius=args.radius,
                          dilation_max=args.dilation_max, track_subsample=args.track_subsample,
                          max_iter=args.max_iter)
        options.configs()
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    size = base = None
    try:
        if args.size:
            size = tuple(int(v) for v in args.size.lower().split("x"))
            if len(size) != 2 or min(size) < 8:
                raise ValueError
        if args.base:
            r, d = (int(v) for v in args.base.split(","))
            base = Options(radius=r, dilation_max=d)
            base.configs()
    except ValueError:
        print(f"error: --size must look like 128x96 and --base like 1,1, got {args.size!r}, {args.base!r}",
              file=sys.stderr)
        return 2
    global _clock
    _clock = _CLOCK[args.clock]
    device = torch.device(args.device)
    default_threads = torch.get_num_threads()
    for nt in threads:
        torch.set_num_threads(nt if nt > 0 else default_threads)
        name = (torch.cuda.get_device_name(device) if device.type == "cuda"
                else f"cpu ({torch.get_num_threads()} threads)")
        if args.tracker:
            with torch.inference_mode():
                rows = bench_tracker(dataset=args.dataset, frames=args.frames, options=options, size=size,
                                     realistic=args.realistic, base=base)
            print(f"Tracker.step on {args.dataset or 'the demo sequence'} ({args.frames} frames, oracle predictor "
                  f"precomputed), {name}, torch {torch.__version__}; ms/frame, {args.clock} clock")
            print(f"{'config':<40} | {'matching':>8} | {'refine':>7} | {'tracking':>8} | {'fusion':>6} | "
                  f"{'rest':>6} | {'total':>7} | kfs | ATE cm")
            for label, ms in rows:
                print(f"{label[:40]:<40} | {ms['matching']:>8.1f} | {ms['refinement']:>7.1f} | "
                      f"{ms['tracking']:>8.1f} | {ms['fusion']:>6.1f} | {ms['rest']:>6.1f} | {ms['total']:>7.1f} | "
                      f"{int(ms['keyframes']):>3} | {ms['ate_cm']:.2f}", flush=True)
            continue
        print(f"frontend bench on {name}, torch {torch.__version__}, median of {args.repeats}, {args.clock} clock"
              + (f"; options: {options.describe()}" if options.any() else ""))
        print(f"{'size':>9} | {'matching':>9} | {'refinement':>10} | {'tracking':>9} | {'fusion':>7} | "
              f"{'match+ref+track':>15} | GN iters")
        with torch.inference_mode():
            for W, H in sizes:
                r = bench_size(W, H, repeats=args.repeats, device=device, reference=args.reference, options=options)
                print(_row(f"{W}x{H}", r), flush=True)
                if args.reference:
                    rt = r["ref_matching"] + r["ref_refinement"] + r["ref_tracking"]
                    tot = r["matching"] + r["refinement"] + r["tracking"]
                    print(f"{'reference':>9} | {r['ref_matching']:>7.1f}ms | {r['ref_refinement']:>8.1f}ms | "
                          f"{r['ref_tracking']:>7.1f}ms | {'':>7} | {rt:>13.1f}ms |", flush=True)
                    print(f"{'speed-up':>9} | {r['ref_matching'] / r['matching']:>8.1f}x | "
                          f"{r['ref_refinement'] / r['refinement']:>9.1f}x | {r['ref_tracking'] / r['tracking']:>8.1f}x"
                          f" | {'':>7} | {rt / tot:>14.1f}x | projective matches identical: "
                          f"{'yes' if r['same_matches'] else 'NO'}", flush=True)
                if "opt_matching" in r:
                    tot = r["matching"] + r["refinement"] + r["tracking"]
                    ot = r["opt_matching"] + r["opt_refinement"] + r["opt_tracking"]
                    print(_row("options", r, "opt_"), flush=True)
                    print(f"{'speed-up':>9} | {r['matching'] / r['opt_matching']:>8.1f}x | "
                          f"{r['refinement'] / r['opt_refinement']:>9.1f}x | {r['tracking'] / r['opt_tracking']:>8.1f}x"
                          f" | {'':>7} | {tot / ot:>14.1f}x |", flush=True)
                    print(f"{'':>9}   same final match {100 * r['agree_idx']:.2f}%, same projective match "
                          f"{100 * r['agree_proj']:.2f}%, same validity {100 * r['agree_valid']:.2f}%; pose vs "
                          f"default {r['pose_dt_mm']:.3f} mm / {r['pose_drot_deg']:.4f} deg; first call (compile) "
                          f"{r['opt_first_s']:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
