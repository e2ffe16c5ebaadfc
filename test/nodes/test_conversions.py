"""conversions: exact time handling, round trips, validation messages, and fuzzing.

The fuzz tests feed arbitrary field values (and arbitrary bytes, for the serialized fast path)
into the decoders: they either return finite, well-formed arrays or raise MessageError (a
ValueError) -- never anything else, never NaN. The hand-written CDR paths are checked byte for
byte against rclpy.serialization and rosbags in test_conversions_fuzz.py.
"""

from __future__ import annotations

import array
import math

import numpy as np
import pytest
from builtin_interfaces.msg import Duration, Time
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from gpcleg_ros import conversions as cv

JOINTS = ("hip", "knee")
FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
floats_any = st.floats(allow_nan=True, allow_infinity=True, width=64)
names_any = st.lists(st.sampled_from(["hip", "knee", "ankle", "", "HIP", "hip "]), max_size=4)


# ---- time ----------------------------------------------------------------------------------
@given(st.integers(min_value=0, max_value=(2**31 - 1) * 10**9 + 999_999_999))
def test_time_round_trip_is_exact(ns: int) -> None:
    assert cv.time_to_ns(cv.ns_to_time(ns)) == ns


@given(st.integers(min_value=-(2**31) * 10**9, max_value=(2**31 - 1) * 10**9))
def test_duration_round_trip_is_exact(ns: int) -> None:
    d = cv.ns_to_duration(ns)
    assert 0 <= d.nanosec < 10**9
    assert cv.duration_to_ns(d) == ns


def test_time_errors_name_the_field() -> None:
    with pytest.raises(cv.MessageError, match=r"header.stamp.nanosec = 1000000000 must be < 1e9"):
        cv.time_to_ns(Time(sec=1, nanosec=10**9))
    with pytest.raises(cv.MessageError, match=r"must be >= 0"):
        cv.ns_to_time(-1)
    with pytest.raises(cv.MessageError, match="not finite"):
        cv.seconds_to_ns(float("nan"))
    assert cv.seconds_to_ns(0.01) == 10_000_000
    assert cv.seconds_to_ns(1e-3) == 1_000_000


# ---- JointState ----------------------------------------------------------------------------
def test_joint_state_round_trip_and_reuse() -> None:
    w = cv.JointStateWriter(JOINTS)
    msg = w.fill(1_234_567_890_123, np.array([0.1, -0.2]), np.array([1.0, 2.0]),
                 np.array([3.0, -4.0]))
    assert msg is w.msg  # preallocated, refilled in place
    stamp, q, dq, eff = cv.joint_state_to_arrays(msg, JOINTS)
    assert stamp == 1_234_567_890_123
    np.testing.assert_array_equal(q, [0.1, -0.2])
    np.testing.assert_array_equal(dq, [1.0, 2.0])
    np.testing.assert_array_equal(eff, [3.0, -4.0])
    w.fill(5, np.zeros(2), np.zeros(2), np.ones(2))
    assert list(msg.effort) == [1.0, 1.0]


def test_joint_state_reader_any_order_and_extra_joints() -> None:
    msg = JointState(name=["ankle", "knee", "hip"], position=[9.0, 2.0, 1.0],
                     velocity=[9.0, 20.0, 10.0], effort=[9.0, 200.0, 100.0])
    s = cv.JointStateReader(JOINTS).read(msg)
    np.testing.assert_array_equal(s.position, [1.0, 2.0])
    np.testing.assert_array_equal(s.velocity, [10.0, 20.0])
    np.testing.assert_array_equal(s.effort, [100.0, 200.0])


@pytest.mark.parametrize("msg, pattern", [
    (JointState(name=["hip"], position=[0.0], velocity=[0.0], effort=[0.0]), "lacks joint 'knee'"),
    (JointState(name=["hip", "knee"], position=[0.0], velocity=[0.0, 0.0], effort=[0.0, 0.0]),
     r"position has length 1, expected 2"),
    (JointState(name=["hip", "knee"], position=[0.0, math.nan], velocity=[0.0, 0.0],
                effort=[0.0, 0.0]), r"position\[1\] \(knee\) = nan is not finite"),
    (JointState(name=["hip", "knee"], position=[0.0, 0.0], velocity=[math.inf, 0.0],
                effort=[0.0, 0.0]), r"velocity\[0\] \(hip\) = inf is not finite"),
    (JointState(name=["hip", "hip", "knee"], position=[0.0] * 3, velocity=[0.0] * 3,
                effort=[0.0] * 3), "duplicate"),
])
def test_joint_state_reader_errors(msg: JointState, pattern: str) -> None:
    with pytest.raises(cv.MessageError, match=pattern):
        cv.JointStateReader(JOINTS).read(msg)


