"""Run directories and atomic writes: results and datasets are never half-written or clobbered.

Every file is written to a temporary file in the destination folder and moved into place with
``os.replace`` (atomic on POSIX), so an interrupted run leaves either the old file or the new one;
the file gets the mode the umask gives a new file (``mkstemp`` alone would leave it ``0600``).
Run folders are fresh: ``runs/<name>/<timestamp>/`` gets a suffix if it already exists, and an
explicit ``--out`` folder that already holds files is refused unless overwriting was asked for
(an ``--out`` that is a file, or that cannot be created, is a ``ValueError`` too).

A run that does not finish leaves nothing that blocks the next one: :func:`prepare_run_dir`
remembers what the folder held before the run, and :meth:`RunDir.discard` (called by the CLI when
the runner raises or is interrupted) removes only what the run added, and the folder itself when
the run created it.  The CLI writes the resolved ``config.yaml`` last, after ``metrics.json`` and
the tables, so a folder with a ``config.yaml`` holds a finished run.  Files that were there before
the run are never removed; with ``--overwrite`` they may be replaced by the run's own files.
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, FrozenSet, Iterable, List, Mapping, Optional, Sequence

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_save_figure",
    "atomic_torch_save",
    "make_run_dir",
    "prepare_run_dir",
    "RunDir",
    "nonfinite_metrics",
    "markdown_table",
    "write_table",
    "RunResult",
]


def _umask() -> int:
    """The process umask, read without changing it where Linux allows (``/proc/self/status``)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (not atomic across threads)
    os.umask(mask)
    return mask


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, then ``os.replace``).

    The file gets mode ``0o666 & ~umask``, as ``open()`` would give a new file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """Atomic text write (UTF-8)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)  # JSON has no NaN/inf; keep them visible instead of failing
    return x


def atomic_write_json(path, obj: Any) -> Path:
    """Atomic JSON write (tensors/arrays converted to lists)."""
    return atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def atomic_save_figure(fig, path, **kwargs) -> Path:
    """Save a matplotlib figure atomically (format from the suffix)."""
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", **kwargs)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_torch_save(obj: Any, path) -> Path:
    """``torch.save`` atomically (datasets, checkpoints)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


class RunDir:
    """The folder a run writes into, and what it held before (see :func:`prepare_run_dir`).

    Attributes:
        path: the folder.
        created: True when the run created it (it did not exist before).
        before: names of the entries it held before the run (empty when created).
    """

    def __init__(self, path: Path, created: bool, before: FrozenSet[str]) -> None:
        self.path = Path(path)
        self.created = created
        self.before = before

    def discard(self) -> List[str]:
        """Remove what the run added (entries not there before), and the folder itself when the
        run created it and nothing else is left.  Never touches entries that were there before.
        Returns the names removed; errors while removing are ignored (best effort)."""
        removed = []
        try:
            names = os.listdir(self.path)
        except OSError:
            return removed
        for name in names:
            if name in self.before:
                continue
            p = self.path / name
            try:
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
                removed.append(name)
            except OSError:
                pass
        if self.created:
            try:
                self.path.rmdir()  # only if empty
            except OSError:
                pass
        return removed


def _mkdir(path: Path, *, exist_ok: bool) -> None:
    try:
        path.mkdir(parents=True, exist_ok=exist_ok)
    except FileExistsError:
        if not exist_ok:
            raise  # the caller picks another name
        raise ValueError(f"cannot create output folder {path}: a file of that name exists") from None
    except OSError as e:  # below a file (ENOTDIR), read-only, ...
        raise ValueError(f"cannot create output folder {path}: {e.strerror or e}") from None


