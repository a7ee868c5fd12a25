"""`qmlp bag`: look into bags (ours and rosbag2's), repair killed recordings, analyse and compare runs.

  qmlp bag info BAG            topics, types, counts, duration, rates, run metadata
  qmlp bag recover BAG         rebuild a bag whose recorder was killed (SIGKILL, power loss)
  qmlp bag analyze BAG         returns, latencies, jitter, flags and swaps of a loop run
  qmlp bag compare A B         two runs side by side

BAG is a bag directory (metadata.yaml + .mcap or .db3 files: rosbag2's mcap or sqlite3 storage)
or a single .mcap or .db3 file. `recover` rebuilds MCAP files only.
"""

from __future__ import annotations

import argparse

from .common import print_json
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("bag", help="inspect, recover, analyze and compare bags", description=__doc__)
    bsub = p.add_subparsers(dest="bag_command", metavar="SUBCOMMAND")

    i = bsub.add_parser("info", help="topics, types, counts, duration, rates")
    i.add_argument("bag", help="bag directory, .mcap or .db3 file")
    i.add_argument("--json", action="store_true", help="print a JSON object")
    i.set_defaults(func=run_info)

    r = bsub.add_parser("recover", help="rebuild a bag whose recorder was killed")
    r.add_argument("bag", help="bag directory or .mcap file")
    r.add_argument("--out", help="write the recovered bag here instead of in place")
    r.add_argument("--force", action="store_true", help="rewrite even a complete bag")
    r.add_argument("--json", action="store_true", help="print a JSON object")
    r.set_defaults(func=run_recover)

    a = bsub.add_parser("analyze", help="per-episode returns, action stats, latency, jitter, flags, swaps")
    a.add_argument("bag", help="bag directory, .mcap or .db3 file")
    a.add_argument("--json", action="store_true", help="print a JSON object")
    a.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    a.set_defaults(func=run_analyze)

    c = bsub.add_parser("compare", help="two runs side by side")
    c.add_argument("a", help="first bag")
    c.add_argument("b", help="second bag")
    c.add_argument("--json", action="store_true", help="print a JSON object")
    c.set_defaults(func=run_compare)

    p.set_defaults(func=lambda args: p.print_help() or 2)


def _summary(path: str):
    from qmlp_ros.bag.reader import BagError, read_summary

    try:
        return read_summary(path)
    except BagError as e:
        raise CLIError(str(e)) from None


def run_info(args: argparse.Namespace) -> int:
    s = _summary(args.bag)
    if args.json:
        print_json(s.to_json())
        return 0
    print(f"bag:       {s.path}")
    print(f"files:     {', '.join(f.name for f in s.files)}  ({s.storage}; profile {s.profile or '-'}, "
          f"{s.library or '-'})")
    print(f"duration:  {s.duration_s:.3f} s   messages: {s.message_count}   chunks: {s.chunk_count}")
    if s.message_count:
        import datetime as dt

        start = dt.datetime.fromtimestamp(s.start_ns / 1e9, dt.UTC).isoformat(timespec="milliseconds")
        print(f"start:     {start}")
    width = max((len(t.name) for t in s.topics), default=5)
    twidth = max((len(t.type) for t in s.topics), default=4)
    print(f"{'topic':<{width}}  {'type':<{twidth}}  {'count':>9}  {'rate Hz':>9}  qos")
    for t in s.topics:
        rate = s.rate_hz(t)
        qos = "; ".join(sorted(set(_qos(q) for q in t.offered_qos_profiles))) or "-"
        print(f"{t.name:<{width}}  {t.type:<{twidth}}  {t.message_count:>9}  "
              f"{(f'{rate:.1f}' if rate else '-'):>9}  {qos}")
    run = s.metadata.get("qmlp_run")
    if run:
        print("run metadata:")
        for k, v in sorted(run[-1].items()):
            print(f"  {k}: {v if len(v) <= 100 else v[:97] + '...'}")
    return 0


def _qos(profile: dict) -> str:
    from qmlp_ros.bag.qos_yaml import describe

    return describe(profile)


def run_recover(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.reader import BagError
    from qmlp_ros.bag.recover import recover

    try:
        res = recover(args.bag, out=args.out, force=args.force)
    except BagError as e:
        raise CLIError(str(e)) from None
    if args.json:
        print_json(res.to_json())
        return 0
    if res.complete_before and not res.backup:
        print(f"{res.bag}: complete already ({res.messages} messages); nothing to recover (--force rewrites it)")
        return 0
    print(f"{res.bag}: recovered {res.messages} messages"
          + (f" (reading stopped at: {res.stopped_because})" if res.stopped_because else ""))
    for name, n in res.counts.items():
        print(f"  {name}  {n}")
    for b in res.backup:
        print(f"damaged original kept as {b}")
    if res.method == "in_place":
        print("finished in place: no room for a copy on its disk (the cut-off tail dropped, no .damaged backup)")
    return 0


def run_analyze(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.analysis import analyze, render
    from qmlp_ros.bag.reader import BagError

    try:
        a = analyze(args.bag)
    except BagError as e:
        raise CLIError(str(e)) from None
    written = []
    if args.plot:
        from qmlp_ros.bag.plots import write_plots

        try:
            written = write_plots(a, args.plot)
        except OSError as e:
            raise CLIError(f"cannot write plots into {args.plot}: {e}; choose a writable --plot DIR") from None
    if args.json:
        print_json(a.to_dict() | ({"plots": [str(p) for p in written]} if args.plot else {}))
        return 0
    print(render(a))
    if args.plot:
        print(f"plots:    {', '.join(str(p) for p in written) or 'none (nothing to plot)'}")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.analysis import analyze, compare, render_compare
    from qmlp_ros.bag.reader import BagError

    try:
        c = compare(analyze(args.a), analyze(args.b))
    except BagError as e:
        raise CLIError(str(e)) from None
    if args.json:
        print_json(c)
    else:
        print(render_compare(c))
    return 0
