"""GaitReference (Fourier-fit Fukuchi 2018 gait) and hermite_resample."""

from __future__ import annotations

import numpy as np
import pytest

from gpcleg_ros.core.gait import (
    DEFAULT_STRIDE_TIME_S,
    GaitDataError,
    GaitReference,
    HermiteSpline,
    hermite_resample,
)


@pytest.fixture(scope="module")
def mean_gait() -> GaitReference:
    return GaitReference()


def test_default_stride_time_is_bovi_2011():
    # Bovi et al. 2011: cadence 110 steps/min -> 2 * 60 / 110 = 1.09 s per stride.
    assert DEFAULT_STRIDE_TIME_S == pytest.approx(2 * 60 / 110, abs=0.005)
    assert GaitReference().stride_time_s == DEFAULT_STRIDE_TIME_S


def test_c2_continuous_across_stride_boundary(mean_gait):
    T = mean_gait.stride_time_s
    eps = 1e-9
    for k in (1, 2, 5):
        before = mean_gait.sample(k * T - eps)
        after = mean_gait.sample(k * T + eps)
        at0 = mean_gait.sample(0.0)
        for b, a, z in zip(before, after, at0):
            np.testing.assert_allclose(b, a, atol=1e-6)
            np.testing.assert_allclose(a, z, atol=1e-6)
    # Periodic everywhere, including negative time.
    t = np.linspace(-3.0, 3.0, 77)
    for x, y in zip(mean_gait.sample(t), mean_gait.sample(t + 3 * T)):
        np.testing.assert_allclose(x, y, atol=1e-9)


def test_derivatives_are_analytic(mean_gait):
    # Central differences of q and dq match dq and ddq (catches a wrong chain-rule factor).
    t = np.linspace(0.0, 2.2, 300)
    h = 1e-5
    q_p, dq_p, _ = mean_gait.sample(t + h)
    q_m, dq_m, _ = mean_gait.sample(t - h)
    _, dq, ddq = mean_gait.sample(t)
    np.testing.assert_allclose((q_p - q_m) / (2 * h), dq, atol=1e-5)
    np.testing.assert_allclose((dq_p - dq_m) / (2 * h), ddq, atol=1e-3)


def test_fit_error_vs_data_points(mean_gait):
    # Stated bound for the 10-harmonic fit of the mean curve: RMS < 0.15 deg, max < 0.5 deg per
    # joint (measured 0.06/0.13 RMS, 0.21/0.42 max; the max sits at the 0/100 % closure).
    assert mean_gait.data_q_rad.shape == (101, 2)
    q, _, _ = mean_gait.sample(mean_gait.data_percent / 100.0 * mean_gait.stride_time_s)
    err_deg = np.rad2deg(np.abs(q - mean_gait.data_q_rad))
    assert np.sqrt(np.mean(err_deg**2, axis=0)).max() < 0.15
    assert err_deg.max() < 0.5
    np.testing.assert_allclose(np.rad2deg(mean_gait.fit_max_abs_rad), err_deg.max(axis=0), rtol=1e-9)
    # More harmonics fit at least as well (weighted LS on nested bases).
    assert np.all(GaitReference(n_harmonics=20).fit_rms_rad <= mean_gait.fit_rms_rad + 1e-12)


