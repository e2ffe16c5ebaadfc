"""gait_reference: publishes the upcoming gait on /gait_reference (trajectory_msgs/JointTrajectory).

Each message samples the reference (core ``GaitReference``, model angles) AHEAD of now, with
positions and velocities, at points on a GLOBAL time grid: point k sits at the absolute time
``origin + k * point_spacing_s``. A controller that interpolates (cubic Hermite) between two
grid points gets the same number from every message that contains them, so which message it
happens to hold does not change its command: that is what makes lockstep runs identical. The
grid values are computed in fixed blocks aligned to the grid (same array position, same
floating-point path), so a point's value is bit-identical in every message.

``header.stamp`` is the time of the first point (one grid step in the past, so the message
covers "now" even when the receiver's clock lags a little); ``time_from_start`` of point i is
``i * point_spacing_s``. A message covers ``horizon_s + 1/publish_rate_hz`` ahead, so coverage
stays ahead of the longest controller horizon until the next message.

Timing:

- realtime (use_sim_time false): a wall-clock timer publishes at ``publish_rate_hz``; the time
  origin (gait time 0) is the node's start, rounded down to the grid.
- lockstep (use_sim_time true): publication is driven by /clock, not by a timer (a ROS-time
  timer fires only once when /clock jumps several periods): whenever ``t + horizon_s`` passes
  the end of the last message, a new one goes out, before the plant's /joint_states for that
  time reaches the controllers in the common case. The origin is sim time 0. A first message
  for t = 0 is published at start-up; the topic is transient-local so a late controller still
  receives the latest message.
"""

from __future__ import annotations

import math
import sys
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from trajectory_msgs.msg import JointTrajectory

from gpcleg_ros import conversions as cv
from gpcleg_ros.core.gait import DEFAULT_STRIDE_TIME_S, SIDES, GaitDataError, GaitReference
from gpcleg_ros.core.leg import JOINTS
from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.base import GpclegNode
from gpcleg_ros.nodes.guard import CallbackGuard
from gpcleg_ros.parameters import (ParameterError, Spec, choice, declare, float_list,
                                   floating, integer, string, to_dataclass)

_BLOCK = 64  # grid points computed per core call (fixed alignment -> bit-identical values)


@dataclass(frozen=True)
class GaitReferenceConfig:
    """Validated parameters of the gait reference node."""

    point_spacing_s: float
    horizon_s: float
    publish_rate_hz: float
    stride_time_s: float
    subject: str
    side: str
    n_harmonics: int
    start_time_s: float
    phase_offset: float
    ramp_time_s: float
    rest_position_rad: tuple[float, ...]
    reference_topic: str
    diagnostics_period_s: float
    executor: str


def gait_reference_specs() -> list[Spec]:
    """Parameters of the gait reference node (name, default, unit, rule)."""
    return [
        Spec("point_spacing_s", 0.02, "time between trajectory points (global grid)",
             floating(gt=0.0, le=1.0), unit="s", read_only=True),
        Spec("horizon_s", 0.5, "coverage ahead of now, >= the longest controller horizon "
             "(GPC N2 * Ts)", floating(gt=0.0, le=60.0), unit="s", read_only=True),
        Spec("publish_rate_hz", 10.0, "publication rate (lockstep: per simulated second)",
             floating(gt=0.0, le=10000.0), unit="Hz", read_only=True),
        Spec("stride_time_s", DEFAULT_STRIDE_TIME_S, "stride (gait cycle) duration "
             "(Bovi et al. 2011)", floating(gt=0.0, le=10.0), unit="s", read_only=True),
        Spec("subject", "", "Fukuchi 2018 subject id (e.g. WBDS01); empty = mean gait",
             string(), read_only=True),
        Spec("side", "R", "side of the subject's data", choice(SIDES), read_only=True),
        Spec("n_harmonics", 10, "harmonics of the Fourier fit", integer(ge=1, le=49),
             read_only=True),
        Spec("start_time_s", 0.0, "gait time at which the stride phase is phase_offset "
             "(from the time origin: sim time 0 in lockstep, node start in realtime)",
             floating(), unit="s", read_only=True),
        Spec("phase_offset", 0.0, "stride phase at start_time_s (0 = foot strike)",
             floating(), unit="cycle", read_only=True),
        Spec("ramp_time_s", 0.0, "hold rest_position_rad until start_time_s, then blend into "
             "the gait over this time (0 = pure gait from t = 0)", floating(ge=0.0), unit="s",
             read_only=True),
        Spec("rest_position_rad", [0.0, 0.0], "rest posture [hip, knee] the ramp starts from "
             "(model angles)", float_list(length=2), unit="rad", read_only=True),
        Spec("reference_topic", common.REFERENCE_TOPIC, "output topic", string(nonempty=True),
             read_only=True),
    ] + common.common_specs()


