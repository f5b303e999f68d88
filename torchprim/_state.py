"""The shared base of torchprim's models and the model protocol (private module, public contract).

The protocol
------------
Every model (ProMP, InteractionProMP, MixtureInteractionProMP, ModelFreeProMP, DMP, CoupledDMP,
InteractionPrimitive, PHRIP / PHRIPq, GaussianMixture, TPGMM) follows the same rules:

* ``fit(data..., *, dt=... | times=..., differentiable=False, ...) -> self``.  Data come first and
  positionally; timing and every option are keyword-only.  Timing is either ``dt`` (uniform
  sampling: the phase of a sample is its index over ``T_i - 1``, today's behaviour) or ``times``
  (per-sample stamps, ``(B, T)`` or a list of ``(T_i,)`` seconds: the phase of a sample is
  ``(t - t_0) / (t_end - t_0)`` of its demo, and a DMP-based model gives each demo its own
  ``tau_i = t_end - t_0``).  Every data argument may be a :class:`torchprim.data.Demonstrations`,
  which brings its timestamps; a model whose data come in groups (observed / controlled agents,
  ``q, qd, u, forces``, trajectories / forces, motion / force) also takes one ``Demonstrations`` of
  every channel with ``channels={group: [names or patterns]}``.  A closed-form fit runs under
  ``torch.no_grad()`` unless ``differentiable=True`` keeps it on the autograd tape.  A fit validates
  everything before it assigns anything: a fit that raises leaves the model as it was.
* **dtype and device follow the data**: after ``fit`` every buffer, parameter and submodule of the
  model has the dtype and device of the demonstrations (a default-constructed float32 model fitted
  on float64 data is a float64 model).  Other calls convert their inputs to the model's dtype.
  float16 / bfloat16 and complex inputs are refused with a ``TypeError`` (see ``torchprim._checks``).
* ``condition(...) -> a model of the same class`` (batched over the observations' leading dims).
  Extras live on the result, never in a changed return type: the DTW phase of pHRIP / IP as
  ``posterior.phase``, the evidence through ``condition_with_evidence``.
* Read-outs: ``marginal(...) -> MultivariateNormal``, ``mean_trajectory(...) -> Tensor``,
  ``sample(n, ...) -> Tensor`` (mixtures add ``sample_with_components``), ``log_prob(...) -> Tensor``
  wherever the model is a Gaussian; the Gaussian over the parameter vector itself is
  ``distribution()``.
* Generating a movement from a DMP-based model: ``rollout`` / ``generate(x0=None, goal=None,
  tau=None, steps=None, dt=None, *, start=None, v0=None, ...)`` -- the same names and order
  everywhere (:meth:`torchprim.DMP.rollout`).
* Per-demonstration parameters: ``demo_weights(data..., *, dt=... | times=...)`` on every model that has them.
* ``forward`` is the model's mean read-out, so a model is a layer: ``ProMP.forward(z, dofs, *,
  weights=None, ...)`` = :meth:`~torchprim.ProMP.mean_trajectory` (weights -> trajectory, the
  primitive as a decoder), ``InteractionProMP.forward`` the same per agent, ``DMP.forward`` =
  ``rollout``; ``GaussianMixture.forward`` = ``log_prob`` (a mixture has no trajectory).
* ``weights=`` on the read-outs of the Gaussian-over-weights models (``mean_trajectory``,
  ``marginal``, ``sample``, ``log_prob``) replaces the model's own weight distribution by a given
  one, batched and differentiable (a network outputs it): a tensor ``(..., n)`` of point weights, a
  tuple ``(mean (..., n), scale_tril (..., n, n))`` or a ``MultivariateNormal`` with event ``(n,)``.
* Learnable state: ``model.learnable_()`` (or ``learnable=True`` at construction) turns ``mean`` into
  an ``nn.Parameter`` and ``scale_tril`` into a parameter constrained to a Cholesky factor
  (:mod:`torchprim._learnable`), so ``torch.optim`` on ``model.parameters()`` keeps the covariance
  positive definite; ``fit``, ``condition``, ``.to()``, ``state_dict`` (into a model made learnable the
  same way), ``pickle`` and ``deepcopy`` keep working, and a conditioned copy passes gradients back
  to the parameters.  ``torch.func.functional_call(model, tensors, args)`` works on every model.
* ``state_dict`` / ``load_state_dict`` round trip into a freshly constructed model, including
  batched (conditioned) state; ``pickle`` and ``copy.deepcopy`` work.
* Regularisers are **relative** to the data's scale (``cov_reg``, ``reg_covar``): the same model
  fitted on data in metres and in micrometres is the same model up to units.  Ridges of least
  squares act on normalised bases and are absolute.

:class:`GaussianState` holds what the Gaussian-over-parameters models share: the ``mean`` /
``scale_tril`` buffers, ``covariance``, ``batch_shape``, ``distribution`` and one ``_derived`` that
builds the conditioned copy.
"""

