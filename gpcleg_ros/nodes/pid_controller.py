"""pid_controller: the paper's discrete PID baseline for one joint (core ``pid.PidController``).

Same topics and common parameters as ``gpc_controller`` (``joint``, ``rate_hz``,
``command_mode``, ``u_min_Nm``/``u_max_Nm``, ``reference_topic``, ...), so one swaps for the
other. It uses only w(t) of the reference (no preview). Defaults: the paper's gains
(``core.pid.PAPER_PID``): hip Kp = 200, Ki = 2, Kd = 5, N = 50; knee Kp = 50, Ki = 2, Kd = 1,
N = 50. The forward-Euler derivative filter needs ``n_filter / rate_hz < 2``.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from rclpy.parameter import Parameter

from gpcleg_ros.core.gpc import PAPER_GPC
from gpcleg_ros.core.pid import PAPER_PID, PidController, PidParams, check_pid_closed_loop_stable
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.joint_controller import JointControllerNode
from gpcleg_ros.parameters import ParameterError, Spec, floating


def pid_specs(joint: str) -> list[Spec]:
    """PID parameters with the paper's defaults for ``joint``."""
    p = PAPER_PID[joint]
    return [
        Spec("kp", p.kp, "proportional gain", floating(ge=0.0), unit="N m/rad"),
        Spec("ki", p.ki, "integral gain", floating(ge=0.0), unit="N m/(rad s)"),
        Spec("kd", p.kd, "derivative gain", floating(ge=0.0), unit="N m s/rad"),
        Spec("n_filter", p.n_filter, "derivative filter N (n_filter / rate_hz < 2)",
             floating(ge=0.0), unit="1/s"),
    ]


class PidControllerNode(JointControllerNode):
    """PID joint controller node (see the module docstring)."""

    kind = "pid"

    def __init__(self, node_name: str = "pid_controller", *, joint: str | None = None,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs: Any) -> None:
        super().__init__(node_name, joint=joint, parameter_overrides=parameter_overrides,
                         **kwargs)

    def controller_specs(self, joint: str) -> list[Spec]:
        return pid_specs(joint)

    def build_controller(self, values: dict[str, Any], sample_time_s: float,
                         u_min: float, u_max: float) -> PidController:
        n = values["n_filter"]
        if not n * sample_time_s < 2.0:
            raise ParameterError("n_filter", n, f"n_filter / rate_hz = {n * sample_time_s:g} "
                                 "must be < 2 (forward-Euler derivative filter stability)")
        params = PidParams(sample_time_s=sample_time_s, kp=values["kp"], ki=values["ki"],
                           kd=values["kd"], n_filter=n, u_min=u_min, u_max=u_max)
        gains = {k: values[k] for k in ("kp", "ki", "kd", "n_filter")}
        try:
            ctl = PidController(params)
        except ValueError as exc:
            raise ParameterError("PID", gains, str(exc)) from None
        try:
            # Stable on the joint's SISO model (the PID has none of its own: the paper's
            # identified one, core.gpc.PAPER_GPC) before it may run.
            check_pid_closed_loop_stable(params, PAPER_GPC[values["joint"]][0])
        except ValueError as exc:
            raise ParameterError("kp/ki/kd/n_filter", gains, str(exc)) from None
        return ctl

    def controller_summary(self) -> dict[str, object]:
        p = self.controller.params
        return {"kp": p.kp, "ki": p.ki, "kd": p.kd, "n_filter": p.n_filter}


def main(args: list[str] | None = None) -> int:
    """Console entry point: ``pid_controller [--executor E] [--rt-priority P] --ros-args ...``."""
    return common.run_nodes([PidControllerNode], args, "PID joint controller")


if __name__ == "__main__":
    sys.exit(main())
