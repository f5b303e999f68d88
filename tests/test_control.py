"""Controllers: closed forms, batching, and hybrid force/motion control pressing on a MuJoCo table."""

import mujoco
import numpy as np
import pytest
import torch

import torchprim as tp
from mujoco_scenes import POINT_ON_TABLE
from torchprim.control import PD, CartesianImpedance, HybridForceMotion, selection_matrix
from torchprim.observer import MujocoMomentumObserver
from conftest import needs_dynamo

D64 = torch.float64


def test_pd_with_gravity_compensation_closed_form_and_batch():
    pd = PD(torch.tensor([100.0, 50.0], dtype=D64), 10.0)
    q = torch.tensor([[0.1, 0.2], [0.0, -0.3]], dtype=D64)
    qd = torch.tensor([[0.5, 0.0], [0.1, 0.1]], dtype=D64)
    qdes = torch.tensor([0.3, 0.0], dtype=D64)
    g = torch.tensor([1.0, 2.0], dtype=D64)
    tau = pd(q, qd, qdes, gravity=g)
    ref = torch.tensor([100.0, 50.0], dtype=D64) * (qdes - q) - 10.0 * qd + g
    torch.testing.assert_close(tau, ref)
    Kfull = torch.tensor([[100.0, 5.0], [5.0, 50.0]], dtype=D64)
    torch.testing.assert_close(PD(Kfull, 0.0)(q, qd, qdes), (Kfull @ (qdes - q).unsqueeze(-1)).squeeze(-1))


def test_cartesian_impedance_torque_is_jacobian_transpose_of_the_wrench():
    imp = CartesianImpedance(torch.tensor([500.0, 500.0, 100.0], dtype=D64), 20.0)
    x = torch.tensor([0.1, 0.0, 0.2], dtype=D64)
    xd = torch.tensor([0.0, 0.1, 0.0], dtype=D64)
    xdes = torch.tensor([0.2, 0.0, 0.2], dtype=D64)
    F = imp.wrench(x, xd, xdes)
    torch.testing.assert_close(F, torch.tensor([50.0, -2.0, 0.0], dtype=D64))
    J = torch.randn(3, 7, generator=torch.Generator().manual_seed(0), dtype=D64)
    torch.testing.assert_close(imp.torque(J, x, xd, xdes), J.T @ F)
    K_t = torch.diag(torch.tensor([10.0, 10.0, 10.0], dtype=D64))  # a per-call stiffness (e.g. blended)
    torch.testing.assert_close(imp.wrench(x, xd, xdes, stiffness=K_t), torch.tensor([1.0, -2.0, 0.0], dtype=D64))


def press_on_table(mode, f_des=10.0, seconds=3.0, with_observer=False, bandwidth=10.0):
    """Point-mass tool above a table; inner Cartesian PD + gravity; returns contact forces over time."""
    m = mujoco.MjModel.from_xml_string(POINT_ON_TABLE)
    d = mujoco.MjData(m)
    d.qpos[2] = 0.1  # slide joints from the world origin: qpos is the tool centre
    mujoco.mj_forward(m, d)
    dt = m.opt.timestep
    z_touch = 0.02 + 0.02  # table top + tool radius: the position reference of the demonstration
    kp, kd = 2000.0, 90.0
    # offset-to-force stiffness of this scene, measured with mode="below": ~1860 N/m (PD in series with contact)
    hybrid = HybridForceMotion.tuned(selection_matrix([0.0, 0.0, 1.0]), stiffness=1860.0, bandwidth=bandwidth,
                                     dt=dt, max_offset=0.05)
    obs = MujocoMomentumObserver(m, d, gain=200.0) if with_observer else None
    if obs:
        obs.reset()
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    forces, estimates = [], []
    f_meas = np.zeros(3)
    for k in range(int(seconds / dt)):
        t = k * dt
        x_ref = np.array([0.1 * min(t, 1.0), 0.0, z_touch + max(0.0, 0.03 * (1 - 2 * t))])  # descend, then slide
        if mode == "hybrid":  # force reference from 0 at contact (t = 0.5 s) up to f_des by t = 1 s
            f_ref = f_des * min(1.0, max(0.0, (t - 0.5) / 0.5))
            x_ref = hybrid.step(torch.as_tensor(x_ref), torch.tensor([0.0, 0.0, -f_ref], dtype=D64),
                                torch.as_tensor(f_meas)).numpy()
        elif mode == "below":  # position control 5 mm below the surface: measures the loop stiffness
            x_ref = x_ref - np.array([0.0, 0.0, 0.005])
        d.ctrl[:] = kp * (x_ref - d.qpos) - kd * d.qvel + np.array([0.0, 0.0, 9.81])  # PD + gravity (1 kg)
        mujoco.mj_step(m, d)
        f_on_table = np.zeros(3)  # force the tool exerts on the table, world frame
        for i in range(d.ncon):
            c = d.contact[i]
            if table in (c.geom1, c.geom2):
                f6 = np.zeros(6)
                mujoco.mj_contactForce(m, d, i, f6)
                frame = c.frame.reshape(3, 3)  # rows: normal, tangent1, tangent2 (from geom1 to geom2)
                f_world = frame.T @ f6[:3]  # force on geom2 from geom1
                f_on_table += f_world if c.geom1 != table else -f_world
        f_meas = f_on_table
        forces.append(f_on_table.copy())
        if obs:
            obs.update()
            estimates.append(-obs.force("tip"))  # the observer sees the force on the robot
    return np.array(forces), np.array(estimates)


