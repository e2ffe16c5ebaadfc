"""The population study's outputs: the tidy table, paired statistics, figures and report.

Nothing here runs ROS or reads bags: it takes the study's case outcomes
(:class:`gpcleg_ros.study.CaseOutcome`, each with its stored result: the analysis summary of
every controller run) and the traces stored beside them. Outputs in the study's directory:

* ``results.csv``: one row per case x controller x joint (:data:`CSV_COLUMNS`); a failed
  case has ``status`` ``failed``, its ``error`` and empty metrics;
* ``report.md`` and ``figures/*.png``: the RMSE distribution per controller and joint, RMSE
  against the patient and its leg parameters and against stride time, the worst five cases
  with their tracking plots, the medians and the paired comparison;
* ``summary.json``: the grid, the counts, identification per patient and config, medians,
  paired statistics, worst cases, failures and the figures.
"""

from __future__ import annotations

import csv
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MPLBACKEND", "Agg")
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from gpcleg_ros.core.leg import LegParams  # noqa: E402
from gpcleg_ros.report import RunTrace, _finite_or_none, _md_table, plot_tracking  # noqa: E402

JOINTS = ("hip", "knee")
LEG_FIELDS = tuple(LegParams.__dataclass_fields__)
LABELS = {"gpc": "GPC+I", "pid": "PID"}
#: Columns of results.csv, in order. Metrics are those of analysis.BagAnalysis.summary():
#: rmse / max abs error of the measured angle against the reference (deg) from the end of
#: the first stride; command peak and RMS (N m); command_increment_rms, the RMS of the
#: command's sample-to-sample change / sqrt(2) (metrics.command_increment_rms: how rough it is,
#: not the torque noise, which is the with-minus-without-sensor-noise difference and needs a
#: second run); electrical energy (J).
CSV_COLUMNS: tuple[str, ...] = (
    "case_key", "case_id", "status", "error", "gait", "subject", "side", "patient",
    *(f"leg.{n}" for n in LEG_FIELDS), "stride_time_s", "config", "rate_hz", "strides",
    "controller", "joint", "rmse_deg", "max_abs_err_deg", "iae_rad_s", "command_peak",
    "command_rms", "command_increment_rms", "energy_drawn_J", "energy_net_J", "n_evaluated",
    "case_wall_time_s")
N_WORST = 5


