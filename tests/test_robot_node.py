"""The policy node with `interface robot` over real DDS, driving a robot of the test's own
(tests/robot_helpers.py: a plain node stepping a Gymnasium env, not the bridge).

- parity: in on_state mode the robot's returns equal `qmlp eval`'s (training.evaluate.run_episodes
  on SimCore, the same seeds) to 1e-9, with normalized commands and with effort commands alike.
  Measured difference effort vs normalized: 0.0 on all three envs, and it is exact by
  construction: the action is a float32 (24 significant bits) and these envs' gears are small
  integers (HalfCheetah 30-120, Hopper 200, Ant 150: at most 8 bits), so action x gear is exact
  in float64 and the robot's effort / gear gives the action back bit for bit. A gear that is not
  such a number would leave a rounding of about 1e-16 relative per step;
- lifecycle: no command before activate, exactly one zero command at deactivate, a swap while
  active misses no step;
- bad input: missing joints, NaN, wrong lengths, out-of-order, stale and future stamps are counted,
  never acted on, and the node keeps running;
- timer mode: commands at the control period (wall clock, 10x: dt/10), stale states withheld;
  with use_sim_time the ticks follow /clock.

A policy node takes seconds to start (imports, DDS), most tests' own work a second or two: every test's node is
started when the first test needs one, all together (`EARLY`), each in a ROS domain of its own, and each test
takes its own (`early_node`), already running; each is stopped when its test ends. But for the 10x timer-mode
test's: its rate and jitter are measured; it starts its own node, and runs first.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from rosgraph_msgs.msg import Clock

from policies.arch import ActorSpec
from policies.networks import make_actor
from policies.policy_file import PolicyCard, load_policy, save_policy
from qmlp_ros.swap_client import swap
from qmlp_ros.testing import random_policy
from sim_bridge import diagnostics as D
from sim_bridge import topics
from sim_bridge.core import SimCore
from sim_bridge.envs import make_env
from sim_bridge.layouts import card_layout, layout_for
from tests.robot_helpers import TestRobot
from tests.ros_helpers import Proc, leased_domain, qmlp_cmd
from training.evaluate import run_episodes

pytestmark = [pytest.mark.ros]
ANT_KWARGS = {"include_cfrc_ext_in_observation": False}
ENVS = {  # env: (env options, max_episode_steps, policy with its layout on the card)
    "HalfCheetah-v5": ({}, 100, False),  # a card without layout: derived from the env id
    "Hopper-v5": ({}, 120, True),
    "Ant-v5": (ANT_KWARGS, 60, True),
}
EPISODES, SEED = 2, 3


def layout_policy(path, env_id, env_kwargs=None, seed=0, kind="mlp"):
    """An untrained policy whose card carries the layout of env_id made with env_kwargs."""
    env = make_env(env_id, **(env_kwargs or {}))
    try:
        obs, act = env.observation_space.shape[0], env.action_space.shape[0]
        low, high = [float(x) for x in env.action_space.low], [float(x) for x in env.action_space.high]
    finally:
        env.close()
    spec = ActorSpec.build(kind, obs, act, 32, kappa=1.0)
    actor = make_actor(spec, np.array(low), np.array(high), seed=seed)
    save_policy(path, PolicyCard(env_id, spec, low, high, seed=seed, layout=card_layout(env_id, env_kwargs)),
                actor.state_dict())
    return path


def node_cmd(policy, *args, params=(), remaps=()) -> list[str]:
    """argv of the policy node in robot mode; `params` as name:=value ROS parameters, `remaps` as from:=to."""
    ros = [x for p in params for x in ("-p", p)] + [x for r in remaps for x in ("-r", r)]
    return qmlp_cmd("policy-node", "--policy", str(policy), "--interface", "robot", *args,
                    *(["--ros-args", *ros] if ros else []))


# --- policy nodes started early --------------------------------------------------------------------------
def _parity_nodes(d: Path) -> dict:
    out = {}
    for env_id, (kwargs, _, on_card) in ENVS.items():
        path = d / f"{env_id}.safetensors"
        pol = layout_policy(path, env_id, kwargs) if on_card else random_policy(path, env_id, "mlp")
        for ci in ("normalized", "effort"):  # wall-clock stamps on a loaded machine: no age limit here
            out[f"test_parity_with_a_robot[{env_id}-{ci}]"] = [
                (node_cmd(pol, "--autostart", "--command-interface", ci, params=["max_state_age_s:=30.0"]), pol)]
    return out


def _other_nodes(d: Path) -> dict:
    lifecycle = layout_policy(d / "a.safetensors", "HalfCheetah-v5", seed=1)
    bad = layout_policy(d / "bad.safetensors", "HalfCheetah-v5")
    timer = layout_policy(d / "timer.safetensors", "HalfCheetah-v5")
    return {
        "test_lifecycle_no_command_before_activate_one_zero_at_deactivate_and_a_swap_misses_no_step": [
            (node_cmd(lifecycle, params=["max_state_age_s:=30.0"]), lifecycle)],
        "test_bad_input_is_counted_never_acted_on": [
            (node_cmd(bad, "--autostart", params=["max_state_age_s:=0.5", "log_throttle_s:=0.01"]), bad)],
        "test_timer_mode_with_use_sim_time_ticks_on_clock_and_topics_move": [
            (node_cmd(timer, "--autostart", "--control-mode", "timer",
                      params=["use_sim_time:=true", "commands_topic:=/cheetah/effort_controller/commands"],
                      remaps=["/joint_states:=/cheetah/joint_states"]), timer)],
        "test_refusals_at_start_name_the_reason": [  # both refused at start: one domain for the two
            (qmlp_cmd("policy-node", "--policy", str(random_policy(d / "hc.safetensors")), "--ros-args", "-p",
                      "interface:=bogus"), None),
            (qmlp_cmd("policy-node", "--interface", "robot", "--autostart", "--policy",
                      str(random_policy(d / "ant.safetensors", "Ant-v5"))), None)],
        "test_qmlp_interface_publishes_diagnostics_too": [
            (qmlp_cmd("policy-node", "--policy", str(random_policy(d / "qmlp.safetensors"))), None)],
    }


@dataclass
class EarlyNode:
    """A test's policy node(s), started early in a ROS domain of their own, and the policy file of the first."""

    domain: int
    procs: list[Proc]
    policy: Path | None

    @property
    def proc(self) -> Proc:
        return self.procs[0]


