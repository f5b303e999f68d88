"""ProMP against NumPy least squares, a dense joint-Gaussian oracle, Monte Carlo and gradcheck."""

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

import torchprim as tp
from torchprim.basis import GaussianBasis
from conftest import needs_dynamo

D64 = torch.float64


def make_demos(gen, n_demos=30, T=60, D=2, N=8, noise=1e-3):
    """Demos from a known weight Gaussian: y = Phi w + eps."""
    basis = GaussianBasis(N, dtype=D64)
    z = torch.linspace(0, 1, T, dtype=D64)
    phi = basis(z)  # (T, N)
    mu = torch.randn(D * N, generator=gen, dtype=D64)
    A = torch.randn(D * N, D * N, generator=gen, dtype=D64) * 0.3
    W = mu + torch.randn(n_demos, D * N, generator=gen, dtype=D64) @ A.T  # (B, D*N)
    Y = torch.einsum("tn,bdn->btd", phi, W.view(n_demos, D, N))
    Y = Y + noise * torch.randn(Y.shape, generator=gen, dtype=D64)
    return Y, W, phi


@pytest.fixture
def fitted(gen):
    Y, W, phi = make_demos(gen)
    return tp.ProMP(2, 8, dtype=D64).fit(Y), Y, W, phi


def test_fit_matches_numpy_ridge_least_squares(fitted):
    p, Y, _, phi = fitted
    P = phi.numpy()
    Wref = np.stack([np.linalg.solve(P.T @ P + p.ridge * np.eye(8), P.T @ y).T.reshape(-1) for y in Y.numpy()])
    np.testing.assert_allclose(p.demo_weights(Y).numpy(), Wref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(p.mean.numpy(), Wref.mean(0), rtol=1e-8, atol=1e-10)
    S = np.cov(Wref.T)
    cov_ref = S + p.cov_reg * np.diag(S).mean() * np.eye(16)  # cov_reg is relative to the weights' variance
    np.testing.assert_allclose(p.covariance.numpy(), cov_ref, rtol=1e-7, atol=1e-10)
    resid = Y.numpy() - np.einsum("tn,bdn->btd", P, Wref.reshape(-1, 2, 8))
    np.testing.assert_allclose(p.noise_var.numpy(), (resid**2).mean((0, 1)), rtol=1e-6)


def test_marginal_blocks_equal_dense_construction(fitted):
    p, *_ = fitted
    z = torch.linspace(0, 1, 7, dtype=D64)
    H = p.features(z, with_velocity=True, phase_speed=0.5)  # (T*2D, D*N) dense
    full = H @ p.covariance @ H.T
    m = p.marginal(z, with_velocity=True, phase_speed=0.5, include_noise=False)
    for t in range(7):
        blk = full[4 * t : 4 * t + 4, 4 * t : 4 * t + 4]
        torch.testing.assert_close(m.covariance_matrix[t], blk)
        torch.testing.assert_close(m.mean[t], (H @ p.mean)[4 * t : 4 * t + 4])
    torch.testing.assert_close(p.mean_trajectory(z, with_velocity=True, phase_speed=0.5), m.mean)


def test_marginal_matches_monte_carlo(fitted, gen):
    p, *_ = fitted
    p.noise_var = torch.tensor([0.05, 0.2], dtype=D64)  # large enough that the noise terms are tested
    z = torch.linspace(0, 1, 5, dtype=D64)
    s = p.sample(40_000, z, include_noise=True, generator=gen)  # (n, T, D)
    m = p.marginal(z)
    torch.testing.assert_close(s.mean(0), m.mean, atol=0.03, rtol=0)
    for t in range(5):
        emp = torch.cov(s[:, t].T)
        torch.testing.assert_close(emp, m.covariance_matrix[t], atol=0.05 * float(m.covariance_matrix[t].abs().max()), rtol=0)


def test_noisy_velocity_subset_marginal_equals_dense_kronecker_construction(fitted):
    """Independent of ``features``: H = kron(I_D, Phi) rows picked by hand, noise on positions only."""
    p, *_ = fitted
    p.noise_var = torch.tensor([0.05, 0.2], dtype=D64)
    z = torch.linspace(0, 1, 4, dtype=D64)
    speed = 0.7
    phi = p.basis(z).numpy()  # (T, N)
    dphi = p.basis.derivative(z).numpy() * speed
    S = p.covariance.numpy()
    m = p.marginal(z, dofs=[1], with_velocity=True, phase_speed=speed)
    for t in range(4):
        Ht = np.zeros((2, 16))
        Ht[0, 8:] = phi[t]  # position of DoF 1 (DoF-major weights)
        Ht[1, 8:] = dphi[t]  # velocity of DoF 1
        ref = Ht @ S @ Ht.T + np.diag([0.2, 0.0])
        np.testing.assert_allclose(m.covariance_matrix[t].numpy(), ref, rtol=1e-10)
        np.testing.assert_allclose(m.mean[t].numpy(), Ht @ p.mean.numpy(), rtol=1e-10)
    # samples with noise: position variance includes sigma_y^2, velocity variance does not
    s = p.sample(40_000, z, dofs=[1], with_velocity=True, phase_speed=speed, include_noise=True,
                 generator=torch.Generator().manual_seed(3))
    emp = s.var(0)
    torch.testing.assert_close(emp, m.variance, rtol=0.05, atol=0)


def test_batched_read_outs_equal_loops(fitted, gen):
    """Batched z, phase speeds, noise and priors against per-member calls."""
    p, *_ = fitted
    zb = torch.rand(3, 6, generator=gen, dtype=D64)
    speeds = torch.tensor([0.5, 1.0, 2.0], dtype=D64)
    mb = p.mean_trajectory(zb, with_velocity=True, phase_speed=speeds)
    for i in range(3):
        torch.testing.assert_close(mb[i], p.mean_trajectory(zb[i], with_velocity=True, phase_speed=float(speeds[i])))
    shared = p.marginal(zb[0], with_velocity=True, phase_speed=speeds)  # one z, three speeds
    assert shared.batch_shape == (3, 6)
    torch.testing.assert_close(shared.mean[2], p.mean_trajectory(zb[0], with_velocity=True, phase_speed=2.0))
    s = p.sample(4, zb, generator=gen)
    assert s.shape == (4, 3, 6, 2)
    # batched z_obs and per-member noise
    z_obs = torch.rand(3, 2, generator=gen, dtype=D64)
    y = torch.randn(3, 2, 2, generator=gen, dtype=D64)
    noise = torch.rand(3, 2, 2, generator=gen, dtype=D64) * 1e-2 + 1e-3
    post = p.condition(z_obs, y, noise=noise)
    z = torch.linspace(0, 1, 5, dtype=D64)
    for i in range(3):
        single = p.condition(z_obs[i], y[i], noise=noise[i])
        torch.testing.assert_close(post.mean[i], single.mean)
        torch.testing.assert_close(post.covariance[i], single.covariance)
        # a batched prior read out with batched z equals the per-member read-out
        torch.testing.assert_close(post.marginal(zb).mean[i], single.marginal(zb[i]).mean)
    traj = torch.randn(3, 6, 2, generator=gen, dtype=D64)
    lp = post.log_prob(traj, zb)
    for i in range(3):
        single = p.condition(z_obs[i], y[i], noise=noise[i])
        torch.testing.assert_close(lp[i], single.log_prob(traj[i], zb[i]))


def test_condition_matches_dense_numpy_oracle(fitted):
    p, *_ = fitted
    z_obs = torch.tensor([0.2, 0.7], dtype=D64)
    y_obs = torch.tensor([[0.5], [-0.3]], dtype=D64)
    post = p.condition(z_obs, y_obs, noise=1e-3, dofs=[1])
    H = p.features(z_obs, [1]).numpy()  # (2, 16)
    mu, S = p.mean.numpy(), p.covariance.numpy()
    Syy = H @ S @ H.T + 1e-3 * np.eye(2)
    gain = S @ H.T @ np.linalg.inv(Syy)
    np.testing.assert_allclose(post.mean.numpy(), mu + gain @ (y_obs.numpy().ravel() - H @ mu), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(post.covariance.numpy(), S - gain @ H @ S, rtol=1e-6, atol=1e-10)


def test_via_point_with_tiny_noise_is_passed_through(fitted):
    p, *_ = fitted
    z_obs = torch.tensor([0.4], dtype=D64)
    y_obs = torch.tensor([[1.5, -2.0]], dtype=D64)
    post = p.condition(z_obs, y_obs, noise=1e-10)
    torch.testing.assert_close(post.mean_trajectory(z_obs), y_obs, atol=1e-7, rtol=0)
    var = post.marginal(z_obs, include_noise=False).covariance_matrix.diagonal(dim1=-2, dim2=-1)
    assert float(var.max()) < 1e-8


def test_velocity_via_point(fitted):
    p, *_ = fitted
    z_obs = torch.tensor([0.5], dtype=D64)
    y_obs = torch.tensor([[0.1, 0.2, 3.0, -1.0]], dtype=D64)  # [q0, q1, qd0, qd1]
    post = p.condition(z_obs, y_obs, noise=1e-10, with_velocity=True, phase_speed=2.0)
    got = post.mean_trajectory(z_obs, with_velocity=True, phase_speed=2.0)
    torch.testing.assert_close(got, y_obs, atol=1e-6, rtol=0)


@pytest.mark.parametrize("batch", [(), (4,), (3, 2)])
def test_batched_condition_equals_loop(fitted, batch, gen):
    p, *_ = fitted
    z_obs = torch.tensor([0.1, 0.9], dtype=D64)
    y = torch.randn(batch + (2, 2), generator=gen, dtype=D64)
    post = p.condition(z_obs, y, noise=1e-3)
    assert post.batch_shape == batch
    z = torch.linspace(0, 1, 11, dtype=D64)
    mb = post.marginal(z)
    for i in np.ndindex(*batch):
        single = p.condition(z_obs, y[i], noise=1e-3).marginal(z)
        torch.testing.assert_close(mb.mean[i], single.mean)
        torch.testing.assert_close(mb.covariance_matrix[i], single.covariance_matrix)


def test_256_observation_sets_in_one_call_equal_loop(fitted, gen):
    p, *_ = fitted
    z_obs = torch.tensor([0.3], dtype=D64)
    y = torch.randn(256, 1, 2, generator=gen, dtype=D64)
    post = p.condition(z_obs, y, noise=1e-4)
    assert post.batch_shape == (256,)
    for i in range(0, 256, 15):
        single = p.condition(z_obs, y[i], noise=1e-4)
        torch.testing.assert_close(post.mean[i], single.mean)
        torch.testing.assert_close(post.covariance, single.covariance)


def test_gradcheck_condition_and_log_prob(gen):
    Y, *_ = make_demos(gen, n_demos=6, T=12, D=1, N=3)
    p = tp.ProMP(1, 3, dtype=D64).fit(Y)
    z_obs = torch.tensor([0.3, 0.8], dtype=D64)
    y = torch.randn(2, 1, generator=gen, dtype=D64, requires_grad=True)
    noise = torch.tensor(0.05, dtype=D64, requires_grad=True)
    mu = p.mean.clone().requires_grad_(True)
    cov = p.covariance.clone().requires_grad_(True)
    z = torch.linspace(0, 1, 4, dtype=D64)

    def cond(y, noise, mu, cov):
        q = tp.ProMP.from_gaussian(mu, cov, 1, 3).condition(z_obs, y, noise=noise)
        m = q.marginal(z)
        return m.mean, m.covariance_matrix

    def logp(mu, cov):
        return tp.ProMP.from_gaussian(mu, cov, 1, 3, noise_var=p.noise_var).log_prob(Y[:2])

    assert torch.autograd.gradcheck(cond, (y, noise, mu, cov))
    assert torch.autograd.gradcheck(logp, (mu, cov))


@pytest.mark.parametrize("dofs, with_velocity, t_obs", [(None, False, 1), ([1], False, 3), ([1, 0], True, 2),
                                                       ([1, 0], False, 1), ([1], False, 1)])
def test_conditioner_equals_condition_and_the_dense_oracle(fitted, gen, dofs, with_velocity, t_obs):
    """The per-step conditioner (no dense H, no new module) gives ProMP.condition's posterior,
    checked against the dense NumPy formula with an explicit H."""
    p, *_ = fitted
    z_obs = torch.linspace(0.15, 0.85, t_obs, dtype=D64)
    c = 2 * (2 if dofs is None else len(dofs)) if with_velocity else (2 if dofs is None else len(dofs))
    y = torch.randn(t_obs, c, generator=gen, dtype=D64)
    noise = torch.linspace(1e-3, 2e-3, c, dtype=D64)
    cond = p.conditioner(dofs, noise=noise, with_velocity=with_velocity)
    mean, cov = cond(z_obs, y, phase_speed=1.5)
    ref = p.condition(z_obs, y, noise=noise, dofs=dofs, with_velocity=with_velocity, phase_speed=1.5)
    torch.testing.assert_close(mean, ref.mean, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(cov, ref.covariance, rtol=1e-8, atol=1e-11)
    H = p.features(z_obs, dofs, with_velocity=with_velocity, phase_speed=1.5).numpy()
    mu, S = p.mean.numpy(), p.covariance.numpy()
    Syy = H @ S @ H.T + np.diag(np.tile(noise.numpy(), t_obs))
    gain = S @ H.T @ np.linalg.inv(Syy)
    np.testing.assert_allclose(mean.numpy(), mu + gain @ (y.numpy().ravel() - H @ mu), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(cov.numpy(), S - gain @ H @ S, rtol=1e-6, atol=1e-10)
    assert cond(z_obs, y, phase_speed=1.5, covariance=False)[1] is None


def test_conditioner_batches_equal_loops(fitted, gen):
    p, *_ = fitted
    z_obs = torch.tensor([0.3, 0.6], dtype=D64)
    y = torch.randn(5, 3, 2, 2, generator=gen, dtype=D64)  # many observation sets, one prior
    cond = p.conditioner(noise=1e-3)
    mean, cov = cond(z_obs, y)
    assert mean.shape == (5, 3, 16) and cov.shape == (16, 16)
    for i in np.ndindex(5, 3):
        m1, c1 = cond(z_obs, y[i])
        torch.testing.assert_close(mean[i], m1)
        torch.testing.assert_close(cov, c1)
    # a batch of priors: batched means with one covariance (a conditioned ProMP), and batched both
    post = p.condition(torch.tensor([0.5], dtype=D64), torch.randn(4, 1, 2, generator=gen, dtype=D64), noise=1e-2)
    scales = torch.tensor([0.5, 1.0, 2.0, 3.0], dtype=D64)[:, None, None]
    both = tp.ProMP.from_gaussian(post.mean, post.covariance * scales, 2, 8)
    yb = torch.randn(4, 2, 2, generator=gen, dtype=D64)
    for prior, covs in ((post, post.covariance.expand(4, 16, 16)), (both, post.covariance * scales)):
        mb, cb = prior.conditioner(noise=1e-3)(z_obs, yb)
        for i in range(4):
            single = tp.ProMP.from_gaussian(prior.mean[i], covs[i], 2, 8)
            m1, c1 = single.conditioner(noise=1e-3)(z_obs, yb[i])
            torch.testing.assert_close(mb[i], m1)
            torch.testing.assert_close(cb if cb.dim() == 2 else cb[i], c1)


def test_conditioner_gradcheck_and_bad_inputs(gen):
    Y, *_ = make_demos(gen, n_demos=6, T=12, D=1, N=3)
    p = tp.ProMP(1, 3, dtype=D64).fit(Y)
    z_obs = torch.tensor([0.3, 0.8], dtype=D64)
    mu = p.mean.clone().requires_grad_(True)
    cov = p.covariance.clone().requires_grad_(True)
    y = torch.randn(2, 1, generator=gen, dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y, mu, cov: tp.ProMP.from_gaussian(mu, cov, 1, 3).conditioner(
        noise=0.05)(z_obs, y), (y, mu, cov))
    cond = p.conditioner(noise=0.05)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, 1\)"):
        cond(z_obs, torch.zeros(3, 1, dtype=D64))
    with pytest.raises(ValueError, match="NaN"):
        cond(z_obs, torch.full((2, 1), float("nan"), dtype=D64))
    with pytest.raises(ValueError, match="T_obs"):
        cond(z_obs[None], torch.zeros(2, 1, dtype=D64))
    with pytest.raises(ValueError, match="noise"):
        p.conditioner(noise=0.0)
    with pytest.raises(ValueError, match="noise"):
        p.conditioner(noise=torch.ones(3))
    with pytest.raises(ValueError, match="phase_speed"):
        p.conditioner(noise=0.05, with_velocity=True)(z_obs, torch.zeros(2, 2, dtype=D64), phase_speed=0.0)
    with pytest.raises(ValueError, match="dofs"):
        p.conditioner([3])
    batched = p.condition(z_obs[:1], torch.randn(3, 1, 1, generator=gen, dtype=D64), noise=0.05)  # batch (3,)
    with pytest.raises(ValueError, match=r"do not broadcast against \(3,\)"):
        batched.conditioner(noise=0.05)(z_obs, torch.zeros(5, 2, 2, 1, dtype=D64))


def test_log_prob_matches_scipy(fitted):
    p, Y, *_ = fitted
    Yb = Y[:3, ::6]  # (3, 10, 2)
    z = torch.linspace(0, 1, 60, dtype=D64)[::6]
    lp = p.log_prob(Yb, z)
    H = p.features(z).numpy()
    cov = H @ p.covariance.numpy() @ H.T + np.diag(np.tile(p.noise_var.numpy(), 10))
    ref = multivariate_normal(H @ p.mean.numpy(), cov).logpdf(Yb.reshape(3, -1).numpy())
    np.testing.assert_allclose(lp.numpy(), ref, rtol=1e-8)


def test_variable_length_demos_equal_per_demo_fits(gen):
    """Demos of different lengths sampling the same curves: batched padded fit == per-demo fits."""
    f = lambda z, a: torch.stack([torch.sin(3 * z) * a, z**2 + a], -1)
    lengths = [40, 55, 73, 90]
    amps = 1 + 0.2 * torch.randn(4, generator=gen, dtype=D64)
    demos = [f(torch.linspace(0, 1, T, dtype=D64), a) for T, a in zip(lengths, amps)]
    p = tp.ProMP(2, 7, dtype=D64)
    W = p.demo_weights(demos)
    for i, d in enumerate(demos):
        torch.testing.assert_close(W[i], p.demo_weights(d.unsqueeze(0))[0])
    # equal-length resampling of the same curves gives (nearly) the same weights
    W_eq = p.demo_weights(torch.stack([f(torch.linspace(0, 1, 90, dtype=D64), a) for a in amps]))
    torch.testing.assert_close(W, W_eq, atol=3e-2, rtol=0)
    p.fit(demos)
    assert p.batch_shape == () and torch.isfinite(p.covariance).all()
    # with velocities: padded batch == per-demo fits as well
    vels = [torch.gradient(d, spacing=(0.01,), dim=0)[0] for d in demos]
    Wv = p.demo_weights(demos, velocities=vels, dt=0.01)
    for i in range(4):
        torch.testing.assert_close(Wv[i], p.demo_weights(demos[i][None], velocities=vels[i][None], dt=0.01)[0])


def test_fit_with_velocities_and_time_scaling(gen):
    """Velocities enter the fit through dphi/dz * dz/dt; velocity read-outs scale with the phase speed."""
    N, T, dt = 6, 50, 0.02
    basis = GaussianBasis(N, dtype=D64)
    z = torch.linspace(0, 1, T, dtype=D64)
    W = torch.randn(5, 1, N, generator=gen, dtype=D64)
    speed = 1.0 / ((T - 1) * dt)
    Y = torch.einsum("tn,bdn->btd", basis(z), W)
    Yd = torch.einsum("tn,bdn->btd", basis.derivative(z) * speed, W)
    p = tp.ProMP(1, N, dtype=D64, ridge=0.0)
    torch.testing.assert_close(p.demo_weights(Y, velocities=Yd, dt=dt), W.reshape(5, N))
    p.fit(Y, velocities=Yd, dt=dt)
    vel = p.mean_trajectory(z, with_velocity=True, phase_speed=speed)[..., 1]
    torch.testing.assert_close(vel, Yd.mean(0)[:, 0])
    # executing twice as fast: at time t the phase is 2 t / duration, velocities double
    fast = p.mean_trajectory(z, with_velocity=True, phase_speed=2 * speed)
    torch.testing.assert_close(fast[..., 1], 2 * vel)
    fd = torch.gradient(p.mean_trajectory(z)[:, 0], spacing=(dt,))[0]
    torch.testing.assert_close(vel[2:-2], fd[2:-2], atol=0.05 * float(vel.abs().max()), rtol=0)


def test_blend_limits(fitted, gen):
    p, *_ = fitted
    other = p.condition(torch.tensor([0.5], dtype=D64), torch.tensor([[2.0, 2.0]], dtype=D64), noise=1e-3)
    z = torch.linspace(0, 1, 9, dtype=D64)
    b = tp.blend([p, other], torch.tensor([1.0, 0.0]), z)
    torch.testing.assert_close(b.mean, p.marginal(z).mean)
    torch.testing.assert_close(b.covariance_matrix, p.marginal(z).covariance_matrix)
    # time-varying activation: equals the first ProMP where only it is active, the second at the end
    act = torch.stack([torch.linspace(1, 0, 9), torch.linspace(0, 1, 9)])
    bt = tp.blend([p, other], act, z)
    torch.testing.assert_close(bt.mean[0], p.marginal(z).mean[0])
    torch.testing.assert_close(bt.mean[-1], other.marginal(z).mean[-1])
    # equal activations: the product of the two marginals
    mp, Sp = tp.product(
        torch.stack([p.marginal(z).mean, other.marginal(z).mean], -2),
        torch.stack([p.marginal(z).covariance_matrix, other.marginal(z).covariance_matrix], -3),
    )
    torch.testing.assert_close(tp.blend([p, other], torch.ones(2), z).mean, mp)


def test_state_dict_round_trip_including_batched_posterior(fitted, gen):
    p, *_ = fitted
    post = p.condition(torch.tensor([0.5], dtype=D64), torch.randn(3, 1, 2, generator=gen, dtype=D64), noise=1e-3)
    for src in (p, post):
        q = tp.ProMP(2, 8, dtype=D64)
        q.load_state_dict(src.state_dict())
        z = torch.linspace(0, 1, 5, dtype=D64)
        assert q.batch_shape == src.batch_shape
        torch.testing.assert_close(q.marginal(z).mean, src.marginal(z).mean)
        torch.testing.assert_close(q.marginal(z).covariance_matrix, src.marginal(z).covariance_matrix)


def test_float32_close_to_float64(gen):
    Y, *_ = make_demos(gen, n_demos=20, T=40, D=2, N=6)
    p64 = tp.ProMP(2, 6, dtype=D64).fit(Y)
    p32 = tp.ProMP(2, 6).fit(Y.float())
    assert p32.mean.dtype == torch.float32
    z = torch.linspace(0, 1, 5)
    c64 = p64.condition(z[:1], torch.tensor([[0.3, 0.1]]), noise=1e-2).marginal(z.double())
    c32 = p32.condition(z[:1], torch.tensor([[0.3, 0.1]]), noise=1e-2).marginal(z)
    torch.testing.assert_close(c32.mean.double(), c64.mean, atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(c32.covariance_matrix.double(), c64.covariance_matrix, atol=1e-4, rtol=1e-2)


def test_bad_inputs_raise_value_error(fitted):
    p, Y, *_ = fitted
    q = tp.ProMP(2, 8, dtype=D64)
    with pytest.raises(ValueError, match=r"\(B, T, 2\)"):
        q.fit(Y[..., :1])
    with pytest.raises(ValueError, match=r"\(B, T, 2\)"):
        q.fit(Y[0])
    bad = Y.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        q.fit(bad)
    bad[0, 3, 1] = float("inf")
    with pytest.raises(ValueError, match="inf"):
        q.fit(bad)
    with pytest.raises(ValueError, match="phase_speed"):
        p.mean_trajectory(torch.linspace(0, 1, 3), with_velocity=True, phase_speed=float("nan"))
    with pytest.raises(ValueError, match="dofs"):
        p.condition(torch.tensor([0.5]), torch.zeros(1, 1), dofs=[True, False])
    with pytest.raises(ValueError, match="do not broadcast"):
        p.condition(torch.tensor([0.5]), torch.zeros(3, 1, 2), noise=torch.full((4, 1, 2), 1e-3))
    with pytest.raises(ValueError, match="z must have"):
        p.log_prob(Y[:2], z=torch.tensor(0.5))
    with pytest.raises(ValueError, match="ridge"):
        tp.ProMP(2, 3, ridge=float("nan"))
    with pytest.raises(ValueError, match=r"demos\[1\] must be \(T_i, 2\)"):
        q.fit([Y[0], Y[1, :, :1]])
    with pytest.raises(ValueError, match=">= 2 demonstrations"):
        q.fit(Y[:1])
    with pytest.raises(ValueError, match="needs >= 17 demonstrations"):
        tp.ProMP(2, 8, cov_reg=0.0, dtype=D64).fit(Y[:10])
    z_obs = torch.tensor([0.5], dtype=D64)
    with pytest.raises(ValueError, match=r"dofs must be distinct ints in \[0, 2\)"):
        p.condition(z_obs, torch.zeros(1, 1), dofs=[2])
    with pytest.raises(ValueError, match="noise"):
        p.condition(z_obs, torch.zeros(1, 2), noise=0.0)
    with pytest.raises(ValueError, match="noise"):
        p.condition(z_obs, torch.zeros(1, 2), noise=-1e-3)
    with pytest.raises(ValueError, match=r"y_obs must be \(\.\.\., T_obs, 1\)"):
        p.condition(z_obs, torch.zeros(1, 2), dofs=[0])
    with pytest.raises(ValueError, match=r"z_obs must be"):
        p.condition(torch.tensor([0.1, 0.2]), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="do not broadcast"):
        p.condition(torch.rand(4, 1), torch.zeros(3, 1, 2))
    post3 = p.condition(z_obs, torch.zeros(3, 1, 2))
    with pytest.raises(ValueError, match="do not broadcast"):
        post3.marginal(torch.rand(4, 5))
    with pytest.raises(ValueError, match="velocities need times= .stamps. or dt="):
        q.fit(Y, velocities=Y)
    with pytest.raises(ValueError, match="trajectories must be"):
        p.log_prob(torch.zeros(10, 3))
    with pytest.raises(ValueError, match="activations"):
        tp.blend([p, p], torch.ones(3), torch.linspace(0, 1, 4))
    with pytest.raises(ValueError, match="n_dof"):
        tp.ProMP(0, 3)


@pytest.mark.parametrize("device", __import__("conftest").DEVICES)
def test_dtype_and_device_follow_the_inputs(device, gen):
    Y, *_ = make_demos(gen, n_demos=10, T=20, D=2, N=5)
    p = tp.ProMP(2, 5).to(device).fit(Y.to(device))
    assert p.mean.device.type == device and p.mean.dtype == D64
    post = p.condition(torch.tensor([0.5]), torch.zeros(4, 1, 2), noise=1e-3)
    m = post.marginal(torch.linspace(0, 1, 6))
    assert m.mean.device.type == device and m.mean.dtype == D64 and m.batch_shape == (4, 6)


# ---------------------------------------------------------------------------------------- torch.func (validation off)


@pytest.fixture
def no_validation():
    with tp.validate_args(False):
        yield


def test_vmap_condition_over_observations_and_phases(fitted, gen, no_validation):
    p, *_ = fitted
    z1 = torch.tensor([0.3, 0.7], dtype=D64)
    ys = torch.randn(5, 2, 2, generator=gen, dtype=D64)
    batched = p.condition(z1, ys, noise=1e-3)
    mean, tril = torch.func.vmap(lambda y: (lambda q: (q.mean, q.scale_tril))(p.condition(z1, y, noise=1e-3)))(ys)
    torch.testing.assert_close(mean, batched.mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(tril, batched.scale_tril.expand(tril.shape), rtol=1e-10, atol=1e-12)  # shared when batched
    zs = torch.rand(5, 2, generator=gen, dtype=D64)
    v = torch.func.vmap(lambda z: p.condition(z, ys[0], noise=1e-3, dofs=[0, 1]).mean)(zs)
    torch.testing.assert_close(v, p.condition(zs, ys[0], noise=1e-3).mean, rtol=1e-10, atol=1e-12)
    # velocities and a subset of DoFs
    yv = torch.randn(5, 1, 2, generator=gen, dtype=D64)
    v = torch.func.vmap(lambda y: p.condition(z1[:1], y, dofs=[1], with_velocity=True, phase_speed=2.0).mean)(yv)
    torch.testing.assert_close(v, p.condition(z1[:1], yv, dofs=[1], with_velocity=True, phase_speed=2.0).mean,
                               rtol=1e-10, atol=1e-12)


def test_vmap_marginal_and_mean_trajectory(fitted, gen, no_validation):
    p, *_ = fitted
    zs = torch.rand(4, 6, generator=gen, dtype=D64)
    m = torch.func.vmap(lambda z: (lambda d: (d.mean, d.covariance_matrix))(p.marginal(z, with_velocity=True)))(zs)
    ref = p.marginal(zs, with_velocity=True)
    torch.testing.assert_close(m[0], ref.mean)
    torch.testing.assert_close(m[1], ref.covariance_matrix)
    torch.testing.assert_close(torch.func.vmap(p.mean_trajectory)(zs), p.mean_trajectory(zs))
    z = torch.linspace(0, 1, 9, dtype=D64)
    W = torch.randn(4, p.n_weights, generator=gen, dtype=D64)
    torch.testing.assert_close(torch.func.vmap(lambda w: p.mean_trajectory(z, weights=w))(W), p.mean_trajectory(z, weights=W))
    torch.testing.assert_close(torch.func.vmap(lambda w: p(z, weights=w))(W), p(z, weights=W))
    lp = torch.func.vmap(lambda w: p.log_prob(p.mean_trajectory(z), z, weights=(w, p.scale_tril)))(W)
    torch.testing.assert_close(lp, p.log_prob(p.mean_trajectory(z), z, weights=(W, p.scale_tril)))


def test_grad_and_jacrev_through_condition_and_log_prob(fitted, gen, no_validation):
    p, Y, *_ = fitted
    z1 = torch.tensor([0.4], dtype=D64)
    y = torch.randn(1, 2, generator=gen, dtype=D64)
    J = torch.func.jacrev(lambda v: p.condition(z1, v, noise=1e-3).mean)(y)
    yr = y.clone().requires_grad_(True)
    rows = [torch.autograd.grad(p.condition(z1, yr, noise=1e-3).mean[i], yr)[0] for i in range(p.n_weights)]
    torch.testing.assert_close(J, torch.stack(rows))
    z = torch.linspace(0, 1, Y.shape[1], dtype=D64)
    g = torch.func.grad(lambda w: p.log_prob(Y[0], z, weights=(w, p.scale_tril)))(p.mean)
    w = p.mean.clone().requires_grad_(True)
    torch.testing.assert_close(g, torch.autograd.grad(p.log_prob(Y[0], z, weights=(w, p.scale_tril)), w)[0])


# ---------------------------------------------------------------------------------------- torch.compile (validation off)



@pytest.fixture
def dynamo_reset():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


@needs_dynamo
@pytest.mark.parametrize("case", ["one_via_point", "two_via_points", "dof_subset", "velocity", "batched_y"])
def test_conditioner_compiles_fullgraph(fitted, gen, case, no_validation, dynamo_reset):
    p, *_ = fitted
    dofs, with_velocity, t, batch = {"one_via_point": (None, False, 1, ()), "two_via_points": (None, False, 2, ()),
                                     "dof_subset": ([1], False, 1, ()), "velocity": ([0, 1], True, 1, ()),
                                     "batched_y": (None, False, 1, (3,))}[case]
    cond = p.conditioner(dofs, noise=1e-3, with_velocity=with_velocity)
    c = cond.n_channels
    z = torch.linspace(0.2, 0.8, t, dtype=D64)
    y = torch.randn(batch + (t, c), generator=gen, dtype=D64)
    compiled = torch.compile(cond, fullgraph=True, backend="eager")
    mean, cov = compiled(z, y)
    ref_mean, ref_cov = cond(z, y)
    torch.testing.assert_close(mean, ref_mean, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(cov, ref_cov, rtol=1e-12, atol=1e-13)
    post = p.condition(z, y, noise=1e-3, dofs=dofs, with_velocity=with_velocity)  # and the module-building path
    torch.testing.assert_close(mean, post.mean, rtol=1e-9, atol=1e-11)
    y2 = torch.randn(batch + (t, c), generator=gen, dtype=D64)  # a second step reuses the graph
    torch.testing.assert_close(compiled(z * 0.9, y2)[0], cond(z * 0.9, y2)[0], rtol=1e-12, atol=1e-13)


@needs_dynamo
def test_condition_and_readouts_compile_fullgraph(fitted, gen, no_validation, dynamo_reset):
    p, Y, *_ = fitted
    z1 = torch.tensor([0.3, 0.6], dtype=D64)
    zz = torch.linspace(0, 1, Y.shape[1], dtype=D64)

    def step(y):
        post = p.condition(z1, y, noise=1e-3)
        return post.mean, post.marginal(zz[::6]).covariance_matrix, p.log_prob(Y[0], zz), p.mean_trajectory(zz)

    y = torch.randn(2, 2, generator=gen, dtype=D64)
    got = torch.compile(step, fullgraph=True, backend="eager")(y)
    for a, b in zip(got, step(y)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------- the NumPy per-step path


@pytest.fixture
def torch_step_only(monkeypatch):
    """Calls inside ``with torch_step_only():`` take the torch path (``promp._NUMPY_STEP`` off)."""
    import contextlib

    import torchprim.promp as promp_mod

    @contextlib.contextmanager
    def off():
        monkeypatch.setattr(promp_mod, "_NUMPY_STEP", False)
        try:
            yield
        finally:
            monkeypatch.setattr(promp_mod, "_NUMPY_STEP", True)

    return off


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("dofs, t_obs", [(None, 1), ([0, 2], 1), ([1], 1), (None, 2), ([2, 0], 3)])
@pytest.mark.parametrize("validate", [False, True])
def test_conditioner_numpy_step_equals_torch_path(gen, torch_step_only, dtype, dofs, t_obs, validate):
    """The NumPy step (one prior, one observation set, CPU, nothing differentiated) gives the torch
    path's posterior, with and without the covariance, and returns tensors of the prior's dtype."""
    Y, *_ = make_demos(gen, n_demos=40, T=50, D=3, N=6)
    p = tp.ProMP(3, 6, dtype=dtype).fit(Y.to(dtype))
    # float32: a larger noise keeps the innovation well conditioned (its rounding is what differs)
    cond = p.conditioner(dofs, noise=1e-4 if dtype == torch.float64 else 1e-1)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    for _ in range(3):
        z = torch.rand(t_obs, generator=gen, dtype=D64).to(dtype)
        y = torch.randn(t_obs, cond.n_channels, generator=gen, dtype=D64).to(dtype)
        with tp.validate_args(validate):
            assert cond._numpy_step(z, y, True) is not None  # the NumPy step applies here
            mean, cov = cond(z, y)
            mean_only, none = cond(z, y, covariance=False)
            with torch_step_only():
                ref_mean, ref_cov = cond(z, y)
                ref_mean_only, _ = cond(z, y, covariance=False)
        assert none is None and mean.dtype == cov.dtype == mean_only.dtype == dtype
        assert mean.shape == (18,) and cov.shape == (18, 18) and cov.is_contiguous()
        torch.testing.assert_close(mean, ref_mean, **tol)
        torch.testing.assert_close(cov, ref_cov, **tol)
        torch.testing.assert_close(mean_only, ref_mean_only, **tol)
        torch.testing.assert_close(mean_only, mean, **tol)
    if validate:  # the value checks run before the dispatch
        with pytest.raises(ValueError, match="y_obs contains NaN"):
            cond(z, torch.full_like(y, float("nan")))


def test_conditioner_numpy_step_yields_to_autograd_vmap_and_compile(fitted, gen, torch_step_only, no_validation):
    """Where something is differentiated or traced the torch path runs: gradients flow through
    ``y_obs`` and the prior, ``vmap`` / ``jacrev`` / ``torch.compile`` give the eager results."""
    p, *_ = fitted
    cond = p.conditioner(noise=1e-3)
    z = torch.tensor([0.4], dtype=D64)
    y = torch.randn(1, 2, generator=gen, dtype=D64, requires_grad=True)
    assert cond._numpy_step(z, y, True) is None  # y requires grad
    mean, cov = cond(z, y)
    (g,) = torch.autograd.grad(mean.square().sum(), y)
    with torch_step_only():
        y2 = y.detach().requires_grad_(True)
        (g_ref,) = torch.autograd.grad(cond(z, y2)[0].square().sum(), y2)
    torch.testing.assert_close(g, g_ref, rtol=1e-12, atol=1e-13)
    assert g.abs().sum() > 0
    # a prior that requires grad: the NumPy step never applies, the gradient reaches the prior's mean
    mu = p.mean.detach().clone().requires_grad_(True)
    learn = tp.ProMP.from_gaussian(mu, p.covariance.detach(), 2, 8).conditioner(noise=1e-3)
    assert learn._numpy_step(z, y.detach(), True) is None
    (gm,) = torch.autograd.grad(learn(z, y.detach())[0].sum(), mu)
    assert torch.isfinite(gm).all() and gm.abs().sum() > 0
    # torch.func: vmap over observation sets and jacrev against the batched call / autograd
    yb = torch.randn(4, 1, 2, generator=gen, dtype=D64)
    vm = torch.func.vmap(lambda yy: cond(z, yy)[0])(yb)
    with torch_step_only():
        ref = torch.stack([cond(z, yy)[0] for yy in yb])
    torch.testing.assert_close(vm, ref, rtol=1e-12, atol=1e-13)
    yd = y.detach()
    jac = torch.func.jacrev(lambda yy: cond(z, yy, covariance=False)[0])(yd)
    jac_ref = torch.autograd.functional.jacobian(lambda yy: cond(z, yy, covariance=False)[0], yd)
    torch.testing.assert_close(jac, jac_ref, rtol=1e-12, atol=1e-13)
    assert jac.abs().sum() > 0
    if torch._dynamo.is_dynamo_supported():
        torch._dynamo.reset()
        try:
            got = torch.compile(lambda a, b: cond(a, b), fullgraph=True, backend="eager")(z, yd)
        finally:
            torch._dynamo.reset()
        want = cond(z, yd)  # the NumPy step, eager
        torch.testing.assert_close(got[0], want[0], rtol=1e-12, atol=1e-13)
        torch.testing.assert_close(got[1], want[1], rtol=1e-12, atol=1e-13)


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # torch's forward AD import
def test_conditioner_built_inside_forward_mode_transform_takes_the_torch_path():
    """A conditioner built inside torch.func.jvp over the prior holds storage-less tensors: the NumPy
    step hands over to torch (it used to fail on .numpy()); the tangent equals the difference quotient."""
    from torch.nn.utils.stateless import _reparametrize_module

    t = torch.linspace(0, 1, 50, dtype=torch.float64)
    Y = torch.stack([torch.stack([torch.sin(3 * t + 0.1 * i), torch.cos(2 * t) + 0.05 * i], -1) for i in range(10)])
    m = tp.ProMP(2, 10, dtype=torch.float64).fit(Y)
    z, y = torch.tensor([0.5], dtype=torch.float64), torch.tensor([[0.3, 0.2]], dtype=torch.float64)

    def g(mean):
        with _reparametrize_module(m, {"mean": mean}):
            return m.conditioner()(z, y)[0]

    with tp.validate_args(False):
        _, tangent = torch.func.jvp(g, (m.mean.clone(),), (torch.ones_like(m.mean),))
        # the posterior mean is affine in the prior mean: a difference quotient is exact to rounding
        fd = (g(m.mean + 1.0) - g(m.mean.clone())) / 1.0
    torch.testing.assert_close(tangent, fd, rtol=1e-9, atol=1e-9)
