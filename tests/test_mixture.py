"""GaussianMixture: EM against an independent NumPy EM, recovery, batching, gradients, GMR, selection."""

import math
import pickle

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

import torchprim as tp
from torchprim.gaussian import NumericalWarning
from torchprim.mixture import GaussianMixture, m_step, select_n_components, time_bins
from conftest import needs_dynamo

D64 = torch.float64


def three_clusters(gen, n=(150, 200, 250)):
    mus = torch.tensor([[0.0, 0.0], [6.0, 1.0], [1.0, 7.0]], dtype=D64)
    covs = torch.tensor([[[1.0, 0.3], [0.3, 0.5]], [[0.4, -0.1], [-0.1, 0.8]], [[1.5, 0.0], [0.0, 0.2]]], dtype=D64)
    xs = [mus[k] + torch.randn(n[k], 2, generator=gen, dtype=D64) @ torch.linalg.cholesky(covs[k]).T for k in range(3)]
    x = torch.cat(xs)
    return x[torch.randperm(x.shape[0], generator=gen)], mus, covs, torch.tensor(n, dtype=D64) / sum(n)


def numpy_em(x, init_means, reg, n_iter):
    """Plain NumPy EM (hard k-means assignment to init means, then EM), the oracle."""
    n, d = x.shape
    k = init_means.shape[0]
    lab = np.argmin(((x[:, None] - init_means[None]) ** 2).sum(-1), 1)
    R = np.eye(k)[lab]  # (n, K)
    lls = []
    for _ in range(n_iter + 1):
        nk = R.sum(0)
        w = nk / n
        mu = (R.T @ x) / nk[:, None]
        S = np.stack([((R[:, j, None] * (x - mu[j])).T @ (x - mu[j])) / nk[j] + reg * np.eye(d) for j in range(k)])
        logp = np.stack([np.log(w[j]) + multivariate_normal(mu[j], S[j]).logpdf(x) for j in range(k)], 1)
        ll = logsumexp(logp, 1)
        lls.append(ll.mean())
        R = np.exp(logp - ll[:, None])
    return w, mu, S, lls


