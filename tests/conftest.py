"""Shared fixtures. Every process a test starts gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST."""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import pytest  # noqa: E402

# closed_loop: the scenario fixture; ros_domain: a leased ROS_DOMAIN_ID, also set in os.environ
from qmlp_ros.pytest_plugin import closed_loop, ros_domain  # noqa: E402, F401
from tests.ros_helpers import Proc  # noqa: E402

LONGEST_FIRST = ("test_training_learning.py", "test_sweep_ray_cluster.py", "test_robustness_report.py",
                 "test_faults_parts.py", "test_faults_policy_node.py", "test_parity.py", "test_robustness_ros.py",
                 "test_sim_e2e.py", "test_training_sweep.py", "test_scenarios.py", "test_faults_disk.py")
"""the files that take longest (a serial clean-clone run on a 2-core AMD EPYC, 2026-12-23: 60-150 s each)"""


def pytest_collection_modifyitems(session, config, items):
    """The longest files first, the rest as collected (a stable sort: each file's own order is kept).
    With workers (./run-tests' default: pytest-xdist --dist loadfile, whole files each), a long file handed
    out last kept one worker busy for minutes while the other had nothing left."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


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
