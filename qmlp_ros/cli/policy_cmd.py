"""`qmlp policy info FILE`: print a policy file's card after checking the file."""

from __future__ import annotations

import argparse

from policies.policy_file import PolicyFileError, load_policy

from .common import print_json
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("policy", help="inspect policy files", description=__doc__)
    psub = p.add_subparsers(dest="policy_command", metavar="ACTION", required=True)
    info = psub.add_parser("info", help="print a policy file's card")
    info.add_argument("file", help="a .safetensors policy file")
    info.add_argument("--json", action="store_true", help="print the card as JSON")
    info.set_defaults(func=run_info)


def run_info(args: argparse.Namespace) -> int:
    try:
        pol = load_policy(args.file)
    except PolicyFileError as e:
        raise CLIError(str(e)) from None
    c = pol.card
    if args.json:
        import json

        d = json.loads(c.to_json())
        d["weights_sha256"] = pol.sha256
        d["path"] = pol.path
        print_json(d)
        return 0
    from policies.arch import total_parameters

    s = c.spec
    rows = [
        ("file", pol.path),
        ("env", c.env_id),
        ("actor", f"{s.kind} ({s.algo.upper()}), n_h {s.hidden}, n_f {s.n_f}"
         + (f", kappa {s.kappa}" if s.kappa is not None else "") + f", init {c.init}"),
        ("parameters", f"{total_parameters(s):,}"),
        ("dims", f"obs {s.obs_dim}, act {s.act_dim}"),
        ("action bounds", f"[{min(c.action_low):g}, {max(c.action_high):g}]"
         + ("" if len(set(c.action_low)) == 1 and len(set(c.action_high)) == 1 else " (per-dim, see --json)")),
        ("training", f"{c.train_steps:,} steps, seed {c.seed}"),
        ("eval return", "-" if c.eval_return is None else f"{c.eval_return:.1f}"),
        ("versions", ", ".join(f"{k} {v}" for k, v in sorted(c.versions.items()))),
        ("created", c.created),
        ("sha256", pol.sha256),
    ]
    if c.notes:
        rows.append(("notes", c.notes))
    for k, v in rows:
        print(f"{k:>13}: {v}")
    return 0
