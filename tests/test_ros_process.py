"""sim_bridge.ros_process: the private rclpy API it relies on, pinned; run_node's stop and close order; the
process environment (local discovery, the project's Fast DDS profile unless the user named their own).

If an rclpy upgrade changes `_rclpy.WaitSet`, `take_message` or the names of rclpy.init's
errors, these tests fail, before any closed loop does.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

from sim_bridge.ros_process import (
    DDS_PROFILES_FILE,
    DDS_PROFILES_VARS,
    PARENT_PID_VAR,
    ROS_ARG_ERRORS,
    Pump,
    child_env,
    ensure_local_discovery,
    serve_ready,
)

NODE_SCRIPT = '''
import sys, time
from pathlib import Path
from rclpy.node import Node
from sim_bridge.ros_process import run_node

marks = Path(sys.argv[1])

class Tiny(Node):
    stop_requested = False
    def __init__(self):
        super().__init__("tiny")
        self.ticks = 0
        self.create_timer(0.01, self.tick)
    def tick(self):
        self.ticks += 1

def run(node, executor):
    marks.write_text("running\\n")
    while not node.stop_requested:
        time.sleep(0.01)
    return 3 if node.ticks else 4  # the executor's thread ran the timer

def close(node):
    with marks.open("a") as f:
        f.write(f"closed {node.stop_requested}\\n")

sys.exit(run_node(Tiny, run, argv=["tiny"], executor="thread", close=close))
'''


# --- the process environment ------------------------------------------------------------------
FASTDDS_XML_NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_the_projects_dds_profile_is_opt_in_a_100_ms_writer_heartbeat(monkeypatch):
    """What `qmlp sim` gives each part (child_env) and every node process sets before rclpy.init
    (ensure_local_discovery): FASTRTPS_DEFAULT_PROFILES_FILE, the variable the shipped Fast DDS 2.14 reads, naming
    the package's profile, whose default DataWriter heartbeat is 100 ms (Fast DDS's own: 3 s)."""
    for var in DDS_PROFILES_VARS:
        monkeypatch.delenv(var, raising=False)
    env = child_env(7)
    # opt-in: named for every process, the policy node's latched status went unheard now and then
    assert not any(v in env for v in DDS_PROFILES_VARS)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "7"
    assert not any(v in ensure_local_discovery({}) for v in DDS_PROFILES_VARS)
    root = ET.parse(DDS_PROFILES_FILE).getroot()
    assert [el.tag.split("}")[1] for el in root] == ["data_writer"], "one setting, nothing of participants"
    (writer,) = root.findall("p:data_writer", FASTDDS_XML_NS)
    assert writer.get("is_default_profile") == "true"
    period = writer.find("p:times/p:heartbeatPeriod", FASTDDS_XML_NS)
    assert period is not None
    sec, nanosec = (int(period.findtext(f"p:{k}", namespaces=FASTDDS_XML_NS) or "x") for k in ("sec", "nanosec"))
    assert (sec, nanosec) == (0, 100_000_000)


@pytest.mark.parametrize("var", DDS_PROFILES_VARS)
def test_a_users_own_dds_profiles_file_is_kept_and_ours_not_named(monkeypatch, tmp_path, var):
    for v in DDS_PROFILES_VARS:
        monkeypatch.delenv(v, raising=False)
    mine = str(tmp_path / "mine.xml")
    monkeypatch.setenv(var, mine)
    for env in (child_env(), ensure_local_discovery({var: mine})):
        assert {v: env.get(v) for v in DDS_PROFILES_VARS} == {v: mine if v == var else None for v in DDS_PROFILES_VARS}


# --- private API: names and shapes ----------------------------------------------------------
def test_rclpy_private_names_exist():
    assert callable(_rclpy.WaitSet)
    for cls in ROS_ARG_ERRORS:
        assert issubclass(cls, Exception), cls


@pytest.mark.parametrize("argv", [["x", "--ros-args", "-p"], ["x", "--ros-args", "--no-such-ros-flag"],
                                  ["x", "--ros-args", "-p", "no_assignment"]])
def test_bad_ros_args_raise_one_of_ros_arg_errors(argv):
    ctx = Context()
    with pytest.raises(ROS_ARG_ERRORS):
        rclpy.init(context=ctx, args=argv, signal_handler_options=SignalHandlerOptions.NO)
    ctx.try_shutdown()


@pytest.fixture
def node(ros_domain):
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    n = rclpy.create_node("pump_test", context=ctx, start_parameter_services=False)
    try:
        yield n
    finally:
        n.destroy_node()
        ctx.try_shutdown()


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_pump_waits_takes_and_calls_back(node):
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    got = []
    sub = node.create_subscription(String, "/pump_test", lambda m: got.append(m.data), qos)
    raw = node.create_subscription(String, "/pump_test", lambda *a: None, qos, raw=True)
    pub = node.create_publisher(String, "/pump_test", qos)
    pump = Pump(node, [sub])
    deadline = time.monotonic() + 20
    while pub.get_subscription_count() < 2:
        assert time.monotonic() < deadline, "publisher never matched its subscriptions"
        time.sleep(0.01)

    t0 = time.monotonic()
    assert pump.pump(0.2) == 0  # nothing there: waits the whole timeout, takes nothing
    assert time.monotonic() - t0 >= 0.15

    pub.publish(String(data="one"))
    pub.publish(String(data="two"))
    t0 = time.monotonic()
    n = 0
    while n < 2 and time.monotonic() - t0 < 5:
        n += pump.pump(5.0)  # returns as soon as a message is ready
    assert got == ["one", "two"] and n == 2
    assert time.monotonic() - t0 < 4.0

    # the recorder's path: Pump.wait, then take_message(raw=True) -> (CDR bytes, info dict)
    Pump(node, [raw]).wait(2.0)
    taken = raw.handle.take_message(String, True)
    assert taken is not None
    data, info = taken
    assert isinstance(data, bytes) and len(data) > 4
    assert {"source_timestamp", "received_timestamp", "publication_sequence_number"} <= set(info)
    assert raw.handle.take_message(String, True) is not None  # "two"
    assert raw.handle.take_message(String, True) is None  # nothing left: None, not an exception


@pytest.mark.ros
@pytest.mark.timeout(30)
def test_serve_ready_runs_what_is_ready_up_to_the_limit_without_waiting(node):
    ex = SingleThreadedExecutor(context=node.context)
    ex.add_node(node)
    ran = []
    guards = [node.create_guard_condition(lambda i=i: ran.append(i)) for i in range(3)]
    try:
        t0 = time.monotonic()
        assert serve_ready(ex, 4) == 0  # nothing ready: one wait of 0 s
        assert time.monotonic() - t0 < 0.5
        for g in guards:
            g.trigger()
        assert serve_ready(ex, 2) == 2 and len(ran) == 2  # the limit holds
        assert serve_ready(ex, 4) == 1 and sorted(ran) == [0, 1, 2]  # the rest, then nothing
        assert serve_ready(ex, 4) == 0

        def boom():
            raise RuntimeError("boom")

        node.create_guard_condition(boom).trigger()
        with pytest.raises(RuntimeError, match="boom"):  # as from spin_once
            serve_ready(ex, 4)
    finally:
        ex.shutdown(timeout_sec=0)


WAKEUP_SCRIPT = """
import os, threading, time
from sim_bridge.ros_process import set_wakeup_preemption
stop = threading.Event()
def policies():
    return {os.sched_getscheduler(int(t)) for t in os.listdir("/proc/self/task")}
