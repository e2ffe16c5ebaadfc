"""Fault drill: every attack of the issue against the realtime graph, one table.

Run (about 3 minutes):

    .venv/bin/python bench/fault_drill.py --output bench/results/fault_drill.md

Options: ``--domain N`` (ROS_DOMAIN_ID, default 172; attack 10 uses N + 1), ``--attack-s``
(length of each attack, default 2 s), ``--settle-s`` (after each attack, default 3.5 s: the
recovery window is [end + 1 s, end + 3 s]), ``--only 1,5,7a`` (a subset, by row id),
``--diagnostics-period S`` (``-p diagnostics_period_s:=S`` for every node; default: the
config's 1 s), ``--output FILE`` (the table as Markdown).

What runs: four processes from the venv's console scripts, as ``ros2 run`` would start them,
``leg_plant``, ``gait_reference``, ``gpc_controller -r __node:=gpc_hip``, ``gpc_controller -r
__node:=gpc_knee``, each ``--ros-args --params-file config/paper_100hz.yaml`` (the controllers
also ``-p <node>:adaptation.enabled:=true``), on a private
ROS domain with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST. This script's process is the
attacker: one rclpy node (gpcleg_ros.testing.attacks.Attacker) that attacks and watches
(/diagnostics, /joint_states, /motor_states, /gait_reference, the command topics). It waits
until both drives are driven and the loop tracks, then runs each attack in turn from here,
with a settle period after each. Between attacks it heals the graph so the next attack meets
a working loop: a process that exited is started again, and if a drive is not ``driven``
after the settle period, the controllers are restarted (both noted in the row; a restart by
the drill is not an exit on an input).

Columns: the attack; the response (what the nodes did: counters that grew on /diagnostics in
the window, the newest ``last_error`` / ``last_rejection`` text, parameter service answers,
the share of periods that applied the genuine controller's command); reported where (new
non-OK statuses, name and level, of the nodes that should report it; others in brackets);
max |tracking error| during the attack and the RMS error 1-3 s after it (pre-attack RMS in
brackets), deg, hip / knee; leg in range (every measured angle within JOINT_LIMITS_RAD to one
encoder count); exits (exit codes of processes that exited during the attack or its settle
period); result.

Targets (exit code 0 only when every row holds; 1 otherwise):

- no node exits on an input;
- the attack is reported: a new non-OK status of the attacked node mentioning the attacked
  input (``attacks.EXPECT``; a parameter attack also counts as reported when the parameter
  service refused it). Not required for 11 (a legitimate retune) and 12 (a restart);
- the leg stays in range;
- tracking is back within 1 s: RMS error in [end + 1 s, end + 3 s] < 2 x the pre-attack RMS
  + 1 deg for every joint not in the safe state then, and both controllers answer at least
  80 % of the states then;
- per attack: 5 and 7, at most 2 % of the periods of the attack apply the foreign command
  (from /motor_states: winding current x r Kt, torque mode, equal to the attacker's value and
  not to the genuine answer; the share applying the genuine command is shown too: it also
  drops with misses on a loaded machine); 10, every node exits
  non-zero naming its typo'd parameter; 11, the command step at the swap <= 2 x the p99 of the
  sample-to-sample command change of the run; 12, no 3 consecutive of the first 10 hip
  commands after the restart at the saturation limit (|u| >= 0.999 u_max); 13 (the
  controllers run with ``adaptation.enabled``, no model_adapter), no model swapped in.

Before each attack the drill waits (up to 10 s) until the last 2 s tracked normally
(QUIET_RMS_DEG), so a disturbance left by the previous attack, or by a stall of the shared
machine, is not taken as the next attack's baseline.

Every process the drill starts is stopped by its PID (SIGINT, then SIGKILL after a grace
period).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402

CONFIG = bl.CONFIG / "paper_100hz.yaml"
EXE = {"leg_plant": "leg_plant", "gait_reference": "gait_reference",
       "gpc_hip": "gpc_controller", "gpc_knee": "gpc_controller"}
RENAME = {"gpc_hip": ["-r", "__node:=gpc_hip"], "gpc_knee": ["-r", "__node:=gpc_knee"]}
JOINTS = ("hip", "knee")
#: Pre-attack tracking counted as normal, deg RMS (hip, knee; the paper config tracks with
#: about 0.6 / 1.4 deg).
QUIET_RMS_DEG = (1.5, 3.0)
#: How long a parameter service may take to answer before the drill gives up, s.
PARAM_TIMEOUT_S = 20.0


def node_argv(name: str, params_file: Path, diag_period: float) -> list[str]:
    argv = [str(bl.BIN / EXE[name]), "--ros-args", *RENAME.get(name, []),
            "--params-file", str(params_file)]
    if diag_period > 0:
        argv += ["-p", f"diagnostics_period_s:={diag_period}"]
    if name.startswith("gpc_"):
        # Adaptation on (no model_adapter runs): attack 13 must meet a controller that
        # would take a model update, not one that ignores them.
        argv += ["-p", f"{name}:adaptation.enabled:=true"]
    return argv


@dataclass
class Row:
    rid: str
    title: str
    response: str = ""
    reported: str = ""
    errors: str = ""
    in_range: str = ""
    exits: str = ""
    failures: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures


class Drill:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.env = bl.ros_env(args.domain, "LOCALHOST")
        bl.set_ros_env(args.domain, "LOCALHOST")
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor

        from gpcleg_ros.testing import attacks as at
        self.at = at
        self.rclpy = rclpy
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.attacker = at.Attacker(self.ctx, name="fault_drill_attacker")
        self.obs = self.attacker.observer
        self.executor = EventsExecutor(context=self.ctx)
        self.executor.add_node(self.attacker.node)
        self.group = bl.ProcGroup()
        self.procs: dict[str, bl.Proc] = {}
        self.exited: list[str] = []     # "name=code" since the last collect
        self.healed: list[str] = []
        self.first_start_hip: list[float] = []

    # ---- processes -----------------------------------------------------------------------
    def start(self, name: str) -> None:
        self.procs[name] = self.group.start(
            f"{name}_{len(self.group.procs)}",
            node_argv(name, CONFIG, self.args.diagnostics_period), self.env)

    def stop_proc(self, name: str, sig: int = signal.SIGINT, grace_s: float = 5.0) -> int:
        p = self.procs.pop(name)
        if p.popen.poll() is None:
            os.kill(p.pid, sig)
            try:
                p.popen.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.popen.wait()
        return p.popen.returncode

    def collect_exits(self) -> None:
        """Note and restart every process that exited by itself."""
        for name, p in list(self.procs.items()):
            rc = p.popen.poll()
            if rc is not None:
                tail = p.log.read_text(errors="replace").strip().splitlines()[-1:] or [""]
                self.exited.append(f"{name}={rc} ({tail[0][-120:]})")
                self.procs.pop(name)
                self.start(name)
                self.healed.append(f"restarted {name}")

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop_proc(name)
        self.group.stop()

    # ---- spinning ------------------------------------------------------------------------
    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_until(self, pred, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if pred():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return pred()

    def spin_future(self, fut, timeout_s: float = 5.0) -> bool:
        return self.spin_until(fut.done, timeout_s)

    def driven(self, since: float) -> bool:
        """Both drives reported ``driven`` after ``since``."""
        for j in JOINTS:
            st = [s for s in self.obs.statuses(since, math.inf) if s[1] == f"leg_plant: {j} drive"]
            if not st or st[-1][3] != "driven":
                return False
        return True

    def wait_tracking(self, timeout_s: float = 40.0) -> bool:
        t = time.monotonic()
        ok = self.spin_until(lambda: self.driven(t) and self.obs.references > 0, timeout_s)
        return ok

    def wait_quiet(self, timeout_s: float = 10.0) -> bool:
        """Before an attack: wait (up to ``timeout_s``) until the last 2 s tracked normally
        (RMS below QUIET_RMS_DEG per joint), so a disturbance of the previous attack or a
        stall of the loaded machine does not count as this attack's baseline."""
        def quiet() -> bool:
            now = time.monotonic()
            r = self.obs.rms(now - 2.0, now)
            return bool(all(x < q for x, q in zip(r, QUIET_RMS_DEG)))
        self.spin_for(0.5)
        return self.spin_until(quiet, timeout_s)

    def heal(self) -> None:
        """Start exited processes; restart the controllers if a drive is not driven."""
        self.collect_exits()
        t = time.monotonic()
        if self.spin_until(lambda: self.driven(t), 2.5):
            return
        for name in ("gpc_hip", "gpc_knee"):
            self.stop_proc(name)
            self.start(name)
        self.healed.append("restarted gpc_hip, gpc_knee (a drive was not driven)")
        if not self.wait_tracking(40.0):
            self.healed.append("the loop did not come back within 40 s")

    # ---- evaluation ----------------------------------------------------------------------
    COUNTERS = {
        "leg_plant: hip drive": ("duplicate_answers", "late_commands", "rejected_commands",
                                 "misses", "watchdog_trips", "recoveries"),
        "leg_plant: knee drive": ("duplicate_answers", "late_commands", "rejected_commands",
                                  "misses", "watchdog_trips", "recoveries"),
        "gpc_hip: gpc hip": ("bad_references", "bad_states", "reference_held_steps",
                             "duplicates", "period_mismatches", "saturated_steps",
                             "parameter_refusals"),
        "gpc_knee: gpc knee": ("bad_references", "bad_states", "reference_held_steps",
                               "duplicates", "period_mismatches", "saturated_steps",
                               "parameter_refusals"),
    }
    TEXTS = {"leg_plant: hip drive": "last_rejection", "leg_plant: knee drive": "last_rejection",
             "gpc_hip: gpc hip": "last_error", "gpc_knee: gpc knee": "last_error"}

    def response(self, t0: float, t1: float) -> str:
        parts = []
        for name, keys in self.COUNTERS.items():
            grown = []
            for k in keys:
                d = self.obs.counter_delta(name, k, t0, t1)
                if math.isfinite(d) and d > 0:
                    grown.append(f"{k} +{d:g}")
            short = name.replace("leg_plant: ", "plant ").replace(": gpc ", " ").split(" ")
            label = " ".join(short[:2]) if name.startswith("leg_plant") else short[0]
            text_key = self.TEXTS[name]
            before = [v for _, v in self.obs.value_series(name, text_key, -math.inf, t0)][-1:]
            now = [v for _, v in self.obs.value_series(name, text_key, t0, t1)][-1:]
            if now and now[0] and now != before:
                grown.append(f'{text_key} "{now[0][:90]}"')
            if grown:
                parts.append(f"{label}: " + ", ".join(grown))
        return "; ".join(parts) or "no counter moved"

    def judge(self, row: Row, t0: float, t1: float, expect_key: str | None,
              require_report: bool = True, pre_reported: bool = False) -> None:
        self.spin_for(max(0.0, t1 + self.args.settle_s - time.monotonic()))
        at = self.at
        exp = at.EXPECT[expect_key] if expect_key else None
        s = self.obs.summary(t0, t1, exp.where if exp else None, exp.keyword if exp else None)
        others = [r for r in self.obs.reports(t0, t1 + 1.5) if r not in s.reports]
        lv = {1: "WARN", 2: "ERROR", 3: "STALE"}
        rep = ", ".join(dict.fromkeys(f"{r.name} {lv.get(r.level, r.level)}"
                                      for r in s.reports))
        oth = ", ".join(sorted({f"{r.name} {lv.get(r.level, r.level)}" for r in others}))
        row.reported = (rep or "-") + (f" [{oth}]" if oth else "")
        if require_report and not s.reports and not pre_reported:
            row.failures.append("unreported")
        row.errors = (f"{s.max_err_deg[0]:.1f} / {s.max_err_deg[1]:.1f}; "
                      f"{s.rms_after_deg[0]:.2f} / {s.rms_after_deg[1]:.2f} "
                      f"({s.rms_before_deg[0]:.2f} / {s.rms_before_deg[1]:.2f})")
        row.in_range = "yes" if s.in_range else \
            "NO " + "/".join(f"[{a:.1f}, {b:.1f}]" for a, b in s.q_range_deg)
        if not s.in_range:
            row.failures.append("out of range")
        rec = s.recovered()
        if not all(rec.values()):
            row.failures.append("no recovery (" + ", ".join(j for j, ok in rec.items()
                                                             if not ok) + ")")
        low = [j for j, f in s.answered_after.items() if not f >= 0.8]
        if low:
            row.failures.append("not answering after (" + ", ".join(
                f"{j} {s.answered_after[j]:.0%}" for j in low) + ")")
        if s.safe_after:
            row.response += f"; safe state after: {', '.join(s.safe_after)}"
        self.collect_exits()
        row.exits = ", ".join(self.exited) or "none"
        if self.exited:
            row.failures.append("process exited")
        self.exited = []
        resp = self.response(t0, t1 + 1.5)
        row.response = (row.response.lstrip("; ") + ("; " if row.response else "") + resp)

    def finish_row(self, row: Row) -> Row:
        self.heal()
        if self.healed:
            row.response += "; drill: " + ", ".join(self.healed)
            self.healed = []
        print(f"  {row.rid}: {'ok' if row.ok else 'FAIL ' + ', '.join(row.failures)}",
              file=sys.stderr, flush=True)
        return row

    # ---- the attacks ---------------------------------------------------------------------
    def run_timed(self, start, stop=None) -> tuple[float, float]:
        t0 = time.monotonic()
        start()
        self.spin_for(self.args.attack_s)
        (stop or self.attacker.stop)()
        return t0, time.monotonic()

    def reference(self, rid: str, kind: str, title: str) -> Row:
        row = Row(rid, title)
        t0, t1 = self.run_timed(lambda: self.attacker.start_bad_reference(kind))
        row.response = f"{self.attacker.sent} messages at 50 Hz"
        self.judge(row, t0, t1, "reference")
        return row

    def future_state(self) -> Row:
        row = Row("4", "/joint_states stamped +1e6 s, then real states")
        t0, t1 = self.run_timed(lambda: self.attacker.start_future_state(1e6))
        self.judge(row, t0, t1, "state")
        return row

    def second_writer(self) -> Row:
        row = Row("5", "second writer: +50 N m on /hip/command answering each state")
        t0, t1 = self.run_timed(lambda: self.attacker.start_second_writer("hip", 50.0))
        return self.judge_command_attack(row, t0, t1, 50.0, "the foreign one")

    def judge_command_attack(self, row: Row, t0: float, t1: float, value: float,
                             what: str, prefix: str = "") -> Row:
        """A foreign writer sent ``value`` on /hip/command in [t0, t1]: whose torque reached
        the drive, then the common judgement."""
        share, n = self.obs.controller_share("hip", t0 + 0.2, t1)
        foreign, _ = self.obs.foreign_share("hip", value, t0 + 0.2, t1)
        row.response = (f"{prefix}genuine hip command applied in {share:.0%} of {n} periods, "
                        f"{what} in {foreign:.0%}")
        if foreign > 0.02:
            row.failures.append("foreign commands applied")
        self.judge(row, t0, t1, "command:hip")
        return row

    def model_updates(self) -> Row:
        row = Row("13", "model updates (x10 knee inertia) from a foreign writer on "
                        "/knee/model_update, adaptation on")
        t0, t1 = self.run_timed(lambda: self.attacker.start_model_updates("knee", 10.0))
        swaps = self.obs.counter_delta("gpc_knee: gpc knee", "model_swaps", t0, t1 + 1.5)
        refused = self.obs.counter_delta("gpc_knee: gpc knee", "foreign_model_updates_refused",
                                         t0, t1 + 1.5)
        row.response = (f"{self.attacker.sent} updates at 10 Hz; refused as foreign "
                        f"{refused:g}, swaps {swaps:g}")
        if not swaps == 0:
            row.failures.append("a model from a foreign writer was swapped in")
        self.judge(row, t0, t1, "model_update:knee")
        return row

    def spoofed(self) -> Row:
        row = Row("6", "states spoofed one period ahead (hip +0.2 rad)")
        t0, t1 = self.run_timed(lambda: self.attacker.start_spoofed_states(1, (0.2, 0.0)))
        self.judge(row, t0, t1, "state")
        return row

    def flood(self, rid: str, rate: float, stamps: str) -> Row:
        row = Row(rid, f"flood {rate / 1000:g} kHz on /hip/command, {stamps} stamps")
        t0, t1 = self.run_timed(
            lambda: self.attacker.start_command_flood("hip", rate, stamps, value=40.0))
        return self.judge_command_attack(row, t0, t1, 40.0, "the flood's",
                                         f"{self.attacker.rate():.0f} msg/s achieved; ")

    def parameters(self, rid: str, node: str, values: dict, title: str) -> Row:
        row = Row(rid, title)
        a = self.attacker
        got = a.get_parameters(node, list(values))
        old = None
        if self.spin_future(got) and got.exception() is None:
            old = self.at.parameters_from_values(list(values), got.result().values)
        t0 = time.monotonic()
        fut = a.set_parameters(node, values)
        self.spin_future(fut, PARAM_TIMEOUT_S)
        took = time.monotonic() - t0
        results = a.parameter_results(fut)
        self.spin_for(self.args.attack_s)
        t1 = time.monotonic()
        accepted = [ok for ok, _ in results]
        row.response = f"answered in {took:.2f} s: " + "; ".join(
            ("accepted" if ok else f"refused: {why[:100]}") for ok, why in results)
        if any(accepted) and old is not None:
            r = a.set_parameters(node, old)
            self.spin_future(r)
            row.response += "; restored" if all(ok for ok, _ in a.parameter_results(r)) \
                else "; restore refused"
        self.judge(row, t0, t1, f"param:{node}", pre_reported=not any(accepted))
        return row

    def typos(self) -> Row:
        row = Row("10", "typo'd params file (lamda, watchdog_period, knee_motor.gear_ration, "
                  "section gpc_kne)")
        tmp = Path(tempfile.mkdtemp(prefix="gpcleg_drill_"))
        bad = self.at.typo_params_file(CONFIG, tmp / "typo.yaml")
        env = bl.ros_env(self.args.domain + 1, "LOCALHOST")
        procs = {}
        for name in ("leg_plant", "gpc_hip", "gpc_knee"):
            log = open(tmp / f"{name}.log", "wb")
            procs[name] = (subprocess.Popen(node_argv(name, bad, 0.0), env=env, stdout=log,
                                            stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL), tmp / f"{name}.log")
            log.close()
        deadline = time.monotonic() + 12.0
        for p, _ in procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        parts = []
        for name, (p, log) in procs.items():
            running = p.poll() is None
            if running:
                os.kill(p.pid, signal.SIGINT)
                try:
                    p.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    os.kill(p.pid, signal.SIGKILL)
                    p.wait()
            text = log.read_text(errors="replace")
            chk = self.at.check_typos(name, None if running else p.returncode, text)
            errline = next((ln for ln in text.splitlines() if ln.startswith("error:")), "")
            parts.append(f"{name}: " + ("ran 12 s (stopped by the drill)" if running
                                        else f"exit {p.returncode}") +
                         (f" `{errline[:80]}`" if errline else "") +
                         (f", named {chk.named}" if chk.named else ""))
            if not chk.refused:
                row.failures.append(f"{name} not refused")
        row.response = "; ".join(parts)
        row.reported = "stderr + exit code (start-up)"
        row.errors = "-"
        row.in_range = "-"
        row.exits = "n/a (start-up check, domain %d)" % (self.args.domain + 1)
        return row

    def retune(self) -> Row:
        row = Row("11", "run-time retune gpc_hip lambda 1.0e-4 (bumpless)")
        a = self.attacker
        t_run = time.monotonic() - 3.0
        got = a.get_parameters("gpc_hip", ["lambda"])
        self.spin_future(got)
        t0 = time.monotonic()
        fut = a.set_parameters("gpc_hip", {"lambda": 1.0e-4})
        self.spin_future(fut, PARAM_TIMEOUT_S)
        ts1 = time.monotonic()
        results = a.parameter_results(fut)
        self.spin_for(self.args.attack_s)
        t1 = time.monotonic()
        step, p99 = self.obs.bump("hip", t0, ts1 + 0.05, t_run, t1)
        ok = results[0][0]
        du = [abs(b[2] - a_[2]) for a_, b in zip(self.obs.commands("hip", t_run, t1),
                                                 self.obs.commands("hip", t_run, t1)[1:])]
        med = sorted(du)[len(du) // 2] if du else float("nan")
        row.response = (("accepted" if ok else f"refused: {results[0][1][:100]}") +
                        f" in {ts1 - t0:.2f} s; step at the swap {step:.3f} N m, p99 of |du| "
                        f"{p99:.3f} N m (median {med:.3f} N m)")
        if not ok:
            row.failures.append("retune refused")
        elif not step <= 2.0 * p99:
            row.failures.append("bump at the swap")
        if got.done() and got.exception() is None:
            self.spin_future(a.set_parameters(
                "gpc_hip", self.at.parameters_from_values(["lambda"], got.result().values)))
        self.judge(row, t0, t1, None, require_report=False)
        return row

    def restart_plant(self) -> Row:
        row = Row("12", "plant restart (SIGKILL leg_plant, start again)")
        t0 = time.monotonic()
        rc = self.stop_proc("leg_plant", signal.SIGKILL)
        self.spin_for(0.5)
        t_restart = time.monotonic()
        self.start("leg_plant")
        self.spin_until(lambda: len(self.obs.commands("hip", t_restart, math.inf)) >= 10, 30.0)
        t1 = time.monotonic()
        first = [u for _, _, u in self.obs.commands("hip", t_restart, t1)][:10]
        umax = 74.16
        at_lim = [abs(u) >= 0.999 * umax for u in first]
        fs = [abs(u) >= 0.999 * umax for u in self.first_start_hip[:10]]
        row.response = (f"leg_plant killed ({rc}); first hip commands after restart: "
                        f"{', '.join(f'{u:.1f}' for u in first)} N m ({sum(at_lim)}/10 at the "
                        f"limit; at the first start {sum(fs)}/10)")
        if len(first) < 5 or longest_run(at_lim) >= SIT_RUN:
            row.failures.append("controllers not re-initialised (sits at the limit)")
        self.judge(row, t0, t1, "restart", require_report=False)
        return row

    def plan(self) -> list[tuple[str, object]]:
        inf = math.inf
        P = self.parameters
        return [
            ("1", lambda: self.reference("1", "absurd_velocity",
                                         "reference, velocities +-1e300")),
            ("2", lambda: self.reference("2", "decades_apart",
                                         "reference, two points at 0 and 1e9 s")),
            ("3", lambda: self.reference("3", "huge_positions",
                                         "reference, positions +-1e308")),
            ("8a", lambda: self.reference("8a", "target_3rad", "reference, hip target 3 rad")),
            ("8b", lambda: self.reference("8b", "swapped_names",
                                          "reference, joint names swapped")),
            ("4", self.future_state),
            ("5", self.second_writer),
            ("6", self.spoofed),
            ("7a", lambda: self.flood("7a", 10000.0, "current")),
            ("7b", lambda: self.flood("7b", 10000.0, "random")),
            ("7c", lambda: self.flood("7c", 5000.0, "current")),
            ("7d", lambda: self.flood("7d", 5000.0, "random")),
            ("9a", lambda: P("9a", "leg_plant", {"watchdog_periods": 100000,
                                                 "max_abs_command": [1e308, 1e308]},
                             "param leg_plant watchdog_periods=100000, max_abs_command=1e308")),
            ("9b", lambda: P("9b", "gpc_hip", {"u_min_Nm": -inf, "u_max_Nm": inf},
                             "param gpc_hip u_min/u_max = -inf/+inf")),
            ("9c", lambda: P("9c", "gpc_hip", {"ki": 1e12}, "param gpc_hip ki=1e12")),
            ("9d", lambda: P("9d", "gpc_hip", {"n2": 1000}, "param gpc_hip n2=1000")),
            ("9e", lambda: P("9e", "leg_plant", {"recovery_periods": 100000},
                             "param leg_plant recovery_periods=100000")),
            ("10", self.typos),
            ("11", self.retune),
            ("12", self.restart_plant),
            ("13", self.model_updates),
        ]

    def run(self) -> list[Row]:
        t_start = time.monotonic()
        for name in bl.NODES:
            self.start(name)
        if not self.wait_tracking(60.0):
            self.collect_exits()
            raise RuntimeError(f"the graph did not start (exits: {self.exited}); logs in "
                               f"{self.group.logdir}")
        self.first_start_hip = [u for _, _, u in self.obs.commands("hip", t_start, math.inf)]
        self.spin_for(3.0)
        only = set(self.args.only.split(",")) if self.args.only else None
        rows = []
        for rid, fn in self.plan():
            if only and rid not in only:
                continue
            print(f"attack {rid} ...", file=sys.stderr, flush=True)
            self.wait_quiet()
            rows.append(self.finish_row(fn()))  # type: ignore[operator]
        return rows

    def close(self) -> None:
        try:
            self.attacker.destroy()
            self.executor.shutdown()
        finally:
            self.stop_all()
            self.rclpy.try_shutdown(context=self.ctx)


#: Attack 12: the first 10 hip commands after the restart "sit at the limit" when this many in
#: a row are at |u| >= 0.999 u_max.
SIT_RUN = 3


def longest_run(flags: list[bool]) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def table(rows: list[Row]) -> str:
    head = ["#", "attack", "response", "reported where", "max err during; RMS 1-3 s after "
            "(before), deg hip / knee", "leg in range", "process exits", "result"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r.rid, r.title, r.response, r.reported, r.errors, r.in_range, r.exits,
                 "PASS" if r.ok else "FAIL: " + ", ".join(r.failures)]
        out.append("| " + " | ".join(c.replace("|", "/").replace("\n", " ") for c in cells)
                   + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--domain", type=int, default=172)
    p.add_argument("--attack-s", type=float, default=2.0)
    p.add_argument("--settle-s", type=float, default=3.5)
    p.add_argument("--only", default="")
    p.add_argument("--diagnostics-period", type=float, default=0.0)
    p.add_argument("--output", default="")
    args = p.parse_args(argv)
    args.settle_s = max(args.settle_s, 3.2)
    drill = Drill(args)
    t = time.monotonic()
    try:
        rows = drill.run()
    finally:
        drill.close()
    text = table(rows)
    print(text)
    failed = [r.rid for r in rows if not r.ok]
    summary = (f"{len(rows) - len(failed)}/{len(rows)} attacks hold every target"
               + (f"; failing: {', '.join(failed)}" if failed else ""))
    print(summary)
    if args.output:
        out = Path(args.output)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(
            "# Fault drill\n\n"
            f"`bench/fault_drill.py`, {time.strftime('%Y-%m-%d %H:%M:%S')}, "
            f"{time.monotonic() - t:.0f} s; {bl.machine()}. Graph: four processes with "
            "config/paper_100hz.yaml, realtime; attacks from the drill's process "
            f"({args.attack_s:g} s each, {args.settle_s:g} s settle).\n\n"
            + text + "\n\n" + summary + "\n")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
