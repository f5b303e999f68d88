"""Paper 002: hybrid force/motion DMP skills, table cleaning, in MuJoCo.

Scene: the 7-DoF arm with a flat board (the ``"board"`` tool, 20 x 4 cm) above a table whose edge
is at ``y = TABLE_EDGE``, a cluster of thin parts on it.  Task: MOVE to beside the parts, then CLEAN:
press on the table and sweep the parts off the edge (paper 002 Figs. 6-7).

* **Demonstration (master/slave, Fig. 5).**  A scripted teacher moves the master: a minimum-jerk
  Cartesian path with jittered waypoints that presses ``press_depth`` *below* the table top while
  sweeping.  The slave arm tracks the master's end-effector pose with a 6-D Cartesian impedance
  controller plus gravity compensation (the rig's :class:`~torchprim.sim.CartesianTracking`, its
  orientation held by a :class:`~torchprim.sim.Lock`; Cartesian teleoperation, where the paper maps
  joint velocities between two identical arms) and does the task in contact.  Recorded: the slave's end-effector
  positions and the contact force estimated by the **momentum observer** (no force sensor in the
  method), smoothed offline by the **Kalman** smoother.  MuJoCo's own contact force is the ground
  truth for the observer's error (Fig. 8).  MOVE ends at the slowest sample in the second half of
  the approach before the observer reports contact (the slave settling at the teacher's pause beside
  the parts, ~0.3 s); CLEAN (press, sweep, lift) follows.
* **Model.**  A 3-D motion DMP for MOVE, one for CLEAN and a 1-D force DMP for CLEAN's normal force,
  the latter two on one canonical system and ``tau`` (:class:`torchprim.CoupledDMP`; paper gains:
  motion ``alpha, beta = 120, 20``, 90 bases; force ``150, 25``, 100 bases).
* **Reproduction** over randomised trials (part positions and friction, table-top height within
  ``+-table_jitter``: the table is never exactly where it was during the demonstration; seeds):
  (a) position control of the DMP path only; (b) hybrid force/motion control
  (:class:`torchprim.HybridForceMotion`: a PI force loop on the observer's estimate, double
  integrated into a z offset of the impedance reference) with the force DMP as set-point.  The
  observer updates after every physics step (the rig's ``after_step``).
* **Generalisation.**  Parts moved by ``shift_y`` along y (further from the edge): the MOVE goal and
  CLEAN start move with them (the CLEAN goal stays past the same edge), and hybrid control runs with
  (i) the demonstrated force profile and (ii) the force DMP with its amplitude scaled by the ratio of
  the new to the demonstrated sweep length (``CoupledDMP.rollout(force_scale=...)``), the same rule
  the motion DMP applies to its spatial amplitude.

* **Sensing** (``sensing``).  ``"realistic"`` (default): the rig reads quantised joint encoders
  with a filtered velocity estimate, the controller and the observer use the robot's own model with
  mass / inertia / centre-of-mass errors, and the plant's joints have Coulomb friction the model
  lacks (:func:`torchprim.sim.sensor_suite`, the same robot -- the same errors -- in every run of a
  seed).  The observer runs on that model, fed with the encoders' ``q``, velocity estimate and the
  commanded torque; before each run the robot holds its start pose for ``tare_time`` (longer while
  its sensed joint speed is above ``tare_speed``) and zeroes the observer on its estimate at rest
  (the model's gravity error there).  The recorded end-effector
  path is the forward kinematics of the sensed ``q``; its velocities and accelerations come from
  Savitzky-Golay filtering (:func:`torchprim.data.derivatives`); the contact onset is found on the
  Kalman-smoothed estimate.  No F/T sensor is used by the method; MuJoCo's contact force only scores.
  ``"ideal"``: the simulator's truth (the exact observer on the simulator's model, data and
  velocities, no friction, no taring; the same start-pose hold, its zero left at 0): the ablation.
  The demonstrations also run the exact observer alongside the realistic one
  (``observer_simulator_truth`` in the metrics).
* **More conditions.**  The table exactly at the demonstrated height (the position-only failure
  needs the height jitter), and a compliant board: the table top on a vertical spring-damper
  (``board_stiffness``, ``board_damping``, ``board_mass``) that the skill, learned on the rigid
  table, has never seen -- position only, hybrid, and the generalisation with the original and the
  adapted force.  MuJoCo's flex deformables were not used (see ``docs/results.md``).

Honest notes (also in ``docs/results.md``): MuJoCo's per-step contact force chatters while the board
slides with friction (a ~0.1 mm micro-bounce at ~75 Hz that averages to the right force; it vanishes
with frictionless contacts), so "true force" is MuJoCo's contact force averaged over a
``sensor_window`` (a force sensor's bandwidth); the raw per-step RMSE is reported as well.
"""

from __future__ import annotations

import dataclasses
from typing import Tuple

import numpy as np
import torch
from tqdm import tqdm

import torchprim as tp
import torchprim.plot as tpp
from torchprim.outputs import RunResult, atomic_write_text
from torchprim.plot import save_figure
import torchprim.data as tpd
from torchprim.sim import ArmEnv, CartesianTracking, Lock, Rig, scene_xml, sensor_suite, write_model
from torchprim.sim.human import minimum_jerk

from .._common import pyplot

TABLE_POS = (0.5, 0.1, 0.35)  # centre; half sizes TABLE_SIZE: spans y in [-0.25, 0.45], top at 0.37
TABLE_SIZE = (0.3, 0.35, 0.02)
TOP = TABLE_POS[2] + TABLE_SIZE[2]
TABLE_EDGE = TABLE_POS[1] - TABLE_SIZE[1]  # the edge the parts are swept over (y = -0.25)
BOARD_HALF_DEPTH = 0.02  # the board tool is 0.20 (x) by 0.04 (y) by 0.02 m
# board face down, long side along x; of the two such orientations this one keeps the wrist (a7) far
# from its limits along the whole sweep (the other rests a7 on its limit near the edge)
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
Q_SEED = (0.0, 0.6, 0.0, -1.3, 0.0, 0.9, 0.0)
SENSING = ("realistic", "ideal")  # the allowed values of Config.sensing
# the start-pose hold is repeated up to this many times (x tare_time) until the arm is at rest: 20
# (6 s) since one seed's arm needed 7 holds (its sensed speed, quantisation noise included, hovered
# at 1-2x tare_speed); a run that settles sooner is unchanged by the limit
TARE_MAX_HOLDS = 20


