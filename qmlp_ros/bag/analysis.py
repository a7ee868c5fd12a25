"""Analysis of a recorded loop run: what happened, recomputed from the bag's own records.

    a = analyze("bags/run1")
    a.returns["mean"], a.latency_ms["p99"], a.steps["watchdog"], a.swaps[0]["effect"]["step"]
    a.to_dict()                          # the JSON of `qmlp bag analyze --json`
    lags = step_lags("bags/run1")        # per applied step: how many steps old its observation was

Everything is computed from the loop's records (sim_bridge/topics.py is the contract), not
from what the nodes said about themselves: returns from the `/qmlp/step` rewards, latency
from the recorder's reception times. The nodes' own figures (episode events, bridge and
policy status) are shown next to them, so a disagreement is visible.

## How each number is defined
| section | number | definition |
|---|---|---|
| episodes | return, length | sum of `reward` and count of the `/qmlp/step` records of one episode |
| | boundaries | a new episode starts when the records' `episode` index changes or after a record with terminated or truncated set |
| | end | `terminated` / `truncated` (the last record's flags), `reset` (another episode followed without either: cut by /qmlp/reset), `unfinished` (the bag ended first) |
| | missing_records | step indices absent inside the episode (records the recorder lost) |
| | event_return | the bridge's own figure from its `/qmlp/episode` end event, if recorded |
| returns | n, mean, std, min, max | over complete episodes (terminated or truncated); std is the population std (np.std) |
| actions | mean, std, min, max | per dimension, over the applied actions (`/qmlp/step` effort), watchdog safe actions included |
| latency_ms | p50, p95, p99, max, mean | per answered observation: log time of its first action minus log time of the observation (both at the recorder), ms; np.percentile, linear |
| policy_latency_ms | | `latency_ms` of the last `/qmlp/policy_status` (measured inside the policy node), if recorded |
| pairing | unanswered | recorded observations without any action of that stamp, terminal observations excluded (the bridge waits for none) |
| | orphans | actions whose stamp is no recorded observation's |
| | stale | actions the bridge must have ignored: its own rule, `sim_bridge.stepper.Acceptance`, replayed in recorder order (`stale_actions`; answers to the terminal observation are not stale). Lockstep: an answer to any observation but the current one (e.g. received after the step that the watchdog took while its observation was current), or a second answer to it. Realtime: an answer newer than the current observation, from before the episode, or not newer than the newest taken |
| | lag_steps | histogram over applied steps of `step_lags` (see there); watchdog steps have no lag |
| steps | late, watchdog, clipped, dropped | records with FLAG_LATE, FLAG_WATCHDOG, FLAG_CLIPPED, FLAG_DROPPED set (set by the bridge's rules, `sim_bridge.stepper`: late = `is_late` or a missing action) |
| loop | steps_per_s | (records - 1) / (last minus first `/qmlp/step` log time) |
| jitter | | realtime only: intervals between successive `/qmlp/step` log times within an episode, minus the nominal period dt x rate_factor (run metadata; the median interval if rate_factor is not there); percentiles of the absolute error in ms and the fraction within 1 ms (inclusive) |
| swaps | observation | where the new policy took over: its `since_stamp_ns`, as (episode, observation index; 0 = the reset observation, i = the one after step i) |
| | effect | the first step that applied an action answering that observation or a later one: its index among all records, episode, step and stamp; delay_steps = effect step - (observation index + 1) |

A bag of the robot interface (`qmlp sim --interface robot`: run metadata `interface robot`, or a
bag with commands and no `/qmlp/observation`) is analysed the same way with the robot's topics in
the observation's and the action's places: each `/joint_states` message is a state (the stamp is
its id, as an observation's), each `/effort_controller/commands` message an action answering the
state its label names (`stamp_ns=<ns>`, sim_bridge.stepper.command_stamp); commands whose label
names no state (the zero command at the policy node's deactivate) are counted `unstamped` and
paired with nothing. Latency is then from a state's to its command's recorder time.

Sim stamps are integer nanoseconds on a grid of dt (the sim clock ticks once per step and
reset), so stamp arithmetic is exact; dt is inferred from the step stamps.
"""

from __future__ import annotations

import bisect
import json
import math
from collections import Counter
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sim_bridge import topics as T
from sim_bridge.stepper import Acceptance, Verdict, command_stamp

from .reader import BagError, iter_messages, read_run_metadata, read_summary

MS = 1_000_000  # ns per ms
WITHIN_NS = 1 * MS  # jitter: "within 1 ms of schedule"
SWAP_WINDOW = 50  # plots: steps either side of a swap


