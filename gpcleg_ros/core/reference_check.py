"""Plausibility of a decoded joint reference against what the leg can do.

A reference message (``/gait_reference``: points with times, positions and velocities, decoded
by the node) is checked here before a controller resamples it. The check refuses what no leg
could follow and what would make arithmetic downstream absurd: non-finite numbers, times out
of order, points too dense or too sparse, a span too long, positions beyond the joint ranges,
speeds beyond the actuators' no-load speeds and accelerations far beyond what the drives can
produce. Joint names and array shapes of the message are the node's business.

Why these bounds make downstream arithmetic safe: every accepted position lies within
``[position_min_rad, position_max_rad]`` (a few rad), every velocity within
``max_velocity_rad_s`` (tens of rad/s), every spacing within
``[min_point_spacing_s, max_point_spacing_s]`` and the span within ``max_span_s``. The cubic
Hermite resampling (core.gait.HermiteSpline) divides position differences by the spacing and its
square, and the controllers form finite differences of the resampled reference at their sample
time; with the defaults every such quotient stays below ~1e10 (e.g. 2 x 2.6 rad / (1e-4 s)^2
= 5e8 rad/s^2), and the GPC's ``k . w`` and the feedforward are bounded sums of bounded terms,
far from float overflow (1.8e308).

Only numpy and the core.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gpcleg_ros.core.actuator import DEFAULT_MOTORS, MotorParams
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, JOINTS, LegParams, mass_matrix

#: Default widening of the joint ranges, rad (5.7 deg): a reference may touch the hard stops
#: (the cubic between two points can overshoot a little); far beyond them it is garbage.
DEFAULT_POSITION_MARGIN_RAD = 0.1

#: Default factor between the acceleration bound and the largest joint acceleration the drives
#: can produce (:func:`peak_joint_acceleration_rad_s2`). The drives saturate above 1x, and the
#: controllers' anti-windup handles that; far above it the reference is not a demanding gait.
DEFAULT_ACCELERATION_HEADROOM = 3.0

#: Default smallest point spacing, s: a tenth of the fastest control period used here (1 ms,
#: config/fast_1khz.yaml). Denser points carry nothing a controller can use.
DEFAULT_MIN_POINT_SPACING_S = 1.0e-4

#: Default largest point spacing, s: gait_reference's own bound on ``point_spacing_s`` (1 s).
DEFAULT_MAX_POINT_SPACING_S = 1.0

#: Default longest span first to last point, s: twice gait_reference's largest ``horizon_s``
#: (60 s), so every message that node can send with a sensible publication rate passes.
DEFAULT_MAX_SPAN_S = 120.0


class ReferenceImplausible(ValueError):
    """A reference the leg cannot follow (names the joint, the point, the value and the bound)."""


def _pair(name: str, x: Sequence[float]) -> tuple[float, float]:
    v = tuple(float(e) for e in x)
    if len(v) != 2:
        raise ValueError(f"ReferenceLimits.{name} = {x!r}: must hold 2 values (hip, knee)")
    return v  # type: ignore[return-value]


@dataclass(frozen=True)
class ReferenceLimits:
    """Bounds of a plausible reference, per joint in the order (hip, knee), SI units.

    The ``*_basis`` strings say where a bound comes from; they end the refusal messages.
    """

    position_min_rad: tuple[float, float]
    position_max_rad: tuple[float, float]
    max_velocity_rad_s: tuple[float, float]
    max_acceleration_rad_s2: tuple[float, float]
    min_point_spacing_s: float = DEFAULT_MIN_POINT_SPACING_S
    max_point_spacing_s: float = DEFAULT_MAX_POINT_SPACING_S
    max_span_s: float = DEFAULT_MAX_SPAN_S
    position_basis: str = "given"
    velocity_basis: str = "given"
    acceleration_basis: str = "given"

    def __post_init__(self) -> None:
        for name in ("position_min_rad", "position_max_rad", "max_velocity_rad_s",
                     "max_acceleration_rad_s2"):
            v = _pair(name, getattr(self, name))
            if not all(math.isfinite(e) for e in v):
                raise ValueError(f"ReferenceLimits.{name} = {v!r}: must be finite")
            object.__setattr__(self, name, v)
        for j, joint in enumerate(JOINTS):
            if not self.position_min_rad[j] < self.position_max_rad[j]:
                raise ValueError(f"ReferenceLimits: {joint} position_min_rad = "
                                 f"{self.position_min_rad[j]!r} must be < position_max_rad = "
                                 f"{self.position_max_rad[j]!r}")
            for name in ("max_velocity_rad_s", "max_acceleration_rad_s2"):
                if not getattr(self, name)[j] > 0.0:
                    raise ValueError(f"ReferenceLimits.{name}[{joint}] = "
                                     f"{getattr(self, name)[j]!r}: must be > 0")
        for name in ("min_point_spacing_s", "max_point_spacing_s", "max_span_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"ReferenceLimits.{name} = {v!r}: must be finite and > 0")
        if not self.min_point_spacing_s <= self.max_point_spacing_s:
            raise ValueError(f"ReferenceLimits: min_point_spacing_s = {self.min_point_spacing_s!r} "
                             f"must be <= max_point_spacing_s = {self.max_point_spacing_s!r}")
        # numpy copies for check_reference (built once, not per message)
        object.__setattr__(self, "_lo", np.array(self.position_min_rad))
        object.__setattr__(self, "_hi", np.array(self.position_max_rad))
        object.__setattr__(self, "_vmax", np.array(self.max_velocity_rad_s))
        object.__setattr__(self, "_amax", np.array(self.max_acceleration_rad_s2))

    @classmethod
    def from_leg(
        cls,
        joint_limits: np.ndarray = JOINT_LIMITS_RAD,
        margin_rad: float = DEFAULT_POSITION_MARGIN_RAD,
        max_velocity_rad_s: Sequence[float] | None = None,
        max_acceleration_rad_s2: Sequence[float] | None = None,
        *,
        motors: Sequence[MotorParams] = DEFAULT_MOTORS,
        leg: LegParams | None = None,
        acceleration_headroom: float = DEFAULT_ACCELERATION_HEADROOM,
        min_point_spacing_s: float = DEFAULT_MIN_POINT_SPACING_S,
        max_point_spacing_s: float = DEFAULT_MAX_POINT_SPACING_S,
        max_span_s: float = DEFAULT_MAX_SPAN_S,
    ) -> ReferenceLimits:
        """Bounds derived from the leg and its actuators.

        * positions: ``joint_limits`` (2, 2) rad [[hip_min, hip_max], [knee_min, knee_max]]
          widened by ``margin_rad`` on each side. Defaults: hip [-0.624, 2.194] rad, knee
          [-2.456, 0.275] rad (core.leg.JOINT_LIMITS_RAD, AAOS ranges, +- 0.1 rad).
        * velocity: the joint's no-load speed, supply voltage x max_output_fraction /
          (back-EMF constant x gear ratio) (MotorParams.no_load_speed_rad_s): above it the
          drive cannot push the joint. Defaults (DEFAULT_MOTORS, 34.2 V): 11.10 rad/s hip,
          33.31 rad/s knee; the Fukuchi mean gait peaks at 3.33 / 6.57 rad/s and the fastest
          shipped subject curve at 4.72 / 9.90 rad/s.
        * acceleration: ``acceleration_headroom`` x :func:`peak_joint_acceleration_rad_s2`.
          Defaults: 3 x (105.1, 314.0) = 315 / 942 rad/s^2, against the mean gait's peak of
          35.1 / 115.4 rad/s^2 (9.0x / 8.2x headroom) and the shipped subject curves' 64.4 /
          229.3 rad/s^2 (4.9x / 4.1x), all at the 1.09 s stride.

        ``max_velocity_rad_s`` / ``max_acceleration_rad_s2`` (hip, knee) replace the derived
        bounds when given.
        """
        lim = np.asarray(joint_limits, dtype=float)
        if lim.shape != (2, 2):
            raise ValueError(f"joint_limits has shape {lim.shape}: expected (2, 2)")
        if not (math.isfinite(margin_rad) and margin_rad >= 0.0):
            raise ValueError(f"margin_rad = {margin_rad!r}: must be finite and >= 0")
        if not (math.isfinite(acceleration_headroom) and acceleration_headroom > 0.0):
            raise ValueError(f"acceleration_headroom = {acceleration_headroom!r}: must be finite and > 0")
        if len(motors) != 2:
            raise ValueError(f"motors: {len(motors)} given, expected 2 (hip, knee)")
        if max_velocity_rad_s is None:
            vmax = tuple(m.no_load_speed_rad_s for m in motors)
            v_basis = "the actuator's no-load speed, supply x output fraction / (Kb r)"
        else:
            vmax, v_basis = tuple(max_velocity_rad_s), "given"
        if max_acceleration_rad_s2 is None:
            peak = peak_joint_acceleration_rad_s2(motors, leg, lim)
            amax = tuple(acceleration_headroom * a for a in peak)
            a_basis = (f"{acceleration_headroom:g} x the largest acceleration the drives' peak "
                       "torques and gravity can produce")
        else:
            amax, a_basis = tuple(max_acceleration_rad_s2), "given"
        return cls(
            position_min_rad=(float(lim[0, 0] - margin_rad), float(lim[1, 0] - margin_rad)),
            position_max_rad=(float(lim[0, 1] + margin_rad), float(lim[1, 1] + margin_rad)),
            max_velocity_rad_s=vmax, max_acceleration_rad_s2=amax,
            min_point_spacing_s=min_point_spacing_s, max_point_spacing_s=max_point_spacing_s,
            max_span_s=max_span_s,
            position_basis=f"joint limits with a {margin_rad:g} rad margin",
            velocity_basis=v_basis, acceleration_basis=a_basis,
        )


def peak_joint_acceleration_rad_s2(
    motors: Sequence[MotorParams] = DEFAULT_MOTORS,
    leg: LegParams | None = None,
    joint_limits: np.ndarray = JOINT_LIMITS_RAD,
) -> tuple[float, float]:
    """Upper bound of each joint's acceleration the leg can have, rad/s^2 (hip, knee).

    ``q'' = A(q2)^-1 tau`` with ``A = M(q2) + diag(r^2 Jm)`` (core.plant), and each joint's
    torque at most its drive's peak torque r Kt I_max plus its largest gravity torque (hip
    phi4 + phi5, knee phi5): the bound is ``max over q2 of sum_k |A^-1|_jk (tau_peak_k +
    g_max_k)``, with q2 over the knee's range (2001 points). Friction and Coriolis terms are left
    out (they matter only at speed). Defaults: 105.1 / 314.0 rad/s^2; the knee's bound owes
    much to the hip's torque through the coupling.
    """
    phi = (leg or LegParams()).phi()
    lim = np.asarray(joint_limits, dtype=float)
    q2 = np.linspace(lim[1, 0], lim[1, 1], 2001)
    a = mass_matrix(phi, np.stack([np.zeros_like(q2), q2], -1))
    a = a + np.diag([m.reflected_inertia_kgm2 for m in motors])
    torque = np.array([motors[0].peak_torque_Nm + phi[3] + phi[4], motors[1].peak_torque_Nm + phi[4]])
    bound = (np.abs(np.linalg.inv(a)) @ torque).max(axis=0)
    return float(bound[0]), float(bound[1])


def _first(mask: np.ndarray) -> tuple[int, int]:
    """(point index, joint index) of the first True of an (n, 2) mask, in time order."""
    flat = int(np.argmax(mask.reshape(-1)))
    return flat // mask.shape[1], flat % mask.shape[1]


def check_reference(times_s: np.ndarray, positions: np.ndarray, velocities: np.ndarray,
                    limits: ReferenceLimits) -> None:
    """Raise :class:`ReferenceImplausible` unless the reference is plausible; else return None.

    ``times_s`` (n,) s, absolute and strictly increasing; ``positions`` (n, 2) rad and
    ``velocities`` (n, 2) rad/s, joint order (hip, knee); n >= 1. Checks, in this order: shapes;
    every value finite; times strictly increasing; every spacing within [min, max]
    point spacing; span last - first <= max_span_s; positions within bounds; |velocity| within
    bounds; |acceleration| within bounds.

    Acceleration: the controllers resample with cubic Hermite segments (core.gait), so the
    reference they track has, on segment i, the acceleration that varies linearly from
    ``(6 dq - h (4 v_i + 2 v_i+1)) / h^2`` at point i to ``(-6 dq + h (2 v_i + 4 v_i+1)) / h^2``
    at point i+1 (dq = q_i+1 - q_i, h the spacing); its largest magnitude is at one of these
    ends, and both are checked. This uses positions and velocities together, so it also catches
    positions that disagree with their velocities. The plain velocity-difference estimate
    ``(v_i+1 - v_i) / h`` is the mean of the two ends, hence implied by the check. For a smooth
    trajectory the ends differ from its true acceleration by O(h^2) (the shipped gait at 20 ms
    spacing: within 1 %).

    Vectorised: about 35 numpy calls whatever n (measured: ~50-65 us at 53 points,
    test/core/test_reference_check.py).
    """
    t = np.asarray(times_s, dtype=float)
    q = np.asarray(positions, dtype=float)
    v = np.asarray(velocities, dtype=float)
    n = t.shape[0] if t.ndim == 1 else -1
    if n < 1 or q.shape != (n, 2) or v.shape != (n, 2):
        raise ReferenceImplausible(f"reference shapes: times {t.shape}, positions {q.shape}, "
                                   f"velocities {v.shape}: expected (n >= 1,), (n, 2), (n, 2)")
    # One sum tells whether everything is finite (NaN and Inf propagate). It can overflow for
    # huge finite values: then no element is found here and the bounds below name one.
    with np.errstate(over="ignore"):  # an overflowing sum is handled below, not a warning
        total = float(t.sum()) + float(q.sum()) + float(v.sum())
    if not math.isfinite(total):
        for name, arr in (("time", t), ("position", q), ("velocity", v)):
            bad = ~np.isfinite(arr)
            if bad.any():
                if arr.ndim == 1:
                    i = int(np.argmax(bad))
                    raise ReferenceImplausible(f"time {float(arr[i])!r} at point {i} is not finite")
                i, j = _first(bad)
                raise ReferenceImplausible(f"{JOINTS[j]} {name} {float(arr[i, j])!r} at point {i} is "
                                           "not finite")
    if n >= 2:
        dt = t[1:] - t[:-1]
        lo_dt, hi_dt = float(dt.min()), float(dt.max())
        if not lo_dt > 0.0:
            i = int(np.argmax(dt <= 0.0))
            raise ReferenceImplausible(f"time {float(t[i + 1])!r} s at point {i + 1} does not follow "
                                       f"time {float(t[i])!r} s at point {i}: times must increase strictly")
        if lo_dt < limits.min_point_spacing_s:
            i = int(np.argmax(dt < limits.min_point_spacing_s))
            raise ReferenceImplausible(f"point spacing {dt[i]:.6g} s between points {i} and "
                                       f"{i + 1} is below {limits.min_point_spacing_s:g} s")
        if hi_dt > limits.max_point_spacing_s:
            i = int(np.argmax(dt > limits.max_point_spacing_s))
            raise ReferenceImplausible(f"point spacing {dt[i]:.6g} s between points {i} and "
                                       f"{i + 1} is above {limits.max_point_spacing_s:g} s")
        span = float(t[-1] - t[0])
        if span > limits.max_span_s:
            raise ReferenceImplausible(f"span {span:.6g} s from point 0 to point {n - 1} is "
                                       f"above {limits.max_span_s:g} s")
    lo, hi = limits._lo, limits._hi  # type: ignore[attr-defined]
    out = (q < lo) | (q > hi)
    if out.any():
        i, j = _first(out)
        raise ReferenceImplausible(
            f"{JOINTS[j]} position {q[i, j]:.6g} rad at point {i} is beyond "
            f"[{lo[j]:.6g}, {hi[j]:.6g}] rad ({limits.position_basis})")
    vmax = limits._vmax  # type: ignore[attr-defined]
    fast = np.abs(v) > vmax
    if fast.any():
        i, j = _first(fast)
        raise ReferenceImplausible(
            f"{JOINTS[j]} velocity {v[i, j]:.6g} rad/s at point {i} is beyond "
            f"+-{vmax[j]:.6g} rad/s ({limits.velocity_basis})")
    if n >= 2:
        h = dt[:, None]
        dq6 = 6.0 * (q[1:] - q[:-1])
        v0, v1 = v[:-1], v[1:]
        h2 = h * h
        a_start = (dq6 - h * (4.0 * v0 + 2.0 * v1)) / h2
        a_end = (h * (2.0 * v0 + 4.0 * v1) - dq6) / h2
        amax = limits._amax  # type: ignore[attr-defined]
        worst = np.maximum(np.abs(a_start), np.abs(a_end))
        bad = worst > amax
        if bad.any():
            i, j = _first(bad)
            at_start = abs(a_start[i, j]) >= abs(a_end[i, j])
            a, k = (a_start[i, j], i) if at_start else (a_end[i, j], i + 1)
            raise ReferenceImplausible(
                f"{JOINTS[j]} acceleration {a:.6g} rad/s^2 at point {k} (cubic Hermite segment "
                f"{i}-{i + 1}, as the controllers resample) is beyond +-{amax[j]:.6g} rad/s^2 "
                f"({limits.acceleration_basis})")
