"""Plausibility check of a decoded reference (core.reference_check)."""

from __future__ import annotations

import timeit

import numpy as np
import pytest

from gpcleg_ros.core.actuator import DEFAULT_MOTORS
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD
from gpcleg_ros.core.reference_check import (
    ReferenceImplausible,
    ReferenceLimits,
    check_reference,
    peak_joint_acceleration_rad_s2,
)

LIMITS = ReferenceLimits.from_leg()


def _message(n: int = 53, spacing: float = 0.02, t0: float = 3.0,
             gait: GaitReference | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A /gait_reference message as decoded: n points of the gait on a uniform grid."""
    t = t0 + spacing * np.arange(n)
    q, dq, _ = (gait or GaitReference()).sample(t)
    return t, q, dq


def _hermite_acc(t: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Largest |acceleration| of each cubic Hermite segment (its ends), computed per segment."""
    out = []
    for i in range(len(t) - 1):
        h, dq = t[i + 1] - t[i], q[i + 1] - q[i]
        a0 = (6 * dq - h * (4 * v[i] + 2 * v[i + 1])) / h**2
        a1 = (-6 * dq + h * (2 * v[i] + 4 * v[i + 1])) / h**2
        out.append(np.maximum(np.abs(a0), np.abs(a1)))
    return np.array(out)


def test_defaults_come_from_the_leg_and_actuators() -> None:
    np.testing.assert_allclose(LIMITS.position_min_rad, JOINT_LIMITS_RAD[:, 0] - 0.1)
    np.testing.assert_allclose(LIMITS.position_max_rad, JOINT_LIMITS_RAD[:, 1] + 0.1)
    np.testing.assert_allclose(LIMITS.max_velocity_rad_s,
                               [m.supply_voltage_V * m.max_output_fraction / (m.back_emf_Vs * m.gear_ratio)
                                for m in DEFAULT_MOTORS])
    assert LIMITS.max_velocity_rad_s == pytest.approx((11.10, 33.31), abs=0.01)
    peak = peak_joint_acceleration_rad_s2()
    assert peak == pytest.approx((105.1, 314.0), abs=0.1)
    assert LIMITS.max_acceleration_rad_s2 == pytest.approx((3 * peak[0], 3 * peak[1]))
    # peak torque over the joint's own smallest inertia is below the coupled bound
    assert DEFAULT_MOTORS[1].peak_torque_Nm / (0.108064 + DEFAULT_MOTORS[1].reflected_inertia_kgm2) < peak[1]
    custom = ReferenceLimits.from_leg(margin_rad=0.0, max_velocity_rad_s=(1.0, 2.0),
                                      max_acceleration_rad_s2=(10.0, 20.0))
    assert custom.max_velocity_rad_s == (1.0, 2.0) and custom.max_acceleration_rad_s2 == (10.0, 20.0)
    np.testing.assert_allclose(custom.position_min_rad, JOINT_LIMITS_RAD[:, 0])


def test_shipped_gait_passes_with_ample_headroom() -> None:
    """Mean gait and every shipped subject curve pass at several point spacings; the mean
    gait's peak speed and (Hermite) acceleration leave >= 3x headroom."""
    t, q, v = _message(n=250, spacing=0.005)
    acc = _hermite_acc(t, q, v).max(axis=0)
    assert np.all(np.asarray(LIMITS.max_velocity_rad_s) >= 1.6 * np.abs(v).max(axis=0))
    assert np.all(np.asarray(LIMITS.max_acceleration_rad_s2) >= 3.0 * acc), acc
    assert np.abs(v).max(axis=0) == pytest.approx((3.33, 6.57), abs=0.01)
    assert acc == pytest.approx((35.1, 115.4), rel=0.01)
    for spacing in (0.001, 0.02, 0.1, 1.0):
        check_reference(*_message(n=max(3, int(1.2 / spacing)), spacing=spacing), LIMITS)
    for subject in GaitReference.subjects():
        for side in ("R", "L"):
            try:
                gait = GaitReference(subject=subject, side=side)
            except ValueError:
                continue  # a curve not in the data set
            check_reference(*_message(n=60, spacing=0.02, gait=gait), LIMITS)


def test_cost_on_a_53_point_message() -> None:
    """Measured here (2-core box, other jobs running): ~50-65 us per call for the 53-point
    message of config/fast_1khz.yaml. Printed with -s, not asserted."""
    msg = _message()
    n = 2000
    best = min(timeit.repeat(lambda: check_reference(*msg, LIMITS), number=n, repeat=5)) / n
    print(f"check_reference, 53 points: {best * 1e6:.1f} us")


@pytest.mark.parametrize("mutate, pattern", [
    (lambda t, q, v: q.__setitem__((4, 1), 3.0),
     r"^knee position 3 rad at point 4 is beyond \[-2\.45619, 0\.274533\] rad \(joint limits with a 0\.1 rad margin\)$"),
    (lambda t, q, v: q.__setitem__((7, 0), -1.0), r"^hip position -1 rad at point 7 is beyond"),
    (lambda t, q, v: q.__setitem__((2, 0), np.nan), r"^hip position nan at point 2 is not finite$"),
    (lambda t, q, v: v.__setitem__((9, 1), np.inf), r"^knee velocity inf at point 9 is not finite$"),
    (lambda t, q, v: t.__setitem__(5, np.nan), r"^time nan at point 5 is not finite$"),
    (lambda t, q, v: t.__setitem__(5, t[4]), r"at point 5 does not follow .* at point 4: times must increase"),
    (lambda t, q, v: t.__setitem__(slice(5, None), t[5:] + 2.0),
     r"^point spacing 2\.02 s between points 4 and 5 is above 1 s$"),
    (lambda t, q, v: v.__setitem__((3, 0), 12.0),
     r"^hip velocity 12 rad/s at point 3 is beyond \+-11\.1024 rad/s \(the actuator's no-load speed"),
    (lambda t, q, v: v.__setitem__((3, 1), -40.0), r"^knee velocity -40 rad/s at point 3 is beyond \+-33\.3072"),
    # a position step with its velocities unchanged: within every bound but not a motion
    (lambda t, q, v: q.__setitem__((slice(10, None), 1), q[10:, 1] - 0.3),
     r"^knee acceleration -?\d+(\.\d+)? rad/s\^2 at point (9|10) \(cubic Hermite segment 9-10"),
    # velocities that jump: the velocity-difference estimate alone would see it too
    (lambda t, q, v: v.__setitem__((slice(20, None), 0), v[20:, 0] + 5.0),
     r"^hip acceleration .* \(cubic Hermite segment 19-20.*3 x the largest acceleration"),
])
def test_refusals_name_joint_point_value_and_bound(mutate, pattern: str) -> None:
    t, q, v = (np.array(a, dtype=float) for a in _message())
    mutate(t, q, v)
    with pytest.raises(ReferenceImplausible, match=pattern):
        check_reference(t, q, v, LIMITS)


def test_spacing_span_and_shape_refusals() -> None:
    t, q, v = _message(n=10, spacing=0.5e-4)
    with pytest.raises(ReferenceImplausible, match=r"point spacing 5e-05 s between points 0 and 1 is below 0.0001 s"):
        check_reference(t, q, v, LIMITS)
    t, q, v = _message(n=130, spacing=1.0)
    with pytest.raises(ReferenceImplausible, match=r"^span 129 s from point 0 to point 129 is above 120 s$"):
        check_reference(t, q, v, LIMITS)
    t, q, v = _message()
    with pytest.raises(ReferenceImplausible, match="shapes"):
        check_reference(t, q[:, :1], v, LIMITS)
    with pytest.raises(ReferenceImplausible, match="shapes"):
        check_reference(t[:0], q[:0], v[:0], LIMITS)
    check_reference(t[:1], q[:1], v[:1], LIMITS)  # one point: held by the resampler, plausible
    # huge finite values overflow the finiteness sum but are named by their bound
    q2 = q.copy()
    q2[1, 0] = 1e308
    q2[2, 0] = 1e308
    with pytest.raises(ReferenceImplausible, match="hip position 1e\\+308 rad at point 1"):
        check_reference(t, q2, v, LIMITS)


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="position_min_rad"):
        ReferenceLimits((0.0, 0.0), (0.0, 1.0), (1.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="max_velocity_rad_s"):
        ReferenceLimits((0.0, 0.0), (1.0, 1.0), (float("nan"), 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="max_acceleration_rad_s2"):
        ReferenceLimits((0.0, 0.0), (1.0, 1.0), (1.0, 1.0), (1.0, -1.0))
    with pytest.raises(ValueError, match="min_point_spacing_s"):
        ReferenceLimits((0.0, 0.0), (1.0, 1.0), (1.0, 1.0), (1.0, 1.0), min_point_spacing_s=2.0)
    with pytest.raises(ValueError, match="2 values"):
        ReferenceLimits((0.0,), (1.0, 1.0), (1.0, 1.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="margin_rad"):
        ReferenceLimits.from_leg(margin_rad=-1.0)
