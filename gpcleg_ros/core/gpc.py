"""Generalised Predictive Control with an integral compensator (GPC+I), per joint.

The design follows Clarke, Mohtadi & Tuffs (1987), "Generalized predictive control, Part I/II",
Automatica 23(2), which the paper (Eqs. 19-29) builds on, with the corrections of
`model-notes.md`:

* plant model: the SISO joint model ``a q'' + b q' + c q = u`` (Eq. 18 linearised,
  ``sin q ~ q``), input ``u`` the joint torque in N m, output ``q`` in rad;
* zero-order-hold discretisation at the control sample time into the CARIMA model
  ``A(z^-1) y(t) = B(z^-1) u(t-1) + T(z^-1) e(t) / Delta`` (Eq. 21);
* Diophantine recursion for the predictors, step-response matrix ``G`` (N2-N1+1 x Nu), free
  response ``f``, and the receding-horizon law ``du(t) = k (w - f)``, ``k`` the first row of
  ``(G^T G + lambda I)^-1 G^T`` (Eqs. 25-26, with ``du`` on the left, as the notes correct);
* the observer polynomial ``T`` (Clarke's "C/T filter", absent from the paper) to stop the
  predictor turning angle noise into torque noise at fast sample rates;
* an integral compensator on the tracking error in parallel (not fed back into the GPC's
  past-input memory: that double-integrates and diverges, see the notes);
* saturation at the actuator's torque limits with anti-windup: the GPC's memory holds the
  increment that was actually applied, and the integrator stops while the command is
  saturated in the direction the error pushes it.

With T = 1, N1 = 1 and the paper's models this reproduces the paper's printed controller
polynomials ``K_GPC = [s0, s1, s2, r1, r2]`` (see :meth:`GpcDesign.rst`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from gpcleg_ros.core.jit import kernel, record_maker
from gpcleg_ros.core.leg import feedforward_point, inverse_dynamics


@dataclass(frozen=True)
class SisoModel:
    """One joint alone: ``a q'' + b q' + c sin(q) = u`` (Eq. 18), linearised to ``sin q ~ q``.

    Fields are named, not ordered, because the paper's Eqs. (17) and (18) disagree on order.
    """

    inertia_kgm2: float  # a
    damping_Nms: float  # b, N m s/rad
    stiffness_Nm: float  # c, N m/rad (gravity stiffness of the pendulum)

    def validate(self, name: str = "model") -> SisoModel:
        """Return self if the model is physical, else raise ValueError naming the field."""
        for field_name in ("inertia_kgm2", "damping_Nms", "stiffness_Nm"):
            value = getattr(self, field_name)
            if not math.isfinite(value):
                raise ValueError(f"{name}.{field_name} = {value!r}: must be finite")
        if self.inertia_kgm2 <= 0.0:
            raise ValueError(f"{name}.inertia_kgm2 = {self.inertia_kgm2!r}: must be > 0")
        if self.damping_Nms < 0.0:
            raise ValueError(f"{name}.damping_Nms = {self.damping_Nms!r}: must be >= 0")
        return self

    def as_array(self) -> np.ndarray:
        """``[a, b, c]``, shape (3,)."""
        return np.array([self.inertia_kgm2, self.damping_Nms, self.stiffness_Nm])


@dataclass(frozen=True)
class CarimaModel:
    """Discrete model ``A(z^-1) y(t) = B(z^-1) u(t-1)`` at sample time ``sample_time_s``.

    ``a`` = [1, a1, ..., a_na] (monic), ``b`` = [b0, ..., b_nb]; the one-sample delay of the
    zero-order hold is the ``u(t-1)`` (dead time d = 0 beyond it).
    """

    a: np.ndarray
    b: np.ndarray
    sample_time_s: float


def discretize_zoh(model: SisoModel, sample_time_s: float) -> CarimaModel:
    """Zero-order-hold discretisation of ``1 / (a s^2 + b s + c)``.

    Computed in closed form from the matrix exponential of the companion state-space model
    (x = [q, q']), so that the tests can check it against ``scipy.signal.cont2discrete``.
    """
    from scipy.linalg import expm

    if not (sample_time_s > 0.0 and math.isfinite(sample_time_s)):
        raise ValueError(f"sample_time_s = {sample_time_s!r}: must be finite and > 0")
    model.validate()
    a, b, c = model.as_array()
    # Augmented exponential [[A, B], [0, 0]] gives Phi = e^{A Ts} and Gamma = int e^{As} B ds.
    aug = np.zeros((3, 3))
    aug[0, 1] = 1.0
    aug[1, 0] = -c / a
    aug[1, 1] = -b / a
    aug[1, 2] = 1.0 / a
    ex = expm(aug * sample_time_s)
    phi, gam = ex[:2, :2], ex[:2, 2]
    # y = [1 0] x: H(z) = (G1 z + (Phi12 G2 - Phi22 G1)) / (z^2 - tr z + det).
    den = np.array([1.0, -np.trace(phi), np.linalg.det(phi)])
    num = np.array([gam[0], phi[0, 1] * gam[1] - phi[1, 1] * gam[0]])
    return CarimaModel(a=den, b=num, sample_time_s=sample_time_s)


def _series_divide(num: np.ndarray, den: np.ndarray, n_terms: int) -> np.ndarray:
    """First ``n_terms`` coefficients of the power series num(z^-1)/den(z^-1), den monic."""
    out = np.zeros(n_terms)
    rem = np.zeros(n_terms + len(den))
    rem[: min(len(num), len(rem))] = num[: len(rem)]
    for i in range(n_terms):
        out[i] = rem[i]
        rem[i : i + len(den)] -= out[i] * den
    return out


def _shift_remainder(full: np.ndarray, head: np.ndarray, den: np.ndarray, j: int) -> np.ndarray:
    """``(full - head * den) z^j``: the remainder of a Diophantine split, as coefficients."""
    prod = np.convolve(head, den)
    n = max(len(full), len(prod))
    diff = np.zeros(n)
    diff[: len(full)] += full
    diff[: len(prod)] -= prod
    scale = max(np.abs(full).max(), np.abs(prod).max(), 1e-300)
    # A non-finite scale is an overflow, not a precision loss: the caller checks that the
    # predictors are finite and refuses the model with its values (_overflow_error).
    if math.isfinite(scale) and np.any(np.abs(diff[:j]) > 1e-9 * scale):
        raise ValueError("model is numerically ill-conditioned for this sample time (the "
                         "Diophantine recursion lost precision): check the model's a, b, c")
    rem = diff[j:]
    return rem if len(rem) else np.zeros(1)


def _pow10(x: float) -> str:
    """``10^x`` for a message: whole powers below a million, else 3 digits."""
    return f"10^{x:.0f}" if abs(x) < 1e6 else f"10^({x:.3g})"


def _overflow_error(model: SisoModel, params: GpcParams, what: str) -> ValueError:
    """The refusal of a valid model whose predictions overflow at this sample time (built,
    not raised): names the model's a, b, c, what is not finite and why."""
    a, b, c = model.inertia_kgm2, model.damping_Nms, model.stiffness_Nm
    ts, n2 = params.sample_time_s, params.n2
    why = []
    # the unstable pole of a s^2 + b s + c (c < 0), 1/s, in a form that neither cancels nor
    # overflows: s = -2c / (b + sqrt(b^2 - 4ac)); its growth in powers of 10 per sample
    s_max = (-2.0 * c / (b + math.hypot(b, 2.0 * math.sqrt(a) * math.sqrt(-c)))
             if c < 0.0 else 0.0)
    decades = s_max * ts / math.log(10.0)
    if decades * n2 > 30.0:  # a growth that matters (False for NaN)
        why.append(f"its unstable pole s = {s_max:.3g} 1/s grows x{_pow10(decades)} per sample, "
                   f"x{_pow10(decades * n2)} over n2 = {n2} samples of {ts!r} s (floats end at "
                   "1e308): |stiffness_Nm| / inertia_kgm2 is far too large")
    gain = ts / a * ts * n2 * n2 / 2.0  # double-integrator response to 1 N m over n2 samples
    if gain > 1e150:
        why.append(f"the response to 1 N m, about sample_time_s^2 n2^2 / (2 inertia_kgm2) = "
                   f"{gain:.3g} rad, squared in G^T G, is beyond float range: inertia_kgm2 is "
                   "far too small")
    if b / a * ts > 1e100:
        why.append(f"damping_Nms / inertia_kgm2 = {b / a:.3g} 1/s is far too large for the "
                   "matrix exponential at this sample time")
    if not why:
        why.append("the coefficients are too extreme for floating-point arithmetic at this "
                   "sample time and horizon")
    return ValueError(
        f"model.inertia_kgm2 = {a!r}, model.damping_Nms = {b!r}, model.stiffness_Nm = {c!r}: "
        f"model is numerically ill-conditioned for this sample time: {what} is not finite "
        f"({'; '.join(why)}); check the identified model, or shorten n2 or sample_time_s")


@dataclass(frozen=True)
class GpcParams:
    """GPC+I tuning for one joint. Times in s, command limits in the command's unit (N m)."""

    sample_time_s: float = 0.01
    n1: int = 1
    n2: int = 22
    nu: int = 2
    lambda_: float = 1.0e-5
    t_filter: tuple[float, ...] = ()  # discrete poles p of T(z^-1) = prod(1 - p z^-1), 0 <= p < 1
    ki_Nm_per_rad_s: float = 0.0  # integral compensator gain on the tracking error
    u_min: float = -math.inf
    u_max: float = math.inf

    def validate(self) -> GpcParams:
        """Return self, or raise ValueError naming the parameter, its value and the rule."""
        rules: list[tuple[str, object, bool, str]] = [
            ("sample_time_s", self.sample_time_s,
             math.isfinite(self.sample_time_s) and self.sample_time_s > 0, "must be finite and > 0"),
            ("n1", self.n1, isinstance(self.n1, int) and self.n1 >= 1, "must be an integer >= 1"),
            ("n2", self.n2, isinstance(self.n2, int) and self.n2 >= self.n1, "must be an integer >= n1"),
            ("nu", self.nu, isinstance(self.nu, int) and 1 <= self.nu <= self.n2,
             "must be an integer with 1 <= nu <= n2"),
            ("lambda", self.lambda_, math.isfinite(self.lambda_) and self.lambda_ >= 0, "must be finite and >= 0"),
            ("t_filter", self.t_filter, all(math.isfinite(p) and 0.0 <= p < 1.0 for p in self.t_filter),
             "every pole must lie in [0, 1)"),
            ("ki", self.ki_Nm_per_rad_s, math.isfinite(self.ki_Nm_per_rad_s) and self.ki_Nm_per_rad_s >= 0,
             "must be finite and >= 0"),
            ("u_min/u_max", (self.u_min, self.u_max), self.u_min < self.u_max,
             "u_min must be < u_max"),
        ]
        for name, value, ok, rule in rules:
            if not ok:
                raise ValueError(f"GPC parameter {name} = {value!r}: {rule}")
        return self


@dataclass(frozen=True)
class GpcDesign:
    """The unconstrained GPC law precomputed from a model, as filtered-signal polynomials.

    ``du(t) = k . w(t+N1..t+N2) - sy . [yf(t), yf(t-1), ...] - su . [duf(t-1), duf(t-2), ...]``
    with ``yf = y / T`` and ``duf = du / T``.
    """

    model: SisoModel
    params: GpcParams
    carima: CarimaModel
    t_poly: np.ndarray  # T(z^-1), monic
    g_matrix: np.ndarray  # (N2-N1+1, Nu) step-response matrix
    k: np.ndarray  # (N2-N1+1,) first row of (G^T G + lambda I)^-1 G^T
    f_polys: np.ndarray  # (N2-N1+1, nf) predictor polynomials F_j acting on yf(t), yf(t-1), ...
    gamma_polys: np.ndarray  # (N2-N1+1, ng) Gamma_j acting on duf(t-1), duf(t-2), ...
    sy: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]
    su: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]

    @classmethod
    def build(cls, model: SisoModel, params: GpcParams) -> GpcDesign:
        """Design from a SISO model; raises ValueError on an invalid model or parameters.

        A valid model whose predictions overflow at this sample time and horizon (e.g. a tiny
        inertia a against c < 0) is refused naming the model's a, b, c; an ill-conditioned
        ``G^T G + lambda I`` naming it, its condition number, lambda and nu.
        """
        params.validate()
        model.validate()
        # Overflow / invalid values are expected from extreme models: every result below is
        # checked for finiteness and refused by name, so numpy's warnings would only be noise.
        with np.errstate(over="ignore", invalid="ignore"):
            return cls._build(model, params)

    @classmethod
    def _build(cls, model: SisoModel, params: GpcParams) -> GpcDesign:
        carima = discretize_zoh(model, params.sample_time_s)
        if not (np.all(np.isfinite(carima.a)) and np.all(np.isfinite(carima.b))):
            raise _overflow_error(model, params, "the ZOH-discretised model")
        t_poly = np.array([1.0])
        for p in params.t_filter:
            t_poly = np.convolve(t_poly, [1.0, -p])
        a_tilde = np.convolve(carima.a, [1.0, -1.0])
        step = _series_divide(np.convolve(carima.b, [1.0]), a_tilde, params.n2)
        if not np.all(np.isfinite(step)):
            raise _overflow_error(model, params, f"the step response over n2 = {params.n2} "
                                  "samples (the matrix G)")
        rows = params.n2 - params.n1 + 1
        f_list, g_list = [], []
        # E_j is the first j terms of the series T / A~, whatever j: computed once (the same
        # numbers, bit for bit, as dividing again for every j; the design 13 -> 8 ms at N2 =
        # 100, which matters for a design built beside a running 1 kHz loop, adaptation).
        e_all = _series_divide(t_poly, a_tilde, params.n2)
        for j in range(params.n1, params.n2 + 1):
            e_j = e_all[:j]  # T = E_j A~ + z^-j F_j
            f_list.append(_shift_remainder(t_poly, e_j, a_tilde, j))
            eb = np.convolve(e_j, carima.b)
            gp_j = _series_divide(eb, t_poly, j)  # E_j B = G'_j T + z^-j Gamma_j
            g_list.append(_shift_remainder(eb, gp_j, t_poly, j))
        f_polys = _stack(f_list)
        gamma_polys = _stack(g_list)
        if not (np.all(np.isfinite(f_polys)) and np.all(np.isfinite(gamma_polys))):
            raise _overflow_error(model, params, "the predictor polynomials F_j, Gamma_j")
        g_matrix = np.zeros((rows, params.nu))
        for r, j in enumerate(range(params.n1, params.n2 + 1)):
            for col in range(params.nu):
                if j - 1 - col >= 0:
                    g_matrix[r, col] = step[j - 1 - col]
        h = g_matrix.T @ g_matrix + params.lambda_ * np.eye(params.nu)
        if not np.all(np.isfinite(h)):
            raise _overflow_error(model, params, "G^T G + lambda I")
        try:
            cond = float(np.linalg.cond(h))
        except np.linalg.LinAlgError as exc:  # not expected once h is finite
            cond, detail = math.inf, f"; {exc}"
        else:
            detail = ""
        if not math.isfinite(cond) or cond > 1e14:
            raise ValueError(
                f"GPC design is ill-conditioned (cond(G^T G + lambda I) = {cond:.3g} > 1e14 "
                f"with lambda = {params.lambda_!r}, nu = {params.nu}{detail}): "
                "increase lambda or reduce nu"
            )
        k = np.linalg.solve(h, g_matrix.T)[0]
        sy, su = k @ f_polys, k @ gamma_polys
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(sy)) and np.all(np.isfinite(su))):
            raise _overflow_error(model, params, "the control law (k, sy, su)")
        design = cls(model, params, carima, t_poly, g_matrix, k, f_polys, gamma_polys)
        object.__setattr__(design, "sy", sy)
        object.__setattr__(design, "su", su)
        return design

    def rst(self) -> tuple[np.ndarray, float, float]:
        """The paper's controller polynomials ``([s0, s1, s2], r1, r2)`` (T = 1 only).

        ``u(t) = -r1 u(t-1) - r2 u(t-2) + s0 y(t) + s1 y(t-1) + s2 y(t-2) + k . w``.
        """
        if len(self.t_poly) != 1:
            raise ValueError("rst() gives the paper's 5-number form only for T = 1")
        gamma = float(self.su[0])
        return -self.sy.copy(), -(1.0 - gamma), -gamma

    def closed_loop_poles(self, plant: SisoModel | None = None) -> np.ndarray:
        """Poles (z-plane, complex) of the linear closed loop: this design's GPC + I on
        ``plant`` (default: the design's own model), unsaturated, at the design's sample time.

        GPC part: ``R Delta u_gpc = -S y`` (+ reference terms), with ``R = T + z^-1 su(z^-1)``
        and ``S = sy(z^-1)`` (the law of :class:`GpcIController` multiplied through by T).
        Integral compensator in parallel: ``Delta u_i = ki Ts z^-1 (w - y)`` (forward Euler, the
        integral used at t holds the errors up to t-1). Plant ``A y = z^-1 B u`` with
        ``u = u_gpc + u_i``. Eliminating u gives the characteristic polynomial in z^-1

            ``R A Delta + z^-1 B S + z^-2 ki Ts B R``

        whose roots in z are returned. With ki = 0 it is the GPC's loop alone.
        """
        carima = self.carima if plant is None else discretize_zoh(plant, self.params.sample_time_s)
        r = np.zeros(max(len(self.t_poly), len(self.su) + 1))
        r[: len(self.t_poly)] += self.t_poly
        r[1 : 1 + len(self.su)] += self.su
        r_delta = np.convolve(r, [1.0, -1.0])
        char = _poly_add(np.convolve(carima.a, r_delta),
                         np.concatenate(([0.0], np.convolve(carima.b, self.sy))))
        ki_ts = self.params.ki_Nm_per_rad_s * self.params.sample_time_s
        if ki_ts != 0.0:
            char = _poly_add(char, np.concatenate(([0.0, 0.0], ki_ts * np.convolve(carima.b, r))))
        return np.roots(char)

    @property
    def preview_samples(self) -> int:
        """Future reference samples the law uses: w(t+1) .. w(t+N2)."""
        return self.params.n2


