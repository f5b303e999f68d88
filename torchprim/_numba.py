"""Loading torchprim's numba kernel modules (private): once, lazily, never fatally.

``import torchprim`` does not import numba; :func:`load` imports a kernel module
(:mod:`torchprim._dtw_kernels`, :mod:`torchprim._kmeans_kernels`) on its first use.  Its kernels
are compiled with ``cache=True``, and numba refuses to even define such a kernel where it finds no
folder to write the cache to (a read-only site-packages without a writable user cache and without
``NUMBA_CACHE_DIR``: ``RuntimeError: cannot cache function ...: no locator available``).  Then the
module is imported again with numba's cache in a temporary folder of this process (a warning says
so: each new process compiles again), and only if that fails too, or numba cannot be imported at
all, the callers fall back to their torch code (a warning says why).  The callers remember the
outcome (one attempt per process).
"""

from __future__ import annotations

import importlib
import sys
import tempfile
import warnings
from types import ModuleType
from typing import Optional


def load(name: str) -> Optional[ModuleType]:
    """The kernel module ``torchprim.<name>``, or ``None`` where it cannot be loaded (see the module
    docstring)."""
    full = f"{__package__}.{name}"
    try:
        module = importlib.import_module(full)
    except ImportError:  # numba is not installed (or broken): the torch code does the same work
        module = None
    except Exception as first:  # numba found no writable cache folder for cache=True kernels
        sys.modules.pop(full, None)
        try:
            import numba

            numba.config.CACHE_DIR = tempfile.mkdtemp(prefix="torchprim-numba-")
            module = importlib.import_module(full)
            warnings.warn(f"numba cannot cache torchprim's compiled kernels where it looked ({first}); they are "
                          f"cached in {numba.config.CACHE_DIR} for this process only (set NUMBA_CACHE_DIR to a "
                          f"writable folder to keep them)", RuntimeWarning, stacklevel=3)
        except Exception as second:
            sys.modules.pop(full, None)
            module = None
            warnings.warn(f"torchprim's compiled kernels ({name}) are unavailable ({second}); the slower torch code "
                          f"runs instead", RuntimeWarning, stacklevel=3)
    return module