def tidy_rows(outcomes: Sequence[Any], controllers: Sequence[str],
              strides: float) -> list[dict[str, Any]]:
    """One dict per case x controller x joint (keys: :data:`CSV_COLUMNS`)."""
    rows = []
    for o in outcomes:
        c = o.case
        base: dict[str, Any] = {
            "case_key": o.key or "", "case_id": c.id,
            "status": "ok" if o.result is not None else "failed",
            "error": "" if o.result is not None else (o.error or "unknown error"),
            "gait": c.gait.label, "subject": c.gait.subject,
            "side": c.gait.side if c.gait.subject else "", "patient": c.patient.name,
            **{f"leg.{n}": float(getattr(c.leg, n)) for n in LEG_FIELDS},
            "stride_time_s": c.stride_time_s, "config": c.config.label, "rate_hz": c.rate_hz,
            "strides": strides,
            "case_wall_time_s": o.result.get("wall_time_s") if o.result else None}
        for kind in controllers:
            run = (o.result or {}).get("runs", {}).get(kind)
            for j in JOINTS:
                row = dict(base, controller=kind, joint=j)
                if run is not None:
                    def get(name: str) -> Any:
                        return (run.get(name) or {}).get(j)
                    row.update(rmse_deg=get("rmse_deg"), max_abs_err_deg=get("max_abs_deg"),
                               iae_rad_s=get("iae_rad_s"), command_peak=get("command_peak"),
                               command_rms=get("command_rms"),
                               command_increment_rms=get("command_increment_rms"),
                               energy_drawn_J=get("energy_drawn_J"),
                               energy_net_J=get("energy_net_J"),
                               n_evaluated=run.get("n_evaluated"))
                rows.append({k: row.get(k) for k in CSV_COLUMNS})
    return rows


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> Path:
    """``results.csv``: floats as their repr (they read back exactly), None as empty."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    tmp.replace(path)
    return path


def _ok(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in rows if r["status"] == "ok" and r["rmse_deg"] is not None]


def medians(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """RMSE per config x controller x joint over the finished cases: n, median, quartiles,
    min, max (deg) and the case of the max."""
    groups: dict[tuple[str, str, str], list[Mapping[str, Any]]] = {}
    for r in _ok(rows):
        groups.setdefault((r["config"], r["controller"], r["joint"]), []).append(r)
    out = []
    for (cfg, kind, joint), rs in groups.items():
        v = np.array([r["rmse_deg"] for r in rs], dtype=float)
        worst = rs[int(np.argmax(v))]
        out.append({"config": cfg, "controller": kind, "joint": joint, "n": int(v.size),
                    "median_rmse_deg": float(np.median(v)),
                    "p25_rmse_deg": float(np.percentile(v, 25)),
                    "p75_rmse_deg": float(np.percentile(v, 75)),
                    "min_rmse_deg": float(v.min()), "max_rmse_deg": float(v.max()),
                    "max_case": worst["case_id"]})
    return out


def paired_statistics(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """GPC+I against PID on the same cases, per config and joint: the median of the paired
    RMSE differences (GPC+I minus PID, deg; negative = GPC+I better), how often GPC+I is
    better, and the two-sided Wilcoxon signed-rank test (scipy.stats.wilcoxon) on the pairs.
    Empty when the study did not run both controllers."""
    from scipy import stats

    by: dict[tuple[str, str], dict[str, dict[str, float]]] = {}
    for r in _ok(rows):
        by.setdefault((r["config"], r["joint"]), {}).setdefault(r["case_key"], {})[
            r["controller"]] = float(r["rmse_deg"])
    out = []
    for (cfg, joint), cases in by.items():
        pairs = [(v["gpc"], v["pid"]) for v in cases.values() if "gpc" in v and "pid" in v]
        if not pairs:
            continue
        g, p = (np.array(x) for x in zip(*pairs))
        d = g - p
        entry: dict[str, Any] = {
            "config": cfg, "joint": joint, "n_pairs": len(pairs),
            "median_gpc_deg": float(np.median(g)), "median_pid_deg": float(np.median(p)),
            "median_difference_deg": float(np.median(d)),
            "gpc_better": int(np.sum(d < 0)), "wilcoxon_statistic": None,
            "wilcoxon_p": None, "note": ""}
        if np.all(d == 0):
            entry["note"] = "every pair equal: no test"
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # small-sample notes; n_pairs is reported
                try:
                    res = stats.wilcoxon(g, p)
                    entry["wilcoxon_statistic"] = float(res.statistic)
                    entry["wilcoxon_p"] = float(res.pvalue)
                except ValueError as exc:
                    entry["note"] = str(exc)
            if len(pairs) < 6:
                entry["note"] = (f"{len(pairs)} pairs: the exact two-sided p cannot be below "
                                 f"{2.0 ** (1 - len(pairs)):.3g}")
        out.append(entry)
    return out


def worst_cases(outcomes: Sequence[Any], controllers: Sequence[str],
                n: int = N_WORST) -> list[dict[str, Any]]:
    """The ``n`` finished cases with the largest RMSE of GPC+I (of the only controller if the
    study ran one), taking each case's worse joint."""
    kind = "gpc" if "gpc" in controllers else controllers[0]
    scored = []
    for o in outcomes:
        if o.result is None or kind not in o.result.get("runs", {}):
            continue
        r = o.result["runs"][kind]["rmse_deg"]
        joint = max(JOINTS, key=lambda j: r[j])
        scored.append((r[joint], joint, o))
    scored.sort(key=lambda s: -s[0])
    return [{"case_id": o.case.id, "case_key": o.key, "controller": kind, "joint": joint,
             "rmse_deg": float(v),
             "rmse_all_deg": {k: dict(run["rmse_deg"]) for k, run in o.result["runs"].items()}}
            for v, joint, o in scored[:n]]


