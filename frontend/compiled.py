"""``torch.compile``-fused versions of the matcher's two hot loops (``MatchingConfig.refine_compile`` and
``MatchingConfig.match_compile``; their default ``"auto"`` is ``inductor`` on the CPU when a C++ compiler is found,
see :func:`resolve_backend`).

In eager PyTorch every per-pixel step of the matcher is a separate pass over memory: the descriptor refinement's
floor on this project's 2-core CPU is a gather, a multiply and a reduction per candidate (``bench/frontend.py``
measures it), and the projective matcher runs some forty vector ops per LM iteration. Written as one expression per
level (refinement) or per LM iteration (projective matching), ``torch.compile`` turns each into a single loop over
the pixels that keeps the candidates and the 9-channel samples in registers. (One graph per iteration, not per
matcher call: an unrolled ten-iteration graph took inductor over ten minutes to compile on this CPU.)

The kernels compute what the eager ones do, in the same order of operations except for the summation order of the
descriptor dot products and the compiler's use of fused multiply-adds: matches agree with the eager path except where
two candidate scores, or a cost and its acceptance threshold, differ only by float round-off (``bench/frontend.py``
counts the differing matches). A backend that fails to compile (e.g. no C++ compiler for ``inductor``) is reported
once with :mod:`warnings` and the eager kernel is used instead.

Every input shape gets its own static kernel (``dynamic=False``: a dynamic-shape kernel was about half as fast
here); the matcher calls the kernels one image at a time in fixed-size chunks, so a run at one image size compiles
each kernel for one or two shapes, once (``frontend.matching.warm_up`` does it before the first frame). Compiled
code is cached on disk by torch (``TORCHINDUCTOR_CACHE_DIR``, default ``/tmp/torchinductor_<user>``): the first run
on a machine compiles for tens of seconds, later processes load the kernels in about a second plus torch.compile's
own start-up (~5 s on this project's 2-core CPU).
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Callable

import torch

__all__ = ["AUTO", "KERNELS_ENV", "compiler_available", "failed", "padded_width", "projective_step", "refine_levels",
           "resolve_backend", "run_compiled"]

AUTO = "auto"
"""``MatchingConfig.refine_compile`` / ``match_compile`` value: the fastest kernel this machine can run."""
KERNELS_ENV = "ONLINE3R_KERNELS"
"""Environment variable: ``eager`` makes ``"auto"`` mean the eager kernels (no compilation) in this process tree."""

_CACHE: dict[tuple[str, str], Callable | None] = {}


def refine_levels(table: torch.Tensor, q: torch.Tensor, pos: torch.Tensor, offs: torch.Tensor, best: torch.Tensor,
                  dilations: tuple[int, ...]) -> torch.Tensor:
    """All refinement levels for ``n`` pixels at once (the body that is compiled).

    ``table [P, F]`` zero-padded view-1 descriptors, ``q [n, F]`` view-2 descriptors (same dtype), ``pos [n]`` int64
    padded linear index of each window centre, ``offs [K]`` int64 candidate offsets of dilation 1 (u offset outer),
    ``best [n]`` float32 running best score, ``dilations`` e.g. ``(5, 4, 3, 2, 1)``. Scores are accumulated in
    float32 whatever the table's dtype. Returns the refined padded positions ``[n]``.
    """
    for d in dilations:
        s = (table[pos[:, None] + offs * d].float() * q[:, None, :].float()).sum(-1)  # [n, K]
        lmax, larg = s.max(dim=1)
        better = lmax > best
        best = torch.where(better, lmax, best)
        pos = torch.where(better, pos + offs[larg] * d, pos)
    return pos


def _sample9(img: torch.Tensor, u: torch.Tensor, v: torch.Tensor, width: int, height: int) -> list[torch.Tensor]:
    """Bilinear samples (9 lanes ``[n]``) of ``img [H*W, 9]`` at ``(u, v)``, computed as the CPU
    ``grid_sample(align_corners=True, padding_mode="border")`` does from the normalised coordinates
    ``u·2/(W-1) - 1`` (unnormalise ``(x + 1)·(W-1)/2``, clip, corner weights, ``nw + ne + sw + se`` as a chain of
    fused multiply-adds): the samples equal ``grid_sample``'s bit for bit on float32 inputs."""
    ix = ((u * (2.0 / (width - 1)) - 1.0) + 1.0) * ((width - 1) / 2.0)
    iy = ((v * (2.0 / (height - 1)) - 1.0) + 1.0) * ((height - 1) / 2.0)
    ix = ix.clamp(0.0, width - 1.0)
    iy = iy.clamp(0.0, height - 1.0)
    x0f, y0f = torch.floor(ix), torch.floor(iy)
    x1f, y1f = x0f + 1.0, y0f + 1.0
    nw = (x1f - ix) * (y1f - iy)
    ne = (ix - x0f) * (y1f - iy)
    sw = (x1f - ix) * (iy - y0f)
    se = (ix - x0f) * (iy - y0f)
    x0, y0 = x0f.long(), y0f.long()
    x1, y1 = (x0 + 1).clamp(max=width - 1), (y0 + 1).clamp(max=height - 1)
    i00, i01 = y0 * width + x0, y0 * width + x1
    i10, i11 = y1 * width + x0, y1 * width + x1
    out = []
    for c in range(9):  # the CPU kernel's fused multiply-add chain, one rounding per step (emulated in float64)
        acc = (img[i00, c] * nw).double()
        acc = (acc + img[i01, c].double() * ne.double()).to(img.dtype).double()
        acc = (acc + img[i10, c].double() * sw.double()).to(img.dtype).double()
        out.append((acc + img[i11, c].double() * se.double()).to(img.dtype))
    return out