def test_effort_optional_when_asked() -> None:
    msg = JointState(name=["hip", "knee"], position=[0.1, 0.2], velocity=[0.0, 0.0])
    s = cv.JointStateReader(JOINTS, require_effort=False).read(msg)
    np.testing.assert_array_equal(s.effort, [0.0, 0.0])
    with pytest.raises(cv.MessageError, match="effort has length 0"):
        cv.JointStateReader(JOINTS).read(msg)


@FUZZ
@given(names=names_any, pos=st.lists(floats_any, max_size=4), vel=st.lists(floats_any, max_size=4),
       eff=st.lists(floats_any, max_size=4), nsec=st.integers(0, 2**32 - 1))
def test_fuzz_joint_state_reader(names, pos, vel, eff, nsec) -> None:
    msg = JointState(name=names, position=pos, velocity=vel, effort=eff)
    msg.header.stamp.nanosec = nsec
    try:
        s = cv.JointStateReader(JOINTS).read(msg)
    except cv.MessageError as exc:
        assert str(exc)  # says what was wrong
        return
    assert s.stamp_ns >= 0 and nsec < 10**9
    for arr in (s.position, s.velocity, s.effort):
        assert arr.shape == (2,) and np.all(np.isfinite(arr))
    assert list(names).count("hip") == 1 and list(names).count("knee") == 1


# ---- command -------------------------------------------------------------------------------
def test_command_round_trip() -> None:
    w = cv.CommandWriter("knee")
    msg = w.fill(20_000_000, -3.5)
    cmd = cv.read_command(msg, "knee", max_abs=10.0)
    assert cmd == cv.Command(20_000_000, -3.5)


@pytest.mark.parametrize("kw, pattern", [
    (dict(name=["knee"], effort=[1.0]), r"command.name = \['knee'\] must be \['hip'\]"),
    (dict(name=["hip", "knee"], effort=[1.0, 1.0]), r"must be \['hip'\]"),
    (dict(name=["hip"], effort=[]), r"effort has length 0, expected 1"),
    (dict(name=["hip"], effort=[1.0, 2.0]), r"effort has length 2, expected 1"),
    (dict(name=["hip"], effort=[math.nan]), r"effort\[0\] = nan is not finite"),
    (dict(name=["hip"], effort=[-math.inf]), r"effort\[0\] = -inf is not finite"),
    (dict(name=["hip"], effort=[100.5]), r"effort\[0\] = 100.5 is out of range: \|value\| must "
                                         r"be <= 100 N m"),
    (dict(name=["hip"], effort=[1.0], position=[0.0]), r"position has length 1, expected 0"),
])
def test_command_errors_name_field_and_value(kw, pattern) -> None:
    with pytest.raises(cv.MessageError, match=pattern):
        cv.read_command(JointState(**kw), "hip", max_abs=100.0, unit="N m")


@FUZZ
@given(names=names_any, eff=st.lists(floats_any, max_size=3), pos=st.lists(floats_any, max_size=2),
       sec=st.integers(0, 2**31 - 1), nsec=st.integers(0, 2**32 - 1),
       limit=st.floats(0.1, 1e6))
def test_fuzz_command(names, eff, pos, sec, nsec, limit) -> None:
    msg = JointState(name=names, effort=eff, position=pos)
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nsec
    try:
        cmd = cv.read_command(msg, "hip", max_abs=limit)
    except cv.MessageError as exc:
        assert "command." in str(exc)
        return
    assert math.isfinite(cmd.value) and abs(cmd.value) <= limit
    assert list(names) == ["hip"] and len(eff) == 1 and not pos
    assert cmd.stamp_ns == sec * 10**9 + nsec


# ---- trajectory ----------------------------------------------------------------------------
def _traj(n: int = 5, spacing_ns: int = 20_000_000, stamp_ns: int = 10**9) -> JointTrajectory:
    w = cv.TrajectoryWriter(JOINTS, n)
    pos = np.arange(2 * n, dtype=float).reshape(n, 2)
    vel = -pos
    return w.fill(stamp_ns, [i * spacing_ns for i in range(n)], pos, vel)


