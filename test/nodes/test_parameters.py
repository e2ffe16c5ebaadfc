"""Parameters: start-up refusals name the parameter, the value and the rule; run-time
set_parameters refuses bad values with that reason and keeps the old value (and the old
controller); valid run-time changes build and swap in a new controller."""

from __future__ import annotations

import math

import pytest
import rclpy
from rclpy.parameter import Parameter

from gpcleg_ros import parameters as prm
from gpcleg_ros.core import model_io
from gpcleg_ros.core.gpc import SisoModel
from gpcleg_ros.nodes import common, composed, gpc_controller
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.nodes.pid_controller import PidControllerNode


# ---- helpers -------------------------------------------------------------------------------
def test_checks_convert_and_state_rules() -> None:
    assert prm.floating(gt=0.0)(3) == 3.0 and isinstance(prm.floating()(3), float)
    assert prm.integer(ge=1)(4.0) == 4
    assert prm.float_list(length=(0, 2))(None) == ()
    for check, bad, rule in [
        (prm.floating(gt=0.0), -1.0, "must be a finite number > 0"),
        (prm.floating(ge=0.0), math.nan, "must be a finite number >= 0"),
        (prm.floating(), True, "must be a finite number"),
        (prm.integer(ge=1), 2.5, "must be an integer >= 1"),
        (prm.choice(["a", "b"]), "c", "must be one of ['a', 'b']"),
        (prm.float_list(length=2), [1.0], "must be a list of 2 numbers, each a finite number "
                                          "(got 1)"),
        (prm.string_list(options=["hip"]), ["hip", "hip"], "unique"),
    ]:
        with pytest.raises(prm.Rule) as exc:
            check(bad)
        assert rule in str(exc.value)
    spec = prm.Spec("rate_hz", 100.0, "rate", prm.floating(gt=0.0), unit="Hz")
    with pytest.raises(prm.ParameterError,
                       match=r"parameter 'rate_hz' = -5 is invalid: must be a finite number > 0"):
        spec.validate(-5)
    d = spec.descriptor()
    assert not d.dynamic_typing and "[Hz]" in d.description and d.additional_constraints
    assert d.type == Parameter.Type.DOUBLE.value
    # "> 0" is the range from the next double above 0 (exact for doubles) to +inf
    assert d.floating_point_range[0].from_value == math.nextafter(0.0, 1.0)
    assert d.floating_point_range[0].to_value == math.inf


