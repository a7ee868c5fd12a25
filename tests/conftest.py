"""Shared fixtures. Every process a test starts gets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST."""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
