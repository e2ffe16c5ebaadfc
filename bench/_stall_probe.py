"""Stall probe: a bare Python loop that sleeps one period (no ROS) and records when it woke late.

Not a benchmark itself; ``bench_realtime.py`` runs it for the machine floor and next to every
graph run. Usage::

    python bench/_stall_probe.py --period 0.001 --priority 95 --seconds 10 --cpu 0 --out p.json

It runs for ``--seconds`` (0 = until SIGINT/SIGTERM), then writes JSON to ``--out``:

* ``wakeups``, ``lost_periods`` (the whole periods by which wake-ups came late),
  ``stalls_over_5ms``, ``worst_s``: the machine floor;
* ``stalls``: ``[[from_s, to_s], ...]`` for every wake-up more than ``--threshold`` late,
  CLOCK_MONOTONIC s (the clock of ``time.perf_counter``, the same in every process). The
  loop slept at ``prev`` for one period and woke at ``now``: the machine ran nothing of it
  for at least ``now - prev - period``, and that gap ends when the loop runs again, so
  ``[prev + period, now]`` lies inside the stall for sure (its true start may be earlier);
* ``priority``: the SCHED_FIFO priority it got (0 when the system refused, with ``error``);
  ``cpu``: the CPU it was pinned to (``--cpu``, -1 = not pinned).

A probe at a SCHED_FIFO priority above the graph's is not delayed by the graph, only by the
machine: the kernel, interrupts, or the host descheduling the virtual CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--period", type=float, default=0.001, help="sleep per wake-up, s")
    ap.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--seconds", type=float, default=0.0, help="run time, s (0: until SIGINT)")
    ap.add_argument("--threshold", type=float, default=2e-4,
                    help="lateness from which a wake-up is recorded as a stall, s")
    ap.add_argument("--cpu", type=int, default=-1, help="pin to this CPU (-1: not pinned)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    info: dict = {"period_s": args.period, "threshold_s": args.threshold, "priority": 0,
                  "cpu": args.cpu}
    if args.cpu >= 0:
        os.sched_setaffinity(0, {args.cpu})
    try:
        if args.priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
            info["priority"] = args.priority
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError as exc:
        info["error"] = f"SCHED_FIFO {args.priority} refused: {exc}"
    stop = [False]

    def on_signal(_sig: int, _frame: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    period, threshold = args.period, args.threshold
    # Preallocated: no allocation in the loop but the append of a stall.
    stalls: list[tuple[float, float]] = []
    n = lost = over_5ms = 0
    worst = 0.0
    start = prev = time.perf_counter()
    t_end = start + args.seconds if args.seconds > 0 else float("inf")
    while not stop[0]:
        time.sleep(period)
        now = time.perf_counter()
        over = now - prev - period
        n += 1
        if over > threshold:
            stalls.append((prev + period, now))
            lost += int(over / period)
            if over > 0.005:
                over_5ms += 1
            if over > worst:
                worst = over
        prev = now
        if now > t_end:
            break
    info.update(start_s=start, end_s=prev, wakeups=n, lost_periods=lost,
                stalls_over_5ms=over_5ms, worst_s=worst, stalls=stalls)
    with open(args.out, "w", encoding="ascii") as f:
        json.dump(info, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
