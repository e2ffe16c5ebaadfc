"""The adaptation scenario (issue 11): ``experiment --scenario adaptation``.

A patient whose segment masses and inertias are ``scale`` x the default leg (default 1.3, the
study's ``heavy`` preset) walks ``strides`` strides at the config's rate (default
``fast_1khz``), and at the start of stride ``change_stride`` the shank's load grows by
``load_fraction`` (default 0.3): its mass and its inertia x 1.3, the centre of mass where it
was (a heavier socket and shoe; leg_plant's ``leg.m2_kg`` and ``leg.I2_kgm2`` set at run
time). Four lockstep runs, each recorded to a bag:

* ``adaptive``: GPC+I starting from the model identified on the *default* leg (the wrong
  model), with ``model_adapter`` and ``adaptation.enabled`` (nodes/adaptation_input.py);
* ``fixed``: the same GPC+I on that model, no adaptation;
* ``pid``: the paper's PID;
* ``reidentified``: GPC+I on the model identified on the patient's own leg, switched at the
  load change to the one identified on the loaded leg (what re-identifying gives: the target).

Three identification experiments come first (default leg, patient, patient with the load).
The report (``adaptation_report.md``, figures, ``adaptation_summary.json``) gives the RMSE of
every stride for the four runs, the models the adapter estimated and those in force over time,
and the targets of issue 11: strides until the adaptive RMSE stays within ``TARGET_RATIO`` x
the re-identified one, from the start and from the load change, and the largest command step
a swap added against the run's p99 sample-to-sample command change.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gpcleg_ros.experiment import (RUN_TOPICS, IdentificationRefused, Phase, _lockstep,
                                   gait_start, identify_phase, node_parameters,
                                   rescaled_lambda, resolve_config)

#: Issue 11's target: the adaptive RMSE within this factor of the re-identified one.
TARGET_RATIO = 1.2
#: ... in at most this many strides (from the start, and from the load change).
TARGET_STRIDES = 5
ADAPT_TOPICS = RUN_TOPICS + ["/hip/model_update", "/knee/model_update"]
KINDS = ("adaptive", "fixed", "pid", "reidentified")


@dataclass(frozen=True)
class Scenario:
    """What the scenario runs (see the module docstring)."""

    config: str = "fast_1khz"
    strides: int = 12
    change_stride: int = 7
    scale: float = 1.3
    load_fraction: float = 0.3
    window_s: float = 3.3       # model_adapter's window_s and interval_s
    interval_s: float = 1.0

    def check(self) -> None:
        if not (self.strides >= 4 and 2 <= self.change_stride <= self.strides - 1):
            raise ValueError(f"strides {self.strides}, change_stride {self.change_stride}: need "
                             "strides >= 4 and 2 <= change_stride < strides")
        if not (0.2 <= self.scale <= 5.0 and 0.0 <= self.load_fraction <= 2.0):
            raise ValueError(f"scale {self.scale:g} must be in [0.2, 5], load_fraction "
                             f"{self.load_fraction:g} in [0, 2]")


def _legs(s: Scenario) -> dict[str, dict[str, float]]:
    """leg_plant parameters of the three legs: default, patient, patient with the load."""
    from gpcleg_ros.core.leg import LegParams

    base = LegParams()
    patient = {f"leg.{k}": getattr(base, k) * s.scale for k in ("m1_kg", "m2_kg", "I1_kgm2",
                                                               "I2_kgm2")}
    load = {k: patient[k] * (1.0 + s.load_fraction) for k in ("leg.m2_kg", "leg.I2_kgm2")}
    return {"default": {}, "patient": patient, "loaded": {**patient, **load}}


def _config_with(config: Path, leg: dict[str, float], path: Path) -> Path:
    """``config`` with ``leg`` in its leg_plant section, written to ``path``."""
    doc = yaml.safe_load(config.read_text()) or {}
    sec = doc.setdefault("leg_plant", {}).setdefault("ros__parameters", {})
    sec.update({k: float(v) for k, v in leg.items()})
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _model_params(model_file: Path, joint: str, config: Path) -> dict[str, Any]:
    """A controller's model parameters from a model file, lambda rescaled (experiment)."""
    from gpcleg_ros.core.model_io import model_parameters, read_model_file

    models, phi = read_model_file(model_file)
    p = model_parameters(models[joint], joint, phi)
    p.pop("joint")
    return {**p, **rescaled_lambda(config, model_file, joint)}


