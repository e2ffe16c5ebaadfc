"""The core closed loop on the emulated leg: the paper's result and the 1 kHz design's targets."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gpcleg_ros.core.closed_loop import Feedforward, LoopResult, simulate
from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S, GaitReference
from gpcleg_ros.core.gpc import FAST_GPC, PAPER_GPC, GpcIController, GpcParams
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.core.metrics import tracking_metrics
from gpcleg_ros.core.pid import PAPER_PID, PidController
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams

JOINTS = ("hip", "knee")
STRIDES = 3


def _run(ctls, dt: float, noise: bool, ff: Feedforward | None = None) -> LoopResult:
    gait = GaitReference()
    q0 = gait.sample(np.array([0.0]))[0][0]
    plant = LegPlant(dt_s=dt, substep_s=min(dt, 0.0005), sensors=SensorParams(enabled=noise), q0_rad=q0)
    return simulate(ctls, plant, gait, STRIDES * DEFAULT_STRIDE_TIME_S, ff)


def _rmse(r: LoopResult) -> np.ndarray:
    m = tracking_metrics(r.t_s, r.q_true_rad, r.q_ref_rad, from_s=DEFAULT_STRIDE_TIME_S)
    return np.array([m[j].rmse_deg for j in JOINTS])


def _noise(mk, dt: float, ff: Feedforward | None = None) -> tuple[np.ndarray, np.ndarray]:
    noisy, clean = _run(mk(), dt, True, ff), _run(mk(), dt, False, ff)
    w = noisy.t_s >= DEFAULT_STRIDE_TIME_S
    return _rmse(noisy), np.sqrt(np.mean((noisy.command[w] - clean.command[w]) ** 2, axis=0))


@pytest.fixture(scope="module")
def paper_10ms() -> tuple[np.ndarray, np.ndarray]:
    return _noise(lambda: [GpcIController(*PAPER_GPC[j]) for j in JOINTS], 0.01)


def test_paper_gpc_beats_paper_pid_at_10ms(paper_10ms) -> None:
    gpc_rmse, _ = paper_10ms
    pid_rmse = _rmse(_run([PidController(PAPER_PID[j]) for j in JOINTS], 0.01, True))
    # model-notes.md, offline with an ideal actuator: PID 4.7 / 6.1 deg, GPC+I 0.56 / 1.32 deg.
    assert np.all(pid_rmse > 3.0) and np.all(pid_rmse < 8.0), pid_rmse
    assert gpc_rmse[0] == pytest.approx(0.56, abs=0.15) and gpc_rmse[1] == pytest.approx(1.32, abs=0.3)
    assert np.all(gpc_rmse < pid_rmse)


def test_fast_design_meets_targets(paper_10ms) -> None:
    """Issue 2's targets at 1 ms, sensor noise on: <= 0.5 deg on both joints, torque noise no
    larger than the paper's 10 ms design produces, and better than the PID at 1 ms."""
    _, paper_noise = paper_10ms
    phi = LegParams().phi()
    ff = Feedforward(phi, (FAST_GPC["hip"][0], FAST_GPC["knee"][0]))
    rmse, noise = _noise(lambda: [GpcIController(*FAST_GPC[j]) for j in JOINTS], 0.001, ff)
    pid_rmse = _rmse(_run([PidController(replace(PAPER_PID[j], sample_time_s=0.001)) for j in JOINTS], 0.001, True))
    assert np.all(rmse <= 0.5), rmse
    assert np.all(noise <= paper_noise), (noise, paper_noise)
    assert np.all(rmse < pid_rmse)


def test_fast_design_without_t_filter_amplifies_noise() -> None:
    """What the T polynomial buys: the same design with T = 1 puts far more noise in the motor."""
    mk = lambda tf: lambda: [GpcIController(FAST_GPC[j][0], replace(FAST_GPC[j][1], t_filter=tf)) for j in JOINTS]  # noqa: E731
    _, with_t = _noise(lambda: [GpcIController(*FAST_GPC[j]) for j in JOINTS], 0.001)
    _, without_t = _noise(mk(()), 0.001)
    assert np.all(without_t > 2.0 * with_t), (without_t, with_t)


def test_the_tuned_100hz_config_meets_issue_11s_100hz_target() -> None:
    """config/tuned_100hz.yaml, as the experiment runs it (the identified model, its stage-1
    feedforward, lambda rescaled to the identified inertia), tracks the gait within 0.5 deg
    on both joints, and makes no more torque noise than the paper's design (config/paper_100hz)
    in the same run: the command with sensor noise minus the same run without it, RMS."""
    from pathlib import Path

    import yaml

    from gpcleg_ros.core.excitation import DEFAULT_PLAN, run_excitation
    from gpcleg_ros.core.identification import identify_from_arrays

    config = Path(__file__).resolve().parents[2] / "config"
    rec = run_excitation(LegPlant(sensors=SensorParams(), dt_s=0.01, seed=11))
    s1, models = identify_from_arrays(rec.t_s, rec.q_meas_rad, rec.effort_meas_Nm,
                                      rec.command_Nm, plan=DEFAULT_PLAN)
    gait = GaitReference()
    q0 = gait.sample(np.array([0.0]))[0][0]
    ff = Feedforward(s1.phi, (models[0].siso_model(), models[1].siso_model()))

    def run(name: str, noise: bool) -> tuple[np.ndarray, np.ndarray]:
        cfg = yaml.safe_load((config / name).read_text())
        ctls = []
        for j, joint in enumerate(("hip", "knee")):
            p = cfg[f"gpc_{joint}"]["ros__parameters"]
            m = models[j].siso_model()
            lam = p["lambda"] * (p["model_inertia_kgm2"] / m.inertia_kgm2) ** 2
            ctls.append(GpcIController(m, GpcParams(
                sample_time_s=0.01, n1=p["n1"], n2=p["n2"], nu=p["nu"], lambda_=lam,
                t_filter=tuple(p["t_filter"]), ki_Nm_per_rad_s=p["ki"], u_min=p["u_min_Nm"],
                u_max=p["u_max_Nm"])))
        res = simulate(ctls, LegPlant(dt_s=0.01, sensors=SensorParams(enabled=noise), q0_rad=q0),
                       gait, 10.9, ff)
        return res.q_meas_rad - res.q_ref_rad, res.command

    k0 = 109  # after the first stride
    e, u = run("tuned_100hz.yaml", True)
    _, u_clean = run("tuned_100hz.yaml", False)
    _, u_paper = run("paper_100hz.yaml", True)
    _, u_paper_clean = run("paper_100hz.yaml", False)
    rmse = np.degrees(np.sqrt(np.mean(e[k0:] ** 2, axis=0)))
    noise = np.sqrt(np.mean((u - u_clean)[k0:] ** 2, axis=0))
    noise_paper = np.sqrt(np.mean((u_paper - u_paper_clean)[k0:] ** 2, axis=0))
    assert np.all(rmse <= 0.5), rmse                  # measured 0.15 / 0.24 deg
    assert np.all(noise <= noise_paper), (noise, noise_paper)  # 1.54 / 0.31 vs 4.85 / 0.52 N m
