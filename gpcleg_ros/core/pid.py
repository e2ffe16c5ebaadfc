"""The paper's discrete PID baseline (Section 4), one joint, with anti-windup.

``C(z) = Kp + Ki Ts / (z - 1) + Kd N / (1 + N Ts / (z - 1))``: forward-Euler integrator and
derivative filter, exactly as printed. The filter pole is ``1 - N Ts``, so the form is stable
only for ``N Ts < 2`` (``N Ts = 0.5`` at the paper's gains and 10 ms, model-notes.md).
Anti-windup is conditional integration: the integrator holds while the command is saturated
and the error would drive it further into the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gpcleg_ros.core.gpc import ControlOutput, SisoModel, check_take_over, discretize_zoh


@dataclass(frozen=True)
class PidParams:
    """Gains in N m/rad (kp), N m/(rad s) (ki), N m s/rad (kd); filter N in 1/s."""

    sample_time_s: float = 0.01
    kp: float = 200.0
    ki: float = 2.0
    kd: float = 5.0
    n_filter: float = 50.0
    u_min: float = -math.inf
    u_max: float = math.inf

    def validate(self) -> PidParams:
        """Return self, or raise ValueError naming the parameter, its value and the rule."""
        for name in ("sample_time_s", "kp", "ki", "kd", "n_filter"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"PID parameter {name} = {value!r}: must be finite and >= 0")
        if self.sample_time_s <= 0:
            raise ValueError(f"PID parameter sample_time_s = {self.sample_time_s!r}: must be > 0")
        if not self.n_filter * self.sample_time_s < 2.0:
            raise ValueError(
                f"PID parameter n_filter = {self.n_filter!r}: n_filter * sample_time_s = "
                f"{self.n_filter * self.sample_time_s:g} must be < 2 (forward-Euler filter stability)"
            )
        if not self.u_min < self.u_max:
            raise ValueError(f"PID parameter u_min/u_max = ({self.u_min!r}, {self.u_max!r}): u_min must be < u_max")
        return self


class PidController:
    """Discrete PID on the tracking error ``e = w(t) - y(t)``; same interface as GPC+I."""

    preview_samples = 0

    def __init__(self, params: PidParams) -> None:
        self.params = params.validate()
        self.sample_time_s = params.sample_time_s
        self._pole = 1.0 - params.n_filter * params.sample_time_s
        self.reset(0.0)

    def reset(self, y_rad: float, u: float | None = None) -> None:
        """Zero error history and integrator. With ``u`` (taking over from another
        controller), the first command before feedforward is ``u``: bumpless transfer, the
        integrator absorbing what the proportional and derivative parts add."""
        self._i = 0.0
        self._d = 0.0
        self._e_prev: float | None = None
        self._bumpless_u: float | None = None if u is None else float(u)
        self._u_last = 0.0 if u is None else float(u)  # last command before feedforward, N m

    @property
    def integral(self) -> float:
        """Integrator state, N m."""
        return self._i

    def take_over(self, old: PidController) -> None:
        """Continue from ``old`` after a run-time retune (same joint, same sample time).

        Copied: the previous error (the derivative's memory) and the derivative filter's output
        as a filtered error rate, ``d / kd`` in rad/s, rescaled to this kd (exact when
        n_filter is unchanged: the filter state is proportional to kd). The integrator then
        absorbs the change of the proportional and derivative parts at the last error, so the
        command continues where ``old`` left it (the classical bumpless parameter change,
        Astrom & Hagglund, "PID Controllers: Theory, Design, and Tuning", 2nd ed., ISA 1995):
        ``i = i_old + (kp_old - kp) e_prev + (d_old - d)``, clamped to this controller's
        limits. Raises TypeError for another controller type, ValueError for another sample
        time.
        """
        check_take_over(self, old)
        p, po = self.params, old.params
        self._e_prev = old._e_prev
        self._u_last = old._u_last
        self._bumpless_u = old._bumpless_u  # old not stepped since reset(y, u): carry that
        rate = old._d / po.kd if po.kd > 0.0 else 0.0  # filtered de/dt, rad/s
        self._d = p.kd * rate
        i = old._i
        if old._e_prev is not None:
            i += (po.kp - p.kp) * old._e_prev + (old._d - self._d)
        self._i = min(max(i, p.u_min), p.u_max)

    def step(self, y_rad: float, w_rad: np.ndarray, u_ff: float = 0.0,
             limits: tuple[float, float] | None = None) -> ControlOutput:
        """One sample: ``w_rad[0]`` is w(t) in rad. Returns the saturated command in N m.
        ``limits``: (lo, hi) N m, this sample's command range in place of (``params.u_min``,
        ``params.u_max``); saturation and the conditional integration act against it.

        State guards: the integrator is clamped to (lo, hi), the derivative part to that range
        widened by its width on each side. If the integrator, the derivative state or the command is non-finite after the step, the controller resets itself from
        ``y_rad`` holding its last good command before feedforward (``reset(y_rad, u_last)``),
        returns that plus ``u_ff`` within (lo, hi), and names the value in ``reset_reason``.
        """
        p = self.params
        u_min, u_max = (p.u_min, p.u_max) if limits is None else limits
        return self._step(y_rad, w_rad, u_ff, u_min, u_max, u_min, u_max)

    def step_applied(self, y_rad: float, w_rad: np.ndarray, u_ff: float,
                     u_applied: float) -> ControlOutput:
        """One sample in which ``u_applied`` (N m, feedforward included) was applied whatever
        this controller would have sent (see GpcIController.step_applied); the state's hard
        bounds stay those of the controller's own range."""
        p = self.params
        return self._step(y_rad, w_rad, u_ff, u_applied, u_applied, p.u_min, p.u_max)

    def _step(self, y_rad: float, w_rad: np.ndarray, u_ff: float, u_min: float, u_max: float,
              b_lo: float, b_hi: float) -> ControlOutput:
        """step() with the command limits (u_min, u_max) and the state bounds (b_lo, b_hi)."""
        p = self.params
        w0 = float(w_rad[0])
        if not math.isfinite(y_rad + w0 + u_ff):
            raise ValueError(f"PID input not finite: y_rad = {y_rad!r}, reference w(t) = {w0!r}, "
                             f"u_ff = {u_ff!r} (state unchanged)")
        e = w0 - y_rad
        e_prev = e if self._e_prev is None else self._e_prev
        d_raw = self._pole * self._d + p.kd * p.n_filter * (e - e_prev)
        # Hard bound on the derivative part, as on the GPC's remembered command: the range
        # widened by its width on each side (never binds unless the output saturates anyway);
        # an absurd finite reference would otherwise leave an echo decaying only as pole^k.
        width = b_hi - b_lo
        d = d_raw
        if d < b_lo - width:
            d = b_lo - width
        elif d > b_hi + width:
            d = b_hi + width
        self._d = d
        self._e_prev = e
        u_fb = p.kp * e + d
        if self._bumpless_u is not None:
            self._i = self._bumpless_u - u_fb
            self._bumpless_u = None
        u_total = u_fb + self._i + u_ff
        u = min(max(u_total, u_min), u_max)
        saturated = u != u_total
        i_now = self._i
        # Forward Euler: the integral used now holds errors up to t-1.
        if not (saturated and ((u_total > u_max and e > 0) or (u_total < u_min and e < 0))):
            self._i += p.ki * p.sample_time_s * e
        # Hard bound: an integral beyond the command range is wind-up whatever its cause
        # (a NaN fails both tests and reaches the finiteness test below).
        i = self._i
        if i < b_lo:
            self._i = b_lo
        elif i > b_hi:
            self._i = b_hi
        # the values before their bounds: a clamped Inf is still a fault
        if not math.isfinite(i + d_raw + u):
            return self._recover(y_rad, u_ff, u_min, u_max, i, d_raw)
        self._u_last = u - u_ff
        return ControlOutput(u=u, saturated=saturated, u_feedback=u_fb, u_integral=i_now)

    def _recover(self, y_rad: float, u_ff: float, u_min: float, u_max: float,
                 i: float, d: float) -> ControlOutput:
        """Reset after a non-finite state (``i``, ``d``: the integral and the derivative part
        before their bounds); see :meth:`step`."""
        bad = [f"{name} = {v!r}" for name, v in (("integral", i), ("derivative", d))
               if not math.isfinite(v)]
        what = ", ".join(bad) or "the command (overflow beyond float range)"
        u_hold = self._u_last
        u = min(max(u_hold + u_ff, u_min), u_max)
        if not math.isfinite(u):
            u = min(max(u_hold, u_min), u_max)
        self.reset(y_rad, u_hold)
        reason = (f"PID state not finite ({what}): reset from y = {y_rad!r} rad, holding "
                  f"u = {u_hold!r} N m before feedforward")
        return ControlOutput(u=u, saturated=u != u_hold + u_ff, u_feedback=u_hold, u_integral=0.0,
                             reset_reason=reason)


