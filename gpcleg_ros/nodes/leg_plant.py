"""leg_plant: the emulated prosthesis (core ``plant.LegPlant``) as a ROS node.

Publishes ``/joint_states`` (measured q rad, q' rad/s, effort N m), ``/motor_states`` (winding
voltage V as position, current A as velocity, joint torque delivered to the link N m as
effort), ``/clock`` (lockstep and paced) and ``/diagnostics``; takes one command stream per
joint on ``/<joint>/command`` (JointState, one name, ``effort=[value]`` in N m for
``command_mode`` torque, V for voltage; ``header.stamp`` = stamp of the state it answers).

Timing modes (``timing_mode``):

lockstep
    Waits until every expected command topic has a publisher and every node publishing
    commands subscribes to /joint_states, then loops: publish /clock t_k, then
    /joint_states and /motor_states stamped t_k; wait for one valid command stamped t_k from
    each expected joint; integrate [t_k, t_k + dt] with those commands held; repeat. There is
    no wall clock in the loop, so two runs with the same parameters give identical messages.
    Stamps are exactly k / rate_hz (integer ns) from 0. If no progress is made for
    ``lockstep_resend_s`` of wall time (a lost message, a late node), the current /clock and
    state are published again (controllers answer a repeated stamp with the same command
    without stepping). Invalid commands are rejected and the plant keeps waiting for a valid
    one; lockstep has no watchdog (a dead controller stalls the run, and /diagnostics says
    which joint it waits for). ``max_duration_s`` > 0 stops stepping at that simulated time
    (the final state is still published). ``clock_every_n_steps`` > 1 publishes /clock only
    every n-th step (cheaper at 1 kHz). The plant needs no use_sim_time: it is the clock.
paced
    Lockstep, with a wall-clock floor: the same protocol, /clock, states, command handling and
    writer pinning, so a paced run publishes the same messages as a lockstep run, bit for bit
    (the other nodes run with use_sim_time as in lockstep and cannot tell the two apart).
    State k is published once every expected command for state k-1 has arrived and not
    before the wall time ``t_wall0 + k / rate_hz`` (t_wall0: when state 0 went out); when the
    commands come early, a steady-clock one-shot timer holds the step until then. When the
    machine stalls, simulated time falls behind instead of running without commands. A step
    at most ``paced_catch_up_s`` (20 ms) behind that schedule keeps it (timer latency and
    short hiccups are caught up); a later one re-anchors the schedule at itself, so the run
    goes on at 1x from there instead of fast-forwarding to rejoin the wall clock: someone
    watching it live sees a pause, not a burst (plant_stats.PacedSchedule). /diagnostics
    reports ``lag_s`` (wall time since state 0 minus the simulated time), ``reanchors`` and
    the real-time factor.
realtime
    A steady wall-clock timer at ``rate_hz``; the clock starts at its first tick. At tick k
    the plant integrates [t_{k-1}, t_k] with, per joint, the command that answered the state
    t_{k-1} if it arrived before the tick; otherwise the joint's last valid command is held and
    a miss is counted. Then it publishes state t_k. Stamps are ``t_start + k / rate_hz``
    (exact integer ns, t_start = ROS time at the first tick). When ticks are lost (the
    executor was busy for a period or more), the missing periods are integrated too, with the
    commands held and counted as misses and overruns: the emulated leg does not pause. A stall
    longer than 0.5 s re-bases the clock instead (counted as a rebase), and the stamps
    jump over the stall, so they stay on ROS time and the controllers see the gap. Only whole
    periods count: a tick late by most of a period is still in its period. Every
    ``CLOCK_CHECK_TICKS`` ticks the stamps are compared with the system clock; should it step
    against the steady clock by more than ``CLOCK_SKEW_S``, they are re-anchored to it
    (``clock_reanchors``, WARN), so the controllers never see states beyond their tolerance.

Safe state and watchdog (realtime): a joint whose last ``watchdog_periods`` periods brought no
fresh valid command goes to the safe state: its drive applies 0 V with the windings shorted,
so the motor brakes passively (joint torque -r^2 Kt Kb / R q', no current control, no torque
command). The joint leaves the safe state after ``recovery_periods`` consecutive periods with
a fresh valid command and then applies the newest one at once (the controllers are bumpless:
they kept computing, with anti-windup, while the joint was braked). Every joint also starts in
the safe state until its controller has answered ``recovery_periods`` states in a row; misses
are counted only once a joint has received its first valid command. Joints not in
``command_joints`` stay in the safe state (both modes).

Run statistics (realtime, for benchmarks): from ``RUN_STATS_SETTLE_S`` after every expected
joint has first left the safe state, the plant counts steps and missed steps and keeps
histograms over the whole run (2 us bins) of the command latency (state published -> the last
command of the step received; a command up to one period late is still measured, a step
answered later than that counts as beyond every bin), of the period error |tick interval -
1/rate_hz| and of the tick lateness against the timer's schedule. /diagnostics reports them as
``run_*`` values (p50, p99, max), next to the 4096-step windows of ``latency_*``. With
``miss_log_path`` set, the plant also keeps the time window of every missed step of the run
(CLOCK_MONOTONIC s, as ``time.perf_counter`` and ``time.monotonic`` give it in every process
of the machine) and writes them as CSV when the node is destroyed, so that a benchmark can
set each miss against what else happened on the machine at that instant (bench_realtime.py
does, against a stall probe).

Real-time factor (every mode): /diagnostics reports ``real_time_factor`` (simulated s per wall
s over the last report period) and ``real_time_factor_overall`` (since state 0).

Command validation (every mode): NaN/Inf, a wrong joint name, a wrong array length, non-empty
position/velocity, a malformed stamp, or ``|value| > max_abs_command`` is rejected, counted
and reported with the reason on /diagnostics. It never displaces the last valid command and
never reaches the plant.
"""

from __future__ import annotations

