"""`qmlp sim`: the closed loop in one command: recorder, policy node and bridge as processes.

Start order: recorder, policy node, bridge (the bridge waits until the loop's subscribers
have matched its publishers, so no message is lost before the recorder is listening).
The launcher follows the run through its own small node (episode events, policy status),
waits for the bridge to finish its episodes, then stops the policy node and the recorder
with SIGINT (recorder last, so the bag holds everything) and prints the summary. The bridge
and the policy node each exit only once every reader has acknowledged what they published (at
most 8 s, sim_bridge.ros_process.wait_until_acked; 0.6-3 s at Fast DDS's default heartbeat, ~0.1 s
with the opt-in 100 ms profile sim_bridge.ros_process.DDS_PROFILES_FILE): a
recorder that missed a message gets it repaired, where a writer gone first cost the bag that topic's tail.
The two waits overlap: once the bridge's status says "done" (its episodes are over and nothing but its
exit wait is left), the policy node is stopped at once, not after the bridge has exited; the recorder
is stopped once both have exited. Ctrl-C stops the parts one after another, bridge first.

A short bag is a failure too: once the recorder has finished the bag, the launcher compares the bag's
message counts of /qmlp/step, /clock and (qmlp interface) /joint_states with what the bridge's last
status says it published (`published_counts`, `short_topics`; both in `SimResult.bag_counts` and
`--json`'s `bag_counts`). Fewer in the bag (the recorder missed messages that DDS did not repair before
the bridge exited) fails the run with one line that names each topic's counts; more (another publisher on
that topic in the domain) does not.

A part that dies (policy node, recorder) is a failure: by default the launcher stops the
rest at once (the recorder still finishes its bag) and the run is not ok. Every failure says
why, in one line (`SimResult.failures`, and per part in `SimResult.reasons`): a part that
exits with an error status is quoted from its log (`last_meaningful_line`: the message of the
exception it ended with, or its own last error line); a recorder that stopped for the disk
(exit 3: a refused write, exit 4: free space below `min_free_mb`) says so in its own words,
taken from its status topic (`recorder: no space left on device writing DIR (N messages, up to
sim time T s, recoverable with qmlp bag recover DIR)`). The logs go where a full bag disk
cannot take them with them (qmlp_ros.bag.space.default_log_dir). With
`keep_going` the death is reported as a fault and the bridge finishes its episodes (a dead
policy node's place is taken by the bridge's watchdog, whose safe-action steps the bag
marks with FLAG_WATCHDOG); the run is ok if the bridge completes them. A dead bridge always
ends the run as failed; the policy node and the recorder are then stopped by SIGINT, so the
bag is finished. Children run in sessions of their own, so a terminal Ctrl-C
reaches only the launcher, which stops them in order, by PID.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qmlp_ros.bag.space import DEFAULT_MIN_FREE_MB, default_log_dir
from sim_bridge.params import BridgeConfig, changed, config_from_values, perturbations
from sim_bridge.ros_process import PARENT_PID_VAR, child_env, ensure_local_discovery, stop_by_pid

SIM_WATCHDOG_TIMEOUT_S = 1.0
"""`qmlp sim`'s watchdog_timeout, on purpose longer than the bridge's own 0.5 s (BridgeConfig).
The bridge alone is driven by a policy or a test that answers within milliseconds; `qmlp sim`
runs three processes (bridge, policy node, recorder writing MCAP) beside the launcher's monitor,
usually on a shared machine, where a part can be descheduled for most of a second (a 0.8 s
recorder stall was measured on a loaded 2-core machine, commit 7ebd57f). A lockstep run is meant
to be deterministic: a watchdog step there puts a safe action into the episode. `qmlp sim` has
used 1.0 s since it was written; a user's `--watchdog-timeout` overrides it."""

SIM_BRIDGE = BridgeConfig(episodes=3, watchdog_timeout=SIM_WATCHDOG_TIMEOUT_S)
"""The bridge settings of a SimConfig (and so of `qmlp sim`) unless told otherwise: the bridge's
own defaults (sim_bridge.params.BridgeConfig), but `episodes` 3 (a run ends) and
`watchdog_timeout` SIM_WATCHDOG_TIMEOUT_S. `wait_for_recorder` and `wait_for_event_subscribers`
are set by the launcher itself (part_commands)."""


