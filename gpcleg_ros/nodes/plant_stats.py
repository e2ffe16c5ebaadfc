"""leg_plant's run statistics: the duration histogram, the miss log's format, the real-time
factor, and the wall-clock schedule of the paced timing mode.

Bookkeeping with no rclpy, apart from the node so that leg_plant.py holds the node's
behaviour (the node keeps the counters; the module docstring of leg_plant says what they
measure); leg_plant re-exports every name here. Wall times are ``time.perf_counter()`` s.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence

import numpy as np

#: Run statistics start this long after every expected joint first left the safe state.
RUN_STATS_SETTLE_S = 1.0
#: The miss log keeps at most this many rows (24 B each); later misses are only counted.
MISS_LOG_MAX_ROWS = 1_000_000
#: Header of the miss log CSV (``miss_log_path``).
MISS_LOG_HEADER = (
    "# leg_plant miss log: one row per missed step of the run-statistics window.\n"
    "# from_s, to_s: CLOCK_MONOTONIC s. kind 0 = unanswered: the state published at from_s "
    "had not got both commands at the tick to_s;\n"
    "# kind 1 = lost tick: the timer tick due in (from_s, to_s] came a whole period late, its "
    "period had no state to answer.\n"
    "from_s,to_s,kind\n")


class DurationHistogram:
    """Durations in ``BIN_S`` bins up to ``max_s`` plus one bin beyond, and the exact max.

    ``add`` costs one index computation and a list increment (no allocation), so it can run
    every step for a whole run. ``add_beyond`` counts an event that took longer than anything
    measured (e.g. a command that never came): it ranks above every bin.
    """

    BIN_S = 2e-6

    def __init__(self, max_s: float = 0.05) -> None:
        self.n_bins = int(round(max_s / self.BIN_S))
        self.counts = array.array("q", bytes(8 * (self.n_bins + 1)))  # int64, zeroed
        self.n = 0
        self.beyond = 0
        self.max_s = 0.0
        self._scale = 1.0 / self.BIN_S
        self._top = 0                     # highest bin used by add()

    def add(self, x_s: float) -> None:
        i = int(x_s * self._scale)
        if i > self.n_bins:
            i = self.n_bins
        elif i < 0:
            i = 0
        self.counts[i] += 1
        self.n += 1
        if x_s > self.max_s:
            self.max_s = x_s
            if i > self._top:
                self._top = i

    def add_beyond(self) -> None:
        self.counts[self.n_bins] += 1
        self.n += 1
        self.beyond += 1

    def percentiles(self, *ps: float) -> list[float]:
        """Nearest-rank percentiles, s: the upper edge of the bin holding each (inf beyond)."""
        if self.n == 0:
            return [0.0 for _ in ps]
        counts = np.frombuffer(self.counts, dtype=np.int64)
        top = self._top + 1
        cum = np.cumsum(counts[:top])
        below = int(cum[-1])              # events in bins 0 .. _top (the rest: beyond)
        out = []
        for p in ps:
            rank = max(1, math.ceil(p / 100.0 * self.n))
            i = int(np.searchsorted(cum, rank)) if rank <= below else self.n_bins
            if i >= self.n_bins:
                out.append(self.max_s if self.beyond == 0 else float("inf"))
            else:
                out.append(min((i + 1) * self.BIN_S, self.max_s))
        return out


def sample_percentiles(x: np.ndarray, ps: Sequence[float]) -> list[float]:
    """Percentiles ``ps`` (0-100) of the 1-D sample ``x`` by numpy's default (linear)
    method; [0.0 ...] when empty.

    One sort and an interpolation: ``np.percentile``'s general machinery cost ~450 us for
    two percentiles of 1000 samples in the running 1 kHz graph (issue 14), this ~30."""
    n = x.size
    if n == 0:
        return [0.0 for _ in ps]
    a = np.sort(x)
    out = []
    for p in ps:
        pos = p / 100.0 * (n - 1)
        lo = int(pos)
        hi = min(lo + 1, n - 1)
        t = pos - lo
        lo_v, hi_v = float(a[lo]), float(a[hi])
        # numpy's _lerp: from the nearer end, so an endpoint comes back exactly.
        out.append(hi_v - (hi_v - lo_v) * (1.0 - t) if t >= 0.5 else lo_v + (hi_v - lo_v) * t)
    return out


def run_summary(steps: int, step_misses: int, overruns: int, latency: DurationHistogram,
                period_error: DurationHistogram, lateness: DurationHistogram
                ) -> dict[str, float]:
    """The ``run_*`` values of /diagnostics from the run's counters and histograms, ms and
    counts (leg_plant's module docstring)."""
    lat, per, late = latency, period_error, lateness
    lat50, lat99 = lat.percentiles(50, 99)
    per50, per99 = per.percentiles(50, 99)
    (late99,) = late.percentiles(99)
    return {
        "run_steps": steps, "run_step_misses": step_misses,
        "run_miss_ratio": step_misses / steps if steps else 0.0,
        "run_overruns": overruns,
        "run_latency_p50_ms": lat50 * 1e3,
        "run_latency_p99_ms": lat99 * 1e3,
        "run_latency_max_ms": lat.max_s * 1e3,
        "run_unanswered": lat.beyond,
        "run_period_error_p50_ms": per50 * 1e3,
        "run_period_error_p99_ms": per99 * 1e3,
        "run_period_error_max_ms": per.max_s * 1e3,
        "run_lateness_p99_ms": late99 * 1e3,
        "run_lateness_max_ms": late.max_s * 1e3,
    }


def write_miss_log_csv(path: str, log: Sequence[float], dropped: int) -> int:
    """Write a miss log (flat from_s, to_s, kind triples, CLOCK_MONOTONIC s) to ``path`` as
    CSV: MISS_LOG_HEADER, a row a miss, then a note of the ``dropped`` misses not kept.
    Returns the rows written; OSError when the file cannot be written."""
    rows = len(log) // 3
    with open(path, "w", encoding="ascii") as f:
        f.write(MISS_LOG_HEADER)
        for i in range(0, 3 * rows, 3):
            f.write(f"{log[i]:.9f},{log[i + 1]:.9f},{int(log[i + 2])}\n")
        if dropped:
            f.write(f"# {dropped} later misses not kept\n")
    return rows


class RealTimeFactor:
    """Simulated time advanced per wall second, over the last report period and overall.

    ``start`` at the first state, ``stop`` when the run ends (its figures then stay those of
    the run), ``mark`` at each published report: the period figure runs from the last mark.
    """

    def __init__(self) -> None:
        self.started = False
        self._t0_wall = self._t0_sim = 0.0
        self._mark_wall = self._mark_sim = 0.0
        self._stop_wall: float | None = None
        self._last = 0.0                  # the period figure of the latest report

    def start(self, wall_s: float, sim_s: float = 0.0) -> None:
        self.started = True
        self._t0_wall = self._mark_wall = wall_s
        self._t0_sim = self._mark_sim = sim_s
        self._stop_wall = None

    def stop(self, wall_s: float) -> None:
        if self.started and self._stop_wall is None:
            self._stop_wall = wall_s

    def _wall(self, wall_s: float) -> float:
        return wall_s if self._stop_wall is None else min(wall_s, self._stop_wall)

    def values(self, wall_s: float, sim_s: float) -> dict[str, float]:
        """``real_time_factor`` (since the last mark; the previous figure when no wall time
        has passed since, e.g. after the run stopped) and ``real_time_factor_overall``."""
        if not self.started:
            return {"real_time_factor": 0.0, "real_time_factor_overall": 0.0}
        wall = self._wall(wall_s)
        d_wall = wall - self._mark_wall
        period = (sim_s - self._mark_sim) / d_wall if d_wall > 0.0 else self._last
        total = wall - self._t0_wall
        return {"real_time_factor": period,
                "real_time_factor_overall": (sim_s - self._t0_sim) / total if total > 0.0
                else 0.0}

    def mark(self, wall_s: float, sim_s: float) -> None:
        """A report went out with ``values(wall_s, sim_s)``: the next period starts here."""
        if not self.started:
            return
        wall = self._wall(wall_s)
        if wall > self._mark_wall:
            self._last = (sim_s - self._mark_sim) / (wall - self._mark_wall)
            self._mark_wall, self._mark_sim = wall, sim_s


class PacedSchedule:
    """The wall-clock floor of the paced timing mode: state k may not be published before
    ``anchor_s + k * period_s``, where ``anchor_s`` starts as ``start_s``, the wall time of
    state 0.

    After a late step the plant either catches up with the schedule (runs faster than 1x,
    as fast as its commands come, until it is on time again) or re-anchors it (the lag
    stays). A step at most ``catch_up_s`` late keeps the schedule: timer latency (0.05-3 ms
    measured here) and short hiccups then cost no simulated time, and no-one watching sees
    the few milliseconds of faster running. A later step (a machine stall, 5-150 ms on this
    VM) re-anchors the schedule at itself: simulated time stays behind by the stall and the
    run goes on at 1x. Someone watching a live plot sees a pause and then the same motion at
    the same speed, not a fast-forward burst after each stall. ``lag_s`` says how far
    behind the wall clock the run is; ``reanchors`` counts those stalls.
    """

    def __init__(self, period_s: float, catch_up_s: float) -> None:
        self.period_s = period_s
        self.catch_up_s = catch_up_s
        self.start_s = 0.0                # wall time of state 0
        self.anchor_s = 0.0               # when state 0 would be due on the current schedule
        self.reanchors = 0
        self.reanchored_s = 0.0           # wall time given up by the re-anchors

    def start(self, now_s: float) -> None:
        self.start_s = self.anchor_s = now_s

    def due_s(self, k: int) -> float:
        """Wall time from which state k may be published."""
        return self.anchor_s + k * self.period_s

    def wait_s(self, k: int, now_s: float) -> float:
        """Wall time to wait before state k may be published; 0.0 = now. A step later than
        ``catch_up_s`` re-anchors the schedule at ``now_s`` first."""
        late = now_s - self.due_s(k)
        if late < 0.0:
            return -late
        if late > self.catch_up_s:
            self.anchor_s += late
            self.reanchored_s += late
            self.reanchors += 1
        return 0.0

    def lag_s(self, k: int, now_s: float) -> float:
        """How far state k's simulated time is behind the wall time since state 0, s."""
        return now_s - self.start_s - k * self.period_s
