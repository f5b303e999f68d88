"""read_bag: ROS 1 / ROS 2 bags written here with rosbags' own writers, read back and compared with
what was written (interpolated topics against np.interp / scipy's Slerp of the written data)."""

import re
import sys

import numpy as np
import pytest
import torch

from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation, Slerp

from torchprim.data.demonstrations import Demonstrations
from torchprim.data.rosbag import SUPPORTED_TYPES, read_bag

JS = "sensor_msgs/msg/JointState"
WRENCH = "geometry_msgs/msg/WrenchStamped"
POSE = "geometry_msgs/msg/PoseStamped"
TRANSFORM = "geometry_msgs/msg/TransformStamped"
TF = "tf2_msgs/msg/TFMessage"
T0 = 1_700_000_000 * 10**9  # ns: a real epoch, so float32 anywhere would show
FORMATS = ["ros1", "ros2", "mcap"]
JOINTS = ["j1", "j2", "j3"]

# --------------------------------------------------------------------------- writing bags

_STORES = {}


def _store(ros1: bool):
    """ROS 1 Noetic / ROS 2 Humble type stores (built once: ~0.3 s each); Noetic lacks tf2_msgs."""
    key = "ros1" if ros1 else "ros2"
    if key not in _STORES:
        ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if TF not in ts.types:
            ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
        _STORES[key] = ts
    return _STORES[key]


class Msgs:
    """Builds messages of one ROS version (ROS 1 headers have a ``seq``)."""

    def __init__(self, ros1: bool):
        self.ros1, self.ts = ros1, _store(ros1)
        self.T = self.ts.types

    def header(self, ns, frame="base"):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(ns) // 10**9, nanosec=int(ns) % 10**9)
        extra = {"seq": 0} if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](**extra, stamp=stamp, frame_id=frame)

    def vec(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, q):
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))

    def joint_state(self, ns, names, pos, vel=(), eff=()):
        return self.T[JS](header=self.header(ns), name=list(names), position=np.asarray(pos, float),
                          velocity=np.asarray(vel, float), effort=np.asarray(eff, float))

    def wrench(self, ns, w):
        W = self.T["geometry_msgs/msg/Wrench"](force=self.vec(w[:3]), torque=self.vec(w[3:]))
        return self.T[WRENCH](header=self.header(ns, "ft"), wrench=W)

    def pose(self, ns, p, q):
        P = self.T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))
        return self.T[POSE](header=self.header(ns), pose=self.T["geometry_msgs/msg/Pose"](position=P, orientation=self.quat(q)))

    def transform(self, ns, child, p, q, parent="base"):
        tr = self.T["geometry_msgs/msg/Transform"](translation=self.vec(p), rotation=self.quat(q))
        return self.T[TRANSFORM](header=self.header(ns, parent), child_frame_id=child, transform=tr)

    def tf(self, transforms):
        return self.T[TF](transforms=list(transforms))

    def string(self, s):
        return self.T["std_msgs/msg/String"](data=s)


def write_bag(path, fmt, topics):
    """``topics``: {topic: (msgtype, [(receive_ns, msg), ...])}; written in receive order, as a recorder does."""
    ros1 = fmt == "ros1"
    ts = _store(ros1)
    if ros1:
        path = path.with_suffix(".bag")
        w = Writer1(path)
    else:
        w = Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
    with w:
        conns = {t: w.add_connection(t, mt, typestore=ts) for t, (mt, _) in topics.items()}
        stream = sorted(((ns, i, t, m) for t, (_, msgs) in topics.items() for i, (ns, m) in enumerate(msgs)),
                        key=lambda x: (x[0], x[2], x[1]))
        ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
        for ns, _, t, m in stream:
            w.write(conns[t], ns, ser(m, topics[t][0]))
    return path


def rel(ns):
    """Written ns -> seconds after T0 (an exact oracle time axis)."""
    return (np.asarray(ns, dtype=np.int64) - T0) * 1e-9


def absolute(ns):
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // 10**9).astype(float) + (ns % 10**9) * 1e-9


def random_quats(n, rng):
    """A smooth rotation path with random signs (q and -q are the same rotation) and a big swing."""
    rv = np.stack([np.linspace(0, 2.5, n), 0.5 * np.sin(np.linspace(0, 3, n)), 0.3 * np.ones(n)], 1)
    q = Rotation.from_rotvec(rv).as_quat()  # (n, 4) x y z w
    return q * rng.choice([-1.0, 1.0], size=(n, 1))


