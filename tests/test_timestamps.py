"""Timestamps in every fit: uneven sampling and different durations give the right model.

References: the analytic profile the demos were sampled from, fits of uniformly sampled copies of
the same movements (where ``times = t0 + k dt`` must reproduce the ``dt`` fit exactly), and
per-demo fits in a loop (different lengths).
"""

import math

import pytest
import torch

import torchprim as tp
from torchprim.data import Demonstrations

D64 = torch.float64


def profile(z):
    """Minimum-jerk-like rise from 0 to 1 over the phase."""
    return z - torch.sin(2 * math.pi * z) / (2 * math.pi)


def two_rate_times(duration=2.0):
    """200 Hz for the first half of the movement, then 50 Hz (the issue's example)."""
    h = duration / 2
    fast = torch.arange(round(h * 200), dtype=D64) / 200
    slow = h + torch.arange(round(h * 50) + 1, dtype=D64) / 50
    return torch.cat([fast, slow])


def uneven_demos(gen, n=5, noise=1e-3):
    demos, times = [], []
    for i in range(n):
        t = two_rate_times(1.8 + 0.1 * i) + 100.0 * i  # different durations and clock offsets
        z = (t - t[0]) / (t[-1] - t[0])
        y = torch.stack([profile(z), 0.5 * profile(z) ** 2], -1)
        demos.append(y + noise * torch.randn(y.shape, generator=gen, dtype=D64))
        times.append(t)
    return demos, times


# ---------------------------------------------------------------------------------------------- ProMP


def test_promp_uneven_sampling_matches_the_truth(gen):
    demos, times = uneven_demos(gen)
    q = torch.tensor([0.25, 0.5, 0.75], dtype=D64)
    truth = profile(q)
    by_index = tp.ProMP(n_dof=2, n_basis=20).fit(demos).mean_trajectory(q)[:, 0]
    by_time = tp.ProMP(n_dof=2, n_basis=20).fit(demos, times=times).mean_trajectory(q)[:, 0]
    assert (by_time - truth).abs().max() < 0.01 * truth.abs().max()  # within 1 % (the bar)
    assert (by_index - truth).abs().max() > 0.1  # the index phase is badly off on this recording
    # a Demonstrations carries the same stamps
    demo_set = Demonstrations(demos, times, channels=["x", "y"])
    m = tp.ProMP(n_dof=2, n_basis=20).fit(demo_set)
    torch.testing.assert_close(m.mean, tp.ProMP(n_dof=2, n_basis=20).fit(demos, times=times).mean)


def test_promp_uniform_times_reproduce_the_dt_fit(gen):
    Y = torch.randn(6, 40, 2, generator=gen, dtype=D64).cumsum(1) * 0.05
    Yd = torch.gradient(Y, spacing=0.02, dim=1)[0]
    times = 3.0 + 0.02 * torch.arange(40, dtype=D64).expand(6, 40)
    a = tp.ProMP(2, 8).fit(Y, Yd, dt=0.02)
    b = tp.ProMP(2, 8).fit(Y, Yd, times=times)
    torch.testing.assert_close(b.mean, a.mean)
    torch.testing.assert_close(b.covariance, a.covariance)


def test_promp_time_errors(gen):
    demos, times = uneven_demos(gen, n=3)
    p = tp.ProMP(2, 6)
    with pytest.raises(ValueError, match="not both"):
        p.fit(demos, torch.zeros(3, 5, 2), dt=0.1, times=times)
    with pytest.raises(ValueError, match="one time vector per demo"):
        p.fit(demos, times=times[:2])
    with pytest.raises(ValueError, match=r"expected \(\d+,\) to match"):
        p.fit(demos, times=[t[:-1] for t in times])
    bad = [t.clone() for t in times]
    bad[1][5] = bad[1][4]
    with pytest.raises(ValueError, match="duplicate stamps at samples 4 and 5"):
        p.fit(demos, times=bad)
    with pytest.raises(ValueError, match="carries its own timestamps"):
        p.fit(Demonstrations(demos, times), times=times)
    with pytest.raises(ValueError, match="expects 2 channels"):
        p.fit(Demonstrations(demos, times).select("x0"))


# ---------------------------------------------------------------------------------------------- DMPs


