"""What a controller believes of its inputs, in process on the realtime graph: stamps, a
restarted plant, implausible references, and an exception in a callback.

(Attacks from other nodes, refused by writer pinning, are in test_attacks.py and
test_faults_processes.py; the plant's side of pinning in test_lockstep.py.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.leg import JOINT_LIMITS_RAD, JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode

pytestmark = pytest.mark.slow

U_MAX = {"hip": 74.16, "knee": 16.48}


def _graph(graph, P):
    ctx = graph.ctx
    plant = graph.add(LegPlantNode(context=ctx, parameter_overrides=P(diagnostics_period_s=0.1)))
    ref = graph.add(GaitReferenceNode(context=ctx, parameter_overrides=P()))
    ctls = {j: graph.add(GpcControllerNode(f"gpc_{j}", joint=j, context=ctx,
                                           parameter_overrides=P(diagnostics_period_s=0.1)))
            for j in JOINTS}
    assert graph.spin_until(lambda: plant.safe == [False, False], 10.0), plant.safe
    graph.spin_for(0.3)
    return plant, ref, ctls


def test_a_state_stamped_far_ahead_is_refused_and_blocks_nothing(graph, P) -> None:
    """Through the plant's own writer (the pinned one): a state stamped 1e6 s ahead is refused
    and counted; the real states after it are answered as before."""
    plant, _, ctls = _graph(graph, P)
    hip = ctls["hip"]
    w = cv.JointStateWriter(JOINTS)
    answered = hip.answered
    # A drain hands over only the newest state: under load the plant's next real state can
    # supersede the forged one in the same drain, so send it until one is judged.
    for _ in range(50):
        plant._js_pub.publish(w.fill(plant.stamp_ns + 10**15, np.zeros(2), np.zeros(2),
                                     np.zeros(2)))
        if graph.spin_until(lambda: hip.bad_stamps >= 1, 0.1):
            break
    assert hip.bad_stamps >= 1
    assert "from this node's clock" in hip.last_error
    status = hip.diagnostics_status()
    assert status.level == b"\x01" and "stamp" in status.message
    assert graph.spin_until(lambda: hip.answered >= answered + 30, 5.0)
    assert hip._last_stamp_ns <= plant.stamp_ns
    assert not plant.safe[0]


def test_a_restarted_plant_meets_reinitialised_controllers(graph, P) -> None:
    """The plant dies and a new one starts (new writer, new GID): the controllers re-pin it
    after state_gap_s and start again from the measured angle, not from their old state."""
    plant, _, ctls = _graph(graph, P)
    graph.spin_for(1.0)
    graph.remove(plant)
    graph.spin_for(0.8)             # > state_gap_s = 0.5 s without states
    cmds = graph.recorder({"/hip/command": JointState, "/knee/command": JointState})
    new = graph.add(LegPlantNode("leg_plant", context=graph.ctx, parameter_overrides=P()))
    assert graph.spin_until(lambda: new.safe == [False, False], 10.0), new.safe
    for j, ctl in ctls.items():
        assert ctl.reinits >= 1, j
        assert "another /joint_states writer" in ctl.last_reinit or "gap" in ctl.last_reinit
        assert ctl._state_pin.stats.pins == 2
    graph.spin_for(0.5)
    for j in JOINTS:
        u = np.array([m.effort[0] for m in cmds.data[f"/{j}/command"]])
        assert len(u) > 20
        # From the measured angle at rest: nothing at the limit (the stale state gave 15
        # commands at -74 N m before this).
        assert np.max(np.abs(u[:15])) < 0.9 * U_MAX[j], (j, u[:15])
    q = new.plant.state.q_rad
    assert np.all(q >= JOINT_LIMITS_RAD[:, 0]) and np.all(q <= JOINT_LIMITS_RAD[:, 1])


@pytest.mark.parametrize("case, reason", [
    ("velocity", "velocity"),
    ("position", "position"),
    ("spacing", "spacing"),
    ("huge", "position"),
    ("names", "must be exactly ['hip', 'knee']"),
    ("future", "not within"),
])
def test_an_implausible_reference_is_refused_whole(graph, P, case, reason) -> None:
    """Each kind of implausible reference: refused whole (the last good one stays in force),
    counted and reported WARN with the reason; the command stays finite and in range."""
    plant, _, ctls = _graph(graph, P)
    node = graph.add(rclpy.create_node("bad_reference", context=graph.ctx))
    pub = node.create_publisher(JointTrajectory, common.REFERENCE_TOPIC, common.REFERENCE_QOS)
    hip = ctls["hip"]
    n = 30
    t0 = plant.stamp_ns // 20_000_000 * 20_000_000
    times = [i * 20_000_000 for i in range(n)]
    pos, vel = np.zeros((n, 2)), np.zeros((n, 2))
    names = list(JOINTS)
    if case == "velocity":
        vel[:, 0] = 1e300
    elif case == "position":
        pos[:, 0] = 3.0
    elif case == "spacing":
        times = [0, 10**18]
        pos, vel = pos[:2], vel[:2]
    elif case == "huge":
        pos[:, 0] = 1e308 * np.where(np.arange(n) % 2, 1.0, -1.0)
    elif case == "names":
        names = ["knee", "hip"]
    elif case == "future":
        t0 += 10**15
    msg = cv.TrajectoryWriter(names, len(times)).fill(t0, times, pos, vel)
    before = hip.implausible_references + hip.bad_references
    assert graph.spin_until(lambda: pub.get_subscription_count() >= 2, 5.0)
    pub.publish(msg)
    assert graph.spin_until(lambda: hip.implausible_references + hip.bad_references > before,
                            5.0)
    assert reason in hip.last_error, hip.last_error
    # Never used: no segment in use is the attack's (the gait is never all zero, has more than
    # two points, stays inside the bounds and near now; every attack message breaks one).
    for sg in hip._segments:
        q, v = sg.seg.positions, sg.seg.velocities
        assert len(sg.seg.times_ns) > 2 and not np.all(q == 0.0)
        assert np.all(np.abs(q) < 2.9) and np.all(np.abs(v) < 100.0)
        assert abs(sg.seg.start_ns - plant.stamp_ns) < 10**10
    status = hip.diagnostics_status()
    assert status.level >= b"\x01" and "reference refused" in status.message
    graph.spin_for(0.5)
    assert math.isfinite(hip.last_command) and abs(hip.last_command) <= U_MAX["hip"]
    assert not plant.safe[0]


def test_an_exception_in_a_callback_is_caught_reported_and_recovered(graph, P) -> None:
    """The core controller raises (a bug, an input nobody foresaw) for 20 states: the node
    does not die, reports ERROR naming the input and the error, the plant's watchdog brakes
    the joint, and everything recovers by itself once the steps succeed again."""
    plant, _, ctls = _graph(graph, P)
    hip = ctls["hip"]
    real_step = hip.controller.step
    calls = {"n": 0}

    def broken(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 20:
            raise RuntimeError("injected fault")
        return real_step(*args, **kwargs)

    hip.controller.step = broken
    assert graph.spin_until(lambda: calls["n"] > 20, 5.0)
    assert hip.guard.total == 20
    assert "injected fault" in hip.guard.last_error
    status = hip.diagnostics_status()
    assert status.level == b"\x02" and "callback error" in status.message
    assert "/joint_states" in status.message
    assert plant.watchdog_trips[0] >= 1     # 20 periods unanswered > watchdog (10)
    assert graph.spin_until(lambda: not plant.safe[0], 5.0), "no recovery"
    assert graph.spin_until(lambda: hip.diagnostics_status().level == b"\x00", 5.0)


@pytest.mark.parametrize("stall_s", [0.3, 0.8])
def test_tracking_is_back_soon_after_the_whole_process_stalls(graph, P, stall_s) -> None:
    """The executor stops (a GC pause, the VM, a debugger) for 0.3 s (stepped through) or
    0.8 s (longer than state_gap_s: re-initialised, reference blended in): tracking is back
    to its level before the stall within 1.5 s."""
    import time as _time

    from gpcleg_ros.core.gait import GaitReference
    plant, ref, ctls = _graph(graph, P)
    rec = graph.recorder({"/joint_states": JointState})
    gait = GaitReference()

    def rms_deg(t_from_ns: int, t_to_ns: int) -> np.ndarray:
        rows = [(cv.time_to_ns(m.header.stamp), list(m.position))
                for m in rec.data["/joint_states"]]
        t = np.array([r[0] for r in rows if t_from_ns <= r[0] < t_to_ns])
        q = np.array([r[1] for r in rows if t_from_ns <= r[0] < t_to_ns])
        w = gait.sample((t - ref.origin_ns) * 1e-9)[0] if len(t) else np.zeros((0, 2))
        return np.degrees(np.sqrt(np.mean((q - w) ** 2, axis=0)))

    graph.spin_for(2.0)
    before = rms_deg(plant.stamp_ns - int(1.5e9), plant.stamp_ns)
    stall = graph.add(rclpy.create_node("staller", context=graph.ctx))
    done = {"n": 0}

    def block() -> None:
        if done["n"] == 0:
            done["n"] = 1
            _time.sleep(stall_s)
    timer = stall.create_timer(0.05, block)
    assert graph.spin_until(lambda: done["n"] == 1, 2.0)
    timer.cancel()
    t_end = plant.stamp_ns
    graph.spin_for(3.0)
    after = rms_deg(t_end + int(1.5e9), t_end + int(3.0e9))
    assert np.all(after < 2.0 * before + 1.0), (before, after, [c.reinits for c in
                                                                 ctls.values()])


def test_a_foreign_state_writer_is_refused_and_reported_without_a_callback_error(graph, P) -> None:
    """A second writer on /joint_states (after WARN-level alarms of the same controller):
    refused, ERROR naming it, and no exception on the way (regression: the alarm's logging
    raised 'Logger severity cannot be changed between calls', which the guard then caught)."""
    plant, _, ctls = _graph(graph, P)
    hip = ctls["hip"]
    hip._alarm(1, "a WARN first, from the same call site", log=True)
    node = graph.add(rclpy.create_node("state_forger", context=graph.ctx))
    pub = node.create_publisher(JointState, "/joint_states", common.STATE_PUB_QOS)
    w = cv.JointStateWriter(JOINTS)
    for _ in range(20):
        pub.publish(w.fill(plant.stamp_ns, np.full(2, 0.3), np.zeros(2), np.zeros(2)))
        graph.spin_for(0.01)
    assert graph.spin_until(lambda: hip._state_pin.stats.refused.get("state_forger", 0) >= 20,
                            5.0)
    assert hip.guard.total == 0, hip.guard.last_error
    status = hip.diagnostics_status()
    assert status.level == b"\x02" and "foreign writer 'state_forger'" in status.message
    assert hip._state_pin.pinned_node == "leg_plant" and not plant.safe[0]
