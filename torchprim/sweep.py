"""Seed sweeps: run one config over a grid of overrides times a list of seeds, and aggregate.

``torchprim sweep CONFIG --seeds 0-9 [--set key=a,b,c ...] [--jobs N] [--engine local|dask]``
(see ``docs/sweeps.md``) is built from the pure functions here:

* :func:`parse_seeds` (``"0-2,7"`` -> ``[0, 1, 2, 7]``) and :func:`parse_grid`
  (``["n=3,5", "sig=[1,2],[3,4]"]`` -> ``{"n": [3, 5], "sig": [[1, 2], [3, 4]]}``), then
  :func:`grid_points` (their product) and :func:`point_names` (readable folder names);
* :func:`make_tasks`: one :class:`SweepTask` per grid point and seed, each a ``torchprim run``
  command line of its own (so that one crash never kills the sweep);
* the engines :func:`run_local` (``concurrent.futures``, ``jobs`` processes at a time) and
  :func:`run_dask` (a Dask distributed cluster: an existing scheduler's address, or a
  ``LocalCluster`` started for the sweep), both running :func:`run_task` for every task;
* the statistics: :func:`flatten_metrics`, :func:`aggregate`, :func:`mean_interval` (Student-t)
  and :func:`proportion_interval` (Wilson score), and :func:`summarize` / :func:`write_summary`
  for ``sweep.json``, ``sweep.md``, ``sweep.csv`` and ``sweep_runs.csv``.

Dask is optional (``pip install 'torchprim[cluster]'``) and imported only by :func:`run_dask`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import math
import numbers
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

__all__ = [
    # command-line values
    "parse_seeds", "parse_grid", "grid_points", "point_names", "override_text",
    # tasks and engines
    "SweepTask", "make_tasks", "child_command", "run_task", "run_local", "run_dask", "run_tasks", "discard_unfinished", "ENGINES",
    # statistics and outputs
    "flatten_metrics", "aggregate", "mean_interval", "proportion_interval", "summarize", "write_summary",
    # reports of a finished sweep
    "paired_difference", "report",
]

ENGINES = ("local", "dask")
DASK_MISSING = "the dask engine needs `pip install 'torchprim[cluster]'`"
SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
_SEED_ITEM = re.compile(r"^\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*)?$")


# ---------------------------------------------------------------------------------------------
# Command-line values


def parse_seeds(text: str) -> List[int]:
    """The seeds of ``--seeds``: ``"0-9"`` (inclusive), ``"0,3,5"`` or mixes like ``"0-2,7"``.

    Args:
        text: comma-separated items, each ``N`` or ``A-B`` with ``0 <= A <= B``.

    Returns:
        The seeds in the order given (``List[int]``, non-negative, no duplicates).

    Raises:
        ValueError: empty text or item, a non-integer, a negative seed, a range ``A-B`` with
            ``B < A``, or a seed given twice.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"--seeds: expected seeds like 0-9, 0,3,5 or 0-2,7; given {text!r}")
    seeds: List[int] = []
    for item in text.split(","):
        m = _SEED_ITEM.match(item)
        if not m:
            raise ValueError(f"--seeds: {item.strip()!r} is not a seed N or a range A-B (in {text!r}); "
                             f"expected e.g. 0-9, 0,3,5 or 0-2,7")
        a, b = int(m.group(1)), int(m.group(2)) if m.group(2) is not None else None
        if a < 0 or (b is not None and b < 0):
            raise ValueError(f"--seeds: seeds must be non-negative; given {item.strip()!r} in {text!r}")
        if b is not None and b < a:
            raise ValueError(f"--seeds: range {item.strip()!r} ends before it starts (in {text!r})")
        seeds += [a] if b is None else list(range(a, b + 1))
    seen: set = set()
    dup = sorted({s for s in seeds if s in seen or seen.add(s)})  # a set: linear, not quadratic
    if dup:
        raise ValueError(f"--seeds: seed(s) {dup} given more than once in {text!r}")
    return seeds


def parse_grid(sets: Iterable[str]) -> Dict[str, List[Any]]:
    """The grid of ``--set key=a,b,c`` options (repeatable): key -> its list of values.

    Each value text ``v`` is read as the YAML list ``[v]`` (YAML 1.2 floats, as in configs), so
    ``n=3,5`` -> ``[3, 5]``, ``sig=[1,2],[3,4]`` -> ``[[1, 2], [3, 4]]`` and ``mode=a`` -> ``["a"]``.
    A YAML date or timestamp (``2024-01-01``) stays its text, a string: a ``str`` field gets it
    as written, any other field rejects it with the config's usual one-line type error.
    Values are checked against the config later (by the caller, with
    :func:`torchprim.config.load_experiment`).

    Args:
        sets: the ``key=values`` texts, in order.

    Returns:
        ``Dict[str, List[Any]]`` in the order given.

    Raises:
        ValueError: no ``=``, an empty key, a key given twice, ``seed`` (use ``--seeds``), text
            that is not a YAML list, no values, or a value given twice for one key.
    """
    import yaml

    from .config import _yaml_problem  # one-line messages, as for configs

    grid: Dict[str, List[Any]] = {}
    for text in sets:
        if "=" not in text:
            raise ValueError(f"--set: expected key=a,b,c; given {text!r}")
        key, value = (s.strip() for s in text.split("=", 1))
        if not key:
            raise ValueError(f"--set {text!r} has an empty key; expected key=a,b,c")
        if key == "seed":
            raise ValueError("--set seed=...: the seeds of a sweep are given with --seeds")
        if key in grid:
            raise ValueError(f"--set: key {key!r} given twice; give all its values in one --set {key}=a,b,c")
        try:
            values = _grid_yaml_load(f"[{value}]")
        except yaml.YAMLError as e:
            msg, _ = _yaml_problem(e)
            raise ValueError(f"--set {key}: {value!r} is not a YAML list of values a,b,c: {msg}") from None
        if not values:
            raise ValueError(f"--set {key}: no values given; expected {key}=a,b,c")
        texts = [override_text(v) for v in values]
        seen: set = set()
        dup = sorted({t for t in texts if t in seen or seen.add(t)})
        if dup:
            raise ValueError(f"--set {key}: value(s) {dup} given more than once")
        grid[key] = list(values)
    return grid