@contextlib.contextmanager
def _domain_env(domain: int | None):
    """os.environ's ROS_DOMAIN_ID set to `domain` meanwhile (None: unset), then as it was."""
    old = os.environ.get("ROS_DOMAIN_ID")
    if domain is None:
        os.environ.pop("ROS_DOMAIN_ID", None)
    else:
        os.environ["ROS_DOMAIN_ID"] = str(domain)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("ROS_DOMAIN_ID", None)
        else:
            os.environ["ROS_DOMAIN_ID"] = old


@pytest.fixture(scope="module")
def early(request, tmp_path_factory):
    """The policy nodes of this module's selected tests in EARLY, all started at once: {test name: EarlyNode}.
    Each is stopped by PID (SIGINT, then SIGKILL) by its test (early_node) or, left over, here."""
    d = tmp_path_factory.mktemp("early")
    want = {item.name for item in request.session.items if item.path == request.path}
    nodes: dict[str, EarlyNode] = {}
    with contextlib.ExitStack() as leases:
        try:
            for make in EARLY:
                for test, parts in make(d).items():
                    if test not in want:
                        continue
                    with _domain_env(os.environ.get("ROS_DOMAIN_ID")):  # the lease sets it: keep this process's
                        domain = leases.enter_context(leased_domain())
                    procs = [Proc(args, domain, d / f"{test}-{i}.log") for i, (args, _) in enumerate(parts)]
                    nodes[test] = EarlyNode(domain, procs, parts[0][1])
            yield nodes
        finally:
            for n in nodes.values():
                for p in n.procs:
                    p.interrupt()
            for n in nodes.values():
                for p in n.procs:
                    p.stop()


EARLY = (_parity_nodes, _other_nodes)
"""who makes the early nodes (in the order of the tests), each {test name: [(argv, policy file), ...]}"""


@pytest.fixture
def early_node(request, early):
    """This test's early node(s), with os.environ's ROS_DOMAIN_ID theirs while the test runs (its robot and any
    client it makes join them there); stopped afterwards, all at once."""
    node = early[request.node.name]
    try:
        with _domain_env(node.domain):
            yield node
    finally:
        for p in node.procs:
            p.interrupt()
        for p in node.procs:
            p.stop()


