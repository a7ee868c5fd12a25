"""The bridge's stepping rules without ROS: which action each env step applies, and when.

`Stepper` is fed with wall time (monotonic seconds, passed in: `now`) and with messages (an
action's stamp and values), and it decides; `sim_bridge/node.py` moves messages in and out
around it and steps the core. Nothing here reads a clock, sleeps or touches DDS, so every rule
is unit-tested with made-up times (tests/test_stepper.py). Bag analysis
(`qmlp_ros/bag/analysis.py`) replays the same `Acceptance` rule over a recording.

## Which action is taken (`Acceptance`, both modes)
| verdict  | lockstep                                          | realtime |
|----------|---------------------------------------------------|----------|
| terminal | answers the episode's terminal observation: never applied, not counted (bad content still counts `rejected`) | same |
| stale    | answers any observation but the current one, or the current one a second time | answers an observation newer than the current one, from before the episode, or not newer than the newest taken this episode |
| rejected | fresh, but wrong length, NaN or Inf (the core's action rule) | same |
| taken    | the first valid answer to the current observation: the next step applies it | the newest valid answer: the next tick applies it |

## Which action a step applies (`Decision.kind`)
| kind     | when | action | flags |
|----------|------|--------|-------|
| dropped  | the current observation was dropped (never published) | the held one | FLAG_DROPPED |
| watchdog | lockstep: no answer within `watchdog_timeout` of starting to wait; realtime: no valid action for more than `watchdog_timeout` at a tick | the safe action (answers nothing) | FLAG_WATCHDOG |
| answer   | lockstep: the taken answer; realtime: a new action answering the current observation | it | FLAG_CLIPPED if clipped (realtime: + FLAG_DROPPED if the current observation was dropped) |
| late     | realtime: a new action answering an older observation (`is_late`) | it | FLAG_LATE (+ CLIPPED, DROPPED as above) |
| missing  | realtime: no new action since the last tick | the held one | FLAG_LATE (+ DROPPED) |

The held action (zero-order hold) is the one the last step applied, or the safe action at an
episode's start. Each kind but `answer` is counted, under its name (`late`, `missing`,
`watchdog`, `dropped`: the observation, counted when it is dropped).

## Robot interface commands (`Stepper.on_command`)
With `interface robot` actions come as std_msgs/Float64MultiArray on /effort_controller/commands,
`data` in the env's actuator order; `layout.dim[0].label` is `stamp_ns=<ns>`, the stamp of the state
(/joint_states, /odom) the command answers (`command_stamp`). With `command_interface effort` the
data are efforts and the action is effort / actuator gear (exact for the integer gears of the
supported envs); with `normalized` the data are the action. The action then goes through the table
above: the same stale, late, rejected (wrong length, NaN, Inf), watchdog rules. A command whose
label names no state (`stamp_ns=none`, the zero command a policy node sends at deactivate, or no
label at all) is never applied and counted `unstamped` (the watchdog's safe action takes over).

## Realtime schedule
Ticks on an absolute wall schedule: tick k of a schedule started at t0 is due at
t0 + (k + u_k) x period, period = dt x rate_factor, u_k ~ U(-j, j) (period_jitter). A tick that
ends more than one period behind its due time restarts the schedule from then (`overruns`)
instead of bursting to catch up. A new episode, a pause or resume, a step_once and a change
of mode or rate_factor restart it too (`restart`), and restart the watchdog's clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple, Protocol

import numpy as np

from . import topics as T
from .core import ActionRejected
from .params import BridgeConfig
from .perturb import Bernoulli, Jitter

NO_STAMP = -1
"""the stamp of no observation: what the safe action answers"""
PERIOD_WINDOW = 2000
"""realtime: ticks whose schedule error status reports (the last ones)"""


# --- which action is taken (the rule bag analysis replays) -------------------------------------
def lockstep_fresh(stamp_ns: int, obs_ns: int, answered: bool) -> bool:
    """Lockstep takes the first valid answer to the current observation and nothing else."""
    return stamp_ns == obs_ns and not answered


def realtime_fresh(stamp_ns: int, obs_ns: int, episode_start_ns: int, newest_ns: int | None) -> bool:
    """Realtime takes an answer to any observation of this episode up to the current one, if it is
    newer than the newest taken this episode."""
    return episode_start_ns <= stamp_ns <= obs_ns and (newest_ns is None or stamp_ns > newest_ns)


def is_late(answers_ns: int, obs_ns: int) -> bool:
    """Realtime: an action applied at a tick is late when it answers another observation than the current one."""
    return answers_ns != obs_ns


class Verdict(Enum):
    TAKEN = "taken"
    STALE = "stale"
    REJECTED = "rejected"
    TERMINAL = "terminal"
    UNSTAMPED = "unstamped"
    """a robot-interface command whose label names no state"""


COMMAND_LABEL = "stamp_ns="
"""the prefix of a robot-interface command's layout.dim[0].label: `stamp_ns=<ns>` or `stamp_ns=none`"""


