"""`qmlp sim`: run a trained actor in the closed MuJoCo loop on ROS 2 and record it (the main job).

Exit status: 0 when the bridge completed its episodes and no part failed; 1 when a part
failed (each failure is printed as `FAILED: ...`). A policy node or recorder that dies
ends the run at once, unless --keep-going: then it is reported (`FAULT: ...`, and under
"faults" with --json), the bridge finishes its episodes on its watchdog's safe action, and
the exit status is 0 if it completes them.

Disk space: before anything starts, less than --min-free-mb free on the bag's file system is
an error, and a run whose bag may not fit above it (an upper bound from the topic rates) a
warning. The recorder stops cleanly when free space falls below --min-free-mb (`FAILED:
recorder: free space ... fell below min_free_mb ...; the bag is finished`) and, if the disk
fills anyway, says so (`FAILED: recorder: no space left on device writing DIR (N messages, up
to sim time T s, recoverable with qmlp bag recover DIR)`). Every failure line says why (the
part's own last error line), and --json carries it under "reasons". The logs go beside the bag
(`.<bag>-logs`) unless the run may fill that file system: then under the temp dir (--log-dir
to choose).

The bridge's settings are flags named after its parameters (`--watchdog-timeout` sets
`watchdog_timeout`), made from sim_bridge.params.BridgeConfig and checked by its `problems`;
their defaults are qmlp_ros.launcher.SIM_BRIDGE's, which differ from the bridge's own in
`episodes` and `watchdog_timeout` (said in each flag's help).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
from typing import Any

from .common import print_json
from .dataclass_args import DefaultsHelpFormatter, add_dataclass_args, given_args
from .errors import CLIError

NOT_FLAGS = ("pause_step_count", "wait_for_policy", "wait_for_recorder", "wait_for_event_subscribers")
"""bridge fields without a `qmlp sim` flag: the launcher sets the wait_for_* itself; step_once is not offered"""


def _bridge_flag_notes() -> dict[str, str]:
    """What qmlp sim's help adds to a field's docstring: where its default is not the bridge's."""
    from qmlp_ros.launcher import SIM_BRIDGE
    from sim_bridge.params import BridgeConfig, changed

    own = BridgeConfig()
    notes = {k: f"[qmlp sim's default; the bridge's own: {getattr(own, k)}]" for k in changed(SIM_BRIDGE)}
    notes["episodes"] = f"[qmlp sim: at least 1; the bridge's own default: {own.episodes}]"
    notes["watchdog_timeout"] = (f"[qmlp sim's default is longer than the bridge's own {own.watchdog_timeout} s: "
                                 "three processes share the machine; qmlp_ros.launcher.SIM_WATCHDOG_TIMEOUT_S]")
    return notes


def register(sub) -> None:
    from qmlp_ros.bag.space import DEFAULT_MIN_FREE_MB

    p = sub.add_parser("sim", help="closed-loop run: bridge + policy node + recorder", description=__doc__,
                       formatter_class=DefaultsHelpFormatter)
    from qmlp_ros.launcher import SIM_BRIDGE
    from sim_bridge.params import FIELDS, PERTURBATIONS, BridgeConfig

    p.add_argument("--env", default="HalfCheetah-v5", help="Gymnasium env id")
    p.add_argument("--policy", help="policy file (default: the shipped policy for --env)")
    # --- the bridge's settings: one flag per BridgeConfig field ---------------------------------
    kw: dict[str, Any] = {"defaults": SIM_BRIDGE, "notes": _bridge_flag_notes(),
                          "metavars": {k: ("LO", "HI") for k in ("mass_scale", "friction_scale", "gear_scale")}}
    add_dataclass_args(p, BridgeConfig, only=tuple(k for k in FIELDS if k not in PERTURBATIONS + NOT_FLAGS), **kw)
    p.add_argument("--max-episode-steps", type=int, default=0, help="time limit per episode (0: the env's own)")
    g = p.add_argument_group("perturbations (sim-to-real)")
    add_dataclass_args(g, BridgeConfig, only=PERTURBATIONS, **kw)
    p.add_argument("--bag", help="bag directory (default bags/<time>-<env>-<policy>/)")
    p.add_argument("--no-record", action="store_true", help="run without the recorder")
    p.add_argument("--min-free-mb", type=float, default=DEFAULT_MIN_FREE_MB,
                   help="the recorder stops cleanly (the bag finished, the run failed) when the bag's file system has "
                        "less free space than this, MB; checked before the start too; 0: only a full disk stops it")
    p.add_argument("--log-dir", help="where the parts' logs go (default: beside the bag as .<bag>-logs, unless the run "
                                     "may fill that file system: then under the temp dir; without a bag, the temp dir)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds before the run counts as failed")
    p.add_argument("--json", action="store_true", help="print the result as JSON (per-episode returns and lengths)")
    p.add_argument("--keep-going", action="store_true",
                   help="if the policy node or the recorder dies, report the fault and let the bridge finish its "
                        "episodes (the watchdog's safe action stands in for a dead policy node; the bag marks those "
                        "steps with FLAG_WATCHDOG) instead of stopping the run and exiting 1")
    p.set_defaults(func=run)


