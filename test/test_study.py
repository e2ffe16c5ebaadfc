"""The population study (issue 13): the grid file, the case keys, and small studies run for
real: a case inside the study equals ``experiment`` run alone on the case's parameters file,
bit for bit; a rerun does no work; a failing case is recorded while the others finish; the
same study on a dask LocalCluster gives the local run's numbers.

DDS isolation: this process has discovery off and its own domain (conftest); the study's
worker processes and the LocalCluster's workers set discovery off and a domain of their own
before each run (study._prepare_process)."""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from gpcleg_ros import experiment, study, study_report
from gpcleg_ros.core.leg import LegParams
from gpcleg_ros.core.model_io import read_model_file

STRIDES = 2  # per run: 2 strides of 1.09 s at 100 Hz keep a case to a few seconds
METRICS = ("rmse_deg", "max_abs_err_deg", "iae_rad_s", "command_peak", "command_rms",
           "command_increment_rms", "energy_drawn_J", "energy_net_J", "n_evaluated")


def _grid(tmp: Path, name: str = "grid.yaml", **axes) -> Path:
    doc = {"gait": ["mean", "WBDS17 R"], "patients": ["nominal"], "stride_time_s": [1.09],
           "configs": ["paper_100hz"], "controllers": ["gpc", "pid"], "strides": STRIDES}
    doc.update(axes)
    path = tmp / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def _assert_isolated_workers(out: Path) -> None:
    """Every run was in a worker process with a ROS domain of its own: not this process's,
    and no two worker processes shared one."""
    results = [json.loads(p.read_text()) for p in (out / "cases").glob("*/result.json")]
    results += [json.loads(p.read_text()) for p in (out / "models").glob("*/identification.json")]
    assert results
    domain_of = {r["worker"]: r["ros_domain_id"] for r in results}
    assert os.getpid() not in {int(w.rsplit(":", 1)[1]) for w in domain_of}
    assert int(os.environ["ROS_DOMAIN_ID"]) not in domain_of.values()
    assert len(set(domain_of.values())) == len(domain_of), domain_of


# ---- the grid file --------------------------------------------------------------------------

def test_grid_expands_axes_and_writes_case_parameters(tmp_path: Path) -> None:
    grid = study.load_grid(_grid(tmp_path, gait=["all", "mean", "WBDS17 R"],
                                 patients=["nominal", "heavy", {"name": "tall", "preset": "light",
                                                                "scale": {"lc2_m": 1.1},
                                                                "leg": {"fc2_Nm": 0.5}}],
                                 stride_time_s=[1.0, 1.2]))
    # 'all' is the 84 shipped subject-sides; 'WBDS17 R' is one of them (counted once).
    assert len(grid.gaits) == 85 and grid.gaits[0] == study.Gait("WBDS01", "R")
    assert len(grid.cases) == 85 * 3 * 2
    by_id = {c.id: c for c in grid.cases}
    c = by_id["WBDS17 R, tall, 1.2 s, paper_100hz"]
    doc = yaml.safe_load(c.params_text)
    plant = doc["leg_plant"]["ros__parameters"]
    nominal = LegParams()
    assert plant["leg.m1_kg"] == 0.8 * nominal.m1_kg and plant["leg.lc2_m"] == 1.1 * nominal.lc2_m
    assert plant["leg.fc2_Nm"] == 0.5 and "leg.l1_m" not in plant  # only what the patient changes
    ref = doc["gait_reference"]["ros__parameters"]
    assert (ref["subject"], ref["side"], ref["stride_time_s"]) == ("WBDS17", "R", 1.2)
    # The rest is the config, untouched.
    cfg = yaml.safe_load(experiment.resolve_config("paper_100hz").read_text())
    assert doc["gpc_knee"] == cfg["gpc_knee"] and doc["/**"] == cfg["/**"]
    # The nominal patient writes no leg.*; the identification reads only its sections.
    nom = yaml.safe_load(by_id["mean, nominal, 1 s, paper_100hz"].params_text)
    assert not [k for k in nom["leg_plant"]["ros__parameters"] if k.startswith("leg.")]
    assert set(yaml.safe_load(c.identification_text)) == {"/**", "leg_plant", "identifier"}
    # Cases of the same patient and config share the identification, others do not.
    texts = {(x.patient.name, x.config.label): set() for x in grid.cases}
    for x in grid.cases:
        texts[(x.patient.name, x.config.label)].add(x.identification_text)
    assert all(len(t) == 1 for t in texts.values())
    assert len({next(iter(t)) for t in texts.values()}) == 3


