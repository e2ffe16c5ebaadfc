"""A GPC controller's adaptation input (issue 11): model updates from ``model_adapter``.

``/<joint>/model_update`` (std_msgs/Float64MultiArray, conversions.model_update_message)
carries a model the adapter estimated from walking. With ``adaptation.enabled`` (settable at
run time) the controller takes it only when:

1. it comes from an allowed writer (``adaptation.writers``, default ``model_adapter``; the
   input is pinned to one writer as the state input is, nodes/pinned_input.py, per
   ``writer_pinning``), and is this joint's schema, finite (conversions.read_model_update);
2. core ``adaptation.judge_update`` passes it: physical values, uncertainties within
   ``adaptation.max_rel_uncertainty``, a change from the model in force larger than
   ``adaptation.min_change_sigma`` uncertainties and ``adaptation.min_change_rel`` but within
   ``adaptation.max_change_ratio`` of it, and at least ``adaptation.min_interval_s`` (stamp
   time) after the last swap;
3. the new design builds and its loop is stable on the new model (the controller's own design
   checks, as for a retune). lambda is rescaled with the inertia (core
   ``adaptation.rescale_lambda``) so the loop keeps its speed; the feedforward's phi is
   replaced only when a feedforward is in force.

Then it swaps (bumpless: the new controller takes over the old one's memory, and for
``adaptation.blend_s`` the command is blended from the old controller's to the new one's),
sets its own model parameters to the model in force (so ``ros2 param get`` tells the truth),
logs it and reports on /diagnostics at once. A refused update changes nothing and is reported
(WARN) with its reason. In realtime the design is built off the control path
(nodes/design_worker.py), in lockstep in the callback (the run stays deterministic).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.adaptation import ModelUpdate, SwapRules, judge_update, rescale_lambda
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.pinned_input import PinnedInput, pinning_on
from gpcleg_ros.parameters import ParameterError, Spec, boolean, floating, string_list

if TYPE_CHECKING:
    from gpcleg_ros.nodes.gpc_controller import GpcControllerNode

#: Run-time parameters of the adaptation input: rules only, no redesign when they change.
ADAPTATION_PARAMETERS = frozenset({
    "adaptation.enabled", "adaptation.min_interval_s", "adaptation.min_change_sigma",
    "adaptation.min_change_rel", "adaptation.max_rel_uncertainty",
    "adaptation.max_change_ratio", "adaptation.blend_s"})


def adaptation_specs() -> list[Spec]:
    """The adaptation input's parameters (defaults: core adaptation.SwapRules)."""
    r = SwapRules()
    return [
        Spec("adaptation.enabled", False, "take model updates from /<joint>/model_update "
             "(model_adapter); settable at run time", boolean()),
        Spec("adaptation.min_interval_s", r.min_interval_s, "least stamp time between two "
             "model swaps", floating(ge=0.0), unit="s"),
        Spec("adaptation.min_change_sigma", r.min_change_sigma, "an update is taken only if "
             "a value changes by more than this many of its uncertainties", floating(ge=0.0)),
        Spec("adaptation.min_change_rel", r.min_change_rel, "... and by more than this "
             "fraction of the value in force", floating(ge=0.0)),
        Spec("adaptation.max_rel_uncertainty", r.max_rel_uncertainty, "an update with a value "
             "more uncertain than this fraction of it is refused", floating(gt=0.0)),
        Spec("adaptation.max_change_ratio", r.max_change_ratio, "an update that changes the "
             "inertia a, the stiffness c or phi1 - phi5 by more than this factor is refused",
             floating(gt=1.0)),
        Spec("adaptation.writers", ["model_adapter"], "node names allowed to publish this "
             "controller's model updates", string_list(nonempty=True, unique=True),
             read_only=True),
        Spec("adaptation.blend_s", 0.2, "after a swap the command goes from the old "
             "controller's to the new one's over this time (0: at once)", floating(ge=0.0),
             unit="s"),
    ]


