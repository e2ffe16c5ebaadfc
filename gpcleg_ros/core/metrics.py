"""Tracking, command and energy metrics from arrays (bag data or core simulation).

All inputs are time series: ``t_s`` (n,) in s, joint arrays (n, 2) in the joint order
``("hip", "knee")``. Nothing here knows about ROS.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

JOINT_NAMES = ("hip", "knee")


@dataclass(frozen=True)
class JointTracking:
    """Tracking error of one joint over the evaluated window."""

    rmse_deg: float
    max_abs_deg: float
    iae_rad_s: float  # integral of |e| dt, rad s


@dataclass(frozen=True)
class JointCommand:
    """Command statistics of one joint (unit of the command: N m or V)."""

    peak: float
    rms: float
    increment_rms: float  # RMS of the sample-to-sample change / sqrt(2) (not the torque noise)


def _check(t_s: np.ndarray, *arrays: np.ndarray) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s has shape {t.shape}: need (n >= 2,)")
    if np.any(np.diff(t) < 0):
        raise ValueError("t_s must be non-decreasing")
    for a in arrays:
        if np.shape(a) != (t.size, 2):
            raise ValueError(f"joint array has shape {np.shape(a)}: expected ({t.size}, 2)")
    return t


def _mask(mask: np.ndarray, n: int) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != (n,) or m.dtype != bool:
        raise ValueError(f"mask has shape {m.shape} and dtype {m.dtype}: expected ({n},) bool")
    return m


def window(t_s: np.ndarray, from_s: float) -> np.ndarray:
    """Boolean mask of samples at or after ``t_s[0] + from_s``."""
    t = np.asarray(t_s, dtype=float)
    return t >= t[0] + from_s - 1e-12


def tracking_metrics(
    t_s: np.ndarray, q_rad: np.ndarray, q_ref_rad: np.ndarray, from_s: float = 0.0
) -> dict[str, JointTracking]:
    """RMSE, max |e| (deg) and IAE (rad s) per joint from ``from_s`` after the first sample."""
    t = _check(t_s, q_rad, q_ref_rad)
    m = window(t, from_s)
    if m.sum() < 2:
        raise ValueError(f"from_s = {from_s}: fewer than 2 samples left in the window")
    e = np.asarray(q_ref_rad, dtype=float)[m] - np.asarray(q_rad, dtype=float)[m]
    tw = t[m]
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        ej = e[:, j]
        out[name] = JointTracking(
            rmse_deg=float(np.degrees(np.sqrt(np.mean(ej**2)))),
            max_abs_deg=float(np.degrees(np.max(np.abs(ej)))),
            iae_rad_s=float(np.trapezoid(np.abs(ej), tw)),
        )
    return out


def command_metrics(u: np.ndarray, mask: np.ndarray | None = None) -> dict[str, JointCommand]:
    """Peak |u|, RMS u and command noise per joint. ``u``: (n, 2)."""
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or u.shape[1] != 2 or u.shape[0] < 2:
        raise ValueError(f"u has shape {u.shape}: expected (n >= 2, 2)")
    if mask is not None:
        u = u[_mask(mask, u.shape[0])]
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        uj = u[:, j]
        out[name] = JointCommand(
            peak=float(np.max(np.abs(uj))),
            rms=float(np.sqrt(np.mean(uj**2))),
            increment_rms=command_increment_rms(uj),
        )
    return out


def command_increment_rms(u: np.ndarray) -> float:
    """How rough a command is: RMS of its sample-to-sample change / sqrt(2), in its unit.

    For white noise of standard deviation s on a smooth signal this tends to s, but the
    command's own motion counts too (a run without sensor noise scores above 0), so this is
    not the torque noise. The torque noise, the one definition used in the README and the
    benchmarks (bench/bench_core.py), is the RMS difference between the command of a run with
    sensor noise and that of the same run without it; it needs the second run, this figure
    only the one.
    """
    d = np.diff(np.asarray(u, dtype=float))
    return float(np.sqrt(np.mean(d**2) / 2.0)) if d.size else 0.0


def electrical_energy_J(
    t_s: np.ndarray, voltage_V: np.ndarray, current_A: np.ndarray, mask: np.ndarray | None = None
) -> dict[str, dict[str, float]]:
    """Electrical energy per joint: ``drawn_J`` (positive power only, no regeneration credited)
    and ``net_J`` (integral of v i, regeneration credited)."""
    t = _check(t_s, voltage_V, current_A)
    p = np.asarray(voltage_V, dtype=float) * np.asarray(current_A, dtype=float)
    if mask is not None:
        m = _mask(mask, t.size)
        t, p = t[m], p[m]
    out = {}
    for j, name in enumerate(JOINT_NAMES):
        out[name] = {
            "drawn_J": float(np.trapezoid(np.clip(p[:, j], 0.0, None), t)),
            "net_J": float(np.trapezoid(p[:, j], t)),
        }
    return out


def as_dict(metrics: dict[str, object]) -> dict[str, dict[str, float]]:
    """Dataclass metrics to plain dicts (for JSON)."""
    return {k: asdict(v) if hasattr(v, "__dataclass_fields__") else v for k, v in metrics.items()}  # type: ignore[arg-type]


def rmse_per_stride(t_s: np.ndarray, q_rad: np.ndarray, q_ref_rad: np.ndarray,
                    stride_s: float, t0_s: float = 0.0) -> np.ndarray:
    """RMSE of each whole stride, deg, shape (k, 2): stride i is the samples with
    ``t0 + i stride_s <= t < t0 + (i + 1) stride_s``; a stride with no sample is NaN, and the
    last, incomplete stride is left out."""
    t = _check(t_s, q_rad, q_ref_rad)
    if not (np.isfinite(stride_s) and stride_s > 0):
        raise ValueError(f"stride_s = {stride_s!r}: must be a finite number > 0")
    k = int(np.floor((t[-1] - t0_s) / stride_s + 1e-9)) if t.size else 0
    e2 = np.degrees(np.asarray(q_rad, dtype=float) - np.asarray(q_ref_rad, dtype=float)) ** 2
    out = np.full((max(k, 0), 2), np.nan)
    idx = np.floor((t - t0_s) / stride_s + 1e-9).astype(np.int64)
    for i in range(out.shape[0]):
        m = idx == i
        if m.any():
            out[i] = np.sqrt(e2[m].mean(axis=0))
    return out


def strides_to_reach(per_stride: np.ndarray, target: np.ndarray, start: int = 0) -> int | None:
    """The first stride (counted from 1 at ``start``) from which every stride of ``per_stride``
    (k, 2) up to its end is at or below ``target`` (2,) on both joints; None if none."""
    ok = np.all(per_stride[start:] <= np.asarray(target, dtype=float), axis=1)
    for i in range(ok.size):
        if ok[i:].all():
            return i + 1
    return None
