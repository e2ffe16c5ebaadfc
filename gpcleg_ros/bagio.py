"""rosbag2 input/output on `rosbags` (no rclpy): read the experiment's topics into numpy,
write bags for tests and for the recorder, and salvage a bag whose writer was killed.

Reading works on any rosbag2 bag, MCAP or sqlite3, written by ``ros2 bag record``, by
:mod:`gpcleg_ros.nodes.bag_recorder` or by :func:`write_bag`: a bag directory (with
``metadata.yaml``) or a single ``.mcap`` / ``.db3`` file. Messages are deserialized with the
definitions stored in the bag; the ROS 2 Jazzy typestore is the fallback for bags without
them.

Topics and their array form (joint order is always ``JOINTS = ("hip", "knee")``):

=================  ==================================  ========================================
topic              type                                arrays
=================  ==================================  ========================================
/joint_states      sensor_msgs/msg/JointState          :class:`JointStates`: t_ns (n,) from
                                                       header stamps, position / velocity /
                                                       effort (n, 2) ordered by joint name
/gait_reference    trajectory_msgs/msg/JointTrajectory :class:`ReferenceTrajectory`: the union of
                                                       all points on an absolute time axis,
                                                       resampled with cubic Hermite
                                                       interpolation (``core.gait``)
/motor_states      sensor_msgs/msg/JointState          :class:`MotorStates`: position = motor
                                                       voltage V, velocity = current A,
                                                       effort = delivered joint torque N m
/hip/command,      sensor_msgs/msg/JointState          :class:`CommandSeries`: one name,
/knee/command                                          ``effort=[value]`` (N m or V)
/diagnostics       diagnostic_msgs/msg/DiagnosticArray list of :class:`DiagnosticRecord`
=================  ==================================  ========================================

What survives a SIGKILL of the writer, and :func:`recover_bag`
-----------------------------------------------------------------
rosbags writes ``metadata.yaml`` only in ``Writer.close()``. A killed writer therefore leaves a
directory without it, and ``AnyReader`` refuses the directory (``FileNotFoundError: Expected
metadata file ... does not exist``). What is inside the storage file:

* **MCAP**: rosbags keeps the current chunk in memory and writes it out only when it exceeds
  1 MiB (or on close); the summary section, the footer and the end magic are written only on
  close. Without :meth:`BagWriter.flush` every message of a short run is lost with the
  process (the ``.mcap`` file may even be empty: its header was still in Python's write
  buffer). Chunks written before the kill are complete on disk (the OS keeps what was
  written; only a power loss needs ``fsync``), but rosbags' reader rejects the file
  (``ReaderError: File end magic is invalid.``), both through the directory and on the
  ``.mcap`` file directly. :func:`recover_bag` reads the records in order with the ``mcap``
  package's ``StreamReader`` (no summary needed), keeps every complete chunk and top-level
  record up to the first truncated one, and writes a new closed bag.
* **sqlite3**: rosbags' writer commits only in ``close()`` (Python ``sqlite3`` opens an implicit
  transaction at the first INSERT). Without :meth:`BagWriter.flush`, the topics and all
  messages are rolled back: the ``.db3`` holds the empty schema only. After a flush (a
  COMMIT) the committed rows are durable; the ``.db3`` file opened directly
  (``AnyReader([path/'name.db3'])``) then reads the committed messages, because rosbags opens
  it with ``immutable=1`` and never looks at the hot ``-journal``. That also means it could see
  pages of the uncommitted transaction if SQLite spilled its cache to the file before the
  kill; :func:`recover_bag` avoids that by opening a copy with SQLite proper, which rolls the
  hot journal back first, and writes a new closed bag.

So with periodic flushes (the recorder's ``flush_period_s``) a SIGKILL loses at most the
messages received since the last flush; :func:`recover_bag` gives back all the others.
``test/test_bagio.py`` and ``test/nodes/test_bag_recorder.py`` assert all of the above.

What every bag written here carries, as rosbag2 Jazzy writes it
---------------------------------------------------------------
* ``ros_distro``: the ROS distribution (``$ROS_DISTRO``, else ``jazzy``; :func:`ros_distro`),
  in ``metadata.yaml``, in the storage's own copy of the metadata (MCAP metadata record
  ``rosbag2``, sqlite3 ``metadata`` table) and in the sqlite3 ``schema`` table. rosbags 0.11
  hard-codes ``rosbags`` there; :class:`BagWriter` overrides it (see its ``close``).
* ``offered_qos_profiles`` per topic, as given to :meth:`BagWriter.add_topic` (the recorder
  passes its publishers' endpoint QoS): a list of profiles in ``metadata.yaml`` (version 9:
  policy names such as ``reliable``, ``transient_local``; version 8: their numbers), and the
  same list as a YAML string in the MCAP channel's metadata (key ``offered_qos_profiles``) or
  the sqlite3 ``topics`` table. :meth:`Bag.offered_qos` reads it back;
  :mod:`gpcleg_ros.bag_play` replays a bag with it.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import struct
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel as McapChannel
from mcap.records import Footer as McapFooter
from mcap.records import Message as McapMessage
from mcap.records import Schema as McapSchema
from mcap.stream_reader import CRCValidationError, StreamReader
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import ConnectionExtRosbag2, Qos
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

JOINTS: tuple[str, str] = ("hip", "knee")

#: Types of the experiment's topics (docs/ARCHITECTURE.md, "ROS graph").
STANDARD_TOPIC_TYPES: dict[str, str] = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/motor_states": "sensor_msgs/msg/JointState",
    "/gait_reference": "trajectory_msgs/msg/JointTrajectory",
    "/hip/command": "sensor_msgs/msg/JointState",
    "/knee/command": "sensor_msgs/msg/JointState",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/clock": "rosgraph_msgs/msg/Clock",
    "/hip/model_update": "std_msgs/msg/Float64MultiArray",
    "/knee/model_update": "std_msgs/msg/Float64MultiArray",
}

STORAGES: dict[str, StoragePlugin] = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}


class BagError(ValueError):
    """A bag cannot be read or written as asked; the message names the bag and the reason."""


class BagNotFoundError(BagError, FileNotFoundError):
    """The bag path does not exist or holds no rosbag2 bag."""


class MissingTopicError(BagError):
    """A required topic is not in the bag, or has no usable message."""


_TYPESTORE = None


def jazzy_typestore():
    """The rosbags typestore of ROS 2 Jazzy (cached)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def ros_distro() -> str:
    """The ROS distribution written into bags: ``$ROS_DISTRO`` when set, else ``jazzy``."""
    return os.environ.get("ROS_DISTRO") or "jazzy"


