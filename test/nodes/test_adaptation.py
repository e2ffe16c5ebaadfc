"""Adaptation in the node graph (issue 11): model_adapter estimates from walking, the GPC
controllers swap guarded updates bumplessly, and bad or foreign updates change nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.adaptation import ModelUpdate
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.gpc import SisoModel
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.core.metrics import rmse_per_stride
from gpcleg_ros.experiment import gait_start
from gpcleg_ros.nodes.common import make_executor
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.nodes.model_adapter import ModelAdapterNode

CONFIG = Path(__file__).resolve().parents[2] / "config"
SIM_S = 7.7     # seven strides: the first estimate at 3.3 s, four strides after it


def _walk(adapt: bool) -> dict:
    """The shipped 1 kHz config on a leg with masses and inertias x 1.3, lockstep, the
    controllers on the config's (nominal) model; returns what the test reads."""
    base = LegParams()
    q0 = gait_start(CONFIG / "fast_1khz.yaml")
    args = ["--params-file", str(CONFIG / "fast_1khz.yaml"),
            "--params-file", str(CONFIG / "lockstep.yaml"),
            "-p", f"leg_plant:max_duration_s:={SIM_S}",
            "-p", f"leg_plant:initial_position_rad:=[{q0[0]!r},{q0[1]!r}]"]
    for k in ("m1_kg", "m2_kg", "I1_kgm2", "I2_kgm2"):
        args += ["-p", f"leg_plant:leg.{k}:={getattr(base, k) * 1.3!r}"]
    ctx = Context()
    rclpy.init(args=["test_adaptation", "--ros-args", *args], context=ctx)
    ex = make_executor("events", context=ctx)
    nodes = []
    seen: dict[str, list] = {"/joint_states": [], "/knee/command": [], "/hip/command": [],
                             "/knee/model_update": [], "/diagnostics": []}
    try:
        rec = rclpy.create_node("test_recorder", context=ctx)
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        qos = QoSProfile(depth=100000, reliability=ReliabilityPolicy.RELIABLE)
        types = {"/joint_states": JointState, "/knee/command": JointState,
                 "/hip/command": JointState, "/knee/model_update": Float64MultiArray,
                 "/diagnostics": DiagnosticArray}
        for topic, t in types.items():
            rec.create_subscription(t, topic, lambda m, tp=topic: seen[tp].append(m), qos)
        nodes.append(rec)
        on = [Parameter("adaptation.enabled", value=adapt)]
        plant = LegPlantNode(context=ctx)
        ctls = [GpcControllerNode(f"gpc_{j}", joint=j, context=ctx, parameter_overrides=on)
                for j in ("hip", "knee")]
        adapter = ModelAdapterNode(context=ctx, parameter_overrides=[
            Parameter("rate_hz", value=1000.0), Parameter("use_sim_time", value=True)])
        nodes += [plant, GaitReferenceNode(context=ctx), *ctls, adapter]
        lambda0 = [c.parameter_values["lambda"] for c in ctls]
        a0 = [c.parameter_values["model_inertia_kgm2"] for c in ctls]
        for n in nodes:
            ex.add_node(n)
        ex.spin_until_future_complete(plant.done, timeout_sec=120.0)
        assert plant.done.done(), "the run did not finish"
        ex.spin_once(timeout_sec=0.1)
        return {"seen": seen, "ctls": ctls, "adapter": adapter, "lambda0": lambda0, "a0": a0,
                "params": [c.parameter_values for c in ctls],
                "values": [c.adaptation.values() for c in ctls],
                "history": [list(c.adaptation.history) for c in ctls],
                "swap_step": [c.max_swap_step_Nm for c in ctls],
                "estimates": adapter.estimates}
    finally:
        ex.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _stamp(h) -> int:
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def _per_stride(run: dict) -> np.ndarray:
    js = run["seen"]["/joint_states"]
    t = np.array([_stamp(m.header) for m in js]) * 1e-9
    q = np.array([m.position[:2] for m in js])
    w = GaitReference().sample(t - t[0])[0]
    return rmse_per_stride(t - t[0], q, w, 1.1)


