"""Tests of torchprim.data.signals: filtered derivatives, resampling, segmentation, tare.

Oracles: analytic signals (sines + polynomials) and their derivatives, ``scipy.signal.savgol_filter``
on uniform sampling, ``np.interp``, ``np.gradient`` as the naive baseline, exact reproduction of
polynomials.  All randomness is seeded; tolerances are ~2x the errors measured with these seeds.
"""

import math

import numpy as np
import pytest
import torch
from scipy.signal import savgol_filter

from torchprim.data.signals import (
    Segmentation,
    derivatives,
    resample,
    segment,
    split,
    tare,
    uniform_times,
)

ROS_T0 = 1.7e9  # a ROS stamp, seconds since 1970


def jittered_times(rng, T, dt, jitter=0.4, t0=0.0):
    """``(T,)`` float64 stamps with steps ``dt * (1 + U(-jitter, jitter))``."""
    return t0 + np.concatenate(([0.0], np.cumsum(dt * (1 + rng.uniform(-jitter, jitter, T - 1)))))


def analytic(t):
    """Two channels ``sin(2 pi f t) + a t^2 + b t`` and their exact first and second derivatives, ``(T, 2)``."""
    w = 2 * np.pi * np.array([0.5, 0.8])
    a, b = np.array([0.3, -0.2]), np.array([0.1, 0.0])
    tt = t[:, None]
    x = np.sin(w * tt) + a * tt**2 + b * tt
    xd = w * np.cos(w * tt) + 2 * a * tt + b
    xdd = -(w**2) * np.sin(w * tt) + 2 * a
    return x, xd, xdd


def np_(*ts):
    return [t.numpy() for t in ts]


# ----------------------------------------------------------------------------------------------
# derivatives: savgol
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("n, polyorder", [(11, 3), (21, 3), (9, 2), (15, 4), (7, 1)])
def test_savgol_matches_scipy_on_uniform_sampling(rng, n, polyorder):
    # on uniform sampling the shifted end windows are savgol_filter's mode="interp": agreement
    # at every sample, the ends included
    dt, T = 0.01, 200
    t = 2.0 + dt * np.arange(T)
    y = np.sin(2 * np.pi * 0.7 * t) + 0.3 * t**2 + 0.01 * rng.standard_normal(T)
    order = min(2, polyorder)
    out = np_(*derivatives(torch.tensor(y), torch.tensor(t), order=order, window=(n - 1) * dt, polyorder=polyorder))
    for k in range(order + 1):
        ref = savgol_filter(y, n, polyorder, deriv=k, delta=dt, mode="interp")
        np.testing.assert_allclose(out[k], ref, rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("window", [0.05, 0.2, 1.0])
def test_savgol_exact_for_polynomials_on_uneven_times_and_gaps(rng, window):
    # a cubic is reproduced exactly by a cubic fit whatever the window, the sampling, the ends,
    # and a gap (0.5 s, wider than the smaller windows) that forces the widened fits
    t = jittered_times(rng, 300, 0.01)
    t[150:] += 0.5
    c = np.array([0.5, -1.0, 0.7, -0.2])
    x = np.polynomial.polynomial.polyval(t, c)
    xd = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(c))
    xdd = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(c, 2))
    xs, vd, vdd = np_(*derivatives(torch.tensor(x), torch.tensor(t), window=window, polyorder=3))
    np.testing.assert_allclose(xs, x, atol=1e-10)
    np.testing.assert_allclose(vd, xd, atol=1e-9)
    np.testing.assert_allclose(vdd, xdd, atol=1e-7)


