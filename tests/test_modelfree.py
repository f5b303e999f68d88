"""Model-free ProMP controller on a linear system with a known time-varying feedback law."""

import copy
import math
import pickle

import numpy as np
import pytest
import torch

import torchprim as tp
from torchprim.control import PD
from torchprim.modelfree import ModelFreeProMP
from conftest import needs_dynamo

D64 = torch.float64
T, DT, SUB = 101, 0.01, 20
t = torch.arange(T, dtype=D64) * DT
KP = 12 + 8 * torch.sin(math.pi * t)  # the true time-varying stiffness ...
KD = torch.full_like(t, 3.0)  # ... and damping
TARGET = 0.5 * torch.sin(2 * math.pi * t / ((T - 1) * DT))


def simulate(ctrl, B, gen):
    """Double integrator q'' = u, control held over each period and integrated exactly."""
    q = 0.3 * torch.randn(B, generator=gen, dtype=D64)
    qd = 0.5 * torch.randn(B, generator=gen, dtype=D64)
    Q, QD, U = [], [], []
    for k in range(T):
        u = ctrl(k, q, qd)
        Q.append(q)
        QD.append(qd)
        U.append(u)
        h = DT / SUB
        for _ in range(SUB):
            q, qd = q + h * qd + 0.5 * h * h * u, qd + h * u
    return torch.stack(Q, 1)[..., None], torch.stack(QD, 1)[..., None], torch.stack(U, 1)[..., None]


@pytest.fixture(scope="module")
def learned():
    gen = torch.Generator().manual_seed(0)
    demo_law = lambda k, q, qd: KP[k] * (TARGET[k] - q) - KD[k] * qd + 0.3 * torch.randn(q.shape, generator=gen, dtype=D64)
    Q, QD, U = simulate(demo_law, 300, gen)
    # cov_reg is relative to the mean weight variance (~1e3 here, dominated by the control weights):
    # 1e-11 is the absolute 1e-8 this test was written for
    mf = ModelFreeProMP(1, 25, margin=0.1, cov_reg=1e-11, dtype=D64).fit(Q, QD, U, dt=DT)
    return mf, (Q, QD, U)


def test_learned_gains_match_the_true_feedback_law(learned):
    mf, _ = learned
    z = tp.phase_grid(T, dtype=D64)
    torch.testing.assert_close(mf.stiffness(z)[:, 0, 0], KP, rtol=0.05, atol=0)
    torch.testing.assert_close(mf.damping(z)[:, 0, 0], KD, rtol=0.08, atol=0)
    g = mf.gains(z)
    k_true = KP * TARGET  # u = -kp q - kd qd + kp target
    assert float((g.k[:, 0] - k_true).abs().max()) < 0.1 * float(k_true.abs().max())
    assert float(g.cov[:, 0, 0].sqrt().mean()) == pytest.approx(0.3, rel=0.25)  # the demonstrators' noise


def test_rollout_reproduces_the_demonstrated_distribution(learned):
    mf, (Q, _, _) = learned
    gen = torch.Generator().manual_seed(1)
    c = mf.controller()
    z = tp.phase_grid(T, dtype=D64)
    Q2, _, _ = simulate(lambda k, q, qd: c(z[k].expand(q.shape), q[..., None], qd[..., None], sample=True,
                                           generator=gen)[..., 0], 300, gen)
    assert float((Q2.mean(0) - Q.mean(0)).abs().max()) < 0.03  # mean within 6 % of the 0.5 amplitude
    ratio = Q2.std(0) / Q.std(0)
    assert float(ratio.min()) > 0.8 and float(ratio.max()) < 1.25