# ---- start-up ------------------------------------------------------------------------------
@pytest.mark.parametrize("cls, overrides, pattern", [
    (GpcControllerNode, dict(**{"lambda": -1.0}), r"'lambda' = -1.0 is invalid: must be a "
                                                  r"finite number >= 0"),
    (GpcControllerNode, dict(n1=5, n2=3), r"'n2' = 3 is invalid: must be >= n1 = 5"),
    (GpcControllerNode, dict(nu=30), r"'nu' = 30 is invalid: must be <= n2 = 22"),
    (GpcControllerNode, dict(rate_hz=0.0), r"'rate_hz' = 0.0 is invalid: must be a finite "
                                           r"number > 0"),
    (GpcControllerNode, dict(rate_hz=-100.0), r"'rate_hz' = -100.0"),
    (GpcControllerNode, dict(joint="ankle"), r"'joint' = 'ankle' is invalid: must be one of "
                                             r"\['hip', 'knee'\]"),
    (GpcControllerNode, dict(model_inertia_kgm2=math.nan), r"'model_inertia_kgm2' = nan"),
    (GpcControllerNode, dict(model_inertia_kgm2=-0.1), r"'model_inertia_kgm2' = -0.1 is "
                                                       r"invalid: must be a finite number > 0"),
    (GpcControllerNode, dict(feedforward_phi=[1.0, 2.0]), r"'feedforward_phi' = \[1.0, 2.0\] is "
                                                          r"invalid: must be a list of 0 or 9"),
    (GpcControllerNode, dict(t_filter=[1.5]), r"'t_filter' = \[1.5\] is invalid"),
    (GpcControllerNode, dict(u_min_Nm=10.0, u_max_Nm=5.0), r"'u_min_Nm' = 10.0 is invalid: "
                                                           r"must be < u_max_Nm = 5.0"),
    (GpcControllerNode, dict(command_mode="current"), r"'command_mode' = 'current'"),
    (PidControllerNode, dict(n_filter=300.0), r"'n_filter' = 300.0 is invalid: n_filter / "
                                              r"rate_hz = 3 must be < 2"),
    (PidControllerNode, dict(kp=-1.0), r"'kp' = -1.0 is invalid"),
    (LegPlantNode, dict(timing_mode="fast"), r"'timing_mode' = 'fast' is invalid: must be one "
                                             r"of \['realtime', 'lockstep', 'paced'\]"),
    (LegPlantNode, dict(rate_hz=0.0), r"'rate_hz' = 0.0 is invalid"),
    (LegPlantNode, dict(rate_hz=300.0), r"'rate_hz' = 300.0 is invalid: 1/rate_hz must be a "
                                        r"whole number of ns"),
    (LegPlantNode, dict(rate_hz=800.0), r"'rate_hz/substep_s' = \[800.0, 0.0005\] is invalid: "
                                        r"dt_s = .* must be an integer multiple"),
    (LegPlantNode, {"leg.m1_kg": -6.0}, r"'leg.m1_kg' = -6.0 is invalid: must be a finite "
                                        r"number > 0"),
    (LegPlantNode, {"hip_motor.gear_ratio": 0.0}, r"'hip_motor.gear_ratio' = 0.0"),
    (LegPlantNode, dict(initial_position_rad=[3.0, 0.0]), r"'initial_position_rad' = "
                                                          r"\[3.0, 0.0\] is invalid: .*joint "
                                                          r"limits"),
    (LegPlantNode, dict(command_joints=["hip", "ankle"]), r"'command_joints'"),
    (LegPlantNode, dict(watchdog_periods=0), r"'watchdog_periods' = 0 is invalid: must be an "
                                             r"integer >= 1"),
    # safety bounds (MAX_WATCHDOG_S, MAX_RECOVERY_S, COMMAND_RANGE_MARGIN, the motor's peak)
    (LegPlantNode, dict(watchdog_periods=100000), r"'watchdog_periods' = 100000 is invalid: "
                                                  r"watchdog_periods / rate_hz = 100000 / 100 Hz"
                                                  r" = 1000 s must be <= 0.25 s \(at most 25 "
                                                  r"periods at this rate\)"),
    (LegPlantNode, dict(watchdog_periods=26), r"'watchdog_periods' = 26 .* must be <= 0.25 s"),
    (LegPlantNode, dict(rate_hz=1000.0, watchdog_periods=251), r"'watchdog_periods' = 251 .*"
                                                                r"at most 250 periods"),
    (LegPlantNode, dict(recovery_periods=100000), r"'recovery_periods' = 100000 is invalid: "
                                                  r"recovery_periods / rate_hz = .* must be <= "
                                                  r"0.5 s"),
    (LegPlantNode, dict(max_abs_command=[1e308, 1.0]), r"'max_abs_command' = \[1e\+308, 1.0\] "
                                                       r"is invalid: element 0 \(hip\) = "
                                                       r"1e\+308 must be <= 1.5 x the hip "
                                                       r"drive's range = 111.2 N m \(peak torque "
                                                       r"r Kt I_max = 74.16 N m\)"),
    (LegPlantNode, dict(max_abs_command=[100.0, 24.8]), r"element 1 \(knee\) = 24.8 must be "
                                                        r"<= 1.5 x the knee drive's range = 24.72"),
    (LegPlantNode, dict(command_mode="voltage", max_abs_command=[52.0, 10.0]),
     r"element 0 \(hip\) = 52 must be <= 1.5 x the hip drive's range = 51.3 V \(voltage limit "
     r"= 34.2 V\)"),
    (LegPlantNode, dict(max_abs_command=[math.inf, 1.0]), r"'max_abs_command' = \[inf, 1.0\] is "
                                                          r"invalid: .*finite"),
    (GpcControllerNode, dict(u_max_Nm=math.inf), r"'u_max_Nm' = inf is invalid: must be a "
                                                 r"finite number"),
    (GpcControllerNode, dict(u_min_Nm=-math.inf), r"'u_min_Nm' = -inf is invalid"),
    (GpcControllerNode, dict(u_max_Nm=1e6), r"'u_max_Nm' = 1000000.0 is invalid: must be within "
                                            r"\+-74.16 N m, the peak joint torque of hip_motor"),
    (PidControllerNode, dict(u_min_Nm=-80.0), r"'u_min_Nm' = -80.0 is invalid: must be within "
                                              r"\+-74.16 N m"),
    (PidControllerNode, {"hip_motor.current_limit_A": 10.0, "u_max_Nm": 74.16},
     r"'u_max_Nm' = 74.16 is invalid: must be within \+-30.9 N m"),
    (GaitReferenceNode, dict(subject="nobody"), r"'subject' = 'nobody' is invalid: .*not in "
                                                r"the shipped data set"),
    (GaitReferenceNode, dict(point_spacing_s=-0.02), r"'point_spacing_s' = -0.02"),
])
def test_invalid_startup_parameter_is_refused(ros_context, P, cls, overrides, pattern) -> None:
    args = []
    if cls in (GpcControllerNode, PidControllerNode) and "joint" not in overrides:
        args = [f"{cls.kind}_hip"]  # a controller has no default joint: its name gives it
    with pytest.raises(prm.ParameterError, match=pattern):
        cls(*args, context=ros_context, parameter_overrides=P(**overrides))


