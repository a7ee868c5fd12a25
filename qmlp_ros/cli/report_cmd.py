"""`qmlp report RUN_DIRS...`: the paper's Table I (top return) and Table II (sample efficiency) as
Markdown, and learning curves (seed mean +- std, smoothed over k points) as PNG.

Runs are grouped by (env, algo, actor) from each run's config.json; every actor is compared
with the MLP runs of its env and algo. RUN_DIRS may be run directories or folders of them
(a sweep's output), as paths or as storage URIs (a Ray sweep's --storage: s3://bucket/prefix,
file://...). Definitions, edge cases included, in training/metrics.py.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("report", help="Tables I and II and learning curves of training runs", description=__doc__)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories, or folders holding them; paths or storage URIs")
    p.add_argument("--out", metavar="DIR", help="write report.md and the curve PNGs here (default: print only)")
    p.add_argument("--smooth", type=int, default=8, metavar="K",
                   help="plot curves averaged over K consecutive evaluations (paper: 8 main, 12 ablations)")
    p.add_argument("--table-smooth", type=int, default=1, metavar="K",
                   help="compute the tables on curves smoothed over K points (default 1: the raw seed-mean curve)")
    p.add_argument("--evaluation", choices=("nominal", "perturbed"), default="nominal",
                   help="which evaluation to tabulate and plot: nominal, or perturbed (under the training "
                        "perturbations of runs trained with them: progress.csv's perturbed_* columns)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from training.report import build_report, plot_curves, to_markdown
    from training.runs import RunDirError, find_runs

    for flag, k in (("--smooth", args.smooth), ("--table-smooth", args.table_smooth)):
        if k < 1:
            raise CLIError(f"{flag} must be >= 1 (1: no smoothing), got {k}")
    args.run_dirs = [fetched(d) if "://" in d else d for d in args.run_dirs]
    try:
        rep = build_report(find_runs(args.run_dirs), table_smooth=args.table_smooth, evaluation=args.evaluation)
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


def fetched(uri: str) -> str:
    """A storage URI (s3://..., a sweep's --storage): its runs' config.json and progress.csv copied to a temp
    folder of this machine, removed at exit; that folder."""
    import atexit
    import shutil
    import tempfile

    try:
        from training.storage import Storage, fetch_runs
    except ImportError:
        raise CLIError(f"{uri}: reading a storage URI needs pyarrow: pip install 'qmlp-ros[ray]'") from None
    into = Path(tempfile.mkdtemp(prefix="qmlp-report-"))
    atexit.register(shutil.rmtree, into, True)
    try:
        return str(fetch_runs(Storage(uri), into))
    except ImportError:
        raise CLIError(f"{uri}: reading a storage URI needs pyarrow: pip install 'qmlp-ros[ray]'") from None
    except (ValueError, OSError) as e:
        raise CLIError(f"{uri}: {e}") from None