# --- records -----------------------------------------------------------------------------------
class StepRecord(NamedTuple):
    """One `/qmlp/step` message."""

    log_ns: int
    """reception time at the recorder"""
    stamp_ns: int
    """sim time after the step (= the next observation's stamp)"""
    reward: float
    terminated: bool
    truncated: bool
    episode: int
    step: int
    """index within the episode, from 1"""
    action_stamp_ns: int | None
    """stamp of the observation whose action was applied; None for the watchdog's safe action"""
    flags: int
    action: tuple[float, ...]
    """the applied action"""


class Stamped(NamedTuple):
    """An observation or an action: reception time, header stamp, values."""

    log_ns: int
    stamp_ns: int
    values: tuple[float, ...]


class RobotState(NamedTuple):
    """A `/joint_states` message of a robot-interface run: what a robot policy node reads."""

    log_ns: int
    stamp_ns: int
    names: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]


class JsonMessage(NamedTuple):
    log_ns: int
    value: dict[str, Any]


@dataclass
class RunRecords:
    """What analysis reads from a bag, decoded; each list in log-time order."""

    steps: list[StepRecord] = field(default_factory=list)
    observations: list[Stamped] = field(default_factory=list)
    actions: list[Stamped] = field(default_factory=list)
    episode_events: list[JsonMessage] = field(default_factory=list)
    active_policy: list[JsonMessage] = field(default_factory=list)
    policy_status: list[JsonMessage] = field(default_factory=list)
    bridge_status: list[JsonMessage] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    """the run metadata record (read_run_metadata)"""
    counts: dict[str, int] = field(default_factory=dict)
    """messages per topic, from the bag's summary"""
    interface: str = "qmlp"
    """`robot`: observations are /joint_states' positions, actions /effort_controller/commands (module docstring)"""
    joint_states: list[RobotState] = field(default_factory=list)
    """robot interface: the states, in full"""
    odoms: list[Stamped] = field(default_factory=list)
    """robot interface: /odom as 13 values: position xyz, orientation xyzw, linear xyz, angular xyz (base frame)"""
    unstamped_commands: int = 0
    """robot interface: commands whose label names no state"""


_JSON_TOPICS = {T.EPISODE: "episode_events", T.ACTIVE_POLICY: "active_policy", T.POLICY_STATUS: "policy_status",
                T.BRIDGE_STATUS: "bridge_status"}


def read_records(bag: Path | str) -> RunRecords:
    """Decode the loop's topics of a bag (one pass); raises BagError for an unreadable bag."""
    out = RunRecords(metadata=read_run_metadata(bag), counts=read_summary(bag).counts())
    c = out.counts
    robot = out.metadata.get("interface") == "robot" or (c.get(T.EFFORT_COMMANDS, 0) > 0 and not c.get(T.OBSERVATION))
    out.interface = "robot" if robot else "qmlp"
    wanted = [T.STEP, *((T.JOINT_STATES, T.ODOM, T.EFFORT_COMMANDS) if robot else (T.OBSERVATION, T.ACTION)),
              *_JSON_TOPICS]
    for m in iter_messages(bag, topics=wanted):
        if m.topic == T.STEP:
            out.steps.append(step_record(m.log_time, m.msg))
        elif m.topic == T.JOINT_STATES:
            st = RobotState(m.log_time, T.stamp_to_ns(m.msg.header.stamp), tuple(m.msg.name), tuple(m.msg.position),
                            tuple(m.msg.velocity))
            out.joint_states.append(st)
            out.observations.append(Stamped(st.log_ns, st.stamp_ns, st.position))
        elif m.topic == T.ODOM:
            p, o = m.msg.pose.pose.position, m.msg.pose.pose.orientation
            v, w = m.msg.twist.twist.linear, m.msg.twist.twist.angular
            out.odoms.append(Stamped(m.log_time, T.stamp_to_ns(m.msg.header.stamp),
                                     (p.x, p.y, p.z, o.x, o.y, o.z, o.w, v.x, v.y, v.z, w.x, w.y, w.z)))
        elif m.topic == T.EFFORT_COMMANDS:
            stamp = command_stamp(m.msg.layout.dim[0].label if m.msg.layout.dim else "")
            if stamp is None:
                out.unstamped_commands += 1
            else:
                out.actions.append(Stamped(m.log_time, stamp, tuple(m.msg.data)))
        elif m.topic in (T.OBSERVATION, T.ACTION):
            values = m.msg.position if m.topic == T.OBSERVATION else m.msg.effort
            rec = Stamped(m.log_time, T.stamp_to_ns(m.msg.header.stamp), tuple(values))
            (out.observations if m.topic == T.OBSERVATION else out.actions).append(rec)
        else:
            try:
                value = json.loads(m.msg.data)
            except (ValueError, TypeError):
                continue  # not ours to judge here; `qmlp bag info` shows the topic
            if isinstance(value, dict):
                getattr(out, _JSON_TOPICS[m.topic]).append(JsonMessage(m.log_time, value))
    return out


