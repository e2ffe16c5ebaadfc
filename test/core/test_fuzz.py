"""Fuzz tests (hypothesis) on the core entry points: random and garbage input either gives the
documented refusal (a ValueError subclass whose text names the input) or a result that is
finite and within its limits -- never another exception type, never NaN.

- ``plant.LegPlant.step``: any finite command (up to +-1.8e308) keeps the state finite, inside
  the joint ranges and inside the drive's voltage and current limits; NaN/Inf or a malformed
  command raises PlantError and leaves the plant exactly as it was.
- ``gpc.GpcParams`` / ``SisoModel`` / ``GpcIController`` and ``pid.PidParams`` /
  ``PidController``: random parameters are refused with a ValueError naming the parameter,
  or the controller works and its output is finite and within [u_min, u_max].
- ``identification``: garbage arrays and random records give IdentificationError or a result
  whose every number is finite.
- ``model_io.read_model_file``: random YAML gives ModelFileError or a valid model.
- ``metrics``: bad shapes give ValueError.

The message conversions are fuzzed in test/nodes/test_conversions.py (test_fuzz_*).

The tests at the end pin down what these fuzzers found, one input each: regressions for the
defects already fixed, and ``xfail(strict=True)`` for the open ones, which fail today as
described and turn into a failure (XPASS) once the code is fixed, so that the marker is then
removed. The fuzz domains leave the open ones' inputs out (each place says so).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from gpcleg_ros.core import identification as idf
from gpcleg_ros.core import metrics, model_io
from gpcleg_ros.core.actuator import DEFAULT_MOTORS, DriveMode
from gpcleg_ros.core.gpc import PAPER_GPC, GpcIController, GpcParams, SisoModel
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, LegParams, inverse_dynamics
from gpcleg_ros.core.pid import PidController, PidParams
from gpcleg_ros.core.plant import LegPlant, PlantError

# Modest example counts: the whole file runs in a few seconds. derandomize: the same examples
# every run (a failure reproduces; no example database needed).
FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FEW = settings(FUZZ, max_examples=40)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])


@contextlib.contextmanager
def _quiet():
    """Overflow / invalid-value RuntimeWarnings are expected on garbage input."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


# ============================================================================ LegPlant.step
_PLANTS: dict[tuple[str, int], LegPlant] = {}


def _plant(mode: DriveMode, twin: int = 0) -> LegPlant:
    """One plant per (mode, twin), reused across examples (reset() restarts it exactly)."""
    key = (mode.value, twin)
    if key not in _PLANTS:
        _PLANTS[key] = LegPlant(mode=mode, seed=3)
    return _PLANTS[key]


LIM = np.asarray(JOINT_LIMITS_RAD)
modes = st.sampled_from([DriveMode.TORQUE, DriveMode.VOLTAGE])
q0s = st.tuples(st.floats(LIM[0, 0], LIM[0, 1]), st.floats(LIM[1, 0], LIM[1, 1]))
dq0s = st.tuples(st.floats(-20.0, 20.0), st.floats(-20.0, 20.0))
# Commands: anything finite (subnormals, -0.0, +-1.8e308) or gait-sized; safe flags random.
cmd_values = st.one_of(finite, st.floats(-100.0, 100.0))
steps = st.lists(st.tuples(cmd_values, cmd_values, st.booleans(), st.booleans()),
                 min_size=1, max_size=25)


def _check_state(plant: LegPlant, safe: tuple[bool, bool]) -> None:
    s = plant.state
    for name in ("q_rad", "dq_rad_s", "ddq_rad_s2", "effort_Nm", "voltage_V", "current_A"):
        assert np.all(np.isfinite(getattr(s, name))), (name, s)
    assert np.all(np.isfinite(plant.measure().q_rad)) and \
        np.all(np.isfinite(plant.measure().dq_rad_s)) and \
        np.all(np.isfinite(plant.measure().effort_Nm))
    for j in (0, 1):
        # Joint range: never left (hard stops clamp the position).
        assert LIM[j, 0] <= s.q_rad[j] <= LIM[j, 1], (j, s.q_rad)
        m = DEFAULT_MOTORS[j]
        emf = m.back_emf_Vs * m.gear_ratio * s.dq_rad_s[j]
        if safe[j]:
            # Safe state: 0 V on shorted windings, the motor's own short-circuit current.
            assert s.voltage_V[j] == 0.0
            assert s.current_A[j] == pytest.approx(-emf / m.resistance_ohm, rel=1e-12, abs=1e-12)
            assert not s.saturated[j]
            continue
        vmax, imax, res = m.voltage_limit_V, m.current_limit_A, m.resistance_ohm
        # The winding voltage never leaves the drive's range, in either mode.
        assert abs(s.voltage_V[j]) <= vmax * (1 + 1e-12), (j, s.voltage_V, emf)
        # The current stays within the limit -- unless back-EMF alone exceeds what the drive
        # can oppose (over-speed, |emf| > vmax + R imax: above ~13 rad/s at the hip, ~37 rad/s
        # at the knee; the gait peaks at 3.3 / 6.6 rad/s). There the drive sits at the supply
        # rail that opposes the back-EMF and the back-EMF current flows, in both modes
        # (test_voltage_mode_over_speed_stays_within_the_voltage_limit below).
        if abs(emf) <= vmax + res * imax:
            assert abs(s.current_A[j]) <= imax * (1 + 1e-12), (j, s.current_A, emf)
        elif abs(emf) > (vmax + res * imax) * (1 + 1e-9):
            rail = math.copysign(vmax, emf)
            assert s.voltage_V[j] == pytest.approx(rail, rel=1e-12), (j, s.voltage_V, emf)
            assert s.current_A[j] == pytest.approx((rail - emf) / res, rel=1e-12), (j, s.current_A)
            assert s.saturated[j]


