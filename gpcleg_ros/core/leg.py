"""Rigid-body model of the 2-DOF (hip, knee) leg: Eq. (1)-(13) of the paper, as corrected.

Link 1 (thigh) hangs from the hip; q1 is its angle from the downward vertical, flexion
positive. Link 2 (shank) hangs from the knee; q2 is its angle relative to the thigh, with
q2 = -(knee flexion) (docs/ARCHITECTURE.md). Sagittal plane, no ground contact.

    M(q) q'' + C(q, q') q' + g(q) + f(q') = tau                         Eq. (1)

Everything is written in terms of the nine lumped parameters phi of Eq. (7), so the same
functions serve the true plant (phi from :class:`LegParams`) and an identified model
(phi from a fit). The paper prints C (Eq. 3), g (Eq. 4) and the regressor (Eq. 8) garbled;
the forms here are the corrected ones of ``shared/docs/model-notes.md``:

    M  = [[phi1 + 2 phi2 c2, phi3 + phi2 c2], [phi3 + phi2 c2, phi3]]        Eq. (10)
    C  = [[h q2', h (q1' + q2')], [-h q1', 0]],  h = -phi2 s2                Eq. (3)/(11)
    g  = [phi4 s1 + phi5 s12, phi5 s12]                                      Eq. (12)
    f  = [phi6 q1' + phi8 sgn q1', phi7 q2' + phi9 sgn q2']                  Eq. (13)

with c2 = cos q2, s2 = sin q2, s1 = sin q1, s12 = sin(q1 + q2). This C is the Christoffel
form, so M' - 2C is skew-symmetric (energy balance holds). Only numpy and the standard library.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from gpcleg_ros.core.jit import kernel

#: Joint order everywhere (docs/ARCHITECTURE.md).
JOINTS: tuple[str, str] = ("hip", "knee")

#: Names of the nine lumped parameters of Eq. (7), in order (units in the name).
PHI_NAMES: tuple[str, ...] = (
    "phi1_inertia_kgm2",          # m1 lc1^2 + m2 l1^2 + m2 lc2^2 + I1 + I2
    "phi2_coupling_kgm2",         # l1 m2 lc2
    "phi3_shank_inertia_kgm2",    # m2 lc2^2 + I2
    "phi4_gravity_hip_Nm",        # g (lc1 m1 + m2 l1)
    "phi5_gravity_knee_Nm",       # g m2 lc2
    "phi6_viscous_hip_Nms",       # b1
    "phi7_viscous_knee_Nms",      # b2
    "phi8_coulomb_hip_Nm",        # fc1
    "phi9_coulomb_knee_Nm",       # fc2
)

#: Hard-stop joint ranges in MODEL angles, rad: [[hip_min, hip_max], [knee_min, knee_max]].
#: Normal adult passive range of motion, AAOS handbook values (American Academy of Orthopaedic
#: Surgeons, "Joint Motion: Method of Measuring and Recording", 1965; repeated in Greene &
#: Heckman, "The Clinical Measurement of Joint Motion", AAOS 1994): hip flexion 0-120 deg,
#: hip extension 0-30 deg; knee flexion 0-135 deg, knee hyperextension up to 10 deg.
#: Model angles: q1 = hip flexion -> [-30, +120] deg; q2 = -(knee flexion) -> [-135, +10] deg.
#: This contains the Fukuchi 2018 mean gait (hip -8.6..31.9 deg, knee flexion -0.6..62.2 deg)
#: and every subject curve of the shipped data set (hip -24..49 deg, knee flexion -8.9..75.8
#: deg; data/SOURCE.md notes the hyperextended knees).
JOINT_LIMITS_RAD: np.ndarray = np.deg2rad(np.array([[-30.0, 120.0], [-135.0, 10.0]]))
JOINT_LIMITS_RAD.setflags(write=False)


class LegParamsError(ValueError):
    """A leg parameter is not a finite number in its allowed range."""


@dataclass(frozen=True)
class LegParams:
    """Physical leg parameters, Table 1a of the paper (SI units).

    Every field can be overridden (``LegParams(m2_kg=4.1)`` or ``dataclasses.replace``): a
    patient or another prosthesis is just another parameter set.
    """

    l1_m: float = 0.40        # thigh length (hip to knee), m
    m1_kg: float = 6.0        # thigh mass, kg
    m2_kg: float = 3.5        # shank mass, kg
    lc1_m: float = 0.091      # hip to thigh centre of mass, m
    lc2_m: float = 0.048      # knee to shank centre of mass, m
    I1_kgm2: float = 0.5      # thigh inertia about its centre of mass, kg m^2
    I2_kgm2: float = 0.1      # shank inertia about its centre of mass, kg m^2
    b1_Nms: float = 0.6       # hip viscous friction, N m s/rad
    b2_Nms: float = 0.25      # knee viscous friction, N m s/rad
    fc1_Nm: float = 1.0       # hip Coulomb friction, N m
    fc2_Nm: float = 0.75      # knee Coulomb friction, N m
    g_mps2: float = 9.81      # gravity, m/s^2

    def __post_init__(self) -> None:
        # Masses, lengths, inertias and g must be > 0 (M must stay positive definite);
        # friction may be 0 (frictionless test cases) but not negative (it would add energy).
        strictly_positive = {"l1_m", "m1_kg", "m2_kg", "I1_kgm2", "I2_kgm2", "g_mps2"}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise LegParamsError(f"LegParams.{f.name} = {v!r}: must be a finite number")
            if f.name in strictly_positive and v <= 0.0:
                raise LegParamsError(f"LegParams.{f.name} = {v!r}: must be > 0")
            if v < 0.0:
                raise LegParamsError(f"LegParams.{f.name} = {v!r}: must be >= 0")

    def with_payload(self, mass_kg: float, distance_m: float) -> LegParams:
        """This leg with a point mass fixed to the shank (a heavy shoe, another socket, a
        load), ``distance_m`` from the knee along the shank axis (the line of lc2): the shank's
        mass, centre of mass and inertia about it combined by the parallel-axis theorem,

            m2' = m2 + mp,  lc2' = (m2 lc2 + mp d) / m2',
            I2' = I2 + m2 (lc2 - lc2')^2 + mp (d - lc2')^2.

        ``mass_kg`` 0 gives this leg unchanged. LegParamsError for a negative or non-finite
        mass or distance."""
        for name, v in (("mass_kg", mass_kg), ("distance_m", distance_m)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
                    or v < 0.0:
                raise LegParamsError(f"payload {name} = {v!r}: must be a finite number >= 0")
        if mass_kg == 0.0:
            return self
        m2 = self.m2_kg + mass_kg
        lc2 = (self.m2_kg * self.lc2_m + mass_kg * distance_m) / m2
        i2 = (self.I2_kgm2 + self.m2_kg * (self.lc2_m - lc2) ** 2
              + mass_kg * (distance_m - lc2) ** 2)
        return replace(self, m2_kg=m2, lc2_m=lc2, I2_kgm2=i2)

    def phi(self) -> np.ndarray:
        """The nine lumped parameters of Eq. (7), shape (9,), units as in :data:`PHI_NAMES`."""
        m1, m2, l1 = self.m1_kg, self.m2_kg, self.l1_m
        lc1, lc2, g = self.lc1_m, self.lc2_m, self.g_mps2
        return np.array([
            m1 * lc1**2 + m2 * l1**2 + m2 * lc2**2 + self.I1_kgm2 + self.I2_kgm2,
            l1 * m2 * lc2,
            m2 * lc2**2 + self.I2_kgm2,
            g * (lc1 * m1 + m2 * l1),
            g * m2 * lc2,
            self.b1_Nms,
            self.b2_Nms,
            self.fc1_Nm,
            self.fc2_Nm,
        ])


def _phi(phi: np.ndarray) -> np.ndarray:
    p = np.asarray(phi, dtype=float)
    if p.shape != (9,):
        raise ValueError(f"phi has shape {p.shape}: must be (9,) in the order of PHI_NAMES")
    return p


def _joint_array(name: str, x: np.ndarray) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise ValueError(f"{name} has shape {a.shape}: last axis must be the 2 joints (hip, knee)")
    return a


def mass_matrix(phi: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Inertia matrix M(q), Eq. (10), kg m^2. q (2,) or (n, 2) rad -> (2, 2) or (n, 2, 2)."""
    p = _phi(phi)
    q = _joint_array("q", q)
    c2 = np.cos(q[..., 1])
    m11 = p[0] + 2.0 * p[1] * c2
    m12 = p[2] + p[1] * c2
    m22 = np.broadcast_to(p[2], c2.shape)
    return np.stack([np.stack([m11, m12], -1), np.stack([m12, m22], -1)], -2)


def coriolis(phi: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Coriolis/centrifugal matrix C(q, q'), Eq. (3) corrected, N m s/rad. (2,)->(2,2), (n,2)->(n,2,2)."""
    p = _phi(phi)
    q = _joint_array("q", q)
    dq = _joint_array("dq", dq)
    h = -p[1] * np.sin(q[..., 1])
    dq1, dq2 = dq[..., 0], dq[..., 1]
    zero = np.zeros_like(h * dq1)
    return np.stack([np.stack([h * dq2, h * (dq1 + dq2)], -1),
                     np.stack([-h * dq1, zero], -1)], -2)


def gravity(phi: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Gravity torque g(q), Eq. (4) corrected / Eq. (12), N m. (2,)->(2,), (n,2)->(n,2)."""
    p = _phi(phi)
    q = _joint_array("q", q)
    s12 = np.sin(q[..., 0] + q[..., 1])
    return np.stack([p[3] * np.sin(q[..., 0]) + p[4] * s12, p[4] * s12], -1)


def friction(phi: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Joint friction f(q'), Eq. (5)/(13): viscous + Coulomb with sgn() (sgn 0 = 0), N m.

    This is the identification model. The plant does not integrate sgn() directly (it would
    chatter at zero velocity); it uses a stick-slip treatment, see core/plant.py.
    """
    p = _phi(phi)
    dq = _joint_array("dq", dq)
    return np.stack([p[5] * dq[..., 0] + p[7] * np.sign(dq[..., 0]),
                     p[6] * dq[..., 1] + p[8] * np.sign(dq[..., 1])], -1)


def regressor(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
    """Regressor Y(q, q', q'') with Y phi = M q'' + C q' + g + f exactly (notes' Eq. 8).

    Inputs in rad, rad/s, rad/s^2, shape (2,) -> (2, 9) or (n, 2) -> (n, 2, 9).
    """
    q = _joint_array("q", q)
    dq = _joint_array("dq", dq)
    ddq = _joint_array("ddq", ddq)
    q, dq, ddq = np.broadcast_arrays(q, dq, ddq)
    s1 = np.sin(q[..., 0])
    c2, s2 = np.cos(q[..., 1]), np.sin(q[..., 1])
    s12 = np.sin(q[..., 0] + q[..., 1])
    dq1, dq2 = dq[..., 0], dq[..., 1]
    a1, a2 = ddq[..., 0], ddq[..., 1]
    y = np.zeros(q.shape[:-1] + (2, 9))
    y[..., 0, 0] = a1
    y[..., 0, 1] = c2 * (2.0 * a1 + a2) - s2 * (2.0 * dq1 * dq2 + dq2**2)
    y[..., 0, 2] = a2
    y[..., 0, 3] = s1
    y[..., 0, 4] = s12
    y[..., 0, 5] = dq1
    y[..., 0, 7] = np.sign(dq1)
    y[..., 1, 1] = c2 * a1 + s2 * dq1**2
    y[..., 1, 2] = a1 + a2
    y[..., 1, 4] = s12
    y[..., 1, 6] = dq2
    y[..., 1, 8] = np.sign(dq2)
    return y


def inverse_dynamics(phi: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
    """Joint torque tau = M q'' + C q' + g + f (= Y phi), N m. (2,)->(2,), (n,2)->(n,2)."""
    return regressor(q, dq, ddq) @ _phi(phi)


@kernel
def inverse_dynamics_point(p: Sequence[float], q1: float, q2: float, dq1: float, dq2: float,
                           a1: float, a2: float) -> tuple[float, float]:
    """:func:`inverse_dynamics` for one state on plain floats (the controllers' hot path).

    ``p`` holds the nine phi. Same formula as :func:`regressor` times phi (tested equal);
    numpy's per-call overhead on (2,)-arrays would cost ten times more here.
    """
    c2, s2 = math.cos(q2), math.sin(q2)
    s12 = math.sin(q1 + q2)
    sg1 = 0.0 if dq1 == 0.0 else math.copysign(1.0, dq1)  # sgn(0) = 0, as numpy.sign
    sg2 = 0.0 if dq2 == 0.0 else math.copysign(1.0, dq2)
    tau1 = (p[0] * a1 + p[1] * (c2 * (2.0 * a1 + a2) - s2 * (2.0 * dq1 * dq2 + dq2 * dq2))
            + p[2] * a2 + p[3] * math.sin(q1) + p[4] * s12 + p[5] * dq1 + p[7] * sg1)
    tau2 = (p[1] * (c2 * a1 + s2 * dq1 * dq1) + p[2] * (a1 + a2) + p[4] * s12 + p[6] * dq2
            + p[8] * sg2)
    return tau1, tau2


@kernel
def feedforward_point(p: tuple[float, ...], a: float, b: float, c: float, j: int,
                        w: np.ndarray, dt_s: float) -> float:
    """core.gpc.feedforward_command on floats: ``p`` the nine phi, (a, b, c) the SISO model
    (kg m^2, N m s/rad, N m/rad), ``w`` (m >= 4, 2) rad at steps of ``dt_s`` s; N m.

    Here, beside the inverse dynamics it calls, not in core/gpc.py: a kernel calls only
    kernels of its own module (core/jit.py)."""
    h2 = 2.0 * dt_s
    w00, w01, w10, w11 = float(w[0, 0]), float(w[0, 1]), float(w[1, 0]), float(w[1, 1])
    w20, w21, w30, w31 = float(w[2, 0]), float(w[2, 1]), float(w[3, 0]), float(w[3, 1])
    # First derivative at samples 0..2 (one-sided second order at 0, central at 1 and 2).
    d00 = (-3.0 * w00 + 4.0 * w10 - w20) / h2
    d01 = (-3.0 * w01 + 4.0 * w11 - w21) / h2
    d10, d11 = (w20 - w00) / h2, (w21 - w01) / h2
    d20, d21 = (w30 - w10) / h2, (w31 - w11) / h2
    dd00 = (-3.0 * d00 + 4.0 * d10 - d20) / h2
    dd01 = (-3.0 * d01 + 4.0 * d11 - d21) / h2
    dd10, dd11 = (d20 - d00) / h2, (d21 - d01) / h2
    t0 = inverse_dynamics_point(p, w00, w01, d00, d01, dd00, dd01)
    t1 = inverse_dynamics_point(p, w10, w11, d10, d11, dd10, dd11)
    out = 0.0
    if j == 0:
        out += t0[0] - (a * dd00 + b * d00 + c * w00)
        out += t1[0] - (a * dd10 + b * d10 + c * w10)
    else:
        out += t0[1] - (a * dd01 + b * d01 + c * w01)
        out += t1[1] - (a * dd11 + b * d11 + c * w11)
    return 0.5 * out


def forward_dynamics(phi: np.ndarray, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Acceleration q'' = M^-1 (tau - C q' - g - f), rad/s^2, with f using sgn() as in Eq. (5).

    For analysis only (sgn() is ill-posed at zero velocity; the plant handles stick-slip).
    (2,)->(2,), (n,2)->(n,2).
    """
    q = _joint_array("q", q)
    dq = _joint_array("dq", dq)
    tau = _joint_array("tau", tau)
    rhs = tau - inverse_dynamics(phi, q, dq, np.zeros_like(dq))
    return np.linalg.solve(mass_matrix(phi, q), rhs[..., None])[..., 0]


def kinetic_energy(phi: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Link kinetic energy 0.5 q'^T M(q) q', J. (2,)->(), (n,2)->(n,)."""
    m = mass_matrix(phi, q)
    dq = _joint_array("dq", dq)
    return 0.5 * np.einsum("...i,...ij,...j->...", dq, m, dq)


def potential_energy(phi: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Gravity potential V(q) = -(phi4 cos q1 + phi5 cos(q1+q2)), J; g(q) = dV/dq. Zero offset arbitrary."""
    p = _phi(phi)
    q = _joint_array("q", q)
    return -(p[3] * np.cos(q[..., 0]) + p[4] * np.cos(q[..., 0] + q[..., 1]))