def step_record(log_ns: int, msg) -> StepRecord:
    """A StepRecord from a decoded `/qmlp/step` JointState (values found by name, STEP_FIELDS order if unnamed)."""
    names = list(msg.name) if len(msg.name) == len(msg.position) else list(T.STEP_FIELDS)
    v = dict(zip(names, msg.position, strict=False))
    missing = [f for f in T.STEP_FIELDS if f not in v]
    if missing:
        raise BagError(f"a {T.STEP} message lacks {missing}: expected name = {list(T.STEP_FIELDS)} with one "
                       f"position value each, got name {list(msg.name)} and {len(msg.position)} values; "
                       f"was this bag recorded from another bridge version?")
    a = v["action_stamp"]
    return StepRecord(log_ns, T.stamp_to_ns(msg.header.stamp), float(v["reward"]), bool(v["terminated"]),
                      bool(v["truncated"]), int(v["episode"]), int(v["step"]),
                      None if not math.isfinite(a) else round(a * 1e9), int(v["flags"]), tuple(msg.effort))


# --- episodes ------------------------------------------------------------------------------------
def split_episodes(steps: Sequence[StepRecord]) -> list[list[StepRecord]]:
    """Step records grouped into episodes: a new one when `episode` changes or after a terminal record."""
    out: list[list[StepRecord]] = []
    for s in steps:
        prev = out[-1][-1] if out else None
        if prev is None or s.episode != prev.episode or prev.terminated or prev.truncated:
            out.append([])
        out[-1].append(s)
    return out


def episode_summary(ep: Sequence[StepRecord], last: bool) -> dict[str, Any]:
    """Return, length and end of one episode's records; `last`: no episode follows it in the bag."""
    end_rec = ep[-1]
    end = ("terminated" if end_rec.terminated else "truncated" if end_rec.truncated
           else "unfinished" if last else "reset")
    indices = [s.step for s in ep]
    return {"episode": ep[0].episode, "return": float(sum(s.reward for s in ep)), "length": len(ep), "end": end,
            "first_step": indices[0], "last_step": indices[-1],
            "missing_records": (indices[-1] - indices[0] + 1) - len(set(indices)),
            "start_stamp_ns": ep[0].stamp_ns, "end_stamp_ns": end_rec.stamp_ns}


def return_stats(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """n, mean, std (population), min, max of the returns and lengths of complete episodes."""
    done = [e for e in episodes if e["end"] in ("terminated", "truncated")]
    r = np.array([e["return"] for e in done], dtype=float)
    lengths = np.array([e["length"] for e in done], dtype=float)
    if not done:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None, "length_mean": None,
                "incomplete": len(episodes)}
    return {"n": len(done), "mean": float(r.mean()), "std": float(r.std()), "min": float(r.min()),
            "max": float(r.max()), "length_mean": float(lengths.mean()), "incomplete": len(episodes) - len(done)}


def attach_episode_events(episodes: list[dict[str, Any]], events: Sequence[JsonMessage]) -> int:
    """Copy the bridge's end-event return/length/reason onto matching episodes; returns how many disagree.

    Robust to the event format: an end event is one with `event` (or `type`) "end" and an
    `episode` index; `return` and `length` are taken if present.
    """
    ends: dict[int, dict[str, Any]] = {}
    for e in events:
        if str(e.value.get("event", e.value.get("type", ""))).lower() == "end" and "episode" in e.value:
            ends[int(e.value["episode"])] = e.value
    disagree = 0
    for ep in episodes:
        v = ends.get(ep["episode"])
        if v is None:
            continue
        ep["event_return"] = _float_or_none(v.get("return"))
        ep["event_length"] = v.get("length")
        ep["event_reason"] = v.get("reason")
        bad_return = ep["event_return"] is not None and not math.isclose(
            ep["event_return"], ep["return"], rel_tol=1e-9, abs_tol=1e-9)
        bad_length = ep["event_length"] is not None and int(ep["event_length"]) != ep["length"]
        disagree += bad_return or bad_length
    return disagree


# --- actions -------------------------------------------------------------------------------------
def action_stats(steps: Sequence[StepRecord]) -> dict[str, Any]:
    """Per-dimension mean, std (population), min, max of the applied actions."""
    rows = [s.action for s in steps if s.action]
    if not rows or len({len(r) for r in rows}) != 1:
        return {"n": len(rows), "dim": None, "mean": None, "std": None, "min": None, "max": None}
    a = np.asarray(rows, dtype=float)
    return {"n": int(a.shape[0]), "dim": int(a.shape[1]), "mean": a.mean(0).tolist(), "std": a.std(0).tolist(),
            "min": a.min(0).tolist(), "max": a.max(0).tolist()}


