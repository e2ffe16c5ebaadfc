"""Two-stage identification of the leg from sampled angles, efforts and commands.

Stage 1 (paper Eqs. 7-9): the nine lumped parameters phi of the 2-DOF model from measured
angles q (n, 2) and the torque that reaches the links (the plant's effort, n, 2), by
regularised least squares on the regressor of :func:`gpcleg_ros.core.leg.regressor` (with
sgn(q') as printed):  phi = (Y^T Y + lambda I)^-1 Y^T tau   (Eq. 9).

Stage 2 (Eqs. 14-18): per joint, the SISO model  a q'' + b q' + c sin(q) = u  from the input
the controller commands (joint torque, N m) to the angle it measures. Field names, not
positions, carry the order ([a, b, c] = inertia, damping, stiffness; Eqs. 17 and 18 disagree).

Only angles are measured (no velocity or acceleration sensor). Derivatives come from a
zero-phase low-pass (Butterworth, run forwards and backwards: scipy.signal.sosfiltfilt) of the
angles followed by 5-point central differences; the effort / command go through the SAME
filter so that both sides of the regression equation see the same magnitude and (zero) phase
response (model-notes.md; the "parallel filtering" of robot identification practice). The
filter's start-up transients are trimmed from both ends. The regressor columns linear in
q', q'' are built from the filtered derivatives (which already carry the filter once, as the
effort does: filtering and differentiating commute); the Coulomb columns sgn(q') are not
smooth, so they are filtered explicitly, with each reversal placed between samples where the
velocity crosses zero (:func:`_area_sampled_sign`). Rows of a joint within ``reversal_guard_s`` of one of its velocity reversals are left out: there the
joint may stick (stick-slip; the plant models it, a real joint does it) and the friction is
not fc sgn(q').

Sample timing: a zero-order-hold command changes at the sample instants, so the acceleration
jumps there. The derivative of the smoothed angles at t_k is the mean of the accelerations just
before and after t_k, while LegPlant (like any sensor read at the end of a period) reports the
effort of the period that ENDED at t_k, and the command sample k acts over the period that
STARTS at t_k. So the effort is shifted by half a sample forwards and the command by half a
sample backwards before the regression (``effort_shift_samples`` / ``command_shift_samples``;
set 0 for inputs that are smooth functions sampled at the same instants as the angles). At
10 ms this is worth tens of per cent on the viscous terms (test_identification.py).

Real-time records: a plant on the wall clock loses samples (the machine stalls; the states of
the missed periods are never published) and a bag of it, or of another source, may carry
stamps that jitter. The stages take such records as they are (:func:`to_uniform_grid`): the
samples go onto the uniform grid of their period (as they are, when their stamps lie on it
within MAX_PERIOD_JITTER; else interpolated onto it), a gap up to MAX_FILL_GAP_S is filled
(angles and efforts by a monotone cubic, scipy's PCHIP, through the measured samples: no
overshoot next to the effort's jump when control resumes; the command held, as the plant holds
it) and the filled samples are left out of the fits, in stage 1 with the rows within
GAP_GUARD_CUTOFF_PERIODS / cutoff_hz of them; a longer gap splits the record into segments,
each filtered on its own. A segment too short for the filter is skipped and named in the
result (``skipped``); only if no segment is usable is the identification refused. A uniform record takes the same path as
before, with the same numbers.

Refusal: :class:`IdentificationError` (a ValueError) with a message naming the problem (too
few samples, non-finite or mis-shaped data, non-uniform sampling, a parameter whose regressor
column is not excited or not separable from the others, condition number above the limit).
No result is returned then.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.signal import butter, sosfiltfilt

from gpcleg_ros.core.gpc import SisoModel
from gpcleg_ros.core.leg import JOINTS, PHI_NAMES, regressor

if TYPE_CHECKING:  # type only: identification does not need the plant that excitation imports
    from gpcleg_ros.core.excitation import ExperimentPlan

#: Default low-pass cut-off, Hz: 4x the default excitation's 2 Hz band (excitation.py), where
#: the zero-phase 4th-order pair passes 1 - 1e-5 of the amplitude; the angle noise that the
#: second derivative amplifies by (2 pi f)^2 is removed above it. Chosen from a sweep over
#: 6/8/10 Hz on the default experiment (test_identification.py numbers): 8 Hz balances the
#: derivative noise (lower is better) against the spread of each friction step (higher).
DEFAULT_CUTOFF_HZ = 8.0
#: Butterworth order (run twice: effectively 8th order, zero phase).
DEFAULT_FILTER_ORDER = 4
#: Samples trimmed at each end = ceil(TRIM_CUTOFF_PERIODS / (cutoff dt)): the filter's impulse
#: response has decayed below 1e-3 of its peak after ~3 periods of the cut-off.
TRIM_CUTOFF_PERIODS = 3.0
#: Fewest samples left after trimming: ~10 per unknown in the stage-1 regression (18 rows each
#: for 9 unknowns); the excitation checks then decide whether they are informative.
DEFAULT_MIN_SAMPLES = 100
#: Largest accepted condition number of the matrix inverted in Eq. (9). cond(Y^T Y) = 1e6 is
#: cond(Y) = 1e3: a 0.1 % torque error (sensor noise is ~0.3 % of the hip's 20 N m) may move
#: the worst-determined parameter combination by 100 %. The default experiment gives 3.9e4.
DEFAULT_MAX_CONDITION = 1.0e6
#: Smallest accepted fraction of a regressor column that is independent of the other columns
#: (1/sqrt of its variance inflation factor). Below 1e-3 the parameter's estimate is set by
#: noise in the others' columns: it is "not excited".
DEFAULT_MIN_INDEPENDENCE = 1.0e-3
#: Sampling may jitter by at most this fraction of the mean period (the filter assumes uniform
#: samples; resample irregular data first).
MAX_PERIOD_JITTER = 0.01
#: Real-time records (see "Real-time records" in the module docstring): a gap in the samples up
#: to this long is filled by interpolation; a longer one splits the record into segments,
#: filtered apart and fitted together. 0.2 s is 40 % of the period of the default excitation's
#: highest frequency (2 Hz): a monotone cubic across it still follows the motion.
MAX_FILL_GAP_S = 0.2
#: Stage-1 rows closer than this many cut-off periods (1 / cutoff_hz) to a filled sample are
#: left out: the effort in a gap is interpolated, and the zero-phase low-pass spreads what the
#: interpolation got wrong over about +-1 / (2 cut-off). At the default 8 Hz: 62.5 ms. Stage 2
#: leaves out only the filled samples: its input, the command, is known in a gap (the plant
#: holds the last one). Chosen from simulated real-time records (test_identification.py,
#: bench/RESULTS.md session 7): 0.5 kept every phi within 3.7 %, 0.25 within 6.3 %.
GAP_GUARD_CUTOFF_PERIODS = 0.5
#: Half a sample: see "Sample timing" in the module docstring.
ZOH_EFFORT_SHIFT_SAMPLES = 0.5
ZOH_COMMAND_SHIFT_SAMPLES = -0.5

#: Rows of a joint closer than this to one of its velocity reversals are left out of stage 1.
#: Near q' = 0 the model's Coulomb term fc sgn(q') is not what the joint does (it sticks and
#: the friction takes any value in [-fc, fc]: stick-slip, as the plant and a real joint do),
#: and the low-pass spreads any such error over about +-1/(2 cut-off). 50 ms keeps 70 % (hip)
#: and 60 % (knee) of the default experiment's rows (a reversal every ~0.3 s per joint); chosen
#: from a sweep over 0..60 ms with the cut-off (0 ms: up to 3 % error on phi6 with noise).
DEFAULT_REVERSAL_GUARD_S = 0.05

STAGE2_NAMES = ("inertia_kgm2", "damping_Nms", "stiffness_Nm")
#: Regressor column of each joint's Coulomb term fc_j sgn(q'_j) (leg.regressor, row j).
_COULOMB_COLUMNS = (PHI_NAMES.index("phi8_coulomb_hip_Nm"), PHI_NAMES.index("phi9_coulomb_knee_Nm"))


class IdentificationError(ValueError):
    """The data cannot give a trustworthy model; the message names the problem."""


@dataclass(frozen=True)
class FilteredSignals:
    """Zero-phase filtered, trimmed signals on the common time base.

    t_s (m,) s; q_rad, dq_rad_s, ddq_rad_s2 (m, j); inputs: tuple of (m, j) filtered inputs in
    the order given; trim: samples removed at each end; dt_s: sample period, s;
    reversal_distance_s (m, j): time to the nearest sign change of dq, s (inf if none);
    sign_dq_filtered (m, j): sgn(dq) with sub-sample reversals, through the same filter.
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    dq_rad_s: np.ndarray
    ddq_rad_s2: np.ndarray
    inputs: tuple[np.ndarray, ...]
    trim: int
    dt_s: float
    reversal_distance_s: np.ndarray
    sign_dq_filtered: np.ndarray


