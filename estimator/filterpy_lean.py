"""``filterpy.kalman.KalmanFilter`` without loading ``scipy.stats`` in the control process.

``import filterpy`` imports every filterpy subpackage; two of them (``filterpy.stats`` for its
distributions, ``filterpy.discrete_bayes`` through ``scipy.ndimage``) import ``scipy.stats``:
44 MB of resident memory and ~0.5 s of start-up, a quarter of the controller's footprint. The
linear filter needs none of it: ``filterpy/kalman/kalman_filter.py`` takes ``logpdf`` from
``filterpy.stats`` and calls it only when someone reads a log-likelihood (this estimator never does).

:func:`kalman_filter_class` therefore executes that one file of filterpy (and ``filterpy.common``,
which it imports) under its own module name, with stand-ins for its parent packages while it runs,
and a ``filterpy.stats`` stand-in whose ``logpdf`` imports the real module on its first call: a
caller that does read a likelihood gets the same value. The stand-ins leave ``sys.modules`` at once,
so a later ``import filterpy`` (the trainer, a notebook) loads the real packages, which take the
already loaded ``filterpy.kalman.kalman_filter``: the class is the same object either way. If
filterpy was already imported, this is a plain import.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from typing import Any

_STAND_IN = "_ultraslow_stand_in"
_MODULE = "filterpy.kalman.kalman_filter"


def _real_stats() -> types.ModuleType:
    mod = sys.modules.get("filterpy.stats")
    if mod is None or getattr(mod, _STAND_IN, False):
        sys.modules.pop("filterpy.stats", None)
        mod = importlib.import_module("filterpy.stats")
    return mod


def _logpdf(*args: Any, **kwargs: Any) -> Any:
    """``filterpy.stats.logpdf``, imported on the first call."""
    return _real_stats().logpdf(*args, **kwargs)


def _stand_in(name: str, path: list[str] | None = None) -> types.ModuleType:
    mod = types.ModuleType(name, f"Stand-in for {name} while {_MODULE} is imported (estimator.filterpy_lean).")
    setattr(mod, _STAND_IN, True)
    if path is not None:
        mod.__path__ = path  # a package: its submodules are found in the real folder
    return mod


def kalman_filter_class() -> type:
    """``filterpy.kalman.KalmanFilter``, imported without ``scipy.stats`` (module docstring)."""
    loaded = sys.modules.get(_MODULE)
    if loaded is None and "filterpy" in sys.modules:
        loaded = importlib.import_module(_MODULE)
    if loaded is None:
        spec = importlib.util.find_spec("filterpy")
        if spec is None or not spec.submodule_search_locations:
            raise ImportError("filterpy is not installed (pip install filterpy)")
        root = list(spec.submodule_search_locations)
        stats = _stand_in("filterpy.stats")
        stats.logpdf = _logpdf  # type: ignore[attr-defined]
        stand_ins = {
            "filterpy": _stand_in("filterpy", root),
            "filterpy.kalman": _stand_in("filterpy.kalman", [f"{p}/kalman" for p in root]),
            "filterpy.stats": stats,
        }
        sys.modules.update(stand_ins)
        try:
            loaded = importlib.import_module(_MODULE)
        finally:
            for name, mod in stand_ins.items():
                if sys.modules.get(name) is mod:
                    del sys.modules[name]
    return loaded.KalmanFilter  # type: ignore[no-any-return]


__all__ = ["kalman_filter_class"]