# --- observation / action pairing ------------------------------------------------------------------
@dataclass
class Pairing:
    """Observations and actions matched by stamp equality (the contract's pairing)."""

    first_answer: dict[int, Stamped]
    """observation stamp -> the first action received with that stamp"""
    latency_ns: dict[int, int]
    """observation stamp -> log time of its first action minus the observation's log time"""
    unanswered: list[int]
    """stamps of non-terminal observations without an action"""
    orphans: list[Stamped]
    """actions answering no recorded observation"""
    duplicates: list[Stamped]
    """second and later actions of one stamp"""


def pair_actions(observations: Sequence[Stamped], actions: Sequence[Stamped],
                 terminal_stamps: Collection[int] = ()) -> Pairing:
    """Match each action to the observation with its stamp (see Pairing)."""
    obs = {o.stamp_ns: o for o in observations}
    first: dict[int, Stamped] = {}
    orphans, duplicates = [], []
    for a in actions:
        if a.stamp_ns not in obs:
            orphans.append(a)
        elif a.stamp_ns in first:
            duplicates.append(a)
        else:
            first[a.stamp_ns] = a
    latency = {k: a.log_ns - obs[k].log_ns for k, a in first.items()}
    unanswered = [k for k in obs if k not in first and k not in terminal_stamps]
    return Pairing(first, latency, unanswered, orphans, duplicates)


def stale_actions(observations: Sequence[Stamped], actions: Sequence[Stamped], steps: Sequence[StepRecord],
                  mode: str | None, episode_starts: Collection[int]) -> int:
    """Actions the bridge ignored as stale: its own rule (sim_bridge.stepper.Acceptance) replayed in recorder order.

    The bridge's current observation at an action's arrival is taken to be the newest stamp the
    recorder had by then, of an observation or a step record (a dropped observation has a step
    record but no observation); an action answering a recorded observation that the recorder
    heard after the action makes that observation current first, and the first action answering
    an observation that a step record says was applied was taken, whatever the recorder's order.
    Episodes begin at `episode_starts` (stamps of reset observations); terminal observations come
    from the step records' terminated / truncated. Mode None (unknown) replays lockstep's rule.
    """
    acc = Acceptance("realtime" if mode == "realtime" else "lockstep")
    starts = sorted(episode_starts)
    terminal = {s.stamp_ns for s in steps if s.terminated or s.truncated}
    applied = {s.action_stamp_ns for s in steps if s.action_stamp_ns is not None}
    observed = {o.stamp_ns for o in observations}
    taken: set[int] = set()

    def current(stamp_ns: int) -> None:
        j = bisect.bisect_right(starts, stamp_ns) - 1
        if j >= 0 and starts[j] > acc.episode_start_ns:
            acc.begin_episode(starts[j])
        if stamp_ns > acc.obs_ns:
            acc.observation(stamp_ns, terminal=stamp_ns in terminal)

    # (log time, order at equal times: what the bridge sent first, then what answers it)
    events = sorted([(o.log_ns, 0, o.stamp_ns, False) for o in observations]
                    + [(s.log_ns, 1, s.stamp_ns, False) for s in steps]
                    + [(a.log_ns, 2, a.stamp_ns, True) for a in actions])
    n = 0
    for _, _, stamp, is_action in events:
        if not is_action:
            current(stamp)
            continue
        if stamp > acc.obs_ns and stamp in observed:
            current(stamp)
        verdict = acc.judge(stamp)
        if verdict is Verdict.TAKEN:
            acc.take(stamp)
            taken.add(stamp)
        elif verdict is Verdict.STALE and stamp in applied and stamp not in taken:
            taken.add(stamp)  # the bridge took it before the step that applied it: the recorder heard it late
            if acc.mode == "realtime" and (acc.newest_ns is None or stamp > acc.newest_ns):
                acc.newest_ns = stamp
        elif verdict is Verdict.STALE:
            n += 1
    return n


class StepLag(NamedTuple):
    """How old the observation answered by a step's applied action was."""

    index: int  # type: ignore[assignment]  # shadows tuple.index; the field's name is the API
    """position among all step records"""
    episode: int
    step: int
    stamp_ns: int
    action_stamp_ns: int | None
    lag_steps: int | None
    """0: the action answered the observation current at the step (stamp - dt); k: the one k
    steps older; None: the watchdog's safe action (it answers nothing)"""
    flags: int