def test_em_matches_numpy_em_from_same_init(gen):
    x, *_ = three_clusters(gen)
    init = x[:3].clone()
    g = GaussianMixture(3, 2, dtype=D64, kmeans_iter=0, tol=0.0, max_iter=25, reg_covar=1e-3)
    g.fit(x, init_means=init, warn_not_converged=False)
    # our first E step evaluates the parameters of the initial M step; after 25 M steps the
    # parameters match the oracle's 25th update.  reg_covar is relative to the mean (biased)
    # per-dimension variance of the data
    reg = 1e-3 * float(x.var(0, correction=0).mean())
    w, mu, S, lls = numpy_em(x.numpy(), init.numpy(), reg, 25)
    np.testing.assert_allclose(g.mixing_weights.numpy(), w, rtol=1e-8)
    np.testing.assert_allclose(g.means.numpy(), mu, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(g.covariances.numpy(), S, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(g.fit_result.history.numpy(), lls[:25], rtol=1e-10)
    np.testing.assert_allclose(float(g.fit_result.log_likelihood) / x.shape[0], lls[25], rtol=1e-10)


def test_em_is_monotone_and_recovers_well_separated_clusters(gen):
    x, mus, covs, w = three_clusters(gen)
    g = GaussianMixture(3, 2, dtype=D64, reg_covar=1e-10, tol=1e-10, max_iter=500).fit(x, generator=gen)
    h = g.fit_result.history
    assert bool(g.fit_result.converged)
    assert bool((h[1:] - h[:-1] >= -1e-12).all()), "EM decreased the log-likelihood"
    order = [int(torch.cdist(m[None], g.means).argmin()) for m in mus]
    assert sorted(order) == [0, 1, 2]
    torch.testing.assert_close(g.means[order], mus, atol=0.15, rtol=0)
    torch.testing.assert_close(g.covariances[order], covs, atol=0.2, rtol=0)
    torch.testing.assert_close(g.mixing_weights[order], w, atol=0.02, rtol=0)


def test_batched_fit_equals_loop_of_single_fits(gen):
    data = [three_clusters(gen, n=(40 + 5 * i, 50, 60))[0] for i in range(4)]
    n = min(d.shape[0] for d in data)
    x = torch.stack([d[:n] for d in data])  # (4, n, 2)
    init = x[:, :3].clone()
    kw = dict(dtype=D64, kmeans_iter=3, tol=1e-8, max_iter=300)
    gb = GaussianMixture(3, 2, **kw).fit(x, init_means=init)
    assert gb.batch_shape == (4,)
    for i in range(4):
        gi = GaussianMixture(3, 2, **kw).fit(x[i], init_means=init[i])
        torch.testing.assert_close(gb.means[i], gi.means)
        torch.testing.assert_close(gb.covariances[i], gi.covariances)
        torch.testing.assert_close(gb.mixing_weights[i], gi.mixing_weights)
        assert int(gb.fit_result.n_iter[i]) == int(gi.fit_result.n_iter)
        torch.testing.assert_close(gb.fit_result.log_likelihood[i], gi.fit_result.log_likelihood)


def test_sample_weights_equal_duplicated_samples(gen):
    x, *_ = three_clusters(gen, n=(30, 40, 50))
    reps = torch.randint(1, 4, (x.shape[0],), generator=gen)
    dup = x.repeat_interleave(reps, 0)
    init = x[:3].clone()
    kw = dict(dtype=D64, kmeans_iter=0, tol=0.0, max_iter=20)
    gw = GaussianMixture(3, 2, **kw).fit(x, sample_weight=reps.to(D64), init_means=init, warn_not_converged=False)
    gd = GaussianMixture(3, 2, **kw).fit(dup, init_means=init, warn_not_converged=False)
    torch.testing.assert_close(gw.means, gd.means)
    torch.testing.assert_close(gw.covariances, gd.covariances)
    torch.testing.assert_close(gw.mixing_weights, gd.mixing_weights)


def test_diag_em_matches_numpy_diag_em(gen):
    x, *_ = three_clusters(gen)
    init = x[:3].clone()
    g = GaussianMixture(3, 2, dtype=D64, covariance_type="diag", kmeans_iter=0, tol=0.0, max_iter=15)
    g.fit(x, init_means=init, warn_not_converged=False)
    xn, k = x.numpy(), 3
    reg = 1e-6 * xn.var(0).mean()  # relative reg_covar
    R = np.eye(k)[np.argmin(((xn[:, None] - init.numpy()[None]) ** 2).sum(-1), 1)]
    for _ in range(16):
        nk = R.sum(0)
        mu = (R.T @ xn) / nk[:, None]
        var = np.stack([(R[:, j, None] * (xn - mu[j]) ** 2).sum(0) / nk[j] + reg for j in range(k)])
        logp = np.stack([np.log(nk[j] / len(xn)) - 0.5 * (((xn - mu[j]) ** 2 / var[j]).sum(1) + np.log(2 * np.pi * var[j]).sum())
                         for j in range(k)], 1)
        R = np.exp(logp - logsumexp(logp, 1, keepdims=True))
    np.testing.assert_allclose(g.means.numpy(), mu, rtol=1e-9)
    np.testing.assert_allclose(g.covariances.diagonal(dim1=-2, dim2=-1).numpy(), var, rtol=1e-9)
    assert g.n_parameters() == 2 + 3 * 2 + 3 * 2  # (K-1) + K D means + K D variances


def test_reseeded_component_takes_data_covariance_and_uniform_weight(gen):
    x = torch.randn(40, 2, generator=gen, dtype=D64) * torch.tensor([2.0, 0.5], dtype=D64)
    resp = torch.stack([torch.ones(40, dtype=D64), torch.zeros(40, dtype=D64)])
    ll = -torch.arange(40, dtype=D64)  # sample 39 is the worst explained
    dc = torch.cov(x.T, correction=0)
    w, mu, L, n_empty = m_step(x, resp, torch.ones(40, dtype=D64), 1e-6, "full", ll, dc)
    torch.testing.assert_close(mu[1], x[39])
    torch.testing.assert_close(L[1] @ L[1].T, dc + 1e-6 * torch.eye(2, dtype=D64))
    torch.testing.assert_close(w, torch.tensor([1.0, 1 / 40], dtype=D64) / (1 + 1 / 40))


def test_kmeans_plusplus_samples_proportional_to_squared_distance():
    """100 points at the origin and one far away: k-means++ picks the far one as the 2nd centre
    almost surely (probability 1 if the first is at the origin); a uniform choice would ~1%."""
    from torchprim.mixture import kmeans_plusplus

    x = torch.zeros(200, 101, 1, dtype=D64)
    x[:, 100, 0] = 100.0
    c = kmeans_plusplus(x, 2, generator=torch.Generator().manual_seed(0))  # 200 independent seedings
    far = (c == 100.0).any(-2).squeeze(-1)
    assert float(far.double().mean()) > 0.97


def test_restarts_keep_the_best_likelihood(gen):
    x, *_ = three_clusters(gen)
    g1 = GaussianMixture(3, 2, dtype=D64, n_init=1).fit(x, generator=torch.Generator().manual_seed(5))
    g5 = GaussianMixture(3, 2, dtype=D64, n_init=6, init_select="likelihood").fit(x, generator=torch.Generator().manual_seed(5))
    assert float(g5.fit_result.log_likelihood) >= float(g1.fit_result.log_likelihood) - 1e-9


def test_300_dimensional_data_does_not_underflow(gen):
    """48 x 300 as paper 001's weight space: log-densities far below float64's exp range."""
    centres = torch.randn(3, 300, generator=gen, dtype=D64) * 3
    x = torch.cat([c + 0.5 * torch.randn(16, 300, generator=gen, dtype=D64) for c in centres])
    g = GaussianMixture(3, 300, dtype=D64, reg_covar=1e-2).fit(x, generator=gen)
    lp = g.log_prob(x + 2.0)  # shifted points: densities exp(lp) underflow to 0
    assert bool(torch.isfinite(lp).all()) and float(lp.max()) < -800
    r = g.responsibilities(x + 2.0)
    assert bool(torch.isfinite(r).all())
    torch.testing.assert_close(r.sum(-1), torch.ones(48, dtype=D64))
    assert sorted(g.responsibilities(x).argmax(-1).bincount().tolist()) == [16, 16, 16]


def test_empty_component_is_reseeded_not_nan(gen):
    x, *_ = three_clusters(gen)
    init = torch.tensor([[0.0, 0.0], [6.0, 1.0], [1e4, 1e4]], dtype=D64)  # third init far from all data
    g = GaussianMixture(3, 2, dtype=D64, kmeans_iter=0).fit(x, init_means=init)
    assert bool(torch.isfinite(g.means).all()) and bool(torch.isfinite(g.covariances).all())
    assert float(g.mixing_weights.min()) > 0.05  # the re-seeded component took part of the data
    # m_step directly: an all-zero responsibility row is moved to the worst-explained sample
    resp = torch.stack([torch.ones(5, dtype=D64), torch.zeros(5, dtype=D64)])
    pts = torch.arange(10, dtype=D64).reshape(5, 2)
    ll = torch.tensor([0.0, -1.0, -9.0, -2.0, 0.0], dtype=D64)
    w, mu, L, n_empty = m_step(pts, resp, torch.ones(5, dtype=D64), 1e-6, "full", ll, torch.eye(2, dtype=D64))
    assert int(n_empty) == 1
    torch.testing.assert_close(mu[1], pts[2])
    torch.testing.assert_close(w.sum(), torch.tensor(1.0, dtype=D64))


def test_gradients_flow_through_unrolled_em(gen):
    x = torch.cat([torch.randn(6, 2, generator=gen, dtype=D64), torch.randn(6, 2, generator=gen, dtype=D64) + 4])
    init = x[[0, 6]].clone()

    def f(x):
        g = GaussianMixture(2, 2, dtype=D64, kmeans_iter=0, tol=0.0, max_iter=3)
        g.fit(x, init_means=init, differentiable=True, warn_not_converged=False)
        return g.means, g.covariances, g.mixing_weights

    assert torch.autograd.gradcheck(f, (x.clone().requires_grad_(True),))


@pytest.mark.parametrize("diag", [False, True])
def test_log_prob_responsibilities_and_distribution_match_scipy(gen, diag):
    x, *_ = three_clusters(gen)
    g = GaussianMixture(3, 2, dtype=D64, covariance_type="diag" if diag else "full").fit(x, generator=gen)
    if diag:
        C = g.covariances
        torch.testing.assert_close(C, torch.diag_embed(C.diagonal(dim1=-2, dim2=-1)))
    q = x[:20]
    comp = np.stack([np.log(float(g.mixing_weights[k])) + multivariate_normal(g.means[k].numpy(), g.covariances[k].numpy()).logpdf(q.numpy())
                     for k in range(3)], 1)
    np.testing.assert_allclose(g.log_prob(q).numpy(), logsumexp(comp, 1), rtol=1e-10)
    np.testing.assert_allclose(g.responsibilities(q).numpy(), np.exp(comp - logsumexp(comp, 1, keepdims=True)), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(g.distribution().log_prob(q), g.log_prob(q))


def test_sample_matches_mixture_moments(gen):
    x, *_ = three_clusters(gen)
    g = GaussianMixture(3, 2, dtype=D64).fit(x, generator=gen)
    s, comp = g.sample_with_components(100_000, generator=gen)
    assert s.shape == (100_000, 2) and comp.shape == (100_000,)
    torch.testing.assert_close(g.sample(7, generator=torch.Generator().manual_seed(3)),
                               g.sample_with_components(7, generator=torch.Generator().manual_seed(3))[0])
    mean, cov = tp.moment_match(g.mixing_weights, g.means, g.covariances)
    torch.testing.assert_close(s.mean(0), mean, atol=0.03, rtol=0)
    torch.testing.assert_close(torch.cov(s.T), cov, atol=0.1, rtol=0)
    torch.testing.assert_close(comp.bincount(minlength=3).to(D64) / 1e5, g.mixing_weights, atol=0.01, rtol=0)


def test_gmr_single_component_is_exact_conditioning(gen):
    mu = torch.randn(1, 4, generator=gen, dtype=D64)
    A = torch.randn(4, 4, generator=gen, dtype=D64)
    S = (A @ A.T + torch.eye(4, dtype=D64)).unsqueeze(0)
    g = GaussianMixture.from_parameters(torch.ones(1, dtype=D64), mu, S)
    xin = torch.randn(5, 2, generator=gen, dtype=D64)
    m, C = g.regress(xin, in_dims=[0, 2], out_dims=[3, 1])
    Sn, mn = S[0].numpy(), mu[0].numpy()
    I, O = [0, 2], [3, 1]
    gain = Sn[np.ix_(O, I)] @ np.linalg.inv(Sn[np.ix_(I, I)])
    ref_m = mn[O] + (xin.numpy() - mn[I]) @ gain.T
    ref_C = Sn[np.ix_(O, O)] - gain @ Sn[np.ix_(I, O)]
    np.testing.assert_allclose(m.numpy(), ref_m, rtol=1e-10)
    np.testing.assert_allclose(C.numpy(), np.broadcast_to(ref_C, (5, 2, 2)), rtol=1e-10)


def np_gmr(w, mus, Ss, xin, I, O):
    out_m, out_C = [], []
    for q in xin:
        logh, ms, Cs = [], [], []
        for k in range(len(w)):
            Sii = Ss[k][np.ix_(I, I)]
            logh.append(np.log(w[k]) + multivariate_normal(mus[k][I], Sii).logpdf(q))
            gain = Ss[k][np.ix_(O, I)] @ np.linalg.inv(Sii)
            ms.append(mus[k][O] + gain @ (q - mus[k][I]))
            Cs.append(Ss[k][np.ix_(O, O)] - gain @ Ss[k][np.ix_(I, O)])
        h = np.exp(np.array(logh) - logsumexp(logh))
        m = sum(h[k] * ms[k] for k in range(len(w)))
        C = sum(h[k] * (Cs[k] + np.outer(ms[k], ms[k])) for k in range(len(w))) - np.outer(m, m)
        out_m.append(m)
        out_C.append(C)
    return np.array(out_m), np.array(out_C)


def test_gmr_matches_brute_force_numpy_and_batches(gen):
    K, D = 4, 5
    w = torch.rand(K, generator=gen, dtype=D64) + 0.2
    mus = torch.randn(K, D, generator=gen, dtype=D64) * 2
    A = torch.randn(K, D, D, generator=gen, dtype=D64)
    Ss = A @ A.transpose(-1, -2) + 0.5 * torch.eye(D, dtype=D64)
    g = GaussianMixture.from_parameters(w, mus, Ss)
    xin = torch.randn(7, 2, generator=gen, dtype=D64)
    m, C = g.regress(xin, [1, 4])
    rm, rC = np_gmr((w / w.sum()).numpy(), mus.numpy(), Ss.numpy(), xin.numpy(), [1, 4], [0, 2, 3])
    np.testing.assert_allclose(m.numpy(), rm, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(C.numpy(), rC, rtol=1e-8, atol=1e-12)
    # a batch of mixtures, each with its own queries, equals one call per mixture
    gb = GaussianMixture.from_parameters(torch.stack([w, w.flip(0)]), torch.stack([mus, -mus]), torch.stack([Ss, Ss]))
    xb = torch.randn(2, 6, 2, generator=gen, dtype=D64)
    mb, Cb = gb.regress(xb, [1, 4])
    for i, (ww, mm) in enumerate([(w, mus), (w.flip(0), -mus)]):
        mi, Ci = GaussianMixture.from_parameters(ww, mm, Ss).regress(xb[i], [1, 4])
        torch.testing.assert_close(mb[i], mi)
        torch.testing.assert_close(Cb[i], Ci)
    h, means, covs = g.conditional_mixture(xin, [1, 4])
    assert h.shape == (7, K) and means.shape == (7, K, 3) and covs.shape == (K, 3, 3)
    torch.testing.assert_close(h.sum(-1), torch.ones(7, dtype=D64))
    assert torch.autograd.gradcheck(lambda q: g.regress(q, [1, 4]), (xin[:2].clone().requires_grad_(True),))


def test_bic_aic_and_model_selection(gen):
    x, *_ = three_clusters(gen)
    g = GaussianMixture(3, 2, dtype=D64).fit(x, generator=gen)
    ll = float(g.log_prob(x).sum())
    p = 2 + 3 * 2 + 3 * 3
    assert g.n_parameters() == p
    assert float(g.bic(x)) == pytest.approx(-2 * ll + p * math.log(x.shape[0]))
    assert float(g.aic(x)) == pytest.approx(-2 * ll + 2 * p)
    sel = select_n_components(x, [1, 2, 3, 4, 5], "bic", generator=gen)
    assert int(sel.best) == 3 and sel.scores.shape == (5,)
    two = torch.cat([torch.randn(15, 2, generator=gen, dtype=D64), torch.randn(15, 2, generator=gen, dtype=D64) + 8])
    loo = select_n_components(two, [1, 2, 3], "loo", generator=gen)
    assert int(loo.best) == 2
    one = torch.randn(30, 2, generator=gen, dtype=D64)
    assert int(select_n_components(one, [1, 2, 3], "loo", generator=gen).best) == 1


def test_state_dict_round_trip_batched(gen):
    x = torch.stack([three_clusters(gen)[0][:300] for _ in range(2)])
    g = GaussianMixture(3, 2, dtype=D64).fit(x, generator=gen)
    h = GaussianMixture(3, 2, dtype=D64)
    h.load_state_dict(g.state_dict())
    assert h.batch_shape == (2,)
    torch.testing.assert_close(h.log_prob(x), g.log_prob(x))


def test_constant_dimension_is_regularised(gen):
    x, *_ = three_clusters(gen)
    x = torch.cat([x, torch.zeros(x.shape[0], 1, dtype=D64)], -1)  # a constant third dimension
    with pytest.warns(RuntimeWarning, match=r"dimension\(s\) \[2\].*constant"):
        g = GaussianMixture(3, 3, dtype=D64).fit(x, generator=gen)  # regularised, with a warning
    assert bool(torch.isfinite(g.log_prob(x)).all())
    scale = float(x.var(0, correction=0).mean())  # reg_covar is relative to the mean variance
    torch.testing.assert_close(g.covariances[:, 2, 2], torch.full((3,), 1e-6 * scale, dtype=D64))
    with pytest.warns(NumericalWarning), pytest.warns(RuntimeWarning, match="constant"):  # no regulariser: jitter
        GaussianMixture(3, 3, dtype=D64, reg_covar=0.0, max_iter=3).fit(x, generator=gen, warn_not_converged=False)


def test_bad_inputs(gen):
    x, *_ = three_clusters(gen)
    with pytest.raises(ValueError, match="exceeds the number of samples"):
        GaussianMixture(5, 2).fit(x[:4])
    with pytest.raises(ValueError, match=r"\(\.\.\., n, 3\)"):
        GaussianMixture(2, 3).fit(x)
    bad = x.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        GaussianMixture(2, 2).fit(bad)
    with pytest.raises(ValueError, match="sample weights"):
        GaussianMixture(2, 2).fit(x, sample_weight=-torch.ones(x.shape[0]))
    with pytest.raises(ValueError, match="covariance_type"):
        GaussianMixture(2, 2, covariance_type="spherical")
    g = GaussianMixture(2, 2, dtype=D64).fit(x, generator=gen)
    with pytest.raises(ValueError, match=r"in_dims must be distinct ints in \[0, 2\)"):
        g.regress(x[:, :1], in_dims=[2])
    with pytest.raises(ValueError, match="overlap"):
        g.regress(x[:, :1], in_dims=[0], out_dims=[0])
    with pytest.raises(ValueError, match=r"x_in must be"):
        g.regress(x, in_dims=[0])
    with pytest.raises(ValueError, match="criterion"):
        select_n_components(x, [1, 2], "xic")
    with pytest.raises(ValueError, match="weights must be >= 0"):
        GaussianMixture.from_parameters(torch.tensor([-1.0, 2.0]), torch.zeros(2, 2), torch.eye(2).expand(2, 2, 2))
    with pytest.raises(ValueError, match="symmetric"):
        GaussianMixture.from_parameters(torch.ones(2), torch.zeros(2, 2), torch.tensor([[1.0, 0.9], [-0.9, 1.0]]).expand(2, 2, 2))
    with pytest.raises(ValueError, match="do not broadcast"):
        GaussianMixture.from_parameters(torch.ones(3, 2), torch.zeros(4, 2, 2), torch.eye(2).expand(2, 2, 2))
    with pytest.raises(ValueError, match="init_means contain NaN"):
        GaussianMixture(2, 2).fit(x, init_means=torch.full((2, 2), float("nan")))
    with pytest.raises(ValueError, match="must broadcast"):
        GaussianMixture(2, 2).fit(x, init_means=torch.zeros(5, 2, 2))
    g2 = GaussianMixture(3, 2, dtype=D64).fit(x[:30], init_labels=np.arange(30) % 3)  # NumPy labels work
    assert g2.fit_result.n_iter.numel() == 1
    sel = select_n_components(torch.randint(0, 5, (40, 2)), [1, 2])  # integer data is converted
    assert sel.scores.dtype == torch.get_default_dtype()


# ----------------------------------------------------------------------------------------------
# Reproducers: far points, scale invariance, relative regularisation, argument checks
# ----------------------------------------------------------------------------------------------


def two_blobs(gen, dtype=D64, n=40):
    """Two well-separated clusters, the second one broader (the one that wins far away)."""
    a = 0.3 * torch.randn(n, 2, generator=gen, dtype=D64)
    b = torch.tensor([4.0, 1.0], dtype=D64) + 1.5 * torch.randn(n, 2, generator=gen, dtype=D64)
    return torch.cat([a, b]).to(dtype)


@pytest.mark.parametrize("dtype, far", [(torch.float64, 1e200), (torch.float32, 1e30)])
def test_far_points_get_finite_one_hot_responsibilities(gen, dtype, far):
    x = two_blobs(gen, dtype)
    g = GaussianMixture(2, 2, dtype=dtype).fit(x, init_means=x[[0, -1]])
    broad = int(g.covariances.diagonal(dim1=-2, dim2=-1).sum(-1).argmax())
    q = torch.tensor([[far, 0.0], [-far, far], [0.0, -far], [far / 3, 2.0]], dtype=dtype)
    r = g.responsibilities(q)
    assert bool(torch.isfinite(r).all())
    torch.testing.assert_close(r, nn_one_hot(torch.full((4,), broad), 2, dtype))
    lp = g.log_prob(q)
    assert not bool(lp.isnan().any()) and bool((lp < -1e3).all())
    # still far but representable: the overflow-safe path agrees with the plain formula
    mid = torch.tensor([[30.0, -20.0], [-25.0, 40.0]], dtype=dtype)
    ref = g.distribution().component_distribution.log_prob(mid.unsqueeze(-2)) + g.mixing_weights.log()
    torch.testing.assert_close(g.responsibilities(mid), torch.softmax(ref, -1))
    # GMR: input responsibilities and the regression stay finite for a far query
    h, means, _ = g.conditional_mixture(torch.tensor([[far]], dtype=dtype), [0])
    assert bool(torch.isfinite(h).all()) and float(h.sum()) == pytest.approx(1.0)
    assert int(h.argmax()) == int(g.covariances[:, 0, 0].argmax())
    m, C = g.regress(torch.tensor([[far / 1e10]], dtype=dtype), [0])
    assert bool(torch.isfinite(m).all()) and bool(torch.isfinite(C).all())


def nn_one_hot(idx, k, dtype):
    return torch.nn.functional.one_hot(idx, k).to(dtype)


def test_far_point_with_tied_components_is_well_defined():
    """Identical covariances: at 1e200 the means are indistinguishable in float64; the posterior
    falls back to the mixing weights instead of NaN."""
    g = GaussianMixture.from_parameters(torch.tensor([0.25, 0.75], dtype=D64), torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=D64),
                                        torch.eye(2, dtype=D64).expand(2, 2, 2))
    r = g.responsibilities(torch.tensor([[1e200, 1e200]], dtype=D64))
    torch.testing.assert_close(r, torch.tensor([[0.25, 0.75]], dtype=D64))


def overlapping(gen, dtype=D64):
    """Three overlapping clusters (EM needs tens of iterations), offset from the origin."""
    c = torch.tensor([[0.0, 0.0], [2.5, 0.5], [0.5, 3.0]], dtype=D64) + torch.tensor([10.0, -7.0], dtype=D64)
    x = torch.cat([c[k] + (0.6 + 0.3 * k) * torch.randn(50, 2, generator=gen, dtype=D64) for k in range(3)])
    return x.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fit_is_scale_invariant(gen, dtype):
    """The same clustering and parameters scaled accordingly at 1e-30, 1 and 1e30 (float32: the
    factors and means are representable there, the covariances 1e+-60 are not)."""
    x = overlapping(gen)
    fits = {}
    for s in (1e-30, 1.0, 1e30):
        xs = (x * s).to(dtype)
        # a fixed number of EM steps: float32 rounding then cannot decide when each fit stops
        g = GaussianMixture(3, 2, dtype=dtype, tol=0.0, max_iter=30).fit(xs, generator=torch.Generator().manual_seed(3),
                                                                        warn_not_converged=False)
        fits[s] = (g, g.responsibilities(xs).argmax(-1), xs)
    g1, lab1, _ = fits[1.0]
    assert float(g1.fit_result.history[-1] - g1.fit_result.history[0]) > 0.01  # EM moved from its initialisation
    # float32: EM amplifies the rounding of the standardised data (as a float32 fit against float64 does)
    tol = dict(rtol=1e-9, atol=1e-9) if dtype == torch.float64 else dict(rtol=2e-3, atol=2e-3)
    for s in (1e-30, 1e30):
        g, lab, xs = fits[s]
        assert bool((lab == lab1).all())
        torch.testing.assert_close(g.means / s, g1.means, **tol)
        torch.testing.assert_close(g.scale_tril / s, g1.scale_tril, **tol)
        torch.testing.assert_close(g.mixing_weights, g1.mixing_weights, **tol)
        if dtype == torch.float64:
            torch.testing.assert_close(g.covariances / s**2, g1.covariances, rtol=1e-9, atol=0)
        # likelihoods are densities of the data in its units: log p shifts by -D log s per sample
        shift = x.shape[0] * 2 * math.log(s)
        assert float(g.fit_result.log_likelihood) == pytest.approx(float(g1.fit_result.log_likelihood) - shift, rel=1e-5)
        assert float(g.log_prob(xs).sum()) == pytest.approx(float(g1.fit_result.log_likelihood) - shift, rel=1e-4)


def test_reg_covar_is_relative_to_the_data_variance(gen):
    """A single component: covariance = biased sample covariance + reg_covar * mean variance * I,
    so a covariance at scale s is s^2 times the one at scale 1 (the old absolute reg_covar gave a
    std of 1e-3 on data at 1e-30); reg_scale=1.0 restores the absolute meaning."""
    x = torch.randn(30, 3, generator=gen, dtype=D64) * torch.tensor([1.0, 3.0, 0.1], dtype=D64)
    S = torch.cov(x.T, correction=0)
    for s in (1e-30, 1.0, 1e30):
        g = GaussianMixture(1, 3, dtype=D64, reg_covar=0.1).fit(x * s)
        torch.testing.assert_close(g.covariances[0], s**2 * (S + 0.1 * S.diagonal().mean() * torch.eye(3, dtype=D64)),
                                   rtol=1e-10, atol=0)
    g = GaussianMixture(1, 3, dtype=D64, reg_covar=0.1).fit(x, reg_scale=1.0)
    torch.testing.assert_close(g.covariances[0], S + 0.1 * torch.eye(3, dtype=D64))
    # per batch member: each dataset is regularised relative to its own spread
    xb = torch.stack([x, 1e3 * x])
    gb = GaussianMixture(1, 3, dtype=D64, reg_covar=0.1).fit(xb)
    torch.testing.assert_close(gb.covariances[1], 1e6 * gb.covariances[0])


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(n_components=0), ValueError, "n_components"),
    (dict(n_components=2.0), TypeError, "n_components"),
    (dict(dim=True), TypeError, "dim"),
    (dict(tol=float("nan")), ValueError, "tol"),
    (dict(tol=-1.0), ValueError, "tol"),
    (dict(tol="1e-3"), TypeError, "tol"),
    (dict(reg_covar=float("nan")), ValueError, "reg_covar"),
    (dict(reg_covar=float("inf")), ValueError, "reg_covar"),
    (dict(reg_covar=-1e-6), ValueError, "reg_covar"),
    (dict(max_iter=0), ValueError, "max_iter"),
    (dict(max_iter=10.0), TypeError, "max_iter"),
    (dict(n_init=0), ValueError, "n_init"),
    (dict(kmeans_iter=-1), ValueError, "kmeans_iter"),
    (dict(covariance_type="spherical"), ValueError, "covariance_type"),
    (dict(covariance_type=None), TypeError, "covariance_type"),
    (dict(dtype=torch.float16), TypeError, "dtype"),
    (dict(dtype=torch.int64), TypeError, "dtype"),
])
def test_constructor_arguments_are_validated(kwargs, exc, match):
    args = dict(n_components=2, dim=2) | kwargs
    k, d = args.pop("n_components"), args.pop("dim")
    with pytest.raises(exc, match=match):
        GaussianMixture(k, d, **args)
    if "dim" not in kwargs:
        from torchprim.tpgmm import TPGMM

        with pytest.raises(exc, match=match):
            TPGMM(k, 2, d, **args)


