"""A minimal stand-in for the policy node: answers every observation, optionally records.

A test stand-in (not installed with the package): for the bridge's tests, not for control. It answers each
`/qmlp/observation` with a `/qmlp/action` stamped with the observation's stamp, by one of
the built-in `--policy` rules:
    zeros    the zero action
    random   uniform in the action bounds, from a Generator seeded `--seed` (one draw per
             observation received, so lockstep runs are reproducible)
and, with `--record FILE.npz`, saves what it saw: observation stamps (ns) and vectors, the
actions it sent, `/qmlp/step` stamps and values, and the `/qmlp/episode` events (JSON).
With `--exit-when-done` it exits once `/qmlp/bridge_status` says the bridge is done.

    python -m tests.responder --env HalfCheetah-v5 --policy random --record out.npz
The `Responder` class is the same thing in-process, with any `answer(stamp_ns, obs)`;
call `connect()` once the bridge is up: it answers only when it can also see everything
the bridge publishes, so a recording made by it misses nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from sim_bridge import topics as T
from sim_bridge.ros_process import Pump, run_node


class Reply(NamedTuple):
    """One action message; `stamp_ns` None = the observation's own stamp."""

    action: object
    stamp_ns: int | None = None


Answer = Callable[[int, np.ndarray], "np.ndarray | list[float] | list[Reply] | None"]
"""(observation stamp in ns, observation) -> the action to send, a list of Replies to send
in order (tests of bad input), or None to stay silent"""


class Responder(Node):
    """Answers observations with `answer`; `pump(timeout)` handles what has arrived."""

    def __init__(self, answer: Answer, *, record: bool = False, watch: bool = True, clock: bool = False,
                 name: str = "responder", **node_kwargs) -> None:
        super().__init__(name, **node_kwargs)
        self.answer = answer
        self.record = record
        self.watched = []
        if watch:
            self.watched += [self.create_subscription(JointState, T.STEP, self._on_step, T.qos("loop")),
                             self.create_subscription(String, T.EPISODE, self._on_episode, T.qos("events")),
                             self.create_subscription(String, T.BRIDGE_STATUS, self._on_status, T.qos("latched")),
                             self.create_subscription(String, T.PERTURBATIONS, self._on_perturb, T.qos("latched"))]
        if clock:
            self.watched.append(self.create_subscription(Clock, T.CLOCK, self._on_clock, T.qos("clock")))
        self.pub_action = None
        self.pump_ = Pump(self, self.watched)
        self.clock_ns: list[int] = []
        self.obs_wall: list[float] = []
        self.step_wall: list[float] = []
        self.msg = JointState()
        self.obs_stamps: list[int] = []
        self.obs: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.step_stamps: list[int] = []
        self.steps: list[np.ndarray] = []
        self.applied: list[np.ndarray] = []
        self.events: list[dict] = []
        self.perturbations: list[dict] = []
        self.status: dict = {}
        self.n_obs = 0
        self.stop_requested = False  # set by SIGINT/SIGTERM (run_node's handlers)

    # --- callbacks ---------------------------------------------------------------------------
    def _on_obs(self, msg: JointState) -> None:
        st = msg.header.stamp
        ns = st.sec * 1_000_000_000 + st.nanosec
        obs = np.frombuffer(msg.position, dtype=np.float64) if len(msg.position) else np.zeros(0)
        self.n_obs += 1
        a = self.answer(ns, obs)
        if self.record:
            self.obs_stamps.append(ns)
            self.obs.append(obs.copy())
        if self.record:
            self.obs_wall.append(time.monotonic())
        if a is None:
            return
        replies = a if isinstance(a, list) and a and isinstance(a[0], Reply) else [Reply(a)]
        m = self.msg
        for r in replies:
            if r.stamp_ns is None:
                m.header.stamp = msg.header.stamp
            else:
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(r.stamp_ns, 1_000_000_000)
            m.effort = np.asarray(r.action, dtype=np.float64)
            self.pub_action.publish(m)
        if self.record:
            self.actions.append(np.array(replies[-1].action, dtype=np.float64))

    def _on_step(self, msg: JointState) -> None:
        if self.record:
            st = msg.header.stamp
            self.step_stamps.append(st.sec * 1_000_000_000 + st.nanosec)
            self.step_wall.append(time.monotonic())
            self.steps.append(np.array(msg.position))
            self.applied.append(np.array(msg.effort))

    def _on_episode(self, msg: String) -> None:
        self.events.append(json.loads(msg.data))

    def _on_status(self, msg: String) -> None:
        self.status = json.loads(msg.data)

    def _on_clock(self, msg: Clock) -> None:
        self.clock_ns.append(msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)

    def _on_perturb(self, msg: String) -> None:
        self.perturbations.append(json.loads(msg.data))

    # --- driving -----------------------------------------------------------------------------
    def connect(self, timeout_s: float = 30.0) -> None:
        """Once every watched topic has the bridge's publisher, start answering.

        The bridge starts stepping as soon as it sees an observation subscriber and an action
        publisher; creating those last means nothing the bridge sends is missed here.
        """
        deadline = time.monotonic() + timeout_s
        while not all(s.get_publisher_count() for s in self.watched):
            if time.monotonic() > deadline:
                missing = [s.topic_name for s in self.watched if not s.get_publisher_count()]
                raise TimeoutError(f"no publisher of {', '.join(missing)} after {timeout_s:g} s: is the bridge up?")
            self.pump(0.02)
        self.pub_action = self.create_publisher(JointState, T.ACTION, T.qos("loop"))
        obs = self.create_subscription(JointState, T.OBSERVATION, self._on_obs, T.qos("loop", reader=True))
        self.pump_ = Pump(self, [obs, *self.watched])

    def pump(self, timeout_s: float = 0.05) -> int:
        return self.pump_.pump(timeout_s)

    def spin_until(self, pred: Callable[[], bool], timeout_s: float, what: str = "condition") -> None:
        """Pump until `pred()` holds; TimeoutError (naming `what` and the last status) if it does not."""
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}; last status {self.status}")
            self.pump(0.02)

    def save(self, path: str) -> None:
        np.savez(path, obs_stamps=np.array(self.obs_stamps, dtype=np.int64),
                 obs=np.array(self.obs), actions=np.array(self.actions),
                 step_stamps=np.array(self.step_stamps, dtype=np.int64), steps=np.array(self.steps),
                 applied=np.array(self.applied), events=json.dumps(self.events), status=json.dumps(self.status))


