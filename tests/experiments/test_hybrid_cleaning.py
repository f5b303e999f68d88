"""Paper 002's table-cleaning runner: observer accuracy, the coupled DMPs and the control comparison,
under the simulator's truth (``sensing="ideal"``, where the observer is exact) and under realistic
sensing (quantised encoders, the robot's own model with mass / inertia / COM errors, unmodelled
joint friction)."""

import mujoco
import numpy as np
import pytest

from torchprim_experiments.p002_hybrid import hybrid_cleaning as hc
import torchprim as tp
from torchprim.sim import ArmEnv


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="press_depth"):
        hc.Config(press_depth=0.2)
    with pytest.raises(ValueError, match="parts_friction"):
        hc.Config(parts_friction=(0.5, 0.2))
    with pytest.raises(ValueError, match="observer_gain must be > 0"):
        hc.Config(observer_gain=0.0)
    with pytest.raises(ValueError, match=r"sensing must be one of \('realistic', 'ideal'\)"):
        hc.Config(sensing="perfect")
    for name in ("board_stiffness", "board_damping", "board_mass", "tare_time", "tare_speed", "derivative_window", "onset_threshold"):
        with pytest.raises(ValueError, match=f"{name} must be > 0"):
            hc.Config(**{name: 0.0})


def test_both_sensings_hold_the_start_pose_and_only_realistic_tares(monkeypatch):
    """Every run starts after the same start-pose hold (the rows differ by the sensing alone), with
    the arm at rest; realistic sensing zeroes the observer there, the exact observer's zero stays 0."""
    cfg = hc.Config(**{**hc.QUICK, "n_parts": 3})
    xml = hc._scene(cfg, np.random.default_rng(0))
    q0 = hc._home_configuration(tp.Kinematics.from_mjcf(xml, end="ee"), cfg)
    x0 = hc._forward(xml, q0)
    speeds = []
    real = hc._Observer.finish_tare
    monkeypatch.setattr(hc._Observer, "finish_tare",
                        lambda self, n: (speeds.append((len(self._speed), self.hold_speed(n))), real(self, n))[1])
    for sensing in ("ideal", "realistic"):
        _, obs = hc._track(hc.dataclasses.replace(cfg, sensing=sensing), xml, q0, lambda t: (x0, np.zeros(3)), 20)
        assert len(obs.x) == 20  # the record starts after the hold
        n_steps, speed = speeds[-1]
        assert n_steps >= int(round(cfg.tare_time / 0.001)) and speed < cfg.tare_speed  # held, at rest
        if sensing == "ideal":
            assert not obs.bias.any()
        else:
            assert np.abs(obs.bias).max() > 0.01  # the model's gravity error at rest, zeroed


def test_an_arm_that_does_not_settle_stops_the_run_with_the_speed_it_had(monkeypatch):
    """The hold is repeated up to TARE_MAX_HOLDS times; an arm still moving then is an error that
    names the sensed speed and the threshold, not a silently mis-tared observer."""
    cfg = hc.Config(**{**hc.QUICK, "n_parts": 3, "sensing": "realistic", "tare_speed": 1e-12})  # unreachable
    xml = hc._scene(cfg, np.random.default_rng(0))
    q0 = hc._home_configuration(tp.Kinematics.from_mjcf(xml, end="ee"), cfg)
    monkeypatch.setattr(hc, "TARE_MAX_HOLDS", 2)
    with pytest.raises(RuntimeError, match=r"did not settle at its start pose within 2 x tare_time = .* expected < tare_speed = 1e-12"):
        hc._track(cfg, xml, q0, lambda t: (hc._forward(xml, q0), np.zeros(3)), 5)


def _learn(sensing):
    cfg = hc.Config(**{**hc.QUICK, "n_parts": 4, "teacher_noise": 0.0, "sensing": sensing})
    kin = tp.Kinematics.from_mjcf(hc._scene(cfg, np.random.default_rng(0)), end="ee")
    q0 = hc._home_configuration(kin, cfg)
    demo = hc._demonstrate(cfg, np.random.default_rng(0), q0, 0.001)
    acc = hc._observer_accuracy(cfg, demo, 0.001)
    move, clean, split = hc._fit_model(cfg, demo, acc["fz_kf"], 0.001)
    return cfg, q0, demo, acc, move, clean, split


@pytest.fixture(scope="module")
def learned():
    return _learn("ideal")


@pytest.fixture(scope="module")
def learned_realistic():
    return _learn("realistic")


