"""Interaction ProMPs, their mixture, and speed (phase) estimation (paper 001).

An Interaction ProMP is one Gaussian over the stacked weights ``w = [w_o, w_c]`` of an *observed*
agent (e.g. a human wrist, ``n_observed`` DoFs, ``N_o`` bases) and a *controlled* agent (robot
joints, ``n_controlled`` DoFs, ``N_c`` bases); each block is DoF-major as in :class:`ProMP`.
Observing the human at some phases gives ``p(w | D)`` in closed form (paper 001 eq. 3), hence the
robot's trajectory and the rest of the human's.

:class:`MixtureInteractionProMP` puts a :class:`~torchprim.mixture.GaussianMixture` over ``w``
(eqs. 4-8); prediction picks the most probable component ``k* = argmax_k p(k | D)`` with
``p(k | D) ∝ pi_k N(y; H mu_k, H Sigma_k H^T + R)`` (eqs. 9-11).

:func:`estimate_speed` handles unknown execution speed: ``z = alpha t`` with ``alpha_i = 1 / T_i``
per demo (eq. 12; ``T_i`` the duration), ``p(alpha)`` Gaussian, samples ``alpha_j`` weighted by
``p(D | alpha_j)`` (eq. 14) and moment-matched predictions (eqs. 15-16), all samples in one call.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn
from torch.distributions import MultivariateNormal

from . import gaussian as G
from ._state import BatchedState
from .mixture import GaussianMixture, ModelSelection, select_n_components
from .promp import ProMP, _check_broadcast, _pad_demos

__all__ = [
    "InteractionProMP",
    "MixtureInteractionProMP",
    "MixturePrediction",
    "SpeedEstimate",
    "estimate_speed",
]

AGENTS = ("observed", "controlled")


class InteractionProMP(BatchedState):
    """One ProMP over an observed and a controlled agent (paper 001 eq. 3).

    Args:
        n_observed, n_controlled: DoFs of the two agents.
        n_basis: bases of the observed agent; n_basis_controlled: of the controlled one (default the same).
        width, margin: basis settings (shared).
        ridge: per-demo least-squares ridge.
        cov_reg: added to the diagonal of the weight covariance (see :class:`ProMP`).

    State (buffers): ``mean (..., W)``, ``scale_tril (..., W, W)`` with
    ``W = n_observed N_o + n_controlled N_c`` (observed block first), ``noise_var (..., n_o + n_c)``,
    and from a fit with ``dt``: ``alpha_mean``, ``alpha_std`` (phase speed ``1 / duration``).
    """

    _batched_buffers = ("mean", "scale_tril", "noise_var")

    def __init__(self, n_observed: int, n_controlled: int, n_basis: int, n_basis_controlled: Optional[int] = None, *,
                 width: Optional[float] = None, margin: float = 0.0, ridge: float = 1e-6, cov_reg: float = 1e-6,
                 dtype: Optional[torch.dtype] = None) -> None:
        super().__init__()
        n_basis_controlled = n_basis if n_basis_controlled is None else n_basis_controlled
        self.observed = ProMP(n_observed, n_basis, width=width, margin=margin, ridge=ridge, cov_reg=cov_reg, dtype=dtype)
        self.controlled = ProMP(n_controlled, n_basis_controlled, ridge=ridge, cov_reg=cov_reg, dtype=dtype,
                                margin=margin, width=None if n_basis_controlled != n_basis else width)
        self.cov_reg = float(cov_reg)
        dtype = dtype or torch.get_default_dtype()
        W = self.n_weights
        self.register_buffer("mean", torch.zeros(W, dtype=dtype))
        self.register_buffer("scale_tril", torch.eye(W, dtype=dtype))
        self.register_buffer("noise_var", torch.full((n_observed + n_controlled,), 1e-6, dtype=dtype))
        # p(alpha) is unknown (NaN) until a fit with dt
        self.register_buffer("alpha_mean", torch.full((), float("nan"), dtype=dtype))
        self.register_buffer("alpha_std", torch.full((), float("nan"), dtype=dtype))

    # ------------------------------------------------------------------ sizes and state

    @property
    def n_observed_weights(self) -> int:
        return self.observed.n_weights

    @property
    def n_weights(self) -> int:
        return self.observed.n_weights + self.controlled.n_weights

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.mean.shape[:-1], self.scale_tril.shape[:-2])

    @property
    def covariance(self) -> Tensor:
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)


    def _derived(self, mean: Tensor, scale_tril: Tensor) -> "InteractionProMP":
        p = type(self).__new__(type(self))
        nn.Module.__init__(p)
        p.observed, p.controlled, p.cov_reg = self.observed, self.controlled, self.cov_reg
        for name, value in (("mean", mean), ("scale_tril", scale_tril), ("noise_var", self.noise_var),
                            ("alpha_mean", self.alpha_mean), ("alpha_std", self.alpha_std)):
            p.register_buffer(name, value)
        return p

    def agent(self, name: str) -> ProMP:
        """The weight distribution of one agent as a :class:`ProMP` (``"observed"`` / ``"controlled"``)."""
        if name not in AGENTS:
            raise ValueError(f"agent must be one of {AGENTS}; given {name!r}")
        no = self.n_observed_weights
        sl = slice(0, no) if name == "observed" else slice(no, self.n_weights)
        base = self.observed if name == "observed" else self.controlled
        d = self.observed.n_dof
        nv = self.noise_var[..., :d] if name == "observed" else self.noise_var[..., d:]
        cov = self.covariance[..., sl, sl]
        p = base._derived(self.mean[..., sl], G.psd_safe_cholesky(cov, name=f"{name} weight covariance"))
        p.noise_var = nv
        return p

    # ------------------------------------------------------------------ learning

    def demo_weights(self, observed, controlled) -> Tensor:
        """Stacked per-demo weights ``(B, W)`` (observed block first) from paired demos.

        ``observed``: ``(B, T, n_o)`` or a list of ``(T_i, n_o)``; ``controlled`` likewise with the
        same lengths (recorded together).
        """
        wo, _ = self.observed._least_squares(observed, None, None)
        wc, _ = self.controlled._least_squares(controlled, None, None)
        if wo.shape[0] != wc.shape[0]:
            raise ValueError(f"need as many observed as controlled demos; given {wo.shape[0]} and {wc.shape[0]}")
        return torch.cat([wo, wc.to(wo)], -1)

    def fit(self, observed, controlled, dt: Optional[float] = None) -> "InteractionProMP":
        """Fit the joint weight Gaussian from paired demos; returns ``self``.

        With ``dt`` the demos' phase speeds ``alpha_i = 1 / ((T_i - 1) dt)`` give ``p(alpha)``
        (paper 001 eq. 12) for :func:`estimate_speed`.
        """
        _, _, lo = _pad_demos(observed, self.observed.n_dof, "observed")
        _, _, lc = _pad_demos(controlled, self.controlled.n_dof, "controlled")
        if lo.shape != lc.shape or not torch.equal(lo, lc.to(lo.device)):
            raise ValueError(f"observed and controlled demos must pair up with equal lengths; given {lo.tolist()} and {lc.tolist()}")
        with torch.no_grad():
            wo, nvo = self.observed._least_squares(observed, None, None)
            wc, nvc = self.controlled._least_squares(controlled, None, None)
            W = torch.cat([wo, wc.to(wo)], -1)  # (B, W)
            b = W.shape[0]
            if b < 2:
                raise ValueError(f"fit needs >= 2 demonstrations; given {b}")
            if self.cov_reg == 0 and b <= self.n_weights:
                raise ValueError(f"a full covariance of {self.n_weights} weights without regularisation needs >= "
                                 f"{self.n_weights + 1} demonstrations; given {b}. Set cov_reg > 0.")
            mean = W.mean(0)
            Wc = W - mean
            cov = Wc.T @ Wc / (b - 1) + self.cov_reg * torch.eye(W.shape[1], dtype=W.dtype, device=W.device)
            floor = torch.finfo(W.dtype).eps
            self.mean, self.scale_tril = mean, G.psd_safe_cholesky(cov, name="weight covariance")
            self.noise_var = torch.cat([nvo, nvc.to(nvo)]).clamp_min(floor)
            if dt is not None:
                if not (dt > 0 and math.isfinite(dt)):
                    raise ValueError(f"dt must be finite and > 0; given {dt}")
                alpha = 1.0 / ((lo.to(W.dtype) - 1.0) * dt)  # (B,) paper 001 eq. 12 with Z = 1
                self.alpha_mean = alpha.mean()
                self.alpha_std = alpha.std() if b > 1 else torch.zeros((), dtype=W.dtype)
        return self

    # ------------------------------------------------------------------ conditioning

    def observation_matrix(self, z_obs: Tensor, dofs=None) -> Tensor:
        """``H (..., T_obs*C, W)``: the observed agent's features, zero on the controlled weights."""
        Ho = self.observed.features(z_obs, dofs)  # (..., m, W_o)
        pad = torch.zeros(Ho.shape[:-1] + (self.controlled.n_weights,), dtype=Ho.dtype, device=Ho.device)
        return torch.cat([Ho, pad], -1)

    def _obs(self, z_obs, observed, noise, dofs):
        d = self.observed._check_dofs(dofs)
        y = torch.as_tensor(observed, dtype=self.mean.dtype, device=self.mean.device)
        if y.dim() < 2 or y.shape[-1] != d.numel():
            raise ValueError(f"observed must be (..., T_obs, {d.numel()}) for dofs {d.tolist()}; given {tuple(y.shape)}")
        z = torch.as_tensor(z_obs, dtype=self.mean.dtype, device=self.mean.device)
        if z.dim() < 1 or z.shape[-1] != y.shape[-2]:
            raise ValueError(f"z_obs must be (..., {y.shape[-2]}) to match observed; given {tuple(z.shape)}")
        batch = _check_broadcast(self.batch_shape, y.shape[:-2], "observed (..., T_obs, C)")
        _check_broadcast(batch, z.shape[:-1], "z_obs (..., T_obs)")
        H = self.observation_matrix(z, d)  # (..., m, W)
        nz = torch.as_tensor(noise, dtype=self.mean.dtype, device=self.mean.device)
        try:
            nz = nz.expand(nz.shape[:-2] + y.shape[-2:]) if nz.dim() >= 2 else nz.expand(y.shape[-2:])
        except RuntimeError:
            raise ValueError(f"noise must be a scalar, ({d.numel()},) or broadcastable to (..., {y.shape[-2]}, {d.numel()}); "
                             f"given {tuple(nz.shape)}") from None
        return H, y.flatten(-2), nz.flatten(-2)

    def condition_with_evidence(self, z_obs, observed, noise=1e-4, dofs=None) -> Tuple["InteractionProMP", Tensor]:
        """Posterior InteractionProMP and ``log p(D)`` ``(...)`` (the evidence used by mixtures and speed)."""
        H, y, nz = self._obs(z_obs, observed, noise, dofs)
        mean, cov, log_ev = G.condition_with_evidence(self.mean, self.covariance, y, H=H, noise=nz)
        return self._derived(mean, G.psd_safe_cholesky(cov, name="posterior weight covariance")), log_ev

    def condition(self, z_obs: Tensor, observed: Tensor, noise=1e-4, dofs=None) -> "InteractionProMP":
        """``p(w | D)`` from observations of the observed agent only (paper 001 eq. 3).

        Args:
            z_obs: phases ``(T_obs,)`` or ``(..., T_obs)`` -- any subset of time steps.
            observed: ``(..., T_obs, C)`` observed-agent values at ``dofs`` (default all).
            noise: observation variance ``> 0`` (scalar, ``(C,)`` or ``(..., T_obs, C)``).

        Returns:
            An :class:`InteractionProMP` with ``batch_shape`` from the observations; read it out
            with :meth:`marginal` / :meth:`mean_trajectory` per agent.
        """
        return self.condition_with_evidence(z_obs, observed, noise, dofs)[0]

    def marginal(self, z: Tensor, agent: str = "controlled", **kwargs) -> MultivariateNormal:
        """Per-step marginals of one agent: batch ``batch_shape + (T,)``, event ``(C,)`` (see :meth:`ProMP.marginal`)."""
        return self.agent(agent).marginal(z, **kwargs)

    def mean_trajectory(self, z: Tensor, agent: str = "controlled", **kwargs) -> Tensor:
        """Mean trajectory of one agent ``(..., T, C)``."""
        return self.agent(agent).mean_trajectory(z, **kwargs)

    def predict(self, z_obs: Tensor, observed: Tensor, z: Tensor, noise=1e-4, dofs=None
                ) -> Tuple[MultivariateNormal, MultivariateNormal]:
        """Condition on the observed agent and read both agents out at phases ``z``.

        Returns ``(observed_agent, controlled_agent)`` per-step ``MultivariateNormal``s: the
        prediction of the rest of the human motion and the robot's response.
        """
        post = self.condition(z_obs, observed, noise, dofs)
        return post.marginal(z, "observed"), post.marginal(z, "controlled")


