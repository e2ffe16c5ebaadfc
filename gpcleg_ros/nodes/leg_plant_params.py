"""leg_plant's parameters: their specs, the validated config and the physics they build.

Pure parameter logic (no rclpy), apart from the node so that leg_plant.py holds the node's
behaviour; leg_plant re-exports every name here. The safety bounds (MAX_WATCHDOG_S,
MAX_RECOVERY_S, COMMAND_RANGE_MARGIN) are checked by :func:`command_limits`, at start-up and on
every run-time set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from gpcleg_ros.core.actuator import DEFAULT_MOTORS, DriveMode, MotorParams
from gpcleg_ros.core.leg import JOINTS, LegParams
from gpcleg_ros.core.plant import DEFAULT_SUBSTEP_S
from gpcleg_ros.core.sensors import SensorParams
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.plant_stats import MISS_LOG_MAX_ROWS
from gpcleg_ros.parameters import (ParameterError, Spec, boolean, choice, float_list, floating,
                                   integer, string, string_list)

#: realtime: a wall-clock timer; lockstep: steps when every expected command arrived;
#: paced: lockstep's protocol, never faster than the wall clock (leg_plant's docstring).
TIMING_MODES = ("realtime", "lockstep", "paced")
#: paced: a step at most this far behind its wall-clock schedule keeps the schedule (the plant
#: catches up); a later one re-anchors it there (PacedSchedule in plant_stats.py), s.
PACED_CATCH_UP_S = 0.02
#: What a command from another writer than the pinned one does to its joint (writer pinning,
#: nodes/pinned_input.py): refused and reported only, or also the joint to its safe state.
FOREIGN_WRITER_ACTIONS = ("refuse", "safe")
#: writer_pinning: auto = on in realtime, off in lockstep and paced.
WRITER_PINNING = ("auto", "on", "off")
#: Commands beyond this multiple of the drive's range (peak torque or voltage limit) are
#: treated as faults and rejected; up to it they are accepted and the drive saturates them.
COMMAND_RANGE_MARGIN = 1.5
#: Longest watchdog time, s (watchdog_periods / rate_hz): until it trips, the joint's last
#: command is held. A 25 N m command held on the hip (a = 1.45 kg m^2 with the reflected rotor
#: inertia, identified) accelerates it at 17 rad/s^2: about 0.5 rad (30 deg) in 0.25 s, but
#: 8.6 rad in 1 s, far past the joint's range. 0.25 s still rides out the executor and machine
#: stalls measured here (up to 40-150 ms; the shipped configs use 0.1 s and 0.05 s).
MAX_WATCHDOG_S = 0.25
#: Longest recovery time, s (recovery_periods / rate_hz): the joint stays braked this long
#: after its commands are back; more than half a stride (1.09 s) would leave the leg limp
#: for the next step.
MAX_RECOVERY_S = 0.5

_LEG_FIELDS = [f.name for f in dataclasses.fields(LegParams)]
_LEG_UNITS = {"_m": "m", "_kg": "kg", "_kgm2": "kg m^2", "_Nms": "N m s/rad", "_Nm": "N m",
              "_mps2": "m/s^2"}
_LEG_POSITIVE = {"l1_m", "m1_kg", "m2_kg", "I1_kgm2", "I2_kgm2", "g_mps2"}
_MOTOR_FIELDS = {
    "rotor_inertia_kgm2": ("kg m^2", "gt"), "viscous_friction_Nms": ("N m s/rad", "ge"),
    "torque_constant_NmA": ("N m/A", "gt"), "back_emf_Vs": ("V s/rad", "gt"),
    "resistance_ohm": ("ohm", "gt"), "gear_ratio": ("", "gt"),
    "supply_voltage_V": ("V", "gt"), "current_limit_A": ("A", "gt"),
    "max_output_fraction": ("", "frac"),
}
_SENSOR_DEFAULTS = SensorParams()


def _unit(name: str) -> str:
    for suffix, unit in _LEG_UNITS.items():
        if name.endswith(suffix):
            return unit
    return ""


@dataclass(frozen=True)
class LegPlantConfig:
    """Validated plant node parameters (the physical overrides are in leg/motors/sensors)."""

    rate_hz: float
    timing_mode: str
    command_mode: str
    command_joints: tuple[str, ...]
    watchdog_periods: int
    recovery_periods: int
    max_abs_command: tuple[float, float]
    initial_position_rad: tuple[float, ...]
    initial_velocity_rad_s: tuple[float, ...]
    sensor_noise: bool
    seed: int
    substep_s: float
    max_duration_s: float
    lockstep_resend_s: float
    clock_every_n_steps: int
    diagnostics_period_s: float
    executor: str
    miss_log_path: str
    hip_command_writers: tuple[str, ...] = ()
    knee_command_writers: tuple[str, ...] = ()
    foreign_writer_action: str = "refuse"
    stamp_tolerance_s: float = 1.0
    paced_catch_up_s: float = PACED_CATCH_UP_S


def leg_plant_specs() -> list[Spec]:
    """Every parameter of the plant node (name, default, unit, rule)."""
    specs = [
        Spec("rate_hz", 100.0, "control rate: one integration period dt = 1/rate_hz per state",
             floating(gt=0.0, le=100000.0), unit="Hz", read_only=True),
        Spec("timing_mode", "realtime", "realtime (wall-clock timer), lockstep (publishes "
             "/clock, steps when every expected command arrived) or paced (lockstep, and "
             "never faster than the wall clock: same messages, watchable live)",
             choice(TIMING_MODES), read_only=True),
        Spec("command_mode", "torque", "command meaning: torque (current-controlled drive, "
             "N m) or voltage (winding voltage, V)", choice([m.value for m in DriveMode]),
             read_only=True),
        Spec("command_joints", list(JOINTS), "joints whose command the plant expects; the "
             "others stay in the safe state", string_list(options=JOINTS), read_only=True),
        Spec("watchdog_periods", 10, "realtime: periods without a fresh valid command before "
             "the joint goes to the safe state (watchdog_periods / rate_hz <= "
             f"{MAX_WATCHDOG_S:g} s)", integer(ge=1, le=100000), unit="periods"),
        Spec("recovery_periods", 3, "realtime: consecutive fresh valid commands that bring a "
             f"joint out of the safe state (recovery_periods / rate_hz <= {MAX_RECOVERY_S:g} s)",
             integer(ge=1, le=100000), unit="periods"),
        Spec("max_abs_command", [], "per joint [hip, knee], the absolute command above which a "
             f"command is rejected, each <= {COMMAND_RANGE_MARGIN} x the drive's range; empty = "
             f"{COMMAND_RANGE_MARGIN} x the drive's range (peak torque r Kt I_max in torque "
             "mode, voltage limit in voltage mode)",
             float_list(length=(0, 2), element=floating(gt=0.0)), unit="N m or V"),
        Spec("initial_position_rad", [0.0, 0.0], "initial joint angles [hip, knee] (model "
             "angles)", float_list(length=2), unit="rad", read_only=True),
        Spec("initial_velocity_rad_s", [0.0, 0.0], "initial joint velocities [hip, knee]",
             float_list(length=2), unit="rad/s", read_only=True),
        Spec("sensor_noise", True, "sensor model on (encoder noise + quantisation, effort "
             "noise) or off (exact measurements)", boolean(), read_only=True),
        Spec("seed", 0, "seed of the sensor noise generator", integer(ge=0), read_only=True),
        Spec("substep_s", DEFAULT_SUBSTEP_S, "RK4 integration substep (dt must be a multiple)",
             floating(gt=0.0), unit="s", read_only=True),
        Spec("max_duration_s", 0.0, "stop stepping at this simulated time (0 = run forever)",
             floating(ge=0.0), unit="s", read_only=True),
        Spec("lockstep_resend_s", 1.0, "lockstep, paced: re-publish the current /clock and "
             "state after this wall time without progress", floating(gt=0.0), unit="s",
             read_only=True),
        Spec("clock_every_n_steps", 1, "lockstep, paced: publish /clock every n-th step only "
             "(fewer callbacks per step at high rates; the gait reference's horizon_s must then "
             "exceed the longest controller horizon by n/rate_hz)", integer(ge=1, le=1000),
             unit="steps", read_only=True),
        Spec("paced_catch_up_s", PACED_CATCH_UP_S, "paced: a step at most this far behind "
             "its wall-clock schedule keeps the schedule (the plant runs faster than 1x until "
             "it is back on time); a later one (a machine stall) re-anchors the schedule at "
             "that step, so simulated time stays behind by the stall and the run goes on at "
             "1x (0 = re-anchor after any late step; large = always catch up)",
             floating(ge=0.0, le=3600.0), unit="s", read_only=True),
        Spec("miss_log_path", "", "realtime: write the time window of every missed step of "
             "the run statistics to this CSV file when the node is destroyed (empty = off; "
             f"at most {MISS_LOG_MAX_ROWS} rows are kept)", string(), read_only=True),
    ]
    for name in _LEG_FIELDS:
        default = getattr(LegParams(), name)
        rule = floating(gt=0.0) if name in _LEG_POSITIVE else floating(ge=0.0)
        # Run-time: another patient, from the next period on (the state carries over).
        specs.append(Spec(f"leg.{name}", default, f"leg parameter {name} (Table 1a)", rule,
                          unit=_unit(name)))
    specs += [
        Spec("payload_kg", 0.0, "point mass fixed to the shank (a heavy shoe, another socket, "
             "a load), combined into the shank's mass, centre of mass and inertia "
             "(core.leg.LegParams.with_payload); run-time: from the next period on",
             floating(ge=0.0, le=50.0), unit="kg"),
        Spec("payload_distance_m", 0.4, "where the payload sits: from the knee along the shank",
             floating(ge=0.0, le=1.0), unit="m"),
    ]
    for j, joint in enumerate(JOINTS):
        m = DEFAULT_MOTORS[j]
        for name, (unit, kind) in _MOTOR_FIELDS.items():
            rule = {"gt": floating(gt=0.0), "ge": floating(ge=0.0),
                    "frac": floating(gt=0.0, le=1.0)}[kind]
            specs.append(Spec(f"{joint}_motor.{name}", getattr(m, name),
                              f"{joint} actuator {name} (default: {m.name})", rule, unit=unit,
                              read_only=True))
    s = _SENSOR_DEFAULTS
    specs += [
        Spec("sensors.encoder_counts_per_rev", int(s.encoder_counts_per_rev),
             "encoder resolution", integer(ge=1), unit="counts/rev", read_only=True),
        Spec("sensors.angle_noise_std_rad", float(s.angle_noise_std_rad),
             "angle noise before quantisation", floating(ge=0.0), unit="rad", read_only=True),
        Spec("sensors.effort_noise_std_Nm", [float(x) for x in s.effort_std()],
             "effort noise [hip, knee]", float_list(length=2, element=floating(ge=0.0)),
             unit="N m", read_only=True),
        Spec("sensors.velocity_cutoff_Hz", float(s.velocity_cutoff_Hz),
             "low-pass cut-off of the velocity estimate (0 = raw difference)",
             floating(ge=0.0), unit="Hz", read_only=True),
    ]
    specs += [
        Spec(f"{joint}_command_writers", [""], f"node names allowed to drive /{joint}/command; "
             "the first of them whose valid command arrives is pinned, every other writer is "
             "refused and reported (ERROR naming its node) until the pinned one leaves the "
             "graph; [] or [''] = any node (the first valid writer is pinned)",
             string_list(nonempty=False, unique=False), read_only=True)
        for joint in JOINTS
    ] + [
        Spec("writer_pinning", "auto", "pin this input to one writer (nodes/pinned_input.py): "
             "on, off, or auto = on in realtime, off in lockstep and paced (a lockstep or "
             "paced run is isolated, and pinning costs it ~half its speed: a second reader and "
             "a doorbell callback per message)",
             choice(WRITER_PINNING), read_only=True),
        Spec("foreign_writer_action", "refuse", "a command from another writer than the "
             "pinned one: refuse (refused, counted, reported) or safe (also the joint to its "
             "safe state while the foreign writer publishes, recovering as after a watchdog "
             "trip)", choice(FOREIGN_WRITER_ACTIONS)),
        Spec("stamp_tolerance_s", 1.0, "a command stamped further than this from the state "
             "it should answer is refused as a bad stamp (counted apart from late commands)",
             floating(gt=0.0, le=3600.0), unit="s"),
    ]
    return specs + common.common_specs()


def _writers(values: Sequence[str]) -> tuple[str, ...]:
    """Allowed writer names from a parameter ([''] and [] both mean any)."""
    return tuple(v for v in values if v)


def _build_physics(values: dict[str, Any]) -> tuple[LegParams, tuple[MotorParams, ...],
                                                    SensorParams]:
    """LegParams, motors and SensorParams from the override parameters (core validates)."""
    try:
        leg = LegParams(**{n: values[f"leg.{n}"] for n in _LEG_FIELDS})
    except ValueError as exc:
        raise ParameterError("leg.*", {n: values[f"leg.{n}"] for n in _LEG_FIELDS},
                             str(exc)) from None
    try:
        leg = leg.with_payload(values["payload_kg"], values["payload_distance_m"])
    except ValueError as exc:
        raise ParameterError("payload_kg/payload_distance_m", {
            "payload_kg": values["payload_kg"],
            "payload_distance_m": values["payload_distance_m"]}, str(exc)) from None
    motors = []
    for j, joint in enumerate(JOINTS):
        kw = {n: values[f"{joint}_motor.{n}"] for n in _MOTOR_FIELDS}
        try:
            motors.append(dataclasses.replace(DEFAULT_MOTORS[j], **kw))
        except ValueError as exc:
            raise ParameterError(f"{joint}_motor.*", kw, str(exc)) from None
    try:
        sensors = dataclasses.replace(
            _SENSOR_DEFAULTS, enabled=values["sensor_noise"],
            encoder_counts_per_rev=values["sensors.encoder_counts_per_rev"],
            angle_noise_std_rad=values["sensors.angle_noise_std_rad"],
            effort_noise_std_Nm=tuple(values["sensors.effort_noise_std_Nm"]),
            velocity_cutoff_Hz=values["sensors.velocity_cutoff_Hz"])
    except ValueError as exc:
        raise ParameterError("sensors.*", values["sensors.angle_noise_std_rad"],
                             str(exc)) from None
    return leg, tuple(motors), sensors


def command_limits(values: dict[str, Any], motors: Sequence[MotorParams]
                   ) -> tuple[float, float]:
    """The safety bounds, checked at start-up and on every run-time set (both call this):
    watchdog and recovery times (MAX_WATCHDOG_S, MAX_RECOVERY_S) and max_abs_command
    within COMMAND_RANGE_MARGIN x each drive's range; ParameterError naming the rule.
    Returns the command limits [hip, knee]."""
    rate = values["rate_hz"]
    for name, bound in (("watchdog_periods", MAX_WATCHDOG_S),
                        ("recovery_periods", MAX_RECOVERY_S)):
        n = values[name]
        if n / rate > bound * (1.0 + 1e-12):
            raise ParameterError(name, n, f"{name} / rate_hz = {n} / {rate:g} Hz = "
                                 f"{n / rate:g} s must be <= {bound:g} s (at most "
                                 f"{int(bound * rate + 1e-9)} periods at this rate)")
    torque = values["command_mode"] == DriveMode.TORQUE.value
    given = values["max_abs_command"]
    if given:
        for j, (v, m) in enumerate(zip(given, motors)):
            rng = m.peak_torque_Nm if torque else m.voltage_limit_V
            bound = COMMAND_RANGE_MARGIN * rng
            if not v <= bound * (1.0 + 1e-9):
                what = (f"peak torque r Kt I_max = {rng:.4g} N m" if torque
                        else f"voltage limit = {rng:.4g} V")
                raise ParameterError("max_abs_command", given,
                                     f"element {j} ({JOINTS[j]}) = {v:g} must be <= "
                                     f"{COMMAND_RANGE_MARGIN:g} x the {JOINTS[j]} drive's "
                                     f"range = {bound:.4g} {'N m' if torque else 'V'} "
                                     f"({what})")
        return (float(given[0]), float(given[1]))
    if values["command_mode"] == DriveMode.TORQUE.value:
        return tuple(COMMAND_RANGE_MARGIN * m.peak_torque_Nm for m in motors)  # type: ignore
    return tuple(COMMAND_RANGE_MARGIN * m.voltage_limit_V for m in motors)  # type: ignore
