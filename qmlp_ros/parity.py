"""Sim-to-sim parity: the ROS loop in lockstep gives what in-process evaluation gives.

The promise (issue 7): `qmlp sim` in lockstep with no perturbations yields the same
per-episode returns as `qmlp eval` for the same policy and seed, to float tolerance. Both
run the same `SimCore` (sim_bridge/core.py) and the same `NumpyActor`, episode i seeded
`seed + i`; what differs is only the path of the numbers: observations and actions through
DDS as float64 arrays, the action answered by stamp.

    report = check_parity(ParityConfig("runs/x/best.safetensors", episodes=3))
    report.ok, report.ros_returns, report.eval_returns
    report.first_difference       # None, or where the bag first departs from an in-process replay
    print(report.render())

How the first difference is found (`first_difference`): the bag's records are replayed
in-process, episode by episode: reset a core with the episode's seed and compare the reset
observation with the recorded one; then for each recorded step k compare, in this order,
the action the policy gives for the replayed observation with the recorded applied action,
the step's flags (a watchdog, clipped or dropped step is a difference of its own), the
reward, terminated and truncated, and the observation after the step with the recorded
observation stamped with the step. The first value outside tolerance is reported as
(episode, step, what, component, ROS value, in-process value); step 0 is the reset
observation.

With `interface robot` (the bridge plays the robot: the policy node reads /joint_states and /odom
and answers on /effort_controller/commands) the promise is the same, and the recorded observation
is the one the policy node built: the policy's layout (policies.layout) applied to the recorded
/joint_states and /odom of that stamp. The env is made with the card's `env_kwargs` on both sides.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policies.history import reset_policy
from sim_bridge import topics as T
from sim_bridge.core import SimCore, episode_seed

from .bag.analysis import RunRecords, infer_dt_ns, read_records, split_episodes

ATOL = 1e-9
"""absolute tolerance of parity (returns, observations, actions, rewards)"""
RTOL = 1e-12
"""relative tolerance on top of ATOL (returns of thousands)"""


@dataclass(frozen=True)
class ParityConfig:
    policy: str
    """policy file (.safetensors)"""
    env: str | None = None
    """Gymnasium env id (default: the env on the policy's card)"""
    episodes: int = 3
    """episodes on each side; episode i is seeded seed + i"""
    seed: int = 0
    max_episode_steps: int = 0
    """time limit per episode, 0 = the env's own"""
    bag: str | None = None
    """where the ROS run's bag goes (default: a temporary directory, removed afterwards)"""
    atol: float = ATOL
    rtol: float = RTOL
    timeout: float = 900.0
    """seconds before the ROS run counts as failed"""
    interface: str = "qmlp"
    """the loop's topics: `qmlp` (/qmlp/observation, /qmlp/action) or `robot` (/joint_states, /odom,
    /effort_controller/commands; the bridge's and the policy node's interface robot)"""
    command_interface: str = "effort"
    """interface robot: `effort` (action x gear; the bridge divides by the gear) or `normalized` commands"""


@dataclass(frozen=True)
class Difference:
    """The first place where the ROS run departs from the in-process replay."""

    episode: int
    step: int
    """0: the reset observation; k: step k of the episode (from 1)"""
    what: str
    """observation, action, flags, reward, terminated, truncated, episode_end, missing_record,
    missing_observation, missing_episode"""
    index: int | None = None
    """component of the observation or action vector"""
    ros: float | None = None
    in_process: float | None = None
    note: str = ""

    def describe(self) -> str:
        where = f"episode {self.episode}, " + ("reset observation" if self.step == 0 and self.what == "observation"
                                               else f"step {self.step}")
        comp = f" component {self.index}" if self.index is not None else ""
        vals = ""
        if self.ros is not None or self.in_process is not None:
            vals = f": ROS {_num(self.ros)}, in-process {_num(self.in_process)}"
            if self.ros is not None and self.in_process is not None:
                vals += f" (|diff| {abs(self.ros - self.in_process):.3g})"
        return f"{where}: {self.what}{comp} differs{vals}" + (f"; {self.note}" if self.note else "")


@dataclass
class ParityReport:
    env: str
    policy: str
    seed: int
    episodes: int
    ros_returns: list[float | None]
    """per episode, from the bridge's end events (what `qmlp sim` prints); None if not reported"""
    eval_returns: list[float]
    """per episode, from in-process evaluation (`training.evaluate.run_episodes`, what `qmlp eval` runs)"""
    ros_lengths: list[int | None]
    eval_lengths: list[int]
    mismatched_episodes: list[int]
    first_difference: Difference | None
    sim_failures: list[str]
    bag: str | None
    steps_per_s: float | None = None
    atol: float = ATOL
    rtol: float = RTOL
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.mismatched_episodes or self.first_difference or self.sim_failures)

    @property
    def max_abs_difference(self) -> float | None:
        d = [abs(a - b) for a, b in zip(self.ros_returns, self.eval_returns, strict=True) if a is not None]
        return max(d) if d else None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ok"] = self.ok
        d["max_abs_difference"] = self.max_abs_difference
        d["first_difference"] = None if self.first_difference is None else (
            asdict(self.first_difference) | {"description": self.first_difference.describe()})
        return d

    def render(self) -> str:
        L = [f"parity: {self.policy} on {self.env}, {self.episodes} episodes from seed {self.seed} "
             f"(tolerance abs {self.atol:g}, rel {self.rtol:g})"]
        L.append(f"  {'episode':>7}  {'seed':>5}  {'ROS return':>16}  {'eval return':>16}  {'ROS len':>7}  "
                 f"{'eval len':>8}")
        for i, (rr, er) in enumerate(zip(self.ros_returns, self.eval_returns, strict=True)):
            mark = "  <- differs" if i in self.mismatched_episodes else ""
            L.append(f"  {i:>7}  {episode_seed(self.seed, i):>5}  {_num(rr):>16}  {_num(er):>16}  "
                     f"{_num(self.ros_lengths[i]):>7}  {self.eval_lengths[i]:>8}{mark}")
        if self.max_abs_difference is not None:
            L.append(f"  largest |return difference|: {self.max_abs_difference:.3g}")
        if self.steps_per_s:
            L.append(f"  ROS loop: {self.steps_per_s:,.0f} steps/s")
        for f in self.sim_failures:
            L.append(f"  ROS run failed: {f}")
        for n in self.notes:
            L.append(f"  note: {n}")
        if self.first_difference:
            L.append(f"  first difference (bag vs in-process replay): {self.first_difference.describe()}")
        L.append("PARITY" if self.ok else "NO PARITY")
        return "\n".join(L)


