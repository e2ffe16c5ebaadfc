"""What every node shares: QoS profiles, topic names, executors, real-time priority, main().

QoS (all RELIABLE: a best-effort publisher would not reach a reliable subscriber, and every
message of the control loop matters):

=================  ===========  ===============  =====  ==========================================
topic              reliability  durability       depth  why
=================  ===========  ===============  =====  ==========================================
/joint_states      reliable     volatile         10     publisher keeps a few for recorders
  (controller sub)                               1      a controller answers the newest state only
/<joint>/command   reliable     volatile         10     few in flight; garbage must not evict
/motor_states      reliable     volatile         10
/clock             reliable     volatile         10     reaches rclpy's best-effort time source too
/gait_reference    reliable     transient_local  1      a late controller still gets the latest one
/diagnostics       reliable     volatile         10
=================  ===========  ===============  =====  ==========================================

The per-step topics (/joint_states, /motor_states, /<joint>/command, /clock) are published
as preallocated serialized messages and read with raw subscriptions (conversions: the CDR
fast path); on the wire they are ordinary messages of their types.
"""

from __future__ import annotations

import argparse
import functools
import gc
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import (Executor, ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rclpy.timer import Timer

from gpcleg_ros import parameters
from gpcleg_ros.parameters import RCLPY_PARAMETERS, ParameterError, Spec, choice, floating

JOINT_STATES_TOPIC = "/joint_states"
MOTOR_STATES_TOPIC = "/motor_states"
CLOCK_TOPIC = "/clock"
REFERENCE_TOPIC = "/gait_reference"
DIAGNOSTICS_TOPIC = "/diagnostics"


def command_topic(joint: str) -> str:
    """The per-joint command topic, ``/<joint>/command``."""
    return f"/{joint}/command"


def _qos(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


STATE_PUB_QOS = _qos(10)
STATE_SUB_QOS = _qos(1)
COMMAND_QOS = _qos(10)
CLOCK_QOS = _qos(10)
REFERENCE_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = _qos(10)

EXECUTORS = ("events", "single", "multi")
#: EventsExecutor: a safety re-check of the context this often (normally the shutdown itself
#: ends the spin at once).
SPIN_CHECK_S = 3600.0


def common_specs(diagnostics_period_s: float = 1.0) -> list[Spec]:
    """Parameters every node declares."""
    return [
        Spec("executor", "events", "executor used when the node runs alone: events "
             "(rclpy.experimental.EventsExecutor, fastest), single (SingleThreadedExecutor) or "
             "multi (MultiThreadedExecutor)", choice(EXECUTORS), read_only=True),
        Spec("diagnostics_period_s", diagnostics_period_s,
             "period of the /diagnostics status (wall clock)", floating(gt=0.0), unit="s",
             read_only=True),
    ]


@functools.lru_cache(maxsize=1)
def package_parameter_names() -> frozenset[str]:
    """Every parameter name some node of this package declares, listed statically from the
    nodes' spec functions (both joints of both controllers), plus rclpy's own.

    A wildcard ("/**") section of a parameters file reaches every node and each node declares
    only what it uses (the plant both motors, a controller its joint's motor, gait_reference
    none), so a key there is an error only when no node knows it: this is that set."""
    from gpcleg_ros.core.leg import JOINTS
    from gpcleg_ros.nodes.bag_recorder import PARAMETER_NAMES as BAG_RECORDER_PARAMETERS
    from gpcleg_ros.nodes.controller_params import controller_common_specs, joint_spec
    from gpcleg_ros.nodes.gait_reference import gait_reference_specs
    from gpcleg_ros.nodes.gpc_controller import gpc_specs
    from gpcleg_ros.nodes.identifier import identifier_specs
    from gpcleg_ros.nodes.leg_plant_params import leg_plant_specs
    from gpcleg_ros.nodes.pid_controller import pid_specs
    specs = leg_plant_specs() + gait_reference_specs() + identifier_specs()
    for j in JOINTS:
        specs += [joint_spec(j)] + controller_common_specs(j) + gpc_specs(j) + pid_specs(j)
    return frozenset({s.name for s in specs} | set(BAG_RECORDER_PARAMETERS) | RCLPY_PARAMETERS)


def check_parameter_files(node: Node, own: Iterable[str] | Iterable[Spec],
                          node_kwargs: Mapping[str, Any] | None = None) -> list[str]:
    """Check the parameters files that reach ``node`` (parameters.check_parameter_files):
    refuse (ParameterFileError, exit code 2) a key nothing uses, warn when the node has no
    section of its own. ``own``: the node's specs or parameter names; ``node_kwargs``: the
    keyword arguments the node was built with (its ``cli_args``, ``use_global_arguments``).
    The warnings are also kept as ``node.params_file_warnings``."""
    kw = node_kwargs or {}
    names = [s.name if isinstance(s, Spec) else str(s) for s in own]
    warnings = parameters.check_parameter_files(
        node, names, package_parameter_names(), cli_args=kw.get("cli_args"),
        use_global_arguments=kw.get("use_global_arguments", True))
    node.params_file_warnings = warnings  # type: ignore[attr-defined]
    return warnings


def check_params_files_readable(ros_args: Sequence[str]) -> str | None:
    """The error text for the first ``--params-file`` of ``ros_args`` that cannot be read or
    parsed as YAML (naming the file), else None. Run before ``rclpy.init``, whose own error
    for a bad file is an RCLError traceback."""
    for path in parameters.params_files_in_args(ros_args):
        try:
            parameters.read_params_file(path)
        except ParameterError as exc:
            return str(exc)
    return None


def steady_timer(node: Node, period_s: float, callback: Callable[[], None]) -> Timer:
    """A timer on the steady (wall) clock, independent of use_sim_time.

    With use_sim_time a ROS-time timer fires only once when /clock jumps by several periods,
    so everything that must run on wall time (start-up polling, diagnostics, realtime
    stepping) uses this.
    """
    return node.create_timer(period_s, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def uses_sim_time(node: Node) -> bool:
    """True when the node runs on /clock (lockstep)."""
    return bool(node.get_parameter("use_sim_time").value)


def make_executor(name: str, num_threads: int | None = None,
                  context: Context | None = None):  # -> rclpy Executor
    """Build the executor called ``name`` (one of EXECUTORS) on ``context`` (default: global)."""
    if name == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if name == "single":
        return SingleThreadedExecutor(context=context)
    if name == "multi":
        return MultiThreadedExecutor(num_threads=num_threads, context=context)
    raise ValueError(f"executor {name!r}: must be one of {list(EXECUTORS)!r}")


class RealtimePriorityError(OSError):
    """SCHED_FIFO could not be set; the text says why (errno) and what would allow it."""


def limit_blas_threads(n: int = 1) -> list[str]:
    """Limit every OpenBLAS loaded in this process (numpy's, scipy's) to ``n`` threads.

    OpenBLAS keeps worker threads created at import, on the normal policy, and its calling
    thread busy-waits for them (sched_yield). A SCHED_FIFO caller that busy-waits for a
    normal-policy thread can hold a CPU indefinitely (a yield never cedes it to a lower
    policy): that is how, twice in about 30 starts, a process with --rt-priority hung at
    start-up at 95 % CPU and, two at once, starved the whole machine. The matrices here are
    tiny; one thread is also the fastest. Returns the libraries limited (what threadpoolctl
    does, without the dependency).
    """
    import ctypes
    done = []
    try:
        with open("/proc/self/maps") as f:
            libs = {line.split()[-1] for line in f if "openblas" in line.lower()}
    except OSError:
        return done
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int]
                fn.restype = None
                fn(int(n))
                done.append(path)
                break
    return done


def set_realtime_priority(priority: int) -> None:
    """Put the calling process's main thread (and threads it creates later) on SCHED_FIFO.

    Call it before ``rclpy.init`` so the DDS threads created afterwards inherit the policy.
    OpenBLAS is limited to one thread first (see limit_blas_threads).
    Raises RealtimePriorityError naming the errno when the process may not use it.
    """
    if not hasattr(os, "sched_setscheduler"):
        raise RealtimePriorityError("SCHED_FIFO is not available on this platform")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise RealtimePriorityError(
            f"--rt-priority {priority}: must be in {lo}..{hi} for SCHED_FIFO")
    import numpy.linalg  # noqa: F401  (load numpy's OpenBLAS now, then limit it)
    import scipy.linalg  # noqa: F401
    limit_blas_threads(1)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        raise RealtimePriorityError(
            f"SCHED_FIFO priority {priority} refused: [Errno {exc.errno}] {exc.strerror}. "
            "The process needs CAP_SYS_NICE or an rtprio limit >= the priority "
            "(ulimit -r; /etc/security/limits.conf), and in a container a runtime that "
            "allows it (e.g. docker --cap-add SYS_NICE --ulimit rtprio=99)") from exc


def spin_until_shutdown(executor, future: Future | None = None,
                        context: Context | None = None) -> None:
    """Spin until the context shuts down (SIGINT/SIGTERM) or ``future`` completes.

    Events and single executors: a loop of short ``spin_until_future_complete(timeout)``
    (events) or ``spin_once`` (single) calls, not ``spin()``: in this rclpy (Jazzy)
    ``EventsExecutor.spin()`` (and ``SingleThreadedExecutor.spin()`` without a timer) does not
    return after the signal handler shuts the context down; the EventsExecutor then spins at
    100 % CPU forever. The multi-threaded executor is the
    opposite: its ``spin_once(timeout)`` (and so ``spin_until_future_complete``) waits out the
    timeout whenever a callback group is busy (100 lockstep steps took 5-15 s), while its
    ``spin()`` is fast and returns on shutdown: it runs in a thread, watched from here.
    """
    ctx = context or rclpy.get_default_context()
    if isinstance(executor, MultiThreadedExecutor):
        if future is None:
            executor.spin()
            return
        thread = threading.Thread(target=executor.spin, name="executor", daemon=True)
        thread.start()
        while ctx.ok() and not future.done() and thread.is_alive():
            time.sleep(0.02)
        executor.shutdown()
        thread.join(timeout=5.0)
        return
    if not isinstance(executor, Executor):
        # EventsExecutor (C++): ONE spin_until_future_complete call for the whole run, on a
        # future completed by ``future`` or by the context's shutdown (signal handler). Its
        # event loop then never returns to Python between events, as spin_once does after
        # each one: 10 to 30 % less CPU per lockstep step at 1 kHz, measured. One call, not a
        # loop of short ones: each call leaves about 30 bytes behind in this rclpy (measured:
        # +20 KiB/min per process with a 0.1 s timeout), and a realtime run must not grow.
        stop = Future()

        def finish(*_: object) -> None:
            if not stop.done():
                stop.set_result(None)

        if future is not None:
            future.add_done_callback(finish)
        ctx.on_shutdown(finish)
        while ctx.ok() and not stop.done():
            executor.spin_until_future_complete(stop, timeout_sec=SPIN_CHECK_S)
        return
    while ctx.ok() and (future is None or not future.done()):
        executor.spin_once(timeout_sec=0.1)


def parse_runner_args(argv: Sequence[str], description: str, allow_nodes: bool = False
                      ) -> tuple[argparse.Namespace, list[str]]:
    """Split our own options from the ROS arguments (everything from --ros-args on)."""
    argv = list(argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        own, ros = argv[1:i], [argv[0]] + argv[i:]
    else:
        own, ros = argv[1:], [argv[0]]
    p = argparse.ArgumentParser(prog=os.path.basename(argv[0]) if argv else None,
                                description=description)
    if allow_nodes:
        p.add_argument("--nodes", default="leg_plant,gait_reference,gpc_hip,gpc_knee",
                       help="comma-separated nodes to run in this process")
    p.add_argument("--executor", choices=EXECUTORS, default=None,
                   help="executor (default: the node's 'executor' parameter, else events)")
    p.add_argument("--threads", type=int, default=None,
                   help="threads of the multi executor (default: CPUs)")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="run on SCHED_FIFO with this priority (1..99); fails if not permitted")
    return p.parse_args(own), ros


def run_nodes(factories: Sequence[Callable[[], Node]], argv: Sequence[str] | None,
              description: str, done: Callable[[list[Node]], Future | None] | None = None
              ) -> int:
    """The body of every ``main``: options, rclpy init, nodes, executor, clean shutdown.

    Returns the process exit code: 0 on a normal or Ctrl-C exit, 2 when a parameter was
    refused at start-up, 3 when real-time priority was refused.
    """
    argv = list(sys.argv if argv is None else argv)
    opts, ros_args = parse_runner_args(argv, description)
    return spin_factories(factories, opts, ros_args, done)


def spin_factories(factories: Sequence[Callable[[], Node]], opts: argparse.Namespace,
                   ros_args: list[str],
                   done: Callable[[list[Node]], Future | None] | None = None) -> int:
    """Create the nodes and spin them on one executor until shutdown (or ``done``)."""
    if opts.rt_priority:
        try:
            set_realtime_priority(opts.rt_priority)
        except RealtimePriorityError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 3
    bad_file = check_params_files_readable(ros_args)
    if bad_file is not None:
        print(f"error: {bad_file}", file=sys.stderr)
        return 2
    try:
        rclpy.init(args=ros_args)
    except RuntimeError as exc:  # rclpy's RCLError: arguments rcl refuses
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    nodes: list[Node] = []
    executor = None
    try:
        try:
            for make in factories:
                nodes.append(make())
        except ParameterError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        name = opts.executor
        if name is None:
            name = str(nodes[0].get_parameter("executor").value) if nodes and \
                nodes[0].has_parameter("executor") else "events"
        executor = make_executor(name, opts.threads)
        for n in nodes:
            executor.add_node(n)
        # Start-up left some 10^5 long-lived objects (rclpy, numpy, scipy, parameters): move
        # them out of the garbage collector's sight, so that a full collection during the run
        # scans only what the run itself allocated (measured: 14 ms -> under 1 ms).
        gc.collect()
        gc.freeze()
        future = done(nodes) if done is not None else None
        spin_until_shutdown(executor, future)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A callback that was running when SIGINT/SIGTERM shut the context down fails to
        # publish on the dead context (RCLError): that is the shutdown itself, not a fault.
        if rclpy.ok():
            raise
    finally:
        if executor is not None:
            try:
                executor.shutdown()
            except Exception:  # noqa: BLE001 - shutting down anyway
                pass
        for n in nodes:
            try:
                close = getattr(n, "close", None)  # e.g. bag_recorder: finish the bag
                if callable(close):
                    close()
                n.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        rclpy.try_shutdown()
    return 0
