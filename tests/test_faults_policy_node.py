"""Fault: the policy node dies (SIGKILL) mid-episode, then comes back.

What a user must see, in both stepping modes: the bridge applies the safe action within its
watchdog timeout, the clock and the recording go on, the bag marks every step of the gap
with FLAG_WATCHDOG, and a restarted policy node takes control again. `qmlp sim` reports the
death and exits 1, or with --keep-going finishes its episodes and exits 0.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from qmlp_ros.bag.reader import iter_messages, read_run_metadata, read_summary
from qmlp_ros.testing import random_policy as small_policy
from sim_bridge import topics as T
from tests.ros_helpers import qmlp_cmd, stop_by_pid, wait_for

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
DT_NS = 50_000_000  # HalfCheetah-v5: 5 frames of 0.01 s
SLACK_S = 0.4
"""how late a loaded 2-core machine may deliver a message to the recorder"""




class StatusLog:
    """Samples of the bridge's latched status (1 Hz) as the launcher's monitor hears them."""

    def __init__(self, loop) -> None:
        self.monitor = loop.sim.monitor
        self.samples: list[tuple[float, int, int]] = []  # (monotonic, steps, watchdog)

    def poll(self) -> dict:
        st = self.monitor.bridge_status
        if st and (not self.samples or st["steps"] != self.samples[-1][1]):
            self.samples.append((time.monotonic(), st["steps"], st["watchdog"]))
        return st or {}

    def steps_at_least(self, n: int) -> bool:
        return self.poll().get("steps", 0) >= n

    def answered_since(self, t: float, n: int) -> bool:
        """Two samples after `t` between which `n` steps went by with no watchdog step."""
        self.poll()
        after = [s for s in self.samples if s[0] >= t]
        return any(b[1] - a[1] >= n and b[2] == a[2] for a, b in zip(after, after[1:], strict=False))


@pytest.mark.timing
@pytest.mark.timeout(120)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_policy_node_killed_mid_episode_watchdog_then_restart_resumes(closed_loop, tmp_path, mode):
    timeout = 0.1
    # realtime at 0.2 x dt: 100 steps/s, a schedule a loaded machine can keep
    loop = closed_loop.start(small_policy(tmp_path / "p.safetensors"), ENV, episodes=0, mode=mode,
                             max_episode_steps=400, rate_factor=1.0 if mode == "lockstep" else 0.2,
                             watchdog_timeout=timeout, check=False)
    st = StatusLog(loop)
    wait_for(lambda: st.steps_at_least(150), 60, what="150 steps under the policy")
    killed_ns = time.time_ns()  # the recorder's log times are on this clock
    loop.kill("policy_node")
    wait_for(lambda: st.poll().get("watchdog", 0) >= 5, 30, what="watchdog steps after the kill")
    restarted = time.monotonic()
    restarted_ns = time.time_ns()
    loop.restart("policy_node")
    wait_for(lambda: st.answered_since(restarted, 50), 60, what="control by the restarted policy node")
    loop.stop()  # SIGINT: bridge, policy node, recorder last
    run = loop.finish()
    assert not run.result.failures, run.result.failures

    recs = sorted(run.records.steps, key=lambda s: s.stamp_ns)
    final = read_run_metadata(run.bag)["bridge_status"]
    assert final["state"] == "stopped" and len(recs) == final["steps"], "every step the bridge took is recorded"
    assert run.analysis.steps["watchdog"] == final["watchdog"]

    # --- before the kill: the policy was in control -------------------------------------------
    before = [s for s in recs if s.log_ns < killed_ns]
    assert len(before) >= 150
    assert sum(bool(s.flags & T.FLAG_WATCHDOG) for s in before) <= len(before) // 10

    # --- the gap: the first watchdog step within the timeout, then every step safe ---------------
    wd_after = [i for i, s in enumerate(recs) if s.log_ns > killed_ns and s.flags & T.FLAG_WATCHDOG]
    first = wd_after[0]
    resumed = next(i for i in range(first, len(recs)) if recs[i].action_stamp_ns is not None)
    gap = recs[first:resumed]
    lag_s = (recs[first].log_ns - killed_ns) / 1e9
    # lockstep: the step waits the timeout for an answer; realtime: the held action goes on
    # (FLAG_LATE) until no valid action came for the timeout, then the next tick is safe
    assert lag_s <= timeout + (0 if mode == "lockstep" else 0.01) + SLACK_S, f"safe action {lag_s:.3f} s after kill"
    if mode == "lockstep":
        waits = np.diff([s.log_ns for s in gap]) / 1e9
        assert np.median(waits) >= timeout * 0.9, "each lockstep watchdog step waited the timeout"
    assert len(gap) >= 5
    assert all(s.action_stamp_ns is None and not any(s.action) for s in gap), "safe action (zeros), answering nothing"
    # each gap step is a watchdog step, but for an episode's first steps in realtime: the held
    # action is then the safe one, applied as `missing` (FLAG_LATE) until the timeout runs out
    period = 0.05 * (1.0 if mode == "lockstep" else 0.2)
    unflagged = [s for s in gap if not s.flags & T.FLAG_WATCHDOG]
    assert all(s.flags & T.FLAG_LATE and s.step <= timeout / period + 3 for s in unflagged), unflagged[:3]
    assert recs[resumed].log_ns > restarted_ns, "the gap lasts until the new policy node answers"
    # the bag marks the gap: each of its steps carries FLAG_WATCHDOG, with sim time going on
    assert all(b.stamp_ns > a.stamp_ns for a, b in zip(recs, recs[1:], strict=False))
    clock = [T.stamp_to_ns(m.msg.clock) for m in iter_messages(run.bag, topics=[T.CLOCK])]
    assert all(b - a == DT_NS for a, b in zip(clock, clock[1:], strict=False)), "the clock ticks on, one dt a tick"
    assert len(clock) == read_summary(run.bag).counts()[T.OBSERVATION]
    in_gap = [c for c in clock if gap[0].stamp_ns <= c <= gap[-1].stamp_ns]
    assert len(in_gap) >= len(gap), "/clock recorded through the gap"

    # --- after the restart: the new node is in control ------------------------------------------
    tail = recs[resumed:]
    answered = [s for s in tail if not s.flags & T.FLAG_WATCHDOG]
    assert len(tail) >= 50 and len(answered) >= 0.9 * len(tail)  # a loaded machine may miss the odd 0.1 s
    assert all(s.action_stamp_ns is not None for s in answered)
    if mode == "lockstep":  # every action answers its own observation: the one just before the step
        assert all(s.action_stamp_ns == s.stamp_ns - DT_NS for s in answered)
    active = read_run_metadata(run.bag)["active_policies"]
    assert len(active) == 2 and active[1]["since_observation"] == 0, "the restarted node announced itself"


# --- qmlp sim: the fault is reported; --keep-going finishes the run --------------------------------
def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _child_running(pid: int, word: str) -> int | None:
    """PID of the child of `pid` whose command line holds `word` (our own qmlp sim's part)."""
    for c in _children(pid):
        try:
            if word in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace").split("\0"):
                return c
        except OSError:
            continue
    return None


@pytest.mark.timeout(120)
@pytest.mark.parametrize("keep_going", [False, True], ids=["stops", "keep-going"])
def test_qmlp_sim_reports_a_dead_policy_node(ros_domain, tmp_path, keep_going):
    pol = small_policy(tmp_path / "p.safetensors")
    bag = tmp_path / "bag"
    args = qmlp_cmd("sim", "--env", ENV, "--policy", str(pol), "--episodes", "2", "--max-episode-steps", "200",
                    "--mode", "realtime", "--rate-factor", "0.1", "--watchdog-timeout", "0.05", "--bag", str(bag)) + (["--keep-going"] if keep_going else [])
    err = open(tmp_path / "stderr.txt", "wb")  # noqa: SIM115 - closed below
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err, text=True, cwd=tmp_path,
                         env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True)
    try:
        lines = []
        while not any(line.startswith("  episode ") for line in lines):  # the first episode ended
            line = p.stdout.readline()
            assert line, "qmlp sim ended before its first episode: " + "".join(lines)
            lines.append(line)
        # episode 2 is under way (realtime at 0.1 x dt: 200 steps take 1 s): kill its policy node
        victim = _child_running(p.pid, "policy-node")
        assert victim, "the policy node of this qmlp sim"
        os.kill(victim, signal.SIGKILL)
        out, _ = p.communicate(timeout=90)
    finally:
        stop_by_pid(p, 30)  # qmlp sim stops its parts
        err.close()
    stderr = (tmp_path / "stderr.txt").read_text()
    printed = "".join(lines) + out
    assert "policy_node exited early with status -9 (SIGKILL)" in stderr
    summary = read_summary(bag)  # a finished bag, no recovery needed, either way
    steps = summary.counts()[T.STEP]
    if keep_going:
        assert p.returncode == 0, printed + stderr
        assert "FAULT: policy_node exited early" in stderr and "FAILED" not in stderr
        assert "FAULT (the run goes on): policy_node exited early" in stderr, "said when it happened, too"
        assert printed.count("  episode ") == 2 and steps == 400, "the bridge finished both episodes on the safe action"
        assert "watchdog" in printed and read_run_metadata(bag)["bridge_status"]["watchdog"] > 0
    else:
        assert p.returncode == 1, printed + stderr
        assert "FAILED: policy_node exited early" in stderr
        assert 200 <= steps < 400, "stopped soon after the death"


def test_qmlp_sim_help_documents_keep_going(capsys):
    """`qmlp sim --help` (the command's parser, in this process) documents --keep-going and what it does."""
    from qmlp_ros.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["sim", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--keep-going" in out and "FLAG_WATCHDOG" in out
