"""conversions' hand-written CDR paths against the libraries, byte for byte, fuzzed.

What stays hand-written, and why, is in docs/HANDWRITTEN.md (figures: bench/bench_cdr.py).

Encoders (``encode_joint_state``, ``encode_trajectory`` and the in-place writers
``RawJointStateWriter``, ``RawCommandWriter``, ``RawTrajectoryWriter``, ``RawClockWriter``): the bytes equal rosbags' ``serialize_cdr`` exactly (zeroed
padding, exact length) and rclpy's ``serialize_message`` at every byte rclpy defines. Fast-CDR
leaves alignment padding uninitialised and appends spare bytes, so the bytes of rclpy's output
that ``deserialize_message`` ignores (found by changing each one and decoding again) and the
spare tail are not compared with rclpy.

Decoders (the template fast path of ``RawJointStateReader`` and ``read_command_raw``, the
strided path of ``read_trajectory_raw``, ``decode_clock``): on any input -- the writers' bytes,
rclpy's, arbitrary padding, mutated, truncated or extended buffers, stamps at the int32 /
uint32 bounds -- the serialized reader gives exactly what ``deserialize_message`` followed by
the message-path reader gives: the same values bit for bit, or MessageError with the same text.
Where rclpy refuses the bytes the reader raises MessageError, never anything else. Every test
here compares with a library, so a wrong byte or value fails it (see the self-checks at the end).
"""

from __future__ import annotations

import array
import functools
import math
import struct
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from gpcleg_ros import conversions as cv
from gpcleg_ros.bagio import jazzy_typestore

JOINTS = ("hip", "knee")
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
MAX_STAMP_NS = (2**31 - 1) * 10**9 + 999_999_999          # Time.sec = int32 max
MIN_DURATION_NS = -(2**31) * 10**9                        # Duration.sec = int32 min
MAX_DURATION_NS = (2**31 - 1) * 10**9 + 999_999_999

# Floats: every bit pattern (NaN payloads and signs, subnormals, -0.0) and the named specials.
SPECIALS = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, -2.225073858507201e-308,
            1.7976931348623157e308, math.inf, -math.inf, math.nan, -math.nan, 1.0, -400.0]
floats = st.one_of(
    st.sampled_from(SPECIALS),
    st.floats(width=64, allow_nan=True, allow_infinity=True),
    st.integers(0, 2**64 - 1).map(lambda b: struct.unpack("<d", struct.pack("<Q", b))[0]))
finite = st.floats(width=64, allow_nan=False, allow_infinity=False)
# Any text a CDR string can hold (rclpy cuts at NUL, UTF-8 has no surrogates).
text = st.text(alphabet=st.characters(codec="utf-8", exclude_characters="\x00"), max_size=10)
names_mix = st.lists(st.sampled_from(["hip", "knee", "ankle", "", "HIP", "hip ", "knee\u00e9",
                                      "\u819d"]), max_size=4)
stamps_ns = st.one_of(st.sampled_from([0, 1, 999_999_999, 10**9, MAX_STAMP_NS]),
                      st.integers(0, MAX_STAMP_NS))
durations_ns = st.one_of(st.sampled_from([MIN_DURATION_NS, -1, 0, 1, MAX_DURATION_NS]),
                         st.integers(MIN_DURATION_NS, MAX_DURATION_NS))
# Raw stamp fields at and around their type bounds (int32 sec, uint32 nanosec).
raw_sec = st.one_of(st.sampled_from([-(2**31), -1, 0, 1, 2**31 - 1]),
                    st.integers(-(2**31), 2**31 - 1))
raw_nanosec = st.one_of(st.sampled_from([0, 999_999_999, 10**9, 2**31, 2**32 - 1]),
                        st.integers(0, 2**32 - 1))


# ---- helpers -------------------------------------------------------------------------------
def canon(x: object) -> object:
    """Message fields, sample arrays or plain values as comparable data, floats by their bits."""
    if hasattr(x, "get_fields_and_field_types"):
        return tuple(canon(getattr(x, f)) for f in x.get_fields_and_field_types())
    if isinstance(x, (array.array, np.ndarray)):
        return (np.asarray(x).dtype.str, bytes(np.ascontiguousarray(x).tobytes()))
    if isinstance(x, (list, tuple)):
        return tuple(canon(v) for v in x)
    if isinstance(x, float):
        return struct.pack("<d", x)
    if isinstance(x, cv.JointStateSample):
        return ("state", x.stamp_ns, canon(x.position), canon(x.velocity), canon(x.effort))
    if isinstance(x, cv.Command):
        return ("command", x.stamp_ns, canon(x.value))
    if isinstance(x, cv.ReferenceSegment):
        return ("reference", x.stamp_ns, canon(x.times_ns), canon(x.positions),
                canon(x.velocities))
    return x


def _unchanged(data: bytes, cls: type, i: int, ref: object) -> bool:
    """True when changing byte ``i`` of ``data`` leaves rclpy's decoded message ``ref``."""
    b = bytearray(data)
    b[i] ^= 0xA5
    try:
        return canon(deserialize_message(bytes(b), cls)) == ref
    except RuntimeError:
        return False


