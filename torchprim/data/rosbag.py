"""Read ROS 1 / ROS 2 bags into :class:`~torchprim.data.Demonstrations` (via ``rosbags``, no ROS install).

:func:`read_bag` opens a ROS 1 ``.bag`` file, a ROS 2 bag folder (sqlite3 or mcap storage, the
folder with ``metadata.yaml``) or a bare ``.db3`` / ``.mcap`` file, reads the topics asked for,
puts them on one time base and returns one demonstration (or one per movement with ``segment=``).

Supported message types, the ``fields`` each has (``*``: read by default) and the channels and
units they give:

* ``sensor_msgs/JointState``: ``position*`` -> ``<joint>`` [rad], ``velocity`` -> ``<joint>_vel``
  [rad/s], ``effort`` -> ``<joint>_effort`` [N m]; the joints named by the first message (later
  messages naming the same joints in another order are reordered; another set is an error).
* ``geometry_msgs/WrenchStamped``: ``force*`` -> ``fx fy fz`` [N], ``torque*`` -> ``tx ty tz`` [N m].
* ``geometry_msgs/PoseStamped``: ``position*`` -> ``x y z`` [m], ``orientation*`` -> ``qx qy qz qw``.
* ``geometry_msgs/TransformStamped``: ``translation*`` -> ``x y z`` [m], ``rotation*`` -> ``qx qy qz qw``.
* ``tf2_msgs/TFMessage`` (``/tf``; also ROS 1's ``tf/tfMessage``): as TransformStamped, for each
  child frame picked with ``frames=``.

JointState units assume revolute joints (the message does not say which joints are prismatic);
fix them with ``Demonstrations(..., units=...)`` if needed.  A transform is the one published
(its parent is ``header.frame_id``, kept in the metadata); chains are not composed.

**Channel names.**  Each topic (each picked child frame of a TF topic) gives the names above.  When
two of them would give a same channel name, *every* channel of each of those sources is prefixed
with its label and a dot: the topic without its leading ``/`` (``/wrist_wrench`` ->
``wrist_wrench.fx``), or the child frame for a transform picked from a TF topic (``tool0.x``).
Sources whose names do not clash keep the plain names.  If labels still clash (the same child
frame from two TF topics), those sources get ``<topic>/<child>.`` instead.

**Stamps.**  ``stamp="header"`` (default) keeps each message's ``header.stamp``; ``"receive"``
uses the time the bag recorded the message.  A topic whose header stamps are *all* zero (some
drivers never fill them) falls back to its receive times with a warning (the metadata's
``"stamps"`` says which was used); one with only *some* zero stamps is an error (those messages
would land at t = 0; pass ``stamp="receive"`` to read it).  Times are float64 seconds (a stamp is
~1.7e9 s, which float32 resolves only to ~128 s).

**Time base.**  With several topics, the values of every topic are interpolated at the stamps of
the ``reference`` topic (default: the first one), or on a uniform grid at ``rate`` Hz.  Only the
span that every topic covers is kept (nothing is extrapolated); ``metadata["cut"]`` counts the
reference samples dropped at the start and at the end.  Vectors are interpolated linearly,
quaternions by slerp (returned unit-norm).  Every quaternion stream is first made sign-continuous
(``q_k -> -q_k`` when ``q_k . q_{k-1} < 0``): ``q`` and ``-q`` are the same rotation, but a sign
flip would look like a jump to a model and would make slerp take the long way round.

**Movements.**  ``segment=dict(threshold=..., channels=[...] or velocity=[...], low=...,
min_duration=..., min_gap=..., window=...)`` cuts the recording (after the time base is built) with
:func:`torchprim.data.signals.segment`: one demo per movement, each keeping its absolute stamps;
candidates dropped as too short are listed in a warning and in ``metadata["dropped"]``.

**Errors.**  A missing topic (the message lists the bag's topics and types), an unsupported type,
JointState names or count changing mid-bag, decreasing or duplicate stamps on a topic, NaN/inf
values, an empty topic: a ``ValueError`` naming the file and the problem.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .._checks import validating
from . import signals
from .demonstrations import Demonstrations

__all__ = [
    "read_bag",
    "SUPPORTED_TYPES",
]

_JOINT_STATE = "sensor_msgs/msg/JointState"
_WRENCH = "geometry_msgs/msg/WrenchStamped"
_POSE = "geometry_msgs/msg/PoseStamped"
_TRANSFORM = "geometry_msgs/msg/TransformStamped"
_TF = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")  # tf/tfMessage: ROS 1's older name, same layout

#: field -> (channel names or a joint-name suffix, units, default on) for every supported type
_FIELDS: Dict[str, Dict[str, Tuple[Tuple[str, ...], Tuple[str, ...], bool]]] = {
    _JOINT_STATE: {
        "position": (("",), ("rad",), True),
        "velocity": (("_vel",), ("rad/s",), False),
        "effort": (("_effort",), ("N m",), False),
    },
    _WRENCH: {
        "force": (("fx", "fy", "fz"), ("N",) * 3, True),
        "torque": (("tx", "ty", "tz"), ("N m",) * 3, True),
    },
    _POSE: {
        "position": (("x", "y", "z"), ("m",) * 3, True),
        "orientation": (("qx", "qy", "qz", "qw"), ("",) * 4, True),
    },
    _TRANSFORM: {
        "translation": (("x", "y", "z"), ("m",) * 3, True),
        "rotation": (("qx", "qy", "qz", "qw"), ("",) * 4, True),
    },
}
for _t in _TF:
    _FIELDS[_t] = _FIELDS[_TRANSFORM]

#: the message types :func:`read_bag` reads (ROS 2 spelling; ROS 1 bags are normalised to it)
SUPPORTED_TYPES: Tuple[str, ...] = tuple(_FIELDS)

_QUAT_FIELDS = ("orientation", "rotation")
_NS = 1_000_000_000


def _import_rosbags():
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
    except ImportError as e:  # keep torchprim importable without it; only reading a bag needs it
        raise ImportError(
            "reading ROS bags needs the rosbags package (pure Python, no ROS install): "
            "pip install rosbags  (or pip install 'torchprim[ros]')"
        ) from e
    return AnyReader, AnyReaderError


def _seconds(ns: np.ndarray) -> np.ndarray:
    """int64 nanoseconds -> float64 seconds, rounded once (``ns / 1e9`` would round the int64 first)."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // _NS).astype(np.float64) + (ns % _NS).astype(np.float64) * 1e-9


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def _indices(mask: np.ndarray, limit: int = 8) -> str:
    idx = np.flatnonzero(mask).tolist()
    head = ", ".join(str(k) for k in idx[:limit])
    return f"[{head}{', ...' if len(idx) > limit else ''}] ({len(idx)} in all)"