class GaitReferenceNode(GpclegNode):
    """Publishes /gait_reference (see the module docstring)."""

    def __init__(self, node_name: str = "gait_reference", *,
                 parameter_overrides: Sequence[Parameter] | None = None, **kwargs) -> None:
        super().__init__(node_name, parameter_overrides=list(parameter_overrides or []),
                         **kwargs)
        self._specs = gait_reference_specs()
        values = declare(self, self._specs)
        common.check_parameter_files(self, self._specs, kwargs)  # unknown keys, no section
        cfg = to_dataclass(GaitReferenceConfig, self._specs, values)
        self.cfg = cfg
        try:
            self.gait = GaitReference(cfg.stride_time_s, cfg.subject or None, cfg.side,
                                      cfg.n_harmonics, start_time_s=cfg.start_time_s,
                                      phase_offset=cfg.phase_offset,
                                      ramp_time_s=cfg.ramp_time_s,
                                      rest_rad=np.array(cfg.rest_position_rad))
        except GaitDataError as exc:
            name = "subject" if "subject" in str(exc) else "gait"
            raise ParameterError(name, cfg.subject, str(exc)) from None

        self.lockstep = common.uses_sim_time(self)
        self._spacing_ns = cv.seconds_to_ns(cfg.point_spacing_s)
        if self._spacing_ns <= 0:
            raise ParameterError("point_spacing_s", cfg.point_spacing_s, "must be >= 1 ns")
        period_ns = cv.seconds_to_ns(1.0 / cfg.publish_rate_hz)
        # Points: one in the past, the horizon plus one publication period ahead, one margin.
        ahead_ns = cv.seconds_to_ns(cfg.horizon_s) + period_ns
        self.n_points = 2 + int(math.ceil(ahead_ns / self._spacing_ns)) + 1
        self._ahead_ns = ahead_ns
        self._horizon_ns = cv.seconds_to_ns(cfg.horizon_s)
        # Serialized (conversions: the CDR fast path): ~5 us to fill against ~90 us for the
        # message object and its serialization at 33 points.
        self._writer = cv.RawTrajectoryWriter(JOINTS, self.n_points)
        self._offsets_ns = [i * self._spacing_ns for i in range(self.n_points)]
        self._blocks: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._pos = np.zeros((self.n_points, 2))
        self._vel = np.zeros((self.n_points, 2))

        self._pub = self.create_publisher(JointTrajectory, cfg.reference_topic,
                                          common.REFERENCE_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, common.DIAGNOSTICS_TOPIC,
                                               common.DIAGNOSTICS_QOS)
        self.published = 0
        self.coverage_end_ns: int | None = None
        self._last_cost_s = 0.0
        self._max_cost_s = 0.0
        self._last_now_ns = 0

        # Every callback through the guard (nodes/guard.py): reported, never the process's end.
        self.guard = CallbackGuard(self)
        if self.lockstep:
            self.origin_ns = 0
            self._clock_sub = self.create_subscription(Clock, common.CLOCK_TOPIC,
                                                       self.guard.wrap("/clock", self._on_clock),
                                                       common.CLOCK_QOS, raw=True)
            self.publish_for(0)
        else:
            now = self.get_clock().now().nanoseconds
            self.origin_ns = (now // self._spacing_ns) * self._spacing_ns
            # Twice the publish rate: references on even ticks, a due report on odd ones, so
            # the two never come in one control period (issue 14).
            self._tick = 0
            self._timer = common.steady_timer(self, 0.5 / cfg.publish_rate_hz,
                                              self.guard.wrap("publish timer", self._on_timer))
            self.publish_for(now)
        self._diag_due = False
        self._diag_timer = common.steady_timer(self, cfg.diagnostics_period_s,
                                               self.guard.wrap("diagnostics timer",
                                                               self._on_diag_timer))

    # -- grid sampling ---------------------------------------------------------------------
    def _block(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        blk = self._blocks.get(b)
        if blk is None:
            k = np.arange(b * _BLOCK, (b + 1) * _BLOCK, dtype=np.int64)
            t_s = (k * self._spacing_ns).astype(np.float64) * 1e-9
            q, dq, _ = self.gait.sample(t_s)
            blk = (q, dq)
            self._blocks[b] = blk
            while len(self._blocks) > 8:
                self._blocks.popitem(last=False)
        return blk

    def grid_samples(self, k0: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities (n, 2) at grid indices k0 .. k0+n-1 (gait time k*spacing)."""
        pos, vel = self._pos[:n], self._vel[:n]
        i = 0
        while i < n:
            k = k0 + i
            b, off = divmod(k, _BLOCK)
            q, dq = self._block(b)
            m = min(_BLOCK - off, n - i)
            pos[i:i + m] = q[off:off + m]
            vel[i:i + m] = dq[off:off + m]
            i += m
        return pos, vel

    # -- publication -----------------------------------------------------------------------
    def publish_for(self, now_ns: int) -> None:
        """Publish a message covering [now - spacing, now + horizon + 1/rate]."""
        t0 = time.perf_counter()
        k_now = (now_ns - self.origin_ns) // self._spacing_ns
        k0 = k_now - 1
        pos, vel = self.grid_samples(k0, self.n_points)
        stamp_ns = self.origin_ns + k0 * self._spacing_ns
        if stamp_ns < 0:
            # Time cannot be negative in a ROS stamp: drop the history point at t = 0.
            k0 += 1
            stamp_ns += self._spacing_ns
            pos, vel = self.grid_samples(k0, self.n_points)
        msg = self._writer.fill(stamp_ns, self._offsets_ns, pos, vel)
        self._pub.publish(msg)
        self.published += 1
        self.coverage_end_ns = stamp_ns + self._offsets_ns[-1]
        self._last_now_ns = now_ns
        cost = time.perf_counter() - t0
        self._last_cost_s = cost
        self._max_cost_s = max(self._max_cost_s, cost)

    def _on_clock(self, msg: bytes) -> None:
        try:
            now_ns = cv.decode_clock(msg)
        except cv.MessageError as exc:
            self.get_logger().warning(f"/clock refused: {exc}")
            return
        end = self.coverage_end_ns
        # Publish when the horizon from now would reach past what was already published.
        if end is None or now_ns + self._horizon_ns + self._spacing_ns > end:
            self.publish_for(now_ns)

    def _on_timer(self) -> None:
        self._tick += 1
        if self._tick % 2 == 0:
            self.publish_for(self.get_clock().now().nanoseconds)
        elif self._diag_due:
            self.publish_diagnostics()

    def _on_diag_timer(self) -> None:
        if self.lockstep:
            self.publish_diagnostics()
        else:
            self._diag_due = True

    # -- diagnostics -----------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        self._diag_due = False
        now = self.get_clock().now().nanoseconds
        ahead = (self.coverage_end_ns - now) * 1e-9 if self.coverage_end_ns is not None else 0.0
        level = cv.OK if ahead >= self.cfg.horizon_s or self.lockstep else cv.WARN
        message = "publishing" if level == cv.OK else "coverage ahead below horizon_s"
        if self.guard.active():
            level, message = cv.ERROR, f"callback error: {self.guard.last_error}; {message}"
        st = cv.Status(
            f"{self.get_name()}: gait reference", level, message,
            {"mode": "lockstep" if self.lockstep else "realtime",
             "source": self.gait.source, "published": self.published,
             "points_per_message": self.n_points,
             "point_spacing_s": self.cfg.point_spacing_s,
             "coverage_ahead_s": ahead, "horizon_s": self.cfg.horizon_s,
             "last_publish_cost_ms": self._last_cost_s * 1e3,
             "max_publish_cost_ms": self._max_cost_s * 1e3, **self.guard.values()},
            "gait_reference")
        self._diag_pub.publish(cv.encode_diagnostic_array(max(now, 0), [st]))


def main(args: list[str] | None = None) -> int:
    """Console entry point: ``gait_reference [--executor E] [--rt-priority P] --ros-args ...``.

    ``args`` is a full argv (program name first), as for ``rclpy.init``; None = sys.argv.
    """
    return common.run_nodes([GaitReferenceNode], args, "Gait reference publisher")


if __name__ == "__main__":
    sys.exit(main())
