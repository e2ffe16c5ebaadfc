"""The controllers' reference input over DDS: serialized (raw) subscription, same rules as
conversions.read_trajectory, and a refused reference is counted and reported, never used."""

from __future__ import annotations

import time

import math

import numpy as np
import rclpy
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode


#: Stamps start here: near the wall clock (the controllers refuse states and references stamped
#: beyond their stamp_tolerance_s from it; the tests give them an hour), on a whole second.
T0 = time.time_ns() // 10**9 * 10**9
#: ... and a reference with a step (the second message's last point) is accepted.
LOOSE = {"stamp_tolerance_s": 3600.0, "reference.max_acceleration_rad_s2": [1.0e5, 1.0e5]}


def _reference(n: int = 40) -> JointTrajectory:
    pos = np.column_stack([np.linspace(0.0, 0.3, n), np.linspace(0.0, -0.5, n)])
    return cv.TrajectoryWriter(JOINTS, n).fill(T0, [i * 20_000_000 for i in range(n)],
                                               pos, np.ones((n, 2)))


def test_refused_reference_is_reported_and_a_good_one_is_used(graph, P) -> None:
    ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                      parameter_overrides=P(**LOOSE)))
    pub_node = graph.add(rclpy.create_node("ref_pub", context=graph.ctx))
    pub = pub_node.create_publisher(JointTrajectory, common.REFERENCE_TOPIC,
                                    common.REFERENCE_QOS)
    bad = _reference()
    bad.points[7].positions[1] = math.nan
    pub.publish(bad)
    assert graph.spin_until(lambda: ctl.bad_references == 1, 5.0)
    assert ctl.last_error == ("reference refused: trajectory.points[7].positions[1] = nan is "
                              "not finite (NaN and Inf are refused)")
    values = cv.diagnostic_values(ctl.diagnostics_status())
    assert values["bad_references"] == "1" and "points[7]" in values["last_error"]
    assert ctl._segments == []   # never used

    good = _reference()
    pub.publish(good)
    assert graph.spin_until(lambda: len(ctl._segments) == 1, 5.0)
    seg = ctl._segments[0].seg
    want = cv.read_trajectory(good, JOINTS)
    np.testing.assert_array_equal(seg.times_ns, want.times_ns)
    np.testing.assert_array_equal(seg.positions, want.positions)
    assert ctl.bad_references == 1


def _hip_with_feeder(graph, P):
    """A realtime gpc_hip and a node publishing references and states to it: (controller,
    reference publisher, state publisher, recorder of /hip/command)."""
    from sensor_msgs.msg import JointState
    ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                      parameter_overrides=P(**LOOSE)))
    node = graph.add(rclpy.create_node("feeder", context=graph.ctx))
    ref_pub = node.create_publisher(JointTrajectory, common.REFERENCE_TOPIC, common.REFERENCE_QOS)
    state_pub = node.create_publisher(JointState, common.JOINT_STATES_TOPIC,
                                      common.STATE_PUB_QOS)
    return ctl, ref_pub, state_pub, graph.recorder({"/hip/command": JointState})


def test_realtime_reference_is_read_after_the_next_command(graph, P) -> None:
    """While stepping in realtime a new reference is taken after the next commands, in their
    periods' slack (never between a state and its command), in four stages on the hip's turns
    (decode, checks, spline, table)."""
    ctl, ref_pub, state_pub, cmds = _hip_with_feeder(graph, P)
    ts_ns = 10_000_000

    def state(k: int) -> None:
        state_pub.publish(cv.arrays_to_joint_state(T0 + k * ts_ns, JOINTS, np.zeros(2),
                                                   np.zeros(2), np.zeros(2)))
        assert graph.spin_until(lambda: len(cmds.data["/hip/command"]) == k + 1, 5.0)

    first = _reference()
    ref_pub.publish(first)
    assert graph.spin_until(lambda: len(ctl._segments) == 1, 5.0)   # not started: at once
    state(0)
    state(1)
    second = _reference()
    second.points[-1].positions[0] = 0.25   # another message (same grid)
    ref_pub.publish(second)
    assert graph.spin_until(lambda: ctl.reference_waiting, 5.0)
    assert len(ctl._segments) == 1          # waiting for the next commands
    # Four stages, each after a command in the hip's turn (even commands: the knee takes the
    # odd ones); the commands in between use the first message.
    stages = []
    for k in range(2, 14):
        state(k)
        stages.append((ctl._ref_job.stages_run, ctl.reference_waiting, len(ctl._segments)))
        if len(ctl._segments) == 2:
            break
    # After the command of state(k) the hip has answered k + 1 states: its turn when even,
    # so the stages run after state(3), (5), (7) and (9); the table is in use after the last.
    assert stages == [(0, True, 1), (1, True, 1), (1, True, 1), (2, True, 1), (2, True, 1),
                      (3, True, 1), (3, True, 1), (4, False, 2)], stages
    np.testing.assert_array_equal(ctl._segments[-1].seg.positions,
                                  cv.read_trajectory(second, JOINTS).positions)
    assert ctl.bad_references == 0


