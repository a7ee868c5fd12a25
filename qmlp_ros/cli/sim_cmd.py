"""`qmlp sim`: run a trained actor in the closed MuJoCo loop on ROS 2 and record it (the main job).

Exit status: 0 when the bridge completed its episodes and no part failed; 1 when a part
failed (each failure is printed as `FAILED: ...`). A policy node or recorder that dies
ends the run at once, unless --keep-going: then it is reported (`FAULT: ...`, and under
"faults" with --json), the bridge finishes its episodes on its watchdog's safe action, and
the exit status is 0 if it completes them.
"""

from __future__ import annotations

import argparse
import os
import sys

from .common import print_json
from .dataclass_args import DefaultsHelpFormatter
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("sim", help="closed-loop run: bridge + policy node + recorder", description=__doc__,
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("--env", default="HalfCheetah-v5", help="Gymnasium env id")
    p.add_argument("--policy", help="policy file (default: the shipped policy for --env)")
    p.add_argument("--episodes", type=int, default=3, help="episodes to run")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: each step waits for its action (deterministic); realtime: wall-clock schedule")
    p.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    p.add_argument("--max-episode-steps", type=int, default=0, help="time limit per episode (0: the env's own)")
    p.add_argument("--rate-factor", type=float, default=1.0, help="realtime: period = env dt x this")
    p.add_argument("--watchdog-timeout", type=float, default=1.0, help="seconds without a valid action before the "
                   "safe action is applied")
    g = p.add_argument_group("perturbations (sim-to-real)")
    g.add_argument("--action-noise", type=float, default=0.0, help="sigma: a + clip(N(0, sigma), -0.5, 0.5)")
    g.add_argument("--obs-noise", type=float, default=0.0, help="sigma: s + clip(N(0, sigma), -0.5, 0.5)")
    g.add_argument("--obs-latency-steps", type=int, default=0, help="the policy sees the observation k steps old")
    g.add_argument("--action-latency-steps", type=int, default=0, help="an action is applied k steps late")
    g.add_argument("--drop-prob", type=float, default=0.0, help="probability that a loop message is lost")
    g.add_argument("--period-jitter", type=float, default=0.0, help="realtime: std of the period, fraction of it")
    for name in ("mass", "friction", "gear"):
        g.add_argument(f"--{name}-scale", type=float, nargs=2, metavar=("LO", "HI"),
                       help=f"per-episode {name} scale drawn uniformly from [LO, HI] at reset")
    g.add_argument("--perturb-seed", type=int, help="seed of the perturbation streams (default: --seed)")
    p.add_argument("--bag", help="bag directory (default bags/<time>-<env>-<policy>/)")
    p.add_argument("--no-record", action="store_true", help="run without the recorder")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds before the run counts as failed")
    p.add_argument("--json", action="store_true", help="print the result as JSON (per-episode returns and lengths)")
    p.add_argument("--keep-going", action="store_true",
                   help="if the policy node or the recorder dies, report the fault and let the bridge finish its "
                        "episodes (the watchdog's safe action stands in for a dead policy node; the bag marks those "
                        "steps with FLAG_WATCHDOG) instead of stopping the run and exiting 1")
    p.set_defaults(func=run)


def perturbations_of(args: argparse.Namespace) -> dict:
    out = {}
    for k in ("action_noise", "obs_noise", "drop_prob", "period_jitter"):
        v = getattr(args, k)
        if v < 0:
            raise CLIError(f"--{k.replace('_', '-')} must be >= 0, got {v}")
        if v:
            out[k] = float(v)
    for k in ("obs_latency_steps", "action_latency_steps"):
        v = getattr(args, k)
        if v < 0:
            raise CLIError(f"--{k.replace('_', '-')} must be >= 0, got {v}")
        if v:
            out[k] = int(v)
    for k in ("mass_scale", "friction_scale", "gear_scale"):
        v = getattr(args, k)
        if v:
            lo, hi = v
            if not 0 < lo <= hi:
                raise CLIError(f"--{k.replace('_', '-')} needs 0 < LO <= HI, got {lo} {hi}")
            out[k] = [float(lo), float(hi)]
    if args.perturb_seed is not None:
        out["perturb_seed"] = int(args.perturb_seed)
    if args.drop_prob > 1:
        raise CLIError(f"--drop-prob must be in [0, 1], got {args.drop_prob}")
    return out


def run(args: argparse.Namespace) -> int:
    from policies.policy_file import PolicyFileError, load_policy
    from policies.shipped import default_policy
    from qmlp_ros.launcher import SimConfig, default_bag_dir, run_sim
    from sim_bridge.envs import EnvError, env_info

    if args.episodes < 1:
        raise CLIError(f"--episodes must be >= 1, got {args.episodes}")
    try:
        info = env_info(args.env)
        policy = args.policy or str(default_policy(args.env))
        pol = load_policy(policy, obs_dim=info.obs_dim, act_dim=info.act_dim, env_id=args.env)
    except (EnvError, FileNotFoundError, PolicyFileError) as e:
        raise CLIError(str(e)) from None
    bag = None if args.no_record else (args.bag or default_bag_dir(args.env, policy))
    if bag and os.path.exists(bag) and os.listdir(bag):
        raise CLIError(f"bag directory {bag} exists and is not empty; choose another --bag")
    cfg = SimConfig(env=args.env, policy=os.path.abspath(policy), episodes=args.episodes, mode=args.mode,
                    seed=args.seed, bag=bag, rate_factor=args.rate_factor, watchdog_timeout=args.watchdog_timeout,
                    perturbations=perturbations_of(args), timeout=args.timeout,
                    max_episode_steps=args.max_episode_steps, keep_going=args.keep_going)
    if not args.json:
        print(f"qmlp sim: {args.env}, {pol.card.spec.kind} {pol.card.spec.algo} policy {policy} "
              f"(sha256 {pol.sha256[:12]}), {args.episodes} episode{'s' if args.episodes != 1 else ''}, "
              f"{args.mode}, seed {args.seed}", flush=True)

    def on_episode(e: dict) -> None:
        if not args.json:
            print(f"  episode {e.get('episode')}: return {e.get('return', float('nan')):9.2f}  "
                  f"length {e.get('length')}  (seed {e.get('seed')})", flush=True)

    def on_fault(text: str) -> None:
        print(f"FAULT (the run goes on): {text}", file=sys.stderr, flush=True)

    res = run_sim(cfg, on_episode=on_episode, on_fault=on_fault, meta={"policy_sha256": pol.sha256})
    if args.json:
        print_json(res.to_dict())
    else:
        _summary(res)
    return 0 if res.ok else 1


def _summary(res) -> None:
    import numpy as np

    rets = [e.get("return") for e in res.episodes if e.get("return") is not None]
    if rets:
        print(f"returns: mean {np.mean(rets):.2f}, std {np.std(rets):.2f} over {len(rets)} episode{'s' if len(rets) != 1 else ''}")
    if res.steps_per_s:
        print(f"loop: {res.steps_per_s:,.0f} env steps/s")
    lat = res.policy_status.get("latency_ms")
    if lat:
        print("policy node, observation to action: " + ", ".join(f"{k} {v:.3f} ms" for k, v in lat.items()))
    if res.bridge_status:
        keys = [k for k in ("watchdog", "late", "missing", "rejected", "clipped", "dropped") if k in res.bridge_status]
        if keys:
            print("bridge: " + ", ".join(f"{k} {res.bridge_status[k]}" for k in keys))
    if res.bag:
        print(f"bag: {res.bag}  (qmlp bag info {res.bag})")
    for f in res.faults:
        print(f"FAULT: {f}", file=sys.stderr)  # once more in the summary: it may have scrolled away
    for f in res.failures:
        print(f"FAILED: {f}", file=sys.stderr)
