"""`qmlp train --seeds S --resume DIR` where DIR holds the batched runs of several actors (as one --out
shared by a queue of jobs does): it resumes the run that --env/--algo/--actor name, refuses to guess
when they do not single one out, and never picks the defaults' run unasked. The queue
(scripts/train_queue.py) builds its --resume form from the job's own run directory."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

from qmlp_ros.cli.main import main

TINY = ["--env", "Pendulum-v1", "--start-steps", "100", "--batch-size", "16", "--hidden", "16",
        "--critic-hidden", "32", "--eval-every", "100", "--eval-episodes", "1", "--checkpoint-every", "100",
        "--buffer-size", "1000", "--steps", "200", "--seeds", "0"]


@pytest.fixture(scope="module")
def shared_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shared")
    for actor in ("qmlp", "mlp"):
        assert main(["train", *TINY, "--actor", actor, "--out", str(out)]) == 0
    return out


def rows(run: Path) -> int:
    return len((run / "progress.csv").read_text().splitlines()) - 1


def test_two_actors_under_one_out_are_not_guessed(shared_out, capsys):
    assert main(["train", "--seeds", "0", "--resume", str(shared_out), "--steps", "300"]) == 2
    err = capsys.readouterr().err
    assert "holds 2 runs of seed 0" in err and "Pendulum-v1-td3-mlp-s0" in err and "--actor" in err
    assert rows(shared_out / "Pendulum-v1-td3-qmlp-s0") == rows(shared_out / "Pendulum-v1-td3-mlp-s0")  # neither ran on


def test_the_named_actor_is_resumed_and_the_other_left_alone(shared_out):
    before = rows(shared_out / "Pendulum-v1-td3-qmlp-s0")
    assert main(["train", "--seeds", "0", "--resume", str(shared_out), "--actor", "mlp", "--steps", "300"]) == 0
    assert rows(shared_out / "Pendulum-v1-td3-mlp-s0") == before + 1  # one more evaluation, at step 300
    assert rows(shared_out / "Pendulum-v1-td3-qmlp-s0") == before


def test_a_name_matching_nothing_says_what_is_there(shared_out, capsys):
    assert main(["train", "--seeds", "0", "--resume", str(shared_out), "--algo", "sac"]) == 2
    err = capsys.readouterr().err
    assert "no run directory of seed 0 for --algo sac" in err and "Pendulum-v1-td3-qmlp-s0" in err


def test_a_batch_whose_seeds_stopped_at_different_steps_resumes_each_step_group(tmp_path, capsys):
    # the situation of a batch killed on an env whose episodes vary in length (Hopper SAC, seeds 3-4: their
    # checkpoints at 225,161 and 225,311): made here by taking seed 1 alone further than seed 0
    base = [a for a in TINY if a not in ("--seeds", "0")]
    out = tmp_path / "runs"
    assert main(["train", *base, "--seeds", "0-1", "--out", str(out)]) == 0
    s0, s1 = out / "Pendulum-v1-td3-qmlp-s0", out / "Pendulum-v1-td3-qmlp-s1"
    assert main(["train", "--resume", str(s1), "--steps", "300"]) == 0
    capsys.readouterr()
    assert main(["train", "--seeds", "0-1", "--resume", str(out), "--steps", "400"]) == 0
    said = capsys.readouterr().out
    assert "different steps (seed 0 at step 200; seed 1 at step 300)" in said and "one batch per step" in said
    assert said.count("done: seed") == 2 and "resumed seed 0 at step 200" in said
    from training.checkpoint import checkpoint_step

    assert checkpoint_step(s0) == checkpoint_step(s1) == 400
    assert rows(s0) == rows(s1) == 5  # evaluations at 0, 100, 200, 300, 400: none lost, none twice


def load_queue():
    spec = importlib.util.spec_from_file_location("train_queue", Path(__file__).parents[1] / "scripts/train_queue.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_queue_resumes_only_a_job_whose_own_run_exists(shared_out):
    queue = load_queue()
    job = ["--env", "Pendulum-v1", "--algo", "td3", "--actor", "qmlp", "--seeds", "0-1", "--out", str(shared_out)]
    assert queue.resumable(job) == ["--resume", str(shared_out), "--seeds", "0-1", "--env", "Pendulum-v1",
                                    "--algo", "td3", "--actor", "qmlp"]
    other = ["--env", "Hopper-v5", "--algo", "sac", "--actor", "qmlp", "--seeds", "3-4", "--out", str(shared_out)]
    assert queue.resumable(other) is None  # another job's runs in the same --out are not this job's
    assert json.loads((shared_out / "Pendulum-v1-td3-qmlp-s0" / "config.json").read_text())["actor"] == "qmlp"


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="no autogroup scheduling on this kernel")
@pytest.mark.timeout(30)
def test_queue_jobs_lower_their_own_nice_and_their_sessions_autogroup():
    """A job in its own session is its own autogroup, which takes CPU as a whole whatever its nice value:
    the queue lowers both (scripts/train_queue.py's lower_priority)."""
    import subprocess
    import sys

    queue = load_queue()
    p = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE,
                         start_new_session=True, preexec_fn=lambda: queue.lower_priority(19))
    try:
        assert os.getpriority(os.PRIO_PROCESS, p.pid) == 19
        assert Path(f"/proc/{p.pid}/autogroup").read_text().split()[-2:] == ["nice", "19"]
        assert Path("/proc/self/autogroup").read_text() != Path(f"/proc/{p.pid}/autogroup").read_text()
    finally:
        p.communicate(b"", timeout=10)