def ignored_by_rclpy(data: bytes, cls: type, only_zero: bool = False) -> frozenset[int]:
    """Positions of ``data`` that ``deserialize_message`` does not read (alignment padding,
    encapsulation options, spare tail): changing one leaves the decoded message the same.
    ``only_zero``: look at the zero bytes only (where our writers' padding is)."""
    ref = canon(deserialize_message(data, cls))
    return frozenset(i for i in range(len(data))
                     if (data[i] == 0 or not only_zero) and _unchanged(data, cls, i, ref))


def assert_same_as_rclpy(ours: bytes, theirs: bytes, cls: type) -> None:
    """``ours`` equals rclpy's ``theirs`` at every byte rclpy reads: each byte where they
    differ is one rclpy ignores, and rclpy's spare tail past our exact length is not part of
    the message."""
    ours, theirs = bytes(ours), bytes(theirs)
    assert len(theirs) >= len(ours), (len(theirs), len(ours))
    ref = canon(deserialize_message(theirs, cls))
    assert canon(deserialize_message(theirs[:len(ours)], cls)) == ref
    diff = [i for i in range(len(ours)) if ours[i] != theirs[i]]
    read = [i for i in diff if not _unchanged(theirs, cls, i, ref)]
    assert not read, f"bytes differ at {read[:8]}: ours {ours.hex()}, rclpy {theirs.hex()}"


@functools.lru_cache(maxsize=1)
def _ts():
    return jazzy_typestore()


def rosbags_bytes(kind: str, **f) -> bytes:
    """rosbags' serialize_cdr of a JointState / JointTrajectory / Clock built from ``f``."""
    ts = _ts()
    t = ts.types
    Time = t["builtin_interfaces/msg/Time"]
    if kind == "clock":
        sec, ns = divmod(f["stamp_ns"], 10**9)
        return bytes(ts.serialize_cdr(t["rosgraph_msgs/msg/Clock"](clock=Time(sec=sec, nanosec=ns)),
                                      "rosgraph_msgs/msg/Clock"))
    sec, ns = divmod(f["stamp_ns"], 10**9)
    header = t["std_msgs/msg/Header"](stamp=Time(sec=sec, nanosec=ns),
                                      frame_id=f.get("frame_id", ""))
    if kind == "state":
        msg = t["sensor_msgs/msg/JointState"](
            header=header, name=list(f["names"]),
            **{k: np.array(f[k], dtype=np.float64) for k in ("position", "velocity", "effort")})
        return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    Duration = t["builtin_interfaces/msg/Duration"]
    pts = []
    for k, tfs in enumerate(f["tfs"]):
        s, n = divmod(tfs, 10**9)
        pts.append(t["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.array(f["positions"][k], dtype=np.float64),
            velocities=np.array(f["velocities"][k], dtype=np.float64),
            accelerations=np.zeros(0), effort=np.zeros(0),
            time_from_start=Duration(sec=s, nanosec=n)))
    msg = t["trajectory_msgs/msg/JointTrajectory"](header=header, joint_names=list(f["names"]),
                                                   points=pts)
    return bytes(ts.serialize_cdr(msg, "trajectory_msgs/msg/JointTrajectory"))


def rclpy_state(stamp_ns: int, names, position, velocity, effort, frame_id: str = ""
                ) -> JointState:
    msg = JointState(name=list(names), position=list(position), velocity=list(velocity),
                     effort=list(effort))
    msg.header.frame_id = frame_id
    cv.ns_to_time(stamp_ns, msg.header.stamp)
    return msg


def rclpy_trajectory(stamp_ns: int, names, tfs, positions, velocities, frame_id: str = ""
                     ) -> JointTrajectory:
    msg = JointTrajectory(joint_names=list(names))
    msg.header.frame_id = frame_id
    cv.ns_to_time(stamp_ns, msg.header.stamp)
    msg.points = [JointTrajectoryPoint(positions=list(p), velocities=list(v),
                                       time_from_start=cv.ns_to_duration(t))
                  for t, p, v in zip(tfs, positions, velocities)]
    return msg


def outcome(fn: Callable[[], object]) -> tuple:
    """("ok", canonical result) or ("error", text); anything but MessageError propagates."""
    try:
        return ("ok", canon(fn()))
    except cv.MessageError as exc:
        return ("error", str(exc))


def library_outcome(data: bytes, cls: type, read: Callable[[object], object]) -> tuple:
    """``read(deserialize_message(data))`` as an outcome; ("refused",) when rclpy refuses."""
    try:
        msg = deserialize_message(bytes(data), cls)
    except RuntimeError:
        return ("refused",)
    return outcome(lambda: read(msg))


def assert_agrees(ours: tuple, lib: tuple) -> None:
    if lib == ("refused",):
        assert ours[0] == "error", f"accepted what rclpy cannot deserialize: {ours}"
    else:
        assert ours == lib


def state_readers(joints: Sequence[str], require_effort: bool):
    raw = cv.RawJointStateReader(joints, require_effort=require_effort)
    msg = cv.JointStateReader(joints, require_effort=require_effort)
    return raw.read, msg.read


