"""scripts/robustness_report.py: ROBUSTNESS.md from the loop's cells (issue 17), on whatever policies are shipped."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from policies.shipped import SHIPPED_DIR

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("robustness_report", ROOT / "scripts" / "robustness_report.py")
assert spec and spec.loader
rr = importlib.util.module_from_spec(spec)
spec.loader.exec_module(rr)


def cells(policy: str, none: float, obs1: float, obs2: float, act1: float, dyn: float) -> list[dict]:
    out = [{"policy": policy, "kind": "none", "level": 0.0, "mean": none, "std": 10.0}]
    for kind, level, v in (("obs_latency", 1.0, obs1), ("obs_latency", 2.0, obs2), ("action_latency", 1.0, act1),
                           ("dynamics", 0.2, dyn)):
        out.append({"policy": policy, "kind": kind, "level": level, "mean": v, "std": 10.0})
    return out


def data(names: list[str]) -> dict:
    figures = {"HalfCheetah-v5-td3-qmlp": (6000, 1320, -500, 1200, 4500),
               "HalfCheetah-v5-td3-mlp": (5000, 1500, 0, 1500, 4000),
               "HalfCheetah-v5-td3-qmlp-robust": (5500, 5000, 4000, 4800, 5200),
               "HalfCheetah-v5-td3-mlp-robust": (4500, 3000, 2000, 3000, 4000)}
    policies = {n: {"obs_history": 3 if "robust" in n else 1, "command": f"./qmlp train ... # {n}",
                    "train_perturbations": {"obs_latency_steps": [0, 2]} if "robust" in n else {}} for n in names}
    return {"env": "HalfCheetah-v5", "episodes": 10, "seed": 50_000, "max_episode_steps": 0,
            "policies": policies, "cells": [c for n in names for c in cells(n, *figures[n])]}


def test_all_four_policies_give_the_table_the_targets_and_the_verdict(tmp_path):
    text = rr.write(data(list(rr.POLICIES)), tmp_path / "ROBUSTNESS.md", tmp_path / "plots", "cmd")
    assert (tmp_path / "ROBUSTNESS.md").read_text() == text
    assert "| HalfCheetah-v5-td3-qmlp-robust | obs_latency 0-2; history 3 | 5,500 (10) | 5,000 (10), 91 % |" in text
    assert "| HalfCheetah-v5-td3-qmlp | nominal | 6,000 (10) | 1,320 (10), 22 % |" in text
    assert "keeps >= 80% of its nominal return | 91 % | **met** |" in text
    assert "nominal return >= 5,000 | 5,500 | **met** |" in text
    # Q-MLP: ((5000-1320) + (4000+500) + (4800-1200)) / 3 / 6000 = 65 %; MLP: (1500 + 2000 + 1500) / 3 / 5000 = 33 %
    assert "| Q-MLP | 65 % |" in text and "| MLP | 33 % |" in text
    assert "**the Q-MLP gains more from robust training under delay** (65 % against 33 %" in text
    assert len(list((tmp_path / "plots").glob("robustness-ros-*.png"))) == 4


def test_a_candidate_not_shipped_is_measured_and_says_so(tmp_path):
    d = data(list(rr.POLICIES))
    d["policies"]["HalfCheetah-v5-td3-mlp-robust"]["shipped"] = False
    text = rr.write(d, tmp_path / "R.md", tmp_path, "cmd")
    assert "| HalfCheetah-v5-td3-mlp-robust (candidate, not shipped) | obs_latency 0-2; history 3 |" in text
    assert "| HalfCheetah-v5-td3-qmlp-robust | obs_latency 0-2; history 3 |" in text


def test_without_the_robust_policies_the_rows_and_verdict_say_pending(tmp_path):
    text = rr.write(data(["HalfCheetah-v5-td3-qmlp", "HalfCheetah-v5-td3-mlp"]), tmp_path / "R.md", tmp_path, "cmd")
    assert "| HalfCheetah-v5-td3-qmlp-robust | _not shipped yet_ |" in text
    assert "pending (the robust Q-MLP is not shipped yet)" in text
    assert "| **verdict** | pending: it needs the nominal and the robust policy of both actors |" in text


@pytest.mark.ros
@pytest.mark.timeout(600)
def test_the_generator_runs_through_the_loop_on_the_shipped_policies(ros_domain, tmp_path):
    """The real thing, cut short: one level per kind, one 40-step episode per cell, on every shipped policy
    of the four (the nominal ones at least; the robust ones once they are shipped). Not the candidates
    (--no-candidates): the same code path on other files, which doubled the test's time."""
    have = rr.shipped(candidates=None)
    assert SHIPPED_DIR / "HalfCheetah-v5-td3-qmlp.safetensors" in have
    assert rr.main(["--no-candidates", "--episodes", "1", "--levels", "1", "--max-episode-steps", "40",
                    "--out", str(tmp_path / "R.md"),
                    "--json", str(tmp_path / "ros.json"), "--plots", str(tmp_path / "plots"),
                    "--bags", str(tmp_path / "bags"), "--lock", ""]) == 0
    text = (tmp_path / "R.md").read_text()
    for p in have:
        assert f"| {p.stem}" in text
        assert (tmp_path / "plots" / f"robustness-ros-{p.stem}.png").is_file()
    assert "episodes cut at 40 steps" in text and "obs latency 1 step" in text and "mass, friction ± 0.1" in text
    again = rr.main(["--from-json", "--json", str(tmp_path / "ros.json"), "--out", str(tmp_path / "R2.md"),
                     "--plots", str(tmp_path / "plots")])
    assert again == 0 and (tmp_path / "R2.md").read_text() == text
