"""A set of recorded demonstrations: variable lengths, real timestamps, named channels with units.

:class:`Demonstrations` is what :func:`torchprim.data.load` returns and what every model's ``fit``
takes directly (the timestamps come with it).  It holds, per demonstration ``i``:

* ``times[i]``: ``(T_i,)`` **float64** seconds, strictly increasing.  Float64 always, whatever the
  values' dtype: a ROS stamp is ~1.7e9 s, where float32 resolves only ~128 s.
* ``values[i]``: ``(T_i, C)`` in float32 or float64, finite;
* ``metadata[i]``: a dict (the file it came from, a subject, a label, ...);

and, shared by all, ``channels`` (``C`` unique names, e.g. ``q0..q6``, ``fx..tz``) and ``units``
(name -> unit string).  Everything is checked when the set is built, and a bad demo is named by
its index and, when known, its source file: a changing channel count, non-monotonic or duplicate
timestamps, NaN/inf rows, an empty demo.  Nothing is dropped silently.

The phase of a sample is ``z = (t - t_0) / (t_end - t_0)`` of its own demonstration
(:meth:`Demonstrations.phases`); models fitted on a ``Demonstrations`` use it instead of the sample
index, so uneven sampling and different durations give the right model.
"""

from __future__ import annotations

import fnmatch
import math
from typing import Dict, Iterator, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .._checks import as_real, check_generator, describe, real_number, validating

__all__ = [
    # containers
    "Demonstrations",
    "Demonstration",
    # checks shared with the models' fits
    "check_times",
    "padded_phases",
    "check_timing",
    "unpack",
    "unpack_groups",
    "stack_samples",
    "TIME_COLUMNS",
]

TIME_DTYPE = torch.float64


class Demonstration(NamedTuple):
    """One demonstration: ``times (T,)`` float64 seconds, ``values (T, C)``, ``metadata`` dict."""

    times: Tensor
    values: Tensor
    metadata: dict


def _where(i: int, metadata: Optional[Sequence[dict]]) -> str:
    """``"demo 3 (recordings/d3.csv)"``: how an error names a demonstration."""
    src = None
    if metadata is not None and i < len(metadata):
        src = metadata[i].get("source")
    return f"demo {i}" + (f" ({src})" if src else "")


def _rows(mask: Tensor, limit: int = 8) -> str:
    idx = mask.nonzero().flatten().tolist()
    head = ", ".join(str(k) for k in idx[:limit])
    return f"[{head}{', ...' if len(idx) > limit else ''}] ({len(idx)} in all)"


def check_times(times, lengths: Sequence[int], *, name: str = "times",
                metadata: Optional[Sequence[dict]] = None) -> List[Tensor]:
    """Validate per-demo timestamps against the demos' lengths; returns a list of ``(T_i,)`` float64.

    Args:
        times: a ``(B, T)`` tensor / array or a sequence of ``B`` ``(T_i,)`` tensors / arrays.
        lengths: ``T_i`` of each demo (``B`` ints).

    Raises:
        ValueError: wrong count or length, NaN/inf, non-increasing (decreasing or duplicate) stamps,
            a zero span (the last three only with validation on).  TypeError: non-numeric input.
    """
    b = len(lengths)
    if torch.is_tensor(times) or isinstance(times, np.ndarray):
        t = as_real(times, name, dtype=TIME_DTYPE)
        if t.dim() != 2:
            raise ValueError(f"{name} must be (B, T) or a list of (T_i,); given {tuple(t.shape)}")
        items = list(t)
    elif isinstance(times, (list, tuple)):
        items = [as_real(x, f"{name}[{i}]", dtype=TIME_DTYPE) for i, x in enumerate(times)]
    else:
        raise TypeError(f"{name} must be a (B, T) tensor or a list of (T_i,) tensors; given {describe(times)}")
    if len(items) != b:
        raise ValueError(f"{name}: expected one time vector per demo ({b}); given {len(items)}")
    out = []
    for i, (t, n) in enumerate(zip(items, lengths)):
        where = _where(i, metadata)
        t = t.to(TIME_DTYPE)
        if t.dim() != 1 or t.shape[0] != n:
            raise ValueError(f"{name} of {where}: expected ({n},) to match its {n} samples; given {tuple(t.shape)}")
        if not validating():  # the stamps' values (finite, increasing) are value checks
            out.append(t)
            continue
        bad = ~torch.isfinite(t)
        if bool(bad.any()):
            raise ValueError(f"{name} of {where}: NaN/inf timestamps at samples {_rows(bad)}")
        if n >= 2:
            step = t[1:] - t[:-1]
            if bool((step <= 0).any()):
                k = int((step <= 0).nonzero()[0])
                kind = "duplicate" if float(step[k]) == 0.0 else "non-monotonic (decreasing)"
                raise ValueError(
                    f"{name} of {where}: timestamps must be strictly increasing; {kind} stamps at samples "
                    f"{k} and {k + 1} ({float(t[k])!r} s, {float(t[k + 1])!r} s)"
                )
        out.append(t)
    return out