# --------------------------------------------------------------------------- collecting messages


@dataclass
class _Stream:
    """One source of channels: a topic, or one child frame of a TF topic."""

    topic: str
    msgtype: str
    label: str  # the prefix used when its names clash
    full_label: str  # the prefix used when labels clash too
    names: List[str]
    units: List[str]
    quats: List[int]  # first column of each (qx, qy, qz, qw) block
    header_ns: List[int] = field(default_factory=list)
    receive_ns: List[int] = field(default_factory=list)
    rows: List[np.ndarray] = field(default_factory=list)
    info: dict = field(default_factory=dict)  # extra metadata (e.g. a transform's parent frame)
    always_prefix: bool = False  # one of several frames picked from one TF topic: their names always clash
    # filled by _finish
    ns: Optional[np.ndarray] = None
    values: Optional[np.ndarray] = None
    stamp: str = "header"


def _vector3(v) -> List[float]:
    return [v.x, v.y, v.z]


def _quaternion(q) -> List[float]:
    return [q.x, q.y, q.z, q.w]


class _Collector:
    """Accumulates the messages of one topic; ``add`` per message, then ``streams``."""

    def __init__(self, src: str, topic: str, msgtype: str, fields: Sequence[str]) -> None:
        self.src, self.topic, self.msgtype, self.fields = src, topic, msgtype, list(fields)
        self.count = 0

    def _fixed_names(self) -> Tuple[List[str], List[str], List[int]]:
        names, units, quats = [], [], []
        for f in self.fields:
            n, u, _ = _FIELDS[self.msgtype][f]
            if f in _QUAT_FIELDS:
                quats.append(len(names))
            names += n
            units += u
        return names, units, quats


