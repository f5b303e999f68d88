"""The validation switch (torchprim.set_validate_args / validate_args / get_validate_args) and what it
gates: value checks raise with it on and are skipped (the values pass through) with it off."""

from __future__ import annotations

import math

import pytest
import torch

import torchprim as tp
from torchprim import gaussian as G

D64 = torch.float64


@pytest.fixture(autouse=True)
def restore_validation():
    before = tp.get_validate_args()
    yield
    tp.set_validate_args(before)


# ---------------------------------------------------------------------------------------- the switch


def test_default_set_get():
    assert tp.get_validate_args() is True
    tp.set_validate_args(False)
    assert tp.get_validate_args() is False
    tp.set_validate_args(True)
    assert tp.get_validate_args() is True


@pytest.mark.parametrize("bad", [0, 1, None, "no", torch.tensor(True)])
def test_non_bool_is_a_type_error(bad):
    with pytest.raises(TypeError, match="True or False"):
        tp.set_validate_args(bad)
    with pytest.raises(TypeError, match="True or False"):
        tp.validate_args(bad)
    assert tp.get_validate_args() is True


def test_context_manager_nests_and_restores_on_exception():
    with tp.validate_args(False):
        assert not tp.get_validate_args()
        with tp.validate_args(True):
            assert tp.get_validate_args()
            with tp.validate_args(False):
                assert not tp.get_validate_args()
            assert tp.get_validate_args()
        assert not tp.get_validate_args()
    assert tp.get_validate_args()
    with pytest.raises(RuntimeError, match="boom"):
        with tp.validate_args(False):
            raise RuntimeError("boom")
    assert tp.get_validate_args()
    cm = tp.validate_args(False)  # one instance re-entered (nested) keeps a stack of previous values
    with cm:
        with cm:
            assert not tp.get_validate_args()
        assert not tp.get_validate_args()
    assert tp.get_validate_args()


def test_decorator():
    @tp.validate_args(False)
    def inner():
        return tp.get_validate_args()

    assert inner() is False and tp.get_validate_args() is True

    @tp.validate_args(False)
    def fails():
        raise ValueError("x")

    with pytest.raises(ValueError):
        fails()
    assert tp.get_validate_args() is True


# ---------------------------------------------------------------------------------------- what it gates


@pytest.fixture
def promp(gen):
    Y = torch.randn(10, 20, 2, generator=gen, dtype=D64).cumsum(1) * 0.1
    return tp.ProMP(2, 5, dtype=D64).fit(Y)


@pytest.fixture
def ip(gen):
    H = torch.randn(8, 20, 2, generator=gen, dtype=D64).cumsum(1) * 0.1
    R = torch.randn(8, 20, 3, generator=gen, dtype=D64).cumsum(1) * 0.1
    return tp.InteractionProMP(2, 3, 4).fit(H, R, dt=0.01)


def _nan(shape):
    x = torch.zeros(shape, dtype=D64)
    x.view(-1)[0] = math.nan
    return x


def _calls(promp, ip):
    z1 = torch.tensor([0.5], dtype=D64)
    cond = promp.conditioner()
    A = torch.eye(3, dtype=D64)
    return {
        "ProMP.condition": lambda: promp.condition(z1, _nan((1, 2))).mean,
        "ProMP.log_prob": lambda: promp.log_prob(_nan((20, 2))),
        "ProMP.fit": lambda: tp.ProMP(2, 5, dtype=D64).fit(_nan((4, 20, 2)) + torch.linspace(0, 1, 20, dtype=D64)[:, None]).mean,
        "ViaPointConditioner": lambda: cond(z1, _nan((1, 2)))[0],
        "InteractionProMP.condition": lambda: ip.condition(z1, _nan((1, 2))).mean,
        "gaussian.condition": lambda: G.condition(torch.zeros(3, dtype=D64), A, _nan(3), H=A, noise=0.1)[0],
        "gaussian.psd_safe_cholesky": lambda: G.psd_safe_cholesky(A + _nan((3, 3))),
        "gaussian.to_mvn": lambda: G.to_mvn(_nan(3), A).loc,
        "gaussian.marginal_log_likelihood": lambda: G.marginal_log_likelihood(torch.zeros(3, dtype=D64), A, _nan(3),
                                                                              index=torch.arange(3), noise=0.1),
    }


CALLS = ["ProMP.condition", "ProMP.log_prob", "ProMP.fit", "ViaPointConditioner", "InteractionProMP.condition",
         "gaussian.condition", "gaussian.psd_safe_cholesky", "gaussian.to_mvn", "gaussian.marginal_log_likelihood"]


@pytest.mark.parametrize("name", CALLS)
def test_nan_raises_with_validation_on_and_passes_through_with_it_off(promp, ip, name):
    call = _calls(promp, ip)[name]
    with pytest.raises(ValueError, match="NaN"):
        call()
    with tp.validate_args(False):
        out = call()
    assert torch.isnan(out).any()


def test_value_checks_of_numbers_and_tensors(promp):
    z1 = torch.tensor([0.5], dtype=D64)
    y = torch.zeros(1, 2, dtype=D64)
    with pytest.raises(ValueError, match="finite and > 0"):
        promp.condition(z1, y, noise=torch.tensor(-1.0, dtype=D64))
    with pytest.raises(ValueError, match="phase_speed"):
        promp.marginal(z1, with_velocity=True, phase_speed=torch.tensor(-1.0, dtype=D64))
    with pytest.raises(ValueError, match="noise must be > 0"):  # a Python number is checked always
        with tp.validate_args(False):
            G.condition(torch.zeros(2, dtype=D64), torch.eye(2, dtype=D64), y[0], index=[0, 1], noise=-1.0)
    with pytest.raises(ValueError, match="distinct ints"):  # Python indices: structural, always checked
        with tp.validate_args(False):
            promp.mean_trajectory(z1, dofs=[0, 0])
    with tp.validate_args(False):
        promp.condition(z1, y, noise=torch.tensor(-1.0, dtype=D64))  # no check: a meaningless posterior
        promp.marginal(z1, with_velocity=True, phase_speed=torch.tensor(-1.0, dtype=D64), include_noise=True)
    with pytest.raises(ValueError, match="distinct ints"):
        promp.mean_trajectory(z1, dofs=torch.tensor([0, 0]))


def test_estimate_speed_checks_the_models_alpha_only_while_validating(ip):
    t = torch.tensor([0.0, 0.02], dtype=D64)
    y = torch.zeros(2, 2, dtype=D64)
    est = tp.estimate_speed(ip, t, y, torch.linspace(0, 0.1, 3, dtype=D64))
    with tp.validate_args(False):
        off = tp.estimate_speed(ip, t, y, torch.linspace(0, 0.1, 3, dtype=D64))
    torch.testing.assert_close(off.alpha_mean, est.alpha_mean)
    torch.testing.assert_close(off.controlled.mean, est.controlled.mean)
    with pytest.raises(ValueError, match="t_obs and t_query must be finite"):
        tp.estimate_speed(ip, _nan(2), y, t)
    with pytest.raises(ValueError, match="alpha_mean > 0"):  # numbers given: checked always
        with tp.validate_args(False):
            tp.estimate_speed(ip, t, y, t, alpha_mean=-1.0, alpha_std=0.1)
