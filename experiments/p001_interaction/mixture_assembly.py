"""Paper 001, experiment 2: box assembly with three unlabeled interaction patterns.

Three hidden patterns (plate hand-over, screw hand-over, holding the box), 15 + 20 + 13 = 48
unlabeled demonstrations of the human wrist (Cartesian, 3) and the robot's 7 joints, 30 bases.
The patterns differ in *shape*, not by a shift: the human wrist goes from a common start to a
common goal region (per-demo spread ``goal_spread``) along a pattern-specific via-path (an arc to
the left, to the right, or over the top, its height varying per demo), and the robot reacts to
where the hand ends up in a pattern-specific way (``robot_coupling="per_pattern"``): it meets the
hand (plate), follows it sideways at a fixed height (screw: the screws are presented on a tray), or
holds the box at a fixed place whatever the hand does (holding) -- each along its own approach
path (from below, from the side, from above; Cartesian paths through a via point, IK on the
MuJoCo arm model).  ``robot_coupling="shared"`` is the control case: the robot meets the hand
plus the same pattern offset in every pattern (one linear relation for all).  The robot's joint
references are tracked on the arm and the demonstrations are what its encoders recorded; the
human's wrist is recorded by a motion-capture-like sensor (:mod:`.task`).

A :class:`MixtureInteractionProMP` is fitted with ``K`` chosen by leave-one-out likelihood (paper
001) and ``reg_covar`` given or chosen by held-out likelihood (:func:`torchprim.choose_by_heldout`);
clustering is scored against the hidden labels by the adjusted Rand index.  On new interactions
the first half of the human path is observed; the most probable component (paper 001 eq. 10) is
conditioned and its robot mean compared with a single-Gaussian Interaction ProMP.  The predicted
robot mean is then executed on the MuJoCo arm (PD + gravity compensation, reading the sensed
state): tracking error and success (robot end effector within ``success_radius`` of the
pattern's meeting point at the end).
"""

from __future__ import annotations

import dataclasses
from typing import Tuple, Union

import numpy as np
import torch

import torchprim as tp
import torchprim.plot as tpp
from torchprim.outputs import RunResult
from torchprim.plot import save_figure
from torchprim.sim import arm7_xml, minimum_jerk

from .._common import pyplot
from .task import (RobotRig, check_noise_choice, check_positive, check_selection, check_sensing, mocap, select_mixture,
                   sensing_rng)

HOME = np.array([0.0, 0.3, 0.0, -1.6, 0.0, 1.0, 0.0])
PATTERNS = ("plate hand-over", "screw hand-over", "holding the box")
HUMAN_START = np.array([1.3, 0.0, 1.0])
GOAL = np.array([0.6, 0.0, 0.75])  # m, centre of the common goal region of the human wrist
# per pattern: the arc of the human's via-path (its amplitude varies per demo), the robot's approach
# (via point relative to its meeting point) and the robot's meeting point as a function of the goal g:
# M_k g + c_k ("per_pattern"), or g + (M_k GOAL + c_k - GOAL) ("shared": one coupling, the same offsets)
_ARCS = np.array([[0.0, 0.25, 0.0], [0.0, -0.25, 0.0], [0.0, 0.0, 0.25]])
_APPROACH = np.array([[-0.1, 0.0, -0.2], [-0.1, 0.25, 0.0], [-0.1, 0.0, 0.2]])
_COUPLING = np.array([np.eye(3), np.diag([1.0, 1.0, 0.0]), np.zeros((3, 3))])  # M_k
_OFFSET = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.70], [0.55, 0.0, 0.90]])  # c_k (m)
_WRIST_ROLL = np.array([0.0, 0.8, -0.8])  # rad, final a7 per pattern (how the gripper is turned)
COUPLINGS = ("per_pattern", "shared")


