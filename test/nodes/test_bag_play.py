"""Bags that replay: the recorder writes each topic's offered QoS and the ROS distribution as
rosbag2 Jazzy does, and gpcleg_ros.bag_play republishes with rosbag2's QoS rule, so the
transient-local /gait_reference reaches a controller that subscribes after the replay.

The graph is the package's own (plant, gait_reference, two GPC controllers) in realtime,
in-process, on the test's private context (discovery OFF, test/nodes/conftest.py)."""

from __future__ import annotations

import math
import os
import time

import pytest
import rclpy
import yaml
from mcap.reader import make_reader
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from rosbags.interfaces import QosDurability, QosReliability, QosTime
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import bagio
from gpcleg_ros.bag_play import BagPlayer
from gpcleg_ros.bag_qos import DEFAULT_DEPTH, INFINITE, endpoint_offer, playback_qos
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.bag_recorder import BagRecorderNode
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode

INF = INFINITE  # RMW_DURATION_INFINITE as rosbag2 Jazzy writes it
_qos = endpoint_offer


def _name(policy) -> str:
    """An rclpy policy as rosbag2 v9 metadata names it (e.g. 'transient_local')."""
    return policy.name.lower()


def test_playback_qos_follows_rosbag2() -> None:
    """rosbag2's adapt_offer_to_recorded_offers: the common profile with keep last 10; the
    default (reliable, volatile) when none was recorded or the publishers differed."""
    latched = _qos(durability=QosDurability.TRANSIENT_LOCAL)
    for profiles, durability in [([latched], DurabilityPolicy.TRANSIENT_LOCAL),
                                 ([latched, latched], DurabilityPolicy.TRANSIENT_LOCAL),
                                 ([latched, _qos()], DurabilityPolicy.VOLATILE),
                                 ([], DurabilityPolicy.VOLATILE)]:
        q = playback_qos(profiles)
        assert (q.history, q.depth) == (HistoryPolicy.KEEP_LAST, DEFAULT_DEPTH)
        assert q.reliability == ReliabilityPolicy.RELIABLE and q.durability == durability
    assert playback_qos([_qos(QosReliability.BEST_EFFORT)]).reliability == \
        ReliabilityPolicy.BEST_EFFORT
    mixed = playback_qos([_qos(QosReliability.BEST_EFFORT), _qos()])
    assert (mixed.reliability, mixed.durability) == (ReliabilityPolicy.RELIABLE,
                                                    DurabilityPolicy.VOLATILE)
    # A finite deadline is kept; the infinite one is rmw's default (0).
    assert playback_qos([_qos(deadline=QosTime(0, 5_000_000))]).deadline.nanoseconds == 5_000_000
    assert playback_qos([_qos()]).deadline.nanoseconds == 0


