"""Parameter files: a key nothing uses is refused at start-up (naming the key, the file and the
nearest known names, exit code 2), a node without a section of its own says so, a controller
has no default joint.

The files are real YAML files in tmp_path, given as ``rclpy.init(args=[..., '--ros-args',
'--params-file', path], context=ctx)`` on a private context (the session's private DDS domain,
discovery OFF: test/conftest.py), as a node's ``cli_args``, or to the executables' ``main``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.context import Context

from gpcleg_ros import parameters as prm
from gpcleg_ros.nodes import common, gpc_controller, leg_plant, pid_controller
from gpcleg_ros.nodes.bag_recorder import PARAMETER_NAMES as BAG_RECORDER_PARAMETERS
from gpcleg_ros.nodes.bag_recorder import BagRecorderNode
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.identifier import IdentifierNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.nodes.pid_controller import PidControllerNode

CONFIG = Path(__file__).resolve().parents[2] / "config"


def _write(tmp_path: Path, doc: dict | str, name: str = "params.yaml") -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc, sort_keys=False))
    return path


def _section(**params) -> dict:
    return {"ros__parameters": params}


class _Ctx:
    """A private context initialised with ``--params-file`` arguments; nodes built on it are
    destroyed at the end."""

    def __init__(self, files: list[Path]) -> None:
        self.ctx = Context()
        args = ["test", "--ros-args"]
        for f in files:
            args += ["--params-file", str(f)]
        rclpy.init(args=args, context=self.ctx)
        self.nodes: list = []

    def make(self, cls, *args, **kwargs):
        node = cls(*args, context=self.ctx, **kwargs)
        self.nodes.append(node)
        return node

    def close(self) -> None:
        for n in self.nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def files_context() -> Iterator:
    """``files_context([path, ...])`` -> a _Ctx (closed after the test)."""
    made: list[_Ctx] = []

    def make(files: list[Path]) -> _Ctx:
        c = _Ctx(files)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def _bag(tmp_path: Path):
    return lambda ctx: ctx.make(BagRecorderNode, parameter_overrides=[
        rclpy.parameter.Parameter("output", value=str(tmp_path / "bag"))])


# ---- unknown keys in a node's own section --------------------------------------------------
@pytest.mark.parametrize("section", ["gpc_hip", "/gpc_hip"])
def test_typo_in_own_section_is_refused_naming_key_file_and_suggestion(files_context, tmp_path,
                                                                       section) -> None:
    path = _write(tmp_path, {section: _section(lamda=1.0e-4, n2=22)})
    c = files_context([path])
    with pytest.raises(prm.ParameterFileError) as exc:
        c.make(GpcControllerNode, "gpc_hip")
    text = str(exc.value)
    assert "parameter 'lamda'" in text and str(path) in text and f"section '{section}'" in text
    assert "nearest known names: 'lambda'" in text
    assert exc.value.name == "lamda" and exc.value.suggestions[0] == "lambda"
    assert isinstance(exc.value, prm.ParameterError)  # so every main exits 2


@pytest.mark.parametrize("key, suggestion", [("watchdog_period", "watchdog_periods"),
                                             ("knee_motor.gear_ration", "knee_motor.gear_ratio")])
def test_plant_typos_of_the_issue_are_refused(files_context, tmp_path, key, suggestion) -> None:
    path = _write(tmp_path, {"leg_plant": _section(**{key: 10})})
    c = files_context([path])
    with pytest.raises(prm.ParameterFileError, match=rf"parameter '{key}' in section "
                       rf"'leg_plant' of {path}.*nearest known names: '{suggestion}'"):
        c.make(LegPlantNode)


def test_nested_parameter_maps_and_namespaces_are_matched(files_context, tmp_path) -> None:
    # "knee_motor: {gear_ration: ...}" is the key knee_motor.gear_ration; the section
    # "/ns/gpc_knee" (or "ns: gpc_knee:") is the node gpc_knee in namespace /ns only.
    path = _write(tmp_path, "ns:\n  gpc_knee:\n    ros__parameters:\n      knee_motor:\n"
                            "        gear_ration: 50.0\n")
    c = files_context([path])
    c.make(GpcControllerNode, "gpc_knee")  # another node (/gpc_knee): the section is not its
    with pytest.raises(prm.ParameterFileError, match=r"'knee_motor.gear_ration' in section "
                       r"'ns/gpc_knee'.*'knee_motor.gear_ratio'"):
        c.make(GpcControllerNode, "gpc_knee", namespace="ns")
    ok = _write(tmp_path, {"/ns/gpc_knee": _section(knee_motor={"gear_ratio": 50.0})}, "ok.yaml")
    node = files_context([ok]).make(GpcControllerNode, "gpc_knee", namespace="ns")
    assert node.common.motor.gear_ratio == 50.0 and node.params_file_warnings == []


def test_parameter_of_another_node_in_own_section_is_refused(files_context, tmp_path) -> None:
    path = _write(tmp_path, {"gpc_hip": _section(kp=200.0)})
    with pytest.raises(prm.ParameterFileError, match=r"'kp' in section 'gpc_hip'.*another "
                                                     r"gpcleg_ros node has"):
        files_context([path]).make(GpcControllerNode, "gpc_hip")


def test_node_cli_args_files_are_checked_too(ros_context, tmp_path) -> None:
    path = _write(tmp_path, {"pid_knee": _section(kpp=50.0)})
    with pytest.raises(prm.ParameterFileError, match=r"'kpp' in section 'pid_knee' of .*"
                                                     r"nearest known names: 'kp'"):
        PidControllerNode("pid_knee", context=ros_context,
                          cli_args=["--ros-args", "--params-file", str(path)])


def test_unknown_override_is_refused(ros_context) -> None:
    with pytest.raises(prm.ParameterFileError, match=r"'lamda' \(given as an override.*"
                                                     r"'lambda'"):
        GpcControllerNode("gpc_hip", context=ros_context,
                          cli_args=["--ros-args", "-p", "lamda:=1.0"])


# ---- wildcard sections ---------------------------------------------------------------------
def test_wildcard_key_no_node_knows_is_refused_by_every_node(files_context, tmp_path) -> None:
    path = _write(tmp_path, {"/**": _section(**{"knee_motor.gear_ration": 50.0})})
    c = files_context([path])
    makers = [lambda: c.make(LegPlantNode), lambda: c.make(GaitReferenceNode),
              lambda: c.make(GpcControllerNode, "gpc_hip"),
              lambda: c.make(PidControllerNode, "pid_knee"), lambda: c.make(IdentifierNode),
              lambda: _bag(tmp_path)(c)]
    for make in makers:
        with pytest.raises(prm.ParameterFileError, match=r"'knee_motor.gear_ration' in section "
                           r"'/\*\*' of .*no gpcleg_ros node has.*'knee_motor.gear_ratio'"):
            make()
    assert not (tmp_path / "bag").exists()


def test_wildcard_key_some_node_knows_is_accepted_everywhere(files_context, tmp_path) -> None:
    path = _write(tmp_path, {"/**": _section(**{"knee_motor.gear_ratio": 50.0, "subject": "",
                                                "diagnostics_period_s": 0.5})})
    c = files_context([path])
    nodes = [c.make(LegPlantNode), c.make(GaitReferenceNode), c.make(GpcControllerNode, "gpc_hip"),
             c.make(PidControllerNode, "pid_knee")]
    for n in nodes:
        # only the wildcard section: reported, but running
        assert len(n.params_file_warnings) == 1
        assert f"no section for '{n.get_name()}'" in n.params_file_warnings[0]
        assert "the '/**' section" in n.params_file_warnings[0]


def test_package_names_cover_what_every_node_declares(files_context, tmp_path) -> None:
    c = files_context([])
    names = common.package_parameter_names()
    nodes = [c.make(LegPlantNode), c.make(GaitReferenceNode), c.make(IdentifierNode),
             _bag(tmp_path)(c)] + [c.make(cls, f"{k}_{j}") for k, cls in
                                   (("gpc", GpcControllerNode), ("pid", PidControllerNode))
                                   for j in ("hip", "knee")]
    for n in nodes:
        declared = set(n._parameters)
        assert declared <= names, (n.get_name(), declared - names)
        assert n.params_file_warnings == []  # no files: nothing to report
    bag = nodes[3]
    assert set(bag._parameters) - prm.RCLPY_PARAMETERS == set(BAG_RECORDER_PARAMETERS)


# ---- YAML errors ---------------------------------------------------------------------------
def test_yaml_error_names_the_file(tmp_path, capsys) -> None:
    path = _write(tmp_path, "leg_plant:\n  ros__parameters:\n    rate_hz: [100.0\n")
    with pytest.raises(prm.ParameterFileError, match=rf"parameters file '{path}' is not valid "
                                                     r"YAML"):
        prm.read_params_file(path)
    assert leg_plant.main(["leg_plant", "--ros-args", "--params-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"parameters file '{path}' is not valid YAML" in err and "line 4" in err
    missing = tmp_path / "missing.yaml"
    assert gpc_controller.main(["gpc_controller", "--ros-args", "-r", "__node:=gpc_hip",
                                "--params-file", str(missing)]) == 2
    assert f"parameters file '{missing}' cannot be read" in capsys.readouterr().err


def test_main_exits_2_on_a_typo(tmp_path, capsys) -> None:
    path = _write(tmp_path, {"/**": _section(**{"knee_motor.gear_ration": 50.0}),
                             "leg_plant": _section(watchdog_period=10)})
    assert leg_plant.main(["leg_plant", "--ros-args", "--params-file", str(path)]) == 2
    err = capsys.readouterr().err
    assert "error: parameter 'knee_motor.gear_ration' in section '/**'" in err
    assert "parameter 'watchdog_period' in section 'leg_plant'" in err  # all of them at once
    assert "'watchdog_periods'" in err and str(path) in err
    assert pid_controller.main(["pid_controller", "--ros-args", "-r", "__node:=pid_knee",
                                "--params-file", str(path)]) == 2
    assert "'knee_motor.gear_ration'" in capsys.readouterr().err
    assert not rclpy.ok()


# ---- shipped configs, missing sections -----------------------------------------------------
@pytest.mark.parametrize("files", [["paper_100hz.yaml"], ["fast_1khz.yaml"], ["lockstep.yaml"],
                                   ["paper_100hz.yaml", "lockstep.yaml"],
                                   ["fast_1khz.yaml", "lockstep.yaml"]])
def test_shipped_configs_start_every_node_without_refusal(files_context, tmp_path,
                                                          files) -> None:
    c = files_context([CONFIG / f for f in files])
    nodes = [c.make(LegPlantNode), c.make(GaitReferenceNode), c.make(IdentifierNode)] + \
        [c.make(cls, f"{k}_{j}") for k, cls in (("gpc", GpcControllerNode),
                                                 ("pid", PidControllerNode))
         for j in ("hip", "knee")]
    for n in nodes:
        assert n.params_file_warnings == [], (n.get_name(), n.params_file_warnings)
    # the recorder has a section in the base configs; the lockstep overlay alone has none:
    # reported, not refused
    rec = _bag(tmp_path)(c)
    if files[0] != "lockstep.yaml":
        assert rec.params_file_warnings == []
        assert rec.get_parameter("queue_depth").value == 5000
    else:
        (warning,) = rec.params_file_warnings
        assert warning.startswith("no section for 'bag_recorder' in ")
        assert "leg_plant" in warning and warning.endswith("running on defaults")


def test_typo_section_warns_and_the_name_gives_the_joint(files_context, tmp_path,
                                                         capfd) -> None:
    src = yaml.safe_load((CONFIG / "paper_100hz.yaml").read_text())
    doc = {("gpc_kne" if k == "gpc_knee" else k): v for k, v in src.items()}
    del doc["gpc_kne"]["ros__parameters"]["joint"]
    doc["gpc_kne"]["ros__parameters"]["n2"] = 12
    path = _write(tmp_path, doc, "paper_typo.yaml")
    c = files_context([path])
    node = c.make(GpcControllerNode, "gpc_knee")
    assert node.joint == "knee"                           # from its name
    assert node.controller.preview_samples == 17          # the knee's default n2, not 12
    (warning,) = node.params_file_warnings
    assert warning.startswith(f"no section for 'gpc_knee' in {path} (sections: /**, leg_plant, "
                              "gait_reference, gpc_hip, gpc_kne, pid_hip")
    assert "identifier, bag_recorder; nearest: 'gpc_kne'" in warning
    assert warning.endswith("running on defaults and the '/**' section")
    assert "no section for 'gpc_knee'" in capfd.readouterr().err  # logged as a WARN


# ---- no default joint ----------------------------------------------------------------------
def test_controller_without_a_joint_refuses_to_start(ros_context, capsys) -> None:
    with pytest.raises(prm.ParameterError, match=r"parameter 'joint' = None is invalid: must be "
                                                 r"set: no default, and the node name "
                                                 r"'gpc_controller' names no joint"):
        GpcControllerNode(context=ros_context)
    with pytest.raises(prm.ParameterError, match=r"'hip_knee' names no joint"):
        PidControllerNode("hip_knee", context=ros_context)
    assert gpc_controller.main(["gpc_controller"]) == 2
    assert "parameter 'joint' = None is invalid: must be set" in capsys.readouterr().err


def test_name_and_joint_parameter_must_agree(ros_context, tmp_path) -> None:
    with pytest.raises(prm.ParameterError, match=r"'joint' = 'knee' is invalid: the node name "
                                                 r"'gpc_hip' names the hip joint"):
        GpcControllerNode("gpc_hip", joint="knee", context=ros_context)
    path = _write(tmp_path, {"pid_knee": _section(joint="hip")})
    with pytest.raises(prm.ParameterError, match=r"'joint' = 'hip' .* 'pid_knee' names the "
                                                 r"knee joint"):
        PidControllerNode("pid_controller", context=ros_context, cli_args=[
            "--ros-args", "-r", "__node:=pid_knee", "--params-file", str(path)])


def test_joint_from_the_remapped_name_or_the_parameter(ros_context) -> None:
    node = PidControllerNode("pid_controller", context=ros_context,
                             cli_args=["--ros-args", "-r", "__node:=pid_knee"])
    assert node.joint == "knee" and node.get_parameter("joint").value == "knee"
    assert node.common.u_max_Nm == pytest.approx(16.48)
    node.destroy_node()
    node = GpcControllerNode("controller_a", joint="knee", context=ros_context)
    assert node.joint == "knee" and node.controller.preview_samples == 17
    node.destroy_node()
