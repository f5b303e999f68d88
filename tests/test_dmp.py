"""DMPs: imitation, generalisation, batching, an independent NumPy integration, gradcheck."""

import math

import numpy as np
import pytest
import torch

import torchprim as tp
from torchprim.dmp import DMP, CoupledDMP, canonical_basis, spatial_scale
from conftest import needs_dynamo

D64 = torch.float64
T, DT = 200, 0.01


def demo(T=T, scale=1.0):
    z = torch.linspace(0, 1, T, dtype=D64)
    mj = 10 * z**3 - 15 * z**4 + 6 * z**5  # starts and ends at rest
    return torch.stack([scale * mj + 0.2 * torch.sin(math.pi * z) ** 2,
                        -0.5 * mj + 0.3 * torch.sin(2 * math.pi * z) * torch.sin(math.pi * z)], -1)


def numpy_rollout(form, w, centers, widths, alpha, beta, alpha_s, x0, g, tau, steps, dt):
    """Semi-implicit Euler of the DMP equations, written from the equations alone."""
    x, v = np.array(x0, float), np.zeros_like(x0, dtype=float)
    xs = [x.copy()]
    for k in range(steps - 1):
        s = math.exp(-alpha_s * k * dt / tau)
        psi = np.exp(-((s - centers) ** 2) / (2 * widths))
        f = s * (w @ psi) / psi.sum()
        if form == "pastor":
            rhs = alpha * (g - x) - beta * v - alpha * (g - x0) * s + alpha * f
        else:
            rhs = alpha * (beta * (g - x) - v) + f * (g - x0)
        v = v + dt * rhs / tau
        x = x + dt * v / tau
        xs.append(x.copy())
    return np.array(xs)


@pytest.mark.parametrize("form", ["pastor", "ijspeert"])
def test_fit_then_rollout_reproduces_the_demo(form):
    y = demo()
    d = DMP(2, 30, form, dtype=D64).fit(y, dt=DT)
    x, xd, xdd = d.rollout(steps=T, dt=DT)
    assert float((x - y).pow(2).mean().sqrt()) < 5e-3
    x4, *_ = d.rollout(steps=T, dt=DT, integrator="rk4")
    assert float((x4 - y).pow(2).mean().sqrt()) < 1e-3
    torch.testing.assert_close(xd, torch.gradient(x, spacing=DT, dim=-2)[0], atol=0.05, rtol=0)
    assert d.demo_weights(y, dt=DT).shape == (1, 2, 30)
    torch.testing.assert_close(float(d.tau), (T - 1) * DT)