def check_timing(dt, times, what: str) -> Optional[float]:
    """The one timing rule of a fit that needs a clock: ``times`` or ``dt``, exactly one.

    Returns the checked ``dt`` (a positive float) or ``None`` when ``times`` are given.
    """
    if times is not None and dt is not None:
        raise ValueError("give times (per-sample stamps) or dt (a sample period), not both")
    if times is None and dt is None:
        raise ValueError(f"{what} needs times= (per-sample stamps) or dt= (the sample period)")
    return None if times is not None else real_number(dt, "dt", positive=True)


def padded_phases(times: Optional[Sequence[Tensor]], lengths: Sequence[int], like: Tensor, *,
                  name: str = "times") -> Tuple[Tensor, Tensor]:
    """Phases of padded demos and their durations, for a fit.

    With ``times`` (``B`` vectors, see :func:`check_times`): ``z = (t - t_0) / (t_end - t_0)`` per
    demo, computed in float64 (stamps may be ~1e9 s) and cast to ``like``'s dtype; without: the
    sample-index phase ``k / (T_i - 1)`` (torchprim's behaviour before timestamps) and durations
    ``NaN`` (unknown).

    Returns:
        ``z (B, T_max)`` (padding holds 1, the last phase) and ``durations (B,)``, both in ``like``'s
        dtype and device.
    """
    b, t_max = len(lengths), max(lengths)
    z = torch.ones((b, t_max), dtype=like.dtype, device=like.device)
    if times is None:
        for i, n in enumerate(lengths):
            z[i, :n] = torch.arange(n, dtype=TIME_DTYPE, device=like.device).div(n - 1).to(like.dtype)
        return z, torch.full((b,), float("nan"), dtype=like.dtype, device=like.device)
    ts = check_times(times, lengths, name=name)
    dur = torch.empty(b, dtype=TIME_DTYPE, device=like.device)
    for i, t in enumerate(ts):  # a cast per demo; the maths is batched by the caller
        t = t.to(like.device)
        dur[i] = t[-1] - t[0]
        z[i, : t.shape[0]] = ((t - t[0]) / dur[i]).to(like.dtype)
    return z, dur.to(like.dtype)


def _as_values(values, name: str) -> List[Tensor]:
    if torch.is_tensor(values) or isinstance(values, np.ndarray):
        v = as_real(values, name)
        if v.dim() == 2:  # one demo (T, C)
            return [v]
        if v.dim() != 3:
            raise ValueError(f"{name} must be (B, T, C), (T, C) or a list of (T_i, C); given {tuple(v.shape)}")
        return list(v)
    if isinstance(values, (list, tuple)):
        out = []
        for i, x in enumerate(values):
            v = as_real(x, f"{name}[{i}]")
            out.append(v.unsqueeze(-1) if v.dim() == 1 else v)
        return out
    raise TypeError(f"{name} must be a (B, T, C) tensor or a list of (T_i, C) tensors; given {describe(values)}")


