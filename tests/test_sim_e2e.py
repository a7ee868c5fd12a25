"""`qmlp sim` end to end over real DDS: bag read back, counts, returns, parity, swap, SIGINT."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from policies.policy_file import load_policy
from qmlp_ros.bag.analysis import analyze
from qmlp_ros.bag.reader import iter_messages, message_counts, read_run_metadata, read_summary
from qmlp_ros.swap_client import SwapClient
from qmlp_ros.testing import leased_domain, random_policy
from sim_bridge import topics as T
from sim_bridge.core import SimCore
from sim_bridge.ros_process import child_env
from tests.cli_inprocess import qmlp
from tests.ros_helpers import qmlp_cmd, stop_by_pid, wait_for
from training.evaluate import run_episodes

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"


@dataclasses.dataclass
class Sim:
    """A finished `qmlp sim` run: its policy, bag, exit status and output."""

    policy: Path
    bag: Path
    returncode: int
    stdout: str
    stderr: str


SIMS = {"lockstep": (0, ("--episodes", "2", "--max-episode-steps", "150", "--json")),
        "robot": (3, ("--episodes", "2", "--max-episode-steps", "80", "--interface", "robot")),
        "sigint": (3, ("--episodes", "1000", "--max-episode-steps", "50"))}
"""the `qmlp sim` runs the tests below only read: (policy seed, arguments). "sigint" is interrupted (SIGINT, as
Ctrl-C sends it) once its first episode has ended, with 999 to go: the loop is stepping then, however slow the
machine (a fixed 6 s wait after the bag appeared was not that)."""


@pytest.fixture(scope="module")
def sims(tmp_path_factory) -> dict[str, Sim]:
    """The SIMS runs, started at once, each in a ROS domain of its own: lockstep, so what they record does not
    depend on what else runs; one after the other they took two process start-ups and shutdowns longer."""
    with contextlib.ExitStack() as leases:
        started = {}
        try:
            for name, (seed, args) in SIMS.items():
                domain = leases.enter_context(leased_domain())
                tmp = tmp_path_factory.mktemp(name)
                pol, bag = random_policy(tmp / "p.safetensors", seed=seed), tmp / "bag"
                with open(tmp / "stdout", "wb") as out, open(tmp / "stderr", "wb") as err:
                    p = subprocess.Popen(qmlp_cmd("sim", "--env", ENV, "--policy", str(pol), "--bag", str(bag), *args),
                                         stdout=out, stderr=err, env=child_env(domain, PYTHONUNBUFFERED="1"), cwd=tmp,
                                         start_new_session=True,  # SIGINT as Ctrl-C gives it, even when the suite
                                         # was started in the background with it ignored
                                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
                started[name] = (p, pol, bag, tmp)
            sig, *_, sig_tmp = started["sigint"]
            wait_for(lambda: " episode 0: return" in (sig_tmp / "stdout").read_text() or sig.poll() is not None,
                     120, what="the first episode's end")
            sig.send_signal(signal.SIGINT)  # nothing, if it has exited already (then it was not interrupted)
            for p, *_ in started.values():
                p.wait(timeout=240)  # the interrupted one: an orderly stop of three parts; slow under load
        finally:
            for p, *_ in started.values():  # a run that failed to end: stopped by PID (qmlp sim stops its parts)
                stop_by_pid(p, 30)
    return {name: Sim(pol, bag, p.returncode, (tmp / "stdout").read_text(), (tmp / "stderr").read_text())
            for name, (p, pol, bag, tmp) in started.items()}


@pytest.mark.timeout(300)
def test_sim_lockstep_bag_counts_returns_and_parity(sims):
    r = sims["lockstep"]
    pol, bag = r.policy, r.bag
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout)
    assert res["ok"] and len(res["episodes"]) == 2
    printed = [e["return"] for e in res["episodes"]]

    # --- the bag, read back by the mcap library's ROS 2 decoder ---------------------------
    summary = read_summary(bag)
    counts = message_counts(bag)
    assert counts == summary.counts()
    meta = read_run_metadata(bag)
    assert meta["recorded_counts"] == counts
    assert meta["policy_sha256"] == [load_policy(pol).sha256]
    bridge, policy = res["bridge_status"], res["policy_status"]
    assert counts[T.STEP] == bridge["steps"] == 300
    assert counts[T.ACTION] == policy["actions"]
    assert counts[T.OBSERVATION] == policy["observations"]
    assert counts[T.CLOCK] == counts[T.JOINT_STATES] == counts[T.OBSERVATION]
    # qmlp sim's own check of the bag against the bridge's counts: one step message per step, a clock tick and
    # joint state per step and per reset (one per episode); equal, so the run is ok
    assert res["bag_counts"] == {T.STEP: {"published": 300, "recorded": 300},
                                 T.CLOCK: {"published": 302, "recorded": 302},
                                 T.JOINT_STATES: {"published": 302, "recorded": 302}}
    n_decoded = sum(1 for _ in iter_messages(bag, topics=[T.STEP]))
    assert n_decoded == 300

    # --- returns recomputed from the recorded rewards equal those qmlp sim printed -----------
    a = analyze(bag)
    assert [e["return"] for e in a.episodes] == pytest.approx(printed, abs=1e-9)
    assert a.steps["watchdog"] == 0 and a.pairing["unanswered"] == 0

    # --- parity: the same returns as in-process evaluation, same policy and seeds -------------
    core = SimCore(ENV, env_kwargs={"max_episode_steps": 150})
    ref = run_episodes(load_policy(pol).numpy_actor(), core, 2, seed=0)
    np.testing.assert_allclose(printed, ref.returns, rtol=0, atol=1e-9)


SWAP_EPISODES, SWAP_STEPS = 6, 500
"""the swap test's run: the first episode on policy a, then 5 x 500 steps (2,500; ~12 s on a loaded 2-core machine,
where the swap took 3 s) for the swap to land in; 3 x 2,000 steps made the test twice as long"""


@pytest.mark.timeout(300)
def test_swap_during_run_changes_actions_at_the_recorded_step(closed_loop, tmp_path):
    """A policy swapped mid-run: the bag holds the swap, and every applied action before its stamp is policy a's
    answer to its own observation, every one after it policy b's (no step missed or answered twice)."""
    pa = random_policy(tmp_path / "a.safetensors", seed=1)
    pb = random_policy(tmp_path / "b.safetensors", seed=2)
    loop = closed_loop.start(pa, env=ENV, episodes=SWAP_EPISODES, max_episode_steps=SWAP_STEPS)
    with SwapClient() as client:  # what `qmlp swap` uses, without a process start-up
        assert client.connect(timeout=20) is None  # discovery (~1 s) before: the run is ~3 s on a fast machine
        loop.wait_for_episodes(1)  # a whole episode on policy a, however slow the machine
        ok, reason = client.set(str(pb), timeout=20)  # then one round trip, well before the run's end
    assert ok, reason
    run = loop.finish()
    rec = run.records  # the bag read once: the analysis below is of the same records
    obs = {o.stamp_ns: np.array(o.values) for o in rec.observations}
    swaps = [m.value for m in rec.active_policy if m.value.get("swaps")]
    assert len(swaps) == 1, "the swap is in the bag"
    since = swaps[0]["since_stamp_ns"]
    act_a, act_b = load_policy(pa).numpy_actor(), load_policy(pb).numpy_actor()
    before = after = 0
    for s in rec.steps:  # every applied action answers its own observation: no step missed
        assert s.flags == 0 and s.action_stamp_ns is not None
        x = obs[s.action_stamp_ns].astype(np.float32)
        want = (act_a if s.action_stamp_ns < since else act_b)(x)
        np.testing.assert_array_equal(np.array(s.action), want.astype(np.float64))
        before += s.action_stamp_ns < since
        after += s.action_stamp_ns >= since
    assert before >= SWAP_STEPS and after > 10 and before + after == SWAP_EPISODES * SWAP_STEPS
    assert run.analysis.swaps[0]["effect"]["delay_steps"] == 0