def test_non_finite_model_file_is_refused(ros_context, tmp_path) -> None:
    good = model_io.write_model_file(tmp_path / "model.yaml",
                                     {"hip": SisoModel(1.1, 1.8, 20.9)})
    node = GpcControllerNode("gpc_hip", context=ros_context,
                             cli_args=["--ros-args", "--params-file", str(good)])
    assert node.controller.design.model == SisoModel(1.1, 1.8, 20.9)
    node.destroy_node()
    bad = tmp_path / "bad.yaml"
    bad.write_text(good.read_text().replace("1.1", ".nan"))
    with pytest.raises(prm.ParameterError, match=r"'model_inertia_kgm2' = nan is invalid"):
        GpcControllerNode("gpc_hip", context=ros_context,
                          cli_args=["--ros-args", "--params-file", str(bad)])


def test_main_exits_2_and_names_the_parameter(capsys) -> None:
    rc = gpc_controller.main(["gpc_controller", "--ros-args", "-r", "__node:=gpc_hip",
                              "-p", "lambda:=-1.0"])
    assert rc == 2
    assert "parameter 'lambda' = -1.0 is invalid" in capsys.readouterr().err


def test_composed_refuses_unknown_node(capsys) -> None:
    assert composed.main(["composed", "--nodes", "leg_plant,ankle"]) == 2
    assert "unknown node 'ankle'" in capsys.readouterr().err


def test_realtime_priority_failure_is_clear(monkeypatch) -> None:
    def refuse(*_a):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(common.os, "sched_setscheduler", refuse)
    with pytest.raises(common.RealtimePriorityError,
                       match=r"SCHED_FIFO priority 50 refused: \[Errno 1\] Operation not "
                             r"permitted.*CAP_SYS_NICE"):
        common.set_realtime_priority(50)
    with pytest.raises(common.RealtimePriorityError, match=r"--rt-priority 150: must be in 1..99"):
        common.set_realtime_priority(150)


