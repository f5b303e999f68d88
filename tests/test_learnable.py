"""Learnable models (torchprim._learnable, GaussianState.learnable_) and the ``weights=`` read-outs.

Oracles: the parametrisation written out by hand, dense ``torch.distributions`` likelihoods,
the model's own read-outs (``weights=(model.mean, model.scale_tril)`` is the default read-out),
loops over batch members, and ``gradcheck``.
"""

from __future__ import annotations

import copy
import pickle

import pytest
import torch
from torch.distributions import MultivariateNormal, Normal

import torchprim as tp
from torchprim._learnable import LowerCholesky, Simplex, is_learnable, make_fixed, make_learnable

D64 = torch.float64


def walks(gen, b, t, d):
    return torch.randn(b, t, d, generator=gen, dtype=D64).cumsum(1) * 0.1


@pytest.fixture
def data(gen):
    Y = walks(gen, 10, 25, 2)
    return Y, torch.linspace(0, 1, 25, dtype=D64)


@pytest.fixture
def pair(data):
    """The same fit as a plain and as a learnable ProMP."""
    Y, _ = data
    return tp.ProMP(2, 5, dtype=D64).fit(Y), tp.ProMP(2, 5, dtype=D64, learnable=True).fit(Y)


def _plain_tril(X):
    """The LowerCholesky map written out by hand."""
    d = X.diagonal(dim1=-2, dim2=-1)
    return torch.tril(X, -1) + torch.diag_embed(torch.log1p(torch.exp(d)))


# ---------------------------------------------------------------------------------------- parametrisations


def test_lower_cholesky_maps_anything_to_a_factor_and_inverts_exactly(gen):
    X = torch.randn(3, 6, 6, generator=gen, dtype=D64) * 5
    L = LowerCholesky()(X)
    torch.testing.assert_close(L, _plain_tril(X))
    assert torch.equal(L, L.tril()) and (L.diagonal(dim1=-2, dim2=-1) > 0).all()
    A = torch.randn(3, 6, 6, generator=gen, dtype=D64)
    C = torch.linalg.cholesky(A @ A.mT + 1e-3 * torch.eye(6, dtype=D64))
    C[0, 0, 0] = 40.0  # beyond torch's softplus cut-off (20): the inverse stays exact there too
    torch.testing.assert_close(LowerCholesky()(LowerCholesky().right_inverse(C)), C, rtol=1e-14, atol=1e-15)
    with pytest.raises(ValueError, match="positive diagonal"):
        LowerCholesky().right_inverse(-C)


def test_simplex_round_trip(gen):
    p = torch.softmax(torch.randn(4, 5, generator=gen, dtype=D64), -1)
    torch.testing.assert_close(Simplex()(Simplex().right_inverse(p)), p, rtol=1e-14, atol=0)
    with pytest.raises(ValueError, match=">= 0"):
        Simplex().right_inverse(-p)


def test_make_learnable_names_and_errors():
    m = tp.ProMP(2, 3, dtype=D64)
    with pytest.raises(ValueError, match="no tensor 'nope'.*mean"):
        make_learnable(m, free=("nope",))
    with pytest.raises(ValueError, match="both free and tril"):
        make_learnable(m, free=("mean",), tril=("mean",))
    with pytest.raises(TypeError, match="learnable"):
        tp.ProMP(2, 3, learnable=1)
    make_learnable(m, free=("mean",), tril=("scale_tril",))
    make_learnable(m, free=("mean",))  # idempotent
    with pytest.raises(ValueError, match="already learnable as free"):
        make_learnable(m, tril=("mean",))
    assert is_learnable(m) and m.learnable and {n for n, _ in m.named_parameters()} == {
        "mean", "parametrizations.scale_tril.original"}
    torch.testing.assert_close(m.scale_tril, torch.eye(6, dtype=D64), rtol=1e-14, atol=1e-15)
    make_fixed(m)
    assert type(m) is tp.ProMP and not m.learnable and not list(m.parameters())
    assert set(m._buffers) == {"mean", "scale_tril", "noise_var"}


# ---------------------------------------------------------------------------------------- the learnable ProMP


