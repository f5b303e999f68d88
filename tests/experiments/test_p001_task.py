"""Paper 001's shared task code: the sensing switch and the robot rig that records demonstrations."""

import numpy as np
import pytest
import torch

from torchprim_experiments.p001_interaction import task
from torchprim.sim import arm7_xml, minimum_jerk

HOME = np.array([0.0, 0.3, 0.0, -1.6, 0.0, 1.0, 0.0])


def test_checks_name_the_allowed_values():
    with pytest.raises(ValueError, match=r"\('realistic', 'ideal'\)"):
        task.check_sensing("noisy")
    task.check_noise_choice("heldout", "reg_covar")
    task.check_noise_choice(0.05, "reg_covar")
    for bad in ("auto", 0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="reg_covar"):
            task.check_noise_choice(bad, "reg_covar")


@pytest.mark.parametrize("sensing", task.SENSING)
def test_the_rig_records_a_tracked_reference(sensing):
    """The recorded demonstration follows the reference to a few mrad; realistic encoders quantise
    to 0.01 deg, the ideal ones give the simulator's angles."""
    t = np.linspace(0.0, 1.0, 21)
    ref = HOME + minimum_jerk(t, 1.0)[0][:, None] * np.array([0.2, 0.1, 0.0, 0.2, 0.0, -0.1, 0.3])
    rig = task.RobotRig(arm7_xml("handle"), sensing, task.sensing_rng(0), 300.0, 30.0)
    q = rig.record(ref, t)
    assert q.shape == (21, 7) and q.dtype == torch.float64
    assert float((q - torch.as_tensor(ref)).abs().max()) < 0.02
    rec = rig.track(ref, t)
    steps = np.asarray(rec["q"]) / np.radians(0.01)
    quantised = np.allclose(steps, np.round(steps), atol=1e-6)
    assert quantised == (sensing == "realistic")


def test_mocap_noise_has_the_given_std():
    x = torch.zeros(4000, 3, dtype=torch.float64)
    y = task.mocap(x, 0.005, np.random.default_rng(0))
    assert float(y.std()) == pytest.approx(0.005, rel=0.05)


def test_ideal_rig_is_not_measured_and_realistic_is():
    """Ideal: no encoders and the plant's own model (the rig reads the simulator's truth);
    realistic: encoders and the perturbed model."""
    ideal = task.RobotRig(arm7_xml("handle"), "ideal", task.sensing_rng(0), 300.0, 30.0)
    assert not ideal.rig.measured and ideal.rig.model is ideal.env.model
    real = task.RobotRig(arm7_xml("handle"), "realistic", task.sensing_rng(0), 300.0, 30.0)
    assert real.rig.measured and real.rig.model is not real.env.model


def test_check_positive_names_the_expectation():
    task.check_positive(0.5, "kp")
    task.check_positive(3, "kp")
    for bad in (0.0, -1.0, float("inf"), float("nan"), True, "1"):
        with pytest.raises(ValueError, match="kp must be a finite number > 0; given"):
            task.check_positive(bad, "kp")


def test_sequential_selection_draws_like_the_runners_before_it_was_shared():
    """select_mixture(selection="sequential") makes the same fits with the same generator draws, in
    the same order, as the pole and assembly runners' inline code did before it was shared (written
    out here as the reference), so their earlier sweeps stay reproducible: the same K, reg_covar,
    scores and fitted weights."""
    import torchprim as tp
    from torchprim_experiments.p001_interaction.task import select_mixture

    g = torch.Generator().manual_seed(1)
    z = torch.linspace(0, 1, 15, dtype=torch.float64)[:, None].expand(8, 15, 1)  # (8, 15, 1)
    side = torch.tensor([1.0, -1.0] * 4, dtype=torch.float64)[:, None, None]  # (8, 1, 1)
    H = torch.cat([z, side * torch.sin(3.0 * z), z * 0], -1) + 0.02 * torch.randn(8, 15, 3, generator=g, dtype=torch.float64)
    R = (side * z).expand(8, 15, 2) + 0.02 * torch.randn(8, 15, 2, generator=g, dtype=torch.float64)
    make = lambda k, r: tp.MixtureInteractionProMP(k, 3, 2, 4, dtype=torch.float64, n_init=2, init_select="likelihood",
                                                   reg_covar=float(r))
    cands = (0.01, 0.1)
    out = select_mixture(make, H, R, torch.Generator().manual_seed(7), max_components=2, reg_covar="heldout",
                         select_reg_covar=0.05, reg_candidates=cands, reg_folds=2)
    # the runners' code before select_mixture (experiments/p001_interaction/mixture_pole.py at 66cc8f2)
    gen = torch.Generator().manual_seed(7)
    sel = make(1, 0.05).fit(H, R, candidates=range(1, 3), criterion="loo", generator=gen)
    K = int(sel.n_components)
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
    choice = tp.choose_by_heldout(list(cands), fit=lambda d, v: make(K, v).fit(*d, generator=torch.Generator().manual_seed(seed)),
                                  score=lambda m, d, v: m.log_prob(*d), data=(H, R), folds=2, seed=seed)
    model = make(K, float(choice.best)).fit(H, R, generator=gen)
    assert out["K"] == K and out["reg_covar"] == float(choice.best)
    assert out["k_scores"] == [float(v) for v in sel.selection.scores]
    assert out["reg_scores"] == [float(v) for v in choice.mean]
    for a, b in zip(out["model"].state_dict().values(), model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True)  # (unset buffers are NaN)
    with pytest.raises(ValueError, match="selection must be one of"):
        select_mixture(make, H, R, gen, max_components=2, reg_covar="heldout", select_reg_covar=0.05,
                       reg_candidates=cands, reg_folds=2, selection="greedy")
    with pytest.raises(ValueError, match="needs reg_covar='heldout'; given 0.05"):
        select_mixture(make, H, R, gen, max_components=2, reg_covar=0.05, select_reg_covar=0.05,
                       reg_candidates=cands, reg_folds=2, selection="joint")
