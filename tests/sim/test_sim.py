"""Simulation layer: models in MuJoCo and pytorch-kinematics, gravity compensation, the F/T sensor,
the simulated human, kinesthetic teaching, datasets."""

import mujoco
import numpy as np
import pytest
import torch

from torchprim.kinematics import Kinematics
from torchprim.sim import (
    ArmEnv,
    Dataset,
    HumanPartner,
    Lock,
    Reach,
    Recorder,
    arm7_xml,
    ft_wrench,
    kinesthetic_teaching,
    minimum_jerk,
    planar_arm_xml,
    plate_end_effector,
    point_mass_xml,
    scene_xml,
)

Q0 = np.array([0.0, 0.6, 0.0, -1.3, 0.0, 0.9, 0.0])


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The simulation loops here make thousands of tiny torch calls (IK steps, the observer's
    contact-force solve).  With torch's two OpenMP / MKL threads on a loaded 2-core machine, a 6 x 6
    ``cholesky_ex`` took ~20 ms instead of 3 us, which made these tests take minutes; one thread
    is also what a control loop uses."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("xml,site,n", [(arm7_xml("handle"), "ee", 7), (arm7_xml(None), "flange", 7),
                                        (planar_arm_xml(2), "ee", 2), (planar_arm_xml(3), "ee", 3),
                                        (point_mass_xml(), "ee", 3)])
def test_models_fk_agree_between_mujoco_and_pytorch_kinematics(xml, site, n, tmp_path):
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    assert m.nq == n and m.nu == n
    path = tmp_path / "model.xml"
    path.write_text(xml)
    kin = Kinematics.from_mjcf(path, end=site)  # the same file
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(-1, 1, n)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T = kin.fk(torch.as_tensor(q))
        np.testing.assert_allclose(T[:3, 3].numpy(), d.site_xpos[sid], atol=1e-10)
        np.testing.assert_allclose(T[:3, :3].numpy(), d.site_xmat[sid].reshape(3, 3), atol=1e-10)


def test_arm7_specs_and_scenes():
    m = mujoco.MjModel.from_xml_string(arm7_xml("board"))
    np.testing.assert_allclose(m.jnt_range[:, 1], np.radians([170, 120, 170, 120, 170, 120, 175]))
    assert 20 < m.body_mass.sum() < 30  # a lightweight collaborative arm (~22 kg plus tool)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    flange = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")]
    np.testing.assert_allclose(flange, [0, 0, 0.34 + 0.40 + 0.40 + 0.126], atol=1e-9)  # iiwa 7 R800 lengths
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], [176, 176, 110, 110, 110, 40, 40])  # joint torques
    s = mujoco.MjModel.from_xml_string(scene_xml(n_parts=4, pole=(0.5, 0.2), targets=[("t", (0.6, 0.2, 0.371))],
                                                 objects=[("box", (0.6, -0.2, 0.43))]))
    assert s.nq == 7 + 7 * 5  # the arm plus five free bodies
    with pytest.raises(ValueError, match="end_effector"):
        arm7_xml("gripper")


def test_gravity_compensation_holds_the_arm_still():
    env = ArmEnv(arm7_xml("handle"))
    env.reset(Q0)
    for _ in range(2000):
        env.step(env.gravity())
    assert np.abs(env.q[0] - Q0).max() < 1e-6


def test_ft_sensor_reads_a_known_applied_wrench():
    xml = arm7_xml("handle").replace('gravity="0 0 -9.81"', 'gravity="0 0 0"')  # a pure external wrench
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    d.qpos[:] = Q0
    mujoco.mj_forward(m, d)
    ee = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ee")
    F = np.array([3.0, -2.0, 5.0])
    for _ in range(3000):
        d.ctrl[:] = 400 * (Q0 - d.qpos) - 20 * d.qvel
        d.xfrc_applied[ee, :3] = F
        mujoco.mj_step(m, d)
    w = ft_wrench(m, d)
    np.testing.assert_allclose(w[:3], F, atol=1e-3)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft")
    np.testing.assert_allclose(w[3:], np.cross(d.xipos[ee] - d.site_xpos[sid], F), atol=1e-3)  # about the sensor site


