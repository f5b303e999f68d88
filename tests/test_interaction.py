"""Interaction ProMPs, their mixture, and speed estimation against oracles and synthetic ground truth."""

import math

import numpy as np
import pytest
import torch

import torchprim as tp
from torchprim.interaction import InteractionProMP, MixtureInteractionProMP, estimate_speed
from conftest import needs_dynamo

D64 = torch.float64


def adjusted_rand_index(a, b):
    """ARI from the contingency table (Hubert & Arabie), the oracle for label recovery."""
    a, b = np.asarray(a), np.asarray(b)
    ua, ia = np.unique(a, return_inverse=True)
    ub, ib = np.unique(b, return_inverse=True)
    C = np.zeros((len(ua), len(ub)))
    np.add.at(C, (ia, ib), 1)
    comb = lambda x: x * (x - 1) / 2
    sum_c, sum_a, sum_b = comb(C).sum(), comb(C.sum(1)).sum(), comb(C.sum(0)).sum()
    expected = sum_a * sum_b / comb(len(a))
    return (sum_c - expected) / (0.5 * (sum_a + sum_b) - expected)


def linear_pairs(gen, B=30, T=50):
    """Human 2-D reaches; robot = A human + b (3 joints) at every time step."""
    z = torch.linspace(0, 1, T, dtype=D64)
    goal = torch.randn(B, 1, 2, generator=gen, dtype=D64)
    bend = 0.3 * torch.randn(B, 1, 2, generator=gen, dtype=D64)
    human = goal * (3 * z**2 - 2 * z**3)[:, None] + bend * torch.sin(math.pi * z)[:, None]
    A = torch.tensor([[1.0, 0.5], [-0.3, 2.0], [0.7, 0.7]], dtype=D64)
    robot = human @ A.T + torch.tensor([0.1, -0.2, 0.3], dtype=D64)
    return human, robot, A


