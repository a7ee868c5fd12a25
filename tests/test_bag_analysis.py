"""`qmlp bag analyze` / `compare` checked against bags whose every message the test chose.

No ROS processes: messages are serialized with rclpy and written with BagWriter at log
times the test picks. The scenario (lockstep, dt = 10 ms of sim time, one step per 1 ms
of wall time) is spelled out in `write_lockstep_bag`; the expected numbers below are
worked out by hand from it.
"""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

from qmlp_ros.bag import analysis as an
from qmlp_ros.bag.writer import BagWriter
from sim_bridge import topics as T
from tests.ros_helpers import qmlp_cmd

DT = 10_000_000  # sim step, ns
PERIOD = 1_000_000  # wall ns per step in the lockstep bag
T0 = 1_700_000_000_000_000_000
W, L, C, D = T.FLAG_WATCHDOG, T.FLAG_LATE, T.FLAG_CLIPPED, T.FLAG_DROPPED


class Loop:
    """Writes what the bridge, policy node and status topics would publish, at chosen times."""

    def __init__(self, path, meta):
        self.w = BagWriter(path, run_metadata=meta)
        js, st = "sensor_msgs/msg/JointState", "std_msgs/msg/String"
        self.ch = {t: self.w.add_topic(t, js) for t in (T.OBSERVATION, T.ACTION, T.STEP)}
        self.ch |= {t: self.w.add_topic(t, st) for t in (T.EPISODE, T.ACTIVE_POLICY, T.POLICY_STATUS,
                                                           T.BRIDGE_STATUS)}
        self.sim, self.wall = 0, T0
        self.obs_log: dict[int, int] = {}  # observation stamp -> its log time
        self.latencies: list[int] = []  # first-answer latencies written, ns
        self.episode, self.step_i = -1, 0

    def _js(self, stamp, names=(), position=(), effort=()):
        from sensor_msgs.msg import JointState

        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        m.name, m.position, m.effort = list(names), [float(x) for x in position], [float(x) for x in effort]
        return m

    def _put(self, topic, msg, log_ns):
        from rclpy.serialization import serialize_message

        self.w.write(self.ch[topic], serialize_message(msg), log_ns)

    def json(self, topic, value, log_ns=None):
        from std_msgs.msg import String

        self._put(topic, String(data=json.dumps(value)), self.wall if log_ns is None else log_ns)

    def observe(self, dropped=False):
        """Publish the observation of the current sim time (unless dropped); returns its stamp."""
        if not dropped:
            self._put(T.OBSERVATION, self._js(self.sim, position=[self.sim / DT, 0.5]), self.wall)
            self.obs_log[self.sim] = self.wall
        return self.sim

    def reset(self, dropped=False):
        self.episode += 1
        self.step_i = 0
        self.sim += DT
        self.wall += 50 * PERIOD  # resets take a while: these gaps must not count as periods
        self.json(T.EPISODE, {"event": "start", "episode": self.episode, "stamp": self.sim / 1e9})
        return self.observe(dropped)

    def answer(self, stamp, latency_ns, first=True):
        """The policy's action for observation `stamp`: effort = [stamp/DT, -stamp/DT]."""
        k = stamp / DT
        self._put(T.ACTION, self._js(stamp, effort=[k, -k]), self.obs_log[stamp] + latency_ns)
        if first:
            self.latencies.append(latency_ns)

    def step(self, reward, applied, flags=0, terminated=False, truncated=False, dropped=False, step_wall=PERIOD):
        """One env step applying the answer to observation `applied` (None: the safe action, zeros)."""
        self.sim += DT
        self.wall += step_wall
        self.step_i += 1
        action = [0.0, 0.0] if applied is None else [applied / DT, -applied / DT]
        values = [reward, float(terminated), float(truncated), float(self.episode), float(self.step_i),
                  math.nan if applied is None else applied / 1e9, float(flags)]
        stamp = self.observe(dropped)  # the bridge publishes the next observation before the step record
        self._put(T.STEP, self._js(stamp, T.STEP_FIELDS, values, action), self.wall + 5_000)
        return stamp

    def end(self, ret, length, reason):
        self.json(T.EPISODE, {"event": "end", "episode": self.episode, "return": ret, "length": length,
                              "reason": reason})

    def close(self):
        self.w.close()


