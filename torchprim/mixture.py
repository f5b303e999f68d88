"""Gaussian mixtures: batched, differentiable EM with k-means++ initialisation, model selection, GMR.

EM (paper 001 eqs. 4-8) is written as plain torch ops over leading batch dims, so

* many independent mixtures are fitted in one call: data ``(..., n, D)`` gives parameters
  ``(..., K, D)``; restarts are folded into the same batch, never a Python loop over members;
* responsibilities are computed in log space (log-sum-exp), so 300-dimensional data does not
  underflow;
* with ``fit(..., differentiable=True)`` every E and M step stays on the autograd tape: a loss on
  the fitted weights / means / covariances back-propagates through the unrolled iterations to the
  data (and to the sample weights).  Fix the number of steps with ``tol=0, max_iter=n`` for a
  smooth unrolled map; the k-means++ seeding picks data points, so it contributes gradients only
  through the chosen points.

Layout: component dimension ``K`` is the last batch dim of the parameters (``weights (..., K)``,
``means (..., K, D)``, ``covariances (..., K, D, D)``) as in ``torch.distributions.MixtureSameFamily``.
Responsibilities returned to users are ``(..., n, K)``.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, Dict, NamedTuple, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

from . import gaussian as G
from ._state import BatchedState

__all__ = [
    # the model
    "GaussianMixture",
    "EMResult",
    "GMR",
    # building blocks (pure functions, shared with TP-GMM)
    "component_log_prob",
    "kmeans_plusplus",
    "kmeans",
    "m_step",
    "run_em",
    "time_bins",
    # model selection
    "select_n_components",
    "ModelSelection",
]

COVARIANCE_TYPES = ("full", "diag")


class EMResult(NamedTuple):
    """What EM reports, per batch member.

    ``n_iter (...)`` EM iterations run, ``converged (...)`` whether the change of the mean
    log-likelihood per sample fell below ``tol``, ``log_likelihood (...)`` final total (weighted)
    log-likelihood, ``history (..., I)`` mean log-likelihood per sample at each iteration (held at
    its last value after a member converged), ``restart (...)`` index of the restart kept.
    """

    n_iter: Tensor
    converged: Tensor
    log_likelihood: Tensor
    history: Tensor
    restart: Tensor


# ----------------------------------------------------------------------------------------------
# Pure building blocks
# ----------------------------------------------------------------------------------------------


def component_log_prob(x: Tensor, means: Tensor, scale_tril: Tensor) -> Tensor:
    """``log N(x_j; mu_k, L_k L_k^T)`` for every component and sample.

    Args:
        x: ``(..., n, D)``; means: ``(..., K, D)``; scale_tril: ``(..., K, D, D)``.

    Returns:
        ``(..., K, n)``.
    """
    d = x.shape[-1]
    diff = x.unsqueeze(-3) - means.unsqueeze(-2)  # (..., K, n, D)
    Lb = scale_tril.expand(diff.shape[:-2] + scale_tril.shape[-2:])
    white = torch.linalg.solve_triangular(Lb, diff.transpose(-1, -2), upper=False)  # (..., K, D, n)
    maha = white.pow(2).sum(-2)  # (..., K, n)
    log_det = 2.0 * scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (..., K)
    return -0.5 * (maha + log_det.unsqueeze(-1) + d * math.log(2.0 * math.pi))


def _weighted_choice(p: Tensor, generator: Optional[torch.Generator]) -> Tensor:
    """One index per row of ``p (B, n)`` with probability proportional to ``p``; uniform if a row is 0."""
    tot = p.sum(-1, keepdim=True)
    p = torch.where(tot > 0, p, torch.ones_like(p))
    return torch.multinomial(p, 1, generator=generator).squeeze(-1)  # (B,)


def kmeans_plusplus(
    x: Tensor, n_clusters: int, *, sample_weight: Optional[Tensor] = None, generator: Optional[torch.Generator] = None
) -> Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii), batched over leading dims.

    Args:
        x: ``(..., n, D)`` data; sample_weight: optional ``(..., n)`` non-negative weights.
        n_clusters: ``K``; generator: on ``x.device``, for repeatable seeds.

    Returns:
        ``(..., K, D)`` initial centres (data points).
    """
    batch, (n, d) = x.shape[:-2], x.shape[-2:]
    xb = x.reshape(-1, n, d)  # (B, n, D)
    sw = torch.ones(xb.shape[:2], dtype=x.dtype, device=x.device) if sample_weight is None else sample_weight.reshape(-1, n)
    rows = torch.arange(xb.shape[0], device=x.device)
    idx = _weighted_choice(sw, generator)
    centres = [xb[rows, idx]]  # each (B, D)
    d2 = (xb - centres[0].unsqueeze(1)).pow(2).sum(-1)  # (B, n)
    for _ in range(1, n_clusters):  # loop over K (small), never over the batch
        idx = _weighted_choice(d2 * sw, generator)
        c = xb[rows, idx]
        centres.append(c)
        d2 = torch.minimum(d2, (xb - c.unsqueeze(1)).pow(2).sum(-1))
    return torch.stack(centres, dim=1).reshape(batch + (n_clusters, d))  # (..., K, D)


