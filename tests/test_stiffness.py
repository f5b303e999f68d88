"""Stiffness estimation: recovery on simulated spring-damper data, torch vs cvxpy, PSD, gradcheck."""

import numpy as np
import pytest
import torch

import torchprim as tp
from torchprim.stiffness import (
    _solve_torch,
    attractor,
    blend_stiffness,
    estimate_stiffness,
    project_psd,
    stiffness_statistics,
)

D64 = torch.float64


def spring_data(K_true, gen, n=400, noise=0.5, damping=30.0):
    """x'' = K^P (y - x) - K^V x' + f, sampled along an attractor path y(t) with noise."""
    d = K_true.shape[-1]
    t = torch.linspace(0, 4, n, dtype=D64)
    y = torch.stack([torch.sin(t), torch.cos(2 * t), 0.3 * t], -1)[:, :d]
    x = y + 0.05 * torch.randn(n, d, generator=gen, dtype=D64)
    xd = 0.2 * torch.randn(n, d, generator=gen, dtype=D64)
    f = torch.randn(n, d, generator=gen, dtype=D64)
    Kv = damping * torch.eye(d, dtype=D64)
    xdd = (y - x) @ K_true.T - xd @ Kv.T + f + noise * torch.randn(n, d, generator=gen, dtype=D64)
    return x, xd, xdd, f, y, Kv


def test_attractor_inverts_the_interaction_model(gen):
    K = torch.tensor([[400.0, 50, 0], [50, 100, 0], [0, 0, 10]], dtype=D64)
    x, xd, xdd, f, y, Kv = spring_data(K, gen, noise=0.0)
    torch.testing.assert_close(attractor(x, xd, xdd, f, K, Kv), y)
    with pytest.raises(ValueError, match="positive definite"):
        attractor(x, xd, xdd, f, -K, Kv)
    with pytest.raises(ValueError, match="symmetric"):
        attractor(x, xd, xdd, f, K + torch.triu(torch.ones(3, 3, dtype=D64), 1), Kv)
    with pytest.raises(ValueError, match="shape of x"):
        attractor(x, xd[:1], xdd, f, K, Kv)
    bad = xd.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        attractor(x, bad, xdd, f, K, Kv)


@pytest.mark.parametrize("solver", ["cvxpy", "torch"])
def test_both_solvers_recover_a_known_stiffness(gen, solver):
    K = torch.tensor([[400.0, 50, 0], [50, 100, 0], [0, 0, 10]], dtype=D64)
    x, xd, xdd, f, y, Kv = spring_data(K, gen)
    est = estimate_stiffness(x, xd, xdd, f, y[None], torch.ones(1, x.shape[0], dtype=D64), Kv, solver=solver)
    assert est.shape == (1, 3, 3)
    torch.testing.assert_close(est[0], K, atol=3.0, rtol=0.02)
    assert float(torch.linalg.eigvalsh(est).min()) >= 0


def two_components(gen):
    """Two time segments with different stiffness; responsibilities split them smoothly."""
    K1 = torch.tensor([[500.0, 0, 0], [0, 500, 0], [0, 0, 500]], dtype=D64)
    K2 = torch.tensor([[20.0, 5, 0], [5, 10, 0], [0, 0, 5]], dtype=D64)
    x1, xd1, xdd1, f1, y1, Kv = spring_data(K1, gen, n=300)
    x2, xd2, xdd2, f2, y2, _ = spring_data(K2, gen, n=300)
    cat = lambda a, b: torch.cat([a, b])
    x, xd, xdd, f, y = cat(x1, x2), cat(xd1, xd2), cat(xdd1, xdd2), cat(f1, f2), cat(y1, y2)
    g = torch.cat([torch.ones(300), torch.zeros(300)]).to(D64)
    resp = torch.stack([g, 1 - g]) * 0.98 + 0.01
    return x, xd, xdd, f, y.expand(2, -1, -1), resp, Kv, (K1, K2)