# ---- run time ------------------------------------------------------------------------------
def test_runtime_refusal_keeps_the_old_value_and_controller(ros_context) -> None:
    node = GpcControllerNode("gpc_knee", joint="knee", context=ros_context)
    old = node.controller
    for param, pattern in [
        (Parameter("lambda", value=-1.0), "parameter 'lambda' = -1.0 is invalid"),
        (Parameter("n2", value=0), "parameter 'n2' = 0 is invalid: must be an integer >= 1"),
        (Parameter("nu", value=40), "parameter 'nu' = 40 is invalid: must be <= n2 = 17"),
        (Parameter("model_inertia_kgm2", value=math.inf), "'model_inertia_kgm2' = inf"),
        (Parameter("ki", value="high"), "parameter 'ki' = 'high' is invalid"),
        (Parameter("rate_hz", value=1000.0), "read-only"),
        (Parameter("use_sim_time", value=True), "cannot change at run time"),
    ]:
        res = node.set_parameters([param])[0]
        assert not res.successful and pattern in res.reason, res.reason
        assert node.controller is old
    assert node.get_parameter("lambda").value == pytest.approx(1.41e-3)
    assert node.get_parameter("nu").value == 2
    assert node.parameter_values["model_inertia_kgm2"] == pytest.approx(0.0613)
    assert node._updater.refusals == 7  # the read-only one too (rclpy no longer refuses it first)
    values = {kv.key: kv.value for kv in node.diagnostics_status().values}
    assert "cannot change at run time" in values["last_parameter_refusal"]

    # A valid model, set atomically, is designed first, then swapped in.
    res = node.set_parameters_atomically([Parameter("model_inertia_kgm2", value=0.108),
                                          Parameter("model_damping_Nms", value=0.4),
                                          Parameter("n2", value=15)])
    assert res.successful, res.reason
    assert node.controller is not old
    assert node.controller.design.model == SisoModel(0.108, 0.4, 1.6677)
    assert node.controller.preview_samples == 15
    node.destroy_node()


def test_runtime_plant_watchdog_change(ros_context) -> None:
    node = LegPlantNode(context=ros_context)
    assert not node.set_parameters([Parameter("watchdog_periods", value=-3)])[0].successful
    assert node._watchdog_periods == 10
    assert node.set_parameters([Parameter("watchdog_periods", value=25)])[0].successful
    assert node._watchdog_periods == 25
    res = node.set_parameters([Parameter("max_abs_command", value=[1.0])])[0]
    assert not res.successful and "'max_abs_command' = [1.0]" in res.reason
    node.destroy_node()


def test_safety_bounds_at_their_limits_are_accepted(ros_context, P) -> None:
    # the shipped configs' values and the bounds themselves
    for over, watchdog in [(dict(watchdog_periods=25, recovery_periods=50), 25),
                           (dict(rate_hz=1000.0, watchdog_periods=250, recovery_periods=500,
                                 max_abs_command=[111.24, 24.72]), 250)]:
        node = LegPlantNode(context=ros_context, parameter_overrides=P(**over))
        assert node._watchdog_periods == watchdog
        node.destroy_node()
    node = GpcControllerNode("gpc_knee", context=ros_context,
                             parameter_overrides=P(u_min_Nm=-16.48, u_max_Nm=16.48))
    assert (node.common.u_min_Nm, node.common.u_max_Nm) == (-16.48, 16.48)
    node.destroy_node()


def test_torque_limits_default_to_the_configured_motor(ros_context, P) -> None:
    # knee: r Kt I_max = 50 x 0.0206 x 12 = 12.36 N m
    node = PidControllerNode("pid_knee", context=ros_context,
                             parameter_overrides=P(**{"knee_motor.current_limit_A": 12.0}))
    assert (node.common.u_min_Nm, node.common.u_max_Nm) == (-12.36, 12.36)
    res = node.set_parameters([Parameter("u_max_Nm", value=16.48)])[0]
    assert not res.successful and "'u_max_Nm' = 16.48 is invalid: must be within +-12.36 N m" \
        in res.reason
    node.destroy_node()