@pytest.mark.parametrize("candidates, criterion, exc, match", [
    (None, "bic", TypeError, "candidates"),
    ([1.5, 2], "bic", TypeError, "candidates"),
    ([True, 2], "bic", TypeError, "candidates"),
    ("12", "bic", TypeError, "candidates"),
    ([], "bic", ValueError, "empty"),
    ([0, 1], "bic", ValueError, ">= 1"),
    ([1, 9], "bic", ValueError, "exceeds"),
    ([8], "loo", ValueError, "leave-one-out"),
    ([1], "xic", ValueError, r"\('bic', 'aic', 'loo'\)"),
    ([1], None, ValueError, "criterion"),
])
def test_select_n_components_refuses_bad_candidates(gen, candidates, criterion, exc, match):
    x = torch.randn(8, 2, generator=gen, dtype=D64)
    with pytest.raises(exc, match=match):
        select_n_components(x, candidates, criterion)


def test_select_n_components_takes_integer_tensors_and_arrays(gen):
    x = torch.randn(12, 2, generator=gen, dtype=D64)
    for cands in (torch.tensor([1, 2]), np.array([1, 2]), range(1, 3)):
        assert select_n_components(x, cands, generator=torch.Generator().manual_seed(0)).candidates == (1, 2)


@pytest.mark.parametrize("t, n_bins, exc, match", [
    (torch.arange(5.0), 0, ValueError, "n_bins"),
    (torch.arange(5.0), 2.0, TypeError, "n_bins"),
    (torch.tensor([0.0, float("nan"), 1.0]), 3, ValueError, "NaN"),
    (torch.tensor([0.0, float("inf")]), 3, ValueError, "NaN or inf"),
    (torch.zeros(0), 2, ValueError, "n >= 1"),
    (torch.tensor(1.0), 2, ValueError, "n >= 1"),
    ("abc", 2, TypeError, "t must be"),
])
def test_time_bins_refuses_bad_input(t, n_bins, exc, match):
    with pytest.raises(exc, match=match):
        time_bins(t, n_bins)


