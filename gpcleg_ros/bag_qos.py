"""QoS in bags, both ways, as rosbag2 Jazzy does it, and message classes by type name.

- :func:`to_bag_qos`: an rclpy profile (a publisher's ``TopicEndpointInfo.qos_profile``) as
  rosbags' ``Qos``, what the recorder writes into ``offered_qos_profiles``;
- :func:`playback_qos`: the profile to republish a topic with, from its recorded offers
  (rosbag2's ``Rosbag2QoS::adapt_offer_to_recorded_offers``), what the player uses;
- :func:`endpoint_offer`: the offer as Fast DDS reports a publisher (history unknown, depth 0,
  infinite durations), for tests and tools that build one;
- :func:`import_message_class`: ``"pkg/msg/Type"`` to the rclpy message class.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

#: RMW_DURATION_INFINITE (2**63 - 1 ns) as rosbag2 Jazzy writes a discovered endpoint's
#: infinite duration: sec 9223372036, nsec 854775807.
INFINITE = QosTime(9223372036, 854775807)


def import_message_class(msgtype: str) -> Any:
    """``"pkg/msg/Type"`` to the rclpy message class; ValueError names the type."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ValueError(f"message type {msgtype!r}: expected 'package/msg/Type'")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as err:
        raise ValueError(f"message type {msgtype!r} is not importable here: {err}") from None


def _qos_time(d: Any) -> QosTime:
    # rosbag2 Jazzy writes the endpoint's rmw_time_t as is: the infinite duration reported for
    # discovered endpoints (RMW_DURATION_INFINITE, 2**63 - 1 ns) becomes sec 9223372036,
    # nsec 854775807.
    return QosTime(*divmod(int(d.nanoseconds), 1_000_000_000))


def to_bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile (e.g. a publisher's ``TopicEndpointInfo.qos_profile``) as
    rosbags' ``Qos`` for ``offered_qos_profiles``: every policy as given, durations split into
    (sec, nsec) as rosbag2 Jazzy writes them."""
    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def endpoint_offer(reliability: QosReliability = QosReliability.RELIABLE,
                   durability: QosDurability = QosDurability.VOLATILE,
                   deadline: QosTime = INFINITE) -> Qos:
    """A publisher's offer as Fast DDS reports it in the endpoint info (history unknown,
    depth 0, infinite lifespan and lease, automatic liveliness)."""
    return Qos(QosHistory.UNKNOWN, 0, reliability, durability, deadline, INFINITE,
               QosLiveliness.AUTOMATIC, INFINITE, False)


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
