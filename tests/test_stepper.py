"""The bridge's stepping rules (sim_bridge/stepper.py) with made-up times and messages: no ROS, no env.

Times are wall seconds chosen by the test; stamps are sim nanoseconds on a 10 ms grid.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge import topics as T
from sim_bridge.core import ActionRejected
from sim_bridge.params import BridgeConfig
from sim_bridge.stepper import (
    NO_STAMP,
    Acceptance,
    Kind,
    Stepper,
    Verdict,
    is_late,
    lockstep_fresh,
    realtime_fresh,
)

DT = 0.01
NS = 10_000_000  # one sim step
SAFE = np.array([0.1, -0.1])


class Rule:
    """The core's action rule for a 2-D action in [-1, 1] (what SimCore does, without an env)."""

    def __init__(self) -> None:
        self.safe_action = SAFE
        self.rejected = self.clipped = 0

    def validate_action(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            self.rejected += 1
            raise ActionRejected(f"bad action {list(a)}")
        if np.any(np.abs(a) > 1):
            self.clipped += 1
            return np.clip(a, -1, 1), True
        return a, False

    def reject_if_bad(self, action) -> bool:
        a = np.asarray(action, dtype=float)
        bad = a.shape != (2,) or not np.all(np.isfinite(a))
        self.rejected += bad
        return bad


def stepper(now=0.0, **cfg) -> Stepper:
    """A stepper at the start of an episode whose reset observation has stamp NS."""
    st = Stepper(Rule(), DT, BridgeConfig(**cfg), now)
    st.begin_episode(NS, now, perturb_seed=0, episode_seed=0)
    st.observe(NS)
    return st


def step(st: Stepper, d, terminal=False) -> int:
    """Take decision `d` and move to the next observation (what the node does); returns its stamp."""
    st.commit(d)
    ns = st.obs_ns + NS
    st.observe(ns, terminal)
    return ns


# --- the acceptance rule -------------------------------------------------------------------------
def test_fresh_rules_as_functions():
    assert lockstep_fresh(5, 5, answered=False) and not lockstep_fresh(5, 5, answered=True)
    assert not lockstep_fresh(4, 5, answered=False) and not lockstep_fresh(6, 5, answered=False)
    assert realtime_fresh(3, 5, episode_start_ns=2, newest_ns=None)
    assert realtime_fresh(5, 5, 2, newest_ns=4) and not realtime_fresh(4, 5, 2, newest_ns=4)
    assert not realtime_fresh(1, 5, 2, None)  # from before the episode
    assert not realtime_fresh(6, 5, 2, None)  # answers an observation not yet sent
    assert is_late(4, 5) and not is_late(5, 5)


def test_acceptance_lockstep_takes_one_answer_per_observation():
    acc = Acceptance("lockstep")
    acc.begin_episode(10)
    assert acc.judge(10) is Verdict.TAKEN
    acc.take(10)
    assert acc.judge(10) is Verdict.STALE  # a second answer
    acc.observation(20)
    assert acc.judge(10) is Verdict.STALE and acc.judge(20) is Verdict.TAKEN
    acc.observation(20)  # the same observation again (a bag replay sees it twice): no change
    acc.take(20)
    acc.observation(20)
    assert acc.judge(20) is Verdict.STALE
    acc.observation(30, terminal=True)
    assert acc.judge(30) is Verdict.TERMINAL
    acc.begin_episode(40)
    assert acc.judge(30) is Verdict.TERMINAL  # answers to the last terminal observation stay ignored
    assert acc.judge(20) is Verdict.STALE


def test_acceptance_realtime_takes_the_newest_of_this_episode():
    acc = Acceptance("realtime")
    acc.begin_episode(10)
    acc.observation(20)
    acc.observation(30)
    assert acc.judge(20) is Verdict.TAKEN
    acc.take(20)
    assert acc.judge(20) is Verdict.STALE and acc.judge(10) is Verdict.STALE  # not newer than the newest
    assert acc.judge(30) is Verdict.TAKEN and acc.judge(40) is Verdict.STALE  # 40: not sent yet
    acc.take(30)
    acc.begin_episode(50)
    assert acc.judge(30) is Verdict.STALE and acc.judge(50) is Verdict.TAKEN  # before the episode; newest reset


# --- lockstep --------------------------------------------------------------------------------------
def test_lockstep_waits_then_applies_the_answer():
    st = stepper(watchdog_timeout=0.5)
    st.start_wait(1.0)
    assert st.lockstep_decision(1.2) is None and st.deadline == 1.5
    assert st.on_action(NS, [0.5, 0.5], 1.3).verdict is Verdict.TAKEN
    d = st.lockstep_decision(1.3)
    assert d.kind is Kind.ANSWER and d.answers_ns == NS and d.flags == 0 and list(d.action) == [0.5, 0.5]
    assert st.lockstep_decision(1.3) == d  # deciding changes nothing
    ns = step(st, d)
    assert st.held[1] == NS and st.lockstep_decision(1.3) is None  # the next observation waits again
    assert st.on_action(NS, [0.5, 0.5], 1.4).verdict is Verdict.STALE  # the old observation's answer
    assert st.on_action(ns, [0.2, 0.2], 1.4).verdict is Verdict.TAKEN
    assert st.on_action(ns, [0.3, 0.3], 1.4).verdict is Verdict.STALE  # a second answer
    assert list(st.lockstep_decision(1.4).action) == [0.2, 0.2]
    assert st.n.stale == 2


def test_lockstep_watchdog_applies_the_safe_action_at_the_deadline():
    st = stepper(watchdog_timeout=0.5)
    st.start_wait(1.0)
    assert st.lockstep_decision(1.49) is None
    d = st.lockstep_decision(1.5)
    assert d.kind is Kind.WATCHDOG and d.flags == T.FLAG_WATCHDOG and d.answers_ns == NO_STAMP
    assert np.array_equal(d.action, SAFE)
    assert st.n.watchdog == 0  # counted when taken
    step(st, d)
    assert st.n.watchdog == 1
    assert st.on_action(NS, [0.5, 0.5], 1.6).verdict is Verdict.STALE  # the answer came after the step


def test_lockstep_bad_content_is_rejected_and_the_wait_goes_on():
    st = stepper()
    st.start_wait(0.0)
    r = st.on_action(NS, [np.nan, 0.0], 0.1)
    assert r.verdict is Verdict.REJECTED and "bad action" in r.reason and st.rule.rejected == 1
    assert st.lockstep_decision(0.1) is None
    r = st.on_action(NS, [2.0, 0.0], 0.2)  # out of bounds: clipped and taken
    assert r.verdict is Verdict.TAKEN and r.clipped
    d = st.lockstep_decision(0.2)
    assert d.flags == T.FLAG_CLIPPED and list(d.action) == [1.0, 0.0] and st.rule.clipped == 1


def test_answers_to_a_terminal_observation_are_ignored_but_bad_ones_counted():
    st = stepper()
    ns = step(st, st.lockstep_decision(99.0), terminal=True)
    assert st.on_action(ns, [0.0, 0.0], 99.0).verdict is Verdict.TERMINAL
    assert st.on_action(ns, [0.0], 99.0).verdict is Verdict.TERMINAL
    assert (st.rule.rejected, st.n.stale) == (1, 0)


def test_dropped_observation_holds_the_last_action():
    st = stepper(drop_prob=1.0)  # every observation dropped, the reset's included
    assert st.obs_dropped and st.n.dropped == 1
    d = st.lockstep_decision(0.0)
    assert d.kind is Kind.DROPPED and d.flags == T.FLAG_DROPPED and np.array_equal(d.action, SAFE)
    st.configure(dataclasses.replace(st.cfg, drop_prob=0.0), 0.0)
    step(st, d)
    assert not st.obs_dropped
    st.on_action(st.obs_ns, [0.3, 0.3], 0.1)
    d = st.lockstep_decision(0.1)
    st.configure(dataclasses.replace(st.cfg, drop_prob=1.0), 0.1)
    step(st, d)
    d = st.lockstep_decision(0.1)
    assert d.kind is Kind.DROPPED and list(d.action) == [0.3, 0.3] and d.answers_ns == st.obs_ns - NS


def test_drops_are_seeded_per_episode():
    def pattern(seed):
        st = Stepper(Rule(), DT, BridgeConfig(drop_prob=0.5))
        st.begin_episode(NS, 0.0, perturb_seed=3, episode_seed=seed)
        return [not st.observe(NS * (k + 1)) for k in range(40)]

    assert pattern(0) == pattern(0) and pattern(0) != pattern(1)
    assert 5 < sum(pattern(0)) < 35


def test_end_episode_counts_and_says_when_the_run_is_done():
    st = stepper(episodes=2)
    assert not st.end_episode("reset") and not st.end_episode("terminated")
    assert st.end_episode("truncated")
    assert (st.n.episodes, st.n.interrupted) == (2, 1)
    assert not stepper(episodes=0).end_episode("terminated")  # 0: forever


# --- realtime --------------------------------------------------------------------------------------
def test_realtime_schedule_is_absolute_and_restarts_after_an_overrun():
    st = stepper(mode="realtime", rate_factor=2.0)  # period 20 ms
    assert not st.scheduled and st.next_tick(1.0) == pytest.approx(1.02) and st.scheduled
    assert st.next_tick(1.01) == pytest.approx(1.02)  # a schedule runs: unchanged
    st.tick(1.021)
    st.schedule_next(1.023)  # the step took 2 ms: tick 2 is still due at t0 + 2 periods
    assert st.due == pytest.approx(1.04)
    st.tick(1.04)
    st.schedule_next(1.085)  # 25 ms behind tick 3 (due 1.06): more than a period
    assert st.n.overruns == 1 and st.due == pytest.approx(1.105)  # restarted from 1.085
    assert st.period_error_ms()["n"] == 2 and st.period_error_ms()["max"] == pytest.approx(1.0)
    st.restart(1.2)
    assert not st.scheduled


def test_realtime_period_jitter_is_uniform_within_j_periods():
    st = stepper(mode="realtime", period_jitter=0.3)
    offsets = []
    st.next_tick(0.0)
    for k in range(1, 400):
        offsets.append((st.due - k * DT) / DT)
        st.schedule_next(k * DT)
    offsets = np.array(offsets)
    assert np.all(np.abs(offsets) <= 0.3) and offsets.min() < -0.25 and offsets.max() > 0.25
    assert abs(np.mean(offsets)) < 0.05 and np.std(offsets) == pytest.approx(0.3 / np.sqrt(3), rel=0.15)


def test_realtime_answer_late_missing_and_watchdog():
    st = stepper(mode="realtime", watchdog_timeout=0.5)
    st.next_tick(0.0)
    assert st.on_action(NS, [0.5, 0.5], 0.005).verdict is Verdict.TAKEN
    d = st.tick(0.01)
    assert d.kind is Kind.ANSWER and d.flags == 0
    o2 = step(st, d)
    st.schedule_next(0.011)
    # no new action: the held one again, flagged late, counted missing
    d = st.tick(0.02)
    assert d.kind is Kind.MISSING and d.flags == T.FLAG_LATE and d.answers_ns == NS
    o3 = step(st, d)
    assert st.n.missing == 1
    # an answer to o2 arrives while o3 is current: taken (newest), applied late
    assert st.on_action(o2, [0.2, 0.2], 0.025).verdict is Verdict.TAKEN
    d = st.tick(0.03)
    assert d.kind is Kind.LATE and d.flags == T.FLAG_LATE and d.answers_ns == o2
    step(st, d)
    assert st.n.late == 1
    assert st.on_action(o3, [0.9, 0.9], 0.031).verdict is Verdict.TAKEN
    assert st.on_action(o2, [0.9, 0.9], 0.032).verdict is Verdict.STALE  # older than the newest taken
    # silence for more than watchdog_timeout since the last valid action
    assert st.realtime_decision(0.53).kind is not Kind.WATCHDOG
    d = st.realtime_decision(0.532)
    assert d.kind is Kind.WATCHDOG and d.flags == T.FLAG_WATCHDOG
    st.restart(0.6)  # e.g. a resume: the watchdog counts from now
    assert st.realtime_decision(0.61).kind is not Kind.WATCHDOG


def test_realtime_flags_a_dropped_observation_beside_the_choice():
    st = stepper(mode="realtime", drop_prob=1.0)
    st.next_tick(0.0)
    d = st.tick(0.01)
    assert d.kind is Kind.MISSING and d.flags == T.FLAG_DROPPED | T.FLAG_LATE


# --- settings at runtime ---------------------------------------------------------------------------
def test_switching_to_lockstep_keeps_an_answer_to_the_current_observation():
    st = stepper(mode="realtime")
    st.next_tick(0.0)
    st.on_action(NS, [0.4, 0.4], 0.001)
    st.configure(dataclasses.replace(st.cfg, mode="lockstep"), 0.002)
    assert not st.scheduled
    d = st.lockstep_decision(0.002)
    assert d.kind is Kind.ANSWER and list(d.action) == [0.4, 0.4]
    assert st.on_action(NS, [0.1, 0.1], 0.003).verdict is Verdict.STALE  # it counts as answered


def test_a_rate_change_restarts_the_schedule_and_the_watchdog_clock():
    st = stepper(mode="realtime", watchdog_timeout=0.5)
    st.next_tick(0.0)
    st.configure(dataclasses.replace(st.cfg, rate_factor=0.5), 2.0)
    assert not st.scheduled and st.last_valid == 2.0
    assert st.next_tick(2.0) == pytest.approx(2.005)
    st.configure(dataclasses.replace(st.cfg, obs_noise=0.1), 3.0)  # not a schedule setting
    assert st.scheduled


def test_a_new_episode_resets_the_hold_and_the_newest_action():
    st = stepper(mode="realtime")
    st.next_tick(0.0)
    st.on_action(NS, [0.4, 0.4], 0.001)
    step(st, st.tick(0.01))
    st.begin_episode(5 * NS, 0.02, 0, 1)
    st.observe(5 * NS)
    assert st.held == (SAFE, NO_STAMP) and not st.scheduled
    d = st.tick(0.03)
    assert d.kind is Kind.MISSING and np.array_equal(d.action, SAFE)


def test_simcore_is_an_action_rule():
    from sim_bridge.core import SimCore

    core = SimCore("Pendulum-v1")
    try:
        st = Stepper(core, core.info.dt, BridgeConfig())
        st.begin_episode(NS, 0.0, 0, 0)
        st.observe(NS)
        assert st.on_action(NS, [float("inf")], 0.0).verdict is Verdict.REJECTED and core.counters.rejected == 1
        assert st.on_action(NS, [5.0], 0.0).clipped and core.counters.clipped == 1
        ns = step(st, st.lockstep_decision(0.0), terminal=True)
        st.on_action(ns, [1.0, 2.0], 0.0)
        assert core.counters.rejected == 2
    finally:
        core.close()