def _motion_sign(dq: np.ndarray) -> np.ndarray:
    """sgn(dq), with speeds below 1e-9 rad/s counted as 0: at that level dq is the rounding
    noise of a joint at rest (the filtered derivative of a constant angle), not a direction."""
    return np.where(np.abs(dq) > 1e-9, np.sign(dq), 0.0)


def _area_sampled_sign(dq: np.ndarray) -> np.ndarray:
    """sgn(dq) averaged over each sample's interval [t_k - dt/2, t_k + dt/2]; (n, j).

    A reversal falls between two samples; plain sgn(dq_k) moves its step to the sample grid,
    a timing error of up to dt/2 that the low-pass turns into a residual bump of ~fc at every
    reversal. Locating the zero crossing by linear interpolation of dq and giving the sample
    whose interval holds it the interval's mean sign keeps the step's position to sub-sample
    accuracy (its centroid is exact), so the filtered column matches the filtered effort.
    """
    s = _motion_sign(dq)
    out = s.copy()
    k, j = np.nonzero(s[:-1] * s[1:] < 0.0)  # strict sign change between samples k and k+1
    theta = dq[k, j] / (dq[k, j] - dq[k + 1, j])  # crossing at t_k + theta dt, theta in (0, 1)
    early = theta < 0.5
    # crossing inside sample k's interval: it is s_k for 0.5 + theta of it, s_k+1 for the rest
    out[k[early], j[early]] = s[k[early], j[early]] * 2.0 * theta[early]
    # crossing inside sample k+1's interval: s_k for theta - 0.5 of it
    late = ~early
    out[k[late] + 1, j[late]] = s[k[late] + 1, j[late]] * (2.0 - 2.0 * theta[late])
    return out


def _reversal_distance(dq: np.ndarray, dt: float) -> np.ndarray:
    """Time from each sample to the nearest sign change of dq in its column, s; (n, j).

    Computed on the untrimmed series so reversals inside the trimmed edges count too.
    inf for a column whose sign never changes.
    """
    n = dq.shape[0]
    k = np.arange(n)
    out = np.full(dq.shape, np.inf)
    # The 5-point stencil leaves the first/last 2 samples at 0: skip them. A change to or from
    # 0 (rest) counts too: starting from rest is where a joint sticks.
    sign = _motion_sign(dq[2:n - 2])
    for j in range(dq.shape[1]):
        s = sign[:, j]
        c = np.flatnonzero(s[1:] != s[:-1]) + 2.5  # reversal between samples c-0.5 and c+0.5
        if c.size:
            i = np.clip(np.searchsorted(c, k), 1, c.size) - 1
            d = np.minimum(np.abs(k - c[i]), np.abs(k - c[np.minimum(i + 1, c.size - 1)]))
            out[:, j] = d * dt
    return out


@dataclass(frozen=True)
class Stage1Result:
    """Stage-1 estimate of the nine lumped parameters (order and units of leg.PHI_NAMES).

    phi (9,); phi_std (9,) = sqrt(diag(sigma^2 A^-1 Y^T Y A^-1)), A = Y^T Y + lambda I (the
    textbook sigma^2 (Y^T Y)^-1 for lambda = 0), sigma^2 = RSS / (2m - 9): it treats the
    residuals as white, which the low-pass makes them not, so read it as a lower bound.
    residual_rms_Nm (2,) per joint; condition_number = cond(Y^T Y); condition_regularized =
    cond(A); independence (9,): fraction of each column independent of the others (1 = orthogonal);
    n_samples: samples used after trimming (rows near reversals are then left out per joint);
    regularization: the lambda used.
    """

    phi: np.ndarray
    phi_std: np.ndarray
    residual_rms_Nm: np.ndarray
    condition_number: float
    n_samples: int
    condition_regularized: float
    independence: np.ndarray
    regularization: float
    #: Segments of a real-time record that could not be used, each with its reason.
    skipped: tuple[str, ...] = ()
    #: Grid samples filled by interpolation in the segments used (their rows are left out).
    filled_samples: int = 0
    #: (9,) |phi(first half) - phi(second half)| / |phi| of the record, when computed
    #: (identify_from_walking): an uncertainty that includes what the residuals' whiteness
    #: assumption in phi_std leaves out.
    split_spread: np.ndarray | None = None

    def as_dict(self) -> dict[str, float]:
        """{PHI_NAMES[i]: phi[i]}."""
        return {name: float(v) for name, v in zip(PHI_NAMES, self.phi)}