def infer_dt_ns(steps: Sequence[StepRecord]) -> int | None:
    """The sim step dt: the most common stamp difference between consecutive records of one episode."""
    diffs = Counter(b.stamp_ns - a.stamp_ns for a, b in zip(steps, steps[1:], strict=False)
                    if a.episode == b.episode and b.step == a.step + 1 and b.stamp_ns > a.stamp_ns)
    return diffs.most_common(1)[0][0] if diffs else None


def compute_lags(steps: Sequence[StepRecord], dt_ns: int) -> list[StepLag]:
    """Per step record, the lag in steps of the observation its applied action answered (pure)."""
    out = []
    for i, s in enumerate(steps):
        lag = None
        if s.action_stamp_ns is not None:
            lag = round((s.stamp_ns - dt_ns - s.action_stamp_ns) / dt_ns)
        out.append(StepLag(i, s.episode, s.step, s.stamp_ns, s.action_stamp_ns, lag, s.flags))
    return out


def step_lags(bag: Path | str | RunRecords) -> list[StepLag]:
    """The action/observation pairing of a bag per applied step (scenario tests: latency k shows as lag k).

    Raises BagError if the bag has too few step records to tell dt.
    """
    rec = bag if isinstance(bag, RunRecords) else read_records(bag)
    dt = infer_dt_ns(rec.steps) or _metadata_dt_ns(rec.metadata)
    if dt is None:
        raise BagError(f"cannot tell the sim step from {len(rec.steps)} {T.STEP} records: expected two "
                       f"consecutive steps of one episode, or `dt` in the run metadata")
    return compute_lags(rec.steps, dt)


def latency_stats(values_ns: Sequence[int] | np.ndarray) -> dict[str, Any] | None:
    """n, p50, p95, p99, max, mean in ms (None without values)."""
    v = np.asarray(values_ns, dtype=float) / MS
    if v.size == 0:
        return None
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {"n": int(v.size), "p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(v.max()),
            "mean": float(v.mean())}


# --- flags, loop rate, jitter ------------------------------------------------------------------------
def flag_counts(steps: Sequence[StepRecord]) -> dict[str, int]:
    """Records with each flag set, and step records missing inside episodes."""
    c = {"n": len(steps), "late": 0, "watchdog": 0, "clipped": 0, "dropped": 0}
    for s in steps:
        c["late"] += bool(s.flags & T.FLAG_LATE)
        c["watchdog"] += bool(s.flags & T.FLAG_WATCHDOG)
        c["clipped"] += bool(s.flags & T.FLAG_CLIPPED)
        c["dropped"] += bool(s.flags & T.FLAG_DROPPED)
    return c


def step_intervals_ns(steps: Sequence[StepRecord]) -> np.ndarray:
    """Log-time intervals between consecutive step records of one episode (resets excluded)."""
    return np.array([b.log_ns - a.log_ns for a, b in zip(steps, steps[1:], strict=False)
                     if a.episode == b.episode and b.step == a.step + 1], dtype=np.int64)


def jitter_stats(intervals_ns: np.ndarray, nominal_ns: float) -> dict[str, Any] | None:
    """|interval - nominal| percentiles (ms), fraction within 1 ms, mean period (ms); None without intervals."""
    if intervals_ns.size == 0:
        return None
    err = np.abs(intervals_ns.astype(float) - nominal_ns)
    p50, p95, p99 = np.percentile(err / MS, [50, 95, 99])
    return {"n": int(err.size), "nominal_period_ms": nominal_ns / MS, "mean_period_ms": float(intervals_ns.mean() / MS),
            "abs_error_ms": {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(err.max() / MS)},
            "within_1ms": float(np.mean(err <= WITHIN_NS))}


# --- swaps --------------------------------------------------------------------------------------------
def swap_points(active: Sequence[JsonMessage], steps: Sequence[StepRecord], dt_ns: int | None) -> list[dict]:
    """Where each policy swap took effect (the module table); the initial policy is not a swap."""
    index: dict[int, tuple[int, int]] = {}  # observation stamp -> (episode, observation index)
    if dt_ns is not None:
        for s in steps:
            index.setdefault(s.stamp_ns - dt_ns, (s.episode, s.step - 1))
    for s in steps:
        index[s.stamp_ns] = (s.episode, s.step)
    out: list[dict[str, Any]] = []
    for m in active:
        v = m.value
        since = v.get("since_stamp_ns")
        if since is None:
            continue
        since = int(since)
        ep, obs_i = index.get(since, (None, None))
        effect = None
        for i, s in enumerate(steps):
            if s.action_stamp_ns is not None and s.action_stamp_ns >= since:
                delay = s.step - (obs_i + 1) if ep == s.episode and obs_i is not None else None
                effect = {"index": i, "episode": s.episode, "step": s.step, "stamp_ns": s.stamp_ns,
                          "log_ns": s.log_ns, "delay_steps": delay}
                break
        out.append({"swap": v.get("swaps", len(out) + 1), "path": v.get("path"), "sha256": v.get("sha256"),
                    "since_stamp_ns": since, "since_observation": v.get("since_observation"),
                    "observation": {"episode": ep, "index": obs_i}, "effect": effect})
    return out