def prepare_run_dir(name: str, *, root="runs", out=None, overwrite: bool = False) -> RunDir:
    """Create the folder a run writes into; remember what it held, so a failed run can be undone.

    Args:
        name: experiment name (the config's file stem).
        root: parent of the timestamped folders, ``root/name/YYYYmmdd-HHMMSS``.
        out: an explicit folder instead; it must be empty or absent unless ``overwrite``.
        overwrite: allow writing into a non-empty ``out`` (files of the same name are replaced).

    Raises:
        ValueError: ``out`` is a file, or exists and is not empty while ``overwrite`` is False, or
            a folder cannot be created (below a file, no permission).
    """
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"output folder {out} is a file, not a folder; give a folder to write the run into")
        if out.is_dir():
            try:
                before = frozenset(os.listdir(out))
            except OSError as e:
                raise ValueError(f"cannot read output folder {out}: {e.strerror or e}") from None
            if before and not overwrite:
                raise ValueError(f"output folder {out} already holds files; pass --overwrite to replace them")
            return RunDir(out, created=False, before=before)
        _mkdir(out, exist_ok=True)
        return RunDir(out, created=True, before=frozenset())
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ValueError(f"runs folder {root} is a file, not a folder")
    base = root / name / time.strftime("%Y%m%d-%H%M%S")
    path, k = base, 1
    while True:
        try:
            _mkdir(path, exist_ok=False)
            return RunDir(path, created=True, before=frozenset())
        except FileExistsError:
            path = base.with_name(f"{base.name}-{k}")
            k += 1


def make_run_dir(name: str, *, root="runs", out=None, overwrite: bool = False) -> Path:
    """Create the folder a run writes into and return it (:func:`prepare_run_dir`'s path).

    Raises:
        ValueError: as :func:`prepare_run_dir`.
    """
    return prepare_run_dir(name, root=root, out=out, overwrite=overwrite).path


def nonfinite_metrics(metrics: Any, prefix: str = "") -> List[str]:
    """The NaN / inf entries of a (nested) metrics mapping, as ``"name=value"`` strings with their
    paths (``"via_point[0]=inf"``); tensors and arrays are looked into.  Empty when all finite."""
    if hasattr(metrics, "tolist") and not isinstance(metrics, (str, bytes)):
        metrics = metrics.tolist()
    if isinstance(metrics, Mapping):
        out = []
        for k, v in metrics.items():
            out += nonfinite_metrics(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(metrics, (list, tuple)):
        out = []
        for i, v in enumerate(metrics):
            out += nonfinite_metrics(v, f"{prefix}[{i}]")
        return out
    if isinstance(metrics, numbers.Real) and not isinstance(metrics, bool) and not math.isfinite(float(metrics)):
        return [f"{prefix or 'value'}={float(metrics)}"]
    if isinstance(metrics, numbers.Complex) and not isinstance(metrics, numbers.Real):
        if not (math.isfinite(metrics.real) and math.isfinite(metrics.imag)):
            return [f"{prefix or 'value'}={metrics}"]
    return []


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        if v == 0 or (1e-3 <= abs(v) < 1e5):
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Optional[Sequence[str]] = None) -> str:
    """Rows of dicts as a Markdown table (columns default to the first row's keys)."""
    if not rows:
        return ""
    columns = list(columns or rows[0].keys())
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def write_table(rows: Sequence[Mapping[str, Any]], folder, stem: str = "results", columns=None) -> str:
    """Write ``stem.md`` and ``stem.csv`` into ``folder`` atomically; returns the Markdown."""
    folder = Path(folder)
    md = markdown_table(rows, columns)
    atomic_write_text(folder / f"{stem}.md", md)
    columns = list(columns or (rows[0].keys() if rows else []))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow(dict(r))
    atomic_write_text(folder / f"{stem}.csv", buf.getvalue())
    return md


class RunResult:
    """What an experiment's ``run`` returns: scalar metrics, result-table rows, files it wrote.

    Args:
        metrics: JSON-able mapping written to ``metrics.json``.
        rows: result-table rows (dicts), printed and written as ``results.md`` / ``results.csv``.
        columns: column order for the table (default: the first row's keys).
        files: paths the runner wrote (plots, datasets), listed in ``metrics.json``.
    """

    def __init__(self, metrics: Dict[str, Any], rows: Optional[List[Dict[str, Any]]] = None,
                 columns: Optional[Sequence[str]] = None, files: Iterable = ()) -> None:
        self.metrics = dict(metrics)
        self.rows = list(rows or [])
        self.columns = list(columns) if columns else None
        self.files = [str(f) for f in files]
