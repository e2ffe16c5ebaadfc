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

Per-step cost is kept low by doing the 2x2 algebra on Python floats (numpy's per-call
overhead dominates for arrays this small); numpy is used only to build the returned arrays.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gpcleg_ros.core.actuator import DEFAULT_MOTORS, DriveMode, MotorParams
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, JOINTS, LegParams
from gpcleg_ros.core.sensors import Measurement, SensorParams, Sensors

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
        self._p = tuple(float(x) for x in phi)
        m0, m1 = self.motors
        self._jr = (m0.reflected_inertia_kgm2, m1.reflected_inertia_kgm2)
        self._rdamp = (m0.reflected_damping_Nms, m1.reflected_damping_Nms)  # rotor friction r^2 fm
        # joint viscous friction + rotor viscous friction seen through the gear
        self._damp = (self._p[5] + m0.reflected_damping_Nms, self._p[6] + m1.reflected_damping_Nms)
        self._fc = (self._p[7], self._p[8])
        self._rkt = (m0.torque_per_amp_Nm_A, m1.torque_per_amp_Nm_A)
        self._kbr = (m0.back_emf_Vs * m0.gear_ratio, m1.back_emf_Vs * m1.gear_ratio)
        self._res = (m0.resistance_ohm, m1.resistance_ohm)
        self._imax = (m0.current_limit_A, m1.current_limit_A)
        self._vmax = (m0.voltage_limit_V, m1.voltage_limit_V)
        self._lo = (float(lim[0, 0]), float(lim[1, 0]))
        self._hi = (float(lim[0, 1]), float(lim[1, 1]))
        self._torque_mode = self.mode is DriveMode.TORQUE

        self._sensors = Sensors(sensors, dt_s=self.dt_s, seed=seed)
        self.reset(q0_rad, dq0_rad_s, 0.0)

    # ------------------------------------------------------------------ public API
    @property
    def time_s(self) -> float:
        """Simulated time, s."""
        return self._t0 + self._k * self.dt_s

    @property
    def state(self) -> PlantState:
        """True state at :attr:`time_s` (no sensor effects)."""
        return self._state

    def measure(self) -> Measurement:
        """Sensor reading at :attr:`time_s` (taken once per period, so repeated calls agree)."""
        return self._measurement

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
        self._finish_period([False, False])
        return self._state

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

        q, w = self._q, self._w
        lo, hi = self._lo, self._hi
        fc = self._fc
        h = self.substep_s
        h2 = 0.5 * h
        h6 = h / 6.0
        deriv = self._stage_deriv()
        touched = [False, False]
        for _ in range(self._n_sub):
            lk0, lk1, tf0, tf1, s0, s1 = self._modes()
            q1, q2, w1, w2 = q[0], q[1], w[0], w[1]
            # classical RK4 on (q, q') with the modes frozen over the substep
            a1, a2 = deriv(q1, q2, w1, w2, lk0, lk1, tf0, tf1)
            b1, b2 = deriv(q1 + h2 * w1, q2 + h2 * w2, w1 + h2 * a1, w2 + h2 * a2, lk0, lk1, tf0, tf1)
            v1, v2 = w1 + h2 * a1, w2 + h2 * a2
            c1_, c2_ = deriv(q1 + h2 * v1, q2 + h2 * v2, w1 + h2 * b1, w2 + h2 * b2, lk0, lk1, tf0, tf1)
            u1, u2 = w1 + h2 * b1, w2 + h2 * b2
            x1, x2 = w1 + h * c1_, w2 + h * c2_
            d1, d2 = deriv(q1 + h * u1, q2 + h * u2, x1, x2, lk0, lk1, tf0, tf1)
            nq1 = q1 + h6 * (w1 + 2.0 * v1 + 2.0 * u1 + x1)
            nq2 = q2 + h6 * (w2 + 2.0 * v2 + 2.0 * u2 + x2)
            nw1 = w1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1_ + d1)
            nw2 = w2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2_ + d2)
            # zero crossing of a joint with Coulomb friction: stop it, next substep decides
            if fc[0] > 0.0 and not lk0 and nw1 * s0 < 0.0:
                nw1 = 0.0
            if fc[1] > 0.0 and not lk1 and nw2 * s1 < 0.0:
                nw2 = 0.0
            # inelastic hard stops: clamp position, zero the velocity into the stop
            if nq1 >= hi[0]:
                nq1, touched[0] = hi[0], True
                nw1 = min(nw1, 0.0)
            elif nq1 <= lo[0]:
                nq1, touched[0] = lo[0], True
                nw1 = max(nw1, 0.0)
            if nq2 >= hi[1]:
                nq2, touched[1] = hi[1], True
                nw2 = min(nw2, 0.0)
            elif nq2 <= lo[1]:
                nq2, touched[1] = lo[1], True
                nw2 = max(nw2, 0.0)
            q[0], q[1], w[0], w[1] = nq1, nq2, nw1, nw2
        self._k += 1
        self._finish_period(touched, deriv)
        return self._state

    # ------------------------------------------------------------------ internals
    def _stage_deriv(self):
        """``_deriv`` for the RK4 stages of this period, as one closure.

        The same arithmetic as ``_deriv`` -> ``_net`` -> ``_motor`` (same operations in the same
        order, so the results are bit-identical), with the drive branch of each joint (safe,
        torque, voltage) and the constants bound once per period instead of looked up through
        three method calls per stage.
        """
        p0, p1, p2, p3, p4 = self._p[0], self._p[1], self._p[2], self._p[3], self._p[4]
        jr0, jr1 = self._jr
        d0, d1 = self._damp
        r0, r1 = self._rkt
        k0, k1 = self._kbr
        e0, e1 = self._res
        m0, m1 = self._imax
        v0, v1 = self._vmax
        c0, c1 = self._cmd
        # drive kind per joint: 0 safe (shorted), 1 torque (current-controlled), 2 voltage
        kind0 = 0 if self._safe[0] else (1 if self._torque_mode else 2)
        kind1 = 0 if self._safe[1] else (1 if self._torque_mode else 2)
        i_cmd0 = c0 / r0 if kind0 == 1 else 0.0
        i_cmd1 = c1 / r1 if kind1 == 1 else 0.0
        vc0 = -v0 if c0 < -v0 else (v0 if c0 > v0 else c0)
        vc1 = -v1 if c1 < -v1 else (v1 if c1 > v1 else c1)
        cos, sin = math.cos, math.sin

        def current(kind: int, emf: float, res: float, i_cmd: float, vmax: float, imax: float,
                    vc: float) -> float:
            if kind == 0:
                return -emf / res
            if kind == 1:
                lo = (-vmax - emf) / res
                hi = (vmax - emf) / res
                if lo < -imax:
                    lo = -imax
                if hi > imax:
                    hi = imax
                if lo <= hi:
                    return lo if i_cmd < lo else (hi if i_cmd > hi else i_cmd)
                return (vmax - emf) / res if (vmax - emf) / res < -imax else (-vmax - emf) / res
            i = (vc - emf) / res
            if i > imax:
                return (-vmax - emf) / res if res * imax + emf < -vmax else imax
            if i < -imax:
                return (vmax - emf) / res if -res * imax + emf > vmax else -imax
            return i

        def deriv(q1: float, q2: float, w1: float, w2: float, lk0: bool, lk1: bool,
                  tf0: float, tf1: float) -> tuple[float, float]:
            c2 = cos(q2)
            s12 = sin(q1 + q2)
            hh = -p1 * sin(q2)
            g2 = p4 * s12
            # current of each joint (_motor), inlined for the common torque-mode case
            emf = k0 * w1
            if kind0 == 1:
                lo = (-v0 - emf) / e0
                hi = (v0 - emf) / e0
                if lo < -m0:
                    lo = -m0
                if hi > m0:
                    hi = m0
                if lo <= hi:
                    i0 = lo if i_cmd0 < lo else (hi if i_cmd0 > hi else i_cmd0)
                else:
                    i0 = (v0 - emf) / e0 if (v0 - emf) / e0 < -m0 else (-v0 - emf) / e0
            else:
                i0 = current(kind0, emf, e0, i_cmd0, v0, m0, vc0)
            emf = k1 * w2
            if kind1 == 1:
                lo = (-v1 - emf) / e1
                hi = (v1 - emf) / e1
                if lo < -m1:
                    lo = -m1
                if hi > m1:
                    hi = m1
                if lo <= hi:
                    i1 = lo if i_cmd1 < lo else (hi if i_cmd1 > hi else i_cmd1)
                else:
                    i1 = (v1 - emf) / e1 if (v1 - emf) / e1 < -m1 else (-v1 - emf) / e1
            else:
                i1 = current(kind1, emf, e1, i_cmd1, v1, m1, vc1)
            t0 = r0 * i0
            t1 = r1 * i1
            n1 = t0 - hh * (w2 * w1 + (w1 + w2) * w2) - (p3 * sin(q1) + g2) - d0 * w1
            n2 = t1 + hh * w1 * w1 - g2 - d1 * w2
            pc = p1 * c2
            a11 = p0 + 2.0 * pc + jr0
            a12 = p2 + pc
            a22 = p2 + jr1
            n1 += tf0
            n2 += tf1
            if lk0:
                return 0.0, (0.0 if lk1 else n2 / a22)
            if lk1:
                return n1 / a11, 0.0
            det = a11 * a22 - a12 * a12
            return (a22 * n1 - a12 * n2) / det, (a11 * n2 - a12 * n1) / det

        return deriv

    def _motor(self, j: int, wj: float) -> tuple[float, float, bool]:
        """(current A, voltage V, saturated) of joint j at joint velocity wj, current command."""
        emf = self._kbr[j] * wj
        res = self._res[j]
        if self._safe[j]:
            return -emf / res, 0.0, False
        cmd = self._cmd[j]
        imax = self._imax[j]
        vmax = self._vmax[j]
        if self._torque_mode:
            i_cmd = cmd / self._rkt[j]
            lo = (-vmax - emf) / res
            hi = (vmax - emf) / res
            if lo < -imax:
                lo = -imax
            if hi > imax:
                hi = imax
            if lo <= hi:
                i = lo if i_cmd < lo else (hi if i_cmd > hi else i_cmd)
                return i, res * i + emf, i != i_cmd
            i = (vmax - emf) / res if (vmax - emf) / res < -imax else (-vmax - emf) / res
            return i, res * i + emf, True
        # Voltage mode: the command is clipped to +-vmax; the drive's current limit then lowers
        # its output to hold +-imax, but never beyond +-vmax: past vmax + R imax of back-EMF
        # (over-speed) it sits at the supply and the back-EMF current flows, as in torque mode.
        v = -vmax if cmd < -vmax else (vmax if cmd > vmax else cmd)
        sat = v != cmd
        i = (v - emf) / res
        if i > imax:
            vi = res * imax + emf
            if vi < -vmax:
                return (-vmax - emf) / res, -vmax, True
            return imax, (vi if vi < v else v), True
        if i < -imax:
            vi = -res * imax + emf
            if vi > vmax:
                return (vmax - emf) / res, vmax, True
            return -imax, (vi if vi > v else v), True
        return i, v, sat

    def _net(self, q1: float, q2: float, w1: float, w2: float
             ) -> tuple[float, float, float, float, float]:
        """Net non-Coulomb torque (n1, n2) N m and inertia entries (a11, a12, a22) of A."""
        p = self._p
        c2 = math.cos(q2)
        s12 = math.sin(q1 + q2)
        hh = -p[1] * math.sin(q2)
        g2 = p[4] * s12
        rkt = self._rkt
        t0 = rkt[0] * self._motor(0, w1)[0]
        t1 = rkt[1] * self._motor(1, w2)[0]
        n1 = t0 - hh * (w2 * w1 + (w1 + w2) * w2) - (p[3] * math.sin(q1) + g2) - self._damp[0] * w1
        n2 = t1 + hh * w1 * w1 - g2 - self._damp[1] * w2
        pc = p[1] * c2
        return n1, n2, p[0] + 2.0 * pc + self._jr[0], p[2] + pc, p[2] + self._jr[1]

    def _deriv(self, q1: float, q2: float, w1: float, w2: float, lk0: bool, lk1: bool,
               tf0: float, tf1: float) -> tuple[float, float]:
        """Joint accelerations with locked joints held (q'' = 0) and Coulomb torques tf added."""
        n1, n2, a11, a12, a22 = self._net(q1, q2, w1, w2)
        n1 += tf0
        n2 += tf1
        if lk0:
            return 0.0, (0.0 if lk1 else n2 / a22)
        if lk1:
            return n1 / a11, 0.0
        det = a11 * a22 - a12 * a12
        return (a22 * n1 - a12 * n2) / det, (a11 * n2 - a12 * n1) / det

    def _modes(self) -> tuple[bool, bool, float, float, float, float]:
        """Stick/slip/stop mode of each joint at the current state (module docstring).

        Returns (locked0, locked1, tf0, tf1, s0, s1): locked joints are held at q' = 0 (their
        velocity is set to 0 here); tf is the Coulomb torque applied to a free joint; s its
        expected direction of motion (for the zero-crossing rule). Mutates self._w.
        """
        q, w = self._q, self._w
        fc, lo, hi = self._fc, self._lo, self._hi
        eps = self.stick_velocity_rad_s
        inf = math.inf
        band = [False, False]
        blo = [0.0, 0.0]
        bhi = [0.0, 0.0]
        tf = [0.0, 0.0]
        s = [0.0, 0.0]
        wt = [w[0], w[1]]
        for j in (0, 1):
            at_hi = q[j] >= hi[j] and w[j] >= 0.0
            at_lo = q[j] <= lo[j] and w[j] <= 0.0
            if at_hi or at_lo or (fc[j] > 0.0 and abs(w[j]) < eps):
                band[j] = True
                wt[j] = 0.0
                # holding torque admissible: |lambda| <= fc (friction), and unbounded on the
                # side a stop can push (an upper stop pushes negative, a lower one positive)
                blo[j] = -inf if at_hi else -fc[j]
                bhi[j] = inf if at_lo else fc[j]
            else:
                sj = 1.0 if w[j] > 0.0 else -1.0
                tf[j] = -fc[j] * sj
                s[j] = sj
        if not (band[0] or band[1]):
            return False, False, tf[0], tf[1], s[0], s[1]
        n1, n2, a11, a12, a22 = self._net(q[0], q[1], wt[0], wt[1])
        locked = [band[0], band[1]]
        for _ in range(2):
            # holding torque lambda of each locked joint (q'' = 0 there) given the free ones:
            # A q'' = n + tf + lambda, with tf = 0 on locked joints
            lam = [0.0, 0.0]
            if locked[0] and locked[1]:
                lam = [-n1, -n2]
            elif locked[0]:
                lam[0] = a12 * ((n2 + tf[1]) / a22) - n1
            elif locked[1]:
                lam[1] = a12 * ((n1 + tf[0]) / a11) - n2
            worst, excess = -1, 0.0
            for j in (0, 1):
                if locked[j]:
                    e = max(lam[j] - bhi[j], blo[j] - lam[j])
                    if e > excess:
                        worst, excess = j, e
            if worst < 0:
                break
            j = worst
            locked[j] = False
            if lam[j] > bhi[j]:
                tf[j], s[j] = bhi[j], -1.0     # pushed negative; friction opposes: +fc
            else:
                tf[j], s[j] = blo[j], 1.0
            # released joints keep their (sub-band) velocity
        for j in (0, 1):
            if locked[j]:
                w[j] = 0.0
                tf[j] = 0.0
        return locked[0], locked[1], tf[0], tf[1], s[0], s[1]

    def _finish_period(self, touched: list[bool], deriv=None) -> None:
        """Evaluate the sample at the end of a period: state record and sensor reading.

        ``deriv``: the period's ``_stage_deriv()`` closure (same result as ``_deriv``)."""
        lk0, lk1, tf0, tf1, _, _ = self._modes()
        q1, q2 = self._q
        w1, w2 = self._w
        dd1, dd2 = (deriv or self._deriv)(q1, q2, w1, w2, lk0, lk1, tf0, tf1)
        i0, v0, sat0 = self._motor(0, w1)
        i1, v1, sat1 = self._motor(1, w2)
        # effort reaching the link: motor torque minus rotor inertia and rotor friction
        rd0, rd1 = self._rdamp
        e0 = self._rkt[0] * i0 - self._jr[0] * dd1 - rd0 * w1
        e1 = self._rkt[1] * i1 - self._jr[1] * dd2 - rd1 * w2
        at0 = touched[0] or q1 >= self._hi[0] or q1 <= self._lo[0]
        at1 = touched[1] or q2 >= self._hi[1] or q2 <= self._lo[1]
        q = np.array((q1, q2))
        dq = np.array((w1, w2))
        effort = np.array((e0, e1))
        self._state = PlantState(
            time_s=self.time_s, q_rad=q, dq_rad_s=dq, ddq_rad_s2=np.array((dd1, dd2)),
            effort_Nm=effort, voltage_V=np.array((v0, v1)), current_A=np.array((i0, i1)),
            saturated=np.array((sat0, sat1)), at_limit=np.array((at0, at1)))
        self._measurement = self._sensors.measure(q, effort, dq)
