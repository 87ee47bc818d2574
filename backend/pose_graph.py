"""Sim(3) pose-graph optimisation over every keyframe: the loop pass of the windowed backend.

A windowed solve (``backend/window.py``) moves only the recent keyframes, so a loop closure to an old keyframe would
bend the trajectory at the window's edge and leave the drift in everything before it. The loop pass spreads the
correction over the whole loop at keyframe granularity: every graph edge ``(i, j)`` becomes one relative-pose
constraint ``Z_ij`` (``T_i^-1·T_j`` at the current poses for the edges already solved; for a loop edge, the relative
pose its correspondences give, :func:`measure_edge`), and the poses minimise

    sum_e  w_e · |log(Z_ij^-1 · T_i^-1 · T_j)|²

by Gauss-Newton with Marquardt's safeguard (a step that raises the cost is refused and retried damped). With left
perturbations ``T <- Exp(d)·T`` the residual's Jacobians are ``J_j = Jr^-1(r)·Adj(T_j^-1)`` and ``J_i = -J_j``
(:func:`geometry.sim3.right_jacobian_inv`), so the normal equations have the dense solver's structure and are
assembled and solved by :mod:`backend.normal_equations` (dense Cholesky for small graphs, sparse LU above). Cost per
iteration: a few batched 7x7 operations per edge and one sparse solve of ``7·N`` unknowns (milliseconds at a
thousand keyframes), against the dense solve's thousands of correspondences per edge.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from backend.normal_equations import assemble, build_pattern, solve_step
from geometry import sim3
from geometry.host import to_numpy


@dataclass(frozen=True)
class PoseGraphResult:
    """Outcome of :func:`solve_pose_graph`."""

    poses: torch.Tensor
    """``float64 [N, 8]`` optimised ``T_world_cam`` (keyframes without an edge and fixed ones unchanged)."""
    costs: list[float]
    """The cost ``0.5·sum w·|r|²`` at the start and after every accepted step (never increasing)."""
    n_iters: int
    """Steps tried (accepted or refused)."""


def edge_residuals(poses: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, Z: torch.Tensor) -> torch.Tensor:
    """``[E, 7]`` residuals ``log(Z_e^-1 · T_ii^-1 · T_jj)`` of relative-pose constraints ``Z [E, 8]`` at ``poses
    [N, 8]`` (zero where the poses agree with the constraint)."""
    return sim3.log(sim3.compose(sim3.inverse(Z), sim3.relative(poses[ii], poses[jj])))


def solve_pose_graph(*, poses: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, measurements: torch.Tensor,
                     fixed: Sequence[int], weights: torch.Tensor | None = None, max_iters: int = 20,
                     tol: float = 1e-10, lm_lambda: float = 1e-4, dense_max: int = 350) -> PoseGraphResult:
    """Optimise ``poses [N, 8]`` (``T_world_cam``, any float dtype; computed in float64) under relative-pose
    constraints ``measurements [E, 8]`` (``Z_e ≈ T_ii[e]^-1 · T_jj[e]``) with weights ``weights [E]`` (default 1).

    ``fixed``: keyframe ids held fixed (at least one touched by an edge: the gauge). Stops after ``max_iters`` tries
    or when a step's norm falls below ``tol``.
    """
    T = poses.detach().to("cpu", torch.float64).clone()
    ii, jj = ii.to("cpu", torch.long), jj.to("cpu", torch.long)
    Z = measurements.to("cpu", torch.float64)
    E = int(ii.numel())
    w = torch.ones(E, dtype=torch.float64) if weights is None else weights.to("cpu", torch.float64)
    nodes = torch.unique(torch.cat([ii, jj])).tolist() if E else []
    held = {int(v) for v in fixed}
    free = [v for v in nodes if v not in held]
    if not free or len(free) == len(nodes):
        return PoseGraphResult(poses=T, costs=[], n_iters=0)
    var_of = torch.full((T.shape[0],), -1, dtype=torch.long)
    var_of[torch.tensor(free)] = torch.arange(len(free))
    pattern = build_pattern(ii, jj, var_of, len(free))
    free_t = torch.tensor(free)

    def cost_of(P: torch.Tensor) -> tuple[float, torch.Tensor]:
        r = edge_residuals(P, ii, jj, Z)
        return 0.5 * float((w[:, None] * r * r).sum()), r

    def system_at(P: torch.Tensor, r: torch.Tensor):  # noqa: ANN202
        J = sim3.right_jacobian_inv(r)  # [E, 7, 7] local Jacobian of the residual w.r.t. the perturbation of j
        Jt = J.transpose(1, 2)
        H_loc = w[:, None, None] * (Jt @ J)
        g_loc = w[:, None] * (Jt @ r[..., None])[..., 0]
        A = sim3.adjoint(sim3.inverse(P[jj]))
        return assemble(pattern, A, H_loc, g_loc)

    cost, r = cost_of(T)
    costs = [cost]
    system = system_at(T, r)
    lam, n_iters = 0.0, 0
    for _ in range(max_iters):
        n_iters += 1
        delta = solve_step(system.damped(lam) if lam > 0 else system, dense_max=dense_max)
        if float(delta.norm()) < tol:
            break
        cand = T.clone()
        cand[free_t] = sim3.normalize(sim3.retract(T[free_t], delta.reshape(-1, 7)))
        cost_c, r_c = cost_of(cand)
        if cost_c == cost_c and cost_c <= cost:  # not NaN, not higher
            T, cost, r = cand, cost_c, r_c
            costs.append(cost)
            system = system_at(T, r)
            lam = lam * 0.1 if lam * 0.1 >= lm_lambda else 0.0
        else:
            lam = lm_lambda if lam == 0.0 else lam * 10.0
    return PoseGraphResult(poses=T, costs=costs, n_iters=n_iters)


def largest_shift(before: torch.Tensor, after: torch.Tensor) -> float:
    """Largest camera-centre displacement between two ``[N, 8]`` pose sets (world units)."""
    if before.numel() == 0:
        return 0.0
    return float(to_numpy((after[:, :3] - before[:, :3]).norm(dim=1)).max())
