"""Property tests of geometry.sim3 against pypose (same [t, q_xyzw, s] layout and [tau, omega, sigma] tangent)."""

from __future__ import annotations

import math

import pypose as pp
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from geometry import sim3

D = torch.float64


def random_xi(n: int, *, gen: torch.Generator, rot: float = 1.0, trans: float = 1.0,
              scale: float = 0.5) -> torch.Tensor:
    xi = torch.empty(n, 7, dtype=D)
    xi[:, :3] = (torch.rand(n, 3, generator=gen, dtype=D) * 2 - 1) * trans
    axis = torch.randn(n, 3, generator=gen, dtype=D)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=gen, dtype=D) * rot
    xi[:, 3:6] = axis * angle
    xi[:, 6] = (torch.rand(n, generator=gen, dtype=D) * 2 - 1) * scale
    return xi


def special_xi() -> torch.Tensor:
    """Tangents hitting every branch of the closed form: tiny/zero angle, tiny/zero log-scale, near pi."""
    rows = []
    for theta in (0.0, 1e-9, 1e-7, 3e-6, 1e-4, 0.05, 1.0, 3.0):
        for sigma in (0.0, 1e-12, 1e-8, 1e-5, 0.05, -0.3, 0.7):
            rows.append([0.3, -0.2, 0.5, theta * 0.6, -theta * 0.8, 0.0, sigma])
    return torch.tensor(rows, dtype=D)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def test_identity_layout():
    T = sim3.identity(2, 3)
    assert T.shape == (2, 3, 8)
    assert torch.equal(T[0, 0], torch.tensor([0, 0, 0, 0, 0, 0, 1, 1], dtype=torch.float32))


def _matrix_exp(xi: torch.Tensor) -> torch.Tensor:
    """Reference: the 4x4 matrix exponential of the generator [[[w]x + sigma I, tau], [0, 0]]."""
    G = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    G[..., :3, :3] = sim3.skew(xi[..., 3:6]) + xi[..., 6, None, None] * torch.eye(3, dtype=xi.dtype)
    G[..., :3, 3] = xi[..., :3]
    return torch.linalg.matrix_exp(G)


def test_exp_matches_pypose(gen):
    xi = random_xi(200, gen=gen, rot=3.0, trans=2.0, scale=1.0)
    ours = sim3.exp(xi)
    ref = pp.sim3(xi).Exp().tensor()
    sign = torch.sign((ours[:, 3:7] * ref[:, 3:7]).sum(-1, keepdim=True))
    torch.testing.assert_close(ours[:, 3:7], sign * ref[:, 3:7], atol=1e-10, rtol=0)
    torch.testing.assert_close(ours[:, [0, 1, 2, 7]], ref[:, [0, 1, 2, 7]], atol=1e-9, rtol=1e-9)


def test_exp_matches_matrix_exponential_on_all_branches(gen):
    """Tiny angles / log-scales: pypose loses up to 4e-5 there (cancellation); we stay at float64 round-off."""
    xi = torch.cat([random_xi(100, gen=gen, rot=3.0, trans=2.0, scale=1.0), special_xi()])
    torch.testing.assert_close(sim3.to_matrix(sim3.exp(xi)), _matrix_exp(xi), atol=1e-11, rtol=0)


def test_exp_branches_are_continuous():
    """The closed form at a branch threshold agrees with a point just across it (no jumps between branches)."""
    base = torch.tensor([0.3, -0.2, 0.5, 0.6, -0.8, 0.0, 0.0], dtype=D)
    for theta in (sim3._THETA_EPS, 1e-3):
        for sigma in (0.0, sim3._SIGMA_EPS, 0.1, 0.3):
            a = base.clone()
            a[3:6] *= theta * (1 - 1e-9)
            a[6] = sigma * (1 - 1e-9)
            b = base.clone()
            b[3:6] *= theta * (1 + 1e-9)
            b[6] = sigma * (1 + 1e-9)
            torch.testing.assert_close(sim3.exp(a), sim3.exp(b), atol=1e-9, rtol=0)