def adjusted_rand_index(a, b) -> float:
    """Adjusted Rand index of two labelings (Hubert & Arabie): 1 identical, ~0 chance, can be < 0."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(f"need two 1-D labelings of equal length >= 2; given {a.shape} and {b.shape}")
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1)  # contingency table (n_a, n_b)
    def pairs(x):
        return x * (x - 1) / 2.0

    index, sa, sb = pairs(table).sum(), pairs(table.sum(1)).sum(), pairs(table.sum(0)).sum()
    expected = sa * sb / pairs(float(a.size))
    top = 0.5 * (sa + sb)
    return 1.0 if top == expected else float((index - expected) / (top - expected))


@dataclasses.dataclass(frozen=True)
class Config:
    seed: int = 0  # seed of the interactions, the shuffling, the EM restarts and the observation noise
    demos_per_pattern: Tuple[int, ...] = (15, 20, 13)  # unlabeled demonstrations of each hidden pattern
    test_per_pattern: int = 5  # new interactions per pattern
    n_basis: int = 30  # basis functions per DoF of the interaction ProMPs
    n_steps: int = 100  # samples per trajectory
    duration: float = 2.0  # s, length of an interaction (and of the executed robot motion)
    goal_spread: float = 0.05  # m, per-demo std of the wrist goal (per axis)
    arc_spread: float = 0.25  # relative half-range of the per-demo arc amplitude (uniform), in [0, 1)
    robot_coupling: str = "per_pattern"  # "per_pattern": each pattern's robot reacts to the hand's goal its own way; "shared": one coupling, pattern offsets only (control)
    observed_fraction: float = 0.5  # part of the human path observed before predicting
    obs_noise: float = 0.005  # m, std of the motion-capture noise of the human positions (an assumption, see task.py)
    max_components: int = 5  # largest K tried by the selection (leave-one-out, or the joint k-fold one)
    kp: float = 300.0  # K_p of the demonstrating and executing PD + gravity compensation (N m/rad)
    kd: float = 30.0  # K_d of the demonstrating and executing PD (N m s/rad)
    success_radius: float = 0.05  # m, a hand-over succeeds with the end effector this close to the meeting point
    sensing: str = "realistic"  # "realistic": joint encoders (0.01 deg, filtered velocity), motion-capture noise on the demos' human paths, model mismatch; "ideal": simulator truth (ablation)
    reg_covar: Union[float, str] = "heldout"  # mixture regulariser (relative): "heldout" = chosen by held-out likelihood; a number = fixed (the old hand-picked 0.05)
    reg_candidates: Tuple[float, ...] = (0.001, 0.003, 0.01, 0.03, 0.05, 0.1, 0.3)  # reg_covar values the held-out choice tries
    reg_folds: int = 5  # folds of the held-out choice of reg_covar
    select_reg_covar: float = 0.05  # reg_covar at which K is selected when reg_covar is "heldout" (the library default)
    selection: str = "sequential"  # "sequential": K at select_reg_covar, then reg_covar; "joint": (K, reg_covar) pairs by reg_folds-fold held-out likelihood (needs reg_covar "heldout")

    def __post_init__(self):
        check_sensing(self.sensing)
        check_noise_choice(self.reg_covar, "reg_covar")
        check_selection(self.selection, self.reg_covar)
        for name in ("select_reg_covar", "kp", "kd", "duration"):
            check_positive(getattr(self, name), name)
        if isinstance(self.arc_spread, bool) or not isinstance(self.arc_spread, (int, float)) or not 0 <= self.arc_spread < 1:
            raise ValueError(f"arc_spread must be in [0, 1) (from 1 on an arc's amplitude can reach 0 or flip sign); "
                             f"given {self.arc_spread!r}")
        if self.robot_coupling not in COUPLINGS:
            raise ValueError(f"robot_coupling must be one of {COUPLINGS}; given {self.robot_coupling!r}")
        if not self.reg_candidates or min(self.reg_candidates) <= 0:
            raise ValueError(f"reg_candidates must be numbers > 0; given {self.reg_candidates}")
        if self.reg_folds < 2:
            raise ValueError(f"reg_folds must be >= 2; given {self.reg_folds}")
        if len(self.demos_per_pattern) != len(PATTERNS) or min(self.demos_per_pattern) < 2:
            raise ValueError(f"demos_per_pattern needs {len(PATTERNS)} counts >= 2; given {self.demos_per_pattern}")
        if not 0 < self.observed_fraction <= 1:
            raise ValueError(f"observed_fraction must be in (0, 1]; given {self.observed_fraction}")


QUICK = {"demos_per_pattern": (4, 4, 4), "test_per_pattern": 1, "n_basis": 6, "n_steps": 30, "duration": 0.5,
         "max_components": 3, "reg_candidates": (0.05, 0.2), "reg_folds": 2}


def meeting_points(cfg: Config, labels: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The robot's meeting point ``(n, 3)`` of each interaction from the human's goal ``(n, 3)``."""
    per = np.einsum("nij,nj->ni", _COUPLING[labels], goal) + _OFFSET[labels]  # M_k g + c_k
    if cfg.robot_coupling == "per_pattern":
        return per
    return goal + (np.einsum("nij,j->ni", _COUPLING[labels], GOAL) + _OFFSET[labels] - GOAL)  # same offsets, M = I


