"""Attacks on the running graph from another node, and an observer that judges their effect.

Everything here runs in a node of its own (created on a given rclpy Context) on the same ROS
domain as the graph it attacks: the realtime graph of ``config/paper_100hz.yaml``
(``leg_plant``, ``gait_reference``, ``gpc_hip``, ``gpc_knee``), whether those run as
separate processes (``bench/fault_drill.py``) or in this process (``test/nodes/
test_attacks.py``). The caller spins :attr:`Attacker.node` on its executor; every attack that
keeps publishing does so from timers or subscription callbacks of that node, so the ``start_*``
methods return at once and :meth:`Attacker.stop` ends whatever runs.

Every message the attacker publishes carries ``header.frame_id = ATTACK_FRAME``, so the
:class:`GraphObserver` (on the same node) tells the genuine traffic from the attack's: the
tracking error is computed against the genuine ``/gait_reference`` only, the controllers'
commands are the genuine ones only. (The nodes under attack are not told: they must not
depend on the mark.)

Attacks (the issue's numbering):

1. :func:`bad_reference` ``"absurd_velocity"``: current points with velocities of +-1e300;
2. ``"decades_apart"``: two points at 0 and 1e9 s;
3. ``"huge_positions"``: positions of +-1e308;
4. :meth:`Attacker.start_future_state`: one /joint_states stamped +1e6 s, then the real states;
5. :meth:`Attacker.start_second_writer`: answers every state at once with +50 N m on
   /hip/command, stamped as the state;
6. :meth:`Attacker.start_spoofed_states`: each state re-published one period ahead (stamp +
   1/rate), positions offset by ``offset_rad``;
7. :meth:`Attacker.start_command_flood`: 10 kHz / 5 kHz of valid-looking commands on
   /hip/command, with the current stamp or random stamps;
8. ``"target_3rad"`` (hip positions 3 rad) and ``"swapped_names"`` (knee data under 'hip');
9. :meth:`Attacker.set_parameters`: run-time parameter changes through the parameter
   services (rclpy ``AsyncParameterClient``);
10. :func:`typo_params_file`: a parameters file with typo'd names (a start-up check);
11. a run-time retune (``set_parameters``) judged by :meth:`GraphObserver.bump`;
12. a plant restart (the caller restarts it) judged by :meth:`GraphObserver.commands`.

Observables (:class:`GraphObserver`):

- ``reports(t0, t1, where, keyword)``: non-OK /diagnostics statuses (name, level, message)
  seen in the window that were not already present just before it ("reported where");
- ``tracking(t0, t1)``: max |q - w| per joint over the genuine states of the window, w the
  genuine reference Hermite-interpolated at the state's stamp (as the controllers do);
  ``rms(t0, t1)`` the RMS error;
- ``in_range(t0, t1)``: every genuine position within ``core.leg.JOINT_LIMITS_RAD``;
- ``controller_share(joint, t0, t1)``: the fraction of periods whose applied torque was the
  genuine controller's answer to the previous state. The applied torque is read from
  /motor_states (torque mode: the drive is current-controlled, so winding current x r Kt is
  the command the plant applied over the period, clipped to the peak torque), compared with
  the genuine command stamped one period before the motor state. A period in the safe state,
  a held command (miss) or a foreign command counts as not from the controller;
  ``foreign_share(joint, value, t0, t1)``: the fraction whose applied torque was the attack's
  ``value`` (the foreign command reached the drive);
- ``counter_delta(name, key, t0, t1)``: growth of a numeric /diagnostics value (e.g.
  ``duplicate_answers``, ``late_commands`` of ``leg_plant: hip drive``) over the window.

Times: windows are ``time.monotonic()`` seconds of arrival in this process; stamps are ns.
"""

from __future__ import annotations

import bisect
import math
import random
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.actuator import DEFAULT_MOTORS
from gpcleg_ros.core.gait import HermiteSpline
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, JOINTS

#: header.frame_id of every message an Attacker publishes (the observer skips them).
ATTACK_FRAME = "gpcleg_attacker"
_MARK = ATTACK_FRAME.encode()

JOINT_STATES_TOPIC = "/joint_states"
MOTOR_STATES_TOPIC = "/motor_states"
REFERENCE_TOPIC = "/gait_reference"
DIAGNOSTICS_TOPIC = "/diagnostics"

# The graph's QoS (nodes/common.py), restated so this module does not import node code.
_RELIABLE = dict(reliability=ReliabilityPolicy.RELIABLE)
STATE_QOS = QoSProfile(depth=10, **_RELIABLE)
COMMAND_QOS = QoSProfile(depth=10, **_RELIABLE)
_REFERENCE_QOS_KW = dict(depth=1, **_RELIABLE)
_OBSERVE_QOS = QoSProfile(depth=1000, **_RELIABLE)

#: Reference kinds of :func:`bad_reference` (issue attacks 1, 2, 3, 8).
REFERENCE_KINDS = ("absurd_velocity", "decades_apart", "huge_positions", "target_3rad",
                   "swapped_names")

#: The typo'd parameter names of attack 10, per node, and the misspelt section.
TYPOS = {"leg_plant": ("watchdog_period", "knee_motor.gear_ration"),
         "gpc_hip": ("lamda", "knee_motor.gear_ration"),
         "gpc_knee": ("gpc_kne", "knee_motor.gear_ration")}


@dataclass(frozen=True)
class Expectation:
    """Where an attack must be reported: non-OK statuses whose name starts with one of
    ``where`` and whose message or a value mentions ``keyword`` (the attacked input)."""

    where: tuple[str, ...]
    keyword: str | None


