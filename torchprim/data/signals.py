"""Signal preprocessing for recorded demonstrations: filtered derivatives, resampling by time,
segmentation of long recordings into movements, and F/T offset removal.

Lab recordings come with timestamps and uneven sampling, noisy positions whose velocities and
accelerations must be estimated, long takes holding several movements, and force/torque channels
with an offset.  The functions here take and return torch tensors; they compute in NumPy / SciPy
in float64 and are **preprocessing steps, not differentiable** (no gradient flows through them;
inputs are detached).  Values come back in the dtype and on the device of the input values.

Time conventions (all functions):

* ``times`` is ``(T,)``, strictly increasing, in seconds, possibly unevenly spaced.  It is used in
  float64, and all arithmetic is done on offsets ``times - times[0]`` (exact in float64, since the
  two are within a factor of 2 of each other).  ROS stamps are ~1.7e9 s: float64 resolves them to
  ~2.4e-7 s, float32 only to 128 s, so pass times as float64 (float32 times are accepted and
  widened, but whatever they lost is lost; duplicates they create are refused).
* Values ``x`` are ``(T,)`` (one channel) or ``(T, C)``; results keep that layout.
"""

from __future__ import annotations

import math
from typing import List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .._checks import as_real, check_finite, check_flag, describe, positive_int, real_number, validating

__all__ = [
    "derivatives",
    "resample",
    "uniform_times",
    "Segmentation",
    "segment",
    "split",
    "tare",
]

# default smoothing window of `derivatives` (seconds), see its docstring for why 0.1 s
_DEFAULT_WINDOW_S = 0.1
# default rest window of `tare`: the first 0.1 s when times are given, else the first 10 samples
_DEFAULT_TARE_S = 0.1
_DEFAULT_TARE_SAMPLES = 10
_METHODS = ("savgol", "spline")
_RESAMPLE_METHODS = ("linear", "cubic")


# ----------------------------------------------------------------------------------------------
# argument checks
# ----------------------------------------------------------------------------------------------

def _values(x, name: str) -> Tuple[Tensor, np.ndarray, bool]:
    """``x`` as a finite real tensor ``(T,)`` or ``(T, C)``; returns the tensor, a float64
    ``(T, C)`` NumPy copy, and whether it was 1-D (so results are squeezed back)."""
    t = as_real(x, name)
    if t.dim() not in (1, 2) or t.shape[0] < 1 or (t.dim() == 2 and t.shape[1] < 1):
        raise ValueError(f"{name} must be (T,) or (T, C) with T, C >= 1; given {describe(t)}")
    check_finite(t, name)
    arr = t.detach().cpu().numpy().astype(np.float64)
    squeeze = t.dim() == 1
    return t, (arr[:, None] if squeeze else arr), squeeze


def _times(times, name: str = "times", *, length: Optional[int] = None, of: str = "x") -> np.ndarray:
    """``times`` as a float64 NumPy ``(T,)``: finite and strictly increasing (``length``: the
    ``T`` it must have, taken from the values named ``of``)."""
    was_f32 = (torch.is_tensor(times) and times.dtype == torch.float32) or (
        isinstance(times, np.ndarray) and times.dtype == np.float32)
    t = as_real(times, name, dtype=torch.float64)  # lists of Python floats stay float64 (ROS stamps)
    if t.dim() != 1:
        raise ValueError(f"{name} must be (T,); given {describe(t)}")
    if length is not None and t.shape[0] != length:
        raise ValueError(f"{name} must be (T,) with T = {length} (the first dimension of {of}); "
                         f"given {describe(t)}")
    check_finite(t, name)
    tn = t.detach().cpu().numpy()
    bad = np.flatnonzero(~(np.diff(tn) > 0)) if validating() else np.zeros(0, dtype=np.int64)
    if bad.size:
        i = int(bad[0])
        hint = (" (the times were float32, which resolves a ROS stamp of ~1.7e9 s only to 128 s: "
                "pass them as float64)") if was_f32 else ""
        raise ValueError(f"{name} must be strictly increasing; given times[{i}] = {float(tn[i])!r} and "
                         f"times[{i + 1}] = {float(tn[i + 1])!r} ({bad.size} non-increasing step(s) in all){hint}")
    return tn


