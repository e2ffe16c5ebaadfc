"""experiment: the whole study in one command, in lockstep.

1. the identification experiment on the emulated leg (leg_plant + identifier), both stages,
   written as the controllers' model file;
2. a GPC+I run and a PID run on the same gait (default 10 strides, default config), each
   node a real rclpy Node in this process (as ROS 2 composition), exchanging messages on the
   usual topics with use_sim_time and the plant's /clock;
3. one MCAP bag per run (bag_recorder);
4. the offline analysis of the bags (the same code as the ``analyze`` executable);
5. a Markdown report with PNG figures and ``summary.json``.

``ros2 run gpcleg_ros experiment [--output DIR] [--config tuned_100hz|paper_100hz|fast_1khz|FILE]
[--model FILE] [--scenario adaptation]``. The default config is ``tuned_100hz`` (this
project's 100 Hz design); ``paper_100hz`` is the paper's design, reproduced. ``--model``
skips step 1 and runs the controllers on a model file the identifier wrote (identification
is deterministic in lockstep: a model identified once for the same plant parameters gives
the same numbers, bit for bit, as identifying again; the population study,
:mod:`gpcleg_ros.study`, identifies once per patient and config this way).
:func:`run_case` is the steps as a function, the one code path of ``experiment`` and ``study``.
By default the run is invisible to other ROS processes (ROS_AUTOMATIC_DISCOVERY_RANGE=OFF):
lockstep must not take commands it did not make. ``--discoverable`` lifts that, e.g. to watch
with ``ros2 topic echo``. ``--scenario adaptation`` runs issue 11's adaptation scenario
instead (:mod:`gpcleg_ros.adaptation_scenario`).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

if TYPE_CHECKING:
    from gpcleg_ros.core.leg import LegParams

CONFIGS = ("paper_100hz", "tuned_100hz", "fast_1khz")
#: What ``experiment`` runs without ``--config``: this project's 100 Hz design (issue 11's
#: target for the default run: at most 0.5 deg on both joints with no more torque noise than
#: the paper's design); ``--config paper_100hz`` reproduces the paper.
DEFAULT_CONFIG = "tuned_100hz"
RUN_TOPICS = ["/joint_states", "/motor_states", "/gait_reference", "/hip/command", "/knee/command",
              "/diagnostics"]


def config_dir() -> Path:
    """Where the shipped config/*.yaml are: the ament share directory of an installed package,
    else the source tree (editable install)."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("gpcleg_ros")) / "config")
    except Exception:  # noqa: BLE001 - not an ament install (plain pip): try the others
        pass
    candidates += [Path(__file__).resolve().parents[1] / "config",
                   Path(sys.prefix) / "share" / "gpcleg_ros" / "config"]
    for c in candidates:
        if (c / "paper_100hz.yaml").is_file():
            return c
    raise FileNotFoundError(f"config/paper_100hz.yaml not found in {[str(c) for c in candidates]}")


def resolve_config(name: str) -> Path:
    """A shipped config name or a path to a parameters file."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p.resolve()
    if name in CONFIGS:
        return config_dir() / f"{name}.yaml"
    raise FileNotFoundError(f"--config {name!r}: neither one of {CONFIGS} nor a YAML file")


def node_parameters(config: Path, node: str) -> dict[str, Any]:
    """``node``'s ros__parameters in a parameters file ({} if absent)."""
    doc = yaml.safe_load(config.read_text()) or {}
    for key in (node, f"/{node}"):
        if isinstance(doc.get(key), dict):
            return dict(doc[key].get("ros__parameters") or {})
    return {}


@dataclass
class Phase:
    """One lockstep phase: its own rclpy context, nodes and executor."""

    name: str
    ros_args: list[str]

    def __post_init__(self) -> None:
        import rclpy
        from rclpy.context import Context

        self.context = Context()
        rclpy.init(args=["experiment", "--ros-args", *self.ros_args], context=self.context)
        self.nodes: list[Any] = []

    def add(self, make: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        node = make(*args, context=self.context, **kwargs)
        self.nodes.append(node)
        return node

    def spin(self, future: Any, progress: Callable[[], str], timeout_s: float) -> None:
        """Spin every node until ``future`` completes, printing progress once a second.
        KeyboardInterrupt, between two callbacks, once SIGINT/SIGTERM asked to stop (the
        process's common.ShutdownSignals, installed by main).

        The executor's event loop runs in slices of up to a second
        (``spin_until_future_complete`` on a future that ``future`` or the stop completes),
        not one ``spin_once`` per callback: measured at 1 kHz, the per-callback return to
        Python cost 20-30 us of a lockstep step's ~100 (bench/RESULTS.md, session 7)."""
        from rclpy.experimental import EventsExecutor

        from gpcleg_ros.nodes.common import ShutdownSignals, Stopper

        signals = ShutdownSignals.current()
        self.executor = EventsExecutor(context=self.context)
        for n in self.nodes:
            self.executor.add_node(n)
        stopper = Stopper()
        wake, finish = stopper.future, stopper.finish
        sources = [f for f in (future, signals.stop if signals is not None else None)
                   if f is not None]
        for f in sources:
            f.add_done_callback(finish)
        t0 = time.monotonic()
        try:
            while not future.done():
                if signals is not None and signals.stop.done():
                    raise KeyboardInterrupt
                print(f"  [{self.name}] {progress()}", flush=True)
                self.executor.spin_until_future_complete(wake, timeout_sec=1.0)
                if time.monotonic() - t0 > timeout_s:
                    raise TimeoutError(f"phase {self.name!r} did not finish within "
                                       f"{timeout_s:g} s (last: {progress()})")
        finally:
            for f in sources:
                f.remove_done_callback(finish)

    def close(self) -> None:
        import rclpy

        for n in self.nodes:
            n.destroy_node()
        if hasattr(self, "executor"):
            self.executor.shutdown()
        rclpy.try_shutdown(context=self.context)


def _lockstep(extra: dict[str, Any] | None = None) -> list[Any]:
    from rclpy.parameter import Parameter

    params = {"use_sim_time": True, **(extra or {})}
    return [Parameter(k, value=v) for k, v in params.items()]


def identify_phase(config: Path, out: Path, rate_hz: float) -> tuple[Any, np.ndarray]:
    """Run the identification experiment; returns the finished IdentifierNode and the nine
    parameters of Eq. (7) of the leg the plant ran (its ``leg.*``: what the identification
    is measured against), shape (9,)."""
    from gpcleg_ros.nodes.identifier import IdentifierNode
    from gpcleg_ros.nodes.leg_plant import LegPlantNode

    phase = Phase("identification", ["--params-file", str(config)])
    try:
        plant = phase.add(LegPlantNode, parameter_overrides=_lockstep(
            {"timing_mode": "lockstep", "use_sim_time": False}))
        ident = phase.add(IdentifierNode, parameter_overrides=_lockstep(
            {"output": str(out / "identified_model.yaml"), "rate_hz": rate_hz,
             "shutdown_when_done": False}))
        dur = ident.config.duration_s
        phase.spin(ident.done, lambda: f"t = {plant.stamp_ns * 1e-9:5.1f} / {dur:g} s", 600.0)
        return ident, plant.plant.leg.phi()
    finally:
        phase.close()


def gait_start(config: Path) -> list[float]:
    """The reference posture at t = 0 for the gait_reference parameters in ``config``, rad."""
    from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S, GaitReference

    p = node_parameters(config, "gait_reference")
    gait = GaitReference(stride_time_s=float(p.get("stride_time_s", DEFAULT_STRIDE_TIME_S)),
                         subject=p.get("subject") or None, side=p.get("side", "R"))
    return [float(x) for x in gait.sample(np.array([0.0]))[0][0]]


def rescaled_lambda(config: Path, model_file: Path, joint: str) -> dict[str, float]:
    """Keep the configured design's closed-loop speed when the identified model replaces the
    configured one: ``lambda' = lambda (a_config / a_identified)^2``.

    Why: the GPC cost weighs squared angle errors (rad^2) against squared torque increments
    (N m^2); for the same motion a joint with k times the inertia needs k times the torque, so
    the same design intent needs lambda / k^2. The paper's lambda2 = 1.41e-3 belongs to its
    knee inertia 0.0613 kg m^2; with the identified 0.12 kg m^2 it would slow the knee loop
    fourfold (2.8 deg instead of 0.9 deg RMSE at 10 ms on the default experiment).
    """
    from gpcleg_ros.core.model_io import read_model_file

    cfg = node_parameters(config, f"gpc_{joint}")
    if "lambda" not in cfg or "model_inertia_kgm2" not in cfg:
        return {}
    from gpcleg_ros.core.adaptation import rescale_lambda

    models, _ = read_model_file(model_file)
    return {"lambda": rescale_lambda(float(cfg["lambda"]), float(cfg["model_inertia_kgm2"]),
                                     models[joint].inertia_kgm2)}


def control_phase(kind: str, config: Path, model_file: Path, out: Path, duration_s: float) -> Path:
    """One closed-loop run recorded to ``out/<kind>``; returns the bag path."""
    from gpcleg_ros.nodes.bag_recorder import BagRecorderNode
    from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
    from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
    from gpcleg_ros.nodes.leg_plant import LegPlantNode
    from gpcleg_ros.nodes.pid_controller import PidControllerNode

    bag = out / f"{kind}_bag"
    args = ["--params-file", str(config)]
    if kind == "gpc":
        args += ["--params-file", str(model_file)]
    phase = Phase(kind, args)
    try:
        recorder = phase.add(BagRecorderNode, parameter_overrides=_lockstep(
            {"output": str(bag), "topics": RUN_TOPICS}))
        # The plant is the clock: it does not listen to its own /clock. It starts at rest at
        # the gait's first posture, so the run measures tracking, not a 30 deg start-up step.
        plant = phase.add(LegPlantNode, parameter_overrides=_lockstep(
            {"timing_mode": "lockstep", "use_sim_time": False, "max_duration_s": duration_s,
             "initial_position_rad": gait_start(config)}))
        phase.add(GaitReferenceNode, parameter_overrides=_lockstep())
        make = GpcControllerNode if kind == "gpc" else PidControllerNode
        for joint in ("hip", "knee"):
            extra = rescaled_lambda(config, model_file, joint) if kind == "gpc" else {}
            phase.add(make, f"{kind}_{joint}", joint=joint, parameter_overrides=_lockstep(extra))
        phase.spin(plant.done, lambda: f"t = {plant.stamp_ns * 1e-9:5.2f} / {duration_s:g} s", 900.0)
        recorder.drain(phase.executor)
        counts = recorder.close()
        print(f"  [{kind}] bag {bag}: {sum(counts.values())} messages "
              + ", ".join(f"{t} {n}" for t, n in counts.items()), flush=True)
    finally:
        phase.close()
    return bag


def identification_figures(ident: Any, out: Path) -> dict[str, Path]:
    """Stage-1 and stage-2 fits (paper Figs. 3-4) from the identifier's own record."""
    from gpcleg_ros.core import identification as idf
    from gpcleg_ros.core.excitation import DEFAULT_PLAN
    from gpcleg_ros.core.leg import regressor
    from gpcleg_ros.report import plot_identification_fit

    t_ns, q, eff, u = ident.record
    t = (t_ns - t_ns[0]) * 1e-9
    # The same filtering and sample alignment as the identification itself.
    f = idf.estimate_derivatives(t, q, eff, u, input_shifts_samples=(
        idf.ZOH_EFFORT_SHIFT_SAMPLES, idf.ZOH_COMMAND_SHIFT_SAMPLES))
    s1_t, s1_meas, s2_meas = f.t_s, f.inputs[0], f.inputs[1]
    s1_pred = regressor(f.q_rad, f.dq_rad_s, f.ddq_rad_s2) @ ident.stage1.phi
    s2_pred = np.column_stack([m.inertia_kgm2 * f.ddq_rad_s2[:, j] + m.damping_Nms * f.dq_rad_s[:, j]
                               + m.stiffness_Nm * np.sin(f.q_rad[:, j]) for j, m in enumerate(ident.models)])
    # Each SISO model was fitted on its joint's single-joint segment only: show it there.
    for j, m in enumerate(ident.models):
        w = DEFAULT_PLAN.window(m.joint, skip_blend=True)
        if w is not None:
            s2_meas[(f.t_s < w[0]) | (f.t_s >= w[1]), j] = np.nan
    return {
        "Identification stage 1: measured vs identified 2-DOF model (paper Fig. 3)":
            plot_identification_fit(s1_t, s1_meas, s1_pred, out / "identification_stage1.png",
                                    title="Stage 1: joint torque, measured vs Y(q, q', q'') phi"),
        "Identification stage 2: commanded vs SISO models (paper Fig. 4)":
            plot_identification_fit(s1_t, s2_meas, s2_pred, out / "identification_stage2.png",
                                    title="Stage 2: commanded torque vs a q'' + b q' + c sin q "
                                          "(each joint's single-joint segment)",
                                    labels=("commanded", "SISO model")),
    }


class IdentificationRefused(RuntimeError):
    """The identification experiment refused its data (experiment exit code 4); the message
    is the identifier's reason."""


@dataclass
class CaseRun:
    """What :func:`run_case` made: the runs' analyses and where everything is.

    ``runs`` and ``bags`` have one entry per controller run, in the order asked (``gpc``,
    ``pid``); ``phi`` / ``phi_true`` (shape (9,), Eq. 7) are the stage-1 parameters and those
    of the leg the plant ran, None when the model file has no ``feedforward_phi``."""

    config: Path
    out: Path
    rate_hz: float
    stride_time_s: float
    strides: float
    duration_s: float
    model_file: Path | None
    identified: bool
    runs: dict[str, Any]
    bags: dict[str, Path]
    phi: np.ndarray | None = None
    phi_true: np.ndarray | None = None
    report: Path | None = None
    summary: dict[str, Any] | None = None


def config_leg(config: Path) -> LegParams:
    """The LegParams a plant started with ``config`` runs: the defaults with the ``leg.*``
    keys of its ``/**`` and ``leg_plant`` sections (in that order, as rcl applies them), and
    its ``payload_kg`` / ``payload_distance_m``."""
    from gpcleg_ros.core.leg import LegParams

    doc = yaml.safe_load(config.read_text()) or {}
    given: dict[str, float] = {}
    payload = {"payload_kg": 0.0, "payload_distance_m": 0.4}  # leg_plant's defaults
    for section in ("/**", "leg_plant", "/leg_plant"):
        body = doc.get(section)
        params = body.get("ros__parameters") if isinstance(body, dict) else None
        if isinstance(params, dict):
            given.update({k[4:]: float(v) for k, v in params.items() if k.startswith("leg.")})
            payload.update({k: float(v) for k, v in params.items() if k in payload})
    return LegParams(**given).with_payload(payload["payload_kg"], payload["payload_distance_m"])


def run_case(config: Path, out: Path, strides: float, model_file: Path | None = None,
             controllers: Sequence[str] = ("gpc", "pid"), report: bool = True, *,
             command: str | None = None, signals: Any = None,
             where: dict[str, Any] | None = None) -> CaseRun:
    """One case, the experiment's five steps: identification (skipped when ``model_file`` is
    given, or when no GPC+I runs), one lockstep run per controller (``gpc``, ``pid``) of
    ``strides`` strides recorded to ``out/<kind>_bag``, the offline analysis of the bags and,
    when ``report``, the Markdown report, figures and ``summary.json`` in ``out``.

    ``config`` is a parameters file (every node's section); ``out`` must exist. ``signals``
    (a common.ShutdownSignals, main thread only) defers SIGINT/SIGTERM to between two
    callbacks and turns it into KeyboardInterrupt once the phase is closed; ``where`` gets
    the current step (main's interrupt message). The caller sets up DDS isolation.

    Raises IdentificationRefused (the identifier's reason), model_io.ModelFileError (bad
    ``model_file``), ValueError for unknown controllers; anything a node raises at start-up
    (a refused parameter: parameters.ParameterError) passes through.
    """
    from gpcleg_ros import analysis
    from gpcleg_ros import report as rpt_mod
    from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S
    from gpcleg_ros.core.model_io import read_model_file

    bad = [c for c in controllers if c not in ("gpc", "pid")]
    if bad or not controllers:
        raise ValueError(f"controllers {list(controllers)!r}: must be a non-empty subset of "
                         "('gpc', 'pid')")

    def phase(step: str, run: Callable[..., Any], *run_args: Any) -> Any:
        # A lockstep phase: executor callbacks run, so a signal only asks to stop (Phase.spin
        # then stops between two callbacks); checked again once the phase is closed.
        if where is not None:
            where["step"] = step
        if signals is None:
            return run(*run_args)
        with signals.deferred():
            result = run(*run_args)
        if signals.stop.done():
            raise KeyboardInterrupt
        return result

    t_start = time.monotonic()
    rate_hz = float(node_parameters(config, "leg_plant").get("rate_hz", 100.0))
    stride = float(node_parameters(config, "gait_reference").get("stride_time_s", DEFAULT_STRIDE_TIME_S))
    duration = strides * stride
    print(f"gpcleg_ros experiment: config {config} ({rate_hz:g} Hz), output {out}", flush=True)

    ident = None
    phi = phi_true = None
    if model_file is None and "gpc" in controllers:
        print("1/5 identification experiment (lockstep)", flush=True)
        ident, phi_true = phase("1/5 identification", identify_phase, config, out, rate_hz)
        if not ident.done.result():
            raise IdentificationRefused(str(ident.error))
        model_file = ident.output_path
        phi = ident.stage1.phi
        print(f"  model: {model_file}", flush=True)
    elif model_file is not None:
        # The identifier's stage-1 phi, when the file has it, against the leg this config
        # runs: the same Table 2 as after an identification.
        _, phi = read_model_file(model_file)
        phi_true = config_leg(config).phi() if phi is not None else None
        print(f"1/5 identification skipped: model {model_file}", flush=True)
    else:
        print("1/5 identification skipped: no GPC+I run", flush=True)

    bags = {}
    for i, kind in enumerate(controllers):
        print(f"{2 + i}/5 {'GPC+I' if kind == 'gpc' else 'PID'} run, {strides:g} strides "
              f"({duration:.2f} s simulated)", flush=True)
        bags[kind] = phase(f"{2 + i}/5 {kind} run", control_phase, kind, config, model_file,
                           out, duration)

    if where is not None:
        where["step"] = "4/5 analysis"
    print("4/5 offline analysis of the bags", flush=True)
    runs = {kind: analysis.analyze_bag(bag, rmse_from_s=stride, stride_time_s=stride)
            for kind, bag in bags.items()}
    print(analysis.format_table(runs), flush=True)
    case = CaseRun(config=config, out=out, rate_hz=rate_hz, stride_time_s=stride,
                   strides=strides, duration_s=duration, model_file=model_file,
                   identified=ident is not None, runs=runs, bags=bags, phi=phi,
                   phi_true=phi_true)
    if not report:
        return case

    if where is not None:
        where["step"] = "5/5 report"
    print("5/5 report", flush=True)
    figs = rpt_mod.run_figures(runs, out)
    if ident is not None:
        figs.update(identification_figures(ident, out))
        s1 = ident.stage1
        notes = [
            f"Config {config.name}: {rate_hz:g} Hz; identified model in {model_file.name}.",
            f"Stage 1: cond(Y^T Y) = {s1.condition_number:.3g}, residual RMS "
            f"{np.round(s1.residual_rms_Nm, 3).tolist()} N m, {s1.n_samples} samples.",
            "Stage 2 (a q'' + b q' + c sin q = u): " + "; ".join(
                f"{m.joint}: a = {m.inertia_kgm2:.4g} kg m^2, b = {m.damping_Nms:.4g} N m s, "
                f"c = {m.stiffness_Nm:.4g} N m" for m in ident.models),
            "Paper's identified values are its Table 2; its stage-2 models Phi1 = [1.103, 1.79, 20.89], "
            "Phi2 = [0.0613, 0.3980, 1.6677].",
        ]
        ident_extra: dict[str, Any] | None = {
            "phi_std": s1.phi_std, "condition_number": s1.condition_number,
            "stage2": {m.joint: {"inertia_kgm2": m.inertia_kgm2, "damping_Nms": m.damping_Nms,
                                 "stiffness_Nm": m.stiffness_Nm} for m in ident.models},
            "model_file": str(model_file)}
    else:
        given = f"model file {model_file} (given with --model, not identified in this run)" \
            if model_file is not None else "no model (no GPC+I run)"
        notes = [f"Config {config.name}: {rate_hz:g} Hz; {given}."]
        if phi is not None:
            notes.append("Table 2: the model file's stage-1 parameters (feedforward_phi) "
                         "against the leg of this config.")
        ident_extra = {"model_file": str(model_file)} if phi is not None else None
    case.report = rpt_mod.write_report(out / "report.md", runs=runs, phi=phi, phi_true=phi_true,
                                       figures=figs, command=command, notes=notes)
    case.summary = rpt_mod.write_summary(
        out / "summary.json", runs=runs, phi=phi, phi_true=phi_true,
        identification_extra=ident_extra,
        extra={"config": str(config), "rate_hz": rate_hz, "strides": strides,
               **({} if ident is not None or model_file is None
                  else {"model_file": str(model_file)}),
               "wall_time_s": round(time.monotonic() - t_start, 2)})
    return case


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (see the module docstring).

    Exit codes: 0 done; 2 a bad argument or config (or ``--model`` file), or an earlier run
    in the way; 4 the identification refused its data; 128 + the signal number (130 SIGINT,
    143 SIGTERM) when SIGINT/SIGTERM interrupted the run: it stops between two callbacks,
    closes the phase's nodes and prints one line naming the signal and what is left in the
    output directory (the bag of an interrupted run is not closed:
    gpcleg_ros.bagio.recover_bag reads it). A repeated signal, from 0.5 s after the first,
    ends the process at once."""
    parser = argparse.ArgumentParser(prog="experiment", description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=None,
                        help="output directory (default: bags/experiment_<config> in the current directory)")
    parser.add_argument("--config", default=None,
                        help=f"one of {CONFIGS} or a parameters YAML (default {DEFAULT_CONFIG}; "
                             "fast_1khz with --scenario adaptation)")
    parser.add_argument("--strides", type=float, default=None,
                        help="strides per run, > 1: the metrics start after the first (default "
                             "10; 12 with --scenario adaptation, the load change halfway)")
    parser.add_argument("--scenario", choices=("adaptation",), default=None,
                        help="adaptation: issue 11's adaptation scenario instead of the paper's "
                             "comparison (gpcleg_ros.adaptation_scenario)")
    parser.add_argument("--model", type=Path, default=None, metavar="FILE",
                        help="skip the identification and run the controllers on this model "
                             "file (the identifier's output, identified_model.yaml)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the bags and report of an earlier run in the output directory")
    parser.add_argument("--discoverable", action="store_true",
                        help="let other ROS processes see this run's traffic")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    signals = None
    where: dict[str, Any] = {"step": "start-up", "out": None}
    try:
        from gpcleg_ros.nodes.common import ShutdownSignals

        signals = ShutdownSignals().install()
        return _study(args, argv, signals, where)
    except KeyboardInterrupt:
        from gpcleg_ros.nodes.common import report_interrupt
        left = f"; partial output in {where['out']}" if where["out"] is not None else ""
        return report_interrupt("experiment", signals, f" during {where['step']}{left}")
    finally:
        if signals is not None:
            signals.uninstall()


def _study(args: argparse.Namespace, argv: Sequence[str] | None, signals: Any,
           where: dict[str, Any]) -> int:
    """main's body: checks the arguments, then :func:`run_case`. ``where`` tells main the
    step and output directory."""
    if not args.discoverable:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
    if args.scenario == "adaptation":
        return _adaptation(args, argv, signals, where)
    args.config = args.config or DEFAULT_CONFIG
    args.strides = 10.0 if args.strides is None else args.strides

    from gpcleg_ros.core.model_io import ModelFileError, read_model_file

    try:
        config = resolve_config(args.config)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not (args.strides > 1.0 and np.isfinite(args.strides)):
        print(f"error: --strides {args.strides:g}: must be > 1 (the metrics start after the "
              "first stride)", file=sys.stderr)
        return 2
    model_file = None
    if args.model is not None:
        model_file = args.model.resolve()
        try:
            read_model_file(model_file)
        except ModelFileError as exc:
            print(f"error: --model: {exc}", file=sys.stderr)
            return 2
    out = (args.output or Path("bags") / f"experiment_{config.stem}").resolve()
    if not _prepare_output(out, ("gpc_bag", "pid_bag", "summary.json"), args.overwrite, where):
        return 2
    command = _command_line(argv)
    try:
        case = run_case(config, out, args.strides, model_file, report=True, command=command,
                        signals=signals, where=where)
    except IdentificationRefused as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 4
    print(f"report: {case.report}\nsummary: {out / 'summary.json'}", flush=True)
    print(json.dumps({k: v["rmse_deg"] for k, v in case.summary["runs"].items()}), flush=True)
    return 0


def _prepare_output(out: Path, names: Sequence[str], overwrite: bool,
                    where: dict[str, Any]) -> bool:
    """``out`` made and cleared of an earlier run's ``names`` (only with ``overwrite``; else
    False after saying so on stderr)."""
    earlier = [out / n for n in names if (out / n).exists()]
    if earlier and not overwrite:
        print(f"error: {out} holds an earlier run ({', '.join(p.name for p in earlier)}): "
              "pass --overwrite to replace it, or choose another --output", file=sys.stderr)
        return False
    for p in earlier:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    where["out"] = out
    return True


def _command_line(argv: Sequence[str] | None) -> str:
    """The command as typed, for the report."""
    return "experiment " + " ".join(shlex.quote(a) for a in (argv if argv is not None
                                                                else sys.argv[1:]))


def _adaptation(args: argparse.Namespace, argv: Sequence[str] | None, signals: Any,
                where: dict[str, Any]) -> int:
    """``--scenario adaptation``: gpcleg_ros.adaptation_scenario into ``--output`` (default
    bags/adaptation_<config>)."""
    from dataclasses import replace

    from gpcleg_ros.adaptation_scenario import KINDS, Scenario, run_scenario

    if args.model is not None:
        print("error: --model does not apply to --scenario adaptation (it identifies its three "
              "legs itself)", file=sys.stderr)
        return 2
    s = Scenario()
    if args.config is not None:
        s = replace(s, config=args.config)
    if args.strides is not None:
        n = int(args.strides)
        if n != args.strides:
            print(f"error: --strides {args.strides:g}: whole strides with --scenario adaptation",
                  file=sys.stderr)
            return 2
        s = replace(s, strides=n, change_stride=n // 2 + 1)
    try:
        s.check()
        resolve_config(s.config)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = (args.output or Path("bags") / f"adaptation_{Path(s.config).stem}").resolve()
    if not _prepare_output(out, [f"{k}_bag" for k in KINDS] + ["adaptation_summary.json"],
                           args.overwrite, where):
        return 2
    command = _command_line(argv)
    try:
        if signals is not None:
            with signals.deferred():
                summary = run_scenario(out, s, command)
            if signals.stop.done():
                raise KeyboardInterrupt
        else:
            summary = run_scenario(out, s, command)
    except IdentificationRefused as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 4
    t = summary["targets"]
    print(f"report: {out / 'adaptation_report.md'}\nsummary: {out / 'adaptation_summary.json'}")
    print(json.dumps({"strides_to_target_from_start": t["strides_to_target_from_start"],
                      "strides_to_target_after_change": t["strides_to_target_after_change"],
                      "max_swap_step_Nm": t["max_swap_step_Nm"],
                      "command_step_p99_Nm": t["command_step_p99_Nm"]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