@dataclass(frozen=True)
class JointModel:
    """Stage-2 SISO model of one joint: a q'' + b q' + c sin(q) = u (Eq. 18).

    std (3,) in the order (a, b, c); residual_rms_Nm; condition_number = cond(Y^T Y) of the
    (m, 3) regressor [q'', q', sin q]; n_samples used after trimming.
    """

    joint: str
    inertia_kgm2: float
    damping_Nms: float
    stiffness_Nm: float
    std: np.ndarray
    residual_rms_Nm: float
    condition_number: float
    n_samples: int
    #: as in :class:`Stage1Result`
    skipped: tuple[str, ...] = ()
    filled_samples: int = 0

    def as_array(self) -> np.ndarray:
        """[a, b, c], shape (3,)."""
        return np.array([self.inertia_kgm2, self.damping_Nms, self.stiffness_Nm])

    def siso_model(self) -> SisoModel:
        """The same numbers as the controllers' :class:`gpcleg_ros.core.gpc.SisoModel`."""
        return SisoModel(self.inertia_kgm2, self.damping_Nms, self.stiffness_Nm)

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """Linearised (sin q ~ q) transfer function, see :func:`linearized_transfer_function`."""
        return linearized_transfer_function(self)


def linearized_transfer_function(model: JointModel | SisoModel) -> tuple[np.ndarray, np.ndarray]:
    """Q(s)/U(s) = 1 / (a s^2 + b s + c) as (num, den) polynomial coefficients in s,
    highest power first (scipy.signal convention): ([1.0], [a, b, c]); rad per N m."""
    return np.array([1.0]), np.array([model.inertia_kgm2, model.damping_Nms, model.stiffness_Nm])


# ---------------------------------------------------------------------------- validation
def _as_series(name: str, x: np.ndarray, n: int | None, cols: int | None) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise IdentificationError(f"{name} is not an array of numbers ({exc})") from None
    if cols is None:
        ok = a.ndim == 1
        want = "(n,)"
    else:
        ok = a.ndim == 2 and a.shape[1] == cols
        want = f"(n, {cols})"
    if not ok or (n is not None and a.shape[0] != n):
        raise IdentificationError(f"{name} has shape {a.shape}: must be {want}"
                                  + ("" if n is None else f" with n = {n} (the length of t_s)"))
    bad = ~np.isfinite(a)
    if bad.any():
        k = int(np.argwhere(bad)[0][0])
        row = a.reshape(a.shape[0], -1)[k].tolist()
        raise IdentificationError(f"{name} has {int(bad.sum())} non-finite values (first at sample "
                                  f"{k}, value {row}): all data must be finite")
    return a


def _sample_period(t: np.ndarray) -> float:
    d = np.diff(t)
    if np.any(d <= 0.0):
        k = int(np.argmax(d <= 0.0))
        raise IdentificationError(f"t_s is not strictly increasing (t_s[{k}] = {t[k]!r}, "
                                  f"t_s[{k + 1}] = {t[k + 1]!r})")
    dt = (t[-1] - t[0]) / (t.size - 1)
    jitter = float(np.max(np.abs(d - dt)) / dt)
    if jitter > MAX_PERIOD_JITTER:
        raise IdentificationError(f"t_s sampling is not uniform: period deviates by {100 * jitter:.2g} % "
                                  f"of its mean {dt:g} s (limit {100 * MAX_PERIOD_JITTER:g} %); "
                                  "resample to a uniform grid first")
    return float(dt)


def _trim_samples(cutoff_hz: float, dt: float, trim_s: float | None) -> int:
    if trim_s is None:
        return max(2, math.ceil(TRIM_CUTOFF_PERIODS / (cutoff_hz * dt) - 1e-9))
    if not (math.isfinite(trim_s) and trim_s >= 0.0):
        raise IdentificationError(f"trim_s = {trim_s!r}: must be finite and >= 0 s")
    # at least the 2 samples the 5-point stencil cannot reach
    return max(2, math.ceil(trim_s / dt - 1e-9))


# ---------------------------------------------------------------------------- real-time records
@dataclass(frozen=True)
class UniformSegment:
    """One stretch of a record on a uniform grid (:func:`to_uniform_grid`).

    t_s (m,) s at steps of dt_s; smooth: the angle-like series (m, j) (interpolated in gaps);
    held: the command-like series (m, j) (held in gaps); measured (m,) bool: False where a
    sample was filled; span_s: (first, last) time, s.
    """

    t_s: np.ndarray
    smooth: tuple[np.ndarray, ...]
    held: tuple[np.ndarray, ...]
    measured: np.ndarray
    dt_s: float

    @property
    def span_s(self) -> tuple[float, float]:
        return float(self.t_s[0]), float(self.t_s[-1])


def to_uniform_grid(t_s: np.ndarray, smooth: tuple[np.ndarray, ...] = (),
                    held: tuple[np.ndarray, ...] = (), *,
                    max_fill_gap_s: float = MAX_FILL_GAP_S) -> list[UniformSegment]:
    """A record with lost samples or jittered stamps as segments on a uniform grid.

    t_s (n,) strictly increasing, s; smooth / held: (n,) or (n, j) series (angles and efforts
    / commands). The grid step is the spacing without the gaps, fitted. Samples whose stamps
    lie on the grid within MAX_PERIOD_JITTER of a step stay as they are, at their grid time;
    otherwise the smooth series are interpolated onto the grid (PCHIP through the samples) and
    each held sample goes to its nearest grid time. Gaps up to ``max_fill_gap_s`` are filled
    (smooth series: PCHIP through the measured samples; held ones: the last sample); longer
    ones split the record. A uniform record comes back as one segment holding the very
    arrays given. Raises IdentificationError for non-finite or unordered times.
    """
    t = _as_series("t_s", t_s, None, None)
    n = t.size
    if n < 2:
        raise IdentificationError(f"t_s has {n} samples: too few samples")
    sm = [np.asarray(x, dtype=float) for x in smooth]
    hd = [np.asarray(x, dtype=float) for x in held]
    d = np.diff(t)
    if np.any(d <= 0.0):
        k = int(np.argmax(d <= 0.0))
        raise IdentificationError(f"t_s is not strictly increasing (t_s[{k}] = {t[k]!r}, "
                                  f"t_s[{k + 1}] = {t[k + 1]!r})")
    mean = (t[-1] - t[0]) / (n - 1)
    if float(np.max(np.abs(d - mean))) <= MAX_PERIOD_JITTER * mean:
        return [UniformSegment(t, tuple(sm), tuple(hd), np.ones(n, dtype=bool), mean)]
    # The grid: its step from the spacings without the gaps (the plain median leans towards
    # the gaps: with 12 % of them, 2e-4 of a step, half a step of drift over 2000 samples),
    # then step and origin fitted to the samples' grid indices.
    d0 = float(np.median(d))
    dt = float(np.median(d[d < 1.5 * d0]))
    ks = np.rint((t - t[0]) / dt).astype(np.int64)
    dt, t0 = (float(v) for v in np.polyfit(ks.astype(float), t, 1))
    r = (t - t0) / dt
    ks = np.rint(r).astype(np.int64)
    on_grid = bool(np.max(np.abs(r - ks)) <= MAX_PERIOD_JITTER) and bool(np.all(np.diff(ks) >= 1))
    # segments: split where consecutive samples are more than max_fill_gap_s apart
    breaks = np.flatnonzero(np.diff(ks) * dt > max_fill_gap_s + 0.5 * dt)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks + 1, [n]])
    out = []
    for a, b in zip(starts, ends):
        kk = ks[a:b]
        grid_k = np.arange(kk[0], kk[-1] + 1)
        measured = np.zeros(grid_k.size, dtype=bool)
        measured[kk - kk[0]] = True
        tg = t0 + grid_k * dt
        out.append(UniformSegment(
            tg, tuple(_onto_grid(t[a:b], x[a:b], tg, kk - kk[0], measured, on_grid, False)
                      for x in sm),
            tuple(_onto_grid(t[a:b], x[a:b], tg, kk - kk[0], measured, on_grid, True)
                  for x in hd), measured, dt))
    return out