def test_hybrid_control_tracks_the_force_position_control_does_not():
    f_h, _ = press_on_table("hybrid")
    f_p, _ = press_on_table("position")
    f_b, _ = press_on_table("below")
    steady_h = f_h[-1000:, 2]  # last second: sliding at constant force
    steady_p = f_p[-1000:, 2]
    assert abs(steady_h.mean() + 10.0) < 0.1  # within 1 % of the 10 N reference (pushing down)
    assert np.abs(steady_h + 10.0).max() < 0.5
    assert abs(steady_p.mean()) < 1.0  # position control at the touch height: far from 10 N
    assert -f_b[-1000:, 2].mean() / 0.005 == pytest.approx(1860.0, rel=0.05)  # the stiffness used for tuning


def test_observer_sees_the_contact_force_without_a_sensor():
    f, est = press_on_table("hybrid", with_observer=True, seconds=2.0)
    late = slice(-800, None)
    err = np.abs(est[late] - f[late]).max(0)
    assert err[2] < 0.05 * 10.0  # the normal force within 5 % (0.5 N)


def test_pd_uses_the_desired_velocity():
    pd = PD(10.0, 2.0)
    z = torch.zeros(2, dtype=D64)
    torch.testing.assert_close(pd(z, z, z, qd_des=torch.tensor([1.0, -1.0], dtype=D64)), torch.tensor([2.0, -2.0], dtype=D64))


def test_hybrid_step_closed_form_and_anti_windup():
    S = selection_matrix([0.0, 0.0, 1.0])
    h = HybridForceMotion(S, kp=0.1, ki=2.0, dt=0.01, damping=5.0)
    x = torch.zeros(3, dtype=D64)
    e = 4.0  # f_des - f_meas along z
    out1 = h.step(x, torch.tensor([0.0, 0.0, e]), torch.zeros(3))
    I1 = e * 0.01
    u1 = 0.1 * e + 2.0 * I1
    r1 = u1 * 0.01
    torch.testing.assert_close(out1[2], torch.tensor(r1 * 0.01, dtype=D64))
    out2 = h.step(x, torch.tensor([0.0, 0.0, e]), torch.zeros(3))
    I2 = I1 + e * 0.01
    r2 = r1 + (0.1 * e + 2.0 * I2 - 5.0 * r1) * 0.01
    torch.testing.assert_close(out2[2], torch.tensor(r1 * 0.01 + r2 * 0.01, dtype=D64))
    torch.testing.assert_close(out2[:2], torch.zeros(2, dtype=D64))  # position-controlled directions untouched
    # saturation: 5 s asking for force in free air; the offset stops at max_offset along S and the
    # integral does not wind up (it freezes once saturated)
    Sd = selection_matrix([1.0, 2.0, 0.0])
    hs = HybridForceMotion(Sd, kp=0.1, ki=2.0, dt=0.01, damping=5.0, max_offset=0.05)
    for _ in range(500):
        out = hs.step(x, torch.tensor([3.0, 6.0, 0.0], dtype=D64), torch.zeros(3))
    assert float(out.norm()) == pytest.approx(0.05)  # |S dx| = max_offset, along the direction
    assert float(hs.integral.norm()) < 3.0  # frozen at saturation (~0.26 s); 5 s * 6.7 N = 33 N s without it


