"""gpc_controller: the GPC + integral compensator for one joint (core ``gpc.GpcIController``).

Two instances (node names ``gpc_hip`` and ``gpc_knee``, parameter ``joint``) make the
decentralised pair. Topics and common parameters are those of every controller node
(``joint_controller``), so ``pid_controller`` swaps in without other changes.

Defaults are the paper's design at 10 ms (``core.gpc.PAPER_GPC``): the identified SISO model
``a q'' + b q' + c q = u`` of the joint, N1 = 1, N2 = 22 (hip) / 17 (knee), Nu = 2, and the
lambdas that reproduce the printed gains (1.0e-5 / 1.41e-3), Ki = 500 N m/(rad s). They are only
valid at ``rate_hz`` = 100; config/fast_1khz.yaml carries a design for 1 kHz.

A model (or any gain) set at run time with set_parameters is validated and the new
controller is designed first; if that fails the change is refused with the reason and the old
controller keeps running. Use ``set_parameters_atomically`` to change several values at once
(the plain service applies them one by one, each checked against the others in force).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
from rclpy.parameter import Parameter

from gpcleg_ros.core.gpc import PAPER_GPC, GpcIController, GpcParams, JointController, SisoModel, \
    check_closed_loop_stable, feedforward_command
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.adaptation_input import ADAPTATION_PARAMETERS, AdaptationInput, \
    adaptation_specs
from gpcleg_ros.nodes.joint_controller import JointControllerNode
from gpcleg_ros.parameters import ParameterError, Spec, float_list, floating, integer


#: A design with a longer horizon (samples) is built off the control path at run time
#: (nodes/design_worker.py).
SLOW_DESIGN_N2 = 150


def gpc_specs(joint: str) -> list[Spec]:
    """GPC parameters with the paper's defaults for ``joint``."""
    model, p = PAPER_GPC[joint]
    return [
        Spec("model_inertia_kgm2", model.inertia_kgm2, "SISO model a (inertia) of "
             "a q'' + b q' + c q = u", floating(gt=0.0), unit="kg m^2"),
        Spec("model_damping_Nms", model.damping_Nms, "SISO model b (damping)",
             floating(ge=0.0), unit="N m s/rad"),
        Spec("model_stiffness_Nm", model.stiffness_Nm, "SISO model c (gravity stiffness)",
             floating(), unit="N m/rad"),
        Spec("n1", p.n1, "first prediction horizon sample N1", integer(ge=1, le=10000),
             unit="samples"),
        Spec("n2", p.n2, "last prediction horizon sample N2 (>= N1; preview needed = N2 Ts)",
             integer(ge=1, le=10000), unit="samples"),
        Spec("nu", p.nu, "control horizon Nu (1 <= Nu <= N2)", integer(ge=1, le=10000),
             unit="samples"),
        Spec("lambda", p.lambda_, "control increment weight lambda", floating(ge=0.0),
             unit="rad^2/(N m)^2", field="lambda_"),
        Spec("t_filter", list(p.t_filter), "poles p of the observer polynomial "
             "T(z^-1) = prod(1 - p z^-1); empty = T = 1 (the paper)",
             float_list(element=floating(ge=0.0, lt=1.0))),
        Spec("ki", p.ki_Nm_per_rad_s, "integral compensator gain on the tracking error",
             floating(ge=0.0), unit="N m/(rad s)"),
        Spec("feedforward_phi", [], "stage-1 lumped parameters (9, Eq. 7 order) for the "
             "reference feedforward; empty = no feedforward",
             float_list(length=(0, 9))),
    ] + adaptation_specs()