def test_log_inverts_exp(gen):
    xi = torch.cat([random_xi(200, gen=gen, rot=3.0, trans=2.0, scale=1.0), special_xi()])
    torch.testing.assert_close(sim3.log(sim3.exp(xi)), xi, atol=1e-8, rtol=1e-8)


def test_log_matches_pypose(gen):
    xi = random_xi(100, gen=gen, rot=2.5)
    T = sim3.exp(xi)
    torch.testing.assert_close(sim3.log(T), pp.Sim3(T).Log().tensor(), atol=1e-8, rtol=1e-8)


def test_compose_inverse_act_matrix_match_pypose(gen):
    A = sim3.exp(random_xi(50, gen=gen, rot=3.0))
    B = sim3.exp(random_xi(50, gen=gen, rot=3.0))
    p = torch.randn(50, 3, generator=gen, dtype=D)
    torch.testing.assert_close(sim3.compose(A, B), (pp.Sim3(A) * pp.Sim3(B)).tensor(), atol=1e-10, rtol=0)
    torch.testing.assert_close(sim3.inverse(A), pp.Sim3(A).Inv().tensor(), atol=1e-10, rtol=0)
    torch.testing.assert_close(sim3.act(A, p), pp.Sim3(A).Act(p), atol=1e-10, rtol=0)
    torch.testing.assert_close(sim3.to_matrix(A), pp.Sim3(A).matrix(), atol=1e-10, rtol=0)


def test_act_single_pose_many_points(gen):
    T = sim3.exp(random_xi(1, gen=gen))
    p = torch.randn(1000, 3, generator=gen, dtype=D)
    M = sim3.to_matrix(T)[0]
    torch.testing.assert_close(sim3.act(T, p), p @ M[:3, :3].T + M[:3, 3], atol=1e-12, rtol=0)
    torch.testing.assert_close(sim3.act(T[0], p), sim3.act(T.expand(1000, 8), p), atol=1e-12, rtol=0)
    # A [1, 1, 8] pose against [N, 3] points broadcasts to [1, N, 3].
    assert sim3.act(T[None], p).shape == (1, 1000, 3)


def test_relative_and_frames(gen):
    T_w_i = sim3.exp(random_xi(20, gen=gen))
    T_w_j = sim3.exp(random_xi(20, gen=gen))
    T_i_j = sim3.relative(T_w_i, T_w_j)
    torch.testing.assert_close(sim3.compose(T_w_i, T_i_j), T_w_j, atol=1e-12, rtol=0)
    p = torch.randn(20, 3, generator=gen, dtype=D)
    torch.testing.assert_close(sim3.act(T_w_i, sim3.act(T_i_j, p)), sim3.act(T_w_j, p), atol=1e-12, rtol=0)


def test_from_matrix_roundtrip(gen):
    T = sim3.exp(random_xi(100, gen=gen, rot=math.pi))
    back = sim3.from_matrix(sim3.to_matrix(T))
    sign = torch.sign((back[:, 3:7] * T[:, 3:7]).sum(-1, keepdim=True))
    flip = torch.cat([torch.ones(100, 3, dtype=D), sign.expand(100, 4), torch.ones(100, 1, dtype=D)], -1)
    torch.testing.assert_close(back * flip, T, atol=1e-10, rtol=0)
    # 180-degree rotations (trace = -1) are handled.
    R = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D))
    M = torch.eye(4, dtype=D)
    M[:3, :3] = 2.0 * R
    torch.testing.assert_close(sim3.to_matrix(sim3.from_matrix(M)), M, atol=1e-12, rtol=0)


def test_from_matrix_rejects_reflection():
    M = torch.eye(4, dtype=D)
    M[0, 0] = -1
    with pytest.raises(ValueError, match="determinant"):
        sim3.from_matrix(M)


