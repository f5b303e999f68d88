"""Interaction Primitives on DMPs and physical HRI primitives (pHRIP, paper 004 eqs. 5-16).

* :class:`InteractionPrimitive` (Ben Amor et al., as paper 004 uses it): a Gaussian over the DMP
  weights and goals of all DoFs.  A partial trajectory is observed through the DMP's forcing-term
  likelihood: with the Pastor form the imitation target is linear in weights *and* goal,
  ``(tau^2 y'' + D tau y') / K + y - y0 s = s phi(s)^T w + (1 - s) g``, so conditioning is exact
  Gaussian conditioning (``torchprim.gaussian``).
* :class:`PHRIP`: ``theta = [F_1 .. F_d (z resampled force samples each), w_1 .. w_n]`` (eq. 5),
  ``p(theta)`` from the demos (eqs. 6-8).  A partial force observation is phase-aligned by DTW
  against a reference (eq. 9), ``Omega`` selects the force samples at ``round(z rho)`` (eqs. 11-12),
  optionally with trajectory rows (eq. 13, through the forcing-term likelihood above with the goal
  from the reference), and ``p(theta | chi)`` follows (eqs. 14-15).  The robot then continues the
  DMP from the estimated phase of the last observation, from its current position, towards the
  reference goal.
* :class:`PHRIPq`: the same on joint trajectories, read out in Cartesian space by forward kinematics.
* :class:`TauModel`: paper 004's empirical ``tau = a e^(b gamma) + c e^(d gamma)`` (eq. 16) as a module
  with learnable parameters.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn

from . import gaussian as G
from ._state import BatchedState
from .dmp import DMP
from .dtw import dtw

__all__ = ["InteractionPrimitive", "PHRIP", "PHRIPq", "TauModel", "resample"]

DemoList = Union[Tensor, Sequence[Tensor]]


def resample(signal: Tensor, n: int) -> Tensor:
    """Linear resampling of ``(T, d)`` (or ``(..., T, d)``) onto ``n`` points over the same span."""
    x = torch.as_tensor(signal)
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    if x.dim() < 2 or x.shape[-2] < 2:
        raise ValueError(f"signal must be (..., T, d) with T >= 2; given {tuple(x.shape)}")
    if not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an int >= 2; given {n!r}")
    T = x.shape[-2]
    pos = torch.linspace(0, T - 1, n, dtype=x.dtype, device=x.device)
    lo = pos.floor().long().clamp(0, T - 2)
    frac = (pos - lo.to(x.dtype)).unsqueeze(-1)
    return x[..., lo, :] * (1 - frac) + x[..., lo + 1, :] * frac  # (..., n, d)


def _as_list(demos: DemoList, dims: int, name: str) -> list:
    if torch.is_tensor(demos) or hasattr(demos, "__array__"):
        t = torch.as_tensor(demos)
        if t.dim() != 3:
            raise ValueError(f"{name} must be (B, T, {dims}) or a list of (T_i, {dims}); given {tuple(t.shape)}")
        demos = list(t)
    if not isinstance(demos, (list, tuple)) or len(demos) < 2:
        raise ValueError(f"{name}: need a list of >= 2 demonstrations")
    out = []
    for i, d in enumerate(demos):
        d = torch.as_tensor(d)
        if not d.is_floating_point():
            d = d.to(torch.get_default_dtype())
        if d.dim() != 2 or d.shape[-1] != dims or d.shape[0] < 3:
            raise ValueError(f"{name}[{i}] must be (T_i >= 3, {dims}); given {tuple(d.shape)}")
        if not bool(torch.isfinite(d).all()):
            raise ValueError(f"{name}[{i}] contains NaN or inf")
        out.append(d)
    return out


def _phase_rows(dmp: DMP, s: Tensor, n_dof: int, dofs: Tensor) -> Tensor:
    """Rows ``s phi(s)^T`` of the forcing term for the observed DoFs: ``s (..., v)`` -> ``(..., |dofs| v, n_dof M)``."""
    X = dmp._design(s)  # (..., v, M)
    sel = torch.eye(n_dof, dtype=X.dtype, device=X.device)[dofs]  # (K, n)
    H = torch.einsum("...vm,ke->...kvem", X, sel)  # (..., K, v, n, M): DoF-major rows and columns
    return H.reshape(H.shape[:-4] + (H.shape[-4] * H.shape[-3], n_dof * X.shape[-1]))


def _forcing_observation(dmp: DMP, y: Tensor, dt: float, tau: Tensor, s: Tensor, x0: Tensor) -> Tensor:
    """``(tau^2 y'' + D tau y') / K + y - x0 s`` (Pastor form) for an observed segment ``y (..., v, n)``."""
    yd = torch.gradient(y, spacing=dt, dim=-2)[0]
    ydd = torch.gradient(yd, spacing=dt, dim=-2)[0]
    t2 = (tau**2)[..., None, None] if tau.dim() else tau**2
    t1 = tau[..., None, None] if tau.dim() else tau
    return (t2 * ydd + dmp.beta * t1 * yd) / dmp.alpha + y - x0.unsqueeze(-2) * s.unsqueeze(-1)


def _scaled_velocity(v0, tau: Tensor, dtype) -> Tensor:
    """The DMP's scaled velocity ``tau x'``: ``v0 (..., n)`` times ``tau`` (scalar or ``(...)``, one per
    batch member -- hence the trailing DoF axis)."""
    t = torch.as_tensor(tau, dtype=dtype)
    return torch.as_tensor(v0, dtype=dtype) * (t.unsqueeze(-1) if t.dim() else t)


def _check_dt_tau(dt, tau) -> None:
    if dt is not None and not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a finite number > 0; given {dt!r}")
    t = torch.as_tensor(tau)
    if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise ValueError("tau must be finite and > 0")


def _rho_from(rho, reference, observed, name: str) -> Tensor:
    """The phase of every observed sample as a time fraction in ``[0, 1]`` (given, or by open-end DTW:
    the matched reference sample ``i`` of eq. 9 as ``i / (r - 1)``)."""
    if rho is None:
        if reference is None:
            raise ValueError(f"give the phase rho (..., v) or a reference ({name}) to align the observation with DTW")
        return dtw(reference, observed, open_end=True, return_path=False).phase
    rho = torch.as_tensor(rho, dtype=observed.dtype, device=observed.device)
    if rho.dim() < 1:
        raise ValueError(f"rho must be (..., {observed.shape[-2]}); given a scalar")
    if not bool(torch.isfinite(rho).all()) or bool((rho < 0).any()) or bool((rho > 1).any()):
        raise ValueError("phase rho must lie in [0, 1]")
    if rho.shape[-1] != observed.shape[-2]:
        raise ValueError(f"rho must be (..., {observed.shape[-2]}) to match the observation; given {tuple(rho.shape)}")
    return rho


class _DMPGaussian(BatchedState):
    """Shared state of IP and pHRIP: a DMP (for bases and generation) and a Gaussian over theta."""

    _batched_buffers = ("mean", "scale_tril")

    def _init_state(self, n: int, dtype) -> None:
        self.register_buffer("mean", torch.zeros(n, dtype=dtype))
        self.register_buffer("scale_tril", torch.eye(n, dtype=dtype))
        self.register_buffer("tau", torch.ones((), dtype=dtype))  # mean demo duration
        self.register_buffer("x0", torch.zeros(self.n_dof, dtype=dtype))
        self.register_buffer("goal", torch.zeros(self.n_dof, dtype=dtype))

    @property
    def covariance(self) -> Tensor:
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.mean.shape[:-1], self.scale_tril.shape[:-2])

    def _gaussian_from(self, theta: Tensor) -> None:
        b = theta.shape[0]
        mean = theta.mean(0)
        c = theta - mean
        cov = c.T @ c / (b - 1) + self.cov_reg * torch.eye(theta.shape[1], dtype=theta.dtype, device=theta.device)
        self.mean, self.scale_tril = mean, G.psd_safe_cholesky(cov, name="parameter covariance")

    def _derived(self, mean: Tensor, cov: Tensor):
        p = type(self).__new__(type(self))
        nn.Module.__init__(p)
        p.__dict__.update({k: v for k, v in self.__dict__.items() if k not in ("_buffers", "_parameters", "_modules")})
        p._modules = dict(self._modules)
        p._parameters = dict(self._parameters)
        p._buffers = dict(self._buffers)
        p.mean = mean
        p.scale_tril = G.psd_safe_cholesky(cov, name="posterior parameter covariance")
        return p

    @property
    def n_weights(self) -> int:
        return self.n_dof * self.dmp.n_basis

    def weights(self) -> Tensor:
        """Mean DMP weights ``(..., n, M)`` of the (posterior) distribution."""
        off = self._weight_offset
        return self.mean[..., off: off + self.n_weights].reshape(self.mean.shape[:-1] + (self.n_dof, self.dmp.n_basis))