# ----------------------------------------------------------------------------------------------
# Mixture of Interaction ProMPs
# ----------------------------------------------------------------------------------------------


class MixturePrediction(NamedTuple):
    """Result of :meth:`MixtureInteractionProMP.predict`.

    ``responsibilities (..., K)``: ``p(k | D)``; ``best (...)``: ``k*``; ``components``: the
    conditioned components as an :class:`InteractionProMP` with batch ``(..., K)`` (its covariance
    factor is shared across observation sets); ``log_evidence (..., K)``: ``log p(D | k)``.
    """

    responsibilities: Tensor
    best: Tensor
    components: InteractionProMP
    log_evidence: Tensor

    def chosen(self) -> InteractionProMP:
        """The conditioned ``k*`` component, batch ``(...)`` (materialises one covariance factor per set)."""
        comps = self.components
        idx = self.best[..., None, None]
        mean = torch.take_along_dim(comps.mean, idx, dim=-2).squeeze(-2)  # (..., W)
        L = comps.scale_tril  # (K, W, W) when shared, else (..., K, W, W)
        tril = L[self.best] if L.dim() == 3 else torch.take_along_dim(L, idx[..., None], dim=-3).squeeze(-3)
        return comps._derived(mean, tril)

    def chosen_mean_trajectory(self, z: Tensor, agent: str = "controlled") -> Tensor:
        """Mean trajectory of the ``k*`` component ``(..., T, C)`` without materialising covariances."""
        m = self.components.mean_trajectory(z, agent)  # (..., K, T, C)
        return torch.take_along_dim(m, self.best[..., None, None, None], dim=-3).squeeze(-3)

    def mixture_marginal(self, z: Tensor, agent: str = "controlled") -> MultivariateNormal:
        """The full posterior mixture read out at ``z``, moment-matched per step (``batch (..., T)``)."""
        m = self.components.marginal(z, agent)  # batch (..., K, T)
        w = self.responsibilities.unsqueeze(-1).expand(m.mean.shape[:-1]).movedim(-2, -1)  # (..., T, K)
        mean, cov = G.moment_match(w, m.mean.movedim(-3, -2), m.covariance_matrix.movedim(-4, -3))
        return G.to_mvn(mean, cov)