@FUZZ
@given(mode=modes, q0=q0s, dq0=dq0s, seq=steps)
def test_plant_any_finite_command_stays_finite_in_range_and_limits(mode, q0, dq0, seq) -> None:
    plant = _plant(mode)
    plant.reset(q0, dq0)
    t0 = plant.time_s
    for k, (c0, c1, s0, s1) in enumerate(seq, start=1):
        state = plant.step(np.array([c0, c1]), (s0, s1))
        assert state is plant.state
        assert plant.time_s == pytest.approx(t0 + k * plant.dt_s)
        _check_state(plant, (s0, s1))


bad_commands = st.one_of(
    st.tuples(non_finite, st.floats(-50, 50)).map(list),
    st.tuples(st.floats(-50, 50), non_finite).map(list),
    st.tuples(non_finite, non_finite).map(list),
    st.lists(st.floats(-50, 50), min_size=0, max_size=1),
    st.lists(st.floats(-50, 50), min_size=3, max_size=5),
    st.sampled_from([None, 1.0, object(), ["a", "b"], np.ones((1, 2)), np.ones((2, 2))]),
    # non-numeric input that float() or indexing used to turn into two numbers
    st.sampled_from(["12", b"12", bytearray(b"12"), ["1", "2"], np.array(["1", "2"]),
                     {0: 1.0, 1: 2.0}, [True, False], np.array([True, False]), np.ones((2, 1)),
                     [1.0, None], (1.0, "2"), [np.ones(1), 1.0]]),
)


@FUZZ
@given(mode=modes, q0=q0s, dq0=dq0s, pre=steps, bad=bad_commands, safe=st.tuples(
    st.booleans(), st.booleans()))
def test_plant_non_finite_or_malformed_command_is_refused_and_changes_nothing(
        mode, q0, dq0, pre, bad, safe) -> None:
    a, b = _plant(mode, 0), _plant(mode, 1)  # b never sees the bad command
    for p in (a, b):
        p.reset(q0, dq0)
        for c0, c1, s0, s1 in pre[:5]:
            p.step([c0, c1], (s0, s1))
    before, t_before, meas = a.state, a.time_s, a.measure()
    with pytest.raises(PlantError) as exc:
        a.step(bad, safe)
    assert isinstance(exc.value, ValueError)
    assert "command" in str(exc.value)
    assert a.state is before and a.time_s == t_before and a.measure() is meas
    # Nothing of the bad command was kept: the next valid period is bit-identical to a twin
    # plant that never saw it.
    sa, sb = a.step([1.0, -1.0], safe), b.step([1.0, -1.0], safe)
    for name in ("q_rad", "dq_rad_s", "effort_Nm", "voltage_V", "current_A"):
        np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name))
    np.testing.assert_array_equal(a.measure().q_rad, b.measure().q_rad)


# ============================================================================ GPC+I
@st.composite
def corrupted(draw, good: dict, bad: dict):
    """A dict of good values with, half of the time, one to three fields replaced by a value
    that breaks a rule (so both the refusals and the working controllers get exercised)."""
    case = {k: draw(v) for k, v in good.items()}
    k = draw(st.sampled_from([0, 0, 0, 1, 1, 2, 3]))
    for name in draw(st.lists(st.sampled_from(sorted(bad)), min_size=k, max_size=k,
                              unique=True)):
        case[name] = draw(bad[name])
    return case


