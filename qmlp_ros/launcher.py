"""`qmlp sim`: the closed loop in one command: recorder, policy node and bridge as processes.

Start order: recorder, policy node, bridge (the bridge waits until the loop's subscribers
have matched its publishers, so no message is lost before the recorder is listening).
The launcher follows the run through its own small node (episode events, policy status),
waits for the bridge to finish its episodes, then stops the policy node and the recorder
with SIGINT (recorder last, so the bag holds everything) and prints the summary.
Ctrl-C does the same early. Children run in sessions of their own, so a terminal Ctrl-C
reaches only the launcher, which stops them in order, by PID.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from sim_bridge.ros_env import child_env, ensure_local_discovery

PERTURBATION_PARAMS = ("action_noise", "obs_noise", "obs_latency_steps", "action_latency_steps", "drop_prob",
                       "period_jitter", "mass_scale", "friction_scale", "gear_scale", "perturb_seed")


@dataclass(frozen=True)
class SimConfig:
    env: str
    policy: str
    episodes: int = 3
    mode: str = "lockstep"
    seed: int = 0
    bag: str | None = None
    """bag directory; None: no recording"""
    rate_factor: float = 1.0
    watchdog_timeout: float = 1.0
    perturbations: dict = field(default_factory=dict)
    max_episode_steps: int = 0
    """time limit per episode, 0 = the env's own"""
    timeout: float = 600.0
    """seconds before the run is declared failed"""
    log_dir: str | None = None
    """where the parts' logs go (default: the bag dir, or a temp dir)"""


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

    def to_dict(self) -> dict:
        return {"ok": self.ok, "episodes": self.episodes, "steps_per_s": self.steps_per_s,
                "policy_status": self.policy_status, "bridge_status": self.bridge_status, "bag": self.bag,
                "failures": self.failures, "logs": self.logs}


def default_bag_dir(env: str, policy: str, root: str = "bags") -> str:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return str(Path(root) / f"{stamp}-{env}-{Path(policy).stem}")


def _param(v) -> str:
    if isinstance(v, list | tuple):
        return "[" + ",".join(_param(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def part_commands(cfg: SimConfig, meta: dict) -> dict[str, list[str]]:
    """argv of each part (python -m qmlp_ros ...), in start order."""
    py = [sys.executable, "-m", "qmlp_ros"]
    out = {}
    if cfg.bag:
        rec = py + ["record", "--out", cfg.bag]
        for k, v in meta.items():
            rec += ["--meta", f"{k}={v}"]
        out["recorder"] = rec
    out["policy_node"] = py + ["policy-node", "--policy", cfg.policy, "--env", cfg.env]
    params = {"mode": cfg.mode, "seed": cfg.seed, "episodes": cfg.episodes, "rate_factor": float(cfg.rate_factor),
              "watchdog_timeout": float(cfg.watchdog_timeout), "wait_for_recorder": bool(cfg.bag)}
    if cfg.max_episode_steps:
        params["max_episode_steps"] = cfg.max_episode_steps
    params.update(cfg.perturbations)
    bridge = py + ["bridge", "--env", cfg.env, "--ros-args"]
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
        self.on_episode_end = None

        def on_event(m):
            e = json.loads(m.data)
            e["_wall"] = time.monotonic()
            self.events.append(e)
            if e.get("event") == "end" and self.on_episode_end:
                self.on_episode_end(e)

        self.node.create_subscription(String, topics.EPISODE, on_event, topics.qos("events"))
        self.node.create_subscription(String, topics.POLICY_STATUS,
                                      lambda m: setattr(self, "policy_status", json.loads(m.data)), topics.qos("latched"))
        self.node.create_subscription(String, topics.BRIDGE_STATUS,
                                      lambda m: setattr(self, "bridge_status", json.loads(m.data)), topics.qos("latched"))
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
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _stop(p: subprocess.Popen, timeout: float) -> int:
    if p.poll() is None:
        os.kill(p.pid, signal.SIGINT)
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=5)
    return p.returncode


def run_sim(cfg: SimConfig, *, on_episode=None, meta: dict | None = None) -> SimResult:
    """Run the loop to completion (or Ctrl-C / timeout); never leaves a child running."""
    ensure_local_discovery()
    meta = dict(meta or {}) | {"env": cfg.env, "seed": cfg.seed, "mode": cfg.mode, "episodes": cfg.episodes,
                               "rate_factor": cfg.rate_factor, "watchdog_timeout": cfg.watchdog_timeout,
                               "policy": cfg.policy, "perturbations": json.dumps(cfg.perturbations, sort_keys=True)}
    log_dir = Path(cfg.log_dir or (Path(cfg.bag).parent / f".{Path(cfg.bag).name}-logs" if cfg.bag else
                                   Path(os.environ.get("TMPDIR", "/tmp")) / f"qmlp-sim-{os.getpid()}"))
    log_dir.mkdir(parents=True, exist_ok=True)
    env = child_env(PYTHONUNBUFFERED="1")
    monitor = Monitor()
    monitor.on_episode_end = on_episode
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, str] = {}
    failures: list[str] = []
    interrupted = False
    try:
        for name, argv in part_commands(cfg, meta).items():
            logs[name] = str(log_dir / f"{name}.log")
            with open(logs[name], "wb") as log:
                procs[name] = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT,
                                               start_new_session=True)
        deadline = time.monotonic() + cfg.timeout
        bridge = procs["bridge"]
        while bridge.poll() is None:
            for name, p in procs.items():
                if name != "bridge" and p.poll() is not None:
                    failures.append(f"{name} exited early with status {p.returncode} (log: {logs[name]})")
            if failures:
                break
            if time.monotonic() > deadline:
                failures.append(f"timed out after {cfg.timeout:g} s")
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        interrupted = True
        failures.append("interrupted (Ctrl-C)")
    finally:
        # bridge first (no more messages), then the policy node, the recorder last
        codes = {}
        for name in ("bridge", "policy_node", "recorder"):
            if name in procs:
                codes[name] = _stop(procs[name], 20 if name == "recorder" else 10)
        time.sleep(0.2)  # let the monitor take the last latched status
        monitor.close()
    if not interrupted:
        if codes.get("bridge") not in (0, None):
            failures.append(f"bridge exited with status {codes['bridge']} (log: {logs['bridge']})")
        for name in ("policy_node", "recorder"):
            if name in codes and codes[name] not in (0, -signal.SIGINT):
                failures.append(f"{name} exited with status {codes[name]} (log: {logs[name]})")
    ends = [e for e in monitor.events if e.get("event") == "end"]
    st = monitor.bridge_status
    # the bridge's own clock: env steps over wall seconds since its first episode began
    sps = st["steps"] / st["elapsed_s"] if st.get("elapsed_s") and st.get("steps") else None
    episodes = [{k: v for k, v in e.items() if not k.startswith("_")} for e in ends]
    if not failures and len(episodes) < cfg.episodes:
        failures.append(f"{len(episodes)} of {cfg.episodes} episodes reported")
    return SimResult(not failures, episodes, sps, monitor.policy_status, monitor.bridge_status, cfg.bag, failures,
                     logs)
