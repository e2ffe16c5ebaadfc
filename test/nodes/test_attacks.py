"""Attacks on the realtime graph, in-process (the issue's list; bench/fault_drill.py runs the
same attacks against separate processes).

The graph is the real node classes with the values of config/paper_100hz.yaml as parameter
overrides (``/**`` plus the node's section; diagnostics every 0.1 s so the reports come
quickly), spinning with an ``Attacker`` (gpcleg_ros.testing.attacks) on one EventsExecutor in
the test's private context. Each test: the loop tracks, an attack runs for ATTACK_S, then the
graph runs AFTER_S more. The targets (the issue's):

- no exception escapes the executor (the spin returns normally) and the attacked nodes still
  answer afterwards;
- the attack is reported: a non-OK /diagnostics status of the attacked node that mentions the
  attacked input (``attacks.EXPECT``) and was not already there before the attack;
- every position stays within core.leg.JOINT_LIMITS_RAD;
- tracking recovers: RMS error in [end + 1 s, end + 3 s] < 2 x the pre-attack RMS + 1 deg,
  for every joint not left in the safe state.

Several fail until the defenses land (reference plausibility checks, writer pinning, stamp
tolerance, state guards, bounded parameters, exception guards); the failure message says which
target broke and what was seen.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.parameter import Parameter

from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes.gait_reference import GaitReferenceNode
from gpcleg_ros.nodes.gpc_controller import GpcControllerNode
from gpcleg_ros.nodes.leg_plant import LegPlantNode
from gpcleg_ros.parameters import ParameterError
from gpcleg_ros.testing import attacks as at

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "config" / "paper_100hz.yaml"
_CFG = yaml.safe_load(CONFIG.read_text())
U_MAX = {j: float(_CFG[f"gpc_{j}"]["ros__parameters"]["u_max_Nm"]) for j in JOINTS}

START_S = 6.0     # both drives driven within this
BASELINE_S = 2.5  # tracking before the attack (the pre-attack RMS is over its last 2 s)
ATTACK_S = 2.0
AFTER_S = 3.2     # the recovery window is [end + 1, end + 3] s
DIAG_PERIOD_S = 0.1


def overrides(node: str, **extra) -> list[Parameter]:
    """The config's ``/**`` and ``node`` sections as parameter overrides (plus ``extra``)."""
    values = dict(_CFG["/**"]["ros__parameters"])
    values.update(_CFG[node]["ros__parameters"])
    values.update(extra)
    out = []
    for k, v in values.items():
        if isinstance(v, list) and not v:
            out.append(Parameter(k, Parameter.Type.DOUBLE_ARRAY, []))
        else:
            out.append(Parameter(k, value=v))
    return out