def kmeans(x: Tensor, centres: Tensor, n_iter: int = 10, sample_weight: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Lloyd iterations from given centres, batched.  Empty clusters keep their centre.

    Args:
        x: ``(..., n, D)``; centres: ``(..., K, D)``; sample_weight: ``(..., n)`` or None.

    Returns:
        ``(centres (..., K, D), labels (..., n))``.
    """
    sw = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device) if sample_weight is None else sample_weight
    labels = None
    for it in range(max(n_iter, 0) + 1):
        dist = torch.cdist(x, centres)  # (..., n, K)
        labels = dist.argmin(-1)  # (..., n)
        if it == n_iter:
            break
        onehot = nn.functional.one_hot(labels, centres.shape[-2]).to(x.dtype) * sw.unsqueeze(-1)  # (..., n, K)
        count = onehot.sum(-2)  # (..., K)
        sums = onehot.transpose(-1, -2) @ x  # (..., K, D)
        new = sums / count.clamp_min(torch.finfo(x.dtype).tiny).unsqueeze(-1)
        centres = torch.where((count > 0).unsqueeze(-1), new, centres)
    return centres, labels


def m_step(
    x: Tensor,
    resp: Tensor,
    sample_weight: Tensor,
    reg_covar: float,
    covariance_type: str = "full",
    log_lik: Optional[Tensor] = None,
    data_cov: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Maximisation step (paper 001 eqs. 6-8) with covariance regularisation and empty-component re-seeding.

    A component whose responsibility mass falls below ``1e-8`` of the total is *re-seeded* (never
    NaN): its mean moves to the worst-explained samples (lowest ``log_lik``; distinct samples for
    several empty components), its covariance to the data covariance ``data_cov``, its weight to
    ``1 / n`` before renormalisation.

    Args:
        x: ``(..., n, D)``; resp: ``(..., K, n)`` responsibilities; sample_weight: ``(..., n)``.
        reg_covar: added to every covariance diagonal.
        covariance_type: ``"full"`` or ``"diag"``.
        log_lik: ``(..., n)`` per-sample log-likelihood (for re-seeding); data_cov: ``(..., D, D)``.

    Returns:
        ``(weights (..., K), means (..., K, D), scale_tril (..., K, D, D), n_empty (...))``.
    """
    n, d = x.shape[-2:]
    k = resp.shape[-2]
    r = resp * sample_weight.unsqueeze(-2)  # (..., K, n)
    nk = r.sum(-1)  # (..., K)
    total = sample_weight.sum(-1, keepdim=True)  # (..., 1)
    tiny = torch.finfo(x.dtype).tiny
    means = (r @ x) / nk.clamp_min(tiny).unsqueeze(-1)  # (..., K, D)
    diff = x.unsqueeze(-3) - means.unsqueeze(-2)  # (..., K, n, D)
    eye = torch.eye(d, dtype=x.dtype, device=x.device)
    if covariance_type == "full":
        cov = (r.unsqueeze(-1) * diff).transpose(-1, -2) @ diff  # (..., K, D, D)
    else:
        cov = torch.diag_embed((r.unsqueeze(-1) * diff.pow(2)).sum(-2))  # (..., K, D, D)
    cov = cov / nk.clamp_min(tiny)[..., None, None] + reg_covar * eye
    weights = nk / total  # (..., K)
    empty = nk < 1e-8 * total  # (..., K)
    n_empty = empty.sum(-1)
    if bool(empty.any()):
        if log_lik is None or data_cov is None:
            raise ValueError("m_step: log_lik and data_cov are needed to re-seed empty components")
        worst = torch.topk(-log_lik, min(k, n), dim=-1).indices  # (..., min(K, n)) worst-explained first
        rank = (torch.cumsum(empty.long(), -1) - 1).clamp(0, worst.shape[-1] - 1)  # (..., K)
        batch = torch.broadcast_shapes(rank.shape[:-1], worst.shape[:-1], x.shape[:-2])
        pick = torch.gather(worst.expand(batch + worst.shape[-1:]), -1, rank.expand(batch + (k,)))  # (..., K)
        seed = torch.gather(x.expand(batch + x.shape[-2:]), -2, pick.unsqueeze(-1).expand(batch + (k, d)))  # (..., K, D)
        means = torch.where(empty.unsqueeze(-1), seed, means)
        dc = data_cov if covariance_type == "full" else torch.diag_embed(data_cov.diagonal(dim1=-2, dim2=-1))
        cov = torch.where(empty[..., None, None], (dc + reg_covar * eye).unsqueeze(-3).expand_as(cov), cov)
        weights = torch.where(empty, torch.full_like(weights, 1.0 / n), weights)
        weights = weights / weights.sum(-1, keepdim=True)
    L = G.psd_safe_cholesky(cov, name="component covariance")
    return weights, means, L, n_empty


def _data_covariance(x: Tensor, sw: Tensor) -> Tensor:
    w = sw / sw.sum(-1, keepdim=True)  # (..., n)
    mu = (w.unsqueeze(-1) * x).sum(-2, keepdim=True)  # (..., 1, D)
    dx = x - mu
    return (w.unsqueeze(-1) * dx).transpose(-1, -2) @ dx  # (..., D, D)


def time_bins(t: Tensor, n_bins: int) -> Tensor:
    """Equal-width bins of a time (or phase) coordinate ``t (..., n)`` -> labels ``(..., n)`` in ``[0, K)``.

    The usual initialisation of mixtures over ``[t, x]`` data (components ordered in time), as an
    alternative to k-means when the spatial spread would otherwise dominate the clustering.
    """
    t = torch.as_tensor(t)
    lo = t.min(-1, keepdim=True).values
    hi = t.max(-1, keepdim=True).values
    u = (t - lo) / (hi - lo).clamp_min(torch.finfo(t.dtype).tiny)
    return (u * n_bins).long().clamp(0, n_bins - 1)


def _log(w: Tensor) -> Tensor:
    return w.clamp_min(torch.finfo(w.dtype).tiny).log()


def _sample_weights(shape: torch.Size, weights: Optional[Tensor], like: Tensor) -> Tensor:
    """Validated sample weights ``shape`` (= data dims up to the sample dim)."""
    if weights is None:
        return torch.ones(shape, dtype=like.dtype, device=like.device)
    sw = torch.as_tensor(weights, dtype=like.dtype, device=like.device)
    if sw.shape != shape and sw.shape != shape[-1:]:
        raise ValueError(f"weights must be {tuple(shape)} (or ({shape[-1]},)) matching the data; given {tuple(sw.shape)}")
    if not bool(torch.isfinite(sw).all()) or bool((sw < 0).any()) or bool((sw.sum(-1) <= 0).any()):
        raise ValueError("sample weights must be finite, >= 0, with a positive sum")
    return sw.expand(shape)


def _warn_not_converged(res: EMResult, enabled: bool, max_iter: int, tol: float, who: str) -> None:
    if enabled and not bool(res.converged.all()):
        bad = int((~res.converged).sum())
        warnings.warn(f"{who}.fit: {bad} of {res.converged.numel()} member(s) did not converge in "
                      f"max_iter = {max_iter} iterations (tol = {tol})", RuntimeWarning, stacklevel=3)


def run_em(
    x: Tensor,
    sw: Tensor,
    x_flat: Tensor,
    k: int,
    e_fn: Callable,
    m_fn: Callable,
    data_cov_fn: Callable,
    *,
    n_init: int,
    kmeans_iter: int,
    tol: float,
    max_iter: int,
    init_means: Optional[Tensor] = None,
    init_labels: Optional[Tensor] = None,
    generator: Optional[torch.Generator] = None,
) -> Tuple[Tuple[Tensor, ...], EMResult]:
    """EM shared by :class:`GaussianMixture` and :class:`~torchprim.tpgmm.TPGMM`.

    Restarts are a leading batch dim ``R``; k-means(++) runs on ``x_flat (..., n, F)``; the model
    enters only through ``e_fn(x, params) -> log pi_k + log p(x_j | k)`` ``(..., K, n)`` and
    ``m_fn(x, sw, resp (..., K, n), log_lik (..., n), data_cov) -> params``.  Members that
    converged stop changing, so a batched fit equals a loop of single fits.  ``init_labels (..., n)``
    (hard assignments, e.g. time bins) replaces the k-means initialisation.

    Returns ``(params, EMResult)`` with the best restart picked per member.
    """
    n = x_flat.shape[-2]
    if k > n:
        raise ValueError(f"n_components = {k} exceeds the number of samples n = {n}")
    if init_means is not None and init_labels is not None:
        raise ValueError("give at most one of init_means and init_labels")
    if init_labels is not None:
        labels = torch.as_tensor(init_labels, device=x_flat.device)
        if labels.shape != x_flat.shape[:-1] or labels.is_floating_point() or labels.dtype == torch.bool:
            raise ValueError(f"init_labels must be integers of shape {tuple(x_flat.shape[:-1])}; given {tuple(labels.shape)}")
        if bool((labels < 0).any()) or bool((labels >= k).any()):
            raise ValueError(f"init_labels must lie in [0, {k})")
        given_labels = labels.long()
        onehot = nn.functional.one_hot(given_labels, k).to(x_flat.dtype)  # (..., n, K)
        count = onehot.sum(-2)
        init_means = (onehot.transpose(-1, -2) @ x_flat) / count.clamp_min(1.0).unsqueeze(-1)  # (..., K, F)
        kmeans_iter = 0
    if init_means is not None:
        init = torch.as_tensor(init_means, dtype=x_flat.dtype, device=x_flat.device)
        if init.shape[-2:] != (k, x_flat.shape[-1]):
            raise ValueError(f"init_means must be (..., {k}, {x_flat.shape[-1]}); given {tuple(init.shape)}")
        if not bool(torch.isfinite(init).all()):
            raise ValueError("init_means contain NaN or inf")
        try:
            if torch.broadcast_shapes(init.shape[:-2], x_flat.shape[:-2]) != x_flat.shape[:-2]:
                raise RuntimeError
        except RuntimeError:
            raise ValueError(f"init_means batch dims {tuple(init.shape[:-2])} must broadcast to the data's "
                             f"{tuple(x_flat.shape[:-2])}") from None
        restarts = 1
        centres = init.expand(torch.broadcast_shapes(init.shape[:-2], x_flat.shape[:-2]) + init.shape[-2:]).unsqueeze(0)
    else:
        restarts = n_init
    lead = (restarts,)
    xr = x.unsqueeze(0).expand(lead + x.shape)  # (R, ...) restarts as a batch dim
    xfr = x_flat.unsqueeze(0).expand(lead + x_flat.shape)  # (R, ..., n, F)
    swr = sw.unsqueeze(0).expand(lead + sw.shape)  # (R, ..., n)
    if init_means is None:
        centres = kmeans_plusplus(xfr, k, sample_weight=swr, generator=generator)
    centres, labels = kmeans(xfr, centres, kmeans_iter, swr)
    if init_labels is not None:  # keep the given assignment (nearest-centre would redraw it)
        labels = given_labels.unsqueeze(0).expand(labels.shape)
    resp = nn.functional.one_hot(labels, k).to(x.dtype).transpose(-1, -2)  # (R, ..., K, n)
    data_cov = data_cov_fn(xr, swr)
    var = data_cov[0].diagonal(dim1=-2, dim2=-1)  # (..., D) per-dimension data variance
    const = var <= 1e-12 * var.amax(-1, keepdim=True).clamp_min(torch.finfo(var.dtype).tiny)
    if bool(const.any()):
        dims = sorted(set(const.nonzero()[:, -1].tolist()))
        warnings.warn(f"dimension(s) {dims} of the data are (nearly) constant; their variance comes only from "
                      f"the covariance regularisation", RuntimeWarning, stacklevel=3)
    # the hard assignment may leave clusters empty: re-seed them at the samples farthest from their centre
    d2 = (xfr - torch.gather(centres, -2, labels.unsqueeze(-1).expand(xfr.shape))).pow(2).sum(-1)  # (R, ..., n)
    params = m_fn(xr, swr, resp, -d2, data_cov)

    total = swr.sum(-1)  # (R, ...)
    active = torch.ones(total.shape, dtype=torch.bool, device=x.device)
    n_iter = torch.zeros(total.shape, dtype=torch.long, device=x.device)
    prev = torch.full(total.shape, -math.inf, dtype=x.dtype, device=x.device)
    hist = []
    for _ in range(max_iter):
        logp = e_fn(xr, params)  # (R, ..., K, n)
        ll_n = torch.logsumexp(logp, dim=-2)  # (R, ..., n)  log p(x_j), log-sum-exp: no underflow
        ll = torch.where(active, (swr * ll_n).sum(-1) / total, prev)  # mean per sample
        hist.append(ll)
        active = active & ~((ll - prev).abs() <= tol)
        if not bool(active.any()):
            break
        resp = (logp - ll_n.unsqueeze(-2)).exp()  # (R, ..., K, n)
        new = m_fn(xr, swr, resp, ll_n, data_cov)
        params = tuple(torch.where(active.reshape(active.shape + (1,) * (p.dim() - active.dim())), q, p)
                       for p, q in zip(params, new))
        n_iter = n_iter + active.long()
        prev = ll
    log_lik = hist[-1] * total
    if bool(active.any()):  # members that hit max_iter: the likelihood of the parameters returned
        ll_last = (swr * torch.logsumexp(e_fn(xr, params), dim=-2)).sum(-1)
        log_lik = torch.where(active, ll_last, log_lik)
    history = torch.stack(hist, -1)  # (R, ..., I)
    best = log_lik.argmax(0)  # (...) restart with the best final likelihood

    def pick(t: Tensor) -> Tensor:
        idx = best.reshape((1,) + best.shape + (1,) * (t.dim() - 1 - best.dim()))
        return torch.take_along_dim(t, idx.expand((1,) + t.shape[1:]), dim=0).squeeze(0)

    res = EMResult(pick(n_iter), pick(~active), pick(log_lik), pick(history), best)
    return tuple(pick(p) for p in params), res


# ----------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------


class GaussianMixture(BatchedState):
    """A (batch of) Gaussian mixture model(s) with ``K`` components in ``D`` dimensions.

    State (buffers, ``state_dict`` round-trips including batched mixtures): ``mixing (..., K)``,
    ``loc (..., K, D)``, ``scale_tril (..., K, D, D)``.  Read them as :attr:`weights`,
    :attr:`means`, :attr:`covariances`; set them with :meth:`set_parameters` (e.g. for GMR on a
    mixture learned elsewhere).

    Args:
        n_components: ``K``.
        dim: ``D``.
        covariance_type: ``"full"`` (default) or ``"diag"``.
        reg_covar: added to each covariance diagonal in every M step (keeps covariances positive
            definite with few samples, constant dimensions or ``D > n``).
        tol: convergence tolerance on the change of the mean log-likelihood per sample.
        max_iter: maximum EM iterations.
        n_init: number of k-means++ restarts; the one with the best final likelihood is kept
            (restarts run batched).
        kmeans_iter: Lloyd iterations after k-means++ seeding.
    """

    _batched_buffers = ("mixing", "loc", "scale_tril")

    def __init__(
        self,
        n_components: int,
        dim: int,
        *,
        covariance_type: str = "full",
        reg_covar: float = 1e-6,
        tol: float = 1e-5,
        max_iter: int = 200,
        n_init: int = 3,
        kmeans_iter: int = 10,
        dtype: Optional[torch.dtype] = None,
    ) -> None:
        super().__init__()
        if not isinstance(n_components, int) or n_components < 1:
            raise ValueError(f"n_components must be a positive int; given {n_components!r}")
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive int; given {dim!r}")
        if covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type must be one of {COVARIANCE_TYPES}; given {covariance_type!r}")
        if reg_covar < 0 or tol < 0 or max_iter < 1 or n_init < 1 or kmeans_iter < 0:
            raise ValueError("need reg_covar >= 0, tol >= 0, max_iter >= 1, n_init >= 1, kmeans_iter >= 0")
        self.n_components, self.dim = n_components, dim
        self.covariance_type = covariance_type
        self.reg_covar, self.tol, self.max_iter = float(reg_covar), float(tol), int(max_iter)
        self.n_init, self.kmeans_iter = int(n_init), int(kmeans_iter)
        self.fit_result: Optional[EMResult] = None
        dtype = dtype or torch.get_default_dtype()
        self.register_buffer("mixing", torch.full((n_components,), 1.0 / n_components, dtype=dtype))
        self.register_buffer("loc", torch.zeros(n_components, dim, dtype=dtype))
        self.register_buffer("scale_tril", torch.eye(dim, dtype=dtype).expand(n_components, dim, dim).clone())

    # ------------------------------------------------------------------ parameters

    @property
    def weights(self) -> Tensor:
        """Mixing weights ``(..., K)``."""
        return self.mixing

    @property
    def means(self) -> Tensor:
        """Component means ``(..., K, D)``."""
        return self.loc

    @property
    def covariances(self) -> Tensor:
        """Component covariances ``(..., K, D, D)`` (``L L^T`` of the stored factors)."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    @property
    def batch_shape(self) -> torch.Size:
        return torch.broadcast_shapes(self.mixing.shape[:-1], self.loc.shape[:-2], self.scale_tril.shape[:-3])

    def set_parameters(self, weights: Tensor, means: Tensor, covariances: Tensor) -> "GaussianMixture":
        """Set ``weights (..., K)``, ``means (..., K, D)``, ``covariances (..., K, D, D)``; returns ``self``.

        Weights must be non-negative and are normalised; covariances must be symmetric PSD.
        Differentiable: gradients flow from later read-outs to the given tensors.
        """
        means = torch.as_tensor(means)
        if not means.is_floating_point():
            means = means.to(torch.get_default_dtype())
        k, d = self.n_components, self.dim
        weights = torch.as_tensor(weights, dtype=means.dtype, device=means.device)
        covariances = torch.as_tensor(covariances, dtype=means.dtype, device=means.device)
        if means.shape[-2:] != (k, d) or weights.shape[-1:] != (k,) or covariances.shape[-3:] != (k, d, d):
            raise ValueError(
                f"expected weights (..., {k}), means (..., {k}, {d}), covariances (..., {k}, {d}, {d}); "
                f"given {tuple(weights.shape)}, {tuple(means.shape)}, {tuple(covariances.shape)}"
            )
        for name, t in (("weights", weights), ("means", means), ("covariances", covariances)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} contain NaN or inf")
        if bool((weights < 0).any()) or bool((weights.sum(-1) <= 0).any()):
            raise ValueError("weights must be >= 0 with a positive sum")
        try:
            torch.broadcast_shapes(weights.shape[:-1], means.shape[:-2], covariances.shape[:-3])
        except RuntimeError:
            raise ValueError(f"batch dims of weights {tuple(weights.shape[:-1])}, means {tuple(means.shape[:-2])} and "
                             f"covariances {tuple(covariances.shape[:-3])} do not broadcast") from None
        asym = (covariances - covariances.transpose(-1, -2)).abs().amax((-1, -2))
        if bool((asym > 1e-8 * covariances.abs().amax((-1, -2)).clamp_min(torch.finfo(means.dtype).tiny)).any()):
            raise ValueError("covariances must be symmetric")
        self.mixing = weights / weights.sum(-1, keepdim=True)
        self.loc = means
        self.scale_tril = G.psd_safe_cholesky(covariances, name="component covariance")
        return self

    @classmethod
    def from_parameters(cls, weights: Tensor, means: Tensor, covariances: Tensor, **kwargs) -> "GaussianMixture":
        """A mixture with the given parameters (``K, D`` read from ``means (..., K, D)``)."""
        k, d = torch.as_tensor(means).shape[-2:]
        return cls(int(k), int(d), **kwargs).set_parameters(weights, means, covariances)


    def n_parameters(self) -> int:
        """Free parameters: ``(K - 1) + K D + K D (D + 1) / 2`` (full) or ``(K - 1) + 2 K D`` (diag)."""
        k, d = self.n_components, self.dim
        cov = k * d * (d + 1) // 2 if self.covariance_type == "full" else k * d
        return (k - 1) + k * d + cov

    # ------------------------------------------------------------------ validation

    def _check_x(self, x, name: str = "x") -> Tensor:
        x = torch.as_tensor(x)
        if not x.is_floating_point():
            x = x.to(self.loc.dtype)
        if x.dim() < 2 or x.shape[-1] != self.dim:
            raise ValueError(f"{name} must be (..., n, {self.dim}); given {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return x

    # ------------------------------------------------------------------ EM

    def fit(
        self,
        x: Tensor,
        weights: Optional[Tensor] = None,
        *,
        init_means: Optional[Tensor] = None,
        init_labels: Optional[Tensor] = None,
        generator: Optional[torch.Generator] = None,
        differentiable: bool = False,
        warn_not_converged: bool = True,
    ) -> "GaussianMixture":
        """Fit by EM; returns ``self`` with :attr:`fit_result` (an :class:`EMResult`).

        Args:
            x: data ``(..., n, D)``; leading dims are independent datasets fitted in one call.
            weights: optional sample weights ``(..., n)``, non-negative.
            init_means: optional initial means ``(..., K, D)``; then no k-means++ / restarts
                (a given initialisation makes fits reproducible across batch layouts).
            init_labels: optional initial hard assignment ``(..., n)`` in ``[0, K)`` (e.g. from
                :func:`time_bins`), instead of k-means.
            generator: seeds k-means++ (on ``x.device``).
            differentiable: keep the autograd graph through the EM iterations.
            warn_not_converged: warn when some member hit ``max_iter``.

        Raises:
            ValueError: bad shapes, NaN/inf, negative weights, ``K`` > number of samples.
        """
        x = self._check_x(x)
        sw = _sample_weights(x.shape[:-1], weights, x)
        reg, ctype = self.reg_covar, self.covariance_type

        def e_fn(x, params):
            w_, mu, L = params
            return component_log_prob(x, mu, L) + _log(w_).unsqueeze(-1)  # (..., K, n)

        def m_fn(x, sw, resp, ll_n, data_cov):
            return m_step(x, resp, sw, reg, ctype, ll_n, data_cov)[:3]

        with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
            params, res = run_em(x, sw, x, self.n_components, e_fn, m_fn, _data_covariance,
                                 n_init=self.n_init, kmeans_iter=self.kmeans_iter, tol=self.tol,
                                 max_iter=self.max_iter, init_means=init_means, init_labels=init_labels,
                                 generator=generator)
            self.mixing, self.loc, self.scale_tril = params
            self.fit_result = res
        _warn_not_converged(res, warn_not_converged, self.max_iter, self.tol, type(self).__name__)
        return self

    # ------------------------------------------------------------------ read-outs

    def _log_joint(self, x: Tensor) -> Tensor:
        """``log pi_k + log N(x_j; mu_k, Sigma_k)``: ``(..., K, n)``."""
        x = self._check_x(x)
        return component_log_prob(x, self.loc, self.scale_tril) + _log(self.mixing).unsqueeze(-1)

    def log_prob(self, x: Tensor) -> Tensor:
        """``log p(x_j)`` per sample: ``(..., n, D) -> (..., n)``."""
        return torch.logsumexp(self._log_joint(x), dim=-2)

    def responsibilities(self, x: Tensor) -> Tensor:
        """Posterior ``p(k | x_j)``: ``(..., n, D) -> (..., n, K)`` (log-space softmax)."""
        return torch.softmax(self._log_joint(x), dim=-2).transpose(-1, -2)

    def score(self, x: Tensor) -> Tensor:
        """Mean log-likelihood per sample ``(...)``."""
        return self.log_prob(x).mean(-1)

    def bic(self, x: Tensor) -> Tensor:
        """Bayesian information criterion ``-2 log L + p log n`` (paper 003), ``(...)``; lower is better."""
        x = self._check_x(x)
        return -2.0 * self.log_prob(x).sum(-1) + self.n_parameters() * math.log(x.shape[-2])

    def aic(self, x: Tensor) -> Tensor:
        """Akaike information criterion ``-2 log L + 2 p``, ``(...)``."""
        return -2.0 * self.log_prob(x).sum(-1) + 2.0 * self.n_parameters()

    def distribution(self) -> MixtureSameFamily:
        """``MixtureSameFamily`` with batch ``batch_shape``, components as its rightmost batch dim."""
        batch = self.batch_shape
        k, d = self.n_components, self.dim
        comp = MultivariateNormal(self.loc.expand(batch + (k, d)), scale_tril=self.scale_tril.expand(batch + (k, d, d)),
                                  validate_args=False)
        return MixtureSameFamily(Categorical(probs=self.mixing.expand(batch + (k,))), comp, validate_args=False)

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor]:
        """Draw ``n`` samples per mixture: ``(x (n, ..., D), component (n, ...))``."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int; given {n!r}")
        batch = self.batch_shape
        k, d = self.n_components, self.dim
        probs = self.mixing.expand(batch + (k,)).reshape(-1, k)
        comp = torch.multinomial(probs, n, replacement=True, generator=generator).T.reshape((n,) + batch)  # (n, ...)
        mu = torch.take_along_dim(self.loc.expand(batch + (k, d)).unsqueeze(0), comp[..., None, None], dim=-2).squeeze(-2)
        L = torch.take_along_dim(self.scale_tril.expand(batch + (k, d, d)).unsqueeze(0), comp[..., None, None, None], dim=-3).squeeze(-3)
        eps = torch.randn((n,) + batch + (d, 1), dtype=self.loc.dtype, device=self.loc.device, generator=generator)
        return mu + (L @ eps).squeeze(-1), comp

    # ------------------------------------------------------------------ GMR

    def regressor(self, in_dims, out_dims=None) -> "GMR":
        """A :class:`GMR` predictor for ``p(x_O | x_I)`` with every factorisation done once."""
        return GMR(self, in_dims, out_dims)

    def conditional_mixture(self, x_in: Tensor, in_dims, out_dims=None) -> Tuple[Tensor, Tensor, Tensor]:
        """The full conditional mixture ``p(x_O | x_I)`` (paper 003 eqs. 13-16).

        Returns ``(h (..., Q, K), means (..., Q, K, O), covariances (..., K, O, O))`` for queries
        ``x_in (..., Q, I)``; ``h`` are the input responsibilities used to blend stiffness.
        """
        return self.regressor(in_dims, out_dims).conditional_mixture(x_in)

    def regress(self, x_in: Tensor, in_dims, out_dims=None) -> Tuple[Tensor, Tensor]:
        """Gaussian mixture regression: conditional mean ``(..., Q, O)`` and covariance ``(..., Q, O, O)``.

        ``x_in (..., Q, I)``: ``Q`` queries per mixture (paper 003 eq. 17: the moment-matched
        conditional mixture).
        """
        return self.regressor(in_dims, out_dims)(x_in)

    def extra_repr(self) -> str:
        return (f"n_components={self.n_components}, dim={self.dim}, covariance_type={self.covariance_type!r}, "
                f"batch_shape={tuple(self.batch_shape)}")


