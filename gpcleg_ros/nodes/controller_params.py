"""The joint controllers' shared parameters: specs, the validated common config, the joint and
motor they resolve to, and the reference plausibility bounds.

Pure parameter logic (no rclpy), apart from the node so that joint_controller.py holds the
controller node's behaviour; joint_controller re-exports every name here. leg_plant declares
the same ``<joint>_motor.*`` names (MOTOR_FIELDS, :func:`motor_specs`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from gpcleg_ros.core.actuator import DEFAULT_MOTORS, DriveMode, MotorParams
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.core.reference_check import (DEFAULT_MAX_POINT_SPACING_S, DEFAULT_MAX_SPAN_S,
                                             DEFAULT_POSITION_MARGIN_RAD, ReferenceLimits)
from gpcleg_ros.nodes import common
from gpcleg_ros.parameters import (Check, ParameterError, Spec, choice, float_list, floating,
                                   integer, string, string_list)


@dataclass(frozen=True)
class ControllerCommon:
    """Validated parameters shared by every controller node."""

    joint: str
    rate_hz: float
    command_mode: str
    u_min_Nm: float
    u_max_Nm: float
    reference_topic: str
    state_topic: str
    command_topic: str
    diagnostics_period_s: float
    executor: str
    motor: MotorParams       # the joint's actuator, from the <joint>_motor.* parameters


#: MotorParams fields a controller takes as parameters, with unit and rule: the same names,
#: units and rules as leg_plant's ``<joint>_motor.*`` (test_joint_controller_voltage checks).
MOTOR_FIELDS: dict[str, tuple[str, Check]] = {
    "rotor_inertia_kgm2": ("kg m^2", floating(gt=0.0)),
    "viscous_friction_Nms": ("N m s/rad", floating(ge=0.0)),
    "torque_constant_NmA": ("N m/A", floating(gt=0.0)),
    "back_emf_Vs": ("V s/rad", floating(gt=0.0)),
    "resistance_ohm": ("ohm", floating(gt=0.0)),
    "gear_ratio": ("", floating(gt=0.0)),
    "supply_voltage_V": ("V", floating(gt=0.0)),
    "current_limit_A": ("A", floating(gt=0.0)),
    "max_output_fraction": ("", floating(gt=0.0, le=1.0)),
}


def motor_specs(joint: str) -> list[Spec]:
    """``<joint>_motor.*``: the actuator of ``joint`` (defaults: the datasheet DEFAULT_MOTORS).

    Decision: a controller knows its motor from parameters of its own, declared under the
    plant's names (``hip_motor.resistance_ohm``, ...), read-only like the plant's, and
    validated into ``ControllerCommon.motor``. A node cannot read another node's parameters
    at start-up without depending on it running, so the parameters file is the single source:
    a ``/**`` section holding ``hip_motor.*`` and ``knee_motor.*`` reaches leg_plant and every
    controller (each reads its own joint's), and they agree by construction.
    """
    m = DEFAULT_MOTORS[JOINTS.index(joint)]
    return [
        Spec(f"{joint}_motor.{name}", getattr(m, name),
             f"{joint} actuator {name} (default: {m.name}); voltage command mode converts the "
             "torque demand to volts and limits it with this motor. Same name, unit and rule "
             "as leg_plant's parameter: set both from one '/**' section of the parameters "
             "file so the controller's motor is the plant's", check, unit=unit, read_only=True)
        for name, (unit, check) in MOTOR_FIELDS.items()
    ]


def motor_from(values: dict[str, Any], joint: str) -> MotorParams:
    """The joint's MotorParams from validated ``<joint>_motor.*`` values (as leg_plant builds
    its own: the datasheet motor with these fields replaced); ParameterError if the core
    refuses the combination."""
    kw = {n: values[f"{joint}_motor.{n}"] for n in MOTOR_FIELDS}
    try:
        return dataclasses.replace(DEFAULT_MOTORS[JOINTS.index(joint)], **kw)
    except ValueError as exc:
        raise ParameterError(f"{joint}_motor.*", kw, str(exc)) from None


def joint_spec(default: str | None = None) -> Spec:
    """``joint``: no default of its own (a controller must not drive a joint by accident):
    the node resolves it from the parameter or its name, :func:`resolve_joint`."""
    return Spec("joint", default, "joint this controller drives; no default: set it, or name "
                "the node after its joint (gpc_hip, pid_knee: the name contains exactly one of "
                f"{', '.join(JOINTS)})", choice(JOINTS), read_only=True)


def joint_named_by(node_name: str) -> str | None:
    """The joint a node name names: the one of JOINTS it contains, when exactly one."""
    found = [j for j in JOINTS if j in node_name]
    return found[0] if len(found) == 1 else None


def resolve_joint(node_name: str, given: Any = None) -> str:
    """The controller's joint from the ``joint`` parameter (``given``, None when not set) and
    the node name; ParameterError when neither names one, or when they disagree."""
    named = joint_named_by(node_name)
    if given is not None:
        joint = joint_spec().validate(given)
        if named is not None and named != joint:
            raise ParameterError("joint", given, f"the node name '{node_name}' names the "
                                 f"{named} joint: set joint to '{named}' or run the node under "
                                 f"a name of the {joint} joint (-r __node:=...)")
        return joint
    if named is None:
        raise ParameterError("joint", None, "must be set: no default, and the node name "
                             f"'{node_name}' names no joint (it names one when it contains "
                             f"exactly one of {list(JOINTS)!r}, e.g. gpc_hip); give -p "
                             "joint:=hip|knee or -r __node:=gpc_<joint>")
    return named


def default_torque_limit(motor: MotorParams) -> float:
    """Default |u_min_Nm|, |u_max_Nm|: the motor's peak joint torque, rounded to 1e-3 N m but
    never above it."""
    peak = motor.peak_torque_Nm
    r = round(peak, 3)
    return r if r <= peak else peak


def controller_common_specs(joint: str, motor: MotorParams | None = None) -> list[Spec]:
    """Parameters common to GPC and PID nodes (defaults per joint; the torque limits default
    to +- the peak joint torque of ``motor``, the node's ``<joint>_motor``, else the
    datasheet's)."""
    peak = default_torque_limit(motor or DEFAULT_MOTORS[JOINTS.index(joint)])
    return [
        Spec("rate_hz", 100.0, "control rate; must equal the plant's (sample time 1/rate_hz)",
             floating(gt=0.0, le=100000.0), unit="Hz", read_only=True),
        Spec("command_mode", "torque", "what the command means: torque (N m) or voltage (V); "
             "must match the plant", choice([m.value for m in DriveMode]), read_only=True),
        Spec("u_min_Nm", -peak, "lower torque limit of the controller (anti-windup); "
             "within +- the peak joint torque of the <joint>_motor (r Kt I_max), default its "
             "negative; voltage command mode also limits to what the <joint>_motor can deliver "
             "at the measured speed", floating(), unit="N m"),
        Spec("u_max_Nm", peak, "upper torque limit of the controller (anti-windup); within "
             "+- the peak joint torque of the <joint>_motor (r Kt I_max), default it; voltage "
             "command mode also limits to what the <joint>_motor can deliver at the measured "
             "speed", floating(), unit="N m"),
        Spec("reference_topic", common.REFERENCE_TOPIC, "reference input topic",
             string(nonempty=True), read_only=True),
        Spec("state_topic", common.JOINT_STATES_TOPIC, "joint state input topic",
             string(nonempty=True), read_only=True),
        Spec("command_topic", "", "command output topic (empty: /<joint>/command)",
             string(), read_only=True),
    ] + motor_specs(joint) + input_safety_specs() + common.common_specs()


#: writer_pinning: auto = on in realtime, off in lockstep.
WRITER_PINNING = ("auto", "on", "off")


def input_safety_specs() -> list[Spec]:
    """What a controller believes of its inputs: the state's writer and stamps, the gap that
    re-initialises it, and the plausibility bounds of a reference (core.reference_check)."""
    return [
        Spec("writer_pinning", "auto", "pin this input to one writer (nodes/pinned_input.py): "
             "on, off, or auto = on in realtime, off in lockstep (a lockstep study runs "
             "isolated, and pinning costs it ~half its speed: a second reader and a doorbell "
             "callback per message)", choice(WRITER_PINNING), read_only=True),
        Spec("state_writers", [""], "node names allowed to publish the states this controller "
             "answers; the first of them whose valid state arrives is pinned, every other "
             "writer is refused and reported (ERROR naming its node); [] or [''] = any (the "
             "first valid writer is pinned); a restarted plant is re-pinned after state_gap_s",
             string_list(nonempty=False, unique=False), read_only=True),
        Spec("stamp_tolerance_s", 1.0, "a state stamped further than this from the node's "
             "clock (ROS time; /clock in lockstep) is refused and counted", floating(
                 gt=0.0, le=3600.0), unit="s"),
        Spec("state_gap_s", 0.5, "a gap in the state stream longer than this (plant restart, "
             "long stall) re-initialises the controller from the measured state",
             floating(gt=0.0, le=60.0), unit="s"),
        Spec("reinit_blend_s", 0.5, "after a re-initialisation (state gap, new plant) the "
             "reference is blended in from the measured angle over this time (quintic), so "
             "the joint is led back to the gait instead of being thrown at it", floating(
                 ge=0.0, le=10.0), unit="s"),
        Spec("reference.position_margin_rad", DEFAULT_POSITION_MARGIN_RAD, "a reference point "
             "beyond the joint limits by more than this is implausible: the whole message is "
             "refused", floating(ge=0.0, le=1.0), unit="rad"),
        Spec("reference.max_velocity_rad_s", [], "largest plausible reference speed [hip, "
             "knee]; [] = the actuators' no-load speeds", float_list(
                 length=(0, 2), element=floating(gt=0.0, le=1000.0)), unit="rad/s"),
        Spec("reference.max_acceleration_rad_s2", [], "largest plausible reference "
             "acceleration [hip, knee]; [] = 3 x what the drives' peak torques can produce",
             float_list(length=(0, 2), element=floating(gt=0.0, le=1.0e5)), unit="rad/s^2"),
        Spec("reference.max_point_spacing_s", DEFAULT_MAX_POINT_SPACING_S, "largest plausible "
             "spacing of two reference points", floating(gt=0.0, le=10.0), unit="s"),
        Spec("reference.max_points", 10000, "most points one reference message may hold (a "
             "bigger one would stall the executor while it is checked and interpolated; the "
             "shipped publisher sends 26-53)", integer(ge=2, le=10**6), unit="points"),
        Spec("reference.max_span_s", DEFAULT_MAX_SPAN_S, "largest plausible time from the "
             "first to the last point of one reference message", floating(gt=0.0, le=600.0),
             unit="s"),
    ]


def reference_limits(values: dict[str, Any], joint: str, motor: MotorParams
                     ) -> ReferenceLimits:
    """The plausibility bounds from validated ``reference.*`` values (this joint's motor in
    place of the datasheet's); ParameterError if the core refuses them."""
    motors = list(DEFAULT_MOTORS)
    motors[JOINTS.index(joint)] = motor
    try:
        return ReferenceLimits.from_leg(
            margin_rad=values["reference.position_margin_rad"],
            max_velocity_rad_s=values["reference.max_velocity_rad_s"] or None,
            max_acceleration_rad_s2=values["reference.max_acceleration_rad_s2"] or None,
            motors=motors, max_point_spacing_s=values["reference.max_point_spacing_s"],
            max_span_s=values["reference.max_span_s"])
    except ValueError as exc:
        raise ParameterError("reference.*", {k: v for k, v in values.items()
                                             if k.startswith("reference.")}, str(exc)) from None


def check_torque_limits(values: dict[str, Any]) -> None:
    """Torque limits (start-up and every run-time set): within +- the peak joint torque of
    the node's <joint>_motor, and u_min_Nm < u_max_Nm."""
    joint = values["joint"]
    peak = motor_from(values, joint).peak_torque_Nm
    for name in ("u_min_Nm", "u_max_Nm"):
        u = values[name]
        if not abs(u) <= peak * (1.0 + 1e-9):
            raise ParameterError(name, u, f"must be within +-{peak:.6g} N m, the peak joint "
                                 f"torque of {joint}_motor (gear_ratio x "
                                 "torque_constant_NmA x current_limit_A)")
    if not values["u_min_Nm"] < values["u_max_Nm"]:
        raise ParameterError("u_min_Nm", values["u_min_Nm"],
                             f"must be < u_max_Nm = {values['u_max_Nm']!r}")


def _param_value(v: Any) -> Any:
    """A validated value as rclpy takes it back (tuples as lists)."""
    return list(v) if isinstance(v, tuple) else v


#: Run-time parameters that change only how inputs are checked, not the controller.
INPUT_PARAMETERS = frozenset({
    "stamp_tolerance_s", "state_gap_s", "reinit_blend_s", "reference.position_margin_rad",
    "reference.max_velocity_rad_s", "reference.max_acceleration_rad_s2",
    "reference.max_point_spacing_s", "reference.max_span_s", "reference.max_points"})
