"""IP / pHRIP / pHRIP-q against a brute-force joint Gaussian and on synthetic two-target data."""

import math

import numpy as np
import pytest
import torch

from mujoco_scenes import TWO_LINK
from torchprim.kinematics import Kinematics
from torchprim.phrip import PHRIP, InteractionPrimitive, PHRIPq, TauModel, resample

D64 = torch.float64
DT = 0.01


def two_target(gen, B=40, T=150):
    """Reach up, then left (target 0) or right (target 1); the same first 40 % for both.
    The user pushes the handle sideways towards the target from the start: the force reveals it."""
    t = torch.linspace(0, 1, T, dtype=D64)
    side = torch.where(torch.arange(B) % 2 == 0, -1.0, 1.0).to(D64)
    up = (3 * t**2 - 2 * t**3)
    lateral = torch.clamp((t - 0.4) / 0.6, 0, 1) ** 2 * (3 - 2 * torch.clamp((t - 0.4) / 0.6, 0, 1))
    amp = 0.4 + 0.03 * torch.randn(B, generator=gen, dtype=D64)
    x = side[:, None] * amp[:, None] * lateral
    y = 0.5 * up[None] * (1 + 0.03 * torch.randn(B, 1, generator=gen, dtype=D64))
    traj = torch.stack([x, y], -1)  # (B, T, 2)
    fx = side[:, None] * (2.0 + 0.2 * torch.randn(B, 1, generator=gen, dtype=D64)) * torch.sin(math.pi * t)
    fy = 3.0 * torch.sin(math.pi * t)[None].expand(B, T) + 0.1 * torch.randn(B, T, generator=gen, dtype=D64)
    forces = torch.stack([fx, fy], -1)  # (B, T, 2)
    return traj, forces, side