@pytest.fixture
def robot_factory():
    made: list[TestRobot] = []

    def make(*args, **kwargs) -> TestRobot:
        r = TestRobot(*args, **kwargs)
        made.append(r)
        return r

    try:
        yield make
    finally:
        for r in made:
            r.close()


# --- timer mode ---------------------------------------------------------------------------------------------
def stream(robot, obs, seconds, every_s, clock_step_ns=None, sim_ns=None):
    """Publish the state every `every_s` wall seconds for `seconds`; with sim time, /clock first."""
    end = time.monotonic() + seconds
    nxt = time.monotonic()
    clock_pub = getattr(robot, "_clock_pub", None)
    while time.monotonic() < end:
        if time.monotonic() >= nxt:
            if clock_step_ns is not None:
                sim_ns += clock_step_ns
                c = Clock()
                c.clock.sec, c.clock.nanosec = divmod(sim_ns, 1_000_000_000)
                clock_pub.publish(c)
                robot.publish_state(obs, stamp_ns=sim_ns)
            else:
                robot.publish_state(obs)
            nxt += every_s
        robot.ex.spin_once(timeout_sec=max(0.0, min(0.001, nxt - time.monotonic())))
    return sim_ns


@pytest.mark.timing
@pytest.mark.timeout(120)
def test_timer_mode_commands_at_the_period_and_withholds_stale_states(procs, robot_factory, tmp_path):
    """The node commands at its period while states come, then withholds them when they are stale. It starts its
    own node and runs first, before the early nodes start: nothing else of this module runs beside it."""
    env_id = "HalfCheetah-v5"
    layout = layout_for(env_id)
    period = layout.dt / 10  # 10x realtime: 5 ms
    pol = layout_policy(tmp_path / "p.safetensors", env_id)
    robot = robot_factory(env_id, {}, layout.action_joints, "effort")
    node = procs.start(node_cmd(pol, "--autostart", "--control-mode", "timer",
                                params=[f"control_period_s:={period}", f"max_state_age_s:={10 * period}"]),
                       "policy_node")
    robot.wait_state("active")
    robot.connected()
    obs = robot.core.reset(seed=0)
    stream(robot, obs, 0.5, period / 2)  # warm up
    n0 = len(robot.commands)
    t0 = time.monotonic()
    stream(robot, obs, 2.0, period / 2)
    t1 = time.monotonic()
    cmds = robot.commands[n0:]
    gaps = np.diff([c.t for c in cmds]) * 1e3
    rate = len(cmds) / (t1 - t0)
    jitter = {"mean_ms": float(gaps.mean()), "std_ms": float(gaps.std()),
              "p1_ms": float(np.percentile(gaps, 1)), "p99_ms": float(np.percentile(gaps, 99)),
              "max_ms": float(gaps.max())}
    st = robot.wait(lambda: robot.status[-1]["commands"] >= n0 + len(cmds) and robot.status[-1], 10, "status")
    print(f"timer at {period * 1e3:g} ms: {rate:.1f} commands/s (target {1 / period:.0f}); inter-arrival at the "
          f"robot {jitter}; node tick lateness {st.get('tick_lateness_ms')}; missed {st['missed_ticks']}, "
          f"late {st['late_ticks']}, reused {st['reused_states']}")
    assert 0.8 / period <= rate <= 1.05 / period, rate
    assert abs(jitter["mean_ms"] - period * 1e3) < 0.2 * period * 1e3, jitter
    ages = [(c.t, c.stamp_ns) for c in cmds]
    assert all(s is not None for _, s in ages)

    # --- the robot stops publishing: after max_state_age_s the node withholds every command ------------------
    stale0 = st["withheld_stale"]
    last_state = time.monotonic()
    robot.spin(0.5)
    late = [c for c in robot.commands if c.t > last_state + 10 * period + 0.15]
    assert not late, f"{len(late)} commands on a state older than max_state_age_s"
    st = robot.wait(lambda: robot.status[-1]["withheld_stale"] >= stale0 + 40 and robot.status[-1], 10, "withheld")
    n = len(robot.commands)
    stream(robot, obs, 0.3, period / 2)  # fresh states again: commands again
    assert len(robot.commands) > n + 20
    assert node.alive() and node.stop() == 0


