"""core/jit.py: the kernels compiled by numba give the numbers of the pure-Python path, bit for
bit, and GPCLEG_JIT selects the path.

numba is in requirements-test.txt (the [fast] extra): these tests need it, since comparing the
two paths is their point."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

# Everything the kernels compute, in one script run once per path: the closed loop at 1 kHz
# (1 kHz design, feedforward, sensor noise) and at 100 Hz (the paper's design), the plant
# driven by random torques and voltages with safe-state toggles into the stops, and a GPC+I
# and a PID stepped into saturation and with step_applied.
_SCRIPT = r"""
import sys
from dataclasses import replace
import numpy as np
from gpcleg_ros.core import jit
from gpcleg_ros.core.actuator import DriveMode
from gpcleg_ros.core.closed_loop import Feedforward, simulate
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.gpc import FAST_GPC, PAPER_GPC, GpcIController
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.core.pid import PidController, PidParams
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams

out = {}
for rate, design in ((1000.0, FAST_GPC), (100.0, PAPER_GPC)):
    ctls = [GpcIController(design[j][0], replace(design[j][1], u_min=-60.0, u_max=60.0))
            for j in ("hip", "knee")]
    ff = (Feedforward(LegParams().phi(), (design["hip"][0], design["knee"][0]))
          if rate == 1000.0 else None)
    res = simulate(ctls, LegPlant(dt_s=1.0 / rate, sensors=SensorParams()), GaitReference(),
                   2.0, ff)
    for f in ("q_meas_rad", "q_true_rad", "command", "effort_Nm", "voltage_V", "current_A",
              "saturated"):
        out[f"loop{int(rate)}_{f}"] = getattr(res, f)
rng = np.random.default_rng(5)
for mode, scale in ((DriveMode.TORQUE, 80.0), (DriveMode.VOLTAGE, 60.0)):
    p = LegPlant(dt_s=0.001, mode=mode, sensors=SensorParams(), q0_rad=(0.2, -0.3), seed=3)
    rows = []
    for k in range(4000):
        c = rng.standard_normal(2) * scale * (k % 700 < 350)
        s = p.step(c, [k % 1500 > 1300, k % 1100 > 1000])
        m = p.measure()
        rows.append(np.concatenate([[s.time_s], s.q_rad, s.dq_rad_s, s.ddq_rad_s2, s.effort_Nm,
                                    s.voltage_V, s.current_A, s.saturated, s.at_limit,
                                    m.q_rad, m.dq_rad_s, m.effort_Nm]))
    out[f"drive_{mode.value}"] = np.array(rows)
pid = PidController(PidParams(sample_time_s=0.001, kp=300.0, ki=50.0, kd=10.0, n_filter=50.0,
                              u_min=-5.0, u_max=5.0))
g = GpcIController(FAST_GPC["knee"][0], replace(FAST_GPC["knee"][1], u_min=-5.0, u_max=5.0))
w = np.sin(np.arange(200) * 0.01)
rows = []
for k in range(2000):
    y = 0.3 * np.sin(k * 0.003) + 0.01 * rng.standard_normal()
    win = np.roll(w, -k)[:101] * 0.5
    a = g.step(y, win, 0.1 * np.cos(k * 0.01)) if k % 97 else g.step_applied(y, win, 0.0, 1.5)
    b = pid.step(y, win[:2], 0.0)
    rows.append([a.u, a.saturated, a.u_feedback, a.u_integral, b.u, b.saturated,
                 b.u_feedback, b.u_integral])
