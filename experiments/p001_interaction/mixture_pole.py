"""Paper 001, experiment 1: pointing at a table target around a pole -- single Gaussian vs mixture.

The simulated human's wrist moves from across the table to just above a target point; the 7-DoF
arm (7 joints) points at the same place, passing left or right of a pole between it and the
targets (targets far left admit only the left side, far right only the right, central ones both,
chosen at random).  Robot demonstrations are scripted Cartesian paths through a via-point beside
the pole, turned into joint references by IK along the path (pytorch-kinematics on the MuJoCo
scene) and tracked on the arm in the scene (:class:`task.RobotRig`): a demonstration's robot
trajectory is what the joint encoders recorded.  The human's wrist is recorded by a
motion-capture-like sensor (white noise ``obs_noise``; see :mod:`.task`).  Leave-one-out over all
demos: a single-Gaussian Interaction ProMP and the mixture are fitted on the other demos -- the
mixture's ``K`` chosen by leave-one-out likelihood on those training demos only (a nested
leave-one-out, so the held-out demo never takes part in choosing ``K``), and its ``reg_covar``
either given or chosen by held-out likelihood (:func:`torchprim.choose_by_heldout`, ``k``-fold on
the training demos) -- and conditioned on the held-out human path; reported are the end-effector
error (FK) against the held-out robot demo and the fraction of predicted robot trajectories whose
hand touches the pole (MuJoCo's collision detection).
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
from torchprim.sim import ArmEnv, minimum_jerk, scene_xml

from .._common import pyplot
from .task import (RobotRig, check_noise_choice, check_positive, check_selection, check_sensing, mocap, select_mixture,
                   sensing_rng)

HOME = np.array([0.0, 0.3, 0.0, -1.6, 0.0, 1.0, 0.0])
POLE = (0.65, 0.0)
HAND_GEOMS = ("handle", "ft_sensor", "link7")  # the pointing hand: what "passes left or right"
HUMAN_START = np.array([1.4, 0.0, 1.0])


@dataclasses.dataclass(frozen=True)
class Config:
    seed: int = 0  # seed of the targets, the starts, the EM restarts and the observation noise
    n_demos: int = 28  # demonstrations (each is held out once)
    n_basis: int = 8  # basis functions per DoF of the interaction ProMPs
    n_steps: int = 60  # samples per trajectory
    side_offset: float = 0.2  # m, via-point distance from the pole's axis
    via_height: float = 0.6  # m, height of the via points beside the pole
    point_height: float = 0.08  # m above the table top
    max_components: int = 4  # largest K tried by the selection (leave-one-out, or the joint k-fold one)
    obs_noise: float = 0.005  # m, std of the motion-capture noise of the human positions (an assumption, see task.py)
    duration: float = 2.0  # s, length of a demonstration as the robot executes it
    kp: float = 300.0  # K_p of the demonstrating robot's PD + gravity compensation (N m/rad)
    kd: float = 30.0  # K_d of the demonstrating robot's PD (N m s/rad)
    sensing: str = "realistic"  # "realistic": joint encoders (0.01 deg, filtered velocity), motion-capture noise on the demos' human paths, model mismatch; "ideal": simulator truth (ablation)
    reg_covar: Union[float, str] = "heldout"  # mixture regulariser (relative): "heldout" = chosen per fold by held-out likelihood; a number = fixed (the old hand-picked 0.05)
    reg_candidates: Tuple[float, ...] = (0.001, 0.003, 0.01, 0.03, 0.05, 0.1, 0.3)  # reg_covar values the held-out choice tries
    reg_folds: int = 5  # folds of the held-out choice of reg_covar (on each fold's training demos)
    select_reg_covar: float = 0.05  # reg_covar at which K is selected when reg_covar is "heldout" (the library default)
    selection: str = "sequential"  # "sequential": K at select_reg_covar, then reg_covar; "joint": (K, reg_covar) pairs by reg_folds-fold held-out likelihood (needs reg_covar "heldout")

    def __post_init__(self):
        check_sensing(self.sensing)
        check_noise_choice(self.reg_covar, "reg_covar")
        check_selection(self.selection, self.reg_covar)
        for name in ("select_reg_covar", "kp", "kd", "duration"):
            check_positive(getattr(self, name), name)
        if not self.reg_candidates or min(self.reg_candidates) <= 0:
            raise ValueError(f"reg_candidates must be numbers > 0; given {self.reg_candidates}")
        if self.reg_folds < 2:
            raise ValueError(f"reg_folds must be >= 2; given {self.reg_folds}")
        if self.n_demos < 6:
            raise ValueError(f"need n_demos >= 6 for leave-one-out mixtures; given {self.n_demos}")
        if self.side_offset <= 0.03:
            raise ValueError(f"side_offset must clear the pole radius 0.03 m; given {self.side_offset}")


QUICK = {"n_demos": 6, "n_basis": 5, "n_steps": 30, "max_components": 2, "duration": 0.5,
         "reg_candidates": (0.05, 0.2), "reg_folds": 2}


def _demos(cfg: Config, kin, rng, top: float):
    """Human (B, T, 3) and the robot's joint references (B, T, 7) (the scripted teacher's, before
    the rig executes them), the side taken (+1 left, -1 right), the scripted hand paths (B, T, 3)."""
    n = cfg.n_demos
    y = rng.uniform(-0.3, 0.3, n)
    target = np.stack([rng.uniform(0.85, 0.95, n), y, top + cfg.point_height + rng.uniform(-0.02, 0.02, n)], 1)  # (B, 3)
    side = np.where(y > 0.05, 1.0, np.where(y < -0.05, -1.0, rng.choice([-1.0, 1.0], n)))  # central: either side
    t = np.linspace(0.0, 1.0, cfg.n_steps)
    s = minimum_jerk(t, 1.0)[0][:, None]  # (T, 1)
    h0 = HUMAN_START + 0.03 * rng.standard_normal((n, 3))  # (B, 3) where the human's hand starts
    human = h0[:, None] + s[None] * (target[:, None] + np.array([0.0, 0.0, 0.1]) - h0[:, None])  # (B, T, 3)
    start = kin.position(torch.as_tensor(HOME)).numpy()  # (3,)
    lateral = POLE[1] + side * cfg.side_offset  # (B,)
    vias = [np.stack([np.full(n, POLE[0] + dx), lateral, np.full(n, cfg.via_height)], 1) for dx in (-0.15, 0.12)]  # 2 x (B, 3)
    # Cartesian path: start -> beside the pole (before, after) -> target, minimum-jerk segments
    knots = [np.broadcast_to(start, (n, 3))] + vias + [target]
    sizes = np.diff(np.linspace(0, cfg.n_steps - 1, len(knots)).round().astype(int))  # steps per segment
    segs = [knots[0][:, None]]
    for k, m in enumerate(sizes):
        sk = minimum_jerk(np.linspace(0, 1, m + 1), 1.0)[0][None, 1:, None]  # (1, m, 1)
        segs.append(knots[k][:, None] + sk * (knots[k + 1][:, None] - knots[k][:, None]))
    path = np.concatenate(segs, 1)  # (B, T, 3)
    ik = kin.ik_trajectory(torch.as_tensor(path), torch.as_tensor(HOME).expand(n, 7), tol=1e-8)
    if not bool(ik.converged.all()):
        raise RuntimeError(f"IK failed at {int((~ik.converged).sum())} path points")
    q = ik.q.clone()
    q[..., 6] += torch.as_tensor(rng.uniform(-0.5, 0.5, (n, 1))) * torch.as_tensor(s[None, :, 0])  # wrist roll: free for pointing
    return torch.as_tensor(human), q, side, torch.as_tensor(path)


class PoleCheck:
    """Whether the pointing hand touches the pole along a joint trajectory: MuJoCo's collision
    detection at each configuration (a kinematic check, nothing is stepped).  Only the hand counts:
    with the robot's base straight behind the pole, its upper links sweep near the pole whenever it
    points at a target right behind it, whichever side the hand passed."""

    def __init__(self, xml: str) -> None:
        self.env = ArmEnv(xml, hand_body=None)
        geom = lambda name: self.env.mj.mj_name2id(self.env.model, self.env.mj.mjtObj.mjOBJ_GEOM, name)
        self.pole, self.hand = geom("pole"), {geom(g) for g in HAND_GEOMS}
        table = geom("table")
        self.table_top = float(self.env.model.geom_pos[table][2] + self.env.model.geom_size[table][2])  # m

    def __call__(self, q: np.ndarray) -> bool:
        """Any contact between the pole and the hand along ``q (T, 7)``."""
        d = self.env.data[0]
        for qt in q:
            self.env.reset(qt)  # the configuration, kinematics and collision detection (mj_forward)
            for c in d.contact[: d.ncon]:
                if (c.geom1 == self.pole and c.geom2 in self.hand) or (c.geom2 == self.pole and c.geom1 in self.hand):
                    return True
        return False


MIXTURE = "mixture (K per fold)"
METHODS = ("single Gaussian", MIXTURE)


def _mixture(cfg: Config, K: int, reg: float) -> tp.MixtureInteractionProMP:
    return tp.MixtureInteractionProMP(K, 3, 7, cfg.n_basis, dtype=torch.float64, n_init=5, init_select="likelihood",
                                      reg_covar=float(reg))


def fit_fold(cfg: Config, H: torch.Tensor, R: torch.Tensor, gen: torch.Generator) -> dict:
    """The mixture of one leave-one-out fold, everything chosen on its training demos ``H (B', T, 3)``,
    ``R (B', T, 7)`` by :func:`.task.select_mixture` (``cfg.selection``: ``K`` by nested leave-one-out
    likelihood then ``reg_covar`` by ``reg_folds``-fold held-out likelihood, or both jointly).

    Returns ``{"model", "K", "reg_covar", "loo_scores" (per K: the leave-one-out mean, or under
    ``selection="joint"`` the best k-fold held-out mean over the regularisers; the key keeps its name
    for the metrics files), "reg_scores" (mean per candidate or None)}``."""
    out = select_mixture(lambda k, r: _mixture(cfg, k, r), H, R, gen, max_components=cfg.max_components,
                         reg_covar=cfg.reg_covar, select_reg_covar=cfg.select_reg_covar,
                         reg_candidates=cfg.reg_candidates, reg_folds=cfg.reg_folds, selection=cfg.selection)
    out["loo_scores"] = out.pop("k_scores")
    return out


def simulate(cfg: Config) -> dict:
    """Demonstrations recorded on the rig, and per leave-one-out fold ``K`` / ``reg_covar`` chosen on
    the training demos and the predictions of both models for the held-out human path."""
    rng = np.random.default_rng(cfg.seed)
    srng = sensing_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    xml = scene_xml(end_effector="handle", pole=POLE)
    touches = PoleCheck(xml)
    kin = tp.Kinematics.from_mjcf(xml, end="ee")
    H, R_ref, side, _ = _demos(cfg, kin, rng, touches.table_top)
    robot = RobotRig(xml, cfg.sensing, srng, cfg.kp, cfg.kd)
    t = np.linspace(0.0, cfg.duration, cfg.n_steps)
    R = torch.stack([robot.record(R_ref[i].numpy(), t) for i in range(cfg.n_demos)])  # (B, T, 7) the encoders' record
    paths = kin.position(R)  # (B, T, 3) the demonstrated hand paths (FK of the recorded joints)
    H_true = H  # (B, T, 3) the human's true wrist paths
    if cfg.sensing == "realistic":
        H = mocap(H, cfg.obs_noise, srng)  # the demonstrations' human recordings (training data)
    demo_hits = sum(touches(R[i].numpy()) for i in range(cfg.n_demos))
    if demo_hits:
        raise RuntimeError(f"{demo_hits} recorded demonstrations touch the pole: increase side_offset")
    z = tp.phase_grid(cfg.n_steps, dtype=torch.float64)
    eps = torch.as_tensor(np.random.default_rng([cfg.seed, 1]).standard_normal(tuple(H.shape)))  # test observation noise
    preds, folds = {}, []  # (demo, method) -> predicted joint trajectory (T, 7); per fold: the choices
    for i in range(cfg.n_demos):
        keep = torch.arange(cfg.n_demos) != i
        obs = H_true[i] + cfg.obs_noise * eps[i]  # the held-out path observed once: one draw of obs_noise in both rows
        single = tp.InteractionProMP(3, 7, cfg.n_basis, cov_reg=1e-6, dtype=torch.float64).fit(H[keep], R[keep])
        fold = fit_fold(cfg, H[keep], R[keep], gen)
        folds.append({k: v for k, v in fold.items() if k != "model"})
        preds[(i, "single Gaussian")] = single.condition(z, obs, noise=cfg.obs_noise**2).mean_trajectory(z, "controlled")
        preds[(i, MIXTURE)] = fold["model"].predict(z, obs, noise=cfg.obs_noise**2).chosen_mean_trajectory(z)
    return {"folds": folds, "side": side, "paths": paths, "preds": preds, "kin": kin, "touches": touches,
            "R": R, "H": H, "H_true": H_true}


def evaluate(cfg: Config, sim: dict):
    """Per prediction: hand-path error (FK) against the held-out demo and pole contact; metrics and summary
    (the rows and the predicted hand paths go into ``sim`` for the report)."""
    side, paths, kin, folds = sim["side"], sim["paths"], sim["kin"], sim["folds"]
    rows, ee_paths = [], {}
    for (i, name), q in sim["preds"].items():
        ee = kin.position(q)  # (T, 3)
        err = (ee - paths[i]).norm(dim=-1)
        rows.append({"demo": i, "method": name, "side": int(side[i]),
                     "ee_rmse_mm": 1e3 * float(err.pow(2).mean().sqrt()), "final_error_mm": 1e3 * float(err[-1]),
                     "touches_pole": sim["touches"](q.numpy())})
        ee_paths[(i, name)] = ee.numpy()
    sim.update(rows=rows, ee_paths=ee_paths)
    ks = [f["K"] for f in folds]
    regs = [f["reg_covar"] for f in folds]
    metrics = {"n_demos": cfg.n_demos, "sensing": cfg.sensing, "reg_covar_setting": cfg.reg_covar, "selection": cfg.selection,
               "n_components": max(set(ks), key=ks.count), "k_per_fold": ks, "k_counts": {str(k): ks.count(k) for k in sorted(set(ks))},
               "reg_covar_per_fold": regs, "reg_covar_median": float(np.median(regs)),
               "loo_scores_per_fold": [f["loo_scores"] for f in folds],
               "reg_scores_per_fold": [f["reg_scores"] for f in folds]}
    summary = []
    for name in METHODS:
        r = [x for x in rows if x["method"] == name]
        chosen = "" if name.startswith("single") else (
            ", ".join(f"K={k}: {n}" for k, n in metrics["k_counts"].items())
            + f"; reg_covar {metrics['reg_covar_median']:g} (median)")
        summary.append({"method": name, "chosen": chosen, "ee_rmse_mm_median": float(np.median([x["ee_rmse_mm"] for x in r])),
                        "final_error_mm_median": float(np.median([x["final_error_mm"] for x in r])),
                        "pole_hit_fraction": float(np.mean([x["touches_pole"] for x in r]))})
        key = "single" if name.startswith("single") else "mixture"
        metrics[f"{key}_pole_hit_fraction"] = summary[-1]["pole_hit_fraction"]
        metrics[f"{key}_ee_rmse_mm_median"] = summary[-1]["ee_rmse_mm_median"]
        metrics[f"{key}_final_error_mm_median"] = summary[-1]["final_error_mm_median"]
    return metrics, summary


def report(cfg: Config, sim: dict, out_dir):
    """The figure: leave-one-out hand paths per method, red where they touch the pole."""
    rows, paths, preds = sim["rows"], sim["paths"].numpy(), sim["ee_paths"]
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, name in zip(axes, METHODS):
        hits = {i: next(x["touches_pole"] for x in rows if x["demo"] == i and x["method"] == name)
                for i in range(cfg.n_demos)}
        tpp.paths([paths[i] for i in range(cfg.n_demos)], ax=ax, label="demonstrations", color="0.75", lw=0.8,
                  equal=False, legend=False)
        for hit, c, lab in ((False, "C2", "clears the pole"), (True, "C3", "touches the pole")):
            sel = [preds[(i, name)] for i in range(cfg.n_demos) if hits[i] == hit]
            if sel:
                tpp.paths(sel, ax=ax, label=lab, color=c, lw=1.0, equal=False, legend=False)
        ax.add_patch(plt.Circle(POLE, 0.03, color="C0"))
        ax.set_title(f"{name}\nleave-one-out hand paths (red: touches the pole)", fontsize=9)
        ax.set_aspect("equal")
        ax.legend(fontsize=7)
    return save_figure(fig, out_dir / "mixture_pole.png", dpi=110)


def run(cfg: Config, out_dir, quick: bool = False) -> RunResult:
    sim = simulate(cfg)
    metrics, summary = evaluate(cfg, sim)
    return RunResult(metrics, summary, columns=["method", "chosen", "ee_rmse_mm_median", "final_error_mm_median",
                                                 "pole_hit_fraction"], files=[report(cfg, sim, out_dir)])
