"""Offline analysis of one run from its rosbag2 bag (no rclpy).

``analyze_bag(path)`` compares the ``/joint_states`` positions with ``/gait_reference`` at the
same instants (the reference's points interpolated with cubic Hermite, as a trajectory
controller does), from ``rmse_from_s`` seconds after the first state to the end of the run,
and adds the command and electrical-energy figures when the bag has ``/hip/command``,
``/knee/command`` and ``/motor_states``. The arithmetic is :mod:`gpcleg_ros.core.metrics`.

The evaluation window is the same for every figure: states (and command / motor samples)
at or after ``t0 + rmse_from_s``, where ``t0`` is the first state's stamp. States the
reference does not cover (before its first point or after its last) are left out of the
window and counted in ``n_reference_held``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gpcleg_ros import bagio
from gpcleg_ros.core import metrics
from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S

JOINTS = bagio.JOINTS


class AnalysisError(ValueError):
    """The bag cannot be analysed as asked; the message names the bag and the reason."""


@dataclass(frozen=True, eq=False)
class BagAnalysis:
    """Metrics of one run, and the arrays they came from (times in s from the first state)."""

    bag: str
    storage: str
    rmse_from_s: float
    duration_s: float                 # last state - first state
    n_states: int
    n_evaluated: int                  # states inside the window with a covered reference
    n_reference_held: int             # states inside the window the reference did not cover
    time_source: str                  # "header" (stamps) or "receive" (bag timestamps)
    t_s: np.ndarray                   # (n,) state times
    q_rad: np.ndarray                 # (n, 2) measured positions (model angles)
    q_ref_rad: np.ndarray             # (n, 2) reference at the same instants
    reference_held: np.ndarray        # (n,) bool, reference end held (not covered)
    tracking: dict[str, Any]          # joint -> metrics.JointTracking
    commands: dict[str, Any] | None   # joint -> metrics.JointCommand, None without commands
    u: np.ndarray | None              # (n, 2) commands held onto the state times
    energy_J: dict[str, dict[str, float]] | None  # joint -> {"drawn_J", "net_J"}
    motor_t_s: np.ndarray | None      # (m,) /motor_states times
    voltage_V: np.ndarray | None      # (m, 2)
    current_A: np.ndarray | None      # (m, 2)

    @property
    def rmse_deg(self) -> dict[str, float]:
        return {j: float(self.tracking[j].rmse_deg) for j in JOINTS}

    @property
    def max_abs_deg(self) -> dict[str, float]:
        return {j: float(self.tracking[j].max_abs_deg) for j in JOINTS}

    @property
    def iae_rad_s(self) -> dict[str, float]:
        return {j: float(self.tracking[j].iae_rad_s) for j in JOINTS}

    @property
    def error_rad(self) -> np.ndarray:
        """(n, 2) reference minus measured position."""
        return self.q_ref_rad - self.q_rad

    def summary(self) -> dict[str, Any]:
        """Plain-JSON run entry (``summary.json`` ``runs.<name>``)."""
        out: dict[str, Any] = {
            "bag": self.bag,
            "rmse_from_s": self.rmse_from_s,
            "rmse_deg": self.rmse_deg,
            "max_abs_deg": self.max_abs_deg,
            "iae_rad_s": self.iae_rad_s,
            "duration_s": self.duration_s,
            "n_states": self.n_states,
            "n_evaluated": self.n_evaluated,
            "n_reference_held": self.n_reference_held,
            "time_source": self.time_source,
        }
        if self.commands is not None:
            out["command_peak"] = {j: float(self.commands[j].peak) for j in JOINTS}
            out["command_rms"] = {j: float(self.commands[j].rms) for j in JOINTS}
            out["command_increment_rms"] = {j: float(self.commands[j].increment_rms) for j in JOINTS}
        if self.energy_J is not None:
            out["energy_drawn_J"] = {j: float(self.energy_J[j]["drawn_J"]) for j in JOINTS}
            out["energy_net_J"] = {j: float(self.energy_J[j]["net_J"]) for j in JOINTS}
        return out


def _commands(bag: bagio.Bag, joints, t_states_ns: np.ndarray, time_source: str
              ) -> np.ndarray | None:
    cols = []
    for j in joints:
        topic = f"/{j}/command"
        if topic not in bag.topics or bag.topics[topic].count == 0:
            return None
        c = bagio.read_command(bag, j, topic, time_source=time_source)
        cols.append(bagio.hold_last(c.t_ns, c.value, t_states_ns))
    return np.column_stack(cols)


def analyze_bag(path: str | Path, rmse_from_s: float | None = None, *,
                stride_time_s: float = DEFAULT_STRIDE_TIME_S,
                joints: tuple[str, str] = JOINTS,
                joint_states_topic: str = "/joint_states",
                reference_topic: str = "/gait_reference",
                motor_states_topic: str = "/motor_states",
                time_source: str = "auto") -> BagAnalysis:
    """Analyse one run's bag (MCAP or sqlite3).

    Args:
        path: bag directory or storage file.
        rmse_from_s: start of the evaluation window, s after the first state; default one
            stride (``stride_time_s``), the end of the first stride.
        stride_time_s: the default window start, s (1.09 s, the project's gait default).
        joints: the joint names in the bag, in the order (hip, knee).
        time_source: ``"auto"``, ``"header"`` or ``"receive"`` (see bagio.read_joint_states).

    Raises:
        bagio.BagError (a ValueError): bad path, missing topic or joint.
        AnalysisError: the window is empty or the reference covers too little of it.
    """
    if rmse_from_s is None:
        rmse_from_s = stride_time_s
    if not (math.isfinite(rmse_from_s) and rmse_from_s >= 0.0):
        raise AnalysisError(f"rmse_from_s={rmse_from_s!r}: must be finite and >= 0 s")
    with bagio.open_bag(path) as bag:
        bag.preload([joint_states_topic, reference_topic, motor_states_topic]
                    + [f"/{j}/command" for j in joints])
        js = bagio.read_joint_states(bag, joint_states_topic, joints, time_source)
        ref = bagio.read_gait_reference(bag, reference_topic, joints)
        q_ref, held = ref.sample(js.t_ns)
        u = _commands(bag, joints, js.t_ns, js.time_source)
        motor = None
        if motor_states_topic in bag.topics and bag.topics[motor_states_topic].count:
            motor = bagio.read_motor_states(bag, motor_states_topic, joints, js.time_source)
        storage = bag.storage

    t0 = int(js.t_ns[0])
    t_s = (js.t_ns - t0) * 1e-9
    duration = float(t_s[-1])
    if rmse_from_s > duration:
        raise AnalysisError(f"bag {str(path)!r}: rmse_from_s={rmse_from_s} s is after the last "
                            f"state ({duration:.3f} s after the first)")
    in_window = metrics.window(t_s, rmse_from_s)
    use = in_window & ~held & np.all(np.isfinite(js.position), axis=1)
    if use.sum() < 2:
        raise AnalysisError(
            f"bag {str(path)!r}: fewer than 2 states from {rmse_from_s} s on have a reference "
            f"({int(in_window.sum())} states in the window, {int((in_window & held).sum())} "
            f"outside the reference's points)")
    tu = t_s[use]
    tracking = metrics.tracking_metrics(tu, js.position[use], q_ref[use],
                                        from_s=rmse_from_s - float(tu[0]))

    commands = None
    if u is not None:
        cmask = in_window & np.all(np.isfinite(u), axis=1)
        if cmask.sum() >= 2:
            commands = metrics.command_metrics(u[cmask])

    energy = motor_t = volt = curr = None
    if motor is not None:
        motor_t = (motor.t_ns - t0) * 1e-9
        volt, curr = motor.voltage_V, motor.current_A
        ok = np.all(np.isfinite(volt), axis=1) & np.all(np.isfinite(curr), axis=1)
        m = ok & (motor_t >= rmse_from_s - 1e-12)
        if m.sum() >= 2:
            energy = metrics.electrical_energy_J(motor_t[ok], volt[ok], curr[ok], mask=m[ok])

    return BagAnalysis(
        bag=str(path), storage=storage, rmse_from_s=float(rmse_from_s), duration_s=duration,
        n_states=int(t_s.size), n_evaluated=int(use.sum()),
        n_reference_held=int((in_window & held).sum()), time_source=js.time_source,
        t_s=t_s, q_rad=js.position, q_ref_rad=q_ref, reference_held=held, tracking=tracking,
        commands=commands, u=u, energy_J=energy, motor_t_s=motor_t, voltage_V=volt,
        current_A=curr)


def metrics_rows(runs: dict[str, BagAnalysis]) -> list[dict[str, Any]]:
    """One row per run and joint: the figures of the metrics table."""
    rows = []
    for label, a in runs.items():
        for j in JOINTS:
            tr = a.tracking[j]
            rows.append({
                "run": label, "joint": j, "rmse_deg": tr.rmse_deg,
                "max_abs_deg": tr.max_abs_deg, "iae_rad_s": tr.iae_rad_s,
                "command_peak": None if a.commands is None else a.commands[j].peak,
                "command_rms": None if a.commands is None else a.commands[j].rms,
                "energy_drawn_J": None if a.energy_J is None else a.energy_J[j]["drawn_J"],
            })
    return rows


def format_table(runs: dict[str, BagAnalysis]) -> str:
    """Plain-text metrics table (what ``analyze`` prints)."""
    head = ("run", "joint", "RMSE deg", "max|e| deg", "IAE rad s", "peak u", "RMS u",
            "energy J")

    def f(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    body = [(r["run"], r["joint"], f(r["rmse_deg"], ".3f"), f(r["max_abs_deg"], ".3f"),
             f(r["iae_rad_s"], ".4f"), f(r["command_peak"], ".2f"), f(r["command_rms"], ".2f"),
             f(r["energy_drawn_J"], ".2f")) for r in metrics_rows(runs)]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h)
              for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)
