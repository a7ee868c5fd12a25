"""`qmlp sweep`: the plan (skip, resume, new), local parallel processes, and the Ray backend on a local
instance (on a two-node cluster: tests/test_sweep_ray_cluster.py)."""

from __future__ import annotations

import json
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from policies.presets import paper_preset
from qmlp_ros.cli.main import build_parser, main
from qmlp_ros.cli.sweep_cmd import train_command
from qmlp_ros.cli.train_cmd import resolve_config
from training.progress import read_progress
from training.sweep import (
    SweepConfigError,
    load_sweep_config,
    plan,
    run_specs,
    sweep_config_from_dict,
)

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
TINY = CONFIGS / "tiny.yaml"


def steps_of(run_dir: Path) -> list[int]:
    return [int(r["step"]) for r in read_progress(run_dir / "progress.csv")]


def test_paper_full_config_is_the_paper_protocol():
    cfg = load_sweep_config(CONFIGS / "paper-full.yaml")
    specs = run_specs(cfg)
    assert len(specs) == 6 * 2 * 2 * 5 == 120 and cfg.steps == 1_000_000
    assert {s.env for s in specs} == {"Ant-v5", "HalfCheetah-v5", "Hopper-v5", "Humanoid-v5", "Walker2d-v5",
                                      "BipedalWalker-v3"}
    assert {s.seed for s in specs} == {0, 1, 2, 3, 4} and {s.actor for s in specs} == {"mlp", "qmlp"}
    p = plan(cfg, "/nonexistent/sweep")[0]
    assert p.status == "new" and p.config is not None and p.config.eval_every == 5000
    args = train_command(cfg, p)
    assert args[:3] == ["train", "--preset", "paper"] and "--eval-every" in args and "5000" in args
    assert resolve_config(build_parser().parse_args(args)) == p.config  # what `qmlp train` makes of it


@pytest.mark.parametrize("name, env, algo", [("repro-halfcheetah-td3.yaml", "HalfCheetah-v5", "td3"),
                                             ("repro-hopper-sac.yaml", "Hopper-v5", "sac")])
def test_reproduction_row_configs_match_the_runs_behind_reproduction_md(name, env, algo):
    """REPRODUCTION.md names these as the commands of its rows: 2 actors x 3 seeds x 300k, paper preset."""
    cfg = load_sweep_config(CONFIGS / name)
    specs = run_specs(cfg)
    assert {(s.env, s.algo) for s in specs} == {(env, algo)} and cfg.steps == 300_000
    assert {s.seed for s in specs} == {0, 1, 2} and {s.actor for s in specs} == {"mlp", "qmlp"}
    p = plan(cfg, "/nonexistent/sweep")[0]
    assert train_command(cfg, p)[:3] == ["train", "--preset", "paper"]
    assert (p.config.hidden, p.config.kappa, p.config.init) == paper_preset(env, algo, p.spec.actor)  # Table V


