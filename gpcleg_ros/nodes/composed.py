"""composed: run any chosen set of the nodes in one process, as ROS 2 composition does.

Each node stays a separate Node object with its own name, parameters and the same topics as
when it runs alone, so a parameters file written for separate processes works unchanged.
Messages still go through the middleware, but without leaving the process.

    composed --nodes leg_plant,gait_reference,gpc_hip,gpc_knee [--executor events|single|multi]
             [--threads N] [--rt-priority P] --ros-args --params-file config/paper_100hz.yaml

Node names: leg_plant, gait_reference, gpc_hip, gpc_knee, pid_hip, pid_knee, and (when their
modules are installed) identifier, model_adapter, bag_recorder. ``gpc_<joint>`` / ``pid_<joint>`` set the
``joint`` parameter from the name. The executor defaults to EventsExecutor (several times
faster than SingleThreadedExecutor in rclpy). ``multi`` (rclpy's MultiThreadedExecutor) works
but is slow and erratic for this ping-pong graph in Jazzy (a 1 s lockstep run took 0.3 to 17 s
of wall time, measured): use it only to compare. ``--rt-priority P`` puts the process on
SCHED_FIFO priority P before rclpy starts (so the DDS threads inherit it) and exits with code 3
and the errno reason when the system refuses. With leg_plant in the set and its
``max_duration_s`` > 0, the process exits when the plant stops stepping.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

from rclpy.node import Node
from rclpy.task import Future

from gpcleg_ros.nodes import common


def _lazy(module: str, cls: str, node_name: str, **kwargs: object) -> Callable[[], Node]:
    def make() -> Node:
        mod = importlib.import_module(module)
        return getattr(mod, cls)(node_name, **kwargs)
    return make


#: name -> factory of the node that runs under that name.
NODE_FACTORIES: dict[str, Callable[[], Node]] = {
    "leg_plant": _lazy("gpcleg_ros.nodes.leg_plant", "LegPlantNode", "leg_plant"),
    "gait_reference": _lazy("gpcleg_ros.nodes.gait_reference", "GaitReferenceNode",
                            "gait_reference"),
    "gpc_hip": _lazy("gpcleg_ros.nodes.gpc_controller", "GpcControllerNode", "gpc_hip",
                     joint="hip"),
    "gpc_knee": _lazy("gpcleg_ros.nodes.gpc_controller", "GpcControllerNode", "gpc_knee",
                      joint="knee"),
    "pid_hip": _lazy("gpcleg_ros.nodes.pid_controller", "PidControllerNode", "pid_hip",
                     joint="hip"),
    "pid_knee": _lazy("gpcleg_ros.nodes.pid_controller", "PidControllerNode", "pid_knee",
                      joint="knee"),
    "identifier": _lazy("gpcleg_ros.nodes.identifier", "IdentifierNode", "identifier"),
    "model_adapter": _lazy("gpcleg_ros.nodes.model_adapter", "ModelAdapterNode",
                           "model_adapter"),
    "bag_recorder": _lazy("gpcleg_ros.nodes.bag_recorder", "BagRecorderNode", "bag_recorder"),
}


def parse_nodes(text: str) -> list[str]:
    """Comma-separated node names -> list; ValueError naming an unknown or repeated one."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError("--nodes is empty: name at least one of " + ", ".join(NODE_FACTORIES))
    for n in names:
        if n not in NODE_FACTORIES:
            raise ValueError(f"--nodes: unknown node {n!r}; known: {', '.join(NODE_FACTORIES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"--nodes {text!r}: a node is named twice")
    return names


def main(args: list[str] | None = None) -> int:
    """Console entry point (see the module docstring); ``args`` is a full argv."""
    argv = list(sys.argv if args is None else args)
    opts, ros_args = common.parse_runner_args(argv, __doc__.splitlines()[0], allow_nodes=True)
    try:
        names = parse_nodes(opts.nodes)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if opts.executor is None:
        opts.executor = "events"

    def done(nodes: list[Node]) -> Future | None:
        for name, node in zip(names, nodes):
            if name == "leg_plant" and node.cfg.max_duration_s > 0:
                return node.done
        return None

    return common.spin_factories([NODE_FACTORIES[n] for n in names], opts, ros_args, done)


if __name__ == "__main__":
    sys.exit(main())
