"""The plant's leg changed at run time (issue 11, item 4): a payload put on the shank, another
patient's leg.*; validated like every parameter, in force from the next period, the state
carried over."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.parameter import Parameter

from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.nodes.leg_plant import LegPlantNode


def test_a_payload_and_another_patient_take_effect_next_period(graph, P) -> None:
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="lockstep")))
    before = plant.plant.leg
    q, w = list(plant.plant._q), list(plant.plant._w)
    ok = plant.set_parameters([Parameter("payload_kg", value=1.5),
                               Parameter("payload_distance_m", value=0.3)])
    assert all(r.successful for r in ok), [r.reason for r in ok]
    assert plant.plant.leg == before.with_payload(1.5, 0.3)
    np.testing.assert_array_equal(plant.plant.phi, before.with_payload(1.5, 0.3).phi())
    assert plant.plant._q == q and plant.plant._w == w  # the state carries over
    assert plant.leg_changes >= 1
    # another patient: leg.* at run time, the payload still on
    ok = plant.set_parameters([Parameter("leg.m2_kg", value=4.2)])
    assert ok[0].successful, ok[0].reason
    assert plant.plant.leg == LegParams(m2_kg=4.2).with_payload(1.5, 0.3)
    # refused, and nothing changed: a negative mass, a payload over 50 kg
    leg = plant.plant.leg
    for name, value in (("leg.m2_kg", -1.0), ("payload_kg", 80.0),
                        ("payload_distance_m", float("nan"))):
        res = plant.set_parameters([Parameter(name, value=value)])[0]
        assert not res.successful and name in res.reason, (name, res.reason)
        assert plant.plant.leg == leg


def test_a_plant_started_with_a_payload_runs_the_heavier_leg(graph, P) -> None:
    plant = graph.add(LegPlantNode(context=graph.ctx, parameter_overrides=P(
        timing_mode="lockstep", payload_kg=2.0, payload_distance_m=0.25)))
    assert plant.plant.leg == LegParams().with_payload(2.0, 0.25)
    with pytest.raises(Exception, match="payload_kg"):
        graph.add(LegPlantNode("leg_plant_bad", context=graph.ctx, parameter_overrides=P(
            timing_mode="lockstep", payload_kg=-2.0)))
