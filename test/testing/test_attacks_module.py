"""gpcleg_ros.testing.attacks without a graph: the bad messages are what they claim to be, the
typo'd file has exactly its typos, and the observer's judgement works on known traffic."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.context import Context

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.testing import attacks as at

CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper_100hz.yaml"
STAMP = 1_700_000_000 * cv.NS_PER_S


def _genuine(n: int = 41) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * 0.02
    return np.stack([0.3 * np.sin(t), -0.5 + 0.2 * np.cos(t)], axis=1), \
        np.stack([0.3 * np.cos(t), -0.2 * np.sin(t)], axis=1)


@pytest.mark.parametrize("kind", at.REFERENCE_KINDS)
def test_bad_references_are_well_formed_messages_with_the_claimed_defect(kind) -> None:
    pos, vel = _genuine()
    msg = at.bad_reference(kind, STAMP, pos, vel)
    assert msg.header.frame_id == at.ATTACK_FRAME
    assert cv.time_to_ns(msg.header.stamp) == STAMP
    # Every one passes today's message rules (finite, increasing times, names present):
    # the defect is in the plausibility, which the nodes must check.
    seg = cv.read_trajectory(msg, JOINTS)
    if kind == "absurd_velocity":
        assert np.all(np.abs(seg.velocities) == 1e300)
        np.testing.assert_array_equal(seg.positions, pos)
    elif kind == "decades_apart":
        assert seg.times_ns.tolist() == [STAMP, STAMP + 10**9 * cv.NS_PER_S]
    elif kind == "huge_positions":
        assert np.all(np.abs(seg.positions) == 1e308)
    elif kind == "target_3rad":
        assert np.all(seg.positions[:, 0] == 3.0)
        np.testing.assert_array_equal(seg.positions[:, 1], pos[:, 1])
    elif kind == "swapped_names":
        np.testing.assert_array_equal(seg.positions[:, 0], pos[:, 1])  # knee data as 'hip'
        np.testing.assert_array_equal(seg.positions[:, 1], pos[:, 0])


def test_typo_file_has_exactly_the_typos(tmp_path) -> None:
    good = yaml.safe_load(CONFIG.read_text())
    bad = yaml.safe_load(at.typo_params_file(CONFIG, tmp_path / "t.yaml").read_text())
    assert "gpc_kne" in bad and "gpc_knee" not in bad
    assert bad["gpc_kne"] == good["gpc_knee"]
    assert "lamda" in bad["gpc_hip"]["ros__parameters"]
    assert "lambda" not in bad["gpc_hip"]["ros__parameters"]
    assert "watchdog_period" in bad["leg_plant"]["ros__parameters"]
    assert "knee_motor.gear_ration" in bad["/**"]["ros__parameters"]
    one = yaml.safe_load(at.typo_params_file(CONFIG, tmp_path / "o.yaml", ["lamda"]).read_text())
    assert one["leg_plant"] == good["leg_plant"] and one["/**"] == good["/**"]
    with pytest.raises(ValueError):
        at.typo_params_file(CONFIG, tmp_path / "x.yaml", ["lambada"])


def test_observer_judges_known_traffic() -> None:
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        a = at.Attacker(ctx)
        obs = a.observer
        # A reference (genuine), states that track it with a known error, diagnostics.
        pos, vel = _genuine(200)
        ref = at.make_trajectory(STAMP, [i * 0.02 for i in range(200)], pos, vel,
                                 frame_id="")
        obs._on_ref(ref)
        obs._on_ref(at.bad_reference("target_3rad", STAMP, pos, vel))   # foreign: ignored
        assert obs.references == 1 and obs.foreign_references == 1
        from sensor_msgs.msg import JointState
        t_start = time.monotonic()
        for k in range(100):
            stamp = STAMP + k * 10_000_000
            w, ok = obs.reference_at([stamp])
            assert ok[0]
            m = JointState()
            cv.ns_to_time(stamp, m.header.stamp)
            m.name = list(JOINTS)
            m.position = [float(w[0, 0]) + 0.01, float(w[0, 1])]
            m.velocity = [0.0, 0.0]
            obs._on_state(m)
        t_end = time.monotonic()
        np.testing.assert_allclose(obs.rms(t_start, t_end), [math.degrees(0.01), 0.0],
                                   atol=1e-9)
        assert obs.in_range(t_start, t_end)
        from diagnostic_msgs.msg import DiagnosticArray
        arr = DiagnosticArray()
        arr.status = [cv.diagnostic_status("gpc_hip: gpc hip", cv.WARN,
                                           "reference refused: implausible", {"x": 1})]
        obs._on_diag(arr)
        rep = obs.reports(t_start, time.monotonic() + 1, ("gpc_hip:",), "reference")
        assert rep == [at.Report("gpc_hip: gpc hip", cv.WARN, "reference refused: implausible")]
        assert obs.reports(t_start, time.monotonic() + 1, ("leg_plant:",)) == []
        a.destroy()
    finally:
        rclpy.try_shutdown(context=ctx)
