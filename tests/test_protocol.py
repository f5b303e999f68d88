"""Regression tests for the model-protocol issue: every reproducer of the issue on the models.

(The reproducers of the signal, mixture and CLI modules live in those modules' test files.)
"""

from __future__ import annotations

import pytest
import torch

import torchprim as tp
from torchprim import gaussian as G

D64 = torch.float64


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def walks(gen, b, t, d, dtype=D64):
    return (torch.randn(b, t, d, generator=gen, dtype=D64).cumsum(1) * 0.1).to(dtype)


# ---------------------------------------------------------------------------------------- dtype follows the data


def test_interaction_promp_float64_fit_then_condition(gen):
    H, R = walks(gen, 8, 20, 2), walks(gen, 8, 20, 3)
    ip = tp.InteractionProMP(2, 3, 5).fit(H, R, dt=0.01)  # default-constructed: float32 buffers before the fit
    post = ip.condition(torch.tensor([0.1]), H[0, :1])
    assert post.mean.dtype == D64 and torch.isfinite(post.mean).all()
    est = tp.estimate_speed(ip, torch.tensor([0.0, 0.05]), H[0, :2], torch.linspace(0, 0.2, 5))
    assert est.controlled.mean.dtype == D64
    mix = tp.MixtureInteractionProMP(2, 2, 3, 5, n_init=1).fit(H, R, dt=0.01, generator=gen)
    pred = mix.predict(torch.tensor([0.1]), H[0, :1])
    assert pred.responsibilities.dtype == D64 and torch.isfinite(pred.responsibilities).all()


def test_modelfree_and_dmp_follow_float64(gen):
    H = walks(gen, 8, 20, 2)
    mf = tp.ModelFreeProMP(2, 5).fit(H, H, H, dt=0.01)
    assert mf.gains(torch.tensor(0.5)).K.dtype == D64
    d = tp.DMP(2, 5).fit(walks(gen, 1, 30, 2)[0], dt=0.01)
    assert d.weights.dtype == D64 and d.basis.centers.dtype == D64
    s = torch.linspace(1, 0.1, 7, dtype=D64)
    assert d.forcing(s).dtype == D64


@pytest.mark.parametrize("dtype", [torch.complex128, torch.float16, torch.bfloat16])
def test_complex_and_half_are_refused(gen, dtype):
    Y = walks(gen, 5, 20, 2).to(dtype)
    with pytest.raises(TypeError, match="demos"):
        tp.ProMP(2, 5).fit(Y)
    with pytest.raises(TypeError, match="demo"):
        tp.DMP(2, 5).fit(Y[0], dt=0.01)


# ---------------------------------------------------------------------------------------- divergence refused


@pytest.mark.parametrize("kw", [
    dict(tau=0.01, steps=100, dt=0.01),  # reached 3.5e202
    dict(tau=1e-30, steps=10, dt=0.01),  # NaN
    dict(tau=0.005, steps=10, dt=0.01, integrator="rk4"),  # RK4 with dt > tau: 1e34
])
def test_unstable_dmp_steps_are_refused(gen, kw):
    d = tp.DMP(2, 5).fit(walks(gen, 1, 30, 2)[0], dt=0.01)
    with pytest.raises(ValueError, match="unstable"):
        d.rollout(**kw)


def test_dmp_rollout_length_and_steps_messages(gen):
    d = tp.DMP(2, 5).fit(walks(gen, 1, 30, 2)[0], dt=0.01)
    with pytest.raises(ValueError, match="exceeds"):
        d.rollout(tau=1e30, dt=0.01)  # was an OverflowError
    with pytest.raises(ValueError, match="steps must be an int >= 2; given 1"):
        d.rollout(steps=1)  # said "dt ... given inf"
    x, xd, _ = d.rollout(steps=200, dt=0.001, integrator="rk4")
    assert torch.isfinite(x).all()


def test_dmp_v0_is_a_real_velocity(gen):
    d = tp.DMP(1, 5).fit(walks(gen, 1, 30, 1)[0], dt=0.01)
    _, xd, _ = d.rollout(v0=torch.tensor([0.7]), tau=2.0, steps=3, dt=1e-4)
    assert float(xd[0, 0]) == pytest.approx(0.7)


# ---------------------------------------------------------------------------------------- scale rule


@pytest.mark.parametrize("scale", [1e-30, 1e30])
def test_promp_is_scale_equivariant(gen, scale):
    Y = walks(gen, 6, 30, 2)  # fewer demos than weights: cov_reg decides the null space
    ref = tp.ProMP(2, 8).fit(Y)
    scaled = tp.ProMP(2, 8).fit(Y * scale)
    z = torch.linspace(0, 1, 9, dtype=D64)
    torch.testing.assert_close(scaled.marginal(z).stddev / scale, ref.marginal(z).stddev, rtol=1e-6, atol=0)


def test_from_samples_regulariser_is_relative(gen):
    W = torch.randn(4, 10, generator=gen, dtype=D64)
    m1, L1 = G.from_samples(W, 1e-3)
    m2, L2 = G.from_samples(W * 1e-20, 1e-3)
    torch.testing.assert_close(L2 / 1e-20, L1, rtol=1e-10, atol=0)
    with pytest.raises(ValueError, match=">= 11 demonstrations"):
        G.from_samples(W, 0.0)
    with pytest.raises(ValueError, match=">= 2"):
        G.from_samples(W[:1], 1e-3)


