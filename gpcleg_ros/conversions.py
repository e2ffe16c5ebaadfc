"""The one module that converts ROS messages to and from numpy arrays.

Everything that touches a message field goes through here, so the validation rules live in
one place. Incoming messages are checked (joint names, array lengths, finite values, ranges,
well-formed stamps) and a bad one raises :class:`MessageError`, a ``ValueError`` whose text
names the field, its value and the rule it broke. Outgoing messages are preallocated once
(``make_*``) and refilled in place (``fill_*``) so the hot path does not allocate messages.

Serialized (CDR) messages, the per-step topics' raw form: hand-written in-place writers and
fast-path readers only where bench/bench_cdr.py shows the 1 kHz budget needs them, rclpy's
``serialize_message`` / ``deserialize_message`` for everything else (section "Serialized (CDR)
messages" below; the decisions and figures: docs/HANDWRITTEN.md).

Times are integer nanoseconds (``int``) everywhere: ``builtin_interfaces/Time`` and
``Duration`` convert exactly, so lockstep stamps match with ``==`` and reference grids line
up bit for bit.

Message layouts (see docs/ARCHITECTURE.md):

- ``/joint_states``: ``sensor_msgs/JointState``, names ``hip, knee``; position rad (model
  angles), velocity rad/s, effort N m.
- ``/motor_states``: ``sensor_msgs/JointState``, names ``hip, knee``; position = motor voltage
  V, velocity = motor current A, effort = joint torque delivered to the link N m.
- ``/<joint>/command``: ``sensor_msgs/JointState``, exactly one name (the joint), ``effort =
  [value]`` in N m (torque mode) or V (voltage mode), empty position and velocity;
  ``header.stamp`` = stamp of the state the command answers.
- ``/gait_reference``: ``trajectory_msgs/JointTrajectory``, joints ``hip, knee``; every point
  has positions (rad) and velocities (rad/s); ``time_from_start`` is relative to
  ``header.stamp``.
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

# The model update's schema lives with the rest of the adaptation, in the ROS-free core (the
# offline bag tools read it without rclpy); the core's GPC loads numba, so the rest of
# core.adaptation is imported where it is used.
from gpcleg_ros.core.adaptation_schema import MODEL_UPDATE_FIELDS, model_update_label

if TYPE_CHECKING:
    from gpcleg_ros.core.adaptation import ModelUpdate

NS_PER_S = 1_000_000_000
_MAX_UINT32 = 2**32 - 1
_MIN_INT32 = -(2**31)
_MAX_INT32 = 2**31 - 1

# Diagnostic levels as plain ints (DiagnosticStatus.level is a byte).
OK = 0
WARN = 1
ERROR = 2
STALE = 3
_LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN,
           ERROR: DiagnosticStatus.ERROR, STALE: DiagnosticStatus.STALE}
_LEVEL_BYTE = {k: bytes([k]) for k in _LEVELS}


class MessageError(ValueError):
    """A message broke a rule; the text names the field, its value and the rule."""


# --------------------------------------------------------------------------------------------
# Time
# --------------------------------------------------------------------------------------------
def seconds_to_ns(seconds: float) -> int:
    """Seconds (float) -> integer nanoseconds, rounded to the nearest ns."""
    if not math.isfinite(seconds):
        raise MessageError(f"time {seconds!r} s is not finite")
    return int(round(seconds * NS_PER_S))


def time_to_ns(stamp: Time, field: str = "header.stamp") -> int:
    """``builtin_interfaces/Time`` -> integer ns since the clock's epoch (exact)."""
    sec = stamp.sec
    nanosec = stamp.nanosec
    if nanosec >= NS_PER_S:
        raise MessageError(f"{field}.nanosec = {nanosec} must be < 1e9")
    if sec < 0:
        raise MessageError(f"{field}.sec = {sec} must be >= 0 (a time, not a duration)")
    return sec * NS_PER_S + nanosec


def ns_to_time(ns: int, out: Time | None = None) -> Time:
    """Integer ns -> ``builtin_interfaces/Time``; fills ``out`` in place when given."""
    ns = int(ns)
    if ns < 0:
        raise MessageError(f"time {ns} ns must be >= 0")
    sec, nanosec = divmod(ns, NS_PER_S)
    if sec > _MAX_INT32:
        raise MessageError(f"time {ns} ns overflows Time.sec (int32)")
    msg = Time() if out is None else out
    msg.sec = sec
    msg.nanosec = nanosec
    return msg


def duration_to_ns(duration: Duration, field: str = "time_from_start") -> int:
    """``builtin_interfaces/Duration`` -> integer ns (may be negative, exact)."""
    nanosec = duration.nanosec
    if nanosec >= NS_PER_S:
        raise MessageError(f"{field}.nanosec = {nanosec} must be < 1e9")
    return duration.sec * NS_PER_S + nanosec


def ns_to_duration(ns: int, out: Duration | None = None) -> Duration:
    """Integer ns -> ``builtin_interfaces/Duration`` (floor division keeps nanosec >= 0)."""
    ns = int(ns)
    sec, nanosec = divmod(ns, NS_PER_S)
    if not _MIN_INT32 <= sec <= _MAX_INT32:
        raise MessageError(f"duration {ns} ns overflows Duration.sec (int32)")
    msg = Duration() if out is None else out
    msg.sec = sec
    msg.nanosec = nanosec
    return msg


def make_clock() -> Clock:
    """A preallocated ``rosgraph_msgs/Clock``."""
    return Clock()


def fill_clock(msg: Clock, stamp_ns: int) -> Clock:
    """Set the clock message to ``stamp_ns`` in place."""
    ns_to_time(stamp_ns, msg.clock)
    return msg


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------
def _check_finite(values: Sequence[float], field: str) -> None:
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise MessageError(f"{field}[{i}] = {v!r} is not finite (NaN and Inf are refused)")


def _check_length(values: Sequence[float], n: int, field: str) -> None:
    if len(values) != n:
        raise MessageError(f"{field} has length {len(values)}, expected {n}")


