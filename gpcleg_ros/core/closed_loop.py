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
    # each joint's reference as its own contiguous column: what the controllers' dot
    # products read (core/gpc.py)
    w_cols = [np.ascontiguousarray(w_all[:, j]) for j in range(2)]
    m0 = plant.measure()
    for j, c in enumerate(controllers):
        c.reset(float(m0.q_rad[j]))
    ff_phi = tuple(float(x) for x in feedforward.phi) if feedforward is not None else ()
    ff_models = feedforward.models if feedforward is not None else ()
    pairs = list(enumerate(controllers))
    # per step: the plant's values as floats (no records built), stacked once at the end
    meas_rows, true_rows, u_rows, sat_rows, values = [], [], [], [], []
    for k in range(n):
        meas = plant.measured_values
        w = w_all[k : k + horizon + 1]
        u = [0.0, 0.0]
        sat = [False, False]
        for j, c in pairs:
            ff = feedforward_command(ff_phi, ff_models[j], j, w, ts) if ff_phi else 0.0
            res = c.step(meas[j], w_cols[j][k : k + c.preview_samples + 1], ff)
            u[j] = res.u
            sat[j] = res.saturated
        meas_rows.append(meas)
        true_rows.append(plant.values)
        plant.advance(u)
        values.append(plant.values)
        u_rows.append(u)
        sat_rows.append(sat)

    def cols(rows: list, i: int, dtype: type = float) -> np.ndarray:
        return np.array(rows, dtype=dtype).reshape(n, -1)[:, i : i + 2].copy()
    v = np.array(values, dtype=float).reshape(n, -1)
    return LoopResult(
        t_s=t_all[:n], q_ref_rad=w_all[:n].copy(), q_meas_rad=cols(meas_rows, 0),
        q_true_rad=cols(true_rows, 0), command=cols(u_rows, 0), effort_Nm=v[:, 6:8].copy(),
        voltage_V=v[:, 8:10].copy(), current_A=v[:, 10:12].copy(),
        saturated=cols(sat_rows, 0, bool),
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