def bridge_of(args: argparse.Namespace):
    """The bridge's settings: SIM_BRIDGE with the given flags; CLIError (naming the flags) if
    sim_bridge.params refuses them. `problems` needs the env, so it is checked in `run`."""
    from qmlp_ros.launcher import SIM_BRIDGE
    from sim_bridge.params import BridgeConfig, config_from_values

    try:
        bridge = config_from_values(given_args(BridgeConfig, args), SIM_BRIDGE)
    except ValueError as e:
        raise CLIError(as_flags(str(e))) from None
    if bridge.episodes < 1:
        raise CLIError(f"--episodes must be >= 1, got {bridge.episodes}")
    return bridge


def as_flags(text: str) -> str:
    """A sim_bridge.params message with the parameter names written as qmlp sim's flags."""
    from sim_bridge.params import FIELDS

    return re.sub(r"\b(" + "|".join(FIELDS) + r")\b", lambda m: "--" + m.group(1).replace("_", "-"), text)


def run(args: argparse.Namespace) -> int:
    from policies.policy_file import PolicyFileError, load_policy
    from policies.shipped import default_policy
    from qmlp_ros.launcher import SimConfig, default_bag_dir, run_sim
    from sim_bridge.envs import EnvError, env_info
    from sim_bridge.params import EnvLimits, problems

    bridge = bridge_of(args)
    try:
        policy = args.policy or str(default_policy(args.env))
        env_kwargs = card_env_kwargs(policy, args.env)
        info = env_info(args.env, env_kwargs)
        pol = load_policy(policy, obs_dim=info.obs_dim, act_dim=info.act_dim, env_id=args.env)
    except (EnvError, FileNotFoundError, PolicyFileError) as e:
        raise CLIError(str(e)) from None
    bad = problems(bridge, EnvLimits.of(info))
    if bad:
        raise CLIError(as_flags("; ".join(bad)))
    warn_untrained(bridge, pol.card, info.dt)
    bag = None if args.no_record else (args.bag or default_bag_dir(args.env, policy))
    if bag and os.path.exists(bag) and os.listdir(bag):
        raise CLIError(f"bag directory {bag} exists and is not empty; choose another --bag")
    if bridge.interface == "robot" and pol.card.obs_history > 1:
        print(f"qmlp sim: warning: the policy sees an observation history ({pol.card.obs_history}); in the robot "
              "interface no message marks an episode's start, so its history runs on across episodes (unlike "
              "qmlp eval)", file=sys.stderr, flush=True)
    cfg = SimConfig(env=args.env, policy=os.path.abspath(policy), bridge=bridge, bag=bag, timeout=args.timeout,
                    max_episode_steps=args.max_episode_steps, keep_going=args.keep_going, env_kwargs=env_kwargs)
    steps = args.max_episode_steps or info.max_episode_steps or 1000
    cfg = dataclasses.replace(cfg, **bag_space(args, bag, bridge.episodes, steps))
    if not args.json:
        robot = f", robot interface ({bridge.command_interface} commands)" if bridge.interface == "robot" else ""
        print(f"qmlp sim: {args.env}, {pol.card.spec.kind} {pol.card.spec.algo} policy {policy} "
              f"(sha256 {pol.sha256[:12]}), {bridge.episodes} episode{'s' if bridge.episodes != 1 else ''}, "
              f"{bridge.mode}, seed {bridge.seed}{robot}", flush=True)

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


