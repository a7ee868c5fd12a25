"""`qmlp robustness --via-ros`: cells through the closed loop, one bag each, tables from the bags."""

from __future__ import annotations

import json

import numpy as np
import pytest

from policies.arch import ActorSpec
from policies.networks import make_actor
from policies.policy_file import PolicyCard, load_policy, save_policy
from qmlp_ros.bag.analysis import analyze
from qmlp_ros.robustness_ros import LOOP_LEVELS, Cell, levels_for
from sim_bridge.core import SimCore
from sim_bridge.envs import env_info
from tests.cli_inprocess import qmlp
from training.evaluate import run_episodes
from training.metrics import relative_gain

ENV, STEPS = "HalfCheetah-v5", 60


def fake_run(d, actor: str, seed: int = 0):
    """A run directory as `qmlp train` leaves it, as far as robustness reads it."""
    d.mkdir()
    info = env_info(ENV)
    spec = ActorSpec.build(actor, info.obs_dim, info.act_dim, 32, kappa=1.0 if actor == "qmlp" else None)
    net = make_actor(spec, info.action_low, info.action_high, seed=seed + (actor == "qmlp"))
    save_policy(d / "best.safetensors", PolicyCard(ENV, spec, info.action_low, info.action_high, seed=seed),
                net.state_dict())
    (d / "config.json").write_text(json.dumps({"env": ENV, "algo": "td3", "actor": actor, "seed": seed}))
    return d


def test_levels_and_cells():
    assert levels_for(["action"])["action"] == (0.05, 0.1, 0.15, 0.2, 0.25)
    assert levels_for(["obs", "drop"], 1) == {"obs": (0.01,), "drop": (0.05,)}
    assert set(LOOP_LEVELS) == {"action", "obs", "obs_latency", "action_latency", "drop", "dynamics"}
    dyn = Cell("r", "p", ENV, "td3", "mlp", 0, "dynamics", 0.2)
    assert dyn.perturbations() == {"mass_scale": [0.8, 1.2], "friction_scale": [0.8, 1.2]}
    assert dyn.name == "dynamics-0.2"
    with pytest.raises(ValueError, match="unknown perturbation kind 'wind'"):
        levels_for(["wind"])
    c = Cell("r", "p", ENV, "td3", "mlp", 0, "obs_latency", 2.0)
    assert c.perturbations() == {"obs_latency_steps": 2} and isinstance(c.perturbations()["obs_latency_steps"], int)
    assert c.name == "obs_latency-2"
    assert Cell("r", "p", ENV, "td3", "mlp", 0, "none", 0.0).perturbations() == {}


@pytest.mark.ros
@pytest.mark.timeout(200)
def test_via_ros_tables_from_bags(ros_domain, tmp_path, monkeypatch):
    """`qmlp robustness --via-ros` (run in this process: its cells' loops are processes of their own) on two
    runs: one bag per cell whose returns are the table's, the in-process returns where the cell has no latency,
    the gain rows from the bags' returns, and the Markdown's tables."""
    runs = [fake_run(tmp_path / "mlp", "mlp"), fake_run(tmp_path / "qmlp", "qmlp")]
    out = tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    rc, stdout, stderr = qmlp("robustness", "--via-ros", *map(str, runs), "--kinds", "action,obs_latency",
                              "--levels", "1", "--episodes", "1", "--max-episode-steps", str(STEPS), "--out",
                              str(out), "--json")
    assert rc == 0, stdout[-3000:] + stderr[-3000:]
    res = json.loads(stdout)
    cells = {(c["cell"]["actor"], c["cell"]["kind"], c["cell"]["level"]): c for c in res["cells"]}
    assert set(cells) == {(a, k, lv) for a in ("mlp", "qmlp") for k, lv in
                          (("none", 0.0), ("action", 0.05), ("obs_latency", 1.0))}
    for (actor, kind, level), c in cells.items():
        a = analyze(c["bag"])  # one bag per cell; the table's returns are the bag's
        assert [e["return"] for e in a.episodes] == pytest.approx(c["evaluation"]["returns"], abs=1e-12)
        assert a.run["env"] == ENV and c["watchdog"] == 0 and len(c["lengths"]) == 1
        if kind == "obs_latency":
            assert a.records.metadata["perturbations"] == {"obs_latency_steps": 1}  # the cell, in the bag
            continue
        # noise-free and action-noise cells: the very returns of in-process evaluation
        core = SimCore(ENV, action_noise=level, env_kwargs={"max_episode_steps": STEPS})
        try:
            ref = run_episodes(load_policy(out / "policies" / f"{ENV}-td3-{actor}-s0.safetensors").numpy_actor(),
                               core, 1, seed=0)
        finally:
            core.close()
        np.testing.assert_allclose(c["evaluation"]["returns"], ref.returns, atol=1e-9)
    # the gain rows: training.robustness's arithmetic on the bags' returns
    (row,) = res["gains"]["action"]
    assert row["levels"] == [0.0, 0.05]
    q, m = cells[("qmlp", "action", 0.05)], cells[("mlp", "action", 0.05)]
    assert row["per_env"][ENV][1] == pytest.approx(relative_gain(q["evaluation"]["mean_return"],
                                                                 m["evaluation"]["mean_return"]))
    (lat,) = res["gains"]["obs_latency"]
    assert lat["levels"] == [0.0, 1.0]
    md = (out / "robustness.md").read_text()
    assert "# Robustness through the ROS loop" in md and "## Table III: action noise" in md
    assert "## observation latency (env steps)" in md and "| MLP vs Q-MLP | none | 1 |" in md
    assert "## Loop health per cell" in md
