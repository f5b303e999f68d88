"""TP-GMM: recovery of local structure, in_frames against a brute-force product, time-varying frames."""

import math

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

import torchprim as tp
from torchprim.mixture import time_bins
from torchprim.tpgmm import TPGMM, check_frames, frame_data_covariance, frames_from_poses, to_frames
from conftest import needs_dynamo

D64 = torch.float64


def rot(a):
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def demos(B=8, T=60, seed=0, irrelevant=True):
    """Leave frame 1 along its x-axis, arrive at frame 2 along its x-axis; frame 3 is irrelevant."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, T, dtype=D64)
    P = 3 if irrelevant else 2
    R = rot((torch.rand(B, P, generator=g, dtype=D64) * 2 - 1) * math.pi)
    org = torch.randn(B, P, 2, generator=g, dtype=D64) * 1.5
    loc1 = torch.stack([0.8 * t, 0.3 * torch.sin(math.pi * t)], -1)
    loc2 = torch.stack([-0.8 * (1 - t), 0.3 * torch.sin(math.pi * (1 - t))], -1)
    g1 = org[:, 0, None] + loc1 @ R[:, 0].transpose(-1, -2)
    g2 = org[:, 1, None] + loc2 @ R[:, 1].transpose(-1, -2)
    s = (10 * t**3 - 15 * t**4 + 6 * t**5)[:, None]
    x = (1 - s) * g1 + s * g2 + 0.005 * torch.randn(B, T, 2, generator=g, dtype=D64)
    xg = torch.cat([t.expand(B, T)[..., None], x], -1)  # (B, T, 3) = [t, x, y]
    A, b = frames_from_poses(R, org)  # (B, P, 3, 3), (B, P, 3)
    return xg, to_frames(xg, A[:, None], b[:, None]), A, b, loc1, loc2, t


def test_to_frames_round_trip_and_time_untouched():
    xg, X, A, b, *_ = demos(B=2, T=5)
    back = (A[:, None] @ X.unsqueeze(-1)).squeeze(-1) + b[:, None]  # (B, T, P, 3)
    torch.testing.assert_close(back, xg.unsqueeze(-2).expand_as(back))
    torch.testing.assert_close(X[..., 0], xg[..., None, 0].expand(X.shape[:-1]))


def test_recovers_local_structure_and_ignores_the_irrelevant_frame():
    xg, X, A, b, loc1, loc2, t = demos()
    Xf = X.reshape(-1, 3, 3)
    m = TPGMM(3, 3, 3, dtype=D64).fit(Xf, init_labels=time_bins(Xf[:, 0, 0], 3))
    assert bool(m.fit_result.converged)
    order = m.means[0, :, 0].argsort()  # components in time order
    first, last = int(order[0]), int(order[-1])
    spread = m.covariances[..., 1:, 1:].diagonal(dim1=-2, dim2=-1).sum(-1)  # (P, K) spatial variance
    # the start is tight in frame 1 and loose in frame 2; the end the other way round
    assert float(spread[0, first]) < 0.05 < float(spread[1, first])
    assert float(spread[1, last]) < 0.05 < float(spread[0, last])
    # ... and its local mean is the known local shape at those times
    t_first = float(m.means[0, first, 0])
    ref = torch.stack([0.8 * torch.tensor(t_first), 0.3 * torch.sin(torch.tensor(math.pi * t_first))]).to(D64)
    torch.testing.assert_close(m.means[0, first, 1:], ref, atol=0.05, rtol=0)
    # the irrelevant frame sees every component more broadly than its best relevant frame, and the
    # start / end components (anchored in one frame) about a hundred times more broadly
    tight = torch.minimum(spread[0], spread[1])
    assert bool((spread[2] > 2 * tight).all())
    assert float(spread[2, first]) > 100 * float(tight[first]) and float(spread[2, last]) > 100 * float(tight[last])
    # reproduction in new frames: the start and the end are reached
    xg2, _, A2, b2, *_ = demos(seed=5)
    for i in range(3):
        mu, _ = m.in_frames(A2[i], b2[i]).regress(t[:, None], [0])
        err = (mu - xg2[i, :, 1:]).norm(dim=-1)
        assert float(err[:3].mean()) < 0.05 and float(err[-3:].mean()) < 0.05


def test_time_bin_init_beats_kmeans_on_frame_spread():
    _, X, *_ = demos()
    Xf = X.reshape(-1, 3, 3)
    tb = TPGMM(3, 3, 3, dtype=D64).fit(Xf, init_labels=time_bins(Xf[:, 0, 0], 3))
    km = TPGMM(3, 3, 3, dtype=D64).fit(Xf, generator=torch.Generator().manual_seed(0))
    assert float(tb.fit_result.log_likelihood) > float(km.fit_result.log_likelihood)


def test_in_frames_equals_brute_force_product(gen):
    K, P, D = 3, 2, 3
    m = TPGMM(K, P, D, dtype=D64)
    m.mixing = torch.tensor([0.2, 0.3, 0.5], dtype=D64)
    m.loc = torch.randn(P, K, D, generator=gen, dtype=D64)
    Lr = torch.randn(P, K, D, D, generator=gen, dtype=D64)
    m.scale_tril = torch.linalg.cholesky(Lr @ Lr.transpose(-1, -2) + 0.3 * torch.eye(D, dtype=D64))
    A = torch.randn(P, D, D, generator=gen, dtype=D64) + 2 * torch.eye(D, dtype=D64)
    b = torch.randn(P, D, generator=gen, dtype=D64)
    g = m.in_frames(A, b)
    for k in range(K):
        lam, eta = 0, 0
        for j in range(P):
            Aj, bj = A[j].numpy(), b[j].numpy()
            mu = Aj @ m.loc[j, k].numpy() + bj
            S = Aj @ m.covariances[j, k].numpy() @ Aj.T
            lam = lam + np.linalg.inv(S)
            eta = eta + np.linalg.inv(S) @ mu
        cov = np.linalg.inv(lam)
        np.testing.assert_allclose(g.covariances[k].numpy(), cov, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(g.means[k].numpy(), cov @ eta, rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(g.mixing_weights, m.mixing)


def test_time_varying_frames_equal_loop(gen):
    _, X, A, b, *_ = demos(B=4, T=30)
    m = TPGMM(4, 3, 3, dtype=D64).fit(X.reshape(-1, 3, 3), init_labels=time_bins(X.reshape(-1, 3, 3)[:, 0, 0], 4))
    At = A[0].expand(7, 3, 3, 3).clone()
    bt = b[0] + 0.1 * torch.randn(7, 3, 3, generator=gen, dtype=D64)  # frames moving over 7 steps
    gt = m.in_frames(At, bt)
    assert gt.batch_shape == (7,)
    q = torch.linspace(0, 1, 7, dtype=D64)[:, None, None]  # one time query per step
    mu_t, _ = gt.regress(q, [0])
    for s in range(7):
        mu_s, _ = m.in_frames(At[s], bt[s]).regress(q[s], [0])
        torch.testing.assert_close(mu_t[s], mu_s)


def test_em_monotone_batch_equals_loop_and_log_prob(gen):
    _, X, *_ = demos(B=5, T=30)
    Xf = X.reshape(-1, 3, 3)
    labels = time_bins(Xf[:, 0, 0], 3)
    m = TPGMM(3, 3, 3, dtype=D64, reg_covar=1e-8).fit(Xf, init_labels=labels)
    h = m.fit_result.history
    assert bool((h[1:] - h[:-1] >= -1e-10).all())
    xb = torch.stack([Xf, Xf.flip(0) * 1.1])
    mb = TPGMM(3, 3, 3, dtype=D64, reg_covar=1e-8).fit(xb, init_labels=torch.stack([labels, labels.flip(0)]))
    torch.testing.assert_close(mb.means[0], m.means)
    m1 = TPGMM(3, 3, 3, dtype=D64, reg_covar=1e-8).fit(xb[1], init_labels=labels.flip(0))
    torch.testing.assert_close(mb.covariances[1], m1.covariances)
    # log_prob: log sum_k pi_k prod_j N(X^(j); mu_kj, S_kj) by SciPy
    q = Xf[:10].numpy()
    comp = np.stack([np.log(float(m.mixing_weights[k])) + sum(
        multivariate_normal(m.means[j, k].numpy(), m.covariances[j, k].numpy()).logpdf(q[:, j]) for j in range(3))
        for k in range(3)], 1)
    np.testing.assert_allclose(m.log_prob(Xf[:10]).numpy(), logsumexp(comp, 1), rtol=1e-10)
    p = 2 + 3 * 3 * (3 + 6)
    assert m.n_parameters() == p
    assert float(m.bic(Xf)) == pytest.approx(-2 * float(m.log_prob(Xf).sum()) + p * math.log(Xf.shape[0]))


def test_bad_inputs():
    A = torch.eye(3, dtype=D64).expand(2, 3, 3).clone()
    b = torch.zeros(2, 3, dtype=D64)
    A[1, 2, 2] = 0.0  # singular frame
    with pytest.raises(ValueError, match="invertible"):
        check_frames(A, b)
    with pytest.raises(ValueError, match="invertible"):
        to_frames(torch.zeros(5, 3, dtype=D64), A, b)
    with pytest.raises(ValueError, match="NaN"):
        check_frames(torch.full((2, 3, 3), float("nan")), b)
    with pytest.raises(ValueError, match=r"frames must be"):
        check_frames(torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3))
    m = TPGMM(2, 2, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., n, 2, 3\)"):
        m.fit(torch.zeros(10, 3, 3))
    with pytest.raises(ValueError, match="expected 2 frames"):
        m.in_frames(torch.eye(3).expand(3, 3, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="exceeds"):
        TPGMM(5, 2, 3).fit(torch.randn(3, 2, 3))
    with pytest.raises(ValueError, match="do not broadcast"):
        TPGMM(2, 2, 3).fit(torch.randn(2, 20, 2, 3, dtype=D64), init_labels=torch.arange(20).repeat(2, 1) % 2).in_frames(
            torch.eye(3, dtype=D64).expand(5, 2, 3, 3), torch.zeros(5, 2, 3, dtype=D64))
    with pytest.raises(ValueError, match="init_labels"):
        TPGMM(2, 2, 3).fit(torch.randn(6, 2, 3), init_labels=torch.tensor([0, 1, 2, 0, 1, 0]))


def test_bic_selection_for_tpgmm():
    _, X, *_ = demos(B=6, T=40)
    Xf = X.reshape(-1, 3, 3)
    sel = TPGMM.select_n_components(Xf, [1, 2, 3, 5], "bic", init_labels=lambda k: time_bins(Xf[:, 0, 0], k))
    assert sel.scores.shape == (4,)
    assert int(sel.best) >= 3  # a single Gaussian cannot hold start, middle and end
    assert float(sel.scores[0]) > float(sel.scores.min())


def test_tpgmm_reseeds_each_frame_at_the_same_sample(gen):
    """TP-GMM's M step (frames as a batch dim, shared responsibilities): an empty component is
    re-seeded at one sample seen from every frame, with each frame's own data spread."""
    from torchprim.mixture import m_step
    from torchprim.tpgmm import frame_data_covariance

    _, X, *_ = demos(B=3, T=20)
    Xf = X.reshape(-1, 3, 3)  # (n, P, D)
    n = Xf.shape[0]
    sw = torch.ones(n, dtype=D64)
    dc = frame_data_covariance(Xf, sw)  # (P, D, D)
    for p in range(3):
        torch.testing.assert_close(dc[p], torch.cov(Xf[:, p].T, correction=0))
    resp = torch.stack([torch.ones(n, dtype=D64), torch.zeros(n, dtype=D64)]).expand(3, 2, n)
    ll = -torch.arange(n, dtype=D64).unsqueeze(0)  # the last sample is the worst explained
    w, mu, L, _ = m_step(Xf.movedim(-2, -3), resp, sw.unsqueeze(-2), 1e-6, "full", ll, dc)
    torch.testing.assert_close(mu[:, 1], Xf[-1])  # the same sample in all three frames
    torch.testing.assert_close(L[:, 1] @ L[:, 1].transpose(-1, -2), dc + 1e-6 * torch.eye(3, dtype=D64))
    torch.testing.assert_close(w[0], w[2])


