"""The policy on ROS 2, recording, bag analysis, the launcher and the `qmlp` command line.

Uses `policies`, `sim_bridge` and `training`; nothing imports it.
"""
