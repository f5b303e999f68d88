"""Paper 001 experiment 1's runner: the pole collision check and the config checks."""

import numpy as np
import pytest
import torch

from torchprim_experiments.p001_interaction import mixture_pole as mp
import torchprim as tp
from torchprim.sim import scene_xml


def test_pole_check_sees_the_hand_in_the_pole_and_not_beside_it():
    xml = scene_xml(end_effector="handle", pole=mp.POLE)
    touches = mp.PoleCheck(xml)
    kin = tp.Kinematics.from_mjcf(xml, end="ee")
    q0 = torch.as_tensor(mp.HOME)
    inside = kin.ik(torch.tensor([mp.POLE[0], mp.POLE[1], 0.6], dtype=torch.float64), q0=q0, tol=1e-8)
    beside = kin.ik(torch.tensor([mp.POLE[0], mp.POLE[1] + 0.2, 0.6], dtype=torch.float64), q0=q0, tol=1e-8)
    assert bool(inside.converged) and bool(beside.converged)
    assert touches(inside.q.numpy()[None])
    assert not touches(beside.q.numpy()[None])
    assert not touches(mp.HOME[None])
    assert touches(torch.stack([beside.q, inside.q]).numpy())  # anywhere along the trajectory
    assert 0.3 < touches.table_top < 1.0  # the table's top surface (m), the targets' reference height


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="n_demos"):
        mp.Config(n_demos=3)
    with pytest.raises(ValueError, match="pole radius"):
        mp.Config(side_offset=0.01)


def test_bad_sensing_and_regulariser_are_refused():
    with pytest.raises(ValueError, match="sensing must be one of"):
        mp.Config(sensing="perfect")
    with pytest.raises(ValueError, match="reg_covar must be 'heldout'"):
        mp.Config(reg_covar="auto")
    with pytest.raises(ValueError, match="reg_covar"):
        mp.Config(reg_covar=0.0)
    with pytest.raises(ValueError, match="reg_candidates"):
        mp.Config(reg_candidates=(0.05, -1.0))
    assert mp.Config(reg_covar=0.05).reg_covar == 0.05


def test_each_fold_chooses_k_and_reg_covar_on_its_training_demos():
    """Two well-separated interaction modes: the fold's nested leave-one-out picks K = 2 and the
    held-out choice returns one of the candidates, with a score per candidate."""
    g = torch.Generator().manual_seed(0)
    z = torch.linspace(0, 1, 20, dtype=torch.float64)[:, None].expand(10, 20, 1)  # (10, 20, 1)
    side = torch.tensor([1.0, -1.0] * 5, dtype=torch.float64)[:, None, None]  # (10, 1, 1)
    H = torch.cat([z, side * torch.sin(3.14 * z), z * 0], -1) + 0.01 * torch.randn(10, 20, 3, generator=g, dtype=torch.float64)
    R = (side * torch.sin(3.14 * z)).expand(10, 20, 7) + 0.01 * torch.randn(10, 20, 7, generator=g, dtype=torch.float64)
    cfg = mp.Config(n_demos=10, n_basis=4, max_components=2, reg_candidates=(0.01, 0.1), reg_folds=2)
    fold = mp.fit_fold(cfg, H, R, torch.Generator().manual_seed(0))
    assert fold["K"] == 2 and fold["model"].n_components == 2
    assert fold["reg_covar"] in (0.01, 0.1) and len(fold["reg_scores"]) == 2
    assert fold["loo_scores"][1] > fold["loo_scores"][0]
    fixed = mp.fit_fold(mp.Config(n_demos=10, n_basis=4, max_components=2, reg_covar=0.05), H, R,
                        torch.Generator().manual_seed(0))
    assert fixed["reg_covar"] == 0.05 and fixed["reg_scores"] is None


