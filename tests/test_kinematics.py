"""Kinematics: pytorch-kinematics FK equals MuJoCo's site pose; Jacobians; DLS IK."""

import mujoco
import numpy as np
import pytest
import torch

from mujoco_scenes import TWO_LINK
from torchprim.kinematics import Kinematics, rotation_error

D64 = torch.float64

THREE_DOF = """
<mujoco model="spatial3">
  <compiler angle="radian"/>
  <worldbody>
    <body name="base" pos="0.1 0 0.2" quat="0.9238795 0 0 0.3826834">
      <joint name="a" type="hinge" axis="0 0 1" range="-3 3"/>
      <geom type="cylinder" size="0.03 0.05" mass="1"/>
      <body name="upper" pos="0 0 0.1">
        <joint name="b" type="hinge" axis="0 1 0" range="-2 2"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="0.5"/>
        <body name="lower" pos="0.3 0 0">
          <joint name="c" type="hinge" axis="0 1 0" range="-2.5 2.5"/>
          <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.02" mass="0.3"/>
          <site name="ee" pos="0.25 0.02 0.01" quat="0.7071068 0.7071068 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("xml,site", [(TWO_LINK, "tip"), (THREE_DOF, "ee")])
def test_fk_equals_mujoco_site_pose(xml, site, gen, tmp_path):
    path = tmp_path / "arm.xml"
    path.write_text(xml)
    kin = Kinematics.from_mjcf(path, end=site)  # from a file, as the experiments do
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    qs = (torch.rand(20, m.nq, generator=gen, dtype=D64) * 2 - 1) * 2.0
    T = kin.fk(qs)
    for q, Tq in zip(qs, T):
        d.qpos[:] = q.numpy()
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(Tq[:3, 3].numpy(), d.site_xpos[sid], atol=1e-10)
        np.testing.assert_allclose(Tq[:3, :3].numpy(), d.site_xmat[sid].reshape(3, 3), atol=1e-10)


def test_jacobian_matches_finite_differences_and_mujoco(gen):
    kin = Kinematics.from_mjcf(THREE_DOF, end="ee")
    m = mujoco.MjModel.from_xml_string(THREE_DOF)
    d = mujoco.MjData(m)
    q = torch.tensor([0.3, -0.5, 0.8], dtype=D64)
    J = kin.jacobian(q)
    eps = 1e-6
    fd = torch.stack([(kin.position(q + eps * e) - kin.position(q - eps * e)) / (2 * eps) for e in torch.eye(3, dtype=D64)], -1)
    torch.testing.assert_close(J[:3], fd, atol=1e-8, rtol=0)
    d.qpos[:] = q.numpy()
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jp, jr = np.zeros((3, 3)), np.zeros((3, 3))
    mujoco.mj_jacSite(m, d, jp, jr, 0)
    np.testing.assert_allclose(J.numpy(), np.vstack([jp, jr]), atol=1e-10)
    Jb = kin.jacobian(torch.stack([q, q * 0.5]))
    assert Jb.shape == (2, 6, 3)
    torch.testing.assert_close(Jb[0], J)


def test_ik_reaches_reachable_targets_and_flags_unreachable(gen):
    kin = Kinematics.from_mjcf(THREE_DOF, end="ee")
    q_true = (torch.rand(16, 3, generator=gen, dtype=D64) * 2 - 1) * torch.tensor([2.5, 1.2, 1.5], dtype=D64)
    targets = kin.position(q_true)
    res = kin.ik(targets, q0=q_true + 0.3 * torch.randn(16, 3, generator=gen, dtype=D64), tol=1e-8, damping=1e-3)
    assert bool(res.converged.all()) and float(res.error.max()) < 1e-6
    torch.testing.assert_close(kin.position(res.q), targets, atol=1e-6, rtol=0)
    far = kin.ik(torch.tensor([5.0, 0.0, 0.0], dtype=D64), max_iter=50)
    assert not bool(far.converged) and float(far.error) > 1.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown end"):
        Kinematics.from_mjcf(THREE_DOF, end="hand")
    with pytest.raises(ValueError, match="no such model file"):
        Kinematics.from_mjcf("/nonexistent/arm.xml", end="ee")
    kin = Kinematics.from_mjcf(THREE_DOF, end="ee")
    with pytest.raises(ValueError, match=r"q must be \(\.\.\., 3\)"):
        kin.fk(torch.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        kin.fk(torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match="hinge or slide"):
        Kinematics.from_mjcf("<mujoco><worldbody><body name='b'><freejoint/><geom size='0.1'/></body></worldbody></mujoco>", end="b")


def test_ik_trajectory_keeps_one_branch(gen):
    kin = Kinematics.from_mjcf(THREE_DOF, end="ee")
    t = torch.linspace(0, 1, 40, dtype=D64)
    q_path = torch.stack([0.5 * torch.sin(3 * t), -0.4 + 0.3 * t, 0.9 - 0.5 * t], -1)  # (T, 3)
    targets = kin.position(q_path).expand(2, 40, 3)
    res = kin.ik_trajectory(targets, q0=q_path[0] + 0.05, tol=1e-9, damping=1e-4)
    assert res.q.shape == (2, 40, 3) and bool(res.converged.all())
    torch.testing.assert_close(kin.position(res.q), targets, atol=1e-7, rtol=0)
    assert float((res.q[0, 1:] - res.q[0, :-1]).abs().max()) < 0.2  # no jumps between branches


OFFSET_JOINTS = """
<mujoco><compiler angle="radian"/><worldbody>
  <body name="a" pos="0 0 0.1" euler="0.1 0.2 0.3"><joint name="j1" type="hinge" axis="0 0 1" pos="0.05 0.02 -0.03" ref="0.5"/>
    <geom size="0.02"/>
    <body name="b" pos="0.3 0 0"><joint name="j2" type="slide" axis="1 0 0" pos="0.01 0 0" ref="0.1"/><geom size="0.02"/>
      <body name="c" pos="0.2 0.05 0" quat="0.9 0.1 0.2 0.3"><joint name="j3" type="hinge" axis="0 1 1" pos="-0.04 0.03 0.02"/>
        <geom size="0.02"/><site name="tip" pos="0.1 0.02 -0.01" euler="0.3 0 0.1"/></body></body></body>
  <body name="box" pos="1 1 1"><freejoint/><geom size="0.05"/></body>