def storage_plugin(storage: str) -> StoragePlugin:
    """``"mcap"`` or ``"sqlite3"`` to the rosbags plugin; BagError names a bad value."""
    try:
        return STORAGES[storage]
    except KeyError:
        raise BagError(f"storage={storage!r}: must be one of {sorted(STORAGES)}") from None


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) to integer ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(t_ns: int) -> tuple[int, int]:
    """Integer ns to (sec, nanosec)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return sec, nsec


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TopicSummary:
    msgtype: str
    count: int


def _storage_files(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))


class Bag:
    """An open rosbag2 bag (directory or single ``.mcap`` / ``.db3`` file).

    Use :func:`open_bag`; close it (or use it as a context manager) when done.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagNotFoundError(f"bag path {str(self.path)!r} does not exist")
        if self.path.is_dir():
            if not (self.path / "metadata.yaml").exists():
                files = _storage_files(self.path)
                if files:
                    raise BagError(
                        f"bag {str(self.path)!r} has no metadata.yaml: it was not closed (the "
                        f"writer was killed?). Storage file(s): {[f.name for f in files]}. "
                        f"Salvage it with gpcleg_ros.bagio.recover_bag({str(self.path)!r})")
                raise BagNotFoundError(
                    f"bag path {str(self.path)!r} is a directory without metadata.yaml and "
                    f"without .mcap/.db3 files: not a rosbag2 bag")
            files = _storage_files(self.path)
            self.storage = "mcap" if files and files[0].suffix == ".mcap" else "sqlite3"
        elif self.path.suffix in (".mcap", ".db3"):
            self.storage = "mcap" if self.path.suffix == ".mcap" else "sqlite3"
        else:
            raise BagError(f"bag path {str(self.path)!r}: expected a rosbag2 directory, a .mcap "
                           f"or a .db3 file")
        self._reader = AnyReader([self.path], default_typestore=jazzy_typestore())
        try:
            self._reader.open()
        except (AnyReaderError, ReaderError, FileNotFoundError, OSError) as err:
            hint = ""
            if "end magic" in str(err) or "footer" in str(err):
                hint = (" (an MCAP file without summary/footer: the writer was killed; salvage "
                        "it with gpcleg_ros.bagio.recover_bag)")
            raise BagError(f"cannot open bag {str(self.path)!r}: {err}{hint}") from err
        self.topics: dict[str, TopicSummary] = {
            name: TopicSummary(info.msgtype or "", int(info.msgcount))
            for name, info in self._reader.topics.items()
        }
        self._preloaded: dict[str, list[tuple[int, bytes]]] = {}

    def preload(self, topics: Iterable[str]) -> None:
        """Read every message of ``topics`` (those present) in one pass and keep their CDR
        bytes: the readers below then take them from memory. One pass instead of one per
        topic: the storage is read (and decompressed) once, where the per-step topics are
        interleaved in every chunk (measured: a 1 kHz run's bag, 4 topics, 2.4 -> 0.9 s)."""
        wanted = [t for t in topics if t in self.topics and t not in self._preloaded]
        lists: dict[str, list[tuple[int, bytes]]] = {t: [] for t in wanted}
        for topic, _, t_ns, raw in self.raw_messages(wanted):
            lists[topic].append((t_ns, raw))
        self._preloaded.update(lists)

    def _raw(self, topic: str) -> Iterator[tuple[int, bytes]]:
        """(receive timestamp ns, CDR bytes) of ``topic``, in timestamp order."""
        if topic in self._preloaded:
            yield from self._preloaded[topic]
            return
        for _, _, t_ns, raw in self.raw_messages([topic]):
            yield t_ns, raw

    def deserialize(self, raw: bytes, topic: str) -> Any:
        """The message object of one CDR message of ``topic``."""
        assert self._reader is not None, "bag is closed"
        return self._reader.deserialize(raw, self.topics[topic].msgtype)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def require(self, topic: str, msgtype: str | None = None) -> None:
        """Raise MissingTopicError if ``topic`` is absent, empty, or not of ``msgtype``."""
        info = self.topics.get(topic)
        if info is None:
            raise MissingTopicError(
                f"bag {str(self.path)!r} has no topic {topic!r}; topics present: "
                f"{sorted(self.topics) or 'none'}")
        if msgtype is not None and info.msgtype != msgtype:
            raise MissingTopicError(f"bag {str(self.path)!r}: topic {topic!r} has type "
                                    f"{info.msgtype!r}, expected {msgtype!r}")
        if info.count == 0:
            raise MissingTopicError(f"bag {str(self.path)!r}: topic {topic!r} has no messages")

    def messages(self, topic: str) -> Iterator[tuple[int, Any]]:
        """(receive timestamp ns, deserialized message) for ``topic``, in timestamp order."""
        assert self._reader is not None, "bag is closed"
        if topic in self._preloaded:
            for t_ns, raw in self._preloaded[topic]:
                yield t_ns, self.deserialize(raw, topic)
            return
        conns = [c for c in self._reader.connections if c.topic == topic]
        if not conns:
            self.require(topic)
        for conn, t_ns, raw in self._reader.messages(connections=conns):
            yield int(t_ns), self._reader.deserialize(raw, conn.msgtype)

    def raw_messages(self, topics: Iterable[str] | None = None
                     ) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, receive timestamp ns, CDR bytes) of every message (of ``topics``
        only, if given), in timestamp order."""
        assert self._reader is not None, "bag is closed"
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not conns:  # rosbags reads every connection when given none
            return
        for conn, t_ns, raw in self._reader.messages(connections=conns):
            yield conn.topic, conn.msgtype, int(t_ns), bytes(raw)

    def offered_qos(self, topic: str) -> list[Qos]:
        """The QoS profiles the topic's publishers offered when it was recorded (rosbag2's
        ``offered_qos_profiles``; ``[]`` when the bag has none). Raises MissingTopicError if
        the topic is absent."""
        assert self._reader is not None, "bag is closed"
        if topic not in self.topics:
            self.require(topic)
        return [q for c in self._reader.connections if c.topic == topic
                and isinstance(c.ext, ConnectionExtRosbag2) for q in c.ext.offered_qos_profiles]


def open_bag(path: str | Path) -> Bag:
    """Open a rosbag2 bag (MCAP or sqlite3, directory or storage file). Raises BagError."""
    return Bag(path)


@contextmanager
def _with_bag(bag_or_path: Bag | str | Path) -> Iterator[Bag]:
    """Use an open Bag as is, or open (and afterwards close) a path."""
    if isinstance(bag_or_path, Bag):
        yield bag_or_path
    else:
        with open_bag(bag_or_path) as bag:
            yield bag


def _fixed_layout(names: Sequence[str], counts: tuple[int, int, int]) -> Any:
    """conversions.FixedLayoutReader for ``names`` and ``counts`` (imported here: it brings
    the ROS message packages, which reading other topics does not need)."""
    from gpcleg_ros.conversions import FixedLayoutReader

    return FixedLayoutReader(names, counts)


def _column(values: Any, idx: Sequence[int]) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return np.full(len(idx), np.nan)
    if arr.size <= max(idx):
        out = np.full(len(idx), np.nan)
        ok = [k for k, i in enumerate(idx) if i < arr.size]
        out[ok] = arr[[idx[k] for k in ok]]
        return out
    return arr[list(idx)]


def _pick_time(header_ns: np.ndarray, recv_ns: np.ndarray, time_source: str, what: str
               ) -> tuple[np.ndarray, str]:
    if time_source not in ("header", "receive", "auto"):
        raise BagError(f"time_source={time_source!r}: must be 'header', 'receive' or 'auto'")
    if time_source == "receive":
        return recv_ns, "receive"
    if time_source == "auto" and np.all(header_ns == 0):
        return recv_ns, "receive"
    if time_source == "header" and header_ns.size and np.all(header_ns == 0):
        raise BagError(f"{what}: every header stamp is zero; use time_source='receive' or 'auto'")
    return header_ns, "header"


@dataclass(frozen=True, eq=False)
class JointStates:
    """``/joint_states`` as arrays, sorted by ``t_ns``; NaN where a field was empty."""

    t_ns: np.ndarray            # (n,) int64, header stamps (or receive times, see time_source)
    position: np.ndarray        # (n, 2) rad
    velocity: np.ndarray        # (n, 2) rad/s
    effort: np.ndarray          # (n, 2) N m
    receive_t_ns: np.ndarray    # (n,) int64, bag timestamps
    joints: tuple[str, ...] = JOINTS
    time_source: str = "header"
    skipped: int = 0            # messages without all the joints

    def t_s(self, t0_ns: int | None = None) -> np.ndarray:
        """Times in s relative to ``t0_ns`` (default: the first sample)."""
        t0 = self.t_ns[0] if t0_ns is None else t0_ns
        return (self.t_ns - t0) * 1e-9


def read_joint_states(bag: Bag | str | Path, topic: str = "/joint_states",
                      joints: Sequence[str] = JOINTS, time_source: str = "auto") -> JointStates:
    """Read a JointState topic into (n, len(joints)) arrays ordered by ``joints`` (by name).

    ``time_source``: ``"header"`` (stamps), ``"receive"`` (bag timestamps) or ``"auto"``
    (header stamps unless all are zero, as from a publisher that never sets them).
    Messages that lack one of ``joints`` are skipped and counted; if none is usable,
    MissingTopicError names the joint names that were seen.
    """
    joints = tuple(joints)
    with _with_bag(bag) as b:
        b.require(topic)
        hdr, recv, pos, vel, eff = [], [], [], [], []
        skipped, seen = 0, set()
        cache: dict[tuple[str, ...], list[int] | None] = {}
        n = len(joints)
        fast = _fixed_layout(joints, (n, n, n))
        for t_ns, raw in b._raw(topic):
            got = fast.unpack(raw)
            if got is not None:  # the plant's own layout: the doubles straight from the bytes
                hdr.append(got[0])
                recv.append(t_ns)
                v = got[1]
                pos.append(v[:n])
                vel.append(v[n:2 * n])
                eff.append(v[2 * n:])
                continue
            msg = b.deserialize(raw, topic)
            names = tuple(msg.name)
            if names not in cache:
                seen.update(names)
                cache[names] = [names.index(j) for j in joints] if set(joints) <= set(names) \
                    else None
            idx = cache[names]
            if idx is None:
                skipped += 1
                continue
            hdr.append(stamp_to_ns(msg.header.stamp))
            recv.append(t_ns)
            pos.append(_column(msg.position, idx))
            vel.append(_column(msg.velocity, idx))
            eff.append(_column(msg.effort, idx))
        if not hdr:
            raise MissingTopicError(
                f"bag {str(b.path)!r}: no {topic!r} message names all joints {list(joints)}; "
                f"names seen: {sorted(seen)}")
        t, used = _pick_time(np.asarray(hdr, np.int64), np.asarray(recv, np.int64), time_source,
                             f"bag {str(b.path)!r} topic {topic!r}")
        order = np.argsort(t, kind="stable")
        return JointStates(t[order], np.asarray(pos)[order], np.asarray(vel)[order],
                           np.asarray(eff)[order], np.asarray(recv, np.int64)[order], joints,
                           used, skipped)


@dataclass(frozen=True, eq=False)
class MotorStates:
    """``/motor_states`` (documented JointState reuse) as arrays, sorted by ``t_ns``."""

    t_ns: np.ndarray       # (n,) int64
    voltage_V: np.ndarray  # (n, 2)   from JointState.position
    current_A: np.ndarray  # (n, 2)   from JointState.velocity
    torque_Nm: np.ndarray  # (n, 2)   from JointState.effort (delivered joint torque)


def read_motor_states(bag: Bag | str | Path, topic: str = "/motor_states",
                      joints: Sequence[str] = JOINTS, time_source: str = "auto") -> MotorStates:
    """Read ``/motor_states``: position = motor voltage V, velocity = current A,
    effort = delivered joint torque N m."""
    js = read_joint_states(bag, topic, joints, time_source)
    return MotorStates(js.t_ns, js.position, js.velocity, js.effort)


@dataclass(frozen=True, eq=False)
class CommandSeries:
    """One joint's command topic: ``effort[0]`` per message, sorted by ``t_ns``."""

    joint: str
    t_ns: np.ndarray   # (n,) int64, header stamp = stamp of the state the command answers
    value: np.ndarray  # (n,) N m (torque mode) or V (voltage mode)
    skipped: int = 0   # messages with a wrong joint name or no effort value
    receive_t_ns: np.ndarray | None = None  # (n,) int64, bag timestamps


