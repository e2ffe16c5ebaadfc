"""GPC design against closed forms and the paper's printed gains."""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from gpcleg_ros.core.closed_loop import linear_loop_decay
from gpcleg_ros.core.gpc import (
    PAPER_GPC,
    PAPER_K_GPC,
    GpcDesign,
    GpcIController,
    GpcParams,
    SisoModel,
    discretize_zoh,
)

MODELS = [SisoModel(1.103, 1.79, 20.89), SisoModel(0.0613, 0.398, 1.6677), SisoModel(0.5, 0.0, 0.0)]


@pytest.mark.parametrize("joint", ["hip", "knee"])
def test_reproduces_paper_gains(joint: str) -> None:
    model, params = PAPER_GPC[joint]
    s, r1, r2 = GpcDesign.build(model, params).rst()
    ours = np.r_[s, r1, r2]
    printed = np.array(PAPER_K_GPC[joint])
    # Within 0.1 % or half a unit of the last printed digit (r2 of the knee has two decimals).
    decimals = np.array([len(f"{abs(v)}".split(".")[1]) for v in printed])
    tol = np.maximum(1e-3 * np.abs(printed), 0.5 * 10.0 ** (-decimals))
    assert np.all(np.abs(ours - printed) <= tol), (ours, printed)


@pytest.mark.parametrize("joint", ["hip", "knee"])
def test_paper_design_only_valid_at_10ms(joint: str) -> None:
    """The printed vectors stabilise the model only near 10 ms (notes: unstable at <= 5 ms and
    >= 20 ms on the leg; on the linear model 5 ms is still, barely, stable: |z| = 0.995)."""
    model, params = PAPER_GPC[joint]
    s, r1, r2 = GpcDesign.build(model, params).rst()
    for ts, stable in [(0.01, True), (0.004, False), (0.02, False)]:
        c = discretize_zoh(model, ts)
        r = np.array([1.0, r1, r2])
        char = np.polyadd(np.convolve(c.a, r), -np.concatenate(([0.0], np.convolve(c.b, s))))
        assert (np.max(np.abs(np.roots(char))) < 1.0) == stable, ts


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("ts", [0.001, 0.01, 0.05])
def test_zoh_matches_scipy(model: SisoModel, ts: float) -> None:
    c = discretize_zoh(model, ts)
    num, den, _ = signal.cont2discrete(([1.0], model.as_array()), ts, method="zoh")
    num = np.atleast_2d(num)[0] / den[0]
    assert abs(num[0]) < 1e-15
    np.testing.assert_allclose(c.a, np.asarray(den) / den[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.b, num[1:], rtol=1e-9, atol=1e-18)


def test_zoh_double_integrator_closed_form() -> None:
    a, ts = 0.5, 0.01
    c = discretize_zoh(SisoModel(a, 0.0, 0.0), ts)
    np.testing.assert_allclose(c.a, [1.0, -2.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(c.b, [ts**2 / (2 * a)] * 2, rtol=1e-10)


def _simulate_carima(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    y = np.zeros(len(u))
    for t in range(len(u)):
        acc = sum(b[i] * u[t - 1 - i] for i in range(len(b)) if t - 1 - i >= 0)
        acc -= sum(a[i] * y[t - i] for i in range(1, len(a)) if t - i >= 0)
        y[t] = acc
    return y


@pytest.mark.parametrize("t_filter", [(), (0.8,), (0.9, 0.7, 0.5)])
def test_predictor_equals_model_simulation(t_filter: tuple[float, ...]) -> None:
    """f_j + G du must equal the model's own j-step-ahead output, for any T (noise free)."""
    rng = np.random.default_rng(1)
    model = SisoModel(0.3, 0.4, 2.0)
    p = GpcParams(sample_time_s=0.01, n1=1, n2=15, nu=3, lambda_=1e-3, t_filter=t_filter)
    d = GpcDesign.build(model, p)
    c = d.carima
    n_past, n_fut = 60, p.n2
    u_past = np.cumsum(rng.normal(size=n_past))
    du_future = np.r_[rng.normal(size=p.nu), np.zeros(n_fut - p.nu)]
    u_all = np.r_[u_past, u_past[-1] + np.cumsum(du_future), 0.0]
    y_all = _simulate_carima(c.a, c.b, u_all)
    t = n_past  # "now": y(t) known (it depends on u up to t-1), u(t) is the first future input
    # Filtered histories as the controller keeps them.
    y_f = signal.lfilter([1.0], d.t_poly, y_all[: t + 1])
    du = np.diff(np.r_[0.0, u_all])
    du_f = signal.lfilter([1.0], d.t_poly, du[:t])
    for r, j in enumerate(range(p.n1, p.n2 + 1)):
        f_j = sum(d.f_polys[r, i] * y_f[t - i] for i in range(d.f_polys.shape[1]))
        f_j += sum(d.gamma_polys[r, i] * du_f[t - 1 - i] for i in range(d.gamma_polys.shape[1]))
        pred = f_j + d.g_matrix[r] @ du_future[: p.nu]
        assert pred == pytest.approx(y_all[t + j], rel=1e-8, abs=1e-10)


@pytest.mark.parametrize("t_filter", [(), (0.6,), (0.9, 0.8)])
def test_diophantine_identity(t_filter: tuple[float, ...]) -> None:
    """Eq. (23) with T: T = E_j A~ + z^-j F_j for every j, E_j of degree j-1."""
    p = GpcParams(n2=10, nu=2, t_filter=t_filter)
    d = GpcDesign.build(SisoModel(1.0, 1.0, 5.0), p)
    a_tilde = np.convolve(d.carima.a, [1.0, -1.0])
    for r, j in enumerate(range(p.n1, p.n2 + 1)):
        rest = np.zeros(j + d.f_polys.shape[1])
        rest[j:] = d.f_polys[r]
        e_j, rem = np.polydiv(*(np.trim_zeros(x, "b")[::-1] for x in (_pad(d.t_poly, len(rest)) - rest, a_tilde)))
        assert len(e_j) == j  # degree j-1
        assert np.allclose(rem, 0.0, atol=1e-9)
    # sum_j k_j = -(s0 + s1 + s2) for T = 1 (model-notes.md): zero steady-state error.
    d1 = GpcDesign.build(SisoModel(1.0, 1.0, 5.0), GpcParams(n2=10, nu=2))
    assert d1.k.sum() == pytest.approx(d1.sy.sum(), rel=1e-9)


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros(n)
    out[: len(x)] = x
    return out


@pytest.mark.parametrize("t_filter", [(), (0.9, 0.9)])
def test_nominal_loop_tracks_ramp_with_preview(t_filter: tuple[float, ...]) -> None:
    model, params = PAPER_GPC["hip"]
    p = replace(params, t_filter=t_filter, ki_Nm_per_rad_s=0.0)
    ctl = GpcIController(model, p)
    c = ctl.design.carima
    n = 400
    w = 0.2 * np.sin(2 * np.pi * np.arange(n + p.n2 + 1) * p.sample_time_s)
    y = np.zeros(n)
    u = np.zeros(n)
    for t in range(n):
        y[t] = sum(c.b[i] * u[t - 1 - i] for i in range(2) if t - 1 - i >= 0) - sum(
            c.a[i] * y[t - i] for i in range(1, 3) if t - i >= 0
        )
        u[t] = ctl.step(y[t], w[t : t + p.n2 + 1]).u
    err = w[200:n] - y[200:n]
    assert np.max(np.abs(err)) < 2e-3  # rad: preview makes the model-matched loop near exact


def test_t_filter_cuts_noise_gain_at_1ms() -> None:
    """The point of T: at 1 ms angle noise amplified into torque noise drops by a large factor."""
    model = SisoModel(1.2, 0.6, 19.1)
    base = GpcParams(sample_time_s=0.001, n2=60, nu=10, lambda_=1e-8)
    rng = np.random.default_rng(0)
    noise = np.radians(0.01) * rng.normal(size=4000)
    rms = {}
    for tf in [(), (0.98, 0.98)]:
        ctl = GpcIController(model, replace(base, t_filter=tf))
        u = np.array([ctl.step(v, np.zeros(base.n2 + 1)).u for v in noise])
        rms[tf] = np.sqrt(np.mean(u[500:] ** 2))
    assert rms[(0.98, 0.98)] < 0.2 * rms[()], rms


def test_saturation_and_anti_windup() -> None:
    model, params = PAPER_GPC["hip"]
    p = replace(params, u_min=-5.0, u_max=5.0, ki_Nm_per_rad_s=500.0)
    ctl = GpcIController(model, p)
    outs = [ctl.step(0.0, np.full(p.n2 + 1, 1.0)) for _ in range(200)]
    assert all(-5.0 <= o.u <= 5.0 for o in outs)
    assert all(o.saturated for o in outs)
    # The integrator froze while saturated: it did not wind up to huge values.
    assert abs(ctl.integral) <= 500.0 * p.sample_time_s * 1.0 + 1e-12


def test_per_sample_limits_act_as_the_parameters_limits() -> None:
    """step(..., limits=(lo, hi)) saturates and anti-winds-up exactly as a controller whose
    params hold (lo, hi), sample for sample, and leaves params alone (voltage mode narrows
    the limits to what the drive delivers at the joint's speed, per sample)."""
    model, params = PAPER_GPC["hip"]
    wide = GpcIController(model, replace(params, u_min=-50.0, u_max=50.0))
    rng = np.random.default_rng(3)
    lims = [(-5.0, 5.0), (-2.0, 8.0), (-50.0, 50.0)]
    narrow = {lim: GpcIController(model, replace(params, u_min=lim[0], u_max=lim[1]))
              for lim in lims}
    for _ in range(300):
        lim = lims[int(rng.integers(len(lims)))]
        y, w = float(rng.normal(0.0, 0.3)), np.full(params.n2 + 1, float(rng.normal(0.0, 0.5)))
        # The reference controller for this sample: same state as `wide` so far.
        ref = narrow[lim]
        ref.__dict__.update({k: (v.copy() if isinstance(v, np.ndarray) else v)
                             for k, v in wide.__dict__.items() if k != "params"})
        a, b = wide.step(y, w, 0.1, lim), ref.step(y, w, 0.1)
        assert (a.u, a.saturated, a.u_feedback, a.u_integral) == \
            pytest.approx((b.u, b.saturated, b.u_feedback, b.u_integral), abs=1e-12)
        assert lim[0] <= a.u <= lim[1]
        np.testing.assert_array_equal(wide._duf, ref._duf)
        assert wide.integral == ref.integral
    assert (wide.params.u_min, wide.params.u_max) == (-50.0, 50.0)
    # A collapsed range (over-speed in voltage mode: lo = hi) gives exactly that torque.
    out = wide.step(0.0, np.full(params.n2 + 1, 1.0), 0.0, (3.0, 3.0))
    assert out.u == 3.0 and out.saturated


@pytest.mark.parametrize(
    ("change", "name"),
    [({"lambda_": -1.0}, "lambda"), ({"n1": 5, "n2": 3}, "n2"), ({"nu": 30}, "nu"),
     ({"sample_time_s": 0.0}, "sample_time_s"), ({"t_filter": (1.2,)}, "t_filter"),
     ({"ki_Nm_per_rad_s": math.nan}, "ki")],
)
def test_invalid_parameters_name_the_rule(change: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        GpcParams(**change).validate()


def test_invalid_model_rejected() -> None:
    with pytest.raises(ValueError, match="inertia_kgm2"):
        GpcIController(SisoModel(-1.0, 1.0, 1.0), GpcParams())
    with pytest.raises(ValueError, match="finite"):
        GpcIController(SisoModel(1.0, math.inf, 1.0), GpcParams())


def test_feedforward_command_matches_vector_form() -> None:
    """The float hot path equals the numpy definition (mean of the first two samples)."""
    from gpcleg_ros.core.gpc import feedforward_command, reference_feedforward
    from gpcleg_ros.core.leg import LegParams

    rng = np.random.default_rng(4)
    phi = LegParams().phi()
    model = SisoModel(1.3, 0.7, 19.0)
    for _ in range(20):
        w = np.cumsum(rng.normal(scale=0.01, size=(6, 2)), axis=0) + rng.normal(size=2)
        for j in (0, 1):
            ref = reference_feedforward(phi, model, j, w[:4], 0.001)
            assert feedforward_command(phi, model, j, w, 0.001) == pytest.approx(0.5 * (ref[0] + ref[1]), rel=1e-9, abs=1e-9)


def test_bumpless_takeover_and_nan_refusal() -> None:
    model, params = PAPER_GPC["hip"]
    ctl = GpcIController(model, params)
    ctl.reset(0.2, u=12.0)
    w = np.full(params.n2 + 1, 0.2)
    out = ctl.step(0.2, w)  # on the reference, at rest: nothing to change
    assert out.u == pytest.approx(12.0, abs=1e-9)
    with pytest.raises(ValueError, match="finite"):
        ctl.step(float("nan"), w)


def test_extreme_models_design_or_refuse_with_value_error() -> None:
    """Extreme but finite models either give a finite design or a ValueError (never another
    exception, which would escape a node's parameter callback)."""
    ctl = GpcIController(SisoModel(1e-6, 1.79, 20.89), PAPER_GPC["hip"][1])
    assert np.all(np.isfinite(ctl.design.k)) and np.all(np.isfinite(ctl.design.sy))
    with pytest.raises(ValueError, match="ill-conditioned"):
        GpcIController(SisoModel(1.103, 1.79, -1e6), PAPER_GPC["hip"][1])


@pytest.mark.parametrize("model, where, why", [
    # unstable pole sqrt(-c/a) = 4.5e3 1/s: x10^19 per 10 ms sample, the step response overflows
    (SisoModel(1e-6, 0.0, -20.0), "step response", r"\|stiffness_Nm\| / inertia_kgm2 is far too large"),
    # the same pole at a = 1e-9 overflows already in the ZOH discretisation (expm)
    (SisoModel(1e-9, 0.0, -20.0), "ZOH-discretised model", r"\|stiffness_Nm\| / inertia_kgm2"),
    # stable but a gain Ts^2 / a ~ 1e296: G is finite, G^T G is not
    (SisoModel(1e-300, 0.0, 0.0), r"G\^T G \+ lambda I", "inertia_kgm2 is far too small"),
    # a reasonable a with an absurd negative stiffness
    (SisoModel(1.0, 0.0, -1e8), "step response", r"\|stiffness_Nm\| / inertia_kgm2"),
], ids=["a=1e-6", "a=1e-9 (ZOH)", "a=1e-300 (G^T G)", "c=-1e8"])
def test_overflowing_model_is_refused_naming_the_model(model: SisoModel, where: str, why: str) -> None:
    """Regression: these raised numpy's LinAlgError('SVD did not converge') (or, for the
    1e-300 gain, blamed lambda and nu) with RuntimeWarnings on the way. Now: a plain
    ValueError naming the model's a, b, c, what overflowed and which ratio is wrong, and no
    warning."""
    params = replace(PAPER_GPC["hip"][1], nu=1, lambda_=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # no RuntimeWarning escapes the design
        with pytest.raises(ValueError) as exc:
            GpcDesign.build(model, params)
    assert not isinstance(exc.value, np.linalg.LinAlgError)
    text = str(exc.value)
    assert text.startswith(f"model.inertia_kgm2 = {model.inertia_kgm2!r}, model.damping_Nms = "
                           f"{model.damping_Nms!r}, model.stiffness_Nm = {model.stiffness_Nm!r}: "
                           "model is numerically ill-conditioned for this sample time"), text
    assert re.search(where + ".* is not finite", text), text
    assert re.search(why, text), text


def test_ill_conditioned_design_names_the_matrix_its_condition_number_and_the_tuning() -> None:
    params = PAPER_GPC["hip"][1]
    with pytest.raises(ValueError) as exc:
        GpcDesign.build(SisoModel(1.103, 1.79, -1e6), params)
    m = re.search(r"cond\(G\^T G \+ lambda I\) = (\S+) > 1e14 with lambda = (\S+), nu = (\d+)\)",
                  str(exc.value))
    assert m, str(exc.value)
    assert float(m.group(1)) > 1e14
    assert float(m.group(2)) == params.lambda_ and int(m.group(3)) == params.nu
    assert "increase lambda or reduce nu" in str(exc.value)


# ----------------------------------------------------------------- closed-loop stability
def test_paper_and_fast_designs_are_stable_with_their_integrators() -> None:
    import yaml
    from pathlib import Path
    from gpcleg_ros.core.gpc import FAST_GPC, check_closed_loop_stable

    for joint in ("hip", "knee"):
        model, params = PAPER_GPC[joint]
        poles = check_closed_loop_stable(GpcDesign.build(model, params))
        assert np.max(np.abs(poles)) < 0.9
        check_closed_loop_stable(params, model)  # params + model: the same
    cfg = yaml.safe_load((Path(__file__).parents[2] / "config" / "fast_1khz.yaml").read_text())
    for joint in ("hip", "knee"):
        r = cfg[f"gpc_{joint}"]["ros__parameters"]
        model = SisoModel(r["model_inertia_kgm2"], r["model_damping_Nms"], r["model_stiffness_Nm"])
        params = GpcParams(sample_time_s=1.0 / cfg["leg_plant"]["ros__parameters"]["rate_hz"],
                           n1=r["n1"], n2=r["n2"], nu=r["nu"], lambda_=r["lambda"],
                           t_filter=tuple(r["t_filter"]), ki_Nm_per_rad_s=r["ki"],
                           u_min=r["u_min_Nm"], u_max=r["u_max_Nm"])
        assert (model, replace(params, u_min=-math.inf, u_max=math.inf)) == FAST_GPC[joint]
        poles = check_closed_loop_stable(params, model)
        assert np.max(np.abs(poles)) < 0.99


def test_unstable_gpc_tuning_is_refused_naming_it() -> None:
    from gpcleg_ros.core.gpc import check_closed_loop_stable

    model, params = PAPER_GPC["hip"]
    bad = replace(params, ki_Nm_per_rad_s=1e12)
    with pytest.raises(ValueError) as exc:
        check_closed_loop_stable(bad, model)
    text = str(exc.value)
    m = re.search(r"largest \|pole\| = (\S+) >= ", text)
    assert m and float(m.group(1)) > 1.0, text
    for part in ("ki = 1000000000000.0", "lambda = 1e-05", "n1 = 1", "n2 = 22", "nu = 2",
                 "sample_time_s = 0.01"):
        assert part in text, (part, text)


@pytest.mark.parametrize("ki", [0.0, 500.0, 2.0e4, 5.0e4])
def test_closed_loop_poles_match_the_simulated_decay(ki: float) -> None:
    """Independent check: the controller itself on the linear model decays (or grows) at the
    rate of the largest pole magnitude. ki = 5e4 is unstable only through the integrator:
    the GPC loop alone (ki = 0) has the same 0.870 as ki = 500 nearly."""
    from gpcleg_ros.core.gpc import check_closed_loop_stable

    model, params = PAPER_GPC["hip"]
    p = replace(params, ki_Nm_per_rad_s=ki)
    rho = float(np.max(np.abs(GpcDesign.build(model, p).closed_loop_poles())))
    measured = linear_loop_decay(GpcIController(model, p), model, 400, 100, 250, 50)
    assert measured == pytest.approx(rho, rel=5e-3), (measured, rho)
    if rho >= 1.0:
        with pytest.raises(ValueError, match="unstable"):
            check_closed_loop_stable(p, model)
    # with the integrator left out the unstable case would look stable: it is in the poles
    assert (rho > 1.0) == (ki == 5.0e4)