@pytest.mark.parametrize("form", ["pastor", "ijspeert"])
def test_rollout_matches_independent_numpy_integration(form):
    d = DMP(2, 15, form, dtype=D64, alpha=torch.tensor([90.0, 110.0]), beta=torch.tensor([19.0, 21.0])).fit(demo(), dt=DT)
    x, *_ = d.rollout(goal=torch.tensor([1.2, -0.4], dtype=D64), tau=1.7, steps=150, dt=DT)
    ref = numpy_rollout(form, d.weights.numpy(), d.basis.centers.numpy(), d.basis.width.numpy(),
                        d.alpha.numpy(), d.beta.numpy(), float(d.alpha_s), d.x0.numpy(),
                        np.array([1.2, -0.4]), 1.7, 150, DT)
    np.testing.assert_allclose(x.numpy(), ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("form", ["pastor", "ijspeert"])
def test_new_goal_and_temporal_scaling(form):
    d = DMP(2, 30, form, dtype=D64).fit(demo(), dt=DT)
    goal = torch.tensor([2.0, 1.0], dtype=D64)
    x, *_ = d.rollout(goal=goal, steps=3 * T, dt=DT)
    torch.testing.assert_close(x[-1], goal, atol=5e-3, rtol=0)
    # tau = 2 tau_demo: the same path at half speed, twice as long
    base, *_ = d.rollout(steps=T, dt=DT, integrator="rk4")
    slow, *_ = d.rollout(tau=2 * d.tau, steps=2 * T - 1, dt=DT, integrator="rk4")
    torch.testing.assert_close(slow[::2], base, atol=1e-3, rtol=0)
    fast_end = (base - base[-1]).norm(dim=-1) < 0.01
    slow_end = (slow - slow[-1]).norm(dim=-1) < 0.01
    t_base = int(fast_end.nonzero()[0]) * DT
    t_slow = int(slow_end.nonzero()[0]) * DT
    assert t_slow == pytest.approx(2 * t_base, rel=0.05)


def test_amplitude_scaling_of_the_forcing_term():
    d = DMP(1, 20, "pastor", dtype=D64)
    z = torch.linspace(0, 1, T, dtype=D64)
    bump = (torch.sin(math.pi * z) ** 2)[:, None]  # a force profile from 0 back to 0
    d.fit(bump, dt=DT)
    x1, *_ = d.rollout(steps=T, dt=DT, integrator="rk4")
    x2, *_ = d.rollout(steps=T, dt=DT, scale=2.0, integrator="rk4")
    torch.testing.assert_close(x2, 2 * x1)  # linear in the forcing term when x0 = g = 0


def test_batched_rollout_equals_loop():
    Y = torch.stack([demo(), demo(scale=1.3)])
    d = DMP(2, 20, dtype=D64).fit(Y, dt=DT)
    W = d.demo_weights(Y, dt=DT)  # (2, D, N)
    goals = torch.tensor([[1.0, 0.0], [0.5, -1.0], [2.0, 2.0]], dtype=D64)
    taus = torch.tensor([1.0, 2.0, 0.5], dtype=D64)
    Wb = torch.stack([W[0], W[1], W[0]])
    x, xd, xdd = d.rollout(goal=goals, tau=taus, weights=Wb, steps=120, dt=DT)
    assert x.shape == (3, 120, 2)
    for i in range(3):
        xi, xdi, xddi = d.rollout(goal=goals[i], tau=taus[i], weights=Wb[i], steps=120, dt=DT)
        torch.testing.assert_close(x[i], xi)
        torch.testing.assert_close(xdd[i], xddi)


@pytest.mark.parametrize("form", ["pastor", "ijspeert"])
@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_gradcheck_weights_goal_tau_gains(form, integrator):
    d = DMP(1, 4, form, dtype=D64, learnable=("weights", "alpha", "beta", "width")).fit(demo(T=30)[:, :1], dt=0.03)
    w = d.weights.detach().clone().requires_grad_(True)
    goal = torch.tensor([0.8], dtype=D64, requires_grad=True)
    tau = torch.tensor(0.9, dtype=D64, requires_grad=True)

    def f(w, goal, tau):  # positions, velocities and accelerations
        return d.rollout(goal=goal, tau=tau, weights=w, steps=12, dt=0.05, integrator=integrator)

    assert torch.autograd.gradcheck(f, (w, goal, tau))
    # gains and basis widths are parameters: gradients reach them and match central differences
    # (the gains enter the rollout through the step matrix P and the drive coefficients q)
    loss = lambda: sum(o.pow(2).sum() for o in d.rollout(steps=12, dt=0.05, integrator=integrator))
    loss().backward()
    for p in (d.alpha, d.beta, d.basis.width):
        assert p.grad is not None and torch.isfinite(p.grad).all() and float(p.grad.abs().sum()) > 0
    for p in (d.alpha, d.beta):
        with torch.no_grad():
            h = 1e-6 * float(p.abs().max())
            p += h
            up = float(loss())
            p -= 2 * h
            down = float(loss())
            p += h
        assert float(p.grad.sum()) == pytest.approx((up - down) / (2 * h), rel=1e-5)


def test_coupled_motion_and_force_share_the_phase():
    motion = DMP(2, 30, alpha=120.0, beta=20.0, dtype=D64)
    force = DMP(1, 40, alpha=150.0, beta=25.0, dtype=D64)
    z = torch.linspace(0, 1, T, dtype=D64)
    F = (10 * torch.sin(math.pi * z) ** 2)[:, None]
    c = CoupledDMP(motion, force).fit(demo(), F, dt=DT)
    (x, _, _), (f, _, _) = c.rollout(tau=2 * c.motion.tau, steps=2 * T - 1, dt=DT, force_scale=1.5)
    assert x.shape[-2] == f.shape[-2] == 2 * T - 1
    peak = int(f[:, 0].argmax())
    assert peak * DT == pytest.approx(2 * int(F[:, 0].argmax()) * DT, abs=0.05)  # synchronised, slowed
    assert float(f.max()) == pytest.approx(15.0, rel=0.03)  # amplified force profile
    with pytest.raises(ValueError, match="alpha_s"):
        CoupledDMP(DMP(1, 5, alpha_s=3.0), DMP(1, 5, alpha_s=4.0))


def test_canonical_basis_centres_are_even_in_time():
    b = canonical_basis(5, 4.0, dtype=D64)
    t = -torch.log(b.centers) / 4.0
    torch.testing.assert_close(t, torch.linspace(0, 1, 5, dtype=D64))


def test_bad_inputs():
    d = DMP(2, 10, dtype=D64)
    with pytest.raises(ValueError, match="formulation"):
        DMP(2, 10, "hoffmann")
    with pytest.raises(ValueError, match=r"demo must be"):
        d.fit(torch.zeros(50, 3), dt=DT)
    with pytest.raises(ValueError, match="dt"):
        d.fit(demo(), dt=0.0)
    with pytest.raises(ValueError, match="NaN"):
        d.fit(torch.full((50, 2), float("nan")), dt=DT)
    d.fit(demo(), dt=DT)
    with pytest.raises(ValueError, match="tau"):
        d.rollout(tau=0.0, steps=10, dt=DT)
    with pytest.raises(ValueError, match="tau"):
        d.rollout(tau=-1.0, steps=10, dt=DT)
    with pytest.raises(ValueError, match="dt"):
        d.rollout(steps=10, dt=-0.1)
    with pytest.raises(ValueError, match=r"goal must be"):
        d.rollout(goal=torch.zeros(3), steps=10, dt=DT)
    with pytest.raises(ValueError, match="do not broadcast"):
        d.rollout(goal=torch.zeros(3, 2), tau=torch.ones(4), steps=10, dt=DT)
    with pytest.raises(ValueError, match="learnable"):
        DMP(2, 10, learnable=("speed",))
    with pytest.raises(ValueError, match="alpha"):
        DMP(2, 10, alpha=-1.0)


def numpy_rk4(form, w, centers, widths, alpha, beta, alpha_s, x0, g, tau, steps, dt, v0):
    """Classic RK4 of the DMP equations with the phase in closed form (oracle)."""
    def deriv(t, x, v):
        s = math.exp(-alpha_s * t / tau)
        psi = np.exp(-((s - centers) ** 2) / (2 * widths))
        f = s * (w @ psi) / psi.sum()
        if form == "pastor":
            rhs = alpha * (g - x) - beta * v - alpha * (g - x0) * s + alpha * f
        else:
            amp = np.where(np.abs(g - x0) > 1e-10, g - x0, 1.0)
            rhs = alpha * (beta * (g - x) - v) + f * amp
        return v / tau, rhs / tau
    x, v = np.array(x0, float), np.array(v0, float)
    xs, accs = [x.copy()], []
    for k in range(steps - 1):
        t = k * dt
        k1 = deriv(t, x, v)
        k2 = deriv(t + dt / 2, x + dt / 2 * k1[0], v + dt / 2 * k1[1])
        k3 = deriv(t + dt / 2, x + dt / 2 * k2[0], v + dt / 2 * k2[1])
        k4 = deriv(t + dt, x + dt * k3[0], v + dt * k3[1])
        accs.append(k1[1])
        x = x + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        xs.append(x.copy())
    return np.array(xs)


@pytest.mark.parametrize("form", ["pastor", "ijspeert"])
def test_rk4_and_initial_velocity_match_numpy(form):
    d = DMP(2, 12, form, dtype=D64).fit(demo(), dt=DT)
    v0 = np.array([0.3, -0.2])
    x, xd, xdd = d.rollout(goal=torch.tensor([1.1, -0.3], dtype=D64), tau=1.3, steps=90, dt=DT, integrator="rk4",
                           v0=torch.as_tensor(v0) / 1.3)  # v0 of rollout is the real x'(0); the oracle's is tau x'(0)
    ref = numpy_rk4(form, d.weights.numpy(), d.basis.centers.numpy(), d.basis.width.numpy(), float(d.alpha),
                    float(d.beta), float(d.alpha_s), d.x0.numpy(), np.array([1.1, -0.3]), 1.3, 90, DT, v0)
    np.testing.assert_allclose(x.numpy(), ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(xd[0], torch.as_tensor(v0) / 1.3)  # x'(0) = v0 / tau
    # accelerations are the time derivative of the velocities (tau != 1)
    torch.testing.assert_close(xdd[1:-1], torch.gradient(xd, spacing=DT, dim=-2)[0][1:-1], atol=0.02 * float(xdd.abs().max()), rtol=0)


def test_given_derivatives_and_batched_fit_defaults():
    T_, dt = 200, 0.01
    t = torch.arange(T_, dtype=D64) * dt
    y = torch.stack([torch.sin(t) ** 2, t**2], -1)
    yd = torch.stack([torch.sin(2 * t), 2 * t], -1)
    ydd = torch.stack([2 * torch.cos(2 * t), 2 * torch.ones_like(t)], -1)
    d = DMP(2, 20, dtype=D64)
    f_fd, _ = d.target_forcing(y, dt=dt)
    f_an, _ = d.target_forcing(y, dt=dt, velocities=yd, accelerations=ydd)
    tau = (T_ - 1) * dt
    a, b = float(d.alpha), float(d.beta)
    s = torch.exp(-float(d.alpha_s) * t / tau)
    ref = (tau**2 * ydd + b * tau * yd) / a - (y[-1] - y) + (y[-1] - y[0]) * s[:, None]  # paper 004 eq. 3
    torch.testing.assert_close(f_an[0], ref)
    assert float((f_fd[0] - ref).abs().max()) > 1e-4  # finite differences differ: the given ones are used
    # a batch: weights, x0 and goal are the means over demos
    Y = torch.stack([demo(), demo(scale=1.4), demo(scale=0.7)])
    d.fit(Y, dt=DT)
    torch.testing.assert_close(d.weights, d.demo_weights(Y, dt=DT).mean(0))
    torch.testing.assert_close(d.x0, Y[:, 0].mean(0))
    torch.testing.assert_close(d.goal, Y[:, -1].mean(0))


def test_zero_amplitude_force_profile_in_both_formulations():
    z = torch.linspace(0, 1, T, dtype=D64)
    bump = (torch.sin(math.pi * z) ** 2)[:, None]  # starts and ends at 0 (paper 002's contact force)
    for form in ("pastor", "ijspeert"):
        d = DMP(1, 30, form, dtype=D64).fit(bump, dt=DT)
        x, *_ = d.rollout(steps=T, dt=DT, integrator="rk4")
        assert float((x - bump).pow(2).mean().sqrt()) < 5e-3, form


def test_batched_amplitude_scale():
    d = DMP(2, 10, dtype=D64).fit(demo(), dt=DT)
    goals = torch.tensor([[1.0, 0.0], [0.5, -1.0], [2.0, 2.0]], dtype=D64)
    sc = torch.tensor([[1.0, 2.0], [0.5, 1.0], [3.0, 0.0]], dtype=D64)
    x, *_ = d.rollout(goal=goals, scale=sc, steps=50, dt=DT)
    for i in range(3):
        torch.testing.assert_close(x[i], d.rollout(goal=goals[i], scale=sc[i], steps=50, dt=DT)[0])
    with pytest.raises(ValueError, match="scale"):
        d.rollout(scale=float("nan"), steps=10, dt=DT)
    with pytest.raises(ValueError, match="v0"):
        d.rollout(v0=torch.tensor([0.0, float("nan")]), steps=10, dt=DT)
    with pytest.raises(ValueError, match="v0"):
        d.rollout(goal=goals, v0=torch.zeros(4, 2), steps=10, dt=DT)
    with pytest.raises(ValueError, match="empty"):
        DMP(2, 10).fit(torch.zeros(0, 10, 2), dt=DT)


def test_spatial_scale_stretches_the_pastor_forcing_term_to_a_new_goal():
    """A goal moved along one DoF: with the scale the rollout is the demonstration stretched
    affinely along that DoF (exact for the Pastor form, whose forcing term is then ``c f``)."""
    d = DMP(2, 40, alpha=120.0, beta=20.0, dtype=D64).fit(demo(), dt=DT)
    x_demo, *_ = d.rollout(dt=DT)
    new_goal = d.goal.clone()
    new_goal[1] = d.x0[1] + 0.3 * (d.goal[1] - d.x0[1])
    c = spatial_scale(d, d.x0, new_goal)
    torch.testing.assert_close(c, torch.tensor([1.0, 0.3], dtype=D64))
    x, *_ = d.rollout(d.x0, new_goal, dt=DT, scale=c)
    stretched = d.x0[1] + 0.3 * (x_demo[:, 1] - d.x0[1])
    torch.testing.assert_close(x[:, 1], stretched, atol=1e-10, rtol=0)
    torch.testing.assert_close(x[:, 0], x_demo[:, 0])
    unscaled, *_ = d.rollout(d.x0, new_goal, dt=DT)
    assert float((unscaled[:, 1] - stretched).abs().max()) > 1e-2  # the absolute forcing term overshoots
    flat = DMP(1, 5, dtype=D64).fit(torch.zeros(T, 1, dtype=D64) + 0.5, dt=DT)
    assert float(spatial_scale(flat, torch.zeros(1), torch.ones(1))) == 1.0  # no demonstrated amplitude
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        spatial_scale(d, torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="min_amplitude"):
        spatial_scale(d, d.x0, d.goal, min_amplitude=0.0)


def test_coupled_rollout_from_the_robots_position_with_motion_scale():
    motion = DMP(2, 30, dtype=D64)
    c = CoupledDMP(motion, DMP(1, 20, dtype=D64)).fit(demo(), torch.ones(T, 1, dtype=D64), dt=DT)
    start = c.motion.x0 + torch.tensor([0.01, -0.02], dtype=D64)
    scale = torch.tensor([1.0, 0.5], dtype=D64)
    (x, _, _), _ = c.rollout(dt=DT, start=start, motion_scale=scale)
    (x_ref, _, _) = c.motion.rollout(dt=DT, start=start, scale=scale)
    torch.testing.assert_close(x, x_ref)
    torch.testing.assert_close(x[0], start)
    (x_unscaled, _, _), _ = c.rollout(dt=DT, start=start)
    assert float((x - x_unscaled)[:, 1].abs().max()) > 1e-3  # the scale reaches the motion DMP
    torch.testing.assert_close(x[:, 0], x_unscaled[:, 0])


# ---------------------------------------------------------------------------------------------- torch.func / torch.compile
# With validation off the rollout reads no value on the host: vmap / grad / jacrev run through it and
# torch.compile traces it whole.  Each transform is compared with the batched call or plain autograd.



def _func_dmp(form="pastor", seed=0):
    gen = torch.Generator().manual_seed(seed)
    alpha = torch.tensor([90.0, 100.0, 110.0]) if form == "pastor" else torch.tensor([24.0, 25.0, 26.0])
    d = DMP(3, 8, form, dtype=D64, alpha=alpha, beta=2 * alpha.sqrt() if form == "pastor" else alpha / 4)  # per-DoF gains
    with torch.no_grad():
        d.weights.copy_(torch.randn(3, 8, generator=gen, dtype=D64))
        d.x0.copy_(0.1 * torch.randn(3, generator=gen, dtype=D64))
    return d, gen


@pytest.fixture
def dynamo_reset():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
@pytest.mark.parametrize("form", ["pastor", "ijspeert"])
def test_vmap_over_goal_tau_weights_x0_and_start_matches_the_batched_rollout(form, integrator):
    d, gen = _func_dmp(form)
    B, kw = 4, dict(steps=25, dt=0.01, integrator=integrator)
    args = {"goal": 1.0 + torch.randn(B, 3, generator=gen, dtype=D64),
            "tau": 0.5 + torch.rand(B, generator=gen, dtype=D64),  # one () tensor tau per member inside vmap
            "weights": torch.randn(B, 3, 8, generator=gen, dtype=D64),
            "x0": 0.2 * torch.randn(B, 3, generator=gen, dtype=D64),
            "start": 0.2 * torch.randn(B, 3, generator=gen, dtype=D64)}
    for name, a in args.items():
        with tp.validate_args(False):
            got = torch.func.vmap(lambda v: d.rollout(**{name: v}, **kw))(a)
        ref = d.rollout(**{name: a}, **kw)
        for g_, r_ in zip(got, ref):
            torch.testing.assert_close(g_, r_, rtol=1e-12, atol=1e-12, msg=lambda m: f"{name}: {m}")
    # tau with dt = tau / (steps - 1): a tensor dt per member, as the loop of Python-number calls
    taus = args["tau"]
    with tp.validate_args(False):
        got = torch.func.vmap(lambda t: d.rollout(tau=t, steps=25, integrator=integrator)[0])(taus)
    ref = torch.stack([d.rollout(tau=float(t), steps=25, integrator=integrator)[0] for t in taus])
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)


def test_coupled_dmp_rollout_vmaps_over_tau():
    motion, gen = _func_dmp()
    force = DMP(1, 6, dtype=D64)
    with torch.no_grad():
        force.weights.copy_(torch.randn(1, 6, generator=gen, dtype=D64))
    c = CoupledDMP(motion, force)
    taus = 0.6 + torch.rand(3, generator=gen, dtype=D64)
    with tp.validate_args(False):
        (x, _, _), (f, _, _) = torch.func.vmap(lambda t: c.rollout(tau=t, steps=20, dt=0.01))(taus)
    (xr, _, _), (fr, _, _) = c.rollout(tau=taus, steps=20, dt=0.01)
    torch.testing.assert_close(x, xr, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(f, fr, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_grad_and_jacrev_through_the_rollout_match_autograd(integrator):
    d, gen = _func_dmp()
    target = torch.randn(20, 3, generator=gen, dtype=D64)
    goal = 1.0 + torch.randn(3, generator=gen, dtype=D64)
    point = {"goal": goal, "tau": torch.tensor(0.8, dtype=D64), "weights": torch.randn(3, 8, generator=gen, dtype=D64)}

    def loss(name, v):  # dt = tau / 19, a tensor: the positions are then the same in tau (time scaling), the velocities not
        x, xd, _ = d.rollout(**{"goal": goal, name: v}, steps=20, integrator=integrator)
        return (x + 0.1 * xd - target).pow(2).sum()

    for name, v in point.items():
        with tp.validate_args(False):
            g_func = torch.func.grad(lambda u: loss(name, u))(v)
        leaf = v.clone().requires_grad_(True)
        g_auto, = torch.autograd.grad(loss(name, leaf), leaf)
        torch.testing.assert_close(g_func, g_auto, rtol=1e-10, atol=1e-12)
        if name == "weights":  # (20, 3, 3, 8): the gradient above covers it
            continue
        def velocity(u, name=name):
            return d.rollout(**{"goal": goal, name: u}, steps=20, integrator=integrator)[1]

        with tp.validate_args(False):
            jac = torch.func.jacrev(velocity)(v)
        torch.testing.assert_close(jac, torch.autograd.functional.jacobian(velocity, v), rtol=1e-10, atol=1e-12)
    # the gradient in tau includes dt = tau / (steps - 1): check it against a central difference
    t0, eps = point["tau"], 1e-6
    fd = (loss("tau", t0 + eps) - loss("tau", t0 - eps)) / (2 * eps)
    with tp.validate_args(False):
        torch.testing.assert_close(torch.func.grad(lambda u: loss("tau", u))(t0), fd, rtol=1e-5, atol=1e-8)


def test_python_and_tensor_tau_give_the_same_rollout_and_validation_off_skips_the_value_checks():
    d, _ = _func_dmp()
    for integrator in ("euler", "rk4"):
        a = d.rollout(tau=0.9, steps=20, integrator=integrator)
        b = d.rollout(tau=torch.tensor(0.9, dtype=D64), steps=20, integrator=integrator)
        c = d.rollout(tau=0.9, steps=20, dt=torch.tensor(0.9 / 19, dtype=D64), integrator=integrator)
        for x, y, z in zip(a, b, c):
            assert torch.equal(x, y) and torch.equal(x, z)
    nan_goal = torch.tensor([float("nan"), 0.0, 0.0], dtype=D64)
    with pytest.raises(ValueError, match="goal contains NaN"):
        d.rollout(goal=nan_goal, steps=5, dt=0.01)
    with pytest.raises(ValueError, match="unstable"):
        d.rollout(tau=torch.tensor(0.01, dtype=D64), steps=10, dt=0.01)
    with tp.validate_args(False):
        x, _, _ = d.rollout(goal=nan_goal, steps=5, dt=0.01)  # not checked: the NaN propagates
        assert bool(torch.isnan(x[1:, 0]).all())
        with pytest.raises(ValueError, match="tau must be finite and > 0"):  # a Python number is checked always
            d.rollout(tau=-1.0, steps=5, dt=0.01)
        with pytest.raises(ValueError, match=r"goal must be \(\.\.\., 3\)"):  # shapes are checked always
            d.rollout(goal=torch.zeros(2, dtype=D64), steps=5, dt=0.01)
    with pytest.raises(TypeError, match="dt must be a number"):
        d.rollout(steps=5, dt=torch.ones(2, dtype=D64))


@needs_dynamo
@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_rollout_compiles_fullgraph_without_graph_breaks(integrator, dynamo_reset):
    d, gen = _func_dmp()

    def roll(goal, tau):
        return d.rollout(goal=goal, tau=tau, steps=20, dt=0.01, integrator=integrator)

    goal, tau = 1.0 + torch.randn(3, generator=gen, dtype=D64), torch.tensor(0.9, dtype=D64)
    with tp.validate_args(False):
        compiled = torch.compile(roll, fullgraph=True, backend="eager")  # fullgraph: any graph break raises
        for g_, t_ in ((goal, tau), (goal * 2, tau * 1.1)):
            for a, b in zip(compiled(g_, t_), roll(g_, t_)):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_the_doubling_scan_equals_the_step_loop(integrator, monkeypatch):
    """Small rollouts run the recursion as a log-depth scan, large ones step by step: the same states
    to rounding, for a batch with its own taus and starts (the drive then lacks the starts' batch dim)."""
    import torchprim.dmp as dmp_module

    d, gen = _func_dmp()
    kw = dict(tau=0.6 + torch.rand(2, 1, generator=gen, dtype=D64), start=0.1 * torch.randn(2, 3, 3, generator=gen, dtype=D64),
              v0=torch.randn(3, generator=gen, dtype=D64), steps=67, dt=0.01, integrator=integrator)
    scan = d.rollout(**kw)
    monkeypatch.setattr(dmp_module, "_SCAN_BUDGET", 0)  # every rollout steps
    loop = d.rollout(**kw)
    for a, b in zip(scan, loop):
        assert a.shape == (2, 3, 67, 3)
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