class Demonstrations:
    """Variable-length demonstrations with timestamps, named channels, units and metadata.

    Args:
        values: ``(B, T, C)``, one ``(T, C)``, or a list of ``(T_i, C)`` (``(T_i,)`` is one channel);
            float32 / float64 kept, integers converted to torch's default dtype.
        times: ``(B, T)`` or a list of ``(T_i,)`` seconds (stored float64); or give ``dt``.
        dt: sample period (a number, or one per demo) when there are no timestamps:
            ``t = t0 + k dt``.
        t0: start time(s) with ``dt`` (default 0).
        channels: ``C`` unique names (default ``x0 .. x{C-1}``).
        units: ``{name: unit}`` or ``C`` strings (default ``""``).
        metadata: one dict per demo (copied); ``"source"`` names the file in error messages.

    Raises:
        ValueError: an empty demo or one of < 2 samples, a changing channel count, NaN/inf values
            (the rows are named), bad timestamps (see :func:`check_times`), both or neither of
            ``times`` / ``dt``, duplicate channel names.  The NaN/inf and timestamp checks are value
            checks: they run only with validation on (``torchprim.validate_args``).
    """

    def __init__(self, values, times=None, *, dt=None, t0=0.0, channels: Optional[Sequence[str]] = None,
                 units: Union[None, Mapping[str, str], Sequence[str]] = None,
                 metadata: Optional[Sequence[Mapping]] = None) -> None:
        vals = _as_values(values, "values")
        if len(vals) == 0:
            raise ValueError("Demonstrations needs at least one demo; given none")
        b = len(vals)
        if metadata is None:
            meta = [{} for _ in range(b)]
        else:
            meta = [dict(m) for m in metadata]
            if len(meta) != b:
                raise ValueError(f"metadata: expected one dict per demo ({b}); given {len(meta)}")
        c = vals[0].shape[-1] if vals[0].dim() == 2 else None
        for i, v in enumerate(vals):
            where = _where(i, meta)
            if v.dim() != 2:
                raise ValueError(f"{where}: values must be (T, C); given {tuple(v.shape)}")
            if v.shape[0] == 0:
                raise ValueError(f"{where} is empty (0 samples)")
            if v.shape[0] < 2:
                raise ValueError(f"{where} has {v.shape[0]} sample; a demonstration needs >= 2")
            if v.shape[1] != c:
                raise ValueError(f"{where} has {v.shape[1]} channels where demo 0 has {c}; every demo needs the same channels")
            bad = ~torch.isfinite(v) if validating() else None
            if bad is not None and bool(bad.any()):
                rows = bad.any(-1)
                cols = bad.any(0).nonzero().flatten().tolist()
                names = [channels[k] for k in cols] if channels is not None and len(channels) == c else cols
                raise ValueError(f"{where}: NaN/inf values in rows {_rows(rows)}, channels {names}")
        dtypes = {v.dtype for v in vals}
        if len(dtypes) > 1:  # one dtype for the set: the widest
            vals = [v.to(torch.float64) for v in vals]
        lengths = [v.shape[0] for v in vals]
        if times is not None and dt is not None:
            raise ValueError("give times or dt, not both")
        if times is None:
            if dt is None:
                raise ValueError("Demonstrations needs timestamps: pass times= (B, T) / a list of (T_i,), or dt=")
            dt_, t0_ = np.asarray(as_real(dt, "dt", dtype=TIME_DTYPE)), np.asarray(as_real(t0, "t0", dtype=TIME_DTYPE))
            for name, a in (("dt", dt_), ("t0", t0_)):
                if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != b):
                    raise ValueError(f"{name} must be a number or one per demo ({b}); given shape {a.shape}")
            dts, t0s = np.broadcast_to(dt_, (b,)), np.broadcast_to(t0_, (b,))
            if not (np.isfinite(dts).all() and (dts > 0).all()):
                raise ValueError(f"dt must be finite and > 0; given {dts.tolist()}")
            times = [torch.as_tensor(t0s[i] + dts[i] * np.arange(n), dtype=TIME_DTYPE) for i, n in enumerate(lengths)]
        self._times = check_times(times, lengths, metadata=meta)
        self._times = [t.to(vals[i].device) for i, t in enumerate(self._times)]
        self._values = vals
        self._metadata = meta
        if channels is None:
            channels = [f"x{k}" for k in range(c)]
        channels = tuple(str(n) for n in channels)
        if len(channels) != c:
            raise ValueError(f"channels: expected {c} names (one per column); given {len(channels)}: {list(channels)}")
        if len(set(channels)) != c:
            dup = sorted({n for n in channels if channels.count(n) > 1})
            raise ValueError(f"channel names must be unique; given duplicates {dup}")
        self._channels = channels
        if units is None:
            units = {}
        elif not isinstance(units, Mapping):
            units = list(units)
            if len(units) != c:
                raise ValueError(f"units: expected {c} strings (one per channel); given {len(units)}")
            units = dict(zip(channels, units))
        unknown = [k for k in units if k not in channels]
        if unknown:
            raise ValueError(f"units name unknown channels {unknown}; channels are {list(channels)}")
        self._units = {n: str(units.get(n, "")) for n in channels}

    # ------------------------------------------------------------------ contents

    @property
    def times(self) -> List[Tensor]:
        """Per-demo timestamps, ``B`` tensors ``(T_i,)`` float64 seconds."""
        return list(self._times)

    @property
    def values(self) -> List[Tensor]:
        """Per-demo values, ``B`` tensors ``(T_i, C)``."""
        return list(self._values)

    @property
    def metadata(self) -> List[dict]:
        return self._metadata

    @property
    def channels(self) -> Tuple[str, ...]:
        return self._channels

    @property
    def units(self) -> Dict[str, str]:
        return dict(self._units)

    @property
    def n_channels(self) -> int:
        return len(self._channels)

    @property
    def lengths(self) -> List[int]:
        """``T_i`` of each demo."""
        return [v.shape[0] for v in self._values]

    @property
    def durations(self) -> Tensor:
        """``t_end - t_0`` of each demo: ``(B,)`` float64 seconds."""
        return torch.stack([t[-1] - t[0] for t in self._times])

    @property
    def dtype(self) -> torch.dtype:
        return self._values[0].dtype

    @property
    def device(self) -> torch.device:
        return self._values[0].device

    def phases(self) -> List[Tensor]:
        """``z = (t - t_0) / (t_end - t_0)`` of every sample, ``B`` tensors ``(T_i,)`` in the values' dtype."""
        return [((t - t[0]) / (t[-1] - t[0])).to(self.dtype) for t in self._times]

    def __len__(self) -> int:
        return len(self._values)

    def __iter__(self) -> Iterator[Demonstration]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        lens = self.lengths
        d = self.durations
        return (f"Demonstrations({len(self)} demos, channels={list(self._channels)}, T in [{min(lens)}, {max(lens)}], "
                f"duration in [{float(d.min()):.3g}, {float(d.max()):.3g}] s, dtype={self.dtype})")

    def _subset(self, idx: List[int]) -> "Demonstrations":
        out = object.__new__(Demonstrations)
        out._times = [self._times[i] for i in idx]
        out._values = [self._values[i] for i in idx]
        out._metadata = [dict(self._metadata[i]) for i in idx]  # a subset's metadata is its own
        out._channels, out._units = self._channels, dict(self._units)
        return out

    def _replace(self, values: List[Tensor], channels: Tuple[str, ...], units: Dict[str, str],
                 times: Optional[List[Tensor]] = None) -> "Demonstrations":
        out = object.__new__(Demonstrations)
        out._times = list(self._times) if times is None else times
        out._values, out._metadata = values, [dict(m) for m in self._metadata]
        out._channels, out._units = channels, units
        return out

    def __getitem__(self, key):
        """``demos[i]`` -> :class:`Demonstration`; a slice, a list of indices or a bool mask ``(B,)`` ->
        :class:`Demonstrations`; a channel name or a list of names -> :meth:`select`."""
        b = len(self)
        if isinstance(key, str):
            return self.select(key)
        if isinstance(key, (int, np.integer)) or (torch.is_tensor(key) and key.dim() == 0 and not key.is_floating_point()):
            i = int(key)
            if not -b <= i < b:
                raise IndexError(f"demo index {i} out of range for {b} demos")
            i %= b
            return Demonstration(self._times[i], self._values[i], self._metadata[i])
        if isinstance(key, slice):
            return self._subset(list(range(b))[key])
        if isinstance(key, (list, tuple)) and key and all(isinstance(k, str) for k in key):
            return self.select(*key)
        idx = torch.as_tensor(key) if not torch.is_tensor(key) else key
        if idx.dtype == torch.bool:
            if idx.shape != (b,):
                raise ValueError(f"a boolean mask must be ({b},); given {tuple(idx.shape)}")
            return self._subset(idx.nonzero().flatten().tolist())
        if idx.is_floating_point() or idx.dim() != 1:
            raise TypeError(f"index demos with an int, a slice, a 1-D list of ints or a bool mask; given {describe(key)}")
        out = []
        for i in idx.tolist():
            if not -b <= i < b:
                raise IndexError(f"demo index {i} out of range for {b} demos")
            out.append(i % b)
        return self._subset(out)

    # ------------------------------------------------------------------ channels

    def channel_index(self, *names: Union[str, Sequence[str]]) -> List[int]:
        """Column indices of channel names or shell patterns (``"q*"``, ``"f?"``), in the order given.

        Raises:
            ValueError: a name or pattern that matches no channel (the message lists the channels).
        """
        flat: List[str] = []
        for n in names:
            flat.extend([n] if isinstance(n, str) else list(n))
        out: List[int] = []
        for n in flat:
            if not isinstance(n, str):
                raise TypeError(f"channel names must be strings; given {describe(n)}")
            if n in self._channels:
                hits = [self._channels.index(n)]
            else:
                hits = [k for k, c in enumerate(self._channels) if fnmatch.fnmatchcase(c, n)]
            if not hits:
                raise ValueError(f"no channel matches {n!r}; channels are {list(self._channels)}")
            out.extend(k for k in hits if k not in out)
        return out

    def select(self, *names: Union[str, Sequence[str]]) -> "Demonstrations":
        """The channels named (or matched by shell patterns), in the order given: a new set."""
        idx = self.channel_index(*names)
        ch = tuple(self._channels[k] for k in idx)
        return self._replace([v[:, idx] for v in self._values], ch, {n: self._units[n] for n in ch})

    def with_channels(self, values: Sequence[Tensor], channels: Sequence[str],
                      units: Union[None, Mapping[str, str], Sequence[str]] = None) -> "Demonstrations":
        """This set with extra channels appended: ``values`` one ``(T_i, C')`` per demo (same times)."""
        extra = Demonstrations(values, self._times, channels=channels, units=units, metadata=self._metadata)
        clash = [n for n in extra.channels if n in self._channels]
        if clash:
            raise ValueError(f"channels {clash} already exist; choose other names")
        vals = [torch.cat([a, e.to(a)], -1) for a, e in zip(self._values, extra.values)]
        units_all = {**self._units, **extra.units}
        return self._replace(vals, self._channels + extra.channels, units_all)

    # ------------------------------------------------------------------ conversions

    def to(self, device=None, dtype: Optional[torch.dtype] = None) -> "Demonstrations":
        """Values to ``device`` / ``dtype`` (float32 or float64); timestamps stay float64 (moved only)."""
        if dtype is not None and dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float32 or torch.float64; given {dtype}")
        vals = [v.to(device=device, dtype=dtype) for v in self._values]
        times = [t.to(device=device) for t in self._times]
        return self._replace(vals, self._channels, dict(self._units), times)

    def pad(self, value: float = 0.0) -> Tuple[Tensor, Tensor, Tensor]:
        """Pad to the longest demo: ``values (B, T_max, C)``, ``times (B, T_max)`` float64 and
        ``mask (B, T_max)`` bool (``True`` on real samples).  Padded times repeat each demo's last stamp."""
        t_max = max(self.lengths)
        b, c = len(self), self.n_channels
        vals = torch.full((b, t_max, c), float(value), dtype=self.dtype, device=self.device)
        times = torch.zeros((b, t_max), dtype=TIME_DTYPE, device=self.device)
        mask = torch.zeros((b, t_max), dtype=torch.bool, device=self.device)
        for i, (t, v) in enumerate(zip(self._times, self._values)):
            n = v.shape[0]
            vals[i, :n], times[i, :n], times[i, n:], mask[i, :n] = v, t, t[-1], True
        return vals, times, mask

    def stacked(self) -> Tensor:
        """``(B, T, C)`` when every demo has the same length (else a ``ValueError``; see :meth:`pad`)."""
        if len(set(self.lengths)) != 1:
            raise ValueError(f"demos have different lengths {sorted(set(self.lengths))}; use pad() or resample them")
        return torch.stack(self._values)

    def split(self, test=0.2, *, generator: Optional[torch.Generator] = None) -> Tuple["Demonstrations", "Demonstrations"]:
        """Split by demo into ``(train, test)``.

        Args:
            test: a fraction in ``(0, 1)`` (at least one demo each side), or the test indices.
            generator: seeds the random choice of a fractional split (default: the first demos are
                train, the last ``ceil(test B)`` are test, which keeps a time order).
        """
        b = len(self)
        if isinstance(test, float):
            if not 0.0 < test < 1.0:
                raise ValueError(f"a test fraction must lie in (0, 1); given {test}")
            n_test = max(1, math.ceil(test * b))
            if n_test >= b:
                raise ValueError(f"a split needs >= 1 train and >= 1 test demo; {b} demos with test = {test}")
            check_generator(generator)
            order = torch.randperm(b, generator=generator).tolist() if generator is not None else list(range(b))
            test_idx = sorted(order[b - n_test:])
        else:
            if isinstance(test, (int, np.integer)) or not hasattr(test, "__iter__"):
                raise TypeError(f"test must be a fraction in (0, 1) or a list of demo indices; given {describe(test)}")
            test_idx = sorted({int(i) % b for i in (test.tolist() if torch.is_tensor(test) else test)})
            if not test_idx or len(test_idx) >= b:
                raise ValueError(f"test indices must leave >= 1 demo on each side; given {list(test)} of {b}")
        train_idx = [i for i in range(b) if i not in test_idx]
        return self._subset(train_idx), self._subset(test_idx)

    # ------------------------------------------------------------------ signals (torchprim.data.signals)

    def resample(self, *, rate=None, dt=None, n: Optional[int] = None, method: str = "linear") -> "Demonstrations":
        """Every demo interpolated by time onto an evenly spaced grid over its own span (exactly one of
        ``rate`` Hz, ``dt`` s or ``n`` samples; :func:`~torchprim.data.signals.uniform_times`,
        :func:`~torchprim.data.signals.resample` with ``method`` ``"linear"`` / ``"cubic"``)."""
        from . import signals

        times = [signals.uniform_times(t, rate=rate, dt=dt, n=n) for t in self._times]
        vals = [signals.resample(v, t, tn, method=method) for v, t, tn in zip(self._values, self._times, times)]
        return self._replace(vals, self._channels, dict(self._units), [t.to(v.device) for t, v in zip(times, vals)])

    def with_derivatives(self, channels: Union[str, Sequence[str]], *, order: int = 1,
                         suffixes: Sequence[str] = ("_d", "_dd"), **options) -> "Demonstrations":
        """This set plus filtered derivatives of ``channels`` (names or patterns) as new channels.

        Velocities (``order >= 1``) are named ``<channel><suffixes[0]>`` with unit ``<unit>/s``,
        accelerations (``order == 2``) ``<channel><suffixes[1]>`` with ``<unit>/s^2``.  ``options`` go
        to :func:`~torchprim.data.signals.derivatives` (``method``, ``window``, ``polyorder``, ...).
        """
        from . import signals

        if order not in (1, 2):
            raise ValueError(f"order must be 1 or 2; given {order}")
        idx = self.channel_index(channels)
        names = [self._channels[k] for k in idx]
        cols: List[List[Tensor]] = [[] for _ in range(order)]
        for v, t in zip(self._values, self._times):
            out = signals.derivatives(v[:, idx], t, order=order, **options)  # (x_smooth, xd[, xdd])
            for k in range(order):
                cols[k].append(out[k + 1])
        new_names, units, vals = [], {}, [[] for _ in self._values]
        for k in range(order):
            power = "/s" if k == 0 else "/s^2"
            for n in names:
                nn = n + suffixes[k]
                new_names.append(nn)
                units[nn] = f"{self._units[n]}{power}" if self._units[n] else f"1{power}"
            for i, c in enumerate(cols[k]):
                vals[i].append(c)
        return self.with_channels([torch.cat(v, -1) for v in vals], new_names, units)

    def tare(self, channels: Union[str, Sequence[str]], **options) -> "Demonstrations":
        """Offset removal of F/T ``channels`` (names or patterns) in every demo
        (:func:`~torchprim.data.signals.tare`, default the first 0.1 s at rest); the offsets removed
        are kept in each demo's ``metadata["tare"]`` (``{channel: offset}``)."""
        from . import signals

        idx = self.channel_index(channels)
        vals, offsets = [], []
        for v, t in zip(self._values, self._times):
            tared, off = signals.tare(v[:, idx], t, **options)
            w = v.clone()
            w[:, idx] = tared.to(v)
            vals.append(w)
            offsets.append({self._channels[k]: float(o) for k, o in zip(idx, off.reshape(-1))})
        out = self._replace(vals, self._channels, dict(self._units))
        for m, o in zip(out._metadata, offsets):
            m["tare"] = {**m.get("tare", {}), **o}
        return out

    @staticmethod
    def concat(sets: Sequence["Demonstrations"]) -> "Demonstrations":
        """Join demo sets with the same channels (in the same order) into one."""
        sets = list(sets)
        if not sets:
            raise ValueError("concat needs at least one Demonstrations")
        ch = sets[0].channels
        for k, s in enumerate(sets):
            if not isinstance(s, Demonstrations):
                raise TypeError(f"concat takes Demonstrations; item {k} is {describe(s)}")
            if s.channels != ch:
                raise ValueError(f"set {k} has channels {list(s.channels)}, set 0 has {list(ch)}")
        out = object.__new__(Demonstrations)
        out._times = [t for s in sets for t in s._times]
        dtype = torch.float64 if len({s.dtype for s in sets}) > 1 else sets[0].dtype
        out._values = [v.to(dtype) for s in sets for v in s._values]
        out._metadata = [dict(m) for s in sets for m in s._metadata]
        out._channels, out._units = ch, {**{k: v for s in reversed(sets) for k, v in s._units.items()}}
        return out


