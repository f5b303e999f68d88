"""`torchprim sweep` and torchprim.sweep: seeds and grids, intervals against scipy, local and Dask
sweeps of a toy experiment whose metrics are known exactly, and one packaged config."""

import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from torchprim import sweep as sw
from torchprim.cli import main
from torchprim.config import parse_override

# A user experiment beside its config (as tests/test_cli.py's TOY): metric m = (seed + 1) * x, so
# every aggregate is known; m in fail_at raises, m == nan_at gives inf (a non-finite run).
TOY = '''
import dataclasses
import time
from typing import Tuple

from torchprim.outputs import RunResult, atomic_write_text

@dataclasses.dataclass(frozen=True)
class Config:
    seed: int = 0
    x: float = 1.0
    fail_at: Tuple[float, ...] = ()
    nan_at: float = -1.0
    sleep: float = 0.0

def run(cfg, out_dir, quick=False):
    atomic_write_text(out_dir / "started.txt", "started")
    time.sleep(cfg.sleep)
    m = (cfg.seed + 1) * cfg.x
    if m in cfg.fail_at:
        raise RuntimeError(f"boom at m={m}")
    if m == cfg.nan_at:
        m = float("inf")
    return RunResult({"m": m, "nested": {"sq": m * m, "flag": True, "name": "toy"}, "curve": [m, m]}, [{"m": m}])
'''

NOSEED = '''
import dataclasses

@dataclasses.dataclass(frozen=True)
class Config:
    x: float = 1.0

def run(cfg, out_dir, quick=False):
    return {"x": cfg.x}
'''


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweeprepo") / "configs"
    root.mkdir()
    (root / "toy_sweep.py").write_text(TOY)
    (root / "toy_sweep.yaml").write_text("experiment: toy_sweep\nfail_at: [2.5]\nnan_at: 5.0\n")
    (root / "toy_noseed.py").write_text(NOSEED)
    (root / "toy_noseed.yaml").write_text("experiment: toy_noseed\n")
    return root / "toy_sweep.yaml"


# ---------------------------------------------------------------------------------------------
# Command-line values


@pytest.mark.parametrize("text, seeds", [("0-9", list(range(10))), ("0,3,5", [0, 3, 5]), ("0-2,7", [0, 1, 2, 7]),
                                         ("4", [4]), (" 1 - 3 , 9 ", [1, 2, 3, 9]), ("5-5", [5]), ("10,2", [10, 2])])
def test_parse_seeds(text, seeds):
    assert sw.parse_seeds(text) == seeds


@pytest.mark.parametrize("text, msg", [("", "expected seeds like"), ("a", "is not a seed"), ("1.5", "is not a seed"),
                                       ("0-2,", "is not a seed"), ("-1", "non-negative"), ("2--1", "non-negative"),
                                       ("3-1", "ends before it starts"), ("0-2,2", "[2] given more than once"),
                                       ("1,1", "given more than once"), ("0-", "is not a seed")])
def test_parse_seeds_errors(text, msg):
    with pytest.raises(ValueError, match="--seeds") as e:
        sw.parse_seeds(text)
    assert msg in str(e.value)


def test_parse_grid_points_names_and_override_text():
    grid = sw.parse_grid(["n=3,5", "sig=[1,2],[3,4]", "mode=ok", "eps=1e-4,.5e1", "name=a b,'1e-4'"])
    assert grid == {"n": [3, 5], "sig": [[1, 2], [3, 4]], "mode": ["ok"], "eps": [1e-4, 5.0], "name": ["a b", "1e-4"]}
    assert sw.parse_grid([]) == {}
    points = sw.grid_points({"n": [3, 5], "sig": [1, 2]})
    assert points == [{"n": 3, "sig": 1}, {"n": 3, "sig": 2}, {"n": 5, "sig": 1}, {"n": 5, "sig": 2}]
    assert sw.grid_points({}) == [{}]
    assert sw.point_names([{"n": 3, "sig": 1}, {}]) == ["n-3_sig-1", "default"]
    names = sw.point_names(sw.grid_points(grid))
    assert len(set(names)) == len(names) == 16
    assert all(n and all(c.isalnum() or c in "._+-~" for c in n) for n in names)
    assert sw.point_names([{"sig": [1, 2]}, {"sig": [-1.5, 2]}, {"name": "a/b"}]) == ["sig-1-2", "sig-m1.5-2", "name-a-b"]
    assert sw.point_names([{"v": "a b"}, {"v": "a-b"}]) == ["v-a-b", "v-a-b~2"]  # clashes get a suffix
    # the override text of every value reads back as the same value (strings stay strings)
    for v in (3, -1.5, 1e-10, "ok", "1e-4", "a b", True, None, [1, [2.5, "x"]], {"a": 1}, float("inf")):
        assert parse_override(f"k={sw.override_text(v)}")[1] == v


