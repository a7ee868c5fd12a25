"""Every shipped policy loads, fits its env, carries its provenance, and reaches its return."""

import pytest

from policies.policy_file import load_policy
from policies.shipped import SHIPPED_DIR, default_policy, shipped_policies
from sim_bridge.envs import env_info
from training.evaluate import evaluate

# issue 8: deterministic 10-episode evaluation, seed 0
MIN_RETURN = {"HalfCheetah-v5": 5000.0, "Hopper-v5": 1800.0, "Walker2d-v5": 800.0}
"""issue 8's targets; Walker2d (no target there): a floor under the shipped 1,028 / 1,946"""


@pytest.mark.parametrize("path", shipped_policies(), ids=lambda p: p.stem)
def test_shipped_policy_loads_and_matches_env(path):
    pol = load_policy(path)
    info = env_info(pol.card.env_id)
    load_policy(path, obs_dim=info.obs_dim, act_dim=info.act_dim)
    assert pol.card.action_low == info.action_low and pol.card.action_high == info.action_high
    assert path.stem == f"{pol.card.env_id}-{pol.card.spec.algo}-{pol.card.spec.kind}"
    for side in (".progress.csv", ".command"):
        assert (SHIPPED_DIR / f"{path.stem}{side}").is_file(), f"{path.stem}{side} missing"
    assert path.stat().st_size < 2_000_000  # weights only, no buffers


@pytest.mark.parametrize("path", shipped_policies(), ids=lambda p: p.stem)
def test_shipped_policy_return(path):
    pol = load_policy(path)
    if pol.card.env_id not in MIN_RETURN:
        pytest.skip(f"no return target for {pol.card.env_id}")
    res = evaluate(pol.numpy_actor(), pol.card.env_id, episodes=10, seed=0)
    assert res.mean >= MIN_RETURN[pol.card.env_id], f"{path.stem}: {res.mean:.1f}"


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
