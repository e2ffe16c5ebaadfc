"""Periodic gait reference from the shipped Fukuchi et al. 2018 walking data.

The data (``gpcleg_ros/data/``, CC BY 4.0, see ``data/SOURCE.md``) give hip and knee flexion in
degrees at 0..100 % of the gait cycle (101 points). A controller needs a reference that is
smooth in time and periodic, with position, velocity and acceleration continuous across the
stride boundary (the data's 0 % and 100 % points differ slightly, e.g. mean hip 30.7 / 30.4
deg). So each joint is fitted with a truncated Fourier series in the stride phase by least
squares, and velocity and acceleration are the analytic derivatives of that series: C-infinity,
periodic by construction.

Model angles (docs/ARCHITECTURE.md): q1 = hip flexion, q2 = -(knee flexion), in rad.

Also here: :func:`hermite_resample`, the cubic Hermite interpolation that ros2_control's
joint_trajectory_controller applies between JointTrajectory points that carry positions and
velocities, used by the controllers to resample ``/gait_reference`` onto their own grid.
"""

from __future__ import annotations

import csv
import functools
import io
import math
from importlib import resources

import numpy as np

#: Stride time of an adult at natural walking speed, s. Bovi et al. 2011, Gait & Posture
#: 33:6-13: cadence 110 +- 9 steps/min, i.e. 2 steps * 60/110 s = 1.09 s per stride (data/SOURCE.md).
DEFAULT_STRIDE_TIME_S = 1.09

#: Harmonics of the default fit. 10 harmonics follow the mean curve to about 0.1 deg RMS
#: (tests bound it); the highest is 10/1.09 s = 9.2 Hz, well under any control rate used here.
DEFAULT_N_HARMONICS = 10

MEAN_FILE = "fukuchi2018_mean.csv"
SUBJECTS_FILE = "fukuchi2018_overground_comfortable.csv"
SIDES = ("R", "L")
#: 0..100 % of the gait cycle, one row per percent, in both files.
N_POINTS = 101


class GaitDataError(ValueError):
    """Raised for a bad gait request: unknown subject or side, bad stride time or harmonics."""


def _read_data_text(name: str) -> str:
    """Text of a shipped data file, located through importlib.resources (works installed)."""
    return resources.files("gpcleg_ros").joinpath("data", name).read_text(encoding="utf-8")


@functools.lru_cache(maxsize=1)
def _mean_curve_deg() -> np.ndarray:
    """Mean curve (101, 3): percent, hip flexion deg, knee flexion deg."""
    rows = list(csv.DictReader(io.StringIO(_read_data_text(MEAN_FILE))))
    out = np.array(
        [[float(r["gait_cycle_percent"]), float(r["hip_flexion_deg_mean"]),
          float(r["knee_flexion_deg_mean"])] for r in rows]
    )
    if out.shape != (N_POINTS, 3):
        raise GaitDataError(f"{MEAN_FILE}: expected {N_POINTS} rows, found {out.shape[0]}")
    return out


@functools.lru_cache(maxsize=1)
def _subject_curves_deg() -> dict[tuple[str, str], np.ndarray]:
    """Every subject-side curve, {(subject, side): (101, 3) percent, hip deg, knee deg}."""
    acc: dict[tuple[str, str], list[list[float]]] = {}
    for r in csv.DictReader(io.StringIO(_read_data_text(SUBJECTS_FILE))):
        acc.setdefault((r["subject"], r["side"]), []).append(
            [float(r["gait_cycle_percent"]), float(r["hip_flexion_deg"]),
             float(r["knee_flexion_deg"])]
        )
    curves = {}
    for key, rows in acc.items():
        arr = np.array(sorted(rows))
        if arr.shape != (N_POINTS, 3):
            raise GaitDataError(f"{SUBJECTS_FILE}: {key} has {arr.shape[0]} rows, expected {N_POINTS}")
        curves[key] = arr
    return curves


def _fourier_basis(phase: np.ndarray, n_harmonics: int) -> np.ndarray:
    """Basis [1, cos(2 pi k p), sin(2 pi k p)] (k = 1..N) at stride phases p; (n, 2N+1)."""
    k = np.arange(1, n_harmonics + 1)
    ang = 2.0 * np.pi * np.outer(phase, k)
    return np.hstack([np.ones((phase.size, 1)), np.cos(ang), np.sin(ang)])