def test_dmp_demos_of_different_lengths_each_keep_their_tau(gen):
    base = tp.DMP(2, 15)
    x0, goal = torch.zeros(2, dtype=D64), torch.tensor([1.0, -0.5], dtype=D64)
    base.to(D64).weights.data = torch.randn(2, 15, generator=gen, dtype=D64) * 20
    d1 = base.rollout(x0, goal, tau=2.13, steps=214, dt=0.01)[0]
    d2 = base.rollout(x0, goal, tau=2.46, steps=247, dt=0.01)[0]
    dmp = tp.DMP(2, 15).fit([d1, d2], dt=0.01)
    torch.testing.assert_close(dmp.tau, torch.tensor((2.13 + 2.46) / 2, dtype=D64))
    loop = torch.stack([tp.DMP(2, 15).fit(d, dt=0.01).weights for d in (d1, d2)]).mean(0)  # reference: one at a time
    torch.testing.assert_close(dmp.weights, loop)
    torch.testing.assert_close(dmp.demo_taus([d1, d2], dt=0.01), torch.tensor([2.13, 2.46], dtype=D64))
    with pytest.raises(ValueError, match="needs times= .* or dt="):
        tp.DMP(2, 15).fit([d1, d2])


def test_dmp_uneven_times_recover_the_movement(gen):
    base = tp.DMP(1, 20).to(D64)
    base.weights.data = torch.randn(1, 20, generator=gen, dtype=D64) * 30
    x0, goal = torch.zeros(1, dtype=D64), torch.ones(1, dtype=D64)
    fine = base.rollout(x0, goal, tau=1.0, steps=2001, dt=5e-4)[0]  # (2001, 1)
    t_fine = torch.arange(2001, dtype=D64) * 5e-4
    # keep every 2nd sample in the first half, every 8th in the second: uneven stamps
    idx = torch.cat([torch.arange(0, 1000, 2), torch.arange(1000, 2001, 8)])
    y, t = fine[idx], t_fine[idx] + 1.7e9  # ROS-like absolute stamps
    by_time = tp.DMP(1, 20).fit(y, times=t)  # one (T, D) demo takes its (T,) stamps
    # the per-demo phase of a set: uneven stamps give a phase per demo, not the first demo's for all
    f, s = tp.DMP(1, 20).target_forcing(Demonstrations([y, y], [t, t[0] + (t - t[0]) ** 1.1]))
    assert s.shape == (2, len(idx)) and not torch.allclose(s[0], s[1])
    by_index = tp.DMP(1, 20).fit(y, dt=1.0 / (len(idx) - 1))
    assert abs(float(by_time.tau) - 1.0) < 1e-9
    # rolled out on the original integration grid, the imitation follows the original movement
    x_time = by_time.rollout(steps=2001, dt=5e-4)[0]
    x_index = by_index.rollout(steps=2001, dt=5e-4)[0]
    err_time, err_index = (x_time - fine).abs().max(), (x_index - fine).abs().max()
    assert err_time < 0.02 and err_index > 5 * err_time


def test_coupled_dmp_takes_times(gen):
    t = [torch.cumsum(0.01 + 0.01 * torch.rand(80, generator=gen, dtype=D64), 0) for _ in range(2)]
    m = [torch.stack([torch.sin(ti), torch.cos(ti)], -1) for ti in t]
    f = [torch.sin(2 * ti).unsqueeze(-1) for ti in t]
    c = tp.CoupledDMP(tp.DMP(2, 10), tp.DMP(1, 10)).fit(m, f, times=t)
    expected = torch.stack([ti[-1] - ti[0] for ti in t]).mean()
    torch.testing.assert_close(c.motion.tau, expected)
    torch.testing.assert_close(c.force.tau, expected)
    demos = Demonstrations([torch.cat([a, b], -1) for a, b in zip(m, f)], t, channels=["x", "y", "f"])
    c2 = tp.CoupledDMP(tp.DMP(2, 10), tp.DMP(1, 10)).fit(demos, channels={"motion": ["x", "y"], "force": ["f"]})
    torch.testing.assert_close(c2.motion.weights, c.motion.weights)
    with pytest.raises(ValueError, match="force_demo is missing"):
        tp.CoupledDMP(tp.DMP(2, 10), tp.DMP(1, 10)).fit(demos.select("x", "y"))


# ---------------------------------------------------------------------------------------------- interaction


