"""The ``torchprim`` command: run config-driven experiments.

    torchprim list [--configs DIR]                 # the packaged experiments and their configs
    torchprim show CONFIG                          # every key: default, type, meaning (and the config's value)
    torchprim run CONFIG [key=value ...] [--quick] [--out DIR] [--overwrite] [--seed N]
    torchprim tune CONFIG [...same options]        # a tuning config (its runner sets TUNING = True)
    torchprim sweep CONFIG --seeds 0-9 [--set key=a,b ...] [--jobs N] [--engine local|dask] [--scheduler ADDRESS]
                   [--quick] [--out DIR] [--overwrite]   # seeds x grid, aggregated; see torchprim.sweep
    torchprim bench [--quick] [--out DIR] [--only NAME ...]   # every packaged bench*.yaml -> bench.json / bench.md
    torchprim report SWEEP [--metric M ...] [--point P ...] [--diff A,B ...]   # a finished sweep's table, paired differences

CONFIG is a YAML file or the name of a packaged config (``torchprim run promp_demo``); a file's
``experiment:`` names a packaged experiment or the user's own ``module:function`` (see
torchprim.config.import_experiment).  Everything works from any folder after ``pip install``.

``sweep`` runs ``run`` once per seed and grid point (``--set key=a,b``), each as its own process
(locally, or on a Dask cluster), and writes ``sweep.json`` / ``sweep.md`` / ``sweep.csv``: mean, std,
n and 95 % t-interval of every metric per grid point (exit 1 when a run failed; exit 130 on Ctrl-C,
128 + the signal's number on SIGTERM (143) or SIGHUP (129), each stopping its runs; docs/sweeps.md).

``run`` validates the config, runs its experiment, prints the results table, and writes the
runner's plots, ``metrics.json``, ``results.md`` / ``results.csv`` and, last, ``config.yaml`` (the
resolved config) under ``runs/<name>/<timestamp>/`` (or ``--out``).  A folder holding a
``config.yaml`` therefore holds a finished run.

Outcomes (one line on stderr for each failure, never a traceback unless ``TORCHPRIM_TRACEBACK=1``
is set in the environment):

* exit 0: the run finished and every metric is finite;
* exit 1: the run finished but a metric is NaN or inf (the outputs are written, as evidence, and
  the line names the non-finite metrics), or the runner raised an unexpected error;
* exit 2: a bad command line or config (YAML syntax, unknown key, wrong type, dtype other than
  float32 / float64, a non-finite float, an ``--out`` that is a file, non-empty or uncreatable),
  or a ``ValueError`` from the run;
* exit 130: interrupted (Ctrl-C).

A run that raises or is interrupted removes what it wrote (only that: files that were in an
``--out`` folder before the run are kept), so the same ``--out`` can be used again at once.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import List, Mapping, Optional

__all__ = ["main"]

RUN_DIR_ENV = "TORCHPRIM_RUN_DIR"
TRACEBACK_ENV = "TORCHPRIM_TRACEBACK"  # set (to anything but "" / "0") to see tracebacks of unexpected errors


def _ddp_worker() -> bool:
    """True in a process that Lightning's ddp launcher started (``LOCAL_RANK`` or ``NODE_RANK``
    > 0) for a run whose folder rank 0 made (``TORCHPRIM_RUN_DIR`` inherited)."""
    if RUN_DIR_ENV not in os.environ:
        return False
    return any(int(os.environ.get(k, "0") or 0) > 0 for k in ("LOCAL_RANK", "NODE_RANK"))


def _git_commit(path: Path) -> Optional[str]:
    try:
        out = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _cmd_run(args) -> int:
    from .config import load_experiment, parse_override
    from .outputs import prepare_run_dir

    overrides = dict(parse_override(s) for s in (args.set or []) + (args.overrides or []))
    if args.seed is not None:
        overrides["seed"] = args.seed
    spec = load_experiment(args.config, quick=args.quick, overrides=overrides)
    is_tuning = bool(getattr(spec.module, "TUNING", False))
    if args.command == "tune" and not is_tuning:
        raise ValueError(f"{args.config} runs experiment {spec.experiment!r}, which is not a tuning runner "
                         f"(no TUNING = True); use `torchprim run`")
    if _ddp_worker():
        # a process Lightning's ddp launcher started by re-running this command: it joins the run
        # folder of rank 0 (which alone writes the outputs) instead of making its own
        spec.run(spec.config, out_dir=Path(os.environ[RUN_DIR_ENV]), quick=args.quick)
        return 0
    run_dir = prepare_run_dir(spec.name, root=args.runs_root, out=args.out, overwrite=args.overwrite)
    os.environ[RUN_DIR_ENV] = str(run_dir.path.resolve())  # inherited by ddp worker processes (see _ddp_worker)
    try:
        return _run_and_write(args, spec, run_dir)
    finally:
        os.environ.pop(RUN_DIR_ENV, None)


def _discard_on_failure(run_dir, e: BaseException) -> None:
    """Undo an unfinished run (see torchprim.outputs.RunDir.discard) and note it on the exception."""
    run_dir.discard()
    try:
        e._torchprim_discarded = str(run_dir.path)  # read by main() for its one-line message
    except AttributeError:  # pragma: no cover -- exceptions without a __dict__
        pass


def _run_and_write(args, spec, run_dir) -> int:
    """Run and write the outputs; 0, or 1 (after writing them) when a metric is not finite."""
    bad = _execute(args, spec, run_dir)
    if bad:
        more = f" and {len(bad) - 6} more" if len(bad) > 6 else ""
        print(f"torchprim: error: {spec.name}: the run produced non-finite metrics: {', '.join(bad[:6])}{more}; "
              f"it counts as failed (outputs kept in {run_dir.path} as evidence)", file=sys.stderr)
        return 1
    return 0


def _execute(args, spec, run_dir) -> List[str]:
    """Run ``spec`` into ``run_dir`` and write its outputs (``config.yaml`` last); returns the
    non-finite metrics.  On any exception (KeyboardInterrupt included) what the run wrote is
    removed before the exception propagates."""
    try:
        return _execute_unguarded(args, spec, run_dir.path)
    except BaseException as e:
        _discard_on_failure(run_dir, e)
        raise


def _execute_unguarded(args, spec, out: Path) -> List[str]:
    import yaml

    from . import __version__
    from .outputs import RunResult, atomic_write_json, atomic_write_text, nonfinite_metrics, write_table

    print(f"torchprim {args.command} {spec.name} ({spec.experiment}{', quick' if args.quick else ''}) -> {out}")
    if spec.paper or spec.reproduces:
        print(f"  reproduces: {spec.paper} {spec.reproduces}".rstrip())
    t0 = time.time()
    result = spec.run(spec.config, out_dir=out, quick=args.quick)
    if isinstance(result, Mapping) and not isinstance(result, RunResult):  # a user's function may return its metrics
        result = RunResult(dict(result))
    if not isinstance(result, RunResult):
        raise TypeError(f"experiment {spec.experiment!r} returned {type(result).__name__}; expected RunResult")
    import torch

    meta = {
        "experiment": spec.experiment,
        "config_file": str(spec.path),
        "quick": bool(args.quick),
        "seconds": round(time.time() - t0, 3),
        "torchprim": __version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "git_commit": _git_commit(spec.path.resolve().parent),
        "command": " ".join(sys.argv),
    }
    bad = nonfinite_metrics(result.metrics)
    meta["nonfinite_metrics"] = bad
    atomic_write_json(out / "metrics.json", {"metrics": result.metrics, "rows": result.rows, "files": result.files, "run": meta})
    if result.rows:
        md = write_table(result.rows, out, "results", result.columns)
        print(md, end="")
    cfg_dict = dataclasses.asdict(spec.config)
    # last: a folder with a config.yaml holds a finished run (see torchprim.outputs)
    atomic_write_text(out / "config.yaml", yaml.safe_dump(
        {"experiment": spec.experiment, "paper": spec.paper, "reproduces": spec.reproduces, **cfg_dict},
        sort_keys=False))
    print(f"  done in {meta['seconds']:.1f} s; results in {out}")
    return bad


def machine_info() -> dict:
    """The machine a benchmark ran on: platform, CPU, threads, torch and (when present) the GPU."""
    import torch

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "cuda": None,
            "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MKL_NUM_THREADS")}}
    if torch.cuda.is_available():
        info["cuda"] = {"device": torch.cuda.get_device_name(0), "version": torch.version.cuda}
    return info


def _bench_skip_reason(spec) -> Optional[str]:
    """Why a benchmark cannot run here (``None``: it can)."""
    import torch

    device = str(getattr(spec.config, "device", "cpu"))
    if device.startswith("cuda") and not torch.cuda.is_available():
        return f"needs a CUDA device (config device={device!r}); none here"
    missing = getattr(spec.module, "missing_peers", lambda: [])()
    if missing:
        return f"peer libraries not installed: {', '.join(missing)} (pip install -e '.[bench]')"
    return None


def _cmd_bench(args) -> int:
    import json

    from .config import load_experiment
    from .outputs import prepare_run_dir

    folder = _configs_folder(args.configs)
    configs = sorted(folder.glob("bench*.yaml"))
    if args.only:
        unknown = sorted(set(args.only) - {p.stem for p in configs})
        if unknown:
            raise ValueError(f"unknown benchmarks {unknown}; the benchmark configs are {[p.stem for p in configs]}")
        configs = [p for p in configs if p.stem in args.only]
    if not configs:
        raise ValueError(f"no bench*.yaml configs in {folder}")
    specs = [load_experiment(path, quick=args.quick, overrides={}) for path in configs]  # every config valid before any runs
    run_dir = prepare_run_dir("bench", root=args.runs_root, out=args.out, overwrite=args.overwrite)
    try:
        return _bench_into(args, configs, specs, run_dir.path)
    except BaseException as e:
        _discard_on_failure(run_dir, e)
        raise


def _bench_into(args, configs, specs, out: Path) -> int:
    import json

    from .outputs import atomic_write_json, atomic_write_text, markdown_table, prepare_run_dir

    info = machine_info()
    summary = {"machine": info, "quick": bool(args.quick), "benchmarks": {}, "skipped": {}}
    md = ["# torchprim benchmarks", "", f"Machine: {info['processor']}, {info['cpu_count']} CPUs, torch {info['torch']} "
          f"({info['torch_threads']} threads), {'GPU ' + info['cuda']['device'] if info['cuda'] else 'no GPU'}"
          f"{'; quick sizes (smoke run)' if args.quick else ''}.", ""]
    for path, spec in zip(configs, specs):
        reason = _bench_skip_reason(spec)
        if reason:
            summary["skipped"][path.stem] = reason
            md += [f"## {path.stem}", "", f"Skipped: {reason}.", ""]
            print(f"torchprim bench: skipping {path.stem}: {reason}")
            continue
        sub = out / path.stem
        sub_args = argparse.Namespace(command="bench", quick=args.quick, config=str(path))
        try:
            bad = _execute(sub_args, spec, prepare_run_dir(path.stem, out=sub, overwrite=args.overwrite))
        except Exception as e:  # e.g. an agreement check failed: keep the others and say so
            why = f"{type(e).__name__}: {_one_line(e)}"
            summary.setdefault("failed", {})[path.stem] = why
            md += [f"## {path.stem}", "", f"Failed: {why}", ""]
            print(f"torchprim bench: {path.stem} failed: {why}", file=sys.stderr)
            continue
        if bad:  # outputs kept (evidence), but the benchmark counts as failed
            why = f"non-finite metrics: {', '.join(bad[:6])}"
            summary.setdefault("failed", {})[path.stem] = why
            md += [f"## {path.stem}", "", f"Failed: {why}", ""]
            print(f"torchprim bench: {path.stem} failed: {why}", file=sys.stderr)
            continue
        data = json.loads((sub / "metrics.json").read_text())
        summary["benchmarks"][path.stem] = data
        md += [f"## {path.stem}", "", f"{spec.reproduces}".strip(), "", markdown_table(data["rows"]).rstrip(), ""]
    atomic_write_json(out / "bench.json", summary)
    atomic_write_text(out / "bench.md", "\n".join(md) + "\n")
    failed = summary.get("failed", {})
    print(f"torchprim bench: {len(summary['benchmarks'])} run, {len(summary['skipped'])} skipped, {len(failed)} failed; "
          f"{out / 'bench.md'} and {out / 'bench.json'}")
    return 1 if failed else 0


def _cmd_sweep(args) -> int:
    import importlib.util

    from . import sweep as sw
    from .config import load_experiment, resolve_config
    from .outputs import prepare_run_dir

    seeds = sw.parse_seeds(args.seeds)
    grid = sw.parse_grid(args.set or [])
    if args.jobs < 1:
        raise ValueError(f"--jobs: expected at least 1; given {args.jobs}")
    if args.scheduler and args.engine != "dask":
        raise ValueError("--scheduler is for --engine dask")
    if args.engine == "dask" and importlib.util.find_spec("distributed") is None:
        raise ValueError(sw.DASK_MISSING)
    path = resolve_config(args.config)
    points = sw.grid_points(grid)
    spec = load_experiment(path, quick=args.quick, overrides={})
    if "seed" not in {f.name for f in dataclasses.fields(spec.config)}:
        raise ValueError(f"{path}: experiment {spec.experiment!r} has no `seed` field in its config; a sweep sets the seed of each run")
    for point in points:  # every grid point valid before anything runs
        spec = load_experiment(path, quick=args.quick, overrides={**point, "seed": seeds[0]})
    run_dir = prepare_run_dir(f"{spec.name}-sweep", root=args.runs_root, out=args.out, overwrite=args.overwrite)
    out = run_dir.path.resolve()
    tasks = sw.make_tasks(args.config, points, seeds, out, quick=args.quick, overwrite=args.overwrite)
    existed = {p for t in tasks for p in (t.out, t.log, str(Path(t.out).parent), str(out / "runs")) if os.path.lexists(p)}
    scheduler = args.scheduler or (os.environ.get(sw.SCHEDULER_ENV) if args.engine == "dask" else None)
    where = (f"Dask scheduler {scheduler}" if scheduler else f"a local Dask cluster of {args.jobs} workers") \
        if args.engine == "dask" else f"{args.jobs} local process{'es' if args.jobs > 1 else ''}"
    print(f"torchprim sweep {spec.name} ({spec.experiment}{', quick' if args.quick else ''}): {len(points)} grid "
          f"point{'s' if len(points) != 1 else ''} x {len(seeds)} seed{'s' if len(seeds) != 1 else ''} = {len(tasks)} "
          f"runs on {where} -> {out}", flush=True)
    finished: List[dict] = []
    t0 = time.time()
    left = None
    try:
        with _sweep_signals() as stopping:  # SIGTERM / SIGHUP stop the sweep as Ctrl-C does
            try:
                results = _sweep_with_progress(args, tasks, scheduler, finished)
            except BaseException:
                stopping.append(True)  # a SIGTERM / SIGHUP now is ignored: the sweep is stopping already
                left = sw.discard_unfinished(tasks, [(r["point"], r["seed"]) for r in finished], existed)
                if not finished:
                    run_dir.discard()
                raise
    except KeyboardInterrupt as e:
        if left is None:  # not from the runs (cannot happen but for a Ctrl-C in between)
            raise
        signum = getattr(e, "signum", signal.SIGINT)
        how = "" if signum == signal.SIGINT else f" by {signal.Signals(signum).name}"
        kept = f"; {len(finished)} finished runs kept in {out / 'runs'}" if finished else ""
        print(f"torchprim: interrupted{how}; {left} unfinished run{'s' if left != 1 else ''} cancelled and removed{kept}",
              file=sys.stderr)
        return 128 + int(signum)  # 130 (SIGINT), 143 (SIGTERM), 129 (SIGHUP)
    summary = sw.summarize(results, grid, seeds)
    from . import __version__

    summary = {"config": str(spec.path.resolve()), "name": spec.name, "experiment": spec.experiment,
               "quick": bool(args.quick), "engine": args.engine, "jobs": args.jobs, "scheduler": scheduler,
               "seconds": round(time.time() - t0, 3), "torchprim": __version__, "command": " ".join(sys.argv), **summary}
    paths = sw.write_summary(summary, out, title=f"{spec.name} sweep")
    c = summary["counts"]
    bad = len(results) - c["ok"]
    print(f"torchprim sweep: {c['ok']} of {len(results)} runs passed in {summary['seconds']:.1f} s"
          f"{f'; {bad} failed (listed in sweep.md)' if bad else ''}; {paths['md']}, {paths['json']}, {paths['csv']}")
    return 1 if bad else 0


class _SweepSignal(KeyboardInterrupt):
    """SIGTERM or SIGHUP of a sweep, raised in the main thread: handled as Ctrl-C (``signum`` says which)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