def test_trajectory_round_trip() -> None:
    seg = cv.read_trajectory(_traj(), JOINTS)
    assert seg.stamp_ns == 10**9
    np.testing.assert_array_equal(seg.times_ns, 10**9 + 20_000_000 * np.arange(5))
    assert seg.positions.shape == (5, 2) and seg.positions[2, 1] == 5.0
    assert seg.velocities[2, 1] == -5.0
    assert seg.covers(10**9, 10**9 + 80_000_000)
    assert not seg.covers(10**9, 10**9 + 80_000_001)


def test_trajectory_reorders_joints() -> None:
    msg = _traj(3)
    msg.joint_names = ["knee", "hip"]
    seg = cv.read_trajectory(msg, JOINTS)
    np.testing.assert_array_equal(seg.positions[0], [1.0, 0.0])


TRAJECTORY_ERRORS = [
    (lambda m: setattr(m, "joint_names", ["hip", "ankle"]), "lacks joint 'knee'"),
    (lambda m: setattr(m, "points", m.points[:1]), "expected >= 2"),
    (lambda m: setattr(m.points[2], "velocities", array.array("d", [0.0])),
     r"points\[2\].velocities has length 1, expected 2"),
    (lambda m: m.points[1].positions.__setitem__(0, math.nan),
     r"points\[1\].positions\[0\] = nan is not finite"),
    (lambda m: m.points[0].velocities.__setitem__(1, math.inf),
     r"points\[0\].velocities\[1\] = inf is not finite"),
    (lambda m: setattr(m.points[3], "time_from_start", Duration(sec=0, nanosec=0)),
     r"points\[3\].time_from_start = 0 s must be greater"),
    (lambda m: setattr(m.header.stamp, "sec", -1), r"header.stamp.sec = -1 must be >= 0"),
]


@pytest.mark.parametrize("mutate, pattern", TRAJECTORY_ERRORS)
@pytest.mark.parametrize("serialized", [False, True])
def test_trajectory_errors(mutate, pattern, serialized: bool) -> None:
    """The message path and the serialized path refuse the same messages, same text."""
    msg = _traj()
    mutate(msg)
    with pytest.raises(cv.MessageError, match=pattern):
        if serialized:
            cv.read_trajectory_raw(serialize_message(msg), JOINTS)
        else:
            cv.read_trajectory(msg, JOINTS)


@FUZZ
@given(names=st.lists(st.sampled_from(["hip", "knee", "x"]), max_size=3),
       points=st.lists(st.tuples(st.integers(-10**9, 10**9),
                                 st.lists(floats_any, max_size=3),
                                 st.lists(floats_any, max_size=3)), max_size=5))
def test_fuzz_trajectory(names, points) -> None:
    msg = JointTrajectory(joint_names=names)
    for t, p, v in points:
        msg.points.append(JointTrajectoryPoint(positions=p, velocities=v,
                                               time_from_start=cv.ns_to_duration(t)))
    try:
        seg = cv.read_trajectory(msg, JOINTS)
    except cv.MessageError:
        return
    assert np.all(np.diff(seg.times_ns) > 0)
    assert np.all(np.isfinite(seg.positions)) and np.all(np.isfinite(seg.velocities))
    assert seg.positions.shape == (len(points), 2)


# ---- serialized trajectories ---------------------------------------------------------------
def _same_segment(a: cv.ReferenceSegment, b: cv.ReferenceSegment) -> None:
    assert a.stamp_ns == b.stamp_ns
    np.testing.assert_array_equal(a.times_ns, b.times_ns)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.velocities, b.velocities)


@pytest.mark.parametrize("n", [2, 3, 33])
@pytest.mark.parametrize("frame_id", ["", "a", "leg_base"])  # both alignments of point 0
def test_raw_trajectory_writer_matches_the_message_writer(n: int, frame_id: str) -> None:
    rng = np.random.default_rng(n)
    pos, vel = rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    tfs = [i * 20_000_000 - 20_000_000 for i in range(n)]   # one point in the past
    raw = cv.RawTrajectoryWriter(JOINTS, n, frame_id)
    for stamp in (10**9 + 7, 3 * 10**9):                     # refilled in place
        data = raw.fill(stamp, tfs, pos * stamp, vel)
        back = deserialize_message(data, JointTrajectory)
        ref = cv.TrajectoryWriter(JOINTS, n, frame_id).fill(stamp, tfs, pos * stamp, vel)
        assert back.header.frame_id == frame_id and list(back.joint_names) == list(JOINTS)
        _same_segment(cv.read_trajectory(back, JOINTS), cv.read_trajectory(ref, JOINTS))
        assert all(len(p.accelerations) == 0 and len(p.effort) == 0 for p in back.points)
        # gait_reference's messages take the strided fast path.
        assert cv._read_uniform(data, JOINTS) is not None
        _same_segment(cv.read_trajectory_raw(data, ("knee", "hip")),
                      cv.read_trajectory(ref, ("knee", "hip")))


