"""Participants joining the ROS graph during a realtime run (README "Graph changes"): the damage is
bounded and nothing stale is acted on. Real processes, a ROS domain of the test's own; the joiners
are plain rclpy processes (qmlp_ros.graph_churn.Joiners: create a node, sleep, leave), stopped by
PID whatever happens.

A join can hold one process of the loop for about 333 ms (Fast DDS's shared-memory port check,
under the participant's send lock; rclpy's publish keeps the GIL meanwhile): at 100 Hz that is
about 34 steps on the held action. The bounds below are behaviour bounds for a loaded 2-core CI
machine, not a benchmark (benchmarks/loop_speed.py --graph-changes measures):
- qmlp interface, `qmlp sim --mode realtime --rate-factor 0.2` (100 Hz), 1,000 steps, 3 joins:
  no watchdog step (watchdog_timeout 2 s: on a loaded CI machine the OS can hold a process for most
  of a second; measured here at load 9: a longest step interval of 857 ms), no action
  applied that answers a newer observation or goes back to an older one than the last applied, the
  policy node's observation-to-action max, the bridge's tick error max and its longest step interval
  under 2 s, and steps without a fresh action (late + missing) at most STEPS_WITHOUT_FRESH_ACTION_MAX;
- robot interface, `control_mode timer` on the wall clock (10 ms period, max_state_age_s 50 ms),
  3 joins: every command the robot gets was handed to DDS on a state at most max_state_age_s old
  (by DDS's own source timestamp: what the node did, not how late DDS delivered it), and the
  periods are accounted for (a command, or a counted withheld/missed tick).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray

from qmlp_ros.graph_churn import Joiners
from qmlp_ros.policy_node import ControlPath
from qmlp_ros.testing import random_policy
from sim_bridge import topics
from sim_bridge.layouts import layout_for
from tests.robot_helpers import TestRobot
from tests.ros_helpers import qmlp_cmd

pytestmark = [pytest.mark.ros, pytest.mark.timing]

JOINS = 3
STEPS, EPISODES = 1000, 4
STEPS_WITHOUT_FRESH_ACTION_MAX = 300
"""of 1,000 steps at 100 Hz with 3 joins. Measured on this 2-core machine with other work on it (load 6-9):
79, 108 and 140 (32-91 of them within 1.5 s of a join; one run had a 331 ms policy-node stall); on a quiet
machine 0-3 (benchmarks/loop_speed.py, README "Graph changes"). Three 333 ms stalls are about 100 steps; the
rest is headroom for a CI machine whose two cores are busy (the loop alone then misses steps without any join)"""
GAP_MAX_MS = 2000.0


def _in_windows(log_ns: int, joins, after_s: float = 1.5) -> bool:
    return any(j.start_ns <= log_ns <= (j.end_ns or j.start_ns) + after_s * 1e9 for j in joins)


def _step_gap_max_ms(bag) -> float:
    """The longest interval between two steps of an episode, by /qmlp/step's DDS source stamps (when the bridge
    published): a publish held up inside a tick shows here (the bridge's own tick error is taken before it)."""
    from qmlp_ros.bag.reader import iter_messages

    prev, worst = None, 0.0
    for m in iter_messages(bag, topics=[topics.STEP]):
        ep = int(m.msg.position[3])
        if prev is not None and prev[1] == ep:
            worst = max(worst, (m.publish_time - prev[0]) / 1e6)
        prev = (m.publish_time, ep)
    return worst


@pytest.mark.timeout(240)
def test_participants_joining_a_realtime_run_cost_bounded_steps_and_nothing_stale(closed_loop, ros_domain, tmp_path):
    pol = random_policy(tmp_path / "p.safetensors", "HalfCheetah-v5")
    loop = closed_loop.start(pol, "HalfCheetah-v5", episodes=EPISODES, mode="realtime", rate_factor=0.2,
                             max_episode_steps=STEPS // EPISODES, watchdog_timeout=GAP_MAX_MS / 1e3, timeout=200)
    loop.wait_for_episodes(1, timeout=150)  # stepping for 2.5 s: the loop is settled
    joins = Joiners(ros_domain, n=JOINS, gap_s=1.0, alive_s=1.5).run()
    run = loop.finish()
    assert all(j.returncode == 0 and j.node_ns for j in joins), joins  # they did join the graph

    bs, ps = run.result.bridge_status, run.result.policy_status
    a = run.analysis
    flagged = [s for s in run.records.steps if s.flags & topics.FLAG_LATE]
    near = sum(_in_windows(s.log_ns, joins) for s in flagged)
    tick_max = (bs.get("period_error_ms") or {}).get("max")
    gap_max = _step_gap_max_ms(run.bag)
    lat_max = (ps.get("latency_ms") or {}).get("max")
    print(f"{JOINS} joins in {STEPS} steps at 100 Hz: late {bs['late']}, missing {bs['missing']} ({near} of the "
          f"{len(flagged)} flagged steps within 1.5 s of a join), watchdog {bs['watchdog']}, overruns "
          f"{bs.get('overruns')}, tick error max {tick_max} ms, longest step interval {gap_max:.1f} ms, policy node "
          f"obs->action max {lat_max} ms, bag latency {a.latency_ms}")
    assert bs["steps"] == STEPS and a.steps["n"] == STEPS
    assert bs["watchdog"] == 0 and a.steps["watchdog"] == 0
    # nothing stale applied: each applied action answers an observation of its own episode at or before the
    # step's, never an older one than an action already applied in the episode
    newest: dict[int, int] = {}
    for lag in run.lags:
        if lag.action_stamp_ns is None:  # no answer yet in this episode: the safe action the reset left held
            assert lag.episode not in newest and lag.flags & topics.FLAG_LATE, lag  # (missing), never stale
            continue
        assert lag.lag_steps is not None and lag.lag_steps >= 0, lag
        assert lag.action_stamp_ns >= newest.get(lag.episode, -1), lag
        newest[lag.episode] = lag.action_stamp_ns
    assert bs["late"] + bs["missing"] == len(flagged) <= STEPS_WITHOUT_FRESH_ACTION_MAX
    assert tick_max is not None and tick_max < GAP_MAX_MS and gap_max < GAP_MAX_MS
    assert lat_max is not None and lat_max < GAP_MAX_MS


@pytest.mark.timeout(180)
def test_timer_robot_mode_withholds_rather_than_acts_on_stale_states_through_joins(procs, ros_domain, tmp_path):
    env_id = "HalfCheetah-v5"
    layout = layout_for(env_id)
    period, max_age = 0.01, 0.05
    pol = random_policy(tmp_path / "p.safetensors", env_id, layout=True)
    robot = TestRobot(env_id, {}, layout.action_joints, "effort")
    try:
        # the commands as DDS hands them over: source timestamp = when the node's publish began
        taken: list[tuple[int, int]] = []  # (stamp_ns of the state answered, source_timestamp ns)
        sub = robot.node.create_subscription(Float64MultiArray, topics.EFFORT_COMMANDS, lambda m: None,
                                             topics.robot_qos("command"), callback_group=ControlPath())

        def drain() -> None:
            while (t := sub.handle.take_message(Float64MultiArray, False)) is not None:
                label = t[0].layout.dim[0].label if t[0].layout.dim else ""
                v = label.partition("stamp_ns=")[2]
                if v not in ("", "none"):
                    taken.append((int(v), t[1]["source_timestamp"]))

        node = procs.start(qmlp_cmd("policy-node", "--policy", str(pol), "--interface", "robot", "--autostart",
                                    "--control-mode", "timer", "--ros-args", "-p", f"control_period_s:={period}",
                                    "-p", f"max_state_age_s:={max_age}"), "policy_node")
        robot.wait_state("active")
        robot.connected()
        robot.core.reset(seed=0)

        def stream(seconds: float) -> None:
            end, nxt = time.monotonic() + seconds, time.monotonic()
            while time.monotonic() < end:
                if time.monotonic() >= nxt:
                    robot.publish_state()
                    nxt += period / 2
                robot.ex.spin_once(timeout_sec=max(0.0, min(0.001, nxt - time.monotonic())))
                drain()

        stream(1.0)  # warm up: the node is ticking
        st0 = robot.status[-1]
        joiners = Joiners(ros_domain, n=JOINS, gap_s=1.0, alive_s=1.5)
        th = threading.Thread(target=joiners.run, name="joiners")
        t0, t_wall0 = time.monotonic(), time.time_ns()
        th.start()
        stream(6.0)
        th.join(timeout=60)
        elapsed = time.monotonic() - t0
        n_taken = sum(1 for _, src in taken if src >= t_wall0)
        st = robot.wait(lambda: robot.status[-1]["commands"] >= st0["commands"] + 0.5 * elapsed / period
                        and robot.status[-1], 10, "status")
        assert all(j.returncode == 0 and j.node_ns for j in joiners.joins), joiners.joins

        ages = np.array([(src - stamp) / 1e9 for stamp, src in taken])
        accounted = (st["ticks"] + st["missed_ticks"]) - (st0["ticks"] + st0["missed_ticks"])
        print(f"timer {period * 1e3:g} ms, {JOINS} joins in {elapsed:.1f} s: {n_taken} commands taken; state age at "
              f"hand-over (DDS source stamp) p50 {np.median(ages) * 1e3:.2f} ms max {ages.max() * 1e3:.2f} ms; node: "
              f"ticks +{st['ticks'] - st0['ticks']}, missed +{st['missed_ticks'] - st0['missed_ticks']}, late ticks "
              f"+{st['late_ticks'] - st0['late_ticks']}, withheld_stale +{st['withheld_stale'] - st0['withheld_stale']} "
              f"(at send +{st['stale_at_send'] - st0['stale_at_send']}), late_commands {st['late_commands']}, "
              f"tick lateness {st.get('tick_lateness_ms')}, state age {st.get('state_age_ms')}")
        # never a command on a state older than max_state_age_s when the node handed it to DDS (a little
        # slack: the node judges by its clock before publishing, DDS stamps inside the publish)
        assert ages.size > 0 and ages.max() <= max_age + 0.005, sorted(ages)[-5:]
        # every period accounted for: a tick (a command, or one withheld and counted) or a counted missed tick
        assert accounted >= 0.8 * elapsed / period, (accounted, elapsed / period)
        assert st["late_commands"] <= 2 * JOINS  # at most the command in flight when DDS holds a publish
        n = len(taken)
        stream(0.5)  # after the joins: commands at the period again
        assert len(taken) - n >= 0.5 * 0.5 / period
        assert node.alive() and node.stop() == 0
    finally:
        robot.close()
