"""Core costs: one GPC step, PID step, plant step, feedforward, identification (no ROS).

Run: ``.venv/bin/python bench/bench_core_costs.py [--repeats 7]`` (about 30 s); with
``GPCLEG_JIT=off`` in the environment, the pure-Python kernels (core/jit.py; the header names
the backend that ran).

Each figure is ``timeit``: a loop of ``number`` calls, repeated ``--repeats`` times; printed
is the median over the repeats of the time per call, in microseconds (the minimum in
brackets). Inputs are realistic: the controllers see a slowly moving measured angle and a
gait reference window, the plant is stepped with a gait-sized command (state carried over
from call to call, so the timing includes stick-slip and sensor work), identification runs
on 10 s of 1 kHz data from ``core.excitation.run_excitation``.

Rows:

* GPC+I step, the paper's 10 ms design (hip N2 = 22, Nu = 2, T = 1; knee N2 = 17);
* GPC+I step, the 1 kHz design ``FAST_GPC`` (N2 = 100, Nu = 5, T of order 2 / 3);
* PID step (the paper's gains);
* plant step (``LegPlant.step``: 2 / 20 RK4 substeps of 0.5 ms for 1 / 10 ms, sensors on),
  and ``LegPlant.advance`` (the same step without building the state records: the hot path
  of the closed loop and the plant node);
* ``feedforward_command`` (one joint, one sample), with numpy inputs and as the controller
  node calls it (phi as a tuple, the reference window as its (N2 + 1, 2) array);
* ``identify_from_arrays`` on 10 s of 1 kHz excitation data (stage 1 and 2, filtering): a
  10 s plan of both joints 4 s, hip alone 3 s, knee alone 3 s (``run_excitation``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
import timeit
from dataclasses import replace

import numpy as np

from gpcleg_ros.core import jit
from gpcleg_ros.core.excitation import (DEFAULT_TRAJECTORY, ExperimentPlan, ExperimentSegment,
                                        run_excitation, single_joint_trajectory)
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.gpc import FAST_GPC, PAPER_GPC, GpcIController, feedforward_command
from gpcleg_ros.core.identification import identify_from_arrays
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.core.pid import PAPER_PID, PidController
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams


def machine() -> str:
    model = "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{os.cpu_count()} CPUs ({model}), Python {platform.python_version()}, "
            f"numpy {np.__version__}, load average {os.getloadavg()[0]:.2f}")


def per_call_us(fn, number: int, repeats: int) -> tuple[float, float]:
    """(median, min) over ``repeats`` of the time per call, us."""
    fn()  # warm up
    times = timeit.repeat(fn, number=number, repeat=repeats)
    per = [t / number * 1e6 for t in times]
    return statistics.median(per), min(per)


def controller_bench(ctl, w_all: np.ndarray, j: int, number: int):
    """A callable stepping ``ctl`` along the reference with a measured angle near it."""
    n = ctl.preview_samples + 1
    m = w_all.shape[0] - n
    state = {"k": 0}
    wj = np.ascontiguousarray(w_all[:, j])

    def call() -> None:
        k = state["k"]
        w = wj[k:k + n]
        ctl.step(float(w[0]) + 1e-3, w, 0.0)
        state["k"] = (k + 1) % m
    return call


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="timeit repeats (median reported)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="multiply the call counts (shorter or longer runs)")
    args = ap.parse_args()
    r = args.repeats

    def num(n: int) -> int:
        return max(1, int(n * args.scale))

    print(f"# bench_core_costs  {time.strftime('%Y-%m-%d %H:%M')}  {machine()}")
    print(f"# median of {r} repeats, us per call [min]; kernels: {jit.BACKEND}")
    gait = GaitReference()
    rows: list[tuple[str, float, float]] = []

    for name, design, dt in (("paper 10 ms", PAPER_GPC, 0.01), ("FAST_GPC 1 kHz", FAST_GPC, 0.001)):
        t = np.arange(int(2.2 / dt)) * dt
        w_all = gait.sample(t)[0]
        for j, joint in enumerate(("hip", "knee")):
            model, params = design[joint]
            ctl = GpcIController(model, replace(params, u_min=-80.0, u_max=80.0))
            ctl.reset(float(w_all[0, j]))
            p = ctl.params
            med, mn = per_call_us(controller_bench(ctl, w_all, j, num(20000)), num(20000), r)
            rows.append((f"GPC+I step, {name}, {joint} (N2={p.n2}, Nu={p.nu}, "
                         f"nT={len(p.t_filter)})", med, mn))

    t = np.arange(2200) * 0.001
    w_all = gait.sample(t)[0]
    for j, joint in enumerate(("hip", "knee")):
        ctl = PidController(replace(PAPER_PID[joint], sample_time_s=0.001))
        ctl.reset(float(w_all[0, j]))
        med, mn = per_call_us(controller_bench(ctl, w_all, j, num(50000)), num(50000), r)
        rows.append((f"PID step, {joint}", med, mn))

    for dt in (0.001, 0.01):
        q0 = gait.sample(np.array([0.0]))[0][0]
        plant = LegPlant(dt_s=dt, sensors=SensorParams(), q0_rad=q0)
        cmd = np.array([5.0, 1.0])
        k = {"n": 0}

        for name in ("step", "advance"):
            def step(plant=plant, cmd=cmd, k=k, call=getattr(plant, name)) -> None:
                k["n"] += 1
                if k["n"] % 2000 == 0:  # keep it near the gait posture, not on a stop
                    plant.reset(q0)
                call(cmd)
            n = num(5000 if dt == 0.001 else 1000)
            med, mn = per_call_us(step, n, r)
            rows.append((f"plant {name}, {dt * 1e3:g} ms ({round(dt / 0.0005)} RK4 substeps, "
                         "sensors on)", med, mn))

    phi = LegParams().phi()
    w4 = gait.sample(np.arange(101) * 0.001)[0]
    for j, joint in enumerate(("hip", "knee")):
        model = FAST_GPC[joint][0]
        med, mn = per_call_us(lambda: feedforward_command(phi, model, j, w4, 0.001),
                              num(20000), r)
        rows.append((f"feedforward_command, {joint} (numpy phi and w)", med, mn))
        pt = tuple(float(x) for x in phi)   # as gpc_controller calls it
        med, mn = per_call_us(lambda: feedforward_command(pt, model, j, w4, 0.001),
                              num(20000), r)
        rows.append((f"feedforward_command, {joint} (tuple phi, the window: the node)",
                     med, mn))

    # 10 s: both joints 4 s (stage 1), then each joint alone 3 s (stage 2, after its 1 s fade-in).
    plan = ExperimentPlan((ExperimentSegment("both", DEFAULT_TRAJECTORY, 4.0),
                           ExperimentSegment("hip", single_joint_trajectory("hip"), 3.0),
                           ExperimentSegment("knee", single_joint_trajectory("knee"), 3.0)))
    plant = LegPlant(dt_s=0.001, sensors=SensorParams())
    t0 = time.perf_counter()
    rec = run_excitation(plant, plan)
    t_exc = time.perf_counter() - t0
    n_ident = max(1, min(r, 5))

    def ident() -> None:
        identify_from_arrays(rec.t_s, rec.q_meas_rad, rec.effort_meas_Nm, rec.command_Nm,
                             plan=plan)
    med, mn = per_call_us(ident, 1, n_ident)
    rows.append((f"identify_from_arrays, 10 s of 1 kHz ({rec.t_s.size} samples; "
                 f"median of {n_ident})", med, mn))

    width = max(len(x[0]) for x in rows)
    print(f"| {'what':{width}s} | median us | min us |")
    print(f"|{'-' * (width + 2)}|----------:|-------:|")
    for name, med, mn in rows:
        print(f"| {name:{width}s} | {med:9.1f} | {mn:6.1f} |")
    print(f"(run_excitation, 10 s at 1 kHz, for the data: {t_exc:.2f} s)")


if __name__ == "__main__":
    main()
