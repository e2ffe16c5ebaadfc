"""Excitation signals for identifying the leg: the paper's torques and a better trajectory.

* :func:`paper_excitation`: the open-loop joint torques of the paper's Eqs. (30)-(31). The
  paper's own identification from them is poor (model-notes.md: phi3 off by 73 %, phi6 by
  51 %, phi7 by 174 %); kept to reproduce the paper.
* :func:`fourier_trajectory`: a periodic band-limited Fourier-series joint trajectory in the
  form of Swevers, Ganseman, Tukel, De Schutter & Van Brussel (1997), "Optimal robot excitation
  and identification", IEEE Trans. Robotics and Automation 13(5):730-740:

      q_i(t) = q_i0 + sum_{l=1..N} [a_il / (w_f l) sin(w_f l t) - b_il / (w_f l) cos(w_f l t)]

  Position, velocity and acceleration are analytic. The identification experiment tracks it
  with a feedback loop on the plant and records measured angles and efforts (see
  :func:`run_excitation`, :data:`DEFAULT_PLAN`). Periodic, so whole periods can be averaged,
  and the spectrum holds only the N harmonics of 1/T (band-limited: a low-pass above N/T
  leaves it untouched).

Default design (:data:`DEFAULT_TRAJECTORY`, T = 4 s, N = 8 harmonics, 0.25..2 Hz): the 32
coefficients were chosen offline by numerical optimisation (L-BFGS-B then Nelder-Mead from
random starts, on the Table 1a leg) minimising the largest relative standard deviation of the
9 phi that a unit torque noise would give (A-optimality on the regressor scaled by the nominal
phi) plus a small weight on log cond(Y^T Y), subject to:

* joint ranges hip -15..+35 deg and knee flexion 10..55 deg (q2 = -55..-10 deg), inside the
  brief's -20..+40 deg / 5..60 deg and far inside leg.JOINT_LIMITS_RAD;
* speeds <= 3 / 6 rad/s and accelerations <= 30 / 80 rad/s^2 (hip / knee), near the gait's own
  peaks (3.3 / 6.6 rad/s, 35 / 116 rad/s^2, model-notes.md);
* inverse-dynamics torque <= 30 / 8 N m, below the gait's 37 / 9 N m peaks (model-notes.md),
  so an actuator that can walk can run the experiment;
* |q''| >= 5 / 25 rad/s^2 at every velocity reversal. A joint reversing with
  |M q''| < 2 fc sticks (stick-slip: at q' = 0 the friction holds it until the drive torque
  exceeds fc), and sticking is friction the model's fc sgn(q') does not describe. Knee:
  2 fc2 / (phi3 + rotor) = 1.5 / 0.116 = 13 rad/s^2; hip: 2 / 1.29 = 1.6 rad/s^2; with margin.

Result, sampled at 100 Hz over one period: every velocity reverses 12 (hip) / 14 (knee) times
(Coulomb phi8, phi9), peak accelerations 19 / 58 rad/s^2 (inertias phi1..phi3), q2 sweeps 45
deg (phi2's cos q2 / sin q2 terms), peak torque 30 / 7.9 N m. cond(Y^T Y) = 2.1e4 and
cond(diag(phi) Y^T Y diag(phi)) = 1.6e3 (:func:`regressor_condition_number`). The unscaled
number depends on units: the paper's torques (Eqs. 30-31) give 7.6e3 on the leg, because tiny
accelerations make the inertia columns as small as the unit sgn columns, but their scaled
number is 4.1e4 and every parameter is less precise, by 1.1x (phi8) to 38x (phi3; phi2 and
phi7 about 25x) (test_excitation.py). The PD-tracked motion on the plant gives
cond(Y^T Y) = 3.9e4 (test_identification.py). q(0) = q0 but q'(0) != 0: an
:class:`ExperimentPlan` fades it in from rest. :data:`DEFAULT_PLAN` runs it, then each joint
alone for stage 2 (:func:`single_joint_trajectory`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gpcleg_ros.core.gait import smoothstep5
from gpcleg_ros.core.leg import regressor
from gpcleg_ros.core.pid import PidController, PidParams
from gpcleg_ros.core.plant import LegPlant


def paper_excitation(t_s: float | np.ndarray) -> np.ndarray:
    """Open-loop joint torques of the paper's Eqs. (30)-(31), N m; (n, 2) for (n,) times in s.

        tau1 = 3.53 [(1 - e^{-0.8 t}) + sin(10.8 t) + 0.5 sin(24.6 t) + 0.25 sin(43.2 t)]
        tau2 = 0.81 [(1 - e^{-0.8 t}) + cos(2.2 t) + 0.405 cos(4.44 t) + 0.201 cos(8.88 t)]
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    ramp = 1.0 - np.exp(-0.8 * t)
    tau1 = 3.53 * (ramp + np.sin(10.8 * t) + 0.5 * np.sin(24.6 * t) + 0.25 * np.sin(43.2 * t))
    tau2 = 0.81 * (ramp + np.cos(2.2 * t) + 0.405 * np.cos(4.44 * t) + 0.201 * np.cos(8.88 * t))
    return np.column_stack([tau1, tau2])