def test_point_names_keep_the_sign_and_differ_in_more_than_case():
    # a minus sign is spelled "m": never dropped, so the names do not depend on the order given
    assert sw.point_names([{"x": 1}, {"x": -1}]) == ["x-1", "x-m1"]
    assert sw.point_names([{"x": -1}, {"x": 1}]) == ["x-m1", "x-1"]
    assert sw.point_names([{"x": -2.5}, {"x": float("-inf")}, {"x": 1e-4}]) == ["x-m2.5", "x-m.inf", "x-0.0001"]
    assert sw.point_names([{"s": "-a"}, {"s": "a"}, {"s": " a "}]) == ["s--a", "s-a", "s-a~2"]  # a string's own "-" stays
    # mode-A and mode-a would be one folder on a case-insensitive filesystem (macOS, Windows)
    assert sw.point_names([{"mode": "A"}, {"mode": "a"}, {"mode": "B"}]) == ["mode-A", "mode-a~2", "mode-B"]


def test_parse_seeds_is_linear_and_grid_dates_stay_text():
    t0 = time.perf_counter()
    assert len(sw.parse_seeds("0-29999")) == 30000  # seeds.count per seed: seconds; a set: milliseconds
    assert time.perf_counter() - t0 < 0.5
    with pytest.raises(ValueError, match=r"\[5\] given more than once"):
        sw.parse_seeds("0-29999,5")
    # a YAML date / timestamp is kept as written (a JSON-able string), not a datetime.date
    grid = sw.parse_grid(["mode=2024-01-01,2024-01-01T10:00:00Z,3"])
    assert grid == {"mode": ["2024-01-01", "2024-01-01T10:00:00Z", 3]}
    assert sw.override_text(grid["mode"][0]) == '"2024-01-01"'


@pytest.mark.parametrize("sets, msg", [(["n"], "expected key=a,b,c"), (["=1,2"], "empty key"),
                                       (["n=1", "n=2"], "given twice"), (["seed=1,2"], "--seeds"),
                                       (["n="], "no values"), (["n=[1,2"], "is not a YAML list"),
                                       (["n=1,2,1"], "given more than once")])
def test_parse_grid_errors(sets, msg):
    with pytest.raises(ValueError, match="--set") as e:
        sw.parse_grid(sets)
    assert msg in str(e.value)


# ---------------------------------------------------------------------------------------------
# Statistics


def test_aggregate_and_mean_interval_match_numpy_and_scipy(rng):
    for n in (2, 3, 7, 40):
        x = rng.normal(3.0, 2.0, size=n)
        a = sw.aggregate(x.tolist())
        lo, hi = stats.t.interval(0.95, n - 1, loc=x.mean(), scale=stats.sem(x))
        assert a["n"] == n
        assert a["mean"] == pytest.approx(x.mean(), rel=1e-12)
        assert a["std"] == pytest.approx(x.std(ddof=1), rel=1e-12)
        assert (a["lo"], a["hi"]) == pytest.approx((lo, hi), rel=1e-12)
        mean, lo9, hi9 = sw.mean_interval(x, confidence=0.9)  # an array works too
        assert (mean, lo9, hi9) == pytest.approx((x.mean(), *stats.t.interval(0.9, n - 1, loc=x.mean(), scale=stats.sem(x))))
    assert sw.aggregate([2.5]) == {"mean": 2.5, "std": None, "n": 1, "lo": None, "hi": None}  # undefined: None, no NaN
    assert sw.aggregate([1, 1, 1]) == {"mean": 1.0, "std": 0.0, "n": 3, "lo": 1.0, "hi": 1.0}
    for bad, msg in [([], "at least 1"), ([1.0, float("nan")], "finite"), ([1, "2"], "real numbers"), ([True, 1], "real")]:
        with pytest.raises(ValueError, match=msg):
            sw.aggregate(bad)
    for bad, msg in [([1.0], "at least 2"), ([], "at least 2"), ([1.0, math.inf], "finite")]:
        with pytest.raises(ValueError, match=msg):
            sw.mean_interval(bad)
    for c in (0, 1, 1.5, -0.1, True, "0.95"):
        with pytest.raises(ValueError, match="confidence"):
            sw.mean_interval([1.0, 2.0], confidence=c)