class InteractionPrimitive(_DMPGaussian):
    """Interaction Primitive over DMP weights and goals of ``n_dof`` DoFs (Pastor DMPs).

    ``theta = [w_1 (M), ..., w_n (M), g_1, ..., g_n]``.

    Args:
        n_dof: DoFs (of all agents stacked, e.g. human and robot).
        n_basis, alpha, beta, alpha_s, width_scale: the DMP (paper 004: 20 bases, K = 80, D = 20, alpha = 1).
        cov_reg: added to the covariance diagonal.
    """

    _weight_offset = 0

    def __init__(self, n_dof: int, n_basis: int = 20, *, alpha: float = 80.0, beta: float = 20.0, alpha_s: float = 1.0,
                 width_scale: float = 1.0, cov_reg: float = 1e-6, dtype: Optional[torch.dtype] = None) -> None:
        super().__init__()
        self.n_dof, self.cov_reg = n_dof, float(cov_reg)
        self.dmp = DMP(n_dof, n_basis, "pastor", alpha=alpha, beta=beta, alpha_s=alpha_s, width_scale=width_scale, dtype=dtype)
        self._init_state(n_dof * n_basis + n_dof, dtype or torch.get_default_dtype())

    def fit(self, trajectories: DemoList, dt: float) -> "InteractionPrimitive":
        """``p(theta)`` from demos ``(B, T, n)`` or a list of ``(T_i, n)``; returns ``self``."""
        demos = _as_list(trajectories, self.n_dof, "trajectories")
        with torch.no_grad():
            W = torch.stack([self.dmp.demo_weights(d, dt)[0].flatten() for d in demos])  # per demo (own length)
            goals = torch.stack([d[-1] for d in demos])
            self._gaussian_from(torch.cat([W, goals.to(W)], -1))
            self.tau = torch.tensor(sum((d.shape[0] - 1) * dt for d in demos) / len(demos), dtype=W.dtype)
            self.x0 = torch.stack([d[0] for d in demos]).mean(0).to(W)
            self.goal = goals.mean(0).to(W)
            self.dmp.tau, self.dmp.x0, self.dmp.goal = self.tau, self.x0, self.goal
        return self

    def condition(self, observed: Tensor, dt: float, *, rho: Optional[Tensor] = None, reference: Optional[Tensor] = None,
                  dofs=None, tau=None, noise: float = 1e-4) -> "InteractionPrimitive":
        """Condition on a partial trajectory ``(..., v, |dofs|)`` (its start is the movement's start).

        The phase ``rho (..., v)`` of each sample is given or found by open-end DTW against a
        ``reference (r, |dofs|)``; ``s = exp(-alpha_s rho)``.  Observation rows are the
        forcing-term likelihood (module docstring).  Batched over leading dims.
        """
        d = torch.arange(self.n_dof, device=self.mean.device) if dofs is None else G._as_index(dofs, self.n_dof, "dofs", self.mean.device)
        y = torch.as_tensor(observed, dtype=self.mean.dtype, device=self.mean.device)
        if y.dim() < 2 or y.shape[-1] != d.numel() or y.shape[-2] < 3:
            raise ValueError(f"observed must be (..., v >= 3, {d.numel()}); given {tuple(y.shape)}")
        if not bool(torch.isfinite(y).all()):
            raise ValueError("observed contains NaN or inf")
        rho = _rho_from(rho, reference, y, "trajectory")
        tau = self.tau if tau is None else torch.as_tensor(tau, dtype=y.dtype)
        _check_dt_tau(dt, tau)
        s = torch.exp(-self.dmp.alpha_s * rho)  # phase of each observed sample
        x0 = y[..., 0, :]
        chi = _forcing_observation(self.dmp, y, dt, tau, s, x0)  # (..., v, K)
        Hw = _phase_rows(self.dmp, s, self.n_dof, d)  # (..., K v, n M)
        Hg = torch.einsum("...v,ke->...kve", 1 - s, torch.eye(self.n_dof, dtype=y.dtype, device=y.device)[d])  # (..., K, v, n)
        H = torch.cat([Hw, Hg.reshape(Hg.shape[:-3] + (-1, self.n_dof))], -1)
        obs = chi.movedim(-1, -2).flatten(-2)  # DoF-major like the rows
        mean, cov = G.condition(self.mean, self.covariance, obs, H=H, noise=noise)
        return self._derived(mean, cov)

    def goal_mean(self) -> Tensor:
        """Mean goals ``(..., n)``."""
        return self.mean[..., self.n_weights:]

    def generate(self, steps: int, dt: float, *, x0=None, tau=None, rho_last=None, current=None, v0=None, goal=None):
        """Roll the mean DMP out: ``(x, xd, xdd)`` ``(..., steps, n)`` towards the (posterior) mean goal
        (or a given ``goal (..., n)``, e.g. a reference's end point as pHRIP uses).

        From the movement's start ``x0`` (default the demos' mean start) at phase 0; or, to continue
        after a partial observation as :meth:`PHRIP.generate` does, from the robot's ``current``
        position ``(..., n)`` and velocity ``v0`` (default 0) at the phase ``rho_last (...)`` (a time
        fraction) of the last observed sample.
        """
        tau = self.tau if tau is None else torch.as_tensor(tau, dtype=self.mean.dtype)
        _check_dt_tau(dt, tau)
        x0 = self.x0 if x0 is None else torch.as_tensor(x0, dtype=self.mean.dtype)
        g = self.goal_mean() if goal is None else torch.as_tensor(goal, dtype=self.mean.dtype)
        if rho_last is None:
            if current is not None or v0 is not None:
                raise ValueError("current / v0 continue a movement: give rho_last, the phase of the last observation")
            return self.dmp.rollout(x0, g, tau, steps, dt, weights=self.weights())
        rl = torch.as_tensor(rho_last, dtype=self.mean.dtype, device=self.mean.device)
        if not bool(torch.isfinite(rl).all()) or bool((rl < 0).any()) or bool((rl > 1).any()):
            raise ValueError("rho_last must lie in [0, 1]")
        start = None if current is None else torch.as_tensor(current, dtype=self.mean.dtype)
        vv = None if v0 is None else _scaled_velocity(v0, tau, self.mean.dtype)
        return self.dmp.rollout(x0, g, tau, steps, dt, weights=self.weights(), t0=rl * tau, start=start, v0=vv)