def check_state_bytes(data: bytes, joints: Sequence[str] = JOINTS) -> None:
    for require_effort in (True, False):
        raw, msg = state_readers(joints, require_effort)
        assert_agrees(outcome(lambda: raw(bytes(data))),
                      library_outcome(data, JointState, msg))


def check_command_bytes(data: bytes, joint: str = "hip", max_abs: float = 100.0) -> None:
    assert_agrees(outcome(lambda: cv.read_command_raw(bytes(data), joint, max_abs, "N m")),
                  library_outcome(data, JointState,
                                  lambda m: cv.read_command(m, joint, max_abs, "N m")))


def check_trajectory_bytes(data: bytes, joints: Sequence[str] = JOINTS) -> None:
    for exact in (False, True):
        assert_agrees(outcome(lambda: cv.read_trajectory_raw(bytes(data), joints, exact)),
                      library_outcome(data, JointTrajectory,
                                      lambda m: cv.read_trajectory(m, joints, exact)))


def check_clock_bytes(data: bytes) -> None:
    assert_agrees(outcome(lambda: cv.decode_clock(bytes(data))),
                  library_outcome(data, Clock, lambda m: cv.time_to_ns(m.clock, "clock")))


def mutate(data: bytes, ops: list[tuple[int, int, bytes]]) -> bytes:
    """Apply (kind, position, payload) edits: 0 overwrite, 1 truncate, 2 append, 3 a uint32
    count at an aligned position, 4 insert."""
    b = bytearray(data)
    for kind, pos, payload in ops:
        p = pos % (len(b) + 1)
        if kind == 0:
            b[p:p + len(payload)] = payload
            del b[len(data):]  # keep the length
        elif kind == 1:
            del b[p:]
        elif kind == 2:
            b += payload
        elif kind == 3 and len(b) >= 8:
            q = 4 + ((p - 4) // 4 * 4 if p >= 4 else 0)
            q = min(q, len(b) - 4)
            count = (0xFFFFFFFF, 2**31, 65537, 1000, 3, 2, 1, 0)[payload[0] % 8 if payload else 0]
            b[q:q + 4] = struct.pack("<I", count)
        elif kind == 4:
            b[p:p] = payload
    return bytes(b)


mutations = st.lists(st.tuples(st.integers(0, 4), st.integers(0, 4000),
                               st.binary(min_size=1, max_size=8)), min_size=1, max_size=3)


# ---- encoders: JointState ------------------------------------------------------------------
@FUZZ
@given(names=st.lists(text, max_size=4), pos=st.lists(floats, max_size=4),
       vel=st.lists(floats, max_size=4), eff=st.lists(floats, max_size=4), frame=text,
       stamp=stamps_ns)
def test_encode_joint_state_byte_for_byte(names, pos, vel, eff, frame, stamp) -> None:
    ours, offsets = cv.encode_joint_state(stamp, names, pos, vel, eff, frame)
    assert bytes(ours) == rosbags_bytes("state", stamp_ns=stamp, names=names, position=pos,
                                        velocity=vel, effort=eff, frame_id=frame)
    assert_same_as_rclpy(ours, serialize_message(rclpy_state(stamp, names, pos, vel, eff, frame)),
                         JointState)
    # The offsets the in-place writers patch point at the stamp and the doubles.
    assert offsets["stamp"] == 4
    assert struct.unpack_from("<iI", ours, 4) == divmod(stamp, 10**9)
    for key, values in (("position", pos), ("velocity", vel), ("effort", eff)):
        if values:
            got = np.frombuffer(ours, "<f8", len(values), offsets[key])
            assert got.tobytes() == np.array(values, dtype=np.float64).tobytes()
        else:
            assert key not in offsets


@FUZZ
@given(names=st.lists(text, min_size=1, max_size=3, unique=True),
       fields=st.lists(st.sampled_from(["position", "velocity", "effort"]), unique=True),
       frame=text, fills=st.lists(st.tuples(stamps_ns, st.lists(floats, min_size=9, max_size=9)),
                                  min_size=1, max_size=3))
def test_raw_joint_state_writer_byte_for_byte(names, fields, frame, fills) -> None:
    w = cv.RawJointStateWriter(names, fields=fields, frame_id=frame)
    n = len(names)
    for stamp, v in fills:          # refilled in place: each output is the library's
        arrays = {k: (v[3 * i:3 * i + n] if k in fields else [])
                  for i, k in enumerate(("position", "velocity", "effort"))}
        data = w.fill(stamp, *(np.array(arrays[k]) for k in ("position", "velocity", "effort")))
        assert isinstance(data, bytes) and data == w.data
        assert data == rosbags_bytes("state", stamp_ns=stamp, names=names, frame_id=frame,
                                     **arrays)
        assert_same_as_rclpy(data, serialize_message(rclpy_state(
            stamp, names, arrays["position"], arrays["velocity"], arrays["effort"], frame)),
            JointState)


@FUZZ
@given(joint=text, fills=st.lists(st.tuples(stamps_ns, floats), min_size=1, max_size=3))
def test_raw_command_writer_byte_for_byte(joint, fills) -> None:
    w = cv.RawCommandWriter(joint)
    ref = cv.CommandWriter(joint)
    for stamp, value in fills:
        data = w.fill(stamp, value)
        assert data == rosbags_bytes("state", stamp_ns=stamp, names=[joint], position=[],
                                     velocity=[], effort=[value])
        assert_same_as_rclpy(data, serialize_message(ref.fill(stamp, value)), JointState)


@FUZZ
@given(stamp=stamps_ns)
def test_clock_writer_is_exact(stamp) -> None:
    """/clock's 12 bytes are exactly both libraries' (rosbags refuses more than 3 spare bytes
    when the analysis reads a bag; a Clock has no padding, so rclpy's are all defined)."""
    data = cv.RawClockWriter().fill(stamp)
    assert data == rosbags_bytes("clock", stamp_ns=stamp)
    assert data == serialize_message(Clock(clock=cv.ns_to_time(stamp)))
    assert cv.decode_clock(data) == stamp


@pytest.mark.parametrize("stamp", [-1, MAX_STAMP_NS + 1, -(2**31) * 10**9, 2**63])
def test_writers_refuse_stamps_outside_time(stamp: int) -> None:
    with pytest.raises(cv.MessageError):
        cv.RawJointStateWriter(JOINTS).fill(stamp, np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(cv.MessageError):
        cv.RawCommandWriter("hip").fill(stamp, 0.0)
    with pytest.raises(cv.MessageError):
        cv.RawClockWriter().fill(stamp)
    with pytest.raises(cv.MessageError):
        cv.RawTrajectoryWriter(JOINTS, 2).fill(stamp, [0, 1], np.zeros((2, 2)),
                                               np.zeros((2, 2)))
    with pytest.raises(cv.MessageError):
        cv.encode_joint_state(stamp, JOINTS, [], [], [])


@pytest.mark.parametrize("name", ["hi\x00p", "\x00", "\ud800"])
def test_encoders_refuse_strings_cdr_cannot_hold(name: str) -> None:
    """rclpy would cut at the NUL or fail: no encoder writes what no library reads back."""
    with pytest.raises(cv.MessageError):
        cv.encode_joint_state(0, [name], [], [], [])
    with pytest.raises(cv.MessageError):
        cv.RawJointStateWriter(JOINTS, frame_id=name)
    with pytest.raises(cv.MessageError):
        cv.RawTrajectoryWriter([name, "knee"], 2)


# ---- encoders: DiagnosticArray -------------------------------------------------------------
diag_values = st.one_of(floats, st.booleans(), st.integers(-2**70, 2**70), text,
                        st.lists(floats, max_size=3))
diag_statuses = st.lists(st.builds(
    cv.Status, name=text, level=st.sampled_from([cv.OK, cv.WARN, cv.ERROR, cv.STALE]),
    message=text, values=st.dictionaries(text, diag_values, max_size=5), hardware_id=text),
    max_size=4)


def rosbags_diagnostics(stamp_ns: int, statuses: Sequence[cv.Status]) -> bytes:
    """rosbags' serialize_cdr of the DiagnosticArray ``status_message`` describes."""
    ts = _ts()
    t = ts.types
    sec, ns = divmod(stamp_ns, 10**9)
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns),
                                      frame_id="")
    sts = []
    for s in statuses:
        m = cv.status_message(s)
        sts.append(t["diagnostic_msgs/msg/DiagnosticStatus"](
            level=int.from_bytes(m.level, "little"), name=m.name, message=m.message,
            hardware_id=m.hardware_id,
            values=[t["diagnostic_msgs/msg/KeyValue"](key=kv.key, value=kv.value)
                    for kv in m.values]))
    return bytes(ts.serialize_cdr(t["diagnostic_msgs/msg/DiagnosticArray"](header=header,
                                                                            status=sts),
                                  "diagnostic_msgs/msg/DiagnosticArray"))


