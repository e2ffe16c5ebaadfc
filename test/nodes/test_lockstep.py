"""The real node classes in lockstep, in-process on an EventsExecutor.

- GPC+I and the PID track the gait (RMSE after the first stride);
- the ROS graph reproduces the core-only loop (core.closed_loop.simulate);
- two runs give identical message data (serialized bytes);
- garbage commands are rejected, counted, reported and never reach the plant (the run is
  identical to one without them);
- a controller defers its answer until a reference covering its horizon arrives.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.closed_loop import simulate
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.gpc import PAPER_GPC, GpcIController
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.nodes.pid_controller import PidControllerNode

STRIDE_S = 1.09


def build(graph, P, SIM, kind: str = "gpc", duration_s: float = 3.3, plant: dict | None = None,
          ctl: dict | None = None, gait: dict | None = None):
    """Plant + gait reference + two controllers of ``kind`` on the graph, in lockstep."""
    ctx = graph.ctx
    p = graph.add(LegPlantNode(context=ctx, parameter_overrides=P(
        timing_mode="lockstep", max_duration_s=duration_s, **(plant or {}))))
    graph.add(GaitReferenceNode(context=ctx, parameter_overrides=SIM(**(gait or {}))))
    cls = GpcControllerNode if kind == "gpc" else PidControllerNode
    ctls = [graph.add(cls(f"{kind}_{j}", joint=j, context=ctx,
                          parameter_overrides=SIM(**(ctl or {})))) for j in JOINTS]
    return p, ctls


def states(rec) -> tuple[np.ndarray, np.ndarray]:
    msgs = rec.data["/joint_states"]
    t = np.array([cv.time_to_ns(m.header.stamp) for m in msgs]) * 1e-9
    q = np.array([list(m.position) for m in msgs])
    return t, q


def rmse_deg(t: np.ndarray, q: np.ndarray, from_s: float) -> np.ndarray:
    ref, _, _ = GaitReference().sample(t)
    m = t >= from_s
    return np.degrees(np.sqrt(np.mean((q[m] - ref[m]) ** 2, axis=0)))


@pytest.mark.parametrize("kind, mode, bound_deg", [
    ("gpc", "torque", (1.0, 2.0)),   # measured 0.55 / 1.29 deg
    ("pid", "torque", (6.0, 7.5)),   # measured 4.5 / 5.5 deg
    # Voltage commands: the controller inverts the motor with the *estimated* velocity, and
    # the back-EMF error (r^2 Kt Kb / R = 5 N m s/rad at the knee) costs tracking; measured
    # 0.69 / 5.4 deg.
    ("gpc", "voltage", (1.5, 8.0)),
])
def test_closed_loop_tracks_the_gait(graph, P, SIM, kind, mode, bound_deg) -> None:
    plant, ctls = build(graph, P, SIM, kind, duration_s=3 * STRIDE_S,
                        plant=dict(command_mode=mode), ctl=dict(command_mode=mode))
    rec = graph.recorder({"/joint_states": JointState})
    assert graph.spin_future(plant.done, 30.0), "lockstep run did not finish"
    graph.spin_until(lambda: len(rec.data["/joint_states"]) == plant.k + 1, 2.0)
    t, q = states(rec)
    assert len(t) == plant.k + 1 == int(round(3 * STRIDE_S / 0.01)) + 1
    np.testing.assert_array_equal(np.diff(np.round(t * 1e9)), 10_000_000)  # exact stamps
    err = rmse_deg(t, q, STRIDE_S)
    assert err[0] < bound_deg[0] and err[1] < bound_deg[1], f"{kind} RMSE {err} deg"
    for c in ctls:
        assert c.answered == plant.k + 1 and c.reference_held == 0
    assert plant.rejected == [0, 0] and plant.resends == 0


def test_graph_reproduces_the_core_loop(graph, P, SIM) -> None:
    """Reference points on the control grid: the graph computes what the core loop does."""
    duration = 1.0
    plant, ctls = build(graph, P, SIM, "gpc", duration_s=duration,
                        gait=dict(point_spacing_s=0.01))
    rec = graph.recorder({"/joint_states": JointState})
    assert graph.spin_future(plant.done, 30.0)
    graph.spin_until(lambda: len(rec.data["/joint_states"]) == plant.k + 1, 2.0)
    _, q_graph = states(rec)

    core_plant = LegPlant(dt_s=0.01)
    controllers = [GpcIController(*PAPER_GPC[j]) for j in JOINTS]
    controllers = [GpcIController(c.design.model, dataclasses.replace(
        c.params, u_min=ctls[i].common.u_min_Nm, u_max=ctls[i].common.u_max_Nm))
        for i, c in enumerate(controllers)]
    res = simulate(controllers, core_plant, GaitReference(), duration)
    np.testing.assert_allclose(q_graph[:-1], res.q_meas_rad, atol=1e-9, rtol=0)


def _run_recorded(P, SIM, ctx_graph_factory, duration_s: float, with_garbage: bool = False,
                  foreign: bool = False, plant: dict | None = None):
    """One lockstep run in a fresh context; returns raw bytes per topic and the plant.

    ``with_garbage``: a garbage command answers every state on /hip/command, through the hip
    controller's own publisher (the writer the plant pinned: the garbage must be refused for
    what it is), or with ``foreign`` from another node's writer (refused as a foreign writer).
    ``plant``: more plant parameters.
    """
    ctx = Context()
    rclpy.init(context=ctx)
    graph = ctx_graph_factory(ctx)
    try:
        phi = [1.2178, 0.0672, 0.1081, 19.0903, 1.6481, 0.6, 0.25, 1.0, 0.75]
        plant, ctls = build(graph, P, SIM, "gpc", duration_s=duration_s,
                            plant=dict(diagnostics_period_s=0.05, **(plant or {})),
                            ctl=dict(feedforward_phi=phi))
        topics = {"/joint_states": JointState, "/motor_states": JointState,
                  "/hip/command": JointState, "/knee/command": JointState,
                  "/gait_reference": JointTrajectory, "/clock": Clock}
        rec = graph.recorder(topics, raw=True)
        diag = graph.recorder({"/diagnostics": DiagnosticArray}, name="diag_recorder")
        sent = []
        if with_garbage:
            saboteur = graph.add(rclpy.create_node("saboteur", context=ctx))
            pub = saboteur.create_publisher(JointState, "/hip/command", 10) if foreign else \
                ctls[0]._cmd_pub
            kinds = [dict(effort=[math.nan]), dict(effort=[math.inf]),
                     dict(name=["knee"], effort=[1.0]), dict(effort=[1.0, 2.0]), dict(effort=[]),
                     dict(effort=[1e6]), dict(effort=[1.0], position=[0.0])]

            def on_state(msg: JointState) -> None:
                kw = dict(name=["hip"])
                kw.update(kinds[len(sent) % len(kinds)])
                bad = JointState(**kw)
                bad.header.stamp = msg.header.stamp  # answers the right state, but is garbage
                pub.publish(bad)
                sent.append(kw)

            saboteur.create_subscription(JointState, "/joint_states", on_state, 10)
        assert graph.spin_future(plant.done, 30.0)
        n = plant.k + 1
        graph.spin_until(lambda: all(len(rec.data[t]) >= n for t in
                                     ("/joint_states", "/hip/command", "/knee/command")) and
                         (not with_garbage or plant.rejected[0] +
                          plant._pins[0].stats.refused_total == len(sent)), 3.0)
        graph.spin_for(0.1)
        # Compare message content, not bytes: rclpy's serializer leaves padding bytes
        # uninitialised (the nodes' own serialized messages have zeroed padding).
        data = {k: [deserialize_message(b, topics[k]) for b in v] for k, v in rec.data.items()}
        return data, plant, sent, diag.data["/diagnostics"]
    finally:
        graph.close()
        rclpy.try_shutdown(context=ctx)


def test_two_lockstep_runs_are_identical(P, SIM, graph_class) -> None:
    """Same parameters (sensor noise on, seeded; feedforward on), two runs: every message on
    every loop topic is equal, field by field (floats bit for bit)."""
    Graph = graph_class
    a, plant_a, _, _ = _run_recorded(P, SIM, Graph, 1.5)
    b, plant_b, _, _ = _run_recorded(P, SIM, Graph, 1.5)
    assert plant_a.resends == plant_b.resends == 0
    for topic in ("/joint_states", "/motor_states", "/hip/command", "/knee/command",
                  "/gait_reference", "/clock"):
        assert len(a[topic]) > 0, topic
        assert a[topic] == b[topic], f"{topic} differs between runs"
    assert len(a["/joint_states"]) == 151


def test_garbage_commands_are_rejected_and_never_reach_the_plant(P, SIM, graph_class) -> None:
    Graph = graph_class
    clean, _, _, _ = _run_recorded(P, SIM, Graph, 0.5)
    dirty, plant, sent, diags = _run_recorded(P, SIM, Graph, 0.5, with_garbage=True)
    # Every garbage message was rejected and counted, none displaced a valid command: the run
    # is bit-identical to the clean one.
    assert len(sent) == 51 and plant.rejected == [len(sent), 0]
    assert dirty["/joint_states"] == clean["/joint_states"]
    assert dirty["/motor_states"] == clean["/motor_states"]
    # Reported with the reason on /diagnostics.
    hip = [s for d in diags for s in d.status if s.name.endswith("hip drive")]
    assert hip, "no hip drive status on /diagnostics"
    last = cv.diagnostic_values(hip[-1])
    assert last["rejected_commands"] == str(len(sent))
    assert "command." in last["last_rejection"]
    reasons = {s.message for s in hip}
    assert any("commands rejected" in r for r in reasons)
    assert plant.last_rejection[0].startswith("command.effort[0] = nan is not finite") or \
        "command." in plant.last_rejection[0]


def test_commands_of_a_foreign_writer_are_refused_and_reported(P, SIM, graph_class) -> None:
    """Garbage from another node's writer on /hip/command, with the hip's writers limited to
    gpc_hip as the shipped configs do: refused before decoding (even before the controller
    is pinned), counted per node, ERROR naming the node; the run is bit-identical to a clean
    one. (Without allowed names, the first valid writer is pinned: garbage from a stranger
    before that is decoded and rejected for what it is.)"""
    Graph = graph_class
    clean, _, _, _ = _run_recorded(P, SIM, Graph, 0.5)
    dirty, plant, sent, diags = _run_recorded(P, SIM, Graph, 0.5, with_garbage=True,
                                              foreign=True,
                                              plant=dict(hip_command_writers=["gpc_hip"],
                                                         writer_pinning="on"))
    assert len(sent) == 51
    assert plant.rejected == [0, 0]
    assert plant._pins[0].stats.refused == {"saboteur": len(sent)}
    assert plant._pins[0].pinned_node == "gpc_hip"
    assert dirty["/joint_states"] == clean["/joint_states"]
    assert dirty["/motor_states"] == clean["/motor_states"]
    hip = [s for d in diags for s in d.status if s.name.endswith("hip drive")]
    errors = [s for s in hip if s.level == b"\x02"]
    assert errors and "foreign writer 'saboteur' on /hip/command refused" in errors[-1].message
    assert cv.diagnostic_values(hip[-1])["foreign_refused"] == str(len(sent))


def test_rejection_reasons_are_specific(graph, P, SIM) -> None:
    """Each kind of bad command is rejected with its own reason (realtime node, no steps)."""
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="lockstep")))
    cases = [
        (dict(name=["hip"], effort=[math.nan]), "command.effort[0] = nan is not finite"),
        (dict(name=["hip"], effort=[-math.inf]), "command.effort[0] = -inf is not finite"),
        (dict(name=["ankle"], effort=[1.0]), "command.name = ['ankle'] must be ['hip']"),
        (dict(name=["hip"], effort=[1.0, 1.0]), "command.effort has length 2, expected 1"),
        (dict(name=["hip"], effort=[500.0]), "is out of range: |value| must be <= 111.2"),
    ]
    for i, (kw, reason) in enumerate(cases, start=1):
        plant._on_command(0, JointState(**kw))
        assert plant.rejected[0] == i
        assert reason in plant.last_rejection[0]
    assert plant.u == [0.0, 0.0] and plant.k == 0


def test_controller_defers_until_the_reference_covers_its_horizon(graph, P, SIM) -> None:
    ctl = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                      parameter_overrides=SIM()))
    test = graph.add(rclpy.create_node("feeder", context=graph.ctx))
    from gpcleg_ros.nodes import common  # noqa: PLC0415
    state_pub = test.create_publisher(JointState, "/joint_states", common.STATE_PUB_QOS)
    ref_pub = test.create_publisher(JointTrajectory, "/gait_reference", common.REFERENCE_QOS)
    got: list[JointState] = []
    test.create_subscription(JointState, "/hip/command", got.append, 10)
    assert graph.spin_until(lambda: state_pub.get_subscription_count() >= 1 and
                            ref_pub.get_subscription_count() == 1, 2.0)
    w = cv.JointStateWriter(JOINTS)
    state_pub.publish(w.fill(0, np.zeros(2), np.zeros(2), np.zeros(2)))
    graph.spin_for(0.2)
    assert got == [] and ctl.deferred == 1  # no reference yet: no answer
    # A reference that ends before t + N2 Ts (0.22 s) does not do either.
    short = cv.TrajectoryWriter(JOINTS, 6).fill(0, [i * 20_000_000 for i in range(6)],
                                                np.full((6, 2), 0.1), np.zeros((6, 2)))
    ref_pub.publish(short)
    graph.spin_for(0.2)
    assert got == []
    full = cv.TrajectoryWriter(JOINTS, 16).fill(0, [i * 20_000_000 for i in range(16)],
                                                np.full((16, 2), 0.1), np.zeros((16, 2)))
    ref_pub.publish(full)
    assert graph.spin_until(lambda: len(got) == 1, 2.0)
    assert cv.time_to_ns(got[0].header.stamp) == 0 and got[0].effort[0] > 0.0
    assert ctl.answered == 1 and ctl.reference_held == 0
    # The same state again (a plant re-send): the same answer, no controller step.
    state_pub.publish(w.msg)
    assert graph.spin_until(lambda: len(got) == 2, 2.0)
    assert list(got[1].effort) == list(got[0].effort) and ctl.answered == 1


def test_lost_state_is_resent_and_the_run_continues(graph, P) -> None:
    """A command node that misses a state: the plant re-sends it after lockstep_resend_s."""
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="lockstep", max_duration_s=0.05, lockstep_resend_s=0.2)))
    node = graph.add(rclpy.create_node("one_node_for_both", context=graph.ctx))
    pubs = {j: node.create_publisher(JointState, f"/{j}/command", 10) for j in JOINTS}
    seen: list[int] = []

    def on_state(msg: JointState) -> None:
        stamp = cv.time_to_ns(msg.header.stamp)
        seen.append(stamp)
        if stamp == 20_000_000 and seen.count(stamp) == 1:
            return  # "lost": no answer to the first copy of t = 20 ms
        for j in JOINTS:
            pubs[j].publish(cv.CommandWriter(j).fill(stamp, 0.0))

    node.create_subscription(JointState, "/joint_states", on_state, 10)
    assert graph.spin_future(plant.done, 10.0)
    assert plant.k == 5 and plant.resends == 1
    assert graph.spin_until(lambda: seen[-1] == 50_000_000, 2.0)  # the final state
    assert seen.count(20_000_000) == 2 and len(seen) == 7


@pytest.mark.parametrize("kind, change", [
    ("gpc", {"model_inertia_kgm2": 1.45, "model_damping_Nms": 1.47, "model_stiffness_Nm": 20.8}),
    ("pid", {"kp": 250.0}),
])
def test_runtime_swap_is_bumpless(graph, P, SIM, kind, change) -> None:
    """A new controller set at run time continues from the old one's command: no jump."""
    from rclpy.parameter import Parameter

    from gpcleg_ros.core.leg import LegParams

    # With the feedforward on, a swap that mistook the total command for the controller's own
    # part would add the feedforward twice.
    ctl = {"feedforward_phi": LegParams().phi().tolist()} if kind == "gpc" else None
    # Sensor noise off: the command is smooth, so a bump would stand out.
    plant, ctls = build(graph, P, SIM, kind, duration_s=2.0, ctl=ctl, plant={"sensor_noise": False})
    hip = ctls[0]
    rec = graph.recorder({"/hip/command": JointState})
    assert graph.spin_until(lambda: plant.stamp_ns >= int(1.0e9), 60.0)
    result = hip.set_parameters_atomically([Parameter(k, value=v) for k, v in change.items()])
    assert result.successful, result.reason
    n_swap = len(rec.data["/hip/command"])
    assert graph.spin_future(plant.done, 60.0)
    u = np.array([m.effort[0] for m in rec.data["/hip/command"]])
    steps = np.abs(np.diff(u))
    before = np.max(steps[n_swap - 20:n_swap - 2])
    # The steps at the swap are of the size of those before it (a bump would be ~ the
    # feedforward or kp e, several times larger).
    assert np.max(steps[n_swap - 2:n_swap + 2]) < 2.5 * before, (steps[n_swap - 3:n_swap + 3], before)


