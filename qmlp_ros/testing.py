"""Closed-loop scenario tests in a few lines: the `closed_loop` pytest fixture and what it is made of.

Register the plugin once (in a conftest.py: `pytest_plugins = ["qmlp_ros.pytest_plugin"]`), then:

    import pytest
    from sim_bridge import topics as T

    @pytest.mark.ros
    @pytest.mark.timeout(120)
    def test_cheetah_under_action_noise(closed_loop):
        run = closed_loop("policies/shipped/HalfCheetah-v5-td3-qmlp.safetensors", env="HalfCheetah-v5",
                          episodes=2, max_episode_steps=200, action_noise=0.1)
        a = run.analysis                   # qmlp_ros.bag.analysis.BagAnalysis of the run's bag
        assert a.returns["n"] == 2 and a.returns["mean"] > 500
        assert a.latency_ms["p99"] < 50    # ms, observation to action, at the recorder
        assert a.steps["watchdog"] == 0 and a.pairing["unanswered"] == 0

    @pytest.mark.ros
    @pytest.mark.timeout(120)
    def test_watchdog_takes_over(closed_loop):
        loop = closed_loop.start("my_policy.safetensors", env="HalfCheetah-v5", episodes=2,
                                 max_episode_steps=100, watchdog_timeout=0.02)
        loop.wait_for_episodes(1)          # the first episode ran on the policy
        loop.kill("policy_node")           # SIGKILL by PID (loop.pids has every part's)
        # loop.restart("policy_node")      # would start it again: control resumes
        run = loop.finish()                # the bridge finishes its episodes on the safe action
        assert run.analysis.steps["watchdog"] > 0

`closed_loop(policy, env, ...)` runs the loop to the end and returns a `LoopRun`;
`closed_loop.start(...)` returns a `RunningLoop` at once. Arguments: `env`, `episodes`,
`mode` ("lockstep" or "realtime"), `seed`, `max_episode_steps`, `rate_factor`,
`watchdog_timeout`, `timeout`, `policy_dir` (the policy node's), `keep_going` (a dead part is
a fault, not the end: SimConfig.keep_going), and perturbations as keywords or as a dict
(`perturbations={...}`) with the bridge's parameter names (sim_bridge.params.PERTURBATIONS:
action_noise, obs_noise, obs_latency_steps, action_latency_steps, drop_prob, ...). A run that
fails (a part crashed, fewer episodes than asked, timeout) fails the test with the parts' log
tails, unless `check=False`. Bags go to the test's tmp_path. Every part still running at
teardown is stopped by PID.

Each test gets a ROS domain of its own from the `ros_domain` fixture. The plugin brings a
default one (a machine-wide lease through lock files, as the project's tests do); a
`ros_domain` fixture of your own conftest.py takes precedence.

This module needs no pytest (the benchmarks use `leased_domain` and `random_policy`); the
fixtures themselves are in qmlp_ros/pytest_plugin.py. A failed loop raises `LoopFailed`, an
AssertionError, so a test fails with the parts' log tails.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from sim_bridge.params import PERTURBATIONS

from .launcher import SIM_WATCHDOG_TIMEOUT_S, SimConfig, SimResult, SimRun, bridge_config

LOG_TAIL_CHARS = 2000
LOCK_DIR = Path(os.environ.get("QMLP_DOMAIN_LOCKS", "/tmp/qmlp-ros-domain-locks"))
DOMAIN_RANGE = range(20, 160)


class LoopFailed(AssertionError):
    """A closed loop that failed (a part crashed, fewer episodes than asked, timeout); the message has the log tails."""


@dataclass
class LoopRun:
    """A finished closed-loop run: the launcher's result and its bag, analysed on first use."""

    result: SimResult
    bag: Path
    pids: dict[str, int]
    config: SimConfig
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.result.ok

    @cached_property
    def analysis(self):
        """qmlp_ros.bag.analysis.BagAnalysis of the bag (returns, latency, flags, pairing, ...)."""
        from .bag.analysis import analyze

        return analyze(self.bag)

    @property
    def records(self):
        """The decoded records of the bag (steps, observations, actions, events)."""
        return self.analysis.records

    @property
    def lags(self):
        """Per applied step, how many steps old the answered observation was (bag.analysis.step_lags)."""
        return self.analysis.lags

    @property
    def returns(self) -> list[float]:
        """Returns of the complete episodes, recomputed from the bag's recorded rewards."""
        return [e["return"] for e in self.analysis.episodes if e["end"] in ("terminated", "truncated")]

    def log_tails(self) -> str:
        out = []
        for name, path in self.result.logs.items():
            try:
                text = Path(path).read_text(errors="replace")
            except OSError:
                continue
            out.append(f"--- {name} ({path}) ---\n{text[-LOG_TAIL_CHARS:]}")
        return "\n".join(out)