def check_closed_loop_stable(
    design: GpcDesign | GpcParams,
    model: SisoModel | None = None,
    sample_time_s: float | None = None,
    max_abs_pole: float = 1.0 - 1e-6,
) -> np.ndarray:
    """Poles of the designed linear loop (GPC + I on the joint's SISO model, see
    :meth:`GpcDesign.closed_loop_poles`), or ValueError when one has ``|z| >= max_abs_pole``.

    ``design``: a built design (``model``: the plant to close the loop on, default the design's
    model), or GpcParams with ``model`` required (built here; ``sample_time_s`` replaces the
    params' if given). The message names the tuning (ki, lambda, n1, n2, nu, t_filter), the
    model, the sample time and the largest pole magnitude. The default margin 1e-6 refuses
    loops so close to the unit circle that rounding decides their stability.
    """
    if isinstance(design, GpcParams):
        if model is None:
            raise ValueError("check_closed_loop_stable: GpcParams need a model")
        params = design if sample_time_s is None else replace(design, sample_time_s=sample_time_s)
        built, plant = GpcDesign.build(model, params), model
    else:
        built, plant = design, (design.model if model is None else model)
        if sample_time_s is not None and sample_time_s != design.params.sample_time_s:
            raise ValueError(f"check_closed_loop_stable: sample_time_s = {sample_time_s!r} differs "
                             f"from the design's {design.params.sample_time_s!r}")
    poles = built.closed_loop_poles(plant)
    worst = float(np.max(np.abs(poles))) if len(poles) else 0.0
    if not worst < max_abs_pole:  # also refuses NaN
        p = built.params
        raise ValueError(
            f"GPC closed loop is unstable: largest |pole| = {worst:.6g} >= {max_abs_pole!r} "
            f"with ki = {p.ki_Nm_per_rad_s!r}, lambda = {p.lambda_!r}, n1 = {p.n1}, n2 = {p.n2}, "
            f"nu = {p.nu}, t_filter = {tuple(p.t_filter)!r} on model (a, b, c) = "
            f"({plant.inertia_kgm2!r}, {plant.damping_Nms!r}, {plant.stiffness_Nm!r}) at "
            f"sample_time_s = {p.sample_time_s!r}")
    return poles


