"""SIGINT and SIGTERM end every executable cleanly (issue 12, "Clean shutdown").

Every executable runs as ``ros2 run`` starts it (the console scripts), with the shipped configs,
until it is really running -- the graph exchanges messages: every node of a separate-process
graph has published on /diagnostics and the plant has logged that both joints are driven; a
composed process has logged the same; a lockstep run has started; the experiment prints its
progress -- then for SETTLE_S more. Then each process gets the signal, and the test asserts:

* it exits within LATENCY_S of the signal (measured from the signal to the exit, per process);
* exit code 0 (experiment: 130, an interrupted study is not a success);
* it took the clean path: the runner's ``SIGINT: stopping`` (or SIGTERM) INFO line, logged
  once the spin has returned (the experiment prints its own "interrupted by" line instead);
* nothing at WARN, ERROR or FATAL level in its shutdown -- everything after that line (the
  experiment: everything stamped from the signal on) -- and nowhere in the output a FATAL
  line, a traceback, rclpy's "Exception in '...' callback" or "Failed to publish log message
  to rosout" (what the shutdown race looked like: rclpy's own signal handler shut the context
  down under running callbacks);
* the recorders finished their bags (metadata.yaml; the standalone one prints its counts).

A WARN or ERROR of the run itself is not the shutdown's: on this shared 2-CPU machine a realtime
graph can trip a watchdog under load (at start-up, and at 1 kHz now and then during the run: a
trip can be logged between the signal and the stop line), and at 1 kHz a controller's first
states can come before the first /gait_reference (its first tick is half a second after the
start). Those lines are printed (run with -s to see them), not asserted.

Cases, in three slots of runs that go in parallel (the separate-process graphs use the session's
domain, one at a time; composed and the experiment run with discovery off):

====  ==========================================================  ============================
slot  run                                                         signal
====  ==========================================================  ============================
1     separate, 100 Hz: leg_plant, gait_reference, gpc_controller   SIGINT
      (gpc_hip), pid_controller (pid_knee), bag_recorder
1     composed, 100 Hz, lockstep overlay (runs until stopped)       SIGTERM
1     experiment (lockstep, during the identification)              SIGINT
2     separate, 1 kHz: leg_plant, gait_reference, pid_controller    SIGTERM
      (pid_hip), gpc_controller (gpc_knee), bag_recorder
2     composed, 100 Hz (the README's four nodes)                    SIGINT
3     separate, 100 Hz: leg_plant, identifier (experiment mode)     SIGINT
3     composed, 1 kHz (the README's four nodes)                     SIGINT
3     composed, 1 kHz, the four nodes and bag_recorder              SIGTERM
====  ==========================================================  ============================

Each controller executable thus runs at both rates and both signals; the mixed graphs (one GPC
and one PID joint) are allowed by the shipped configs' writer lists.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.qos import QoSProfile, ReliabilityPolicy

from gpcleg_ros.nodes.common import (REPEAT_SIGNAL_S, ShutdownSignals, make_executor,
                                     spin_until_shutdown)

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config"
BIN = Path(sys.executable).parent

#: The requirement: every process exits within this long of its signal.
LATENCY_S = 1.0
#: After a run is ready, it runs this long before the signal.
SETTLE_S = 1.5
#: A run must be ready within this long of its start (the machine is shared and slow).
READY_TIMEOUT_S = 60.0
#: A process still there this long after its signal is killed (and the test fails).
HANG_S = 10.0

#: Never, anywhere in a run's output.
NEVER = ("Traceback", "Failed to publish log message to rosout", "[FATAL]", "Exception in '",
         "publisher's context is invalid")
#: A log line: "[LEVEL] [seconds.nanoseconds] [node]: text" (rcutils' default format).
LOG_LINE = re.compile(r"^\[(DEBUG|INFO|WARN|ERROR|FATAL)\] \[(\d+(?:\.\d+)?)\]")
ABOVE_INFO = ("WARN", "ERROR", "FATAL")
#: A Python warning printed to stderr ("...: UserWarning: ...").
PY_WARNING = re.compile(r"\b[A-Z]\w*Warning: ")

DRIVEN = ("hip: controller answering, drive on", "knee: controller answering, drive on")
#: The runner's line once a signal stopped the spin (common.ShutdownSignals.announce).
STOP_MARKER = re.compile(r"^\[INFO\] \[[\d.]+\] \[[\w/]+\]: SIG(INT|TERM): stopping$")


def _script(name: str) -> str:
    path = BIN / name
    assert path.exists(), f"console script {path} not installed (pip install -e .)"
    return str(path)


class Proc:
    """One child process: its output lines (stdout and stderr), the time of its signal and
    of its exit (a thread waits for it, so the exit time is exact)."""

    def __init__(self, label: str, args: list[str], env: dict[str, str], cwd: Path) -> None:
        self.label = label
        self.args = args
        self.popen = subprocess.Popen(args, env=env, cwd=cwd, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True,
                                      start_new_session=True)
        self.lines: list[str] = []
        self.t_signal: float | None = None       # monotonic
        self.wall_signal: float | None = None    # time.time(), for the log stamps
        self.signum: int | None = None
        self.t_exit: float | None = None
        self.killed = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._waiter = threading.Thread(target=self._wait, daemon=True)
        self._reader.start()
        self._waiter.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))

    def _wait(self) -> None:
        self.popen.wait()
        self.t_exit = time.monotonic()

    def has(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def send(self, signum: int) -> None:
        if self.popen.poll() is None:
            self.wall_signal = time.time()
            self.t_signal = time.monotonic()
            self.signum = signum
            self.popen.send_signal(signum)

    def finish(self) -> None:
        """Wait for the exit (kill after HANG_S) and for the rest of the output."""
        try:
            self.popen.wait(timeout=HANG_S)
        except subprocess.TimeoutExpired:
            self.killed = True
            self.popen.kill()
            self.popen.wait()
        self._waiter.join(timeout=5.0)
        self._reader.join(timeout=5.0)

    @property
    def latency_s(self) -> float | None:
        if self.t_signal is None or self.t_exit is None or self.killed:
            return None
        return self.t_exit - self.t_signal

    def output(self, last: int = 60) -> str:
        return "\n".join(self.lines[-last:])

    def never_lines(self) -> list[str]:
        return [ln for ln in self.lines if any(s in ln for s in NEVER)]

    def stop_marker(self) -> int | None:
        """Index of the runner's ``SIGINT: stopping`` line (ShutdownSignals.announce), if any."""
        return next((i for i, ln in enumerate(self.lines) if STOP_MARKER.search(ln)), None)

    def split_above_info(self) -> tuple[list[str], list[str]]:
        """(WARN+ lines or Python warnings of the run, those of the shutdown).

        The shutdown is what comes after the runner's stop line: the spin has returned then,
        no callback runs any more, and whatever a node logs is its shutdown. Without that
        line (the experiment; the old code), from the signal on, by each log line's own stamp
        (wall clock, as ``wall_signal``; a line without one goes with the last stamped line).
        (Between the signal and the stop line, a callback may still finish and log what it
        was doing; on this shared machine a realtime watchdog trip under load, for one.)"""
        before, after = [], []
        marker = self.stop_marker()
        t_sig = self.wall_signal if self.wall_signal is not None else float("inf")
        stamp = 0.0
        for i, ln in enumerate(self.lines):
            m = LOG_LINE.match(ln)
            if m:
                stamp = float(m.group(2))
            if (m and m.group(1) in ABOVE_INFO) or (not m and PY_WARNING.search(ln)):
                late = i > marker if marker is not None else stamp >= t_sig
                (after if late else before).append(ln)
        return before, after