class MixtureInteractionProMP(nn.Module):
    """A Gaussian mixture over stacked interaction weights (paper 001 eqs. 4-11).

    Args:
        n_components: ``K``.
        n_observed, n_controlled, n_basis, n_basis_controlled, width, margin, ridge: as
            :class:`InteractionProMP` (the per-demo weights come from one).
        reg_covar: regulariser of each component covariance, *relative* to the mean variance of the
            demo weights (weight spaces of 300+ dimensions with a few dozen demos need it).  It also
            sets how strongly a held-out demo off the span of its cluster is penalised, so the
            leave-one-out choice of ``K`` depends on it (too small a value favours ``K = 1``).
        gmm_kwargs: passed to :class:`~torchprim.mixture.GaussianMixture` (n_init, max_iter, tol, ...).

    ``components`` is an :class:`InteractionProMP` with batch ``(K,)``; ``gmm`` the fitted mixture.
    """

    def __init__(self, n_components: int, n_observed: int, n_controlled: int, n_basis: int,
                 n_basis_controlled: Optional[int] = None, *, width: Optional[float] = None, margin: float = 0.0,
                 ridge: float = 1e-6, reg_covar: float = 0.05, dtype: Optional[torch.dtype] = None, **gmm_kwargs) -> None:
        super().__init__()
        if not (reg_covar > 0 and math.isfinite(reg_covar)):
            raise ValueError(f"reg_covar must be finite and > 0; given {reg_covar}")
        self.base = InteractionProMP(n_observed, n_controlled, n_basis, n_basis_controlled, width=width, margin=margin,
                                     ridge=ridge, cov_reg=1e-6, dtype=dtype)
        self.n_components, self.reg_covar, self.gmm_kwargs = int(n_components), float(reg_covar), gmm_kwargs
        self.gmm = GaussianMixture(self.n_components, self.base.n_weights, dtype=dtype, **gmm_kwargs)
        self.selection: Optional[ModelSelection] = None

    @property
    def components(self) -> InteractionProMP:
        """The components as a batch ``(K,)`` of InteractionProMPs."""
        return self.base._derived(self.gmm.means, self.gmm.scale_tril)

    def fit(self, observed, controlled, dt: Optional[float] = None, *, n_components=None, criterion: str = "loo",
            generator: Optional[torch.Generator] = None) -> "MixtureInteractionProMP":
        """EM with k-means++ initialisation on unlabeled demos; returns ``self``.

        Args:
            n_components: ``None`` (keep ``K``), or candidates (e.g. ``range(1, 6)``) to choose from by
                ``criterion`` = ``"loo"`` (leave-one-out log-likelihood, paper 001) or ``"bic"`` / ``"aic"``;
                the choice is kept in :attr:`selection`.
        """
        with torch.no_grad():
            self.base.fit(observed, controlled, dt)  # noise, alpha statistics (its Gaussian is the K = 1 model)
            W = self.base.demo_weights(observed, controlled)  # (B, W)
            reg = self.reg_covar * float(W.var(0).mean().clamp_min(torch.finfo(W.dtype).tiny))
            if n_components is not None:
                cands = [int(c) for c in n_components]
                self.selection = select_n_components(W, cands, criterion, generator=generator, reg_covar=reg,
                                                     **self.gmm_kwargs)
                self.n_components = int(self.selection.best)
            self.gmm = GaussianMixture(self.n_components, W.shape[-1], dtype=W.dtype, reg_covar=reg, **self.gmm_kwargs)
            self.gmm.fit(W, generator=generator)
        return self

    def cluster_posterior(self, z_obs, observed, noise=1e-4, dofs=None) -> Tuple[Tensor, Tensor]:
        """``(p(k | D) (..., K), log p(D | k) (..., K))`` with the closed-form evidence (eqs. 9-10)."""
        pred = self.predict(z_obs, observed, noise, dofs)
        return pred.responsibilities, pred.log_evidence

    def predict(self, z_obs, observed, noise=1e-4, dofs=None) -> MixturePrediction:
        """Cluster posterior, the conditioned ``k*`` component, and all conditioned components.

        ``observed (..., T_obs, C)``; everything is batched over the leading dims (one call).
        """
        comps = self.components
        y = torch.as_tensor(observed, dtype=comps.mean.dtype)
        zz = torch.as_tensor(z_obs, dtype=comps.mean.dtype)
        post, log_ev = comps.condition_with_evidence(zz.unsqueeze(-2) if zz.dim() > 1 else zz, y.unsqueeze(-3), noise, dofs)
        log_post = log_ev + self.gmm.weights.clamp_min(torch.finfo(log_ev.dtype).tiny).log()  # (..., K)
        resp = G.softmax(log_post)
        return MixturePrediction(resp, resp.argmax(-1), post, log_ev)