# ----------------------------------------------------------------------------------------------
# Reproducers: scale invariance, relative regularisation, far points, argument checks
# ----------------------------------------------------------------------------------------------


def test_fit_is_scale_invariant_and_reg_covar_relative():
    """Covariances at scale s are s^2 times those at scale 1 (float64, 1e-30 and 1e30): reg_covar
    is relative to the mean per-coordinate variance over all frames."""
    _, X, *_ = demos(B=3, T=20)
    Xf = X.reshape(-1, 3, 3)
    labels = time_bins(Xf[:, 0, 0], 3)
    kw = dict(dtype=D64, reg_covar=1e-2, tol=0.0, max_iter=20)
    ref = TPGMM(3, 3, 3, **kw).fit(Xf, init_labels=labels, warn_not_converged=False)
    for s in (1e-30, 1e30):
        m = TPGMM(3, 3, 3, **kw).fit(Xf * s, init_labels=labels, warn_not_converged=False)
        torch.testing.assert_close(m.means / s, ref.means, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(m.covariances / s**2, ref.covariances, rtol=1e-9, atol=1e-14)
        torch.testing.assert_close(m.responsibilities(Xf * s), ref.responsibilities(Xf), rtol=1e-7, atol=1e-9)
        assert float(m.fit_result.log_likelihood) == pytest.approx(
            float(ref.fit_result.log_likelihood) - Xf.shape[0] * 9 * math.log(s), rel=1e-9)
    # one component: each frame's covariance is its sample covariance + reg_covar * s * I
    one = TPGMM(1, 3, 3, dtype=D64, reg_covar=0.5).fit(Xf)
    scale = float(Xf.reshape(-1, 9).var(0, correction=0).mean())
    for j in range(3):
        S = torch.cov(Xf[:, j].T, correction=0)
        torch.testing.assert_close(one.covariances[j, 0], S + 0.5 * scale * torch.eye(3, dtype=D64))
    # the absolute meaning on request
    absolute = TPGMM(1, 3, 3, dtype=D64, reg_covar=0.5).fit(Xf, reg_scale=1.0)
    torch.testing.assert_close(absolute.covariances[0, 0], torch.cov(Xf[:, 0].T, correction=0) + 0.5 * torch.eye(3, dtype=D64))


def test_far_points_get_finite_responsibilities():
    _, X, *_ = demos(B=3, T=20)
    Xf = X.reshape(-1, 3, 3)
    m = TPGMM(3, 3, 3, dtype=D64).fit(Xf, init_labels=time_bins(Xf[:, 0, 0], 3))
    r = m.responsibilities(Xf[:4] * 1e200)
    assert bool(torch.isfinite(r).all())
    torch.testing.assert_close(r.sum(-1), torch.ones(4, dtype=D64))
    assert bool((r.amax(-1) == 1).all())  # one-hot: the broadest component along the query wins
    assert not bool(m.log_prob(Xf[:4] * 1e200).isnan().any())
    m32 = TPGMM(3, 3, 3).fit(Xf.float(), init_labels=time_bins(Xf[:, 0, 0], 3))
    assert bool(torch.isfinite(m32.responsibilities(Xf[:4].float() * 1e30)).all())


def test_mixing_weights_and_failing_fit_keeps_the_model():
    _, X, *_ = demos(B=2, T=20)
    Xf = X.reshape(-1, 3, 3)
    m = TPGMM(2, 3, 3, dtype=D64).fit(Xf, init_labels=time_bins(Xf[:, 0, 0], 2))
    torch.testing.assert_close(m.mixing_weights.sum(), torch.tensor(1.0, dtype=D64))
    assert not hasattr(m, "weights")
    before = {k: v.clone() for k, v in m.state_dict().items()}
    bad = Xf.clone()
    bad[0, 1, 2] = float("inf")
    for call in (lambda: m.fit(bad), lambda: m.fit(Xf, init_labels=torch.zeros(3, dtype=torch.long)),
                 lambda: m.fit(Xf, generator=7), lambda: m.fit(Xf.half())):
        with pytest.raises((ValueError, TypeError)):
            call()
        for k, v in m.state_dict().items():
            torch.testing.assert_close(v, before[k])


def _model():
    _, X, *_ = demos(B=2, T=10)
    Xf = X.reshape(-1, 3, 3)
    return TPGMM(2, 3, 3, dtype=D64).fit(Xf, init_labels=time_bins(Xf[:, 0, 0], 2)), Xf


EYE3 = torch.eye(3, dtype=D64)
BAD_CALLS = {
    "fit NaN": (lambda m, x: m.fit(x * float("nan")), ValueError, "NaN"),
    "fit half": (lambda m, x: m.fit(x.half()), TypeError, "float16"),
    "fit complex": (lambda m, x: m.fit(x.to(torch.complex128)), TypeError, "complex"),
    "fit str": (lambda m, x: m.fit("x"), TypeError, "x must be"),
    "fit generator": (lambda m, x: m.fit(x, generator=1), TypeError, "generator"),
    "fit init_means shape": (lambda m, x: m.fit(x, init_means=torch.zeros(2, 3)), ValueError, "init_means"),
    "fit_demos str": (lambda m, x: m.fit_demos("x"), TypeError, "x must be"),
    "log_prob shape": (lambda m, x: m.log_prob(torch.zeros(4, 3)), ValueError, r"\(\.\.\., n, 3, 3\)"),
    "log_prob NaN": (lambda m, x: m.log_prob(x * float("nan")), ValueError, "NaN"),
    "responsibilities batch": (lambda m, x: TPGMM(1, 3, 3).fit(x.reshape(2, 10, 3, 3)).responsibilities(x.reshape(4, 5, 3, 3)),
                               ValueError, "do not broadcast"),
    "bic empty": (lambda m, x: m.bic(x[:0]), ValueError, "at least one sample"),
    "aic empty": (lambda m, x: m.aic(x[:0]), ValueError, "at least one sample"),
    "frame_mixture out of range": (lambda m, x: m.frame_mixture(3), ValueError, "frame index"),
    "frame_mixture float": (lambda m, x: m.frame_mixture(1.0), TypeError, "j must be"),
    "frame_mixture negative": (lambda m, x: m.frame_mixture(-1), ValueError, "j must be"),
    "in_frames str": (lambda m, x: m.in_frames("A", torch.zeros(3, 3)), TypeError, "A must be"),
    "in_frames NaN": (lambda m, x: m.in_frames(EYE3.expand(3, 3, 3) * float("nan"), torch.zeros(3, 3)), ValueError, "NaN"),
    "in_frames wrong D": (lambda m, x: m.in_frames(torch.eye(2).expand(3, 2, 2), torch.zeros(3, 2)), ValueError, "frames must be"),
    "in_frames singular": (lambda m, x: m.in_frames(EYE3.expand(3, 3, 3) * 0, torch.zeros(3, 3)), ValueError, "invertible"),
    "select None": (lambda m, x: TPGMM.select_n_components(x, None), TypeError, "candidates"),
    "select 1.5": (lambda m, x: TPGMM.select_n_components(x, [1.5]), TypeError, "candidates"),
    "select too many": (lambda m, x: TPGMM.select_n_components(x, [21]), ValueError, "exceeds"),
    "select 2-d data": (lambda m, x: TPGMM.select_n_components(x[0], [1]), ValueError, "x must be"),
    "check_frames batch": (lambda m, x: check_frames(EYE3.expand(4, 2, 3, 3), torch.zeros(3, 2, 3)), ValueError, "do not broadcast"),
    "check_frames half": (lambda m, x: check_frames(EYE3.expand(2, 3, 3).half(), torch.zeros(2, 3)), TypeError, "float16"),
    "frames_from_poses shapes": (lambda m, x: frames_from_poses(torch.eye(2).expand(2, 2, 2), torch.zeros(3, 2)), ValueError, "poses"),
    "frames_from_poses with_time": (lambda m, x: frames_from_poses(torch.eye(2).expand(2, 2, 2), torch.zeros(2, 2), with_time="no"),
                                    TypeError, "with_time"),
    "to_frames NaN": (lambda m, x: to_frames(torch.full((5, 3), float("nan")), EYE3.expand(2, 3, 3), torch.zeros(2, 3)),
                      ValueError, "NaN"),
    "to_frames batch": (lambda m, x: to_frames(torch.zeros(5, 3), EYE3.expand(4, 2, 3, 3), torch.zeros(4, 2, 3)),
                        ValueError, "do not broadcast"),
    "frame_data_covariance shapes": (lambda m, x: frame_data_covariance(torch.zeros(5, 3), torch.ones(5)), ValueError, "expected"),
}


@pytest.mark.parametrize("name", list(BAD_CALLS))
def test_bad_calls_raise_clear_errors(name):
    call, exc, match = BAD_CALLS[name]
    m, x = _model()
    with pytest.raises(exc, match=match):
        call(m, x)


# ----------------------------------------------------------------------------------------------
# Validation off: the per-step frames -> mixture -> GMR with stiffness, under vmap and compile
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fitted():
    """A TP-GMM over [t, x, y] in 3 frames, the demos' frames and a stiffness per component; one
    thread (small batched factorisations are ~10x slower on two contended threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    _, X, A, b, *_ = demos(B=4, T=30)
    Xf = X.reshape(-1, 3, 3)
    m = TPGMM(3, 3, 3, dtype=D64).fit(Xf, init_labels=time_bins(Xf[:, 0, 0], 3), warn_not_converged=False)
    stiff = torch.diag_embed(torch.tensor([[100.0, 50.0], [20.0, 80.0], [10.0, 10.0]], dtype=D64))  # (K, 2, 2)
    yield m, A, b, stiff
    torch.set_num_threads(n)


def test_in_frames_under_vmap_equals_time_varying_frames(fitted):
    m, A, b, _ = fitted
    q = torch.linspace(0, 1, 5, dtype=D64)[:, None]
    with tp.validate_args(False):
        mu, cov = m.in_frames(A, b).regress(q.expand(4, 5, 1), [0])  # frames batched (4,) in one call
        vmu, vcov = torch.func.vmap(lambda a, c: m.in_frames(a, c).regress(q, [0]))(A, b)
        # value checks of the frames are skipped: a singular A is not refused
        check_frames(torch.zeros(1, 3, 3, dtype=D64), torch.zeros(1, 3, dtype=D64))
    torch.testing.assert_close(vmu, mu)
    torch.testing.assert_close(vcov, cov)
    with pytest.raises(ValueError, match="invertible"):
        check_frames(torch.zeros(1, 3, 3, dtype=D64), torch.zeros(1, 3, dtype=D64))


@needs_dynamo
def test_compile_frames_to_gmr_with_stiffness_fullgraph(fitted):
    """The per-step call of a TP-GMM controller whose frames move (paper 003's assembly): new frames,
    the product mixture, GMR and the blended stiffness in one graph."""
    m, A, b, stiff = fitted
    torch._dynamo.reset()

    def step(a, c, t):
        return m.in_frames(a, c).regressor([0], stiffness=stiff).regress_with_stiffness(t)

    t = torch.tensor([[0.3]], dtype=D64)
    try:
        with tp.validate_args(False):
            compiled = torch.compile(step, fullgraph=True, backend="eager")
            for i in (0, 1):  # other frames, the same graph
                for x, y in zip(compiled(A[i], b[i], t), step(A[i], b[i], t)):
                    torch.testing.assert_close(x, y)
    finally:
        torch._dynamo.reset()