def test_raw_trajectory_writer_refuses_a_wrong_point_count() -> None:
    with pytest.raises(cv.MessageError, match="time_from_start has 2 entries, expected 3"):
        cv.RawTrajectoryWriter(JOINTS, 3).fill(0, [0, 1], np.zeros((3, 2)), np.zeros((3, 2)))


@FUZZ
@given(names=st.lists(st.sampled_from(["hip", "knee", "x"]), max_size=3),
       frame=st.text(max_size=5),
       points=st.lists(st.tuples(st.integers(-10**9, 10**9),
                                 st.lists(floats_any, max_size=3),
                                 st.lists(floats_any, max_size=3),
                                 st.lists(floats_any, max_size=1)), max_size=5))
def test_fuzz_raw_trajectory_agrees_with_the_message_path(names, frame, points) -> None:
    msg = JointTrajectory(joint_names=names)
    msg.header.frame_id = frame
    for t, p, v, a in points:
        msg.points.append(JointTrajectoryPoint(positions=p, velocities=v, accelerations=a,
                                               time_from_start=cv.ns_to_duration(t)))
    try:
        want = cv.read_trajectory(msg, JOINTS)
    except cv.MessageError as exc:
        with pytest.raises(cv.MessageError) as got:
            cv.read_trajectory_raw(serialize_message(msg), JOINTS)
        assert str(got.value) == str(exc)
        return
    _same_segment(cv.read_trajectory_raw(serialize_message(msg), JOINTS), want)


@FUZZ
@given(names=st.permutations(["hip", "knee", "x"]).map(lambda p: p[:2] if "x" in p[2:] else p),
       stamp=st.tuples(st.integers(-2, 3), st.integers(0, 2 * 10**9)),
       points=st.lists(st.tuples(st.integers(-10**9, 10**9), floats_any, floats_any),
                       min_size=2, max_size=6))
def test_fuzz_raw_trajectory_uniform_layout(names, stamp, points) -> None:
    """Messages shaped like gait_reference's (so the strided fast path runs) with any values:
    the serialized path accepts and refuses exactly what the message path does."""
    msg = JointTrajectory(joint_names=list(names))
    msg.header.stamp = Time(sec=max(stamp[0], 0), nanosec=min(stamp[1], 10**9 - 1))
    nn = len(names)
    for t, p, v in points:
        msg.points.append(JointTrajectoryPoint(positions=[p] * nn, velocities=[v] * nn,
                                               time_from_start=cv.ns_to_duration(t)))
    data = serialize_message(msg)
    try:
        want = cv.read_trajectory(msg, JOINTS)
    except cv.MessageError as exc:
        with pytest.raises(cv.MessageError) as got:
            cv.read_trajectory_raw(data, JOINTS)
        assert str(got.value) == str(exc)
        return
    _same_segment(cv.read_trajectory_raw(data, JOINTS), want)


@FUZZ
@given(data=st.binary(min_size=1, max_size=8), cut=st.integers(0, 400))
def test_fuzz_corrupted_serialized_trajectory(data: bytes, cut: int) -> None:
    good = cv.RawTrajectoryWriter(JOINTS, 5).fill(10**9, [i * 10**7 for i in range(5)],
                                                  np.ones((5, 2)), np.ones((5, 2)))
    bad = good[:cut] + data + good[cut + len(data):]
    try:
        seg = cv.read_trajectory_raw(bad, JOINTS)
    except cv.MessageError:
        return
    assert np.all(np.diff(seg.times_ns) > 0)
    assert np.all(np.isfinite(seg.positions)) and np.all(np.isfinite(seg.velocities))


# ---- diagnostics ---------------------------------------------------------------------------
def test_diagnostics_format() -> None:
    st_ = cv.diagnostic_status("n: x", cv.WARN, "msg", {"a": 1.23456789, "b": True, "c": [1.0, 2]})
    assert st_.level == b"\x01"
    assert cv.diagnostic_values(st_) == {"a": "1.23457", "b": "true", "c": "[1, 2]"}
    arr = cv.diagnostic_array(5, [st_])
    assert arr.header.stamp.nanosec == 5 and len(arr.status) == 1
    with pytest.raises(cv.MessageError, match="diagnostic level"):
        cv.diagnostic_status("x", 7, "bad")


# ---- serialized (CDR) fast path ------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
text = st.text(alphabet=st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)