def test_retract_is_left_multiplicative(gen):
    T = sim3.exp(random_xi(10, gen=gen))
    xi = random_xi(10, gen=gen, rot=0.3, trans=0.2, scale=0.1)
    torch.testing.assert_close(sim3.retract(T, xi), sim3.compose(sim3.exp(xi), T), atol=1e-12, rtol=0)
    torch.testing.assert_close(sim3.retract(T, xi), (pp.sim3(xi).Exp() * pp.Sim3(T)).tensor(), atol=1e-9, rtol=0)


def test_adjoint_property_and_pypose(gen):
    T = sim3.exp(random_xi(30, gen=gen, rot=2.0))
    xi = random_xi(30, gen=gen, rot=0.5)
    lhs = sim3.compose(sim3.compose(T, sim3.exp(xi)), sim3.inverse(T))
    rhs = sim3.exp((sim3.adjoint(T) @ xi[..., None])[..., 0])
    torch.testing.assert_close(sim3.to_matrix(lhs), sim3.to_matrix(rhs), atol=1e-9, rtol=0)
    torch.testing.assert_close((sim3.adjoint(T) @ xi[..., None])[..., 0], pp.Sim3(T).Adj(pp.sim3(xi)).tensor(),
                               atol=1e-9, rtol=0)


def test_act_jacobian_finite_difference(gen):
    P = torch.randn(5, 3, generator=gen, dtype=D)
    J = sim3.act_jacobian(P)
    eps = 1e-6
    for k in range(7):
        d = torch.zeros(5, 7, dtype=D)
        d[:, k] = eps
        num = (sim3.act(sim3.exp(d), P) - sim3.act(sim3.exp(-d), P)) / (2 * eps)
        torch.testing.assert_close(J[..., k], num, atol=1e-8, rtol=0)


def test_adjoint_transfer_of_jacobian(gen):
    """dP/dxi_j = J_local @ Adj(T_i^-1) for P = T_i^-1 T_j X with T_j <- Exp(xi_j) T_j (mast3r_slam.md §0)."""
    T_i = sim3.exp(random_xi(1, gen=gen))[0]
    T_j = sim3.exp(random_xi(1, gen=gen))[0]
    X = torch.randn(3, generator=gen, dtype=D)
    P = sim3.act(sim3.relative(T_i, T_j), X)
    J = sim3.act_jacobian(P) @ sim3.adjoint(sim3.inverse(T_i))
    eps = 1e-6
    for k in range(7):
        d = torch.zeros(7, dtype=D)
        d[k] = eps
        fp = sim3.act(sim3.relative(T_i, sim3.retract(T_j, d)), X)
        fm = sim3.act(sim3.relative(T_i, sim3.retract(T_j, -d)), X)
        torch.testing.assert_close(J[:, k], (fp - fm) / (2 * eps), atol=1e-7, rtol=0)
        # and the i-side derivative is the negative
        gp = sim3.act(sim3.relative(sim3.retract(T_i, d), T_j), X)
        gm = sim3.act(sim3.relative(sim3.retract(T_i, -d), T_j), X)
        torch.testing.assert_close(-J[:, k], (gp - gm) / (2 * eps), atol=1e-7, rtol=0)


def test_float32_keeps_dtype_and_accuracy(gen):
    xi = random_xi(100, gen=gen, rot=3.0).to(torch.float32)
    T = sim3.exp(xi)
    assert T.dtype == torch.float32
    torch.testing.assert_close(sim3.log(T), xi, atol=2e-5, rtol=1e-4)
    tiny = torch.tensor([[0.1, 0.2, 0.3, 1e-5, 0.0, 0.0, 1e-7]], dtype=torch.float32)
    torch.testing.assert_close(sim3.exp(tiny).double(), sim3.exp(tiny.double()), atol=1e-7, rtol=0)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\[\.\.\., 8\]"):
        sim3.inverse(torch.zeros(3, 7))
    with pytest.raises(ValueError, match=r"\[\.\.\., 7\]"):
        sim3.exp(torch.zeros(8))
    with pytest.raises(ValueError, match="scale"):
        sim3.log(torch.tensor([0, 0, 0, 0, 0, 0, 1, -1.0]))