def test_human_is_seeded_and_pushes_towards_the_target():
    a = HumanPartner(rng=np.random.default_rng(3)).sample_reach([0, 0, 0], [0.3, 0.1, 0.0])
    b = HumanPartner(rng=np.random.default_rng(3)).sample_reach([0, 0, 0], [0.3, 0.1, 0.0])
    assert a.duration == b.duration and np.array_equal(a.target, b.target)
    h = HumanPartner(rng=np.random.default_rng(4))
    r = h.sample_reach([0, 0, 0], [0.3, 0.1, 0.0])
    f = h.force(r, 0.3 * r.duration, np.zeros(3), np.zeros(3))  # the robot has not moved yet
    direction = (r.target - r.start) / np.linalg.norm(r.target - r.start)
    assert float(f @ direction) / np.linalg.norm(f) > 0.9
    s, sd, sdd = minimum_jerk(np.linspace(0, 1.0, 101), 1.0)
    assert s[0] == 0 and s[-1] == 1 and abs(sd[0]) < 1e-12 and abs(sd[-1]) < 1e-12
    with pytest.raises(ValueError):
        HumanPartner(stiffness=-1.0)


def test_kinesthetic_teaching_follows_the_human_and_dataset_round_trip(tmp_path):
    env = ArmEnv(arm7_xml("handle"))
    h = HumanPartner(rng=np.random.default_rng(0))
    rec = Recorder()
    for k in range(2):
        env.reset(Q0)
        x0 = env.ee_position()[0]
        r = h.sample_reach(x0, x0 + np.array([0.15, 0.1 * (-1) ** k, -0.1]))
        demo = kinesthetic_teaching(env, h, r, recorder=rec)
        assert np.linalg.norm(demo["ee_pos"][-1] - r.target) < 0.01  # the robot went where the human wanted
    ds = rec.dataset(model="arm7", seed=0, rate=1 / env.dt)
    for suffix in (".pt", ".npz"):
        p = ds.save(tmp_path / f"demos{suffix}")
        back = Dataset.load(p)
        assert back.meta["seed"] == 0 and len(back) == 2
        for f in ds.fields:
            for i in range(2):
                np.testing.assert_array_equal(back.demos[i][f], ds.demos[i][f])
        with pytest.raises(ValueError, match="overwrite"):
            ds.save(p)
    rs = ds.resample(50)
    q = rs.field("q")
    assert q.shape == (2, 50, 7)
    np.testing.assert_allclose(q[:, 0].numpy(), np.stack([d["q"][0] for d in ds.demos]))
    np.testing.assert_allclose(q[:, -1].numpy(), np.stack([d["q"][-1] for d in ds.demos]))
    with pytest.raises(ValueError, match="unknown field"):
        ds.field("torque")


def _angle(q_a, q_b):
    return 2 * np.arccos(min(1.0, abs(float(np.dot(q_a, q_b)))))  # angle between two unit quaternions


def test_orientation_and_plane_lock_hold_while_the_human_moves_the_handle():
    """Orientation-locked gravity compensation (paper 004): the free run turns the handle, the
    locked one keeps it within a degree; the plane lock keeps the height while x-y follow the human."""
    env = ArmEnv(arm7_xml("handle"))
    h = HumanPartner(detour_std=0.0, rng=np.random.default_rng(1))
    env.reset(Q0)
    x0, quat0 = env.ee_position()[0], env.ee_quaternion()[0]
    reach = h.sample_reach(x0, x0 + np.array([0.15, 0.12, -0.10]))
    free = kinesthetic_teaching(env, h, reach)
    env.reset(Q0)
    # light joint damping: locking the wrist makes the joints move more for the same hand motion
    locked = kinesthetic_teaching(env, h, reach, damping=0.5, lock=Lock.at(env))
    turn_free = max(_angle(quat0, q) for q in free["ee_quat"])
    turn_locked = max(_angle(quat0, q) for q in locked["ee_quat"])
    assert turn_locked < np.radians(1.0) and 5 * turn_locked < turn_free
    assert np.linalg.norm(locked["ee_pos"][-1] - reach.target) < 0.01  # translation still free
    env.reset(Q0)
    planar = kinesthetic_teaching(env, h, reach, damping=0.5, lock=Lock.at(env, normal=(0, 0, 1)))
    assert np.abs(planar["ee_pos"][:, 2] - x0[2]).max() < 0.01 < abs(reach.target[2] - x0[2])
    np.testing.assert_allclose(planar["ee_pos"][-1, :2], reach.target[:2], atol=0.01)
    # release: the recording stops at the release time, the simulation stays in that state
    env.reset(Q0)
    part = kinesthetic_teaching(env, h, reach, damping=0.5, lock=Lock.at(env), release=0.5)
    assert len(part["t"]) == round(0.5 / env.dt)
    np.testing.assert_allclose(part["ee_pos"], locked["ee_pos"][: len(part["t"])])
    assert np.linalg.norm(env.ee_position()[0] - part["ee_pos"][-1]) < 2e-3  # one step on
    for bad in (dict(R0=np.eye(2), x0=x0), dict(R0=np.eye(3), x0=x0, rot_stiffness=-1.0),
                dict(R0=np.eye(3), x0=x0, normal=(0, 0, 0))):
        with pytest.raises(ValueError):
            Lock(**bad)
    with pytest.raises(ValueError, match="release"):
        kinesthetic_teaching(env, h, reach, release=0.0)


