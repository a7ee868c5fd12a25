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


PARENT_PID_VAR = "QMLP_PARENT_PID"
"""set by `qmlp sim`'s launcher in each part's environment: the PID the part must not outlive"""
PARENT_POLL_S = 0.5


def exit_with_parent() -> None:
    """Send this process SIGTERM once the process named by QMLP_PARENT_PID is no longer its parent.

    A part started by `qmlp sim` (bridge, policy node, recorder) runs in a session of its own, so
    nothing else stops it if the launcher dies without its cleanup (SIGKILL, a crash). SIGTERM
    takes the part's usual orderly way out: the bridge and the policy node publish their last
    status, the recorder finishes its bag. Polls os.getppid() every PARENT_POLL_S from a daemon
    thread; does nothing when the variable is unset (a part started by hand).
    """
    import signal
    import threading
    import time

    want = os.environ.get(PARENT_PID_VAR)
    if not want:
        return

    def watch() -> None:
        while os.getppid() == int(want):
            time.sleep(PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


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