def test_mean_curve_landmarks_and_sign_convention(mean_gait):
    # Landmarks from data/SOURCE.md (Fukuchi 2018 mean curve). Knee flexion is positive in the
    # data, so the model's q2 = -(knee flexion) is negative at the swing peak.
    T = mean_gait.stride_time_s
    t = np.linspace(0.0, T, 10001)
    q, _, _ = mean_gait.sample(t)
    hip_deg, knee_flex_deg = np.rad2deg(q[:, 0]), -np.rad2deg(q[:, 1])
    assert hip_deg[0] == pytest.approx(30.7, abs=0.5)
    i = np.argmax(knee_flex_deg)
    assert knee_flex_deg[i] == pytest.approx(62.2, abs=0.3)
    assert 100 * t[i] / T == pytest.approx(74, abs=1.5)
    i = np.argmin(hip_deg)
    assert hip_deg[i] == pytest.approx(-8.6, abs=0.3)
    assert 100 * t[i] / T == pytest.approx(54, abs=1.5)
    stance = t < 0.25 * T
    i = np.argmax(np.where(stance, knee_flex_deg, -np.inf))
    assert knee_flex_deg[i] == pytest.approx(15.7, abs=0.4)
    assert 100 * t[i] / T == pytest.approx(13, abs=1.5)
    # Peak speeds in model-notes.md (3.3 rad/s hip, 6.6 knee at 1.09 s).
    _, dq, _ = mean_gait.sample(t)
    np.testing.assert_allclose(np.abs(dq).max(axis=0), [3.3, 6.6], atol=0.1)


def test_stride_time_scaling(mean_gait):
    slow = GaitReference(stride_time_s=2 * DEFAULT_STRIDE_TIME_S)
    t = np.linspace(0.0, 1.0, 50)
    q1, dq1, ddq1 = mean_gait.sample(t)
    q2, dq2, ddq2 = slow.sample(2 * t)
    np.testing.assert_allclose(q2, q1, atol=1e-12)
    np.testing.assert_allclose(dq2, dq1 / 2, atol=1e-12)
    np.testing.assert_allclose(ddq2, ddq1 / 4, atol=1e-10)


def test_subject_selection_and_errors():
    subjects = GaitReference.subjects()
    assert len(subjects) == 42 and subjects[0] == "WBDS01" and subjects[-1] == "WBDS42"
    g = GaitReference(subject="WBDS01", side="R")
    # First row of WBDS01 R in the CSV: hip 36.2345 deg, knee 0.273205 deg.
    np.testing.assert_allclose(np.rad2deg(g.data_q_rad[0]), [36.2345, -0.273205], atol=1e-9)
    left = GaitReference(subject="WBDS01", side="L")
    assert not np.allclose(left.data_q_rad, g.data_q_rad)
    # Subject 29 L never goes below 15 deg knee flexion (SOURCE.md caveat).
    assert np.rad2deg(-GaitReference(subject="WBDS29", side="L").data_q_rad[:, 1]).min() > 15
    with pytest.raises(GaitDataError, match="WBDS99"):
        GaitReference(subject="WBDS99")
    with pytest.raises(GaitDataError, match="side"):
        GaitReference(subject="WBDS01", side="X")
    with pytest.raises(ValueError, match="stride_time_s"):
        GaitReference(stride_time_s=0.0)
    with pytest.raises(ValueError, match="n_harmonics"):
        GaitReference(n_harmonics=50)


def test_preview_shape_and_values(mean_gait):
    p = mean_gait.preview(0.3, 22, 0.01)
    assert p.shape == (22, 2)
    np.testing.assert_allclose(p, mean_gait.sample(0.3 + 0.01 * np.arange(1, 23))[0])
    with pytest.raises(ValueError, match="n="):
        mean_gait.preview(0.0, 0, 0.01)