def _onto_grid(ts: np.ndarray, xs: np.ndarray, tg: np.ndarray, at: np.ndarray,
               measured: np.ndarray, on_grid: bool, hold: bool) -> np.ndarray:
    """Samples ``xs`` at times ``ts`` on the grid times ``tg`` (``at``: each sample's nearest
    grid index): a held series at ``at``, its gaps holding the last sample; a smooth one kept
    at ``at`` when ``on_grid`` and its gaps filled by PCHIP, else interpolated by PCHIP at
    every grid time."""
    if hold:
        # a command belongs to the grid time nearest its stamp (it acts over the period that
        # starts there), on the grid or not; a lost one is the last command, as the plant holds
        last = np.maximum.accumulate(np.where(measured, np.arange(tg.size), 0))
        y = np.empty((tg.size,) + xs.shape[1:])
        y[at] = xs
        return y[last]
    if ts.size < 2:
        return np.repeat(xs[:1], tg.size, axis=0)
    if not on_grid:
        return PchipInterpolator(ts, xs, axis=0)(tg)
    y = np.empty((tg.size,) + xs.shape[1:])
    y[at] = xs
    miss = ~measured
    if miss.any():
        # through the samples at their grid times: where they are taken to be
        y[miss] = PchipInterpolator(tg[at], xs, axis=0)(tg[miss])
    return y


def _guard_mask(measured: np.ndarray, guard_samples: int) -> np.ndarray:
    """True where no filled sample lies within ``guard_samples``: the rows to fit."""
    filled = ~measured
    if not filled.any():
        return measured.copy()
    c = np.concatenate([[0], np.cumsum(filled)])
    i = np.arange(measured.size)
    lo = np.clip(i - guard_samples, 0, measured.size)
    hi = np.clip(i + guard_samples + 1, 0, measured.size)
    return (c[hi] - c[lo]) == 0


def _filtered_segments(t_s: np.ndarray, q: np.ndarray, smooth_in: tuple[np.ndarray, ...],
                       held_in: tuple[np.ndarray, ...], shifts: tuple[float, ...],
                       what: str, guard_cutoff_periods: float, **filt: float
                       ) -> tuple[list[tuple[FilteredSignals, np.ndarray]], tuple[str, ...], int]:
    """estimate_derivatives on each usable segment of a (possibly real-time) record; rows
    within ``guard_cutoff_periods`` / cutoff_hz of a filled sample are not to be fitted (0:
    only the filled samples themselves).

    Returns ([(filtered signals, rows to fit (m,) bool)], the skipped segments with their
    reason, filled samples in the segments used). Inputs come back in the order smooth_in
    then held_in. Raises the segment's IdentificationError when the record is one segment,
    an IdentificationError naming every segment when none is usable."""
    segs = to_uniform_grid(t_s, (q, *smooth_in), held_in)
    cutoff = float(filt.get("cutoff_hz", DEFAULT_CUTOFF_HZ))
    used, skipped, filled = [], [], 0
    for seg in segs:
        try:
            f = estimate_derivatives(seg.t_s, seg.smooth[0], *seg.smooth[1:], *seg.held,
                                     input_shifts_samples=shifts, **filt)
        except IdentificationError as exc:
            if len(segs) == 1:
                raise
            a, b = seg.span_s
            skipped.append(f"{what}: segment {a:.3f}-{b:.3f} s ({seg.t_s.size} samples) "
                           f"skipped: {exc}")
            continue
        guard = math.ceil(guard_cutoff_periods / (cutoff * seg.dt_s))
        rows = _guard_mask(seg.measured, guard)[f.trim:seg.t_s.size - f.trim]
        filled += int((~seg.measured).sum())
        used.append((f, rows))
    if not used:
        raise IdentificationError(f"{what}: no usable segment in the record ({len(segs)} "
                                  f"segments, split at gaps over {MAX_FILL_GAP_S:g} s): "
                                  + "; ".join(skipped))
    return used, tuple(skipped), filled


