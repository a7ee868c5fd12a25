"""The bridge in lockstep over real DDS: determinism, parity with Gymnasium, clock, services.

Each test starts `qmlp bridge` as its own process in its own ROS domain; the policy side is
either tests/responder.py (another process) or a Responder in this process.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time

import gymnasium as gym
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import SetBool, Trigger

from sim_bridge import topics as T
from tests.responder import Responder
from tests.ros_helpers import qmlp_cmd, responder_cmd, wait_for

pytestmark = pytest.mark.ros
ENV, DT_NS = "HalfCheetah-v5", 50_000_000


def bridge_cmd(max_steps: int, **params) -> list[str]:
    ros = []
    for k, v in params.items():
        ros += ["-p", f"{k}:={v}"]
    return qmlp_cmd("bridge", "--env", ENV, "--max-episode-steps", str(max_steps), "--ros-args", *ros)


@pytest.fixture
def client(ros_domain):
    """make(answer, **kw) -> a Responder in this process, in the test's domain, with an executor."""
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    made = []

    def make(answer, **kw):
        node = Responder(answer, record=True, context=ctx, **kw)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        node.executor_ = ex
        made.append((node, ex))
        return node

    try:
        yield make
    finally:
        for node, ex in made:
            ex.shutdown(timeout_sec=0)
            node.destroy_node()
        ctx.try_shutdown()


def call(node, srv_type, name, request, timeout=10.0):
    cli = node.create_client(srv_type, name)
    assert cli.wait_for_service(timeout_sec=timeout), f"service {name} not available"
    fut = cli.call_async(request)
    node.executor_.spin_until_future_complete(fut, timeout_sec=timeout)
    assert fut.done(), f"no answer from {name} in {timeout} s"
    return fut.result()


def finished(bridge, timeout=60.0) -> int:
    rc = bridge.wait(timeout)
    assert rc == 0, bridge.output()[-3000:]
    return rc


# --- determinism and parity ------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_lockstep_same_seed_same_episodes_and_gymnasium_parity(procs, tmp_path):
    runs = []
    for i in range(2):
        rec = tmp_path / f"run{i}.npz"
        resp = procs.start(responder_cmd("--env", ENV, "--policy", "random",
                                          "--seed", "1", "--record", str(rec), "--exit-when-done"), f"responder{i}")
        bridge = procs.start(bridge_cmd(60, seed=5, episodes=2), f"bridge{i}")
        finished(bridge)
        assert resp.wait(20) == 0, resp.output()
        runs.append(np.load(rec))
    a, b = runs
    status = json.loads(str(a["status"]))
    assert status["state"] == "done" and status["episodes"] == 2 and status["watchdog"] == 0
    assert status["stale"] == 0 and status["rejected"] == 0
    # 2 episodes x (reset + 60 steps) observations, none lost, identical in both runs
    assert a["obs"].shape == (122, 17)
    np.testing.assert_array_equal(a["obs"], b["obs"])
    np.testing.assert_array_equal(a["obs_stamps"], b["obs_stamps"])
    assert np.all(np.diff(a["obs_stamps"]) == DT_NS)  # the clock ticks once per step and per reset

    # parity: a plain Gymnasium env fed the same seeds and the actions the responder sent
    events = json.loads(str(a["events"]))
    seeds = [e["seed"] for e in events if e["event"] == "start"]
    assert seeds == [5, 6]
    obs, acts = a["obs"], a["actions"]
    env = gym.make(ENV, max_episode_steps=60)
    i = 0
    for seed in seeds:
        o, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(obs[i], o)
        for t in range(60):
            o, *_ = env.step(acts[i + t])
            np.testing.assert_array_equal(obs[i + t + 1], o)
        i += 61
    env.close()
    # what the bridge says it applied is what was sent (no noise configured)
    np.testing.assert_array_equal(a["applied"][:60], acts[:60])


