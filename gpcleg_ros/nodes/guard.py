"""The node boundary: no exception in a callback ever ends a node's process.

An exception that escapes an rclpy callback ends ``spin`` and with it the process: one bad
message would stop a controller for good and leave its joint braked. Every callback of the
package's nodes is wrapped by :meth:`CallbackGuard.wrap` with the name of the input it serves.
An exception there is caught, counted, logged (ERROR, the first one per input and then every
``LOG_EVERY``-th) and kept for ``/diagnostics``: the node's status is ERROR naming the input
and the error for ``ERROR_HOLD_S`` after the last one, then recovers by itself. What the
caller does about the input (drop it, hold the last good one, go safe) stays the caller's:
``on_error`` is called with the input name and the exception.

During shutdown (the context is no longer ok) an exception is the shutdown itself (a publish
on a dead context): it is dropped quietly, not reported, and the spin loop ends as the
context says. Let through, the EventsExecutor would log it as FATAL with a traceback, and a
Ctrl-C would look like a crash. The package's executables do not get there on a signal:
common.ShutdownSignals replaces rclpy's handler, the spin returns between two callbacks and
the context is shut down only after the nodes are destroyed. It still happens when something
else shuts the context down while a callback runs (an rclpy.shutdown() from another thread,
or rclpy's own signal handler in a program that kept it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import wraps
from typing import Any, TypeVar

from rclpy.node import Node

F = TypeVar("F", bound=Callable[..., Any])

#: An input's status stays ERROR this long after its last exception, s (wall clock).
ERROR_HOLD_S = 2.0
#: After the first exception of an input, every LOG_EVERY-th is logged (a flood of bad
#: messages must not become a flood of log lines).
LOG_EVERY = 1000


class CallbackGuard:
    """Catches and reports exceptions of one node's callbacks (see the module docstring)."""

    def __init__(self, node: Node,
                 on_error: Callable[[str, BaseException], None] | None = None) -> None:
        self._node = node
        self._on_error = on_error
        self.errors: dict[str, int] = {}
        self.last_error = ""
        self._last_wall = -1.0

    def wrap(self, input_name: str, fn: F) -> F:
        """``fn`` with its exceptions caught and reported as errors of ``input_name``."""
        @wraps(fn)
        def guarded(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - the node boundary: nothing escapes
                if not self._node.context.ok():
                    return None   # the shutdown itself (module docstring)
                self.report(input_name, exc)
                return None
        return guarded  # type: ignore[return-value]

    def report(self, input_name: str, exc: BaseException) -> None:
        """Count, log and keep an exception of ``input_name`` (also for callers that catch)."""
        n = self.errors.get(input_name, 0) + 1
        self.errors[input_name] = n
        self.last_error = f"{input_name}: {type(exc).__name__}: {exc}"[:500]
        self._last_wall = time.monotonic()
        if n == 1 or n % LOG_EVERY == 0:
            self._node.get_logger().error(
                f"exception in the {input_name} callback ({n} so far), input dropped, node "
                f"keeps running: {type(exc).__name__}: {exc}")
        if self._on_error is not None:
            try:
                self._on_error(input_name, exc)
            except Exception as inner:  # noqa: BLE001 - the reaction must not escape either
                self._node.get_logger().error(f"error handler for {input_name} failed: "
                                              f"{type(inner).__name__}: {inner}")

    @property
    def total(self) -> int:
        """Exceptions caught so far, all inputs."""
        return sum(self.errors.values())

    def active(self) -> bool:
        """An exception was caught within the last ERROR_HOLD_S."""
        return self._last_wall >= 0.0 and time.monotonic() - self._last_wall < ERROR_HOLD_S

    def values(self) -> dict[str, object]:
        """Diagnostics values: counts per input and the last error."""
        return {"callback_errors": self.total, "last_callback_error": self.last_error}
