"""The recorder: the loop's topics into a rosbag2-compatible bag, losing nothing.

`qmlp record [--topics T ...] [--out DIR] [--meta KEY=VALUE ...] [--min-free-mb MB] [--ros-args ...]`

Subscribes raw (the CDR bytes go to the file as received, never deserialised) to the
chosen topics, by default every topic of sim_bridge.topics.TOPICS but its own status and those of
its ROBOT_TOPICS (/odom, /effort_controller/commands, /diagnostics), and
writes them with qmlp_ros.bag.writer.BagWriter (layout: qmlp_ros/bag/__init__.py). Topics
outside the contract are subscribed when they appear on the graph, with the type they are
published with.

| topics            | subscription QoS                       | why                                              |
|-------------------|----------------------------------------|--------------------------------------------------|
| loop, clock       | reliable, volatile, keep last `depth`  | as the publishers offer; `depth` (10,000) rides   |
|                   |                                        | out seconds of a descheduled recorder at 1 kHz   |
| latched, events   | reliable, transient local, keep last `depth` | a late recorder still gets the current value and past episode events |
| robot: state, command, diagnostics | reliable, volatile, keep last `depth` | as loop; matches reliable and best-effort publishers |
| not in contract   | reliable, volatile, keep last `depth`  | matches reliable and best-effort publishers      |

Recording guarantees:
- **Nothing lost at lockstep rates.** The standalone process does not use an rclpy executor:
  it waits on all subscriptions in one wait set and, when woken, takes every queued message
  of every topic (`take_message`, C) before waiting again; per message the Python work is a
  dict lookup and `mcap` appending a record. Measured on 2 cores at load 4-6, 5 topics per
  step: no loss at 1,000, 2,000 and 3,000 steps/s (15,000 msg/s) when the publishers keep
  1,000 messages of history; with the contract's depth 100 a descheduled recorder lost up
  to 9 % (the writers had already dropped what DDS would have repaired). The rclpy
  SingleThreadedExecutor lost half the messages at 30,000 msg/s where this loop lost none.
- **A SIGKILL loses at most `flush_period` (0.5 s).** The chunk in progress is closed and
  written to the OS at least that often; `qmlp bag recover` rebuilds the summary after a kill.
- **SIGINT and SIGTERM finish the bag.** Queued messages are drained, then the summary,
  statistics, final metadata records and metadata.yaml are written; exit status 0.
- **A full disk is an expected end, not a crash.** Below, "T" is the sim time of the last
  /clock message on disk, and every line is also the `reason` of the last status.

| what happens | the recorder | exit |
|---|---|---|
| free space on the bag's file system falls below `min_free_mb` (checked at every flush) | stops taking messages, finishes the bag (it still has room): `free space on the file system of DIR fell below min_free_mb (100 MB) ...: stopped recording (N messages, up to sim time T s; the bag is finished)` | 4 |
| less than `min_free_mb` free at start | records nothing: `only F MB free on the file system of DIR, below min_free_mb ...` | 4 |
| a write or flush refused: ENOSPC, EDQUOT, EFBIG (a file-size limit), EIO | stops writing; the file is cut back to its last whole chunk, the writer's space reserve is freed (bag/writer.py): `no space left on device writing DIR (N messages, up to sim time T s, recoverable with qmlp bag recover DIR)`; `qmlp bag recover DIR` finishes it in place even on the full disk | 3 |

  `min_free_mb` 0 turns the check off (then only a refused write stops it). Everything up to the
  last flush is kept: at most `flush_period` of messages is lost to a refused write, none to the
  min_free_mb stop.

Status, `/qmlp/recorder_status` (std_msgs/String, latched, JSON; at start, every
STATUS_PERIOD_S and at exit): state (`recording`, `done`, `low_space`, `storage_error`), bag,
messages (taken), durable_messages (whole on disk), sim_time (of the last /clock on disk),
free_mb, min_free_mb, and at the end reason (the line above, '' for `done`), recoverable,
exit_status. The last one is sent before the process exits and waited for (1 s), so `qmlp sim`
can say why the recorder stopped without reading its log.

Run metadata (MCAP metadata record `qmlp_run`, and `custom_data` of metadata.yaml with a
`qmlp.` prefix): the `--meta` pairs; `project_version`, `git_revision`, `recorder_started`;
and, taken from the latched topics as they arrive: `active_policies` (every message of
/qmlp/active_policy), `policy_sha256` (their distinct sha256s), `perturbations_published`,
`bridge_status` (the last of each), `env`/`seed`/`mode` if the bridge states them and
`--meta` did not; at close `recorded_counts` (messages per topic).

At exit it prints the per-topic counts (its own) and a line `recorded: {json}`; a recorder that
stopped early prints its reason last (`qmlp record: <reason>`) and exits with the status above.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.node import Node

from sim_bridge import topics as contract

from .bag import qos_yaml, schema
from .bag.metadata import BagMetadata
from .bag.space import DEFAULT_MIN_FREE_MB, free_mb
from .bag.writer import BagWriter, StorageError

DEFAULT_DEPTH = 10_000
FLUSH_PERIOD_S = 0.5
GRAPH_POLL_S = 1.0
STATUS_PERIOD_S = 1.0
EXIT_STORAGE_ERROR = 3
"""exit status: the file system refused a write (ENOSPC, EDQUOT, EFBIG, EIO); the bag is recoverable"""
EXIT_LOW_SPACE = 4
"""exit status: free space below min_free_mb (at start: nothing recorded; later: the bag is finished)"""
_JSON_TOPICS = (contract.ACTIVE_POLICY, contract.PERTURBATIONS, contract.BRIDGE_STATUS, contract.EPISODE)


@dataclass
class _Topic:
    name: str
    type: str = ""
    kind: str = ""
    """QoS key of the contract, '' for other topics"""
    sub: Any = None
    msg_class: Any = None
    channel: int | None = None
    count: int = 0
    is_json: bool = False


@dataclass
class _Latched:
    """What the recorder learns from the latched/event topics, for the run metadata."""

    active_policies: list[Any] = field(default_factory=list)
    values: dict[str, Any] = field(default_factory=dict)


def subscription_qos(kind: str, depth: int):
    """The recorder's QoS for a contract QoS kind ('' for topics outside the contract)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    transient = kind in ("latched", "events")
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