@pytest.mark.timing
# --- bad input and the watchdog ------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_bad_actions_are_rejected_or_clipped_and_watchdog_applies_safe_action(procs, client):
    from tests.responder import Reply

    good = np.full(6, 0.3)
    prev = {}

    def answer(ns, obs):
        j = (ns - prev.setdefault("start", ns)) // DT_NS  # observation index in the episode
        last = prev.get("last", ns)
        prev["last"] = ns
        script = {
            0: [Reply(np.zeros(5)), Reply(good)],  # wrong length, then a good one
            1: [Reply([0, np.nan, 0, 0, 0, 0]), Reply(good)],
            2: [Reply([0, 0, np.inf, 0, 0, -np.inf]), Reply(good)],
            3: [Reply([2.0, -3.0, 0, 0, 0, 0.5])],  # out of bounds: clipped
            4: [Reply(good, last), Reply(good)],  # answers the previous observation: stale
            5: [Reply([])],  # empty effort: rejected, nothing else comes -> watchdog
            6: None,  # silence -> watchdog
        }
        return script.get(j, good)

    me = client(answer)
    bridge = procs.start(bridge_cmd(12, episodes=1, watchdog_timeout=0.3, safe_action="[0.1,0.1,0.1,0.1,0.1,0.1]"),
                         "bridge")
    me.connect()
    me.spin_until(lambda: me.status.get("state") == "done", 40, "the bridge to finish")
    finished(bridge)
    st = me.status
    assert (st["rejected"], st["clipped"], st["stale"], st["watchdog"]) == (4, 1, 1, 2), st
    steps, applied = np.array(me.steps), np.array(me.applied)
    flags = steps[:, T.STEP_FIELDS.index("flags")].astype(int)
    stamps = steps[:, T.STEP_FIELDS.index("action_stamp")]
    np.testing.assert_array_equal(applied[[0, 1, 2, 4]], np.tile(good, (4, 1)))
    np.testing.assert_array_equal(applied[3], [1.0, -1.0, 0, 0, 0, 0.5])
    assert flags[3] == T.FLAG_CLIPPED
    for k in (5, 6):
        assert flags[k] == T.FLAG_WATCHDOG and math.isnan(stamps[k])
        np.testing.assert_array_equal(applied[k], np.full(6, 0.1))
    assert np.all(np.isfinite(applied)) and len(applied) == 12
    out = bridge.output()
    assert "rejected action" in out and "expects 6" in out and "no valid action within 0.3 s" in out


# --- clock, services, runtime parameters, SIGINT ---------------------------------------------------------
@pytest.mark.timeout(60)
def test_clock_monotonic_across_resets_services_and_parameters(procs, client):
    me = client(lambda ns, obs: np.zeros(6), clock=True)
    bridge = procs.start(bridge_cmd(15, seed=3, pause_step_count=3), "bridge")
    me.connect()
    me.spin_until(lambda: sum(e["event"] == "end" for e in me.events) >= 2, 30, "two episodes")
    # pause: the clock stops; step_once advances exactly pause_step_count steps
    assert call(me, SetBool, T.SRV_PAUSE, SetBool.Request(data=True)).success
    me.spin_until(lambda: me.status.get("state") == "paused", 5, "paused status")
    # Where the bridge stopped, by its own word. A step whose action came before the pause still goes
    # out after the reply and the paused status (node.run: "under way"; 62 of 100 pauses in a loaded run),
    # and its /qmlp/step may arrive after any wait here, so steps are told apart by sim time, not counted
    # as they arrive. A status from a later period (STATUS_PERIOD_S = 1 s apart) comes after that step.
    paused_at = me.status["elapsed_s"]
    me.spin_until(lambda: me.status["elapsed_s"] >= paused_at + 0.5, 5, "a status from after the pause")
    stop = me.status
    stop_ns = round(stop["sim_time"] * 1e9)

    def made():  # (stamp, episode, step) of the steps past the stop
        return [(ns, int(s[3]), int(s[4])) for ns, s in zip(me.step_stamps, me.steps, strict=True) if ns > stop_ns]

    r = call(me, Trigger, T.SRV_STEP, Trigger.Request())
    assert r.success and "3 step" in r.message
    me.spin_until(lambda: len(made()) >= 3 and me.status["steps"] >= stop["steps"] + 3, 5, "three steps")
    end = time.monotonic() + 1.0  # a full second more (pump returns at the first message): no 4th
    while (left := end - time.monotonic()) > 0:
        me.pump(left)
    # the first is the next tick (or the one after, where a reset took that: an episode ended at the stop)
    assert len(made()) == 3 and made()[0][0] - stop_ns in (DT_NS, 2 * DT_NS), (stop, made())
    assert me.status["steps"] == stop["steps"] + 3, (stop, me.status)
    # reset mid-episode with a chosen seed: (paused, so that no episode ends meanwhile) set
    # `seed`, call reset, resume
    params = AsyncParameterClient(me, "sim_bridge")
    assert params.wait_for_services(5)
    fut = params.set_parameters([Parameter("seed", value=42)])
    me.executor_.spin_until_future_complete(fut, timeout_sec=5)
    assert fut.result().results[0].successful
    r = call(me, Trigger, T.SRV_RESET, Trigger.Request())
    assert r.success and "seed 42" in r.message
    assert call(me, SetBool, T.SRV_PAUSE, SetBool.Request(data=False)).success
    me.spin_until(lambda: any(e.get("seed") == 42 for e in me.events), 10, "the episode seeded 42")
    assert any(e["event"] == "end" and e["reason"] == "reset" for e in me.events)
    # bad values are refused with the reason; good ones announced on /qmlp/perturbations
    fut = params.set_parameters([Parameter("drop_prob", value=1.5)])
    me.executor_.spin_until_future_complete(fut, timeout_sec=5)
    res = fut.result().results[0]
    assert not res.successful and "drop_prob must be in [0, 1], got 1.5" in res.reason
    fut = params.set_parameters([Parameter("obs_noise", value=0.01)])
    me.executor_.spin_until_future_complete(fut, timeout_sec=5)
    assert fut.result().results[0].successful
    me.spin_until(lambda: me.perturbations and me.perturbations[-1]["obs_noise"] == 0.01, 5, "perturbations")
    me.spin_until(lambda: sum(e["event"] == "end" for e in me.events) >= 4, 30, "more episodes")
    # SIGINT: exit 0 with a last status
    bridge.signal(signal.SIGINT)
    assert bridge.wait(15) == 0, bridge.output()[-2000:]
    me.spin_until(lambda: me.status.get("state") == "stopped", 5, "the last status")
    clock = np.array(me.clock_ns)
    assert np.all(np.diff(clock) > 0), "the clock went backwards or stood still"
    # the resets are in it (the clock subscription may match a few ticks after the start)
    starts = [round(e["stamp"] * 1e9) for e in me.events if e["event"] == "start" and e["stamp"] * 1e9 >= clock[0]]
    assert len(starts) >= 3 and set(starts) <= set(clock.tolist())
    assert np.all(np.diff(me.obs_stamps) > 0)
    assert me.status["interrupted"] == 1