def applied_command(cmd: CommandSeries, states: JointStates) -> np.ndarray:
    """The command a real-time plant applied over each state's period, (n,) (NaN before the
    first): the one answering that state if the bag received it before the next state, else
    the last one applied. LegPlantNode's rule on the wall clock: a command that answers an
    older state than the current one is late and never applied (the plant holds the last);
    the bag's receive times stand in for the plant's. In lockstep every answer is in time,
    and this is :func:`hold_last`."""
    if cmd.receive_t_ns is None:
        raise BagError(f"command series of {cmd.joint!r} has no receive times")
    n = states.t_ns.size
    out = np.full(n, np.nan)
    # the command answering each state, if any (the first of duplicates)
    pos = np.searchsorted(cmd.t_ns, states.t_ns)
    has = (pos < cmd.t_ns.size) & (cmd.t_ns[np.minimum(pos, cmd.t_ns.size - 1)] == states.t_ns)
    idx = np.minimum(pos, cmd.t_ns.size - 1)
    deadline = np.append(states.receive_t_ns[1:], np.iinfo(np.int64).max)
    in_time = has & (cmd.receive_t_ns[idx] <= deadline)
    out[in_time] = cmd.value[idx[in_time]]
    # a late or missing answer: the last applied command holds
    last = np.maximum.accumulate(np.where(in_time, np.arange(n), -1))
    ok = last >= 0
    out[ok] = out[last[ok]]
    return out