def test_realtime_table_rows_are_resampled_ahead_in_the_slack(graph, P) -> None:
    """While stepping, the next rows of the reference table are resampled in a slack of the
    controller's turn before a step needs them: no step resamples its own window."""
    from gpcleg_ros.nodes import joint_controller as jc
    ctl, ref_pub, state_pub, cmds = _hip_with_feeder(graph, P)
    ref_pub.publish(_reference(200))   # 3.98 s: the steps stay within its table
    assert graph.spin_until(lambda: len(ctl._segments) == 1, 5.0)
    seg = ctl._segments[0]
    in_step = []
    orig_window = ctl._window

    def window(stamp_ns: int):
        before = seg.filled
        w = orig_window(stamp_ns)
        in_step.append(seg.filled != before)
        return w
    ctl._window = window
    n = 3 * jc.TABLE_CHUNK
    for k in range(n):
        state_pub.publish(cv.arrays_to_joint_state(T0 + k * 10_000_000, JOINTS, np.zeros(2),
                                                   np.zeros(2), np.zeros(2)))
        assert graph.spin_until(lambda: len(cmds.data["/hip/command"]) == k + 1, 5.0)
    assert len(in_step) == n
    # The first step lays out the table (its first rows); none after it resamples rows.
    assert not any(in_step[1:]), [i for i, x in enumerate(in_step) if x]
    assert seg.filled >= n + ctl.controller.preview_samples + 1


def test_realtime_diagnostics_go_out_after_a_command(graph, P) -> None:
    """While stepping, the periodic report waits for the next command; with no state for a
    whole diagnostics period it goes out from the timer."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                      parameter_overrides=P(diagnostics_period_s=0.2, **LOOSE)))
    node = graph.add(rclpy.create_node("feeder", context=graph.ctx))
    ref_pub = node.create_publisher(JointTrajectory, common.REFERENCE_TOPIC, common.REFERENCE_QOS)
    state_pub = node.create_publisher(JointState, common.JOINT_STATES_TOPIC,
                                      common.STATE_PUB_QOS)
    rec = graph.recorder({"/diagnostics": DiagnosticArray, "/hip/command": JointState})
    ref_pub.publish(_reference())
    assert graph.spin_until(lambda: len(ctl._segments) == 1, 5.0)
    state_pub.publish(cv.arrays_to_joint_state(T0, JOINTS, np.zeros(2), np.zeros(2),
                                               np.zeros(2)))
    assert graph.spin_until(lambda: len(rec.data["/hip/command"]) == 1, 5.0)
    assert graph.spin_until(lambda: ctl._diag_due, 2.0)     # the timer fired while stepping
    n = len(rec.data["/diagnostics"])
    graph.spin_for(0.05)
    assert len(rec.data["/diagnostics"]) == n                # held back for the next command
    state_pub.publish(cv.arrays_to_joint_state(T0 + 10_000_000, JOINTS, np.zeros(2),
                                               np.zeros(2), np.zeros(2)))
    assert graph.spin_until(lambda: len(rec.data["/diagnostics"]) == n + 1, 2.0)
    assert not ctl._diag_due and len(rec.data["/hip/command"]) == 2
    # No more states: the next due report goes out from the timer a period later.
    assert graph.spin_until(lambda: len(rec.data["/diagnostics"]) >= n + 2, 2.0)