def test_the_observer_tracks_mujocos_contact_force_with_its_first_order_lag(learned):
    """Paper 002 Fig. 8 (simulator truth): the momentum observer (no sensor) against MuJoCo's contact
    force; its lag is the first-order ``1 / K_e`` = 10 ms (a wrong Jacobian mapping, sign or gain breaks this)."""
    cfg, _, demo, acc, *_ = learned
    assert bool(demo["removed"].all())  # the teacher's demonstration cleans the table
    assert acc["mean_true"] > 15.0  # it pressed: 2000 N/m x ~1 cm
    # the exact discrete observer is MuJoCo's contact force through the first-order filter K_e dt
    assert demo["limit_steps"] == 0  # no joint-limit torque (it would be "external" to the observer)
    assert acc["rmse_obs_vs_lagged"] < 0.01 * acc["mean_true"]
    assert acc["rmse_obs_vs_lagged"] < 0.1 * acc["rmse_obs_raw"]  # the raw per-step force chatters
    assert acc["rmse_kf"] < acc["rmse_obs"] < 0.5 * acc["mean_true"]  # smoothing helps
    assert 0.0 <= acc["lag_obs"] <= 3.0 / cfg.observer_gain
    assert acc["rmse_free"] < 0.01  # off contact the exact observer reads (nearly) zero: < 0.04 % of the press


def test_the_observer_with_model_mismatch_and_encoders(learned_realistic):
    """Realistic sensing: the observer on the robot's erroneous model, fed with quantised encoders,
    is no longer exact -- off contact it reads the friction, the model errors and the velocity noise,
    and in contact it departs from the exact observer run alongside -- but it still measures the
    pressing force on average, and the Kalman smoother still helps."""
    cfg, _, demo, acc, *_ = learned_realistic
    assert bool(demo["removed"].all()) and demo["limit_steps"] == 0
    assert acc["rmse_free"] > 0.3  # not exact any more (the exact observer: < 1e-6, test above)
    assert acc["rmse_obs_vs_truth_obs"] > 0.1  # departs from the exact observer on the same demonstration
    assert abs(acc["mean_obs"] - acc["mean_true"]) < 0.2 * acc["mean_true"]
    assert acc["rmse_kf"] < acc["rmse_obs"] < 0.75 * acc["mean_true"]
    assert acc["rmse_free_kf"] < acc["rmse_free"]
    assert acc["max_free_kf"] < cfg.onset_threshold  # the smoothed estimate segments without false onsets


@pytest.mark.parametrize("fixture", ["learned", "learned_realistic"])
def test_coupled_dmps_reproduce_the_demonstration(fixture, request):
    cfg, _, demo, acc, move, clean, split = request.getfixturevalue(fixture)
    assert split * 0.001 > 0.75 * cfg.move_duration  # MOVE ends at the teacher's pause beside the parts ...
    assert np.linalg.norm(demo["x"][split] - demo["master"][split]) < 0.01  # ... where the slave has caught up
    (x, _, _), (f, _, _) = clean.rollout(dt=0.001)
    assert x.shape[0] == f.shape[0] == len(demo["x"]) - split  # one canonical system, one tau
    np.testing.assert_allclose(x.numpy(), demo["x"][split:], atol=5e-3)
    target = np.clip(acc["fz_kf"][split:], 0, None)
    assert np.sqrt(np.mean((f[:, 0].numpy() - target) ** 2)) < 0.1 * target.max()
    xm, _, _ = move.rollout(dt=0.001)
    np.testing.assert_allclose(xm.numpy(), demo["x"][: split + 1], atol=2e-3)


@pytest.mark.parametrize("fixture", ["learned", "learned_realistic"])
def test_position_only_leaks_parts_on_a_lower_table_and_hybrid_control_cleans_it(fixture, request):
    """Paper 002 Fig. 9 on a table 5 mm lower than during the demonstration: the position-only
    reproduction leaves parts (the board hovers), the hybrid controller presses with the
    demonstrated force and sweeps them all off."""
    cfg, q0, _, acc, move, clean, _ = request.getfixturevalue(fixture)
    pos = hc._reproduce(cfg, q0, 0.001, move, clean, np.random.default_rng(3), hybrid=False, table_dz=-0.005)
    hyb = hc._reproduce(cfg, q0, 0.001, move, clean, np.random.default_rng(3), hybrid=True, table_dz=-0.005)
    assert pos["limit_steps"] == hyb["limit_steps"] == 0
    assert pos["removed_fraction"] <= 0.5 and pos["mean_force"] < 2.0
    assert hyb["all_removed"]
    assert abs(hyb["mean_force"] - acc["mean_true"]) < 0.25 * acc["mean_true"]
    assert pos["table_dz_mm"] == pytest.approx(-5.0)