def _num(x: float | int | None) -> str:
    if x is None:
        return "-"
    if isinstance(x, int):
        return str(x)
    return f"{x:.10g}"


# --- the comparisons (pure) -------------------------------------------------------------------
def close(a: float, b: float, atol: float = ATOL, rtol: float = RTOL) -> bool:
    return math.isclose(a, b, rel_tol=rtol, abs_tol=atol)


def mismatched(ros: Sequence[float | None], ref: Sequence[float], atol: float = ATOL,
               rtol: float = RTOL) -> list[int]:
    """Episodes whose ROS return is missing or differs from the reference beyond tolerance."""
    out = []
    for i, r in enumerate(ref):
        x = ros[i] if i < len(ros) else None
        if x is None or not close(x, r, atol, rtol):
            out.append(i)
    return out


def _first_component(ros: Sequence[float], ref: np.ndarray, atol: float, rtol: float) -> int | None:
    """Index of the first component outside tolerance (or -1 for a length mismatch), None if all agree."""
    if len(ros) != len(ref):
        return -1
    for i, (a, b) in enumerate(zip(ros, ref.tolist(), strict=True)):
        if not close(a, b, atol, rtol):
            return i
    return None


def robot_observations(rec: RunRecords, layout) -> dict[int, Sequence[float]]:
    """A robot-interface bag's observations by stamp: `layout` (policies.layout.ObservationLayout) applied to
    each recorded /joint_states and the /odom of its stamp, as the policy node builds them. A state the
    layout cannot read is left out (the replay then names it a missing observation)."""
    from policies.layout import ObservationInputError, OdomState

    build = layout.builder()
    odom = {o.stamp_ns: o.values for o in rec.odoms}
    out: dict[int, Sequence[float]] = {}
    for js in rec.joint_states:
        o = odom.get(js.stamp_ns)
        state = None if o is None else OdomState((o[0], o[1], o[2]), (o[3], o[4], o[5], o[6]), (o[7], o[8], o[9]),
                                                 (o[10], o[11], o[12]))
        try:
            out[js.stamp_ns] = build(js.names, js.position, js.velocity, state).tolist()
        except ObservationInputError:
            continue
    return out


