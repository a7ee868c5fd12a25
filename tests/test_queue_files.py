"""The training queues in configs/ (scripts/train_queue.py's input: the runs behind the shipped policies and
the reproduction) hold only jobs `qmlp train` accepts: a typo in one fails here, not hours into a queue."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from qmlp_ros.cli.main import build_parser
from qmlp_ros.cli.train_cmd import resolve_config

CONFIGS = Path(__file__).parents[1] / "configs"
QUEUES = sorted(p for p in CONFIGS.glob("*.txt"))


def parse_queue():
    spec = importlib.util.spec_from_file_location("train_queue", CONFIGS.parent / "scripts" / "train_queue.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.parse_queue


def test_there_are_queues():
    assert {"repro-queue.txt", "robust-queue.txt"} <= {p.name for p in QUEUES}


@pytest.mark.parametrize("queue", QUEUES, ids=lambda p: p.name)
def test_every_job_parses_to_a_valid_config(queue):
    jobs = parse_queue()(queue)
    assert jobs, f"{queue.name} holds no job"
    names = [name for name, _ in jobs]
    assert len(set(names)) == len(names), f"{queue.name}: job names repeat (the queue's state is kept by name)"
    for name, argv in jobs:
        args = build_parser().parse_args(["train", *argv])
        assert resolve_config(args).steps > 0, name  # CLIError names the bad flag


def test_the_robust_queue_trains_the_shipped_recipe():
    cfgs = [resolve_config(build_parser().parse_args(["train", *argv])) for _, argv in
            parse_queue()(CONFIGS / "robust-queue.txt")]
    assert {c.actor for c in cfgs} == {"qmlp", "mlp"}
    for c in cfgs:  # issue 17's recipe: paper preset, 300k, these ranges; the history and ramp chosen here
        assert (c.env, c.algo, c.steps, c.obs_history, c.privileged_critic, c.perturbation_ramp) == \
            ("HalfCheetah-v5", "td3", 300_000, 2, True, 100_000)
        assert c.perturbations == {"obs_latency_steps": [0, 2], "action_latency_steps": [0, 1],
                                   "mass_scale": [0.8, 1.2], "friction_scale": [0.8, 1.2]}