class RecordingStopped(Exception):
    """The recorder stopped before it was asked to: str() is the one-line reason, `exit_status` its status."""

    def __init__(self, reason: str, exit_status: int, recoverable: bool = False) -> None:
        super().__init__(reason)
        self.exit_status, self.recoverable = exit_status, recoverable


def default_topics() -> list[str]:
    """What `qmlp record` records by default: every contract topic but the recorder's own status, then the
    robot interface's (/odom, /effort_controller/commands, /diagnostics; /joint_states is both)."""
    names = [t.name for t in contract.TOPICS if t.name != contract.RECORDER_STATUS]
    return names + [t.name for t in contract.ROBOT_TOPICS if t.name not in names]


def _sim_time(clock_cdr: bytes | None) -> float | None:
    if clock_cdr is None:
        return None
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock

    c = deserialize_message(clock_cdr, Clock).clock
    return c.sec + c.nanosec * 1e-9


class Recorder:
    """Subscriptions of one node into one BagWriter.

    Composable: each subscription also has a callback, so the recorder runs in any rclpy
    executor (`Recorder(node, bag, use_timer=True)`, then spin); `run_loop()` is the faster
    standalone way the `qmlp record` process uses.
    """

    def __init__(self, node, bag: BagWriter, topic_names: list[str] | None = None, depth: int = DEFAULT_DEPTH,
                 flush_period: float = FLUSH_PERIOD_S, use_timer: bool = False, min_free_mb: float = 0.0) -> None:
        """`min_free_mb` > 0: at every flush, if the bag's file system has less free space, stop
        (`low_space` is set and `run_loop` ends; the bag can still be closed). 0: no check."""
        self.node, self.bag, self.depth, self.flush_period = node, bag, depth, flush_period
        self.min_free_mb = min_free_mb
        self.low_space: RecordingStopped | None = None
        """set by flush() once free space fell below min_free_mb: take no more messages, close the bag"""
        self.free_mb: float | None = None
        """free space at the last check (None: never checked)"""
        self._last_clock: bytes | None = None
        self.durable_clock: bytes | None = None
        """the last /clock message whole on disk (at the last flush that completed)"""
        names = list(topic_names) if topic_names else default_topics()
        self.requested = list(topic_names or [])
        """the topics asked for by name (empty: the default ones)"""
        self.topics: list[_Topic] = []
        for name in dict.fromkeys(names):
            try:
                spec = contract.topic(name)
                t = _Topic(name, spec.type, spec.qos)
            except KeyError:
                t = _Topic(name)
            t.is_json = name in _JSON_TOPICS
            self.topics.append(t)
            if t.type:
                self._subscribe(t)
        self.latched = _Latched()
        self._clock_idx = next((i for i, t in enumerate(self.topics) if t.name == contract.CLOCK), -1)
        self.started = time.monotonic()
        self._last_flush = time.monotonic()
        self._last_graph_poll = 0.0
        if use_timer:
            node.create_timer(flush_period, self.flush)
            node.create_timer(GRAPH_POLL_S, self.resolve_pending)

    # --- subscriptions --------------------------------------------------------------------
    def _subscribe(self, t: _Topic) -> None:
        t.msg_class = schema.message_class(t.type)
        idx = self.topics.index(t)
        t.sub = self.node.create_subscription(t.msg_class, t.name, lambda data, info: self.on_message(idx, data, info),
                                              subscription_qos(t.kind, self.depth), raw=True)

    @property
    def pending(self) -> list[str]:
        """Requested topics not yet on the graph (their type is unknown until a publisher appears)."""
        return [t.name for t in self.topics if t.sub is None]

    def resolve_pending(self) -> bool:
        """Subscribe to requested topics that have appeared; True if any was added."""
        self._last_graph_poll = time.monotonic()
        if not self.pending:
            return False
        types = dict(self.node.get_topic_names_and_types())
        added = False
        for t in self.topics:
            if t.sub is None and types.get(t.name):
                t.type = types[t.name][0]
                try:
                    self._subscribe(t)
                    added = True
                except schema.SchemaError as e:
                    self.node.get_logger().error(f"cannot record {t.name}: {e}")
                    t.type = ""
        return added

    # --- the per-message path: keep it tiny -----------------------------------------------
    def on_message(self, idx: int, data: bytes, info: dict) -> None:
        t = self.topics[idx]
        if t.channel is None:
            t.channel = self._open_channel(t)
        log_time = info.get("received_timestamp") or time.time_ns()
        self.bag.write(t.channel, data, log_time, info.get("source_timestamp") or log_time,
                       info.get("publication_sequence_number") or 0)
        t.count += 1
        if idx == self._clock_idx:
            self._last_clock = data
        elif t.is_json:
            self._note_json(t, data)

    def _open_channel(self, t: _Topic) -> int:
        # The offers of the publishers known now (rosbag2 records the same: one map per publisher).
        offers = [qos_yaml.profile_dict(i.qos_profile) for i in self.node.get_publishers_info_by_topic(t.name)]
        if not offers and t.kind:
            qos = contract.qos(t.kind) if t.kind in contract.QOS_DOC else contract.robot_qos(t.kind)
            offers = [qos_yaml.profile_dict(qos)]
        return self.bag.add_topic(t.name, t.type, offers)

    def _note_json(self, t: _Topic, data: bytes) -> None:
        from rclpy.serialization import deserialize_message

        try:
            value = json.loads(deserialize_message(data, t.msg_class).data)
        except (ValueError, AttributeError, TypeError):
            return
        if t.name == contract.ACTIVE_POLICY:
            self.latched.active_policies.append(value)
        elif t.name == contract.PERTURBATIONS:
            self.latched.values["perturbations_published"] = value
        elif t.name == contract.BRIDGE_STATUS:
            self.latched.values["bridge_status"] = value
        if isinstance(value, dict) and t.name in (contract.BRIDGE_STATUS, contract.EPISODE):
            for key in ("env", "seed", "mode"):
                if key in value:
                    self.latched.values.setdefault(key, value[key])

    # --- flushing and closing -------------------------------------------------------------
    def flush(self) -> None:
        """Flush the chunk (StorageError if the file system refuses it), then check free space."""
        clock = self._last_clock
        self.bag.flush()
        self.durable_clock = clock
        self._last_flush = time.monotonic()
        if self.min_free_mb > 0 and self.low_space is None:
            self.free_mb = free_mb(self.bag.dir)
            if self.free_mb < self.min_free_mb:
                self.low_space = RecordingStopped(
                    f"free space on the file system of {self.bag.dir} fell below min_free_mb ({self.min_free_mb:g} MB): "
                    f"{self.free_mb:.1f} MB left; stopped recording ({self.extent()}; the bag is finished)",
                    EXIT_LOW_SPACE)

    def extent(self) -> str:
        """'N messages, up to sim time T s': what is whole on disk as of the last flush."""
        n = self.bag.durable.messages
        t = _sim_time(self.durable_clock)
        return f"{n} messages" + (f", up to sim time {t:.3f} s" if t is not None else "")

    def sim_time(self) -> float | None:
        """Sim time of the last /clock message whole on disk."""
        return _sim_time(self.durable_clock)

    def counts(self) -> dict[str, int]:
        return {t.name: t.count for t in self.topics}

    def close(self) -> BagMetadata:
        """Register topics that got no message (so the bag lists them; of the robot interface's topics, only
        those given by name: a qmlp-interface run has no /odom or commands), add run metadata, finish.

        StorageError if the file system refuses it (the bag is then recoverable)."""
        self.flush()
        quiet_ok = set(self.requested) | {t.name for t in contract.TOPICS}
        for t in self.topics:
            if t.channel is None and t.type and t.name in quiet_ok:
                t.channel = self._open_channel(t)
        run: dict[str, Any] = {}
        if self.latched.active_policies:
            run["active_policies"] = self.latched.active_policies
            shas = [p.get("sha256") for p in self.latched.active_policies if isinstance(p, dict) and p.get("sha256")]
            run["policy_sha256"] = list(dict.fromkeys(shas))
        for k, v in self.latched.values.items():
            if k not in self.bag.run_metadata:
                run[k] = v
        run["recorded_counts"] = {k: n for k, n in self.counts().items()
                                  if n or k in quiet_ok}  # the topics the bag lists
        self.bag.update_run_metadata(run)
        return self.bag.close()

    # --- the standalone loop --------------------------------------------------------------
    def drain(self) -> int:
        """Take every queued message of every subscription; returns how many."""
        n = 0
        for idx, t in enumerate(self.topics):
            if t.sub is None:
                continue
            # the C handle's take_message (private rclpy API, as in sim_bridge.ros_process.Pump; pinned by
            # tests/test_ros_process.py): raw CDR bytes and the message info, with no executor in between
            take, cls = t.sub.handle.take_message, t.msg_class
            while True:
                r = take(cls, True)
                if r is None:
                    break
                self.on_message(idx, r[0], r[1])
                n += 1
        return n

    def run_loop(self, should_stop, max_wait_s: float = 0.05, on_flush: Callable[[], object] | None = None) -> None:
        """Record until should_stop() is true (or free space falls below min_free_mb), then drain what is queued.

        One wait set over all subscriptions (sim_bridge.ros_process.Pump, waiting only): one
        wake-up takes everything queued, where an executor pays its overhead per message.
        `on_flush()` runs after each flush (the node's status). StorageError (a refused write)
        ends the loop at once, with nothing drained: nothing more can be written.
        """
        from sim_bridge.ros_process import Pump

        pump = None
        while not should_stop():
            if self.low_space is not None:
                return  # what is queued now would not fit above min_free_mb: the bag is closed as it is
            now = time.monotonic()
            if now - self._last_graph_poll >= GRAPH_POLL_S and self.resolve_pending():
                pump = None
            if pump is None:
                pump = Pump(self.node, [t.sub for t in self.topics if t.sub is not None])
            pump.wait(max(0.0, min(max_wait_s, self.flush_period - (now - self._last_flush))))
            self.drain()
            if time.monotonic() - self._last_flush >= self.flush_period:
                self.flush()
                if on_flush is not None:
                    on_flush()
        # Final drain: what DDS already delivered belongs in the bag.
        quiet_since = time.monotonic()
        while time.monotonic() - quiet_since < 0.1:
            if self.drain():
                quiet_since = time.monotonic()
            else:
                time.sleep(0.01)


