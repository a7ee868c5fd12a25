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
    info.add_argument("--layout", action="store_true",
                      help="also list the observation layout element by element (source, clip) and the action's joints")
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
        layout, where, problem = _layout(c)
        d["layout"] = layout.to_dict() if layout else None
        d["layout_source"] = where  # "card", "env id" (a file from before layouts) or None
        d["layout_problem"] = problem
        d["obs_history"] = c.obs_history
        print_json(d)
        return 0
    import json

    from policies.arch import total_parameters

    s = c.spec
    rows = [
        ("file", pol.path),
        ("env", c.env_id + (f" with {json.dumps(c.env_kwargs, sort_keys=True)}" if c.env_kwargs else "")),
        ("actor", f"{s.kind} ({s.algo.upper()}), n_h {s.hidden}, n_f {s.n_f}"
         + (f", kappa {s.kappa}" if s.kappa is not None else "") + f", init {c.init}"),
        ("parameters", f"{total_parameters(s):,}"),
        ("dims", f"obs {s.obs_dim}, act {s.act_dim}"),
        ("action bounds", f"[{min(c.action_low):g}, {max(c.action_high):g}]"
         + ("" if len(set(c.action_low)) == 1 and len(set(c.action_high)) == 1 else " (per-dim, see --json)")),
        ("training", f"{c.train_steps:,} steps, seed {c.seed}"),
        ("trained under", _perturbations(c.train_perturbations)),
        ("obs history", f"{c.obs_history}: the last {c.obs_history} observations and {c.obs_history - 1} "
                        f"action{'s' if c.obs_history > 2 else ''} "
                        f"({s.input_dim} inputs)" if c.obs_history > 1 else "1 (the observation alone)"),
        ("eval return", "-" if c.eval_return is None else f"{c.eval_return:.1f}"),
        ("versions", ", ".join(f"{k} {v}" for k, v in sorted(c.versions.items()))),
        ("created", c.created),
        ("sha256", pol.sha256),
    ]
    if c.notes:
        rows.append(("notes", c.notes))
    layout, where, problem = _layout(c)
    rows.append(("layout", f"{layout.summary()} (from the {where})" if layout else f"none: {problem}"))
    for k, v in rows:
        print(f"{k:>13}: {v}")
    if args.layout and layout:
        print(f"\nobservation ({layout.obs_dim}):")
        for i, t in enumerate(layout.observation):
            print(f"  {i:>3}  {t.source}" + (f"  clip [{t.clip[0]:g}, {t.clip[1]:g}]" if t.clip else ""))
        print(f"action ({layout.act_dim}, effort = action x gear):")
        for i, a in enumerate(layout.action):
            print(f"  {i:>3}  {a.joint}  gear {a.gear:g}")
    return 0


def _perturbations(p: dict | None) -> str:
    """A card's train_perturbations in one line: 'none', 'not recorded', or name value pairs."""
    if p is None:
        return "not recorded (a file from before training had perturbations: none)"
    if not p:
        return "no perturbations (nominal env)"

    def show(v) -> str:
        return f"{v[0]:g}-{v[1]:g}" if isinstance(v, list) else f"{v:g}"
    return ", ".join(f"{k} {show(v)}" for k, v in p.items())


def _layout(card):
    """(layout, 'card' | 'env id', None) or (None, None, why there is none)."""
    from policies.layout import LayoutError
    from sim_bridge.envs import EnvError
    from sim_bridge.layouts import policy_layout

    try:
        layout, where = policy_layout(card)
    except (LayoutError, EnvError) as e:
        return None, None, str(e)
    return layout, where, None