# --------------------------------------------------------------------------------------------
# JointState: /joint_states and /motor_states
# --------------------------------------------------------------------------------------------
class JointStateWriter:
    """A preallocated JointState for a fixed set of joints, refilled in place.

    ``position``, ``velocity`` and ``effort`` are numpy views on the message's own arrays, so
    writing ``writer.position[:] = q`` updates the message without any allocation.
    """

    def __init__(self, names: Sequence[str], frame_id: str = "") -> None:
        n = len(names)
        self.msg = JointState()
        self.msg.header.frame_id = frame_id
        self.msg.name = [str(x) for x in names]
        self.msg.position = array.array("d", bytes(8 * n))
        self.msg.velocity = array.array("d", bytes(8 * n))
        self.msg.effort = array.array("d", bytes(8 * n))
        # Views share memory with the array.array objects inside the message.
        self.position = np.frombuffer(self.msg.position, dtype=np.float64)
        self.velocity = np.frombuffer(self.msg.velocity, dtype=np.float64)
        self.effort = np.frombuffer(self.msg.effort, dtype=np.float64)

    def fill(self, stamp_ns: int, position: np.ndarray, velocity: np.ndarray,
             effort: np.ndarray) -> JointState:
        """Write stamp (ns) and the three arrays; returns the (same) message."""
        ns_to_time(stamp_ns, self.msg.header.stamp)
        self.position[:] = position
        self.velocity[:] = velocity
        self.effort[:] = effort
        return self.msg


@dataclass
class JointStateSample:
    """One decoded JointState: stamp (ns) and arrays in the reader's joint order."""

    stamp_ns: int
    position: np.ndarray  # (n,) rad
    velocity: np.ndarray  # (n,) rad/s
    effort: np.ndarray    # (n,) N m; zeros when the message carries no effort and it is optional


class JointStateReader:
    """Decodes and validates JointState messages into preallocated arrays.

    The message may list the joints in any order (ROS allows it) and may carry extra joints;
    the reader picks the expected ``joints`` in their order. Position and velocity are
    required, effort is required unless ``require_effort`` is False (then it may be empty).
    The arrays in the returned sample are reused by the next ``read``: copy them to keep them.
    """

    def __init__(self, joints: Sequence[str], require_effort: bool = True,
                 field: str = "JointState") -> None:
        self.joints = tuple(str(j) for j in joints)
        self.require_effort = require_effort
        self.field = field
        n = len(self.joints)
        self._sample = JointStateSample(0, np.zeros(n), np.zeros(n), np.zeros(n))
        self._names_cache: list[str] | None = None
        self._index: list[int] = []

    def _index_for(self, names: list[str]) -> list[int]:
        # Names rarely change between messages: cache the mapping for the last name list.
        if names == self._names_cache:
            return self._index
        index = []
        for j in self.joints:
            try:
                index.append(names.index(j))
            except ValueError:
                raise MessageError(
                    f"{self.field}.name = {names!r} lacks joint {j!r} "
                    f"(expected the joints {list(self.joints)!r})") from None
        if len(set(names)) != len(names):
            raise MessageError(f"{self.field}.name = {names!r} has duplicate joint names")
        self._names_cache = list(names)
        self._index = index
        return index

    def read(self, msg: JointState) -> JointStateSample:
        """Validate ``msg`` and return its stamp and arrays; raises MessageError."""
        f = self.field
        names = msg.name
        n = len(names)
        index = self._index_for(names)
        pos, vel, eff = msg.position, msg.velocity, msg.effort
        _check_length(pos, n, f"{f}.position")
        _check_length(vel, n, f"{f}.velocity")
        if self.require_effort or len(eff) != 0:
            _check_length(eff, n, f"{f}.effort")
            has_effort = True
        else:
            has_effort = False
        s = self._sample
        s.stamp_ns = time_to_ns(msg.header.stamp, f"{f}.header.stamp")
        for k, i in enumerate(index):
            p = pos[i]
            v = vel[i]
            if not math.isfinite(p):
                raise MessageError(f"{f}.position[{i}] ({names[i]}) = {p!r} is not finite")
            if not math.isfinite(v):
                raise MessageError(f"{f}.velocity[{i}] ({names[i]}) = {v!r} is not finite")
            s.position[k] = p
            s.velocity[k] = v
            if has_effort:
                e = eff[i]
                if not math.isfinite(e):
                    raise MessageError(f"{f}.effort[{i}] ({names[i]}) = {e!r} is not finite")
                s.effort[k] = e
            else:
                s.effort[k] = 0.0
        return s


