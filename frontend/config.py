"""Typed configs of the SLAM frontend, with MASt3R-SLAM's defaults (mast3r_slam.md Appendix A, config/base.yaml),
and of the run's frame source (``SourceConfig``, read by ingestion)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

from frontend.errors import FrontendConfigError
from ipc.config import ConfigError

RefinePrecision = Literal["full", "float16", "bfloat16"]
FilteringMode = Literal["weighted_pointmap", "weighted_spherical", "first", "recent", "best_score", "indep_conf"]
DEFAULT_RADIUS = 3
"""MASt3R-SLAM's refinement half-width (``matching.radius`` when neither the run nor the network sets one)."""
DEFAULT_DILATION_MAX = 5
"""MASt3R-SLAM's first refinement dilation."""
FILTERING_MODES: tuple[str, ...] = ("weighted_pointmap", "weighted_spherical", "first", "recent", "best_score",
                                    "indep_conf")


@dataclass
class MatchingConfig:
    """Dense projective matching and descriptor refinement (mast3r_slam.md §5)."""

    max_iter: int = 10
    """Levenberg-Marquardt iterations of the projective matcher (always all of them: no early exit)."""
    lambda_init: float = 1e-8
    """Initial absolute LM damping added to the 2x2 normal equations."""
    convergence_thresh: float = 1e-6
    """Squared ray error below which a pixel's match counts as converged."""
    dist_thresh: float = 0.1
    """Occlusion / consistency test: max 3-D distance between the matched points (pointmap units, ~metres)."""
    radius: int | None = None
    """Descriptor refinement half-width in dilation steps (candidates per level = (2·radius+1)^2); 0 disables it.
    None = the value the network was trained for (``refine_radius`` in its JSON), else MASt3R-SLAM's 3."""
    dilation_max: int | None = None
    """Refinement runs the dilation levels dilation_max, ..., 1. None = the network's ``refine_dilation_max``,
    else MASt3R-SLAM's 5."""
    refine_chunk: int = 32768
    """Pixels per refinement chunk (bounds memory: chunk x (candidates + descriptor) floats on the default path,
    chunk x candidates x descriptor floats with refine_compile)."""
    refine_compile: str | None = "auto"
    """torch.compile backend that fuses each refinement level into one gather-dot-argmax loop (2.7x faster than the
    eager kernel on this project's CPU, bench/frontend.py): "auto" (default) = "inductor" on the CPU when a C++
    compiler is on PATH (compiled before the first frame, cached on disk by torch; ONLINE3R_KERNELS=eager turns it
    off), else the eager kernel; "inductor" or another backend name to insist; None = the eager kernel. Matches can
    differ from the eager ones where two candidate scores tie up to float round-off (0.02% of the bench pair's pixels
    at 512x384)."""
    refine_precision: RefinePrecision = "full"
    """Storage precision of the descriptors in the refinement: "full" (their own), "float16" (as MASt3R-SLAM's CUDA
    kernel) or "bfloat16"; products and sums stay float32. Changes which candidate wins near-ties."""
    match_compile: str | None = "auto"
    """torch.compile backend that fuses each LM iteration of the projective matcher into one loop over the pixels
    (1.2-2.8x faster than eager for the whole matching stage here); "auto" / backend name / None as for
    refine_compile. Results agree with the eager kernel to float round-off."""

    def __post_init__(self) -> None:
        if self.max_iter < 1:
            raise FrontendConfigError(f"matching.max_iter must be >= 1, got {self.max_iter}")
        if (self.radius is not None and self.radius < 0) or (self.dilation_max is not None and self.dilation_max < 1):
            raise FrontendConfigError("matching.radius must be >= 0 and matching.dilation_max >= 1")
        if self.refine_chunk < 1:
            raise FrontendConfigError(f"matching.refine_chunk must be >= 1, got {self.refine_chunk}")
        if self.dist_thresh <= 0:
            raise FrontendConfigError(f"matching.dist_thresh must be > 0, got {self.dist_thresh}")
        if self.refine_precision not in ("full", "float16", "bfloat16"):
            raise FrontendConfigError(f"matching.refine_precision must be 'full', 'float16' or 'bfloat16', "
                                      f"got {self.refine_precision!r}")

    def resolved(self, network: Any = None) -> MatchingConfig:
        """This config with ``radius`` / ``dilation_max`` filled in where they are None: from ``network`` (a
        ``model.MASt3RConfig``: its ``refine_radius`` / ``refine_dilation_max``, the refinement it was trained
        for), else MASt3R-SLAM's 3 and 5 (the official checkpoint stores none)."""
        radius, dilation = self.radius, self.dilation_max
        if radius is None:
            radius = getattr(network, "refine_radius", None) or DEFAULT_RADIUS
        if dilation is None:
            dilation = getattr(network, "refine_dilation_max", None) or DEFAULT_DILATION_MAX
        if (radius, dilation) == (self.radius, self.dilation_max):
            return self
        return replace(self, radius=int(radius), dilation_max=int(dilation))