def test_interaction_promp_times_give_phase_and_speed(gen):
    demos, times = uneven_demos(gen, n=6)
    human = [d[:, :1] for d in demos]
    robot = [d[:, 1:] for d in demos]
    ip = tp.InteractionProMP(1, 1, 15).fit(human, robot, times=times)
    durations = torch.stack([t[-1] - t[0] for t in times])
    torch.testing.assert_close(ip.alpha_mean, (1 / durations).mean())
    q = torch.tensor([0.25, 0.5, 0.75], dtype=D64)
    got = ip.agent("observed").mean_trajectory(q)[:, 0]
    assert (got - profile(q)).abs().max() < 0.01
    # one Demonstrations split by channel names gives the same model
    demo_set = Demonstrations(demos, times, channels=["h", "r"])
    ip2 = tp.InteractionProMP(1, 1, 15).fit(demo_set, channels={"observed": ["h"], "controlled": ["r"]})
    torch.testing.assert_close(ip2.mean, ip.mean)
    ip3 = tp.InteractionProMP(1, 1, 15).fit(demo_set.select("h"), demo_set.select("r"))
    torch.testing.assert_close(ip3.mean, ip.mean)
    with pytest.raises(ValueError, match="controlled demos are missing"):
        tp.InteractionProMP(1, 1, 15).fit(demo_set.select("h"))
    shifted = Demonstrations(robot, [t + 1.0 for t in times], channels=["r"])
    with pytest.raises(ValueError, match="recorded together"):
        tp.InteractionProMP(1, 1, 15).fit(demo_set.select("h"), shifted)


def test_mixture_interaction_promp_takes_times(gen):
    demos, times = uneven_demos(gen, n=8)
    human = [d[:, :1] for d in demos]
    robot = [d[:, 1:] for d in demos]
    g = torch.Generator().manual_seed(0)
    mip = tp.MixtureInteractionProMP(1, 1, 1, 8).fit(human, robot, times=times, generator=g)
    ref = tp.InteractionProMP(1, 1, 8, cov_reg=1e-6).demo_weights(human, robot, times=times).mean(0)
    torch.testing.assert_close(mip.gmm.means[0], ref)


def test_interaction_primitive_and_phrip_tau_distribution(gen):
    base = tp.DMP(2, 10).to(D64)
    base.weights.data = torch.randn(2, 10, generator=gen, dtype=D64) * 10
    durs = [1.0, 1.2, 1.4]
    trajs, times, forces, ftimes = [], [], [], []
    for i, tau in enumerate(durs):
        x = base.rollout(torch.zeros(2, dtype=D64), torch.ones(2, dtype=D64), tau=tau, steps=int(tau * 100) + 1, dt=0.01)[0]
        t = torch.arange(x.shape[0], dtype=D64) * 0.01 + 5.0
        trajs.append(x)
        times.append(t)
        ft = torch.arange(0, tau + 1e-9, 1 / 500, dtype=D64) + 5.0  # F/T at 500 Hz over the same span
        ftimes.append(ft)
        forces.append(torch.stack([torch.sin(math.pi * (ft - 5.0) / tau), (ft - 5.0) / tau], -1))
    ip = tp.InteractionPrimitive(2, 10).fit(trajs, times=times)
    torch.testing.assert_close(ip.tau, torch.tensor(durs, dtype=D64).mean())
    torch.testing.assert_close(ip.tau_std, torch.tensor(durs, dtype=D64).std())
    ip_dt = tp.InteractionPrimitive(2, 10).fit(trajs, dt=0.01)
    torch.testing.assert_close(ip.mean, ip_dt.mean)
    ph = tp.PHRIP(2, 2, 10, force_samples=11).fit(trajs, forces, times=times, force_times=ftimes)
    z = torch.linspace(0, 1, 11, dtype=D64)
    expected = torch.cat([torch.sin(math.pi * z), z])  # the analytic forces at equal phase steps, both channels
    torch.testing.assert_close(ph.mean[:22], expected, atol=1e-4, rtol=0)
    torch.testing.assert_close(ph.tau_std, torch.tensor(durs, dtype=D64).std())
    # the robot and the F/T sensor as two Demonstrations on their own clocks (100 Hz and 500 Hz)
    robot = Demonstrations(trajs, times, channels=["x", "y"])
    ft = Demonstrations(forces, ftimes, channels=["fx", "fy"])
    ph2 = tp.PHRIP(2, 2, 10, force_samples=11).fit(robot, ft)
    torch.testing.assert_close(ph2.mean, ph.mean)
    with pytest.raises(ValueError, match="does not cover"):
        tp.PHRIP(2, 2, 10, force_samples=11).fit(trajs, forces, times=times, force_times=[ft + 0.1 for ft in ftimes])