class _JointStateCollector(_Collector):
    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.stream: Optional[_Stream] = None
        self.joints: List[str] = []

    def add(self, msg, receive_ns: int) -> None:
        k, self.count = self.count, self.count + 1
        names = [str(n) for n in msg.name]
        where = f"{self.src}: {self.topic} message {k}"
        if self.stream is None:
            if not names:
                raise ValueError(f"{where}: a JointState without joint names; channels are named after the joints")
            if len(set(names)) != len(names):
                raise ValueError(f"{where}: duplicate joint names {names}")
            self.joints = names
            ch, units = [], []
            for f in self.fields:
                suffix, unit, _ = _FIELDS[_JOINT_STATE][f]
                ch += [j + suffix[0] for j in names]
                units += [unit[0]] * len(names)
            self.stream = _Stream(self.topic, self.msgtype, self.topic.lstrip("/"), self.topic.lstrip("/"),
                                  ch, units, [])
        perm = None
        if names != self.joints:
            # the same joints in another order are unambiguous: reorder to the first message's order;
            # a different set (often two publishers on one topic, e.g. arm and gripper) is not
            if sorted(names) != sorted(self.joints) or len(set(names)) != len(names):
                raise ValueError(
                    f"{where}: the joint names changed from {self.joints} ({len(self.joints)} joints, message 0) "
                    f"to {names} ({len(names)} joints); every message of a topic must name the same joints "
                    "(two publishers on one topic? record them on separate topics)"
                )
            perm = [names.index(j) for j in self.joints]
        parts = []
        for f in self.fields:
            a = np.asarray(getattr(msg, f), dtype=np.float64)
            if a.shape != (len(names),):
                raise ValueError(
                    f"{where}: '{f}' has {a.size} values for {len(names)} joints "
                    f"(an empty '{f}' means the publisher does not fill it; drop it from fields=)"
                )
            parts.append(a if perm is None else a[perm])
        s = self.stream
        s.header_ns.append(_stamp_ns(msg.header.stamp))
        s.receive_ns.append(receive_ns)
        s.rows.append(np.concatenate(parts))

    def streams(self) -> List[_Stream]:
        if self.stream is None:
            return []
        self.stream.info["joints"] = list(self.joints)
        return [self.stream]


class _StampedCollector(_Collector):
    """WrenchStamped, PoseStamped, TransformStamped: fixed channels, one row per message."""

    _get = {
        _WRENCH: {"force": lambda m: _vector3(m.wrench.force), "torque": lambda m: _vector3(m.wrench.torque)},
        _POSE: {"position": lambda m: _vector3(m.pose.position),
                "orientation": lambda m: _quaternion(m.pose.orientation)},
        _TRANSFORM: {"translation": lambda m: _vector3(m.transform.translation),
                     "rotation": lambda m: _quaternion(m.transform.rotation)},
    }

    def __init__(self, *args) -> None:
        super().__init__(*args)
        names, units, quats = self._fixed_names()
        label = self.topic.lstrip("/")
        self.stream = _Stream(self.topic, self.msgtype, label, label, names, units, quats)
        self.getters = [self._get[self.msgtype][f] for f in self.fields]
        self.frames: set = set()

    def add(self, msg, receive_ns: int) -> None:
        self.count += 1
        s = self.stream
        s.header_ns.append(_stamp_ns(msg.header.stamp))
        s.receive_ns.append(receive_ns)
        s.rows.append(np.array([v for g in self.getters for v in g(msg)], dtype=np.float64))
        self.frames.add(msg.header.frame_id)

    def streams(self) -> List[_Stream]:
        if not self.stream.rows:
            return []
        self.stream.info["frame_id"] = sorted(self.frames)
        return [self.stream]


class _TFCollector(_Collector):
    """A TFMessage topic: transforms grouped by child frame; ``frames`` picks them (None: the only one)."""

    def __init__(self, src, topic, msgtype, fields, frames: Optional[List[str]]) -> None:
        super().__init__(src, topic, msgtype, fields)
        self.want = None if frames is None else [f.lstrip("/") for f in frames]
        self.by_child: Dict[str, _Stream] = {}
        self.parents: Dict[str, str] = {}
        self.seen: Dict[str, int] = {}  # every child frame on the topic, with its count (for errors)
        self.names, self.units, self.quats = self._fixed_names()
        self.getters = [_StampedCollector._get[_TRANSFORM][f] for f in self.fields]

    def add(self, msg, receive_ns: int) -> None:
        k, self.count = self.count, self.count + 1
        for tr in msg.transforms:
            child = str(tr.child_frame_id).lstrip("/")  # ROS 1 frames may carry a leading slash
            self.seen[child] = self.seen.get(child, 0) + 1
            if self.want is not None and child not in self.want:
                continue
            s = self.by_child.get(child)
            parent = str(tr.header.frame_id).lstrip("/")
            if s is None:
                full = f"{self.topic.lstrip('/')}/{child}"
                s = self.by_child[child] = _Stream(self.topic, self.msgtype, child, full, list(self.names),
                                                   list(self.units), list(self.quats))
                self.parents[child] = parent
            elif parent != self.parents[child]:
                # the values would silently switch frames
                raise ValueError(
                    f"{self.src}: {self.topic} message {k}: the parent of '{child}' changed from "
                    f"'{self.parents[child]}' to '{parent}'"
                )
            s.header_ns.append(_stamp_ns(tr.header.stamp))
            s.receive_ns.append(receive_ns)
            s.rows.append(np.array([v for g in self.getters for v in g(tr)], dtype=np.float64))

    def streams(self) -> List[_Stream]:
        seen = ", ".join(f"'{c}' ({n} transforms)" for c, n in sorted(self.seen.items())) or "none"
        if self.want is None:
            if len(self.seen) > 1:
                raise ValueError(
                    f"{self.src}: {self.topic} carries transforms of several child frames ({seen}); "
                    f"pick them with frames={{'{self.topic}': [...]}}"
                )
            order = list(self.by_child)
        else:
            missing = [c for c in self.want if c not in self.by_child]
            if missing:
                raise ValueError(f"{self.src}: {self.topic} has no transform to child frame(s) {missing}; "
                                 f"its child frames are {seen}")
            order = self.want
        out = []
        for c in order:
            s = self.by_child[c]
            s.info.update(child_frame_id=c, parent_frame_id=self.parents[c])
            s.always_prefix = len(order) > 1
            out.append(s)
        return out