class ExcitationError(ValueError):
    """Invalid excitation trajectory parameters (names the field, value and rule)."""


@dataclass(frozen=True)
class FourierTrajectory:
    """Coefficients of a Swevers-style Fourier-series joint trajectory (module docstring).

    Attributes:
        period_s: fundamental period T = 2 pi / w_f, s.
        q0_rad: (2,) offset, and the position at t = 0, model angles rad.
        a_rad_s: (2, N) sine coefficients of the VELOCITY, rad/s (joint, harmonic 1..N).
        b_rad_s: (2, N) cosine coefficients of the velocity, rad/s.
    """

    period_s: float
    q0_rad: tuple[float, float]
    a_rad_s: tuple[tuple[float, ...], tuple[float, ...]]
    b_rad_s: tuple[tuple[float, ...], tuple[float, ...]]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ExcitationError(f"FourierTrajectory.period_s = {self.period_s!r}: must be finite and > 0 s")
        try:
            a, b = np.asarray(self.a_rad_s, float), np.asarray(self.b_rad_s, float)
        except ValueError:  # ragged rows
            raise ExcitationError("FourierTrajectory a_rad_s / b_rad_s: must both be (2, N) "
                                  "numbers, N >= 1") from None
        if a.ndim != 2 or a.shape[0] != 2 or a.shape[1] < 1 or a.shape != b.shape:
            raise ExcitationError(f"FourierTrajectory a_rad_s {a.shape} / b_rad_s {b.shape}: "
                                  "must both be (2, N), N >= 1")
        q0 = np.asarray(self.q0_rad, float)
        if q0.shape != (2,) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))
                                    and np.all(np.isfinite(q0))):
            raise ExcitationError("FourierTrajectory: q0_rad must be (2,) and all values finite")

    @property
    def n_harmonics(self) -> int:
        """N, number of harmonics."""
        return len(self.a_rad_s[0])

    @property
    def bandwidth_hz(self) -> float:
        """Highest harmonic N / T, Hz."""
        return self.n_harmonics / self.period_s


#: Default identification trajectory (module docstring: design, constraints, conditioning).
DEFAULT_TRAJECTORY = FourierTrajectory(
    period_s=4.0,
    # centre of hip -15..35 deg and knee flexion 10..55 deg (q2 = -55..-10 deg)
    q0_rad=(math.radians(10.0), math.radians(-32.5)),
    a_rad_s=(
        (0.472963, -0.013961, -0.230755, 0.280582, -0.002406, 0.475948, 0.637948, 0.110227),
        (-0.009653, -0.034229, -0.212011, -0.238796, -0.283876, -0.743320, -1.610319, 2.635332),
    ),
    b_rad_s=(
        (0.086686, -0.536698, 0.388112, 0.638565, 0.391256, 0.130667, -0.112721, 0.416176),
        (0.031964, -0.024063, -0.112166, -0.068442, -0.152476, -0.281588, -1.085209, 2.036734),
    ),
)


