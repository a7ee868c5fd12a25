"""`qmlp arch`: an actor's n_f and trainable parameters per part, before training it."""

from __future__ import annotations

import argparse

from policies.arch import ACTOR_KINDS, ActorSpec, parameter_counts
from policies.presets import PRESETS

from .common import env_dims, print_json
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("arch", help="n_f and parameter counts of an actor", description=__doc__)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--env", help="Gymnasium env id to take obs/act dims from (e.g. HalfCheetah-v5)")
    p.add_argument("--obs-dim", type=int, help="observation dimension N (instead of --env)")
    p.add_argument("--act-dim", type=int, help="action dimension (instead of --env)")
    p.add_argument("--actor", choices=ACTOR_KINDS, default="qmlp")
    p.add_argument("--algo", choices=("td3", "sac"), default="td3")
    p.add_argument("--hidden", type=int, help="n_h, units per hidden layer (default 256, or the preset's)")
    k = p.add_mutually_exclusive_group()
    k.add_argument("--kappa", type=float, help="n_f = int(kappa^2/2 N(N+1)) (default 1.0)")
    k.add_argument("--n-f", type=int, help="quadratic features, given directly")
    p.add_argument("--preset", choices=tuple(PRESETS), help="take n_h and kappa from the paper's Table V (paper) "
                   "or its ablation study (ablation: n_h 64, kappa 1.0, any env)")
    p.add_argument("--json", action="store_true", help="print a JSON object (keys n_f, parameters, parts, spec)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.env:
        obs_dim, act_dim, _, _ = env_dims(args.env)
    elif args.obs_dim and args.act_dim:
        obs_dim, act_dim = args.obs_dim, args.act_dim
    else:
        raise CLIError("give --env ENV_ID, or both --obs-dim and --act-dim")
    hidden, kappa = args.hidden, args.kappa
    if args.preset:
        if not args.env and args.preset == "paper":
            raise CLIError("--preset paper needs --env (the presets are per environment)")
        try:
            p_hidden, p_kappa, _ = PRESETS[args.preset](args.env or "", args.algo, args.actor)
        except ValueError as e:
            raise CLIError(str(e)) from None
        hidden = hidden or p_hidden
        kappa = kappa if kappa is not None else p_kappa
    try:
        spec = ActorSpec.build(args.actor, obs_dim, act_dim, hidden or 256, kappa=kappa, n_f=args.n_f, algo=args.algo)
    except ValueError as e:
        raise CLIError(str(e)) from None
    parts = parameter_counts(spec)
    total = sum(parts.values())
    if args.json:
        print_json({"n_f": spec.n_f, "parameters": total, "parts": parts, "spec": spec.to_dict()})
        return 0
    print(f"{spec.kind} actor for {spec.algo.upper()}: N={obs_dim}, actions={act_dim}, n_h={spec.hidden}, n_f={spec.n_f}"
          + (f" (kappa {spec.kappa})" if spec.kappa is not None else ""))
    width = max(len(k) for k in parts)
    for name, n in parts.items():
        print(f"  {name:<{width}}  {n:>9,}")
    print(f"  {'total':<{width}}  {total:>9,}")
    return 0