# --- entry point -----------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordConfig:
    out: str
    """bag directory to create (must not exist, or be empty)"""
    topics: tuple[str, ...] = ()
    """topics to record; empty: every topic of sim_bridge.topics.TOPICS"""
    meta: tuple[tuple[str, str], ...] = ()
    """run metadata pairs, stored as given"""
    depth: int = DEFAULT_DEPTH
    """subscription history depth per topic (messages)"""
    flush_period: float = FLUSH_PERIOD_S
    """seconds between chunk flushes: at most this much is lost to a SIGKILL"""
    duration: float = 0.0
    """stop after this many seconds (0: until SIGINT/SIGTERM)"""
    min_free_mb: float = DEFAULT_MIN_FREE_MB
    """stop cleanly (exit 4) when the bag's file system has less free space than this, in MB; 0: no check"""


def project_facts() -> dict[str, str]:
    """project_version and git_revision (of the checkout this code runs from, if it is one)."""
    from importlib import metadata

    try:
        version = metadata.version("qmlp-ros")
    except metadata.PackageNotFoundError:
        version = "unknown"
    try:
        root = Path(__file__).resolve().parent.parent
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        rev = (rev + ("-dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        rev = "unknown"
    return {"project_version": version, "git_revision": rev}


class RecorderNode(Node):
    """The `qmlp record` process's node: a Recorder of its own subscriptions, run by `run_loop`."""

    stop_requested = False
    """set by SIGINT/SIGTERM (run_node's handlers): the loop drains what is queued and the bag is finished"""

    def __init__(self, bag: BagWriter, cfg: RecordConfig) -> None:
        super().__init__("qmlp_recorder", start_parameter_services=False)
        try:
            self.recorder = Recorder(self, bag, list(cfg.topics), cfg.depth, cfg.flush_period,
                                     min_free_mb=cfg.min_free_mb)
            from std_msgs.msg import String

            self._String = String
            self.pub_status = self.create_publisher(String, contract.RECORDER_STATUS, contract.qos("latched"))
        except BaseException:
            self.destroy_node()
            raise
        self.deadline = time.monotonic() + cfg.duration if cfg.duration > 0 else None
        self.meta: BagMetadata | None = None
        self.stopped: RecordingStopped | None = None
        """why the recorder stopped by itself (set by run or close); None: it was asked to"""
        self._next_status = 0.0
        self.publish_status("recording")

    # --- status -----------------------------------------------------------------------------
    def status(self, state: str) -> dict[str, Any]:
        """The /qmlp/recorder_status JSON (module docstring)."""
        r = self.recorder
        out: dict[str, Any] = {"state": state, "bag": str(r.bag.dir), "messages": sum(t.count for t in r.topics),
                               "durable_messages": r.bag.durable.messages, "sim_time": r.sim_time(),
                               "free_mb": None if r.free_mb is None else round(r.free_mb, 1),
                               "min_free_mb": r.min_free_mb}
        if state != "recording":
            out |= {"reason": str(self.stopped) if self.stopped else "",
                    "recoverable": bool(self.stopped and self.stopped.recoverable),
                    "exit_status": self.stopped.exit_status if self.stopped else 0}
        return out

    def publish_status(self, state: str) -> None:
        self.pub_status.publish(self._String(data=json.dumps(self.status(state))))
        self._next_status = time.monotonic() + STATUS_PERIOD_S

    def _on_flush(self) -> None:
        if time.monotonic() >= self._next_status:
            self.publish_status("recording")

    # --- the loop and the end ---------------------------------------------------------------
    def run(self) -> int:
        deadline = self.deadline
        try:
            self.recorder.run_loop(lambda: self.stop_requested or (deadline is not None and time.monotonic() >= deadline),
                                   on_flush=self._on_flush)
        except StorageError as e:
            self.stopped = self._storage_stop(e)
        if self.stopped is None and self.recorder.low_space is not None:
            self.stopped = self.recorder.low_space
        return self.stopped.exit_status if self.stopped else 0

    def _storage_stop(self, e: StorageError) -> RecordingStopped:
        return RecordingStopped(f"{e} ({self.recorder.extent()}, recoverable with qmlp bag recover {e.bag_dir})",
                                EXIT_STORAGE_ERROR, recoverable=True)

    def close(self) -> None:
        """Finish the bag (summary, statistics, metadata) if it can still be written; publish the last status.

        A refused write while finishing is a storage stop like one while recording (the bag is then
        recoverable); either way the file is closed and the last status goes out."""
        bag = self.recorder.bag
        try:
            if bag.failed is None:
                self.meta = self.recorder.close()
        except StorageError as e:
            self.stopped = self._storage_stop(e)
        finally:
            bag.discard()  # closes the file if an error left it open (no-op after a close)
            state = "done" if self.stopped is None else (
                "low_space" if self.stopped.exit_status == EXIT_LOW_SPACE else "storage_error")
            self.publish_status(state)
            from rclpy.duration import Duration

            self.pub_status.wait_for_all_acked(Duration(seconds=1.0))


def record(cfg: RecordConfig, ros_args: list[str] | None = None, out=print) -> BagMetadata:
    """Run the recorder until SIGINT/SIGTERM (or cfg.duration); returns the finished bag's metadata.

    The one node idiom (sim_bridge.ros_process.run_node); `ros_args`: what follows `--ros-args`.
    RecordingStopped (its reason and exit status) if it stopped by itself: a full disk, or free
    space below cfg.min_free_mb (then after the counts of the finished bag are printed).
    """
    from sim_bridge.ros_process import run_node, set_wakeup_preemption

    made: list[RecorderNode] = []

    def make() -> RecorderNode:
        if cfg.min_free_mb > 0 and (free := free_mb(cfg.out)) < cfg.min_free_mb:
            raise RecordingStopped(f"only {free:.1f} MB free on the file system of {cfg.out}, below min_free_mb "
                                   f"({cfg.min_free_mb:g} MB): nothing recorded; free space, record elsewhere or "
                                   f"lower min_free_mb", EXIT_LOW_SPACE)
        run_meta: dict[str, Any] = dict(cfg.meta) | project_facts() | {
            "recorder_started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        try:
            bag = BagWriter(cfg.out, run_metadata=run_meta)
        except StorageError as e:
            raise RecordingStopped(f"{e} (nothing recorded)", EXIT_STORAGE_ERROR) from None
        try:
            node = RecorderNode(bag, cfg)
        except BaseException:
            bag.close()
            raise
        made.append(node)
        # the recorder's timing does not matter (its queues hold seconds); woken by each message it must not
        # preempt the loop's parts on a busy machine (the policy node's publish: ros_process.set_wakeup_preemption)
        set_wakeup_preemption(False)
        out(f"recording {len(node.recorder.topics)} topics to {bag.dir}")
        return node

    argv = ["qmlp-record", "--ros-args", *ros_args] if ros_args else ["qmlp-record"]
    run_node(make, lambda node, _: node.run(), argv=argv, close=RecorderNode.close)
    node = made[0]
    if node.stopped is not None and node.meta is None:  # the bag could not be finished
        raise node.stopped
    meta = node.meta
    assert meta is not None  # close() ran, or its error propagated
    bag_dir = node.recorder.bag.dir
    counts = meta.counts()
    width = max((len(k) for k in counts), default=0)
    out(f"{bag_dir}: {meta.message_count} messages, {meta.duration_ns / 1e9:.2f} s")
    for name, n in counts.items():
        out(f"  {name:<{width}}  {n:>9}")
    out("recorded: " + json.dumps({"bag": str(bag_dir), "messages": meta.message_count, "counts": counts}))
    if node.stopped is not None:  # stopped below min_free_mb: a finished bag, but not the whole run
        raise node.stopped
    return meta