# --------------------------------------------------------------------------- checks and time base


def _finish(s: _Stream, src: str, stamp: str, notes: List[str]) -> None:
    """Stack the rows, choose the stamps, and check them (empty, NaN, order)."""
    where = f"{src}: {s.topic}" + (f" (child frame '{s.info['child_frame_id']}')" if "child_frame_id" in s.info else "")
    n = len(s.rows)
    if n < 2:
        raise ValueError(f"{where} has {n} message{'s' if n != 1 else ''}; a recording needs >= 2")
    s.values = np.stack(s.rows)  # (T, C)
    s.rows = []
    header = np.asarray(s.header_ns, dtype=np.int64)
    receive = np.asarray(s.receive_ns, dtype=np.int64)
    s.stamp = stamp
    if stamp == "header":
        zero = header == 0
        if zero.all():
            s.stamp = "receive"
            notes.append(f"{where}: every header stamp is zero; using the bag's receive times instead")
        elif zero.any() and validating():
            raise ValueError(
                f"{where}: messages {_indices(zero)} have a zero header stamp and the others do not; "
                "pass stamp='receive' to use the bag's receive times"
            )
    s.ns = header if s.stamp == "header" else receive
    bad = ~np.isfinite(s.values) if validating() else None  # value checks: NaN values, unordered stamps
    if bad is not None and bad.any():
        cols = [s.names[c] for c in np.flatnonzero(bad.any(0))]
        raise ValueError(f"{where}: NaN/inf values in messages {_indices(bad.any(1))}, channels {cols}")
    step = np.diff(s.ns)
    if validating() and (step <= 0).any():
        k = int(np.flatnonzero(step <= 0)[0])
        kind = "duplicate" if step[k] == 0 else "decreasing (non-monotonic)"
        t0, t1 = _seconds(s.ns[k:k + 2])
        raise ValueError(
            f"{where}: {s.stamp} stamps must be strictly increasing; {kind} stamps at messages {k} and {k + 1} "
            f"({t0!r} s, {t1!r} s; {int((step <= 0).sum())} such steps in all)"
        )
    for c in s.quats:  # sign-continuous quaternions (see the module docstring)
        q = s.values[:, c:c + 4]
        flip = np.einsum("ti,ti->t", q[1:], q[:-1]) < 0  # (T-1,) a sign change between neighbours
        sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
        s.values[:, c:c + 4] = q * sign[:, None]


def _interp(t_src: np.ndarray, v_src: np.ndarray, t_dst: np.ndarray, quats: Sequence[int]) -> np.ndarray:
    """Values ``(N, C)`` at ``t_src (N,)`` interpolated at ``t_dst (M,)`` inside ``[t_src[0], t_src[-1]]``.

    Linear per channel; slerp on each ``(qx, qy, qz, qw)`` block starting at a column in ``quats``.
    """
    k = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, len(t_src) - 2)  # (M,) left neighbour
    a = (t_dst - t_src[k]) / (t_src[k + 1] - t_src[k])  # (M,) in [0, 1]
    v0, v1 = v_src[k], v_src[k + 1]  # (M, C)
    out = v0 + a[:, None] * (v1 - v0)
    for c in quats:
        q0 = v0[:, c:c + 4] / np.linalg.norm(v0[:, c:c + 4], axis=1, keepdims=True)
        q1 = v1[:, c:c + 4] / np.linalg.norm(v1[:, c:c + 4], axis=1, keepdims=True)
        d = np.einsum("mi,mi->m", q0, q1)
        q1 = np.where(d[:, None] < 0, -q1, q1)  # shortest arc (already so after _finish; kept for safety)
        d = np.clip(np.abs(d), 0.0, 1.0)
        theta = np.arccos(d)  # (M,)
        small = theta < 1e-6  # sin(theta) -> 0: the lerp is exact to O(theta^2) there
        st = np.where(small, 1.0, np.sin(theta))
        w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / st)
        w1 = np.where(small, a, np.sin(a * theta) / st)
        q = w0[:, None] * q0 + w1[:, None] * q1
        out[:, c:c + 4] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return out