# --- latency, drops over DDS ---------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_latency_and_drops_over_dds(procs, client):
    rng = np.random.default_rng(0)
    sent = {}

    def answer(ns, obs):
        sent[ns] = rng.uniform(-1, 1, 6)
        return sent[ns]

    me = client(answer)
    n_steps = 400
    bridge = procs.start(bridge_cmd(n_steps, seed=2, episodes=1, obs_latency_steps=2, action_latency_ms=150.0,
                                    drop_prob=0.2, perturb_seed=9), "bridge")
    me.connect()
    me.spin_until(lambda: me.status.get("state") == "done", 40, "the bridge to finish")
    finished(bridge)
    st, p = me.status, me.perturbations[-1]
    assert (p["obs_latency_steps"], p["action_latency_steps"], p["drop_prob"]) == (2, 3, 0.2)
    # drops: every observation not received was dropped, at the configured rate
    total = n_steps + 1
    assert st["dropped"] == total - len(me.obs_stamps)
    sigma = math.sqrt(0.2 * 0.8 / total)
    assert abs(st["dropped"] / total - 0.2) < 4 * sigma, st
    start = me.events[0]["stamp"] * 1e9
    steps, applied = np.array(me.steps), np.array(me.applied)
    stamps = steps[:, T.STEP_FIELDS.index("action_stamp")]
    # action latency 3: the action applied at step k answers observation k - 1 - 3 (unless
    # that one was dropped, and the one held before it is applied); it is the action sent
    received = set(me.obs_stamps)
    checked = 0
    for k in range(1, n_steps + 1):
        s = stamps[k - 1]
        if k <= 3:
            assert math.isnan(s)  # the latency line still holds the safe action
            continue
        expected = int(round(start + (k - 4) * DT_NS))
        if expected in received:
            assert int(round(s * 1e9)) == expected
            np.testing.assert_array_equal(applied[k - 1], sent[expected])
            checked += 1
    assert checked > 250
    # observation latency 2: the observation with index j is the env's after step j - 2
    env = gym.make(ENV, max_episode_steps=n_steps)
    ref = [env.reset(seed=2)[0]]
    ref += [env.step(a)[0] for a in applied]
    env.close()
    for ns, o in zip(me.obs_stamps, me.obs, strict=True):
        j = int(round((ns - start) / DT_NS))
        np.testing.assert_array_equal(o, ref[max(j - 2, 0)])


