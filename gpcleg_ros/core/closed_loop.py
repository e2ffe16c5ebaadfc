"""The closed loop computed by the core alone, without ROS.

This is the reference against which the node graph is checked (same plant, same controllers,
same reference) and what the benchmarks time. Semantics match the lockstep graph: at sample
``t_k`` the plant is measured, each controller computes its command from that measurement and
the reference preview, and the plant integrates ``[t_k, t_k + Ts]`` with the commands held.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.gpc import JointController, SisoModel, discretize_zoh, feedforward_command
from gpcleg_ros.core.plant import LegPlant


@dataclass(frozen=True)
class LoopResult:
    """Time series of one run; joint arrays are (n, 2) in the order (hip, knee)."""

    t_s: np.ndarray
    q_ref_rad: np.ndarray
    q_meas_rad: np.ndarray
    q_true_rad: np.ndarray
    command: np.ndarray  # N m (torque mode)
    effort_Nm: np.ndarray  # torque delivered to the links
    voltage_V: np.ndarray
    current_A: np.ndarray
    saturated: np.ndarray  # bool


@dataclass(frozen=True)
class Feedforward:
    """Reference feedforward from the stage-1 model (see gpc.reference_feedforward)."""

    phi: np.ndarray  # (9,)
    models: tuple[SisoModel, SisoModel]


def simulate(
    controllers: Sequence[JointController],
    plant: LegPlant,
    gait: GaitReference,
    duration_s: float,
    feedforward: Feedforward | None = None,
) -> LoopResult:
    """Run the loop for ``duration_s`` from the plant's current state at t = 0."""
    ts = controllers[0].sample_time_s
    if any(abs(c.sample_time_s - ts) > 1e-12 for c in controllers):
        raise ValueError("controllers must share one sample time")
    n = int(round(duration_s / ts))
    horizon = max(max(c.preview_samples for c in controllers), 3)
    t_all = np.arange(n + horizon + 1) * ts
    w_all, _, _ = gait.sample(t_all)
    out = {k: np.zeros((n, 2)) for k in ("ref", "meas", "true", "u", "eff", "v", "i")}
    sat = np.zeros((n, 2), dtype=bool)
    m0 = plant.measure()
    for j, c in enumerate(controllers):
        c.reset(float(m0.q_rad[j]))
    u = np.zeros(2)
    for k in range(n):
        meas = plant.measure()
        w = w_all[k : k + horizon + 1]
        for j, c in enumerate(controllers):
            ff = 0.0
            if feedforward is not None:
                ff = feedforward_command(feedforward.phi, feedforward.models[j], j, w, ts)
            res = c.step(float(meas.q_rad[j]), w[: c.preview_samples + 1, j], ff)
            u[j] = res.u
            sat[k, j] = res.saturated
        out["ref"][k] = w[0]
        out["meas"][k] = meas.q_rad
        out["true"][k] = plant.state.q_rad
        state = plant.step(u)
        out["u"][k] = u
        out["eff"][k] = state.effort_Nm
        out["v"][k] = state.voltage_V
        out["i"][k] = state.current_A
    return LoopResult(
        t_s=t_all[:n], q_ref_rad=out["ref"], q_meas_rad=out["meas"], q_true_rad=out["true"],
        command=out["u"], effort_Nm=out["eff"], voltage_V=out["v"], current_A=out["i"], saturated=sat,
    )


def linear_loop_decay(ctl: JointController, model: SisoModel, n: int, k1: int, k2: int,
                      width: int, y0_rad: float = 0.01) -> float:
    """Measured decay factor per sample of ``ctl`` closed on ``model`` (ZOH-discretised at
    the controller's sample time), reference 0, from an initial offset ``y0_rad``:
    (RMS of y over [k2, k2 + width) / RMS over [k1, k1 + width)) ** (1 / (k2 - k1)).

    An independent check of computed closed-loop poles: for a stable linear loop it tends to
    the largest pole magnitude.
    """
    c = discretize_zoh(model, ctl.sample_time_s)
    y, u = np.zeros(n), np.zeros(n)
    ctl.reset(0.0)
    w = np.zeros(ctl.preview_samples + 1)
    for t in range(n):
        if t == 0:
            y[t] = y0_rad
        else:
            y[t] = (-c.a[1] * y[t - 1] + c.b[0] * u[t - 1]
                    + ((-c.a[2] * y[t - 2] + c.b[1] * u[t - 2]) if t >= 2 else 0.0))
        u[t] = ctl.step(y[t], w).u

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(a ** 2)))
    return (rms(y[k2:k2 + width]) / rms(y[k1:k1 + width])) ** (1.0 / (k2 - k1))