def read_command(bag: Bag | str | Path, joint: str, topic: str | None = None,
                 time_source: str = "auto") -> CommandSeries:
    """Read ``/<joint>/command`` (JointState, one name, ``effort=[value]``)."""
    topic = topic or f"/{joint}/command"
    with _with_bag(bag) as b:
        b.require(topic)
        hdr, recv, val, skipped = [], [], [], 0
        fast = _fixed_layout((joint,), (0, 0, 1))
        for t_ns, raw in b._raw(topic):
            got = fast.unpack(raw)
            if got is not None:  # the controllers' own layout
                hdr.append(got[0])
                recv.append(t_ns)
                val.append(got[1][0])
                continue
            msg = b.deserialize(raw, topic)
            names = list(msg.name)
            effort = np.asarray(msg.effort, dtype=float)
            if (names and names[0] != joint) or effort.size < 1:
                skipped += 1
                continue
            hdr.append(stamp_to_ns(msg.header.stamp))
            recv.append(t_ns)
            val.append(float(effort[0]))
        if not hdr:
            raise MissingTopicError(f"bag {str(b.path)!r}: no {topic!r} message for joint "
                                    f"{joint!r} with an effort value ({skipped} skipped)")
        t, _ = _pick_time(np.asarray(hdr, np.int64), np.asarray(recv, np.int64), time_source,
                          f"bag {str(b.path)!r} topic {topic!r}")
        order = np.argsort(t, kind="stable")
        return CommandSeries(joint, t[order], np.asarray(val)[order], skipped,
                             np.asarray(recv, np.int64)[order])


def hold_last(t_ns: np.ndarray, values: np.ndarray, t_query_ns: np.ndarray) -> np.ndarray:
    """Zero-order hold: the last value with time <= each query time; NaN before the first."""
    t_ns = np.asarray(t_ns)
    idx = np.searchsorted(t_ns, np.asarray(t_query_ns), side="right") - 1
    out = np.asarray(values, dtype=float)[np.clip(idx, 0, None)]
    out = np.array(out, dtype=float)
    out[idx < 0] = np.nan
    return out