# ---- figures --------------------------------------------------------------------------------

def _groups(rows: Sequence[Mapping[str, Any]]) -> list[tuple[str, str]]:
    return list(dict.fromkeys((r["controller"], r["config"]) for r in rows))


def _group_label(g: tuple[str, str], many_configs: bool) -> str:
    return f"{LABELS.get(g[0], g[0])} {g[1]}" if many_configs else LABELS.get(g[0], g[0])


def _log_if_wide(ax: Any, values: Sequence[float]) -> None:
    v = [x for x in values if x > 0]
    if v and max(v) / min(v) > 5:  # GPC+I near 0.5 deg, PID near 5: both readable
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}"))
        # Minor labels at 2 and 5 times a power of ten only: all nine crowd the axis.
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FuncFormatter(
            lambda y, _: f"{y:g}" if f"{y:.0e}"[0] in "25" else ""))


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_rmse_distribution(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Per joint: a box plot of the cases' RMSE per controller (and config), every case a dot."""
    ok = _ok(rows)
    groups = _groups(ok)
    many = len({g[1] for g in groups}) > 1
    rng = np.random.default_rng(0)  # the dots' horizontal jitter only
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, joint in zip(axes, JOINTS):
        data = [[r["rmse_deg"] for r in ok if (r["controller"], r["config"]) == g
                 and r["joint"] == joint] for g in groups]
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(groups) + 1), [_group_label(g, many) for g in groups])
        for i, d in enumerate(data, start=1):
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(d)), d, s=10, alpha=0.6, zorder=3)
        _log_if_wide(ax, [x for d in data for x in d])
        ax.set_title(f"{joint}: RMSE over {max((len(d) for d in data), default=0)} cases")
        ax.set_ylabel("RMSE (deg)")
        ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_rmse_vs_stride(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Per joint: RMSE against stride time, every case a dot, the median per stride a line."""
    ok = _ok(rows)
    groups = _groups(ok)
    many = len({g[1] for g in groups}) > 1
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, joint in zip(axes, JOINTS):
        vals = []
        for gi, g in enumerate(groups):
            rs = [r for r in ok if (r["controller"], r["config"]) == g and r["joint"] == joint]
            x = np.array([r["stride_time_s"] for r in rs])
            y = np.array([r["rmse_deg"] for r in rs])
            vals += list(y)
            ax.scatter(x + 0.004 * (gi - (len(groups) - 1) / 2), y, s=10, alpha=0.5,
                       color=f"C{gi}", label=_group_label(g, many))
            xs = np.unique(x)
            ax.plot(xs, [np.median(y[x == s]) for s in xs], color=f"C{gi}", lw=1.5)
        _log_if_wide(ax, vals)
        ax.set_xlabel("stride time (s)")
        ax.set_ylabel("RMSE (deg)")
        ax.set_title(f"{joint}: RMSE against stride time (line: median)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def leg_factor_groups(rows: Sequence[Mapping[str, Any]]) -> list[tuple[list[str], dict[str, float]]]:
    """The leg parameters that vary across the study's patients, as factors on Table 1a,
    grouped when they vary together (a preset scales several at once): [(fields, {patient:
    factor})]."""
    nominal = LegParams()
    per_field: dict[str, dict[str, float]] = {}
    for r in rows:
        for n in LEG_FIELDS:
            per_field.setdefault(n, {})[r["patient"]] = r[f"leg.{n}"] / getattr(nominal, n)
    groups: dict[tuple[tuple[str, float], ...], list[str]] = {}
    for n, by_patient in per_field.items():
        if len({round(v, 12) for v in by_patient.values()}) > 1:
            sig = tuple(sorted((p, round(v, 12)) for p, v in by_patient.items()))
            groups.setdefault(sig, []).append(n)
    return [(fields, dict(sig)) for sig, fields in groups.items()]


def plot_rmse_vs_patient(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Rows: joints. First column: RMSE per patient (every case a dot, the median a bar);
    then one column per group of leg parameters that vary together (up to three), RMSE
    against their factor on Table 1a."""
    ok = _ok(rows)
    groups = _groups(ok)
    many = len({g[1] for g in groups}) > 1
    patients = list(dict.fromkeys(r["patient"] for r in ok))
    legs = leg_factor_groups(ok)[:3]
    fig, axes = plt.subplots(2, 1 + len(legs), figsize=(5 + 4 * len(legs), 7), squeeze=False)
    rng = np.random.default_rng(1)  # jitter only
    for ji, joint in enumerate(JOINTS):
        ax = axes[ji, 0]
        vals = []
        for gi, g in enumerate(groups):
            off = 0.25 * (gi - (len(groups) - 1) / 2)
            for pi, p in enumerate(patients):
                y = [r["rmse_deg"] for r in ok if (r["controller"], r["config"]) == g
                     and r["joint"] == joint and r["patient"] == p]
                vals += y
                ax.scatter(pi + off + rng.uniform(-0.05, 0.05, len(y)), y, s=8, alpha=0.5,
                           color=f"C{gi}", label=_group_label(g, many) if pi == 0 else None)
                if y:
                    ax.hlines(np.median(y), pi + off - 0.1, pi + off + 0.1, color="k", lw=1.5)
        ax.set_xticks(range(len(patients)), patients, rotation=20)
        _log_if_wide(ax, vals)
        ax.set_ylabel(f"{joint} RMSE (deg)")
        ax.grid(alpha=0.3, axis="y")
        for li, (fields, factor) in enumerate(legs, start=1):
            ax = axes[ji, li]
            for gi, g in enumerate(groups):
                rs = [r for r in ok if (r["controller"], r["config"]) == g and r["joint"] == joint]
                x = np.array([factor[r["patient"]] for r in rs])
                y = np.array([r["rmse_deg"] for r in rs])
                ax.scatter(x, y, s=8, alpha=0.5, color=f"C{gi}")
                xs = np.unique(x)
                ax.plot(xs, [np.median(y[x == s]) for s in xs], color=f"C{gi}", lw=1.2)
            _log_if_wide(ax, vals)
            ax.set_xlabel(" ".join(fields) + " (x Table 1a)", fontsize=8)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title("RMSE per patient (bar: median)")
    return _save(fig, path)


def plot_worst_case(store: Any, worst: Mapping[str, Any], rmse_from_s: float,
                    path: Path) -> Path:
    """The tracking plot (report.plot_tracking) of one case, every controller it ran."""
    traces = store.traces(worst["case_key"])
    runs = [RunTrace(LABELS.get(k, k), tr["t_s"], tr["q_rad"], tr["q_ref_rad"],
                     rmse_from_s=rmse_from_s) for k, tr in traces.items()]
    rm = "; ".join(f"{LABELS.get(k, k)} hip {v['hip']:.2f}, knee {v['knee']:.2f} deg"
                   for k, v in worst["rmse_all_deg"].items())
    return plot_tracking(runs, path, title=f"{worst['case_id']}\nRMSE {rm}")


# ---- report and summary ---------------------------------------------------------------------

def _f(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def write_outputs(grid: Any, out: Path, outcomes: Sequence[Any], store: Any, *,
                  command: str, executor: str, wall_time_s: float,
                  cases_run: int) -> dict[str, Any]:
    """results.csv, the figures, report.md and summary.json in ``out``; returns the summary."""
    from gpcleg_ros.study import PATIENT_PRESETS, PRESET_REASONS, code_version

    rows = tidy_rows(outcomes, grid.controllers, grid.strides)
    csv_path = write_csv(out / "results.csv", rows)
    med = medians(rows)
    paired = paired_statistics(rows)
    worst = worst_cases(outcomes, grid.controllers)
    ok = [o for o in outcomes if o.result is not None]
    failures = [{"case_id": o.case.id, "case_key": o.key, "error": o.error}
                for o in outcomes if o.result is None]
    figdir = out / "figures"
    figures: dict[str, Path] = {}
    if _ok(rows):
        figures["RMSE distribution per controller and joint"] = \
            plot_rmse_distribution(rows, figdir / "rmse_distribution.png")
        figures["RMSE against the patient and its leg parameters"] = \
            plot_rmse_vs_patient(rows, figdir / "rmse_vs_patient.png")
        figures["RMSE against stride time"] = plot_rmse_vs_stride(rows, figdir / "rmse_vs_stride.png")
    by_key = {o.key: o for o in ok}
    for i, w in enumerate(worst, start=1):
        o = by_key[w["case_key"]]
        rmse_from = o.result["runs"][w["controller"]]["rmse_from_s"]
        w["figure"] = plot_worst_case(store, w, rmse_from, figdir / f"worst_{i}.png")
    idents = []
    for k in dict.fromkeys(o.identification_key for o in outcomes if o.identification_key):
        o = next(x for x in outcomes if x.identification_key == k)
        info = store.model(k)
        entry: dict[str, Any] = {"key": k, "patient": o.case.patient.name,
                                 "config": o.case.config.label, "ok": info is not None}
        if info is not None:
            phi, phi_true = np.array(info["phi"]), np.array(info["phi_true"])
            entry.update(phi=info["phi"], phi_true=info["phi_true"],
                         error_pct=(100 * (phi / phi_true - 1)).tolist(),
                         condition_number=info.get("condition_number"),
                         stage2=info.get("stage2"), model_file=str(
                             store.models / k / "identified_model.yaml"))
        idents.append(entry)

    rel = {c: os.path.relpath(p, out) for c, p in figures.items()}
    summary = _finite_or_none({
        "grid": grid.to_json(), "code_version": code_version(), "command": command,
        "executor": executor, "wall_time_s": round(wall_time_s, 2),
        "cases": {"total": len(outcomes), "ok": len(ok), "failed": len(failures),
                  "run_now": cases_run, "from_store": sum(o.cached for o in outcomes)},
        "csv": os.path.relpath(csv_path, out), "report": "report.md",
        "figures": rel, "medians": med, "paired": paired,
        "worst": [{**{k: v for k, v in w.items() if k != "figure"},
                   "figure": os.path.relpath(w["figure"], out)} for w in worst],
        "identification": idents, "failures": failures})

    parts = ["# gpcleg_ros population study", "", "Produced by:", "", "```", command, "```", ""]
    if grid.description:
        parts += [grid.description.strip(), ""]
    g = grid.to_json()
    parts += [
        f"Grid `{grid.path.name}`: {len(grid.gaits)} gait(s) x {len(grid.patients)} patient(s) "
        f"x {len(grid.stride_times_s)} stride time(s) x {len(grid.configs)} config(s) = "
        f"**{len(outcomes)} cases**, controllers {', '.join(LABELS[c] for c in grid.controllers)}, "
        f"{grid.strides:g} strides per run; metrics from the end of the first stride. "
        f"Finished {len(ok)}, failed {len(failures)} ({cases_run} run now, "
        f"{summary['cases']['from_store']} from the store). Ran on {executor} in "
        f"{wall_time_s:.0f} s; code {summary['code_version']}.", "",
        f"Stride times {', '.join(f'{s:g}' for s in g['stride_time_s'])} s; configs "
        f"{', '.join(c['label'] for c in g['configs'])}.", ""]
    if med:
        parts += ["## RMSE per controller and joint (deg, over the finished cases)", "",
                  _md_table(("config", "controller", "joint", "n", "median", "quartiles",
                             "min", "max", "case of the max"),
                            [(m["config"], LABELS[m["controller"]], m["joint"], str(m["n"]),
                              f"**{m['median_rmse_deg']:.3f}**",
                              f"{m['p25_rmse_deg']:.3f} - {m['p75_rmse_deg']:.3f}",
                              f"{m['min_rmse_deg']:.3f}", f"{m['max_rmse_deg']:.3f}",
                              m["max_case"]) for m in med]), ""]
    if paired:
        parts += ["## GPC+I against PID on the same cases", "",
                  "Paired RMSE differences (GPC+I minus PID; negative: GPC+I better) and the "
                  "two-sided Wilcoxon signed-rank test (`scipy.stats.wilcoxon`).", "",
                  _md_table(("config", "joint", "pairs", "median GPC+I", "median PID",
                             "median difference", "GPC+I better", "Wilcoxon W", "p", "note"),
                            [(p["config"], p["joint"], str(p["n_pairs"]),
                              f"{p['median_gpc_deg']:.3f}", f"{p['median_pid_deg']:.3f}",
                              f"**{p['median_difference_deg']:+.3f}**",
                              f"{p['gpc_better']} / {p['n_pairs']}",
                              _f(p["wilcoxon_statistic"], "g"), _f(p["wilcoxon_p"], ".3g"),
                              p["note"]) for p in paired]), ""]
    for caption, p in rel.items():
        parts += [f"### {caption}", "", f"![{caption}]({p})", ""]
    if worst:
        kind = LABELS[worst[0]["controller"]]
        parts += [f"## The worst {len(worst)} cases ({kind}, the case's worse joint)", "",
                  _md_table(("rank", "case", "joint", f"{kind} RMSE", "every run"),
                            [(str(i), w["case_id"], w["joint"], f"{w['rmse_deg']:.3f}",
                              "; ".join(f"{LABELS[k]} {v['hip']:.2f} / {v['knee']:.2f}"
                                        for k, v in w["rmse_all_deg"].items()))
                             for i, w in enumerate(worst, start=1)]), ""]
        for i, w in enumerate(summary["worst"], start=1):
            parts += [f"### {i}. {w['case_id']}", "", f"![worst {i}]({w['figure']})", ""]
    parts += ["## Patients", "", "Factors on the config's leg (Table 1a in the shipped "
              "configs), then explicit values.", "",
              _md_table(("patient", "scale factors", "explicit leg.*", "why"),
                        [(p.name, ", ".join(f"{n} x {f:g}" for n, f in p.scale) or "-",
                          ", ".join(f"{n} = {v:g}" for n, v in p.leg) or "-",
                          PRESET_REASONS.get(p.name, "")
                          if dict(p.scale) == PATIENT_PRESETS.get(p.name) and not p.leg else "")
                         for p in grid.patients]), ""]
    if idents:
        parts += ["## Identification (once per patient and config)", "",
                  _md_table(("patient", "config", "max abs error phi1-5 (%)", "model"),
                            [(e["patient"], e["config"],
                              _f(max(abs(x) for x in e["error_pct"][:5]), ".2f")
                              if e["ok"] else "failed",
                              os.path.relpath(e["model_file"], out) if e["ok"] else "-")
                             for e in idents]), ""]
    if failures:
        parts += [f"## Failed cases ({len(failures)}; they run again on the next run)", "",
                  _md_table(("case", "key", "error"),
                            [(f["case_id"], f["case_key"] or "-",
                              (f["error"] or "").replace("|", "\\|").replace("\n", " ")[:300])
                             for f in failures]), ""]
    parts += ["## Files", "",
              "- `results.csv`: one row per case x controller x joint (`gpcleg_ros.study_report.CSV_COLUMNS`).",
              "- `cases/<key>/params.yaml`: each case's parameters file; "
              "`experiment --config cases/<key>/params.yaml --strides N` runs it alone; "
              "`result.json`, `traces.npz`, `case.log` beside it.",
              "- `models/<key>/identified_model.yaml`: the model of each patient and config.",
              "- `summary.json`: the grid, medians, paired statistics, worst cases, failures.",
              ""]
    (out / "report.md").write_text("\n".join(parts), encoding="utf-8")
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(out / "summary.json")
    return summary
