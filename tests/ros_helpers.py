"""Helpers for tests that start ROS 2 processes: unique domain ids and processes stopped by PID.

Domain ids are leased machine-wide through lock files, so test runs that happen at the
same time (two developers, CI, parallel workers) never share a DDS domain.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

# The lease itself lives in qmlp_ros.testing (users' scenario tests need it too).
from qmlp_ros.testing import leased_domain  # noqa: E402, F401
from sim_bridge.ros_process import child_env, stop_by_pid  # noqa: F401 - tests stop children with it


class Proc:
    """A child process started by a test; `stop()` stops it by PID (SIGINT, then SIGKILL)."""

    def __init__(self, args: list[str], domain_id: int, log: Path, **env: str) -> None:
        self.args, self.log_path = args, log
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.p = subprocess.Popen(args, env=child_env(domain_id, PYTHONUNBUFFERED="1", **env),
                                  stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        self.pid = self.p.pid
        self._interrupted = False

    def alive(self) -> bool:
        return self.p.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            os.kill(self.pid, sig)

    def wait(self, timeout: float) -> int:
        return self.p.wait(timeout=timeout)

    def interrupt(self) -> None:
        """SIGINT it once (a second SIGINT is not sent by stop()): processes stopped together exit together."""
        if self.alive() and not self._interrupted:
            os.kill(self.pid, signal.SIGINT)
            self._interrupted = True

    def stop(self, timeout: float = 10.0) -> int | None:
        try:
            if self.alive():
                self.interrupt()
                try:
                    self.p.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    os.kill(self.pid, signal.SIGKILL)
                    self.p.wait(timeout=5)
        finally:
            self._log.close()
        return self.p.returncode

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")


def qmlp_cmd(*args: str) -> list[str]:
    """argv running the qmlp command with this interpreter."""
    return [sys.executable, "-m", "qmlp_ros", *args]


def responder_cmd(*args: str) -> list[str]:
    """argv running the test responder (tests/responder.py, a stand-in policy) with this interpreter."""
    return [sys.executable, str(Path(__file__).with_name("responder.py")), *args]


def wait_for(pred, timeout: float, interval: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
