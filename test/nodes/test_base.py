"""Typed parameters the ROS way (nodes/base.py, parameters.py), through the real parameter
services, as ros2cli uses them: ``ros2 param describe / set / dump / load`` are these
service calls (ros2cli is not needed: its verbs are thin wrappers over rclpy's
AsyncParameterClient and the same YAML handling, reproduced here where it matters)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from rclpy.parameter import (Parameter, get_parameter_value, parameter_dict_from_yaml_file,
                             parameter_value_to_python)
from rclpy.parameter_client import AsyncParameterClient

from gpcleg_ros import parameters as prm
from gpcleg_ros.nodes.bag_recorder import BagRecorderNode
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.identifier import IdentifierNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.nodes.pid_controller import PidControllerNode

CONFIG = Path(__file__).resolve().parents[2] / "config"
TIMEOUT_S = 10.0


class Client:
    """ros2cli's side of the parameter services of one node."""

    def __init__(self, graph: Any, target: str) -> None:
        self.graph = graph
        self.node = graph.add(Node("param_cli", context=graph.ctx))
        self.client = AsyncParameterClient(self.node, target)
        assert self._wait(lambda: self.client.services_are_ready())

    def _wait(self, predicate: Any) -> bool:
        return self.graph.spin_until(predicate, TIMEOUT_S)

    def call(self, future: Any) -> Any:
        assert self.graph.spin_future(future, TIMEOUT_S), "no answer from the parameter service"
        return future.result()

    def set_text(self, name: str, text: str) -> Any:
        """``ros2 param set <node> name text``: ros2cli types the text with YAML 1.1."""
        msg = Parameter(name).to_parameter_msg()
        msg.value = get_parameter_value(text)
        return self.call(self.client.set_parameters([msg])).results[0]

    def dump(self) -> dict[str, Any]:
        """``ros2 param dump``: every name, its value as Python, keyed by the node's name."""
        names = list(self.call(self.client.list_parameters()).result.names)
        values = self.call(self.client.get_parameters(names)).values
        return {n: parameter_value_to_python(v) for n, v in zip(names, values)}

    def types(self, names: list[str]) -> list[int]:
        return list(self.call(self.client.get_parameter_types(names)).types)


def dump_file(tmp_path: Path, fqn: str, values: dict[str, Any]) -> Path:
    """The file ``ros2 param dump`` writes (yaml.dump of {fqn: {ros__parameters: ...}})."""
    path = tmp_path / f"{fqn.strip('/')}.yaml"
    path.write_text(yaml.dump({fqn: {"ros__parameters": values}}, default_flow_style=False))
    return path


def same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) or type(a).__name__ == "array":
        return list(a) == list(b)
    return type(a) is type(b) and a == b


def test_describe_shows_type_unit_range_and_rule(graph) -> None:
    graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx))
    cli = Client(graph, "gpc_hip")
    names = ["lambda", "n2", "rate_hz", "t_filter", "feedforward_phi", "model_inertia_kgm2"]
    d = {x.name: x for x in cli.call(cli.client.describe_parameters(names)).descriptors}
    assert d["lambda"].type == ParameterType.PARAMETER_DOUBLE and not d["lambda"].dynamic_typing
    assert (d["lambda"].floating_point_range[0].from_value,
            d["lambda"].floating_point_range[0].to_value) == (0.0, math.inf)
    assert d["lambda"].additional_constraints == "must be a finite number >= 0"
    assert d["n2"].type == ParameterType.PARAMETER_INTEGER
    assert d["n2"].integer_range[0].from_value == 1
    assert d["rate_hz"].read_only and "[Hz]" in d["rate_hz"].description
    # "> 0": the range starts at the next double above 0, which is exact for doubles
    assert d["model_inertia_kgm2"].floating_point_range[0].from_value == math.nextafter(0, 1)
    assert "[kg m^2]" in d["model_inertia_kgm2"].description or \
        "kg" in d["model_inertia_kgm2"].description
    # empty lists keep their type (they read back as "not set" when dynamically typed)
    assert d["feedforward_phi"].type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert cli.types(["feedforward_phi", "t_filter"]) == [
        ParameterType.PARAMETER_DOUBLE_ARRAY] * 2


