"""Every shipped policy loads, fits its env, carries its provenance, and reaches its return."""

import pytest

from policies.policy_file import load_policy
from policies.shipped import SHIPPED_DIR, default_policy, shipped_policies
from sim_bridge.envs import env_info
from training.evaluate import evaluate

# issue 8: deterministic 10-episode evaluation, seed 0
MIN_RETURN = {"HalfCheetah-v5": 5000.0, "Hopper-v5": 1800.0, "Walker2d-v5": 800.0, "BipedalWalker-v3": 250.0}
"""issue 8's targets; Walker2d (no target there): a floor under the shipped 1,028 / 1,946; BipedalWalker
(issue 14): a floor under the shipped TD3 Q-MLP's 284.9 and MLP's 295.7 (10 episodes, seed 0; 300 is solved)"""
ROBUST_SUFFIX = "-robust"
"""a policy trained under the loop's perturbations (issue 17): <Env>-<algo>-<actor>-robust"""


@pytest.mark.parametrize("path", shipped_policies(), ids=lambda p: p.stem)
def test_shipped_policy_loads_and_matches_env(path):
    pol = load_policy(path)
    info = env_info(pol.card.env_id)
    load_policy(path, obs_dim=info.obs_dim, act_dim=info.act_dim)
    assert pol.card.action_low == info.action_low and pol.card.action_high == info.action_high
    name = f"{pol.card.env_id}-{pol.card.spec.algo}-{pol.card.spec.kind}"
    assert path.stem == name + (ROBUST_SUFFIX if pol.card.train_perturbations else "")
    for side in (".progress.csv", ".command"):
        assert (SHIPPED_DIR / f"{path.stem}{side}").is_file(), f"{path.stem}{side} missing"
    assert path.stat().st_size < 2_000_000  # weights only, no buffers


@pytest.mark.parametrize("path", shipped_policies(), ids=lambda p: p.stem)
def test_shipped_policy_return(path):
    pol = load_policy(path)
    if pol.card.env_id not in MIN_RETURN:
        pytest.skip(f"no return target for {pol.card.env_id}")
    # a robust policy has its own floor (below): issue 8's targets are for the nominal ones
    floor = ROBUST_FLOORS[path.stem][0] if path.stem in ROBUST_FLOORS else MIN_RETURN[pol.card.env_id]
    res = evaluate(pol.policy(), pol.card.env_id, episodes=10, seed=0)  # with its observation history, if any
    assert res.mean >= floor, f"{path.stem}: {res.mean:.1f}"


def test_default_policy_for_sim():
    assert default_policy().stem == "HalfCheetah-v5-td3-qmlp"


@pytest.mark.parametrize("path", shipped_policies(), ids=lambda p: p.stem)
def test_shipped_command_is_the_one_that_made_it(path):
    """The .command parses as `qmlp train` and names the card's env, algorithm, actor, seed and steps."""
    import shlex

    from qmlp_ros.cli.main import build_parser

    argv = shlex.split(path.with_suffix(".command").read_text(), comments=True)
    assert argv[:2] == ["./qmlp", "train"] and "--preset" in argv
    args = build_parser().parse_args(argv[1:])
    card = load_policy(path).card
    assert (args.env, args.algo, args.actor) == (card.env_id, card.spec.algo, card.spec.kind)
    from training.trainer import parse_seeds

    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    assert card.seed in seeds and card.train_steps <= args.steps


# --- the robust policies (issue 17) --------------------------------------------------------------
UNSEEN_SEED = 50_000
"""episode seeds no training used: the runs' own env is seeded 0 and runs on, their evaluations use
10_000 + i and 20_000 + i"""
ROBUST_FLOORS = {
    # name: (floor on the nominal return, floor on return at 1 step of observation latency / nominal)
    "HalfCheetah-v5-td3-qmlp-robust": (5000.0, 0.80),  # issue 17's targets (measured: 5,653, 96 %)
    "HalfCheetah-v5-td3-mlp-robust": (4500.0, 0.80),  # no target: a floor under the measured 4,930, 106 %
}


@pytest.mark.parametrize("name", sorted(ROBUST_FLOORS))
def test_robust_policy_keeps_its_return_under_observation_latency(name):
    """Skipped only while the policy is not shipped yet (policies/shipped/NAME.safetensors missing): the runs
    of configs/robust-queue.txt make them. In-process, which is the ROS loop's lockstep result (parity);
    ROBUSTNESS.md has the same measure through the loop."""
    path = SHIPPED_DIR / f"{name}.safetensors"
    if not path.is_file():
        pytest.skip(f"{path.name} is not shipped yet (configs/robust-queue.txt trains it)")
    pol = load_policy(path)
    assert pol.card.train_perturbations and pol.card.obs_history > 1
    nominal = evaluate(pol.policy(), pol.card.env_id, episodes=10, seed=UNSEEN_SEED)
    delayed = evaluate(pol.policy(), pol.card.env_id, episodes=10, seed=UNSEEN_SEED,
                       perturbations={"obs_latency_steps": 1})
    floor, keep = ROBUST_FLOORS[name]
    assert nominal.mean >= floor, f"{name}: nominal {nominal.mean:.1f}"
    assert delayed.mean >= keep * nominal.mean, f"{name}: {delayed.mean:.1f} at 1 step, nominal {nominal.mean:.1f}"