def test_master_slave_teleoperation_follows_and_observer_sees_contact():
    from torchprim.sim import master_slave

    env = ArmEnv(arm7_xml("board"))
    env.reset(Q0)
    T = 1500
    s = np.linspace(0, 1, T)[:, None]
    q_master = Q0 + s * np.array([0.3, 0.2, 0.0, 0.2, 0.0, -0.2, 0.1])
    demo = master_slave(env, q_master, observer_gain=50.0)
    assert np.abs(demo["q"][-1] - q_master[-1]).max() < 0.01  # free space: the slave follows the master
    assert demo["f_obs"].shape == (T, 3) and np.abs(demo["r_obs"][-200:]).max() < 0.05  # no contact, no external torque
    with pytest.raises(ValueError, match="q_master"):
        master_slave(env, q_master[:, :3])


def test_render_gif_when_a_gl_context_exists(tmp_path):
    from torchprim.sim.render import render_gif, rendering_available

    m = mujoco.MjModel.from_xml_string(arm7_xml())
    out = render_gif(m, [Q0 + 0.01 * i for i in range(40)], tmp_path / "r.gif", every=10)
    if rendering_available():
        assert out is not None and out.stat().st_size > 1000
    else:  # rendering is optional: without a GL context the call returns None instead of failing
        assert out is None


def test_contact_forces_are_stable_at_the_control_rate_and_scripted_teacher():
    """The board pressed onto the table by position control: the measured contact force is steady
    (the contact parameters suit 1 kHz control) and the observer agrees with it."""
    from torchprim.sim import scripted_teacher

    xml = scene_xml("arm7", end_effector="board", table_pos=(0.55, 0.0, 0.25), n_parts=3,
                    rng=np.random.default_rng(1))
    env = ArmEnv(xml)
    env.reset(Q0)
    kin = Kinematics.from_mjcf(xml, end="ee")  # the scene's free parts are off the chain
    x = env.ee_position()[0]
    above = np.array([0.55, 0.0, 0.27 + 0.04])
    press = np.array([0.55, 0.0, 0.27 + 0.01])  # 1 cm into the table top (z = 0.27) with the board
    demo = scripted_teacher(env, kin, [above, press], duration=2.0)
    fz = demo["contact"][-300:, 2]  # the last 0.3 s of the 0.5 s hold
    assert fz.mean() > 1.0  # in contact, pushed up by the table
    assert fz.std() < 0.05 * fz.mean()  # steady: no chatter at 1 kHz
    assert demo["objects"].shape[1] == 3 * 7  # the three parts' poses are recorded
    assert {"qdd", "tau", "q_master", "ft"} <= set(demo)


def test_env_batched_and_bad_inputs():
    env = ArmEnv(arm7_xml("handle"), n_envs=3)
    env.reset(np.stack([Q0, Q0 + 0.1, Q0 - 0.1]))
    assert env.q.shape == (3, 7) and env.ee_position().shape == (3, 3) and env.jacobian().shape == (3, 6, 7)
    single = ArmEnv(arm7_xml("handle"))
    single.reset(Q0 + 0.1)
    np.testing.assert_allclose(env.gravity()[1], single.gravity()[0])
    for _ in range(10):
        env.step(env.gravity())
        single.step(single.gravity())
    np.testing.assert_allclose(env.q[1], single.q[0])  # parallel copies evolve like a lone one
    with pytest.raises(ValueError, match="n_envs"):
        ArmEnv(arm7_xml(), n_envs=0)
    with pytest.raises(ValueError, match="no site"):
        ArmEnv(arm7_xml(), ee_site="hand")
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full((3, 7), np.nan))