@pytest.fixture(scope="module")
def recording():
    """The written data of the main bag (seeded): JointState at uneven ~100 Hz, wrench at 500 Hz
    (starting later and ending earlier, so reference samples are cut at both ends), a pose at 50 Hz,
    /tf with two child frames, a TransformStamped topic."""
    rng = np.random.default_rng(7)
    d = {}
    n = 300
    t = T0 + np.arange(n) * 10_000_000 + rng.integers(-2_000_000, 2_000_000, n)  # uneven 100 Hz
    tt = rel(t)
    d["js_ns"] = t
    d["pos"] = np.stack([np.sin(2 * tt), np.cos(3 * tt), 0.1 * tt], 1)
    d["vel"] = np.stack([2 * np.cos(2 * tt), -3 * np.sin(3 * tt), 0.1 + 0 * tt], 1)
    d["eff"] = rng.normal(size=(n, 3))
    tw = T0 + 50_000_000 + np.arange(1400) * 2_000_000  # 500 Hz on [0.05, 2.848] s
    d["w_ns"] = tw
    tw_s = rel(tw)
    d["wrench"] = np.stack([np.sin(5 * tw_s + k) * (k + 1) for k in range(6)], 1) + 0.01 * rng.normal(size=(1400, 6))
    tp = T0 + 5_000_000 + np.arange(140) * 20_000_000  # 50 Hz
    d["p_ns"] = tp
    d["p"] = rng.normal(size=(140, 3)).cumsum(0) * 0.01
    d["q"] = random_quats(140, rng)
    ttf = T0 + np.arange(90) * 33_000_000
    d["tf_ns"] = ttf
    d["tool0"] = (rng.normal(size=(90, 3)), random_quats(90, rng))
    d["camera"] = (rng.normal(size=(90, 3)), random_quats(90, rng))
    d["lat"] = rng.integers(100_000, 3_000_000, size=n)  # receive latency of the joint states
    return d


def _main_topics(m, d):
    js = [(int(ns + lat), m.joint_state(ns, JOINTS, p, v, e))
          for ns, lat, p, v, e in zip(d["js_ns"], d["lat"], d["pos"], d["vel"], d["eff"])]
    wr = [(int(ns) + 500_000, m.wrench(ns, w)) for ns, w in zip(d["w_ns"], d["wrench"])]
    po = [(int(ns) + 1_000_000, m.pose(ns, p, q)) for ns, p, q in zip(d["p_ns"], d["p"], d["q"])]
    tf = [(int(ns) + 1_000, m.tf([m.transform(ns, "tool0", d["tool0"][0][k], d["tool0"][1][k]),
                                  m.transform(ns, "camera", d["camera"][0][k], d["camera"][1][k], parent="world")]))
          for k, ns in enumerate(d["tf_ns"])]
    tool = [(int(ns) + 1_000, m.transform(ns, "tool0", d["tool0"][0][k], d["tool0"][1][k]))
            for k, ns in enumerate(d["tf_ns"])]
    return {"/joint_states": (JS, js), "/wrench": (WRENCH, wr), "/pose": (POSE, po), "/tf": (TF, tf),
            "/tool_tf": (TRANSFORM, tool), "/chatter": ("std_msgs/msg/String", [(T0, m.string("hi"))])}