@pytest.mark.parametrize("bad, msg", [
    ({"envs": []}, "non-empty list"),
    ({"algos": ["ppo"]}, "expected td3 or sac"),
    ({"actors": ["cnn"]}, "actors has 'cnn'"),
    ({"seeds": [0, 0]}, "seeds repeat"),
    ({"colour": "red"}, "unknown key(s) colour"),
    ({"train": {"seed": 3}}, "set by the sweep itself"),
    ({"train": {"lr": 3}}, "train.lr is not a qmlp train setting"),
    ({"envs": ["Pendulum-v1"]}, "no paper preset"),
    ({"envs": ["Pendulum-v1"], "preset": None, "train": {"batch_size": 0}}, "--batch-size must be >= 1"),
])
def test_bad_configs_name_the_problem(bad, msg):
    with pytest.raises(SweepConfigError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        sweep_config_from_dict(bad)


def test_dry_run_prints_the_plan(tmp_path, capsys):
    assert main(["sweep", str(TINY), "--out", str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "2 runs" in out and "2 new" in out and "Pendulum-v1-td3-qmlp-s0" in out
    assert not any(tmp_path.iterdir())  # nothing ran


@pytest.mark.parametrize("args, msg", [
    (["--storage", "/tmp/x"], "--storage is for --backend ray"),
    (["--runtime-env", "{}"], "--runtime-env is for --backend ray"),
    (["--backend", "ray", "--runtime-env", "{not json"], "--runtime-env: not valid JSON"),
    (["--backend", "ray", "--runtime-env", "[1]"], "--runtime-env must be a mapping"),
    (["--backend", "ray", "--runtime-env", "/nonexistent.yaml"], "--runtime-env /nonexistent.yaml: No such file"),
    (["--backend", "ray", "--max-retries", "-1"], "--max-retries must be >= 0, got -1"),
    (["--backend", "ray", "--storage", "nosuchfs://bucket/x", "--dry-run"], "--storage expects a path or a pyarrow.fs URI (file://, s3://, gs://, hdfs://), got nosuchfs://bucket/x: "),
])
def test_ray_flags_are_checked_before_anything_runs(args, msg, capsys):
    assert main(["sweep", str(TINY), *args]) == 2
    assert msg in capsys.readouterr().err


def test_ray_dry_run_plans_from_the_storage(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    storage = f"file://{tmp_path}/store"
    assert main(["sweep", str(TINY), "--backend", "ray", "--storage", storage, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"2 runs in {storage}: 0 done, 0 to resume, 2 new" in out
    assert f"--out {storage}/Pendulum-v1-td3-qmlp-s0" in out
    assert not (tmp_path / "store").exists()  # planning only reads


def test_training_entry_point_refuses_a_bad_config_with_exit_2(tmp_path):
    """`python -m training CONFIG --out DIR`, what a sweep runs: a config it cannot train names the problem."""
    for text, msg in (('{"algo": "ppo"}', "--algo must be td3 or sac, got 'ppo'"),
                      ('{"colour": 1}', "colour"), ("[1, 2]", "expected a JSON object")):
        cfg = tmp_path / "config.json"
        cfg.write_text(text)
        r = subprocess.run([sys.executable, "-m", "training", str(cfg), "--out", str(tmp_path / "run")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and msg in r.stderr, r.stderr
    assert not (tmp_path / "run" / "progress.csv").exists()


@pytest.mark.timeout(200)
def test_local_sweep_skips_finished_and_resumes_unfinished(tmp_path, capsys):
    assert main(["sweep", str(TINY), "--out", str(tmp_path), "--jobs", "2"]) == 0
    runs = sorted(d for d in tmp_path.iterdir() if d.is_dir())
    assert [d.name for d in runs] == ["Pendulum-v1-td3-mlp-s0", "Pendulum-v1-td3-qmlp-s0"]
    for d in runs:
        assert steps_of(d) == [0, 200, 400]
        assert json.loads((d / "config.json").read_text())["hidden"] == 32
    logs = {d.name: (tmp_path / f"{d.name}.log").read_text() for d in runs}
    capsys.readouterr()
    # again: both are done, nothing starts
    assert main(["sweep", str(TINY), "--out", str(tmp_path)]) == 0
    assert "2 done" in capsys.readouterr().out
    assert {d.name: (tmp_path / f"{d.name}.log").read_text() for d in runs} == logs
    # a bigger budget: both resume from their checkpoints and evaluate each new step once
    more = tmp_path / "more.yaml"
    more.write_text(TINY.read_text().replace("steps: 400", "steps: 600"))
    assert main(["sweep", str(more), "--out", str(tmp_path), "--jobs", "2"]) == 0
    assert "2 to resume" in capsys.readouterr().out
    for d in runs:
        assert steps_of(d) == [0, 200, 400, 600]
        assert "resumed" in (tmp_path / f"{d.name}.log").read_text()
    # a run directory that holds another run is refused, not overwritten
    shutil.copy(runs[0] / "config.json", runs[1] / "config.json")
    assert main(["sweep", str(TINY), "--out", str(tmp_path)]) == 2
    assert "move it away" in capsys.readouterr().err


@pytest.mark.timeout(240)
def test_ray_backend_on_a_local_instance(tmp_path, capsys, monkeypatch):
    pytest.importorskip("ray")
    # a token of the instance's own (its processes inherit the environment): with none, Ray would write one to
    # the user's ~/.ray/auth_token (sweep_ray.connect)
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    monkeypatch.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
    assert main(["sweep", str(TINY), "--out", str(tmp_path), "--backend", "ray", "--address", "local",
                 "--jobs", "2"]) == 0
    out = capsys.readouterr().out
    assert "2 of 2 runs finished" in out and "2 runs: 2 done, 0 failed, 0 retried" in out
    for name in ("Pendulum-v1-td3-mlp-s0", "Pendulum-v1-td3-qmlp-s0"):
        assert steps_of(tmp_path / name) == [0, 200, 400]  # the storage defaults to --out
        assert (tmp_path / name / "last.safetensors").is_file()
        assert "done: 400 steps" in (tmp_path / f"{name}.log").read_text()


def test_the_runtime_env_example_ships_this_checkout_with_pyprojects_versions():
    """configs/ray-runtime-env.yaml (README: a cluster without qmlp-ros installed) pins what pyproject pins."""
    import tomllib

    import yaml

    env = yaml.safe_load((CONFIGS / "ray-runtime-env.yaml").read_text())
    project = tomllib.loads((CONFIGS.parent / "pyproject.toml").read_text())["project"]
    specs = set(project["dependencies"]) | set(project["optional-dependencies"]["ray"])
    assert env["working_dir"] == "." and ".git" in env["excludes"]
    assert set(env["pip"]) <= specs, set(env["pip"]) - specs
    assert {"torch==2.13.0", "pyarrow>=14"} <= set(env["pip"])


def test_the_shown_train_command_makes_the_same_config_for_every_kind_of_setting():
    """Lists, bools, env options and perturbations in `train:` come out as the flags `qmlp train` takes
    (not Python's repr of a dict or a list), so the command shown for a run makes that run's config."""
    cfg = sweep_config_from_dict({"envs": ["Ant-v5"], "algos": ["td3"], "actors": ["qmlp"], "seeds": [0],
                                  "steps": 2000, "preset": "paper", "out": "/nonexistent/sweep",
                                  "train": {"obs_history": 3, "privileged_critic": True,
                                            "env_kwargs": {"include_cfrc_ext_in_observation": False},
                                            "perturbations": {"obs_latency_steps": [0, 2], "mass_scale": [0.8, 1.2]}}})
    p = plan(cfg)[0]
    args = train_command(cfg, p)
    assert "--privileged-critic" in args and "--env-kwargs" in args
    assert args[args.index("--env-kwargs") + 1] == '{"include_cfrc_ext_in_observation": false}'
    assert args[args.index("--obs-latency-steps") + 1: args.index("--obs-latency-steps") + 3] == ["0", "2"]
    assert resolve_config(build_parser().parse_args(args)) == p.config