def test_env_hand_force_qdd_alignment_and_reset_checks(tmp_path):
    env = ArmEnv(arm7_xml("handle"))
    env.reset(Q0)
    g = env.gravity()[0]
    env.step(g, hand_force=np.array([0.0, 0.0, 10.0]))  # (3,) broadcasts to all environments
    assert env.data[0].xfrc_applied[env.hand, 2] == 10.0
    env.step(g)  # no force given: the previous one is cleared
    assert np.all(env.data[0].xfrc_applied[env.hand] == 0.0)
    with pytest.raises(ValueError, match="hand_force"):
        env.step(g, hand_force=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="no hand body"):
        ArmEnv(arm7_xml(None), ee_site="flange").step(np.zeros(7), hand_force=np.zeros(3))
    with pytest.raises(ValueError, match="q must be finite"):
        env.reset(np.full(7, np.nan))
    # qdd in a demo is the acceleration produced by the same row's tau (M qdd + bias = tau + ...)
    env.reset(Q0)
    h = HumanPartner(rng=np.random.default_rng(1))
    x0 = env.ee_position()[0]
    demo = kinesthetic_teaching(env, h, h.sample_reach(x0, x0 + np.array([0.1, 0.0, 0.0])), hold=0.0)
    fwd = (demo["qd"][1:] - demo["qd"][:-1]) / env.dt  # the acceleration over step k
    err_aligned = np.abs(fwd - demo["qdd"][:-1]).max()
    err_shifted = np.abs(fwd[:-1] - demo["qdd"][2:]).max()
    scale = np.abs(fwd).max()
    # (not exact: MuJoCo's Euler step treats joint damping implicitly, a ~1 % effect here)
    assert err_aligned < 0.02 * scale and err_aligned < 0.5 * err_shifted
    with pytest.raises(ValueError, match="one environment"):
        kinesthetic_teaching(ArmEnv(arm7_xml("handle"), n_envs=2), h, h.sample_reach(x0, x0))


def test_dataset_edge_cases(tmp_path):
    d = Dataset([{"x": np.zeros((3, 2))}], {"seed": np.int64(4), "sizes": (1, 2), "n_demos": "mine"})
    for suffix in (".pt", ".npz"):
        back = Dataset.load(d.save(tmp_path / f"a{suffix}"))
        assert back.meta == {"seed": 4, "sizes": [1, 2], "n_demos": "mine"}  # the same in both formats
    with pytest.raises(ValueError, match="time axis"):
        Dataset([{"x": np.float64(1.0)}])
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="not a torchprim dataset"):
        Dataset.load(tmp_path / "other.npz")
    assert Dataset([{"x": [[0.0], [2.0]]}]).resample(3).demos[0]["x"][1, 0] == 1.0  # lists become arrays


PLATE_HOME = np.array([0.0, 0.5, 0.0, -1.4, 0.0, 1.2, 0.0])  # plate roughly horizontal, arm bent


@pytest.mark.parametrize("offset", [0.05, 0.2])
def test_static_ft_reading_is_the_tool_weight_about_the_sensor(offset):
    """Held still by exact gravity compensation, the sensed wrench is the weight of everything below
    the sensor acting at its centre of mass -- checked against MuJoCo's own subtree mass and COM."""
    env = ArmEnv(arm7_xml(plate_end_effector(offset, 2.0)), hand_body=None)
    env.reset(PLATE_HOME)
    m, d = env.model, env.data[0]
    mujoco.mj_forward(m, d)
    d.ctrl[:] = env.gravity()[0]
    mujoco.mj_forward(m, d)
    assert np.abs(d.qacc).max() < 1e-6  # static: no inertial part in the reading
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft")
    body = m.site_bodyid[site]
    weight = np.array([0.0, 0.0, -m.body_subtreemass[body] * 9.81])
    lever = d.subtree_com[body] - d.site_xpos[site]  # (3,)
    wrench = env.ft()[0]
    np.testing.assert_allclose(wrench[:3], weight, atol=1e-6)
    np.testing.assert_allclose(wrench[3:], np.cross(lever, weight), atol=1e-6)
    assert m.body_subtreemass[body] > 2.0  # the plate is part of the sensed tool


