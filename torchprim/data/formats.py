"""File formats of recorded demonstrations: :func:`load`, :func:`save` and the per-format readers/writers.

Every reader returns a :class:`~torchprim.data.Demonstrations` whose ``metadata[i]["source"]`` is the
file demo ``i`` was read from, so that every later error names that file.  Every writer writes
atomically (:func:`torchprim.outputs.atomic_write_bytes`) and refuses to replace an existing file
unless ``overwrite=True`` (``FileExistsError`` naming the path).  A bad file is a ``ValueError``
naming the file and what is wrong with it (the line, and the column, for a CSV); nothing is dropped
silently (``drop_nan=True`` drops non-finite rows, warns with a :class:`DroppedRowsWarning` and
records them in ``metadata["dropped_rows"]``).

Formats (the ``format=`` names; otherwise the suffix, or a folder's contents, picks one):

* ``csv`` (``*.csv``): a header row naming the columns, units in brackets (``q0 [rad]``,
  ``fx (N)``); a time column (one named ``t``, ``time``, ``timestamp``, ``stamp`` or ``time_s``, or
  ``time_column=``, or a sample period ``dt=``); optionally a ``demo`` column: one long file of
  several demos, each a contiguous block of rows.
* ``csv_folder`` (a folder): every ``*.csv`` in it, in natural name order (``d2`` before ``d10``),
  one or more demos per file, the same channels in every file.
* ``npz`` (``*.npz``): torchprim's layout (below), or the simulator's
  :class:`~torchprim.sim.Dataset` (detected; ``fields=`` picks its channels).
* ``pt`` (``*.pt``, ``*.pth``): the same two layouts through ``torch.save``, loaded with
  ``weights_only=True`` (tensors, lists and strings only: no code runs on load).
* ``mat`` (``*.mat``, read only): the LASA handwriting layout, a cell (or struct) array ``demos``
  of structs ``pos (2, T)`` mm, ``t (1, T)`` s, ``vel``, ``acc``, ``dt``.
* ``rosbag`` (``*.bag``, ``*.db3``, ``*.mcap``, a folder holding ``metadata.yaml``; read only):
  delegated to :func:`torchprim.data.rosbag.read_bag`.

torchprim's own layout (``npz`` / ``pt``): ``times/{i}`` ``(T_i,)`` float64 and ``values/{i}``
``(T_i, C)`` in the set's dtype (float32 stays float32), and a JSON header (format name, version,
``channels``, ``units``, per-demo ``metadata``).  Metadata must be JSON-able (tensors and NumPy arrays
become lists, tuples lists); a round trip gives back the same values, times, channels, units and
metadata, except that ``"source"`` names the file read.  CSV files hold the values (written with
the shortest repr that reads back to the same float64), times, channels and units; of the metadata
only the ``demo`` id (long files) survives.
"""

from __future__ import annotations

import csv
import fnmatch
import inspect
import io
import json
import math
import numbers
import os
import re
import secrets
import shutil
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .._checks import validating
from ..outputs import atomic_write_bytes, atomic_write_text
from .demonstrations import Demonstrations

__all__ = [
    # entry points
    "load",
    "save",
    "FORMATS",
    # readers
    "read_csv",
    "read_csv_folder",
    "read_npz",
    "read_pt",
    "read_lasa_mat",
    "from_sim_dataset",
    # writers
    "write_csv",
    "write_csv_folder",
    "write_npz",
    "write_pt",
    # reporting
    "DroppedRowsWarning",
]

FORMATS: Dict[str, str] = {
    "csv": ".csv file (one demo, or several with a 'demo' column)",
    "csv_folder": "a folder of .csv files (one or more demos per file)",
    "npz": ".npz (torchprim's layout, or the simulator's Dataset)",
    "pt": ".pt / .pth (torchprim's layout, or the simulator's Dataset)",
    "mat": ".mat in the LASA handwriting layout (read only)",
    "rosbag": ".bag / .db3 / .mcap file or ROS 2 bag folder (read only; torchprim.data.rosbag)",
}
"""The format names ``load`` / ``save`` take as ``format=``, with what each one is."""

WRITABLE = ("csv", "csv_folder", "npz", "pt")

TIME_COLUMNS = ("t", "time", "timestamp", "stamp", "time_s")
"""Header names (case-insensitive, units stripped) taken for the time column when none is named."""

# seconds per unit of a time column's header unit ("t [ms]"); anything else is refused, because a
# wrong guess would silently rescale every duration and speed
_TIME_UNITS = {"": 1.0, "s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
               "ms": 1e-3, "us": 1e-6, "\u00b5s": 1e-6, "\u03bcs": 1e-6, "ns": 1e-9, "min": 60.0}

# the simulator's recorded fields (torchprim.sim.env) and their SI units; unknown fields get ""
_SIM_UNITS: Dict[str, Union[str, Tuple[str, ...]]] = {
    "t": "s", "q": "rad", "qd": "rad/s", "qdd": "rad/s^2", "tau": "N m", "q_master": "rad", "r_obs": "N m",
    "ee_pos": "m", "intent": "m", "ee_quat": "", "hand_force": "N", "contact": "N", "f_obs": "N",
    "ft": ("N", "N", "N", "N m", "N m", "N m"),  # [f (3), torque (3)], see sim.models.ft_wrench
}

_LAYOUT = "torchprim.demonstrations"
_VERSION = 1
_AUTO = "auto"
_MAX_SECONDS = 1e12  # ~31,700 years: a larger "seconds" stamp is a ns / us / ms stamp with no unit


class DroppedRowsWarning(UserWarning):
    """Rows with NaN / inf values were dropped from a file because ``drop_nan=True`` was given."""


PathLike = Union[str, "os.PathLike[str]"]


# ---------------------------------------------------------------------------------------------- helpers


def _list(idx, limit: int = 8) -> str:
    """``"[3, 7, 9, ...] (12 in all)"``: how an error names rows or lines."""
    idx = [int(k) for k in idx]
    head = ", ".join(str(k) for k in idx[:limit])
    return f"[{head}{', ...' if len(idx) > limit else ''}] ({len(idx)} in all)"


def _out_dtype(dtype, default: Optional[torch.dtype]) -> Optional[torch.dtype]:
    if dtype is None:
        return default
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be torch.float32 or torch.float64; given {dtype!r}")
    return dtype


def _match_channels(names: Sequence[str], wanted, where: str) -> List[int]:
    """Indices of ``wanted`` (names or shell patterns, in the order given) among ``names``."""
    if isinstance(wanted, str):
        wanted = [wanted]
    out: List[int] = []
    for w in wanted:
        if not isinstance(w, str):
            raise TypeError(f"channels must be names (strings); given {w!r}")
        hits = [names.index(w)] if w in names else [k for k, n in enumerate(names) if fnmatch.fnmatchcase(n, w)]
        if not hits:
            raise ValueError(f"{where}: no channel matches {w!r}; channels are {list(names)}")
        out.extend(k for k in hits if k not in out)
    return out