def test_conditioning_equals_brute_force_joint_gaussian(gen):
    human, robot, _ = linear_pairs(gen)
    ip = InteractionProMP(2, 3, 8, 6, dtype=D64, cov_reg=1e-4).fit(human, robot)
    z_obs = torch.tensor([0.0, 0.2, 0.35], dtype=D64)
    y = human[0, [0, 10, 17]] + 0.01
    post = ip.condition(z_obs, y, noise=1e-3)
    # dense H from the definition: rows (t, human dof), columns [w_h (2x8), w_r (3x6)] DoF-major
    phi = ip.observed.basis(z_obs).numpy()  # (3, 8)
    H = np.zeros((6, 2 * 8 + 3 * 6))
    for t in range(3):
        for d in range(2):
            H[2 * t + d, d * 8:(d + 1) * 8] = phi[t]
    mu, S = ip.mean.numpy(), ip.covariance.numpy()
    gain = S @ H.T @ np.linalg.inv(H @ S @ H.T + 1e-3 * np.eye(6))
    np.testing.assert_allclose(post.mean.numpy(), mu + gain @ (y.numpy().ravel() - H @ mu), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(post.covariance.numpy(), S - gain @ H @ S, rtol=1e-6, atol=1e-9)


def test_full_human_observation_with_linear_relation_predicts_the_robot_exactly(gen):
    human, robot, _ = linear_pairs(gen, B=40)
    ip = InteractionProMP(2, 3, 10, dtype=D64, cov_reg=1e-10).fit(human[1:], robot[1:])
    z = torch.linspace(0, 1, 50, dtype=D64)
    obs_dist, rob_dist = ip.predict(z, human[0], z, noise=1e-10)
    # the demos' weights obey w_r = (A kron I) w_h + c exactly (least squares is linear), so the
    # prediction equals the basis reconstruction of the held-out robot trajectory
    w_r = ip.controlled.demo_weights(robot[:1])[0]
    recon = ip.controlled.features(z) @ w_r  # (T*3,)
    torch.testing.assert_close(rob_dist.mean, recon.reshape(50, 3), atol=1e-6, rtol=0)
    assert float((rob_dist.mean - robot[0]).abs().max()) < 0.02  # ... which is close to the true trajectory


def test_batched_prediction_equals_loop_and_gradcheck(gen):
    human, robot, _ = linear_pairs(gen, B=20, T=30)
    ip = InteractionProMP(2, 3, 5, dtype=D64, cov_reg=1e-3).fit(human, robot)
    z_obs = torch.tensor([0.0, 0.1, 0.2], dtype=D64)
    ys = human[:, [0, 3, 6]]  # (20, 3, 2) observation sets
    post = ip.condition(z_obs, ys, noise=1e-3)
    z = torch.linspace(0, 1, 7, dtype=D64)
    mb = post.mean_trajectory(z, "controlled")
    for i in range(0, 20, 7):
        torch.testing.assert_close(mb[i], ip.condition(z_obs, ys[i], noise=1e-3).mean_trajectory(z, "controlled"))
    y = ys[0].clone().requires_grad_(True)
    noise = torch.tensor(1e-2, dtype=D64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda y, n: ip.predict(z_obs, y, z[:3], noise=n)[1].mean, (y, noise))


def pole_task(gen, B=28, T=40):
    """Human points at a target; the robot passes left (+y) or right (-y) of a pole depending on it."""
    z = torch.linspace(0, 1, T, dtype=D64)
    side = torch.where(torch.arange(B) % 2 == 0, 1.0, -1.0).to(D64)  # balanced modes
    tx = side * 0.3 + 0.08 * torch.randn(B, generator=gen, dtype=D64)
    ty = 0.5 + 0.05 * torch.randn(B, generator=gen, dtype=D64)
    s = (3 * z**2 - 2 * z**3)
    human = torch.stack([tx[:, None] * s, ty[:, None] * s], -1)  # (B, T, 2)
    bump = torch.sin(math.pi * z)
    robot = torch.stack([tx[:, None] * s, ty[:, None] * s, side[:, None] * 0.5 * bump], -1)  # (B, T, 3)
    return human, robot, side


def test_mixture_beats_single_gaussian_on_bimodal_interactions(gen):
    human, robot, side = pole_task(gen)
    B = human.shape[0]
    z_obs = torch.linspace(0, 0.5, 20, dtype=D64)  # the first half of the human movement
    idx_obs = torch.arange(20)
    z = torch.linspace(0, 1, 40, dtype=D64)
    err_single, err_mix, correct = [], [], 0
    for i in range(B):  # leave-one-out
        keep = torch.tensor([j for j in range(B) if j != i])
        single = InteractionProMP(2, 3, 8, dtype=D64, cov_reg=1e-4).fit(human[keep], robot[keep])
        mix = MixtureInteractionProMP(2, 2, 3, 8, dtype=D64, n_init=3).fit(human[keep], robot[keep],
                                                                         generator=torch.Generator().manual_seed(i))
        y = human[i, idx_obs]
        p1 = single.condition(z_obs, y, noise=1e-4).mean_trajectory(z, "controlled")
        pred = mix.predict(z_obs, y, noise=1e-4)
        p2 = pred.chosen().mean_trajectory(z, "controlled")
        torch.testing.assert_close(pred.chosen_mean_trajectory(z), p2)
        err_single.append(float((p1 - robot[i]).norm(dim=-1).mean()))
        err_mix.append(float((p2 - robot[i]).norm(dim=-1).mean()))
        # the chosen component's robot passes the pole on the same side as the held-out demo
        correct += int(torch.sign(p2[20, 2]) == side[i])
        assert float(pred.responsibilities.sum()) == pytest.approx(1.0)
    assert np.mean(err_mix) < 0.3 * np.mean(err_single)
    assert correct == B
    # the single Gaussian averages the modes: its robot crosses the middle (|y| small at the pole)
    single = InteractionProMP(2, 3, 8, dtype=D64, cov_reg=1e-4).fit(human, robot)
    mid = single.condition(z_obs, human[0, idx_obs] * 0 + human[:, idx_obs].mean(0), noise=1e-4).mean_trajectory(z, "controlled")
    assert abs(float(mid[20, 2])) < 0.1


def test_three_unlabeled_patterns_are_recovered(gen):
    z = torch.linspace(0, 1, 30, dtype=D64)
    shapes_h = [torch.stack([z, z**2], -1), torch.stack([z, -z], -1), torch.stack([torch.sin(math.pi * z), z], -1)]
    shapes_r = [torch.stack([z, 1 - z, z], -1), torch.stack([-z, z, 0 * z], -1), torch.stack([z**2, z, -z], -1)]
    counts = [15, 20, 13]
    H, R, labels = [], [], []
    for k, n in enumerate(counts):
        for _ in range(n):
            a = 1 + 0.1 * torch.randn((), generator=gen, dtype=D64)
            H.append(a * shapes_h[k] + 0.02 * torch.randn(30, 2, generator=gen, dtype=D64))
            R.append(a * shapes_r[k] + 0.02 * torch.randn(30, 3, generator=gen, dtype=D64))
            labels.append(k)
    mix = MixtureInteractionProMP(3, 2, 3, 6, dtype=D64).fit(torch.stack(H), torch.stack(R),
                                                            generator=torch.Generator().manual_seed(0))
    W = mix.base.demo_weights(torch.stack(H), torch.stack(R))
    pred = mix.gmm.responsibilities(W).argmax(-1).numpy()
    assert adjusted_rand_index(labels, pred) > 0.95
    # K chosen by leave-one-out cross-validation (paper 001) finds the three patterns
    sel = MixtureInteractionProMP(3, 2, 3, 6, dtype=D64).fit(torch.stack(H), torch.stack(R), candidates=[1, 2, 3, 4],
                                                            criterion="loo", generator=torch.Generator().manual_seed(0))
    assert sel.n_components == 3 and sel.selection.scores.shape == (4,)


def test_300_dimensional_weight_space_with_few_demos_has_no_nan(gen):
    z = torch.linspace(0, 1, 60, dtype=D64)
    B = 24
    human = torch.randn(B, 1, 3, generator=gen, dtype=D64) * z[:, None] + 0.01 * torch.randn(B, 60, 3, generator=gen, dtype=D64)
    robot = torch.randn(B, 1, 7, generator=gen, dtype=D64) * z[:, None] ** 2
    mix = MixtureInteractionProMP(3, 3, 7, 30, dtype=D64).fit(human, robot, generator=torch.Generator().manual_seed(0))
    assert mix.base.n_weights == 300
    pred = mix.predict(z[:20], human[0, :20], noise=1e-4)
    for t in (pred.responsibilities, pred.chosen().mean, pred.components.mean):
        assert bool(torch.isfinite(t).all())


def speed_demos(gen, durations, dt=0.01):
    demos_h, demos_r = [], []
    for T in durations:
        n = int(round(T / dt)) + 1
        z = torch.linspace(0, 1, n, dtype=D64)
        a = 1 + 0.05 * torch.randn((), generator=gen, dtype=D64)
        h = a * torch.stack([torch.sin(math.pi * z), z**2], -1)
        r = a * torch.stack([1 - torch.cos(math.pi * z)], -1)
        demos_h.append(h)
        demos_r.append(r)
    return demos_h, demos_r


def test_speed_estimation_from_the_first_third(gen):
    durations = (0.8 + 0.8 * torch.rand(20, generator=gen, dtype=D64)).tolist()
    dh, dr = speed_demos(gen, durations)
    ip = InteractionProMP(2, 1, 12, dtype=D64, cov_reg=1e-6).fit(dh, dr, dt=0.01)
    torch.testing.assert_close(float(ip.alpha_mean), float(np.mean([1 / (round(T / 0.01) * 0.01) for T in durations])))
    for T_true in (0.9, 1.4):
        (h,), (r,) = speed_demos(gen, [T_true])
        n = h.shape[0]
        k_obs = n // 3  # observe the first third of the human movement
        t = torch.arange(n, dtype=D64) * 0.01
        est = estimate_speed(ip, t[:k_obs], h[:k_obs], t, n_samples=25, noise=1e-4)
        assert float(est.alpha_mean) == pytest.approx(1 / t[-1].item(), rel=0.08)
        assert float(est.duration) == pytest.approx(t[-1].item(), rel=0.08)
        assert float(est.weights.sum()) == pytest.approx(1.0)
        err_speed = float((est.observed.mean[k_obs:] - h[k_obs:]).norm(dim=-1).mean())
        # baseline: the mean speed, no estimation
        z_fixed = (float(ip.alpha_mean) * t).clamp(0, 1)
        base = ip.condition((float(ip.alpha_mean) * t[:k_obs]).clamp(0, 1), h[:k_obs], noise=1e-4)
        err_fixed = float((base.mean_trajectory(z_fixed, "observed")[k_obs:] - h[k_obs:]).norm(dim=-1).mean())
        assert err_speed < 0.5 * err_fixed
        err_robot = float((est.controlled.mean - r).norm(dim=-1).mean())
        assert err_robot < 0.1


def test_bad_inputs(gen):
    human, robot, _ = linear_pairs(gen, B=10, T=20)
    ip = InteractionProMP(2, 3, 5, dtype=D64).fit(human, robot)
    with pytest.raises(ValueError, match="pair up"):
        InteractionProMP(2, 3, 5).fit(human, robot[:, :10])
    with pytest.raises(ValueError, match=r"observed must be \(\.\.\., T_obs, 2\)"):
        ip.condition(torch.tensor([0.1]), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="z_obs must be"):
        ip.condition(torch.tensor([0.1, 0.2]), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="noise"):
        ip.condition(torch.tensor([0.1]), torch.zeros(1, 2), noise=0.0)
    with pytest.raises(ValueError, match="agent"):
        ip.marginal(torch.linspace(0, 1, 3), agent="robot")
    with pytest.raises(ValueError, match="alpha"):
        estimate_speed(ip, torch.tensor([0.0, 0.1]), torch.zeros(2, 2), torch.tensor([0.2]))  # no dt at fit
    with pytest.raises(ValueError, match="reg_covar"):
        MixtureInteractionProMP(2, 2, 3, 5, reg_covar=0.0)


def test_vmap_interaction_condition(gen):
    H = torch.randn(8, 20, 2, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    R = torch.randn(8, 20, 3, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    ip = tp.InteractionProMP(2, 3, 4).fit(H, R, dt=0.01)
    z1 = torch.tensor([0.2, 0.5], dtype=torch.float64)
    ys = torch.randn(5, 2, 2, generator=gen, dtype=torch.float64)
    z = torch.linspace(0, 1, 6, dtype=torch.float64)
    with tp.validate_args(False):
        mean, cov = torch.func.vmap(
            lambda y: (lambda q: (q.mean, q.marginal(z).covariance_matrix))(ip.condition(z1, y, noise=1e-3)))(ys)
    ref = ip.condition(z1, ys, noise=1e-3)
    torch.testing.assert_close(mean, ref.mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(cov, ref.marginal(z).covariance_matrix, rtol=1e-9, atol=1e-12)


@needs_dynamo
def test_interaction_condition_compiles_fullgraph(gen):
    H = torch.randn(8, 20, 2, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    R = torch.randn(8, 20, 3, generator=gen, dtype=torch.float64).cumsum(1) * 0.1
    ip = tp.InteractionProMP(2, 3, 4).fit(H, R, dt=0.01)
    z1 = torch.tensor([0.2, 0.5], dtype=torch.float64)
    z = torch.linspace(0, 1, 6, dtype=torch.float64)

    def step(y):
        post = ip.condition(z1, y, noise=1e-3)
        return post.mean, post.mean_trajectory(z)

    y = torch.randn(2, 2, generator=gen, dtype=torch.float64)
    torch._dynamo.reset()
    try:
        with tp.validate_args(False):
            got = torch.compile(step, fullgraph=True, backend="eager")(y)
            ref = step(y)
    finally:
        torch._dynamo.reset()
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