# The model box is wide around the paper's models (a 0.06..1.1, b 0.4..1.8, c 1.7..21),
# open-loop unstable ones included (c < 0), and near-singular inertias (a down to 1e-12,
# whose predictions can overflow: refused by name, test_extreme_model_refusal_names_the_model).
gpc_cases = corrupted(
    good={"a": st.one_of(st.floats(1e-2, 1e2), st.floats(1e-12, 1e-4)),
          "b": st.floats(0.0, 1e3), "c": st.floats(-1e3, 1e3),
          "ts": st.floats(1e-4, 0.05), "n1": st.integers(1, 3), "n2": st.integers(3, 40),
          "nu": st.integers(1, 3), "lam": st.one_of(st.just(0.0), st.floats(1e-9, 10.0)),
          "t_filter": st.lists(st.floats(0.0, 0.99), max_size=3), "ki": st.floats(0.0, 1e4),
          "u_min": st.floats(-1e3, -1e-3), "u_max": st.floats(1e-3, 1e3)},
    bad={"a": st.sampled_from([0.0, -1.0, math.nan, math.inf]),
         "b": st.sampled_from([-0.5, math.nan, -math.inf]),
         "c": st.sampled_from([math.nan, math.inf]),
         "ts": st.sampled_from([0.0, -0.01, math.nan, math.inf]),
         "n1": st.integers(-2, 0) | st.integers(41, 50), "n2": st.integers(-1, 2),
         "nu": st.integers(-1, 0) | st.integers(41, 60),
         "lam": st.sampled_from([-1e-3, math.nan, math.inf]),
         "t_filter": st.lists(st.sampled_from([-0.1, 1.0, 1.5, math.nan]), min_size=1,
                              max_size=2),
         "ki": st.sampled_from([-1.0, math.nan, math.inf]),
         "u_min": st.sampled_from([math.nan, 5e3]), "u_max": st.sampled_from([math.nan, -5e3])})

_GPC_NAMES = re.compile(
    r"GPC parameter (sample_time_s|n1|n2|nu|lambda|t_filter|ki|u_min/u_max) = |"
    r"model\.(inertia_kgm2|damping_Nms|stiffness_Nm) = |"
    r"GPC design is ill-conditioned .*increase lambda or reduce nu|"
    r"model is numerically ill-conditioned for this sample time")


def _fin(x: float) -> bool:
    return math.isfinite(x)


def _gpc_invalid(c: dict) -> bool:
    """Independent statement of the documented rules (GpcParams.validate, SisoModel.validate)."""
    return not (_fin(c["ts"]) and c["ts"] > 0 and c["n1"] >= 1 and c["n2"] >= c["n1"]
                and 1 <= c["nu"] <= c["n2"] and _fin(c["lam"]) and c["lam"] >= 0
                and all(_fin(p) and 0 <= p < 1 for p in c["t_filter"])
                and _fin(c["ki"]) and c["ki"] >= 0 and c["u_min"] < c["u_max"]
                and _fin(c["a"]) and c["a"] > 0 and _fin(c["b"]) and c["b"] >= 0
                and _fin(c["c"]))


_PAPER_HIP_CASE = dict(a=1.103, b=1.79, c=20.89, ts=0.01, n1=1, n2=22, nu=2, lam=1e-5,
                       t_filter=[], ki=500.0, u_min=-74.16, u_max=74.16)


@FUZZ
@given(c=gpc_cases, seed=st.integers(0, 2**32 - 1))
@example(c=_PAPER_HIP_CASE, seed=1)
@example(c={**_PAPER_HIP_CASE, "t_filter": [0.95, 0.95], "ts": 0.001, "n2": 40, "nu": 5},
         seed=2)
def test_gpc_random_parameters_refused_by_name_or_output_bounded(c, seed) -> None:
    model = SisoModel(c["a"], c["b"], c["c"])
    params = GpcParams(sample_time_s=c["ts"], n1=c["n1"], n2=c["n2"], nu=c["nu"],
                       lambda_=c["lam"], t_filter=tuple(c["t_filter"]),
                       ki_Nm_per_rad_s=c["ki"], u_min=c["u_min"], u_max=c["u_max"])
    with _quiet():
        try:
            ctl = GpcIController(model, params)
        except ValueError as exc:
            assert _GPC_NAMES.search(str(exc)), str(exc)
            # A valid set is refused only when the design itself is ill-conditioned.
            assert _gpc_invalid(c) or "ill-conditioned" in str(exc), (c, str(exc))
            event("refused")
            return
    event("designed")
    assert not _gpc_invalid(c), f"invalid parameters were accepted: {c}"
    assert ctl.preview_samples == c["n2"]
    rng = np.random.default_rng(seed)
    ctl.reset(rng.uniform(-2, 2), rng.uniform(c["u_min"], c["u_max"]))
    for _ in range(30):
        # Random measurements and references, and steps (the controller saturates).
        y = rng.uniform(-3, 3)
        w = rng.uniform(-3, 3) + rng.uniform(0, 0.5) * rng.standard_normal(c["n2"] + 1)
        out = ctl.step(y, w, rng.uniform(-50, 50))
        assert math.isfinite(out.u) and c["u_min"] <= out.u <= c["u_max"], (out, c)
        assert math.isfinite(out.u_feedback) and math.isfinite(out.u_integral), out


