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
