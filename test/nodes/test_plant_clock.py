"""leg_plant's realtime stamps stay on the wall clock through late ticks, lost ticks and long
stalls (issue 14's soak: under a heavy load the states ran 2.5 s ahead of the controllers'
clock, which then refused every state and left the leg in its safe state for good)."""

from __future__ import annotations

import random
import time
import types

import pytest

from gpcleg_ros import conversions as cv
from gpcleg_ros.nodes import leg_plant as lp
from gpcleg_ros.nodes.leg_plant import LegPlantNode


class FakeTime(types.SimpleNamespace):
    """leg_plant's ``time`` module with perf_counter / monotonic under the test's control."""

    def __init__(self) -> None:
        super().__init__(**{n: getattr(time, n) for n in dir(time) if not n.startswith("_")})
        self.now = 1000.0
        self.perf_counter = self.monotonic = lambda: self.now
        # The system clock: in step with the steady one unless the test moves it.
        self.offset = time.time() - self.now
        self.time_ns = lambda: int((self.now + self.offset) * 1e9)


def ticks(rng: random.Random, period: float, n: int):
    """Tick times of a steady timer as rclpy delivers them: at or after each scheduled time,
    late by jitter, and after a stall (the executor blocked) one tick at its end, then back
    on the schedule's phase. Stalls of 2-60 ms, and a few over the plant's 0.5 s catch-up."""
    t_sched = 0.0
    for i in range(n):
        r = rng.random()
        if r < 0.02:
            stall = rng.uniform(0.002, 0.06)
        elif r < 0.0025 + 0.02 and i > 10:
            stall = rng.uniform(0.55, 1.5)
        else:
            stall = 0.0
        t = t_sched + rng.uniform(0.0, 0.6) * period + stall
        slot = t_sched + period * int((t - t_sched) / period)   # the slot it is late in
        yield t, slot
        t_sched = slot + period


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0])
def test_stamps_stay_on_the_wall_clock(graph, P, monkeypatch, rate_hz: float) -> None:
    fake = FakeTime()
    monkeypatch.setattr(lp, "time", fake)
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="realtime", rate_hz=rate_hz)))
    plant._tick_timer.cancel()          # the test delivers the ticks
    period = 1.0 / rate_hz
    rng = random.Random(14)
    lead: list[float] = []
    t_first = None
    for t, slot in ticks(rng, period, 3000):
        fake.now = 1000.0 + t
        plant._on_tick()
        if t_first is None:
            t_first, stamp0 = slot, plant.stamp_ns
            continue
        # The state published at this tick is stamped with the wall time of its timer slot
        # (the old code gained a whole period at about one stall in ten: 3-5 periods here).
        lead.append((plant.stamp_ns - stamp0) * 1e-9 - (slot - t_first))

    assert plant.rebases >= 3 and plant.overruns > 0
    assert max(lead) < 1.5 * period, max(lead)
    assert min(lead) > -1.5 * period, min(lead)
    assert plant.clock_reanchors == 0


@pytest.mark.parametrize("step_s", [-2.0, 3.0])
def test_a_system_clock_step_re_anchors_the_stamps(graph, P, monkeypatch, step_s: float) -> None:
    """The controllers judge stamps by the system clock; when it steps against the steady
    clock, the plant follows it within CLOCK_CHECK_TICKS ticks and says so."""
    fake = FakeTime()
    monkeypatch.setattr(lp, "time", fake)
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="realtime", rate_hz=1000.0)))
    plant._tick_timer.cancel()
    period = 1e-3
    for i in range(1000):
        if i == 400:
            fake.offset += step_s
        fake.now += period
        plant._on_tick()
        skew = fake.time_ns() - plant.stamp_ns
        if i < 400 or i >= 400 + lp.CLOCK_CHECK_TICKS:
            assert abs(skew) < 0.1e9, (i, skew)     # the first tick's real clock read
    assert plant.clock_reanchors == 1
    values = cv.diagnostic_values(plant.diagnostics_statuses()[0])
    assert values["clock_reanchors"] == "1"
