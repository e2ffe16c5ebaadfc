"""Voltage command mode of the controller nodes, in-process (private context and DDS domain).

- the anti-windup sees the voltage clip: while the supply limits the torque (back-EMF at
  speed), the GPC memory and the integrators hold the torque actually applied, so the command
  leaves the limit as soon as the error reverses;
- the torque-to-voltage conversion uses the motor the node is configured with (its
  ``<joint>_motor.*`` parameters, the plant's names), not the datasheet default;
- one parameters file gives the plant and the controllers the same motor (a ``/**``
  section), the shipped configs included.

The test plays the plant: it publishes ``/gait_reference`` and one ``/joint_states`` at a time,
and reads the node's answers on ``/<joint>/command``.
"""

from __future__ import annotations

import time

from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros import parameters as prm
from gpcleg_ros.core.actuator import DEFAULT_MOTORS
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.joint_controller import MOTOR_FIELDS, motor_specs
from gpcleg_ros.nodes.leg_plant import LegPlantNode, leg_plant_specs
from gpcleg_ros.nodes.pid_controller import PidControllerNode

REPO = Path(__file__).resolve().parents[2]
TS_NS = 10_000_000                    # 100 Hz
T0_NS = 1_000_000_000                 # first state at t = 1 s after the fake plant's base
#: The tests play the plant with step references and states faster than the wall clock: the
#: controllers' input rules are widened (stamps within an hour, steps of 0.1 rad in 10 ms).
LOOSE = {"stamp_tolerance_s": 3600.0, "reference.max_acceleration_rad_s2": [1.0e5, 1.0e5]}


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
        # Stamps near the wall clock (the controllers refuse states stamped beyond their
        # stamp_tolerance_s from it), on the whole second: the 10 ms grid is kept.
        self.base_ns = time.time_ns() // 10**9 * 10**9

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
        self.ref_pub.publish(w.fill(self.base_ns, [i * TS_NS for i in range(n)], pos, np.zeros((n, 2))))
        assert self.graph.spin_until(lambda: len(ctl._segments) > 0, 5.0), "no reference"

    def answer(self, k: int, y_rad: float, dq_rad_s: float) -> float:
        """State k (stamp t0 + k Ts) with this joint at (y, dq); the command that answers it."""
        j = JOINTS.index(self.joint)
        pos, vel = np.zeros(2), np.zeros(2)
        pos[j], vel[j] = y_rad, dq_rad_s
        n0 = len(self.commands)
        stamp = self.base_ns + T0_NS + k * TS_NS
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
                                          parameter_overrides=P(**LOOSE, command_mode="voltage")))
    else:
        ctl = graph.add(PidControllerNode("pid_hip", joint="hip", context=graph.ctx,
                                          parameter_overrides=P(**LOOSE, command_mode="voltage",
                                                                kp=100.0, ki=200.0, kd=2.0)))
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


# ---- 2. the configured motor, not the datasheet's ------------------------------------------
MOTOR = {"hip_motor.resistance_ohm": 0.42, "hip_motor.torque_constant_NmA": 0.03,
         "hip_motor.gear_ratio": 100.0, "hip_motor.back_emf_Vs": 0.03,
         "hip_motor.supply_voltage_V": 24.0}


def test_voltage_conversion_uses_the_configured_motor(graph, P) -> None:
    """Proportional-only PID (u = kp (w - y), w = 0): each command in closed form,
    v = clip(R u / (r Kt) + Kb r q', +-0.95 V_supply) with the node's motor parameters:
    R = 0.42 ohm, r Kt = 3 N m/A, Kb r = 3 V s/rad, 22.8 V (the datasheet motor: 0.21 ohm,
    3.09 N m/A, 3.08 V s/rad, 34.2 V)."""
    ctl = graph.add(PidControllerNode("pid_hip", joint="hip", context=graph.ctx,
                                      parameter_overrides=P(**LOOSE, command_mode="voltage", kp=100.0,
                                                            ki=0.0, kd=0.0, **MOTOR)))
    plant = FakePlant(graph, "hip")
    plant.connect(ctl, np.zeros(400))
    cases = [  # (y rad, dq rad/s, expected V)
        (-0.1, 0.0, 0.42 * 10.0 / 3.0),                 # 1.4 V (datasheet: 0.68 V)
        (0.05, 2.0, 0.42 * -5.0 / 3.0 + 3.0 * 2.0),     # 5.3 V
        (-0.5, 1.0, 0.42 * 50.0 / 3.0 + 3.0 * 1.0),     # 10 V
        (-0.6, 5.0, 22.8),                               # 23.4 V demanded: the 24 V supply clips
        (0.6, -5.0, -22.8),
    ]
    for k, (y, dq, expected) in enumerate(cases):
        assert plant.answer(k, y, dq) == pytest.approx(expected, abs=1e-9), (y, dq)
    m = ctl.common.motor
    assert (m.resistance_ohm, m.torque_per_amp_Nm_A, m.voltage_limit_V) == \
        pytest.approx((0.42, 3.0, 22.8))


