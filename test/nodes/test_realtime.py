"""Realtime faults in-process: a controller dies (watchdog -> safe state -> recovery) and the
reference stops (hold the last point, report it, no extrapolation)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from sensor_msgs.msg import JointState

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.parameters import ParameterError

WATCHDOG = 10
RECOVERY = 3


def _realtime_graph(graph, P, gait: dict | None = None):
    ctx = graph.ctx
    plant = graph.add(LegPlantNode(context=ctx, parameter_overrides=P(
        timing_mode="realtime", watchdog_periods=WATCHDOG, recovery_periods=RECOVERY,
        diagnostics_period_s=0.1)))
    ref = graph.add(GaitReferenceNode(context=ctx, parameter_overrides=P(**(gait or {}))))
    ctls = {j: graph.add(GpcControllerNode(f"gpc_{j}", joint=j, context=ctx,
                                           parameter_overrides=P(diagnostics_period_s=0.1)))
            for j in JOINTS}
    return plant, ref, ctls


def test_dead_controller_trips_the_watchdog_and_recovery_follows(graph, P) -> None:
    plant, _, ctls = _realtime_graph(graph, P)
    cmds = graph.recorder({"/knee/command": JointState})
    # Both joints start safe and leave it once their controller answers RECOVERY times.
    assert plant.safe == [True, True]
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0), plant.safe
    graph.spin_for(0.2)
    # (On a loaded machine an executor stall longer than WATCHDOG periods also trips it --
    # correctly: the leg was not controlled -- and it recovers; so count from here.)
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0), plant.safe
    trips0, recoveries0 = list(plant.watchdog_trips), list(plant.recoveries)

    graph.remove(ctls.pop("knee"))  # the knee controller dies
    assert graph.spin_until(lambda: plant.safe[1], 3.0), "watchdog did not trip"
    last_cmd_ns = max(cv.time_to_ns(m.header.stamp) for m in cmds.data["/knee/command"])
    periods = (plant.trip_stamp_ns[1] - last_cmd_ns) // plant.dt_ns
    # Tripped at the tick after WATCHDOG periods without an answer (1 = the last answer was
    # used in the next period).
    assert periods <= WATCHDOG + 1, periods
    assert plant.watchdog_trips[1] == trips0[1] + 1
    knee = plant.diagnostics_statuses()[2]
    assert knee.level == b"\x02" and "safe state (watchdog)" in knee.message
    assert cv.diagnostic_values(knee)["safe_state"] == "true"
    graph.spin_for(0.2)
    assert plant.safe[1] and np.all(np.isfinite(plant.plant.state.q_rad))
    assert graph.spin_until(lambda: not plant.safe[0], 3.0)  # the hip is still driven

    # A new knee controller comes up: recovery after RECOVERY fresh commands in a row.
    graph.add(GpcControllerNode("gpc_knee2", joint="knee", context=graph.ctx,
                                parameter_overrides=P()))
    assert graph.spin_until(lambda: not plant.safe[1], 5.0), "no recovery"
    assert plant.recoveries[1] == recoveries0[1] + 1
    assert plant.diagnostics_statuses()[2].message == "driven"


def test_stale_reference_is_held_and_reported(graph, P) -> None:
    plant, ref, ctls = _realtime_graph(graph, P, gait=dict(horizon_s=0.25, publish_rate_hz=20.0))
    cmds = graph.recorder({"/hip/command": JointState})
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0)
    hip = ctls["hip"]
    graph.spin_for(0.2)
    held0 = hip.reference_held  # start-up: states older than the first reference point
    graph.spin_for(0.2)
    assert hip.reference_held == held0  # covered while the reference runs
    graph.remove(ref)  # the reference stops
    assert graph.spin_until(lambda: hip.reference_held >= held0 + 20, 5.0)
    st = hip.diagnostics_status()
    assert st.level == b"\x01" and "reference stale" in st.message
    assert int(cv.diagnostic_values(st)["reference_held_steps"]) >= 20
    # Held, not extrapolated: far beyond the last message the window is its last point.
    last = hip._segments[-1].seg
    w = hip._window(last.end_ns + 10**9)
    assert w is None
    held = hip._held_window(last.end_ns + 10**9, 0.0)
    np.testing.assert_array_equal(held, np.broadcast_to(last.positions[-1], held.shape))
    u = np.array([m.effort[0] for m in cmds.data["/hip/command"]])
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= hip.common.u_max_Nm)
    # The loop keeps running on the held reference.
    assert graph.spin_until(lambda: plant.safe == [False, False], 3.0)


def test_miss_log_holds_every_missed_step_of_the_run(graph, P, tmp_path) -> None:
    log_path = tmp_path / "misses.csv"
    ctx = graph.ctx
    plant = graph.add(LegPlantNode(context=ctx, parameter_overrides=P(
        # the longest watchdog allowed (0.25 s at 100 Hz); misses count in the safe state too
        timing_mode="realtime", watchdog_periods=25, recovery_periods=RECOVERY,
        miss_log_path=str(log_path))))
    graph.add(GaitReferenceNode(context=ctx, parameter_overrides=P()))
    ctls = {j: graph.add(GpcControllerNode(f"gpc_{j}", joint=j, context=ctx,
                                           parameter_overrides=P())) for j in JOINTS}
    assert graph.spin_until(lambda: plant.run_steps > 5, 5.0), "run statistics did not start"
    graph.remove(ctls["knee"])  # from here every step misses the knee's answer
    misses0 = plant.run_step_misses
    assert graph.spin_until(lambda: plant.run_step_misses >= misses0 + 20, 3.0)
    graph.remove(plant)  # destroy_node writes the log
    lines = log_path.read_text().splitlines()
    assert lines[0].startswith("# leg_plant miss log") and "from_s,to_s,kind" in lines
    rows = np.array([[float(x) for x in ln.split(",")] for ln in lines
                     if ln and not ln.startswith(("#", "from_s"))])
    assert rows.shape == (plant.run_step_misses, 3)
    assert set(rows[:, 2]) <= {0.0, 1.0}
    assert np.all(rows[:, 1] > rows[:, 0]) and np.all(np.diff(rows[:, 1]) >= 0.0)
    # The windows are in this process's CLOCK_MONOTONIC and end within the test.
    assert rows[-1, 1] <= time.monotonic() and rows[-1, 1] > time.monotonic() - 10.0
    # An unanswered step's window spans about one period (publish -> next tick).
    unanswered = rows[rows[:, 2] == 0.0]
    assert len(unanswered) >= 20
    assert np.median(unanswered[:, 1] - unanswered[:, 0]) < 3 * plant.dt_ns * 1e-9


def test_miss_log_in_a_missing_directory_is_refused_at_start(ros_context, P, tmp_path) -> None:
    bad = tmp_path / "no_such_dir" / "misses.csv"
    with pytest.raises(ParameterError, match="miss_log_path.*directory does not exist"):
        LegPlantNode(context=ros_context, parameter_overrides=P(miss_log_path=str(bad)))


def test_a_long_design_is_built_off_the_control_path(graph, P) -> None:
    """A horizon the reference does not cover is refused at once; a long design (N2 = 250,
    ~0.3 s to build) is built in a worker thread while the old controller keeps answering,
    then swapped in; a design that fails there sets its parameters back and says so."""
    from rclpy.parameter import Parameter

    plant, _, ctls = _realtime_graph(graph, P, gait={"horizon_s": 3.0})
    hip = ctls["hip"]
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0), plant.safe
    graph.spin_for(0.3)
    r = hip.set_parameters([Parameter("n2", value=1000)])[0]
    assert not r.successful and "longer than the reference covers ahead" in r.reason
    old = hip.controller
    r = hip.set_parameters([Parameter("n2", value=250)])[0]
    # Returned before the design was done: it is still being built, off the control path.
    assert r.successful and hip._designer.busy
    assert hip.controller is old                       # still the old one, still answering
    answered = hip.answered
    assert graph.spin_until(lambda: hip.controller is not old, 30.0)
    assert hip.answered > answered and hip.controller.preview_samples == 250
    assert hip.parameter_values["n2"] == 250

    def fail(values, *args):
        raise ParameterError("model/GPC design", values["n2"], "refused for the test")
    hip.build_controller = fail
    cur = hip.controller
    assert hip.set_parameters([Parameter("n2", value=240)])[0].successful
    assert graph.spin_until(lambda: not hip._designer.busy and
                            hip.get_parameter("n2").value == 250, 30.0)
    assert hip.controller is cur and hip.parameter_values["n2"] == 250
    status = hip.diagnostics_status()
    assert status.level == b"\x01" and "refused after its design" in status.message


def test_a_command_stamped_far_from_its_state_is_refused_as_a_bad_stamp(graph, P) -> None:
    """Not a late answer but a stamp nowhere near the state it should answer (beyond
    stamp_tolerance_s): refused with its own reason and counted; the next good command is
    taken as always."""
    plant, _, _ = _realtime_graph(graph, P)
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0), plant.safe
    for offset_s in (1e6, -5.0):
        msg = JointState(name=["hip"], effort=[1.0])
        cv.ns_to_time(plant.stamp_ns + int(offset_s * 1e9), msg.header.stamp)
        assert plant._on_command(0, msg) is False
        assert "from the state it should answer (tolerance 1 s)" in plant.last_rejection[0]
    assert plant.bad_stamps == [2, 0] and plant.late == [plant.late[0], plant.late[1]]
    values = cv.diagnostic_values(plant.diagnostics_statuses()[1])
    assert values["bad_stamps"] == "2"
    # One period old: valid, within the tolerance, but past its tick: late, not used.
    late = JointState(name=["hip"], effort=[7.0])
    late0 = plant.late[0]
    cv.ns_to_time(plant.stamp_ns - plant.dt_ns, late.header.stamp)
    assert plant._on_command(0, late) is True
    assert plant.late[0] == late0 + 1 and plant.bad_stamps == [2, 0]
    assert plant._fresh_u[0] != 7.0 or not plant._fresh[0]
    ok = JointState(name=["hip"], effort=[1.0])
    cv.ns_to_time(plant.stamp_ns, ok.header.stamp)
    assert plant._on_command(0, ok) is True


def test_foreign_writer_action_safe_brakes_the_joint_while_it_publishes(graph, P) -> None:
    """With foreign_writer_action = safe, a second writer on /hip/command puts the hip in its
    safe state while it publishes (ERROR naming it); the knee is not affected, and the hip
    recovers once it stops."""
    import rclpy
    from rclpy.parameter import Parameter
    plant, _, _ = _realtime_graph(graph, P)
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0), plant.safe
    assert plant.set_parameters_atomically(
        [Parameter("foreign_writer_action", value="safe")]).successful
    node = graph.add(rclpy.create_node("intruder", context=graph.ctx))
    pub = node.create_publisher(JointState, "/hip/command", 10)
    writer = cv.CommandWriter("hip")
    timer = node.create_timer(0.005, lambda: pub.publish(writer.fill(plant.stamp_ns, 50.0)))
    assert graph.spin_until(lambda: plant.safe[0], 3.0), "the hip did not go safe"
    graph.spin_for(0.3)
    assert plant.safe[0] and not plant.safe[1]
    hip = plant.diagnostics_statuses()[1]
    assert hip.level == b"\x02" and "foreign writer 'intruder'" in hip.message
    assert "safe state while it publishes" in hip.message
    assert plant.foreign_safe_periods[0] > 10
    timer.cancel()
    assert graph.spin_until(lambda: not plant.safe[0], 5.0), "no recovery"
    assert plant._pins[0].pinned_node == "gpc_hip"


def test_a_horizon_the_reference_covers_only_at_times_is_refused(graph, P) -> None:
    """The default reference covers 0.52 s ahead at its least and up to 0.62 s just after a
    message (10 Hz): N2 = 55 (0.55 s) would run on a held reference part of every cycle, so it
    is refused whenever it is set; N2 = 35 (0.35 s) is taken."""
    from rclpy.parameter import Parameter
    plant, _, ctls = _realtime_graph(graph, P)
    hip = ctls["hip"]
    assert graph.spin_until(lambda: plant.safe == [False, False] and len(hip._segments) >= 2,
                            5.0)
    for _ in range(5):      # at several phases of the publish cycle
        r = hip.set_parameters([Parameter("n2", value=55)])[0]
        assert not r.successful and "at its least" in r.reason, r.reason
        graph.spin_for(0.037)
    # (0.35 s: inside the least coverage even when the loaded machine delays a publish)
    assert hip.set_parameters([Parameter("n2", value=35)])[0].successful
    assert hip.controller.preview_samples == 35


def test_periodic_reports_go_out_in_their_own_slots(graph, P) -> None:
    """Issue 14: while realtime stepping runs, the plant's, the hip's and the knee's periodic
    reports go out in their own slots of the report period (common.REPORT_PHASE, counted on
    the state stamps), so in one process they never share a control period."""
    from diagnostic_msgs.msg import DiagnosticArray

    from gpcleg_ros.nodes import common

    period_s = 0.2
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="realtime", diagnostics_period_s=period_s)))
    graph.add(GaitReferenceNode(context=graph.ctx, parameter_overrides=P()))
    for j in JOINTS:
        graph.add(GpcControllerNode(f"gpc_{j}", joint=j, context=graph.ctx,
                                    parameter_overrides=P(diagnostics_period_s=period_s)))
    assert graph.spin_until(lambda: plant.safe == [False, False], 5.0)
    graph.spin_for(0.5)
    diags = graph.recorder({"/diagnostics": DiagnosticArray})
    graph.spin_for(2.5)
    dt = plant.dt_ns
    n = round(period_s * 1e9 / dt)
    offsets: dict[str, list[int]] = {"plant": [], "hip": [], "knee": []}
    for m in diags.data["/diagnostics"]:
        name = m.status[0].name
        who = "plant" if name.endswith(": plant") else name.rsplit(" ", 1)[-1]
        if who in offsets:
            # The report starts in the slot and runs one stage per period (common.StagedJob):
            # its stamp, the node's clock when it is encoded, is 0-3 periods after the
            # slot's state stamp (1-2 stages, the commands' latency, and the plant's stamps
            # may lead its clock by the lateness of its first tick).
            slot = int(common.REPORT_PHASE[who] * n)
            offsets[who].append((cv.time_to_ns(m.header.stamp) // dt - slot) % n)
    for who, off in offsets.items():
        assert len(off) >= 8, (who, off)       # 2.5 s at one report per 0.2 s
        in_slot = sum(o in range(0, 4) for o in off)
        assert in_slot >= 0.75 * len(off), (who, off)
    # The three slots are 5 periods apart: no two reports in one period.
    slots = sorted(int(common.REPORT_PHASE[w] * n) for w in offsets)
    assert min(b - a for a, b in zip(slots, slots[1:] + [slots[0] + n])) >= 5


def test_report_slot_is_one_period_per_report() -> None:
    from gpcleg_ros.nodes import common

    dt = 1_000_000
    for phase in common.REPORT_PHASE.values():
        hits = [k for k in range(123_000, 126_000)
                if common.report_slot(k * dt + 17, dt, 1.0, phase)]
        assert len(hits) == 3 and hits[1] - hits[0] == 1000 and hits[2] - hits[1] == 1000
        assert hits[0] % 1000 == int(phase * 1000)
