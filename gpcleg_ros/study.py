"""study: GPC+I against PID over a population of gaits, patients, stride times and configs.

``study GRID.yaml [--output DIR] [--workers N | --scheduler ADDRESS] [--keep-bags] [--list]``
(``ros2 run gpcleg_ros study ...`` after colcon). The grid file names the axes; every
combination is a *case*, run with the experiment's own code path
(:func:`gpcleg_ros.experiment.run_case`: lockstep graph, GPC+I and PID runs, bag analysis)::

    gait: all                       # the 84 shipped subject-sides; or a list of
                                    # 'mean' (or ""), 'WBDS17' (both sides), 'WBDS17 R'
    patients: [nominal, light, heavy]   # presets (PATIENT_PRESETS) or mappings:
                                    # {name: N, preset: P, scale: {m1_kg: 1.1}, leg: {fc2_Nm: 1.0}}
    stride_time_s: [1.09]           # s
    configs: [paper_100hz]          # paper_100hz, tuned_100hz, fast_1khz or a parameters file
    controllers: [gpc, pid]
    strides: 10                     # per run, > 1 (the metrics start after the first)
    bags: false                     # keep each case's MCAP bags (large)

Each case is a parameters file (the config plus the case's ``leg.*`` for leg_plant and
``subject``/``side``/``stride_time_s`` for gait_reference), written to
``DIR/cases/<key>/params.yaml``: ``experiment --config`` that file gives the same numbers,
bit for bit. The model is identified once per patient and config (precisely: once per
distinct ``/**``, ``leg_plant`` and ``identifier`` sections, all the identification reads)
and each case runs on it (``experiment --model``).

Cases run in worker processes (``--workers N``, "spawn", each with ROS discovery off and its
own ROS_DOMAIN_ID, so no DDS traffic crosses runs) or on a dask.distributed cluster
(``--scheduler``, the same task functions through the Client's concurrent.futures executor;
``pip install 'gpcleg_ros[cluster]'``). Finished cases are kept under ``DIR/cases/<key>``,
the key a hash of the case's parameters file, model file, strides, controllers and the code
version (package version and a hash of the package's .py files); a rerun skips them. A
failed case is recorded with its error, does not stop the others, and is retried on the
next run. Outputs (:mod:`gpcleg_ros.study_report`): ``results.csv``, ``report.md`` with its
figures, ``summary.json``.

Exit codes: 0 every case finished; 1 some cases failed (all outputs written); 2 a bad grid
file or argument (the message names the key and value); 130 / 143 interrupted.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import hashlib
import io
import json
import multiprocessing
import os
import shlex
import shutil
import socket
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gpcleg_ros import experiment

# The grid file (axes, patients, cases) lives in study_grid; its names are re-exported.
from gpcleg_ros.study_grid import (  # noqa: F401
    LEG_FIELDS, PATIENT_PRESETS, PRESET_REASONS, CONTROLLERS, GRID_KEYS, STRIDE_RANGE_S,
    IDENTIFICATION_SECTIONS, StudyError, Gait, Patient, ConfigSpec, Case,
    Grid, parse_gaits, parse_patients, parse_stride_times, parse_configs, parse_controllers,
    case_documents, load_grid)

#: Worker processes' ROS_DOMAIN_ID, set by the study before their first case.
DOMAIN_ENV = "GPCLEG_STUDY_DOMAIN_ID"


# ---------------------------------------------------------------------------------------------
# Keys and the code version
# ---------------------------------------------------------------------------------------------

def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("gpcleg_ros")
    except Exception:  # noqa: BLE001 - not installed as a distribution (a bare source tree)
        return "unknown"


def code_version() -> str:
    """``<package version>+<hash of every .py file of the package>`` (paths and contents),
    read now: an edit of the code makes every case key new."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        if "__pycache__" in p.parts:
            continue
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return f"{package_version()}+{h.hexdigest()[:12]}"


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:20]


def case_key(params_text: str, model_text: str | None, strides: float,
             controllers: Sequence[str], code: str) -> str:
    """The key a finished case is stored under: its inputs and the code version (20 hex)."""
    return _digest({"params": params_text, "model": model_text, "strides": float(strides),
                    "controllers": list(controllers), "code": code})


