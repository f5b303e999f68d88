"""The README's examples run as written and say what they print."""

import math
import re
from pathlib import Path

import numpy as np
import pytest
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


def _write_session_bag(path: Path) -> None:
    """The ROS 1 bag the README's bag block reads: a 3-joint arm's JointState at 100 Hz (two reaches with
    rest between them) and a wrist F/T at 500 Hz on /wrist/wrench."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    t0 = 1_700_000_000 * 10**9

    def header(ns):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="base")

    t = np.arange(0, 6.0, 0.01)  # rest, a reach over 1-2.5 s, rest, a reach over 3.5-5 s, rest
    s = np.clip((t - 1) / 1.5, 0, 1) + np.clip((t - 3.5) / 1.5, 0, 1)
    smooth = np.floor(s) + 0.5 - 0.5 * np.cos(np.pi * (s - np.floor(s)))
    pos = np.stack([0.5 * k * smooth for k in (1.0, -0.5, 0.3)], 1)  # (T, 3)
    vel = np.gradient(pos, 0.01, axis=0)
    msgs = []
    with Writer(path) as w:
        cj = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        cw = w.add_connection("/wrist/wrench", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        for i, ti in enumerate(t):
            ns = t0 + int(round(ti * 1e9))
            m = T["sensor_msgs/msg/JointState"](header=header(ns), name=["j1", "j2", "j3"], position=pos[i],
                                                velocity=vel[i], effort=np.zeros(0))
            msgs.append((ns, cj, ts.serialize_ros1(m, "sensor_msgs/msg/JointState")))
        V = T["geometry_msgs/msg/Vector3"]
        for ti in np.arange(0, 6.0, 0.002):
            ns = t0 + int(round(ti * 1e9))
            W = T["geometry_msgs/msg/Wrench"](force=V(x=0.0, y=0.0, z=1.0 + 0.1 * np.sin(ti)), torque=V(x=0.0, y=0.0, z=0.0))
            m = T["geometry_msgs/msg/WrenchStamped"](header=header(ns), wrench=W)
            msgs.append((ns, cw, ts.serialize_ros1(m, "geometry_msgs/msg/WrenchStamped")))
        for ns, c, data in sorted(msgs, key=lambda m: m[0]):  # in receive order, as a recorder writes
            w.write(c, ns, data)


def test_every_python_block_runs_top_to_bottom(tmp_path, monkeypatch):
    """Every Python block of the README, in order, in one namespace, as a reader would run them (the
    ROS-bag block reads a bag written here; it needs the ros / dev extra)."""
    pytest.importorskip("rosbags")
    import torchprim as tp

    monkeypatch.chdir(tmp_path)
    _write_session_bag(tmp_path / "session.bag")
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert len(blocks) >= 6
    ns = {}
    try:
        for i, code in enumerate(blocks):
            exec(compile(code, f"README.md, python block {i}", "exec"), ns)
    finally:
        tp.set_validate_args(True)  # a block switches validation off process-wide
    demos = ns["demos"]  # the last block's: the bag cut into its two reaches
    assert len(demos) == 2 and demos.channels[:3] == ("j1", "j2", "j3") and "fz" in demos.channels
