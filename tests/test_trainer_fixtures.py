"""The trainer against run directories written by the code before it (tests/fixtures/trainer/).

tests/fixtures/trainer/make.sh made them with the two trainers of commit 76a9409 (the
single-seed Trainer of training/loop.py and the seed-batched BatchedTrainer of
training/batched.py), with 1 torch thread. `qmlp train` today must:

- write the same run for the same command: config.json byte for byte; progress.csv with the
  same header and, in every row, the same text in every deterministic cell (step, returns,
  lengths, episodes, updates: all but wall_time_s and steps_per_s, which are timings); the
  same actor weights in last.safetensors and best.safetensors (their cards' weights_sha256);
  for one seed (TD3, SAC) and for two seeds batched (--seeds 0-1);
- resume the checkpoints that code wrote (stopped at step 600, an episode end) to the same
  run as the uninterrupted one, for one seed and for a batch of two: runs started before the
  change continue under it.

The cells are compared as text (`csv` strings, not floats), so a change in the last printed
digit fails. The numbers depend on the floating-point results of the machine's torch build, whose
BLAS is Intel's MKL, and MKL picks its kernels by CPU vendor as well as by instruction set: the
same code prints step 800's eval_std_return as 74.8106 on an Intel Sapphire Rapids (AVX-512) and
74.8107 on AMD EPYCs with AVX2 and with AVX-512 alike (the AMD set, made on the AVX2 one, passes
whole on the AVX-512 one, 2026-12-24). So there is one set of fixtures per CPU kind
(`cpu_kind()`: the vendor, and for Intel torch's CPU capability), each made by make.sh with the
old code on a machine of that kind (its made-on.json says which), and the tests read the set of
the machine they run on. On a kind with no set they skip, naming the make.sh command that makes
one: a set made with today's trainer would prove nothing, so the set must come from commit
76a9409, not from the trainer under test.
"""

from __future__ import annotations

import csv
import json
import shutil
import struct
from pathlib import Path

import pytest
import torch

from qmlp_ros.cli.main import main


def cpu_kind() -> str:
    """The CPU kind the runs' last digits depend on, which names its fixture set: "amd" on AMD CPUs
    (MKL gave the same digits with AVX2 and with AVX-512 there), "intel-<torch's CPU capability>"
    on Intel ones, "other-<capability>" elsewhere. make.sh asks this function where to write."""
    cpuinfo = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []
    vendor = next((line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("vendor_id")), "")
    capability = torch.backends.cpu.get_cpu_capability().lower()
    return {"AuthenticAMD": "amd", "GenuineIntel": f"intel-{capability}"}.get(vendor, f"other-{capability}")


FIXTURES = Path(__file__).resolve().parent / "fixtures" / "trainer" / cpu_kind()
"""the fixture set of this machine's kind"""
MAKE = "git worktree add /tmp/wt-76a9409 76a9409 && tests/fixtures/trainer/make.sh /tmp/wt-76a9409"
pytestmark = pytest.mark.skipif(
    not FIXTURES.is_dir(), reason=f"no trainer fixtures for this CPU kind, {cpu_kind()}: {MAKE} makes them")
TINY = ["--env", "Pendulum-v1", "--actor", "qmlp", "--start-steps", "200", "--batch-size", "32", "--hidden", "32",
        "--critic-hidden", "64", "--eval-every", "100", "--eval-episodes", "2", "--checkpoint-every", "400",
        "--buffer-size", "10000"]
"""make.sh's flags"""
TIMINGS = ("wall_time_s", "steps_per_s")


def deterministic_cells(progress: Path) -> tuple[list[str], list[list[str]]]:
    """progress.csv's header and, per row, the text of every cell but the timing columns."""
    with open(progress, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    keep = [i for i, c in enumerate(header) if c not in TIMINGS]
    assert len(keep) == len(header) - len(TIMINGS), header
    return header, [[r[i] for i in keep] for r in rows[1:]]


TRAINER_CARD = ("env_id", "spec", "action_low", "action_high", "init", "seed", "train_steps", "eval_return")
"""the card fields the trainer decides (not the file format's: its version, the time, package versions)"""


def weights_and_card(policy: Path) -> dict:
    """A policy file's weights hash and the card fields the trainer wrote."""
    raw = policy.read_bytes()
    meta = json.loads(raw[8 : 8 + struct.unpack("<Q", raw[:8])[0]])["__metadata__"]
    card = json.loads(meta["card"])
    return {"weights_sha256": meta["weights_sha256"], **{k: card[k] for k in TRAINER_CARD}}


def assert_same_run(got: Path, want: Path, *, config: bool = True) -> None:
    if config:
        assert (got / "config.json").read_bytes() == (want / "config.json").read_bytes()
    g_header, g_rows = deterministic_cells(got / "progress.csv")
    w_header, w_rows = deterministic_cells(want / "progress.csv")
    assert g_header == w_header
    assert [r[0] for r in g_rows] == [r[0] for r in w_rows]  # the same evaluation steps
    for g, w in zip(g_rows, w_rows, strict=True):
        assert g == w, f"step {w[0]}: {g} != {w} ({w_header})"
    for name in ("last.safetensors", "best.safetensors"):
        assert weights_and_card(got / name) == weights_and_card(want / name), name


def train(*args: str) -> None:
    assert main(["train", *TINY, *args]) == 0


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_one_seed_writes_the_run_the_old_trainer_wrote(tmp_path, algo):
    train("--algo", algo, "--seed", "3", "--steps", "1200", "--out", str(tmp_path / "run"))
    assert_same_run(tmp_path / "run", FIXTURES / f"{algo}-s3")


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_two_seeds_batched_write_the_runs_the_old_trainer_wrote(tmp_path, algo):
    train("--algo", algo, "--seeds", "0-1", "--steps", "1200", "--out", str(tmp_path / "s{seed}"))
    for s in (0, 1):
        assert_same_run(tmp_path / f"s{s}", FIXTURES / f"{algo}-seeds01" / f"s{s}")


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_a_checkpoint_of_the_old_trainer_resumes_to_the_uninterrupted_run(tmp_path, algo):
    run = tmp_path / "run"
    shutil.copytree(FIXTURES / f"{algo}-s3-at600", run)
    assert json.loads((run / "checkpoint" / "latest.json").read_text())["step"] == 600
    assert main(["train", "--resume", str(run), "--steps", "1200"]) == 0
    assert_same_run(run, FIXTURES / f"{algo}-s3", config=False)  # config.json keeps the steps it started with


def test_a_batch_checkpoint_of_the_old_trainer_resumes_as_a_batch(tmp_path):
    shutil.copytree(FIXTURES / "td3-seeds01-at600", tmp_path / "batch")
    pattern = str(tmp_path / "batch" / "s{seed}")
    assert main(["train", "--seeds", "0-1", "--resume", pattern, "--steps", "1200"]) == 0
    for s in (0, 1):
        assert_same_run(tmp_path / "batch" / f"s{s}", FIXTURES / "td3-seeds01" / f"s{s}", config=False)