def _wilson(k, n, c):
    z = stats.norm.ppf(0.5 + c / 2)
    p = k / n
    center = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z / (1 + z**2 / n) * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    return p, center - half, center + half


def test_proportion_interval_is_the_wilson_score_interval():
    # known values (95 %): 0/10, 10/10, 5/10
    assert sw.proportion_interval(0, 10) == pytest.approx((0.0, 0.0, 0.2775328), abs=1e-6)
    assert sw.proportion_interval(10, 10) == pytest.approx((1.0, 0.7224672, 1.0), abs=1e-6)
    assert sw.proportion_interval(5, 10) == pytest.approx((0.5, 0.2365931, 0.7634069), abs=1e-6)
    for n in (1, 2, 10, 37, 1000):
        for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
            for c in (0.8, 0.95, 0.99):
                p, lo, hi = sw.proportion_interval(k, n, c)
                assert (p, lo, hi) == pytest.approx(_wilson(k, n, c), abs=1e-12)
                assert 0.0 <= lo <= p <= hi <= 1.0
    assert sw.proportion_interval(np.int64(3), 10.0) == pytest.approx(_wilson(3, 10, 0.95), abs=1e-12)
    for args, msg in [((11, 10), "successes"), ((-1, 10), "successes"), ((0, 0), "at least 1"),
                      ((1.5, 10), "integer"), ((True, 10), "integer"), ((1, "10"), "integer")]:
        with pytest.raises(ValueError, match=msg):
            sw.proportion_interval(*args)
    with pytest.raises(ValueError, match="confidence"):
        sw.proportion_interval(1, 10, confidence=95)


def test_flatten_metrics_keeps_numeric_scalars_only():
    m = {"a": 1, "b": 2.5, "c": {"d": 3, "e": {"f": -1.0}, "g": "text"}, "flag": True, "curve": [1, 2], "none": None,
         "inf": "inf", "i": np.int64(4)}
    assert sw.flatten_metrics(m) == {"a": 1.0, "b": 2.5, "c.d": 3.0, "c.e.f": -1.0, "i": 4.0}


# ---------------------------------------------------------------------------------------------
# Sweeps of the toy experiment

SWEEP = ["--seeds", "0-1", "--set", "x=1,2.5", "--jobs", "2"]
# m = (seed + 1) * x: x=1 gives m = 1, 2 (both pass); x=2.5 gives 2.5 (raises) and 5 (inf: non-finite)
PASSING = {"x-1": [1.0, 2.0]}


def _check_toy_sweep(out: Path) -> dict:
    s = json.loads((out / "sweep.json").read_text())
    assert s["grid"] == {"x": [1, 2.5]} and s["seeds"] == [0, 1] and s["confidence"] == 0.95
    status = {(r["point"], r["seed"]): r["status"] for r in s["runs"]}
    assert status == {("x-1", 0): "ok", ("x-1", 1): "ok", ("x-2.5", 0): "failed", ("x-2.5", 1): "nonfinite"}
    assert s["counts"] == {"ok": 2, "failed": 1, "nonfinite": 1, "stopped": 0}
    assert any("boom at m=2.5" in f for f in s["failed"]) and any("m=inf" in f for f in s["failed"])
    assert s["aggregates"]["x-2.5"] == {}  # no passing run
    agg = s["aggregates"]["x-1"]
    assert set(agg) == {"m", "nested.sq"}  # lists, strings and bools are not aggregated
    for metric, xs in (("m", np.array([1.0, 2.0])), ("nested.sq", np.array([1.0, 4.0]))):
        a = agg[metric]
        half = stats.t.ppf(0.975, len(xs) - 1) * xs.std(ddof=1) / np.sqrt(len(xs))
        assert a["n"] == 2 and a["mean"] == pytest.approx(xs.mean(), rel=1e-14)
        assert a["std"] == pytest.approx(xs.std(ddof=1), rel=1e-14)
        assert (a["lo"], a["hi"]) == pytest.approx((xs.mean() - half, xs.mean() + half), rel=1e-14)
    assert "NaN" not in (out / "sweep.json").read_text()
    # every run's folder and its log beside it; a run that raised leaves no folder (torchprim run removes it)
    for (point, seed), st in status.items():
        assert (out / "runs" / point / f"seed_{seed}.log").is_file()
        assert (out / "runs" / point / f"seed_{seed}" / "config.yaml").is_file() == (st != "failed")
    assert "boom at m=2.5" in (out / "runs" / "x-2.5" / "seed_0.log").read_text()
    # the tables
    csv = (out / "sweep.csv").read_text().splitlines()
    assert csv[0] == "point,set.x,metric,mean,std,n,ci95_lo,ci95_hi" and len(csv) == 4
    half = stats.t.ppf(0.975, 1) * np.std([1.0, 2.0], ddof=1) / np.sqrt(2)
    row = dict(zip(csv[0].split(","), next(r for r in csv if r.startswith("x-1,1,m,")).split(",")))
    assert float(row["mean"]) == 1.5 and float(row["ci95_lo"]) == pytest.approx(1.5 - half, rel=1e-14)
    assert float(row["ci95_hi"]) == pytest.approx(1.5 + half, rel=1e-14) and row["n"] == "2"
    assert "x-2.5,2.5,(no passing runs),n/a,n/a,0,n/a,n/a" in csv
    runs_csv = (out / "sweep_runs.csv").read_text().splitlines()
    assert runs_csv[0] == "seed,point,status,seconds,m.m,m.nested.sq" and len(runs_csv) == 5
    md = (out / "sweep.md").read_text()
    assert "## x-1" in md and "## x-2.5" in md and "No passing runs." in md and "## Runs" in md and "boom at m=2.5" in md
    return s