def joint_state_to_arrays(msg: JointState, joints: Sequence[str]
                          ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Convenience form of JointStateReader: (stamp_ns, position, velocity, effort) copies."""
    s = JointStateReader(joints).read(msg)
    return s.stamp_ns, s.position.copy(), s.velocity.copy(), s.effort.copy()


def arrays_to_joint_state(stamp_ns: int, names: Sequence[str], position: np.ndarray,
                          velocity: np.ndarray, effort: np.ndarray) -> JointState:
    """Build a new JointState (not for the hot path: use JointStateWriter there)."""
    n = len(names)
    for arr, field in ((position, "position"), (velocity, "velocity"), (effort, "effort")):
        a = np.asarray(arr, dtype=float).reshape(-1)
        _check_length(a, n, f"JointState.{field}")
    w = JointStateWriter(names)
    return w.fill(stamp_ns, position, velocity, effort)


# --------------------------------------------------------------------------------------------
# Per-joint command: /<joint>/command
# --------------------------------------------------------------------------------------------
class CommandWriter:
    """A preallocated one-joint command JointState (effort = [value])."""

    def __init__(self, joint: str) -> None:
        self.msg = JointState()
        self.msg.name = [str(joint)]
        self.msg.effort = array.array("d", [0.0])
        self._effort = self.msg.effort

    def fill(self, stamp_ns: int, value: float) -> JointState:
        """Set stamp (ns, the answered state's stamp) and the command value (N m or V)."""
        ns_to_time(stamp_ns, self.msg.header.stamp)
        self._effort[0] = float(value)
        return self.msg


@dataclass(frozen=True)
class Command:
    """A validated command: the stamp of the state it answers (ns) and its value."""

    stamp_ns: int
    value: float


def read_command(msg: JointState, joint: str, max_abs: float = math.inf,
                 unit: str = "") -> Command:
    """Validate a one-joint command and return it; raises MessageError naming the field.

    Rules: ``name == [joint]``; ``effort`` has exactly one finite value with
    ``|value| <= max_abs``; position and velocity are empty (this interface only takes an
    effort command); the stamp is a well-formed Time.
    """
    names = msg.name
    if len(names) != 1 or names[0] != joint:
        raise MessageError(f"command.name = {list(names)!r} must be [{joint!r}]")
    eff = msg.effort
    if len(eff) != 1:
        raise MessageError(f"command.effort has length {len(eff)}, expected 1 "
                           f"(values {list(eff)!r})")
    if len(msg.position) != 0:
        raise MessageError(f"command.position has length {len(msg.position)}, expected 0 "
                           "(the command is the effort field)")
    if len(msg.velocity) != 0:
        raise MessageError(f"command.velocity has length {len(msg.velocity)}, expected 0 "
                           "(the command is the effort field)")
    value = eff[0]
    if not math.isfinite(value):
        raise MessageError(f"command.effort[0] = {value!r} is not finite "
                           "(NaN and Inf are refused)")
    if abs(value) > max_abs:
        unit_text = f" {unit}" if unit else ""
        raise MessageError(f"command.effort[0] = {value!r} is out of range: |value| must be "
                           f"<= {max_abs:g}{unit_text}")
    return Command(time_to_ns(msg.header.stamp, "command.header.stamp"), value)


# --------------------------------------------------------------------------------------------
# Reference trajectory: /gait_reference
# --------------------------------------------------------------------------------------------
class TrajectoryWriter:
    """A preallocated JointTrajectory with a fixed number of points, refilled in place."""

    def __init__(self, joints: Sequence[str], n_points: int, frame_id: str = "") -> None:
        if n_points < 2:
            raise MessageError(f"n_points = {n_points} must be >= 2 for interpolation")
        self.joints = tuple(str(j) for j in joints)
        nj = len(self.joints)
        self.msg = JointTrajectory()
        self.msg.header.frame_id = frame_id
        self.msg.joint_names = list(self.joints)
        points = []
        self._pos: list[np.ndarray] = []
        self._vel: list[np.ndarray] = []
        for _ in range(n_points):
            pt = JointTrajectoryPoint()
            pt.positions = array.array("d", bytes(8 * nj))
            pt.velocities = array.array("d", bytes(8 * nj))
            self._pos.append(np.frombuffer(pt.positions, dtype=np.float64))
            self._vel.append(np.frombuffer(pt.velocities, dtype=np.float64))
            points.append(pt)
        self.msg.points = points
        self._points = points
        self.n_points = n_points

    def fill(self, stamp_ns: int, time_from_start_ns: Sequence[int], positions: np.ndarray,
             velocities: np.ndarray) -> JointTrajectory:
        """Stamp (ns), point offsets from the stamp (ns, ints), positions/velocities (n, nj)."""
        if len(time_from_start_ns) != self.n_points:
            raise MessageError(f"time_from_start has {len(time_from_start_ns)} entries, "
                               f"expected {self.n_points}")
        ns_to_time(stamp_ns, self.msg.header.stamp)
        for i, pt in enumerate(self._points):
            ns_to_duration(time_from_start_ns[i], pt.time_from_start)
            self._pos[i][:] = positions[i]
            self._vel[i][:] = velocities[i]
        return self.msg


@dataclass(frozen=True)
class ReferenceSegment:
    """A decoded reference: absolute point times (ns) and samples in the reader's joint order."""

    stamp_ns: int
    times_ns: np.ndarray     # (n,) int64, absolute = stamp + time_from_start, strictly increasing
    positions: np.ndarray    # (n, nj) rad
    velocities: np.ndarray   # (n, nj) rad/s

    @property
    def start_ns(self) -> int:
        return int(self.times_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.times_ns[-1])

    def covers(self, t0_ns: int, t1_ns: int) -> bool:
        """True when the points span [t0_ns, t1_ns] (interpolation needs no extrapolation)."""
        return int(self.times_ns[0]) <= t0_ns and t1_ns <= int(self.times_ns[-1])


def read_trajectory(msg: JointTrajectory, joints: Sequence[str], exact: bool = False
                    ) -> ReferenceSegment:
    """Validate a reference JointTrajectory and return it as arrays; raises MessageError.

    Rules: ``joint_names`` contains every expected joint once (any order); at least 2 points;
    each point has one finite position and velocity per joint name; ``time_from_start`` is
    strictly increasing; the stamp is a well-formed Time.
    """
    names = list(msg.joint_names)
    if exact and names != list(joints):
        # A controller takes only its own layout: swapped or extra names are someone
        # else's reference (or a mistake), never silently re-ordered.
        raise MessageError(f"trajectory.joint_names = {names!r} must be exactly "
                           f"{list(joints)!r}")
    if len(set(names)) != len(names):
        raise MessageError(f"trajectory.joint_names = {names!r} has duplicates")
    index = []
    for j in joints:
        if j not in names:
            raise MessageError(f"trajectory.joint_names = {names!r} lacks joint {j!r}")
        index.append(names.index(j))
    points = msg.points
    n = len(points)
    if n < 2:
        raise MessageError(f"trajectory.points has {n} points, expected >= 2")
    nn = len(names)
    stamp_ns = time_to_ns(msg.header.stamp, "trajectory.header.stamp")
    times = np.empty(n, dtype=np.int64)
    pos = np.empty((n, len(index)))
    vel = np.empty((n, len(index)))
    for k, pt in enumerate(points):
        p, v = pt.positions, pt.velocities
        if len(p) != nn:
            raise MessageError(f"trajectory.points[{k}].positions has length {len(p)}, "
                               f"expected {nn}")
        if len(v) != nn:
            raise MessageError(f"trajectory.points[{k}].velocities has length {len(v)}, "
                               f"expected {nn} (Hermite interpolation needs velocities)")
        _check_finite(p, f"trajectory.points[{k}].positions")
        _check_finite(v, f"trajectory.points[{k}].velocities")
        times[k] = stamp_ns + duration_to_ns(pt.time_from_start,
                                             f"trajectory.points[{k}].time_from_start")
        for c, i in enumerate(index):
            pos[k, c] = p[i]
            vel[k, c] = v[i]
    steps = np.diff(times)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0)) + 1
        raise MessageError(f"trajectory.points[{k}].time_from_start = "
                           f"{(times[k] - stamp_ns) / NS_PER_S:.9g} s must be greater than the "
                           f"previous point's {(times[k - 1] - stamp_ns) / NS_PER_S:.9g} s")
    return ReferenceSegment(stamp_ns, times, pos, vel)


# --------------------------------------------------------------------------------------------
# Serialized (CDR) messages: hand-written fast paths, rclpy for everything else
# --------------------------------------------------------------------------------------------
# Building and parsing rclpy message objects costs more than everything else on the hot path,
# so the plant and the controllers publish preallocated serialized messages and subscribe with
# raw=True. The wire format is standard ROS 2 CDR, little endian (encapsulation 00 01 00 00), so
# recorders and other nodes see ordinary messages. Hand-written here is only what
# bench/bench_cdr.py shows the 1 kHz period needs (figures in bench/results/cdr.txt, the
# decisions in docs/HANDWRITTEN.md); test/nodes/test_conversions_fuzz.py checks each one byte for
# byte against rclpy.serialization and rosbags:
#   - the in-place writers (RawJointStateWriter, RawCommandWriter, RawTrajectoryWriter) and the
#     layout they patch (_CdrWriter: encode_joint_state, encode_trajectory): a 2-joint state
#     3 us against 12 us to fill a message and serialize_message it, a command 1 against 9;
#   - the readers' fast paths for the writers' own layout (_Template: RawJointStateReader,
#     read_command_raw; strided views: read_trajectory_raw): 3 / 1.6 / 90-100 us against
#     21 / 18 / 390-670 us for deserialize_message and the message validation.
# Anything else -- another layout, or anything malformed -- is read by
# rclpy.serialization.deserialize_message and validated as a message object (JointStateReader,
# read_command, read_trajectory), so the serialized and the message paths accept the same
# messages and refuse them with the same text by construction. /clock (lockstep only: no
# deadline) goes through rclpy both ways.
# Layout of sensor_msgs/JointState (offsets from the end of the 4-byte encapsulation header,
# each primitive aligned to its size, a double array aligned to 8 only if not empty):
#   int32 stamp.sec, uint32 stamp.nanosec, string frame_id (uint32 length incl. NUL, bytes),
#   sequence<string> name (uint32 count, then per string: align 4, uint32 length, bytes),
#   sequence<double> position, velocity, effort (align 4, uint32 count, [align 8, doubles]).

