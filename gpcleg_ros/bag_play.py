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
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import (
    QoSProfile,
)

from gpcleg_ros.bag_qos import DEFAULT_DEPTH, import_message_class, playback_qos  # noqa: F401  (DEFAULT_DEPTH: re-exported)
from gpcleg_ros.bagio import open_bag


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
