"""CDR cost per message: conversions' hand-written (de)serializers against rclpy and rosbags.

Run: ``.venv/bin/python bench/bench_cdr.py [--repeats 40] [--scale 1]`` (about a minute).
No ROS graph: nothing is published, no rclpy context exists (``rclpy.serialization`` needs
none), so no DDS traffic leaves or enters the process.

Each figure is ``timeit`` (garbage collector off while timing, as timeit does): a loop of
calls sized to take ~20 ms x ``--scale``, repeated ``--repeats`` times; printed is the median
over the repeats of the time per message, in microseconds, and the minimum in brackets (the
budget sections add up minima: the cost on a core of its own, as the machine is shared). The
paths of one message are timed in interleaved rounds (one loop of each, then again), so a
load that comes and goes on the machine weighs on all of them alike. Inputs cycle through 256
different messages (stamps and values change, as on the wire).

Paths, each doing the whole job a node needs (bytes out from arrays, or validated arrays out
of bytes in), so they can replace one another:

* ``hand``: what the nodes run. Encode: the preallocated serialized writers' ``fill``
  (``RawJointStateWriter``, ``RawCommandWriter``, ``RawClockWriter``, ``RawTrajectoryWriter``).
  Decode: the readers' template / strided fast path on the bytes our writers produce
  (``RawJointStateReader.read``, ``read_command_raw``, ``decode_clock``,
  ``read_trajectory_raw``). Since issue 12 the two /clock functions call rclpy (the second
  line of the output names the conversions.py measured: its git blob hash).
* ``hand, padding not zero``: the same reader on the same bytes with every alignment padding
  byte set (what a node publishing message objects, e.g. the identifier, puts on the wire:
  Fast-CDR leaves padding uninitialised). The padding bytes are found with the library: the
  bytes whose change ``deserialize_message`` does not see.
* ``fallback, other layout``: the reader on a valid message of another layout (a
  ``frame_id`` set; for the reference, points that also carry accelerations), which misses the
  fast path and takes conversions' general decoder (``decode_joint_state`` /
  ``decode_trajectory``: hand-written before issue 12, rclpy's deserializer since).
* ``rclpy``: encode = fill the preallocated message object (``JointStateWriter`` ...) and
  ``rclpy.serialization.serialize_message``; decode = ``deserialize_message`` and the
  message-path reader (``JointStateReader.read``, ``read_command``, ``read_trajectory``).
  ``publish(msg)`` and a non-raw subscription do the same two steps in C; the figure is their
  cost over publishing / taking bytes.
* ``rclpy call``: ``serialize_message`` / ``deserialize_message`` alone, message ready.
* ``rosbags``: the same with ``bagio.jazzy_typestore()``'s ``serialize_cdr`` /
  ``deserialize_cdr`` (pure Python), message objects of the typestore refilled in place.
* ``rosbags call``: the library call alone.

Messages: the plant's ``/joint_states`` (2 joints, position/velocity/effort), a controller's
``/<joint>/command`` (1 joint, effort only), ``/clock``, ``/gait_reference`` with 33 points
(paper config: 10 Hz, 0.5 s ahead) and 53 points (fast_1khz: 2 Hz, 1 s ahead), and a
``DiagnosticArray`` shaped like the plant's (3 statuses, 32 + 2 x 22 key/values; encoded
from the report's values: ``hand`` = ``encode_diagnostic_array``, ``rclpy`` = KeyValue
message objects and ``serialize_message``, issue 14). The budget section adds up what each node does per 1 kHz
period (1000 us): the plant publishes one state and reads two commands, each controller reads
one state and publishes one command.
"""

from __future__ import annotations

import argparse
import array
import hashlib
import os
import statistics
import struct
import sys
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as bl  # noqa: E402

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from gpcleg_ros import conversions as cv  # noqa: E402
from gpcleg_ros.bagio import jazzy_typestore  # noqa: E402

JOINTS = ("hip", "knee")
N_VARIANTS = 256
T0_NS = 1_765_000_000 * cv.NS_PER_S      # a wall-clock-like stamp (realtime mode)
PERIOD_US = 1000.0                        # 1 kHz
SPACING_NS = 20_000_000                   # gait_reference's point grid, 20 ms