CDR_LE_HEADER = b"\x00\x01\x00\x00"
_MAX_SEQUENCE = 1 << 16  # the fast paths leave absurd counts to the library


class _Stamp:
    """(sec, nanosec) of a decoded Time or Duration."""

    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int, nanosec: int) -> None:
        self.sec = sec
        self.nanosec = nanosec


class _Header:
    __slots__ = ("stamp", "frame_id")

    def __init__(self, stamp: _Stamp, frame_id: str) -> None:
        self.stamp = stamp
        self.frame_id = frame_id


def _pad(off: int, align: int) -> int:
    """Offset ``off`` (absolute, the CDR origin is byte 4) rounded up to ``align``."""
    rel = off - 4
    return off + (-rel % align)


def _deserialize(buf: bytes, cls: type, what: str) -> object:
    """``rclpy.serialization.deserialize_message``; MessageError when it refuses the data."""
    data = buf if isinstance(buf, bytes) else bytes(buf)   # rclpy takes bytes only
    try:
        return deserialize_message(data, cls)
    except (RuntimeError, ValueError) as exc:   # rclpy's RMWError is a RuntimeError
        reason = str(exc).split(", at ")[0]     # not the C++ source location
        raise MessageError(f"{what}: serialized data ({len(data)} bytes, starting "
                           f"{data[:4].hex()}) is not a valid CDR {what} ({reason})") from None


def decode_joint_state(buf: bytes) -> JointState:
    """A serialized sensor_msgs/JointState of any layout as a message (rclpy's deserializer:
    the general path, off the fast path's template); MessageError when malformed."""
    return _deserialize(buf, JointState, "JointState")  # type: ignore[return-value]


class _CdrWriter:
    """Little-endian CDR serialization with zeroed padding: the writers' templates, built once
    per writer (so not timed per message); byte for byte what rosbags writes."""

    def __init__(self) -> None:
        self.out = bytearray(CDR_LE_HEADER)
        self.padding: list[tuple[int, int]] = []   # (start, end) of every alignment gap

    def pad(self, align: int) -> None:
        start = len(self.out)
        end = _pad(start, align)
        if end > start:
            self.padding.append((start, end))
            self.out.extend(bytes(end - start))

    def uint32(self, n: int) -> None:
        self.pad(4)
        self.out.extend(struct.pack("<I", n))

    def sec_nanosec(self, sec: int, nanosec: int) -> None:
        self.pad(4)
        self.out.extend(struct.pack("<iI", sec, nanosec))

    def string(self, text: str) -> None:
        self.pad(4)
        self.out.extend(_cdr_string(text))

    def doubles(self, values: Sequence[float]) -> int | None:
        """A sequence<double>; returns the offset of its first double (None when empty)."""
        vals = [float(v) for v in values]
        self.uint32(len(vals))
        if not vals:
            return None
        self.pad(8)
        first = len(self.out)
        self.out.extend(struct.pack(f"<{len(vals)}d", *vals))
        return first

    def header(self, stamp_ns: int, frame_id: str, names: Sequence[str]) -> None:
        """std_msgs/Header then a sequence<string> of names (JointState, JointTrajectory)."""
        t = ns_to_time(stamp_ns)
        self.sec_nanosec(t.sec, t.nanosec)
        self.string(frame_id)
        self.uint32(len(names))
        for n in names:
            self.string(str(n))


def _joint_state_layout(stamp_ns: int, names: Sequence[str], position: Sequence[float],
                        velocity: Sequence[float], effort: Sequence[float],
                        frame_id: str) -> tuple[_CdrWriter, dict[str, int]]:
    w = _CdrWriter()
    offsets: dict[str, int] = {"stamp": len(w.out)}
    w.header(stamp_ns, frame_id, names)
    for key, values in (("position", position), ("velocity", velocity), ("effort", effort)):
        first = w.doubles(values)
        if first is not None:
            offsets[key] = first
    return w, offsets


def encode_joint_state(stamp_ns: int, names: Sequence[str], position: Sequence[float],
                       velocity: Sequence[float], effort: Sequence[float],
                       frame_id: str = "") -> tuple[bytearray, dict[str, int]]:
    """Serialize a JointState (zeroed padding, exact length) and return it with the byte
    offsets of ``stamp`` and of the first double of each non-empty array."""
    w, offsets = _joint_state_layout(stamp_ns, names, position, velocity, effort, frame_id)
    return w.out, offsets


class RawJointStateWriter:
    """A preallocated serialized JointState (fixed names), refilled in place.

    ``position``/``velocity``/``effort`` are writable numpy views on the buffer; ``fill`` writes
    stamp and values and returns the bytes to hand to ``Publisher.publish``.
    """

    def __init__(self, names: Sequence[str],
                 fields: Sequence[str] = ("position", "velocity", "effort"),
                 frame_id: str = "") -> None:
        n = len(names)
        zeros = [0.0] * n
        arrays = {f: (zeros if f in fields else []) for f in ("position", "velocity", "effort")}
        self.buf, off = encode_joint_state(0, names, arrays["position"], arrays["velocity"],
                                           arrays["effort"], frame_id)
        self._stamp_off = off["stamp"]
        empty = np.zeros(0)
        self.position = np.frombuffer(self.buf, "<f8", n, off["position"]) \
            if "position" in off else empty
        self.velocity = np.frombuffer(self.buf, "<f8", n, off["velocity"]) \
            if "velocity" in off else empty
        self.effort = np.frombuffer(self.buf, "<f8", n, off["effort"]) \
            if "effort" in off else empty
        self.data = bytes(self.buf)

    def stamp(self, stamp_ns: int) -> None:
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        if stamp_ns < 0 or sec > _MAX_INT32:
            raise MessageError(f"time {stamp_ns} ns is not a valid stamp")
        struct.pack_into("<iI", self.buf, self._stamp_off, sec, nanosec)

    def fill(self, stamp_ns: int, position: np.ndarray, velocity: np.ndarray,
             effort: np.ndarray) -> bytes:
        """Write stamp (ns) and the arrays; returns the serialized message."""
        self.stamp(stamp_ns)
        self.position[:] = position
        self.velocity[:] = velocity
        self.effort[:] = effort
        self.data = bytes(self.buf)
        return self.data


