"""Atomic writes and run folders never lose data."""

import json
import math
import os
import stat

import pytest

from torchprim.outputs import (atomic_write_json, atomic_write_text, make_run_dir, markdown_table, nonfinite_metrics,
                               prepare_run_dir, write_table)


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a" / "f.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert [x.name for x in p.parent.iterdir()] == ["f.txt"]


def test_failed_write_keeps_old_file(tmp_path):
    p = tmp_path / "m.json"
    atomic_write_json(p, {"a": 1})
    with pytest.raises(TypeError):
        atomic_write_json(p, {"a": object()})
    assert json.loads(p.read_text()) == {"a": 1}
    assert [x.name for x in tmp_path.iterdir()] == ["m.json"]


def test_run_dirs_are_fresh_and_out_is_not_clobbered(tmp_path):
    a = make_run_dir("exp", root=tmp_path)
    b = make_run_dir("exp", root=tmp_path)
    assert a != b and a.is_dir() and b.is_dir()
    out = tmp_path / "out"
    make_run_dir("exp", out=out)  # absent: created
    (out / "keep.txt").write_text("precious")
    with pytest.raises(ValueError, match="--overwrite"):
        make_run_dir("exp", out=out)
    assert make_run_dir("exp", out=out, overwrite=True) == out
    assert (out / "keep.txt").read_text() == "precious"


def test_tables(tmp_path):
    rows = [{"a": 1, "b": 0.123456}, {"a": 2, "b": 1e-7}]
    md = markdown_table(rows)
    assert md.splitlines()[0] == "| a | b |" and "0.1235" in md and "1.000e-07" in md
    write_table(rows, tmp_path)
    assert (tmp_path / "results.csv").read_text().splitlines()[0] == "a,b"


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_get_the_mode_the_umask_gives(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        p = atomic_write_text(tmp_path / "f.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == mode  # not mkstemp's 0600


def test_out_that_is_a_file_or_cannot_be_created_is_a_clear_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("precious")
    with pytest.raises(ValueError, match=r"output folder .*file is a file, not a folder"):
        make_run_dir("exp", out=f)
    with pytest.raises(ValueError, match=r"output folder .*file is a file, not a folder"):
        make_run_dir("exp", out=f, overwrite=True)  # never replaced, even with overwrite
    with pytest.raises(ValueError, match=r"cannot create output folder .*file/sub: Not a directory"):
        make_run_dir("exp", out=f / "sub")
    with pytest.raises(ValueError, match=r"cannot create output folder .*file/runs/exp/.*: Not a directory"):
        make_run_dir("exp", root=f / "runs")  # the runs root below a file
    with pytest.raises(ValueError, match="runs folder .* is a file"):
        make_run_dir("exp", root=f)
    assert f.read_text() == "precious"


def test_discard_removes_only_what_the_run_added(tmp_path):
    fresh = prepare_run_dir("exp", out=tmp_path / "new")
    assert fresh.created and fresh.before == frozenset()
    atomic_write_text(fresh.path / "plot.png", "x")
    (fresh.path / "sub").mkdir()
    (fresh.path / "sub" / "a").write_text("x")
    assert sorted(fresh.discard()) == ["plot.png", "sub"]
    assert not fresh.path.exists()  # the run made it, the run removes it
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    rd = prepare_run_dir("exp", out=kept, overwrite=True)
    assert not rd.created and rd.before == {"notes.txt"}
    atomic_write_text(kept / "metrics.json", "{}")
    rd.discard()
    assert sorted(p.name for p in kept.iterdir()) == ["notes.txt"] and (kept / "notes.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    rd = prepare_run_dir("exp", out=empty)
    atomic_write_text(empty / "config.yaml", "x")
    rd.discard()
    assert empty.is_dir() and not any(empty.iterdir())  # it was there before: kept, empty, reusable
    assert make_run_dir("exp", out=empty) == empty


def test_nonfinite_metrics_names_each_entry():
    import numpy as np
    import torch

    m = {"a": 1.0, "b": math.inf, "c": [1.0, math.nan], "d": {"e": -math.inf, "f": "text", "g": True},
         "t": torch.tensor([0.0, float("inf")]), "n": np.float64("nan"), "i": 3}
    assert nonfinite_metrics(m) == ["b=inf", "c[1]=nan", "d.e=-inf", "t[1]=inf", "n=nan"]
    assert nonfinite_metrics({"a": 1, "b": [0.5, 2], "s": "inf"}) == []
