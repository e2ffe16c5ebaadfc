"""bag_recorder: what a signal leaves in the bag.

SIGINT / SIGTERM: the bag opens and holds every message that was delivered before the signal
(count sent == count in the bag). SIGKILL: the documented behaviour (gpcleg_ros.bagio): no
metadata.yaml, rosbags refuses the bag as is (the sqlite3 file alone reads the committed
rows), and recover_bag gives back exactly the messages secured by the last flush.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import rclpy.duration
import rclpy.parameter
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from gpcleg_ros import bagio
from gpcleg_ros.nodes.bag_recorder import BagRecorderNode

REPO = Path(__file__).resolve().parents[2]
TOPICS = {"/joint_states": 30, "/hip/command": 17}


def _start_recorder(out: Path, storage: str, ros_env: dict[str, str], *extra: str):
    env = dict(ros_env)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "gpcleg_ros.nodes.bag_recorder", "--ros-args",
           "-p", f"output:={out}", "-p", f"storage:={storage}",
           "-p", f"topics:=[{','.join(TOPICS)}]", "-p", "status_period_s:=0.1", *extra]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


class _Harness:
    """Publishers for TOPICS and a listener for the recorder's status, in this process."""

    def __init__(self, ctx: Context) -> None:
        self.node = rclpy.create_node("recorder_test", context=ctx)
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {t: self.node.create_publisher(JointState, t, qos) for t in TOPICS}
        self.status: dict[str, str] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_status, 10)

    def _on_status(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name.startswith("bag_recorder"):
                self.status = {kv.key: kv.value for kv in st.values}

    def wait(self, cond, what: str, timeout: float = 20.0) -> None:
        t_end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > t_end:
                raise AssertionError(f"timed out waiting for {what}; last status {self.status}")
            self.ex.spin_once(timeout_sec=0.05)

    def publish_all(self) -> None:
        # The recorder subscribes at start-up (the standard topics' types are known).
        self.wait(lambda: all(p.get_subscription_count() >= 1 for p in self.pubs.values()),
                  "the recorder's subscriptions")
        for topic, n in TOPICS.items():
            for k in range(n):
                msg = JointState(name=["hip", "knee"], position=[float(k), -float(k)])
                msg.header.stamp.sec, msg.header.stamp.nanosec = 100 + k, 0
                self.pubs[topic].publish(msg)
        for p in self.pubs.values():
            assert p.wait_for_all_acked(rclpy.duration.Duration(seconds=10))

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()


def _assert_content(bag_path: Path) -> None:
    with bagio.open_bag(bag_path) as bag:
        assert {t: bag.topics[t].count for t in TOPICS} == TOPICS
        js = bagio.read_joint_states(bag, "/joint_states")
        np.testing.assert_array_equal(js.position[:, 0], np.arange(TOPICS["/joint_states"]))
        np.testing.assert_array_equal(js.t_ns, (100 + np.arange(30)) * 1_000_000_000)


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "storage"), [
    pytest.param(signal.SIGINT, "mcap", id="SIGINT-mcap"),
    pytest.param(signal.SIGTERM, "sqlite3", id="SIGTERM-sqlite3")])
def test_signal_closes_bag_with_every_message(tmp_path, ros_env, localhost_ros_context, sig,
                                              storage):
    out = tmp_path / "bag"
    proc = _start_recorder(out, storage, ros_env, "-p", "flush_period_s:=0.0")
    h = _Harness(localhost_ros_context)
    try:
        h.publish_all()
        proc.send_signal(sig)
        stdout, _ = proc.communicate(timeout=20)
    finally:
        h.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stdout
    assert (out / "metadata.yaml").exists()
    assert f"closed {out}: {sum(TOPICS.values())} messages" in stdout
    _assert_content(out)


@pytest.mark.slow
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkill_leaves_what_was_flushed(tmp_path, ros_env, localhost_ros_context, storage):
    out = tmp_path / "bag"
    proc = _start_recorder(out, storage, ros_env, "-p", "flush_period_s:=0.1")
    h = _Harness(localhost_ros_context)
    total = sum(TOPICS.values())
    try:
        h.publish_all()
        # The recorder reports on /diagnostics what its last flush secured.
        h.wait(lambda: h.status.get("flushed") == str(total), "a flush of every message")
        proc.kill()
        proc.wait(timeout=10)
    finally:
        h.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL

    # As documented in gpcleg_ros.bagio: no metadata.yaml, rosbags refuses the directory.
    assert not (out / "metadata.yaml").exists()
    with pytest.raises(FileNotFoundError, match="metadata"):
        AnyReader([out]).open()
    with pytest.raises(bagio.BagError, match="recover_bag"):
        bagio.open_bag(out)
    storage_file = out / f"bag{'.mcap' if storage == 'mcap' else '.db3'}"
    if storage == "mcap":
        # No summary, footer or end magic: rosbags rejects the file itself too.
        with pytest.raises(Exception, match="end magic"):
            with AnyReader([storage_file]) as r:
                list(r.messages())
    else:
        # The committed rows read from the .db3 file directly.
        with AnyReader([storage_file]) as r:
            assert r.message_count == total
    report = bagio.recover_bag(out, tmp_path / "recovered")
    assert report.counts == TOPICS
    assert not report.complete
    _assert_content(tmp_path / "recovered")