def _pad(p: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n)
    out[: len(p)] = p
    return out


def _stack(polys: list[np.ndarray]) -> np.ndarray:
    width = max(len(p) for p in polys)
    out = np.zeros((len(polys), width))
    for i, p in enumerate(polys):
        out[i, : len(p)] = p
    return out


def _poly_add(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    n = max(len(p), len(q))
    out = np.zeros(n)
    out[: len(p)] += p
    out[: len(q)] += q
    return out


@dataclass(frozen=True)
class ControlOutput:
    """One control sample. ``u`` is the saturated command (N m); the parts add up to it unless
    ``saturated``."""

    u: float
    saturated: bool
    u_feedback: float
    u_integral: float
    #: Non-empty when the controller found a non-finite internal value after this step and
    #: reset itself (names the value; the command then holds the last good one, see step()).
    reset_reason: str = ""


_new_output = record_maker(ControlOutput)


class JointController(Protocol):
    """What a controller node drives: one sample in, one command out."""

    preview_samples: int
    sample_time_s: float

    def reset(self, y_rad: float, u: float | None = None) -> None: ...

    def step(self, y_rad: float, w_rad: np.ndarray, u_ff: float = 0.0,
             limits: tuple[float, float] | None = None) -> ControlOutput: ...

    def step_applied(self, y_rad: float, w_rad: np.ndarray, u_ff: float,
                     u_applied: float) -> ControlOutput: ...

    def take_over(self, old: Any) -> None: ...


def check_take_over(new: Any, old: Any) -> None:
    """``new.take_over(old)`` is possible: the same controller type and sample time (the
    signal memory is per sample); TypeError / ValueError naming what differs."""
    if type(old) is not type(new):
        raise TypeError(f"take_over: old is a {type(old).__name__}, expected "
                        f"{type(new).__name__} (use reset(y, u) across controller types)")
    if old.sample_time_s != new.sample_time_s:
        raise ValueError(f"take_over: old sample_time_s = {old.sample_time_s!r} differs from "
                         f"{new.sample_time_s!r}: the signal memory is per sample")


_F64 = np.dtype(np.float64)


@kernel
def _gpc_kernel(k: np.ndarray, w: np.ndarray, n1: int, n2: int, yf: np.ndarray, duf: np.ndarray,
                sy: np.ndarray, su: np.ndarray, t_tail: np.ndarray, y: float, u_ff: float,
                u_gpc: float, u_i: float, ki_ts: float, u_min: float, u_max: float, b_lo: float,
                b_hi: float) -> tuple[int, float, bool, float, float, float, float, float,
                                      float, float]:
    """One GPC+I sample (:meth:`GpcIController._step`); updates the filtered histories ``yf``
    and ``duf`` in place.

    Returns (ok, u_sat, saturated, u_fb, u_i_now, u_mem, u_i_mem, u_i_next, kw, w0): ok = -1
    for a non-finite input (nothing changed), 0 for a non-finite state after the step (the
    caller recovers), 1 otherwise; u_mem and u_i_mem are the GPC's remembered command and the
    integral to keep, u_i_next the integral before its bounds, kw = k . w, w0 = w(t)."""
    kw = float(np.dot(k, w[n1:n2 + 1]))
    w0 = float(w[0])
    if not math.isfinite(y + kw + w0 + u_ff):
        return -1, 0.0, False, 0.0, 0.0, u_gpc, u_i, u_i, kw, w0
    # yf(t) = y(t) - sum_i t_i yf(t-i)
    nt = t_tail.size
    yf[1:] = yf[:-1]
    yf[0] = y - float(np.dot(t_tail, yf[1:nt + 1])) if nt else y
    # sy and su cover every entry of yf and duf (padded with zeros, and 0 * NaN = NaN):
    # a non-finite entry anywhere makes `free` non-finite, which the test below sees.
    free = float(np.dot(sy, yf)) + float(np.dot(su, duf))
    du = kw - free
    u_fb = u_gpc + du
    err = w0 - y
    u_i_next = u_i + ki_ts * err
    u_total = u_fb + u_i + u_ff
    u_sat = min(max(u_total, u_min), u_max)
    saturated = u_sat != u_total
    if saturated:
        # Anti-windup: the GPC remembers what it could apply; the integrator freezes when
        # its growth would push the command further into the limit.
        u_fb = u_sat - u_i - u_ff
        if (u_total > u_max and err > 0) or (u_total < u_min and err < 0):
            u_i_next = u_i
    # Hard bounds (beyond the anti-windup above, which only freezes) so that no finite input
    # winds the state to absurd values: the integral within the command range (an integral
    # beyond it is wind-up whatever its cause); the GPC's remembered command within that
    # range widened by its width on each side, so that it can still cancel an integral and
    # a feedforward anywhere in the range (clamping it to the range itself would leave the
    # loop without authority while the integral sits at the opposite limit). Neither binds
    # in normal operation. Written so that a NaN fails both tests and passes through.
    width = b_hi - b_lo
    u_mem = u_fb
    if u_mem < b_lo - width:
        u_mem = b_lo - width
    elif u_mem > b_hi + width:
        u_mem = b_hi + width
    u_i_mem = u_i_next
    if u_i_mem < b_lo:
        u_i_mem = b_lo
    elif u_i_mem > b_hi:
        u_i_mem = b_hi
    du_applied = u_mem - u_gpc
    # duf(t) = du(t) - sum_i t_i duf(t-i): shift so duf[0] is the newest (t-1 next step).
    acc = du_applied - float(np.dot(t_tail, duf[:nt])) if nt else du_applied
    duf[1:] = duf[:-1]
    duf[0] = acc
    # One finiteness test for the whole state (free: yf and the old duf; acc: the new
    # duf[0]), the values before the bounds (an Inf clamped to a limit is still a fault)
    # and the command. A sum of finite values can overflow only near 1e308, which is as
    # unusable as an Inf.
    ok = 1 if math.isfinite(free + acc + u_fb + u_i_next + u_sat) else 0
    return ok, u_sat, saturated, u_fb, u_i, u_mem, u_i_mem, u_i_next, kw, w0


class GpcIController:
    """GPC + integral compensator for one joint. Allocation-free per step.

    ``step(y, w)`` with ``w[0] = w(t)`` and ``w[j] = w(t + j Ts)`` for j = 1..N2.
    """

    def __init__(self, model: SisoModel, params: GpcParams) -> None:
        self.design = GpcDesign.build(model, params)
        self.params = params
        self.sample_time_s = params.sample_time_s
        self.preview_samples = params.n2
        d = self.design
        self._k = np.ascontiguousarray(d.k, dtype=np.float64)  # one layout for np.dot
        self._t = d.t_poly
        nt = len(d.t_poly) - 1
        # Histories long enough for both the predictor polynomials and the 1/T filters.
        self._sy = _pad(d.sy, max(len(d.sy), nt + 1))
        self._su = _pad(d.su, max(len(d.su), nt, 1))
        self._yf = np.zeros(len(self._sy))  # yf(t), yf(t-1), ...
        self._duf = np.zeros(len(self._su))  # duf(t-1), duf(t-2), ...
        self._t_tail = d.t_poly[1:].copy()  # t1 .. t_nt
        self._ki_ts = params.ki_Nm_per_rad_s * params.sample_time_s  # N m/rad per sample
        self.reset(0.0)

    def reset(self, y_rad: float, u: float | None = None) -> None:
        """Start from rest at angle ``y_rad``. With ``u`` (taking over from another
        controller) the first command before feedforward continues from it: bumpless."""
        u = 0.0 if u is None else u
        gain_t = float(self._t.sum())  # T(1): the steady state of 1/T is y / T(1)
        self._yf[:] = y_rad / gain_t
        self._duf[:] = 0.0
        self._u_gpc = float(u)
        self._u_i = 0.0
        self._y_last = float(y_rad)  # last measured angle, rad
        self._u_last = float(u)  # last command before feedforward, N m

    @property
    def integral(self) -> float:
        """Integral compensator state, N m."""
        return self._u_i

    def take_over(self, old: GpcIController) -> None:
        """Continue from ``old``'s signal memory: a run-time retune replacing ``old`` (same
        joint, same sample time) by this controller, without a bump in the command.

        Same T polynomial and history lengths (a change of lambda, horizons, Nu, ki, limits or
        model coefficients): the filtered angle history ``y/T``, the filtered increment history
        ``du/T``, the GPC's remembered command and the integrator are copied; they mean the
        same for both designs, so the first command differs from what ``old`` would have sent
        only by the change of the law's gains. Different T: the GPC's remembered command and the
        integrator (not filtered by T) are copied, and the histories restart at rest at the
        last angle (as :meth:`reset`): the raw past they came from is not kept. Changing T on
        a moving leg bumps the command in any case: at 1 kHz on the knee (T 0.975^3 -> 0.95^2,
        mid-swing, sensor noise on) histories rebuilt exactly from the whole raw past still
        gave a 47 N m step, the restart 78 N m, against a p99 step of 3.4 N m. Change T at rest.
        The integrator and the remembered command are then bounded as in :meth:`step`.
        Raises TypeError for another controller type, ValueError for another sample time.
        """
        check_take_over(self, old)
        same_t = old._t.shape == self._t.shape and bool(np.all(old._t == self._t))
        if same_t and old._yf.shape == self._yf.shape and old._duf.shape == self._duf.shape:
            self._yf[:] = old._yf
            self._duf[:] = old._duf
        else:
            # The raw past the filtered histories came from is not kept, so they cannot be
            # rebuilt for the new T: restart them at rest at the last angle, as reset() does.
            self.reset(old._y_last, old._u_gpc)
        lo, hi = self.params.u_min, self.params.u_max  # the bounds of step()
        self._u_gpc = min(max(old._u_gpc, lo - (hi - lo)), hi + (hi - lo))
        self._u_i = min(max(old._u_i, lo), hi)
        self._y_last = old._y_last
        self._u_last = old._u_last

    def step(self, y_rad: float, w_rad: np.ndarray, u_ff: float = 0.0,
             limits: tuple[float, float] | None = None) -> ControlOutput:
        """One sample: measured angle ``y_rad`` (rad), reference ``w_rad`` (N2+1,) rad,
        feedforward ``u_ff`` N m. ``limits``: (lo, hi) N m, this sample's command range in
        place of (``params.u_min``, ``params.u_max``), e.g. what a voltage-limited drive can
        deliver at the joint's speed; saturation and anti-windup act against it.

        State guards: the integrator is clamped to (lo, hi) and the GPC's remembered command to
        that range widened by its width on each side, so no finite input, however absurd, winds
        them up. If any
        internal value is non-finite after the step (a NaN in the histories, an overflow), the
        controller resets itself from ``y_rad`` holding its last good command before
        feedforward (``reset(y_rad, u_last)``), returns that command plus ``u_ff`` within
        (lo, hi) and names the value in ``reset_reason``.
        """
        p = self.params
        u_min, u_max = (p.u_min, p.u_max) if limits is None else limits
        return self._step(y_rad, w_rad, u_ff, u_min, u_max, u_min, u_max)

    def step_applied(self, y_rad: float, w_rad: np.ndarray, u_ff: float,
                     u_applied: float) -> ControlOutput:
        """One sample in which ``u_applied`` (N m, feedforward included) was applied whatever
        this controller would have sent: a lost state, over which the plant held its last
        command. The memory books the applied command (as the anti-windup books a saturated
        one), the integrator integrates the error unless that pushes further from it, and the
        state's hard bounds stay those of the controller's own range (not the single value)."""
        p = self.params
        return self._step(y_rad, w_rad, u_ff, u_applied, u_applied, p.u_min, p.u_max)

    def _step(self, y_rad: float, w_rad: np.ndarray, u_ff: float, u_min: float, u_max: float,
              b_lo: float, b_hi: float) -> ControlOutput:
        """step() with the command limits (u_min, u_max) and the state bounds (b_lo, b_hi)."""
        p = self.params
        if type(w_rad) is not np.ndarray or w_rad.dtype != _F64 or not w_rad.flags.c_contiguous:
            # one memory layout for the dot products: BLAS sums a strided vector in another
            # order than a contiguous one (last-bit differences between callers otherwise)
            w_rad = np.ascontiguousarray(w_rad, dtype=np.float64)
        ok, u_sat, saturated, u_fb, u_i_now, u_mem, u_i_mem, u_i_next, kw, w0 = _gpc_kernel(
            self._k, w_rad, p.n1, p.n2, self._yf, self._duf, self._sy, self._su, self._t_tail,
            float(y_rad), float(u_ff), self._u_gpc, self._u_i, self._ki_ts, float(u_min),
            float(u_max), float(b_lo), float(b_hi))  # floats: one compiled signature
        if ok < 0:
            raise ValueError(f"GPC input not finite: y_rad = {y_rad!r}, reference w(t) = {w0!r}, "
                             f"k . w = {kw!r}, u_ff = {u_ff!r} (state unchanged)")
        self._u_gpc = u_mem
        self._u_i = u_i_mem
        if not ok:
            return self._recover(y_rad, u_ff, u_min, u_max, u_fb, u_i_next)
        self._y_last = y_rad
        self._u_last = u_sat - u_ff
        return _new_output(u_sat, saturated, u_fb, u_i_now, "")

    def _recover(self, y_rad: float, u_ff: float, u_min: float, u_max: float, u_fb: float,
                 u_i: float) -> ControlOutput:
        """Reset after a non-finite state: name what was non-finite (``u_fb``, ``u_i``: the
        remembered command and the integral before their bounds), restart from ``y_rad`` with
        the last good command, and return that command (plus ``u_ff``) within limits."""
        bad = [f"{name}[{i}] = {v!r}" for name, arr in (("yf", self._yf), ("duf", self._duf))
               for i, v in enumerate(arr.tolist()) if not math.isfinite(v)]
        bad += [f"{name} = {v!r}" for name, v in (("u_gpc", u_fb), ("u_i", u_i))
                if not math.isfinite(v)]
        what = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
        if not what:
            what = "the command (overflow beyond float range)"
        u_hold = self._u_last
        u = min(max(u_hold + u_ff, u_min), u_max)
        if not math.isfinite(u):  # infinite limits and an absurd feedforward
            u = min(max(u_hold, u_min), u_max)
        self.reset(y_rad, u_hold)
        reason = (f"GPC state not finite ({what}): reset from y = {y_rad!r} rad, holding "
                  f"u = {u_hold!r} N m before feedforward")
        return ControlOutput(u=u, saturated=u != u_hold + u_ff, u_feedback=u_hold, u_integral=0.0,
                             reset_reason=reason)


def reference_feedforward(
    phi: np.ndarray, model: SisoModel, joint_index: int, w_rad: np.ndarray, dt_s: float
) -> np.ndarray:
    """Torque the stage-1 model needs along the reference minus what the SISO model explains.

    ``w_rad``: (m, 2) reference of both joints on a uniform grid of step ``dt_s`` (m >= 3).
    Returns (m,) N m: ``tau_j(w, w', w''; phi) - (a w_j'' + b w_j' + c w_j)``. The GPC sees
    the SISO model, so adding this to its command cancels (to model accuracy) the gravity
    nonlinearity, the coupling from the other joint and the Coulomb friction it cannot model.
    """
    w = np.asarray(w_rad, dtype=float)
    if w.ndim != 2 or w.shape[1] != 2 or w.shape[0] < 3:
        raise ValueError(f"w_rad has shape {w.shape}: expected (m >= 3, 2)")
    dw = np.gradient(w, dt_s, axis=0, edge_order=2)
    ddw = np.gradient(dw, dt_s, axis=0, edge_order=2)
    tau = inverse_dynamics(np.asarray(phi, dtype=float), w, dw, ddw)[:, joint_index]
    a, b, c = model.as_array()
    j = joint_index
    return tau - (a * ddw[:, j] + b * dw[:, j] + c * w[:, j])



def feedforward_command(
    phi: np.ndarray, model: SisoModel, joint_index: int, w_rad: np.ndarray, dt_s: float
) -> float:
    """Feedforward for the coming sample, N m: the mean of :func:`reference_feedforward` at
    ``t`` and ``t + dt`` (the command is held over that interval).

    ``w_rad``: (m >= 4, 2) reference of both joints at ``t, t+dt, ...``. Computed on floats
    with the same stencils as ``numpy.gradient(..., edge_order=2)`` on the first four samples
    (tested equal to :func:`reference_feedforward`): this runs once per joint per control
    sample, where numpy's per-call overhead would dominate.
    """
    p = tuple(float(x) for x in phi) if not isinstance(phi, tuple) else phi
    if type(w_rad) is not np.ndarray or w_rad.dtype != _F64:
        w_rad = np.asarray(w_rad, dtype=np.float64)
    return feedforward_point(p, model.inertia_kgm2, model.damping_Nms, model.stiffness_Nm,
                             joint_index, w_rad, dt_s)




# Paper (Section 4): horizons, models (Phi_1, Phi_2 in the order [a, b, c]) and the lambdas that
# actually reproduce the printed gains at Ts = 10 ms (model-notes.md: the printed lambdas 1e-4
# and 0.041 do not). Ki = 500 N m/(rad s): the notes' value, stable on the nonlinear leg.
PAPER_SAMPLE_TIME_S = 0.01
PAPER_GPC: dict[str, tuple[SisoModel, GpcParams]] = {
    "hip": (SisoModel(1.103, 1.79, 20.89),
            GpcParams(sample_time_s=PAPER_SAMPLE_TIME_S, n1=1, n2=22, nu=2, lambda_=1.0e-5,
                      ki_Nm_per_rad_s=500.0)),
    "knee": (SisoModel(0.0613, 0.3980, 1.6677),
             GpcParams(sample_time_s=PAPER_SAMPLE_TIME_S, n1=1, n2=17, nu=2, lambda_=1.41e-3,
                       ki_Nm_per_rad_s=500.0)),
}
# The paper's printed controller polynomials [s0, s1, s2, r1, r2] (Section 4).
PAPER_K_GPC: dict[str, tuple[float, ...]] = {
    "hip": (-8866.57, 15790.30, -7117.22, -0.6758, -0.3241),
    "knee": (-505.24, 877.01, -386.77, -0.677, -0.32),
}

# A design for 1 kHz (this project's, not the paper's), tuned on the emulated leg with the
# default actuators and sensors (bench/bench_core.py reproduces the figures): longer horizon
# (100 ms), Nu = 5, and the T observer polynomial so that the 0.01 deg angle noise does not
# become torque noise; used with the stage-1 reference feedforward. Measured there (identified
# models, 5 strides): RMSE 0.08 / 0.22 deg (hip / knee) after the first stride with RMS torque
# noise 1.82 / 0.10 N m, against 3.37 / 0.20 N m for the paper's 10 ms design. The models are the nominal linearisation
# about the mean gait posture (rotor inertia included); the identifier replaces them.
FAST_SAMPLE_TIME_S = 0.001
FAST_GPC: dict[str, tuple[SisoModel, GpcParams]] = {
    "hip": (SisoModel(1.42, 0.6, 20.0),
            GpcParams(sample_time_s=FAST_SAMPLE_TIME_S, n1=1, n2=100, nu=5, lambda_=1.0e-6,
                      t_filter=(0.95, 0.95), ki_Nm_per_rad_s=500.0)),
    "knee": (SisoModel(0.116, 0.25, 1.6),
             GpcParams(sample_time_s=FAST_SAMPLE_TIME_S, n1=1, n2=100, nu=5, lambda_=1.0e-7,
                       t_filter=(0.975, 0.975, 0.975), ki_Nm_per_rad_s=500.0)),
}