ROBOT_LOCKSTEP_MAX_STATE_AGE_S = 1e6
"""`qmlp sim --interface robot` in lockstep: the policy node's max_state_age_s. The sim clock stands still while
the bridge waits for a command, so no state can grow old, and a state can be "ahead" of the node's clock only
when /clock messages come late or not at all: the node reads /clock best effort (as rclpy's time source does,
to match any clock publisher), and on a loaded 2-core machine three in a row came after their states (the node's
clock 0.15 s behind a state, over the default 0.1 s: a withheld command, a watchdog step in a deterministic
run). Realtime runs keep the node's default, where the age means what it means on a robot."""


def bridge_config(**values) -> BridgeConfig:
    """SIM_BRIDGE with these fields changed, converted and type-checked as the bridge does
    (sim_bridge.params.config_from_values: lists for ranges are fine; ValueError names a bad value)."""
    return config_from_values(values, SIM_BRIDGE) if values else SIM_BRIDGE


@dataclass(frozen=True)
class SimConfig:
    env: str
    policy: str
    bridge: BridgeConfig = SIM_BRIDGE
    """the bridge's settings: mode, seed, episodes, rate_factor, watchdog_timeout, perturbations, ...
    (`bridge_config(...)` makes one from SIM_BRIDGE)"""
    bag: str | None = None
    """bag directory; None: no recording"""
    max_episode_steps: int = 0
    """time limit per episode, 0 = the env's own"""
    timeout: float = 600.0
    """seconds before the run is declared failed"""
    log_dir: str | None = None
    """where the parts' logs go (default: beside the bag, unless its file system may fill up, else a temp
    dir; qmlp_ros.bag.space.default_log_dir)"""
    min_free_mb: float = DEFAULT_MIN_FREE_MB
    """the recorder stops cleanly (a finished bag, the run failed) below this much free space on the bag's
    file system, MB; 0: only a full disk stops it"""
    policy_dir: str | None = None
    """the policy node's policy_dir: swaps may load only files inside it (None: any)"""
    keep_going: bool = False
    """a policy node or recorder that dies is a fault, reported, and the bridge finishes its episodes"""
    env_kwargs: dict = field(default_factory=dict)
    """the env's options (the policy card's env_kwargs): the bridge makes its env with them"""


@dataclass
class SimResult:
    ok: bool
    episodes: list[dict]
    steps_per_s: float | None
    policy_status: dict
    bridge_status: dict
    bag: str | None
    failures: list[str]
    logs: dict[str, str]
    faults: list[str] = field(default_factory=list)
    """parts that died while the run kept going (SimConfig.keep_going); empty otherwise"""
    reasons: dict[str, str] = field(default_factory=dict)
    """per part that exited with an error: why, in its own words (its log's last meaningful line, or the
    recorder's status); parts killed by a signal have none"""
    bag_counts: dict[str, dict[str, int]] = field(default_factory=dict)
    """per per-step topic checked (published_counts): {"published": n, "recorded": m}, the bridge's count and the
    finished bag's; empty where nothing was compared (no bag, a recorder that did not finish it, a bridge whose
    last status never came)"""

    def to_dict(self) -> dict:
        return {"ok": self.ok, "episodes": self.episodes, "steps_per_s": self.steps_per_s,
                "policy_status": self.policy_status, "bridge_status": self.bridge_status, "bag": self.bag,
                "failures": self.failures, "faults": self.faults, "reasons": self.reasons, "logs": self.logs,
                "bag_counts": self.bag_counts}


def default_bag_dir(env: str, policy: str, root: str = "bags") -> str:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    stem = Path(policy).stem
    name = stem if stem.startswith(env) else f"{env}-{stem}"  # shipped policies are named <env>-...
    return str(Path(root) / f"{stamp}-{name}")