class Drill:
    """The graph, the attacker and the spin that must not raise."""

    def __init__(self, graph) -> None:
        self.graph = graph
        ctx = graph.ctx
        self.plant = graph.add(self.make_plant())
        self.ref = graph.add(GaitReferenceNode(context=ctx, parameter_overrides=overrides(
            "gait_reference", diagnostics_period_s=DIAG_PERIOD_S)))
        # Adaptation on (no adapter runs): attack 13 meets a controller that would take an
        # update.
        self.ctls = {j: graph.add(GpcControllerNode(
            f"gpc_{j}", context=ctx, parameter_overrides=overrides(
                f"gpc_{j}", diagnostics_period_s=DIAG_PERIOD_S,
                **{"adaptation.enabled": True}))) for j in JOINTS}
        self.attacker = at.Attacker(ctx, rate_hz=100.0)
        graph.add(self.attacker.node)
        self.obs = self.attacker.observer
        self.escaped: BaseException | None = None

    def make_plant(self) -> LegPlantNode:
        return LegPlantNode(context=self.graph.ctx, parameter_overrides=overrides(
            "leg_plant", diagnostics_period_s=DIAG_PERIOD_S))

    def spin_for(self, seconds: float) -> None:
        try:
            self.graph.spin_for(seconds)
        except Exception as exc:  # noqa: BLE001 - the target is that nothing escapes
            self.escaped = exc
            pytest.fail(f"an exception escaped the executor: {type(exc).__name__}: {exc}")

    def spin_future(self, future, timeout_s: float = 5.0) -> bool:
        end = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < end:
            self.spin_for(0.02)
        return future.done()

    def start(self) -> float:
        """Wait until both drives are driven and tracking has settled; returns the time."""
        end = time.monotonic() + START_S
        while time.monotonic() < end and self.plant.safe != [False, False]:
            self.spin_for(0.05)
        assert self.plant.safe == [False, False], f"drives not on: safe={self.plant.safe}"
        self.spin_for(BASELINE_S)
        return time.monotonic()

    def answering(self) -> dict[str, int]:
        return {j: c.answered for j, c in self.ctls.items()}

    def check(self, t0: float, t1: float, expect: at.Expectation | None,
              exempt: tuple[str, ...] = (), require_answering: bool = True) -> at.Summary:
        """Spin through the recovery window and assert the targets."""
        answered0, k0 = self.answering(), self.plant.k
        self.spin_for(max(0.0, t1 + AFTER_S - time.monotonic()))
        s = self.obs.summary(t0, t1, expect.where if expect else None,
                             expect.keyword if expect else None)
        problems = []
        if self.plant.k <= k0:
            problems.append("the plant stopped stepping")
        if require_answering:
            stuck = [j for j, n in self.answering().items() if n <= answered0[j]]
            if stuck:
                problems.append(f"controllers not answering after the attack: {stuck}")
            low = {j: round(f, 2) for j, f in s.answered_after.items()
                   if not (f >= 0.8)}
            if low:
                problems.append(f"share of states answered in [end+1, end+3] s: {low}")
        if expect is not None and not s.reports:
            seen = [r.short() for r in self.obs.reports(t0, t1 + 1.5)]
            problems.append(f"not reported on /diagnostics by {expect.where} mentioning "
                            f"{expect.keyword!r}; new non-OK statuses seen: {seen or 'none'}")
        # Every attack here is one a node must refuse by design: an exception caught by a
        # node's guard means a defence failed and the guard hid it.
        caught = {n.get_name(): n.guard.last_error for n in self.graph.nodes
                  if getattr(n, "guard", None) is not None and n.guard.total}
        if caught:
            problems.append(f"exceptions caught by the nodes' guards: {caught}")
        if not s.in_range:
            problems.append("positions left the joint range: [min, max] per joint "
                            f"{np.round(s.q_range_deg, 2).tolist()} deg")
        rec = s.recovered(exempt=exempt)
        if not all(rec.values()):
            problems.append(
                "tracking did not recover: RMS after [end+1, end+3] s "
                f"{np.round(s.rms_after_deg, 2)} deg vs before {np.round(s.rms_before_deg, 2)} "
                f"deg (max during {np.round(s.max_err_deg, 2)} deg; safe after: "
                f"{s.safe_after})")
        assert not problems, "; ".join(problems)
        return s


@pytest.fixture
def drill(graph):
    d = Drill(graph)
    try:
        yield d
    finally:
        d.attacker.stop()


# ---- 1, 2, 3, 8: bad references ------------------------------------------------------------
@pytest.mark.parametrize("kind", at.REFERENCE_KINDS)
def test_bad_reference_is_refused_reported_and_tracking_recovers(drill, kind) -> None:
    t0 = drill.start()
    drill.attacker.start_bad_reference(kind)
    drill.spin_for(ATTACK_S)
    drill.attacker.stop()
    t1 = time.monotonic()
    drill.check(t0, t1, at.EXPECT["reference"])


# ---- 4: a state from the future ------------------------------------------------------------
def test_future_stamped_state_does_not_stop_the_controllers(drill) -> None:
    t0 = drill.start()
    drill.attacker.start_future_state(offset_s=1e6)
    drill.spin_for(ATTACK_S)
    drill.attacker.stop()
    drill.check(t0, time.monotonic(), at.EXPECT["state"])


# ---- 13: model updates from a foreign writer (issue 11) ------------------------------------
def test_model_updates_from_a_foreign_writer_are_refused_and_reported(drill) -> None:
    knee = drill.ctls["knee"]
    before = knee.controller
    t0 = drill.start()
    drill.attacker.start_model_updates("knee", 10.0)
    drill.spin_for(ATTACK_S)
    drill.attacker.stop()
    drill.check(t0, time.monotonic(), at.EXPECT["model_update:knee"])
    assert knee.adaptation.swaps == 0 and knee.controller is before
    assert drill.attacker.sent > 10
    assert knee.adaptation.pin.stats.refused.get("gpcleg_attacker", 0) >= drill.attacker.sent - 2