def test_phase_offset_and_ramp():
    T = DEFAULT_STRIDE_TIME_S
    base = GaitReference()
    shifted = GaitReference(start_time_s=2.0, phase_offset=0.25)
    t = np.linspace(0, 3, 40)
    np.testing.assert_allclose(shifted.sample(t)[0], base.sample(t - 2.0 + 0.25 * T)[0], atol=1e-12)
    ramp = GaitReference(start_time_s=1.0, ramp_time_s=2.0)
    q, dq, ddq = ramp.sample(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(q, 0.0, atol=1e-15)
    np.testing.assert_allclose(dq, 0.0, atol=1e-15)
    np.testing.assert_allclose(ddq, 0.0, atol=1e-15)
    t = np.linspace(3.0, 5.0, 30)  # after the ramp: pure gait
    for a, b in zip(ramp.sample(t), base.sample(t - 1.0)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    # Inside the ramp the derivatives are still consistent (C2 blend).
    tt = np.linspace(0.9, 3.1, 400)
    h = 1e-6
    _, dq, ddq = ramp.sample(tt)
    np.testing.assert_allclose((ramp.sample(tt + h)[0] - ramp.sample(tt - h)[0]) / (2 * h), dq, atol=1e-5)
    np.testing.assert_allclose((ramp.sample(tt + h)[1] - ramp.sample(tt - h)[1]) / (2 * h), ddq, atol=1e-3)


def test_hermite_resample_exact_on_cubics():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(4, 2))  # q_j(t) = c0 + c1 t + c2 t^2 + c3 t^3

    def cubic(t):
        return c[0] + np.outer(t, c[1]) + np.outer(t**2, c[2]) + np.outer(t**3, c[3])

    def dcubic(t):
        return c[1] + 2 * np.outer(t, c[2]) + 3 * np.outer(t**2, c[3])

    tp = np.sort(rng.uniform(0.0, 2.0, 9))  # uneven spacing
    tq = np.linspace(tp[0], tp[-1], 123)
    q, held = hermite_resample(tp, cubic(tp), dcubic(tp), tq)
    assert q.shape == (123, 2) and held.shape == (123,) and not held.any()
    np.testing.assert_allclose(q, cubic(tq), atol=1e-12)
    # Passes through the points.
    np.testing.assert_allclose(hermite_resample(tp, cubic(tp), dcubic(tp), tp)[0], cubic(tp), atol=1e-13)


def test_hermite_spline_is_exact_at_its_points_and_holds_the_ends_bit_for_bit():
    """At every point time the interpolation returns that point's positions exactly, and
    before / after the points the first / last positions themselves (not a cubic evaluated
    at s = 1, which is the end position only to rounding): random points, 200 draws."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        m = int(rng.integers(2, 12))
        tp = np.cumsum(rng.uniform(0.001, 0.05, m)) + rng.uniform(-5.0, 5.0)
        qp, dqp = rng.normal(0.0, 1.0, (m, 2)), rng.normal(0.0, 5.0, (m, 2))
        spline = HermiteSpline(tp, qp, dqp)
        q, held = spline(tp)
        np.testing.assert_array_equal(q, qp)
        assert not held.any()
        q, held = spline(np.array([tp[0] - 1.0, tp[-1] + 1e-9, tp[-1] + 10.0]))
        np.testing.assert_array_equal(q, qp[[0, -1, -1]])
        assert held.all()


def test_hermite_resample_holds_outside_and_validates():
    tp = np.array([1.0, 2.0, 3.0])
    qp = np.array([[0.0, 1.0], [1.0, 2.0], [4.0, 3.0]])
    dqp = np.ones((3, 2))
    q, held = hermite_resample(tp, qp, dqp, np.array([0.0, 1.0, 2.5, 3.0, 9.0]))
    np.testing.assert_array_equal(held, [True, False, False, False, True])
    np.testing.assert_allclose(q[0], qp[0])
    np.testing.assert_allclose(q[-1], qp[-1])
    q1, held1 = hermite_resample(tp[:1], qp[:1], dqp[:1], 5.0)
    np.testing.assert_allclose(q1, qp[:1])
    assert held1.all()
    with pytest.raises(ValueError, match="increasing"):
        hermite_resample(np.array([0.0, 0.0]), qp[:2], dqp[:2], 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        hermite_resample(tp, qp * np.nan, dqp, 0.0)
    with pytest.raises(ValueError, match="q_points"):
        hermite_resample(tp, qp[:2], dqp, 0.0)


def test_hermite_resample_of_gait_points_tracks_the_gait(mean_gait):
    # How the controllers use it: points every 20 ms from /gait_reference, resampled at 10 ms.
    tp = np.arange(0.0, 1.2, 0.02)
    q, dq, _ = mean_gait.sample(tp)
    tq = np.arange(0.0, 1.18, 0.01)
    out, held = hermite_resample(tp, q, dq, tq)
    assert not held.any()
    assert np.rad2deg(np.abs(out - mean_gait.sample(tq)[0])).max() < 0.05