class _LoadChange:
    """At the first state stamped at or after ``t_s``: the plant's new leg parameters, and
    optionally new controller models (set in the executor's thread, between two callbacks:
    deterministic)."""

    def __init__(self, node: Any, plant: Any, t_s: float, leg: dict[str, float],
                 controllers: dict[Any, dict[str, Any]]) -> None:
        from rclpy.parameter import Parameter
        from sensor_msgs.msg import JointState

        from gpcleg_ros.nodes import common

        self._plant, self._t_ns = plant, int(round(t_s * 1e9))
        self._leg = [Parameter(k, value=v) for k, v in leg.items()]
        self._ctl = {c: [Parameter(k, value=v) for k, v in p.items()]
                     for c, p in controllers.items()}
        self.done_at_ns: int | None = None
        self._sub = node.create_subscription(JointState, common.JOINT_STATES_TOPIC, self._on,
                                             common.STATE_SUB_QOS)

    def _on(self, msg: Any) -> None:
        t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if self.done_at_ns is not None or t < self._t_ns:
            return
        self.done_at_ns = t
        r = self._plant.set_parameters_atomically(self._leg)
        if not r.successful:
            raise RuntimeError(f"load change refused by the plant: {r.reason}")
        for c, params in self._ctl.items():
            r = c.set_parameters_atomically(params)
            if not r.successful:
                raise RuntimeError(f"model change refused by {c.get_name()}: {r.reason}")


def _run(kind: str, config: Path, start_model: Path, switch_model: Path | None,
         leg: dict[str, dict[str, float]], out: Path, duration_s: float, change_s: float,
         adapter: dict[str, float]) -> dict[str, Any]:
    """One recorded lockstep run: the GPC+I runs start on ``start_model`` and, given
    ``switch_model``, change to it at the load change; returns its bag and what the
    controllers report."""
    import rclpy

    from gpcleg_ros.nodes.bag_recorder import BagRecorderNode
    from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
    from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
    from gpcleg_ros.nodes.leg_plant import LegPlantNode
    from gpcleg_ros.nodes.model_adapter import ModelAdapterNode
    from gpcleg_ros.nodes.pid_controller import PidControllerNode

    bag = out / f"{kind}_bag"
    rate = float(node_parameters(config, "leg_plant").get("rate_hz", 100.0))
    phase = Phase(kind, ["--params-file", str(config)])
    try:
        recorder = phase.add(BagRecorderNode, parameter_overrides=_lockstep(
            {"output": str(bag), "topics": ADAPT_TOPICS}))
        plant = phase.add(LegPlantNode, parameter_overrides=_lockstep(
            {"timing_mode": "lockstep", "use_sim_time": False, "max_duration_s": duration_s,
             "initial_position_rad": gait_start(config), **leg["patient"]}))
        phase.add(GaitReferenceNode, parameter_overrides=_lockstep())
        ctls = {}
        for joint in ("hip", "knee"):
            if kind == "pid":
                ctls[joint] = phase.add(PidControllerNode, f"pid_{joint}", joint=joint,
                                        parameter_overrides=_lockstep())
                continue
            extra = _model_params(start_model, joint, config)
            if kind == "adaptive":
                extra["adaptation.enabled"] = True
            ctls[joint] = phase.add(GpcControllerNode, f"gpc_{joint}", joint=joint,
                                    parameter_overrides=_lockstep(extra))
        if kind == "adaptive":
            phase.add(ModelAdapterNode, parameter_overrides=_lockstep({"rate_hz": rate,
                                                                        **adapter}))
        helper = rclpy.create_node("load_change", context=phase.context)
        phase.nodes.append(helper)
        changed = {k: v for k, v in leg["loaded"].items() if leg["patient"].get(k) != v}
        new_models = {} if switch_model is None else {
            c: _model_params(switch_model, j, config) for j, c in ctls.items()}
        change = _LoadChange(helper, plant, change_s, changed, new_models)
        phase.spin(plant.done, lambda: f"t = {plant.stamp_ns * 1e-9:5.2f} / {duration_s:g} s",
                   900.0)
        recorder.drain(phase.executor)
        recorder.close()
        info: dict[str, Any] = {"bag": bag, "change_ns": change.done_at_ns}
        if kind == "adaptive":
            info["swaps"] = {j: list(c.adaptation.history) for j, c in ctls.items()}
            info["max_swap_step_Nm"] = {j: c.max_swap_step_Nm for j, c in ctls.items()}
            info["adaptation"] = {j: c.adaptation.values() for j, c in ctls.items()}
        return info
    finally:
        phase.close()