def identification_key(identification_text: str, code: str) -> str:
    return _digest({"identification": identification_text, "code": code})


# ---------------------------------------------------------------------------------------------
# Worker side: the tasks (run in worker processes or on dask workers)
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class IdentifyTask:
    key: str
    params_text: str
    code: str
    check_code: bool = False


@dataclass(frozen=True)
class CaseTask:
    key: str
    case_id: str
    params_text: str
    model_text: str | None
    strides: float
    controllers: tuple[str, ...]
    code: str
    bags_dir: str | None = None
    check_code: bool = False


# One case at a time per process: two lockstep graphs in one process would share its DDS
# participant's discovery (a dask worker with several threads runs tasks concurrently).
_PROCESS_LOCK = threading.Lock()
_LOG_LIMIT = 200_000  # characters of a task's output kept (the end)


_CURRENT_TMP: list[Path] = []  # the running task's temporary directory (SIGTERM removes it)


def _terminated(signum: int, _frame: Any) -> None:
    # The study ends its workers with SIGTERM when it is interrupted: remove the running
    # case's temporary directory (its bags), then end at once, without unwinding through the
    # executor's callbacks.
    for d in _CURRENT_TMP:
        shutil.rmtree(d, ignore_errors=True)
    os._exit(128 + signum)


def init_local_worker(counter: Any, base: int) -> None:
    """ProcessPoolExecutor initializer: a ROS_DOMAIN_ID no other worker of this study has
    (1..100, after the parent's own), and SIGTERM that leaves no temporary directory."""
    import signal

    with counter.get_lock():
        counter.value += 1
        n = counter.value
    os.environ[DOMAIN_ENV] = str(1 + (base + n) % 100)
    signal.signal(signal.SIGTERM, _terminated)


def set_worker_domain(domain: int) -> int:
    """Run on a dask worker (Client.run) before the study's tasks: its ROS_DOMAIN_ID."""
    os.environ[DOMAIN_ENV] = str(int(domain))
    return os.getpid()


def _prepare_process() -> None:
    """DDS isolation for this process's runs (every task, before rclpy starts a context):
    discovery off and the study's domain for this worker (a worker the study did not set up
    takes one from its pid)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
    os.environ.pop("ROS_STATIC_PEERS", None)
    os.environ.setdefault("MPLBACKEND", "Agg")
    os.environ["ROS_DOMAIN_ID"] = os.environ.get(DOMAIN_ENV) or str(1 + os.getpid() % 100)
    # BLAS keeps its default threads, as in `experiment`: OpenBLAS splits long dot products
    # between its threads, so another thread count could change the last bits of a result.


@contextlib.contextmanager
def _captured_output(path: Path) -> Iterator[None]:
    """Send this process's stdout and stderr, Python's and the C libraries' (rcutils logging),
    to ``path`` meanwhile: 250 cases would otherwise bury the progress line."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    with open(path, "a", buffering=1, encoding="utf-8", errors="replace") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                yield
        finally:
            log.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def _run_task(body: Callable[[Any, Path], dict[str, Any]], task: Any) -> dict[str, Any]:
    """Common frame of both tasks: isolation, a temporary directory, the captured output, the
    time, and any Exception as a failure result (KeyboardInterrupt passes: not a result)."""
    t0 = time.monotonic()
    out: dict[str, Any] = {"key": task.key, "worker": f"{socket.gethostname()}:{os.getpid()}"}
    with _PROCESS_LOCK, tempfile.TemporaryDirectory(prefix="gpcleg_study_") as tmp:
        tmpdir = Path(tmp)
        _CURRENT_TMP[:] = [tmpdir]
        log = tmpdir / "task.log"
        try:
            _prepare_process()
            out["ros_domain_id"] = int(os.environ["ROS_DOMAIN_ID"])
            if task.check_code and code_version() != task.code:
                raise RuntimeError(f"this worker runs gpcleg_ros {code_version()}, the study "
                                   f"{task.code}: install the same code on every worker")
            with _captured_output(log):
                out.update(body(task, tmpdir))
            out["status"] = "ok"
        except Exception as exc:  # noqa: BLE001 - recorded as the case's failure
            out.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                       traceback=traceback.format_exc())
        text = log.read_text(encoding="utf-8", errors="replace") if log.exists() else ""
        out["log"] = text[-_LOG_LIMIT:]
        _CURRENT_TMP.clear()
    out["wall_time_s"] = round(time.monotonic() - t0, 3)
    out["worker_rss_kib"] = _rss_kib()  # a worker runs many cases: shows growth if any
    return out