def test_fit_on_learnable_equals_plain_fit_and_keeps_parameter_identity(pair, data):
    p, q = pair
    Y, z = data
    mean_param = q.mean
    q.fit(Y[:8])  # a refit assigns through right_inverse / into the existing parameter
    assert q.mean is mean_param and isinstance(q.mean, torch.nn.Parameter)
    p8 = tp.ProMP(2, 5, dtype=D64).fit(Y[:8])
    torch.testing.assert_close(q.mean, p8.mean, rtol=0, atol=0)
    torch.testing.assert_close(q.scale_tril, p8.scale_tril, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(q.log_prob(Y, z), p8.log_prob(Y, z), rtol=1e-12, atol=1e-10)


def test_covariance_stays_positive_definite_under_a_huge_learning_rate(pair, data):
    _, q = pair
    Y, z = data
    opt = torch.optim.SGD(q.parameters(), lr=1e4)
    gen = torch.Generator().manual_seed(3)
    for _ in range(5):
        opt.zero_grad()
        # a loss with large, arbitrary gradients on every entry of the raw factor
        direction = torch.randn(q.scale_tril.shape, generator=gen, dtype=D64)
        (q.covariance * direction).sum().backward()
        opt.step()
        L = q.scale_tril.detach()
        assert torch.isfinite(L).all() and torch.equal(L, L.tril())
        # softplus > 0 in exact arithmetic; a step of 1e4 may underflow a diagonal entry to 0 (semi-definite)
        assert (L.diagonal() >= 0).all()
        assert torch.linalg.eigvalsh(q.covariance.detach()).min() >= -1e-12 * L.abs().max() ** 2
    q = tp.ProMP(2, 5, dtype=D64, learnable=True).fit(Y)
    opt = torch.optim.Adam(q.parameters(), lr=10.0)  # and the likelihood itself, from a fresh fit
    for _ in range(5):
        opt.zero_grad()
        (-q.log_prob(Y, z).mean()).backward()
        opt.step()
        assert (q.scale_tril.diagonal() > 0).all() and torch.isfinite(q.scale_tril).all()


def test_nll_gradient_equals_autograd_through_a_plain_computation(pair, data):
    p, q = pair
    Y, z = data
    (-q.log_prob(Y, z).sum()).backward()
    raw = q.parametrizations.scale_tril.original
    # the same likelihood by hand: dense MVN over vec(Y), the factor from the raw matrix
    m = q.mean.detach().clone().requires_grad_(True)
    X = raw.detach().clone().requires_grad_(True)
    L = _plain_tril(X)
    H = p.features(z)  # (T*D, D*N)
    cov = H @ L @ L.T @ H.T + torch.diag(p.noise_var.repeat(z.shape[0]))
    (-MultivariateNormal(H @ m, cov).log_prob(Y.flatten(-2)).sum()).backward()
    torch.testing.assert_close(q.mean.grad, m.grad, rtol=1e-7, atol=1e-8)
    torch.testing.assert_close(raw.grad, X.grad, rtol=1e-7, atol=1e-8)


def test_conditioned_copy_is_plain_equal_and_passes_gradients(pair, data):
    p, q = pair
    Y, z = data
    zo, yo = torch.tensor([0.3, 0.7], dtype=D64), Y[:3, [7, 17]]  # (3, 2, 2)
    post_q, post_p = q.condition(zo, yo, noise=1e-3), p.condition(zo, yo, noise=1e-3)
    assert type(post_q) is tp.ProMP and not post_q.learnable and not list(post_q.parameters())
    torch.testing.assert_close(post_q.mean, post_p.mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(post_q.covariance, post_p.covariance, rtol=1e-10, atol=1e-12)
    post_q.marginal(z).log_prob(Y[:3, :, None].expand(3, 25, 3, 2)[:, :, 0]).sum().backward()
    # the same through a plain model whose state is a function of leaf tensors
    m = q.mean.detach().clone().requires_grad_(True)
    X = q.parametrizations.scale_tril.original.detach().clone().requires_grad_(True)
    ref = p._shallow_copy(mean=m, scale_tril=_plain_tril(X))
    ref.condition(zo, yo, noise=1e-3).marginal(z).log_prob(Y[:3, :, None].expand(3, 25, 3, 2)[:, :, 0]).sum().backward()
    torch.testing.assert_close(q.mean.grad, m.grad, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(q.parametrizations.scale_tril.original.grad, X.grad, rtol=1e-8, atol=1e-9)


def test_state_dict_to_pickle_deepcopy(pair, data):
    _, q = pair
    Y, z = data
    ref = q.log_prob(Y, z)
    fresh = tp.ProMP(2, 5, dtype=D64).learnable_()
    fresh.load_state_dict(q.state_dict())
    assert torch.equal(fresh.log_prob(Y, z), ref)
    for other in (pickle.loads(pickle.dumps(q)), copy.deepcopy(q)):
        assert other.learnable and type(other).__name__ == type(q).__name__
        assert torch.equal(other.parametrizations.scale_tril.original, q.parametrizations.scale_tril.original)
        assert torch.equal(other.log_prob(Y, z), ref)
    q32 = copy.deepcopy(q).to(torch.float32)
    assert all(t.dtype == torch.float32 for t in q32.parameters())
    torch.testing.assert_close(q32.log_prob(Y.float(), z.float()).double(), ref, rtol=1e-3, atol=1e-2)
    fixed = copy.deepcopy(q).learnable_(False)
    torch.testing.assert_close(fixed.log_prob(Y, z), ref, rtol=1e-13, atol=1e-12)


def test_interaction_promp_learnable(gen):
    H, R = walks(gen, 8, 20, 2), walks(gen, 8, 20, 3)
    plain = tp.InteractionProMP(2, 3, 4).fit(H, R, dt=0.01)
    ip = tp.InteractionProMP(2, 3, 4, learnable=True).fit(H, R, dt=0.01)
    zo = torch.tensor([0.2, 0.4], dtype=D64)
    post = ip.condition(zo, H[0, [4, 8]])
    assert type(post) is tp.InteractionProMP
    torch.testing.assert_close(post.mean, plain.condition(zo, H[0, [4, 8]]).mean, rtol=1e-12, atol=1e-12)
    z = torch.linspace(0, 1, 6, dtype=D64)
    post.mean_trajectory(z).sum().backward()
    assert ip.mean.grad.abs().sum() > 0 and ip.parametrizations.scale_tril.original.grad.abs().sum() > 0
    torch.testing.assert_close(ip(z), plain.mean_trajectory(z), rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------- weights= read-outs


def test_weights_tuple_and_mvn_equal_the_default_readout(pair, data):
    p, _ = pair
    Y, z = data
    own = (p.mean, p.scale_tril)
    mvn = MultivariateNormal(p.mean, scale_tril=p.scale_tril)
    ref = p.marginal(z, with_velocity=True, phase_speed=2.0)
    for w in (own, mvn):
        m = p.marginal(z, weights=w, with_velocity=True, phase_speed=2.0)
        torch.testing.assert_close(m.mean, ref.mean, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(m.covariance_matrix, ref.covariance_matrix, rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(p.log_prob(Y, z, weights=w), p.log_prob(Y, z), rtol=1e-12, atol=1e-10)
        torch.testing.assert_close(p.mean_trajectory(z, weights=w), p.mean_trajectory(z), rtol=0, atol=0)
        s = p.sample(3, z, weights=w, generator=torch.Generator().manual_seed(5))
        torch.testing.assert_close(s, p.sample(3, z, generator=torch.Generator().manual_seed(5)), rtol=0, atol=0)
    torch.testing.assert_close(p(z, [1], weights=own), p.mean_trajectory(z, [1]), rtol=0, atol=0)


def test_point_weights_closed_forms(pair, data, gen):
    p, _ = pair
    Y, z = data
    w = torch.randn(4, p.n_weights, generator=gen, dtype=D64)
    H = p.features(z)  # (T*D, D*N)
    traj = (H @ w.unsqueeze(-1)).squeeze(-1).reshape(4, 25, 2)  # (4, T, D)
    torch.testing.assert_close(p.mean_trajectory(z, weights=w), traj, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(p(z, weights=w), traj, rtol=1e-12, atol=1e-13)
    m = p.marginal(z, weights=w)
    assert m.batch_shape == (4, 25)
    torch.testing.assert_close(m.mean, traj)
    torch.testing.assert_close(m.covariance_matrix, torch.diag(p.noise_var).expand(4, 25, 2, 2))
    ref = Normal(traj, p.noise_var.sqrt()).log_prob(Y[:4]).sum((-2, -1))
    torch.testing.assert_close(p.log_prob(Y[:4], z, weights=w), ref, rtol=1e-12, atol=1e-10)
    s = p.sample(2, z, weights=w)
    torch.testing.assert_close(s, traj.expand(2, 4, 25, 2))
    with pytest.raises(ValueError, match="point weights"):
        p.marginal(z, weights=w, include_noise=False)
    with pytest.raises(ValueError, match=r"\(\.\.\., 10\)"):
        p.mean_trajectory(z, weights=w[:, :3])
    with pytest.raises(TypeError, match="MultivariateNormal"):
        p.mean_trajectory(z, weights="w")
    with pytest.raises(ValueError, match="event"):
        p.marginal(z, weights=MultivariateNormal(torch.zeros(3, dtype=D64), torch.eye(3, dtype=D64)))


def test_batched_weight_distributions_equal_a_loop(pair, data, gen):
    p, _ = pair
    Y, z = data
    A = torch.randn(3, p.n_weights, p.n_weights, generator=gen, dtype=D64) * 0.3
    L = torch.linalg.cholesky(A @ A.mT + 0.1 * torch.eye(p.n_weights, dtype=D64))  # (3, n, n)
    mean = torch.randn(3, p.n_weights, generator=gen, dtype=D64)
    marg = p.marginal(z, weights=(mean, L))
    lp = p.log_prob(Y[:3], z, weights=(mean, L))
    lp_all = p.log_prob(Y[:, None], z, weights=(mean, L))  # (10, 3): every trajectory under every member
    for i in range(3):
        one = p._shallow_copy(mean=mean[i], scale_tril=L[i])
        torch.testing.assert_close(marg.covariance_matrix[i], one.marginal(z).covariance_matrix, rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(lp[i], one.log_prob(Y[i], z), rtol=1e-12, atol=1e-10)
        torch.testing.assert_close(lp_all[:, i], one.log_prob(Y, z), rtol=1e-12, atol=1e-10)


def test_weights_gradcheck(pair):
    p, _ = pair
    p = tp.ProMP(2, 3, dtype=D64)._shallow_copy(noise_var=torch.tensor([0.05, 0.1], dtype=D64))
    z = torch.linspace(0, 1, 5, dtype=D64)
    Y = torch.linspace(-1, 1, 10, dtype=D64).reshape(5, 2)
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(2, 6, generator=gen, dtype=D64, requires_grad=True)
    X = torch.randn(2, 6, 6, generator=gen, dtype=D64).mul(0.3).requires_grad_(True)
    lc = LowerCholesky()
    assert torch.autograd.gradcheck(lambda a, b: p.log_prob(Y, z, weights=(a, lc(b))), (m, X), fast_mode=True)
    assert torch.autograd.gradcheck(lambda a, b: p.marginal(z, weights=(a, lc(b))).covariance_matrix, (m, X),
                                    fast_mode=True)


def test_interaction_weights(gen):
    H, R = walks(gen, 8, 20, 2), walks(gen, 8, 20, 3)
    ip = tp.InteractionProMP(2, 3, 4).fit(H, R, dt=0.01)
    z = torch.linspace(0, 1, 6, dtype=D64)
    for agent in ("observed", "controlled"):
        ref = ip.marginal(z, agent)
        m = ip.marginal(z, agent, weights=(ip.mean, ip.scale_tril))
        torch.testing.assert_close(m.covariance_matrix, ref.covariance_matrix, rtol=1e-11, atol=1e-13)
        w = torch.randn(3, ip.n_weights, generator=gen, dtype=D64)
        one = ip.agent(agent)
        sl = slice(0, 8) if agent == "observed" else slice(8, None)
        torch.testing.assert_close(ip.mean_trajectory(z, agent, weights=w), one.mean_trajectory(z, weights=w[:, sl]))
        torch.testing.assert_close(ip(z, agent, weights=w), one.mean_trajectory(z, weights=w[:, sl]))