@pytest.fixture(scope="module")
def bags(recording, tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    return {fmt: write_bag(root / f"main_{fmt}", fmt, _main_topics(Msgs(fmt == "ros1"), recording)) for fmt in FORMATS}


def continuous(q):
    """The sign-continuous version of a quaternion path (what read_bag returns)."""
    q = q.copy()
    for k in range(1, len(q)):
        if q[k] @ q[k - 1] < 0:
            q[k] = -q[k]
    return q


# --------------------------------------------------------------------------- reading back


@pytest.mark.parametrize("fmt", FORMATS)
def test_joint_states_round_trip(bags, recording, fmt):
    d = read_bag(bags[fmt], "/joint_states", fields={"/joint_states": ["position", "velocity", "effort"]})
    assert isinstance(d, Demonstrations) and len(d) == 1
    assert d.channels == ("j1", "j2", "j3", "j1_vel", "j2_vel", "j3_vel", "j1_effort", "j2_effort", "j3_effort")
    assert d.units["j1"] == "rad" and d.units["j2_vel"] == "rad/s" and d.units["j3_effort"] == "N m"
    times, values, meta = d[0]
    assert times.dtype == torch.float64 and values.dtype == torch.float64
    want = np.concatenate([recording["pos"], recording["vel"], recording["eff"]], 1)
    np.testing.assert_array_equal(values.numpy(), want)
    np.testing.assert_allclose(times.numpy(), absolute(recording["js_ns"]), rtol=0, atol=3e-7)
    assert float(times[0]) > 1.6e9  # absolute stamps, not offsets
    assert meta["source"] == str(bags[fmt]) and meta["format"] == ("ros1" if fmt == "ros1" else "ros2")
    assert meta["topics"] == ["/joint_states"] and meta["msgtypes"] == {"/joint_states": JS}
    assert meta["stamps"] == {"/joint_states": "header"} and meta["cut"] == (0, 0)
    assert meta["sources"][0]["joints"] == JOINTS
    # the default field is the position only
    assert read_bag(bags[fmt], "/joint_states").channels == tuple(JOINTS)


def test_receive_stamps_and_float32(bags, recording):
    d = read_bag(bags["ros2"], ["/joint_states"], stamp="receive", dtype=torch.float32)
    np.testing.assert_allclose(d.times[0].numpy(), absolute(recording["js_ns"] + recording["lat"]), rtol=0, atol=3e-7)
    assert d.values[0].dtype == torch.float32 and d.times[0].dtype == torch.float64
    assert d.metadata[0]["stamps"] == {"/joint_states": "receive"}
    np.testing.assert_allclose(d.values[0].numpy(), recording["pos"], rtol=1e-6)


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_two_topics_on_the_reference_stamps(bags, recording, fmt):
    d = read_bag(bags[fmt], ["/joint_states", "/wrench"])
    assert d.channels == tuple(JOINTS) + ("fx", "fy", "fz", "tx", "ty", "tz")
    assert d.units["fx"] == "N" and d.units["tz"] == "N m"
    times, values, meta = d[0]
    tj, tw = rel(recording["js_ns"]), rel(recording["w_ns"])
    keep = (tj >= tw[0]) & (tj <= tw[-1])
    n0 = int(np.argmax(keep))
    n1 = len(keep) - 1 - int(np.flatnonzero(keep)[-1])
    assert n0 > 0 and n1 > 0  # the wrench starts later and ends earlier
    assert meta["cut"] == (n0, n1) and meta["reference"] == "/joint_states"
    np.testing.assert_allclose(times.numpy(), absolute(recording["js_ns"][keep]), rtol=0, atol=3e-7)
    np.testing.assert_array_equal(values[:, :3].numpy(), recording["pos"][keep])  # the reference is not touched
    want = np.stack([np.interp(tj[keep], tw, recording["wrench"][:, k]) for k in range(6)], 1)
    np.testing.assert_allclose(values[:, 3:].numpy(), want, rtol=0, atol=1e-9)
    assert meta["span"] == (float(times[0]), float(times[-1])) and meta["t_start"] == float(times[0])

    # the wrench as reference: its stamps, the joint states interpolated
    d2 = read_bag(bags[fmt], ["/joint_states", "/wrench"], reference="/wrench")
    t2, v2, m2 = d2[0]
    keep2 = (tw >= tj[0]) & (tw <= tj[-1])
    assert m2["cut"] == (int(np.argmax(keep2)), len(keep2) - 1 - int(np.flatnonzero(keep2)[-1]))
    np.testing.assert_array_equal(v2[:, 3:].numpy(), recording["wrench"][keep2])
    want = np.stack([np.interp(tw[keep2], tj, recording["pos"][:, k]) for k in range(3)], 1)
    np.testing.assert_allclose(v2[:, :3].numpy(), want, rtol=0, atol=1e-9)


def test_uniform_rate(bags, recording):
    d = read_bag(bags["ros2"], ["/wrench", "/joint_states"], rate=200.0)
    times, values, meta = d[0]
    tj, tw = rel(recording["js_ns"]), rel(recording["w_ns"])
    lo, hi = max(tj[0], tw[0]), min(tj[-1], tw[-1])
    grid = lo + np.arange(int(np.floor((hi - lo) * 200 + 1e-9)) + 1) / 200
    assert times.shape == (grid.size,) and meta["reference"] is None and meta["rate"] == 200.0
    np.testing.assert_allclose(times.numpy() - T0 * 1e-9, grid, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.diff(times.numpy()), 0.005, rtol=0, atol=1e-6)
    want = np.concatenate([np.stack([np.interp(grid, tw, recording["wrench"][:, k]) for k in range(6)], 1),
                           np.stack([np.interp(grid, tj, recording["pos"][:, k]) for k in range(3)], 1)], 1)
    np.testing.assert_allclose(values.numpy(), want, rtol=0, atol=1e-9)


def test_pose_quaternions_slerped(bags, recording):
    alone = read_bag(bags["ros1"], "/pose")
    assert alone.channels == ("x", "y", "z", "qx", "qy", "qz", "qw")
    assert alone.units["x"] == "m" and alone.units["qw"] == ""
    q = alone.values[0][:, 3:].numpy()
    np.testing.assert_allclose(np.abs(q), np.abs(recording["q"]), rtol=0, atol=1e-12)  # the same up to sign
    assert (np.einsum("ti,ti->t", q[1:], q[:-1]) > 0).all()  # and sign-continuous
    np.testing.assert_array_equal(q, continuous(recording["q"]))

    d = read_bag(bags["ros2"], ["/joint_states", "/pose"])
    times, values, _ = d[0]
    tj, tp = rel(recording["js_ns"]), rel(recording["p_ns"])
    tq = tj[(tj >= tp[0]) & (tj <= tp[-1])]
    np.testing.assert_allclose(values[:, 3:6].numpy(), np.stack([np.interp(tq, tp, recording["p"][:, k]) for k in range(3)], 1),
                               rtol=0, atol=1e-12)
    want = Slerp(tp, Rotation.from_quat(recording["q"]))(tq).as_quat()  # an independent slerp
    got = values[:, 6:].numpy()
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, rtol=0, atol=1e-12)
    sign = np.sign(np.einsum("ti,ti->t", got, want))[:, None]  # q and -q are one rotation
    # componentwise: a normalised lerp would be off by ~theta^3 / 32 ~ 2e-7 here
    np.testing.assert_allclose(got, sign * want, rtol=0, atol=1e-12)