def pid_closed_loop_poles(params: PidParams, model: SisoModel) -> np.ndarray:
    """Poles (z-plane) of the PID on ``model`` (ZOH-discretised at ``params.sample_time_s``
    with :func:`~gpcleg_ros.core.gpc.discretize_zoh`), linear and unsaturated.

    ``C(z) = kp + ki Ts / (z - 1) + kd N (z - 1) / (z - p)``, ``p = 1 - N Ts`` (module
    docstring), plant ``H(z) = (b0 z + b1) / (z^2 + a1 z + a2)``: the characteristic
    polynomial is ``(z - 1)(z - p) A(z) + [kp (z - 1)(z - p) + ki Ts (z - p) + kd N (z - 1)^2] B(z)``.
    """
    params.validate()
    c = discretize_zoh(model, params.sample_time_s)
    ts, n = params.sample_time_s, params.n_filter
    z1 = np.array([1.0, -1.0])
    zf = np.array([1.0, -(1.0 - n * ts)])
    if params.ki == 0.0:
        # No integral action: the integrator's (z - 1) cancels from C(z) (its state stays 0
        # whatever happens); kept, it would be a pole on the unit circle and refuse a P(D).
        den_c = zf
        num_c = np.polyadd(params.kp * zf, params.kd * n * z1)
    else:
        den_c = np.convolve(z1, zf)
        num_c = np.polyadd(np.polyadd(params.kp * den_c, params.ki * ts * zf),
                           params.kd * n * np.convolve(z1, z1))
    char = np.polyadd(np.convolve(den_c, c.a), np.convolve(num_c, c.b))
    return np.roots(char)


