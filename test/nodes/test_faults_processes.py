"""Fault injection in the running graph: the installed executables as separate processes in
realtime mode (leg_plant, gait_reference, gpc_controller as gpc_hip and gpc_knee, with
config/paper_100hz.yaml), watched from this process over /diagnostics, /joint_states,
/motor_states, the command topics and /gait_reference.

- A controller is SIGKILLed mid-run: the plant puts its joint into the safe state (0 V,
  windings shorted) within ``watchdog_periods``, the other joint stays driven; a restarted
  controller brings the joint back after ``recovery_periods`` fresh commands in a row.
- Garbage is published on /hip/command while the loop runs (NaN, Inf, wrong joint name,
  wrong length, out of range, a position field, a malformed stamp), stamped as valid answers:
  every message is rejected and counted with its reason on /diagnostics, none takes the place
  of the controller's command, and no NaN ever appears on /joint_states.
- The gait_reference process is SIGKILLed: both controllers report the stale reference (WARN)
  and hold its last point; the leg settles there and stays driven.

The timing assertions count periods by stamp (exact integer ns), never wall-clock speed; the
time bounds only say how long the test waits for the documented state. The in-process
versions of these faults are test/nodes/test_realtime.py and test_lockstep.py.
"""

from __future__ import annotations

import argparse
import bisect
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.actuator import DEFAULT_MOTORS
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.common import make_executor

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config" / "paper_100hz.yaml"
BIN = Path(sys.executable).parent
_CFG = yaml.safe_load(CONFIG.read_text())
_PLANT_CFG = _CFG["leg_plant"]["ros__parameters"]
U_MAX = {j: float(_CFG[f"gpc_{j}"]["ros__parameters"]["u_max_Nm"]) for j in JOINTS}
WATCHDOG = int(_PLANT_CFG["watchdog_periods"])     # 10 in the paper config
RECOVERY = int(_PLANT_CFG["recovery_periods"])     # 3
DT_NS = cv.seconds_to_ns(1.0 / float(_PLANT_CFG["rate_hz"]))
START_S = 40.0   # generous: five Python processes start on a shared 2-core machine
WAIT_S = 20.0

SAFE_MESSAGE = "safe state (watchdog): drive 0 V, windings shorted"


def _script(name: str) -> str:
    path = BIN / name
    if not path.exists():
        pytest.skip(f"console script {path} not installed (pip install -e .)")
    return str(path)


ARGS = {
    "leg_plant": ["--params-file", str(CONFIG), "-p", "diagnostics_period_s:=0.1"],
    "gait_reference": ["--params-file", str(CONFIG), "-p", "diagnostics_period_s:=0.2"],
    "gpc_hip": ["-r", "__node:=gpc_hip", "--params-file", str(CONFIG),
                "-p", "diagnostics_period_s:=0.1"],
    "gpc_knee": ["-r", "__node:=gpc_knee", "--params-file", str(CONFIG),
                 "-p", "diagnostics_period_s:=0.1"],
}
EXE = {"leg_plant": "leg_plant", "gait_reference": "gait_reference",
       "gpc_hip": "gpc_controller", "gpc_knee": "gpc_controller"}


