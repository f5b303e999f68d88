"""The Demonstrations container: checks, indexing, channels, padding, splits, conversions, signals."""

import math

import pytest
import torch

from torchprim.data import Demonstrations
from torchprim.data.demonstrations import check_times, padded_phases, stack_samples

D64 = torch.float64


@pytest.fixture
def demos(gen):
    vals, times = [], []
    for i, n in enumerate((50, 63, 41)):
        t = 1.7e9 + i * 10.0 + torch.cumsum(0.005 + 0.01 * torch.rand(n, generator=gen, dtype=D64), 0)
        vals.append(torch.stack([torch.sin(t - t[0]), torch.cos(t - t[0]), 2.0 + 0.01 * torch.randn(n, generator=gen, dtype=D64)], -1))
        times.append(t)
    return Demonstrations(vals, times, channels=["q0", "q1", "fx"], units={"q0": "rad", "q1": "rad", "fx": "N"},
                          metadata=[{"source": f"d{i}.csv"} for i in range(3)])


def test_contents_and_phases(demos):
    assert len(demos) == 3 and demos.n_channels == 3 and demos.lengths == [50, 63, 41]
    assert demos.channels == ("q0", "q1", "fx") and demos.units["fx"] == "N"
    assert all(t.dtype == D64 for t in demos.times)  # stamps stay float64 (1.7e9 s)
    z = demos.phases()
    for zi, t in zip(z, demos.times):
        assert float(zi[0]) == 0.0 and float(zi[-1]) == 1.0
        torch.testing.assert_close(zi, (t - t[0]) / (t[-1] - t[0]))
    torch.testing.assert_close(demos.durations, torch.stack([t[-1] - t[0] for t in demos.times]))
    assert "3 demos" in repr(demos)


def test_indexing_selection_and_split(demos, gen):
    one = demos[1]
    assert one.values.shape == (63, 3) and one.metadata["source"] == "d1.csv"
    assert demos[-1].values.shape == (41, 3)
    assert demos[1:].lengths == [63, 41]
    assert demos[[2, 0]].lengths == [41, 50]
    assert demos[torch.tensor([True, False, True])].lengths == [50, 41]
    q = demos.select("q*")
    assert q.channels == ("q0", "q1") and q.units == {"q0": "rad", "q1": "rad"}
    torch.testing.assert_close(q.values[0], demos.values[0][:, :2])
    assert demos.select("fx", "q0").channels == ("fx", "q0")  # the order given
    assert demos["fx"].n_channels == 1 and demos[["q1", "fx"]].channels == ("q1", "fx")
    train, test = demos.split(test=[1])
    assert train.lengths == [50, 41] and test.lengths == [63]
    train, test = demos.split(0.3, generator=torch.Generator().manual_seed(0))
    assert len(train) + len(test) == 3 and len(test) == 1
    train, test = demos.split(0.3)
    assert test.lengths == [41]  # without a generator the last demos are the test set


def test_pad_stack_to_and_concat(demos):
    v, t, m = demos.pad()
    assert v.shape == (3, 63, 3) and t.dtype == D64 and m.dtype == torch.bool
    assert int(m.sum()) == 50 + 63 + 41
    torch.testing.assert_close(v[2, :41], demos.values[2])
    assert bool((v[2, 41:] == 0).all()) and bool((t[2, 41:] == demos.times[2][-1]).all())
    with pytest.raises(ValueError, match="different lengths"):
        demos.stacked()
    assert Demonstrations(torch.zeros(4, 5, 2), dt=0.1).stacked().shape == (4, 5, 2)
    f32 = demos.to(dtype=torch.float32)
    assert f32.dtype == torch.float32 and f32.times[0].dtype == D64
    with pytest.raises(TypeError, match="float32 or torch.float64"):
        demos.to(dtype=torch.float16)
    both = Demonstrations.concat([demos, demos[:1]])
    assert both.lengths == [50, 63, 41, 50]
    with pytest.raises(ValueError, match="has channels"):
        Demonstrations.concat([demos, demos.select("q0")])


def test_dt_construction_and_with_channels():
    d = Demonstrations([torch.zeros(4, 1), torch.ones(6, 1)], dt=[0.1, 0.2], t0=2.0)
    torch.testing.assert_close(d.times[1], 2.0 + 0.2 * torch.arange(6, dtype=D64))
    assert d.channels == ("x0",)
    e = d.with_channels([torch.zeros(4, 1), torch.zeros(6, 1)], ["y"], units=["m"])
    assert e.channels == ("x0", "y") and e.units["y"] == "m"
    with pytest.raises(ValueError, match="already exist"):
        e.with_channels([torch.zeros(4, 1), torch.zeros(6, 1)], ["y"])


