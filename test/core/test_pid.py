"""The paper's PID against its own transfer function."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from gpcleg_ros.core.pid import PAPER_PID, PidController, PidParams


@pytest.mark.parametrize("joint", ["hip", "knee"])
def test_pid_matches_transfer_function(joint: str) -> None:
    p = PAPER_PID[joint]
    ts, n = p.sample_time_s, p.n_filter
    # C(z) = Kp + Ki Ts/(z-1) + Kd N (z-1)/(z-1+N Ts), as one rational function.
    z1 = [1.0, -1.0]
    zf = [1.0, -1.0 + n * ts]
    num = np.polyadd(np.polyadd(p.kp * np.convolve(z1, zf), p.ki * ts * np.array(zf)), p.kd * n * np.convolve(z1, z1))
    den = np.convolve(z1, zf)
    # e(0) = 0: the controller's first sample sets its derivative memory (no start-up kick).
    e = np.r_[0.0, np.random.default_rng(0).normal(size=300)]
    _, expected = signal.dlsim(signal.dlti(num, den, dt=ts), e)
    ctl = PidController(p)
    got = np.array([ctl.step(-ei, np.array([0.0])).u for ei in e])  # y = -e, w = 0
    np.testing.assert_allclose(got, expected[:, 0], rtol=1e-9, atol=1e-9)


def test_filter_stability_rule() -> None:
    with pytest.raises(ValueError, match="n_filter"):
        PidParams(sample_time_s=0.05, n_filter=50.0).validate()


def test_anti_windup_holds_integrator() -> None:
    ctl = PidController(PidParams(kp=1.0, ki=100.0, kd=0.0, u_min=-1.0, u_max=1.0))
    for _ in range(500):
        out = ctl.step(0.0, np.array([10.0]))
        assert out.u == 1.0 and out.saturated
    assert out.u_integral == 0.0  # never integrated while saturated in the error's direction
    out = ctl.step(0.0, np.array([-0.5]))
    assert out.u == pytest.approx(-0.5)  # recovers at once: no wound-up integral to unwind


def test_bumpless_takeover() -> None:
    """reset(y, u): the first command continues from u whatever the error (controller swap)."""
    ctl = PidController(PAPER_PID["hip"])
    ctl.reset(0.1, u=17.5)
    first = ctl.step(0.1, np.array([0.2]))  # 0.1 rad of error: kp e alone would be 20 N m
    assert first.u == pytest.approx(17.5)
    second = ctl.step(0.1, np.array([0.2]))
    assert abs(second.u - first.u) < 1.0  # then the PID carries on from there
    plain = PidController(PAPER_PID["hip"])
    plain.reset(0.1)
    assert plain.step(0.1, np.array([0.2])).u == pytest.approx(200.0 * 0.1)


def test_non_finite_measurement_refused() -> None:
    ctl = PidController(PAPER_PID["hip"])
    with pytest.raises(ValueError, match="finite"):
        ctl.step(float("nan"), np.array([0.0]))


def test_per_sample_limits_act_as_the_parameters_limits() -> None:
    """step(..., limits=(lo, hi)) equals a PID whose params hold (lo, hi), with the same
    conditional integration, sample for sample; params stay as they were."""
    from dataclasses import replace
    base = PAPER_PID["knee"]
    wide = PidController(replace(base, u_min=-50.0, u_max=50.0))
    ref = PidController(replace(base, u_min=-1.0, u_max=2.0))
    rng = np.random.default_rng(5)
    for _ in range(300):
        y, w0 = float(rng.normal(0.0, 0.3)), float(rng.normal(0.0, 0.5))
        a = wide.step(y, np.array([w0]), 0.2, (-1.0, 2.0))
        b = ref.step(y, np.array([w0]), 0.2)
        assert (a.u, a.saturated, a.u_feedback, a.u_integral) == \
            (b.u, b.saturated, b.u_feedback, b.u_integral)
    assert any(wide.step(0.0, np.array([5.0]), 0.0, (-1.0, 2.0)).saturated for _ in range(3))
    assert (wide.params.u_min, wide.params.u_max) == (-50.0, 50.0)


def test_paper_pid_closed_loops_are_stable_and_huge_kp_is_refused() -> None:
    import re
    from dataclasses import replace

    from gpcleg_ros.core.closed_loop import linear_loop_decay
    from gpcleg_ros.core.gpc import PAPER_GPC
    from gpcleg_ros.core.pid import check_pid_closed_loop_stable, pid_closed_loop_poles

    for joint in ("hip", "knee"):
        model = PAPER_GPC[joint][0]  # the joint's own SISO model
        for ts in (0.01, 0.001):
            check_pid_closed_loop_stable(replace(PAPER_PID[joint], sample_time_s=ts), model)
    bad = replace(PAPER_PID["hip"], kp=1e9)
    with pytest.raises(ValueError) as exc:
        check_pid_closed_loop_stable(bad, PAPER_GPC["hip"][0])
    text = str(exc.value)
    assert re.search(r"largest \|pole\| = (\S+) >= ", text) and "kp = 1000000000.0" in text
    assert "ki = 2.0" in text and "kd = 5.0" in text and "n_filter = 50.0" in text
    # Independent check: the PID itself on the linear model decays at max |pole|.
    for kp, ki, kd in ((200.0, 2000.0, 5.0), (50.0, 500.0, 1.0)):
        p = replace(PAPER_PID["hip"], kp=kp, ki=ki, kd=kd)
        model = PAPER_GPC["hip"][0]
        rho = float(np.max(np.abs(pid_closed_loop_poles(p, model))))
        measured = linear_loop_decay(PidController(p), model, 600, 150, 400, 50)
        assert measured == pytest.approx(rho, rel=1e-2), (kp, ki, kd, measured, rho)


def test_pid_without_integral_action_is_not_refused_for_its_idle_integrator() -> None:
    """ki = 0: the integrator's pole at z = 1 cancels (its state never moves), so a stable
    P or PD loop passes; the order drops by one (plant 2 + derivative filter 1)."""
    from gpcleg_ros.core.gpc import PAPER_GPC
    from gpcleg_ros.core.pid import check_pid_closed_loop_stable, pid_closed_loop_poles
    model = PAPER_GPC["hip"][0]
    p = PidParams(sample_time_s=0.01, kp=100.0, ki=0.0, kd=0.0, n_filter=50.0,
                  u_min=-74.0, u_max=74.0)
    poles = check_pid_closed_loop_stable(p, model)
    assert len(poles) == 3 and np.max(np.abs(poles)) < 0.999
    with_i = pid_closed_loop_poles(replace(p, ki=1e-9), model)
    assert len(with_i) == 4 and np.isclose(np.max(np.abs(with_i)), 1.0, atol=1e-6)