def _clean(t: np.ndarray, v: np.ndarray, rows: np.ndarray, names: Sequence[str], *, where: str, label: str,
           drop_nan: bool, time_name: Optional[str] = None) -> Tuple[np.ndarray, np.ndarray, List[int]]:
    """Refuse (or, with ``drop_nan``, drop) non-finite rows, then refuse unordered stamps (refusing
    either is a value check: with validation off the rows and stamps are kept as they are).

    ``t (N,)``, ``v (N, C)``, ``rows (N,)`` the file's line numbers (``label="line"``) or sample
    indices (``label="sample"``) that the messages name.  Returns ``(t, v, dropped)``.
    """
    bad_v = ~np.isfinite(v)
    bad = bad_v.any(1) | ~np.isfinite(t)
    dropped: List[int] = []
    if bad.any() and (drop_nan or validating()):  # dropping is asked for; refusing is a value check
        cols = [names[k] for k in np.flatnonzero(bad_v.any(0))]
        if time_name is not None and not np.isfinite(t).all():
            cols = [time_name] + cols
        if not drop_nan:
            raise ValueError(
                f"{where}: NaN/inf{' (or empty)' if label == 'line' else ''} values on {label}s {_list(rows[bad])}, "
                f"in columns {cols}; "
                f"pass drop_nan=True to drop these rows"
            )
        dropped = [int(r) for r in rows[bad]]
        keep = ~bad
        t, v, rows = t[keep], v[keep], rows[keep]
    if t.shape[0] == 0:
        raise ValueError(f"{where}: no samples left" + (" after dropping the NaN/inf rows" if dropped else ""))
    if t.shape[0] == 1:  # named here by its line / demo id (the container would name only its index)
        raise ValueError(f"{where} has 1 sample ({label} {int(rows[0])}); a demonstration needs >= 2")
    step = np.diff(t)
    if validating() and (step <= 0).any():
        k = int(np.flatnonzero(step <= 0)[0])
        kind = "duplicate" if step[k] == 0 else "non-monotonic (decreasing)"
        raise ValueError(
            f"{where}: timestamps must be strictly increasing; {kind} stamps on {label}s {int(rows[k])} and "
            f"{int(rows[k + 1])} ({float(t[k])!r} s, {float(t[k + 1])!r} s)"
        )
    return t, v, dropped


def _report_dropped(source: str, dropped: Sequence[List[int]], label: str) -> None:
    n = sum(len(d) for d in dropped)
    if n:
        rows = [r for d in dropped for r in d]
        warnings.warn(f"{source}: dropped {n} rows with NaN/inf values ({label}s {_list(rows)}) because "
                      f"drop_nan=True", DroppedRowsWarning, stacklevel=3)


def _build(times: List[np.ndarray], values: List[np.ndarray], channels: Sequence[str], units: Mapping[str, str],
           metadata: List[dict], source: Path, dtype: Optional[torch.dtype]) -> Demonstrations:
    """The set, with any remaining complaint of the container made to name the file."""
    vals = [torch.from_numpy(np.ascontiguousarray(v)) for v in values]
    if dtype is not None:
        vals = [v.to(dtype) for v in vals]
    ts = [torch.from_numpy(np.ascontiguousarray(t, dtype=np.float64)) for t in times]
    try:
        return Demonstrations(vals, ts, channels=list(channels), units=dict(units), metadata=metadata)
    except ValueError as e:
        if str(source) in str(e):
            raise
        raise ValueError(f"{source}: {e}") from None


def _check_dt(dt) -> float:
    if isinstance(dt, bool) or not isinstance(dt, numbers.Real) or not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a number > 0 (seconds); given {dt!r}")
    return float(dt)


def _check_exists(path: Path, overwrite: bool) -> None:
    if path.is_dir():
        raise ValueError(f"{path} is a folder; give a file path to write")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")


def _json_default(o):
    if torch.is_tensor(o):
        return o.detach().cpu().tolist()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} {o!r} is not JSON-serialisable")


def _metadata_json(demos: Demonstrations) -> List[Any]:
    """Per-demo metadata normalised through JSON (checked before any byte is written)."""
    out = []
    for i, m in enumerate(demos.metadata):
        try:
            out.append(json.loads(json.dumps(m, default=_json_default)))
        except (TypeError, ValueError) as e:
            raise ValueError(f"metadata of demo {i} cannot be saved: {e}; keep metadata to numbers, strings, "
                             f"lists, dicts, arrays and tensors") from None
    return out


def _check_demos(demos) -> Demonstrations:
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"save takes a Demonstrations; given a {type(demos).__name__}")
    return demos


def _decode(raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")  # Excel and others start with a BOM
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # never fails; non-ASCII cells are then reported as such


# ---------------------------------------------------------------------------------------------- CSV

_UNIT_RE = re.compile(r"^(?P<a>.*?\S)\s*\[(?P<ua>[^\[\]]*)\]\s*$|^(?P<b>.*?\S)\s+\((?P<ub>[^()]*)\)\s*$")


def _split_unit(cell: str) -> Tuple[str, str]:
    """``"q0 [rad]" -> ("q0", "rad")``, ``"fx (N)" -> ("fx", "N")``; ``(unit)`` needs a space before it
    so that names such as ``f(t)`` stay whole."""
    cell = cell.strip()
    m = _UNIT_RE.match(cell)
    if m is None:
        return cell, ""
    if m.group("a") is not None:
        return m.group("a"), m.group("ua").strip()
    return m.group("b"), m.group("ub").strip()


def _header_cell(name: str, unit: str) -> str:
    """The inverse of :func:`_split_unit`, so that names and units read back exactly."""
    if not name or name != name.strip():
        raise ValueError(f"channel name {name!r} cannot be written to a CSV header (empty or padded with spaces)")
    if unit != unit.strip():
        raise ValueError(f"unit {unit!r} of channel {name!r} is padded with spaces; it would not read back")
    if not unit:
        # a name that itself ends in a bracket would read back as a unit: write an explicit empty one
        return f"{name} []" if _split_unit(name) != (name, "") else name
    if "[" not in unit and "]" not in unit:
        return f"{name} [{unit}]"
    if "(" not in unit and ")" not in unit:
        return f"{name} ({unit})"
    raise ValueError(f"unit {unit!r} of channel {name!r} holds both kinds of brackets; it cannot be written to a header")


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _find_header(raw: bytes) -> Tuple[int, int]:
    """``(line number, byte offset of the next line)`` of the header: the first line that is neither
    blank nor a ``#`` comment."""
    pos, line = 0, 1
    if raw.startswith(b"\xef\xbb\xbf"):
        pos = 3
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        text = raw[pos:end].strip()
        if text and not text.startswith(b"#"):
            return line, end + 1
        pos, line = end + 1, line + 1
    return 0, len(raw)


def _fast_rows(body: bytes, n_cols: int, delimiter: str) -> Optional[np.ndarray]:
    """Offsets (0-based, from the first line after the header) of the data lines, when every
    non-blank line has ``n_cols`` cells; ``None`` otherwise (the slow reader then names the line).

    Counts delimiters per line on the raw bytes (vectorised): loadtxt's ``usecols`` would hide a row
    with too many cells.  Only valid without quotes and comments, which the caller checks.
    """
    buf = np.frombuffer(body, np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], nl + 1))
    ends = np.concatenate((nl, [buf.size]))
    nonempty = ends > starts
    cr = np.zeros(ends.shape, bool)
    cr[nonempty] = buf[ends[nonempty] - 1] == 13  # "\r\n" line ends
    ends = ends - cr
    data = ends > starts
    d = np.flatnonzero(buf == ord(delimiter))
    counts = np.searchsorted(d, ends) - np.searchsorted(d, starts)
    if (counts[data] != n_cols - 1).any():
        return None
    return np.flatnonzero(data)


def _floats(col: List[str], lines: np.ndarray, j: int, name: str, path: Path) -> np.ndarray:
    """One column's cells as float64; empty cells are NaN (missing); anything else non-numeric is an
    error naming the line and the column."""
    try:
        return np.asarray(col, dtype=np.float64)
    except ValueError:
        pass
    out = np.empty(len(col))
    for k, s in enumerate(col):
        try:
            out[k] = float(s)
        except ValueError:
            if s.strip():
                raise ValueError(f"{path}: line {int(lines[k])}, column {j + 1} ({name!r}): {s!r} is not a number") from None
            out[k] = np.nan
    return out


