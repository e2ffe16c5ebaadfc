"""Fixtures for the node tests: a private rclpy context and a graph builder.

Every test gets its own rclpy Context (and the session's private DDS domain with discovery
OFF, from test/conftest.py), so it only ever sees the traffic it made. Tests that talk to child
processes take ``localhost_ros_context`` instead: the same private context, initialised with
the children's environment (the session's domain, discovery limited to localhost).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator

import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from gpcleg_ros.nodes.common import make_executor


class Recorder:
    """A node that stores every message of some topics (raw bytes or decoded)."""

    def __init__(self, ctx: Context, topics: dict[str, type], raw: bool = False,
                 name: str = "test_recorder") -> None:
        self.node = rclpy.create_node(name, context=ctx)
        self.data: dict[str, list] = defaultdict(list)
        qos = QoSProfile(depth=100000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, msg_type in topics.items():
            self.node.create_subscription(
                msg_type, topic, (lambda m, t=topic: self.data[t].append(m)), qos, raw=raw)


class Graph:
    """Nodes spinning on one EventsExecutor in a private context."""

    def __init__(self, ctx: Context, executor: str = "events") -> None:
        self.ctx = ctx
        self.executor = make_executor(executor, context=ctx)
        self.nodes: list[Node] = []

    def add(self, node: Node) -> Node:
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def remove(self, node: Node) -> None:
        """Take a node out (as if its process died): no callbacks after this returns."""
        self.executor.remove_node(node)
        self.nodes.remove(node)
        # EventsExecutor may still deliver events queued for it: let them drain first.
        self.spin_for(0.05)
        node.destroy_node()

    def recorder(self, topics: dict[str, type], raw: bool = False,
                 name: str = "test_recorder") -> Recorder:
        rec = Recorder(self.ctx, topics, raw, name)
        self.add(rec.node)
        return rec

    def spin_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return predicate()

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_future(self, future, timeout_s: float) -> bool:
        self.executor.spin_until_future_complete(future, timeout_sec=timeout_s)
        return future.done()

    def close(self) -> None:
        for n in list(self.nodes):
            try:
                self.executor.remove_node(n)
            except Exception:  # noqa: BLE001
                pass
            n.destroy_node()
        self.executor.shutdown()


def _private_context() -> Iterator[Context]:
    """A new, initialised rclpy Context, shut down afterwards (rcl reads ROS_DOMAIN_ID and
    ROS_AUTOMATIC_DISCOVERY_RANGE from the environment at init)."""
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def ros_context() -> Iterator[Context]:
    """A private, initialised rclpy Context (discovery OFF), shut down after the test."""
    yield from _private_context()


@pytest.fixture
def localhost_ros_context(ros_env, monkeypatch) -> Iterator[Context]:
    """A private rclpy Context in this process that can talk to the test's child processes:
    initialised with their domain and localhost discovery (see test/conftest.py
    isolated_ros_env), shut down after the test; the environment is restored after that."""
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(key, ros_env[key])
    yield from _private_context()


@pytest.fixture
def graph(ros_context):
    """A Graph on the test's private context."""
    g = Graph(ros_context)
    try:
        yield g
    finally:
        g.close()


def params(**kw) -> list[Parameter]:
    """Parameter list from keyword arguments."""
    return [Parameter(k, value=v) for k, v in kw.items()]


@pytest.fixture
def P() -> Callable[..., list[Parameter]]:
    """``P(rate_hz=100.0, ...)`` -> list of rclpy Parameters (for parameter_overrides)."""
    return params


def sim(extra: Iterable[Parameter] = ()) -> list[Parameter]:
    return [Parameter("use_sim_time", value=True), *extra]


@pytest.fixture
def SIM() -> Callable[..., list[Parameter]]:
    """``SIM(rate_hz=...)`` -> overrides with use_sim_time true (lockstep nodes)."""
    return lambda **kw: sim(params(**kw))


@pytest.fixture
def graph_class() -> type[Graph]:
    """The Graph class, for tests that build graphs on contexts of their own."""
    return Graph