def test_grid_controller_interpolates_the_exact_one(learned):
    mf, _ = learned
    exact = mf.controller()
    fast = mf.controller(z_grid=torch.linspace(0, 1, 201, dtype=D64))
    z = torch.tensor([0.0, 0.3, 0.5, 1.0], dtype=D64)
    q = torch.tensor([[0.1], [0.2], [-0.1], [0.0]], dtype=D64)
    qd = torch.zeros(4, 1, dtype=D64)
    torch.testing.assert_close(fast(z, q, qd), exact(z, q, qd), rtol=2e-3, atol=2e-3)
    on_grid = torch.linspace(0, 1, 201, dtype=D64)[[40, 100]]  # exactly on grid points: no interpolation error
    torch.testing.assert_close(fast.gains(on_grid).K, exact.gains(on_grid).K)
    # between grid points every gain is the linear interpolation of its two neighbours (brute force)
    grid = torch.linspace(0, 1, 201, dtype=D64)
    zq = torch.tensor([0.3013, 0.7777], dtype=D64)
    i = torch.searchsorted(grid, zq)  # right neighbours
    a = (zq - grid[i - 1]) / (grid[i] - grid[i - 1])
    g0, g1, got = exact.gains(grid[i - 1]), exact.gains(grid[i]), fast.gains(zq)
    for lo, hi, val in zip(g0, g1, got):
        aa = a.reshape(a.shape + (1,) * (lo.dim() - 1))
        torch.testing.assert_close(val, lo + aa * (hi - lo))
    # the grid buffers stay the source of the packed table: in-place edits, a state_dict round trip,
    # a dtype change and pickling all reach the interpolated gains
    other = mf.controller(z_grid=grid)
    with torch.no_grad():
        other.grid_K.mul_(2.0)
    torch.testing.assert_close(other.gains(zq).K, 2.0 * got.K)
    other.load_state_dict(fast.state_dict())
    torch.testing.assert_close(other.gains(zq).K, got.K)
    assert copy.deepcopy(other).to(torch.float32).gains(zq.float()).K.dtype == torch.float32  # a copy: .to() also converts the model
    clone = pickle.loads(pickle.dumps(fast))
    torch.testing.assert_close(clone.gains(zq).K, got.K)


def test_backup_weight_and_blending(learned):
    mf, _ = learned
    pd = PD(200.0, 30.0)
    c = mf.controller(backup=pd, gravity=lambda q: torch.zeros_like(q))
    z = torch.tensor([0.5, 0.5], dtype=D64)
    g = mf.gains(z)
    near = g.mean_x  # the ProMP mean state
    far = g.mean_x + 50 * g.scale_tril_x.diagonal(dim1=-2, dim2=-1)  # far outside the demonstrations
    w_near = c.backup_weight(z, near[..., :1], near[..., 1:])
    w_far = c.backup_weight(z, far[..., :1], far[..., 1:])
    torch.testing.assert_close(w_near, torch.ones(2, dtype=D64))
    torch.testing.assert_close(w_far, torch.zeros(2, dtype=D64))
    u_far = c(z, far[..., :1], far[..., 1:])
    u_pd = pd(far[..., :1], far[..., 1:], g.mean_x[..., :1], g.mean_x[..., 1:])
    torch.testing.assert_close(u_far, u_pd)  # far away only the backup PD acts
    # in between the weight decreases monotonically with the distance
    ws = [float(c.backup_weight(z[:1], (g.mean_x + s * g.scale_tril_x.diagonal(dim1=-2, dim2=-1))[:1, :1],
                                (g.mean_x + s * g.scale_tril_x.diagonal(dim1=-2, dim2=-1))[:1, 1:])) for s in np.linspace(0, 6, 25)]
    assert all(a >= b - 1e-12 for a, b in zip(ws, ws[1:])) and ws[0] == 1.0 and ws[-1] < 1e-6


def test_gradcheck_controller(learned):
    mf, _ = learned
    c = mf.controller(backup=PD(50.0, 5.0))
    z = torch.tensor([0.3, 0.6], dtype=D64)
    g = mf.gains(z)
    q = (g.mean_x[..., :1] + 2.5 * g.scale_tril_x[..., 0, :1]).clone().requires_grad_(True)  # inside the blend zone
    qd = g.mean_x[..., 1:].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: c(z, a, b), (q, qd))


def test_forces_in_the_state_and_bad_inputs(gen):
    B = 50
    q = torch.randn(B, 20, 2, generator=gen, dtype=D64).cumsum(1) * 0.01
    qd = torch.gradient(q, spacing=0.01, dim=1)[0]
    f = torch.randn(B, 20, 3, generator=gen, dtype=D64)
    u = torch.randn(B, 20, 2, generator=gen, dtype=D64)
    mf = ModelFreeProMP(2, 5, n_force=3, dtype=D64).fit(q, qd, u, f, dt=0.01)
    assert mf.n_state == 7 and mf.features(torch.linspace(0, 1, 4)).shape == (4, 9, 2 * 5 + 5 * 5)
    g = mf.gains(torch.tensor([0.5]))
    assert g.K.shape == (1, 2, 7) and g.cov.shape == (1, 2, 2)
    c = mf.controller()
    assert c(torch.tensor(0.5), q[0, 3], qd[0, 3], f[0, 3]).shape == (2,)
    with pytest.raises(ValueError, match="pass f"):
        c(torch.tensor(0.5), q[0, 3], qd[0, 3])
    with pytest.raises(ValueError, match="pass forces"):
        ModelFreeProMP(2, 5, n_force=3).fit(q, qd, u, dt=0.01)
    with pytest.raises(ValueError, match=r"u must be \(B, T, 2\)"):
        ModelFreeProMP(2, 5).fit(q, qd, u[..., :1], dt=0.01)
    with pytest.raises(ValueError, match="dt"):
        ModelFreeProMP(2, 5).fit(q, qd, u, dt=0.0)
    bad = q.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        ModelFreeProMP(2, 5).fit(bad, qd, u, dt=0.01)
    with pytest.raises(ValueError, match="support"):
        mf.controller(support=(0.9, 0.5))
    with pytest.raises(ValueError, match=r"gravity\(q\) must return finite \(\.\.\., 2\)"):
        mf.controller(backup=PD(10.0, 1.0), gravity=lambda q: torch.zeros(3, dtype=D64))(
            torch.tensor(0.5), q[0, 3], qd[0, 3], f[0, 3])


