"""The pytest plugin of qmlp_ros.testing: the `ros_domain` and `closed_loop` fixtures.

Register it once, in a conftest.py: `pytest_plugins = ["qmlp_ros.pytest_plugin"]`; the
module docstring of qmlp_ros/testing.py shows what a scenario test looks like.
"""

from __future__ import annotations

import os

import pytest

from .testing import ClosedLoop, leased_domain


@pytest.fixture
def ros_domain():
    """A ROS_DOMAIN_ID of this test's own (overridden by a conftest.py fixture of the same name)."""
    with leased_domain() as d:
        yield d


@pytest.fixture
def closed_loop(ros_domain, tmp_path):
    """Start closed loops (bridge + policy node + recorder) in this test's ROS domain; see qmlp_ros.testing."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    loops = ClosedLoop(tmp_path)
    try:
        yield loops
    finally:
        loops.close()