@pytest.mark.timeout(200)
def test_sigint_gives_finished_bag(sims):
    """Ctrl-C mid-run: `qmlp sim` says it was interrupted and leaves a finished bag (summary, statistics and
    metadata.yaml) whose recorded step count is the bag's."""
    r = sims["sigint"]
    bag, out = r.bag, r.stdout + r.stderr
    assert r.returncode != 0 and "interrupted" in out, out
    summary = read_summary(bag)  # a complete file: summary and statistics present
    assert summary.counts()[T.STEP] > 0
    assert (bag / "metadata.yaml").is_file()
    assert read_run_metadata(bag)["recorded_counts"][T.STEP] == summary.counts()[T.STEP]


@pytest.mark.timeout(200)
def test_sim_robot_interface_summary_and_bag_analyze_agree(sims):
    """`qmlp sim --interface robot`: the loop over /joint_states and /effort_controller/commands alone (no
    /qmlp/observation or /qmlp/action in the bag), and what its summary prints is what `qmlp bag analyze` finds."""
    r = sims["robot"]
    bag = r.bag
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "robot interface (effort commands)" in out and "policy node, state to command: p50" in out
    assert "bridge: watchdog 0, late 0, missing 0, rejected 0, clipped 0, dropped 0" in out
    printed = [float(line.split("return")[1].split()[0]) for line in out.splitlines() if "episode " in line
               and ": return" in line]
    counts = message_counts(bag)
    assert counts[T.JOINT_STATES] == counts[T.CLOCK] == 162 and T.OBSERVATION not in counts
    assert counts[T.EFFORT_COMMANDS] == 162 + 1  # every state answered, and the zero command at deactivate
    rc, stdout, stderr = qmlp("bag", "analyze", str(bag), "--json")
    assert rc == 0, stderr
    d = json.loads(stdout)
    assert [round(e["return"], 2) for e in d["episodes"]] == pytest.approx(printed, abs=0.006)
    assert d["run"]["interface"] == "robot" and d["run"]["command_interface"] == "effort"
    assert d["pairing"]["unanswered"] == 0 and d["pairing"]["answered"] == 162 and d["steps"]["watchdog"] == 0
    assert d["latency_ms"]["p50"] > 0 and d["policy_latency_ms"]["p50"] > 0
    rc, text, stderr = qmlp("bag", "analyze", str(bag))
    assert rc == 0, stderr
    assert "162 states, 162 commands" in text and "unstamped 1" in text and "(state to command, recorder times)" in text
