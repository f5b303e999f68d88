"""The validation switch: value checks of torchprim's inputs, on by default (public via ``torchprim``).

Two kinds of input checks
-------------------------
* **Structural checks always run.**  Types, dtypes, shapes, devices, argument names, Python numbers
  (``tau=0.5``, ``n_basis=20``): they read only metadata the host already has, so they cost no device
  synchronisation and work under ``torch.func`` transforms and ``torch.compile``.
* **Value checks run only while validation is on.**  Whether a *tensor's values* are finite, positive,
  in range, positive definite (the Cholesky retries with jitter of
  :func:`torchprim.psd_safe_cholesky`), increasing (timestamps), or sum to one.  Each of these reads
  the tensor on the host: on a GPU it makes the device wait, under ``torch.func.vmap`` it is
  "data-dependent control flow" and fails, and under ``torch.compile`` it breaks the graph.

Turn validation off where the inputs are known to be good and the call is hot: a control loop, a
training step, code under ``vmap`` / ``grad`` / ``torch.compile``.  Keep it on while developing and
whenever data come from outside (files, sensors).  With validation off a bad value is not caught:
a NaN propagates, a covariance that is not positive definite gives a meaningless factor instead of
a ``ValueError`` -- the same contract as ``torch.distributions`` with ``validate_args=False``.

    torchprim.set_validate_args(False)          # process-wide
    with torchprim.validate_args(False):        # for a block (restores the previous value)
        ...

The flag is one process-wide setting (like ``torch.distributions``'), read when a call runs, so a
compiled function is specialised (and guarded) on the value it was compiled with.
"""

from __future__ import annotations

from contextlib import ContextDecorator

__all__ = ["set_validate_args", "get_validate_args", "validate_args", "validating"]

_VALIDATE = True


def set_validate_args(value: bool) -> None:
    """Switch the value checks on (default) or off process-wide; see the module docstring."""
    global _VALIDATE
    if not isinstance(value, bool):
        raise TypeError(f"set_validate_args expects True or False; given {value!r}")
    _VALIDATE = value


def get_validate_args() -> bool:
    """Whether value checks run now."""
    return _VALIDATE


def validating() -> bool:
    """Whether value checks run now (the library's internal spelling of :func:`get_validate_args`)."""
    return _VALIDATE


class validate_args(ContextDecorator):
    """Context manager (and decorator) that sets validation for a block and restores it afterwards.

    ``with torchprim.validate_args(False): ...`` or ``@torchprim.validate_args(False)`` on a function.
    Nesting works; the previous value comes back even when the block raises.
    """

    def __init__(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise TypeError(f"validate_args expects True or False; given {value!r}")
        self.value = value
        self._previous = []

    def __enter__(self) -> "validate_args":
        self._previous.append(get_validate_args())
        set_validate_args(self.value)
        return self

    def __exit__(self, *exc) -> bool:
        set_validate_args(self._previous.pop())
        return False
