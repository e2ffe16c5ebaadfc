"""gpcleg_ros.bagio: round trips on MCAP and sqlite3, the reference resampling, clear errors,
and what a SIGKILL of the writer leaves (the behaviour documented in the module)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from gpcleg_ros import bagio

REPO = Path(__file__).resolve().parents[1]
STORAGES = ["mcap", "sqlite3"]
T0 = 1_700_000_000_000_000_000  # a wall-clock-like epoch, ns
DT = 10_000_000                 # 10 ms


def _ref(t_s):
    w = 2 * np.pi / 1.09
    q = np.column_stack([0.4 * np.sin(w * t_s), -0.6 + 0.5 * np.cos(w * t_s)])
    dq = np.column_stack([0.4 * w * np.cos(w * t_s), -0.5 * w * np.sin(w * t_s)])
    return q, dq


def _records(n=120):
    recs = []
    for k in range(n):
        t = T0 + k * DT
        # Names deliberately in the other order: bagio orders by name.
        recs.append(("/joint_states", t, bagio.make_joint_state(
            t, ["knee", "hip"], [-k, k], [-2 * k, 2 * k], [-3 * k, 3 * k])))
        recs.append(("/motor_states", t, bagio.make_joint_state(
            t, ["hip", "knee"], [12.0, -6.0], [1.5, 0.5], [4.0, 2.0])))
        recs.append(("/hip/command", t, bagio.make_joint_state(t, ["hip"], effort=[0.1 * k])))
        recs.append(("/knee/command", t, bagio.make_joint_state(t, ["knee"], effort=[-k])))
    for m in range(0, n, 10):  # a preview of 30 points every 100 ms: overlapping messages
        t = T0 + m * DT
        rel = np.arange(30) * DT
        q, dq = _ref((m * DT + rel) * 1e-9)
        recs.append(("/gait_reference", t, bagio.make_joint_trajectory(t, ["hip", "knee"], rel,
                                                                       q, dq)))
    recs.append(("/diagnostics", T0, bagio.make_diagnostic_array(
        T0, [("leg_plant", 1, "late command", {"misses": "3"})])))
    return recs


@pytest.mark.parametrize("storage", STORAGES)
def test_round_trip(tmp_path, storage):
    path = tmp_path / "bag"
    counts = bagio.write_bag(path, _records(), storage=storage)
    assert counts == {"/joint_states": 120, "/motor_states": 120, "/hip/command": 120,
                      "/knee/command": 120, "/gait_reference": 12, "/diagnostics": 1}
    with bagio.open_bag(path) as bag:
        assert bag.storage == storage
        assert {k: v.count for k, v in bag.topics.items()} == counts
        js = bagio.read_joint_states(bag)
        k = np.arange(120)
        np.testing.assert_array_equal(js.t_ns, T0 + k * DT)
        np.testing.assert_array_equal(js.position, np.column_stack([k, -k]))
        np.testing.assert_array_equal(js.velocity, np.column_stack([2 * k, -2 * k]))
        np.testing.assert_array_equal(js.effort, np.column_stack([3 * k, -3 * k]))
        assert js.time_source == "header"
        ms = bagio.read_motor_states(bag)
        np.testing.assert_array_equal(ms.voltage_V[0], [12.0, -6.0])
        np.testing.assert_array_equal(ms.current_A[0], [1.5, 0.5])
        np.testing.assert_array_equal(ms.torque_Nm[0], [4.0, 2.0])
        hip = bagio.read_command(bag, "hip")
        np.testing.assert_allclose(hip.value, 0.1 * k)
        np.testing.assert_array_equal(bagio.read_command(bag, "knee").value, -k)
        diag = bagio.read_diagnostics(bag)
        assert diag == [bagio.DiagnosticRecord(T0, "leg_plant", 1, "late command", "",
                                               {"misses": "3"})]
        ref = bagio.read_gait_reference(bag)
    # A single storage file opens too.
    suffix = ".mcap" if storage == "mcap" else ".db3"
    assert bagio.bag_topics(path / f"bag{suffix}")["/joint_states"].count == 120
    # Union of the previews: 110 ms steps of 10 points + the last message's 30.
    assert ref.n_messages == 12
    np.testing.assert_array_equal(ref.t_ns, T0 + np.arange(110 + 30) * DT)
    assert not ref.velocities_estimated


def test_reference_hermite_resampling_and_supersede(tmp_path):
    path = tmp_path / "bag"
    rel = np.arange(0, 60) * 20_000_000  # 20 ms point spacing
    q, dq = _ref(rel * 1e-9)
    stale = q + 1.0  # an older preview with other values: superseded from 0.5 s on
    half = 25
    recs = [("/gait_reference", T0, bagio.make_joint_trajectory(T0, ["knee", "hip"], rel,
                                                               stale[:, ::-1], dq[:, ::-1])),
            ("/gait_reference", T0 + 1, bagio.make_joint_trajectory(
                T0 + rel[half], ["hip", "knee"], rel[:35] , q[half:], dq[half:]))]
    bagio.write_bag(path, recs)
    ref = bagio.read_gait_reference(path)
    assert ref.t_ns[0] == T0 and ref.t_ns[-1] == T0 + rel[-1]
    np.testing.assert_allclose(ref.position[:half], stale[:half])
    np.testing.assert_allclose(ref.position[half:], q[half:])
    # Between the points: cubic Hermite of a smooth function, error O(h^4).
    t_query = T0 + 500_000_000 + np.arange(0, 600_000_000, 3_000_000)
    got, held = ref.sample(t_query)
    want, _ = _ref((t_query - T0) * 1e-9)
    assert not held.any()
    np.testing.assert_allclose(got, want, atol=5e-7)  # h^4 max|f''''|/384 = 2.3e-7
    # Outside the points the end value is held, and flagged.
    got, held = ref.sample(np.array([T0 - DT, T0 + rel[-1] + DT]))
    np.testing.assert_array_equal(held, [True, True])
    np.testing.assert_allclose(got[1], q[-1])


def test_reference_without_velocities_uses_differences(tmp_path):
    rel = np.arange(0, 200) * DT
    q, _ = _ref(rel * 1e-9)
    bagio.write_bag(tmp_path / "b", [("/gait_reference", T0, bagio.make_joint_trajectory(
        T0, ["hip", "knee"], rel, q))])
    ref = bagio.read_gait_reference(tmp_path / "b")
    assert ref.velocities_estimated
    got, _ = ref.sample(T0 + np.arange(5, 190) * DT + DT // 2)
    want, _ = _ref((np.arange(5, 190) * DT + DT // 2) * 1e-9)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_zero_header_stamps_fall_back_to_receive_time(tmp_path):
    recs = [("/joint_states", T0 + k * DT, bagio.make_joint_state(0, ["hip", "knee"], [k, k]))
            for k in range(5)]
    bagio.write_bag(tmp_path / "b", recs)
    js = bagio.read_joint_states(tmp_path / "b")
    assert js.time_source == "receive"
    np.testing.assert_array_equal(js.t_ns, T0 + np.arange(5) * DT)
    with pytest.raises(bagio.BagError, match="header stamp is zero"):
        bagio.read_joint_states(tmp_path / "b", time_source="header")


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(bagio.BagNotFoundError, match="does not exist"):
        bagio.open_bag(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(bagio.BagNotFoundError, match="not a rosbag2 bag"):
        bagio.open_bag(tmp_path / "empty")
    bagio.write_bag(tmp_path / "b", [("/joint_states", T0, bagio.make_joint_state(
        T0, ["r_hip", "r_knee"], [0, 0]))], storage="sqlite3")
    with pytest.raises(bagio.MissingTopicError, match=r"no topic '/gait_reference'.*"
                                                      r"/joint_states"):
        bagio.read_gait_reference(tmp_path / "b")
    with pytest.raises(bagio.MissingTopicError, match=r"names all joints.*r_hip"):
        bagio.read_joint_states(tmp_path / "b")
    js = bagio.read_joint_states(tmp_path / "b", joints=("r_hip", "r_knee"))
    assert js.position.shape == (1, 2)
    with pytest.raises(bagio.BagError, match="storage='zip'"):
        bagio.write_bag(tmp_path / "c", [], storage="zip")
    with pytest.raises(bagio.BagError, match="exists already"):
        bagio.write_bag(tmp_path / "b", [])
    with pytest.raises(bagio.BagError, match="not in the ROS 2 Jazzy typestore"):
        with bagio.BagWriter(tmp_path / "d") as w:
            w.add_topic("/x", "my_pkg/msg/Unknown")


_KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    from gpcleg_ros import bagio
    storage, path, n_flushed, n_more = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    w = bagio.BagWriter(path, storage=storage).open()
    w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    for k in range(n_flushed + n_more):
        t = 10**9 + k * 10**7
        w.write("/joint_states", t, bagio.make_joint_state(t, ["hip", "knee"], [k, -k]))
        if k == n_flushed - 1:
            w.flush()
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _killed_bag(tmp_path, storage, n_flushed, n_more) -> Path:
    path = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, storage, str(path),
                           str(n_flushed), str(n_more)], env=env, capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    return path


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("n_flushed", [0, 250])
def test_sigkill_keeps_exactly_what_was_flushed(tmp_path, storage, n_flushed):
    """The documented SIGKILL behaviour: messages up to the last flush are recovered, the
    ones after it are lost; without any flush nothing is (rosbags commits / writes chunks
    only on close)."""
    path = _killed_bag(tmp_path, storage, n_flushed, 40)
    assert not (path / "metadata.yaml").exists()
    with pytest.raises(bagio.BagError, match="recover_bag"):
        bagio.open_bag(path)
    storage_file = path / f"killed{'.mcap' if storage == 'mcap' else '.db3'}"
    if storage == "mcap" and n_flushed:
        with pytest.raises(Exception, match="end magic"):
            AnyReader([storage_file]).open()
    elif storage == "sqlite3":
        # rosbags reads a .db3 file alone: the committed rows only.
        with AnyReader([storage_file]) as r:
            assert r.message_count == n_flushed
    report = bagio.recover_bag(path)
    assert report.output == tmp_path / "killed_recovered"
    assert report.total == n_flushed and not report.complete
    with bagio.open_bag(report.output) as bag:
        assert bag.storage == storage
        if n_flushed:
            js = bagio.read_joint_states(bag)
            np.testing.assert_array_equal(js.position[:, 0], np.arange(n_flushed))
        else:
            assert bag.topics.get("/joint_states", bagio.TopicSummary("", 0)).count == 0


def test_truncated_mcap_keeps_the_complete_chunks(tmp_path):
    path = tmp_path / "b"
    with bagio.BagWriter(path, chunk_size_bytes=4096) as w:
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        for k in range(500):
            w.write("/joint_states", T0 + k * DT, bagio.make_joint_state(T0 + k * DT,
                                                                         ["hip", "knee"], [k, k]))
    full = bagio.recover_bag(path, tmp_path / "copy")
    assert full.complete and full.total == 500 and full.dropped_bytes == 0
    data = (path / "b.mcap").read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "cut.mcap").write_bytes(data[: len(data) // 2])
    rep = bagio.recover_bag(cut)
    assert not rep.complete and 0 < rep.total < 500 and rep.dropped_bytes > 0
    js = bagio.read_joint_states(rep.output)
    np.testing.assert_array_equal(js.position[:, 0], np.arange(rep.total))  # a clean prefix


def test_flush_chunks_are_readable_after_close(tmp_path):
    """Periodic flushes (many small chunks) leave a normal bag once closed."""
    for storage in STORAGES:
        path = tmp_path / storage
        with bagio.BagWriter(path, storage=storage) as w:
            w.add_topic("/a", "sensor_msgs/msg/JointState")
            assert w.flush() == 0
            for k in range(30):
                w.write("/a", T0 + k, bagio.make_joint_state(T0 + k, ["hip", "knee"], [k, k]))
                if k % 7 == 0:
                    w.flush()
        with AnyReader([path]) as r:
            assert r.message_count == 30


def _latched_qos():
    from rosbags.interfaces import QosDurability

    from gpcleg_ros.bag_qos import endpoint_offer
    return endpoint_offer(durability=QosDurability.TRANSIENT_LOCAL)


@pytest.mark.parametrize("storage", STORAGES)
@pytest.mark.parametrize("version", [8, 9])
@pytest.mark.parametrize("distro", [None, "rolling"])
def test_every_bag_names_the_ros_distribution(tmp_path, monkeypatch, storage, version, distro):
    """ros_distro as rosbag2 writes it ($ROS_DISTRO, else jazzy; rosbags alone writes
    'rosbags'): in metadata.yaml, in the storage's copy of the metadata and, sqlite3, in the
    schema table."""
    import sqlite3

    import yaml
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    if distro is None:
        monkeypatch.delenv("ROS_DISTRO", raising=False)
    else:
        monkeypatch.setenv("ROS_DISTRO", distro)
    want = distro or "jazzy"
    path = tmp_path / "b"
    bagio.write_bag(path, _records(3), storage=storage, version=version)
    meta = yaml.safe_load((path / "metadata.yaml").read_text())
    assert meta["rosbag2_bagfile_information"]["ros_distro"] == want
    assert meta["rosbag2_bagfile_information"]["version"] == version
    with Reader(path) as r:
        assert r.ros_distro == want and r.message_count == len(_records(3))
    if storage == "mcap":
        with (path / "b.mcap").open("rb") as f:
            (stored,) = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
        assert yaml.safe_load(stored.metadata["serialized_metadata"])["ros_distro"] == want
    else:
        con = sqlite3.connect(path / "b.db3")
        try:
            assert con.execute("SELECT ros_distro FROM schema").fetchall() == [(want,)]
            (text,) = con.execute("SELECT metadata FROM metadata").fetchone()
        finally:
            con.close()
        assert yaml.safe_load(text)["ros_distro"] == want


@pytest.mark.parametrize("version", [8, 9])
def test_offered_qos_is_written_as_rosbag2_does_and_survives_recovery(tmp_path, version):
    """offered_qos_profiles: a list in metadata.yaml (v9 names, v8 numbers), a YAML string in
    the MCAP channel metadata; read back by Bag.offered_qos and kept by recover_bag."""
    import yaml
    from mcap.reader import make_reader

    qos = _latched_qos()
    path = tmp_path / "b"
    with bagio.BagWriter(path, version=version, chunk_size_bytes=4096) as w:
        w.add_topic("/gait_reference", "trajectory_msgs/msg/JointTrajectory", [qos])
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
        for k in range(300):
            t = T0 + k * DT
            w.write("/joint_states", t, bagio.make_joint_state(t, ["hip", "knee"], [k, k]))
            if k % 10 == 0:
                w.write("/gait_reference", t, bagio.make_joint_trajectory(
                    t, ["hip", "knee"], [0], np.zeros((1, 2))))
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in meta["topics_with_message_count"]}
    ref = yaml.safe_load(offered["/gait_reference"]) if version == 8 else offered["/gait_reference"]
    assert len(ref) == 1
    names = {"reliability": "reliable", "durability": "transient_local", "history": "unknown",
             "liveliness": "automatic"}
    numbers = {"reliability": 1, "durability": 1, "history": 3, "liveliness": 1}
    assert {k: ref[0][k] for k in names} == (names if version == 9 else numbers)
    assert ref[0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    assert offered["/joint_states"] in ([], "")
    with (path / "b.mcap").open("rb") as f:
        channels = {c.topic: c.metadata["offered_qos_profiles"]
                    for c in make_reader(f).get_summary().channels.values()}
    assert yaml.safe_load(channels["/gait_reference"]) == ref
    with bagio.open_bag(path) as bag:
        assert bag.offered_qos("/gait_reference") == [qos]
        assert bag.offered_qos("/joint_states") == []
    # A killed writer's file (cut in its middle): the recovered bag keeps the QoS.
    data = (path / "b.mcap").read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "cut.mcap").write_bytes(data[: len(data) // 2])
    rep = bagio.recover_bag(tmp_path / "cut")
    assert not rep.complete and 0 < rep.total
    with bagio.open_bag(rep.output) as bag:
        assert bag.offered_qos("/gait_reference") == [qos]


@pytest.mark.parametrize("preload", [False, True])
def test_the_writers_layout_is_read_without_the_deserializer_and_equals_it(
        tmp_path, monkeypatch, preload):
    """States and commands in the nodes' own layout are unpacked from their bytes; any other
    layout (names reordered, an extra joint, a frame_id) is deserialized. Both give the values
    written, in one pass (preload) or one pass per topic."""
    recs = []
    for k in range(60):
        t = T0 + k * DT
        if k % 3 == 0:
            js = bagio.make_joint_state(t, ["knee", "hip"], [-k, k], [-2 * k, 2 * k],
                                        [-3 * k, 3 * k])
        elif k % 3 == 1:
            js = bagio.make_joint_state(t, ["hip", "knee", "ankle"], [k, -k, 9.0],
                                        [2 * k, -2 * k, 9.0], [3 * k, -3 * k, 9.0])
        else:  # the plant's layout
            js = bagio.make_joint_state(t, ["hip", "knee"], [k, -k], [2 * k, -2 * k],
                                        [3 * k, -3 * k])
        recs.append(("/joint_states", t, js))
        recs.append(("/hip/command", t, bagio.make_joint_state(t, ["hip"], effort=[0.5 * k])))
    bagio.write_bag(tmp_path / "bag", recs)
    calls = {"n": 0}
    real = bagio.Bag.deserialize

    def counting(self, raw, topic):
        calls["n"] += 1
        return real(self, raw, topic)
    monkeypatch.setattr(bagio.Bag, "deserialize", counting)
    with bagio.open_bag(tmp_path / "bag") as bag:
        if preload:
            bag.preload(["/joint_states", "/hip/command", "/not/there"])
        js = bagio.read_joint_states(bag)
        cmd = bagio.read_command(bag, "hip")
    k = np.arange(60)
    np.testing.assert_array_equal(js.t_ns, T0 + k * DT)
    np.testing.assert_array_equal(js.position, np.column_stack([k, -k]))
    np.testing.assert_array_equal(js.velocity, np.column_stack([2 * k, -2 * k]))
    np.testing.assert_array_equal(js.effort, np.column_stack([3 * k, -3 * k]))
    np.testing.assert_array_equal(cmd.value, 0.5 * k)
    assert calls["n"] == 40  # the 40 states in other layouts; no command, no plant-layout state


def test_applied_command_follows_the_realtime_plants_rule() -> None:
    """bagio.applied_command: an answer received before the next state is applied over its
    state's period; a late one (received after the next state) or a missing one is not, and
    the last applied command holds; NaN before the first."""
    ms = 1_000_000
    states = bagio.JointStates(t_ns=np.arange(6) * ms, position=np.zeros((6, 2)),
                               velocity=np.zeros((6, 2)), effort=np.zeros((6, 2)),
                               receive_t_ns=np.arange(6) * ms + 100)
    # answers to states 1, 2 (late: received after state 3), 3, 5; none for 0 and 4
    cmd = bagio.CommandSeries("hip", t_ns=np.array([1, 2, 3, 5]) * ms,
                              value=np.array([10.0, 20.0, 30.0, 50.0]),
                              receive_t_ns=np.array([1 * ms + 300, 3 * ms + 200, 3 * ms + 400,
                                                     5 * ms + 300]))
    got = bagio.applied_command(cmd, states)
    np.testing.assert_array_equal(got, [np.nan, 10.0, 10.0, 30.0, 30.0, 50.0])
    with pytest.raises(bagio.BagError, match="no receive times"):
        bagio.applied_command(bagio.CommandSeries("hip", cmd.t_ns, cmd.value), states)