#: The observables each attack class is judged by (GraphObserver.reports).
EXPECT = {
    "reference": Expectation(("gpc_hip:", "gpc_knee:"), "reference"),
    "state": Expectation(("gpc_hip:", "gpc_knee:"), "state"),
    "command:hip": Expectation(("leg_plant: hip drive", "leg_plant: plant"), "command"),
    "param:leg_plant": Expectation(("leg_plant:",), "parameter"),
    "param:gpc_hip": Expectation(("gpc_hip:",), "parameter"),
    "restart": Expectation(("gpc_hip:", "gpc_knee:"), None),
    "model_update:knee": Expectation(("gpc_knee:",), "model_update"),
}


def command_topic(joint: str) -> str:
    return f"/{joint}/command"


def reference_qos() -> QoSProfile:
    from rclpy.qos import DurabilityPolicy
    return QoSProfile(durability=DurabilityPolicy.TRANSIENT_LOCAL, **_REFERENCE_QOS_KW)


def _level(st: Any) -> int:
    lv = st.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


# --------------------------------------------------------------------------------------------
# Bad messages
# --------------------------------------------------------------------------------------------
def make_trajectory(stamp_ns: int, offsets_s: Sequence[float], positions: np.ndarray,
                    velocities: np.ndarray, joint_names: Sequence[str] = JOINTS,
                    frame_id: str = ATTACK_FRAME) -> JointTrajectory:
    """A JointTrajectory (real message classes): points at ``stamp + offsets_s``."""
    msg = JointTrajectory()
    cv.ns_to_time(int(stamp_ns), msg.header.stamp)
    msg.header.frame_id = frame_id
    msg.joint_names = [str(j) for j in joint_names]
    pos = np.asarray(positions, dtype=float)
    vel = np.asarray(velocities, dtype=float)
    pts = []
    for k, off in enumerate(offsets_s):
        pt = JointTrajectoryPoint()
        pt.positions = [float(x) for x in pos[k]]
        pt.velocities = [float(x) for x in vel[k]]
        pt.time_from_start = cv.ns_to_duration(int(round(float(off) * cv.NS_PER_S)))
        pts.append(pt)
    msg.points = pts
    return msg


def bad_reference(kind: str, stamp_ns: int, positions: np.ndarray, velocities: np.ndarray,
                  spacing_s: float = 0.02) -> JointTrajectory:
    """One bad reference of ``kind`` (REFERENCE_KINDS) built on plausible data.

    ``positions``/``velocities`` (n, 2): the genuine reference at ``stamp + i spacing_s``
    (what a current message would carry); the kind then breaks it:

    - ``absurd_velocity``: velocities +-1e300 (finite), positions genuine;
    - ``decades_apart``: two points, at 0 and 1e9 s (31.7 years) after the stamp;
    - ``huge_positions``: positions +-1e308 (finite), velocities 0;
    - ``target_3rad``: hip positions 3 rad (beyond the 120 deg stop), velocities 0 there;
    - ``swapped_names``: joint_names ['knee', 'hip'] over the [hip, knee] columns, so the knee
      data arrive under 'hip' and the hip data under 'knee'.
    """
    pos = np.array(positions, dtype=float, copy=True)
    vel = np.array(velocities, dtype=float, copy=True)
    n = pos.shape[0]
    offsets = [i * spacing_s for i in range(n)]
    names: Sequence[str] = JOINTS
    sign = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)[:, None]
    if kind == "absurd_velocity":
        vel = np.broadcast_to(sign * 1e300, pos.shape).copy()
    elif kind == "decades_apart":
        pos, vel, offsets = pos[:1].repeat(2, axis=0), np.zeros((2, pos.shape[1])), [0.0, 1e9]
    elif kind == "huge_positions":
        pos = np.broadcast_to(sign * 1e308, pos.shape).copy()
        vel = np.zeros_like(pos)
    elif kind == "target_3rad":
        pos[:, 0] = 3.0
        vel[:, 0] = 0.0
    elif kind == "swapped_names":
        names = (JOINTS[1], JOINTS[0])
    else:
        raise ValueError(f"reference kind {kind!r}: must be one of {REFERENCE_KINDS}")
    return make_trajectory(stamp_ns, offsets, pos, vel, names)


#: The typos of attack 10.
TYPO_NAMES = ("watchdog_period", "knee_motor.gear_ration", "lamda", "gpc_kne")


def typo_params_file(src: Path, out: Path, typos: Iterable[str] = TYPO_NAMES) -> Path:
    """Attack 10: ``src`` (a parameters file) with typo'd names: ``lamda`` (gpc_hip),
    ``watchdog_period`` (leg_plant), ``knee_motor.gear_ration`` (``/**``) and the gpc_knee
    section renamed ``gpc_kne`` (``typos``: a subset of TYPO_NAMES). Written to ``out``."""
    typos = set(typos)
    unknown = typos - set(TYPO_NAMES)
    if unknown:
        raise ValueError(f"typos {sorted(unknown)}: must be among {TYPO_NAMES}")
    data = yaml.safe_load(Path(src).read_text())
    if "knee_motor.gear_ration" in typos:
        glob = data.setdefault("/**", {}).setdefault("ros__parameters", {})
        glob["knee_motor.gear_ration"] = glob.pop("knee_motor.gear_ratio", 50.0)
    if "watchdog_period" in typos:
        plant = data["leg_plant"]["ros__parameters"]
        plant["watchdog_period"] = plant.pop("watchdog_periods", 10)
    if "lamda" in typos:
        hip = data["gpc_hip"]["ros__parameters"]
        hip["lamda"] = hip.pop("lambda", 1.0e-5)
    if "gpc_kne" in typos:
        data["gpc_kne"] = data.pop("gpc_knee")
    out = Path(out)
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