def _interactions(cfg: Config, kin, rng, labels):
    """Human paths (n, T, 3) (the truth), the robot's joint references (n, T, 7), meeting points (n, 3)."""
    n = len(labels)
    goal = GOAL + cfg.goal_spread * rng.standard_normal((n, 3))  # (n, 3) one goal region for every pattern
    amp = 1.0 + cfg.arc_spread * rng.uniform(-1.0, 1.0, (n, 1))  # (n, 1) per-demo height of the arc
    meet = meeting_points(cfg, labels, goal)
    t = np.linspace(0.0, cfg.duration, cfg.n_steps)
    s = minimum_jerk(t, cfg.duration)[0][:, None]  # (T, 1)
    bump = np.sin(np.pi * s)  # (T, 1) arc, zero at both ends
    H = HUMAN_START + s[None] * (goal[:, None] - HUMAN_START) + bump[None] * (amp * _ARCS[labels])[:, None]  # (n, T, 3)
    # the robot: home -> approach via point (pattern-specific side) -> meeting point, minimum-jerk segments
    start = kin.position(torch.as_tensor(HOME)).numpy()  # (3,)
    knots = [np.broadcast_to(start, (n, 3)), meet + _APPROACH[labels], meet]
    cut = int(round(0.6 * (cfg.n_steps - 1)))  # the via point at 60 % of the movement
    segs = [knots[0][:, None]]
    for k, m in enumerate((cut, cfg.n_steps - 1 - cut)):
        sk = minimum_jerk(np.linspace(0, 1, m + 1), 1.0)[0][None, 1:, None]  # (1, m, 1)
        segs.append(knots[k][:, None] + sk * (knots[k + 1][:, None] - knots[k][:, None]))
    path = np.concatenate(segs, 1)  # (n, T, 3)
    ik = kin.ik_trajectory(torch.as_tensor(path), torch.as_tensor(HOME).expand(n, 7), tol=1e-8)
    if not bool(ik.converged.all()):
        raise RuntimeError(f"IK failed at {int((~ik.converged).sum())} path points")
    q = ik.q.numpy().copy()
    q[..., 6] += s[None, :, 0] * (_WRIST_ROLL[labels] + 0.05 * rng.standard_normal(n))[:, None]  # a7: the gripper's turn
    return torch.as_tensor(H), q, meet


def _mixture(cfg: Config, K: int, reg: float) -> tp.MixtureInteractionProMP:
    return tp.MixtureInteractionProMP(K, 3, 7, cfg.n_basis, dtype=torch.float64, n_init=5, init_select="likelihood",
                                      reg_covar=float(reg))


def fit_mixture(cfg: Config, H: torch.Tensor, R: torch.Tensor, gen: torch.Generator):
    """``K`` and ``reg_covar`` by :func:`.task.select_mixture` (``cfg.selection``): ``(model, selection
    scores per K, reg_covar, held-out mean per candidate at that K or None)``."""
    out = select_mixture(lambda k, r: _mixture(cfg, k, r), H, R, gen, max_components=cfg.max_components,
                         reg_covar=cfg.reg_covar, select_reg_covar=cfg.select_reg_covar,
                         reg_candidates=cfg.reg_candidates, reg_folds=cfg.reg_folds, selection=cfg.selection)
    return out["model"], out["k_scores"], out["reg_covar"], out["reg_scores"]


