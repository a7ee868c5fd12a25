"""`qmlp sweep --backend ray` on a real two-node Ray cluster on this machine (tests/ray_cluster.py).

Each node has 1 CPU, so the two runs of a sweep train at once, one per node, each in its own
node's scratch directory, and reach each other only through the storage. The driver is
`python -m qmlp_ros sweep` as a child process, as a user runs it. The tests share one cluster (its
start-up is ~15 s); the one that kills the second node comes last.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ray_cluster import LOOPBACK, RayCluster
from tests.train_helpers import progress_table
from training.progress import read_progress

pytest.importorskip("ray")
pytest.importorskip("pyarrow")

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "configs" / "tiny.yaml"
RUNS = ("Pendulum-v1-td3-mlp-s0", "Pendulum-v1-td3-qmlp-s0")


@pytest.fixture(scope="module")
def cluster():
    """A head and a second node, 1 CPU each; stopped by PID at the end (the second may be killed by a test: the
    last one in this file)."""
    c = RayCluster()
    try:
        c.add("head")
        c.add("second")
        yield c
    finally:
        c.close()


@pytest.fixture
def children():
    """The test's own child processes (drivers, a reference run): stopped by PID at teardown, whatever happened."""
    started: list[subprocess.Popen] = []
    yield started
    for proc in started:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=20)


def qmlp(children: list, *args: str, log: Path, env: dict[str, str | None]) -> subprocess.Popen:
    """`python -m qmlp_ros ARGS` as a child of the test, its output to `log`; `env` added to the environment
    (a cluster's RayCluster.env: its token), a None value removing the variable."""
    environ = {k: v for k, v in {**os.environ, **env}.items() if v is not None}
    with open(log, "ab") as f:
        # SIGINT as a terminal's Ctrl-C gives it: a suite started in the background by a non-interactive shell
        # inherits SIGINT ignored, which Python then keeps ignoring
        proc = subprocess.Popen([sys.executable, "-m", "qmlp_ros", *args], stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=environ, cwd=ROOT,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    children.append(proc)
    return proc


def finish(proc: subprocess.Popen, log: Path, timeout: float) -> str:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"qmlp did not finish in {timeout} s; its output:\n{log.read_text()[-4000:]}")
    return log.read_text()


