"""docs/results.md and its evidence agree: every sweep summary in docs/sweeps/ is the sweep its
section's command runs (the same config, grid and >= 10 seeds, every run passed), and every
`torchprim report` figure the page could quote can be recomputed from it."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from torchprim import sweep as sw

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"
SUMMARIES = sorted((ROOT / "docs" / "sweeps").glob("*.json"))
COMMAND = re.compile(r"^torchprim sweep .*$", re.MULTILINE)


def _commands() -> dict:
    """--out folder name -> (config, seeds, grid) of every `torchprim sweep` line of the page."""
    out = {}
    for line in COMMAND.findall(PAGE.read_text()):
        args = shlex.split(line)[2:]
        config, opts, sets = args[0], {}, []
        it = iter(args[1:])
        for a in it:
            if a == "--set":
                sets.append(next(it))
            elif a.startswith("--") and a not in ("--quick", "--overwrite"):
                opts[a] = next(it)
        out[Path(opts["--out"]).name] = (config, sw.parse_seeds(opts["--seeds"]), sw.parse_grid(sets))
    return out


def test_the_page_has_sweep_commands_and_summaries():
    assert len(_commands()) >= 5 and len(SUMMARIES) >= 5


@pytest.mark.parametrize("path", SUMMARIES, ids=[p.stem for p in SUMMARIES])
def test_each_summary_is_its_sections_sweep(path):
    summary = json.loads(path.read_text())
    commands = _commands()
    assert path.stem in commands, f"docs/sweeps/{path.name} has no `torchprim sweep ... --out runs/sweeps/{path.stem}` line"
    config, seeds, grid = commands[path.stem]
    assert summary["experiment"] == config or Path(summary["config"]).stem == config
    assert summary["seeds"] == seeds and len(seeds) >= 10 and summary["grid"] == grid
    assert summary["counts"]["ok"] == len(summary["runs"]) == len(seeds) * len(sw.grid_points(grid))
    assert not summary["quick"] and "/work/" not in path.read_text()  # full runs; no machine's paths
    # the aggregates are the runs' own: recompute one metric of each point
    for point, agg in summary["aggregates"].items():
        metric = next(m for m, a in agg.items() if a["std"])  # a metric that varies over the seeds
        vals = [r["metrics"][metric] for r in summary["runs"] if r["point"] == point]
        assert agg[metric]["mean"] == pytest.approx(sum(vals) / len(vals), rel=1e-12)
        assert sw.report(summary, [metric], points=[point]).count("[") >= 2