def write_lockstep_bag(path):
    """Four episodes; the comments say what each step shows."""
    lp = Loop(path, {"env": "Test-v0", "seed": 7, "mode": "lockstep", "policy": "a.qmlp"})
    lp.json(T.ACTIVE_POLICY, {"path": "a.qmlp", "sha256": "aa", "since_stamp_ns": None, "since_observation": 0,
                              "swaps": 0})
    # --- episode 0: rewards 1..5, terminated; obs 3 unanswered -> watchdog at step 4 -------------
    o = lp.reset()
    for j, r in enumerate([1, 2, 3, 4, 5], start=1):
        if j == 4:
            o = lp.step(r, None, W)
            continue
        lp.answer(o, 200_000 + 10_000 * j)
        o = lp.step(r, o, L | C if j == 2 else 0, terminated=j == 5)
    lp.answer(o, 300_000)  # the policy answers the terminal observation too; the bridge ignores it,
    lp.answer(o, 310_000, first=False)  # and a second answer to it is not stale either
    lp.end(15.0, 5, "terminated")
    # --- episode 1: 0.5 per step, truncated at 4; obs 1 answered after the watchdog fired (stale),
    # obs 2 answered twice (the second is stale); the terminal observation is not answered -----
    o = lp.reset()
    lp.answer(o, 250_000)
    o = lp.step(0.5, o)
    lp.answer(o, 1_500_000)  # arrives after step 2's record: too late
    late = o
    o = lp.step(0.5, None, W)
    assert lp.obs_log[late] + 1_500_000 > lp.wall
    lp.answer(o, 400_000)
    lp.answer(o, 450_000, first=False)
    o = lp.step(0.5, o)
    lp.answer(o, 350_000)
    o = lp.step(0.5, o, truncated=True)
    lp.end(999.0, 4, "truncated")  # the bridge's figure disagrees: analysis must use the rewards
    # --- episode 2: -1 per step, cut by a reset after 3 steps; obs 1 dropped -> step 2 holds obs 0's action
    o0 = o = lp.reset()
    lp.answer(o, 220_000)
    o = lp.step(-1, o, dropped=True)
    o = lp.step(-1, o0, D)
    lp.answer(o, 230_000)
    o = lp.step(-1, o)
    lp.answer(o, 240_000)
    lp.end(-3.0, 3, "reset")
    # --- episode 3: 1.0 per step, truncated at 6; action latency 2 (steps 1-2 safe, step j applies
    # obs j-3); the policy is swapped at observation 2, so the swap takes effect at step 5 --------
    obs = [lp.reset()]
    lp.answer(obs[0], 260_000)
    for j in range(1, 7):
        if j == 2:
            lp.json(T.ACTIVE_POLICY, {"path": "b.qmlp", "sha256": "bb", "since_stamp_ns": lp.sim + DT,
                                      "since_observation": 14, "swaps": 1})
        obs.append(lp.step(1.0, obs[j - 3] if j >= 3 else None, truncated=j == 6))
        lp.answer(obs[j], 270_000 + 1_000 * j)
    lp.end(6.0, 6, "truncated")
    lp.json(T.POLICY_STATUS, {"actions": 10, "latency_ms": {"p50": 9.0, "p95": 9.0, "p99": 9.0, "max": 9.0}})
    lp.json(T.POLICY_STATUS, {"actions": 20, "latency_ms": {"p50": 0.05, "p95": 0.07, "p99": 0.08, "max": 0.2}})
    lp.json(T.BRIDGE_STATUS, {"state": "done", "mode": "lockstep", "stale": 2, "watchdog": 2})
    lp.close()
    return lp, obs[2]


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "lockstep"
    lp, swap_stamp = write_lockstep_bag(path)
    return path, lp, swap_stamp, an.analyze(path)


def test_returns_and_lengths_come_from_the_step_rewards(lockstep):
    _, _, _, a = lockstep
    got = [(e["episode"], e["return"], e["length"], e["end"]) for e in a.episodes]
    assert got == [(0, 15.0, 5, "terminated"), (1, 2.0, 4, "truncated"), (2, -3.0, 3, "reset"),
                   (3, 6.0, 6, "truncated")]
    assert a.episodes[1]["event_return"] == 999.0  # shown, not used
    assert any("disagrees" in w for w in a.warnings)
    r = a.returns
    assert (r["n"], r["incomplete"], r["min"], r["max"], r["length_mean"]) == (3, 1, 2.0, 15.0, 5.0)
    assert r["mean"] == pytest.approx(23 / 3)
    assert r["std"] == pytest.approx(math.sqrt(((15 - 23 / 3) ** 2 + (2 - 23 / 3) ** 2 + (6 - 23 / 3) ** 2) / 3))
    assert a.steps == {"n": 18, "late": 1, "watchdog": 2, "clipped": 1, "dropped": 1, "missing_records": 0}


