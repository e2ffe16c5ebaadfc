"""nodes/pinned_input.py: the writer of each message, pinning, release, and the node guard."""

from __future__ import annotations

import time

import rclpy
from sensor_msgs.msg import JointState

from gpcleg_ros import conversions as cv
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.guard import CallbackGuard
from gpcleg_ros.nodes.pinned_input import PinnedInput

TOPIC = "/pin_test"


def _setup(graph, **kw):
    got: list[tuple[str, bytes, int]] = []
    owner = graph.add(rclpy.create_node("owner", context=graph.ctx))
    accept = kw.pop("accept", lambda data: True)

    def handler(data: bytes, name: str, gid: bytes) -> bool:
        ok = accept(data)
        if ok:
            got.append((name, gid, cv.RawJointStateReader(["a"], require_effort=False,
                                                          field="s").read(data).stamp_ns))
        return ok

    foreign: list[tuple[str, int]] = []
    pin = PinnedInput(owner, JointState, TOPIC, common.STATE_SUB_QOS, handler,
                      on_foreign=lambda n, c: foreign.append((n, c)), **kw)
    writers = {}
    for name in ("alpha", "beta"):
        node = graph.add(rclpy.create_node(name, context=graph.ctx))
        writers[name] = node.create_publisher(JointState, TOPIC, common.STATE_PUB_QOS)
    assert graph.spin_until(lambda: all(w.get_subscription_count() >= 2
                                        for w in writers.values()), 5.0)
    return owner, pin, writers, got, foreign


def _msg(stamp_ns: int) -> JointState:
    return cv.arrays_to_joint_state(stamp_ns, ["a"], [0.0], [0.0], [0.0])


def test_each_message_carries_its_writers_gid_and_node(graph) -> None:
    owner, pin, writers, got, foreign = _setup(graph)
    writers["alpha"].publish(_msg(1))
    assert graph.spin_until(lambda: len(got) == 1, 5.0)
    graph_gids = {bytes(i.endpoint_gid[:16]): i.node_name
                  for i in owner.get_publishers_info_by_topic(TOPIC)}
    name, gid, _ = got[0]
    assert name == "alpha" and graph_gids[gid] == "alpha"   # rmw's GID = the graph's
    assert pin.pinned_node == "alpha" and pin.stats.pins == 1
    for k in range(5):
        writers["beta"].publish(_msg(100 + k))
        writers["alpha"].publish(_msg(2 + k))
    assert graph.spin_until(lambda: len(got) == 6 and len(foreign) == 5, 5.0)
    assert [s for n, _, s in got] == [1, 2, 3, 4, 5, 6]       # beta's never reached it
    assert pin.stats.refused == {"beta": 5} and foreign[-1] == ("beta", 5)
    pin.close()


def test_only_an_accepted_message_pins_and_allowed_names_are_kept(graph) -> None:
    owner, pin, writers, got, foreign = _setup(
        graph, allowed=("beta",), accept=lambda data: True)
    writers["alpha"].publish(_msg(1))
    assert graph.spin_until(lambda: pin.stats.refused.get("alpha") == 1, 5.0)
    assert pin.pinned_gid is None and got == []
    writers["beta"].publish(_msg(2))
    assert graph.spin_until(lambda: len(got) == 1, 5.0)
    assert pin.pinned_node == "beta"
    pin.close()


def test_garbage_pins_nothing(graph) -> None:
    owner, pin, writers, got, foreign = _setup(graph, accept=lambda data: False)
    writers["alpha"].publish(_msg(1))
    assert graph.spin_until(lambda: pin.doorbell.get_publisher_count() >= 2, 5.0)
    graph.spin_for(0.3)
    assert pin.pinned_gid is None and foreign == []
    pin.close()


def test_a_silent_pinned_writer_is_replaced_after_release_after_s(graph) -> None:
    owner, pin, writers, got, foreign = _setup(graph, release_after_s=0.3)
    writers["alpha"].publish(_msg(1))
    assert graph.spin_until(lambda: len(got) == 1, 5.0)
    writers["beta"].publish(_msg(2))         # alpha spoke just now: beta is foreign
    assert graph.spin_until(lambda: len(foreign) == 1, 5.0)
    time.sleep(0.35)
    writers["beta"].publish(_msg(3))         # alpha silent past 0.3 s: beta takes over
    assert graph.spin_until(lambda: len(got) == 2, 5.0)
    assert pin.pinned_node == "beta" and pin.stats.pins == 2 and len(foreign) == 1
    pin.close()


def test_newest_only_hands_over_the_newest_message_of_a_drain(graph) -> None:
    owner, pin, writers, got, foreign = _setup(graph, newest_only=True)
    writers["alpha"].publish(_msg(1))
    assert graph.spin_until(lambda: len(got) == 1, 5.0)
    for k in range(2, 12):
        writers["alpha"].publish(_msg(k))
    time.sleep(0.2)               # all ten wait in the reader
    n = pin.drain()
    assert n == 10 and got[-1][2] == 11 and pin.stats.superseded == 9
    pin.close()


def test_the_guard_catches_reports_and_lets_the_node_run(graph) -> None:
    node = graph.add(rclpy.create_node("guarded", context=graph.ctx))
    seen: list[tuple[str, str]] = []
    guard = CallbackGuard(node, on_error=lambda name, exc: seen.append((name, str(exc))))
    calls = {"n": 0}

    def tick() -> None:
        calls["n"] += 1
        if calls["n"] <= 3:
            raise MemoryError("a 3 TiB table")
    node.create_timer(0.01, guard.wrap("tick", tick))
    assert graph.spin_until(lambda: calls["n"] >= 6, 5.0)     # the executor kept running
    assert guard.errors == {"tick": 3} and guard.active()
    assert guard.last_error == "tick: MemoryError: a 3 TiB table"
    assert seen == [("tick", "a 3 TiB table")] * 3
    assert guard.values()["callback_errors"] == 3


def test_the_guard_drops_an_error_quietly_once_the_context_is_shut_down() -> None:
    """During shutdown an exception is the shutdown itself (a publish on a dead context): not
    reported, and not raised into the executor (which would log it as FATAL)."""
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("shutting_down", context=ctx)
    guard = CallbackGuard(node)

    def fail() -> None:
        raise RuntimeError("publisher's context is invalid")
    wrapped = guard.wrap("timer", fail)
    rclpy.shutdown(context=ctx)
    assert wrapped() is None
    assert guard.total == 0