# --- parity -----------------------------------------------------------------------------------------------
@pytest.mark.timeout(120)
@pytest.mark.parametrize("command_interface", ["normalized", "effort"])
@pytest.mark.parametrize("env_id", list(ENVS))
def test_parity_with_a_robot(early_node, robot_factory, env_id, command_interface):
    """The node (started early, _parity_nodes: --autostart, the command interface, no state age limit) answers
    the robot's states; the robot's returns are eval's to 1e-9, and the node counts every state and command."""
    kwargs, steps, _ = ENVS[env_id]
    pol, node = early_node.policy, early_node.proc
    layout = layout_for(env_id, kwargs)
    env_kwargs = kwargs | {"max_episode_steps": steps}
    robot = robot_factory(env_id, env_kwargs, layout.action_joints, command_interface)
    robot.wait_state("active")
    robot.connected()
    assert robot.node.count_subscribers(topics.OBSERVATION) == 0, "robot mode never reads /qmlp/observation"
    got = robot.run_episodes(EPISODES, SEED)

    core = SimCore(env_id, env_kwargs=env_kwargs)
    try:
        ref = run_episodes(load_policy(pol).numpy_actor(), core, EPISODES, SEED)
    finally:
        core.close()
    returns, lengths = [r for r, _ in got], [n for _, n in got]
    diff = float(np.max(np.abs(np.array(returns) - ref.returns)))
    print(f"{env_id} {command_interface}: returns {returns}, eval {list(ref.returns)}, max |diff| {diff:.3g}")
    np.testing.assert_allclose(returns, ref.returns, rtol=0, atol=1e-9)  # effort too: see the module docstring
    assert lengths == [e.length for e in ref.episodes]
    assert node.alive(), node.output()
    robot.wait(lambda: robot.status[-1]["commands"] == sum(lengths), 10, "the final status")
    st = robot.status[-1]
    assert st["states"] == st["commands"] == sum(lengths) and st["withheld_stale"] == 0
    assert all(v == 0 for k, v in st.items() if k.startswith("rejected_")), st
    if layout.needs_odom:
        assert st["odoms"] == st["joint_states"] == sum(lengths) and st["unpaired"] == 0


# --- lifecycle ---------------------------------------------------------------------------------------------
def change_state(robot: TestRobot, transition: int, timeout: float = 20.0) -> bool:
    client = robot.node.create_client(ChangeState, "/policy_node/change_state")
    try:
        robot.wait(client.service_is_ready, timeout, "the lifecycle service")
        fut = client.call_async(ChangeState.Request(transition=Transition(id=transition)))
        robot.wait(fut.done, timeout, f"transition {transition}")
        return bool(fut.result().success)
    finally:
        robot.node.destroy_client(client)


@pytest.mark.timeout(120)
def test_lifecycle_no_command_before_activate_one_zero_at_deactivate_and_a_swap_misses_no_step(
        early_node, robot_factory, tmp_path):
    """The node (started early, not autostarted: policy a) is walked through its lifecycle by the test."""
    env_id, steps = "HalfCheetah-v5", 200
    pa, node = early_node.policy, early_node.proc
    pb = layout_policy(tmp_path / "b.safetensors", env_id, seed=2)
    other = layout_policy(tmp_path / "walker.safetensors", "Walker2d-v5")  # 17 obs, 6 actions too: same dims
    layout = layout_for(env_id)
    robot = robot_factory(env_id, {"max_episode_steps": steps}, layout.action_joints, "effort")
    robot.wait_state("unconfigured")
    obs = robot.core.reset(seed=0)

    def quiet(n: int = 5) -> None:
        for _ in range(n):
            robot.publish_state(obs)
            robot.spin(0.05)
        robot.spin(0.3)

    quiet()  # unconfigured: the /joint_states reader exists, nothing is sent
    assert change_state(robot, Transition.TRANSITION_CONFIGURE)
    robot.wait_state("inactive")
    robot.connected()
    quiet()
    assert robot.commands == [], "no command before activate"
    robot.wait(lambda: robot.status[-1]["states_while_inactive"] == 5, 10, "the inactive states counted")

    assert change_state(robot, Transition.TRANSITION_ACTIVATE)
    robot.wait_state("active")
    act_a, act_b = load_policy(pa).numpy_actor(), load_policy(pb).numpy_actor()
    gears = layout.gears

    def expected(actor, o):
        return actor(o.astype(np.float32)).astype(np.float64) * gears

    # --- a swap while active: every state answered, by the old policy until the swap, the new one after --
    result: dict = {}
    swapper = None
    used = []
    for k in range(20_000):  # until the swap is done (its client starts a DDS participant: seconds) and 20 more
        if k == 20:
            ok, why = swap(str(other), timeout=20)
            assert not ok and "layout must stay the same" in why, why
            swapper = threading.Thread(target=lambda: result.update(r=swap(str(pb), timeout=20)))
            swapper.start()
        cmd = robot.exchange(obs)
        if np.array_equal(cmd.data, expected(act_a, obs)):
            used.append("a")
        elif np.array_equal(cmd.data, expected(act_b, obs)):
            used.append("b")
        else:
            raise AssertionError(f"step {k}: the command is neither policy's")
        r = robot.core.step(robot.action_of(cmd))
        obs = r.obs if not (r.terminated or r.truncated) else robot.core.reset(seed=1)
        if swapper is not None and not swapper.is_alive() and used.count("b") >= 20:
            break
    swapper.join(timeout=30)
    assert result["r"][0] is True, result
    switch = used.index("b")
    assert switch >= 20 and used == ["a"] * switch + ["b"] * (len(used) - switch), "one switch, no step missed"

    # --- deactivate: exactly one zero command, then none ------------------------------------------------------
    n = len(robot.commands)
    assert change_state(robot, Transition.TRANSITION_DEACTIVATE)
    robot.wait(lambda: len(robot.commands) > n, 10, "the zero command")
    quiet()
    assert len(robot.commands) == n + 1, "exactly one command at deactivate"
    zero = robot.commands[-1]
    assert np.array_equal(zero.data, np.zeros(layout.act_dim)) and zero.stamp_ns is None
    st = robot.wait_state("inactive")
    assert st["zero_commands"] == 1 and st["swaps"] == 1 and st["rejected_swaps"] == 1
    assert st["commands"] == len(used)
    assert node.alive(), node.output()
    assert node.stop() == 0
    assert len(robot.commands) == n + 1, "stopping an inactive node sends nothing"


