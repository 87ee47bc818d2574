"""PNG plots of a trajectory evaluation: top view of the aligned estimate against ground truth, error over time.

Plotting is kept apart from the metrics; matplotlib runs with the non-interactive Agg backend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluation.trajectory import TrajectoryMetrics


def top_view_axes(xyz: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest spread of ``xyz [N, 3]`` (the "floor plane" for a top view)."""
    spread = np.ptp(np.asarray(xyz), axis=0)
    a, b = sorted(np.argsort(spread)[-2:])
    return int(a), int(b)


def plot_trajectory(result: TrajectoryMetrics, out_dir: str | Path, *, title: str = "") -> list[Path]:
    """Write ``trajectory_top.png`` and ``ate_over_time.png`` into ``out_dir`` (created); returns the paths."""
    import matplotlib  # lazy: matplotlib is heavy and only --plot needs it

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt  # lazy: after matplotlib.use, as matplotlib requires

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    a, b = top_view_axes(result.gt_xyz)
    names = "xyz"
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(result.gt_xyz[:, a], result.gt_xyz[:, b], "k-", lw=1.5, label="ground truth")
    ax.plot(result.est_xyz[:, a], result.est_xyz[:, b], "-", color="tab:blue", lw=1.2,
            label=f"estimate ({result.align}-aligned)")
    ax.plot(result.gt_xyz[0, a], result.gt_xyz[0, b], "go", label="start")
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best")
    ax.set_title(title or f"ATE RMSE {result.ate_rmse:.4f} m (scale {result.scale:.3f})")
    p1 = out / "trajectory_top.png"
    fig.tight_layout()
    fig.savefig(p1, dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    t = result.timestamps - result.timestamps[0]
    ax.plot(t, result.errors, "-", color="tab:red", lw=1.0)
    ax.axhline(result.ate_rmse, color="k", ls="--", lw=0.8, label=f"RMSE {result.ate_rmse:.4f} m")
    ax.set_xlabel("time since first matched pose [file units]")
    ax.set_ylabel("translation error [m]")
    ax.legend(loc="best")
    p2 = out / "ate_over_time.png"
    fig.tight_layout()
    fig.savefig(p2, dpi=100)
    plt.close(fig)
    return [p1, p2]
