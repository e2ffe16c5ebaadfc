"""Figures (PNG, matplotlib Agg), the Markdown report and ``summary.json``.

Everything takes arrays or :class:`gpcleg_ros.analysis.BagAnalysis` objects; nothing here
reads bags or runs ROS. Figures:

* :func:`plot_tracking`: per joint, the reference and several runs overlaid (paper Fig. 6);
* :func:`plot_tracking_error`: reference minus measured, per joint and run;
* :func:`plot_motor`: motor voltage and current per joint and run;
* :func:`plot_identification_fit`: measured vs model-predicted torque (stage 1, Figs. 3-4,
  and stage 2), from arrays the identification produces.

``summary.json`` schema (:func:`write_summary`, checked by :func:`validate_summary`)::

    {"identification": {"phi": [9], "phi_true": [9], "phi_paper": [9],
                        "error_pct": [9], "paper_error_pct": [9], ...extra},
     "runs": {"gpc": {"bag": path, "rmse_from_s": t, "rmse_deg": {"hip": x, "knee": x}, ...},
              "pid": {...}}}
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MPLBACKEND", "Agg")
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

JOINTS: tuple[str, str] = ("hip", "knee")

#: The paper's identified values, Table 2 ("identified value" column).
PAPER_PHI: tuple[float, ...] = (1.2217, 0.0623, 0.0296, 18.4988, 1.5420, 0.9072, 0.686,
                                1.0885, 0.75)

#: Eq. (7), corrected (shared/docs/model-notes.md), and units.
PHI_DEFINITIONS: tuple[tuple[str, str], ...] = (
    ("m1 lc1^2 + m2 l1^2 + m2 lc2^2 + I1 + I2", "kg m^2"),
    ("l1 m2 lc2", "kg m^2"),
    ("m2 lc2^2 + I2", "kg m^2"),
    ("g (lc1 m1 + m2 l1)", "N m"),
    ("g m2 lc2", "N m"),
    ("b1", "N m s"),
    ("b2", "N m s"),
    ("fc1", "N m"),
    ("fc2", "N m"),
)


class ReportError(ValueError):
    """Bad input to a figure, the report or the summary; the message names it."""


@dataclass(frozen=True, eq=False)
class RunTrace:
    """What the run figures need from one run (times in s)."""

    label: str
    t_s: np.ndarray                     # (n,)
    q_rad: np.ndarray                   # (n, 2)
    q_ref_rad: np.ndarray               # (n, 2)
    motor_t_s: np.ndarray | None = None  # (m,)
    voltage_V: np.ndarray | None = None  # (m, 2)
    current_A: np.ndarray | None = None  # (m, 2)
    rmse_from_s: float | None = None

    @classmethod
    def from_analysis(cls, label: str, a: Any) -> RunTrace:
        return cls(label, a.t_s, a.q_rad, a.q_ref_rad, a.motor_t_s, a.voltage_V, a.current_A,
                   a.rmse_from_s)


def _traces(runs: Mapping[str, Any] | Sequence[RunTrace]) -> list[RunTrace]:
    if isinstance(runs, Mapping):
        out = [r if isinstance(r, RunTrace) else RunTrace.from_analysis(k, r)
               for k, r in runs.items()]
    else:
        out = list(runs)
    if not out:
        raise ReportError("runs: need at least one run to plot")
    for r in out:
        n = np.shape(r.t_s)[0]
        for name in ("q_rad", "q_ref_rad"):
            if np.shape(getattr(r, name)) != (n, 2):
                raise ReportError(f"run {r.label!r}: {name} has shape "
                                  f"{np.shape(getattr(r, name))}, expected ({n}, 2)")
    return out


def _angles_deg(q: np.ndarray, angles: str) -> np.ndarray:
    """Model angles to degrees; 'anatomical' shows knee flexion (= -q2) positive."""
    d = np.degrees(np.asarray(q, dtype=float))
    if angles == "anatomical":
        d = d * np.array([1.0, -1.0])
    elif angles != "model":
        raise ReportError(f"angles={angles!r}: must be 'anatomical' or 'model'")
    return d


_ANGLE_LABEL = {"anatomical": ("hip flexion (deg)", "knee flexion (deg)"),
                "model": ("q1 hip (deg)", "q2 knee (deg, = -flexion)")}


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _finish(fig: Any, axes: Any, title: str, path: str | Path) -> Path:
    """Grid, legend on the first axes, title, time label on the last; save."""
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def plot_tracking(runs: Mapping[str, Any] | Sequence[RunTrace], path: str | Path, *,
                  angles: str = "anatomical", title: str = "Joint tracking") -> Path:
    """Per joint: the reference (from the first run) and every run's measured angle."""
    traces = _traces(runs)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ref = traces[0]
    for j, ax in enumerate(axes):
        ax.plot(ref.t_s, _angles_deg(ref.q_ref_rad, angles)[:, j], "k--", lw=1.5,
                label="reference")
        for r in traces:
            ax.plot(r.t_s, _angles_deg(r.q_rad, angles)[:, j], lw=1.0, label=r.label)
        if ref.rmse_from_s:
            ax.axvline(ref.rmse_from_s, color="0.6", lw=0.8, ls=":", label="metrics from")
        ax.set_ylabel(_ANGLE_LABEL[angles][j])
    return _finish(fig, axes, title, path)


