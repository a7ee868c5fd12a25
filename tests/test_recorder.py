"""The recorder over real DDS: `qmlp record` in its own process, known messages published here.

Checks what issue 6 promises: nothing lost at lockstep rates (counts and contents equal what
was sent), full schemas, rosbag2 channel metadata, metadata.yaml agreeing with the file, run
metadata from --meta and the latched topics, SIGINT/SIGTERM finishing the bag, and after
SIGKILL every message older than about a second recoverable with `qmlp bag recover`.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from qmlp_ros.bag import metadata as md
from qmlp_ros.bag.reader import BagError, iter_messages, read_run_metadata, read_summary
from qmlp_ros.recorder import default_topics
from sim_bridge import topics as T
from tests.ros_helpers import qmlp_cmd, wait_for
from tests.test_bag import SAMPLE, record_kinds

LOOP = (T.OBSERVATION, T.ACTION, T.STEP, T.JOINT_STATES)
RECORDED = tuple(t for t in T.TOPICS if t.name in default_topics())
"""what the recorder records by default: the contract's topics but its own status"""


PUBLISHER_DEPTH = 1000


def publisher_qos(kind: str):
    """The contract's QoS with at least PUBLISHER_DEPTH of history.

    A reliable KEEP_LAST writer can repair a lost sample only while it still holds it: with
    depth 100, a recorder descheduled for ~0.1 s (2 cores, load 4-6) lost 60-4,000 of
    15,000-45,000 messages at 1,000-3,000 steps/s. The loop topics' contract depth (5000,
    sim_bridge/topics.py) is above this floor now; the floor still deepens the latched and
    event writers of these tests.
    """
    q = T.qos(kind)
    q.depth = max(q.depth, PUBLISHER_DEPTH)
    return q


class Publisher:
    """The project's topics with their contract QoS, published from this test process (raw CDR)."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("test_publisher", context=self.ctx, start_parameter_services=False)
        cls = {"sensor_msgs/msg/JointState": JointState, "std_msgs/msg/String": String,
               "rosgraph_msgs/msg/Clock": Clock, "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray}
        self.pubs = {t.name: self.node.create_publisher(cls[t.type], t.name, publisher_qos(t.qos)) for t in RECORDED}
        self.sent = dict.fromkeys(self.pubs, 0)

    def wait_matched(self, names=LOOP, timeout=20.0):
        wait_for(lambda: all(self.pubs[n].get_subscription_count() > 0 for n in names), timeout,
                 what="the recorder's subscriptions")
        # Our writers seeing the recorder's readers does not mean its readers have matched our
        # writers yet: samples sent in between were measured lost (first ones, and a block of
        # 100 = the writers' depth). A grace period lets discovery finish on both sides.
        time.sleep(1.0)

    def publish(self, name, data: bytes):
        self.pubs[name].publish(data)
        self.sent[name] += 1

    def wait_all_acked(self, timeout=15.0):
        """Until the recorder's readers have acknowledged every sample our writers still hold.

        On a loaded machine a sample lost in transport is repaired only after the writer's next
        heartbeat: signalling the recorder before that tests DDS timing, not the recorder.
        Samples the writers no longer hold (history overflow) stay missing, and count as lost."""
        from rclpy.duration import Duration

        for name, pub in self.pubs.items():
            assert pub.wait_for_all_acked(Duration(seconds=timeout)), f"{name}: not acknowledged in {timeout} s"

    def close(self):
        self.node.destroy_node()
        self.ctx.try_shutdown()


def step_messages(k: int) -> dict[str, bytes]:
    """One lockstep step's messages, built from k so that contents can be checked."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    out = {}
    for i, name in enumerate(LOOP):
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = k // 1000, (k % 1000) * 1_000_000
        m.position = [float(k), float(i)] + [0.25] * 15
        m.effort = [-float(k)] * 6
        out[name] = serialize_message(m)
    c = Clock()
    c.clock.sec, c.clock.nanosec = k // 1000, (k % 1000) * 1_000_000
    out[T.CLOCK] = serialize_message(c)
    return out


def string_msg(value) -> bytes:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    return serialize_message(String(data=json.dumps(value)))


