"""LegPlant: the emulated prosthesis -- leg + two geared motors + drives + sensors.

Joint equation (per docs/ARCHITECTURE.md; A = M(q) + diag(r^2 Jm)):

    (M(q) + diag(r^2 Jm)) q'' + C(q, q') q' + g(q) + B q' + (r^2 fm) q' + f_c = r Kt i

with B = diag(b1, b2) the joint viscous friction, f_c the Coulomb friction (stick-slip, below),
and i the winding current from core/actuator.py (drive mode, limits, back-EMF). The effort the
plant reports is the torque that reaches the link,

    effort = r Kt i - r^2 Jm q'' - r^2 fm q'  (= M q'' + C q' + g + B q' + f_c)

so stage-1 identification on (q, effort) recovers Table 1a's phi, not phi plus the rotor.

Integration: fixed-step classical Runge-Kutta 4 at ``substep_s`` (default 0.5 ms), with the
command held (zero-order hold) over each control period ``dt_s``, which must be an integer
multiple of the substep. Deterministic: no adaptive steps, no wall clock.
Why RK4 at 0.5 ms: the fastest mode is the electrical damping of a shorted or voltage-driven
winding, r^2 Kt Kb / (R A) ~ 43 1/s (knee), and the leg's pendulum modes are ~4 rad/s; at
h lambda ~ 0.02 RK4's local error is ~(h lambda)^5 / 120 ~ 3e-11 and the measured global error
against solve_ivp is ~1e-8 rad over 1 s (test_plant.py), far below the encoder step (3.8e-4 rad).

Coulomb friction is non-smooth, so the friction/contact "mode" of each joint is decided once
at the start of each substep and held for its four RK4 stages (each stage is then smooth):

* Stick-slip (Karnopp): a joint with |q'| < ``stick_velocity_rad_s`` is treated as at rest.
  The torque lambda that would hold it still (q'' = 0, given the other joint) is computed; if
  |lambda| <= fc it sticks: velocity set to exactly 0 and held. Otherwise it slips, with the
  friction fc opposing the direction it is pushed. A moving joint gets -fc sgn(q').
  If a moving joint's velocity changes sign within a substep it is set to 0 there, so the next
  substep decides stick or slip: nothing chatters at zero velocity.
* Hard stops at ``joint_limits_rad`` (core/leg.py JOINT_LIMITS_RAD): inelastic. Position is
  clamped to the stop and the velocity into it zeroed; a joint resting on a stop is held like
  a stuck joint for as long as the net torque pushes it into the stop (the stop's reaction is
  one-sided). The position never leaves the range.

Safe state: ``safe[j]`` makes joint j's drive apply 0 V (windings shorted): i = -Kb r q' / R,
a passive braking torque -r^2 Kt Kb / R q' (not current-limited: it is the motor's own
short-circuit current, no drive control involved).

The arithmetic of a period is in core/plant_kernels.py, on Python floats (numpy's per-call
overhead dominates for arrays this small), compiled by numba when it is installed
(core/jit.py; the same numbers either way). :meth:`LegPlant.advance` with :attr:`values` and
:attr:`measured_values` is the hot path: the :class:`PlantState` and :class:`Measurement`
records (twelve small arrays) are built only when :attr:`state` or :meth:`measure` is read.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gpcleg_ros.core import plant_kernels as kern
from gpcleg_ros.core.jit import record_maker
from gpcleg_ros.core.actuator import DEFAULT_MOTORS, DriveMode, MotorParams
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, JOINTS, LegParams
from gpcleg_ros.core.sensors import Measurement, SensorParams, Sensors, measurement_of

#: Default integration substep, s (see module docstring). 1 ms and 10 ms periods are 2 and 20
#: substeps.
DEFAULT_SUBSTEP_S = 0.0005

#: Default stick band, rad/s: below this speed a joint is considered at rest and the stick test
#: applies. Small against gait speeds (peak 3.3 / 6.6 rad/s); the zero-crossing rule above,
#: not this band, is what catches joints coming to rest, so it need not scale with the substep.
DEFAULT_STICK_VELOCITY_RAD_S = 1.0e-3

__all__ = ["DEFAULT_STICK_VELOCITY_RAD_S", "DEFAULT_SUBSTEP_S", "LegPlant", "Measurement",
           "PlantError", "PlantState"]


class PlantError(ValueError):
    """Invalid plant configuration or input (names the input, its value and the rule)."""


@dataclass(frozen=True)
class PlantState:
    """True plant state at ``time_s`` (all (2,) arrays, joint order hip, knee).

    ``ddq_rad_s2``, ``effort_Nm``, ``voltage_V``, ``current_A`` and ``saturated`` are evaluated
    at ``time_s`` with the command of the period that ended there (zero at reset).
    ``at_limit`` is True if the joint touched a hard stop during that period or rests on one.
    """

    time_s: float
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    ddq_rad_s2: np.ndarray
    effort_Nm: np.ndarray
    voltage_V: np.ndarray
    current_A: np.ndarray
    saturated: np.ndarray
    at_limit: np.ndarray


_new_state = record_maker(PlantState)

#: float64 and bool dtypes and the (2,) shape of the fast paths of :meth:`LegPlant.step`.
_F64 = np.dtype(np.float64)
_BOOL = np.dtype(np.bool_)
_PAIR = (2,)


def _real_number(name: str, x: object) -> float:
    """``float(x)`` for a real number (int, float, numpy integer or floating or a 0-d array of
    one, not bool); else PlantError naming ``name``. Strings, bytes, None, booleans and arrays
    of other shapes are refused."""
    if isinstance(x, np.ndarray) and x.shape == () and x.dtype.kind in "fiu":
        return float(x)
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real):
        raise PlantError(f"{name} = {x!r}: must be a real number, not {type(x).__name__}")
    return float(x)


def _real_pair(name: str, x: object) -> tuple[float, float]:
    """Two real numbers (hip, knee) from a (2,) numeric ndarray or a length-2 sequence of real
    numbers, as floats (not checked for finiteness); else PlantError naming ``name``.

    Refused: None, scalars, str / bytes (a sequence of characters is not a pair of numbers:
    "12" is not [1, 2]), mappings and sets, other shapes, non-numeric or boolean elements.
    """
    if isinstance(x, np.ndarray):
        if x.shape != _PAIR:
            raise PlantError(f"{name} = {x!r}: must be 2 numbers (hip, knee), got an array of "
                             f"shape {x.shape}")
        if x.dtype.kind in "fiu":
            v0, v1 = x.tolist()
            return float(v0), float(v1)
        if x.dtype.kind != "O":
            raise PlantError(f"{name} = {x!r}: must be 2 real numbers (hip, knee), got dtype "
                             f"{x.dtype}")
    elif (isinstance(x, (str, bytes, bytearray, memoryview))
          or not isinstance(x, Sequence)):
        raise PlantError(f"{name} = {x!r}: must be 2 numbers (hip, knee), not "
                         f"{type(x).__name__}")
    elif len(x) != 2:
        raise PlantError(f"{name} = {x!r}: must be 2 numbers (hip, knee), got {len(x)}")
    return _real_number(f"{name}[{JOINTS[0]}]", x[0]), _real_number(f"{name}[{JOINTS[1]}]", x[1])


def _finite_pair(name: str, x: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """:func:`_real_pair`, each value also finite."""
    a = _real_pair(name, x)
    for j in range(2):
        if not math.isfinite(a[j]):
            raise PlantError(f"{name}[{JOINTS[j]}] = {a[j]!r}: must be finite")
    return a


def _safe_flag(name: str, x: object) -> bool:
    """A safe flag: bool, numpy bool or the integer 0 / 1; else PlantError naming ``name``."""
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, numbers.Integral) and x in (0, 1):
        return bool(x)
    raise PlantError(f"{name} = {x!r}: must be a boolean (or 0 / 1), not {type(x).__name__}")


def _safe_pair(safe: object) -> tuple[bool, bool]:
    """The ``safe`` argument of :meth:`LegPlant.step` as two bools (hip, knee)."""
    if isinstance(safe, np.ndarray):
        ok = safe.shape == _PAIR and safe.dtype.kind in "biuO"
    else:
        ok = (isinstance(safe, Sequence) and len(safe) == 2
              and not isinstance(safe, (str, bytes, bytearray, memoryview)))
    if not ok:
        raise PlantError(f"safe = {safe!r}: must be 2 booleans (hip, knee) or None")
    return _safe_flag(f"safe[{JOINTS[0]}]", safe[0]), _safe_flag(f"safe[{JOINTS[1]}]", safe[1])


class LegPlant:
    """The emulated leg, stepped one control period at a time (see module docstring)."""

    def __init__(self, leg: LegParams = LegParams(),
                 motors: Sequence[MotorParams] = DEFAULT_MOTORS,
                 sensors: SensorParams = SensorParams(), dt_s: float = 0.01,
                 substep_s: float = DEFAULT_SUBSTEP_S, mode: DriveMode = DriveMode.TORQUE,
                 q0_rad: Sequence[float] = (0.0, 0.0), dq0_rad_s: Sequence[float] = (0.0, 0.0),
                 seed: int = 0, joint_limits_rad: np.ndarray = JOINT_LIMITS_RAD,
                 stick_velocity_rad_s: float = DEFAULT_STICK_VELOCITY_RAD_S):
        for name, v in (("dt_s", dt_s), ("substep_s", substep_s),
                        ("stick_velocity_rad_s", stick_velocity_rad_s)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v > 0):
                raise PlantError(f"{name} = {v!r}: must be a finite number > 0")
        n_sub = round(dt_s / substep_s)
        if n_sub < 1 or abs(n_sub * substep_s - dt_s) > 1e-9 * dt_s:
            raise PlantError(f"dt_s = {dt_s!r} with substep_s = {substep_s!r}: dt_s must be an "
                             "integer multiple (>= 1) of substep_s")
        if len(motors) != 2 or not all(isinstance(m, MotorParams) for m in motors):
            raise PlantError(f"motors = {motors!r}: must be 2 MotorParams (hip, knee)")
        try:
            self.mode = DriveMode(mode)
        except ValueError:
            raise PlantError(f"mode = {mode!r}: must be 'torque' or 'voltage'") from None
        lim = np.asarray(joint_limits_rad)
        if lim.dtype.kind not in "fiu":
            raise PlantError(f"joint_limits_rad = {joint_limits_rad!r}: must be numbers, rad "
                             f"(got dtype {lim.dtype})")
        lim = lim.astype(float)
        if lim.shape != (2, 2) or np.any(np.isnan(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
            raise PlantError(f"joint_limits_rad = {joint_limits_rad!r}: must be (2, 2) "
                             "[[hip_min, hip_max], [knee_min, knee_max]] with min < max")
        self.leg = leg
        self.motors = tuple(motors)
        self.sensor_params = sensors
        self.dt_s = float(dt_s)
        self.substep_s = float(dt_s) / n_sub
        self._n_sub = n_sub
        self.joint_limits_rad = lim.copy()
        self.stick_velocity_rad_s = float(stick_velocity_rad_s)
        self.seed = seed

        phi = leg.phi()
        self.phi = phi
        self._lo = (float(lim[0, 0]), float(lim[1, 0]))
        self._hi = (float(lim[0, 1]), float(lim[1, 1]))
        self._set_constants(phi)
        self._torque_mode = self.mode is DriveMode.TORQUE

        self._sensors = Sensors(sensors, dt_s=self.dt_s, seed=seed)
        self.reset(q0_rad, dq0_rad_s, 0.0)

    def _set_constants(self, phi: np.ndarray) -> None:
        """The kernels' constants from the leg's phi and the motors."""
        m0, m1 = self.motors
        # r^2 Jm, r^2 fm (rotor inertia and friction seen through the gear), r Kt, Kb r
        self._par = kern.constants(
            tuple(float(x) for x in phi),
            (m0.reflected_inertia_kgm2, m1.reflected_inertia_kgm2),
            (m0.reflected_damping_Nms, m1.reflected_damping_Nms),
            (m0.torque_per_amp_Nm_A, m1.torque_per_amp_Nm_A),
            (m0.back_emf_Vs * m0.gear_ratio, m1.back_emf_Vs * m1.gear_ratio),
            (m0.resistance_ohm, m1.resistance_ohm), (m0.current_limit_A, m1.current_limit_A),
            (m0.voltage_limit_V, m1.voltage_limit_V), self._lo, self._hi,
            self.stick_velocity_rad_s)

    def set_leg(self, leg: LegParams) -> None:
        """Another leg from the next period on (a payload put on, another patient): the state
        (angles, velocities, time, sensors) carries over, the dynamics change. The current
        sample keeps the old leg's values; the next :meth:`step` integrates the new one."""
        if not isinstance(leg, LegParams):
            raise PlantError(f"leg = {leg!r}: must be a LegParams")
        phi = leg.phi()
        self._set_constants(phi)
        self.leg = leg
        self.phi = phi

    # ------------------------------------------------------------------ public API
    @property
    def time_s(self) -> float:
        """Simulated time, s."""
        return self._t0 + self._k * self.dt_s

    @property
    def state(self) -> PlantState:
        """True state at :attr:`time_s` (no sensor effects)."""
        if self._state is None:
            (q1, q2, w1, w2, dd1, dd2, e0, e1, v0, v1, i0, i1, sat0, sat1, at0,
             at1) = self._values
            self._state = _new_state(
                self.time_s, np.array((q1, q2)), np.array((w1, w2)), np.array((dd1, dd2)),
                np.array((e0, e1)), np.array((v0, v1)), np.array((i0, i1)),
                np.array((sat0, sat1)), np.array((at0, at1)))
        return self._state

    @property
    def values(self) -> tuple[float, ...]:
        """:attr:`state` as 16 values, without building the record (the hot paths):
        q1, q2 rad, dq1, dq2 rad/s, ddq1, ddq2 rad/s^2, effort1, effort2 N m, voltage1,
        voltage2 V, current1, current2 A (floats), saturated1, saturated2, at_limit1,
        at_limit2 (bools)."""
        return self._values

    def measure(self) -> Measurement:
        """Sensor reading at :attr:`time_s` (taken once per period, so repeated calls agree)."""
        if self._measurement is None:
            self._measurement = measurement_of(self._measured)
        return self._measurement

    @property
    def measured_values(self) -> tuple[float, float, float, float, float, float]:
        """:meth:`measure` as six floats (q1, q2 rad, dq1, dq2 rad/s, effort1, effort2 N m)."""
        return self._measured

    def reset(self, q0_rad: Sequence[float] = (0.0, 0.0), dq0_rad_s: Sequence[float] = (0.0, 0.0),
              time_s: float = 0.0, seed: int | None = None) -> PlantState:
        """Restart at q0 (rad, within the joint limits), dq0 (rad/s), ``time_s``.

        The command is reset to 0 (not safe). Sensors restart (no velocity history) with
        ``seed`` (None: the constructor's seed), so a reset run repeats exactly.
        """
        q1, q2 = _finite_pair("q0_rad", q0_rad)
        w1, w2 = _finite_pair("dq0_rad_s", dq0_rad_s)
        if (isinstance(time_s, bool) or not isinstance(time_s, numbers.Real)
                or not math.isfinite(time_s)):
            raise PlantError(f"time_s = {time_s!r}: must be a finite number, s")
        for j, qj in enumerate((q1, q2)):
            if not (self._lo[j] <= qj <= self._hi[j]):
                raise PlantError(f"q0_rad[{JOINTS[j]}] = {qj!r}: must lie within the joint limits "
                                 f"[{self._lo[j]!r}, {self._hi[j]!r}] rad")
        self._t0 = float(time_s)
        self._k = 0
        self._q = [q1, q2]
        self._w = [w1, w2]
        self._cmd = (0.0, 0.0)
        self._safe = (False, False)
        self._sensors.reset(seed=seed)
        self._finish_period(0)
        return self.state

    def step(self, command: np.ndarray | Sequence[float],
             safe: np.ndarray | Sequence[bool] | None = None) -> PlantState:
        """Advance one control period dt_s with ``command`` held (ZOH); return the new state.

        command (2,): joint torque N m (TORQUE mode) or winding voltage V (VOLTAGE mode): a
        numeric (2,) ndarray or a length-2 sequence of real numbers.
        safe (2,) bool or None: True puts that joint's drive at 0 V (shorted windings).
        Raises PlantError (a ValueError) naming the argument, and changes nothing, for a
        non-finite command, a malformed one (None, str or bytes, another length or shape,
        non-numeric or boolean values) or a malformed ``safe`` (not 2 booleans or 0 / 1).
        """
        self.advance(command, safe)
        return self.state

    def advance(self, command: np.ndarray | Sequence[float],
                safe: np.ndarray | Sequence[bool] | None = None) -> None:
        """:meth:`step` without building the state record: for the hot paths that read
        :attr:`values` and :attr:`measured_values` (the records are built on first access
        to :attr:`state` or :meth:`measure`). Same checks and errors as :meth:`step`."""
        # Fast path for the normal inputs (a float64 (2,) array, a list or tuple of 2 floats);
        # anything else goes through _real_pair, which accepts other real numbers and refuses
        # the rest (str, bytes, None, other shapes, booleans) by name.
        tc = type(command)
        if tc is np.ndarray and command.dtype is _F64 and command.shape == _PAIR:
            c0, c1 = command.tolist()
        elif (tc is list or tc is tuple) and len(command) == 2:
            c0, c1 = command
            if type(c0) is not float or type(c1) is not float:
                c0, c1 = _real_pair("command", command)
        else:
            c0, c1 = _real_pair("command", command)
        if not math.isfinite(c0):
            raise PlantError(f"command[hip] = {c0!r}: must be finite")
        if not math.isfinite(c1):
            raise PlantError(f"command[knee] = {c1!r}: must be finite")
        if safe is None:
            self._safe = (False, False)
        elif (type(safe) is list or type(safe) is tuple) and len(safe) == 2:
            s0, s1 = safe
            self._safe = ((s0, s1) if type(s0) is bool and type(s1) is bool
                          else _safe_pair(safe))
        elif type(safe) is np.ndarray and safe.dtype is _BOOL and safe.shape == _PAIR:
            s0, s1 = safe.tolist()
            self._safe = (s0, s1)
        else:
            self._safe = _safe_pair(safe)
        self._cmd = (c0, c1)

        self._k += 1
        self._finish_period(self._n_sub)

    # ------------------------------------------------------------------ internals
    def _kinds(self) -> tuple[int, int]:
        """Drive kind of each joint for the kernels: safe, torque or voltage."""
        on = kern.TORQUE if self._torque_mode else kern.VOLTAGE
        return (kern.SAFE if self._safe[0] else on), (kern.SAFE if self._safe[1] else on)

    def _motor(self, j: int, wj: float) -> tuple[float, float, bool]:
        """(current A, voltage V, saturated) of joint j at joint velocity wj, current command."""
        par = self._par
        return kern.motor(self._kinds()[j], par[kern.KBR0 + j] * wj, par[kern.RES0 + j],
                          self._cmd[j], par[kern.RKT0 + j], par[kern.VMAX0 + j],
                          par[kern.IMAX0 + j])

    def _finish_period(self, n_sub: int) -> None:
        """Integrate ``n_sub`` substeps (0: none) and take the sample at the end: the state
        and the sensor reading (as floats; their records are built when first asked for)."""
        k0, k1 = self._kinds()
        v = kern.period(self._par, self._q[0], self._q[1], self._w[0], self._w[1],
                        self._cmd[0], self._cmd[1], k0, k1, n_sub, self.substep_s)
        self._values = v
        self._q = [v[0], v[1]]
        self._w = [v[2], v[3]]
        self._state = None
        self._measurement = None
        self._measured = self._sensors.sample_floats(v[0], v[1], v[6], v[7], v[2], v[3])
