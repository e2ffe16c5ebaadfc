"""timing_mode paced: lockstep's messages, never faster than the wall clock.

- a paced run and a lockstep run of the same graph (leg_plant, gait_reference, two GPC+I
  controllers in one process, the shipped config/fast_1khz.yaml with config/paced.yaml or
  config/lockstep.yaml) publish the same bytes on every loop topic;
- the paced run never runs ahead of the wall clock (one-sided: load can only delay it);
- /diagnostics carries the real-time factor and the lag, consistent with the run;
- the schedule's rules (catch up within paced_catch_up_s, re-anchor beyond) and the
  real-time factor's bookkeeping, without ROS;
- (slow) the 1 kHz graph as separate processes, paced, publishes the in-process lockstep
  run's bytes.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.common import make_executor
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.nodes.plant_stats import PacedSchedule, RealTimeFactor

CONFIG = Path(__file__).resolve().parents[2] / "config"
BIN = Path(sys.executable).parent
SIM_S = 1.5                 # simulated seconds per run (1 kHz: 1501 states)
DIAG_PERIOD_S = 0.2
TOPICS = {"/joint_states": JointState, "/motor_states": JointState,
          "/hip/command": JointState, "/knee/command": JointState,
          "/gait_reference": JointTrajectory, "/clock": Clock}
RTF_KEYS = ("real_time_factor", "real_time_factor_overall")
PACED_KEYS = ("lag_s", "reanchors", "reanchored_s", "wall_clock_waits")


@dataclass
class Run:
    """One recorded run: serialized messages per topic with their receipt times
    (perf_counter s), the plant's /diagnostics status values (its message as "_message"),
    and the plant."""

    data: dict[str, list[bytes]] = field(default_factory=lambda: defaultdict(list))
    received_s: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    plant_diags: list[dict[str, str]] = field(default_factory=list)
    plant: LegPlantNode | None = None
    warnings: list = field(default_factory=list)


def _args(mode: str, sim_s: float) -> list[str]:
    return ["--params-file", str(CONFIG / "fast_1khz.yaml"),
            "--params-file", str(CONFIG / f"{mode}.yaml"),
            "-p", f"leg_plant:max_duration_s:={sim_s}",
            "-p", f"leg_plant:diagnostics_period_s:={DIAG_PERIOD_S}"]


def _recorder(ctx: Context, run: Run, topics: dict[str, type]) -> Node:
    """A node storing every message of ``topics`` serialized, with its receipt time, and the
    plant's status of every /diagnostics message."""
    node = rclpy.create_node("test_recorder", context=ctx)
    qos = QoSProfile(depth=100000, reliability=ReliabilityPolicy.RELIABLE)

    def store(topic: str, data: bytes) -> None:
        run.received_s[topic].append(time.perf_counter())
        run.data[topic].append(data)

    for topic, msg_type in topics.items():
        node.create_subscription(msg_type, topic, (lambda m, t=topic: store(t, m)), qos,
                                 raw=True)

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name == "leg_plant: plant":
                run.plant_diags.append({**cv.diagnostic_values(st), "_message": st.message})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos)
    return node


def _run_in_process(mode: str, sim_s: float = SIM_S) -> Run:
    """The four nodes of the shipped 1 kHz config with the ``mode`` overlay, in a fresh
    context on one EventsExecutor, run to max_duration_s."""
    ctx = Context()
    rclpy.init(args=["test_paced", "--ros-args", *_args(mode, sim_s)], context=ctx)
    run = Run()
    nodes = []
    executor = make_executor("events", context=ctx)
    try:
        nodes.append(_recorder(ctx, run, TOPICS))   # first: matched before the plant starts
        plant = LegPlantNode(context=ctx)
        nodes += [plant, GaitReferenceNode(context=ctx),
                  GpcControllerNode("gpc_hip", joint="hip", context=ctx),
                  GpcControllerNode("gpc_knee", joint="knee", context=ctx)]
        run.plant = plant
        run.warnings = [w for n in nodes[1:] for w in n.params_file_warnings]
        for n in nodes:
            executor.add_node(n)
        executor.spin_until_future_complete(plant.done, timeout_sec=60.0)
        assert plant.done.done(), f"{mode} run did not finish"
        n_states = plant.k + 1
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not (
                all(len(run.data[t]) >= n_states for t in
                    ("/joint_states", "/motor_states", "/hip/command", "/knee/command")) and
                run.plant_diags and run.plant_diags[-1]["time_s"] == f"{sim_s:g}"):
            executor.spin_once(timeout_sec=0.01)
        return run
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope="module")
def runs() -> dict[str, Run]:
    """A lockstep and a paced run of the same graph (made once for the module)."""
    return {mode: _run_in_process(mode) for mode in ("lockstep", "paced")}