def _evaluate(img: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor, t2: torch.Tensor, u: torch.Tensor,
              v: torch.Tensor, width: int, height: int) -> tuple[list[torch.Tensor], torch.Tensor]:
    """[ray error e (3) | d/du (3) | d/dv (3)] lanes at ``(u, v)`` and the cost ``|e|²``."""
    s = _sample9(img, u, v, width, height)
    n = torch.sqrt(s[0] * s[0] + s[1] * s[1] + s[2] * s[2])
    ok = n > 1e-12
    inv = torch.where(ok, n, torch.ones_like(n))
    e0 = torch.where(ok, s[0] / inv, torch.zeros_like(n)) - t0
    e1 = torch.where(ok, s[1] / inv, torch.zeros_like(n)) - t1
    e2 = torch.where(ok, s[2] / inv, torch.zeros_like(n)) - t2
    return [e0, e1, e2, *s[3:]], e0 * e0 + e1 * e1 + e2 * e2


def projective_step(img: torch.Tensor, t: torch.Tensor, state: torch.Tensor, width: int, height: int,
                    convergence_thresh: float, first: bool) -> torch.Tensor:
    """One LM iteration of the projective matcher for one image (the body that is compiled).

    ``img [H*W, 9]`` channel-last ray image (rays, d/du, d/dv), ``t [3, n]`` unit target rays, ``state [14, n]`` =
    rows ``u, v, lam, cost, converged (0/1), e (3), d/du (3), d/dv (3)``. ``first`` evaluates the start point
    (``u, v`` already clamped; ``lam`` set) instead of iterating. Returns the new state. The iteration is that of
    :func:`frontend.matching.projective_match`.
    """
    t0, t1, t2 = t[0], t[1], t[2]
    u, v, lam, cost, conv = state[0], state[1], state[2], state[3], state[4]
    if first:
        G, cost = _evaluate(img, t0, t1, t2, u, v, width, height)
        return torch.stack([u, v, lam, cost, torch.zeros_like(u), *G])
    e0, e1, e2, gx0, gx1, gx2, gy0, gy1, gy2 = state[5:].unbind(0)
    a00 = gx0 * gx0 + gx1 * gx1 + gx2 * gx2 + lam
    a01 = gx0 * gy0 + gx1 * gy1 + gx2 * gy2
    a11 = gy0 * gy0 + gy1 * gy1 + gy2 * gy2 + lam
    b0 = -(gx0 * e0 + gx1 * e1 + gx2 * e2)
    b1 = -(gy0 * e0 + gy1 * e1 + gy2 * e2)
    det = a00 * a11 - a01 * a01
    ok = det > 0
    det = torch.where(ok, det, torch.ones_like(det))
    du = torch.where(ok, (a11 * b0 - a01 * b1) / det, torch.zeros_like(det))
    dv = torch.where(ok, (a00 * b1 - a01 * b0) / det, torch.zeros_like(det))
    du = torch.nan_to_num(du, nan=0.0, posinf=0.0, neginf=0.0)
    dv = torch.nan_to_num(dv, nan=0.0, posinf=0.0, neginf=0.0)
    cu = (du + u).clamp(1.0, width - 2.0)
    cv = (dv + v).clamp(1.0, height - 2.0)
    G_new, cost_new = _evaluate(img, t0, t1, t2, cu, cv, width, height)
    accept = cost_new < cost
    G = [torch.where(accept, a, b) for a, b in zip(G_new, state[5:].unbind(0), strict=True)]
    conv = torch.where(accept, cost_new < convergence_thresh, cost < convergence_thresh).to(u.dtype)
    return torch.stack([torch.where(accept, cu, u), torch.where(accept, cv, v),
                        torch.where(accept, lam * 0.1, lam * 10.0), torch.where(accept, cost_new, cost), conv, *G])


