"""Copy a finished run's best actor into policies/shipped/, with its progress.csv and command.

    .venv/bin/python scripts/ship_policy.py runs/HalfCheetah-v5-td3-qmlp-s0
    .venv/bin/python scripts/ship_policy.py runs/Hopper-v5-sac-qmlp-s1 --seeds 0-2   # trained seed-batched
    .venv/bin/python scripts/ship_policy.py runs/robust/HalfCheetah-v5-td3-qmlp-s0 --seeds 0 --out runs/robust

writes policies/shipped/<env>-<algo>-<actor>.safetensors (+ .progress.csv, .command), with
`-robust` before the suffix for a run trained under perturbations (its .command then gives them
and its observation history), and prints the 10-episode seed-0 evaluation of the shipped file
(the number issue 8 asks for). `--out`: the run's --out as it was given (seed-batched runs);
`--dest DIR`: write into DIR instead of policies/shipped/ (candidates not shipped, e.g.
results/robustness/candidates/, which scripts/robustness_report.py measures beside the shipped).
"""

from __future__ import annotations

import json
import shlex
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from policies.policy_file import load_policy  # noqa: E402
from training.evaluate import evaluate  # noqa: E402

PRESET_FLAGS = ("env", "algo", "actor", "steps", "seed")


def perturbation_flags(cfg: dict) -> str:
    """The `qmlp train` flags of a config's obs_history, privileged critic, perturbations and perturbation ramp
    ('' for a nominal run), each written as `qmlp sweep` writes a setting (qmlp_ros.cli.sweep_cmd.setting_flags)."""
    from qmlp_ros.cli.sweep_cmd import setting_flags

    given = {"obs_history": cfg.get("obs_history", 1) != 1, "privileged_critic": bool(cfg.get("privileged_critic")),
             "perturbations": bool(cfg.get("perturbations")), "perturbation_ramp": bool(cfg.get("perturbation_ramp"))}
    return shlex.join(f for k, on in given.items() if on for f in setting_flags(k, cfg[k]))


def main(run_dir: str, seeds: str | None = None, out: str | None = None, dest_dir: str | None = None) -> int:
    """`seeds`: the run was one seed of `qmlp train --seeds SEEDS` (its command is then that one)."""
    run = Path(run_dir)
    cfg = json.loads((run / "config.json").read_text())
    name = f"{cfg['env']}-{cfg['algo']}-{cfg['actor']}" + ("-robust" if cfg.get("perturbations") else "")
    dest = Path(dest_dir) if dest_dir else ROOT / "policies" / "shipped"
    dest.mkdir(parents=True, exist_ok=True)
    pol = load_policy(run / "best.safetensors")
    shutil.copyfile(run / "best.safetensors", dest / f"{name}.safetensors")
    shutil.copyfile(run / "progress.csv", dest / f"{name}.progress.csv")
    flags = " ".join(f"--{k} {cfg[k]}" for k in PRESET_FLAGS if not (seeds and k == "seed"))
    flags += (" " + perturbation_flags(cfg)) if perturbation_flags(cfg) else ""
    if seeds:
        pattern = run.name.removesuffix(f"-s{cfg['seed']}") + "-s{seed}"
        where = out or f"\"runs/{pattern}\""
        cmd = f"./qmlp train {flags} --seeds {seeds} --preset paper --out {where}   # seed {cfg['seed']}\n"
    else:
        cmd = f"./qmlp train {flags} --preset paper --out {out or 'runs/' + run.name}\n"
    (dest / f"{name}.command").write_text(cmd)
    res = evaluate(pol.policy(), cfg["env"], episodes=10, seed=0)
    print(f"{name}: best eval {pol.card.eval_return:.1f} at step {pol.card.train_steps}; "
          f"qmlp eval (10 episodes, seed 0): {res.mean:.1f} +- {res.std:.1f}")
    return 0


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--seeds", help="the run was one seed of `qmlp train --seeds SEEDS`")
    ap.add_argument("--out", help="the run's --out as it was given (default: runs/<its directory name>)")
    ap.add_argument("--dest", help="write into this directory instead of policies/shipped/")
    a = ap.parse_args()
    sys.exit(main(a.run_dir, a.seeds, a.out, a.dest))