def test_sets_as_ros2cli_types_them(graph) -> None:
    node = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx))
    cli = Client(graph, "gpc_hip")
    old = node.controller
    # "1e-4" is text to YAML 1.1: taken as the number, with a note naming the text and the
    # spelling that YAML reads as a number (rclpy's own load sends such text: see below)
    res = cli.set_text("lambda", "1e-4")
    assert res.successful, res.reason
    assert node.get_parameter("lambda").type_ == Parameter.Type.DOUBLE
    assert node.get_parameter("lambda").value == 1.0e-4 and node.controller is not old
    assert "the text '1e-4' was taken as the number 0.0001" in res.reason
    assert "write 1.0e-4" in res.reason
    res = cli.set_text("lambda", "2.0e-4")
    assert res.successful and res.reason == "" and node.get_parameter("lambda").value == 2.0e-4
    # an integer for a double is that double; the type stays double
    assert cli.set_text("lambda", "0").successful
    assert node.get_parameter("lambda").type_ == Parameter.Type.DOUBLE
    assert node.get_parameter("lambda").value == 0.0
    # "[]" (ros2cli: an empty boolean array) for a double array keeps the double array
    assert cli.set_text("feedforward_phi", "[]").successful
    assert cli.types(["feedforward_phi"]) == [ParameterType.PARAMETER_DOUBLE_ARRAY]
    # integers in a double array are doubles
    res = cli.set_text("reference.max_velocity_rad_s", "[10, 30]")
    assert res.successful, res.reason
    assert list(node.get_parameter("reference.max_velocity_rad_s").value) == [10.0, 30.0]
    for name, text, rule in [
        ("n2", "15.5", "must be an integer; got a double"),
        ("ki", "high", "must be a double; got a string"),
        ("u_max_Nm", "[1.0]", "must be a double; got a double array"),
        ("t_filter", "[0.5, a]", "must be a double array; got a string"),  # ros2cli: text
        ("n2", "'20'", "must be an integer; got a string"),
        ("lambda", "-1.0", "must be a finite number >= 0"),
        ("rate_hz", "1000.0", "read-only: set it at start-up"),
        ("use_sim_time", "true", "cannot change at run time"),
    ]:
        res = cli.set_text(name, text)
        assert not res.successful and rule in res.reason, (name, res.reason)


def test_start_up_values_are_typed_and_named(ros_context, tmp_path) -> None:
    # an integer for a double, "[]" in a file (rcl gives it no value): typed
    f = tmp_path / "p.yaml"
    f.write_text("gpc_hip:\n  ros__parameters:\n    lambda: 0\n    t_filter: []\n")
    node = GpcControllerNode("gpc_hip", joint="hip", context=ros_context,
                             cli_args=["--ros-args", "--params-file", str(f)])
    assert node.get_parameter("lambda").type_ == Parameter.Type.DOUBLE
    assert node.get_parameter("t_filter").type_ == Parameter.Type.DOUBLE_ARRAY
    assert list(node.get_parameter("t_filter").value) == []
    node.destroy_node()
    node = GpcControllerNode("gpc_hip", joint="hip", context=ros_context,
                             parameter_overrides=[Parameter("lambda", value="1e-4"),
                                                  Parameter("t_filter", value=["0.5"])])
    assert node.get_parameter("lambda").value == 1.0e-4
    assert list(node.get_parameter("t_filter").value) == [0.5]
    node.destroy_node()
    with pytest.raises(prm.ParameterError, match=r"'lambda' = 'small' is invalid: must be a "
                       r"double; got a string"):
        GpcControllerNode("gpc_hip", joint="hip", context=ros_context,
                          parameter_overrides=[Parameter("lambda", value="small")])
    with pytest.raises(prm.ParameterError, match=r"'n2' = 2\.5 is invalid: must be an integer; "
                       r"got a double"):
        GpcControllerNode("gpc_hip", joint="hip", context=ros_context,
                          parameter_overrides=[Parameter("n2", value=2.5)])


NODES = {
    "gpc_hip": lambda ctx, **kw: GpcControllerNode("gpc_hip", joint="hip", context=ctx, **kw),
    "pid_knee": lambda ctx, **kw: PidControllerNode("pid_knee", joint="knee", context=ctx, **kw),
    "leg_plant": lambda ctx, **kw: LegPlantNode(context=ctx, **kw),
    "gait_reference": lambda ctx, **kw: GaitReferenceNode(context=ctx, **kw),
    "identifier": lambda ctx, **kw: IdentifierNode(context=ctx, **kw),
    "bag_recorder": lambda ctx, **kw: BagRecorderNode(context=ctx, **kw),
}