def unpack(data, n_channels: int, times, *, name: str, channels: Optional[Sequence[str]] = None):
    """What a model's ``fit`` does with one data argument: a :class:`Demonstrations` gives its values
    and timestamps (optionally only ``channels``); anything else is returned as is with ``times``.

    Returns:
        ``(values, times)``: values a list of ``(T_i, C)`` (from a set) or the input unchanged, times a
        list of ``(T_i,)`` float64 or ``None``.

    Raises:
        ValueError: timestamps given twice (a set and ``times=``), a channel count that does not match
            the model, or ``channels`` named for raw tensors.
    """
    if isinstance(data, Demonstrations):
        if times is not None:
            raise ValueError(f"{name} is a Demonstrations, which carries its own timestamps; do not pass times= too")
        d = data.select(channels) if channels is not None else data
        if d.n_channels != n_channels:
            raise ValueError(
                f"{name}: the model expects {n_channels} channels; the demonstrations have {d.n_channels} "
                f"({list(d.channels)}); choose them with demos.select(...)"
            )
        return d.values, d.times
    if channels is not None:
        raise ValueError(f"channels= selects columns of a Demonstrations by name; {name} is {describe(data)}")
    return data, times


def unpack_groups(groups: Mapping[str, object], sizes: Mapping[str, int], times, *,
                  channels: Optional[Mapping[str, Sequence[str]]] = None) -> Tuple[Dict[str, object], Optional[List[Tensor]]]:
    """:func:`unpack` for a fit whose data come in several groups (observed / controlled agents,
    ``q, qd, u, forces``, trajectories / forces).

    Either every group is passed on its own (tensors, lists, or ``Demonstrations`` recorded together:
    their timestamps must agree), or the first group is one ``Demonstrations`` holding every channel,
    the others ``None``, and ``channels`` maps each group name to its channel names / patterns, e.g.
    ``channels={"observed": ["hx", "hy"], "controlled": ["q*"]}``.  Groups absent from ``channels`` in
    that form are ``None`` (optional ones, e.g. forces).

    Returns:
        ``({group: values}, times)`` with ``times`` a list of ``(T_i,)`` float64, or ``None``.
    """
    names = list(groups)
    first = groups[names[0]]
    if channels is not None:
        if not isinstance(first, Demonstrations) or any(groups[n] is not None for n in names[1:]):
            raise ValueError(
                f"channels= splits one Demonstrations into {names}: pass the set as the first argument and "
                f"leave {names[1:]} out"
            )
        if not isinstance(channels, Mapping):
            raise TypeError(f"channels must map {names} to channel names; given {describe(channels)}")
        unknown = [k for k in channels if k not in names]
        if unknown:
            raise ValueError(f"channels names unknown groups {unknown}; the groups are {names}")
        groups = {n: (first.select(channels[n]) if n in channels else None) for n in names}
    out: Dict[str, object] = {}
    found: Optional[List[Tensor]] = None
    owner = None
    for n in names:
        g = groups[n]
        if isinstance(g, Demonstrations):
            vals, ts = unpack(g, sizes[n], None, name=n)
            if times is not None:
                raise ValueError(f"{n} is a Demonstrations, which carries its own timestamps; do not pass times= too")
            if found is None:
                found, owner = ts, n
            elif [t.shape[0] for t in ts] != [t.shape[0] for t in found] or not all(
                    torch.equal(a, b.to(a.device)) for a, b in zip(ts, found)):
                raise ValueError(f"{n} and {owner} must be recorded together (the same timestamps); they differ")
            out[n] = vals
        else:
            out[n] = g
    return out, (found if found is not None else times)