</worldbody></mujoco>
"""


def test_joint_positions_refs_and_free_bodies_off_the_chain(gen):
    """Joints with pos and ref (MuJoCo rotates about T(p) R(q - ref) T(-p)); a free-floating object
    elsewhere in the scene does not stop the arm's chain from being built."""
    m = mujoco.MjModel.from_xml_string(OFFSET_JOINTS)
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
    for end, get in (("tip", lambda: (d.site_xpos[sid], d.site_xmat[sid])),
                     ("c", lambda: (d.xpos[3], d.xmat[3]))):
        kin = Kinematics.from_mjcf(OFFSET_JOINTS, end=end)
        for _ in range(5):
            q = (torch.rand(3, generator=gen, dtype=D64) * 2 - 1)
            d.qpos[:3] = q.numpy()
            mujoco.mj_kinematics(m, d)
            T = kin.fk(q)
            pos, mat = get()
            np.testing.assert_allclose(T[:3, 3].numpy(), pos, atol=1e-10)
            np.testing.assert_allclose(T[:3, :3].numpy(), mat.reshape(3, 3), atol=1e-10)
    kin = Kinematics.from_mjcf(OFFSET_JOINTS, end="tip")
    q = torch.tensor([0.2, 0.05, -0.3], dtype=D64)
    eps = 1e-6
    fd = torch.stack([(kin.position(q + eps * e) - kin.position(q - eps * e)) / (2 * eps) for e in torch.eye(3, dtype=D64)], -1)
    torch.testing.assert_close(kin.jacobian(q)[:3], fd, atol=1e-8, rtol=0)
    # one start for many targets
    tg = kin.position(torch.rand(4, 3, generator=gen, dtype=D64) * 0.4)
    res = kin.ik(tg, q0=torch.zeros(3, dtype=D64), tol=1e-9, damping=1e-4)
    assert res.q.shape == (4, 3)