def test_time_bins_of_integer_times():
    torch.testing.assert_close(time_bins(torch.arange(6), 3), torch.tensor([0, 0, 1, 1, 2, 2]))


@pytest.mark.parametrize("bad, exc, match", [
    (lambda x: x.half(), TypeError, "float16"),
    (lambda x: x.bfloat16(), TypeError, "bfloat16"),
    (lambda x: x.to(torch.complex128), TypeError, "complex"),
    (lambda x: "abc", TypeError, "x must be a tensor"),
    (lambda x: None, TypeError, "x must be a tensor"),
])
def test_fit_refuses_half_complex_and_non_numeric_data(gen, bad, exc, match):
    x = two_blobs(gen)
    with pytest.raises(exc, match=match):
        GaussianMixture(2, 2).fit(bad(x))
    g = GaussianMixture(2, 2, dtype=D64).fit(x, init_means=x[[0, -1]])
    with pytest.raises(exc, match=match):
        g.log_prob(bad(x))


def test_integer_data_are_converted_and_generators_checked(gen):
    xi = (two_blobs(gen) * 10).round().long()
    g = GaussianMixture(2, 2, dtype=D64).fit(xi, generator=torch.Generator().manual_seed(0))
    assert g.means.dtype == D64 and g.responsibilities(xi).dtype == D64
    for call in (lambda: g.sample(3, generator=123), lambda: g.sample_with_components(3, generator="seed"),
                 lambda: GaussianMixture(2, 2).fit(xi, generator=0)):
        with pytest.raises(TypeError, match="generator"):
            call()
    assert torch.is_tensor(g.sample(5, generator=torch.Generator().manual_seed(0)))  # a Tensor, not a tuple
    with pytest.raises(TypeError, match="positional"):
        g.fit(xi, torch.ones(xi.shape[0]))  # options are keyword-only


def test_failing_fit_or_set_parameters_leaves_the_model_unchanged(gen):
    x = two_blobs(gen)
    g = GaussianMixture(2, 2, dtype=D64, max_iter=2).fit(x, init_means=x[[0, -1]], warn_not_converged=False)
    before = {k: v.clone() for k, v in g.state_dict().items()}
    result = g.fit_result
    bad_x = x.clone()
    bad_x[0, 0] = float("nan")
    failing = [
        lambda: g.fit(bad_x),
        lambda: g.fit(x[:1]),
        lambda: g.fit(x, init_labels=torch.full((x.shape[0],), 5)),
        lambda: g.fit(x, sample_weight=-torch.ones(x.shape[0])),
        lambda: g.fit(x * 7, generator=42),
        lambda: g.fit(x * 7, generator=torch.Generator().manual_seed(0)),  # 2 iterations: the not-converged warning is an error here
        lambda: g.set_parameters(torch.ones(2), torch.ones(2, 2), torch.tensor([[1.0, 2.0], [2.0, 1.0]]).expand(2, 2, 2)),
        lambda: g.set_parameters(torch.ones(2), torch.ones(2, 2), -torch.eye(2).expand(2, 2, 2)),
    ]
    for call in failing:
        with pytest.raises((ValueError, TypeError, RuntimeWarning)):
            call()
        for k, v in g.state_dict().items():
            torch.testing.assert_close(v, before[k])
        assert g.fit_result is result


def test_diag_mixture_refuses_full_covariances():
    g = GaussianMixture(1, 2, covariance_type="diag", dtype=D64)
    with pytest.raises(ValueError, match="diagonal"):
        g.set_parameters(torch.ones(1), torch.zeros(1, 2), torch.tensor([[[1.0, 0.5], [0.5, 1.0]]]))


def _fitted_gmm():
    g = torch.Generator().manual_seed(0)
    x = two_blobs(g)
    return GaussianMixture(2, 2, dtype=D64).fit(x, init_means=x[[0, -1]]), x


def _nan(x):
    x = x.clone()
    x[1, 0] = float("nan")
    return x


BAD_CALLS = {
    # fit
    "fit 1-d data": (lambda g, x: GaussianMixture(2, 2).fit(x[:, 0]), ValueError, r"\(\.\.\., n, 2\)"),
    "fit no samples": (lambda g, x: GaussianMixture(2, 2).fit(x[:0]), ValueError, "exceeds the number of samples"),
    "fit inf": (lambda g, x: GaussianMixture(2, 2).fit(x / 0), ValueError, "NaN or inf"),
    "fit sample_weight str": (lambda g, x: GaussianMixture(2, 2).fit(x, sample_weight="a"), TypeError, "sample_weight"),
    "fit sample_weight shape": (lambda g, x: GaussianMixture(2, 2).fit(x, sample_weight=torch.ones(3)), ValueError, "sample_weight must be"),
    "fit init_means str": (lambda g, x: GaussianMixture(2, 2).fit(x, init_means="a"), TypeError, "init_means"),
    "fit init_means shape": (lambda g, x: GaussianMixture(2, 2).fit(x, init_means=torch.zeros(3, 2)), ValueError, "init_means"),
    "fit init_labels float": (lambda g, x: GaussianMixture(2, 2).fit(x, init_labels=torch.zeros(80)), ValueError, "init_labels"),
    "fit init_labels str": (lambda g, x: GaussianMixture(2, 2).fit(x, init_labels="ab"), TypeError, "init_labels"),
    "fit differentiable str": (lambda g, x: GaussianMixture(2, 2).fit(x, differentiable="yes"), TypeError, "differentiable"),
    "fit reg_scale": (lambda g, x: GaussianMixture(2, 2).fit(x, reg_scale=0.0), ValueError, "reg_scale"),
    "fit reg_scale shape": (lambda g, x: GaussianMixture(2, 2).fit(x, reg_scale=torch.ones(3)), ValueError, "reg_scale"),
    # read-outs
    "log_prob wrong D": (lambda g, x: g.log_prob(torch.zeros(3, 3)), ValueError, r"\(\.\.\., n, 2\)"),
    "log_prob NaN": (lambda g, x: g.log_prob(_nan(x)), ValueError, "NaN"),
    "responsibilities batch": (lambda g, x: GaussianMixture(1, 2).fit(x.reshape(2, 40, 2)).responsibilities(torch.zeros(3, 5, 2)),
                               ValueError, "do not broadcast"),
    "score empty": (lambda g, x: g.score(x[:0]), ValueError, "at least one sample"),
    "bic empty": (lambda g, x: g.bic(x[:0]), ValueError, "at least one sample"),
    "aic empty": (lambda g, x: g.aic(x[:0]), ValueError, "at least one sample"),
    "sample 0": (lambda g, x: g.sample(0), ValueError, "n must be"),
    "sample float": (lambda g, x: g.sample(2.0), TypeError, "n must be"),
    # parameters
    "set_parameters str": (lambda g, x: g.set_parameters("a", g.means, g.covariances), TypeError, "mixing_weights"),
    "set_parameters complex": (lambda g, x: g.set_parameters(g.mixing_weights, g.means.to(torch.complex128), g.covariances),
                               TypeError, "complex"),
    "set_parameters NaN": (lambda g, x: g.set_parameters(g.mixing_weights, g.means * float("nan"), g.covariances),
                           ValueError, "means contains"),
    "set_parameters zero weights": (lambda g, x: g.set_parameters(g.mixing_weights * 0, g.means, g.covariances),
                                    ValueError, "positive sum"),
    "set_parameters not PSD": (lambda g, x: g.set_parameters(g.mixing_weights, g.means, torch.tensor(
        [[1.0, 2.0], [2.0, 1.0]], dtype=D64).expand(2, 2, 2)), ValueError, "not positive definite"),
    "from_parameters 1-d means": (lambda g, x: GaussianMixture.from_parameters(torch.ones(1), torch.zeros(2), torch.eye(2)[None]),
                                  ValueError, "means must be"),
    # GMR
    "regress in_dims None": (lambda g, x: g.regress(x[:, :1], None), TypeError, "in_dims"),
    "regress in_dims str": (lambda g, x: g.regress(x[:, :1], ["a"]), TypeError, "in_dims"),
    "regress in_dims float": (lambda g, x: g.regress(x[:, :1], [0.5]), TypeError, "in_dims"),
    "regress in_dims negative": (lambda g, x: g.regress(x[:, :1], [-1]), ValueError, "in_dims"),
    "regress in_dims all": (lambda g, x: g.regress(x, [0, 1]), ValueError, "out_dims is empty"),
    "regress out_dims bool": (lambda g, x: g.regress(x[:, :1], [0], out_dims=[True]), TypeError, "out_dims"),
    "regress x_in NaN": (lambda g, x: g.regress(_nan(x)[:, :1], [0]), ValueError, "x_in"),
    "regress x_in str": (lambda g, x: g.regress("a", [0]), TypeError, "x_in"),
    "regress x_in 1-d": (lambda g, x: g.regress(x[:, 0], [0]), ValueError, "x_in must be"),
    "regress x_in batch": (lambda g, x: GaussianMixture(1, 2).fit(x.reshape(2, 40, 2)).regress(torch.zeros(3, 4, 1), [0]),
                           ValueError, "do not broadcast"),
    # model selection
    "select str data": (lambda g, x: select_n_components("x", [1]), TypeError, "x must be"),
    "select NaN data": (lambda g, x: select_n_components(_nan(x), [1]), ValueError, "NaN"),
    "select init_labels": (lambda g, x: select_n_components(x, [1], init_labels=3), TypeError, "init_labels"),
    "select unknown option": (lambda g, x: select_n_components(x, [1], foo=1), TypeError, "foo"),
    # building blocks
    "kmeans_plusplus K > n": (lambda g, x: tp.mixture.kmeans_plusplus(x[:2], 3), ValueError, "n_clusters"),
    "kmeans_plusplus ints": (lambda g, x: tp.mixture.kmeans_plusplus(x.long(), 2), TypeError, "floating"),
    "kmeans centres": (lambda g, x: tp.mixture.kmeans(x, torch.zeros(2, 3, dtype=D64)), ValueError, "centres"),
    "kmeans n_iter": (lambda g, x: tp.mixture.kmeans(x, x[:2], -1), ValueError, "n_iter"),
    "m_step covariance_type": (lambda g, x: m_step(x, torch.full((2, 80), 0.5, dtype=D64), torch.ones(80, dtype=D64), 0.0,
                                                   "spherical"), ValueError, "covariance_type"),
    "m_step shapes": (lambda g, x: m_step(x, torch.ones(2, 5, dtype=D64), torch.ones(80, dtype=D64), 0.0), ValueError, "resp"),
    "component_log_prob shapes": (lambda g, x: tp.mixture.component_log_prob(x, torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3)),
                                  ValueError, "component_log_prob"),
}