@dataclasses.dataclass(frozen=True)
class Config:
    seed: int = 0  # seeds the scenes, the teacher's jitter and the randomised trials
    n_demos: int = 3  # demonstrations for the observer's accuracy; the DMPs learn from the first (as the paper)
    n_trials: int = 20  # randomised reproductions per condition
    n_parts: int = 6  # thin parts on the table to sweep off
    parts_center: Tuple[float, float] = (0.5, -0.05)  # m: (x, y) centre of the part cluster on the table
    parts_spread: float = 0.02  # m, standard deviation of the part positions (non-overlapping)
    parts_half_size: Tuple[float, float, float] = (0.008, 0.008, 0.003)  # thin parts: 6 mm tall
    parts_friction: Tuple[float, float] = (0.3, 0.7)  # uniform range per trial
    table_jitter: float = 0.008  # table-top height uniform in +-table_jitter per trial (m)
    home: Tuple[float, float, float] = (0.45, 0.15, 0.55)  # m: the board's start position (face down)
    press_depth: float = 0.01  # how far below the top the teacher's master presses (m)
    teacher_noise: float = 0.004  # waypoint jitter of the teacher (m)
    move_duration: float = 2.0  # s: the teacher's MOVE (home -> beside the parts, before the pause)
    clean_duration: float = 2.5  # s: the teacher's CLEAN (press, sweep, lift)
    settle: float = 0.4  # hold after the movement for falling parts (s)
    shift_y: float = 0.08  # generalisation: parts moved along +y (m)
    stiffness: float = 2000.0  # Cartesian impedance of the inner position controller (N/m)
    damping: float = 120.0  # N s/m: its damping
    rot_stiffness: float = 60.0  # Nm/rad: the orientation lock (board face down)
    rot_damping: float = 6.0  # Nm s/rad: the orientation lock's damping
    observer_gain: float = 100.0  # K_e (1/s): first-order lag 1 / K_e
    kalman_q: float = 0.5  # process variance per step (N^2)
    kalman_r: float = 25.0  # measurement variance (N^2)
    contact_threshold: float = 2.0  # N: "in contact" of the true normal force and of the force DMP (scoring)
    onset_threshold: float = 5.0  # N: contact onset of the Kalman-smoothed observer force (segmentation); above its off-contact noise under realistic sensing (quantised encoders)
    motion_gains: Tuple[float, float] = (120.0, 20.0)  # (alpha, beta) of the motion DMPs (paper 002)
    motion_basis: int = 90  # basis functions of each motion DMP
    force_gains: Tuple[float, float] = (150.0, 25.0)  # (alpha, beta) of the force DMP (paper 002)
    force_basis: int = 100  # basis functions of the force DMP
    alpha_s: float = 4.0  # the canonical system's decay rate
    force_bandwidth: float = 12.0  # rad/s, triple pole of the force loop (HybridForceMotion.tuned)
    max_offset: float = 0.03  # m, bound on the force loop's offset
    sensor_window: float = 0.02  # s, averaging window of the "true" contact force
    sensing: str = "realistic"  # "realistic": quantised encoders, model mismatch, joint friction, observer taring (no F/T sensor); "ideal": simulator truth (ablation)
    tare_time: float = 0.3  # s, the robot holds its start pose this long before each run (both sensings); realistic sensing zeroes the observer on its mean over the last third (the ideal observer's zero stays 0)
    tare_speed: float = 0.01  # rad/s, "at rest" for taring: the largest sensed joint speed, averaged over the hold's last third, must be below this (else the hold is extended)
    derivative_window: float = 0.05  # s, Savitzky-Golay window of the recorded positions' velocities / accelerations (DMP fit, segmentation)
    board_stiffness: float = 4000.0  # N/m, compliant-board conditions: the table top on a vertical slide joint with this spring
    board_damping: float = 60.0  # N s/m, its damper (damping ratio ~0.34 with board_mass)
    board_mass: float = 2.0  # kg, the compliant table top's mass

    def __post_init__(self):
        if self.n_demos < 1 or self.n_trials < 1 or self.n_parts < 1:
            raise ValueError(f"need n_demos, n_trials, n_parts >= 1; given {self.n_demos}, {self.n_trials}, {self.n_parts}")
        if not (0 < self.press_depth < 0.05):
            raise ValueError(f"press_depth must be in (0, 0.05) m; given {self.press_depth}")
        if self.table_jitter < 0 or self.teacher_noise < 0 or self.shift_y < 0:
            raise ValueError("table_jitter, teacher_noise and shift_y must be >= 0")
        lo, hi = self.parts_friction
        if not (0 < lo <= hi):
            raise ValueError(f"parts_friction must be a range 0 < lo <= hi; given {self.parts_friction}")
        if min(self.move_duration, self.clean_duration) < 0.5 or self.settle < 0:
            raise ValueError("move_duration and clean_duration must be >= 0.5 s, settle >= 0")
        if self.sensing not in SENSING:
            raise ValueError(f"sensing must be one of {SENSING}; given {self.sensing!r}")
        for name in ("stiffness", "damping", "rot_stiffness", "rot_damping", "observer_gain", "kalman_q",
                     "kalman_r", "force_bandwidth", "max_offset", "sensor_window", "contact_threshold", "onset_threshold",
                     "derivative_window", "tare_time", "tare_speed", "board_stiffness", "board_damping", "board_mass"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0; given {getattr(self, name)}")


QUICK = {"n_demos": 1, "n_trials": 1, "n_parts": 3, "move_duration": 0.8, "clean_duration": 1.2, "settle": 0.2,
         "motion_basis": 30, "force_basis": 30}


# ---------------------------------------------------------------------------------------------- simulation


def _scene(cfg: Config, rng: np.random.Generator, *, dz: float = 0.0, shift: float = 0.0, friction=None,
           compliant: bool = False) -> str:
    """The scene's MJCF; ``compliant``: the table top is a board of ``board_mass`` on a vertical slide
    joint with a spring-damper (``board_stiffness``, ``board_damping``), at rest at the same height
    (its spring carries the board and the parts), instead of a rigid geom of the world."""
    center = (cfg.parts_center[0], cfg.parts_center[1] + shift)
    pos = (TABLE_POS[0], TABLE_POS[1], TABLE_POS[2] + dz)
    # MuJoCo uses the larger friction of two geoms: a slippery table top (0.2) lets the parts' own
    # friction (0.3-0.7) set the part-table contact; the board-table contact is the board's 0.6
    xml = scene_xml("arm7", end_effector="board", table_pos=pos, table_size=TABLE_SIZE, n_parts=cfg.n_parts,
                    parts_center=center, parts_spread=cfg.parts_spread, parts_size=cfg.parts_half_size,
                    parts_friction=cfg.parts_friction[0] if friction is None else friction, table_friction=0.2, rng=rng)
    if compliant:
        xml = _compliant_table(xml, cfg, pos)
    return xml


def _compliant_table(xml: str, cfg: Config, pos) -> str:
    """``xml`` with its table geom moved into a body on a vertical spring-damper slide joint.  The
    spring's reference is set so that the board with the parts on it rests at ``pos`` (the arm's
    joints stay the first ``nu`` DoFs: the arm is the first body of the world)."""
    import re

    m = re.search(r'<geom name="table" [^>]*/>', xml)
    if m is None:
        raise ValueError("the scene has no table geom to make compliant")
    geom = m.group(0)
    geom = re.sub(r' pos="[^"]*"', ' pos="0 0 0"', geom).replace("/>", f' mass="{cfg.board_mass}"/>')
    load = (cfg.board_mass + cfg.n_parts * 0.02) * 9.81  # board + parts (scene_xml's parts_mass 0.02 kg)
    body = (f'<body name="table_board" pos="{pos[0]} {pos[1]} {pos[2]}">'
            f'<joint name="table_z" type="slide" axis="0 0 1" stiffness="{cfg.board_stiffness}" '
            f'springref="{load / cfg.board_stiffness:.8f}" damping="{cfg.board_damping}"/>{geom}</body>')
    return xml.replace(m.group(0), body)


class _Observer:
    """``after_step`` of the rig: the momentum observer's update after every physics step (its
    contact-force estimate ``f_obs``, no force sensor in the method), a watch on the joint limits,
    and the record of the step (the end effector the robot senses, the observed and MuJoCo's true
    contact force).

    ``sensing="realistic"``: the observer runs on the controller's model (``suite.model``: mass,
    inertia and centre-of-mass errors) fed with the encoders' ``q``, their filtered velocity estimate
    and the commanded torque (clipped to the actuators' limits); the plant has joint friction the
    model lacks.  After step ``k`` the encoders hold the sample taken before it (state ``k``), so the
    update is to state ``k`` with the torque of step ``k - 1``: one step older than the simulator's
    truth.  ``"ideal"``: the exact observer on the simulator's model, data and velocities (as before
    sensors existed).  ``truth_too``: also run the simulation-data observer alongside (the plant's
    model, data and velocities; diagnostics only: the error of the sensed observer on the same
    trajectory; the plant's joint friction, a MuJoCo constraint force, counts as external there too)."""

    def __init__(self, cfg: Config, env: ArmEnv, model, *, sensed: bool, truth_too: bool = False) -> None:
        self.env, self.d, self.sensed = env, env.data[0], sensed
        if sensed:
            self.obs = tp.MujocoMomentumObserver(model, None, cfg.observer_gain)
            self._limits = model.actuator_ctrlrange.copy()  # the robot knows its torque limits
            self.tau = None  # the command of the step just taken
            self._started = False
        else:
            self.obs = tp.MujocoMomentumObserver(env.model, self.d, cfg.observer_gain)
            self.obs.reset()
        self.truth = None
        if truth_too and sensed:
            self.truth = tp.MujocoMomentumObserver(env.model, self.d, cfg.observer_gain)
            self.truth.reset()
        self.f_obs = np.zeros(3)
        # steps with a joint-limit constraint active: their torque is "external" to the observer
        self.limit_steps = 0
        self._LIMIT = int(env.mj.mjtConstraint.mjCNSTR_LIMIT_JOINT)
        self.x, self.f, self.f_true, self.f_truth_obs = [], [], [], []
        j = env.mj.mj_name2id(env.model, env.mj.mjtObj.mjOBJ_JOINT, "table_z")  # a compliant board (scoring only)
        self._board = int(env.model.jnt_qposadr[j]) if j >= 0 else -1
        self.board_sink_max = 0.0
        self.bias = np.zeros(3)  # the zero of the force estimate (set by taring)
        self._tare = None  # while taring: the estimates of the averaging window

    def start_tare(self) -> None:
        self._tare, self._speed = [], []

    def hold_speed(self, samples: int) -> float:
        """The mean over the last ``samples`` steps of the hold of the largest joint speed the robot
        senses (``max |rig.qd|``, rad/s): is the arm at rest, so that the estimate there can be its
        zero?  (A mean: one encoder count's blip in the velocity estimate is no motion.)"""
        return float(np.mean(self._speed[-samples:]))

    def finish_tare(self, samples: int) -> None:
        """Zero the estimate on the mean of its last ``samples`` values (the robot at rest, no
        contact; realistic sensing only: the exact observer's zero stays 0) and forget the record
        of the hold."""
        if self.sensed:
            self.bias = np.mean(self._tare[-samples:], axis=0)
        self._tare, self._speed = None, None
        self.x, self.f, self.f_true, self.f_truth_obs = [], [], [], []
        self.f_obs = np.zeros(3)

    def command(self, tau):
        """Wraps the controller's output: remember the torque commanded for this step."""
        if self.sensed:
            v = np.asarray(tau.detach().numpy() if torch.is_tensor(tau) else tau, float).reshape(-1)
            self.tau = np.clip(v, self._limits[:, 0], self._limits[:, 1])
        return tau

    def __call__(self, t: float, rig: Rig) -> None:
        d = self.d
        self.limit_steps += int(np.any(d.efc_type[: d.nefc] == self._LIMIT))  # a joint on its limit (a check)
        if self._tare is not None:
            self._speed.append(float(np.abs(rig.qd[0]).max()))  # the sensed velocity (estimate) of the hold
        if self.sensed:
            q, qd = rig.q[0], rig.qd[0]  # the encoders' sample of state k (taken before step k)
            if not self._started:
                self.obs.reset(q, qd)
                self._started = True
                r = np.zeros(rig.env.nu)
            else:
                r = self.obs.update(q, qd, self._tau_prev)
            self._tau_prev = self.tau  # applied over step k: the next update's torque
            f = self.obs.force("ee", r, wrench=True)[:3]  # force on the robot, world frame (N)
            if self._tare is not None:
                self._tare.append(f)
            self.f_obs = f - self.bias
            if self.truth is not None:
                self.f_truth_obs.append(self.truth.force("ee", self.truth.update(), wrench=True)[:3])
        else:
            self.f_obs = self.obs.force("ee", self.obs.update(), wrench=True)[:3]
        self.x.append(rig.ee_pose()[0][0].copy())  # the end effector the robot senses (its model at its q)
        self.f.append(self.f_obs)
        self.f_true.append(self.env.contact_force()[0])  # MuJoCo's contact force: scoring only
        if self._board >= 0:
            self.board_sink_max = max(self.board_sink_max, -float(d.qpos[self._board]))


def _robot_rng(cfg: Config) -> np.random.Generator:
    """The generator of the robot's model errors: the same robot (the same errors) in every run of a seed."""
    return np.random.default_rng([cfg.seed, 25])


def _track(cfg: Config, xml: str, q0: np.ndarray, reference, steps: int, reference_of=None, truth_too: bool = False):
    """Run the scene under the Cartesian impedance (position) controller with the board's
    orientation locked face down: :class:`~torchprim.sim.CartesianTracking` of ``reference``
    (``t -> (x_r, v_r)``; ``reference_of(observer)`` builds one that reads the observer) for
    ``steps`` physics steps, the observer after each, with the sensors of ``cfg.sensing``
    (:func:`torchprim.sim.sensor_suite`: encoders and the model errors; the method uses no F/T).
    Returns the environment and the observer."""
    env = ArmEnv(xml, hand_body=None)
    suite = sensor_suite(env, _robot_rng(cfg), ideal=cfg.sensing == "ideal")  # realistic: friction added to env.model
    env.reset(q0)
    observer = _Observer(cfg, env, suite.model, sensed=not suite.ideal, truth_too=truth_too)
    gains = torch.tensor([cfg.stiffness, cfg.damping], dtype=torch.float64)  # float64: no float32 rounding
    ctrl = CartesianTracking(tp.CartesianImpedance(*gains), reference if reference_of is None else reference_of(observer),
                             lock=Lock(R_DOWN, env.ee_position()[0], rot_stiffness=cfg.rot_stiffness,
                                       rot_damping=cfg.rot_damping))
    # ideal: no model of the controller's own (the simulator's truth); the observer keeps suite.model
    rig = Rig(env, sensors=suite.sensors, model=None if suite.ideal else suite.model)
    # hold the start pose for tare_time, in both sensings (the rows differ by the sensing alone), until
    # the arm is at rest (the sensed joint speed, averaged over the last third, below tare_speed; held longer,
    # up to TARE_MAX_HOLDS times, otherwise); realistic sensing then zeroes the observer on its mean
    # estimate over that last third (the gravity of the model's mass / centre-of-mass errors and the
    # friction), ideal leaves the exact observer's zero at 0.  The record starts after the hold
    x_start = np.asarray(ctrl.reference(0.0)[0], float)
    hold = CartesianTracking(tp.CartesianImpedance(*gains), lambda t: (x_start, np.zeros(3)), lock=ctrl.lock)
    observer.start_tare()
    n_hold = max(3, int(round(cfg.tare_time / env.dt)))
    n_window = max(1, n_hold // 3)
    rig.run(lambda t, r: observer.command(hold(t, r)), steps=n_hold, after_step=observer)
    for _ in range(TARE_MAX_HOLDS - 1):
        if observer.hold_speed(n_window) < cfg.tare_speed:
            break
        rig.run(lambda t, r: observer.command(hold(t, r)), steps=n_hold, after_step=observer)
    speed = observer.hold_speed(n_window)
    if speed >= cfg.tare_speed:
        raise RuntimeError(f"the arm did not settle at its start pose within {TARE_MAX_HOLDS} x tare_time = "
                           f"{TARE_MAX_HOLDS * n_hold * env.dt:g} s: sensed joint speed {speed:.3g} rad/s, "
                           f"expected < tare_speed = {cfg.tare_speed:g} rad/s")
    observer.finish_tare(n_window)
    rig.run(lambda t, r: observer.command(ctrl(t, r)), steps=steps, after_step=observer)
    return env, observer


def _parts_removed(env: ArmEnv, top: float) -> np.ndarray:
    """Per part: off the table (fallen below the top, or beyond its edge)."""
    P = env.object_poses()[0][:, :3]  # (n_parts, 3)
    return (P[:, 2] < top - 0.02) | (P[:, 1] < TABLE_EDGE)


def _segment(a, b, T, dt):
    s, _, _ = minimum_jerk(np.arange(int(round(T / dt))) * dt, T)
    return a + s[:, None] * (np.asarray(b) - np.asarray(a))


def _teacher_path(cfg: Config, rng, x0: np.ndarray, dt: float, depth: float) -> np.ndarray:
    """The master's Cartesian path: above-beside the parts, down, press and sweep off the edge, lift."""
    n = lambda: cfg.teacher_noise * rng.standard_normal(3) * np.array([1.0, 1.0, 0.25])  # less jitter in height
    y_start = cfg.parts_center[1] + 0.11  # beside the cluster, on the far side from the edge
    p1 = np.array([cfg.parts_center[0], y_start, TOP + 0.04]) + n()
    p2 = np.array([p1[0], p1[1], TOP - depth])
    p3 = np.array([cfg.parts_center[0], TABLE_EDGE, TOP - depth]) + n() * np.array([1, 0, 1])
    p4 = p3 + np.array([0.0, -0.03, depth + 0.05])
    tm, tc = cfg.move_duration, cfg.clean_duration
    pause = np.repeat(p1[None], int(round(0.3 / dt)), 0)  # MOVE done: the teacher pauses beside the parts
    return np.concatenate([_segment(x0, p1, 0.75 * tm, dt), pause, _segment(p1, p2, 0.25 * tm + 0.2 * tc, dt),
                           _segment(p2, p3, 0.65 * tc, dt), _segment(p3, p4, 0.15 * tc, dt),
                           np.repeat(p4[None], int(round(cfg.settle / dt)), 0)])


def _window_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples along axis 0 (edges: shorter windows)."""
    if n <= 1:
        return x
    c = np.cumsum(np.pad(x, ((1, 0),) + ((0, 0),) * (x.ndim - 1)), axis=0)
    idx = np.arange(len(x))
    lo, hi = np.clip(idx - n // 2, 0, len(x)), np.clip(idx + (n - n // 2), 0, len(x))
    return (c[hi] - c[lo]) / (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))


def _first_order(x: np.ndarray, a: float) -> np.ndarray:
    """``y_k = y_{k-1} + a (x_k - y_{k-1})``, ``y_{-1} = 0``, along axis 0 (a one-pole IIR filter)."""
    from scipy.signal import lfilter

    return lfilter([a], [1.0, a - 1.0], x, axis=0)


def _lag(ref: np.ndarray, sig: np.ndarray, dt: float, max_lag: int = 100) -> float:
    """Delay (s) of ``sig`` behind ``ref`` maximising their cross-correlation."""
    best, arg = -np.inf, 0
    for k in range(max_lag + 1):
        a, b = ref[: len(ref) - k], sig[k:]
        c = float(np.dot(a - a.mean(), b - b.mean()))
        if c > best:
            best, arg = c, k
    return arg * dt


def _home_configuration(kin, cfg: Config) -> np.ndarray:
    res = kin.ik(torch.tensor(cfg.home, dtype=torch.float64), torch.tensor(Q_SEED, dtype=torch.float64),
                 rotation=torch.tensor(R_DOWN), tol=1e-9, max_iter=500)
    if not bool(res.converged):
        raise ValueError(f"home {cfg.home} is not reachable with the board face down (IK error {float(res.error):.2e})")
    return res.q.numpy()


def _demonstrate(cfg: Config, rng, q0, dt) -> dict:
    xml = _scene(cfg, rng)
    depth = cfg.press_depth * (1.0 + 0.2 * rng.uniform(-1, 1))  # the teacher presses a bit differently each time
    x0 = _forward(xml, q0)
    path = _teacher_path(cfg, rng, x0, dt, depth)
    vel = np.gradient(path, dt, axis=0)
    env, obs = _track(cfg, xml, q0, lambda t: (path[int(round(t / dt))], vel[int(round(t / dt))]), len(path),
                      truth_too=True)
    return dict(x=np.array(obs.x), f_obs=np.array(obs.f), f_true=np.array(obs.f_true), master=path,
                f_obs_truth=np.array(obs.f_truth_obs) if obs.f_truth_obs else None,
                removed=_parts_removed(env, TOP), depth=depth, split=0, limit_steps=obs.limit_steps)


def _forward(xml: str, q0) -> np.ndarray:
    """The end-effector position ``(3,)`` at ``q0`` in the scene."""
    env = ArmEnv(xml, hand_body=None)
    env.reset(q0)
    return env.ee_position()[0]


def _observer_accuracy(cfg: Config, demo: dict, dt: float) -> dict:
    """Observer (raw and Kalman-smoothed) vs MuJoCo's contact force, normal (z) component, in contact."""
    fz_obs = demo["f_obs"][:, 2]
    fz_true_raw = demo["f_true"][:, 2]
    fz_true = _window_mean(fz_true_raw, int(round(cfg.sensor_window / dt)))
    smooth, _ = tp.kalman_smooth(torch.as_tensor(fz_obs)[:, None], cfg.kalman_q, cfg.kalman_r, x0=0.0)
    fz_kf = smooth[:, 0].numpy()
    # the exact discrete observer is the first-order filter r_k = r_{k-1} + K_e dt (tau_ext,k - r_{k-1})
    fz_lag = _first_order(fz_true_raw, cfg.observer_gain * dt)
    contact = fz_true > cfg.contact_threshold
    # off contact: no true contact force within 5 observer time constants either side (the observer's
    # lag after a contact, the smoother's anticipation before one, excluded)
    back = int(round(5.0 / (cfg.observer_gain * dt)))
    touched = np.convolve((np.linalg.norm(demo["f_true"], axis=-1) > 0).astype(float), np.ones(2 * back + 1), mode="same")
    free = touched == 0
    rmse = lambda a, b, m=contact: float(np.sqrt(np.mean((a[m] - b[m]) ** 2))) if m.any() else float("nan")
    out = dict(fz_obs=fz_obs, fz_true=fz_true, fz_kf=fz_kf, rmse_obs=rmse(fz_obs, fz_true), rmse_kf=rmse(fz_kf, fz_true),
               rmse_obs_raw=rmse(fz_obs, fz_true_raw), rmse_obs_vs_lagged=rmse(fz_obs, fz_lag), lag_obs=_lag(fz_true, fz_obs, dt), lag_kf=_lag(fz_true, fz_kf, dt),
               mean_true=float(fz_true[contact].mean()) if contact.any() else 0.0,
               mean_obs=float(fz_obs[contact].mean()) if contact.any() else 0.0,
               # off contact: the estimate is the model errors and the friction (0 for the exact observer)
               rmse_free=rmse(fz_obs, np.zeros_like(fz_obs), free),
               rmse_free_kf=rmse(fz_kf, np.zeros_like(fz_kf), free),
               max_free=float(np.abs(fz_obs[free]).max()) if free.any() else float("nan"),
               max_free_kf=float(np.abs(fz_kf[free]).max()) if free.any() else float("nan"))
    if demo.get("f_obs_truth") is not None:  # the exact observer on the same demonstration (diagnostics)
        fz_t = demo["f_obs_truth"][:, 2]
        out.update(rmse_truth_obs=rmse(fz_t, fz_true), rmse_obs_vs_truth_obs=rmse(fz_obs, fz_t))
    return out


# ---------------------------------------------------------------------------------------------- model


def _fit_model(cfg: Config, demo: dict, fz_kf: np.ndarray, dt: float):
    """MOVE DMP up to the pause before the observer's contact onset, coupled CLEAN motion + force DMPs after it."""
    above = np.flatnonzero(fz_kf > cfg.onset_threshold)  # offline: the smoothed estimate (the raw one is noisy)
    if above.size == 0:
        raise ValueError(f"the demonstration never touched the table (smoothed observer force below {cfg.onset_threshold} N)")
    onset = int(above[0])
    # MOVE ends where the board is slowest in the second half of the approach (the teacher's pause
    # beside the parts), so CLEAN starts near rest and its force profile rises from 0 inside it
    if onset < 4:
        raise ValueError(f"the demonstration touches the table at once (t = {onset * dt:.3f} s): no MOVE phase")
    # the recorded (sensed, quantised) positions: velocities and accelerations by Savitzky-Golay on
    # the time stamps (torchprim.data.derivatives), not by differencing
    times = torch.arange(len(demo["x"]), dtype=torch.float64) * dt
    X, V, A = tpd.derivatives(torch.as_tensor(demo["x"]), times, order=2, window=cfg.derivative_window)
    speed = np.linalg.norm(V.numpy(), axis=-1)
    lo = onset // 2
    split = lo + int(np.argmin(speed[lo:onset]))
    f64 = dict(dtype=torch.float64, alpha_s=cfg.alpha_s)
    move = tp.DMP(3, cfg.motion_basis, alpha=cfg.motion_gains[0], beta=cfg.motion_gains[1], **f64)
    move.fit(X[: split + 1], dt=dt, velocities=V[: split + 1], accelerations=A[: split + 1])
    clean = tp.CoupledDMP(tp.DMP(3, cfg.motion_basis, alpha=cfg.motion_gains[0], beta=cfg.motion_gains[1], **f64),
                          tp.DMP(1, cfg.force_basis, alpha=cfg.force_gains[0], beta=cfg.force_gains[1], **f64))
    clean.fit(X[split:], torch.as_tensor(np.clip(fz_kf[split:], 0.0, None))[:, None], dt=dt)
    # CoupledDMP.fit differences its positions; refit its motion (same samples, same tau) on the
    # Savitzky-Golay derivatives
    clean.motion.fit(X[split:], dt=dt, velocities=V[split:], accelerations=A[split:])
    return move, clean, split


class _HybridReference:
    """The reference ``t -> (x_r, v_r)`` of a reproduction: the DMP path, during CLEAN modified
    by the hybrid force/motion outer loop (:class:`torchprim.HybridForceMotion` on the observer's
    force, when ``hybrid``), held at its end (with the force loop's last offset) while the parts
    settle."""

    def __init__(self, cfg: Config, dt: float, ref, vref, f_des, n_move: int, hybrid: bool, observer) -> None:
        self.dt, self.ref, self.vref, self.f_des, self.n_move, self.observer = dt, ref, vref, f_des, n_move, observer
        S = tp.selection_matrix(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))  # force control along z only
        self.ctrl = tp.HybridForceMotion.tuned(S, cfg.stiffness, cfg.force_bandwidth, dt, max_offset=cfg.max_offset) \
            if hybrid else None
        self.offset = np.zeros(3)  # the force loop's last offset, kept while the parts settle

    def __call__(self, t: float):
        k, n = int(round(t / self.dt)), len(self.ref)
        x_r, v_r = self.ref[min(k, n - 1)], self.vref[k] if k < n else np.zeros(3)
        if self.ctrl is not None and self.n_move <= k < n:
            # forces the robot exerts on the table point down (-z); the observer gives the force on the robot
            x_mod = self.ctrl.step(torch.as_tensor(x_r), torch.tensor([0.0, 0.0, -self.f_des[k - self.n_move]]),
                                   torch.as_tensor(-self.observer.f_obs)).numpy()
            self.offset, x_r = x_mod - x_r, x_mod
        elif k >= n:
            x_r = x_r + self.offset
        return x_r, v_r


def _reproduce(cfg: Config, q0, dt, move, clean, rng, *, hybrid: bool, shift: float = 0.0, force_scale: float = 1.0,
               table_dz=None, compliant: bool = False):
    """One randomised trial (``table_dz`` fixes the table-top offset instead of drawing it;
    ``compliant``: the table top on a spring-damper); metrics and traces."""
    dz = rng.uniform(-cfg.table_jitter, cfg.table_jitter)  # drawn always: the same trials for every condition
    dz = dz if table_dz is None else float(table_dz)
    friction = rng.uniform(*cfg.parts_friction)
    xml = _scene(cfg, rng, dz=dz, shift=shift, friction=friction, compliant=compliant)
    d_shift = torch.tensor([0.0, shift, 0.0], dtype=torch.float64)
    mv_start, mv_goal = torch.as_tensor(_forward(xml, q0)), move.goal + d_shift
    # new start / goal: the forcing terms are stretched to the new amplitudes (Pastor form, see spatial_scale)
    (xm, vm, _) = move.rollout(mv_start, mv_goal, dt=dt, scale=tp.spatial_scale(move, mv_start, mv_goal))
    cl_start, cl_goal = clean.motion.x0 + d_shift, clean.motion.goal
    (xc, vc, _), (fc, _, _) = clean.rollout(dt=dt, x0=cl_start, goal=cl_goal, start=xm[-1], force_scale=force_scale,
                                            motion_scale=tp.spatial_scale(clean.motion, cl_start, cl_goal))
    f_des = fc[:, 0].clamp_min(0.0).numpy()  # a contact force only pushes
    ref = np.concatenate([xm.numpy(), xc.numpy()])
    vref = np.concatenate([vm.numpy(), vc.numpy()])
    n_move, hold = len(xm), int(round(cfg.settle / dt))
    env, obs = _track(cfg, xml, q0, None, len(ref) + hold,
                      reference_of=lambda o: _HybridReference(cfg, dt, ref, vref, f_des, n_move, hybrid, o))
    F_true = _window_mean(np.array(obs.f_true)[:, 2], int(round(cfg.sensor_window / dt)))
    F_des = np.concatenate([np.zeros(n_move), f_des, np.zeros(hold)])
    clean_win = slice(n_move, len(ref))
    ft, fdw = F_true[clean_win], F_des[clean_win]
    active = fdw > cfg.contact_threshold  # where the skill asks for contact
    removed = _parts_removed(env, TOP + dz)
    return dict(removed_fraction=float(removed.mean()), all_removed=bool(removed.all()), limit_steps=obs.limit_steps,
                board_sink_max_mm=1e3 * obs.board_sink_max if compliant else 0.0,
                mean_force=float(ft[active].mean()) if active.any() else 0.0,
                force_rmse=float(np.sqrt(np.mean((ft[active] - fdw[active]) ** 2))) if active.any() else float("nan"),
                table_dz_mm=1e3 * dz, friction=friction, x=np.array(obs.x), f_true=F_true, f_des=F_des, n_move=n_move)


# ---------------------------------------------------------------------------------------------- run


def _conditions(cfg: Config, sweep_demo: float) -> list:
    """The reproduction conditions: ``(name, keyword arguments of _reproduce)``."""
    adapted = (sweep_demo + cfg.shift_y) / sweep_demo
    return [("position only", dict(hybrid=False)), ("hybrid force/motion", dict(hybrid=True)),
            ("new location: position only", dict(hybrid=False, shift=cfg.shift_y)),
            ("new location: hybrid, original force", dict(hybrid=True, shift=cfg.shift_y)),
            ("new location: hybrid, adapted force", dict(hybrid=True, shift=cfg.shift_y, force_scale=adapted)),
            # the table exactly at the demonstrated height (the trials' draws of the height unused)
            ("demonstrated height: position only", dict(hybrid=False, table_dz=0.0)),
            ("demonstrated height: hybrid force/motion", dict(hybrid=True, table_dz=0.0)),
            # the table top on a spring-damper (the skill was learned on the rigid table)
            ("compliant board: position only", dict(hybrid=False, compliant=True)),
            ("compliant board: hybrid force/motion", dict(hybrid=True, compliant=True)),
            ("compliant board, new location: hybrid, original force", dict(hybrid=True, shift=cfg.shift_y, compliant=True)),
            ("compliant board, new location: hybrid, adapted force", dict(hybrid=True, shift=cfg.shift_y, compliant=True,
                                                                          force_scale=adapted))]


def simulate(cfg: Config, out_dir) -> dict:
    """The scene (written to ``out_dir``: the kinematics are read from it), demonstrations, the
    observer's accuracy, the DMPs and every randomised trial of every condition."""
    rng = np.random.default_rng(cfg.seed)
    write_model(_scene(cfg, np.random.default_rng(0)), out_dir / "cleaning_scene.xml")
    q0 = _home_configuration(tp.Kinematics.from_mjcf(out_dir / "cleaning_scene.xml", end="ee"), cfg)
    dt = 0.001
    demos = [_demonstrate(cfg, rng, q0, dt) for _ in tqdm(range(cfg.n_demos), desc="demonstrations", leave=False)]
    acc = [_observer_accuracy(cfg, d, dt) for d in demos]
    move, clean, split = _fit_model(cfg, demos[0], acc[0]["fz_kf"], dt)
    demos[0]["split"] = split
    sweep_demo = float(clean.motion.x0[1] - clean.motion.goal[1])
    conditions = _conditions(cfg, sweep_demo)
    trials = {}
    bar = tqdm(total=len(conditions) * cfg.n_trials, desc="reproductions", leave=False)
    for name, kw in conditions:
        trial_rng = np.random.default_rng([cfg.seed, 1])  # the same randomised trials for every condition
        trials[name] = []
        for _ in range(cfg.n_trials):
            trials[name].append(_reproduce(cfg, q0, dt, move, clean, trial_rng, **kw))
            bar.update()
    bar.close()
    return dict(dt=dt, demos=demos, acc=acc, split=split, sweep_demo=sweep_demo, conditions=conditions, trials=trials)


def evaluate(cfg: Config, sim: dict) -> Tuple[dict, list, list]:
    """The metrics, the results table and the per-trial CSV lines."""
    acc, demos, split, dt = sim["acc"], sim["demos"], sim["split"], sim["dt"]
    demo_force = acc[0]["mean_true"]
    results, rows, n_limit = {}, [], 0
    per_trial = ["condition,trial,table_dz_mm,parts_friction,parts_removed,mean_force_n,force_rmse_n,board_sink_max_mm"]
    for name, kw in sim["conditions"]:
        trials = sim["trials"][name]
        n_limit += sum(t["limit_steps"] for t in trials)
        per_trial += [f"{name},{i},{t['table_dz_mm']:.2f},{t['friction']:.3f},{t['removed_fraction']:.3f},"
                      f"{t['mean_force']:.2f},{t['force_rmse']:.2f},{t['board_sink_max_mm']:.2f}" for i, t in enumerate(trials)]
        rf = np.array([t["removed_fraction"] for t in trials])
        res = dict(parts_removed=float(rf.mean()), all_removed_rate=float(np.mean([t["all_removed"] for t in trials])),
                   mean_force=float(np.mean([t["mean_force"] for t in trials])),
                   force_rmse=float(np.nanmean([t["force_rmse"] for t in trials])),
                   force_scale=float(kw.get("force_scale", 1.0)))
        if kw.get("compliant"):
            res["board_sink_max_mm"] = float(np.mean([t["board_sink_max_mm"] for t in trials]))
        results[name] = res
        rows.append({"condition": name, "parts removed": f"{100 * res['parts_removed']:.1f} %",
                     "trials all removed": f"{100 * res['all_removed_rate']:.0f} %",
                     "mean contact force (N)": round(res["mean_force"], 2),
                     "demonstrated (N)": round(demo_force, 2), "force tracking RMSE (N)": round(res["force_rmse"], 2)})
    mean = lambda key: float(np.mean([a[key] for a in acc]))
    metrics = {
        "observer": {
            "rmse_n": mean("rmse_obs"),
            "rmse_kalman_n": mean("rmse_kf"),
            "rmse_vs_raw_per_step_n": mean("rmse_obs_raw"),
            "rmse_vs_first_order_lagged_truth_n": mean("rmse_obs_vs_lagged"),
            "lag_s": mean("lag_obs"),
            "lag_kalman_s": mean("lag_kf"),
            "mean_contact_force_n": mean("mean_true"),
            "mean_observed_force_n": mean("mean_obs"),
            "rmse_off_contact_n": mean("rmse_free"),
            "max_off_contact_n": mean("max_free"),
            "rmse_off_contact_kalman_n": mean("rmse_free_kf"),
            "max_off_contact_kalman_n": mean("max_free_kf"),
            "n_demos": cfg.n_demos,
        },
        "demonstration": {"move_end_s": split * dt, "mean_force_n": demo_force, "sweep_length_m": sim["sweep_demo"],
                          "parts_removed": float(demos[0]["removed"].mean())},
        "joint_limit_steps": {"demonstrations": int(sum(d["limit_steps"] for d in demos)),
                              "reproductions": int(n_limit)},
        "conditions": results,
        "n_trials": cfg.n_trials,
        "table_jitter_m": cfg.table_jitter,
        "sensing": cfg.sensing,
        "board_stiffness_n_per_m": cfg.board_stiffness,
    }
    if all("rmse_truth_obs" in a for a in acc):  # realistic: the exact observer on the same demonstrations
        metrics["observer_simulator_truth"] = {"rmse_n": mean("rmse_truth_obs"),
                                               "realistic_vs_exact_rmse_n": mean("rmse_obs_vs_truth_obs")}
    return metrics, rows, per_trial


def report(cfg: Config, out_dir, sim: dict, results: dict, per_trial: list) -> list:
    """The per-trial CSV and the figures (the scene was written by :func:`simulate`)."""
    atomic_write_text(out_dir / "trials.csv", "\n".join(per_trial) + "\n")
    examples = {name: trials[0] for name, trials in sim["trials"].items()}
    return [out_dir / "cleaning_scene.xml", out_dir / "trials.csv"] + _plots(cfg, out_dir, sim["acc"][0], sim["demos"][0],
                                                                            examples, results, sim["dt"])


def run(cfg: Config, out_dir, quick: bool = False) -> RunResult:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny per-step tensors: more threads only cost (7x slower with 2 on a loaded machine)
    try:
        sim = simulate(cfg, out_dir)
    finally:
        torch.set_num_threads(threads)
    metrics, rows, per_trial = evaluate(cfg, sim)
    return RunResult(metrics, rows, columns=list(rows[0]), files=report(cfg, out_dir, sim, metrics["conditions"], per_trial))


def _plots(cfg, out_dir, acc, demo, examples, results, dt):
    plt = pyplot()
    files = []
    t = np.arange(len(acc["fz_obs"])) * dt
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, acc["fz_true"], "k", lw=1.2, label=f"MuJoCo contact force ({1e3 * cfg.sensor_window:.0f} ms mean)")
    ax.plot(t, acc["fz_obs"], "C0", lw=0.8, alpha=0.8, label="momentum observer")
    ax.plot(t, acc["fz_kf"], "C3", lw=1.2, label="observer + Kalman smoother")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("normal force (N)")
    ax.set_title(f"demonstration: observer RMSE {acc['rmse_obs']:.2f} N, lag {1e3 * acc['lag_obs']:.0f} ms (paper 002 Fig. 8)")
    ax.legend(fontsize=8)
    files.append(save_figure(fig, out_dir / "observer_vs_true.png", dpi=110))

    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    split = examples["hybrid force/motion"]["n_move"]  # CLEAN's first sample (same in every trial)
    demo_f = np.clip(acc["fz_kf"], 0.0, None)
    t_demo = (np.arange(len(demo_f)) - demo["split"]) * dt
    axes[0].plot(t_demo, demo_f, "k", lw=1.2, label="demonstrated (observer + Kalman)")
    for name, c in (("hybrid force/motion", "C0"), ("new location: hybrid, adapted force", "C2")):
        e = examples[name]
        tt = (np.arange(len(e["f_des"])) - e["n_move"]) * dt
        scale = results[name]["force_scale"]
        axes[0].plot(tt, e["f_des"], c + "--", lw=1.2, label=f"force DMP x {scale:.2f}" + (" (adapted)" if scale != 1 else ""))
    axes[0].set_xlim(-0.2, None)
    axes[0].set_xlabel("t from CLEAN start (s)")
    axes[0].set_ylabel("normal force (N)")
    axes[0].set_title("contact force before / after generalisation (Fig. 13)")
    axes[0].legend(fontsize=7)
    for name, c in (("position only", "C3"), ("hybrid force/motion", "C0")):
        e = examples[name]
        tt = (np.arange(len(e["f_true"])) - e["n_move"]) * dt
        axes[1].plot(tt, e["f_true"], c, lw=0.8, alpha=0.8, label=f"{name}: measured (table {e['table_dz_mm']:+.1f} mm)")
    e = examples["hybrid force/motion"]
    axes[1].plot((np.arange(len(e["f_des"])) - split) * dt, e["f_des"], "k--", lw=1.0, label="force DMP set-point")
    axes[1].set_xlim(-0.2, None)
    axes[1].set_xlabel("t from CLEAN start (s)")
    axes[1].set_title("reproduction, first trial (Fig. 9)")
    axes[1].legend(fontsize=7)
    axes = axes[1:]
    names = list(results)
    axes[1].barh(names, [100 * results[n]["parts_removed"] for n in names], color="C0", label="parts removed")
    axes[1].barh(names, [100 * results[n]["all_removed_rate"] for n in names], color="C1", height=0.4, label="trials with all removed")
    axes[1].set_xlabel("%")
    axes[1].set_xlim(0, 100)
    axes[1].legend(fontsize=8)
    axes[1].set_title(f"{cfg.n_trials} randomised trials per condition")
    files.append(save_figure(fig, out_dir / "cleaning_results.png", dpi=110))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    side = dict(ax=ax, dims=(1, 2), equal=False, legend=False)
    tpp.paths(demo["master"], label="master (teacher)", color="k", ls="--", lw=1, **side)
    tpp.paths(demo["x"], label="slave (demonstration)", color="k", lw=1.5, **side)
    for name, c in (("position only", "C3"), ("new location: hybrid, adapted force", "C2")):
        tpp.paths(examples[name]["x"], label=name, color=c, lw=1, **side)
    ax.axhline(TOP, color="0.6", lw=0.8)
    ax.axvline(TABLE_EDGE, color="0.6", lw=0.8, ls=":")
    ax.invert_xaxis()
    ax.set_title("MOVE and CLEAN paths (side view)")
    ax.legend(fontsize=7)
    files.append(save_figure(fig, out_dir / "cleaning_paths.png", dpi=110))
    return files