@pytest.fixture(scope="module")
def runs() -> dict:
    return {"adaptive": _walk(True), "fixed": _walk(False)}


def test_adaptive_controllers_swap_to_the_walking_model_and_track_better(runs) -> None:
    ad, fx = runs["adaptive"], runs["fixed"]
    # the adapter published; each controller heard every update and swapped at least once
    assert ad["estimates"] >= 3
    updates = [cv.read_model_update(m, "knee") for m in ad["seen"]["/knee/model_update"]]
    assert len(updates) == ad["estimates"]
    for j, (vals, hist, params) in enumerate(zip(ad["values"], ad["history"], ad["params"])):
        assert vals["model_updates"] == ad["estimates"]
        assert vals["model_swaps"] == len(hist) >= 1
        # the parameters tell the model in force; lambda rescaled with the inertia
        t, a, b, c, lam = hist[-1]
        assert (params["model_inertia_kgm2"], params["model_damping_Nms"],
                params["model_stiffness_Nm"]) == (a, b, c)
        assert lam == pytest.approx(ad["lambda0"][j] * (ad["a0"][j] / a) ** 2, rel=1e-12)
        assert params["lambda"] == lam
    # the knee's swapped model is the last update it took: the heavier shank
    knee_a = ad["history"][1][-1][1]
    assert knee_a == pytest.approx(next(u.model.inertia_kgm2 for u in updates
                                        if u.model.inertia_kgm2 == knee_a), rel=0)
    assert knee_a > 1.2 * ad["a0"][1]
    # the fixed run never swapped; its updates were heard and ignored
    assert all(v["model_swaps"] == 0 and v["model_updates_ignored"] == fx["estimates"]
               for v in fx["values"])
    assert fx["params"][1]["model_inertia_kgm2"] == fx["a0"][1]
    # tracking: the last two strides, adaptive against fixed, at the knee
    pa, pf = _per_stride(ad), _per_stride(fx)
    assert np.all(pa[-2:, 1] < 0.5 * pf[-2:, 1]), (pa, pf)
    # bumpless: what a swap added to a command step is below the run's p99 step
    for j, topic in enumerate(("/hip/command", "/knee/command")):
        u = np.array([m.effort[0] for m in ad["seen"][topic]])
        assert ad["swap_step"][j] < np.percentile(np.abs(np.diff(u)), 99)
    # every swap reached /diagnostics at once
    swaps = {st.name: cv.diagnostic_values(st).get("model_swaps")
             for m in ad["seen"]["/diagnostics"] for st in m.status if "gpc" in st.name}
    assert swaps["gpc_knee: gpc knee"] == str(len(ad["history"][1]))
    # and every estimate of the adapter, with its values and uncertainties
    est = [cv.diagnostic_values(st) for m in ad["seen"]["/diagnostics"] for st in m.status
           if st.name == "model_adapter: adaptation"]
    counts = [int(v["estimates"]) for v in est]
    assert set(range(1, ad["estimates"] + 1)) <= set(counts)
    assert "+-" in est[-1]["phi3_shank_inertia_kgm2"] and "knee model a b c" in est[-1]


def _graph_100hz(graph, P, SIM, **ctl):
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="lockstep", max_duration_s=30.0)))
    graph.add(GaitReferenceNode(context=graph.ctx, parameter_overrides=SIM()))
    knee = graph.add(GpcControllerNode("gpc_knee", joint="knee", context=graph.ctx,
                                       parameter_overrides=SIM(**ctl)))
    graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx,
                                parameter_overrides=SIM()))
    assert graph.spin_until(lambda: plant.k > 50, 20.0)
    return plant, knee