_GRID_LOADER = None


def _grid_yaml_load(text: str) -> Any:
    """As :func:`torchprim.config._yaml_load` (YAML 1.2 floats, duplicate keys refused), but a
    date or timestamp is kept as its text: a plain value that reads back the same (JSON-able)."""
    global _GRID_LOADER
    import yaml

    if _GRID_LOADER is None:
        from .config import _Loader

        class _GridLoader(_Loader):
            pass

        _GridLoader.add_constructor("tag:yaml.org,2002:timestamp", lambda loader, node: loader.construct_scalar(node))
        _GRID_LOADER = _GridLoader
    return yaml.load(text, Loader=_GRID_LOADER)


def grid_points(grid: Mapping[str, Sequence[Any]]) -> List[Dict[str, Any]]:
    """Every combination of the grid's values (the last key varies fastest); ``[{}]`` for an
    empty grid (the config as it is).

    Args:
        grid: key -> values, as :func:`parse_grid` returns.

    Returns:
        ``List[Dict[str, Any]]``, ``prod(len(values))`` override mappings.
    """
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def _scalar_text(v: Any) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return ".nan" if math.isnan(v) else (".inf" if v > 0 else "-.inf")
    return json.dumps(v, ensure_ascii=False)


def override_text(value: Any) -> str:
    """A value as the YAML flow text of a ``--set key=TEXT`` override that reads back as the same
    value (JSON syntax, which is YAML; strings stay quoted strings; non-finite floats as ``.inf``).

    Args:
        value: plain data (numbers, strings, bools, ``None``, lists / tuples, mappings).

    Returns:
        ``str``, e.g. ``3``, ``"ok"``, ``[1.0, 2]``, ``{"a": 1}``.
    """
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{json.dumps(str(k), ensure_ascii=False)}: {override_text(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(override_text(v) for v in value) + "]"
    return _scalar_text(value)


_UNSAFE = r"[^A-Za-z0-9.+-]+"


def _name_text(value: Any) -> str:
    """A value's text for a folder name: a negative number's sign is ``m`` (``-1`` -> ``m1``,
    ``-.inf`` -> ``m.inf``), so that it never reads as the ``-`` separator; list items and
    mapping entries are joined with ``-``."""
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping):
        return "-".join(f"{k}-{_name_text(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return "-".join(_name_text(v) for v in value)
    text = _scalar_text(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool) and text.startswith("-"):
        text = "m" + text[1:]
    return text


def _name_part(value: Any) -> str:
    text = _name_text(value)
    # characters a folder name cannot hold become "-", except at the ends, where they are dropped
    # (only those: a string's own leading "-" stays, "-a" -> "--a" after the key, never "a")
    text = re.sub(_UNSAFE, "-", re.sub(rf"^{_UNSAFE}|{_UNSAFE}$", "", text))
    return re.sub(r"-{2,}", "-", text).rstrip(".") or "x"


def point_names(points: Sequence[Mapping[str, Any]], max_len: int = 80) -> List[str]:
    """Readable, filesystem-safe, distinct folder names of grid points: ``{"n": 3, "sig": 1}`` ->
    ``"n-3_sig-1"``, ``{"x": -1}`` -> ``"x-m1"`` (a minus sign is ``m``), ``{}`` -> ``"default"``;
    names that would clash, also only in letter case (``mode-A`` / ``mode-a`` on a
    case-insensitive filesystem), or are longer than ``max_len``, get a numeric suffix ``~2``.

    Args:
        points: override mappings, as :func:`grid_points` returns.
        max_len: the longest name kept as it is.

    Returns:
        ``List[str]``, one name per point, all distinct.
    """
    names: List[str] = []
    seen = set()
    for i, p in enumerate(points):
        name = "_".join(f"{re.sub(_UNSAFE, '-', str(k))}-{_name_part(v)}" for k, v in p.items()) or "default"
        if len(name) > max_len:
            name = name[:max_len].rstrip("-_.")
        base, k = name, 2
        while name.casefold() in seen:  # distinct also on case-insensitive filesystems
            name = f"{base}~{k}"
            k += 1
        seen.add(name.casefold())
        names.append(name)
    return names


# ---------------------------------------------------------------------------------------------
# Tasks and engines


@dataclasses.dataclass(frozen=True)
class SweepTask:
    """One run of a sweep: a ``torchprim run`` command line and where it writes.

    Attributes:
        point: the grid point's name (:func:`point_names`).
        overrides: the grid point's overrides (key -> value).
        seed: the run's seed.
        args: the command's arguments after ``python -P -m torchprim.cli`` (the Python is the one
            running the task: ``sys.executable`` of the worker; see :func:`child_command`).
        out: the run's folder (absolute; ``torchprim run --out``).
        log: the file that receives the run's stdout and stderr (beside ``out``).
        cwd: the working folder to run in, when it exists where the task runs.
    """

    point: str
    overrides: Mapping[str, Any]
    seed: int
    args: Tuple[str, ...]
    out: str
    log: str
    cwd: Optional[str] = None


def make_tasks(config: str, points: Sequence[Mapping[str, Any]], seeds: Sequence[int], out_dir, *,
               quick: bool = False, cwd: Optional[str] = None, overwrite: bool = False) -> List[SweepTask]:
    """One :class:`SweepTask` per grid point and seed (points outer, seeds inner).

    Args:
        config: the config file (made absolute here) or a packaged config's name.
        points: the grid points (override mappings).
        seeds: the seeds.
        out_dir: the sweep's folder; run ``i`` writes ``out_dir/runs/<point>/seed_<s>/`` and its
            log ``out_dir/runs/<point>/seed_<s>.log``.
        quick: pass ``--quick`` to every run.
        cwd: working folder of the runs (default: the current one).
        overwrite: pass ``--overwrite`` to every run (the sweep's own ``--overwrite``; see
            :func:`run_task` for the earlier sweep's run folders it replaces).

    Returns:
        ``List[SweepTask]`` of ``len(points) * len(seeds)`` tasks.
    """
    p = Path(config)
    config = str(p.resolve()) if p.exists() else str(config)
    out_dir = Path(out_dir).resolve()
    cwd = str(Path(cwd or os.getcwd()).resolve())
    tasks = []
    for name, point in zip(point_names(points), points):
        for s in seeds:
            out = out_dir / "runs" / name / f"seed_{s}"
            args = ["run", config, "--seed", str(int(s))]
            for k, v in point.items():
                args += ["--set", f"{k}={override_text(v)}"]
            if quick:
                args.append("--quick")
            if overwrite:
                args.append("--overwrite")
            args += ["--out", str(out)]
            tasks.append(SweepTask(point=name, overrides=dict(point), seed=int(s), args=tuple(args), out=str(out),
                                   log=str(out.with_name(out.name + ".log")), cwd=cwd))
    return tasks


def _last_error_line(log: Path) -> str:
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    for ln in reversed(lines):
        if ln.startswith("torchprim: "):
            return ln
    return lines[-1] if lines else ""


def _read_metrics(out: Path, before: Optional[Tuple[int, ...]] = None) -> Tuple[Optional[dict], List[str]]:
    if before is not None and _stat_key(out / "metrics.json") == before:
        return None, []  # the file from before the run (not rewritten by it): not this run's metrics
    try:
        data = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        return None, []
    if not isinstance(data, Mapping):
        return None, []
    run = data.get("run") or {}
    return data.get("metrics"), list(run.get("nonfinite_metrics") or [])


def _stat_key(path: Path) -> Optional[Tuple[int, ...]]:
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def child_command(args: Sequence[str], cwd: Optional[str] = None) -> List[str]:
    """The command line of a run: ``[sys.executable, "-P", "-m", "torchprim.cli", *args]``.

    ``-P`` (Python >= 3.11) keeps the working folder off the front of ``sys.path``, so that a
    ``platform.py`` or ``json.py`` there cannot shadow the standard library (the user's own
    ``experiment: module:fn`` stays importable: :mod:`torchprim.config` puts the config's folder
    and the working folder on ``sys.path`` itself, after the standard library is imported).
    Python 3.10 has no ``-P`` (and ignores ``PYTHONSAFEPATH``): there a ``-c`` stub drops
    ``sys.path[0]`` (the working folder) and runs the module as ``-m`` would.  Unlike
    ``PYTHONSAFEPATH=1`` in the environment, neither is inherited by the processes a run starts.
    When the working folder ``cwd`` is the one holding the ``torchprim`` package (a source
    checkout, maybe not installed), it stays on ``sys.path``.
    """
    here = Path(__file__).resolve().parent.parent
    if cwd is not None and Path(cwd).resolve() == here:
        return [sys.executable, "-m", "torchprim.cli", *args]
    if sys.version_info >= (3, 11):
        return [sys.executable, "-P", "-m", "torchprim.cli", *args]
    stub = "import sys, runpy; del sys.path[0]; runpy.run_module('torchprim.cli', run_name='__main__', alter_sys=True)"
    return [sys.executable, "-c", stub, *args]


@contextlib.contextmanager
def _without_working_folder():
    """``sys.path`` without the working folder (``""`` or its path, which loading a user's
    experiment puts there) for a while: processes spawned meanwhile (a Dask LocalCluster's
    workers) get this ``sys.path``, and a ``platform.py`` in the working folder must not shadow
    the standard library there either.  The folder holding torchprim itself stays."""
    cwd = os.path.realpath(os.getcwd())
    here = str(Path(__file__).resolve().parent.parent)
    saved = list(sys.path)
    sys.path[:] = [p for p in saved if not (os.path.realpath(p or ".") == cwd and cwd != here)]
    try:
        yield
    finally:
        sys.path[:] = saved


def _clear_earlier_run(out: Path, log: Path) -> bool:
    """Remove ``out`` (a run folder of an earlier sweep into the same ``--out``) and its log, so
    that an ``--overwrite`` sweep's run starts empty: only a real folder (not a link) that has
    its ``seed_<s>.log`` beside it, the pair a sweep writes; anything else is left alone."""
    import shutil

    if out.is_symlink() or not out.is_dir() or log.is_symlink() or not log.is_file():
        return False
    try:
        shutil.rmtree(out)
        log.unlink()
    except OSError:  # cannot: the run still gets --overwrite, and an old metrics.json is never read
        return False
    return True


def run_task(task: SweepTask, stop: Optional[Callable[[], bool]] = None, poll_s: float = 0.25,
             grace_s: float = 20.0) -> Dict[str, Any]:
    """Run one task as its own process and report how it went (never raises for a failed run).

    The command is :func:`child_command` (``python -P -m torchprim.cli *task.args``), with
    ``OMP_NUM_THREADS=1`` unless the environment sets it, stdout and stderr to ``task.log``, in a
    session of its own (a Ctrl-C, SIGTERM or SIGHUP reaches the sweep, which stops its runs).
    When ``stop()`` turns true the run gets SIGINT (it removes what it wrote and exits 130), and
    is killed if still running after ``grace_s``.

    With ``--overwrite`` in ``task.args`` (the sweep's ``--overwrite``), an earlier sweep's run
    folder at ``task.out`` (with its log beside it) is removed first, so a run that now fails
    leaves no old ``config.yaml`` / ``metrics.json`` behind.  Metrics are read only from a run
    that exited 0 or 1 (non-finite metrics) and wrote its ``metrics.json``; a failed run has none.

    Args:
        task: what to run.
        stop: polled every ``poll_s`` seconds; ``None``: never stop.
        poll_s: the polling period.
        grace_s: seconds between SIGINT and SIGKILL.

    Returns:
        A dict: ``point``, ``overrides``, ``seed``, ``status`` (``"ok"``, ``"failed"``,
        ``"nonfinite"`` or ``"stopped"``), ``returncode`` (``int``), ``seconds`` (``float``),
        ``metrics`` (the run's ``metrics.json`` metrics, flattened: ``Dict[str, float]``),
        ``nonfinite`` (``List[str]``), ``error`` (the log's last error line, ``""`` when ok),
        ``folder`` and ``log``.
    """
    out, log = Path(task.out), Path(task.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    args = list(task.args)
    if "--overwrite" in args:  # the sweep was asked to --overwrite: an earlier sweep's run is replaced
        _clear_earlier_run(out, log)
    metrics_before = _stat_key(out / "metrics.json")  # a file the run does not rewrite is not its own
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.pop("TORCHPRIM_RUN_DIR", None)  # never a ddp hand-over from the process that runs the sweep
    cwd = task.cwd if task.cwd and os.path.isdir(task.cwd) else None
    t0 = time.time()
    stopped = False
    with open(log, "wb") as fh:
        proc = subprocess.Popen(child_command(args, cwd or os.getcwd()), stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, cwd=cwd, start_new_session=os.name == "posix")
        try:
            while True:
                try:
                    rc = proc.wait(timeout=poll_s)
                    break
                except subprocess.TimeoutExpired:
                    if stop is not None and not stopped and stop():
                        stopped = True
                        _interrupt(proc)
                        try:
                            rc = proc.wait(timeout=grace_s)
                        except subprocess.TimeoutExpired:
                            proc.kill()
                            rc = proc.wait()
                        break
        except BaseException:  # the thread running this task is interrupted: do not leave the run behind
            _interrupt(proc)
            try:
                proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            raise
    seconds = round(time.time() - t0, 3)
    metrics, nonfinite = _read_metrics(out, metrics_before) if not stopped and rc in (0, 1) else (None, [])
    if stopped:
        status = "stopped"
    elif rc == 0 and metrics is not None:
        status = "ok"
    elif rc == 1 and nonfinite:
        status = "nonfinite"
    else:
        status = "failed"
    flat = flatten_metrics(metrics) if status in ("ok", "nonfinite") and isinstance(metrics, Mapping) else {}
    error = ""
    if status == "nonfinite":
        error = f"non-finite metrics: {', '.join(nonfinite[:6])}"
    elif status == "failed":
        error = _last_error_line(log) or f"exit code {rc}"
        if rc == 0:
            error = f"exit code 0 but no readable metrics.json in {out}"
    elif status == "stopped":
        error = "stopped (the sweep was interrupted)"
    return {"point": task.point, "overrides": dict(task.overrides), "seed": task.seed, "status": status,
            "returncode": int(rc), "seconds": seconds, "metrics": flat, "nonfinite": nonfinite, "error": error,
            "folder": str(out), "log": str(log)}


def _interrupt(proc: subprocess.Popen) -> None:
    try:
        proc.send_signal(signal.SIGINT if os.name == "posix" else signal.SIGTERM)
    except (OSError, ValueError):  # already gone
        pass


def run_local(tasks: Sequence[SweepTask], jobs: int = 1,
              on_done: Optional[Callable[[Dict[str, Any]], None]] = None) -> List[Dict[str, Any]]:
    """Run the tasks on this machine, ``jobs`` processes at a time (``concurrent.futures``).

    On ``KeyboardInterrupt`` the pending tasks are cancelled, the running ones get SIGINT (see
    :func:`run_task`) and are waited for, and the interrupt propagates.

    Args:
        tasks: what to run.
        jobs: how many runs at a time (``>= 1``).
        on_done: called with each result (in the main thread) as it finishes.

    Returns:
        The results of :func:`run_task`, in the order of ``tasks``.
    """
    from concurrent.futures import ThreadPoolExecutor, as_completed

    if int(jobs) < 1:
        raise ValueError(f"--jobs: expected at least 1; given {jobs}")
    stop = threading.Event()
    results: Dict[int, Dict[str, Any]] = {}
    pool = ThreadPoolExecutor(max_workers=int(jobs), thread_name_prefix="torchprim-sweep")
    futures = {pool.submit(run_task, t, stop.is_set): i for i, t in enumerate(tasks)}
    try:
        for fut in as_completed(futures):
            results[futures[fut]] = fut.result()
            if on_done is not None:
                on_done(results[futures[fut]])
    except BaseException:
        stop.set()
        for fut in futures:
            fut.cancel()
        pool.shutdown(wait=True)
        raise
    pool.shutdown(wait=True)
    return [results[i] for i in range(len(tasks))]


def _dask_run(task: SweepTask, event_name: str) -> Dict[str, Any]:
    """:func:`run_task` on a Dask worker, stopped when the sweep sets the Dask event ``event_name``."""
    from distributed import Event

    ev = Event(event_name)
    last = [0.0, False]

    def stop() -> bool:  # ask the scheduler at most once a second
        now = time.time()
        if now - last[0] >= 1.0:
            last[0] = now
            try:
                last[1] = bool(ev.is_set())
            except Exception:  # the scheduler went away: keep running
                pass
        return last[1]

    return run_task(task, stop=stop)


def run_dask(tasks: Sequence[SweepTask], scheduler: Optional[str] = None, jobs: int = 1,
             on_done: Optional[Callable[[Dict[str, Any]], None]] = None, connect_timeout_s: float = 30.0) -> List[Dict[str, Any]]:
    """Run the tasks on a Dask distributed cluster (each task runs its command on a worker).

    Args:
        tasks: what to run.  Every worker needs torchprim installed and the sweep's folder on a
            filesystem it shares with this machine (the runs write there; their metrics come
            back with the results).
        scheduler: an existing scheduler's address (``tcp://host:8786``); ``None``: the
            ``DASK_SCHEDULER_ADDRESS`` environment variable, else a ``distributed.LocalCluster``
            of ``jobs`` single-threaded worker processes, started for these tasks and closed after.
        jobs: the LocalCluster's workers (ignored with a scheduler).
        on_done: called with each result as it finishes.
        connect_timeout_s: how long to try to reach the scheduler.

    Returns:
        The results of :func:`run_task`, in the order of ``tasks``.

    Raises:
        ValueError: dask is not installed, ``jobs < 1``, or the scheduler cannot be reached.
    """
    try:
        import distributed
    except ImportError:
        raise ValueError(DASK_MISSING) from None
    import uuid

    if int(jobs) < 1:
        raise ValueError(f"--jobs: expected at least 1; given {jobs}")
    scheduler = scheduler or os.environ.get(SCHEDULER_ENV) or None
    cluster = None
    try:
        if scheduler:
            try:
                client = distributed.Client(scheduler, timeout=connect_timeout_s)
            except (OSError, TimeoutError) as e:
                raise ValueError(f"cannot reach the Dask scheduler at {scheduler}: {' '.join(str(e).split())}") from None
        else:
            import logging

            with _without_working_folder():  # the spawned workers inherit sys.path (see child_command)
                cluster = distributed.LocalCluster(n_workers=int(jobs), threads_per_worker=1, processes=True,
                                                   dashboard_address=None, silence_logs=logging.ERROR)
            client = distributed.Client(cluster)
    except BaseException:
        if cluster is not None:
            cluster.close()
        raise
    event_name = f"torchprim-sweep-stop-{uuid.uuid4().hex}"
    ev = distributed.Event(event_name, client=client)
    results: Dict[int, Dict[str, Any]] = {}
    futures = []
    try:
        futures = [client.submit(_dask_run, t, event_name, pure=False, key=f"torchprim-run-{t.point}-seed{t.seed}-{uuid.uuid4().hex[:8]}")
                   for t in tasks]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in distributed.as_completed(futures):
            results[index[fut.key]] = fut.result()
            if on_done is not None:
                on_done(results[index[fut.key]])
        return [results[i] for i in range(len(tasks))]
    except BaseException:
        try:
            ev.set()  # the running tasks interrupt their runs ...
            distributed.wait([f for f in futures if not f.done()], timeout=30)  # ... and return
        except Exception:
            pass
        try:
            client.cancel(futures)
        except Exception:
            pass
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_tasks(tasks: Sequence[SweepTask], engine: str = "local", jobs: int = 1, scheduler: Optional[str] = None,
              on_done: Optional[Callable[[Dict[str, Any]], None]] = None) -> List[Dict[str, Any]]:
    """Run the tasks with the engine named ``engine``: :func:`run_local` or :func:`run_dask`.

    Args:
        tasks: what to run.
        engine: ``"local"`` or ``"dask"``.
        jobs: runs at a time (``local``), or the LocalCluster's workers (``dask`` without a
            scheduler).
        scheduler: a Dask scheduler's address (``dask`` only).
        on_done: called with each result as it finishes.

    Returns:
        The results of :func:`run_task`, in the order of ``tasks``.

    Raises:
        ValueError: an unknown engine, a scheduler for the local engine, or a
            :func:`run_dask` error.
    """
    if engine == "local":
        if scheduler:
            raise ValueError("--scheduler is for --engine dask")
        return run_local(tasks, jobs=jobs, on_done=on_done)
    if engine == "dask":
        return run_dask(tasks, scheduler=scheduler, jobs=jobs, on_done=on_done)
    raise ValueError(f"--engine: expected one of {list(ENGINES)}; given {engine!r}")


def discard_unfinished(tasks: Sequence[SweepTask], finished: Iterable[Tuple[str, int]], existed: Iterable[str]) -> int:
    """Remove the folders and logs of the tasks that did not finish (an interrupted sweep), and
    the point folders left empty; never a path in ``existed`` (there before the sweep).

    Args:
        tasks: the sweep's tasks.
        finished: ``(point, seed)`` of the runs that finished (kept).
        existed: paths (``str``) that existed before the sweep.

    Returns:
        How many tasks had not finished.
    """
    import shutil

    finished, existed = set(finished), set(existed)
    for t in tasks:
        if (t.point, t.seed) in finished:
            continue
        for p in (Path(t.out), Path(t.log)):
            if str(p) in existed or not (p.exists() or p.is_symlink()):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                try:
                    p.unlink()
                except OSError:
                    pass
        parent = Path(t.out).parent
        for folder in (parent, parent.parent):  # runs/<point>, then runs
            if str(folder) not in existed:
                try:
                    folder.rmdir()  # only if empty
                except OSError:
                    pass
    return sum((t.point, t.seed) not in finished for t in tasks)


# ---------------------------------------------------------------------------------------------
# Statistics


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> Dict[str, float]:
    """The numeric scalar metrics of a (nested) ``metrics.json`` mapping, keys joined with dots.

    Only ints and floats are kept (bools, strings, lists and ``None`` are skipped; ``metrics.json``
    writes NaN / inf as strings, so they are skipped too).

    Args:
        metrics: e.g. ``{"err": 0.1, "after": {"tau": 2}, "curve": [1, 2]}``.
        prefix: prepended to every key (with a dot).

    Returns:
        ``Dict[str, float]``, e.g. ``{"err": 0.1, "after.tau": 2.0}``.
    """
    out: Dict[str, float] = {}
    for k, v in metrics.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_metrics(v, key))
        elif isinstance(v, numbers.Real) and not isinstance(v, bool):
            out[key] = float(v)
    return out


def _values(values: Iterable[Any], what: str) -> List[float]:
    xs = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise ValueError(f"{what}: expected real numbers; given {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"{what}: expected finite numbers; given {x}")
        xs.append(x)
    return xs


def _check_confidence(confidence: float) -> float:
    if isinstance(confidence, bool) or not isinstance(confidence, numbers.Real) or not 0 < float(confidence) < 1:
        raise ValueError(f"confidence: expected a number in (0, 1), e.g. 0.95; given {confidence!r}")
    return float(confidence)


def mean_interval(values: Sequence[float], confidence: float = 0.95) -> Tuple[float, float, float]:
    """The mean and its Student-t confidence interval ``mean ± t_{(1+c)/2, n-1} s / sqrt(n)``
    (``s`` the sample standard deviation, ddof = 1).

    Args:
        values: ``n >= 2`` finite numbers (a sequence, a 1-D array or tensor's ``tolist()``).
        confidence: the interval's level ``c`` in (0, 1).

    Returns:
        ``(mean, lo, hi)`` floats.

    Raises:
        ValueError: fewer than 2 values (the interval is undefined), a non-finite or non-numeric
            value, or ``confidence`` outside (0, 1).
    """
    from scipy import stats

    c = _check_confidence(confidence)
    if hasattr(values, "tolist"):
        values = values.tolist()
    xs = _values(values, "mean_interval")
    n = len(xs)
    if n < 2:
        raise ValueError(f"mean_interval: needs at least 2 values for an interval; given {n}")
    mean = math.fsum(xs) / n
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    half = float(stats.t.ppf(0.5 + c / 2, n - 1)) * std / math.sqrt(n)
    return mean, mean - half, mean + half


def proportion_interval(successes: int, n: int, confidence: float = 0.95) -> Tuple[float, float, float]:
    """A success rate and its Wilson score interval::

        p = k / n,  z = Phi^-1((1 + c) / 2)
        (p + z^2 / 2n  ±  z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n)

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not empty at 0 / n or n / n.

    Args:
        successes: ``k``, an integer in ``[0, n]``.
        n: the number of trials, an integer ``>= 1``.
        confidence: the interval's level ``c`` in (0, 1).

    Returns:
        ``(p, lo, hi)`` floats, ``0 <= lo <= p <= hi <= 1``.

    Raises:
        ValueError: a non-integer, ``n < 1``, ``successes`` outside ``[0, n]``, or ``confidence``
            outside (0, 1).
    """
    from scipy import stats

    c = _check_confidence(confidence)
    for name, v in (("successes", successes), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            if not (isinstance(v, numbers.Real) and not isinstance(v, bool) and float(v).is_integer()):
                raise ValueError(f"proportion_interval: {name}: expected an integer; given {v!r}")
    k, n = int(successes), int(n)
    if n < 1:
        raise ValueError(f"proportion_interval: n: expected at least 1 trial; given {n}")
    if not 0 <= k <= n:
        raise ValueError(f"proportion_interval: successes: expected 0 <= successes <= n = {n}; given {k}")
    z = float(stats.norm.ppf(0.5 + c / 2))
    p = k / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if k == 0 else min(p, max(0.0, center - half))  # exact at the ends (rounding aside)
    hi = 1.0 if k == n else max(p, min(1.0, center + half))
    return p, lo, hi


def aggregate(values: Sequence[float], confidence: float = 0.95) -> Dict[str, Any]:
    """Mean, sample standard deviation (ddof = 1), count and Student-t interval of some values.

    Args:
        values: ``n >= 1`` finite numbers.
        confidence: the interval's level in (0, 1).

    Returns:
        ``{"mean": float, "std": float | None, "n": int, "lo": float | None, "hi": float | None}``;
        with ``n == 1`` the standard deviation and the interval are undefined: ``None``.

    Raises:
        ValueError: no values, or a non-finite or non-numeric one.
    """
    _check_confidence(confidence)
    if hasattr(values, "tolist"):
        values = values.tolist()
    xs = _values(values, "aggregate")
    if not xs:
        raise ValueError("aggregate: needs at least 1 value")
    if len(xs) == 1:
        return {"mean": xs[0], "std": None, "n": 1, "lo": None, "hi": None}
    mean, lo, hi = mean_interval(xs, confidence)
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (len(xs) - 1))
    return {"mean": mean, "std": std, "n": len(xs), "lo": lo, "hi": hi}


# ---------------------------------------------------------------------------------------------
# Outputs


def summarize(results: Sequence[Mapping[str, Any]], grid: Mapping[str, Sequence[Any]], seeds: Sequence[int],
              confidence: float = 0.95) -> Dict[str, Any]:
    """The sweep's summary (``sweep.json``): the grid, the seeds, every run, and per grid point
    the aggregate (:func:`aggregate`) of every numeric metric over the runs that passed.

    Args:
        results: :func:`run_task` results.
        grid: key -> values.
        seeds: the seeds.
        confidence: the intervals' level.

    Returns:
        A JSON-able dict (no NaN): ``grid``, ``seeds``, ``confidence``, ``points`` (name ->
        overrides), ``runs`` (the results), ``aggregates`` (point -> metric -> ``{mean, std, n,
        lo, hi}``), ``failed`` (``"point seed N: why"`` lines) and ``counts``.
    """
    points: Dict[str, Dict[str, Any]] = {}
    for r in results:
        points.setdefault(r["point"], dict(r["overrides"]))
    aggregates: Dict[str, Dict[str, Any]] = {}
    for name in points:
        ok = [r for r in results if r["point"] == name and r["status"] == "ok"]
        metrics: List[str] = []
        for r in ok:
            metrics += [m for m in r["metrics"] if m not in metrics]
        agg = {}
        for m in metrics:
            xs = [r["metrics"][m] for r in ok if m in r["metrics"] and math.isfinite(r["metrics"][m])]
            if xs:
                agg[m] = aggregate(xs, confidence)
        aggregates[name] = agg
    failed = [f"{r['point']} seed {r['seed']}: {r['error'] or r['status']}" for r in results if r["status"] != "ok"]
    counts = {s: sum(r["status"] == s for r in results) for s in ("ok", "failed", "nonfinite", "stopped")}
    return {"grid": {k: list(v) for k, v in grid.items()}, "seeds": list(seeds), "confidence": confidence,
            "points": points, "runs": [dict(r) for r in results], "aggregates": aggregates, "failed": failed,
            "counts": counts}


def _ci_text(x: Optional[float]) -> Any:
    return "n/a" if x is None else x


GRID_PREFIX = "set."  # sweep.csv's grid-value columns: set.<key> (never clash with point, metric, n, ...)
METRIC_PREFIX = "m."  # sweep_runs.csv's metric columns: m.<metric> (never clash with seed, status, seconds, ...)


def _agg_columns(summary: Mapping[str, Any]) -> Tuple[List[str], List[str]]:
    """(the grid-value columns, the statistics columns) of ``sweep.csv``."""
    pct = f"{100 * summary['confidence']:g}"
    return ([GRID_PREFIX + str(k) for k in summary["grid"]],
            ["metric", "mean", "std", "n", f"ci{pct}_lo", f"ci{pct}_hi"])


def _aggregate_rows(summary: Mapping[str, Any]) -> List[Dict[str, Any]]:
    keys = list(summary["grid"])
    _, stat_cols = _agg_columns(summary)
    rows = []
    for name, agg in summary["aggregates"].items():
        over = summary["points"][name]
        grid = {GRID_PREFIX + str(k): override_text(over[k]) for k in keys}
        if not agg:
            rows.append({"point": name, **grid, **dict(zip(stat_cols, ["(no passing runs)", "n/a", "n/a", 0, "n/a", "n/a"]))})
        for m, a in agg.items():
            values = [m, a["mean"], _ci_text(a["std"]), a["n"], _ci_text(a["lo"]), _ci_text(a["hi"])]
            rows.append({"point": name, **grid, **dict(zip(stat_cols, values))})
    return rows


def _run_rows(summary: Mapping[str, Any]) -> Tuple[List[Dict[str, Any]], List[str]]:
    metrics: List[str] = []
    for r in summary["runs"]:
        metrics += [m for m in r["metrics"] if m not in metrics]
    rows = [{"seed": r["seed"], "point": r["point"], "status": r["status"], "seconds": r["seconds"],
             **{METRIC_PREFIX + m: r["metrics"].get(m, "") for m in metrics}} for r in summary["runs"]]
    return rows, ["seed", "point", "status", "seconds", *(METRIC_PREFIX + m for m in metrics)]


def _csv(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def write_summary(summary: Mapping[str, Any], out_dir, title: str = "sweep") -> Dict[str, Path]:
    """Write ``sweep.json``, ``sweep.md`` (per grid point a table of its metrics' mean, std, n and
    interval; then every run), ``sweep.csv`` (the aggregates, one row per point and metric:
    ``point, set.<key>..., metric, mean, std, n, ci95_lo, ci95_hi``) and ``sweep_runs.csv`` (one
    row per run: ``seed, point, status, seconds, m.<metric>...``) into ``out_dir``, each
    atomically.  The prefixes keep grid keys and metric names (``n``, ``seconds``, ...) apart
    from the fixed columns; ``sweep.json`` uses the plain names.  Undefined values (``n == 1``)
    are ``null`` in the JSON and ``n/a`` in the tables.

    Args:
        summary: as :func:`summarize` returns (extra keys are kept in ``sweep.json``).
        out_dir: the sweep's folder.
        title: the Markdown heading.

    Returns:
        ``{"json": Path, "md": Path, "csv": Path, "runs_csv": Path}``.
    """
    from .outputs import atomic_write_json, atomic_write_text, markdown_table

    out_dir = Path(out_dir)
    pct = f"{100 * summary['confidence']:g}"
    agg_rows = _aggregate_rows(summary)
    grid_cols, stat_cols = _agg_columns(summary)
    run_rows, run_cols = _run_rows(summary)
    c = summary["counts"]
    md = [f"# {title}", "",
          f"{len(summary['runs'])} runs: {c['ok']} passed, {c['failed']} failed, {c['nonfinite']} non-finite"
          + (f", {c['stopped']} stopped" if c.get("stopped") else "") + f"; seeds {summary['seeds']}.",
          f"Aggregates over the passing runs of each grid point: mean, sample std (ddof = 1), n, and the "
          f"{pct} % Student-t interval mean ± t(n-1) std / sqrt(n) (n/a for n = 1).", ""]
    keys = list(summary["grid"])
    for name, agg in summary["aggregates"].items():
        over = summary["points"][name]
        label = ", ".join(f"{k}={override_text(over[k])}" for k in keys) or "the config as it is"
        md += [f"## {name}", "", f"{label}", ""]
        rows = [r for r in agg_rows if r["point"] == name]
        md += [markdown_table(rows, stat_cols).rstrip() if agg else "No passing runs.", ""]
    md += ["## Runs", "", markdown_table(run_rows, run_cols).rstrip(), ""]
    if summary["failed"]:
        md += ["## Failed", ""] + [f"- {f}" for f in summary["failed"]] + [""]
    paths = {"json": out_dir / "sweep.json", "md": out_dir / "sweep.md", "csv": out_dir / "sweep.csv",
             "runs_csv": out_dir / "sweep_runs.csv"}
    atomic_write_text(paths["csv"], _csv(agg_rows, ["point", *grid_cols, *stat_cols]))
    atomic_write_text(paths["runs_csv"], _csv(run_rows, run_cols))
    atomic_write_text(paths["md"], "\n".join(md))
    atomic_write_json(paths["json"], summary)
    return paths


# ---------------------------------------------------------------------------------------------
# Reports: the tables docs/results.md quotes, read back from a finished sweep's sweep.json


def _split_term(term: str, points: Sequence[str]) -> Tuple[str, str]:
    """``"POINT:METRIC"`` -> ``(point, metric)``; a bare ``"METRIC"`` needs a one-point sweep."""
    if not isinstance(term, str) or not term.strip():
        raise ValueError(f"expected POINT:METRIC or METRIC; given {term!r}")
    if ":" in term:
        point, metric = (s.strip() for s in term.split(":", 1))
    elif len(points) == 1:
        point, metric = points[0], term.strip()
    else:
        raise ValueError(f"{term!r}: this sweep has {len(points)} grid points; name one as POINT:METRIC "
                         f"(points: {', '.join(points)})")
    if point not in points:
        raise ValueError(f"{term!r}: expected a grid point of the sweep ({', '.join(points)}); given {point!r}")
    return point, metric


def _run_values(summary: Mapping[str, Any], point: str, metric: str) -> Dict[int, float]:
    """seed -> the metric's value in that point's passing runs (finite values only)."""
    return {int(r["seed"]): float(r["metrics"][metric]) for r in summary["runs"]
            if r["point"] == point and r["status"] == "ok" and metric in r["metrics"]
            and math.isfinite(float(r["metrics"][metric]))}


def paired_difference(summary: Mapping[str, Any], a: str, b: str, confidence: Optional[float] = None) -> Dict[str, Any]:
    """The per-seed difference ``a - b`` of two metrics of a sweep, aggregated over the seeds where
    both runs passed: the paired comparison (two methods inside one run, or two grid points run
    on the same seeds), whose interval is the one that decides "A is better than B".

    Args:
        summary: a sweep's summary (:func:`summarize`, or ``sweep.json`` loaded).
        a: ``"POINT:METRIC"`` (or ``"METRIC"`` in a one-point sweep); metrics as flattened in
            ``sweep.json`` (:func:`flatten_metrics`).
        b: the term subtracted, written like ``a``.
        confidence: the interval's level; ``None``: the sweep's own.

    Returns:
        :func:`aggregate`'s dict of the differences, plus ``"seeds"`` (the paired seeds) and
        ``"positive"`` / ``"negative"`` (how many differences are > 0 / < 0).

    Raises:
        ValueError: an unknown point or metric, or no seed where both passed.
    """
    points = list(summary["points"])
    conf = summary["confidence"] if confidence is None else confidence
    (pa, ma), (pb, mb) = _split_term(a, points), _split_term(b, points)
    va, vb = _run_values(summary, pa, ma), _run_values(summary, pb, mb)
    for v, p, m in ((va, pa, ma), (vb, pb, mb)):
        if not v:
            known = sorted({k for r in summary["runs"] if r["point"] == p for k in r["metrics"]})
            raise ValueError(f"{p}:{m}: no passing run has this metric (metrics: {', '.join(known) or 'none'})")
    seeds = sorted(set(va) & set(vb))
    if not seeds:
        raise ValueError(f"{a} - {b}: no seed where both runs passed")
    d = [va[s] - vb[s] for s in seeds]
    out = aggregate(d, conf)
    out.update(seeds=seeds, positive=sum(x > 0 for x in d), negative=sum(x < 0 for x in d))
    return out


def _fmt(x: Optional[float], digits: int) -> str:
    return "n/a" if x is None else f"{x:.{digits}g}"


def _cell(agg: Optional[Mapping[str, Any]], digits: int) -> str:
    if agg is None:
        return "-"
    if agg["lo"] is None:
        return f"{_fmt(agg['mean'], digits)} (n = 1)"
    return f"{_fmt(agg['mean'], digits)} [{_fmt(agg['lo'], digits)}, {_fmt(agg['hi'], digits)}]"


def report(summary: Mapping[str, Any], metrics: Sequence[str], points: Optional[Sequence[str]] = None,
           diffs: Sequence[Tuple[str, str]] = (), digits: int = 3) -> str:
    """A Markdown report of a sweep: one row per metric, one column per grid point, each cell
    ``mean [lo, hi]`` (the sweep's Student-t interval), then one row per paired difference
    (:func:`paired_difference`) with how many seeds had it positive / negative.

    Args:
        summary: a sweep's summary (``sweep.json`` loaded).
        metrics: metric names (flattened, as in ``sweep.json``); a metric a point lacks shows ``-``.
        points: the grid points (columns) in order; ``None``: all, in the sweep's order.
        diffs: ``(a, b)`` pairs of ``"POINT:METRIC"`` terms.
        digits: significant digits.

    Returns:
        The Markdown text.

    Raises:
        ValueError: an unknown point, a metric no chosen point has, bad ``digits``, or a bad
            difference term.
    """
    from .outputs import markdown_table

    if isinstance(digits, bool) or not isinstance(digits, int) or not 1 <= digits <= 12:
        raise ValueError(f"digits: expected an integer in 1..12; given {digits!r}")
    known = list(summary["points"])
    points = known if points is None else list(points)
    for p in points:
        if p not in known:
            raise ValueError(f"point: expected one of {', '.join(known)}; given {p!r}")
    if not metrics and not diffs:
        raise ValueError("report: expected at least one metric or difference")
    aggs = summary["aggregates"]
    for m in metrics:
        if not any(m in aggs.get(p, {}) for p in points):
            have = sorted({k for p in points for k in aggs.get(p, {})})
            raise ValueError(f"metric {m!r}: no chosen point has it (metrics: {', '.join(have)})")
    pct = f"{100 * summary['confidence']:g}"
    counts = ", ".join(f"{p}: n = {sum(r['point'] == p and r['status'] == 'ok' for r in summary['runs'])}" for p in points)
    lines = [f"Mean [{pct} % Student-t interval] over the passing seeds of each grid point ({counts}).", ""]
    if metrics:
        rows = [{"metric": m, **{p: _cell(aggs.get(p, {}).get(m), digits) for p in points}} for m in metrics]
        lines += [markdown_table(rows, ["metric", *points]).rstrip(), ""]
    if diffs:
        rows = []
        for a, b in diffs:
            d = paired_difference(summary, a, b)
            rows.append({"paired difference": f"{a} - {b}", "mean [interval]": _cell(d, digits),
                         "seeds > 0 / < 0 / n": f"{d['positive']} / {d['negative']} / {d['n']}"})
        lines += [markdown_table(rows, ["paired difference", "mean [interval]", "seeds > 0 / < 0 / n"]).rstrip(), ""]
    return "\n".join(lines)