def _channel_names(streams: List[_Stream]) -> None:
    """Prefix the sources whose names clash (the rule in the module docstring); in place."""
    def clashing(names_of):
        owner: Dict[str, int] = {}
        hit = set()
        for i, names in enumerate(names_of):
            for n in names:
                if n in owner and owner[n] != i:
                    hit.update((i, owner[n]))
                owner.setdefault(n, i)
        return hit

    base = [list(s.names) for s in streams]
    short = [[f"{s.label}.{n}" for n in b] for s, b in zip(streams, base)]
    # frames picked together from one TF topic are named by frame from the start; the others only if they clash
    first = [sh if s.always_prefix else b for s, b, sh in zip(streams, base, short)]
    hit = clashing(first)
    names = [sh if i in hit else f for i, (f, sh) in enumerate(zip(first, short))]
    again = clashing(names)
    for i in again:
        names[i] = [f"{streams[i].full_label}.{n}" for n in base[i]]
    if clashing(names):  # cannot happen with distinct topics / frames; a clear error if it ever does
        raise ValueError(f"channel names clash even with topic prefixes: {names}")
    for s, n in zip(streams, names):
        s.names = n


# --------------------------------------------------------------------------- options


def _per_topic(option, topics: List[str], name: str, kinds) -> Dict[str, object]:
    """``{topic: value}`` from a mapping (topics checked) or one value for every topic."""
    if option is None:
        return {}
    if isinstance(option, Mapping):
        unknown = [t for t in option if t not in topics]
        if unknown:
            raise ValueError(f"{name} names topics {unknown} that are not read; topics are {topics}")
        return dict(option)
    if not isinstance(option, kinds):
        raise TypeError(f"{name} must be a mapping topic -> value or one value for every topic; given {option!r}")
    return {t: option for t in topics}


def _as_list(v, name: str) -> List[str]:
    if isinstance(v, str):
        return [v]
    v = list(v)
    if not all(isinstance(x, str) for x in v):
        raise TypeError(f"{name} must be a string or a list of strings; given {v!r}")
    return v


def _fields_for(topic: str, msgtype: str, chosen) -> List[str]:
    valid = _FIELDS[msgtype]
    if chosen is None:
        return [f for f, (_, _, on) in valid.items() if on]
    chosen = _as_list(chosen, f"fields['{topic}']")
    bad = [f for f in chosen if f not in valid]
    if bad or not chosen:
        raise ValueError(f"fields['{topic}'] ({msgtype}): unknown or no fields {bad or chosen}; "
                         f"valid fields are {list(valid)}")
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"fields['{topic}']: duplicate fields {chosen}")
    return chosen


def _bag_path(path) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike naming a bag; given {type(path).__name__}")
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    if p.is_dir():
        if not (p / "metadata.yaml").exists():
            raise ValueError(f"{p}: a folder but not a ROS 2 bag (it has no metadata.yaml)")
    elif p.suffix not in (".bag", ".db3", ".mcap"):
        raise ValueError(f"{p}: not a bag; expected a ROS 1 .bag file, a ROS 2 bag folder, or a .db3 / .mcap file")
    return p


# --------------------------------------------------------------------------- the reader