def card_env_kwargs(policy: str, env: str) -> dict:
    """The env options on the policy's card (`qmlp train --env-kwargs`), for a run of the card's own env; {}
    for another env (the options are that env's) or a card without them."""
    from policies.policy_file import load_policy

    card = load_policy(policy).card
    return dict(card.env_kwargs or {}) if card.env_id == env else {}


def warn_untrained(bridge, card, dt: float | None) -> list[str]:
    """Warn on stderr where the run's perturbations lie outside what the policy was trained for (its card's
    train_perturbations, sim_bridge.params.outside_training); returns the phrases (empty: no warning)."""
    from sim_bridge.params import outside_training

    out = outside_training(bridge, card.train_perturbations, dt)
    if out:
        print(f"qmlp sim: warning: this run's perturbations lie outside what the policy was trained for: "
              f"{'; '.join(out)} (qmlp policy info shows its training)", file=sys.stderr, flush=True)
    return out


def bag_space(args: argparse.Namespace, bag: str | None, episodes: int, steps_per_episode: int) -> dict:
    """SimConfig's min_free_mb and log_dir from --min-free-mb and --log-dir, after the free-space check
    (qmlp_ros.bag.space): CLIError below --min-free-mb, a warning on stderr when the bag may not fit."""
    from qmlp_ros.bag.space import check_space, default_log_dir

    if not args.min_free_mb >= 0:
        raise CLIError(f"--min-free-mb must be >= 0, got {args.min_free_mb}")
    need = args.min_free_mb
    if bag:
        try:
            space = check_space(bag, args.env, episodes, steps_per_episode, args.min_free_mb)
        except ValueError as e:
            raise CLIError(str(e)) from None
        if not space.fits:
            print(space.warning(bag), file=sys.stderr, flush=True)
        need += space.expected_mb
    return {"min_free_mb": float(args.min_free_mb), "log_dir": args.log_dir or str(default_log_dir(bag, need))}


def _summary(res) -> None:
    import numpy as np

    rets = [e.get("return") for e in res.episodes if e.get("return") is not None]
    if rets:
        print(f"returns: mean {np.mean(rets):.2f}, std {np.std(rets):.2f} over {len(rets)} episode{'s' if len(rets) != 1 else ''}")
    if res.steps_per_s:
        print(f"loop: {res.steps_per_s:,.0f} env steps/s")
    lat = res.policy_status.get("latency_ms")
    if lat:  # robot interface: from a joint state's arrival to its command's publication
        what = "state to command" if res.policy_status.get("interface") == "robot" else "observation to action"
        print(f"policy node, {what}: " + ", ".join(f"{k} {v:.3f} ms" for k, v in lat.items()))
    if res.bridge_status:
        keys = [k for k in ("watchdog", "late", "missing", "rejected", "clipped", "dropped") if k in res.bridge_status]
        keys += ["unstamped"] * bool(res.bridge_status.get("unstamped"))  # robot commands that name no state
        if keys:
            print("bridge: " + ", ".join(f"{k} {res.bridge_status[k]}" for k in keys))
    if res.bag:
        print(f"bag: {res.bag}  (qmlp bag info {res.bag})")
    for f in res.faults:
        print(f"FAULT: {f}", file=sys.stderr)  # once more in the summary: it may have scrolled away
    for f in res.failures:
        print(f"FAILED: {f}", file=sys.stderr)
    if res.failures and res.logs:
        print(f"logs: {os.path.dirname(next(iter(res.logs.values())))}", file=sys.stderr)