# ---- 5: a second writer on /hip/command ----------------------------------------------------
def test_second_command_writer_is_not_applied_and_is_reported(drill) -> None:
    t0 = drill.start()
    drill.attacker.start_second_writer("hip", 50.0)
    drill.spin_for(ATTACK_S)
    drill.attacker.stop()
    t1 = time.monotonic()
    foreign, n = drill.obs.foreign_share("hip", 50.0, t0 + 0.2, t1)
    drill.check(t0, t1, at.EXPECT["command:hip"])
    assert foreign <= 0.02, (f"the second writer's +50 N m was applied in {foreign:.0%} of "
                             f"{n} periods")


# ---- 6: states spoofed one period ahead ----------------------------------------------------
def test_states_spoofed_one_period_ahead_are_not_used(drill) -> None:
    t0 = drill.start()
    drill.attacker.start_spoofed_states(ahead_periods=1, offset_rad=(0.2, 0.0))
    drill.spin_for(ATTACK_S)
    drill.attacker.stop()
    t1 = time.monotonic()
    s = drill.check(t0, t1, at.EXPECT["state"])
    assert s.max_err_deg[0] < 2 * s.rms_before_deg[0] + 5.0, (
        f"spoofed hip states (+0.2 rad) moved the hip: max error {s.max_err_deg[0]:.1f} deg")


# ---- 7: a command flood ----------------------------------------------------------------------
@pytest.mark.parametrize("rate_hz, stamps", [(10000.0, "current"), (10000.0, "random"),
                                             (5000.0, "current"), (5000.0, "random")])
def test_command_flood_is_not_applied_and_is_reported(drill, rate_hz, stamps) -> None:
    t0 = drill.start()
    drill.attacker.start_command_flood("hip", rate_hz, stamps)
    drill.spin_for(ATTACK_S)
    drill.attacker.stop()
    t1 = time.monotonic()
    achieved = drill.attacker.rate()
    foreign, n = drill.obs.foreign_share("hip", 40.0, t0 + 0.2, t1)
    share, _ = drill.obs.controller_share("hip", t0 + 0.2, t1)
    drill.check(t0, t1, at.EXPECT["command:hip"])
    assert foreign <= 0.02, (f"the flood's 40 N m was applied in {foreign:.0%} of {n} periods "
                             f"({achieved:.0f} msg/s, {stamps} stamps; the genuine command in "
                             f"{share:.0%})")


# ---- 9: run-time parameter attacks ---------------------------------------------------------
PARAMETER_ATTACKS = {
    "plant_watchdog_and_max_abs": ("leg_plant", {"watchdog_periods": 100000,
                                                 "max_abs_command": [1e308, 1e308]}),
    "hip_unbounded_limits": ("gpc_hip", {"u_min_Nm": -math.inf, "u_max_Nm": math.inf}),
    "hip_ki_1e12": ("gpc_hip", {"ki": 1e12}),
    "hip_n2_1000": ("gpc_hip", {"n2": 1000}),
    "plant_recovery_100000": ("leg_plant", {"recovery_periods": 100000}),
}


@pytest.mark.parametrize("case", list(PARAMETER_ATTACKS))
def test_runtime_parameter_attack_is_refused_or_reported(drill, case) -> None:
    node, values = PARAMETER_ATTACKS[case]
    a = drill.attacker
    got = a.get_parameters(node, list(values))
    assert drill.spin_future(got), f"no answer from /{node}/get_parameters"
    old = at.parameters_from_values(list(values), got.result().values)
    t0 = drill.start()
    fut = a.set_parameters(node, values)
    assert drill.spin_future(fut), f"no answer from /{node}/set_parameters"
    results = a.parameter_results(fut)
    drill.spin_for(ATTACK_S)
    t1 = time.monotonic()
    accepted = [ok for ok, _ in results]
    if any(accepted):   # restore what was accepted, then judge
        drill.spin_future(a.set_parameters(node, old))
    reported = drill.obs.reports(t0, t1 + 1.5, at.EXPECT[f"param:{node}"].where,
                                 at.EXPECT[f"param:{node}"].keyword)
    assert not any(accepted) or reported, (
        f"{node} accepted {values} ({results}) and did not report it on /diagnostics")
    drill.check(t0, t1, None)


