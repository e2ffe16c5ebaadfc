"""``analyze``: metrics and figures from rosbag2 bags (MCAP or sqlite3).

Works on any bag that has ``/joint_states`` and ``/gait_reference``, including one from
``ros2 bag record`` on a real system::

    ros2 run gpcleg_ros analyze bags/gpc bags/pid --output out/ --json out/metrics.json

Prints the metrics table (per bag and joint) and writes ``tracking.png``,
``tracking_error.png`` and, when the bags have ``/motor_states``, ``motor.png`` into
``--output``. Exit status 0 on success, 2 on a bad bag or argument (the message says why).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S


def _labels(bags: Sequence[str], labels: Sequence[str] | None) -> list[str]:
    if labels:
        if len(labels) != len(bags):
            raise ValueError(f"--labels: {len(labels)} labels for {len(bags)} bags")
        return list(labels)
    out: list[str] = []
    for b in bags:
        p = Path(b)
        name = p.name if p.is_dir() else p.stem
        base, k = name, 2
        while name in out:
            name, k = f"{base}_{k}", k + 1
        out.append(name)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="analyze",
        description="Tracking metrics and figures from rosbag2 bags with /joint_states and "
                    "/gait_reference (MCAP or sqlite3, directory or storage file).")
    p.add_argument("bags", nargs="+", help="bag directories or .mcap/.db3 files")
    p.add_argument("--from-s", type=float, default=None, dest="from_s",
                   help="start of the evaluation window, s after the first state "
                        f"(default: one stride, --stride-time = {DEFAULT_STRIDE_TIME_S} s)")
    p.add_argument("--stride-time", type=float, default=DEFAULT_STRIDE_TIME_S,
                   help="stride time, s; the default --from-s")
    p.add_argument("--output", "-o", default="analysis",
                   help="directory for the figures (default: ./analysis)")
    p.add_argument("--no-figures", action="store_true", help="print the metrics only")
    p.add_argument("--json", default=None, metavar="PATH",
                   help="also write the metrics as JSON ('-' for stdout)")
    p.add_argument("--labels", nargs="+", default=None, help="one label per bag")
    p.add_argument("--joints", nargs=2, default=("hip", "knee"), metavar=("HIP", "KNEE"),
                   help="joint names in the bag (default: hip knee)")
    p.add_argument("--time-source", choices=("auto", "header", "receive"), default="auto",
                   help="state times from header stamps or bag timestamps (default: auto)")
    return p


def main(args: Sequence[str] | None = None) -> int:
    """Console entry point. Exit codes: 0 done, 2 a bad bag or argument, 128 + the signal
    number (130 SIGINT, 143 SIGTERM) when SIGINT/SIGTERM interrupted it (one line says so;
    figures and JSON already written stay)."""
    opts = build_parser().parse_args(args)
    signals = None
    try:
        from gpcleg_ros.nodes.common import ShutdownSignals

        # Offline, no executor: both signals raise KeyboardInterrupt at once.
        signals = ShutdownSignals().install()
        return _analyze(opts)
    except KeyboardInterrupt:
        from gpcleg_ros.nodes.common import report_interrupt
        return report_interrupt("analyze", signals)
    finally:
        if signals is not None:
            signals.uninstall()


def _analyze(opts: argparse.Namespace) -> int:
    """main's body."""
    from gpcleg_ros import analysis, report  # after argparse: --help stays fast

    try:
        labels = _labels(opts.bags, opts.labels)
        runs = {label: analysis.analyze_bag(bag, opts.from_s, stride_time_s=opts.stride_time,
                                            joints=tuple(opts.joints),
                                            time_source=opts.time_source)
                for label, bag in zip(labels, opts.bags)}
    except ValueError as err:  # BagError, AnalysisError, bad labels
        print(f"analyze: error: {err}", file=sys.stderr)
        return 2

    print(analysis.format_table(runs))
    for label, a in runs.items():
        if a.n_reference_held:
            print(f"analyze: warning: {label}: {a.n_reference_held} states in the window are "
                  f"outside the reference's points and were left out", file=sys.stderr)
    if not opts.no_figures:
        figs = report.run_figures(runs, opts.output)
        for path in figs.values():
            print(f"wrote {path}")
    if opts.json:
        data = report.build_summary(runs=runs)
        text = json.dumps(data, indent=2, allow_nan=False)
        if opts.json == "-":
            print(text)
        else:
            Path(opts.json).parent.mkdir(parents=True, exist_ok=True)
            Path(opts.json).write_text(text + "\n", encoding="utf-8")
            print(f"wrote {opts.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
