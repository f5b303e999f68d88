"""CUDA readiness: the hot paths run on CUDA tensors (device follows the inputs) and agree with the
CPU.  These run only where a CUDA device exists; this project's CI machines have none."""

import pytest
import torch

import torchprim as tp

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")

D64 = torch.float64
CUDA = torch.device("cuda")


def _demos(B=12, T=60, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, T, dtype=D64)
    amp = 1 + 0.1 * torch.randn(B, 1, D, generator=g, dtype=D64)
    return amp * torch.sin(2 * torch.pi * t)[None, :, None] + 0.01 * torch.randn(B, T, D, generator=g, dtype=D64)


def test_promp_fit_condition_and_log_prob_follow_the_device():
    Y = _demos()
    z = tp.phase_grid(60, dtype=D64)
    cpu = tp.ProMP(3, 8, dtype=D64).fit(Y)
    gpu = tp.ProMP(3, 8, dtype=D64).to(CUDA).fit(Y.to(CUDA))
    zo, yo = z[30:31], Y[0, 30:31]
    pc, pg = cpu.condition(zo, yo), gpu.condition(zo.to(CUDA), yo.to(CUDA))
    assert pg.mean.device.type == "cuda"
    torch.testing.assert_close(pg.mean_trajectory(z.to(CUDA)).cpu(), pc.mean_trajectory(z))
    torch.testing.assert_close(gpu.log_prob(Y.to(CUDA)).cpu(), cpu.log_prob(Y))
    ys = (pc.mean_trajectory(zo) + 0.1 * torch.randn(10000, 1, 3, dtype=D64))  # a batch of conditionings
    torch.testing.assert_close(gpu.condition(zo.to(CUDA), ys.to(CUDA)).mean.cpu(), cpu.condition(zo, ys).mean)


def test_gmm_em_and_gmr_follow_the_device():
    g = torch.Generator().manual_seed(1)
    x = torch.cat([torch.randn(200, 2, generator=g, dtype=D64) + c for c in (torch.tensor([0.0, 0.0]), torch.tensor([5.0, 5.0]))])
    init = torch.tensor([[0.5, 0.5], [4.5, 4.5]], dtype=D64)
    cpu = tp.GaussianMixture(2, 2, dtype=D64).fit(x, init_means=init)
    gpu = tp.GaussianMixture(2, 2, dtype=D64).to(CUDA).fit(x.to(CUDA), init_means=init.to(CUDA))
    assert gpu.means.device.type == "cuda"
    torch.testing.assert_close(gpu.means.cpu(), cpu.means)
    q = torch.linspace(-1, 6, 50, dtype=D64)[:, None]
    torch.testing.assert_close(gpu.regress(q.to(CUDA), [0])[0].cpu(), cpu.regress(q, [0])[0])


def test_dtw_phrip_and_dmp_follow_the_device():
    a, b = _demos(2, 80)[0], _demos(2, 50, seed=2)[1]
    rc, rg = tp.dtw(a, b, open_end=True), tp.dtw(a.to(CUDA), b.to(CUDA), open_end=True)
    torch.testing.assert_close(rg.distance.cpu(), rc.distance)
    torch.testing.assert_close(rg.phase.cpu(), rc.phase)
    X, F = _demos(), _demos(seed=3)
    cpu = tp.PHRIP(3, 3, 8, 20, dtype=D64).fit(X, F, dt=0.01)
    gpu = tp.PHRIP(3, 3, 8, 20, dtype=D64).to(CUDA).fit(X.to(CUDA), F.to(CUDA), dt=0.01)
    pc = cpu.condition(F[0, :20], reference=cpu.forces())
    pg = gpu.condition(F[0, :20].to(CUDA), reference=gpu.forces())
    torch.testing.assert_close(pg.mean.cpu(), pc.mean)
    d = tp.DMP(3, 10, dtype=D64).fit(X[0], dt=0.01)
    dg = tp.DMP(3, 10, dtype=D64).to(CUDA).fit(X[0].to(CUDA), dt=0.01)
    torch.testing.assert_close(dg.rollout(steps=60, dt=0.01)[0].cpu(), d.rollout(steps=60, dt=0.01)[0])


def test_cached_conditioner_batched_dtw_and_rk4_follow_the_device():
    Y = _demos()
    z = tp.phase_grid(60, dtype=D64)
    cpu = tp.ProMP(3, 8, dtype=D64).fit(Y)
    gpu = tp.ProMP(3, 8, dtype=D64).to(CUDA).fit(Y.to(CUDA))
    ys = Y[:, 30:32]  # (12, 2, 3): a batch of observation sets
    mc, cc = cpu.conditioner(noise=1e-4)(z[30:32], ys)
    mg, cg = gpu.conditioner(noise=1e-4)(z[30:32].to(CUDA), ys.to(CUDA))
    assert mg.device.type == "cuda"
    torch.testing.assert_close(mg.cpu(), mc)
    torch.testing.assert_close(cg.cpu(), cc)
    a, b = _demos(12, 40), _demos(12, 30, seed=4)  # 12 pairs: the batched path on both devices
    rc, rg = tp.dtw(a, b, open_end=True), tp.dtw(a.to(CUDA), b.to(CUDA), open_end=True)
    assert torch.equal(rg.distance.cpu(), rc.distance)
    assert all(torch.equal(p, q) for p, q in zip(rg.path, rc.path))
    d = tp.DMP(3, 10, dtype=D64).fit(Y[0], dt=0.01)
    dg = tp.DMP(3, 10, dtype=D64).to(CUDA).fit(Y[0].to(CUDA), dt=0.01)
    goals = Y[:, -1]
    torch.testing.assert_close(dg.rollout(goal=goals.to(CUDA), steps=60, dt=0.01, integrator="rk4")[0].cpu(),
                               d.rollout(goal=goals, steps=60, dt=0.01, integrator="rk4")[0])


def test_model_free_grid_controller_follows_the_device():
    from torchprim.modelfree import ModelFreeProMP

    g = torch.Generator().manual_seed(5)
    t = torch.linspace(0, 1, 40, dtype=D64)
    q = torch.randn(10, 1, 2, generator=g, dtype=D64) * torch.sin(torch.pi * t)[:, None] + 0.01 * torch.randn(10, 40, 2, generator=g, dtype=D64)
    qd = torch.gradient(q, spacing=0.025, dim=1)[0]
    u = -3.0 * q + 0.05 * torch.randn(10, 40, 2, generator=g, dtype=D64)
    grid = torch.linspace(0, 1, 101, dtype=D64)
    cpu = ModelFreeProMP(2, 6, dtype=D64).fit(q, qd, u, dt=0.025).controller(backup=tp.PD(20.0, 2.0), z_grid=grid)
    gpu = ModelFreeProMP(2, 6, dtype=D64).to(CUDA).fit(q.to(CUDA), qd.to(CUDA), u.to(CUDA), dt=0.025).controller(
        backup=tp.PD(20.0, 2.0), z_grid=grid.to(CUDA))
    z = torch.tensor([0.13, 0.5, 0.91], dtype=D64)
    uc = cpu(z, q[:3, 20], qd[:3, 20])
    ug = gpu(z.to(CUDA), q[:3, 20].to(CUDA), qd[:3, 20].to(CUDA))
    assert ug.device.type == "cuda"
    torch.testing.assert_close(ug.cpu(), uc)