# ============================================================================ PID
pid_cases = corrupted(
    good={"ts": st.floats(1e-4, 0.05), "kp": st.floats(0.0, 1e6), "ki": st.floats(0.0, 1e6),
          "kd": st.floats(0.0, 1e4), "n": st.floats(0.0, 39.0),
          "u_min": st.floats(-1e3, -1e-3), "u_max": st.floats(1e-3, 1e3)},
    bad={"ts": st.sampled_from([0.0, -0.01, math.nan, math.inf]),
         "kp": st.sampled_from([-1.0, math.nan, math.inf]),
         "ki": st.sampled_from([-1.0, math.nan]), "kd": st.sampled_from([-1.0, math.inf]),
         "n": st.sampled_from([-1.0, math.nan, 2e4]),
         "u_min": st.sampled_from([math.nan, 5e3]), "u_max": st.sampled_from([math.nan, -5e3])})
_PID_NAMES = re.compile(r"PID parameter (sample_time_s|kp|ki|kd|n_filter|u_min/u_max) = ")


@FUZZ
@given(c=pid_cases, seed=st.integers(0, 2**32 - 1))
@example(c=dict(ts=0.01, kp=200.0, ki=2.0, kd=5.0, n=50.0, u_min=-74.16, u_max=74.16), seed=1)
def test_pid_random_parameters_refused_by_name_or_output_bounded(c, seed) -> None:
    p = PidParams(sample_time_s=c["ts"], kp=c["kp"], ki=c["ki"], kd=c["kd"], n_filter=c["n"],
                  u_min=c["u_min"], u_max=c["u_max"])
    invalid = not (all(_fin(c[k]) and c[k] >= 0 for k in ("ts", "kp", "ki", "kd", "n"))
                   and c["ts"] > 0 and c["n"] * c["ts"] < 2 and c["u_min"] < c["u_max"])
    try:
        ctl = PidController(p)
    except ValueError as exc:
        assert _PID_NAMES.search(str(exc)), str(exc)
        assert invalid, (c, str(exc))
        event("refused")
        return
    event("built")
    assert not invalid, f"invalid parameters were accepted: {c}"
    rng = np.random.default_rng(seed)
    ctl.reset(0.0, rng.uniform(c["u_min"], c["u_max"]))
    for _ in range(30):
        out = ctl.step(rng.uniform(-3, 3), np.array([rng.uniform(-3, 3)]), rng.uniform(-50, 50))
        assert math.isfinite(out.u) and c["u_min"] <= out.u <= c["u_max"], (out, c)
        assert math.isfinite(out.u_feedback) and math.isfinite(out.u_integral), out


# ============================================================================ identification
# Numeric arrays (non-numeric input: test_identification_non_numeric_input_is_refused).
numeric_dtypes = st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.bool_])


def garbage_arrays(max_side: int = 12):
    """Any numeric array: any shape up to 3-D (0-d included), any values incl. NaN/Inf."""
    return numeric_dtypes.flatmap(lambda dt: arrays(
        dt, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=max_side)))


def _all_finite(*values) -> bool:
    return all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in values)


def _check_stage1(r: idf.Stage1Result) -> None:
    assert r.phi.shape == (9,) and r.phi_std.shape == (9,) and r.independence.shape == (9,)
    assert _all_finite(r.phi, r.phi_std, r.residual_rms_Nm, r.condition_number,
                       r.condition_regularized, r.independence), r
    assert r.n_samples > 0


def _check_stage2(m: idf.JointModel) -> None:
    assert _all_finite(m.as_array(), m.std, m.residual_rms_Nm, m.condition_number), m
    assert m.inertia_kgm2 > 0 and m.damping_Nms >= 0  # physical, or refused


def _ident(call):
    with _quiet():
        try:
            result = call()
        except idf.IdentificationError as exc:
            assert str(exc), "empty refusal message"
            event("refused: " + re.sub(r"[-+.\d]+(e[-+]?\d+)?", "#", str(exc))[:40])
            return None
    event("identified")
    return result


@FUZZ
@given(t=garbage_arrays(), q=garbage_arrays(), e=garbage_arrays(), u=garbage_arrays(),
       joint=st.sampled_from(["hip", "knee", "ankle", ""]))
def test_identification_garbage_arrays_give_identification_error(t, q, e, u, joint) -> None:
    """Small garbage arrays of any shape: always the documented refusal (too few samples,
    wrong shape, non-finite...), never another exception, never a result."""
    assert _ident(lambda: idf.identify_stage1(t, q, e)) is None
    assert _ident(lambda: idf.identify_stage2(t, q, u, joint)) is None
    assert _ident(lambda: idf.identify_from_arrays(t, q, e, u)) is None
    assert _ident(lambda: idf.estimate_derivatives(t, q, e)) is None


amplitudes = st.sampled_from([0.0, 1e-300, 1e-12, 1e-3, 0.3, 1.0, 30.0, 1e6, 1e100, 1e153,
                              1e300])