def _rss_kib() -> int | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024
    except (OSError, ValueError, IndexError):
        return None


def _identify_body(task: IdentifyTask, tmp: Path) -> dict[str, Any]:
    cfg = tmp / "identify.yaml"
    cfg.write_text(task.params_text, encoding="utf-8")
    rate = float(experiment.node_parameters(cfg, "leg_plant").get("rate_hz", 100.0))
    ident, phi_true = experiment.identify_phase(cfg, tmp, rate)
    if not ident.done.result():
        raise experiment.IdentificationRefused(str(ident.error))
    s1 = ident.stage1
    return {"model_text": ident.output_path.read_text(encoding="utf-8"),
            "phi": [float(x) for x in s1.phi], "phi_true": [float(x) for x in phi_true],
            "condition_number": float(s1.condition_number),
            "stage2": {m.joint: {"inertia_kgm2": m.inertia_kgm2, "damping_Nms": m.damping_Nms,
                                 "stiffness_Nm": m.stiffness_Nm} for m in ident.models}}


def _case_body(task: CaseTask, tmp: Path) -> dict[str, Any]:
    cfg = tmp / "params.yaml"
    cfg.write_text(task.params_text, encoding="utf-8")
    model = None
    if task.model_text is not None:
        model = tmp / "model.yaml"
        model.write_text(task.model_text, encoding="utf-8")
    out = tmp / "run"
    out.mkdir()
    case = experiment.run_case(cfg, out, task.strides, model, controllers=task.controllers,
                               report=False)
    runs: dict[str, Any] = {}
    traces: dict[str, Any] = {}
    for kind, a in case.runs.items():
        runs[kind] = {**a.summary(), "bag": None}
        traces[kind] = {"t_s": a.t_s, "q_rad": a.q_rad, "q_ref_rad": a.q_ref_rad}
    if task.bags_dir:
        dest = Path(task.bags_dir)
        dest.mkdir(parents=True, exist_ok=True)
        for kind, bag in case.bags.items():
            target = dest / bag.name
            if target.exists():
                shutil.rmtree(target)
            shutil.move(str(bag), str(target))
            runs[kind]["bag"] = str(target)
    return {"runs": runs, "traces": traces, "rate_hz": case.rate_hz,
            "stride_time_s": case.stride_time_s, "duration_s": case.duration_s}


def identify_task(task: IdentifyTask) -> dict[str, Any]:
    """Worker: the identification experiment on ``task.params_text``; the model file's text."""
    return _run_task(_identify_body, task)


def case_task(task: CaseTask) -> dict[str, Any]:
    """Worker: one case through experiment.run_case (no report); metrics and traces."""
    return _run_task(_case_body, task)


# ---------------------------------------------------------------------------------------------
# The study's side: cache, scheduling, progress
# ---------------------------------------------------------------------------------------------

def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def _json_clean(x: Any) -> Any:
    from gpcleg_ros.report import _finite_or_none

    return _finite_or_none(x)