class Graph:
    """The four processes, started as ``ros2 run`` would, and stopped by their PIDs."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = dict(env)
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, str] = {}

    def start(self, name: str) -> subprocess.Popen:
        p = subprocess.Popen([_script(EXE[name]), "--ros-args", *ARGS[name]], env=self.env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
        self.procs[name] = p
        return p

    def kill(self, name: str) -> None:
        """SIGKILL one process (a crash: no shutdown, no goodbye)."""
        p = self.procs.pop(name)
        p.kill()
        text, _ = p.communicate(timeout=10)
        self.logs[f"{name} (killed)"] = text

    def unexpected_exit(self) -> str | None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                return f"{name} exited with {p.returncode}"
        return None

    def stop(self, sig: int = signal.SIGINT) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(sig)
        codes = {}
        for name, p in self.procs.items():
            try:
                text, _ = p.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                text, _ = p.communicate()
                text += "\n[test: did not exit within 15 s of the signal; SIGKILLed]"
            codes[name] = p.returncode
            self.logs[name] = text
        self.procs.clear()
        return codes

    def log_text(self) -> str:
        return "\n".join(f"--- {n}\n{t[-1500:]}" for n, t in self.logs.items())


class Watch:
    """This process's view of the graph: every message of the loop topics."""

    def __init__(self, ctx: Context, graph: Graph) -> None:
        self.graph = graph
        self.node = rclpy.create_node("fault_watcher", context=ctx)
        qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)
        self.states: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.motor: list[tuple[int, np.ndarray]] = []          # (stamp, voltage V)
        self.cmds: dict[str, list[tuple[int, float]]] = {j: [] for j in JOINTS}
        self.raw_cmds: dict[str, list[tuple[int, list[float]]]] = {j: [] for j in JOINTS}
        self.status: dict[str, tuple[int, str, dict[str, str]]] = {}
        self.refs: list[np.ndarray] = []   # last point of each /gait_reference message
        self._state_stamps: set[int] = set()
        self._diag_count = 0
        self._answered: dict[str, list[int]] = {j: [] for j in JOINTS}  # answered states
        n = self.node
        n.create_subscription(JointState, common.JOINT_STATES_TOPIC, self._on_state, qos)
        n.create_subscription(JointState, common.MOTOR_STATES_TOPIC, self._on_motor, qos)
        for j in JOINTS:
            n.create_subscription(JointState, common.command_topic(j),
                                  lambda m, j=j: self._on_cmd(j, m), qos)
        n.create_subscription(DiagnosticArray, common.DIAGNOSTICS_TOPIC, self._on_diag, qos)
        n.create_subscription(JointTrajectory, common.REFERENCE_TOPIC, self._on_ref,
                              common.REFERENCE_QOS)
        self.executor = make_executor("events", context=ctx)
        self.executor.add_node(n)

    # ---- callbacks (store everything; assertions happen in the test) ----
    def _on_state(self, m: JointState) -> None:
        stamp = cv.time_to_ns(m.header.stamp)
        self.states.append((stamp, np.array(m.position), np.array(m.velocity),
                            np.array(m.effort)))
        self._state_stamps.add(stamp)

    def _on_motor(self, m: JointState) -> None:
        self.motor.append((cv.time_to_ns(m.header.stamp), np.array(m.position)))

    def _on_cmd(self, j: str, m: JointState) -> None:
        st = m.header.stamp
        self.raw_cmds[j].append((st.sec * 1_000_000_000 + st.nanosec, list(m.effort)))
        # The controllers' commands only (the garbage test publishes on /hip/command too).
        if list(m.name) == [j] and len(m.effort) == 1 and len(m.position) == 0 and \
                math.isfinite(m.effort[0]) and abs(m.effort[0]) <= U_MAX[j] and \
                m.header.stamp.nanosec < 1_000_000_000:
            stamp = cv.time_to_ns(m.header.stamp)
            self.cmds[j].append((stamp, float(m.effort[0])))
            if stamp in self._state_stamps:
                self._answered[j].append(stamp)

    def _on_diag(self, m: DiagnosticArray) -> None:
        if any(st.name == "leg_plant: plant" for st in m.status):
            self._diag_count += 1
        for st in m.status:
            entry = (st.level[0] if isinstance(st.level, bytes) else int(st.level),
                     st.message, cv.diagnostic_values(st))
            self.status[st.name] = entry

    def _on_ref(self, m: JointTrajectory) -> None:
        self.refs.append(cv.read_trajectory(m, JOINTS).positions[-1].copy())

    # ---- helpers ----
    def drive(self, joint: str) -> tuple[int, str, dict[str, str]]:
        return self.status.get(f"leg_plant: {joint} drive", (-1, "", {}))

    def controller(self, joint: str) -> tuple[int, str, dict[str, str]]:
        return self.status.get(f"gpc_{joint}: gpc {joint}", (-1, "", {}))

    def driven(self, *joints: str) -> bool:
        return all(self.drive(j)[1] == "driven" for j in joints)

    def settled(self, joint: str = "knee") -> dict[str, str]:
        """Wait until both drives are driven (a stall of the loaded machine may have tripped
        one) and return the joint's drive values from a report made after that."""
        self.spin_until(lambda: self.driven("hip", "knee"), WAIT_S, "both drives driven")
        n = self._diag_count
        self.spin_until(lambda: self._diag_count > n + 1 and self.driven("hip", "knee"),
                        WAIT_S, "a fresh report with both drives driven")
        return self.drive(joint)[2]

    def answered(self, joint: str, after_ns: int = -1) -> int:
        """States (stamp > after_ns) that got a command from the joint's controller."""
        a = self._answered[joint]
        return len(a) - bisect.bisect_right(a, after_ns)

    def spin_until(self, predicate, timeout_s: float, what: str) -> None:
        """Spin (taking every message as it comes) and check ``predicate`` every 20 ms."""
        end = time.monotonic() + timeout_s
        check = 0.0
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)
            now = time.monotonic()
            if now - check < 0.02:
                continue
            check = now
            if predicate():
                return
            if self.graph.unexpected_exit():
                break
        if not predicate():
            self.close()
            codes = self.graph.stop()
            pytest.fail(f"timed out waiting for {what} "
                        f"({self.graph.unexpected_exit() or 'all processes alive'}); "
                        f"drives {self.drive('hip')[1:2]} {self.drive('knee')[1:2]}, "
                        f"controllers {self.controller('hip')[1:]} "
                        f"{self.controller('knee')[1:]}; "
                        f"exit codes {codes}\n{self.graph.log_text()}")

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        if self.node is not None:
            self.executor.shutdown()
            self.node.destroy_node()
            self.node = None

    def assert_states_finite_and_in_range(self) -> None:
        assert self.states, "no /joint_states received"
        lim = np.asarray(JOINT_LIMITS_RAD)
        for stamp, q, dq, eff in self.states:
            assert q.shape == dq.shape == eff.shape == (2,)
            assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq)) and \
                np.all(np.isfinite(eff)), f"non-finite /joint_states at {stamp}: {q} {dq} {eff}"
            # Measured angles: the hard stops plus one encoder count and the noise.
            assert np.all(q >= lim[:, 0] - 2e-3) and np.all(q <= lim[:, 1] + 2e-3), (stamp, q)
        for stamp, v in self.motor:
            assert np.all(np.isfinite(v)), f"non-finite /motor_states at {stamp}: {v}"