def run_scenario(out: Path, s: Scenario = Scenario(), command: str = "") -> dict[str, Any]:
    """The scenario (module docstring) into ``out`` (must exist); returns the summary."""
    from gpcleg_ros import analysis
    from gpcleg_ros import report as rpt
    from gpcleg_ros.bagio import read_command, read_model_updates
    from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S
    from gpcleg_ros.core.metrics import rmse_per_stride, strides_to_reach
    from gpcleg_ros.core.model_io import read_model_file

    s.check()
    t_start = time.monotonic()
    config = resolve_config(s.config)
    stride = float(node_parameters(config, "gait_reference").get("stride_time_s",
                                                                 DEFAULT_STRIDE_TIME_S))
    rate = float(node_parameters(config, "leg_plant").get("rate_hz", 100.0))
    duration = s.strides * stride
    change_s = (s.change_stride - 1) * stride
    legs = _legs(s)
    print(f"gpcleg_ros adaptation scenario: {config.name} ({rate:g} Hz), patient x{s.scale:g}, "
          f"+{100 * s.load_fraction:g} % shank load at {change_s:g} s, {s.strides} strides; "
          f"output {out}", flush=True)
    models: dict[str, Path] = {}
    for i, name in enumerate(("default", "patient", "loaded")):
        d = out / f"identified_{name}"
        d.mkdir(exist_ok=True)
        cfg = _config_with(config, legs[name], d / "config.yaml")
        print(f"{i + 1}/8 identification on the {name} leg", flush=True)
        ident, _ = identify_phase(cfg, d, rate)
        if not ident.done.result():
            raise IdentificationRefused(f"identification on the {name} leg: {ident.error}")
        models[name] = ident.output_path
    runs: dict[str, dict[str, Any]] = {}
    for i, kind in enumerate(KINDS):
        print(f"{4 + i}/8 {kind} run", flush=True)
        start, switch = ((models["patient"], models["loaded"]) if kind == "reidentified"
                         else (models["default"], None))
        runs[kind] = _run(kind, config, start, switch, legs, out, duration, change_s,
                          {"window_s": s.window_s, "interval_s": s.interval_s})
    print("8/8 analysis and report", flush=True)
    per: dict[str, np.ndarray] = {}
    p99: dict[str, dict[str, float]] = {}
    for kind, info in runs.items():
        a = analysis.analyze_bag(info["bag"], rmse_from_s=0.0, stride_time_s=stride)
        per[kind] = rmse_per_stride(a.t_s, a.q_rad, a.q_ref_rad, stride)
        p99[kind] = {}
        for j in ("hip", "knee"):
            c = read_command(info["bag"], j)
            p99[kind][j] = float(np.percentile(np.abs(np.diff(c.value)), 99))
    k0 = s.change_stride - 1   # index of the first stride after the change
    ref = per["reidentified"]
    # The target per half: the re-identified run's median stride (its first stride, the
    # start from rest, and the stride of the change left out).
    tgt_before = TARGET_RATIO * np.median(ref[1:k0], axis=0)
    tgt_after = TARGET_RATIO * np.median(ref[k0 + 1:], axis=0)
    target = np.vstack([np.tile(tgt_before, (k0, 1)), np.tile(tgt_after, (len(ref) - k0, 1))])
    reach_start = strides_to_reach(per["adaptive"][:k0], tgt_before)
    reach_change = strides_to_reach(per["adaptive"][k0:], tgt_after)
    ad = runs["adaptive"]
    swap_step = ad["max_swap_step_Nm"]
    swaps_ok = all(swap_step[j] <= p99["adaptive"][j] for j in ("hip", "knee"))
    met = {
        f"from the start: within {TARGET_RATIO:g}x in <= {TARGET_STRIDES} strides":
            reach_start is not None and reach_start <= TARGET_STRIDES,
        f"after the load change: within {TARGET_RATIO:g}x in <= {TARGET_STRIDES} strides":
            reach_change is not None and reach_change <= TARGET_STRIDES,
        "no swap adds a command step above the run's p99": swaps_ok}
    # Figures.
    figs = {"RMSE per stride": rpt.plot_rmse_per_stride(
        per, out / "adaptation_rmse_per_stride.png", change_stride=s.change_stride,
        targets={f"{TARGET_RATIO:g} x re-identified": target},
        title=f"RMSE per stride: patient x{s.scale:g}, +{100 * s.load_fraction:g} % shank "
              f"load from stride {s.change_stride}")}
    # What the walking fit estimates, from the legs themselves: the closed form of
    # identification.siso_from_physics with the leg's phi and the motors' reflected rotors.
    from gpcleg_ros.core.actuator import DEFAULT_MOTORS
    from gpcleg_ros.core.identification import physical_siso
    from gpcleg_ros.experiment import config_leg

    rotors = tuple((m.reflected_inertia_kgm2, m.reflected_damping_Nms) for m in DEFAULT_MOTORS)
    physical = {}
    for name in ("patient", "loaded"):
        leg_phi = config_leg(out / f"identified_{name}" / "config.yaml").phi()
        for j, abc in zip(("hip", "knee"), physical_siso(leg_phi, rotors)):  # type: ignore[arg-type]
            physical[(name, j)] = abc
    updates, swaps, truth = {}, {}, {}
    start_models, _ = read_model_file(models["default"])
    for j in ("hip", "knee"):
        u = read_model_updates(ad["bag"], j)
        t_u = u.t_ns * 1e-9
        updates[j] = (t_u, np.column_stack([u.column(n) for n in ("a_kgm2", "b_Nms", "c_Nm")]))
        rows = [[0.0, *start_models[j].as_array()]] + [
            [t * 1e-9, a, b, c] for t, a, b, c, _ in ad["swaps"][j]]
        swaps[j] = np.array(rows)
        truth[j] = [(0.0, *physical[("patient", j)]), (change_s, *physical[("loaded", j)])]
    figs["Model over time"] = rpt.plot_model_history(
        updates, swaps, out / "adaptation_model_history.png", true_values=truth,
        change_s=change_s, title="Estimates, model in force, the leg's own (dashed)")
    summary = {
        "scenario": {**s.__dict__, "rate_hz": rate, "stride_time_s": stride,
                     "change_s": change_s, "legs": legs,
                     "models": {k: str(v) for k, v in models.items()}},
        "rmse_per_stride_deg": {k: v.tolist() for k, v in per.items()},
        "targets": {"ratio": TARGET_RATIO, "strides": TARGET_STRIDES,
                    "reidentified_median_deg": {"before": (tgt_before / TARGET_RATIO).tolist(),
                                                "after": (tgt_after / TARGET_RATIO).tolist()},
                    "strides_to_target_from_start": reach_start,
                    "strides_to_target_after_change": reach_change,
                    "max_swap_step_Nm": swap_step, "command_step_p99_Nm": p99["adaptive"],
                    "met": met},
        "swaps": {j: [[t * 1e-9, a, b, c, lam] for t, a, b, c, lam in ad["swaps"][j]]
                  for j in ("hip", "knee")},
        "adaptation": ad["adaptation"],
        "wall_time_s": round(time.monotonic() - t_start, 2),
    }
    (out / "adaptation_summary.json").write_text(json.dumps(summary, indent=2, default=str))
    _write_report(out / "adaptation_report.md", s, summary, per, figs, command)
    return summary