class Store:
    """The study's cache on disk: ``models/<key>/`` and ``cases/<key>/`` under ``root``.

    A case is finished when ``cases/<key>/result.json`` exists (written last, atomically,
    after ``traces.npz``); a failed one has ``failed.json`` instead and runs again."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.cases = root / "cases"
        self.models = root / "models"

    def model(self, key: str) -> dict[str, Any] | None:
        p = self.models / key / "identification.json"
        if not p.is_file():
            return None
        info = json.loads(p.read_text(encoding="utf-8"))
        info["model_text"] = (self.models / key / "identified_model.yaml").read_text(encoding="utf-8")
        return info

    def put_model(self, key: str, params_text: str, res: dict[str, Any]) -> None:
        d = self.models / key
        _write_atomic(d / "identify.yaml", params_text)
        _write_atomic(d / "identification.log", res.get("log", ""))
        _write_atomic(d / "identified_model.yaml", res["model_text"])
        info = {k: v for k, v in res.items() if k not in ("model_text", "log")}
        _write_atomic(d / "identification.json", json.dumps(_json_clean(info), indent=1))

    def result(self, key: str) -> dict[str, Any] | None:
        p = self.cases / key / "result.json"
        if not p.is_file():
            return None
        res = json.loads(p.read_text(encoding="utf-8"))
        return res if res.get("status") == "ok" and res.get("key") == key else None

    def traces(self, key: str) -> dict[str, dict[str, np.ndarray]]:
        with np.load(self.cases / key / "traces.npz") as z:
            out: dict[str, dict[str, np.ndarray]] = {}
            for name in z.files:
                kind, field = name.split("__", 1)
                out.setdefault(kind, {})[field] = z[name]
            return out

    def put_params(self, key: str, text: str) -> Path:
        path = self.cases / key / "params.yaml"
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            _write_atomic(path, text)
        return path

    def put_result(self, key: str, res: dict[str, Any]) -> None:
        d = self.cases / key
        _write_atomic(d / "case.log", res.get("log", ""))
        if res["status"] == "ok":
            buf = io.BytesIO()
            np.savez_compressed(buf, **{f"{k}__{f}": v for k, tr in res["traces"].items()
                                        for f, v in tr.items()})
            tmp = d / "traces.npz.tmp"
            tmp.write_bytes(buf.getvalue())
            tmp.replace(d / "traces.npz")
            keep = {k: v for k, v in res.items() if k not in ("traces", "log")}
            _write_atomic(d / "result.json", json.dumps(_json_clean(keep), indent=1))
            (d / "failed.json").unlink(missing_ok=True)
        else:
            keep = {k: v for k, v in res.items() if k != "log"}
            _write_atomic(d / "failed.json", json.dumps(_json_clean(keep), indent=1))


@dataclass
class CaseOutcome:
    """A case of the grid and what became of it (``result``: the stored result, None when
    failed; ``error`` then says why)."""

    case: Case
    key: str | None = None
    identification_key: str | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    cached: bool = False


def _one_line(text: str, limit: int = 200) -> str:
    line = " ".join(text.split())
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _fmt_s(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """One plain line per finished case: done / total, run and cached, failures, ETA."""

    def __init__(self, total: int, stream: Any = None) -> None:
        self.total, self.done, self.cached, self.failed, self.ran = total, 0, 0, 0, 0
        self.t0 = time.monotonic()
        self.stream = stream or sys.stdout

    def case(self, outcome: CaseOutcome) -> None:
        self.done += 1
        self.cached += outcome.cached
        self.ran += not outcome.cached
        self.failed += outcome.result is None
        if outcome.cached:
            return  # the cached ones are counted in the next line printed
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = _fmt_s(elapsed / self.ran * left) if self.ran else "--"
        what = "ok" if outcome.result is not None else \
            f"FAILED: {_one_line(outcome.error or '')}"
        print(f"[{self.done}/{self.total}] {self.failed} failed, {self.cached} cached, elapsed "
              f"{_fmt_s(elapsed)}, ETA {eta}  {outcome.case.id}: {what}",
              file=self.stream, flush=True)

    def note(self, text: str) -> None:
        print(f"  {text}", file=self.stream, flush=True)


def _local_executor(workers: int) -> cf.Executor:
    ctx = multiprocessing.get_context("spawn")  # no forked copy of a process's DDS state
    counter = ctx.Value("i", 0)
    try:
        base = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    except ValueError:
        base = 0
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                  initializer=init_local_worker, initargs=(counter, base))


def _dask_executor(address: str) -> tuple[Any, cf.Executor]:
    """A dask.distributed Client on ``address`` and its concurrent.futures executor, every
    worker first given its own ROS_DOMAIN_ID."""
    try:
        from distributed import Client
    except ImportError:
        raise StudyError("--scheduler needs dask.distributed, which is not installed: "
                         "pip install 'gpcleg_ros[cluster]' (or pip install "
                         "'dask[distributed]>=2024.1'), here and on every worker") from None
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError) as exc:
        raise StudyError(f"--scheduler {address}: cannot connect: {exc}") from None
    try:
        base = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    except ValueError:
        base = 0
    for n, addr in enumerate(sorted(client.run(os.getpid)), start=1):
        client.run(set_worker_domain, 1 + (base + n) % 100, workers=[addr])
    # pure=False: two identical submissions are two runs (dask would otherwise merge them).
    return client, client.get_executor(pure=False)


def run_study(grid: Grid, out: Path, *, workers: int = 1, scheduler: str | None = None,
              keep_bags: bool = False, progress: Progress | None = None,
              executor: cf.Executor | None = None) -> list[CaseOutcome]:
    """Run every case of ``grid`` not already in ``out``'s store; returns one outcome per
    case, in grid order. ``executor`` (tests) replaces the one ``workers`` / ``scheduler``
    would make."""
    store = Store(out)
    code = code_version()
    remote = scheduler is not None
    progress = progress or Progress(len(grid.cases))
    bags_root = out / "bags" if (keep_bags or grid.bags) else None
    outcomes = [CaseOutcome(c) for c in grid.cases]
    need_model = "gpc" in grid.controllers
    groups: dict[str, list[int]] = {}
    ident_text: dict[str, str] = {}
    if need_model:
        for i, c in enumerate(grid.cases):
            k = identification_key(c.identification_text, code)
            groups.setdefault(k, []).append(i)
            outcomes[i].identification_key = k
            ident_text[k] = c.identification_text

    def case_submission(i: int, model_text: str | None) -> CaseTask | None:
        """The case's task, or None when the store has it (then recorded as done)."""
        c = grid.cases[i]
        key = case_key(c.params_text, model_text, grid.strides, grid.controllers, code)
        outcomes[i].key = key
        store.put_params(key, c.params_text)
        cached = store.result(key)
        if cached is not None:
            outcomes[i].result, outcomes[i].cached = cached, True
            progress.case(outcomes[i])
            return None
        return CaseTask(key, c.id, c.params_text, model_text, grid.strides, grid.controllers,
                        code, str(bags_root / key) if bags_root else None, remote)

    ready: list[tuple[int, CaseTask]] = []
    ident_tasks: list[IdentifyTask] = []
    if need_model:
        for k, idx in groups.items():
            m = store.model(k)
            if m is None:
                ident_tasks.append(IdentifyTask(k, ident_text[k], code, remote))
                continue
            for i in idx:
                t = case_submission(i, m["model_text"])
                if t is not None:
                    ready.append((i, t))
    else:
        for i in range(len(grid.cases)):
            t = case_submission(i, None)
            if t is not None:
                ready.append((i, t))
    if progress.cached:
        progress.note(f"{progress.cached} of {len(grid.cases)} cases already done in {out} "
                      "(skipped)")
    if not ident_tasks and not ready:
        return outcomes

    client = None
    own = executor is None
    if own:
        if scheduler is not None:
            client, executor = _dask_executor(scheduler)
        else:
            executor = _local_executor(workers)
    pending: dict[cf.Future, tuple[str, Any]] = {}
    try:
        for t in ident_tasks:
            pending[executor.submit(identify_task, t)] = ("identify", t)
        for i, t in ready:
            pending[executor.submit(case_task, t)] = ("case", i)
        if ident_tasks:
            progress.note(f"identifying {len(ident_tasks)} patient/config model(s), then "
                          f"{len(grid.cases) - progress.done} case(s)")
        while pending:
            done, _ = cf.wait(list(pending), timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                kind, what = pending.pop(fut)
                try:
                    res = fut.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died, a lost task
                    res = {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                           "traceback": traceback.format_exc(), "log": ""}
                if kind == "identify":
                    idx = groups[what.key]
                    c0 = grid.cases[idx[0]]
                    if res["status"] == "ok":
                        store.put_model(what.key, what.params_text, res)
                        progress.note(f"identified patient {c0.patient.name}, config "
                                      f"{c0.config.label} in {res['wall_time_s']:.1f} s")
                        for i in idx:
                            t = case_submission(i, res["model_text"])
                            if t is not None:
                                pending[executor.submit(case_task, t)] = ("case", i)
                    else:
                        progress.note(f"identification FAILED for patient {c0.patient.name}, "
                                      f"config {c0.config.label}: {_one_line(res['error'])}")
                        for i in idx:
                            outcomes[i].error = f"identification failed: {res['error']}"
                            progress.case(outcomes[i])
                else:
                    o = outcomes[what]
                    if o.key is not None:
                        res.setdefault("key", o.key)
                        res["case_id"] = o.case.id
                        store.put_result(o.key, res)
                    if res["status"] == "ok":
                        o.result = {k: v for k, v in res.items() if k not in ("traces", "log")}
                    else:
                        o.error = res["error"]
                    progress.case(o)
    except BaseException:
        for fut in pending:
            fut.cancel()
        if own and isinstance(executor, cf.ProcessPoolExecutor):
            # A SIGTERM reaches the study alone: end the workers' current cases too.
            for p in list(getattr(executor, "_processes", {}).values()):
                p.terminate()
        raise
    finally:
        if own:
            if isinstance(executor, cf.ProcessPoolExecutor):
                executor.shutdown(wait=True, cancel_futures=True)
            else:
                executor.shutdown(wait=not pending)  # dask's executor: no cancel_futures
            if client is not None:
                client.close()
    return outcomes


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (see the module docstring for the grid file and exit codes)."""
    parser = argparse.ArgumentParser(prog="study", description=__doc__.splitlines()[0])
    parser.add_argument("grid", type=Path, help="the study file (YAML; config/study_*.yaml)")
    parser.add_argument("--output", type=Path, default=None,
                        help="output directory, also the store of finished cases "
                             "(default: bags/study_<grid file name>)")
    parser.add_argument("--workers", type=int, default=1,
                        help="cases run at once, each in its own process (default 1)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run the cases on this dask.distributed scheduler "
                             "(tcp://host:8786) instead of local worker processes")
    parser.add_argument("--keep-bags", action="store_true",
                        help="keep every case's MCAP bags in <output>/bags/<key> (as 'bags: "
                             "true' in the grid file)")
    parser.add_argument("--list", action="store_true",
                        help="print the cases and exit without running them")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.workers < 1:
        print(f"study: error: --workers {args.workers}: must be >= 1", file=sys.stderr)
        return 2
    if args.scheduler is not None and args.workers != 1:
        print("study: error: --workers and --scheduler exclude each other (the cluster's "
              "workers run the cases)", file=sys.stderr)
        return 2
    try:
        grid = load_grid(args.grid)
    except StudyError as exc:
        print(f"study: error: {exc}", file=sys.stderr)
        return 2
    if args.list:
        for c in grid.cases:
            print(c.id)
        print(f"{len(grid.cases)} cases, controllers {', '.join(grid.controllers)}, "
              f"{grid.strides:g} strides each")
        return 0
    out = (args.output or Path("bags") / f"study_{args.grid.stem}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    command = "study " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    where = f"dask scheduler {args.scheduler}" if args.scheduler else \
        f"{args.workers} worker process{'es' if args.workers > 1 else ''}"
    print(f"gpcleg_ros study: {args.grid} ({len(grid.cases)} cases x "
          f"{', '.join(grid.controllers)}, {grid.strides:g} strides) on {where}, output {out}",
          flush=True)
    from gpcleg_ros.nodes.common import ShutdownSignals, report_interrupt

    signals = ShutdownSignals().install()
    t0 = time.monotonic()
    progress = Progress(len(grid.cases))
    try:
        outcomes = run_study(grid, out, workers=args.workers, scheduler=args.scheduler,
                             keep_bags=args.keep_bags, progress=progress)
    except StudyError as exc:
        print(f"study: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return report_interrupt("study", signals, f" after {progress.done} of "
                                f"{len(grid.cases)} cases; finished cases are kept in {out} "
                                "and skipped when the study is run again")
    finally:
        signals.uninstall()
    from gpcleg_ros import study_report

    summary = study_report.write_outputs(
        grid, out, outcomes, Store(out), command=command, executor=where,
        wall_time_s=time.monotonic() - t0, cases_run=progress.ran)
    print(f"results: {out / 'results.csv'}\nreport: {out / 'report.md'}\n"
          f"summary: {out / 'summary.json'}", flush=True)
    failed = summary["cases"]["failed"]
    if failed:
        print(f"study: {failed} of {len(grid.cases)} cases failed (see the report's failures "
              "table; they run again on the next run)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
