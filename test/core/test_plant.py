"""LegPlant: integration accuracy, energy, stick-slip, hard stops, safe state, input checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import simpson, solve_ivp

from gpcleg_ros.core.actuator import DEFAULT_MOTORS, DriveMode
from gpcleg_ros.core.leg import (
    JOINT_LIMITS_RAD, LegParams, coriolis, gravity, mass_matrix, potential_energy, regressor,
)
from gpcleg_ros.core.plant import LegPlant, PlantError
from gpcleg_ros.core.sensors import SensorParams


RTOL = 1e-10  # solve_ivp reference tolerance (DOP853)
NO_LIMITS = np.array([[-1e3, 1e3], [-1e3, 1e3]])
EXACT = SensorParams(enabled=False)
JR = np.array([m.reflected_inertia_kgm2 for m in DEFAULT_MOTORS])
DR = np.array([m.reflected_damping_Nms for m in DEFAULT_MOTORS])
RKT = np.array([m.torque_per_amp_Nm_A for m in DEFAULT_MOTORS])
KBR = np.array([m.back_emf_Vs * m.gear_ratio for m in DEFAULT_MOTORS])
RES = np.array([m.resistance_ohm for m in DEFAULT_MOTORS])


def _commands(n: int, mode: DriveMode) -> np.ndarray:
    """Smooth, within-limits command sequence (N m or V), piecewise constant per period."""
    k = np.arange(n)
    # voltage mode: R = 0.21 ohm, so a few volts already drive ~15 A
    scale = np.array([12.0, 3.0]) if mode is DriveMode.TORQUE else np.array([3.0, 1.5])
    return scale * np.stack([np.sin(0.09 * k) + 0.3 * np.sin(0.31 * k),
                             np.cos(0.13 * k) + 0.4 * np.sin(0.5 * k)], -1)


@pytest.mark.parametrize("mode", [DriveMode.TORQUE, DriveMode.VOLTAGE])
def test_matches_solve_ivp_without_coulomb_or_limits(mode: DriveMode) -> None:
    leg = LegParams(fc1_Nm=0.0, fc2_Nm=0.0)
    phi = leg.phi()
    b = phi[5:7]
    q0, dq0 = np.array([0.4, -0.6]), np.array([1.0, -1.0])
    imax = np.array([m.current_limit_A for m in DEFAULT_MOTORS])
    plant = LegPlant(leg=leg, sensors=EXACT, dt_s=0.01, mode=mode, q0_rad=q0, dq0_rad_s=dq0,
                     joint_limits_rad=NO_LIMITS)

    def rhs(_t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        q, dq = x[:2], x[2:]
        # closed form of the drive within its limits: torque mode tau = u; voltage mode
        # tau = r Kt (v - Kb r q') / R
        tau = u if mode is DriveMode.TORQUE else RKT * (u - KBR * dq) / RES
        assert np.all(np.abs(tau / RKT) < imax)      # the closed form holds only unsaturated
        a = mass_matrix(phi, q) + np.diag(JR)
        n = tau - coriolis(phi, q, dq) @ dq - gravity(phi, q) - (b + DR) * dq
        return np.concatenate([dq, np.linalg.solve(a, n)])

    x = np.concatenate([q0, dq0])
    err = 0.0
    for u in _commands(100, mode):
        s = plant.step(u)
        assert not s.saturated.any()
        x = solve_ivp(rhs, (0.0, 0.01), x, args=(u,), method="DOP853", rtol=RTOL, atol=1e-12).y[:, -1]
        err = max(err, np.abs(x - np.concatenate([s.q_rad, s.dq_rad_s])).max())
    # RK4 truncation, ~h^4 lambda^5 t / 120: torque mode ~1e-11; voltage mode has the electrical
    # damping r^2 Kt Kb / (R A) ~ 43 1/s, (5e-4)^4 43^5 / 120 ~ 8e-8 per second
    assert err < (1e-9 if mode is DriveMode.TORQUE else 1e-7)
    assert plant.time_s == pytest.approx(1.0, abs=1e-12)


def test_effort_is_link_torque_and_stage1_recovers_phi_exactly() -> None:
    plant = LegPlant(sensors=EXACT, dt_s=0.001, q0_rad=(0.2, -0.3))
    rows, eff = [], []
    k = np.arange(3000)
    u = np.stack([15 * np.sin(2 * np.pi * 0.7 * k * 1e-3) + 8 * np.sin(2 * np.pi * 2.3 * k * 1e-3),
                  3 * np.sin(2 * np.pi * 1.1 * k * 1e-3) + 2 * np.cos(2 * np.pi * 3.7 * k * 1e-3)], -1)
    for uk in u:
        s = plant.step(uk)
        assert np.all(s.q_rad >= JOINT_LIMITS_RAD[:, 0]) and np.all(s.q_rad <= JOINT_LIMITS_RAD[:, 1])
        # the identity needs sgn(q') to be the friction that acts: skip stuck or stopped samples
        if np.all(s.dq_rad_s != 0) and not s.at_limit.any():
            rows.append(regressor(s.q_rad, s.dq_rad_s, s.ddq_rad_s2))
            eff.append(s.effort_Nm)
        # effort = motor torque minus rotor inertia and rotor friction
        np.testing.assert_allclose(s.effort_Nm, RKT * s.current_A - JR * s.ddq_rad_s2 - DR * s.dq_rad_s,
                                   atol=1e-12)
    y = np.concatenate(rows)
    e = np.concatenate(eff)
    assert len(rows) > 2000
    phi_hat = np.linalg.lstsq(y, e, rcond=None)[0]
    np.testing.assert_allclose(phi_hat, LegParams().phi(), rtol=1e-8)
    assert np.abs(y @ LegParams().phi() - e).max() < 1e-9


def test_energy_conserved_without_friction_or_motor_damping() -> None:
    leg = LegParams(b1_Nms=0.0, b2_Nms=0.0, fc1_Nm=0.0, fc2_Nm=0.0)
    motors = tuple(dataclasses.replace(m, viscous_friction_Nms=0.0) for m in DEFAULT_MOTORS)
    plant = LegPlant(leg=leg, motors=motors, sensors=EXACT, dt_s=0.01, q0_rad=(0.8, -1.0),
                     dq0_rad_s=(0.5, 1.0), joint_limits_rad=NO_LIMITS)
    phi = leg.phi()

    def energy(s) -> float:
        # rotor kinetic energy included: T = 0.5 q'^T (M + diag(r^2 Jm)) q'
        a = mass_matrix(phi, s.q_rad) + np.diag(JR)
        return 0.5 * s.dq_rad_s @ a @ s.dq_rad_s + potential_energy(phi, s.q_rad)

    e0 = energy(plant.state)
    dev = 0.0
    swing = 0.0
    for _ in range(300):                       # 3 s: several swings of both links
        s = plant.step([0.0, 0.0])             # zero torque command: zero current, no EMF drag
        assert s.current_A.tolist() == [0.0, 0.0]
        dev = max(dev, abs(energy(s) - e0))
        swing = max(swing, abs(s.dq_rad_s).max())
    assert swing > 3.0
    # RK4 at 0.5 ms: measured drift ~1e-12 J on an energy scale of ~15 J; tolerance 1e-9 J
    assert dev < 1e-9


def test_stick_below_breakaway_holds_exactly_still() -> None:
    phi = LegParams().phi()
    q0 = np.array([0.3, -0.4])
    plant = LegPlant(dt_s=0.001, q0_rad=q0)
    # gravity compensated plus a net torque below the Coulomb levels (1.0 and 0.75 N m)
    cmd = gravity(phi, q0) + np.array([0.8, -0.6])
    for _ in range(500):
        s = plant.step(cmd)
        np.testing.assert_array_equal(s.q_rad, q0)
        np.testing.assert_array_equal(s.dq_rad_s, [0.0, 0.0])
        np.testing.assert_array_equal(s.ddq_rad_s2, [0.0, 0.0])
    np.testing.assert_allclose(s.effort_Nm, cmd, atol=1e-12)   # the rotor is at rest
    # just above breakaway at the hip: it slips in the pushed direction, the knee may stay
    cmd = gravity(phi, q0) + np.array([1.2, 0.0])
    for _ in range(100):
        s = plant.step(cmd)
    assert s.q_rad[0] > q0[0] and s.dq_rad_s[0] > 0


def test_comes_to_rest_without_chatter() -> None:
    plant = LegPlant(sensors=EXACT, dt_s=0.01, q0_rad=(0.25, -0.3), dq0_rad_s=(0.0, 1.5))
    w = np.array([plant.step([0.0, 0.0]).dq_rad_s for _ in range(600)])
    flips = (np.diff(np.sign(w), axis=0) != 0).sum(0)
    assert flips.max() < 20                  # a few damped swings, not a flip every step
    moving = np.nonzero(np.any(w != 0.0, axis=1))[0]
    assert moving.max() < 400                # at rest after 4 s ...
    np.testing.assert_array_equal(w[400:], 0.0)   # ... exactly, and it stays there


@pytest.mark.parametrize("substep_s", [0.0005, 0.001])
def test_sliding_joint_stops_at_exactly_zero_velocity(substep_s: float) -> None:
    # Hanging leg (gravity ~0) sliding against Coulomb + viscous friction: the first sample
    # whose velocity sign differs from the start must be exactly 0 (no overshoot into reverse
    # motion), and the joint must stay at 0 (the torques left are below breakaway).
    dq0 = np.array([0.13, -0.31])
    plant = LegPlant(sensors=EXACT, dt_s=0.001, substep_s=substep_s, q0_rad=(0.0, 0.0),
                     dq0_rad_s=dq0)
    w = np.array([plant.step([0.0, 0.0]).dq_rad_s for _ in range(600)])
    for j in range(2):
        changed = np.nonzero(np.sign(w[:, j]) != np.sign(dq0[j]))[0]
        assert changed.size > 0
        np.testing.assert_array_equal(w[changed[0]:, j], 0.0)


@pytest.mark.parametrize("mode, cmd", [(DriveMode.TORQUE, (200.0, -100.0)),
                                       (DriveMode.TORQUE, (-200.0, 100.0)),
                                       (DriveMode.VOLTAGE, (40.0, -40.0))])
def test_hard_stops_never_exceeded(mode: DriveMode, cmd: tuple[float, float]) -> None:
    lo, hi = JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1]
    plant = LegPlant(sensors=EXACT, dt_s=0.001, mode=mode, q0_rad=(0.1, -0.2))
    for _ in range(1500):
        s = plant.step(cmd)
        assert np.all(s.q_rad >= lo) and np.all(s.q_rad <= hi)
    assert s.at_limit.all()
    np.testing.assert_array_equal(s.dq_rad_s, [0.0, 0.0])
    expected = np.where(np.array(cmd) > 0, hi, lo)
    np.testing.assert_array_equal(s.q_rad, expected)
    # released by a reversed command, it leaves the stop (30 ms: before reaching the other one)
    for _ in range(30):
        s = plant.step(-np.array(cmd))
    assert not s.at_limit.any()
    assert np.all(np.abs(s.q_rad - expected) > 0.01)


def test_safe_state_brakes_with_shorted_windings() -> None:
    leg = LegParams(fc1_Nm=0.0, fc2_Nm=0.0)
    phi = leg.phi()
    d = phi[5:7] + DR + np.array([m.braking_damping_Nms for m in DEFAULT_MOTORS])
    plant = LegPlant(leg=leg, sensors=EXACT, dt_s=0.001, q0_rad=(0.0, -0.5), dq0_rad_s=(3.0, -6.0),
                     joint_limits_rad=NO_LIMITS)

    def energy(s) -> float:
        a = mass_matrix(phi, s.q_rad) + np.diag(JR)
        return 0.5 * s.dq_rad_s @ a @ s.dq_rad_s + potential_energy(phi, s.q_rad)

    e0 = energy(plant.state)
    power = [plant.state.dq_rad_s**2 @ d]
    for _ in range(100):
        # a large torque command is ignored while safe: the drive applies 0 V
        s = plant.step([50.0, 15.0], safe=[True, True])
        np.testing.assert_array_equal(s.voltage_V, [0.0, 0.0])
        np.testing.assert_allclose(s.current_A, -KBR * s.dq_rad_s / RES, rtol=1e-12)
        assert not s.saturated.any()
        power.append(s.dq_rad_s**2 @ d)
    # dE/dt = -q'^T D q', D = joint + rotor viscous + electrical braking r^2 Kt Kb / R
    dissipated = simpson(power, dx=0.001)     # O(h^4): ~1e-7 relative at h lambda ~ 0.08
    assert e0 - energy(s) == pytest.approx(dissipated, rel=1e-5)
    # the braking is strong: knee 5.0 N m s/rad on ~0.12 kg m^2 -> speed /e in ~25 ms
    assert abs(s.dq_rad_s[1]) < 0.05 * 6.0
    # the other joint keeps its drive when only one is safe
    s = plant.step([5.0, 0.0], safe=[False, True])
    assert s.current_A[0] == pytest.approx(5.0 / RKT[0]) and s.voltage_V[1] == 0.0


def test_rejects_non_finite_and_malformed_commands() -> None:
    plant = LegPlant(dt_s=0.01)
    before = plant.state
    with pytest.raises(ValueError, match=r"hip.*nan"):
        plant.step(np.array([np.nan, 0.0]))
    with pytest.raises(PlantError, match=r"knee.*inf"):
        plant.step([0.0, np.inf])
    with pytest.raises(PlantError, match="2 numbers"):
        plant.step([1.0, 2.0, 3.0])
    with pytest.raises(PlantError, match="safe"):
        plant.step([0.0, 0.0], safe=[True])
    assert plant.state is before and plant.time_s == 0.0


def test_configuration_is_validated() -> None:
    with pytest.raises(PlantError, match="integer multiple"):
        LegPlant(dt_s=0.001, substep_s=0.0003)
    LegPlant(dt_s=0.01, substep_s=0.00025)
    with pytest.raises(PlantError, match=r"q0_rad\[knee\]"):
        LegPlant(q0_rad=(0.0, 0.5))                     # 28.6 deg of knee hyperextension
    with pytest.raises(PlantError, match="mode"):
        LegPlant(mode="current")


def test_deterministic_with_seed_and_reset() -> None:
    cmds = _commands(200, DriveMode.TORQUE)

    def run(plant: LegPlant) -> np.ndarray:
        return np.array([np.concatenate([plant.step(u).q_rad, plant.measure().q_rad,
                                         plant.measure().dq_rad_s, plant.measure().effort_Nm])
                         for u in cmds])

    a = run(LegPlant(dt_s=0.001, seed=7, q0_rad=(0.1, -0.2)))
    b = run(LegPlant(dt_s=0.001, seed=7, q0_rad=(0.1, -0.2)))
    c = run(LegPlant(dt_s=0.001, seed=8, q0_rad=(0.1, -0.2)))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[:, :2], c[:, :2])          # same physics
    assert not np.array_equal(a[:, 2:], c[:, 2:])              # different sensor noise
    p = LegPlant(dt_s=0.001, seed=7, q0_rad=(0.1, -0.2))
    run(p)
    p.reset((0.1, -0.2))
    np.testing.assert_array_equal(run(p), a)
    # measure() is one reading per period: repeated calls agree
    assert p.measure() is p.measure()


# ---------------------------------------------------------------- input types (regressions)
# Before: float() and indexing turned some non-numeric input into two numbers ("12" -> [1, 2],
# b"12" -> [49, 50], ["1", "2"] -> [1, 2], a dict, booleans) and bool() any safe flag ("ab",
# 0.5); each must be refused by name, leaving the plant as it was.
_BAD_COMMANDS = {
    "str": "12", "bytes": b"12", "bytearray": bytearray(b"12"), "str list": ["1", "2"],
    "str array": np.array(["1", "2"]), "dict": {0: 1.0, 1: 2.0}, "bool list": [True, False],
    "bool array": np.array([True, False]), "None": None, "scalar": 3.0,
    "(2, 1) array": np.ones((2, 1)), "(1, 2) array": np.ones((1, 2)), "3 values": [1.0, 2.0, 3.0],
    "None element": [1.0, None], "complex": [1j, 0.0], "array element": [np.ones(2), 1.0],
    "object array": np.array([1.0, "x"], dtype=object),
}


def _twins(mode: DriveMode = DriveMode.TORQUE) -> tuple[LegPlant, LegPlant]:
    a, b = (LegPlant(dt_s=0.001, mode=mode, q0_rad=(0.2, -0.3)) for _ in range(2))
    for p in (a, b):
        p.step([3.0, -1.0])
    return a, b


def _assert_same_next_period(a: LegPlant, b: LegPlant) -> None:
    sa, sb = a.step([1.0, -0.5]), b.step([1.0, -0.5])
    for name in ("q_rad", "dq_rad_s", "effort_Nm", "voltage_V", "current_A"):
        np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name))


@pytest.mark.parametrize("bad", list(_BAD_COMMANDS.values()), ids=list(_BAD_COMMANDS))
def test_rejects_non_numeric_command_by_name(bad) -> None:
    a, b = _twins()
    before, t_before = a.state, a.time_s
    with pytest.raises(PlantError, match=r"^command(\[(hip|knee)\])? = ") as exc:
        a.step(bad)
    assert isinstance(exc.value, ValueError)
    assert a.state is before and a.time_s == t_before
    _assert_same_next_period(a, b)


@pytest.mark.parametrize("bad", ["ab", "10", b"\x00\x01", [None, "x"], np.array([0.5, 2.0]),
                                 [2, 0], [0.0, 1.0], [True], (True, False, True), {0: True},
                                 np.array([[True, False]]), 1])
def test_rejects_malformed_safe_by_name(bad) -> None:
    a, b = _twins()
    before = a.state
    with pytest.raises(PlantError, match=r"^safe(\[(hip|knee)\])? = "):
        a.step([0.0, 0.0], safe=bad)
    assert a.state is before
    _assert_same_next_period(a, b)


@pytest.mark.parametrize("mode", [DriveMode.TORQUE, DriveMode.VOLTAGE])
def test_accepts_every_numeric_command_form_identically(mode: DriveMode) -> None:
    """Float64 arrays, lists and tuples (the fast path) and the other real-number forms all
    give the same period, bit for bit."""
    import array
    import collections

    forms = [np.array([2.0, -1.0]), [2.0, -1.0], (2.0, -1.0), np.array([2, -1]),
             np.array([2.0, -1.0], dtype=np.float32), np.array([2.0, -1.0], dtype=">f8"),
             np.array([2.0, 9.0, -1.0])[::2], [np.float64(2.0), -1], (2, -1),
             [np.array(2.0), np.int8(-1)], array.array("d", [2.0, -1.0]),
             collections.deque([2.0, -1.0]), np.array([2.0, -1], dtype=object)]
    safes = [None, [False, False], (False, False), np.array([False, False]), [0, 0],
             (np.False_, False)]
    ref = None
    for k, form in enumerate(forms):
        p = LegPlant(dt_s=0.001, mode=mode, q0_rad=(0.2, -0.3))
        s = p.step(form, safes[k % len(safes)])
        got = np.concatenate([s.q_rad, s.dq_rad_s, s.voltage_V, s.current_A])
        if ref is None:
            ref = got
        np.testing.assert_array_equal(got, ref, err_msg=repr(form))
    # and a numeric safe form is honoured, not just accepted
    p = LegPlant(dt_s=0.001, mode=mode, q0_rad=(0.2, -0.3))
    assert p.step([2.0, -1.0], np.array([True, False])).voltage_V[0] == 0.0
    assert p.step([2.0, -1.0], [0, 1]).voltage_V.tolist()[1] == 0.0


def test_reset_and_constructor_refuse_non_numeric_input_by_name() -> None:
    p = LegPlant(dt_s=0.01)
    before = p.state
    for args, name in [((["0.1", "0.2"],), r"q0_rad\[hip\]"), (("12",), "q0_rad"),
                       (((0.0, 0.0), b"00"), "dq0_rad_s"), (((0.0, 0.0), (0.0, 0.0), "1"), "time_s"),
                       (((0.0, 0.0), (0.0, 0.0), True), "time_s"), ((None,), "q0_rad")]:
        with pytest.raises(PlantError, match=f"^{name}"):
            p.reset(*args)
        assert p.state is before
    with pytest.raises(PlantError, match="q0_rad"):
        LegPlant(q0_rad="00")
    with pytest.raises(PlantError, match="joint_limits_rad"):
        LegPlant(joint_limits_rad=[["-1", "1"], ["-1", "0"]])