import array
import dataclasses
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.actuator import DriveMode
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.base import GpclegNode
from gpcleg_ros.nodes.guard import CallbackGuard
# The parameters and the run statistics live in their own modules; their names are
# re-exported here, where they were first defined.
from gpcleg_ros.nodes.leg_plant_params import (  # noqa: F401
    COMMAND_RANGE_MARGIN, FOREIGN_WRITER_ACTIONS, MAX_RECOVERY_S, MAX_WATCHDOG_S, TIMING_MODES,
    LegPlantConfig, _build_physics, _writers, command_limits, leg_plant_specs)
from gpcleg_ros.nodes.pinned_input import PinnedInput, pinning_on
from gpcleg_ros.nodes.plant_stats import (  # noqa: F401
    MISS_LOG_HEADER, MISS_LOG_MAX_ROWS, RUN_STATS_SETTLE_S, DurationHistogram, PacedSchedule,
    RealTimeFactor, run_summary, sample_percentiles, write_miss_log_csv)
from gpcleg_ros.parameters import ParameterError, RuntimeUpdater, declare


#: Realtime: the stamps are compared with the system clock every this many ticks, and
#: re-anchored to it when they differ by more than CLOCK_SKEW_S (a quarter of the
#: controllers' default stamp_tolerance_s, 1 s).
CLOCK_CHECK_TICKS = 100
CLOCK_SKEW_S = 0.25
#: A foreign writer's joint status stays ERROR, and a rejected command's WARN, this long after
#: the last one, s (wall clock): the status says what is happening, the counters what happened.
FOREIGN_REPORT_S = 2.0


