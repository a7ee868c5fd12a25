"""`qmlp record`: record the loop's topics to a rosbag2-compatible bag (MCAP) until Ctrl-C.

Default: every topic of the interface contract (sim_bridge/topics.py) into
bags/<time>-record/. SIGINT or SIGTERM finish the bag; after a SIGKILL, `qmlp bag recover`.
Standard ROS arguments go after --ros-args (e.g. `--ros-args -r __node:=rec2`).

Exit status: 0 when stopped by SIGINT/SIGTERM or --duration; 2 for bad arguments; 3 when the
file system refused a write (no space, quota, file-size limit, I/O error: the bag is
recoverable with `qmlp bag recover`); 4 when free space fell below --min-free-mb (the bag is
finished) or was below it at start (nothing recorded). Its last line then says why.
"""

from __future__ import annotations

import argparse
import time

from .common import add_ros_args
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("record", help="record topics to a rosbag2-compatible MCAP bag", description=__doc__)
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="topics to record (default: all of the project's)")
    p.add_argument("--out", help="bag directory to create (default bags/<time>-record/)")
    p.add_argument("--meta", action="append", metavar="KEY=VALUE",
                   help="run metadata stored in the bag (repeatable), e.g. --meta env=HalfCheetah-v5")
    p.add_argument("--depth", type=int, default=None, help="subscription queue depth per topic (default 10000)")
    p.add_argument("--flush-period", type=float, default=None,
                   help="seconds between chunk flushes, the most a SIGKILL loses (default 0.5)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (default: at Ctrl-C)")
    p.add_argument("--min-free-mb", type=float, default=None,
                   help="stop cleanly, with a finished bag and exit status 4, when the bag's file system has less free "
                        "space than this (MB; 0: no check; default 100)")
    add_ros_args(p)
    p.set_defaults(func=run)


def parse_meta(pairs: list[str]) -> tuple[tuple[str, str], ...]:
    out = []
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CLIError(f"--meta expects KEY=VALUE, got {pair!r}")
        out.append((key, value))
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.schema import SchemaError
    from qmlp_ros.bag.writer import BagExistsError
    from qmlp_ros.recorder import (
        DEFAULT_DEPTH,
        DEFAULT_MIN_FREE_MB,
        FLUSH_PERIOD_S,
        RecordConfig,
        RecordingStopped,
        record,
    )
    from sim_bridge.ros_process import RosArgsError

    depth = DEFAULT_DEPTH if args.depth is None else args.depth
    flush = FLUSH_PERIOD_S if args.flush_period is None else args.flush_period
    if depth < 1:
        raise CLIError(f"--depth must be >= 1, got {depth}")
    if not 0 < flush <= 60:
        raise CLIError(f"--flush-period must be in (0, 60] seconds, got {flush}")
    min_free = DEFAULT_MIN_FREE_MB if args.min_free_mb is None else args.min_free_mb
    if not min_free >= 0:
        raise CLIError(f"--min-free-mb must be >= 0, got {min_free}")
    for t in args.topics or []:
        if not t.startswith("/"):
            raise CLIError(f"topic names must be absolute, got {t!r} (did you mean /{t}?)")
    cfg = RecordConfig(out=args.out or time.strftime("bags/%Y%m%d-%H%M%S-record"), topics=tuple(args.topics or ()),
                       meta=parse_meta(args.meta or []), depth=depth, flush_period=flush, duration=args.duration,
                       min_free_mb=min_free)
    try:
        record(cfg, args.ros_args, out=lambda s: print(s, flush=True))
    except (BagExistsError, SchemaError, RosArgsError) as e:
        raise CLIError(str(e)) from None
    except RecordingStopped as e:  # an expected end (full disk, low space): one line, its own status
        print(f"qmlp record: {e}", flush=True)
        return e.exit_status
    return 0
