"""The main job end to end: identify, control, record, analyse, report (short run)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gpcleg_ros import analysis, experiment
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.report import validate_summary


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("study")
    assert experiment.main(["--output", str(out), "--strides", "3"]) == 0
    return out


def test_summary_schema_and_files(study: Path) -> None:
    summary = json.loads((study / "summary.json").read_text())
    validate_summary(summary)
    for name in ("report.md", "tracking.png", "tracking_error.png", "motor.png",
                 "identification_stage1.png", "identification_stage2.png", "identified_model.yaml"):
        assert (study / name).is_file(), name
    report = (study / "report.md").read_text()
    assert "Table 2" in report and "tracking.png" in report
    np.testing.assert_allclose(summary["identification"]["phi_true"], LegParams().phi(), rtol=1e-12)
    np.testing.assert_allclose(summary["identification"]["phi"], LegParams().phi(), rtol=0.05)


def test_gpc_beats_pid_and_summary_matches_the_bags(study: Path) -> None:
    runs = json.loads((study / "summary.json").read_text())["runs"]
    for joint in ("hip", "knee"):
        assert runs["gpc"]["rmse_deg"][joint] < runs["pid"]["rmse_deg"][joint]
    assert runs["gpc"]["rmse_deg"]["hip"] < 1.0 and runs["gpc"]["rmse_deg"]["knee"] < 2.0
    for kind, run in runs.items():
        again = analysis.analyze_bag(run["bag"], rmse_from_s=run["rmse_from_s"])
        for joint in ("hip", "knee"):
            assert again.rmse_deg[joint] == pytest.approx(run["rmse_deg"][joint], rel=1e-12)


def test_unknown_config_is_refused(tmp_path: Path, capsys) -> None:
    assert experiment.main(["--output", str(tmp_path), "--config", "nonexistent"]) == 2
    assert "nonexistent" in capsys.readouterr().err


def test_earlier_run_is_kept_unless_overwrite(study: Path, capsys) -> None:
    before = (study / "summary.json").read_text()
    assert experiment.main(["--output", str(study), "--strides", "3"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (study / "summary.json").read_text() == before


def test_too_few_strides_refused(tmp_path: Path, capsys) -> None:
    assert experiment.main(["--output", str(tmp_path), "--strides", "1"]) == 2
    assert "--strides" in capsys.readouterr().err


def test_identification_is_measured_against_the_leg_the_plant_ran(tmp_path: Path,
                                                                   monkeypatch) -> None:
    """Issue 11's report defect: phi_true is the plant's own leg.* (here masses and inertias
    x 1.3), not the default leg, so the identification error is the real one."""
    import yaml

    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")
    cfg = yaml.safe_load(experiment.resolve_config("paper_100hz").read_text())
    heavy = {f"leg.{n}": 1.3 * getattr(LegParams(), n)
             for n in ("m1_kg", "m2_kg", "I1_kgm2", "I2_kgm2")}
    cfg.setdefault("leg_plant", {}).setdefault("ros__parameters", {}).update(heavy)
    path = tmp_path / "heavy.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    ident, phi_true = experiment.identify_phase(path, tmp_path, 100.0)
    assert ident.done.result()
    want = LegParams(**{k[4:]: v for k, v in heavy.items()}).phi()
    np.testing.assert_allclose(phi_true, want, rtol=1e-12)
    assert not np.allclose(phi_true[:5], LegParams().phi()[:5], rtol=0.1)
    # The inertial and gravity terms (phi 1-5) identified within 5 % of that leg.
    err = np.abs(ident.stage1.phi[:5] / phi_true[:5] - 1.0)
    assert err.max() < 0.05, err
