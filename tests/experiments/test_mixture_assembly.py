"""Paper 001 experiment 2's runner: the adjusted Rand index and the config checks."""

import itertools
from math import comb

import numpy as np
import pytest

from torchprim_experiments.p001_interaction import mixture_assembly as ma


def _ari_by_pairs(a, b):
    """Reference: count agreeing pairs one by one, then Hubert & Arabie's chance correction."""
    n = len(a)
    both = sum(a[i] == a[j] and b[i] == b[j] for i, j in itertools.combinations(range(n), 2))
    sa = sum(comb(int(c), 2) for c in np.unique(a, return_counts=True)[1])
    sb = sum(comb(int(c), 2) for c in np.unique(b, return_counts=True)[1])
    expected = sa * sb / comb(n, 2)
    return (both - expected) / (0.5 * (sa + sb) - expected)


def test_adjusted_rand_index_against_hand_value_and_pair_counting():
    assert ma.adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 2]) == pytest.approx(4 / 7)
    assert ma.adjusted_rand_index([0, 0, 1, 1, 2], [5, 5, 3, 3, 9]) == pytest.approx(1.0)  # relabeling
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.integers(0, 3, 30), rng.integers(0, 4, 30)
        assert ma.adjusted_rand_index(a, b) == pytest.approx(_ari_by_pairs(a, b), abs=1e-12)


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="equal length"):
        ma.adjusted_rand_index([0, 1, 1], [0, 1])
    with pytest.raises(ValueError, match="demos_per_pattern"):
        ma.Config(demos_per_pattern=(15, 20))
    with pytest.raises(ValueError, match="observed_fraction"):
        ma.Config(observed_fraction=0.0)


def test_bad_sensing_coupling_and_regulariser_are_refused():
    with pytest.raises(ValueError, match="sensing must be one of"):
        ma.Config(sensing="truth")
    with pytest.raises(ValueError, match="robot_coupling must be one of"):
        ma.Config(robot_coupling="linear")
    with pytest.raises(ValueError, match="reg_covar"):
        ma.Config(reg_covar="best")
    with pytest.raises(ValueError, match="reg_folds"):
        ma.Config(reg_folds=1)
    with pytest.raises(ValueError, match=r"selection must be one of \('sequential', 'joint'\); given 'both'"):
        ma.Config(selection="both")
    with pytest.raises(ValueError, match="needs reg_covar='heldout'; given 0.05"):
        ma.Config(selection="joint", reg_covar=0.05)
    assert ma.Config(selection="joint").selection == "joint"


def test_meeting_points_follow_the_pattern_coupling():
    """per_pattern: the plate follows the goal, the screw tray only sideways, the box not at all;
    shared: every pattern follows the goal, with the same offsets at the centre of the goal region."""
    labels = np.array([0, 1, 2])
    shift = np.array([0.05, -0.04, 0.03])
    per = ma.Config()
    centre = ma.meeting_points(per, labels, np.tile(ma.GOAL, (3, 1)))
    moved = ma.meeting_points(per, labels, np.tile(ma.GOAL + shift, (3, 1)))
    np.testing.assert_allclose(moved - centre, [shift, [shift[0], shift[1], 0.0], [0.0, 0.0, 0.0]], atol=1e-12)
    shared = ma.Config(robot_coupling="shared")
    np.testing.assert_allclose(ma.meeting_points(shared, labels, np.tile(ma.GOAL, (3, 1))), centre, atol=1e-12)
    np.testing.assert_allclose(ma.meeting_points(shared, labels, np.tile(ma.GOAL + shift, (3, 1))) - centre,
                               np.tile(shift, (3, 1)), atol=1e-12)


def test_bad_gains_duration_arc_spread_and_selection_regulariser_are_refused():
    for name in ("kp", "kd", "duration", "select_reg_covar"):
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(ValueError, match=f"{name} must be a finite number > 0; given"):
                ma.Config(**{name: bad})
    for bad in (-0.1, 1.0, 1.5):
        with pytest.raises(ValueError, match=r"arc_spread must be in \[0, 1\)"):
            ma.Config(arc_spread=bad)
    assert ma.Config(arc_spread=0.0).arc_spread == 0.0


QUICK_RUN = {**ma.QUICK, "duration": 0.58}  # 30 samples, 20 ms apart: on the 1 kHz encoder instants


@pytest.mark.parametrize("sensing", ["realistic", "ideal"])
def test_quick_run_end_to_end(sensing, tmp_path):
    """Seeded quick run: the recorded robot angles are the encoders' (multiples of 0.01 deg) only
    with realistic sensing; ``K`` and ``reg_covar`` are chosen in range, the metrics are finite,
    and the mixture's predicted robot trajectory is closer to the demonstrator's than the single
    Gaussian's (this seed and size, both sensing modes)."""
    cfg = ma.Config(**QUICK_RUN, sensing=sensing)
    sim = ma.simulate(cfg)
    steps = sim["Rt"].numpy() / np.radians(0.01)
    assert np.allclose(steps, np.round(steps), atol=1e-6) == (sensing == "realistic")
    noise = float((sim["H"] - sim["H_true"]).std())  # the training human paths: motion-capture recordings
    assert noise == (pytest.approx(cfg.obs_noise, rel=0.15) if sensing == "realistic" else 0.0)
    metrics, summary = ma.evaluate(cfg, sim)
    assert metrics["sensing"] == sensing
    assert 1 <= metrics["n_components"] <= cfg.max_components
    assert metrics["reg_covar"] in cfg.reg_candidates and len(metrics["reg_scores"]) == len(cfg.reg_candidates)
    assert len(metrics["loo_scores"]) == cfg.max_components
    assert -1.0 <= metrics["adjusted_rand_index"] <= 1.0 and 0.0 <= metrics["k_star_accuracy"] <= 1.0
    for key in ("mixture", "single"):
        assert np.isfinite(metrics[f"{key}_robot_rmse_rad"]) and np.isfinite(metrics[f"{key}_end_error_mm"])
        assert 0.0 <= metrics[f"{key}_success_rate"] <= 1.0
    assert metrics["mixture_robot_rmse_rad"] < metrics["single_robot_rmse_rad"]
    assert len(summary) == 2 * len(ma.PATTERNS)
    assert ma.report(cfg, sim, tmp_path).exists()

