"""Adaptation benchmark: issue 11's adaptation targets, from the adaptation scenario.

Run: ``.venv/bin/python bench/bench_adaptation.py`` (about a minute): runs
``experiment --scenario adaptation`` (1 kHz, ``config/fast_1khz.yaml``: a patient with masses
and inertias x 1.3 walking 12 strides from the default leg's model, a +30 % shank load from
stride 7; gpcleg_ros/adaptation_scenario.py) in a process of its own, writes its output to
``--output DIR`` (default a temporary directory) and prints the RMSE of every stride of the
adaptive GPC+I, the fixed-model GPC+I, the PID and the re-identified GPC+I, then the targets:

* from the start, the adaptive RMSE within 1.2 x the re-identified one in at most 5 strides;
* after the load change, back within 1.2 x in at most 5 strides;
* no swap adds a command step above the run's p99 sample-to-sample change.

Options: ``--strides N``, ``--config NAME|FILE``, ``--output DIR``. Lockstep: the figures do
not depend on the machine's speed (only the wall time printed last does).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--strides", type=int, default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--output", type=Path, default=None)
    args = ap.parse_args()
    print(f"# bench_adaptation  {time.strftime('%Y-%m-%d %H:%M')}  {bl.machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        out = (args.output or Path(tmp) / "adaptation").resolve()
        cmd = [str(bl.BIN / "experiment"), "--scenario", "adaptation", "--output", str(out),
               "--overwrite"]
        if args.strides is not None:
            cmd += ["--strides", str(args.strides)]
        if args.config is not None:
            cmd += ["--config", args.config]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=1800)
        wall = time.perf_counter() - t0
        summary = json.loads((out / "adaptation_summary.json").read_text())
    sc, t = summary["scenario"], summary["targets"]
    print(f"# {sc['config']} ({sc['rate_hz']:g} Hz), patient x{sc['scale']:g}, "
          f"+{100 * sc['load_fraction']:g} % shank load from stride {sc['change_stride']} "
          f"({sc['change_s']:g} s), {sc['strides']} strides of {sc['stride_time_s']:g} s")
    per = summary["rmse_per_stride_deg"]
    kinds = list(per)
    print("| stride | " + " | ".join(f"{k} hip / knee (deg)" for k in kinds) + " |")
    print("|---:|" + "---:|" * len(kinds))
    for i in range(len(per[kinds[0]])):
        print(f"| {i + 1} | " + " | ".join(f"{per[k][i][0]:.3f} / {per[k][i][1]:.3f}"
                                          for k in kinds) + " |")
    med = t["reidentified_median_deg"]
    print(f"re-identified median stride: before the change {med['before'][0]:.3f} / "
          f"{med['before'][1]:.3f} deg, after {med['after'][0]:.3f} / {med['after'][1]:.3f} deg")
    print(f"strides until within {t['ratio']:g}x (target <= {t['strides']}): from the start "
          f"{t['strides_to_target_from_start']}, after the change "
          f"{t['strides_to_target_after_change']}")
    print(f"largest step a swap added: hip {t['max_swap_step_Nm']['hip']:.3g} N m, knee "
          f"{t['max_swap_step_Nm']['knee']:.3g} N m; the run's p99 step: hip "
          f"{t['command_step_p99_Nm']['hip']:.3g}, knee {t['command_step_p99_Nm']['knee']:.3g}")
    for j, rows in summary["swaps"].items():
        print(f"{j} swaps at " + ", ".join(f"{r[0]:.2f} s" for r in rows))
    for name, ok in t["met"].items():
        print(f"{'met' if ok else 'NOT MET'}: {name}")
    print(f"(wall time {wall:.1f} s, the scenario's own {summary['wall_time_s']:.1f} s)")
    return 0 if all(t["met"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