def test_hybrid_recovers_quickly_after_free_air_saturation():
    f, _ = press_on_table("hybrid", seconds=3.0)
    # the force ramp starts at contact; even with the windup guard active from the beginning the
    # force never overshoots far above the 10 N target
    assert float((-f[:, 2]).max()) < 15.0


def test_bad_inputs():
    with pytest.raises(ValueError, match="direction"):
        selection_matrix([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="dt"):
        HybridForceMotion(torch.eye(3), 0.1, 0.1, dt=0.0)
    h = HybridForceMotion(torch.eye(3), 0.1, 0.1, dt=0.01)
    h.step(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="reset"):
        h.step(torch.zeros(3, 3), torch.zeros(3, 3), torch.zeros(3, 3))
    h.reset()
    with pytest.raises(ValueError, match=r"f_meas must be"):
        h.step(torch.zeros(3), torch.zeros(3), torch.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        h.step(torch.zeros(3), torch.zeros(3), torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match=r"qd must be"):
        PD(1.0, 1.0)(torch.zeros(3), torch.zeros(2), torch.zeros(3))
    with pytest.raises(ValueError, match="gravity contains NaN"):
        PD(1.0, 1.0)(torch.zeros(3), torch.zeros(3), torch.zeros(3), gravity=torch.tensor([0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match=r"kp must be"):
        PD(torch.ones(2), 1.0)(torch.zeros(3), torch.zeros(3), torch.zeros(3))
    with pytest.raises(ValueError, match="x contains NaN"):
        CartesianImpedance(1.0, 1.0).wrench(torch.tensor([float("nan"), 0, 0]), torch.zeros(3), torch.zeros(3))
    with pytest.raises(TypeError, match="max_offset"):  # a tensor of 3 where a number is required
        HybridForceMotion(torch.eye(3), 0.1, 0.1, dt=0.01, max_offset=torch.ones(3))
    with pytest.raises(ValueError, match="kp"):
        PD(float("nan"), 1.0)
    with pytest.raises(ValueError, match="stiffness and bandwidth"):
        HybridForceMotion.tuned(torch.eye(3), stiffness=0.0, bandwidth=10.0, dt=0.001)
    h = HybridForceMotion.tuned(torch.eye(3), stiffness=1000.0, bandwidth=10.0, dt=0.001)
    assert (float(h.kp), float(h.ki), h.damping) == pytest.approx((0.3, 1.0, 30.0))


def test_batch_mismatches_and_overflow_are_value_errors():
    with pytest.raises(ValueError, match="do not broadcast"):  # q / qd batch mismatch
        PD(1.0, 1.0)(torch.zeros(2, 3), torch.zeros(4, 3), torch.zeros(3))
    with pytest.raises(ValueError, match="batch dims of kp"):  # per-member gains vs the state's batch (RuntimeError before)
        PD(torch.eye(3).expand(4, 3, 3), 1.0)(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3))
    imp = CartesianImpedance(1.0, 1.0)
    x = torch.zeros(2, 3, dtype=D64)
    with pytest.raises(ValueError, match="batch dims of stiffness"):
        imp.wrench(x, x, x, stiffness=torch.eye(3, dtype=D64).expand(4, 3, 3))
    with pytest.raises(ValueError, match="batch dims of jacobian"):
        imp.torque(torch.zeros(4, 3, 7, dtype=D64), x, x, x)
    with pytest.raises(ValueError, match="gravity"):
        imp.torque(torch.zeros(3, 7, dtype=D64), x, x, x, gravity=torch.zeros(4, 7, dtype=D64))
    h = HybridForceMotion(torch.eye(3, dtype=D64), 1e300, 1e300, 0.01)
    with pytest.raises(ValueError, match="overflowed"):  # was a silent inf reference
        h.step(torch.zeros(3, dtype=D64), torch.tensor([1e10, 0.0, 0.0], dtype=D64), torch.zeros(3, dtype=D64))
    assert float(h.offset.abs().max()) == 0.0  # the state is left as it was
    # a direction of 1e300 entries: its 2-norm overflowed and S came back 0
    torch.testing.assert_close(selection_matrix(torch.tensor([1e300, 1e300, 0.0], dtype=D64)),
                               selection_matrix(torch.tensor([1.0, 1.0, 0.0], dtype=D64)))


Z = torch.zeros(3, dtype=D64)


def _hstep(**kw):
    return HybridForceMotion(torch.eye(3, dtype=D64), 0.1, 0.1, 0.01).step(**kw)


BAD_CONTROL = [
    (lambda: PD("a", 1.0), TypeError, "kp"),
    (lambda: PD(None, 1.0), TypeError, "kp"),
    (lambda: PD(1 + 1j, 1.0), TypeError, "complex"),
    (lambda: PD(torch.ones(3, dtype=torch.float16), 1.0), TypeError, "float16"),
    (lambda: PD(1.0, float("inf")), ValueError, "kd"),
    (lambda: PD(1.0, -1.0), ValueError, "kd"),
    (lambda: PD(1.0, 1.0)(torch.tensor(1.0), torch.tensor(1.0), torch.tensor(1.0)), ValueError, "q must be"),
    (lambda: PD(1.0, 1.0)("a", Z, Z), TypeError, "q must be"),
    (lambda: PD(1.0, 1.0)(None, Z, Z), TypeError, "q must be"),
    (lambda: PD(1.0, 1.0)(torch.zeros(3, dtype=torch.complex64), Z, Z), TypeError, "complex"),
    (lambda: PD(1.0, 1.0)(Z, torch.zeros(3, dtype=torch.complex64), Z), TypeError, "qd is complex"),
    (lambda: PD(1.0, 1.0)(torch.zeros(3, dtype=torch.bfloat16), Z, Z), TypeError, "bfloat16"),
    (lambda: PD(1.0, 1.0)(torch.zeros(0), torch.zeros(0), torch.zeros(0)), ValueError, "n >= 1"),
    (lambda: PD(1.0, 1.0)(Z, Z, Z, qd_des=torch.full((3,), float("nan"))), ValueError, "qd_des"),
    (lambda: CartesianImpedance("a", 1.0), TypeError, "stiffness"),
    (lambda: CartesianImpedance(1.0, 1.0).wrench(Z, Z, Z, stiffness="a"), TypeError, "stiffness"),
    (lambda: CartesianImpedance(1.0, 1.0).wrench(Z, Z, Z, stiffness=torch.full((3,), float("nan"))), ValueError, "stiffness"),
    (lambda: CartesianImpedance(1.0, 1.0).wrench(torch.tensor(0.0), Z, Z), ValueError, "x must be"),
    (lambda: CartesianImpedance(1.0, 1.0).torque("a", Z, Z, Z), TypeError, "jacobian"),
    (lambda: CartesianImpedance(1.0, 1.0).torque(torch.zeros(3, 7, dtype=torch.complex64), Z, Z, Z), TypeError, "complex"),
    (lambda: CartesianImpedance(1.0, 1.0).torque(torch.zeros(3, 0), Z, Z, Z), ValueError, "jacobian"),
    (lambda: selection_matrix(None), TypeError, "direction"),
    (lambda: selection_matrix("abc"), TypeError, "direction"),
    (lambda: selection_matrix(torch.ones(3, dtype=torch.complex64)), TypeError, "complex"),
    (lambda: selection_matrix([1.0, 0.0, 0.0], dim="3"), TypeError, "dim"),
    (lambda: selection_matrix([], dim=0), ValueError, "dim"),
    (lambda: selection_matrix([float("nan"), 0.0, 0.0]), ValueError, "direction"),
    (lambda: HybridForceMotion("a", 0.1, 0.1, 0.01), TypeError, "selection"),
    (lambda: HybridForceMotion(torch.eye(3, dtype=torch.complex64), 0.1, 0.1, 0.01), TypeError, "complex"),
    (lambda: HybridForceMotion(torch.zeros(0, 0), 0.1, 0.1, 0.01), ValueError, "selection"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, "a"), TypeError, "dt"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, None), TypeError, "dt"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, 0.01, damping="a"), TypeError, "damping"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, 0.01, damping=-1.0), ValueError, "damping"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, 0.01, max_offset=0.0), ValueError, "max_offset"),
    (lambda: HybridForceMotion(torch.eye(3), "a", 0.1, 0.01), TypeError, "kp"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, torch.ones(2), 0.01), ValueError, "ki"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, 0.01).reset(5), TypeError, "batch_shape"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, 0.01).reset((-1,)), ValueError, "batch_shape"),
    (lambda: HybridForceMotion(torch.eye(3), 0.1, 0.1, 0.01).reset("ab"), TypeError, "batch_shape"),
    (lambda: _hstep(x_ref="a", f_des=Z, f_meas=Z), TypeError, "x_ref"),
    (lambda: _hstep(x_ref=torch.zeros(3, dtype=torch.complex64), f_des=Z, f_meas=Z), TypeError, "complex"),
    (lambda: _hstep(x_ref=torch.zeros(3, dtype=torch.float16), f_des=Z, f_meas=Z), TypeError, "float16"),
    (lambda: _hstep(x_ref=Z, f_des=torch.zeros(3, dtype=torch.complex64), f_meas=Z), TypeError, "f_des"),
    (lambda: HybridForceMotion.tuned(torch.eye(3), "a", 10.0, 0.01), TypeError, "stiffness"),
    (lambda: HybridForceMotion.tuned(torch.eye(3), float("nan"), 10.0, 0.01), ValueError, "stiffness"),
    (lambda: HybridForceMotion.tuned(torch.eye(3), 100.0, float("inf"), 0.01), ValueError, "bandwidth"),
]