def test_rotation_error_matches_scipy_rotvec_including_near_pi(gen):
    from scipy.spatial.transform import Rotation

    rv = torch.randn(64, 3, generator=gen, dtype=D64)
    rv = rv / rv.norm(dim=-1, keepdim=True) * torch.rand(64, 1, generator=gen, dtype=D64) * np.pi  # angles in [0, pi)
    rv[0] = 0.0
    rv[1] = torch.tensor([0.0, 0.0, np.pi - 1e-6], dtype=D64)  # the near-pi branch, every sign and an off-axis axis
    rv[3] = torch.tensor([0.0, 0.0, -(np.pi - 5e-5)], dtype=D64)
    rv[4] = torch.tensor([-1.0, 0.0, 0.0], dtype=D64) * (np.pi - 2e-5)
    off = torch.tensor([0.3, -0.5, 0.8], dtype=D64)
    rv[5] = off / off.norm() * (np.pi - 3e-5)
    rv[6] = -off / off.norm() * (np.pi - 1e-4 + 1e-7)  # just inside the threshold
    rv[7] = -off / off.norm() * (np.pi - 1e-4 - 1e-7)  # just outside: the two branches agree
    rv[2] = torch.tensor([1e-8, 0.0, 0.0], dtype=D64)  # the series branch near 0
    R_err = torch.as_tensor(Rotation.from_rotvec(rv.numpy()).as_matrix())
    R = torch.as_tensor(Rotation.random(64, random_state=1).as_matrix())
    got = rotation_error(R_err @ R, R)  # R_target R^T = R_err
    torch.testing.assert_close(got, rv, atol=1e-7, rtol=0)


def test_pose_ik_on_the_7dof_arm_reaches_position_and_orientation():
    """Position + orientation IK against MuJoCo's own site pose (the board face down)."""
    from torchprim.sim import arm7_xml

    xml = arm7_xml("board")
    kin = Kinematics.from_mjcf(xml, end="ee")
    R_down = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=D64)
    targets = torch.tensor([[0.5, 0.05, 0.40], [0.45, -0.2, 0.5]], dtype=D64)
    q0 = torch.tensor([0.0, 0.6, 0.0, -1.3, 0.0, 0.9, 0.0], dtype=D64)
    res = kin.ik(targets, q0, rotation=R_down, tol=1e-9, max_iter=300)
    assert bool(res.converged.all()) and float(res.error.max()) < 1e-9
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    for q, p in zip(res.q, targets):
        d.qpos[:7] = q.numpy()
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[m.site("ee").id], p.numpy(), atol=1e-8)
        np.testing.assert_allclose(d.site_xmat[m.site("ee").id].reshape(3, 3), R_down.numpy(), atol=1e-7)
    free = kin.ik(targets, q0, tol=1e-9, max_iter=300)  # position only: the orientation is left free
    assert float(rotation_error(R_down, kin.fk(free.q)[..., :3, :3]).norm(dim=-1).max()) > 1e-3
    path = kin.ik_trajectory(torch.stack([targets[0], targets[0] + 0.01]), q0, rotation=R_down, tol=1e-9)
    assert path.q.shape == (2, 7) and bool(path.converged.all())
    with pytest.raises(ValueError, match="proper rotation"):
        kin.ik(targets, q0, rotation=2.0 * R_down)
    with pytest.raises(ValueError, match=r"rotation must be finite \(\.\.\., 3, 3\)"):
        kin.ik(targets, q0, rotation=torch.eye(2, dtype=D64))
    with pytest.raises(ValueError, match="do not broadcast"):
        kin.ik(targets, q0, rotation=R_down.expand(3, 3, 3))
    with pytest.raises(ValueError, match="rot_weight"):
        kin.ik(targets, q0, rotation=R_down, rot_weight=0.0)
    with pytest.raises(ValueError, match="T = 2 steps"):
        kin.ik_trajectory(torch.stack([targets[0], targets[0]]), q0, rotation=R_down.expand(3, 3, 3))