def simulate(cfg: Config) -> dict:
    """Unlabeled demos recorded on the rig, the mixture (``K`` by leave-one-out, ``reg_covar``) and the
    single Gaussian, and on new interactions both predictions from the first part of the human path,
    executed on the arm."""
    rng = np.random.default_rng(cfg.seed)
    srng = sensing_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    xml = arm7_xml("handle")
    kin = tp.Kinematics.from_mjcf(xml, end="ee")
    robot = RobotRig(xml, cfg.sensing, srng, cfg.kp, cfg.kd)
    t_ref = np.linspace(0.0, cfg.duration, cfg.n_steps)
    labels = np.concatenate([np.full(n, k) for k, n in enumerate(cfg.demos_per_pattern)])
    labels = labels[rng.permutation(labels.size)]  # unlabeled, shuffled
    H, R_ref, _ = _interactions(cfg, kin, rng, labels)
    R = torch.stack([robot.record(r, t_ref) for r in R_ref])  # (B, T, 7) the encoders' record
    H_true = H  # (B, T, 3) the human's true wrist paths
    if cfg.sensing == "realistic":
        H = mocap(H, cfg.obs_noise, srng)  # the demonstrations' human recordings
    mix, loo_scores, reg, reg_scores = fit_mixture(cfg, H, R, gen)
    single = tp.InteractionProMP(3, 7, cfg.n_basis, cov_reg=1e-6, dtype=torch.float64).fit(H, R)
    found = mix.gmm.responsibilities(mix.base.demo_weights(H, R)).argmax(-1).numpy()  # (B,) cluster per demo

    test_labels = np.repeat(np.arange(len(PATTERNS)), cfg.test_per_pattern)
    Ht, Rt_ref, meet = _interactions(cfg, kin, rng, test_labels)
    Rt = torch.stack([robot.record(r, t_ref) for r in Rt_ref])  # what the demonstrator would have done
    z = tp.phase_grid(cfg.n_steps, dtype=torch.float64)
    n_obs = max(2, int(cfg.n_steps * cfg.observed_fraction))
    obs = Ht[:, :n_obs] + cfg.obs_noise * torch.randn(Ht[:, :n_obs].shape, generator=gen, dtype=torch.float64)
    pred = mix.predict(z[:n_obs], obs, noise=cfg.obs_noise**2)  # batched over the tests
    r_mix = pred.chosen_mean_trajectory(z)  # (N, T, 7)
    r_single = single.condition(z[:n_obs], obs, noise=cfg.obs_noise**2).mean_trajectory(z, "controlled")  # (N, T, 7)

    executed = {}  # (test, method) -> (true joint positions per physics step (T_sim, 7), final ee position (3,))
    for i in range(len(test_labels)):
        for name, ref in (("mixture (k*)", r_mix[i]), ("single Gaussian", r_single[i])):
            qs = []
            robot.track(ref.numpy(), t_ref, velocity=False, after_step=lambda t, rig: qs.append(rig.env.q[0].copy()))
            executed[(i, name)] = (np.array(qs), robot.env.ee_position()[0].copy())
    return {"labels": labels, "found": found, "mix": mix, "loo_scores": loo_scores, "reg_covar": reg,
            "reg_scores": reg_scores, "H": H, "H_true": H_true, "z": z, "n_obs": n_obs, "test_labels": test_labels,
            "Rt": Rt, "meet": meet, "pred": pred, "robot": {"mixture (k*)": r_mix, "single Gaussian": r_single},
            "t_ref": t_ref, "dt": robot.env.dt, "executed": executed}


