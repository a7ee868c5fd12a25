"""`qmlp eval POLICY`: deterministic episodes of a policy file, optionally under the paper's noise.

Action noise:      a' = clip(a + clip(N(0, sigma), -0.5, 0.5), low, high)
Observation noise: s' = s + clip(N(0, sigma), -0.5, 0.5), on every observation the policy sees
Episode i is seeded SEED + i (the env and both noise streams), so a result is reproducible.

The loop's other perturbations, as `qmlp train` and `qmlp sim` take them (sim_bridge.params):
observation and action latency in steps (a number, or a range LO HI drawn per episode), drops,
mass/friction/gear ranges; `--training-perturbations` starts from the ones the policy's card
says it was trained under (the flags given change them). A policy with an observation history
is run with it.
"""

from __future__ import annotations

import argparse

from .common import print_json
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a policy file (optionally with action/observation noise)",
                       description=__doc__)
    p.add_argument("policy", metavar="POLICY", help="a .safetensors policy file (e.g. RUN_DIR/best.safetensors)")
    p.add_argument("--episodes", type=int, default=10, help="deterministic episodes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded SEED + i (default 0)")
    p.add_argument("--env", help="Gymnasium env id (default: the env on the policy's card)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                   help="std of the clipped Gaussian added to each action (paper: 0.05..0.25)")
    p.add_argument("--obs-noise", type=float, default=0.0, metavar="SIGMA",
                   help="std of the clipped Gaussian added to each observation (paper: 0.01..0.05)")
    p.add_argument("--json", action="store_true", help="print a JSON object with per-episode returns and lengths")
    from .train_cmd import add_perturbation_args

    g = p.add_argument_group("the loop's other perturbations (the bridge's settings, sim_bridge.params)")
    g.add_argument("--training-perturbations", action="store_true",
                   help="evaluate under the perturbations the policy's card says it was trained under")
    add_perturbation_args(g, skip=("action_noise", "obs_noise"))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from policies.policy_file import PolicyFileError, load_policy
    from sim_bridge.envs import EnvError
    from training.evaluate import evaluate_policy_file

    from .train_cmd import as_flags, perturbations_of

    if args.episodes < 1:
        raise CLIError(f"--episodes must be >= 1, got {args.episodes}")
    perturbations: dict = {}
    try:
        card = load_policy(args.policy).card
        env = args.env or card.env_id
        if args.training_perturbations:
            perturbations = dict(card.train_perturbations or {})
        perturbations |= {k: v for k, v in perturbations_of(args).items() if k not in ("action_noise", "obs_noise")}
        res = evaluate_policy_file(args.policy, env_id=env, episodes=args.episodes, seed=args.seed,
                                   action_noise=args.action_noise, obs_noise=args.obs_noise,
                                   perturbations=perturbations)
    except (PolicyFileError, EnvError) as e:
        raise CLIError(str(e)) from None
    except ValueError as e:  # a negative or non-finite noise sigma, a bad perturbation
        raise CLIError(as_flags(str(e)) + ("; pass a sigma >= 0" if "sigma" in str(e) else "")) from None
    if args.json:
        print_json({"policy": args.policy, "env": env, "seed": args.seed, "action_noise": args.action_noise,
                    "obs_noise": args.obs_noise, **({"perturbations": perturbations} if perturbations else {}),
                    "returns": res.returns.tolist(),
                    "lengths": [ep.length for ep in res.episodes], **res.to_dict()})
        return 0
    noise = [f"action noise {args.action_noise:g}"] * bool(args.action_noise) + \
        [f"obs noise {args.obs_noise:g}"] * bool(args.obs_noise) + \
        [f"{k} {' '.join(map(str, v)) if isinstance(v, list | tuple) else v}" for k, v in perturbations.items()]
    print(f"{args.policy} on {env}" + (f" ({', '.join(noise)})" if noise else "") + f", seed {args.seed}:")
    for ep in res.episodes:
        print(f"  episode {ep.episode:>3} (seed {ep.seed}): return {ep.ret:10.2f}  length {ep.length}")
    print(f"mean return {res.mean:.2f} +- {res.std:.2f} over {len(res.episodes)} episodes, "
          f"mean length {res.mean_length:.1f}")
    return 0