def command_stamp(label: str | None) -> int | None:
    """The stamp (ns) of the state a robot-interface command answers, from its label `stamp_ns=<ns>`;
    None for the zero command (`stamp_ns=none`) and for a missing or malformed label."""
    if not label or not label.startswith(COMMAND_LABEL):
        return None
    digits = label[len(COMMAND_LABEL):]
    return int(digits) if digits.isdigit() else None


class Acceptance:
    """Which incoming action is fresh, by the module table: the current observation, the episode,
    what was taken. The bridge feeds it as it publishes; analysis feeds it from a bag."""

    def __init__(self, mode: str = "lockstep") -> None:
        self.mode = mode
        self.episode_start_ns = 0
        self.obs_ns = NO_STAMP
        """stamp of the current observation (the one the next step answers)"""
        self.terminal_ns = NO_STAMP
        """stamp of the latest terminal observation"""
        self.answered = False
        """lockstep: the current observation's answer was taken"""
        self.newest_ns: int | None = None
        """realtime: stamp of the newest action taken this episode"""

    def begin_episode(self, start_ns: int) -> None:
        """A reset: `start_ns` is the stamp of its observation."""
        self.episode_start_ns = start_ns
        self.newest_ns = None
        self.observation(start_ns)

    def observation(self, stamp_ns: int, terminal: bool = False) -> None:
        """The observation `stamp_ns` is current now (published or dropped); again for the same stamp: no change."""
        if stamp_ns == self.obs_ns:
            return
        self.obs_ns = stamp_ns
        self.answered = False
        if terminal:
            self.terminal_ns = stamp_ns

    def judge(self, stamp_ns: int) -> Verdict:
        """TERMINAL, STALE or TAKEN (meaning: fresh; content is not judged here)."""
        if stamp_ns == self.terminal_ns:
            return Verdict.TERMINAL
        if self.mode == "lockstep":
            fresh = lockstep_fresh(stamp_ns, self.obs_ns, self.answered)
        else:
            fresh = realtime_fresh(stamp_ns, self.obs_ns, self.episode_start_ns, self.newest_ns)
        return Verdict.TAKEN if fresh else Verdict.STALE

    def take(self, stamp_ns: int) -> None:
        """A fresh action with valid content was taken."""
        if self.mode == "lockstep":
            self.answered = True
        else:
            self.newest_ns = stamp_ns


# --- what a step applies -------------------------------------------------------------------------
class Kind(Enum):
    ANSWER = "answer"
    LATE = "late"
    MISSING = "missing"
    DROPPED = "dropped"
    WATCHDOG = "watchdog"


class Decision(NamedTuple):
    """The action one env step applies, the observation it answers, and how it was chosen."""

    action: np.ndarray
    answers_ns: int
    """stamp of the observation the action answers; NO_STAMP for the safe action"""
    flags: int
    """topics.FLAG_* (the step record's flags once the action reaches MuJoCo)"""
    kind: Kind