# ---------------------------------------------------------------------------------------------- model-free


def test_modelfree_uniform_times_match_dt_and_lists_pad(gen):
    B, T = 5, 30
    q = torch.randn(B, T, 2, generator=gen, dtype=D64).cumsum(1) * 0.01
    qd = torch.gradient(q, spacing=0.01, dim=1)[0]
    u = torch.randn(B, T, 2, generator=gen, dtype=D64)
    times = torch.arange(T, dtype=D64).expand(B, T) * 0.01
    a = tp.ModelFreeProMP(n_dof=2, n_basis=5).fit(q, qd, u, dt=0.01)
    b = tp.ModelFreeProMP(n_dof=2, n_basis=5).fit(q, qd, u, times=times)
    torch.testing.assert_close(b.mean, a.mean)
    torch.testing.assert_close(b.duration, a.duration)
    # different lengths: each demo alone (a one-demo fit's weights) equals its row of the padded fit
    lens = [30, 24, 27, 30, 21]
    qs, qds, us, ts = ([x[i, :n] for i, n in enumerate(lens)] for x in (q, qd, u, times))
    mf = tp.ModelFreeProMP(n_dof=2, n_basis=5)
    W = mf.demo_weights(qs, qds, us, times=ts)
    channels = ["q0", "q1", "qd0", "qd1", "u0", "u1"]
    demo_set = Demonstrations([torch.cat([a_, b_, c_], -1) for a_, b_, c_ in zip(qs, qds, us)], ts, channels=channels)
    W2 = mf.demo_weights(demo_set, channels={"q": ["q0", "q1"], "qd": ["qd*"], "u": ["u*"]})
    torch.testing.assert_close(W2, W)
    assert W.shape == (5, mf.n_weights)
    # duration: the mean of the demos' spans
    mf.fit(qs, qds, us, times=ts)
    torch.testing.assert_close(mf.duration, torch.tensor([(n - 1) * 0.01 for n in lens], dtype=D64).mean())


# ---------------------------------------------------------------------------------------------- mixtures


def test_gaussian_mixture_and_tpgmm_time_columns(gen):
    demos, times = uneven_demos(gen, n=4)
    demo_set = Demonstrations(demos, times, channels=["x", "y"])
    g = tp.GaussianMixture(3, 3, dtype=D64)
    g.fit(demo_set, time_column="phase", init_labels=None, generator=torch.Generator().manual_seed(0))
    x = tp.data.demonstrations.stack_samples(demo_set, time_column="phase")
    assert x.shape == (sum(demo_set.lengths), 3)
    torch.testing.assert_close(x[: demo_set.lengths[0], 0], demo_set.phases()[0])
    ref = tp.GaussianMixture(3, 3, dtype=D64).fit(x, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(g.means, ref.means)
    # GMR in phase reproduces the profile at z = 0.5 (time-driven GMR on uneven samples)
    mean, _ = g.regress(torch.tensor([[0.5]], dtype=D64), in_dims=[0])
    assert abs(float(mean[0, 0]) - float(profile(torch.tensor(0.5)))) < 0.02
    with pytest.raises(ValueError, match="time_column must be"):
        tp.GaussianMixture(3, 3).fit(demo_set, time_column="clock")
    # TP-GMM: two frames (identity and shifted), the time column prepended in both
    frames = [torch.stack([d, d + 1.0], -2) for d in demos]  # (T_i, 2, 2)
    tpg = tp.TPGMM(3, n_frames=2, dim=3, dtype=D64)
    tpg.fit_demos(frames, times=times, time_column="time", generator=torch.Generator().manual_seed(0))
    xs = torch.cat([torch.cat([(t - t[0]).unsqueeze(-1).unsqueeze(-1).expand(-1, 2, 1), f], -1)
                    for t, f in zip(times, frames)])
    ref = tp.TPGMM(3, n_frames=2, dim=3, dtype=D64).fit(xs, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(tpg.loc, ref.loc)