# ---------------------------------------------------------------------------- filtering
def estimate_derivatives(t_s: np.ndarray, q_rad: np.ndarray, *inputs: np.ndarray,
                         input_shifts_samples: tuple[float, ...] | None = None,
                         cutoff_hz: float = DEFAULT_CUTOFF_HZ,
                         filter_order: int = DEFAULT_FILTER_ORDER,
                         trim_s: float | None = None,
                         min_samples: int = DEFAULT_MIN_SAMPLES) -> FilteredSignals:
    """Zero-phase filtered angles, their first and second derivatives, and filtered inputs.

    Args:
        t_s: (n,) uniformly spaced sample times, s.
        q_rad: (n,) or (n, j) measured angles, rad.
        *inputs: arrays shaped like q_rad (efforts, commands), filtered with the same filter.
        input_shifts_samples: per input, the sample time of input k is t_k - shift * dt, i.e.
            the input lags the angles by ``shift`` samples (module docstring); default 0.
        cutoff_hz: Butterworth cut-off, Hz (< 0.8 of the Nyquist frequency).
        filter_order: Butterworth order (the forward-backward pass doubles it).
        trim_s: time trimmed at each end, s (None: TRIM_CUTOFF_PERIODS / cutoff_hz).
        min_samples: fewest samples that must remain after trimming.

    Returns:
        :class:`FilteredSignals`; 1-D inputs come back as (m, 1).

    Raises:
        IdentificationError: shapes, non-finite data, non-uniform time, bad filter settings,
        too few samples.
    """
    t = _as_series("t_s", t_s, None, None)
    q = np.asarray(q_rad, dtype=float)
    if q.ndim == 1:
        q = q[:, None]
    q = _as_series("q_rad", q, t.size, q.shape[1] if q.ndim == 2 else None)
    ins = []
    for i, x in enumerate(inputs):
        x = np.asarray(x, dtype=float)
        ins.append(_as_series(f"input {i}", x[:, None] if x.ndim == 1 else x, t.size, q.shape[1]))
    shifts = (0.0,) * len(ins) if input_shifts_samples is None else tuple(input_shifts_samples)
    if len(shifts) != len(ins) or not all(math.isfinite(s) for s in shifts):
        raise IdentificationError(f"input_shifts_samples = {input_shifts_samples!r}: need one finite "
                                  f"value per input ({len(ins)})")
    if t.size < 5:
        raise IdentificationError(f"t_s has {t.size} samples: too few samples (need >= {min_samples} "
                                  "after trimming the filter edges)")
    dt = _sample_period(t)
    nyq = 0.5 / dt
    if not (math.isfinite(cutoff_hz) and 0.0 < cutoff_hz < 0.8 * nyq):
        raise IdentificationError(f"cutoff_hz = {cutoff_hz!r}: must be > 0 and < 0.8 x Nyquist "
                                  f"= {0.8 * nyq:g} Hz at the {dt:g} s sample period")
    if isinstance(filter_order, bool) or not isinstance(filter_order, (int, np.integer)) \
            or not 1 <= filter_order <= 8:
        raise IdentificationError(f"filter_order = {filter_order!r}: must be an integer in 1..8")
    trim = _trim_samples(cutoff_hz, dt, trim_s)
    m = t.size - 2 * trim
    if m < min_samples:
        raise IdentificationError(
            f"too few samples: {t.size} given, {max(m, 0)} left after trimming {trim} filter-edge "
            f"samples at each end ({trim * dt:g} s); need >= {min_samples} "
            f"(record at least {(min_samples + 2 * trim) * dt:g} s at {dt:g} s)")

    sos = butter(filter_order, cutoff_hz, fs=1.0 / dt, output="sos")
    # Long odd-extension padding (default is tiny for sos) keeps the edge transients short.
    pad = min(t.size - 1, 3 * trim)
    qf = sosfiltfilt(sos, q, axis=0, padlen=pad)
    # 5-point central differences: derivative gain error ~x^4/30 (x = w dt), 1e-5 at 2 Hz /
    # 100 Hz, against 0.3 % for the 3-point stencil.
    dq = np.zeros_like(qf)
    ddq = np.zeros_like(qf)
    dq[2:-2] = (qf[:-4] - 8.0 * qf[1:-3] + 8.0 * qf[3:-1] - qf[4:]) / (12.0 * dt)
    ddq[2:-2] = (-qf[:-4] + 16.0 * qf[1:-3] - 30.0 * qf[2:-2] + 16.0 * qf[3:-1] - qf[4:]) / (12.0 * dt**2)
    idx = np.arange(t.size)
    out = []
    for x, shift in zip(ins, shifts):
        xf = sosfiltfilt(sos, x, axis=0, padlen=pad)
        if shift != 0.0:
            # The filtered input is smooth (band-limited), so a cubic spline evaluates it between
            # samples to far better than the sensors' resolution.
            xf = CubicSpline(idx, xf, axis=0)(idx + shift)
        out.append(xf[trim:-trim])
    sl = slice(trim, t.size - trim)
    sgn = sosfiltfilt(sos, _area_sampled_sign(dq), axis=0, padlen=pad)
    return FilteredSignals(t[sl], qf[sl], dq[sl], ddq[sl], tuple(out), trim, dt,
                           _reversal_distance(dq, dt)[sl], sgn[sl])


# ---------------------------------------------------------------------------- least squares
@dataclass(frozen=True)
class _Fit:
    theta: np.ndarray
    std: np.ndarray
    residual: np.ndarray
    cond: float
    cond_reg: float
    independence: np.ndarray


def _least_squares(y: np.ndarray, tau: np.ndarray, names: tuple[str, ...], regularization: float,
                   max_condition: float, min_independence: float, what: str) -> _Fit:
    """Eq. (9) with the excitation checks; y (r, p), tau (r,)."""
    if not (math.isfinite(regularization) and regularization >= 0.0):
        raise IdentificationError(f"regularization = {regularization!r}: must be finite and >= 0")
    rows, p = y.shape
    col_rms = np.sqrt(np.mean(y**2, axis=0))
    scale = float(col_rms.max())
    if scale == 0.0 or not math.isfinite(scale):
        raise IdentificationError(f"{what}: the regressor is zero: nothing is excited (does the joint move?)")
    for j in range(p):
        # A column with (numerically) nothing in it: the data say nothing about this parameter.
        if col_rms[j] <= 1e-9 * scale:
            raise IdentificationError(
                f"{what}: parameter {names[j]} is not excited: its regressor column is zero "
                f"(RMS {col_rms[j]:.3g}): the joint does not move, or does not accelerate")
    # Independence of each column from the rest: 1/sqrt(VIF_j) on unit-norm columns, from the
    # SVD so that an exactly collinear set gives 0 instead of a failed inverse.
    yn = y / (col_rms * math.sqrt(rows))
    # diag((Yn^T Yn)^-1) = sum_k V_jk^2 / s_k^2.
    _, sv, vt = np.linalg.svd(yn, full_matrices=False)
    inv_diag = np.sum((vt / np.maximum(sv, 1e-150)[:, None]) ** 2, axis=0)
    independence = 1.0 / np.sqrt(inv_diag)
    worst = int(np.argmin(independence))
    if independence[worst] < min_independence:
        raise IdentificationError(
            f"{what}: parameter {names[worst]} is not excited independently of the others: only "
            f"{independence[worst]:.2g} of its regressor column is independent (limit "
            f"{min_independence:g}); the data cannot separate it, use a richer excitation")
    g = y.T @ y
    svg = np.linalg.svd(y, compute_uv=False)
    cond = float((svg[0] / svg[-1]) ** 2)
    a = g + regularization * np.eye(p)
    cond_reg = float(np.linalg.cond(a))
    if not cond_reg <= max_condition:
        raise IdentificationError(
            f"{what}: condition number of Y^T Y + lambda I is {cond_reg:.3g}, above the limit "
            f"{max_condition:.3g}: the excitation does not determine all parameters")
    # Solve the regularised problem as an augmented least-squares system (better conditioned
    # than forming the normal equations).
    ya = np.vstack([y, math.sqrt(regularization) * np.eye(p)])
    ta = np.concatenate([tau, np.zeros(p)])
    theta, *_ = np.linalg.lstsq(ya, ta, rcond=None)
    res = tau - y @ theta
    dof = max(rows - p, 1)
    sigma2 = float(res @ res) / dof
    a_inv = np.linalg.inv(a)
    cov = sigma2 * a_inv @ g @ a_inv
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(std)) and math.isfinite(sigma2)):
        raise IdentificationError(
            f"{what}: the least-squares solution overflowed (estimates {theta.tolist()}, residual "
            f"variance {sigma2!r}): the data's magnitudes are not those of a leg")
    return _Fit(theta, std, res, cond, cond_reg, independence)