def plot_tracking_error(runs: Mapping[str, Any] | Sequence[RunTrace], path: str | Path, *,
                        title: str = "Tracking error (reference - measured)") -> Path:
    """Per joint: reference minus measured angle, deg, every run."""
    traces = _traces(runs)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j, ax in enumerate(axes):
        for r in traces:
            ax.plot(r.t_s, np.degrees(r.q_ref_rad[:, j] - r.q_rad[:, j]), lw=1.0, label=r.label)
        ax.axhline(0.0, color="k", lw=0.5)
        if traces[0].rmse_from_s:
            ax.axvline(traces[0].rmse_from_s, color="0.6", lw=0.8, ls=":")
        ax.set_ylabel(f"{JOINTS[j]} error (deg)")
    return _finish(fig, axes, title, path)


def plot_motor(runs: Mapping[str, Any] | Sequence[RunTrace], path: str | Path, *,
               title: str = "Motor voltage and current") -> Path:
    """Voltage (top row) and current (bottom row) per joint (columns), every run that has
    motor data. ReportError if none has."""
    traces = [r for r in _traces(runs) if r.motor_t_s is not None]
    if not traces:
        raise ReportError("runs: no run has motor data (/motor_states) to plot")
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for r in traces:
        for j in range(2):
            axes[0, j].plot(r.motor_t_s, np.asarray(r.voltage_V)[:, j], lw=0.9, label=r.label)
            axes[1, j].plot(r.motor_t_s, np.asarray(r.current_A)[:, j], lw=0.9, label=r.label)
    for j in range(2):
        axes[0, j].set_title(f"{JOINTS[j]}")
        axes[0, j].set_ylabel("voltage (V)")
        axes[1, j].set_ylabel("current (A)")
        axes[1, j].set_xlabel("time (s)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def plot_rmse_per_stride(series: Mapping[str, np.ndarray], path: str | Path, *,
                         change_stride: int | None = None,
                         targets: Mapping[str, np.ndarray] | None = None,
                         title: str = "RMSE per stride") -> Path:
    """Per joint, each run's RMSE of every stride (``series``: label -> (k, 2) deg), on a log
    axis; ``change_stride``: the first stride after a load change (a vertical line);
    ``targets``: label -> (k, 2) deg, drawn dashed (e.g. 1.2 x the re-identified RMSE)."""
    if not series:
        raise ReportError("series: need at least one run")
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for j, ax in enumerate(axes):
        for label, v in series.items():
            v = np.asarray(v, dtype=float)
            if v.ndim != 2 or v.shape[1] != 2:
                raise ReportError(f"series {label!r}: shape {v.shape}, expected (k, 2)")
            ax.plot(np.arange(1, v.shape[0] + 1), v[:, j], "o-", ms=3, label=label)
        for label, v in (targets or {}).items():
            v = np.asarray(v, dtype=float)
            ax.step(np.arange(1, v.shape[0] + 1), v[:, j], "k--", where="mid", lw=1,
                    label=label)
        if change_stride is not None:
            ax.axvline(change_stride - 0.5, color="grey", lw=1)
        ax.set_yscale("log")
        ax.set_ylabel(f"{JOINTS[j]} RMSE (deg)")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("stride")
    return _save(fig, path)