@pytest.mark.parametrize("kind, change", [
    ("gpc", {"lambda": 1.0e-4}),     # the retune: -2.8 -> -61.8 N m before take_over
    ("gpc", {"ki": 300.0, "nu": 3}),
    ("pid", {"kp": 250.0, "kd": 6.0}),
])
def test_runtime_swap_is_bumpless_with_sensor_noise(graph, P, SIM, kind, change) -> None:
    """With sensor noise on (the default), the command step at a run-time swap is not larger
    than the p99 of the sample-to-sample command change in the same run."""
    from rclpy.parameter import Parameter
    plant, ctls = build(graph, P, SIM, kind, duration_s=3.0)
    hip = ctls[0]
    rec = graph.recorder({"/hip/command": JointState})
    assert graph.spin_until(lambda: plant.stamp_ns >= int(1.5e9), 60.0)
    result = hip.set_parameters_atomically([Parameter(k, value=v) for k, v in change.items()])
    assert result.successful, result.reason
    last_old = hip._last_stamp_ns      # the last state the old controller answered
    assert graph.spin_future(plant.done, 60.0)
    graph.spin_until(lambda: len(rec.data["/hip/command"]) >= plant.k, 2.0)
    stamps = np.array([cv.time_to_ns(m.header.stamp) for m in rec.data["/hip/command"]])
    u = np.array([m.effort[0] for m in rec.data["/hip/command"]])
    i = int(np.flatnonzero(stamps == last_old)[0])
    steps = np.abs(np.diff(u[stamps >= int(0.5e9)]))
    p99 = float(np.percentile(steps, 99))
    step = abs(u[i + 1] - u[i])
    assert step <= p99, (step, p99, u[i - 2:i + 3])
    # The retune did take effect, and a second set to the same values changes nothing.
    assert all(hip.parameter_values[k] == v for k, v in change.items())
    ctl_before = hip.controller
    assert hip.set_parameters_atomically(
        [Parameter(k, value=v) for k, v in change.items()]).successful
    assert hip.controller is ctl_before
