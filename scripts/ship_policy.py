"""Copy a finished run's best actor into policies/shipped/, with its progress.csv and command.

    .venv/bin/python scripts/ship_policy.py runs/HalfCheetah-v5-td3-qmlp-s0
    .venv/bin/python scripts/ship_policy.py runs/Hopper-v5-sac-qmlp-s1 --seeds 0-2   # trained seed-batched

writes policies/shipped/<env>-<algo>-<actor>.safetensors (+ .progress.csv, .command) and
prints the 10-episode seed-0 evaluation of the shipped file (the number issue 8 asks for).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from policies.policy_file import load_policy  # noqa: E402
from training.evaluate import evaluate  # noqa: E402

PRESET_FLAGS = ("env", "algo", "actor", "steps", "seed")


def main(run_dir: str, seeds: str | None = None) -> int:
    """`seeds`: the run was one seed of `qmlp train --seeds SEEDS` (its command is then that one)."""
    run = Path(run_dir)
    cfg = json.loads((run / "config.json").read_text())
    name = f"{cfg['env']}-{cfg['algo']}-{cfg['actor']}"
    dest = ROOT / "policies" / "shipped"
    dest.mkdir(parents=True, exist_ok=True)
    pol = load_policy(run / "best.safetensors")
    shutil.copyfile(run / "best.safetensors", dest / f"{name}.safetensors")
    shutil.copyfile(run / "progress.csv", dest / f"{name}.progress.csv")
    flags = " ".join(f"--{k} {cfg[k]}" for k in PRESET_FLAGS if not (seeds and k == "seed"))
    if seeds:
        pattern = run.name.removesuffix(f"-s{cfg['seed']}") + "-s{seed}"
        cmd = f"./qmlp train {flags} --seeds {seeds} --preset paper --out \"runs/{pattern}\"   # seed {cfg['seed']}\n"
    else:
        cmd = f"./qmlp train {flags} --preset paper --out runs/{run.name}\n"
    (dest / f"{name}.command").write_text(cmd)
    res = evaluate(pol.numpy_actor(), cfg["env"], episodes=10, seed=0)
    print(f"{name}: best eval {pol.card.eval_return:.1f} at step {pol.card.train_steps}; "
          f"qmlp eval (10 episodes, seed 0): {res.mean:.1f} +- {res.std:.1f}")
    return 0


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--seeds", help="the run was one seed of `qmlp train --seeds SEEDS`")
    a = ap.parse_args()
    sys.exit(main(a.run_dir, a.seeds))
