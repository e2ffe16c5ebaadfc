"""bag_recorder: record chosen topics into a rosbag2 bag with rosbags (MCAP by default).

Subscribes with ``raw=True`` (the CDR bytes go to the bag untouched, no deserialization) and
writes with :class:`gpcleg_ros.bagio.BagWriter` (rosbag2 metadata version 9 by default, which
``ros2 bag info``, PlotJuggler and Foxglove open). Each message is stamped with its receive
time on the node clock, so in lockstep (``use_sim_time:=true``) the bag is on the simulated
clock. (With sim time, a message taken in the same executor pass as the ``/clock`` tick that
precedes it may get the previous tick's time; the header stamps in the messages are exact.)

Parameters (defaults in brackets):

=====================  ====================================================================
``topics``             topics to record [/joint_states, /motor_states, /gait_reference,
                       /hip/command, /knee/command, /diagnostics]; add ``/clock`` if wanted
``topic_types``        explicit types, entries ``"topic:pkg/msg/Type"`` [[]]; otherwise the
                       type comes from the graph (``get_topic_names_and_types``, checked every
                       ``discovery_period_s``) or from the known types of the standard topics
``output``             bag directory, must not exist [``rosbag2_<UTC date-time>`` in cwd]
``storage``            ``mcap`` | ``sqlite3`` [mcap]
``bag_version``        rosbag2 metadata version, 8 | 9 [9]
``flush_period_s``     every so often (steady clock), make what was recorded survive a SIGKILL (MCAP: close
                       the chunk and flush the file; sqlite3: COMMIT); 0 disables [0.5 s]
``chunk_size_bytes``   MCAP: close a chunk once it holds this many bytes; 0 = rosbags' 1 MiB
                       [262144]
``fsync``              also fsync at each flush (survives a power loss, costs I/O) [false]
``queue_depth``        subscription history depth (KEEP_LAST) [1000]
``reliability``        ``auto`` (match the publishers: best effort if any publisher is best
                       effort, else reliable) | ``reliable`` | ``best_effort`` [auto]
``discovery_period_s`` how often to look for new topics, types and publishers [0.5 s]
``status_period_s``    period of the status on ``/diagnostics`` (counts per topic and the count
                       secured by the last flush); 0 disables [1.0 s]
=====================  ====================================================================

QoS: with publishers present, best effort if any publisher is best effort, transient local if
all are. A topic whose type is known is subscribed at start-up, before it has a publisher,
with the project's publisher QoS (``nodes/common.py``: reliable everywhere, transient local for
``/gait_reference``, so its latched preview is not missed), volatile for other topics. If a
publisher appears that the subscription cannot match (best effort against a reliable
subscription, volatile against a transient-local one), the subscription is recreated to match
it, and a warning says so.

Start-up: the subscriptions are made first, before the rest of the start (the
parameters-file check, 0.1 s; 2.6 s when it imported every node module) and before the bag
is created, so a message published meanwhile waits in the subscription's
queue (``queue_depth`` messages per topic) and is recorded: the bag starts with the first
message each publisher sent after the recorder's subscription matched it.

Offered QoS (what ``ros2 bag play`` republishes with): a topic enters the bag at its first
message, or at the first discovery that sees a publisher of it (other than this node), or at
``close``; it is written with the QoS profile of every publisher on the graph at that moment
(``get_publishers_info_by_topic``: ``TopicEndpointInfo.qos_profile``), as rosbag2's recorder
does. Fast DDS reports history ``unknown`` and depth 0 for every endpoint (the DDS discovery
data has no history policy), so those two are recorded as rosbag2 records them; reliability,
durability, deadline, lifespan and liveliness are the publishers' own.

Stopping: SIGINT or SIGTERM (handlers installed by ``main``) stop the loop, take the messages
already delivered to the subscriptions, close the bag (index, summary, ``metadata.yaml``) and
print the count per topic; a signal during the start-up does the same once the start-up is
done (the subscriptions may hold messages already). After SIGKILL the bag has no
``metadata.yaml`` and no MCAP summary; what was flushed is salvaged by
``gpcleg_ros.bagio.recover_bag`` (see ``bagio``'s docstring): at most the last
``flush_period_s`` of messages is lost.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from gpcleg_ros.bag_qos import import_message_class, to_bag_qos
from gpcleg_ros.bagio import (
    STANDARD_TOPIC_TYPES,
    BagError,
    BagWriter,
    jazzy_typestore,
)
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.bag_recorder_params import (  # noqa: F401  (the names: re-exported)
    DEFAULT_QUEUE_DEPTH,
    DEFAULT_TOPICS,
    PARAMETER_NAMES,
    RELIABILITY_CHOICES,
    bag_recorder_specs,
)
from gpcleg_ros.nodes.base import GpclegNode
from gpcleg_ros.nodes.guard import CallbackGuard
from gpcleg_ros.parameters import ParameterError, declare

#: The project's publisher QoS per standard topic (nodes/common.py): what to subscribe with
#: before a publisher is seen (reliability and durability; the depth is ``queue_depth``).
PROJECT_QOS: dict[str, QoSProfile] = {
    common.JOINT_STATES_TOPIC: common.STATE_PUB_QOS,
    common.MOTOR_STATES_TOPIC: common.STATE_PUB_QOS,
    common.REFERENCE_TOPIC: common.REFERENCE_QOS,
    common.CLOCK_TOPIC: common.CLOCK_QOS,
    common.DIAGNOSTICS_TOPIC: common.DIAGNOSTICS_QOS,
    common.command_topic("hip"): common.COMMAND_QOS,
    common.command_topic("knee"): common.COMMAND_QOS,
}


def parse_topic_types(entries: Sequence[str]) -> dict[str, str]:
    """``["topic:pkg/msg/Type", ...]`` to a dict; ValueError names a bad entry."""
    out = {}
    for e in entries:
        topic, sep, msgtype = e.partition(":")
        if not sep or not topic.startswith("/") or msgtype.count("/") != 2:
            raise ValueError(f"parameter topic_types: entry {e!r} must be "
                             f"'/topic:package/msg/Type'")
        out[topic] = msgtype
    return out


class BagRecorderNode(GpclegNode):
    """Records ``topics`` into a rosbag2 bag; call :meth:`close` to finish the bag."""

    def __init__(self, node_name: str = "bag_recorder", **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        v = declare(self, bag_recorder_specs())  # ParameterError (a ValueError): exit 2
        self._topics = list(v["topics"])
        if any(not t.startswith("/") for t in self._topics):
            raise ParameterError("topics", self._topics, "must be absolute topic names")
        try:
            self._explicit = parse_topic_types([e for e in v["topic_types"] if e])
        except ValueError as exc:
            raise ParameterError("topic_types", list(v["topic_types"]), str(exc)) from None
        output, storage, version = v["output"], v["storage"], v["bag_version"]
        self._flush_period = v["flush_period_s"]
        chunk, fsync, self._depth = v["chunk_size_bytes"], v["fsync"], v["queue_depth"]
        self._reliability = v["reliability"]
        discovery, status = v["discovery_period_s"], v["status_period_s"]
        if not output:
            output = datetime.now(timezone.utc).strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
        self.output = Path(output)
        self.writer: BagWriter | None = None  # opened below, after the subscriptions
        self._subs: dict[str, tuple[Any, ReliabilityPolicy, DurabilityPolicy]] = {}
        self._types: dict[str, str] = {}  # topic -> the type it is subscribed (and recorded) as
        self._waiting_logged: set[str] = set()
        self._flushed_total = 0
        self._closed = False

        # Every callback through the guard (nodes/guard.py): reported, never the process's end.
        self.guard = CallbackGuard(self)
        self._status_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10) \
            if status > 0.0 else None
        # Subscribe first: the parameters-file check and the bag's opening come after it.
        # Subscribed before, the recorder misses nothing its publishers send meanwhile: the
        # messages wait in the subscriptions' queues (queue_depth each) until the executor
        # spins. (Subscribed after, a realtime recording lost its first ~2.5 s.)
        try:
            self._discover()
            # A parameters-file key nothing uses, or no section of its own
            # (ParameterFileError is a ValueError: main exits 2).
            common.check_parameter_files(self, PARAMETER_NAMES, kwargs)
            try:
                self.writer = BagWriter(output, storage=storage, version=version,
                                        chunk_size_bytes=chunk, fsync=fsync).open()
            except BagError as err:
                raise ValueError(f"parameter output={output!r}: {err}") from None
            self._add_published_topics()
            # Housekeeping runs on the steady clock: with use_sim_time the sim clock may not
            # have started (or may be paused), and a flush must still happen.
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            wrap = self.guard.wrap
            self.create_timer(discovery, wrap("discovery timer", self._discover), clock=steady)
            if self._flush_period > 0.0:
                self.create_timer(self._flush_period, wrap("flush timer", self.flush),
                                  clock=steady)
            if status > 0.0:
                self.create_timer(status, wrap("status timer", self._publish_status),
                                  clock=steady)
        except BaseException:  # refused, or a signal during start-up (main's KeyboardInterrupt)
            for sub, _, _ in self._subs.values():
                self.destroy_subscription(sub)
            self._subs.clear()
            if self.writer is not None:  # nothing recorded yet: leave a closed, empty bag
                self.writer.close()
            raise
        self.get_logger().info(f"recording {self._topics} to {self.output} ({storage})")

    # ------------------------------------------------------------------ subscriptions
    @property
    def counts(self) -> dict[str, int]:
        return {t: self.writer.counts.get(t, 0) for t in self._topics}

    @property
    def total(self) -> int:
        return self.writer.total

    @property
    def flushed_total(self) -> int:
        """Messages secured against a SIGKILL by the last flush."""
        return self._flushed_total

    @property
    def subscribed(self) -> dict[str, str]:
        """topic -> QoS of its subscription, e.g. 'reliable/volatile'."""
        return {t: f"{r.name.lower()}/{d.name.lower()}" for t, (_, r, d) in self._subs.items()}

    def _type_for(self, topic: str, graph: dict[str, list[str]]) -> str | None:
        if topic in self._explicit:
            return self._explicit[topic]
        types = graph.get(topic, [])
        if len(types) == 1:
            return types[0]
        if len(types) > 1:
            self.get_logger().error(f"topic {topic}: several types {types} on the graph; set "
                                    f"topic_types to choose one")
            return None
        return STANDARD_TOPIC_TYPES.get(topic)

    def _reliability_for(self, topic: str, pubs: list[Any]) -> ReliabilityPolicy:
        if self._reliability == "reliable":
            return ReliabilityPolicy.RELIABLE
        if self._reliability == "best_effort":
            return ReliabilityPolicy.BEST_EFFORT
        if not pubs and topic in PROJECT_QOS:
            return PROJECT_QOS[topic].reliability
        if any(p.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for p in pubs):
            return ReliabilityPolicy.BEST_EFFORT
        return ReliabilityPolicy.RELIABLE

    @staticmethod
    def _durability_for(topic: str, pubs: list[Any]) -> DurabilityPolicy:
        # A transient-local subscription matches only transient-local publishers.
        if not pubs:
            return PROJECT_QOS[topic].durability if topic in PROJECT_QOS \
                else DurabilityPolicy.VOLATILE
        if all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs):
            return DurabilityPolicy.TRANSIENT_LOCAL
        return DurabilityPolicy.VOLATILE

    def _graph_publishers(self, topic: str) -> list[Any]:
        """The topic's publishers on the graph (TopicEndpointInfo), but this node's own
        status publisher on /diagnostics, which must not decide how to subscribe."""
        return [p for p in self.get_publishers_info_by_topic(topic)
                if p.node_name != self.get_name() or topic != "/diagnostics"]

    def _discover(self) -> None:
        if self._closed:
            return
        graph = {name: types for name, types in self.get_topic_names_and_types()}
        for topic in list(self._topics):
            pubs = self._graph_publishers(topic)
            if topic in self._subs:
                sub, rel, dur = self._subs[topic]
                want_rel = self._reliability_for(topic, pubs)
                want_dur = self._durability_for(topic, pubs)
                if (rel == ReliabilityPolicy.RELIABLE and want_rel == ReliabilityPolicy.BEST_EFFORT
                        or dur == DurabilityPolicy.TRANSIENT_LOCAL
                        and want_dur == DurabilityPolicy.VOLATILE):
                    self.get_logger().warning(
                        f"topic {topic}: a publisher that this subscription does not match "
                        f"appeared; resubscribing {want_rel.name.lower()}, volatile")
                    self.destroy_subscription(sub)
                    del self._subs[topic]
                    # Volatile: a transient-local history was already received once.
                    self._subscribe(topic, self._types[topic], pubs,
                                    durability=DurabilityPolicy.VOLATILE)
                continue
            msgtype = self._type_for(topic, graph)
            if msgtype is None:
                if topic not in self._waiting_logged:
                    self.get_logger().info(f"topic {topic}: type unknown, waiting for a publisher")
                    self._waiting_logged.add(topic)
                continue
            if graph.get(topic) and msgtype not in graph[topic]:
                self.get_logger().warning(f"topic {topic}: recording as {msgtype}, but the graph "
                                          f"has {graph[topic]}")
            self._subscribe(topic, msgtype, pubs)
        self._add_published_topics()

    def _subscribe(self, topic: str, msgtype: str, pubs: list[Any],
                   durability: DurabilityPolicy | None = None) -> None:
        try:
            cls = import_message_class(msgtype)
            # Checked now, added to the bag when it has a message or a publisher (_add_topic).
            if msgtype not in jazzy_typestore().fielddefs:
                raise ValueError(f"message type {msgtype!r} is not in the ROS 2 Jazzy "
                                 f"typestore")
        except ValueError as err:
            self.get_logger().error(f"topic {topic}: not recorded: {err}")
            self._topics.remove(topic)
            return
        rel = self._reliability_for(topic, pubs)
        dur = self._durability_for(topic, pubs) if durability is None else durability
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self._depth, reliability=rel,
                         durability=dur)
        sub = self.create_subscription(
            cls, topic, self.guard.wrap(topic, lambda data, t=topic: self._on_message(t, data)),
            qos, raw=True)
        self._subs[topic] = (sub, rel, dur)
        self._types[topic] = msgtype

    def _add_topic(self, topic: str) -> None:
        """Put ``topic`` into the bag with the QoS its publishers offer now (all of them,
        this node's own /diagnostics publisher too: its messages are recorded as well)."""
        assert self.writer is not None
        offered = [to_bag_qos(p.qos_profile) for p in self.get_publishers_info_by_topic(topic)]
        self.writer.add_topic(topic, self._types[topic], offered)

    def _add_published_topics(self) -> None:
        """Add the subscribed topics that have a publisher (besides this node) to the bag."""
        if self.writer is None or self._closed:
            return
        for topic in self._subs:
            if not self.writer.has_topic(topic) and self._graph_publishers(topic):
                self._add_topic(topic)

    def _on_message(self, topic: str, data: bytes) -> None:
        if self._closed:
            return
        if not self.writer.has_topic(topic):  # its first message came before a discovery
            self._add_topic(topic)
        self.writer.write_raw(topic, self.get_clock().now().nanoseconds, data)

    # ------------------------------------------------------------------ flush, status, close
    def flush(self) -> int:
        """Secure what was recorded so far against a SIGKILL (see module docstring)."""
        if self._closed:
            return 0
        n = self.writer.flush()
        self._flushed_total = self.writer.total
        return n

    def _publish_status(self) -> None:
        if self._closed or self._status_pub is None:
            return
        st = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"{self.get_name()}: bag",
                              hardware_id=str(self.output),
                              message=f"recording {self.total} messages")
        if self.guard.active():
            st.level = DiagnosticStatus.ERROR
            st.message = f"callback error: {self.guard.last_error}; {st.message}"
        st.values = [KeyValue(key=t, value=str(c)) for t, c in self.counts.items()]
        st.values += [KeyValue(key="total", value=str(self.total)),
                      KeyValue(key="flushed", value=str(self._flushed_total)),
                      KeyValue(key="subscribed", value=",".join(sorted(self._subs))),
                      KeyValue(key="callback_errors", value=str(self.guard.total))]
        msg = DiagnosticArray(status=[st])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._status_pub.publish(msg)

    def drain(self, executor: Any, idle_s: float = 0.15, max_s: float = 2.0) -> None:
        """Take the messages already delivered to the subscriptions (after a stop request)."""
        t_end = time.monotonic() + max_s
        last, idle_since = self.total, time.monotonic()
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.02)
            if self.total != last:
                last, idle_since = self.total, time.monotonic()
            elif time.monotonic() - idle_since >= idle_s:
                break

    def close(self) -> dict[str, int]:
        """Close the bag (idempotent); returns the per-topic counts. A subscribed topic
        that never had a message is in the bag too, with the publishers it has now (if any)."""
        if not self._closed:
            for topic in self._subs:
                if not self.writer.has_topic(topic):
                    self._add_topic(topic)
            self._closed = True
            for sub, _, _ in self._subs.values():
                self.destroy_subscription(sub)
            self._subs.clear()
            self.writer.close()
        return self.counts