def test_pairing_unanswered_stale_and_lags(lockstep):
    _, lp, _, a = lockstep
    p = a.pairing
    assert (p["observations"], p["actions"], p["answered"]) == (21, 21, 19)
    ep0_obs3 = 4 * DT  # reset tick + 3 steps
    assert p["unanswered"] == 1 and p["unanswered_stamps_ns"] == [ep0_obs3]
    assert (p["terminal_observations"], p["orphans"], p["duplicates"], p["stale"]) == (3, 0, 2, 2)
    assert p["lag_steps"] == {"0": 9, "1": 1, "2": 4}
    lags = an.step_lags(lockstep[0])
    ep3 = [lg.lag_steps for lg in lags if lg.episode == 3]
    assert ep3 == [None, None, 2, 2, 2, 2]  # latency 2 shows as 2 steps
    assert [lg.lag_steps for lg in lags if lg.episode == 2] == [0, 1, 0]
    assert len(lp.latencies) == 19


def test_episode_boundaries_without_an_episode_index_change():
    def rec(step, term=False, trunc=False):
        return an.StepRecord(0, step * DT, 1.0, term, trunc, 0, step, None, 0, ())

    groups = an.split_episodes([rec(1), rec(2, trunc=True), rec(1), rec(2, term=True), rec(1)])
    assert [[s.step for s in g] for g in groups] == [[1, 2], [1, 2], [1]]
    ends = [an.episode_summary(g, last=i == 2)["end"] for i, g in enumerate(groups)]
    assert ends == ["truncated", "terminated", "unfinished"]


def test_latency_from_recorder_times_and_the_nodes_own(lockstep):
    _, lp, _, a = lockstep
    ms = np.array(lp.latencies) / 1e6
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    assert a.latency_ms["n"] == 19
    assert a.latency_ms["max"] == pytest.approx(1.5)
    assert a.latency_ms["p50"] == pytest.approx(p50) and a.latency_ms["p50"] == pytest.approx(0.271)
    assert a.latency_ms["p95"] == pytest.approx(p95) and a.latency_ms["p99"] == pytest.approx(p99)
    assert a.policy_latency_ms == {"p50": 0.05, "p95": 0.07, "p99": 0.08, "max": 0.2}  # the last status
    assert a.bridge_status["stale"] == 2 and a.jitter is None  # lockstep: no jitter section


def test_action_statistics_are_of_the_applied_actions(lockstep):
    _, _, _, a = lockstep
    # applied first components (observation stamp / dt; 0 = safe): ep0 1,2,3,0,5; ep1 7,0,9,10; ep2 12,12,14;
    # ep3 0,0,16,17,18,19
    first = [1, 2, 3, 0, 5, 7, 0, 9, 10, 12, 12, 14, 0, 0, 16, 17, 18, 19]
    assert a.actions["n"] == 18 and a.actions["dim"] == 2
    assert a.actions["mean"] == pytest.approx([np.mean(first), -np.mean(first)])
    assert a.actions["std"] == pytest.approx([np.std(first), np.std(first)])
    assert a.actions["min"] == [0.0, -19.0] and a.actions["max"] == [19.0, 0.0]


def test_swap_point(lockstep):
    _, _, swap_stamp, a = lockstep
    assert len(a.swaps) == 1
    s = a.swaps[0]
    assert (s["path"], s["since_stamp_ns"], s["observation"]) == ("b.qmlp", swap_stamp, {"episode": 3, "index": 2})
    eff = s["effect"]
    assert (eff["index"], eff["episode"], eff["step"], eff["delay_steps"]) == (16, 3, 5, 2)
    assert eff["stamp_ns"] == swap_stamp + 3 * DT