@st.composite
def records(draw):
    """Uniformly sampled records: either leg-like (angles a multisine, efforts from the
    2-DOF model with random phi, commands from random SISO models: identifiable) or random
    content, at random scales; and, sometimes, one defect: a NaN, a time step backwards,
    jitter, a wrong length."""
    n = draw(st.one_of(st.sampled_from([0, 1, 4, 5, 60, 180]), st.integers(700, 1500),
                       st.integers(700, 1500)))
    dt = draw(st.sampled_from([0.01, 0.01, 0.01, 0.001, 0.05]))
    t = draw(st.floats(0.0, 100.0)) + np.arange(n) * dt
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    noise = draw(st.sampled_from([0.0, 1e-6, 1e-3, 1.0]))
    if draw(st.booleans()):
        amp = draw(st.sampled_from([1e-6, 0.05, 0.3, 1.0]))
        f = rng.uniform(0.2, 2.0, (2, 3))
        ph = rng.uniform(0.0, 6.0, (2, 3))
        arg = 2 * np.pi * f[None] * t[:, None, None] + ph[None]
        w = 2 * np.pi * f[None]
        q = amp * np.sin(arg).sum(axis=2) + rng.uniform(-0.5, 0.5, 2)
        dq = amp * (w * np.cos(arg)).sum(axis=2)
        ddq = -amp * (w**2 * np.sin(arg)).sum(axis=2)
        phi = LegParams().phi() * rng.uniform(0.5, 2.0, 9) * draw(st.sampled_from([0.0, 1.0,
                                                                                  1e3]))
        e = inverse_dynamics(phi, q, dq, ddq) if n else np.zeros((0, 2))
        abc = rng.uniform([0.01, 0.0, -5.0], [2.0, 3.0, 30.0], (2, 3))
        u = abc[:, 0] * ddq + abc[:, 1] * dq + abc[:, 2] * np.sin(q)
    else:
        def signal():
            a = draw(amplitudes)
            f = draw(st.sampled_from([0.0, 0.3, 1.1, 2.7, 40.0]))
            with np.errstate(over="ignore", invalid="ignore"):
                return a * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 6, 2)) + \
                    draw(st.floats(-2.0, 2.0))
        q, e, u = signal(), signal(), signal()
    q = q + noise * 1e-3 * rng.standard_normal(q.shape)
    e = e + noise * rng.standard_normal(e.shape)
    u = u + noise * rng.standard_normal(u.shape)
    defect = draw(st.sampled_from(["none", "none", "none", "nan", "backwards", "jitter",
                                   "length"]))
    if n > 3:
        k = draw(st.integers(1, n - 2))
        if defect == "nan":
            draw(st.sampled_from([q, e, u]))[k, draw(st.integers(0, 1))] = \
                draw(st.sampled_from([math.nan, math.inf]))
        elif defect == "backwards":
            t[k] = t[k - 1] - dt
        elif defect == "jitter":
            t[k] += 0.3 * dt
        elif defect == "length":
            e = e[:-1]
    return t, q, e, u


@FEW
@given(rec=records())
def test_identification_random_records_refused_or_finite(rec) -> None:
    t, q, e, u = rec
    s1 = _ident(lambda: idf.identify_stage1(t, q, e))
    if s1 is not None:
        _check_stage1(s1)
    for j, joint in enumerate(("hip", "knee")):
        m = _ident(lambda: idf.identify_stage2(t, q[:, j], u[:, j], joint))
        if m is not None:
            _check_stage2(m)
    both = _ident(lambda: idf.identify_from_arrays(t, q, e, u))
    if both is not None:
        _check_stage1(both[0])
        for m in both[1]:
            _check_stage2(m)


option_cases = corrupted(
    good={"cutoff": st.floats(0.5, 30.0), "order": st.integers(1, 8),
          "trim": st.one_of(st.none(), st.floats(0.0, 1.0)), "min_samples": st.integers(1, 900),
          "reg": st.floats(0.0, 1e3), "max_cond": st.floats(1e3, 1e12),
          "shift": st.floats(-3.0, 3.0)},
    bad={"cutoff": st.sampled_from([0.0, -1.0, math.nan, math.inf, 45.0]),
         "order": st.sampled_from([0, -1, 9, 4.0, True]),
         "trim": st.sampled_from([-0.5, math.nan, math.inf, 20.0]),
         "min_samples": st.integers(-10, 0) | st.integers(1500, 3000),
         "reg": st.sampled_from([-1.0, math.nan]),
         "max_cond": st.sampled_from([0.0, 1.0, math.nan, -1.0]),
         "shift": st.sampled_from([math.nan, math.inf])})


@FEW
@given(c=option_cases)
def test_identification_random_options_refused_or_finite(c) -> None:
    """The tuning options on a good record: refused by IdentificationError or a finite fit."""
    t, q, u = _smooth_record()
    m = _ident(lambda: idf.identify_stage2(
        t, q, u, "hip", cutoff_hz=c["cutoff"], filter_order=c["order"], trim_s=c["trim"],
        min_samples=c["min_samples"], regularization=c["reg"], max_condition=c["max_cond"],
        command_shift_samples=c["shift"]))
    if m is not None:
        _check_stage2(m)


_SMOOTH: tuple | None = None