@FUZZ
@given(stamp=stamps_ns, statuses=diag_statuses)
def test_diagnostics_encoder_byte_for_byte(stamp, statuses) -> None:
    """The reports the nodes publish raw are the messages they describe: rosbags' bytes
    exactly, rclpy's at every byte rclpy reads, and rclpy reads back the same message."""
    data = cv.encode_diagnostic_array(stamp, statuses)
    assert data == rosbags_diagnostics(stamp, statuses)
    msg = cv.diagnostic_array(stamp, [cv.status_message(s) for s in statuses])
    assert_same_as_rclpy(data, serialize_message(msg), DiagnosticArray)
    assert deserialize_message(data, DiagnosticArray) == msg


@pytest.mark.parametrize("field", ["name", "message", "hardware_id", "key", "value"])
@pytest.mark.parametrize("bad", ["a\x00b", "\ud800"])
def test_diagnostics_encoder_refuses_strings_cdr_cannot_hold(field: str, bad: str) -> None:
    f = {"name": "n", "message": "m", "hardware_id": "h"}
    values: dict[str, object] = {"k": 1.0}
    if field in f:
        f[field] = bad
    elif field == "key":
        values = {bad: 1.0}
    else:
        values = {"k": bad}
    with pytest.raises(cv.MessageError, match="CDR strings cannot hold|not encodable"):
        cv.encode_diagnostic_array(0, [cv.Status(f["name"], cv.OK, f["message"], values,
                                                 f["hardware_id"])])


