"""Joint actuators: brushless DC motor + gear + servo drive, with the drive's limits.

Table 1b of the paper names the motor symbols (J_m, f_m, K_a, K_b, R_a, r) but gives no
values; they come from a real datasheet here (cited in :data:`DEFAULT_MOTORS`).

Motor model (per joint, joint-side quantities, SI units):

    v = R i + Kb r q'                 (winding; inductance neglected, see below)
    tau_m = r Kt i                    (electromagnetic torque reflected to the joint)

and the link receives ``tau_m - r^2 Jm q'' - r^2 fm q'`` (rotor inertia and rotor friction
seen through the gear; the plant integrates them, core/plant.py).

Inductance neglected: the chosen motor's electrical time constant is L/R = 0.037 mH / 0.21 ohm
= 0.18 ms, against control periods of 1 ms and 10 ms, and in torque mode the drive's current
loop (tens of kHz PWM) settles the current well inside one period. So current follows voltage
(or the current command) algebraically.

Gear efficiency is ignored (ideal, lossless, backlash-free transmission): losses would make
reported effort and identified phi depend on power flow direction, and the paper's model
(Eq. 15) has none. Viscous rotor friction f_m stands in for all speed-dependent losses.

Drive modes (:class:`DriveMode`):

* TORQUE: a current-controlled drive. The command is the joint torque r Kt i_cmd in N m;
  i_cmd = tau/(r Kt), clipped to the drive's current limit and to what the supply voltage can
  push against back-EMF, i in [(-V - Kb r q')/R, (V - Kb r q')/R].
* VOLTAGE: the command is the winding voltage in V, clipped to the supply; i = (v - Kb r q')/R,
  then the drive's current limit (the drive lowers its output voltage to hold it).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields
from enum import Enum
from collections.abc import Callable, Sequence

import numpy as np


class DriveMode(str, Enum):
    """What the joint command means: joint torque in N m, or winding voltage in V."""

    TORQUE = "torque"
    VOLTAGE = "voltage"


class MotorParamsError(ValueError):
    """A motor parameter is not a finite number in its allowed range."""


@dataclass(frozen=True)
class MotorParams:
    """One joint's actuator: motor datasheet values, gear ratio and drive limits (SI units).

    Motor values are at the rotor (motor side); :attr:`gear_ratio` r maps them to the joint
    (joint speed = rotor speed / r, joint torque = r x rotor torque).
    """

    name: str
    datasheet: str
    rotor_inertia_kgm2: float        # Jm, rotor inertia about its axis, kg m^2
    viscous_friction_Nms: float      # fm, viscous friction at the rotor, N m s/rad
    torque_constant_NmA: float       # Kt, N m/A
    back_emf_Vs: float               # Kb, V s/rad (60 / (2 pi speed constant in rpm/V))
    resistance_ohm: float            # R, terminal resistance phase to phase, ohm
    gear_ratio: float                # r, rotor turns per joint turn, > 0
    supply_voltage_V: float          # drive supply (bus) voltage, V
    current_limit_A: float           # drive's current limit (peak), A
    max_output_fraction: float = 1.0  # fraction of the supply the drive can put on the winding
    inductance_H: float = 0.0        # documentation only: neglected (see module docstring)
    nominal_current_A: float = math.inf  # max continuous (thermal) current, for RMS checks, A

    def __post_init__(self) -> None:
        positive = {"rotor_inertia_kgm2", "torque_constant_NmA", "back_emf_Vs", "resistance_ohm",
                    "gear_ratio", "supply_voltage_V", "current_limit_A", "max_output_fraction",
                    "nominal_current_A"}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("name", "datasheet"):
                if not isinstance(v, str):
                    raise MotorParamsError(f"MotorParams.{f.name} = {v!r}: must be a string")
                continue
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or math.isnan(v):
                raise MotorParamsError(f"MotorParams.{f.name} = {v!r}: must be a number")
            if f.name != "nominal_current_A" and not math.isfinite(v):
                raise MotorParamsError(f"MotorParams.{f.name} = {v!r}: must be finite")
            if f.name in positive and v <= 0.0:
                raise MotorParamsError(f"MotorParams.{f.name} = {v!r}: must be > 0")
            if v < 0.0:
                raise MotorParamsError(f"MotorParams.{f.name} = {v!r}: must be >= 0")
        if self.max_output_fraction > 1.0:
            raise MotorParamsError(
                f"MotorParams.max_output_fraction = {self.max_output_fraction!r}: must be <= 1")

    @property
    def voltage_limit_V(self) -> float:
        """Largest |voltage| the drive can apply to the winding, V."""
        return self.supply_voltage_V * self.max_output_fraction

    @property
    def torque_per_amp_Nm_A(self) -> float:
        """Joint torque per motor ampere r Kt, N m/A."""
        return self.gear_ratio * self.torque_constant_NmA

    @property
    def peak_torque_Nm(self) -> float:
        """Joint torque at the current limit, r Kt I_max, N m."""
        return self.torque_per_amp_Nm_A * self.current_limit_A

    @property
    def reflected_inertia_kgm2(self) -> float:
        """Rotor inertia seen at the joint, r^2 Jm, kg m^2."""
        return self.gear_ratio**2 * self.rotor_inertia_kgm2

    @property
    def reflected_damping_Nms(self) -> float:
        """Rotor viscous friction seen at the joint, r^2 fm, N m s/rad."""
        return self.gear_ratio**2 * self.viscous_friction_Nms

    @property
    def braking_damping_Nms(self) -> float:
        """Joint damping with the winding shorted (0 V), r^2 Kt Kb / R, N m s/rad."""
        return self.gear_ratio**2 * self.torque_constant_NmA * self.back_emf_Vs / self.resistance_ohm

    @property
    def no_load_speed_rad_s(self) -> float:
        """Joint speed at which back-EMF equals the voltage limit, V/(Kb r), rad/s."""
        return self.voltage_limit_V / (self.back_emf_Vs * self.gear_ratio)


# ---------------------------------------------------------------------------------------------
# Default actuator: maxon EC-4pole 30, 200 W, 36 V winding, the motor family of the Vanderbilt
# self-contained powered knee and ankle prosthesis (Sup et al. 2009, "Self-contained powered
# knee and ankle prosthesis: initial evaluation on a transfemoral amputee", IEEE ICORR,
# doi:10.1109/ICORR.2009.5209625), driven by a maxon ESCON 70/10 servo controller.
#
# Motor datasheet: maxon "EC-4pole 30 Ø30 mm, brushless, 200 Watt, High Power", part number
# 305014 (36 V winding), maxon catalogue March 2021 (line numbers of the data table):
#   [1] nominal voltage 36 V           [2] no-load speed 16700 rpm   [3] no-load current 482 mA
#   [6] nominal current 5.06 A         [10] terminal resistance 0.21 ohm (phase to phase)
#   [11] terminal inductance 0.037 mH  [12] torque constant 20.6 mNm/A
#   [13] speed constant 465 rpm/V      [16] rotor inertia 33.3 g cm^2
# The datasheet gives no viscous friction: f_m = Kt I0 / w0 = 0.0206 * 0.482 / (16700 * 2 pi/60)
# = 5.68e-6 N m s/rad spreads the no-load loss torque linearly over speed (an assumption).
# Drive: maxon ESCON 70/10 (part 422969, hardware reference rel9079): 10 A continuous, 30 A
# peak, output voltage up to 95 % of the supply. Supply: a 36 V battery bus (the winding's
# nominal voltage) -> 34.2 V on the winding.
#
# Gear-ratio sizing against the default gait (shared/docs/model-notes.md: Fukuchi 2018 mean
# gait on the Table 1a leg; peak |tau| 37.5 / 9.0 N m, RMS 12.6 / 2.8 N m, peak speed 3.3 / 6.6
# rad/s, peak acceleration 35 / 115 rad/s^2, hip / knee). The motor must also accelerate its
# own rotor (r^2 Jm q'') and overcome f_m, so the required r Kt i is the link torque plus those:
#   hip,  r = 150: r Kt = 3.09 N m/A; r^2 Jm = 0.075 kg m^2; required peak 40.3 N m.
#         Current limit 24 A (< 30 A drive peak) -> 74.2 N m = 1.84 x the required peak.
#         RMS current along the gait 4.4 A < 5.06 A motor continuous rating and < 10 A drive.
#         Speed: back-EMF at 3.3 rad/s is 10.2 V; R I_max + Kb r q' = 15.3 V < 34.2 V (2.2 x);
#         rotor 4780 rpm (max 25000 rpm). No-load joint speed 11.1 rad/s = 3.4 x peak.
#   knee, r = 50:  r Kt = 1.03 N m/A; r^2 Jm = 0.0083 kg m^2; required peak 9.75 N m.
#         Current limit 16 A -> 16.5 N m = 1.69 x. RMS current 3.0 A < 5.06 A.
#         Speed: back-EMF at 6.6 rad/s 6.8 V; R I_max + Kb r q' = 10.2 V < 34.2 V (3.4 x);
#         rotor 3140 rpm. No-load joint speed 33 rad/s = 5 x peak.
# (test/core/test_actuator.py re-derives these margins from the gait.)
# ---------------------------------------------------------------------------------------------
_EC4POLE30_DATASHEET = (
    "maxon EC-4pole 30 Ø30 mm brushless 200 W High Power, part 305014 (36 V winding), maxon "
    "catalogue 2021: Kt 20.6 mNm/A, speed constant 465 rpm/V, R 0.21 ohm, L 0.037 mH, "
    "Jm 33.3 gcm^2, I_nom 5.06 A; drive maxon ESCON 70/10 (422969): 30 A peak, 95 % of supply"
)
_KT = 20.6e-3                           # N m/A, datasheet line 12
_KB = 60.0 / (2.0 * math.pi * 465.0)    # V s/rad from the speed constant 465 rpm/V, line 13
_R = 0.21                               # ohm, line 10
_JM = 33.3e-7                           # kg m^2 (33.3 g cm^2), line 16
_FM = _KT * 0.482 / (16700.0 * 2.0 * math.pi / 60.0)  # N m s/rad, from lines 2-3 (assumption)
_L = 0.037e-3                           # H, line 11 (neglected)
_I_NOM = 5.06                           # A, line 6
_V_SUPPLY = 36.0                        # V, battery bus = nominal winding voltage, line 1
_DUTY = 0.95                            # ESCON 70/10 max output voltage / supply

DEFAULT_MOTORS: tuple[MotorParams, MotorParams] = (
    MotorParams(name="hip: maxon EC-4pole 30 (305014), r = 150", datasheet=_EC4POLE30_DATASHEET,
                rotor_inertia_kgm2=_JM, viscous_friction_Nms=_FM, torque_constant_NmA=_KT,
                back_emf_Vs=_KB, resistance_ohm=_R, gear_ratio=150.0,
                supply_voltage_V=_V_SUPPLY, current_limit_A=24.0, max_output_fraction=_DUTY,
                inductance_H=_L, nominal_current_A=_I_NOM),
    MotorParams(name="knee: maxon EC-4pole 30 (305014), r = 50", datasheet=_EC4POLE30_DATASHEET,
                rotor_inertia_kgm2=_JM, viscous_friction_Nms=_FM, torque_constant_NmA=_KT,
                back_emf_Vs=_KB, resistance_ohm=_R, gear_ratio=50.0,
                supply_voltage_V=_V_SUPPLY, current_limit_A=16.0, max_output_fraction=_DUTY,
                inductance_H=_L, nominal_current_A=_I_NOM),
)


def _current_scalar(p: MotorParams, mode: DriveMode, command: float,
                    joint_velocity: float) -> tuple[float, float, bool]:
    """One joint: (current A, winding voltage V, saturated) for a finite command."""
    r = p.gear_ratio
    res = p.resistance_ohm
    i_max = p.current_limit_A
    v_max = p.voltage_limit_V
    emf = p.back_emf_Vs * r * joint_velocity
    if mode is DriveMode.TORQUE:
        i_cmd = command / (r * p.torque_constant_NmA)
        lo = max(-i_max, (-v_max - emf) / res)
        hi = min(i_max, (v_max - emf) / res)
        if lo <= hi:
            i = min(max(i_cmd, lo), hi)
            saturated = i != i_cmd
        else:
            # Overspeed: back-EMF exceeds what the supply can oppose; the current closest to
            # the limit band that the voltage range allows flows (it cannot be limited).
            i = (v_max - emf) / res if (v_max - emf) / res < -i_max else (-v_max - emf) / res
            saturated = True
        return i, res * i + emf, saturated
    if mode is DriveMode.VOLTAGE:
        v = min(max(command, -v_max), v_max)
        saturated = v != command
        i = (v - emf) / res
        if i > i_max or i < -i_max:
            # The drive's current limit overrides the voltage command: it lowers its output
            # to hold +-I_max, but never beyond +-V. Over-speed (back-EMF above V + R I_max)
            # it sits at the supply limit that opposes the back-EMF and the larger current
            # (+-V - emf)/R flows: it cannot be limited (as in TORQUE mode; core.plant).
            i = math.copysign(i_max, i)
            v = res * i + emf
            if v > v_max or v < -v_max:
                v = math.copysign(v_max, v)
                i = (v - emf) / res
            saturated = True
        return i, v, saturated
    raise ValueError(f"mode = {mode!r}: must be DriveMode.TORQUE or DriveMode.VOLTAGE")


def motor_current(p: MotorParams | Sequence[MotorParams], mode: DriveMode,
                  command: float | np.ndarray, joint_velocity: float | np.ndarray
                  ) -> tuple[float | np.ndarray, float | np.ndarray, bool | np.ndarray]:
    """Winding current, voltage and saturation for a command, with the drive's limits.

    ``p`` one MotorParams with float command (N m in TORQUE mode, V in VOLTAGE mode) and joint
    velocity (rad/s) -> (current A, voltage V, saturated bool); or a sequence of MotorParams
    (one per joint) with (n_joints,) arrays -> three (n_joints,) arrays. Raises ValueError
    for a non-finite command or velocity.
    """
    if isinstance(p, MotorParams):
        c, w = float(command), float(joint_velocity)
        if not (math.isfinite(c) and math.isfinite(w)):
            raise ValueError(f"motor_current({p.name}): command = {c!r}, joint_velocity = {w!r}: "
                             "must be finite")
        try:
            mode = DriveMode(mode)
        except ValueError:
            raise ValueError(f"mode = {mode!r}: must be DriveMode.TORQUE or DriveMode.VOLTAGE") from None
        return _current_scalar(p, mode, c, w)
    cmd = np.asarray(command, dtype=float).reshape(-1)
    vel = np.asarray(joint_velocity, dtype=float).reshape(-1)
    if not (len(p) == cmd.size == vel.size):
        raise ValueError(f"motor_current: {len(p)} motors, {cmd.size} commands, {vel.size} "
                         "velocities: must match")
    out = [motor_current(pj, mode, cj, wj) for pj, cj, wj in zip(p, cmd, vel)]
    return (np.array([o[0] for o in out]), np.array([o[1] for o in out]),
            np.array([o[2] for o in out], dtype=bool))


def torque_to_voltage(p: MotorParams | Sequence[MotorParams], torque_Nm: float | np.ndarray,
                      joint_velocity: float | np.ndarray) -> float | np.ndarray:
    """Winding voltage that makes the motor produce joint torque r Kt i = torque_Nm, V.

    v = R torque/(r Kt) + Kb r q'. Not clipped (``motor_current`` applies the supply and
    current limits), so ``motor_current(p, VOLTAGE, torque_to_voltage(p, tau, w), w)`` gives
    r Kt i = tau whenever tau is within the limits. Vectorised like :func:`motor_current`.
    """
    if isinstance(p, MotorParams):
        return (p.resistance_ohm * float(torque_Nm) / p.torque_per_amp_Nm_A
                + p.back_emf_Vs * p.gear_ratio * float(joint_velocity))
    return _per_joint(torque_to_voltage, p, torque_Nm, joint_velocity, "torques")


def _per_joint(fn: Callable[[MotorParams, float, float], float], p: Sequence[MotorParams],
               x: float | np.ndarray,
               joint_velocity: float | np.ndarray, what: str) -> np.ndarray:
    """``fn(p_j, x_j, velocity_j)`` for each joint j: (n_joints,) array; ValueError naming
    ``fn`` when the lengths disagree."""
    xs = np.asarray(x, dtype=float).reshape(-1)
    vel = np.asarray(joint_velocity, dtype=float).reshape(-1)
    if not (len(p) == xs.size == vel.size):
        raise ValueError(f"{fn.__name__}: {len(p)} motors, {xs.size} {what}, {vel.size} "
                         "velocities: must match")
    return np.array([fn(pj, xj, wj) for pj, xj, wj in zip(p, xs, vel)])


def voltage_to_torque(p: MotorParams | Sequence[MotorParams], voltage_V: float | np.ndarray,
                      joint_velocity: float | np.ndarray) -> float | np.ndarray:
    """Joint torque r Kt i that a winding voltage drives at joint speed q', N m.

    tau = r Kt (v - Kb r q') / R, the inverse of :func:`torque_to_voltage`; no limits (see
    :func:`voltage_mode_torque_range` for what the drive can deliver). Vectorised like
    :func:`motor_current`.
    """
    if isinstance(p, MotorParams):
        return (p.torque_per_amp_Nm_A
                * (float(voltage_V) - p.back_emf_Vs * p.gear_ratio * float(joint_velocity))
                / p.resistance_ohm)
    return _per_joint(voltage_to_torque, p, voltage_V, joint_velocity, "voltages")


def voltage_mode_torque_range(p: MotorParams, joint_velocity: float) -> tuple[float, float]:
    """Joint torques (lo, hi) in N m a VOLTAGE-mode drive can deliver at joint speed q' (rad/s).

    The winding voltage is clipped to +-V (``voltage_limit_V``), so the current spans
    [(-V - Kb r q')/R, (V - Kb r q')/R], and the drive's current limit cuts that to
    [-I_max, I_max]; times r Kt. When back-EMF alone exceeds V + R I_max (over-speed) the two
    intervals do not overlap: the drive sits at the supply limit opposing the back-EMF and
    the current (+-V - emf)/R flows, beyond I_max, whatever the voltage command, so lo = hi
    (the same rule as :func:`motor_current` and core.plant). Raises ValueError for a
    non-finite velocity.
    """
    w = float(joint_velocity)
    if not math.isfinite(w):
        raise ValueError(f"voltage_mode_torque_range({p.name}): joint_velocity = {w!r}: "
                         "must be finite")
    emf = p.back_emf_Vs * p.gear_ratio * w
    v_max, res, i_max = p.voltage_limit_V, p.resistance_ohm, p.current_limit_A
    i_lo = max(-i_max, (-v_max - emf) / res)
    i_hi = min(i_max, (v_max - emf) / res)
    if i_lo > i_hi:
        # Over-speed: (V - emf)/R < -I_max (moving forward) or (-V - emf)/R > I_max (backward).
        i_lo = i_hi = (v_max - emf) / res if emf > 0.0 else (-v_max - emf) / res
    rkt = p.torque_per_amp_Nm_A
    return rkt * i_lo, rkt * i_hi


def voltage_mode_torque_limits(p: MotorParams, joint_velocity: float,
                               u_min: float = -math.inf, u_max: float = math.inf
                               ) -> tuple[float, float]:
    """Torque range (lo, hi) in N m a controller limited to [u_min, u_max] actually applies
    through a VOLTAGE-mode drive at joint speed q' (rad/s): the controller's clamp followed by
    the drive's (the voltage clip and the current limit, :func:`voltage_mode_torque_range`).

    A controller that saturates its command to (lo, hi) and converts it with
    :func:`torque_to_voltage` commands a voltage within the supply, and its anti-windup then
    sees the torque the motor produces (to the accuracy of p and q'). Both clamps are monotone,
    so the composition is the intersection of the two ranges; when they do not overlap, it is
    the single torque of the drive's range nearest the controller's (lo = hi).
    """
    d_lo, d_hi = voltage_mode_torque_range(p, joint_velocity)
    lo, hi = max(u_min, d_lo), min(u_max, d_hi)
    if lo > hi:
        lo = hi = d_hi if d_hi < u_min else d_lo
    return lo, hi
