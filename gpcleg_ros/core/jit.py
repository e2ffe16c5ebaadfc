"""Optional compilation of the core's per-step kernels with numba (``pip install .[fast]``).

The kernels (core/plant_kernels.py, core/gpc.py ``_gpc_kernel``, core/leg.py
``inverse_dynamics_point`` and ``feedforward_point``, core/sensors.py ``_sample``) are plain
Python on floats, tuples and float64 arrays, the subset numba compiles. :func:`kernel`
compiles one when numba can be imported and returns it unchanged otherwise, so the package runs without numba and numba is
only an extra. Both give the same numbers, bit for bit (test/core/test_jit.py runs the closed
loop both ways): numba compiles without ``fastmath`` (no reassociation, no fused multiply-add),
calls the same libm ``sin`` / ``cos`` as CPython's ``math``, and routes ``np.dot`` to the same
BLAS ``ddot`` as numpy's ``@``.

Why numba and not hand-written C or vectorised numpy: the loop is sequential (each step needs
the last), and on (2,)-arrays numpy's per-call overhead is the cost (core/plant.py). Measured
on this machine (bench/bench_core_costs.py, bench/RESULTS.md session 7): a 1 ms plant step
38 -> 11 us (its arithmetic alone, ``LegPlant.advance``, 29 -> 5.6 us), a 1 kHz GPC+I step
10 -> 3.9 us, a 1 kHz closed-loop step of the core 71 -> 22 us; numba is a well-kept library,
wheels exist for every platform ROS 2 Jazzy supports, and the kernels stay readable Python.

``GPCLEG_JIT`` (environment, read once at import): ``auto`` (default; numba if importable),
``off`` / ``0`` (never: the pure-Python path, e.g. to compare the two), ``on`` / ``1``
(required: ImportError naming the cause if numba cannot be imported).
Compiled code is cached on disk (numba's ``cache=True``: next to the module, or in the user's
cache directory where that is read-only), so only the first process on a machine compiles
(about 10 s). numba keys that cache on the file of each function only, so **a kernel calls
only kernels of its own module**: a call into another file would keep a stale copy of the
callee when that file changes.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

_SETTING = os.environ.get("GPCLEG_JIT", "auto").strip().lower()
if _SETTING not in ("auto", "on", "1", "off", "0"):
    raise ImportError(f"GPCLEG_JIT = {_SETTING!r}: must be auto, on (1) or off (0)")

_numba: Any = None
if _SETTING not in ("off", "0"):
    try:
        import numba as _numba
    except ImportError as exc:
        if _SETTING in ("on", "1"):
            raise ImportError(f"GPCLEG_JIT = {_SETTING!r} but numba cannot be imported ({exc}); "
                              "install it with pip install numba (the [fast] extra)") from exc

#: True when the kernels are compiled with numba.
ENABLED: bool = _numba is not None
#: What runs the kernels: "numba <version>" or "python".
BACKEND: str = f"numba {_numba.__version__}" if ENABLED else "python"


def kernel(fn: F) -> F:
    """``fn`` compiled with numba (no fastmath, cached on disk) when :data:`ENABLED`, else
    ``fn`` itself. The pure-Python function stays reachable as ``.py_func`` either way."""
    if not ENABLED:
        fn.py_func = fn  # type: ignore[attr-defined]
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)


def record_maker(cls: type) -> Callable[..., Any]:
    """A positional constructor for the frozen dataclass ``cls`` for the per-step hot paths:
    the same instance as ``cls(*values)`` (values in field order, every field given; no
    ``__post_init__``), built without the per-field ``object.__setattr__`` of a frozen
    dataclass's ``__init__`` (measured: a 9-field PlantState 3.0 -> 1.9 us)."""
    from dataclasses import fields

    names = tuple(f.name for f in fields(cls))
    new = object.__new__

    def make(*values: Any) -> Any:
        obj = new(cls)
        obj.__dict__.update(zip(names, values))
        return obj

    make.__doc__ = f"{cls.__name__}(*values) without the frozen dataclass's per-field setattr."
    return make


_warmed = False


def warm_up() -> float:
    """Run every kernel once with the argument types the package passes it, so that numba
    compiles (or loads from its cache) now, not in the first control step: a cold compile
    takes seconds, and inside a realtime callback that is seconds of lost steps (the plant's
    watchdog would brake the leg). Once per process; returns the seconds it took (0 after the
    first call, and without numba). Called by every node at construction (nodes/base.py)."""
    global _warmed
    if _warmed or not ENABLED:
        _warmed = True
        return 0.0
    import time

    import numpy as np

    from gpcleg_ros.core.gpc import FAST_GPC, GpcIController, feedforward_command
    from gpcleg_ros.core.leg import LegParams
    from gpcleg_ros.core.plant import LegPlant

    t0 = time.perf_counter()
    plant = LegPlant(dt_s=0.001)
    plant.advance([0.0, 0.0])
    plant.state  # noqa: B018 - the records too
    plant._motor(0, 0.0)
    ctl = GpcIController(*FAST_GPC["hip"])
    w = np.zeros((ctl.preview_samples + 1, 2))
    ctl.step(0.0, np.ascontiguousarray(w[:, 0]), 0.0)
    phi = tuple(float(x) for x in LegParams().phi())
    feedforward_command(phi, FAST_GPC["hip"][0], 0, w, 0.001)  # a C-contiguous window
    feedforward_command(phi, FAST_GPC["hip"][0], 0, w[::2], 0.001)  # any other layout
    _warmed = True
    return time.perf_counter() - t0
