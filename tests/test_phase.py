"""Phase variables against closed forms and numerical integration."""

import pytest
import torch

import torchprim as tp
from torchprim import phase

D64 = torch.float64


def test_phase_grid_and_time_grid():
    z = phase.phase_grid(5, dtype=D64)
    torch.testing.assert_close(z, torch.tensor([0, 0.25, 0.5, 0.75, 1.0], dtype=D64))
    t = phase.time_grid(1.0, 0.25, dtype=D64)
    torch.testing.assert_close(t, torch.tensor([0, 0.25, 0.5, 0.75, 1.0], dtype=D64))


def test_linear_phase_time_scaling_and_clamp():
    t = torch.linspace(0, 2, 9, dtype=D64)
    z = phase.linear_phase(t, 1.0 / phase.time_grid(2.0, 0.25)[-1])  # alpha = 1 / T
    torch.testing.assert_close(z, t / 2)
    fast = phase.linear_phase(t, 1.0)  # twice as fast: ends at t = 1 and holds
    assert float(fast[-1]) == 1.0 and float(fast[4]) == 1.0
    alpha = torch.tensor([0.5, 1.0], dtype=D64)
    zb = phase.linear_phase(t, alpha, clamp=False)
    assert zb.shape == (2, 9)
    torch.testing.assert_close(zb[1], t)
    torch.testing.assert_close(phase.phase_speed(torch.tensor([2.0, 4.0])), torch.tensor([0.5, 0.25]))


def test_canonical_phase_solves_its_ode():
    tau, alpha_s = 0.7, 3.0
    dt = 1e-4
    t = torch.arange(0, 1.0 + dt / 2, dt, dtype=D64)
    s = phase.canonical_phase(t, tau, alpha_s)
    # explicit Euler of tau s' = -alpha_s s converges to the closed form at O(dt)
    s_euler = torch.cumprod(torch.full_like(t, 1 - alpha_s * dt / tau), 0) / (1 - alpha_s * dt / tau)
    assert float((s - s_euler).abs().max()) < 5e-4
    tt = t[:50].clone().requires_grad_(True)
    ss = phase.canonical_phase(tt, tau, alpha_s)
    (ds,) = torch.autograd.grad(ss.sum(), tt)
    torch.testing.assert_close(tau * ds, -alpha_s * ss.detach())
    assert float(s[0]) == 1.0


def test_bad_arguments():
    with pytest.raises(ValueError):
        phase.phase_grid(1)
    with pytest.raises(ValueError):
        phase.linear_phase(torch.zeros(3), 0.0)
    with pytest.raises(ValueError):
        phase.canonical_phase(torch.zeros(3), tau=-1.0)
    with pytest.raises(ValueError):
        phase.phase_speed(0.0)
    with pytest.raises(ValueError):
        phase.time_grid(1.0, 0.0)
    with pytest.raises(ValueError):
        phase.linear_phase(torch.zeros(3), float("nan"))
    with pytest.raises(ValueError):
        phase.canonical_phase(torch.zeros(3), tau=float("nan"))
    assert float(phase.time_grid(1.0, 0.6)[-1]) == pytest.approx(0.6)  # never past the duration


def test_integer_times_are_converted_before_the_rates():
    """torch.arange(5) is int64: alpha = 0.3 used to be cast to int64 (0) and refused."""
    t = torch.arange(5)
    z = phase.linear_phase(t, 0.3)
    assert z.dtype == torch.get_default_dtype()
    torch.testing.assert_close(z, torch.tensor([0.0, 0.3, 0.6, 0.9, 1.0]))
    s = phase.canonical_phase(t, 0.3)  # tau = 0.3
    torch.testing.assert_close(s, torch.exp(-torch.arange(5.0) / 0.3))
    torch.testing.assert_close(phase.canonical_phase(t, tau=2, alpha_s=torch.tensor(3)), torch.exp(-1.5 * torch.arange(5.0)))
    # a Python alpha against float64 times is rounded once, to float64 (not through float32)
    t64 = torch.linspace(0, 1, 7, dtype=D64)
    assert torch.equal(phase.linear_phase(t64, 0.3, clamp=False), 0.3 * t64)