def test_torch_solver_matches_cvxpy_including_active_constraints(gen):
    x, xd, xdd, f, att, resp, Kv, (K1, K2) = two_components(gen)
    a = estimate_stiffness(x, xd, xdd, f, att, resp, Kv, solver="cvxpy")
    b = estimate_stiffness(x, xd, xdd, f, att, resp, Kv, solver="torch")
    torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-6 * float(a.abs().max()))
    # an indefinite least-squares optimum: the PSD constraint is active
    K_ind = torch.tensor([[100.0, 0, 0], [0, 50, 0], [0, 0, -40]], dtype=D64)
    e = torch.randn(200, 3, generator=gen, dtype=D64)
    x0 = torch.zeros(200, 3, dtype=D64)
    c = e @ K_ind.T + 0.1 * torch.randn(200, 3, generator=gen, dtype=D64)
    kw = dict(xd=x0, xdd=c, f_ext=x0, attractors=e[None], responsibilities=torch.ones(1, 200, dtype=D64),
              damping=torch.zeros(3, 3, dtype=D64))
    ref = estimate_stiffness(x0, solver="cvxpy", **kw)
    got = estimate_stiffness(x0, solver="torch", **kw)
    # several components with binding constraints at once (batched barrier method)
    kw3 = dict(kw, attractors=torch.stack([e, 2 * e, e]), responsibilities=torch.rand(3, 200, generator=gen, dtype=D64))
    ref3 = estimate_stiffness(x0, solver="cvxpy", **kw3)
    got3 = estimate_stiffness(x0, solver="torch", **kw3)
    torch.testing.assert_close(got3, ref3, rtol=1e-5, atol=1e-5 * float(ref3.abs().max()))
    assert float(torch.linalg.eigvalsh(ref).min()) < 1e-4  # the constraint binds
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5 * float(ref.abs().max()))
    assert float(torch.linalg.eigvalsh(got).min()) >= -1e-12
    M, Q, _ = stiffness_statistics(x0, **kw)
    assert int(_solve_torch(M, Q, 0.0, 1e-9, 30)[1].max()) > 0  # the barrier method was needed
    with pytest.warns(RuntimeWarning, match="did not reach"):
        estimate_stiffness(x0, solver="torch", max_iter=2, **kw)


def test_sufficient_statistics_equal_the_papers_stacked_norm(gen):
    """cvxpy on the raw eq. 10-12 residual norm gives the same K as the statistics formulation."""
    import cvxpy as cp

    x, xd, xdd, f, att, resp, Kv, _ = two_components(gen)
    ours = estimate_stiffness(x, xd, xdd, f, att, resp, Kv, solver="cvxpy")
    for i in range(2):
        e = (att[i] - x).numpy()
        c = (xdd + xd @ Kv.T - f).numpy()
        g = resp[i].numpy()[:, None]
        K = cp.Variable((3, 3), PSD=True)
        cp.Problem(cp.Minimize(cp.norm(cp.multiply(g, e @ K.T - c), "fro"))).solve(solver="CLARABEL")
        np.testing.assert_allclose(ours[i].numpy(), K.value, rtol=1e-5, atol=1e-6 * float(np.abs(K.value).max()))


def raw_norm_cvxpy(e, c, g, ridge=0.0):
    """The paper's eq. 10-12 objective on the raw samples (oracle)."""
    import cvxpy as cp

    K = cp.Variable((e.shape[1],) * 2, PSD=True)
    obj = cp.sum_squares(cp.multiply(g[:, None], e @ K.T - c))
    if ridge:
        obj = obj + ridge * cp.sum_squares(K)
    cp.Problem(cp.Minimize(obj)).solve(solver="CLARABEL")
    return K.value