@contextlib.contextmanager
def _sweep_signals():
    """While a sweep runs, SIGTERM and SIGHUP raise :class:`_SweepSignal` in the main thread (the
    Ctrl-C path: pending runs cancelled, running ones stopped, unfinished folders removed); the
    first one only: once one fired, or the caller appended to the list this yields (the sweep is
    stopping), they are ignored.  A signal already ignored (SIGHUP under ``nohup``) stays
    ignored.  The previous handlers are restored afterwards.  Nothing is installed outside the
    main thread (where Python cannot)."""
    names = [n for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n)]
    fired: list = []
    if threading.current_thread() is not threading.main_thread():
        yield fired
        return

    def handler(signum, frame):
        if not fired:
            fired.append(signum)
            raise _SweepSignal(signum)

    old = {}
    try:
        for n in names:
            sig = getattr(signal, n)
            if signal.getsignal(sig) == signal.SIG_IGN:  # e.g. SIGHUP under nohup: still ignored
                continue
            old[sig] = signal.signal(sig, handler)
        yield fired
    finally:
        fired.append(None)  # no raise while the handlers are put back
        for sig, h in old.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)


def _sweep_with_progress(args, tasks, scheduler, finished: List[dict]) -> List[dict]:
    """Run the sweep's tasks with a progress bar (stderr, on a terminal) and one line per
    finished run (stdout; a failed run also gets one ``torchprim: error:`` line on stderr)."""
    from tqdm import tqdm

    from . import sweep as sw

    bar = tqdm(total=len(tasks), unit="run", file=sys.stderr, disable=None, dynamic_ncols=True)

    def done(r: dict) -> None:
        finished.append(r)
        bar.update(1)
        metrics = ", ".join(f"{k}={v:.4g}" for k, v in list(r["metrics"].items())[:4])
        tqdm.write(f"  [{len(finished)}/{len(tasks)}] {r['point']} seed {r['seed']}: {r['status']} "
                   f"({r['seconds']:.1f} s){'  ' + metrics if metrics and r['status'] == 'ok' else ''}", file=sys.stdout)
        if r["status"] != "ok":
            tqdm.write(f"torchprim: error: sweep run {r['point']} seed {r['seed']} {r['status']}: "
                       f"{_one_line(r['error'])} (log: {r['log']})", file=sys.stderr)
        sys.stdout.flush()

    try:
        return sw.run_tasks(tasks, engine=args.engine, jobs=args.jobs, scheduler=scheduler, on_done=done)
    finally:
        bar.close()