# ----------------------------------------------------------------------------------------------
# Speed estimation
# ----------------------------------------------------------------------------------------------


class SpeedEstimate(NamedTuple):
    """Result of :func:`estimate_speed`.

    ``alphas (J,)`` the samples, ``weights (..., J)`` their posterior ``p(alpha_j | D)``,
    ``alpha_mean (...)`` / ``alpha_std (...)`` the posterior moments, ``duration (...)`` the implied
    total duration ``1 / alpha``, ``remaining (...)`` the time left after the last observation,
    ``observed`` / ``controlled``: moment-matched per-step predictions at the query times
    (``MultivariateNormal`` with batch ``(..., T_query)``).
    """

    alphas: Tensor
    weights: Tensor
    alpha_mean: Tensor
    alpha_std: Tensor
    duration: Tensor
    remaining: Tensor
    observed: MultivariateNormal
    controlled: MultivariateNormal


def estimate_speed(
    model: InteractionProMP,
    t_obs: Tensor,
    observed: Tensor,
    t_query: Tensor,
    *,
    n_samples: int = 15,
    noise=1e-4,
    dofs=None,
    alpha_mean: Optional[float] = None,
    alpha_std: Optional[float] = None,
    generator: Optional[torch.Generator] = None,
) -> SpeedEstimate:
    """Phase-speed posterior and speed-aware prediction from the start of a movement (paper 001 eqs. 12-16).

    ``alpha_j`` are drawn from ``p(alpha) = N(alpha_mean, alpha_std^2)`` (by default the model's,
    from the demos' durations): deterministic quantiles, or random draws with ``generator``.  Each
    is weighted by the closed-form evidence ``p(D | alpha_j)`` of the observations at phases
    ``z = alpha_j t_obs`` (eq. 14; the prior is the sampling distribution, so the weights are the
    normalised evidences), and the predictions at ``z = alpha_j t_query`` (clamped to 1 after the
    movement ends) are moment-matched (eqs. 15-16).  All samples go through one batched call.

    Args:
        model: a fitted :class:`InteractionProMP`.
        t_obs: observation times ``(T_obs,)`` (seconds from the movement's start).
        observed: ``(..., T_obs, C)`` observed-agent values.
        t_query: prediction times ``(T,)``.

    Returns:
        :class:`SpeedEstimate`.
    """
    dtype, device = model.mean.dtype, model.mean.device
    am = float(model.alpha_mean) if alpha_mean is None else float(alpha_mean)
    sd = float(model.alpha_std) if alpha_std is None else float(alpha_std)
    if not (am > 0 and math.isfinite(am)) or not (sd >= 0 and math.isfinite(sd)):
        raise ValueError(f"p(alpha) needs alpha_mean > 0 and alpha_std >= 0; given {am}, {sd} (fit with dt, or pass them)")
    if not isinstance(n_samples, int) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive int; given {n_samples!r}")
    if generator is None:
        u = (torch.arange(n_samples, dtype=dtype, device=device) + 0.5) / n_samples
        eps = math.sqrt(2.0) * torch.erfinv(2 * u - 1)  # standard-normal quantiles
    else:
        eps = torch.randn(n_samples, generator=generator, dtype=dtype).to(device)
    alphas = (am + sd * eps).clamp_min(1e-3 * am)  # (J,)
    t_obs = torch.as_tensor(t_obs, dtype=dtype, device=device)
    t_query = torch.as_tensor(t_query, dtype=dtype, device=device)
    if t_obs.dim() != 1 or t_query.dim() != 1 or not bool((t_obs >= 0).all()):
        raise ValueError(f"t_obs and t_query must be 1-D times >= 0; given {tuple(t_obs.shape)}, {tuple(t_query.shape)}")
    y = torch.as_tensor(observed, dtype=dtype, device=device)
    z_obs = (alphas[:, None] * t_obs).clamp(0.0, 1.0)  # (J, T_obs)  z = alpha t (eq. 12)
    post, log_ev = model.condition_with_evidence(z_obs, y.unsqueeze(-3), noise, dofs)  # batch (..., J)
    w = G.softmax(log_ev)  # (..., J) p(alpha_j | D), eq. 14
    a_mean = (w * alphas).sum(-1)
    a_std = (w * (alphas - a_mean.unsqueeze(-1)) ** 2).sum(-1).clamp_min(0.0).sqrt()
    z_q = (alphas[:, None] * t_query).clamp(0.0, 1.0)  # (J, T)

    def matched(agent: str) -> MultivariateNormal:
        m = post.marginal(z_q, agent)  # batch (..., J, T)
        ww = w.unsqueeze(-1).expand(m.mean.shape[:-1]).movedim(-2, -1)  # (..., T, J)
        mean, cov = G.moment_match(ww, m.mean.movedim(-3, -2), m.covariance_matrix.movedim(-4, -3))  # eqs. 15-16
        return G.to_mvn(mean, cov)

    duration = 1.0 / a_mean
    remaining = (duration - t_obs[-1]).clamp_min(0.0)
    return SpeedEstimate(alphas, w, a_mean, a_std, duration, remaining, matched("observed"), matched("controlled"))