class GMR:
    """Gaussian mixture regression with per-component factorisations cached (per-step control).

    Built by :meth:`GaussianMixture.regressor`; holds the ``ConditionalFactors`` of every component
    (Cholesky of ``Sigma_II``, regression gain, conditional covariance), so a call costs one batched
    triangular solve, a softmax and a moment match.  It is a snapshot: rebuild it after the mixture
    changes.
    """

    def __init__(self, gmm: GaussianMixture, in_dims, out_dims=None) -> None:
        # components as a batch dim: means (..., K, D), covariances (..., K, D, D); a query dim is
        # inserted before K so x_in (..., Q, 1, I) broadcasts against (..., 1, K, I)
        self.factors = G.conditional_factors(gmm.loc.unsqueeze(-3), gmm.covariances.unsqueeze(-4), in_dims, out_dims)
        self.log_weights = _log(gmm.mixing).unsqueeze(-2)  # (..., 1, K)
        self.n_in = self.factors.mean_in.shape[-1]

    def conditional_mixture(self, x_in: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """``(h (..., Q, K), means (..., Q, K, O), covariances (..., K, O, O))`` for ``x_in (..., Q, I)``."""
        x_in = torch.as_tensor(x_in, dtype=self.factors.mean_in.dtype, device=self.factors.mean_in.device)
        if x_in.dim() < 2 or x_in.shape[-1] != self.n_in:
            raise ValueError(f"x_in must be (..., Q, {self.n_in}); given {tuple(x_in.shape)}")
        mean, log_p = G.apply_conditional(self.factors, x_in.unsqueeze(-2))  # (..., Q, K, O), (..., Q, K)
        h = G.softmax(self.log_weights + log_p)  # (..., Q, K)  paper 003 eq. 16
        return h, mean, self.factors.cov_out.squeeze(-4)

    def __call__(self, x_in: Tensor) -> Tuple[Tensor, Tensor]:
        """Conditional mean ``(..., Q, O)`` and covariance ``(..., Q, O, O)`` (paper 003 eq. 17)."""
        h, mean, cov = self.conditional_mixture(x_in)
        return G.moment_match(h, mean, cov.unsqueeze(-4))


# ----------------------------------------------------------------------------------------------
# Model selection
# ----------------------------------------------------------------------------------------------


class ModelSelection(NamedTuple):
    """``best`` candidate, the ``candidates`` tried, their ``scores (C, ...)`` (lower is better for
    BIC/AIC, higher for LOO log-likelihood), and the ``criterion`` used."""

    best: Tensor
    candidates: Tuple[int, ...]
    scores: Tensor
    criterion: str


def _select(
    make: Callable[[int], nn.Module],
    x: Tensor,
    sample_dim: int,
    candidates: Sequence[int],
    criterion: str,
    generator: Optional[torch.Generator],
    init_labels: Optional[Callable[[int], Tensor]],
) -> ModelSelection:
    """Model selection shared by GaussianMixture (``sample_dim=-2``) and TPGMM (``sample_dim=-3``)."""
    criteria = ("bic", "aic", "loo")
    if criterion not in criteria:
        raise ValueError(f"criterion must be one of {criteria}; given {criterion!r}")
    candidates = tuple(int(c) for c in candidates)
    if not candidates or min(candidates) < 1:
        raise ValueError(f"candidates must be positive ints; given {candidates}")
    if x.dim() < -sample_dim:
        raise ValueError(f"data has too few dims for this model; given {tuple(x.shape)}")
    n = x.shape[sample_dim]
    trailing = (slice(None),) * (-sample_dim - 1)
    scores = []
    for k in candidates:  # a handful of K values; each fit is batched
        model = make(k)
        labels = init_labels(k) if init_labels is not None else None
        if criterion == "loo":
            if k > n - 1:
                raise ValueError(f"leave-one-out with K = {k} needs > {k} samples; given n = {n}")
            keep = ~torch.eye(n, dtype=torch.bool, device=x.device)  # row i drops sample i
            idx = keep.nonzero(as_tuple=True)[1].reshape(n, n - 1)  # (n, n-1)
            subsets = x[(Ellipsis, idx) + trailing]  # (..., n, n-1, ...) n datasets in one batch
            sub_labels = None if labels is None else labels[..., idx]
            model.fit(subsets, init_labels=sub_labels, generator=generator, warn_not_converged=False)
            held = x.unsqueeze(sample_dim)  # (..., n, 1, ...): sample i against the mixture without it
            scores.append(model.log_prob(held).squeeze(-1).sum(-1))  # (...) total held-out log-likelihood
        else:
            model.fit(x, init_labels=labels, generator=generator, warn_not_converged=False)
            scores.append(model.bic(x) if criterion == "bic" else model.aic(x))
    scores = torch.stack(scores)  # (C, ...)
    pos = scores.argmax(0) if criterion == "loo" else scores.argmin(0)
    best = torch.tensor(candidates, device=x.device)[pos]
    return ModelSelection(best, candidates, scores, criterion)


def select_n_components(
    x: Tensor,
    candidates: Sequence[int],
    criterion: str = "bic",
    *,
    generator: Optional[torch.Generator] = None,
    init_labels: Optional[Callable[[int], Tensor]] = None,
    **gmm_kwargs,
) -> ModelSelection:
    """Choose ``K`` for a :class:`GaussianMixture` by BIC / AIC (paper 003) or leave-one-out (paper 001).

    ``"loo"`` fits, for every ``K``, the ``n`` mixtures of the leave-one-out subsets *in one
    batched call* and scores the total held-out log-likelihood (higher is better).

    Args:
        x: ``(..., n, D)``; candidates: ``K`` values to try; criterion: ``"bic" | "aic" | "loo"``.
        init_labels: optional ``K -> (..., n)`` initial assignment (e.g. ``lambda k: time_bins(t, k)``).
        gmm_kwargs: passed to :class:`GaussianMixture`.

    Returns:
        :class:`ModelSelection` with ``best (...)`` (a ``K`` per batch member).
    """
    x = torch.as_tensor(x)
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    if x.dim() < 2:
        raise ValueError(f"x must be (..., n, D); given {tuple(x.shape)}")
    d = x.shape[-1]
    return _select(lambda k: GaussianMixture(k, d, dtype=x.dtype, **gmm_kwargs), x, -2, candidates, criterion,
                   generator, init_labels)