def test_tf_frames_and_prefixes(bags, recording):
    with pytest.raises(ValueError, match=r"several child frames.*'camera'.*'tool0'.*frames="):
        read_bag(bags["ros2"], "/tf")
    d = read_bag(bags["ros2"], "/tf", frames="tool0")
    assert d.channels == ("x", "y", "z", "qx", "qy", "qz", "qw")
    np.testing.assert_array_equal(d.values[0][:, :3].numpy(), recording["tool0"][0])
    np.testing.assert_array_equal(d.values[0][:, 3:].numpy(), continuous(recording["tool0"][1]))
    np.testing.assert_allclose(d.times[0].numpy(), absolute(recording["tf_ns"]), rtol=0, atol=3e-7)
    assert d.metadata[0]["sources"][0]["parent_frame_id"] == "base"

    both = read_bag(bags["ros1"], ["/tf"], frames={"/tf": ["camera", "tool0"]})
    assert both.channels[:7] == tuple(f"camera.{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw"))
    assert both.channels[7:] == tuple(f"tool0.{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw"))
    np.testing.assert_array_equal(both.values[0][:, :3].numpy(), recording["camera"][0])
    assert both.metadata[0]["sources"][0]["parent_frame_id"] == "world"
    assert both.metadata[0]["stamps"] == {"/tf:camera": "header", "/tf:tool0": "header"}
    # frames of one TF topic are always named by frame; a pose beside them clashes with none
    with_pose = read_bag(bags["ros2"], ["/tf", "/pose"], frames=["camera", "tool0"])
    assert with_pose.channels == both.channels + ("x", "y", "z", "qx", "qy", "qz", "qw")

    # a clash between topics: only the clashing sources get a prefix (topic, or the child frame)
    mix = read_bag(bags["mcap"], ["/joint_states", "/pose", "/tf", "/tool_tf"], frames="tool0",
                   fields={"/pose": ["position"], "/tool_tf": ["rotation"]})
    assert mix.channels == (*JOINTS, "pose.x", "pose.y", "pose.z", "tool0.x", "tool0.y", "tool0.z",
                            "tool0.qx", "tool0.qy", "tool0.qz", "tool0.qw",
                            "tool_tf.qx", "tool_tf.qy", "tool_tf.qz", "tool_tf.qw")
    # /tf's tool0 and /tool_tf carry the same rotation: the same interpolated values
    v = mix.values[0].numpy()
    np.testing.assert_allclose(v[:, 9:13], v[:, 13:], rtol=0, atol=1e-12)