early = threading.Thread(target=stop.wait); early.start()
assert policies() == {os.SCHED_OTHER}
assert set_wakeup_preemption(False)
late = threading.Thread(target=stop.wait); late.start()  # started after: inherits
assert policies() == {os.SCHED_BATCH}, policies()
assert set_wakeup_preemption(True)
assert policies() == {os.SCHED_OTHER}, policies()
stop.set(); early.join(); late.join()
print("ok")
"""


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling policies")
def test_set_wakeup_preemption_moves_every_thread_and_back():
    # in a child: this process's threads keep their policy
    r = subprocess.run([sys.executable, "-c", WAKEUP_SCRIPT], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parent.parent)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


# --- run_node: a real process ---------------------------------------------------------------
def _wait_for(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.ros
@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_run_node_stops_on_signal_closes_then_exits_cleanly(tmp_path, ros_domain, sig):
    script, marks = tmp_path / "tiny.py", tmp_path / "marks.txt"
    script.write_text(NODE_SCRIPT)
    p = subprocess.Popen([sys.executable, str(script), str(marks)], env=child_env(ros_domain),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        assert _wait_for(lambda: marks.exists() and "running" in marks.read_text(), 30), "node never ran"
        time.sleep(0.2)  # the timer ticks meanwhile
        os.kill(p.pid, sig)
        out, _ = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=5)
    assert p.returncode == 3, out  # run's status; 4 would mean the executor's thread never spun
    assert marks.read_text().splitlines() == ["running", "closed True"]
    assert "Exception ignored" not in out and "Traceback" not in out, out


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_run_node_stops_when_its_parent_dies(tmp_path, ros_domain):
    """QMLP_PARENT_PID names a parent that exits without cleanup: the node stops itself, in order."""
    script, marks = tmp_path / "tiny.py", tmp_path / "marks.txt"
    script.write_text(NODE_SCRIPT)
    # the parent starts the node with QMLP_PARENT_PID = its own PID, prints the node's PID, dies
    parent = ("import os, subprocess, sys\n"
              f"env = dict(os.environ, {PARENT_PID_VAR}=str(os.getpid()))\n"
              f"c = subprocess.Popen([sys.executable, {str(script)!r}, {str(marks)!r}], env=env,"
              " stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)\n"
              "print(c.pid, flush=True)\n"
              f"import time\nwhile not os.path.exists({str(marks)!r}): time.sleep(0.01)\n"
              "os._exit(0)\n")
    out = subprocess.run([sys.executable, "-c", parent], env=child_env(ros_domain), capture_output=True, text=True,
                         timeout=60).stdout
    pid = int(out.split()[0])
    try:
        gone = _wait_for(lambda: not _running(pid), 10)
        assert gone, "the node outlived its parent"
        assert marks.read_text().splitlines() == ["running", "closed True"]
    finally:
        if _running(pid):
            os.kill(pid, signal.SIGKILL)


def _running(pid: int) -> bool:
    """True while `pid` exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
