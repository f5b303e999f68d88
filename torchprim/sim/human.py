"""A simulated human partner: minimum-jerk reaching with trial-to-trial variability, acting on the
robot through a spring-damper between the hand's *intended* position and the contact point.

The intent trajectory is a minimum-jerk reach (Flash & Hogan) from the start to a target, with a
lateral via-point detour (path variability) and a duration drawn around a nominal one (speed
variability); the target itself is jittered per trial.  The force the hand applies is
``F = K (x_intent(t) - x_contact) + D (xd_intent(t) - xd_contact)`` (clipped to ``max_force``),
so it points where the human wants to go -- the premise of paper 004 -- and vanishes when the
robot follows.  Optional perturbations add force pulses.  All randomness comes from a seeded
``numpy.random.Generator``.

With ``correction_time`` the user also corrects by sight: a steady error (a robot that sags
because its gravity compensation has model errors, a drag the spring alone would leave) shifts
the hand's set point by ``b`` with ``b' = (x_intent - x_contact) / correction_time``, so the force
is ``K (x_intent + b - x_contact) + D (...)`` and the contact point converges to the intent at
rest.  The user corrects while their intent is (nearly) still -- the intent's speed at most
``correction_speed`` -- and keeps the correction while moving: integrating the lag of a fast
movement would wind up and overshoot at its end, which a person watching the handle does not
do.  ``|b|`` is held to ``max_force / K``, the correction the clipped force can express.  The
correction belongs to one reach: it restarts when a different :class:`Reach` is passed or time
goes back.  It makes :meth:`HumanPartner.force` stateful: call it once per physics step, in time
order, with the same ``Reach`` object throughout a movement.  For a contact point of apparent
mass ``m`` with robot damping ``d`` the corrected hold is stable for ``m < (D + d) correction_time``
(Routh-Hurwitz on ``m x^(3) + (D + d) x^(2) + K x^(1) + (K / T_c) x = 0``): 6 kg for the default
``D = 30`` N s/m and ``T_c = 0.2`` s without robot damping.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Optional, Sequence

import numpy as np

__all__ = ["minimum_jerk", "HumanPartner", "Reach"]


def minimum_jerk(t: np.ndarray, duration: float) -> tuple:
    """Position fraction, velocity and acceleration of a minimum-jerk profile: ``s(t) in [0, 1]``."""
    if not duration > 0:
        raise ValueError(f"duration must be > 0; given {duration}")
    u = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    sd = (30 * u**2 - 60 * u**3 + 30 * u**4) / duration
    sdd = (60 * u - 180 * u**2 + 120 * u**3) / duration**2
    inside = (np.asarray(t) >= 0) & (np.asarray(t) <= duration)
    return s, np.where(inside, sd, 0.0), np.where(inside, sdd, 0.0)


@dataclasses.dataclass(frozen=True)
class Reach:
    """One sampled reach: ``start``, ``target`` (3,), ``duration`` s, lateral ``detour`` (3,) at mid-way."""

    start: np.ndarray
    target: np.ndarray
    duration: float
    detour: np.ndarray

    def intent(self, t):
        """Intended hand position and velocity at times ``t`` (scalar or ``(T,)``): ``(..., 3)`` each."""
        t = np.asarray(t, dtype=float)
        s, sd, _ = minimum_jerk(t, self.duration)
        bump = np.sin(np.pi * np.clip(t / self.duration, 0, 1)) ** 2  # 0 at both ends
        dbump = np.where((t >= 0) & (t <= self.duration),
                         np.pi / self.duration * np.sin(2 * np.pi * np.clip(t / self.duration, 0, 1)), 0.0)
        x = self.start + s[..., None] * (self.target - self.start) + bump[..., None] * self.detour
        xd = sd[..., None] * (self.target - self.start) + dbump[..., None] * self.detour
        return x, xd


class HumanPartner:
    """Samples reaches and computes the force the hand applies to a contact point.

    Args:
        stiffness: the arm's spring-damper stiffness ``K`` (N/m) towards the intent.
        damping: its damping ``D`` (N s/m).
        duration: nominal reach duration (s); duration_std: its relative spread (speed variability).
        target_std: target jitter (m); detour_std: lateral via-point spread (m).
        max_force: clip of the applied force (N).
        correction_time: time constant (s, > 0) of the visual correction of steady errors; ``None``
            (default): no correction, the pure spring-damper.
        correction_speed: the intent's speed (m/s, >= 0) up to which the user corrects.
        rng: ``numpy.random.Generator`` (seed it for repeatable trials).
    """

    def __init__(self, *, stiffness: float = 300.0, damping: float = 30.0, duration: float = 1.5,
                 duration_std: float = 0.1, target_std: float = 0.01, detour_std: float = 0.02,
                 max_force: float = 40.0, correction_time: Optional[float] = None, correction_speed: float = 0.02,
                 rng: Optional[np.random.Generator] = None) -> None:
        for name, v in (("stiffness", stiffness), ("damping", damping), ("duration", duration), ("max_force", max_force)):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and > 0; given {v}")
        for name, v in (("duration_std", duration_std), ("target_std", target_std), ("detour_std", detour_std)):
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and >= 0; given {v}")
        self.K, self.D, self.duration = float(stiffness), float(damping), float(duration)
        self.duration_std, self.target_std, self.detour_std = duration_std, target_std, detour_std
        if correction_time is not None and (isinstance(correction_time, bool) or not isinstance(correction_time, numbers.Real)
                                            or not (correction_time > 0 and math.isfinite(correction_time))):
            raise ValueError(f"correction_time must be None or a finite number > 0 (s); given {correction_time!r}")
        if isinstance(correction_speed, bool) or not isinstance(correction_speed, numbers.Real) or not (
                correction_speed >= 0 and math.isfinite(correction_speed)):
            raise ValueError(f"correction_speed must be a finite number >= 0 (m/s); given {correction_speed!r}")
        self.max_force = float(max_force)
        self.correction_speed = float(correction_speed)
        self.correction_time = None if correction_time is None else float(correction_time)
        self._corr = None  # (reach, last t, set-point shift b (3,)) of the visual correction
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def sample_reach(self, start: Sequence[float], target: Sequence[float]) -> Reach:
        """A reach with jittered target, duration and a lateral detour (perpendicular to the motion)."""
        start, target = np.asarray(start, float), np.asarray(target, float)
        if start.shape != (3,) or target.shape != (3,):
            raise ValueError(f"start and target must be (3,); given {start.shape}, {target.shape}")
        tgt = target + self.target_std * self.rng.standard_normal(3)
        dur = self.duration * float(np.exp(self.duration_std * self.rng.standard_normal()))
        d = tgt - start
        n = d / max(np.linalg.norm(d), 1e-9)
        lateral = self.rng.standard_normal(3)
        lateral -= lateral.dot(n) * n  # perpendicular to the reach
        return Reach(start, tgt, dur, self.detour_std * lateral)

    def force(self, reach: Reach, t: float, x: np.ndarray, xd: np.ndarray, perturbation: Optional[np.ndarray] = None) -> np.ndarray:
        """Force ``(3,)`` the hand applies at the contact point ``x`` moving at ``xd``, at time ``t``.

        With ``correction_time`` this updates the visual correction from the previous call's time to
        ``t`` (see the module docstring): call it once per step, in time order."""
        xi, xdi = reach.intent(t)
        e = xi - np.asarray(x, float)  # (3,) position error towards the intent
        if self.correction_time is not None:
            t = float(t)
            if self._corr is None or self._corr[0] is not reach or t < self._corr[1]:
                self._corr = (reach, t, np.zeros(3))  # a new reach (or a replay): no correction yet
            _, t_last, b = self._corr
            if float(np.linalg.norm(xdi)) <= self.correction_speed:  # corrects while still, keeps it while moving
                b = b + (t - t_last) / self.correction_time * e  # explicit Euler of b' = e / T_c
            nb, cap = float(np.linalg.norm(b)), self.max_force / self.K
            b = b * (cap / nb) if nb > cap else b  # anti-windup: no more than the clipped force can push
            self._corr = (reach, t, b)
            e = e + b
        f = self.K * e + self.D * (xdi - np.asarray(xd))
        if perturbation is not None:
            f = f + np.asarray(perturbation)
        n = np.linalg.norm(f)
        return f * (self.max_force / n) if n > self.max_force else f
