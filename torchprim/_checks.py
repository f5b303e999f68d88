"""Input checks shared by every public entry point (private).

The rules, stated once (README § Conventions):

* **dtype.** torchprim computes in ``float32`` or ``float64`` and returns the dtype of its inputs.
  Integer and bool tensors (and Python numbers / lists / NumPy arrays) are converted to the
  reference dtype (the model's, else torch's default).  ``float16`` / ``bfloat16`` are refused
  with a ``TypeError`` (the Cholesky factorisations and solves have no half kernels on the CPU and
  too little precision for covariances); convert with ``.float()`` first.  Complex input is
  refused with a ``TypeError`` (torch would silently drop the imaginary part).
* **Types.** Strings, ``None`` where a value is required, and other non-numeric objects give a
  ``TypeError`` that names the argument.  Values out of range (non-finite, non-positive, wrong
  shape) give a ``ValueError`` that states what was expected and what was given.
* **Value checks** (a tensor's values: finite, positive, in range, positive definite) run only while
  validation is on (``torchprim.set_validate_args`` / ``torchprim.validate_args``, see
  :mod:`torchprim._validation`); guard each with ``if validating():``.  Structural checks (type,
  dtype, shape, device, Python numbers) always run.
"""

from __future__ import annotations

import math
import numbers
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from . import _validation
from ._validation import validating

__all__ = [
    "FLOAT_DTYPES",
    "check_dtype",
    "as_real",
    "real_number",
    "positive_int",
    "check_finite",
    "validating",
    "describe",
    "check_generator",
    "check_flag",
    "broadcast_shapes",
]

FLOAT_DTYPES = (torch.float32, torch.float64)


def describe(x) -> str:
    """A short description of a given value for error messages."""
    if torch.is_tensor(x):
        return f"a {x.dtype} tensor of shape {tuple(x.shape)}"
    if isinstance(x, (list, tuple)):
        return f"a {type(x).__name__} of length {len(x)}"
    return f"{x!r}" if isinstance(x, (numbers.Number, str, type(None))) else f"a {type(x).__name__}"


def check_dtype(t: Tensor, name: str) -> Tensor:
    """Refuse complex and half-precision tensors (``TypeError``); see the module docstring."""
    if t.is_complex():
        raise TypeError(f"{name} is complex ({t.dtype}); expected real values (float32 or float64)")
    if t.dtype in (torch.float16, torch.bfloat16):
        raise TypeError(
            f"{name} is {t.dtype}; torchprim computes in float32 or float64 (Cholesky factorisations "
            f"have no half kernels): convert it with .float() or .double()"
        )
    return t


def as_real(x, name: str, *, like: Optional[Tensor] = None, dtype: Optional[torch.dtype] = None) -> Tensor:
    """``x`` as a real floating tensor on ``like``'s device.

    Floating tensors and NumPy arrays keep their dtype unless ``dtype`` or ``like`` is given (then
    they are cast to it); integer / bool values, Python numbers and lists take ``dtype``, else
    ``like.dtype``, else torch's default.  Python numbers are converted exactly (never through
    float32).  Raises ``TypeError`` for strings, ``None``, complex or half input.
    """
    if x is None or isinstance(x, (str, bytes)):
        raise TypeError(f"{name} must be a tensor or an array of numbers; given {describe(x)}")
    if not torch.is_tensor(x):
        # through NumPy: Python floats become float64 there (torch.as_tensor would round them to float32
        # first, so 0.02 against float64 data would arrive as 0.0199999995), and strings / objects show
        # up as a dtype kind instead of an obscure error
        is_array = hasattr(x, "__array__")
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError) as e:
            raise TypeError(f"{name} must be a tensor or an array of numbers; given {describe(x)} ({e})") from None
        if arr.dtype.kind not in "biufc":
            raise TypeError(f"{name} must be a tensor or an array of numbers; given {describe(x)} (dtype {arr.dtype})")
        if arr.dtype.kind == "c":
            raise TypeError(f"{name} is complex; expected real values (float32 or float64)")
        if arr.dtype == np.float16:
            raise TypeError(f"{name} is float16; torchprim computes in float32 or float64: convert it first")
        x = torch.from_numpy(np.array(arr, copy=True))
        if not is_array and dtype is None and like is None and x.is_floating_point():
            x = x.to(torch.get_default_dtype())  # Python numbers / lists: torch's default dtype
    check_dtype(x, name)
    target = dtype if dtype is not None else (like.dtype if like is not None else None)
    if target is None and not x.is_floating_point():
        target = torch.get_default_dtype()
    if target is not None and x.dtype != target:
        x = x.to(target)
    if like is not None and x.device != like.device:
        x = x.to(like.device)
    return x


