"""Sim-to-sim parity: `qmlp sim` in lockstep gives `qmlp eval`'s returns, MLP and Q-MLP, two envs; and over
the robot interface (/joint_states, /odom, /effort_controller/commands), three envs, both command interfaces.

Every loop run here is a `qmlp check-parity` / `qmlp sim` / `qmlp train` command run by `ParityJobs`, two at
a time in the background, each in a ROS domain of its own: a run is mostly process start-up and exit waits
(~10 s for a few hundred lockstep steps), and a lockstep run's episodes do not depend on timing, so each test
waits for its own run only, not for the ones before it."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from qmlp_ros.bag.analysis import read_records
from qmlp_ros.parity import Difference, first_difference, mismatched
from qmlp_ros.testing import leased_domain, random_policy
from sim_bridge import topics as T
from sim_bridge.core import SimCore
from sim_bridge.ros_process import child_env
from tests.ros_helpers import qmlp_cmd, stop_by_pid

STEPS = {"HalfCheetah-v5": 60, "Hopper-v5": 150}
"""--max-episode-steps per env: short episodes (a random Hopper falls well before 150); each run has 2 or 3
episodes, so its parity covers a reset between episodes"""
ANT_KWARGS = {"include_cfrc_ext_in_observation": False}
ROBOT_STEPS = {"HalfCheetah-v5": 50, "Hopper-v5": 120, "Ant-v5": 50}
"""--max-episode-steps per env of the robot-interface parity runs"""
ROBOT_CASES = [(env, ci) for env in ("HalfCheetah-v5", "Hopper-v5", "Ant-v5") for ci in ("normalized", "effort")]
SLOTS = 2
"""runs at a time: a run's parts wait on each other and on DDS most of the time (a lockstep run of ~10 s uses ~6 s
of CPU); on this 2-core machine, loaded by other runs, the module took 151-163 s so, 204-225 s one run at a time"""


# --- the runs, in the background --------------------------------------------------------------------------
@dataclass
class Job:
    """One `qmlp` command (or `main`, the qmlp command in this process): its arguments, once done its exit
    status and output."""

    name: str
    args: list[str]
    policy: Path | None = None
    """the policy file it runs"""
    after: Job | None = None
    """a job whose output this one needs (the trained Ant policy): it runs once that one is done"""
    timeout: float = 300.0
    in_process: bool = False
    """run by qmlp_ros.cli.main.main in this process (a training: torch is imported here already)"""
    done: threading.Event = field(default_factory=threading.Event)
    returncode: int | None = None
    stdout: str = ""
    stderr: str = ""
    wall_s: float = 0.0

    def output(self) -> str:
        return f"qmlp {' '.join(self.args)}: exit {self.returncode} after {self.wall_s:.1f} s\n" \
               f"--- stdout ---\n{self.stdout[-4000:]}\n--- stderr ---\n{self.stderr[-4000:]}"

    def report(self) -> dict:
        """The --json report; fails the test with the command's output if there is none."""
        try:
            return json.loads(self.stdout)
        except json.JSONDecodeError:
            pytest.fail("no JSON report\n" + self.output())


