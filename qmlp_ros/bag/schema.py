"""MCAP `ros2msg` schemas and RIHS01 type hashes, from the .msg and .json files installed.

The schema text is what rosbag2 writes: the type's own .msg file, then each message type it
uses (recursively, each once, sorted per level) as a line of 80 `=`, a line
`MSG: pkg/Type` and that type's .msg text. `mcap_ros2` and Foxglove decode CDR with it.

Definitions are looked up under `<prefix>/share/<pkg>/msg/` for each prefix of
AMENT_PREFIX_PATH, then this interpreter's prefix (where the ROS 2 wheels install them).
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

SEPARATOR = "=" * 80
PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})
_TYPE_RE = re.compile(r"^(?P<pkg>[A-Za-z][A-Za-z0-9_]*)/(?:(?P<ns>msg|srv|action)/)?(?P<name>[A-Za-z][A-Za-z0-9_]*)$")


class SchemaError(LookupError):
    """A message type's definition could not be found or read."""


def split_type(type_name: str) -> tuple[str, str, str]:
    """'sensor_msgs/msg/JointState' or 'sensor_msgs/JointState' -> ('sensor_msgs', 'msg', 'JointState')."""
    m = _TYPE_RE.match(type_name)
    if not m:
        raise SchemaError(f"message type {type_name!r} is not of the form pkg/msg/Type or pkg/Type")
    return m["pkg"], m["ns"] or "msg", m["name"]


def share_dirs() -> list[Path]:
    """Where installed interface files are looked for, in order."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in prefixes]


def _interface_file(type_name: str, suffix: str) -> Path:
    pkg, ns, name = split_type(type_name)
    for share in share_dirs():
        path = share / pkg / ns / f"{name}{suffix}"
        if path.is_file():
            return path
    looked = ", ".join(str(s / pkg / ns) for s in share_dirs())
    raise SchemaError(f"no {name}{suffix} for {type_name} (looked in {looked}); "
                      f"install the package that defines it, or add its prefix to AMENT_PREFIX_PATH")


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types used in a .msg text, as 'pkg/Type', sorted, each once."""
    deps = set()
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0]
        if "=" in field_type:  # a constant without spaces, e.g. "int32 X=1" keeps the type whole
            field_type = field_type.split("=", 1)[0]
        base = re.split(r"[\[<]", field_type, maxsplit=1)[0]  # float64[3], string<=10, Foo[<=5]
        if base in PRIMITIVES:
            continue
        deps.add(base if "/" in base else f"{package}/{base}")
    return sorted(deps)


@functools.cache
def _msg_text(type_name: str) -> str:
    return _interface_file(type_name, ".msg").read_text()


@functools.cache
def ros2msg_schema(type_name: str) -> str:
    """The full `ros2msg` schema text of a message type, dependencies included."""
    seen: set[str] = set()

    def expand(name: str) -> str:
        text = _msg_text(name)
        out = text
        for dep in msg_dependencies(text, split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += f"\n{SEPARATOR}\nMSG: {dep}\n" + expand(dep)
        return out

    return expand(type_name)


@functools.cache
def type_hash(type_name: str) -> str:
    """The type's RIHS01 hash as rosidl generated it (share/<pkg>/msg/<Type>.json), or '' if absent."""
    try:
        path = _interface_file(type_name, ".json")
    except SchemaError:
        return ""
    pkg, ns, name = split_type(type_name)
    full = f"{pkg}/{ns}/{name}"
    for entry in json.loads(path.read_text()).get("type_hashes", []):
        if entry.get("type_name") == full:
            return entry.get("hash_string", "")
    return ""


def message_class(type_name: str):
    """The Python message class of 'pkg/msg/Type' (import `pkg.msg`, attribute `Type`)."""
    import importlib

    pkg, ns, name = split_type(type_name)
    try:
        return getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError) as e:
        raise SchemaError(f"cannot import the Python class of {type_name} ({e}); "
                          f"install its interface package in this environment") from None