class RawCommandWriter:
    """A preallocated serialized one-joint command (name [joint], effort [value])."""

    def __init__(self, joint: str) -> None:
        self._w = RawJointStateWriter([joint], fields=("effort",))
        self._eff = self._w.effort
        self.data = self._w.data

    def fill(self, stamp_ns: int, value: float) -> bytes:
        self._w.stamp(stamp_ns)
        self._eff[0] = value
        self.data = bytes(self._w.buf)
        return self.data


# Fast path. The plant and the controllers publish with the writers above, so on the per-step
# topics every message has one layout: that of the writer's template (empty frame_id, the
# expected names, fixed array lengths); only the stamp and the doubles change. A message whose
# bytes outside those fields equal the template's is read with one struct call; its stamp and
# values are then checked with the same rules as the message path. Alignment padding is not
# compared: CDR leaves its value undefined, every deserializer skips it, and Fast-CDR leaves it
# uninitialised, so a node that publishes message objects (the identifier) sends arbitrary
# bytes there and still takes the fast path. Anything else -- another layout, a bad stamp, a
# non-finite or out-of-range value -- goes to rclpy's deserializer and the message-object
# validation, which accepts or refuses it with the message path's text.
class _Template:
    """The fixed bytes of one writer layout and where its stamp and doubles sit."""

    __slots__ = ("length", "fixed", "values")

    def __init__(self, names: Sequence[str], counts: tuple[int, int, int]) -> None:
        w, off = _joint_state_layout(0, names, *([0.0] * c for c in counts), "")
        data = bytes(w.out)
        self.length = len(data)
        # free[i]: byte i is not compared -- the encapsulation and the stamp (checked apart),
        # the alignment gaps and the doubles.
        free = bytearray(len(data))
        free[:12] = b"\x01" * 12
        for a, b_ in w.padding:
            free[a:b_] = b"\x01" * (b_ - a)
        fmt = "<"
        first = None
        pos = 0
        for key, c in zip(("position", "velocity", "effort"), counts):
            if c:
                o = off[key]
                free[o:o + 8 * c] = b"\x01" * (8 * c)
                if first is None:
                    first = o
                else:
                    fmt += f"{o - pos}x"
                fmt += f"{c}d"
                pos = o + 8 * c
        spans = []        # (start, end, bytes) of every range that must match the template
        i = 0
        while i < len(data):
            if free[i]:
                i += 1
                continue
            j = i
            while j < len(data) and not free[j]:
                j += 1
            spans.append((i, j, data[i:j]))
            i = j
        self.fixed = tuple(spans)
        self.values = (first, struct.Struct(fmt)) if first is not None else None

    def match(self, buf: bytes) -> bool:
        if len(buf) != self.length or buf[0] != 0 or buf[1] != 1:
            return False
        for a, b_, fixed in self.fixed:
            if buf[a:b_] != fixed:
                return False
        return True


_STAMP = struct.Struct("<iI")
_U32 = struct.Struct("<I")


class FixedLayoutReader:
    """Unpacks serialized JointStates written in one fixed layout (the writers above: these
    ``names`` in this order, (n_position, n_velocity, n_effort) values, empty frame_id), for
    reading bags of the per-step topics without a deserializer.

    :meth:`unpack` returns (stamp ns, the doubles in field order), or None for any other
    layout (then deserialize the message). Values are not checked: a bag holds what was sent.
    """

    def __init__(self, names: Sequence[str], counts: tuple[int, int, int]) -> None:
        self._t = _Template(names, counts)

    def unpack(self, buf: bytes) -> tuple[int, tuple[float, ...]] | None:
        t = self._t
        if not t.match(buf) or t.values is None:
            return None
        sec, nanosec = _STAMP.unpack_from(buf, 4)
        first, values = t.values
        return sec * NS_PER_S + nanosec, values.unpack_from(buf, first)


class RawJointStateReader(JointStateReader):
    """JointStateReader for serialized messages (``raw=True`` subscriptions)."""

    def __init__(self, joints: Sequence[str], require_effort: bool = True,
                 field: str = "JointState") -> None:
        super().__init__(joints, require_effort, field)
        n = len(self.joints)
        self._tmpl = _Template(self.joints, (n, n, n))

    def read(self, msg: bytes) -> JointStateSample:  # type: ignore[override]
        t = self._tmpl
        if t.match(msg):
            sec, nanosec = _STAMP.unpack_from(msg, 4)
            first, values = t.values
            v = values.unpack_from(msg, first)
            if sec >= 0 and nanosec < NS_PER_S and math.isfinite(sum(v)):
                s = self._sample
                s.stamp_ns = sec * NS_PER_S + nanosec
                n = len(self.joints)
                s.position[:] = v[:n]
                s.velocity[:] = v[n:2 * n]
                s.effort[:] = v[2 * n:]
                return s
        return super().read(decode_joint_state(msg))


_COMMAND_TEMPLATES: dict[str, _Template] = {}


def read_command_raw(buf: bytes, joint: str, max_abs: float = math.inf,
                     unit: str = "") -> Command:
    """read_command for a serialized command (same rules, same messages)."""
    t = _COMMAND_TEMPLATES.get(joint)
    if t is None:
        t = _COMMAND_TEMPLATES[joint] = _Template([joint], (0, 0, 1))
    if t.match(buf):
        sec, nanosec = _STAMP.unpack_from(buf, 4)
        first, values = t.values
        (value,) = values.unpack_from(buf, first)
        if sec >= 0 and nanosec < NS_PER_S and math.isfinite(value) and abs(value) <= max_abs:
            return Command(sec * NS_PER_S + nanosec, value)
    return read_command(decode_joint_state(buf), joint, max_abs, unit)


# /clock: the plant writes one per step in lockstep and paced mode, and gait_reference reads
# each one. Through rclpy that cost ~7 us more to write and ~10 us more to read than these
# struct calls (bench_cdr; 6-7 % of a 1 kHz lockstep step), so the 12-byte little-endian form
# is handled here and anything else (another encoding, a malformed or invalid message) goes
# to rclpy's deserializer, whose result or refusal is the reference (fuzzed against it).
_CLOCK_SIZE = len(CDR_LE_HEADER) + _STAMP.size