finite = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=7, max_size=7), st.lists(finite, min_size=7, max_size=7))
def test_group_axioms_hypothesis(a, b):
    A = sim3.exp(torch.tensor(a, dtype=D))
    B = sim3.exp(torch.tensor(b, dtype=D))
    AB = sim3.compose(A, B)
    # (AB)^-1 = B^-1 A^-1 and A A^-1 = I
    torch.testing.assert_close(sim3.to_matrix(sim3.inverse(AB)),
                               sim3.to_matrix(sim3.compose(sim3.inverse(B), sim3.inverse(A))), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(sim3.to_matrix(sim3.compose(A, sim3.inverse(A))), torch.eye(4, dtype=D),
                               atol=1e-9, rtol=0)
    # matrix homomorphism
    torch.testing.assert_close(sim3.to_matrix(AB), sim3.to_matrix(A) @ sim3.to_matrix(B), atol=1e-9, rtol=1e-9)


def test_single_pose_retract_fast_path_equals_tensor_path(gen):
    """``retract`` of one float64 CPU pose takes the Python-float path; it agrees with ``compose(exp(xi), T)``."""
    xs = torch.cat([special_xi(), random_xi(60, gen=gen, rot=3.0, trans=2.0, scale=1.0)])
    for T in (sim3.identity(dtype=D), sim3.exp(random_xi(1, gen=gen, rot=2.0, trans=3.0)[0])):
        for xi in xs:
            fast = sim3.retract(T, xi)
            slow = sim3.compose(sim3.exp(xi[None]), T[None])[0]  # batched input: the tensor path
            assert fast.dtype == D and fast.shape == (8,)
            torch.testing.assert_close(fast, slow, rtol=0, atol=1e-13)
    # float32 or batched inputs keep the tensor path (dtype preserved)
    T32 = sim3.identity(dtype=torch.float32)
    assert sim3.retract(T32, xs[3].float()).dtype == torch.float32


def test_ad_is_the_bracket_and_generates_the_adjoint(gen):
    """``ad``: antisymmetric (``ad(a) b = -ad(b) a``), ``Adj(exp(xi)) = matrix_exp(ad(xi))``, and pypose's Adj of
    ``exp(t·a)`` differentiated at ``t = 0`` applied to ``b`` equals ``ad(a) b``."""
    a, b = random_xi(50, gen=gen), random_xi(50, gen=gen)
    assert torch.allclose(sim3.ad(a) @ b[..., None], -(sim3.ad(b) @ a[..., None]), atol=1e-12)
    assert torch.allclose(sim3.adjoint(sim3.exp(a)), torch.linalg.matrix_exp(sim3.ad(a)), atol=1e-10)
    h = 1e-6
    num = (pp.sim3(h * a).Exp().Adj(pp.sim3(b)).tensor() - pp.sim3(-h * a).Exp().Adj(pp.sim3(b)).tensor()) / (2 * h)
    assert torch.allclose(num, (sim3.ad(a) @ b[..., None])[..., 0], atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.4, 0.4), min_size=7, max_size=7))
def test_right_jacobian_inv_is_the_derivative_of_log(v):
    """``log(exp(xi)·exp(b)) = xi + Jr^-1(xi) b`` to first order in ``b``: central differences of this module's
    exp/log (float64-exact on every branch, matched to pypose above; pypose's own small-angle branches lose 1e-5,
    which differences amplify) for residual-sized tangents."""
    xi = torch.tensor(v, dtype=D)
    J = sim3.right_jacobian_inv(xi)
    h = 1e-6
    X = sim3.exp(xi)
    num = torch.stack([(sim3.log(sim3.compose(X, sim3.exp(h * e))) - sim3.log(sim3.compose(X, sim3.exp(-h * e))))
                       / (2 * h) for e in torch.eye(7, dtype=D)], dim=1)
    assert torch.allclose(num, J, atol=1e-6), (num - J).abs().max()
