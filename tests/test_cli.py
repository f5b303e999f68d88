"""The torchprim command and every shipped config (run with --quick)."""

import json
import os
from pathlib import Path

import pytest

from torchprim.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


def test_there_are_configs():
    assert len(CONFIGS) >= 2


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_every_config_runs_quick(config, tmp_path, capsys):
    if config.stem == "bench_peers":
        import importlib.util

        missing = [p for p in ("dtaidistance", "sklearn", "gmr", "movement_primitives", "mp_pytorch")
                   if importlib.util.find_spec(p) is None]
        if missing:
            pytest.skip(f"bench_peers needs the bench extra; missing {missing}")
    import torch
    import yaml

    if str(yaml.safe_load(config.read_text()).get("device", "cpu")).startswith("cuda") and not torch.cuda.is_available():
        assert main(["run", str(config), "--quick", "--out", str(tmp_path / "refused")]) == 2  # a clear error
        pytest.skip(f"{config.stem} needs a CUDA device; none here")
    out = tmp_path / config.stem
    assert main(["run", str(config), "--quick", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["quick"] is True and m["metrics"]
    assert (out / "config.yaml").is_file() and (out / "results.md").is_file()
    for f in m["files"]:
        assert Path(f).is_file() and Path(f).stat().st_size > 0
    assert "done in" in capsys.readouterr().out


def test_demo_outputs(tmp_path):
    out = tmp_path / "demo"
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "--quick", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["posterior_via_error"] < 1e-3  # the conditioned mean passes through the via-point
    assert all(p < q for p, q in zip(m["posterior_std_at_via"], m["prior_std_at_via"]))
    assert (out / "promp_demo.png").stat().st_size > 10_000


def test_cli_errors_are_messages_not_tracebacks(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "x").write_text("keep")
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "--quick", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "--quick", "--set", "n_demoz=3", "--out", str(tmp_path / "p")]) == 2
    assert "unknown key" in capsys.readouterr().err
    assert (out / "x").read_text() == "keep"


def test_positional_overrides_and_seed(tmp_path):
    out = tmp_path / "o"
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "n_basis=6", "--seed", "7", "--quick", "--out", str(out)]) == 0
    cfg = (out / "config.yaml").read_text()
    assert "n_basis: 6" in cfg and "seed: 7" in cfg
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "n_basis=six", "--quick", "--out", str(tmp_path / "p")]) == 2
    out2 = tmp_path / "q"  # overrides after options work too
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "--quick", "n_basis=5", "--out", str(out2)]) == 0
    assert "n_basis: 5" in (out2 / "config.yaml").read_text()
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "seed=[1", "--quick", "--out", str(tmp_path / "r")]) == 2
    assert main(["run", str(ROOT / "configs" / "promp_demo.yaml"), "=3", "--quick", "--out", str(tmp_path / "s")]) == 2


def test_list_shows_every_config(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for c in CONFIGS:
        assert c.stem in out


def test_tune_command_writes_checkpoints_metrics_and_tuned_values(tmp_path, capsys):
    """A 2-epoch tuning run from a config (the tuning issue's smoke test)."""
    out = tmp_path / "tune"
    assert main(["tune", str(ROOT / "configs" / "tune_dmp.yaml"), "--quick", "--out", str(out)]) == 0
    assert (out / "checkpoints" / "last.ckpt").is_file()
    assert (out / "logs" / "metrics.csv").read_text().count("\n") >= 2
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["epochs"] == 2 and set(m["after"]) >= {"alpha", "tau", "val_mse_mm2"}
    assert json.loads((out / "tuned.json").read_text())["values"]["tau"] > 0
    assert main(["tune", str(ROOT / "configs" / "promp_demo.yaml"), "--out", str(tmp_path / "x")]) == 2
    assert "not a tuning runner" in capsys.readouterr().err
    assert "TORCHPRIM_RUN_DIR" not in os.environ  # the ddp hand-over variable does not outlive a run


def test_tune_command_under_ddp_on_two_cpu_processes(tmp_path, capsys):
    """strategy=ddp, devices=2 through the CLI: Lightning relaunches the command for rank 1, which
    joins rank 0's run folder; rank 0 alone writes the outputs (one folder, world size 2).
    L-BFGS is refused before any process starts."""
    import subprocess
    import sys

    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("TORCHPRIM_RUN_DIR", None)
    cmd = [sys.executable, "-m", "torchprim.cli", "tune", str(ROOT / "configs" / "tune_tau_length.yaml"), "--quick",
           "--set", "strategy=ddp", "--set", "devices=2", "--out", str(out)]
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "MEMBER: 2/2" in done.stderr + done.stdout
    assert json.loads((out / "metrics.json").read_text())["metrics"]["world_size"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ddp"]  # no second run folder
    assert (out / "tuned.json").is_file()
    assert main(["tune", str(ROOT / "configs" / "tune_dmp.yaml"), "--quick", "--set", "strategy=ddp",
                 "--set", "devices=2", "--set", "optimizer=lbfgs", "--out", str(tmp_path / "y")]) == 2
    assert "lbfgs" in capsys.readouterr().err


def test_bench_command_runs_the_benchmark_configs_and_writes_json_and_markdown(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "--quick", "--only", "bench_promp", "bench_dmp", "--out", str(out),
                 "--configs", str(ROOT / "configs")]) == 0
    summary = json.loads((out / "bench.json").read_text())
    assert set(summary["benchmarks"]) == {"bench_promp", "bench_dmp"} and summary["quick"] is True
    assert summary["machine"]["cpu_count"] >= 1 and summary["machine"]["torch"]
    md = (out / "bench.md").read_text()
    assert "## bench_promp" in md and "| operation |" in md
    assert (out / "bench_promp" / "metrics.json").is_file()
    assert main(["bench", "--quick", "--only", "bench_dmp", "--out", str(out), "--configs", str(ROOT / "configs")]) == 2
    assert "already holds files" in capsys.readouterr().err  # never overwritten without asking
    assert main(["bench", "--quick", "--only", "bench_dmp", "--out", str(out), "--overwrite",
                 "--configs", str(ROOT / "configs")]) == 0
    assert set(json.loads((out / "bench.json").read_text())["benchmarks"]) == {"bench_dmp"}
    assert main(["bench", "--only", "bench_nothing", "--out", str(tmp_path / "b2"), "--configs", str(ROOT / "configs")]) == 2
    assert "unknown benchmarks" in capsys.readouterr().err


def test_bench_skips_what_cannot_run_here_with_the_reason(tmp_path, monkeypatch):
    import types

    import torch

    from torchprim import cli

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    gpu = types.SimpleNamespace(config=types.SimpleNamespace(device="cuda"), module=types.SimpleNamespace())
    assert "CUDA" in cli._bench_skip_reason(gpu)
    peers = types.SimpleNamespace(config=types.SimpleNamespace(), module=types.SimpleNamespace(missing_peers=lambda: ["gmr"]))
    assert "gmr" in cli._bench_skip_reason(peers) and "bench" in cli._bench_skip_reason(peers)
    ok = types.SimpleNamespace(config=types.SimpleNamespace(device="cpu"), module=types.SimpleNamespace())
    assert cli._bench_skip_reason(ok) is None