def test_savgol_noisy_uneven_analytic_including_ends(rng):
    # 200 Hz, +-40 % jitter, 1 mm noise; a 0.2 s window.  |xd| <= ~6, |xdd| <= ~25.
    t = jittered_times(rng, 800, 0.005)
    x, xd, xdd = analytic(t)
    y = x + 1e-3 * rng.standard_normal(x.shape)
    xs, vd, vdd = np_(*derivatives(torch.tensor(y), torch.tensor(t), window=0.2))
    inner, ends = slice(10, -10), np.r_[0:10, len(t) - 10:len(t)]   # ends: the first / last 0.05 s
    err = lambda a, b, s: np.abs(a - b)[s].max()
    assert err(xs, x, slice(None)) < 2e-3
    assert err(vd, xd, inner) < 0.05 and err(vd, xd, ends) < 0.08      # measured 0.023, 0.034
    assert err(vdd, xdd, inner) < 1.5 and err(vdd, xdd, ends) < 3.0    # measured 0.66, 1.5
    # the naive differences on the same data are an order of magnitude (xd) / two orders (xdd) worse
    g = np.gradient(y, t, axis=0)
    gg = np.gradient(g, t, axis=0)
    assert np.abs(g - xd).max() > 10 * err(vd, xd, slice(None))
    assert np.abs(gg - xdd).max() > 50 * err(vdd, xdd, slice(None))
    # the default window (0.1 s at 200 Hz) is still far better than np.gradient
    _, vd0, vdd0 = np_(*derivatives(torch.tensor(y), torch.tensor(t)))
    assert np.abs(vd0 - xd).max() < 0.1 and np.abs(vdd0 - xdd).max() < 4.0   # measured 0.063, 2.3


def test_default_window_rule(rng):
    # max(0.1 s, 2 * polyorder * median dt): 0.1 s at 200 Hz, 6 * 0.05 s = 0.3 s at 20 Hz
    for dt, expected in [(0.005, 0.1), (0.05, 0.3)]:
        t = jittered_times(rng, 200, dt, jitter=0.1)
        expected = max(0.1, 6 * float(np.median(np.diff(t))))
        y = torch.tensor(analytic(t)[0] + 1e-3 * rng.standard_normal((200, 2)))
        for a, b in zip(derivatives(y, t), derivatives(y, t, window=expected)):
            np.testing.assert_array_equal(a.numpy(), b.numpy())
    # a recording shorter than the default window: the window is clipped to its span (one fit)
    t = 0.001 * np.arange(20)
    c = np.array([1.0, 2.0, -3.0, 0.5])
    x = np.polynomial.polynomial.polyval(t, c)
    _, vd = derivatives(torch.tensor(x), t, order=1)
    np.testing.assert_allclose(vd.numpy(), np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyder(c)),
                               atol=1e-7)


def test_ros_stamps_and_dtypes(rng):
    t = jittered_times(rng, 400, 0.005, t0=ROS_T0)
    x, xd, _ = analytic(t - t[0])
    y = x + 1e-3 * rng.standard_normal(x.shape)
    ros = derivatives(torch.tensor(y), torch.tensor(t, dtype=torch.float64))
    rel = derivatives(torch.tensor(y), torch.tensor(t - t[0]))
    for a, b in zip(ros, rel):  # all arithmetic is on offsets from t[0], exact in float64
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    assert np.abs(ros[1].numpy() - xd).max() < 0.2   # default 0.1 s window; measured 0.11 (at the last sample)
    # float32 values: float32 out, equal to the float64 computation to float32 precision
    out32 = derivatives(torch.tensor(y, dtype=torch.float32), torch.tensor(t))
    for a, b in zip(out32, ros):
        assert a.dtype == torch.float32
        np.testing.assert_allclose(a.double().numpy(), b.numpy(), rtol=1e-5, atol=1e-5 * float(b.abs().max()))
    # float32 ROS stamps have collapsed onto 128 s steps: refused, and the message says why
    with pytest.raises(ValueError, match="strictly increasing.*float32"):
        derivatives(torch.tensor(y), torch.tensor(t, dtype=torch.float32))


def test_shapes_options_and_no_grad(rng):
    t = jittered_times(rng, 100, 0.01)
    y1 = torch.tensor(np.sin(t), requires_grad=True)
    out = derivatives(y1, t, order=2)
    assert len(out) == 3 and all(o.shape == (100,) and not o.requires_grad for o in out)
    assert len(derivatives(y1, t, order=1, return_smoothed=False)) == 1
    (xs,) = derivatives(y1, t, order=0)
    assert xs.shape == (100,)
    y3 = torch.tensor(np.stack([np.sin(t), np.cos(t), t], 1))
    xs, vd, vdd, vddd = derivatives(y3, t, order=3, polyorder=4)
    assert vddd.shape == (100, 3) and vddd.dtype == torch.float64
    # a channel of a (T, C) input gives the (T,) result of that channel alone
    np.testing.assert_allclose(derivatives(y3, t)[1][:, 1].numpy(), derivatives(y3[:, 1], t)[1].numpy(), rtol=0, atol=1e-12)
    # lists and arrays are accepted for times; integer values are converted
    assert derivatives(torch.arange(20), list(0.01 * np.arange(20)), order=1)[1].dtype == torch.get_default_dtype()


