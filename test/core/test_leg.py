"""Leg model: Eq. (7) parameters, corrected M, C, g, f and regressor, joint limits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gpcleg_ros.core.leg import (
    JOINT_LIMITS_RAD, JOINTS, PHI_NAMES, LegParams, LegParamsError, coriolis, forward_dynamics,
    friction, gravity, inverse_dynamics, kinetic_energy, mass_matrix, potential_energy, regressor,
)

#: shared/docs/model-notes.md: Table 1a -> Eq. (7), the paper's Table 2 "real value" column.
NOTES_PHI = [1.2178, 0.0672, 0.1081, 19.0903, 1.6481, 0.6, 0.25, 1.0, 0.75]

PHI = LegParams().phi()


def _random_states(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 2))
    dq = rng.uniform(-8.0, 8.0, (n, 2))
    ddq = rng.uniform(-150.0, 150.0, (n, 2))
    return q, dq, ddq


def _closed_form_torque(p: LegParams, q, dq, ddq) -> np.ndarray:
    """Lagrangian of the two-link pendulum written from the physical parameters (not phi)."""
    m1, m2, l1, lc1, lc2, i1, i2, g = (p.m1_kg, p.m2_kg, p.l1_m, p.lc1_m, p.lc2_m, p.I1_kgm2,
                                       p.I2_kgm2, p.g_mps2)
    q1, q2 = q
    w1, w2 = dq
    a1, a2 = ddq
    c2, s2 = np.cos(q2), np.sin(q2)
    m11 = m1 * lc1**2 + i1 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    m22 = m2 * lc2**2 + i2
    hh = m2 * l1 * lc2 * s2
    tau1 = m11 * a1 + m12 * a2 - hh * (2 * w1 * w2 + w2**2) \
        + (m1 * lc1 + m2 * l1) * g * np.sin(q1) + m2 * lc2 * g * np.sin(q1 + q2) \
        + p.b1_Nms * w1 + p.fc1_Nm * np.sign(w1)
    tau2 = m12 * a1 + m22 * a2 + hh * w1**2 + m2 * lc2 * g * np.sin(q1 + q2) \
        + p.b2_Nms * w2 + p.fc2_Nm * np.sign(w2)
    return np.array([tau1, tau2])


def test_phi_matches_notes_table2_real_values() -> None:
    assert PHI.shape == (9,)
    np.testing.assert_allclose(PHI, NOTES_PHI, atol=0.5e-4, rtol=0)
    assert len(PHI_NAMES) == 9 and len(set(PHI_NAMES)) == 9
    assert JOINTS == ("hip", "knee")


def test_regressor_identity_on_random_states() -> None:
    q, dq, ddq = _random_states(500)
    y = regressor(q, dq, ddq)
    assert y.shape == (500, 2, 9)
    lhs = y @ PHI
    m = mass_matrix(PHI, q)
    c = coriolis(PHI, q, dq)
    rhs = (m @ ddq[..., None])[..., 0] + (c @ dq[..., None])[..., 0] + gravity(PHI, q) + friction(PHI, dq)
    np.testing.assert_allclose(lhs, rhs, atol=1e-12, rtol=0)      # |tau| up to ~240 N m here
    np.testing.assert_allclose(inverse_dynamics(PHI, q, dq, ddq), lhs, atol=1e-12, rtol=0)


def test_model_matches_independent_lagrangian_closed_form() -> None:
    # A leg other than Table 1a, so nothing is tuned to the default numbers.
    p = LegParams(l1_m=0.45, m1_kg=7.3, m2_kg=3.1, lc1_m=0.2, lc2_m=0.17, I1_kgm2=0.12,
                  I2_kgm2=0.05, b1_Nms=0.3, b2_Nms=0.1, fc1_Nm=0.4, fc2_Nm=0.2)
    phi = p.phi()
    q, dq, ddq = _random_states(200, seed=7)
    tau = inverse_dynamics(phi, q, dq, ddq)
    for k in range(len(q)):
        np.testing.assert_allclose(tau[k], _closed_form_torque(p, q[k], dq[k], ddq[k]),
                                   rtol=1e-12, atol=1e-11)


def test_single_state_shapes_and_vectorisation_agree() -> None:
    q, dq, ddq = _random_states(5, seed=3)
    yv = regressor(q, dq, ddq)
    for k in range(5):
        y1 = regressor(q[k], dq[k], ddq[k])
        assert y1.shape == (2, 9)
        np.testing.assert_array_equal(y1, yv[k])
        assert mass_matrix(PHI, q[k]).shape == (2, 2)
        assert coriolis(PHI, q[k], dq[k]).shape == (2, 2)
        assert gravity(PHI, q[k]).shape == (2,)
        assert inverse_dynamics(PHI, q[k], dq[k], ddq[k]).shape == (2,)


@settings(max_examples=200, deadline=None)
@given(st.floats(-10, 10), st.floats(-10, 10))
def test_mass_matrix_symmetric_positive_definite(q1: float, q2: float) -> None:
    m = mass_matrix(PHI, np.array([q1, q2]))
    assert m[0, 1] == m[1, 0]
    assert np.all(np.linalg.eigvalsh(m) > 0.0)


def test_coriolis_is_christoffel_form_mdot_minus_2c_skew() -> None:
    # d/dt M(q) along q' (numerically), then M' - 2C must be skew-symmetric (energy balance).
    q, dq, _ = _random_states(50, seed=11)
    eps = 1e-6
    mdot = (mass_matrix(PHI, q + eps * dq) - mass_matrix(PHI, q - eps * dq)) / (2 * eps)
    n = mdot - 2.0 * coriolis(PHI, q, dq)
    np.testing.assert_allclose(n, -np.swapaxes(n, -1, -2), atol=1e-7)


def test_gravity_is_gradient_of_potential() -> None:
    q, _, _ = _random_states(50, seed=5)
    eps = 1e-6
    grad = np.stack([(potential_energy(PHI, q + eps * e) - potential_energy(PHI, q - eps * e)) / (2 * eps)
                     for e in np.eye(2)], -1)
    np.testing.assert_allclose(grad, gravity(PHI, q), atol=1e-7)
    # kinetic energy is 0.5 q'^T M q' and positive for nonzero q'
    q, dq, _ = _random_states(20, seed=6)
    assert np.all(kinetic_energy(PHI, q, dq) > 0)


def test_forward_dynamics_inverts_inverse_dynamics() -> None:
    q, dq, ddq = _random_states(100, seed=9)
    tau = inverse_dynamics(PHI, q, dq, ddq)
    np.testing.assert_allclose(forward_dynamics(PHI, q, dq, tau), ddq, rtol=1e-10, atol=1e-9)


def test_friction_uses_sign_with_zero_at_rest() -> None:
    f = friction(PHI, np.array([[2.0, -3.0], [0.0, 0.0]]))
    np.testing.assert_allclose(f[0], [0.6 * 2 + 1.0, -0.25 * 3 - 0.75])
    np.testing.assert_array_equal(f[1], [0.0, 0.0])


def test_joint_limits_contain_gait_and_are_model_angles() -> None:
    lim = np.rad2deg(JOINT_LIMITS_RAD)
    assert lim.shape == (2, 2) and np.all(lim[:, 0] < lim[:, 1])
    assert not JOINT_LIMITS_RAD.flags.writeable
    # Fukuchi gait: hip -9..+31 deg flexion; knee 0..62 deg flexion -> q2 in [-62, 0] deg.
    assert lim[0, 0] <= -9 and lim[0, 1] >= 31
    assert lim[1, 0] <= -62 and lim[1, 1] >= 0
    # knee range in model angles: a large negative (flexion) side, a small hyperextension side
    assert lim[1, 0] < -90 and 0 < lim[1, 1] <= 15
    try:
        from gpcleg_ros.core.gait import GaitReference
    except ImportError:  # pragma: no cover - gait module owned by another engineer
        return
    q, _, _ = GaitReference().sample(np.linspace(0.0, 1.09, 400))
    assert np.all(q >= JOINT_LIMITS_RAD[:, 0]) and np.all(q <= JOINT_LIMITS_RAD[:, 1])


def test_leg_params_are_overridable_and_validated() -> None:
    patient = dataclasses.replace(LegParams(), m2_kg=4.2, lc2_m=0.2)
    assert patient.phi()[4] == pytest.approx(9.81 * 4.2 * 0.2)
    with pytest.raises(LegParamsError, match="m1_kg"):
        LegParams(m1_kg=-1.0)
    with pytest.raises(LegParamsError, match="fc2_Nm"):
        LegParams(fc2_Nm=float("nan"))
    assert LegParams(fc1_Nm=0.0, b1_Nms=0.0).phi()[5] == 0.0
    with pytest.raises(ValueError, match="phi"):
        mass_matrix(np.ones(8), np.zeros(2))


def test_inverse_dynamics_point_equals_vector_form() -> None:
    from gpcleg_ros.core.leg import LegParams, inverse_dynamics, inverse_dynamics_point

    rng = np.random.default_rng(7)
    phi = LegParams().phi()
    for _ in range(50):
        q, dq, ddq = rng.normal(size=(3, 2))
        got = inverse_dynamics_point(tuple(phi), *q, *dq, *ddq)
        np.testing.assert_allclose(got, inverse_dynamics(phi, q, dq, ddq), rtol=1e-12, atol=1e-12)


def test_a_payload_combines_into_the_shank_by_the_parallel_axis_theorem() -> None:
    """LegParams.with_payload: mass, centre of mass and inertia of shank + point mass; the
    phi it gives equal the two bodies' contributions added (g m lc and m lc^2 + I about the
    knee are additive); 0 kg is the same leg; a negative mass is refused by name."""
    from gpcleg_ros.core.leg import LegParams, LegParamsError
    leg = LegParams()
    mp, d = 1.2, 0.35
    heavy = leg.with_payload(mp, d)
    assert heavy.m2_kg == pytest.approx(leg.m2_kg + mp)
    assert heavy.m2_kg * heavy.lc2_m == pytest.approx(leg.m2_kg * leg.lc2_m + mp * d)
    # about the knee: I2 + m2 lc2^2 is additive
    assert heavy.I2_kgm2 + heavy.m2_kg * heavy.lc2_m ** 2 == pytest.approx(
        leg.I2_kgm2 + leg.m2_kg * leg.lc2_m ** 2 + mp * d ** 2)
    p, ph = leg.phi(), heavy.phi()
    assert ph[4] == pytest.approx(p[4] + leg.g_mps2 * mp * d)              # g m2 lc2
    assert ph[2] == pytest.approx(p[2] + mp * d ** 2)                      # m2 lc2^2 + I2
    assert ph[1] == pytest.approx(p[1] + leg.l1_m * mp * d)                # l1 m2 lc2
    assert leg.with_payload(0.0, 0.3) is leg
    with pytest.raises(LegParamsError, match="payload mass_kg = -1"):
        leg.with_payload(-1.0, 0.3)