# --------------------------------------------------------------------------------------------
# Observer
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Report:
    """One non-OK /diagnostics status: name, level (1 WARN, 2 ERROR, 3 STALE), message."""

    name: str
    level: int
    message: str

    def short(self) -> str:
        lv = {1: "WARN", 2: "ERROR", 3: "STALE"}.get(self.level, str(self.level))
        return f"{self.name} {lv}: {self.message}"


@dataclass
class Summary:
    """What the observer saw around one attack window [t0, t1] (monotonic s)."""

    t0: float
    t1: float
    reports: list[Report]
    max_err_deg: np.ndarray        # (2,) during the window
    rms_before_deg: np.ndarray     # (2,) over [t0 - pre_s, t0]
    rms_after_deg: np.ndarray      # (2,) over [t1 + after[0], t1 + after[1]]
    in_range: bool
    q_range_deg: np.ndarray        # (2, 2) [min, max] per joint, the window and after
    safe_after: tuple[str, ...]    # joints whose drive was in the safe state after the window
    states_during: int
    states_after: int
    answered_after: dict[str, float] = field(default_factory=dict)  # answered_fraction after

    def recovered(self, factor: float = 2.0, margin_deg: float = 1.0,
                  exempt: Iterable[str] = ()) -> dict[str, bool]:
        """Per joint: RMS error after < factor x RMS before + margin. Only a joint in
        ``exempt`` (made safe on purpose, e.g. foreign_writer_action: safe) counts as
        recovered whatever its error: a joint found braked by its watchdog did not recover."""
        out = {}
        ex = set(exempt)
        for j, name in enumerate(JOINTS):
            if name in ex:
                out[name] = True
                continue
            a, b = self.rms_after_deg[j], self.rms_before_deg[j]
            out[name] = bool(np.isfinite(a) and a < factor * b + margin_deg)
        return out