TIME_COLUMNS = ("phase", "time")


def stack_samples(data, times=None, time_column: Optional[str] = None) -> Tensor:
    """All samples of all demos as one dataset for a mixture fit: ``(sum_i T_i, [1 +] C)``.

    Args:
        data: a ``Demonstrations`` or a list of ``(T_i, C)`` (or a ``(B, T, C)`` tensor).
        times: per-sample stamps of a list / tensor (a ``Demonstrations`` brings its own).
        time_column: ``None`` (values only), ``"phase"`` (prepend ``z = (t - t_0) / (t_end - t_0)``
            of each demo, the input of time-driven GMR) or ``"time"`` (prepend ``t - t_0`` seconds).
            Without stamps, ``"phase"`` uses the sample index over ``T_i - 1``.
    """
    if time_column is not None and time_column not in TIME_COLUMNS:
        raise ValueError(f"time_column must be one of {TIME_COLUMNS} or None; given {time_column!r}")
    if isinstance(data, Demonstrations):
        if times is not None:
            raise ValueError("a Demonstrations carries its own timestamps; do not pass times= too")
        vals, times = data.values, data.times
    else:
        vals = _as_values(data, "x")
    lengths = [v.shape[0] for v in vals]
    if time_column is None:
        return torch.cat(vals, 0)
    if min(lengths) < 2:
        raise ValueError(f"a time column needs demos of >= 2 samples; given lengths {lengths}")
    if time_column == "time" and times is None:
        raise ValueError('time_column="time" needs timestamps (times= or a Demonstrations)')
    like = vals[0]
    cols = []
    if times is None:
        cols = [torch.arange(n, dtype=like.dtype, device=like.device) / (n - 1) for n in lengths]
    else:
        for t in check_times(times, lengths):
            rel = t - t[0]  # float64 first: stamps may be ~1e9 s
            cols.append((rel / rel[-1] if time_column == "phase" else rel).to(device=like.device, dtype=like.dtype))
    return torch.cat([torch.cat([c.unsqueeze(-1), v.to(like.dtype)], -1) for c, v in zip(cols, vals)], 0)