def check_pid_closed_loop_stable(params: PidParams, model: SisoModel,
                                 max_abs_pole: float = 1.0 - 1e-6) -> np.ndarray:
    """:func:`pid_closed_loop_poles`, or ValueError naming kp, ki, kd, n_filter, the model,
    the sample time and the largest pole magnitude when one has ``|z| >= max_abs_pole``."""
    poles = pid_closed_loop_poles(params, model)
    worst = float(np.max(np.abs(poles)))
    if not worst < max_abs_pole:
        raise ValueError(
            f"PID closed loop is unstable: largest |pole| = {worst:.6g} >= {max_abs_pole!r} with "
            f"kp = {params.kp!r}, ki = {params.ki!r}, kd = {params.kd!r}, n_filter = "
            f"{params.n_filter!r} on model (a, b, c) = ({model.inertia_kgm2!r}, "
            f"{model.damping_Nms!r}, {model.stiffness_Nm!r}) at sample_time_s = "
            f"{params.sample_time_s!r}")
    return poles


# Section 4 of the paper. The sample time is not stated; the paper's GPC gains are valid only
# at 10 ms (model-notes.md), so 10 ms is the default here too.
PAPER_PID: dict[str, PidParams] = {
    "hip": PidParams(sample_time_s=0.01, kp=200.0, ki=2.0, kd=5.0, n_filter=50.0),
    "knee": PidParams(sample_time_s=0.01, kp=50.0, ki=2.0, kd=1.0, n_filter=50.0),
}