def decode_clock(buf: bytes) -> int:
    """Serialized rosgraph_msgs/Clock -> integer ns; MessageError when malformed or not a
    valid time."""
    if len(buf) == _CLOCK_SIZE and buf[0] == 0 and buf[1] == 1:
        sec, nanosec = _STAMP.unpack_from(buf, 4)
        if sec >= 0 and nanosec < NS_PER_S:
            return sec * NS_PER_S + nanosec
    msg: Clock = _deserialize(buf, Clock, "Clock")  # type: ignore[assignment]
    return time_to_ns(msg.clock, "clock")


class RawClockWriter:
    """A preallocated serialized rosgraph_msgs/Clock (CDR little endian, 12 bytes: exactly
    what rclpy's serialize_message writes, tested)."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER + bytes(_STAMP.size))
        self.data = bytes(self.buf)

    def fill(self, stamp_ns: int) -> bytes:
        """Set the stamp (ns, MessageError when it is not a valid Time); the bytes to publish."""
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        if stamp_ns < 0 or sec > _MAX_INT32:
            ns_to_time(stamp_ns)  # raises the MessageError naming the rule
        _STAMP.pack_into(self.buf, 4, sec, nanosec)
        self.data = bytes(self.buf)
        return self.data


# Serialized trajectory_msgs/JointTrajectory (the reference, 2-10 messages/s). As rclpy
# objects a 33 / 53-point reference costs ~150 / 235 us to publish and ~390 / 670 us per
# subscriber to deserialize and read (bench_cdr), in one go: in one process (``composed``) at
# 1 kHz that blocked the executor for about a millisecond every 100 ms, a missed step each
# time. Written in place and read through strided views it costs ~8 and ~95 us.
# Layout after the header
# (int32 sec, uint32 nanosec, string frame_id): sequence<string> joint_names; uint32 point
# count; per point sequence<double> positions, velocities, accelerations, effort (align 4,
# uint32 count, [align 8, doubles]), then time_from_start (int32 sec, uint32 nanosec). With
# positions and velocities of 2 joints, a point that starts 8-aligned is 64 bytes and the next
# starts 8-aligned again; one that starts at 4 mod 8 is 60 bytes. So every point after the
# first has one layout at a constant stride when all have the same counts, and numpy reads
# them (and the first, by its own offsets) with strided views.
def _read_string(buf: bytes, off: int, what: str) -> tuple[str, int]:
    """The CDR string at ``off`` (aligned first) and the offset after it. Strict: a string the
    libraries read differently -- no terminating NUL (rclpy keeps the last byte, rosbags
    refuses), an inner NUL (rclpy cuts there), not UTF-8 (rclpy replaces) -- raises, and the
    caller leaves the message to rclpy."""
    off = _pad(off, 4)
    (length,) = struct.unpack_from("<I", buf, off)
    off += 4
    if length > len(buf) - off:
        raise MessageError(f"JointTrajectory: {what} runs past the end of the data")
    raw = bytes(buf[off:off + length])
    if not raw or raw[-1] != 0 or b"\x00" in raw[:-1]:
        raise MessageError(f"JointTrajectory: {what} is not one NUL-terminated string")
    return raw[:-1].decode("utf-8"), off + length


def _trajectory_head(buf: bytes) -> tuple[_Header, list[str], int, int]:
    """Header, joint names, point count and the offset of the first point."""
    if len(buf) < 4 or buf[0] != 0 or buf[1] != 1:
        raise MessageError(f"JointTrajectory: serialized data starts {bytes(buf[:4]).hex()}, "
                           "expected CDR little endian (00 01 ...)")
    sec, nanosec = struct.unpack_from("<iI", buf, 4)
    frame_id, off = _read_string(buf, 12, "frame_id")
    off = _pad(off, 4)
    (count,) = struct.unpack_from("<I", buf, off)
    off += 4
    if count > _MAX_SEQUENCE:
        raise MessageError(f"JointTrajectory.joint_names has {count} entries, too many")
    names = []
    for _ in range(count):
        name, off = _read_string(buf, off, "a joint name")
        names.append(name)
    off = _pad(off, 4)
    (n_points,) = struct.unpack_from("<I", buf, off)
    if n_points > _MAX_SEQUENCE:
        raise MessageError(f"JointTrajectory.points has {n_points} entries, too many")
    return _Header(_Stamp(sec, nanosec), frame_id), names, n_points, off + 4


def _trajectory_point(buf: bytes, off: int) -> tuple[list[tuple[float, ...]], _Stamp, int,
                                                     list[int]]:
    """One point at ``off``: its four arrays, time_from_start, the end offset and the offsets
    of [positions count, positions data, velocities count, velocities data, ..., time]."""
    arrays = []
    where = []
    for _ in range(4):
        off = _pad(off, 4)
        (count,) = struct.unpack_from("<I", buf, off)
        where.append(off)
        off += 4
        if count > _MAX_SEQUENCE:
            raise MessageError(f"JointTrajectory: a point array has {count} entries, too many")
        if count:
            off = _pad(off, 8)
        where.append(off)
        arrays.append(struct.unpack_from(f"<{count}d", buf, off) if count else ())
        off += 8 * count
    off = _pad(off, 4)
    where.append(off)
    sec, nanosec = struct.unpack_from("<iI", buf, off)
    return arrays, _Stamp(sec, nanosec), off + 8, where


def decode_trajectory(buf: bytes) -> JointTrajectory:
    """A serialized trajectory_msgs/JointTrajectory of any layout as a message (rclpy's
    deserializer: the general path, off the strided one); MessageError when malformed."""
    return _deserialize(buf, JointTrajectory, "JointTrajectory")  # type: ignore[return-value]


def _strided(buf: bytes, dtype: str, first: int, n: int, stride: int, width: int
             ) -> np.ndarray:
    """(n, width) view of items at ``first + k * stride`` (+ 0 .. width-1 items)."""
    item = np.dtype(dtype).itemsize
    return np.ndarray((n, width), dtype=dtype, buffer=buf, offset=first,
                      strides=(stride, item))


def read_trajectory_raw(buf: bytes, joints: Sequence[str], exact: bool = False
                        ) -> ReferenceSegment:
    """read_trajectory for a serialized message (same rules, same error texts).

    Fast path: every point has the first point's layout (the case of every message
    gait_reference writes, and of any publisher of positions and velocities only) and all
    values are valid -> strided numpy views. Anything else goes to rclpy's deserializer and
    ``read_trajectory``, which accepts or refuses it exactly as for a message object.
    """
    try:
        seg = _read_uniform(buf, joints, exact)
    except (struct.error, UnicodeDecodeError, MessageError, ValueError):
        seg = None
    if seg is not None:
        return seg
    return read_trajectory(decode_trajectory(buf), joints, exact)


def _views(buf: bytes, n: int, off: int, nn: int, counts: tuple[int, ...] | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(positions (n, nn), velocities (n, nn), time_from_start (n, 2) int32 [sec, nanosec])
    as views on ``buf`` for points that all have one layout from the second on, starting at
    ``off``; None when they do not (or the counts differ from ``counts``, default
    (nn, nn, 0, 0))."""
    expect = np.array(counts if counts is not None else (nn, nn, 0, 0), dtype=np.uint32)
    first, _, off1, w0 = _trajectory_point(buf, off)
    if [len(a) for a in first] != list(expect):
        return None
    _, _, end1, w1 = _trajectory_point(buf, off1)
    stride = end1 - off1
    # Trailing bytes after the last point are ignored, as every CDR reader does (rclpy's
    # serialize_message leaves some).
    if stride % 8 or off1 + (n - 1) * stride > len(buf):
        return None
    m = n - 1
    cnt = np.concatenate([_strided(buf, "<u4", w1[k], m, stride, 1) for k in (0, 2, 4, 6)],
                         axis=1)
    if np.any(cnt != expect):
        return None

    def both(i: int, dtype: str, width: int) -> np.ndarray:
        head = _strided(buf, dtype, w0[i], 1, 8, width)
        return np.concatenate([head, _strided(buf, dtype, w1[i], m, stride, width)])

    return both(1, "<f8", nn), both(3, "<f8", nn), both(8, "<i4", 2)