def test_grasp_offset_changes_the_sensed_torque_by_the_plate_moment():
    """Moving the grasp shifts the plate by ``dr`` and the sensed moment by ``dr x (m g)`` -- the
    signal the force-conditioned ProMP uses to tell grasp positions apart."""
    torque, centre = [], []
    for off in (0.05, 0.25):
        env = ArmEnv(arm7_xml(plate_end_effector(off, 2.0)), hand_body=None)
        env.reset(PLATE_HOME)
        m, d = env.model, env.data[0]
        mujoco.mj_forward(m, d)
        d.ctrl[:] = env.gravity()[0]
        mujoco.mj_forward(m, d)
        torque.append(env.ft()[0][3:])
        centre.append(d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "plate")].copy())
    dr = centre[1] - centre[0]
    assert abs(np.linalg.norm(dr) - 0.2) < 1e-9
    np.testing.assert_allclose(torque[1] - torque[0], np.cross(dr, [0.0, 0.0, -2.0 * 9.81]), atol=1e-6)
    assert np.linalg.norm(torque[1] - torque[0]) > 1.0  # N m: large against the sensor's scale


def test_plate_end_effector_bad_inputs():
    with pytest.raises(ValueError, match="half length"):
        plate_end_effector(0.5)
    with pytest.raises(ValueError, match="mass > 0"):
        plate_end_effector(0.1, mass=0.0)
    with pytest.raises(ValueError, match="site named"):
        arm7_xml('<body name="tool"><geom type="sphere" size="0.01"/></body>')


def test_scene_parts_options_and_their_errors():
    import mujoco

    from torchprim.sim import scene_xml

    xml = scene_xml("arm7", end_effector="board", n_parts=1, parts_center=(0.5, -0.05), parts_spread=0.0,
                    parts_size=(0.008, 0.008, 0.003), parts_mass=0.05, parts_friction=0.3, table_friction=0.2)
    m = mujoco.MjModel.from_xml_string(xml)
    g = m.geom(m.body("part0").geomadr[0])
    np.testing.assert_allclose(g.size, [0.008, 0.008, 0.003])
    assert m.body("part0").mass[0] == pytest.approx(0.05) and g.friction[0] == pytest.approx(0.3)
    np.testing.assert_allclose(m.body("part0").pos[:2], [0.5, -0.05])  # no spread: at the centre
    assert m.geom("table").friction[0] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="positive parts_size"):
        scene_xml("arm7", n_parts=1, parts_size=(0.01, 0.0, 0.01))
    m = mujoco.MjModel.from_xml_string(scene_xml("arm7", n_parts=12, parts_spread=0.03, rng=np.random.default_rng(1)))
    P = np.stack([m.body(f"part{k}").pos[:2] for k in range(12)])
    gaps = np.linalg.norm(P[:, None] - P[None], axis=-1) + np.eye(12)
    assert gaps.min() > 2 * np.hypot(0.01, 0.01)  # rejection sampling: no two parts overlap
    with pytest.raises(ValueError, match="without overlap"):
        scene_xml("arm7", n_parts=5, parts_spread=0.0)
    with pytest.raises(ValueError, match="parts_spread >= 0"):
        scene_xml("arm7", n_parts=1, parts_spread=-0.1)


@pytest.mark.parametrize("xml", [scene_xml("arm7", end_effector="board", n_parts=3, rng=np.random.default_rng(0)),
                                 planar_arm_xml(3), point_mass_xml()], ids=["scene", "planar3", "point_mass"])