def test_joint_selection_scores_every_k_and_reg_covar_pair_and_takes_the_best():
    """selection="joint": each (K, reg_covar) pair by the same k-fold held-out likelihood; the pair
    taken is the best of the grid, and its row of scores is what choose_by_heldout gives for that K
    alone on the same folds and EM seeding (the K-major pairing of the grid is right)."""
    g = torch.Generator().manual_seed(0)
    z = torch.linspace(0, 1, 20, dtype=torch.float64)[:, None].expand(10, 20, 1)  # (10, 20, 1)
    side = torch.tensor([1.0, -1.0] * 5, dtype=torch.float64)[:, None, None]  # (10, 1, 1)
    H = torch.cat([z, side * torch.sin(3.14 * z), z * 0], -1) + 0.01 * torch.randn(10, 20, 3, generator=g, dtype=torch.float64)
    R = (side * torch.sin(3.14 * z)).expand(10, 20, 7) + 0.01 * torch.randn(10, 20, 7, generator=g, dtype=torch.float64)
    cfg = mp.Config(n_demos=10, n_basis=4, max_components=2, reg_candidates=(0.01, 0.1), reg_folds=2, selection="joint")
    fold = mp.fit_fold(cfg, H, R, torch.Generator().manual_seed(0))
    assert fold["K"] == 2 and fold["model"].n_components == 2  # two separated modes
    assert len(fold["loo_scores"]) == 2 and len(fold["reg_scores"]) == 2
    best = max(fold["loo_scores"])
    assert fold["loo_scores"][fold["K"] - 1] == best == max(fold["reg_scores"])
    assert fold["reg_scores"][cfg.reg_candidates.index(fold["reg_covar"])] == best
    seed = int(torch.randint(0, 2**31 - 1, (1,), generator=torch.Generator().manual_seed(0)))  # the helper's draw
    alone = tp.choose_by_heldout(
        list(cfg.reg_candidates),
        fit=lambda d, v: mp._mixture(cfg, 2, v).fit(*d, generator=torch.Generator().manual_seed(seed)),
        score=lambda m, d, v: m.log_prob(*d), data=(H, R), folds=2, seed=seed)
    np.testing.assert_allclose(fold["reg_scores"], alone.mean.numpy(), rtol=1e-12)
    with pytest.raises(ValueError, match="selection must be one of"):
        mp.Config(selection="both")
    with pytest.raises(ValueError, match="needs reg_covar='heldout'; given 0.05"):
        mp.Config(selection="joint", reg_covar=0.05)


def test_bad_gains_duration_and_selection_regulariser_are_refused():
    for name in ("kp", "kd", "duration", "select_reg_covar"):
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(ValueError, match=f"{name} must be a finite number > 0; given"):
                mp.Config(**{name: bad})


def test_quick_realistic_run_records_encoders_and_observes_the_held_out_human_once(tmp_path, monkeypatch):
    """Seeded quick run end to end (realistic sensing; samples every 20 ms, on the 1 kHz encoder
    instants): the recorded robot angles are the encoders' (multiples of 0.01 deg), the training
    human paths carry the motion-capture noise, and each held-out test observation is the true path
    plus *one* draw of ``obs_noise`` (not the training recording plus a second one); every fold
    records its ``K`` and ``reg_covar``; the metrics are finite and the figure is written."""
    import numpy as np

    seen = []  # the test observations the single Gaussian is conditioned on
    condition = tp.InteractionProMP.condition

    def spy(self, z, obs, *args, **kwargs):
        seen.append(obs.clone())
        return condition(self, z, obs, *args, **kwargs)

    monkeypatch.setattr(tp.InteractionProMP, "condition", spy)
    cfg = mp.Config(**{**mp.QUICK, "duration": 0.58})  # 30 samples, 20 ms apart
    sim = mp.simulate(cfg)
    steps = sim["R"].numpy() / np.radians(0.01)
    assert np.allclose(steps, np.round(steps), atol=1e-6)  # the encoders' quantisation
    assert float((sim["H"] - sim["H_true"]).std()) == pytest.approx(cfg.obs_noise, rel=0.15)
    assert len(seen) == cfg.n_demos
    err = torch.stack(seen) - sim["H_true"]  # (B, T, 3) the observation noise alone
    assert float(err.std()) == pytest.approx(cfg.obs_noise, rel=0.15)  # one draw: 5 mm, not sqrt(2) x 5 mm
    metrics, summary = mp.evaluate(cfg, sim)
    assert metrics["sensing"] == "realistic"
    assert len(metrics["k_per_fold"]) == cfg.n_demos and sum(metrics["k_counts"].values()) == cfg.n_demos
    assert all(1 <= k <= cfg.max_components for k in metrics["k_per_fold"])
    assert all(r in cfg.reg_candidates for r in metrics["reg_covar_per_fold"])
    assert all(len(s) == cfg.max_components for s in metrics["loo_scores_per_fold"])
    assert all(len(s) == len(cfg.reg_candidates) for s in metrics["reg_scores_per_fold"])
    for key in ("single", "mixture"):
        for c in ("ee_rmse_mm_median", "final_error_mm_median"):
            assert np.isfinite(metrics[f"{key}_{c}"]) and metrics[f"{key}_{c}"] > 0
        assert 0.0 <= metrics[f"{key}_pole_hit_fraction"] <= 1.0
    assert [s["method"] for s in summary] == list(mp.METHODS)
    assert mp.report(cfg, sim, tmp_path).exists()
