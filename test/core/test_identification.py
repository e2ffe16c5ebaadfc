"""Identification: stage 1 (9 phi) on the simulated leg, stage 2 (SISO a, b, c), refusals."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gpcleg_ros.core.actuator import DEFAULT_MOTORS
from gpcleg_ros.core.excitation import DEFAULT_PLAN, ExperimentPlan, fourier_trajectory, run_excitation
from gpcleg_ros.core.gpc import discretize_zoh
from gpcleg_ros.core.identification import (
    IdentificationError,
    estimate_derivatives,
    identify_from_arrays,
    identify_stage1,
    identify_stage2,
    linearized_transfer_function,
)
from gpcleg_ros.core.leg import PHI_NAMES, LegParams, inverse_dynamics
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams
from gpcleg_ros.testing.stalls import stall_mask

PHI = LegParams().phi()
DT = 0.01
# Stage-1 part of the default plan: five 4 s periods of the default trajectory after its 1 s
# fade-in (the plan then moves each joint alone for stage 2).
BOTH_END_S = DEFAULT_PLAN.window("both")[1]
DURATION_S = BOTH_END_S


class _Both:
    """The "both joints" segment of a DEFAULT_PLAN record."""

    def __init__(self, rec):
        m = rec.t_s < BOTH_END_S
        self.full = rec
        self.t_s, self.q_meas_rad = rec.t_s[m], rec.q_meas_rad[m]
        self.effort_meas_Nm, self.command_Nm = rec.effort_meas_Nm[m], rec.command_Nm[m]


@pytest.fixture(scope="module")
def clean_record():
    """Default experiment (DEFAULT_PLAN) on the plant with exact sensors (10 ms, PD tracking)."""
    return _Both(run_excitation(LegPlant(sensors=SensorParams(enabled=False), dt_s=DT)))


@pytest.fixture(scope="module")
def noisy_record():
    """Same with the default sensors: AS5048A 14-bit quantisation (0.022 deg), 0.01 deg angle
    noise, ACS712 effort noise 0.057 / 0.019 N m (core/sensors.py)."""
    return _Both(run_excitation(LegPlant(sensors=SensorParams(), dt_s=DT, seed=11)))


def _rel_err(est, true):
    return (np.asarray(est) - true) / np.asarray(true)


# ------------------------------------------------------------------------------ stage 1
def test_stage1_recovers_phi_noise_free(clean_record):
    r = clean_record
    res = identify_stage1(r.t_s, r.q_meas_rad, r.effort_meas_Nm)
    err = _rel_err(res.phi, PHI)
    # measured: max 0.93 % (phi6)
    assert np.all(np.abs(err) < 0.02), dict(zip(PHI_NAMES, np.round(100 * err, 2)))
    assert res.phi.shape == res.phi_std.shape == (9,)
    assert res.residual_rms_Nm.shape == (2,) and np.all(res.residual_rms_Nm < 0.1)
    assert 1e4 < res.condition_number < 1e5  # 3.9e4 on the tracked motion
    assert np.all(res.independence > 0.3)
    assert res.n_samples == round(DURATION_S / DT) - 2 * 38  # 3 / 8 Hz = 0.375 s trimmed per end


def test_stage1_recovers_phi_with_sensor_noise(noisy_record):
    r = noisy_record
    res = identify_stage1(r.t_s, r.q_meas_rad, r.effort_meas_Nm)
    err = _rel_err(res.phi, PHI)
    # measured: max 1.5 % (seed 11), 2.6 % worst over seeds 1..5 and 11 (phi6)
    assert np.all(np.abs(err) < 0.05), dict(zip(PHI_NAMES, np.round(100 * err, 2)))
    assert np.all(res.phi_std > 0) and np.all(res.phi_std < 0.05 * PHI)


def test_half_sample_timing_matters(clean_record):
    # Ignoring that the effort of sample k belongs to the period ending at t_k biases the
    # viscous terms by tens of per cent at 10 ms (module docstring): the shift is needed.
    r = clean_record
    res = identify_stage1(r.t_s, r.q_meas_rad, r.effort_meas_Nm, effort_shift_samples=0.0)
    assert np.max(np.abs(_rel_err(res.phi, PHI))[5:7]) > 0.2


def test_stage1_exact_on_smooth_synthetic_data():
    # Torques from the leg model itself along the analytic trajectory: smooth inputs sampled
    # with the angles (shift 0), no stick-slip in the data except the modelled sgn().
    t = np.arange(0.0, 12.0, 0.005)
    q, dq, ddq = fourier_trajectory(t)
    tau = inverse_dynamics(PHI, q, dq, ddq)
    res = identify_stage1(t, q, tau, effort_shift_samples=0.0)
    assert np.all(np.abs(_rel_err(res.phi, PHI)) < 0.005)  # measured 0.12 %


def test_regularization_shrinks_and_is_reported(clean_record):
    r = clean_record
    plain = identify_stage1(r.t_s, r.q_meas_rad, r.effort_meas_Nm)
    reg = identify_stage1(r.t_s, r.q_meas_rad, r.effort_meas_Nm, regularization=1e4)
    assert np.linalg.norm(reg.phi) < np.linalg.norm(plain.phi)
    assert reg.regularization == 1e4 and reg.condition_regularized < plain.condition_regularized
    assert reg.condition_number == pytest.approx(plain.condition_number)
    with pytest.raises(IdentificationError, match="regularization"):
        identify_stage1(r.t_s, r.q_meas_rad, r.effort_meas_Nm, regularization=-1.0)


def test_stage1_refuses_bad_data(clean_record):
    r = clean_record
    t, q, e = r.t_s, r.q_meas_rad, r.effort_meas_Nm
    with pytest.raises(IdentificationError, match="too few samples"):
        identify_stage1(t[:150], q[:150], e[:150])
    bad = q.copy()
    bad[500, 1] = np.nan
    with pytest.raises(IdentificationError, match=r"q_rad .*non-finite.*sample 500"):
        identify_stage1(t, bad, e)
    bad = e.copy()
    bad[7, 0] = np.inf
    with pytest.raises(IdentificationError, match="effort_Nm .*non-finite"):
        identify_stage1(t, q, bad)
    with pytest.raises(IdentificationError, match="shape"):
        identify_stage1(t, q[:, :1], e)
    # Lost samples are not refused (test_realtime_records_*), but a record with no stretch long
    # enough for the filter is: 0.5 s kept of every 0.8 s (gaps of 0.3 s split it), each piece
    # named.
    chop = (np.arange(t.size) % 80) < 50
    with pytest.raises(IdentificationError, match=r"no usable segment.*segment 0\.000-0\.490 s"):
        identify_stage1(t[chop], q[chop], e[chop])
    with pytest.raises(IdentificationError, match="not strictly increasing"):
        identify_stage1(t[::-1], q, e)
    with pytest.raises(IdentificationError, match="condition number"):
        identify_stage1(t, q, e, max_condition=1e3)


def test_stage1_refuses_unexcited_parameters():
    t = np.arange(0.0, 10.0, DT)
    # Leg at rest: nothing moves.
    q = np.tile([0.1, -0.5], (t.size, 1))
    tau = inverse_dynamics(PHI, q, np.zeros_like(q), np.zeros_like(q))
    with pytest.raises(IdentificationError, match="not excited"):
        identify_stage1(t, q, tau, effort_shift_samples=0.0)
    # Only the hip moves, the knee stays locked: the knee's viscous term is not excited.
    q, dq, ddq = fourier_trajectory(t)
    q[:, 1], dq[:, 1], ddq[:, 1] = -0.5, 0.0, 0.0
    tau = inverse_dynamics(PHI, q, dq, ddq)
    with pytest.raises(IdentificationError, match="phi7_viscous_knee_Nms is not excited"):
        identify_stage1(t, q, tau, effort_shift_samples=0.0)


# ------------------------------------------------------------------------------ stage 2
A, B, C = 0.9, 1.5, 18.0  # a SISO joint: a q'' + b q' + c sin q = u


def _u_multisine(t):
    return 6.0 * np.sin(2.1 * t) + 4.0 * np.sin(7.3 * t + 1.0) + 3.0 * np.cos(13.0 * t)


def _siso_zoh(u_samples, dt, n_sub=20):
    """RK4 at dt/n_sub with u held over each period (what a sampled controller applies)."""
    f = lambda x, u: np.array([x[1], (u - B * x[1] - C * np.sin(x[0])) / A])  # noqa: E731
    x, h, out = np.zeros(2), dt / n_sub, np.zeros(u_samples.size)
    for k, u in enumerate(u_samples):
        out[k] = x[0]
        for _ in range(n_sub):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


def test_stage2_exact_on_siso_model_smooth_input():
    t = np.arange(0.0, 20.0, DT)
    sol = solve_ivp(lambda tt, x: [x[1], (_u_multisine(tt) - B * x[1] - C * np.sin(x[0])) / A],
                    (0.0, t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-11, atol=1e-12, method="DOP853")
    m = identify_stage2(t, sol.y[0], _u_multisine(t), "hip", command_shift_samples=0.0)
    np.testing.assert_allclose(m.as_array(), [A, B, C], rtol=1e-4)
    assert m.joint == "hip" and m.residual_rms_Nm < 1e-3 and m.std.shape == (3,)


def test_stage2_exact_on_siso_model_zoh_input():
    t = np.arange(0.0, 20.0, DT)
    u = _u_multisine(t)
    q = _siso_zoh(u, DT)
    m = identify_stage2(t, q, u, "knee")  # default: command held over the next period
    np.testing.assert_allclose(m.as_array(), [A, B, C], rtol=1e-3)
    # Without the half-sample shift the damping is several per cent off.
    m0 = identify_stage2(t, q, u, "knee", command_shift_samples=0.0)
    assert abs(m0.damping_Nms - B) / B > 0.02


def test_stage2_refusals():
    t = np.arange(0.0, 10.0, DT)
    # Constant input, joint at its equilibrium: q'' and q' are never excited.
    u = np.full(t.size, 3.0)
    q = np.full(t.size, np.arcsin(3.0 / C))
    with pytest.raises(IdentificationError, match="hip.inertia_kgm2 is not excited"):
        identify_stage2(t, q, u, "hip")
    u = _u_multisine(t)
    q = _siso_zoh(u, DT)
    with pytest.raises(IdentificationError, match="too few samples"):
        identify_stage2(t[:120], q[:120], u[:120], "hip")
    qn = q.copy()
    qn[3] = np.nan
    with pytest.raises(IdentificationError, match="non-finite"):
        identify_stage2(t, qn, u, "hip")
    with pytest.raises(IdentificationError, match="joint"):
        identify_stage2(t, q, u, "ankle")
    with pytest.raises(IdentificationError, match="shape"):
        identify_stage2(t, q[:-1], u, "hip")


def test_stage2_on_the_plant_single_joint_segments(noisy_record):
    # DEFAULT_PLAN moves one joint at a time after the stage-1 segment, the other held at 0 by
    # its PD: the SISO model is then the physics (excitation.single_joint_trajectory), with the
    # command (motor side) as input.
    hip_m, knee_m = DEFAULT_MOTORS
    r = noisy_record.full
    s1, (hip, knee) = identify_from_arrays(r.t_s, r.q_meas_rad, r.effort_meas_Nm, r.command_Nm,
                                           plan=DEFAULT_PLAN)
    # Stage 1 from the plan's "both" segment: the same as on that segment alone.
    alone = identify_stage1(noisy_record.t_s, noisy_record.q_meas_rad, noisy_record.effort_meas_Nm)
    np.testing.assert_allclose(s1.phi, alone.phi)
    # hip, knee straight: a = phi1 + 2 phi2 + rotor, c = phi4 + phi5
    assert hip.inertia_kgm2 == pytest.approx(PHI[0] + 2 * PHI[1] + hip_m.reflected_inertia_kgm2, rel=0.05)
    assert hip.stiffness_Nm == pytest.approx(PHI[3] + PHI[4], rel=0.02)
    # knee, thigh near vertical (the hip PD lets it swing a few deg): a = phi3 + rotor, c = phi5
    assert knee.inertia_kgm2 == pytest.approx(PHI[2] + knee_m.reflected_inertia_kgm2, rel=0.12)
    assert knee.stiffness_Nm == pytest.approx(PHI[4], rel=0.12)
    # The SISO damping also absorbs the Coulomb friction: above the viscous part.
    assert hip.damping_Nms > PHI[5] + hip_m.reflected_damping_Nms
    assert knee.damping_Nms > PHI[6] + knee_m.reflected_damping_Nms
    # Each joint's fit uses its own segment after the fade-in: 13 s - 1 s - 2 x 0.375 s trimmed.
    assert hip.n_samples == knee.n_samples == 1200 - 76


def test_plan_single_segment_is_stage1_only():
    # A one-segment plan has no single-joint segments: stage 2 falls back to the whole record.
    plan = ExperimentPlan.single(DEFAULT_PLAN.segments[0].trajectory, 9.0)
    assert plan.window("hip") is None and plan.window("both") == (0.0, 9.0)


def test_stage2_refuses_coupled_record_as_non_physical(clean_record):
    # With both joints moving, the hip's SISO fit must explain the knee's coupling torque and
    # comes out with negative damping: refused, not published.
    r = clean_record
    with pytest.raises(IdentificationError, match="hip.*damping_Nms .*negative"):
        identify_from_arrays(r.t_s, r.q_meas_rad, r.effort_meas_Nm, r.command_Nm)


def test_transfer_function_and_controller_model():
    t = np.arange(0.0, 20.0, DT)
    u = _u_multisine(t)
    m = identify_stage2(t, _siso_zoh(u, DT), u, "hip")
    num, den = linearized_transfer_function(m)
    np.testing.assert_allclose(num, [1.0])
    np.testing.assert_allclose(den, m.as_array())
    num2, den2 = m.transfer_function()
    np.testing.assert_allclose(den2, den)
    siso = m.siso_model().validate()
    assert siso.as_array() == pytest.approx(m.as_array())
    # DC gain of the discretised model equals 1/c.
    d = discretize_zoh(siso, DT)
    assert np.sum(d.b) / np.sum(d.a) == pytest.approx(1.0 / m.stiffness_Nm, rel=1e-9)


# ------------------------------------------------------------------------------ filtering
def test_estimate_derivatives_accuracy_and_shift():
    t = np.arange(0.0, 10.0, DT)
    w = 2 * np.pi * 1.5
    q = np.column_stack([np.sin(w * t), 0.5 * np.cos(2 * w * t)])
    f = estimate_derivatives(t, q, q, input_shifts_samples=(0.5,))
    tt = f.t_s
    np.testing.assert_allclose(f.dq_rad_s[:, 0], w * np.cos(w * tt), atol=1e-4 * w)
    np.testing.assert_allclose(f.ddq_rad_s2[:, 1], -0.5 * (2 * w) ** 2 * np.cos(2 * w * tt),
                               atol=1e-3 * (2 * w) ** 2)
    # The input, lagging by half a sample, is read half a sample later.
    np.testing.assert_allclose(f.inputs[0][:, 0], np.sin(w * (tt + 0.5 * DT)), atol=1e-5)
    assert f.trim == 38 and tt.size == t.size - 76
    with pytest.raises(IdentificationError, match="cutoff_hz"):
        estimate_derivatives(t, q, cutoff_hz=45.0)
    with pytest.raises(IdentificationError, match="filter_order"):
        estimate_derivatives(t, q, filter_order=0)


@pytest.mark.parametrize("jitter", [0.0, 0.004, 0.03])
def test_realtime_records_identify_within_5_percent_of_the_lockstep_result(noisy_record,
                                                                           jitter) -> None:
    """Issue 11: a real-time record (12 % of the samples lost in stalls, the plant holding the
    command meanwhile; stamps exact, jittered by 0.4 % of a period, or by 3 %: then off the
    grid and interpolated) gives every phi and every stage-2 coefficient within 5 % of the
    lockstep record's; the piece after the 0.3 s stall, too short for the filter before the
    stage-1 window ends, is skipped and named; the filled samples are counted."""
    rec = noisy_record.full
    s1, models = identify_from_arrays(rec.t_s, rec.q_meas_rad, rec.effort_meas_Nm,
                                      rec.command_Nm, plan=DEFAULT_PLAN)
    rt = run_excitation(LegPlant(sensors=SensorParams(), dt_s=DT, seed=11),
                        lost=stall_mask(rec.t_s.size, DT, 3, ((20.0, 0.3),)))
    t, q, e, u = rt.t_s, rt.q_meas_rad, rt.effort_meas_Nm, rt.command_Nm
    t = t + jitter * DT * np.random.default_rng(4).uniform(-1.0, 1.0, t.size)
    s1r, mr = identify_from_arrays(t, q, e, u, plan=DEFAULT_PLAN)
    np.testing.assert_allclose(s1r.phi, s1.phi, rtol=0.05)
    for a, b in zip(mr, models):
        np.testing.assert_allclose(a.as_array(), b.as_array(), rtol=0.05)
    assert s1r.filled_samples > 100 and s1r.n_samples < s1.n_samples
    assert len(s1r.skipped) == 1, s1r.skipped
    span = re.search(r"segment (\d+\.\d+)-(\d+\.\d+) s \(70 samples\) skipped: too few",
                     s1r.skipped[0])
    assert span and abs(float(span[1]) - 20.30) < 0.01 and abs(float(span[2]) - 20.99) < 0.01
    assert s1.skipped == () and s1.filled_samples == 0


def test_uniform_grid_keeps_measured_samples_and_fills_gaps_as_documented() -> None:
    """to_uniform_grid: measured samples stay as they are, a short gap is filled (PCHIP: close
    to the smooth curve and without overshoot; the held series repeats its last sample), a
    long one splits."""
    from gpcleg_ros.core.identification import to_uniform_grid
    t = np.arange(100) * 0.01
    keep = np.ones(100, dtype=bool)
    keep[10:13] = False      # 30 ms: filled
    keep[50:80] = False      # 0.3 s: a split
    x = 0.5 + t - 2.0 * t ** 2 + t ** 3
    segs = to_uniform_grid(t[keep], (x[keep],), (x[keep],))
    assert [(round(s.span_s[0], 6), round(s.span_s[1], 6)) for s in segs] == [(0.0, 0.49),
                                                                            (0.8, 0.99)]
    first = segs[0]
    np.testing.assert_allclose(first.t_s, t[:50], atol=1e-12)
    assert first.measured.tolist() == keep[:50].tolist()
    np.testing.assert_array_equal(first.smooth[0][keep[:50]], x[:50][keep[:50]])
    np.testing.assert_allclose(first.smooth[0][10:13], x[10:13], atol=3e-4)
    assert np.all(np.diff(first.smooth[0][9:14]) > 0)  # x rises there: no overshoot
    np.testing.assert_array_equal(first.held[0][10:13], x[9])
    # a uniform record: one segment, the very arrays
    one = to_uniform_grid(t, (x,), ())
    assert len(one) == 1 and one[0].smooth[0] is not None and one[0].measured.all()
    np.testing.assert_array_equal(one[0].smooth[0], x)


def test_walking_identifies_both_stages_and_refuses_what_it_does_not_excite() -> None:
    """Issue 11, closed loop: the GPC+I tracking the gait at 100 Hz (sensor noise on) gives
    every phi within 5 % of the leg's, the rotors within 5 % (inertia) and 10 % (damping) of
    the motors' reflected values, and the stage-2 models in closed form. A record where the
    knee does not move (the hip-alone part of the excitation) is refused, naming what it
    cannot determine."""
    from dataclasses import replace as dc_replace

    from gpcleg_ros.core.actuator import DEFAULT_MOTORS
    from gpcleg_ros.core.closed_loop import simulate
    from gpcleg_ros.core.gait import GaitReference
    from gpcleg_ros.core.gpc import PAPER_GPC, GpcIController
    from gpcleg_ros.core.identification import identify_from_walking

    ctls = [GpcIController(PAPER_GPC[j][0], dc_replace(PAPER_GPC[j][1], u_min=-80.0,
                                                        u_max=80.0)) for j in ("hip", "knee")]
    gait = GaitReference()
    res = simulate(ctls, LegPlant(dt_s=DT, sensors=SensorParams(),
                                  q0_rad=gait.sample(np.array([0.0]))[0][0]), gait, 12.0)
    # As the identifier records it: state k (angles, effort) and the command answering it.
    # The loop's effort row k is the one after step k, i.e. of state k + 1.
    k0 = round(1.09 / DT)
    t, q = res.t_s[1:][k0:], res.q_meas_rad[1:][k0:]
    e, u = res.effort_Nm[:-1][k0:], res.command[1:][k0:]
    s1, models, rotors = identify_from_walking(t, q, e, u)
    np.testing.assert_allclose(s1.phi, PHI, rtol=0.05)
    assert s1.split_spread is not None and np.all(s1.split_spread < 0.05)
    for r, m in zip(rotors, DEFAULT_MOTORS):
        assert r.inertia_kgm2 == pytest.approx(m.reflected_inertia_kgm2, rel=0.05)
        assert r.damping_Nms == pytest.approx(m.reflected_damping_Nms, rel=0.1)
    p = s1.phi
    hip, knee = models
    assert (hip.inertia_kgm2, hip.damping_Nms, hip.stiffness_Nm) == pytest.approx(
        (p[0] + 2 * p[1] + rotors[0].inertia_kgm2, p[5] + rotors[0].damping_Nms, p[3] + p[4]))
    assert (knee.inertia_kgm2, knee.damping_Nms, knee.stiffness_Nm) == pytest.approx(
        (p[2] + rotors[1].inertia_kgm2, p[6] + rotors[1].damping_Nms, p[4]))
    # the knee held still: its parameters are not determined, and the error says which
    rec = run_excitation(LegPlant(sensors=SensorParams(), dt_s=DT, seed=11))
    a, b = DEFAULT_PLAN.window("hip", True)
    m = (rec.t_s >= a) & (rec.t_s < b)
    with pytest.raises(IdentificationError, match=r"walking: the data do not determine "
                       r"phi2_coupling_kgm2 \(\d+ %.*phi7_viscous_knee_Nms"):
        identify_from_walking(rec.t_s[m] - a, rec.q_meas_rad[m], rec.effort_meas_Nm[m],
                              rec.command_Nm[m])