@pytest.mark.parametrize("doc, message", [
    ({"gaits": "all"}, "study file {path}: unknown key 'gaits'; the keys are description, gait, "
     "patients, stride_time_s, configs, controllers, strides, bags (nearest: 'gait', 'patients')"),
    ({"gait": ["mean", "WBDS99 R"]}, "gait[1] = 'WBDS99 R': unknown subject 'WBDS99'; the shipped "
     "subjects are WBDS01..WBDS42 (42), or 'all', 'mean' (nearest: 'WBDS39', 'WBDS29', 'WBDS19')"),
    ({"gait": ["WBDS01 X"]}, "gait[0] = 'WBDS01 X': unknown side 'X'; must be one of R, L"),
    ({"gait": []}, "gait: must not be empty"),
    ({"patients": ["nominal", "hevy"]}, "patients[1] = 'hevy': unknown preset; the presets are "
     "nominal, light, heavy, long_shank, high_friction (nearest: 'heavy')"),
    ({"patients": [{"name": "p", "scale": {"m3_kg": 1.1}}]}, "patients[0].scale.m3_kg: unknown "
     "leg parameter; the leg parameters are l1_m, m1_kg, m2_kg, lc1_m, lc2_m, I1_kgm2, I2_kgm2, "
     "b1_Nms, b2_Nms, fc1_Nm, fc2_Nm, g_mps2 (nearest: 'm2_kg', 'm1_kg')"),
    ({"patients": [{"name": "p", "scale": {"m1_kg": -1}}]},
     "patients[0].scale.m1_kg = -1: must be a finite number > 0"),
    ({"patients": [{"name": "p", "leg": {"m1_kg": 0.0}}]},
     "patients[0] ('p') on config 'paper_100hz': LegParams.m1_kg = 0.0: must be > 0"),
    ({"patients": [{"scale": {"m1_kg": 1.1}}]},
     "patients[0]: a patient given as a mapping needs a 'name' (a string)"),
    ({"patients": ["heavy", {"name": "heavy", "preset": "light"}]},
     "patients[1]: name 'heavy' is used twice"),
    ({"stride_time_s": [1.09, 0.1]}, "stride_time_s[1] = 0.1: must be a number of seconds in "
     "[0.5, 3] (human walking strides)"),
    ({"stride_time_s": "fast"}, "stride_time_s[0] = 'fast': must be a number of seconds in "
     "[0.5, 3] (human walking strides)"),
    ({"configs": ["paper_100hz", "fast_10khz"]}, "configs[1] = 'fast_10khz': neither one of "
     "paper_100hz, tuned_100hz, fast_1khz nor a YAML file (looked for {dir}/fast_10khz and {cwd}/fast_10khz) "
     "(nearest: 'fast_1khz')"),
    ({"controllers": ["gpc", "lqr"]},
     "controllers[1] = 'lqr': unknown controller; must be one of gpc, pid"),
    ({"strides": 1}, "strides = 1: must be a number > 1 (the metrics start after the first stride)"),
    ({"bags": "yes"}, "bags = 'yes': must be true or false"),
])
def test_grid_errors_name_the_key_and_value(tmp_path: Path, monkeypatch, capsys, doc: dict,
                                            message: str) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    want = message.format(path=path, dir=tmp_path.resolve(), cwd=tmp_path.resolve())
    with pytest.raises(study.StudyError) as exc:
        study.load_grid(path)
    assert str(exc.value) == want
    # The executable refuses it up front: exit code 2, the same message, nothing run.
    assert study.main([str(path), "--output", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"study: error: {want}\n"
    assert not (tmp_path / "out").exists()


def test_unreadable_grid_files(tmp_path: Path) -> None:
    (tmp_path / "list.yaml").write_text("- a\n")
    (tmp_path / "broken.yaml").write_text("gait: [mean\n")
    for name, want in (("list.yaml", "must be a mapping of the axes (gait, patients, "
                        "stride_time_s, configs, controllers, strides, bags), got list"),
                       ("missing.yaml", "cannot read: No such file or directory"),
                       ("broken.yaml", "not valid YAML: while parsing a flow sequence")):
        with pytest.raises(study.StudyError) as exc:
            study.load_grid(tmp_path / name)
        assert str(exc.value).startswith(f"study file {tmp_path / name}: {want}")


def test_case_key_changes_with_each_input_and_only_then() -> None:
    base = ("leg_plant: {}\n", "gpc_hip: {}\n", 2.0, ("gpc", "pid"), "0.1.0+abc")
    key = study.case_key(*base)
    assert key == study.case_key(*base) and len(key) == 20
    assert key == study.case_key("leg_plant: {}\n", "gpc_hip: {}\n", 2, ["gpc", "pid"], "0.1.0+abc")
    for i, other in enumerate(("leg_plant: {a: 1}\n", "gpc_hip: {a: 1}\n", 3.0, ("gpc",),
                               "0.1.0+abd")):
        changed = list(base)
        changed[i] = other
        assert study.case_key(*changed) != key, i
    assert study.case_key(base[0], None, *base[2:]) != key
    # The code version: the package version and the package's sources, read now.
    v = study.code_version()
    assert v.startswith(study.package_version() + "+") and v == study.code_version()


def test_scheduler_without_dask_says_what_to_install(tmp_path: Path, monkeypatch,
                                                    capsys) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    grid = _grid(tmp_path, gait=["mean"])
    assert study.main([str(grid), "--output", str(tmp_path / "o"), "--scheduler",
                       "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'gpcleg_ros[cluster]'" in err and "dask[distributed]" in err


def test_bad_model_file_is_refused(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "model.yaml"
    bad.write_text("gpc_hip: {ros__parameters: {joint: hip}}\n")
    assert experiment.main(["--output", str(tmp_path / "o"), "--model", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --model: model file") and "model_inertia_kgm2" in err


# ---- studies run for real -------------------------------------------------------------------

@pytest.fixture(scope="module")
def local_study(tmp_path_factory) -> tuple[Path, Path]:
    """2 cases (the mean gait and WBDS17 R, nominal patient, 100 Hz) on 2 worker processes."""
    tmp = tmp_path_factory.mktemp("study")
    grid = _grid(tmp)
    out = tmp / "out"
    assert study.main([str(grid), "--output", str(out), "--workers", "2"]) == 0
    return grid, out


def test_study_outputs(local_study: tuple[Path, Path]) -> None:
    grid, out = local_study
    rows = _rows(out)
    assert len(rows) == 2 * 2 * 2  # cases x controllers x joints
    assert list(rows[0]) == list(study_report.CSV_COLUMNS)
    assert {r["status"] for r in rows} == {"ok"}
    assert {(r["gait"], r["controller"], r["joint"]) for r in rows} == {
        (g, c, j) for g in ("mean", "WBDS17 R") for c in ("gpc", "pid") for j in ("hip", "knee")}
    for r in rows:
        assert float(r["rmse_deg"]) > 0 and float(r["max_abs_err_deg"]) >= float(r["rmse_deg"])
        assert r["rate_hz"] == "100.0" and r["config"] == "paper_100hz"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cases"] == {"total": 2, "ok": 2, "failed": 0, "run_now": 2, "from_store": 0}
    assert summary["grid"]["n_cases"] == 2 and summary["grid"]["gait"] == ["mean", "WBDS17 R"]
    # The paired statistics are those of the table's numbers.
    for p in summary["paired"]:
        g = [float(r["rmse_deg"]) for r in rows if r["joint"] == p["joint"] and r["controller"] == "gpc"]
        q = [float(r["rmse_deg"]) for r in rows if r["joint"] == p["joint"] and r["controller"] == "pid"]
        assert p["n_pairs"] == 2
        assert p["median_difference_deg"] == pytest.approx(np.median(np.subtract(g, q)), rel=1e-12)
        assert p["wilcoxon_p"] is not None and 0 < p["wilcoxon_p"] <= 1
    worst = summary["worst"]
    gpc_worst = {r["case_id"]: max(float(x["rmse_deg"]) for x in rows if x["case_id"] == r["case_id"]
                                   and x["controller"] == "gpc") for r in rows}
    assert [w["case_id"] for w in worst] == sorted(gpc_worst, key=lambda k: -gpc_worst[k])
    report = (out / "report.md").read_text()
    for caption, fig in summary["figures"].items():
        assert (out / fig).is_file() and f"![{caption}]({fig})" in report
    assert all((out / w["figure"]).is_file() for w in worst)
    assert "Wilcoxon" in report and "WBDS17 R" in report
    # One identification for both cases; no bags kept by default.
    assert len(summary["identification"]) == 1 and summary["identification"][0]["ok"]
    assert not (out / "bags").exists()
    _assert_isolated_workers(out)


def test_a_study_case_equals_experiment_run_alone(local_study: tuple[Path, Path],
                                                  tmp_path: Path) -> None:
    """Issue 13: bit for bit, the case's RMSE in the study and from `experiment --config
    <the case's parameters file>` with its own identification (and with --model)."""
    _, out = local_study
    row = next(r for r in _rows(out) if r["gait"] == "WBDS17 R")
    params = out / "cases" / row["case_key"] / "params.yaml"
    alone = tmp_path / "alone"
    assert experiment.main(["--config", str(params), "--strides", str(STRIDES),
                            "--output", str(alone)]) == 0
    runs = json.loads((alone / "summary.json").read_text())["runs"]
    mine = {(r["controller"], r["joint"]): r for r in _rows(out) if r["case_key"] == row["case_key"]}
    for (kind, joint), r in mine.items():
        assert float(r["rmse_deg"]) == runs[kind]["rmse_deg"][joint], (kind, joint)
        assert float(r["max_abs_err_deg"]) == runs[kind]["max_abs_deg"][joint], (kind, joint)
        assert float(r["command_rms"]) == runs[kind]["command_rms"][joint], (kind, joint)
    # The model identified once for the study is the one this run identified.
    summary = json.loads((out / "summary.json").read_text())
    m_study, phi_study = read_model_file(summary["identification"][0]["model_file"])
    m_alone, phi_alone = read_model_file(alone / "identified_model.yaml")
    assert m_study == m_alone and np.array_equal(phi_study, phi_alone)
    # experiment --model with that model: the same numbers again, no identification.
    given = tmp_path / "given"
    assert experiment.main(["--config", str(params), "--strides", str(STRIDES), "--output",
                            str(given), "--model", summary["identification"][0]["model_file"]]) == 0
    again = json.loads((given / "summary.json").read_text())
    assert not (given / "identified_model.yaml").exists()
    assert again["runs"]["gpc"]["rmse_deg"] == runs["gpc"]["rmse_deg"]
    assert again["runs"]["pid"]["rmse_deg"] == runs["pid"]["rmse_deg"]
    assert again["identification"]["phi"] == list(phi_study)


def test_rerun_skips_finished_cases(local_study: tuple[Path, Path], capsys) -> None:
    grid, out = local_study
    before = (out / "results.csv").read_bytes()
    capsys.readouterr()
    assert study.main([str(grid), "--output", str(out), "--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert "2 of 2 cases already done" in text and "[1/2]" not in text and "identif" not in text
    assert (out / "results.csv").read_bytes() == before
    assert json.loads((out / "summary.json").read_text())["cases"]["run_now"] == 0


def test_an_interrupted_study_resumes(tmp_path: Path, ros_env: dict[str, str],
                                      capsys) -> None:
    """SIGINT after the first case: exit 130 at once, the finished case kept; the rerun runs
    only the others (and reuses the model)."""
    grid = _grid(tmp_path, gait=["mean", "WBDS17 R", "WBDS03 L"])
    out = tmp_path / "out"
    exe = Path(sys.executable).parent / "study"  # the console script, as a user runs it
    tmp = tmp_path / "tmp"  # the workers' temporary directories (the running case's bags)
    tmp.mkdir()
    proc = subprocess.Popen([str(exe), str(grid), "--output", str(out), "--workers", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**ros_env, "TMPDIR": str(tmp)})
    try:
        deadline = time.monotonic() + 120.0
        seen = ""
        while not seen.startswith("[1/3]"):
            ready, _, _ = select.select([proc.stdout], [], [], 1.0)
            assert time.monotonic() < deadline and proc.poll() is None, seen
            if ready:
                seen = proc.stdout.readline()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130
        assert time.monotonic() - t0 < 10.0  # the running case is stopped, not waited for
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "study: interrupted by SIGINT after" in proc.stderr.read()
    assert list(tmp.iterdir()) == []  # the interrupted case left nothing behind
    done = len(list((out / "cases").glob("*/result.json")))
    assert 1 <= done < 3
    capsys.readouterr()
    assert study.main([str(grid), "--output", str(out), "--workers", "1"]) == 0
    assert "identif" not in capsys.readouterr().out  # the stored model serves the rest
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cases"] == {"total": 3, "ok": 3, "failed": 0, "run_now": 3 - done,
                                "from_store": done}


def test_a_failing_case_is_recorded_and_the_others_finish(tmp_path: Path) -> None:
    cfg = yaml.safe_load(experiment.resolve_config("paper_100hz").read_text())
    cfg["pid_hip"]["ros__parameters"]["kp"] = -1.0  # the PID refuses it at start-up
    (tmp_path / "bad_pid.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    grid = _grid(tmp_path, gait=["mean"], configs=["paper_100hz", "bad_pid.yaml"])
    out = tmp_path / "out"
    assert study.main([str(grid), "--output", str(out), "--workers", "2"]) == 1
    rows = _rows(out)
    status = {r["config"]: r["status"] for r in rows}
    assert status == {"paper_100hz": "ok", "bad_pid.yaml": "failed"}
    bad = [r for r in rows if r["config"] == "bad_pid.yaml"]
    assert len(bad) == 4 and all("parameter 'kp' = -1.0 is invalid" in r["error"] and
                                 r["rmse_deg"] == "" for r in bad)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cases"]["failed"] == 1 and summary["cases"]["ok"] == 1
    assert summary["failures"][0]["case_id"] == "mean, nominal, 1.09 s, bad_pid.yaml"
    key = summary["failures"][0]["case_key"]
    assert (out / "cases" / key / "failed.json").is_file()
    assert not (out / "cases" / key / "result.json").exists()  # runs again next time
    # The configs differ only in a controller section: one identification for both.
    assert len(summary["identification"]) == 1


def test_dask_local_cluster_gives_the_local_results(local_study: tuple[Path, Path],
                                                    tmp_path: Path) -> None:
    import distributed  # requirements-test.txt installs it (the optional extra "cluster")
    grid, local_out = local_study
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        assert study.main([str(grid), "--output", str(out), "--scheduler",
                           cluster.scheduler_address]) == 0
    local, remote = _rows(local_out), _rows(out)
    assert len(remote) == len(local) == 8
    for a, b in zip(local, remote):
        assert a["case_key"] == b["case_key"]
        assert {k: a[k] for k in METRICS} == {k: b[k] for k in METRICS}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["executor"].startswith("dask scheduler tcp://")
    assert summary["cases"]["run_now"] == 2
    _assert_isolated_workers(out)