# ---- 3. one parameters file, one motor -----------------------------------------------------
def _controllers_and_plant(ctx, params_file: Path):
    args = ["--ros-args", "--params-file", str(params_file)]
    plant = LegPlantNode(context=ctx, cli_args=args)
    ctls = [cls(f"{kind}_{j}", context=ctx, cli_args=args)
            for kind, cls in (("gpc", GpcControllerNode), ("pid", PidControllerNode))
            for j in JOINTS]
    return plant, ctls


def test_a_shared_section_gives_plant_and_controllers_the_same_motor(ros_context,
                                                                      tmp_path) -> None:
    shared = {**MOTOR, "knee_motor.current_limit_A": 12.0}
    doc = {"/**": {"ros__parameters": shared},
           **{f"{kind}_{j}": {"ros__parameters": {"joint": j, "command_mode": "voltage"}}
              for kind in ("gpc", "pid") for j in JOINTS},
           "leg_plant": {"ros__parameters": {"command_mode": "voltage"}}}
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    plant, ctls = _controllers_and_plant(ros_context, path)
    try:
        assert plant.motors[0].resistance_ohm == 0.42 and plant.motors[1].current_limit_A == 12.0
        for c in ctls:
            assert c.common.motor == plant.motors[c.joint_index], c.get_name()
            assert c._motor is c.common.motor
            # a controller declares its own joint's motor only
            other = JOINTS[1 - c.joint_index]
            assert not c.has_parameter(f"{other}_motor.resistance_ohm")
    finally:
        for n in [plant, *ctls]:
            n.destroy_node()


@pytest.mark.parametrize("config", ["paper_100hz.yaml", "fast_1khz.yaml"])
def test_shipped_configs_give_the_controllers_the_plants_motors(ros_context, config) -> None:
    plant, ctls = _controllers_and_plant(ros_context, REPO / "config" / config)
    try:
        # The shipped values are the datasheet defaults, written out exactly (the runs and
        # their documented results do not change).
        assert plant.motors == DEFAULT_MOTORS
        for c in ctls:
            assert c.common.motor == plant.motors[c.joint_index], c.get_name()
    finally:
        for n in [plant, *ctls]:
            n.destroy_node()


def test_motor_parameters_are_the_plants() -> None:
    """Same names, defaults, units, rules and read-only flag as leg_plant's, so one value in
    the parameters file means the same to both."""
    plant = prm.specs_by_name(leg_plant_specs())
    for joint in JOINTS:
        specs = motor_specs(joint)
        assert [s.name for s in specs] == [f"{joint}_motor.{n}" for n in MOTOR_FIELDS]
        for s in specs:
            p = plant[s.name]
            assert (s.default, s.unit, s.rule, s.read_only) == \
                (p.default, p.unit, p.rule, p.read_only), s.name
            assert "leg_plant" in s.description and "/**" in s.description


def test_bad_motor_parameter_is_refused_by_name(ros_context) -> None:
    with pytest.raises(prm.ParameterError,
                       match=r"'hip_motor.resistance_ohm' = 0.0 is invalid: must be a finite "
                             r"number > 0"):
        GpcControllerNode("gpc_hip", joint="hip", context=ros_context,
                          parameter_overrides=[Parameter(
                              "hip_motor.resistance_ohm", value=0.0)])
    node = PidControllerNode("pid_knee", joint="knee", context=ros_context)
    try:
        res = node.set_parameters([Parameter("knee_motor.gear_ratio",
                                                             value=10.0)])
        assert not res[0].successful and "read-only" in res[0].reason
        assert node.common.motor == DEFAULT_MOTORS[1]
    finally:
        node.destroy_node()
