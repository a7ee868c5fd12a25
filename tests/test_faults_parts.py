"""Faults: the recorder or the bridge dies (SIGKILL), or the recorder stalls, while the loop runs.

- Recorder killed: the loop goes on without it; `qmlp bag recover` gives back everything but
  the last second (the recorder flushes its chunk every 0.5 s), from the run's first step on.
- Bridge killed: the policy node and the recorder stay up; stopped with SIGINT afterwards,
  the recorder finishes the bag (no recovery needed) and it holds every action the policy
  node sent; the launcher reports the bridge's death as a failure.
- Recorder stalled (SIGSTOP) from the first step to seconds after the last: the bag still holds
  every message of every per-step topic, since the bridge and the policy node wait at exit until
  every reader has acknowledged everything (sim_bridge.ros_process.wait_until_acked). Every part
  runs with the project's Fast DDS profile (its 100 ms writer heartbeat makes that repair fast).
- Recorder stalled until the bridge has given up waiting for it and exited: the bag is short, and
  the launcher says so (the bag's per-step counts against the bridge's): the run fails.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import pytest

from qmlp_ros.bag.analysis import read_records
from qmlp_ros.bag.reader import BagError, message_counts, read_summary
from qmlp_ros.testing import random_policy as small_policy
from sim_bridge import topics as T
from tests.ros_helpers import wait_for

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
STALL_S = 0.4
"""how long the stalled-recorder test stops the recorder: long enough to fill its shared-memory queue, short
of the ~1 s in which Fast DDS gives up on a port that is not read (then nothing reaches it for seconds)"""




def bridge_steps(loop) -> int:
    return (loop.sim.monitor.bridge_status or {}).get("steps", 0)


def printed_counts(log: str) -> dict:
    """The policy node's own counts, printed at its exit."""
    m = re.search(r"policy_node counts: (\{.*\})", Path(log).read_text())
    assert m, f"no counts line in {log}"
    return json.loads(m.group(1))


@pytest.mark.timeout(90)
def test_recorder_killed_all_but_the_last_second_recoverable(closed_loop, tmp_path, capsys):
    """The recorder SIGKILLed mid-run: the loop goes on, and `qmlp bag recover` gives back every step from the
    first on, to within 1 s of the kill (episodes of 100 steps: the recovered part crosses resets)."""
    from qmlp_ros.cli.main import main

    loop = closed_loop.start(small_policy(tmp_path / "p.safetensors"), ENV, episodes=0, max_episode_steps=100,
                             check=False)
    wait_for(lambda: bridge_steps(loop) >= 200, 60, what="200 steps recorded")
    time.sleep(0.7)  # past a flush, so the kill lands at a random point of the flush period
    killed_ns = time.time_ns()
    loop.kill("recorder")
    at_kill = bridge_steps(loop)
    wait_for(lambda: bridge_steps(loop) > at_kill + 200, 30, what="the loop going on without the recorder")
    loop.stop()
    run = loop.finish()
    assert not run.result.failures, run.result.failures  # an expected kill is no failure
    with pytest.raises(BagError, match="recover"):
        read_summary(run.bag)  # no summary: the reader says what to do

    capsys.readouterr()
    code = main(["bag", "recover", str(run.bag), "--json"])  # the command, in this process
    out = capsys.readouterr()
    assert code == 0, out.out + out.err
    rec = json.loads(out.out)
    assert rec["messages"] > 0 and not rec["complete_before"]
    steps = sorted(read_records(run.bag).steps, key=lambda s: s.stamp_ns)
    # from the very first step, with no hole: episode e's steps 1..n, episodes in order
    assert (steps[0].episode, steps[0].step) == (0, 1)
    for a, b in zip(steps, steps[1:], strict=False):
        assert (b.episode, b.step) in ((a.episode, a.step + 1), (a.episode + 1, 1)), (a, b)
    lost_s = (killed_ns - steps[-1].log_ns) / 1e9
    assert lost_s <= 1.0, f"the last recovered step was received {lost_s:.2f} s before the kill"
    assert len(steps) <= run.result.bridge_status["steps"]
    counts = message_counts(run.bag)
    # the recorder drains its topics one after another between flushes, so the tail it lost can cut the
    # last step or two of one topic and not of another (seen: /clock 1843, /joint_states 1842)
    per_step = {t: counts[t] for t in (T.CLOCK, T.JOINT_STATES, T.OBSERVATION)}
    assert max(per_step.values()) - min(per_step.values()) <= 5, per_step


