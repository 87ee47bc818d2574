"""Backend configuration (defaults follow MASt3R-SLAM's ``local_opt``, ``retrieval`` and ``reloc`` sections)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from backend.errors import BackendError


@dataclass(frozen=True)
class SolverConfig:
    """Global Gauss-Newton over keyframe Sim(3) poses."""

    use_calib: bool = False
    """Pixel + log-depth residuals with known intrinsics (True) or ray + distance residuals (False). In a run config
    it follows the run's ``calibrated`` (``--calibrated``) and cannot be set on its own."""
    max_iters: int = 10
    """Maximum iterations per optimisation (each one linearises the problem once)."""
    step_control: Literal["levenberg-marquardt", "gauss-newton"] = "levenberg-marquardt"
    """``gauss-newton``: take every step (MASt3R-SLAM). ``levenberg-marquardt``: the same Gauss-Newton step while it
    lowers the robust cost; a step that raises it is refused and retried with Marquardt damping ``H + lm_lambda ·
    diag(H)`` (x10 per refusal, /10 per accepted step), so the poses never end a solve worse (by the cost) than
    they started it. With wrong loop edges plain Gauss-Newton was measured to diverge (the demo network: keyframe
    positions at 4e5 m, ATE 15 % of the path; see docs/MODEL_CARD.md)."""
    lm_lambda: float = 1e-4
    """Initial Marquardt damping of ``levenberg-marquardt``, relative to the diagonal of ``H``."""
    delta_norm: float = 1e-8
    """Stop when the norm of the full step (all poses) falls below this."""
    Q_conf: float = 1.5
    """A correspondence is used only if its match quality Q exceeds this."""
    C_conf: float = 0.0
    """Both points of a correspondence need an average confidence above this (0 is inert since C >= 1)."""
    sigma_ray: float = 0.003
    """Standard deviation of the ray-direction residual (unit-vector components)."""
    sigma_dist: float = 10.0
    """Standard deviation of the ray-distance residual (pointmap units)."""
    sigma_pixel: float = 1.0
    """Standard deviation of the reprojection residual, pixels (calibrated mode)."""
    sigma_depth: float = 10.0
    """Standard deviation of the log-depth residual (calibrated mode)."""
    pixel_border: float = -10.0
    """Calibrated mode: projections may fall up to ``-pixel_border`` pixels outside the image."""
    depth_eps: float = 1e-6
    """Calibrated mode: minimum depth of a valid point."""
    huber: float = 1.345
    """Huber threshold on the whitened residual."""
    n_fixed: int = 1
    """Number of keyframes (smallest ids) held fixed; 1 removes the 7 Sim(3) gauge freedoms."""
    max_pixels_per_edge: int | None = None
    """Use at most this many valid correspondences per directed edge (evenly strided); None uses all."""
    segment_pixels: int = 1024
    """Each directed edge's correspondences are cut into rows of at most this many (padded); rows are the unit of
    batching, so long and short edges batch alike."""
    chunk_pixels: int = 8192
    """Correspondences (rows x segment) processed at once when building the normal equations on a CPU; small enough
    that the working buffers stay in the CPU's L2 cache, large enough to amortise per-operation overhead."""
    cuda_chunk_pixels: int = 1 << 18
    """``chunk_pixels`` of a solve on a GPU (:meth:`chunk_pixels_for`): every chunk costs about 35 kernel launches per
    iteration whatever its size, so a GPU takes many correspondences per chunk (262144: about 50 MB of working
    buffers)."""
    cache_bytes: int = 1 << 30
    """Keep the gathered pointmap data of a solve in memory (at most 60 bytes per float32 correspondence slot) up
    to this size; larger problems regather it every iteration. The data, the row layout and their gather indices
    (~110 bytes per slot in all) stay cached with the correspondences until the graph changes."""
    dense_solve_max: int = 350
    """Solve the normal equations densely (torch Cholesky) up to this many unknowns (50 keyframes), above with
    SciPy's sparse LU in symmetric mode (measured on one core: equal at ~50 keyframes, 6x faster at 100)."""
    window: int | None = 20
    """Keyframes each backend solve optimises (``backend/window.py``): the ``window`` most recent keyframes of the
    graph (by id), plus the old keyframes a new loop edge joins; keyframes outside it that share an edge with it
    enter with their poses fixed (their correspondences are used, their poses not changed), so a solve costs the
    same at keyframe 100 as at keyframe 10 000. None: every keyframe in every solve (MASt3R-SLAM's global
    optimisation; its time grows with the map). A graph of at most ``window`` keyframes is solved whole, exactly as
    with None."""
    loop_pass: bool = False
    """When a new edge joins a keyframe outside the window (a loop closure), first correct every keyframe with a
    Sim(3) pose-graph pass (``backend/pose_graph.py``: one relative pose per graph edge, the loop edge's measured
    from its correspondences, every edge weighted alike), then run the windowed solve; False leaves the keyframes
    outside the window where they are (only the window moves). Has no effect with ``window`` None. Off by default:
    on a 1200-frame oracle loop (docs/long_runs.md) the passes raised the ATE from 0.0103 to 0.0224 m (a
    low-overlap retrieval edge weighs as much as a well-matched one); it helps where tracking drifted
    (tests/backend/test_window.py)."""
    loop_max_iters: int = 20
    """Maximum Gauss-Newton iterations of a loop pass's pose-graph solve (and of the two-keyframe solve that
    measures the loop edge's relative pose)."""

    def __post_init__(self) -> None:
        _positive(self, "max_iters", "sigma_ray", "sigma_dist", "sigma_pixel", "sigma_depth", "huber",
                  "segment_pixels", "chunk_pixels", "cuda_chunk_pixels", "lm_lambda")
        if self.step_control not in ("levenberg-marquardt", "gauss-newton"):
            raise BackendError(f"solver.step_control must be 'levenberg-marquardt' or 'gauss-newton', got "
                               f"{self.step_control!r}")
        if self.n_fixed < 1:
            raise BackendError(f"solver.n_fixed must be >= 1 (it fixes the gauge), got {self.n_fixed}")
        if self.max_pixels_per_edge is not None and self.max_pixels_per_edge < 1:
            raise BackendError(f"solver.max_pixels_per_edge must be >= 1 or None (all), got {self.max_pixels_per_edge}")
        if self.window is not None and self.window < 2:
            raise BackendError(f"solver.window must be >= 2 keyframes or None (all), got {self.window}")
        if self.loop_max_iters < 1:
            raise BackendError(f"solver.loop_max_iters must be >= 1, got {self.loop_max_iters}")


    def chunk_pixels_for(self, device: object) -> int:
        """Correspondences per chunk for a solve on ``device`` (a ``torch.device`` or its name): ``cuda_chunk_pixels``
        on a CUDA device, else ``chunk_pixels`` (the CPU's)."""
        return self.cuda_chunk_pixels if str(device).split(":")[0] == "cuda" else self.chunk_pixels