def _out(arr: np.ndarray, like: Tensor, squeeze: bool) -> Tensor:
    """A float64 NumPy ``(T, C)`` result back to a tensor of ``like``'s dtype and device."""
    out = torch.from_numpy(np.ascontiguousarray(arr[:, 0] if squeeze else arr))
    return out.to(dtype=like.dtype, device=like.device)


def _times_out(t: np.ndarray, like) -> Tensor:
    device = like.device if torch.is_tensor(like) else torch.device("cpu")
    return torch.from_numpy(np.ascontiguousarray(t, dtype=np.float64)).to(device)


# ----------------------------------------------------------------------------------------------
# derivatives
# ----------------------------------------------------------------------------------------------

def _legendre(u: np.ndarray, degree: int) -> np.ndarray:
    """Legendre polynomials ``P_0 .. P_degree`` at ``u``: ``u.shape + (degree + 1,)`` (Bonnet's
    recurrence).  On ``[-1, 1]`` they are nearly orthogonal, so the normal equations of a local
    fit stay well conditioned (cond ~ 10 for a cubic), unlike monomials."""
    out = np.empty(u.shape + (degree + 1,))
    out[..., 0] = 1.0
    if degree >= 1:
        out[..., 1] = u
    for q in range(1, degree):
        out[..., q + 1] = ((2 * q + 1) * u * out[..., q] - q * out[..., q - 1]) / (q + 1)
    return out


def _legendre_derivative_rows(u0: np.ndarray, degree: int, order: int) -> np.ndarray:
    """``D (n, order + 1, degree + 1)``: ``D[i, k, q] = d^k P_q / du^k (u0[i])``."""
    basis = _legendre(u0, degree)                                           # (n, P)
    P = degree + 1
    D = np.empty(u0.shape + (order + 1, P))
    for k in range(order + 1):
        # column q: Legendre coefficients of the k-th derivative of P_q, padded to P
        Dk = np.zeros((P, P))
        for q in range(P):
            e = np.zeros(P)
            e[q] = 1.0
            d = np.polynomial.legendre.legder(e, k) if k else e
            Dk[: d.shape[0], q] = d
        D[:, k, :] = basis @ Dk
    return D


