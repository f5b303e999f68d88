"""Momentum-based external-torque observer and Kalman smoothing (paper 002 eqs. 8-18).

Dynamics ``M(q) q'' + C(q, q') q' + g(q) = tau_c + tau_e`` (``tau_e``: torque the environment
applies to the robot).  With the generalised momentum ``p = M(q) q'`` and
``Gamma(q, q') = g(q) - C^T(q, q') q'`` (eq. 12), the observer (eqs. 13-14)

    r(t) = K_e ( p(t) - p(0) - int_0^t (tau_c - Gamma + r) ds )

obeys ``r' = K_e (tau_e - r)`` (eq. 15): each joint sees its external torque through a first-order
lag ``1 / (1 + s / k_e)`` (eq. 16), using neither accelerations nor the inverse inertia matrix.
The contact force follows from ``J^T F = r`` in the least-squares sense (pseudo-inverse).

Discrete time: the integral is a left Riemann sum over control steps.  For MuJoCo's
semi-implicit Euler integrator, :class:`MujocoMomentumObserver` takes ``Gamma`` and ``tau_c`` from
the step just integrated, ``M' q'`` as the finite difference ``(M_k - M_{k-1}) q'_k / dt``, and
the joint damping at the *new* velocity (MuJoCo's Euler step is implicit in damping); then the
discrete observer is exact: ``r_k = r_{k-1} + k_e dt (tau_e,k-1 - r_{k-1})``.  Other integrators
(``implicitfast``, ``implicit``, ``RK4``) are accepted with a warning: the estimate is then only
first-order accurate (velocity-dependent actuators, e.g. ``position`` with ``kv``, break it most).

The Kalman filter (eqs. 17-18) treats each force channel as a random walk ``theta_k = theta_{k-1} + w``
(variance ``q``, ``q = 0`` is the paper's constant-parameter estimator) observed with noise of
variance ``r``; :func:`kalman_smooth` adds the Rauch-Tung-Striebel backward pass for offline use.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "MomentumObserver",
    "ModelMomentumObserver",
    "MujocoDynamics",
    "MujocoMomentumObserver",
    "contact_force",
    "kalman_filter",
    "kalman_smooth",
]


def _finite(x: Tensor, name: str) -> Tensor:
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return x


class MomentumObserver:
    """Discrete generalised-momentum observer (paper 002 eqs. 13-16), batched over leading dims.

    Args:
        gain: ``K_e`` diagonal, a scalar or ``(n,)``, ``> 0`` (time constants ``1 / k_e``).
        dt: control period ``> 0``.

    Call :meth:`reset` with the initial momentum, then :meth:`step` once per control period with
    ``p = M(q) q'``, ``Gamma = g(q) - C^T(q, q') q'`` and the commanded torque ``tau_c``
    (all ``(..., n)``); it returns the external-torque estimate ``r (..., n)``.
    """

    def __init__(self, gain, dt: float) -> None:
        g = torch.as_tensor(gain, dtype=torch.get_default_dtype() if not torch.is_tensor(gain) else None)
        if g.dim() > 1 or not bool(torch.isfinite(g).all()) or not bool((g > 0).all()):
            raise ValueError(f"gain must be a positive scalar or (n,); given {g.tolist()}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and > 0; given {dt}")
        self.gain, self.dt = g, float(dt)
        self.p0: Optional[Tensor] = None
        self.integral: Optional[Tensor] = None
        self.r: Optional[Tensor] = None

    def reset(self, p0: Tensor) -> None:
        """Start at momentum ``p0 (..., n)`` with ``r = 0``."""
        p0 = _finite(torch.as_tensor(p0), "p0")
        if not p0.is_floating_point():
            p0 = p0.to(torch.get_default_dtype())
        if self.gain.dim() == 1 and p0.shape[-1] != self.gain.shape[0]:
            raise ValueError(f"p0 must be (..., {self.gain.shape[0]}) to match the gain; given {tuple(p0.shape)}")
        self.gain = self.gain.to(p0)
        self.p0 = p0.clone()
        self.integral = torch.zeros_like(p0)
        self.r = torch.zeros_like(p0)

    def step(self, p: Tensor, gamma: Tensor, tau_c: Tensor) -> Tensor:
        """One period: ``r = K_e (p - p0 - sum (tau_c - Gamma + r_prev) dt)`` (eq. 14); returns ``r``."""
        if self.r is None:
            raise ValueError("call reset(p0) before step()")
        p = torch.as_tensor(p, dtype=self.r.dtype, device=self.r.device)
        gamma = torch.as_tensor(gamma, dtype=self.r.dtype, device=self.r.device)
        tau_c = torch.as_tensor(tau_c, dtype=self.r.dtype, device=self.r.device)
        for name, t in (("p", p), ("gamma", gamma), ("tau_c", tau_c)):
            if t.shape != self.r.shape:
                raise ValueError(f"{name} must be {tuple(self.r.shape)}; given {tuple(t.shape)}")
            _finite(t, name)
        self.integral = self.integral + (tau_c - gamma + self.r) * self.dt
        self.r = self.gain * (p - self.p0 - self.integral)
        return self.r

    def run(self, p: Tensor, gamma: Tensor, tau_c: Tensor) -> Tensor:
        """Whole trajectories ``(..., T, n)`` -> ``r (..., T, n)`` (``r_0 = 0``, reset at ``p[..., 0, :]``)."""
        p = torch.as_tensor(p)
        if p.dim() < 2 or p.shape[-2] < 1:
            raise ValueError(f"p must be (..., T, n) with T >= 1; given {tuple(p.shape)}")
        gamma, tau_c = torch.as_tensor(gamma), torch.as_tensor(tau_c)
        for name, t in (("gamma", gamma), ("tau_c", tau_c)):
            if t.shape[-2:] != p.shape[-2:]:
                raise ValueError(f"{name} must be (..., {p.shape[-2]}, {p.shape[-1]}) like p; given {tuple(t.shape)}")
        self.reset(p[..., 0, :])
        out = [self.r]
        for k in range(1, p.shape[-2]):  # the recursion is sequential in time, batched otherwise
            out.append(self.step(p[..., k, :], gamma[..., k - 1, :], tau_c[..., k - 1, :]))
        return torch.stack(out, -2)


class ModelMomentumObserver:
    """The momentum observer on a rigid-body model given as callables (analytic or learned dynamics).

    ``model`` provides ``mass_matrix(q) -> (..., n, n)`` and ``gravity(q) -> (..., n)``, and either
    ``coriolis_transpose(q, qd) -> C^T(q, qd) qd`` or ``bias(q, qd) -> C(q, qd) qd + g(q)``; with
    only ``bias``, ``M' q'`` is the finite difference ``(M_k - M_{k-1}) q'_k / dt`` (as for MuJoCo).

    Call :meth:`reset` with the initial state, then :meth:`update` once per period with the new
    state and the torque ``tau_c`` applied over the period that just ended (zero-order hold); it
    returns ``r (..., n)``.
    """

    def __init__(self, model, gain, dt: float) -> None:
        if not hasattr(model, "mass_matrix"):
            raise ValueError("model must provide mass_matrix(q)")
        self.use_ct = hasattr(model, "coriolis_transpose") and hasattr(model, "gravity")
        if not self.use_ct and not hasattr(model, "bias"):
            raise ValueError("model must provide gravity(q) and coriolis_transpose(q, qd), or bias(q, qd)")
        self.model, self.dt = model, float(dt)
        self.obs = MomentumObserver(gain, dt)
        self._prev = None

    def _gamma_parts(self, q, qd):
        M = torch.as_tensor(self.model.mass_matrix(q))
        if self.use_ct:
            gamma = torch.as_tensor(self.model.gravity(q)) - torch.as_tensor(self.model.coriolis_transpose(q, qd))
            return M, gamma, None
        return M, None, torch.as_tensor(self.model.bias(q, qd))

    def reset(self, q: Tensor, qd: Tensor) -> None:
        q, qd = torch.as_tensor(q), torch.as_tensor(qd)
        M, gamma, bias = self._gamma_parts(q, qd)
        self.obs.reset((M @ qd.to(M).unsqueeze(-1)).squeeze(-1))
        self._prev = (M, gamma, bias)

    def update(self, q: Tensor, qd: Tensor, tau_c: Tensor) -> Tensor:
        if self._prev is None:
            raise ValueError("call reset(q, qd) before update()")
        q, qd = torch.as_tensor(q), torch.as_tensor(qd)
        M, gamma, bias = self._gamma_parts(q, qd)
        M_prev, gamma_prev, bias_prev = self._prev
        qd_ = qd.to(M)
        if gamma_prev is None:  # Gamma_{k-1} = b_{k-1} - M' q' with M' from the finite difference
            gamma_prev = bias_prev - ((M - M_prev) @ qd_.unsqueeze(-1)).squeeze(-1) / self.dt
        r = self.obs.step((M @ qd_.unsqueeze(-1)).squeeze(-1), gamma_prev, tau_c)
        self._prev = (M, gamma, bias)
        return r


def contact_force(r: Tensor, jacobian: Tensor, damping: float = 1e-12) -> Tensor:
    """Wrench ``F`` with ``J^T F = r`` in the least-squares / minimum-norm sense (``F = (J^T)^+ r``).

    Solved as damped least squares ``(J J^T + lambda I) F = J r`` by Cholesky, with
    ``lambda = damping * trace(J J^T) / m``: the pseudo-inverse solution for tiny ``damping``, and
    well defined at kinematic singularities and for fewer joints than wrench components.

    Args:
        r: external joint torques ``(..., n)``.
        jacobian: ``(..., m, n)`` (``m = 3`` for a force, 6 for a wrench).

    Returns:
        ``(..., m)``: the wrench the environment applies to the robot at the Jacobian's point.
    """
    r = torch.as_tensor(r)
    if not r.is_floating_point():
        r = r.to(torch.get_default_dtype())
    J = torch.as_tensor(jacobian, dtype=r.dtype, device=r.device)
    if J.dim() < 2 or r.dim() < 1 or J.shape[-1] != r.shape[-1]:
        raise ValueError(f"jacobian must be (..., m, {r.shape[-1] if r.dim() else 'n'}); given {tuple(J.shape)}")
    if not (damping > 0 and math.isfinite(damping)):
        raise ValueError(f"damping must be finite and > 0; given {damping}")
    _finite(r, "r")
    _finite(J, "jacobian")
    try:
        torch.broadcast_shapes(J.shape[:-2], r.shape[:-1])
    except RuntimeError:
        raise ValueError(f"batch dims of r {tuple(r.shape[:-1])} and jacobian {tuple(J.shape[:-2])} do not broadcast") from None
    m = J.shape[-2]
    JJt = J @ J.transpose(-1, -2)  # (..., m, m)
    # relative damping, floored at the dtype's resolution so rank-deficient J stays factorisable
    rel = max(float(damping), 10.0 * torch.finfo(r.dtype).eps)
    lam = rel * JJt.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(torch.finfo(r.dtype).tiny) / m
    A = JJt + lam[..., None, None] * torch.eye(m, dtype=r.dtype, device=r.device)
    rhs = (J @ r.unsqueeze(-1))  # (..., m, 1)
    return torch.cholesky_solve(rhs, torch.linalg.cholesky(A)).squeeze(-1)


class MujocoDynamics:
    """Rigid-body quantities of a MuJoCo model for the observer and controllers (NumPy in, NumPy out).

    ``mass_matrix`` (``mj_fullM``), ``bias`` (``qfrc_bias = C q' + g``), ``gravity`` (bias at zero
    velocity, via ``mj_rne``), ``known_torque`` (``qfrc_actuator + qfrc_passive``) and
    ``site_jacobian`` (``mj_jacSite``, ``(6, nv)``: translation rows first).
    """

    def __init__(self, model, data) -> None:
        import mujoco

        self.mj, self.model, self.data = mujoco, model, data
        self._M = np.zeros((model.nv, model.nv))
        self._scratch = None

    def mass_matrix(self) -> np.ndarray:
        self.mj.mj_fullM(self.model, self.data, self._M)
        return self._M.copy()

    def bias(self) -> np.ndarray:
        return self.data.qfrc_bias.copy()

    def gravity(self) -> np.ndarray:
        """``g(q)`` at the current ``qpos``: the bias force of a scratch copy at zero velocity."""
        if self._scratch is None:
            self._scratch = self.mj.MjData(self.model)
        sd = self._scratch
        sd.qpos[:] = self.data.qpos
        sd.qvel[:] = 0.0
        self.mj.mj_kinematics(self.model, sd)  # kinematics only: no collision detection needed
        self.mj.mj_comPos(self.model, sd)
        out = np.zeros(self.model.nv)
        self.mj.mj_rne(self.model, sd, 0, out)
        return out

    def known_torque(self) -> np.ndarray:
        return self.data.qfrc_actuator + self.data.qfrc_passive

    def site_jacobian(self, site) -> np.ndarray:
        sid = site if isinstance(site, int) else self.mj.mj_name2id(self.model, self.mj.mjtObj.mjOBJ_SITE, site)
        if sid < 0:
            raise ValueError(f"unknown site {site!r}")
        jp = np.zeros((3, self.model.nv))
        jr = np.zeros((3, self.model.nv))
        self.mj.mj_jacSite(self.model, self.data, jp, jr, sid)
        return np.vstack([jp, jr])

    def update_position_terms(self) -> None:
        """Recompute kinematics and the inertia matrix at the current ``qpos`` (after ``mj_step``)."""
        self.mj.mj_kinematics(self.model, self.data)
        self.mj.mj_comPos(self.model, self.data)
        self.mj.mj_crb(self.model, self.data)


class MujocoMomentumObserver:
    """The momentum observer on a MuJoCo simulation, exact for its semi-implicit Euler step.

    Usage: ``obs.reset()`` after ``mj_forward``; then after every ``mj_step`` call ``obs.update()``,
    which returns the external joint-torque estimate (NumPy ``(nv,)``); ``obs.force(site)`` maps it
    to the Cartesian force on the robot at a site.  Contact and ``xfrc_applied`` forces are external;
    actuator and passive (spring/damper) forces are known.

    Args:
        model, data: ``MjModel`` / ``MjData``.
        gain: ``K_e`` (scalar or ``(nv,)``).
    """

    def __init__(self, model, data, gain) -> None:
        import warnings

        import mujoco

        self.dyn = MujocoDynamics(model, data)
        self.dt = float(model.opt.timestep)
        self.obs = MomentumObserver(torch.as_tensor(gain, dtype=torch.float64), self.dt)
        self._M_prev: Optional[np.ndarray] = None
        self._qvel_prev: Optional[np.ndarray] = None
        if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
            warnings.warn("MujocoMomentumObserver is exact only for the Euler integrator; with "
                          f"{mujoco.mjtIntegrator(model.opt.integrator).name} the estimate is first-order accurate",
                          RuntimeWarning, stacklevel=2)
        # Euler integrates joint damping implicitly unless the eulerdamp flag is disabled
        implicit = not (model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        self._damping = model.dof_damping.copy() if implicit else np.zeros(model.nv)

    def reset(self) -> None:
        M = self.dyn.mass_matrix()
        self._M_prev = M
        self._qvel_prev = self.dyn.data.qvel.copy()
        self.obs.reset(torch.as_tensor(M @ self.dyn.data.qvel, dtype=torch.float64))

    def update(self) -> np.ndarray:
        """Advance one ``mj_step``; returns ``r`` ``(nv,)``."""
        if self._M_prev is None:
            raise ValueError("call reset() (after mj_forward) before update()")
        bias = self.dyn.bias()  # C q' + g at the state just integrated (k - 1)
        qvel = self.dyn.data.qvel.copy()
        # actuator + passive torque applied over the step; the damping part acts at the new velocity
        tau_c = self.dyn.known_torque() - self._damping * (qvel - self._qvel_prev)
        self.dyn.update_position_terms()  # inertia at the new position
        M = self.dyn.mass_matrix()
        mdot_qd = (M - self._M_prev) @ qvel / self.dt  # M' q' by finite difference
        gamma = bias - mdot_qd  # Gamma = g - C^T q' = (C q' + g) - M' q'  (eq. 12)
        self._M_prev, self._qvel_prev = M, qvel
        r = self.obs.step(torch.as_tensor(M @ qvel), torch.as_tensor(gamma), torch.as_tensor(tau_c))
        return r.numpy().copy()

    def force(self, site, r: Optional[np.ndarray] = None, wrench: bool = False) -> np.ndarray:
        """Cartesian force on the robot at ``site`` from ``r`` (default the latest), ``(3,)``.

        ``wrench=True`` maps ``r`` through the full ``(6, nv)`` Jacobian and returns the wrench
        ``[f, m]`` ``(6,)`` about the site: use it when contacts can be off the site (a flat tool
        pressed off-centre), where a force-only fit would explain the moment by a wrong force.
        """
        r = self.obs.r.numpy() if r is None else r
        J = self.dyn.site_jacobian(site)
        return contact_force(torch.as_tensor(r), torch.as_tensor(J if wrench else J[:3])).numpy()


def _kalman_check(z: Tensor, q, r, x0, p0) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    z = torch.as_tensor(z)
    if not z.is_floating_point():
        z = z.to(torch.get_default_dtype())
    if z.dim() < 2 or z.shape[-2] < 1:
        raise ValueError(f"z must be (..., T, C) with T >= 1; given {tuple(z.shape)}")
    if not (p0 > 0 and math.isfinite(p0)):
        raise ValueError(f"p0 must be finite and > 0; given {p0}")
    x0 = torch.as_tensor(x0, dtype=z.dtype, device=z.device)
    if not bool(torch.isfinite(x0).all()):
        raise ValueError("x0 contains NaN or inf")
    try:
        x0 = x0.expand(z[..., 0, :].shape)
    except RuntimeError:
        raise ValueError(f"x0 must broadcast to {tuple(z[..., 0, :].shape)}; given {tuple(x0.shape)}") from None
    _finite(z, "z")
    q = torch.as_tensor(q, dtype=z.dtype, device=z.device)
    r = torch.as_tensor(r, dtype=z.dtype, device=z.device)
    if not bool(torch.isfinite(q).all()) or bool((q < 0).any()):
        raise ValueError("process variance q must be finite and >= 0")
    if not bool(torch.isfinite(r).all()) or not bool((r > 0).all()):
        raise ValueError("measurement variance r must be finite and > 0")
    return z, q, r, x0


def kalman_filter(z: Tensor, q, r, x0=0.0, p0: float = 1e6) -> Tuple[Tensor, Tensor]:
    """Causal Kalman filter of noisy channels (paper 002 eqs. 17-18, discrete, ``h = 1``).

    Model per channel: ``theta_k = theta_{k-1} + w_k``, ``w ~ N(0, q)``; ``z_k = theta_k + v_k``,
    ``v ~ N(0, r)``.  Initialised with ``theta_0 = x0``, ``P_0 = p0`` (the paper's ``delta I``).

    Args:
        z: measurements ``(..., T, C)``; q, r: scalars or ``(C,)``.

    Returns:
        ``(estimates (..., T, C), variances (..., T, C))``.
    """
    z, q, r, x = _kalman_check(z, q, r, x0, p0)
    P = torch.full_like(z[..., 0, :], float(p0))
    xs, Ps = [], []
    for k in range(z.shape[-2]):  # sequential in time, batched over channels
        P = P + q  # predict
        K = P / (P + r)  # gain K = P h^T R^-1 with h = 1, written in its stable form
        x = x + K * (z[..., k, :] - x)
        P = (1.0 - K) * P
        xs.append(x)
        Ps.append(P)
    return torch.stack(xs, -2), torch.stack(Ps, -2)


def kalman_smooth(z: Tensor, q, r, x0=0.0, p0: float = 1e6) -> Tuple[Tensor, Tensor]:
    """Rauch-Tung-Striebel smoother on top of :func:`kalman_filter` (offline smoothing of a recorded force).

    Returns ``(smoothed (..., T, C), variances (..., T, C))``.
    """
    xf, Pf = kalman_filter(z, q, r, x0, p0)
    q = torch.as_tensor(q, dtype=xf.dtype, device=xf.device)
    xs, Ps = [xf[..., -1, :]], [Pf[..., -1, :]]
    for k in range(xf.shape[-2] - 2, -1, -1):
        Pp = Pf[..., k, :] + q  # predicted variance of step k + 1
        C = Pf[..., k, :] / Pp
        xs.append(xf[..., k, :] + C * (xs[-1] - xf[..., k, :]))
        Ps.append(Pf[..., k, :] + C**2 * (Ps[-1] - Pp))
    return torch.stack(xs[::-1], -2), torch.stack(Ps[::-1], -2)
