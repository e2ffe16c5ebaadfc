"""Writer pinning under a command flood: does the real controller still drive the joint?

Starts the realtime graph as four processes (leg_plant, gait_reference, gpc_hip, gpc_knee,
``config/paper_100hz.yaml``) on a private domain, lets it settle, and then, from this
process, floods ``/hip/command`` from another node ("flooder") at each rate given: valid
looking commands (+50 N m) stamped with the newest state, i.e. answers that would take the
controller's place if they were accepted. Every window (the first without a flood) reads
the plant's ``/diagnostics`` before and after and prints, per joint:

- ``driven``: periods with a fresh command of the pinned controller / periods stepped
  (1 - misses / steps). The issue's target: the hip >= 99 % under a 5 kHz flood.
- the knee in the same window is the machine floor: nothing floods it, so what it misses
  is what this machine's stalls (bench/RESULTS.md) cost every joint; the hip's share of its
  own is the difference.
- ``refused``: flood messages the plant refused as a foreign writer / messages sent (every
  one must be refused: none may be applied).

Exit code 0 when every flood meets the target net of the machine (hip driven >= knee driven
- 1 %, every message refused); 1 otherwise.

Run (about 1 minute)::

    .venv/bin/python bench/bench_flood.py [--seconds 15] [--rates 5000,10000]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402


def _values(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each window, s")
    ap.add_argument("--rates", default="5000,10000", help="flood rates, Hz (comma-separated)")
    ap.add_argument("--domain", type=int, default=90 + os.getpid() % 10)
    opts = ap.parse_args(argv)
    rates = [float(r) for r in opts.rates.split(",") if r]

    bl.set_ros_env(opts.domain, "LOCALHOST")
    env = bl.ros_env(opts.domain, "LOCALHOST")
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState

    from gpcleg_ros import conversions as cv
    from gpcleg_ros.nodes import common

    print(f"# bench_flood: {bl.machine()}")
    params = bl.params_for_rate(100.0, Path(tempfile.mkdtemp(prefix="gpcleg_flood_")))
    group = bl.ProcGroup()
    args = ["--ros-args", "--params-file", str(params)]
    group.start("leg_plant", [str(bl.BIN / "leg_plant")] + args, env)
    group.start("gait_reference", [str(bl.BIN / "gait_reference")] + args, env)
    for j in ("hip", "knee"):
        group.start(f"gpc_{j}", [str(bl.BIN / "gpc_controller"), "--ros-args", "-r",
                                 f"__node:=gpc_{j}", "--params-file", str(params)], env)
    rclpy.init()
    node = rclpy.create_node("flooder")
    state = {"stamp": 0, "diag": {}}

    def on_state(m: JointState) -> None:
        state["stamp"] = cv.time_to_ns(m.header.stamp)

    def on_diag(m: DiagnosticArray) -> None:
        for st in m.status:
            if st.name.startswith("leg_plant"):
                state["diag"][st.name] = (st.message, _values(st))

    node.create_subscription(JointState, common.JOINT_STATES_TOPIC, on_state, 10)
    node.create_subscription(DiagnosticArray, common.DIAGNOSTICS_TOPIC, on_diag, 50)
    pub = node.create_publisher(JointState, common.command_topic("hip"), common.COMMAND_QOS)
    ex = SingleThreadedExecutor()
    ex.add_node(node)

    def spin(seconds: float, rate: float = 0.0) -> int:
        """Spin for ``seconds``; with ``rate`` > 0 publish the flood meanwhile; sent count."""
        writer = cv.CommandWriter("hip")
        end = time.monotonic() + seconds
        sent = 0
        t0 = time.monotonic()
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.0 if rate else 0.01)
            if rate and state["stamp"]:
                due = int((time.monotonic() - t0) * rate)
                while sent < due:
                    pub.publish(writer.fill(state["stamp"], 50.0))
                    sent += 1
            group.check_alive()
        return sent

    def snapshot() -> dict[str, dict[str, str]]:
        n = dict(state["diag"])
        spin(1.2)   # a fresh report (1 s period)
        while state["diag"] == n:
            spin(0.2)
        return {k: v[1] for k, v in state["diag"].items()}

    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            spin(0.5)
            d = state["diag"]
            if all(d.get(f"leg_plant: {j} drive", ("",))[0] == "driven" for j in ("hip", "knee")):
                break
        else:
            raise RuntimeError(f"the graph never drove both joints: {state['diag']}")
        spin(2.0)
        print(f"{'flood':>10} {'window s':>8} {'hip driven':>11} {'knee driven':>12} "
              f"{'hip own':>8} {'refused / sent':>15} {'pinned':>8}")
        verdicts: list[bool] = []
        for rate in [0.0] + rates:
            a = snapshot()
            sent = spin(opts.seconds, rate)
            b = snapshot()
            steps = int(b["leg_plant: plant"]["steps"]) - int(a["leg_plant: plant"]["steps"])
            miss = {j: int(b[f"leg_plant: {j} drive"]["misses"]) -
                    int(a[f"leg_plant: {j} drive"]["misses"]) for j in ("hip", "knee")}
            refused = int(b["leg_plant: hip drive"]["foreign_refused"]) - \
                int(a["leg_plant: hip drive"]["foreign_refused"])
            driven = {j: 1.0 - miss[j] / steps for j in miss}
            print(f"{rate:>8.0f}Hz {opts.seconds:>8.1f} {driven['hip']:>10.2%} "
                  f"{driven['knee']:>11.2%} {driven['knee'] - driven['hip']:>+8.2%} "
                  f"{refused:>7} / {sent:<6} {b['leg_plant: hip drive']['pinned_writer']:>8}")
            if rate:
                # The target, net of the machine: the flood costs the hip at most 1 % of its
                # periods beyond what the unflooded knee loses, and none of it is applied.
                ok = driven["knee"] - driven["hip"] <= 0.01 and refused == sent
                verdicts.append(ok)
                print(f"{'':>10} target (hip driven >= knee driven - 1 %, every flood message "
                      f"refused): {'met' if ok else 'NOT met'}")
    finally:
        group.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0 if all(verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