def fit_fourier(phase: np.ndarray, values: np.ndarray, n_harmonics: int,
                weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted least-squares Fourier-series fit in the phase.

    Args:
        phase: (m,) phase in cycles (1.0 = one period).
        values: (m, j) samples of j signals.
        n_harmonics: N, number of harmonics.
        weights: (m,) non-negative sample weights, default all 1.

    Returns:
        (2N+1, j) coefficients in the order [a0, a1..aN (cos), b1..bN (sin)].
    """
    basis = _fourier_basis(np.asarray(phase, float), n_harmonics)
    w = np.ones(basis.shape[0]) if weights is None else np.sqrt(np.asarray(weights, float))
    coef, *_ = np.linalg.lstsq(basis * w[:, None], np.asarray(values, float) * w[:, None], rcond=None)
    return coef


def smoothstep5(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smoothstep s(x) = 10x^3 - 15x^4 + 6x^5 clipped to [0, 1], and ds/dx, d2s/dx2.

    Zero first and second derivatives at both ends, so a ramp built from it keeps the
    reference C2 where it starts and where it hands over to the gait.
    """
    x = np.clip(x, 0.0, 1.0)
    s = x**3 * (10.0 + x * (-15.0 + 6.0 * x))
    ds = 30.0 * x**2 * (1.0 - x) ** 2
    dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
    return s, ds, dds


def smoothstep(x: float | np.ndarray) -> float | np.ndarray:
    """The quintic smoothstep 10x^3 - 15x^4 + 6x^5 of x in [0, 1] (no clipping, no
    derivatives): the scalar form the nodes blend with each sample; written as they always
    computed it, so their numbers are unchanged (:func:`smoothstep5` groups it otherwise)."""
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


class GaitReference:
    """Smooth periodic hip/knee reference fitted to the Fukuchi 2018 data, model angles in rad.

    Args:
        stride_time_s: stride (gait cycle) duration T, s. Default 1.09 s (Bovi et al. 2011).
        subject: ``None`` for the mean curve over all 84 subject-sides, or a subject id such as
            ``"WBDS01"`` (see :meth:`subjects`).
        side: ``"R"`` or ``"L"``, used with ``subject``.
        n_harmonics: harmonics of the Fourier fit (1..49: 2N+1 unknowns from 100 distinct phases).
        start_time_s: time at which the stride phase is ``phase_offset``, s.
        phase_offset: stride phase (fraction of a cycle, 0 = foot strike) at ``start_time_s``.
        ramp_time_s: if > 0, the reference holds ``rest_rad`` until ``start_time_s`` and blends
            into the gait over this many seconds with a quintic smoothstep (C2 everywhere);
            0 (default) gives the pure periodic gait for all t.
        rest_rad: (2,) rest posture the ramp starts from, model angles rad (default hanging, 0).

    Raises:
        GaitDataError: unknown subject or side, non-positive stride time, bad harmonics.
    """

    def __init__(self, stride_time_s: float = DEFAULT_STRIDE_TIME_S, subject: str | None = None,
                 side: str = "R", n_harmonics: int = DEFAULT_N_HARMONICS, *,
                 start_time_s: float = 0.0, phase_offset: float = 0.0, ramp_time_s: float = 0.0,
                 rest_rad: tuple[float, float] | np.ndarray = (0.0, 0.0)) -> None:
        if not (math.isfinite(stride_time_s) and stride_time_s > 0.0):
            raise GaitDataError(f"stride_time_s={stride_time_s!r}: must be finite and > 0 s")
        if isinstance(n_harmonics, bool) or not isinstance(n_harmonics, (int, np.integer)) \
                or not 1 <= n_harmonics <= (N_POINTS - 1 - 1) // 2:
            raise GaitDataError(f"n_harmonics={n_harmonics!r}: must be an integer in 1..49 "
                                f"(2N+1 unknowns from {N_POINTS - 1} distinct phases)")
        for name, val in (("start_time_s", start_time_s), ("phase_offset", phase_offset)):
            if not math.isfinite(val):
                raise GaitDataError(f"{name}={val!r}: must be finite")
        if not (math.isfinite(ramp_time_s) and ramp_time_s >= 0.0):
            raise GaitDataError(f"ramp_time_s={ramp_time_s!r}: must be finite and >= 0 s")
        rest = np.asarray(rest_rad, dtype=float)
        if rest.shape != (2,) or not np.all(np.isfinite(rest)):
            raise GaitDataError(f"rest_rad={rest_rad!r}: must be 2 finite angles in rad")

        if subject is None:
            data = _mean_curve_deg()
            self.source = "mean of 84 subject-sides (Fukuchi et al. 2018)"
        else:
            if side not in SIDES:
                raise GaitDataError(f"side={side!r}: must be one of {SIDES}")
            curves = _subject_curves_deg()
            if (subject, side) not in curves:
                known = self.subjects()
                raise GaitDataError(
                    f"subject={subject!r}: not in the shipped data set; known subjects are "
                    f"{known[0]}..{known[-1]} ({len(known)} ids, e.g. 'WBDS01'), sides {SIDES}")
            data = curves[(subject, side)]
            self.source = f"{subject} {side} (Fukuchi et al. 2018)"

        self.stride_time_s = float(stride_time_s)
        self.subject = subject
        self.side = side
        self.n_harmonics = int(n_harmonics)
        self.start_time_s = float(start_time_s)
        self.phase_offset = float(phase_offset)
        self.ramp_time_s = float(ramp_time_s)
        self.rest_rad = rest

        #: (101,) gait-cycle percent of the data points.
        self.data_percent = data[:, 0].copy()
        #: (101, 2) the data in model angles, rad: q1 = hip flexion, q2 = -(knee flexion).
        self.data_q_rad = np.deg2rad(np.column_stack([data[:, 1], -data[:, 2]]))
        # 0 % and 100 % are the same instant of a periodic gait (successive foot strikes), so
        # each gets half weight (trapezoidal rule over the closed cycle): the fit passes
        # between them instead of favouring the start.
        weights = np.ones(N_POINTS)
        weights[[0, -1]] = 0.5
        #: (2N+1, 2) Fourier coefficients [a0, a1..aN, b1..bN] per joint, rad.
        self.coefficients = fit_fourier(self.data_percent / 100.0, self.data_q_rad,
                                        self.n_harmonics, weights)
        resid = _fourier_basis(self.data_percent / 100.0, self.n_harmonics) @ self.coefficients \
            - self.data_q_rad
        #: (2,) RMS and max |fit - data| over the 101 points, rad.
        self.fit_rms_rad = np.sqrt(np.mean(resid**2, axis=0))
        self.fit_max_abs_rad = np.max(np.abs(resid), axis=0)

    @staticmethod
    def subjects() -> list[str]:
        """Sorted subject ids in the shipped data set (each has sides ``R`` and ``L``)."""
        return sorted({s for s, _ in _subject_curves_deg()})

    def phase(self, t_s: float | np.ndarray) -> np.ndarray:
        """Stride phase in [0, 1) at times t_s (s); (n,)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return np.mod((t - self.start_time_s) / self.stride_time_s + self.phase_offset, 1.0)

    def _periodic(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The fitted series and its analytic time derivatives at times t; each (n, 2)."""
        n = self.n_harmonics
        k = np.arange(1, n + 1)
        w = 2.0 * np.pi * k / self.stride_time_s  # (N,) harmonic angular frequencies, rad/s
        ang = 2.0 * np.pi * np.outer(self.phase(t), k)
        c, s = np.cos(ang), np.sin(ang)
        a0, a, b = self.coefficients[0], self.coefficients[1:n + 1], self.coefficients[n + 1:]
        q = a0 + c @ a + s @ b
        dq = (s * -w) @ a + (c * w) @ b
        ddq = (c * -w**2) @ a + (s * -w**2) @ b
        return q, dq, ddq

    def sample(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference at times t_s (s, scalar or (n,)).

        Returns:
            q (n, 2) rad, dq (n, 2) rad/s, ddq (n, 2) rad/s^2; model angles, joints (hip, knee).
            A scalar time gives n = 1.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise GaitDataError(f"t_s: must be a finite scalar or 1-D array, got shape {t.shape}")
        q, dq, ddq = self._periodic(t)
        if self.ramp_time_s > 0.0:
            # q = rest + s (gait - rest): s rises 0 -> 1 from start_time_s over ramp_time_s.
            x = (t - self.start_time_s) / self.ramp_time_s
            s, ds, dds = (v[:, None] for v in smoothstep5(x))
            ds, dds = ds / self.ramp_time_s, dds / self.ramp_time_s**2
            e = q - self.rest_rad
            q, dq, ddq = (self.rest_rad + s * e,
                          ds * e + s * dq,
                          dds * e + 2.0 * ds * dq + s * ddq)
        return q, dq, ddq

    def preview(self, t_s: float, n: int, dt_s: float) -> np.ndarray:
        """Future reference positions q(t+dt), ..., q(t+n dt); (n, 2) rad (GPC's w(t+j))."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise GaitDataError(f"n={n!r}: must be an integer >= 1")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise GaitDataError(f"dt_s={dt_s!r}: must be finite and > 0 s")
        return self.sample(t_s + dt_s * np.arange(1, n + 1))[0]


class HermiteSpline:
    """Cubic Hermite interpolation through trajectory points (positions and velocities).

    The same interpolation joint_trajectory_controller uses between points that carry positions
    and velocities: on [t_i, t_i+1] the unique cubic matching q and dq at both ends. Outside
    [t_points[0], t_points[-1]] the first / last position is held (no extrapolation). The
    points are validated and the interval polynomials computed once, so evaluating many small
    batches of query times costs little more than one large batch.

    Args:
        t_points: (m,) strictly increasing point times, s (m >= 1).
        q_points: (m, j) positions at the points (j joints; (m,) is treated as one joint).
        dq_points: (m, j) velocities at the points, same shape as q_points.

    Raises:
        ValueError: shapes disagree, non-finite values, or times not strictly increasing.
    """

    def __init__(self, t_points: np.ndarray, q_points: np.ndarray, dq_points: np.ndarray) -> None:
        t = np.asarray(t_points, dtype=float)
        q = np.asarray(q_points, dtype=float)
        dq = np.asarray(dq_points, dtype=float)
        if q.ndim == 1:
            q, dq = q[:, None], dq.reshape(-1, 1)
        if t.ndim != 1 or t.size < 1 or q.shape[0] != t.size or q.shape != dq.shape:
            raise ValueError(f"hermite_resample: t_points {t.shape}, q_points {q.shape}, "
                             f"dq_points {dq.shape}: need (m,), (m, j), (m, j) with m >= 1")
        for name, arr in (("t_points", t), ("q_points", q), ("dq_points", dq)):
            if not np.isfinite(arr).all():
                raise ValueError(f"hermite_resample: {name} contains non-finite values")
        h = np.diff(t)
        if (h <= 0.0).any():
            raise ValueError("hermite_resample: t_points must be strictly increasing")
        self.t = t
        self._q0 = q[:1]
        self._q_end = q[-1]
        self._h = h
        if t.size > 1:
            # Each interval's cubic in powers of s in [0, 1] (evaluated in Horner form):
            # q_i + s h dq_i + s^2 (3 dQ - 2 h dq_i - h dq_i+1) + s^3 (h dq_i + h dq_i+1 - 2 dQ),
            # dQ = q_i+1 - q_i.
            hd0 = h[:, None] * dq[:-1]
            hd1 = h[:, None] * dq[1:]
            dqq = q[1:] - q[:-1]
            self._coef = np.stack([q[:-1], hd0, 3.0 * dqq - 2.0 * hd0 - hd1,
                                   hd0 + hd1 - 2.0 * dqq], axis=1)   # (m-1, 4, j)

    def __call__(self, t_query: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q: (n, j) interpolated positions at the (n,) query times (s; a scalar is n = 1);
        held: (n,) bool, True where the query fell outside the points' time range and the end
        position was held instead."""
        t = self.t
        tq = np.atleast_1d(np.asarray(t_query, dtype=float))
        if not np.isfinite(tq).all():
            raise ValueError("hermite_resample: t_query contains non-finite values")
        held = (tq < t[0]) | (tq > t[-1])
        if t.size == 1:
            return np.repeat(self._q0, tq.size, axis=0), held
        tc = np.clip(tq, t[0], t[-1])
        i = np.searchsorted(t, tc, side="right") - 1
        np.clip(i, 0, t.size - 2, out=i)
        s = ((tc - t[i]) / self._h[i])[:, None]
        c = self._coef[i]                                            # (n, 4, j)
        q = c[:, 0] + s * (c[:, 1] + s * (c[:, 2] + s * c[:, 3]))
        # At and beyond the last point the cubic's value at s = 1 is the end position only to
        # rounding: hold the end position itself (bit for bit; s = 0 is exact by itself).
        end = tc >= t[-1]
        if end.any():
            q[end] = self._q_end
        return q, held


def hermite_resample(t_points: np.ndarray, q_points: np.ndarray, dq_points: np.ndarray,
                     t_query: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite interpolation of trajectory points onto query times (HermiteSpline).

    Args:
        t_points: (m,) strictly increasing point times, s (m >= 1).
        q_points: (m, j) positions at the points (j joints; (m,) is treated as one joint).
        dq_points: (m, j) velocities at the points, same shape as q_points.
        t_query: scalar or (n,) query times, s.

    Returns:
        q: (n, j) interpolated positions.
        held: (n,) bool, True where the query fell outside the points' time range and the end
            position was held instead.

    Raises:
        ValueError: shapes disagree, non-finite values, or times not strictly increasing.
    """
    return HermiteSpline(t_points, q_points, dq_points)(t_query)