def real_number(x, name: str, *, positive: bool = False, nonnegative: bool = False, finite: bool = True,
                allow_none: bool = False) -> Optional[float]:
    """A Python ``float`` from a real number or a 0-d real tensor.

    ``TypeError`` for anything else (lists, strings, bools, complex); ``ValueError`` when it is not
    finite (unless ``finite=False``), not ``> 0`` (``positive``) or not ``>= 0`` (``nonnegative``).
    """
    if x is None and allow_none:
        return None
    if torch.is_tensor(x):
        if x.numel() != 1 or x.dim() > 1:
            raise TypeError(f"{name} must be a number; given {describe(x)}")
        check_dtype(x, name)
        if x.dtype == torch.bool:
            raise TypeError(f"{name} must be a number; given a bool tensor")
        x = x.item()
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"{name} must be a real number; given {describe(x)}")
    v = float(x)
    if finite and not math.isfinite(v):
        raise ValueError(f"{name} must be finite; given {v}")
    if math.isnan(v):
        raise ValueError(f"{name} must not be NaN")
    if positive and not v > 0:
        raise ValueError(f"{name} must be > 0; given {v}")
    if nonnegative and not v >= 0:
        raise ValueError(f"{name} must be >= 0; given {v}")
    return v


def positive_int(x, name: str, *, minimum: int = 1) -> int:
    """An ``int >= minimum`` (bools and floats refused with a ``TypeError``)."""
    if isinstance(x, bool) or not isinstance(x, numbers.Integral):
        raise TypeError(f"{name} must be an int >= {minimum}; given {describe(x)}")
    if x < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}; given {x}")
    return int(x)


def check_finite(t: Tensor, name: str) -> Tensor:
    """``ValueError`` when ``t`` holds NaN or inf.  A value check (a host sync): it runs only while
    validation is on (:mod:`torchprim._validation`)."""
    if _validation._VALIDATE and not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name} contains {bad} NaN or inf value(s); expected finite values")
    return t


def broadcast_shapes(*shapes) -> torch.Size:
    """``torch.broadcast_shapes`` for the few short shapes of a control step, in plain Python (~1.5 us
    against ~8 us for torch's, whose generic path dominates a per-step call); raises ``RuntimeError``
    like it.  Shapes are host metadata: no sync, and traceable by ``torch.compile``."""
    nd = max(len(s) for s in shapes)
    out = [1] * nd
    for shape in shapes:
        off = nd - len(shape)
        for i, n in enumerate(shape):
            o = out[off + i]
            if n != o:
                if o == 1:
                    out[off + i] = n
                elif n != 1:
                    raise RuntimeError(f"shapes {[tuple(s) for s in shapes]} do not broadcast")
    return torch.Size(out)


def check_generator(generator, name: str = "generator"):
    """``None`` or a ``torch.Generator`` (``TypeError`` otherwise, e.g. for a seed given as an int)."""
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"{name} must be a torch.Generator or None (seed one with torch.Generator().manual_seed(n)); "
                        f"given {describe(generator)}")
    return generator


def check_flag(x, name: str) -> bool:
    """A Python bool (``TypeError`` otherwise)."""
    if not isinstance(x, bool):
        raise TypeError(f"{name} must be True or False; given {describe(x)}")
    return x