def run_steps(pub: Publisher, steps: int, rate: float, start: int = 0, stop_after=None) -> list[float]:
    """Publish `steps` steps at `rate` steps/s, or for `stop_after` s from the first; returns each step's send time
    (monotonic). The messages are made before the clock starts (seconds of work on a loaded machine)."""
    prepared = [step_messages(k) for k in range(start, start + steps)]
    sent_at = []
    t0 = time.monotonic()
    stop_at = None if stop_after is None else t0 + stop_after
    for j, msgs in enumerate(prepared):
        if stop_at is not None and time.monotonic() >= stop_at:
            break
        for name, data in msgs.items():
            pub.publish(name, data)
        sent_at.append(time.monotonic())
        target = t0 + (j + 1) / rate
        while time.monotonic() < target:
            pass
    return sent_at


@pytest.fixture
def publisher(ros_domain):
    p = Publisher()
    try:
        yield p
    finally:
        p.close()


def missing_steps(bag, names=LOOP, steps=0) -> dict[str, list[int]]:
    """Per topic, the step indices sent but not in the bag (for failure messages)."""
    out = {}
    for name in names:
        got = {int(m.msg.position[0]) for m in iter_messages(bag, topics=[name])}
        miss = sorted(set(range(steps)) - got)
        if miss:
            out[name] = miss[:5] + (["..."] + miss[-3:] if len(miss) > 5 else [])
    return out


def start_recorder(procs, bag, *extra):
    return procs.start(qmlp_cmd("record", "--out", str(bag), *extra), name="recorder")


def recorded_line(proc) -> dict:
    line = next(ln for ln in proc.output().splitlines() if ln.startswith("recorded: "))
    return json.loads(line[len("recorded: "):])