def test_clashing_wrench_topics_get_topic_prefixes(tmp_path):
    m = Msgs(False)
    t = T0 + np.arange(20) * 2_000_000
    topics = {"/wrist_wrench": (WRENCH, [(int(n), m.wrench(n, np.full(6, k))) for k, n in enumerate(t)]),
              "/base_wrench": (WRENCH, [(int(n), m.wrench(n, -np.full(6, k))) for k, n in enumerate(t)]),
              "/joint_states": (JS, [(int(n), m.joint_state(n, JOINTS, [k, k, k])) for k, n in enumerate(t)])}
    p = write_bag(tmp_path / "two", "ros2", topics)
    d = read_bag(p, ["/wrist_wrench", "/base_wrench", "/joint_states"])
    assert d.channels[:6] == tuple(f"wrist_wrench.{c}" for c in ("fx", "fy", "fz", "tx", "ty", "tz"))
    assert d.channels[6:12] == tuple(f"base_wrench.{c}" for c in ("fx", "fy", "fz", "tx", "ty", "tz"))
    assert d.channels[12:] == tuple(JOINTS)
    np.testing.assert_array_equal(d.values[0][:, 0].numpy(), np.arange(20.0))
    np.testing.assert_array_equal(d.values[0][:, 6].numpy(), -np.arange(20.0))

    # the same child frame on two TF topics: frame labels clash too, so those get "<topic>/<child>."
    q = [0, 0, 0, 1]
    tf = [(int(n), m.tf([m.transform(n, "tool0", [k, 0, 0], q)])) for k, n in enumerate(t)]
    tf2 = [(int(n), m.tf([m.transform(n, "tool0", [-k, 0, 0], q)])) for k, n in enumerate(t)]
    pose = [(int(n), m.pose(n, [0, 0, 0], q)) for n in t]
    p = write_bag(tmp_path / "frames", "ros2", {"/tf": (TF, tf), "/robot/tf": (TF, tf2), "/pose": (POSE, pose)})
    d = read_bag(p, ["/tf", "/robot/tf", "/pose"], frames="tool0", fields={"/pose": ["position"]})
    assert d.channels == ("tf/tool0.x", "tf/tool0.y", "tf/tool0.z", "tf/tool0.qx", "tf/tool0.qy", "tf/tool0.qz",
                          "tf/tool0.qw", "robot/tf/tool0.x", "robot/tf/tool0.y", "robot/tf/tool0.z",
                          "robot/tf/tool0.qx", "robot/tf/tool0.qy", "robot/tf/tool0.qz", "robot/tf/tool0.qw",
                          "pose.x", "pose.y", "pose.z")
    np.testing.assert_array_equal(d.values[0][:, 7].numpy(), -np.arange(20.0))


def test_joint_order_change_is_reordered(tmp_path):
    m = Msgs(True)
    t = T0 + np.arange(6) * 10_000_000
    msgs = [(int(n), m.joint_state(n, JOINTS, [k, 10 + k, 20 + k])) for k, n in enumerate(t[:3])]
    msgs += [(int(n), m.joint_state(n, JOINTS[::-1], [20 + k, 10 + k, k])) for k, n in enumerate(t[3:], 3)]
    d = read_bag(write_bag(tmp_path / "order", "ros1", {"/joint_states": (JS, msgs)}), "/joint_states")
    np.testing.assert_array_equal(d.values[0].numpy(), np.stack([np.arange(6), 10 + np.arange(6), 20 + np.arange(6)], 1))


# --------------------------------------------------------------------------- segmentation


