"""core.adaptation: the walking window, the update guards, lambda's rescaling, and the
windowed estimate against the leg's own parameters (closed form, Eq. 7)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gpcleg_ros.core.adaptation import (ModelUpdate, SwapRules, WalkingWindow, estimate,
                                        judge_update, rescale_lambda, walking_record)
from gpcleg_ros.core.closed_loop import Feedforward, simulate
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.gpc import FAST_GPC, GpcIController, SisoModel
from gpcleg_ros.core.identification import IdentificationError
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams


def test_window_keeps_the_last_states_in_order_and_matches_commands_by_stamp() -> None:
    w = WalkingWindow(4)
    for k in range(6):
        w.push_state(k * 10, (k, -k), (2 * k, -2 * k))
        if k != 4:
            w.push_command(0, k * 10, 100 + k)
        w.push_command(1, k * 10, 200 + k)
    w.push_state(50, (9, 9), (9, 9))      # equal stamp: ignored
    w.push_command(0, 0, 1.0)             # its state left the window: ignored
    w.push_command(1, 70, 207.0)          # before its state: kept for it
    w.push_state(70, (7, -7), (14, -14))
    t, q, e, u = w.arrays()
    assert t.tolist() == [30, 40, 50, 70]
    assert q[:, 0].tolist() == [3, 4, 5, 7] and e[:, 1].tolist() == [-6, -8, -10, -14]
    assert np.isnan(u[1, 0]) and np.isnan(u[3, 0])
    assert u[:, 1].tolist() == [203, 204, 205, 207] and u[0, 0] == 103
    w.push_command(0, 40, 555.0)          # first one heard counts: 40 had none, now set
    w.push_command(0, 40, 666.0)
    assert w.arrays()[3][1, 0] == 555.0
    with pytest.raises(ValueError, match="capacity"):
        WalkingWindow(1)


def test_walking_record_holds_commands_and_starts_at_the_first_answered_state() -> None:
    t = np.arange(5, dtype=np.int64)
    u = np.array([[np.nan, 1.0], [2.0, 3.0], [np.nan, 4.0], [5.0, np.nan], [6.0, 7.0]])
    q = np.arange(10.0).reshape(5, 2)
    t2, q2, _, u2 = walking_record(t, q, q, u)
    assert t2.tolist() == [1, 2, 3, 4] and q2[0].tolist() == [2.0, 3.0]
    assert u2.tolist() == [[2.0, 3.0], [2.0, 4.0], [5.0, 4.0], [6.0, 7.0]]
    with pytest.raises(IdentificationError, match="no state is answered"):
        walking_record(t, q, q, np.full((5, 2), np.nan))


def test_rescaled_lambda_keeps_the_cost_balance() -> None:
    # k times the inertia, k times the torque for the same motion: lambda / k^2.
    assert rescale_lambda(1e-4, 0.1, 0.2) == pytest.approx(2.5e-5, rel=1e-15)
    assert rescale_lambda(3e-6, 1.5, 1.5) == 3e-6


PHI = LegParams().phi()
MODEL = SisoModel(0.12, 0.25, 1.6)


def _update(a: float = 0.15, phi: np.ndarray | None = None, std_rel: float = 0.01,
            joint: str = "knee") -> ModelUpdate:
    p = PHI * 1.25 if phi is None else phi
    m = SisoModel(a, 0.25, 1.6)
    return ModelUpdate(joint, m, std_rel * np.abs(m.as_array()), p, std_rel * np.abs(p),
                       0, 3_300_000_000, 0.1, 1e4)


def test_judge_accepts_a_supported_change_and_names_every_refusal() -> None:
    rules = SwapRules()
    assert judge_update(_update(), MODEL, PHI, 5_000_000_000, None, rules) is None
    # without a feedforward in force only the SISO model is compared
    assert judge_update(_update(), MODEL, None, 0, None, rules) is None
    cases = {
        "not physical: knee model.inertia_kgm2": _update(a=-0.1),
        "not physical: phi5_gravity_knee_Nm": _update(phi=PHI * np.r_[1, 1, 1, 1, -1, 1, 1, 1, 1]),
        "not physical: phi must be 9 finite": _update(phi=np.r_[PHI[:8], np.nan]),
        "too uncertain: knee.a": _update(std_rel=0.3),
        "implausible change: knee.a 0.12 -> 0.24": _update(a=0.24),
        "implausible change: phi1_inertia_kgm2": _update(phi=PHI * 2.0),
    }
    for text, upd in cases.items():
        reason = judge_update(upd, MODEL, PHI, 0, None, rules)
        assert reason is not None and reason.startswith(text), (text, reason)
    # the damping is not ratio-bounded (a walking fit's b is the viscous part alone: about half
    # of an excitation experiment's), only physical and certain
    halved = replace(_update(), model=SisoModel(0.15, 0.1, 1.6),
                     model_std=0.01 * np.array([0.15, 0.1, 1.6]))
    assert judge_update(halved, MODEL, PHI, 0, None, rules) is None
    # the rate limit, in stamp time
    reason = judge_update(_update(), MODEL, PHI, 3_000_000_000, 2_000_000_000, rules)
    assert reason is not None and reason.startswith("rate limit: 1 s since the last swap")
    assert judge_update(_update(), MODEL, PHI, 4_000_000_000, 2_000_000_000, rules) is None
    # a change within the noise, or below the relative floor, is not supported
    same = _update(a=0.1201, phi=PHI * 1.001, std_rel=1e-5)
    reason = judge_update(same, MODEL, PHI, 0, None, rules)
    assert reason is not None and reason.startswith("no change the data support")
    noisy = _update(a=0.13, phi=PHI * 1.05, std_rel=0.1)
    reason = judge_update(noisy, MODEL, PHI, 0, None, rules)
    assert reason is not None and "needs 3 sigma" in reason
    assert judge_update(noisy, MODEL, PHI, 0, None, replace(rules, min_change_sigma=0.5)) is None


@pytest.fixture(scope="module")
def heavy_walk():
    """A leg with masses and inertias x 1.3 walking at 1 kHz under the nominal GPC+I (the
    wrong model): 4.4 s of the core's closed loop, from the gait's first posture."""
    base = LegParams()
    leg = replace(base, m1_kg=base.m1_kg * 1.3, m2_kg=base.m2_kg * 1.3,
                  I1_kgm2=base.I1_kgm2 * 1.3, I2_kgm2=base.I2_kgm2 * 1.3)
    gait = GaitReference()
    ctls, models = [], []
    for joint in ("hip", "knee"):
        model, p = FAST_GPC[joint]
        ctls.append(GpcIController(model, p))
        models.append(model)
    plant = LegPlant(leg=leg, dt_s=p.sample_time_s, sensors=SensorParams(),
                     q0_rad=tuple(gait.sample(np.array([0.0]))[0][0]))
    res = simulate(ctls, plant, gait, 4.4, Feedforward(base.phi(), (models[0], models[1])))
    return leg, res


def test_estimate_from_a_walking_window_recovers_the_heavy_leg(heavy_walk) -> None:
    leg, res = heavy_walk
    sl = res.t_s >= 1.1            # three strides after the first
    w = WalkingWindow(int(sl.sum()))
    for k in np.flatnonzero(sl):
        stamp = int(round(res.t_s[k] * 1e9))
        w.push_state(stamp, tuple(res.q_meas_rad[k]), tuple(res.effort_Nm[k]))
        for j in range(2):
            w.push_command(j, stamp, float(res.command[k, j]))
    hip, knee = estimate(*w.arrays())
    truth = leg.phi()
    # the inertial and gravity parameters (phi1 - phi5) within 8 % of the leg's, closed form
    assert np.all(np.abs(hip.phi[:5] / truth[:5] - 1.0) < 0.08), hip.phi / truth
    # and nearer the heavy leg than the nominal model they started from
    nominal = LegParams().phi()
    assert np.all(np.abs(hip.phi[:5] - truth[:5]) < np.abs(nominal[:5] - truth[:5]))
    assert hip.window_end_ns - hip.window_start_ns == pytest.approx(3.3e9, abs=2e6)
    assert np.all(hip.phi_std >= 0) and knee.model.inertia_kgm2 > 0
    # a guard with the nominal model in force takes it: the change is supported
    assert judge_update(knee, SisoModel(0.108, 0.25, 1.65), nominal, 0, None, SwapRules()) is None
    # one stride does not determine the friction terms: refused by name, nothing returned
    short = WalkingWindow(1100)
    for k in np.flatnonzero(sl)[:1100]:
        stamp = int(round(res.t_s[k] * 1e9))
        short.push_state(stamp, tuple(res.q_meas_rad[k]), tuple(res.effort_Nm[k]))
        for j in range(2):
            short.push_command(j, stamp, float(res.command[k, j]))
    with pytest.raises(IdentificationError):
        estimate(*short.arrays())