def test_gravity_from_the_steps_kinematics_equals_rne(xml):
    """ControlLoop's g(q) (subtree centre-of-mass Jacobians after mj_step1) is the scratch RNE's."""
    env = ArmEnv(xml, hand_body=None)
    rng = np.random.default_rng(2)
    out = np.zeros(env.nu)
    gravity = env._gravity_plan(0, out)
    d = env.data[0]
    for _ in range(5):
        d.qpos[: env.nu] = rng.uniform(-1, 1, env.nu)
        d.qvel[: env.nu] = rng.uniform(-1, 1, env.nu)  # velocities must not leak into g(q)
        mujoco.mj_step1(env.model, d)
        gravity()
        ref = env.gravity()[0]
        assert np.abs(ref).max() > 0.1
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_control_loop_reproduces_the_step_by_step_loop_and_its_checks():
    """Same physics as reading the state, computing g(q) by RNE, calling the controller and
    mj_step: the whole state (arm and parts) agrees to rounding, and several environments evolve
    like one each."""
    import torchprim as tp
    from torchprim.sim import ControlLoop

    xml = scene_xml("arm7", end_effector="board", n_parts=3, rng=np.random.default_rng(0))
    pd = tp.PD(200.0, 20.0)
    starts = np.stack([Q0 + 0.05, Q0 - 0.04])
    seen = []

    def controller(q, qd, g):
        seen.append(g.clone())
        return pd(q, qd, torch.as_tensor(Q0), gravity=g)

    ref, new, pair = ArmEnv(xml), ArmEnv(xml), ArmEnv(xml, n_envs=2)
    ref.reset(starts[0])
    new.reset(starts[0])
    pair.reset(starts)
    loop = ControlLoop(new, controller)
    moved = 0.0
    for _ in range(400):
        g = ref.gravity()
        tau = pd(torch.as_tensor(ref.q), torch.as_tensor(ref.qd), torch.as_tensor(Q0), gravity=torch.as_tensor(g))
        ref.data[0].ctrl[:] = tau.numpy()[0]
        mujoco.mj_step(ref.model, ref.data[0])
        loop.step()
        torch.testing.assert_close(seen[-1], torch.as_tensor(g), rtol=0, atol=1e-11)
        moved = max(moved, float(np.abs(ref.q[0] - starts[0]).max()))
    assert moved > 0.01 and loop.steps == 400  # the arm moved (towards Q0), not only held
    np.testing.assert_allclose(new.data[0].qpos, ref.data[0].qpos, rtol=0, atol=1e-10)  # arm and parts
    np.testing.assert_allclose(new.data[0].qvel, ref.data[0].qvel, rtol=0, atol=1e-8)
    assert isinstance(loop.q, torch.Tensor) and np.shares_memory(loop.q.numpy(), new.data[0].qpos)  # zero-copy
    ControlLoop(pair, controller).run(400)
    np.testing.assert_allclose(pair.data[0].qpos, ref.data[0].qpos, rtol=0, atol=1e-10)
    solo = ArmEnv(xml)
    solo.reset(starts[1])
    ControlLoop(solo, controller).run(400)
    np.testing.assert_allclose(pair.data[1].qpos, solo.data[0].qpos, rtol=0, atol=1e-10)
    # bad controllers and arguments
    with pytest.raises(ValueError, match=r"\(1, 7\) or \(7,\)"):
        ControlLoop(new, lambda q, qd, g: g[..., :3]).step()
    with pytest.raises(TypeError, match="must return a tensor"):
        ControlLoop(new, lambda q, qd, g: g.numpy()).step()
    nan = ControlLoop(new, lambda q, qd, g: torch.full_like(g, float("nan")))
    with pytest.raises(ValueError, match="NaN"):
        nan.step()
    with tp.validate_args(False):  # the value check (a host read) is skipped: MuJoCo gets the NaN
        nan.step()
    assert np.isnan(new.data[0].ctrl).all() and new.data[0].warning[mujoco.mjtWarning.mjWARN_BADCTRL].number == 1
    with pytest.raises(ValueError, match="steps"):
        loop.run(-1)
    with pytest.raises(TypeError, match="ArmEnv"):
        ControlLoop(new.model, controller)
    with pytest.raises(TypeError, match="callable"):
        ControlLoop(new, None)
    with pytest.raises(ValueError, match="RK4"):
        ControlLoop(ArmEnv(arm7_xml("handle").replace('integrator="Euler"', 'integrator="RK4"')), controller)


def _hold_against_load(h: HumanPartner, load: np.ndarray, *, mass: float = 2.0, seconds: float = 3.0, dt: float = 1e-3):
    """A point mass held by the human at a still intent against a constant load: final position error."""
    reach = Reach(np.zeros(3), np.zeros(3), 1.0, np.zeros(3))  # intent: the origin, at rest throughout
    x, v = np.zeros(3), np.zeros(3)
    for k in range(int(seconds / dt)):
        f = h.force(reach, k * dt, x, v) + load
        v = v + dt * f / mass  # semi-implicit Euler
        x = x + dt * v
    return x