def padded_width(n: int, dtype: torch.dtype, device: torch.device | str) -> int:
    """Descriptor width the compiled refinement stores ``n`` channels in: ``n`` rounded up to whole 512-bit vectors
    for float32 on a CPU whose kernels use AVX-512 (24 -> 32), else ``n``. The extra channels are zeros in both
    descriptor sets, so every score is the same float sum (``x + 0`` is exact); the dot product then has no masked
    tail and rows start on vector boundaries (24 channels at 512x384, one thread: the refinement alone 0.80-0.90x
    the time, inside ``Tracker.step`` about 0.95x)."""
    if dtype != torch.float32 or torch.device(device).type != "cpu" or torch.backends.cpu.get_cpu_capability() \
            not in ("AVX512", "AVX512_BF16", "AMX"):
        return n
    return -(-n // 16) * 16


def compiler_available() -> bool:
    """Whether a C++ compiler for inductor's CPU kernels is on ``PATH`` (``$CXX``, ``c++``, ``g++`` or ``clang++``)."""
    names = [os.environ.get("CXX", ""), "c++", "g++", "clang++"]
    return any(n and shutil.which(n) for n in names)


def resolve_backend(name: str | None, device: torch.device | str) -> str | None:
    """The torch.compile backend a ``MatchingConfig`` kernel field asks for on ``device``: ``None`` (the eager
    kernel) or a backend name. ``"auto"`` is ``"inductor"`` for CPU tensors when :func:`compiler_available` and the
    environment does not set ``ONLINE3R_KERNELS=eager``; else ``None`` (also on CUDA, where the kernels are untuned:
    the eager ones are used there). Any other value is returned as it is."""
    if name != AUTO:
        return name
    if os.environ.get(KERNELS_ENV, "").strip().lower() == "eager":
        return None
    if torch.device(device).type != "cpu" or not compiler_available():
        return None
    return "inductor"


def failed(fn: Callable, backend: str) -> bool:
    """Whether compiling ``fn`` with ``backend`` failed in this process (its calls then run the eager kernel)."""
    key = (fn.__name__, backend)
    return key in _CACHE and _CACHE[key] is None


def run_compiled(fn: Callable, backend: str, *args, **kwargs):
    """Run ``torch.compile(fn, backend=backend, dynamic=False)`` (built once per process and backend; one static
    kernel per input shape: static kernels are ~2x faster than dynamic-shape ones here).

    On any failure to build or compile (unknown backend, no C++ compiler, ...) warn once, remember it and return
    None: the caller then runs its eager kernel.
    """
    key = (fn.__name__, backend)
    if key in _CACHE and _CACHE[key] is None:
        return None
    try:
        if key not in _CACHE:
            _CACHE[key] = torch.compile(fn, backend=backend, dynamic=False)
        return _CACHE[key](*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - any compiler/toolchain failure means: use the eager kernel
        _CACHE[key] = None
        first = str(exc).splitlines()[0] if str(exc) else ""
        warnings.warn(f"torch.compile backend {backend!r} failed for {fn.__name__} ({type(exc).__name__}: {first}); "
                      "using the eager kernel", RuntimeWarning, stacklevel=2)
        return None
