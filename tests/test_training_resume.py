"""Kill a real `qmlp train` process with SIGKILL, resume it, and compare with uninterrupted runs.

Same seed, same machine: the same progress.csv (but for the wall-clock columns), whether the
run was killed and resumed or not, and every evaluation step exactly once.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

from policies.policy_file import load_policy
from tests.train_helpers import last_eval_step
from tests.train_helpers import progress_table as table
from tests.train_helpers import train_child as child
from training.config import TrainConfig
from training.trainer import train

# Evaluations every 100 steps, mid-episode too (Pendulum episodes are 200 steps); checkpoints every
# 200 steps (here episode ends): evaluations past the last checkpoint exist when it is killed
# (three chances before the end: evaluations 500, 700 and 900, each until the next checkpoint).
CFG = dict(env="Pendulum-v1", algo="td3", actor="qmlp", seed=3, steps=1000, start_steps=200, batch_size=32,
           hidden=32, critic_hidden=64, eval_every=100, eval_episodes=1, checkpoint_every=200, buffer_size=10_000)


def cli_args(cfg: dict) -> list[str]:
    return [f"--{k.replace('_', '-')}={v}" for k, v in cfg.items()]


def latest_step(run_dir: Path) -> int:
    p = run_dir / "checkpoint" / "latest.json"
    try:
        return int(json.loads(p.read_text())["step"])
    except (FileNotFoundError, json.JSONDecodeError):
        return -1


ONE_AT_A_TIME = threading.Lock()
"""held by every training in this process: a Trainer seeds torch's global RNG to draw its initial weights
(training.stacked), which a Trainer starting in another thread meanwhile would disturb"""


def trained(cfg: dict, run_dir: Path) -> list[tuple]:
    """Train cfg in this process into run_dir (one training at a time); its progress table."""
    with ONE_AT_A_TIME:
        train(TrainConfig(**cfg), run_dir, progress_bar=False, log=lambda *a, **k: None)
    return table(run_dir)


@pytest.fixture(scope="module")
def in_process(tmp_path_factory):
    """The module's in-process runs of CFG, trained one after the other in a thread of their own while the
    tests go on (the SIGKILL test's child processes start meanwhile): the uninterrupted reference, then the
    same config and seed again for test_same_seed_same_progress."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        yield {name: pool.submit(trained, CFG, tmp_path_factory.mktemp(name)) for name in ("reference", "again")}


@pytest.fixture
def reference(in_process) -> Future:
    """The uninterrupted run's progress table, once its thread has it (`.result()`)."""
    return in_process["reference"]


@pytest.mark.timeout(180)
def test_sigkill_and_resume_gives_every_step_once_and_same_numbers(tmp_path, reference):
    run = tmp_path / "run"
    proc = child([*cli_args(CFG), f"--out={run}"], tmp_path / "first.log")
    try:
        # kill once an evaluation past the last checkpoint is on disk (it must be dropped and redone)
        deadline = time.monotonic() + 120
        while not (400 <= latest_step(run) < last_eval_step(run)):
            assert proc.poll() is None, (tmp_path / "first.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "the run never got past its second checkpoint"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    killed_at, rows_before = latest_step(run), last_eval_step(run)
    assert killed_at < rows_before < CFG["steps"]
    resumed = child([f"--resume={run}"], tmp_path / "resume.log")
    assert resumed.wait(timeout=150) == 0, (tmp_path / "resume.log").read_text()[-2000:]
    assert f"resumed {run} at step {killed_at:,}" in (tmp_path / "resume.log").read_text()
    got = table(run)
    steps = [int(r[0]) for r in got]
    assert steps == list(range(0, CFG["steps"] + 1, CFG["eval_every"]))  # every step exactly once
    assert got == reference.result(timeout=150)  # the killed-and-resumed run is the uninterrupted run
    pol = load_policy(run / "last.safetensors", obs_dim=3, act_dim=1)
    assert pol.card.train_steps == CFG["steps"]
    load_policy(run / "best.safetensors", obs_dim=3, act_dim=1)


def test_same_seed_same_progress(tmp_path, in_process):
    """CFG trained twice in this process (the module's threaded runs) gives the same table; another seed does not."""
    reference = in_process["reference"].result(timeout=150)
    assert in_process["again"].result(timeout=150) == reference
    other = trained({**CFG, "seed": 4, "steps": 400}, tmp_path / "other-seed")
    assert other[1:] != reference[1:5]


def test_sac_stopped_at_a_checkpoint_and_continued_matches_uninterrupted(tmp_path):
    """SAC samples its actions from the torch generator, which the checkpoint must carry too."""
    cfg = {**CFG, "algo": "sac", "steps": 600}
    trained(cfg, tmp_path / "whole")
    trained({**cfg, "steps": 400}, tmp_path / "split")  # ends at an episode end
    trained(cfg, tmp_path / "split")  # resumes from its last checkpoint
    assert [int(r[0]) for r in table(tmp_path / "split")] == list(range(0, 601, 100))
    assert table(tmp_path / "split") == table(tmp_path / "whole")