def test_segment_two_movements(tmp_path):
    """Rest, a movement, rest, a movement, rest, and a short blip that min_duration drops."""
    m = Msgs(False)
    rng = np.random.default_rng(3)
    n = 600  # 6 s at ~100 Hz
    t = T0 + np.arange(n) * 10_000_000 + rng.integers(-1_000_000, 1_000_000, n)
    s = rel(t)

    def bump(a, b):  # a smooth 0 -> 1 movement between a and b seconds (minimum-jerk)
        u = np.clip((s - a) / (b - a), 0, 1)
        return 10 * u**3 - 15 * u**4 + 6 * u**5

    x = bump(0.8, 2.0) + bump(3.0, 4.2) + 0.05 * bump(5.0, 5.1)
    pos = np.stack([x, 0.5 * x, 0 * x], 1)
    vel = np.gradient(pos, s, axis=0)
    msgs = [(int(n_), m.joint_state(n_, JOINTS, p, v)) for n_, p, v in zip(t, pos, vel)]
    wr = T0 + np.arange(3000) * 2_000_000
    topics = {"/joint_states": (JS, msgs), "/wrench": (WRENCH, [(int(n_), m.wrench(n_, np.zeros(6))) for n_ in wr])}
    p = write_bag(tmp_path / "moves", "ros2", topics)
    with pytest.warns(UserWarning, match=r"dropped 1 candidate movement"):
        d = read_bag(p, ["/joint_states", "/wrench"],
                     segment=dict(threshold=0.3, low=0.05, channels=["j1", "j2"], min_duration=0.3))
    assert len(d) == 2 and d.channels == tuple(JOINTS) + ("fx", "fy", "fz", "tx", "ty", "tz")
    for i, (a, b) in enumerate([(0.8, 2.0), (3.0, 4.2)]):
        times, values, meta = d[i]
        assert meta["segment"] == i and meta["n_segments"] == 2 and meta["source"] == str(p)
        assert meta["topics"] == ["/joint_states", "/wrench"]
        t_start = meta["t_start"] - T0 * 1e-9
        assert a - 0.05 < t_start < a + 0.3 and b - 0.3 < meta["t_end"] - T0 * 1e-9 < b + 0.05
        assert meta["t_start"] == float(times[0])
        assert len(meta["dropped"]) == 1 and 4.9 < meta["dropped"][0][0] - T0 * 1e-9 < 5.1
        i0, i1 = meta["samples"]
        np.testing.assert_array_equal(values[:, :3].numpy(), pos[i0:i1])  # cut from the recording, untouched

    # segmenting on the recorded velocity channels instead
    with pytest.warns(UserWarning, match=r"dropped 1 candidate movement"):
        d2 = read_bag(p, "/joint_states", fields={"/joint_states": ["position", "velocity"]},
                      segment=dict(threshold=0.3, low=0.05, velocity=["j1_vel", "j2_vel"], min_duration=0.3))
    assert len(d2) == 2 and d2.channels == (*JOINTS, "j1_vel", "j2_vel", "j3_vel")
    for i in range(2):
        assert abs(d2.metadata[i]["t_start"] - d.metadata[i]["t_start"]) < 0.1
    with pytest.raises(ValueError, match=r"exactly one of channels"):
        read_bag(p, "/joint_states", segment=dict(threshold=0.3))
    with pytest.raises(ValueError, match=r"unknown options \['treshold'\]"):
        read_bag(p, "/joint_states", segment=dict(treshold=0.3, channels="j1"))
    with pytest.raises(ValueError, match=re.escape(str(p)) + r": no movement found"):
        read_bag(p, "/joint_states", segment=dict(threshold=100.0, channels="j1"))
    with pytest.raises(ValueError, match=re.escape(str(p)) + r": segment: no channel matches 'q1'"):
        read_bag(p, "/joint_states", segment=dict(threshold=0.3, channels="q1"))


# --------------------------------------------------------------------------- bad bags


def _js_bag(tmp_path, fmt="ros2", name="bad", n=10, stamps=None, names=None, rows=None, extra=None):
    m = Msgs(fmt == "ros1")
    stamps = T0 + np.arange(n) * 10_000_000 if stamps is None else np.asarray(stamps)
    names = [JOINTS] * n if names is None else names
    rows = [np.arange(len(nm), dtype=float) + k for k, nm in enumerate(names)] if rows is None else rows
    msgs = [(int(T0 + k * 10_000_000), m.joint_state(s, nm, r)) for k, (s, nm, r) in enumerate(zip(stamps, names, rows))]
    topics = {"/joint_states": (JS, msgs)}
    topics.update(extra(m) if extra else {})
    return write_bag(tmp_path / name, fmt, topics)