def test_diagnostics_encoder_refuses_a_bad_level() -> None:
    with pytest.raises(cv.MessageError, match="diagnostic level"):
        cv.encode_diagnostic_array(0, [cv.Status("n", 7, "m", {})])


# ---- encoders: JointTrajectory -------------------------------------------------------------
@st.composite
def trajectories(draw, max_points: int = 6):
    names = draw(st.lists(text, min_size=1, max_size=3, unique=True))
    n = draw(st.integers(2, max_points))
    nj = len(names)
    return dict(stamp_ns=draw(stamps_ns), names=names, frame_id=draw(text),
                tfs=draw(st.lists(durations_ns, min_size=n, max_size=n)),
                positions=draw(st.lists(st.lists(floats, min_size=nj, max_size=nj),
                                        min_size=n, max_size=n)),
                velocities=draw(st.lists(st.lists(floats, min_size=nj, max_size=nj),
                                         min_size=n, max_size=n)))


def _check_trajectory_encoders(f: dict) -> None:
    pos, vel = np.array(f["positions"]), np.array(f["velocities"])
    want = rosbags_bytes("trajectory", **f)
    ours = cv.encode_trajectory(f["stamp_ns"], f["names"], f["tfs"], pos, vel, f["frame_id"])
    assert bytes(ours) == want
    w = cv.RawTrajectoryWriter(f["names"], len(f["tfs"]), f["frame_id"])
    w.fill(0, [0] * len(f["tfs"]), np.zeros_like(pos), np.zeros_like(vel))   # then refilled
    data = w.fill(f["stamp_ns"], f["tfs"], pos, vel)
    assert data == want and data == w.data
    assert_same_as_rclpy(data, serialize_message(rclpy_trajectory(
        f["stamp_ns"], f["names"], f["tfs"], f["positions"], f["velocities"], f["frame_id"])),
        JointTrajectory)


@FUZZ
@given(f=trajectories())
def test_trajectory_encoders_byte_for_byte(f) -> None:
    _check_trajectory_encoders(f)


@pytest.mark.parametrize("n", [33, 53])             # the two shipped configs
@pytest.mark.parametrize("frame_id", ["", "a"])     # both alignments of the first point
def test_trajectory_encoders_byte_for_byte_at_the_shipped_sizes(n: int, frame_id: str) -> None:
    rng = np.random.default_rng(n)
    _check_trajectory_encoders(dict(
        stamp_ns=1_765_000_000 * 10**9 + 123, names=list(JOINTS), frame_id=frame_id,
        tfs=[(i - 1) * 20_000_000 for i in range(n)],
        positions=rng.normal(size=(n, 2)).tolist(), velocities=rng.normal(size=(n, 2)).tolist()))