def _smooth_record():
    """A SISO joint driven by a smooth multisine (stage 2 identifies it exactly)."""
    global _SMOOTH
    if _SMOOTH is None:
        t = np.arange(1500) * 0.01
        q = 0.3 * np.sin(2 * np.pi * 0.5 * t) + 0.2 * np.sin(2 * np.pi * 1.3 * t + 1.0)
        dq = np.gradient(q, t)
        ddq = np.gradient(dq, t)
        u = 1.1 * ddq + 1.8 * dq + 20.9 * np.sin(q)
        _SMOOTH = (t, q, u)
    return _SMOOTH


# ============================================================================ model files
def _read(text: str):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "model.yaml"
        p.write_text(text, encoding="utf-8")
        try:
            return model_io.read_model_file(p)
        except model_io.ModelFileError as exc:
            assert str(p) in str(exc)  # names the file
            return None


def _check_models(result) -> None:
    models, phi = result
    assert models and set(models) <= {"hip", "knee"}
    for m in models.values():
        assert isinstance(m, SisoModel)
        assert _all_finite(m.as_array()) and m.inertia_kgm2 > 0 and m.damping_Nms >= 0
    assert phi is None or (phi.shape == (9,) and _all_finite(phi))


@FUZZ
@given(text=st.text(max_size=300))
def test_model_file_random_text(text: str) -> None:
    result = _read(text)
    event("valid" if result is not None else "refused")
    if result is not None:
        _check_models(result)


# Numbers up to 1e300 (ints beyond float range: test_model_file_huge_integer_is_refused).
numbers = st.one_of(finite, non_finite, st.integers(-10**300, 10**300))
values = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=5),
                   st.lists(numbers, max_size=3))
good_section = st.fixed_dictionaries(
    {"joint": st.sampled_from(["hip", "knee"]),
     "model_inertia_kgm2": st.floats(1e-6, 1e6) | st.integers(1, 10**300),
     "model_damping_Nms": st.floats(0.0, 1e6) | st.integers(0, 10),
     "model_stiffness_Nm": st.floats(-1e6, 1e6) | st.integers(-10**300, 10**300)},
    optional={"feedforward_phi": st.lists(st.floats(-1e6, 1e6) | st.integers(-9, 9),
                                          min_size=9, max_size=9),
              "other": values})
any_section = st.fixed_dictionaries({}, optional={
    "joint": st.one_of(st.sampled_from(["hip", "knee", "ankle"]), values),
    "model_inertia_kgm2": st.one_of(numbers, values),
    "model_damping_Nms": st.one_of(numbers, values),
    "model_stiffness_Nm": st.one_of(numbers, values),
    "feedforward_phi": st.one_of(st.lists(numbers, min_size=8, max_size=10), values),
    "other": values,
})
documents = st.one_of(
    st.dictionaries(st.sampled_from(["gpc_hip", "gpc_knee", "pid_hip", "x"]),
                    st.fixed_dictionaries({"ros__parameters": good_section}), min_size=1,
                    max_size=2),
    st.dictionaries(st.sampled_from(["gpc_hip", "gpc_knee", "pid_hip", "x"]),
                    st.one_of(st.fixed_dictionaries({"ros__parameters": good_section}),
                              st.fixed_dictionaries({"ros__parameters": any_section}),
                              st.fixed_dictionaries({"ros__parameters": values}), values),
                    max_size=3),
    values)


def _expected_valid(doc) -> bool:
    """The documented rules, stated independently of model_io."""
    def num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if not isinstance(doc, dict) or not doc:
        return False
    for body in doc.values():
        if not isinstance(body, dict) or not isinstance(body.get("ros__parameters"), dict):
            return False
        p = body["ros__parameters"]
        if p.get("joint") not in ("hip", "knee"):
            return False
        abc = [p.get(k) for k in ("model_inertia_kgm2", "model_damping_Nms",
                                  "model_stiffness_Nm")]
        if not all(num(v) for v in abc) or not abc[0] > 0 or not abc[1] >= 0:
            return False
        if "feedforward_phi" in p:
            phi = p["feedforward_phi"]
            if not (isinstance(phi, list) and len(phi) == 9 and all(num(x) for x in phi)):
                return False
    return True


@FUZZ
@given(doc=documents)
def test_model_file_random_documents(doc) -> None:
    result = _read(yaml.safe_dump(doc))
    event("valid" if result is not None else "refused")
    assert (result is not None) == _expected_valid(doc), (doc, result)
    if result is not None:
        _check_models(result)
        for body in doc.values():
            p = body["ros__parameters"]
            m = result[0][p["joint"]]
            if m == SisoModel(float(p["model_inertia_kgm2"]), float(p["model_damping_Nms"]),
                              float(p["model_stiffness_Nm"])):
                break
        else:
            pytest.fail(f"no section's numbers were read back: {doc} -> {result}")


# ============================================================================ metrics
@FUZZ
@given(t=arrays(np.float64, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
                elements=st.floats(-1e3, 1e3)),
       a=arrays(np.float64, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
                elements=st.floats(-1e3, 1e3)),
       b=arrays(np.float64, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
                elements=st.floats(-1e3, 1e3)),
       sort=st.booleans())