# ---------------------------------------------------------------- the per-step path: validation off, torch.func, compile

import torchprim.modelfree as MF


@pytest.fixture(scope="module")
def arm():
    """A 3-DoF state-action ProMP (stiff tracking of random smooth paths) and its grid controller."""
    gen = torch.Generator().manual_seed(7)
    t = torch.linspace(0, 1, 60, dtype=D64)
    q = 0.5 * torch.randn(24, 1, 3, generator=gen, dtype=D64) * torch.sin(math.pi * t)[:, None] \
        + 0.02 * torch.randn(24, 60, 3, generator=gen, dtype=D64).cumsum(1)
    qd = torch.gradient(q, spacing=1 / 59, dim=1)[0]
    u = -40 * q - 4 * qd + 0.1 * torch.randn(q.shape, generator=gen, dtype=D64)
    mf = ModelFreeProMP(3, 8, dtype=D64, cov_reg=1e-6).fit(q, qd, u, dt=1 / 59)
    return mf, q, qd


def _states(mf, n, gen, spread=3.0):
    """Phases in and beyond [0, 1] and states around the ProMP mean, many inside the blend zone."""
    z = torch.rand(n, generator=gen, dtype=D64) * 1.2 - 0.1
    g = mf.gains(z.clamp(0, 1))
    s = spread * torch.rand(n, 1, generator=gen, dtype=D64)
    x = g.mean_x + s * (g.scale_tril_x @ torch.randn(n, 6, 1, generator=gen, dtype=D64)).squeeze(-1)
    return z, x[:, :3].contiguous(), x[:, 3:].contiguous()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_numpy_step_equals_the_torch_path(arm, gen, dtype, monkeypatch):
    """One CPU state goes through NumPy; it agrees with the torch path up to rounding, for scalar and
    diagonal backup gains, with gravity and without a backup; anything to differentiate (or a batch,
    or sampling) takes the torch path."""
    mf, _, _ = arm
    grid = torch.linspace(0, 1, 101, dtype=D64)
    z, q, qd = (t.to(dtype) for t in _states(mf, 40, gen))
    tol = dict(rtol=1e-12, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-3)
    for backup, grav in [(PD(60.0, 6.0), None), (PD(torch.tensor([40.0, 60.0, 80.0]), 5.0), lambda q: 0.5 * q.sin()),
                         (None, None)]:
        c = copy.deepcopy(mf).controller(backup=backup, gravity=grav, z_grid=grid).to(dtype)  # .to() converts the model too
        c._fresh_table()  # (forward does this first: .to() replaced the grid buffers)
        assert c._numpy_step(z[0], q[0], qd[0], None) is not None  # the NumPy step applies here
        fast = torch.stack([c(z[n], q[n], qd[n]) for n in range(40)])
        monkeypatch.setattr(MF, "_NUMPY_STEP", False)
        ref = torch.stack([c(z[n], q[n], qd[n]) for n in range(40)])
        monkeypatch.setattr(MF, "_NUMPY_STEP", True)
        assert fast.dtype == dtype and fast.shape == (40, 3)
        torch.testing.assert_close(fast, ref, **tol)
        torch.testing.assert_close(c(z, q, qd), ref, **tol)  # the batched call (torch) agrees too
        if backup is not None:
            w = c.backup_weight(z, q, qd)
            assert bool(((w > 0) & (w < 1)).any()) and bool((w == 1).any())  # the blend is exercised
    c = mf.controller(backup=PD(60.0, 6.0), z_grid=grid)
    qg = q[0].double().clone().requires_grad_(True)
    assert c(z[0].double(), qg, qd[0].double()).grad_fn is not None  # autograd: the torch path
    assert c._numpy_step(z[0].double(), qg, qd[0].double(), None) is None
    assert c._numpy_step(z[:2].double(), q[:2].double(), qd[:2].double(), None) is None  # a batch
    # an in-place edit of the grid reaches the NumPy step (the table is rebuilt from the buffers)
    before = c(z[3].double(), q[3].double(), qd[3].double())
    with torch.no_grad():
        c.grid_k.add_(1.0)
    after = c(z[3].double(), q[3].double(), qd[3].double())
    w = c.backup_weight(z[3].double(), q[3].double(), qd[3].double())
    torch.testing.assert_close(after - before, w.expand(3), rtol=1e-9, atol=1e-9)