@pytest.fixture
def running(ros_env, localhost_ros_context):
    """The four processes with the loop closed: both drives driven, commands answering."""
    graph = Graph(ros_env)
    watch = Watch(localhost_ros_context, graph)
    try:
        for name in ("leg_plant", "gait_reference", "gpc_hip", "gpc_knee"):
            graph.start(name)
        watch.spin_until(lambda: watch.driven("hip", "knee") and
                         watch.answered("hip") >= 50 and watch.answered("knee") >= 50,
                         START_S, "the loop to close (both drives driven)")
        # ... and both controllers track the reference (a controller without one holds
        # its first measured angle: the loop closes all the same).
        watch.spin_until(lambda: all(watch.controller(j)[:2] == (0, "tracking")
                                     for j in JOINTS), START_S,
                         "both controllers to track /gait_reference")
        yield graph, watch
    finally:
        watch.close()
        graph.stop()  # a no-op when the test already stopped them


#: What the old shutdown race looked like (rclpy's signal handler shut the context down under
#: a running callback, which then failed to publish or log; see
#: test_signal_during_a_callback_still_exits_cleanly below). The executables' own signal
#: handling (common.ShutdownSignals) keeps the context valid until the nodes are destroyed.
SHUTDOWN_RACE = ("publisher's context is invalid", "Failed to publish log message to rosout",
                 "[FATAL]", "Traceback")


def _stopped_cleanly(graph: Graph, sig: int = signal.SIGINT) -> None:
    """The signal stops every process by itself (no hang: Graph.stop would SIGKILL after
    15 s) with exit code 0 and none of the shutdown race's output (the faults injected before
    may have logged ERRORs; test_shutdown.py checks the log levels of a clean run)."""
    codes = graph.stop(sig)
    for name, rc in codes.items():
        log = graph.logs[name]
        assert "did not exit within 15 s" not in log, f"{name} hung after {sig!r}\n{log}"
        assert rc == 0, f"{name}: exit code {rc} after {sig!r}\n{graph.log_text()}"
        race = [ln for ln in log.splitlines() if any(s in ln for s in SHUTDOWN_RACE)]
        assert not race, f"{name}: after {sig!r}: {race}\n{graph.log_text()}"