def test_phrip_conditioning_equals_brute_force_joint_gaussian(gen):
    traj, forces, _ = two_target(gen, B=30)
    ph = PHRIP(2, 2, n_basis=10, force_samples=20, cov_reg=1e-4, dtype=D64).fit(traj, forces, dt=DT)
    rho = torch.tensor([0.05, 0.12, 0.164, 0.222], dtype=D64)  # (z - 1) rho not whole numbers: round != floor
    Fobs = forces[0, [7, 15, 24, 33]]
    post = ph.condition(Fobs, rho=rho, noise=1e-2)
    # Omega from eq. 12 by hand: row (k, x) picks the force sample of channel k at the phase rho_x,
    # sample j of the z resampled forces sitting at time fraction j / (z - 1)
    z, d = 20, 2
    Om = np.zeros((4 * d, d * z + 2 * 10))
    for k in range(d):
        for x in range(4):
            Om[k * 4 + x, k * z + int(np.floor((z - 1) * float(rho[x]) + 0.5))] = 1.0
    mu, S = ph.mean.numpy(), ph.covariance.numpy()
    chi = Fobs.T.flatten().numpy()
    A = 1e-2 * np.eye(8) + Om @ S @ Om.T
    np.testing.assert_allclose(post.mean.numpy(), mu + S @ Om.T @ np.linalg.solve(A, chi - Om @ mu), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(post.covariance.numpy(), S - S @ Om.T @ np.linalg.solve(A, Om @ S), rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(ph.observation_matrix(rho), torch.as_tensor(Om[:, :]))


def test_force_only_picks_the_target_while_position_only_ip_averages(gen):
    traj, forces, side = two_target(gen)
    ph = PHRIP(2, 2, n_basis=20, force_samples=50, dtype=D64, cov_reg=1e-6).fit(traj[2:], forces[2:], dt=DT)
    ip = InteractionPrimitive(2, n_basis=20, dtype=D64, cov_reg=1e-6).fit(traj[2:], dt=DT)
    T = traj.shape[1]
    for i in (0, 1):  # held-out demos, one per target
        for frac in (0.1, 0.2, 0.3):
            k = int(frac * T)
            rho = torch.arange(1, k + 1, dtype=D64) / T  # phase of the observed samples
            post = ph.condition(forces[i, :k], rho=rho, noise=1e-2)
            x, *_ = post.generate(goal=traj[i, -1], steps=T - k + 1, dt=DT, start=traj[i, k - 1], rho_last=rho[-1])
            # the generated path bends towards the right side before the goal is reached
            mid = x[(T - k) // 2 + 10, 0]
            assert float(torch.sign(mid)) == float(side[i]), (i, frac)
            # IP with the same partial trajectory (identical for both targets up to 40 %): averages
            post_ip = ip.condition(traj[i, :k], dt=DT, rho=rho, noise=1e-4)
            g = post_ip.goal_mean()
            assert abs(float(g[0])) < 0.15  # the goal estimate sits between the two targets
    # the conditioned force profile follows the observed one where observed
    k = int(0.3 * T)
    post = ph.condition(forces[0, :k], rho=torch.arange(1, k + 1, dtype=D64) / T, noise=1e-2)
    Fr = post.forces()  # (z, d)
    ref = resample(forces[0], 50)
    assert float((Fr[3:14] - ref[3:14]).abs().max()) < 0.3


def test_dtw_phase_and_force_plus_trajectory(gen):
    traj, forces, side = two_target(gen)
    ph = PHRIP(2, 2, n_basis=20, force_samples=50, dtype=D64).fit(traj[2:], forces[2:], dt=DT)
    T = traj.shape[1]
    k = int(0.3 * T)
    reference = forces[2]  # a recorded reference trial (same target as demo 0)
    post = ph.condition(forces[0, :k], reference=reference, noise=1e-2)
    rho = post.phase
    assert float(rho[-1]) == pytest.approx(k / T, abs=0.05)  # DTW recovers the phase
    post2 = ph.condition(forces[0, :k], rho=torch.arange(1, k + 1, dtype=D64) / T, trajectory=traj[0, :k], dt=DT,
                            goal=traj[2, -1], noise=1e-2)
    x, *_ = post2.generate(goal=traj[2, -1], steps=T - k + 1, dt=DT, start=traj[0, k - 1], rho_last=torch.tensor(k / T))
    assert float((x[-1] - traj[0, -1]).norm()) < 0.1
    # batched observation sets in one call equal single calls
    Fb = torch.stack([forces[0, :k], forces[1, :k]])
    rb = (torch.arange(1, k + 1, dtype=D64) / T).expand(2, k)
    pb = ph.condition(Fb, rho=rb, noise=1e-2)
    for j in range(2):
        pj = ph.condition(Fb[j], rho=rb[j], noise=1e-2)
        torch.testing.assert_close(pb.mean[j], pj.mean)


def test_phrip_q_matches_cartesian_phrip_through_fk(gen):
    kin = Kinematics.from_mjcf(TWO_LINK, end="tip")
    traj, forces, side = two_target(gen, B=20, T=100)
    # the planar arm works in the x-z plane: put the reach there, around a point in the workspace
    cart = torch.stack([0.3 + 0.4 * traj[..., 0], torch.zeros_like(traj[..., 0]), 0.65 + 0.5 * traj[..., 1]], -1)
    ik = kin.ik_trajectory(cart, q0=torch.tensor([0.6, -1.2], dtype=D64), tol=1e-8, damping=1e-3)  # Cartesian -> joint demos
    assert bool(ik.converged.all())
    q = ik.q
    phq = PHRIPq(kin, 2, n_basis=20, force_samples=40, dtype=D64).fit(q[1:], forces[1:], dt=DT)
    phc = PHRIP(2, 2, n_basis=20, force_samples=40, dtype=D64).fit(cart[1:, :, [0, 2]], forces[1:], dt=DT)
    k = 30
    rho = torch.arange(1, k + 1, dtype=D64) / 100
    pq = phq.condition(forces[0, :k], rho=rho, noise=1e-2)
    pc = phc.condition(forces[0, :k], rho=rho, noise=1e-2)
    xq, *_ = pq.generate(goal=q[0, -1], steps=71, dt=DT, start=q[0, k - 1], rho_last=rho[-1])
    xc, *_ = pc.generate(goal=cart[0, -1, [0, 2]], steps=71, dt=DT, start=cart[0, k - 1, [0, 2]], rho_last=rho[-1])
    fk = phq.cartesian(xq)[..., [0, 2]]
    assert float((fk - xc).norm(dim=-1).mean()) < 0.03
    assert float((fk[-1] - cart[0, -1, [0, 2]]).norm()) < 0.03


def test_tau_model_and_bad_inputs(gen):
    tm = TauModel()
    assert float(tm(torch.tensor(0.0)).detach()) == pytest.approx(2.22 + 0.4684)
    g = torch.tensor([100.0, 300.0])
    out = tm(g)
    torch.testing.assert_close(out, 2.22 * torch.exp(-0.01292 * g) + 0.4684 * torch.exp(-0.001595 * g))
    out.sum().backward()
    assert all(p.grad is not None for p in tm.parameters())
    traj, forces, _ = two_target(gen, B=6, T=40)
    ph = PHRIP(2, 2, n_basis=5, force_samples=10, dtype=D64).fit(traj, forces, dt=DT)
    with pytest.raises(ValueError, match=r"forces must be \(\.\.\., v, 2\)"):
        ph.condition(forces[0, :5, :1], rho=torch.linspace(0.1, 0.2, 5))
    with pytest.raises(ValueError, match="empty observation"):
        ph.condition(forces[0, :0], rho=torch.zeros(0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ph.condition(forces[0, :3], rho=torch.tensor([0.1, 0.5, 1.2]))
    with pytest.raises(ValueError, match="rho .* or a reference"):
        ph.condition(forces[0, :3])
    with pytest.raises(ValueError, match="one force record per trajectory"):
        PHRIP(2, 2).fit(traj, forces[:4], dt=DT)
    with pytest.raises(ValueError, match="gamma"):
        tm(torch.tensor([-1.0]))



def test_forcing_term_likelihood_is_exact_on_dmp_generated_data():
    """For a trajectory generated by the Pastor DMP itself, the observation model of IP / pHRIP F+T
    holds: (tau^2 y'' + D tau y') / K + y - x0 s = s phi(s)^T w + (1 - s) g."""
    from torchprim.dmp import DMP
    from torchprim.phrip import _forcing_observation, _phase_rows

    dmp = DMP(2, 8, "pastor", alpha=80.0, beta=20.0, alpha_s=1.0, dtype=D64)
    gen = torch.Generator().manual_seed(5)
    w = torch.randn(2, 8, generator=gen, dtype=D64) * 0.3
    x0 = torch.tensor([0.1, -0.2], dtype=D64)
    g = torch.tensor([0.6, 0.4], dtype=D64)
    T, dt = 2001, 0.0005
    tau = torch.tensor((T - 1) * dt, dtype=D64)
    y, *_ = dmp.rollout(x0, g, tau, T, dt, weights=w, integrator="rk4")
    idx = torch.arange(100, 1500, 50)
    rho = idx.to(D64) / (T - 1)
    s = torch.exp(-dmp.alpha_s * rho)
    chi = _forcing_observation(dmp, y, dt, tau, torch.exp(-dmp.alpha_s * torch.arange(T, dtype=D64) / (T - 1)), x0)[idx]
    Hw = _phase_rows(dmp, s, 2, torch.arange(2))  # (2 v, 2 M)
    pred = (Hw @ w.flatten()).reshape(2, -1).T + (1 - s)[:, None] * g  # (v, 2)
    torch.testing.assert_close(chi, pred, atol=2e-4, rtol=0)


def test_resample_interpolates_and_rollout_starts_at_start():
    x = torch.tensor([[0.0], [1.0], [4.0]], dtype=D64)
    torch.testing.assert_close(resample(x, 5), torch.tensor([[0.0], [0.5], [1.0], [2.5], [4.0]], dtype=D64))
    from torchprim.dmp import DMP

    d = DMP(1, 5, dtype=D64)
    x, *_ = d.rollout(torch.zeros(1), torch.ones(1), 1.0, 20, 0.05, start=torch.tensor([0.3], dtype=D64), t0=0.4)
    assert float(x[0, 0]) == 0.3


def test_generate_is_batched_over_observation_sets(gen):
    traj, forces, side = two_target(gen)
    ph = PHRIP(2, 2, n_basis=20, force_samples=50, dtype=D64).fit(traj[2:], forces[2:], dt=DT)
    T = traj.shape[1]
    ks = (20, 30)
    posts, outs = [], []
    k = 30
    Fb = torch.stack([forces[0, :k], forces[1, :k]])
    rb = (torch.arange(1, k + 1, dtype=D64) / T).expand(2, k)
    pb = ph.condition(Fb, rho=rb, noise=1e-2)
    cur = traj[:2, k - 1]
    xb, *_ = pb.generate(traj[:2, 0], traj[:2, -1], steps=50, dt=DT, start=cur, rho_last=rb[:, -1])
    for j in range(2):
        pj = ph.condition(Fb[j], rho=rb[j], noise=1e-2)
        xj, *_ = pj.generate(traj[j, 0], traj[j, -1], steps=50, dt=DT, start=cur[j], rho_last=rb[j, -1])
        torch.testing.assert_close(xb[j], xj)
    with pytest.raises(ValueError, match="rho_last"):
        pb.generate(goal=traj[:2, -1], steps=5, dt=DT, start=cur, rho_last=torch.tensor([2.0, 0.1]))
    with pytest.raises(ValueError, match="dt"):
        pb.generate(goal=traj[:2, -1], steps=5, dt=-1.0, start=cur, rho_last=rb[:, -1])


def test_ip_generate_continues_its_own_rollout_from_a_phase(gen):
    """Continuing IP's mean DMP from its own state at step k (position, velocity, phase k / (T - 1))
    gives the tail of the full rollout: the same integration, started later."""
    traj, _, _ = two_target(gen)
    ip = InteractionPrimitive(2, 12, dtype=D64).fit(traj, dt=DT)
    T = traj.shape[1]
    tau = torch.tensor((T - 1) * DT, dtype=D64)
    x, xd, _ = ip.generate(traj[0, 0], tau=tau, steps=T, dt=DT)
    k = 60
    tail, *_ = ip.generate(traj[0, 0], tau=tau, steps=T - k, dt=DT, start=x[k], v0=xd[k],
                           rho_last=torch.tensor(k / (T - 1), dtype=D64))
    torch.testing.assert_close(tail, x[k:], atol=1e-9, rtol=0)
    # a start without rho_last begins at phase 0, from that start
    head, *_ = ip.generate(steps=10, dt=DT, start=x[k])
    torch.testing.assert_close(head[0], x[k], atol=0, rtol=0)
    with pytest.raises(ValueError, match="rho_last"):
        ip.generate(steps=10, dt=DT, rho_last=1.5)


def test_batched_tau_with_v0_matches_single_calls(gen):
    """One tau per batch member with a current velocity (B = n = 2, where a misaligned broadcast
    would pass silently): batched continuations equal the per-member calls, for pHRIP and IP."""
    traj, forces, _ = two_target(gen)
    ph = PHRIP(2, 2, n_basis=12, force_samples=30, dtype=D64).fit(traj[2:], forces[2:], dt=DT)
    ip = InteractionPrimitive(2, 12, dtype=D64).fit(traj[2:], dt=DT)
    k, T = 40, traj.shape[1]
    rho = (torch.arange(k, dtype=D64) / (T - 1)).expand(2, k)
    post = ph.condition(forces[:2, :k], rho=rho, noise=1e-2)
    ip_post = ip.condition(traj[:2, :k], dt=DT, rho=rho)
    tau = torch.tensor([1.2, 1.7], dtype=D64)
    cur, v0, x0 = traj[:2, k - 1], (traj[:2, k - 1] - traj[:2, k - 2]) / DT, traj[:2, 0]
    goal = traj[:2, -1]
    xb, *_ = post.generate(x0, goal, tau, 30, DT, start=cur, v0=v0, rho_last=rho[:, -1])
    ib, *_ = ip_post.generate(x0, goal, tau, 30, DT, start=cur, v0=v0, rho_last=rho[:, -1])
    for j in range(2):
        pj = ph.condition(forces[j, :k], rho=rho[j], noise=1e-2)
        xj, *_ = pj.generate(x0[j], goal[j], tau[j], 30, DT, start=cur[j], v0=v0[j], rho_last=rho[j, -1])
        torch.testing.assert_close(xb[j], xj)
        ij, *_ = ip.condition(traj[j, :k], dt=DT, rho=rho[j]).generate(x0[j], goal[j], tau[j], 30, DT, start=cur[j], v0=v0[j],
                                                                   rho_last=rho[j, -1])
        torch.testing.assert_close(ib[j], ij)
    # the goal override is where the continuation settles
    far, *_ = ip_post.generate(x0, goal, tau, 2000, DT, start=cur, v0=v0, rho_last=rho[:, -1])
    torch.testing.assert_close(far[:, -1], goal, atol=2e-3, rtol=0)


def test_condition_without_host_reads_when_validation_is_off(gen):
    """With validation off and a given phase, pHRIP conditioning (force only and force + trajectory)
    reads no tensor on the host: it runs under torch.func.vmap and equals the batched call.  The value
    checks (phase range, tau > 0, finite goal) are skipped then; the DTW phase stays host code."""
    import torchprim as tp

    traj, forces, _ = two_target(gen, B=12, T=60)
    ph = PHRIP(2, 2, n_basis=8, force_samples=15, dtype=D64).fit(traj[2:], forces[2:], dt=DT)
    k = 20
    rho = (torch.arange(1, k + 1, dtype=D64) / 60).expand(2, k)
    F, Y, goal = forces[:2, :k], traj[:2, :k], traj[2:4, -1]
    with tp.validate_args(False):
        vm = torch.func.vmap(lambda f, r: ph.condition(f, rho=r, noise=1e-2).mean)(F, rho)
        vm_ft = torch.func.vmap(lambda f, r, y, g: ph.condition(f, rho=r, trajectory=y, dt=DT, goal=g, noise=1e-2).mean)(
            F, rho, Y, goal)
        out_of_range = ph.condition(F[0], rho=rho[0] + 2.0, noise=1e-2)  # not checked: a clamped force sample
    torch.testing.assert_close(vm, ph.condition(F, rho=rho, noise=1e-2).mean, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(vm_ft, ph.condition(F, rho=rho, trajectory=Y, dt=DT, goal=goal, noise=1e-2).mean,
                               rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out_of_range.mean, ph.condition(F[0], rho=torch.ones(k, dtype=D64), noise=1e-2).mean)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ph.condition(F[0], rho=rho[0] + 2.0)
