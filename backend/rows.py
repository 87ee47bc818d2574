"""Correspondence rows of the global problem and the bound programs that reduce them to per-row Gram blocks.

The solver (:mod:`backend.solver`) cuts every directed edge's correspondences into rows of at most ``S`` slots
(padded with quality 0) so that all edges batch alike (:class:`Layout`, built once per
:class:`~backend.graph.Correspondences` and cached on it). A :class:`RowProgram`, also cached with the layout, holds
the per-slot data of a solve (:class:`Static`: the predicting point ``X_j``, the measurement from ``X_i`` and two
robust-weight constants per scalar residual), gathered by :meth:`RowProgram.load` at the start of every solve,
and turns the rows' local poses into Gram blocks at every Gauss-Newton iteration.

The sqrt-weighted rows ``sqrt(w)·[J_local | e]`` of each correspondence fall into two groups with a fixed zero
pattern (mast3r_slam.md §7.2):

* the *wide* rows (the 3 ray rows, or the 2 pixel rows when calibrated) have no scale column: their Gram over
  ``(tau, omega, e)`` is ``[7, 7]`` per row of the layout;
* the *narrow* row (the distance row, or the log-depth row) has 4 non-zero Jacobian columns
  (:attr:`Mode.narrow_cols`): its Gram over those and ``e`` is ``[5, 5]``.

Both Grams are batched matrix products (``bmm``) over the rows of a chunk; the sign of a residual's whole row is
free (``(-a)(-a)^T = a a^T``), which the ray rows use to skip negations.

How it is fast: each chunk's calls (``torch`` functions with ``out=``) are bound once per layout with
``functools.partial`` to views of buffers allocated once, so an iteration is a flat loop over prepared calls
without Python-side tensor bookkeeping; zero entries of the row buffers are never rewritten and dead buffers are
reused; the robust weight needs 4 passes (``sqrt(w) = c1·rsqrt(max(|e|, ks))`` with ``c1 = sqrt(k·s)``,
``ks = k/s``, ``s`` the sqrt-information); chunks (``SolverConfig.chunk_pixels``) are sized so that a chunk's
buffers stay in the L2 cache. Measured on one core of this project's CPU, ~30 ns per slot and iteration.

Shapes: ``R`` rows of ``S`` slots; component-major ``[Rc, c, S]`` per chunk of ``Rc`` rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import torch

from backend.config import SolverConfig
from backend.graph import Correspondences
from geometry.camera import Intrinsics

PAD = 16
"""Zeros after each ``S``-slot line of the row buffers (power-of-two strides alias in the CPU caches)."""


@dataclass(frozen=True)
class Layout:
    """Correspondences cut into rows of at most ``S`` slots (padded with ``q = 0``); each row belongs to one edge."""

    ii: torch.Tensor
    """``[E]`` long, measuring keyframe of each directed edge (on the solve's device)."""
    jj: torch.Tensor
    """``[E]`` long, predicting keyframe of each directed edge."""
    row_edge: torch.Tensor
    """``[R]`` long, directed edge of each row."""
    flat_j: torch.Tensor
    """``[R, S]`` long, ``jj·HW + k`` (padding: the edge's first pixel)."""
    flat_i: torch.Tensor
    """``[R, S]`` long, ``ii·HW + m``."""
    m: torch.Tensor
    """``[R, S]`` long, pixel of ``i``."""
    q: torch.Tensor
    """``[R, S]`` match quality, 0 marks padding."""
    rows_per_chunk: int
    """Rows processed together."""
    derived: dict = field(default_factory=dict, compare=False, repr=False)
    """Tensors derived from the layout alone (gather indices), cached with it. Nothing here may refer back to the
    layout: a reference cycle would keep a replaced layout's tensors alive until the cyclic garbage collector runs
    (measured: up to 700 MiB of a long run's backend). Programs are cached beside the layout, in the
    correspondences' cache (``backend.solver``)."""

    def tensors(self) -> list[torch.Tensor]:
        """Every tensor held by the layout and what is cached with it (for memory accounting)."""
        out = [self.ii, self.jj, self.row_edge, self.flat_j, self.flat_i, self.m, self.q]
        return out + [v for v in self.derived.values() if isinstance(v, torch.Tensor)]

    @property
    def n_rows(self) -> int:
        """Number of rows ``R``."""
        return int(self.row_edge.numel())

    @property
    def segment(self) -> int:
        """Slots per row ``S``."""
        return int(self.q.shape[1])

    def chunks(self) -> list[tuple[int, int]]:
        """Row ranges ``[a, b)`` of the chunks."""
        R, rc = self.n_rows, self.rows_per_chunk
        return [(a, min(a + rc, R)) for a in range(0, R, rc)]


def build_layout(corr: Correspondences, hw: int, *, segment: int, chunk_pixels: int, dtype: torch.dtype,
                 device: torch.device) -> Layout:
    """Cut every directed edge's correspondences into rows of ``S`` slots (all vectorised).

    ``S`` is the largest count rounded up to a multiple of 16 (aligned lines in the row buffers), at most
    ``segment``.
    """
    counts = (corr.offsets[1:] - corr.offsets[:-1]).cpu()
    n_max = int(counts.max()) if counts.numel() else 0
    S = max(1, min(int(segment), -(-n_max // 16) * 16))
    n_seg = (counts + S - 1) // S
    row_edge = torch.repeat_interleave(torch.arange(counts.numel()), n_seg)
    seg_off = torch.cumsum(n_seg, 0) - n_seg
    rank = torch.arange(row_edge.numel()) - seg_off[row_edge]
    start = corr.offsets[:-1].cpu()[row_edge] + rank * S
    length = torch.minimum(counts[row_edge] - rank * S, torch.tensor(S))
    col = torch.arange(S)
    valid = col[None, :] < length[:, None]
    src = torch.where(valid, start[:, None] + col[None, :], start[:, None])
    k = corr.k.cpu().long()[src]
    m = corr.m.cpu().long()[src]
    q = torch.where(valid, corr.q.cpu().to(dtype)[src], torch.zeros((), dtype=dtype))
    ii = corr.ii.cpu()[row_edge][:, None]
    jj = corr.jj.cpu()[row_edge][:, None]
    return Layout(ii=corr.ii.to(device), jj=corr.jj.to(device), row_edge=row_edge.to(device),
                  flat_j=(jj * hw + k).to(device), flat_i=(ii * hw + m).to(device),
                  m=m.to(device), q=q.to(device), rows_per_chunk=max(1, int(chunk_pixels) // S))


@dataclass(frozen=True)
class Mode:
    """Residual type: the scalar residuals per correspondence, wide ones first (mast3r_slam.md §7.2)."""

    name: str
    """``"ray"`` or ``"calib"``."""
    sigmas: tuple[float, ...]
    """Standard deviation of each scalar residual."""
    narrow_cols: tuple[int, ...]
    """Columns (of ``tau0..2, omega0..2, sigma``) of the narrow row's 4 non-zero Jacobian entries."""

    @property
    def n_res(self) -> int:
        """Scalar residuals per correspondence."""
        return len(self.sigmas)

    @property
    def n_wide(self) -> int:
        """Wide rows per correspondence."""
        return len(self.sigmas) - 1


def mode_of(cfg: SolverConfig, calibrated: bool) -> Mode:
    """The residual type of a solve."""
    if calibrated:
        return Mode("calib", (cfg.sigma_pixel, cfg.sigma_pixel, cfg.sigma_depth), (2, 3, 4, 6))
    return Mode("ray", (cfg.sigma_ray, cfg.sigma_ray, cfg.sigma_ray, cfg.sigma_dist), (0, 1, 2, 6))


def weight_constants(q: torch.Tensor, mode: Mode, k: float, *, out: tuple[torch.Tensor, torch.Tensor] | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(c1, ks) [R, n_res, S]`` of qualities ``q [R, S]``: ``sqrt(k·s)`` and ``k/s`` (inf where ``s = 0``) of the
    sqrt-information ``s = sqrt(q)/sigma`` of every scalar residual."""
    # c1 = sqrt(k/sigma)·q^(1/4), ks = k·sigma/sqrt(q): two passes over q, then one product per residual.
    q = torch.clamp(q, min=0.0)
    q4 = torch.sqrt(torch.sqrt(q))
    iq2 = torch.rsqrt(q)  # inf where q = 0 (padding): ks = inf, c1 = 0
    R, S = q.shape
    if out is None:
        out = (torch.empty(R, mode.n_res, S, dtype=q.dtype, device=q.device),
               torch.empty(R, mode.n_res, S, dtype=q.dtype, device=q.device))
    c1, ks = out
    for c, sig in enumerate(mode.sigmas):
        torch.mul(q4, math.sqrt(k / sig), out=c1[:, c])
        torch.mul(iq2, k * sig, out=ks[:, c])
    return c1, ks


@dataclass(frozen=True)
class Static:
    """Pointmap data of rows ``[a, b)`` for one solve, component-major ``[Rc, c, S]``."""

    Xj: torch.Tensor
    """``[Rc, 3, S]`` predicting points in ``j``'s frame (ray-constrained when calibrated)."""
    meas: torch.Tensor
    """Ray: ``[Rc, 4, S]`` unit ray and norm of ``X_i``; calibrated: ``[Rc, 3, S]`` ``(u_m, v_m, log z_i)``."""
    c1: torch.Tensor
    """``[Rc, n_res, S]`` ``sqrt(k·s)`` per scalar residual (0: unused)."""
    ks: torch.Tensor
    """``[Rc, n_res, S]`` ``k/s`` (inf: unused)."""


@dataclass(frozen=True)
class Problem:
    """What one solve reads: flattened maps and the layout."""

    points: torch.Tensor
    """``[N·HW, 3]`` pointmaps (ray-constrained when calibrated)."""
    conf: torch.Tensor
    """``[N·HW]`` average confidences."""
    layout: Layout
    mode: Mode
    K: Intrinsics | None
    uv: torch.Tensor | None
    """``[HW, 2]`` pixel grid (calibrated)."""


def _component_index(lay: Layout, which: str, comps: tuple[int, ...]) -> torch.Tensor:
    """``[R, len(comps), S]`` indices of ``points.view(-1)`` (``[N·HW, 3]`` row-major) that gather the slots'
    points of ``j`` (``which = "j"``) or ``i`` component-major in one pass (cached with the layout)."""
    key = ("component index", which, comps)
    hit = lay.derived.get(key)
    if hit is None:
        flat = lay.flat_j if which == "j" else lay.flat_i
        c = torch.tensor(comps, dtype=flat.dtype, device=flat.device)
        hit = 3 * flat[:, None, :] + c[None, :, None]
        if hit.numel() == 0 or int(hit.max()) < 2**31 - 1:
            hit = hit.int()  # half the memory
        lay.derived[key] = hit
    return hit


def gather_static(prob: Problem, a: int, b: int, cfg: SolverConfig, *, Xj: torch.Tensor, meas: torch.Tensor
                  ) -> torch.Tensor | None:
    """Gather the points of rows ``[a, b)`` into ``Xj [Rc, 3, S]`` and derive their measurements into ``meas``
    (contiguous outputs). Returns the ``[Rc, S]`` validity of the slots (mast3r_slam.md §7.2: measured point of norm
    0, or depth at most ``depth_eps``; confidence gate), or None when all are valid. On a GPU the mask is always
    returned: finding out that every slot is valid would wait for the device (a host sync per chunk), and an
    all-valid mask drops nothing."""
    lay = prob.layout
    no_sync = prob.points.device.type != "cpu"
    Rc, S = b - a, lay.segment
    flat_pts = prob.points.reshape(-1)
    torch.index_select(flat_pts, 0, _component_index(lay, "j", (0, 1, 2))[a:b].reshape(-1), out=Xj.view(-1))
    if prob.mode.name == "ray":
        Xi = flat_pts.index_select(0, _component_index(lay, "i", (0, 1, 2))[a:b].reshape(-1)).view(Rc, 3, S)
        di = meas[:, 3]
        torch.mul(Xi[:, 0], Xi[:, 0], out=di)
        di.addcmul_(Xi[:, 1], Xi[:, 1]).addcmul_(Xi[:, 2], Xi[:, 2]).sqrt_()
        valid = di > 0 if no_sync else (None if (di.numel() == 0 or bool(di.min() > 0)) else di > 0)
        torch.div(Xi, (di if valid is None else torch.where(valid, di, torch.ones_like(di)))[:, None],
                  out=meas[:, :3])
    else:
        zi = flat_pts.index_select(0, _component_index(lay, "i", (2,))[a:b].reshape(-1)).view(Rc, S)
        valid = zi > cfg.depth_eps if no_sync else (
            None if (zi.numel() == 0 or bool(zi.min() > cfg.depth_eps)) else zi > cfg.depth_eps)
        m, W = lay.m[a:b], prob.K.width
        meas[:, 0].copy_(m % W)
        meas[:, 1].copy_(torch.div(m, W, rounding_mode="floor"))
        torch.log(zi if valid is None else torch.where(valid, zi, torch.ones_like(zi)), out=meas[:, 2])
    if cfg.C_conf > 0:
        fj, fi = lay.flat_j[a:b].reshape(-1), lay.flat_i[a:b].reshape(-1)
        ok_c = ((prob.conf.index_select(0, fi) > cfg.C_conf) & (prob.conf.index_select(0, fj) > cfg.C_conf))
        ok_c = ok_c.reshape(Rc, S)
        valid = ok_c if valid is None else valid & ok_c
    if no_sync:
        return valid
    return None if valid is None or bool(valid.all()) else valid


def _drop(c1: torch.Tensor, ks: torch.Tensor, valid: torch.Tensor) -> None:
    """Give the invalid slots of ``valid [Rc, S]`` zero weight (``c1 = 0``, ``ks = inf``), in place."""
    bad = ~valid[:, None].expand_as(c1)
    c1.masked_fill_(bad, 0.0)
    ks.masked_fill_(bad, math.inf)


def static_bytes(lay: Layout, mode: Mode) -> int:
    """Bytes the gathered data of all rows takes: ``3 + |meas| + 2·n_res`` numbers per slot."""
    n = 3 + (4 if mode.name == "ray" else 3) + 2 * mode.n_res
    return lay.q.numel() * n * lay.q.element_size()


# --------------------------------------------------------------------------------------------------------------------
# Bound programs.


def _ray_views(buf: dict[str, torch.Tensor], Rc: int, S: int) -> dict[str, torch.Tensor]:
    """Views of the work buffers that the ray calls of a chunk of ``Rc`` rows use (shared by all such chunks)."""
    P, RD, E, SW, inv = (buf[n][:Rc] for n in ("P", "RD", "E", "SW", "inv"))
    Aw_full, An_full = buf["Aw"][:Rc], buf["An"][:Rc]
    Aw, An = Aw_full[..., :S], An_full[..., :S]
    T3, ROT = Aw[:, 0:3], Aw[:, 3:6]  # [Rc, col, c, S], c = ray component
    v = dict(P=P, RD=RD, E=E, SW=SW, inv=inv, Aw2=Aw_full.view(Rc, 7, -1), An_full=An_full, T3=T3, EROW=Aw[:, 6],
             T3diag=torch.diagonal(T3, dim1=1, dim2=2), Ar=E[:, :3], An_t=An[:, 0:3], An_s=An[:, 3], An_e=An[:, 4])
    v.update(d=RD[:, 3], d1=RD[:, 3][:, None], r=RD[:, :3], w=SW[:, :3], E3=E[:, 3], SW3=SW[:, 3],
             SW3c=SW[:, 3:4], Eray=E[:, :3], r_col=RD[:, :3][:, :, None], ar_row=E[:, :3][:, None],
             aT=P.transpose(1, 2))
    for i in range(3):
        v[f"P{i}"], v[f"r{i}"], v[f"w{i}"] = P[:, i], RD[:, i], SW[:, i]
        for c in range(3):
            if i != c:
                v[f"ROT{i}{c}"] = ROT[:, i, c]
    return v


def _ray_calls(sR: torch.Tensor, t: torch.Tensor, st: Static, v: dict[str, torch.Tensor], G7: torch.Tensor,
               G5: torch.Tensor) -> list[Callable[[], object]]:
    """Calls that write ``G7 = Aw·Aw^T`` and ``G5 = An·An^T`` of a chunk (ray + distance residuals); ``v`` from
    :func:`_ray_views`."""
    P, RD, E, SW, inv, d, r, w = v["P"], v["RD"], v["E"], v["SW"], v["inv"], v["d"], v["r"], v["w"]
    a, ar = P, v["Ar"]  # aliases (smaller working set): P and E are no longer needed when these are formed
    m, neg = torch.mul, torch.Tensor.neg_
    return [
        partial(torch.bmm, sR, st.Xj, out=P), partial(torch.Tensor.add_, P, t),  # P = sR·X_j + t
        partial(m, v["P0"], v["P0"], out=d), partial(torch.Tensor.addcmul_, d, v["P1"], v["P1"]),
        partial(torch.Tensor.addcmul_, d, v["P2"], v["P2"]), partial(torch.Tensor.sqrt_, d),  # d = |P|
        partial(torch.clamp, v["d1"], min=1e-30, out=inv), partial(torch.Tensor.reciprocal_, inv),
        partial(m, P, inv, out=r),  # r = P/|P|
        partial(torch.sub, RD, st.meas, out=E),  # e = (r - r_i, |P| - |X_i|)
        partial(torch.abs, E, out=SW), partial(torch.maximum, SW, st.ks, out=SW),
        partial(torch.Tensor.rsqrt_, SW), partial(torch.Tensor.mul_, SW, st.c1),  # sqrt(w)
        # Residual entries first (then E is free). Ray rows are stored negated:
        # -sqrt(w_c)·[(delta_ca - r_c r_a)/|P|, -[r]x row c, e_c]; the distance row is sqrt(w_d)·[r^T, 0, |P|, e_d].
        partial(m, v["Eray"], w, out=v["EROW"]), partial(neg, v["EROW"]),
        partial(m, v["E3"], v["SW3"], out=v["An_e"]),
        partial(m, w, inv, out=a), partial(m, a, r, out=ar),
        partial(m, v["r_col"], v["ar_row"], out=v["T3"]),
        partial(torch.Tensor.sub_, v["T3diag"], v["aT"]),
        partial(m, v["r2"], v["w0"], out=v["ROT10"]), partial(neg, v["ROT10"]),
        partial(m, v["r1"], v["w0"], out=v["ROT20"]),
        partial(m, v["r2"], v["w1"], out=v["ROT01"]),
        partial(m, v["r0"], v["w1"], out=v["ROT21"]), partial(neg, v["ROT21"]),
        partial(m, v["r1"], v["w2"], out=v["ROT02"]), partial(neg, v["ROT02"]),
        partial(m, v["r0"], v["w2"], out=v["ROT12"]),
        partial(m, r, v["SW3c"], out=v["An_t"]), partial(m, d, v["SW3"], out=v["An_s"]),
        partial(torch.bmm, v["Aw2"], v["Aw2"].transpose(1, 2), out=G7),
        partial(torch.bmm, v["An_full"], v["An_full"].transpose(1, 2), out=G5),
    ]


def _calib_calls(sR: torch.Tensor, t: torch.Tensor, st: Static, buf: dict[str, torch.Tensor], Rc: int,
                 G7: torch.Tensor, G5: torch.Tensor, K: Intrinsics, cfg: SolverConfig
                 ) -> list[Callable[[], object]]:
    """Like :func:`_ray_calls` for the pixel + log-depth residuals (points behind the camera or beyond the border
    get zero weight)."""
    S = st.Xj.shape[2]
    P, E, SW, iz, lz, XY, UV, t2, xy, ok, ok2 = (
        buf[n][:Rc] for n in ("P", "E", "SW", "iz", "lz", "XY", "UV", "t2", "xy", "ok", "ok2"))
    Aw_full, An_full = buf["Aw"][:Rc], buf["An"][:Rc]
    Aw, An = Aw_full[..., :S], An_full[..., :S]
    dt, dev = P.dtype, P.device
    f = torch.tensor([K.fx, K.fy], dtype=dt, device=dev)[None, :, None]
    c = torch.tensor([K.cx, K.cy], dtype=dt, device=dev)[None, :, None]
    ctr = torch.tensor([(K.width - 1) / 2, (K.height - 1) / 2], dtype=dt, device=dev)[None, :, None]
    half = ctr - cfg.pixel_border
    one = torch.ones((), dtype=dt, device=dev)
    z = P[:, 2:3]
    xb, yb = XY[:, 0], XY[:, 1]
    swf = UV  # (fx·w0, fy·w1), reusing UV's buffer once the residual is formed
    w2 = SW[:, 2]
    Aw2 = Aw_full.view(Rc, 7, -1)
    m = torch.mul
    return [
        partial(torch.bmm, sR, st.Xj, out=P), partial(torch.Tensor.add_, P, t),
        partial(torch.gt, z, cfg.depth_eps, out=ok),
        partial(torch.where, ok, z, one, out=iz), partial(torch.log, iz, out=lz), partial(torch.Tensor.reciprocal_, iz),
        partial(m, P[:, :2], iz, out=XY), partial(torch.addcmul, c, XY, f, out=UV),  # (u, v)
        partial(torch.sub, UV, ctr, out=t2), partial(torch.Tensor.abs_, t2), partial(torch.lt, t2, half, out=ok2),
        partial(torch.logical_and, ok, ok2[:, 0:1], out=ok), partial(torch.logical_and, ok, ok2[:, 1:2], out=ok),
        partial(torch.sub, UV, st.meas[:, :2], out=E[:, :2]), partial(torch.sub, lz, st.meas[:, 2:3], out=E[:, 2:3]),
        partial(torch.abs, E, out=SW), partial(torch.maximum, SW, st.ks, out=SW),
        partial(torch.Tensor.rsqrt_, SW), partial(torch.Tensor.mul_, SW, st.c1), partial(torch.Tensor.mul_, SW, ok),
        # Pixel rows: sqrt(w)·[fx/z, 0, -fx x/z, -fx x y, fx(1 + x^2), -fx y, e_u] and the same for v (x, y = x/z,
        # y/z).
        partial(m, E[:, :2], SW[:, :2], out=Aw[:, 6]),
        partial(m, SW[:, :2], f, out=swf), partial(m, swf, iz, out=t2),
        partial(torch.Tensor.copy_, torch.diagonal(Aw[:, 0:2], dim1=1, dim2=2), t2.transpose(1, 2)),
        partial(m, t2, XY, out=Aw[:, 2]), partial(torch.Tensor.neg_, Aw[:, 2]),
        partial(m, xb, yb, out=xy[:, 0]),
        partial(m, swf[:, 0], xy[:, 0], out=Aw[:, 3, 0]), partial(torch.Tensor.neg_, Aw[:, 3, 0]),
        partial(m, swf[:, 1], xy[:, 0], out=Aw[:, 4, 1]),
        partial(torch.addcmul, one, XY, XY, out=t2), partial(torch.Tensor.mul_, t2, swf),
        partial(torch.Tensor.copy_, Aw[:, 4, 0], t2[:, 0]), partial(torch.neg, t2[:, 1], out=Aw[:, 3, 1]),
        partial(m, swf[:, 0], yb, out=Aw[:, 5, 0]), partial(torch.Tensor.neg_, Aw[:, 5, 0]),
        partial(m, swf[:, 1], xb, out=Aw[:, 5, 1]),
        # Log-depth row: sqrt(w)·[1/z, y, -x, 1, e] over (tau_z, omega_x, omega_y, sigma, e).
        partial(m, iz[:, 0], w2, out=An[:, 0]), partial(m, yb, w2, out=An[:, 1]),
        partial(m, xb, w2, out=An[:, 2]), partial(torch.Tensor.neg_, An[:, 2]),
        partial(torch.Tensor.copy_, An[:, 3], w2), partial(m, E[:, 2], w2, out=An[:, 4]),
        partial(torch.bmm, Aw2, Aw2.transpose(1, 2), out=G7),
        partial(torch.bmm, An_full, An_full.transpose(1, 2), out=G5),
    ]


def _buffers(mode: Mode, rows: int, S: int, dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    def e(*shape: int, dt: torch.dtype = dtype) -> torch.Tensor:
        return torch.empty(rows, *shape, dtype=dt, device=device)

    nw = mode.n_wide
    buf = {"P": e(3, S), "E": e(mode.n_res, S), "SW": e(mode.n_res, S),
           # Row buffers: entries that are structurally zero are never written and stay zero.
           "Aw": torch.zeros(rows, 7, nw, S + PAD, dtype=dtype, device=device),
           "An": torch.zeros(rows, 5, S + PAD, dtype=dtype, device=device)}
    if mode.name == "ray":
        buf.update(RD=e(4, S), inv=e(1, S))
    else:
        buf.update(iz=e(1, S), lz=e(1, S), XY=e(2, S), UV=e(2, S), t2=e(2, S), xy=e(1, S),
                   ok=e(1, S, dt=torch.bool), ok2=e(2, S, dt=torch.bool))
    return buf


WIDE_COLS = (0, 1, 2, 3, 4, 5, 7)
"""Where the wide Gram's rows go in the ``[8, 8]`` block ``[[H, g], [g^T, w e^2]]`` (7 = residual)."""


def program_key(mode: Mode, cfg: SolverConfig, K: Intrinsics | None, dtype: torch.dtype, device: torch.device,
                cache: bool) -> tuple:
    """What a :class:`RowProgram` depends on besides the layout (it is cached with the layout under this key)."""
    return ("program", mode, cfg.huber, cfg.depth_eps, cfg.pixel_border, K, dtype, str(device), cache)


class _Loaded:
    """The solve that a program's bound calls read, set by :meth:`RowProgram.load`. Held apart from the program so
    that the calls do not refer to the program (no reference cycle: a program is freed as soon as it is dropped)."""

    __slots__ = ("prob", "cfg")

    def __init__(self, cfg: SolverConfig) -> None:
        self.prob: Problem | None = None
        self.cfg = cfg


def _refill(src: _Loaded, q: torch.Tensor, mode: Mode, out: Static, a: int, b: int) -> None:
    """Gather rows ``[a, b)`` of the loaded solve into the shared buffers ``out`` (``q``: those rows' qualities)."""
    assert src.prob is not None
    valid = gather_static(src.prob, a, b, src.cfg, Xj=out.Xj, meas=out.meas)
    weight_constants(q, mode, src.cfg.huber, out=(out.c1, out.ks))
    if valid is not None:
        _drop(out.c1, out.ks, valid)


class RowProgram:
    """Everything a solve runs per iteration on the rows: local poses in, per-row Gram blocks out.

    Built once per layout and configuration (binding every call to its buffers costs about as much as gathering
    the data) and cached with the layout; :meth:`load` gathers a solve's pointmap data into the bound buffers. With
    ``cache=False`` (problems above ``SolverConfig.cache_bytes``) each chunk's data is gathered again into a shared
    buffer every iteration instead.
    """

    def __init__(self, lay: Layout, mode: Mode, cfg: SolverConfig, K: Intrinsics | None, *, dtype: torch.dtype,
                 device: torch.device, cache: bool) -> None:
        self.lay, self.mode, self.cache = lay, mode, cache
        self._src = _Loaded(cfg)
        R, S = lay.n_rows, lay.segment
        nm = 4 if mode.name == "ray" else 3

        def e(*shape: int) -> torch.Tensor:
            return torch.empty(*shape, dtype=dtype, device=device)

        self.sR, self.t, self.G7, self.G5 = e(R, 3, 3), e(R, 3, 1), e(R, 7, 7), e(R, 5, 5)
        rows = min(lay.rows_per_chunk, max(R, 1))
        buf = _buffers(mode, rows, S, dtype, device)
        if cache:  # the data of every row, and the robust-weight constants (re-derived when slots were dropped)
            self.data = Static(e(R, 3, S), e(R, nm, S), *weight_constants(lay.q, mode, cfg.huber))
            self._dropped = False
            st_all = self.data
        else:
            shared = Static(e(rows, 3, S), e(rows, nm, S), e(rows, mode.n_res, S), e(rows, mode.n_res, S))
            st_all = shared
        self._owned = [self.sR, self.t, self.G7, self.G5, *buf.values(), st_all.Xj, st_all.meas, st_all.c1,
                       st_all.ks]
        self.calls: list[Callable[[], object]] = []
        views: dict[int, dict[str, torch.Tensor]] = {}
        for a, b in lay.chunks():
            if cache:
                st = Static(*(x[a:b] for x in (self.data.Xj, self.data.meas, self.data.c1, self.data.ks)))
            else:
                st = Static(*(x[: b - a] for x in (shared.Xj, shared.meas, shared.c1, shared.ks)))
                self.calls.append(partial(_refill, self._src, lay.q[a:b], mode, st, a, b))
            if mode.name == "ray":
                if b - a not in views:
                    views[b - a] = _ray_views(buf, b - a, S)
                self.calls += _ray_calls(self.sR[a:b], self.t[a:b], st, views[b - a], self.G7[a:b], self.G5[a:b])
            else:
                self.calls += _calib_calls(self.sR[a:b], self.t[a:b], st, buf, b - a, self.G7[a:b], self.G5[a:b],
                                           K, cfg)

    def tensors(self) -> list[torch.Tensor]:
        """The buffers this program owns."""
        return list(self._owned)

    def load(self, prob: Problem, cfg: SolverConfig) -> None:
        """Take the pointmap data of this solve (``prob.layout`` must be this program's layout; ``cfg`` may differ
        from the build's only in what :func:`program_key` leaves out, e.g. ``C_conf``)."""
        if prob.layout is not self.lay:
            raise ValueError("RowProgram.load: the problem has another layout")
        self._src.prob, self._src.cfg = prob, cfg
        if not self.cache:
            return
        d = self.data
        dropped = []
        for a, b in self.lay.chunks():
            valid = gather_static(prob, a, b, self.cfg, Xj=d.Xj[a:b], meas=d.meas[a:b])
            if valid is not None:
                dropped.append((a, b, valid))
        if dropped or self._dropped:
            weight_constants(self.lay.q, self.mode, self.cfg.huber, out=(d.c1, d.ks))
        for a, b, valid in dropped:
            _drop(d.c1[a:b], d.ks[a:b], valid)
        self._dropped = bool(dropped)

    def unload(self) -> None:
        """Drop the loaded solve (its pointmaps: a copy of every map in calibrated mode), keeping the bound buffers
        for the next :meth:`load`."""
        self._src.prob = None

    @property
    def prob(self) -> Problem | None:
        """The loaded solve (``None`` before :meth:`load`)."""
        return self._src.prob

    @property
    def cfg(self) -> SolverConfig:
        """The configuration of the loaded solve."""
        return self._src.cfg

    def run(self, M_edges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-row Grams ``(G7 [R, 7, 7], G5 [R, 5, 5])`` for local poses ``M_edges [E, 4, 4]`` (``T_ij``)."""
        if self.prob is None:
            raise ValueError("RowProgram.run: load() a problem first")
        re = self.lay.row_edge
        torch.index_select(M_edges[:, :3, :3].contiguous(), 0, re, out=self.sR)
        torch.index_select(M_edges[:, :3, 3:].contiguous(), 0, re, out=self.t)
        for call in self.calls:
            call()
        return self.G7, self.G5
