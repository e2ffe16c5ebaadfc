"""Memory soak benchmark: RSS of every node process over a long realtime run at 1 kHz.

Run: ``.venv/bin/python bench/bench_memory.py`` (issue 14's soak: 30 minutes separate, then 30
minutes composed, plus start-up; ``--minutes 5`` for a quick look).

Options: ``--minutes M`` per mode (default 30), ``--rate HZ`` (default 1000), ``--mode
separate|composed|both`` (default both, one after the other: separate is one process per node,
so RSS is per node; composed is every node in one process), ``--sample-s S`` (default 30),
``--rt-priority P`` (default 0: none), ``--domain N`` (ROS_DOMAIN_ID, default 174; discovery
limited to localhost).

The graph is the realtime one of bench_realtime.py (config/fast_1khz.yaml at 1 kHz). RSS is
VmRSS from /proc/<pid>/status, sampled every ``--sample-s``; "start" is the first sample, taken
once the plant's run statistics have started (every node up, both joints driven, 1 s settled).
Printed per process: RSS at start, after 1 minute, at the end, growth start -> end, growth
after the first minute (issue 14's target: at most 256 KiB), growth over the second half of
the run, and the slope of a least-squares line through the samples from minute 1 on (KiB/min;
a one-off step, e.g. a malloc arena extended once, inflates the slope but not the second-half
growth), plus the plant's step and miss counts so the load is known; the raw samples close
the output.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402
from bench_realtime import DiagnosticsWatcher, start_graph  # noqa: E402

#: Issue 14: no process grows by more than this after its first minute, KiB.
TARGET_KIB = 256


def soak(mode: str, args: argparse.Namespace, params: Path) -> tuple[list, dict | None]:
    """Run the graph in ``mode``; (samples [(s since start, {process: RSS KiB})], plant
    diagnostics values at the end)."""
    env = bl.ros_env(args.domain, "LOCALHOST")
    watch = DiagnosticsWatcher(args.domain)
    group = bl.ProcGroup()
    samples: list[tuple[float, dict[str, int]]] = []
    try:
        procs = start_graph(group, mode, params, args.rt_priority, "events", env)
        t_wait = time.monotonic()
        while True:
            time.sleep(0.2)
            group.check_alive()
            d = watch.get("leg_plant: plant")
            if d is not None and "run_steps" in d[1]:
                break
            if time.monotonic() - t_wait > 90:
                raise RuntimeError(f"the graph did not start in 90 s (logs {group.logdir})")
        t0 = time.monotonic()
        end = t0 + args.minutes * 60.0
        while True:
            now = time.monotonic()
            samples.append((now - t0, {n: bl.rss_kib(p.pid) for n, p in procs.items()}))
            if now >= end:
                break
            while time.monotonic() < min(end, now + args.sample_s):
                time.sleep(0.5)
                group.check_alive()
        plant = watch.get("leg_plant: plant")
    finally:
        group.stop()
        watch.close()
    return samples, (plant[1] if plant else None)


def report(mode: str, samples: list, plant: dict | None) -> bool:
    """Print the table of one mode; True when every process meets TARGET_KIB."""
    names = list(samples[0][1])
    t = np.array([s[0] for s in samples]) / 60.0
    print(f"\n## {mode}")
    print("| process | RSS start MiB | after 1 min | end MiB | growth start -> end KiB | "
          "**growth after minute 1 KiB** | growth over the second half KiB | "
          "slope from min 1 KiB/min |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    ok = True
    for n in names:
        r = np.array([s[1][n] for s in samples], dtype=float)
        i1 = min(int(np.searchsorted(t, 1.0)), r.size - 1)
        m = t >= 1.0
        slope = float(np.polyfit(t[m], r[m], 1)[0]) if m.sum() >= 3 else float("nan")
        half = r[int(np.searchsorted(t, t[-1] / 2.0))]
        after1 = r[-1] - r[i1]
        ok &= bool(after1 <= TARGET_KIB)
        print(f"| {n} | {r[0] / 1024:.1f} | {r[i1] / 1024:.1f} | {r[-1] / 1024:.1f} | "
              f"{r[-1] - r[0]:+.0f} | **{after1:+.0f}** | {r[-1] - half:+.0f} | {slope:+.1f} |")
    if plant:
        print(f"(plant: {plant.get('run_steps')} steps, {plant.get('run_step_misses')} missed, "
              f"{float(plant.get('run_miss_ratio', 0)) * 100:.2f} %; samples at minutes "
              f"{', '.join(f'{x:.1f}' for x in t)})")
    print(f"target (every process grows <= {TARGET_KIB} KiB after minute 1): "
          f"{'met' if ok else 'NOT met'}")
    print("# RSS samples KiB: " + "; ".join(
        f"{n}: " + " ".join(str(s[1][n]) for s in samples) for n in names))
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--mode", default="both", choices=("separate", "composed", "both"))
    ap.add_argument("--sample-s", type=float, default=30.0)
    ap.add_argument("--rt-priority", type=int, default=0)
    ap.add_argument("--domain", type=int, default=174)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="gpcleg_mem_"))
    params = bl.params_for_rate(args.rate, tmp)
    modes = ("separate", "composed") if args.mode == "both" else (args.mode,)
    print(f"# bench_memory  {time.strftime('%Y-%m-%d %H:%M')}  {bl.machine()}")
    print(f"# {', then '.join(modes)}; {args.rate:g} Hz realtime, {args.minutes:g} min each, "
          f"RSS every {args.sample_s:g} s, RT priority {args.rt_priority or 'none'}, "
          f"domain {args.domain}")
    if args.rt_priority:
        bl.supervise_at_rt_priority(max(90, args.rt_priority + 1))
    ok = True
    for mode in modes:
        samples, plant = soak(mode, args, params)
        ok &= report(mode, samples, plant)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
