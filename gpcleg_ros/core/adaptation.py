"""Adaptation (issue 11): the model re-identified from walking on a sliding window, and the
guards a controller applies before it swaps a new model in.

Estimation is :func:`identification.identify_from_walking` on the last ``window_s`` of
closed-loop data (a sliding window rather than recursive least squares: the windowed fit keeps
the whole two-stage identification with its zero-phase derivative filters, its refusals by
name and its split-half check of what the data determine; at 1 kHz a 3.3 s window fits in
about 20 ms, measured on this machine). A parameter the walking does not determine makes the
fit refuse, so nothing is published rather than a wrong value.

A controller takes an update only when :func:`judge_update` passes it: physical values, an
uncertainty small enough, a change from the model in force that the data support (larger
than ``min_change_sigma`` times its uncertainty and than ``min_change_rel``; judged on the
inertia, the stiffness and phi1 - phi5), and not sooner
than ``min_interval_s`` after the last swap. The designed loop's stability is the
controller's own design check. Pure: numpy only; time is passed in (stamps, ns). The identification core (and its scipy.signal,
~1.5 s to import) is imported only by the functions that fit, so a controller that only judges
updates does not load it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gpcleg_ros.core.gpc import SisoModel
from gpcleg_ros.core.leg import JOINTS, PHI_NAMES

#: Names of the three SISO coefficients, in the order of SisoModel.as_array().
MODEL_NAMES = ("a", "b", "c")
#: Stage-1 parameters that are physically positive (masses, lengths, inertias: Eq. 7);
#: the friction coefficients phi6 - phi9 may not be negative.
_POSITIVE_PHI = (0, 1, 2, 3, 4)
_NONNEGATIVE_PHI = (5, 6, 7, 8)
#: Indices into [a, b, c, phi1 .. phi9] of the values the swap guards judge: a, c, phi1 - phi5.
_JUDGED = (0, 2, 3, 4, 5, 6, 7)


@dataclass(frozen=True)
class ModelUpdate:
    """A model estimated for one joint from a window of walking.

    model: the SISO coefficients (a kg m^2, b N m s/rad, c N m/rad); model_std (3,) their
    standard deviations; phi (9,) the stage-1 parameters (leg.PHI_NAMES order and units) and
    phi_std (9,) their uncertainty: the larger of the least-squares standard deviation and the
    split-half spread (identification.Stage1Result); the window's first and last state stamps,
    ns; residual_rms_Nm: the joint's stage-1 residual; condition_number of stage 1.
    """

    joint: str
    model: SisoModel
    model_std: np.ndarray
    phi: np.ndarray
    phi_std: np.ndarray
    window_start_ns: int
    window_end_ns: int
    residual_rms_Nm: float
    condition_number: float


@dataclass(frozen=True)
class SwapRules:
    """What a controller requires of an update before it swaps it in.

    min_interval_s: simulated/stamp time between two swaps, s; min_change_sigma: the change of
    at least one value, in its uncertainties; min_change_rel: and relative to the value in
    force; max_rel_uncertainty: no value's uncertainty may exceed this fraction of it;
    max_change_ratio: the inertia a, the stiffness c and the positive stage-1 parameters
    (phi1 - phi5) may not change by more than this factor in one swap (a plausibility bound: a
    patient or a load does not double a segment at once, and a wrong model, however physical,
    must not arrive in one step). The damping b is left out: the walking fit's b is the
    viscous friction alone, while a model identified by the excitation experiment carries
    about as much again of Coulomb friction (README, identifier), so the first update from
    walking halves it whatever the leg; b stays bounded by b >= 0 and its uncertainty.
    """

    min_interval_s: float = 2.0
    min_change_sigma: float = 3.0
    min_change_rel: float = 0.02
    max_rel_uncertainty: float = 0.2
    max_change_ratio: float = 1.5


def rescale_lambda(lambda_: float, a_old_kgm2: float, a_new_kgm2: float) -> float:
    """The control weight that keeps a GPC design's closed-loop speed when its model inertia
    changes from ``a_old`` to ``a_new``: ``lambda (a_old / a_new)^2`` (the cost weighs rad^2
    against (N m)^2, and k times the inertia needs k times the torque for the same motion)."""
    ratio = a_old_kgm2 / a_new_kgm2
    return float(lambda_) * ratio * ratio   # this association: experiment's numbers as before


def judge_update(update: ModelUpdate, model: SisoModel, phi: np.ndarray | None,
                 stamp_ns: int, last_swap_ns: int | None, rules: SwapRules) -> str | None:
    """None when ``update`` may replace the model in force (``model``, ``phi``: None when the
    controller runs without feedforward), else the reason it may not (one sentence)."""
    try:
        update.model.validate(f"{update.joint} model")
    except ValueError as exc:
        return f"not physical: {exc}"
    p = np.asarray(update.phi, dtype=float)
    if p.shape != (9,) or not np.all(np.isfinite(p)):
        return "not physical: phi must be 9 finite numbers"
    for i in _POSITIVE_PHI:
        if not p[i] > 0.0:
            return f"not physical: {PHI_NAMES[i]} = {p[i]:.4g} must be > 0"
    for i in _NONNEGATIVE_PHI:
        if not p[i] >= 0.0:
            return f"not physical: {PHI_NAMES[i]} = {p[i]:.4g} must be >= 0"
    new = np.concatenate([update.model.as_array(), p])
    std = np.concatenate([np.asarray(update.model_std, dtype=float),
                          np.asarray(update.phi_std, dtype=float)])
    names = [f"{update.joint}.{n}" for n in MODEL_NAMES] + list(PHI_NAMES)
    if std.shape != new.shape or not np.all(np.isfinite(std)) or np.any(std < 0):
        return "its uncertainties must be finite and >= 0"
    rel = std / np.maximum(np.abs(new), 1e-12)
    worst = int(np.argmax(rel))
    if rel[worst] > rules.max_rel_uncertainty:
        return (f"too uncertain: {names[worst]} = {new[worst]:.4g} +- {std[worst]:.2g} "
                f"({100 * rel[worst]:.0f} %, limit {100 * rules.max_rel_uncertainty:g} %)")
    if last_swap_ns is not None and stamp_ns - last_swap_ns < rules.min_interval_s * 1e9:
        return (f"rate limit: {(stamp_ns - last_swap_ns) * 1e-9:.3g} s since the last swap "
                f"(min_interval_s {rules.min_interval_s:g})")
    old = np.concatenate([model.as_array(), np.full(9, np.nan) if phi is None
                          else np.asarray(phi, dtype=float)])
    # The ratio bound: a, c and phi1 - phi5, where the value in force is not zero.
    bounded = np.zeros(new.size, dtype=bool)
    bounded[list(_JUDGED)] = True
    for k in np.flatnonzero(bounded & np.isfinite(old) & (old != 0.0)):
        r = new[k] / old[k]
        if not (1.0 / rules.max_change_ratio <= r <= rules.max_change_ratio):
            return (f"implausible change: {names[k]} {old[k]:.4g} -> {new[k]:.4g} (x{r:.3g}; "
                    f"max_change_ratio {rules.max_change_ratio:g})")
    # A swap needs a supported change of what the walking determines best and the loop
    # depends on most: the inertia a, the stiffness c and phi1 - phi5 (inertial and gravity
    # terms). The damping and friction estimates scatter by 5 - 10 % between windows on the
    # wall clock with their uncertainties underestimated (measured live at 1 kHz: 8 swaps in
    # 40 s, driven by b); they are taken along whenever a swap happens. With no feedforward in
    # force only a and c are compared (phi would be new anyway).
    cmp = np.isfinite(old) & bounded
    change = np.abs(new - np.where(cmp, old, new))
    supported = cmp & (change > rules.min_change_sigma * std) & \
        (change > rules.min_change_rel * np.abs(np.where(cmp, old, 1.0)))
    if not supported.any():
        k = int(np.argmax(np.where(cmp, change / np.maximum(std, 1e-300), -1.0)))
        return (f"no change the data support: the largest is {names[k]} {old[k]:.4g} -> "
                f"{new[k]:.4g} ({change[k] / max(std[k], 1e-300):.2g} sigma; needs "
                f"{rules.min_change_sigma:g} sigma and {100 * rules.min_change_rel:g} %)")
    return None


class WalkingWindow:
    """The last ``capacity`` states (stamps ns, angles rad, efforts N m) and, by stamp, the
    command each joint answered them with (N m); preallocated, so pushing allocates nothing."""

    def __init__(self, capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"capacity = {capacity}: must be >= 2")
        self.capacity = int(capacity)
        self._t = np.zeros(self.capacity, dtype=np.int64)
        self._x = np.zeros((self.capacity, 6))   # q hip, q knee, effort hip, knee, u hip, knee
        self._n = 0          # states pushed in all
        self._index: dict[int, int] = {}        # stamp -> absolute index, for the commands
        self._early: dict[tuple[int, int], float] = {}   # a command before its state

    @property
    def size(self) -> int:
        """States held, at most capacity."""
        return min(self._n, self.capacity)

    @property
    def last_stamp_ns(self) -> int | None:
        return int(self._t[(self._n - 1) % self.capacity]) if self._n else None

    def push_state(self, stamp_ns: int, q_rad: tuple[float, float],
                   effort_Nm: tuple[float, float]) -> None:
        """A state newer than the last one (an older or equal stamp is ignored)."""
        last = self.last_stamp_ns
        if last is not None and stamp_ns <= last:
            return
        i = self._n % self.capacity
        if self._n >= self.capacity:
            self._index.pop(int(self._t[i]), None)
        self._t[i] = stamp_ns
        row = self._x[i]
        row[0], row[1] = q_rad
        row[2], row[3] = effort_Nm
        row[4] = self._early.pop((0, stamp_ns), math.nan)
        row[5] = self._early.pop((1, stamp_ns), math.nan)
        self._index[stamp_ns] = self._n
        self._n += 1
        if len(self._early) > 16:   # commands for states that never came
            self._early.clear()

    def push_command(self, joint: int, stamp_ns: int, u_Nm: float) -> None:
        """Joint ``joint``'s command answering the state stamped ``stamp_ns`` (the first one
        heard counts; a command for a state not yet heard is kept until it comes)."""
        k = self._index.get(stamp_ns)
        if k is None:
            if self.last_stamp_ns is None or stamp_ns > self.last_stamp_ns:
                self._early.setdefault((joint, stamp_ns), float(u_Nm))
            return
        row = self._x[k % self.capacity]
        if math.isnan(row[4 + joint]):
            row[4 + joint] = float(u_Nm)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t_ns (n,), q (n, 2), effort (n, 2), u (n, 2), NaN = no command heard), oldest
        first; copies."""
        n = self.size
        order = (np.arange(self._n - n, self._n)) % self.capacity
        x = self._x[order]
        return self._t[order].copy(), x[:, 0:2], x[:, 2:4], x[:, 4:6]


