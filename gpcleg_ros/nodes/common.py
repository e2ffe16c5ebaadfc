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
import atexit
import functools
import gc
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import (ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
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


def model_update_topic(joint: str) -> str:
    """The per-joint model updates of the adaptation, ``/<joint>/model_update``."""
    return f"/{joint}/model_update"


def _qos(depth: int, durability: DurabilityPolicy = DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


STATE_PUB_QOS = _qos(10)
STATE_SUB_QOS = _qos(1)
COMMAND_QOS = _qos(10)
CLOCK_QOS = _qos(10)
REFERENCE_QOS = _qos(1, DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = _qos(10)
MODEL_UPDATE_QOS = _qos(10)

EXECUTORS = ("events", "single", "multi")

#: Where in its period each node's periodic report goes out while realtime stepping runs, as
#: a fraction of the period (issue 14): the plant's, the hip's and the knee's reports fall in
#: different control periods in one process or several, instead of all in the period their
#: 1 Hz timers fire in. Keyed to the state stamps, which every node shares.
REPORT_PHASE = {"plant": 0.0, "hip": 0.25, "knee": 0.5}


class StagedJob:
    """A job run in stages, one per ``step()``: a generator that yields between stages, so
    that work off the control path (a report: statistics, statuses, CDR, publication) spreads
    over several periods' slack instead of one (issue 14). Records the wall time of the
    stages (``last_s``: the whole of the last finished job; ``max_stage_s``)."""

    def __init__(self) -> None:
        self._job: Iterator[None] | None = None
        self._spent = 0.0
        self.started_at = 0               # caller's step count when the job started
        self.stages_run = 0               # steps taken of the current (or last) job
        self.last_s = 0.0
        self.max_stage_s = 0.0

    @property
    def busy(self) -> bool:
        return self._job is not None

    def start(self, job: Iterator[None], at: int = 0, run: bool = True) -> None:
        """Drop any unfinished job and start ``job``; ``run``: its first stage now."""
        self._job, self._spent, self.started_at, self.stages_run = job, 0.0, at, 0
        if run:
            self.step()

    def step(self) -> None:
        """Run the next stage (nothing when idle)."""
        job = self._job
        if job is None:
            return
        self.stages_run += 1
        t0 = time.perf_counter()
        try:
            next(job)
            done = False
        except StopIteration:
            done = True
        dt = time.perf_counter() - t0
        self._spent += dt
        if dt > self.max_stage_s:
            self.max_stage_s = dt
        if done:
            self._job = None
            self.last_s = self._spent

    def finish(self) -> None:
        """Run the remaining stages now."""
        while self._job is not None:
            self.step()

    def cancel(self) -> None:
        self._job = None


def report_slot(stamp_ns: int, dt_ns: int, period_s: float, phase: float) -> bool:
    """True when the state stamped ``stamp_ns`` (a grid of ``dt_ns``) opens the period in
    which a report every ``period_s`` s at ``phase`` (fraction, REPORT_PHASE) goes out."""
    n = max(1, round(period_s * 1e9 / dt_ns))
    return (stamp_ns // dt_ns) % n == int(phase * n) % n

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
    from gpcleg_ros.nodes.bag_recorder_params import PARAMETER_NAMES as BAG_RECORDER_PARAMETERS
    from gpcleg_ros.nodes.controller_params import controller_common_specs, joint_spec
    from gpcleg_ros.nodes.gait_reference import gait_reference_specs
    from gpcleg_ros.nodes.gpc_controller import gpc_specs
    from gpcleg_ros.nodes.identifier_params import identifier_specs
    from gpcleg_ros.nodes.leg_plant_params import leg_plant_specs
    from gpcleg_ros.nodes.model_adapter_params import adapter_specs
    from gpcleg_ros.nodes.pid_controller import pid_specs
    specs = leg_plant_specs() + gait_reference_specs() + identifier_specs() + adapter_specs()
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


#: Exit code of a tool whose run a signal interrupted when that is a failure (experiment,
#: analyze): 128 + the signal number, the shell's convention (130 for SIGINT, 143 for SIGTERM).
#: The node executables exit 0 on a signal: stopping them is their normal end.
def interrupted_exit_code(signum: int | None) -> int:
    """128 + ``signum`` (SIGINT when None)."""
    return 128 + int(signum if signum is not None else signal.SIGINT)


def report_interrupt(prog: str, signals: ShutdownSignals | None, detail: str = "") -> int:
    """An offline tool interrupted by a signal: one line on stderr naming the signal (and
    ``detail``), and the exit code (interrupted_exit_code; SIGINT when none was recorded)."""
    signum = signal.Signals(signals.signum if signals is not None and signals.signum
                            else signal.SIGINT)
    print(f"{prog}: interrupted by {signum.name}{detail}", file=sys.stderr, flush=True)
    return interrupted_exit_code(signum)


#: A repeated SIGINT/SIGTERM ends the process at once (skipping the rest of the cleanup) only
#: this long after the first: closer together they are one stop request delivered twice (a
#: terminal's Ctrl-C reaches the whole foreground process group, and a launcher that
#: received it forwards its own SIGINT to each child).
REPEAT_SIGNAL_S = 0.5


_freeze_registered = False


def freeze_gc_at_exit() -> None:
    """Register ``gc.freeze`` to run at the interpreter's exit (once per process): the exit's
    final collection then skips every object left, which a process that ran for a while has
    many of (measured: the exit after ``main`` returned took 0.6-1.2 s in bag_recorder and
    0.4-0.7 s in the experiment, 0.15-0.2 s with this). Nothing else changes: atexit
    handlers run when the process ends anyway, and ``rclpy.try_shutdown`` and the nodes'
    cleanup have run before."""
    global _freeze_registered
    if not _freeze_registered:
        _freeze_registered = True
        atexit.register(gc.freeze)


class ShutdownSignals:
    """SIGINT and SIGTERM of one process as a stop request: every executable uses this.

    Why not rclpy's own handler (``rclpy.init`` installs it unless told
    ``signal_handler_options=SignalHandlerOptions.NO``): it shuts the context down from its
    signal thread while a callback may be running and before the nodes' cleanup, and it chains
    to Python's handler, which raises KeyboardInterrupt in whichever callback runs next. The
    callback then fails to publish or log on the dead context (or is interrupted mid-way) and
    the EventsExecutor logs ``[FATAL] Exception in '...' callback`` with a traceback, and
    everything logged afterwards fails with "publisher's context is invalid".

    Here, with rclpy's handler off:

    * ``install`` sets a Python handler for both signals and ``signal.set_wakeup_fd`` on a
      pipe read by a small watcher thread. A Python handler runs only when the main thread
      executes bytecode, which it does not while an executor waits in C++; the signal's byte
      on the pipe wakes the watcher, which completes :attr:`stop` (result: the signal
      number). A Future completed from another thread wakes ``spin_until_future_complete``
      at once: the EventsExecutor's (its done callback stops the executor's event queue,
      thread-safe) and the SingleThreadedExecutor's (a guard condition); the multi-threaded
      loop of :func:`spin_until_shutdown` polls it. The spin returns between two callbacks,
      the nodes finish, are destroyed on a valid context, and the context is shut down last.
      Otherwise the watcher sleeps in ``read``: nothing wakes it, nor the executor, during a
      run.
    * The Python handler itself (main thread) raises KeyboardInterrupt while
      :attr:`interruptible` (start-up before the spin; the offline tools), as Python's default
      does, once at most, and nothing else; it must be False whenever executor callbacks can
      run (while spinning and cleaning up; :meth:`deferred`).
    * A repeated signal, REPEAT_SIGNAL_S or more after the first, ends the process at once
      with ``os._exit(128 + signum)`` and a line on stderr (a cleanup that hangs).

    ``install`` works in the main thread only (Python's rule for signal handlers); elsewhere
    it does nothing and :attr:`stop` completes only if the caller completes it. ``uninstall``
    restores the previous handlers and wakeup fd. Also a context manager.
    """

    _current: ShutdownSignals | None = None

    def __init__(self, signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
                 interruptible: bool = True) -> None:
        #: Completed with the signal number by the first signal.
        self.stop: Future = Future()
        #: The first signal's number, None before it.
        self.signum: int | None = None
        #: The main thread's handler raises KeyboardInterrupt (see the class docstring).
        self.interruptible = interruptible
        self._signals = tuple(int(s) for s in signals)
        self._previous: dict[int, Any] = {}
        self._previous_wakeup = -1
        self._fds: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._first_s: float | None = None
        self._raised = False
        self._lock = threading.Lock()

    @classmethod
    def current(cls) -> ShutdownSignals | None:
        """The installed instance of this process, if any (for loops that spin on their own)."""
        return cls._current

    @property
    def installed(self) -> bool:
        return self._fds is not None

    def install(self) -> ShutdownSignals:
        if self._fds is not None or threading.current_thread() is not threading.main_thread():
            return self
        r, w = os.pipe()
        os.set_blocking(w, False)  # set_wakeup_fd requires it: a signal never blocks on it
        try:
            self._previous_wakeup = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
            for s in self._signals:
                self._previous[s] = signal.signal(s, self._handler)
        except BaseException:
            for s, h in self._previous.items():
                signal.signal(s, h)
            self._previous.clear()
            signal.set_wakeup_fd(self._previous_wakeup)
            os.close(r)
            os.close(w)
            raise
        self._fds = (r, w)
        self._thread = threading.Thread(target=self._watch, args=(r,), name="signal watcher",
                                        daemon=True)
        self._thread.start()
        ShutdownSignals._current = self
        freeze_gc_at_exit()  # the signal-to-exit time includes the interpreter's exit
        return self

    def uninstall(self) -> None:
        if self._fds is None:
            return
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()
        signal.set_wakeup_fd(self._previous_wakeup)
        r, w = self._fds
        self._fds = None
        os.close(w)  # end of file for the watcher
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        os.close(r)
        if ShutdownSignals._current is self:
            ShutdownSignals._current = None

    def __enter__(self) -> ShutdownSignals:
        return self.install()

    def __exit__(self, *_exc: object) -> None:
        self.uninstall()

    def announce(self, node: Node) -> None:
        """Once a signal stopped the spin: one INFO line on ``node``'s logger, ``SIGINT:
        stopping`` (the context is still valid: it reaches /rosout too). What the nodes log
        after it is their shutdown; nothing there is above INFO."""
        if self.stop.done() and node.context.ok():
            node.get_logger().info(f"{signal.Signals(self.stop.result()).name}: stopping")

    def deferred(self) -> _Deferred:
        """``with signals.deferred():`` a signal only completes :attr:`stop` (callbacks may
        run inside); the previous :attr:`interruptible` comes back on exit."""
        return _Deferred(self)

    def _handler(self, signum: int, _frame: object) -> None:
        # The main thread, between two bytecodes, possibly much later than the signal. Raises
        # once at most: a second signal must not interrupt the handling of the first.
        if self.signum is None:
            self.signum = signum
        if self.interruptible and not self._raised:
            self._raised = True
            raise KeyboardInterrupt

    def _watch(self, fd: int) -> None:
        while True:
            try:
                data = os.read(fd, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in self._signals:
                    self._received(signum)

    def _received(self, signum: int) -> None:
        now = time.monotonic()
        with self._lock:
            first = self._first_s
            if first is None:
                self._first_s = now
                if self.signum is None:
                    self.signum = signum
        if first is None:
            if not self.stop.done():
                self.stop.set_result(signum)  # its done callbacks run here, in this thread
        elif now - first >= REPEAT_SIGNAL_S:
            prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"
            os.write(2, f"{prog}: {signal.Signals(signum).name} again during shutdown: "
                        "exiting at once\n".encode())
            os._exit(interrupted_exit_code(signum))


class _Deferred:
    def __init__(self, signals: ShutdownSignals) -> None:
        self._signals = signals
        self._before = signals.interruptible

    def __enter__(self) -> Future:
        self._before = self._signals.interruptible
        self._signals.interruptible = False
        return self._signals.stop

    def __exit__(self, *_exc: object) -> None:
        self._signals.interruptible = self._before


class Stopper:
    """One future completed by :meth:`finish`, a done callback for several sources (a run's
    end, the stop signal): what one ``spin_until_future_complete`` waits on
    (spin_until_shutdown, experiment.Phase.spin)."""

    def __init__(self) -> None:
        self.future = Future()

    def finish(self, *_: object) -> None:
        if not self.future.done():
            self.future.set_result(None)


def spin_until_shutdown(executor, future: Future | None = None,
                        context: Context | None = None, *,
                        signals: ShutdownSignals | None = None) -> None:
    """Spin until ``future`` completes, a signal asks to stop (``signals``: the process's
    ShutdownSignals, installed) or the context shuts down (someone else's rclpy.shutdown).

    The spin returns between two callbacks, with the context still valid: the caller then
    shuts the executor down, cleans the nodes up and destroys them, and shuts the context
    down last (spin_factories).

    Events and single executors: ``spin_until_future_complete`` on one future completed by
    any of the three (both executors wake when it completes, from any thread), not ``spin()``:
    in this rclpy (Jazzy) ``EventsExecutor.spin()`` (and ``SingleThreadedExecutor.spin()``
    without a timer) does not return after a context shutdown; the EventsExecutor then spins
    at 100 % CPU forever. The multi-threaded executor is the opposite: its
    ``spin_once(timeout)`` (and so ``spin_until_future_complete``) waits out the timeout
    whenever a callback group is busy (100 lockstep steps took 5-15 s), while its ``spin()``
    is fast: it runs in a thread, watched from here and shut down on the stop.
    """
    ctx = context or rclpy.get_default_context()
    stopper = Stopper()
    stop, finish = stopper.future, stopper.finish
    sources = [f for f in (future, signals.stop if signals is not None else None)
               if f is not None]
    for f in sources:
        f.add_done_callback(finish)
    # A bound method: the context holds it weakly and drops it when this call's stopper
    # goes, so a context spun many times does not collect callbacks.
    ctx.on_shutdown(finish)
    try:
        if isinstance(executor, MultiThreadedExecutor):
            thread = threading.Thread(target=executor.spin, name="executor", daemon=True)
            thread.start()
            while ctx.ok() and not stop.done() and thread.is_alive():
                time.sleep(0.02)
            executor.shutdown()
            thread.join(timeout=5.0)
        else:
            # EventsExecutor (C++): ONE spin_until_future_complete call for the whole run.
            # Its event loop then never returns to Python between events, as spin_once does
            # after each one: 10 to 30 % less CPU per lockstep step at 1 kHz, measured. One
            # call, not a loop of short ones: each call leaves about 30 bytes behind in this
            # rclpy (measured: +20 KiB/min per process with a 0.1 s timeout), and a realtime
            # run must not grow. The stop future's done callback (added by the executor) stops
            # its event queue, from whichever thread completes it. SingleThreadedExecutor: its
            # spin_until_future_complete wakes it (a guard condition) the same way.
            while ctx.ok() and not stop.done():
                executor.spin_until_future_complete(stop, timeout_sec=SPIN_CHECK_S)
    finally:
        for f in sources:
            f.remove_done_callback(finish)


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

    Returns the process exit code: 0 on a normal exit or after SIGINT/SIGTERM, 2 when a
    parameter was refused at start-up, 3 when real-time priority was refused.
    """
    argv = list(sys.argv if argv is None else argv)
    opts, ros_args = parse_runner_args(argv, description)
    return spin_factories(factories, opts, ros_args, done)


def init_rclpy(args: Sequence[str] | None, context: Context | None = None) -> None:
    """``rclpy.init`` without rclpy's signal handlers (ShutdownSignals handles them)."""
    rclpy.init(args=None if args is None else list(args), context=context,
               signal_handler_options=SignalHandlerOptions.NO)


def spin_factories(factories: Sequence[Callable[[], Node]], opts: argparse.Namespace,
                   ros_args: list[str],
                   done: Callable[[list[Node]], Future | None] | None = None) -> int:
    """Create the nodes and spin them on one executor until SIGINT/SIGTERM (ShutdownSignals),
    ``done`` or a shutdown of the context; then shut the executor down, ``close()`` the nodes
    that have it (bag_recorder: finish the bag), destroy them and shut the context down, in
    that order, so that nothing the nodes do at the end meets a dead context.

    A signal during start-up (before the spin) interrupts it at once; a repeated one during
    the cleanup ends the process at once (ShutdownSignals). Exit codes as run_nodes."""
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
    signals = ShutdownSignals().install()   # after the RT priority: its thread inherits it
    try:
        return _spin_nodes(factories, opts, ros_args, done, signals)
    except KeyboardInterrupt:  # SIGINT/SIGTERM during start-up
        return 0
    finally:
        signals.uninstall()


def _spin_nodes(factories: Sequence[Callable[[], Node]], opts: argparse.Namespace,
                ros_args: list[str], done: Callable[[list[Node]], Future | None] | None,
                signals: ShutdownSignals) -> int:
    try:
        init_rclpy(ros_args)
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
        signals.interruptible = False  # callbacks run from here on: a signal is a stop request
        spin_until_shutdown(executor, future, signals=signals)
        if nodes:
            signals.announce(nodes[0])
    except ExternalShutdownException:  # someone else shut the context down
        pass
    except Exception:
        # After an external rclpy.shutdown() (not a signal: the context outlives the spin
        # then), a callback still running fails on the dead context: that is the shutdown.
        if rclpy.ok():
            raise
    finally:
        signals.interruptible = False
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