# --- the analysis -------------------------------------------------------------------------------------
@dataclass
class BagAnalysis:
    """Everything `qmlp bag analyze` reports about one bag; `to_dict()` is its JSON."""

    bag: str
    run: dict[str, Any]
    """env, mode, seed, policy (run metadata or bridge status), dt_s, rate_factor"""
    counts: dict[str, int]
    episodes: list[dict[str, Any]]
    returns: dict[str, Any]
    actions: dict[str, Any]
    latency_ms: dict[str, Any] | None
    policy_latency_ms: dict[str, Any] | None
    pairing: dict[str, Any]
    steps: dict[str, int]
    loop: dict[str, Any]
    jitter: dict[str, Any] | None
    swaps: list[dict[str, Any]]
    bridge_status: dict[str, Any] | None
    policy_status: dict[str, Any] | None
    warnings: list[str]
    records: RunRecords = field(repr=False)
    """the decoded records the numbers came from (plots, custom checks); not in to_dict()"""
    lags: list[StepLag] = field(repr=False, default_factory=list)
    latencies_ns: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=np.int64))

    def to_dict(self) -> dict[str, Any]:
        keys = ("bag", "run", "counts", "episodes", "returns", "actions", "latency_ms", "policy_latency_ms",
                "pairing", "steps", "loop", "jitter", "swaps", "bridge_status", "policy_status", "warnings")
        return _json_safe({k: getattr(self, k) for k in keys})


def analyze(bag: Path | str) -> BagAnalysis:
    """Analyse a loop bag (directory or .mcap); raises BagError if it cannot be read."""
    return analyze_records(read_records(bag), str(bag))


def analyze_records(rec: RunRecords, bag: str = "") -> BagAnalysis:
    """The analysis of decoded records (pure: no file access)."""
    warnings: list[str] = []
    steps = sorted(rec.steps, key=lambda s: s.stamp_ns)
    if not steps:
        warnings.append(f"no {T.STEP} records: was the bridge recorded? (expected one per env step)")
    meta = rec.metadata
    bridge = rec.bridge_status[-1].value if rec.bridge_status else None
    policy = rec.policy_status[-1].value if rec.policy_status else None
    dt_ns = infer_dt_ns(steps) or _metadata_dt_ns(meta)
    mode = meta.get("mode") or (bridge or {}).get("mode")
    rate_factor = _float_or_none(meta.get("rate_factor"))

    # --- episodes and returns -----------------------------------------------------------------
    groups = split_episodes(steps)
    episodes = [episode_summary(g, last=i == len(groups) - 1) for i, g in enumerate(groups)]
    disagree = attach_episode_events(episodes, rec.episode_events)
    if disagree:
        warnings.append(f"{disagree} episode(s) where the bridge's end event disagrees with the recorded rewards")
    missing = sum(e["missing_records"] for e in episodes)
    if missing:
        warnings.append(f"{missing} {T.STEP} record(s) missing inside episodes: returns of those episodes are partial")

    # --- pairing and latency --------------------------------------------------------------------
    terminal = {s.stamp_ns for s in steps if s.terminated or s.truncated}
    starts = {g[0].stamp_ns - (g[0].step * dt_ns) for g in groups} if dt_ns else set()  # reset observations
    p = pair_actions(rec.observations, rec.actions, terminal)
    lat = np.array(sorted(p.latency_ns[k] for k in p.latency_ns), dtype=np.int64)
    lags = compute_lags(steps, dt_ns) if dt_ns else []
    lag_hist = Counter(lg.lag_steps for lg in lags if lg.lag_steps is not None)
    pairing = {"observations": len(rec.observations), "actions": len(rec.actions), "answered": len(p.first_answer),
               "unanswered": len(p.unanswered), "unanswered_stamps_ns": sorted(p.unanswered)[:20],
               "terminal_observations": len(terminal & {o.stamp_ns for o in rec.observations}),
               "orphans": len(p.orphans), "duplicates": len(p.duplicates),
               "stale": stale_actions(rec.observations, rec.actions, steps, mode, starts),
               "lag_steps": {str(k): lag_hist[k] for k in sorted(lag_hist)}}
    if rec.interface == "robot":  # observations are /joint_states, actions /effort_controller/commands
        pairing |= {"interface": "robot", "unstamped": rec.unstamped_commands}

    # --- loop rate and jitter ---------------------------------------------------------------------
    intervals = step_intervals_ns(steps)
    loop: dict[str, Any] = {"steps": len(steps), "duration_s": None, "steps_per_s": None}
    if len(steps) >= 2:
        span = steps[-1].log_ns - steps[0].log_ns
        loop["duration_s"] = span / 1e9
        loop["steps_per_s"] = (len(steps) - 1) / (span / 1e9) if span > 0 else None
    jitter = None
    if mode == "realtime" and intervals.size:
        if dt_ns and rate_factor:
            nominal, source = dt_ns * rate_factor, "dt x rate_factor"
        else:
            nominal, source = float(np.median(intervals)), "median interval (rate_factor not in the run metadata)"
            warnings.append("jitter is against the median interval: the run metadata gives no rate_factor")
        stats = jitter_stats(intervals, nominal)
        assert stats is not None  # intervals.size > 0
        jitter = stats | {"nominal_source": source}
        if bridge and "period_error_ms" in bridge:
            jitter["bridge_period_error_ms"] = bridge["period_error_ms"]

    # --- swaps --------------------------------------------------------------------------------------
    active = rec.active_policy or [JsonMessage(0, v) for v in _as_list(meta.get("active_policies"))]
    swaps = swap_points(active, steps, dt_ns)

    run = {"env": meta.get("env"), "mode": mode, "seed": meta.get("seed"), "policy": meta.get("policy"),
           "dt_s": dt_ns / 1e9 if dt_ns else None, "rate_factor": rate_factor, "interface": rec.interface}
    if rec.interface == "robot":
        run["command_interface"] = meta.get("command_interface")
    return BagAnalysis(
        bag=bag, run=run, counts=dict(rec.counts), episodes=episodes, returns=return_stats(episodes),
        actions=action_stats(steps), latency_ms=latency_stats(lat),
        policy_latency_ms=(policy or {}).get("latency_ms"), pairing=pairing, steps=flag_counts(steps) | {
            "missing_records": missing}, loop=loop, jitter=jitter, swaps=swaps, bridge_status=bridge,
        policy_status=policy, warnings=warnings, records=rec, lags=lags, latencies_ns=lat)