def _file(p):
    return re.escape(str(p))


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_missing_and_unsupported_topics(bags, fmt):
    p = bags[fmt]
    with pytest.raises(ValueError, match=_file(p) + r".*\['/joint_state'\] not in the bag; it has .*"
                       r"/joint_states \(sensor_msgs/msg/JointState\).*/wrench \(geometry_msgs/msg/WrenchStamped\)"):
        read_bag(p, ["/joint_state"])
    with pytest.raises(ValueError, match=_file(p) + r": /chatter has type std_msgs/msg/String.*supported types"):
        read_bag(p, ["/joint_states", "/chatter"])


def test_joint_names_change(tmp_path):
    p = _js_bag(tmp_path, names=[JOINTS] * 5 + [JOINTS[:2]] * 5)
    with pytest.raises(ValueError, match=_file(p) + r": /joint_states message 5: the joint names changed .*3 joints.*2 joints"):
        read_bag(p, "/joint_states")
    p = _js_bag(tmp_path, "ros1", name="renamed", names=[JOINTS] * 5 + [["a", "b", "c"]] * 5)
    with pytest.raises(ValueError, match=_file(p) + r".*message 5: the joint names changed"):
        read_bag(p, "/joint_states")


def test_missing_field_values(tmp_path):
    p = _js_bag(tmp_path)
    with pytest.raises(ValueError, match=_file(p) + r".*message 0: 'velocity' has 0 values for 3 joints"):
        read_bag(p, "/joint_states", fields={"/joint_states": ["position", "velocity"]})


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_bad_stamps(tmp_path, fmt):
    st = T0 + np.arange(10) * 10_000_000
    dec = st.copy()
    dec[6] = st[4]
    p = _js_bag(tmp_path, fmt, "decreasing", stamps=dec)
    with pytest.raises(ValueError, match=_file(p) + r": /joint_states: header stamps must be strictly increasing; "
                       r"decreasing \(non-monotonic\) stamps at messages 5 and 6"):
        read_bag(p, "/joint_states")
    dup = st.copy()
    dup[3] = st[2]
    p = _js_bag(tmp_path, fmt, "duplicate", stamps=dup)
    with pytest.raises(ValueError, match=_file(p) + r".*duplicate stamps at messages 2 and 3"):
        read_bag(p, "/joint_states")
    # the receive times are fine: stamp="receive" reads it
    assert read_bag(p, "/joint_states", stamp="receive").lengths == [10]


def test_zero_stamps(tmp_path):
    p = _js_bag(tmp_path, name="zero", stamps=np.zeros(10, dtype=np.int64))
    with pytest.warns(UserWarning, match=_file(p) + r": /joint_states: every header stamp is zero; using the bag's receive"):
        d = read_bag(p, "/joint_states")
    np.testing.assert_allclose(d.times[0].numpy(), absolute(T0 + np.arange(10) * 10_000_000), rtol=0, atol=3e-7)
    assert d.metadata[0]["stamps"] == {"/joint_states": "receive"}
    some = T0 + np.arange(10) * 10_000_000
    some[:2] = 0
    p = _js_bag(tmp_path, name="somezero", stamps=some)
    with pytest.raises(ValueError, match=_file(p) + r".*messages \[0, 1\] \(2 in all\) have a zero header stamp"):
        read_bag(p, "/joint_states")


def test_nan_rows(tmp_path):
    rows = [np.array([0.0, 1.0, 2.0]) + k for k in range(10)]
    rows[4] = np.array([0.0, np.nan, 2.0])
    p = _js_bag(tmp_path, "ros1", rows=rows)
    with pytest.raises(ValueError, match=_file(p) + r": /joint_states: NaN/inf values in messages \[4\].*\['j2'\]"):
        read_bag(p, "/joint_states")


def test_empty_and_single_message_topics(tmp_path):
    def extra(m):
        return {"/wrench": (WRENCH, []), "/pose": (POSE, [(T0, m.pose(T0, [0, 0, 0], [0, 0, 0, 1]))])}

    for fmt in ("ros1", "ros2"):
        p = _js_bag(tmp_path, fmt, name=f"empty_{fmt}", extra=extra)
        with pytest.raises(ValueError, match=_file(p) + r": /wrench \(geometry_msgs/msg/WrenchStamped\) has no messages"):
            read_bag(p, ["/joint_states", "/wrench"])
        with pytest.raises(ValueError, match=_file(p) + r": /pose has 1 message; a recording needs >= 2"):
            read_bag(p, ["/joint_states", "/pose"])


