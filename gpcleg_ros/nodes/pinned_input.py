"""A subscription that knows which writer sent each message, and accepts only one of them.

Why this exists. A joint's command input must be driven by its controller alone, and a
controller's state input by the plant alone: any node on the ROS domain can publish on
``/hip/command`` or ``/joint_states``. DDS gives every message the GID of its writer
(``rmw_message_info_t.publisher_gid``), and the graph API maps GIDs to node names. rclpy 7.1.6
(the Jazzy wheels) does not hand that GID to Python: the MessageInfo of a two-argument
callback holds only the timestamps and sequence numbers, and the EventsExecutor refuses
two-argument callbacks altogether ("SystemError: null argument to internal routine",
measured). So this module takes messages itself, through rcl, with ctypes:

- a *reader*: an rcl subscription created on the node but not registered with it, so no
  executor takes from it; ``rcl_take_serialized_message`` fills an ``rmw_message_info_t``
  with the publisher's GID;
- a *doorbell*: an ordinary rclpy raw subscription on the same topic and QoS (depth 1; its
  bytes are dropped), whose callback drains the reader. Every arrival rings it, on the
  executor's thread, as before.

Both readers sit in the same DDS participant and get every sample from the same receive
thread. If the doorbell rings before the reader holds the sample, the drain finds nothing
and the sample waits for the next ring: ``drain()`` is also called by the owners at the
moments a message is needed (the plant's tick), and the count of empty rings is reported
(``empty_rings``) so that the race is visible, not assumed away.

Pinning. The first writer whose message the owner accepts is pinned (optionally only among
``allowed`` node names). Messages of any other writer are refused and counted per node name,
before any decoding, so a flood from another writer costs one dict lookup per message and
cannot push the pinned writer's messages out of the reader's queue (its depth is
``READER_DEPTH``, far above what arrives between two drains). The pin is released when the
pinned writer leaves the graph (a restarted controller or plant has a new GID), and the next
accepted writer is pinned. This is integrity against mistakes and stray nodes, not
authentication: a node that takes an allowed name is believed (docs/SAFETY.md, Security).
"""

from __future__ import annotations

import ctypes
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from rclpy.node import Node
from rclpy.qos import QoSProfile

from gpcleg_ros.rcl_ctypes import Allocator, Uint8Array, default_allocator, loaded_library

#: After a doorbell found the reader empty, it is drained again this much later, s.
REDRAIN_S = 2e-4
#: Depth of the pinned reader's queue: at 10 kHz from a flooding writer, 0.1 s of it.
READER_DEPTH = 1000
#: rcl_ret_t of an empty take (rcl/types.h: RCL_RET_SUBSCRIPTION_TAKE_FAILED).
_RCL_RET_OK = 0
_RCL_RET_TAKE_FAILED = 401
#: rmw/types.h in Jazzy: RMW_GID_STORAGE_SIZE = 16 (the graph API's endpoint_gid has 16 too).
_GID_SIZE = 16
#: Graph look-ups for a GID not yet known are retried at most this often (a flood of new
#: writers must not turn into a flood of graph queries).
GRAPH_REFRESH_S = 0.05
#: What rmw_fastrtps reports as the node of an endpoint whose node is not yet discovered.
UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"
#: The name given to a writer the graph does not (yet) show.
UNKNOWN_WRITER = "<unknown writer>"


class _Gid(ctypes.Structure):           # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_char_p),
                ("data", ctypes.c_uint8 * _GID_SIZE)]


class _MessageInfo(ctypes.Structure):   # rmw_message_info_t (Jazzy)
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


