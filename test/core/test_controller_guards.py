"""Controller state guards (hard bounds, non-finite reset) and bumpless take-over on a retune."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S, GaitReference, hermite_resample
from gpcleg_ros.core.gpc import FAST_GPC, PAPER_GPC, GpcIController, JointController, discretize_zoh
from gpcleg_ros.core.pid import PAPER_PID, PidController
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams

JOINTS = ("hip", "knee")
HIP_LIMITS = (-74.16, 74.16)  # peak joint torque of the default hip drive, N m (docs/SAFETY.md)


def _absurd_preview(n: int) -> np.ndarray:
    """A preview resampled (cubic Hermite, as the nodes do) from points whose velocities are
    1e300 rad/s: finite, absurd, w values ~1e298 rad."""
    t_pts = np.array([0.0, 0.02, 0.04])
    q_pts = np.zeros((3, 1))
    v_pts = np.array([[0.0], [1e300], [-1e300]])
    w, _ = hermite_resample(t_pts, q_pts, v_pts, 0.01 + np.arange(n) * (0.03 / n))
    return w[:, 0]


@pytest.mark.parametrize("kind", ["gpc", "pid"])
def test_absurd_finite_reference_leaves_command_and_state_within_limits(kind: str) -> None:
    lo, hi = HIP_LIMITS
    if kind == "gpc":
        model, params = PAPER_GPC["hip"]
        ctl: GpcIController | PidController = GpcIController(model, replace(params, u_min=lo, u_max=hi))
    else:
        ctl = PidController(replace(PAPER_PID["hip"], u_min=lo, u_max=hi))
    n = ctl.preview_samples + 1
    absurd = _absurd_preview(n)
    assert np.all(np.isfinite(absurd)) and np.max(np.abs(absurd)) > 1e297
    rng = np.random.default_rng(0)
    for k in range(300):
        # absurd references (resampled, then 1e300 and -1e300 flat) among ordinary ones
        w = [absurd, np.full(n, 1e300), np.full(n, -1e300), np.full(n, 0.1)][k % 4]
        out = ctl.step(float(rng.normal(0.0, 0.3)), w)
        assert lo <= out.u <= hi and math.isfinite(out.u)
        assert lo <= ctl.integral <= hi
        if kind == "gpc":
            assert 3 * lo <= ctl._u_gpc <= 3 * hi  # the range widened by its width each side
            assert np.all(np.isfinite(ctl._yf)) and np.all(np.isfinite(ctl._duf))
    # Back to an ordinary reference, in closed loop on the joint's linear model: no wound-up
    # state to unwind, the loop leaves the limit and settles.
    c = discretize_zoh(PAPER_GPC["hip"][0], ctl.sample_time_s)
    y, u = [0.1, 0.1], [ctl._u_last, ctl._u_last]  # type: ignore[union-attr]
    for _ in range(400):
        y.append(-c.a[1] * y[-1] - c.a[2] * y[-2] + c.b[0] * u[-1] + c.b[1] * u[-2])
        out = ctl.step(y[-1], np.full(n, 0.1))
        u.append(out.u)
        assert out.reset_reason == ""
    assert lo < out.u < hi and not out.saturated
    if kind == "gpc":
        assert y[-1] == pytest.approx(0.1, abs=1e-3)


def test_absurd_reference_with_infinite_limits_never_gives_a_non_finite_command() -> None:
    """PAPER_GPC has no limits (+-inf): the state may grow, but an overflow is caught and
    reported, and the command stays finite."""
    model, params = PAPER_GPC["hip"]
    ctl = GpcIController(model, params)
    n = params.n2 + 1
    reasons = []
    for _ in range(100):
        out = ctl.step(0.0, np.full(n, 1e305))  # k . w ~ 2e307: u grows by that per sample
        assert math.isfinite(out.u)
        reasons.append(out.reset_reason)
    assert any(reasons), "expected at least one overflow reset"
    assert all(r.startswith("GPC state not finite") for r in reasons if r)


# inf * 0 in the dot products (the NaN that the guard then sees) warns: expected here
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("where", ["_yf", "_duf", "_u_gpc", "_u_i"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_gpc_non_finite_state_resets_and_reports(where: str, bad: float) -> None:
    model, params = FAST_GPC["hip"]  # T filter on: the histories are longer than sy/su alone
    lo, hi = HIP_LIMITS
    ctl = GpcIController(model, replace(params, u_min=lo, u_max=hi))
    n = params.n2 + 1
    w = np.full(n, 0.2)
    for _ in range(50):
        good = ctl.step(0.19, w, 1.5)
    u_before_ff = good.u - 1.5
    positions = range(len(getattr(ctl, where))) if where in ("_yf", "_duf") else [None]
    for i in positions:
        probe = GpcIController(model, replace(params, u_min=lo, u_max=hi))
        probe.take_over(ctl)
        if i is None:
            setattr(probe, where, bad)
        else:
            getattr(probe, where)[i] = bad
        out = probe.step(0.19, w, 1.5)
        if where == "_yf" and i == len(ctl._yf) - 1:
            # the oldest angle sample leaves the history before it is used: nothing to reset
            assert out.reset_reason == "" and out == ctl.step(0.19, w, 1.5)
            probe.take_over(ctl)
            continue
        # names the values non-finite after the step (the bad one has moved on or spread)
        assert out.reset_reason.startswith("GPC state not finite ("), out.reset_reason
        # an Inf in the remembered command shows as the Inf increment it leaves in duf[0]
        named = (where.lstrip("_"),) + (("duf[0]",) if where == "_u_gpc" else ())
        assert any(nm in out.reset_reason for nm in named), out.reset_reason
        # holds the last good command (before feedforward) plus this sample's feedforward
        assert out.u == pytest.approx(u_before_ff + 1.5, abs=1e-9)
        assert np.all(np.isfinite(probe._yf)) and np.all(np.isfinite(probe._duf))
        assert math.isfinite(probe._u_gpc) and probe.integral == 0.0
        nxt = probe.step(0.19, w, 1.5)  # carries on from the held command, no second reset
        assert nxt.reset_reason == "" and abs(nxt.u - out.u) < 5.0


@pytest.mark.parametrize("where", ["_i", "_d", "_bumpless_u"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_pid_non_finite_state_resets_and_reports(where: str, bad: float) -> None:
    ctl = PidController(replace(PAPER_PID["hip"], u_min=HIP_LIMITS[0], u_max=HIP_LIMITS[1]))
    for _ in range(20):
        good = ctl.step(0.1, np.array([0.15]), 0.5)
    setattr(ctl, where, bad)
    out = ctl.step(0.1, np.array([0.15]), 0.5)
    assert out.reset_reason.startswith("PID state not finite"), out.reset_reason
    assert out.u == pytest.approx(good.u, abs=1e-9)  # last command held (same feedforward)
    nxt = ctl.step(0.1, np.array([0.15]), 0.5)
    assert nxt.reset_reason == "" and nxt.u == pytest.approx(good.u, abs=1e-9)  # bumpless


# --------------------------------------------------------------------------- take-over
def _run_with_swap(make: Callable[[str], JointController], make_new: Callable[[str], JointController],
                   joint: str, how: str, dt: float = 0.01, swap_s: float = 1.7,
                   strides: int = 3) -> tuple[np.ndarray, int]:
    """Both joints on the plant (sensor noise on), ``joint``'s controller replaced at
    ``swap_s`` by ``make_new(joint)``: ``how`` = "take_over" or "reset" (what a node did before:
    ``reset(last y, last u before feedforward)``). Returns the commands (n, 2) and the swap
    index."""
    gait = GaitReference()
    q0 = gait.sample(np.array([0.0]))[0][0]
    plant = LegPlant(dt_s=dt, substep_s=min(dt, 0.0005), sensors=SensorParams(enabled=True), q0_rad=q0)
    ctls = [make(j) for j in JOINTS]
    n = int(round(strides * DEFAULT_STRIDE_TIME_S / dt))
    horizon = max(c.preview_samples for c in ctls) + 1
    w_all = gait.sample(np.arange(n + horizon + 1) * dt)[0]
    m0 = plant.measure()
    for j, c in enumerate(ctls):
        c.reset(float(m0.q_rad[j]))
    jj = JOINTS.index(joint)
    k_swap = int(round(swap_s / dt))
    u = np.zeros((n, 2))
    last_y = 0.0
    for k in range(n):
        if k == k_swap:
            new = make_new(joint)
            if how == "take_over":
                new.take_over(ctls[jj])  # type: ignore[attr-defined]
            else:
                new.reset(last_y, float(u[k - 1, jj]))
            ctls[jj] = new
        meas = plant.measure()
        for j, c in enumerate(ctls):
            out = c.step(float(meas.q_rad[j]), w_all[k : k + c.preview_samples + 1, j])
            assert out.reset_reason == ""
            u[k, j] = out.u
        last_y = float(meas.q_rad[jj])
        plant.step(u[k])
    return u, k_swap


def _bump_and_p99(u: np.ndarray, k_swap: int, j: int, dt: float) -> tuple[float, float]:
    du = np.abs(np.diff(u[:, j]))  # du[k - 1] = |u(k) - u(k-1)|
    settled = int(round(DEFAULT_STRIDE_TIME_S / dt))
    bump = float(du[k_swap - 1 : k_swap + 2].max())  # the new controller's first three commands
    return bump, float(np.percentile(du[settled:], 99))


def test_gpc_lambda_retune_take_over_is_bumpless_with_noise() -> None:
    """The issue's acceptance criterion: the paper's GPC at 100 Hz, lambda 1e-5 -> 1e-4 on the
    hip mid-run: the command step at the swap is no larger than the run's p99 step. The old
    way (reset(y, u)) forgets the angle history and makes a step far beyond it."""
    make = lambda j: GpcIController(*PAPER_GPC[j])  # noqa: E731
    make_new = lambda j: GpcIController(PAPER_GPC[j][0], replace(PAPER_GPC[j][1], lambda_=1.0e-4))  # noqa: E731
    u, k = _run_with_swap(make, make_new, "hip", "take_over")
    bump, p99 = _bump_and_p99(u, k, 0, 0.01)
    assert bump <= p99, (bump, p99)
    u_old, k = _run_with_swap(make, make_new, "hip", "reset")
    bump_old, p99_old = _bump_and_p99(u_old, k, 0, 0.01)
    assert bump_old > p99_old and bump_old > 3.0 * bump, (bump_old, p99_old, bump)


def test_pid_kp_retune_take_over_is_bumpless_with_noise() -> None:
    """The paper's PID at 100 Hz, hip kp 200 -> 300 mid-run, same criterion; reset(y, u)
    restarts the derivative and gives a larger step."""
    make = lambda j: PidController(PAPER_PID[j])  # noqa: E731
    make_new = lambda j: PidController(replace(PAPER_PID[j], kp=300.0))  # noqa: E731
    u, k = _run_with_swap(make, make_new, "hip", "take_over")
    bump, p99 = _bump_and_p99(u, k, 0, 0.01)
    assert bump <= p99, (bump, p99)
    u_old, k = _run_with_swap(make, make_new, "hip", "reset")
    bump_old, _ = _bump_and_p99(u_old, k, 0, 0.01)
    # measured: 4.15 (take-over) against 5.38 N m (reset), p99 6.4 N m: the PID's reset(y, u)
    # holds the command for one sample but restarts the derivative, which shows a sample later
    assert bump_old > 1.2 * bump, (bump_old, bump)


def test_gpc_t_filter_change_take_over_restarts_the_histories_and_keeps_the_rest() -> None:
    """A retune that changes T: the filtered histories cannot be rebuilt (the raw past is not
    kept), so they restart at rest at the last angle, as reset(); the remembered command and
    the integral carry over."""
    model, params = FAST_GPC["knee"]
    old = GpcIController(model, params)
    rng = np.random.default_rng(1)
    w = np.full(params.n2 + 1, -0.5)
    for _ in range(300):
        y = float(-0.5 + rng.normal(0.0, 0.01))
        old.step(y, w)
    new = GpcIController(model, replace(params, t_filter=(0.95, 0.95)))
    new.take_over(old)
    ref = GpcIController(model, replace(params, t_filter=(0.95, 0.95)))
    ref.reset(y, old._u_gpc)
    np.testing.assert_array_equal(new._yf, ref._yf)
    np.testing.assert_array_equal(new._duf, ref._duf)
    assert new._u_gpc == old._u_gpc and new.integral == old.integral != 0.0
    out = new.step(y, w)
    assert math.isfinite(out.u) and out.reset_reason == ""


def test_take_over_copies_state_exactly_when_only_gains_change() -> None:
    """Same T: the new controller's histories are the old one's; a take-over by an identical
    design continues bit for bit like the old controller."""
    model, params = FAST_GPC["knee"]
    a, b = GpcIController(model, params), GpcIController(model, params)
    rng = np.random.default_rng(2)
    w = np.full(params.n2 + 1, 0.1)
    for _ in range(100):
        a.step(float(rng.normal(0.1, 0.01)), w)
    b.take_over(a)
    for _ in range(50):
        y = float(rng.normal(0.1, 0.01))
        assert a.step(y, w) == b.step(y, w)
    p1, p2 = PidController(PAPER_PID["knee"]), PidController(PAPER_PID["knee"])
    for _ in range(100):
        p1.step(float(rng.normal(0.1, 0.01)), w[:1])
    p2.take_over(p1)
    for _ in range(50):
        y = float(rng.normal(0.1, 0.01))
        assert p1.step(y, w[:1]) == p2.step(y, w[:1])


def test_take_over_refuses_another_type_or_sample_time() -> None:
    gpc = GpcIController(*PAPER_GPC["hip"])
    pid = PidController(PAPER_PID["hip"])
    with pytest.raises(TypeError, match="PidController"):
        gpc.take_over(pid)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="GpcIController"):
        pid.take_over(gpc)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sample_time_s"):
        gpc.take_over(GpcIController(PAPER_GPC["hip"][0], replace(PAPER_GPC["hip"][1], sample_time_s=0.001)))
    with pytest.raises(ValueError, match="sample_time_s"):
        pid.take_over(PidController(replace(PAPER_PID["hip"], sample_time_s=0.001)))


@pytest.mark.parametrize("kind", ["gpc", "pid"])
def test_step_applied_books_the_held_command_without_dragging_the_state(kind: str) -> None:
    """A lost state, over which the plant held u_applied: the controller's memory books that
    command (feedback + integral + feedforward = u_applied), the integrator is not pulled to
    the single value (it integrates the error as in step), and a normal step afterwards
    continues smoothly (no 2 x hold jump, the review's finding against limits=(hold, hold))."""
    import dataclasses

    from gpcleg_ros.core.gpc import PAPER_GPC, GpcIController
    from gpcleg_ros.core.pid import PAPER_PID, PidController
    if kind == "gpc":
        model, p = PAPER_GPC["hip"]
        ctl = GpcIController(model, dataclasses.replace(p, u_min=-74.16, u_max=74.16))
        w = np.full(p.n2 + 1, 0.1)
    else:
        ctl = PidController(dataclasses.replace(PAPER_PID["hip"], u_min=-74.16, u_max=74.16))
        w = np.array([0.1])
    ctl.reset(0.0)
    for _ in range(50):
        u_prev = ctl.step(0.05, w).u
    i_before = ctl.integral
    hold = u_prev
    out = ctl.step_applied(0.05, w, 0.0, hold)
    assert out.u == hold
    # the integral kept integrating (error 0.05 rad), not clamped to hold
    assert abs(ctl.integral - i_before) < 1.0 and ctl.integral != hold
    nxt = ctl.step(0.05, w).u
    assert abs(nxt - hold) < 0.5 * abs(hold) + 1.0, (hold, nxt)
