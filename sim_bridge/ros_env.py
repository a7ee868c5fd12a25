"""Environment for every ROS process the project starts: DDS discovery stays on this machine."""

from __future__ import annotations

import os


def ensure_local_discovery(env: dict | None = None) -> dict:
    """Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless the user set it; in `env` or os.environ."""
    target = os.environ if env is None else env
    target.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return target


def child_env(domain_id: int | None = None, **extra: str) -> dict:
    """os.environ for a child process: local discovery, and ROS_DOMAIN_ID if given."""
    env = ensure_local_discovery(dict(os.environ))
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    env.update(extra)
    return env


def stop_on_signals(node) -> None:
    """Make SIGINT and SIGTERM set `node.stop_requested`, for a node whose loop checks that flag.

    Used with `rclpy.init(signal_handler_options=SignalHandlerOptions.NO)`: the loop stops
    between two steps and can still publish its last status, where rclpy's own handlers would
    shut the context down under it.
    """
    import signal

    def stop(signum, frame):
        node.stop_requested = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