def _param(v) -> str:
    if isinstance(v, list | tuple):
        return "[" + ",".join(_param(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def run_metadata(cfg: SimConfig) -> dict:
    """What the recorder writes as the run's settings (`--meta`): perturbations as the JSON of those
    that differ from the bridge's defaults."""
    b = cfg.bridge
    meta = {"env": cfg.env, "seed": b.seed, "mode": b.mode, "episodes": b.episodes, "rate_factor": b.rate_factor,
            "watchdog_timeout": b.watchdog_timeout, "policy": cfg.policy,
            "perturbations": json.dumps(perturbations(b), sort_keys=True)}
    if b.interface != "qmlp":  # (a qmlp-interface run's metadata is what it was before the robot interface)
        meta |= {"interface": b.interface, "command_interface": b.command_interface}
    if cfg.env_kwargs:
        meta["env_kwargs"] = json.dumps(cfg.env_kwargs, sort_keys=True)
    return meta


def part_commands(cfg: SimConfig, meta: dict) -> dict[str, list[str]]:
    """argv of each part (python -m qmlp_ros ...), in start order."""
    py = [sys.executable, "-m", "qmlp_ros"]
    out = {}
    if cfg.bag:
        rec = py + ["record", "--out", cfg.bag, "--min-free-mb", repr(float(cfg.min_free_mb))]
        for k, v in meta.items():
            rec += ["--meta", f"{k}={v}"]
        out["recorder"] = rec
    robot = cfg.bridge.interface == "robot"
    if robot:  # the robot-interface node, walked to active by itself, on the bridge's sim clock (its stamps)
        out["policy_node"] = py + ["policy-node", "--policy", cfg.policy, "--interface", "robot",
                                   "--command-interface", cfg.bridge.command_interface, "--autostart"]
    else:  # --env checks the dims against the env's defaults: with options, the (checked) first policy's are the dims
        out["policy_node"] = py + ["policy-node", "--policy", cfg.policy] + ([] if cfg.env_kwargs else ["--env", cfg.env])
    if cfg.policy_dir:
        out["policy_node"] += ["--policy-dir", cfg.policy_dir]
    if cfg.bag and not robot:  # the bridge cannot see whether the recorder hears the actions: the policy node waits
        out["policy_node"] += ["--wait-for-action-subscribers", "2"]
    if robot:  # without sim time the node's clock is wall time, and every sim stamp a clock mismatch
        out["policy_node"] += ["--ros-args", "-p", "use_sim_time:=true"]
        if cfg.bag:  # active (which the bridge waits for) once the bridge and the recorder hear its commands
            out["policy_node"] += ["-p", "wait_for_command_subscribers:=2"]
        if cfg.bridge.mode == "lockstep":
            out["policy_node"] += ["-p", f"max_state_age_s:={ROBOT_LOCKSTEP_MAX_STATE_AGE_S!r}"]
    bridge_cfg = dataclasses.replace(
        cfg.bridge, wait_for_recorder=bool(cfg.bag),
        # the launcher's monitor (and the recorder) must hear the episode events of even a short run
        wait_for_event_subscribers=2 if cfg.bag else 1)
    params: dict = {"max_episode_steps": cfg.max_episode_steps} if cfg.max_episode_steps else {}
    params |= changed(bridge_cfg)  # every setting that is not the bridge's own default
    bridge = py + ["bridge", "--env", cfg.env]
    if cfg.env_kwargs:
        bridge += ["--env-kwargs", json.dumps(cfg.env_kwargs, sort_keys=True)]
    bridge += ["--ros-args"]
    for k, v in params.items():
        bridge += ["-p", f"{k}:={_param(v)}"]
    out["bridge"] = bridge
    return out


class Monitor:
    """The launcher's own node: collects episode ends and the latched status topics."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String

        from sim_bridge import topics

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, args=["qmlp-sim", "--ros-args", "-r", "__node:=qmlp_sim_monitor"])
        self.node = rclpy.create_node("qmlp_sim_monitor", context=self.ctx, start_parameter_services=False)
        self.events: list[dict] = []
        self.policy_status: dict = {}
        self.bridge_status: dict = {}
        self.recorder_status: dict = {}
        self.on_episode_end: Callable[[dict], None] | None = None

        def on_event(m):
            e = json.loads(m.data)
            e["_wall"] = time.monotonic()
            self.events.append(e)
            if e.get("event") == "end" and self.on_episode_end:
                self.on_episode_end(e)

        self.node.create_subscription(String, topics.EPISODE, on_event, topics.qos("events"))
        def keep(attr: str) -> Callable[[Any], None]:
            """A callback that keeps a latched JSON topic's last value in self.<attr>."""
            return lambda m: setattr(self, attr, json.loads(m.data))

        self.node.create_subscription(String, topics.POLICY_STATUS, keep("policy_status"), topics.qos("latched"))
        self.node.create_subscription(String, topics.BRIDGE_STATUS, keep("bridge_status"), topics.qos("latched"))
        self.node.create_subscription(String, topics.RECORDER_STATUS, keep("recorder_status"), topics.qos("latched"))
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self.thread.join(timeout=2)
        # the executor first: left to the garbage collector, it destroys its guard condition after
        # the context is gone ("Exception ignored in Executor.__del__ ... InvalidHandle" at exit)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def published_counts(bridge_status: dict) -> dict[str, int]:
    """How many messages of each per-step topic the bridge published, from its last status: one /qmlp/step per
    env step; /clock (and, in the qmlp interface, /joint_states) per step and per reset, and each episode begins
    with a reset (`episode` is the index of the last one begun, from 0; -1 before the first). {} for a status
    that is not the bridge's last (state neither `done` nor `stopped`): its counts may have grown since."""
    if bridge_status.get("state") not in ("done", "stopped") or "steps" not in bridge_status:
        return {}
    steps, resets = int(bridge_status["steps"]), int(bridge_status.get("episode", -1)) + 1
    out = {"/qmlp/step": steps, "/clock": steps + resets}  # sim_bridge.topics.STEP, CLOCK
    if bridge_status.get("interface", "qmlp") == "qmlp":  # the robot interface drops states with drop_prob
        out["/joint_states"] = steps + resets  # sim_bridge.topics.JOINT_STATES
    return out


def short_topics(published: dict[str, int], recorded: dict[str, int]) -> dict[str, dict[str, int]]:
    """The topics of `published` whose `recorded` count is lower ({topic: {"published": n, "recorded": m}}).
    `qmlp sim`'s recorder records every topic, so one the bag does not list was recorded 0 times (a recorder
    stopped from the first step on: the worst short bag, not a topic left out)."""
    return {t: {"published": n, "recorded": recorded.get(t, 0)} for t, n in published.items()
            if recorded.get(t, 0) < n}


def short_bag_line(bag: str, short: dict[str, dict[str, int]], bridge_log: str) -> str:
    """The failure line of a bag that holds fewer per-step messages than the bridge published."""
    counts = ", ".join(f"{t} {c['recorded']} of {c['published']}" for t, c in short.items())
    return (f"bag {bag} is short of what the bridge published: {counts} messages (the recorder missed them and DDS "
            f"did not repair them before the bridge exited, e.g. a recorder descheduled for seconds on a loaded "
            f"machine: see the bridge's exit line in {bridge_log}); the bag is finished but incomplete: record the run "
            f"again, with less load beside it")


RECORDER_STOPPED = (3, 4)
"""the recorder's exit statuses for a stop of its own (qmlp_ros.recorder.EXIT_STORAGE_ERROR, EXIT_LOW_SPACE;
not imported from there: that module imports rclpy)"""
_NOT_A_REASON = re.compile(r"^(\[(INFO|DEBUG)\]|Traceback \(most recent call last\):|During handling of the above"
                           r"|The above exception was|\^+$|~[~^]*$)")
_CLI_PREFIX = re.compile(r"^qmlp [\w-]+: (error: )?")


def last_meaningful_line(log: str | Path, tail_bytes: int = 65536) -> str:
    """Why a part stopped, from its log: the exception a traceback ends with (`OSError: [Errno 28] No
    space left on device`), else the last line that is not noise (ROS INFO/DEBUG logging, traceback
    frames, blank), without a `qmlp <command>: error: ` prefix. '' if there is none or the log cannot
    be read."""
    try:
        with open(log, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - tail_bytes))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return ""
    tb = max((i for i, ln in enumerate(lines) if ln.startswith("Traceback (most recent call last):")), default=None)
    if tb is not None:  # the first unindented line after the frames of the last traceback
        for ln in lines[tb + 1:]:
            if ln.strip() and not ln[0].isspace():
                return ln.strip()
    for ln in reversed(lines):
        if ln.strip() and not ln[0].isspace() and not _NOT_A_REASON.match(ln.strip()):
            return _CLI_PREFIX.sub("", ln.strip())
    return ""


def exit_text(code: int | None) -> str:
    """'status 1', or 'status -9 (SIGKILL)' for a death by signal."""
    if code is not None and code < 0:
        try:
            return f"status {code} ({signal.Signals(-code).name})"
        except ValueError:
            pass
    return f"status {code}"


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP while `SimRun.wait` runs; args[0] is the signal's name."""


def _raise_terminated(signum, _frame) -> None:
    raise Terminated(signal.Signals(signum).name)


PART_STOP_S = 15.0
"""how long `stop` lets the bridge and the policy node exit after SIGINT before it SIGKILLs them: their exit
waits up to EXIT_ACK_S (8 s) for every reader's acknowledgement (a SIGKILLed reader's endpoint stays until its
DDS lease runs out, so it takes the whole wait), plus the rest of their shutdown, which took over 2 s on a loaded
2-core machine (a bridge SIGKILLed at 10 s, test_scenarios' watchdog test, load 5-8)"""
RECORDER_STOP_S = 20.0
"""the same for the recorder, which also finishes the bag (summary, index) before it exits"""


class SimRun:
    """A started loop whose parts can be watched and disturbed while it runs (scenario tests).

        with SimRun(cfg) as run:           # starts recorder, policy node, bridge
            run.pids                       # {"recorder": 1234, "policy_node": ..., "bridge": ...}
            run.wait_for(lambda ev: len(ev) >= 1, timeout=60)   # on /qmlp/episode end events
            run.kill("policy_node")        # expected: not reported as a failure
            res = run.wait()               # SimResult, once the bridge has finished

    Leaving the `with` block (or calling `stop()`) stops every part still running, by PID,
    bridge first and recorder last, as `run_sim` does.
    """

    def __init__(self, cfg: SimConfig, *, on_episode=None, on_fault=None, meta: dict | None = None) -> None:
        """`on_episode(event)` is called for each episode end; `on_fault(text)` the moment a part
        dies while the run goes on (`keep_going`), so a user hears of it before the summary."""
        ensure_local_discovery()
        self.cfg = cfg
        self.on_fault = on_fault
        self.meta = dict(meta or {}) | run_metadata(cfg)
        self.log_dir = Path(cfg.log_dir) if cfg.log_dir else default_log_dir(cfg.bag, cfg.min_free_mb)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, str] = {}
        self.argv = part_commands(cfg, self.meta)
        self.failures: list[str] = []
        self.reasons: dict[str, str] = {}
        """why each part that exited with an error stopped (exit_line)"""
        self.faults: list[str] = []
        """deaths of parts seen while keep_going let the run go on"""
        self._reported: set[str] = set()
        """parts whose early exit is already in failures or faults"""
        self.killed: set[str] = set()
        """parts stopped on purpose (`kill`): their exit is no failure"""
        self._codes: dict[str, int | None] | None = None
        self._interrupted = False
        self._cond = threading.Condition()
        self.monitor = Monitor()

        def episode_end(e: dict) -> None:
            with self._cond:
                self._cond.notify_all()
            if on_episode:
                on_episode(e)

        self.monitor.on_episode_end = episode_end
        try:
            for name in self.argv:
                self.logs[name] = str(self.log_dir / f"{name}.log")
                self._spawn(name, "wb")
        except BaseException:
            self.stop()
            raise
        self._deadline = time.monotonic() + cfg.timeout

    def _spawn(self, name: str, mode: str) -> None:
        env = child_env(PYTHONUNBUFFERED="1")
        env[PARENT_PID_VAR] = str(os.getpid())  # see exit_with_parent
        with open(self.logs[name], mode) as log:
            self.procs[name] = subprocess.Popen(self.argv[name], env=env, stdout=log, stderr=subprocess.STDOUT,
                                                start_new_session=True)

    def __enter__(self) -> SimRun:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def pids(self) -> dict[str, int]:
        """PID of each part, by name (recorder, policy_node, bridge)."""
        return {name: p.pid for name, p in self.procs.items()}

    @property
    def episode_ends(self) -> list[dict]:
        """The bridge's /qmlp/episode end events received so far."""
        return [e for e in list(self.monitor.events) if e.get("event") == "end"]

    def wait_for(self, pred, timeout: float) -> None:
        """Block until pred(episode_ends) is true; TimeoutError after `timeout` s or if the bridge exits first."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred(self.episode_ends):
                left = deadline - time.monotonic()
                if left <= 0 or self.procs["bridge"].poll() is not None:
                    raise TimeoutError(f"condition on the episode events not met within {timeout:g} s "
                                       f"({len(self.episode_ends)} episodes ended; logs in {self.log_dir})")
                self._cond.wait(min(left, 0.05))

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send `sig` to one part (by its PID); its exit then counts as expected."""
        if name not in self.procs:
            raise KeyError(f"no part {name!r}; parts: {', '.join(self.procs)}")
        self.killed.add(name)
        if self.procs[name].poll() is None:
            os.kill(self.procs[name].pid, sig)

    def restart(self, name: str) -> int:
        """Start a part again with its original arguments (its log is appended to); returns the new PID.

        The part must have exited (killed, or died); from now on its exit counts as usual.
        """
        if name not in self.procs:
            raise KeyError(f"no part {name!r}; parts: {', '.join(self.procs)}")
        if self.procs[name].poll() is None:
            raise RuntimeError(f"{name} (PID {self.procs[name].pid}) is still running; kill it first")
        self._spawn(name, "ab")
        self.killed.discard(name)
        self._reported.discard(name)
        return self.procs[name].pid

    def wait(self) -> SimResult:
        """Wait for the bridge to finish its episodes (or Ctrl-C / timeout), stop the rest, summarise.

        SIGTERM and SIGHUP (`timeout`, a closed terminal, a job scheduler) count as Ctrl-C while
        this waits in the main thread: the parts are stopped in order and the bag is finished.
        """
        old_handlers = {}
        if threading.current_thread() is threading.main_thread():
            old_handlers = {s: signal.signal(s, _raise_terminated) for s in (signal.SIGTERM, signal.SIGHUP)}
        try:
            bridge = self.procs["bridge"]
            while bridge.poll() is None and not self._bridge_finishing():
                for name, p in self.procs.items():
                    if name in ("bridge", *self.killed, *self._reported) or p.poll() is None:
                        continue
                    what = self.exit_line(name, p.returncode)
                    self._reported.add(name)
                    if self.cfg.keep_going:
                        self.faults.append(what + ("; the bridge's watchdog applies the safe action"
                                                   if name == "policy_node" else "; the run goes on"))
                        if self.on_fault:
                            self.on_fault(self.faults[-1])
                    else:
                        self.failures.append(what)
                if self.failures:
                    break
                if time.monotonic() > self._deadline:
                    self.failures.append(f"timed out after {self.cfg.timeout:g} s")
                    break
                time.sleep(0.05)
        except KeyboardInterrupt as e:
            self._interrupted = True
            self.failures.append(f"interrupted ({e.args[0] if isinstance(e, Terminated) else 'Ctrl-C'})")
        finally:
            for sig in old_handlers:  # a second SIGTERM must not cut the orderly stop short
                signal.signal(sig, signal.SIG_IGN)
            try:
                self.stop()
            finally:
                for sig, h in old_handlers.items():
                    signal.signal(sig, h)
        return self.result()

    def stop(self) -> None:
        """Stop every part still running, by PID: bridge, policy node, recorder last (idempotent)."""
        if self._codes is not None:
            return
        self._codes = {}
        try:
            # the bridge in its exit wait (<= EXIT_ACK_S) is not cut short; the policy node's wait overlaps it
            finishing = self._bridge_finishing() and not (self.failures or self._interrupted)
            if finishing and "policy_node" in self.procs and self.procs["policy_node"].poll() is None:
                os.kill(self.procs["policy_node"].pid, signal.SIGINT)
            for name in ("bridge", "policy_node", "recorder"):
                if name in self.procs:
                    self._codes[name] = stop_by_pid(self.procs[name], RECORDER_STOP_S if name == "recorder" else PART_STOP_S,
                                              signal_first=not (finishing and name != "recorder"))
            time.sleep(0.2)  # let the monitor take the last latched status
            deadline = time.monotonic() + 2.0  # a bridge that exited 0 sent its last status (the bag's check needs it)
            while (self._codes.get("bridge") == 0 and not published_counts(self.monitor.bridge_status)
                   and time.monotonic() < deadline):
                time.sleep(0.05)
        finally:
            self.monitor.close()

    def _bridge_finishing(self) -> bool:
        """The bridge is still running but its status says "done": its episodes are over, only its exit wait
        (sim_bridge.node.BridgeNode.finish: every reader's acknowledgement, at most EXIT_ACK_S) is left."""
        return self.procs["bridge"].poll() is None and self.monitor.bridge_status.get("state") == "done"

    def exit_line(self, name: str, code: int | None, early: bool = True) -> str:
        """The one line that says a part stopped, and why (module docstring); notes the why in `reasons`."""
        log = self.logs[name]
        why = ""
        if code is not None and code > 0:  # a death by signal leaves nothing in the log that explains it
            st = self.monitor.recorder_status if name == "recorder" else {}
            if st.get("exit_status") == code:  # the recorder's last status, sent before it exited
                why = st.get("reason") or ""
            why = why or last_meaningful_line(log)
        if why:
            self.reasons[name] = why
        if name == "recorder" and code in RECORDER_STOPPED and why:
            return f"recorder: {why}"
        what = f"{name} exited {'early ' if early else ''}with {exit_text(code)}"
        return f"{what}: {why} (log: {log})" if why else f"{what} (log: {log})"

    def result(self) -> SimResult:
        """The run's summary (after `stop`/`wait`)."""
        codes, failures, cfg = self._codes or {}, list(self.failures), self.cfg
        faults = list(self.faults)
        if not self._interrupted:
            if codes.get("bridge") not in (0, None):
                failures.append(self.exit_line("bridge", codes["bridge"], early=False))
            for name in ("policy_node", "recorder"):
                if name in codes and name not in self.killed and codes[name] not in (0, -signal.SIGINT):
                    if name in self._reported:
                        continue  # its early exit is already a failure or a fault
                    what = self.exit_line(name, codes[name], early=False)
                    (faults if cfg.keep_going else failures).append(what)
        st = self.monitor.bridge_status
        # the bridge's own clock: env steps over wall seconds since its first episode began
        sps = st["steps"] / st["elapsed_s"] if st.get("elapsed_s") and st.get("steps") else None
        episodes = [{k: v for k, v in e.items() if not k.startswith("_")} for e in self.episode_ends]
        if not failures and len(episodes) < cfg.bridge.episodes:
            failures.append(f"{len(episodes)} of {cfg.bridge.episodes} episodes reported")
        bag_counts: dict[str, dict[str, int]] = {}
        if cfg.bag and "recorder" in codes and "recorder" not in self.killed and codes["recorder"] in (0, -signal.SIGINT):
            bag_counts, bag_failure = self._check_bag(cfg.bag, st)
            if bag_failure:
                failures.append(bag_failure)
        return SimResult(not failures, episodes, sps, self.monitor.policy_status, self.monitor.bridge_status,
                         cfg.bag, failures, dict(self.logs), faults, dict(self.reasons), bag_counts)

    def _check_bag(self, bag: str, bridge_status: dict) -> tuple[dict[str, dict[str, int]], str | None]:
        """The finished bag's per-step counts against the bridge's (published_counts): ({topic: {published,
        recorded}}, the failure line of a short or unreadable bag, or None)."""
        from qmlp_ros.bag.reader import BagError, read_summary

        published = published_counts(bridge_status)
        if not published:
            return {}, None
        try:
            recorded = read_summary(bag).counts()
        except (BagError, OSError) as e:
            return {}, f"bag {bag}: the recorder exited normally but its bag cannot be read: {e}"
        counts = {t: {"published": n, "recorded": recorded.get(t, 0)} for t, n in published.items()}
        short = short_topics(published, recorded)
        return counts, short_bag_line(bag, short, self.logs["bridge"]) if short else None


def run_sim(cfg: SimConfig, *, on_episode=None, on_fault=None, meta: dict | None = None) -> SimResult:
    """Run the loop to completion (or Ctrl-C / timeout); never leaves a child running."""
    return SimRun(cfg, on_episode=on_episode, on_fault=on_fault, meta=meta).wait()