def _slow_table(path: Path, raw: bytes, n_cols: int, header_line: int, cols: List[int], names: List[str],
                id_col: Optional[int], delimiter: str):
    """The reference reader (csv module): handles quotes, comments and empty cells and names the
    line of a ragged row and the line / column of a non-numeric cell."""
    reader = csv.reader(io.StringIO(_decode(raw), newline=""), delimiter=delimiter)
    rows, lines = [], []
    for row in reader:
        ln = reader.line_num
        if ln <= header_line:
            continue
        if not row or (len(row) == 1 and not row[0].strip()) or row[0].lstrip().startswith("#"):
            continue  # blank or comment line
        if len(row) != n_cols:
            raise ValueError(f"{path}: line {ln} has {len(row)} cells where the header (line {header_line}) has "
                             f"{n_cols}: a ragged row")
        rows.append(row)
        lines.append(ln)
    if not rows:
        raise ValueError(f"{path}: the header (line {header_line}) is followed by no data rows")
    lines = np.asarray(lines, dtype=np.int64)
    data = np.stack([_floats([r[j] for r in rows], lines, j, names[j], path) for j in cols], 1) if cols \
        else np.empty((len(rows), 0))
    ids = None if id_col is None else np.asarray([r[id_col].strip() for r in rows])
    return data, ids, lines


def _table(path: Path, raw: bytes, n_cols: int, header_line: int, body_start: int, cols: List[int],
           names: List[str], id_col: Optional[int], delimiter: str):
    """``(data (N, len(cols)) float64, ids (N,) or None, lines (N,) int)`` of a CSV's data rows.

    The fast path (``np.loadtxt`` on the plain numeric files of loggers) takes ~1 s per 1e6 cells;
    anything it refuses goes to :func:`_slow_table`, the reference, which names the problem.
    """
    body = raw[body_start:]
    # the byte-level row check below needs a one-byte delimiter that loadtxt splits on exactly
    if delimiter in ",;\t|" and b'"' not in body and b"#" not in body:
        offsets = _fast_rows(body, n_cols, delimiter)
        if offsets is not None and offsets.size:
            kw = dict(delimiter=delimiter, skiprows=header_line, ndmin=2, comments=None, quotechar=None,
                      encoding="utf-8")
            try:
                use = cols + ([id_col] if id_col is not None else [])
                both = np.loadtxt(path, usecols=use, dtype=np.float64, **kw) if use else np.empty((offsets.size, 0))
                if both.shape[0] == offsets.size:
                    ids = None
                    if id_col is not None:
                        ids = both[:, -1]
                        if not np.isfinite(ids).all():
                            raise ValueError("non-finite demo ids")  # "nan" / "inf": read them as strings below
                        ids = ids.astype(np.int64).astype(str) if (ids == np.round(ids)).all() else ids.astype(str)
                    return both[:, : len(cols)], ids, header_line + 1 + offsets
            except ValueError:
                if id_col is not None:  # string demo ids ("subject3"): the numbers still take the fast path
                    try:
                        data = np.loadtxt(path, usecols=cols, dtype=np.float64, **kw) if cols \
                            else np.empty((offsets.size, 0))
                        ids = np.char.strip(np.loadtxt(path, usecols=[id_col], dtype=str, **kw)[:, 0])
                        if data.shape[0] == offsets.size == ids.shape[0]:
                            return data, ids, header_line + 1 + offsets
                    except ValueError:
                        pass
    return _slow_table(path, raw, n_cols, header_line, cols, names, id_col, delimiter)


def _demo_groups(ids: np.ndarray, lines: np.ndarray, path: Path, column: str) -> List[Tuple[str, np.ndarray]]:
    """``[(id, row indices)]`` in order of appearance; every demo must be one contiguous block."""
    empty = np.char.str_len(ids) == 0
    if empty.any():
        raise ValueError(f"{path}: empty {column!r} (demo id) cells on lines {_list(lines[empty])}")
    change = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    starts = np.concatenate(([0], change))
    stops = np.concatenate((change, [ids.size]))
    seen: Dict[str, int] = {}
    out = []
    for a, b in zip(starts, stops):
        key = str(ids[a])
        if key in seen:
            first = out[seen[key]][1]
            raise ValueError(
                f"{path}: demo {key!r} (column {column!r}) appears on lines {int(lines[first[0]])}-{int(lines[first[-1]])} "
                f"and again from line {int(lines[a])}; the rows of a demo must be contiguous"
            )
        seen[key] = len(out)
        out.append((key, np.arange(a, b)))
    return out


def _demo_id(key: str):
    return int(key) if re.fullmatch(r"[+-]?\d+", key) else key


def _read_csv_parts(path: Path, *, time_column, dt, time_unit, demo_column, channels, delimiter, drop_nan):
    """Parse one CSV into per-demo numpy parts: ``(times, values, metadata, names, units, dropped)``."""
    if not isinstance(delimiter, str) or len(delimiter) != 1 or delimiter in "\"\r\n#":
        raise ValueError(f"delimiter must be one character (not a quote, newline or '#'); given {delimiter!r}")
    raw = path.read_bytes()
    header_line, body_start = _find_header(raw)
    if header_line == 0:
        raise ValueError(f"{path} is empty: a CSV needs a header row naming its columns, then data rows")
    head = _decode(raw[:body_start]).split("\n")[header_line - 1].rstrip("\r")
    cells = [c.strip() for c in next(csv.reader([head], delimiter=delimiter))]
    if delimiter == "," and len(cells) == 1:
        for alt in (";", "\t"):
            if alt in cells[0]:
                raise ValueError(f"{path}: the header (line {header_line}) has one column and holds {alt!r}; "
                                 f"pass delimiter={alt!r} if the file is {alt!r}-separated")
    if any(cells) and all(_is_number(c) for c in cells if c):
        raise ValueError(f"{path}: the first line ({head[:60]!r}) looks like data, not a header; a CSV needs a "
                         f"header row naming its columns")
    parsed = [_split_unit(c) for c in cells]
    names = [n for n, _ in parsed]
    units = [u for _, u in parsed]
    n_cols = len(cells)

    def col_of(name: str, what: str) -> int:
        if name not in names:
            raise ValueError(f"{path}: no {what} {name!r}; the header has {names}")
        return names.index(name)

    # the demo column
    if demo_column == _AUTO:
        id_col = names.index("demo") if "demo" in names else None
    elif demo_column is None:
        id_col = None
    else:
        id_col = col_of(demo_column, "demo column")
    # the time column
    if time_column == _AUTO:
        hits = [k for k, n in enumerate(names) if n.lower() in TIME_COLUMNS and k != id_col]
        if dt is not None:
            if hits:
                raise ValueError(f"{path}: dt={dt!r} given, but the file has a time column {names[hits[0]]!r}; use "
                                 f"its stamps (drop dt) or pass time_column=None to ignore it")
            t_col = None
        elif len(hits) > 1:
            raise ValueError(f"{path}: several columns could be the time: {[names[k] for k in hits]}; choose one "
                             f"with time_column=")
        elif not hits:
            raise ValueError(f"{path}: no time column: none of the header's columns {names} is named one of "
                             f"{list(TIME_COLUMNS)}; name it with time_column='...' or give the sample period dt=")
        else:
            t_col = hits[0]
    elif time_column is None:
        if dt is None:
            raise ValueError(f"{path}: time_column=None needs the sample period dt=")
        t_col = None
    else:
        if dt is not None:
            raise ValueError(f"{path}: give time_column or dt, not both")
        t_col = col_of(time_column, "time column")
    if dt is not None:
        _check_dt(dt)
    # the channels: every other column unless chosen
    if channels is None:
        ch_cols = [k for k in range(n_cols) if k not in (t_col, id_col)]
    else:
        ch_cols = _match_channels(names, channels, str(path))
    if not ch_cols:
        raise ValueError(f"{path}: no channel columns besides the time / demo columns; the header has {names}")
    empty = [k + 1 for k in ch_cols if not names[k]]
    if empty:
        raise ValueError(f"{path}: header cells {empty} (1-based columns) are empty; name every column, or choose "
                         f"the channels with channels=[...]")
    ch_names = [names[k] for k in ch_cols]
    dup = sorted({n for n in ch_names if ch_names.count(n) > 1})
    if dup:
        raise ValueError(f"{path}: the header names columns {dup} more than once")
    # seconds per unit of the time column
    scale = 1.0
    t_name = names[t_col] if t_col is not None else None
    if t_col is not None:
        unit = time_unit if time_unit is not None else units[t_col]
        if unit not in _TIME_UNITS:
            raise ValueError(f"{path}: time column {cells[t_col]!r} has unit {unit!r}; known time units are "
                             f"{sorted(u for u in _TIME_UNITS if u)} (or pass time_unit=)")
        scale = _TIME_UNITS[unit]

    cols = ([t_col] if t_col is not None else []) + ch_cols
    data, ids, lines = _table(path, raw, n_cols, header_line, body_start, cols, names, id_col, delimiter)
    if t_col is not None:
        t_all = data[:, 0] * scale
        vals = data[:, 1:]
        if scale == 1.0 and time_unit is None and not units[t_col]:
            big = np.abs(t_all[np.isfinite(t_all)])
            if big.size and big.max() > _MAX_SECONDS:
                raise ValueError(
                    f"{path}: time column {t_name!r} holds values up to {big.max():.4g}, too large for seconds; it "
                    f"is likely in ns, us or ms: give its unit in the header ('{t_name} [ns]') or pass time_unit='ns'"
                )
    else:
        t_all, vals = None, data
    groups = [(None, np.arange(data.shape[0]))] if ids is None else _demo_groups(ids, lines, path, names[id_col])
    times, values, meta, dropped = [], [], [], []
    for key, rows in groups:
        where = str(path) if key is None else f"{path}, demo {key!r}"
        t = t_all[rows] if t_all is not None else np.arange(rows.size) * float(dt)
        t, v, dr = _clean(t, vals[rows], lines[rows], ch_names, where=where, label="line", drop_nan=drop_nan,
                          time_name=t_name)
        m: Dict[str, Any] = {"source": str(path)}
        if key is not None:
            m["demo"] = _demo_id(key)
        if drop_nan:
            m["dropped_rows"] = dr
        times.append(t)
        values.append(v)
        meta.append(m)
        dropped.append(dr)
    return times, values, meta, ch_names, {n: units[k] for n, k in zip(ch_names, ch_cols)}, dropped


