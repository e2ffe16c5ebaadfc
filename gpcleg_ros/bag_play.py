"""Replay a rosbag2 bag on ROS as ``ros2 bag play`` does (rosbag2_transport's Player).

One publisher per topic, with the QoS rosbag2 chooses from the bag's ``offered_qos_profiles``
(:func:`playback_qos`), publishing the recorded CDR bytes as they are (no deserialization) at
their recorded receive times, scaled by ``rate``. A transient-local topic, such as
``/gait_reference``, is republished transient local, so a subscriber that comes after the
replay still gets its latest messages, as from the original publisher; that needs the
publishers alive, so :class:`BagPlayer` keeps them until :meth:`BagPlayer.destroy`.

    player = BagPlayer(node, "bags/run1")          # publishers made now
    player.play(rate=1.0)                          # blocks; rate=math.inf: as fast as possible
    ...
    player.destroy()

:meth:`BagPlayer.play` only publishes; it does not spin ``node``, so it may run in a thread of
its own while an executor spins (rclpy publishers are thread-safe).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import Qos, QosTime

from gpcleg_ros.bagio import open_bag
from gpcleg_ros.nodes.bag_recorder import import_message_class

#: rosbag2's default publisher offer (Rosbag2QoS{} = rclcpp::QoS(rmw_qos_profile_default.depth)):
#: keep last 10, reliable, volatile. Also the depth of every adapted offer (default_history()).
DEFAULT_DEPTH = 10

# Durations rosbag2 reads as infinite (rosbag2_storage/qos.cpp): RMW_DURATION_INFINITE and the
# values Foxy's rmw implementations wrote for it.
_INFINITE = {(9223372036, 854775807), (2147483647, 4294967295), (2147483647, 2147483647)}


def _duration(t: QosTime) -> Duration:
    """A recorded (sec, nsec) as an rclpy Duration; infinite as 0 (rmw's "default", which
    every DDS takes as infinite for deadline, lifespan and liveliness lease)."""
    ns = int(t.sec) * 1_000_000_000 + int(t.nsec)
    return Duration() if (int(t.sec), int(t.nsec)) in _INFINITE or ns >= 2**63 - 1 \
        else Duration(nanoseconds=ns)


def _same_offer(a: Qos, b: Qos) -> bool:
    # rosbag2's all_profiles_effectively_same: history and lifespan are local, not compared.
    return (a.reliability == b.reliability and a.durability == b.durability
            and a.deadline == b.deadline and a.liveliness == b.liveliness
            and a.liveliness_lease_duration == b.liveliness_lease_duration)


def playback_qos(profiles: Sequence[Qos]) -> QoSProfile:
    """The QoS to republish a topic with, from the profiles its publishers offered when it was
    recorded (rosbag2's ``Rosbag2QoS::adapt_offer_to_recorded_offers``):

    - none recorded: rosbag2's default, keep last 10, reliable, volatile;
    - all the same in what decides compatibility (reliability, durability, deadline,
      liveliness and its lease): that profile, with keep last 10 (rosbag2 replaces the history:
      endpoint QoS has none, Fast DDS reports history unknown, depth 0);
    - mixed: the default (so transient local only if every publisher offered it).
    """
    if not profiles or not all(_same_offer(profiles[0], p) for p in profiles[1:]):
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEFAULT_DEPTH,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    p = profiles[0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=DEFAULT_DEPTH,
        reliability=ReliabilityPolicy(p.reliability.value),
        durability=DurabilityPolicy(p.durability.value),
        deadline=_duration(p.deadline), lifespan=_duration(p.lifespan),
        liveliness=LivelinessPolicy(p.liveliness.value),
        liveliness_lease_duration=_duration(p.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(p.avoid_ros_namespace_conventions))


class BagPlayer:
    """Publishers for a bag's topics and a replay of its messages (see the module docstring).

    ``topics``: the topics to replay (default: every topic of the bag); each must be in the
    bag and of a type importable here. ``qos``: topic -> the QoSProfile its publisher uses.
    """

    def __init__(self, node: Node, bag: str | Path, topics: Iterable[str] | None = None) -> None:
        self.node = node
        self.path = Path(bag)
        with open_bag(self.path) as b:
            self.topics = list(b.topics) if topics is None else list(topics)
            for t in self.topics:
                b.require(t)
            self.qos: dict[str, QoSProfile] = {t: playback_qos(b.offered_qos(t))
                                               for t in self.topics}
            types = {t: b.topics[t].msgtype for t in self.topics}
        self.publishers: dict[str, Any] = {
            t: node.create_publisher(import_message_class(types[t]), t, self.qos[t])
            for t in self.topics}

    def play(self, rate: float = 1.0, stop: threading.Event | None = None) -> dict[str, int]:
        """Publish every message of the topics, in recorded order, the message recorded at
        t_k (ns) at wall time start + (t_k - t_0) / ``rate`` (steady clock); ``rate``
        = math.inf publishes as fast as possible. Returns the count published per topic;
        ``stop`` set ends the replay early."""
        if not rate > 0.0:
            raise ValueError(f"rate={rate!r}: must be > 0 (math.inf: as fast as possible)")
        stop = stop or threading.Event()
        counts = dict.fromkeys(self.topics, 0)
        t0_bag: int | None = None
        t0_wall = time.monotonic_ns()
        with open_bag(self.path) as b:
            for topic, _, t_ns, data in b.raw_messages(self.topics):
                if t0_bag is None:
                    t0_bag = t_ns
                delay_s = 0.0 if math.isinf(rate) else \
                    (t0_wall + (t_ns - t0_bag) / rate - time.monotonic_ns()) * 1e-9
                if stop.wait(max(delay_s, 0.0)):  # sleeps until due; True: stop was set
                    break
                self.publishers[topic].publish(data)
                counts[topic] += 1
        return counts

    def destroy(self) -> None:
        """Destroy the publishers (a latched message is no longer offered after this)."""
        for pub in self.publishers.values():
            self.node.destroy_publisher(pub)
        self.publishers.clear()