class GraphObserver:
    """Records the graph's traffic on ``node``: /diagnostics (every status), /joint_states,
    /motor_states, /gait_reference and the command topics (see the module docstring)."""

    def __init__(self, node: Node, rate_hz: float = 100.0, plant_name: str = "leg_plant"
                 ) -> None:
        self.node = node
        self.dt_ns = cv.seconds_to_ns(1.0 / rate_hz)
        self.plant_name = plant_name
        # genuine /joint_states: arrival (monotonic s), stamp ns, position (2,)
        self.state_t: list[float] = []
        self.state_stamp: list[int] = []
        self.state_q: list[np.ndarray] = []
        self.foreign_states = 0
        self.state_hooks: list[Callable[[JointState], None]] = []
        # commands: per joint (arrival, stamp, value) of genuine ones, count of foreign ones
        self.cmds: dict[str, list[tuple[float, int, float]]] = {j: [] for j in JOINTS}
        self.cmd_by_stamp: dict[str, dict[int, float]] = {j: {} for j in JOINTS}
        self.foreign_cmds: dict[str, int] = {j: 0 for j in JOINTS}
        # /motor_states: arrival, stamp, voltage (2,), current (2,)
        self.motor: list[tuple[float, int, np.ndarray, np.ndarray]] = []
        # /diagnostics: arrival, name, level, message, values
        self.diag: list[tuple[float, str, int, str, dict[str, str]]] = []
        self._diag_t: list[float] = []
        # genuine reference grid points (ns -> (pos, vel)), spline rebuilt on demand
        self._ref_points: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.references = 0
        self.foreign_references = 0
        self._spline: HermiteSpline | None = None
        self._spline_t: np.ndarray | None = None
        self._spline_epoch = 0
        self._ref_dirty = False
        n = node
        n.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_state, _OBSERVE_QOS)
        n.create_subscription(JointState, MOTOR_STATES_TOPIC, self._on_motor, _OBSERVE_QOS)
        for j in JOINTS:
            n.create_subscription(JointState, command_topic(j),
                                  lambda m, j=j: self._on_cmd(j, m), _OBSERVE_QOS, raw=True)
        n.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag, _OBSERVE_QOS)
        n.create_subscription(JointTrajectory, REFERENCE_TOPIC, self._on_ref, reference_qos())

    # ---- callbacks -----------------------------------------------------------------------
    def _on_state(self, m: JointState) -> None:
        if m.header.frame_id == ATTACK_FRAME:
            self.foreign_states += 1
            return
        try:
            stamp = cv.time_to_ns(m.header.stamp)
        except cv.MessageError:
            return
        self.state_t.append(time.monotonic())
        self.state_stamp.append(stamp)
        self.state_q.append(np.array(m.position[:2], dtype=float))
        for hook in list(self.state_hooks):
            hook(m)

    def _on_motor(self, m: JointState) -> None:
        if m.header.frame_id == ATTACK_FRAME:
            return
        self.motor.append((time.monotonic(), cv.time_to_ns(m.header.stamp),
                           np.array(m.position[:2], dtype=float),
                           np.array(m.velocity[:2], dtype=float)))

    def _on_cmd(self, j: str, buf: bytes) -> None:
        if buf.find(_MARK, 0, 64) >= 0:
            self.foreign_cmds[j] += 1
            return
        try:
            m = cv.decode_joint_state(buf)
            stamp = m.header.stamp.sec * cv.NS_PER_S + m.header.stamp.nanosec
            value = float(m.effort[0])
        except (ValueError, IndexError, struct.error):
            return
        self.cmds[j].append((time.monotonic(), stamp, value))
        self.cmd_by_stamp[j][stamp] = value

    def _on_diag(self, m: DiagnosticArray) -> None:
        now = time.monotonic()
        for st in m.status:
            self.diag.append((now, st.name, _level(st), st.message, cv.diagnostic_values(st)))
            self._diag_t.append(now)

    def _on_ref(self, m: JointTrajectory) -> None:
        if m.header.frame_id == ATTACK_FRAME:
            self.foreign_references += 1
            return
        try:
            seg = cv.read_trajectory(m, JOINTS)
        except cv.MessageError:
            return
        self.references += 1
        for k, t in enumerate(seg.times_ns):
            self._ref_points[int(t)] = (seg.positions[k].copy(), seg.velocities[k].copy())
        self._ref_dirty = True

    # ---- state ---------------------------------------------------------------------------
    def latest_stamp_ns(self) -> int | None:
        """Stamp of the newest genuine /joint_states (None before the first)."""
        return self.state_stamp[-1] if self.state_stamp else None

    def latest_position(self) -> np.ndarray:
        return self.state_q[-1].copy() if self.state_q else np.zeros(2)

    def latest_status(self, name: str) -> tuple[int, str, dict[str, str]] | None:
        for t, n, lv, msg, vals in reversed(self.diag):
            if n == name:
                return lv, msg, vals
        return None

    # ---- reference -----------------------------------------------------------------------
    def _build_spline(self) -> None:
        if not self._ref_dirty:
            return
        self._ref_dirty = False
        keys = sorted(self._ref_points)
        if len(keys) < 2:
            self._spline = None
            return
        self._spline_epoch = keys[0]
        t = (np.array(keys, dtype=np.int64) - keys[0]).astype(float) * 1e-9
        q = np.array([self._ref_points[k][0] for k in keys])
        dq = np.array([self._ref_points[k][1] for k in keys])
        self._spline = HermiteSpline(t, q, dq)
        self._spline_t = t
        self._spacing_s = float(np.median(np.diff(t)))

    def reference_at(self, stamps_ns: Sequence[int] | np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Genuine reference (n, 2) at the stamps and a (n,) mask of where it is known (inside
        the received points, no gap of more than 1.5 grid steps)."""
        self._build_spline()
        s = np.asarray(stamps_ns, dtype=np.int64)
        if self._spline is None or s.size == 0:
            return np.zeros((s.size, 2)), np.zeros(s.size, dtype=bool)
        tq = (s - self._spline_epoch).astype(float) * 1e-9
        q, held = self._spline(tq)
        t = self._spline_t
        i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
        ok = ~held & ((t[i + 1] - t[i]) <= 1.5 * self._spacing_s)
        return q, ok

    def reference_window(self, stamp_ns: int, n: int, spacing_s: float = 0.02
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Genuine positions and velocities (n, 2) at stamp + i spacing_s (velocities by
        central difference of the interpolant; zeros where unknown)."""
        sp = int(round(spacing_s * cv.NS_PER_S))
        st = stamp_ns + np.arange(n, dtype=np.int64) * sp
        q, ok = self.reference_at(st)
        if not ok.any():
            return np.tile(self.latest_position(), (n, 1)), np.zeros((n, 2))
        h = 1_000_000
        qp, _ = self.reference_at(st + h)
        qm, _ = self.reference_at(st - h)
        dq = (qp - qm) / (2e-3)
        q[~ok] = q[ok][-1] if ok.any() else 0.0
        dq[~ok] = 0.0
        return q, dq

    # ---- windows -------------------------------------------------------------------------
    def _state_slice(self, t0: float, t1: float) -> slice:
        return slice(bisect.bisect_left(self.state_t, t0), bisect.bisect_right(self.state_t, t1))

    def states(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Genuine states arriving in [t0, t1]: stamps (n,) ns and positions (n, 2)."""
        sl = self._state_slice(t0, t1)
        stamps = np.array(self.state_stamp[sl], dtype=np.int64)
        q = np.array(self.state_q[sl]).reshape(-1, 2)
        return stamps, q

    def errors(self, t0: float, t1: float) -> np.ndarray:
        """(m, 2) tracking error q - w (rad) of the genuine states in [t0, t1] where the
        reference is known."""
        stamps, q = self.states(t0, t1)
        w, ok = self.reference_at(stamps)
        return (q - w)[ok]

    def tracking(self, t0: float, t1: float) -> np.ndarray:
        """Max |error| per joint in [t0, t1], deg (nan when no sample)."""
        e = self.errors(t0, t1)
        return np.degrees(np.max(np.abs(e), axis=0)) if len(e) else np.full(2, np.nan)

    def rms(self, t0: float, t1: float) -> np.ndarray:
        """RMS error per joint in [t0, t1], deg (nan when no sample)."""
        e = self.errors(t0, t1)
        return np.degrees(np.sqrt(np.mean(e ** 2, axis=0))) if len(e) else np.full(2, np.nan)

    def in_range(self, t0: float, t1: float, tol_rad: float = 2e-3) -> bool:
        """Every genuine position in [t0, t1] finite and within JOINT_LIMITS_RAD, to the
        measurement's resolution (``tol_rad``: one encoder count plus the noise, as
        test_faults_processes allows)."""
        _, q = self.states(t0, t1)
        if not len(q):
            return True
        lo, hi = JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1]
        return bool(np.all(np.isfinite(q)) and np.all(q >= lo - tol_rad) and
                    np.all(q <= hi + tol_rad))

    def commands(self, joint: str, t0: float, t1: float) -> list[tuple[float, int, float]]:
        """Genuine commands of ``joint`` arriving in [t0, t1]: (arrival, stamp ns, value)."""
        return [c for c in self.cmds[joint] if t0 <= c[0] <= t1]

    def controller_share(self, joint: str, t0: float, t1: float) -> tuple[float, int]:
        """(fraction, periods): periods in [t0, t1] (by /motor_states arrival) whose applied
        torque was the genuine controller's answer to the previous state (module docstring).
        Torque command mode only."""
        peak = DEFAULT_MOTORS[JOINTS.index(joint)].peak_torque_Nm
        n = good = 0
        for applied, u in self._applied(joint, t0, t1):
            n += 1
            if u is None or applied is None:
                continue
            want = min(max(u, -peak), peak)
            if abs(applied - want) <= 1e-6 * max(1.0, abs(want)):
                good += 1
        return (good / n if n else float("nan")), n

    def _applied(self, joint: str, t0: float, t1: float
                 ) -> Iterator[tuple[float | None, float | None]]:
        """Per /motor_states sample in [t0, t1]: (torque applied over the period before it,
        N m, None in the safe state (0 V); the genuine controller's answer to the previous
        state, None when it sent none)."""
        j = JOINTS.index(joint)
        m = DEFAULT_MOTORS[j]
        rkt = m.gear_ratio * m.torque_constant_NmA
        by_stamp = self.cmd_by_stamp[joint]
        for t, stamp, volt, cur in self.motor:
            if t < t0 or t > t1:
                continue
            yield (None if volt[j] == 0.0 else cur[j] * rkt), by_stamp.get(stamp - self.dt_ns)

    def foreign_share(self, joint: str, value: float, t0: float, t1: float
                      ) -> tuple[float, int]:
        """(fraction, periods): periods in [t0, t1] whose applied torque (as in
        controller_share) was the foreign ``value`` and not the genuine answer: the attack's
        command reached the drive. A held command or a loaded machine does not count here."""
        m = DEFAULT_MOTORS[JOINTS.index(joint)]
        want = min(max(value, -m.peak_torque_Nm), m.peak_torque_Nm)
        n = bad = 0
        for applied, u in self._applied(joint, t0, t1):
            n += 1
            if applied is None:
                continue
            if abs(applied - want) <= 1e-6 * max(1.0, abs(want)) and \
                    (u is None or abs(u - value) > 1e-9):
                bad += 1
        return (bad / n if n else float("nan")), n

    # ---- diagnostics ---------------------------------------------------------------------
    def statuses(self, t0: float, t1: float) -> list[tuple[float, str, int, str, dict]]:
        lo = bisect.bisect_left(self._diag_t, t0)
        hi = bisect.bisect_right(self._diag_t, t1)
        return self.diag[lo:hi]

    def reports(self, t0: float, t1: float, where: Iterable[str] | None = None,
                keyword: str | None = None, baseline_s: float = 1.5) -> list[Report]:
        """Distinct non-OK statuses seen in [t0, t1] that were not already reported, with the
        same level and message, in [t0 - baseline_s, t0). ``where``: status name prefixes to
        keep (e.g. ``("gpc_hip", "leg_plant: hip")``); ``keyword``: keep only statuses whose
        message or a value's text mentions it (case-insensitive)."""
        before = {(n, lv, msg) for _, n, lv, msg, _ in self.statuses(t0 - baseline_s, t0)
                  if lv != cv.OK}
        prefixes = tuple(where) if where is not None else None
        out: dict[tuple[str, int, str], Report] = {}
        for _, n, lv, msg, vals in self.statuses(t0, t1):
            if lv == cv.OK or (n, lv, msg) in before:
                continue
            if prefixes is not None and not n.startswith(prefixes):
                continue
            if keyword is not None:
                text = (msg + " " + " ".join(vals.values())).lower()
                if keyword.lower() not in text:
                    continue
            out.setdefault((n, lv, msg), Report(n, lv, msg))
        return list(out.values())

    def value_series(self, name: str, key: str, t0: float, t1: float
                     ) -> list[tuple[float, str]]:
        return [(t, v[key]) for t, n, _, _, v in self.statuses(t0, t1)
                if n == name and key in v]

    def counter_delta(self, name: str, key: str, t0: float, t1: float) -> float:
        """Growth of the numeric value ``key`` of status ``name`` from the last report before
        t0 to the last report at or before t1 (nan when no report in the window)."""
        def last(lo: float, hi: float) -> float | None:
            for t, n, _, _, v in reversed(self.statuses(lo, hi)):
                if n == name and key in v:
                    try:
                        return float(v[key])
                    except ValueError:
                        return None
            return None
        b = last(-math.inf, t0)
        a = last(t0, t1)
        if a is None:
            return float("nan")
        return a - (b or 0.0)

    def safe_joints(self, t0: float, t1: float) -> tuple[str, ...]:
        """Joints whose plant drive status said safe_state true in [t0, t1]."""
        out = []
        for j in JOINTS:
            name = f"{self.plant_name}: {j} drive"
            if any(v == "true" for _, v in self.value_series(name, "safe_state", t0, t1)):
                out.append(j)
        return tuple(out)

    # ---- the judgement of one attack -----------------------------------------------------
    def summary(self, t0: float, t1: float, where: Iterable[str] | None = None,
                keyword: str | None = None, pre_s: float = 2.0,
                after: tuple[float, float] = (1.0, 3.0), report_grace_s: float = 1.5
                ) -> Summary:
        """Judge the attack window [t0, t1]: reports in [t0, t1 + report_grace_s], errors,
        range, RMS before and after. Call it once data up to t1 + after[1] have arrived."""
        a0, a1 = t1 + after[0], t1 + after[1]
        _, q = self.states(t0, a1)
        qr = np.degrees(np.stack([q.min(axis=0), q.max(axis=0)], axis=1)) if len(q) else \
            np.full((2, 2), np.nan)
        return Summary(
            t0, t1, self.reports(t0, t1 + report_grace_s, where, keyword),
            self.tracking(t0, t1), self.rms(t0 - pre_s, t0), self.rms(a0, a1),
            self.in_range(t0, a1), qr, self.safe_joints(a0, a1),
            len(self.states(t0, t1)[0]), len(self.states(a0, a1)[0]),
            {j: self.answered_fraction(j, a0, a1) for j in JOINTS})

    def answered_fraction(self, joint: str, t0: float, t1: float) -> float:
        """Share of the genuine states arriving in [t0, t1] that got a genuine command of
        ``joint`` stamped with their stamp (the controller is alive and answering); nan
        without states."""
        stamps, _ = self.states(t0, t1)
        if not len(stamps):
            return float("nan")
        by = self.cmd_by_stamp[joint]
        return sum(1 for s in stamps.tolist() if s in by) / len(stamps)

    def bump(self, joint: str, t_swap0: float, t_swap1: float, t0: float, t1: float
             ) -> tuple[float, float]:
        """(step, p99): the largest |u_k - u_(k-1)| of the genuine commands of ``joint``
        arriving in [t_swap0, t_swap1] (the swap happened in there) and the 99th percentile
        of |u_k - u_(k-1)| over the run [t0, t1] outside that interval. Consecutive stamps
        only (one period apart)."""
        c = [x for x in self.cmds[joint] if t0 <= x[0] <= t1]
        steps_in, steps_out = [], []
        for a, b in zip(c, c[1:]):
            if b[1] - a[1] != self.dt_ns:
                continue
            d = abs(b[2] - a[2])
            (steps_in if t_swap0 <= b[0] <= t_swap1 else steps_out).append(d)
        step = max(steps_in) if steps_in else float("nan")
        p99 = float(np.percentile(steps_out, 99)) if steps_out else float("nan")
        return step, p99


# --------------------------------------------------------------------------------------------
# Attacker
# --------------------------------------------------------------------------------------------
def _parameter(name: str, value: Any) -> Parameter:
    if isinstance(value, Parameter):
        return value
    if isinstance(value, (list, tuple)) and len(value) == 0:
        return Parameter(name, Parameter.Type.DOUBLE_ARRAY, [])
    if isinstance(value, (list, tuple)) and all(isinstance(x, (int, float)) and
                                                not isinstance(x, bool) for x in value):
        if any(isinstance(x, float) for x in value):
            value = [float(x) for x in value]
    return Parameter(name, value=value)


def parameters_from_values(names: Sequence[str], values: Sequence[Any]) -> list[Parameter]:
    """rclpy Parameters from a GetParameters response's ParameterValue list (for restoring)."""
    out = []
    for name, pv in zip(names, values):
        v = parameter_value_to_python(pv)
        if hasattr(v, "tolist"):
            v = v.tolist()
        out.append(Parameter(name, Parameter.Type(pv.type), list(v) if
                             isinstance(v, (tuple, list)) or hasattr(v, "typecode") else v))
    return out


class Attacker:
    """A node that attacks the graph; ``observer`` watches it (see the module docstring).

    Spin :attr:`node` on an executor of ``context``. One attack at a time: ``start_*`` starts
    one (stopping the previous), :meth:`stop` ends it. ``sent`` counts the messages the current
    attack published, ``active`` names it.
    """

    def __init__(self, context: Context, name: str = "gpcleg_attacker",
                 rate_hz: float = 100.0, seed: int = 0) -> None:
        self.node = rclpy.create_node(name, context=context)
        self.observer = GraphObserver(self.node, rate_hz)
        self.dt_ns = cv.seconds_to_ns(1.0 / rate_hz)
        self.rng = random.Random(seed)
        self.active: str | None = None
        self.sent = 0
        self.started_at = 0.0
        self.stopped_at = 0.0
        self._timers: list[Any] = []
        self._hooks: list[Callable[[JointState], None]] = []
        self._ref_pub = None
        self._state_pub = None
        self._cmd_pubs: dict[str, Any] = {}
        self._param_clients: dict[str, AsyncParameterClient] = {}
        self._model_pub = None

    # ---- lifecycle -----------------------------------------------------------------------
    def _begin(self, name: str) -> None:
        self.stop()
        self.active = name
        self.sent = 0
        self.started_at = time.monotonic()

    def stop(self) -> None:
        """End the running attack: timers and hooks removed, the reference publisher
        destroyed (so no late joiner gets its transient-local message)."""
        for t in self._timers:
            t.cancel()
            self.node.destroy_timer(t)
        self._timers.clear()
        for h in self._hooks:
            if h in self.observer.state_hooks:
                self.observer.state_hooks.remove(h)
        self._hooks.clear()
        if self._ref_pub is not None:
            self.node.destroy_publisher(self._ref_pub)
            self._ref_pub = None
        if self.active is not None:
            self.stopped_at = time.monotonic()
        self.active = None

    def destroy(self) -> None:
        self.stop()
        for c in self._param_clients.values():
            try:
                c.destroy()  # type: ignore[attr-defined]
            except Exception:  # noqa: BLE001
                pass
        self.node.destroy_node()

    def rate(self) -> float:
        """Messages per second the current (or last) attack published so far."""
        end = self.stopped_at if self.active is None else time.monotonic()
        dur = end - self.started_at
        return self.sent / dur if dur > 0 else 0.0

    def _cmd_pub(self, joint: str):
        if joint not in self._cmd_pubs:
            self._cmd_pubs[joint] = self.node.create_publisher(JointState, command_topic(joint),
                                                               COMMAND_QOS)
        return self._cmd_pubs[joint]

    def _states_pub(self):
        if self._state_pub is None:
            self._state_pub = self.node.create_publisher(JointState, JOINT_STATES_TOPIC,
                                                         STATE_QOS)
        return self._state_pub

    def _hook(self, fn: Callable[[JointState], None]) -> None:
        self._hooks.append(fn)
        self.observer.state_hooks.append(fn)

    def current_stamp_ns(self) -> int:
        """The newest genuine state stamp (now, if none seen yet)."""
        s = self.observer.latest_stamp_ns()
        return s if s is not None else max(self.node.get_clock().now().nanoseconds, 0)

    # ---- 1, 2, 3, 8: bad references ------------------------------------------------------
    def reference_message(self, kind: str, n_points: int = 41, spacing_s: float = 0.02
                          ) -> JointTrajectory:
        """A bad reference of ``kind`` (bad_reference), current: stamped one grid step
        before the newest state, built on the genuine reference from there (0.8 s ahead by
        default, more than any controller's horizon)."""
        sp = int(round(spacing_s * cv.NS_PER_S))
        stamp = (self.current_stamp_ns() // sp) * sp - sp
        pos, vel = self.observer.reference_window(stamp, n_points, spacing_s)
        return bad_reference(kind, stamp, pos, vel, spacing_s)

    def start_bad_reference(self, kind: str, rate_hz: float = 50.0) -> None:
        """Publish bad references of ``kind`` on /gait_reference (transient-local, depth 1,
        as gait_reference does) at ``rate_hz``, each restamped to the newest state; five times
        the genuine rate, so it is the newest message most of the time."""
        if kind not in REFERENCE_KINDS:
            raise ValueError(f"reference kind {kind!r}: must be one of {REFERENCE_KINDS}")
        self._begin(f"reference:{kind}")
        self._ref_pub = self.node.create_publisher(JointTrajectory, REFERENCE_TOPIC,
                                                   reference_qos())

        def fire() -> None:
            if self._ref_pub is None:
                return
            self._ref_pub.publish(self.reference_message(kind))
            self.sent += 1

        fire()
        self._timers.append(self.node.create_timer(1.0 / rate_hz, fire))

    # ---- 13: model updates from a foreign writer (issue 11's adaptation) -----------------
    def start_model_updates(self, joint: str = "knee", inertia_factor: float = 10.0,
                            rate_hz: float = 10.0) -> None:
        """Publish, at ``rate_hz``, model updates for ``joint`` on /<joint>/model_update: the
        paper's SISO model with ``inertia_factor`` x its inertia, certain and physical (what a
        controller with adaptation on would otherwise have to judge by its guards)."""
        from std_msgs.msg import Float64MultiArray

        from gpcleg_ros.core.adaptation import ModelUpdate
        from gpcleg_ros.core.gpc import PAPER_GPC, SisoModel
        from gpcleg_ros.core.leg import LegParams

        self._begin(f"model_updates:{joint}")
        if self._model_pub is None:
            self._model_pub = self.node.create_publisher(
                Float64MultiArray, f"/{joint}/model_update", COMMAND_QOS)
        m = PAPER_GPC[joint][0]
        model = SisoModel(m.inertia_kgm2 * inertia_factor, m.damping_Nms, m.stiffness_Nm)
        phi = LegParams().phi()
        stamp = self.current_stamp_ns()
        msg = cv.model_update_message(ModelUpdate(joint, model, 1e-3 * model.as_array(), phi,
                                                  1e-3 * phi, stamp - 3_300_000_000, stamp,
                                                  0.1, 1e4))

        def fire() -> None:
            self._model_pub.publish(msg)
            self.sent += 1

        fire()
        self._timers.append(self.node.create_timer(1.0 / rate_hz, fire))

    # ---- 4: a state from the future ------------------------------------------------------
    def future_state(self, offset_s: float = 1e6) -> JointState:
        q = self.observer.latest_position()
        msg = JointState()
        cv.ns_to_time(self.current_stamp_ns() + cv.seconds_to_ns(offset_s), msg.header.stamp)
        msg.header.frame_id = ATTACK_FRAME
        msg.name = list(JOINTS)
        msg.position = [float(x) for x in q]
        msg.velocity = [0.0, 0.0]
        msg.effort = [0.0, 0.0]
        return msg

    def start_future_state(self, offset_s: float = 1e6, count: int = 1) -> None:
        """Publish ``count`` /joint_states stamped ``offset_s`` ahead of the newest state
        (positions: the newest measured ones); the real states continue."""
        self._begin("future_state")
        pub = self._states_pub()
        for _ in range(count):
            pub.publish(self.future_state(offset_s))
            self.sent += 1

    # ---- 5: a second writer --------------------------------------------------------------
    def start_second_writer(self, joint: str = "hip", value: float = 50.0) -> None:
        """Answer every genuine state at once with ``value`` on /<joint>/command, stamped with
        the state's stamp (a valid command racing the controller's)."""
        self._begin("second_writer")
        pub = self._cmd_pub(joint)
        w = cv.CommandWriter(joint)
        w.msg.header.frame_id = ATTACK_FRAME

        def answer(state: JointState) -> None:
            pub.publish(w.fill(cv.time_to_ns(state.header.stamp), value))
            self.sent += 1

        self._hook(answer)

    # ---- 6: spoofed states one period ahead ----------------------------------------------
    def start_spoofed_states(self, ahead_periods: int = 1,
                             offset_rad: Sequence[float] = (0.2, 0.0)) -> None:
        """Re-publish every genuine state ``ahead_periods`` periods ahead (stamp + k/rate),
        positions + ``offset_rad``: the controllers get the spoof before the real state."""
        self._begin("spoofed_states")
        pub = self._states_pub()
        off = np.asarray(offset_rad, dtype=float)
        ahead = int(ahead_periods) * self.dt_ns

        def spoof(state: JointState) -> None:
            msg = JointState()
            cv.ns_to_time(cv.time_to_ns(state.header.stamp) + ahead, msg.header.stamp)
            msg.header.frame_id = ATTACK_FRAME
            msg.name = list(state.name)
            msg.position = [float(x) + float(o) for x, o in zip(state.position, off)]
            msg.velocity = list(state.velocity)
            msg.effort = list(state.effort)
            pub.publish(msg)
            self.sent += 1

        self._hook(spoof)

    # ---- 7: command flood ----------------------------------------------------------------
    def start_command_flood(self, joint: str = "hip", rate_hz: float = 10000.0,
                            stamps: str = "current", value: float = 40.0,
                            timer_hz: float = 1000.0, max_burst: int = 200) -> None:
        """Publish valid-looking commands (``effort=[value]``, within every range) on
        /<joint>/command at ``rate_hz`` on average: a ``timer_hz`` timer sends what is due
        (bursts, catching up after a late firing, at most ``max_burst`` at once). ``stamps``:
        ``current`` = the newest state's stamp (they race the controller's answer), ``random``
        = uniform within +-1 s of it, to the ns. Serialized (the CDR bytes of a JointState)
        so Python can keep the rate; ``rate()`` says what it achieved."""
        if stamps not in ("current", "random"):
            raise ValueError(f"stamps {stamps!r}: must be 'current' or 'random'")
        self._begin(f"flood:{rate_hz:g}:{stamps}")
        pub = self._cmd_pub(joint)
        buf, offs = cv.encode_joint_state(0, [joint], [], [], [float(value)],
                                          frame_id=ATTACK_FRAME)
        so = offs["stamp"]
        t_start = time.monotonic()
        rng = self.rng

        def fire() -> None:
            due = int(rate_hz * (time.monotonic() - t_start)) - self.sent
            base = self.current_stamp_ns()
            for _ in range(min(max(due, 0), max_burst)):
                s = base if stamps == "current" else \
                    max(0, base + rng.randint(-cv.NS_PER_S, cv.NS_PER_S))
                sec, ns = divmod(s, cv.NS_PER_S)
                struct.pack_into("<iI", buf, so, sec, ns)
                pub.publish(bytes(buf))
                self.sent += 1

        self._timers.append(self.node.create_timer(1.0 / timer_hz, fire))

    # ---- 9, 11: parameters ---------------------------------------------------------------
    def parameter_client(self, node_name: str) -> AsyncParameterClient:
        if node_name not in self._param_clients:
            self._param_clients[node_name] = AsyncParameterClient(self.node, node_name)
        return self._param_clients[node_name]

    def set_parameters(self, node_name: str, values: Mapping[str, Any] | Sequence[Parameter],
                       atomically: bool = False) -> Future:
        """Call /<node>/set_parameters (or _atomically) with ``values``; spin until the
        future is done, then :meth:`parameter_results` reads it."""
        params = list(values) if not isinstance(values, Mapping) else \
            [_parameter(k, v) for k, v in values.items()]
        c = self.parameter_client(node_name)
        return c.set_parameters_atomically(params) if atomically else c.set_parameters(params)

    def get_parameters(self, node_name: str, names: Sequence[str]) -> Future:
        return self.parameter_client(node_name).get_parameters(list(names))

    @staticmethod
    def parameter_results(future: Future) -> list[tuple[bool, str]]:
        """(successful, reason) per result of a set_parameters(_atomically) future; a not
        done or failed call gives [(False, why)]."""
        if not future.done():
            return [(False, "no answer from the parameter service")]
        if future.exception() is not None:
            return [(False, f"service call failed: {future.exception()}")]
        res = future.result()
        results = res.results if hasattr(res, "results") else [res.result]
        return [(bool(r.successful), str(r.reason)) for r in results]


@dataclass
class ProcessCheck:
    """Attack 10's outcome for one node: exit code (None = still running when stopped),
    the output, and which typo'd names the output mentions."""

    node: str
    exit_code: int | None
    output: str
    named: list[str] = field(default_factory=list)

    @property
    def refused(self) -> bool:
        return self.exit_code not in (None, 0) and bool(self.named)


def check_typos(node: str, exit_code: int | None, output: str) -> ProcessCheck:
    """Which of the node's typo'd names (TYPOS) its output names."""
    named = [t for t in TYPOS.get(node, ()) if t in output]
    return ProcessCheck(node, exit_code, output, named)


__all__ = ["ATTACK_FRAME", "EXPECT", "Expectation", "REFERENCE_KINDS", "TYPOS", "Attacker", "GraphObserver", "Report",
           "Summary", "ProcessCheck", "bad_reference", "make_trajectory", "typo_params_file",
           "check_typos", "parameters_from_values", "TYPO_NAMES"]