def _stamp_ns(data: bytes) -> int:
    return cv.time_to_ns(deserialize_message(data, JointState).header.stamp)


def test_a_paced_run_publishes_the_lockstep_runs_bytes(runs) -> None:
    lock, paced = runs["lockstep"], runs["paced"]
    assert lock.warnings == [] and paced.warnings == []    # the shipped overlays load cleanly
    assert paced.plant.cfg.timing_mode == "paced" and paced.plant.lockstep
    n = int(round(SIM_S * 1000)) + 1
    for run in (lock, paced):
        assert run.plant.k + 1 == n and run.plant.resends == 0
        assert run.plant.rejected == [0, 0] and run.plant.late == [0, 0]
    for topic in TOPICS:
        a, b = lock.data[topic], paced.data[topic]
        assert len(a) > 0, topic
        assert len(a) == len(b), (topic, len(a), len(b))
        # Serialized bytes: the nodes write their messages themselves, padding zeroed.
        first = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), None)
        assert first is None, f"{topic}: message {first} differs between lockstep and paced"
    assert len(paced.data["/joint_states"]) == n


def test_a_paced_run_never_runs_ahead_of_the_wall_clock(runs) -> None:
    """Every state's simulated time <= the wall time since state 0 went out (at receipt,
    which is after publication: load can only make the margin larger)."""
    run = runs["paced"]
    start = run.plant.pacer.start_s
    sim = [_stamp_ns(b) * 1e-9 for b in run.data["/joint_states"]]
    wall = [w - start for w in run.received_s["/joint_states"]]
    ahead = [(s, w) for s, w in zip(sim, wall) if s > w + 1e-4]
    assert ahead == [], f"{len(ahead)} states ahead of the wall clock, first {ahead[:3]}"
    assert wall[-1] >= SIM_S - 1e-4


def _floats(d: dict[str, str], keys: tuple[str, ...]) -> dict[str, float]:
    out = {k: float(d[k]) for k in keys}
    assert all(math.isfinite(v) for v in out.values()), out
    return out


def _le(a: float, b: float) -> bool:
    """a <= b, to the 6 significant digits of a diagnostics value."""
    return a <= b + 1e-5 * max(1.0, abs(a), abs(b))


def test_diagnostics_report_the_real_time_factor_and_the_lag(runs) -> None:
    paced, lock = runs["paced"], runs["lockstep"]
    diags = paced.plant_diags
    assert len(diags) >= 3, diags
    running = [d for d in diags if d["_message"].startswith("running")]
    assert running and all(d["_message"] == "running (paced)" for d in running)
    for d in diags:
        assert d["mode"] == "paced"
        v = _floats(d, RTF_KEYS + PACED_KEYS)
        assert v["real_time_factor"] >= 0.0
        # Overall: never faster than the wall clock (one-sided).
        assert 0.0 <= v["real_time_factor_overall"] and _le(v["real_time_factor_overall"], 1.0)
        assert v["lag_s"] >= 0.0, d
        # The lag holds what the re-anchors gave up, plus the lateness of the moment.
        assert 0.0 <= v["reanchored_s"] and _le(v["reanchored_s"], v["lag_s"]), d
        assert v["reanchors"] >= 0 and 0 <= v["wall_clock_waits"] <= float(d["steps"])
        assert (v["reanchors"] == 0) == (v["reanchored_s"] == 0.0), d
    final = diags[-1]
    assert final["time_s"] == f"{SIM_S:g}" and final["_message"] == "finished (max_duration_s)"
    v = _floats(final, RTF_KEYS + PACED_KEYS)
    assert v["real_time_factor_overall"] > 0.0
    # Both from the same wall time (the end of the run): overall = sim / (sim + lag).
    assert v["real_time_factor_overall"] == pytest.approx(SIM_S / (SIM_S + v["lag_s"]),
                                                          rel=1e-4, abs=1e-5)
    plant = paced.plant
    assert int(final["reanchors"]) == plant.pacer.reanchors
    assert int(final["wall_clock_waits"]) == plant.wall_clock_waits
    # Lockstep reports the real-time factor too, and no lag (it has no wall-clock schedule).
    assert lock.plant_diags and all(d["mode"] == "lockstep" for d in lock.plant_diags)
    for d in lock.plant_diags:
        assert _floats(d, RTF_KEYS)["real_time_factor_overall"] >= 0.0
        assert not any(k in d for k in PACED_KEYS)


