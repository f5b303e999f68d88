"""Learnable models: named buffers turned into ``nn.Parameter``s, constrained by reparametrisation (private).

A model holds its learned state as buffers (``fit`` sets them in closed form).  To learn it by
gradient descent instead -- a prior trained by a likelihood, a covariance tuned by a loss -- the
buffers are turned into parameters with :func:`make_learnable`:

* ``free`` names become plain ``nn.Parameter``s (means, locations);
* ``tril`` names become parametrised by :class:`LowerCholesky`: the stored ``original`` is an
  unconstrained ``(..., n, n)`` matrix and the model reads a lower-triangular factor with a positive
  diagonal, so ``L L^T`` stays positive definite after *any* optimiser step (design § Conventions:
  covariances are parameterised by a Cholesky factor; gpytorch's ``raw_*`` / pycave's
  ``precisions_cholesky``);
* ``simplex`` names become parametrised by :class:`Simplex`: unconstrained logits read as a
  softmax (mixing weights).

Both parametrisations go through :mod:`torch.nn.utils.parametrize`, so ``model.scale_tril`` is the
constrained value, ``model.scale_tril = L`` assigns through the exact ``right_inverse`` (a fit keeps
working), ``state_dict`` holds the unconstrained ``parametrizations.<name>.original``, and
``torch.func.functional_call`` accepts either spelling.  ``torch.nn.utils.parametrize`` swaps the
module's class for a generated subclass; :mod:`torchprim._state` undoes that for derived copies and
pickling (the conditioned copy of a learnable model is a plain module of the original class whose
buffers are the current values, still on the autograd tape).
"""

from __future__ import annotations

from typing import Dict, Iterable, Tuple

import torch
from torch import Tensor, nn
from torch.nn.utils import parametrize

from ._validation import validating

__all__ = ["LowerCholesky", "Simplex", "make_learnable", "make_fixed", "is_learnable", "learnable_spec",
           "original_class"]

KINDS = ("free", "tril", "simplex")
_SPEC = "_learnable_spec"  # the module attribute that records which names are learnable, by kind


def _softplus(x: Tensor) -> Tensor:
    """``log(1 + e^x)`` without ``torch.nn.functional.softplus``'s linear cut-off at ``x > 20`` (which
    would make ``right_inverse`` inexact by ``e^-20``); ``logaddexp`` is stable for any ``x``."""
    return torch.logaddexp(x, torch.zeros((), dtype=x.dtype, device=x.device))


def _inverse_softplus(y: Tensor) -> Tensor:
    """``log(e^y - 1)`` for ``y > 0``, written ``y + log(-expm1(-y))`` so large ``y`` does not overflow."""
    return y + torch.log(-torch.expm1(-y))


class LowerCholesky(nn.Module):
    """Unconstrained ``X (..., n, n)`` -> lower-triangular ``L`` with a positive diagonal.

    ``L = tril(X, -1) + diag(softplus(diag X))``: every ``X`` gives a valid Cholesky factor, so the
    covariance ``L L^T`` is positive definite whatever an optimiser does to ``X`` (softplus rather
    than ``exp``: a huge step cannot overflow the diagonal).  :meth:`right_inverse` is exact: it maps
    a Cholesky factor back to the ``X`` that reproduces it (to rounding).
    """

    def forward(self, X: Tensor) -> Tensor:
        diag = X.diagonal(dim1=-2, dim2=-1)  # (..., n)
        return X.tril(-1) + torch.diag_embed(_softplus(diag))  # (..., n, n)

    def right_inverse(self, L: Tensor) -> Tensor:
        """A lower-triangular ``L (..., n, n)`` with a positive diagonal -> ``X`` with ``forward(X) = L``.
        The upper triangle of ``L`` is ignored (it is zero for a Cholesky factor)."""
        if L.dim() < 2 or L.shape[-1] != L.shape[-2]:
            raise ValueError(f"a Cholesky factor must be (..., n, n); given {tuple(L.shape)}")
        diag = L.diagonal(dim1=-2, dim2=-1)  # (..., n)
        if validating() and not bool((diag > 0).all()):
            raise ValueError("a Cholesky factor needs a positive diagonal; given a non-positive or NaN entry")
        return L.tril(-1) + torch.diag_embed(_inverse_softplus(diag))


class Simplex(nn.Module):
    """Unconstrained logits ``X (..., K)`` -> probabilities ``softmax(X)`` along the last dim.

    :meth:`right_inverse` is ``log p`` (floored at the dtype's ``tiny`` so a zero weight gives a
    finite logit); ``softmax(log p) = p`` for any ``p`` that sums to one.
    """

    def forward(self, X: Tensor) -> Tensor:
        return torch.softmax(X, dim=-1)

    def right_inverse(self, p: Tensor) -> Tensor:
        if p.dim() < 1:
            raise ValueError("simplex weights must be (..., K); given a scalar")
        if validating() and not bool(((p >= 0) & torch.isfinite(p)).all()):
            raise ValueError("simplex weights must be finite and >= 0")
        return p.clamp_min(torch.finfo(p.dtype).tiny).log()