def test_weakly_excited_directions_and_ridge_match_the_raw_objective(gen):
    """Ill-conditioned M (motion mostly along one axis) with a binding constraint; and a ridge."""
    e = torch.randn(300, 3, generator=gen, dtype=D64) * torch.tensor([1.0, 1e-3, 1e-4], dtype=D64)
    c = e @ torch.diag(torch.tensor([2000.0, 100.0, -50.0], dtype=D64)).T + 0.1 * torch.randn(300, 3, generator=gen, dtype=D64)
    z = torch.zeros(300, 3, dtype=D64)
    g = torch.ones(1, 300, dtype=D64)
    kw = dict(xd=z, xdd=c, f_ext=z, attractors=e[None], responsibilities=g, damping=torch.zeros(3, 3, dtype=D64))

    def residual(K):
        return float(((e @ K.T - c) ** 2).sum())

    ref = raw_norm_cvxpy(e.numpy(), c.numpy(), g[0].numpy())
    for solver in ("cvxpy", "torch"):
        K = estimate_stiffness(z, solver=solver, **kw)[0]
        assert residual(K) == pytest.approx(residual(torch.as_tensor(ref)), rel=1e-6)
        assert float(torch.linalg.eigvalsh(K).min()) >= -1e-9


def test_ridge_is_the_same_in_both_solvers_and_the_raw_objective(gen):
    K_true = torch.tensor([[400.0, 50, 0], [50, 100, 0], [0, 0, 10]], dtype=D64)
    x, xd, xdd, f, y, Kv = spring_data(K_true, gen)
    g = torch.ones(1, x.shape[0], dtype=D64)
    M, *_ = stiffness_statistics(x, xd, xdd, f, y[None], g, Kv)
    lam = 0.05
    e = (y - x).numpy()
    c = (xdd + xd @ Kv.T - f).numpy()
    ref = raw_norm_cvxpy(e, c, g[0].numpy(), ridge=lam * float(torch.trace(M[0])) / 3)
    plain = estimate_stiffness(x, xd, xdd, f, y[None], g, Kv, solver="cvxpy")[0]
    assert float(torch.trace(plain)) > 1.05 * float(np.trace(ref))  # the ridge shrinks K noticeably
    for solver in ("cvxpy", "torch"):
        K = estimate_stiffness(x, xd, xdd, f, y[None], g, Kv, solver=solver, ridge=lam)[0]
        np.testing.assert_allclose(K.numpy(), ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())


def test_gradients_are_finite_with_repeated_eigenvalues(gen):
    """Motion along one axis only: M has a double zero eigenvalue; the PSD projection clamps two."""
    e = torch.zeros(50, 3, dtype=D64)
    e[:, 0] = torch.randn(50, generator=gen, dtype=D64)
    att = e[None].clone().requires_grad_(True)
    resp = torch.ones(1, 50, dtype=D64, requires_grad=True)
    z = torch.zeros(50, 3, dtype=D64)
    c = (e @ torch.diag(torch.tensor([-30.0, 0.0, 0.0], dtype=D64)).T).requires_grad_(True)  # indefinite target
    K = estimate_stiffness(z, z, c, z, att, resp, torch.zeros(3, 3, dtype=D64), solver="torch")
    K.sum().backward()
    for t in (att, resp, c):
        assert torch.isfinite(t.grad).all()
    S = torch.diag(torch.tensor([2.0, -1.0, -1.0], dtype=D64)).requires_grad_(True)
    assert torch.autograd.gradcheck(project_psd, (S + 0.3 * torch.ones(3, 3, dtype=D64),))


def test_blend_and_projection(gen):
    Ks = torch.stack([torch.eye(2, dtype=D64) * 10, torch.eye(2, dtype=D64)])
    h = torch.tensor([[0.25, 0.75], [1.0, 0.0]], dtype=D64)
    torch.testing.assert_close(blend_stiffness(h, Ks), torch.stack([torch.eye(2) * 3.25, torch.eye(2) * 10]).to(D64))
    S = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=D64)  # eigenvalues 3, -1
    P = project_psd(S)
    torch.testing.assert_close(P, torch.full((2, 2), 1.5, dtype=D64))