def read_bag(path, topics: Union[str, Sequence[str]], *, fields: Optional[Mapping[str, Sequence[str]]] = None,
             frames=None, reference: Optional[str] = None, rate: Optional[float] = None,
             stamp: Union[str, Mapping[str, str]] = "header", segment: Optional[Mapping] = None,
             dtype: torch.dtype = torch.float64) -> Demonstrations:
    """Read topics of a ROS 1 / ROS 2 bag as demonstrations on one time base.

    Args:
        path: a ROS 1 ``.bag`` file, a ROS 2 bag folder (sqlite3 or mcap), or a ``.db3`` / ``.mcap`` file.
        topics: one topic or a list; each of a type in :data:`SUPPORTED_TYPES` (the module docstring
            lists the channels each gives and the prefix rule when names clash).
        fields: ``{topic: [field, ...]}`` choosing what a topic gives, e.g.
            ``{"/joint_states": ["position", "velocity", "effort"]}`` (JointState default: position;
            others: every field).
        frames: the child frames to read from TFMessage topics: ``{"/tf": ["tool0"]}``, or a frame /
            list of frames for every TF topic.  Default: the topic's only child frame (an error lists
            them when it has several).
        reference: the topic whose stamps are the time base (default: the first topic; for a TF topic,
            its first frame).  Not with ``rate``.
        rate: a uniform time base at ``rate`` Hz over the span every topic covers instead.
        stamp: ``"header"`` (each message's ``header.stamp``) or ``"receive"`` (the bag's record time),
            or ``{topic: ...}`` per topic (unnamed topics: ``"header"``).  An all-zero header stamp
            falls back to the receive time with a ``UserWarning``.
        segment: cut the recording into movements with :func:`torchprim.data.signals.segment`: a dict
            of its keyword arguments (``threshold``, ``channels``, ``low``, ``min_duration``, ...).
        dtype: of the values, ``torch.float32`` or ``torch.float64``; times are always float64 seconds.

    Returns:
        :class:`Demonstrations` with one demo ``(T, C)`` (or one per movement with ``segment``), times
        ``(T,)`` float64 absolute seconds, channels and units as described above.  Metadata per demo:
        ``source`` (the path), ``format`` (``"ros1"`` / ``"ros2"``), ``topics``, ``msgtypes``
        (topic -> type), ``stamps`` (source -> ``"header"`` / ``"receive"``, the clock actually used;
        a TF source is keyed ``"<topic>:<child frame>"``), ``reference`` (a topic, or ``None`` with
        ``rate``), ``rate``, ``cut`` (``(n_start, n_end)``: reference samples dropped at each end,
        outside the span every topic covers), ``span`` (``(t_first, t_last)`` s of the time base),
        ``t_start`` (s), ``sources`` (per source: topic, type, its channels and e.g. joints / frames).
        With ``segment``, also ``segment`` (the movement's index), ``n_segments``, ``t_start`` /
        ``t_end`` of the movement, ``samples`` (``(start, end)`` indices in the whole recording, end
        exclusive), ``dropped`` (``(t_start, t_end)`` of each candidate dropped as too short) and
        ``segment_options``.

    Raises:
        ImportError: ``rosbags`` is not installed (``pip install rosbags``).
        FileNotFoundError: no such path.
        ValueError: naming the file: not a bag, a topic not in the bag (the bag's topics and types are
            listed), an unsupported type, a bad option, a JointState whose joint names change,
            decreasing / duplicate stamps, NaN/inf values, a topic with < 2 messages, topics that do not
            overlap in time.
        TypeError: options of the wrong type.
    """
    AnyReader, AnyReaderError = _import_rosbags()
    p = _bag_path(path)
    src = str(p)
    topics = _as_list(topics, "topics")
    if not topics:
        raise ValueError("topics: name at least one topic to read")
    if len(set(topics)) != len(topics):
        raise ValueError(f"topics: duplicates in {topics}")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float32 or torch.float64; given {dtype}")
    if rate is not None:
        if reference is not None:
            raise ValueError("give reference= (a topic's stamps) or rate= (a uniform grid), not both")
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
            raise ValueError(f"rate must be a finite number of Hz > 0; given {rate!r}")
    if reference is not None and reference not in topics:
        raise ValueError(f"reference {reference!r} is not one of the topics read {topics}")
    if fields is not None and not isinstance(fields, Mapping):
        raise TypeError(f"fields must be a mapping topic -> [field, ...], e.g. {{'/joint_states': ['position', "
                        f"'velocity']}}; given {fields!r}")
    fields_of = _per_topic(fields, topics, "fields", ())
    # frames given as one frame / list (not a mapping) applies to the TF topics only (known once the bag is open)
    frames_of = _per_topic(frames, topics, "frames", ()) if isinstance(frames, Mapping) else {}
    if frames is not None and not isinstance(frames, Mapping) and not isinstance(frames, (str, list, tuple)):
        raise TypeError(f"frames must be a child frame, a list of them, or a mapping topic -> frame(s); "
                        f"given {frames!r}")
    if segment is not None:
        _check_segment(segment)
    stamp_of = _per_topic(stamp, topics, "stamp", (str,))
    for t, s in stamp_of.items():
        if s not in ("header", "receive"):
            raise ValueError(f"stamp for {t} must be 'header' or 'receive'; given {s!r}")

    try:
        reader = AnyReader([p])
        reader.open()
    except AnyReaderError as e:
        if "no type definitions" not in str(e):
            raise ValueError(f"{src}: cannot read the bag: {e}") from e
        # a bag written without message definitions (old ROS 2 bags): ROS 2 Humble's standard types
        from rosbags.typesys import Stores, get_typestore
        try:
            reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except AnyReaderError as e2:
            raise ValueError(f"{src}: cannot read the bag: {e2}") from e2
    try:
        fmt = "ros2" if reader.is2 else "ros1"
        available = {name: info.msgtype for name, info in reader.topics.items()}
        listing = ", ".join(f"{k} ({v})" for k, v in sorted(available.items())) or "no topics"
        missing = [t for t in topics if t not in available]
        if missing:
            raise ValueError(f"{src}: topic{'s' if len(missing) > 1 else ''} {missing} not in the bag; "
                             f"it has {listing}")
        collectors: Dict[str, _Collector] = {}
        for t in topics:
            mt = available[t]
            if mt not in _FIELDS:
                raise ValueError(f"{src}: {t} has type {mt}, which read_bag does not read; supported types are "
                                 f"{list(SUPPORTED_TYPES)}")
            if frames is not None and not isinstance(frames, Mapping) and mt in _TF:
                frames_of[t] = frames
            if t in frames_of and mt not in _TF:
                raise ValueError(f"frames: {t} is a {mt}, not a TFMessage topic")
            f = _fields_for(t, mt, fields_of.get(t))
            if mt == _JOINT_STATE:
                collectors[t] = _JointStateCollector(src, t, mt, f)
            elif mt in _TF:
                fr = frames_of.get(t)
                collectors[t] = _TFCollector(src, t, mt, f, None if fr is None else _as_list(fr, f"frames['{t}']"))
            else:
                collectors[t] = _StampedCollector(src, t, mt, f)
        conns = [c for c in reader.connections if c.topic in collectors]
        try:
            for conn, t_ns, raw in reader.messages(connections=conns):
                collectors[conn.topic].add(reader.deserialize(raw, conn.msgtype), int(t_ns))
        except AnyReaderError as e:
            raise ValueError(f"{src}: cannot decode a message: {e}") from e
    finally:
        reader.close()

    streams: List[_Stream] = []
    notes: List[str] = []
    for t in topics:
        got = collectors[t].streams()
        if not got:
            raise ValueError(f"{src}: {t} ({available[t]}) has no messages")
        for s in got:
            _finish(s, src, stamp_of.get(t, "header"), notes)
        streams += got
    for n in notes:
        warnings.warn(n, UserWarning, stacklevel=2)
    _channel_names(streams)

    # one time base: relative float64 seconds from the earliest stamp keep the interpolation weights exact
    origin = min(int(s.ns[0]) for s in streams)
    rel = [(s.ns - origin).astype(np.float64) * 1e-9 for s in streams]
    lo, hi = max(r[0] for r in rel), min(r[-1] for r in rel)
    if lo >= hi:
        spans = ", ".join(f"{s.topic} [{float(_seconds(s.ns[:1])[0])!r}, {float(_seconds(s.ns[-1:])[0])!r}] s"
                          for s in streams)
        raise ValueError(f"{src}: the topics do not overlap in time ({spans}); nothing can be put on one time base")
    if rate is None:
        ref_topic = reference if reference is not None else topics[0]
        r = next(i for i, s in enumerate(streams) if s.topic == ref_topic)
        inside = (rel[r] >= lo) & (rel[r] <= hi)  # (T_ref,) the reference samples every topic covers
        # the span is an interval, so the dropped samples are a run at each end
        cut = (int(np.argmax(inside)), int(np.argmax(inside[::-1]))) if inside.any() else (len(inside), 0)
        grid = rel[r][inside]
        times = _seconds(streams[r].ns[inside])
        if grid.shape[0] < 2:
            raise ValueError(f"{src}: only {grid.shape[0]} sample of {ref_topic} lies in the span every topic "
                             f"covers ({lo!r} s to {hi!r} s after the first stamp)")
    else:
        ref_topic, r = None, None
        n = int(math.floor((hi - lo) * rate * (1 + 1e-12))) + 1  # the 1e-12 keeps an exact last grid point
        grid = np.minimum(lo + np.arange(n, dtype=np.float64) / rate, hi)
        cut = (0, 0)
        times = _seconds(np.array([origin], dtype=np.int64))[0] + grid
        if n < 2:
            raise ValueError(f"{src}: the common span of the topics ({hi - lo!r} s) holds < 2 samples at {rate} Hz")
    close = np.flatnonzero(np.diff(times) <= 0)
    if close.size:  # distinct stamps (or grid points) < ~0.24 us apart at a ~1.7e9 s epoch
        k = int(close[0])
        raise ValueError(f"{src}: time-base samples {k} and {k + 1} are closer than float64 seconds resolve "
                         f"at this epoch ({times[k]!r} s); use a lower rate= or another reference")
    cols = []
    for i, (s, ri) in enumerate(zip(streams, rel)):
        if i == r:
            cols.append(s.values[inside])
        else:
            cols.append(_interp(ri, s.values, grid, s.quats))
    values = np.concatenate(cols, axis=1)  # (T, C)
    channels = [n for s in streams for n in s.names]
    units = [u for s in streams for u in s.units]
    meta = {
        "source": src,
        "format": fmt,
        "topics": list(topics),
        "msgtypes": {t: available[t] for t in topics},
        "stamps": {s.topic if "child_frame_id" not in s.info else f"{s.topic}:{s.info['child_frame_id']}": s.stamp
                   for s in streams},
        "reference": ref_topic,
        "rate": rate,
        "cut": cut,
        "span": (float(times[0]), float(times[-1])),
        "t_start": float(times[0]),
        "sources": [dict(topic=s.topic, msgtype=s.msgtype, channels=list(s.names), **s.info) for s in streams],
    }
    demos = Demonstrations([torch.as_tensor(values, dtype=dtype)], [torch.as_tensor(times, dtype=torch.float64)],
                           channels=channels, units=units, metadata=[meta])
    if segment is not None:
        demos = _segment(demos, segment, src)
    return demos