def test_the_schedule_catches_up_small_delays_and_re_anchors_after_a_stall() -> None:
    s = PacedSchedule(0.001, 0.02)
    s.start(100.0)
    assert s.wait_s(1, 100.0) == pytest.approx(0.001)        # early: wait for the clock
    assert s.wait_s(1, 100.0015) == 0.0 and s.reanchors == 0  # 0.5 ms late: caught up
    assert s.wait_s(2, 100.0016) == pytest.approx(0.0004)     # still on the first schedule
    assert s.wait_s(10, 100.0299) == 0.0 and s.reanchors == 0  # 19.9 ms late: kept
    assert s.wait_s(11, 100.1) == 0.0 and s.reanchors == 1    # 89 ms late: re-anchored
    assert s.reanchored_s == pytest.approx(0.089)
    assert s.wait_s(12, 100.1) == pytest.approx(0.001)        # 1x from the stall on
    assert s.lag_s(11, 100.1) == pytest.approx(0.089)
    assert s.due_s(12) == pytest.approx(100.101)
    always = PacedSchedule(0.001, 3600.0)                     # large: always catch up
    always.start(0.0)
    assert always.wait_s(5, 1.0) == 0.0 and always.wait_s(6, 1.0) == 0.0
    assert always.reanchors == 0


def test_the_real_time_factor_over_a_period_and_overall() -> None:
    r = RealTimeFactor()
    assert r.values(5.0, 1.0) == {"real_time_factor": 0.0, "real_time_factor_overall": 0.0}
    r.start(10.0)
    assert r.values(12.0, 1.0) == {"real_time_factor": 0.5, "real_time_factor_overall": 0.5}
    r.mark(12.0, 1.0)
    assert r.values(13.0, 2.0) == {"real_time_factor": 1.0,
                                   "real_time_factor_overall": pytest.approx(2.0 / 3.0)}
    r.mark(13.0, 2.0)
    r.stop(14.0)                                     # the run ended at 14 s with 2.5 s
    v = r.values(20.0, 2.5)
    assert v == {"real_time_factor": 0.5, "real_time_factor_overall": 2.5 / 4.0}
    r.mark(20.0, 2.5)
    # No wall time after the end: the last period's figure stays.
    assert r.values(30.0, 2.5) == {"real_time_factor": 0.5,
                                   "real_time_factor_overall": 2.5 / 4.0}


# ---- separate processes --------------------------------------------------------------------
def _without_repeats(messages: list[bytes]) -> list[bytes]:
    """The stream without consecutive repeats (a re-sent state and its repeated answers)."""
    return [m for i, m in enumerate(messages) if i == 0 or m != messages[i - 1]]


def _script(name: str) -> str:
    path = BIN / name
    assert path.exists(), f"console script {path} not installed (pip install -e .)"
    return str(path)


