"""The identifier's parameters (nodes/identifier.py), apart from the node: the
parameters-file check of every executable lists them (common.package_parameter_names), and
the node module imports the identification core, whose scipy.signal import alone took 1.5 s
of every executable's start."""

from __future__ import annotations

from dataclasses import dataclass

from gpcleg_ros.core.excitation import DEFAULT_PLAN
from gpcleg_ros.nodes import common
from gpcleg_ros.parameters import Spec, boolean, choice, floating, string, string_list


@dataclass(frozen=True)
class IdentifierConfig:
    """Validated parameters of the identifier node."""

    mode: str
    bag_data: str
    rate_hz: float
    excitation: str
    duration_s: float
    ramp_s: float
    output: str
    bag_path: str
    push_to: tuple[str, ...]
    regularization: float
    cutoff_hz: float
    shutdown_when_done: bool
    diagnostics_period_s: float
    executor: str


def identifier_specs() -> list[Spec]:
    """The identifier's parameters with their defaults."""
    return [
        Spec("mode", "experiment", "experiment: drive the excitation on the running plant; "
             "listen: record the controllers walking the gait (no excitation, publishes no "
             "command); bag: identify from bag_path", choice(["experiment", "listen", "bag"]),
             read_only=True),
        Spec("bag_data", "excitation", "what the bag of mode bag holds: excitation (this "
             "node's experiment) or walking (the controllers tracking the gait)",
             choice(["excitation", "walking"]), read_only=True),
        Spec("rate_hz", 100.0, "control rate of the plant (the PD tracking loops run at it)",
             floating(gt=0.0, le=100000.0), unit="Hz", read_only=True),
        Spec("excitation", "fourier", "fourier: the Fourier trajectory tracked by PD; paper: "
             "the open-loop torques of Eqs. (30)-(31)", choice(["fourier", "paper"]),
             read_only=True),
        Spec("duration_s", DEFAULT_PLAN.duration_s, "length of the experiment (default: the "
             "whole excitation plan; shorter loses the single-joint parts stage 2 needs)",
             floating(gt=0.0), unit="s", read_only=True),
        Spec("ramp_s", 1.0, "blend-in time from the first measured posture to the trajectory",
             floating(ge=0.0), unit="s", read_only=True),
        Spec("output", "identified_model.yaml", "model file to write (ROS 2 parameters file "
             "for gpc_hip / gpc_knee)", string(nonempty=True), read_only=True),
        Spec("bag_path", "", "bag to identify from (mode bag)", string(), read_only=True),
        Spec("push_to", [""], "controller nodes to receive the model via set_parameters "
             "(empty: none)", string_list(nonempty=False, unique=True), read_only=True),
        Spec("regularization", 0.0, "lambda of Eq. (9) (0: ordinary least squares)",
             floating(ge=0.0), read_only=True),
        Spec("cutoff_hz", 0.0, "derivative filter cut-off; 0: the core default",
             floating(ge=0.0), unit="Hz", read_only=True),
        Spec("shutdown_when_done", True, "end the process after identifying", boolean(),
             read_only=True),
    ] + common.common_specs()