class PHRIP(_DMPGaussian):
    """pHRIP (paper 004): a Gaussian over resampled interaction forces and DMP weights.

    ``theta = [F_1 (z), ..., F_d (z), w_1 (M), ..., w_n (M)]`` (eq. 5).

    Args:
        n_dof: robot DoFs ``n`` (Cartesian, or joints for :class:`PHRIPq`).
        n_force: force channels ``d``.
        n_basis: DMP bases ``M``; force_samples: ``z``.
        alpha, beta, alpha_s, width_scale: the Pastor DMP (paper 004: K = 80, D = 20, alpha = 1, 20 bases).
        cov_reg: added to the covariance diagonal (the paper's eq. 8 has none; with few demos the
            ``dz + nM``-dimensional covariance needs it).
    """

    def __init__(self, n_dof: int, n_force: int, n_basis: int = 20, force_samples: int = 50, *, alpha: float = 80.0,
                 beta: float = 20.0, alpha_s: float = 1.0, width_scale: float = 1.0, cov_reg: float = 1e-6,
                 dtype: Optional[torch.dtype] = None) -> None:
        super().__init__()
        if not isinstance(n_force, int) or n_force < 1:
            raise ValueError(f"n_force must be a positive int; given {n_force!r}")
        if not isinstance(force_samples, int) or force_samples < 2:
            raise ValueError(f"force_samples must be an int >= 2; given {force_samples!r}")
        self.n_dof, self.n_force, self.z, self.cov_reg = n_dof, n_force, force_samples, float(cov_reg)
        self.dmp = DMP(n_dof, n_basis, "pastor", alpha=alpha, beta=beta, alpha_s=alpha_s, width_scale=width_scale, dtype=dtype)
        self._init_state(n_force * force_samples + n_dof * n_basis, dtype or torch.get_default_dtype())

    @property
    def _weight_offset(self) -> int:
        return self.n_force * self.z

    def fit(self, trajectories: DemoList, forces: DemoList, dt: float) -> "PHRIP":
        """``p(theta)`` (eqs. 6-8) from paired demos: trajectories ``(T_i, n)``, forces ``(T'_i, d)`` (any rate)."""
        trajs = _as_list(trajectories, self.n_dof, "trajectories")
        frcs = _as_list(forces, self.n_force, "forces")
        if len(trajs) != len(frcs):
            raise ValueError(f"need one force record per trajectory; given {len(trajs)} and {len(frcs)}")
        with torch.no_grad():
            W = torch.stack([self.dmp.demo_weights(d, dt)[0].flatten() for d in trajs])  # (B, n M)
            F = torch.stack([resample(f, self.z).T.flatten() for f in frcs]).to(W)  # (B, d z) DoF-major, eq. 5
            self._gaussian_from(torch.cat([F, W], -1))
            self.tau = torch.tensor(sum((d.shape[0] - 1) * dt for d in trajs) / len(trajs), dtype=W.dtype)
            self.x0 = torch.stack([d[0] for d in trajs]).mean(0).to(W)
            self.goal = torch.stack([d[-1] for d in trajs]).mean(0).to(W)
            self.dmp.tau, self.dmp.x0, self.dmp.goal = self.tau, self.x0, self.goal
        return self

    def observation_matrix(self, rho: Tensor, with_trajectory: bool = False) -> Tensor:
        """``Omega`` (eqs. 11-13) for phases ``rho (..., v)``: ``(..., v d [+ v n], d z + n M)``.

        ``rho`` is the time fraction of each observation (DTW's ``phase``).  Force rows select sample
        ``round((z - 1) rho_x)`` (eq. 12 with 0-based samples on the same time grid as the resampled
        forces); trajectory rows are the forcing-term rows ``s phi(s)^T`` (eq. 13).
        """
        rho = torch.as_tensor(rho, dtype=self.mean.dtype, device=self.mean.device)
        # eq. 12: the force sample at the observation's phase; rho is a time fraction and sample k
        # of the z resampled forces sits at k / (z - 1)
        idx = (rho * (self.z - 1)).round().long().clamp(0, self.z - 1)
        lam = nn.functional.one_hot(idx, self.z).to(rho.dtype)  # (..., v, z)
        eye_d = torch.eye(self.n_force, dtype=rho.dtype, device=rho.device)
        Lf = torch.einsum("...vz,ke->...kvez", lam, eye_d)  # (..., d, v, d, z) block-diagonal lambda_k
        Lf = Lf.reshape(Lf.shape[:-4] + (self.n_force * rho.shape[-1], self.n_force * self.z))
        rows = [torch.cat([Lf, torch.zeros(Lf.shape[:-1] + (self.n_weights,), dtype=rho.dtype, device=rho.device)], -1)]
        if with_trajectory:
            s = torch.exp(-self.dmp.alpha_s * rho)
            Hw = _phase_rows(self.dmp, s, self.n_dof, torch.arange(self.n_dof, device=rho.device))
            rows.append(torch.cat([torch.zeros(Hw.shape[:-1] + (self.n_force * self.z,), dtype=rho.dtype, device=rho.device), Hw], -1))
        return torch.cat(rows, -2)

    def condition(self, forces: Tensor, *, rho: Optional[Tensor] = None, reference: Optional[Tensor] = None,
                  trajectory: Optional[Tensor] = None, dt: Optional[float] = None, goal: Optional[Tensor] = None,
                  tau=None, noise: float = 1e-4) -> Tuple["PHRIP", Tensor]:
        """``p(theta | chi)`` (eqs. 14-15) from observed forces ``(..., v, d)`` (and optionally the trajectory).

        Args:
            forces: interaction forces observed so far, at the robot's control rate.
            rho: phase ``(..., v)`` in ``[0, 1]`` of each sample, or ``reference`` forces ``(r, d)``
                to estimate it by open-end DTW (eq. 9).
            trajectory: optional observed robot trajectory ``(..., v, n)`` (pHRIP force + trajectory,
                eq. 13); needs ``dt`` and the ``goal`` (from the reference) for the forcing term.
            noise: observation variance ``sigma^2`` (eq. 10).

        Returns:
            ``(posterior PHRIP, rho (..., v))``.
        """
        F = torch.as_tensor(forces, dtype=self.mean.dtype, device=self.mean.device)
        if F.dim() < 2 or F.shape[-1] != self.n_force:
            raise ValueError(f"forces must be (..., v, {self.n_force}); given {tuple(F.shape)}")
        if F.shape[-2] < 1:
            raise ValueError("empty observation: forces must hold at least one sample")
        if not bool(torch.isfinite(F).all()):
            raise ValueError("forces contain NaN or inf")
        rho = _rho_from(rho, reference, F, "forces")
        with_traj = trajectory is not None
        H = self.observation_matrix(rho, with_traj)
        chi = F.movedim(-1, -2).flatten(-2)  # [F*_1 (v), ..., F*_d (v)]
        if with_traj:
            if dt is None or goal is None:
                raise ValueError("trajectory observations need dt and the goal (from the reference)")
            y = torch.as_tensor(trajectory, dtype=F.dtype, device=F.device)
            if y.shape[-1] != self.n_dof or y.shape[-2] != F.shape[-2] or y.shape[-2] < 3:
                raise ValueError(f"trajectory must be (..., {F.shape[-2]} >= 3, {self.n_dof}) like forces; given {tuple(y.shape)}")
            g = torch.as_tensor(goal, dtype=F.dtype, device=F.device)
            if g.dim() < 1 or g.shape[-1] != self.n_dof or not bool(torch.isfinite(g).all()):
                raise ValueError(f"goal must be finite (..., {self.n_dof}); given {tuple(g.shape)}")
            tau_ = self.tau if tau is None else torch.as_tensor(tau, dtype=F.dtype)
            _check_dt_tau(dt, tau_)
            s = torch.exp(-self.dmp.alpha_s * rho)
            x0 = y[..., 0, :]
            f_obs = _forcing_observation(self.dmp, y, dt, tau_, s, x0) - (g.unsqueeze(-2) * (1 - s.unsqueeze(-1)))  # = s phi^T w
            chi = torch.cat([chi, f_obs.movedim(-1, -2).flatten(-2)], -1)
        mean, cov = G.condition(self.mean, self.covariance, chi, H=H, noise=noise)
        return self._derived(mean, cov), rho

    def forces(self) -> Tensor:
        """Mean resampled forces ``(..., z, d)`` of the (posterior) distribution."""
        F = self.mean[..., : self.n_force * self.z].reshape(self.mean.shape[:-1] + (self.n_force, self.z))
        return F.movedim(-1, -2)

    def generate(self, current: Tensor, rho_last: Tensor, goal: Tensor, steps: int, dt: float, *, x0=None, v0=None,
                 tau=None):
        """Continue the movement with the mean DMP of this (posterior) pHRIP.

        Starts at ``current`` (the robot's position ``(..., n)``), at the phase of the last
        observation (``t0 = rho_last tau``, ``rho_last (...)`` a time fraction), towards ``goal``
        (from the reference).  ``x0`` is the movement's start, which the Pastor DMP's
        ``-K (g - x0) s`` term needs (default: the demos' mean start; pass the observed start when
        known); ``v0`` the robot's current velocity (default 0).  Batched over observation sets.
        Returns ``(x, xd, xdd)`` ``(..., steps, n)``.
        """
        tau = self.tau if tau is None else torch.as_tensor(tau, dtype=self.mean.dtype)
        _check_dt_tau(dt, tau)
        rl = torch.as_tensor(rho_last, dtype=self.mean.dtype, device=self.mean.device)
        if not bool(torch.isfinite(rl).all()) or bool((rl < 0).any()) or bool((rl > 1).any()):
            raise ValueError("rho_last must lie in [0, 1]")
        current = torch.as_tensor(current, dtype=self.mean.dtype)
        x0 = self.x0 if x0 is None else torch.as_tensor(x0, dtype=self.mean.dtype)
        vv = None if v0 is None else _scaled_velocity(v0, tau, self.mean.dtype)
        return self.dmp.rollout(x0, goal, tau, steps, dt, weights=self.weights(), t0=rl * tau, start=current, v0=vv)