def _savgol(tr: np.ndarray, y: np.ndarray, window: float, polyorder: int, order: int) -> np.ndarray:
    """Local polynomial least squares (Savitzky-Golay on real time offsets): ``(order + 1, T, C)``.

    For each sample ``i`` the window is ``[t_i - w/2, t_i + w/2]``, shifted (not shrunk) to
    ``[t_0, t_0 + w]`` / ``[t_end - w, t_end]`` at the ends, and widened to hold at least
    ``polyorder + 2`` samples; the fit's value and derivatives are read off at ``t_i``.
    """
    T, C = y.shape
    span = float(tr[-1])
    # rounding slack on the window bounds: on a uniform grid t_i = i dt, a window of (n - 1) dt
    # must hold exactly n samples, whatever the last bit of i dt
    tol = 1e-9 * max(window, span)
    a = np.clip(tr - 0.5 * window, 0.0, span - window)         # (T,) window starts, shifted at the ends
    lo = np.searchsorted(tr, a - tol, side="left")              # (T,)
    hi = np.searchsorted(tr, a + window + tol, side="right")    # (T,) exclusive
    # at least polyorder + 2 samples per fit (a gap in the recording, a small window): union with
    # the (polyorder + 2)-sample index window around i, shifted at the ends
    k_min = polyorder + 2
    i = np.arange(T)
    lo_k = np.clip(i - (k_min - 1) // 2, 0, T - k_min)
    lo = np.minimum(lo, lo_k)
    hi = np.maximum(hi, lo_k + k_min)
    count = hi - lo                                             # (T,)
    M = int(count.max())
    P = polyorder + 1

    out = np.empty((T, order + 1, C))
    # chunks over T bound the memory of the (rows, M, P) blocks and keep them in cache
    chunk = max(1, (1 << 18) // (M * max(P, C)))
    ar = np.arange(M)
    for s in range(0, T, chunk):
        sl = slice(s, min(T, s + chunk))
        l, c = lo[sl], count[sl]
        valid = ar[None, :] < c[:, None]                                   # (n, M)
        ix = np.minimum(l[:, None] + ar[None, :], T - 1)                   # (n, M) padded with T - 1
        # centre and scale each window to u in [-1, 1]: conditioning independent of the time unit
        # and of where the window sits
        t_first, t_last = tr[l], tr[l + c - 1]                             # (n,)
        mid, half = 0.5 * (t_first + t_last), 0.5 * (t_last - t_first)    # (n,)
        u = (tr[ix] - mid[:, None]) / half[:, None]                        # (n, M)
        V = _legendre(u, polyorder) * valid[..., None]                     # (n, M, P) padding rows zero
        Vt = V.transpose(0, 2, 1)                                          # (n, P, M)
        coef = np.linalg.solve(Vt @ V, Vt @ y[ix])                         # (n, P, C) normal equations
        # d^k/dt^k = d^k/du^k / half^k, at u0 = (t_i - mid) / half
        D = _legendre_derivative_rows((tr[sl] - mid) / half, polyorder, order)   # (n, K + 1, P)
        D /= half[:, None, None] ** np.arange(order + 1)[None, :, None]
        out[sl] = D @ coef                                                 # (n, K + 1, C)
    return out.transpose(1, 0, 2)                                          # (K + 1, T, C)


def _default_window(tr: np.ndarray, polyorder: int) -> float:
    dt_med = float(np.median(np.diff(tr)))
    return min(max(_DEFAULT_WINDOW_S, 2 * polyorder * dt_med), float(tr[-1]))


def derivatives(x, times, *, order: int = 2, window=None, polyorder: Optional[int] = None,
                method: str = "savgol", lam=None, return_smoothed: bool = True) -> Tuple[Tensor, ...]:
    """Smoothed values and time derivatives of a noisy, possibly unevenly sampled signal.

    ``method="savgol"``: Savitzky-Golay filtering generalised to uneven sampling.  At each sample
    ``t_i`` a polynomial of degree ``polyorder`` is fitted by least squares to the samples within
    a window of ``window`` seconds on their *real* time offsets, and the value and derivatives at
    ``t_i`` are read off it.  The window is centred on ``t_i``; near the ends it is shifted (kept
    at full size, one-sided) to ``[t_0, t_0 + window]`` / ``[t_end - window, t_end]``, so the end
    estimates come from a real fit of the data rather than from padding (on uniform sampling this
    is ``scipy.signal.savgol_filter(..., mode="interp")`` exactly).  Each fit uses at least
    ``polyorder + 2`` samples: where the window holds fewer (a gap in the recording, a window
    narrower than the sampling), it is widened to the ``polyorder + 2`` nearest samples.

    Default window: ``max(0.1 s, 2 * polyorder * median(dt))`` (at least ``2 * polyorder + 1``
    samples at the median rate), clipped to the recording's span.  A Savitzky-Golay smoother of
    degree 2 or 3 over 0.1 s has its -3 dB point at ~10 Hz (measured: 9.9 Hz at 100 Hz sampling,
    10.6 Hz at 1 kHz), the bandwidth of voluntary arm movement, so it keeps the movement and
    removes sensor noise above it.  Pass a wider window for noisier data or slower movements (the
    acceleration is the most noise-sensitive), a narrower one for fast movements.

    ``method="spline"``: a cubic smoothing spline (``scipy.interpolate.make_smoothing_spline``,
    one per channel), its smoothing ``lam`` chosen by generalised cross-validation when ``None``;
    derivatives are those of the spline.  It is a *natural* spline: its second derivative is zero
    at both ends, so ``xdd`` is biased there (use ``savgol`` when end accelerations matter).  GCV
    costs ~1-3 ms per sample and channel (Python loops inside SciPy: ~15 s for 10_000 samples):
    for long recordings pick ``lam`` once and pass it (then it is a banded solve, milliseconds).

    Args:
        x: ``(T,)`` or ``(T, C)`` values (float32 or float64).
        times: ``(T,)`` strictly increasing time stamps in seconds (used in float64).
        order: highest derivative returned (0: smoothing only, 1: velocity, 2: acceleration, ...);
            at most ``polyorder`` for ``savgol``, at most 2 for ``spline``.
        window: ``savgol`` window width in seconds (> 0, at most the recording's span); default above.
        polyorder: ``savgol`` polynomial degree, ``>= order`` (default 3, or ``order`` if larger).
        method: ``"savgol"`` or ``"spline"``.
        lam: ``spline`` smoothing parameter (``>= 0``; ``None``: GCV).
        return_smoothed: include the smoothed values first.

    Returns:
        A tuple ``(x_smooth, xd, xdd, ...)`` up to derivative ``order`` (without ``x_smooth`` when
        ``return_smoothed=False``), each shaped as ``x``: ``(T,)`` or ``(T, C)``, in ``x``'s dtype
        and on its device.

    Raises:
        ValueError: times not ``(T,)``, not strictly increasing or non-finite; NaN / inf in ``x``;
            ``T`` too short (``savgol``: ``< polyorder + 2``; ``spline``: ``< 5``); a window
            wider than the recording; ``order > polyorder``; an unknown method; options of the
            other method given.
    """
    if not isinstance(method, str) or method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}; given {method!r}")
    order = positive_int(order, "order", minimum=0)
    return_smoothed = check_flag(return_smoothed, "return_smoothed")
    if order == 0 and not return_smoothed:
        raise ValueError("order = 0 with return_smoothed=False would return nothing; expected order >= 1 "
                         "or return_smoothed=True")
    xt, y, squeeze = _values(x, "x")
    T = y.shape[0]
    t = _times(times, length=T)
    tr = t - t[0]  # offsets: exact in float64, and well scaled whatever the clock's epoch

    if method == "savgol":
        if lam is not None:
            raise ValueError(f"lam applies to method='spline' only; given lam={lam!r} with method='savgol'")
        polyorder = max(3, order) if polyorder is None else positive_int(polyorder, "polyorder", minimum=0)
        if order > polyorder:
            raise ValueError(f"order must be <= polyorder (a degree-{polyorder} polynomial has no derivative "
                             f"{order}); given order={order}, polyorder={polyorder}")
        if T < polyorder + 2:
            raise ValueError(f"x must have T >= polyorder + 2 = {polyorder + 2} samples for a least-squares "
                             f"fit of degree {polyorder}; given T = {T}")
        if window is None:
            w = _default_window(tr, polyorder)
        else:
            w = real_number(window, "window", positive=True)
            if w > tr[-1] * (1 + 1e-9):
                raise ValueError(f"window must be at most the recording's span, {tr[-1]:.6g} s "
                                 f"(T = {T} samples); given {w:.6g} s")
            w = min(w, float(tr[-1]))
        out = _savgol(tr, y, w, polyorder, order)               # (K + 1, T, C)
        results = [out[k] for k in range(order + 1)]
    else:
        if window is not None or polyorder is not None:
            raise ValueError(f"window and polyorder apply to method='savgol' only; given window={window!r}, "
                             f"polyorder={polyorder!r} with method='spline'")
        if order > 2:
            raise ValueError(f"order must be <= 2 for method='spline' (the third derivative of a cubic spline "
                             f"is piecewise constant); given {order}")
        if T < 5:
            raise ValueError(f"x must have T >= 5 samples for method='spline'; given T = {T}")
        lam_v = real_number(lam, "lam", nonnegative=True, allow_none=True)
        from scipy.interpolate import make_smoothing_spline  # SciPy only where it is used

        results = [np.empty_like(y) for _ in range(order + 1)]
        # one spline per channel, so GCV picks a smoothing for each channel's own noise level
        for c in range(y.shape[1]):
            spl = make_smoothing_spline(tr, y[:, c], lam=lam_v)
            for k in range(order + 1):
                results[k][:, c] = (spl if k == 0 else spl.derivative(k))(tr)
    if not return_smoothed:
        results = results[1:]
    return tuple(_out(r, xt, squeeze) for r in results)


# ----------------------------------------------------------------------------------------------
# resampling
# ----------------------------------------------------------------------------------------------

def resample(x, times, new_times, *, method: str = "linear", extrapolate: bool = False) -> Tensor:
    """Values at new time stamps, interpolated by time.

    ``method="linear"``: piecewise linear (exact for signals linear in time; equals ``np.interp``
    per channel).  ``method="cubic"``: ``scipy.interpolate.CubicSpline`` (not-a-knot) through the
    samples, which does not smooth: filter noisy data first (:func:`derivatives`).

    Args:
        x: ``(T,)`` or ``(T, C)`` values, ``T >= 2``.
        times: ``(T,)`` strictly increasing time stamps in seconds.
        new_times: ``(T_new,)`` time stamps to evaluate at (any order), same clock as ``times``.
        method: ``"linear"`` or ``"cubic"``.
        extrapolate: if ``True``, new times outside ``[times[0], times[-1]]`` hold the end values;
            if ``False`` (default) they raise (no silent extrapolation).

    Returns:
        ``(T_new,)`` or ``(T_new, C)`` (as ``x``), in ``x``'s dtype and on its device.

    Raises:
        ValueError: bad shapes, non-finite values, times not strictly increasing, ``T < 2``, new
            times outside the recording (unless ``extrapolate``), an unknown method.
    """
    if not isinstance(method, str) or method not in _RESAMPLE_METHODS:
        raise ValueError(f"method must be one of {_RESAMPLE_METHODS}; given {method!r}")
    extrapolate = check_flag(extrapolate, "extrapolate")
    xt, y, squeeze = _values(x, "x")
    T = y.shape[0]
    if T < 2:
        raise ValueError(f"x must have T >= 2 samples to interpolate; given T = {T}")
    t = _times(times, length=T)
    tn = as_real(new_times, "new_times", dtype=torch.float64)
    if tn.dim() != 1:
        raise ValueError(f"new_times must be (T_new,); given {describe(tn)}")
    check_finite(tn, "new_times")
    tn = tn.detach().cpu().numpy()
    t0 = t[0]
    tr, q = t - t0, tn - t0  # offsets from t[0], in float64
    if not extrapolate and tn.size and validating():
        outside = (q < 0) | (q > tr[-1])
        if outside.any():
            raise ValueError(f"new_times must lie in [times[0], times[-1]] = [{float(t[0])!r}, {float(t[-1])!r}] "
                             f"(pass extrapolate=True to hold the end values); given {int(outside.sum())} "
                             f"outside, in [{float(tn.min())!r}, {float(tn.max())!r}]")
    q = np.clip(q, 0.0, tr[-1])  # hold the end values (a no-op unless extrapolate)
    if method == "linear":
        j = np.clip(np.searchsorted(tr, q, side="right") - 1, 0, T - 2)       # (T_new,) left neighbour
        a = ((q - tr[j]) / (tr[j + 1] - tr[j]))[:, None]                        # (T_new, 1) in [0, 1]
        out = y[j] + a * (y[j + 1] - y[j])                                      # (T_new, C)
    else:
        from scipy.interpolate import CubicSpline

        out = CubicSpline(tr, y, axis=0)(q)                                     # (T_new, C)
    return _out(out, xt, squeeze)


def uniform_times(times, *, rate=None, dt=None, n: Optional[int] = None) -> Tensor:
    """An evenly spaced float64 time grid over the span of ``times``.

    Exactly one of: ``rate`` (Hz) or ``dt`` (s): ``times[0] + k dt`` for ``k = 0, 1, ...`` up to
    ``times[-1]`` (the last point is at most ``times[-1]``, so it can be passed to
    :func:`resample`); ``n``: ``n`` points from ``times[0]`` to ``times[-1]`` inclusive.  The grid
    keeps ``times``' clock (absolute stamps): at ~1.7e9 s float64 spaces it evenly to ~2.4e-7 s.

    Args:
        times: ``(T,)`` strictly increasing time stamps in seconds, ``T >= 2``.
        rate: samples per second (> 0).
        dt: spacing in seconds (> 0).
        n: number of points (>= 2).

    Returns:
        ``(T_new,)`` float64 times on ``times``' device.

    Raises:
        ValueError: not exactly one of rate / dt / n, non-positive values, bad ``times``.
    """
    given = [k for k, v in (("rate", rate), ("dt", dt), ("n", n)) if v is not None]
    if len(given) != 1:
        raise ValueError(f"exactly one of rate, dt, n must be given; given {given or 'none'}")
    t = _times(times)
    if t.shape[0] < 2:
        raise ValueError(f"times must have T >= 2 samples to span an interval; given T = {t.shape[0]}")
    span = float(t[-1] - t[0])
    if n is not None:
        n = positive_int(n, "n", minimum=2)
        grid = np.linspace(0.0, span, n)
    else:
        step = 1.0 / real_number(rate, "rate", positive=True) if rate is not None else real_number(dt, "dt", positive=True)
        # the 1e-9 absorbs rounding of span / step when the span is a whole number of steps
        k = int(math.floor(span / step + 1e-9))
        grid = np.minimum(step * np.arange(k + 1), span)  # never past the last stamp
    return _times_out(t[0] + grid, times)


# ----------------------------------------------------------------------------------------------
# segmentation
# ----------------------------------------------------------------------------------------------

class Segmentation(NamedTuple):
    """The result of :func:`segment`.

    Attributes:
        segments: kept movements as ``(start, end)`` sample indices, ``end`` exclusive, in order.
        dropped: candidates dropped as shorter than ``min_duration`` (after merging), same form,
            so the caller can report them.
        speed: ``(T,)`` the speed that was thresholded.
    """

    segments: List[Tuple[int, int]]
    dropped: List[Tuple[int, int]]
    speed: Tensor


def segment(x, times, *, threshold, low=None, min_duration=0.0, min_gap=0.0, speed=None, velocity=None,
            window=None) -> Segmentation:
    """Cut a long recording into movements by thresholding its speed, with hysteresis.

    The speed is the norm over channels of the velocity: the ``speed`` given, else the norm of
    ``velocity``, else of the filtered velocity of ``x`` (:func:`derivatives`, ``savgol`` with
    ``polyorder=2`` and ``window``).  A movement is a maximal run of samples with ``speed > low`` in which the speed
    rises above ``threshold``: it is triggered by ``threshold`` and lasts until the speed falls to
    ``low`` (or below), and its start is taken back to where the speed rose above ``low``, so both
    boundaries sit at the same level (a symmetric speed profile gives a segment symmetric about
    its peak).  Noise crossing ``threshold`` repeatedly within a movement does not split it as
    long as the speed stays above ``low``; bumps that stay below ``threshold`` are not movements.

    Then movements separated by a gap shorter than ``min_gap`` are merged (gap: from the last
    sample of one to the first sample of the next), and movements shorter than ``min_duration``
    (from their first to their last sample) are dropped and reported in ``dropped``.  A movement
    already under way at the first sample, or still at the last, is kept, truncated.

    Args:
        x: ``(T,)`` or ``(T, C)`` positions; may be ``None`` when ``speed`` or ``velocity`` is given.
        times: ``(T,)`` strictly increasing time stamps in seconds.
        threshold: speed that triggers a movement (> 0), in units of ``x`` per second.
        low: speed that ends it, ``0 <= low <= threshold`` (default ``threshold / 2``).
        min_duration: shortest movement kept, in seconds (>= 0).
        min_gap: shortest pause between two movements that keeps them apart, in seconds (>= 0).
        speed: ``(T,)`` precomputed speed (>= 0), used as is.
        velocity: ``(T,)`` or ``(T, C)`` precomputed velocity; its norm over channels is the speed.
        window: the ``savgol`` window for the velocity of ``x`` (default: that of :func:`derivatives`).

    Returns:
        :class:`Segmentation` ``(segments, dropped, speed)``: lists of ``(start, end)`` index pairs
        (``end`` exclusive) and the ``(T,)`` speed.

    Raises:
        ValueError: bad shapes, non-finite values, times not strictly increasing, negative speed,
            ``low`` outside ``[0, threshold]``, both ``speed`` and ``velocity``, or none of them
            and no ``x``.
    """
    threshold = real_number(threshold, "threshold", positive=True)
    low = threshold / 2 if low is None else real_number(low, "low", nonnegative=True)
    if low > threshold:
        raise ValueError(f"low must be <= threshold = {threshold:g} (hysteresis: a movement starts above threshold "
                         f"and ends at low); given low = {low:g}")
    min_duration = real_number(min_duration, "min_duration", nonnegative=True)
    min_gap = real_number(min_gap, "min_gap", nonnegative=True)
    if speed is not None and velocity is not None:
        raise ValueError("give at most one of speed and velocity; given both")
    if speed is not None:
        st = as_real(speed, "speed")
        if st.dim() != 1:
            raise ValueError(f"speed must be (T,); given {describe(st)}")
        check_finite(st, "speed")
        if validating() and bool((st < 0).any()):
            raise ValueError(f"speed must be >= 0 (a norm); given a minimum of {float(st.min()):g}")
        like, s = st, st.detach().cpu().numpy().astype(np.float64)
        of = "speed"
    elif velocity is not None:
        like, v, _ = _values(velocity, "velocity")
        s, of = np.linalg.norm(v, axis=1), "velocity"
    elif x is not None:
        like, _, _ = _values(x, "x")
        # polyorder 2: a speed threshold needs no third-order fidelity, and a quadratic fit's velocity
        # is ~2.5x less noisy than a cubic's in the interior and ~2x at the (one-sided) ends, where
        # noise would otherwise trigger false movements
        (xd,) = derivatives(x, times, order=1, window=window, polyorder=2, return_smoothed=False)
        v = xd.detach().cpu().numpy().astype(np.float64)
        s, of = np.linalg.norm(v.reshape(v.shape[0], -1), axis=1), "x"
    else:
        raise ValueError("segment needs x, velocity or speed; given none of them")
    if x is not None and (speed is not None or velocity is not None):
        xt, _, _ = _values(x, "x")
        if xt.shape[0] != s.shape[0]:
            raise ValueError(f"x must have T = {s.shape[0]} samples (as {of}); given {describe(xt)}")
    T = s.shape[0]
    t = _times(times, length=T, of=of)

    # runs of speed > low: +1 / -1 steps of the padded indicator mark their starts / ends
    above = np.concatenate(([0], (s > low).astype(np.int8), [0]))
    step = np.diff(above)
    starts, ends = np.flatnonzero(step == 1), np.flatnonzero(step == -1)   # ends exclusive
    if starts.size:
        peaks = np.maximum.reduceat(s, starts)  # max over [start_i, start_{i+1}) = max over run i
        keep = peaks > threshold
        starts, ends = starts[keep], ends[keep]
    runs = [(int(a), int(b)) for a, b in zip(starts, ends)]

    merged: List[Tuple[int, int]] = []
    for a, b in runs:
        if merged and t[a] - t[merged[-1][1] - 1] < min_gap:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    segments = [(a, b) for a, b in merged if t[b - 1] - t[a] >= min_duration]
    dropped = [(a, b) for a, b in merged if t[b - 1] - t[a] < min_duration]
    speed_out = torch.from_numpy(s).to(dtype=like.dtype, device=like.device)
    return Segmentation(segments, dropped, speed_out)


def split(x, times, segments: Union[Segmentation, Sequence[Tuple[int, int]]]) -> List[Tuple[Tensor, Tensor]]:
    """The pieces of a recording given by ``(start, end)`` index pairs.

    Args:
        x: ``(T,)`` or ``(T, C)`` values.
        times: ``(T,)`` strictly increasing time stamps in seconds.
        segments: a :class:`Segmentation` (its ``segments``) or ``(start, end)`` pairs with
            ``0 <= start < end <= T`` (``end`` exclusive).

    Returns:
        A list of ``(times_i, x_i)``: ``times_i (T_i,)`` float64 (on ``times``' device) and
        ``x_i (T_i,)`` or ``(T_i, C)`` (as ``x``), copies.

    Raises:
        ValueError: bad shapes or times, or an index pair out of range.
    """
    xt = as_real(x, "x")
    if xt.dim() not in (1, 2):
        raise ValueError(f"x must be (T,) or (T, C); given {describe(xt)}")
    T = xt.shape[0]
    t = _times(times, length=T)
    if isinstance(segments, Segmentation):
        segments = segments.segments
    out = []
    for i, seg in enumerate(segments):
        try:
            a, b = seg
        except (TypeError, ValueError):
            raise ValueError(f"segments[{i}] must be a (start, end) pair; given {describe(seg)}") from None
        a, b = positive_int(a, f"segments[{i}] start", minimum=0), positive_int(b, f"segments[{i}] end", minimum=0)
        if not a < b <= T:
            raise ValueError(f"segments[{i}] must satisfy 0 <= start < end <= T = {T}; given ({a}, {b})")
        out.append((_times_out(t[a:b], times), xt[a:b].clone()))
    return out


# ----------------------------------------------------------------------------------------------
# F/T offset
# ----------------------------------------------------------------------------------------------

def tare(forces, times=None, *, duration=None, samples: Optional[int] = None,
         window: Optional[Tuple[float, float]] = None) -> Tuple[Tensor, Tensor]:
    """Remove the offset of force/torque channels, estimated while the sensor is at rest.

    The offset is the mean over a rest window: the first ``duration`` seconds (samples with
    ``times - times[0] <= duration``), or the first ``samples`` samples, or the samples with
    ``window[0] <= times <= window[1]``.  At most one of them; default: the first 0.1 s when
    ``times`` is given (all of a shorter recording), else the first 10 samples (at most ``T``).

    Args:
        forces: ``(T,)`` or ``(T, C)`` F/T channels (e.g. ``C = 6``).
        times: ``(T,)`` strictly increasing time stamps in seconds (needed for ``duration`` and
            ``window``).
        duration: length of the rest window at the start, seconds (> 0, within the recording).
        samples: number of rest samples at the start (1 <= samples <= T).
        window: ``(t_start, t_end)`` rest window on ``times``' clock, holding >= 1 sample.

    Returns:
        ``(tared, offset)``: ``tared`` as ``forces``, ``offset`` ``()`` or ``(C,)``, in ``forces``'
        dtype and on its device.

    Raises:
        ValueError: bad shapes, non-finite values, more than one window option, a window with no
            samples, or one reaching past the recording.
    """
    given = [k for k, v in (("duration", duration), ("samples", samples), ("window", window)) if v is not None]
    if len(given) > 1:
        raise ValueError(f"give at most one of duration, samples, window; given {given}")
    ft, f, squeeze = _values(forces, "forces")
    T = f.shape[0]
    t = None if times is None else _times(times, length=T, of="forces")
    if not given:
        if t is None:
            samples = min(_DEFAULT_TARE_SAMPLES, T)
        else:
            # clipped so that a recording shorter than the default rest window is tared on all of it
            duration = min(_DEFAULT_TARE_S, float(t[-1] - t[0])) if T > 1 else None
            samples = 1 if T == 1 else None
    if (duration is not None or window is not None) and t is None:
        raise ValueError(f"{given[0]} is in seconds and needs times; given times=None (or pass samples=)")
    if samples is not None:
        n = positive_int(samples, "samples", minimum=1)
        if n > T:
            raise ValueError(f"samples must be <= T = {T} (the length of forces); given {n}")
        sel = slice(0, n)
    elif duration is not None:
        d = real_number(duration, "duration", positive=True)
        tr = t - t[0]
        if d > tr[-1]:
            raise ValueError(f"duration must be at most the recording's span, {tr[-1]:.6g} s; given {d:.6g} s "
                             f"(a rest window longer than the recording is not a rest window)")
        sel = tr <= d
    else:
        try:
            w0, w1 = window
        except (TypeError, ValueError):
            raise ValueError(f"window must be a (t_start, t_end) pair; given {describe(window)}") from None
        w0, w1 = real_number(w0, "window[0]"), real_number(w1, "window[1]")
        if not w0 < w1:
            raise ValueError(f"window must have t_start < t_end; given ({float(w0)!r}, {float(w1)!r})")
        sel = (t >= w0) & (t <= w1)
        if not sel.any():
            raise ValueError(f"window ({w0!r}, {w1!r}) holds no sample of times in [{t[0]!r}, {t[-1]!r}]; "
                             f"expected at least 1")
    offset = f[sel].mean(axis=0)  # (C,) float64 mean, so float32 data of many samples loses nothing
    tared = f - offset
    off = torch.from_numpy(offset[0:1].reshape(()) if squeeze else offset).to(dtype=ft.dtype, device=ft.device)
    return _out(tared, ft, squeeze), off
