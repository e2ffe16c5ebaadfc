"""Voltage command mode of the controller nodes, in-process (private context and DDS domain).

- the anti-windup sees the voltage clip: while the supply limits the torque (back-EMF at
  speed), the GPC memory and the integrators hold the torque actually applied, so the command
  leaves the limit as soon as the error reverses.

The test plays the plant: it publishes ``/gait_reference`` and one ``/joint_states`` at a time,
and reads the node's answers on ``/<joint>/command``.
"""

from __future__ import annotations

import numpy as np
import pytest
import rclpy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.actuator import DEFAULT_MOTORS
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.pid_controller import PidControllerNode

TS_NS = 10_000_000                    # 100 Hz
T0_NS = 1_000_000_000                 # first state at t = 1 s


class FakePlant:
    """Publishes a reference and states; collects the controller's commands."""

    def __init__(self, graph, joint: str) -> None:
        self.graph = graph
        self.joint = joint
        self.node = graph.add(rclpy.create_node("fake_plant", context=graph.ctx))
        self.ref_pub = self.node.create_publisher(JointTrajectory, common.REFERENCE_TOPIC,
                                                  common.REFERENCE_QOS)
        self.state_pub = self.node.create_publisher(JointState, common.JOINT_STATES_TOPIC,
                                                    common.STATE_PUB_QOS)
        self.rec = graph.recorder({common.command_topic(joint): JointState})

    @property
    def commands(self) -> list[JointState]:
        return self.rec.data[common.command_topic(self.joint)]

    def connect(self, ctl, reference_rad: np.ndarray) -> None:
        """Wait for the node's subscriptions, then send a reference on the 10 ms grid from
        t = 0: ``reference_rad[i]`` at i x 10 ms for this joint, 0 for the other."""
        assert self.graph.spin_until(
            lambda: self.state_pub.get_subscription_count() > 0
            and self.ref_pub.get_subscription_count() > 0
            and self.rec.node.count_publishers(common.command_topic(self.joint)) > 0, 5.0)
        n = len(reference_rad)
        pos = np.zeros((n, 2))
        pos[:, JOINTS.index(self.joint)] = reference_rad
        w = cv.TrajectoryWriter(JOINTS, n)
        self.ref_pub.publish(w.fill(0, [i * TS_NS for i in range(n)], pos, np.zeros((n, 2))))
        assert self.graph.spin_until(lambda: len(ctl._segments) > 0, 5.0), "no reference"

    def answer(self, k: int, y_rad: float, dq_rad_s: float) -> float:
        """State k (stamp t0 + k Ts) with this joint at (y, dq); the command that answers it."""
        j = JOINTS.index(self.joint)
        pos, vel = np.zeros(2), np.zeros(2)
        pos[j], vel[j] = y_rad, dq_rad_s
        n0 = len(self.commands)
        stamp = T0_NS + k * TS_NS
        self.state_pub.publish(cv.arrays_to_joint_state(stamp, JOINTS, pos, vel, np.zeros(2)))
        assert self.graph.spin_until(lambda: len(self.commands) > n0, 5.0), f"no answer to {k}"
        msg = self.commands[-1]
        assert cv.time_to_ns(msg.header.stamp) == stamp
        return float(msg.effort[0])


# ---- 1. anti-windup sees the voltage clip --------------------------------------------------
@pytest.mark.parametrize("kind, e1, e2", [
    # GPC+I, the paper's hip design: the GPC's incremental memory is what winds up (it
    # believed in u_max = 74 N m while the drive delivered 27 N m); before the fix the
    # command stayed at the voltage limit for 12 samples after the reversal.
    ("gpc", 0.1, -0.02),
    # PID with a strong integrator (kp = 100, ki = 200, kd = 0): before the fix the
    # integrator wound up to 40 N m and held the limit for 78 samples after the reversal.
    ("pid", 0.2, -0.05),
])
def test_voltage_clip_does_not_wind_up_the_controller(graph, P, kind, e1, e2) -> None:
    """The hip moves at 10.5 rad/s: back-EMF (32.3 V) leaves 1.9 V of the 34.2 V supply, so
    the drive delivers at most 27.3 N m, well inside u_max = 74.16 N m. For 1 s the error is
    e1 > 0 (the voltage clips at +34.2 V), then e2 < 0: the command must leave +34.2 V at once.
    """
    if kind == "gpc":
        ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                          parameter_overrides=P(command_mode="voltage")))
    else:
        ctl = graph.add(PidControllerNode("pid_hip", joint="hip", context=graph.ctx,
                                          parameter_overrides=P(command_mode="voltage",
                                                                kp=100.0, ki=200.0, kd=0.0)))
    vmax = DEFAULT_MOTORS[0].voltage_limit_V
    n1, n2 = 100, 60
    k_rev = 100 + n1                          # grid index of the reversal (t = 2 s)
    ref = np.where(np.arange(k_rev + n2 + 40) < k_rev, e1, e2)
    plant = FakePlant(graph, "hip")
    plant.connect(ctl, ref)
    # The error is the reference's: the measured angle stays 0 (the test plays the plant).
    v = np.array([plant.answer(k, 0.0, 10.5) for k in range(n1 + n2)])
    assert np.all(np.abs(v) <= vmax)
    assert np.isclose(v[:n1], vmax, rtol=0, atol=1e-9).sum() >= 0.8 * n1  # clipped meanwhile
    after = v[n1:]
    assert after[0] < vmax - 0.1, f"still at the voltage limit after the reversal: {after[:15]}"
    assert not np.any(np.isclose(after, vmax, rtol=0, atol=1e-9)), after[:15]
    assert ctl.saturated_steps >= 0.8 * n1  # the clip counts as saturation