def test_signals_on_the_set(demos):
    r = demos.resample(rate=100.0)
    for t, v, t_old in zip(r.times, r.values, demos.times):
        step = t[1:] - t[:-1]
        # float64 resolves a stamp of 1.7e9 s to 2.4e-7 s
        torch.testing.assert_close(step, torch.full_like(step, 0.01), atol=5e-7, rtol=0)
        assert float(t[0]) == float(t_old[0]) and float(t[-1]) <= float(t_old[-1])
        # q0 = sin(t - t0): linear interpolation of a smooth signal at ~10 ms spacing
        assert (v[:, 0] - torch.sin(t - t[0])).abs().max() < 1e-4
    d = demos.select("q*").with_derivatives("q*", order=2)
    assert d.channels == ("q0", "q1", "q0_d", "q1_d", "q0_dd", "q1_dd")
    assert d.units["q0_d"] == "rad/s" and d.units["q1_dd"] == "rad/s^2"
    t = d.times[0] - d.times[0][0]
    assert (d.values[0][:, 2] - torch.cos(t)).abs().max() < 1e-3  # d/dt sin = cos
    assert (d.values[0][:, 5] + torch.cos(t)).abs().max() < 1e-2  # d2/dt2 cos = -cos
    tared = demos.tare("fx", duration=0.05)
    assert abs(tared.metadata[0]["tare"]["fx"] - 2.0) < 0.02
    assert tared.values[0][:, 2].mean().abs() < 0.02
    torch.testing.assert_close(tared.values[0][:, :2], demos.values[0][:, :2])


def test_bad_input_names_the_demo_and_file():
    good = torch.zeros(5, 2)
    with pytest.raises(ValueError, match="needs timestamps"):
        Demonstrations([good])
    with pytest.raises(ValueError, match="not both"):
        Demonstrations([good], times=[torch.arange(5.0)], dt=0.1)
    with pytest.raises(ValueError, match=r"demo 1 \(b\.csv\) has 3 channels where demo 0 has 2"):
        Demonstrations([good, torch.zeros(5, 3)], dt=0.1, metadata=[{}, {"source": "b.csv"}])
    bad = good.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"demo 0 \(a\.csv\): NaN/inf values in rows \[3\].*channels \['y'\]"):
        Demonstrations([bad], dt=0.1, channels=["x", "y"], metadata=[{"source": "a.csv"}])
    with pytest.raises(ValueError, match="is empty"):
        Demonstrations([torch.zeros(0, 2)], dt=0.1)
    with pytest.raises(ValueError, match="needs >= 2"):
        Demonstrations([torch.zeros(1, 2)], dt=0.1)
    with pytest.raises(ValueError, match="non-monotonic"):
        Demonstrations([good], times=[torch.tensor([0.0, 1.0, 0.5, 2.0, 3.0])])
    with pytest.raises(ValueError, match="unique"):
        Demonstrations([good], dt=0.1, channels=["a", "a"])
    with pytest.raises(ValueError, match="expected 2 names"):
        Demonstrations([good], dt=0.1, channels=["a"])
    with pytest.raises(ValueError, match="no channel matches 'z'"):
        Demonstrations([good], dt=0.1).select("z")
    with pytest.raises(ValueError, match="at least one demo"):
        Demonstrations([], dt=0.1)
    with pytest.raises(IndexError):
        Demonstrations([good], dt=0.1)[3]


def test_time_helpers():
    ts = check_times(torch.arange(6.0).reshape(2, 3), [3, 3])
    assert all(t.dtype == D64 for t in ts)
    with pytest.raises(ValueError, match="NaN/inf timestamps"):
        check_times([torch.tensor([0.0, math.nan, 1.0])], [3])
    z, dur = padded_phases([torch.tensor([0.0, 1.0, 4.0]), torch.tensor([5.0, 6.0])], [3, 2], torch.zeros((), dtype=D64))
    torch.testing.assert_close(z, torch.tensor([[0.0, 0.25, 1.0], [0.0, 1.0, 1.0]], dtype=D64))
    torch.testing.assert_close(dur, torch.tensor([4.0, 1.0], dtype=D64))
    z, dur = padded_phases(None, [3, 2], torch.zeros(()))
    torch.testing.assert_close(z, torch.tensor([[0.0, 0.5, 1.0], [0.0, 1.0, 1.0]]))
    assert bool(dur.isnan().all())
    x = stack_samples([torch.ones(3, 2), torch.zeros(2, 2)], [torch.tensor([0.0, 1.0, 4.0]), torch.tensor([5.0, 6.0])], "time")
    torch.testing.assert_close(x[:, 0], torch.tensor([0.0, 1.0, 4.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="needs timestamps"):
        stack_samples([torch.ones(3, 2)], None, "time")


def test_value_checks_run_only_with_validation_on():
    """NaN values and unordered stamps are refused with validation on and kept with it off; the
    structural checks (lengths, channel counts) run either way."""
    import torchprim as tp

    v = torch.tensor([[0.0], [float("nan")], [2.0]], dtype=D64)
    t = torch.tensor([0.0, 2.0, 1.0], dtype=D64)
    with pytest.raises(ValueError, match="NaN/inf values"):
        Demonstrations(v, [t.sort().values])
    with pytest.raises(ValueError, match="strictly increasing"):
        check_times([t], [3])
    with tp.validate_args(False):
        d = Demonstrations(v, [t])
        assert d.times[0].tolist() == [0.0, 2.0, 1.0] and bool(torch.isnan(d.values[0][1, 0]))
        with pytest.raises(ValueError, match=r"expected \(3,\)"):
            check_times([t[:2]], [3])
