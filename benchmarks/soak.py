"""Soak: a long run with recording, watching memory, lost messages and (realtime) the tick schedule.

A benchmark, not a test (it takes minutes). `qmlp sim`'s loop (bridge + policy node +
recorder processes, through qmlp_ros.launcher.SimRun) runs HalfCheetah-v5 with the shipped
TD3 Q-MLP policy for --steps env steps (episodes of --episode-steps), in lockstep or, with
`--mode realtime --rate-factor F`, on the bridge's wall schedule (period = dt x F: 5 ms at
F 0.1, ten times faster than real time), in a ROS domain of its own, loopback only. Reported:
  - RSS of each process (bridge, policy node, recorder) sampled every --sample-s seconds:
    at the start (the first sample once the first episode has ended, so start-up
    allocations are not counted as growth), at the end (the last sample before the bridge
    finished), the peak, and growth = end - start;
  - messages lost per topic: what each node says it sent (bridge_status steps and
    episodes, the policy node's own counts printed at its exit) against what the bag holds.
  - realtime only: the tick error (tick time minus its scheduled time), from every
    /qmlp/bridge_status in the bag (each has period_error_ms over the bridge's last 2000
    ticks): in the first 10 % of the steps (the last status at or before 10 %), in the last
    10 % (the final status), and at every tenth of the run; late, missing, overruns and
    watchdog counts in all, and within the first and last 10 %.
Targets (issue 9, issue 18): 0 messages lost, RSS growth < 50 MB per process; realtime: no
drift, the last 10 %'s p99 tick error at most 1 ms above the first 10 %'s.

    .venv/bin/python benchmarks/soak.py                       # 100k steps (a few minutes)
    .venv/bin/python benchmarks/soak.py --steps 10000 --json  # a short look, JSON for scripts
    .venv/bin/python benchmarks/soak.py --mode realtime --rate-factor 0.1   # 36k steps: 30 min sim, 3 min wall

The bag is written to a temp dir and deleted afterwards unless --keep-bag.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ENV = "HalfCheetah-v5"
POLICY = ROOT / "policies/shipped/HalfCheetah-v5-td3-qmlp.safetensors"
TARGETS = {"lost_messages": 0, "rss_growth_mb": 50.0, "tick_p99_drift_ms": 1.0}
DT = 0.05  # HalfCheetah-v5's env step, s of sim time
REALTIME_STEPS = 36_000  # 30 minutes of sim time
PARTS = ("bridge", "policy_node", "recorder")


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process from /proc (MB), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class Sampler:
    """RSS of each part every `period` seconds, in a thread, until stopped."""

    def __init__(self, pids: dict[str, int], period: float) -> None:
        self.pids, self.period = pids, period
        self.samples: dict[str, list[tuple[float, float]]] = {n: [] for n in pids}
        self.start_after: float | None = None
        """monotonic time of the first episode's end: samples before it are warm-up (set before summary)"""
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            for name, pid in self.pids.items():
                v = rss_mb(pid)
                if v is not None:
                    self.samples[name].append((now, v))
            self._stop.wait(self.period)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)

    def summary(self, end_before: float) -> dict[str, dict]:
        out = {}
        for name, ss in self.samples.items():
            ss = [s for s in ss if s[0] <= end_before]
            warm = [s for s in ss if self.start_after is not None and s[0] >= self.start_after] or ss
            if not warm:
                out[name] = {}
                continue
            start, end = warm[0][1], warm[-1][1]
            out[name] = {"start_mb": round(start, 1), "end_mb": round(end, 1),
                         "peak_mb": round(max(v for _, v in ss), 1), "growth_mb": round(end - start, 1),
                         "samples": len(warm)}
        return out


def policy_counts(log: str) -> dict:
    m = re.search(r"policy_node counts: (\{.*\})", Path(log).read_text(errors="replace"))
    return json.loads(m.group(1)) if m else {}


def lost_messages(bag: Path, bridge: dict, policy: dict) -> dict[str, dict]:
    """Per topic: sent (the node's own count), recorded (the bag's), lost = sent - recorded."""
    from qmlp_ros.bag.reader import read_summary
    from sim_bridge import topics as T

    counts = read_summary(bag).counts()
    # the bridge publishes one observation, joint state and clock per step and per reset
    per_step_and_reset = bridge["steps"] + bridge["episodes"] + bridge.get("interrupted", 0)
    sent = {T.STEP: bridge["steps"], T.OBSERVATION: per_step_and_reset, T.JOINT_STATES: per_step_and_reset,
            T.CLOCK: per_step_and_reset, T.ACTION: policy.get("actions")}
    return {t: {"sent": n, "recorded": counts.get(t, 0), "lost": None if n is None else n - counts.get(t, 0)}
            for t, n in sent.items()}