def test_realtime_jitter_and_stale_actions(tmp_path):
    lp = Loop(tmp_path / "rt", {"mode": "realtime", "rate_factor": 0.2, "dt": 0.01})  # nominal 2 ms
    ms = 1_000_000
    # --- episode 0: six steps, wall gaps 2, 2, 2.5, 1, 2, 4 ms; truncated ---------------------------
    o = [lp.reset()]
    lp.answer(o[0], 100_000)
    o.append(lp.step(1.0, o[0], step_wall=2 * ms))
    lp.answer(o[1], 100_000)
    lp.answer(o[1], 150_000, first=False)  # a second answer: stale
    o.append(lp.step(1.0, o[1], step_wall=2 * ms))
    lp.answer(o[2], 2_550_000)  # after step 3; taken (newest so far), then replaced by o3's answer: not stale
    o.append(lp.step(1.0, o[1], L, step_wall=2_500_000))  # step 3 holds o1's action
    lp.answer(o[3], 100_000)
    o.append(lp.step(1.0, o[3], step_wall=1 * ms))
    lp.answer(o[4], 2_200_000)  # arrives after o5's answer was taken: older than the newest, stale
    o.append(lp.step(1.0, o[3], L, step_wall=2 * ms))  # step 5 holds o3's action
    lp.answer(o[5], 100_000)
    o.append(lp.step(1.0, o[5], step_wall=4 * ms, truncated=True))
    # --- episode 1: four steps 2 ms apart, terminated; o3 is answered only after the next reset ------
    o = [lp.reset()]  # the reset's 50 ms gap is not a period
    for k in range(3):
        lp.answer(o[k], 100_000)
        o.append(lp.step(1.0, o[k], step_wall=2 * ms))
    o.append(lp.step(1.0, o[2], L, step_wall=2 * ms, terminated=True))  # step 4 holds o2's action
    late = o[3]
    # --- episode 2: one step; episode 1's o3 answered now, newer than any taken but from before
    # this episode: stale -------------------------------------------------------------------
    o = lp.reset()
    lp.answer(late, 50_000_000 + 2 * ms + 50_000)
    lp.answer(o, 100_000)
    lp.step(1.0, o, step_wall=2 * ms, terminated=True)
    lp.close()
    a = an.analyze(tmp_path / "rt")
    j = a.jitter
    # intervals between step records: 2 2.5 1 2 4 | 2 2 2 -> |error| 0 .5 1 0 2 | 0 0 0
    assert (j["n"], j["nominal_period_ms"], j["nominal_source"]) == (8, 2.0, "dt x rate_factor")
    assert j["within_1ms"] == pytest.approx(7 / 8)
    assert j["abs_error_ms"]["p50"] == 0.0 and j["abs_error_ms"]["max"] == pytest.approx(2.0)
    assert j["abs_error_ms"]["p95"] == pytest.approx(1.65)  # between 1 and 2 at 0.95 x 7 = 6.65
    assert j["mean_period_ms"] == pytest.approx(17.5 / 8)
    assert a.returns["mean"] == pytest.approx(11 / 3) and a.returns["std"] == pytest.approx(np.std([6, 4, 1]))
    assert a.pairing["lag_steps"] == {"0": 8, "1": 3} and a.steps["late"] == 3
    assert a.pairing["stale"] == 3  # the duplicate, o4's, episode 1's o3; o2's was taken, then replaced
    # without rate_factor the median interval is the nominal, with a warning
    rec = an.read_records(tmp_path / "rt")
    rec.metadata.pop("rate_factor")
    b = an.analyze_records(rec, "rt")
    assert b.jitter["nominal_period_ms"] == pytest.approx(2.0) and "median" in b.jitter["nominal_source"]
    assert any("rate_factor" in w for w in b.warnings)