def walking_record(t_ns: np.ndarray, q: np.ndarray, effort: np.ndarray, u: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A closed-loop record ready for :func:`identify_from_walking`: a state no command
    answered had the last command held over its period (the plant holds it), and the record
    starts at the first state both joints answered. IdentificationError if none was."""
    from gpcleg_ros.core.identification import IdentificationError

    heard = np.all(np.isfinite(u), axis=1)
    if not heard.any():
        raise IdentificationError("no state is answered by a command of both joints (are the "
                                  "controllers running?)")
    first = int(np.argmax(heard))
    t_ns, q, effort, u = t_ns[first:], q[first:], effort[first:], u[first:].copy()
    for j in range(2):
        last = np.maximum.accumulate(np.where(np.isfinite(u[:, j]), np.arange(len(u)), 0))
        u[:, j] = u[last, j]
    return t_ns, q, effort, u


def estimate(t_ns: np.ndarray, q: np.ndarray, effort: np.ndarray, u: np.ndarray,
             **kwargs: float) -> tuple[ModelUpdate, ModelUpdate]:
    """Both joints' models from a window of walking (:meth:`WalkingWindow.arrays`);
    IdentificationError when refused; kwargs to identify_from_walking."""
    from gpcleg_ros.core.identification import identify_from_walking

    t_ns, q, effort, u = walking_record(t_ns, q, effort, u)
    s1, models, _ = identify_from_walking((t_ns - t_ns[0]) * 1e-9, q, effort, u, **kwargs)
    spread = s1.split_spread if s1.split_spread is not None else np.zeros(9)
    phi_unc = np.maximum(s1.phi_std, spread * np.abs(s1.phi))
    return tuple(ModelUpdate(JOINTS[j], m.siso_model(), np.asarray(m.std, dtype=float).copy(),
                             s1.phi.copy(), phi_unc, int(t_ns[0]), int(t_ns[-1]),
                             float(s1.residual_rms_Nm[j]), float(s1.condition_number))
                 for j, m in enumerate(models))  # type: ignore[return-value]