_PARAMETRIZATIONS = {"tril": LowerCholesky, "simplex": Simplex}


def learnable_spec(module: nn.Module) -> Dict[str, Tuple[str, ...]]:
    """``{"free": names, "tril": names, "simplex": names}`` of ``module`` (all empty when it is not learnable)."""
    spec = module.__dict__.get(_SPEC)
    return {k: tuple(spec.get(k, ())) for k in KINDS} if spec else {k: () for k in KINDS}


def is_learnable(module: nn.Module) -> bool:
    """Whether :func:`make_learnable` turned some of ``module``'s own tensors into parameters."""
    return any(learnable_spec(module).values())


def original_class(module: nn.Module) -> type:
    """``module``'s class before :mod:`torch.nn.utils.parametrize` swapped it for a generated subclass."""
    cls = type(module)
    if parametrize.is_parametrized(module):
        return cls.__bases__[0]
    return cls


def _names(x, kind: str) -> Tuple[str, ...]:
    if isinstance(x, str):
        x = (x,)
    x = tuple(x)
    bad = [n for n in x if not isinstance(n, str)]
    if bad:
        raise TypeError(f"{kind} must name tensors by str; given {bad!r}")
    return x


def make_learnable(module: nn.Module, *, free: Iterable[str] = (), tril: Iterable[str] = (),
                   simplex: Iterable[str] = ()) -> nn.Module:
    """Turn named buffers of ``module`` into parameters, in place; returns ``module``.

    Args:
        module: the model (its own tensors, not a submodule's: call it on the submodule for those).
        free: names to hold as plain ``nn.Parameter``s.
        tril: names of Cholesky factors ``(..., n, n)`` to parametrise by :class:`LowerCholesky`.
        simplex: names of probability vectors ``(..., K)`` to parametrise by :class:`Simplex`.

    The current values are kept (through ``right_inverse``); names that are already learnable as the
    same kind are left as they are, so the call is idempotent.  Raises ``ValueError`` for an unknown
    name or a name already learnable as another kind.
    """
    wanted = {"free": _names(free, "free"), "tril": _names(tril, "tril"), "simplex": _names(simplex, "simplex")}
    spec = {k: list(v) for k, v in learnable_spec(module).items()}
    seen = {}
    for kind, names in wanted.items():
        for name in names:
            if name in seen and seen[name] != kind:
                raise ValueError(f"{name!r} is named as both {seen[name]} and {kind}")
            seen[name] = kind
            other = [k for k in KINDS if k != kind and name in spec[k]]
            if other:
                raise ValueError(f"{name!r} is already learnable as {other[0]}; cannot make it {kind}")
            if name in spec[kind]:
                continue
            if name not in module._buffers and name not in module._parameters:
                own = sorted(module._buffers) + sorted(module._parameters)
                raise ValueError(f"{type(module).__name__} has no tensor {name!r} to make learnable; its own tensors: {own}")
    for kind, names in wanted.items():
        for name in names:
            if name in spec[kind]:
                continue
            value = module._buffers.pop(name, None)
            if value is None:
                value = module._parameters.pop(name)
            module._non_persistent_buffers_set.discard(name)
            module.register_parameter(name, nn.Parameter(value.detach().clone()))
            if kind in _PARAMETRIZATIONS:
                parametrize.register_parametrization(module, name, _PARAMETRIZATIONS[kind]())
            spec[kind].append(name)
    module.__dict__[_SPEC] = {k: tuple(v) for k, v in spec.items()}
    return module


def make_fixed(module: nn.Module) -> nn.Module:
    """Undo :func:`make_learnable`: every learnable tensor becomes a buffer holding its current
    (constrained) value, detached; the module gets its original class back.  Returns ``module``."""
    spec = learnable_spec(module)
    values = {}
    with torch.no_grad():
        for name in spec["tril"] + spec["simplex"]:
            values[name] = getattr(module, name).detach().clone()
            parametrize.remove_parametrizations(module, name, leave_parametrized=False)
            module._parameters.pop(name, None)
            module._buffers.pop(name, None)
        for name in spec["free"]:
            values[name] = module._parameters.pop(name).detach()
    for name, value in values.items():
        module.register_buffer(name, value)
    module.__dict__.pop(_SPEC, None)
    return module


def rebuild_learnable(plain: nn.Module, spec: Dict[str, Tuple[str, ...]], state: Dict[str, Tensor]) -> nn.Module:
    """Unpickling of a learnable module: ``plain`` (original class, values as buffers) made learnable
    again as ``spec`` says, then loaded with the pickled ``state_dict`` so the unconstrained values are
    restored bit for bit."""
    make_learnable(plain, **spec)
    plain.load_state_dict(state)
    return plain
