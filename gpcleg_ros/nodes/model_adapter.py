"""model_adapter: the model re-identified while the leg walks, published to the controllers.

Issue 11's adaptive mode. The node listens to ``/joint_states`` (angles, efforts) and the
controllers' ``/hip/command`` and ``/knee/command`` (it commands nothing), keeps the last
``window_s`` of them (core ``adaptation.WalkingWindow``) and every ``interval_s`` of stamp time
fits both stages on that window (core ``adaptation.estimate``: the identifier's closed-loop
identification from walking, ``identification.identify_from_walking``). Each result goes out
on ``/hip/model_update`` and ``/knee/model_update`` (std_msgs/Float64MultiArray, the schema in
conversions.model_update_message): the SISO model of the joint, the nine stage-1 parameters,
their uncertainties and the window. A fit the data do not support (a parameter the walking
does not determine, an ill-conditioned window) is refused by name: nothing is published, the
reason goes to /diagnostics (WARN) and the log. Every estimate and every refusal is reported
on /diagnostics at once (the estimate's values with their uncertainties), besides the
periodic report.

The controllers decide (nodes/adaptation_input.py): a GPC controller with
``adaptation.enabled`` swaps only an update that passes its guards. ``enabled`` here (run
time) stops or restarts the estimates.

Lockstep (``use_sim_time``): the fit runs in the state's callback, so a run is deterministic
(~20 ms per fit at 1 kHz on a 3.3 s window, measured on this machine). Realtime: in a worker
thread on a copy of the window (nodes/design_worker.py lowers the GIL switch interval
meanwhile), so the state callbacks keep their pace.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.adaptation import ModelUpdate, WalkingWindow, estimate
from gpcleg_ros.core.identification import IdentificationError
from gpcleg_ros.core.leg import JOINTS, PHI_NAMES
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.base import GpclegNode
from gpcleg_ros.nodes.design_worker import DesignWorker
from gpcleg_ros.nodes.guard import CallbackGuard
from gpcleg_ros.nodes.model_adapter_params import AdapterConfig, adapter_specs
from gpcleg_ros.parameters import RuntimeUpdater, declare, to_dataclass

#: The window's buffer holds this many more states than window_s at rate_hz (jitter).
_SLACK = 1.02


class ModelAdapterNode(GpclegNode):
    """Sliding-window re-identification from walking; publishes model updates."""

    def __init__(self, node_name: str = "model_adapter", *,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs: Any) -> None:
        super().__init__(node_name, parameter_overrides=list(parameter_overrides or []), **kwargs)
        self._specs = adapter_specs()
        values = declare(self, self._specs)
        common.check_parameter_files(self, self._specs, kwargs)  # unknown keys, no section
        self.config = to_dataclass(AdapterConfig, self._specs, values)
        self.enabled = self.config.enabled
        self.interval_ns = int(self.config.interval_s * 1e9)
        self._updater = RuntimeUpdater(self, self._specs, values, self._apply_runtime)
        self.lockstep = common.uses_sim_time(self)
        cap = int(math.ceil(self.config.window_s * self.config.rate_hz * _SLACK))
        self.window = WalkingWindow(cap)
        self._span_ns = int(self.config.window_s * 1e9)
        self._fit_kwargs: dict[str, float] = {"regularization": self.config.regularization}
        if self.config.cutoff_hz > 0:
            self._fit_kwargs["cutoff_hz"] = self.config.cutoff_hz
        self._worker = DesignWorker()
        self._first_ns: int | None = None
        self._last_fit_ns: int | None = None
        # Counters and the last result, on /diagnostics.
        self.estimates = 0
        self.refusals = 0
        self.last_refusal = ""
        self.last_fit_ms = 0.0
        self.bad_inputs = 0
        self.last: tuple[ModelUpdate, ModelUpdate] | None = None
        self._last_refused = False      # the latest attempt was refused
        self._reader = cv.RawJointStateReader(JOINTS, require_effort=True, field="joint_states")
        self._pubs = [self.create_publisher(Float64MultiArray, common.model_update_topic(j),
                                            common.MODEL_UPDATE_QOS) for j in JOINTS]
        self._diag_pub = self.create_publisher(DiagnosticArray, common.DIAGNOSTICS_TOPIC,
                                               common.DIAGNOSTICS_QOS)
        self.guard = CallbackGuard(self)
        wrap = self.guard.wrap
        self._state_sub = self.create_subscription(JointState, common.JOINT_STATES_TOPIC,
                                                   wrap("/joint_states", self._on_state),
                                                   common.STATE_SUB_QOS, raw=True)
        self._cmd_subs = [self.create_subscription(
            JointState, common.command_topic(j),
            wrap(common.command_topic(j), lambda m, j=i: self._on_command(j, m)),
            common.COMMAND_QOS, raw=True) for i, j in enumerate(JOINTS)]
        self._diag_timer = common.steady_timer(self, self.config.diagnostics_period_s,
                                               wrap("diagnostics timer", self.publish_diagnostics))

    def _apply_runtime(self, values: dict[str, Any], changed: frozenset[str]) -> None:
        self.enabled = bool(values["enabled"])
        self.interval_ns = int(values["interval_s"] * 1e9)
        self.get_logger().info(f"estimates {'on' if self.enabled else 'off'}, every "
                               f"{values['interval_s']:g} s")

    # ---- inputs ---------------------------------------------------------------------------
    def _on_state(self, msg: bytes) -> None:
        try:
            s = self._reader.read(msg)
        except cv.MessageError as exc:
            self.bad_inputs += 1
            self.last_refusal = f"state refused: {exc}"
            return
        self.window.push_state(s.stamp_ns, (float(s.position[0]), float(s.position[1])),
                               (float(s.effort[0]), float(s.effort[1])))
        if self._first_ns is None:
            self._first_ns = s.stamp_ns
        if self._worker.job is not None:
            self._poll()
        if not self.enabled or self._worker.busy:
            return
        if s.stamp_ns - self._first_ns < self._span_ns:
            return      # the window is not full yet
        if self._last_fit_ns is not None and s.stamp_ns - self._last_fit_ns < self.interval_ns:
            return
        self._last_fit_ns = s.stamp_ns
        # The commands answering this state are not in yet: the window ends one state back.
        t_ns, q, eff, u = self.window.arrays()
        record = (t_ns[:-1], q[:-1], eff[:-1], u[:-1])
        if self.lockstep:
            t0 = time.perf_counter()
            try:
                result = estimate(*record, **self._fit_kwargs)
            except IdentificationError as exc:
                self._refused(exc, time.perf_counter() - t0)
                return
            self._publish(result, time.perf_counter() - t0)
            return
        t0 = time.perf_counter()
        self._worker.submit(lambda _v: (estimate(*record, **self._fit_kwargs),
                                        time.perf_counter() - t0), {}, {}, frozenset())

    def _on_command(self, j: int, msg: bytes) -> None:
        try:
            cmd = cv.read_command_raw(msg, JOINTS[j])
        except cv.MessageError as exc:
            self.bad_inputs += 1
            self.last_refusal = f"command refused: {exc}"
            return
        self.window.push_command(j, cmd.stamp_ns, cmd.value)

    # ---- results --------------------------------------------------------------------------
    def _poll(self) -> None:
        job = self._worker.poll()
        if job is None:
            return
        try:
            result, dt = job.future.result()
        except IdentificationError as exc:
            self._refused(exc, 0.0)
            return
        self._publish(result, dt)

    def _refused(self, exc: Exception, dt_s: float) -> None:
        self.refusals += 1
        self.last_fit_ms = dt_s * 1e3
        self.last_refusal = str(exc)
        # Logged when estimates turn refused (every refusal is on /diagnostics)
        log = self.get_logger().debug if self._last_refused else self.get_logger().warning
        self._last_refused = True
        log(f"estimate refused, nothing published: {exc}")
        self.publish_diagnostics()

    def _publish(self, result: tuple[ModelUpdate, ModelUpdate], dt_s: float) -> None:
        self.estimates += 1
        self.last_fit_ms = dt_s * 1e3
        self.last = result
        for pub, update in zip(self._pubs, result):
            pub.publish(cv.model_update_message(update))
        turned = self.estimates == 1 or self._last_refused
        self._last_refused = False
        self.publish_diagnostics()   # every update on /diagnostics too, at once
        if turned:
            self.get_logger().info(
                f"model update {self.estimates} published (window "
                f"{result[0].window_start_ns * 1e-9:.3f} - {result[0].window_end_ns * 1e-9:.3f} "
                "s): " + ", ".join(f"{u.joint}: a={u.model.inertia_kgm2:.4g} "
                                   f"b={u.model.damping_Nms:.4g} c={u.model.stiffness_Nm:.4g}"
                                   for u in result))

    # ---- diagnostics ----------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        """The estimates so far and the last one, or why the last was refused."""
        values: dict[str, object] = {
            "estimates": self.estimates, "refused": self.refusals,
            "last_refusal": self.last_refusal, "bad_inputs": self.bad_inputs,
            "enabled": self.enabled, "window_s": self.config.window_s,
            "interval_s": self.interval_ns * 1e-9, "last_fit_ms": f"{self.last_fit_ms:.1f}",
            "window_samples": self.window.size}
        level, message = cv.OK, "estimating" if self.enabled else "off"
        if self.last is not None:
            h, k = self.last
            values.update({f"{u.joint} model a b c": " ".join(f"{v:.5g}" for v in
                                                               u.model.as_array())
                           for u in self.last})
            values.update({n: f"{v:.5g} +- {sd:.2g}" for n, v, sd in
                           zip(PHI_NAMES, h.phi, h.phi_std)})
            values["condition_number"] = f"{h.condition_number:.4g}"
        if self._last_refused:
            level = cv.WARN
            message = f"last estimate refused: {self.last_refusal}"
        if self.guard.active():
            level, message = cv.ERROR, f"callback error: {self.guard.last_error}; {message}"
        values.update(self.guard.values())
        status = cv.Status(f"{self.get_name()}: adaptation", level, message, values)
        self._diag_pub.publish(cv.encode_diagnostic_array(
            max(self.get_clock().now().nanoseconds, 0), [status]))

    def destroy_node(self) -> None:
        self._worker.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Console entry point: ``model_adapter --ros-args -p rate_hz:=1000.0``."""
    return common.run_nodes([ModelAdapterNode], args, "model adaptation from walking")


if __name__ == "__main__":
    sys.exit(main())