def _configs_folder(given: Optional[str]) -> Path:
    """``--configs DIR`` when given, else the packaged configs."""
    if given is None:
        import torchprim_experiments

        folder = torchprim_experiments.configs_dir()
    else:
        folder = Path(given)
    if not folder.is_dir():
        raise ValueError(f"no configs folder at {folder}" + ("" if given is None else " (--configs)"))
    return folder


def _cmd_report(args) -> int:
    import json

    from . import sweep as sw

    path = Path(args.sweep)
    if path.is_dir():
        path = path / "sweep.json"
    if not path.is_file():
        raise ValueError(f"expected a sweep's folder or its sweep.json; given {args.sweep!r} (no such file: {path})")
    try:
        summary = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable sweep.json ({e})") from None
    if not isinstance(summary, dict) or not {"points", "runs", "aggregates", "confidence"} <= set(summary):
        raise ValueError(f"{path}: expected a sweep.json written by `torchprim sweep` (points, runs, aggregates, confidence)")
    diffs = [_diff_terms(d, summary) for d in args.diff or []]
    metrics = [m for item in (args.metric or []) for m in item.split(",") if m.strip()]
    print(sw.report(summary, [m.strip() for m in metrics], points=args.point, diffs=diffs, digits=args.digits), end="")
    return 0