@pytest.mark.parametrize("name", list(BAD_CALLS))
def test_bad_calls_raise_clear_errors(name):
    call, exc, match = BAD_CALLS[name]
    g, x = _fitted_gmm()
    with pytest.raises(exc, match=match):
        call(g, x)


def test_building_blocks_are_scale_invariant():
    """k-means++ at 1e30 in float32 used to fail in multinomial (squared distances overflow)."""
    from torchprim.mixture import kmeans, kmeans_plusplus

    x = two_blobs(torch.Generator().manual_seed(0), torch.float64)
    c1 = kmeans_plusplus(x, 2, generator=torch.Generator().manual_seed(1))
    for s, dtype in ((1e30, torch.float32), (1e-30, torch.float32), (1e200, torch.float64)):
        xs = (x * s).to(dtype)
        c = kmeans_plusplus(xs, 2, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(c.double() / s, c1, rtol=1e-6, atol=0)
        _, lab = kmeans(xs, c, 5)
        assert bool((lab == kmeans(x, c1, 5)[1]).all())


# ----------------------------------------------------------------------------------------------
# Validation off: torch.func and torch.compile on the per-step GMR, EM without host-syncing checks
# ----------------------------------------------------------------------------------------------


def gmr_model(gen, k=4, d=4):
    """A fitted mixture over (t, y1, y2, y3) and one SPD stiffness (3 x 3) per component."""
    mus = torch.randn(k, d, generator=gen, dtype=D64) * 3
    x = mus[torch.randint(0, k, (200,), generator=gen)] + 0.5 * torch.randn(200, d, generator=gen, dtype=D64)
    g = GaussianMixture(k, d, dtype=D64).fit(x, init_means=mus, warn_not_converged=False)
    A = torch.randn(k, 3, 3, generator=gen, dtype=D64)
    return g, 100.0 * (A @ A.mT + torch.eye(3, dtype=D64))


def test_regress_with_stiffness_is_gmr_and_the_blend(gen, one_thread):
    g, stiff = gmr_model(gen)
    q = torch.randn(6, 1, generator=gen, dtype=D64) * 3
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    m, C, K = reg.regress_with_stiffness(q)
    h, means, covs = g.conditional_mixture(q, [0], [1, 2, 3])
    m_ref, C_ref = tp.moment_match(h, means, covs.unsqueeze(-4))  # the public pieces
    torch.testing.assert_close(m, m_ref)
    torch.testing.assert_close(C, C_ref)
    assert bool((C == C.mT).all())
    torch.testing.assert_close(K, tp.blend_stiffness(h, stiff))  # K^P_t = sum_i h_i K^P_i (paper 003)
    torch.testing.assert_close(reg(q)[0], m)
    with torch.inference_mode(), tp.validate_args(False):  # the control-loop setting
        for a, b in zip(reg.regress_with_stiffness(q), (m, C, K)):
            torch.testing.assert_close(a, b)
    # stiffness per call, batched queries, and the errors
    torch.testing.assert_close(g.regressor([0], [1, 2, 3]).regress_with_stiffness(q, 2 * stiff)[2], 2 * K)
    mb, _, Kb = reg.regress_with_stiffness(q.reshape(2, 3, 1))
    torch.testing.assert_close(Kb.reshape(6, 3, 3), K)
    torch.testing.assert_close(mb.reshape(6, 3), m)
    with pytest.raises(ValueError, match="needs per-component stiffness"):
        g.regressor([0]).regress_with_stiffness(q)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, D, D\)"):
        g.regressor([0], stiffness=stiff[:3])
    bad = stiff.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="stiffness contains"):
        g.regressor([0], stiffness=bad)
    # many components and inputs (K * I > 64) take the batched triangular solve: the same result
    big = GaussianMixture.from_parameters(torch.full((12,), 1 / 12, dtype=D64), torch.randn(12, 7, generator=gen, dtype=D64),
                                          torch.eye(7, dtype=D64).expand(12, 7, 7) * 2)
    xin = torch.randn(3, 6, generator=gen, dtype=D64)
    assert not big.regressor(list(range(6)))._block
    mu_k = big.regressor(list(range(6))).conditional_mixture(xin)[1]
    torch.testing.assert_close(mu_k, big.means[:, 6].expand(3, 12).unsqueeze(-1))  # independent dims: no gain


def test_vmap_gmr_over_queries_and_over_mixtures(gen, one_thread):
    g, stiff = gmr_model(gen)
    q = torch.randn(5, 1, generator=gen, dtype=D64) * 3
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    with tp.validate_args(False):
        m, C = g.regress(q, [0])
        vm, vC = torch.func.vmap(lambda z: g.regress(z[None], [0]))(q)  # one query per call
        torch.testing.assert_close(vm[:, 0], m)
        torch.testing.assert_close(vC[:, 0], C)
        ref = reg.regress_with_stiffness(q)
        for a, b in zip(torch.func.vmap(lambda z: reg.regress_with_stiffness(z[None]))(q), ref):
            torch.testing.assert_close(a[:, 0], b)
        # a batch of mixtures' parameters against the batched mixture (batch_shape (3,))
        w = torch.rand(3, 4, generator=gen, dtype=D64) + 0.1
        mus = g.means + torch.randn(3, 4, 4, generator=gen, dtype=D64)
        covs = g.covariances * torch.rand(3, 1, 1, 1, generator=gen, dtype=D64).add(0.5)
        mb, Cb = GaussianMixture.from_parameters(w, mus, covs).regress(q, [0])
        vm, vC = torch.func.vmap(lambda a, b, c: GaussianMixture.from_parameters(a, b, c).regress(q, [0]))(w, mus, covs)
        torch.testing.assert_close(vm, mb)
        torch.testing.assert_close(vC, Cb)
        # and the log-density under vmap over datasets
        x = torch.randn(2, 7, 4, generator=gen, dtype=D64)
        torch.testing.assert_close(torch.func.vmap(g.log_prob)(x), g.log_prob(x))


def test_grad_and_jacrev_through_the_gmr_step(gen, one_thread):
    g, stiff = gmr_model(gen)
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    q = torch.tensor([[0.7]], dtype=D64)
    with tp.validate_args(False):
        J = torch.func.jacrev(lambda z: reg.regress_with_stiffness(z)[2])(q)  # dK^P_t / dt
        gm = torch.func.grad(lambda z: reg.regress_with_stiffness(z)[0].sum())(q)
    J_ref = torch.autograd.functional.jacobian(lambda z: reg.regress_with_stiffness(z)[2], q)
    torch.testing.assert_close(J, J_ref)
    z = q.clone().requires_grad_(True)
    reg.regress_with_stiffness(z)[0].sum().backward()
    torch.testing.assert_close(gm, z.grad)


@needs_dynamo
def test_compile_gmr_step_with_stiffness_fullgraph(gen, fresh_dynamo, one_thread):
    g, stiff = gmr_model(gen)
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    q = torch.tensor([[0.4]], dtype=D64)
    with tp.validate_args(False):
        step = torch.compile(lambda z: reg.regress_with_stiffness(z), fullgraph=True, backend="eager")
        for z in (q, q + 1.0):  # a second value reuses the graph
            for a, b in zip(step(z), reg.regress_with_stiffness(z)):
                torch.testing.assert_close(a, b)
        # the model's density too (the learnable mixture's forward)
        x = torch.randn(5, 4, generator=gen, dtype=D64)
        torch.testing.assert_close(torch.compile(g, fullgraph=True, backend="eager")(x), g.log_prob(x))