class _Rcl:
    """The three rcl/rcutils functions used here, bound once per process."""

    _instance: _Rcl | None = None

    def __init__(self) -> None:
        rcl = loaded_library("rcl")
        rcutils = loaded_library("rcutils")
        # PyDLL: the take keeps the GIL (it never blocks nor calls back into Python); a CDLL
        # call would release and re-acquire it per message, and a busy thread (the design
        # worker) could then hold the control path for a switch interval each time.
        self.take = ctypes.PyDLL(rcl._name).rcl_take_serialized_message
        self.take.argtypes = [ctypes.c_void_p, ctypes.POINTER(Uint8Array),
                              ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
        self.take.restype = ctypes.c_int32
        self.allocator = default_allocator()
        self.init = rcutils.rcutils_uint8_array_init
        self.init.argtypes = [ctypes.POINTER(Uint8Array), ctypes.c_size_t,
                              ctypes.POINTER(Allocator)]
        self.init.restype = ctypes.c_int32
        self.fini = rcutils.rcutils_uint8_array_fini
        self.fini.argtypes = [ctypes.POINTER(Uint8Array)]
        self.fini.restype = ctypes.c_int32

    @classmethod
    def get(cls) -> _Rcl:
        if cls._instance is None:
            cls._instance = _Rcl()
        return cls._instance


def pinning_on(setting: str, lockstep: bool) -> bool:
    """The ``writer_pinning`` parameter (auto, on, off) for a node in this timing mode."""
    return setting == "on" or (setting == "auto" and not lockstep)


@dataclass
class WriterStats:
    """What one input saw of writers other than the pinned one."""

    refused: dict[str, int] = field(default_factory=dict)   # node name -> messages refused
    last_refused_node: str = ""
    last_refused_wall: float = -1.0        # time.monotonic() of the last refusal, s
    pins: int = 0                          # writers pinned so far (1 + re-pins)
    superseded: int = 0                    # newest_only: older messages of one drain skipped
    unidentified: int = 0                  # dropped before a pin: writer not yet in the graph
    empty_rings: int = 0                   # doorbell rings that found the reader empty

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())


#: Called per message of the pinned (or to-be-pinned) writer: (serialized bytes, writer node
#: name, writer GID) -> True when the owner accepted the message (a candidate writer is only
#: pinned by a message its owner accepts: garbage from a stray node pins nothing).
Handler = Callable[[bytes, str, bytes], bool]