_SEGMENT_KEYS = ("threshold", "channels", "velocity", "low", "min_duration", "min_gap", "window")


def _check_segment(options) -> None:
    """Check ``segment=`` before a (possibly long) bag is read."""
    if not isinstance(options, Mapping):
        raise TypeError(f"segment must be a dict of keyword arguments (threshold=..., channels=[...], ...); "
                        f"given {options!r}")
    unknown = [k for k in options if k not in _SEGMENT_KEYS]
    if unknown:
        raise ValueError(f"segment: unknown options {unknown}; valid ones are {list(_SEGMENT_KEYS)}")
    if "threshold" not in options:
        raise ValueError("segment needs threshold= (the speed that starts a movement, channel units per second)")
    if (options.get("channels") is None) == (options.get("velocity") is None):
        # a default over every channel would add rad, N and m into one speed
        raise ValueError("segment needs exactly one of channels=[...] (positions whose filtered speed is "
                         "thresholded) or velocity=[...] (velocity channels, e.g. ['*_vel'])")


def _segment(demos: Demonstrations, options: Mapping, src: str) -> Demonstrations:
    """One demo per movement found by :func:`torchprim.data.signals.segment` in the single recording."""
    opts = dict(options)
    chans, vel = opts.pop("channels", None), opts.pop("velocity", None)
    times, values, meta = demos[0]
    try:
        picked = values[:, demos.channel_index(chans if vel is None else vel)]
        if vel is None:
            seg = signals.segment(picked, times, **opts)
        else:
            seg = signals.segment(None, times, velocity=picked, **opts)
    except ValueError as e:  # name the file, as every other error here does
        raise ValueError(f"{src}: segment: {e}") from e
    t = times.cpu().numpy()
    kept = [(a, b) for a, b in seg.segments if b - a >= 2]  # a demonstration needs >= 2 samples
    dropped = list(seg.dropped) + [(a, b) for a, b in seg.segments if b - a < 2]
    dropped_t = [(float(t[a]), float(t[b - 1])) for a, b in sorted(dropped)]
    if dropped_t:
        t0 = float(t[0])
        where = ", ".join(f"{a - t0:.3f}-{b - t0:.3f} s" for a, b in dropped_t[:5]) + (", ..." if len(dropped_t) > 5 else "")
        warnings.warn(f"{src}: dropped {len(dropped_t)} candidate movement(s) shorter than min_duration or of a "
                      f"single sample (at {where} into the recording); metadata['dropped'] lists their absolute "
                      "times", UserWarning, stacklevel=3)
    if not kept:
        peak = float(seg.speed.max())
        raise ValueError(f"{src}: no movement found (peak speed {peak:.4g} against threshold {opts['threshold']!r}"
                         f"{'; ' + str(len(dropped_t)) + ' candidates were too short' if dropped_t else ''})")
    vals, tims, metas = [], [], []
    for i, (a, b) in enumerate(kept):
        vals.append(values[a:b].clone())
        tims.append(times[a:b].clone())
        metas.append({**meta, "segment": i, "n_segments": len(kept), "t_start": float(t[a]),
                      "t_end": float(t[b - 1]), "samples": (int(a), int(b)), "dropped": list(dropped_t),
                      "segment_options": dict(options)})
    return Demonstrations(vals, tims, channels=demos.channels, units=demos.units, metadata=metas)
