"""The identifier node: on the running plant (lockstep), from a bag, pushing to controllers,
and refusing bad data without writing or changing anything."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

from gpcleg_ros import bagio
from gpcleg_ros.core.excitation import DEFAULT_PLAN
from gpcleg_ros.core.gpc import PAPER_GPC
from gpcleg_ros.core.identification import identify_from_arrays
from gpcleg_ros.core.leg import JOINTS, LegParams
from gpcleg_ros.core.model_io import read_model_file
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.identifier import IdentifierNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode


def _controller(graph, P, joint: str) -> GpcControllerNode:
    # On topics of its own: it must not answer the plant while the identifier drives it.
    return graph.add(GpcControllerNode(f"gpc_{joint}", joint=joint, context=graph.ctx,
                                       parameter_overrides=P(state_topic=f"/idle/{joint}/states",
                                                             command_topic=f"/idle/{joint}/command")))


def _experiment(graph, P, SIM, tmp_path: Path, **ident_params) -> IdentifierNode:
    graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(timing_mode="lockstep")))
    ident = graph.add(IdentifierNode(context=graph.ctx, parameter_overrides=SIM(
        output=str(tmp_path / "model.yaml"), shutdown_when_done=False, **ident_params)))
    assert graph.spin_future(ident.done, timeout_s=120.0), "identification did not finish"
    return ident


def test_experiment_model_matches_core_and_is_pushed(graph, P, SIM, tmp_path) -> None:
    ctl = {j: _controller(graph, P, j) for j in JOINTS}
    diags = graph.recorder({"/diagnostics": DiagnosticArray})
    ident = _experiment(graph, P, SIM, tmp_path, push_to=["gpc_hip", "gpc_knee"])
    assert ident.done.result() is True, ident.error
    # The model file is what the core computes from the very samples the node exchanged.
    t_ns, q, eff, u = ident.record
    assert len(t_ns) == round(DEFAULT_PLAN.duration_s * 100)
    s1, models = identify_from_arrays((t_ns - t_ns[0]) * 1e-9, q, eff, u, plan=DEFAULT_PLAN)
    file_models, phi = read_model_file(tmp_path / "model.yaml")
    np.testing.assert_array_equal(phi, s1.phi)
    for m in models:
        assert file_models[m.joint].as_array().tolist() == m.as_array().tolist()
    # ... and close to the truth with the default sensor noise (issue 2: within 5 %).
    np.testing.assert_allclose(phi, LegParams().phi(), rtol=0.05)
    # Pushed to the running controllers, atomically, and in force there.
    assert graph.spin_until(lambda: ident.pushed == {"gpc_hip": True, "gpc_knee": True}, 10.0)
    for j, node in ctl.items():
        assert node.get_parameter("model_inertia_kgm2").value == file_models[j].inertia_kgm2
        assert list(node.get_parameter("feedforward_phi").value) == phi.tolist()
        assert node.controller.design.model == file_models[j]
    graph.spin_for(0.2)
    texts = [s.message for m in diags.data["/diagnostics"] for s in m.status if "identifier" in s.name]
    assert any("model written" in t for t in texts)


def test_refused_identification_writes_nothing_and_changes_no_controller(graph, P, SIM, tmp_path) -> None:
    ctl = _controller(graph, P, "hip")
    before = ctl.get_parameter("model_inertia_kgm2").value
    diags = graph.recorder({"/diagnostics": DiagnosticArray})
    # 3 s of data: too short for the single-joint segments stage 2 needs.
    ident = _experiment(graph, P, SIM, tmp_path, duration_s=3.0, push_to=["gpc_hip"])
    assert ident.done.result() is False
    assert "identification refused" in ident.error
    assert not (tmp_path / "model.yaml").exists()
    assert ident.pushed == {}
    assert ctl.get_parameter("model_inertia_kgm2").value == before == PAPER_GPC["hip"][0].inertia_kgm2
    graph.spin_for(0.2)
    errors = [s for m in diags.data["/diagnostics"] for s in m.status
              if "identifier" in s.name and s.level == s.ERROR]
    assert errors and "refused" in errors[-1].message, [
        (s.name, s.level, s.message) for m in diags.data["/diagnostics"] for s in m.status]


def test_identify_from_bag_equals_identify_from_arrays(graph, P, SIM, tmp_path) -> None:
    ident = _experiment(graph, P, SIM, tmp_path / "live")
    assert ident.done.result() is True, ident.error
    t_ns, q, eff, u = ident.record
    records = []
    for k in range(len(t_ns)):
        t = int(t_ns[k])
        records.append(("/joint_states", t, bagio.make_joint_state(t, JOINTS, q[k], np.zeros(2), eff[k])))
        for j, joint in enumerate(JOINTS):
            records.append((f"/{joint}/command", t, bagio.make_joint_state(t, [joint], effort=[u[k, j]])))
    bagio.write_bag(tmp_path / "exp_bag", records)
    from_bag = graph.add(IdentifierNode("identifier_bag", context=graph.ctx, parameter_overrides=P(
        mode="bag", bag_path=str(tmp_path / "exp_bag"), output=str(tmp_path / "bag_model.yaml"),
        shutdown_when_done=False)))
    assert graph.spin_future(from_bag.done, timeout_s=60.0)
    assert from_bag.done.result() is True, from_bag.error
    live_models, live_phi = read_model_file(tmp_path / "live" / "model.yaml")
    bag_models, bag_phi = read_model_file(tmp_path / "bag_model.yaml")
    np.testing.assert_allclose(bag_phi, live_phi, rtol=1e-12)
    for j in JOINTS:
        np.testing.assert_allclose(bag_models[j].as_array(), live_models[j].as_array(), rtol=1e-12)


def test_bag_mode_without_a_bag_is_refused(graph, P) -> None:
    from gpcleg_ros.parameters import ParameterError

    with pytest.raises(ParameterError, match="bag_path"):
        IdentifierNode(context=graph.ctx, parameter_overrides=P(mode="bag"))


def test_the_excitation_reference_is_the_plan_on_and_off_the_sample_grid(graph, SIM,
                                                                          tmp_path) -> None:
    """The identifier takes the plan's reference from its precomputed sample grid when a stamp
    lies on it (lockstep, paced) and evaluates the plan where it does not (a realtime stamp
    between samples, or past the plan's end): the plan's value either way."""
    ident = graph.add(IdentifierNode(context=graph.ctx, parameter_overrides=SIM(
        output=str(tmp_path / "model.yaml"), shutdown_when_done=False,
        duration_s=DEFAULT_PLAN.duration_s + 5.0)))
    rate = ident.config.rate_hz
    for t in (0.0, 1.0 / rate, 0.5, 20.0 + 3.0 / rate, 21.0, DEFAULT_PLAN.duration_s,
              0.0123, 0.5 + 0.37 / rate, 33.3333, DEFAULT_PLAN.duration_s + 2.0):
        want = DEFAULT_PLAN.reference(t)[0][0]
        np.testing.assert_allclose(ident._plan_reference(t), want, rtol=0, atol=1e-12)


def test_a_realtime_bag_with_lost_samples_identifies_within_5_percent(graph, P, tmp_path) -> None:
    """Issue 11: a bag of a real-time run (12 % of the states lost in stalls, the plant holding
    the command meanwhile, one stall of 0.3 s) is identified, not refused: every phi and
    stage-2 coefficient within 5 % of the same experiment without losses; the stretch it
    cannot use is named on /diagnostics (WARN) and in the model file."""
    from gpcleg_ros.core.excitation import run_excitation
    from gpcleg_ros.core.plant import LegPlant
    from gpcleg_ros.core.sensors import SensorParams
    from gpcleg_ros.testing.stalls import stall_mask

    dt = 0.01
    full = run_excitation(LegPlant(sensors=SensorParams(), dt_s=dt, seed=11))
    s1, models = identify_from_arrays(full.t_s, full.q_meas_rad, full.effort_meas_Nm,
                                      full.command_Nm, plan=DEFAULT_PLAN)
    rt = run_excitation(LegPlant(sensors=SensorParams(), dt_s=dt, seed=11),
                        lost=stall_mask(full.t_s.size, dt, 3, ((20.0, 0.3),)))
    t0 = 1_700_000_000_000_000_000
    records = []
    for k in range(rt.t_s.size):
        t = t0 + round(rt.t_s[k] * 1e9)
        records.append(("/joint_states", t, bagio.make_joint_state(
            t, JOINTS, rt.q_meas_rad[k], np.zeros(2), rt.effort_meas_Nm[k])))
        for j, joint in enumerate(JOINTS):
            records.append((f"/{joint}/command", t,
                            bagio.make_joint_state(t, [joint], effort=[rt.command_Nm[k, j]])))
    bagio.write_bag(tmp_path / "rt_bag", records)
    diags = graph.recorder({"/diagnostics": DiagnosticArray})
    node = graph.add(IdentifierNode("identifier_rt", context=graph.ctx, parameter_overrides=P(
        mode="bag", bag_path=str(tmp_path / "rt_bag"), output=str(tmp_path / "rt_model.yaml"),
        shutdown_when_done=False)))
    assert graph.spin_future(node.done, timeout_s=60.0)
    assert node.done.result() is True, node.error
    models_rt, phi_rt = read_model_file(tmp_path / "rt_model.yaml")
    np.testing.assert_allclose(phi_rt, s1.phi, rtol=0.05)
    for m in models:
        np.testing.assert_allclose(models_rt[m.joint].as_array(), m.as_array(), rtol=0.05)
    assert node.filled["stage 1"] > 100 and len(node.skipped) == 1
    assert "segment 20.300-20.990 s" in node.skipped[0]
    assert "real-time record: lost samples filled" in (tmp_path / "rt_model.yaml").read_text()
    graph.spin_for(0.3)
    warn = [s for m in diags.data["/diagnostics"] for s in m.status
            if "identifier_rt" in s.name and s.level == DiagnosticStatus.WARN]
    assert warn and "segment(s) of the record skipped" in warn[-1].message
    assert any(kv.key == "skipped segment 1" and "20.300" in kv.value for kv in warn[-1].values)


def test_listening_to_the_controllers_walk_identifies_both_stages(graph, P, SIM,
                                                                   tmp_path) -> None:
    """Issue 11, closed-loop identification: the identifier listens while the GPC+I tracks the
    gait (lockstep, 100 Hz, 12 s), writes no command (it is no writer of the command topics),
    and identifies stage 1 within 5 % of the leg, each joint's rotor within 5 % of the
    motors' datasheet values reflected through the gear, and the stage-2 models that follow."""
    from gpcleg_ros.core.actuator import DEFAULT_MOTORS
    from gpcleg_ros.nodes.gait_reference import GaitReferenceNode

    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="lockstep", max_duration_s=13.0)))
    graph.add(GaitReferenceNode(context=graph.ctx, parameter_overrides=SIM()))
    for j in JOINTS:
        graph.add(GpcControllerNode(f"gpc_{j}", joint=j, context=graph.ctx,
                                    parameter_overrides=SIM()))
    ident = graph.add(IdentifierNode(context=graph.ctx, parameter_overrides=SIM(
        mode="listen", duration_s=12.0, output=str(tmp_path / "walk.yaml"),
        shutdown_when_done=False)))
    assert ident.get_publishers_info_by_topic("/hip/command") and all(
        i.node_name != "identifier" for i in ident.get_publishers_info_by_topic("/hip/command"))
    assert graph.spin_future(ident.done, timeout_s=120.0), "listening did not finish"
    assert ident.done.result() is True, ident.error
    models, phi = read_model_file(tmp_path / "walk.yaml")
    np.testing.assert_allclose(phi, LegParams().phi(), rtol=0.05)
    for r, m in zip(ident.rotors, DEFAULT_MOTORS):
        assert r.inertia_kgm2 == pytest.approx(m.reflected_inertia_kgm2, rel=0.05)
        assert r.damping_Nms == pytest.approx(m.reflected_damping_Nms, rel=0.1)
    p = phi
    assert models["hip"].inertia_kgm2 == pytest.approx(
        p[0] + 2 * p[1] + ident.rotors[0].inertia_kgm2, rel=1e-9)
    assert models["knee"].stiffness_Nm == pytest.approx(p[4], rel=1e-9)
    assert "walking (closed loop)" in (tmp_path / "walk.yaml").read_text()
    assert plant.running or plant.done.done()
