"""Core benchmark: closed-loop tracking and torque noise, and identification error per phi.

Run: ``python bench/bench_core.py`` (about a minute). No ROS: the core closed loop
(gpcleg_ros.core.closed_loop) on the default leg, actuators and sensors.

Printed, in one run:
* RMSE per joint after the first stride (the gait's 1.09 s) for the PID and GPC+I at the
  paper's 10 ms and at 1 ms, with sensor noise on, and the RMS torque noise each controller
  produces: the RMS difference between the command with sensor noise and the command of the
  same run without it;
* the identification error of every phi, noise-free and with the default sensors.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from gpcleg_ros.core.closed_loop import Feedforward, LoopResult, simulate
from gpcleg_ros.core.excitation import DEFAULT_PLAN, run_excitation
from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S, GaitReference
from gpcleg_ros.core.gpc import FAST_GPC, PAPER_GPC, GpcIController
from gpcleg_ros.core.identification import identify_from_arrays
from gpcleg_ros.core.leg import PHI_NAMES, LegParams
from gpcleg_ros.core.metrics import tracking_metrics
from gpcleg_ros.core.pid import PAPER_PID, PidController
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams

JOINTS = ("hip", "knee")


def make_plant(dt_s: float, noise: bool, q0: np.ndarray | None = None) -> LegPlant:
    """Default leg, actuators and sensors (noise switchable) at the control period dt_s."""
    return LegPlant(dt_s=dt_s, sensors=SensorParams(enabled=noise), substep_s=min(dt_s, 0.0005),
                    q0_rad=(0.0, 0.0) if q0 is None else q0)


def identify(dt_s: float, noise: bool):
    """Run the default excitation plan on the plant and identify both stages."""
    rec = run_excitation(make_plant(dt_s, noise), DEFAULT_PLAN)
    return identify_from_arrays(rec.t_s, rec.q_meas_rad, rec.effort_meas_Nm, rec.command_Nm,
                                plan=DEFAULT_PLAN)


def closed_loop(make_ctls, dt_s: float, strides: float, ff: Feedforward | None) -> tuple[LoopResult, np.ndarray]:
    """Run with sensor noise and without; return the noisy run and the RMS torque noise (2,)."""
    gait = GaitReference()
    q0 = gait.sample(np.array([0.0]))[0][0]
    runs = [simulate(make_ctls(), make_plant(dt_s, noise, q0), gait, strides * DEFAULT_STRIDE_TIME_S, ff)
            for noise in (True, False)]
    m = runs[0].t_s >= DEFAULT_STRIDE_TIME_S
    noise_rms = np.sqrt(np.mean((runs[0].command[m] - runs[1].command[m]) ** 2, axis=0))
    return runs[0], noise_rms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strides", type=float, default=5.0, help="strides per closed-loop run")
    args = parser.parse_args()
    t0 = time.perf_counter()

    print(f"== Identification (excitation.DEFAULT_PLAN tracked by PD, {DEFAULT_PLAN.duration_s:g} s at 10 ms)")
    phi_true = LegParams().phi()
    results = {}
    for noise in (False, True):
        s1, models = identify(0.01, noise)
        results[noise] = (s1, models)
    print(f"{'phi':>28s} {'true':>9s} {'noise-free':>11s} {'err %':>7s} {'noisy':>9s} {'err %':>7s}")
    for i, name in enumerate(PHI_NAMES):
        a, b = results[False][0].phi[i], results[True][0].phi[i]
        print(f"{name:>28s} {phi_true[i]:9.4f} {a:11.4f} {100 * (a / phi_true[i] - 1):7.2f} "
              f"{b:9.4f} {100 * (b / phi_true[i] - 1):7.2f}")
    for noise in (False, True):
        s1 = results[noise][0]
        print(f"  {'noisy' if noise else 'noise-free'}: max |err| {100 * np.max(np.abs(s1.phi / phi_true - 1)):.2f} %, "
              f"cond(Y^T Y) {s1.condition_number:.3g}, residual RMS {np.round(s1.residual_rms_Nm, 4)} N m")
    print("  noise: AS5048A 14-bit quantisation + 0.01 deg angle noise, ACS712 current-sense effort noise "
          "(core/sensors.py)")
    s1, models = results[True]
    for m in models:
        print(f"  stage 2 {m.joint}: a {m.inertia_kgm2:.4f} kg m^2, b {m.damping_Nms:.4f} N m s, "
              f"c {m.stiffness_Nm:.4f} N m (residual {m.residual_rms_Nm:.3f} N m)")

    # 1 ms identification for the 1 ms design (the controller's model is identified at its rate).
    s1_fast, models_fast = identify(0.001, True)
    ident = {j: models_fast[i].siso_model() for i, j in enumerate(JOINTS)}
    ff_fast = Feedforward(s1_fast.phi, (ident["hip"], ident["knee"]))

    def pid(dt: float):
        return lambda: [PidController(replace(PAPER_PID[j], sample_time_s=dt)) for j in JOINTS]

    def paper_gpc():
        return [GpcIController(*PAPER_GPC[j]) for j in JOINTS]

    def fast_gpc():
        return [GpcIController(ident[j], FAST_GPC[j][1]) for j in JOINTS]

    rows = [
        ("10 ms", "PID (paper gains)", pid(0.01), 0.01, None),
        ("10 ms", "GPC+I (paper design)", paper_gpc, 0.01, None),
        ("1 ms", "PID (paper gains)", pid(0.001), 0.001, None),
        ("1 ms", "GPC+I (1 kHz design, identified, T filter, feedforward)", fast_gpc, 0.001, ff_fast),
    ]
    print(f"\n== Closed loop on the Fukuchi mean gait, sensor noise on, {args.strides:g} strides; "
          "RMSE after the first stride")
    print(f"{'Ts':>6s} {'controller':58s} {'hip deg':>8s} {'knee deg':>8s} {'noise hip':>10s} {'noise knee':>10s} {'sat %':>6s}")
    for ts_name, name, mk, dt, ff in rows:
        run, noise_rms = closed_loop(mk, dt, args.strides, ff)
        m = tracking_metrics(run.t_s, run.q_true_rad, run.q_ref_rad, from_s=DEFAULT_STRIDE_TIME_S)
        print(f"{ts_name:>6s} {name:58s} {m['hip'].rmse_deg:8.3f} {m['knee'].rmse_deg:8.3f} "
              f"{noise_rms[0]:8.3f} Nm {noise_rms[1]:8.3f} Nm {100 * run.saturated.mean():6.2f}")
    print(f"\n(total {time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