@pytest.mark.timeout(90)
def test_bridge_killed_policy_node_and_recorder_stay_up_and_the_bag_is_finished(closed_loop, tmp_path):
    """The bridge SIGKILLed after 150 steps (a reset among them): the policy node and the recorder stay up, and
    stopped, the recorder finishes the bag, every action the policy node sent in it and every observation it got
    (to within the one the kill cut off)."""
    loop = closed_loop.start(small_policy(tmp_path / "p.safetensors"), ENV, episodes=0, max_episode_steps=100,
                             check=False)
    wait_for(lambda: bridge_steps(loop) >= 150, 60, what="150 steps")
    loop.kill("bridge")
    time.sleep(2.0)
    procs = loop.sim.procs
    assert procs["policy_node"].poll() is None and procs["recorder"].poll() is None, "both stay up"
    loop.stop()  # SIGINT to the policy node, then the recorder
    run = loop.finish()
    codes = loop.sim._codes
    assert codes["bridge"] == -9 and codes["policy_node"] == 0 and codes["recorder"] == 0, codes
    assert any("bridge exited with status -9 (SIGKILL)" in f for f in run.result.failures), run.result.failures
    assert not run.ok

    summary = read_summary(run.bag)  # finished by the recorder: readable without recovery
    assert (run.bag / "metadata.yaml").is_file()
    counts = summary.counts()
    policy = printed_counts(run.result.logs["policy_node"])
    # the policy node answered every observation it got, and the recorder kept every action it sent
    assert counts[T.ACTION] == policy["actions"] == policy["observations"]
    # and every observation but, at most, the bridge's last: the SIGKILL can land between that write's
    # deliveries to its two readers, and a dead writer repairs nothing (seen: policy node 1419, bag 1420)
    assert abs(counts[T.OBSERVATION] - policy["observations"]) <= 1, (counts[T.OBSERVATION], policy)
    assert counts[T.STEP] >= 150


@pytest.mark.timeout(120)
def test_recorder_stalled_near_the_runs_end_still_records_every_message(closed_loop, tmp_path):
    """A recorder descheduled while the loop steps misses messages (its shared-memory queue is full), and DDS
    holds every later message of that topic back until the writer repairs the hole after its next heartbeat
    (every 3 s). Stopped (SIGSTOP) for STALL_S from the first step, it leaves holes a second or so before the
    run's end; before the fix the bridge waited for the acknowledgement of /qmlp/step (and three latched
    topics) at most 1 s and of /clock, /joint_states, /qmlp/observation and /qmlp/sim_state not at all, and
    exited before most repairs: the bag ended those topics early (their tails lost; qmlp sim still ok)."""
    steps = 400
    loop = closed_loop.start(small_policy(tmp_path / "p.safetensors"), ENV, episodes=1, max_episode_steps=steps)
    recorder = loop.pids["recorder"]
    wait_for(lambda: any(e.get("event") == "start" for e in list(loop.sim.monitor.events)), 60,
             interval=0.002, what="the first episode's start")
    os.kill(recorder, signal.SIGSTOP)
    try:
        time.sleep(STALL_S)
    finally:
        os.kill(recorder, signal.SIGCONT)
    run = loop.finish()
    counts = message_counts(run.bag)  # every message read, not the summary's statistics
    with_reset = steps + 1  # the reset publishes an observation (and ticks the clock) too
    expected = {T.CLOCK: with_reset, T.JOINT_STATES: with_reset, T.OBSERVATION: with_reset, T.SIM_STATE: with_reset,
                T.STEP: steps, T.ACTION: with_reset}
    assert {t: counts.get(t, 0) for t in expected} == expected, run.log_tails()
    assert run.result.bridge_status["steps"] == steps


@pytest.mark.timeout(120)
def test_recorder_stalled_past_the_bridges_exit_fails_the_run_as_a_short_bag(closed_loop, tmp_path):
    """A recorder stopped (SIGSTOP) from the first step until the bridge has exited: the bridge waits for its
    acknowledgements at most EXIT_ACK_S (8 s), then exits, and what the recorder missed is gone with its writers.
    The recorder's own counts are as short as the bag's; only the bridge's count of steps tells: the launcher
    compares them and fails the run, naming each short topic (before, such a run was ok)."""
    steps = 400
    loop = closed_loop.start(small_policy(tmp_path / "p.safetensors"), ENV, episodes=1, max_episode_steps=steps,
                             check=False)
    recorder, bridge = loop.pids["recorder"], loop.sim.procs["bridge"]
    wait_for(lambda: any(e.get("event") == "start" for e in list(loop.sim.monitor.events)), 60,
             interval=0.002, what="the first episode's start")
    os.kill(recorder, signal.SIGSTOP)
    try:
        wait_for(lambda: bridge.poll() is not None, 60, what="the bridge's exit, its wait for the recorder given up")
    finally:
        os.kill(recorder, signal.SIGCONT)
    run = loop.finish()
    res = run.result
    recorded = message_counts(run.bag)  # the bag is finished, and short
    recorded = {t: recorded.get(t, 0) for t in (T.STEP, T.CLOCK)}  # a topic with no message is not listed
    assert res.bridge_status["steps"] == steps and recorded[T.STEP] < steps, (recorded, run.log_tails())
    assert res.bag_counts[T.STEP] == {"published": steps, "recorded": recorded[T.STEP]}
    assert res.bag_counts[T.CLOCK] == {"published": steps + 1, "recorded": recorded[T.CLOCK]}
    assert not res.ok
    (line,) = [f for f in res.failures if f.startswith(f"bag {run.bag} is short of what the bridge published: ")]
    assert f"{T.STEP} {recorded[T.STEP]} of {steps}" in line and "record the run again" in line, line
