"""torchprim.tuning: recovery of known DMP parameters, reparameterisation, data split, persistence."""

import json
import math

import pytest
import torch

import torchprim as tp
from torchprim import tuning
from torchprim.phrip import TauModel

D64 = torch.float64
DT = 0.01


def hidden_demos(n=12, alpha=120.0, tau=0.7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    hidden = tp.DMP(2, 12, alpha=alpha, beta=2 * alpha**0.5, dtype=D64)
    with torch.no_grad():
        hidden.weights.copy_(0.3 * torch.randn(2, 12, generator=gen, dtype=D64))
    x0 = 0.2 * torch.randn(n, 2, generator=gen, dtype=D64)
    goal = x0 + 1.0 + 0.5 * torch.randn(n, 2, generator=gen, dtype=D64)
    with torch.no_grad():
        x, _, _ = hidden.rollout(x0, goal, tau=tau, steps=int(round(tau / DT)) + 1, dt=DT)
    return x, goal, hidden


def fit(tuner, dm, tmp_path, epochs):
    trainer = tuning.make_trainer(tmp_path, max_epochs=epochs, patience=None, progress_bar=False)
    return tuning.fit(trainer, tuner, dm)


def test_tuning_recovers_known_gain_and_tau_from_a_wrong_start(tmp_path):
    """Demonstrations of a DMP with K = 120 and tau = 0.7; start at K = 60, tau = 1.2."""
    demos, goals, hidden = hidden_demos()
    start = tp.DMP(2, 12, alpha=60.0, beta=2 * 60**0.5, dtype=D64)
    with torch.no_grad():
        start.weights.copy_(hidden.weights)
    tuner = tuning.DMPTuner(start, tune=("alpha", "tau"), critical_damping=True, tau=1.2, dt=DT, lr=0.5, optimizer="lbfgs")
    fit(tuner, tuning.DemoDataModule(demos, goals, batch_size=16), tmp_path, 15)
    got = tuner.tuned()
    assert got["alpha"] == pytest.approx(120.0, rel=1e-3) and got["tau"] == pytest.approx(0.7, rel=1e-3)
    assert got["beta"] == pytest.approx(2 * math.sqrt(got["alpha"]), rel=1e-12)  # critical damping tied
    assert float(start.alpha) == 60.0  # the original DMP is untouched
    tuned = tuner.to_dmp()
    x, _, _ = tuned.rollout(demos[0, 0], goals[0], steps=demos.shape[1], dt=DT)
    torch.testing.assert_close(x, demos[0], atol=1e-4, rtol=0)


def test_soft_dtw_loss_and_adam_reduce_the_loss_of_width_and_beta(tmp_path):
    demos, goals, hidden = hidden_demos(n=8)
    start = tp.DMP(2, 12, alpha=120.0, beta=15.0, dtype=D64)
    with torch.no_grad():
        start.weights.copy_(hidden.weights)
    tuner = tuning.DMPTuner(start, tune=("beta", "width", "tau"), loss="soft_dtw", tau=0.7, dt=DT, lr=0.05)
    with torch.no_grad():
        before = float(tuner.loss(demos, goals))
    fit(tuner, tuning.DemoDataModule(demos, goals, batch_size=8), tmp_path, 30)
    with torch.no_grad():
        assert float(tuner.loss(demos, goals)) < before
    assert float(tuner.values()["width"].detach().min()) > 0


def test_batched_loss_equals_the_mean_of_single_demonstration_losses():
    demos, goals, hidden = hidden_demos(n=5)
    tuner = tuning.DMPTuner(hidden, tune=("alpha", "tau"), tau=0.6, dt=DT)
    single = torch.stack([tuner.loss(demos[i:i + 1], goals[i:i + 1]) for i in range(5)])
    torch.testing.assert_close(tuner.loss(demos, goals), single.mean())


def test_loss_gradcheck_in_float64():
    demos, goals, hidden = hidden_demos(n=2, tau=0.2)
    tuner = tuning.DMPTuner(hidden, tune=("alpha", "tau", "alpha_s", "centers"), tau=0.25, dt=DT, loss="mse")

    class Loss(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.t = tuner

        def forward(self, d, g):
            return self.t.loss(d, g)

    wrapper, names = Loss(), [f"t.raw.{n}" for n in tuner.raw]

    def f(*raws):  # the loss as a function of the raw (unconstrained) parameters
        return torch.func.functional_call(wrapper, dict(zip(names, raws)), (demos, goals))

    inputs = tuple(p.detach().clone().requires_grad_(True) for p in tuner.raw.values())
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


def test_positive_values_stay_positive_and_centres_stay_in_the_unit_interval():
    demos, goals, hidden = hidden_demos(n=2)
    tuner = tuning.DMPTuner(hidden, tune=("alpha", "tau", "centers"), dt=DT)
    with torch.no_grad():
        tuner.raw["alpha"].fill_(-50.0)
        tuner.raw["tau"].fill_(-80.0)
        tuner.raw["centers"].fill_(40.0)
    with torch.no_grad():
        v = tuner.values()
    assert float(v["alpha"]) > 0 and float(v["tau"]) > 0 and float(v["centers"].max()) <= 1.0


def test_tau_models():
    paper = TauModel().double()
    pos = tuning.PositiveTauModel(paper)
    g = torch.linspace(0, 800, 50, dtype=D64)
    torch.testing.assert_close(pos(g), paper(g))  # starts at the paper's coefficients
    net = tuning.MonotoneTau(6, increasing=True, scale=300.0)
    y = net(g)
    assert bool((y > 0).all()) and bool((y[1:] >= y[:-1]).all())
    dec = tuning.MonotoneTau(6, increasing=False, scale=300.0)(g)
    assert bool((dec[1:] <= dec[:-1]).all())
    back = pos.as_tau_model()
    assert float(back.a.detach()) == pytest.approx(2.22) and float(back.d.detach()) == pytest.approx(-0.001595)


def test_data_split_is_by_demonstration_and_seeded():
    demos = torch.randn(10, 5, 2, dtype=D64)
    a = tuning.DemoDataModule(demos, val_fraction=0.3, seed=3)
    b = tuning.DemoDataModule(demos, val_fraction=0.3, seed=3)
    assert torch.equal(a.train_idx, b.train_idx) and len(a.val_idx) == 3
    assert set(a.train_idx.tolist()).isdisjoint(a.val_idx.tolist())
    assert set(a.train_idx.tolist()) | set(a.val_idx.tolist()) == set(range(10))


def test_save_load_apply_round_trip(tmp_path):
    demos, goals, hidden = hidden_demos(n=2)
    tuner = tuning.DMPTuner(hidden, tune=("alpha", "tau"), tau=0.9, dt=DT)
    path = tuning.save_tuned(tmp_path / "t.json", tuner.tuned(), note="x")
    assert json.loads(path.read_text())["note"] == "x"
    d = tuning.apply_tuned(tp.DMP(2, 12, dtype=D64), tuning.load_tuned(path))
    assert float(d.alpha) == pytest.approx(tuner.tuned()["alpha"]) and float(d.tau) == pytest.approx(0.9)
    with pytest.raises(ValueError, match="unknown tuned names"):
        tuning.apply_tuned(d, {"gain": 1.0})
    with pytest.raises(ValueError, match="shape"):
        tuning.apply_tuned(d, {"alpha": [1.0, 2.0, 3.0]})
    with pytest.raises(ValueError, match="no tuned-parameters file"):
        tuning.load_tuned(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a tuned-parameters file"):
        tuning.load_tuned(tmp_path / "bad.json")


def test_bad_inputs():
    d = tp.DMP(2, 5, dtype=D64)
    with pytest.raises(ValueError, match="non-empty subset"):
        tuning.DMPTuner(d, tune=("gain",))
    with pytest.raises(ValueError, match="do not tune beta"):
        tuning.DMPTuner(d, tune=("alpha", "beta"), critical_damping=True)
    with pytest.raises(ValueError, match="loss must be one of"):
        tuning.DMPTuner(d, loss="l1")
    with pytest.raises(ValueError, match="optimizer must be one of"):
        tuning.DMPTuner(d, optimizer="rmsprop")
    with pytest.raises(ValueError, match="lr must be"):
        tuning.DMPTuner(d, lr=0.0)
    with pytest.raises(ValueError, match="must be > "):
        tuning.DMPTuner(d, tau=-1.0)
    with pytest.raises(ValueError, match="torchprim.DMP"):
        tuning.DMPTuner(torch.nn.Linear(2, 2))
    tuner = tuning.DMPTuner(d, dt=DT)
    with pytest.raises(ValueError, match=r"demos must be \(B, T, 2\)"):
        tuner.loss(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="goals must be"):
        tuner.loss(torch.zeros(2, 5, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="val_fraction"):
        tuning.DemoDataModule(torch.zeros(4, 3, 2), val_fraction=1.0)
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        tuning.DemoDataModule(torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="goals must be"):
        tuning.DemoDataModule(torch.zeros(4, 3, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="tau targets"):
        tuning.TauLengthTuner(tuning.MonotoneTau()).loss(torch.ones(2), torch.tensor([1.0, -1.0]))
    with pytest.raises(ValueError, match="max_epochs"):
        tuning.make_trainer("/tmp/unused", max_epochs=0)


def test_phrip_task_loss_learns_the_continuation_tau(tmp_path):
    """pHRIP demos of duration 1.49 s; the continuation starts with a wrong tau (0.8 s): tuning tau
    on the task loss (condition on 30 % of the forces, continue, compare with the remainder)
    brings it to the demonstrations' duration and lowers the loss."""
    import math as m

    gen = torch.Generator().manual_seed(0)
    B, T = 16, 150
    t = torch.linspace(0, 1, T, dtype=D64)
    side = torch.where(torch.arange(B) % 2 == 0, -1.0, 1.0).to(D64)
    s = 3 * t**2 - 2 * t**3
    traj = torch.stack([side[:, None] * 0.4 * s[None] * (1 + 0.03 * torch.randn(B, 1, generator=gen, dtype=D64)),
                        0.5 * s[None].expand(B, T)], -1)
    forces = torch.stack([side[:, None] * 2.0 * torch.sin(m.pi * t)[None].expand(B, T),
                          3.0 * torch.sin(m.pi * t)[None].expand(B, T) + 0.05 * torch.randn(B, T, generator=gen, dtype=D64)], -1)
    ph = tp.PHRIP(2, 2, n_basis=15, force_samples=40, dtype=D64, cov_reg=1e-6).fit(traj[:12], forces[:12], dt=DT)
    with torch.no_grad():
        ph.tau.fill_(0.8)
    tuner = tuning.PHRIPTauTuner(ph, DT, observe=(0.3,), lr=0.15)
    with torch.no_grad():
        before = float(tuner.loss(traj[12:], forces[12:]))
    class Pairs(tuning.DemoDataModule):  # trajectories with their forces
        def _dataset(self, idx):
            return torch.utils.data.TensorDataset(traj[:12][idx], forces[:12][idx])

    dm = Pairs(traj[:12], val_fraction=0.25, batch_size=12)  # tau tuned on the pHRIP's own demos; 12-15 held out
    fit(tuner, dm, tmp_path, 15)
    tau = float(torch.exp(tuner.raw_tau.detach()))
    assert tau == pytest.approx((T - 1) * DT, rel=0.1)
    with torch.no_grad():
        assert float(tuner.loss(traj[12:], forces[12:])) < 0.5 * before
    with pytest.raises(ValueError, match="fitted torchprim.PHRIP"):
        tuning.PHRIPTauTuner(tp.DMP(2, 5), DT)
    with pytest.raises(ValueError, match="observe"):
        tuning.PHRIPTauTuner(ph, DT, observe=(1.5,))


def test_fit_restores_the_best_checkpoint_and_leaves_a_copyable_tuner(tmp_path):
    import copy

    demos, goals, hidden = hidden_demos(n=8)
    start = tp.DMP(2, 12, alpha=60.0, beta=2 * 60**0.5, dtype=D64)
    with torch.no_grad():
        start.weights.copy_(hidden.weights)
    tuner = tuning.DMPTuner(start, tune=("alpha", "tau"), critical_damping=True, tau=1.2, dt=DT, lr=0.5)  # Adam, too large
    trainer = fit(tuner, tuning.DemoDataModule(demos, goals, batch_size=8), tmp_path, 12)
    best = trainer.checkpoint_callback.best_model_score
    with torch.no_grad():
        val = tuner.loss(demos[trainer.datamodule.val_idx], goals[trainer.datamodule.val_idx])
    torch.testing.assert_close(val, best.to(val), rtol=1e-6, atol=0)  # the module holds the best epoch's values
    copy.deepcopy(tuner)  # no autograd-tracked tensors left in the DMP's buffers
    x, _, _ = tuner.dmp.rollout(demos[0, 0], goals[0], steps=5, dt=DT)
    assert not x.requires_grad


def _varied_length_pairs(n=14, seed=1):
    """Smooth-step reaches of 90-200 samples (dt = 0.01) with a bell-shaped force; the duration
    (the ideal continuation tau) grows with the length."""
    import math as m

    gen = torch.Generator().manual_seed(seed)
    trajs, forces = [], []
    for i in range(n):
        T = 90 + int(110 * i / (n - 1))
        t = torch.linspace(0, 1, T, dtype=D64)
        s = 3 * t**2 - 2 * t**3
        amp = 1 + 0.03 * torch.randn(1, generator=gen, dtype=D64)
        trajs.append(torch.stack([0.4 * amp * s, 0.3 * s], -1))
        forces.append(torch.stack([2.0 * torch.sin(m.pi * t), 1.5 * torch.sin(m.pi * t)], -1)
                      + 0.02 * torch.randn(T, 2, generator=gen, dtype=D64))
    return trajs, forces


def test_pairs_of_different_lengths_tune_a_length_dependent_tau(tmp_path):
    """A monotone tau(gamma) learned through the pHRIP task loss on demonstrations of different
    lengths (batches of one) follows the durations, and beats the best single tau on held-out pairs."""
    trajs, forces = _varied_length_pairs()
    train = [i for i in range(len(trajs)) if i % 4 != 1]
    held = [i for i in range(len(trajs)) if i % 4 == 1]
    ph = tp.PHRIP(2, 2, n_basis=12, force_samples=30, dtype=D64, cov_reg=1e-6).fit(
        [trajs[i] for i in train], [forces[i] for i in train], dt=DT)
    dm = tuning.PairsDataModule([trajs[i] for i in train], [forces[i] for i in train], val_fraction=0.25, seed=0)
    assert sorted(dm.train_idx.tolist() + dm.val_idx.tolist()) == list(range(len(train)))
    a, b = next(iter(dm.train_dataloader()))
    assert a.shape[0] == 1 and a.shape[1] == b.shape[1]
    model = tuning.MonotoneTau(n_hidden=4, increasing=True, scale=150.0)
    tuner = tuning.PHRIPTauTuner(ph, DT, observe=(0.3,), tau_model=model, lr=0.1)
    const = tuning.PHRIPTauTuner(ph, DT, observe=(0.3,), lr=0.1)
    fit(tuner, dm, tmp_path / "monotone", 10)
    fit(const, dm, tmp_path / "const", 10)
    with torch.no_grad():
        for i in held:  # tau(gamma) within 15 % of the held-out duration
            got = float(model(torch.tensor(float(len(trajs[i])), dtype=D64)))
            assert got == pytest.approx((len(trajs[i]) - 1) * DT, rel=0.15)
        loss = lambda t: sum(float(t.loss(trajs[i][None], forces[i][None])) for i in held)
        assert loss(tuner) < 0.5 * loss(const)
    with pytest.raises(ValueError, match="same T"):
        tuning.PairsDataModule([trajs[0]], [forces[1]])
    with pytest.raises(ValueError, match="one force record"):
        tuning.PairsDataModule(trajs[:2], forces[:1])


def test_reference_protocol_takes_goal_phase_and_length_from_the_demonstration():
    """With demos to two goals, the 'prior' protocol continues towards the prior's mean goal (nobody's
    goal) with an estimated length; 'reference' towards the demo's own end, with its own length."""
    trajs, forces = _varied_length_pairs(n=8)
    trajs = [t * torch.tensor([(-1.0) ** i, 1.0], dtype=D64) for i, t in enumerate(trajs)]  # mirror every other demo
    forces = [f * torch.tensor([(-1.0) ** i, 1.0], dtype=D64) for i, f in enumerate(forces)]
    ph = tp.PHRIP(2, 2, n_basis=12, force_samples=30, dtype=D64, cov_reg=1e-6).fit(trajs, forces, dt=DT)
    traj, frc = trajs[2], forces[2]
    ref = tuning.PHRIPTauTuner(ph, DT, protocol="reference", tau_model=tuning.MonotoneTau(scale=150.0))
    prior = tuning.PHRIPTauTuner(ph, DT, protocol="prior", tau_model=tuning.MonotoneTau(scale=150.0))
    with torch.no_grad():
        x_ref, _, g_ref = ref.continuation(traj, frc, 0.4)
        x_pri, _, g_pri = prior.continuation(traj, frc, 0.4)
    assert float(g_ref) == traj.shape[0]
    assert float(g_pri) == pytest.approx(traj.shape[0], rel=0.25)  # estimated from the DTW phase
    # the settled end of each continuation (a long tau may not have converged: compare the attractors)
    own, mean_goal = traj[-1], ph.goal
    assert abs(float(mean_goal[0])) < 0.1 < abs(float(own[0]))
    assert float((x_ref[-1] - own).norm()) < float((x_pri[-1] - own).norm())
    with pytest.raises(ValueError, match="protocol"):
        tuning.PHRIPTauTuner(ph, DT, protocol="oracle")


def test_the_tuner_trains_a_parametrised_copy_and_copies_nothing_into_buffers():
    """The tuned tensors of ``tuner.model`` are constrained by torch.nn.utils.parametrize (the raw values
    are the optimiser's parameters); an optimiser step changes the model at once, nothing is settled into
    buffers, and to_dmp() / dmp / pickle hand back plain DMPs with the same values."""
    import copy
    import pickle

    from torch.nn.utils import parametrize

    demos, goals, hidden = hidden_demos(n=3)
    start = tp.DMP(2, 12, alpha=80.0, beta=2 * 80**0.5, dtype=D64, learnable=("alpha_s",))
    with torch.no_grad():
        start.weights.copy_(hidden.weights)
    tuner = tuning.DMPTuner(start, tune=("alpha", "tau", "width"), critical_damping=True, tau=0.9, dt=DT)
    m = tuner.model
    for owner, name in ((m, "alpha"), (m, "tau"), (m.basis, "width"), (m, "beta")):
        assert parametrize.is_parametrized(owner, name)
    assert tuner.raw["alpha"] is m.parametrizations.alpha.original  # one parameter, two names
    untouched = {n: b for n, b in m.named_buffers() if n in ("x0", "goal", "weights", "basis.centers")}
    opt = torch.optim.SGD(tuner.raw.parameters(), lr=1e-3)
    before = float(tuner.loss(demos, goals).detach())
    for _ in range(3):
        opt.zero_grad()
        tuner.loss(demos, goals).backward()
        opt.step()
    v = {k: t.detach() for k, t in tuner.values().items()}
    with torch.no_grad():
        assert float(v["alpha"]) != 80.0 and float(tuner.loss(demos, goals)) < before
    torch.testing.assert_close(m.alpha, 1e-3 + torch.exp(tuner.raw["alpha"]))  # read through the parametrisation
    torch.testing.assert_close(v["beta"], 2 * torch.sqrt(v["alpha"]), rtol=1e-14, atol=0)  # the tie follows
    assert all(b is dict(m.named_buffers())[n] for n, b in untouched.items())  # the same tensors, never replaced
    plain = tuner.to_dmp()
    assert type(plain) is tp.DMP and not parametrize.is_parametrized(plain)
    assert isinstance(plain.alpha_s, torch.nn.Parameter) and plain.alpha_s.requires_grad  # learnable, as given
    assert {n for n, _ in plain.named_buffers()} == {n for n, _ in start.named_buffers()}
    for name in ("alpha", "beta", "tau"):
        torch.testing.assert_close(getattr(plain, name), v[name])
    torch.testing.assert_close(plain.basis.width, v["width"])
    x_plain, _, _ = plain.rollout(demos[:, 0], goals, steps=demos.shape[1], dt=DT)
    torch.testing.assert_close(x_plain, tuner(demos[:, 0], goals, demos.shape[1]).detach(), rtol=1e-13, atol=1e-13)
    for again in (copy.deepcopy(tuner), pickle.loads(pickle.dumps(tuner))):  # parametrised modules do not pickle
        assert again.tuned() == tuner.tuned()
        assert again.raw["alpha"] is again.model.parametrizations.alpha.original
        with torch.no_grad():
            torch.testing.assert_close(again.loss(demos, goals), tuner.loss(demos, goals), rtol=0, atol=0)
    assert parametrize.is_parametrized(tuner.model, "alpha")  # still usable after the copies
    d = tp.DMP(2, 12, dtype=D64, learnable=("alpha",))
    param = d.alpha
    tuning.apply_tuned(d, {"alpha": 77.0, "width": plain.basis.width.tolist()})  # load_state_dict: in place
    assert d.alpha is param and float(d.alpha.detach()) == 77.0
    torch.testing.assert_close(d.basis.width, plain.basis.width)