class AdaptationInput:
    """Subscription, guards, counters and the swap of one GPC controller node."""

    def __init__(self, node: GpcControllerNode, values: dict[str, Any]) -> None:
        self._node = node
        self.topic = common.model_update_topic(node.joint)
        self.set_rules(values)
        self.received = 0
        self.ignored = 0          # adaptation off
        self.refused = 0
        self.swaps = 0
        self.last_refusal = ""
        self.last_swap_ns: int | None = None
        self.last_update: ModelUpdate | None = None
        #: Every swap: (stamp ns, a, b, c, lambda).
        self.history: list[tuple[int, float, float, float, float]] = []
        self._pending: ModelUpdate | None = None   # realtime: its design is being built
        self._announce = common.StagedJob()        # after a swap: parameters, log, report
        self.adopt_ms = 0.0       # time the last swap took on the control path
        self.max_adopt_ms = 0.0
        self.pin = PinnedInput(
            node, Float64MultiArray, self.topic, common.MODEL_UPDATE_QOS, self._on_pinned,
            allowed=tuple(values["adaptation.writers"]), on_foreign=self._on_foreign,
            wrap=node.guard.wrap,
            enabled=pinning_on(values["writer_pinning"], node.lockstep))

    def set_rules(self, values: dict[str, Any]) -> None:
        self.enabled = bool(values["adaptation.enabled"])
        self.rules = SwapRules(values["adaptation.min_interval_s"],
                               values["adaptation.min_change_sigma"],
                               values["adaptation.min_change_rel"],
                               values["adaptation.max_rel_uncertainty"],
                               values["adaptation.max_change_ratio"])
        self.blend_ns = int(values["adaptation.blend_s"] * 1e9)

    def _refuse(self, reason: str, alarm: bool = True) -> None:
        """Count and keep the reason; ``alarm``: also WARN (log and /diagnostics). Not for the
        refusals of normal operation (no supported change, the rate limit), which come about
        once per estimate once the model is right and are only counted."""
        self.refused += 1
        self.last_refusal = reason
        if alarm:
            self._node._alarm(cv.WARN, f"model update refused: {reason}; the model in force "
                              "stays")

    def _on_foreign(self, name: str, count: int) -> None:
        pinned = (f"pinned to {self.pin.pinned_node!r}" if self.pin.pinned_node else
                  f"allowed: {', '.join(self.pin.allowed)}")
        self._node._alarm(cv.ERROR, f"foreign writer {name!r} on {self.topic} refused "
                          f"({count} messages); {pinned}")

    def _on_pinned(self, data: bytes, _name: str, _gid: bytes) -> bool:
        """A message from an allowed writer: True once it decoded (the writer is pinned)."""
        try:
            msg = deserialize_message(data, Float64MultiArray)
        except Exception as exc:  # noqa: BLE001 - rclpy raises a bare RuntimeError on bad CDR
            self.received += 1
            self._refuse(f"undecodable message: {exc}")
            return False
        return self._on_update(msg)

    def _on_update(self, msg: Float64MultiArray) -> bool:
        node = self._node
        self.received += 1
        try:
            update = cv.read_model_update(msg, node.joint)
        except cv.MessageError as exc:
            self._refuse(str(exc))
            return False
        self.last_update = update
        if not self.enabled:
            self.ignored += 1
            return True
        if self._pending is not None or node._designer.busy or self._announce.busy:
            self._refuse("the previous design or swap is still in progress")
            return True
        d = node.controller.design
        phi = node.controller.ff_phi
        stamp = node._last_stamp_ns if node._last_stamp_ns is not None else update.window_end_ns
        reason = judge_update(update, d.model, phi, stamp, self.last_swap_ns, self.rules)
        if reason is not None:
            self._refuse(reason, alarm=not reason.startswith(("no change", "rate limit")))
            return True
        values = node.parameter_values
        a_old = float(values["model_inertia_kgm2"])
        values.update({"model_inertia_kgm2": update.model.inertia_kgm2,
                       "model_damping_Nms": update.model.damping_Nms,
                       "model_stiffness_Nm": update.model.stiffness_Nm,
                       "lambda": rescale_lambda(values["lambda"], a_old,
                                                update.model.inertia_kgm2)})
        if values["feedforward_phi"]:
            values["feedforward_phi"] = [float(x) for x in update.phi]
        if node.lockstep:
            try:
                new = node._build(values)
                node._check_horizon(new.preview_samples)
            except (ParameterError, ValueError) as exc:
                self._refuse(f"the new design: {exc}")
                return True
            self._adopt(new, values, update)
            return True
        self._pending = update
        node._designer.submit(node._build, values, node.parameter_values,
                              frozenset(values), on_built=lambda new: self._built(new, values),
                              on_failed=self._failed)
        return True

    def _built(self, new: Any, values: dict[str, Any]) -> None:
        update, self._pending = self._pending, None
        if update is not None:
            self._adopt(new, values, update)

    def _failed(self, exc: BaseException) -> None:
        self._pending = None
        self._refuse(f"the new design: {exc}")

    def _adopt(self, new: Any, values: dict[str, Any], update: ModelUpdate) -> None:
        """The swap, on the control path: only what the next step needs (microseconds). What
        follows (the parameters, the log, the report) is staged into the slack after the next
        commands (:meth:`slack_stage`; in lockstep at once): in the running 1 kHz graph a swap
        done in one go took 1.5 - 3 ms, and 48 ms the first time (the log's source lookup),
        and tripped the plant's 50 ms watchdog."""
        t0 = time.perf_counter()
        node = self._node
        old = node.controller
        if node._started:
            new.take_over(old)        # bumpless: the new design continues old's memory
        node.controller = new
        # No input rule depends on the model: the rest of a retune's swap (_swap_in) is not
        # needed here.
        node.on_controller_replaced(values)
        stamp = node._last_stamp_ns
        if stamp is not None and node._started:
            node.begin_retire(old, stamp + node._ts_ns, self.blend_ns)
        self.last_swap_ns = stamp if stamp is not None else update.window_end_ns
        self.swaps += 1
        m = update.model
        self.history.append((self.last_swap_ns, m.inertia_kgm2, m.damping_Nms, m.stiffness_Nm,
                             float(values["lambda"])))
        self.adopt_ms = (time.perf_counter() - t0) * 1e3
        self.max_adopt_ms = max(self.max_adopt_ms, self.adopt_ms)
        self._announce.start(self._announce_stages(values, update), run=False)
        if node.lockstep:
            self._announce.finish()

    def slack_stage(self) -> bool:
        """One stage of a swap's announcement, in a slack of the control loop; False when
        there is none."""
        if not self._announce.busy:
            return False
        self._announce.step()
        return True

    def _announce_stages(self, values: dict[str, Any], update: ModelUpdate) -> Iterator[None]:
        node = self._node
        # The parameters tell the model in force; set without a second design (the node's
        # _reverting flag makes _apply_runtime leave the controller as it is).
        keys = ("model_inertia_kgm2", "model_damping_Nms", "model_stiffness_Nm", "lambda",
                "feedforward_phi")
        node._reverting = True
        try:
            node.set_parameters([Parameter(k, value=values[k]) for k in keys])
        finally:
            node._reverting = False
        yield
        m = update.model
        node.get_logger().info(
            f"adapted: model a={m.inertia_kgm2:.5g} b={m.damping_Nms:.4g} c={m.stiffness_Nm:.4g} "
            f"lambda={values['lambda']:.4g} (window {update.window_start_ns * 1e-9:.3f} - "
            f"{update.window_end_ns * 1e-9:.3f} s), swap {self.swaps}")
        yield
        node.publish_diagnostics()

    def values(self) -> dict[str, object]:
        """/diagnostics values."""
        out: dict[str, object] = {
            "adaptation": "on" if self.enabled else "off", "model_updates": self.received,
            "model_updates_ignored": self.ignored, "model_updates_refused": self.refused,
            "model_swaps": self.swaps, "last_model_update_refusal": self.last_refusal,
            "last_model_swap_s": "" if self.last_swap_ns is None
            else f"{self.last_swap_ns * 1e-9:.3f}",
            "max_swap_step_Nm": f"{self._node.max_swap_step_Nm:.4g}",
            "max_swap_ms": f"{self.max_adopt_ms:.2f}",
            "model_update_writer": self.pin.pinned_node,
            "foreign_model_updates_refused": self.pin.stats.refused_total}
        return out