# --- start-up errors -------------------------------------------------------------------------------
@pytest.mark.timeout(60)
def test_bad_start_exits_2_with_the_reason(procs):
    bad = procs.start(bridge_cmd(10, drop_prob=3.0, rate_factor="fast"), "bad")
    assert bad.wait(30) == 2
    out = bad.output()
    assert "drop_prob must be in [0, 1], got 3" in out or "rate_factor must be a number" in out, out
    env = procs.start(qmlp_cmd("bridge", "--env", "HalfCheeta-v5"), "env")
    assert env.wait(30) == 2 and "did you mean HalfCheetah" in env.output()


@pytest.mark.timeout(60)
def test_garbage_actions_never_crash_the_bridge(procs, client):
    from tests.responder import Reply

    rng = np.random.default_rng(0)
    specials = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, 5.0])

    def answer(ns, obs):
        out = []
        for _ in range(4):
            a = rng.choice(specials, size=int(rng.integers(0, 10)))
            stamp = int(ns + rng.choice([0, -DT_NS, DT_NS, 10**15, -ns]))
            out.append(Reply(a, stamp))
        return [*out, Reply(rng.uniform(-1, 1, 6))]

    me = client(answer)
    bridge = procs.start(bridge_cmd(200, episodes=1, watchdog_timeout=0.3), "bridge")
    me.connect()
    me.spin_until(lambda: me.status.get("state") == "done", 40, "the bridge to finish")
    finished(bridge)
    st = me.status
    applied = np.array(me.applied)
    assert len(applied) == 200 and np.all(np.isfinite(applied)) and np.all(np.abs(applied) <= 1.0)
    assert st["rejected"] + st["stale"] + st["clipped"] > 200 and st["steps"] == 200, st


@pytest.mark.timing
# --- services while stepping; the bridge's scheduling ---------------------------------------------
@pytest.mark.timeout(90)
def test_services_answer_within_bounds_during_a_lockstep_run_and_threads_follow_the_mode(procs, client):
    """The bridge serves its executor between steps (ros_process.serve_ready every HOUSEKEEPING_S): requests
    made while a responder process keeps it stepping at full speed are answered promptly, and the loop goes on.
    In lockstep every bridge thread is SCHED_BATCH (no preemption on wake-up), in realtime SCHED_OTHER again."""
    bridge = procs.start(bridge_cmd(1000, seed=0), "bridge")
    procs.start(responder_cmd("--env", ENV, "--policy", "zeros"), "responder")
    me = client(lambda ns, obs: None)  # never connects: it only watches /qmlp/step and calls services
    params = AsyncParameterClient(me, "sim_bridge")
    assert params.wait_for_services(20)
    wait_for(lambda: me.executor_.spin_once(0.05) or len(me.steps) > 200, 40, what="the loop to step")

    def tids():
        return [int(t) for t in os.listdir(f"/proc/{bridge.pid}/task")]

    if hasattr(os, "sched_getscheduler"):
        assert {os.sched_getscheduler(t) for t in tids()} == {os.SCHED_BATCH}
    took, steps0 = [], len(me.steps)
    for _ in range(20):
        t0 = time.perf_counter()
        fut = params.get_parameters(["seed"])
        me.executor_.spin_until_future_complete(fut, timeout_sec=5)
        assert fut.done(), "no answer from the parameter service in 5 s"
        took.append(time.perf_counter() - t0)
        assert fut.result().values[0].integer_value == 0
        t_end = time.monotonic() + 0.02
        while time.monotonic() < t_end:
            me.executor_.spin_once(0.01)
    r = call(me, SetBool, T.SRV_PAUSE, SetBool.Request(data=False))  # a service of the bridge's own: answered too
    assert r.success
    stepped = len(me.steps) - steps0
    took_ms = np.array(took) * 1e3
    # HOUSEKEEPING_S (20 ms) between polls plus two DDS hops: a few ms to ~25 ms; the bounds leave a loaded
    # machine room. The old spin_once x4 answered alike; the bound catches a poll that stopped or slowed down.
    assert np.median(took_ms) < 100, took_ms
    assert took_ms.max() < 1000, took_ms
    assert stepped > 100, f"the loop stepped only {stepped} times during the calls"
    # realtime: threads preempt again (the ticks must wake on time)
    fut = params.set_parameters([Parameter("mode", value="realtime")])
    me.executor_.spin_until_future_complete(fut, timeout_sec=5)
    assert fut.result().results[0].successful
    if hasattr(os, "sched_getscheduler"):
        wait_for(lambda: {os.sched_getscheduler(t) for t in tids()} == {os.SCHED_OTHER}, 5,
                 what="the bridge's threads back under SCHED_OTHER")
    assert bridge.alive(), bridge.output()[-2000:]