def evaluate(cfg: Config, sim: dict):
    """Clustering (adjusted Rand index, k* accuracy), per test the predicted and executed errors;
    metrics and the per-pattern summary (the executions resampled to the phase grid go into ``sim``)."""
    labels, found, mix, test_labels = sim["labels"], sim["found"], sim["mix"], sim["test_labels"]
    t_ref, rows, at_ref = sim["t_ref"], [], {}
    for (i, name), (qs, ee) in sim["executed"].items():
        ref, ref_np = sim["robot"][name][i], sim["robot"][name][i].numpy()
        q_at = np.stack([np.interp(t_ref, np.arange(len(qs)) * sim["dt"], qs[:, j]) for j in range(7)], -1)  # (T, 7)
        end_err = float(np.linalg.norm(ee - sim["meet"][i]))
        at_ref[(i, name)] = q_at
        rows.append({"pattern": PATTERNS[test_labels[i]], "method": name,
                     "robot_rmse_rad": float((ref - sim["Rt"][i]).pow(2).mean().sqrt()),
                     "tracking_rmse_rad": float(np.sqrt(((q_at - ref_np) ** 2).mean())),
                     "end_error_mm": 1e3 * end_err, "success": bool(end_err < cfg.success_radius)})
    sim["executed_at_ref"] = at_ref
    # k* agrees with the pattern when it is the component most demos of that pattern were assigned to
    comp_of = {lab: int(np.bincount(found[labels == lab], minlength=mix.n_components).argmax()) for lab in range(len(PATTERNS))}
    best = sim["pred"].best.numpy()
    summary = []
    for lab, pat in enumerate(PATTERNS):
        for name in ("mixture (k*)", "single Gaussian"):
            sel = [r for r in rows if r["pattern"] == pat and r["method"] == name]
            summary.append({"pattern": pat, "method": name,
                            "robot_rmse_rad": float(np.mean([r["robot_rmse_rad"] for r in sel])),
                            "tracking_rmse_rad": float(np.mean([r["tracking_rmse_rad"] for r in sel])),
                            "end_error_mm": float(np.mean([r["end_error_mm"] for r in sel])),
                            "success_rate": float(np.mean([r["success"] for r in sel]))})
    metrics = {"n_demos": int(labels.size), "n_components": int(mix.n_components),
               "adjusted_rand_index": adjusted_rand_index(labels, found),
               "k_star_accuracy": float(np.mean([best[i] == comp_of[lab] for i, lab in enumerate(test_labels)])),
               "loo_scores": sim["loo_scores"], "sensing": cfg.sensing, "robot_coupling": cfg.robot_coupling,
               "reg_covar_setting": cfg.reg_covar, "selection": cfg.selection, "reg_covar": sim["reg_covar"], "reg_scores": sim["reg_scores"]}
    for name in ("mixture (k*)", "single Gaussian"):
        key = "mixture" if name.startswith("mixture") else "single"
        sel = [r for r in rows if r["method"] == name]
        metrics[f"{key}_robot_rmse_rad"] = float(np.mean([r["robot_rmse_rad"] for r in sel]))
        metrics[f"{key}_success_rate"] = float(np.mean([r["success"] for r in sel]))
        metrics[f"{key}_end_error_mm"] = float(np.mean([r["end_error_mm"] for r in sel]))
    return metrics, summary


def report(cfg: Config, sim: dict, out_dir):
    """The figure: the human demos and component means, test 0's robot joint a1, the cluster posteriors."""
    labels, mix, H, z, n_obs, test_labels = sim["labels"], sim["mix"], sim["H"], sim["z"], sim["n_obs"], sim["test_labels"]
    Rt, r_mix, r_single, executed = sim["Rt"], sim["robot"]["mixture (k*)"], sim["robot"]["single Gaussian"], sim["executed_at_ref"]
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for lab, c in zip(range(len(PATTERNS)), ("C0", "C1", "C2")):
        tpp.paths(H[labels == lab], ax=axes[0], label=PATTERNS[lab], color=c, lw=0.6, alpha=0.6, equal=False,
                  legend=False)
    tpp.paths(mix.components.mean_trajectory(z, "observed"), ax=axes[0], label="component means", color="k", ls="--",
              equal=False, legend={"fontsize": 7})
    axes[0].set_title(f"human wrist demos (x-y), K = {mix.n_components} component means dashed")
    i = 0
    one = dict(times=z, axes=axes[1], dofs=[0], xlabel="phase z", ylabel="robot a1 [rad]", legend=False)
    tpp.rollouts(Rt[i], label="true robot a1", color="k", **one)
    tpp.rollouts(r_mix[i], label="mixture (k*)", color="C2", **one)
    tpp.rollouts(r_single[i], label="single Gaussian", color="C1", **one)
    tpp.rollouts(executed[(i, "mixture (k*)")], label="executed (mixture)", color="C2", ls=":", **one)
    axes[1].axvline(float(z[n_obs - 1]), color="grey", ls=":")
    axes[1].set_title(f"test 0 ({PATTERNS[test_labels[0]]}): robot joint a1")
    axes[1].legend(fontsize=7)
    resp = sim["pred"].responsibilities.numpy()
    axes[2].imshow(resp, aspect="auto", cmap="viridis", vmin=0, vmax=1)
    axes[2].set_title("cluster posterior p(k | first half), per test")
    axes[2].set_xlabel("component")
    axes[2].set_ylabel("test (grouped by pattern)")
    return save_figure(fig, out_dir / "mixture_assembly.png", dpi=110)


def run(cfg: Config, out_dir, quick: bool = False) -> RunResult:
    sim = simulate(cfg)
    metrics, summary = evaluate(cfg, sim)
    return RunResult(metrics, summary, columns=["pattern", "method", "robot_rmse_rad", "tracking_rmse_rad",
                                                 "end_error_mm", "success_rate"], files=[report(cfg, sim, out_dir)])