def read_csv(path: PathLike, *, time_column: Optional[str] = _AUTO, dt: Optional[float] = None,
             time_unit: Optional[str] = None, demo_column: Optional[str] = _AUTO,
             channels: Optional[Sequence[str]] = None, delimiter: str = ",", drop_nan: bool = False,
             dtype: Optional[torch.dtype] = None) -> Demonstrations:
    """Read one CSV file: one demo, or several with a demo column.

    The first line that is neither blank nor a ``#`` comment is the header; its cells name the
    columns, with units in brackets (``q0 [rad]``, ``fx (N)``).  Empty cells are missing values
    (NaN); other non-numeric cells are errors.

    Args:
        path: the file.
        time_column: the time column's name; ``"auto"`` takes the one column named one of
            :data:`TIME_COLUMNS` (case-insensitive); ``None``: no time column (give ``dt``).
        dt: sample period (s) for a file without a time column: ``t = k dt`` in each demo.
        time_unit: unit of the time column (``"s"``, ``"ms"``, ``"us"``, ``"ns"``), overriding the
            header's; stamps are converted to seconds.
        demo_column: the column of demo ids (each demo a contiguous block of rows);
            ``"auto"`` takes a column named ``demo`` if there is one; ``None``: one demo.
        channels: names or shell patterns (``"q*"``) of the columns to keep, in that order
            (default: every column but the time and demo columns).
        delimiter: the cell separator.
        drop_nan: drop rows with NaN / inf / empty cells in the kept columns (a
            :class:`DroppedRowsWarning` names the file and the count; ``metadata[i]["dropped_rows"]``
            lists their line numbers) instead of refusing the file.
        dtype: values' dtype (default float64); times are float64 seconds always.

    Returns:
        :class:`Demonstrations` of ``B`` demos, values ``(T_i, C)``, times ``(T_i,)``;
        ``metadata[i] = {"source": path, "demo": id (long files)}``.

    Raises:
        ValueError: naming the file: an empty file or one without data rows, no (or an ambiguous)
            time column, a ragged row (its line), a non-numeric cell (line and column), NaN rows (their
            lines), non-increasing or duplicate stamps (their lines), a demo of < 2 samples, a demo
            whose rows are not contiguous, unknown channel names.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder; read a folder of CSVs with read_csv_folder (or load)")
    dtype = _out_dtype(dtype, None)
    times, values, meta, names, units, dropped = _read_csv_parts(
        path, time_column=time_column, dt=dt, time_unit=time_unit, demo_column=demo_column, channels=channels,
        delimiter=delimiter, drop_nan=drop_nan)
    _report_dropped(str(path), dropped, "line")
    return _build(times, values, names, units, meta, path, dtype)


def _natural_key(p: Path):
    # "demo2" before "demo10": digit runs compare as numbers (the split alternates text / digits)
    parts = re.split(r"(\d+)", p.name)
    return [int(s) if i % 2 else s.lower() for i, s in enumerate(parts)], p.name


def read_csv_folder(path: PathLike, *, time_column: Optional[str] = _AUTO, dt: Optional[float] = None,
                    time_unit: Optional[str] = None, demo_column: Optional[str] = _AUTO,
                    channels: Optional[Sequence[str]] = None, delimiter: str = ",", drop_nan: bool = False,
                    dtype: Optional[torch.dtype] = None) -> Demonstrations:
    """Read every ``*.csv`` of a folder (not its subfolders; hidden files skipped), in natural name
    order, one or more demos per file.  Options as :func:`read_csv`, applied to every file.

    Returns:
        :class:`Demonstrations` ``(T_i, C)``; the channels in the first file's order (files may order
        their columns differently); ``metadata[i]["source"]`` is the demo's file.

    Raises:
        ValueError: no CSV in the folder; files whose channel sets or units differ (both files
            named); any error of :func:`read_csv`.
    """
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path} is not a folder; read one CSV file with read_csv (or load)")
    dtype = _out_dtype(dtype, None)
    files = sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() == ".csv"
                    and not p.name.startswith(".")), key=_natural_key)
    if not files:
        raise ValueError(f"{path} holds no .csv files (a folder of CSVs needs one file per demo; a ROS 2 bag "
                         f"folder needs its metadata.yaml)")
    times, values, meta = [], [], []
    names0, units0, first = None, None, None
    for f in files:
        t, v, m, names, units, dropped = _read_csv_parts(
            f, time_column=time_column, dt=dt, time_unit=time_unit, demo_column=demo_column, channels=channels,
            delimiter=delimiter, drop_nan=drop_nan)
        _report_dropped(str(f), dropped, "line")
        if names0 is None:
            names0, units0, first = names, units, f
        else:
            if set(names) != set(names0):
                missing = [n for n in names0 if n not in names]
                extra = [n for n in names if n not in names0]
                raise ValueError(
                    f"{path}: {f.name} has channels {names} but {first.name} has {names0} (missing {missing}, extra "
                    f"{extra}); every file of a folder needs the same channels (or choose them with channels=)"
                )
            for n in names0:
                if units[n] != units0[n]:
                    raise ValueError(f"{path}: channel {n!r} is in [{units[n]}] in {f.name} but in [{units0[n]}] in "
                                     f"{first.name}; every file needs the same units")
            if names != names0:  # same channels in another column order: reorder to the first file's
                order = [names.index(n) for n in names0]
                v = [x[:, order] for x in v]
        times += t
        values += v
        meta += m
    return _build(times, values, names0, units0, meta, path, dtype)


def _csv_text(times: List[Tensor], values: List[Tensor], channels: Sequence[str], units: Mapping[str, str],
              ids: Optional[List[str]]) -> str:
    """One CSV's text: ``[demo,] t, <channel [unit]>...``; float64 cells as their shortest exact repr,
    float32 ones with 9 significant digits (exact in float32)."""
    lowered = {c.lower() for c in channels}
    if lowered & set(TIME_COLUMNS):
        raise ValueError(f"channels {sorted(c for c in channels if c.lower() in TIME_COLUMNS)} would be read back as "
                         f"time columns from a CSV; rename them (or save to .npz / .pt)")
    if ids is not None and "demo" in channels:
        raise ValueError("a channel named 'demo' would be read back as the demo column; rename it (or save to .npz / .pt)")
    header = (["demo"] if ids is not None else []) + ["t"] + [_header_cell(c, units.get(c, "")) for c in channels]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(header)
    parts = [buf.getvalue()]
    for i, (t, v) in enumerate(zip(times, values)):
        cell = "%.9g" if v.dtype == torch.float32 else "%r"
        fmt = ",".join(["%r"] + [cell] * v.shape[1]) + "\n"
        if ids is not None:
            key = ids[i]
            if any(ch in key for ch in ',"\r\n'):
                key = '"' + key.replace('"', '""') + '"'
            fmt = key.replace("%", "%%") + "," + fmt
        arr = np.column_stack([t.detach().cpu().numpy(), v.detach().cpu().to(torch.float64).numpy()])
        parts.append("".join([fmt % row for row in map(tuple, arr.tolist())]))
    return "".join(parts)


def _demo_ids(demos: Demonstrations) -> List[str]:
    """The ``demo`` column's ids: the metadata's ``"demo"`` ids when every demo has a distinct one that
    reads back as itself (the reader strips cells, and a line starting with ``#`` is a comment),
    else ``0 .. B-1``."""
    ids = [m.get("demo") for m in demos.metadata]
    if all(isinstance(k, (int, str)) and not isinstance(k, bool) for k in ids):
        keys = [str(k) for k in ids]
        if len(set(keys)) == len(keys) and all(k and k == k.strip() and not k.startswith("#") for k in keys):
            return keys
    return [str(i) for i in range(len(demos))]


def write_csv(demos: Demonstrations, path: PathLike, *, overwrite: bool = False) -> Path:
    """Write one long CSV: columns ``demo, t, <channel [unit]>...``, the demos one after the other.

    Args:
        demos: ``B`` demos ``(T_i, C)``.
        path: the file (written atomically).
        overwrite: replace an existing file.

    Returns:
        the path.  Raises ``FileExistsError`` if it exists and ``overwrite`` is False, ``ValueError``
        for channel names a CSV cannot hold (``t``, ``time``, ... or ``demo``).
    """
    demos = _check_demos(demos)
    path = Path(path)
    _check_exists(path, overwrite)
    text = _csv_text(demos.times, demos.values, demos.channels, demos.units, _demo_ids(demos))
    return atomic_write_text(path, text)


_OWN_FILE = re.compile(r"demo_\d+\.csv")


def write_csv_folder(demos: Demonstrations, path: PathLike, *, overwrite: bool = False) -> Path:
    """Write a folder of CSVs, ``demo_000.csv ...`` one per demo, columns ``t, <channel [unit]>...``.

    A new folder is written under a temporary name and renamed into place, so it appears whole or not
    at all.  An existing folder that holds CSVs is refused unless ``overwrite``; then the files are
    replaced one by one (each atomically) and stale ``demo_<k>.csv`` of an earlier, larger save are
    removed, while any other CSV there is an error (it would be read back as a demo).

    Args:
        demos: ``B`` demos ``(T_i, C)``.
        path: the folder.
        overwrite: replace the CSVs of an existing folder.

    Returns:
        the folder's path.
    """
    demos = _check_demos(demos)
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{path} is a file; give a folder path to write one CSV per demo into")
    width = max(3, len(str(len(demos) - 1)))
    names = [f"demo_{i:0{width}d}.csv" for i in range(len(demos))]
    texts = [_csv_text([t], [v], demos.channels, demos.units, None) for t, v in zip(demos.times, demos.values)]
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            raise ValueError(f"{path} holds a metadata.yaml (a ROS 2 bag); it would not read back as a folder of CSVs")
        existing = [p.name for p in path.iterdir()
                    if p.is_file() and p.suffix.lower() == ".csv" and not p.name.startswith(".")]
        if existing and not overwrite:
            raise FileExistsError(f"{path} already holds CSV files ({sorted(existing)[:5]}...); pass overwrite=True "
                                  f"to replace them")
        foreign = sorted(n for n in existing if n not in names and not _OWN_FILE.fullmatch(n))
        if foreign:
            raise ValueError(f"{path} holds other CSV files {foreign}, which would be read back as demos too; remove "
                             f"them or write to a new folder")
        for n, text in zip(names, texts):
            atomic_write_text(path / n, text)
        for n in existing:
            if n not in names and _OWN_FILE.fullmatch(n):
                (path / n).unlink()
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    # os.mkdir applies the umask (mkdtemp would leave the folder 0700)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    os.mkdir(tmp)
    try:
        for n, text in zip(names, texts):
            atomic_write_text(tmp / n, text)
        try:
            os.rename(tmp, path)  # atomic; refuses a folder created meanwhile unless it is empty
        except OSError:
            if path.exists():
                raise FileExistsError(f"{path} appeared while writing; pass overwrite=True to replace it") from None
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


# ---------------------------------------------------------------------------------------------- NPZ / PT


def _header(demos: Demonstrations) -> dict:
    return {"format": _LAYOUT, "version": _VERSION, "n_demos": len(demos), "channels": list(demos.channels),
            "units": demos.units, "metadata": _metadata_json(demos)}


def write_npz(demos: Demonstrations, path: PathLike, *, overwrite: bool = False) -> Path:
    """Write torchprim's ``.npz`` layout: ``times/{i}`` ``(T_i,)`` float64, ``values/{i}`` ``(T_i, C)``
    (dtype kept) and ``__torchprim__``, a JSON header (channels, units, metadata), atomically.

    Uncompressed: recorded signals hardly compress and zlib costs more than the disk saves.
    """
    demos = _check_demos(demos)
    path = Path(path)
    _check_exists(path, overwrite)
    arrays = {"__torchprim__": np.array(json.dumps(_header(demos)))}
    for i, (t, v) in enumerate(zip(demos.times, demos.values)):
        arrays[f"times/{i}"] = t.detach().cpu().numpy()
        arrays[f"values/{i}"] = v.detach().cpu().numpy()
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def write_pt(demos: Demonstrations, path: PathLike, *, overwrite: bool = False) -> Path:
    """Write torchprim's ``.pt`` layout (``torch.save`` of tensors, lists and strings only, so it loads
    with ``weights_only=True``): ``{"format", "version", "channels", "units", "metadata" (JSON text),
    "times": B (T_i,) float64, "values": B (T_i, C)}``, atomically."""
    demos = _check_demos(demos)
    path = Path(path)
    _check_exists(path, overwrite)
    head = _header(demos)
    obj = {"format": _LAYOUT, "version": _VERSION, "channels": head["channels"], "units": head["units"],
           "metadata": json.dumps(head["metadata"]),
           # clone: a view would save its whole base storage
           "times": [t.detach().cpu().clone() for t in demos.times],
           "values": [v.detach().cpu().clone() for v in demos.values]}
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


def _from_layout(path: Path, head: Mapping, get: Callable[[str, int], np.ndarray], *, channels, drop_nan,
                 dtype) -> Demonstrations:
    """A set from torchprim's layout; ``get("times" | "values", i)`` returns the arrays."""
    if head.get("format") != _LAYOUT:
        raise ValueError(f"{path}: unknown layout {head.get('format')!r}; expected {_LAYOUT!r}")
    if head.get("version") != _VERSION:
        raise ValueError(f"{path}: layout version {head.get('version')!r}; this torchprim reads version {_VERSION}")
    try:
        names = [str(c) for c in head["channels"]]
        units = dict(head["units"])
        meta = json.loads(head["metadata"]) if isinstance(head["metadata"], str) else head["metadata"]
        n = int(head.get("n_demos", len(meta)))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: a broken header ({e.__class__.__name__}: {e})") from None
    if not isinstance(meta, list) or len(meta) != n or not all(isinstance(m, dict) for m in meta):
        raise ValueError(f"{path}: the header's metadata is not a list of {n} dicts")
    times, values, out_meta, dropped = [], [], [], []
    for i in range(n):
        t = np.asarray(get("times", i))
        v = np.asarray(get("values", i))
        if v.dtype not in (np.float32, np.float64) or v.ndim != 2 or t.ndim != 1 or t.shape[0] != v.shape[0]:
            raise ValueError(f"{path}, demo {i}: expected times (T,) and float values (T, {len(names)}); given "
                             f"{t.shape} {t.dtype} and {v.shape} {v.dtype}")
        m = dict(meta[i], source=str(path))
        t, v, dr = _clean(t.astype(np.float64), v, np.arange(t.shape[0]), names, where=f"{path}, demo {i}",
                          label="sample", drop_nan=drop_nan)
        if drop_nan:
            m["dropped_rows"] = dr
        times.append(t)
        values.append(v)
        out_meta.append(m)
        dropped.append(dr)
    _report_dropped(str(path), dropped, "sample")
    d = _build(times, values, names, units, out_meta, path, dtype)
    return d.select(channels) if channels is not None else d