def test_validation_off_skips_value_checks_and_em_stays_finite(gen, one_thread):
    x, mus, *_ = three_clusters(gen, n=(40, 40, 40))
    with tp.validate_args(False):
        off = GaussianMixture(3, 2, dtype=D64).fit(x, init_means=mus, warn_not_converged=False)
    on = GaussianMixture(3, 2, dtype=D64).fit(x, init_means=mus, warn_not_converged=False)
    for a, b in ((off.mixing, on.mixing), (off.loc, on.loc), (off.scale_tril, on.scale_tril)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    # no regulariser and a constant dimension: singular covariances; validated EM jitters with a
    # warning, unvalidated EM jitters branch-free (no host sync), both finite
    xc = torch.cat([x, torch.zeros(x.shape[0], 1, dtype=D64)], -1)
    with tp.validate_args(False):
        g = GaussianMixture(3, 3, dtype=D64, reg_covar=0.0, max_iter=5).fit(xc, init_means=torch.cat(
            [mus, torch.zeros(3, 1, dtype=D64)], -1), warn_not_converged=False)
    assert bool(torch.isfinite(g.scale_tril).all()) and bool(torch.isfinite(g.log_prob(xc[:10])).all())
    # value checks run only while validating; structural ones always
    neg = torch.tensor([-0.1, 0.6, 0.5], dtype=D64)
    with pytest.raises(ValueError, match=">= 0"):
        GaussianMixture.from_parameters(neg, mus, torch.eye(2, dtype=D64).expand(3, 2, 2))
    with tp.validate_args(False):
        GaussianMixture.from_parameters(neg, mus, torch.eye(2, dtype=D64).expand(3, 2, 2))
        with pytest.raises(ValueError, match=r"\(\.\.\., n, 2\)"):
            on.log_prob(torch.zeros(3, 5, dtype=D64))
        assert bool(on.log_prob(torch.full((1, 2), float("nan"), dtype=D64)).isnan().all())  # not caught: propagates
    with pytest.raises(ValueError, match="NaN"):
        on.log_prob(torch.full((1, 2), float("nan"), dtype=D64))


# ----------------------------------------------------------------------------------------------
# Learnable mixtures
# ----------------------------------------------------------------------------------------------


def _mixture_nll(raw_loc, raw_tril, raw_logits, x):
    """The negative log-likelihood written out from the unconstrained tensors (the oracle)."""
    L = raw_tril.tril(-1) + torch.diag_embed(torch.nn.functional.softplus(raw_tril.diagonal(dim1=-2, dim2=-1), threshold=1e9))
    comp = torch.distributions.MultivariateNormal(raw_loc, scale_tril=L)
    mix = torch.distributions.MixtureSameFamily(torch.distributions.Categorical(logits=raw_logits), comp)
    return -mix.log_prob(x).mean()


def test_learnable_mixture_gradient_descent_keeps_constraints_and_matches_autograd(gen, one_thread):
    x, mus, *_ = three_clusters(gen, n=(60, 60, 60))
    g = GaussianMixture.from_parameters(torch.tensor([0.6, 0.3, 0.1], dtype=D64), mus + 1.0,
                                        torch.eye(2, dtype=D64).expand(3, 2, 2) * 2.0).learnable_()
    assert g.learnable and sorted(n for n, _ in g.named_parameters()) == [
        "loc", "parametrizations.mixing.original", "parametrizations.scale_tril.original"]
    raw = {n: p.detach().clone().requires_grad_(True) for n, p in g.named_parameters()}
    loss = -g(x).mean()
    loss.backward()
    ref = _mixture_nll(raw["loc"], raw["parametrizations.scale_tril.original"], raw["parametrizations.mixing.original"], x)
    ref.backward()
    torch.testing.assert_close(loss, ref)
    for n, p in g.named_parameters():
        torch.testing.assert_close(p.grad, raw[n].grad)
    opt = torch.optim.SGD(g.parameters(), lr=0.5)
    start = float(loss.detach())
    with tp.validate_args(False):
        for _ in range(15):
            opt.zero_grad()
            nll = -g(x).mean()
            nll.backward()
            opt.step()
            with torch.no_grad():
                assert bool((torch.linalg.eigvalsh(g.covariances) > 0).all())
                assert bool((g.mixing_weights >= 0).all()) and float(g.mixing_weights.sum()) == pytest.approx(1.0)
    assert float(nll.detach()) < start - 0.5
    with torch.no_grad():  # any step, however large, keeps a Cholesky factor and a probability vector
        for p in g.parameters():
            p.add_(50.0 * torch.randn(p.shape, generator=gen, dtype=D64))
        L = g.scale_tril
        assert bool((L.diagonal(dim1=-2, dim2=-1) > 0).all()) and bool((L.triu(1) == 0).all())
        assert bool((g.mixing_weights >= 0).all()) and float(g.mixing_weights.sum()) == pytest.approx(1.0)
        assert bool(torch.isfinite(g(x)).all())
    with pytest.raises(ValueError, match="covariance_type='full'"):
        GaussianMixture(2, 2, covariance_type="diag", learnable=True)


def test_learnable_mixture_fit_state_dict_functional_call_and_override(gen, one_thread):
    x, mus, *_ = three_clusters(gen, n=(40, 40, 40))
    g = GaussianMixture(3, 2, learnable=True).fit(x, init_means=mus, warn_not_converged=False)  # float32 -> float64
    ref = GaussianMixture(3, 2, dtype=D64).fit(x, init_means=mus, warn_not_converged=False)
    assert g.loc.dtype == D64 and isinstance(g.loc, torch.nn.Parameter)
    torch.testing.assert_close(g.log_prob(x), ref.log_prob(x))
    h = GaussianMixture(3, 2, dtype=D64, learnable=True)
    h.load_state_dict(g.state_dict())
    torch.testing.assert_close(h(x), g(x))
    torch.testing.assert_close(pickle.loads(pickle.dumps(g))(x), g(x))
    g.regress(x[:4, :1], [0])[0].sum().backward()  # GMR on a learnable mixture reaches its parameters
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in g.parameters())
    # functional_call: the unconstrained tensors of a learnable mixture, the buffers of a fixed one
    params = {n: p.detach() + 0.1 for n, p in g.named_parameters()}
    out = torch.func.functional_call(g, params, (x,))
    shifted = GaussianMixture(3, 2, dtype=D64, learnable=True)
    shifted.load_state_dict(params)
    torch.testing.assert_close(out, shifted(x))
    bufs = {"mixing": ref.mixing, "loc": ref.loc + 1.0, "scale_tril": ref.scale_tril}
    torch.testing.assert_close(torch.func.functional_call(ref, bufs, (x + 1.0,)), ref(x))
    # mixture= evaluates a given mixture (e.g. a network's output) instead of the model's own
    other = (torch.tensor([0.2, 0.3, 0.5], dtype=D64), mus, torch.eye(2, dtype=D64).expand(3, 2, 2))
    oracle = GaussianMixture.from_parameters(other[0], other[1], torch.eye(2, dtype=D64).expand(3, 2, 2))
    torch.testing.assert_close(g.log_prob(x, mixture=other), oracle.log_prob(x))
    torch.testing.assert_close(g(x, mixture=oracle.distribution()), oracle.log_prob(x))
    torch.testing.assert_close(g.responsibilities(x, mixture=other), oracle.responsibilities(x))
    torch.testing.assert_close(g.regress(x[:3, :1], [0], mixture=other)[0], oracle.regress(x[:3, :1], [0])[0])
    assert g.sample(4, torch.Generator().manual_seed(0), mixture=other).shape == (4, 2)
    with pytest.raises(ValueError, match="lower triangular"):
        g.log_prob(x, mixture=(other[0], other[1], -other[2]))
    with pytest.raises(TypeError, match="mixture must be"):
        g.log_prob(x, mixture=other[:2])
    g.learnable_(False)
    assert not g.learnable and sorted(g.state_dict()) == ["loc", "mixing", "scale_tril"]


# ----------------------------------------------------------------------------------------------
# The NumPy per-step GMR (GMR._numpy_step): the same result as the torch path, which still runs
# wherever something is differentiated, traced or transformed
# ----------------------------------------------------------------------------------------------


@pytest.fixture
def numpy_spy(monkeypatch):
    """Records, per GMR call, whether the NumPy step answered (True) or handed over to torch (False)."""
    import torchprim.mixture as M

    taken, orig = [], M.GMR._numpy_step

    def spy(self, x, s):
        out = orig(self, x, s)
        taken.append(out is not None)
        return out

    monkeypatch.setattr(M.GMR, "_numpy_step", spy)
    return taken


def _torch_path(fn, *args):
    import torchprim.mixture as M

    M._NUMPY_STEP = False
    try:
        return fn(*args)
    finally:
        M._NUMPY_STEP = True


@pytest.mark.parametrize("dtype, rtol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("in_dims, out_dims", [([0], [1, 2, 3]), ([0, 2], [1, 3])])
def test_numpy_gmr_step_equals_torch_path(gen, one_thread, numpy_spy, dtype, rtol, in_dims, out_dims):
    g, stiff = gmr_model(gen)
    g, stiff = g.to(dtype), stiff.to(dtype)
    reg = g.regressor(in_dims, out_dims, stiffness=stiff)
    i = len(in_dims)
    queries = [torch.randn(1, i, generator=gen, dtype=D64).mul(3).to(dtype) for _ in range(3)]  # one query, no batch dims
    queries.append(torch.randn(4, i, generator=gen, dtype=D64).mul(3).to(dtype))  # Q = 4
    queries.append(g.means[:1, in_dims].clone())  # at a component's centre
    for validate in (True, False):
        with tp.validate_args(validate):
            for q in queries:
                calls = [(reg.regress_with_stiffness, (q,)), (reg.regress_with_stiffness, (q, 0.5 * stiff)), (reg, (q,))]
                for fn, args in calls:
                    numpy_spy.clear()
                    fast = fn(*args)
                    assert numpy_spy == [True]
                    ref = _torch_path(fn, *args)
                    assert numpy_spy == [True, False]
                    assert len(fast) == len(ref)
                    for a, b in zip(fast, ref):
                        assert isinstance(a, torch.Tensor) and a.dtype == dtype and a.shape == b.shape
                        torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * float(b.abs().max()))
                    assert bool((fast[1] == fast[1].mT).all())  # symmetric, as the torch path
            with torch.inference_mode():  # the control-loop setting
                numpy_spy.clear()
                out = reg.regress_with_stiffness(queries[0])
                assert numpy_spy == [True]
                torch.testing.assert_close(out[2], _torch_path(reg.regress_with_stiffness, queries[0])[2], rtol=rtol, atol=0.0)
    # batched queries (..., Q, I) and a mixture batch take the torch path
    numpy_spy.clear()
    reg.regress_with_stiffness(queries[3].reshape(2, 2, i))
    assert numpy_spy == [False]


def test_numpy_gmr_step_hands_over_under_autograd_compile_vmap(gen, one_thread, numpy_spy):
    g, stiff = gmr_model(gen)
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    q = torch.tensor([[0.7]], dtype=D64)
    ref = _torch_path(reg.regress_with_stiffness, q)
    with tp.validate_args(False):
        # autograd on the query: the torch path, and the gradient flows
        z = q.clone().requires_grad_(True)
        numpy_spy.clear()
        m, C, K = reg.regress_with_stiffness(z)
        assert numpy_spy == [False] and K.grad_fn is not None
        (m.sum() + K.sum()).backward()
        assert z.grad is not None and bool(torch.isfinite(z.grad).all()) and float(z.grad.abs().sum()) > 0
        for a, b in zip((m, C, K), ref):
            torch.testing.assert_close(a.detach(), b)
        # stiffness that requires grad, given per call
        s = stiff.clone().requires_grad_(True)
        numpy_spy.clear()
        K = reg.regress_with_stiffness(q, s)[2]
        assert numpy_spy == [False]
        K.sum().backward()
        torch.testing.assert_close(s.grad, reg.conditional_mixture(q)[0][0][:, None, None].expand(4, 3, 3))  # dK/dK_i = h_i
        # a mixture whose parameters require grad: the torch path while grad is on, NumPy under no_grad
        w = g.mixing_weights.clone().requires_grad_(True)
        gl = GaussianMixture.from_parameters(w, g.means, g.covariances).regressor([0], [1, 2, 3], stiffness=stiff)
        numpy_spy.clear()
        out = gl.regress_with_stiffness(q)
        assert numpy_spy == [False] and out[0].grad_fn is not None
        out[0].sum().backward()
        assert w.grad is not None and float(w.grad.abs().sum()) > 0
        with torch.no_grad():
            numpy_spy.clear()
            out2 = gl.regress_with_stiffness(q)
            assert numpy_spy == [True]
        for a, b in zip(out2, out):
            torch.testing.assert_close(a, b.detach(), rtol=1e-12, atol=1e-12)
        # forward-mode AD: the torch path keeps the tangent
        import warnings

        import torch.autograd.forward_ad as fwAD

        with warnings.catch_warnings(), fwAD.dual_level():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch's own torch.jit.script deprecation
            numpy_spy.clear()
            mt = fwAD.unpack_dual(reg(fwAD.make_dual(q, torch.ones_like(q)))[0]).tangent
            assert numpy_spy == [False]
        torch.testing.assert_close(mt, torch.func.jacrev(lambda z: reg(z)[0])(q).reshape(1, 3))
        # torch.func: vmap, grad
        numpy_spy.clear()
        qs = torch.randn(5, 1, generator=gen, dtype=D64) * 3
        vm = torch.func.vmap(lambda z: reg.regress_with_stiffness(z[None]))(qs)
        assert not any(numpy_spy)
        for a, b in zip(vm, _torch_path(reg.regress_with_stiffness, qs)):
            torch.testing.assert_close(a[:, 0], b)
        numpy_spy.clear()
        gm = torch.func.grad(lambda z: reg.regress_with_stiffness(z)[0].sum())(q)
        assert not any(numpy_spy)
        torch.testing.assert_close(gm, torch.autograd.grad(reg.regress_with_stiffness(q.requires_grad_())[0].sum(), q)[0])