def format_counts(output: Path, counts: dict[str, int]) -> str:
    lines = [f"bag_recorder: closed {output}: {sum(counts.values())} messages"]
    lines += [f"  {topic}: {n}" for topic, n in counts.items()]
    return "\n".join(lines)


#: After the stop request, take what was already delivered: until nothing came for
#: DRAIN_IDLE_S, for at most DRAIN_MAX_S (a running graph keeps publishing, so the drain
#: never goes idle then), so that the process exits well within a second of the signal.
DRAIN_IDLE_S = 0.05
DRAIN_MAX_S = 0.1


def main(args: Sequence[str] | None = None) -> int:
    """``ros2 run gpcleg_ros bag_recorder --ros-args -p output:=DIR ...``

    SIGINT / SIGTERM (common.ShutdownSignals): stop spinning, take the messages already
    delivered (``drain``, at most DRAIN_MAX_S), close the bag, print the counts, exit 0.
    Exit code 2 on a refused parameter or parameters file."""
    bad_file = common.check_params_files_readable(list(sys.argv if args is None else args))
    if bad_file is not None:
        print(f"bag_recorder: error: {bad_file}", file=sys.stderr)
        return 2
    signals = common.ShutdownSignals().install()
    node = executor = None
    rc = 0
    try:
        common.init_rclpy(args)
        # The recorder subscribes early in its constructor (see its start-up note): from there
        # on a signal must be a stop request, so the bag is closed with what the subscriptions
        # already hold, not an interruption that loses it (a repeated signal still ends it).
        signals.interruptible = False
        node = BagRecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        common.spin_until_shutdown(executor, signals=signals)
        signals.announce(node)
        node.drain(executor, idle_s=DRAIN_IDLE_S, max_s=DRAIN_MAX_S)
    except KeyboardInterrupt:  # a signal during start-up
        pass
    except ValueError as err:
        print(f"bag_recorder: error: {err}", file=sys.stderr)
        rc = 2
    finally:
        signals.interruptible = False
        try:
            if node is not None:
                counts = node.close()
                print(format_counts(node.output, counts), flush=True)
                if executor is not None:
                    executor.remove_node(node)
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            signals.uninstall()
    return rc


if __name__ == "__main__":
    sys.exit(main())
