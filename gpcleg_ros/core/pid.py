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

from gpcleg_ros.core.gpc import ControlOutput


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

    def step(self, y_rad: float, w_rad: np.ndarray, u_ff: float = 0.0,
             limits: tuple[float, float] | None = None) -> ControlOutput:
        """One sample: ``w_rad[0]`` is w(t) in rad. Returns the saturated command in N m.
        ``limits``: (lo, hi) N m, this sample's command range in place of (``params.u_min``,
        ``params.u_max``); saturation and the conditional integration act against it."""
        p = self.params
        u_min, u_max = (p.u_min, p.u_max) if limits is None else limits
        w0 = float(w_rad[0])
        if not math.isfinite(y_rad + w0 + u_ff):
            raise ValueError(f"PID input not finite: y_rad = {y_rad!r}, reference w(t) = {w0!r}, "
                             f"u_ff = {u_ff!r} (state unchanged)")
        e = w0 - y_rad
        e_prev = e if self._e_prev is None else self._e_prev
        self._d = self._pole * self._d + p.kd * p.n_filter * (e - e_prev)
        self._e_prev = e
        u_fb = p.kp * e + self._d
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
        return ControlOutput(u=u, saturated=saturated, u_feedback=u_fb, u_integral=i_now)


# Section 4 of the paper. The sample time is not stated; the paper's GPC gains are valid only
# at 10 ms (model-notes.md), so 10 ms is the default here too.
PAPER_PID: dict[str, PidParams] = {
    "hip": PidParams(sample_time_s=0.01, kp=200.0, ki=2.0, kd=5.0, n_filter=50.0),
    "knee": PidParams(sample_time_s=0.01, kp=50.0, ki=2.0, kd=1.0, n_filter=50.0),
}