# --- comparing two runs --------------------------------------------------------------------------------
def compare(a: BagAnalysis, b: BagAnalysis) -> dict[str, Any]:
    """Two runs side by side, and B's mean return minus A's with a seed-spread remark.

    The remark: "within seed spread" when |difference| <= the larger of the two return stds
    (the spread over episode seeds); "not enough episodes" when either run has fewer than 2.
    """
    def side(x: BagAnalysis) -> dict[str, Any]:
        lat = x.latency_ms or {}
        return {"bag": x.bag, "env": x.run.get("env"), "mode": x.run.get("mode"), "episodes": x.returns["n"],
                "return_mean": x.returns["mean"], "return_std": x.returns["std"],
                "length_mean": x.returns["length_mean"], "latency_p50_ms": lat.get("p50"),
                "latency_p99_ms": lat.get("p99"), "latency_max_ms": lat.get("max"), "steps": x.steps["n"],
                "late": x.steps["late"], "watchdog": x.steps["watchdog"], "dropped": x.steps["dropped"],
                "unanswered": x.pairing["unanswered"], "stale": x.pairing["stale"], "swaps": len(x.swaps),
                "steps_per_s": x.loop["steps_per_s"]}

    sa, sb = side(a), side(b)
    diff = remark = None
    if sa["return_mean"] is not None and sb["return_mean"] is not None:
        diff = sb["return_mean"] - sa["return_mean"]
        spread = max(sa["return_std"], sb["return_std"])
        if min(sa["episodes"], sb["episodes"]) < 2:
            remark = "not enough episodes to judge (need 2 complete episodes per run)"
        elif abs(diff) <= spread:
            remark = f"within seed spread (|diff| {abs(diff):.3g} <= largest std {spread:.3g})"
        else:
            remark = f"not within seed spread (|diff| {abs(diff):.3g} > largest std {spread:.3g})"
    return _json_safe({"a": sa, "b": sb, "return_difference": diff, "remark": remark})


