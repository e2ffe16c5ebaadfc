"""Identification benchmark: issue 11's "within 2 % noise-free and 5 % with sensor noise on
every patient, in lockstep and in realtime".

Run: ``.venv/bin/python bench/bench_identification.py`` (about 6 minutes at 100 Hz). For every
patient preset of the population study (gpcleg_ros/study_grid.py PATIENT_PRESETS: nominal,
light, heavy, long_shank, high_friction), sensor noise off and on, the identification
experiment (``identifier``, mode ``experiment``, the 47 s Fourier plan) runs

* in lockstep, in this process (``experiment.identify_phase``, as ``experiment`` runs it);
* in realtime, as separate processes on the wall clock (``leg_plant`` and ``identifier``, the
  plant in its default realtime timing mode; ``--parallel`` runs, default 2, at once, each in
  its own ROS domain with discovery limited to localhost).

Printed per row: the largest |phi_i / phi_true,i - 1| over the nine stage-1 parameters (and
which one), phi_true being the closed form of Eq. (7) for the leg the plant ran
(``experiment.config_leg``), against the target (2 % noise-free, 5 % with noise). Options:
``--rates 100,1000``, ``--patients a,b``, ``--parallel N``, ``--domain N`` (first domain).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402

TARGET_PCT = {False: 2.0, True: 5.0}


def case_config(rate_hz: float, patient: str, noise: bool, tmp: Path) -> Path:
    """The shipped config of the rate with the patient's leg.* and sensor_noise."""
    from gpcleg_ros.core.leg import LegParams
    from gpcleg_ros.study_grid import PATIENT_PRESETS

    base = LegParams()
    leg = {f"leg.{k}": getattr(base, k) * f for k, f in PATIENT_PRESETS[patient].items()}
    extra = {"leg_plant": {**leg, "sensor_noise": noise}}
    d = tmp / f"{patient}_{'noise' if noise else 'exact'}_{rate_hz:g}"
    d.mkdir(parents=True, exist_ok=True)
    return bl.params_for_rate(rate_hz, d, extra)


def worst(phi: np.ndarray, truth: np.ndarray) -> tuple[float, str]:
    from gpcleg_ros.core.leg import PHI_NAMES

    err = 100 * np.abs(np.asarray(phi) / truth - 1.0)
    i = int(np.argmax(err))
    return float(err[i]), PHI_NAMES[i].split("_")[0]


def lockstep(cfg: Path, rate_hz: float, out: Path) -> np.ndarray:
    from gpcleg_ros.experiment import identify_phase

    ident, _ = identify_phase(cfg, out, rate_hz)
    if not ident.done.result():
        raise RuntimeError(f"lockstep identification refused: {ident.error}")
    return ident.stage1.phi


def realtime(cfg: Path, rate_hz: float, out: Path, domain: int) -> np.ndarray:
    from gpcleg_ros.core.model_io import read_model_file

    env = bl.ros_env(domain, "LOCALHOST")
    group = bl.ProcGroup()
    model = out / "realtime_model.yaml"
    try:
        group.start("leg_plant", [str(bl.BIN / "leg_plant"), "--ros-args", "--params-file",
                                  str(cfg)], env)
        ident = group.start("identifier", [
            str(bl.BIN / "identifier"), "--ros-args", "--params-file", str(cfg),
            "-p", f"identifier:output:={model}", "-p", f"identifier:rate_hz:={rate_hz}"], env)
        rc = ident.popen.wait(timeout=300)
        if rc != 0:
            raise RuntimeError(f"realtime identifier exited {rc}: {ident.log.read_text()[-800:]}")
        _, phi = read_model_file(model)
        return phi
    finally:
        group.stop()


def main() -> int:
    from gpcleg_ros.study_grid import PATIENT_PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="100")
    ap.add_argument("--patients", default=",".join(PATIENT_PRESETS))
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--domain", type=int, default=150)
    args = ap.parse_args()
    bl.set_ros_env(args.domain + 40, "OFF")     # this process: the lockstep runs only
    from gpcleg_ros.experiment import config_leg

    print(f"# bench_identification  {time.strftime('%Y-%m-%d %H:%M')}  {bl.machine()}")
    print("| rate | patient | sensor noise | lockstep: worst phi error | realtime: worst phi "
          "error | target | met |")
    print("|---:|---|---|---:|---:|---:|---|")
    all_met = True
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        cases = [(float(r), p, n) for r in args.rates.split(",")
                 for p in args.patients.split(",") for n in (False, True)]
        cfgs = {c: case_config(c[0], c[1], c[2], tmp) for c in cases}
        with ThreadPoolExecutor(max_workers=max(1, args.parallel)) as pool:
            futures = {c: pool.submit(realtime, cfgs[c], c[0], cfgs[c].parent,
                                      args.domain + i) for i, c in enumerate(cases)}
            for c in cases:
                rate, patient, noise = c
                truth = config_leg(cfgs[c]).phi()
                ls = worst(lockstep(cfgs[c], rate, cfgs[c].parent), truth)
                try:
                    rt: tuple[float, str] | None = worst(futures[c].result(), truth)
                    rt_text = f"{rt[0]:.2f} % ({rt[1]})"
                except RuntimeError as exc:
                    rt, rt_text = None, f"failed: {str(exc)[:80]}"
                target = TARGET_PCT[noise]
                met = ls[0] <= target and rt is not None and rt[0] <= target
                all_met &= met
                print(f"| {rate:g} Hz | {patient} | {'on' if noise else 'off'} | "
                      f"{ls[0]:.2f} % ({ls[1]}) | {rt_text} | {target:g} % | "
                      f"{'yes' if met else 'NO'} |", flush=True)
    print(f"(load average after: {os.getloadavg()[0]:.2f})")
    return 0 if all_met else 1


if __name__ == "__main__":
    sys.exit(main())