def _read_uniform(buf: bytes, joints: Sequence[str], exact: bool = False
                  ) -> ReferenceSegment | None:
    header, names, n, off = _trajectory_head(buf)
    if exact and list(names) != list(joints):
        return None
    if n < 2 or len(set(names)) != len(names) or any(j not in names for j in joints):
        return None
    views = _views(buf, n, off, len(names))
    if views is None:
        return None
    all_pos, all_vel, tfs32 = views
    tfs = tfs32.astype(np.int64)
    stamp = header.stamp
    # nanosec is uint32, read here as int32: negative means >= 2^31, invalid anyway.
    if stamp.sec < 0 or stamp.nanosec >= NS_PER_S or np.any(tfs[:, 1] < 0) or \
            np.any(tfs[:, 1] >= NS_PER_S):
        return None
    if not (np.isfinite(all_pos).all() and np.isfinite(all_vel).all()):
        return None
    index = [names.index(j) for j in joints]
    stamp_ns = stamp.sec * NS_PER_S + stamp.nanosec
    times = stamp_ns + tfs[:, 0] * NS_PER_S + tfs[:, 1]
    if np.any(np.diff(times) <= 0):
        return None
    return ReferenceSegment(stamp_ns, times, all_pos[:, index], all_vel[:, index])


def encode_trajectory(stamp_ns: int, joint_names: Sequence[str],
                      time_from_start_ns: Sequence[int], positions: np.ndarray,
                      velocities: np.ndarray, frame_id: str = "") -> bytearray:
    """Serialize a JointTrajectory with positions and velocities ((n, nj) arrays) per point,
    empty accelerations and effort (zeroed padding, exact length)."""
    w = _CdrWriter()
    w.header(stamp_ns, frame_id, joint_names)
    pos = np.asarray(positions, dtype=np.float64)
    vel = np.asarray(velocities, dtype=np.float64)
    w.uint32(len(time_from_start_ns))
    for k, tfs in enumerate(time_from_start_ns):
        for row in (pos[k], vel[k], (), ()):
            w.doubles(row)
        d = ns_to_duration(tfs)
        w.sec_nanosec(d.sec, d.nanosec)
    return w.out


class RawTrajectoryWriter:
    """A preallocated serialized JointTrajectory with a fixed number of points, refilled in
    place (the serialized counterpart of TrajectoryWriter, same arguments to ``fill``)."""

    def __init__(self, joints: Sequence[str], n_points: int, frame_id: str = "") -> None:
        if n_points < 2:
            raise MessageError(f"n_points = {n_points} must be >= 2 for interpolation")
        self.joints = tuple(str(j) for j in joints)
        nj = len(self.joints)
        self.n_points = n_points
        self.buf = encode_trajectory(0, self.joints, [0] * n_points, np.zeros((n_points, nj)),
                                     np.zeros((n_points, nj)), frame_id)
        _, _, _, off = _trajectory_head(self.buf)
        # Writable views (the buffer is a bytearray): the first point and the strided rest.
        first, _, off1, w0 = _trajectory_point(self.buf, off)
        _, _, end1, w1 = _trajectory_point(self.buf, off1)
        stride = end1 - off1
        if stride % 8 or off1 + (n_points - 1) * stride != len(self.buf):
            raise AssertionError("JointTrajectory points do not share one layout")  # pragma: no cover
        m = n_points - 1
        self._views = [(_strided(self.buf, dt, w0[i], 1, 8, width),
                        _strided(self.buf, dt, w1[i], m, stride, width))
                       for i, dt, width in ((1, "<f8", nj), (3, "<f8", nj), (8, "<i4", 2))]
        self._tfs_ns: tuple[int, ...] | None = None
        self.data = bytes(self.buf)

    def _set(self, i: int, values: np.ndarray) -> None:
        head, rest = self._views[i]
        head[0] = values[0]
        rest[:] = values[1:]

    def fill(self, stamp_ns: int, time_from_start_ns: Sequence[int], positions: np.ndarray,
             velocities: np.ndarray) -> bytes:
        """Stamp (ns), point offsets from the stamp (ns, ints), positions/velocities (n, nj);
        returns the serialized message."""
        if len(time_from_start_ns) != self.n_points:
            raise MessageError(f"time_from_start has {len(time_from_start_ns)} entries, "
                               f"expected {self.n_points}")
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        if stamp_ns < 0 or sec > _MAX_INT32:
            raise MessageError(f"time {stamp_ns} ns is not a valid stamp")
        struct.pack_into("<iI", self.buf, 4, sec, nanosec)
        key = tuple(int(t) for t in time_from_start_ns)
        if key != self._tfs_ns:   # the offsets rarely change: convert them once
            secs = np.array([divmod(t, NS_PER_S) for t in key], dtype=np.int64)
            if np.any(secs[:, 0] < _MIN_INT32) or np.any(secs[:, 0] > _MAX_INT32):
                raise MessageError("a time_from_start overflows Duration.sec (int32)")
            self._set(2, secs)
            self._tfs_ns = key
        self._set(0, positions)
        self._set(1, velocities)
        self.data = bytes(self.buf)
        return self.data


# --------------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------------
def _format_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (np.floating,)):
        return f"{float(v):.6g}"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_format_value(x) for x in v) + "]"
    return str(v)