def single_joint_trajectory(joint: str, trajectory: FourierTrajectory = DEFAULT_TRAJECTORY,
                            hold_rad: float = 0.0) -> FourierTrajectory:
    """``trajectory`` for one joint only; the other joint is held at ``hold_rad`` (rad).

    For stage 2 (one SISO model per joint): with both joints moving, each joint's SISO fit has
    to explain the other's inertial coupling (the knee's 50 rad/s^2 put ~9 N m on the hip) and
    comes out biased, even with negative damping. With the other joint held, the SISO model is
    the physics: hip with the knee straight (hold 0): a = phi1 + 2 phi2 + rotor, c = phi4 + phi5;
    knee with the thigh vertical: a = phi3 + rotor, c = phi5 (test_identification.py).
    """
    try:
        j = ("hip", "knee").index(joint)
    except ValueError:
        raise ExcitationError(f"joint = {joint!r}: must be 'hip' or 'knee'") from None
    if not math.isfinite(hold_rad):
        raise ExcitationError(f"hold_rad = {hold_rad!r}: must be finite")
    zero = (0.0,) * trajectory.n_harmonics
    q0 = list(trajectory.q0_rad)
    q0[1 - j] = float(hold_rad)
    pick = (lambda rows: (rows[0], zero)) if j == 0 else (lambda rows: (zero, rows[1]))
    return FourierTrajectory(trajectory.period_s, (q0[0], q0[1]), pick(trajectory.a_rad_s),
                             pick(trajectory.b_rad_s))