@dataclass(frozen=True)
class GraphConfig:
    """Edge creation for a new keyframe."""

    n_consec: int = 1
    """Edges to this many previous keyframes are always added (they skip the match-fraction test)."""
    min_match_frac: float = 0.1
    """An edge needs at least this fraction of valid (match and Q) pixels in both directions."""
    Q_conf: float = 1.5
    """Match-quality gate used for the match fraction."""

    def __post_init__(self) -> None:
        if self.n_consec < 0 or not 0.0 <= self.min_match_frac <= 1.0:
            raise BackendError(f"graph.n_consec must be >= 0 and graph.min_match_frac in [0, 1], got "
                             f"{self.n_consec}, {self.min_match_frac}")


@dataclass(frozen=True)
class RetrievalConfig:
    """Loop-closure retrieval from pooled, whitened encoder tokens."""

    k: int = 3
    """Number of candidates returned by a query."""
    min_score: float = 0.1
    """Candidates need a cosine similarity above this (the match-fraction test decides; this only saves work)."""
    shrinkage: float = 0.1
    """Whitening regulariser: covariance + shrinkage * mean eigenvalue * I."""
    exclude_recent: int = 0
    """Keyframes this close (in id) to the query are not returned (0 keeps all, as MASt3R-SLAM)."""

    def __post_init__(self) -> None:
        if self.k < 1 or self.shrinkage < 0 or self.exclude_recent < 0:
            raise BackendError(f"retrieval.k must be >= 1, shrinkage and exclude_recent >= 0, got {self.k}, "
                             f"{self.shrinkage}, {self.exclude_recent}")


@dataclass(frozen=True)
class RelocConfig:
    """Relocalisation after a tracking failure."""

    min_match_frac: float = 0.3
    """Candidate edges need this match fraction in both directions."""
    strict: bool = False
    """Every candidate must pass (True, MASt3R-SLAM's default) or at least one (False, its ETH3D setting); the
    frame then adopts the pose of the best-scoring candidate that passed."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_match_frac <= 1.0:
            raise BackendError(f"reloc.min_match_frac must lie in [0, 1], got {self.min_match_frac}")


@dataclass(frozen=True)
class BackendConfig:
    """Everything the backend component needs."""

    solver: SolverConfig = field(default_factory=SolverConfig)
    """Global optimisation."""
    graph: GraphConfig = field(default_factory=GraphConfig)
    """Edge creation."""
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    """Loop-closure retrieval."""
    reloc: RelocConfig = field(default_factory=RelocConfig)
    """Relocalisation."""
    max_batch: int = 1
    """Read by the backend worker: when keyframes queued while it worked (it is behind the tracker), join up to this
    many of them to the graph before one global solve (1: a solve after every keyframe, as MASt3R-SLAM). A larger
    value lets a backend that falls behind (every frame a keyframe, a slow CPU) catch up, and shortens the drain at
    the end of a run, at the cost of fewer intermediate solves."""
    cpu_max_pixels_per_edge: int | None = 1024
    """Read by the backend worker (``backend/worker.py``), not by ``Backend``: on a CPU device, when
    ``solver.max_pixels_per_edge`` is None, the solve uses at most this many correspondences per directed edge
    (None: all, as on a GPU). Chosen with ``bench/backend.py`` (100 keyframes, 128x96, 1 % pointmap noise): 1024 is
    as accurate as 2048 (pose error to the truth 1.7e-3 vs 2.0e-3) at half the cost; 512 is clearly worse."""

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise BackendError(f"max_batch must be >= 1, got {self.max_batch}")
        if self.cpu_max_pixels_per_edge is not None and self.cpu_max_pixels_per_edge < 1:
            raise BackendError(f"cpu_max_pixels_per_edge must be >= 1 or None (all), got "
                               f"{self.cpu_max_pixels_per_edge}")

    def for_device(self, device: str) -> BackendConfig:
        """This config with the CPU correspondence cap applied when ``device`` is not a GPU."""
        if str(device).startswith("cuda") or self.solver.max_pixels_per_edge is not None:
            return self
        return replace(self, solver=replace(self.solver, max_pixels_per_edge=self.cpu_max_pixels_per_edge))


def _positive(obj: object, *names: str) -> None:
    for n in names:
        if not getattr(obj, n) > 0:
            raise BackendError(f"{n} must be > 0, got {getattr(obj, n)}")