from __future__ import annotations

import collections
from typing import Dict, Optional

import torch
from torch import Tensor, nn
from torch.distributions import MultivariateNormal
from torch.nn.utils import parametrize

from . import gaussian as G
from . import _learnable

__all__ = ["BatchedState", "GaussianState"]

# attributes every nn.Module sets in __init__ (with their initial values); a derived copy gets fresh
# ones (hooks are not shared)
_MODULE_INTERNALS = dict(nn.Module().__dict__)


class BatchedState(nn.Module):
    """``load_state_dict`` resizes the buffers named in ``_batched_buffers`` to the incoming shapes.

    Conditioned / batched models carry leading batch dims in their buffers, so
    ``Model(...).load_state_dict(batched.state_dict())`` must accept other shapes than the
    constructor's; dtype and device stay this module's, as ``load_state_dict`` does for equal shapes.
    """

    _batched_buffers: tuple = ()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in self._batched_buffers:
            key, cur = prefix + name, self._buffers.get(name)  # parameters (learnable) keep their shapes
            if key in state_dict and cur is not None and state_dict[key].shape != cur.shape:
                setattr(self, name, torch.empty(state_dict[key].shape, dtype=cur.dtype, device=cur.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def __setattr__(self, name: str, value) -> None:
        # a fit assigns plain tensors to its state (``self.mean = mean``); on a learnable model ``mean`` is
        # an nn.Parameter, which nn.Module refuses a plain tensor: the value goes into the parameter (its
        # identity kept, so an optimiser holding it stays valid).  Parametrised names (``scale_tril``)
        # need nothing here: their property setter goes through right_inverse.
        params = self.__dict__.get("_parameters")
        if (params is not None and name in params and torch.is_tensor(value) and not isinstance(value, nn.Parameter)
                and name in _learnable.learnable_spec(self)["free"]):
            with torch.no_grad():
                params[name].data = value.detach().clone()
            return
        super().__setattr__(name, value)

    def __reduce_ex__(self, protocol):
        # torch.nn.utils.parametrize refuses to pickle a parametrised module; a learnable model pickles
        # as its plain copy (original class, values as buffers) plus what to make learnable and the
        # state_dict, so the unconstrained values come back exactly (deepcopy is torch's own)
        if parametrize.is_parametrized(self) and _learnable.is_learnable(self):
            plain = self._shallow_copy(_detach=True)
            return (_learnable.rebuild_learnable, (plain, _learnable.learnable_spec(self), self.state_dict()))
        return super().__reduce_ex__(protocol)

    def _shallow_copy(self, _detach: bool = False, **buffers: Tensor) -> "BatchedState":
        """A module of the same class sharing every submodule, parameter and buffer with this one,
        except the ``buffers`` given (registered anew).  Settings (plain attributes) are copied;
        hooks are not.  The conditioned model of ``condition`` is built this way.

        On a learnable model (:mod:`torchprim._learnable`) the copy is a plain module of the original
        class: each learnable tensor becomes a buffer holding its current (constrained) value, still on
        the autograd tape, so gradients of the copy's read-outs reach the parameters."""
        cls = _learnable.original_class(self)
        p = cls.__new__(cls)
        # nn.Module's own state, fresh (no hooks), without calling nn.Module.__init__: torch.compile does not
        # trace that __init__ (dynamo patches it), so a condition() under torch.compile would break the graph
        internals = {k: (collections.OrderedDict() if isinstance(v, collections.OrderedDict) else v)
                     for k, v in _MODULE_INTERNALS.items()}
        internals.update(training=self.training, _modules=dict(self._modules), _parameters=dict(self._parameters),
                         _buffers=dict(self._buffers),
                         _non_persistent_buffers_set=set(self._non_persistent_buffers_set))
        skip = _MODULE_INTERNALS.keys() | {_learnable._SPEC}
        p.__dict__.update({k: v for k, v in self.__dict__.items() if k not in skip})
        p.__dict__.update(internals)
        spec = _learnable.learnable_spec(self)
        if any(spec.values()):
            p._modules.pop("parametrizations", None)
            for name in spec["free"] + spec["tril"] + spec["simplex"]:
                if name in buffers:
                    p._parameters.pop(name, None)
                    continue
                value = getattr(self, name)  # the parametrised value (a function of the parameter)
                if isinstance(value, nn.Parameter):
                    value = value.view_as(value)  # a plain tensor on the tape, sharing the parameter's storage
                p._parameters.pop(name, None)
                p._buffers[name] = value.detach() if _detach else value
        for name, value in buffers.items():
            p._buffers[name] = value
        return p


class GaussianState(BatchedState):
    """A model whose learned state is one Gaussian ``N(mean, L L^T)`` over a parameter vector.

    Buffers: ``mean (..., n)`` and its Cholesky factor ``scale_tril (..., n, n)`` (batched after a
    batched ``condition``), plus whatever the subclass adds to ``_batched_buffers`` (with its number
    of event dims in ``_event_dims``).  Subclasses set ``self.cov_reg`` (relative, see
    :func:`torchprim.gaussian.from_samples`).
    """

    _batched_buffers = ("mean", "scale_tril")
    _event_dims: Dict[str, int] = {"mean": 1, "scale_tril": 2, "noise_var": 1}

    def _init_gaussian(self, n: int, dtype: Optional[torch.dtype]) -> None:
        dtype = dtype or torch.get_default_dtype()
        self.register_buffer("mean", torch.zeros(n, dtype=dtype))
        self.register_buffer("scale_tril", torch.eye(n, dtype=dtype))

    @property
    def covariance(self) -> Tensor:
        """``Sigma = L L^T``: ``(..., n, n)``."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    @property
    def batch_shape(self) -> torch.Size:
        """Leading batch dims of the state (``()`` after a fit, the observations' after ``condition``)."""
        shapes = [getattr(self, b).shape[: getattr(self, b).dim() - self._event_dims.get(b, 1)]
                  for b in self._batched_buffers if getattr(self, b, None) is not None]
        return torch.broadcast_shapes(*shapes)

    @property
    def n_params(self) -> int:
        """Size ``n`` of the parameter vector."""
        return self.mean.shape[-1]

    def distribution(self) -> MultivariateNormal:
        """The Gaussian over the parameter vector: batch ``batch_shape``, event ``(n,)``."""
        mean, L = G._broadcast_mean_tril(self.mean, self.scale_tril)
        return MultivariateNormal(mean, scale_tril=L, validate_args=False)

    def _gaussian_of(self, samples: Tensor, name: str = "weight covariance"):
        """``(mean, scale_tril)`` of per-demo parameter vectors ``(B, n)`` with this model's ``cov_reg``."""
        return G.from_samples(samples, self.cov_reg, name=name)

    def _derived(self, mean: Tensor, scale_tril: Tensor, **buffers: Tensor) -> "GaussianState":
        """The same model (settings, bases, submodules shared) with a new Gaussian ``(mean, scale_tril)``
        and optionally other buffers replaced (e.g. ``phase``)."""
        return self._shallow_copy(mean=mean, scale_tril=scale_tril, **buffers)

    def learnable_(self, flag: bool = True) -> "GaussianState":
        """Make the weight Gaussian learnable (``flag=True``) or fixed again; returns ``self``.

        Learnable: ``mean`` becomes an ``nn.Parameter`` and ``scale_tril`` a parameter constrained to a
        lower-triangular factor with a positive diagonal (:class:`torchprim._learnable.LowerCholesky`,
        through ``torch.nn.utils.parametrize``), so ``torch.optim`` on ``self.parameters()`` keeps the
        covariance positive definite.  The current values are kept; ``fit`` still assigns them (in
        closed form, through the parametrisation's exact inverse); ``state_dict`` then holds the
        unconstrained factor under ``parametrizations.scale_tril.original`` and loads into a model made
        learnable the same way.  Fixed (``flag=False``): both become buffers holding their current
        values.
        """
        if not isinstance(flag, bool):
            raise TypeError(f"learnable_ expects True or False; given {flag!r}")
        if flag:
            _learnable.make_learnable(self, free=("mean",), tril=("scale_tril",))
        else:
            _learnable.make_fixed(self)
        return self

    @property
    def learnable(self) -> bool:
        """Whether the weight Gaussian is held as parameters (see :meth:`learnable_`)."""
        return _learnable.is_learnable(self)

    def _adopt(self, like: Tensor) -> None:
        """Move every parameter / buffer / submodule to ``like``'s dtype and device (fit: dtype follows the data)."""
        self.to(dtype=like.dtype, device=like.device)
