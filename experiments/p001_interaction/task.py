"""Paper 001's shared task code (not a runner): what the robot and the observer of the human sense.

* The demonstrating robot is a scripted teacher whose joint references are tracked on the MuJoCo
  arm (PD + gravity compensation, :class:`torchprim.sim.JointTracking` on a
  :class:`torchprim.sim.Rig`); a demonstration's robot trajectory is what the rig's joint encoders
  recorded, resampled by time onto the demonstration's sample times (:func:`torchprim.data.resample`).
  With ``sensing="realistic"`` the rig has :func:`torchprim.sim.sensor_suite`'s encoders (0.01 deg
  quantisation, causal filtered velocity) and model mismatch (the controller's model with perturbed
  masses / inertias / centres of mass, and 0.4 N m Coulomb friction in the plant that it does not
  model); with ``"ideal"`` the controller reads the simulator's state and the plant's own model.
* The human is observed by a motion-capture-like sensor: each recorded wrist position carries white
  noise of std ``obs_noise`` (5 mm in the configs).  That figure is an **assumption**: marker-based
  motion capture resolves a static marker to well below a millimetre, and the 5 mm stand for what a
  wrist marker adds on a moving person (marker placement, skin and sleeve motion); no measured
  figure for this set-up was found.  In the realistic rows the demonstrations' human recordings
  carry it as well as the test observations; in the ideal rows only the test observations do (as
  before sensors existed, the conditioning's noise model).
"""

from __future__ import annotations

import numpy as np
import torch

import torchprim as tp
from torchprim.data import resample
from torchprim.sim import ArmEnv, JointTracking, Rig, sensor_suite

from .._common import SENSING, check_noise_choice, check_positive, check_sensing  # noqa: F401 (re-exported)


def sensing_rng(seed: int) -> np.random.Generator:
    """The generator of the sensors, the model errors and the motion-capture noise: its own stream,
    so that the realistic and the ideal rows of one seed share the task's interactions."""
    return np.random.default_rng([int(seed), 25])


def mocap(x: torch.Tensor, noise: float, rng: np.random.Generator) -> torch.Tensor:
    """Motion-capture recording of human positions ``(..., T, 3)``: white noise of std ``noise`` (m)."""
    return x + noise * torch.as_tensor(rng.standard_normal(tuple(x.shape)), dtype=x.dtype)


class RobotRig:
    """The robot arm on a :class:`~torchprim.sim.Rig` with the sensors of ``sensing``: it tracks
    joint references and records what its encoders measured.

    Args:
        xml: the MuJoCo scene.
        sensing: ``"realistic"`` or ``"ideal"``.
        rng: the sensors' / model errors' generator (:func:`sensing_rng`).
        kp, kd: the PD gains (N m/rad, N m s/rad), with gravity compensation by the controller's model.
    """

    def __init__(self, xml: str, sensing: str, rng: np.random.Generator, kp: float, kd: float) -> None:
        check_sensing(sensing)
        self.env = ArmEnv(xml, hand_body=None)
        self.suite = sensor_suite(self.env, rng, ideal=sensing == "ideal")  # realistic: friction added to the plant
        # ideal: no controller model of its own (the plant's), so the rig reads the simulator's truth
        self.rig = Rig(self.env, sensors=self.suite.sensors, model=None if self.suite.ideal else self.suite.model)
        self.pd = tp.PD(torch.tensor(kp, dtype=torch.float64), torch.tensor(kd, dtype=torch.float64))

    def track(self, ref: np.ndarray, t_ref: np.ndarray, *, velocity: bool = True, after_step=None):
        """Track ``ref (T, 7)`` given at ``t_ref (T,)`` (s, from 0) from rest at ``ref[0]`` (linear
        interpolation; with ``velocity`` the reference's own velocity as the PD's ``qd_des``):
        the :class:`~torchprim.sim.Recording` (encoders' ``"q"``, ``"qd"``)."""
        ref, t_ref = np.asarray(ref, float), np.asarray(t_ref, float)
        self.env.reset(ref[0])
        steps = int(round(t_ref[-1] / self.env.dt)) + 1
        grid = np.arange(steps) * self.env.dt  # the physics (and control) instants
        # the linear interpolation of the reference at every instant, computed once (as interpolate() would per call)
        q_des = np.stack([np.interp(grid, t_ref, ref[:, j]) for j in range(ref.shape[1])], -1)  # (steps, 7)
        vel = np.gradient(ref, t_ref, axis=0)
        qd_des = np.stack([np.interp(grid, t_ref, vel[:, j]) for j in range(ref.shape[1])], -1) if velocity else None
        dt = self.env.dt
        law = JointTracking(self.pd, lambda t: (q_des[int(round(t / dt))], None if qd_des is None else qd_des[int(round(t / dt))]))
        return self.rig.run(law, steps=steps, after_step=after_step)

    def record(self, ref: np.ndarray, t_ref: np.ndarray) -> torch.Tensor:
        """The demonstration the robot gives for reference ``ref (T, 7)``: the encoders' joint
        positions resampled by time onto ``t_ref`` ``(T, 7)`` (float64)."""
        rec = self.track(ref, t_ref)
        return resample(torch.as_tensor(rec["q"]), torch.as_tensor(rec.times["q"]), torch.as_tensor(t_ref, dtype=torch.float64))


