"""The bridge's /diagnostics over real DDS: `qmlp bridge` in its own process, a policy of the test's own.

In each interface (qmlp: /qmlp/observation and /qmlp/action; robot: /joint_states and
/effort_controller/commands) and each mode (lockstep, realtime at 5x), the test's node answers
in three phases and reads the bridge's diagnostic_msgs/DiagnosticArray messages:
  good     every state answered with a valid action: OK, state running, rates and answer latency
  bad      each state answered first with a wrong-length action, then a valid one: WARN naming the rejects
  silent   no answers: every step is the watchdog's safe action: ERROR
and at SIGINT the last status (state stopped) carries the same counters as the last bridge_status.
The unit rules of the levels are tests/test_robot_interface.py's (sim_bridge.diagnostics).
"""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from sim_bridge import diagnostics as D
from sim_bridge import topics as T
from sim_bridge.layouts import layout_for
from tests.ros_helpers import qmlp_cmd

ENV = "HalfCheetah-v5"
ACT_DIM = 6
COUNTERS = ("steps", "episodes", "interrupted", "rejected", "clipped", "watchdog", "late", "missing", "dropped",
            "stale", "overruns", "unstamped")
"""bridge_status counters the diagnostics must carry with the same values"""


class Policy:
    """Answers the bridge's states by the current `phase`; keeps every /diagnostics status and bridge_status."""

    def __init__(self, domain: int, interface: str) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

        self.robot = interface == "robot"
        self.gears = layout_for(ENV).gears
        self.phase = "good"
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = n = rclpy.create_node("test_diagnostics_policy", context=self.ctx)
        self.JointState, self.Float64MultiArray, self.Dim = JointState, Float64MultiArray, MultiArrayDimension
        self.diagnostics: list[tuple[int, object]] = []  # (header stamp ns, DiagnosticStatus) of the bridge
        self.other_status_names: set[str] = set()
        self.status: list[dict] = []
        n.create_subscription(DiagnosticArray, T.DIAGNOSTICS, self._on_diagnostics, T.qos("diagnostics"))
        n.create_subscription(String, T.BRIDGE_STATUS, lambda m: self.status.append(json.loads(m.data)),
                              T.qos("latched"))
        if self.robot:
            n.create_subscription(JointState, T.JOINT_STATES, self._on_state, T.robot_qos("state"))
            self.pub = n.create_publisher(Float64MultiArray, T.EFFORT_COMMANDS, T.robot_qos("command"))
        else:
            n.create_subscription(JointState, T.OBSERVATION, self._on_state, T.qos("loop", reader=True))
            self.pub = n.create_publisher(JointState, T.ACTION, T.qos("loop"))
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(n)

    def _on_diagnostics(self, msg) -> None:
        for st in msg.status:
            if st.name.endswith(": bridge"):
                self.diagnostics.append((T.stamp_to_ns(msg.header.stamp), st))
            else:
                self.other_status_names.add(st.name)

    def _answer(self, stamp_ns: int, action: np.ndarray) -> None:
        if self.robot:
            m = self.Float64MultiArray(data=[float(x) for x in action * self.gears[: len(action)]])
            m.layout.dim = [self.Dim(label=f"stamp_ns={stamp_ns}", size=len(action), stride=len(action))]
        else:
            m = self.JointState(effort=[float(x) for x in action])
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        self.pub.publish(m)

    def _on_state(self, msg) -> None:
        stamp = T.stamp_to_ns(msg.header.stamp)
        if self.phase == "bad":
            self._answer(stamp, np.full(ACT_DIM - 1, 0.1))  # wrong length: rejected
        if self.phase in ("good", "bad"):
            self._answer(stamp, np.full(ACT_DIM, 0.1))

    def spin_until(self, pred, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.01)
            got = pred()
            if got:
                return got
        seen = [(st.level, st.message) for _, st in self.diagnostics[-5:]]
        raise AssertionError(f"no {what} within {timeout:.0f} s; the bridge's last diagnostics: {seen}")

    def latest(self, level: int, state: str = "running", text: str = "", stepping: bool = False):
        """The newest bridge status at `level` in `state` whose message contains `text` (and, if `stepping`,
        whose period had steps: not the one that may fall between the first reset and the first step), if it
        came after `self.mark` (the index where the current phase began)."""
        for _, st in reversed(self.diagnostics[self.mark:]):
            v = values(st)
            if st.level == bytes([level]) and v.get("state") == state and text in st.message \
                    and (not stepping or float(v.get("steps_per_s", 0)) > 0):
                return st
        return None

    mark = 0

    def close(self) -> None:
        self.ex.shutdown(timeout_sec=0)
        self.node.destroy_node()
        self.ctx.try_shutdown()


def values(st) -> dict[str, str]:
    return {kv.key: kv.value for kv in st.values}