# --- bad input ---------------------------------------------------------------------------------------------
@pytest.mark.timeout(120)
def test_bad_input_is_counted_never_acted_on(early_node, robot_factory):
    """The node (started early: --autostart, max_state_age_s 0.5, log_throttle_s 0.01) gets bad states."""
    env_id = "HalfCheetah-v5"
    node = early_node.proc
    layout = layout_for(env_id)
    robot = robot_factory(env_id, {}, layout.action_joints, "normalized")
    robot.wait_state("active")
    robot.connected()
    obs = robot.core.reset(seed=0)
    robot.exchange(obs)
    n = len(robot.commands)

    def bad(edit=None, stamp_ns=None):
        m = robot.joint_state_msg(robot.now_ns() if stamp_ns is None else stamp_ns)
        if edit is not None:
            edit(m)
        robot.js_pub.publish(m)
        robot.spin(0.05)
        return m

    def drop_joint(m, name="bthigh"):
        i = list(m.name).index(name)
        m.name = [x for j, x in enumerate(m.name) if j != i]
        m.position = [x for j, x in enumerate(m.position) if j != i]
        m.velocity = [x for j, x in enumerate(m.velocity) if j != i]
        m.effort = [x for j, x in enumerate(m.effort) if j != i]

    def nan(m):
        m.position[list(m.name).index("bthigh")] = float("nan")

    def short(m):
        m.velocity = list(m.velocity)[:-1]

    last = bad(drop_joint)
    bad(nan)
    bad(short)
    bad(stamp_ns=topics.stamp_to_ns(last.header.stamp) - 1)  # older than the last state
    robot.spin(1.0)
    bad(stamp_ns=robot.now_ns() - 700_000_000)  # 0.7 s old, max 0.5 (the last state is older still: in order)
    bad(stamp_ns=robot.now_ns() + 3_600_000_000_000)  # an hour ahead: another clock
    robot.spin(0.5)
    assert len(robot.commands) == n, "no bad state was acted on"
    robot.exchange(obs)  # and the node still answers
    st = robot.wait(lambda: robot.status[-1]["commands"] == 2 and robot.status[-1], 10, "the status")
    expected = {"rejected_missing_joint": 1, "rejected_non_finite": 1, "rejected_length": 1,
                "rejected_out_of_order": 1, "withheld_stale": 1, "withheld_clock_mismatch": 1}
    assert {k: st[k] for k in expected} == expected, st
    assert st["joint_states"] == 8 and st["states"] == 4
    assert node.alive()
    out = node.output()
    for kind in expected:
        assert f"({kind}: 1 so far)" in out, (kind, out[-3000:])
    # /diagnostics said so: a WARN naming the problems in the period they came
    # (1 Hz, published apart from the status: wait for the first that counts them all, on a loaded machine too)
    def warned():
        return [d for d in robot.diagnostics if d.level == bytes([D.WARN]) and "rejected missing joint" in d.message]

    robot.wait(warned, 10, "a /diagnostics WARN naming the missing joint")
    assert warned()[0].name == "policy_node: policy", [(d.level, d.message) for d in robot.diagnostics]
    robot.wait(lambda: {kv.key: kv.value for kv in robot.diagnostics[-1].values}["withheld_stale"] == "1", 10,
               "/diagnostics counting the stale state")
    # SIGINT while active: deactivate first, so the robot gets its zero command
    n = len(robot.commands)
    assert node.stop() == 0
    robot.wait(lambda: len(robot.commands) > n, 10, "the zero command at exit")
    robot.spin(0.2)
    assert len(robot.commands) == n + 1 and not robot.commands[-1].data.any()