def plot_model_history(updates: Mapping[str, tuple[np.ndarray, np.ndarray]],
                       swaps: Mapping[str, np.ndarray], path: str | Path, *,
                       true_values: Mapping[str, Sequence[tuple[float, float, float]]] | None = None,
                       change_s: float | None = None,
                       title: str = "Model parameters over time") -> Path:
    """Per joint, the SISO inertia a, damping b and stiffness c of every model update
    (``updates``: joint -> (t_s (n,), abc (n, 3))) as dots and of the model in force (``swaps``:
    joint -> (m, 4) rows [t_s, a, b, c], first row the start) as a step line; ``true_values``:
    joint -> [(t_from_s, a, b, c), ...] the leg's own values (dashed); ``change_s``: the load
    change."""
    names = ("a (kg m^2)", "b (N m s/rad)", "c (N m/rad)")
    fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
    for j, joint in enumerate(JOINTS):
        t_u, abc = updates.get(joint, (np.zeros(0), np.zeros((0, 3))))
        sw = np.asarray(swaps.get(joint, np.zeros((0, 4))), dtype=float).reshape(-1, 4)
        for i in range(3):
            ax = axes[i, j]
            if len(t_u):
                ax.plot(t_u, np.asarray(abc)[:, i], ".", ms=5, label="estimates")
            if len(sw):
                ax.step(sw[:, 0], sw[:, 1 + i], where="post", label="in force")
            for k, (t0, *v) in enumerate((true_values or {}).get(joint, [])):
                ax.axhline(v[i], ls="--", lw=1, color=f"C{2 + k}", label=f"leg from {t0:g} s")
            if change_s is not None:
                ax.axvline(change_s, color="grey", lw=1)
            ax.set_ylabel(f"{joint} {names[i]}", fontsize=8)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[0, 0].set_title(title, fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return _save(fig, path)


def plot_identification_fit(t_s: np.ndarray, measured_Nm: np.ndarray, predicted_Nm: np.ndarray,
                            path: str | Path, *, title: str = "Identification fit",
                            ylabel: str = "torque (N m)",
                            labels: tuple[str, str] = ("measured", "model")) -> Path:
    """Per joint: measured torque and the identified model's prediction, and the residual.

    Use it for stage 1 (the 9-parameter model, t (n,), torques (n, 2)) and for stage 2
    (each joint's SISO model: columns may hold NaN where a joint was not excited)."""
    t = np.asarray(t_s, dtype=float)
    meas = np.asarray(measured_Nm, dtype=float)
    pred = np.asarray(predicted_Nm, dtype=float)
    if t.ndim != 1 or meas.shape != (t.size, 2) or pred.shape != (t.size, 2):
        raise ReportError(f"identification fit: t_s {t.shape}, measured_Nm {meas.shape}, "
                          f"predicted_Nm {pred.shape}: expected (n,), (n, 2), (n, 2)")
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True,
                             gridspec_kw={"height_ratios": [3, 1]})
    for j in range(2):
        ok = np.isfinite(meas[:, j]) & np.isfinite(pred[:, j])
        res = meas[ok, j] - pred[ok, j]
        rms = float(np.sqrt(np.mean(res**2))) if res.size else float("nan")
        axes[0, j].plot(t, meas[:, j], lw=0.9, label=labels[0])
        axes[0, j].plot(t, pred[:, j], lw=0.9, ls="--", label=labels[1])
        axes[0, j].set_title(f"{JOINTS[j]} (residual RMS {rms:.3g})")
        axes[0, j].set_ylabel(ylabel)
        axes[1, j].plot(t[ok], res, lw=0.7, color="C3")
        axes[1, j].set_ylabel("residual")
        axes[1, j].set_xlabel("time (s)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# Tables, Markdown, summary.json
# ---------------------------------------------------------------------------------------------

def _vec9(name: str, v: Any) -> list[float]:
    arr = np.asarray(v, dtype=float).ravel()
    if arr.shape != (9,):
        raise ReportError(f"{name}: expected 9 values (Eq. 7), got shape {arr.shape}")
    return [float(x) for x in arr]


def _pct(est: float, true: float) -> float:
    return 100.0 * (est - true) / true if true != 0.0 else float("nan")


def table2_rows(phi: Sequence[float], phi_true: Sequence[float],
                phi_paper: Sequence[float] = PAPER_PHI) -> list[dict[str, Any]]:
    """The paper's Table 2 with our column: one dict per parameter (signed errors, %)."""
    phi, phi_true, phi_paper = (_vec9("phi", phi), _vec9("phi_true", phi_true),
                                _vec9("phi_paper", phi_paper))
    return [{"name": f"phi{i + 1}", "definition": PHI_DEFINITIONS[i][0],
             "unit": PHI_DEFINITIONS[i][1], "true": phi_true[i], "paper": phi_paper[i],
             "ours": phi[i], "paper_error_pct": _pct(phi_paper[i], phi_true[i]),
             "error_pct": _pct(phi[i], phi_true[i])} for i in range(9)]


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def table2_markdown(phi: Sequence[float], phi_true: Sequence[float],
                    phi_paper: Sequence[float] = PAPER_PHI) -> str:
    rows = [(r["name"], f"`{r['definition']}`", r["unit"], f"{r['true']:.4f}",
             f"{r['paper']:.4f}", f"{r['paper_error_pct']:+.1f}", f"{r['ours']:.4f}",
             f"{r['error_pct']:+.1f}") for r in table2_rows(phi, phi_true, phi_paper)]
    return _md_table(("parameter", "definition", "unit", "true", "paper", "paper error %",
                      "ours", "our error %"), rows)


def _f(x: Any, fmt: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def metrics_markdown(runs: Mapping[str, Any]) -> str:
    """Metrics per controller and joint (RMSE, max |e|, IAE, command, energy)."""
    rows = []
    for label, a in runs.items():
        s = a.summary() if hasattr(a, "summary") else a
        for j in JOINTS:
            rows.append((label, j, _f(s["rmse_deg"][j], ".3f"),
                         _f(s.get("max_abs_deg", {}).get(j), ".3f"),
                         _f(s.get("iae_rad_s", {}).get(j), ".4f"),
                         _f(s.get("command_peak", {}).get(j), ".2f"),
                         _f(s.get("command_rms", {}).get(j), ".2f"),
                         _f(s.get("energy_drawn_J", {}).get(j), ".2f")))
    return _md_table(("controller", "joint", "RMSE (deg)", "max abs error (deg)", "IAE (rad s)",
                      "peak command", "RMS command", "electrical energy drawn (J)"), rows)


def write_report(path: str | Path, *, runs: Mapping[str, Any],
                 phi: Sequence[float] | None = None, phi_true: Sequence[float] | None = None,
                 phi_paper: Sequence[float] = PAPER_PHI,
                 figures: Mapping[str, str | Path] | None = None,
                 title: str = "gpcleg_ros experiment report", command: str | None = None,
                 notes: Sequence[str] = ()) -> Path:
    """Write the Markdown report: Table 2 (if ``phi``), the metrics table, the figures
    (``caption -> PNG path``, linked relative to the report)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    parts = [f"# {title}", ""]
    if command:
        parts += ["Produced by:", "", "```", command, "```", ""]
    if phi is not None:
        if phi_true is None:
            raise ReportError("write_report: phi given without phi_true")
        parts += ["## Identified parameters (paper Table 2)", "",
                  table2_markdown(phi, phi_true, phi_paper), ""]
    if runs:
        first = next(iter(runs.values()))
        t_from = first.rmse_from_s if hasattr(first, "rmse_from_s") else first["rmse_from_s"]
        parts += ["## Tracking and effort per controller and joint", "",
                  f"RMSE of the `/joint_states` positions against the reference at the same "
                  f"instants, from {t_from:g} s after the first state to the end of the run.",
                  "", metrics_markdown(runs), ""]
    for caption, fig in (figures or {}).items():
        rel = os.path.relpath(Path(fig), path.parent)
        parts += [f"### {caption}", "", f"![{caption}]({rel})", ""]
    if notes:
        parts += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def _finite_or_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, np.generic):
        return _finite_or_none(x.item())
    if isinstance(x, np.ndarray):
        return _finite_or_none(x.tolist())
    return x


def build_summary(*, runs: Mapping[str, Any], phi: Sequence[float] | None = None,
                  phi_true: Sequence[float] | None = None,
                  phi_paper: Sequence[float] = PAPER_PHI,
                  identification_extra: Mapping[str, Any] | None = None,
                  extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The summary dict (see the module docstring). ``runs``: name -> BagAnalysis or an
    already plain run entry. Non-finite numbers become ``null`` (strict JSON)."""
    out: dict[str, Any] = {}
    if phi is not None or phi_true is not None:
        if phi is None or phi_true is None:
            raise ReportError("summary: phi and phi_true go together")
        rows = table2_rows(phi, phi_true, phi_paper)
        ident = {"phi": _vec9("phi", phi), "phi_true": _vec9("phi_true", phi_true),
                 "phi_paper": _vec9("phi_paper", phi_paper),
                 "error_pct": [r["error_pct"] for r in rows],
                 "paper_error_pct": [r["paper_error_pct"] for r in rows]}
        ident.update(identification_extra or {})
        out["identification"] = ident
    out["runs"] = {k: (v.summary() if hasattr(v, "summary") else dict(v)) for k, v in runs.items()}
    out.update(extra or {})
    return _finite_or_none(out)


def validate_summary(obj: Mapping[str, Any], *, require_identification: bool = True) -> None:
    """Check the ``summary.json`` schema; ReportError names the first bad key."""
    def need(cond: bool, what: str) -> None:
        if not cond:
            raise ReportError(f"summary.json: {what}")

    need(isinstance(obj, Mapping), "top level must be an object")
    if require_identification or "identification" in obj:
        ident = obj.get("identification")
        need(isinstance(ident, Mapping), "'identification' must be an object")
        for key in ("phi", "phi_true"):
            v = ident.get(key)
            need(isinstance(v, list) and len(v) == 9
                 and all(isinstance(x, (int, float)) for x in v),
                 f"'identification.{key}' must be a list of 9 numbers, got {v!r}")
    runs = obj.get("runs")
    need(isinstance(runs, Mapping) and len(runs) > 0, "'runs' must be a non-empty object")
    for name, run in runs.items():
        need(isinstance(run, Mapping), f"'runs.{name}' must be an object")
        need(isinstance(run.get("bag"), str), f"'runs.{name}.bag' must be a path string")
        t = run.get("rmse_from_s")
        need(isinstance(t, (int, float)) and t >= 0, f"'runs.{name}.rmse_from_s' must be a "
                                                     f"number >= 0, got {t!r}")
        r = run.get("rmse_deg")
        need(isinstance(r, Mapping) and all(isinstance(r.get(j), (int, float)) for j in JOINTS),
             f"'runs.{name}.rmse_deg' must map 'hip' and 'knee' to numbers, got {r!r}")


def write_summary(path: str | Path, **kwargs: Any) -> dict[str, Any]:
    """Build (:func:`build_summary`), validate and write ``summary.json``; returns the dict."""
    data = build_summary(**kwargs)
    validate_summary(data, require_identification="identification" in data)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(path)
    return data


def run_figures(runs: Mapping[str, Any], outdir: str | Path, *,
                angles: str = "anatomical") -> dict[str, Path]:
    """The run figures into ``outdir`` (tracking, error, motor if any); caption -> path."""
    outdir = Path(outdir)
    figs = {"Joint tracking (paper Fig. 6)": plot_tracking(runs, outdir / "tracking.png",
                                                          angles=angles),
            "Tracking error": plot_tracking_error(runs, outdir / "tracking_error.png")}
    if any(getattr(a, "motor_t_s", None) is not None for a in runs.values()):
        figs["Motor voltage and current"] = plot_motor(runs, outdir / "motor.png")
    return figs