def synced_step(storage: Path, name: str) -> int | None:
    """The step of run `name`'s checkpoint in the storage, None if it has none yet."""
    try:
        return int(json.loads((storage / name / "checkpoint" / "latest.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return None


def test_sweep_on_two_nodes_keeps_every_run_in_the_storage_and_report_reads_it(cluster, children, tmp_path):
    storage = tmp_path / "storage"
    args = ("sweep", str(TINY), "--backend", "ray", "--address", cluster.head.address, "--storage", str(storage))
    out = finish(qmlp(children, *args, log=tmp_path / "sweep.log", env=cluster.env), tmp_path / "sweep.log", 180)
    assert "2 of 2 runs finished" in out, out
    assert re.search(r"2 runs: 2 done, 0 failed, 0 retried; wall time \d+:\d\d:\d\d", out), out
    # one run on each node, each in its own node's scratch directory, on loopback
    started = re.findall(r"started  (\S+) on (\S+) \(node \w+\), new; scratch (\S+); storage (\S+)", out)
    assert sorted(s[0] for s in started) == list(RUNS), out
    assert {s[1] for s in started} == {LOOPBACK}
    assert {str(Path(s[2]).parent) for s in started} == {str(n.scratch) for n in cluster.nodes}
    assert {s[3] for s in started} == {str(storage / name) for name in RUNS}
    for node in cluster.nodes:
        assert not any(node.scratch.iterdir()), f"{node.name} kept a scratch directory"
    # the storage holds complete run directories and their logs
    for name in RUNS:
        run = storage / name
        assert [int(r["step"]) for r in read_progress(run / "progress.csv")] == [0, 200, 400]
        assert synced_step(storage, name) == 400
        for f in ("config.json", "best.safetensors", "last.safetensors"):
            assert (run / f).is_file(), f
        assert list((run / "tb").glob("events.out.tfevents.*"))
        log = (storage / f"{name}.log").read_text()
        spec = name.replace("Pendulum-v1-td3-", "").split("-")
        assert f"of Ray task Pendulum-v1/td3/{spec[0]}/{spec[1]} on {LOOPBACK}" in log  # the task's name
        assert "done: 400 steps" in log and f"actors in {run}/best.safetensors" in log
    assert not list(storage.rglob("*.part"))
    # qmlp report reads the storage, and beside it (both only read it) the same command again: everything is
    # done, nothing is submitted
    again_proc = qmlp(children, *args, log=tmp_path / "again.log", env=cluster.env)
    rep = subprocess.run([sys.executable, "-m", "qmlp_ros", "report", str(storage)], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert rep.returncode == 0, rep.stderr
    assert "| Pendulum-v1 | TD3 | Q-MLP | 1 | 3 | 400 |" in rep.stdout
    again = finish(again_proc, tmp_path / "again.log", 120)
    assert "2 runs in" in again and "2 done, 0 to resume, 0 new" in again and "submitted" not in again


def test_a_driver_without_the_clusters_token_is_refused_with_what_to_do(cluster, children, tmp_path):
    """A driver with another token, and one with none (no RAY_AUTH_TOKEN*, an empty home), side by side: each
    exits 2 with one message that says what the cluster expects, what the driver sent and how to fix it;
    nothing submitted or written."""
    drivers = {}
    for token in ("wrong", "missing"):
        home = tmp_path / token / "home"
        home.mkdir(parents=True)
        env: dict[str, str | None] = {**cluster.env, "HOME": str(home), "RAY_AUTH_TOKEN_PATH": None,
                                      "RAY_AUTH_TOKEN": secrets.token_hex(32) if token == "wrong" else None}
        storage = tmp_path / token / "storage"
        log = tmp_path / token / "sweep.log"
        proc = qmlp(children, "sweep", str(TINY), "--backend", "ray", "--address", cluster.head.address,
                    "--storage", str(storage), log=log, env=env)
        drivers[token] = proc, home, storage, log
    for token, (proc, home, storage, log) in drivers.items():
        out = finish(proc, log, 120)
        assert proc.returncode == 2, out
        assert f"the Ray cluster at {cluster.head.address} refused this driver" in out, out
        assert "Expected: the cluster's authentication token" in out
        sent = ("sent: the token in RAY_AUTH_TOKEN" if token == "wrong" else
                f"sent: no token (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH and {home}/.ray/auth_token are unset or absent)")
        assert sent in out, out
        assert "set RAY_AUTH_TOKEN to the token that `ray get-auth-token` prints on the head node" in out
        assert "start every node with RAY_AUTH_MODE=disabled and set RAY_AUTH_MODE=disabled here too" in out
        assert "Traceback" not in out and "submitted" not in out and cluster.token not in out, out
        assert not storage.exists() or not any(storage.iterdir()), list(storage.rglob("*"))
        assert not (home / ".ray").exists()  # a driver of an existing cluster makes no token of its own


# long enough that the driver is still running when the test's SIGINT comes, on a loaded machine too (1,000
# steps finished within the test's reaction time under load 8)
CTRL_C_STEPS = 4000


def test_ctrl_c_on_the_driver_cancels_and_the_same_command_resumes(cluster, children, tmp_path):
    """SIGINT once a run has synced a checkpoint: the driver cancels its tasks and exits 130; the same
    command resumes that run from the storage and finishes the sweep, every evaluation once (both nodes
    alive: the runs train side by side, and each node's cancelled scratch directory is checked)."""
    config = tmp_path / "ctrl-c.yaml"
    config.write_text(TINY.read_text().replace("steps: 400", f"steps: {CTRL_C_STEPS}"))
    storage = tmp_path / "storage"
    args = ("sweep", str(config), "--backend", "ray", "--address", cluster.head.address, "--storage", str(storage))
    log = tmp_path / "sweep.log"
    sweep = qmlp(children, *args, log=log, env=cluster.env)
    end = time.monotonic() + 120
    while not any((synced_step(storage, n) or 0) >= 200 for n in RUNS):
        assert time.monotonic() < end and sweep.poll() is None, log.read_text()[-3000:]
        time.sleep(0.05)
    sweep.send_signal(signal.SIGINT)
    out = finish(sweep, log, 60)
    assert sweep.returncode == 130, out
    assert "interrupted: cancelling" in out and "cancelled (the same command resumes them)" in out, out
    steps = {n: synced_step(storage, n) for n in RUNS}
    assert any(s is not None and s < CTRL_C_STEPS for s in steps.values()), steps
    again_log = tmp_path / "again.log"
    again = finish(qmlp(children, *args, log=again_log, env=cluster.env), again_log, 240)
    assert "2 of 2 runs finished" in again, again
    for name, step in steps.items():
        if step is not None and step < CTRL_C_STEPS:  # resumed from (at least) the checkpoint it had synced
            resumed = re.search(rf"started  {name} on {LOOPBACK} \(node \w+\), resuming at step ([\d,]+)", again)
            assert resumed and int(resumed[1].replace(",", "")) >= step, again
        assert [r["step"] for r in read_progress(storage / name / "progress.csv")] == list(range(0, CTRL_C_STEPS + 1, 200))
    for node in cluster.nodes:  # the cancelled attempts' scratch directories went when a task next started there
        if node.proc.poll() is None:
            assert not any(node.scratch.iterdir()), f"{node.name} kept a scratch directory"


# a checkpoint synced at 200 (the kill), then 400 and the end: the run is killed within ms of its first sync
KILL_STEPS = 600


def test_a_run_whose_node_dies_resumes_from_its_last_synced_checkpoint(cluster, children, tmp_path):
    """Kill the second node mid-run: the run is retried on the head from the storage's checkpoint, and its
    progress.csv is an uninterrupted run's (every evaluation once); a file:// URI storage."""
    second = cluster.nodes[1]
    if second.proc.poll() is not None:
        pytest.skip("the second node is gone")
    config = tmp_path / "kill.yaml"
    config.write_text(TINY.read_text().replace("steps: 400", f"steps: {KILL_STEPS}"))
    storage = tmp_path / "storage"
    log = tmp_path / "sweep.log"
    sweep = qmlp(children, "sweep", str(config), "--backend", "ray", "--address", cluster.head.address,
                 "--storage", f"file://{storage}", "--max-retries", "2", log=log, env=cluster.env)
    # the run on the second node, once it has synced a checkpoint
    victim, end = None, time.monotonic() + 120
    while time.monotonic() < end and sweep.poll() is None:
        here = [d.name.split("-pid")[0] for d in second.scratch.iterdir()] if second.scratch.is_dir() else []
        victim = here[0] if here else None
        if victim and (synced_step(storage, victim) or 0) >= 200:
            break
        time.sleep(0.05)
    else:
        sweep.kill()
        pytest.fail(f"no run on the second node synced a checkpoint; driver output:\n{log.read_text()[-3000:]}")
    second.kill()
    killed_at = synced_step(storage, victim)
    assert killed_at is not None and 200 <= killed_at < KILL_STEPS, killed_at
    # the uninterrupted reference: the same config, trained alone while the sweep goes on
    (tmp_path / "ref.json").write_text((storage / victim / "config.json").read_text())
    ref = subprocess.Popen([sys.executable, "-m", "training", str(tmp_path / "ref.json"), "--out",
                            str(tmp_path / "ref")], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                           env={**os.environ, "OMP_NUM_THREADS": "1"})
    children.append(ref)
    out = finish(sweep, log, 240)
    assert ref.wait(timeout=120) == 0
    assert "2 of 2 runs finished" in out, out
    assert re.search(rf"retry    {victim}: attempt 2 of 3 on {LOOPBACK} \(node \w+\), resuming at step "
                     rf"{killed_at:,} from file://{storage}/{victim}", out), out
    assert "2 runs: 2 done, 0 failed, 1 retried" in out, out
    run_log = (storage / f"{victim}.log").read_text()
    assert f"resuming at step {killed_at:,}" in run_log and f"done: {KILL_STEPS:,} steps" in run_log
    assert progress_table(storage / victim) == progress_table(tmp_path / "ref")
    other = next(n for n in RUNS if n != victim)
    assert [r["step"] for r in read_progress(storage / other / "progress.csv")] == list(range(0, KILL_STEPS + 1, 200))
    assert not list(storage.rglob("*.part"))