def test_topics_not_overlapping(tmp_path):
    def extra(m):
        late = T0 + 10**9 + np.arange(5) * 2_000_000
        return {"/wrench": (WRENCH, [(int(n), m.wrench(n, np.zeros(6))) for n in late])}

    p = _js_bag(tmp_path, extra=extra)
    with pytest.raises(ValueError, match=_file(p) + r": the topics do not overlap in time"):
        read_bag(p, ["/joint_states", "/wrench"])


def test_bad_options(bags, tmp_path):
    p = bags["ros2"]
    with pytest.raises(ValueError, match=r"reference= .* or rate= .* not both"):
        read_bag(p, ["/joint_states", "/wrench"], reference="/wrench", rate=100.0)
    with pytest.raises(ValueError, match=r"reference '/pose' is not one of the topics read"):
        read_bag(p, ["/joint_states", "/wrench"], reference="/pose")
    with pytest.raises(ValueError, match=r"rate must be a finite number of Hz > 0"):
        read_bag(p, ["/joint_states"], rate=-1.0)
    with pytest.raises(ValueError, match=r"unknown or no fields \['pos'\]; valid fields are \['position', 'velocity', 'effort'\]"):
        read_bag(p, "/joint_states", fields={"/joint_states": ["pos"]})
    with pytest.raises(ValueError, match=r"fields names topics \['/wrench'\] that are not read"):
        read_bag(p, "/joint_states", fields={"/wrench": ["force"]})
    with pytest.raises(ValueError, match=r"stamp for /joint_states must be 'header' or 'receive'"):
        read_bag(p, "/joint_states", stamp="recv")
    with pytest.raises(ValueError, match=r"frames: /joint_states is a sensor_msgs/msg/JointState, not a TFMessage"):
        read_bag(p, "/joint_states", frames={"/joint_states": "tool0"})
    with pytest.raises(ValueError, match=_file(p) + r": /tf has no transform to child frame\(s\) \['ee'\]; its child frames are"):
        read_bag(p, "/tf", frames="ee")
    with pytest.raises(TypeError, match=r"dtype must be torch.float32 or torch.float64"):
        read_bag(p, "/joint_states", dtype=torch.int64)
    with pytest.raises(FileNotFoundError, match=r"no such bag"):
        read_bag(tmp_path / "nothing.bag", "/joint_states")
    (tmp_path / "folder").mkdir()
    with pytest.raises(ValueError, match=_file(tmp_path / "folder") + r": a folder but not a ROS 2 bag"):
        read_bag(tmp_path / "folder", "/joint_states")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(ValueError, match=_file(junk) + r": cannot read the bag"):
        read_bag(junk, "/joint_states")


def test_bare_storage_file(bags, recording):
    """A ROS 2 .mcap / .db3 file given directly (without its folder) reads the same."""
    for fmt, ext in (("mcap", ".mcap"), ("ros2", ".db3")):
        (f,) = [x for x in bags[fmt].iterdir() if x.suffix == ext]
        np.testing.assert_array_equal(read_bag(f, "/joint_states").values[0].numpy(), recording["pos"])


def test_without_rosbags(monkeypatch, bags):
    # None in sys.modules makes the import fail as if rosbags were not installed
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(ImportError, match=r"pip install rosbags"):
        read_bag(bags["ros2"], "/joint_states")


def test_supported_types_listed():
    assert set(SUPPORTED_TYPES) >= {JS, WRENCH, POSE, TRANSFORM, TF}


@pytest.mark.parametrize("fmt", FORMATS)
def test_load_dispatches_every_bag_layout(bags, fmt):
    # torchprim.data.load finds the bag by its layout (.bag file, ROS 2 folder) and passes the options on
    import torchprim as tp

    via_load = tp.data.load(bags[fmt], topics=["/joint_states", "/wrench"])
    direct = read_bag(bags[fmt], ["/joint_states", "/wrench"])
    assert via_load.channels == direct.channels
    torch.testing.assert_close(via_load.values[0], direct.values[0])
    torch.testing.assert_close(via_load.times[0], direct.times[0])