class ParityJobs:
    """Runs `qmlp` commands SLOTS at a time, in the order submitted, each worker in a ROS domain of its own
    (leased here until `close`); `result(name)` waits for one. `close` stops a command still running by its
    PID (SIGINT: qmlp stops its parts and finishes its bag, then SIGKILL)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.jobs: dict[str, Job] = {}
        self.todo: queue.Queue[Job | None] = queue.Queue()
        self.running: dict[int, subprocess.Popen] = {}
        self.closed = False
        self._leases = contextlib.ExitStack()
        old = os.environ.get("ROS_DOMAIN_ID")
        try:  # leased_domain sets os.environ's ROS_DOMAIN_ID for its lease: this process keeps its own
            domains = [self._leases.enter_context(leased_domain()) for _ in range(SLOTS)]
        finally:
            if old is None:
                os.environ.pop("ROS_DOMAIN_ID", None)
            else:
                os.environ["ROS_DOMAIN_ID"] = old
        self.threads = [threading.Thread(target=self._work, args=(d,), daemon=True) for d in domains]
        for t in self.threads:
            t.start()

    def submit(self, name: str, *args, policy: Path | None = None, after: str | None = None,
               timeout: float = 300.0, in_process: bool = False) -> Job:
        job = Job(name, [str(a) for a in args], policy, self.jobs[after] if after else None, timeout, in_process)
        self.jobs[name] = job
        self.todo.put(job)
        return job

    def result(self, name: str) -> Job:
        job = self.jobs[name]
        if not job.done.wait(job.timeout + (job.after.timeout if job.after else 0) + 60):
            pytest.fail(f"{name}: not done in time")
        return job

    def _work(self, domain: int) -> None:
        while (job := self.todo.get()) is not None:
            try:
                self._run(job, domain)
            except BaseException as e:  # noqa: BLE001 - reported by the job, the worker goes on
                job.stderr += f"\n{type(e).__name__}: {e}"
            finally:
                job.done.set()

    def _run(self, job: Job, domain: int) -> None:
        if job.after is not None:
            job.after.done.wait()
            if job.after.returncode != 0:
                job.stderr = f"{job.after.name} failed:\n{job.after.output()}"
                return
        if self.closed:
            job.stderr = "not run: the module's tests are over"
            return
        t0 = time.monotonic()
        if job.in_process:
            from qmlp_ros.cli.main import main

            try:
                job.returncode = main(job.args)
            finally:
                job.wall_s = time.monotonic() - t0
            return
        p = subprocess.Popen(qmlp_cmd(*job.args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=self.root, env=child_env(domain, PYTHONUNBUFFERED="1"))
        self.running[p.pid] = p
        try:
            job.stdout, job.stderr = p.communicate(timeout=job.timeout)
        except subprocess.TimeoutExpired:
            stop_by_pid(p, 30)
            job.stdout, job.stderr = p.communicate()
            job.stderr += f"\ntimed out after {job.timeout:g} s"
        finally:
            self.running.pop(p.pid, None)
            job.returncode, job.wall_s = p.returncode, time.monotonic() - t0

    def close(self) -> None:
        self.closed = True
        for _ in self.threads:
            self.todo.put(None)
        for p in list(self.running.values()):
            stop_by_pid(p, 30)
        for t in self.threads:
            t.join(timeout=60)
        self._leases.close()


@dataclass(frozen=True)
class Parity:
    """One `qmlp check-parity` run: a random policy (or the trained Ant's), its env and episodes."""

    env: str
    kind: str = "mlp"
    policy_seed: int = 0
    obs_history: int = 1
    episodes: int = 2
    seed: int = 3
    interface: str = "qmlp"
    command_interface: str = "effort"
    bag: bool = False
    """keep the bag (the tests read it)"""

    def args(self, pol: Path, bag: Path) -> list:
        steps = (ROBOT_STEPS if self.interface == "robot" else STEPS)[self.env]
        return ["check-parity", pol, "--env", self.env, "--episodes", self.episodes, "--seed", self.seed,
                "--max-episode-steps", steps, "--interface", self.interface, "--command-interface",
                self.command_interface, "--json"] + (["--bag", bag] if self.bag else [])


H3 = {"kind": "qmlp", "policy_seed": 5, "obs_history": 3, "episodes": 3}
"""a history-3 Q-MLP, 3 episodes: its history restarts at each of two resets"""
PARITY = {
    "qmlp-HalfCheetah-v5-mlp": Parity("HalfCheetah-v5", bag=True),
    "qmlp-HalfCheetah-v5-qmlp-h3": Parity("HalfCheetah-v5", **H3, seed=11),
    "qmlp-Hopper-v5-mlp": Parity("Hopper-v5"),
    **{f"robot-{env}-{ci}": Parity(env, "mlp" if env == "HalfCheetah-v5" else "qmlp", 2, seed=5, interface="robot",
                                   command_interface=ci, bag=True) for env, ci in ROBOT_CASES},
    # HalfCheetah normalized: the history-3 policy (an MLP on effort commands)
    "robot-HalfCheetah-v5-normalized": Parity("HalfCheetah-v5", **H3, seed=7, interface="robot",
                                              command_interface="normalized", bag=True),
}
"""the check-parity runs: each covers one env, interface and actor kind, with 2 or 3 episodes (a reset)"""
LOCKSTEP_RUN = {"HalfCheetah-v5-mlp": "qmlp-HalfCheetah-v5-mlp", "HalfCheetah-v5-qmlp": "qmlp-HalfCheetah-v5-qmlp-h3",
                "Hopper-v5-mlp": "qmlp-Hopper-v5-mlp"}
"""test_parity_lockstep_equals_eval's case: its run (the HalfCheetah Q-MLP's is the history test's, history 3)"""
NEEDS = {
    "test_parity_lockstep_equals_eval": lambda case: [LOCKSTEP_RUN[case]],
    "test_parity_with_an_observation_history": lambda _: ["qmlp-HalfCheetah-v5-qmlp-h3"],
    "test_perturbed_loop_equals_eval_under_the_same_perturbations": lambda _: ["perturbed"],
    "test_check_parity_cli_hopper_qmlp": lambda _: ["cli"],
    "test_training_with_env_kwargs_records_them_and_eval_makes_that_env": lambda _: ["train-ant"],
    "test_robot_interface_lockstep_equals_eval": lambda case: [f"robot-{case}"],
    "test_robot_interface_with_an_observation_history_equals_eval": lambda _: ["robot-HalfCheetah-v5-normalized"],
}
"""the runs each test of this module reads, by the test's name and case"""


def _wanted(request) -> set[str]:
    """The runs that the tests of this module that this session runs (after -k, -m and the like) read."""
    out: set[str] = set()
    for item in request.session.items:
        if item.path == request.path:
            name, _, case = item.name.partition("[")
            out.update(NEEDS.get(name, lambda _: [])(case.rstrip("]")))
    return out


@pytest.fixture(scope="module")
def runs(request, tmp_path_factory):
    """Every run that this module's selected tests read, submitted at once, in the order the tests read them."""
    root = tmp_path_factory.mktemp("parity")
    want = _wanted(request)
    if any(r.startswith("robot-Ant-v5") for r in want):
        want.add("train-ant")
    jobs = ParityJobs(root)
    try:
        order = [*LOCKSTEP_RUN.values(), "train-ant", "perturbed", "cli", *(f"robot-{e}-{c}" for e, c in ROBOT_CASES)]
        for name in (n for n in dict.fromkeys(order) if n in want):
            if name == "train-ant":
                jobs.submit(name, *TRAIN_ANT, "--out", root / "ant", timeout=600, in_process=True)
            elif name == "perturbed":
                pol = random_policy(root / "h2.safetensors", "HalfCheetah-v5", "qmlp", seed=2, obs_history=2)
                jobs.submit(name, "sim", "--env", "HalfCheetah-v5", "--policy", pol, "--episodes", "2", "--seed", "21",
                            "--max-episode-steps", STEPS["HalfCheetah-v5"], "--no-record", "--log-dir",
                            root / "perturbed-logs", "--json", *flags(PERTURBED), policy=pol)
            elif name == "cli":
                pol = random_policy(root / "q.safetensors", "Hopper-v5", "qmlp", seed=1)
                jobs.submit(name, "check-parity", pol, "--episodes", "2", "--max-episode-steps", "150", "--json",
                            policy=pol, timeout=140)
            else:
                spec = PARITY[name]
                if spec.env == "Ant-v5":
                    pol, after = root / "ant" / "best.safetensors", "train-ant"
                else:
                    pol, after = random_policy(root / f"{name}.safetensors", spec.env, spec.kind, seed=spec.policy_seed,
                                               obs_history=spec.obs_history), None
                jobs.submit(name, *spec.args(pol, root / f"{name}-bag"), policy=pol, after=after)
        yield jobs
    finally:
        jobs.close()


LOCKSTEP_CASES = [("HalfCheetah-v5", "mlp"), ("HalfCheetah-v5", "qmlp"), ("Hopper-v5", "mlp")]
PERTURBED = {"obs_latency_steps": 1, "action_latency_steps": 1, "drop_prob": 0.1, "mass_scale": [0.8, 1.2],
             "friction_scale": [0.9, 1.1], "perturb_seed": 4}
"""the perturbed run's bridge settings (qmlp sim's flags of the same names)"""
TRAIN_ANT = ["train", "--env", "Ant-v5", "--env-kwargs", json.dumps(ANT_KWARGS), "--steps", "300",
             "--start-steps", "100", "--batch-size", "32", "--hidden", "16", "--critic-hidden", "32",
             "--eval-every", "300", "--eval-episodes", "1", "--checkpoint-every", "300", "--buffer-size", "1000"]
"""a short `qmlp train --env-kwargs` (issue 13 item 8): 300 steps, a small Q-MLP"""


def flags(settings: dict) -> list[str]:
    """qmlp sim's flags for bridge settings: --name value (a range: --name lo hi)."""
    out = []
    for k, v in settings.items():
        out += ["--" + k.replace("_", "-"), *(map(str, v) if isinstance(v, list) else [str(v)])]
    return out


def parity_report(runs: ParityJobs, name: str) -> tuple[Job, dict]:
    """A check-parity job's report, once it is done; the test fails with its output unless it found parity."""
    job = runs.result(name)
    rep = job.report()
    assert job.returncode == 0 and rep["ok"], job.output()
    return job, rep


def test_mismatched_names_missing_and_differing_episodes():
    assert mismatched([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == []
    assert mismatched([1.0, 2.0 + 1e-6, None], [1.0, 2.0, 3.0]) == [1, 2]
    assert mismatched([1.0], [1.0, 2.0]) == [1]
    assert mismatched([1000.0 + 1e-10], [1000.0]) == []


def test_difference_describes_where():
    d = Difference(1, 7, "observation", 3, 0.5, 0.25)
    assert d.describe() == "episode 1, step 7: observation component 3 differs: ROS 0.5, in-process 0.25 (|diff| 0.25)"
    assert Difference(0, 0, "observation", 2, 1.0, 2.0).describe().startswith("episode 0, reset observation:")


@pytest.mark.ros
@pytest.mark.timeout(200)
@pytest.mark.parametrize(("env", "kind"), LOCKSTEP_CASES)
def test_parity_lockstep_equals_eval(runs, tmp_path, env, kind):
    """`qmlp check-parity`: the ROS returns and lengths are eval's, the bag replays without a difference (the
    HalfCheetah Q-MLP's run is the history test's); on HalfCheetah MLP the locator is tried on that bag with
    replays that depart."""
    job, rep = parity_report(runs, LOCKSTEP_RUN[f"{env}-{kind}"])
    assert rep["sim_failures"] == [] and rep["first_difference"] is None
    assert rep["ros_returns"] == pytest.approx(rep["eval_returns"], abs=1e-9)
    assert rep["ros_lengths"] == rep["eval_lengths"]
    if env != "HalfCheetah-v5" or kind != "mlp":
        return
    # --- the locator, on this real bag: a replay that departs is caught where it departs --------
    pol = job.policy
    rec = read_records(rep["bag"])
    core = SimCore(env, env_kwargs={"max_episode_steps": STEPS[env]})
    try:
        assert first_difference(rec, pol_actor(pol), core, seed=3, episodes=2) is None
        other = pol_actor(random_policy(tmp_path / "other.safetensors", env, kind, seed=9))
        d = first_difference(rec, other, core, seed=3, episodes=2)
        assert (d.episode, d.step, d.what, d.index) == (0, 1, "action", 0), d.describe()
        d = first_difference(rec, pol_actor(pol), core, seed=4, episodes=2)  # wrong seed: the reset differs
        assert (d.episode, d.step, d.what) == (0, 0, "observation"), d.describe()
        assert d.index is not None and d.ros != d.in_process
        d = first_difference(rec, pol_actor(pol), core, seed=3, episodes=3)
        assert (d.episode, d.what) == (2, "missing_episode")
    finally:
        core.close()
    noisy = SimCore(env, env_kwargs={"max_episode_steps": STEPS[env]}, obs_noise=0.01)
    try:  # observation noise in the replay: the reset observation already departs
        d = first_difference(rec, pol_actor(pol), noisy, seed=3, episodes=2)
        assert (d.episode, d.step, d.what) == (0, 0, "observation"), d.describe()
    finally:
        noisy.close()


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_parity_with_an_observation_history(runs):
    """A history-3 Q-MLP: the policy node keeps the history per episode (restarted at each episode's first
    observation) exactly as `qmlp eval` does, so the ROS loop gives the same episodes (3 of them: two resets)."""
    env = "HalfCheetah-v5"
    job, rep = parity_report(runs, "qmlp-HalfCheetah-v5-qmlp-h3")
    assert rep["first_difference"] is None
    assert rep["ros_returns"] == pytest.approx(rep["eval_returns"], abs=1e-9)
    # what the node and qmlp eval feed the actor: [o_t, o_t-1, o_t-2, a_t-1, a_t-2], the first observation
    # repeated and zero actions at an episode's start (the same weights without the history act otherwise)
    from policies.policy_file import load_policy

    loaded = load_policy(job.policy)
    actor, policy = loaded.numpy_actor(), loaded.policy()
    core = SimCore(env, env_kwargs={"max_episode_steps": STEPS[env]})
    try:
        o0 = core.reset(seed=11)
        a0 = policy(o0)
        assert np.array_equal(a0, actor(np.concatenate([o0, o0, o0, np.zeros(12)]).astype(np.float32)))
        o1 = core.step(a0).obs
        a1 = policy(o1)
        assert np.array_equal(a1, actor(np.concatenate([o1, o0, o0, a0, np.zeros(6)]).astype(np.float32)))
        assert not np.array_equal(a1, actor(np.concatenate([o1, o1, o1, np.zeros(12)]).astype(np.float32)))
    finally:
        core.close()


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_perturbed_loop_equals_eval_under_the_same_perturbations(runs):
    """Observation latency, a latency range drawn per episode, drops and dynamics, with a history policy:
    `qmlp sim` lockstep gives `qmlp eval`'s returns under the same settings (one implementation: the core's
    latency, dynamics and drop draws are the bridge's, and a dropped observation reaches neither policy)."""
    from policies.policy_file import load_policy
    from sim_bridge.params import check_train_perturbations, core_settings
    from training.evaluate import run_episodes

    env, steps = "HalfCheetah-v5", STEPS["HalfCheetah-v5"]
    job = runs.result("perturbed")
    res = job.report()
    assert job.returncode == 0 and res["ok"], job.output()
    ros = [e["return"] for e in sorted(res["episodes"], key=lambda e: e["episode"])]
    core = SimCore(env, env_kwargs={"max_episode_steps": steps}, **core_settings(check_train_perturbations(PERTURBED)))
    try:
        ref = run_episodes(load_policy(job.policy).policy(), core, 2, 21)  # what qmlp eval runs
    finally:
        core.close()
    assert ros == pytest.approx(ref.returns.tolist(), abs=1e-9)
    assert res["bridge_status"].get("dropped", 0) > 0  # drops happened, and still the same episodes


def pol_actor(path):
    from policies.policy_file import load_policy

    return load_policy(path).numpy_actor()


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_check_parity_cli_hopper_qmlp(runs, tmp_path):
    """`qmlp check-parity POLICY --json` (the env from the card): exit 0 and a report with parity; a missing
    policy file is a usage error (exit 2)."""
    r = runs.result("cli")
    assert r.returncode == 0, r.output()
    rep = r.report()
    assert rep["ok"] and rep["env"] == "Hopper-v5" and rep["first_difference"] is None
    assert len(rep["ros_returns"]) == 2 and rep["ros_returns"] == pytest.approx(rep["eval_returns"], abs=1e-9)
    assert rep["max_abs_difference"] <= 1e-9
    text = subprocess.run(qmlp_cmd("check-parity", str(tmp_path / "missing.safetensors")), capture_output=True,
                          text=True, timeout=60, cwd=tmp_path)
    assert text.returncode == 2 and "check-parity: error" in text.stderr


# --- the robot interface (issue 13): the same loop over /joint_states, /odom, /effort_controller/commands ---
@pytest.fixture(scope="module")
def trained_ant(runs):
    """An Ant-v5 policy from a short `qmlp train --env-kwargs` (TRAIN_ANT), trained in the background."""
    job = runs.result("train-ant")
    assert job.returncode == 0, job.output()
    return runs.root / "ant"


def test_training_with_env_kwargs_records_them_and_eval_makes_that_env(trained_ant):
    from policies.policy_file import load_policy
    from training.evaluate import evaluate_policy_file

    assert json.loads((trained_ant / "config.json").read_text())["env_kwargs"] == ANT_KWARGS
    card = load_policy(trained_ant / "best.safetensors").card
    assert card.env_kwargs == ANT_KWARGS and card.obs_dim == 27  # 105 with the contact forces
    assert card.layout is not None and card.layout["env_kwargs"] == ANT_KWARGS and card.layout["base_body"] == "torso"
    res = evaluate_policy_file(trained_ant / "best.safetensors", episodes=1)  # what `qmlp eval` runs: the card's env
    assert res.episodes[0].length > 0


@pytest.mark.ros
@pytest.mark.timeout(200)
@pytest.mark.parametrize(("env", "command_interface"), ROBOT_CASES)
def test_robot_interface_lockstep_equals_eval(runs, env, command_interface):
    """`qmlp sim --interface robot` in lockstep gives `qmlp eval`'s returns: the policy node builds the observation
    from /joint_states (and /odom) with the card's layout, the bridge turns commands back into actions. With effort
    commands too: action x gear / gear is the action bit for bit (float32 actions, integer gears), measured 0.0.
    HalfCheetah's normalized run is the history test's (a history-3 Q-MLP, 3 episodes), its effort run an MLP's."""
    name = f"robot-{env}-{command_interface}"
    _, rep = parity_report(runs, name)
    assert rep["first_difference"] is None and rep["ros_lengths"] == rep["eval_lengths"]
    assert rep["max_abs_difference"] is not None and rep["max_abs_difference"] <= 1e-9
    print(f"{env} {command_interface}: largest |return difference| {rep['max_abs_difference']:.3g}")
    # --- the bag: robot topics only, every state answered by its command, analysed like a qmlp-interface bag ---
    from qmlp_ros.bag.analysis import analyze

    bag = Path(rep["bag"])
    a = analyze(bag)
    p, c = a.pairing, a.counts
    assert c.get(T.OBSERVATION, 0) == 0 and c.get(T.ACTION, 0) == 0 and c[T.JOINT_STATES] == p["observations"]
    assert p["interface"] == "robot" and p["unanswered"] == p["stale"] == p["orphans"] == 0
    # the node answers the terminal states too (it cannot tell them; the run's last may come after it was stopped)
    assert p["answered"] >= p["observations"] - 1 and p["terminal_observations"] == PARITY[name].episodes
    assert p["unstamped"] == 1  # the zero command at deactivate
    assert a.steps["watchdog"] == 0 and a.latency_ms is not None
    assert [e["return"] for e in a.episodes] == pytest.approx(rep["ros_returns"], abs=1e-9)
    rec = read_records(bag)
    assert (c.get(T.ODOM, 0) > 0) == (env == "Ant-v5")
    if env == "Ant-v5":  # the free base: one /odom per state, with its stamp
        assert {o.stamp_ns for o in rec.odoms} == {s.stamp_ns for s in rec.joint_states}


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_robot_interface_with_an_observation_history_equals_eval(runs):
    """A history-3 policy through the robot interface: the bridge marks each episode's first /joint_states
    (header.frame_id episode_start) and the robot node starts the history again there, as `qmlp eval` does at
    each reset; without the mark the history would run on across episodes and the second one would differ.
    The run is test_robot_interface_lockstep_equals_eval's HalfCheetah normalized one (3 episodes)."""
    _, rep = parity_report(runs, "robot-HalfCheetah-v5-normalized")
    assert rep["first_difference"] is None and rep["ros_lengths"] == rep["eval_lengths"]
    assert rep["ros_returns"] == pytest.approx(rep["eval_returns"], abs=1e-9)