def read_npz(path: PathLike, *, channels: Optional[Sequence[str]] = None, fields: Optional[Sequence[str]] = None,
             time_field: str = "t", dt: Optional[float] = None, drop_nan: bool = False,
             dtype: Optional[torch.dtype] = None) -> Demonstrations:
    """Read an ``.npz``: torchprim's layout (:func:`write_npz`) or the simulator's
    :class:`~torchprim.sim.Dataset` (detected by its keys; see :func:`from_sim_dataset` for
    ``fields``, ``time_field`` and ``dt``).

    Args:
        channels: names or shell patterns of the channels to keep.
        fields, time_field, dt: the simulator layout's (:func:`from_sim_dataset`); ``fields`` is an
            error for torchprim's layout, whose channels are fixed.
        drop_nan: drop non-finite samples (reported) instead of refusing them.
        dtype: values' dtype (default: as stored).

    Returns:
        :class:`Demonstrations` ``(T_i, C)``; ``metadata[i]["source"]`` is this file.
    """
    path = Path(path)
    dtype = _out_dtype(dtype, None)
    # open the file here: np.load leaks its handle when the archive is broken
    with open(path, "rb") as fh:
        try:
            z = np.load(fh, allow_pickle=False)
        except Exception as e:  # a truncated zip, not an npz, a pickled object array...
            raise ValueError(f"{path} is not a readable .npz file ({e.__class__.__name__}: {e})") from None
        if not hasattr(z, "files"):  # a bare .npy array under an .npz name
            raise ValueError(f"{path} is not an .npz archive (it holds one {type(z).__name__})")
        with z:
            keys = set(z.files)
            if "__torchprim__" in keys:
                if fields is not None:
                    raise ValueError(f"{path} holds torchprim Demonstrations; fields= picks the fields of a "
                                     f"simulator dataset: choose channels with channels= instead")
                try:
                    head = json.loads(str(z["__torchprim__"]))
                except ValueError as e:
                    raise ValueError(f"{path}: a broken header ({e})") from None

                def get(kind: str, i: int) -> np.ndarray:
                    key = f"{kind}/{i}"
                    if key not in keys:
                        raise ValueError(f"{path}: missing array {key!r}")
                    try:
                        return z[key]
                    except Exception as e:  # a corrupt member
                        raise ValueError(f"{path}: cannot read array {key!r} ({e.__class__.__name__}: {e})") from None

                return _from_layout(path, head, get, channels=channels, drop_nan=drop_nan, dtype=dtype)
    if "__meta__" in keys and "__n_demos__" in keys:
        return _read_sim(path, fields=fields, time_field=time_field, dt=dt, channels=channels, drop_nan=drop_nan,
                         dtype=dtype)
    raise ValueError(f"{path} holds neither torchprim's layout (an '__torchprim__' header, 'times/i', 'values/i') "
                     f"nor a simulator Dataset ('__meta__', '__n_demos__', 'i/field'); its arrays are "
                     f"{sorted(keys)[:10]}")