def test_gradcheck_torch_solver(gen):
    e = torch.randn(8, 2, generator=gen, dtype=D64)
    K_in = torch.tensor([[5.0, 1.0], [1.0, 2.0]], dtype=D64)
    c_free = (e @ K_in.T + 0.1 * torch.randn(8, 2, generator=gen, dtype=D64)).requires_grad_(True)
    K_act = torch.tensor([[5.0, 0.0], [0.0, -1.0]], dtype=D64)  # one clamped eigenvalue
    c_act = (e @ K_act.T + 0.1 * torch.randn(8, 2, generator=gen, dtype=D64)).requires_grad_(True)
    z = torch.zeros(8, 2, dtype=D64)

    def solve(c):
        return estimate_stiffness(z, z, c, z, e[None], torch.ones(1, 8, dtype=D64), torch.zeros(2, 2, dtype=D64),
                                  solver="torch", tol=1e-12)

    assert torch.autograd.gradcheck(solve, (c_free,))
    assert torch.autograd.gradcheck(solve, (c_act,), atol=1e-5, rtol=1e-4)


def test_bad_inputs(gen):
    x, xd, xdd, f, att, resp, Kv, _ = two_components(gen)
    with pytest.raises(ValueError, match="solver"):
        estimate_stiffness(x, xd, xdd, f, att, resp, Kv, solver="mosek")
    with pytest.raises(ValueError, match=r"attractors must be \(K, 600, 3\)"):
        estimate_stiffness(x, xd, xdd, f, att[:, :10], resp, Kv)
    with pytest.raises(ValueError, match=r"responsibilities must be \(2, 600\)"):
        estimate_stiffness(x, xd, xdd, f, att, resp[:1], Kv)
    with pytest.raises(ValueError, match=">= 0"):
        estimate_stiffness(x, xd, xdd, f, att, -resp, Kv)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        estimate_stiffness(bad, xd, xdd, f, att, resp, Kv)
    with pytest.raises(ValueError, match=r"damping must be \(3, 3\)"):
        estimate_stiffness(x, xd, xdd, f, att, resp, torch.eye(2))
    with pytest.raises(ValueError, match=r"xd must be"):
        estimate_stiffness(x, xd[:5], xdd, f, att, resp, Kv)
    with pytest.raises(ValueError, match="tol"):
        estimate_stiffness(x, xd, xdd, f, att, resp, Kv, tol=float("nan"))


@pytest.mark.parametrize("scale", [1e-30, 1.0, 1e30])
def test_both_solvers_agree_at_any_scale(gen, scale):
    """Reproducer: cvxpy on data in units of 1e-30 returned 1.056 I for [[40, 5], [5, 20]] (the SDP's
    absolute tolerances decided it); the statistics are normalised by exact powers of two now."""
    K_true = torch.tensor([[40.0, 5.0], [5.0, 20.0]], dtype=D64)
    x, xd, xdd, f, y, Kv = spring_data(K_true, gen, noise=0.0)
    g = torch.ones(1, x.shape[0], dtype=D64)
    args = [t * scale for t in (x, xd, xdd, f)] + [(y * scale)[None], g, Kv]
    for solver in ("cvxpy", "torch"):
        torch.testing.assert_close(estimate_stiffness(*args, solver=solver)[0], K_true, rtol=1e-9, atol=0)
    # a binding constraint (the conic solver really runs): the same answer at every scale
    K_ind = torch.tensor([[100.0, 10.0], [10.0, -40.0]], dtype=D64)
    gen2 = torch.Generator().manual_seed(5)
    e = torch.randn(200, 2, generator=gen2, dtype=D64)
    c = e @ K_ind.T + 0.1 * torch.randn(200, 2, generator=gen2, dtype=D64)
    z = torch.zeros(200, 2, dtype=D64)
    kw = dict(attractors=e[None] * scale, responsibilities=torch.ones(1, 200, dtype=D64), damping=torch.zeros(2, 2, dtype=D64))
    base = estimate_stiffness(z, z, c, z, e[None], kw["responsibilities"], kw["damping"], solver="torch")
    for solver in ("cvxpy", "torch"):
        K = estimate_stiffness(z, z, c * scale, z, solver=solver, **kw)
        torch.testing.assert_close(K, base, rtol=1e-5, atol=1e-5 * float(base.abs().max()))
        assert float(torch.linalg.eigvalsh(K).min()) >= -1e-9 * float(base.abs().max())