def identify_stage1(t_s: np.ndarray, q_rad: np.ndarray, effort_Nm: np.ndarray, *,
                    regularization: float = 0.0,
                    effort_shift_samples: float = ZOH_EFFORT_SHIFT_SAMPLES,
                    reversal_guard_s: float = DEFAULT_REVERSAL_GUARD_S,
                    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
                    filter_order: int = DEFAULT_FILTER_ORDER,
                    trim_s: float | None = None,
                    min_samples: int = DEFAULT_MIN_SAMPLES,
                    max_condition: float = DEFAULT_MAX_CONDITION,
                    min_independence: float = DEFAULT_MIN_INDEPENDENCE) -> Stage1Result:
    """Stage 1: the nine phi of Eq. (7) by regularised least squares, Eq. (9).

    Args:
        t_s: (n,) sample times, s: uniform, or a real-time record (module docstring).
        q_rad: (n, 2) measured model angles (hip, knee), rad.
        effort_Nm: (n, 2) measured torque reaching the links, N m.
        regularization: lambda >= 0 of Eq. (9) (0: ordinary least squares).
        effort_shift_samples: the effort lags the angles by this many samples (module
            docstring): 0.5 for LegPlant / the ROS graph, 0 for an effort sampled with the angles.
        reversal_guard_s: rows of joint j closer than this to a reversal of q'_j are left out, s.
        cutoff_hz, filter_order, trim_s, min_samples: see :func:`estimate_derivatives`.
        max_condition: refuse if cond(Y^T Y + lambda I) exceeds it.
        min_independence: refuse if a column's independent fraction is below it.

    Raises:
        IdentificationError: see the module docstring. No partial result.
    """
    q = _as_series("q_rad", q_rad, None, 2)
    e = _as_series("effort_Nm", effort_Nm, q.shape[0], 2)
    segs, skipped, filled = _filtered_segments(
        t_s, q, (e,), (), (effort_shift_samples,), "stage 1", GAP_GUARD_CUTOFF_PERIODS,
        cutoff_hz=cutoff_hz, filter_order=filter_order, trim_s=trim_s, min_samples=min_samples)
    ys, taus, keeps = [], [], []
    for f, rows_ok in segs:
        y = regressor(f.q_rad, f.dq_rad_s, f.ddq_rad_s2)
        # The Coulomb columns (sgn q'_j in row j) get the filtered sub-sample sign (module
        # docstring).
        for j in range(2):
            y[:, j, _COULOMB_COLUMNS[j]] = f.sign_dq_filtered[:, j]
        ys.append(y.reshape(-1, 9))  # rows: hip, knee, hip, ...
        taus.append(f.inputs[0].reshape(-1))
        # Leave out the rows of each joint near its velocity reversals (module docstring),
        # and near a filled gap.
        keeps.append(((f.reversal_distance_s >= reversal_guard_s)
                      & rows_ok[:, None]).reshape(-1))
    y, tau, keep = (np.concatenate(x) if len(x) > 1 else x[0] for x in (ys, taus, keeps))
    n_used = sum(f.t_s.size for f, _ in segs)
    if int(keep.sum()) < 2 * min_samples:
        raise IdentificationError(
            f"stage 1: too few samples away from velocity reversals: {int(keep.sum())} joint rows "
            f"of {keep.size} are more than reversal_guard_s = {reversal_guard_s:g} s from one; "
            f"need >= {2 * min_samples}")
    y, tau = y[keep], tau[keep]
    fit = _least_squares(y, tau, PHI_NAMES, regularization, max_condition,
                         min_independence, "stage 1")
    rows = np.flatnonzero(keep) % 2  # joint of each kept row
    rms = np.array([np.sqrt(np.mean(fit.residual[rows == j] ** 2)) for j in range(2)])
    return Stage1Result(phi=fit.theta, phi_std=fit.std, residual_rms_Nm=rms,
                        condition_number=fit.cond, n_samples=int(n_used),
                        condition_regularized=fit.cond_reg, independence=fit.independence,
                        regularization=float(regularization), skipped=skipped,
                        filled_samples=filled)


def identify_stage2(t_s: np.ndarray, q_rad_joint: np.ndarray, command_Nm_joint: np.ndarray,
                    joint: str, *, regularization: float = 0.0,
                    command_shift_samples: float = ZOH_COMMAND_SHIFT_SAMPLES,
                    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
                    filter_order: int = DEFAULT_FILTER_ORDER,
                    trim_s: float | None = None,
                    min_samples: int = DEFAULT_MIN_SAMPLES,
                    max_condition: float = DEFAULT_MAX_CONDITION,
                    min_independence: float = DEFAULT_MIN_INDEPENDENCE) -> JointModel:
    """Stage 2: a q'' + b q' + c sin(q) = u for one joint (Eq. 18), regressor [q'', q', sin q].

    Args:
        t_s: (n,) sample times, s: uniform, or a real-time record (module docstring).
        q_rad_joint: (n,) measured angle of the joint, rad.
        command_Nm_joint: (n,) joint torque command sent at each sample, N m.
        joint: "hip" or "knee" (names the result and the errors).
        command_shift_samples: the command lags the angles by this many samples: -0.5 for a
            command held over the period that starts at its sample (LegPlant, the ROS graph),
            0 for an input sampled with the angles.
        others: as :func:`identify_stage1`.

    Raises:
        IdentificationError: see the module docstring.
    """
    if joint not in JOINTS:
        raise IdentificationError(f"joint = {joint!r}: must be one of {JOINTS}")
    q = _as_series(f"q_rad_joint ({joint})", q_rad_joint, None, None)
    u = _as_series(f"command_Nm_joint ({joint})", command_Nm_joint, q.size, None)
    segs, skipped, filled = _filtered_segments(
        t_s, q, (), (u,), (command_shift_samples,), f"stage 2 ({joint})", 0.0,
        cutoff_hz=cutoff_hz, filter_order=filter_order, trim_s=trim_s, min_samples=min_samples)
    y = np.concatenate([np.column_stack([f.ddq_rad_s2[:, 0], f.dq_rad_s[:, 0],
                                         np.sin(f.q_rad[:, 0])])[rows] for f, rows in segs])
    u_f = np.concatenate([f.inputs[0][:, 0][rows] for f, rows in segs])
    n_used = sum(f.t_s.size for f, _ in segs)
    if u_f.size < min_samples:
        raise IdentificationError(f"stage 2 ({joint}): too few samples away from gaps in the "
                                  f"record: {u_f.size} rows, need >= {min_samples}")
    names = tuple(f"{joint}.{n}" for n in STAGE2_NAMES)
    fit = _least_squares(y, u_f, names, regularization, max_condition,
                         min_independence, f"stage 2 ({joint})")
    a, b, c = (float(x) for x in fit.theta)
    # A controller cannot be designed on a non-physical model (gpc.SisoModel.validate refuses
    # it too). The usual cause is the other joint moving: its inertial coupling is not in a
    # SISO model and biases the fit (excitation.single_joint_trajectory).
    if not a > 0.0:
        raise IdentificationError(f"stage 2 ({joint}): identified inertia_kgm2 = {a:.4g} is not > 0: "
                                  "non-physical model; excite this joint alone (other joint held)")
    if b < 0.0:
        raise IdentificationError(f"stage 2 ({joint}): identified damping_Nms = {b:.4g} is negative: "
                                  "non-physical model; excite this joint alone (other joint held)")
    return JointModel(joint=joint, inertia_kgm2=a, damping_Nms=b, stiffness_Nm=c, std=fit.std,
                      residual_rms_Nm=float(np.sqrt(np.mean(fit.residual**2))),
                      condition_number=fit.cond, n_samples=int(n_used), skipped=skipped,
                      filled_samples=filled)


