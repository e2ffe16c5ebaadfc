"""Shared base of the joint controller nodes (gpc_controller, pid_controller); not an executable.

One node drives one joint. Per state on /joint_states (stamp t):

1. decode the state (serialized, conversions.RawJointStateReader; a bad state is counted and
   skipped);
2. take the reference w(t), w(t+Ts), ..., w(t+P Ts) (P = the controller's preview samples)
   from the latest /gait_reference, resampled onto the controller's own grid with cubic
   Hermite interpolation (core ``gait.HermiteSpline``);
3. ``u = controller.step(y, w, u_ff)`` (core JointController), optionally with the reference
   feedforward of the stage-1 model (GPC only);
4. publish ``/<joint>/command`` (JointState, ``effort=[u]``) stamped t, the answered state's
   stamp.

Voltage command mode. The torque demand becomes a winding voltage through
``actuator.torque_to_voltage`` with the joint's motor as the node's ``<joint>_motor.*``
parameters give it (the plant's parameter names: one ``/**`` section of the parameters file
configures both, see :func:`motor_specs`) and the measured velocity (back-EMF). The controller
steps with its torque limits narrowed to what the voltage-limited drive can deliver at that
velocity (``actuator.voltage_mode_torque_limits``), so the voltage stays within the supply and
the anti-windup (GPC memory, integrators) holds the torque actually applied instead of winding
up while the voltage is clipped.

Reference handling. A message is resampled onto the controller sample times it covers (the
grid is the state stamps, t0 + k Ts), on demand, a chunk at a time; a step then only slices
that table. Because the reference points sit on a global grid (gait_reference), any message
covering [t, t+P Ts] gives the same numbers, bit for bit. In realtime a message that arrives
while the loop runs is taken in the slack after the next commands (see _on_reference).

- lockstep (use_sim_time true): if no received message covers [t, t+P Ts] yet, the answer is
  deferred until one arrives (counted as "deferred"), so the command never depends on
  message timing.
- realtime: a reference that does not cover the horizon (stale, late or stopped) is not
  extrapolated: the last reference point is held beyond the end of the latest message
  (Hermite resampling holds end positions), and every such step is counted and reported on
  /diagnostics (WARN). Before any reference has arrived the controller holds the joint's
  first measured position.

Duplicates. A state whose stamp equals the last answered one (the plant re-sent it because a
command was lost) is answered with the same command again without stepping the controller;
an older stamp is ignored. So a re-send never changes the controller's state.

Run-time parameter changes (gains, model, limits) are validated, the new controller is built
first and swapped in only if that succeeds (bumpless: reset to the last measured angle and the
last command); otherwise set_parameters is refused with the reason and nothing changes.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.actuator import DriveMode, torque_to_voltage, voltage_mode_torque_limits
from gpcleg_ros.core.gait import HermiteSpline, smoothstep
from gpcleg_ros.core.gpc import ControlOutput, JointController
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.core.reference_check import ReferenceImplausible, ReferenceLimits, check_reference
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.base import GpclegNode
# The shared parameters live in their own module; their names are re-exported here, where
# they were first defined.
from gpcleg_ros.nodes.controller_params import (  # noqa: F401
    INPUT_PARAMETERS, MOTOR_FIELDS, ControllerCommon, _param_value, check_torque_limits,
    controller_common_specs, default_torque_limit, input_safety_specs, joint_named_by,
    joint_spec, motor_from, motor_specs, reference_limits, resolve_joint)
from gpcleg_ros.nodes.design_worker import DesignWorker
from gpcleg_ros.nodes.guard import CallbackGuard
from gpcleg_ros.nodes.pinned_input import PinnedInput, pinning_on
from gpcleg_ros.parameters import ParameterError, RuntimeUpdater, Spec, declare


@dataclass
class _Segment:
    """One received reference and its table on the controller grid."""

    seg: cv.ReferenceSegment
    t_s: np.ndarray          # (m,) point times relative to the node's epoch, s
    spline: HermiteSpline    # through the points, on t_s
    start_ns: int = 0        # seg.start_ns / seg.end_ns as ints (the per-step coverage test)
    end_ns: int = 0
    k_first: int = 0         # first controller-grid index in the table
    table: np.ndarray | None = None  # (n, 2) w on grid k_first .. k_first + n - 1
    filled: int = 0          # rows of the table resampled so far (filled on demand)
    grid_key: tuple[int, int] | None = None  # (offset_ns, ts_ns) the table was built for


#: Reference table rows resampled at a time beyond what a step needs (JointControllerNode._fill).
TABLE_CHUNK = 50
#: Realtime: the next rows of a table are resampled in a slack once fewer than this many
#: resampled rows are left beyond what the step needs (JointControllerNode._prefill_stage).
PREFILL_MARGIN = TABLE_CHUNK // 2
#: A refused input or a re-initialisation stays on /diagnostics this long, s (wall clock).
ALARM_HOLD_S = 2.0
#: Of a gap of lost states, at most this many (the last ones) are stepped through (_catch_up):
#: more than the histories of a second-order model with a T filter of order 3 hold.
CATCH_UP_MAX_PERIODS = 6


class JointControllerNode(GpclegNode):
    """Base class: subclasses provide the parameter specs and build the core controller."""

    #: Used in diagnostics and logs ("gpc", "pid").
    kind = "controller"
    #: The subclass's run-time parameters that are rules of its inputs (no redesign).
    rule_parameters: frozenset[str] = frozenset()

    def __init__(self, node_name: str, *, joint: str | None = None,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs: Any) -> None:
        overrides = list(parameter_overrides or [])
        if joint is not None:
            overrides.append(Parameter("joint", value=joint))
        super().__init__(node_name, parameter_overrides=overrides, **kwargs)
        # The joint decides the other defaults (paper values per joint): resolve it first,
        # from the parameter (any source) or the node's name (after remapping); no default.
        given = self._parameter_overrides.get("joint")
        joint_value = resolve_joint(self.get_name(), None if given is None else given.value)
        declare(self, [joint_spec(joint_value)])
        self.joint = joint_value
        self.joint_index = JOINTS.index(joint_value)
        # The motor next: the torque limits default to its peak torque.
        motor = motor_from(declare(self, motor_specs(joint_value)), joint_value)
        self._specs = [joint_spec(joint_value)] + \
            controller_common_specs(joint_value, motor) + self.controller_specs(joint_value)
        values = declare(self, self._specs)
        common.check_parameter_files(self, self._specs, kwargs)  # unknown keys, no section
        check_torque_limits(values)
        self.common = self._common_from(values)
        self.lockstep = common.uses_sim_time(self)
        self.sample_time_s = 1.0 / self.common.rate_hz
        self._ts_ns = cv.seconds_to_ns(self.sample_time_s)
        self.voltage_mode = self.common.command_mode == DriveMode.VOLTAGE.value
        self._motor = self.common.motor   # read-only parameters: fixed for the node's life
        self.controller: JointController = self._build(values)
        self._updater = RuntimeUpdater(self, self._specs, values, self._apply_runtime)

        # State of the loop.
        # The per-step topics go serialized (conversions: the CDR fast path).
        self._reader = cv.RawJointStateReader(JOINTS, require_effort=False,
                                              field="joint_states")
        self._msg_reader = cv.JointStateReader(JOINTS, require_effort=False,
                                               field="joint_states")
        self._writer = cv.RawCommandWriter(self.joint)
        self.last_command = 0.0
        self._segments: list[_Segment] = []
        # Realtime: a reference that came while stepping, taken in stages (_reference_stages)
        self._ref_job = common.StagedJob()
        self._prefill_due: _Segment | None = None  # a table whose next rows are due soon
        self._prefill_rows = 0
        self._epoch_ns: int | None = None
        self._grid_offset_ns: int | None = None
        self._last_stamp_ns: int | None = None
        self._pending: tuple[int, float, float] | None = None
        self._last_y = 0.0
        self._last_u = 0.0
        self._hold_y: float | None = None
        self._started = False
        # Counters reported on /diagnostics.
        self.answered = 0
        self.deferred = 0
        self.duplicates = 0
        self.reference_held = 0
        self.no_reference = 0
        self.bad_states = 0
        self.bad_references = 0
        self.last_error = ""
        self.saturated_steps = 0
        self.period_mismatches = 0
        self.bad_stamps = 0
        self.implausible_references = 0
        self.reinits = 0              # re-initialised from the measured state (gap, restart)
        self.controller_resets = 0    # the core reset itself (a non-finite internal value)
        self.last_reinit = ""
        self._alarm_wall = -1.0       # monotonic time of the last input refusal, s
        self._alarm_level = cv.OK
        self._alarm_text = ""
        self._stamp_tol_ns = int(values["stamp_tolerance_s"] * 1e9)
        self._gap_ns = int(values["state_gap_s"] * 1e9)
        self._max_points = int(values["reference.max_points"])
        self._ref_limits = reference_limits(values, self.joint, self._motor)
        self._designer = DesignWorker()
        self._reverting = False
        self._blend: tuple[int, int, float] | None = None   # (start ns, end ns, angle rad)
        # A controller being replaced (adaptation): its command blended into the new one's
        # (old controller, start ns, end ns); see _retire_blend.
        self._retiring: tuple[JointController, int, int] | None = None
        #: The largest change a blend added to a sample-to-sample command step, N m (torque):
        #: |(u_k - u_k-1) - (u_old,k - u_old,k-1)| over every blend (the swaps' own bump
        #: against the retiring controller's own step).
        self.max_swap_step_Nm = 0.0
        self._blend_prev: tuple[float, float] | None = None   # (u out, u old) last blend sample
        self._last_torque = 0.0       # the last torque command, N m (before volts)
        self.caught_up = 0            # lost states the controller stepped through
        self._blend_ns = int(values["reinit_blend_s"] * 1e9)
        self._step_time_sum = 0.0
        self._step_time_max = 0.0
        self._held_since_diag = 0
        self._ref_ok = True

        topic = self.common.command_topic or common.command_topic(self.joint)
        self._cmd_pub = self.create_publisher(JointState, topic, common.COMMAND_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, common.DIAGNOSTICS_TOPIC,
                                               common.DIAGNOSTICS_QOS)
        # Serialized too (conversions.read_trajectory_raw): ~50 us per reference instead of
        # ~350 us for building and reading the message object.
        # Every callback goes through the guard (nodes/guard.py): an exception is reported and
        # the input dropped, never the end of the process.
        self.guard = CallbackGuard(self)
        wrap = self.guard.wrap
        self._ref_sub = self.create_subscription(JointTrajectory, self.common.reference_topic,
                                                 wrap("reference", self._on_reference),
                                                 common.REFERENCE_QOS, raw=True)
        # The state input is pinned to one writer, the plant (nodes/pinned_input.py); it
        # answers the newest state of a drain only, as the former depth-1 subscription did.
        self._state_pin = PinnedInput(
            self, JointState, self.common.state_topic, common.STATE_SUB_QOS,
            self._on_pinned_state, allowed=tuple(v for v in values["state_writers"] if v),
            on_foreign=self._on_foreign_state, wrap=wrap,
            release_after_s=values["state_gap_s"], newest_only=True,
            enabled=pinning_on(values["writer_pinning"], self.lockstep))
        self._state_sub = self._state_pin.doorbell
        self._state_gid: bytes | None = None
        self._diag_due = False
        self._report = common.StagedJob()   # realtime: a report's stages, one per slack
        self._diag_timer = common.steady_timer(self, self.common.diagnostics_period_s,
                                               wrap("diagnostics timer", self._on_diag_timer))

    # ---- subclass interface --------------------------------------------------------------
    def controller_specs(self, joint: str) -> list[Spec]:
        """The controller's own parameters (defaults for ``joint``)."""
        raise NotImplementedError

    def build_controller(self, values: dict[str, Any], sample_time_s: float,
                         u_min: float, u_max: float) -> JointController:
        """Build the core controller from validated values; raise ValueError naming the
        parameter when the combination is invalid."""
        raise NotImplementedError

    def feedforward(self, w_both: np.ndarray, ctl: JointController | None = None) -> float:
        """Feedforward torque for this sample, N m (w_both: (P+1, 2) reference) of ``ctl``
        (default the controller in force). Default 0."""
        return 0.0

    def controller_summary(self) -> dict[str, object]:
        """Extra diagnostics values of the subclass."""
        return {}

    # ---- parameters ----------------------------------------------------------------------
    def _common_from(self, values: dict[str, Any]) -> ControllerCommon:
        fields = {f: values[f] for f in ControllerCommon.__dataclass_fields__ if f != "motor"}
        return ControllerCommon(**fields, motor=motor_from(values, values["joint"]))

    def _build(self, values: dict[str, Any]) -> JointController:
        return self.build_controller(values, self.sample_time_s, values["u_min_Nm"],
                                     values["u_max_Nm"])

    def _apply_runtime(self, values: dict[str, Any], changed: frozenset[str]) -> None:
        if self._reverting:
            return   # a refused off-path design: the old controller never left
        check_torque_limits(values)
        limits = reference_limits(values, self.joint, self._motor)
        if changed <= INPUT_PARAMETERS | self.rule_parameters:
            # Only what the node believes of its inputs: the controller stays as it is.
            self._set_input_rules(values, limits)
            return
        if self._designer.busy:
            raise ParameterError(", ".join(sorted(changed)), {k: values[k] for k in changed},
                                 "a design is being built off the control path: set it again "
                                 "once that one is in force or refused (/diagnostics)")
        self._check_horizon(self.preview_of(values))
        if self.slow_design(values) and not self.lockstep:
            # Built in a worker thread; the old controller runs until it is ready (poll in
            # _answer). Lockstep builds it here: the run waits, and stays deterministic.
            self._designer.submit(self._build, values, self._updater.values, changed)
            self.get_logger().info(f"designing the new {self.kind} controller off the "
                                   f"control path ({', '.join(sorted(changed))}); the current "
                                   "one runs until it is ready")
            return
        self._swap_in(self._build(values), values, changed)  # raises: refused, old one stays

    def _swap_in(self, new: JointController, values: dict[str, Any],
                 changed: frozenset[str]) -> None:
        if self._started:
            # Bumpless: the new design continues from the old one's signal memory (core
            # take_over), not from rest, so the first command after the swap does not jump.
            new.take_over(self.controller)
        self.controller = new
        self._set_input_rules(values, reference_limits(values, self.joint, self._motor))
        self.common = self._common_from(values)
        self.on_controller_replaced(values)
        self.get_logger().info(f"new {self.kind} controller in use ({', '.join(sorted(changed))})")

    def _poll_design(self) -> None:
        """Swap in a design finished off the control path, or revert its parameters."""
        job = self._designer.poll()
        if job is None:
            return
        try:
            new = job.future.result()
            self._check_horizon(new.preview_samples)
        except Exception as exc:  # noqa: BLE001 - ValueError, or MemoryError from the worker
            if job.on_failed is not None:
                job.on_failed(exc)
                return
            self._alarm(cv.WARN, f"run-time change refused after its design: {exc}; "
                        f"parameters {', '.join(sorted(job.changed))} set back")
            self._reverting = True
            try:
                self.set_parameters([Parameter(k, value=_param_value(job.previous[k]))
                                     for k in sorted(job.changed)])
            finally:
                self._reverting = False
            return
        if job.on_built is not None:
            job.on_built(new)
            return
        # Input rules set while the design ran stay as they are now: only the job's own
        # changes are taken from its values.
        values = self._updater.values
        values.update({k: job.values[k] for k in job.changed})
        self._swap_in(new, values, job.changed)

    def slow_design(self, values: dict[str, Any]) -> bool:
        """True when building from ``values`` takes long enough to go off the control path
        (subclasses; default never)."""
        return False

    def preview_of(self, values: dict[str, Any]) -> int:
        """Reference samples ahead that a controller built from ``values`` needs."""
        return 0

    def _set_input_rules(self, values: dict[str, Any], limits: ReferenceLimits) -> None:
        self._ref_limits = limits
        self._stamp_tol_ns = int(values["stamp_tolerance_s"] * 1e9)
        self._gap_ns = int(values["state_gap_s"] * 1e9)
        self._max_points = int(values["reference.max_points"])
        self._state_pin.release_after_s = values["state_gap_s"]
        self._blend_ns = int(values["reinit_blend_s"] * 1e9)
        self.input_rules_changed(values)

    def input_rules_changed(self, values: dict[str, Any]) -> None:
        """Hook: the subclass's rule parameters (``rule_parameters``) may have changed."""

    def slack_stage(self) -> bool:
        """Hook: one stage of the subclass's own off-path work in this slack (after the
        reference's and the table's, before the report's); False when it has none."""
        return False

    def _check_horizon(self, preview: int) -> None:
        """Refuse a controller whose preview (samples) reaches past what the reference covers
        ahead of now (realtime: it would hold the reference's end for good, every step
        stale)."""
        if not self._segments or self._last_stamp_ns is None:
            return
        segs = self._segments
        ahead_ns = segs[-1].end_ns - self._last_stamp_ns
        if len(segs) >= 2:
            # The coverage ahead saws down by one publish interval between two messages; the
            # horizon must fit at its low point, or every cycle would end on a held reference.
            # A message reaches one spacing back from the time it was sent: the next one comes
            # an interval later, when this one covers its end minus that much.
            s = segs[-1].seg
            interval = max(0, segs[-1].start_ns - segs[-2].start_ns)
            back = int(s.times_ns[1] - s.times_ns[0])
            ahead_ns = min(ahead_ns, segs[-1].end_ns - (segs[-1].start_ns + back + interval))
        need_ns = preview * self._ts_ns
        if need_ns > ahead_ns:
            name = "n2" if self.kind == "gpc" else "preview"
            raise ParameterError(name, preview,
                                 f"the horizon {need_ns * 1e-9:g} s (N2 Ts) is longer than the "
                                 f"reference covers ahead of now at its least ({ahead_ns * 1e-9:g} "
                                 "s): "
                                 "raise gait_reference horizon_s first")

    def on_controller_replaced(self, values: dict[str, Any]) -> None:
        """Hook for subclasses that keep derived state (e.g. feedforward)."""

    @property
    def parameter_values(self) -> dict[str, Any]:
        """Validated parameter values in force."""
        return self._updater.values

    # ---- reference -----------------------------------------------------------------------
    def _on_reference(self, msg: bytes | JointTrajectory) -> None:
        """A reference, serialized (the subscription is raw) or a message.

        Realtime, once stepping: kept as it came and taken in stages (_reference_stages), each
        right after a command of this controller, in the slack of that period, and only after
        every other command it sends (odd or even ones, by joint), so that two controllers in
        one process never both spend a period's slack on it. Doing it when it arrives (~1 ms
        per controller in the running 1 kHz graph, measured) could fall between a state and
        its command and make that step miss. The steps in between use the previous message,
        which still covers them (the points sit on one global grid: the numbers are the
        same). Lockstep and before the first state: taken at once."""
        if self.lockstep or not self._started:
            self._accept_reference(msg)
            return
        self._take_backlog()   # an older one still waiting: finish it now
        self._ref_job.start(self._reference_stages(msg), run=False)

    def _reference_stages(self, msg: bytes | JointTrajectory) -> Iterator[None]:
        """One waiting reference, yielding between its stages. Their costs in the running
        composed 1 kHz graph (53 points, measured with timers around each): decoding 0.35 ms,
        the plausibility checks 0.14 ms, the spline 0.12 ms, the table 0.21 ms; in two stages
        (read, then resample) a stage took 0.4-0.8 ms, which with the period's steps (~0.56
        ms composed) left a 1 ms period too little for the next tick (issue 14)."""
        seg = self._decode_reference(msg)
        if seg is None:
            return
        yield
        if not self._plausible_reference(seg):
            return
        yield
        new = self._segment(seg)
        yield
        self._install_segment(new)

    @property
    def reference_waiting(self) -> bool:
        """A reference came while stepping and is not in use yet (stages left to run)."""
        return self._ref_job.busy

    def _take_backlog(self) -> None:
        """Finish the waiting reference, if any, at once."""
        self._ref_job.finish()

    def _backlog_stage(self) -> bool:
        """One stage of the waiting reference, after a command in this controller's turn;
        True when it ran one."""
        if not self._ref_job.busy or self.answered % 2 != self.joint_index % 2:
            return False
        self._ref_job.step()
        return True

    def _prefill_stage(self) -> bool:
        """Resample the next rows of the table in use, in this controller's turn, before a
        step needs them; True when it did. In the step that first needed them they cost
        ~0.2 ms between the state and its command (every TABLE_CHUNK steps, measured in the
        running 1 kHz graph)."""
        s = self._prefill_due
        if s is None or self.answered % 2 != self.joint_index % 2:
            return False
        self._prefill_due = None
        if s.table is None or s.grid_key is None:
            return False
        self._fill(s, self._prefill_rows + PREFILL_MARGIN)
        return True

    def _accept_reference(self, msg: bytes | JointTrajectory) -> None:
        """Read, check and store one reference message at once (refused: counted and
        reported): the stages of _reference_stages in one go."""
        for _ in self._reference_stages(msg):
            pass

    def _decode_reference(self, msg: bytes | JointTrajectory) -> cv.ReferenceSegment | None:
        """The message as arrays, or None when malformed (counted and reported)."""
        try:
            return cv.read_trajectory_raw(msg, JOINTS, exact=True) if isinstance(msg, bytes) \
                else cv.read_trajectory(msg, JOINTS, exact=True)
        except cv.MessageError as exc:
            self.bad_references += 1
            self.last_error = f"reference refused: {exc}"
            self._alarm(cv.WARN, self.last_error, log=self.bad_references == 1)
            return None

    def _plausible_reference(self, seg: cv.ReferenceSegment) -> bool:
        """True when a decoded reference is plausible for this leg and this node's clock;
        False when refused (counted and reported)."""
        try:
            # Plausible for this leg, or refused whole (the previous one stays in force);
            # bounded positions, speeds and spacing also keep every later interpolation
            # finite (core.reference_check).
            check_reference((seg.times_ns - seg.times_ns[0]).astype(np.float64) * 1e-9,
                            seg.positions, seg.velocities, self._ref_limits)
            if len(seg.times_ns) > self._max_points:
                raise ReferenceImplausible(
                    f"{len(seg.times_ns)} points, more than reference.max_points = "
                    f"{self._max_points}")
            now = self._judging_time_ns()
            tol = self._stamp_tol_ns
            if now is not None and (seg.end_ns < now - tol or seg.start_ns > now + tol):
                raise ReferenceImplausible(
                    f"its points span [{seg.start_ns * 1e-9:.3f}, {seg.end_ns * 1e-9:.3f}] s, "
                    f"not within {tol * 1e-9:g} s of this node's clock ({now * 1e-9:.3f} s)")
        except ReferenceImplausible as exc:
            self.implausible_references += 1
            self.last_error = f"reference refused (implausible): {exc}"
            self._alarm(cv.WARN, self.last_error,
                        log=self.implausible_references == 1 or
                        self.implausible_references % 100 == 0)
            return False
        return True

    def _segment(self, seg: cv.ReferenceSegment) -> _Segment:
        """A read reference with its spline (no table yet)."""
        if self._epoch_ns is None:
            self._epoch_ns = seg.start_ns
        t_s = (seg.times_ns - self._epoch_ns).astype(np.float64) * 1e-9
        return _Segment(seg, t_s, HermiteSpline(t_s, seg.positions, seg.velocities),
                        seg.start_ns, seg.end_ns)

    def _install_segment(self, new: _Segment) -> None:
        """Lay out the table of ``new``, put it in use, answer a deferred state."""
        if self._grid_offset_ns is not None:
            # Resample now, between steps, not in the first step that needs it (the same
            # table either way: it depends only on the segment and the grid).
            self._table(new)
        self._segments.append(new)
        del self._segments[:-3]  # the newest few are enough (they overlap)
        if self._pending is not None:
            stamp, y, dq = self._pending
            if self._covering(stamp) is not None:
                self._pending = None
                self._answer(stamp, y, dq)

    def _table(self, s: _Segment) -> None:
        """Lay out segment ``s``'s table on the controller grid (every sample time it covers)
        and resample the rows the next steps need.

        The rest is resampled on demand, ``TABLE_CHUNK`` rows at a time (``_fill``): a segment
        is superseded by the next message long before its end, and resampling all of it at
        once (~640 rows at 1 kHz, ~100-400 us) held up the executor every 100 ms, a missed
        step each time with all nodes in one process."""
        off, ts = self._grid_offset_ns or 0, self._ts_ns
        k_first = -((-(s.seg.start_ns - off)) // ts)   # ceil
        k_last = (s.seg.end_ns - off) // ts            # floor
        s.k_first = k_first
        s.grid_key = (off, ts)
        s.table = np.empty((max(0, k_last - k_first + 1), 2))
        s.filled = 0
        need = self.controller.preview_samples + 1
        if self._last_stamp_ns is not None:
            need += max(0, (self._last_stamp_ns - off) // ts - k_first)
        self._fill(s, need)

    def _fill(self, s: _Segment, rows: int) -> None:
        """Resample the table of ``s`` up to at least ``rows`` rows (plus a chunk ahead)."""
        assert s.table is not None and s.grid_key is not None
        lo, hi = s.filled, min(s.table.shape[0], rows + TABLE_CHUNK)
        if hi <= lo:
            return
        off, ts = s.grid_key
        q_ns = off + np.arange(s.k_first + lo, s.k_first + hi, dtype=np.int64) * ts
        tq = (q_ns - self._epoch_ns).astype(np.float64) * 1e-9
        s.table[lo:hi], _ = s.spline(tq)
        s.filled = hi

    def _covering(self, stamp_ns: int) -> _Segment | None:
        """Newest segment whose table covers [stamp, stamp + P Ts] on the controller grid."""
        end = stamp_ns + self.controller.preview_samples * self._ts_ns
        segs = self._segments
        for i in range(len(segs) - 1, -1, -1):
            s = segs[i]
            if s.start_ns <= stamp_ns and end <= s.end_ns:   # ReferenceSegment.covers
                return s
        return None

    def _window(self, stamp_ns: int) -> np.ndarray | None:
        """(P+1, 2) reference at stamp + j Ts, or None when no message covers it."""
        s = self._covering(stamp_ns)
        if s is None:
            return None
        n = self.controller.preview_samples + 1
        off = self._grid_offset_ns or 0
        if (stamp_ns - off) % self._ts_ns == 0:
            if s.grid_key != (off, self._ts_ns):
                self._table(s)
            i = (stamp_ns - off) // self._ts_ns - s.k_first
            if i + n > s.filled:
                self._fill(s, i + n)   # normally done ahead, in a slack (_prefill_stage)
            if s.filled - (i + n) < PREFILL_MARGIN and s.filled < s.table.shape[0]:
                self._prefill_due, self._prefill_rows = s, i + n
            w = s.table[i:i + n]
            if w.shape[0] == n:
                return w
        # Off-grid stamp (plant rate differs): resample this window directly.
        q_ns = stamp_ns + np.arange(n, dtype=np.int64) * self._ts_ns
        tq = (q_ns - self._epoch_ns).astype(np.float64) * 1e-9
        w, _ = s.spline(tq)
        return w

    def _held_window(self, stamp_ns: int, y: float) -> np.ndarray:
        """Realtime fallback: hold the last reference point (or the first measured angle)."""
        n = self.controller.preview_samples + 1
        if not self._segments:
            self.no_reference += 1
            hold = self._hold_y if self._hold_y is not None else y
            w = np.zeros((n, 2))
            w[:, self.joint_index] = hold
            return w
        s = self._segments[-1]
        q_ns = stamp_ns + np.arange(n, dtype=np.int64) * self._ts_ns
        tq = (q_ns - self._epoch_ns).astype(np.float64) * 1e-9
        w, _ = s.spline(tq)
        return w

    # ---- state -> command ----------------------------------------------------------------
    def _on_pinned_state(self, data: bytes, _name: str, gid: bytes) -> bool:
        """A state of the pinned (or a candidate) writer; True when it was valid."""
        return self._on_state(data, gid)

    def _on_foreign_state(self, name: str, count: int) -> None:
        """A state from another writer than the pinned plant was refused."""
        self._alarm(cv.ERROR, f"foreign writer '{name}' on {self.common.state_topic} refused "
                    f"({count} messages); pinned to '{self._state_pin.pinned_node}'",
                    log=count == 1 or count % 1000 == 0)

    def _alarm(self, level: int, text: str, log: bool = True) -> None:
        """An input was refused or the controller re-initialised: reported on /diagnostics
        for ALARM_HOLD_S (WARN or ERROR), logged when ``log``."""
        now = time.monotonic()
        if level >= self._alarm_level or now - self._alarm_wall >= ALARM_HOLD_S:
            self._alarm_level, self._alarm_text = level, text
        self._alarm_wall = now
        if log:
            # One call site per severity: rclpy's logger fixes a call site's severity at its
            # first call ("Logger severity cannot be changed between calls").
            if level == cv.ERROR:
                self.get_logger().error(text)
            else:
                self.get_logger().warning(text)
            self._diag_due = True

    def _judging_time_ns(self) -> int | None:
        """The time stamps are judged against, ns: realtime, this node's clock; lockstep, the
        last state answered (None before it): /clock comes only every clock_every_n_steps
        and may arrive after the state it precedes, and a run must not depend on which
        message came first."""
        if self.lockstep:
            return self._last_stamp_ns
        # ROS time without use_sim_time is the system clock; time.time_ns is that, without
        # building an rclpy Time per state.
        return time.time_ns()

    def _reinit(self, reason: str) -> None:
        """Forget the loop's past: the next state re-initialises the controller from the
        measured angle (as at start-up)."""
        self.reinits += 1
        self.last_reinit = reason
        self._last_stamp_ns = None
        self._grid_offset_ns = None
        self._pending = None
        self._started = False
        self._retiring = None
        self._blend_prev = None
        self._alarm(cv.WARN, f"re-initialised from the measured state: {reason}")

    def _on_state(self, msg: bytes | JointState, gid: bytes | None = None) -> bool:
        """A state, serialized (the subscription is raw) or a message; ``gid``: its writer.
        True when it was valid (its writer may then be pinned)."""
        try:
            s = self._reader.read(msg) if isinstance(msg, bytes) else self._msg_reader.read(msg)
        except cv.MessageError as exc:
            self.bad_states += 1
            self.last_error = f"state refused: {exc}"
            self._alarm(cv.WARN, self.last_error, log=self.bad_states == 1)
            return False
        stamp = s.stamp_ns
        now = self._judging_time_ns()
        if now is not None and abs(stamp - now) > self._stamp_tol_ns:
            # Refused before it can touch the loop: a state stamped far ahead would otherwise
            # make every later real state look old.
            self.bad_stamps += 1
            self.last_error = (f"state refused: stamp {stamp * 1e-9:.6f} s is "
                               f"{(stamp - now) * 1e-9:+.3f} s from this node's clock "
                               f"(tolerance {self._stamp_tol_ns * 1e-9:g} s)")
            self._alarm(cv.WARN, self.last_error,
                        log=self.bad_stamps == 1 or self.bad_stamps % 1000 == 0)
            return False
        last = self._last_stamp_ns
        if gid is not None and self._state_gid is not None and gid != self._state_gid:
            self._state_gid = gid
            self._reinit("another /joint_states writer (a restarted plant?)")
            last = None
        elif last is not None and (stamp - last > self._gap_ns or
                                   last - stamp > 2 * self._ts_ns):
            # Forward: a gap. Backward by more than a re-send: the last state was stamped
            # ahead of the stream (within the tolerance) or the plant's time restarted;
            # ignoring every state older than it would stop control until time caught up.
            self._reinit(f"gap of {(stamp - last) * 1e-9:+.3f} s in the state stream "
                         f"(state_gap_s = {self._gap_ns * 1e-9:g})")
            last = None
        if gid is not None:
            self._state_gid = gid
        if last is not None and stamp <= last:
            if stamp == last:
                # The plant re-sent this state (a command got lost): same answer, no step.
                self.duplicates += 1
                self._cmd_pub.publish(self._writer.data)
            return True
        y = float(s.position[self.joint_index])
        dq = float(s.velocity[self.joint_index])
        if self._grid_offset_ns is None:
            self._grid_offset_ns = stamp % self._ts_ns
        elif last is not None and stamp - last != self._ts_ns:
            self.period_mismatches += 1
        if self.lockstep and self._covering(stamp) is None:
            # Deterministic: wait for a reference that covers the horizon.
            if self._pending is None or self._pending[0] != stamp:
                self.deferred += 1
            self._pending = (stamp, y, dq)
            return True
        self._answer(stamp, y, dq)
        return True

    def _answer(self, stamp: int, y: float, dq: float) -> None:
        if self._designer.job is not None:
            self._poll_design()
        t0 = time.perf_counter()
        if not self._started:
            self.controller.reset(y)
            self._hold_y = y
            self._started = True
            if self.reinits:
                # Re-initialised (not the first start, whose reference the gait_reference's
                # ramp_time_s shapes): lead the reference in from where the joint is.
                self._blend = (stamp, stamp + self._blend_ns, y)
        if self._ref_job.busy and self._covering(stamp) is None:
            self._take_backlog()   # the waiting message is needed now
        last = self._last_stamp_ns
        if last is not None and stamp - last > self._ts_ns and not self.voltage_mode:
            self._catch_up(last, stamp, y)
        w = self._window(stamp)
        if w is None:
            w = self._held_window(stamp, y)
            self.reference_held += 1
            self._held_since_diag += 1
            if self._ref_ok:
                self._ref_ok = False
                self.get_logger().warning(
                    "reference does not cover the horizon: holding its last point")
                self.publish_diagnostics()
        elif not self._ref_ok:
            self._ref_ok = True
            self.get_logger().info("reference covers the horizon again")
        j = self.joint_index
        if self._blend is not None:
            w = self._blended(w, stamp)
        u_ff = self.feedforward(w) if self._segments else 0.0
        limits = None
        if self.voltage_mode:
            # Saturate to the torque the drive can deliver at this speed, not only to
            # u_min/u_max: the anti-windup then holds what is applied while the voltage clips.
            limits = voltage_mode_torque_limits(self._motor, dq, self.common.u_min_Nm,
                                                self.common.u_max_Nm)
            out = self.controller.step(y, w[:, j], u_ff, limits)
        else:
            out = self.controller.step(y, w[:, j], u_ff)
        if self._retiring is not None:
            out = self._retire_blend(out, y, w, stamp, limits)
        u = out.u
        saturated = out.saturated
        if out.reset_reason:
            # The core found a non-finite internal value and restarted from this angle.
            self.controller_resets += 1
            self._alarm(cv.ERROR, f"controller reset from the measured angle: "
                        f"{out.reset_reason}")
        if self.voltage_mode:
            u = float(torque_to_voltage(self._motor, u, dq))
            vmax = self._motor.voltage_limit_V
            # Reached only by rounding, or over-speed (the drive then sits at the supply
            # limit and delivers the one torque the controller was limited to, lo = hi).
            if u > vmax or u < -vmax:
                u = vmax if u > vmax else -vmax
                saturated = True
        if saturated:
            self.saturated_steps += 1
        self._last_y = y
        self._last_torque = out.u
        # What the controller itself contributed (the feedforward is recomputed by the next
        # controller): a swapped-in controller continues from it without a bump.
        self._last_u = out.u - u_ff
        self._last_stamp_ns = stamp
        self.last_command = u
        self._cmd_pub.publish(self._writer.fill(stamp, u))
        self.answered += 1
        dt = time.perf_counter() - t0
        self._step_time_sum += dt
        if dt > self._step_time_max:
            self._step_time_max = dt
        if self._diag_due and common.report_slot(stamp, self._ts_ns,
                                                 self.common.diagnostics_period_s,
                                                 common.REPORT_PHASE[self.joint]):
            self._diag_due = False
            self._report.start(self._report_stages(), run=False)
        # One piece of off-path work per slack: a stage of a waiting reference first (it is
        # needed for tracking), then the table rows the next steps need, then the subclass's
        # (a swap's announcement), else a stage of the report.
        if not self._backlog_stage() and not self._prefill_stage() and not self.slack_stage():
            self._report.step()

    def _catch_up(self, last: int, stamp: int, y: float) -> None:
        """States between ``last`` and ``stamp`` never came (a stall; newest-only reading):
        step the controller through them, without answering, as the plant ran them: the angle
        interpolated, the command forced to the one the plant held. Its memory then stays one
        sample per period; skipping them would read two periods of motion as one and throw
        the command to its limit (measured: 2.6 -> 74 -> -24 N m after one lost state)."""
        gap, ts = stamp - last, self._ts_ns
        m = gap // ts
        if gap % ts:
            return
        j, y0, hold = self.joint_index, self._last_y, self._last_torque
        self._retiring = None   # it is not stepped through the gap: the new one takes over now
        self._blend_prev = None
        # Only the last few: the filtered histories need that many to be consistent again,
        # and each step costs ~50-100 us in the running graph; stepping through a 40 ms stall
        # at 1 kHz in full held the answer back by milliseconds and made misses of its own.
        for i in range(max(1, m - CATCH_UP_MAX_PERIODS), m):
            t = last + i * ts
            w = self._window(t)
            if w is None:
                w = self._held_window(t, y)
            if self._blend is not None:
                w = self._blended(w, t)
            u_ff = self.feedforward(w) if self._segments else 0.0
            self.controller.step_applied(y0 + (y - y0) * i / m, w[:, j], u_ff, hold)
        self.caught_up += m - max(1, m - CATCH_UP_MAX_PERIODS)

    def begin_retire(self, old: JointController, stamp_ns: int, blend_ns: int) -> None:
        """Blend from ``old`` (just replaced) to the controller in force over ``blend_ns`` from
        the state stamped ``stamp_ns``: bumpless whatever the change of gains and feedforward."""
        self._retiring = (old, stamp_ns, stamp_ns + blend_ns) if blend_ns > 0 else None
        self._blend_prev = None

    def _retire_blend(self, out: ControlOutput, y: float, w: np.ndarray, stamp: int,
                      limits: tuple[float, float] | None) -> ControlOutput:
        """``out`` (the new controller's) blended with the retiring controller's command for
        the same sample (quintic smoothstep from the old to the new over the blend). Both run
        every sample of the blend, each on its own memory; then the old one is dropped."""
        old, start, end = self._retiring  # type: ignore[misc]
        if stamp >= end:
            # The last blended sample was the new controller's command to O(1/n^3) of the
            # smoothstep: the hand-over adds nothing.
            self._retiring = None
            self._blend_prev = None
            return out
        o = old.step(y, w[:, self.joint_index], self.feedforward(w, old), limits)
        x = min(max((stamp - start) / max(end - start, 1), 0.0), 1.0)
        sm = smoothstep(x)
        u = o.u + sm * (out.u - o.u)
        # The swap's own bump: what the blend adds to this step beyond the step the old
        # controller took (what the leg would have had without the swap); the first blended
        # sample continues from the last command sent, which the old controller made.
        pu, po = self._blend_prev if self._blend_prev is not None else (self._last_torque,
                                                                        self._last_torque)
        self.max_swap_step_Nm = max(self.max_swap_step_Nm, abs((u - pu) - (o.u - po)))
        self._blend_prev = (u, o.u)
        return ControlOutput(u, out.saturated or o.saturated, out.u_feedback, out.u_integral,
                             out.reset_reason)

    def _blended(self, w: np.ndarray, stamp: int) -> np.ndarray:
        """The window with this joint's reference blended in from the angle measured at the
        re-initialisation (quintic smoothstep over reinit_blend_s; a copy, the table stays)."""
        start, end, y0 = self._blend
        if stamp >= end:
            self._blend = None
            return w
        t = stamp + np.arange(w.shape[0], dtype=np.int64) * self._ts_ns
        x = np.clip((t - start) / max(end - start, 1), 0.0, 1.0)
        sm = smoothstep(x)
        out = w.copy()
        j = self.joint_index
        out[:, j] = y0 + sm * (w[:, j] - y0)
        return out

    def destroy_node(self) -> None:
        self._designer.close()
        self._state_pin.close()
        super().destroy_node()

    # ---- diagnostics ---------------------------------------------------------------------
    @property
    def saturation_time_s(self) -> float:
        """Time the command spent saturated, s (steps x sample time)."""
        return self.saturated_steps * self.sample_time_s

    def diagnostics_status(self):
        """``diagnostics_report`` as a DiagnosticStatus message."""
        return cv.status_message(self.diagnostics_report())

    def diagnostics_report(self) -> cv.Status:
        """The controller's status (one per report)."""
        held_recent = self._held_since_diag
        level = cv.OK
        message = "tracking"
        if not self._ref_ok or held_recent:
            level, message = cv.WARN, "reference stale: holding its last point"
        elif self.answered == 0:
            message = "waiting for /joint_states" if self._segments or not self.lockstep \
                else "waiting for /joint_states and /gait_reference"
        if self._pending is not None:
            message = "waiting for a reference covering the horizon (lockstep)"
        if time.monotonic() - self._alarm_wall < ALARM_HOLD_S:
            level = max(level, self._alarm_level)
            message = f"{self._alarm_text}; {message}"
        if self.guard.active():
            level, message = cv.ERROR, f"callback error: {self.guard.last_error}; {message}"
        st = self._state_pin.stats
        values: dict[str, object] = {
            "joint": self.joint, "controller": self.kind,
            "mode": "lockstep" if self.lockstep else "realtime",
            "command_mode": self.common.command_mode,
            "rate_hz": self.common.rate_hz,
            "answered": self.answered, "deferred": self.deferred,
            "duplicates": self.duplicates,
            "reference_held_steps": self.reference_held,
            "reference_held_since_last_report": held_recent,
            "no_reference_steps": self.no_reference,
            "bad_states": self.bad_states, "bad_references": self.bad_references,
            "period_mismatches": self.period_mismatches,
            "saturated_steps": self.saturated_steps,
            "saturation_time_s": self.saturation_time_s,
            "last_command": self.last_command,
            "mean_step_us": (self._step_time_sum / self.answered * 1e6) if self.answered else 0.0,
            "max_step_us": self._step_time_max * 1e6,
            "parameter_refusals": self._updater.refusals,
            "last_parameter_refusal": self._updater.last_refusal,
            "last_error": self.last_error,
            "bad_stamps": self.bad_stamps,
            "implausible_references": self.implausible_references,
            "reinits": self.reinits, "last_reinit": self.last_reinit,
            "controller_resets": self.controller_resets,
            "state_writer": self._state_pin.pinned_node, "state_writer_pins": st.pins,
            "foreign_states_refused": st.refused_total,
            "foreign_state_writers": ", ".join(f"{n}: {c}" for n, c in st.refused.items()),
            "superseded_states": st.superseded,
            "empty_doorbells": st.empty_rings,
            "design_pending": self._designer.busy,
            "caught_up_states": self.caught_up,
        }
        values.update(self.guard.values())
        values.update(self.controller_summary())
        return cv.Status(f"{self.get_name()}: {self.kind} {self.joint}", level, message, values,
                         self.joint)

    def _on_diag_timer(self) -> None:
        """Periodic report. While realtime stepping runs it starts after a command in the
        joint's slot (common.report_slot) and runs in stages, one per period, in the slack
        after the command: in one go it took ~0.4 ms in the running 1 kHz graph, which between
        a state and its command would delay the command, and in the plant's or the other
        joint's slot would add to theirs. If no slot came since the last tick, from here."""
        if self.lockstep or not self._started or self._diag_due:
            self.publish_diagnostics()
        else:
            self._diag_due = True

    def publish_diagnostics(self) -> None:
        """Publish a report now, in one go (an unfinished staged one is dropped)."""
        self._diag_due = False
        self._report.start(self._report_stages())
        self._report.finish()

    def _report_stages(self) -> Iterator[None]:
        """One report, yielding between its stages: status, CDR, publication (in the running
        1 kHz graph the whole report took ~0.4 ms in one go; realtime runs one stage per
        slack)."""
        st = self.diagnostics_report()
        self._held_since_diag = 0
        yield
        data = cv.encode_diagnostic_array(max(self.get_clock().now().nanoseconds, 0), [st])
        yield
        self._diag_pub.publish(data)