@dataclass(frozen=True, eq=False)
class ReferenceTrajectory:
    """All ``/gait_reference`` points on one absolute time axis.

    Each message's points are placed at ``stamp + time_from_start`` (if every stamp is zero,
    as from a publisher that never sets it, at receive time + time_from_start). A newer message supersedes older points from its first point on,
    as ros2_control's trajectory controller replaces a trajectory, so the times are strictly
    increasing. Points without velocities get them by finite differences.
    """

    t_ns: np.ndarray        # (m,) int64, strictly increasing
    position: np.ndarray    # (m, 2) rad
    velocity: np.ndarray    # (m, 2) rad/s
    n_messages: int
    joints: tuple[str, ...] = JOINTS
    velocities_estimated: bool = False

    def sample(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference positions (n, 2) at absolute times ``t_ns`` by cubic Hermite interpolation
        (:func:`gpcleg_ros.core.gait.hermite_resample`), and ``held`` (n,) bool: True where
        the time is outside the points and the end position is held, not extrapolated."""
        from gpcleg_ros.core.gait import hermite_resample

        t0 = int(self.t_ns[0])
        t_pts = (self.t_ns - t0) * 1e-9
        t_q = (np.asarray(t_ns, dtype=np.int64) - t0) * 1e-9
        q, held = hermite_resample(t_pts, self.position, self.velocity, t_q)
        return q, held


def read_gait_reference(bag: Bag | str | Path, topic: str = "/gait_reference",
                        joints: Sequence[str] = JOINTS) -> ReferenceTrajectory:
    """Read a JointTrajectory topic into a :class:`ReferenceTrajectory`."""
    joints = tuple(joints)
    with _with_bag(bag) as b:
        b.require(topic)
        msgs: list[tuple[Any, ...]] = []
        seen: set[str] = set()
        for t_recv, msg in b.messages(topic):
            names = list(msg.joint_names)
            seen.update(names)
            if not set(joints) <= set(names) or not msg.points:
                continue
            idx = [names.index(j) for j in joints]
            rel = np.array([stamp_to_ns(p.time_from_start) for p in msg.points], np.int64)
            q = np.array([_column(p.positions, idx) for p in msg.points])
            dq = np.array([_column(p.velocities, idx) for p in msg.points])
            msgs.append((stamp_to_ns(msg.header.stamp), t_recv, rel, q,
                         None if np.isnan(dq).any() else dq))
        if not msgs:
            raise MissingTopicError(
                f"bag {str(b.path)!r}: no {topic!r} message with points for all joints "
                f"{list(joints)}; joint names seen: {sorted(seen)}")
    # Stamp 0 is a real time on a simulated clock that starts at 0; only a publisher that
    # never stamps (all zero) gets its receive times instead.
    use_recv = all(m[0] == 0 for m in msgs)
    msgs = [((t_recv if use_recv else stamp) + rel, q, dq)
            for stamp, t_recv, rel, q, dq in msgs]
    # Newer messages supersede older points from their first point on.
    cut = np.iinfo(np.int64).max
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
    for t, q, dq in reversed(msgs):
        m = t < cut
        if m.any():
            kept.append((t[m], q[m], None if dq is None else dq[m]))
        cut = min(cut, int(t[0]))
    kept.reverse()
    t = np.concatenate([k[0] for k in kept])
    q = np.concatenate([k[1] for k in kept])
    order = np.argsort(t, kind="stable")
    t, q = t[order], q[order]
    keep = np.concatenate([[True], np.diff(t) > 0])  # a message's own duplicate times
    estimated = any(k[2] is None for k in kept)
    if estimated:
        t, q = t[keep], q[keep]
        dq = np.gradient(q, (t - t[0]) * 1e-9, axis=0) if t.size > 1 else np.zeros_like(q)
    else:
        dq = np.concatenate([k[2] for k in kept])[order][keep]
        t, q = t[keep], q[keep]
    if np.isnan(q).any():
        raise MissingTopicError(f"topic {topic!r}: some points have no positions for {joints}")
    return ReferenceTrajectory(t, q, dq, len(msgs), joints, estimated)


@dataclass(frozen=True)
class DiagnosticRecord:
    t_ns: int               # header stamp of the DiagnosticArray (as is, may be 0)
    name: str
    level: int              # 0 OK, 1 WARN, 2 ERROR, 3 STALE
    message: str
    hardware_id: str
    values: dict[str, str] = field(default_factory=dict)


def read_diagnostics(bag: Bag | str | Path, topic: str = "/diagnostics",
                     required: bool = False) -> list[DiagnosticRecord]:
    """Every DiagnosticStatus on ``topic``; ``[]`` if absent and not ``required``."""
    with _with_bag(bag) as b:
        if topic not in b.topics and not required:
            return []
        b.require(topic)
        out = []
        for _, msg in b.messages(topic):
            t = stamp_to_ns(msg.header.stamp)
            for st in msg.status:
                level = st.level
                level = int.from_bytes(level, "little") if isinstance(level, bytes) else int(level)
                out.append(DiagnosticRecord(t, st.name, level, st.message, st.hardware_id,
                                            {kv.key: kv.value for kv in st.values}))
        return out


@dataclass(frozen=True)
class ModelUpdates:
    """``/<joint>/model_update`` of a bag: t_ns (n,) receive times; values (n, f), the fields
    of core.adaptation_schema.MODEL_UPDATE_FIELDS in that order (a message of another schema is left
    out and counted in ``skipped``)."""

    t_ns: np.ndarray
    values: np.ndarray
    skipped: int

    def column(self, name: str) -> np.ndarray:
        """One field's column (core.adaptation_schema.MODEL_UPDATE_FIELDS), (n,)."""
        from gpcleg_ros.core.adaptation_schema import MODEL_UPDATE_FIELDS

        return self.values[:, MODEL_UPDATE_FIELDS.index(name)]


def read_model_updates(bag: Bag | str | Path, joint: str) -> ModelUpdates:
    """The adaptation's model updates for ``joint`` (empty if the bag has none)."""
    from gpcleg_ros.core.adaptation_schema import MODEL_UPDATE_FIELDS, model_update_label

    topic = f"/{joint}/model_update"
    label = model_update_label(joint)
    t, rows, skipped = [], [], 0
    with _with_bag(bag) as b:
        if topic in b.topics:
            for t_ns, msg in b.messages(topic):
                dims = list(msg.layout.dim)
                data = np.asarray(msg.data, dtype=float)
                if len(dims) != 1 or dims[0].label != label or data.size != len(MODEL_UPDATE_FIELDS):
                    skipped += 1
                    continue
                t.append(t_ns)
                rows.append(data)
    return ModelUpdates(np.asarray(t, dtype=np.int64),
                        np.array(rows).reshape(-1, len(MODEL_UPDATE_FIELDS)), skipped)


def bag_topics(path: str | Path) -> dict[str, TopicSummary]:
    """Topic name -> (type, message count)."""
    with open_bag(path) as b:
        return dict(b.topics)


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------

class BagWriter:
    """rosbags ``Writer`` with per-topic connections, counts, and a crash-safety flush.

    ``flush()`` makes everything written so far survive a SIGKILL of this process (see the
    module docstring): MCAP closes the pending chunk and flushes the file; sqlite3 commits.
    ``chunk_size_bytes`` (MCAP) closes a chunk as soon as it holds that many bytes (rosbags'
    own limit is 1 MiB). Both reach into rosbags' storage writer (tested with rosbags 0.11).

    Usage::

        with BagWriter(path, storage="mcap") as w:
            w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
            w.write("/joint_states", t_ns, msg)
    """

    def __init__(self, path: str | Path, *, storage: str = "mcap", version: int = 9,
                 typestore: Any = None, chunk_size_bytes: int = 0, fsync: bool = False) -> None:
        self.path = Path(path)
        self.storage = storage
        plugin = storage_plugin(storage)
        if version not in (8, 9):
            raise BagError(f"version={version!r}: rosbag2 metadata version must be 8 or 9")
        if chunk_size_bytes < 0:
            raise BagError(f"chunk_size_bytes={chunk_size_bytes!r}: must be >= 0 (0 = rosbags' "
                           f"1 MiB)")
        if self.path.exists():
            raise BagError(f"bag output {str(self.path)!r} exists already; rosbag2 writers never "
                           f"overwrite, choose a new path")
        if not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.typestore = typestore or jazzy_typestore()
        self.chunk_size_bytes = int(chunk_size_bytes)
        self.fsync = bool(fsync)
        self._writer = Writer(self.path, version=version, storage_plugin=plugin)
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self._unflushed = 0
        self.closed = False
        self._opened = False

    def open(self) -> BagWriter:
        try:
            self._writer.open()
        except WriterError as err:
            raise BagError(f"cannot create bag {str(self.path)!r}: {err}") from err
        self._opened = True
        st = self._writer.storage
        needed = ("chunk", "close_chunk", "bio") if self.storage == "mcap" else ("conn",)
        if missing := [a for a in needed if not hasattr(st, a)]:
            self._writer.abort()
            raise BagError(f"this rosbags version's {type(st).__name__} lacks {missing}: "
                           f"BagWriter.flush needs rosbags 0.11")
        if self.storage == "sqlite3":
            # rosbags creates the rosbag2 `schema` table with ros_distro 'rosbags'.
            st.conn.execute("UPDATE schema SET ros_distro = ?", (ros_distro(),))
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @property
    def storage_file(self) -> Path:
        return self.path / f"{self.path.name}{_SUFFIX[self.storage]}"

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def has_topic(self, topic: str) -> bool:
        return topic in self._conns

    def topic_type(self, topic: str) -> str:
        """The message type ``topic`` was added with."""
        return self._conns[topic].msgtype

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = (), *,
                  msgdef: str | None = None, rihs01: str | None = None) -> None:
        """Register a topic (once). Its type must be in the typestore unless msgdef + rihs01
        are given."""
        if topic in self._conns:
            raise BagError(f"topic {topic!r} already added to bag {str(self.path)!r}")
        if msgdef is None and msgtype not in self.typestore.fielddefs:
            raise BagError(f"topic {topic!r}: message type {msgtype!r} is not in the ROS 2 Jazzy "
                           f"typestore; give its definition (msgdef, rihs01)")
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.typestore, msgdef=msgdef, rihs01=rihs01,
            offered_qos_profiles=list(offered_qos))
        self.counts[topic] = 0

    def write_raw(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Write one CDR-serialized message received at ``t_ns``."""
        conn = self._conns.get(topic)
        if conn is None:
            raise BagError(f"topic {topic!r} was not added to bag {str(self.path)!r}")
        self._writer.write(conn, int(t_ns), data)
        self.counts[topic] += 1
        self._unflushed += 1
        if self.chunk_size_bytes and self.storage == "mcap":
            st = self._writer.storage
            if st.chunk.bio.tell() >= self.chunk_size_bytes:
                st.close_chunk()
                st.bio.flush()

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        """Serialize a rosbags message object (of the topic's type) and write it."""
        conn = self._conns.get(topic)
        if conn is None:
            raise BagError(f"topic {topic!r} was not added to bag {str(self.path)!r}")
        self.write_raw(topic, t_ns, self.typestore.serialize_cdr(msg, conn.msgtype))

    def flush(self) -> int:
        """Make what was written so far survive a crash of this process; returns how many
        messages this flush secured."""
        st = self._writer.storage
        if st is None or self._unflushed == 0:
            return 0
        if self.storage == "mcap":
            if st.chunk.msgs:  # never close a chunk without messages (bad time range)
                st.close_chunk()
            st.bio.flush()
            if self.fsync:
                import os
                os.fsync(st.bio.fileno())
        else:
            st.conn.commit()
        n, self._unflushed = self._unflushed, 0
        return n

    def close(self) -> dict[str, int]:
        """Close the bag (index, summary, metadata.yaml); returns per-topic counts."""
        if not self.closed and self._opened:
            # rosbags 0.11 hard-codes 'ros_distro': 'rosbags' in Writer.close(), which writes
            # it twice: into the storage (storage.close(version, metadata_yaml): the MCAP
            # metadata record / the sqlite3 metadata table) and then into metadata.yaml. No
            # option sets it, so: the storage's close gets the metadata with the distribution
            # put in (an instance attribute shadowing the method, for this one call), and
            # metadata.yaml is rewritten after (atomically, as rosbags writes it).
            storage = self._writer.storage
            close_storage = storage.close
            storage.close = lambda version, metadata: close_storage(
                version, _with_ros_distro(metadata))
            self._writer.close()
            meta = self.path / "metadata.yaml"
            tmp = meta.with_suffix(".yaml.tmp")
            tmp.write_text(_with_ros_distro(meta.read_text("utf8"), "rosbag2_bagfile_information"),
                           "utf8")
            tmp.replace(meta)
        self.closed = True
        return dict(self.counts)

    def abort(self) -> None:
        """Close without index or metadata (what a crash leaves, minus unflushed data)."""
        if not self.closed and self._opened:
            self._writer.abort()
        self.closed = True


def _with_ros_distro(text: str, section: str | None = None) -> str:
    """rosbag2 metadata YAML ``text`` with ``ros_distro`` (in ``section``, if given) set to
    :func:`ros_distro`, dumped as rosbags dumps it (ruamel safe, block style)."""
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    doc = yaml.load(text)
    (doc[section] if section else doc)["ros_distro"] = ros_distro()
    out = StringIO()
    yaml.dump(doc, out)
    # rosbags strips the storage's copy (not metadata.yaml): keep each as it was.
    return out.getvalue() if text.endswith("\n") else out.getvalue().strip()


def write_bag(path: str | Path, records: Iterable[tuple[str, int, Any]], *,
              storage: str = "mcap", version: int = 9,
              msgtypes: Mapping[str, str] | None = None, typestore: Any = None
              ) -> dict[str, int]:
    """Write ``(topic, t_ns, msg)`` records (rosbags message objects, see the ``make_*``
    helpers) into a new closed bag; returns per-topic counts. A topic's type is taken from
    ``msgtypes``, else from the message (``__msgtype__``)."""
    with BagWriter(path, storage=storage, version=version, typestore=typestore) as w:
        for topic, t_ns, msg in records:
            if not w.has_topic(topic):
                msgtype = (msgtypes or {}).get(topic) or msg.__msgtype__
                w.add_topic(topic, msgtype)
            w.write(topic, t_ns, msg)
        return dict(w.counts)


def _time(t_ns: int, ts=None):
    ts = ts or jazzy_typestore()
    sec, nsec = ns_to_stamp(t_ns)
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _header(t_ns: int, frame_id: str = "", ts=None):
    ts = ts or jazzy_typestore()
    return ts.types["std_msgs/msg/Header"](stamp=_time(t_ns, ts), frame_id=frame_id)


def make_joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] = (),
                     velocity: Sequence[float] = (), effort: Sequence[float] = ()):
    """A rosbags sensor_msgs/msg/JointState stamped ``t_ns``."""
    ts = jazzy_typestore()
    return ts.types["sensor_msgs/msg/JointState"](
        header=_header(t_ns, ts=ts), name=list(names),
        position=np.ascontiguousarray(position, dtype=np.float64),
        velocity=np.ascontiguousarray(velocity, dtype=np.float64),
        effort=np.ascontiguousarray(effort, dtype=np.float64))