def test_summary_tables_write_n_a_for_one_value_and_null_in_json(tmp_path):
    runs = [{"point": "a-1", "overrides": {"a": 1}, "seed": s, "status": st, "returncode": rc, "seconds": 1.0,
             "metrics": m, "nonfinite": [], "error": "" if st == "ok" else "boom", "folder": "", "log": ""}
            for s, st, rc, m in [(0, "ok", 0, {"m": 2.0, "k": 1.0}), (1, "failed", 1, {}), (2, "ok", 0, {"m": 4.0})]]
    summary = sw.summarize(runs, {"a": [1]}, [0, 1, 2])
    assert summary["aggregates"]["a-1"]["m"]["n"] == 2 and summary["aggregates"]["a-1"]["k"] == {
        "mean": 1.0, "std": None, "n": 1, "lo": None, "hi": None}
    assert summary["failed"] == ["a-1 seed 1: boom"]
    paths = sw.write_summary(summary, tmp_path)
    data = json.loads(paths["json"].read_text())
    assert data["aggregates"]["a-1"]["k"]["lo"] is None and "NaN" not in paths["json"].read_text()
    assert "a-1,1,k,1.0,n/a,1,n/a,n/a" in paths["csv"].read_text().splitlines()
    assert "| k | 1 | n/a | 1 | n/a | n/a |" in paths["md"].read_text()
    assert paths["runs_csv"].read_text().splitlines()[2] == "1,a-1,failed,1.0,,"


def test_grid_keys_and_metrics_named_like_columns_keep_their_own_columns(tmp_path):
    """A grid key `n` / `metric` / `point` and metrics `seconds` / `seed` / `status` / `point`:
    the tables prefix them (set.<key>, m.<metric>), so nothing is overwritten or dropped."""
    over = {"n": 7, "metric": "a", "point": 1}
    mets = {"seconds": 3.0, "seed": 5.0, "status": 1.0, "point": 2.0}
    runs = [{"point": "p", "overrides": over, "seed": s, "status": "ok", "returncode": 0, "seconds": 10.0 + s,
             "metrics": {k: v + s for k, v in mets.items()}, "nonfinite": [], "error": "", "folder": "", "log": ""}
            for s in (0, 1)]
    summary = sw.summarize(runs, {k: [v] for k, v in over.items()}, [0, 1])
    paths = sw.write_summary(summary, tmp_path)
    csv = paths["csv"].read_text().splitlines()
    assert csv[0] == "point,set.n,set.metric,set.point,metric,mean,std,n,ci95_lo,ci95_hi"
    import csv as csvlib

    row = next(r for r in csvlib.DictReader(csv) if r["metric"] == "seconds")
    assert row["point"] == "p" and row["set.n"] == "7" and row["set.metric"] == '"a"' and row["set.point"] == "1"
    assert row["metric"] == "seconds" and float(row["mean"]) == 3.5 and row["n"] == "2"  # the count, not the grid's n
    runs_csv = paths["runs_csv"].read_text().splitlines()
    assert runs_csv[0] == "seed,point,status,seconds,m.seconds,m.seed,m.status,m.point"
    assert runs_csv[2] == "1,p,ok,11.0,4.0,6.0,2.0,3.0"  # wall time and the metrics both kept
    md = paths["md"].read_text()
    assert "| metric | mean | std | n | ci95_lo | ci95_hi |" in md  # the count column is there
    assert "| seconds | 3.5 |" in md and "n=7, metric=\"a\", point=1" in md
    assert "| seed | point | status | seconds | m.seconds | m.seed | m.status | m.point |" in md
    assert json.loads(paths["json"].read_text())["runs"][1]["metrics"]["seconds"] == 4.0  # the JSON: plain names


