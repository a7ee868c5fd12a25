"""The bridge in realtime over real DDS: period held, late/missing counted, watchdog.

The machine is small and shared (two cores, training runs beside the tests), so the
period assertions are loose; the figures are printed (`pytest -s`) for the report.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest

from sim_bridge import topics as T
from tests.responder import Reply
from tests.test_bridge_lockstep import DT_NS, bridge_cmd, client, finished  # noqa: F401 - client is a fixture

pytestmark = [pytest.mark.ros, pytest.mark.timing]
PERIOD_S = 0.01  # HalfCheetah dt 0.05 x rate_factor 0.2


@pytest.mark.timeout(60)
def test_realtime_holds_its_period(procs, client):  # noqa: F811
    me = client(lambda ns, obs: np.zeros(6))
    n = 400
    bridge = procs.start(bridge_cmd(n, mode="realtime", rate_factor=0.2, episodes=1), "bridge")
    me.connect()
    me.spin_until(lambda: me.status.get("state") == "done", 40, "the bridge to finish")
    finished(bridge)
    st = me.status
    err = st["period_error_ms"]
    wall = np.diff(me.step_wall)
    p = np.percentile(np.abs(wall - PERIOD_S) * 1e3, [50, 90, 99])
    print(f"\nrealtime {PERIOD_S * 1e3:g} ms period, {n} ticks: bridge tick error ms {err}; "
          f"step inter-arrival at the subscriber |error| ms p50 {p[0]:.3f} p90 {p[1]:.3f} p99 {p[2]:.3f}; "
          f"late {st['late']} missing {st['missing']} overruns {st['overruns']}")
    assert err["n"] == n
    assert err["p50"] < 1.0, err  # ticks start within a millisecond of schedule, typically
    # absolute schedule: no drift, the whole run takes n periods of wall time
    assert len(me.step_wall) == n, (len(me.step_wall), len(me.obs_stamps))
    span = me.step_wall[-1] - me.step_wall[0]
    assert span == pytest.approx((n - 1) * PERIOD_S, rel=0.05)
    assert st["missing"] + st["late"] < 0.2 * n, st
    assert st["watchdog"] == 0


@pytest.mark.timeout(60)
def test_realtime_counts_late_and_missing_and_watchdog_fires(procs, client):  # noqa: F811
    start = {}

    def answer(ns, obs):
        j = (ns - start.setdefault("ns", ns)) // DT_NS
        if j < 30:
            return np.full(6, 0.2)
        if j < 60:
            return [Reply(np.full(6, 0.4), ns - DT_NS)]  # answers the previous observation: late
        if j < 90:
            return np.full(6, 0.6) if j % 3 == 0 else None  # two in three missing
        return None  # silence: the watchdog

    me = client(answer)
    bridge = procs.start(bridge_cmd(150, mode="realtime", rate_factor=0.4, episodes=1, watchdog_timeout=0.25,
                                    safe_action="[-0.5,-0.5,-0.5,-0.5,-0.5,-0.5]"), "bridge")
    me.connect()
    me.spin_until(lambda: me.status.get("state") == "done", 40, "the bridge to finish")
    finished(bridge)
    st = me.status
    steps, applied = np.array(me.steps), np.array(me.applied)
    flags = steps[:, T.STEP_FIELDS.index("flags")].astype(int)
    print(f"\nlate {st['late']} missing {st['missing']} watchdog {st['watchdog']} stale {st['stale']}")
    assert 25 <= st["late"] <= 40, st
    assert 15 <= st["missing"] <= 35, st
    assert st["watchdog"] >= 20, st  # 60 silent ticks of 20 ms, the first 0.25 s held
    assert np.all(flags[35:58] & T.FLAG_LATE)
    late_held = applied[35:58]
    assert np.all(late_held == 0.4)
    wd = flags & T.FLAG_WATCHDOG > 0
    assert wd.sum() == st["watchdog"] and np.all(applied[wd] == -0.5)
    assert np.all(wd[-20:])  # ever since the policy fell silent


@pytest.mark.timeout(60)
def test_mode_switches_at_runtime(procs, client):  # noqa: F811
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    me = client(lambda ns, obs: np.zeros(6))
    bridge = procs.start(bridge_cmd(100_000), "bridge")
    me.connect()
    params = AsyncParameterClient(me, "sim_bridge")
    assert params.wait_for_services(10)

    def set_params(**kw):
        fut = params.set_parameters([Parameter(k, value=v) for k, v in kw.items()])
        me.executor_.spin_until_future_complete(fut, timeout_sec=5)
        assert all(r.successful for r in fut.result().results), fut.result()

    me.spin_until(lambda: len(me.steps) >= 100, 20, "lockstep steps")
    set_params(mode="realtime", rate_factor=0.2)
    me.spin_until(lambda: me.status.get("period_error_ms", {}).get("n", 0) >= 50, 20, "realtime ticks")
    n = len(me.steps)
    set_params(mode="lockstep")
    me.spin_until(lambda: me.status.get("mode") == "lockstep" and len(me.steps) >= n + 300, 20, "lockstep again")
    with pytest.raises(AssertionError, match="read-only|read only"):
        set_params(env="Hopper-v5")
    bridge.signal(signal.SIGINT)
    assert bridge.wait(15) == 0
    me.spin_until(lambda: me.status.get("state") == "stopped", 5, "the last status")
    st = me.status
    assert st["watchdog"] == 0 and st["stale"] == 0, st


@pytest.mark.timeout(60)
def test_period_jitter_spreads_the_ticks(procs, client):  # noqa: F811
    me = client(lambda ns, obs: np.zeros(6))
    n, period, j = 200, 0.02, 0.25
    bridge = procs.start(bridge_cmd(n, mode="realtime", rate_factor=0.4, period_jitter=j, episodes=1), "bridge")
    me.connect()
    me.spin_until(lambda: me.status.get("state") == "done", 40, "the bridge to finish")
    finished(bridge)
    gaps = np.diff(me.step_wall)
    expected_std = period * j * np.sqrt(2 / 3)  # difference of two U(-jP, jP) offsets
    print(f"\njitter {j}: tick gap mean {gaps.mean() * 1e3:.2f} ms, std {gaps.std() * 1e3:.2f} ms "
          f"(expected {expected_std * 1e3:.2f} ms)")
    assert gaps.mean() == pytest.approx(period, rel=0.05)
    assert 0.7 * expected_std < gaps.std() < 2.0 * expected_std
    assert me.status["period_error_ms"]["p50"] < 1.0  # jittered ticks still start on their schedule