def test_grid_controller_validation_switch(arm):
    mf, q, qd = arm
    c = mf.controller(backup=PD(60.0, 6.0), z_grid=torch.linspace(0, 1, 51, dtype=D64))
    z = torch.tensor(0.5, dtype=D64)
    bad = q[0, 30].clone()
    bad[1] = float("nan")
    for state in ((bad, qd[0, 30]), (bad[None], qd[0, 30][None])):  # the NumPy step and the torch path
        with pytest.raises(ValueError, match="NaN"):
            c(z, *state)
        with tp.validate_args(False):
            assert bool(torch.isnan(c(z, *state)).all())  # not caught: the NaN propagates
    with pytest.raises(ValueError, match="increasing"):
        mf.controller(z_grid=torch.tensor([0.0, 0.5, 0.4], dtype=D64))


def test_grid_controller_under_vmap_and_grad(arm, gen):
    """With validation off the torch path runs under torch.func: vmap over states equals the batched
    call, grad w.r.t. the state equals autograd."""
    mf, _, _ = arm
    c = mf.controller(backup=PD(60.0, 6.0), gravity=lambda q: 0.5 * q.sin(), z_grid=torch.linspace(0, 1, 101, dtype=D64))
    z, q, qd = _states(mf, 16, gen)
    with tp.validate_args(False):
        torch.testing.assert_close(torch.func.vmap(c)(z, q, qd), c(z, q, qd), rtol=1e-13, atol=1e-12)
        grad = torch.func.grad(lambda a: c(z[3], a, qd[3]).sum())(q[3])
        jac = torch.func.jacrev(lambda a: c(z[3], a, qd[3]))(q[3])
    a = q[3].clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(c(z[3], a, qd[3]).sum(), a)
    torch.testing.assert_close(grad, ref)
    torch.testing.assert_close(jac.sum(0), ref)


@needs_dynamo
def test_grid_controller_compiles_fullgraph(arm, gen, fresh_dynamo, monkeypatch):
    """With validation off torch.compile(fullgraph=True) traces one control step (and a batch) of the
    controller with its backup-PD blend, without graph breaks; the compiled call equals the eager
    torch path bitwise and the NumPy step up to rounding."""
    mf, _, _ = arm
    c = mf.controller(backup=PD(60.0, 6.0), gravity=lambda q: 0.5 * q.sin(), z_grid=torch.linspace(0, 1, 101, dtype=D64))
    z, q, qd = _states(mf, 8, gen)
    step = torch.compile(c, fullgraph=True, backend="eager")
    with tp.validate_args(False):
        got = [step(z[n], q[n], qd[n]) for n in range(8)]
        batch = step(z, q, qd)
        numpy_step = torch.stack([c(z[n], q[n], qd[n]) for n in range(8)])
        monkeypatch.setattr(MF, "_NUMPY_STEP", False)
        for n in range(8):
            assert torch.equal(got[n], c(z[n], q[n], qd[n]))
        assert torch.equal(batch, c(z, q, qd))
    torch.testing.assert_close(torch.stack(got), numpy_step, rtol=1e-12, atol=1e-10)


def test_learnable_backup_gains_keep_their_gradient(arm):
    """A backup PD gain that requires grad sends a single CPU state to the torch path (the NumPy step
    would drop the gain's gradient): far from the demos the command is the PD law, d u / d kp = -(q - q*)."""
    mf, q, qd = arm
    kp = torch.tensor(60.0, dtype=D64, requires_grad=True)
    c = mf.controller(backup=PD(kp, 6.0), z_grid=torch.linspace(0, 1, 101, dtype=D64))
    z, qq, qdd = torch.tensor(0.5, dtype=D64), q[0, 30] + 3.0, qd[0, 30]
    out = c(z, qq, qdd)
    assert out.grad_fn is not None
    out.sum().backward()
    assert kp.grad is not None and torch.isfinite(kp.grad) and kp.grad != 0
    with torch.no_grad():  # nothing to differentiate: the NumPy step, the same command
        torch.testing.assert_close(c(z, qq, qdd), out.detach())