def test_runs_get_the_sweeps_own_overwrite_and_a_safe_sys_path(tmp_path, monkeypatch):
    """--overwrite reaches a run only when the sweep was given it (not because its folder is
    non-empty), and the run's Python leaves the working folder off the front of sys.path."""
    calls = []

    class FakePopen:
        def __init__(self, cmd, **kw):
            calls.append(cmd)

        def wait(self, timeout=None):
            return 2

    monkeypatch.setattr(sw.subprocess, "Popen", FakePopen)
    for overwrite in (False, True):
        (task,) = sw.make_tasks("cfg.yaml", [{"x": 1}], [0], tmp_path / f"o{overwrite}", overwrite=overwrite, cwd=str(tmp_path))
        Path(task.out).mkdir(parents=True, exist_ok=True)
        (Path(task.out) / "user.txt").write_text("mine")  # a non-empty folder the sweep did not make (no log)
        r = sw.run_task(task)
        assert r["status"] == "failed" and r["metrics"] == {} and r["returncode"] == 2
        assert ("--overwrite" in calls[-1]) == overwrite
        assert (Path(task.out) / "user.txt").read_text() == "mine"  # not an earlier sweep's run: kept
    if sys.version_info >= (3, 11):
        assert calls[-1][:4] == [sys.executable, "-P", "-m", "torchprim.cli"]
    else:
        assert calls[-1][1] == "-c" and "del sys.path[0]" in calls[-1][2]


