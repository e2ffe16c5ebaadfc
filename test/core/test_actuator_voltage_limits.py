"""Voltage command mode: the torque a voltage-limited drive delivers, in closed form.

A controller in voltage mode must saturate its torque demand to what the drive can deliver at
the joint's speed (supply clip, then current limit), or its anti-windup believes in torque
that never reaches the joint. ``voltage_mode_torque_range`` / ``voltage_mode_torque_limits``
give that range; ``motor_current`` (the plant's drive model) is the ground truth here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gpcleg_ros.core.actuator import (DEFAULT_MOTORS, DriveMode, motor_current,
                                      torque_to_voltage, voltage_mode_torque_limits,
                                      voltage_mode_torque_range, voltage_to_torque)

HIP, KNEE = DEFAULT_MOTORS
KB_R_HIP = HIP.back_emf_Vs * 150.0      # V s/rad at the joint
RKT_HIP = 150.0 * 0.0206                # N m/A
PEAK_HIP = RKT_HIP * 24.0               # 74.16 N m
VMAX = 36.0 * 0.95                      # 34.2 V


def test_voltage_to_torque_closed_form_and_inverse() -> None:
    # tau = r Kt (v - Kb r q') / R
    assert voltage_to_torque(HIP, 12.0, 2.0) == pytest.approx(
        RKT_HIP * (12.0 - KB_R_HIP * 2.0) / 0.21, rel=1e-12)
    for tau, w in [(0.0, 0.0), (30.0, -3.0), (-12.5, 6.0)]:
        for p in DEFAULT_MOTORS:
            assert voltage_to_torque(p, torque_to_voltage(p, tau, w), w) == \
                pytest.approx(tau, abs=1e-12)
    vv = voltage_to_torque(DEFAULT_MOTORS, [5.0, -7.0], [1.0, -2.0])
    assert vv[1] == voltage_to_torque(KNEE, -7.0, -2.0) and vv.shape == (2,)


def test_voltage_mode_torque_range_closed_form() -> None:
    # At rest the current limit binds on both sides (r Kt V / R = 503 N m > 74.16 N m).
    assert voltage_mode_torque_range(HIP, 0.0) == pytest.approx((-PEAK_HIP, PEAK_HIP))
    # At 10.5 rad/s back-EMF (32.3 V) leaves 1.9 V: hi = r Kt (V - Kb r q') / R = 27.3 N m;
    # braking towards -V the current limit still binds.
    hi = RKT_HIP * (VMAX - KB_R_HIP * 10.5) / 0.21
    assert 27.0 < hi < 27.5
    assert voltage_mode_torque_range(HIP, 10.5) == pytest.approx((-PEAK_HIP, hi), rel=1e-12)
    assert voltage_mode_torque_range(HIP, -10.5) == pytest.approx((-hi, PEAK_HIP), rel=1e-12)
    # Over-speed (back-EMF > V + R I_max: above 12.74 rad/s): the drive sits at the supply
    # limit opposing the back-EMF and (V - Kb r q')/R flows, beyond the current limit,
    # whatever the voltage: at 14 rad/s (43.1 V of back-EMF) -42.5 A, -131 N m.
    w_over = (VMAX + 0.21 * 24.0) / KB_R_HIP
    assert 12.7 < w_over < 12.8
    over = RKT_HIP * (VMAX - KB_R_HIP * 14.0) / 0.21
    assert -132.0 < over < -130.0
    assert voltage_mode_torque_range(HIP, 14.0) == pytest.approx((over, over), rel=1e-12)
    assert voltage_mode_torque_range(HIP, -14.0) == pytest.approx((-over, -over), rel=1e-12)
    with pytest.raises(ValueError, match="joint_velocity = nan"):
        voltage_mode_torque_range(HIP, math.nan)


@pytest.mark.parametrize("j", [0, 1])
def test_range_ends_are_what_the_drive_delivers(j: int) -> None:
    """The range ends are r Kt i at -V and +V (motor_current), and no voltage gets beyond."""
    p = DEFAULT_MOTORS[j]
    for w in np.linspace(-45.0, 45.0, 181):
        lo, hi = voltage_mode_torque_range(p, w)
        i_lo = motor_current(p, DriveMode.VOLTAGE, -p.voltage_limit_V, w)[0]
        i_hi = motor_current(p, DriveMode.VOLTAGE, p.voltage_limit_V, w)[0]
        assert lo == pytest.approx(p.torque_per_amp_Nm_A * i_lo, abs=1e-9)
        assert hi == pytest.approx(p.torque_per_amp_Nm_A * i_hi, abs=1e-9)
        for v in (-1e3, -5.0, 0.0, 5.0, 1e3):
            tau = p.torque_per_amp_Nm_A * motor_current(p, DriveMode.VOLTAGE, v, w)[0]
            assert lo - 1e-9 <= tau <= hi + 1e-9


def test_voltage_mode_torque_limits_intersect_or_collapse() -> None:
    hi_fast = RKT_HIP * (VMAX - KB_R_HIP * 10.5) / 0.21   # 27.3 N m
    assert voltage_mode_torque_limits(HIP, 0.0, -50.0, 50.0) == (-50.0, 50.0)
    assert voltage_mode_torque_limits(HIP, 10.5, -74.16, 74.16) == \
        pytest.approx((-74.16, hi_fast), rel=1e-12)
    # No overlap: the drive's torque nearest the controller's range is what is applied.
    assert voltage_mode_torque_limits(HIP, 10.5, 40.0, 74.16) == \
        pytest.approx((hi_fast, hi_fast), rel=1e-12)
    over = RKT_HIP * (VMAX - KB_R_HIP * 14.0) / 0.21     # -131 N m (over-speed)
    assert voltage_mode_torque_limits(HIP, 14.0, -50.0, 50.0) == \
        pytest.approx((over, over), rel=1e-12)
    assert voltage_mode_torque_limits(HIP, -14.0, -50.0, 50.0) == \
        pytest.approx((-over, -over), rel=1e-12)
    assert voltage_mode_torque_limits(HIP, 0.0) == pytest.approx((-PEAK_HIP, PEAK_HIP))


@pytest.mark.parametrize("j", [0, 1])
def test_clipped_demand_is_the_torque_the_drive_applies(j: int) -> None:
    """A demand saturated to the limits, converted to volts (then clipped to the supply as
    the nodes do), makes the drive produce exactly that torque: what the anti-windup holds is
    what reaches the joint. Random demands, speeds (up to over-speed) and controller limits."""
    p = DEFAULT_MOTORS[j]
    rng = np.random.default_rng(7)
    peak, vmax = p.peak_torque_Nm, p.voltage_limit_V
    for _ in range(2000):
        u = rng.uniform(-3.0, 3.0) * peak
        w = rng.uniform(-1.3, 1.3) * p.no_load_speed_rad_s
        u_min, u_max = sorted(rng.uniform(-1.2, 1.2, 2) * peak)
        lo, hi = voltage_mode_torque_limits(p, w, u_min, u_max)
        assert lo <= hi
        tau_cmd = min(max(u, lo), hi)
        v = torque_to_voltage(p, tau_cmd, w)
        v = min(max(v, -vmax), vmax)
        tau = p.torque_per_amp_Nm_A * motor_current(p, DriveMode.VOLTAGE, v, w)[0]
        assert tau == pytest.approx(tau_cmd, abs=1e-9 * peak), (u, w, u_min, u_max)
        # ...and it is the controller's clamp followed by the drive's.
        d_lo, d_hi = voltage_mode_torque_range(p, w)
        assert tau_cmd == pytest.approx(min(max(min(max(u, u_min), u_max), d_lo), d_hi),
                                        abs=1e-12 * peak)


@pytest.mark.parametrize("j", [0, 1])
def test_motor_current_is_the_plants_current(j: int) -> None:
    """core.actuator.motor_current and the plant's inlined drive model (LegPlant._motor) give
    the same current and voltage in both modes, at every speed up to over-speed and with any
    command: the controllers' limits (built on motor_current) describe the drive the plant
    emulates."""
    from gpcleg_ros.core.plant import LegPlant
    p = DEFAULT_MOTORS[j]
    for mode in (DriveMode.TORQUE, DriveMode.VOLTAGE):
        plant = LegPlant(mode=mode)
        scale = p.peak_torque_Nm if mode is DriveMode.TORQUE else p.voltage_limit_V
        for w in np.linspace(-1.5, 1.5, 61) * p.no_load_speed_rad_s:
            for c in (-3.0, -1.0, -0.2, 0.0, 0.4, 1.0, 3.0):
                plant._cmd = (c * scale, c * scale)
                i_p, v_p, _ = plant._motor(j, w)
                i_a, v_a, _ = motor_current(p, mode, c * scale, w)
                assert i_p == pytest.approx(i_a, rel=1e-12, abs=1e-12), (mode, w, c)
                assert v_p == pytest.approx(v_a, rel=1e-12, abs=1e-9), (mode, w, c)
                assert abs(v_a) <= p.voltage_limit_V * (1 + 1e-12)