def test_savgol_long_recording_is_chunked_consistently(rng):
    # T = 10_000 at ~1 kHz (about 100 samples a window), 7 channels: processed in chunks over T; the
    # result must not depend on the chunking, i.e. agree with the analytic derivatives everywhere
    t = jittered_times(rng, 10_000, 0.001, jitter=0.3)
    k = 0.5 * np.arange(1, 8)
    y = torch.tensor(np.sin(t[:, None] * k))
    out = derivatives(y, t)
    assert out[2].shape == (10_000, 7)
    # the smoothing bias of a 0.1 s cubic window grows like k^5: ~5e-4 at k = 3.5 rad/s
    np.testing.assert_allclose(out[1].numpy(), k * np.cos(t[:, None] * k), rtol=0, atol=1e-3)
    # each channel as if alone (the chunks and channels do not interact)
    np.testing.assert_allclose(out[1][:, 6].numpy(), derivatives(y[:, 6], t)[1].numpy(), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# derivatives: spline
# ----------------------------------------------------------------------------------------------

def test_spline_against_analytic(rng):
    # 100 Hz jittered, 1 mm noise, one channel (GCV costs ~2 ms a sample); |xd| <= ~5, |xdd| <= ~10
    t = jittered_times(rng, 300, 0.01)
    x, xd, xdd = (a[:, 0] for a in analytic(t))
    y = x + 1e-3 * rng.standard_normal(x.shape)
    xs, vd, vdd = np_(*derivatives(torch.tensor(y), t, method="spline"))
    inner = slice(20, -20)
    assert np.abs(xs - x).max() < 3e-3                                     # measured 1.4e-3
    assert np.abs(vd - xd)[inner].max() < 0.04 and np.abs(vd - xd).max() < 0.06   # measured 0.020, 0.030
    assert np.abs(vdd - xdd)[inner].max() < 1.3                            # measured 0.64
    assert np.abs(np.gradient(y, t) - xd).max() > 10 * np.abs(vd - xd).max()
    # noise-free data with a tiny lam: the spline interpolates, derivatives close to exact
    xs, vd, vdd = np_(*derivatives(torch.tensor(x), t, method="spline", lam=1e-9))
    assert np.abs(xs - x).max() < 1e-6 and np.abs(vd - xd)[inner].max() < 1e-5
    assert np.abs(vdd - xdd)[inner].max() < 5e-3
    # (T, C): one spline per channel, so equal to the channels done one by one
    y2 = torch.tensor(np.stack([y, -y], 1))
    out = derivatives(y2, t, method="spline", lam=1e-6, order=1)
    np.testing.assert_allclose(out[1][:, 1].numpy(), -derivatives(y2[:, 0], t, method="spline", lam=1e-6, order=1)[1].numpy(),
                               rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# derivatives: bad input
# ----------------------------------------------------------------------------------------------

def test_derivatives_errors():
    t = 0.01 * np.arange(50)
    x = torch.tensor(np.sin(t))
    with pytest.raises(ValueError, match="strictly increasing; given times\\[10\\]"):
        tt = t.copy()
        tt[11] = tt[10]
        derivatives(x, tt)
    with pytest.raises(ValueError, match="strictly increasing"):
        derivatives(x, t[::-1].copy())
    with pytest.raises(ValueError, match="times contains 1 NaN"):
        tt = t.copy()
        tt[3] = np.nan
        derivatives(x, tt)
    with pytest.raises(ValueError, match="x contains 1 NaN or inf"):
        xx = x.clone()
        xx[5] = math.inf
        derivatives(xx, t)
    with pytest.raises(ValueError, match="T = 50 .*given a torch.float64 tensor of shape \\(49,\\)"):
        derivatives(x, torch.tensor(t[:49]))
    with pytest.raises(ValueError, match="times must be \\(T,\\)"):
        derivatives(x, torch.tensor(t)[None])
    with pytest.raises(ValueError, match="x must be \\(T,\\) or \\(T, C\\)"):
        derivatives(x.reshape(5, 5, 2), t)
    with pytest.raises(ValueError, match="T >= polyorder \\+ 2 = 5 .*given T = 4"):
        derivatives(x[:4], t[:4])
    with pytest.raises(ValueError, match="T >= 5 samples for method='spline'; given T = 4"):
        derivatives(x[:4], t[:4], method="spline")
    with pytest.raises(ValueError, match="window must be at most the recording's span, 0.49 s"):
        derivatives(x, t, window=1.0)
    with pytest.raises(ValueError, match="window must be > 0"):
        derivatives(x, t, window=0.0)
    with pytest.raises(ValueError, match="order must be <= polyorder.*order=3, polyorder=2"):
        derivatives(x, t, order=3, polyorder=2)
    with pytest.raises(ValueError, match="order must be <= 2 for method='spline'"):
        derivatives(x, t, order=3, method="spline")
    with pytest.raises(ValueError, match="method must be one of \\('savgol', 'spline'\\); given 'gradient'"):
        derivatives(x, t, method="gradient")
    with pytest.raises(ValueError, match="window and polyorder apply to method='savgol' only"):
        derivatives(x, t, method="spline", window=0.1)
    with pytest.raises(ValueError, match="lam applies to method='spline' only"):
        derivatives(x, t, lam=1.0)
    with pytest.raises(ValueError, match="order = 0 with return_smoothed=False"):
        derivatives(x, t, order=0, return_smoothed=False)
    with pytest.raises(ValueError, match="order must be an int >= 0"):
        derivatives(x, t, order=-1)
    with pytest.raises(TypeError, match="order must be an int"):
        derivatives(x, t, order=1.5)


# ----------------------------------------------------------------------------------------------
# resample, uniform_times
# ----------------------------------------------------------------------------------------------

def test_resample_linear_exact_and_against_interp(rng):
    t = jittered_times(rng, 100, 0.01, t0=ROS_T0)
    new = np.sort(rng.uniform(t[0], t[-1], 300))
    new = np.concatenate(([t[0]], new, [t[-1]]))
    lin = np.stack([2.0 * (t - t[0]) - 1.0, -0.5 * (t - t[0])], 1)       # linear in time
    out = resample(torch.tensor(lin), torch.tensor(t), torch.tensor(new))
    exact = np.stack([2.0 * (new - t[0]) - 1.0, -0.5 * (new - t[0])], 1)
    np.testing.assert_allclose(out.numpy(), exact, rtol=0, atol=1e-12)
    y = rng.standard_normal((100, 3))
    out = resample(torch.tensor(y), t, new).numpy()
    for c in range(3):
        np.testing.assert_allclose(out[:, c], np.interp(new - t[0], t - t[0], y[:, c]), rtol=0, atol=1e-12)
    # at the original stamps, the original values; (T,) in gives (T_new,) out, dtype kept
    one = resample(torch.tensor(y[:, 0], dtype=torch.float32), t, t)
    assert one.shape == (100,) and one.dtype == torch.float32
    np.testing.assert_array_equal(one.numpy(), y[:, 0].astype(np.float32))


def test_resample_cubic_and_extrapolate(rng):
    t = jittered_times(rng, 60, 0.05)
    c = np.array([0.2, -1.0, 0.5, 0.3])
    x = np.polynomial.polynomial.polyval(t, c)
    new = np.linspace(t[0], t[-1], 500)
    out = resample(torch.tensor(x), t, new, method="cubic")      # not-a-knot reproduces a cubic
    np.testing.assert_allclose(out.numpy(), np.polynomial.polynomial.polyval(new, c), atol=1e-9)
    with pytest.raises(ValueError, match="new_times must lie in \\[times\\[0\\], times\\[-1\\]\\].*2 outside"):
        resample(torch.tensor(x), t, [t[0] - 0.1, t[1], t[-1] + 1e-9])
    held = resample(torch.tensor(x), t, [t[0] - 0.1, t[-1] + 5.0], extrapolate=True)
    np.testing.assert_allclose(held.numpy(), [x[0], x[-1]], atol=1e-12)
    held = resample(torch.tensor(x), t, [t[0] - 0.1, t[-1] + 5.0], method="cubic", extrapolate=True)
    np.testing.assert_allclose(held.numpy(), [x[0], x[-1]], atol=1e-12)
    with pytest.raises(ValueError, match="method must be one of \\('linear', 'cubic'\\); given 'nearest'"):
        resample(torch.tensor(x), t, new, method="nearest")
    with pytest.raises(ValueError, match="T >= 2 samples to interpolate; given T = 1"):
        resample(torch.tensor(x[:1]), t[:1], t[:1])
    with pytest.raises(ValueError, match="new_times must be \\(T_new,\\)"):
        resample(torch.tensor(x), t, np.ones((2, 2)))


def test_uniform_times(rng):
    t = jittered_times(rng, 200, 0.01, t0=ROS_T0)
    g = uniform_times(torch.tensor(t), rate=50.0)
    assert g.dtype == torch.float64 and g[0] == t[0] and g[-1] <= t[-1]
    assert t[-1] - g[-1] < 0.02
    np.testing.assert_allclose(np.diff(g.numpy()), 0.02, atol=5e-7)     # float64 resolves 1.7e9 s to 2.4e-7 s
    # a span of whole steps ends exactly on the last stamp; never past it (so resample accepts it)
    t2 = 0.1 * np.arange(31)
    g2 = uniform_times(t2, dt=0.1).numpy()
    assert g2.shape == (31,) and g2[-1] == t2[-1]
    assert resample(torch.tensor(t2), t2, g2).shape == (31,)
    g3 = uniform_times(t, n=7).numpy()
    assert g3.shape == (7,) and g3[0] == t[0] and g3[-1] == t[-1]
    with pytest.raises(ValueError, match="exactly one of rate, dt, n must be given; given \\['rate', 'n'\\]"):
        uniform_times(t, rate=10.0, n=5)
    with pytest.raises(ValueError, match="exactly one of rate, dt, n must be given; given none"):
        uniform_times(t)
    with pytest.raises(ValueError, match="rate must be > 0"):
        uniform_times(t, rate=-1.0)
    with pytest.raises(ValueError, match="n must be an int >= 2"):
        uniform_times(t, n=1)


# ----------------------------------------------------------------------------------------------
# segment, split
# ----------------------------------------------------------------------------------------------

def min_jerk(tau):
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def recording(rng, blip=False):
    """rest 1 s - move A (1 s, 0.3 m) - rest 1 s - move B (0.8 s, 0.25 m) - rest 1 s, at ~100 Hz,
    0.2 mm noise, 2 channels; plus the analytic speed.  ``blip``: a 5 mm, 60 ms twitch at 4.3 s."""
    t = jittered_times(rng, 480, 0.01, jitter=0.2)
    moves = [(1.0, 1.0, np.array([0.18, 0.24])), (3.0, 0.8, np.array([-0.2, 0.15]))]
    if blip:
        moves.append((4.3, 0.06, np.array([0.005, 0.0])))
    x = np.zeros((len(t), 2))
    speed = np.zeros(len(t))
    for start, dur, d in moves:
        tau = np.clip((t - start) / dur, 0.0, 1.0)
        x += min_jerk(tau)[:, None] * d
        speed += 30 * tau**2 * (1 - tau) ** 2 / dur * np.linalg.norm(d)
    return t, x + 2e-4 * rng.standard_normal(x.shape), speed


def test_segment_finds_movements(rng):
    t, x, true_speed = recording(rng)
    thr = 0.05
    res = segment(torch.tensor(x), torch.tensor(t), threshold=thr)
    assert isinstance(res, Segmentation) and res.dropped == [] and res.speed.shape == (480,)
    assert len(res.segments) == 2
    # the analytic boundaries at the same level (low = thr / 2): first and one past the last
    # sample with true speed > low, per movement
    above = np.flatnonzero(true_speed > thr / 2)
    first_b = above[np.searchsorted(t[above], 3.0)]
    expected = [(above[0], above[np.searchsorted(t[above], 3.0) - 1] + 1), (first_b, above[-1] + 1)]
    for (a, b), (ea, eb) in zip(res.segments, expected):
        assert abs(a - ea) <= 3 and abs(b - eb) <= 3
    # and near the true onsets / ends (the low level is reached ~5 % into a minimum-jerk move)
    (a1, b1), (a2, b2) = res.segments
    assert abs(t[a1] - 1.0) < 0.1 and abs(t[b1 - 1] - 2.0) < 0.1
    assert abs(t[a2] - 3.0) < 0.1 and abs(t[b2 - 1] - 3.8) < 0.1
    # given the velocity or the speed instead of x: the same machinery on them
    (v,) = derivatives(torch.tensor(x), t, order=1, polyorder=2, return_smoothed=False)
    res_v = segment(None, t, threshold=thr, velocity=v)
    assert res_v.segments == res.segments
    res_s = segment(x, t, threshold=thr, speed=res.speed)
    assert res_s.segments == res.segments
    # split: the pieces, with their times
    pieces = split(torch.tensor(x), torch.tensor(t), res)
    assert len(pieces) == 2
    for (ti, xi), (a, b) in zip(pieces, res.segments):
        np.testing.assert_array_equal(ti.numpy(), t[a:b])
        np.testing.assert_array_equal(xi.numpy(), x[a:b])


def test_segment_min_duration_drops_and_reports_a_blip(rng):
    t, x, _ = recording(rng, blip=True)
    everything = segment(torch.tensor(x), t, threshold=0.05)
    assert len(everything.segments) == 3 and everything.dropped == []
    res = segment(torch.tensor(x), t, threshold=0.05, min_duration=0.3)
    assert len(res.segments) == 2 and len(res.dropped) == 1
    a, b = res.dropped[0]
    assert 4.2 < t[a] < t[b - 1] < 4.5
    assert res.segments == everything.segments[:2]


def test_segment_hysteresis_prevents_chattering(rng):
    # speed chattering around the threshold for 1 s (20 Hz ripple + noise) but above low
    t = 0.01 * np.arange(300)
    thr = 1.0
    s = np.zeros(300)
    move = (t >= 1.0) & (t < 2.0)
    s[move] = thr * (1 + 0.3 * np.sin(2 * np.pi * 20 * t[move]) + 0.05 * rng.standard_normal(move.sum()))
    res = segment(None, t, threshold=thr, speed=torch.tensor(s))
    assert res.segments == [(100, 200)]
    no_hysteresis = segment(None, t, threshold=thr, low=thr, speed=torch.tensor(s))
    assert len(no_hysteresis.segments) > 10
    # a bump above low that never reaches threshold is not a movement
    s2 = s.copy()
    s2[250:260] = 0.8 * thr
    assert segment(None, t, threshold=thr, speed=s2).segments == [(100, 200)]


def test_segment_min_gap_merges_and_edges():
    t = 0.01 * np.arange(400)
    s = np.zeros(400)
    s[100:150] = 1.0
    s[165:220] = 1.0       # last moving sample 149, next first 165: a gap of 0.16 s
    s[:10] = 1.0           # under way at the first sample
    s[390:] = 1.0          # still under way at the last
    res = segment(None, t, threshold=0.5, speed=s)
    assert res.segments == [(0, 10), (100, 150), (165, 220), (390, 400)]
    assert segment(None, t, threshold=0.5, speed=s, min_gap=0.2).segments == [(0, 10), (100, 220), (390, 400)]
    assert segment(None, t, threshold=0.5, speed=s, min_gap=0.16).segments == res.segments  # gap not < min_gap
    # merge first, then drop: the merged movement lasts 1.19 s
    res = segment(None, t, threshold=0.5, speed=s, min_gap=0.2, min_duration=1.0)
    assert res.segments == [(100, 220)] and res.dropped == [(0, 10), (390, 400)]


def test_segment_and_split_errors():
    t = 0.01 * np.arange(100)
    s = np.ones(100)
    with pytest.raises(ValueError, match="low must be <= threshold = 1"):
        segment(None, t, threshold=1.0, low=2.0, speed=s)
    with pytest.raises(ValueError, match="threshold must be > 0"):
        segment(None, t, threshold=0.0, speed=s)
    with pytest.raises(ValueError, match="min_duration must be >= 0"):
        segment(None, t, threshold=1.0, speed=s, min_duration=-1.0)
    with pytest.raises(ValueError, match="at most one of speed and velocity; given both"):
        segment(None, t, threshold=1.0, speed=s, velocity=s)
    with pytest.raises(ValueError, match="needs x, velocity or speed"):
        segment(None, t, threshold=1.0)
    with pytest.raises(ValueError, match="speed must be >= 0"):
        segment(None, t, threshold=1.0, speed=-s)
    with pytest.raises(ValueError, match="speed must be \\(T,\\)"):
        segment(None, t, threshold=1.0, speed=s[:, None])
    with pytest.raises(ValueError, match="T = 100 \\(the first dimension of speed\\)"):
        segment(None, t[:50], threshold=1.0, speed=s)
    with pytest.raises(ValueError, match="x must have T = 100 samples \\(as speed\\)"):
        segment(np.zeros((50, 2)), t, threshold=1.0, speed=s)
    x = torch.zeros(100, 2)
    with pytest.raises(ValueError, match="segments\\[1\\] must satisfy 0 <= start < end <= T = 100; given \\(50, 101\\)"):
        split(x, t, [(0, 10), (50, 101)])
    with pytest.raises(ValueError, match="segments\\[0\\] must satisfy.*given \\(5, 5\\)"):
        split(x, t, [(5, 5)])
    with pytest.raises(ValueError, match="segments\\[0\\] must be a \\(start, end\\) pair"):
        split(x, t, [3])


# ----------------------------------------------------------------------------------------------
# tare
# ----------------------------------------------------------------------------------------------

def test_tare_recovers_a_known_offset(rng):
    T, sigma = 1000, 0.2
    t = jittered_times(rng, T, 0.001, t0=ROS_T0)                  # 1 kHz F/T
    offset = np.array([1.5, -0.7, 3.0, 0.05, -0.02, 0.1])
    load = np.where((t - t[0] > 0.3)[:, None], np.array([5.0, 0.0, -10.0, 0.3, 0.0, 0.0]), 0.0)
    f = offset + load + sigma * rng.standard_normal((T, 6))
    tared, off = tare(torch.tensor(f), torch.tensor(t))           # default: the first 0.1 s (~100 samples)
    n = int(np.sum(t - t[0] <= 0.1))
    assert off.shape == (6,) and np.abs(off.numpy() - offset).max() < 4 * sigma / math.sqrt(n)
    np.testing.assert_allclose(tared.numpy(), f - off.numpy(), atol=1e-12)
    # the whole rest phase (0.3 s) by samples or by an explicit window: closer still
    n_rest = int(np.sum(t - t[0] <= 0.3))
    _, off_s = tare(torch.tensor(f), samples=n_rest)
    _, off_w = tare(torch.tensor(f), torch.tensor(t), window=(t[0], t[0] + 0.3))
    np.testing.assert_allclose(off_s.numpy(), off_w.numpy(), atol=1e-12)
    assert np.abs(off_w.numpy() - offset).max() < 4 * sigma / math.sqrt(n_rest)
    # (T,) float32 in: () float32 offset; no times: the first 10 samples
    tared1, off1 = tare(torch.tensor(f[:, 0], dtype=torch.float32))
    assert off1.shape == () and off1.dtype == torch.float32 and tared1.shape == (T,)
    assert abs(float(off1) - f[:10, 0].mean()) < 1e-6
    # a recording shorter than the default 0.1 s is tared on all of it
    _, off_short = tare(torch.tensor(f[:30]), t[:30])
    np.testing.assert_allclose(off_short.numpy(), f[:30].mean(0), atol=1e-12)


def test_tare_errors():
    t = 0.01 * np.arange(50)
    f = torch.zeros(50, 6)
    with pytest.raises(ValueError, match="window \\(10.0, 11.0\\) holds no sample.*expected at least 1"):
        tare(f, t, window=(10.0, 11.0))
    with pytest.raises(ValueError, match="t_start < t_end"):
        tare(f, t, window=(0.3, 0.1))
    with pytest.raises(ValueError, match="at most one of duration, samples, window; given \\['duration', 'samples'\\]"):
        tare(f, t, duration=0.1, samples=5)
    with pytest.raises(ValueError, match="samples must be <= T = 50"):
        tare(f, samples=51)
    with pytest.raises(ValueError, match="samples must be an int >= 1"):
        tare(f, samples=0)
    with pytest.raises(ValueError, match="duration must be at most the recording's span"):
        tare(f, t, duration=1.0)
    with pytest.raises(ValueError, match="duration is in seconds and needs times"):
        tare(f, duration=0.1)
    with pytest.raises(ValueError, match="T = 50 \\(the first dimension of forces\\)"):
        tare(f, t[:40])
    with pytest.raises(ValueError, match="forces contains 1 NaN"):
        g = f.clone()
        g[0, 0] = math.nan
        tare(g, t)
