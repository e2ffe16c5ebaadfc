"""Joint sensors of the emulated prosthesis: angle encoders, velocity estimate, effort.

* Angle: a 14-bit absolute magnetic joint encoder, the ams AS5048A used at the joints of the
  Open-Source Leg (ams datasheet AS5048A/AS5048B v1-06, 2014: 14-bit, 0.0219 deg/LSB, output
  noise up to 0.06 deg rms per reading). Model: Gaussian noise added to the true angle, then
  quantised to the encoder step 2 pi / counts (noise before the ADC, as in the sensor).
* Velocity: there is no velocity sensor. The estimate is the backward difference of
  consecutive measured angles, (q_k - q_{k-1}) / dt, optionally through a first-order
  low-pass (backward-Euler discretisation of 1/(tau s + 1), tau = 1/(2 pi f_c)). The first
  sample after a reset has no history and reports 0.
* Effort: the delivered joint torque estimated from the motor current, r Kt i_meas minus the
  rotor terms (computed from the model, exactly), so the only noise is that of the current
  sensing path. It is modelled on a Hall current sensor, the Allegro ACS712ELCTR-20A (Allegro
  ACS712 datasheet, x20A performance characteristics: 100 mV/A, 11 mV peak-to-peak noise at
  2 kHz bandwidth): 0.11 A peak-to-peak ~ 0.018 A rms (peak-to-peak ~ 6 sigma), times r Kt of
  the default actuators (core/actuator.py): hip 3.09 N m/A -> 0.057 N m, knee 1.03 N m/A ->
  0.019 N m. (The ESCON drive senses current internally and publishes no noise figure; the
  -20A part's +-20 A optimised range is below the hip's 24 A limit, so a real hip channel
  would use the -30A variant; the noise in amperes is of the same order.)

``enabled=False`` returns exact values (angle, effort, and the true velocity when the caller
passes it). Noise comes from a seeded ``numpy.random.Generator``: same seed, same numbers.
Draw order per sample (fixed, so runs are reproducible): 2 angle draws then 2 effort draws.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from gpcleg_ros.core.jit import kernel, record_maker

#: AS5048A resolution: 14 bit = 16384 counts per revolution (ams datasheet).
AS5048A_COUNTS_PER_REV = 16384

#: Default angle noise, 0.01 deg (rad). The AS5048A's per-reading noise is at most 0.06 deg rms
#: (datasheet maximum); its 10.2-12.4 kHz internal sampling lets the joint controller average
#: ~36 readings over 3 ms, 0.06/sqrt(36) = 0.01 deg, and 0.01 deg is the level of the project's
#: noise study (shared/docs/model-notes.md). Set 0.06 deg for the unaveraged worst case.
DEFAULT_ANGLE_NOISE_STD_RAD = math.radians(0.01)

#: Default effort noise (hip, knee), N m: ACS712ELCTR-20A current noise 0.11 A p-p / 6 x r Kt.
DEFAULT_EFFORT_NOISE_STD_NM: tuple[float, float] = (0.057, 0.019)


class SensorParamsError(ValueError):
    """A sensor parameter is out of its allowed range."""


@dataclass(frozen=True)
class SensorParams:
    """Sensor model settings (SI units). ``enabled=False`` gives exact measurements."""

    enabled: bool = True
    encoder_counts_per_rev: int = AS5048A_COUNTS_PER_REV
    angle_noise_std_rad: float = DEFAULT_ANGLE_NOISE_STD_RAD
    #: one value for both joints, or (hip, knee)
    effort_noise_std_Nm: float | tuple[float, float] = DEFAULT_EFFORT_NOISE_STD_NM
    #: cut-off of the first-order low-pass on the velocity estimate, Hz; 0 = raw difference
    velocity_cutoff_Hz: float = 0.0
    datasheet: str = ("angle: ams AS5048A 14-bit magnetic encoder (datasheet v1-06), 0.06 deg rms "
                      "max per reading; effort: motor current via Allegro ACS712ELCTR-20A, "
                      "11 mV p-p at 100 mV/A, 2 kHz")

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, (bool, np.bool_)):
            raise SensorParamsError(f"SensorParams.enabled = {self.enabled!r}: must be a bool")
        c = self.encoder_counts_per_rev
        if isinstance(c, bool) or not isinstance(c, numbers.Integral) or c < 1:
            raise SensorParamsError(
                f"SensorParams.encoder_counts_per_rev = {c!r}: must be an integer >= 1")
        for name in ("angle_noise_std_rad", "velocity_cutoff_Hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v >= 0):
                raise SensorParamsError(f"SensorParams.{name} = {v!r}: must be a finite number >= 0")
        e = np.asarray(self.effort_noise_std_Nm, dtype=float)
        if e.shape not in ((), (2,)) or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise SensorParamsError(f"SensorParams.effort_noise_std_Nm = {self.effort_noise_std_Nm!r}: "
                                    "must be one finite number >= 0 or two (hip, knee)")

    @property
    def angle_step_rad(self) -> float:
        """Encoder quantisation step 2 pi / counts, rad."""
        return 2.0 * math.pi / self.encoder_counts_per_rev

    def effort_std(self) -> np.ndarray:
        """Effort noise std per joint, (2,) N m."""
        return np.broadcast_to(np.asarray(self.effort_noise_std_Nm, dtype=float), (2,)).copy()


@dataclass(frozen=True)
class Measurement:
    """What the sensors report: angles (2,) rad, velocity estimate (2,) rad/s, effort (2,) N m."""

    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    effort_Nm: np.ndarray


class Sensors:
    """Sampled sensors at a fixed period ``dt_s``: call :meth:`measure` once per sample."""

    def __init__(self, params: SensorParams = SensorParams(), dt_s: float = 0.01, seed: int = 0):
        if not (isinstance(dt_s, numbers.Real) and math.isfinite(dt_s) and dt_s > 0):
            raise SensorParamsError(f"Sensors dt_s = {dt_s!r}: must be a finite number > 0")
        self.params = params
        self.dt_s = float(dt_s)
        self._seed = seed
        self._step = params.angle_step_rad
        self._angle_std = float(params.angle_noise_std_rad)
        self._effort_std = params.effort_std()
        self._es = (float(self._effort_std[0]), float(self._effort_std[1]))
        fc = float(params.velocity_cutoff_Hz)
        # Backward-Euler low-pass gain; 1.0 means no filtering.
        self._alpha = 1.0 if fc == 0.0 else self.dt_s / (1.0 / (2.0 * math.pi * fc) + self.dt_s)
        self.reset(seed=seed)

    def reset(self, seed: int | None = None) -> None:
        """Forget the velocity history; re-seed the noise (``None``: the constructor's seed)."""
        self._rng = np.random.default_rng(self._seed if seed is None else seed)
        # Noise drawn a block at a time: the same stream as four draws per sample (a
        # Generator's normals do not depend on how they are requested), at a fraction of the
        # per-call cost.
        self._z = np.empty(0)
        self._zi = 0
        self._has_prev = False
        self._q_prev = (0.0, 0.0)
        self._dq_filt = (0.0, 0.0)

    def measure(self, q: np.ndarray, effort: np.ndarray, dq: np.ndarray | None = None) -> Measurement:
        """One sample from true angles q (2,) rad and true effort (2,) N m.

        ``dq`` (true velocity, rad/s) is used only when the sensors are disabled.
        """
        q1, q2 = (float(x) for x in np.asarray(q, dtype=float))
        e1, e2 = (float(x) for x in np.asarray(effort, dtype=float))
        if dq is None:
            return self.measure_floats(q1, q2, e1, e2)
        w1, w2 = (float(x) for x in np.asarray(dq, dtype=float))
        return self.measure_floats(q1, q2, e1, e2, w1, w2)

    def measure_floats(self, q1: float, q2: float, e1: float, e2: float,
                       w1: float | None = None, w2: float | None = None) -> Measurement:
        """:meth:`measure` from floats: angles rad, efforts N m, true velocities rad/s."""
        return measurement_of(self.sample_floats(q1, q2, e1, e2, w1, w2))

    def sample_floats(self, q1: float, q2: float, e1: float, e2: float,
                      w1: float | None = None, w2: float | None = None
                      ) -> tuple[float, float, float, float, float, float]:
        """:meth:`measure_floats` as floats (q1, q2 rad, dq1, dq2 rad/s, e1, e2 N m), for the
        hot paths that do not need the record."""
        p = self.params
        if not p.enabled:
            if w1 is not None:
                self._has_prev = True
                self._q_prev = (q1, q2)
                return q1, q2, w1, w2, e1, e2
            z0 = z1 = z2 = z3 = 0.0
            std, step, es0, es1 = 0.0, 0.0, 0.0, 0.0
        else:
            i = self._zi
            if i + 4 > self._z.size:
                self._z = self._rng.standard_normal(NOISE_BLOCK)
                i = 0
            z0, z1, z2, z3 = self._z[i:i + 4].tolist()
            self._zi = i + 4
            std, step = self._angle_std, self._step
            es0, es1 = self._es
        qp1, qp2 = self._q_prev
        f1, f2 = self._dq_filt
        qm1, qm2, d1, d2, em1, em2, f1, f2 = _sample(
            q1, q2, e1, e2, z0, z1, z2, z3, std, step, es0, es1, self._has_prev, qp1, qp2,
            self.dt_s, self._alpha, f1, f2)
        self._has_prev = True
        self._q_prev = (qm1, qm2)
        self._dq_filt = (f1, f2)
        return qm1, qm2, d1, d2, em1, em2


def measurement_of(v: tuple[float, float, float, float, float, float]) -> Measurement:
    """The :class:`Measurement` of :meth:`Sensors.sample_floats`'s six floats."""
    return _new_measurement(np.array(v[0:2]), np.array(v[2:4]), np.array(v[4:6]))


_new_measurement = record_maker(Measurement)

#: Normals drawn per block, 4 per sample (1 kHz: a block every 0.256 s).
NOISE_BLOCK = 1024


@kernel
def _sample(q1: float, q2: float, e1: float, e2: float, z0: float, z1: float, z2: float,
            z3: float, angle_std: float, step: float, es0: float, es1: float, has_prev: bool,
            qp1: float, qp2: float, dt: float, alpha: float, f1: float, f2: float
            ) -> tuple[float, float, float, float, float, float, float, float]:
    """One sensor sample on floats: (q1, q2 rad, dq1, dq2 rad/s, e1, e2 N m, filter state).

    ``step`` 0 means no encoder (angles pass through); z0..z3 are the standard normals of
    the angle and effort noise; the velocity is the backward difference of the measured
    angles over ``dt`` (0 without a previous one), low-passed with gain ``alpha`` (1: none)."""
    qm1 = q1 + angle_std * z0
    qm2 = q2 + angle_std * z1
    if step > 0.0:
        # round half to even, as numpy.round; the angles are finite (within the stops)
        qm1 = float(round(qm1 / step)) * step
        qm2 = float(round(qm2 / step)) * step
    em1 = e1 + es0 * z2
    em2 = e2 + es1 * z3
    r1 = r2 = 0.0
    if has_prev:
        r1 = (qm1 - qp1) / dt
        r2 = (qm2 - qp2) / dt
    if alpha == 1.0:
        return qm1, qm2, r1, r2, em1, em2, f1, f2
    f1 = f1 + alpha * (r1 - f1)
    f2 = f2 + alpha * (r2 - f2)
    return qm1, qm2, f1, f2, em1, em2, f1, f2