def test_ik_damping_is_validated_and_singular_systems_are_value_errors():
    """damping = 0 used to reach torch.linalg.cholesky with a singular J J^T (planar arm: the 3 x 3
    position system has rank 2) and fail with a raw _LinAlgError."""
    kin = Kinematics.from_mjcf(TWO_LINK, end="tip")
    q0 = torch.tensor([0.3, 0.4], dtype=D64)
    target = kin.position(torch.tensor([0.5, -0.7], dtype=D64))
    res = kin.ik(target, q0, tol=1e-9)  # rank-deficient J J^T, damped: finite and converged
    assert bool(res.converged) and bool(torch.isfinite(res.q).all())
    torch.testing.assert_close(kin.position(res.q), target, atol=1e-8, rtol=0)
    with pytest.raises(ValueError, match="damping must be > 0"):
        kin.ik(target, q0, damping=0.0)
    with pytest.raises(ValueError, match="increase damping"):  # damping^2 underflows: singular again
        kin.ik(target, q0, damping=1e-200)
    with pytest.raises(ValueError, match="damping must be finite"):
        kin.ik(target, q0, damping=float("inf"))
    assert kin.jacobian(torch.zeros(0, 2, dtype=D64)).shape == (0, 6, 2)  # an empty batch (pytorch-kinematics cannot)


KIN = Kinematics.from_mjcf(THREE_DOF, end="ee")
Z3 = torch.zeros(3, dtype=D64)
T3 = torch.tensor([0.3, 0.1, 0.3], dtype=D64)
BAD_KINEMATICS = [
    (lambda: KIN.fk("abc"), TypeError, "q must be"),
    (lambda: KIN.fk(None), TypeError, "q must be"),
    (lambda: KIN.fk(torch.zeros(3, dtype=torch.complex64)), TypeError, "complex"),
    (lambda: KIN.fk(torch.zeros(3, dtype=torch.float16)), TypeError, "float16"),
    (lambda: KIN.fk(torch.tensor(1.0)), ValueError, r"q must be \(\.\.\., 3\)"),
    (lambda: KIN.jacobian(torch.tensor([float("nan"), 0.0, 0.0])), ValueError, "q contains"),
    (lambda: KIN.position([0.1, 0.2]), ValueError, r"q must be \(\.\.\., 3\)"),
    (lambda: KIN.ik(T3, Z3, damping="a"), TypeError, "damping"),
    (lambda: KIN.ik(T3, Z3, damping=float("nan")), ValueError, "damping"),
    (lambda: KIN.ik(T3, Z3, max_iter=0), ValueError, "max_iter"),
    (lambda: KIN.ik(T3, Z3, max_iter=1.5), TypeError, "max_iter"),
    (lambda: KIN.ik(T3, Z3, tol=-1.0), ValueError, "tol"),
    (lambda: KIN.ik(T3, Z3, tol=float("nan")), ValueError, "tol"),
    (lambda: KIN.ik(T3, Z3, step=0.0), ValueError, "step"),
    (lambda: KIN.ik(T3, Z3, step=float("nan")), ValueError, "step"),
    (lambda: KIN.ik(T3, Z3, respect_limits="yes"), TypeError, "respect_limits"),
    (lambda: KIN.ik("abc", Z3), TypeError, "target"),
    (lambda: KIN.ik(torch.tensor([float("nan"), 0.0, 0.0]), Z3), ValueError, "target"),
    (lambda: KIN.ik(T3, torch.zeros(4)), ValueError, "q0"),
    (lambda: KIN.ik(T3, torch.tensor([float("nan"), 0.0, 0.0])), ValueError, "q0"),
    (lambda: KIN.ik(T3, Z3, rot_weight="x"), TypeError, "rot_weight"),
    (lambda: KIN.ik(T3, Z3, rotation=torch.eye(3, dtype=torch.complex128)), TypeError, "complex"),
    (lambda: KIN.ik(T3, Z3, rotation=torch.full((3, 3), float("nan"))), ValueError, "rotation"),
    (lambda: KIN.ik_trajectory(torch.zeros(0, 3), Z3), ValueError, "T >= 1"),
    (lambda: KIN.ik_trajectory(torch.zeros(2, 3), None), TypeError, "q0"),
    (lambda: KIN.ik_trajectory(torch.full((2, 3), float("nan")), Z3), ValueError, "targets"),
    (lambda: KIN.ik_trajectory("a", Z3), TypeError, "targets"),
    (lambda: rotation_error(torch.eye(3), torch.eye(2)), ValueError, r"R must be \(\.\.\., 3, 3\)"),
    (lambda: rotation_error("a", torch.eye(3)), TypeError, "R_target"),
    (lambda: rotation_error(torch.full((3, 3), float("nan")), torch.eye(3)), ValueError, "R_target"),
    (lambda: rotation_error(torch.eye(3).expand(2, 3, 3), torch.eye(3).expand(3, 3, 3)), ValueError, "broadcast"),
    (lambda: rotation_error(torch.eye(3, dtype=torch.float16), torch.eye(3)), TypeError, "float16"),
    (lambda: Kinematics.from_mjcf(THREE_DOF, end=3), TypeError, "end"),
    (lambda: Kinematics.from_mjcf(THREE_DOF, end=None), TypeError, "end"),  # used to crash the interpreter
    (lambda: Kinematics.from_mjcf(None, end="ee"), TypeError, "source"),
    (lambda: Kinematics.from_mjcf(THREE_DOF, end="nope"), ValueError, "unknown end"),
    (lambda: Kinematics.from_mjcf(THREE_DOF, end="ee", root=3), TypeError, "root"),
    (lambda: Kinematics.from_mjcf(THREE_DOF, end="ee", dtype=torch.float16), TypeError, "dtype"),
    (lambda: Kinematics.from_mjcf(THREE_DOF, end="ee", dtype="float64"), TypeError, "dtype"),
    (lambda: Kinematics.from_urdf(None, end="x"), TypeError, "source"),
    (lambda: Kinematics.from_urdf("<robot/>", end=1), TypeError, "end"),
]


