"""A Ray cluster of several nodes on this machine, for tests: each node a `ray start --block` child of the test.

Every node gets its own --temp-dir (so its workers' scratch directories, `qmlp-scratch/` in it,
are its own), CPUs and ports, and advertises LOOPBACK. A node is stopped, or killed, by the
PIDs of its own process tree (the `ray start` process and its descendants, read from /proc),
never with Ray's own stop command, which ends every Ray process on the machine.

A cluster has token authentication (Ray's default for every cluster from 2.61, opt-in before) with a
random token of its own: every node and every driver a test starts gets it in RAY_AUTH_TOKEN
(`RayCluster.env`), so nothing reads or writes the user's ~/.ray/auth_token.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

LOOPBACK = "127.0.0.2"
"""the nodes' address. Ray replaces 127.0.0.1 (and localhost) by the machine's routable address
(ray._private.services.resolve_ip_for_localhost); any other address of 127.0.0.0/8 is loopback
too on Linux and is kept, so every connection within the cluster goes to this address. (Ray's
own servers listen on all interfaces whatever the address: it has no option for that.)"""
RAY = str(Path(sys.executable).with_name("ray"))
ENV = {"RAY_USAGE_STATS_ENABLED": "0"}
"""what every Ray process a test starts adds to its environment (RayCluster.env: this and the cluster's token)"""
HEAD_ENV = {"RAY_health_check_period_ms": "1000", "RAY_health_check_failure_threshold": "3"}
"""what the head's processes add: its GCS marks a node whose raylet stopped answering dead after 3 missed health
checks 1 s apart (Ray's default: 5, 3 s apart), so the runs of a killed node are retried ~3 s after the kill,
not ~15 s; a raylet that answers late, as on a loaded machine, still has 3 checks of 10 s each (a check's timeout)"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_tree(pid: int) -> list[tuple[int, str]]:
    """`pid` and its descendants, each as (pid, start time) so that a reused PID is never mistaken for it."""
    children: dict[int, list[int]] = {}
    start: dict[int, str] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(d))  # fields[1]: ppid
        start[int(d)] = fields[19]  # starttime
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        if p in start:
            out.append((p, start[p]))
            todo += children.get(p, [])
    return out


def alive(entry: tuple[int, str]) -> bool:
    pid, started = entry
    try:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return stat[19] == started and stat[0] != "Z"


class RayNode:
    """One `ray start --block` child: the head (no `head_address`) or a node joining it."""

    def __init__(self, name: str, root: Path, *, cpus: int, env: dict[str, str], head_address: str | None = None,
                 resources: dict | None = None) -> None:
        self.name, self.temp_dir = name, root / name
        self.temp_dir.mkdir(parents=True)
        self.log_path = root / f"{name}.log"
        args = [RAY, "start", "--block", "--disable-usage-stats", f"--node-ip-address={LOOPBACK}",
                f"--temp-dir={self.temp_dir}", f"--num-cpus={cpus}", "--object-store-memory=200000000"]
        if resources:
            args.append(f"--resources={json.dumps(resources)}")
        if head_address is None:
            self.port = free_port()
            self.address = f"{LOOPBACK}:{self.port}"
            args += ["--head", f"--port={self.port}", "--include-dashboard=false",
                     f"--ray-client-server-port={free_port()}"]
            env = {**env, **HEAD_ENV}
        else:
            self.address = head_address
            args.append(f"--address={head_address}")
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env={**os.environ, **env})

    @property
    def scratch(self) -> Path:
        """Where this node's tasks train (training.sweep_ray.scratch_root)."""
        return self.temp_dir / "qmlp-scratch"

    def wait_started(self, timeout: float = 90) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if "Ray runtime started" in self.log_path.read_text(errors="replace"):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise RuntimeError(f"ray node {self.name} did not start (exit {self.proc.poll()}); its log:\n"
                           + self.log_path.read_text(errors="replace")[-3000:])

    def kill(self) -> None:
        """SIGKILL the node's whole process tree at once, as a machine that dies."""
        tree = process_tree(self.proc.pid)
        for pid, _ in tree:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self, timeout: float = 30) -> None:
        """SIGTERM `ray start` (it stops its own processes), then SIGKILL whatever of its tree is left."""
        tree = process_tree(self.proc.pid)
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=timeout)
        end = time.monotonic() + 10  # its processes end on their own once `ray start` has gone
        while any(alive(e) for e in tree) and time.monotonic() < end:
            time.sleep(0.2)
        for e in tree:
            if alive(e):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(e[0], signal.SIGKILL)
        if self.proc.poll() is None:
            self.proc.wait(timeout=timeout)


class RayCluster:
    """A head and further nodes on this machine, under a short temp dir (Ray's socket paths must stay short)."""

    def __init__(self) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="qr-", dir="/tmp"))
        self.nodes: list[RayNode] = []
        self.token = secrets.token_hex(32)
        """the cluster's authentication token, held only by the environments of its nodes and drivers"""

    @property
    def env(self) -> dict[str, str]:
        """What a node or a driver of this cluster adds to its environment: ENV and the cluster's token.
        RAY_AUTH_MODE=token asks older Ray (before 2.61) for authentication too; RAY_AUTH_TOKEN comes before
        RAY_AUTH_TOKEN_PATH and ~/.ray/auth_token, so a token the user has elsewhere is not used."""
        return {**ENV, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": self.token}

    @property
    def head(self) -> RayNode:
        return self.nodes[0]

    def add(self, name: str, cpus: int = 1, **kw) -> RayNode:
        node = RayNode(name, self.root, cpus=cpus, env=self.env, head_address=self.head.address if self.nodes else None,
                       **kw)
        self.nodes.append(node)
        node.wait_started()
        return node

    def close(self) -> None:
        for node in reversed(self.nodes):
            node.stop()
        shutil.rmtree(self.root, ignore_errors=True)
