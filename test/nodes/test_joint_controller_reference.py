"""The controllers' reference input over DDS: serialized (raw) subscription, same rules as
conversions.read_trajectory, and a refused reference is counted and reported, never used."""

from __future__ import annotations

import math

import numpy as np
import rclpy
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode


def _reference(n: int = 40) -> JointTrajectory:
    pos = np.column_stack([np.linspace(0.0, 0.3, n), np.linspace(0.0, -0.5, n)])
    return cv.TrajectoryWriter(JOINTS, n).fill(10**9, [i * 20_000_000 for i in range(n)],
                                               pos, np.ones((n, 2)))


def test_refused_reference_is_reported_and_a_good_one_is_used(graph, P) -> None:
    ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                      parameter_overrides=P()))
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