def identify_from_arrays(t_s: np.ndarray, q_rad: np.ndarray, effort_Nm: np.ndarray,
                         command_Nm: np.ndarray, *, plan: ExperimentPlan | None = None,
                         **kwargs: float) -> tuple[Stage1Result, tuple[JointModel, JointModel]]:
    """Both stages from one record (identifier node, offline bag analysis).

    Args:
        t_s (n,), q_rad (n, 2), effort_Nm (n, 2), command_Nm (n, 2): one record, joint order
            (hip, knee), t_s from the start of the experiment.
        plan: the :class:`~gpcleg_ros.core.excitation.ExperimentPlan` the record followed, e.g.
            excitation.DEFAULT_PLAN. Stage 1 then uses its "both" segment (with its fade-in:
            all motion is valid for stage 1), stage 2 of each joint that joint's segment after
            the fade-in. None (or a plan without such a segment): the whole record for that
            stage. Stage 2 on a record where both joints move is biased by their coupling and
            is usually refused as non-physical (identify_stage2).
        kwargs: to both stages (regularization, cutoff_hz, filter_order, trim_s, min_samples,
            max_condition, min_independence); ``effort_shift_samples`` and ``reversal_guard_s``
            only to stage 1, ``command_shift_samples`` only to stage 2.

    Returns:
        (Stage1Result, (hip JointModel, knee JointModel)).

    Raises:
        IdentificationError: from either stage (nothing is returned).
    """
    common = dict(kwargs)
    s1_only = {k: common.pop(k) for k in ("effort_shift_samples", "reversal_guard_s") if k in common}
    s2_only = {k: common.pop(k) for k in ("command_shift_samples",) if k in common}
    t = _as_series("t_s", t_s, None, None)
    q = _as_series("q_rad", q_rad, t.size, 2)
    e = _as_series("effort_Nm", effort_Nm, t.size, 2)
    u = _as_series("command_Nm", command_Nm, t.size, 2)

    def window(excites: str, skip_blend: bool) -> np.ndarray:
        w = None if plan is None else plan.window(excites, skip_blend)
        if w is None:
            return np.ones(t.size, dtype=bool)
        return (t >= w[0]) & (t < w[1])

    m = window("both", False)
    s1 = identify_stage1(t[m], q[m], e[m], **s1_only, **common)
    models = []
    for j, name in enumerate(JOINTS):
        m = window(name, True)
        models.append(identify_stage2(t[m], q[m, j], u[m, j], name, **s2_only, **common))
    return s1, (models[0], models[1])


# ---------------------------------------------------------------------------- from walking
ROTOR_NAMES = ("rotor_inertia_kgm2", "rotor_damping_Nms")
#: identify_from_walking refuses a parameter whose estimates from the two halves of the
#: record differ by more than this fraction of its estimate from the whole: the data do not
#: determine it. Measured (test_identification.py, 100 Hz and 1 kHz): walking 12 - 47 s and
#: the designed excitation at most 2.1 %; the hip moving alone with the knee held, the knee's
#: terms 15 - 32 % (phi7 then came out +203 % with a phi_std of 5 %).
MAX_SPLIT_SPREAD = 0.10


@dataclass(frozen=True)
class RotorFit:
    """One joint's motor as the joint sees it, from command - effort = Jr q'' + rd q'.

    inertia_kgm2 (r^2 Jm), damping_Nms (r^2 fm); std (2,) in that order; residual_rms_Nm;
    condition_number of the (m, 2) regressor [q'', q']; n_samples; as Stage1Result for
    skipped and filled_samples.
    """

    joint: str
    inertia_kgm2: float
    damping_Nms: float
    std: np.ndarray
    residual_rms_Nm: float
    condition_number: float
    n_samples: int
    skipped: tuple[str, ...] = ()
    filled_samples: int = 0


def identify_rotor(t_s: np.ndarray, q_rad_joint: np.ndarray, effort_Nm_joint: np.ndarray,
                   command_Nm_joint: np.ndarray, joint: str, *,
                   cutoff_hz: float = DEFAULT_CUTOFF_HZ, filter_order: int = DEFAULT_FILTER_ORDER,
                   trim_s: float | None = None, min_samples: int = DEFAULT_MIN_SAMPLES,
                   max_condition: float = DEFAULT_MAX_CONDITION,
                   min_independence: float = DEFAULT_MIN_INDEPENDENCE) -> RotorFit:
    """The rotor's inertia and viscous friction seen at one joint, from a record of any motion.

    In torque mode the drive delivers the commanded torque r Kt i = u, and the plant reports
    the torque that reaches the link, effort = u - r^2 Jm q'' - r^2 fm q' (core/plant.py). The
    effort at sample k is that of the period that ended there, under the command of sample
    k - 1, so  u_(k-1) - effort_k = Jr q''_k + rd q'_k , fitted by least squares on the
    filtered derivatives (the difference is a left-limit value, as the effort: shifted by half
    a sample, "Sample timing" above). A saturated drive does not deliver u: leave such
    samples out. Raises IdentificationError (non-excited, non-physical: Jr <= 0 or rd < 0).
    """
    if joint not in JOINTS:
        raise IdentificationError(f"joint = {joint!r}: must be one of {JOINTS}")
    q = _as_series(f"q_rad_joint ({joint})", q_rad_joint, None, None)
    e = _as_series(f"effort_Nm_joint ({joint})", effort_Nm_joint, q.size, None)
    u = _as_series(f"command_Nm_joint ({joint})", command_Nm_joint, q.size, None)
    t = _as_series("t_s", t_s, q.size, None)
    if t.size < 2:
        raise IdentificationError(f"t_s has {t.size} samples: too few samples")
    d = u[:-1] - e[1:]  # the command before each sample minus the sample's effort
    what = f"rotor ({joint})"
    segs, skipped, filled = _filtered_segments(
        t[1:], q[1:], (d,), (), (ZOH_EFFORT_SHIFT_SAMPLES,), what, GAP_GUARD_CUTOFF_PERIODS,
        cutoff_hz=cutoff_hz, filter_order=filter_order, trim_s=trim_s, min_samples=min_samples)
    y = np.concatenate([np.column_stack([f.ddq_rad_s2[:, 0], f.dq_rad_s[:, 0]])[rows]
                        for f, rows in segs])
    tau = np.concatenate([f.inputs[0][:, 0][rows] for f, rows in segs])
    if tau.size < min_samples:
        raise IdentificationError(f"{what}: too few samples away from gaps in the record: "
                                  f"{tau.size} rows, need >= {min_samples}")
    fit = _least_squares(y, tau, tuple(f"{joint}.{n}" for n in ROTOR_NAMES), 0.0,
                         max_condition, min_independence, what)
    jr, rd = (float(x) for x in fit.theta)
    if not jr > 0.0:
        raise IdentificationError(f"{what}: identified rotor inertia {jr:.4g} kg m^2 is not > 0: "
                                  "non-physical (is the effort the link torque, and the drive "
                                  "in torque mode, unsaturated?)")
    if rd < 0.0:
        raise IdentificationError(f"{what}: identified rotor damping {rd:.4g} N m s is negative: "
                                  "non-physical")
    return RotorFit(joint, jr, rd, fit.std, float(np.sqrt(np.mean(fit.residual ** 2))),
                    fit.cond, int(sum(f.t_s.size for f, _ in segs)), skipped, filled)