@pytest.mark.ros
@pytest.mark.timeout(90)
def test_record_lockstep_rate_nothing_lost_sigint(procs, publisher, tmp_path):
    bag = tmp_path / "run"
    rec = start_recorder(procs, bag, "--meta", "env=HalfCheetah-v5", "--meta", "seed=7", "--meta", "mode=lockstep")
    publisher.wait_matched()
    publisher.publish(T.PERTURBATIONS, string_msg({"action_noise": 0.1}))
    publisher.publish(T.ACTIVE_POLICY, string_msg({"path": "p.qmlp", "sha256": "ab" * 32, "since_step": 0}))
    publisher.publish(T.EPISODE, string_msg({"event": "start", "episode": 0}))
    steps, rate = 3000, 1500.0
    sent_at = run_steps(publisher, steps, rate)
    achieved = (len(sent_at) - 1) / (sent_at[-1] - sent_at[0])
    publisher.publish(T.ACTIVE_POLICY, string_msg({"path": "q.qmlp", "sha256": "cd" * 32, "since_step": 3000}))
    publisher.publish(T.EPISODE, string_msg({"event": "end", "episode": 0, "return": 1.0}))
    publisher.wait_all_acked()
    time.sleep(0.2)  # delivered to the recorder's readers: let it take them
    rec.signal(signal.SIGINT)
    assert rec.wait(30) == 0, rec.output()
    sent = {k: v for k, v in publisher.sent.items() if v}

    # --- counts: the recorder's own, the file's, metadata.yaml's, all equal what was sent ----
    assert recorded_line(rec)["counts"] == {t.name: publisher.sent[t.name] for t in RECORDED}, \
        f"lost at {achieved:.0f} steps/s: {missing_steps(bag, steps=steps)}"
    s = read_summary(bag)
    assert {k: v for k, v in s.counts().items() if v} == sent
    meta = md.load(bag)
    assert meta.counts() == s.counts() and meta.message_count == s.message_count
    assert meta.starting_time_ns == s.start_ns and meta.duration_ns == s.end_ns - s.start_ns
    assert {t.name for t in s.topics} == {t.name for t in RECORDED}  # silent topics are listed too

    # --- contents, decoded by mcap_ros2 from the bag's own schemas -----------------------------
    seen = {n: [] for n in LOOP}
    for m in iter_messages(bag, topics=list(LOOP)):
        seen[m.topic].append((m.msg.position[0], m.msg.position[1], m.msg.effort[0], m.msg.header.stamp.nanosec))
    for i, name in enumerate(LOOP):
        assert seen[name] == [(float(k), float(i), -float(k), (k % 1000) * 1_000_000) for k in range(steps)]
    clocks = [m.msg.clock.sec * 1000 + m.msg.clock.nanosec // 1_000_000 for m in iter_messages(bag, [T.CLOCK])]
    assert clocks == list(range(steps))

    # --- rosbag2's format: schemas, channel metadata, records like the sample's -----------------
    js = next(t for t in s.topics if t.name == T.STEP)
    assert js.type == "sensor_msgs/msg/JointState" and js.schema_encoding == "ros2msg"
    assert js.serialization_format == "cdr" and js.type_hash.startswith("RIHS01_")
    assert js.offered_qos_profiles and js.offered_qos_profiles[0]["reliability"] == 1  # reliable, as offered
    latched = next(t for t in s.topics if t.name == T.ACTIVE_POLICY)
    assert latched.offered_qos_profiles[0]["durability"] == 1  # transient local
    ours, sample = record_kinds(s.files[0]), record_kinds(next(SAMPLE.glob("*.mcap")))
    assert sample["records"] <= ours["records"] and ours["channel_keys"] == sample["channel_keys"]
    from mcap.reader import make_reader

    with open(s.files[0], "rb") as f:
        schema_text = next(sc for sc in make_reader(f).get_summary().schemas.values()
                           if sc.name == "sensor_msgs/msg/JointState").data.decode()
    assert "MSG: std_msgs/Header" in schema_text and "MSG: builtin_interfaces/Time" in schema_text

    # --- run metadata: --meta, the project, and what the latched topics said -------------------
    run = read_run_metadata(bag)
    assert (run["env"], run["seed"], run["mode"]) == ("HalfCheetah-v5", 7, "lockstep")
    assert run["policy_sha256"] == ["ab" * 32, "cd" * 32]
    assert run["perturbations_published"] == {"action_noise": 0.1}
    assert run["git_revision"] and run["project_version"]
    assert run["recorded_counts"] == recorded_line(rec)["counts"]
    print(f"lossless at {achieved:.0f} steps/s ({achieved * len(step_messages(0)):.0f} msg/s)")


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_sigterm_finishes_bag(procs, publisher, tmp_path):
    bag = tmp_path / "term"
    rec = start_recorder(procs, bag, "--topics", *LOOP)
    publisher.wait_matched()
    run_steps(publisher, 500, 1000.0)
    publisher.wait_all_acked()
    time.sleep(0.2)
    rec.signal(signal.SIGTERM)
    assert rec.wait(30) == 0, rec.output()
    assert read_summary(bag).counts() == {n: 500 for n in LOOP} == md.load(bag).counts(), missing_steps(bag, steps=500)


@pytest.mark.timing
@pytest.mark.ros
@pytest.mark.timeout(90)
def test_sigkill_loses_at_most_the_last_second(procs, publisher, tmp_path):
    bag = tmp_path / "killed"
    rec = start_recorder(procs, bag, "--topics", *LOOP)
    publisher.wait_matched()
    # publish for 3 s, then kill
    sent_at = run_steps(publisher, 6000, 1000.0, stop_after=3.0)
    rec.signal(signal.SIGKILL)
    killed = time.monotonic()
    rec.wait(10)
    with pytest.raises(BagError, match="recover"):
        read_summary(bag)
    out = subprocess.run(qmlp_cmd("bag", "recover", str(bag), "--json"), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    steps_in_bag = {int(m.msg.position[0]) for m in iter_messages(bag, topics=[T.STEP])}
    old_enough = [k for k, t in enumerate(sent_at) if t < killed - 1.0]
    assert old_enough and set(old_enough) <= steps_in_bag
    for name in LOOP:  # every topic, not just one: whole steps up to the last flush
        assert res["counts"][name] >= len(old_enough)
    last = max(steps_in_bag)
    print(f"recovered {res['messages']} of {4 * len(sent_at)} messages; "
          f"lost window {killed - sent_at[last]:.2f} s before the kill")
    assert killed - sent_at[last] <= 1.0
