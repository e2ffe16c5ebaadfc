"""Realtime benchmark: the graph on the wall clock, separate processes and composed.

Run (the full matrix, 60 s per run, about 18 min):

    /work/venv/bin/python bench/bench_realtime.py

Options: ``--duration S`` (measured seconds per run, default 60), ``--rates 100,500,1000,2000``,
``--modes separate,composed``, ``--rt off,on`` (``on`` = ``--rt-priority P`` on every process,
SCHED_FIFO; ``--rt-priority``, default 80), ``--domain N`` (ROS_DOMAIN_ID, default 170),
``--json FILE`` (all figures), ``--executor events|single``.

What runs: ``separate`` = four processes from the console scripts, ``leg_plant``,
``gait_reference``, ``gpc_controller`` as ``gpc_hip`` and as ``gpc_knee``, each with
``--params-file``; ``composed`` = one ``composed --nodes leg_plant,gait_reference,gpc_hip,
gpc_knee`` process. Parameters: config/paper_100hz.yaml at 100 Hz, config/fast_1khz.yaml (the
1 kHz design) with ``rate_hz`` set to the rate at 500 Hz, 1 kHz and 2 kHz. Realtime mode, the
plant on a steady timer. Every run has its own ROS domain (``--domain``) with discovery
limited to localhost; this script's own node only reads /diagnostics (about 4 messages/s).

Figures (from the plant's whole-run statistics on /diagnostics, see leg_plant's docstring;
they start 1 s after both joints are driven, the measurement window is ``--duration`` from
then):

* latency p50 / p99 / max: state published -> both commands received at the plant, ms (a
  step answered more than one period late counts as beyond every bin);
* misses: steps whose two commands had not both arrived at the next tick, % of steps; and
  the misses at punctual ticks: misses minus the periods of ticks that came a whole period or
  more late (lost ticks, "overruns": the plant's own timer was stalled, so those periods had
  no state to answer);
* period error p99 / max: |interval between ticks - 1/rate|, ms;
* CPU per process, % of one core, from /proc/<pid>/stat utime + stime over the window (the
  composed process holds all four nodes);
* misses without a machine stall: a stall probe (``_stall_probe.py``, a bare sleep loop of
  0.5 ms at SCHED_FIFO 95, above the graph) runs next to every graph and records every
  interval in which the machine ran nothing of it for 0.2 ms or more; the plant logs the
  window of every missed step (``miss_log_path``: state published -> the tick that found it
  unanswered, or the lost tick). A miss whose window, or the 3 periods before it
  (``RECOVERY_PERIODS``), overlaps no probe stall is one that the graph itself caused (its
  latency, its own long callbacks, or the processes competing for the two CPUs). The periods
  before count because after a stall the plant catches up with ticks already due and its
  next ticks come early: the states it then publishes have far less than a period to be
  answered. "machine stalled %" is the probes' stalled time over the window.
  A probe sees a stall only where it covers one of its wake-ups, so a short stall may go
  unseen: the figure is an upper bound of the graph's own share. ``--from-json FILE
  --reattribute DIR`` recounts an earlier run from its files.

First, the machine floor (``--floor-s``, default 10 s per rate and RT setting; ``--floor-only``
for just that): the stall probe alone sleeping one period, no ROS, with and without
SCHED_FIFO; "lost" counts the whole periods by which its wake-ups came late, and the line says
which share of the stalls over 5 ms begin in the same 10 ms of every 100 ms of CLOCK_MONOTONIC
(10 % if they came at random). On a virtual machine whose virtual CPUs
the host deschedules, this loop loses periods too; no graph can miss fewer steps than the
periods the machine itself loses at that rate.

The machine is shared: timings are noisy; compare rows of one run, and see the load average
printed with each row.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402


class DiagnosticsWatcher:
    """This process's rclpy node: keeps the newest values of every /diagnostics status."""

    def __init__(self, domain: int) -> None:
        bl.set_ros_env(domain, "LOCALHOST")
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self._rclpy = rclpy
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("bench_diagnostics_watcher", context=self.ctx)
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[float, dict[str, str]]] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                      QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop and self.ctx.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def _on_diag(self, msg) -> None:
        now = time.monotonic()
        with self.lock:
            for st in msg.status:
                self.latest[st.name] = (now, {kv.key: kv.value for kv in st.values})

    def get(self, name: str) -> tuple[float, dict[str, str]] | None:
        with self.lock:
            return self.latest.get(name)

    def clear(self) -> None:
        with self.lock:
            self.latest.clear()

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)