@pytest.fixture(scope="module")
def local_sweep(toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "sweep"
    import io
    from contextlib import redirect_stderr, redirect_stdout

    so, se = io.StringIO(), io.StringIO()
    with redirect_stdout(so), redirect_stderr(se):
        rc = main(["sweep", str(toy), *SWEEP, "--out", str(out)])
    return out, rc, so.getvalue(), se.getvalue()


def test_local_sweep_aggregates_exactly_and_reports_the_failures(local_sweep):
    out, rc, stdout, stderr = local_sweep
    assert rc == 1  # a run failed / came out non-finite: the others are aggregated
    _check_toy_sweep(out)
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr and len(lines) == 2, stderr  # one line per failed run
    assert all(ln.startswith("torchprim: error: sweep run x-2.5 seed ") for ln in lines)
    assert sum("/4] " in ln for ln in stdout.splitlines()) == 4  # one line per finished run
    assert "2 of 4 runs passed" in stdout


def test_sweep_never_overwrites_without_asking(local_sweep, toy, capsys):
    out = local_sweep[0]
    before = (out / "sweep.json").read_text()
    assert main(["sweep", str(toy), *SWEEP, "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "sweep.json").read_text() == before


def test_bad_input_exits_2_before_anything_runs(toy, tmp_path, capsys):
    out = tmp_path / "o"
    for argv, msg in [(["--seeds", "0-1", "--set", "xx=1,2"], "unknown key(s) ['xx']; valid keys are"),
                      (["--seeds", "0-1", "--set", "x=1,abc"], "x: expected float, given 'abc'"),
                      (["--seeds", "0-1", "--set", "x=1,nan"], "expected a finite float"),
                      (["--seeds", "0", "--set", "x=2024-01-01"], "x: expected float, given '2024-01-01'"),
                      (["--seeds", "3-1"], "ends before it starts"),
                      (["--seeds", "0,0"], "given more than once"),
                      (["--seeds", "0", "--set", "seed=1,2"], "--seeds"),
                      (["--seeds", "0", "--jobs", "0"], "--jobs"),
                      (["--seeds", "0", "--scheduler", "tcp://127.0.0.1:1"], "--engine dask")]:
        assert main(["sweep", str(toy), *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and msg in err and "Traceback" not in err, (argv, err)
    assert main(["sweep", str(toy.with_name("toy_noseed.yaml")), "--seeds", "0", "--out", str(out)]) == 2
    assert "no `seed` field" in capsys.readouterr().err
    assert main(["sweep", str(toy.with_name("missing.yaml")), "--seeds", "0", "--out", str(out)]) == 2
    assert "config file not found" in capsys.readouterr().err
    assert not out.exists()  # nothing ran, nothing was written


def test_overwrite_replaces_the_earlier_run_and_a_working_folder_cannot_shadow_the_stdlib(
        local_sweep, toy, tmp_path, monkeypatch):
    """Sweeping again into an earlier sweep's --out with --overwrite, from a folder that holds a
    platform.py: the run that now fails reports no (old) metrics and leaves no old config.yaml;
    the user's own files there, and the other earlier runs, are kept."""
    import shutil

    out = tmp_path / "again"
    shutil.copytree(local_sweep[0], out)
    (out / "notes.txt").write_text("mine")
    assert (out / "runs" / "x-1" / "seed_0" / "config.yaml").is_file()  # the earlier sweep's finished run
    fails = toy.with_name("toy_sweep_fails.yaml")
    fails.write_text("experiment: toy_sweep\nfail_at: [1.0]\n")  # m = 1 (x-1, seed 0) raises now
    work = tmp_path / "work"
    work.mkdir()
    (work / "platform.py").write_text("raise ImportError('the working folder shadowed platform')\n")
    monkeypatch.chdir(work)
    monkeypatch.setattr(sys, "path", list(sys.path))  # loading the experiment puts the working folder there
    assert main(["sweep", str(fails), "--seeds", "0", "--set", "x=1", "--out", str(out), "--overwrite"]) == 1
    (r,) = json.loads((out / "sweep.json").read_text())["runs"]
    assert r["status"] == "failed" and r["returncode"] == 1 and r["metrics"] == {}
    assert "boom at m=1" in r["error"], r["error"]  # the run itself failed (torchprim imported fine)
    run = out / "runs" / "x-1" / "seed_0"
    assert not (run / "config.yaml").exists() and not (run / "metrics.json").exists()
    assert "shadowed" not in (out / "runs" / "x-1" / "seed_0.log").read_text()
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "runs" / "x-1" / "seed_1" / "config.yaml").is_file()  # not a run of this sweep: kept


def test_dask_engine_needs_the_extra(toy, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if dask were not installed
    assert main(["sweep", str(toy), "--seeds", "0", "--engine", "dask", "--out", str(tmp_path / "o")]) == 2
    assert "the dask engine needs `pip install 'torchprim[cluster]'`" in capsys.readouterr().err
    with pytest.raises(ValueError, match="torchprim\\[cluster\\]"):
        sw.run_dask([])
    assert not (tmp_path / "o").exists()


def test_an_unreachable_scheduler_is_a_value_error():
    pytest.importorskip("distributed")
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:1"):
        sw.run_dask([], scheduler="tcp://127.0.0.1:1", connect_timeout_s=0.5)


def test_dask_sweep_on_a_local_cluster_gives_the_same_aggregates(local_sweep, toy, tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("distributed") is None:  # scripts/dev.sh (CI) installs the cluster extra
        if os.environ.get("CI"):
            raise AssertionError("dask distributed is missing in CI: scripts/dev.sh installs the cluster extra")
        pytest.skip("dask is not installed (pip install -e '.[cluster]')")
    out = tmp_path / "dask"
    assert main(["sweep", str(toy), *SWEEP, "--engine", "dask", "--out", str(out)]) == 1
    s = _check_toy_sweep(out)
    local = json.loads((local_sweep[0] / "sweep.json").read_text())
    assert s["aggregates"] == local["aggregates"] and s["engine"] == "dask" and local["engine"] == "local"
    assert "a local Dask cluster of 2 workers" in capsys.readouterr().out


class _NotHandled(BaseException):
    """What a SIGTERM / SIGHUP raises in these tests when the sweep does not handle it itself."""


def _not_handled(signum, frame):
    raise _NotHandled(signum)


@pytest.mark.skipif(os.name != "posix", reason="signals to a thread")
@pytest.mark.parametrize("sig, rc, how", [("SIGINT", 130, ""), ("SIGTERM", 143, " by SIGTERM"), ("SIGHUP", 129, " by SIGHUP")])
def test_an_interrupted_sweep_exits_130_and_removes_the_unfinished_runs(toy, tmp_path, capsys, sig, rc, how):
    """Ctrl-C (or SIGTERM, SIGHUP) while a run is running and another is pending: the running run
    is stopped (it removes what it wrote), the pending one cancelled, and the sweep's folder
    removed; exit 128 + the signal's number; the handlers are put back afterwards."""
    import threading

    sig = getattr(signal, sig)
    if sig == signal.SIGINT:
        # Ctrl-C as in a terminal: a process started in the background by a non-interactive shell
        # (e.g. `cmd &` in a CI script) inherits SIGINT ignored, and Python then never raises
        # KeyboardInterrupt; the sweep keeps an ignored signal ignored, as it should
        previous = signal.signal(sig, signal.default_int_handler)
    else:
        previous = signal.signal(sig, _not_handled)  # never the test's own death

    out = tmp_path / "int"
    started = out / "runs" / "sleep-120" / "seed_0" / "started.txt"
    main_thread = threading.main_thread().ident
    gave_up = threading.Event()

    def ctrl_c():  # SIGINT to the main thread once the first run is inside its runner
        deadline = time.monotonic() + 120
        while not started.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        if started.exists():
            signal.pthread_kill(main_thread, sig)
        else:
            gave_up.set()

    t = threading.Thread(target=ctrl_c, daemon=True)
    t.start()
    try:
        code = main(["sweep", str(toy), "--seeds", "0-1", "--set", "sleep=120", "--jobs", "1", "--out", str(out)])
        t.join()
        assert not gave_up.is_set(), "the run did not start"
        assert code == rc
        assert capsys.readouterr().err.strip().splitlines()[-1] == f"torchprim: interrupted{how}; 2 unfinished runs cancelled and removed"
        assert not out.exists()  # no run finished: nothing is left (the sweep created the folder)
        expected = signal.default_int_handler if sig == signal.SIGINT else _not_handled
        assert signal.getsignal(sig) is expected  # the handler from before the sweep is back
    finally:
        signal.signal(sig, previous)


def test_a_packaged_config_sweeps_from_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", "promp_demo", "--seeds", "0-1", "--jobs", "2", "--quick"]) == 0
    (out,) = (tmp_path / "runs" / "promp_demo-sweep").iterdir()  # runs/<name>-sweep/<timestamp>/
    s = json.loads((out / "sweep.json").read_text())
    assert s["quick"] is True and s["counts"]["ok"] == 2 and s["name"] == "promp_demo"
    err = [json.loads((out / "runs" / "default" / f"seed_{k}" / "metrics.json").read_text())["metrics"]["posterior_via_error"]
           for k in (0, 1)]
    a = s["aggregates"]["default"]["posterior_via_error"]
    assert a["n"] == 2 and a["mean"] == pytest.approx(np.mean(err)) and a["std"] == pytest.approx(np.std(err, ddof=1))
    assert "posterior_std_at_via" not in s["aggregates"]["default"]  # a list: not aggregated
    assert "seed: 1" in (out / "runs" / "default" / "seed_1" / "config.yaml").read_text()


# ---------------------------------------------------------------------------------------------
# Reports of a finished sweep


def _paired_summary(rng):
    """Two grid points over 8 seeds, each run with metrics a and b; seed 3 of point q failed."""
    a, b = rng.normal(1.0, 0.5, (2, 8)), rng.normal(0.7, 0.5, (2, 8))
    runs = []
    for i, point in enumerate(("p-1", "p-2")):
        for s in range(8):
            ok = not (point == "p-2" and s == 3)
            runs.append({"point": point, "overrides": {"p": i + 1}, "seed": s, "status": "ok" if ok else "failed",
                         "returncode": 0 if ok else 1, "seconds": 1.0,
                         "metrics": {"a": a[i, s], "b": b[i, s]} if ok else {}, "nonfinite": [],
                         "error": "" if ok else "boom", "folder": "", "log": ""})
    return sw.summarize(runs, {"p": [1, 2]}, list(range(8))), a, b


def test_paired_difference_is_scipys_paired_t_interval(rng):
    summary, a, b = _paired_summary(rng)
    d = sw.paired_difference(summary, "p-1:a", "p-1:b")  # two metrics of the same runs
    diff = a[0] - b[0]
    lo, hi = stats.t.interval(0.95, 7, loc=diff.mean(), scale=stats.sem(diff))
    assert d["n"] == 8 and d["seeds"] == list(range(8))
    assert d["mean"] == pytest.approx(diff.mean(), rel=1e-12) and (d["lo"], d["hi"]) == pytest.approx((lo, hi), rel=1e-12)
    assert (d["positive"], d["negative"]) == (int((diff > 0).sum()), int((diff < 0).sum()))
    # across points: only the seeds where both passed are paired (seed 3 of p-2 failed)
    d = sw.paired_difference(summary, "p-2:a", "p-1:a", confidence=0.9)
    keep = [s for s in range(8) if s != 3]
    diff = a[1, keep] - a[0, keep]
    lo, hi = stats.t.interval(0.9, 6, loc=diff.mean(), scale=stats.sem(diff))
    assert d["seeds"] == keep and (d["lo"], d["hi"]) == pytest.approx((lo, hi), rel=1e-12)


@pytest.mark.parametrize("a, b, msg", [("a", "b", "has 2 grid points"), ("p-9:a", "p-1:b", "expected a grid point"),
                                       ("p-1:zz", "p-1:b", "no passing run has this metric"), ("", "p-1:b", "POINT:METRIC")])
def test_paired_difference_errors(rng, a, b, msg):
    summary = _paired_summary(rng)[0]
    with pytest.raises(ValueError, match=msg):
        sw.paired_difference(summary, a, b)


def test_report_cells_are_the_aggregates_and_bad_requests_are_refused(rng):
    summary, a, b = _paired_summary(rng)
    text = sw.report(summary, ["a", "b"], diffs=[("p-1:a", "p-1:b")], digits=4)
    agg = summary["aggregates"]["p-2"]["a"]
    assert f"| a | {a[0].mean():.4g} [" in text and f"{agg['mean']:.4g} [{agg['lo']:.4g}, {agg['hi']:.4g}]" in text
    assert "p-1: n = 8, p-2: n = 7" in text and "| p-1:a - p-1:b |" in text
    assert sw.report(summary, ["a"], points=["p-2"]).count("|---|") == 1
    for kw, msg in [(dict(metrics=["zz"]), "no chosen point has it"), (dict(metrics=["a"], points=["p-3"]), "expected one of"),
                    (dict(metrics=[]), "at least one"), (dict(metrics=["a"], digits=0), "digits")]:
        with pytest.raises(ValueError, match=msg):
            sw.report(summary, **kw)


def test_report_command_reads_a_finished_sweep(local_sweep, tmp_path, capsys):
    out = local_sweep[0]
    assert main(["report", str(out), "--metric", "m,nested.sq", "--diff", "x-1:nested.sq,x-1:m"]) == 0
    text = capsys.readouterr().out
    # the toy's x-1 point: m = seed + 1 over seeds 0, 1 (see _check_toy_sweep), sq = m^2
    assert "| m | 1.5 [" in text and "| x-1:nested.sq - x-1:m | 1 [" in text and "x-1: n = 2" in text
    assert main(["report", str(tmp_path / "none")]) == 2 and "no such file" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{}")
    assert main(["report", str(tmp_path / "bad.json"), "--metric", "m"]) == 2 and "written by `torchprim sweep`" in capsys.readouterr().err
    assert main(["report", str(out), "--diff", "x-1:m"]) == 2 and "expected A,B" in capsys.readouterr().err


def test_report_diff_splits_at_the_one_comma_between_two_metrics(rng):
    """Metric names may contain commas (paper 002's condition names): --diff then splits at the one
    comma where both sides are metrics of the sweep, and refuses an ambiguous or unknown request."""
    from torchprim.cli import _diff_terms

    summary, a, b = _paired_summary(rng)
    for point in summary["aggregates"].values():  # rename the metrics to comma-holding names
        point["left, one.x"], point["right, two.x"] = point.pop("a"), point.pop("b")
    assert _diff_terms("p-1:a,p-2:b", summary) == ("p-1:a", "p-2:b")  # one comma: as before
    assert _diff_terms("p-1:left, one.x,p-2:right, two.x", summary) == ("p-1:left, one.x", "p-2:right, two.x")
    assert _diff_terms("left, one.x , right, two.x", summary) == ("left, one.x", "right, two.x")
    with pytest.raises(ValueError, match="no comma splits it into two of the sweep's metrics"):
        _diff_terms("p-1:left, one.x,p-2:nope, two.x", summary)
    # metrics x, "y,z", "x,y" and z: "x,y,z" splits as (x, "y,z") or ("x,y", z): ambiguous
    agg = summary["aggregates"]["p-1"]["left, one.x"]
    ambiguous = {**summary, "aggregates": {"p-1": {"x": agg, "y,z": agg, "x,y": agg, "z": agg}}}
    with pytest.raises(ValueError, match="2 commas split it into two metrics"):
        _diff_terms("x,y,z", ambiguous)
