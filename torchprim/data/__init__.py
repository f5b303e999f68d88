"""Recorded demonstrations in: the :class:`Demonstrations` container, file formats, signal processing.

* :class:`Demonstrations` (``demonstrations.py``): variable-length demos with float64 timestamps,
  named channels with units and per-demo metadata; every model's ``fit`` takes one directly.
* :func:`load` / :func:`save` (``formats.py``): CSV, NPZ, ``.pt``, the simulator's datasets, the
  LASA handwriting ``.mat`` layout, and ROS 1 / ROS 2 bags (``rosbag.py``, through ``rosbags``).
* ``signals.py``: filtered derivatives, resampling by time, segmentation into movements, taring.

The file-format and signal modules are imported on first use (they pull SciPy and, for bags,
``rosbags``), so ``import torchprim`` stays light.
"""

from __future__ import annotations

import importlib

from .demonstrations import Demonstration, Demonstrations

__all__ = [
    # containers
    "Demonstrations",
    "Demonstration",
    # files
    "load",
    "save",
    "FORMATS",
    "DroppedRowsWarning",
    "from_sim_dataset",
    "read_bag",
    # signals
    "derivatives",
    "resample",
    "uniform_times",
    "segment",
    "split",
    "tare",
]

_LAZY = {
    "load": "formats",
    "save": "formats",
    "FORMATS": "formats",
    "from_sim_dataset": "formats",
    "DroppedRowsWarning": "formats",
    "read_bag": "rosbag",
    "derivatives": "signals",
    "resample": "signals",
    "uniform_times": "signals",
    "segment": "signals",
    "split": "signals",
    "tare": "signals",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # later lookups skip this hook
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
