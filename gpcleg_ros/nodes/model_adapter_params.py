"""The model_adapter's parameters (nodes/model_adapter.py), apart from the node: the
parameters-file check of every executable lists them (common.package_parameter_names) without
importing the identification core."""

from __future__ import annotations

from dataclasses import dataclass

from gpcleg_ros.nodes import common
from gpcleg_ros.parameters import Spec, boolean, floating


@dataclass(frozen=True)
class AdapterConfig:
    """Validated parameters of the model_adapter node (the run-time ones as at start-up)."""

    rate_hz: float
    window_s: float
    interval_s: float
    enabled: bool
    regularization: float
    cutoff_hz: float
    diagnostics_period_s: float
    executor: str


def adapter_specs() -> list[Spec]:
    """The model_adapter's parameters with their defaults."""
    return [
        Spec("rate_hz", 100.0, "control rate of the plant (sizes the window's buffer)",
             floating(gt=0.0, le=100000.0), unit="Hz", read_only=True),
        Spec("window_s", 3.3, "length of walking each estimate is fitted on (default: three "
             "strides of the default 1.1 s gait; shorter windows do not determine all nine "
             "stage-1 parameters and are refused by name)", floating(gt=0.0, le=600.0),
             unit="s", read_only=True),
        Spec("interval_s", 1.0, "stamp time between two estimates", floating(gt=0.0),
             unit="s"),
        Spec("enabled", True, "estimate and publish model updates (settable at run time; the "
             "controllers have their own adaptation.enabled)", boolean()),
        Spec("regularization", 0.0, "lambda of Eq. (9) (0: ordinary least squares)",
             floating(ge=0.0), read_only=True),
        Spec("cutoff_hz", 0.0, "derivative filter cut-off; 0: the core default",
             floating(ge=0.0), unit="Hz", read_only=True),
    ] + common.common_specs()