def _spin_until(ex, cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not cond():
        ex.spin_once(timeout_sec=0.01)
    return bool(cond())


def test_play_keeps_the_recorded_timing_scaled_by_rate(tmp_path) -> None:
    dt = 100_000_000  # 0.1 s between recorded messages
    path = tmp_path / "b"
    with bagio.BagWriter(path) as w:
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState", [_qos()])
        for k in range(5):
            w.write("/joint_states", 10**18 + k * dt,
                    bagio.make_joint_state(k, ["hip", "knee"], [k, -k]))
    rclpy.init()
    try:
        node = rclpy.create_node("player")
        got: list[JointState] = []
        node.create_subscription(JointState, "/joint_states", got.append, 100)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        player = BagPlayer(node, path)
        assert _spin_until(ex, lambda: player.publishers["/joint_states"]
                           .get_subscription_count() == 1, 5.0)
        for rate, lowest_s in [(2.0, 0.4 / 2.0), (math.inf, 0.0)]:
            got.clear()
            t0 = time.monotonic()
            assert player.play(rate=rate) == {"/joint_states": 5}
            elapsed = time.monotonic() - t0
            assert elapsed >= lowest_s - 1e-3  # never ahead of the recorded times
            if math.isinf(rate):
                assert elapsed < 0.4  # no sleeping (0.4 s = the bag at rate 1)
            assert _spin_until(ex, lambda: len(got) == 5, 5.0)
            assert [m.position[0] for m in got] == [0.0, 1.0, 2.0, 3.0, 4.0]
        with pytest.raises(ValueError, match="rate=0"):
            player.play(rate=0)
        player.destroy()
        ex.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("recorder_first", [True, False],
                         ids=["recorder-then-graph", "graph-then-recorder"])
def test_recorded_graph_has_its_qos_and_replays_the_latched_reference(graph, P, tmp_path,
                                                                      recorder_first) -> None:
    """Recorder started before the graph (its topics have no publisher yet: the QoS comes
    when they appear), or after it (every topic exists when it starts); both before anything
    runs, so the bag must begin with the first message of each topic."""
    ctx = graph.ctx
    bag = tmp_path / "run"

    def recorder() -> BagRecorderNode:
        return graph.add(BagRecorderNode(context=ctx, parameter_overrides=P(
            output=str(bag), status_period_s=0.2)))

    rec = recorder() if recorder_first else None
    plant = graph.add(LegPlantNode(context=ctx, parameter_overrides=P(timing_mode="realtime")))
    graph.add(GaitReferenceNode(context=ctx, parameter_overrides=P()))
    for j in JOINTS:
        graph.add(GpcControllerNode(f"gpc_{j}", joint=j, context=ctx, parameter_overrides=P()))
    rec = rec or recorder()
    published = graph.recorder({common.JOINT_STATES_TOPIC: JointState})  # what the plant sent
    assert graph.spin_until(lambda: plant.k >= 100 and rec.counts["/gait_reference"] >= 5, 20.0)
    publishers = {t: len(rec.get_publishers_info_by_topic(t)) for t in rec.counts}
    endpoint = rec.get_publishers_info_by_topic("/gait_reference")[0].qos_profile
    rec.drain(graph.executor)
    counts = rec.close()
    assert all(n > 0 for n in counts.values()), counts
    for n in list(graph.nodes):  # the original graph is gone before the replay
        if n is not published.node:
            graph.remove(n)

    # --- the bag: QoS, distribution, first message --------------------------------------
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["ros_distro"] == (os.environ.get("ROS_DISTRO") or "jazzy")
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in meta["topics_with_message_count"]}
    assert set(offered) == set(counts)
    ref = offered["/gait_reference"]
    assert len(ref) == 1
    assert ref[0]["reliability"] == "reliable" and ref[0]["durability"] == "transient_local"
    # Endpoint QoS from Fast DDS has no history (the DDS discovery data carries none): rosbag2
    # records what it reports, 'unknown' with depth 0; a middleware that reports it gives 1.
    assert (ref[0]["history"], ref[0]["depth"]) in {("unknown", 0), ("keep_last", 1)}
    assert ref[0]["liveliness"] == "automatic"
    assert ref[0]["avoid_ros_namespace_conventions"] is False
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        # rosbag2 Jazzy writes the endpoint's rmw_time_t as is (infinite: 2**63 - 1 ns).
        sec, nsec = divmod(getattr(endpoint, key).nanoseconds, 1_000_000_000)
        assert ref[0][key] == {"sec": sec, "nsec": nsec}, key
    project = {common.JOINT_STATES_TOPIC: common.STATE_PUB_QOS,
               common.MOTOR_STATES_TOPIC: common.STATE_PUB_QOS,
               common.REFERENCE_TOPIC: common.REFERENCE_QOS,
               common.command_topic("hip"): common.COMMAND_QOS,
               common.command_topic("knee"): common.COMMAND_QOS,
               common.DIAGNOSTICS_TOPIC: common.DIAGNOSTICS_QOS}
    for topic, profiles in offered.items():
        # One profile per publisher (/diagnostics: every node, the recorder too).
        assert len(profiles) == publishers[topic], (topic, profiles)
        want = project[topic]
        assert {(p["reliability"], p["durability"]) for p in profiles} == \
            {(_name(want.reliability), _name(want.durability))}, topic
    # The same lists in the MCAP channels, and the distribution in the MCAP's own metadata.
    with (bag / "run.mcap").open("rb") as f:
        reader = make_reader(f)
        channels = {c.topic: yaml.safe_load(c.metadata["offered_qos_profiles"])
                    for c in reader.get_summary().channels.values()}
        stored = {m.name: yaml.safe_load(m.metadata["serialized_metadata"])
                  for m in reader.iter_metadata()}
    assert channels == offered
    assert stored["rosbag2"]["ros_distro"] == meta["ros_distro"]
    js = bagio.read_joint_states(bag)
    sent = [bagio.stamp_to_ns(m.header.stamp) for m in published.data[common.JOINT_STATES_TOPIC]]
    # The plant's very first state (t0) is in the bag. A rebase (the wall clock stalled for
    # over 0.5 s: leg_plant's module docstring) moves start_ns on afterwards; without one t0
    # is start_ns (seen on CI: 0.53 s of stall between the graph's start and its first tick).
    assert js.t_ns[0] == sent[0]
    if plant.rebases == 0:
        assert js.t_ns[0] == plant.start_ns
    assert js.t_ns.tolist() == sent[:len(js.t_ns)]  # and every one after it, until the close
    with bagio.open_bag(bag) as b:
        last_ref = [data for _, _, _, data in b.raw_messages(["/gait_reference"])][-1]
        last_stamp = bagio.stamp_to_ns(list(b.messages("/gait_reference"))[-1][1].header.stamp)

    # --- the replay ---------------------------------------------------------------------
    player_node = graph.add(rclpy.create_node("player", context=ctx))
    assert player_node.count_publishers("/gait_reference") == 0  # only the player will publish
    player = BagPlayer(player_node, bag)
    q = player.qos["/gait_reference"]
    assert (q.reliability, q.durability) == (ReliabilityPolicy.RELIABLE,
                                            DurabilityPolicy.TRANSIENT_LOCAL)
    assert player.qos["/joint_states"].durability == DurabilityPolicy.VOLATILE
    assert player.play(rate=math.inf) == counts
    # Subscribers that come after the replay: the latched reference still reaches them, as
    # from the original gait_reference node.
    late = graph.add(rclpy.create_node("late_subscriber", context=ctx))
    got: list[bytes] = []
    late.create_subscription(JointTrajectory, "/gait_reference", got.append,
                                  common.REFERENCE_QOS, raw=True)
    assert graph.spin_until(lambda: bool(got) and got[-1] == last_ref, 10.0), len(got)
    # A controller (transient-local subscription, depth 1) on the replay's time line (sim
    # time: a replayed reference is from the past, which a realtime controller refuses as
    # further than stamp_tolerance_s from its wall clock).
    ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=ctx,
                                      parameter_overrides=P(use_sim_time=True)))
    assert graph.spin_until(lambda: bool(ctl._segments)
                            and ctl._segments[-1].seg.stamp_ns == last_stamp, 10.0)
    assert ctl.bad_references == 0 and ctl.implausible_references == 0
    player.destroy()