class RunningLoop:
    """A loop that is running: its parts' PIDs, episode events so far, and ways to disturb it."""

    def __init__(self, sim: SimRun, bag: Path, check: bool) -> None:
        self.sim, self.bag, self.check = sim, bag, check
        self.run: LoopRun | None = None

    @property
    def pids(self) -> dict[str, int]:
        """{"recorder": pid, "policy_node": pid, "bridge": pid}"""
        return self.sim.pids

    @property
    def episode_ends(self) -> list[dict]:
        """The bridge's /qmlp/episode end events so far (return, length, reason, ...)."""
        return self.sim.episode_ends

    def wait_for_episodes(self, n: int, timeout: float = 120.0) -> None:
        """Block until `n` episodes have ended (LoopFailed on timeout or an early bridge exit)."""
        try:
            self.sim.wait_for(lambda ends: len(ends) >= n, timeout)
        except TimeoutError as e:
            raise LoopFailed(str(e)) from None

    def kill(self, part: str, sig: int | None = None) -> None:
        """Send `sig` (default SIGKILL) to one part by PID; its exit is then not a failure."""
        import signal

        self.sim.kill(part, signal.SIGKILL if sig is None else sig)

    def restart(self, part: str, timeout: float = 10.0) -> int:
        """Start a killed part again (same arguments; waits up to `timeout` s for the old process to go); new PID."""
        import time

        deadline = time.monotonic() + timeout
        while self.sim.procs[part].poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.sim.restart(part)

    def finish(self) -> LoopRun:
        """Wait for the bridge to finish, stop the rest; the run (fails the test if it failed and check)."""
        if self.run is None:
            res = self.sim.wait()
            self.run = LoopRun(res, self.bag, self.sim.pids, self.sim.cfg)
            if self.check and not res.ok:
                raise LoopFailed("closed loop failed: " + "; ".join(res.failures) + "\n" + self.run.log_tails())
        return self.run

    def stop(self) -> None:
        self.sim.stop()


class ClosedLoop:
    """The `closed_loop` fixture's value: call it to run a loop, or `.start(...)` it."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.running: list[RunningLoop] = []

    def start(self, policy: str | Path, env: str | None = None, *, episodes: int = 1, mode: str = "lockstep",
              seed: int = 0, max_episode_steps: int = 0, rate_factor: float = 1.0,
              watchdog_timeout: float = SIM_WATCHDOG_TIMEOUT_S,
              perturbations: dict | None = None, timeout: float = 300.0, check: bool = True,
              policy_dir: str | Path | None = None, keep_going: bool = False, **perturbation_kw) -> RunningLoop:
        """Start recorder, policy node and bridge; return at once (see the module docstring)."""
        pert = dict(perturbations or {}) | perturbation_kw
        unknown = sorted(set(pert) - set(PERTURBATIONS))
        if unknown:
            raise TypeError(f"unknown perturbation(s) {unknown}; the bridge knows {list(PERTURBATIONS)}")
        if env is None:
            from policies.policy_file import load_policy

            env = load_policy(policy).card.env_id
        n = len(self.running)
        bag = self.tmp_path / f"loop{n}-bag"
        bridge = bridge_config(episodes=episodes, mode=mode, seed=seed, rate_factor=rate_factor,
                               watchdog_timeout=watchdog_timeout, **pert)
        cfg = SimConfig(env=env, policy=str(Path(policy).resolve()), bridge=bridge, bag=str(bag),
                        max_episode_steps=max_episode_steps, timeout=timeout,
                        log_dir=str(self.tmp_path / f"loop{n}-logs"),
                        policy_dir=str(policy_dir) if policy_dir else None, keep_going=keep_going)
        loop = RunningLoop(SimRun(cfg, meta={"purpose": "scenario test"}), bag, check)
        self.running.append(loop)
        return loop

    def __call__(self, policy: str | Path, env: str | None = None, **kw) -> LoopRun:
        """Run a loop to its end (same arguments as `start`) and return the finished run."""
        return self.start(policy, env, **kw).finish()

    def close(self) -> None:
        for loop in reversed(self.running):
            loop.stop()



def random_policy(path: str | Path, env: str = "HalfCheetah-v5", kind: str = "qmlp", seed: int = 0,
                  hidden: int = 32, obs_history: int = 1, train_perturbations: dict | None = None,
                  env_kwargs: dict | None = None, layout: bool = False) -> Path:
    """A randomly initialised policy file for `env` (a stand-in actor for loop tests), optionally with an
    observation history of `obs_history` K and a card that says it was trained under `train_perturbations`;
    for `env` made with `env_kwargs` (on the card), and with the env's layout on the card (`layout`, or
    whenever env_kwargs are given: a card from `qmlp train` has both)."""
    from policies.arch import ActorSpec
    from policies.networks import make_actor
    from policies.policy_file import PolicyCard, save_policy
    from sim_bridge.envs import env_info
    from sim_bridge.layouts import card_layout

    kwargs = dict(env_kwargs or {})
    info = env_info(env, kwargs)
    spec = ActorSpec.build(kind, info.obs_dim, info.act_dim, hidden, kappa=1.0, obs_history=obs_history)
    actor = make_actor(spec, info.action_low, info.action_high, seed=seed)
    save_policy(path, PolicyCard(env, spec, info.action_low, info.action_high, seed=seed,
                                 layout=card_layout(env, kwargs) if layout or kwargs else None, env_kwargs=kwargs,
                                 train_perturbations=train_perturbations), actor.state_dict())
    return Path(path)

@contextlib.contextmanager
def leased_domain():
    """A ROS_DOMAIN_ID no other live process holds (lock files), set in os.environ meanwhile."""
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    domains = list(DOMAIN_RANGE)
    start = os.getpid() % len(domains)
    for d in domains[start:] + domains[:start]:
        f = open(LOCK_DIR / f"{d}.lock", "w")  # noqa: SIM115 - held for the lease's lifetime
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            continue
        old = os.environ.get("ROS_DOMAIN_ID")
        os.environ["ROS_DOMAIN_ID"] = str(d)
        try:
            yield d
        finally:
            if old is None:
                os.environ.pop("ROS_DOMAIN_ID", None)
            else:
                os.environ["ROS_DOMAIN_ID"] = old
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
        return
    raise RuntimeError(f"no free ROS_DOMAIN_ID in {DOMAIN_RANGE}")
