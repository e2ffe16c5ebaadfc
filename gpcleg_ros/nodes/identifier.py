"""identifier: the two-stage identification, on the running plant or from a recorded bag.

``mode: experiment`` (default). The node drives the identification experiment itself: it
answers every ``/joint_states`` message (stamp t) with a command on ``/hip/command`` and
``/knee/command`` stamped t, exactly as the two controllers would, so the plant runs it in
lockstep or in realtime alike. The excitation is

* ``fourier`` (default): core ``excitation.DEFAULT_PLAN`` tracked by PD loops
  (``excitation.tracking_controllers``): both joints on a band-limited Fourier-series
  trajectory (stage 1), then the hip alone and the knee alone with the other joint held
  straight (stage 2: a one-joint model cannot absorb the other joint's coupling torque). It
  is blended in from the leg's first measured posture over ``ramp_s`` (quintic smoothstep),
  so the start is smooth wherever the leg rests; or
* ``paper``: the open-loop torques of the paper's Eqs. (30)-(31), both joints at once. Its
  stage 2 is then fitted on coupled motion and is usually refused as non-physical; kept to
  reproduce the paper's experiment.

It records the measured angles and efforts and the commands it sent. After ``duration_s`` it
identifies both stages (core ``identification.identify_from_arrays``), writes the model file
(``output``, the ROS 2 parameters file the controllers load, core ``model_io``) and, if
``push_to`` names controller nodes, sets their model parameters atomically. Then it stops
commanding (the plant's watchdog takes over in realtime) and, with ``shutdown_when_done``,
ends the process.

``mode: listen`` (issue 11). Closed-loop identification from walking: the node records
``/joint_states`` and the controllers' two command topics while they track the gait, and
publishes nothing. After ``duration_s`` it identifies stage 1 from the whole record, each
joint's rotor from command minus effort, and the stage-2 models in closed form from both
(core ``identification.identify_from_walking``); what the walking does not excite is refused
by name. Stage 2 is then the physical model without Coulomb friction (the feedforward
carries that): on the default leg it tracked as well as the experiment's (README).

``mode: bag``. Identify from ``bag_path``: ``/joint_states`` (angles, efforts) and the two
command topics, resampled onto the state stamps (a command counts from its stamp unless the
bag received it after the next state: late, as the realtime plant treats it). ``bag_data``
says what the bag holds: this node's experiment (``excitation``) or walking (``walking``,
identified as in ``mode: listen``).

Refusal. Too few samples, non-finite data, insufficient excitation or an ill-conditioned
regressor raise ``IdentificationError`` in the core: the node then writes no file, pushes
nothing, reports the reason on ``/diagnostics`` (ERROR) and in the log, and exits with code 4.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.task import Future
from sensor_msgs.msg import JointState

from gpcleg_ros import conversions as cv
from gpcleg_ros.core import model_io
from gpcleg_ros.core.adaptation import walking_record
from gpcleg_ros.core.excitation import DEFAULT_PLAN, paper_excitation, tracking_controllers
from gpcleg_ros.core.gait import smoothstep
from gpcleg_ros.core.identification import (IdentificationError, identify_from_arrays,
                                              identify_from_walking)
from gpcleg_ros.core.leg import JOINTS, PHI_NAMES
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.base import GpclegNode
from gpcleg_ros.nodes.guard import CallbackGuard
from gpcleg_ros.nodes.identifier_params import IdentifierConfig, identifier_specs
from gpcleg_ros.parameters import ParameterError, declare, to_dataclass

#: Exit code of main() when the identification was refused.
EXIT_REFUSED = 4


class IdentifierNode(GpclegNode):
    """Runs the identification experiment (or reads a bag) and publishes the model."""

    def __init__(self, node_name: str = "identifier", *,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs: Any) -> None:
        super().__init__(node_name, parameter_overrides=list(parameter_overrides or []), **kwargs)
        self._specs = identifier_specs()
        values = declare(self, self._specs)
        common.check_parameter_files(self, self._specs, kwargs)  # unknown keys, no section
        values["push_to"] = tuple(n for n in values["push_to"] if n)
        self.config = to_dataclass(IdentifierConfig, self._specs, values)
        if self.config.mode == "bag" and not self.config.bag_path:
            raise ParameterError("bag_path", "", "must name a bag when mode is 'bag'")
        #: Completes with True (model written) or False (refused) when the work is done.
        self.done: Future = Future()
        self.error = ""
        self.stage1 = None
        self.models = None
        self.rotors = None  # listen / walking bag: the rotor fits (core RotorFit per joint)
        self.output_path: Path | None = None
        self.pushed: dict[str, bool] = {}
        #: Segments of a real-time record skipped, each with its reason; filled samples per stage.
        self.skipped: list[str] = []
        self.filled: dict[str, int] = {}
        self._records: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self._t0_ns: int | None = None
        self._q_start: np.ndarray | None = None
        self._finished = False
        self.bad_states = 0
        # The per-step topics go serialized, as the controllers' (conversions: the CDR fast
        # path; a message publish cost ~30 us here, measured at 1 kHz).
        self._reader = cv.RawJointStateReader(JOINTS, require_effort=True, field="joint_states")
        self._writers = [cv.RawCommandWriter(j) for j in JOINTS]
        self._ref_grid: np.ndarray | None = None  # the plan's q on the sample grid, (n, 2) rad
        if self.config.mode == "experiment" and self.config.excitation != "paper":
            # here, not in the first step: it takes ~75 ms for the 47 s plan at 1 kHz; at most
            # the plan's length (a longer experiment evaluates the rest per sample)
            span_s = min(self.config.duration_s, DEFAULT_PLAN.duration_s)
            n = int(math.ceil(span_s * self.config.rate_hz)) + 1
            self._ref_grid = DEFAULT_PLAN.reference(np.arange(n) / self.config.rate_hz)[0]
        # Listening, it is no writer of the command topics at all (the plant pins one writer
        # per joint: docs/SAFETY.md).
        self._pubs = ([self.create_publisher(JointState, common.command_topic(j),
                                             common.COMMAND_QOS) for j in JOINTS]
                      if self.config.mode == "experiment" else [])
        self._heard: list[dict[int, float]] = [{}, {}]  # listen: command by state stamp, joint
        self._diag_pub = self.create_publisher(DiagnosticArray, common.DIAGNOSTICS_TOPIC,
                                               common.DIAGNOSTICS_QOS)
        # Every callback through the guard (nodes/guard.py): reported, never the process's end.
        self.guard = CallbackGuard(self)
        wrap = self.guard.wrap
        self._diag_timer = common.steady_timer(self, self.config.diagnostics_period_s,
                                               wrap("diagnostics timer", self.publish_diagnostics))
        self._tracking = None
        if self.config.mode in ("experiment", "listen"):
            self._state_sub = self.create_subscription(JointState, common.JOINT_STATES_TOPIC,
                                                       wrap("/joint_states", self._on_state),
                                                       common.STATE_SUB_QOS, raw=True)
            if self.config.mode == "listen":
                self._cmd_subs = [self.create_subscription(
                    JointState, common.command_topic(j),
                    wrap(common.command_topic(j), lambda m, j=i: self._on_heard(j, m)),
                    common.COMMAND_QOS, raw=True) for i, j in enumerate(JOINTS)]
        else:
            # Identify once the executor spins, so errors reach /diagnostics and the future.
            self._bag_timer = common.steady_timer(self, 0.01, wrap("bag", self._identify_bag))

    # ---- experiment ---------------------------------------------------------------------
    def _excitation(self, t_s: float, q: np.ndarray) -> np.ndarray:
        """Command (N m, (2,)) at experiment time ``t_s`` for the measured angles ``q``."""
        if self.config.excitation == "paper":
            return paper_excitation(t_s)[0]
        if self._tracking is None:
            self._tracking = tracking_controllers(1.0 / self.config.rate_hz)
            for j, c in enumerate(self._tracking):
                c.reset(float(q[j]))
        ref = self._plan_reference(t_s)
        if self.config.ramp_s > 0 and t_s < self.config.ramp_s:
            x = t_s / self.config.ramp_s
            s = smoothstep(x)  # C2 blend-in
            ref = self._q_start + s * (ref - self._q_start)
        return np.array([c.step(float(q[j]), ref[j:j + 1]).u for j, c in enumerate(self._tracking)])

    def _plan_reference(self, t_s: float) -> np.ndarray:
        """DEFAULT_PLAN's q (2,) rad at experiment time ``t_s``: from the plan evaluated once on
        the sample grid k / rate_hz when t_s lies on it (as the stamps do in lockstep and
        paced), else evaluated at t_s (a realtime stamp off the grid). Per sample, evaluating
        the plan cost ~280 us at 1 kHz (measured), more than the plant's step."""
        rate = self.config.rate_hz
        k = int(round(t_s * rate))
        if (self._ref_grid is not None and 0 <= k < len(self._ref_grid)
                and abs(t_s - k / rate) <= 1e-9):
            return self._ref_grid[k]
        return DEFAULT_PLAN.reference(t_s)[0][0]

    def _on_state(self, msg: bytes) -> None:
        if self._finished:
            return
        try:
            s = self._reader.read(msg)
        except cv.MessageError as exc:
            self.bad_states += 1
            self.error = str(exc)
            return
        if self._t0_ns is None:
            self._t0_ns = s.stamp_ns
            self._q_start = s.position.copy()
        elif s.stamp_ns <= self._records[-1][0]:
            return  # a re-sent state: already answered
        t = (s.stamp_ns - self._t0_ns) * 1e-9
        if t >= self.config.duration_s:
            self._finished = True
            self._identify_records()
            return
        if self.config.mode == "listen":
            self._records.append((s.stamp_ns, s.position.copy(), s.effort.copy(), None))
            return
        u = self._excitation(t, s.position)
        for j, pub in enumerate(self._pubs):
            pub.publish(self._writers[j].fill(s.stamp_ns, float(u[j])))
        self._records.append((s.stamp_ns, s.position.copy(), s.effort.copy(), u.copy()))

    # ---- listen -------------------------------------------------------------------------
    def _on_heard(self, j: int, msg: bytes) -> None:
        """A controller's command for joint j: kept by the stamp of the state it answers."""
        if self._finished:
            return
        try:
            cmd = cv.read_command_raw(msg, JOINTS[j])
        except cv.MessageError as exc:
            self.bad_states += 1
            self.error = f"command refused: {exc}"
            return
        self._heard[j].setdefault(cmd.stamp_ns, cmd.value)

    def _identify_records(self) -> None:
        t_ns = np.array([r[0] for r in self._records], dtype=np.int64)
        q = np.array([r[1] for r in self._records])
        eff = np.array([r[2] for r in self._records])
        if self.config.mode == "listen":
            u = np.array([[self._heard[j].get(int(t), np.nan) for j in range(2)]
                          for t in t_ns]).reshape(-1, 2)
            self._identify_walking(t_ns, q, eff, u, "from the plant, listening")
            return
        u = np.array([r[3] for r in self._records])
        self.record = (t_ns, q, eff, u)
        self._identify((t_ns - t_ns[0]) * 1e-9, q, eff, u, f"{len(t_ns)} samples from the plant")

    def _identify_walking(self, t_ns: np.ndarray, q: np.ndarray, eff: np.ndarray,
                          u: np.ndarray, where: str) -> None:
        """Walking data: a state no command answers (not heard, or not sent) had the last
        command held over its period (the plant holds it); the record starts at the first
        state both joints' commands answer."""
        try:
            t_ns, q, eff, u = walking_record(t_ns, q, eff, u)
        except IdentificationError as exc:
            self._refuse(f"identification refused ({where}): {exc}")
            return
        self.record = (t_ns, q, eff, u)
        self._identify((t_ns - t_ns[0]) * 1e-9, q, eff, u,
                       f"{len(t_ns)} samples {where}", walking=True)

    # ---- bag ------------------------------------------------------------------------------
    def _identify_bag(self) -> None:
        self._bag_timer.cancel()
        from gpcleg_ros import bagio

        try:
            with bagio.open_bag(self.config.bag_path) as bag:
                js = bagio.read_joint_states(bag)
                cmds = [bagio.read_command(bag, j) for j in JOINTS]
        except (bagio.BagError, OSError) as exc:
            self._refuse(f"bag {self.config.bag_path!r}: {exc}")
            return
        # what the plant applied: an answer it received late it never applied (bagio)
        u = np.column_stack([bagio.applied_command(c, js) for c in cmds])
        ok = np.all(np.isfinite(u), axis=1)
        if not ok.any():
            self._refuse(f"bag {self.config.bag_path!r}: no state is answered by a command")
            return
        # Time 0 is the experiment's start, the first state the identifier answered (as in
        # experiment mode), not the bag's first state: a plant recorded while it waited for
        # the identifier would shift every segment of the plan (measured: -22 % on the hip's
        # stage-2 damping with 1.5 s of waiting in the bag).
        if self.config.bag_data == "walking":
            self._identify_walking(js.t_ns, js.position, js.effort, u,
                                   f"from {self.config.bag_path}")
            return
        t_ns = js.t_ns[ok]
        self._identify((t_ns - t_ns[0]) * 1e-9, js.position[ok], js.effort[ok], u[ok],
                       f"{int(ok.sum())} samples from {self.config.bag_path}")

    # ---- both ---------------------------------------------------------------------------
    def _identify(self, t_s: np.ndarray, q: np.ndarray, effort: np.ndarray, u: np.ndarray,
                  source: str, walking: bool = False) -> None:
        kwargs: dict[str, float] = {"regularization": self.config.regularization}
        if self.config.cutoff_hz > 0:
            kwargs["cutoff_hz"] = self.config.cutoff_hz
        plan = DEFAULT_PLAN if self.config.excitation == "fourier" else None
        try:
            if walking:
                s1, models, self.rotors = identify_from_walking(t_s, q, effort, u, **kwargs)
            else:
                s1, models = identify_from_arrays(t_s, q, effort, u, plan=plan, **kwargs)
            siso = {m.joint: m.siso_model().validate(f"{m.joint} stage-2 model") for m in models}
        except (IdentificationError, ValueError) as exc:
            self._refuse(f"identification refused ({source}): {exc}")
            return
        self.stage1, self.models = s1, models
        # A real-time record: what was filled and what could not be used, said once here and
        # kept on /diagnostics (core/identification.py, "Real-time records").
        self.skipped = list(s1.skipped) + [x for m in models for x in m.skipped]
        self.filled = {"stage 1": s1.filled_samples,
                       **{f"stage 2 {m.joint}": m.filled_samples for m in models}}
        gaps = ""
        if any(self.filled.values()) or self.skipped:
            gaps = ("real-time record: lost samples filled ("
                    + ", ".join(f"{k} {v}" for k, v in self.filled.items()) + ")"
                    + "".join(f"; {x}" for x in self.skipped))
            self.get_logger().warning(gaps)
        how = (f"excitation {self.config.excitation}" if not walking else
               "walking (closed loop): stage 2 in closed form from stage 1 and the rotors, "
               + ", ".join(f"{r.joint} rotor {r.inertia_kgm2:.5g} kg m^2, {r.damping_Nms:.4g} "
                           f"N m s" for r in self.rotors))
        header = (f"gpcleg_ros identifier: {source}; {how}\n"
                  + (f"{gaps}\n" if gaps else "") +
                  f"stage 1 cond(Y^T Y) = {s1.condition_number:.4g}, residual RMS "
                  f"{np.round(s1.residual_rms_Nm, 4).tolist()} N m\n"
                  + "\n".join(f"{n} = {v:.6g} +- {sd:.2g}"
                              for n, v, sd in zip(PHI_NAMES, s1.phi, s1.phi_std)))
        self.output_path = model_io.write_model_file(self.config.output, siso, s1.phi,
                                                     header=header)
        self.get_logger().info(f"model written to {self.output_path}: "
                               + ", ".join(f"{j}: a={m.inertia_kgm2:.4g} b={m.damping_Nms:.4g} "
                                           f"c={m.stiffness_Nm:.4g}" for j, m in siso.items()))
        self._push(siso, s1.phi)

    def _push(self, siso: dict, phi: np.ndarray) -> None:
        pending: list[Future] = []
        for name in self.config.push_to:
            # A controller's joint is fixed; find it from the model file's node-name convention.
            joint = next((j for j in JOINTS if name.endswith(j)), None)
            if joint is None:
                self.pushed[name] = False
                self.get_logger().error(f"push_to {name!r}: cannot tell its joint (name must end "
                                        f"in one of {JOINTS})")
                continue
            params = [Parameter(k, value=v) for k, v in
                      model_io.model_parameters(siso[joint], joint, phi).items() if k != "joint"]
            client = AsyncParameterClient(self, name)
            if not client.wait_for_services(timeout_sec=2.0):
                self.pushed[name] = False
                self.get_logger().error(f"push_to {name!r}: its parameter services do not answer")
                continue
            fut = client.set_parameters_atomically(params)
            fut.add_done_callback(self.guard.wrap(f"push to {name}",
                                                  lambda f, n=name: self._pushed(n, f)))
            pending.append(fut)
        if not pending:
            self._complete(True)
        else:
            self._pending_pushes = len(pending)

    def _pushed(self, name: str, fut: Future) -> None:
        res = fut.result()
        ok = bool(res is not None and res.result.successful)
        self.pushed[name] = ok
        if not ok:
            reason = res.result.reason if res is not None else "no answer"
            self.get_logger().error(f"push_to {name!r} refused: {reason}")
        self._pending_pushes -= 1
        if self._pending_pushes == 0:
            self._complete(True)

    def _refuse(self, reason: str) -> None:
        self.error = reason
        self.get_logger().error(f"{reason}. No model file written, no controller changed.")
        self._complete(False)

    def _complete(self, ok: bool) -> None:
        if not self.done.done():
            self.done.set_result(ok)
        self.publish_diagnostics()

    # ---- diagnostics ----------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        """Progress, then the result or the reason for a refusal."""
        values: dict[str, object] = {"mode": self.config.mode, "excitation": self.config.excitation,
                                     "samples": len(self._records), "bad_states": self.bad_states}
        if self.error and self.done.done():
            level, message = cv.ERROR, self.error
        elif self.stage1 is not None:
            s1 = self.stage1
            level, message = cv.OK, f"model written to {self.output_path}"
            if self.skipped:
                level = cv.WARN
                message += f"; {len(self.skipped)} segment(s) of the record skipped"
            values["condition_number"] = f"{s1.condition_number:.4g}"
            values.update({f"filled samples, {k}": v for k, v in self.filled.items()})
            values.update({f"skipped segment {i + 1}": x for i, x in enumerate(self.skipped)})
            values.update({n: f"{v:.6g}" for n, v in zip(PHI_NAMES, s1.phi)})
            values.update({f"{n} std": f"{v:.2g}" for n, v in zip(PHI_NAMES, s1.phi_std)})
            if s1.split_spread is not None:  # walking: how far the record's halves disagree
                values.update({f"{n} split spread": f"{100 * v:.2g} %"
                               for n, v in zip(PHI_NAMES, s1.split_spread)})
            for r in self.rotors or ():
                values[f"{r.joint} rotor inertia (kg m^2)"] = f"{r.inertia_kgm2:.5g}"
                values[f"{r.joint} rotor damping (N m s)"] = f"{r.damping_Nms:.4g}"
            values.update({f"pushed {k}": v for k, v in self.pushed.items()})
        else:
            level, message = cv.OK, "collecting" if self._records else "waiting for /joint_states"
            if self._t0_ns is not None and self._records:
                t = (self._records[-1][0] - self._t0_ns) * 1e-9
                values["progress"] = f"{min(1.0, t / self.config.duration_s):.0%}"
        if self.guard.active():
            level, message = cv.ERROR, f"callback error: {self.guard.last_error}; {message}"
        values.update(self.guard.values())
        status = cv.Status(f"{self.get_name()}: identification", level, message, values)
        self._diag_pub.publish(cv.encode_diagnostic_array(
            max(self.get_clock().now().nanoseconds, 0), [status]))


def main(args: list[str] | None = None) -> int:
    """Console entry point: ``identifier --ros-args -p mode:=experiment -p output:=model.yaml``."""
    result: dict[str, bool] = {}

    def done(nodes: list[Node]) -> Future | None:
        node = nodes[0]
        if not node.config.shutdown_when_done:  # type: ignore[attr-defined]
            return None
        node.done.add_done_callback(lambda f: result.setdefault("ok", bool(f.result())))  # type: ignore[attr-defined]
        return node.done  # type: ignore[attr-defined]

    rc = common.run_nodes([IdentifierNode], args, "two-stage identification", done)
    if rc == 0 and result.get("ok") is False:
        return EXIT_REFUSED
    return rc


if __name__ == "__main__":
    sys.exit(main())