class PinnedInput:
    """One pinned input topic of ``node`` (see the module docstring).

    ``handler`` is called on the executor's thread for every message of the pinned writer
    (and for candidate writers while none is pinned); ``on_foreign(node_name, count)`` after
    a message of another writer was refused (count: that writer's refusals so far).
    ``allowed``: node names that may be pinned (empty: any). Only names are compared, not
    namespaces. ``wrap(input_name, callback)``: how the doorbell callback is guarded
    (``guard.CallbackGuard.wrap``). ``release_after_s``: the pin is also released when the
    pinned writer has sent nothing for this long (s, wall clock; None: only when it leaves
    the graph). A process killed with SIGKILL stays in the graph until its DDS lease expires
    (Fast DDS: 20 s), so a restarted controller would be refused that long; the owners set
    this to their watchdog, after which the joint was braked anyway. ``newest_only``: of the
    messages one drain takes, only the newest of the pinned (or candidate) writer goes to the
    handler, the older ones are counted as ``stats.superseded`` (a controller answers the
    newest state; answering a backlog would only send late commands).
    """

    def __init__(self, node: Node, msg_type: type, topic: str, qos: QoSProfile,
                 handler: Handler, *, allowed: Sequence[str] = (),
                 on_foreign: Callable[[str, int], None] | None = None,
                 wrap: Callable[[str, Callable[[bytes], None]], Callable[[bytes], None]]
                 | None = None, release_after_s: float | None = None,
                 newest_only: bool = False, enabled: bool = True) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.type_support import check_is_valid_msg_type
        self.enabled = enabled
        self._closed = not enabled
        if not enabled:
            # Not pinned: one plain subscription with the owner's QoS hands every message over
            # (writer name and GID unknown: empty), as before pinning existed.
            self.allowed = ()
            self.stats = WriterStats()
            self.pinned_gid = None
            self.pinned_node = ""
            self.release_after_s = release_after_s
            self._redrain = None
            cb = (lambda data: handler(data, "", b""))
            cb = cb if wrap is None else wrap(node.resolve_topic_name(topic), cb)
            self.doorbell = node.create_subscription(msg_type, topic, cb, qos, raw=True)
            return
        self._node = node
        self._topic = node.resolve_topic_name(topic)
        self._handler = handler
        self._on_foreign = on_foreign
        self.allowed = tuple(allowed)
        self.stats = WriterStats()
        self.pinned_gid: bytes | None = None
        self.pinned_node = ""
        self.release_after_s = release_after_s
        self.newest_only = newest_only
        self._pinned_rx_ns = 0          # receive time of the pinned writer's last message, ns
        self._names: dict[bytes, str] = {}
        self._alive: set[bytes] = set()
        self._graph_at = -1.0
        self._rcl = _Rcl.get()
        reader_qos = QoSProfile(history=qos.history, depth=READER_DEPTH,
                                reliability=qos.reliability, durability=qos.durability)
        check_is_valid_msg_type(msg_type)   # loads the type support the rcl call needs
        with node.handle:
            self._reader = _rclpy.Subscription(node.handle, msg_type, topic,
                                               reader_qos.get_c_qos_profile())
        self._ptr = ctypes.c_void_p(self._reader.pointer)
        self._buf = Uint8Array()
        if self._rcl.init(ctypes.byref(self._buf), 1024, ctypes.byref(self._rcl.allocator)):
            raise RuntimeError("rcutils_uint8_array_init failed")
        self._info = _MessageInfo()
        # byref objects made once: drain() runs per message on the control path
        self._buf_ref = ctypes.byref(self._buf)
        self._info_ref = ctypes.byref(self._info)
        doorbell_qos = QoSProfile(history=qos.history, depth=1, reliability=qos.reliability,
                                  durability=qos.durability)
        ring = self._ring if wrap is None else wrap(self._topic, self._ring)
        self.doorbell = node.create_subscription(msg_type, topic, ring, doorbell_qos, raw=True)
        from rclpy.clock import Clock, ClockType
        redrain = self._on_redrain if wrap is None else wrap(self._topic, self._on_redrain)
        self._redrain = node.create_timer(REDRAIN_S, redrain,
                                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._redrain.cancel()

    # ---- writers ---------------------------------------------------------------------------
    def _refresh_names(self) -> None:
        now = time.monotonic()
        if now - self._graph_at < GRAPH_REFRESH_S:
            return
        self._graph_at = now
        names, alive = {}, set()
        for info in self._node.get_publishers_info_by_topic(self._topic):
            gid = bytes(info.endpoint_gid[:_GID_SIZE])
            alive.add(gid)
            # A remote node's name reaches the graph after its endpoints (ROS discovery
            # info): until then rmw says _NODE_NAME_UNKNOWN_; leave it out, ask again later.
            if info.node_name != UNKNOWN_NODE_NAME:
                names[gid] = info.node_name
        self._names = names
        self._alive = alive

    def writer_name(self, gid: bytes) -> str:
        """Node name of the writer ``gid`` ('<unknown writer>' if the graph does not show it)."""
        name = self._names.get(gid)
        if name is None:
            self._refresh_names()
            name = self._names.get(gid, UNKNOWN_WRITER)
        return name

    def pinned_alive(self) -> bool:
        """The pinned writer still appears in the graph (forces a graph look-up)."""
        if self.pinned_gid is None:
            return False
        self._graph_at = -1.0
        self._refresh_names()
        # Among all endpoints, named or not yet: a writer whose name the graph does not know
        # yet is still there.
        return self.pinned_gid in self._alive

    def release(self) -> None:
        """Forget the pinned writer (the next accepted writer is pinned)."""
        self.pinned_gid = None
        self.pinned_node = ""

    # ---- taking ----------------------------------------------------------------------------
    def _ring(self, _data: bytes) -> None:
        if self.drain() == 0:
            # Nothing there yet (the doorbell's copy came first) or already taken by an
            # earlier drain: look again shortly, so a sample never waits for the next one.
            self.stats.empty_rings += 1
            if self._redrain is not None and self._redrain.is_canceled():
                self._redrain.reset()

    def _on_redrain(self) -> None:
        self._redrain.cancel()
        self.drain()

    def drain(self) -> int:
        """Take every waiting message; return how many were taken."""
        if self._closed:
            return 0
        take, ptr, buf_ref, info_ref = self._rcl.take, self._ptr, self._buf_ref, self._info_ref
        buf, info = self._buf, self._info
        n = 0
        newest: tuple[bytes, str, bytes, int] | None = None
        while True:
            ret = take(ptr, buf_ref, info_ref, None)
            if ret != _RCL_RET_OK:
                if ret != _RCL_RET_TAKE_FAILED:
                    raise RuntimeError(f"rcl_take_serialized_message on {self._topic} "
                                       f"returned {ret}")
                if newest is not None:
                    self._deliver(*newest)
                return n
            n += 1
            gid = bytes(info.publisher_gid.data)
            rx_ns = info.received_timestamp
            pinned = self.pinned_gid
            if pinned is not None:
                if gid != pinned:
                    if self._foreign(gid, rx_ns):
                        continue
                    pinned = None
                else:
                    self._pinned_rx_ns = rx_ns
            data = ctypes.string_at(buf.buffer, buf.buffer_length)
            name = self.pinned_node if gid == pinned else self.writer_name(gid)
            if pinned is None and self.allowed and name not in self.allowed:
                if name == UNKNOWN_WRITER:
                    # Its node is not in the graph yet (discovery lags the first samples):
                    # neither pinned nor called foreign; a later sample decides.
                    self.stats.unidentified += 1
                    continue
                self._count_refusal(name)
                continue
            if self.newest_only:
                if newest is not None:
                    self.stats.superseded += 1
                newest = (data, name, gid, rx_ns)
                continue
            self._deliver(data, name, gid, rx_ns)

    def _deliver(self, data: bytes, name: str, gid: bytes, rx_ns: int) -> None:
        if self._handler(data, name, gid) and self.pinned_gid is None:
            self.pinned_gid = gid
            self.pinned_node = name
            self._pinned_rx_ns = rx_ns
            self.stats.pins += 1

    def _foreign(self, gid: bytes, rx_ns: int) -> bool:
        """A message from another writer than the pinned one, received at ``rx_ns`` (rmw's
        receive time): True when refused. Not refused when the pinned writer had been silent
        for release_after_s when it arrived, or has left the graph: the pin is released and
        this writer may take it. Silence is judged on receive times, not on when the owner
        takes the messages: after a stall of the owner's own executor, the pinned writer's
        messages queued behind this one still count."""
        name = self.writer_name(gid)
        after = self.release_after_s
        if (after is not None and rx_ns - self._pinned_rx_ns > after * 1e9) or \
                (self._graph_due() and not self.pinned_alive()):
            self.release()
            return False
        self._count_refusal(name)
        return True

    def _graph_due(self) -> bool:
        return time.monotonic() - self._graph_at >= GRAPH_REFRESH_S

    def _count_refusal(self, name: str) -> None:
        st = self.stats
        count = st.refused.get(name, 0) + 1
        st.refused[name] = count
        st.last_refused_node = name
        st.last_refused_wall = time.monotonic()
        if self._on_foreign is not None:
            self._on_foreign(name, count)

    def close(self) -> None:
        """Release the rcl reader and the buffer (before the node is destroyed)."""
        if self._closed or not self.enabled:
            return
        self._closed = True
        self._rcl.fini(ctypes.byref(self._buf))
        self._reader.destroy_when_not_in_use()
