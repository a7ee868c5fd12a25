"""foxglove/qmlp-layout.json: Foxglove's layout format, every topic it names one the loop publishes; the README shows it
and a rendered frame."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from sim_bridge import topics as T

LAYOUT = Path(__file__).resolve().parents[1] / "foxglove" / "qmlp-layout.json"
CONTRACT = {t.name for t in T.TOPICS}


@pytest.fixture(scope="module")
def layout() -> dict:
    return json.loads(LAYOUT.read_text())


def _panels(tree) -> list[str]:
    """Panel ids of a mosaic tree (a panel id, or {first, second, direction, splitPercentage})."""
    if isinstance(tree, str):
        return [tree]
    assert set(tree) <= {"first", "second", "direction", "splitPercentage"}, tree
    assert tree["direction"] in ("row", "column") and 0 < tree.get("splitPercentage", 50) < 100
    return _panels(tree["first"]) + _panels(tree["second"])


def _topic(message_path: str) -> str:
    """The topic of a Foxglove message path: `/qmlp/step.position[0]` -> `/qmlp/step`."""
    m = re.match(r"^(/[A-Za-z0-9_/]+)", message_path)
    assert m, message_path
    return m.group(1)


def _scripts(layout: dict) -> dict[str, tuple[list[str], str]]:
    """output topic -> (inputs, source) of each user script."""
    out = {}
    for node in layout["userNodes"].values():
        src = node["sourceCode"]
        inputs = json.loads(re.search(r"export const inputs = (\[[^\]]*\]);", src).group(1))
        output = re.search(r'export const output = "([^"]+)";', src).group(1)
        assert output.startswith("/studio_script/"), output  # Foxglove's namespace for script outputs
        out[output] = (inputs, src)
    return out


def test_layout_has_foxglove_keys_and_every_panel_configured(layout):
    assert {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"} <= set(layout)
    panels = _panels(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])  # each panel in the tree has a config, and no other
    kinds = {p.split("!")[0] for p in panels}
    assert kinds == {"Plot", "RawMessages"}
    for pid, cfg in layout["configById"].items():
        if pid.startswith("Plot!"):
            assert cfg["paths"] and cfg["xAxisVal"] == "timestamp"
            for p in cfg["paths"]:
                assert p["enabled"] is True and p["timestampMethod"] in ("receiveTime", "headerStamp") and p["label"]
        else:
            assert cfg["topicPath"] and cfg["diffMethod"] in ("custom", "previous message")


def test_every_topic_it_references_is_in_the_contract(layout):
    scripts = _scripts(layout)
    for output, (inputs, _) in scripts.items():
        assert set(inputs) <= CONTRACT, (output, set(inputs) - CONTRACT)
    for pid, cfg in layout["configById"].items():
        paths = [p["value"] for p in cfg.get("paths", [])] + ([cfg["topicPath"]] if "topicPath" in cfg else [])
        for value in paths:
            topic = _topic(value)
            if topic.startswith("/studio_script/"):
                assert topic in scripts, f"{pid}: {value} is no user script's output"
                field = value[len(topic) + 1:]
                assert re.search(rf"\b{re.escape(field)}\??:", scripts[topic][1]), f"{pid}: {value}: no field {field}"
            else:
                assert topic in CONTRACT, f"{pid}: {topic} is not in sim_bridge/topics.py"


def test_plots_cover_reward_actions_latency_flags_and_raw_json_topics(layout):
    cfg = layout["configById"]
    values = {p["value"]: p["label"] for c in cfg.values() for p in c.get("paths", [])}
    # /qmlp/step values by STEP_FIELDS' order, labelled with their field names
    for value, label in values.items():
        m = re.fullmatch(r"/qmlp/step\.position\[(\d+)\]", value)
        if m:
            assert T.STEP_FIELDS[int(m.group(1))] == label
    assert "/qmlp/step.position[0]" in values  # reward
    assert any(v.startswith("/qmlp/step.effort[") for v in values)  # applied actions
    assert "/studio_script/qmlp_latency.obs_to_action_ms" in values
    assert {f"/studio_script/qmlp_flags.{f}" for f in ("late", "watchdog", "clipped", "dropped")} <= set(values)
    raw = {c["topicPath"] for c in cfg.values() if "topicPath" in c}
    assert {T.EPISODE, T.BRIDGE_STATUS, T.POLICY_STATUS} <= raw
    # the flag bits the script decodes are the contract's
    src = _scripts(layout)["/studio_script/qmlp_flags"][1]
    for name in ("LATE", "WATCHDOG", "CLIPPED", "DROPPED"):
        assert re.search(rf"flags & {getattr(T, 'FLAG_' + name)} \? 1 : 0, // FLAG_{name}", src), name
    assert f"position[{T.STEP_FIELDS.index('flags')}]" in src


def test_readme_shows_the_layout_a_rendered_frame_and_the_render_command():
    root = LAYOUT.parents[1]
    readme = (root / "README.md").read_text()
    assert "foxglove/qmlp-layout.json" in readme and "Import from file" in readme
    assert "](docs/render-halfcheetah.png)" in readme and "qmlp bag render" in readme
    png = (root / "docs" / "render-halfcheetah.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