def test_in_process_discovery_and_best_effort(tmp_path):
    """A topic not in the standard list gets its type from the graph; a best-effort
    publisher gets a best-effort subscription; the bag closes with the counts."""
    rclpy.init()
    try:
        pub_node = rclpy.create_node("pub")
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
        pub = pub_node.create_publisher(String, "/custom", qos)
        rec = BagRecorderNode(parameter_overrides=[
            rclpy.parameter.Parameter("output", value=str(tmp_path / "b")),
            rclpy.parameter.Parameter("topics", value=["/custom", "/joint_states"]),
            rclpy.parameter.Parameter("status_period_s", value=0.0)])
        assert rec.subscribed == {"/custom": "best_effort/volatile",
                                  "/joint_states": "reliable/volatile"}
        ex = SingleThreadedExecutor()
        ex.add_node(rec)
        ex.add_node(pub_node)
        for k in range(20):
            pub.publish(String(data=f"m{k}"))
            ex.spin_once(timeout_sec=0.01)
        rec.drain(ex)
        counts = rec.close()
        assert counts == {"/custom": 20, "/joint_states": 0}
        ex.shutdown()
        rec.destroy_node()
        pub_node.destroy_node()
    finally:
        rclpy.try_shutdown()
    with bagio.open_bag(tmp_path / "b") as bag:
        assert bag.topics["/custom"] == bagio.TopicSummary("std_msgs/msg/String", 20)
        assert [m.data for _, m in bag.messages("/custom")] == [f"m{k}" for k in range(20)]
        # The publisher's own QoS is the topic's offered profile; no publisher, no profile.
        assert [q.reliability.name for q in bag.offered_qos("/custom")] == ["BEST_EFFORT"]
        assert bag.offered_qos("/joint_states") == []


def test_messages_published_while_the_recorder_starts_are_recorded(tmp_path, monkeypatch):
    """The subscriptions come before the slow part of the start-up (the parameters-file
    check, 2-3 s in a fresh process): a message published during it is recorded, and the
    topic's offered QoS is its publisher's."""
    from gpcleg_ros.nodes import common

    rclpy.init()
    try:
        node = rclpy.create_node("plant_like")
        pub = node.create_publisher(JointState, "/joint_states", common.STATE_PUB_QOS)
        check = common.check_parameter_files
        matched: list[int] = []

        def slow_check(*args, **kwargs):
            # Publish while the recorder is still starting: once its subscription exists.
            t_end = time.monotonic() + 5.0
            while pub.get_subscription_count() < 1 and time.monotonic() < t_end:
                time.sleep(0.01)
            matched.append(pub.get_subscription_count())
            msg = JointState(name=["hip", "knee"], position=[1.0, 2.0])
            msg.header.stamp.sec = 7
            pub.publish(msg)
            return check(*args, **kwargs)

        monkeypatch.setattr(common, "check_parameter_files", slow_check)
        rec = BagRecorderNode(parameter_overrides=[
            rclpy.parameter.Parameter("output", value=str(tmp_path / "b")),
            rclpy.parameter.Parameter("topics", value=["/joint_states"]),
            rclpy.parameter.Parameter("status_period_s", value=0.0)])
        assert matched == [1]
        ex = SingleThreadedExecutor()
        ex.add_node(rec)
        rec.drain(ex)
        assert rec.close() == {"/joint_states": 1}
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    with bagio.open_bag(tmp_path / "b") as bag:
        assert [m.header.stamp.sec for _, m in bag.messages("/joint_states")] == [7]
        (qos,) = bag.offered_qos("/joint_states")
        assert (qos.reliability.name, qos.durability.name) == (
            common.STATE_PUB_QOS.reliability.name, common.STATE_PUB_QOS.durability.name)


