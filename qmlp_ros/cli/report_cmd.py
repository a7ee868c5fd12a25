"""`qmlp report RUN_DIRS...`: the paper's Table I (top return) and Table II (sample efficiency) as
Markdown, and learning curves (seed mean +- std, smoothed over k points) as PNG.

Runs are grouped by (env, algo, actor) from each run's config.json; every actor is compared
with the MLP runs of its env and algo. RUN_DIRS may be run directories or folders of them
(a sweep's output). Definitions, edge cases included, in training/metrics.py.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("report", help="Tables I and II and learning curves of training runs", description=__doc__)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories, or folders holding them")
    p.add_argument("--out", metavar="DIR", help="write report.md and the curve PNGs here (default: print only)")
    p.add_argument("--smooth", type=int, default=8, metavar="K",
                   help="plot curves averaged over K consecutive evaluations (paper: 8 main, 12 ablations)")
    p.add_argument("--table-smooth", type=int, default=1, metavar="K",
                   help="compute the tables on curves smoothed over K points (default 1: the raw seed-mean curve)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from training.report import build_report, plot_curves, to_markdown
    from training.runs import RunDirError, find_runs

    for flag, k in (("--smooth", args.smooth), ("--table-smooth", args.table_smooth)):
        if k < 1:
            raise CLIError(f"{flag} must be >= 1 (1: no smoothing), got {k}")
    try:
        rep = build_report(find_runs(args.run_dirs), table_smooth=args.table_smooth)
    except (RunDirError, ValueError) as e:
        raise CLIError(str(e)) from None
    if args.out:
        out = Path(args.out)
        rep.plots = plot_curves(rep.curves, out, args.smooth)
        md = to_markdown(rep, table_smooth=args.table_smooth)
        (out / "report.md").write_text(md)
        print(md)
        print(f"wrote {out / 'report.md'} and {len(rep.plots)} plot(s) in {out}")
    else:
        print(to_markdown(rep, table_smooth=args.table_smooth))
    return 0