def make_joint_trajectory(t_ns: int, joint_names: Sequence[str], time_from_start_ns: Sequence[int],
                          positions: np.ndarray, velocities: np.ndarray | None = None):
    """A rosbags trajectory_msgs/msg/JointTrajectory: point k at ``t_ns +
    time_from_start_ns[k]`` with ``positions[k]`` (and ``velocities[k]``)."""
    ts = jazzy_typestore()
    point_t = ts.types["trajectory_msgs/msg/JointTrajectoryPoint"]
    duration_t = ts.types["builtin_interfaces/msg/Duration"]
    empty = np.zeros(0, dtype=np.float64)
    points = []
    for k, dt in enumerate(time_from_start_ns):
        sec, nsec = ns_to_stamp(dt)
        points.append(point_t(
            positions=np.ascontiguousarray(positions[k], dtype=np.float64),
            velocities=empty if velocities is None else np.ascontiguousarray(velocities[k],
                                                                              np.float64),
            accelerations=empty, effort=empty,
            time_from_start=duration_t(sec=sec, nanosec=nsec)))
    return ts.types["trajectory_msgs/msg/JointTrajectory"](
        header=_header(t_ns, ts=ts), joint_names=list(joint_names), points=points)


def make_diagnostic_array(t_ns: int, statuses: Sequence[tuple[str, int, str, Mapping[str, str]]]):
    """A rosbags diagnostic_msgs/msg/DiagnosticArray from (name, level, message, values)."""
    ts = jazzy_typestore()
    st_t = ts.types["diagnostic_msgs/msg/DiagnosticStatus"]
    kv_t = ts.types["diagnostic_msgs/msg/KeyValue"]
    status = [st_t(level=int(level), name=name, message=message, hardware_id="",
                   values=[kv_t(key=k, value=str(v)) for k, v in values.items()])
              for name, level, message, values in statuses]
    return ts.types["diagnostic_msgs/msg/DiagnosticArray"](header=_header(t_ns, ts=ts),
                                                          status=status)