@pytest.mark.parametrize("tfs", [MIN_DURATION_NS - 1, MAX_DURATION_NS + 1])
def test_trajectory_writers_refuse_durations_outside_int32(tfs: int) -> None:
    with pytest.raises(cv.MessageError, match="overflows Duration.sec"):
        cv.RawTrajectoryWriter(JOINTS, 2).fill(0, [0, tfs], np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(cv.MessageError, match="overflows Duration.sec"):
        cv.encode_trajectory(0, JOINTS, [0, tfs], np.zeros((2, 2)), np.zeros((2, 2)))


# ---- decoders: JointState and command ------------------------------------------------------
def _with_padding(data: bytes, cls: type, junk: bytes) -> bytes:
    """``data`` with the bytes rclpy ignores (but the encapsulation) set from ``junk``."""
    b = bytearray(data)
    for k, i in enumerate(sorted(ignored_by_rclpy(data, cls, only_zero=True))):
        if i >= 4 and junk:
            b[i] = junk[k % len(junk)]
    return bytes(b)


@FUZZ
@given(stamp=stamps_ns, v=st.lists(floats, min_size=6, max_size=6),
       junk=st.binary(min_size=1, max_size=16))
def test_state_reader_on_writer_bytes_any_padding(stamp, v, junk) -> None:
    """The plant's bytes, and the same with arbitrary padding (a message-object publisher
    through Fast-CDR): fast path or not, what rclpy + the message reader give."""
    data = cv.RawJointStateWriter(JOINTS).fill(stamp, np.array(v[:2]), np.array(v[2:4]),
                                               np.array(v[4:]))
    padded = _with_padding(data, JointState, junk)
    for b in (data, padded):
        check_state_bytes(b)
    if all(math.isfinite(x) for x in v):     # and it is the fast path that reads them
        r = cv.RawJointStateReader(JOINTS)
        assert r._tmpl.match(data) and r._tmpl.match(padded)


@FUZZ
@given(stamp=stamps_ns, value=floats, junk=st.binary(min_size=1, max_size=8),
       joint=st.sampled_from(JOINTS), max_abs=st.sampled_from([math.inf, 100.0, 1.0, 0.0]))
def test_command_reader_on_writer_bytes_any_padding(stamp, value, junk, joint, max_abs) -> None:
    data = cv.RawCommandWriter(joint).fill(stamp, value)
    padded = _with_padding(data, JointState, junk)
    theirs = serialize_message(cv.CommandWriter(joint).fill(stamp, value))
    for b in (data, padded, theirs):
        for reader_joint in JOINTS:
            check_command_bytes(b, reader_joint, max_abs)
    assert cv._COMMAND_TEMPLATES[joint].match(padded)


@FUZZ
@given(names=names_mix, pos=st.lists(floats, max_size=3), vel=st.lists(floats, max_size=3),
       eff=st.lists(floats, max_size=3), frame=text, sec=raw_sec, nanosec=raw_nanosec)
def test_state_and_command_readers_on_any_message(names, pos, vel, eff, frame, sec,
                                                  nanosec) -> None:
    """Any JointState rclpy serializes (any names, lengths including empty arrays, unicode,
    stamps at the int32 / uint32 bounds): the serialized readers agree with the library."""
    msg = JointState(name=names, position=pos, velocity=vel, effort=eff)
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    data = serialize_message(msg)
    check_state_bytes(data)
    check_command_bytes(data)
    # The same fields with our padding and exact length, as a raw writer would put them.
    exact = bytearray(cv.encode_joint_state(0, names, pos, vel, eff, frame)[0])
    struct.pack_into("<iI", exact, 4, sec, nanosec)
    check_state_bytes(bytes(exact))
    check_command_bytes(bytes(exact))


@FUZZ
@given(stamp=stamps_ns, v=st.lists(floats, min_size=6, max_size=6), ops=mutations)
def test_state_reader_on_malformed_bytes(stamp, v, ops) -> None:
    good = cv.RawJointStateWriter(JOINTS).fill(stamp, np.array(v[:2]), np.array(v[2:4]),
                                               np.array(v[4:]))
    check_state_bytes(mutate(good, ops))


@FUZZ
@given(stamp=stamps_ns, value=floats, ops=mutations)
def test_command_reader_on_malformed_bytes(stamp, value, ops) -> None:
    check_command_bytes(mutate(cv.RawCommandWriter("hip").fill(stamp, value), ops))


@FUZZ
@given(data=st.binary(max_size=120))
def test_readers_on_arbitrary_bytes(data: bytes) -> None:
    check_state_bytes(data)
    check_command_bytes(data)
    check_clock_bytes(data)
    check_trajectory_bytes(data)


@FUZZ
@given(sec=raw_sec, nanosec=raw_nanosec, v=st.lists(finite, min_size=6, max_size=6),
       value=finite)
def test_state_and_command_fast_paths_at_the_stamp_bounds(sec, nanosec, v, value) -> None:
    """The writers' layout (the fast path) with raw stamps at and around the int32 / uint32
    bounds: refused exactly where the library path refuses, with its text."""
    state = bytearray(cv.RawJointStateWriter(JOINTS).fill(0, np.array(v[:2]), np.array(v[2:4]),
                                                          np.array(v[4:])))
    cmd = bytearray(cv.RawCommandWriter("hip").fill(0, value))
    for b in (state, cmd):
        struct.pack_into("<iI", b, 4, sec, nanosec)
    check_state_bytes(bytes(state))
    check_command_bytes(bytes(cmd), max_abs=math.inf)
    ok = sec >= 0 and nanosec < 10**9
    assert outcome(lambda: cv.RawJointStateReader(JOINTS).read(bytes(state)))[0] == \
        ("ok" if ok else "error")


SEC_BOUNDS = [-(2**31), -1, 0, 1, 2**31 - 1]
NANOSEC_BOUNDS = [0, 999_999_999, 10**9, 2**31, 2**32 - 1]


@pytest.mark.parametrize("sec", SEC_BOUNDS)
@pytest.mark.parametrize("nanosec", NANOSEC_BOUNDS)
def test_fast_paths_at_every_stamp_bound(sec: int, nanosec: int) -> None:
    """Every pair of bounds, deterministically, on the fast paths (writers' layouts with
    small finite values): state, command, the reference's header stamp and a point's
    time_from_start."""
    state = bytearray(cv.RawJointStateWriter(JOINTS).fill(0, np.full(2, 0.5), np.ones(2),
                                                          np.ones(2)))
    cmd = bytearray(cv.RawCommandWriter("hip").fill(0, 1.5))
    for b in (state, cmd):
        struct.pack_into("<iI", b, 4, sec, nanosec)
    check_state_bytes(bytes(state))
    check_command_bytes(bytes(cmd))
    ok = sec >= 0 and nanosec < 10**9
    assert outcome(lambda: cv.read_command_raw(bytes(cmd), "hip"))[0] == \
        ("ok" if ok else "error")
    for where in ("header", "point"):
        msg = rclpy_trajectory(10**9, JOINTS, [0, 10**7, 2 * 10**7], np.zeros((3, 2)),
                               np.ones((3, 2)))
        stamp = msg.header.stamp if where == "header" else msg.points[2].time_from_start
        stamp.sec, stamp.nanosec = sec, nanosec
        data = serialize_message(msg)
        check_trajectory_bytes(data)
        assert cv._read_uniform(data, JOINTS) is None or ok


@pytest.mark.parametrize("new", [b"hipX", b"hi\x00\x00", b"\xffip\x00"])
def test_state_and_command_strings_the_libraries_read_differently(new: bytes) -> None:
    """Regression: the hand-written general decoder read a name 'hipX' without its NUL as
    'hip' and accepted the message (rclpy reads 'hipX'); rclpy reads them now."""
    state = cv.RawJointStateWriter(JOINTS).fill(5, np.ones(2), np.ones(2), np.ones(2))
    cmd = cv.RawCommandWriter("hip").fill(5, 1.0)
    bad_state, bad_cmd = _string_at(state, b"hip", new), _string_at(cmd, b"hip", new)
    check_state_bytes(bad_state)
    check_command_bytes(bad_cmd)
    with pytest.raises(cv.MessageError):
        cv.RawJointStateReader(JOINTS).read(bad_state)
    with pytest.raises(cv.MessageError):
        cv.read_command_raw(bad_cmd, "hip")


def test_every_truncation_is_refused() -> None:
    """A writer's output cut anywhere is refused with MessageError (its length is exact)."""
    state = cv.RawJointStateWriter(JOINTS).fill(5, np.ones(2), np.ones(2), np.ones(2))
    cmd = cv.RawCommandWriter("hip").fill(5, 1.0)
    clock = cv.RawClockWriter().fill(5)
    ref = cv.RawTrajectoryWriter(JOINTS, 5).fill(10**9, [i * 10**7 for i in range(5)],
                                                 np.ones((5, 2)), np.ones((5, 2)))
    reads = [(state, lambda b: cv.RawJointStateReader(JOINTS).read(b)),
             (state, lambda b: cv.RawJointStateReader(JOINTS, require_effort=False).read(b)),
             (cmd, lambda b: cv.read_command_raw(b, "hip")), (clock, cv.decode_clock),
             (ref, lambda b: cv.read_trajectory_raw(b, JOINTS))]
    for data, read in reads:
        read(data)                                     # the whole message is fine
        for cut in range(len(data)):
            with pytest.raises(cv.MessageError):
                read(data[:cut])


# ---- decoders: Clock -----------------------------------------------------------------------
@FUZZ
@given(sec=raw_sec, nanosec=raw_nanosec, tail=st.binary(max_size=6), head=st.binary(min_size=4,
                                                                                    max_size=4))
def test_clock_decoder_at_the_bounds(sec, nanosec, tail, head) -> None:
    data = cv.CDR_LE_HEADER + struct.pack("<iI", sec, nanosec)
    check_clock_bytes(data)
    check_clock_bytes(data + tail)
    check_clock_bytes(head + data[4:])
    ok = sec >= 0 and nanosec < 10**9
    assert outcome(lambda: cv.decode_clock(data))[0] == ("ok" if ok else "error")


# ---- decoders: JointTrajectory -------------------------------------------------------------
@FUZZ
@given(f=trajectories(max_points=4), junk=st.binary(min_size=1, max_size=8), joints=st.sampled_from(
    [JOINTS, ("knee", "hip"), ("hip",)]))
def test_trajectory_reader_on_writer_bytes_any_padding(f, junk, joints) -> None:
    """Uniform references with any names, values, stamps and offsets (the strided fast path
    or not): what rclpy + read_trajectory give, also with arbitrary padding."""
    f["names"] = list(dict.fromkeys(list(joints) + f["names"]))[:3]
    nj = len(f["names"])
    f["positions"] = [(p * nj)[:nj] for p in f["positions"]]
    f["velocities"] = [(v * nj)[:nj] for v in f["velocities"]]
    data = cv.RawTrajectoryWriter(f["names"], len(f["tfs"]), f["frame_id"]).fill(
        f["stamp_ns"], f["tfs"], np.array(f["positions"]), np.array(f["velocities"]))
    for b in (data, _with_padding(data, JointTrajectory, junk)):
        check_trajectory_bytes(b, joints)


@FUZZ
@given(names=st.lists(st.sampled_from(["hip", "knee", "x", ""]), max_size=3), frame=text,
       sec=raw_sec, nanosec=raw_nanosec,
       points=st.lists(st.tuples(durations_ns, st.lists(floats, max_size=3),
                                 st.lists(floats, max_size=3), st.lists(finite, max_size=1)),
                       max_size=5))
def test_trajectory_reader_on_any_message(names, frame, sec, nanosec, points) -> None:
    msg = JointTrajectory(joint_names=names)
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    for t, p, v, a in points:
        msg.points.append(JointTrajectoryPoint(positions=p, velocities=v, accelerations=a,
                                               time_from_start=cv.ns_to_duration(t)))
    check_trajectory_bytes(serialize_message(msg))


@FUZZ
@given(sec=raw_sec, nanosec=raw_nanosec,
       tfs=st.lists(st.tuples(raw_sec, raw_nanosec), min_size=2, max_size=5),
       v=st.lists(finite, min_size=20, max_size=20))
def test_trajectory_reader_stamps_at_the_bounds(sec, nanosec, tfs, v) -> None:
    """Uniform references (the strided path) with the header stamp and every time_from_start
    at and around the int32 / uint32 bounds, written by rclpy."""
    msg = JointTrajectory(joint_names=list(JOINTS))
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    for k, (s_, ns) in enumerate(tfs):
        pt = JointTrajectoryPoint(positions=v[4 * k:4 * k + 2], velocities=v[4 * k + 2:4 * k + 4])
        pt.time_from_start.sec, pt.time_from_start.nanosec = s_, ns
        msg.points.append(pt)
    check_trajectory_bytes(serialize_message(msg))


@FUZZ
@given(n=st.integers(2, 6), v=st.lists(floats, min_size=24, max_size=24), ops=mutations)
def test_trajectory_reader_on_malformed_bytes(n, v, ops) -> None:
    vals = np.array(v[:4 * n]).reshape(n, 2, 2)
    good = cv.RawTrajectoryWriter(JOINTS, n).fill(10**9, [i * 10**7 for i in range(n)],
                                                  vals[:, 0], vals[:, 1])
    check_trajectory_bytes(mutate(good, ops))


def _string_at(data: bytes, text_: bytes, new: bytes) -> bytes:
    """Replace the CDR string ``text_`` (with its length and NUL) by raw ``new`` (length and
    bytes as given: no NUL added), keeping the total length."""
    old = struct.pack("<I", len(text_) + 1) + text_ + b"\x00"
    i = data.index(old)
    assert len(new) == len(text_) + 1
    return data[:i] + struct.pack("<I", len(new)) + new + data[i + len(old):]


@pytest.mark.parametrize("new", [b"hipX", b"hi\x00\x00", b"\xffip\x00"])
@pytest.mark.parametrize("exact", [False, True])
def test_trajectory_strings_the_libraries_read_differently(new: bytes, exact: bool) -> None:
    """Regression: the strided path read a 4-byte string 'hipX' (no NUL) as 'hip' and took the
    reference, while rclpy reads 'hipX' (rosbags refuses it). Such strings go to rclpy now."""
    good = cv.RawTrajectoryWriter(JOINTS, 3).fill(10**9, [0, 10**7, 2 * 10**7],
                                                  np.zeros((3, 2)), np.zeros((3, 2)))
    bad = _string_at(good, b"hip", new)
    check_trajectory_bytes(bad)
    with pytest.raises(cv.MessageError):
        cv.read_trajectory_raw(bad, JOINTS, exact)


def test_trajectory_inner_nul_duplicates_are_refused() -> None:
    """['hip', 'knee', 'x\\0a', 'x\\0b']: rclpy reads the last two as 'x', a duplicate."""
    w = cv.RawTrajectoryWriter(["hip", "knee", "xya", "xyb"], 2)
    data = w.fill(0, [0, 1], np.zeros((2, 4)), np.zeros((2, 4)))
    data = data.replace(b"xya\x00", b"x\x00a\x00").replace(b"xyb\x00", b"x\x00b\x00")
    check_trajectory_bytes(data)
    with pytest.raises(cv.MessageError, match="duplicates"):
        cv.read_trajectory_raw(data, JOINTS)


# ---- self-checks: the comparisons above can fail -------------------------------------------
def test_byte_comparison_catches_one_wrong_byte() -> None:
    data = cv.RawJointStateWriter(JOINTS).fill(5, np.ones(2), np.ones(2), np.ones(2))
    theirs = serialize_message(rclpy_state(5, JOINTS, [1.0] * 2, [1.0] * 2, [1.0] * 2))
    assert_same_as_rclpy(data, theirs, JointState)
    skip = ignored_by_rclpy(theirs, JointState)
    assert 4 not in skip and 100 not in skip     # the stamp and a double are compared
    for i in (4, 24, 100):                       # stamp, a name length, a double
        bad = bytearray(data)
        bad[i] ^= 1
        with pytest.raises(AssertionError, match="bytes differ"):
            assert_same_as_rclpy(bytes(bad), theirs, JointState)


def test_decoder_comparison_catches_a_wrong_value() -> None:
    data = cv.RawJointStateWriter(JOINTS).fill(5, np.ones(2), np.ones(2), np.ones(2))
    lib = library_outcome(data, JointState, cv.JointStateReader(JOINTS).read)
    wrong = cv.JointStateSample(5, np.ones(2), np.ones(2), np.array([1.0, -0.0]))
    with pytest.raises(AssertionError):
        assert_agrees(outcome(lambda: wrong), lib)
    nan2 = struct.unpack("<d", struct.pack("<Q", 0x7FF8000000000001))[0]
    assert canon(math.nan) != canon(nan2) and canon(0.0) != canon(-0.0)
    with pytest.raises(AssertionError, match="accepted what rclpy cannot"):
        assert_agrees(("ok", 1), ("refused",))
