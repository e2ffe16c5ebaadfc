"""bag_recorder's parameters (nodes/bag_recorder.py), apart from the node: the
parameters-file check of every executable lists them (common.package_parameter_names), and
the node module imports the bag libraries (rosbags, mcap: 0.4 s of every start)."""

from __future__ import annotations

from gpcleg_ros.parameters import Spec, boolean, choice, floating, integer, string, string_list

DEFAULT_TOPICS: tuple[str, ...] = ("/joint_states", "/motor_states", "/gait_reference",
                                   "/hip/command", "/knee/command", "/diagnostics")
RELIABILITY_CHOICES = ("auto", "reliable", "best_effort")
#: The storage plugins (bagio.STORAGES, which imports the bag libraries; a test checks that
#: the two agree).
STORAGE_CHOICES = ("mcap", "sqlite3")

#: Subscription queue per topic (messages). It holds what arrives between the subscription and
#: the first spin (the rest of the start-up: the parameters-file check, opening the bag; it
#: took 2.6 s when that check imported every node module, 0.1 s since), with margin for a
#: stalled machine at the fastest topic: 1 kHz /joint_states.
DEFAULT_QUEUE_DEPTH = 5000


def bag_recorder_specs() -> list[Spec]:
    """Every parameter BagRecorderNode declares (all fixed at start-up: a recording's
    topics, file and format do not change under it)."""
    ro = {"read_only": True}
    return [
        Spec("topics", list(DEFAULT_TOPICS), "topics to record (absolute names, each once)",
             string_list(), **ro),
        Spec("topic_types", [], "'/topic:pkg/msg/Type' for a topic whose type the graph does "
             "not tell (no publisher yet, or several types)", string_list(nonempty=False),
             **ro),
        Spec("output", "", "bag directory (must not exist); empty = rosbag2_<UTC date-time>",
             string(), **ro),
        Spec("storage", "mcap", "storage plugin", choice(STORAGE_CHOICES), **ro),
        Spec("bag_version", 9, "rosbag2 metadata version (8: Humble/Iron readers, 9: Jazzy)",
             integer(ge=8, le=9), **ro),
        Spec("flush_period_s", 0.5, "period of the flush that secures the recorded messages "
             "against a SIGKILL (0 = only at close)", floating(ge=0.0), unit="s", **ro),
        Spec("chunk_size_bytes", 262144, "MCAP chunk size (0 = the library's 1 MiB)",
             integer(ge=0), unit="bytes", **ro),
        Spec("fsync", False, "fsync the bag at every flush", boolean(), **ro),
        Spec("queue_depth", DEFAULT_QUEUE_DEPTH, "subscription queue per topic: covers what "
             "arrives during the recorder's start-up (1 kHz: 1000 per second)", integer(ge=1),
             unit="messages", **ro),
        Spec("reliability", "auto", "subscription reliability: auto (best_effort if any "
             "publisher offers it, else reliable), reliable or best_effort",
             choice(RELIABILITY_CHOICES), **ro),
        Spec("discovery_period_s", 0.5, "period of the search for the topics' publishers",
             floating(gt=0.0), unit="s", **ro),
        Spec("status_period_s", 1.0, "period of the /diagnostics status (0 = none)",
             floating(ge=0.0), unit="s", **ro),
    ]


#: Every parameter BagRecorderNode declares (the parameters-file check knows them from here).
PARAMETER_NAMES = tuple(s.name for s in bag_recorder_specs())