class ActionRule(Protocol):
    """What the stepper needs of the core (sim_bridge.core.SimCore is one)."""

    safe_action: np.ndarray

    def validate_action(self, action) -> tuple[np.ndarray, bool]:
        """(action, clipped), or raises ActionRejected; counts rejected and clipped."""
        ...

    def reject_if_bad(self, action) -> bool:
        """True, and counted rejected, for content validate_action would reject."""
        ...


@dataclass
class Counters:
    """The bridge's own counters (the core counts steps, clipped and rejected)."""

    episodes: int = 0
    """complete episodes (terminated or truncated)"""
    interrupted: int = 0
    """episodes cut by /qmlp/reset"""
    watchdog: int = 0
    late: int = 0
    missing: int = 0
    dropped: int = 0
    stale: int = 0
    overruns: int = 0
    unstamped: int = 0
    """robot interface: commands whose label names no state (never applied)"""


class ActionResult(NamedTuple):
    verdict: Verdict
    clipped: bool = False
    reason: str = ""
    """REJECTED: why"""
    stamp_ns: int = NO_STAMP
    """TAKEN: the stamp of the observation (state) the action answers"""


class Stepper:
    """The bridge's state machine (module docstring); every method takes the wall time it happens at."""

    def __init__(self, rule: ActionRule, dt: float, cfg: BridgeConfig | None = None, now: float = 0.0,
                 gears: Sequence[float] | None = None) -> None:
        """`gears`: the actuator gears, in action order (robot interface, effort commands)."""
        self.rule = rule
        self.dt = dt
        self.cfg = cfg or BridgeConfig()
        self.gears = None if gears is None else np.asarray(gears, dtype=np.float64)
        if self.cfg.command_interface == "effort" and self.cfg.interface == "robot" and (
                self.gears is None or not np.all(self.gears != 0)):
            raise ValueError("effort commands need every actuator's gear (non-zero) to make the action")
        self.n = Counters()
        self.accept = Acceptance(self.cfg.mode)
        self.drop = Bernoulli(self.cfg.drop_prob)
        self.jitter = Jitter(self.cfg.period_jitter)
        self.obs_dropped = False
        self.answer: tuple[np.ndarray, bool] | None = None
        """lockstep: (action, clipped) answering the current observation"""
        self.latest: tuple[np.ndarray, int, bool] | None = None
        """realtime: (action, stamp, clipped) of the newest action taken"""
        self.latest_new = False
        """realtime: `latest` came since the last tick"""
        self.held: tuple[np.ndarray, int] = (rule.safe_action, NO_STAMP)
        """(action, answers_ns) of the last step: what a dropped observation or a missing action repeats"""
        self.last_valid = now
        """wall time of the last valid action (or of the last restart)"""
        self.deadline = now
        """lockstep: the watchdog's time for the current wait"""
        self._schedule: tuple[float, float, int] | None = None  # realtime: (t0, period, k)
        self.due = 0.0
        """realtime: wall time the next tick is due"""
        self._period_err = np.zeros(PERIOD_WINDOW)
        self._period_n = 0

    # --- settings and run control ----------------------------------------------------------------
    def configure(self, cfg: BridgeConfig, now: float) -> None:
        """New settings: drop and jitter act from the next draw; a change of mode or rate_factor
        restarts the schedule; switching to lockstep keeps an answer the current observation has."""
        old, self.cfg = self.cfg, cfg
        self.drop.p = cfg.drop_prob
        self.jitter.fraction = cfg.period_jitter
        self.accept.mode = cfg.mode
        if (cfg.mode, cfg.rate_factor) != (old.mode, old.rate_factor):
            self.restart(now)
        if cfg.mode == "lockstep" and old.mode == "realtime" and self.latest and self.latest[1] == self.accept.obs_ns:
            self.answer = (self.latest[0], self.latest[2])  # the current observation was answered already
            self.accept.answered = True

    def restart(self, now: float) -> None:
        """Stepping resumes after a break (resume, step_once, a mode change): a new realtime
        schedule, and the watchdog counts from now."""
        self._schedule = None
        self.last_valid = now

    @property
    def scheduled(self) -> bool:
        """Realtime: a schedule runs (False after `restart` until the next `next_tick`)."""
        return self._schedule is not None

    # --- episodes and observations -------------------------------------------------------------
    def begin_episode(self, start_ns: int, now: float, perturb_seed: int, episode_seed: int) -> None:
        """A reset whose observation has stamp `start_ns`; the drop and jitter streams are reseeded."""
        self.drop.reseed(perturb_seed, episode_seed)
        self.jitter.reseed(perturb_seed, episode_seed)
        self.held = (self.rule.safe_action, NO_STAMP)
        self.latest, self.latest_new = None, False
        self.restart(now)
        self.accept.begin_episode(start_ns)

    def observe(self, stamp_ns: int, terminal: bool = False) -> bool:
        """The observation `stamp_ns` is next; returns whether to publish it (False: dropped, counted)."""
        self.accept.observation(stamp_ns, terminal)
        self.answer = None
        self.obs_dropped = self.drop.draw()
        if self.obs_dropped:
            self.n.dropped += 1
        return not self.obs_dropped

    def end_episode(self, reason: str) -> bool:
        """An episode ended ("terminated", "truncated" or "reset"); returns whether the run is done."""
        if reason == "reset":
            self.n.interrupted += 1
            return False
        self.n.episodes += 1
        return bool(self.cfg.episodes) and self.n.episodes >= self.cfg.episodes

    @property
    def obs_ns(self) -> int:
        return self.accept.obs_ns

    # --- actions --------------------------------------------------------------------------------
    def on_action(self, stamp_ns: int, values: Sequence[float] | np.ndarray, now: float) -> ActionResult:
        """An action message answering observation `stamp_ns` arrived at `now`."""
        verdict = self.accept.judge(stamp_ns)
        if verdict is Verdict.TERMINAL:
            # expected and never applied; bad content is still counted `rejected`, so that every
            # bad message shows in bridge_status
            self.rule.reject_if_bad(values)
            return ActionResult(verdict)
        if verdict is Verdict.STALE:
            self.n.stale += 1
            return ActionResult(verdict)
        try:
            a, clipped = self.rule.validate_action(values)
        except ActionRejected as e:
            return ActionResult(Verdict.REJECTED, reason=str(e))
        self.last_valid = now
        self.accept.take(stamp_ns)
        if self.cfg.mode == "lockstep":
            self.answer = (a, clipped)
        else:
            self.latest, self.latest_new = (a, stamp_ns, clipped), True
        return ActionResult(Verdict.TAKEN, clipped, stamp_ns=stamp_ns)

    def command_action(self, data: Sequence[float] | np.ndarray) -> np.ndarray:
        """The action a robot-interface command's data stand for: effort / gear (effort), or the data
        (normalized, or a wrong length, which the action rule then rejects)."""
        a = np.asarray(data, dtype=np.float64)
        if self.cfg.command_interface == "effort" and self.gears is not None and a.shape == self.gears.shape:
            return a / self.gears
        return a

    def on_command(self, label: str | None, data: Sequence[float] | np.ndarray, now: float) -> ActionResult:
        """A robot-interface command (module docstring) arrived at `now`: its label's stamp and its data."""
        stamp = command_stamp(label)
        if stamp is None:
            self.n.unstamped += 1
            why = "the zero command" if label == COMMAND_LABEL + "none" else f"label {label!r}"
            return ActionResult(Verdict.UNSTAMPED, reason=f"{why} names no state (expected {COMMAND_LABEL}<ns>)")
        return self.on_action(stamp, self.command_action(data), now)

    # --- lockstep ---------------------------------------------------------------------------------
    def start_wait(self, now: float) -> None:
        """Lockstep: the bridge starts waiting for the current observation's answer; the watchdog
        fires `watchdog_timeout` from now."""
        self.deadline = now + self.cfg.watchdog_timeout

    def lockstep_decision(self, now: float) -> Decision | None:
        """The step to take at `now`, or None to keep waiting (until `deadline`). Changes nothing."""
        if self.obs_dropped:
            return Decision(self.held[0], self.held[1], T.FLAG_DROPPED, Kind.DROPPED)
        if self.answer is not None:
            a, clipped = self.answer
            return Decision(a, self.accept.obs_ns, T.FLAG_CLIPPED if clipped else 0, Kind.ANSWER)
        if now >= self.deadline:
            return self._watchdog()
        return None

    # --- realtime ---------------------------------------------------------------------------------
    def next_tick(self, now: float) -> float:
        """Realtime: when the next tick is due; starts a schedule at `now` if none runs."""
        if self._schedule is None:
            period = self.dt * self.cfg.rate_factor
            self._schedule = (now, period, 1)
            self.due = now + period * (1 + self.jitter.offset())
        return self.due

    def realtime_decision(self, now: float) -> Decision:
        """What a tick at `now` applies (module table). Changes nothing."""
        flags = T.FLAG_DROPPED if self.obs_dropped else 0
        if now - self.last_valid > self.cfg.watchdog_timeout:
            return self._watchdog()
        if self.latest_new and self.latest is not None:
            a, ns, clipped = self.latest
            clip = T.FLAG_CLIPPED if clipped else 0
            if is_late(ns, self.accept.obs_ns):
                return Decision(a, ns, flags | T.FLAG_LATE | clip, Kind.LATE)
            return Decision(a, ns, flags | clip, Kind.ANSWER)
        return Decision(self.held[0], self.held[1], flags | T.FLAG_LATE, Kind.MISSING)

    def tick(self, now: float) -> Decision:
        """Realtime: the due tick happens at `now`: its schedule error is kept, its decision returned."""
        self._period_err[self._period_n % PERIOD_WINDOW] = now - self.due
        self._period_n += 1
        return self.realtime_decision(now)

    def schedule_next(self, now: float) -> None:
        """Realtime: a tick's step is done at `now`; the next is due one period on (or the schedule
        restarts from `now`, counted `overruns`, if it is more than a period behind)."""
        assert self._schedule is not None, "schedule_next() before next_tick()"
        t0, period, k = self._schedule
        k += 1
        if now - (t0 + k * period) > period:
            self.n.overruns += 1
            t0, k = now, 1
        self._schedule = (t0, period, k)
        self.due = t0 + period * (k + self.jitter.offset())

    # --- applying a decision ------------------------------------------------------------------------
    def commit(self, d: Decision) -> None:
        """The step of `d` is taken: it is held, counted under its kind, and a new action is used up."""
        self.held = (d.action, d.answers_ns)
        if d.kind is Kind.WATCHDOG:
            self.n.watchdog += 1
        elif d.kind is Kind.MISSING:
            self.n.missing += 1
        elif d.kind in (Kind.ANSWER, Kind.LATE) and self.cfg.mode == "realtime":
            self.latest_new = False
            self.n.late += d.kind is Kind.LATE

    def _watchdog(self) -> Decision:
        return Decision(self.rule.safe_action, NO_STAMP, T.FLAG_WATCHDOG, Kind.WATCHDOG)

    # --- status (reads only) --------------------------------------------------------------------------
    def period_error_ms(self) -> dict | None:
        """Realtime: tick time minus its due time over the last PERIOD_WINDOW ticks, ms; None before any."""
        if not self._period_n:
            return None
        e = self._period_err[: min(self._period_n, PERIOD_WINDOW)] * 1e3
        p50, p90, p99 = np.percentile(e, [50, 90, 99])
        return {"n": int(e.size), "p50": round(float(p50), 3), "p90": round(float(p90), 3),
                "p99": round(float(p99), 3), "max": round(float(e.max()), 3),
                "within_1ms": round(float(np.mean(np.abs(e) <= 1.0)), 4)}