@FUZZ
@given(names=st.lists(text, max_size=4), pos=st.lists(finite, max_size=4),
       vel=st.lists(finite, max_size=4), eff=st.lists(finite, max_size=4), frame=text,
       stamp=st.integers(0, (2**31 - 1) * 10**9))
def test_cdr_encoder_round_trips_through_rclpy(names, pos, vel, eff, frame, stamp) -> None:
    buf, _ = cv.encode_joint_state(stamp, names, pos, vel, eff, frame)
    msg = deserialize_message(bytes(buf), JointState)       # ours -> rclpy
    assert (msg.name, list(msg.position), list(msg.velocity), list(msg.effort)) == \
        (names, pos, vel, eff)
    assert msg.header.frame_id == frame and cv.time_to_ns(msg.header.stamp) == stamp


@pytest.mark.parametrize("decode, what", [(cv.decode_joint_state, "JointState"),
                                          (cv.decode_trajectory, "JointTrajectory"),
                                          (cv.decode_clock, "Clock")])
@pytest.mark.parametrize("data", [b"", b"\x00\x01\x00", b"\x00\x01\x00\x00\x01",
                                  b"\x00\x01\x00\x00" + b"\xff" * 7])
def test_general_decoders_refuse_garbage_with_message_error(decode, what, data) -> None:
    """rclpy's refusal (an RMWError) becomes a MessageError naming the type and the size, the
    one exception the nodes catch."""
    with pytest.raises(cv.MessageError, match=rf"^{what}: serialized data \({len(data)} bytes"):
        decode(data)


def test_raw_writers_round_trip_through_rclpy() -> None:
    w = cv.RawJointStateWriter(JOINTS)
    data = w.fill(1_234_567_890_123, np.array([0.1, -0.2]), np.array([1.0, 2.0]),
                  np.array([3.0, -4.0]))
    msg = deserialize_message(data, JointState)
    assert list(msg.position) == [0.1, -0.2] and cv.time_to_ns(msg.header.stamp) == \
        1_234_567_890_123
    s = cv.RawJointStateReader(JOINTS).read(data)
    np.testing.assert_array_equal(s.effort, [3.0, -4.0])
    cmd = cv.RawCommandWriter("knee").fill(20_000_000, -3.5)
    assert cv.read_command_raw(cmd, "knee", 10.0) == cv.Command(20_000_000, -3.5)
    m = deserialize_message(cmd, JointState)
    assert list(m.position) == [] and list(m.velocity) == [] and list(m.effort) == [-3.5]
    clock = cv.RawClockWriter().fill(3 * 10**9 + 7)
    assert cv.time_to_ns(deserialize_message(clock, Clock).clock) == 3 * 10**9 + 7
    assert cv.decode_clock(clock) == 3 * 10**9 + 7


@pytest.mark.parametrize("kw, pattern", [
    (dict(name=["knee"], effort=[1.0]), r"command.name = \['knee'\] must be \['hip'\]"),
    (dict(name=["hip"], effort=[math.nan]), r"effort\[0\] = nan is not finite"),
    (dict(name=["hip"], effort=[1.0, 2.0]), r"effort has length 2, expected 1"),
    (dict(name=["hip"], effort=[1e9]), r"is out of range"),
])
def test_raw_command_refused_with_the_same_reasons(kw, pattern) -> None:
    data = serialize_message(JointState(**kw))
    with pytest.raises(cv.MessageError, match=pattern):
        cv.read_command_raw(data, "hip", max_abs=100.0)


@FUZZ
@given(data=st.binary(max_size=80))
def test_fuzz_raw_bytes_never_crash(data: bytes) -> None:
    for decode in (lambda b: cv.read_command_raw(b, "hip", 100.0),
                   lambda b: cv.RawJointStateReader(JOINTS).read(b), cv.decode_clock,
                   lambda b: cv.read_trajectory_raw(b, JOINTS)):
        try:
            decode(data)
        except cv.MessageError:
            pass


@FUZZ
@given(data=st.binary(min_size=1, max_size=8), cut=st.integers(0, 200))
def test_fuzz_corrupted_serialized_state(data: bytes, cut: int) -> None:
    good = bytes(cv.RawJointStateWriter(JOINTS).fill(5, np.ones(2), np.ones(2), np.ones(2)))
    bad = good[:cut] + data + good[cut + len(data):]
    try:
        s = cv.RawJointStateReader(JOINTS).read(bad)
    except cv.MessageError:
        return
    assert np.all(np.isfinite(s.position)) and np.all(np.isfinite(s.velocity))
