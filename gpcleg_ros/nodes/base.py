"""The Node every gpcleg_ros node is: typed run-time sets that name what was wrong, and a
parameters file loaded onto a running node as one change.

What rclpy does on its own, and why each is changed here (issue 12, with the real ros2cli):

- A set of a wrong type is refused with "Wrong parameter type, expected 'Type.DOUBLE' got
  'Type.STRING'" before any node callback runs. Here a value that loses nothing by conversion
  is taken (``parameters.coerce``): ``lambda 0`` is the double 0.0, ``t_filter "[]"`` an
  empty double array, and text that spells a number is that number for a double, with a note
  in the result and the log naming the text and how to spell it (``ros2 param set /gpc_hip
  lambda 1e-4``: YAML 1.1, which ros2cli uses, reads ``1e-4`` as text; rclpy's own
  ``ros2 param load`` turns every double below 1e-4 of a dump into such text). Any other
  wrong type is refused naming the parameter, the value, the declared and the received type.
- A set to the value in force of a read-only parameter (``use_sim_time``, ``rate_hz``) is
  refused, so ``ros2 param load`` of the node's own ``ros2 param dump`` fails. Here a set to
  the value in force changes nothing and succeeds, whatever the parameter.
- The ``set_parameters`` service (what ``ros2 param load`` calls, one request for the whole
  file) sets the keys one by one: a controller re-designed once per key, and an intermediate
  combination (a new N1 before its N2) could be refused. Here the keys that change are first
  tried as one atomic change (one design); only when that is refused are they set one by
  one, as rclpy does, each with its own result.

Every node also fills numpy's small-block cache once per process at construction
(``numpy_cache``), so its memory does not grow for minutes (issue 14), and limits OpenBLAS to
one thread (``common.limit_blas_threads``): its idle threads busy-wait, and with two node
processes (or two study workers) on two CPUs they took CPU from each other. Measured, the
population study (252 cases, 100 Hz): 1 / 2 workers 328 / 186 s with OpenBLAS's default
threads (1.76x), 322 / 162 s with one (1.99x), the same 1008 results to the last bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_service import ParameterService

from gpcleg_ros import parameters
from gpcleg_ros.core import jit
from gpcleg_ros.nodes import numpy_cache
from gpcleg_ros.parameters import ParameterError

#: Refused at run time when they change (a set to the value in force is accepted).
FROZEN = {"use_sim_time": "the node's clock (wall or /clock: realtime or lockstep) is fixed "
                          "at start-up"}

_UNCHANGED = object()


class _Checked(NamedTuple):
    """A parameter that passed the checks, as the declared type, and the note on a value
    taken from text ("" when there is none)."""

    param: Parameter
    note: str = ""


_BLAS_LIMITED = False


def _single_blas_thread() -> None:
    """OpenBLAS on one thread, once per process (see the module docstring): the libraries
    loaded now (numpy's, always) are limited, and ``OPENBLAS_NUM_THREADS`` (unless the user
    set it) makes one loaded later (scipy's) start with one, without importing scipy here."""
    global _BLAS_LIMITED
    if not _BLAS_LIMITED:
        import os

        from gpcleg_ros.nodes.common import limit_blas_threads
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        limit_blas_threads(1)
        _BLAS_LIMITED = True


def _warm_log_sources() -> None:
    """Read the package's loaded source files into ``linecache`` now. rclpy's logger looks
    up its caller's source line (``inspect.getframeinfo``) at every call; the first call from
    a file reads that file. The first model swap in the running 1 kHz graph took 48 ms on the
    control path (a watchdog trip), two first log lines from their files included; the
    swap's log now goes to the slack, and no first read is left for a control step."""
    import linecache
    import sys

    root = Path(__file__).resolve().parents[1]
    for mod in list(sys.modules.values()):
        f = getattr(mod, "__file__", None)
        if f and f.endswith(".py") and Path(f).resolve().is_relative_to(root):
            linecache.getlines(f)


class GpclegNode(Node):
    """rclpy's Node with typed, batched run-time parameter sets (see the module docstring).

    Takes Node's arguments; ``start_parameter_services`` starts this node's parameter
    services (rclpy's, with the set service replaced by :class:`BatchParameterService`)."""

    def __init__(self, node_name: str, *, start_parameter_services: bool = True,
                 **kwargs: Any) -> None:
        super().__init__(node_name, start_parameter_services=False, **kwargs)
        # Memory flat from the first step on (numpy_cache.py, issue 14).
        numpy_cache.fill()
        _single_blas_thread()
        _warm_log_sources()
        # The compiled kernels compiled or loaded now, not in the first control step.
        jit.warm_up()
        self._parameter_trial = False
        if start_parameter_services:
            self._parameter_service = BatchParameterService(self)

    # ------------------------------------------------------------------ checks
    def _refused(self, reason: str) -> SetParametersResult:
        updater = getattr(self, "_gpcleg_updater", None)
        if updater is not None:
            return updater.refuse(reason)
        if not self._parameter_trial:
            self.get_logger().warning(f"set_parameters refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _precheck(self, param: Parameter) -> _Checked | SetParametersResult | object:
        """``param`` coerced to its declared type (with the note on a value taken from
        text), a refusal, or _UNCHANGED (the value in force). Undeclared names and deletions
        pass through to rclpy, which refuses them."""
        if not self.has_parameter(param.name) or param.type_ == Parameter.Type.NOT_SET:
            return _Checked(param)
        descriptor = self.describe_parameter(param.name)
        declared = Parameter.Type(descriptor.type)
        value = parameters.coerce(param.value, declared)
        rule = parameters.type_rule(value, declared) if not descriptor.dynamic_typing else None
        if rule is not None:
            return self._refused(str(ParameterError(param.name, param.value, rule)))
        current = self.get_parameter_or(param.name).value \
            if param.name in self._parameters else None
        if current is not None and parameters.same_value(value, current):
            return _UNCHANGED
        if param.name in FROZEN:
            return self._refused(f"parameter '{param.name}' cannot change at run time: "
                                 f"{FROZEN[param.name]}")
        if descriptor.read_only:
            return self._refused(f"parameter '{param.name}' is read-only: set it at start-up "
                                 "(--params-file or -p)")
        spec = parameters.node_specs(self).get(param.name)
        if spec is not None:
            try:
                spec.validate(value)
            except ParameterError as exc:
                return self._refused(str(exc))
        if value is param.value:
            return _Checked(param)
        return _Checked(Parameter(param.name, declared, value),
                        parameters.text_number_note(param.name, param.value, value))

    # ------------------------------------------------------------------ sets
    def set_parameters(self, parameter_list: list[Parameter]) -> list[SetParametersResult]:
        """rclpy's ``set_parameters`` (one result per parameter; ParameterNotDeclared-
        Exception for an undeclared name), with the checks above and the keys that change
        applied as one atomic change when that is accepted."""
        results: list[SetParametersResult | None] = [None] * len(parameter_list)
        todo: list[tuple[int, _Checked]] = []
        for i, p in enumerate(parameter_list):
            r = self._precheck(p)
            if r is _UNCHANGED:
                results[i] = SetParametersResult(successful=True)
            elif isinstance(r, SetParametersResult):
                results[i] = r
            else:
                todo.append((i, r))  # type: ignore[arg-type]
        if len(todo) > 1 and all(self.has_parameter(c.param.name) for _, c in todo):
            self._parameter_trial = True
            try:
                together = super().set_parameters_atomically([c.param for _, c in todo])
            finally:
                self._parameter_trial = False
            if together.successful:
                for i, c in todo:
                    results[i] = self._noted(c.note, SetParametersResult(successful=True))
                return results  # type: ignore[return-value]
        for i, c in todo:
            results[i] = self._noted(c.note, super().set_parameters([c.param])[0])
        return results  # type: ignore[return-value]

    def _noted(self, note: str, result: SetParametersResult) -> SetParametersResult:
        """``result`` with the note on a value taken from text (ros2cli prints a successful
        set's reason after "Set parameter successful"), logged at INFO when it was set."""
        if note and result.successful:
            self.get_logger().info(note)
            result.reason = note
        return result

    def set_parameters_atomically(self, parameter_list: list[Parameter]
                                  ) -> SetParametersResult:
        """rclpy's ``set_parameters_atomically`` with the checks above: all or nothing, and
        nothing to do (success) when every value is the one in force."""
        todo: list[_Checked] = []
        for p in parameter_list:
            r = self._precheck(p)
            if isinstance(r, SetParametersResult):
                return r
            if r is not _UNCHANGED:
                todo.append(r)  # type: ignore[arg-type]
        if not todo:
            return SetParametersResult(successful=True)
        result = super().set_parameters_atomically([c.param for c in todo])
        notes = [c.note for c in todo if c.note]
        if result.successful and notes:
            for note in notes:
                self.get_logger().info(note)
            result.reason = "; ".join(notes)
        return result


class BatchParameterService(ParameterService):
    """rclpy's parameter services, but ``~/set_parameters`` hands the whole request to
    :meth:`GpclegNode.set_parameters` (rclpy's sets each key on its own), so that a loaded
    file is one change. The other five services are rclpy's."""

    def _set_parameters_callback(self, request: Any, response: Any) -> Any:
        node = self._get_node()
        params = [Parameter.from_parameter_msg(p) for p in request.parameters]
        results: list[SetParametersResult] = [
            SetParametersResult(successful=False, reason=str(ParameterNotDeclaredException(
                [p.name]))) for p in params]
        declared = [i for i, p in enumerate(params) if node.has_parameter(p.name)]
        try:
            for i, r in zip(declared, node.set_parameters([params[i] for i in declared])):
                results[i] = r
        except ParameterNotDeclaredException as exc:  # undeclared in between: as rclpy
            for i in declared:
                results[i] = SetParametersResult(successful=False, reason=str(exc))
        response.results = results
        return response