PROBE = Path(__file__).resolve().parent / "_stall_probe.py"
#: The stall probe next to every run: SCHED_FIFO above the graph and this script, so only the
#: machine (kernel, interrupts, the host) can delay it; 0.5 ms sleeps (about 8 % of a core).
PROBE_PRIORITY = 95
PROBE_PERIOD_S = 0.0005


def probe_argv(period: float, priority: int, secs: float, out: Path, cpu: int) -> list[str]:
    return [sys.executable, str(PROBE), "--period", str(period), "--priority", str(priority),
            "--seconds", str(secs), "--cpu", str(cpu), "--out", str(out)]


def cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0))


def merge(intervals: list[list[float]]) -> list[list[float]]:
    """The union of intervals [from_s, to_s], sorted and disjoint."""
    out: list[list[float]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return out


def length(intervals: list[list[float]]) -> float:
    return sum(b - a for a, b in intervals)


def intersect(x: list[list[float]], y: list[list[float]]) -> list[list[float]]:
    """The intersection of two sorted, disjoint interval lists (sorted, disjoint)."""
    i = j = 0
    out: list[list[float]] = []
    while i < len(x) and j < len(y):
        lo, hi = max(x[i][0], y[j][0]), min(x[i][1], y[j][1])
        if hi > lo:
            out.append([lo, hi])
        if x[i][1] < y[j][1]:
            i += 1
        else:
            j += 1
    return out


def phase_lock(stalls: list[list[float]], min_s: float = 0.005, cycle_s: float = 0.1,
               window_s: float = 0.01) -> tuple[int, float]:
    """(n, share): the stalls longer than ``min_s`` and the share of them that begin within
    the busiest ``window_s`` of a ``cycle_s`` cycle of CLOCK_MONOTONIC (window_s / cycle_s =
    10 % if they come at random; near 100 % if something periodic causes them)."""
    import numpy as np
    starts = np.array([a for a, b in stalls if b - a > min_s])
    if starts.size == 0:
        return 0, 0.0
    ph = np.sort(np.mod(starts, cycle_s))
    ext = np.concatenate([ph, ph + cycle_s])       # circular window
    counts = np.searchsorted(ext, ph + window_s, side="right") - np.arange(ph.size)
    return int(starts.size), float(counts.max() / starts.size)


def machine_floor(rt: int, secs: float, period: float, tmpdir: Path) -> dict:
    """The probe alone (no ROS, nothing else of ours running), one pinned to each CPU at once:
    the periods the machine itself loses (wake-ups later than a whole period; the probe on
    the first CPU), the stalls over 5 ms, the worst one, how regular the stalls are in time
    (``phase_lock``), and which share of the stalled time hit every CPU at once."""
    import subprocess
    outs = [tmpdir / f"floor_{rt}_{1 / period:g}_cpu{c}.json" for c in cpus()]
    procs = [subprocess.Popen(probe_argv(period, rt, secs, out, c))
             for c, out in zip(cpus(), outs)]
    for p in procs:
        if p.wait(timeout=secs + 30) != 0:
            raise RuntimeError(f"stall probe exited with {p.returncode}")
    ds = [json.loads(out.read_text()) for out in outs]
    d = ds[0]
    n_big, share = phase_lock(d["stalls"])
    sets = [merge(x["stalls"]) for x in ds]
    union = merge([iv for st in sets for iv in st])
    common = sets[0]
    for st in sets[1:]:
        common = intersect(common, st)
    n, lost = d["wakeups"], d["lost_periods"]
    return {"rt_priority": d["priority"], "wakeups": n, "lost_periods": lost,
            "lost_pct": 100.0 * lost / max(1, n + lost),
            "stalled_pct": 100.0 * length(sets[0]) / secs,
            "all_cpus_share": length(common) / length(union) if union else 0.0,
            "stalls_over_5ms": d["stalls_over_5ms"], "stalls_per_s": d["stalls_over_5ms"] / secs,
            "worst_ms": d["worst_s"] * 1e3, "phase_locked_share": share,
            "phase_locked_n": n_big}


#: A miss that begins within this many periods after a machine stall is the machine's: the
#: graph recovers from a stall within 3 periods (at 100 Hz every miss without a stall in its
#: own window began 10 - 27 ms after one); at 1 kHz that is 3 ms, 1 - 2 % of the time.
RECOVERY_PERIODS = 3


def attribute_misses(misses: "np.ndarray", stalls: list[list[float]],
                     lookback_s: float = 0.0) -> int:
    """How many misses the machine explains: miss windows (rows [from_s, to_s, kind] of the
    plant's miss log), widened by ``lookback_s`` before their start, that overlap a stall of
    the probes ([from_s, to_s], sorted, disjoint).

    The lookback (RECOVERY_PERIODS periods in the tables) counts the misses right after a
    stall: the plant then catches up with ticks already due and its timer's next tick comes
    early, so the states it publishes have much less than a period to be answered (windows of
    0.05 - 6 ms, beginning 0 - 27 ms after the end of a 20 - 75 ms stall at 100 Hz)."""
    import numpy as np
    if misses.size == 0 or not stalls:
        return 0
    st = np.asarray(stalls)
    i = np.searchsorted(st[:, 0], misses[:, 1], side="left") - 1  # last stall starting before
    ok = i >= 0
    return int(np.count_nonzero(ok & (st[np.maximum(i, 0), 1] > misses[:, 0] - lookback_s)))


def attribution(raw: Path, tag: str, n_misses: int, rate: float) -> tuple[int, int]:
    """(logged, explained) misses of run ``tag`` from its files in ``raw``: the plant's miss
    log (its first ``n_misses`` rows are the misses of the reported statistics, one row per
    counted miss, in order; later rows came after that report) and the probes' stalls, with
    a lookback of RECOVERY_PERIODS periods."""
    misses = read_miss_log(raw / f"misses_{tag}.csv")[:n_misses]
    return int(misses.shape[0]), attribute_misses(misses, probe_stalls(raw, tag),
                                                  RECOVERY_PERIODS / rate)


def probe_stalls(raw: Path, tag: str) -> list[list[float]]:
    """The union of the stalls of every CPU's probe of run ``tag``: a stall of any CPU counts,
    since the graph's threads move between CPUs (most stalls hit every CPU at once, see the
    machine floor's all_cpus_share)."""
    return merge([iv for f in sorted(raw.glob(f"probe_{tag}.cpu*.json"))
                  for iv in json.loads(f.read_text())["stalls"]])


def read_miss_log(path: Path) -> "np.ndarray":
    """The plant's miss log (leg_plant ``miss_log_path``) as an (n, 3) array."""
    import numpy as np
    rows = [ln for ln in path.read_text().splitlines() if ln and ln[0] not in "#f"]
    return np.array([[float(x) for x in ln.split(",")] for ln in rows]).reshape(-1, 3)


STAGGER_S = 3.0
#: This script's own SCHED_FIFO priority when any run uses --rt-priority (above the graph's).
SUPERVISOR_PRIORITY = 90


def start_graph(group: bl.ProcGroup, mode: str, params: Path, rt: int, executor: str,
                env: dict[str, str]) -> dict[str, bl.Proc]:
    own = ["--executor", executor] + (["--rt-priority", str(rt)] if rt else [])
    pf = ["--params-file", str(params)]
    if mode == "composed":
        p = group.start("composed", [str(bl.BIN / "composed"), "--nodes", ",".join(bl.NODES)]
                        + own + ["--ros-args"] + pf, env)
        return {"composed": p}
    procs = {}
    # With SCHED_FIFO, processes are started one after another (STAGGER_S apart): four
    # FIFO processes busy starting up at once on two CPUs can starve each other.
    stagger = STAGGER_S if rt else 0.0
    procs["leg_plant"] = group.start("leg_plant", [str(bl.BIN / "leg_plant")] + own +
                                     ["--ros-args"] + pf, env)
    time.sleep(stagger)
    procs["gait_reference"] = group.start("gait_reference", [str(bl.BIN / "gait_reference")] +
                                          own + ["--ros-args"] + pf, env)
    for j in ("hip", "knee"):
        time.sleep(stagger)
        procs[f"gpc_{j}"] = group.start(f"gpc_{j}", [str(bl.BIN / "gpc_controller")] + own +
                                        ["--ros-args", "-r", f"__node:=gpc_{j}"] + pf, env)
    return procs


def run_tag(mode: str, rate: float, rt: int) -> str:
    return f"{mode}_{rate:g}_{rt}"


def run_case(watch: DiagnosticsWatcher, mode: str, rate: float, rt: int, duration: float,
             domain: int, executor: str, tmpdir: Path, probe: bool = True) -> dict:
    tag = run_tag(mode, rate, rt)
    miss_log = tmpdir / f"misses_{tag}.csv"
    probe_out = tmpdir / f"probe_{tag}.json"
    params = bl.params_for_rate(rate, tmpdir, {"leg_plant": {"miss_log_path": str(miss_log)}})
    env = bl.ros_env(domain, "LOCALHOST")
    group = bl.ProcGroup()
    watch.clear()
    plant_key = "leg_plant: plant"
    load0 = __import__("os").getloadavg()[0]
    try:
        probes = [group.start(f"stall_probe_cpu{c}", probe_argv(
            PROBE_PERIOD_S, PROBE_PRIORITY, 0.0, probe_out.with_suffix(f".cpu{c}.json"), c), env)
            for c in (cpus() if probe else [])]
        procs = start_graph(group, mode, params, rt, executor, env)
        t_wait = time.monotonic()
        while True:  # until the plant's run statistics have started
            time.sleep(0.2)
            group.check_alive()
            d = watch.get(plant_key)
            if d is not None and "run_steps" in d[1]:
                break
            if time.monotonic() - t_wait > 90.0:
                raise RuntimeError(f"{mode} {rate:g} Hz: run statistics did not start in 90 s "
                                   f"(last plant diagnostics: {d}); logs in {group.logdir}")
        t0 = time.monotonic()
        ticks0 = {n: bl.cpu_ticks(p.pid) for n, p in procs.items()}
        while time.monotonic() - t0 < duration:
            time.sleep(min(1.0, max(0.01, duration - (time.monotonic() - t0))))
            group.check_alive()
            last = watch.get(plant_key)
            if last is not None and time.monotonic() - last[0] > 10.0:
                raise RuntimeError(f"{mode} {rate:g} Hz: no plant diagnostics for 10 s (graph "
                                   f"stalled?); stopped; logs in {group.logdir}")
        t_end = time.monotonic()
        while True:  # the first plant report after the window
            d = watch.get(plant_key)
            if d is not None and d[0] > t_end:
                break
            time.sleep(0.05)
            if time.monotonic() - t_end > 5.0:
                raise RuntimeError("no plant diagnostics after the run")
        t1 = time.monotonic()
        ticks1 = {n: bl.cpu_ticks(p.pid) for n, p in procs.items()}
        values = d[1]
        ctl = {}
        for j in ("hip", "knee"):
            c = watch.get(f"gpc_{j}: gpc {j}")
            ctl[j] = c[1] if c else {}
        drives = [watch.get(f"leg_plant: {j} drive") for j in ("hip", "knee")]
        probe_ticks = [bl.cpu_ticks(p.pid) for p in probes]
    finally:
        group.stop()
    cpu = {n: bl.percent_of_core(ticks1[n] - ticks0[n], t1 - t0) for n in procs}
    f = float
    out: dict = {"raw_dir": str(tmpdir)}
    if probe:
        logged, explained = attribution(tmpdir, tag, int(values["run_step_misses"]), rate)
        prs = [json.loads(probe_out.with_suffix(f".cpu{c}.json").read_text()) for c in cpus()]
        stalls = probe_stalls(tmpdir, tag)
        in_window = [[max(a, t0), min(b, t1)] for a, b in stalls if b > t0 and a < t1]
        out.update({
            "logged_misses": logged, "machine_explained_misses": explained,
            "probe_priority": min(pr["priority"] for pr in prs),
            "probe_error": " ".join(pr.get("error", "") for pr in prs).strip(),
            "machine_stalled_pct": 100.0 * length(in_window) / (t1 - t0),
            "probe_cpu_pct": [bl.percent_of_core(t, pr["end_s"] - pr["start_s"])
                              for t, pr in zip(probe_ticks, prs)]})
    return out | {
        "mode": mode, "rate_hz": rate, "rt_priority": rt, "executor": executor,
        "duration_s": f(values["run_steps"]) / rate, "steps": int(values["run_steps"]),
        "step_misses": int(values["run_step_misses"]),
        "miss_pct": 100.0 * f(values["run_miss_ratio"]),
        "overruns": int(values["run_overruns"]), "unanswered": int(values["run_unanswered"]),
        "latency_p50_ms": f(values["run_latency_p50_ms"]),
        "latency_p99_ms": f(values["run_latency_p99_ms"]),
        "latency_max_ms": f(values["run_latency_max_ms"]),
        "period_error_p50_ms": f(values["run_period_error_p50_ms"]),
        "period_error_p99_ms": f(values["run_period_error_p99_ms"]),
        "period_error_max_ms": f(values["run_period_error_max_ms"]),
        "lateness_p99_ms": f(values["run_lateness_p99_ms"]),
        "watchdog_trips": [int(dr[1].get("watchdog_trips", 0)) if dr else -1 for dr in drives],
        "rebases": int(values.get("rebases", 0)),
        "cpu_pct": cpu,
        "controller_mean_step_us": {j: f(ctl[j].get("mean_step_us", "nan")) for j in ctl},
        "reference_held_steps": {j: int(ctl[j].get("reference_held_steps", -1)) for j in ctl},
        "load_avg_before": load0,
    }


def fmt_floor(f: dict) -> str:
    line = (f"# machine floor {f.get('rate_hz', 1000):g} Hz (bare Python sleep loop, no ROS, RT "
            f"{f['rt_priority'] or 'no'}): {f['lost_pct']:.2f} % of periods lost, "
            f"{f['stalls_per_s']:.1f} stalls > 5 ms per s, worst {f['worst_ms']:.1f} ms")
    if "phase_locked_share" in f:
        line += (f"; stalled {f['stalled_pct']:.1f} % of the time, "
                 f"{100 * f['all_cpus_share']:.0f} % of it on every CPU at once; "
                 f"{100 * f['phase_locked_share']:.0f} % of the {f['phase_locked_n']} stalls "
                 "> 5 ms begin in the same 10 ms of every 100 ms")
    return line


def _ms(x: float, rate: float) -> str:
    # beyond every bin: some steps were answered more than a period after their deadline
    return f"> {2000.0 / rate:g}" if x == float("inf") else f"{x:.3f}"


def fmt_row(r: dict) -> str:
    cpu = r["cpu_pct"]
    if r["mode"] == "composed":
        cpu_s = f"{cpu['composed']:.0f} (all)"
    else:
        cpu_s = " / ".join(f"{cpu[n]:.0f}" for n in bl.NODES)
    rt = f"FIFO {r['rt_priority']}" if r["rt_priority"] else "no"
    return (f"| {r['mode']} | {r['rate_hz']:g} | {rt} | {r['duration_s']:.0f} | "
            f"{r['miss_pct']:.3f} ({r['step_misses']}) | "
            f"{100.0 * (r['step_misses'] - r['overruns']) / max(1, r['steps']):.3f} | "
            f"{_unexplained(r)} | {r.get('machine_stalled_pct', float('nan')):.1f} | "
            f"{_ms(r['latency_p50_ms'], r['rate_hz'])} / {_ms(r['latency_p99_ms'], r['rate_hz'])} / "
            f"{r['latency_max_ms']:.2f} | "
            f"{r['period_error_p99_ms']:.3f} / {r['period_error_max_ms']:.2f} | {cpu_s} | "
            f"{r['load_avg_before']:.2f} |")


def _unexplained(r: dict) -> str:
    """Misses with no machine stall in their window, % of steps (and count)."""
    if "logged_misses" not in r:
        return "-"
    n = r["logged_misses"] - r["machine_explained_misses"]
    return f"{100.0 * n / max(1, r['steps']):.3f} ({n})"


HEADER = ("| setup | rate Hz | RT prio | s | misses % (steps) | misses at punctual ticks % | "
          "misses without a machine stall % (steps) | machine stalled % | "
          "latency p50 / p99 / max ms | period error p99 / max ms | "
          "CPU % of a core (plant / ref / hip / knee) | load |\n"
          "|---|---:|---|---:|---:|---:|---:|---:|---|---|---|---:|")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="measured s per run")
    ap.add_argument("--rates", default="100,500,1000,2000")
    ap.add_argument("--modes", default="separate,composed")
    ap.add_argument("--rt", default="off,on", help="off, on or both (off,on)")
    ap.add_argument("--rt-priority", type=int, default=80)
    ap.add_argument("--domain", type=int, default=170, help="ROS_DOMAIN_ID of the runs")
    ap.add_argument("--executor", default="events", choices=("events", "single"))
    ap.add_argument("--json", type=Path, default=None, help="write every figure here")
    ap.add_argument("--floor-s", type=float, default=10.0,
                    help="seconds of the machine-floor loop per rate and RT setting (0: skip)")
    ap.add_argument("--floor-only", action="store_true", help="only the machine floor")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="print the tables of an earlier --json file and exit")
    ap.add_argument("--no-probe", action="store_true",
                    help="no stall probes next to the runs (they take ~10 %% of each CPU and add "
                         "latency); the attribution columns are then empty")
    ap.add_argument("--reattribute", type=Path, default=None, metavar="DIR",
                    help="with --from-json: recount the misses the machine explains from the "
                         "runs' miss logs and probe files in DIR (the run's temporary "
                         "directory, 'raw_dir' in the JSON)")
    args = ap.parse_args()
    if args.from_json:
        data = json.loads(args.from_json.read_text())
        if args.reattribute:
            for r in data["runs"]:
                r["logged_misses"], r["machine_explained_misses"] = attribution(
                    args.reattribute, run_tag(r["mode"], r["rate_hz"], r["rt_priority"]),
                    r["step_misses"], r["rate_hz"])
        print(f"# {data['machine']}")
        for f in data["floors"]:
            print(fmt_floor(f))
        print(HEADER)
        for r in data["runs"]:
            print(fmt_row(r))
        return 0
    rates = [float(x) for x in args.rates.split(",")]
    modes = [m.strip() for m in args.modes.split(",")]
    rts = [args.rt_priority if x.strip() == "on" else 0 for x in args.rt.split(",")]
    import tempfile
    tmpdir = Path(tempfile.mkdtemp(prefix="gpcleg_rt_"))
    if any(rts) and not bl.supervise_at_rt_priority(max(SUPERVISOR_PRIORITY, args.rt_priority + 1)):
        print("# warning: could not put this script above the graph's RT priority")
    print(f"# bench_realtime  {time.strftime('%Y-%m-%d %H:%M')}  {bl.machine()}")
    print(f"# domain {args.domain}, executor {args.executor}, {args.duration:g} s per run")
    print(HEADER, flush=True)
    floors = []
    if args.floor_s > 0:
        for rate in rates:
            for rt in rts:
                f = machine_floor(rt, args.floor_s, 1.0 / rate, tmpdir)
                f["rate_hz"] = rate
                floors.append(f)
                print(fmt_floor(f), flush=True)
    if args.floor_only:
        return 0
    watch = DiagnosticsWatcher(args.domain)
    results = []
    try:
        for mode in modes:
            for rate in rates:
                for rt in rts:
                    try:
                        r = run_case(watch, mode, rate, rt, args.duration, args.domain,
                                     args.executor, tmpdir, probe=not args.no_probe)
                    except RuntimeError as exc:
                        print(f"| {mode} | {rate:g} | {rt or 'no'} | failed: "
                              f"{str(exc).splitlines()[0]} |", flush=True)
                        continue
                    results.append(r)
                    print(fmt_row(r), flush=True)
                    if args.json:
                        args.json.write_text(json.dumps({"machine": bl.machine(),
                                                         "floors": floors,
                                                         "runs": results}, indent=1))
                    time.sleep(1.0)
    finally:
        watch.close()
    print("# extra: " + "; ".join(
        f"{r['mode']} {r['rate_hz']:g} Hz rt {r['rt_priority']}: watchdog trips "
        f"{r['watchdog_trips']}, unanswered {r['unanswered']}, overruns {r['overruns']}, "
        f"GPC mean step us {r['controller_mean_step_us']}" + (
            f", stall probe FIFO {r['probe_priority']} at {r['probe_cpu_pct']} % of a core each "
            f"{r['probe_error']}" if "probe_priority" in r else ", no stall probe")
        for r in results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