@pytest.mark.ros
@pytest.mark.timeout(120)
@pytest.mark.parametrize(("interface", "mode"), [
    ("qmlp", "lockstep"), pytest.param("qmlp", "realtime", marks=pytest.mark.timing),
    ("robot", "lockstep"), pytest.param("robot", "realtime", marks=pytest.mark.timing)])
def test_bridge_publishes_diagnostics(procs, interface, mode):
    answers = "commands" if interface == "robot" else "actions"
    pol = Policy(procs.domain, interface)
    try:
        bridge = procs.start(qmlp_cmd("bridge", "--env", ENV, "--max-episode-steps", "300", "--ros-args",
                                      "-p", f"interface:={interface}", "-p", f"mode:={mode}", "-p", "rate_factor:=0.2",
                                      "-p", "watchdog_timeout:=0.1", "-p", "seed:=3"), "bridge")
        # --- good: OK while stepping, with the rates and the answer latency ---------------------------------
        ok = pol.spin_until(lambda: bridge.alive() and pol.latest(D.OK, stepping=True), 60,
                            "OK status while stepping")
        v = values(ok)
        assert ok.name == "sim_bridge: bridge" and ok.hardware_id == ENV, (ok.name, ok.hardware_id)
        assert (v["mode"], v["interface"], v["env"]) == (mode, interface, ENV), v
        assert ("command_interface" in v) == (interface == "robot"), v
        assert float(v["steps_per_s"]) > 0 and float(v[f"{answers}_per_s"]) > 0, (ok.message, ok.values)
        assert int(v[answers]) > 0 and int(v["watchdog"]) == 0 and int(v["rejected"]) == 0, v
        assert 0 < float(v["answer_latency_ms_p50"]) <= float(v["answer_latency_ms_p99"]) \
            <= float(v["answer_latency_ms_max"]), v
        assert ("period_error_ms_p99" in v and "within_1ms" in v) == (mode == "realtime"), v
        assert set(COUNTERS) <= set(v), set(COUNTERS) - set(v)
        # --- bad: a rejected action before each valid one: WARN naming them --------------------------------
        pol.phase, pol.mark = "bad", len(pol.diagnostics)
        warn = pol.spin_until(lambda: pol.latest(D.WARN, text="rejected"), 30, "WARN naming the rejected")
        assert int(values(warn)["rejected"]) > 0, values(warn)
        # --- silent: every step the watchdog's: ERROR ----------------------------------------------------------
        pol.phase, pol.mark = "silent", len(pol.diagnostics)
        err = pol.spin_until(lambda: pol.latest(D.ERROR, text="all watchdog"), 30, "ERROR: every step the watchdog's")
        assert err.message.startswith(f"no valid {answers}: "), err.message
        # --- the last status at exit: the bridge_status counters, stamped with the sim time --------------------
        bridge.signal(signal.SIGINT)
        pol.mark = len(pol.diagnostics)
        last = pol.spin_until(lambda: pol.latest(D.OK, state="stopped")
                              and pol.status and pol.status[-1]["state"] == "stopped", 30, "the last status")
        assert bridge.wait(15) == 0, bridge.output()[-2000:]
        last = pol.latest(D.OK, state="stopped")
        st, v = pol.status[-1], values(last)
        assert {k: int(v[k]) for k in COUNTERS} == {k: st[k] for k in COUNTERS}, (v, st)
        stamp_ns = next(s for s, x in reversed(pol.diagnostics) if x is last)
        assert stamp_ns == round(st["sim_time"] * 1e9) and float(v["sim_time"]) == pytest.approx(st["sim_time"], rel=1e-5)
        assert last.message == "stopped: not stepping", last.message
    finally:
        pol.close()


def test_fallback_and_idle_rules_without_dds():
    r = D.Reporter("b: bridge", "actions", "steps", ("rejected", "watchdog"), idle="not stepping", fallback="watchdog")
    counts = {"steps": 0, "actions": 0, "rejected": 0, "watchdog": 0}
    assert r.report(0.0, "waiting", False, counts).message == "waiting: not stepping"
    some = r.report(1.0, "running", True, counts | {"steps": 10, "actions": 5, "watchdog": 5})
    assert some.level == D.WARN and some.message == "5 watchdog in the last 1.0 s", some.message
    every = r.report(2.0, "running", True, counts | {"steps": 20, "actions": 5, "watchdog": 15, "rejected": 2})
    assert every.level == D.ERROR, every.message
    assert every.message == "no valid actions: 10 steps in the last 1.0 s, all watchdog; 2 rejected, 10 watchdog"
    with pytest.raises(ValueError, match="fallback 'late' must be one of the problems"):
        D.Reporter("b", "actions", "steps", ("rejected",), fallback="late")
    w = D.Window(4)
    assert w.percentiles() == {}
    for x in (0.001, 0.002, 0.003, 0.004, 0.010):  # the oldest (1 ms) falls out of the window
        w.add(x)
    assert w.percentiles()["max"] == pytest.approx(10.0) and w.percentiles()["p50"] == pytest.approx(3.5)
