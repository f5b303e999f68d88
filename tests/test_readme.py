"""The README's examples run as written and say what they print."""

import math
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(heading: str) -> str:
    text = README.read_text()
    start = text.index(heading)
    return re.search(r"```python\n(.*?)```", text[start:], re.S).group(1)


def test_own_demonstrations_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(_block("## Your own demonstrations"), "README.md", "exec"), ns)
    z = ns["z"]
    truth = z - torch.sin(2 * math.pi * z) / (2 * math.pi)
    got = ns["promp"].mean_trajectory(z)[:, 0]
    torch.testing.assert_close(got, truth, atol=1e-3, rtol=0)  # the README says [0.0908, 0.5000, 0.9092]
    assert len(ns["demos"]) == 5 and ns["demos"].channels == ("x", "y")
    assert abs(float(ns["dmp"].tau) - 2.0) < 1e-9


def test_learning_example_runs_and_learns():
    # the "Learnable models" block: a network's context-dependent weight distribution,
    # started at the prior, lowers the trajectory NLL below the prior's; the learnable prior has parameters
    ns = {}
    exec(compile(_block("**Learnable models.**"), "README.md", "exec"), ns)
    assert float(ns["loss"].detach()) < float(ns["prior_nll"])
    names = [k for k, _ in ns["promp"].named_parameters()]
    assert names == ["mean", "parametrizations.scale_tril.original"]
    import torchprim as tp
    assert tp.get_validate_args()  # the block restored the switch


def test_interaction_modelfree_and_dmp_example_runs():
    # the block that once used undefined names (human, robot, q, ...): it now builds its own data
    ns = {}
    exec(compile(_block("**Interaction ProMPs, the model-free controller, DMPs**"), "README.md", "exec"), ns)
    assert ns["robot_pred"].mean.shape == (100, 7) and ns["u0"].shape == (7,)
    assert abs(float(ns["est"].alpha_mean) - 1.0) < 0.1  # the new interaction runs at the demos' speed
    x = ns["x"]
    assert x.shape == (400, 2)
    torch.testing.assert_close(x[-1], torch.tensor([1.0, 0.5], dtype=x.dtype), atol=0.05, rtol=0)  # reaches the goal