def read_pt(path: PathLike, *, channels: Optional[Sequence[str]] = None, fields: Optional[Sequence[str]] = None,
            time_field: str = "t", dt: Optional[float] = None, drop_nan: bool = False,
            dtype: Optional[torch.dtype] = None) -> Demonstrations:
    """Read a ``.pt``: torchprim's layout (:func:`write_pt`) or the simulator's
    :class:`~torchprim.sim.Dataset`, with ``torch.load(weights_only=True)`` (no code runs on load).
    Options as :func:`read_npz`.

    Returns:
        :class:`Demonstrations` ``(T_i, C)``; ``metadata[i]["source"]`` is this file.
    """
    path = Path(path)
    dtype = _out_dtype(dtype, None)
    try:
        with open(path, "rb") as fh:  # closed on any failure
            obj = torch.load(fh, weights_only=True, map_location="cpu")
    except Exception as e:  # corrupt archive, pickled objects that weights_only refuses, ...
        raise ValueError(f"{path} is not a readable .pt file for torchprim ({e.__class__.__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if isinstance(obj, dict) and obj.get("format") == _LAYOUT:
        if fields is not None:
            raise ValueError(f"{path} holds torchprim Demonstrations; fields= picks the fields of a simulator "
                             f"dataset: choose channels with channels= instead")
        tv = {k: obj.get(k) for k in ("times", "values")}
        if not all(isinstance(x, (list, tuple)) for x in tv.values()):
            raise ValueError(f"{path}: 'times' and 'values' must be lists of tensors")

        def get(kind: str, i: int) -> np.ndarray:
            if i >= len(tv[kind]) or not torch.is_tensor(tv[kind][i]):
                raise ValueError(f"{path}: missing tensor {kind}[{i}]")
            return tv[kind][i].numpy()

        return _from_layout(path, obj, get, channels=channels, drop_nan=drop_nan, dtype=dtype)
    if isinstance(obj, dict) and "demos" in obj and "meta" in obj:
        return _read_sim(path, fields=fields, time_field=time_field, dt=dt, channels=channels, drop_nan=drop_nan,
                         dtype=dtype)
    what = f"a dict with keys {sorted(map(str, obj))[:10]}" if isinstance(obj, dict) else f"a {type(obj).__name__}"
    raise ValueError(f"{path} holds {what}: neither torchprim's layout ('format': {_LAYOUT!r}, 'times', 'values', ...) "
                     f"nor a simulator Dataset ('demos', 'meta')")


# ---------------------------------------------------------------------------------------------- simulator


def _read_sim(path: Path, **options) -> Demonstrations:
    from ..sim.recording import Dataset

    return from_sim_dataset(Dataset.load(path), source=str(path), **options)


def from_sim_dataset(dataset, fields: Optional[Sequence[str]], *, time_field: str = "t", dt: Optional[float] = None,
                     channels: Optional[Sequence[str]] = None, drop_nan: bool = False,
                     dtype: Optional[torch.dtype] = None, source: Optional[str] = None) -> Demonstrations:
    """The chosen fields of a simulator :class:`~torchprim.sim.Dataset` as a set.

    A field ``(T_i, n)`` gives channels ``<field>0 .. <field>{n-1}`` (``(T_i,)``: one channel named
    after the field; ``(T_i, a, b)`` is flattened row-major), with the simulator's SI units
    (``q`` rad, ``ft`` N / N m, ...).  Times, in order of preference: ``dt`` given; the
    ``time_field`` recorded per step; ``1 / meta["rate"]`` (or ``meta["dt"]``) of the dataset.

    Args:
        dataset: a :class:`~torchprim.sim.Dataset` (``demos[i][field] -> (T_i, ...)``, ``meta``).
        fields: the fields to load, e.g. ``["q", "ft"]`` (required: a dataset records many).
        time_field: the per-step time field (``"t"`` in the simulator's recordings).
        dt: a sample period (s) overriding the recorded times.
        channels: names or patterns of the channels to keep (after expanding the fields).
        drop_nan: drop non-finite samples (reported) instead of refusing them.
        dtype: values' dtype (default float64).
        source: the file it came from (``metadata[i]["source"]``).

    Returns:
        :class:`Demonstrations` ``(T_i, C)``; ``metadata[i] = {**dataset.meta, "source", "demo": i}``.

    Raises:
        ValueError: no or unknown fields (the message lists the dataset's), fields of another width in
            some demo, no time base (no time field, rate or dt; or a resampled dataset without one).
    """
    where = source or "the dataset"
    avail = dataset.fields
    if fields is None:
        raise ValueError(f"{where} is a simulator dataset: pick the fields to load with fields=[...]; its fields are "
                         f"{avail}")
    fields = [fields] if isinstance(fields, str) else list(fields)
    unknown = [f for f in fields if f not in avail]
    if unknown or not fields:
        raise ValueError(f"{where}: unknown fields {unknown}; the dataset's fields are {avail}")
    dtype = _out_dtype(dtype, None)
    meta = dict(dataset.meta)
    if dt is not None:
        step = _check_dt(dt)
    elif time_field in avail:
        step = None
    else:
        if "resampled_to" in meta:
            raise ValueError(f"{where} was resampled to {meta['resampled_to']} steps and records no {time_field!r} "
                             f"field: its rate no longer gives the sample times; pass dt=")
        rate, mdt = meta.get("rate"), meta.get("dt")
        if isinstance(rate, (int, float)) and rate > 0:
            step = 1.0 / float(rate)
        elif isinstance(mdt, (int, float)) and mdt > 0:
            step = float(mdt)
        else:
            raise ValueError(f"{where}: no time base: no {time_field!r} field and no 'rate' / 'dt' in its meta "
                             f"{sorted(meta)}; pass dt=")
    names: List[str] = []
    units: Dict[str, str] = {}
    widths: Dict[str, int] = {}
    for f in fields:
        a = dataset.demos[0][f]
        n = int(np.prod(a.shape[1:], dtype=np.int64))
        widths[f] = n
        fn = [f] if a.ndim == 1 else [f"{f}{k}" for k in range(n)]
        u = _SIM_UNITS.get(f, "")
        us = list(u) if isinstance(u, tuple) and len(u) == n else [u if isinstance(u, str) else ""] * n
        names += fn
        units.update(zip(fn, us))
    times, values, out_meta, dropped = [], [], [], []
    for i, d in enumerate(dataset.demos):
        n_t = len(d[fields[0]])
        parts = []
        for f in fields:
            a = np.asarray(d[f], dtype=np.float64).reshape(n_t, -1)
            if a.shape[1] != widths[f]:
                raise ValueError(f"{where}: field {f!r} of demo {i} has {a.shape[1]} columns where demo 0 has {widths[f]}")
            parts.append(a)
        if step is None:
            t = np.asarray(d[time_field], dtype=np.float64)
            if t.size != n_t:
                raise ValueError(f"{where}: time field {time_field!r} of demo {i} is {t.shape}; expected ({n_t},)")
            t = t.reshape(n_t)
        else:
            t = np.arange(n_t) * step
        m = {**meta, "source": source, "demo": i} if source else {**meta, "demo": i}
        t, v, dr = _clean(t, np.concatenate(parts, 1), np.arange(n_t), names, where=f"{where}, demo {i}",
                          label="sample", drop_nan=drop_nan)
        if drop_nan:
            m["dropped_rows"] = dr
        times.append(t)
        values.append(v)
        out_meta.append(m)
        dropped.append(dr)
    _report_dropped(where, dropped, "sample")
    d = _build(times, values, names, units, out_meta, Path(where), dtype)
    return d.select(channels) if channels is not None else d


# ---------------------------------------------------------------------------------------------- LASA .mat


def read_lasa_mat(path: PathLike, *, derivatives: bool = False, channels: Optional[Sequence[str]] = None,
                  drop_nan: bool = False, dtype: Optional[torch.dtype] = None) -> Demonstrations:
    """Read a LASA handwriting ``.mat`` (MATLAB v5/v7): ``demos``, a cell (or struct) array of
    structs with ``pos (2, T)`` mm, ``t (1, T)`` s, ``vel (2, T)``, ``acc (2, T)``, ``dt``.

    Args:
        path: one shape's file (e.g. ``Angle.mat``), as distributed; nothing is downloaded.
        derivatives: also give ``vx, vy`` (mm/s) and ``ax, ay`` (mm/s^2) from ``vel`` / ``acc``.
        channels: names or patterns of the channels to keep.
        drop_nan: drop non-finite samples (reported) instead of refusing them.
        dtype: values' dtype (default float64).

    Returns:
        :class:`Demonstrations` of one demo per cell, channels ``x, y`` in mm, values ``(T_i, 2)``
        (``(T_i, 6)`` with ``derivatives``), times ``t``; ``metadata[i] = {"source", "demo": i,
        "name": file stem, "dt"}``.

    Raises:
        ValueError: naming the file: not a .mat (or v7.3, which scipy cannot read), no ``demos``,
            a cell without ``pos`` / ``t``, ``t`` and ``pos`` of different lengths.
    """
    import scipy.io
    from scipy.io.matlab import mat_struct

    path = Path(path)
    dtype = _out_dtype(dtype, None)
    try:
        mat = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    except NotImplementedError:
        raise ValueError(f"{path} is a MATLAB v7.3 (HDF5) file, which scipy.io cannot read; re-save it in MATLAB "
                         f"with save(..., '-v7')") from None
    except Exception as e:  # not a MAT file, truncated, ...
        raise ValueError(f"{path} is not a readable .mat file ({e.__class__.__name__}: {e})") from None
    if "demos" not in mat:
        raise ValueError(f"{path} has no variable 'demos' (the LASA handwriting layout); its variables are "
                         f"{sorted(k for k in mat if not k.startswith('__'))}")
    cells = mat["demos"]
    items = [cells] if isinstance(cells, mat_struct) else list(np.asarray(cells, dtype=object).ravel())
    if not items:
        raise ValueError(f"{path}: 'demos' is empty")
    names = ["x", "y"] + (["vx", "vy", "ax", "ay"] if derivatives else [])
    units = dict(zip(names, ["mm", "mm", "mm/s", "mm/s", "mm/s^2", "mm/s^2"]))
    need = ("pos", "t") + (("vel", "acc") if derivatives else ())
    times, values, meta, dropped = [], [], [], []
    for i, item in enumerate(items):
        where = f"{path}, demo {i}"
        if not isinstance(item, mat_struct):
            raise ValueError(f"{where}: expected a struct with fields pos, t, vel, acc, dt; given a "
                             f"{type(item).__name__}")
        missing = [f for f in need if f not in item._fieldnames]
        if missing:
            raise ValueError(f"{where}: the struct lacks {missing}; it has {list(item._fieldnames)}")
        t = np.asarray(item.t, dtype=np.float64).ravel()
        parts = []
        for f in need[:1] + need[2:]:
            a = np.asarray(getattr(item, f), dtype=np.float64)
            # squeeze_me turns a (2, 1) of a one-sample demo into (2,): undo it so the error is the length
            a = a.reshape(2, -1) if a.ndim == 1 and a.size == 2 * t.size else np.atleast_2d(a)
            if a.shape[0] != 2 or a.shape[1] != t.size:
                raise ValueError(f"{where}: {f} is {a.shape}; expected (2, {t.size}) to match t (1, {t.size})")
            parts.append(a.T)
        m: Dict[str, Any] = {"source": str(path), "demo": i, "name": path.stem}
        if "dt" in item._fieldnames and np.size(item.dt) == 1:
            m["dt"] = float(np.asarray(item.dt, dtype=np.float64))
        t, v, dr = _clean(t, np.concatenate(parts, 1), np.arange(t.size), names, where=where, label="sample",
                          drop_nan=drop_nan)
        if drop_nan:
            m["dropped_rows"] = dr
        times.append(t)
        values.append(v)
        meta.append(m)
        dropped.append(dr)
    _report_dropped(str(path), dropped, "sample")
    d = _build(times, values, names, units, meta, path, dtype)
    return d.select(channels) if channels is not None else d


# ---------------------------------------------------------------------------------------------- ROS bags


def _read_rosbag(path: PathLike, **options) -> Demonstrations:
    """Delegate to :func:`torchprim.data.rosbag.read_bag` (imported only here: it needs the optional
    ROS bag reader)."""
    try:
        from .rosbag import read_bag
    except ModuleNotFoundError as e:
        if e.name in (f"{__package__}.rosbag", None):
            raise ImportError(f"reading ROS bags ({path}) needs torchprim.data.rosbag, which is not available") from e
        raise
    return read_bag(path, **options)


# ---------------------------------------------------------------------------------------------- dispatch

_READERS: Dict[str, Callable[..., Demonstrations]] = {
    "csv": read_csv,
    "csv_folder": read_csv_folder,
    "npz": read_npz,
    "pt": read_pt,
    "mat": read_lasa_mat,
    "rosbag": _read_rosbag,
}
_WRITERS: Dict[str, Callable[..., Path]] = {
    "csv": write_csv,
    "csv_folder": write_csv_folder,
    "npz": write_npz,
    "pt": write_pt,
}
_SUFFIXES = {".csv": "csv", ".npz": "npz", ".pt": "pt", ".pth": "pt", ".mat": "mat",
             ".bag": "rosbag", ".db3": "rosbag", ".mcap": "rosbag"}


def _guess(path: Path) -> str:
    if path.is_dir():
        return "rosbag" if (path / "metadata.yaml").is_file() else "csv_folder"
    fmt = _SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"{path}: unknown file type {path.suffix or '(no suffix)'!r}; supported are "
                         f"{sorted(_SUFFIXES)}, a folder of .csv files and a ROS 2 bag folder (or pass format= one "
                         f"of {list(FORMATS)})")
    return fmt