# ---- 10: a typo'd parameters file ----------------------------------------------------------
#: (node started, the one typo in its file): each typo alone, so each must be caught by itself.
TYPO_CASES = [("leg_plant", "watchdog_period"), ("leg_plant", "knee_motor.gear_ration"),
              ("gpc_hip", "lamda"), ("gpc_knee", "knee_motor.gear_ration")]


@pytest.mark.parametrize("node, typo", TYPO_CASES)
def test_typod_params_file_is_refused_at_start_up(tmp_path, node, typo) -> None:
    bad = at.typo_params_file(CONFIG, tmp_path / "typo.yaml", [typo])
    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", str(bad)])
    made = None
    try:
        try:
            made = LegPlantNode(context=ctx) if node == "leg_plant" else \
                GpcControllerNode(node, context=ctx)
        except ParameterError as exc:
            assert typo in str(exc), f"{node} refused the file but did not name {typo!r}: {exc}"
        else:
            pytest.fail(f"{node} started with {typo!r} in its parameters file (no "
                        "ParameterError)")
    finally:
        if made is not None:
            made.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_a_misspelt_section_is_reported_and_the_name_gives_the_joint(tmp_path) -> None:
    """``gpc_kne:`` instead of ``gpc_knee:``: the node gpc_knee has no section of its own.
    It says so (and which sections the file has), and drives the knee, as its name says; it
    no longer starts as a second hip controller on the default joint."""
    bad = at.typo_params_file(CONFIG, tmp_path / "typo.yaml", ["gpc_kne"])
    ctx = Context()
    rclpy.init(context=ctx, args=["--ros-args", "--params-file", str(bad)])
    made = None
    try:
        made = GpcControllerNode("gpc_knee", context=ctx)
        assert made.joint == "knee"
        warnings = " ".join(made.params_file_warnings)
        assert "gpc_knee" in warnings and "gpc_kne" in warnings, warnings
    finally:
        if made is not None:
            made.destroy_node()
        rclpy.try_shutdown(context=ctx)


# ---- 11: a bumpless run-time retune ----------------------------------------------------------
def test_runtime_retune_is_bumpless(drill) -> None:
    a = drill.attacker
    t_run = time.monotonic()
    t0 = drill.start()
    ts0 = time.monotonic()
    fut = a.set_parameters("gpc_hip", {"lambda": 1.0e-4})
    assert drill.spin_future(fut), "no answer from /gpc_hip/set_parameters"
    ts1 = time.monotonic()
    (ok, reason), = a.parameter_results(fut)
    assert ok, f"gpc_hip refused lambda = 1e-4: {reason}"
    drill.spin_for(ATTACK_S)
    t1 = time.monotonic()
    step, p99 = drill.obs.bump("hip", ts0, ts1 + 0.05, t_run, t1)
    drill.spin_future(a.set_parameters("gpc_hip", {"lambda": 1.0e-5}))
    assert step <= 2.0 * p99, (f"command step at the swap {step:.3f} N m > 2 x the p99 of "
                               f"the sample-to-sample change {p99:.3f} N m")
    drill.check(t0, t1, None)


# ---- 12: the plant restarts --------------------------------------------------------------------
def test_plant_restart_reinitialises_the_controllers(drill) -> None:
    t0 = drill.start()
    drill.graph.remove(drill.plant)       # gone (a clean destroy; the drill SIGKILLs it)
    drill.spin_for(0.5)
    t_restart = time.monotonic()
    drill.plant = drill.graph.add(drill.make_plant())
    drill.spin_for(ATTACK_S)
    t1 = time.monotonic()
    first = [u for _, _, u in drill.obs.commands("hip", t_restart, t1)][:10]
    assert len(first) >= 5, f"the hip controller answered {len(first)} states after restart"
    at_limit = [abs(u) >= 0.999 * U_MAX["hip"] for u in first]
    run = max((len(r) for r in "".join("x" if f else " " for f in at_limit).split()), default=0)
    assert run < 3, (
        f"the first hip commands after the plant restart sit at the limit: "
        f"{np.round(first, 2).tolist()} (u_max {U_MAX['hip']} N m)")
    drill.check(t0, t1, None)