Row = tuple[str, str, str, float, float]  # message, direction, path, median us, min us


def blob(path: Path) -> str:
    """The git blob hash of a file (which conversions.py was measured: compare with
    ``git hash-object gpcleg_ros/conversions.py``)."""
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()[:12]


def canon(x: object) -> object:
    """A message's fields as comparable values, floats by their bits (NaN == NaN)."""
    if hasattr(x, "get_fields_and_field_types"):
        return tuple(canon(getattr(x, f)) for f in x.get_fields_and_field_types())
    if isinstance(x, (array.array, np.ndarray)):
        return bytes(x.tobytes())
    if isinstance(x, (list, tuple)):
        return tuple(canon(v) for v in x)
    if isinstance(x, float):
        return struct.pack("<d", x)
    return x


def ignored_bytes(data: bytes, cls: type) -> list[int]:
    """Positions ``deserialize_message`` ignores (alignment padding, encapsulation options):
    changing one of them leaves the decoded message the same."""
    ref = canon(deserialize_message(data, cls))
    out = []
    for i in range(len(data)):
        b = bytearray(data)
        b[i] ^= 0xA5
        try:
            if canon(deserialize_message(bytes(b), cls)) == ref:
                out.append(i)
        except RuntimeError:
            pass
    return out


def with_padding(data: bytes, cls: type, fill: int = 0xA5) -> bytes:
    """``data`` with every ignored byte but the encapsulation options set to ``fill``."""
    b = bytearray(data)
    for i in ignored_bytes(data, cls):
        if i >= 4:
            b[i] = fill
    return bytes(b)


def interleaved_us(fns: list[Callable[[], object]], repeats: int, scale: float
                   ) -> list[tuple[float, float]]:
    """(median, min) over ``repeats`` rounds of the time per call of each of ``fns``, us;
    each round times one loop (~20 ms x scale) of every function in turn."""
    numbers = []
    for fn in fns:
        fn()  # warm up (first-use code generation in rosbags, caches)
        t = timeit.timeit(fn, number=20)
        numbers.append(max(20, int(0.02 * scale / max(t / 20, 1e-9))))
    per: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, (fn, number) in enumerate(zip(fns, numbers)):
            per[k].append(timeit.timeit(fn, number=number) / number * 1e6)
    return [(statistics.median(x), min(x)) for x in per]


def cycling(fn: Callable[[int], object]) -> Callable[[], object]:
    """A no-argument callable calling ``fn(i)`` with i = 0, 1, ... mod N_VARIANTS."""
    state = [0]

    def call() -> object:
        i = state[0]
        state[0] = (i + 1) % N_VARIANTS
        return fn(i)
    return call


# --------------------------------------------------------------------------------------------
# rosbags message objects, built once and refilled in place like the rclpy ones
# --------------------------------------------------------------------------------------------
class Rosbags:
    def __init__(self) -> None:
        self.ts = jazzy_typestore()
        t = self.ts.types
        self.Time = t["builtin_interfaces/msg/Time"]
        self.Duration = t["builtin_interfaces/msg/Duration"]
        self.Header = t["std_msgs/msg/Header"]
        self.JointState = t["sensor_msgs/msg/JointState"]
        self.Clock = t["rosgraph_msgs/msg/Clock"]
        self.JointTrajectory = t["trajectory_msgs/msg/JointTrajectory"]
        self.Point = t["trajectory_msgs/msg/JointTrajectoryPoint"]
        self.DiagnosticArray = t["diagnostic_msgs/msg/DiagnosticArray"]
        self.DiagnosticStatus = t["diagnostic_msgs/msg/DiagnosticStatus"]
        self.KeyValue = t["diagnostic_msgs/msg/KeyValue"]

    def header(self) -> object:
        return self.Header(stamp=self.Time(sec=0, nanosec=0), frame_id="")

    def joint_state(self, names: list[str], fields: tuple[str, ...]) -> object:
        n = len(names)
        arr = {f: (np.zeros(n) if f in fields else np.zeros(0))
               for f in ("position", "velocity", "effort")}
        return self.JointState(header=self.header(), name=list(names), **arr)

    def trajectory(self, n_points: int) -> object:
        pts = [self.Point(positions=np.zeros(2), velocities=np.zeros(2),
                          accelerations=np.zeros(0), effort=np.zeros(0),
                          time_from_start=self.Duration(sec=0, nanosec=0))
               for _ in range(n_points)]
        return self.JointTrajectory(header=self.header(), joint_names=list(JOINTS), points=pts)

    def diagnostics(self, arr: DiagnosticArray) -> object:
        st = [self.DiagnosticStatus(level=int.from_bytes(s.level, "little"), name=s.name,
                                    message=s.message, hardware_id=s.hardware_id,
                                    values=[self.KeyValue(key=kv.key, value=kv.value)
                                            for kv in s.values])
              for s in arr.status]
        h = self.header()
        h.stamp.sec, h.stamp.nanosec = arr.header.stamp.sec, arr.header.stamp.nanosec
        return self.DiagnosticArray(header=h, status=st)