out["controllers"] = np.array(rows)
np.savez(sys.argv[1], backend=np.array(jit.BACKEND), **out)
"""


def _run(setting: str, path: Path) -> dict[str, np.ndarray]:
    env = {**os.environ, "GPCLEG_JIT": setting}
    subprocess.run([sys.executable, "-c", _SCRIPT, str(path)], env=env, check=True,
                   timeout=600)
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def test_the_compiled_kernels_give_the_pure_python_numbers_bit_for_bit(tmp_path: Path) -> None:
    """Closed loops at 1 kHz and 100 Hz, both drive modes with safe states and stops, and the
    controllers in and out of saturation: every number equal, compiled and not."""
    py = _run("off", tmp_path / "py.npz")
    nb = _run("on", tmp_path / "nb.npz")
    assert str(py.pop("backend")) == "python"
    assert str(nb.pop("backend")).startswith("numba ")
    # the run exercises what it claims to: saturation, the stops, stuck joints
    drive = py["drive_torque"]
    assert drive[:, 13:15].any() and drive[:, 15:17].any() and (drive[:, 3:5] == 0.0).any()
    assert py["drive_voltage"][:, 13:15].any() and py["controllers"][:, 1].any()
    assert py.keys() == nb.keys()
    differ = [k for k in py if not np.array_equal(py[k], nb[k])]
    assert not differ, {k: float(np.max(np.abs(py[k].astype(float) - nb[k].astype(float))))
                        for k in differ}


def test_kernels_equal_their_python_functions_at_the_drive_limits() -> None:
    """motor() in every drive kind from standstill to twice the no-load speed and beyond the
    current and voltage limits, compiled against its own Python function."""
    from gpcleg_ros.core import jit, plant_kernels as kern
    from gpcleg_ros.core.actuator import DEFAULT_MOTORS

    assert jit.ENABLED, "numba is required here (requirements-test.txt, the [fast] extra)"
    for m in DEFAULT_MOTORS:
        kb_r = m.back_emf_Vs * m.gear_ratio
        for kind, scale in ((kern.SAFE, 1.0), (kern.TORQUE, m.peak_torque_Nm),
                            (kern.VOLTAGE, m.voltage_limit_V)):
            for w in np.linspace(-2.0, 2.0, 41) * m.no_load_speed_rad_s:
                for c in (-3.0, -1.0, -0.3, 0.0, 0.5, 1.0, 3.0):
                    args = (kind, kb_r * float(w), m.resistance_ohm, c * scale,
                            m.torque_per_amp_Nm_A, m.voltage_limit_V, m.current_limit_A)
                    assert kern.motor(*args) == kern.motor.py_func(*args), args


def test_sensor_noise_blocks_are_the_per_sample_stream() -> None:
    """The sensors draw their normals a block at a time; the samples equal the closed form
    computed from four draws per sample of the same seed (across several block refills)."""
    from gpcleg_ros.core.sensors import NOISE_BLOCK, SensorParams, Sensors

    p = SensorParams()
    n = 3 * NOISE_BLOCK // 4 + 17
    t = np.arange(n) * 1e-3
    q = np.column_stack([0.5 * np.sin(3.0 * t), -0.8 * np.sin(5.0 * t)])
    e = np.column_stack([10.0 * np.cos(2.0 * t), 2.0 * np.cos(4.0 * t)])
    s = Sensors(p, dt_s=1e-3, seed=11)
    got = np.array([s.sample_floats(*q[k], *e[k]) for k in range(n)])
    z = np.random.default_rng(11).standard_normal((n, 4))
    step = p.angle_step_rad
    q_m = np.round((q + p.angle_noise_std_rad * z[:, :2]) / step) * step
    e_m = e + p.effort_std() * z[:, 2:]
    np.testing.assert_array_equal(got[:, 0:2], q_m)
    np.testing.assert_array_equal(got[:, 4:6], e_m)


def test_gpcleg_jit_selects_the_path_and_refuses_a_typo() -> None:
    """off: the pure-Python path; a value that is not auto / on / off: ImportError naming it."""
    code = "from gpcleg_ros.core import jit; print(jit.BACKEND, jit.ENABLED)"
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "GPCLEG_JIT": "off"},
                         capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.split() == ["python", "False"]
    bad = subprocess.run([sys.executable, "-c", code], env={**os.environ, "GPCLEG_JIT": "fast"},
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "GPCLEG_JIT = 'fast'" in bad.stderr
    # the plant runs on the pure path too (the package does not need numba)
    code = ("from gpcleg_ros.core.plant import LegPlant; import json; "
            "p = LegPlant(dt_s=0.001); s = p.step([1.0, 0.5]); print(json.dumps(s.q_rad.tolist()))")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "GPCLEG_JIT": "off"},
                         capture_output=True, text=True, check=True, timeout=120)
    assert len(json.loads(out.stdout)) == 2


def test_warm_up_compiles_every_signature_the_loop_uses() -> None:
    """jit.warm_up (every node calls it at construction) leaves nothing to compile in the
    loop: after it, the closed loop at 1 kHz with feedforward, the plant in both drive modes
    and the controllers add no signature to any kernel (a compile inside a realtime step
    would stall it for seconds)."""
    code = r"""
import numpy as np
from dataclasses import replace
from gpcleg_ros.core import jit, plant_kernels as pk, sensors, gpc, leg
from gpcleg_ros.core.actuator import DriveMode
from gpcleg_ros.core.closed_loop import Feedforward, simulate
from gpcleg_ros.core.gait import GaitReference
from gpcleg_ros.core.plant import LegPlant
from gpcleg_ros.core.sensors import SensorParams
assert jit.ENABLED
kernels = [pk.motor, pk.net, pk.modes, pk.period, sensors._sample, gpc._gpc_kernel,
           leg.inverse_dynamics_point, leg.feedforward_point]
assert jit.warm_up() > 0.0 and jit.warm_up() == 0.0
before = [len(k.signatures) for k in kernels]
ctls = [gpc.GpcIController(gpc.FAST_GPC[j][0], replace(gpc.FAST_GPC[j][1], u_min=-60, u_max=60))
        for j in ("hip", "knee")]
ff = Feedforward(leg.LegParams().phi(), (gpc.FAST_GPC["hip"][0], gpc.FAST_GPC["knee"][0]))
simulate(ctls, LegPlant(dt_s=0.001, sensors=SensorParams()), GaitReference(), 0.3, ff)
for mode in (DriveMode.TORQUE, DriveMode.VOLTAGE):
    p = LegPlant(dt_s=0.01, mode=mode, sensors=SensorParams(enabled=False))
    p.step(np.array([3.0, -1.0]), np.array([True, False]))
    p.measure()
gpc.feedforward_command(tuple(leg.LegParams().phi().tolist()), gpc.FAST_GPC["knee"][0], 1,
                        np.zeros((101, 2))[:, :], 0.001)
after = [len(k.signatures) for k in kernels]
print(before, after)
assert after == before, (before, after)
"""
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "GPCLEG_JIT": "on"},
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
