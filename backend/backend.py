"""The backend component: keyframe graph, global optimisation, loop closure and relocalisation (§7-§9).

Plain step methods, no threads, so that the backend process loop (``backend/worker.py``) and the single-process
driver run the very same object:

* :meth:`Backend.add_keyframe` — edges from a new keyframe to the previous ``n_consec`` keyframes (always kept) and
  to retrieved candidates that pass the match-fraction test in both directions; correspondences are frozen;
* :meth:`Backend.optimise` — Gauss-Newton over the keyframe poses (first keyframe fixed): over every keyframe, or,
  with ``solver.window`` (the default), over the most recent ``window`` keyframes and the old keyframes a new loop
  edge joins, their neighbours outside held fixed (``backend/window.py``); with ``solver.loop_pass`` a new loop
  edge to a keyframe outside the window first runs a loop pass, a Sim(3) pose-graph solve over every keyframe
  (``backend/pose_graph.py``), so the correction reaches the whole trajectory. The new poses are written to the
  keyframe store and returned;
* :meth:`Backend.relocalise` — a lost frame is matched against retrieved keyframes (match fraction >= 0.3 in both
  directions; for every candidate when ``reloc.strict``, else for at least one); on success it becomes a keyframe at
  the pose of the best-scoring candidate that passed, joined by the passing edges, and the graph is re-optimised;
  on failure nothing changes.

Edge matching uses the predictor twice per pair (``pair(i, j)`` and ``pair(j, i)``, the symmetric decode) and the
frontend's dense matcher. The keyframe store is shared with the tracker (``frontend.keyframes.KeyframeStoreLike``);
it grows without a preallocated cap. Backend memory per keyframe: about ``8 bytes x kept correspondences x 2 x
edges-per-keyframe`` for the frozen correspondences (:mod:`backend.graph`: at most ``solver.max_pixels_per_edge``
per directed edge, 1024 on a CPU; 12 bytes above 32768 pixels per keyframe) plus ``8·D`` bytes of retrieval
descriptor; the solver keeps ~110 bytes per (capped) correspondence cached for the last solved graph.
:meth:`Backend.memory_report` states the current figures.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import torch

from backend.config import BackendConfig
from backend.errors import BackendError
from backend.graph import Correspondences, KeyframeGraph, PairMatches, accept_edges
from backend.pose_graph import largest_shift, solve_pose_graph
from backend.retrieval import RetrievalHit, RetrievalIndex
from backend.solver import SolveResult, cached_bytes, robust_cost, solve
from backend.window import WindowPlan, plan_window, select_edges
from frontend.config import MatchingConfig
from frontend.fusion import MapState
from frontend.keyframes import Frame, Keyframe, KeyframeStoreLike
from frontend.matching import match, match_quality
from frontend.predictor import Predictor, ViewLike
from geometry import sim3
from geometry.align import umeyama_sim3
from geometry.camera import Intrinsics


def _version(t: torch.Tensor) -> int | None:
    """In-place version counter of ``t``; None for inference tensors (they have none: always treated as changed)."""
    try:
        return int(t._version)
    except RuntimeError:
        return None


class _MapCache:
    """The solver's stacked keyframe maps ``[n, HW, 3]`` and average confidences ``[n, HW]``, kept between solves
    (on the solve's device: a GPU solve does not copy every keyframe to the device again).

    Only keyframes whose map changed since the last solve are copied again. The key of a keyframe's map:

    * for a store with ``map_version(i)`` (``backend.keyframes.SharedKeyframeStore``: the shared buffer's write
      counter of the keyframe's map, None while a write is in progress) the keyframe id and that version; the map is
      then read with ``map_arrays(i)`` (zero-copy views; no keyframe object, no network input is derived);
    * otherwise the very ``X`` and ``C`` tensor objects seen last time (references are held, so identities cannot be
      reused), with unchanged in-place version counters and fusion count ``N`` (inference tensors have no counter
      and are always copied).

    The buffers grow by doubling (no fixed cap).
    """

    def __init__(self) -> None:
        self.points: torch.Tensor | None = None
        self.conf: torch.Tensor | None = None
        self.seen: list[Any] = []
        self.slot_of: dict[int, int] = {}
        """:meth:`gather`'s slot of each keyframe id held, least recently asked first."""
        self.n_copied = 0
        """Keyframe maps copied so far (for tests and reports)."""

    def update(self, store: Any, n: int, *, device: torch.device, dtype: torch.dtype
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """The maps of keyframes ``0 .. n-1`` of ``store`` (``points [n, HW, 3]``, average confidences ``[n, HW]``),
        copying only those that changed."""
        versioned = hasattr(store, "map_version") and hasattr(store, "map_arrays")
        first = store.map_arrays(0)[0] if versioned else store[0].X
        hw = int(first.reshape(-1, 3).shape[0])
        if self.points is None or self.points.shape[1] != hw or self.points.device != device or \
                self.points.dtype != dtype:
            self.points, self.conf, self.seen = None, None, []
        if self.points is None or self.points.shape[0] < n:
            cap = max(n, 2 * (0 if self.points is None else self.points.shape[0]), 8)
            pts = torch.empty(cap, hw, 3, dtype=dtype, device=device)
            cf = torch.empty(cap, hw, dtype=dtype, device=device)
            if self.points is not None:
                m = len(self.seen)
                pts[:m], cf[:m] = self.points[:m], self.conf[:m]
            self.points, self.conf = pts, cf
        self.seen += [None] * (n - len(self.seen))
        for i in range(n):
            if versioned:
                self._update_versioned(store, i)
            else:
                self._update_object(store[i], i)
        return self.points[:n], self.conf[:n]

    def gather(self, store: Any, ids: list[int], *, device: torch.device, dtype: torch.dtype
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """The maps of keyframes ``ids`` only (``points [len(ids), HW, 3]``, average confidences ``[len(ids), HW]``,
        in that order), copying only those that changed; the windowed solve's maps, so that the backend holds the
        maps of the keyframes it solves for and not of the whole run. Slots of keyframes not asked for are reused,
        least recently asked first: the cache holds at most about twice the largest request."""
        versioned = hasattr(store, "map_version") and hasattr(store, "map_arrays")
        first = store.map_arrays(ids[0])[0] if versioned else store[ids[0]].X
        hw = int(first.reshape(-1, 3).shape[0])
        if self.points is None or self.points.shape[1] != hw or self.points.device != device or \
                self.points.dtype != dtype:
            self.points, self.conf, self.seen, self.slot_of = None, None, [], {}
        missing = [i for i in dict.fromkeys(ids) if i not in self.slot_of]
        cap = 0 if self.points is None else self.points.shape[0]
        free = sorted(set(range(len(self.seen))) - set(self.slot_of.values()))
        wanted = set(ids)
        for k in list(self.slot_of):  # least recently asked first
            if len(free) >= len(missing):
                break
            if k not in wanted:
                free.append(self.slot_of.pop(k))
        if len(free) < len(missing):
            new_cap = max(len(self.slot_of) + len(missing), 2 * cap, 8)
            pts = torch.empty(new_cap, hw, 3, dtype=dtype, device=device)
            cf = torch.empty(new_cap, hw, dtype=dtype, device=device)
            if self.points is not None:
                pts[:cap], cf[:cap] = self.points, self.conf
            free += list(range(max(cap, len(self.seen)), new_cap))
            self.points, self.conf = pts, cf
            self.seen += [None] * (new_cap - len(self.seen))
        for i in missing:
            slot = free.pop(0)
            self.slot_of[i] = slot
            self.seen[slot] = None
        for i in ids:
            self.slot_of[i] = self.slot_of.pop(i)  # most recently asked last
            if versioned:
                self._update_versioned(store, i, slot=self.slot_of[i])
            else:
                self._update_object(store[i], self.slot_of[i])
        sel = torch.tensor([self.slot_of[i] for i in ids], dtype=torch.long, device=device)
        return self.points.index_select(0, sel), self.conf.index_select(0, sel)

    def _update_versioned(self, store: Any, i: int, *, slot: int | None = None) -> None:
        s = i if slot is None else slot
        v = store.map_version(i)
        if v is not None and isinstance(self.seen[s], int) and self.seen[s] == v:
            return
        X, C = store.map_arrays(i)
        assert self.points is not None and self.conf is not None
        self.points[s].copy_(X.reshape(-1, 3))
        self.conf[s].copy_(C.reshape(-1))
        self.n_copied += 1
        # a write that began or ended during the copy may have torn it: copy again at the next solve
        self.seen[s] = v if v is not None and store.map_version(i) == v else None

    def _update_object(self, kf: Keyframe, i: int) -> None:
        s = self.seen[i]
        vx, vc = _version(kf.X), _version(kf.C)
        if s is not None and vx is not None and vc is not None and s[0] is kf.X and s[1] == vx and \
                s[2] is kf.C and s[3] == vc and s[4] == kf.N:
            return
        assert self.points is not None and self.conf is not None
        self.points[i].copy_(kf.X.reshape(-1, 3))
        self.conf[i].copy_(kf.average_conf().reshape(-1))
        self.seen[i] = (kf.X, vx, kf.C, vc, kf.N)
        self.n_copied += 1


class TokenSource(Protocol):
    """Local features ``[P, D]`` of a view for retrieval (e.g. the frozen encoder's patch tokens)."""

    def tokens(self, view: ViewLike) -> torch.Tensor:
        """``[P, D]`` features of ``view``."""
        ...


class PredictionTokens:
    """Retrieval features from the predictor's own-view descriptors, averaged over ``patch x patch`` cells.

    Works with any predictor (the oracle included); descriptor confidence ``Q`` weights the average. Use
    :class:`EncoderTokens` with the network to follow the issue's frozen-encoder descriptor.
    """

    def __init__(self, predictor: Predictor, *, patch: int = 16) -> None:
        self.predictor = predictor
        self.patch = int(patch)

    def tokens(self, view: ViewLike) -> torch.Tensor:
        p = self.predictor.mono(view)
        if p.D is None:
            raise BackendError("PredictionTokens: the predictor gives no descriptors; pass another token source")
        H, W = view.shape
        s = self.patch
        h, w = H // s, W // s
        if h < 1 or w < 1:
            raise BackendError(f"PredictionTokens: images {W}x{H} are smaller than one {s}x{s} cell")
        D = p.D.reshape(H, W, -1)[: h * s, : w * s].float()
        q = p.Q.reshape(H, W)[: h * s, : w * s].float().clamp_min(0)[..., None]
        num = (D * q).reshape(h, s, w, s, -1).sum((1, 3))
        den = q.reshape(h, s, w, s, 1).sum((1, 3)).clamp_min(1e-6)
        return (num / den).reshape(h * w, -1)


class EncoderTokens:
    """Retrieval features = the frozen MASt3R encoder's patch tokens (no prompt), one encoder pass per view."""

    def __init__(self, net: torch.nn.Module) -> None:
        self.net = net

    @torch.inference_mode()
    def tokens(self, view: ViewLike) -> torch.Tensor:
        img = view.img
        if img is None:
            raise BackendError("EncoderTokens: the view has no network image")
        dev = next(self.net.parameters()).device
        feats = self.net.encode(img[None].to(dev))
        return feats.tokens[0].float().cpu()


@dataclass(frozen=True)
class EdgeReport:
    """What :meth:`Backend.add_keyframe` did."""

    kf_id: int
    """The new keyframe."""
    candidates: list[int]
    """Keyframes tried (consecutive first, then retrieved)."""
    retrieved: list[RetrievalHit]
    """Retrieval hits (before the match test)."""
    added: list[int]
    """Keyframes now joined to ``kf_id`` by an edge."""
    match_fractions: dict[int, tuple[float, float]]
    """``(frac_new, frac_other)`` per candidate."""
    seconds: float
    """Wall time (matching included)."""


@dataclass(frozen=True)
class RelocOutcome:
    """What :meth:`Backend.relocalise` did."""

    success: bool
    """True when the frame was attached to the map."""
    kf_id: int = -1
    """The new keyframe made of the frame (-1 on failure)."""
    anchor: int = -1
    """The best retrieved keyframe whose pose the frame adopted first (-1 on failure)."""
    T_world_cam: torch.Tensor | None = None
    """``float64 [8]`` the frame's pose after the global solve (None on failure)."""
    candidates: list[int] = field(default_factory=list)
    """Retrieved keyframes that were tested."""
    reason: str = ""
    """Why it failed (empty on success)."""


class Backend:
    """Keyframe graph + global optimisation + loop closure + relocalisation over a shared keyframe store."""

    def __init__(self, *, predictor: Predictor, keyframes: KeyframeStoreLike, config: BackendConfig | None = None,
                 intrinsics: Intrinsics | None = None, tokens: TokenSource | None = None,
                 matching: MatchingConfig | None = None, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> None:
        self.config = config or BackendConfig()
        if self.config.solver.use_calib and intrinsics is None:
            raise BackendError("calibrated backend (solver.use_calib) needs the working-resolution intrinsics")
        self.predictor = predictor
        self.keyframes = keyframes
        self.K = intrinsics
        self.tokens = tokens or PredictionTokens(predictor)
        self.matching = matching or MatchingConfig()
        self.device = torch.device(device)
        self.dtype = dtype
        # only the correspondences the solve takes are stored (solver.max_pixels_per_edge; all without a cap)
        self.graph = KeyframeGraph(Q_conf=self.config.solver.Q_conf,
                                   keep_per_edge=self.config.solver.max_pixels_per_edge)
        self.retrieval = RetrievalIndex(config=self.config.retrieval)
        self.n_solves = 0
        self.n_relocs = 0
        self.n_reloc_failures = 0
        self.loop_edges: list[tuple[int, int]] = []
        """Edges to non-consecutive keyframes (loop closures and other retrieved links)."""
        self.seconds: dict[str, float] = {"edges": 0.0, "solve": 0.0, "reloc": 0.0}
        self.solves_by_residuals: dict[str, int] = {}
        """Global solves run, by residual kind (:attr:`residuals`)."""
        self.last_solve: SolveResult | None = None
        self._solved_corr: Correspondences | None = None  # what the last solve ran on (the solver caches on it)
        self._processed: set[int] = set()
        self._maps = _MapCache()
        self._window_maps = _MapCache()
        self._new_edges: list[tuple[int, int]] = []  # edges added since the last solve (the window takes their ends)
        self._sub: tuple[Correspondences, tuple[int, ...], Correspondences] | None = None  # last window's corr
        self.window_stats: dict[str, float] = {"windowed_solves": 0, "solve_max_s": 0.0, "max_optimised": 0,
                                               "max_in_solve": 0, "loop_passes": 0, "loop_s": 0.0,
                                               "loop_max_s": 0.0, "loop_max_shift": 0.0, "loop_skipped": 0}
        """What the windowed solves and loop passes did (``summary()["window"]``)."""

    @property
    def residuals(self) -> str:
        """The residuals the global solve (and so relocalisation) uses: ``pixel+log-depth`` (calibrated,
        ``solver.use_calib`` with intrinsics) or ``ray+distance`` (uncalibrated)."""
        return "pixel+log-depth" if self.config.solver.use_calib and self.K is not None else "ray+distance"

    # ------------------------------------------------------------------ edges
    def match_pairs(self, ii: list[int], jj: list[int], *, views: dict[int, ViewLike] | None = None) -> PairMatches:
        """Bidirectional dense matches for keyframe pairs ``(ii[b], jj[b])`` (two predictions per pair).

        ``views`` may supply views not (yet) in the store, by id.
        """
        if len(ii) != len(jj) or not ii:
            raise BackendError("match_pairs: need equally long, non-empty ii and jj")

        def view(k: int) -> ViewLike:
            if views is not None and k in views:
                return views[k]
            return self.keyframes[k]

        X11, X21, D11, D21, Q11, Q21 = [], [], [], [], [], []
        for i, j in zip(ii, jj, strict=True):
            vi, vj = view(i), view(j)
            if vi.shape != vj.shape:
                raise BackendError(f"match_pairs: keyframes {i} and {j} have different sizes {vi.shape}, {vj.shape}")
            for a, b in ((vi, vj), (vj, vi)):
                p1, p2 = self.predictor.pair(a, b)
                X11.append(p1.X)
                X21.append(p2.X)
                D11.append(p1.D)
                D21.append(p2.D)
                Q11.append(p1.Q)
                Q21.append(p2.Q)
        H, W = view(ii[0]).shape
        B2 = len(X11)
        X11_t = torch.stack(X11).reshape(B2, H, W, 3).float()
        X21_t = torch.stack(X21).reshape(B2, H, W, 3).float()
        has_d = all(d is not None for d in D11 + D21)
        D11_t = torch.stack(D11).reshape(B2, H, W, -1) if has_d else None
        D21_t = torch.stack(D21).reshape(B2, H, W, -1) if has_d else None
        m = match(X11_t, X21_t, D11_t, D21_t, config=self.matching)
        Q = match_quality(torch.stack(Q11).float(), torch.stack(Q21).float(), m.idx)
        # Rows 0, 2, 4, ... are (i, j): for each j pixel its i pixel; rows 1, 3, ... are (j, i).
        return PairMatches(idx_i2j=m.idx[0::2], valid_j=m.valid[0::2], Q_j=Q[0::2],
                           idx_j2i=m.idx[1::2], valid_i=m.valid[1::2], Q_i=Q[1::2])

    def add_keyframe(self, kf_id: int, *, reloc_candidates: list[int] | None = None) -> EdgeReport:
        """Join keyframe ``kf_id`` (already in the store) to the graph and insert it into retrieval.

        ``reloc_candidates``: the keyframe is a relocalised frame (made a keyframe by the tracker after
        :meth:`verify_reloc`); it is joined to these keyframes only, with the relocalisation match test and no
        consecutive edge.
        """
        t0 = time.perf_counter()
        n = len(self.keyframes)
        if not 0 <= kf_id < n:
            raise BackendError(f"add_keyframe: keyframe {kf_id} is not in the store (it holds {n})")
        if kf_id in self._processed:
            raise BackendError(f"add_keyframe: keyframe {kf_id} was already added")
        gcfg, rcfg = self.config.graph, self.config.retrieval
        min_frac, n_consec = gcfg.min_match_frac, gcfg.n_consec
        consec = [kf_id - d for d in range(1, gcfg.n_consec + 1) if kf_id - d >= 0 and (kf_id - d) in
                  self._processed]
        tok = self.tokens.tokens(self.keyframes[kf_id])
        hits: list[RetrievalHit] = []
        if reloc_candidates is not None:
            consec, n_consec, min_frac = [], 0, self.config.reloc.min_match_frac
            hits = [RetrievalHit(c, float("nan")) for c in reloc_candidates if c in self._processed and c != kf_id]
        elif len(self.retrieval):
            recent = {kf_id - d for d in range(0, rcfg.exclude_recent + 1)}
            hits = self.retrieval.query(tok, exclude=recent | set(consec))
        cands = consec + [h.kf_id for h in hits if h.kf_id not in consec and h.kf_id != kf_id]
        added: list[int] = []
        fracs: dict[int, tuple[float, float]] = {}
        if cands:
            ii = cands
            jj = [kf_id] * len(cands)
            pm = self.match_pairs(ii, jj)
            fi, fj = pm.match_fractions(Q_conf=gcfg.Q_conf)
            ok = accept_edges(ii=torch.tensor(ii, device=self.device), jj=torch.tensor(jj, device=self.device),
                              matches=pm, min_match_frac=min_frac, Q_conf=gcfg.Q_conf, n_consec=n_consec)
            for b, c in enumerate(cands):
                fracs[c] = (float(fj[b]), float(fi[b]))
            if bool(ok.any()):
                keep = [b for b in range(len(cands)) if bool(ok[b])]
                self.graph.add(ii=[ii[b] for b in keep], jj=[kf_id] * len(keep), matches=pm.select(ok))
                added = [cands[b] for b in keep]
                self.loop_edges += [(c, kf_id) for c in added if c not in consec]
                self._new_edges += [(c, kf_id) for c in added]
        self.retrieval.add(kf_id, tok)
        self._processed.add(kf_id)
        dt = time.perf_counter() - t0
        self.seconds["edges"] += dt
        return EdgeReport(kf_id=kf_id, candidates=cands, retrieved=hits, added=added, match_fractions=fracs,
                          seconds=dt)

    # ------------------------------------------------------------------ optimisation
    def optimise(self) -> SolveResult | None:
        """Gauss-Newton over the keyframes in the graph (all of them, or the window: see the module docstring);
        writes the poses to the store.

        Returns None when there is nothing to optimise (fewer than two keyframes joined by edges). The result's
        ``poses`` are every keyframe's; ``fixed`` and ``optimised`` are keyframe ids.
        """
        if len(self.graph) == 0:
            return None
        t0 = time.perf_counter()
        n = len(self.keyframes)
        poses64 = self.keyframes.poses().to(torch.float64)
        scfg = self.config.solver
        corr = self.graph.correspondences(max_per_edge=scfg.max_pixels_per_edge)
        plan = plan_window(corr=corr, window=scfg.window, new_edges=self._new_edges, n_fixed=scfg.n_fixed)
        self._new_edges = []
        if plan is None:
            shared = self._shared_maps(n)
            if shared is not None:
                points, conf = shared
            else:
                points, conf = self._maps.update(self.keyframes, n, device=self.device, dtype=self.dtype)
            res = solve(poses=poses64.to(self.device, self.dtype), points=points, conf=conf, corr=corr, config=scfg,
                        intrinsics=self.K)
            self._solved_corr = corr
            if res.optimised:
                self._write_poses(res.optimised, res.poses[res.optimised])
            self.window_stats["max_in_solve"] = max(self.window_stats["max_in_solve"], len(res.fixed) +
                                                    len(res.optimised))
        else:
            if plan.loop_edges and scfg.loop_pass:
                poses64 = self._loop_pass(plan, corr, poses64)
            res = self._solve_window(plan, corr, poses64)
        self.window_stats["max_optimised"] = max(self.window_stats["max_optimised"], len(res.optimised))
        self.n_solves += 1
        self.solves_by_residuals[self.residuals] = self.solves_by_residuals.get(self.residuals, 0) + 1
        self.last_solve = res
        dt = time.perf_counter() - t0
        self.seconds["solve"] += dt
        self.window_stats["solve_max_s"] = max(self.window_stats["solve_max_s"], dt)
        return res

    def _write_poses(self, ids: list[int], poses: torch.Tensor) -> None:
        new = poses.to("cpu", torch.float64)
        if not bool(torch.isfinite(new).all()):
            raise BackendError("optimise: the solve produced non-finite poses (degenerate pointmaps?)")
        self.keyframes.set_poses(ids, new)

    def _maps_of(self, ids: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Copies of the maps of keyframes ``ids`` (``points [len(ids), HW, 3]``, average confidences
        ``[len(ids), HW]``): from the store's zero-copy view when it has one, else through the window's map cache,
        which holds only the keyframes recent solves asked for."""
        shared = self._shared_maps(len(self.keyframes))
        if shared is not None:
            sel = torch.tensor(ids, dtype=torch.long)
            return shared[0].index_select(0, sel), shared[1].index_select(0, sel)
        return self._window_maps.gather(self.keyframes, ids, device=self.device, dtype=self.dtype)

    def _sub_problem(self, corr: Correspondences, edges: torch.Tensor, ids: list[int]
                     ) -> tuple[Correspondences, torch.Tensor, torch.Tensor]:
        """The correspondences of ``edges`` renumbered to positions in ``ids``, and those keyframes' maps (copies of
        ``len(ids)`` maps only). The correspondences are reused while the graph and the selection are unchanged
        (the solver caches its row layout on them)."""
        key = (*ids, -1, *edges.tolist())
        if self._sub is not None and self._sub[0] is corr and self._sub[1] == key:
            sub = self._sub[2]
        else:
            sub = select_edges(corr, edges, ids=ids)
            self._sub = (corr, key, sub)
        pts, cf = self._maps_of(ids)
        return sub, pts, cf

    def _solve_window(self, plan: WindowPlan, corr: Correspondences, poses64: torch.Tensor) -> SolveResult:
        """The dense solve of the window ``plan`` (its outside neighbours fixed), written to the store."""
        scfg = self.config.solver
        sub, pts, cf = self._sub_problem(corr, plan.edges, plan.ids)
        ids_t = torch.tensor(plan.ids, dtype=torch.long)
        r = solve(poses=poses64[ids_t].to(self.device, self.dtype), points=pts, conf=cf, corr=sub, config=scfg,
                  intrinsics=self.K, fixed=plan.local(plan.fixed))
        self._solved_corr = sub
        optimised = [plan.ids[p] for p in r.optimised]
        full = poses64.clone()
        if optimised:
            full[torch.tensor(optimised)] = r.poses[r.optimised].to("cpu", torch.float64)
            self._write_poses(optimised, full[torch.tensor(optimised)])
        self.window_stats["windowed_solves"] += 1
        self.window_stats["max_in_solve"] = max(self.window_stats["max_in_solve"], len(plan.ids))
        return SolveResult(poses=full.to(self.device, self.dtype), n_iters=r.n_iters, costs=r.costs,
                           step_norms=r.step_norms, fixed=[plan.ids[p] for p in r.fixed], optimised=optimised)

    def _measure_edge(self, corr: Correspondences, i: int, j: int, poses64: torch.Tensor) -> torch.Tensor | None:
        """``float64 [8]`` relative pose ``T_i_j`` that the correspondences of edge ``(i, j)`` alone give: the
        two-keyframe dense solve (``i`` fixed), started from the better (by the robust cost) of the current relative
        pose and the quality-weighted Umeyama alignment of the matched points; None if it is not finite."""
        scfg = self.config.solver
        n_und = corr.n_edges // 2
        hit = torch.nonzero(((corr.ii[:n_und] == i) & (corr.jj[:n_und] == j)) |
                            ((corr.ii[:n_und] == j) & (corr.jj[:n_und] == i))).reshape(-1)
        if hit.numel() == 0:
            return None
        ids = sorted((i, j))
        sub, pts, cf = self._sub_problem(corr, torch.cat([hit, hit + n_und]), ids)
        a, b = ids.index(i), ids.index(j)
        cfg = replace(scfg, max_iters=scfg.loop_max_iters)
        start = poses64[torch.tensor(ids)].clone()
        # Umeyama: X_i[m] ~ T_i_j · X_j[k] over the directed edge that predicts j into i
        e = 0 if int(sub.jj[0]) == b else 1
        s0, s1 = int(sub.offsets[e]), int(sub.offsets[e + 1])
        hw = pts.shape[1]
        flat = pts.reshape(-1, 3).double()
        Xj = flat[b * hw + sub.k[s0:s1].long()]
        Xi = flat[a * hw + sub.m[s0:s1].long()]
        cands = [start]
        if s1 - s0 >= 3:
            try:
                T_ij = umeyama_sim3(Xj.cpu(), Xi.cpu(), weights=sub.q[s0:s1].double().cpu())
                alt = start.clone()
                alt[b] = sim3.compose(start[a], T_ij)
                cands.append(alt)
            except ValueError:  # degenerate point set: the current relative pose only
                pass
        costs = [robust_cost(poses=c.to(self.device, self.dtype), points=pts, conf=cf, corr=sub, config=cfg,
                             intrinsics=self.K) for c in cands]
        init = cands[min(range(len(cands)), key=lambda c: costs[c])]
        r = solve(poses=init.to(self.device, self.dtype), points=pts, conf=cf, corr=sub, config=cfg,
                  intrinsics=self.K, fixed=[a])
        T = r.poses.to("cpu", torch.float64)
        Z = sim3.normalize(sim3.relative(T[a], T[b]))
        return Z if bool(torch.isfinite(Z).all()) else None

    def _loop_pass(self, plan: WindowPlan, corr: Correspondences, poses64: torch.Tensor) -> torch.Tensor:
        """Correct every keyframe with a Sim(3) pose-graph solve (``backend/pose_graph.py``): the loop edges of
        ``plan`` measured by :meth:`_measure_edge`, every other edge at its current relative pose. Writes and returns
        the new poses (``float64 [N, 8]``)."""
        t0 = time.perf_counter()
        scfg = self.config.solver
        n_und = corr.n_edges // 2
        ii, jj = corr.ii[:n_und].clone(), corr.jj[:n_und].clone()
        Z = sim3.relative(poses64[ii], poses64[jj])
        measured = 0
        for i, j in plan.loop_edges:
            z = self._measure_edge(corr, i, j, poses64)
            if z is None:
                continue
            e = torch.nonzero(((ii == i) & (jj == j)) | ((ii == j) & (jj == i))).reshape(-1)
            for k in e.tolist():  # the graph's orientation of the edge may be (j, i)
                Z[k] = z if int(ii[k]) == i else sim3.inverse(z)
            measured += 1
        if measured == 0:
            self.window_stats["loop_skipped"] += 1
            return poses64
        gauge = torch.unique(torch.cat([ii, jj]))[: scfg.n_fixed].tolist()
        pg = solve_pose_graph(poses=poses64, ii=ii, jj=jj, measurements=Z, fixed=gauge,
                              max_iters=scfg.loop_max_iters, dense_max=scfg.dense_solve_max)
        moved = sorted(set(torch.cat([ii, jj]).tolist()) - set(gauge))
        out = poses64.clone()
        if moved:
            m = torch.tensor(moved)
            out[m] = pg.poses[m]
            self._write_poses(moved, out[m])
        dt = time.perf_counter() - t0
        st = self.window_stats
        st["loop_passes"] += 1
        st["loop_s"] += dt
        st["loop_max_s"] = max(st["loop_max_s"], dt)
        st["loop_max_shift"] = max(st["loop_max_shift"], largest_shift(poses64, out))
        return out

    def _shared_maps(self, n: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The store's maps as they are (zero-copy, e.g. ``backend.keyframes.SharedKeyframeStore.maps``) when the
        solve runs on the CPU in float32, so the backend holds no copy of them; None otherwise (then the
        incremental device copy of :class:`_MapCache`)."""
        maps = getattr(self.keyframes, "maps", None)
        if maps is None or self.device.type != "cpu" or self.dtype != torch.float32:
            return None
        got = maps(n)
        if got is None or got[0].dtype != torch.float32 or got[1].dtype != torch.float32:
            return None
        return got

    def step_keyframe(self, kf_id: int) -> tuple[EdgeReport, SolveResult | None]:
        """``add_keyframe`` then ``optimise`` (what the backend does for every new keyframe)."""
        rep = self.add_keyframe(kf_id)
        return rep, self.optimise()

    # ------------------------------------------------------------------ relocalisation
    def relocalise(self, frame: Frame, state: MapState) -> RelocOutcome:
        """Try to attach a lost ``frame`` (with its mono map ``state``) to the map (see the module docstring)."""
        t0 = time.perf_counter()
        try:
            return self._relocalise(frame, state)
        finally:
            self.seconds["reloc"] += time.perf_counter() - t0

    def verify_reloc(self, frame: Frame, state: MapState) -> tuple[RelocOutcome, Keyframe | None, PairMatches | None,
                                                                   torch.Tensor | None]:
        """Retrieval + match-fraction test for a lost frame, changing nothing.

        Returns the outcome (on success ``anchor`` = the best-scoring passing candidate, ``T_world_cam`` = its
        pose, ``candidates`` = the passing candidates), the frame as a keyframe, the matches and the pass mask.
        """
        rcfg = self.config.reloc
        if len(self.retrieval) == 0:
            return RelocOutcome(False, reason="no keyframes to relocalise against"), None, None, None
        hits = self.retrieval.query(self.tokens.tokens(frame))
        if not hits:
            none = RelocOutcome(False, reason="retrieval found no candidate above the score threshold")
            return none, None, None, None
        cands = [h.kf_id for h in hits]
        new_id = len(self.keyframes)
        kf = Keyframe.from_frame(frame, T_WC=self.keyframes[cands[0]].T_WC, state=state)
        pm = self.match_pairs([new_id] * len(cands), cands, views={new_id: kf})
        fi, fj = pm.match_fractions(Q_conf=self.config.graph.Q_conf)
        ok = torch.minimum(fi, fj) >= rcfg.min_match_frac
        if (rcfg.strict and not bool(ok.all())) or not bool(ok.any()):
            worst = float(torch.minimum(fi, fj).min())
            return (RelocOutcome(False, candidates=cands,
                                 reason=f"match fraction {worst:.2f} below {rcfg.min_match_frac} for a candidate"),
                    None, None, None)
        anchor = cands[int(torch.nonzero(ok)[0])]  # hits are sorted by score
        kf.T_WC = self.keyframes[anchor].T_WC.clone()
        passed = [c for b, c in enumerate(cands) if bool(ok[b])]
        return RelocOutcome(True, anchor=anchor, T_world_cam=kf.T_WC.clone(), candidates=passed), kf, pm, ok

    def _relocalise(self, frame: Frame, state: MapState) -> RelocOutcome:
        out, kf, pm, ok = self.verify_reloc(frame, state)
        if not out.success:
            self.n_reloc_failures += 1
            return out
        assert kf is not None and pm is not None and ok is not None
        new_id = len(self.keyframes)
        idx = self.keyframes.append(kf)
        if idx != new_id:
            raise BackendError(f"relocalise: the store appended at {idx}, expected {new_id}")
        self.graph.add(ii=[new_id] * len(out.candidates), jj=out.candidates, matches=pm.select(ok))
        self._new_edges += [(c, new_id) for c in out.candidates]
        self.retrieval.add(new_id, self.tokens.tokens(kf))
        self._processed.add(new_id)
        self.optimise()
        self.n_relocs += 1
        return RelocOutcome(True, kf_id=new_id, anchor=out.anchor, T_world_cam=self.keyframes[new_id].T_WC.clone(),
                            candidates=out.candidates)

    # ------------------------------------------------------------------ reporting
    def memory_report(self) -> dict[str, float]:
        """Backend-owned memory: graph correspondences and retrieval, in total and per keyframe, and what the solver
        keeps cached for the last solved graph (row layout and gathered data, about 110 bytes per correspondence;
        bytes)."""
        n = max(len(self._processed), 1)
        g, r = self.graph.memory_bytes(), self.retrieval.memory_bytes()
        corr = self._solved_corr
        return {"graph_bytes": g, "retrieval_bytes": r, "keyframes": len(self._processed),
                "edges": len(self.graph), "bytes_per_keyframe": (g + r) / n,
                "solver_cache_bytes": cached_bytes(corr) if corr is not None else 0}

    def summary(self) -> dict[str, object]:
        """Counts and seconds for ``summary.json``."""
        return {"keyframes": len(self._processed), "edges": len(self.graph), "loop_edges": len(self.loop_edges),
                "solves": self.n_solves, "residuals": self.residuals,
                "solves_by_residuals": dict(self.solves_by_residuals), "relocalisations": self.n_relocs,
                "reloc_failures": self.n_reloc_failures,
                "seconds": {k: round(v, 4) for k, v in self.seconds.items()}, "window": self.window_report(),
                **self.memory_report()}

    def window_report(self) -> dict[str, object]:
        """What the solves did (``summary.json`` ``backend.window``): the window size (None: every keyframe),
        solves (windowed ones among them), mean and largest solve time, the most keyframes optimised and in one
        solve (optimised + fixed), and the loop passes: count, mean/largest/total time, the largest keyframe
        displacement one caused, and those skipped (no loop edge could be measured)."""
        st = self.window_stats
        n, loops = max(self.n_solves, 1), max(int(st["loop_passes"]), 1)
        return {"size": self.config.solver.window, "loop_pass": self.config.solver.loop_pass,
                "solves": self.n_solves, "windowed_solves": int(st["windowed_solves"]),
                "solve_ms_mean": round(1e3 * self.seconds["solve"] / n, 2),
                "solve_ms_max": round(1e3 * st["solve_max_s"], 2),
                "max_keyframes_optimised": int(st["max_optimised"]), "max_keyframes_in_solve": int(st["max_in_solve"]),
                "loop_passes": int(st["loop_passes"]), "loop_ms_mean": round(1e3 * st["loop_s"] / loops, 2),
                "loop_ms_max": round(1e3 * st["loop_max_s"], 2), "loop_seconds": round(st["loop_s"], 4),
                "loop_max_shift": round(st["loop_max_shift"], 6), "loop_skipped": int(st["loop_skipped"])}