def test_ridge_solve_against_numpy(gen):
    A = torch.randn(20, 4, generator=gen, dtype=D64)
    B = torch.randn(20, 3, generator=gen, dtype=D64)
    import numpy as np
    ref = np.linalg.solve(A.numpy().T @ A.numpy() + 0.1 * np.eye(4), A.numpy().T @ B.numpy())
    np.testing.assert_allclose(G.ridge_solve(A.T @ A, A.T @ B, 0.1).numpy(), ref, rtol=1e-12)


# ---------------------------------------------------------------------------------------- argument types


def test_argument_types_are_validated(gen):
    Y = walks(gen, 5, 20, 2)
    with pytest.raises(ValueError, match=r"dt must be a positive number or \(5,\) values"):
        tp.ProMP(2, 5).fit(Y, Y, dt=[0.01])  # ProMP takes per-demo periods; was "'>' not supported"
    for fit in (lambda: tp.DMP(2, 5).fit(Y[0], dt=[0.01]), lambda: tp.ModelFreeProMP(2, 5).fit(Y, Y, Y, dt=[0.01]),
                lambda: tp.InteractionProMP(2, 2, 5).fit(Y, Y, dt=[0.01])):
        with pytest.raises(TypeError, match="dt must be a real number"):
            fit()
    with pytest.raises(TypeError, match="promps"):
        tp.blend([1, 2], torch.ones(2), torch.linspace(0, 1, 5))
    d = tp.DMP(2, 5)
    with pytest.raises(TypeError, match="motion"):
        tp.CoupledDMP(None, d)
    p = tp.ProMP(2, 5).fit(Y)
    with pytest.raises(TypeError, match="generator"):
        p.sample(2, torch.linspace(0, 1, 5), generator=123)
    with pytest.raises(TypeError, match="n_dof"):
        tp.ProMP("2", 5)
    with pytest.raises(TypeError, match="demos"):
        tp.ProMP(2, 5).fit("not a tensor")


def test_missing_checks_answer_with_value_errors(gen):
    H, R = walks(gen, 8, 20, 2), walks(gen, 8, 20, 3)
    ip = tp.InteractionProMP(2, 3, 5).fit(H, R, dt=0.01)
    with pytest.raises(ValueError, match="non-empty"):
        tp.estimate_speed(ip, torch.zeros(0), torch.zeros(0, 2), torch.linspace(0, 1, 3))  # was an IndexError
    mf = tp.ModelFreeProMP(2, 5).fit(H, H, H, dt=0.01)
    ctrl = mf.controller(backup=tp.PD(10.0, 1.0))
    with pytest.raises(ValueError, match="broadcast"):
        ctrl(torch.tensor(0.5), torch.zeros(3, 2), torch.zeros(4, 2))  # was a RuntimeError
    p = tp.ProMP(2, 5).fit(H)
    with pytest.raises(ValueError, match="pass z"):
        p.log_prob(H[:, :1])  # said "n_steps must be an int >= 2"


def test_failed_fit_leaves_interaction_promp_unchanged(gen):
    H, R = walks(gen, 8, 20, 2), walks(gen, 8, 20, 3)
    ip = tp.InteractionProMP(2, 3, 5, dtype=D64).fit(H, R, dt=0.01)
    before = {k: v.clone() for k, v in ip.state_dict().items()}
    with pytest.raises(ValueError, match="dt"):
        ip.fit(H * 2, R * 2, dt=0)  # overwrote mean and scale_tril before raising
    assert all(torch.equal(before[k], v) for k, v in ip.state_dict().items())


# ---------------------------------------------------------------------------------------- protocol read-outs


def test_phrip_condition_returns_the_model_with_its_phase(gen):
    traj, forces = walks(gen, 8, 30, 2), walks(gen, 8, 30, 2)
    ph = tp.PHRIP(2, 2, n_basis=6, force_samples=10).fit(traj, forces, dt=0.01)
    post = ph.condition(forces[0, :12], reference=forces[1])
    assert isinstance(post, tp.PHRIP) and post.phase.shape == (12,)
    direct = tp.dtw(forces[1], forces[0, :12], open_end=True, return_path=False).phase
    torch.testing.assert_close(post.phase, direct)
    x, *_ = post.generate(traj[0, 0], traj[0, -1], None, 20, 0.01, start=traj[0, 11], rho_last=post.phase[-1])
    torch.testing.assert_close(x[0], traj[0, 11])


def test_dmp_gaussian_marginal_is_exact_against_monte_carlo(gen):
    traj = walks(gen, 30, 30, 2)
    ip = tp.InteractionPrimitive(2, 6).fit(traj, dt=0.01)
    m = ip.marginal(steps=30, dt=0.01)
    torch.testing.assert_close(m.mean, ip.mean_trajectory(steps=30, dt=0.01), rtol=1e-10, atol=1e-10)
    xs = ip.sample(20000, steps=30, dt=0.01, generator=torch.Generator().manual_seed(1))  # (n, T, D)
    torch.testing.assert_close(xs.mean(0), m.mean, rtol=0, atol=5e-3)
    torch.testing.assert_close(xs[:, 5:].std(0), m.stddev[5:], rtol=5e-2, atol=1e-4)
    lp = ip.log_prob(traj[:3], dt=0.01)
    torch.testing.assert_close(lp, ip.distribution().log_prob(ip.demo_weights(traj[:3], dt=0.01)))


def test_mixture_fit_takes_candidates(gen):
    H, R = walks(gen, 10, 20, 2), walks(gen, 10, 20, 3)
    mix = tp.MixtureInteractionProMP(1, 2, 3, 5, n_init=1).fit(H, R, candidates=[1, 2], criterion="bic", generator=gen)
    assert mix.selection is not None and mix.n_components in (1, 2)
    with pytest.raises(TypeError, match="candidates"):
        mix.fit(H, R, candidates=3)