def set_stamp(stamp: object, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(ns, cv.NS_PER_S)


def plant_like_report() -> list[cv.Status]:
    """A report with the plant's shape: one plant status, one per joint drive."""
    rng = np.random.default_rng(1)
    plant: dict[str, object] = {f"plant_value_{i:02d}": float(rng.normal()) for i in range(24)}
    plant.update(mode="realtime", command_mode="torque", rate_hz=1000.0, steps=123456,
                 step_misses=321, waiting="", callback_errors=0, latency_p99_ms=1.23)
    statuses = [cv.Status("leg_plant: plant", cv.OK, "running (realtime)", plant, "leg_plant")]
    for joint in JOINTS:
        vals: dict[str, object] = {f"drive_value_{i:02d}": int(rng.integers(0, 10**6))
                                   for i in range(16)}
        vals.update(expected=True, safe_state=False, command=float(rng.normal()),
                    command_unit="N m", last_rejection="", pinned_writer="gpc_" + joint)
        statuses.append(cv.Status(f"leg_plant: {joint} drive", cv.OK, "driven", vals, joint))
    return statuses


def plant_like_diagnostics() -> DiagnosticArray:
    """``plant_like_report`` as a DiagnosticArray message."""
    return cv.diagnostic_array(T0_NS, [cv.status_message(s) for s in plant_like_report()])


# --------------------------------------------------------------------------------------------
# The measurements
# --------------------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=40, help="timeit rounds (median reported)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="multiply the loop lengths (shorter or longer runs)")
    args = ap.parse_args()
    rb = Rosbags()
    ts = rb.ts
    groups: dict[tuple[str, str], list[tuple[str, Callable[[], object]]]] = {}

    def bench(message: str, direction: str, path: str, fn: Callable[[], object]) -> None:
        """Register ``fn``; the paths of one (message, direction) are timed together."""
        groups.setdefault((message, direction), []).append((path, fn))

    rng = np.random.default_rng(0)
    stamps = [T0_NS + k * 1_000_000 + int(rng.integers(0, 1000)) for k in range(N_VARIANTS)]
    vals = rng.normal(size=(N_VARIANTS, 3, 2))

    print(f"# bench_cdr  {time.strftime('%Y-%m-%d %H:%M')}  {bl.machine()}")
    where = "" if _inside(cv.__file__) else f" ({cv.__file__})"
    print(f"# numpy {np.__version__}; conversions.py blob {blob(Path(cv.__file__))}{where}; "
          f"median of {args.repeats} repeats, us per message [min]")

    # ---- JointState, 2 joints: /joint_states (plant -> controllers) -------------------------
    m = "JointState, 2 joints (/joint_states)"
    hw = cv.RawJointStateWriter(JOINTS)
    bench(m, "encode", "hand", cycling(lambda i: hw.fill(stamps[i], *vals[i])))
    ow = cv.JointStateWriter(JOINTS)
    bench(m, "encode", "rclpy", cycling(lambda i: serialize_message(ow.fill(stamps[i], *vals[i]))))
    msg_js = ow.fill(stamps[0], *vals[0])
    bench(m, "encode", "rclpy call", lambda: serialize_message(msg_js))
    rjs = rb.joint_state(list(JOINTS), ("position", "velocity", "effort"))

    def rb_js(i: int) -> bytes:
        set_stamp(rjs.header.stamp, stamps[i])
        rjs.position[:], rjs.velocity[:], rjs.effort[:] = vals[i]
        return bytes(ts.serialize_cdr(rjs, "sensor_msgs/msg/JointState"))
    bench(m, "encode", "rosbags", cycling(rb_js))
    bench(m, "encode", "rosbags call",
          lambda: ts.serialize_cdr(rjs, "sensor_msgs/msg/JointState"))

    ours = [bytes(cv.RawJointStateWriter(JOINTS).fill(stamps[i], *vals[i]))
            for i in range(N_VARIANTS)]
    padded = [with_padding(b, JointState) for b in ours[:8]]
    other = [bytes(cv.encode_joint_state(stamps[i], JOINTS, *vals[i], frame_id="leg")[0])
             for i in range(8)]
    rd = cv.RawJointStateReader(JOINTS, require_effort=False)   # as the controllers
    md = cv.JointStateReader(JOINTS, require_effort=False)
    bench(m, "decode", "hand", cycling(lambda i: rd.read(ours[i])))
    bench(m, "decode", "hand, padding not zero", cycling(lambda i: rd.read(padded[i % 8])))
    bench(m, "decode", "fallback, other layout", cycling(lambda i: rd.read(other[i % 8])))
    bench(m, "decode", "rclpy",
          cycling(lambda i: md.read(deserialize_message(ours[i], JointState))))
    bench(m, "decode", "rclpy call", lambda: deserialize_message(ours[0], JointState))
    bench(m, "decode", "rosbags", cycling(
        lambda i: md.read(ts.deserialize_cdr(ours[i], "sensor_msgs/msg/JointState"))))
    bench(m, "decode", "rosbags call",
          lambda: ts.deserialize_cdr(ours[0], "sensor_msgs/msg/JointState"))

    # ---- command, 1 joint: /<joint>/command (controller -> plant) --------------------------
    m = "JointState, 1-joint command (/<joint>/command)"
    cmds = vals[:, 2, 0] * 10.0
    hc = cv.RawCommandWriter("hip")
    bench(m, "encode", "hand", cycling(lambda i: hc.fill(stamps[i], cmds[i])))
    oc = cv.CommandWriter("hip")
    bench(m, "encode", "rclpy", cycling(lambda i: serialize_message(oc.fill(stamps[i], cmds[i]))))
    msg_c = oc.fill(stamps[0], cmds[0])
    bench(m, "encode", "rclpy call", lambda: serialize_message(msg_c))
    rc = rb.joint_state(["hip"], ("effort",))

    def rb_cmd(i: int) -> bytes:
        set_stamp(rc.header.stamp, stamps[i])
        rc.effort[0] = cmds[i]
        return bytes(ts.serialize_cdr(rc, "sensor_msgs/msg/JointState"))
    bench(m, "encode", "rosbags", cycling(rb_cmd))
    bench(m, "encode", "rosbags call", lambda: ts.serialize_cdr(rc, "sensor_msgs/msg/JointState"))

    ours_c = [bytes(cv.RawCommandWriter("hip").fill(stamps[i], cmds[i]))
              for i in range(N_VARIANTS)]
    padded_c = [with_padding(b, JointState) for b in ours_c[:8]]
    other_c = [bytes(cv.encode_joint_state(stamps[i], ["hip"], [], [], [cmds[i]],
                                           frame_id="leg")[0]) for i in range(8)]
    lim = 100.0   # the plant's max_abs_command check runs in every path
    bench(m, "decode", "hand", cycling(lambda i: cv.read_command_raw(ours_c[i], "hip", lim)))
    bench(m, "decode", "hand, padding not zero",
          cycling(lambda i: cv.read_command_raw(padded_c[i % 8], "hip", lim)))
    bench(m, "decode", "fallback, other layout",
          cycling(lambda i: cv.read_command_raw(other_c[i % 8], "hip", lim)))
    bench(m, "decode", "rclpy", cycling(
        lambda i: cv.read_command(deserialize_message(ours_c[i], JointState), "hip", lim)))
    bench(m, "decode", "rclpy call", lambda: deserialize_message(ours_c[0], JointState))
    bench(m, "decode", "rosbags", cycling(lambda i: cv.read_command(
        ts.deserialize_cdr(ours_c[i], "sensor_msgs/msg/JointState"), "hip", lim)))
    bench(m, "decode", "rosbags call",
          lambda: ts.deserialize_cdr(ours_c[0], "sensor_msgs/msg/JointState"))

    # ---- Clock: /clock (plant, lockstep) ---------------------------------------------------
    m = "Clock (/clock)"
    hk = cv.RawClockWriter()
    bench(m, "encode", "hand", cycling(lambda i: hk.fill(stamps[i])))
    ok_ = cv.make_clock()
    bench(m, "encode", "rclpy", cycling(lambda i: serialize_message(cv.fill_clock(ok_, stamps[i]))))
    bench(m, "encode", "rclpy call", lambda: serialize_message(ok_))
    rk = rb.Clock(clock=rb.Time(sec=0, nanosec=0))

    def rb_clock(i: int) -> bytes:
        set_stamp(rk.clock, stamps[i])
        return bytes(ts.serialize_cdr(rk, "rosgraph_msgs/msg/Clock"))
    bench(m, "encode", "rosbags", cycling(rb_clock))
    bench(m, "encode", "rosbags call", lambda: ts.serialize_cdr(rk, "rosgraph_msgs/msg/Clock"))
    ours_k = [bytes(cv.RawClockWriter().fill(s)) for s in stamps]
    bench(m, "decode", "hand", cycling(lambda i: cv.decode_clock(ours_k[i])))
    bench(m, "decode", "rclpy",
          cycling(lambda i: cv.time_to_ns(deserialize_message(ours_k[i], Clock).clock)))
    bench(m, "decode", "rclpy call", lambda: deserialize_message(ours_k[0], Clock))
    bench(m, "decode", "rosbags", cycling(lambda i: cv.time_to_ns(
        ts.deserialize_cdr(ours_k[i], "rosgraph_msgs/msg/Clock").clock)))
    bench(m, "decode", "rosbags call",
          lambda: ts.deserialize_cdr(ours_k[0], "rosgraph_msgs/msg/Clock"))

    # ---- JointTrajectory: /gait_reference (gait_reference -> controllers) ------------------
    tstamps = [T0_NS + k * 100_000_000 for k in range(8)]
    for n in (33, 53):
        m = f"JointTrajectory, {n} points (/gait_reference)"
        tfs = [i * SPACING_NS for i in range(n)]
        pos = rng.normal(size=(8, n, 2))
        vel = rng.normal(size=(8, n, 2))
        ht = cv.RawTrajectoryWriter(JOINTS, n)
        bench(m, "encode", "hand", cycling(lambda i, ht=ht, tfs=tfs, pos=pos, vel=vel:
                                           ht.fill(tstamps[i % 8], tfs, pos[i % 8], vel[i % 8])))
        ot = cv.TrajectoryWriter(JOINTS, n)
        bench(m, "encode", "rclpy", cycling(
            lambda i, ot=ot, tfs=tfs, pos=pos, vel=vel: serialize_message(
                ot.fill(tstamps[i % 8], tfs, pos[i % 8], vel[i % 8]))))
        msg_t = ot.fill(tstamps[0], tfs, pos[0], vel[0])
        bench(m, "encode", "rclpy call", lambda msg_t=msg_t: serialize_message(msg_t))
        rt = rb.trajectory(n)

        def rb_traj(i: int, rt=rt, tfs=tfs, pos=pos, vel=vel) -> bytes:
            k = i % 8
            set_stamp(rt.header.stamp, tstamps[k])
            for j, pt in enumerate(rt.points):
                pt.positions[:] = pos[k, j]
                pt.velocities[:] = vel[k, j]
                set_stamp(pt.time_from_start, tfs[j])
            return bytes(ts.serialize_cdr(rt, "trajectory_msgs/msg/JointTrajectory"))
        bench(m, "encode", "rosbags", cycling(rb_traj))
        bench(m, "encode", "rosbags call",
              lambda rt=rt: ts.serialize_cdr(rt, "trajectory_msgs/msg/JointTrajectory"))

        ours_t = [bytes(cv.RawTrajectoryWriter(JOINTS, n).fill(tstamps[k], tfs, pos[k], vel[k]))
                  for k in range(8)]
        padded_t = [with_padding(ours_t[0], JointTrajectory)] * 8
        other_t = []
        for k in range(8):
            msg = cv.TrajectoryWriter(JOINTS, n).fill(tstamps[k], tfs, pos[k], vel[k])
            for pt in msg.points:
                pt.accelerations = array.array("d", [0.0, 0.0])
            other_t.append(serialize_message(msg))
        # exact=True: the controllers take only their own layout.
        bench(m, "decode", "hand", cycling(
            lambda i, o=ours_t: cv.read_trajectory_raw(o[i % 8], JOINTS, exact=True)))
        bench(m, "decode", "hand, padding not zero", cycling(
            lambda i, o=padded_t: cv.read_trajectory_raw(o[i % 8], JOINTS, exact=True)))
        bench(m, "decode", "fallback, other layout", cycling(
            lambda i, o=other_t: cv.read_trajectory_raw(o[i % 8], JOINTS, exact=True)))
        bench(m, "decode", "rclpy", cycling(lambda i, o=ours_t: cv.read_trajectory(
            deserialize_message(o[i % 8], JointTrajectory), JOINTS, exact=True)))
        bench(m, "decode", "rclpy call",
              lambda o=ours_t: deserialize_message(o[0], JointTrajectory))
        bench(m, "decode", "rosbags", cycling(lambda i, o=ours_t: cv.read_trajectory(
            ts.deserialize_cdr(o[i % 8], "trajectory_msgs/msg/JointTrajectory"), JOINTS,
            exact=True)))
        bench(m, "decode", "rosbags call", lambda o=ours_t: ts.deserialize_cdr(
            o[0], "trajectory_msgs/msg/JointTrajectory"))

    # ---- DiagnosticArray: /diagnostics (every node, 1 Hz) -----------------------------------
    # Encode from the report's values (what a node holds) to bytes: the hand-written encoder,
    # or KeyValue message objects and serialize_message (what publish(msg) did before).
    m = "DiagnosticArray, plant-like (/diagnostics)"
    report_ = plant_like_report()
    bench(m, "encode", "hand", lambda: cv.encode_diagnostic_array(T0_NS, report_))
    bench(m, "encode", "rclpy", lambda: serialize_message(cv.diagnostic_array(
        T0_NS, [cv.status_message(s) for s in report_])))
    diag = plant_like_diagnostics()
    bench(m, "encode", "rclpy call", lambda: serialize_message(diag))
    rdiag = rb.diagnostics(diag)
    bench(m, "encode", "rosbags call",
          lambda: ts.serialize_cdr(rdiag, "diagnostic_msgs/msg/DiagnosticArray"))
    diag_b = serialize_message(diag)
    bench(m, "decode", "rclpy call", lambda: deserialize_message(diag_b, DiagnosticArray))
    diag_rb = bytes(ts.serialize_cdr(rdiag, "diagnostic_msgs/msg/DiagnosticArray"))
    bench(m, "decode", "rosbags call",
          lambda: ts.deserialize_cdr(diag_rb, "diagnostic_msgs/msg/DiagnosticArray"))

    rows: list[Row] = []
    for (message, direction), paths in groups.items():
        for (path, _), (med, mn) in zip(paths, interleaved_us([f for _, f in paths],
                                                                args.repeats, args.scale)):
            rows.append((message, direction, path, med, mn))
    report(rows, len(diag_b))
    print()
    print(f"# load average at the end {os.getloadavg()[0]:.2f}")
    exe = Path(sys.executable)
    exe_text = str(exe.relative_to(bl.REPO)) if _inside(str(exe)) else str(exe)
    print(f"# rerun: {exe_text} bench/bench_cdr.py {' '.join(sys.argv[1:])}".rstrip())


PATHS = ("hand", "hand, padding not zero", "fallback, other layout", "rclpy", "rclpy call",
         "rosbags", "rosbags call")


def report(rows: list[Row], diag_bytes: int) -> None:
    table: dict[tuple[str, str], dict[str, tuple[float, float]]] = {}
    for message, direction, path, med, mn in rows:
        table.setdefault((message, direction), {})[path] = (med, mn)
    used = [p for p in PATHS if any(p in v for v in table.values())]
    head = ["message", "dir"] + used
    lines = [[msg, d] + [f"{v[p][0]:.1f} [{v[p][1]:.1f}]" if p in v else "-" for p in used]
             for (msg, d), v in table.items()]
    width = [max(len(r[i]) for r in [head] + lines) for i in range(len(head))]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(head, width)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in width) + "|")
    for r in lines:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(r, width)) + " |")
    print(f"(DiagnosticArray: {diag_bytes} bytes serialized)")

    def cost(message: str, direction: str, path: str) -> float:
        """The minimum: what the code costs on a core of its own (the machine is shared;
        another process's load only adds to every path, and unevenly)."""
        return table[(message, direction)][path][1]

    js, cmd, clk = ("JointState, 2 joints (/joint_states)",
                    "JointState, 1-joint command (/<joint>/command)", "Clock (/clock)")
    print()
    print(f"# 1 kHz budget: one period = {PERIOD_US:.0f} us; CDR work per period and node "
          "(the minimum figures above)")
    print("| per period | hand us (% of period) | rclpy us (%) | rosbags us (%) | "
          "rclpy - hand us |")
    print("|---|---:|---:|---:|---:|")

    def line(what: str, parts: list[tuple[str, str, float]]) -> None:
        tot = {p: sum(k * cost(mm, d, p) for mm, d, k in parts)
               for p in ("hand", "rclpy", "rosbags")}
        print(f"| {what} | {tot['hand']:.1f} ({100 * tot['hand'] / PERIOD_US:.1f} %) | "
              f"{tot['rclpy']:.1f} ({100 * tot['rclpy'] / PERIOD_US:.1f} %) | "
              f"{tot['rosbags']:.1f} ({100 * tot['rosbags'] / PERIOD_US:.1f} %) | "
              f"{tot['rclpy'] - tot['hand']:+.1f} |")
    line("plant: 1 state out + 2 commands in", [(js, "encode", 1), (cmd, "decode", 2)])
    line("plant, /motor_states subscribed: + 1 state out", [(js, "encode", 1)])
    line("plant, lockstep: + 1 /clock out (clock_every_n_steps = 1)", [(clk, "encode", 1)])
    line("controller: 1 state in + 1 command out", [(js, "decode", 1), (cmd, "encode", 1)])
    line("graph (plant + 2 controllers, one process: composed)",
         [(js, "encode", 1), (cmd, "decode", 2), (js, "decode", 2), (cmd, "encode", 2)])
    for what, path in (("padding not zero (a message-object publisher: the identifier)",
                         "hand, padding not zero"),
                        ("of another layout", "fallback, other layout")):
        x = 2 * cost(cmd, "decode", path)
        print(f"| plant: 2 commands in, {what}: conversions | "
              f"{x:.1f} ({100 * x / PERIOD_US:.1f} %) | | | |")
    print()
    print("# one reference message, in one go (published 10 Hz / 2 Hz; decoded by each "
          "controller in its executor): share of one 1 kHz period (minimum figures)")
    print("| message | encode hand / rclpy / rosbags us | decode hand / rclpy / rosbags us |")
    print("|---|---:|---:|")

    def cell(xs: list[float]) -> str:
        return " / ".join(f"{x:.0f} ({100 * x / PERIOD_US:.0f} %)" for x in xs)
    for n in (33, 53):
        t = f"JointTrajectory, {n} points (/gait_reference)"
        print(f"| {n} points | {cell([cost(t, 'encode', p) for p in ('hand', 'rclpy', 'rosbags')])}"
              f" | {cell([cost(t, 'decode', p) for p in ('hand', 'rclpy', 'rosbags')])} |")


def _inside(path: str) -> bool:
    try:
        Path(path).relative_to(bl.REPO)
        return True
    except ValueError:
        return False


if __name__ == "__main__":
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")  # belt and braces: no graph
    main()