def test_bad_parameters_are_refused(tmp_path):
    rclpy.init()
    try:
        for name, value, words in [("storage", "zip", "'storage' = 'zip' is invalid: must be "
                                                      "one of"),
                                   ("topic_types", ["joint_states"], "topic_types"),
                                   ("flush_period_s", -1.0, "'flush_period_s' = -1.0 is invalid"),
                                   ("topics", ["/a", "/a"], "'topics' = \\['/a', '/a'\\] is "
                                                           "invalid: must be a non-empty list "
                                                           "of unique strings"),
                                   ("queue_depth", 2.5, "must be an integer; got a double")]:
            with pytest.raises(ValueError, match=words):
                BagRecorderNode(parameter_overrides=[
                    rclpy.parameter.Parameter("output", value=str(tmp_path / name)),
                    rclpy.parameter.Parameter(name, value=value)])
            assert not (tmp_path / name).exists()
        (tmp_path / "exists").mkdir()
        with pytest.raises(ValueError, match="exists already"):
            BagRecorderNode(parameter_overrides=[
                rclpy.parameter.Parameter("output", value=str(tmp_path / "exists"))])
    finally:
        rclpy.try_shutdown()


def test_in_process_transient_local_reference(tmp_path):
    """/gait_reference is subscribed transient local (the project's QoS), so a preview
    published before the recorder started is recorded; a volatile publisher that appears later
    makes the recorder resubscribe volatile and its messages are recorded too."""
    from gpcleg_ros.nodes import common
    from trajectory_msgs.msg import JointTrajectory

    rclpy.init()
    try:
        node = rclpy.create_node("pubs")
        latched = node.create_publisher(JointTrajectory, "/gait_reference", common.REFERENCE_QOS)
        latched.publish(JointTrajectory(joint_names=["hip", "knee"]))
        rec = BagRecorderNode(parameter_overrides=[
            rclpy.parameter.Parameter("output", value=str(tmp_path / "b")),
            rclpy.parameter.Parameter("topics", value=["/gait_reference"]),
            rclpy.parameter.Parameter("discovery_period_s", value=0.05),
            rclpy.parameter.Parameter("status_period_s", value=0.0)])
        assert rec.subscribed == {"/gait_reference": "reliable/transient_local"}
        ex = SingleThreadedExecutor()
        ex.add_node(rec)
        ex.add_node(node)
        t_end = time.monotonic() + 5
        while rec.total < 1 and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)
        assert rec.total == 1
        volatile = node.create_publisher(JointTrajectory, "/gait_reference", 10)
        while "volatile" not in rec.subscribed["/gait_reference"] and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)
        assert rec.subscribed == {"/gait_reference": "reliable/volatile"}
        for _ in range(3):
            volatile.publish(JointTrajectory(joint_names=["hip", "knee"]))
        rec.drain(ex)
        assert rec.close() == {"/gait_reference": 4}
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_in_process_sim_time_stamps_and_steady_flush(tmp_path):
    """With use_sim_time the bag timestamps are the simulated receive times; the flush runs
    on the steady clock, so it happens while the sim clock stands still."""
    from rosgraph_msgs.msg import Clock

    rclpy.init()
    try:
        node = rclpy.create_node("pubs")
        clock_pub = node.create_publisher(Clock, "/clock", 10)
        js_pub = node.create_publisher(JointState, "/joint_states", 10)
        rec = BagRecorderNode(parameter_overrides=[
            rclpy.parameter.Parameter("use_sim_time", value=True),
            rclpy.parameter.Parameter("output", value=str(tmp_path / "b")),
            rclpy.parameter.Parameter("topics", value=["/joint_states"]),
            rclpy.parameter.Parameter("flush_period_s", value=0.05),
            rclpy.parameter.Parameter("status_period_s", value=0.0)])
        ex = SingleThreadedExecutor()
        ex.add_node(rec)
        ex.add_node(node)
        msg = Clock()
        msg.clock.sec = 5
        t_end = time.monotonic() + 5
        while rec.get_clock().now().nanoseconds != 5_000_000_000 and time.monotonic() < t_end:
            clock_pub.publish(msg)
            ex.spin_once(timeout_sec=0.02)
        for _ in range(3):
            js_pub.publish(JointState(name=["hip", "knee"], position=[0.0, 0.0]))
        while rec.flushed_total < 3 and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)
        assert rec.flushed_total == 3
        rec.close()
        ex.shutdown()
        rec.destroy_node()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    with bagio.open_bag(tmp_path / "b") as bag:
        assert [t for t, _ in bag.messages("/joint_states")] == [5_000_000_000] * 3


def test_the_recorder_parameters_module_knows_every_storage():
    from gpcleg_ros.nodes.bag_recorder_params import STORAGE_CHOICES
    assert sorted(STORAGE_CHOICES) == sorted(bagio.STORAGES)