@pytest.mark.parametrize("call,exc,word", BAD_KINEMATICS)
def test_bad_inputs_raise_named_errors(call, exc, word):
    with pytest.raises(exc, match=word):
        call()


def test_integer_and_list_inputs_are_converted():
    q = torch.tensor([0, 1, 0])
    torch.testing.assert_close(KIN.fk(q), KIN.fk(q.to(D64)))
    torch.testing.assert_close(KIN.fk([0.1, 0.2, 0.3]), KIN.fk(torch.tensor([0.1, 0.2, 0.3], dtype=D64)))  # rounded once
    torch.testing.assert_close(rotation_error(torch.eye(3, dtype=torch.int64), torch.eye(3)), torch.zeros(3))


def test_rotation_error_is_branch_free_with_validation_off(gen):
    """With validation off the near-pi axis is always computed and selected by torch.where (no host
    read of the angles): the same values, bitwise, with and without near-pi members, and vmap works."""
    import torchprim as tp
    from scipy.spatial.transform import Rotation

    rv = torch.randn(16, 3, generator=gen, dtype=D64)
    rv = rv / rv.norm(dim=-1, keepdim=True) * torch.rand(16, 1, generator=gen, dtype=D64) * 3.0  # all below pi - 1e-4
    R_err = torch.as_tensor(Rotation.from_rotvec(rv.numpy()).as_matrix())
    R = torch.as_tensor(Rotation.random(16, random_state=2).as_matrix())
    near = torch.as_tensor(Rotation.from_rotvec([[0.0, 0.0, np.pi - 1e-6]]).as_matrix())
    for Rt in (R_err @ R, torch.cat([R_err[:15], near]) @ R):
        on = rotation_error(Rt, R)
        with tp.validate_args(False):
            assert torch.equal(rotation_error(Rt, R), on)
            assert torch.equal(torch.func.vmap(rotation_error)(Rt, R), on)


def test_kinematics_value_checks_follow_the_switch():
    import torchprim as tp

    kin = Kinematics.from_mjcf(TWO_LINK, end="tip")
    bad = torch.tensor([0.3, float("nan")], dtype=D64)
    with pytest.raises(ValueError, match="NaN"):
        kin.fk(bad)
    with pytest.raises(ValueError, match="proper rotation"):
        kin.ik(torch.zeros(3, dtype=D64), rotation=2 * torch.eye(3, dtype=D64), max_iter=1)
    with tp.validate_args(False):
        assert bool(torch.isnan(kin.fk(bad)).any())  # not caught: NaN propagates
        kin.ik(torch.zeros(3, dtype=D64), rotation=2 * torch.eye(3, dtype=D64), max_iter=1)  # not checked
        with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):  # structural checks still run
            kin.fk(torch.zeros(3, dtype=D64))