def test_nan_times_and_huge_grids_are_refused():
    with pytest.raises(ValueError, match="t contains"):
        phase.linear_phase(torch.tensor([0.0, float("nan")]), 0.3)
    with pytest.raises(ValueError, match="t contains"):
        phase.canonical_phase(torch.tensor([float("nan")], dtype=D64))
    with pytest.raises(ValueError, match=r"1e\+30 samples"):  # was an OverflowError in int(inf)
        phase.time_grid(1.0, 1e-30)
    with pytest.raises(ValueError, match="MAX_GRID_SAMPLES"):
        phase.time_grid(1.0, 1e-320)  # duration / dt overflows to inf
    assert phase.time_grid(1.0, 1.0 / (phase.MAX_GRID_SAMPLES // 10)).shape == (phase.MAX_GRID_SAMPLES // 10 + 1,)


BAD_PHASE = [
    (lambda: phase.phase_grid("5"), TypeError, "n_steps"),
    (lambda: phase.phase_grid(5.0), TypeError, "n_steps"),
    (lambda: phase.phase_grid(5, dtype=torch.int64), TypeError, "float32"),
    (lambda: phase.phase_grid(5, dtype=torch.float16), TypeError, "float32"),
    (lambda: phase.time_grid("1", 0.1), TypeError, "duration"),
    (lambda: phase.time_grid(1.0, None), TypeError, "dt"),
    (lambda: phase.time_grid([1.0], 0.1), TypeError, "duration"),
    (lambda: phase.time_grid(1.0, -0.1), ValueError, "dt"),
    (lambda: phase.time_grid(float("inf"), 0.1), ValueError, "duration"),
    (lambda: phase.time_grid(1.0, 0.3, dtype=torch.int64), TypeError, "dtype"),
    (lambda: phase.phase_speed("a"), TypeError, "duration"),
    (lambda: phase.phase_speed(torch.ones(2, dtype=torch.complex64)), TypeError, "complex"),
    (lambda: phase.phase_speed(torch.ones(2, dtype=torch.float16)), TypeError, "float16"),
    (lambda: phase.phase_speed(torch.tensor([1.0, float("nan")])), ValueError, "duration"),
    (lambda: phase.phase_speed(2.0, "a"), TypeError, "total_phase"),
    (lambda: phase.phase_speed(2.0, 0.0), ValueError, "total_phase"),
    (lambda: phase.linear_phase("a", 0.3), TypeError, "t must be"),
    (lambda: phase.linear_phase(torch.tensor([float("inf")]), 0.3), ValueError, "t contains"),
    (lambda: phase.linear_phase(torch.zeros(3, dtype=torch.complex64), 0.3), TypeError, "complex"),
    (lambda: phase.linear_phase(torch.zeros(3, dtype=torch.bfloat16), 0.3), TypeError, "bfloat16"),
    (lambda: phase.linear_phase(torch.zeros(3), "a"), TypeError, "alpha"),
    (lambda: phase.linear_phase(torch.zeros(3), None), TypeError, "alpha"),
    (lambda: phase.linear_phase(torch.zeros(3), 0.3 + 1j), TypeError, "complex"),
    (lambda: phase.linear_phase(torch.zeros(3), -1.0), ValueError, "alpha"),
    (lambda: phase.linear_phase(torch.zeros(2, 3), torch.ones(4)), ValueError, "broadcast"),
    (lambda: phase.linear_phase(torch.zeros(3), 0.3, clamp="no"), TypeError, "clamp"),
    (lambda: phase.canonical_phase(torch.zeros(3), "a"), TypeError, "tau"),
    (lambda: phase.canonical_phase(torch.zeros(3), 1.0, 0.0), ValueError, "alpha_s"),
    (lambda: phase.canonical_phase(torch.zeros(3, dtype=D64), 1e-320), ValueError, "overflows"),
    (lambda: phase.canonical_phase(torch.zeros(2, 3), torch.ones(4)), ValueError, "broadcast"),
]


@pytest.mark.parametrize("call,exc,word", BAD_PHASE)
def test_bad_inputs_raise_named_errors(call, exc, word):
    with pytest.raises(exc, match=word):
        call()


def test_phases_under_vmap_and_grad_with_validation_off():
    """A () tau / alpha per member: canonical_phase and linear_phase read no value on the host."""
    t = torch.linspace(0, 1.5, 7, dtype=D64)
    taus = torch.tensor([0.5, 1.0, 2.0], dtype=D64)
    with tp.validate_args(False):
        s = torch.func.vmap(lambda tau: phase.canonical_phase(t, tau, 3.0))(taus)
        z = torch.func.vmap(lambda a: phase.linear_phase(t, a))(1.0 / taus)
        ds = torch.func.grad(lambda tau: phase.canonical_phase(t, tau, 3.0).sum())(taus[1])
    torch.testing.assert_close(s, torch.exp(-3.0 * t / taus[:, None]))  # the closed form
    torch.testing.assert_close(z, (t / taus[:, None]).clamp(0, 1))
    torch.testing.assert_close(ds, (3.0 * t / taus[1] ** 2 * torch.exp(-3.0 * t / taus[1])).sum())


def test_validation_off_skips_tensor_value_checks_but_not_python_numbers():
    t = torch.linspace(0, 1, 3, dtype=D64)
    with pytest.raises(ValueError, match="tau must be finite"):
        phase.canonical_phase(t, torch.tensor(-1.0, dtype=D64))
    with tp.validate_args(False):
        s = phase.canonical_phase(t, torch.tensor(-1.0, dtype=D64))  # not checked: a growing "phase"
        torch.testing.assert_close(s, torch.exp(t))
        with pytest.raises(ValueError, match="tau must be finite"):
            phase.canonical_phase(t, -1.0)  # a Python number is checked always
        with pytest.raises(ValueError, match="must broadcast"):
            phase.linear_phase(t.expand(2, 3), torch.ones(3, dtype=D64))  # shapes are checked always