def policy(name: str, env_id: str, seed: int) -> Answer:
    from sim_bridge.envs import env_info

    info = env_info(env_id)
    low, high = np.asarray(info.action_low), np.asarray(info.action_high)
    if name == "zeros":
        zero = np.clip(np.zeros(info.act_dim), low, high)
        return lambda ns, obs: zero
    if name == "random":
        rng = np.random.default_rng(seed)
        return lambda ns, obs: rng.uniform(low, high)
    raise ValueError(f"unknown policy {name!r}: choose zeros or random")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.responder", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--policy", default="random", choices=("zeros", "random"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--record", help="save what was seen to this .npz at exit")
    p.add_argument("--exit-when-done", action="store_true", help="exit when the bridge's status says done")
    p.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[])
    args = p.parse_args(argv)

    def make() -> Responder:
        return Responder(policy(args.policy, args.env, args.seed), record=bool(args.record),
                         watch=bool(args.record) or args.exit_when_done)

    def run(node: Responder, _executor) -> int:
        node.connect(timeout_s=60.0)
        print("responder ready", flush=True)
        while not node.stop_requested and node.context.ok():
            node.pump(0.05)
            if args.exit_when_done and node.status.get("state") in ("done", "stopped"):
                for _ in range(5):  # what the bridge sent just before its last status
                    node.pump(0.01)
                print(json.dumps(node.status), flush=True)
                break
        return 0

    def close(node: Responder) -> None:
        if args.record:
            node.save(args.record)

    return run_node(make, run, argv=["responder", "--ros-args", *args.ros_args] if args.ros_args else ["responder"],
                    close=close)


if __name__ == "__main__":
    sys.exit(main())