@needs_dynamo
def test_numpy_gmr_step_hands_over_under_compile(gen, fresh_dynamo, one_thread, numpy_spy):
    g, stiff = gmr_model(gen)
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    q = torch.tensor([[0.4]], dtype=D64)
    with tp.validate_args(False):
        step = torch.compile(lambda z: reg.regress_with_stiffness(z), fullgraph=True, backend="eager")
        numpy_spy.clear()
        out = step(q)
        assert numpy_spy and not any(numpy_spy)  # traced: the torch path
        for a, b in zip(out, _torch_path(reg.regress_with_stiffness, q)):
            torch.testing.assert_close(a, b)


def test_numpy_gmr_step_far_queries_as_torch_path(gen, one_thread, numpy_spy):
    g, stiff = gmr_model(gen)
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    far = torch.tensor([[1e200]], dtype=D64)
    with tp.validate_args(True):  # the far-query evaluation: finite responsibilities
        out = reg.regress_with_stiffness(far)
        assert numpy_spy[-1] is False and bool(torch.isfinite(out[2]).all())
    with tp.validate_args(False):  # every logit overflows: NaN, without NumPy's warnings (they are errors here)
        numpy_spy.clear()
        out = reg.regress_with_stiffness(far)
        assert numpy_spy == [False] and bool(torch.isnan(out[2]).all())
        bad = torch.tensor([[float("nan")]], dtype=D64)
        assert bool(torch.isnan(reg(bad)[0]).all())
        # far from every component but no overflow (responsibilities near one-hot): still NumPy, the same result
        for q in (torch.tensor([[300.0]], dtype=D64), torch.tensor([[-1e5], [0.3], [2e3]], dtype=D64)):
            numpy_spy.clear()
            out = reg.regress_with_stiffness(q)
            assert numpy_spy == [True]
            for a, b in zip(out, _torch_path(reg.regress_with_stiffness, q)):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))
        numpy_spy.clear()
        reg(torch.tensor([[0.3], [1e200]], dtype=D64))  # one far query among several: the torch path
        assert numpy_spy == [False]


def test_regressor_captures_its_stiffness(gen, one_thread):
    """The regressor copies the stiffness when it is built: an in-place edit of the caller's tensor
    afterwards changes neither the NumPy step nor the torch path (they agree)."""
    import torchprim.mixture as M

    g, stiff = gmr_model(gen)
    q = torch.randn(1, 1, generator=gen, dtype=D64)
    reg = g.regressor([0], [1, 2, 3], stiffness=stiff)
    before = reg.regress_with_stiffness(q)[2]
    with torch.no_grad():
        stiff.mul_(2.0)
    a = reg.regress_with_stiffness(q)[2]
    old, M._NUMPY_STEP = M._NUMPY_STEP, False
    try:
        b = reg.regress_with_stiffness(q)[2]
    finally:
        M._NUMPY_STEP = old
    torch.testing.assert_close(a, before)
    torch.testing.assert_close(b, before)


# ---------------------------------------------------------------------------------------------
# issue 23: members leave the batch, seedings chosen by inertia, batched model selection, kernels
# ---------------------------------------------------------------------------------------------


def _blobs(gen, n=400, k=4, d=3, spread=0.4):
    centres = torch.randn(k, d, generator=gen, dtype=D64) * 4
    lab = torch.randint(0, k, (n,), generator=gen)
    return centres[lab] + spread * torch.randn(n, d, generator=gen, dtype=D64)