@pytest.mark.parametrize("call,exc,word", BAD_CONTROL)
def test_bad_inputs_raise_named_errors(call, exc, word):
    with pytest.raises(exc, match=word):
        call()


def test_numbers_lists_and_integers_are_converted():
    h = HybridForceMotion(torch.eye(3, dtype=D64), 0.1, 0.1, 0.01, max_offset=torch.tensor(0.5))  # a 0-d tensor is a number
    out = h.step(torch.zeros(3, dtype=torch.int64), [0.0, 0.0, 1.0], Z)  # int reference: the controller's dtype
    assert out.dtype == D64
    torch.testing.assert_close(PD(2, 1)([1, 2], [0, 0], [0, 0]), torch.tensor([-2.0, -4.0]))


# ---------------------------------------------------------------------------------------------- validation off, torch.compile


def _hybrid(max_offset=None):
    return HybridForceMotion(selection_matrix(torch.tensor([0.0, 0.0, 1.0], dtype=D64)), kp=0.02, ki=0.5, dt=0.01,
                             damping=5.0, max_offset=max_offset)


def _hybrid_inputs(n=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return [(torch.randn(3, generator=gen, dtype=D64), torch.tensor([0.0, 0.0, 8.0], dtype=D64),
             torch.randn(3, generator=gen, dtype=D64)) for _ in range(n)]


def test_validation_off_skips_the_value_checks_only():
    nan = torch.tensor([float("nan"), 0.0], dtype=D64)
    pd = PD(torch.tensor([1.0, 2.0], dtype=D64), 0.5)
    with pytest.raises(ValueError, match="q contains NaN"):
        pd(nan, Z[:2], Z[:2])
    h = HybridForceMotion(torch.eye(3, dtype=D64), 1e300, 1e300, 0.01)
    big = (torch.zeros(3, dtype=D64), torch.tensor([1e10, 0.0, 0.0], dtype=D64), torch.zeros(3, dtype=D64))
    with tp.validate_args(False):
        assert bool(torch.isnan(pd(nan, Z[:2], Z[:2])[0]))  # not checked: the NaN propagates
        assert not bool(torch.isfinite(h.step(*big)).all())  # the overflow check is a value check too
        with pytest.raises(ValueError, match=r"q_des must be \(\.\.\., 2\)"):  # shapes are checked always
            pd(Z[:2], Z[:2], Z)
        with pytest.raises(ValueError, match="kp must be finite and >= 0"):  # a Python number is checked always
            PD(-1.0, 1.0)
        PD(torch.tensor([-1.0, 1.0], dtype=D64), 1.0)  # a tensor's values are not


@needs_dynamo
@pytest.mark.parametrize("max_offset", [None, 2e-4])
def test_hybrid_step_compiles_fullgraph_and_matches_eager(max_offset):
    eager, comp = _hybrid(max_offset), _hybrid(max_offset)
    eager.reset(()), comp.reset(())
    torch._dynamo.reset()
    try:
        with tp.validate_args(False):
            step = torch.compile(comp.step, fullgraph=True, backend="eager")  # a graph break would raise
            for x_ref, f_des, f_meas in _hybrid_inputs():  # the state carries over: compare every step
                torch.testing.assert_close(step(x_ref, f_des, f_meas), eager.step(x_ref, f_des, f_meas), rtol=1e-12, atol=0)
    finally:
        torch._dynamo.reset()
    torch.testing.assert_close(comp.integral, eager.integral, rtol=1e-12, atol=0)
    if max_offset is not None:  # saturated by the end: the branch-free torch.where path ran compiled
        assert float(eager.offset.norm()) == pytest.approx(max_offset)


@needs_dynamo
def test_pd_and_cartesian_impedance_compile_fullgraph():
    gen = torch.Generator().manual_seed(3)
    pd = PD(torch.full((7,), 100.0, dtype=D64), torch.full((7,), 20.0, dtype=D64))
    imp = CartesianImpedance(torch.tensor([500.0, 400.0, 300.0], dtype=D64), 40.0)
    q, qd, qdes, g = (torch.randn(7, generator=gen, dtype=D64) for _ in range(4))
    J = torch.randn(3, 7, generator=gen, dtype=D64)
    x, xd, xdes = (torch.randn(3, generator=gen, dtype=D64) for _ in range(3))
    torch._dynamo.reset()
    try:
        with tp.validate_args(False):
            got_pd = torch.compile(pd, fullgraph=True, backend="eager")(q, qd, qdes, gravity=g)
            got_imp = torch.compile(imp.torque, fullgraph=True, backend="eager")(J, x, xd, xdes)
            torch.testing.assert_close(got_pd, pd(q, qd, qdes, gravity=g), rtol=1e-12, atol=0)
            torch.testing.assert_close(got_imp, imp.torque(J, x, xd, xdes), rtol=1e-12, atol=0)
    finally:
        torch._dynamo.reset()
    torch.testing.assert_close(got_pd, 100.0 * (qdes - q) - 20.0 * qd + g)  # the law itself


def test_vmap_over_the_pd_law_and_the_impedance_wrench():
    gen = torch.Generator().manual_seed(4)
    pd = PD(torch.full((3,), 10.0, dtype=D64), 2.0)
    imp = CartesianImpedance(torch.eye(3, dtype=D64) * 300.0, 30.0)
    q, qd, qdes = (torch.randn(5, 3, generator=gen, dtype=D64) for _ in range(3))
    with tp.validate_args(False):
        torch.testing.assert_close(torch.func.vmap(pd)(q, qd, qdes), pd(q, qd, qdes))
        torch.testing.assert_close(torch.func.vmap(imp.wrench)(q, qd, qdes), imp.wrench(q, qd, qdes))


def test_pd_scalar_gains_fast_law_equals_the_tensor_law_and_follows_edits():
    """Scalar gains take the law with Python numbers; it equals the closed form (and the tensor-gain
    law, reached through gains that require grad), and an in-place edit or a new gain tensor is used."""
    gen = torch.Generator().manual_seed(3)
    q, qd, qs, qds, g = (torch.randn(4, 7, generator=gen, dtype=torch.float64) for _ in range(5))
    pd = PD(200.0, 20.0)
    assert pd._scalars is not None
    ref = 200.0 * (qs - q) + 20.0 * (qds - qd) + g
    torch.testing.assert_close(pd(q, qd, qs, qds, gravity=g), ref, rtol=1e-14, atol=1e-12)
    torch.testing.assert_close(pd(q, qd, qs), 200.0 * (qs - q) - 20.0 * qd, rtol=1e-14, atol=1e-12)
    slow = PD(torch.tensor(200.0, requires_grad=True), torch.tensor(20.0, requires_grad=True))
    assert slow._scalars is None
    torch.testing.assert_close(pd(q, qd, qs, qds, gravity=g), slow(q, qd, qs, qds, gravity=g).detach(),
                               rtol=1e-14, atol=1e-12)
    with torch.no_grad():
        pd.kp.mul_(2.0)  # an in-place edit of the gain is seen
    torch.testing.assert_close(pd(q, qd, qs), 400.0 * (qs - q) - 20.0 * qd, rtol=1e-14, atol=1e-12)
    pd.kd = torch.tensor(5.0)  # so is a new gain tensor
    torch.testing.assert_close(pd(q, qd, qs), 400.0 * (qs - q) - 5.0 * qd, rtol=1e-14, atol=1e-12)
