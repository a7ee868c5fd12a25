"""`--preset ablation`: the paper's ablation study (n_h = 64, kappa = 1.0 for every env), and its sweep."""

from __future__ import annotations

from pathlib import Path

import pytest

from policies.presets import ABLATION_ENVS, ablation_preset, env_family, paper_preset
from qmlp_ros.cli.main import build_parser
from qmlp_ros.cli.sweep_cmd import train_command
from qmlp_ros.cli.train_cmd import resolve_config
from training.sweep import SweepConfigError, load_sweep_config, plan, run_specs, sweep_config_from_dict

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
# "For all experiments we choose n_h = 64 and kappa = 1.0" (paper, Ablation Study); the MLP stays 256.
EXPECTED = {"qmlp": (64, 1.0, "auto"), "lqmlp": (64, 1.0, "auto"), "lmlp": (64, None, "auto"),
            "mlp": (256, None, "auto")}


@pytest.mark.parametrize("env", ["Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Humanoid-v5"])
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_ablation_preset_is_the_same_for_every_env(env, algo):
    for kind, want in EXPECTED.items():
        assert ablation_preset(env, algo, kind) == want, kind


def test_the_ablation_differs_from_table_v_where_the_paper_says_so():
    """Hopper TD3's Table V Q-MLP is n_h 128, Ant's kappa 0.1, Humanoid's init zeros: none of it in the ablation."""
    assert paper_preset("Hopper-v5", "td3", "lqmlp")[0] == 128 and ablation_preset("Hopper-v5", "td3", "lqmlp")[0] == 64
    assert paper_preset("Ant-v5", "td3", "qmlp")[1] == 0.1 and ablation_preset("Ant-v5", "td3", "qmlp")[1] == 1.0
    assert paper_preset("Humanoid-v5", "td3", "qmlp")[2] == "zeros"
    assert ablation_preset("Humanoid-v5", "td3", "qmlp")[2] == "auto"


def train_config(*argv: str):
    return resolve_config(build_parser().parse_args(["train", *argv]))


@pytest.mark.parametrize("kind", ["qmlp", "lmlp", "lqmlp", "mlp"])
def test_qmlp_train_preset_ablation_fills_the_actor_settings(kind):
    cfg = train_config("--preset", "ablation", "--env", "Hopper-v5", "--actor", kind)
    assert (cfg.hidden, cfg.kappa, cfg.init) == EXPECTED[kind]
    assert cfg.algo == "td3"


def test_an_explicit_flag_wins_over_the_ablation_preset():
    cfg = train_config("--preset", "ablation", "--env", "Ant-v5", "--actor", "qmlp", "--hidden", "96")
    assert (cfg.hidden, cfg.kappa) == (96, 1.0)


def test_ablation_sweep_config_is_the_papers_ablation():
    cfg = load_sweep_config(CONFIGS / "ablation.yaml")
    specs = run_specs(cfg)
    assert cfg.preset == "ablation" and cfg.algos == ("td3",) and cfg.steps == 1_000_000
    assert tuple(env_family(e) for e in cfg.envs) == ABLATION_ENVS
    assert set(cfg.actors) == {"mlp", "qmlp", "lmlp", "lqmlp"} and cfg.seeds == (0, 1, 2, 3, 4)
    assert len(specs) == 3 * 4 * 5
    # every run's config (what the sweep runs) is the ablation's actor, and is what `qmlp train` makes
    # of the command the sweep shows for that run
    parser = build_parser()
    for p in plan(cfg, "/nonexistent/sweep"):
        assert p.status == "new" and p.config is not None
        assert (p.config.hidden, p.config.kappa, p.config.init) == EXPECTED[p.spec.actor], p.spec.name
        args = train_command(cfg, p)
        assert args[:3] == ["train", "--preset", "ablation"]
        assert resolve_config(parser.parse_args(args)) == p.config


def test_sweep_rejects_an_unknown_preset():
    with pytest.raises(SweepConfigError, match="preset must be 'paper' or 'ablation' or null, got 'table5'"):
        sweep_config_from_dict({"preset": "table5"})
