"""`qmlp sim` stopped from outside: SIGTERM is an orderly stop; a SIGKILL of it leaves no part running.

SIGTERM (`timeout`, a job scheduler) and SIGHUP act like Ctrl-C: every part is stopped in order,
the bag is finished, the exit status is 1 with `FAILED: interrupted (SIGTERM)`. A `qmlp sim` that
dies without its cleanup (SIGKILL) cannot stop its parts itself; each part watches its parent
(sim_bridge.ros_process.exit_with_parent) and takes its own SIGTERM way out, so the recorder still
finishes the bag.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from pathlib import Path

import pytest

from qmlp_ros.bag.reader import read_run_metadata, read_summary
from qmlp_ros.testing import random_policy
from sim_bridge import topics as T
from tests.ros_helpers import qmlp_cmd, wait_for

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
PARTS = 3
"""bridge, policy node, recorder"""


def children_of(pid: int) -> list[int]:
    """PIDs whose parent is `pid` (from /proc/*/status)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            status = (d / "status").read_text()
        except OSError:
            continue
        if f"\nPPid:\t{pid}\n" in status:
            out.append(int(d.name))
    return out


def running(pid: int) -> bool:
    """True while `pid` exists and is not a zombie."""
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except (OSError, IndexError):
        return False


class Sim:
    """`qmlp sim` of many 300-step episodes in a process of its own; its output collected line by line."""

    def __init__(self, tmp_path: Path, bag: Path) -> None:
        pol = random_policy(tmp_path / "p.safetensors", seed=4)
        self.p = subprocess.Popen(qmlp_cmd("sim", "--env", ENV, "--policy", str(pol), "--episodes", "1000",
                                           "--max-episode-steps", "300", "--bag", str(bag)),
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                                  env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True)
        self.lines: list[str] = []
        self.parts: list[int] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.p.stdout), daemon=True)
        self.reader.start()

    def wait_running(self) -> list[int]:
        """Wait until two episodes have ended; the parts' PIDs."""
        wait_for(lambda: any("episode 1:" in ln for ln in self.lines), 90, what="two episodes")
        self.parts = children_of(self.p.pid)
        assert len(self.parts) == PARTS, self.parts
        return self.parts

    def output(self) -> str:
        self.reader.join(timeout=10)
        return "".join(self.lines)

    def kill_all(self) -> None:
        """SIGKILL, by PID, whatever of qmlp sim and its parts still runs."""
        for pid in (self.p.pid, *self.parts):
            if running(pid):
                os.kill(pid, signal.SIGKILL)
        self.p.wait(timeout=10)


@pytest.fixture
def sim(ros_domain, tmp_path):
    s = Sim(tmp_path, tmp_path / "bag")
    try:
        yield s
    finally:
        s.kill_all()


@pytest.mark.timeout(150)
def test_sigterm_stops_every_part_and_finishes_the_bag(sim, tmp_path):
    parts = sim.wait_running()
    os.kill(sim.p.pid, signal.SIGTERM)
    sim.p.wait(timeout=60)
    out = sim.output()
    assert sim.p.returncode == 1 and "FAILED: interrupted (SIGTERM)" in out, out
    assert not [pid for pid in parts if running(pid)], "every part stopped by qmlp sim itself"
    summary = read_summary(tmp_path / "bag")  # finished: summary and statistics present
    assert summary.counts()[T.STEP] >= 600
    assert read_run_metadata(tmp_path / "bag")["recorded_counts"][T.STEP] == summary.counts()[T.STEP]


@pytest.mark.timeout(150)
def test_parts_stop_themselves_when_qmlp_sim_is_killed(sim, tmp_path):
    parts = sim.wait_running()
    os.kill(sim.p.pid, signal.SIGKILL)
    sim.p.wait(timeout=10)
    wait_for(lambda: not [pid for pid in parts if running(pid)], 30, what="the orphaned parts to stop")
    summary = read_summary(tmp_path / "bag")  # the recorder took its SIGTERM way out: a finished bag
    assert summary.counts()[T.STEP] >= 600