def test_runtime_safety_bound_refusals_keep_the_old_value(ros_context) -> None:
    plant = LegPlantNode(context=ros_context)
    old_limits = plant._max_abs
    for param, pattern in [
        (Parameter("watchdog_periods", value=100000), "watchdog_periods / rate_hz = 100000 / "
                                                      "100 Hz = 1000 s must be <= 0.25 s"),
        (Parameter("watchdog_periods", value=26), "must be <= 0.25 s"),
        (Parameter("recovery_periods", value=100000), "recovery_periods / rate_hz = 100000 / "
                                                      "100 Hz = 1000 s must be <= 0.5 s"),
        (Parameter("max_abs_command", value=[1e308, 1.0]), "element 0 (hip) = 1e+308 must be "
                                                           "<= 1.5 x the hip drive's range"),
    ]:
        res = plant.set_parameters([param])[0]
        assert not res.successful and pattern in res.reason, res.reason
    assert plant._watchdog_periods == 10 and plant._recovery_periods == 3
    assert plant._max_abs == old_limits
    assert plant.get_parameter("watchdog_periods").value == 10
    assert plant.get_parameter("recovery_periods").value == 3
    assert list(plant.get_parameter("max_abs_command").value or []) == []
    plant.destroy_node()

    ctl = GpcControllerNode("gpc_hip", context=ros_context)
    old = ctl.controller
    for param, pattern in [
        (Parameter("u_max_Nm", value=math.inf), "'u_max_Nm' = inf is invalid: must be a finite "
                                                "number"),
        (Parameter("u_max_Nm", value=1e6), "'u_max_Nm' = 1000000.0 is invalid: must be within "
                                           "+-74.16 N m"),
        (Parameter("u_min_Nm", value=-1e6), "'u_min_Nm' = -1000000.0 is invalid"),
    ]:
        res = ctl.set_parameters([param])[0]
        assert not res.successful and pattern in res.reason, res.reason
        assert ctl.controller is old
    assert ctl.get_parameter("u_max_Nm").value == 74.16
    assert ctl.common.u_max_Nm == 74.16 and ctl.parameter_values["u_min_Nm"] == -74.16
    ctl.destroy_node()


def test_set_to_the_value_in_force_changes_nothing(ros_context) -> None:
    node = GpcControllerNode("gpc_knee", context=ros_context)
    old = node.controller
    # the same values (an int for a float converts to the same value): no rebuild
    res = node.set_parameters_atomically([Parameter("lambda", value=1.41e-3),
                                          Parameter("n2", value=17),
                                          Parameter("ki", value=500)])
    assert res.successful and node.controller is old
    assert node.set_parameters([Parameter("u_max_Nm", value=16.48)])[0].successful
    assert node.controller is old
    # one changed value among same ones: one rebuild, with only that name changed
    seen = []
    node.on_controller_replaced = lambda values: seen.append(values["ki"])
    res = node.set_parameters_atomically([Parameter("lambda", value=1.41e-3),
                                          Parameter("ki", value=400.0)])
    assert res.successful and node.controller is not old and seen == [400.0]
    node.destroy_node()

    plant = LegPlantNode(context=ros_context)
    calls = []
    apply = plant._updater._apply
    plant._updater._apply = lambda values, changed: (calls.append(changed), apply(values, changed))
    assert plant.set_parameters([Parameter("watchdog_periods", value=10)])[0].successful
    assert calls == []
    assert plant.set_parameters([Parameter("watchdog_periods", value=12)])[0].successful
    assert calls == [frozenset({"watchdog_periods"})] and plant._watchdog_periods == 12
    plant.destroy_node()


def test_int_for_float_and_yaml_empty_list_are_accepted(ros_context, tmp_path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("gpc_hip:\n  ros__parameters:\n    rate_hz: 100\n    t_filter: []\n"
                 "    model_inertia_kgm2: 1\n")
    node = GpcControllerNode("gpc_hip", context=ros_context,
                             cli_args=["--ros-args", "--params-file", str(f)])
    assert node.common.rate_hz == 100.0 and node.controller.design.params.t_filter == ()
    assert node.controller.design.model.inertia_kgm2 == 1.0
    node.destroy_node()


def test_default_context_untouched() -> None:
    # Tests above that call main() use the default context; it must be shut down again.
    assert not rclpy.ok()
