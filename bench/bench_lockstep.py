"""Lockstep benchmark: the full graph in one process against the same loop in the core alone.

Run: ``.venv/bin/python bench/bench_lockstep.py`` (about two minutes); ``GPCLEG_JIT=off``
in the environment runs the pure-Python kernels (core/jit.py; the header names the backend).

Options: ``--sim-s S`` (simulated seconds per run, default 10), ``--repeats N`` (default 3,
the median is reported), ``--rates 1000,100``, ``--executor events|single``, ``--domain N``
(ROS_DOMAIN_ID, default 171; discovery OFF: nothing leaves the process), ``--profile FILE``
(cProfile of one 1 kHz graph run, for finding the hot spots).

Graph: leg_plant, gait_reference, gpc_hip, gpc_knee as Node objects on one executor (what
``composed`` runs), parameters config/fast_1khz.yaml + config/lockstep.yaml at 1 kHz and
config/paper_100hz.yaml + config/lockstep.yaml at 100 Hz, ``max_duration_s`` = ``--sim-s``.
Timed from the first published state to the plant's last step (start-up excluded).

Core: ``gpcleg_ros.core.closed_loop.simulate`` with the same controllers (FAST_GPC design and
limits of the config / PAPER_GPC), the same plant (default leg, actuators, sensors with noise,
RK4 0.5 ms) and, at 1 kHz, the same stage-1 feedforward (the config's ``feedforward_phi``).
The reference differs in one detail only: the core samples the gait directly, the graph
Hermite-interpolates the gait_reference's 20 ms grid. Printed: simulated seconds per wall
second of each, and graph / core.

Then (unless ``--no-experiment``) the wall time of the whole 10-stride
``experiment --config fast_1khz`` (identification included, bags and report written to a
temporary directory), in a process of its own as a user runs it.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402


def graph_run(rate: float, sim_s: float, executor_name: str, profile: str | None = None
              ) -> tuple[float, int]:
    """(wall s from the first state to the last step, steps) of one lockstep graph run."""
    import rclpy

    from gpcleg_ros.nodes import common
    from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
    from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
    from gpcleg_ros.nodes.leg_plant import LegPlantNode

    cfg = "paper_100hz.yaml" if rate == 100.0 else "fast_1khz.yaml"
    args = ["bench", "--ros-args", "--params-file", str(bl.CONFIG / cfg),
            "--params-file", str(bl.CONFIG / "lockstep.yaml"),
            "-p", f"leg_plant:max_duration_s:={sim_s}"]
    ctx = rclpy.Context()
    rclpy.init(args=args, context=ctx)
    nodes = []
    executor = None
    try:
        nodes = [LegPlantNode(context=ctx), GaitReferenceNode(context=ctx),
                 GpcControllerNode("gpc_hip", joint="hip", context=ctx),
                 GpcControllerNode("gpc_knee", joint="knee", context=ctx)]
        plant = nodes[0]
        if abs(plant.cfg.max_duration_s - sim_s) > 1e-9:
            raise RuntimeError(f"max_duration_s override not applied: {plant.cfg.max_duration_s}")
        executor = common.make_executor(executor_name, context=ctx)
        for n in nodes:
            executor.add_node(n)
        t_limit = time.monotonic() + 30.0
        while not plant.running and time.monotonic() < t_limit:
            executor.spin_once(timeout_sec=0.01)
        if not plant.running:
            raise RuntimeError("lockstep did not start in 30 s")
        k0 = plant.k
        prof = cProfile.Profile() if profile else None
        t0 = time.perf_counter()
        if prof:
            prof.enable()
        common.spin_until_shutdown(executor, plant.done, context=ctx)
        t1 = time.perf_counter()
        if prof:
            prof.disable()
            prof.dump_stats(profile)
        return t1 - t0, plant.k - k0
    finally:
        if executor is not None:
            executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def core_run(rate: float, sim_s: float) -> tuple[float, int]:
    """(wall s, steps) of core.closed_loop.simulate with the graph's controllers and plant."""
    import numpy as np

    from gpcleg_ros.core.closed_loop import Feedforward, simulate
    from gpcleg_ros.core.gait import GaitReference
    from gpcleg_ros.core.gpc import FAST_GPC, PAPER_GPC, GpcIController, SisoModel
    from gpcleg_ros.core.plant import LegPlant
    from gpcleg_ros.core.sensors import SensorParams

    cfg = yaml.safe_load((bl.CONFIG / ("paper_100hz.yaml" if rate == 100.0 else
                                       "fast_1khz.yaml")).read_text())
    design = PAPER_GPC if rate == 100.0 else FAST_GPC
    ctls, models = [], []
    for joint in ("hip", "knee"):
        p = cfg[f"gpc_{joint}"]["ros__parameters"]
        model = SisoModel(p["model_inertia_kgm2"], p["model_damping_Nms"], p["model_stiffness_Nm"])
        params = replace(design[joint][1], sample_time_s=1.0 / rate, u_min=p["u_min_Nm"],
                         u_max=p["u_max_Nm"], n2=p["n2"], nu=p["nu"], lambda_=p["lambda"],
                         t_filter=tuple(p["t_filter"]), ki_Nm_per_rad_s=p["ki"])
        ctls.append(GpcIController(model, params))
        models.append(model)
    phi = cfg["gpc_hip"]["ros__parameters"]["feedforward_phi"]
    ff = Feedforward(np.array(phi), (models[0], models[1])) if phi else None
    plant = LegPlant(dt_s=1.0 / rate, sensors=SensorParams(), q0_rad=(0.0, 0.0))
    gait = GaitReference()
    t0 = time.perf_counter()
    res = simulate(ctls, plant, gait, sim_s, ff)
    return time.perf_counter() - t0, res.t_s.size


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-s", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rates", default="1000,100")
    ap.add_argument("--executor", default="events", choices=("events", "single"))
    ap.add_argument("--domain", type=int, default=171)
    ap.add_argument("--profile", default=None, help="cProfile stats file of one 1 kHz graph run")
    ap.add_argument("--no-experiment", action="store_true",
                    help="skip timing the 10-stride fast_1khz experiment")
    args = ap.parse_args()
    bl.set_ros_env(args.domain, "OFF")
    from gpcleg_ros.core import jit
    print(f"# bench_lockstep  {time.strftime('%Y-%m-%d %H:%M')}  {bl.machine()}  "
          f"kernels: {jit.BACKEND}")
    print(f"# {args.sim_s:g} simulated s per run, median of {args.repeats}, executor "
          f"{args.executor}, domain {args.domain} (discovery OFF)")
    if args.profile:
        w, n = graph_run(1000.0, args.sim_s, args.executor, args.profile)
        print(f"profile written to {args.profile} ({n} steps in {w:.2f} s)")
        return 0
    print("| rate | graph sim s / wall s | core sim s / wall s | graph / core | graph us/step "
          "| core us/step |")
    print("|---:|---:|---:|---:|---:|---:|")
    for rate in (float(x) for x in args.rates.split(",")):
        g, c = [], []
        for _ in range(args.repeats):  # interleaved, so both see the same machine load
            w, n = graph_run(rate, args.sim_s, args.executor)
            g.append((n / rate) / w)
            w, n = core_run(rate, args.sim_s)
            c.append((n / rate) / w)
        gm, cm = statistics.median(g), statistics.median(c)
        print(f"| {rate:g} Hz | {gm:.2f} | {cm:.2f} | {100 * gm / cm:.1f} % | "
              f"{1e6 / (gm * rate):.0f} | {1e6 / (cm * rate):.0f} |", flush=True)
    if not args.no_experiment:
        print(f"experiment --config fast_1khz, 10 strides, identification included: "
              f"{experiment_wall_s():.1f} s wall (issue 13's target: < 20 s)", flush=True)
    print(f"(load average after: {os.getloadavg()[0]:.2f})")
    return 0


def experiment_wall_s() -> float:
    """Wall time of ``experiment --config fast_1khz`` (10 strides) in its own process, s."""
    import subprocess
    import tempfile

    exe = Path(sys.executable).with_name("experiment")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([str(exe), "--config", "fast_1khz", "--output", tmp, "--overwrite"],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=600)
        return time.perf_counter() - t0


if __name__ == "__main__":
    sys.exit(main())
