"""`offered_qos_profiles`: the QoS each publisher of a topic offered, as rosbag2 serializes it.

rosbag2 stores, per topic, a YAML list with one map per publisher. Metadata version 8 (the
form this project writes, like the rosbag2 sample) keeps it as one YAML *string*, with the
policies as rmw enum integers:

```yaml
- history: 3          # rmw_qos_history_policy_t (3 = unknown: DDS does not tell a reader the
  depth: 0            #   writer's history, so rosbag2 records 3/0 for discovered publishers)
  reliability: 1      # 1 reliable, 2 best effort
  durability: 2       # 1 transient local, 2 volatile
  deadline: {sec: 9223372036, nsec: 854775807}   # infinite
  lifespan: {sec: 9223372036, nsec: 854775807}
  liveliness: 1       # automatic
  liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}
  avoid_ros_namespace_conventions: false
```

Jazzy reads this form (its reader detects integer policies); version 9 would use names
(`keep_last`, `reliable`) and, in metadata.yaml, a YAML list rather than a string.
`parse()` reads both.
"""

from __future__ import annotations

from typing import Any

import yaml

INFINITE_NS = 9_223_372_036_854_775_807
_NAMES = {
    "history": {"system_default": 0, "keep_last": 1, "keep_all": 2, "unknown": 3},
    "reliability": {"system_default": 0, "reliable": 1, "best_effort": 2, "unknown": 3, "best_available": 4},
    "durability": {"system_default": 0, "transient_local": 1, "volatile": 2, "unknown": 3, "best_available": 4},
    "liveliness": {"system_default": 0, "automatic": 1, "manual_by_node": 2, "manual_by_topic": 3, "unknown": 4,
                   "best_available": 5},
}


def _duration(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def profile_dict(qos) -> dict[str, Any]:
    """One rclpy QoSProfile as rosbag2's version-8 map (integer policies)."""
    return {
        "history": int(qos.history),
        "depth": int(qos.depth),
        "reliability": int(qos.reliability),
        "durability": int(qos.durability),
        "deadline": _duration(qos.deadline.nanoseconds),
        "lifespan": _duration(qos.lifespan.nanoseconds),
        "liveliness": int(qos.liveliness),
        "liveliness_lease_duration": _duration(qos.liveliness_lease_duration.nanoseconds),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def dump(profiles: list[dict[str, Any]]) -> str:
    """The YAML string of a list of profile maps, block style like rosbag2's (no trailing newline)."""
    if not profiles:
        return ""
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).rstrip("\n")


def parse(value: str | list | None) -> list[dict[str, Any]]:
    """Profiles from a version 4-8 string or a version-9 list; policies as integers."""
    if value is None or value == "":
        return []
    profiles = yaml.safe_load(value) if isinstance(value, str) else value
    if not isinstance(profiles, list):
        raise ValueError(f"offered_qos_profiles should be a YAML list of QoS maps, received {type(profiles).__name__}")
    out = []
    for p in profiles:
        p = dict(p)
        for key, names in _NAMES.items():
            if isinstance(p.get(key), str):
                p[key] = names.get(p[key].lower(), names["unknown"])
        out.append(p)
    return out


def describe(profile: dict[str, Any]) -> str:
    """'reliable, transient_local' style one-line summary of a profile map."""
    rel = {v: k for k, v in _NAMES["reliability"].items()}.get(profile.get("reliability", -1), "?")
    dur = {v: k for k, v in _NAMES["durability"].items()}.get(profile.get("durability", -1), "?")
    return f"{rel}, {dur}"