@pytest.mark.parametrize("name", sorted(NODES))
def test_dump_starts_the_same_node_and_loads_back_as_no_change(graph, tmp_path, name) -> None:
    shipped = ["--ros-args", "--params-file", str(CONFIG / "paper_100hz.yaml")]
    if name == "bag_recorder":
        shipped += ["-p", f"output:={tmp_path / 'bag'}"]
    node = graph.add(NODES[name](graph.ctx, cli_args=shipped))
    cli = Client(graph, name)
    dumped = cli.dump()
    assert None not in dumped.values(), {k: v for k, v in dumped.items() if v is None}
    path = dump_file(tmp_path, node.get_fully_qualified_name(), dumped)

    # ros2 param load of the dump onto the running node: every key accepted, nothing
    # re-built, nothing refused
    controller = getattr(node, "controller", None)
    updater = getattr(node, "_updater", None)
    res = cli.call(cli.client.load_parameter_file(str(path)))
    assert all(r.successful for r in res.results), [r.reason for r in res.results]
    assert len(res.results) == len(dumped)
    assert getattr(node, "controller", None) is controller
    assert updater is None or updater.refusals == 0
    if name == "bag_recorder":  # a recorder refuses to write over a bag: remove it first
        node.close()
        shutil.rmtree(node.output)
    graph.remove(node)

    # the dump starts the node with identical values
    again = graph.add(NODES[name](graph.ctx, cli_args=["--ros-args", "--params-file",
                                                       str(path)]))
    assert again.params_file_warnings == []
    for key, value in dumped.items():
        got = parameter_value_to_python(again.get_parameter(key).get_parameter_value())
        assert same(got, value), (key, got, value)


def test_one_load_of_several_keys_is_one_design(graph, tmp_path) -> None:
    node = graph.add(GpcControllerNode("gpc_hip", joint="hip", context=graph.ctx))
    cli = Client(graph, "gpc_hip")
    builds = []
    build = node._build
    node._build = lambda values: builds.append(dict(values)) or build(values)  # type: ignore
    # n1 = 25 alone is refused (> n2 = 22): only together with n2 is it valid
    path = dump_file(tmp_path, "/gpc_hip", {"n1": 25, "n2": 40, "nu": 3, "lambda": 2.0e-3,
                                            "use_sim_time": False})
    res = cli.call(cli.client.load_parameter_file(str(path)))
    assert all(r.successful for r in res.results), [r.reason for r in res.results]
    assert len(builds) == 1
    assert node.controller.preview_samples == 40
    assert [node.get_parameter(k).value for k in ("n1", "n2", "nu")] == [25, 40, 3]

    # set_parameters_atomically: one design too
    res = cli.call(cli.client.set_parameters_atomically(
        [Parameter("nu", value=4), Parameter("lambda", value=3.0e-3)]))
    assert res.result.successful and len(builds) == 2

    # a load with one bad key: the others are set one by one, as rclpy does, and the bad one
    # is refused with its reason; the design follows the good ones
    path = dump_file(tmp_path, "/gpc_hip", {"nu": 5, "lambda": -1.0, "n2": 30})
    res = cli.call(cli.client.load_parameter_file(str(path)))
    ok = {p: r.successful for p, r in zip(parameter_dict_from_yaml_file(str(path)),
                                          res.results)}
    assert ok == {"nu": True, "lambda": False, "n2": True}
    assert any("must be a finite number >= 0" in r.reason for r in res.results)
    assert [node.get_parameter(k).value for k in ("nu", "n2")] == [5, 30]
    assert node.get_parameter("lambda").value == 3.0e-3


def test_a_plain_p_shadowed_by_a_node_section_is_reported(ros_context, tmp_path) -> None:
    # the shipped file has a "/**" section before gpc_hip's: a plain -p joins "/**" and loses
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    shipped = str(CONFIG / "paper_100hz.yaml")
    rclpy.init(context=ctx, args=["x", "--ros-args", "--params-file", shipped,
                                  "-p", "lambda:=2.0e-3", "-p", "gpc_hip:nu:=3",
                                  "-p", "ki:=500.0"])
    try:
        node = GpcControllerNode("gpc_hip", joint="hip", context=ctx)
        warnings = [w for w in node.params_file_warnings if w.startswith("-p ")]
        assert node.get_parameter("lambda").value == 1.0e-5  # the file's, as rcl merges
        assert len(warnings) == 1, warnings  # nu is node-qualified, ki the value in force
        assert warnings[0].startswith("-p lambda:=0.002 is not in force: section 'gpc_hip' of")
        assert "write -p gpc_hip:lambda:=0.002" in warnings[0]
        assert node.get_parameter("nu").value == 3
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_refused_set_leaves_no_note_for_the_next(ros_context) -> None:
    node = GpcControllerNode("gpc_hip", joint="hip", context=ros_context)
    res = node.set_parameters_atomically([Parameter("lambda", value="1e-4"),
                                          Parameter("n2", value=15.5)])
    assert not res.successful and "must be an integer" in res.reason
    res = node.set_parameters([Parameter("lambda", value=2.0e-4)])[0]
    assert res.successful and res.reason == ""
    res = node.set_parameters_atomically([Parameter("lambda", value="3e-4")])
    assert res.successful and "the text '3e-4' was taken as the number" in res.reason
    node.destroy_node()