def make_clock(t_ns: int):
    """A rosbags rosgraph_msgs/msg/Clock."""
    ts = jazzy_typestore()
    return ts.types["rosgraph_msgs/msg/Clock"](clock=_time(t_ns, ts))


# ---------------------------------------------------------------------------------------------
# Recovery after SIGKILL
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RecoveryReport:
    source: Path            # the storage file that was scanned
    output: Path            # the new, closed bag
    storage: str
    counts: dict[str, int]  # messages recovered per topic
    complete: bool          # the source was a complete file (MCAP footer found / nothing lost)
    dropped_bytes: int      # MCAP: bytes after the last complete record (0 for sqlite3)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class _McapScan:
    """What the complete records of a (possibly truncated) MCAP file hold."""

    schemas: dict[int, McapSchema] = field(default_factory=dict)
    channels: dict[int, McapChannel] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # (log ns, channel, CDR)
    complete: bool = False   # the footer was reached
    dropped_bytes: int = 0   # bytes after the last complete record (and the end magic)


def _scan_mcap(path: Path) -> _McapScan:
    """Read the records of ``path`` in order with the ``mcap`` package's StreamReader, which
    needs no summary, up to the footer or to the first truncated or damaged record.

    Measured against the hand-written scanner this replaced: the same schemas, channels,
    messages, ``complete`` and ``dropped_bytes`` on a 42 kB rosbags MCAP cut at every 3rd byte
    and at each of its last 80 (14 213 cuts); a 31 MB bag of 240 000 JointState messages takes
    1.4-1.6 s instead of 0.6-0.8 s (about 2.3x, ~6 us per message), acceptable for a one-off
    salvage. A file cut inside a record ends the library's loop with ``EndOfFile`` (a record's
    variable part, or the padding it skips) or ``struct.error`` (a fixed-size field cut short):
    both mean "truncated here". A chunk's records are yielded only once it was read whole."""
    scan = _McapScan()
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(_MAGIC))
        if len(head) < len(_MAGIC) and _MAGIC.startswith(head):
            # Killed before the first flush: Python's file buffer held even the start magic.
            scan.dropped_bytes = size
            return scan
        if head != _MAGIC:
            raise BagError(f"{str(path)!r} is not an MCAP file (bad start magic)")
        f.seek(0)
        end = len(_MAGIC)
        try:
            # validate_crcs: a chunk whose CRC is set and wrong is damaged (rosbags writes 0,
            # i.e. no CRC: then only truncation is detected, as before).
            for rec in StreamReader(f, validate_crcs=True).records:
                end = f.tell()  # a chunk's inner records are yielded after the whole chunk
                if isinstance(rec, McapMessage):
                    scan.messages.append((rec.log_time, rec.channel_id, rec.data))
                elif isinstance(rec, McapChannel):
                    scan.channels[rec.id] = rec
                elif isinstance(rec, McapSchema):
                    scan.schemas[rec.id] = rec
                elif isinstance(rec, McapFooter):
                    scan.complete = True
        except (EndOfFile, struct.error, CRCValidationError):
            pass  # truncated or damaged here: keep what came before
    scan.dropped_bytes = max(size - end - (len(_MAGIC) if scan.complete else 0), 0)
    return scan