def test_float32_and_extreme_responsibilities(gen):
    K_true = torch.tensor([[40.0, 5.0], [5.0, 20.0]], dtype=D64)
    x, xd, xdd, f, y, Kv = spring_data(K_true, gen, noise=0.0)
    g = torch.ones(1, x.shape[0], dtype=D64)
    # float32 data near 1e30: M = sum e e^T (~1e60) overflowed float32 before the normalisation
    a32 = [(t * 1e30).float() for t in (x, xd, xdd, f)] + [(y * 1e30).float()[None], g.float(), Kv.float()]
    for solver in ("cvxpy", "torch"):
        torch.testing.assert_close(estimate_stiffness(*a32, solver=solver)[0].double(), K_true, rtol=1e-4, atol=0)
    # responsibilities of 1e-200: their squares underflowed to 0 and K came back 0
    torch.testing.assert_close(estimate_stiffness(x, xd, xdd, f, y[None], g * 1e-200, Kv, solver="torch")[0], K_true,
                               rtol=1e-9, atol=0)


def test_rank_deficient_binding_problem_is_a_value_error_not_linalg():
    """Motion along one constant offset only (M of rank 1) where the constraint binds: the barrier
    method's Newton system can be singular in float64 (a raw _LinAlgError before); now a result or a
    ValueError that names the remedy, and with a ridge both solvers agree."""
    raised = 0
    for seed in range(4):
        x = torch.randn(20, 2, generator=torch.Generator().manual_seed(seed), dtype=D64)
        args = (x, x, x, x, (x + 0.1)[None], torch.ones(1, 20, dtype=D64), torch.eye(2, dtype=D64))
        try:
            K = estimate_stiffness(*args, solver="torch")
            assert bool(torch.isfinite(K).all())
        except ValueError as e:
            assert "ridge" in str(e)
            raised += 1
        a = estimate_stiffness(*args, solver="torch", ridge=1e-3)
        b = estimate_stiffness(*args, solver="cvxpy", ridge=1e-3)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))
    assert raised > 0  # (seed 0 is such a case)


def test_project_psd_gradient_is_scale_free():
    """The repeated-eigenvalue test of the backward was absolute (clamp_min(1.0)): for a 1e-30-scaled
    matrix every pair of eigenvalues counted as repeated and the gradient was wrong."""
    S = torch.tensor([[2.0, 0.3], [0.3, -1.0]], dtype=D64)
    G1 = torch.tensor([[1.0, 2.0], [0.5, -1.0]], dtype=D64)
    ref = S.clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad((project_psd(ref) * G1).sum(), ref)
    tiny = (S * 1e-30).requires_grad_(True)
    (g_tiny,) = torch.autograd.grad((project_psd(tiny) * G1).sum(), tiny)
    torch.testing.assert_close(g_tiny, g_ref)  # P is 1-homogeneous: its derivative does not depend on the scale