def _write_report(path: Path, s: Scenario, summary: dict[str, Any],
                  per: dict[str, np.ndarray], figs: dict[str, Path], command: str) -> None:
    t = summary["targets"]
    sc = summary["scenario"]
    lines = ["# Adaptation scenario (issue 11)", "",
             f"`{command}`" if command else "", "",
             f"Config {s.config} ({sc['rate_hz']:g} Hz), stride {sc['stride_time_s']:g} s. "
             f"The patient's segment masses and inertias are {s.scale:g} x the default leg; "
             f"from stride {s.change_stride} ({sc['change_s']:g} s) the shank's mass and "
             f"inertia grow by {100 * s.load_fraction:g} % (a heavier socket and shoe). "
             "adaptive and fixed start from the model identified on the default leg; "
             "reidentified runs the model identified on the patient's leg, then (from the "
             "change) on the loaded leg.", "",
             "| stride | " + " | ".join(f"{k} hip | {k} knee" for k in per) + " |",
             "|---:|" + "---:|---:|" * len(per)]
    n = len(next(iter(per.values())))
    for i in range(n):
        lines.append(f"| {i + 1} | " + " | ".join(f"{per[k][i, 0]:.3f} | {per[k][i, 1]:.3f}"
                                                for k in per) + " |")
    lines += ["", "RMSE in degrees per stride.", "", "## Targets", ""]
    med = t["reidentified_median_deg"]
    lines += [f"- Re-identified RMSE (median stride, hip / knee): before the change "
              f"{med['before'][0]:.3f} / {med['before'][1]:.3f} deg, after "
              f"{med['after'][0]:.3f} / {med['after'][1]:.3f} deg.",
              f"- Strides until the adaptive RMSE stays within {t['ratio']:g} x: "
              f"{t['strides_to_target_from_start']} from the start, "
              f"{t['strides_to_target_after_change']} from the load change "
              f"(target <= {t['strides']}).",
              "- Largest command step a swap added (hip / knee): "
              f"{t['max_swap_step_Nm']['hip']:.3g} / {t['max_swap_step_Nm']['knee']:.3g} N m; "
              f"the run's p99 sample-to-sample change {t['command_step_p99_Nm']['hip']:.3g} / "
              f"{t['command_step_p99_Nm']['knee']:.3g} N m.", ""]
    lines += [f"- {'met' if ok else 'NOT met'}: {name}" for name, ok in t["met"].items()]
    lines += ["", "## Swaps", ""]
    for j, rows in summary["swaps"].items():
        for r in rows:
            lines.append(f"- {j} at {r[0]:.3f} s: a = {r[1]:.5g}, b = {r[2]:.4g}, c = {r[3]:.4g}, "
                         f"lambda = {r[4]:.4g}")
    for title, p in figs.items():
        lines += ["", f"## {title}", "", f"![{title}]({p.name})"]
    path.write_text("\n".join(lines) + "\n")