def fourier_trajectory(t_s: float | np.ndarray, trajectory: FourierTrajectory = DEFAULT_TRAJECTORY
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trajectory and its analytic derivatives at times t_s (s, scalar or (n,)).

    Returns:
        q (n, 2) rad, dq (n, 2) rad/s, ddq (n, 2) rad/s^2 (model angles, joints hip, knee);
        periodic with ``trajectory.period_s``.
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    a = np.asarray(trajectory.a_rad_s, float)  # (2, N)
    b = np.asarray(trajectory.b_rad_s, float)
    wl = 2.0 * np.pi / trajectory.period_s * np.arange(1, a.shape[1] + 1)  # (N,) rad/s
    s, c = np.sin(np.outer(t, wl)), np.cos(np.outer(t, wl))
    # The constant sum_l b_il / (w_f l) makes q(0) = q0 (Swevers' offset convention).
    q = np.asarray(trajectory.q0_rad) + (s @ (a / wl).T) - (c @ (b / wl).T) + (b / wl).sum(axis=1)
    dq = c @ a.T + s @ b.T
    ddq = -(s * wl) @ a.T + (c * wl) @ b.T
    return q, dq, ddq


def regressor_condition_number(q: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
                               scale: np.ndarray | None = None) -> float:
    """cond(Y^T Y) of the stacked 2n x 9 regressor (leg.regressor) along (q, dq, ddq) (n, 2).

    ``scale`` (9,) multiplies the columns first (e.g. nominal phi: the conditioning of the
    relative parameter errors). Returns inf for a rank-deficient regressor.
    """
    y = regressor(q, dq, ddq).reshape(-1, 9)
    if scale is not None:
        y = y * np.asarray(scale, float)
    sv = np.linalg.svd(y, compute_uv=False)
    return math.inf if sv[-1] <= 0.0 else float((sv[0] / sv[-1]) ** 2)


#: PD gains of the tracking loop (hip, knee): kp N m/rad, kd N m s/rad, derivative filter N 1/s.
#: Closed-loop natural frequency about 18 / 29 rad/s with damping ratio ~0.45 on the Table 1a
#: leg plus the default rotors (hip 1.29, knee 0.116 kg m^2 at the joint): w_n = sqrt(kp/J),
#: zeta = kd / (2 J w_n). At 10 ms, w_n Ts <= 0.3 and N Ts = 0.5 (< 2, the forward-Euler
#: filter's stability bound, pid.py). No gravity compensation: the model is what the
#: experiment is to find. The loop need not track exactly (the identification uses the measured
#: motion); it must keep the motion inside the design ranges: with these gains the tracked
#: motion spans hip -16..37 deg, knee flexion 7..58 deg (knee kp = 50 overshot to 4..60 deg).
DEFAULT_TRACKING_GAINS: dict[str, tuple[float, float, float]] = {
    "hip": (400.0, 20.0, 50.0),
    "knee": (100.0, 3.0, 50.0),
}


@dataclass(frozen=True)
class ExcitationRecord:
    """What an identification experiment records; joint arrays (n, 2), order (hip, knee).

    Sample k: the measurement at ``t_s[k]`` and the command computed from it (held over
    ``[t_k, t_k + dt]``), i.e. the lockstep graph's ``/joint_states`` and command topics.
    """

    t_s: np.ndarray
    q_ref_rad: np.ndarray
    q_meas_rad: np.ndarray
    effort_meas_Nm: np.ndarray
    command_Nm: np.ndarray
    saturated: np.ndarray
    at_limit: np.ndarray


def tracking_controllers(sample_time_s: float,
                         gains: dict[str, tuple[float, float, float]] = DEFAULT_TRACKING_GAINS
                         ) -> tuple[PidController, PidController]:
    """PD (the project's PidController with ki = 0) per joint for tracking the trajectory."""
    return tuple(PidController(PidParams(sample_time_s=sample_time_s, kp=kp, ki=0.0, kd=kd,
                                         n_filter=n))
                 for kp, kd, n in (gains["hip"], gains["knee"]))


@dataclass(frozen=True)
class ExperimentSegment:
    """One part of an identification experiment: ``trajectory`` for ``duration_s`` seconds.

    ``excites``: "both" (stage 1), "hip" or "knee" (stage 2 of that joint, the other held).
    """

    excites: str
    trajectory: FourierTrajectory
    duration_s: float


@dataclass(frozen=True)
class ExperimentPlan:
    """Segments run back to back; each fades in from the previous one over ``blend_s``.

    Reference in segment i at experiment time t (tau = t - start_i, s = smoothstep5(tau/blend)):
    ``prev(t) + s (traj_i(tau) - prev(t))``, prev = segment i-1's trajectory continued (for the
    first segment: rest at its q0). Every piece is smooth and s, s', s'' vanish at tau = 0, so
    the reference is C2 across every junction, and it starts at rest: the leg can start from
    rest at ``segments[0].trajectory.q0_rad``.
    """

    segments: tuple[ExperimentSegment, ...]
    blend_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.segments:
            raise ExcitationError("ExperimentPlan.segments: must hold at least one segment")
        if not (math.isfinite(self.blend_s) and self.blend_s >= 0.0):
            raise ExcitationError(f"ExperimentPlan.blend_s = {self.blend_s!r}: must be finite and >= 0 s")
        for i, seg in enumerate(self.segments):
            if seg.excites not in ("both", "hip", "knee"):
                raise ExcitationError(f"ExperimentPlan.segments[{i}].excites = {seg.excites!r}: "
                                      "must be 'both', 'hip' or 'knee'")
            if not (math.isfinite(seg.duration_s) and seg.duration_s > self.blend_s):
                raise ExcitationError(f"ExperimentPlan.segments[{i}].duration_s = {seg.duration_s!r}: "
                                      f"must be finite and > blend_s = {self.blend_s!r} s")

    @classmethod
    def single(cls, trajectory: FourierTrajectory, duration_s: float, excites: str = "both",
               blend_s: float = 1.0) -> ExperimentPlan:
        """One segment, faded in from rest at the trajectory's q0."""
        return cls((ExperimentSegment(excites, trajectory, duration_s),), blend_s)

    @property
    def duration_s(self) -> float:
        """Total duration, s."""
        return float(sum(seg.duration_s for seg in self.segments))

    def starts_s(self) -> np.ndarray:
        """(k,) start time of each segment, s."""
        return np.concatenate([[0.0], np.cumsum([seg.duration_s for seg in self.segments])[:-1]])

    def window(self, excites: str, skip_blend: bool = False) -> tuple[float, float] | None:
        """[start, end) of the first segment that excites ``excites``, s; None if there is none.

        ``skip_blend``: start after the fade-in (while fading, the previous segment's motion is
        still in the reference: for stage 2, the other joint is not yet held).
        """
        for start, seg in zip(self.starts_s(), self.segments):
            if seg.excites == excites:
                return (float(start) + (self.blend_s if skip_blend else 0.0),
                        float(start) + seg.duration_s)
        return None

    def reference(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, dq, ddq (n, 2) of the plan at experiment times t_s (s); the last segment continues
        after the end, rest at the first q0 before 0."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        starts = self.starts_s()
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        q, dq, ddq = (np.zeros((t.size, 2)) for _ in range(3))
        for i, seg in enumerate(self.segments):
            m = idx == i
            if not m.any():
                continue
            tau = t[m] - starts[i]
            new = fourier_trajectory(tau, seg.trajectory)
            if i == 0:
                q0 = np.asarray(seg.trajectory.q0_rad)
                prev = (np.broadcast_to(q0, new[0].shape), np.zeros_like(new[0]), np.zeros_like(new[0]))
                tau = np.maximum(tau, 0.0)  # before t = 0: at rest
            else:
                prev = fourier_trajectory(t[m] - starts[i - 1], self.segments[i - 1].trajectory)
            if self.blend_s > 0.0:
                sb, dsb, ddsb = (v[:, None] for v in smoothstep5(tau / self.blend_s))
                dsb, ddsb = dsb / self.blend_s, ddsb / self.blend_s**2
            else:
                sb, dsb, ddsb = np.ones((tau.size, 1)), np.zeros((tau.size, 1)), np.zeros((tau.size, 1))
            e, de, dde = (n - p for n, p in zip(new, prev))
            q[m] = prev[0] + sb * e
            dq[m] = prev[1] + dsb * e + sb * de
            ddq[m] = prev[2] + ddsb * e + 2.0 * dsb * de + sb * dde
        return q, dq, ddq


#: The default identification experiment, 47 s: both joints (stage 1, five 4 s periods after
#: the 1 s fade-in), then each joint alone with the other held at 0 rad (stage 2, three periods
#: each).
DEFAULT_PLAN = ExperimentPlan((
    ExperimentSegment("both", DEFAULT_TRAJECTORY, 21.0),
    ExperimentSegment("hip", single_joint_trajectory("hip"), 13.0),
    ExperimentSegment("knee", single_joint_trajectory("knee"), 13.0),
))


def run_excitation(plant: LegPlant, plan: ExperimentPlan | float = DEFAULT_PLAN,
                   gains: dict[str, tuple[float, float, float]] = DEFAULT_TRACKING_GAINS,
                   lost: np.ndarray | None = None) -> ExcitationRecord:
    """Track ``plan.reference`` with PD loops on ``plant`` (torque mode) for the whole plan.

    ``plan`` may also be a duration in s: DEFAULT_TRAJECTORY alone (stage 1 only), faded in
    over 1 s. The plant is reset to rest at the first segment's q0 at time 0. Same sample
    semantics as the lockstep graph (core/closed_loop.py): measure at t_k, command from that
    measurement, integrate [t_k, t_k + dt] with it held.

    ``lost`` (n,) bool: the samples a real-time run loses to the machine's stalls. There the
    PD loops do not run, the plant holds the last command (as LegPlantNode does), and the
    record leaves the sample out: what the identifier receives on a machine that stalls.
    """
    if not isinstance(plan, ExperimentPlan):
        plan = ExperimentPlan.single(DEFAULT_TRAJECTORY, float(plan))
    dt = plant.dt_s
    n = int(round(plan.duration_s / dt))
    t = np.arange(n) * dt
    q_ref, _, _ = plan.reference(t)
    plant.reset(plan.segments[0].trajectory.q0_rad, (0.0, 0.0), 0.0)
    ctl = tracking_controllers(dt, gains)
    for j, c in enumerate(ctl):
        c.reset(float(q_ref[0, j]))
    q_m = np.zeros((n, 2))
    e_m = np.zeros((n, 2))
    u = np.zeros((n, 2))
    sat = np.zeros((n, 2), dtype=bool)
    lim = np.zeros((n, 2), dtype=bool)
    if lost is not None:
        lost = np.asarray(lost, dtype=bool)
        if lost.shape != (n,):
            raise ExcitationError(f"lost has shape {lost.shape}: expected ({n},), one flag per "
                                  "sample of the plan")
        if lost[0]:
            raise ExcitationError("lost[0] is True: the run starts with a sample")
    for k in range(n):
        m = plant.measure()
        q_m[k], e_m[k] = m.q_rad, m.effort_Nm
        lim[k] = plant.state.at_limit
        if lost is not None and lost[k]:
            u[k] = u[k - 1]   # a stall: the plant holds the last command
        else:
            for j, c in enumerate(ctl):
                u[k, j] = c.step(float(m.q_rad[j]), q_ref[k:k + 1, j]).u
        st = plant.step(u[k])
        sat[k] = st.saturated
    if lost is not None:
        keep = ~lost
        return ExcitationRecord(t[keep], q_ref[keep], q_m[keep], e_m[keep], u[keep], sat[keep],
                                lim[keep])
    return ExcitationRecord(t, q_ref, q_m, e_m, u, sat, lim)