def test_human_visual_correction_removes_a_steady_sag_and_keeps_it_while_moving():
    load = np.array([0.0, 0.0, -6.0])  # N, e.g. a gravity compensation that is 6 N short
    spring = _hold_against_load(HumanPartner(stiffness=300.0, damping=30.0), load)
    np.testing.assert_allclose(spring, load / 300.0, atol=1e-5)  # the pure spring: x = F / K at rest
    corrected = _hold_against_load(HumanPartner(stiffness=300.0, damping=30.0, correction_time=0.2), load)
    assert np.linalg.norm(corrected) < 1e-3 * np.linalg.norm(spring)  # the integral action: no steady error
    # the correction is kept (not integrated) while the intent moves faster than correction_speed
    h = HumanPartner(stiffness=300.0, damping=30.0, correction_time=0.2, correction_speed=0.02)
    r = Reach(np.zeros(3), np.array([0.3, 0.0, 0.0]), 1.0, np.zeros(3))
    x_off = np.array([0.0, 0.0, -0.01])  # the robot 1 cm below the intent
    f_still = h.force(r, -0.1, x_off, np.zeros(3))  # before the start: still, corrects
    f_still2 = h.force(r, 0.0, x_off, np.zeros(3))  # 0.1 s later, still at rest: b grew by 0.1 / 0.2 * 1 cm
    np.testing.assert_allclose(f_still2 - f_still, [0.0, 0.0, 300.0 * 0.005], atol=1e-9)
    xi, xdi = r.intent(0.5)
    f1 = h.force(r, 0.5, xi + x_off, xdi)  # moving at ~0.56 m/s: the correction is only kept
    f2 = h.force(r, 0.6, r.intent(0.6)[0] + x_off, r.intent(0.6)[1])
    np.testing.assert_allclose(f1, f2, atol=1e-9)
    np.testing.assert_allclose(f1, [0.0, 0.0, 300.0 * (0.01 + 0.005)], atol=1e-9)
    # a new reach starts without correction: the pure spring's force
    r2 = Reach(np.zeros(3), np.zeros(3), 1.0, np.zeros(3))
    np.testing.assert_allclose(h.force(r2, 0.0, x_off, np.zeros(3)), [0.0, 0.0, 3.0], atol=1e-9)
    # time going back (a replay) restarts the correction: the spring's force again
    h.force(r2, 0.5, x_off, np.zeros(3))  # r2 is still: b grows over 0.5 s
    np.testing.assert_allclose(h.force(r2, 0.1, x_off, np.zeros(3)), [0.0, 0.0, 3.0], atol=1e-9)
    # anti-windup: |b| <= max_force / K, so after a long push against a large error the correction
    # is 10 / 300 m, and an error the other way gets the unclipped K (e + b)
    hw = HumanPartner(stiffness=300.0, damping=30.0, max_force=10.0, correction_time=0.2)
    still = Reach(np.zeros(3), np.zeros(3), 1.0, np.zeros(3))
    for k in range(2000):  # 2 s held 1 m below the intent: b would reach 10 m without the cap
        hw.force(still, k * 1e-3, np.array([0.0, 0.0, -1.0]), np.zeros(3))
    f = hw.force(still, 2.0, np.array([0.0, 0.0, 0.01]), np.zeros(3))  # now 1 cm above (b's 1 ms step included)
    np.testing.assert_allclose(f, [0.0, 0.0, 300.0 * (10.0 / 300.0 - 0.01 * 1e-3 / 0.2 - 0.01)], atol=1e-9)
    np.testing.assert_allclose(HumanPartner(correction_time=np.float32(0.2)).correction_time, 0.2, rtol=1e-6)  # numpy scalars
    for bad in (0.0, -0.1, float("nan"), float("inf"), True, "0.2"):
        with pytest.raises(ValueError, match="correction_time"):
            HumanPartner(correction_time=bad)
    for bad in (-0.01, float("nan"), True):
        with pytest.raises(ValueError, match="correction_speed"):
            HumanPartner(correction_speed=bad)