# --- timer mode with sim time ------------------------------------------------------------------------------
@pytest.mark.timeout(120)
def test_timer_mode_with_use_sim_time_ticks_on_clock_and_topics_move(early_node, robot_factory):
    """Also: the state topic remapped with -r, the commands topic set by its parameter (the node started early,
    with no /clock until now)."""
    env_id = "HalfCheetah-v5"
    layout = layout_for(env_id)  # dt 0.05 s of sim time
    node = early_node.proc
    robot = robot_factory(env_id, {}, layout.action_joints, "effort", joint_states_topic="/cheetah/joint_states",
                          commands_topic="/cheetah/effort_controller/commands")
    robot._clock_pub = robot.node.create_publisher(Clock, topics.CLOCK, topics.qos("clock"))
    robot.wait_state("active")
    robot.connected()
    obs = robot.core.reset(seed=0)
    step = 10_000_000  # 10 ms of sim time per clock message
    sim = stream(robot, obs, 0.3, 0.004, step, sim_ns=1_000_000_000)
    n0, sim0 = len(robot.commands), sim
    sim = stream(robot, obs, 1.0, 0.004, step, sim_ns=sim)  # sim runs 2.5x faster than the wall
    robot.spin(0.2)
    cmds = robot.commands[n0:]
    expected = (sim - sim0) / 1e9 / layout.dt
    assert abs(len(cmds) - expected) <= 2, (len(cmds), expected)
    stamps = np.array([c.stamp_ns for c in cmds])
    assert np.all((stamps >= sim0 - 2 * step) & (stamps <= sim)), "commands answer sim-time-stamped states"
    n = len(robot.commands)
    robot.spin(0.5)  # the clock stops: no ticks
    assert len(robot.commands) == n, "no tick without /clock advancing"
    assert node.alive() and node.stop() == 0


# --- start-up refusals, and the qmlp interface's diagnostics ----------------------------------------------
@pytest.mark.timeout(120)
def test_refusals_at_start_name_the_reason(early_node):
    """Started early (_other_nodes): `interface:=bogus`, and Ant-v5 with its default options in robot mode."""
    bogus, ant = early_node.procs
    assert bogus.wait(60) == 2
    assert "qmlp policy-node: error: interface must be one of qmlp, robot, got 'bogus'" in bogus.output()
    assert ant.wait(60) == 2, ant.output()
    out = ant.output()  # Ant-v5 with its default options observes contact forces: refused, with the fix
    assert "autostart: configure failed" in out and "cfrc_ext" in out and "include_cfrc_ext_in_observation=False" in out


@pytest.mark.timeout(60)
def test_qmlp_interface_publishes_diagnostics_too(early_node, robot_factory):
    """The qmlp-interface node (started early, nothing to answer) publishes /diagnostics as the robot one does."""
    node = early_node.proc
    robot = robot_factory("HalfCheetah-v5", {}, layout_for("HalfCheetah-v5").action_joints)
    robot.wait(lambda: len(robot.diagnostics) >= 2, 30, "two /diagnostics messages")
    d = robot.diagnostics[-1]
    values = {kv.key: kv.value for kv in d.values}
    assert d.name == "policy_node: policy" and values["interface"] == "qmlp" and values["state"] == "serving"
    assert d.level == bytes([D.WARN]) and d.message.startswith("no observations"), d.message  # nothing to answer yet
    assert node.stop() == 0