def _message(model: SisoModel, joint: str = "knee", **changes) -> Float64MultiArray:
    u = ModelUpdate(joint, model, 0.001 * np.abs(model.as_array()), LegParams().phi(),
                    0.001 * LegParams().phi(), 0, 1_000_000_000, 0.1, 1e4)
    msg = cv.model_update_message(u)
    for i, v in changes.items():
        msg.data[cv.MODEL_UPDATE_FIELDS.index(i)] = v
    return msg


def test_bad_and_foreign_model_updates_change_nothing_and_say_why(graph, P, SIM) -> None:
    plant, knee = _graph_100hz(graph, P, SIM, **{"adaptation.enabled": True,
                                                 "writer_pinning": "on"})
    ctl0 = knee.controller
    a0 = knee.parameter_values["model_inertia_kgm2"]
    m0 = knee.controller.design.model
    impostor = rclpy.create_node("not_the_adapter", context=graph.ctx)
    buggy = rclpy.create_node("model_adapter", context=graph.ctx)   # an allowed name
    graph.add(impostor)
    graph.add(buggy)
    qos = cv_qos()
    pub_i = impostor.create_publisher(Float64MultiArray, "/knee/model_update", qos)
    pub_b = buggy.create_publisher(Float64MultiArray, "/knee/model_update", qos)
    assert graph.spin_until(lambda: knee.count_publishers("/knee/model_update") == 2, 5.0)
    steps = plant.k
    # a foreign writer: refused before decoding, ERROR, counted by name
    pub_i.publish(_message(SisoModel(a0 * 1.2, m0.damping_Nms, m0.stiffness_Nm)))
    assert graph.spin_until(lambda: knee.adaptation.pin.stats.refused_total == 1, 5.0)
    assert "foreign writer 'not_the_adapter'" in knee._alarm_text
    bad = {
        "non-finite a_kgm2": _message(m0, a_kgm2=float("nan")),
        "not this joint's schema": _message(m0, joint="hip"),
        "not physical": _message(SisoModel(-1.0, m0.damping_Nms, m0.stiffness_Nm)),
        "implausible change": _message(SisoModel(a0 * 10, m0.damping_Nms, m0.stiffness_Nm)),
        "no change the data support": _message(m0),
    }
    for i, (reason, msg) in enumerate(bad.items()):
        pub_b.publish(msg)
        assert graph.spin_until(lambda i=i: knee.adaptation.refused == i + 1, 5.0), reason
        assert reason in knee.adaptation.last_refusal, knee.adaptation.last_refusal
        assert reason in knee.diagnostics_report().values["last_model_update_refusal"]
    assert knee.controller is ctl0 and knee.parameter_values["model_inertia_kgm2"] == a0
    assert knee.adaptation.swaps == 0
    # switched off at run time (no redesign), a good update is heard and ignored
    assert knee.set_parameters([Parameter("adaptation.enabled", value=False)])[0].successful
    assert knee.controller is ctl0
    good = _message(SisoModel(a0 * 1.2, m0.damping_Nms, m0.stiffness_Nm))
    pub_b.publish(good)
    assert graph.spin_until(lambda: knee.adaptation.ignored == 1, 5.0)
    assert knee.controller is ctl0
    # on again: the same update is taken, and the parameters say so
    assert knee.set_parameters([Parameter("adaptation.enabled", value=True)])[0].successful
    pub_b.publish(good)
    assert graph.spin_until(lambda: knee.adaptation.swaps == 1, 5.0)
    assert knee.controller is not ctl0
    assert knee.parameter_values["model_inertia_kgm2"] == pytest.approx(a0 * 1.2, rel=1e-12)
    assert knee.get_parameter("model_inertia_kgm2").value == pytest.approx(a0 * 1.2, rel=1e-12)
    # the leg kept walking throughout
    assert graph.spin_until(lambda: plant.k > steps + 50, 10.0)
    assert knee.last_error == ""


def cv_qos():
    from gpcleg_ros.nodes.common import MODEL_UPDATE_QOS
    return MODEL_UPDATE_QOS
