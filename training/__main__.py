"""`python -m training CONFIG --out DIR`: one training run from a config file (the entry point a sweep runs).

CONFIG is a JSON object of TrainConfig fields (a run directory's config.json is one; fields
left out take their defaults); DIR is the run directory. A DIR that holds a checkpoint is
resumed, with CONFIG's `steps` as the budget. The output is `qmlp train`'s: a line per
evaluation, then a `done:` line. Exit status 0 when done, 2 for a config or env that cannot
be trained.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config", metavar="CONFIG", help="JSON file of TrainConfig fields")
    ap.add_argument("--out", metavar="DIR", required=True, help="the run directory (resumed if it holds a checkpoint)")
    args = ap.parse_args(argv)

    from .config import TrainConfig

    try:  # the config first: a bad one is refused before torch and the env are imported
        values = json.loads(Path(args.config).read_text())
        if not isinstance(values, dict):
            raise ValueError(f"expected a JSON object of TrainConfig fields, got {type(values).__name__}")
        cfg = TrainConfig(**values).resolved().check()
    except (OSError, TypeError, ValueError) as e:
        return error(args.config, e)
    from sim_bridge.envs import EnvError

    from .trainer import done_line, train

    try:
        result = train(cfg, args.out)
    except EnvError as e:
        return error(args.config, e)
    print(done_line(result))
    return 0


def error(config: str, e: Exception) -> int:
    print(f"python -m training: error: {config}: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