class LegPlantNode(GpclegNode):
    """The plant node (see the module docstring)."""

    def __init__(self, node_name: str = "leg_plant", *,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs: Any) -> None:
        super().__init__(node_name, parameter_overrides=list(parameter_overrides or []),
                         **kwargs)
        self._specs = leg_plant_specs()
        values = declare(self, self._specs)
        common.check_parameter_files(self, self._specs, kwargs)  # unknown keys, no section
        leg, motors, sensors = _build_physics(values)
        self.motors = motors
        self.mode = DriveMode(values["command_mode"])
        limits = command_limits(values, motors)
        values["max_abs_command"] = limits
        cfg = LegPlantConfig(**{f.name: values[f.name]
                                for f in dataclasses.fields(LegPlantConfig)})
        cfg = dataclasses.replace(cfg, hip_command_writers=_writers(cfg.hip_command_writers),
                                  knee_command_writers=_writers(cfg.knee_command_writers))
        self.cfg = cfg
        self.dt_ns = cv.seconds_to_ns(1.0 / cfg.rate_hz)
        if self.dt_ns <= 0 or abs(1e9 / cfg.rate_hz - self.dt_ns) > 1e-3:
            raise ParameterError("rate_hz", cfg.rate_hz, "1/rate_hz must be a whole number of ns")
        try:
            self.plant = LegPlant(leg=leg, motors=motors, sensors=sensors,
                                  dt_s=self.dt_ns * 1e-9, substep_s=cfg.substep_s,
                                  mode=self.mode, q0_rad=cfg.initial_position_rad,
                                  dq0_rad_s=cfg.initial_velocity_rad_s, seed=cfg.seed)
        except ValueError as exc:
            text = str(exc)
            name = "initial_position_rad" if "q0_rad" in text else \
                "initial_velocity_rad_s" if "dq0" in text else "rate_hz/substep_s"
            value = cfg.initial_position_rad if name == "initial_position_rad" else \
                cfg.initial_velocity_rad_s if name == "initial_velocity_rad_s" else \
                (cfg.rate_hz, cfg.substep_s)
            raise ParameterError(name, value, text) from None
        if cfg.miss_log_path and not os.path.isdir(os.path.dirname(
                os.path.abspath(cfg.miss_log_path))):
            raise ParameterError("miss_log_path", cfg.miss_log_path,
                                 "its directory does not exist")
        # Paced is lockstep (protocol, messages, pinning) plus a wall-clock floor, so every
        # lockstep branch below is paced's too.
        self.lockstep = cfg.timing_mode in ("lockstep", "paced")
        self.pacer = PacedSchedule(self.dt_ns * 1e-9, cfg.paced_catch_up_s) \
            if cfg.timing_mode == "paced" else None
        self.expected = tuple(JOINTS.index(j) for j in cfg.command_joints)
        self._updater = RuntimeUpdater(self, self._specs, values, self._apply_runtime)
        self._watchdog_periods = cfg.watchdog_periods
        self._clock_every = cfg.clock_every_n_steps
        self._recovery_periods = cfg.recovery_periods
        self._max_abs = limits
        self._foreign_action = cfg.foreign_writer_action
        self._stamp_tol_ns = int(cfg.stamp_tolerance_s * 1e9)
        self._unit = "N m" if self.mode is DriveMode.TORQUE else "V"
        self._max_steps = int(round(cfg.max_duration_s * 1e9 / self.dt_ns)) \
            if cfg.max_duration_s > 0 else -1

        # Preallocated messages and loop state.
        # Serialized, preallocated messages (conversions: the CDR fast path).
        self._js = cv.RawJointStateWriter(JOINTS)
        self._ms = cv.RawJointStateWriter(JOINTS)
        self._clock_writer = cv.RawClockWriter()
        self.k = 0                        # steps integrated so far; state t_k is published
        self.start_ns = 0
        self.stamp_ns = 0                 # stamp of the latest published state
        self.u = [0.0, 0.0]               # command applied over the next period (last valid)
        self.safe = [True, True]          # per joint; see the module docstring
        self._have_cmd = [False, False]   # a valid command arrived at least once
        self._fresh = [False, False]      # this period's valid answer arrived
        self._fresh_u = [0.0, 0.0]
        self._missing = [0, 0]            # consecutive periods without a fresh command
        self._streak = [0, 0]             # consecutive periods with one
        self.running = False
        self.finished = False
        self.done = Future()
        # Counters reported on /diagnostics (per joint lists).
        self.rejected = [0, 0]
        self.last_rejection = ["", ""]
        self.late = [0, 0]
        self.bad_stamps = [0, 0]          # commands stamped beyond stamp_tolerance_s
        self._rejected_wall = [-1e9, -1e9]  # monotonic time of the last rejection, s
        self.foreign_safe_periods = [0, 0]  # periods held safe because of a foreign writer
        self._foreign_until_k = [-1, -1]  # foreign_writer_action safe: safe until this step
        self.duplicate_answers = [0, 0]   # a second valid answer to the same state
        self.misses = [0, 0]
        self.step_misses = 0
        self.watchdog_trips = [0, 0]
        self.trip_stamp_ns: list[int | None] = [None, None]  # stamp of the last trip's tick
        self.recoveries = [0, 0]
        self.saturated_steps = [0, 0]
        self.limit_steps = [0, 0]
        self.resends = 0
        self.overruns = 0
        self.rebases = 0
        self.clock_reanchors = 0          # realtime: stamps re-anchored to the system clock
        self.leg_changes = 0              # run-time changes of leg.* / payload_*
        self._clock_check_in = 0          # ticks until the next check
        self._t0_wall = 0.0
        # Largest catch-up after lost ticks (0.5 s worth of periods, at least 10).
        self._max_catch_up = max(10, int(0.5 * cfg.rate_hz))
        self._lat = np.zeros(4096)        # ring buffer of command latencies, s
        self._lat_n = 0
        self._jit = np.zeros(4096)        # ring buffer of tick period errors, s
        self._jit_n = 0
        self._pub_wall = 0.0              # perf_counter() when the latest state went out
        # Run statistics (realtime; module docstring).
        self._run_from_k: int | None = None
        self._run_active = False
        self.run_steps = 0
        self.run_step_misses = 0
        self.run_overruns = 0
        self.run_latency = DurationHistogram()
        self.run_period_error = DurationHistogram()
        self.run_lateness = DurationHistogram()
        self._last_tick_wall = 0.0
        self._pend_stamp = -1             # a missed step whose late answer is still awaited
        self._pend_wall = 0.0
        self._pend_got = [False, False]
        self._miss_log = array.array("d") if cfg.miss_log_path else None
        self.miss_log_dropped = 0
        self._progress = 0
        self._seen_progress = -1
        self._wait_since = 0.0
        self._publish_diag_soon = False
        self.rtf = RealTimeFactor()       # every mode; started at state 0
        self._end_wall: float | None = None  # perf_counter() s when max_duration_s stopped it
        self.wall_clock_waits = 0         # paced: steps held back by the wall clock
        self._pace_pending = False        # paced: every command is in, the step waits
        self._pace_since = 0.0            # paced: time.monotonic() s when that wait began

        self._clock_pub = self.create_publisher(Clock, common.CLOCK_TOPIC, common.CLOCK_QOS) \
            if self.lockstep else None
        self._js_pub = self.create_publisher(JointState, common.JOINT_STATES_TOPIC,
                                             common.STATE_PUB_QOS)
        self._ms_pub = self.create_publisher(JointState, common.MOTOR_STATES_TOPIC,
                                             common.STATE_PUB_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, common.DIAGNOSTICS_TOPIC,
                                               common.DIAGNOSTICS_QOS)
        # Every callback goes through the guard: an exception is reported, never the end of
        # the process (nodes/guard.py).
        self.guard = CallbackGuard(self)
        wrap = self.guard.wrap
        # One pinned writer per command input (nodes/pinned_input.py).
        allowed = {"hip": cfg.hip_command_writers, "knee": cfg.knee_command_writers}
        self._pins: dict[int, PinnedInput] = {}
        for j in self.expected:
            self._pins[j] = PinnedInput(
                self, JointState, common.command_topic(JOINTS[j]), common.COMMAND_QOS,
                (lambda data, _name, _gid, j=j: self._on_command(j, data)),
                allowed=allowed[JOINTS[j]],
                on_foreign=(lambda name, count, j=j: self._on_foreign(j, name, count)),
                wrap=wrap, release_after_s=self._watchdog_s(),
                enabled=pinning_on(values["writer_pinning"], self.lockstep))
        self._cmd_subs = [self._pins[j].doorbell for j in self.expected]
        self._diag_due_k = -1             # realtime: a report is due (step it fell due at)
        self._diag_steps = max(1, round(cfg.diagnostics_period_s * cfg.rate_hz))
        # Realtime: the periodic report runs in stages, one per slack (_report_stages).
        self._report = common.StagedJob()
        self._diag_timer = common.steady_timer(self, cfg.diagnostics_period_s,
                                               wrap("diagnostics timer", self._on_diag_timer))
        self._pace_timer = None
        if self.lockstep:
            self._start_timer = common.steady_timer(self, 0.02,
                                                    wrap("lockstep start", self._try_start))
            self._resend_timer = None
            if self.pacer is not None:
                # One-shot: armed (period = the wait, reset) when commands come early.
                self._pace_timer = common.steady_timer(self, 1.0 / cfg.rate_hz,
                                                       wrap("paced wait", self._on_pace_timer))
                self._pace_timer.cancel()
        else:
            self._tick_timer = None
            self._start_realtime()

    # ---- parameters ----------------------------------------------------------------------
    def _watchdog_s(self) -> float:
        """The watchdog time, s: a pinned writer silent this long may be replaced."""
        return self._watchdog_periods / self.cfg.rate_hz

    def _apply_runtime(self, values: dict[str, Any], changed: frozenset[str]) -> None:
        limits = command_limits(values, self.motors)
        if any(n.startswith(("leg.", "payload_")) for n in changed):
            # A changed leg (another patient, a payload put on): built and validated first,
            # then in force from the next period on; the state carries over.
            leg = _build_physics(values)[0]
            old = self.plant.leg
            self.plant.set_leg(leg)
            self.leg_changes += 1
            diff = ", ".join(f"{f.name} {getattr(old, f.name):.4g} -> {getattr(leg, f.name):.4g}"
                             for f in dataclasses.fields(leg)
                             if getattr(old, f.name) != getattr(leg, f.name))
            self.get_logger().info(f"leg changed at t = {self.stamp_ns * 1e-9:.3f} s "
                                   f"({', '.join(sorted(changed))}): {diff or 'the same leg'}")
        self._watchdog_periods = values["watchdog_periods"]
        self._recovery_periods = values["recovery_periods"]
        self._max_abs = limits
        self._foreign_action = values["foreign_writer_action"]
        self._stamp_tol_ns = int(values["stamp_tolerance_s"] * 1e9)
        for pin in self._pins.values():
            pin.release_after_s = self._watchdog_s()

    # ---- publication ---------------------------------------------------------------------
    def _publish_state(self) -> None:
        """Publish /clock (lockstep) then the states for t_k = stamp_ns."""
        stamp = self.stamp_ns
        if self._clock_pub is not None and self.k % self._clock_every == 0:
            self._clock_pub.publish(self._clock_writer.fill(stamp))
        m = self.plant.measured_values  # floats: no records built on the hot path
        js = self._js.fill(stamp, m[0:2], m[2:4], m[4:6])
        self._pub_wall = time.perf_counter()
        self._js_pub.publish(js)
        # /motor_states is for recorders and tools: skip the publish cost when nobody listens.
        if self._ms_pub.get_subscription_count():
            v = self.plant.values
            self._ms_pub.publish(self._ms.fill(stamp, v[8:10], v[10:12], v[6:8]))

    def _integrate(self) -> None:
        """Integrate one period with self.u / self.safe and advance t_k."""
        self.plant.advance(self.u, self.safe)
        self.k += 1
        self.stamp_ns = self.start_ns + self.k * self.dt_ns
        v = self.plant.values  # ..., saturated (12, 13), at_limit (14, 15)
        for j in (0, 1):
            if v[12 + j]:
                self.saturated_steps[j] += 1
            if v[14 + j]:
                self.limit_steps[j] += 1
        self._progress += 1

    def _finish(self) -> None:
        self.running = False
        self.finished = True
        self._end_wall = time.perf_counter()
        self.rtf.stop(self._end_wall)
        if self.lockstep and self._resend_timer is not None:
            self._resend_timer.cancel()
        elif not self.lockstep and self._tick_timer is not None:
            self._tick_timer.cancel()
        if self._pace_timer is not None:
            self._pace_timer.cancel()
        self.get_logger().info(f"max_duration_s reached at t = {self.stamp_ns * 1e-9:.6f} s "
                               f"after {self.k} steps; stopped stepping")
        self.publish_diagnostics()
        if not self.done.done():
            self.done.set_result(self.k)

    # ---- lockstep ------------------------------------------------------------------------
    def _matched(self) -> bool:
        """Every expected command topic has a publisher, and every node that publishes a
        command also subscribes to /joint_states (and is matched), so that no node misses
        the first state. One node may answer for both joints (the identifier). A node that
        publishes commands without reading states holds the start: it could never answer."""
        publishers: set[tuple[str, str]] = set()
        for j, sub in zip(self.expected, self._cmd_subs):
            if sub.get_publisher_count() < 1:
                return False
            for info in self.get_publishers_info_by_topic(common.command_topic(JOINTS[j])):
                publishers.add((info.node_namespace, info.node_name))
        readers = {(i.node_namespace, i.node_name)
                   for i in self.get_subscriptions_info_by_topic(common.JOINT_STATES_TOPIC)}
        return publishers <= readers and \
            self._js_pub.get_subscription_count() >= len(publishers)

    def _try_start(self) -> None:
        if not self._matched():
            return
        self._start_timer.cancel()
        self.start_ns = 0
        self.stamp_ns = 0
        # Lockstep has no watchdog: expected joints are driven, the others stay safe.
        self.safe = [j not in self.expected for j in (0, 1)]
        self.running = True
        self._wait_since = time.monotonic()
        self._begin_wait()
        now = time.perf_counter()
        if self.pacer is not None:
            self.pacer.start(now)   # read before state 0 goes out: no state is early
        self.rtf.start(now)
        self._publish_state()
        self._resend_timer = common.steady_timer(self, self.cfg.lockstep_resend_s,
                                                 self.guard.wrap("lockstep resend",
                                                                 self._check_progress))
        self.get_logger().info(f"{self.cfg.timing_mode} started: {self.cfg.rate_hz:g} Hz, "
                               "expecting "
                               f"{', '.join(JOINTS[j] for j in self.expected)}")

    def _begin_wait(self) -> None:
        self._fresh[0] = self._fresh[1] = False

    def _check_progress(self) -> None:
        if not self.running:
            return
        if self._pace_pending:
            # paced: waiting for the wall clock, not for a message; a re-send would only
            # add duplicate answers to the command streams. A wait far longer than any the
            # schedule asks for means the one-shot timer was lost: take the step now.
            self._seen_progress = self._progress
            if time.monotonic() - self._pace_since > self.cfg.lockstep_resend_s:
                self._on_pace_timer()
            return
        if self._progress == self._seen_progress:
            for pin in self._pins.values():
                pin.drain()   # a command whose doorbell rang early (pinned_input)
        if self._progress == self._seen_progress:
            # Nothing happened for lockstep_resend_s: re-send the same /clock and state.
            self.resends += 1
            if self._clock_pub is not None:
                self._clock_pub.publish(self._clock_writer.fill(self.stamp_ns))
            self._js_pub.publish(self._js.data)
            if self._ms_pub.get_subscription_count():
                st = self.plant.state
                self._ms_pub.publish(self._ms.fill(self.stamp_ns, st.voltage_V, st.current_A,
                                                   st.effort_Nm))
        self._seen_progress = self._progress

    def _lockstep_command(self, j: int, cmd: cv.Command) -> None:
        if self.finished:
            return  # the answer to the final state: nothing left to integrate
        if not self.running or cmd.stamp_ns != self.stamp_ns:
            self.late[j] += 1
            return
        if self._fresh[j]:
            self.duplicate_answers[j] += 1  # two publishers on one command topic?
            return
        self._fresh[j] = True
        self.u[j] = cmd.value
        self._have_cmd[j] = True
        for i in self.expected:
            if not self._fresh[i]:
                return
        self._record_latency()
        if self.pacer is not None:
            wait = self.pacer.wait_s(self.k + 1, time.perf_counter())
            if wait > 0.0:
                # Every command is in before the wall clock allows the next state: hold the
                # whole step, integration included, so that until then the plant's state is
                # still that of the published t_k (reports, a re-send).
                self.wall_clock_waits += 1
                self._pace_pending = True
                self._pace_since = time.monotonic()
                self._arm_pace(wait)
                return
        self._lockstep_step()

    def _lockstep_step(self) -> None:
        """Integrate [t_k, t_k + dt] with the commands of state k, then publish state k+1
        (and stop at max_duration_s)."""
        self._integrate()
        if self._max_steps >= 0 and self.k >= self._max_steps:
            self._publish_state()
            self._finish()
            return
        self._begin_wait()
        self._wait_since = time.monotonic()
        self._publish_state()

    # ---- paced ---------------------------------------------------------------------------
    def _arm_pace(self, wait_s: float) -> None:
        """Fire the one-shot pace timer in ``wait_s`` (rounded up: never early)."""
        timer = self._pace_timer
        assert timer is not None
        timer.timer_period_ns = max(1000, math.ceil(wait_s * 1e9))
        timer.reset()

    def _on_pace_timer(self) -> None:
        timer = self._pace_timer
        assert timer is not None and self.pacer is not None
        timer.cancel()
        if not self._pace_pending or self.finished:
            return
        # Checked again: the timer may fire a little early for the perf_counter schedule,
        # and a stall during the wait makes this step late (it may re-anchor).
        wait = self.pacer.wait_s(self.k + 1, time.perf_counter())
        if wait > 0.0:
            self._arm_pace(wait)
            return
        self._pace_pending = False
        self._lockstep_step()

    # ---- realtime ------------------------------------------------------------------------
    def _start_realtime(self) -> None:
        # The clock starts at the first tick, so construction and executor start-up delays do
        # not leave the plant behind the wall clock from the outset.
        self._tick_timer = common.steady_timer(self, 1.0 / self.cfg.rate_hz,
                                               self.guard.wrap("tick", self._on_tick))

    def _on_tick(self) -> None:
        if self.finished:
            return
        for pin in self._pins.values():
            pin.drain()   # a command whose doorbell rang before its reader held it
        now = time.perf_counter()
        period = self.dt_ns * 1e-9
        if not self.running:
            self.start_ns = max(self.get_clock().now().nanoseconds, 0)
            self.stamp_ns = self.start_ns
            self._t0_wall = now
            self.rtf.start(now)
            self.running = True
            self._begin_wait()
            self._publish_state()
            return
        # Periods due since the last integrated state: normally 1. More means ticks were lost
        # (executor busy): the emulated leg does not pause, so the missing periods are
        # integrated with the commands held (counted as overruns and misses).
        # _t0_wall estimates the timer's schedule: the earliest phase seen so far (the first
        # tick itself may have been late).
        if now - (self.k + 1) * period < self._t0_wall:
            self._t0_wall = now - (self.k + 1) * period
        elapsed = (now - self._t0_wall) / period
        # Whole periods only (1e-9 s for rounding): a tick 0.9 period late is still in its
        # period. Rounding it up (0.1, before issue 14) stepped a period too early, the next
        # on-time tick then looked early and moved _t0_wall a period back, and the states
        # gained a period on the wall clock; under load they ran 2.5 s ahead, beyond the
        # controllers' 1 s tolerance, and every state was refused (bench_memory soak).
        due = int(elapsed + 1e-9 / period) - self.k
        if due <= 0:
            return
        late = elapsed - (self.k + 1)
        self._jit[self._jit_n % self._jit.size] = late * period
        self._jit_n += 1
        if due > self._max_catch_up:
            # A long stall (debugger, suspend): re-base the wall clock instead of racing, and
            # let the stamps jump over the stall, so they stay on ROS time (the reference's
            # time): the state stream then shows the gap it had, and the controllers
            # re-initialise from the measured state (state_gap_s) instead of tracking a
            # reference 0.5 s or more in their past.
            # Stamps and schedule move by the same whole periods, so the schedule keeps the
            # timer's phase: re-basing it on this (late) tick put the schedule up to a period
            # late, the next on-time tick pulled it back, and the stamps kept the difference
            # (issue 14's soak: the states drifted ahead of the wall clock, stall by stall).
            self.rebases += 1
            self.start_ns += (due - 1) * self.dt_ns
            self._t0_wall += (due - 1) * period
            due = 1
        self._clock_check_in -= 1
        if self._clock_check_in <= 0:
            self._clock_check_in = CLOCK_CHECK_TICKS
            self._check_clock(due)
        if self._run_active:
            self._run_tick(now, period, late * period, due)
        elif self._run_from_k is None:
            if self.expected and not any(self.safe[j] for j in self.expected):
                self._run_from_k = self.k + max(1, int(round(RUN_STATS_SETTLE_S *
                                                             self.cfg.rate_hz)))
        elif self.k >= self._run_from_k:
            self._run_active = True
        self._last_tick_wall = now
        self._realtime_period(fresh_allowed=True)
        for _ in range(due - 1):
            self.overruns += 1
            self._realtime_period(fresh_allowed=False)
        if self._max_steps >= 0 and self.k >= self._max_steps:
            self._publish_state()
            self._finish()
            return
        self._begin_wait()
        self._publish_state()
        if self._publish_diag_soon or (self._diag_due_k >= 0 and
                                       self.k - self._diag_due_k >= self._diag_steps + 2):
            self._publish_diag_soon = False
            self._diag_due_k = -1
            self.publish_diagnostics()
        elif self._report.busy and self.k - self._report.started_at >= self._diag_steps:
            self._report.finish()   # no commands came to run its stages in their slack

    def _check_clock(self, due: int) -> None:
        """Keep the stamps on the system clock (ROS time, which the controllers judge stamps
        by), should it move against the steady clock the ticks run on (a clock step): beyond
        CLOCK_SKEW_S, re-anchor by whole periods, count and report it. Without it, the states
        would be refused as stamped beyond the controllers' tolerance and the leg stay in its
        safe state for good."""
        stamp = self.start_ns + (self.k + due) * self.dt_ns   # of the state to publish now
        skew = time.time_ns() - stamp
        if abs(skew) <= CLOCK_SKEW_S * 1e9:
            return
        self.start_ns += round(skew / self.dt_ns) * self.dt_ns
        self.clock_reanchors += 1
        self._publish_diag_soon = True
        self.get_logger().warning(
            f"the system clock moved {skew * 1e-9:+.3f} s against the steady clock: state "
            "stamps re-anchored to it (the controllers re-initialise at the jump)")

    def _run_tick(self, now: float, period: float, late_s: float, due: int) -> None:
        """Run statistics of the tick that ends the period of state ``stamp_ns``."""
        if self._pend_stamp >= 0:
            self.run_latency.add_beyond()  # the missed step before never got its answers
            self._pend_stamp = -1
        self.run_steps += due
        self.run_overruns += due - 1
        self.run_period_error.add(abs(now - self._last_tick_wall - period))
        self.run_lateness.add(late_s if late_s > 0.0 else 0.0)
        fresh = self._fresh
        log = self._miss_log
        for j in self.expected:
            if not fresh[j]:
                self.run_step_misses += 1
                self._pend_stamp = self.stamp_ns
                self._pend_wall = self._pub_wall
                self._pend_got[0], self._pend_got[1] = fresh[0], fresh[1]
                if log is not None:
                    self._log_miss(self._pub_wall, now, 0.0)
                break
        # lost ticks: their periods had no state to answer (published late): misses
        self.run_step_misses += due - 1
        if log is not None:
            for _ in range(due - 1):
                self._log_miss(self._last_tick_wall, now, 1.0)

    def _log_miss(self, from_s: float, to_s: float, kind: float) -> None:
        log = self._miss_log
        assert log is not None
        if len(log) >= 3 * MISS_LOG_MAX_ROWS:
            self.miss_log_dropped += 1
            return
        log.append(from_s)
        log.append(to_s)
        log.append(kind)

    def write_miss_log(self) -> int:
        """Write the miss log to ``miss_log_path`` (CSV, see MISS_LOG_HEADER); rows written.

        Called by ``destroy_node``; an unwritable path is logged as an error (the run's
        statistics on /diagnostics are not affected)."""
        log = self._miss_log
        if log is None:
            return 0
        rows = len(log) // 3
        try:
            write_miss_log_csv(self.cfg.miss_log_path, log, self.miss_log_dropped)
        except OSError as exc:
            self.get_logger().error(f"miss_log_path {self.cfg.miss_log_path!r}: cannot write "
                                    f"the miss log ({exc}); {rows} rows lost")
            return 0
        return rows

    def destroy_node(self) -> None:
        self.write_miss_log()
        for pin in self._pins.values():
            pin.close()
        super().destroy_node()

    def _realtime_period(self, fresh_allowed: bool) -> None:
        """Commands, watchdog and safe state for one period, then integrate it."""
        missed_step = False
        for j in self.expected:
            if self._foreign_until_k[j] > self.k:
                # foreign_writer_action safe: braked while another writer publishes; leaves
                # it as after a trip, after recovery_periods fresh commands of the pinned one.
                self.foreign_safe_periods[j] += 1
                self._streak[j] = 0
                if not self.safe[j]:
                    self.safe[j] = True
                    self.watchdog_trips[j] += 1
                    self.trip_stamp_ns[j] = self.stamp_ns
                    self._publish_diag_soon = True
                if fresh_allowed and self._fresh[j]:
                    self.u[j] = self._fresh_u[j]
                    self._missing[j] = 0
                continue
            if fresh_allowed and self._fresh[j]:
                self.u[j] = self._fresh_u[j]
                self._missing[j] = 0
                self._streak[j] += 1
                if self.safe[j] and self._streak[j] >= self._recovery_periods:
                    self.safe[j] = False
                    if self.watchdog_trips[j]:
                        self.recoveries[j] += 1
                        self.get_logger().warning(f"{JOINTS[j]}: commands are back, leaving "
                                                  "the safe state")
                    else:
                        self.get_logger().info(f"{JOINTS[j]}: controller answering, drive on")
                    self._publish_diag_soon = True
            else:
                self._streak[j] = 0
                if self._have_cmd[j]:
                    self._missing[j] += 1
                    self.misses[j] += 1
                    missed_step = True
                    if not self.safe[j] and self._missing[j] >= self._watchdog_periods:
                        self.safe[j] = True
                        self.watchdog_trips[j] += 1
                        self.trip_stamp_ns[j] = self.stamp_ns
                        self.get_logger().error(
                            f"{JOINTS[j]}: no fresh command for {self._missing[j]} periods: "
                            "safe state (drive 0 V, windings shorted)")
                        self._publish_diag_soon = True
        if missed_step:
            self.step_misses += 1
        self._integrate()

    def _realtime_command(self, j: int, cmd: cv.Command) -> None:
        if self.finished:
            return
        if not self.running or cmd.stamp_ns != self.stamp_ns:
            self.late[j] += 1   # answers an older state: past its deadline
            if cmd.stamp_ns == self._pend_stamp:
                got = self._pend_got
                got[j] = True
                if all(got[i] for i in self.expected):
                    self.run_latency.add(time.perf_counter() - self._pend_wall)
                    self._pend_stamp = -1
            return
        if self._fresh[j]:
            self.duplicate_answers[j] += 1
            return
        self._fresh[j] = True
        self._fresh_u[j] = cmd.value
        self._have_cmd[j] = True
        if all(self._fresh[i] for i in self.expected):
            self._record_latency()
            if self._report.busy:
                self._report.step()
            elif self._diag_due_k >= 0 and common.report_slot(
                    self.stamp_ns, self.dt_ns, self.cfg.diagnostics_period_s,
                    common.REPORT_PHASE["plant"]):
                self._diag_due_k = -1
                self._report.start(self._report_stages(), self.k)

    # ---- commands ------------------------------------------------------------------------
    def _on_foreign(self, j: int, name: str, count: int) -> None:
        """A command from another writer than joint j's pinned one was refused."""
        if self._foreign_action == "safe" and not self.lockstep:
            self._foreign_until_k[j] = self.k + self._watchdog_periods
        if count == 1 or count % 1000 == 0:
            pin = self._pins[j]
            self.get_logger().error(
                f"{JOINTS[j]}: command from node '{name}' refused ({count} so far): "
                f"{common.command_topic(JOINTS[j])} is pinned to node '{pin.pinned_node}'")
            if count == 1:
                self._publish_diag_soon = True
                if self.lockstep or not self.running:
                    self.publish_diagnostics()

    def _on_command(self, j: int, msg: bytes | JointState) -> bool:
        """A command for joint j, serialized (the subscription is raw) or a message; True
        when it was valid (its writer may then be pinned)."""
        try:
            if isinstance(msg, bytes):
                cmd = cv.read_command_raw(msg, JOINTS[j], self._max_abs[j], self._unit)
            else:
                cmd = cv.read_command(msg, JOINTS[j], self._max_abs[j], self._unit)
        except cv.MessageError as exc:
            self.rejected[j] += 1
            self._rejected_wall[j] = time.monotonic()
            self.last_rejection[j] = str(exc)
            if self.rejected[j] == 1 or self.rejected[j] % 1000 == 0:
                self.get_logger().warning(f"{JOINTS[j]} command rejected "
                                          f"({self.rejected[j]} so far): {exc}")
            return False
        if self.running and abs(cmd.stamp_ns - self.stamp_ns) > self._stamp_tol_ns:
            # Stamped nowhere near the state it should answer: a bad clock or a forged
            # message, not a late answer.
            self.bad_stamps[j] += 1
            self.rejected[j] += 1
            self._rejected_wall[j] = time.monotonic()
            off_s = (cmd.stamp_ns - self.stamp_ns) * 1e-9
            self.last_rejection[j] = (
                f"command stamp {cmd.stamp_ns * 1e-9:.6f} s is {off_s:+.3f} s from the state "
                f"it should answer (tolerance {self._stamp_tol_ns * 1e-9:g} s)")
            if self.bad_stamps[j] == 1 or self.bad_stamps[j] % 1000 == 0:
                self.get_logger().warning(f"{JOINTS[j]} command refused: "
                                          f"{self.last_rejection[j]}")
            return False
        if self.lockstep:
            self._lockstep_command(j, cmd)
        else:
            self._realtime_command(j, cmd)
        return True

    def _record_latency(self) -> None:
        lat = time.perf_counter() - self._pub_wall
        self._lat[self._lat_n % self._lat.size] = lat
        self._lat_n += 1
        if self._run_active:
            self.run_latency.add(lat)

    def run_stats(self) -> dict[str, float]:
        """Whole-run statistics (realtime; module docstring), ms and counts; {} before."""
        if not self._run_active:
            return {}
        return run_summary(self.run_steps, self.run_step_misses, self.run_overruns,
                           self.run_latency, self.run_period_error, self.run_lateness)

    # ---- diagnostics ---------------------------------------------------------------------
    def latency_stats(self) -> dict[str, float]:
        """Round trip state -> last command of the step, ms (p50, p99, max) over recent steps."""
        n = min(self._lat_n, self._lat.size)
        if n == 0:
            return {"latency_p50_ms": 0.0, "latency_p99_ms": 0.0, "latency_max_ms": 0.0}
        a = self._lat[:n] * 1e3
        p50, p99 = sample_percentiles(a, (50, 99))
        return {"latency_p50_ms": float(p50), "latency_p99_ms": float(p99),
                "latency_max_ms": float(a.max())}

    def diagnostics_statuses(self, now_s: float | None = None) -> list:
        """``diagnostics_report`` as DiagnosticStatus messages."""
        return [cv.status_message(s) for s in self.diagnostics_report(now_s)]

    def diagnostics_report(self, now_s: float | None = None,
                           stats: dict[str, float] | None = None) -> list[cv.Status]:
        """The plant's status and one per joint drive; ``now_s``: perf_counter() s of the
        report (default: now); ``stats``: latency_stats() and run_stats() (default: now)."""
        dt = self.dt_ns * 1e-9
        mode = self.cfg.timing_mode
        waiting = ""
        if self.lockstep and self.running:
            missing = [JOINTS[j] for j in self.expected if not self._fresh[j]]
            if missing:
                waiting = f"waiting {time.monotonic() - self._wait_since:.1f} s for " + \
                    ", ".join(missing)
        if not self.running and not self.finished:
            message = "waiting for controllers to connect" if self.lockstep else "stopped"
        elif self.finished:
            message = "finished (max_duration_s)"
        else:
            message = f"running ({mode})"
        any_safe = any(self.safe[j] for j in self.expected)
        level = cv.WARN if (any_safe and self.running and not self.lockstep) or \
            any(self._rejected_recent(j) for j in (0, 1)) else cv.OK
        if any(self.watchdog_trips[j] and self.safe[j] for j in (0, 1)):
            level = cv.ERROR
        foreign = [j for j in self.expected if self._foreign_recent(j)]
        if foreign:
            level = cv.ERROR
            message += "; foreign command writer refused on " + \
                ", ".join(common.command_topic(JOINTS[j]) for j in foreign)
        if self.guard.active():
            level = cv.ERROR
            message += f"; callback error: {self.guard.last_error}"
        values: dict[str, object] = {
            "mode": mode, "command_mode": self.mode.value, "rate_hz": self.cfg.rate_hz,
            "time_s": self.stamp_ns * 1e-9 - self.start_ns * 1e-9, "steps": self.k,
            "step_misses": self.step_misses,
            "miss_ratio": self.step_misses / self.k if self.k else 0.0,
            "overruns": self.overruns, "rebases": self.rebases, "resends": self.resends,
            "clock_reanchors": self.clock_reanchors,
            "leg_changes": self.leg_changes,
            "shank_mass_kg": self.plant.leg.m2_kg,
            "waiting": waiting,
            "report_cost_ms": self._report.last_s * 1e3,
            "max_report_stage_ms": self._report.max_stage_s * 1e3,
        }
        now = time.perf_counter() if now_s is None else now_s
        values.update(self.rtf.values(now, self.k * dt))
        if self.pacer is not None:
            # After the end: the lag of the final state (the wall clock runs on).
            end = now if self._end_wall is None else self._end_wall
            values.update({
                "lag_s": self.pacer.lag_s(self.k, end) if self.rtf.started else 0.0,
                "reanchors": self.pacer.reanchors,
                "reanchored_s": self.pacer.reanchored_s,
                "wall_clock_waits": self.wall_clock_waits,
            })
        values.update(self.guard.values())
        if stats is None:
            stats = {**self.latency_stats(), **self.run_stats()}
        values.update(stats)
        nj = min(self._jit_n, self._jit.size)
        if nj:
            values["period_jitter_p99_ms"] = sample_percentiles(np.abs(self._jit[:nj]),
                                                                (99,))[0] * 1e3
        statuses = [cv.Status(f"{self.get_name()}: plant", level, message, values, "leg_plant")]
        for j, joint in enumerate(JOINTS):
            expected = j in self.expected
            if not expected:
                jl, jm = cv.OK, "not commanded: safe state"
            elif expected and self._foreign_recent(j):
                st = self._pins[j].stats
                jl, jm = cv.ERROR, (
                    f"foreign writer '{st.last_refused_node}' on {common.command_topic(joint)} "
                    f"refused ({st.refused.get(st.last_refused_node, 0)} messages); pinned to "
                    f"'{self._pins[j].pinned_node}'" +
                    ("; safe state while it publishes" if self._foreign_action == "safe" and
                     self.safe[j] else ""))
            elif self.safe[j] and self.watchdog_trips[j]:
                jl, jm = cv.ERROR, "safe state (watchdog): drive 0 V, windings shorted"
            elif self.safe[j]:
                jl, jm = cv.WARN, "safe state until the controller answers"
            elif self._rejected_recent(j):
                jl, jm = cv.WARN, f"commands rejected: {self.last_rejection[j]}"
            else:
                jl, jm = cv.OK, "driven"
            statuses.append(cv.Status(
                f"{self.get_name()}: {joint} drive", jl, jm,
                {"expected": expected, "safe_state": self.safe[j],
                 "command": self.u[j], "command_unit": self._unit,
                 "max_abs_command": self._max_abs[j],
                 "misses": self.misses[j], "late_commands": self.late[j],
                 "duplicate_answers": self.duplicate_answers[j],
                 "rejected_commands": self.rejected[j],
                 "last_rejection": self.last_rejection[j],
                 "bad_stamps": self.bad_stamps[j],
                 **self._writer_values(j),
                 "watchdog_trips": self.watchdog_trips[j], "recoveries": self.recoveries[j],
                 "watchdog_periods": self._watchdog_periods,
                 "saturation_time_s": self.saturated_steps[j] * dt,
                 "at_limit_time_s": self.limit_steps[j] * dt},
                joint))
        return statuses

    def _rejected_recent(self, j: int) -> bool:
        return time.monotonic() - self._rejected_wall[j] < FOREIGN_REPORT_S

    def _foreign_recent(self, j: int) -> bool:
        pin = self._pins.get(j)
        return pin is not None and pin.stats.last_refused_wall >= 0.0 and \
            time.monotonic() - pin.stats.last_refused_wall < FOREIGN_REPORT_S

    def _writer_values(self, j: int) -> dict[str, object]:
        pin = self._pins.get(j)
        if pin is None:
            return {}
        st = pin.stats
        return {"pinned_writer": pin.pinned_node, "writer_pins": st.pins,
                "foreign_refused": st.refused_total,
                "foreign_writers": ", ".join(f"{n}: {c}" for n, c in st.refused.items()),
                "foreign_safe_periods": self.foreign_safe_periods[j],
                "empty_doorbells": st.empty_rings}

    def _on_diag_timer(self) -> None:
        """Periodic report. While realtime stepping runs, it is only marked due; it starts
        right after the step's commands arrived in the plant's slot (common.report_slot) and
        runs in stages, one per period, in that slack (if no slot's commands arrived within a
        report period, from the tick). In one go it took 1.1 - 1.6 ms in the running 1 kHz
        graph: between a state and its commands it would delay them, and in the controllers'
        slots it would delay the next state."""
        if self.running and not self.lockstep:
            if self._diag_due_k < 0:
                self._diag_due_k = self.k
            return
        self.publish_diagnostics()

    def publish_diagnostics(self) -> None:
        """Publish a report now, in one go (an unfinished staged one is dropped)."""
        self._report.start(self._report_stages())
        self._report.finish()

    def _report_stages(self) -> Iterator[None]:
        """One report, yielding between its stages: statistics, statuses, CDR, publication.
        In the running graph at 1 kHz these took ~0.45 + 0.12, ~0.4 and ~0.45 ms before they
        were made cheaper: one slack each keeps every stage well inside one."""
        stats = {**self.latency_stats(), **self.run_stats()}
        yield
        now = time.perf_counter()
        sim_s = self.k * self.dt_ns * 1e-9
        report = self.diagnostics_report(now, stats)
        yield
        stamp = self.stamp_ns if self.lockstep else max(self.get_clock().now().nanoseconds, 0)
        data = cv.encode_diagnostic_array(stamp, report)
        yield
        self._diag_pub.publish(data)
        # The real-time factor's next period starts at this report's figures.
        self.rtf.mark(now, sim_s)


def main(args: list[str] | None = None) -> int:
    """Console entry point: ``leg_plant [--executor E] [--rt-priority P] --ros-args ...``.

    With ``max_duration_s`` > 0 the process exits once the plant has stopped stepping.
    """
    def done(nodes: list[Node]) -> Future | None:
        plant = nodes[0]
        return plant.done if plant.cfg.max_duration_s > 0 else None

    return common.run_nodes([LegPlantNode], args, "Emulated prosthetic leg", done)


if __name__ == "__main__":
    sys.exit(main())