def test_the_compliant_board_rests_at_the_table_height_and_yields_under_the_hybrid_press(learned):
    cfg, q0, _, acc, move, clean, _ = learned
    xml = hc._scene(cfg, np.random.default_rng(0), compliant=True)
    env = ArmEnv(xml, hand_body=None)
    j = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, "table_z")
    assert j >= 0 and int(env.model.jnt_qposadr[j]) == env.nu  # the arm's joints stay first
    env.reset(q0)
    for _ in range(300):  # the arm held by exact gravity compensation; the board and parts settle
        env.step(env.gravity()[0])
    assert abs(env.data[0].qpos[env.nu]) < 5e-4  # the spring carries the board and the parts at the table height
    hyb = hc._reproduce(cfg, q0, 0.001, move, clean, np.random.default_rng(3), hybrid=True, table_dz=0.0, compliant=True)
    assert hyb["all_removed"]
    # the board sinks by about force / stiffness under the press
    assert 0.5 * acc["mean_true"] / cfg.board_stiffness < 1e-3 * hyb["board_sink_max_mm"] < 3 * acc["mean_true"] / cfg.board_stiffness


def test_conditions_include_the_demonstrated_height_and_the_compliant_board():
    cfg = hc.Config()
    conds = dict(hc._conditions(cfg, 0.4))
    assert conds["demonstrated height: position only"] == dict(hybrid=False, table_dz=0.0)
    assert conds["demonstrated height: hybrid force/motion"] == dict(hybrid=True, table_dz=0.0)
    assert conds["compliant board: position only"]["compliant"]
    adapted = conds["compliant board, new location: hybrid, adapted force"]
    assert adapted["force_scale"] == pytest.approx((0.4 + cfg.shift_y) / 0.4)
    assert len(conds) == 11


def test_window_mean_and_lag_helpers():
    x = np.arange(10.0)
    np.testing.assert_allclose(hc._window_mean(x, 3)[1:-1], x[1:-1])
    assert hc._window_mean(x, 1) is x
    t = np.linspace(0, 1, 500)
    ref = np.sin(2 * np.pi * 3 * t)
    assert hc._lag(ref, np.concatenate([np.zeros(7), ref[:-7]]), 0.001) == pytest.approx(0.007)


def test_the_sensed_observer_on_the_plants_model_and_exact_joint_state_is_exact():
    """``MujocoMomentumObserver(model, None, gain)`` (the sensed mode this runner uses): fed with the
    exact joint positions, their backward difference (MuJoCo's Euler velocity) and the applied torque,
    on the plant's own model, it finds a wrench applied to the tool as the simulation-data observer
    does; without the state it refuses to update."""
    from torchprim.sim import MujocoDynamics, arm7_xml

    m = mujoco.MjModel.from_xml_string(arm7_xml("board"))
    d = mujoco.MjData(m)
    d.qpos[:7] = hc.Q_SEED
    mujoco.mj_forward(m, d)
    obs = tp.MujocoMomentumObserver(m, None, 100.0)
    with pytest.raises(ValueError, match="reset"):
        obs.update(d.qpos[:7], np.zeros(7), np.zeros(7))
    dyn = MujocoDynamics(m, d)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "ee")
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ee")
    q_hold = d.qpos[:7].copy()
    q_prev = q_hold.copy()
    obs.reset(q_prev, np.zeros(7))
    F, M = np.array([3.0, -2.0, 15.0]), np.array([0.5, 1.0, -0.2])
    for k in range(1500):
        tau = 300 * (q_hold - d.qpos[:7]) - 20 * d.qvel[:7] + dyn.gravity()[:7]
        d.ctrl[:] = tau
        d.xfrc_applied[body] = np.concatenate([F, M]) if k >= 300 else 0.0
        mujoco.mj_step(m, d)
        q = d.qpos[:7].copy()
        r = obs.update(q, (q - q_prev) / m.opt.timestep, tau)
        q_prev = q
        if k == 299:
            assert np.abs(r).max() < 1e-8  # before the wrench: zero
    with pytest.raises(ValueError, match="update"):
        obs.update(q, None, tau)
    w = obs.force("ee", wrench=True)
    M_site = M + np.cross(d.xipos[body] - d.site_xpos[site], F)
    np.testing.assert_allclose(w[:3], F, atol=1e-3 * np.linalg.norm(F))
    np.testing.assert_allclose(w[3:], M_site, atol=1e-3 * np.linalg.norm(F))