def _diff_terms(text: str, summary: dict) -> tuple:
    """``--diff A,B`` as ``(A, B)``.  A metric name may itself contain commas (paper 002's
    ``conditions.new location: hybrid, adapted force.force_rmse``): then the split is the one comma
    where both sides name a metric of the sweep (``POINT:METRIC`` or ``METRIC``)."""
    parts = text.split(",")
    if len(parts) == 2:
        return parts[0].strip(), parts[1].strip()
    metrics = {m for agg in summary["aggregates"].values() for m in agg}
    points = set(summary["points"])

    def known(term: str) -> bool:
        term = term.strip()
        point, sep, rest = term.partition(":")
        return term in metrics or bool(sep and point in points and rest in metrics)

    splits = [(",".join(parts[:i]).strip(), ",".join(parts[i:]).strip()) for i in range(1, len(parts))]
    good = [ab for ab in splits if known(ab[0]) and known(ab[1])]
    if len(good) != 1:
        why = "no comma splits it into two of the sweep's metrics" if not good else f"{len(good)} commas split it into two metrics"
        raise ValueError(f"--diff: expected A,B (each POINT:METRIC or METRIC); given {text!r} ({why})")
    return good[0]


def _cmd_list(args) -> int:
    from .config import load_yaml, packaged_experiments

    folder = _configs_folder(args.configs)
    paths = sorted(folder.glob("*.yaml"))
    if not paths:
        raise ValueError(f"no *.yaml configs in {folder}")
    known = packaged_experiments()
    where = "" if args.configs is None else f" in {folder}"
    print(f"{'config':24s} {'experiment':22s} {'group':18s} paper: reproduces{where}")
    bad = []
    for p in paths:
        try:
            raw = load_yaml(p)
        except ValueError as e:  # list the others, then fail
            bad.append(_one_line(e))
            print(f"{p.stem:24s} (invalid: {bad[-1]})")
            continue
        exp = str(raw.get("experiment", "?"))
        group = known[exp].split(".")[1] if exp in known else "(own code)"
        text = ": ".join(str(x) for x in (raw.get("paper", ""), raw.get("reproduces", "")) if x)
        print(f"{p.stem:24s} {exp:22s} {group:18s} {' '.join(text.split())}")
    if bad:
        raise ValueError(f"{len(bad)} of {len(paths)} configs could not be read; first: {bad[0]}")
    print("\n`torchprim show NAME` lists a config's keys; `torchprim run NAME --quick` runs it small.")
    return 0


