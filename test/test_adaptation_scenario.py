"""``experiment --scenario adaptation`` end to end (issue 11, item 5): three identifications,
four recorded runs, the report, and the targets computed from the bags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gpcleg_ros import analysis, bagio, experiment
from gpcleg_ros.core.metrics import rmse_per_stride


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("adaptation")
    assert experiment.main(["--scenario", "adaptation", "--output", str(out)]) == 0
    return out


def test_the_adaptive_gpc_meets_issue_11s_targets(scenario: Path) -> None:
    s = json.loads((scenario / "adaptation_summary.json").read_text())
    t = s["targets"]
    assert all(t["met"].values()), t
    assert 1 <= t["strides_to_target_from_start"] <= 5
    assert 1 <= t["strides_to_target_after_change"] <= 5
    per = {k: np.array(v) for k, v in s["rmse_per_stride_deg"].items()}
    k0 = s["scenario"]["change_stride"] - 1
    # the fixed model is worse on the heavier leg, and worse again after the load change;
    # the adaptive one ends within 1.2 x the re-identified one on both joints
    assert np.all(per["fixed"][k0 + 1:, 1] > 1.5 * per["fixed"][1:k0, 1].mean())
    assert np.all(per["adaptive"][-1] <= 1.2 * per["reidentified"][-1] + 1e-12)
    assert np.all(per["pid"][1:] > per["adaptive"][1:])
    # both joints swapped before and after the change, and a swap added less to a command
    # step than the run's p99 step
    change_s = s["scenario"]["change_s"]
    for j in ("hip", "knee"):
        times = [r[0] for r in s["swaps"][j]]
        assert times[0] < change_s < times[-1]
        assert t["max_swap_step_Nm"][j] < t["command_step_p99_Nm"][j]


def test_the_summary_is_what_the_bags_say(scenario: Path) -> None:
    s = json.loads((scenario / "adaptation_summary.json").read_text())
    stride = s["scenario"]["stride_time_s"]
    for kind in ("adaptive", "fixed", "pid", "reidentified"):
        a = analysis.analyze_bag(scenario / f"{kind}_bag", rmse_from_s=0.0, stride_time_s=stride)
        np.testing.assert_allclose(rmse_per_stride(a.t_s, a.q_rad, a.q_ref_rad, stride),
                                   s["rmse_per_stride_deg"][kind], rtol=1e-12)
    # every model update the adapter published is in the adaptive bag, under its schema
    knee = bagio.read_model_updates(scenario / "adaptive_bag", "knee")
    assert knee.skipped == 0 and len(knee.t_ns) == s["adaptation"]["knee"]["model_updates"]
    swapped = [r[1] for r in s["swaps"]["knee"]]
    assert set(swapped) <= set(knee.column("a_kgm2").tolist())
    assert len(bagio.read_model_updates(scenario / "fixed_bag", "knee").t_ns) == 0
    report = (scenario / "adaptation_report.md").read_text()
    for name in ("adaptation_rmse_per_stride.png", "adaptation_model_history.png"):
        assert (scenario / name).is_file() and name in report
    assert "NOT met" not in report


def test_the_scenarios_arguments_are_checked(tmp_path: Path) -> None:
    assert experiment.main(["--scenario", "adaptation", "--output", str(tmp_path),
                            "--strides", "2.5"]) == 2
    assert experiment.main(["--scenario", "adaptation", "--output", str(tmp_path),
                            "--strides", "3"]) == 2
    assert experiment.main(["--scenario", "adaptation", "--output", str(tmp_path),
                            "--model", str(tmp_path / "m.yaml")]) == 2