class GpcControllerNode(JointControllerNode):
    """GPC+I joint controller node (see the module docstring)."""

    kind = "gpc"
    rule_parameters = ADAPTATION_PARAMETERS

    def __init__(self, node_name: str = "gpc_controller", *, joint: str | None = None,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs: Any) -> None:
        self.adaptation: AdaptationInput | None = None
        super().__init__(node_name, joint=joint, parameter_overrides=parameter_overrides,
                         **kwargs)
        self.adaptation = AdaptationInput(self, self.parameter_values)

    def input_rules_changed(self, values: dict[str, Any]) -> None:
        if self.adaptation is not None:
            self.adaptation.set_rules(values)

    def slack_stage(self) -> bool:
        return self.adaptation is not None and self.adaptation.slack_stage()

    def destroy_node(self) -> None:
        if self.adaptation is not None:
            self.adaptation.pin.close()
        super().destroy_node()

    def controller_specs(self, joint: str) -> list[Spec]:
        return gpc_specs(joint)

    def build_controller(self, values: dict[str, Any], sample_time_s: float,
                         u_min: float, u_max: float) -> GpcIController:
        n1, n2, nu = values["n1"], values["n2"], values["nu"]
        if n2 < n1:
            raise ParameterError("n2", n2, f"must be >= n1 = {n1}")
        if nu > n2:
            raise ParameterError("nu", nu, f"must be <= n2 = {n2}")
        phi = values["feedforward_phi"]
        if phi and n2 < 3:
            raise ParameterError("n2", n2, "must be >= 3 with feedforward_phi (the feedforward "
                                 "differentiates 4 reference samples)")
        model = SisoModel(values["model_inertia_kgm2"], values["model_damping_Nms"],
                          values["model_stiffness_Nm"])
        params = GpcParams(sample_time_s=sample_time_s, n1=n1, n2=n2, nu=nu,
                           lambda_=values["lambda"], t_filter=tuple(values["t_filter"]),
                           ki_Nm_per_rad_s=values["ki"], u_min=u_min, u_max=u_max)
        try:
            ctl = GpcIController(model, params)
        except ValueError as exc:
            raise ParameterError("model/GPC design", {
                "model": [model.inertia_kgm2, model.damping_Nms, model.stiffness_Nm],
                "n1": n1, "n2": n2, "nu": nu, "lambda": values["lambda"]}, str(exc)) from None
        try:
            # The designed loop must be stable on the joint's own model before it may run
            # (a ki of 1e12 designs fine and drives the joint from stop to stop).
            check_closed_loop_stable(ctl.design)
        except ValueError as exc:
            raise ParameterError("ki/lambda/n1/n2/nu/t_filter", {
                "ki": values["ki"], "lambda": values["lambda"], "n1": n1, "n2": n2, "nu": nu,
                "t_filter": list(values["t_filter"])}, str(exc)) from None
        # The feedforward data travel with the controller they belong to, so a run-time swap
        # changes both at once.
        ctl.ff_phi = np.array(phi, dtype=float) if phi else None  # type: ignore[attr-defined]
        # the same numbers as Python floats: feedforward_command takes a tuple as it is
        ctl.ff_phi_tuple = tuple(float(x) for x in phi) if phi else None  # type: ignore[attr-defined]
        ctl.ff_model = model  # type: ignore[attr-defined]
        return ctl

    def slow_design(self, values: dict[str, Any]) -> bool:
        # Measured (this machine): N2 = 100 takes 0.07 s, 300 0.47 s, 1000 4.8 s.
        return values["n2"] > SLOW_DESIGN_N2

    def preview_of(self, values: dict[str, Any]) -> int:
        return int(values["n2"])

    def feedforward(self, w_both: np.ndarray, ctl: JointController | None = None) -> float:
        ctl = self.controller if ctl is None else ctl
        if ctl.ff_phi is None:
            return 0.0
        return feedforward_command(ctl.ff_phi_tuple, ctl.ff_model, self.joint_index, w_both,
                                   self.sample_time_s)

    def controller_summary(self) -> dict[str, object]:
        d = self.controller.design
        p = d.params
        return {"n1": p.n1, "n2": p.n2, "nu": p.nu, "lambda": p.lambda_,
                "ki": p.ki_Nm_per_rad_s, "t_filter": list(p.t_filter),
                "model_abc": [d.model.inertia_kgm2, d.model.damping_Nms, d.model.stiffness_Nm],
                "feedforward": self.controller.ff_phi is not None,
                "integral_Nm": self.controller.integral,
                **(self.adaptation.values() if self.adaptation is not None else {})}


def main(args: list[str] | None = None) -> int:
    """Console entry point: ``gpc_controller [--executor E] [--rt-priority P] --ros-args ...``.

    Typical: ``--ros-args -r __node:=gpc_hip -p joint:=hip --params-file config/paper_100hz.yaml``.
    """
    return common.run_nodes([GpcControllerNode], args, "GPC+I joint controller")


if __name__ == "__main__":
    sys.exit(main())