def test_cli_analyze_json_and_plots(lockstep, tmp_path):
    bag = lockstep[0]
    out = subprocess.run(qmlp_cmd("bag", "analyze", str(bag), "--json", "--plot", str(tmp_path / "plots")),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["returns"]["n"] == 3 and d["swaps"][0]["effect"]["step"] == 5
    assert d["episodes"][3]["return"] == 6.0 and d["latency_ms"]["max"] == pytest.approx(1.5)
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["latency.png", "returns.png", "swap_1.png"]
    for p in (tmp_path / "plots").iterdir():
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    assert sorted(d["plots"]) == sorted(str(tmp_path / "plots" / n) for n in names)


def test_compare_side_by_side(lockstep, tmp_path, capsys):
    from qmlp_ros.cli.main import main

    lp = Loop(tmp_path / "b", {"mode": "lockstep"})
    for ret in (3.0, 5.0):  # returns 6 and 10: mean 8, std 2
        o = lp.reset()
        for j in (1, 2):
            lp.answer(o, 100_000)
            o = lp.step(ret, o, terminated=j == 2)
    lp.close()
    assert main(["bag", "compare", str(lockstep[0]), str(tmp_path / "b"), "--json"]) == 0
    c = json.loads(capsys.readouterr().out)
    assert c["a"]["return_mean"] == pytest.approx(23 / 3) and c["b"]["return_mean"] == 8.0
    assert c["return_difference"] == pytest.approx(8.0 - 23 / 3)
    assert c["remark"].startswith("within seed spread")
    assert (c["a"]["watchdog"], c["b"]["watchdog"], c["a"]["swaps"], c["b"]["episodes"]) == (2, 0, 1, 2)
    assert main(["bag", "compare", str(lockstep[0]), str(tmp_path / "b")]) == 0
    assert "return B - A" in capsys.readouterr().out
    # a large difference is not within the spread; one episode is not enough to judge
    far = an.compare(lockstep[3], an.analyze(tmp_path / "b"))
    far_b = an.analyze_records(_shift_rewards(an.read_records(tmp_path / "b"), 100.0), "b+100")
    assert "not within" in an.compare(lockstep[3], far_b)["remark"] and far["remark"].startswith("within")
    one = an.analyze_records(_first_episode(an.read_records(tmp_path / "b")), "one")
    assert an.compare(lockstep[3], one)["remark"].startswith("not enough episodes")


def test_text_report_and_errors(lockstep, tmp_path, capsys):
    from qmlp_ros.cli.main import main

    assert main(["bag", "analyze", str(lockstep[0])]) == 0
    text = capsys.readouterr().out
    assert "episode    1  return       2.0000  length      4  truncated  (bridge said 999)" in text
    assert "swap 1: b.qmlp from observation 2 of episode 3; effect at step 5 of episode 3" in text
    assert main(["bag", "analyze", str(tmp_path / "nothing")]) == 2
    assert "no such bag" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["bag", "analyze", str(lockstep[0]), "--plot", str(tmp_path / "file")]) == 2
    assert "choose a writable --plot DIR" in capsys.readouterr().err
    # a bag without step records: analysed, with a warning, and nothing to plot but the latency
    lp = Loop(tmp_path / "obs_only", {})
    lp.answer(lp.reset(), 100_000)
    lp.close()
    a = an.analyze(tmp_path / "obs_only")
    assert a.returns["n"] == 0 and a.episodes == [] and a.latency_ms["n"] == 1 and a.swaps == []
    assert any("no /qmlp/step records" in w for w in a.warnings)
    assert json.loads(json.dumps(a.to_dict(), allow_nan=False))["steps"]["n"] == 0


def _shift_rewards(rec, by):
    rec.steps = [s._replace(reward=s.reward + by) for s in rec.steps]
    return rec


def _first_episode(rec):
    rec.steps = [s for s in rec.steps if s.episode == 0]
    return rec


def test_stale_replays_the_bridges_rule_and_trusts_the_step_records():
    """an.stale_actions is sim_bridge.stepper.Acceptance over recorder order; what a step applied was taken."""
    def obs(log, k):
        return an.Stamped(log, k * DT, (0.0,))

    def step(log, k, applied):  # the step after observation k-1 (stamp k), applying `applied`'s answer
        return an.StepRecord(log, k * DT, 0.0, False, False, 0, k - 1, None if applied is None else applied * DT,
                             0, ())

    observations = [obs(100, 1), obs(200, 2), obs(300, 3)]
    steps = [step(200, 2, 1), step(300, 3, None)]
    actions = [an.Stamped(205, 1 * DT, ()),  # applied by the step logged at 200: heard late, taken
               an.Stamped(210, 1 * DT, ()),  # a second answer: stale
               an.Stamped(310, 2 * DT, ()),  # after the watchdog step moved on to 3: stale
               an.Stamped(320, 3 * DT, ()),  # the current observation's: taken
               an.Stamped(330, 5 * DT, ())]  # answers no observation sent: stale
    assert an.stale_actions(observations, actions, steps, "lockstep", {DT}) == 3
    # realtime: 1 (late but applied), then 2 and 3 are newer: taken; 1 again and 5 (future): stale
    actions = [an.Stamped(205, DT, ()), an.Stamped(310, 2 * DT, ()), an.Stamped(320, 3 * DT, ()),
               an.Stamped(330, DT, ()), an.Stamped(340, 5 * DT, ())]
    assert an.stale_actions(observations, actions, steps, "realtime", {DT}) == 2