class Status(NamedTuple):
    """One diagnostic status before it becomes a message: what the nodes build each report.

    ``values`` are formatted as KeyValue strings (floats to 6 digits) by ``status_message``
    and ``encode_diagnostic_array`` alike."""

    name: str
    level: int
    message: str
    values: Mapping[str, object]
    hardware_id: str = ""


def _checked_level(level: int) -> int:
    if level not in _LEVELS:
        raise MessageError(f"diagnostic level = {level!r} must be one of {sorted(_LEVELS)}")
    return level


def status_message(status: Status) -> DiagnosticStatus:
    """``status`` as a diagnostic_msgs/DiagnosticStatus."""
    st = DiagnosticStatus()
    st.level = _LEVELS[_checked_level(status.level)]
    st.name = str(status.name)
    st.message = str(status.message)
    st.hardware_id = str(status.hardware_id)
    st.values = [KeyValue(key=str(k), value=_format_value(v)) for k, v in status.values.items()]
    return st


def diagnostic_status(name: str, level: int, message: str,
                      values: Mapping[str, object] | None = None,
                      hardware_id: str = "") -> DiagnosticStatus:
    """A DiagnosticStatus with ``values`` formatted as KeyValue strings (floats to 6 digits)."""
    return status_message(Status(name, level, message, values or {}, hardware_id))


def diagnostic_array(stamp_ns: int, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """Wrap statuses in a DiagnosticArray stamped ``stamp_ns``."""
    arr = DiagnosticArray()
    ns_to_time(stamp_ns, arr.header.stamp)
    arr.status = list(statuses)
    return arr


_ZEROS = bytes(3)
#: Encoded CDR strings (length, UTF-8, NUL) of diagnostic keys: the same few hundred keys
#: every report. Bounded: once full, new keys are encoded every time.
_KEY_CACHE: dict[str, bytes] = {}
_KEY_CACHE_MAX = 4096


def _cdr_string(text: str) -> bytes:
    """``text`` as a CDR string without its alignment: uint32 length (with the NUL), UTF-8,
    NUL. MessageError for what CDR strings cannot hold: rclpy cuts a string at a NUL and
    cannot encode a lone surrogate, so no encoder writes what no library would read back."""
    if "\x00" in text:
        raise MessageError(f"string {text!r} contains NUL, which CDR strings cannot hold")
    try:
        data = text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise MessageError(f"string {text!r} is not encodable as UTF-8 ({exc})") from None
    return _U32.pack(len(data) + 1) + data + b"\x00"


def encode_diagnostic_array(stamp_ns: int, statuses: Sequence[Status]) -> bytes:
    """``statuses`` as a serialized diagnostic_msgs/DiagnosticArray stamped ``stamp_ns``, with
    zeroed padding (byte for byte what rosbags writes; rclpy reads it back as
    ``diagnostic_array(stamp_ns, [status_message(s) ...])``).

    Hand-written because the plant's 3-status, ~60-value report cost ~0.3 ms through message
    objects and rclpy's publish, in the slack of a 1 ms period (docs/HANDWRITTEN.md,
    bench/bench_cdr.py). MessageError for a bad level or a string CDR cannot hold."""
    t = ns_to_time(stamp_ns)
    parts: list[bytes] = [CDR_LE_HEADER, _STAMP.pack(t.sec, t.nanosec)]
    off = 8          # bytes after the CDR origin (byte 4); header.stamp is 8 bytes
    cache = _KEY_CACHE

    def put(data: bytes) -> None:   # a uint32-aligned item
        nonlocal off
        pad = -off % 4
        if pad:
            parts.append(_ZEROS[:pad])
        parts.append(data)
        off += pad + len(data)

    def key(text: str) -> None:
        data = cache.get(text)
        if data is None:
            data = _cdr_string(text)
            if len(cache) < _KEY_CACHE_MAX:
                cache[text] = data
        put(data)

    put(_cdr_string(""))                    # header.frame_id
    put(_U32.pack(len(statuses)))
    for st in statuses:
        parts.append(_LEVEL_BYTE[_checked_level(st.level)])
        off += 1
        key(str(st.name))
        put(_cdr_string(str(st.message)))
        key(str(st.hardware_id))
        put(_U32.pack(len(st.values)))
        for k, v in st.values.items():
            key(str(k))
            put(_cdr_string(_format_value(v)))
    return b"".join(parts)


def diagnostic_values(status: DiagnosticStatus) -> dict[str, str]:
    """KeyValue list -> dict (for tests and tools)."""
    return {kv.key: kv.value for kv in status.values}


# ---- model updates (issue 11: adaptation) -------------------------------------------------
def model_update_message(update: ModelUpdate) -> Float64MultiArray:
    """``/<joint>/model_update``: one core ``adaptation.ModelUpdate`` as a Float64MultiArray
    whose single layout dimension's label names the schema, the joint and every field (so
    ``ros2 topic echo`` and a bag say what each number is)."""
    n = len(MODEL_UPDATE_FIELDS)
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=model_update_label(update.joint), size=n,
                                          stride=n)]
    msg.data = [update.window_start_ns * 1e-9, update.window_end_ns * 1e-9,
                *update.model.as_array().tolist(), *np.asarray(update.model_std).tolist(),
                *np.asarray(update.phi).tolist(), *np.asarray(update.phi_std).tolist(),
                update.residual_rms_Nm, update.condition_number]
    return msg


def read_model_update(msg: Float64MultiArray, joint: str) -> ModelUpdate:
    """The ModelUpdate in ``msg`` for ``joint``; MessageError naming what is wrong (another
    schema or joint, the wrong number of values, a non-finite value)."""
    from gpcleg_ros.core.adaptation import ModelUpdate
    from gpcleg_ros.core.gpc import SisoModel

    want = model_update_label(joint)
    dims = list(msg.layout.dim)
    if len(dims) != 1 or dims[0].label != want:
        got = dims[0].label[:60] if dims else "no layout"
        raise MessageError(f"model_update: layout label {got!r} is not this joint's schema "
                           f"({want[:40]!r}...)")
    d = np.asarray(msg.data, dtype=float)
    if d.size != len(MODEL_UPDATE_FIELDS):
        raise MessageError(f"model_update: {d.size} values, expected {len(MODEL_UPDATE_FIELDS)}")
    bad = [MODEL_UPDATE_FIELDS[i] for i in np.flatnonzero(~np.isfinite(d))]
    if bad:
        raise MessageError(f"model_update: non-finite {', '.join(bad)}")
    return ModelUpdate(joint, SisoModel(float(d[2]), float(d[3]), float(d[4])), d[5:8].copy(),
                       d[8:17].copy(), d[17:26].copy(), seconds_to_ns(float(d[0])),
                       seconds_to_ns(float(d[1])), float(d[26]), float(d[27]))