@dataclass
class TrackingConfig:
    """Frame-to-keyframe Sim(3) tracking, fusion and keyframe selection (mast3r_slam.md §3, §6)."""

    min_match_frac: float = 0.05
    """Tracking fails (asks for relocalisation) when fewer than this fraction of keyframe pixels are usable."""
    max_iters: int = 50
    """Maximum Gauss-Newton iterations."""
    C_conf: float = 0.0
    """Gate on the averaged point confidence C/N (C >= 1, so the default 0 is inert)."""
    Q_conf: float = 1.5
    """Gate on the match quality Q = sqrt(Q_frame[m]·Q_kf[n])."""
    rel_error: float = 1e-3
    """Stop when the relative cost change between successive linearisation points is below this."""
    delta_norm: float = 1e-3
    """Stop when the norm of the Gauss-Newton step is below this."""
    huber: float = 1.345
    """Huber threshold on whitened residuals (IRLS weights)."""
    match_frac_thresh: float = 0.333
    """A new keyframe is made when min(valid∧Q match fraction, unique matched-pixel fraction) drops below this."""
    sigma_ray: float = 0.003
    """Ray residual standard deviation (unit-ray units), uncalibrated mode."""
    sigma_dist: float = 10.0
    """Distance residual standard deviation (pointmap units), uncalibrated mode."""
    sigma_pixel: float = 1.0
    """Pixel residual standard deviation (pixels), calibrated mode."""
    sigma_depth: float = 10.0
    """Log-depth residual standard deviation, calibrated mode."""
    pixel_border: float = -10.0
    """Calibrated mode: projections up to -pixel_border pixels outside the image still count."""
    depth_eps: float = 1e-6
    """Points with depth at or below this are invalid in calibrated mode."""
    filtering_mode: FilteringMode = "weighted_pointmap"
    """How new pointmaps are fused into a keyframe's canonical map (see frontend.fusion)."""
    filtering_score: Literal["median", "mean"] = "median"
    """Score of a pointmap's confidence for filtering_mode='best_score'."""
    subsample: int = 1
    """Gauss-Newton uses the keyframe pixels on every subsample-th row and column only (subsample² times fewer
    residuals, a numerics-changing speed option); 1 = all pixels (MASt3R-SLAM). The match-fraction failure test
    and the keyframe rule still see every pixel."""

    def __post_init__(self) -> None:
        if self.filtering_mode not in FILTERING_MODES:
            raise FrontendConfigError(f"tracking.filtering_mode must be one of {', '.join(FILTERING_MODES)}, "
                                      f"got {self.filtering_mode!r}")
        if self.filtering_score not in ("median", "mean"):
            raise FrontendConfigError(f"tracking.filtering_score must be 'median' or 'mean', "
                                      f"got {self.filtering_score!r}")
        if self.max_iters < 1:
            raise FrontendConfigError(f"tracking.max_iters must be >= 1, got {self.max_iters}")
        if self.subsample < 1:
            raise FrontendConfigError(f"tracking.subsample must be >= 1, got {self.subsample}")
        for name in ("sigma_ray", "sigma_dist", "sigma_pixel", "sigma_depth", "huber"):
            if getattr(self, name) <= 0:
                raise FrontendConfigError(f"tracking.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.min_match_frac <= 1.0 or not 0.0 <= self.match_frac_thresh <= 1.0:
            raise FrontendConfigError("tracking.min_match_frac and tracking.match_frac_thresh must lie in [0, 1]")


@dataclass
class FrontendConfig:
    """Everything the per-frame tracker needs."""

    use_calib: bool = False
    """Calibrated mode: pixel + log-depth residuals and ray-constrained pointmaps (needs intrinsics). In a run config
    it follows the run's ``calibrated`` (``--calibrated``) and cannot be set on its own."""
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    """Dense matching parameters."""
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Tracking, fusion and keyframe-selection parameters."""


DATASET_FORMATS = ("auto", "tum", "7scenes", "nrgbd", "euroc", "folder")


@dataclass
class SourceConfig:
    """Where frames come from (exactly one of video, dataset, camera, demo); read by ingestion."""

    video: str | None = None
    """Video file to run on (replay mode)."""
    dataset: str | None = None
    """Dataset sequence folder (TUM RGB-D, 7-Scenes, NRGBD, EuRoC, or a folder of images)."""
    dataset_format: Literal["auto", "tum", "7scenes", "nrgbd", "euroc", "folder"] = "auto"
    """Format of ``dataset``: auto, tum, 7scenes, nrgbd, euroc, folder."""
    camera: int | None = None
    """Live camera device index (live mode: frames are dropped when the tracker lags)."""
    demo: bool = False
    """Run on the bundled demo sequence (``app.demo``)."""
    calib: str | None = None
    """Calibration YAML (fx, fy, cx, cy[, distortion]) overriding the source's intrinsics."""
    max_frames: int | None = None
    """Stop after this many frames (after striding)."""
    stride: int = 1
    """Use every N-th frame of the source."""
    realtime: bool = False
    """Pace a video or dataset at its frame rate and drop frames when the tracker lags (live mode without a camera)."""
    fps: float = 30.0
    """Frame rate for ``realtime`` pacing when the source does not state one."""

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"source.stride must be >= 1 (--stride), got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"source.max_frames must be >= 1 (--max-frames), got {self.max_frames}")
        if not self.fps > 0:
            raise ConfigError(f"source.fps must be > 0, got {self.fps}")
        if self.dataset_format not in DATASET_FORMATS:
            raise ConfigError(f"source.dataset_format must be one of {', '.join(DATASET_FORMATS)}, "
                              f"got {self.dataset_format!r}")

    def kind(self) -> str:
        """Which input is selected: ``video``, ``dataset``, ``camera`` or ``demo``."""
        chosen = [k for k, v in (("video", self.video), ("dataset", self.dataset), ("camera", self.camera),
                                 ("demo", self.demo or None)) if v is not None]
        if len(chosen) != 1:
            got = ", ".join(chosen) if chosen else "none"
            raise ConfigError(f"give exactly one input: --video FILE, --dataset DIR, --camera INDEX or --demo "
                              f"(got {got})")
        return chosen[0]

    @property
    def live(self) -> bool:
        """True for a camera or ``realtime`` pacing (frames may be dropped)."""
        return self.camera is not None or self.realtime