def test_metrics_bad_shapes_give_value_error(t, a, b, sort) -> None:
    if sort and t.ndim == 1:
        t = np.sort(t)
    ok_t = t.ndim == 1 and t.size >= 2 and bool(np.all(np.diff(t) >= 0))
    ok = ok_t and a.shape == (t.size, 2) and b.shape == (t.size, 2)
    for f in (metrics.tracking_metrics, metrics.electrical_energy_J):
        if ok:
            out = f(t, a, b)
            assert set(out) == {"hip", "knee"}
        else:
            with pytest.raises(ValueError, match=r"shape|non-decreasing"):
                f(t, a, b)
    if a.ndim == 2 and a.shape[1] == 2 and a.shape[0] >= 2:
        out = metrics.command_metrics(a)
        assert all(math.isfinite(v) for j in out.values()
                   for v in (j.peak, j.rms, j.increment_rms))
    else:
        with pytest.raises(ValueError, match=r"u has shape"):
            metrics.command_metrics(a)


# ============================================================================ found by fuzzing
def _design_or_refusal(model: SisoModel, ts: float, n2: int) -> None:
    params = GpcParams(sample_time_s=ts, n2=n2, nu=1, lambda_=0.0, u_min=-1.0, u_max=1.0)
    with _quiet():
        try:
            ctl = GpcIController(model, params)
        except ValueError as exc:
            assert _GPC_NAMES.search(str(exc)), str(exc)
            return
    out = ctl.step(0.0, np.ones(n2 + 1))
    assert math.isfinite(out.u) and -1.0 <= out.u <= 1.0


@pytest.mark.parametrize("model, ts, n2", [
    (SisoModel(0.01, 0.0, -336.0), 0.046875, 3),   # found by the fuzzer: |z| ~ 5e3
    (SisoModel(1.103, 1.79, -1e6), 0.01, 22),      # the paper's hip with c = -1e6
])
def test_strongly_unstable_model_is_refused_by_name_or_designed(model, ts, n2) -> None:
    """Regression: these raised ArithmeticError ('Diophantine split left low-order terms:
    internal error') before the Diophantine check's tolerance became relative."""
    _design_or_refusal(model, ts, n2)


@pytest.mark.parametrize("a", [1e-6, 1e-9])
def test_extreme_model_refusal_names_the_model(a: float) -> None:
    """Regression: with a = 1e-6 (c = -20, 10 ms, N2 = 22) the step response overflowed and
    np.linalg.cond raised LinAlgError('SVD did not converge'), whose text named neither the
    model nor the rule; a = 1e-9 overflows already in the ZOH discretisation. Now a plain
    ValueError names the model's a (and b, c) and says why."""
    model = SisoModel(a, 0.0, -20.0)
    params = GpcParams(sample_time_s=0.01, n2=22, nu=1, lambda_=0.0, u_min=-1.0, u_max=1.0)
    with pytest.raises(ValueError) as exc:
        GpcIController(model, params)
    assert not isinstance(exc.value, np.linalg.LinAlgError)
    text = str(exc.value)
    assert f"model.inertia_kgm2 = {a!r}" in text, text
    assert "model.stiffness_Nm = -20.0" in text and "ill-conditioned" in text, text
    assert _GPC_NAMES.search(text), text
    _design_or_refusal(model, 0.01, 22)  # and the fuzzers' helper accepts the refusal


@pytest.mark.parametrize("key", ["model_inertia_kgm2", "feedforward_phi"])
def test_model_file_huge_integer_is_refused(tmp_path, key) -> None:
    """Regression: an integer beyond float range made math.isfinite() raise OverflowError."""
    big = "1" + "0" * 400
    params = {"joint": "hip", "model_inertia_kgm2": 1.0, "model_damping_Nms": 1.0,
              "model_stiffness_Nm": 1.0}
    text = yaml.safe_dump({"gpc_hip": {"ros__parameters": params}})
    if key == "feedforward_phi":
        text += f"    feedforward_phi: [{big}, 1, 1, 1, 1, 1, 1, 1, 1]\n"
    else:
        text = text.replace("model_inertia_kgm2: 1.0", f"model_inertia_kgm2: {big}")
    p = tmp_path / "model.yaml"
    p.write_text(text)
    with pytest.raises(model_io.ModelFileError, match=key):
        model_io.read_model_file(p)


def test_model_file_not_text_is_refused(tmp_path) -> None:
    """Regression: a file that is not UTF-8 text raised UnicodeDecodeError."""
    p = tmp_path / "model.yaml"
    p.write_bytes(b"\xff\xfe\x00 not a model")
    with pytest.raises(model_io.ModelFileError, match="model.yaml"):
        model_io.read_model_file(p)