@pytest.mark.slow
def test_separate_processes_at_1khz_paced_publish_the_lockstep_bytes(
        runs, ros_env, localhost_ros_context) -> None:
    """The README's four ros2 run processes with config/paced.yaml at 1 kHz publish the
    in-process lockstep run's states, commands and references, byte for byte, and the plant
    reports a real-time factor <= 1.

    Every state from state 0 on: the watcher is matched to the plant before the other
    processes start (the plant waits for its controllers), and holds the plant's start by
    lockstep's own rule (every node with a command publisher must be a matched state reader)
    through a /hip/command publisher that never publishes. Commands and references: what
    the watcher got, from its first on (discovery between a child process and this one took
    up to seconds on the loaded test machine, so it may miss the first few)."""
    lock = runs["lockstep"]
    topics = ("/joint_states", "/hip/command", "/knee/command", "/gait_reference")
    run = Run()
    watcher = _recorder(localhost_ros_context, run, {t: TOPICS[t] for t in topics})
    watcher.create_publisher(JointState, "/hip/command", common.COMMAND_QOS)
    executor = make_executor("events", context=localhost_ros_context)
    executor.add_node(watcher)
    args = _args("paced", SIM_S)
    files = args[:4]
    start = [
        [_script("leg_plant"), "--ros-args", *args],
        [_script("gait_reference"), "--ros-args", *files],
        [_script("gpc_controller"), "--ros-args", "-r", "__node:=gpc_hip", *files],
        [_script("gpc_controller"), "--ros-args", "-r", "__node:=gpc_knee", *files],
    ]
    procs: list[subprocess.Popen] = []

    def launch(cmd: list[str]) -> subprocess.Popen:
        procs.append(subprocess.Popen(cmd, env=dict(ros_env), stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True,
                                      start_new_session=True))
        return procs[-1]

    subs = {s.topic_name: s for s in watcher.subscriptions}
    never = Future()

    def spin(seconds: float) -> None:
        # One C++ event loop for a while: spin_once (one event per call, from Python) falls
        # behind 4000 messages in a few seconds on a loaded machine.
        executor.spin_until_future_complete(never, timeout_sec=seconds)

    final = int(round(SIM_S * 1e9))
    try:
        plant = launch(start[0])
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and plant.poll() is None and \
                subs["/joint_states"].get_publisher_count() < 1:
            spin(0.05)
        assert subs["/joint_states"].get_publisher_count() >= 1, "the plant was not matched"
        for cmd in start[1:]:
            launch(cmd)
        while plant.poll() is None and time.monotonic() < deadline:
            spin(0.1)
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not (
                run.data["/joint_states"] and
                _stamp_ns(run.data["/joint_states"][-1]) == final and
                all(run.data[t] and _stamp_ns(run.data[t][-1]) >= final - 1_000_000
                    for t in topics[1:3])):
            spin(0.1)
        spin(0.2)
    finally:
        executor.shutdown()
        watcher.destroy_node()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        outputs = []
        for p in procs:
            try:
                outputs.append(p.communicate(timeout=10)[0])
            except subprocess.TimeoutExpired:
                p.kill()
                outputs.append(p.communicate()[0])
    logs = "\n".join(f"--- {p.args[0]} rc={p.returncode}\n{o[-1500:]}"
                     for p, o in zip(procs, outputs))
    assert len(procs) == 4 and plant.returncode == 0, logs
    assert f"max_duration_s reached at t = {SIM_S:.6f} s" in outputs[0], logs
    n = int(round(SIM_S * 1000)) + 1
    # A re-send (lockstep_resend_s without progress) repeats the state, and the controllers
    # repeat their answers, byte for byte: in separate processes the start can lose the
    # first /clock (the plant waits for its controllers, not for the gait_reference's /clock
    # subscription), and the re-send 1 s later recovers it. The messages are the same.
    data = {t: _without_repeats(run.data[t]) for t in topics}
    assert data["/joint_states"] == lock.data["/joint_states"], \
        f"{len(data['/joint_states'])} of {n} states, or one differs\n{logs}"
    for topic in topics[1:3]:
        want = {_stamp_ns(b): b for b in lock.data[topic]}
        got = data[topic]
        stamps = [_stamp_ns(b) for b in got]
        # One per state from the first received on, to the final state's (the controllers
        # may be stopped before they answer it: the plant no longer waits for that answer).
        assert len(got) >= n // 2 and stamps[-1] >= final - 1_000_000 and \
            stamps == list(range(stamps[0], stamps[-1] + 1, 1_000_000)), (topic, len(got), logs)
        diff = [st for st, b in zip(stamps, got) if want[st] != b]
        assert diff == [], f"{topic}: {len(diff)} messages differ, first at {diff[:3]} ns"
    refs = data["/gait_reference"]
    assert refs and refs == lock.data["/gait_reference"][-len(refs):]
    diags = [d for d in run.plant_diags if d["_message"].startswith("running")]
    assert diags, "no plant status on /diagnostics"
    for d in diags:
        assert d["mode"] == "paced"
        rtf = float(d["real_time_factor_overall"])
        assert 0.0 <= rtf and _le(rtf, 1.0), d