# ============================================================================ dead controller
def test_killed_controller_trips_the_watchdog_and_a_restart_recovers(running) -> None:
    graph, watch = running
    knee = JOINTS.index("knee")
    v0 = watch.settled()
    trips0, recoveries0 = int(v0["watchdog_trips"]), int(v0["recoveries"])

    graph.kill("gpc_knee")   # SIGKILL mid-run
    watch.spin_until(lambda: watch.drive("knee")[1] == SAFE_MESSAGE, WAIT_S,
                     "the knee's watchdog to trip")
    level, _, values = watch.drive("knee")
    assert level == 2 and values["safe_state"] == "true"       # ERROR
    assert int(values["watchdog_trips"]) >= trips0 + 1
    assert watch.status["leg_plant: plant"][0] == 2             # the plant says so too
    # Within watchdog_periods: the state W + 1 periods after the last command's stamp (the
    # last command drove the period after it) and every later one has the knee at 0 V.
    last_cmd = max(t for t, _ in watch.cmds["knee"])
    watch.spin_for(0.5)
    deadline = last_cmd + (WATCHDOG + 1) * DT_NS
    after = [(t, v[knee]) for t, v in watch.motor if t >= deadline]
    assert len(after) >= 20, "no /motor_states after the trip"
    assert all(v == 0.0 for _, v in after), \
        f"knee still driven after {WATCHDOG} periods without a command: {after[:5]}"
    # The hip is still driven: its controller answers, its drive is on.
    t_kill = watch.states[-1][0]
    watch.spin_until(lambda: watch.driven("hip") and watch.answered("hip", t_kill) >= 50,
                     WAIT_S, "the hip to keep being driven")
    hip_v = [v[0] for t, v in watch.motor if t > t_kill]
    assert np.count_nonzero(hip_v) >= 0.9 * len(hip_v)
    assert watch.drive("knee")[1] == SAFE_MESSAGE  # and the knee stays safe meanwhile

    # A new knee controller: the joint leaves the safe state after RECOVERY fresh commands.
    n_before = len(watch.cmds["knee"])
    t_restart = watch.states[-1][0]
    graph.start("gpc_knee")
    watch.spin_until(lambda: watch.driven("knee") and len(watch.cmds["knee"]) >= n_before + 20,
                     START_S, "the knee to recover")
    assert int(watch.drive("knee")[2]["recoveries"]) >= recoveries0 + 1
    watch.spin_for(0.3)
    new_cmds = {t for t, _ in watch.cmds["knee"][n_before:]}
    on = min(t for t, v in watch.motor if t > t_restart and v[knee] != 0.0)
    # The first published state with the knee driven follows RECOVERY states in a row that
    # the new controller answered: the last published one before it and the RECOVERY - 1
    # periods before that. (When the plant catches up lost ticks it integrates several
    # periods and publishes only the last: only a published state can get a fresh answer.)
    # This process may discover the new controller later than the plant does: the rule is
    # checked when it saw the new controller's commands from before the recovery on (the
    # in-process test_realtime.py checks it always).
    prev = max(t for t, *_ in watch.states if t < on)
    if min(new_cmds) <= prev - (RECOVERY - 1) * DT_NS:
        assert all(prev - k * DT_NS in new_cmds for k in range(RECOVERY)), \
            (sorted((t - prev) // DT_NS for t in new_cmds if t <= on), (on - prev) // DT_NS)
    watch.assert_states_finite_and_in_range()
    _stopped_cleanly(graph)


# ============================================================================ late controller
def test_stalled_controller_is_late_then_safe_and_recovers_when_it_resumes(running) -> None:
    """A controller that stalls (SIGSTOP for 1 s, then SIGCONT): the held command is counted
    as misses, the watchdog makes the joint safe, and when the controller answers in time
    again the joint recovers. The other joint is not affected."""
    graph, watch = running
    v0 = watch.settled()
    late0, misses0 = int(v0["late_commands"]), int(v0["misses"])
    bad0 = int(v0["bad_stamps"])
    trips0, recoveries0 = int(v0["watchdog_trips"]), int(v0["recoveries"])
    # Then the controller itself stalls.
    proc = graph.procs["gpc_knee"]
    proc.send_signal(signal.SIGSTOP)
    try:
        watch.spin_until(lambda: watch.drive("knee")[1] == SAFE_MESSAGE, WAIT_S,
                         "the stalled knee's watchdog to trip")
        watch.spin_for(1.0)
    finally:
        proc.send_signal(signal.SIGCONT)
    watch.spin_until(lambda: watch.driven("knee") and
                     int(watch.drive("knee")[2]["recoveries"]) > recoveries0, WAIT_S,
                     "the knee to recover after SIGCONT")
    v = watch.drive("knee")[2]
    assert int(v["watchdog_trips"]) > trips0
    assert int(v["misses"]) >= misses0 + WATCHDOG
    # (The states queued while it was stopped are superseded by the newest one when it
    # resumes, so it need not send late answers at all: late answers are counted in
    # test_realtime.py::test_a_command_stamped_far_from_its_state_is_refused_as_a_bad_stamp.)
    assert int(v["late_commands"]) >= late0 and int(v["bad_stamps"]) >= bad0
    watch.spin_until(lambda: watch.driven("hip"), WAIT_S, "the hip driven")
    watch.assert_states_finite_and_in_range()
    _stopped_cleanly(graph)


# ============================================================================ garbage commands
GARBAGE = [
    # (fields of the JointState, reason on /diagnostics)
    (dict(name=["hip"], effort=[math.nan]), "command.effort[0] = nan is not finite"),
    (dict(name=["hip"], effort=[math.inf]), "command.effort[0] = inf is not finite"),
    (dict(name=["knee"], effort=[1.0]), "command.name = ['knee'] must be ['hip']"),
    (dict(name=["hip", "knee"], effort=[1.0, 1.0]), "must be ['hip']"),
    (dict(name=["hip"], effort=[1.0, 2.0]), "command.effort has length 2, expected 1"),
    (dict(name=["hip"], effort=[]), "command.effort has length 0, expected 1"),
    (dict(name=["hip"], effort=[500.0]), "is out of range: |value| must be <="),
    (dict(name=["hip"], effort=[1.0], position=[0.1]), "command.position has length 1"),
]


def test_commands_from_another_writer_are_refused_and_never_reach_the_plant(
        running) -> None:
    """Another process's writer on /hip/command (this test's node): garbage of every kind,
    and valid-looking answers of +50 N m stamped with the newest state (which would take the
    controller's place for that period), all refused as a foreign writer before decoding,
    counted, and reported ERROR naming the node; the controller keeps driving the hip. (The
    content rules for the pinned writer's own garbage: test_lockstep.py.)"""
    graph, watch = running
    pub = watch.node.create_publisher(JointState, common.command_topic("hip"),
                                      QoSProfile(depth=100,
                                                 reliability=ReliabilityPolicy.RELIABLE))
    watch.spin_until(lambda: pub.get_subscription_count() >= 1, WAIT_S,
                     "the plant to subscribe to the test's /hip/command publisher")
    hip0 = watch.settled("hip")
    rejected0, dup0 = int(hip0["rejected_commands"]), int(hip0["duplicate_answers"])
    foreign0 = int(hip0["foreign_refused"])
    assert hip0["pinned_writer"] == "gpc_hip"
    t0 = watch.states[-1][0]
    sent = 0
    for fields, _reason in GARBAGE + [(dict(name=["hip"], effort=[50.0]), "")] * 3:
        for _ in range(4):
            msg = JointState(**fields)
            cv.ns_to_time(watch.states[-1][0], msg.header.stamp)
            pub.publish(msg)
            sent += 1
            watch.spin_for(0.01)
    watch.spin_until(lambda: int(watch.drive("hip")[2].get("foreign_refused", -1))
                     >= foreign0 + sent, WAIT_S, "the plant to refuse every foreign command")
    level, message, values = watch.drive("hip")
    assert int(values["foreign_refused"]) == foreign0 + sent   # each one counted, exactly
    assert int(values["rejected_commands"]) == rejected0       # never decoded
    assert "fault_watcher: " in values["foreign_writers"]
    assert values["pinned_writer"] == "gpc_hip"
    assert level == 2 and "foreign writer 'fault_watcher' on /hip/command refused" in message
    # None displaced the controller's command (it would then have been a duplicate answer),
    # and the hip is driven by its controller.
    watch.spin_until(lambda: watch.answered("hip", t0) >= 50 and
                     watch.drive("hip")[2]["safe_state"] == "false", WAIT_S,
                     "the hip to be driven by its controller")
    assert int(watch.drive("hip")[2]["duplicate_answers"]) == dup0
    watch.assert_states_finite_and_in_range()
    vmax = DEFAULT_MOTORS[0].voltage_limit_V
    assert all(abs(v[0]) <= vmax * (1 + 1e-12) for _, v in watch.motor)
    # SIGTERM stops every process (common.ShutdownSignals: the spin returns, the nodes are
    # destroyed, then the context is shut down: no hang).
    _stopped_cleanly(graph, signal.SIGTERM)


# ============================================================================ stale reference
def test_stopped_reference_is_reported_stale_and_held(running) -> None:
    graph, watch = running
    watch.spin_until(lambda: len(watch.refs) >= 2, WAIT_S, "two /gait_reference messages")
    graph.kill("gait_reference")
    held = {j: int(watch.controller(j)[2]["reference_held_steps"]) for j in JOINTS}
    t_stop = watch.states[-1][0]

    def stale(j: str) -> bool:
        level, message, values = watch.controller(j)
        return level == 1 and message == "reference stale: holding its last point" and \
            int(values["reference_held_steps"]) >= held[j] + 20
    watch.spin_until(lambda: stale("hip") and stale("knee"), WAIT_S,
                     "both controllers to report the stale reference")
    # They keep answering every state, with commands within their limits; both drives stay on.
    watch.spin_until(lambda: watch.answered("hip", t_stop) >= 150 and
                     watch.answered("knee", t_stop) >= 150, WAIT_S, "commands on the hold")
    watch.spin_until(lambda: watch.driven("hip", "knee"), WAIT_S, "both drives driven")
    for j in JOINTS:  # every command either controller sent: finite, within its limits
        sent_after = [e for t, e in watch.raw_cmds[j] if t > t_stop]
        assert len(sent_after) >= 150
        assert all(len(e) == 1 and math.isfinite(e[0]) and abs(e[0]) <= U_MAX[j]
                   for e in sent_after), j

    # Held, not extrapolated: the leg settles at the last reference point and stays there.
    ends = np.array(watch.refs[-2:])  # the last message (one more may have been in flight)

    def settled() -> bool:
        recent = np.array([q for t, q, *_ in watch.states[-50:]])
        if len(recent) < 50:
            return False
        still = np.all(np.ptp(recent, axis=0) < np.deg2rad(0.5))
        near = np.any(np.all(np.abs(recent[-1] - ends) < np.deg2rad(3.0), axis=1))
        return bool(still and near)
    watch.spin_until(settled, WAIT_S, "the leg to settle at the held reference point")
    assert stale("hip") and stale("knee")
    watch.assert_states_finite_and_in_range()
    _stopped_cleanly(graph)


# ============================================================================ shutdown race
class _SignalledMidCallback(Node):
    """A node whose timer callback is interrupted by what rclpy's SIGINT/SIGTERM handler
    does (shut the context down) and then finishes, as every node's callbacks do."""

    def __init__(self) -> None:
        super().__init__("signalled_mid_callback")
        self.pub = self.create_publisher(DiagnosticArray, "/diagnostics_race", 10)
        self.create_timer(0.01, self._tick)

    def _tick(self) -> None:
        rclpy.shutdown()                      # the signal arrives here
        self.pub.publish(DiagnosticArray())   # the rest of the callback


# Regression: something else (formerly rclpy's signal handler, now only an rclpy.shutdown()
# from elsewhere) shuts the context down under a running callback, which then publishes on the
# dead context (RCLError). spin_factories takes an exception raised after the context stopped
# being ok() as the shutdown it is (exit 0).
def test_signal_during_a_callback_still_exits_cleanly() -> None:
    opts = argparse.Namespace(rt_priority=0, executor="events", threads=None)
    try:
        assert common.spin_factories([_SignalledMidCallback], opts, ["signalled"]) == 0
    finally:
        rclpy.try_shutdown()
