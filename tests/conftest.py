"""Shared fixtures. Every process a test starts gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST."""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import pytest  # noqa: E402

# closed_loop: the scenario fixture; ros_domain: a leased ROS_DOMAIN_ID, also set in os.environ
from qmlp_ros.pytest_plugin import closed_loop, ros_domain  # noqa: E402, F401
from tests.ros_helpers import Proc  # noqa: E402


@pytest.fixture
def procs(ros_domain, tmp_path):  # noqa: F811 - the fixture imported above
    """Start child processes with `procs.start(args, name)`; all are stopped by PID at teardown."""
    started: list[Proc] = []

    class Starter:
        domain = ros_domain

        def start(self, args, name="proc", **env):
            p = Proc(list(args), ros_domain, tmp_path / f"{name}.log", **env)
            started.append(p)
            return p

    try:
        yield Starter()
    finally:
        for p in reversed(started):  # all at once: each one's exit wait (every reader's ack, up to 3 s) overlaps
            p.interrupt()
        for p in reversed(started):
            p.stop()