# --- text output -------------------------------------------------------------------------------------
def render(a: BagAnalysis) -> str:
    """The human-readable report of `qmlp bag analyze`."""
    r, L = a.returns, []
    L.append(f"bag:      {a.bag}")
    L.append(f"run:      env {a.run['env'] or '-'}, mode {a.run['mode'] or '-'}, seed {a.run['seed']}, "
             f"dt {_fmt(a.run['dt_s'])} s, rate_factor {_fmt(a.run['rate_factor'])}")
    L.append(f"episodes: {r['n']} complete, {r['incomplete']} incomplete; return mean {_fmt(r['mean'])} "
             f"std {_fmt(r['std'])} min {_fmt(r['min'])} max {_fmt(r['max'])}; length mean {_fmt(r['length_mean'])}")
    for e in a.episodes:
        ev = f"  (bridge said {_fmt(e['event_return'])})" if e.get("event_return") is not None else ""
        L.append(f"  episode {e['episode']:>4}  return {e['return']:>12.4f}  length {e['length']:>6}  {e['end']}{ev}")
    act = a.actions
    if act["dim"]:
        L.append(f"actions:  {act['n']} applied, dim {act['dim']}")
        for name in ("mean", "std", "min", "max"):
            L.append(f"  {name:<5} " + " ".join(f"{x:>8.3f}" for x in act[name]))
    robot = a.pairing.get("interface") == "robot"
    if robot:
        L.append(f"interface: robot (/joint_states in, /effort_controller/commands out, "
                 f"{a.run.get('command_interface') or '-'} commands)")
    what = ("state", "command") if robot else ("observation", "action")
    L.append("latency:  " + _lat(a.latency_ms) + f" ({what[0]} to {what[1]}, recorder times)")
    L.append("          " + _lat(a.policy_latency_ms) + " (inside the policy node)")
    p = a.pairing
    unstamped = f", unstamped {p['unstamped']}" if robot else ""
    L.append(f"pairing:  {p['observations']} {what[0]}s, {p['actions']} {what[1]}s; unanswered {p['unanswered']}, "
             f"stale {p['stale']}, duplicates {p['duplicates']}, orphans {p['orphans']}{unstamped}; lag steps "
             + (", ".join(f"{k}: {n}" for k, n in p["lag_steps"].items()) or "-"))
    s = a.steps
    L.append(f"steps:    {s['n']}; late {s['late']}, watchdog {s['watchdog']}, clipped {s['clipped']}, "
             f"dropped {s['dropped']}, missing records {s['missing_records']}; {_fmt(a.loop['steps_per_s'])} steps/s")
    if a.jitter:
        j, e = a.jitter, a.jitter["abs_error_ms"]
        L.append(f"jitter:   nominal {j['nominal_period_ms']:.3f} ms ({j['nominal_source']}), mean "
                 f"{j['mean_period_ms']:.3f} ms; |error| p50 {e['p50']:.3f} p95 {e['p95']:.3f} p99 {e['p99']:.3f} "
                 f"max {e['max']:.3f} ms; within 1 ms {100 * j['within_1ms']:.2f}%")
    for w in a.swaps:
        eff, obs = w["effect"], w["observation"]
        where = (f"effect at step {eff['step']} of episode {eff['episode']} (record {eff['index']}, "
                 f"delay {eff['delay_steps']})" if eff else "no step applied the new policy")
        L.append(f"swap {w['swap']}: {w['path']} from observation {obs['index']} of episode {obs['episode']}; {where}")
    for text in a.warnings:
        L.append(f"warning:  {text}")
    return "\n".join(L)


def render_compare(c: dict[str, Any]) -> str:
    """The side-by-side table of `qmlp bag compare`."""
    rows = [k for k in c["a"] if k != "bag"]
    width = max(len(k) for k in rows)
    L = [f"A: {c['a']['bag']}", f"B: {c['b']['bag']}", f"{'':<{width}}  {'A':>14}  {'B':>14}"]
    L += [f"{k:<{width}}  {_fmt(c['a'][k]):>14}  {_fmt(c['b'][k]):>14}" for k in rows]
    L.append(f"return B - A: {_fmt(c['return_difference'])}  {c['remark'] or ''}".rstrip())
    return "\n".join(L)


# --- helpers ----------------------------------------------------------------------------------------
def _lat(d: dict[str, Any] | None) -> str:
    if not d:
        return "-"
    return " ".join(f"{k} {_fmt(d.get(k))}" for k in ("p50", "p95", "p99", "max") if k in d) + " ms"


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.1f}"
    return str(x)


def _float_or_none(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _metadata_dt_ns(meta: dict[str, Any]) -> int | None:
    dt = _float_or_none(meta.get("dt", meta.get("dt_s")))
    return round(dt * 1e9) if dt else None


def _as_list(v: Any) -> list[dict]:
    return [x for x in v if isinstance(x, dict)] if isinstance(v, list) else []


def _json_safe(x: Any) -> Any:
    """NaN/Inf -> None, numpy scalars -> Python, recursively (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
