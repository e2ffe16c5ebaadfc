"""A controller design that takes long is built off the control path.

A run-time retune builds the new controller before it may replace the old one. For most
designs that takes milliseconds, but a long GPC horizon is slow (measured on this machine:
N2 = 300 at 1 kHz 0.47 s, N2 = 1000 4.8 s): built inside the ``set_parameters`` callback, on
the executor's thread, it would stop the control loop for that long and trip the plant's
watchdog. :class:`DesignWorker` builds such a design in a worker thread while the old
controller keeps running; the node polls :meth:`DesignWorker.poll` from its control path
(a cheap ``Future.done()``) and swaps the new controller in there, between two steps.

While a design runs, the interpreter's thread switch interval is lowered
(``DESIGN_SWITCH_INTERVAL_S``): the design is Python-heavy and would otherwise hold the GIL
for the default 5 ms slices, longer than a 1 kHz period.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

#: GIL hand-over interval while a design runs in the worker thread, s (default 0.005).
DESIGN_SWITCH_INTERVAL_S = 2e-4

# The switch interval is process-wide and several controllers (composed) may design at once:
# lowered by the first running design, restored by the last.
_LOCK = threading.Lock()
_RUNNING = 0
_SAVED = sys.getswitchinterval()


def _design_started() -> None:
    global _RUNNING, _SAVED
    with _LOCK:
        if _RUNNING == 0:
            _SAVED = sys.getswitchinterval()
            sys.setswitchinterval(DESIGN_SWITCH_INTERVAL_S)
        _RUNNING += 1


def _design_ended() -> None:
    global _RUNNING
    with _LOCK:
        _RUNNING = max(0, _RUNNING - 1)
        if _RUNNING == 0:
            sys.setswitchinterval(_SAVED)


@dataclass
class DesignJob:
    """One design being built: its future and what to do with the result."""

    future: Future
    values: dict[str, Any]          # the parameter values it is built from
    previous: dict[str, Any]        # the values in force before (to revert to on failure)
    changed: frozenset[str]
    #: Set for a design that is not a parameter change (adaptation): called with the built
    #: controller, or with the exception, instead of the parameters' swap or revert.
    on_built: Callable[[Any], None] | None = None
    on_failed: Callable[[BaseException], None] | None = None


class DesignWorker:
    """At most one design at a time, in one worker thread."""

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None
        self.job: DesignJob | None = None

    @property
    def busy(self) -> bool:
        return self.job is not None

    def submit(self, build: Callable[[dict[str, Any]], Any], values: dict[str, Any],
               previous: dict[str, Any], changed: frozenset[str],
               on_built: Callable[[Any], None] | None = None,
               on_failed: Callable[[BaseException], None] | None = None) -> None:
        """Start ``build(values)`` in the worker thread."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="design")
        _design_started()
        self.job = DesignJob(self._pool.submit(build, values), values, previous, changed,
                             on_built, on_failed)

    def poll(self) -> DesignJob | None:
        """The finished job (once), else None."""
        job = self.job
        if job is None or not job.future.done():
            return None
        self.job = None
        _design_ended()
        return job

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        if self.job is not None:
            _design_ended()
            self.job = None