_G = torch.Generator().manual_seed(7)
X = torch.randn(20, 2, generator=_G, dtype=D64)
ATT = (X + 0.1 * torch.randn(20, 2, generator=_G, dtype=D64))[None]
G1 = torch.ones(1, 20, dtype=D64)
KV = torch.eye(2, dtype=D64)
BAD_STIFFNESS = [
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver=["torch"]), ValueError, "solver"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver="torch", ridge="a"), TypeError, "ridge"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver="torch", ridge=None), TypeError, "ridge"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver="torch", ridge=-1.0), ValueError, "ridge"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver="torch", tol="a"), TypeError, "tol"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver="torch", max_iter=True), TypeError, "max_iter"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, G1, KV, solver="torch", max_iter=0), ValueError, "max_iter"),
    (lambda: estimate_stiffness("a", X, X, X, ATT, G1, KV), TypeError, "x must be"),
    (lambda: estimate_stiffness(X.to(torch.complex128), X, X, X, ATT, G1, KV), TypeError, "complex"),
    (lambda: estimate_stiffness(X.half(), X, X, X, ATT, G1, KV), TypeError, "float16"),
    (lambda: estimate_stiffness(torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0, 2),
                                torch.zeros(1, 0, 2), torch.ones(1, 0), KV.float()), ValueError, "at least one sample"),
    (lambda: estimate_stiffness(X, X, X, X, ATT[:0], G1[:0], KV), ValueError, "K >= 1"),
    (lambda: estimate_stiffness(X, X, X, X, ATT.to(torch.complex128), G1, KV), TypeError, "complex"),
    (lambda: estimate_stiffness(X, X, X, X, ATT, "a", KV), TypeError, "responsibilities"),
    (lambda: estimate_stiffness(X / X.abs().max() * 1.5e308, X, X, X, -(X / X.abs().max() * 1.5e308)[None], G1, KV),
     ValueError, "overflows"),  # mu - x beyond float64
    (lambda: stiffness_statistics("a", X, X, X, ATT, G1, KV), TypeError, "x must be"),
    (lambda: attractor("a", X, X, X, torch.eye(2, dtype=D64), KV), TypeError, "x must be"),
    (lambda: attractor(torch.tensor(1.0), 1.0, 1.0, 1.0, torch.eye(1), torch.eye(1)), ValueError, "D >= 1"),
    (lambda: attractor(X, X, X, X, torch.ones(2, dtype=D64), KV), ValueError, "stiffness and damping"),
    (lambda: attractor(X, X, X, X, torch.eye(2, dtype=torch.complex128), KV), TypeError, "complex"),
    (lambda: attractor(X, X, X, X, torch.eye(2, dtype=D64).expand(3, 2, 2), KV), ValueError, "broadcast"),
    (lambda: attractor(X, X, X, X, "a", KV), TypeError, "stiffness"),
    (lambda: attractor(X, X, X, X, torch.eye(2, dtype=D64) * 1e-310, KV), ValueError, "overflows"),
    (lambda: blend_stiffness("a", torch.ones(2, 2, 2)), TypeError, "h must be"),
    (lambda: blend_stiffness(torch.tensor([float("nan"), 1.0]), torch.ones(2, 2, 2)), ValueError, "h contains"),
    (lambda: blend_stiffness(torch.tensor([-1.0, 0.0]), torch.eye(2).expand(2, 2, 2)), ValueError, ">= 0"),
    (lambda: blend_stiffness(torch.ones(2, dtype=torch.complex64), torch.ones(2, 2, 2)), TypeError, "complex"),
    (lambda: blend_stiffness(torch.ones(2), torch.full((2, 2, 2), float("nan"))), ValueError, "stiffness contains"),
    (lambda: blend_stiffness(torch.ones(3, 2), torch.ones(4, 2, 2, 2)), ValueError, "broadcast"),
    (lambda: blend_stiffness(torch.ones(3), torch.ones(2, 2, 2)), ValueError, "K = 2"),
    (lambda: blend_stiffness(torch.ones(2), torch.ones(2, 2)), ValueError, r"\(K, D, D\)"),
    (lambda: project_psd("a"), TypeError, "S must be"),
    (lambda: project_psd(torch.full((2, 2), float("nan"))), ValueError, "S contains"),
    (lambda: project_psd(torch.ones(2, 3)), ValueError, "square"),
    (lambda: project_psd(torch.eye(2, dtype=torch.complex64)), TypeError, "complex"),
]


@pytest.mark.parametrize("call,exc,word", BAD_STIFFNESS)
def test_bad_inputs_raise_named_errors(call, exc, word):
    with pytest.raises(exc, match=word):
        call()


# ----------------------------------------------------------------------------------------------
# Validation off: torch.func over the torch solver and the projection
# ----------------------------------------------------------------------------------------------