def physical_siso(phi: np.ndarray, rotors: tuple[tuple[float, float], tuple[float, float]]
                  ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(a, b, c) of each joint from the stage-1 ``phi`` (9,) and the rotors' ((inertia kg m^2,
    damping N m s/rad) of the hip, of the knee), as :func:`siso_from_physics` states them."""
    p = np.asarray(phi, dtype=float)
    (jh, rh), (jk, rk) = rotors
    return ((float(p[0] + 2.0 * p[1] + jh), float(p[5] + rh), float(p[3] + p[4])),
            (float(p[2] + jk), float(p[6] + rk), float(p[4])))


def siso_from_physics(phi: np.ndarray, rotors: tuple[RotorFit, RotorFit],
                      phi_std: np.ndarray | None = None) -> tuple[JointModel, JointModel]:
    """The stage-2 models from stage 1 and the rotors, in closed form: each joint with the
    other held as stage 2 holds it (excitation.single_joint_trajectory: the knee straight,
    the thigh vertical), a q'' + b q' + c sin q = u with

        hip:  a = phi1 + 2 phi2 + Jr_hip,  b = phi6 + rd_hip,  c = phi4 + phi5
        knee: a = phi3 + Jr_knee,          b = phi7 + rd_knee, c = phi5

    std: the parts' standard deviations added in quadrature (their covariances ignored)."""
    s = np.zeros(9) if phi_std is None else np.asarray(phi_std, dtype=float)
    h, k = rotors
    abc = physical_siso(phi, ((h.inertia_kgm2, h.damping_Nms), (k.inertia_kgm2, k.damping_Nms)))
    std = (np.sqrt([s[0] ** 2 + 4.0 * s[1] ** 2 + h.std[0] ** 2, s[5] ** 2 + h.std[1] ** 2,
                    s[3] ** 2 + s[4] ** 2]),
           np.sqrt([s[2] ** 2 + k.std[0] ** 2, s[6] ** 2 + k.std[1] ** 2, s[4] ** 2]))
    out = []
    for j, (r, (a, b, c), sd) in enumerate(zip(rotors, abc, std)):
        out.append(JointModel(JOINTS[j], float(a), float(b), float(c), sd, r.residual_rms_Nm,
                              r.condition_number, r.n_samples, r.skipped, r.filled_samples))
    return out[0], out[1]


def identify_from_walking(t_s: np.ndarray, q_rad: np.ndarray, effort_Nm: np.ndarray,
                          command_Nm: np.ndarray, **kwargs: float
                          ) -> tuple[Stage1Result, tuple[JointModel, JointModel],
                                     tuple[RotorFit, RotorFit]]:
    """Both stages from closed-loop data (the controllers tracking the gait, no excitation
    experiment; issue 11): stage 1 from the whole record as it is, the rotors from command -
    effort (:func:`identify_rotor`), and the stage-2 models in closed form
    (:func:`siso_from_physics`). Arrays as :func:`identify_from_arrays`; kwargs to every fit
    (stage 1 also ``regularization``, ``effort_shift_samples``, ``reversal_guard_s``).

    What the walking does not excite is refused by name (IdentificationError from the fit
    concerned, as every stage's checks do: a column not excited or not independent, the
    condition number); nothing is returned then.
    """
    t = _as_series("t_s", t_s, None, None)
    q = _as_series("q_rad", q_rad, t.size, 2)
    e = _as_series("effort_Nm", effort_Nm, t.size, 2)
    u = _as_series("command_Nm", command_Nm, t.size, 2)
    common = {k: v for k, v in kwargs.items()
              if k in ("cutoff_hz", "filter_order", "trim_s", "min_samples", "max_condition",
                       "min_independence")}
    s1 = identify_stage1(t, q, e, **kwargs)
    rotors = tuple(identify_rotor(t, q[:, j], e[:, j], u[:, j], name, **common)
                   for j, name in enumerate(JOINTS))
    # Which parameters the walking determines: the two halves of the record, fitted apart.
    half = t.size // 2
    try:
        halves = [identify_stage1(t[sl], q[sl], e[sl], **kwargs).phi
                  for sl in (slice(0, half), slice(half, None))]
        r_halves = [[(r.inertia_kgm2, r.damping_Nms) for r in (
            identify_rotor(t[sl], q[sl, j], e[sl, j], u[sl, j], name, **common)
            for j, name in enumerate(JOINTS))] for sl in (slice(0, half), slice(half, None))]
    except IdentificationError as exc:
        raise IdentificationError(f"walking: each half of the record must identify on its "
                                  f"own to show what the data determine; a half failed: "
                                  f"{exc}") from None
    spread = np.abs(halves[0] - halves[1]) / np.abs(s1.phi)
    bad = [f"{n} ({100 * sp:.0f} %: {a:.4g} / {b:.4g})"
           for n, sp, a, b in zip(PHI_NAMES, spread, halves[0], halves[1])
           if not sp <= MAX_SPLIT_SPREAD]
    for j, r in enumerate(rotors):
        for i, (name, v) in enumerate(zip(ROTOR_NAMES, (r.inertia_kgm2, r.damping_Nms))):
            a, b = r_halves[0][j][i], r_halves[1][j][i]
            if not abs(a - b) <= MAX_SPLIT_SPREAD * abs(v):
                bad.append(f"{r.joint}.{name} ({100 * abs(a - b) / abs(v):.0f} %: "
                           f"{a:.4g} / {b:.4g})")
    if bad:
        raise IdentificationError(
            f"walking: the data do not determine {', '.join(bad)}: the two halves of the "
            f"record differ by more than {100 * MAX_SPLIT_SPREAD:g} % (the motion does not "
            "excite them: walk longer, faster, or run the excitation experiment)")
    s1 = replace(s1, split_spread=spread)
    models = siso_from_physics(s1.phi, rotors, s1.phi_std)  # type: ignore[arg-type]
    return s1, models, rotors  # type: ignore[return-value]