def _cmd_show(args) -> int:
    from .config import describe_config, import_experiment, load_yaml, packaged_experiments, resolve_config

    known = packaged_experiments()
    raw: dict = {}
    try:
        path = resolve_config(args.config)
    except ValueError:
        if args.config not in known:  # an experiment's name with no config of that name
            raise
        path, experiment = None, args.config
    else:
        raw = load_yaml(path)
        experiment = raw.get("experiment")
        if not isinstance(experiment, str):
            raise ValueError(f"{path}: expected `experiment:` naming the runner; given {experiment!r}")
    module, cls, fn = import_experiment(experiment, near=path.resolve().parent if path else None)
    title = f"{path} -> experiment {experiment}" if path else f"experiment {experiment}"
    print(title)
    for k in ("paper", "reproduces"):
        if raw.get(k):
            print(f"  {k}: {' '.join(str(raw[k]).split())}")
    doc = (module.__doc__ or "").strip().split("\n\n")[0]
    if doc:
        print("  " + " ".join(doc.split()))
    rows = describe_config(cls)
    quick = dict(getattr(module, "QUICK", {}) or {})
    own = raw.get("quick") or {}
    if not isinstance(own, dict):
        raise ValueError(f"{path}: quick: expected a mapping of overrides, given {own!r}")
    quick.update(own)
    width = max(len(r["key"]) for r in rows) if rows else 4
    print(f"\n  {'key':{width}s}  {'type':26s} default   [this config: value]   (quick: value)")
    for r in rows:
        here = f"   [this config: {_yaml_flow(raw[r['key']])}]" if r["key"] in raw else ""
        q = f"   (quick: {_yaml_flow(quick[r['key']])})" if r["key"] in quick else ""
        print(f"  {r['key']:{width}s}  {r['type']:26s} {r['default']}{here}{q}")
        print(f"  {'':{width}s}    {r['meaning'] or '(no description)'}")
    return 0