def first_difference(rec: RunRecords, act: Callable[[np.ndarray], np.ndarray], core: SimCore, seed: int,
                     episodes: int | None = None, atol: float = ATOL, rtol: float = RTOL,
                     layout=None) -> Difference | None:
    """Replay the bag's episodes in-process (module docstring) and return the first difference, or None.

    `core` must be built as the bridge built its own (same env and time limit, no perturbations);
    the bag's episode index e is replayed with seed `seed + e`, as the bridge seeds it. A robot-interface
    bag needs the policy's `layout` (its observations are built from the recorded states).
    """
    steps = sorted(rec.steps, key=lambda s: s.stamp_ns)
    if rec.interface == "robot":
        if layout is None:
            raise ValueError("a robot-interface bag needs the policy's layout to rebuild its observations")
        obs_by_stamp = robot_observations(rec, layout)
    else:
        obs_by_stamp = {o.stamp_ns: o.values for o in rec.observations}
    dt = infer_dt_ns(steps)
    groups = split_episodes(steps)
    seen = {g[0].episode for g in groups}
    for e in range(episodes or 0):
        if e not in seen:
            return Difference(e, 0, "missing_episode", note="the bag holds no step of this episode")
    if dt is None:
        return Difference(0, 0, "missing_record", note=f"too few {T.STEP} records in the bag to tell the sim step")

    def diff_vec(e: int, k: int, what: str, ros: Sequence[float], ref: np.ndarray) -> Difference | None:
        i = _first_component(ros, ref, atol, rtol)
        if i is None:
            return None
        if i < 0:
            return Difference(e, k, what, note=f"ROS has {len(ros)} values, in-process {len(ref)}")
        return Difference(e, k, what, i, float(ros[i]), float(ref[i]))

    for g in groups:
        e = g[0].episode
        start_ns = g[0].stamp_ns - g[0].step * dt
        obs = core.reset(seed=episode_seed(seed, e))
        reset_policy(act)  # a history policy starts again, as the policy node does at the episode's first observation
        recorded = obs_by_stamp.get(start_ns)
        if recorded is None:
            return Difference(e, 0, "missing_observation", note="the reset observation is not in the bag")
        if d := diff_vec(e, 0, "observation", recorded, obs):
            return d
        for k, s in enumerate(g, start=1):
            if s.step != k:
                return Difference(e, k, "missing_record", note=f"the next record in the bag is step {s.step}")
            a = np.asarray(act(obs))
            if d := diff_vec(e, k, "action", s.action, a.astype(np.float64)):
                return d
            if s.flags:
                names = [n for n, f in (("late", T.FLAG_LATE), ("watchdog", T.FLAG_WATCHDOG),
                                        ("clipped", T.FLAG_CLIPPED), ("dropped", T.FLAG_DROPPED)) if s.flags & f]
                return Difference(e, k, "flags", ros=float(s.flags), in_process=0.0,
                                  note="the bridge flagged this step " + ", ".join(names))
            r = core.step(a)
            if not close(s.reward, r.reward, atol, rtol):
                return Difference(e, k, "reward", ros=s.reward, in_process=r.reward)
            for what, ros_v, ref_v in (("terminated", s.terminated, r.terminated),
                                       ("truncated", s.truncated, r.truncated)):
                if ros_v != ref_v:
                    return Difference(e, k, what, ros=float(ros_v), in_process=float(ref_v))
            recorded = obs_by_stamp.get(s.stamp_ns)
            if recorded is None:
                return Difference(e, k, "missing_observation", note="the observation after this step is not in the bag")
            if d := diff_vec(e, k, "observation", recorded, r.obs):
                return d
            obs = r.obs
        if not core.done and g is not groups[-1]:
            return Difference(e, len(g), "episode_end", note="the bag's episode ended here, the in-process one did not")
    return None