SELECTIONS = ("sequential", "joint")


def check_selection(selection, reg_covar) -> None:
    """``ValueError`` unless ``selection`` is one of :data:`SELECTIONS` and, for ``"joint"`` (which
    chooses ``reg_covar`` too), ``reg_covar`` is ``"heldout"``."""
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}; given {selection!r}")
    if selection == "joint" and reg_covar != "heldout":
        raise ValueError(f"selection='joint' chooses reg_covar too: it needs reg_covar='heldout'; given {reg_covar!r}")


def select_mixture(make, H: torch.Tensor, R: torch.Tensor, gen: torch.Generator, *, max_components: int,
                   reg_covar, select_reg_covar: float, reg_candidates, reg_folds: int,
                   selection: str = "sequential") -> dict:
    """The mixture's ``K`` and ``reg_covar`` chosen on demonstrations ``H (B, T, 3)``, ``R (B, T, 7)``
    by held-out likelihood of their weights; ``make(K, reg)`` builds an unfitted
    :class:`torchprim.MixtureInteractionProMP`.

    * ``selection="sequential"``: ``K`` in ``1..max_components`` by leave-one-out likelihood at
      ``reg_covar`` (at ``select_reg_covar`` when that is ``"heldout"``), then -- when
      ``"heldout"`` -- ``reg_covar`` from ``reg_candidates`` by ``reg_folds``-fold held-out likelihood
      at that ``K``.
    * ``selection="joint"`` (needs ``reg_covar="heldout"``): every pair ``(K, reg)`` scored by the same
      ``reg_folds``-fold held-out likelihood and the best pair taken.  A noisy recording can favour
      ``K = 1`` at a fixed, small ``reg_covar`` -- each component's covariance is estimated from its
      share of the demos and fits their noise -- where a larger regulariser might let ``K > 1`` win;
      the sequential choice never sees that pair.  The joint choice scores ``K`` by the same
      ``reg_folds``-fold split, not by leave-one-out: each fold fits on fewer demos, which itself
      penalises ``K > 1`` a little more.

    Returns ``{"model", "K", "reg_covar", "k_scores" (per K: the leave-one-out mean (sequential), or
    the best held-out mean over the regularisers for that K (joint)), "reg_scores" (held-out mean
    per candidate at the chosen K, or None)}``.
    """
    check_selection(selection, reg_covar)
    heldout = reg_covar == "heldout"
    if selection == "joint":
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))  # the choice's folds and EM seedings
        pairs = [(k, float(r)) for k in range(1, max_components + 1) for r in reg_candidates]
        choice = tp.choose_by_heldout(
            list(range(len(pairs))),  # candidate i is the pair pairs[i]
            fit=lambda d, i: make(*pairs[int(i)]).fit(*d, generator=torch.Generator().manual_seed(seed)),
            score=lambda m, d, i: m.log_prob(*d), data=(H, R), folds=reg_folds, seed=seed)
        K, reg = pairs[int(choice.best)]
        mean = choice.mean.reshape(max_components, len(reg_candidates))  # (K, C): pairs in K-major order
        model = make(K, reg).fit(H, R, generator=gen)
        return {"model": model, "K": K, "reg_covar": reg, "k_scores": [float(v) for v in mean.max(dim=1).values],
                "reg_scores": [float(v) for v in mean[K - 1]]}
    reg = select_reg_covar if heldout else float(reg_covar)
    sel = make(1, reg).fit(H, R, candidates=range(1, max_components + 1), criterion="loo", generator=gen)
    K, model, reg_scores = int(sel.n_components), sel, None
    if heldout:
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))  # the choice's EM seedings
        choice = tp.choose_by_heldout(
            list(reg_candidates),
            fit=lambda d, v: make(K, v).fit(*d, generator=torch.Generator().manual_seed(seed)),
            score=lambda m, d, v: m.log_prob(*d),  # log p(w_i) of each held-out demo's weights
            data=(H, R), folds=reg_folds, seed=seed)
        reg, reg_scores = float(choice.best), [float(v) for v in choice.mean]
        model = make(K, reg).fit(H, R, generator=gen)
    return {"model": model, "K": K, "reg_covar": reg, "k_scores": [float(v) for v in sel.selection.scores],
            "reg_scores": reg_scores}
