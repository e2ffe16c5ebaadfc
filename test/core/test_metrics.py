"""Metrics against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from gpcleg_ros.core.metrics import command_metrics, command_increment_rms, electrical_energy_J, tracking_metrics


def test_tracking_metrics_sine_error() -> None:
    t = np.linspace(0.0, 2.0, 200001)
    amp = np.radians([2.0, 4.0])
    ref = np.zeros((t.size, 2))
    q = np.sin(2 * np.pi * t)[:, None] * amp
    m = tracking_metrics(t, q, ref, from_s=1.0)
    for j, name in enumerate(("hip", "knee")):
        assert m[name].rmse_deg == pytest.approx(np.degrees(amp[j]) / np.sqrt(2), rel=1e-4)
        assert m[name].max_abs_deg == pytest.approx(np.degrees(amp[j]), rel=1e-6)
        assert m[name].iae_rad_s == pytest.approx(2 * amp[j] / np.pi, rel=1e-4)  # 1 s of |sin|


def test_energy_constant_power() -> None:
    t = np.linspace(0, 3.0, 31)
    v = np.column_stack([np.full(31, 12.0), np.full(31, -6.0)])
    i = np.column_stack([np.full(31, 2.0), np.full(31, 1.0)])
    e = electrical_energy_J(t, v, i)
    assert e["hip"]["drawn_J"] == pytest.approx(72.0)
    assert e["knee"]["drawn_J"] == 0.0 and e["knee"]["net_J"] == pytest.approx(-18.0)


def test_command_metrics_and_noise() -> None:
    rng = np.random.default_rng(3)
    u = np.column_stack([np.sin(np.linspace(0, 6, 100000)) * 10, rng.normal(0, 2.0, 100000)])
    m = command_metrics(u)
    assert m["hip"].peak == pytest.approx(10.0, rel=1e-3)
    assert m["knee"].rms == pytest.approx(2.0, rel=0.02)
    assert m["knee"].increment_rms == pytest.approx(2.0, rel=0.02)
    assert m["hip"].increment_rms < 1e-3
    assert command_increment_rms(np.ones(5)) == 0.0


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match="shape"):
        tracking_metrics(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 2)))


def test_rmse_per_stride_against_sines_of_growing_amplitude() -> None:
    from gpcleg_ros.core.metrics import rmse_per_stride

    stride = 1.1
    t = np.arange(0.0, 3.5, 1e-4)            # 3 whole strides and part of a fourth
    k = np.floor(t / stride)
    amp = np.radians(1.0 + k)                 # stride i: amplitude (i + 1) deg
    e = np.column_stack([amp * np.sin(2 * np.pi * 10 * t), 2 * amp * np.cos(2 * np.pi * 10 * t)])
    per = rmse_per_stride(t, e, np.zeros_like(e), stride)
    assert per.shape == (3, 2)                # the incomplete stride is left out
    for i in range(3):
        assert per[i, 0] == pytest.approx((i + 1) / np.sqrt(2), rel=1e-3)
        assert per[i, 1] == pytest.approx(2 * (i + 1) / np.sqrt(2), rel=1e-3)
    with pytest.raises(ValueError, match="stride_s"):
        rmse_per_stride(t, e, e, 0.0)


def test_strides_to_reach_counts_until_every_later_stride_is_below() -> None:
    from gpcleg_ros.core.metrics import strides_to_reach

    per = np.array([[5, 5], [3, 1], [1, 1], [2, 1], [1, 1], [1, 0.5]], dtype=float)
    assert strides_to_reach(per, np.array([1.5, 1.5])) == 5     # stride 4 is above again
    assert strides_to_reach(per, np.array([2.5, 1.5])) == 3
    assert strides_to_reach(per, np.array([0.1, 0.1])) is None
    assert strides_to_reach(per, np.array([1.5, 1.5]), start=4) == 1
