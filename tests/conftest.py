"""Shared fixtures. Every process a test starts gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST."""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import pytest  # noqa: E402

from qmlp_ros.testing import closed_loop  # noqa: E402, F401 - the closed-loop scenario fixture
from tests.ros_helpers import Proc, leased_domain  # noqa: E402


@pytest.fixture
def ros_domain():
    """A ROS_DOMAIN_ID of this test's own, also set in this process's environment."""
    with leased_domain() as d:
        old = os.environ.get("ROS_DOMAIN_ID")
        os.environ["ROS_DOMAIN_ID"] = str(d)
        try:
            yield d
        finally:
            if old is None:
                os.environ.pop("ROS_DOMAIN_ID", None)
            else:
                os.environ["ROS_DOMAIN_ID"] = old


@pytest.fixture
def procs(ros_domain, tmp_path):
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
        for p in reversed(started):
            p.stop()