class PHRIPq(PHRIP):
    """pHRIP on joint trajectories (pHRIP-q); :meth:`cartesian` maps generated joint paths by FK.

    Args:
        kinematics: a :class:`~torchprim.kinematics.Kinematics` of the arm (``n_dof`` joints).
        (the rest as :class:`PHRIP`)
    """

    def __init__(self, kinematics, n_force: int, n_basis: int = 20, force_samples: int = 50, **kwargs) -> None:
        super().__init__(kinematics.n_joints, n_force, n_basis, force_samples, **kwargs)
        self.kinematics = kinematics

    def cartesian(self, q: Tensor) -> Tensor:
        """End positions ``(..., T, 3)`` of joint trajectories ``(..., T, n)``."""
        return self.kinematics.position(q)


class TauModel(nn.Module):
    """``tau = a exp(b gamma) + c exp(d gamma)`` (paper 004 eq. 16), learnable.

    Defaults are the paper's fit (``a = 2.22, b = -0.01292, c = 0.4684, d = -0.001595``), with
    ``gamma`` the trajectory length in samples.  Parameters are plain ``nn.Parameter``s; constraints
    (``tau > 0``) are the tuning module's job.
    """

    def __init__(self, a: float = 2.22, b: float = -0.01292, c: float = 0.4684, d: float = -0.001595) -> None:
        super().__init__()
        self.a, self.b = nn.Parameter(torch.tensor(float(a))), nn.Parameter(torch.tensor(float(b)))
        self.c, self.d = nn.Parameter(torch.tensor(float(c))), nn.Parameter(torch.tensor(float(d)))

    def forward(self, gamma: Tensor) -> Tensor:
        """``tau (...)`` for lengths ``gamma (...)``."""
        g = torch.as_tensor(gamma, dtype=self.a.dtype, device=self.a.device)
        if not bool(torch.isfinite(g).all()) or bool((g < 0).any()):
            raise ValueError("trajectory lengths gamma must be finite and >= 0")
        return self.a * torch.exp(self.b * g) + self.c * torch.exp(self.d * g)