def binding_problem(gen, n=120):
    """Two components whose unconstrained minimiser is indefinite (the barrier method runs) over the
    same positions, and a third dataset-sized copy for vmap over datasets."""
    K_act = torch.tensor([[50.0, 0.0, 0.0], [0.0, -10.0, 0.0], [0.0, 0.0, 5.0]], dtype=D64)
    K_ok = torch.tensor([[40.0, 5.0, 0.0], [5.0, 10.0, 0.0], [0.0, 0.0, 3.0]], dtype=D64)
    x, xd, xdd, f, y1, Kv = spring_data(K_act, gen, n=n)
    y2 = spring_data(K_ok, gen, n=n)[4] + 0.05 * torch.randn(n, 3, generator=gen, dtype=D64)
    resp = torch.rand(2, n, generator=gen, dtype=D64) + 0.05
    return x, xd, xdd, f, torch.stack([y1, y2]), resp, Kv


def test_vmap_torch_solver_over_components_and_datasets(gen, one_thread):
    x, xd, xdd, f, att, resp, Kv = binding_problem(gen)
    validated = estimate_stiffness(x, xd, xdd, f, att, resp, Kv, solver="torch")
    with tp.validate_args(False):
        batched = estimate_stiffness(x, xd, xdd, f, att, resp, Kv, solver="torch")
        per_component = torch.func.vmap(
            lambda a, g: estimate_stiffness(x, xd, xdd, f, a[None], g[None], Kv, solver="torch")[0])(att, resp)
        torch.testing.assert_close(per_component, batched)
        # two datasets (the second one rescaled, so its stiffness is the same) against a loop
        xs = torch.stack([x, 2.0 * x])
        data = [torch.stack([t, 2.0 * t]) for t in (xd, xdd, f)]
        over_data = torch.func.vmap(lambda a, b, c, d, e: estimate_stiffness(a, b, c, d, e, resp, Kv, solver="torch"))(
            xs, *data, torch.stack([att, 2.0 * att]))
        for i in range(2):
            loop = estimate_stiffness(xs[i], data[0][i], data[1][i], data[2][i], att * (1.0 + i), resp, Kv, solver="torch")
            torch.testing.assert_close(over_data[i], loop)
    # the fixed-budget barrier method gives the validated (early-exit) answer
    torch.testing.assert_close(batched, validated, rtol=1e-9, atol=1e-9 * float(validated.abs().max()))
    assert float(torch.linalg.eigvalsh(batched).min()) >= 0


def test_project_psd_under_torch_func(gen):
    S = torch.randn(4, 3, 3, generator=gen, dtype=D64)
    S = S + S.mT
    W = torch.randn(3, 3, generator=gen, dtype=D64)
    ref = S[0].clone().requires_grad_(True)
    (project_psd(ref) * W).sum().backward()
    with tp.validate_args(False):  # (the finiteness check of S is a host sync)
        torch.testing.assert_close(torch.func.vmap(project_psd)(S), project_psd(S))
        g = torch.func.grad(lambda s: (project_psd(s) * W).sum())(S[0])  # the Function has setup_context
        J = torch.func.vmap(torch.func.jacrev(project_psd))(S[:2])  # the generated vmap rule, through the backward
    torch.testing.assert_close(g, ref.grad)
    torch.testing.assert_close(J[1], torch.autograd.functional.jacobian(project_psd, S[1]))


def test_stiffness_value_checks_run_only_while_validating(gen):
    K = torch.tensor([[40.0, 5.0], [5.0, 20.0]], dtype=D64)
    x, xd, xdd, f, y, Kv = spring_data(K, gen, n=30)
    with tp.validate_args(False):
        blend_stiffness(torch.tensor([-1.0, 2.0], dtype=D64), K.expand(2, 2, 2))  # not checked
        attractor(x, xd, xdd, f, -K, Kv)  # not PD: a meaningless attractor, no error
        with pytest.raises(ValueError, match="shape of x"):  # shapes are always checked
            attractor(x, xd[:1], xdd, f, K, Kv)
        torch.testing.assert_close(attractor(x, xd, xdd, f, K, Kv), attractor(x, xd, xdd, f, K, Kv))
    with pytest.raises(ValueError, match=">= 0"):
        blend_stiffness(torch.tensor([-1.0, 2.0], dtype=D64), K.expand(2, 2, 2))
