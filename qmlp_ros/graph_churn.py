"""Participants that join the ROS graph during a run, on purpose: what a robot sees all the time
(`ros2 topic echo`, rviz, a Foxglove bridge, `qmlp swap` itself). Used by
tests/test_graph_changes.py and the graph-change section of benchmarks/loop_speed.py.

`Joiners(domain).run()` starts `n` bare rclpy processes (`BARE_NODE`: rclpy.init, one node,
sleep `alive_s`, destroy) one every `gap_s` seconds, waits for them and stops any left by PID
(SIGINT, then SIGKILL). They get `sim_bridge.ros_process.child_env` (local discovery, the given
ROS_DOMAIN_ID) and nothing of the project's: plain participants with rmw_fastrtps's defaults,
as a user's tool is. Each `Join` has wall-clock times (time.time_ns, the clock of DDS source and
reception timestamps, so of a bag's log times): when the process started and when its node
existed (the child prints it), for attributing a run's late steps to joins.

Why a join costs anything (measured, README "Graph changes"): with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST rmw_fastrtps gives every participant Fast DDS's
shared-memory transport; the first message a participant sends to a new one opens that one's
shared-memory port, and Fast DDS 2.14 checks the port's listener first, sleeping 333 ms
(`healthy_check_timeout_ms` / 3 of the port's owner) when the listener looks idle, while it
holds the participant's send lock. Every send of that process waits meanwhile, and rclpy's
`publish` keeps the GIL while it waits, so every Python thread of the process stops too.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass, field

from sim_bridge.ros_process import child_env, stop_by_pid

BARE_NODE = ("import sys, time, rclpy\n"
             "rclpy.init()\n"
             "node = rclpy.create_node('graph_joiner')\n"
             "print('node', time.time_ns(), flush=True)\n"
             "time.sleep(float(sys.argv[1]))\n"
             "node.destroy_node()\n"
             "rclpy.shutdown()\n")
"""the joiner: a plain rclpy process that only creates a node and sleeps (the issue's experiment)"""


@dataclass
class Join:
    """One joiner: wall-clock ns (time.time_ns) of its start, its node's creation (None if it never said), its exit."""

    start_ns: int
    node_ns: int | None = None
    end_ns: int | None = None
    returncode: int | None = None


@dataclass
class Joiners:
    """`n` bare participants joining one after another, `gap_s` apart, each alive `alive_s` after its node exists."""

    domain: int
    n: int = 3
    gap_s: float = 1.0
    alive_s: float = 1.5
    python: str = sys.executable
    argv: list[str] | None = None
    """each joiner's command instead of the bare node (e.g. `qmlp swap POLICY`: a qmlp tool joining)"""
    env: dict[str, str] = field(default_factory=dict)
    """more environment for the joiners (e.g. FASTRTPS_DEFAULT_PROFILES_FILE)"""
    unset: tuple[str, ...] = ()
    """environment variables the joiners must not inherit"""
    timeout_s: float = 60.0
    """the longest run() waits for them all; any left then is killed"""
    joins: list[Join] = field(default_factory=list)

    def run(self) -> list[Join]:
        """Start them, wait for all to exit (stopping stragglers by PID); returns `joins`."""
        env = child_env(self.domain, PYTHONUNBUFFERED="1", **self.env)
        for k in self.unset:
            env.pop(k, None)
        argv = self.argv or [self.python, "-c", BARE_NODE, repr(self.alive_s)]
        procs: list[subprocess.Popen] = []
        try:
            t0 = time.monotonic()
            for i in range(self.n):
                delay = t0 + i * self.gap_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                self.joins.append(Join(time.time_ns()))
                procs.append(subprocess.Popen(argv, env=env,
                                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                              start_new_session=True))
            deadline = time.monotonic() + self.timeout_s
            for j, p in zip(self.joins, procs, strict=True):
                try:
                    out, _ = p.communicate(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    continue
                j.end_ns, j.returncode = time.time_ns(), p.returncode
                for line in out.splitlines():
                    if line.startswith("node "):
                        j.node_ns = int(line.split()[1])
        finally:
            for p in procs:
                stop_by_pid(p, 5.0)
        return self.joins


