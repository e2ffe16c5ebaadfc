"""The installed executables as separate processes, as ``ros2 run`` starts them.

- realtime: leg_plant, gait_reference and two gpc_controller processes; the test process
  watches /joint_states and the commands and checks the loop closes (commands answer the
  plant's states by stamp, the drives leave the safe state), then stops them with SIGINT.
- composed, lockstep: one process runs the four nodes to ``max_duration_s`` and exits 0.

The console scripts come from ``pip install -e .`` (the README's install step).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from gpcleg_ros import conversions as cv
from gpcleg_ros.nodes.common import make_executor

BIN = Path(sys.executable).parent
SCRIPTS = ("leg_plant", "gait_reference", "gpc_controller", "composed")


def _script(name: str) -> str:
    path = BIN / name
    # Not a skip: without the installed scripts this coverage would silently vanish.
    assert path.exists(), f"console script {path} not installed (pip install -e .)"
    return str(path)


def _start(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def _stop(procs: list[subprocess.Popen]) -> list[tuple[int, str]]:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    out = []
    for p in procs:
        try:
            text, _ = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            text, _ = p.communicate()
        out.append((p.returncode, text))
    return out


@pytest.mark.slow
def test_separate_processes_close_the_loop_in_realtime(ros_env, localhost_ros_context) -> None:
    env = dict(ros_env)
    procs = [
        _start([_script("leg_plant"), "--ros-args", "-p", "timing_mode:=realtime",
                "-p", "watchdog_periods:=25", "-p", "diagnostics_period_s:=0.2"], env),
        _start([_script("gait_reference")], env),
        _start([_script("gpc_controller"), "--ros-args", "-r", "__node:=gpc_hip",
                "-p", "joint:=hip"], env),
        _start([_script("gpc_controller"), "--ros-args", "-r", "__node:=gpc_knee",
                "-p", "joint:=knee"], env),
    ]
    node = rclpy.create_node("watcher", context=localhost_ros_context)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    states: list[int] = []
    cmds: dict[str, list[int]] = {"hip": [], "knee": []}
    drives: dict[str, str] = {}
    node.create_subscription(JointState, "/joint_states",
                             lambda m: states.append(cv.time_to_ns(m.header.stamp)), qos)
    for j in cmds:
        node.create_subscription(JointState, f"/{j}/command",
                                 lambda m, j=j: cmds[j].append(cv.time_to_ns(m.header.stamp)),
                                 qos)

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name.startswith("leg_plant: ") and st.name.endswith(" drive"):
                drives[st.name.split()[1]] = st.message
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos)
    ex = make_executor("events", context=localhost_ros_context)
    ex.add_node(node)

    def answered(j: str) -> int:
        return len(set(cmds[j]) & set(states))

    try:
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
            if answered("hip") >= 100 and answered("knee") >= 100 and \
                    drives.get("hip") == "driven" and drives.get("knee") == "driven":
                break
            if any(p.poll() is not None for p in procs):
                break
        ok = (answered("hip"), answered("knee"), dict(drives))
    finally:
        ex.shutdown()
        node.destroy_node()
        results = _stop(procs)
    logs = "\n".join(f"--- {p.args[0]} rc={rc}\n{text[-2000:]}" for p, (rc, text) in
                     zip(procs, results))
    assert ok[0] >= 100 and ok[1] >= 100, f"commands answering states: {ok}\n{logs}"
    assert ok[2] == {"hip": "driven", "knee": "driven"}, f"{ok[2]}\n{logs}"
    # Stamps are exact multiples of the period after the plant's start.
    period = 10_000_000
    assert all((s - states[0]) % period == 0 for s in states)
    for rc, _ in results:
        assert rc == 0, logs  # SIGINT: a quiet, clean exit


@pytest.mark.slow
def test_composed_lockstep_runs_to_the_end_and_exits(ros_env, tmp_path) -> None:
    params = tmp_path / "lockstep.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n"
        "leg_plant:\n  ros__parameters:\n    timing_mode: lockstep\n    max_duration_s: 2.0\n")
    env = dict(ros_env)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"  # everything is in the one process
    p = _start([_script("composed"), "--nodes", "leg_plant,gait_reference,gpc_hip,gpc_knee",
                "--executor", "events", "--ros-args", "--params-file", str(params)], env)
    try:
        text, _ = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        text, _ = p.communicate()
    assert p.returncode == 0, text
    assert "max_duration_s reached at t = 2.000000 s after 200 steps" in text, text