@pytest.mark.parametrize("t", [["a"] * 200, {"t": 1}, [[0.0, 1.0], [2.0]]])
def test_identification_non_numeric_input_is_refused(t) -> None:
    """Regression: strings, a dict or ragged lists escaped np.asarray(x, dtype=float) as a
    bare ValueError / TypeError that did not name the input."""
    with pytest.raises(idf.IdentificationError, match="t_s"):
        idf.identify_stage1(t, np.zeros((200, 2)), np.zeros((200, 2)))


# Regression: a mask of the wrong length is a ValueError naming the mask.
@pytest.mark.parametrize("which", ["command", "energy"])
def test_metrics_mask_of_wrong_length_is_refused(which) -> None:
    t, z, mask = np.arange(10.0), np.zeros((10, 2)), np.ones(3, dtype=bool)
    with pytest.raises(ValueError, match="mask"):
        if which == "command":
            metrics.command_metrics(z, mask=mask)
        else:
            metrics.electrical_energy_J(t, z, z, mask=mask)


def _knee_controllers():
    model, p = PAPER_GPC["knee"]
    return [GpcIController(model, dataclasses.replace(p, u_min=-16.0, u_max=16.0)),
            PidController(PidParams(u_min=-16.0, u_max=16.0))]


@pytest.mark.parametrize("index", [0, 1], ids=["gpc", "pid"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_controller_refuses_non_finite_measurement_and_keeps_its_state(index, bad) -> None:
    ctl, twin = _knee_controllers()[index], _knee_controllers()[index]
    w = np.full(ctl.preview_samples + 1, 0.2)
    for c in (ctl, twin):
        c.step(0.1, w)
    with pytest.raises(ValueError, match=r"input not finite: y_rad = "):
        ctl.step(bad, w)
    assert ctl.step(0.1, w) == twin.step(0.1, w)  # nothing of it was kept


# Regression: a non-finite reference sample or u_ff is refused like a non-finite measurement
# (ValueError, state unchanged), so it can neither escape the limits nor poison the memory.
@pytest.mark.parametrize("index", [0, 1], ids=["gpc", "pid"])
def test_controller_non_finite_reference_does_not_escape_the_limits(index) -> None:
    ctl = _knee_controllers()[index]
    w = np.zeros(ctl.preview_samples + 1)
    w[0] = w[-1] = math.nan
    try:
        out = ctl.step(0.0, w)
    except ValueError:
        out = None  # refusing is fine
    assert out is None or -16.0 <= out.u <= 16.0
    after = ctl.step(0.0, np.zeros(ctl.preview_samples + 1))
    assert math.isfinite(after.u)  # and one NaN must not poison every later step


@pytest.mark.parametrize("joint, speed", [(0, 15.0), (0, -15.0), (1, 45.0), (1, -45.0)])
@pytest.mark.parametrize("cmd", [-1e9, -34.2, 0.0, 34.2, 1e9])
def test_voltage_mode_over_speed_stays_within_the_voltage_limit(joint, speed, cmd) -> None:
    """Regression: in voltage mode above the speed where back-EMF exceeds vmax + R imax (hip
    ~13 rad/s, knee ~37 rad/s) the current was clamped to the limit and the reported winding
    voltage R imax + emf exceeded the drive's limit (38.8 V > 34.2 V at 14 rad/s), while torque
    mode reported the supply and the back-EMF current. Now both modes agree: the drive sits at
    the rail opposing the back-EMF and the back-EMF current flows (it cannot be limited)."""
    m = DEFAULT_MOTORS[joint]
    vmax, res, imax = m.voltage_limit_V, m.resistance_ohm, m.current_limit_A
    q0 = [0.5, -1.2]
    dq0 = [0.0, 0.0]
    dq0[joint] = speed
    states = []
    for mode in (DriveMode.VOLTAGE, DriveMode.TORQUE):
        p = LegPlant(mode=mode, dt_s=0.001, seed=0)
        p.reset(q0, dq0)
        c = [0.0, 0.0]
        c[joint] = cmd
        # the other joint shorted (0 V in both modes), so only this joint's drive differs
        states.append(p.step(c, safe=[j != joint for j in (0, 1)]))
    sv, st_ = states
    emf = m.back_emf_Vs * m.gear_ratio * sv.dq_rad_s[joint]
    assert abs(emf) > vmax + res * imax            # still over-speed after the period
    rail = math.copysign(vmax, emf)
    assert abs(sv.voltage_V[joint]) <= vmax, sv.voltage_V
    assert sv.voltage_V[joint] == rail
    assert sv.current_A[joint] == pytest.approx((rail - emf) / res, rel=1e-12)
    assert abs(sv.current_A[joint]) > imax and sv.saturated[joint]
    # the same physics as the torque-mode drive, whatever either command
    np.testing.assert_array_equal(sv.dq_rad_s, st_.dq_rad_s)
    np.testing.assert_array_equal(sv.current_A, st_.current_A)
    assert sv.voltage_V[joint] == pytest.approx(st_.voltage_V[joint], rel=1e-12)