COUNTERS = ("late", "missing", "overruns", "watchdog")


def tick_report(bag: Path, total_steps: int) -> dict:
    """Tick error and late/missing counts over the run, from the bridge's statuses in the bag (module docstring)."""
    from qmlp_ros.bag.reader import iter_messages
    from sim_bridge import topics as T

    sts = [json.loads(m.msg.data) for m in iter_messages(bag, topics=[T.BRIDGE_STATUS])]
    sts = [st for st in sts if st.get("period_error_ms") and st.get("steps")]
    if not sts:
        return {}

    def at(frac: float) -> dict:  # the last status at or before this fraction of the steps (else the first)
        before = [st for st in sts if st["steps"] <= frac * total_steps]
        return before[-1] if before else sts[0]

    def counts(a: dict, b: dict) -> dict:
        return {k: b.get(k, 0) - a.get(k, 0) for k in COUNTERS}

    first, last = at(0.1), sts[-1]
    before_last = at(0.9)
    zero = dict.fromkeys(COUNTERS, 0)
    return {
        "first_10pct": {"at_step": first["steps"], **first["period_error_ms"], **counts(zero, first)},
        "last_10pct": {"at_step": last["steps"], **last["period_error_ms"], **counts(before_last, last)},
        "over_time": [{"at_step": st["steps"], **st["period_error_ms"]} for st in (at(d / 10) for d in range(1, 11))],
        "totals": {k: last.get(k, 0) for k in COUNTERS},
        "statuses": len(sts),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep", help="the bridge's mode")
    ap.add_argument("--rate-factor", type=float, default=1.0,
                    help="realtime: wall seconds per step = dt x this (0.1: ten times faster than real time)")
    ap.add_argument("--steps", type=int, default=None,
                    help=f"env steps in all (default: 100,000 lockstep; realtime {REALTIME_STEPS:,}, 30 min of sim time)")
    ap.add_argument("--episode-steps", type=int, default=1000, help="time limit per episode")
    ap.add_argument("--sample-s", type=float, default=1.0, help="seconds between RSS samples")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds before the run counts as failed")
    ap.add_argument("--keep-bag", action="store_true", help="keep the bag (printed path)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    if args.steps is None:
        args.steps = REALTIME_STEPS if args.mode == "realtime" else 100_000
    if args.steps % args.episode_steps:
        ap.error(f"--steps ({args.steps}) must be a multiple of --episode-steps ({args.episode_steps})")
    episodes = args.steps // args.episode_steps

    from qmlp_ros.launcher import SimConfig, SimRun, bridge_config
    from qmlp_ros.testing import leased_domain
    from sim_bridge.ros_process import ensure_local_discovery

    ensure_local_discovery()
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    if not args.json:
        print(f"uptime: {uptime}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="qmlp-soak-"))
    bag = tmp / "bag"
    try:
        with leased_domain() as domain:
            cfg = SimConfig(env=ENV, policy=str(POLICY), bridge=bridge_config(episodes=episodes, mode=args.mode,
                                                                              rate_factor=args.rate_factor),
                            bag=str(bag),
                            max_episode_steps=args.episode_steps, timeout=args.timeout, log_dir=str(tmp / "logs"))
            t0 = time.monotonic()
            ends: list[float] = []  # monotonic time of each episode end

            def on_episode(e: dict) -> None:
                ends.append(time.monotonic())
                n = len(ends)
                if not args.json and n % max(1, episodes // 10) == 0:
                    print(f"  {n:>4}/{episodes} episodes, {ends[-1] - t0:6.1f} s", flush=True)

            run = SimRun(cfg, on_episode=on_episode, meta={"purpose": "soak"})
            sampler = Sampler(run.pids, args.sample_s)
            res = run.wait()
            wall = time.monotonic() - t0
            sampler.stop()
            sampler.start_after = ends[0] if ends else None
            rss = sampler.summary(end_before=(ends[-1] if ends else time.monotonic()) + args.sample_s)
            policy = policy_counts(res.logs["policy_node"])
            lost = lost_messages(bag, res.bridge_status, policy)
            ticks = tick_report(bag, res.bridge_status.get("steps") or args.steps) if args.mode == "realtime" else {}
    finally:
        if not args.keep_bag:
            shutil.rmtree(tmp, ignore_errors=True)
    total_lost = sum(v["lost"] or 0 for v in lost.values())
    worst_growth = max((r.get("growth_mb", 0.0) for r in rss.values()), default=0.0)
    targets = {"lost_messages": {"target": 0, "got": total_lost, "met": total_lost == 0},
               "rss_growth_mb": {"target": f"< {TARGETS['rss_growth_mb']:g}", "got": worst_growth,
                                 "met": worst_growth < TARGETS["rss_growth_mb"]}}
    if ticks:
        drift = round(ticks["last_10pct"]["p99"] - ticks["first_10pct"]["p99"], 3)
        targets["tick_p99_drift_ms"] = {"target": f"<= {TARGETS['tick_p99_drift_ms']:g}", "got": drift,
                                        "met": drift <= TARGETS["tick_p99_drift_ms"]}
    out = {"uptime": uptime, "domain": domain, "ok": res.ok, "failures": res.failures,
           "mode": args.mode, "rate_factor": args.rate_factor if args.mode == "realtime" else None,
           "sim_time_s": round((res.bridge_status.get("steps") or 0) * DT, 1),
           "steps": res.bridge_status.get("steps"),
           "episodes": len(res.episodes), "wall_s": round(wall, 1), "steps_per_s": res.steps_per_s,
           "rss": rss, "messages": lost, "lost_total": total_lost, "ticks": ticks, "targets": targets,
           "bag": str(bag) if args.keep_bag else None}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        mode = "lockstep" if args.mode == "lockstep" else f"realtime (rate factor {args.rate_factor:g})"
        print(f"{out['steps'] or 0:,} {mode} steps ({out['sim_time_s']:,.0f} s of sim time), {out['episodes']} "
              f"episodes in {wall:.1f} s ({res.steps_per_s or 0:,.0f} steps/s, the bridge's clock); ok {res.ok}")
        for f in res.failures:
            print(f"FAILED: {f}")
        print(f"{'process':<12} {'start MB':>9} {'end MB':>9} {'peak MB':>9} {'growth MB':>10}")
        for name in PARTS:
            r = rss.get(name) or {}
            print(f"{name:<12} {r.get('start_mb', float('nan')):>9.1f} {r.get('end_mb', float('nan')):>9.1f} "
                  f"{r.get('peak_mb', float('nan')):>9.1f} {r.get('growth_mb', float('nan')):>10.1f}")
        print(f"{'topic':<20} {'sent':>9} {'recorded':>9} {'lost':>6}")
        for t, v in lost.items():
            print(f"{t:<20} {v['sent'] if v['sent'] is not None else '?':>9} {v['recorded']:>9} "
                  f"{v['lost'] if v['lost'] is not None else '?':>6}")
        if ticks:
            print(f"tick error, ms (tick time - scheduled), from {ticks['statuses']} bridge statuses, each over the "
                  f"last 2000 ticks:")
            print(f"{'window':<14} {'at step':>8} {'p50':>7} {'p90':>7} {'p99':>7} {'max':>7} {'<=1ms':>7} "
                  + " ".join(f"{k:>8}" for k in COUNTERS))
            for name in ("first_10pct", "last_10pct"):
                w = ticks[name]
                print(f"{name:<14} {w['at_step']:>8} {w['p50']:>7.3f} {w['p90']:>7.3f} {w['p99']:>7.3f} "
                      f"{w['max']:>7.3f} {w['within_1ms']:>7.4f} " + " ".join(f"{w[k]:>8}" for k in COUNTERS))
            print("over time (p50 / p99 / max):  " + "  ".join(
                f"{w['at_step']}: {w['p50']:.2f}/{w['p99']:.2f}/{w['max']:.1f}" for w in ticks["over_time"]))
            print("totals: " + ", ".join(f"{k} {v}" for k, v in ticks["totals"].items()))
        for k, t in out["targets"].items():
            print(f"target {k}: {t['target']}, got {t['got']} -> {'met' if t['met'] else 'NOT met'}")
        if out["bag"]:
            print(f"bag: {out['bag']}")
    return 0 if res.ok and all(t["met"] for t in out["targets"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