@pytest.mark.parametrize("make, data, sample_dim", [
    ("gmm", lambda g: _blobs(g, 300, 3, 2), -2),
    ("tpgmm", lambda g: _blobs(g, 240, 3, 4).reshape(240, 2, 2), -3),
])
@pytest.mark.parametrize("criterion", ["bic", "aic", "loo"])
def test_batched_selection_equals_a_loop_of_fits(gen, make, data, sample_dim, criterion):
    """All candidates in one padded batch give the scores, the choice and the fits of a loop of single fits
    drawn from the same generator in the same order (k-means++ seeding, three seedings each)."""
    x = data(gen)
    if criterion == "loo":
        x = x[:30]
    cands = [1, 2, 3, 4] if criterion != "loo" else [1, 2, 3]
    cls = tp.GaussianMixture if make == "gmm" else tp.TPGMM
    shape = (x.shape[-1],) if make == "gmm" else tuple(x.shape[-2:])
    sel = cls.select_n_components(x, cands, criterion, generator=torch.Generator().manual_seed(3)) if make == "tpgmm" \
        else select_n_components(x, cands, criterion, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    ref = []
    n = x.shape[sample_dim]
    for k in cands:
        if criterion == "loo":
            keep = ~torch.eye(n, dtype=torch.bool)
            idx = keep.nonzero(as_tuple=True)[1].reshape(n, n - 1)
            sub = x[idx]  # (n, n - 1, ...) the leave-one-out subsets
            m = cls(k, *shape, dtype=D64).fit(sub, generator=g, warn_not_converged=False)
            ref.append(float(m.log_prob(x.unsqueeze(sample_dim)).squeeze(-1).sum(-1)))
        else:
            m = cls(k, *shape, dtype=D64).fit(x, generator=g, warn_not_converged=False)
            ref.append(float(m.bic(x) if criterion == "bic" else m.aic(x)))
            fitted = sel.models[sel.candidates.index(k)]
            torch.testing.assert_close(fitted.means, m.means, rtol=1e-9, atol=1e-9)
            torch.testing.assert_close(fitted.fit_result.history, m.fit_result.history, rtol=1e-10, atol=1e-10)
            assert int(fitted.fit_result.n_iter) == int(m.fit_result.n_iter)
    np.testing.assert_allclose(sel.scores.numpy(), ref, rtol=1e-9)
    assert int(sel.best) == cands[int(np.argmax(ref) if criterion == "loo" else np.argmin(ref))]
    assert (len(sel.models) == len(cands)) == (criterion != "loo")


def test_batched_selection_with_init_labels_and_a_batch_of_datasets(gen):
    """Time-bin labels (no randomness) and two datasets at once: the same as fitting each K and dataset alone."""
    x = torch.stack([_blobs(gen, 200, 3, 2), _blobs(gen, 200, 3, 2)])  # (2, 200, 2)
    sel = select_n_components(x, [2, 3, 5], "bic", init_labels=lambda k: time_bins(x[..., 0], k))
    for b in range(2):
        for c, k in enumerate([2, 3, 5]):
            m = GaussianMixture(k, 2, dtype=D64).fit(x[b], init_labels=time_bins(x[b, :, 0], k), warn_not_converged=False)
            assert float(sel.scores[c, b]) == pytest.approx(float(m.bic(x[b])), rel=1e-9)
            torch.testing.assert_close(sel.models[c].means[b], m.means, rtol=1e-9, atol=1e-9)


def test_inertia_keeps_the_seeding_with_the_smallest_inertia_after_one_lloyd_step(gen):
    """init_select="inertia": EM starts from the seeding whose within-cluster sum of squares after one
    Lloyd step is smallest (brute force: the same seedings through the public kmeans++ / kmeans)."""
    from torchprim.mixture import _standardise, kmeans, kmeans_plusplus

    x = _blobs(gen, 300, 4, 2, spread=0.8)
    R = 6
    g = GaussianMixture(4, 2, dtype=D64, n_init=R).fit(x, generator=torch.Generator().manual_seed(11))
    xs = _standardise(x, torch.ones(300, dtype=D64))[0]
    # the fit draws R x K uniforms restart-major: the public seeding of R stacked copies draws the same
    c0 = kmeans_plusplus(xs.expand(R, 300, 2), 4, generator=torch.Generator().manual_seed(11))  # (R, K, D)
    c1, lab = kmeans(xs.expand(R, 300, 2), c0, 1)
    inertia = ((xs - torch.gather(c1, 1, lab.unsqueeze(-1).expand(R, 300, 2))) ** 2).sum((-1, -2))  # (R,)
    assert int(g.fit_result.restart) == int(inertia.argmin())
    assert float(inertia.max()) > 1.05 * float(inertia.min())  # the seedings really differ


def test_likelihood_restarts_each_run_to_their_own_convergence(gen, monkeypatch):
    """init_select="likelihood": EM from every seeding, each leaving the batch at its own convergence; the
    kept one has the best final likelihood, and a restart is not dropped for lagging: restart 0 trails
    three others after 10 iterations here, then reaches the best optimum."""
    import torchprim.mixture as M

    x = _blobs(gen, 400, 5, 2, spread=1.0)
    seen = {}
    orig = M._em_loop

    def spy(*a):
        out = orig(*a)
        seen["log_lik"], seen["n_iter"], seen["conv"], seen["history"] = out[3], out[1], out[2], out[4]
        return out

    monkeypatch.setattr(M, "_em_loop", spy)
    g = GaussianMixture(5, 2, dtype=D64, n_init=8, init_select="likelihood", tol=1e-6, max_iter=1000).fit(
        x, generator=torch.Generator().manual_seed(2))
    assert seen["log_lik"].shape == (8,) and bool(seen["conv"].all())
    assert len(set(seen["n_iter"].tolist())) > 1  # they left the batch at different iterations
    assert int(g.fit_result.restart) == int(seen["log_lik"].argmax())
    assert float(seen["log_lik"][0]) == pytest.approx(float(seen["log_lik"].max()), abs=1e-4)  # 0 reaches the best optimum (tol 1e-6 per sample)
    early = seen["history"][:, 10]  # mean log-likelihood after 10 iterations
    assert int((early > early[0]).sum()) >= 3  # restart 0 was behind 3 of the other 7 then
    assert float(seen["log_lik"].max() - seen["log_lik"].min()) > 1.0  # the restarts end in different optima


def test_differentiable_fit_with_members_leaving_equals_single_fits(gen):
    """differentiable=True through the loop whose members leave at different iterations: the gradient of a
    loss on the batched fit equals the sum of the single fits' gradients."""
    xs = torch.stack([_blobs(gen, 120, 2, 2, spread=0.2), _blobs(gen, 120, 2, 2, spread=1.5)]).requires_grad_(True)
    init = xs[:, :2].detach()
    kw = dict(dtype=D64, tol=1e-6, max_iter=200)
    g = GaussianMixture(2, 2, **kw).fit(xs, init_means=init, differentiable=True, warn_not_converged=False)
    assert g.fit_result.n_iter[0] != g.fit_result.n_iter[1]
    (grad,) = torch.autograd.grad((g.means ** 2).sum() + g.covariances.sum(), xs)
    for b in range(2):
        xb = xs[b].detach().requires_grad_(True)
        one = GaussianMixture(2, 2, **kw).fit(xb, init_means=init[b], differentiable=True, warn_not_converged=False)
        (gb,) = torch.autograd.grad((one.means ** 2).sum() + one.covariances.sum(), xb)
        torch.testing.assert_close(grad[b], gb, rtol=1e-9, atol=1e-12)


def test_public_kmeans_gradient_is_that_of_the_cluster_means(gen):
    """kmeans under autograd runs the torch code (the compiled kernels carry no gradient): d centre_k / d x_j
    is 1 / n_k for the samples assigned to k."""
    from torchprim.mixture import kmeans

    x = _blobs(gen, 100, 3, 2).requires_grad_(True)
    c, lab = kmeans(x, x[:3].detach(), 5)
    (g,) = torch.autograd.grad(c.sum(), x)
    counts = torch.bincount(lab, minlength=3).to(D64)
    torch.testing.assert_close(g, (1.0 / counts[lab]).unsqueeze(-1).expand(100, 2), rtol=1e-12, atol=1e-14)


def test_inverse_cdf_never_picks_a_zero_weight_sample():
    """u total rounding up to total (float32) lands on the last sample of positive weight, as the kernel's."""
    from torchprim.mixture import _inverse_cdf

    p = torch.tensor([[1.0, 2.0, 3.0, 0.0]], dtype=torch.float32)
    u = torch.tensor([1.0 - 2.0 ** -26], dtype=torch.float64)
    assert int(_inverse_cdf(p, u)) == 2
    assert int(_inverse_cdf(p, torch.tensor([0.0], dtype=torch.float64))) == 0
    assert int(_inverse_cdf(torch.zeros(1, 4), torch.tensor([0.6], dtype=torch.float64))) == 2  # all zero: uniform


def test_converged_members_leave_the_batch_with_their_own_iterations(gen):
    """Datasets that converge at different iterations: each keeps its own n_iter / history (= its lone fit),
    and the batched history is held at the last value after it converged."""
    xs = torch.stack([_blobs(gen, 200, 2, 2, spread=0.2), _blobs(gen, 200, 2, 2, spread=2.5)])
    init = xs[:, :2]
    g = GaussianMixture(2, 2, dtype=D64, tol=1e-7, max_iter=500).fit(xs, init_means=init, warn_not_converged=False)
    iters = g.fit_result.n_iter.tolist()
    assert iters[0] != iters[1]
    for b in range(2):
        one = GaussianMixture(2, 2, dtype=D64, tol=1e-7, max_iter=500).fit(xs[b], init_means=init[b],
                                                                           warn_not_converged=False)
        assert int(one.fit_result.n_iter) == iters[b]
        h = one.fit_result.history
        torch.testing.assert_close(g.fit_result.history[b, :h.shape[-1]], h, rtol=1e-12, atol=1e-12)
        assert bool((g.fit_result.history[b, h.shape[-1]:] == h[-1]).all())


def test_m_step_padding_components_are_inert(gen):
    """valid=False components: weight 0, mean 0, factor I, never re-seeded; the others as the unpadded step."""
    x = torch.randn(50, 2, generator=gen, dtype=D64)
    resp = torch.softmax(torch.randn(3, 50, generator=gen, dtype=D64), 0)
    ll = torch.randn(50, generator=gen, dtype=D64)
    dc = torch.eye(2, dtype=D64)
    w, mu, L, _ = m_step(x, resp, torch.ones(50, dtype=D64), 1e-3, "full", ll, dc)
    rp = torch.cat([resp, torch.zeros(2, 50, dtype=D64)])
    valid = torch.tensor([True, True, True, False, False])
    wp, mup, Lp, n_empty = m_step(x, rp, torch.ones(50, dtype=D64), 1e-3, "full", ll, dc, valid=valid)
    torch.testing.assert_close(wp[:3], w)
    torch.testing.assert_close(mup[:3], mu)
    torch.testing.assert_close(Lp[:3], L)
    assert bool((wp[3:] == 0).all()) and bool((mup[3:] == 0).all())
    torch.testing.assert_close(Lp[3:], torch.eye(2, dtype=D64).expand(2, 2, 2))
    assert int(n_empty) == 0
    with pytest.raises(ValueError, match="valid"):
        m_step(x, rp, torch.ones(50, dtype=D64), 1e-3, "full", ll, dc, valid=valid[:4])


def test_normalise_log_matches_logsumexp_and_softmax(gen):
    from torchprim.mixture import _normalise_log

    logp = torch.randn(4, 6, 30, generator=gen, dtype=D64) * 300  # terms far below exp's range
    logp[0, :, 0] = -math.inf  # a sample no component explains
    logp[1, 2:, :] = -math.inf  # padding
    ll, resp = _normalise_log(logp)
    ref = torch.logsumexp(logp, -2)
    ok = torch.isfinite(ref)
    torch.testing.assert_close(ll[ok], ref[ok], rtol=1e-13, atol=0.0)
    torch.testing.assert_close(resp.transpose(-1, -2)[ok], torch.softmax(logp, -2).transpose(-1, -2)[ok],
                               rtol=1e-13, atol=1e-300)
    # no term: log(K tiny) and uniform posteriors instead of -inf and NaN (the exp floor)
    assert float(ll[0, 0]) == pytest.approx(math.log(6 * torch.finfo(D64).tiny))
    torch.testing.assert_close(resp[0, :, 0], torch.full((6,), 1 / 6, dtype=D64))
    assert bool((resp[1, 2:] <= 3e-308).all())
    buf = torch.empty_like(logp)
    valid = torch.ones(4, 6, dtype=torch.bool)
    valid[1, 2:] = False
    ll2, resp2 = _normalise_log(logp, buf, valid)
    assert torch.equal(ll2, ll) and resp2.data_ptr() == buf.data_ptr()
    assert bool((resp2[1, 2:] == 0).all())  # padding masked: exactly no mass


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_seeding_and_lloyd_equal_the_torch_path(gen, monkeypatch, dtype):
    """The numba k-means++ / Lloyd kernels against the torch code on the same uniforms: the same picks and
    labels, centres to rounding (distances: direct differences vs the |x|^2 - 2 x.c + |c|^2 product)."""
    import torchprim.mixture as M

    x = _blobs(gen, 500, 5, 3).to(dtype).expand(2, 500, 3).contiguous()
    x[1] = x[1].flip(0)
    sw = torch.rand(2, 500, generator=gen, dtype=dtype) + 0.5
    xs = M._unit_box(x)[0]
    assert M._kmeans_kernels(xs) is not None
    picks = M._seed_plusplus(xs, sw, 5, 3, torch.Generator().manual_seed(4))
    cs = torch.gather(xs, 1, picks.permute(1, 0, 2).reshape(2, 15, 1).expand(2, 15, 3)).reshape(2, 3, 5, 3)
    c1, l1, d1 = M._lloyd(xs, sw, cs, 10)
    monkeypatch.setattr(M, "_KMEANS_KERNELS", False)
    assert M._kmeans_kernels(xs) is None
    assert torch.equal(M._seed_plusplus(xs, sw, 5, 3, torch.Generator().manual_seed(4)), picks)
    c2, l2, d2 = M._lloyd(xs, sw, cs, 10)
    assert torch.equal(l1, l2)
    tol = dict(rtol=1e-5, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(c1, c2, **tol)
    torch.testing.assert_close(d1, d2, **tol)


def test_em_with_defaults_reaches_scikit_learns_likelihood(gen):
    """Default arguments (three seedings, the smallest inertia kept) against scikit-learn's defaults."""
    sk = pytest.importorskip("sklearn.mixture")
    for d in (4, 12):
        x = _blobs(gen, 1500, 5, d, spread=0.6)
        ours = GaussianMixture(5, d, dtype=D64).fit(x, generator=torch.Generator().manual_seed(0))
        theirs = sk.GaussianMixture(5, random_state=0).fit(x.numpy())
        assert float(ours.score(x)) >= theirs.score(x.numpy()) - 1e-6


def test_selection_split_into_groups_by_memory_equals_one_batch(gen, monkeypatch):
    """Candidates whose covariance-sized arrays would exceed the group budget run group after group, in
    order: the same draws, scores and fits as one batch."""
    import torchprim.mixture as M

    x = _blobs(gen, 200, 3, 2)
    one = select_n_components(x, [1, 2, 3, 4], "bic", generator=torch.Generator().manual_seed(8))
    assert M._share_batch([(0, 1, None, 1), (1, 4, None, 1)], 2 * 2)  # small: padding does not matter
    assert not M._share_batch([(0, 1, None, 400), (1, 4, None, 400)], 300 * 300)  # large: padding 1.6x the work
    monkeypatch.setattr(M, "_SMALL_ELEMENTS", 0)
    monkeypatch.setattr(M, "_GROUP_ELEMENTS", 1)  # every candidate alone
    calls = []
    orig = M._em_group
    monkeypatch.setattr(M, "_em_group", lambda group, *a, **k: calls.append(len(group)) or orig(group, *a, **k))
    split = select_n_components(x, [1, 2, 3, 4], "bic", generator=torch.Generator().manual_seed(8))
    assert calls == [1, 1, 1, 1]
    torch.testing.assert_close(split.scores, one.scores, rtol=1e-12, atol=0.0)
    for a, b in zip(split.models, one.models):
        torch.testing.assert_close(a.means, b.means, rtol=1e-12, atol=1e-12)