@dataclass
class Run:
    """Processes stopped together, a readiness test and what each must show."""

    name: str
    procs: list[Proc]
    ready: Callable[[Run], bool]
    signum: int
    expected_rc: int = 0
    checks: list[Callable[[Run], str | None]] = field(default_factory=list)
    #: Each process logs the runner's stop line (all but the experiment, which says it its way).
    announces: bool = True
    t_ready: float | None = None
    failure: str | None = None

    def proc(self, label: str) -> Proc:
        return next(p for p in self.procs if p.label == label)

    def exited_early(self) -> Proc | None:
        return next((p for p in self.procs if p.popen.poll() is not None), None)

    def log(self) -> str:
        return "\n".join(f"----- {p.label}: {' '.join(p.args[-6:])} rc={p.popen.returncode}"
                         f"\n{p.output()}" for p in self.procs)


class DiagnosticsWatch:
    """Which nodes have published /diagnostics (the session's domain, localhost)."""

    def __init__(self, ctx: Context) -> None:
        self.node = rclpy.create_node("shutdown_test_watch", context=ctx)
        self.seen: set[str] = set()
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, qos)
        self.executor = make_executor("events", context=ctx)
        self.executor.add_node(self.node)

    def _on(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            self.seen.add(st.name.split(": ", 1)[0])

    def spin(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _plant_driven(label: str = "leg_plant") -> Callable[[Run], bool]:
    return lambda run: all(run.proc(label).has(t) for t in DRIVEN)


def _all_diagnostics(watch: DiagnosticsWatch, nodes: set[str]) -> Callable[[Run], bool]:
    return lambda run: nodes <= watch.seen and all(run.proc("leg_plant").has(t)
                                                  for t in DRIVEN)


def _bag_closed(label: str, bag: Path, prints_counts: bool) -> Callable[[Run], str | None]:
    def check(run: Run) -> str | None:
        if not (bag / "metadata.yaml").is_file():
            return f"{label}: the bag {bag} was not finished (no metadata.yaml)"
        if prints_counts:
            m = re.search(rf"bag_recorder: closed {re.escape(str(bag))}: (\d+) messages",
                          "\n".join(run.proc(label).lines))
            if m is None or int(m.group(1)) == 0:
                return f"{label}: no 'closed {bag}: N messages' line with N > 0"
        return None
    return check


def _run_slot(runs: list[Run], watch: DiagnosticsWatch | None) -> None:
    """Wait until each run (already started) is ready, let it settle, signal it; then wait
    for every process."""
    pending = list(runs)
    t0 = time.monotonic()
    try:
        while pending:
            if watch is not None:
                watch.spin(0.05)
            else:
                time.sleep(0.05)
            now = time.monotonic()
            for run in list(pending):
                early = run.exited_early()
                if early is not None:
                    run.failure = (f"{run.name}: {early.label} exited (rc "
                                   f"{early.popen.returncode}) before the signal")
                elif run.t_ready is None and run.ready(run):
                    run.t_ready = now
                elif now - t0 > READY_TIMEOUT_S and run.t_ready is None:
                    run.failure = f"{run.name}: not running after {READY_TIMEOUT_S:g} s"
                if run.failure is None and not (run.t_ready is not None and
                                                now - run.t_ready >= SETTLE_S):
                    continue
                # The plant (started last) first: the source of the states stops stepping,
                # then the rest. (The other way round, a plant whose own signal came a
                # watchdog time after its controllers stopped would rightly report the trip.)
                for p in reversed(run.procs):
                    p.send(run.signum)
                pending.remove(run)
    finally:
        for run in runs:
            for p in run.procs:
                if p.t_signal is None and p.popen.poll() is None:
                    p.send(run.signum)
        for run in runs:
            for p in run.procs:
                p.finish()


def _judge(runs: list[Run]) -> None:
    problems: list[str] = []
    report: list[str] = []
    for run in runs:
        if run.failure is not None:
            problems.append(f"{run.failure}\n{run.log()}")
            continue
        for p in run.procs:
            lat = p.latency_s
            report.append(f"{run.name} / {p.label}: {signal.Signals(run.signum).name} -> exit "
                          f"{p.popen.returncode} after "
                          f"{'(killed)' if lat is None else f'{lat:.3f} s'}")
            before, after = p.split_above_info()
            if before:
                report.append("    logged before the signal (start-up, not asserted):\n      "
                              + "\n      ".join(before[:10]))
            errs = []
            if p.killed:
                errs.append(f"did not exit within {HANG_S:g} s of the signal (killed)")
            elif lat is not None and lat > LATENCY_S:
                errs.append(f"exit {lat:.3f} s after the signal (limit {LATENCY_S:g} s)")
            if p.popen.returncode != run.expected_rc:
                errs.append(f"exit code {p.popen.returncode}, expected {run.expected_rc}")
            if run.announces and p.stop_marker() is None:
                errs.append(f"no '{signal.Signals(run.signum).name}: stopping' line (the "
                            "runner's clean stop)")
            if after:
                errs.append("logged above INFO in its shutdown:\n      "
                            + "\n      ".join(after[:10]))
            never = p.never_lines()
            if never:
                errs.append("crash-like output:\n      " + "\n      ".join(never[:10]))
            if errs:
                problems.append(f"{run.name} / {p.label}: " + "; ".join(errs)
                                + f"\n----- output of {p.label}:\n{p.output()}")
        for check in run.checks:
            msg = check(run)
            if msg is not None:
                problems.append(f"{run.name}: {msg}\n{run.log()}")
    print("\n".join(report))
    assert not problems, "\n\n".join(problems)


def _separate(name: str, cfg: Path, nodes: list[tuple[str, str, list[str]]], env, cwd,
              watch: DiagnosticsWatch, signum: int, checks=()) -> Run:
    """A separate-process graph: (label, executable, extra --ros-args) per node; the plant
    last (it starts stepping at once; the others are then more likely up)."""
    procs = []
    for label, exe, extra in nodes:
        params = [] if exe == "bag_recorder" else ["--params-file", str(cfg)]
        procs.append(Proc(label, [_script(exe), "--ros-args", *params, *extra], env, cwd))
    return Run(name, procs, _all_diagnostics(watch, {label for label, _, _ in nodes}), signum,
               checks=list(checks))


def _composed(name: str, nodes: str, params: list[Path], env, cwd, signum: int,
              ready: Callable[[Run], bool] | None = None, checks=(),
              extra: tuple[str, ...] = ()) -> Run:
    env = dict(env)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"  # the whole graph is in the one process
    args = [_script("composed"), "--nodes", nodes, "--ros-args"]
    for p in params:
        args += ["--params-file", str(p)]
    args += list(extra)
    return Run(name, [Proc("composed", args, env, cwd)], ready or _plant_driven("composed"),
               signum, checks=list(checks))


@pytest.fixture
def watch(localhost_ros_context):
    w = DiagnosticsWatch(localhost_ros_context)
    try:
        yield w
    finally:
        w.close()


@pytest.mark.slow
def test_shutdown_slot1_100hz_graph_lockstep_and_experiment(ros_env, tmp_path, watch) -> None:
    cfg = CONFIG / "paper_100hz.yaml"
    bag = tmp_path / "bag_100hz"
    forever = tmp_path / "lockstep_forever.yaml"   # lockstep.yaml, without its 10 s end
    forever.write_text("leg_plant:\n  ros__parameters:\n    max_duration_s: 0.0\n")
    graph = _separate(
        "separate 100 Hz", cfg,
        [("gait_reference", "gait_reference", []),
         ("gpc_hip", "gpc_controller", ["-r", "__node:=gpc_hip"]),
         ("pid_knee", "pid_controller", ["-r", "__node:=pid_knee"]),
         ("bag_recorder", "bag_recorder", ["-p", f"output:={bag}"]),
         ("leg_plant", "leg_plant", [])],
        ros_env, tmp_path, watch, signal.SIGINT,
        checks=[_bag_closed("bag_recorder", bag, prints_counts=True)])
    lockstep = _composed(
        "composed 100 Hz lockstep", "leg_plant,gait_reference,gpc_hip,gpc_knee",
        [cfg, CONFIG / "lockstep.yaml", forever], ros_env, tmp_path, signal.SIGTERM,
        ready=lambda run: run.proc("composed").has("lockstep started"))
    exp_env = dict(ros_env)
    # fast_1khz: its identification (47 000 lockstep steps, several seconds) is still running
    # when the signal comes SETTLE_S after its first progress line; at 100 Hz it can be over.
    experiment = Run("experiment", [Proc("experiment", [
        _script("experiment"), "--config", "fast_1khz", "--output", str(tmp_path / "study"),
        "--strides", "2"],
        exp_env, tmp_path)],
        lambda run: run.proc("experiment").has("[identification] t ="), signal.SIGINT,
        expected_rc=130, announces=False,
        checks=[lambda run: None if run.proc("experiment").has(
            "experiment: interrupted by SIGINT during 1/5 identification") else
            "experiment: no 'interrupted by SIGINT during 1/5 identification' line"])
    runs = [graph, lockstep, experiment]
    _run_slot(runs, watch)
    _judge(runs)


@pytest.mark.slow
def test_shutdown_slot2_1khz_graph_and_composed_100hz(ros_env, tmp_path, watch) -> None:
    cfg = CONFIG / "fast_1khz.yaml"
    bag = tmp_path / "bag_1khz"
    graph = _separate(
        "separate 1 kHz", cfg,
        [("gait_reference", "gait_reference", []),
         ("pid_hip", "pid_controller", ["-r", "__node:=pid_hip"]),
         ("gpc_knee", "gpc_controller", ["-r", "__node:=gpc_knee"]),
         ("bag_recorder", "bag_recorder", ["-p", f"output:={bag}"]),
         ("leg_plant", "leg_plant", [])],
        ros_env, tmp_path, watch, signal.SIGTERM,
        checks=[_bag_closed("bag_recorder", bag, prints_counts=True)])
    composed = _composed("composed 100 Hz", "leg_plant,gait_reference,gpc_hip,gpc_knee",
                         [CONFIG / "paper_100hz.yaml"], ros_env, tmp_path, signal.SIGINT)
    runs = [graph, composed]
    _run_slot(runs, watch)
    _judge(runs)


@pytest.mark.slow
def test_shutdown_slot3_identifier_and_composed_1khz(ros_env, tmp_path, watch) -> None:
    cfg = CONFIG / "paper_100hz.yaml"
    graph = _separate(
        "separate 100 Hz identifier", cfg,
        # (it writes its model, into the cwd tmp_path, only when it finishes: not here)
        [("identifier", "identifier", []),
         ("leg_plant", "leg_plant", [])],
        ros_env, tmp_path, watch, signal.SIGINT)
    fast = CONFIG / "fast_1khz.yaml"
    composed = _composed("composed 1 kHz", "leg_plant,gait_reference,gpc_hip,gpc_knee",
                         [fast], ros_env, tmp_path, signal.SIGINT)
    bag = tmp_path / "bag_composed"
    with_bag = _composed(
        "composed 1 kHz with bag_recorder",
        "leg_plant,gait_reference,gpc_hip,gpc_knee,bag_recorder", [fast], ros_env, tmp_path,
        signal.SIGTERM, checks=[_bag_closed("composed", bag, prints_counts=False)],
        extra=("-p", f"output:={bag}"))
    runs = [graph, composed, with_bag]
    _run_slot(runs, watch)
    _judge(runs)


# ================================================================= the helper, in isolation
def _kill_soon(delay_s: float, *signums: int, gap_s: float = 0.0) -> threading.Thread:
    def run() -> None:
        time.sleep(delay_s)
        for i, s in enumerate(signums):
            if i:
                time.sleep(gap_s)
            os.kill(os.getpid(), s)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize("executor", ["events", "single", "multi"])
def test_a_signal_ends_an_idle_spin_between_callbacks_with_the_context_valid(
        ros_context, executor) -> None:
    """The signal's watcher thread completes the stop future; that wakes an executor that
    waits with nothing to do (the EventsExecutor in C++ never runs Python then, so a Python
    signal handler alone would never run); the context is still valid afterwards."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers need the main thread")
    node = rclpy.create_node("idle_node", context=ros_context)
    ex = make_executor(executor, context=ros_context)
    ex.add_node(node)
    signals = ShutdownSignals().install()
    try:
        signals.interruptible = False
        _kill_soon(0.3, signal.SIGTERM)
        t0 = time.monotonic()
        spin_until_shutdown(ex, None, context=ros_context, signals=signals)
        waited = time.monotonic() - t0
    finally:
        signals.uninstall()
        ex.shutdown()
        node.destroy_node()
    assert signals.stop.done() and signals.stop.result() == signal.SIGTERM
    assert ros_context.ok()
    assert 0.25 <= waited < 0.3 + LATENCY_S, waited


def test_a_signal_before_the_spin_interrupts_the_start_up_and_restores_the_handlers() -> None:
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers need the main thread")
    before = signal.getsignal(signal.SIGINT)
    signals = ShutdownSignals().install()
    try:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(200):       # the handler runs between two bytecodes
                time.sleep(0.005)
        assert signals.signum == signal.SIGINT
        with signals.deferred():
            os.kill(os.getpid(), signal.SIGINT)   # a second one: never raises
            time.sleep(0.05)
    finally:
        signals.uninstall()
    assert signal.getsignal(signal.SIGINT) is before
    assert ShutdownSignals.current() is None


_HANGING_CLEANUP = """
import sys, time
from gpcleg_ros.nodes.common import ShutdownSignals
signals = ShutdownSignals(interruptible=False).install()
print("ready", flush=True)
while not signals.stop.done():
    time.sleep(0.01)
print("stopping", flush=True)
time.sleep(30)          # a cleanup that hangs
"""


def test_a_repeated_signal_ends_a_hanging_cleanup_but_a_duplicate_does_not(tmp_path) -> None:
    p = subprocess.Popen([sys.executable, "-c", _HANGING_CLEANUP], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        p.send_signal(signal.SIGINT)
        assert p.stdout.readline().strip() == "stopping"
        p.send_signal(signal.SIGTERM)      # within REPEAT_SIGNAL_S: the same request again
        time.sleep(REPEAT_SIGNAL_S + 0.2)
        assert p.poll() is None, "a duplicate signal ended the cleanup"
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)       # later: the user insists
        rc = p.wait(timeout=5)
        waited = time.monotonic() - t0
        err = p.stderr.read() if p.stderr is not None else ""
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert rc == 130, err
    assert waited < LATENCY_S
    assert "SIGINT again during shutdown: exiting at once" in err, err
    assert "Traceback" not in err, err