def _yaml_flow(v) -> str:
    import yaml

    from .config import _plain

    return yaml.safe_dump(_plain(v), default_flow_style=True, width=10_000).strip().removesuffix("...").strip()


RUN_EPILOG = f"""\
overrides: KEY=VALUE (or --set KEY=VALUE), VALUE in YAML syntax and checked against the
  runner's config fields: n_demos=8  via_noise=1e-4  via_sigmas=[2, -1.5]  flag=true

exit codes:
  0    the run finished and every metric is finite
  1    a metric is NaN or inf (the outputs are kept as evidence), or the run raised
  2    a bad command line or config (the message says which key and why), or a
       value the run refused (ValueError)
  130  interrupted
A run that raises or is interrupted removes what it wrote (never files that were in --out
before), so the same --out can be reused. Set {TRACEBACK_ENV}=1 to see tracebacks.
"""


SWEEP_EPILOG = """\
Each grid point x seed is `torchprim run CONFIG --seed S --set k=v ... --out OUT/runs/<point>/seed_S`
(its output in OUT/runs/<point>/seed_S.log), OMP_NUM_THREADS=1 unless set. Every grid point is
checked against the config before anything runs. OUT holds sweep.json, sweep.md, sweep.csv (mean,
std, n, 95% t-interval per point and metric) and sweep_runs.csv (one row per run).

exit codes:
  0    every run passed
  1    a run failed or produced NaN / inf metrics (the others are aggregated)
  2    a bad command line, config or grid value
  130  interrupted (Ctrl-C): pending runs cancelled, running ones stopped, unfinished
       run folders removed; the same on SIGTERM (exit 143) and SIGHUP (exit 129)
With --overwrite every run gets --overwrite, and an earlier sweep's run folder (and its log)
is removed before its run starts. Tables: sweep.csv has set.<key> columns for the grid values,
sweep_runs.csv m.<metric> columns for the metrics.
See docs/sweeps.md for running on a Dask cluster (dask scheduler / dask worker, SLURM).
"""


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    ap = argparse.ArgumentParser(prog="torchprim", description="The torchprim command: run config-driven experiments.",
                                 epilog="`torchprim run --help` for a run's options, exit codes and overrides.")
    ap.add_argument("--version", action="version", version=f"torchprim {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    for name, text in (("run", "run an experiment config"),
                       ("tune", "run a tuning config (gradient-based tuning with Lightning; see torchprim.tuning)")):
        r = sub.add_parser(name, help=text, description=text, epilog=RUN_EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        r.add_argument("config", help="a YAML config file, or a packaged config's name (see `torchprim list`)")
        r.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE",
                       help="override config values (YAML syntax: n=3, noise=1e-4, x=[1, 2], flag=true)")
        r.add_argument("--seed", type=int, default=None, help="override the config's seed")
        r.add_argument("--quick", action="store_true", help="shrink every size (CI smoke run)")
        r.add_argument("--out", default=None, help="write here instead of runs/<name>/<timestamp>/")
        r.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
        r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (YAML syntax)")
        r.add_argument("--runs-root", default="runs", help="parent folder of timestamped runs (default: runs)")
        r.set_defaults(func=_cmd_run)
    b = sub.add_parser("bench", help="run every benchmark config (configs/bench*.yaml); bench.json and bench.md")
    b.add_argument("--quick", action="store_true", help="tiny sizes (smoke run)")
    b.add_argument("--out", default=None, help="write here instead of runs/bench/<timestamp>/")
    b.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    b.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these benchmarks (config stems)")
    b.add_argument("--configs", default=None, help="folder with the bench*.yaml configs (default: the packaged ones)")
    b.add_argument("--runs-root", default="runs", help="parent folder of timestamped runs (default: runs)")
    b.set_defaults(func=_cmd_bench)
    sw = sub.add_parser("sweep", help="run a config over seeds (and a grid of --set values); aggregated tables",
                        description="Run a config for every seed and grid point, each run its own `torchprim run`\n"
                                    "process, and aggregate the metrics (mean, std, n, 95% t-interval).",
                        epilog=SWEEP_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sw.add_argument("config", help="a YAML config file, or a packaged config's name (see `torchprim list`)")
    sw.add_argument("--seeds", required=True, metavar="SEEDS", help="the seeds: 0-9, 0,3,5 or 0-2,7")
    sw.add_argument("--set", action="append", metavar="KEY=A,B,...",
                    help="a grid axis: the values of KEY (a YAML list without brackets: n=3,5  sig=[1,2],[3,4]); repeatable")
    sw.add_argument("--jobs", type=int, default=1, help="runs at a time (local), or local Dask workers (default: 1)")
    sw.add_argument("--engine", choices=["local", "dask"], default="local",
                    help="local: processes on this machine; dask: a Dask cluster (pip install 'torchprim[cluster]')")
    sw.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="the Dask scheduler, tcp://host:8786 (default: $DASK_SCHEDULER_ADDRESS, else a local cluster)")
    sw.add_argument("--quick", action="store_true", help="shrink every size (CI smoke run)")
    sw.add_argument("--out", default=None, help="write here instead of runs/<name>-sweep/<timestamp>/")
    sw.add_argument("--overwrite", action="store_true", help="allow a non-empty --out folder")
    sw.add_argument("--runs-root", default="runs", help="parent folder of timestamped sweeps (default: runs)")
    sw.set_defaults(func=_cmd_sweep)
    rp = sub.add_parser("report", help="a finished sweep's metrics as mean [interval] per grid point, and paired differences",
                        description="Print a Markdown table of a finished sweep (its folder or sweep.json): one row per\n"
                                    "--metric, one column per grid point, each cell mean [95% t-interval]; and per --diff A,B\n"
                                    "the per-seed difference A - B (POINT:METRIC terms) aggregated over the paired seeds.",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    rp.add_argument("sweep", help="a sweep's --out folder, or its sweep.json")
    rp.add_argument("--metric", action="append", metavar="M[,M...]", help="metrics to show (flattened names, as in sweep.json)")
    rp.add_argument("--point", action="append", metavar="POINT", help="grid points to show, in order (default: all)")
    rp.add_argument("--diff", action="append", metavar="A,B", help="a paired difference A - B; A, B are POINT:METRIC (or METRIC in a one-point sweep)")
    rp.add_argument("--digits", type=int, default=3, help="significant digits (default: 3)")
    rp.set_defaults(func=_cmd_report)
    ls = sub.add_parser("list", help="list the packaged experiment configs (or those in --configs DIR)")
    ls.add_argument("--configs", default=None, help="a folder of configs to list instead of the packaged ones")
    ls.set_defaults(func=_cmd_list)
    sh = sub.add_parser("show", help="every key of a config: default, type, meaning, and the config's own value")
    sh.add_argument("config", help="a packaged config or experiment name, or a YAML file")
    sh.set_defaults(func=_cmd_show)
    return ap


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _where(e: BaseException) -> str:
    """``file:line`` of the innermost frame of ``e``'s traceback."""
    tb = traceback.extract_tb(e.__traceback__)
    return f"{tb[-1].filename}:{tb[-1].lineno}" if tb else "?"


def main(argv: Optional[List[str]] = None) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")  # headless plots
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value overrides may also follow options (argparse stops collecting positionals at them);
    # for run / tune a stray word is taken as an override, so that its error says key=value
    if args.command in ("run", "tune"):
        overrides = [e for e in extra if not e.startswith("-")]
    else:
        overrides = []
    unknown = [e for e in extra if e not in overrides]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if args.command in ("run", "tune"):
        args.overrides = list(args.overrides or []) + overrides
    try:
        rc = args.func(args)
        sys.stdout.flush()
        return rc
    except ValueError as e:
        kept = getattr(e, "_torchprim_discarded", None)
        print(f"torchprim: error: {_one_line(e)}{f' (the unfinished run was removed from {kept})' if kept else ''}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        kept = getattr(e, "_torchprim_discarded", None)
        print(f"torchprim: interrupted{f'; the unfinished run was removed from {kept}' if kept else ''}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `torchprim list | head -1`: the reader went away
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):
            pass
        return 1
    except Exception as e:  # a runner's (or torch's) unexpected error: one line, exit 1
        if os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
            traceback.print_exc()
        kept = getattr(e, "_torchprim_discarded", None)
        print(f"torchprim: error: {type(e).__name__}: {_one_line(e)} (at {_where(e)}"
              f"{f'; the unfinished run was removed from {kept}' if kept else ''}; set {TRACEBACK_ENV}=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