def _qos_from_channel_metadata(meta: Mapping[str, str]) -> list[Qos]:
    """rosbag2's ``offered_qos_profiles`` of an MCAP channel ([] if absent or unreadable)."""
    try:
        return parse_qos(meta.get("offered_qos_profiles", ""))
    except (ReaderError, KeyError, TypeError):
        return []


def _rihs01(msgtype: str, encoding: str, msgdef: str) -> str:
    try:
        store = get_typestore(Stores.EMPTY)
        types = get_types_from_idl(msgdef) if encoding == "ros2idl" else \
            get_types_from_msg(msgdef, msgtype)
        store.register(types)
        return store.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001 - fall back to the Jazzy definition
        return jazzy_typestore().hash_rihs01(msgtype)


def _find_storage(src: Path) -> Path:
    if not src.exists():
        raise BagNotFoundError(f"bag path {str(src)!r} does not exist")
    if src.is_file():
        return src
    files = _storage_files(src)
    if not files:
        raise BagNotFoundError(f"bag path {str(src)!r} holds no .mcap or .db3 file")
    if len(files) > 1:
        raise BagError(f"bag path {str(src)!r} holds several storage files {files}; pass one")
    return files[0]


def recover_bag(src: str | Path, dst: str | Path | None = None) -> RecoveryReport:
    """Salvage the messages of a bag whose writer died (no metadata.yaml, MCAP without
    summary/footer, sqlite3 with a hot journal) into a new closed bag ``dst`` (default:
    ``<src>_recovered`` next to it), in the same storage format. The source is not modified.
    Also works on a complete bag (then it is a plain copy)."""
    src = Path(src)
    storage_file = _find_storage(src)
    dst = Path(dst) if dst is not None else src.with_name(src.name + "_recovered")
    if storage_file.suffix == ".mcap":
        scan = _scan_mcap(storage_file)
        with BagWriter(dst, storage="mcap") as w:
            topic_of: dict[int, str] = {}
            for cid, ch in sorted(scan.channels.items()):
                schema = scan.schemas.get(ch.schema_id)
                if ch.message_encoding != "cdr" or schema is None:
                    continue
                msgdef = schema.data.decode("utf-8")
                w.add_topic(ch.topic, schema.name, _qos_from_channel_metadata(ch.metadata),
                            msgdef=msgdef, rihs01=_rihs01(schema.name, schema.encoding, msgdef))
                topic_of[cid] = ch.topic
            scan.messages.sort(key=lambda m: m[0])
            for t_ns, cid, data in scan.messages:
                if cid in topic_of:
                    w.write_raw(topic_of[cid], t_ns, data)
            counts = dict(w.counts)
        return RecoveryReport(storage_file, dst, "mcap", counts, scan.complete,
                              scan.dropped_bytes)

    if storage_file.suffix != ".db3":
        raise BagError(f"{str(storage_file)!r}: expected a .mcap or .db3 storage file")
    with tempfile.TemporaryDirectory() as tmp:
        # Work on a copy so SQLite can roll the hot journal back without touching the source.
        for suffix in ("", "-journal", "-wal", "-shm"):
            f = storage_file.with_name(storage_file.name + suffix)
            if f.exists():
                shutil.copy2(f, Path(tmp) / f.name)
        had_journal = storage_file.with_name(storage_file.name + "-journal").exists()
        con = sqlite3.connect(Path(tmp) / storage_file.name)
        try:
            cur = con.cursor()
            tables = {r[0] for r in cur.execute("SELECT name FROM sqlite_master WHERE "
                                                "type='table'")}
            if not {"topics", "messages"} <= tables:
                raise BagError(f"{str(storage_file)!r}: not a rosbag2 sqlite3 database "
                               f"(tables {sorted(tables)})")
            defs: dict[str, tuple[str, str, str]] = {}
            if "message_definitions" in tables:
                for ttype, enc, text, digest in cur.execute(
                        "SELECT topic_type, encoding, encoded_message_definition, "
                        "type_description_hash FROM message_definitions"):
                    defs[ttype] = (enc, text, digest)
            topics = list(cur.execute("SELECT id, name, type, serialization_format, "
                                      "offered_qos_profiles FROM topics ORDER BY id"))
            with BagWriter(dst, storage="sqlite3") as w:
                name_of = {}
                for tid, name, ttype, fmt, qos in topics:
                    if fmt != "cdr":
                        continue
                    enc, text, digest = defs.get(ttype, ("", None, None))
                    try:
                        qos_list = parse_qos(qos) if qos else []
                    except ReaderError:
                        qos_list = []
                    if text:
                        w.add_topic(name, ttype, qos_list, msgdef=text,
                                    rihs01=digest or _rihs01(ttype, enc, text))
                    else:
                        w.add_topic(name, ttype, qos_list)
                    name_of[tid] = name
                for tid, t_ns, data in cur.execute(
                        "SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id"):
                    if tid in name_of:
                        w.write_raw(name_of[tid], t_ns, data)
                counts = dict(w.counts)
        finally:
            con.close()
    complete = (src / "metadata.yaml").exists() if src.is_dir() else not had_journal
    return RecoveryReport(storage_file, dst, "sqlite3", counts, complete and not had_journal, 0)
