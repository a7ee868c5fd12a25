"""/diagnostics content, as plain data built from a node's counters (no ROS here: the bridge and the
policy node each turn a `Report` into a diagnostic_msgs/DiagnosticStatus with
sim_bridge.diagnostics_msg.diagnostic_array).

One status per node, once a second: `level`, `message`, and key/value strings (the node's
state, every counter, the input and output rates over the last period, latency percentiles).
The level says what an operator should look at:

| level | when (over the last period) |
|---|---|
| OK    | not serving (the policy node unconfigured or inactive, the bridge waiting, paused or done: nothing to send by design), or serving with no problem |
| WARN  | some `problems` counter grew (input rejected, a command withheld, a late or missing action, ...); or serving, but no input came |
| ERROR | inputs came, every one was rejected or withheld, and nothing was sent; or every output was the `fallback` (the bridge: every step the watchdog's safe action) |

`STALE` is left to aggregators (a status that stopped coming).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}


@dataclass(frozen=True)
class Report:
    """One diagnostic_msgs/DiagnosticStatus, as plain data."""

    level: int
    name: str
    message: str
    values: tuple[tuple[str, str], ...]
    hardware_id: str = ""


def percentiles_ms(seconds: np.ndarray) -> dict[str, float]:
    """p50, p95, p99 and max of a window of durations (s), in ms; {} for an empty window."""
    if not len(seconds):
        return {}
    ms = np.asarray(seconds) * 1e3
    p50, p95, p99 = np.percentile(ms, (50, 95, 99))  # one call: this runs beside the control thread
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(ms.max())}


class Window:
    """The last `size` durations (s), for percentiles: a ring buffer, one array write per sample."""

    def __init__(self, size: int = 4096) -> None:
        if size <= 0:
            raise ValueError(f"a window holds at least one sample, got size {size}")
        self._v = np.zeros(size)
        self.n = 0
        """samples added so far (all time)"""

    def add(self, seconds: float) -> None:
        self._v[self.n % self._v.size] = seconds
        self.n += 1

    def percentiles(self) -> dict[str, float]:
        """percentiles_ms of the samples held; {} before the first."""
        return percentiles_ms(self._v[: min(self.n, self._v.size)])


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class Reporter:
    """Builds a node's Report each period from its cumulative counters.

    `inputs` and `outputs` name the counters whose rates are reported (e.g. observations and
    actions; states and commands; the bridge's actions and steps); `problems` the counters whose
    growth is a WARN (or an ERROR when nothing went out); `fallback` a problem counter that is an
    ERROR when it grew as much as `outputs` (every output was the fallback: the bridge's watchdog);
    `idle` what the message says while not serving.
    """

    def __init__(self, name: str, inputs: str, outputs: str, problems: Sequence[str], hardware_id: str = "",
                 idle: str = "no commands", fallback: str | None = None) -> None:
        if fallback is not None and fallback not in problems:
            raise ValueError(f"fallback {fallback!r} must be one of the problems {tuple(problems)}")
        self.name, self.inputs, self.outputs = name, inputs, outputs
        self.problems = tuple(problems)
        self.hardware_id = hardware_id
        self.idle, self.fallback = idle, fallback
        self._last: dict[str, int] = {}
        self._last_t: float | None = None

    def report(self, now_s: float, state: str, serving: bool, counts: Mapping[str, int],
               extra: Mapping[str, object] | None = None,
               latency: Mapping[str, Mapping[str, float]] | None = None) -> Report:
        """The status at `now_s` (a monotonic clock, s). `serving`: the node should be sending
        (active); `extra`: more key/values (e.g. the mode); `latency`: {name: percentiles_ms()}."""
        dt = None if self._last_t is None else max(now_s - self._last_t, 1e-9)
        delta = {k: int(v) - self._last.get(k, 0) for k, v in counts.items()}
        self._last, self._last_t = {k: int(v) for k, v in counts.items()}, now_s
        n_in, n_out = delta.get(self.inputs, 0), delta.get(self.outputs, 0)
        bad = {k: delta[k] for k in self.problems if delta.get(k, 0) > 0}
        period = "" if dt is None else f" in the last {dt:.1f} s"
        if not serving:
            level, message = OK, f"{state}: {self.idle}"
        elif self.fallback is not None and n_out and bad.get(self.fallback, 0) >= n_out:
            level, message = ERROR, f"no valid {self.inputs}: {n_out} {self.outputs}{period}, all {self.fallback}; " \
                                    + _describe(bad)
        elif bad and n_in and not n_out:
            level, message = ERROR, f"nothing sent: all {n_in} {self.inputs}{period} rejected or withheld: " \
                                    + _describe(bad)
        elif bad:
            level, message = WARN, _describe(bad) + period
        elif dt is not None and not n_in:
            level, message = WARN, f"no {self.inputs}{period}"
        else:
            rate = "" if dt is None else f", {n_out / dt:.0f} {self.outputs}/s"
            level, message = OK, f"{state}{rate}"
        values: list[tuple[str, str]] = [("state", state)]
        values += [(k, _fmt(v)) for k, v in (extra or {}).items()]
        if dt is not None:
            values += [(f"{self.inputs}_per_s", f"{n_in / dt:.1f}"), (f"{self.outputs}_per_s", f"{n_out / dt:.1f}")]
        values += [(k, str(int(v))) for k, v in counts.items()]
        for what, pct in (latency or {}).items():
            values += [(f"{what}_{q}", f"{v:.3f}") for q, v in pct.items()]
        return Report(level, self.name, message, tuple(values), self.hardware_id)


def _describe(bad: Mapping[str, int]) -> str:
    return ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in bad.items())