def load(path: PathLike, *, format: Optional[str] = None, **options) -> Demonstrations:
    """Read demonstrations from a file or folder, in the format its suffix (or ``format``) names.

    Args:
        path: a ``.csv``, ``.npz``, ``.pt`` / ``.pth``, ``.mat`` (LASA), ``.bag``, ``.db3`` or
            ``.mcap`` file; a folder of CSVs; a ROS 2 bag folder (holding ``metadata.yaml``).
        format: one of :data:`FORMATS`, overriding the guess.
        **options: the format's reader's options: :func:`read_csv` / :func:`read_csv_folder`
            (``time_column``, ``dt``, ``time_unit``, ``demo_column``, ``channels``, ``delimiter``,
            ``drop_nan``, ``dtype``); :func:`read_npz` / :func:`read_pt` (``channels``, ``fields``,
            ``time_field``, ``dt``, ``drop_nan``, ``dtype``); :func:`read_lasa_mat`
            (``derivatives``, ``channels``, ``drop_nan``, ``dtype``); ROS bags: those of
            :func:`torchprim.data.rosbag.read_bag`.

    Returns:
        :class:`Demonstrations`: ``B`` demos ``(T_i, C)`` with times ``(T_i,)`` float64 seconds;
        ``metadata[i]["source"]`` names the file.

    Raises:
        FileNotFoundError: no such file or folder.  ValueError: an unknown suffix or format (the
        message lists the supported ones), or a bad file (named, with what is wrong).  TypeError: an
        option the format does not take (the message lists those it takes).
    """
    path = Path(path).expanduser()
    if format is not None and format not in _READERS:
        raise ValueError(f"unknown format {format!r}; formats are {list(FORMATS)}")
    if not path.exists():
        raise FileNotFoundError(f"no such file or folder: {path}")
    fmt = format or _guess(path)
    reader = _READERS[fmt]
    if fmt != "rosbag":  # the bag reader checks its own options
        valid = [p for p in inspect.signature(reader).parameters if p != "path"]
        unknown = sorted(k for k in options if k not in valid)
        if unknown:
            raise TypeError(f"load(): the {fmt!r} format takes no option {unknown}; its options are {valid}")
    return reader(path, **options)