# --- the whole check -----------------------------------------------------------------------------
def check_parity(cfg: ParityConfig) -> ParityReport:
    """Run the ROS loop (lockstep, recorded, no perturbations) and in-process evaluation; compare."""
    from policies.policy_file import load_policy
    from sim_bridge.envs import env_info
    from training.evaluate import run_episodes

    from .launcher import SimConfig, bridge_config, run_sim

    card = load_policy(cfg.policy).card
    env = cfg.env or card.env_id
    options = dict(card.env_kwargs or {}) if card.env_id == env else {}  # the env the policy was trained on
    info = env_info(env, options)
    pol = load_policy(cfg.policy, obs_dim=info.obs_dim, act_dim=info.act_dim, env_id=env)
    env_kwargs = options | ({"max_episode_steps": cfg.max_episode_steps} if cfg.max_episode_steps else {})
    robot = cfg.interface == "robot"

    def make_core() -> SimCore:  # as the bridge makes its own
        return SimCore(env, env_kwargs=env_kwargs or None)

    # --- in-process: exactly what `qmlp eval` runs --------------------------------------------
    core = make_core()
    try:
        ref = run_episodes(pol.policy(), core, cfg.episodes, cfg.seed)
    finally:
        core.close()

    # --- the ROS loop, recorded -------------------------------------------------------------------
    with tempfile.TemporaryDirectory(prefix="qmlp-parity-") as tmp:
        bag = cfg.bag or str(Path(tmp) / "bag")
        bridge = bridge_config(episodes=cfg.episodes, mode="lockstep", seed=cfg.seed, interface=cfg.interface,
                               command_interface=cfg.command_interface)
        res = run_sim(SimConfig(env=env, policy=str(Path(cfg.policy).resolve()), bridge=bridge,
                                bag=bag, max_episode_steps=cfg.max_episode_steps, env_kwargs=options,
                                timeout=cfg.timeout, log_dir=str(Path(tmp) / "logs")),
                      meta={"policy_sha256": pol.sha256, "purpose": "check-parity"})
        by_ep = {int(e["episode"]): e for e in res.episodes}
        ros_returns = [by_ep[i]["return"] if i in by_ep else None for i in range(cfg.episodes)]
        ros_lengths = [by_ep[i]["length"] if i in by_ep else None for i in range(cfg.episodes)]
        report = ParityReport(env, str(cfg.policy), cfg.seed, cfg.episodes, ros_returns,
                              [float(x) for x in ref.returns], ros_lengths, [e.length for e in ref.episodes],
                              mismatched(ros_returns, ref.returns.tolist(), cfg.atol, cfg.rtol), None,
                              list(res.failures), cfg.bag, res.steps_per_s, cfg.atol, cfg.rtol)
        # --- where they depart: the bag against an in-process replay ------------------------------
        if (Path(bag) / "metadata.yaml").exists() or any(Path(bag).glob("*.mcap")):
            rec = read_records(bag)
            core = make_core()
            layout = None
            if robot:
                from sim_bridge.layouts import policy_layout

                layout = policy_layout(pol.card)[0]
            try:
                report.first_difference = first_difference(rec, pol.policy(), core, cfg.seed, cfg.episodes,
                                                           cfg.atol, cfg.rtol, layout=layout)
            finally:
                core.close()
            bag_returns = _bag_returns(rec)
            bad = [i for i, r in enumerate(ros_returns) if r is not None and i in bag_returns
                   and not close(bag_returns[i], r, cfg.atol, cfg.rtol)]
            if bad:
                report.notes.append(f"episodes {bad}: the bridge's end event disagrees with the recorded rewards")
        else:
            report.notes.append(f"no bag at {bag}: the replay could not run")
    return report


def _bag_returns(rec: RunRecords) -> dict[int, float]:
    groups = split_episodes(sorted(rec.steps, key=lambda s: s.stamp_ns))
    return {g[0].episode: float(sum(s.reward for s in g)) for g in groups}