def save(demos: Demonstrations, path: PathLike, *, format: Optional[str] = None, overwrite: bool = False) -> Path:
    """Write demonstrations, atomically, in the format the suffix (or ``format``) names.

    Args:
        demos: ``B`` demos ``(T_i, C)``.
        path: ``.npz`` / ``.pt`` (torchprim's layout: everything round trips, float32 stays
            float32), ``.csv`` (one long file with a ``demo`` column), or a path without a suffix
            (or an existing folder): a folder of CSVs, one per demo.
        format: one of ``"npz"``, ``"pt"``, ``"csv"``, ``"csv_folder"``, overriding the guess.
        overwrite: replace an existing file (or the CSVs of an existing folder).

    Returns:
        the path written.

    Raises:
        FileExistsError: the path exists and ``overwrite`` is False (nothing is written).
        ValueError: an unknown suffix or format; metadata that JSON cannot hold (``npz`` / ``pt``) or
            channel names a CSV cannot hold — checked before anything is written.
    """
    demos = _check_demos(demos)
    path = Path(path).expanduser()
    if format is None:
        if path.is_dir() or path.suffix == "":
            format = "csv_folder"
        else:
            format = {".npz": "npz", ".pt": "pt", ".pth": "pt", ".csv": "csv"}.get(path.suffix.lower())
            if format is None:
                raise ValueError(f"{path}: cannot save to {path.suffix!r}; save writes .npz, .pt, .csv or a folder of "
                                 f"CSVs (a path without a suffix), or pass format= one of {list(WRITABLE)}")
    elif format not in _WRITERS:
        raise ValueError(f"save: unknown format {format!r}; writable formats are {list(WRITABLE)}")
    return _WRITERS[format](demos, path, overwrite=overwrite)
