"""The policy node's robot-mode rules without DDS (qmlp_ros.robot_interface, sim_bridge.diagnostics):
state assembly by stamp, rejections by kind, the age rule, the timer schedule, commands, and the
diagnostics levels; and the parameter and topic tables the README and the node docstring show."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from policies.layout import OdomState
from qmlp_ros.robot_interface import (
    RobotControl,
    StateAssembler,
    StateRejected,
    TickSchedule,
    check_param,
    command_values,
    judge_age,
    params_markdown_table,
    same_layout,
)
from sim_bridge import diagnostics as D
from sim_bridge.layouts import layout_for
from sim_bridge.topics import robot_markdown_table

ROOT = Path(__file__).resolve().parents[1]
MS = 1_000_000
ANT = ("Ant-v5", {"include_cfrc_ext_in_observation": False})


@pytest.fixture(scope="module")
def cheetah():
    return layout_for("HalfCheetah-v5")


@pytest.fixture(scope="module")
def ant():
    return layout_for(*ANT)


def js(layout, value=0.1, extra=("camera_pan",)):
    """A shuffled joint state with an extra joint: (names, position, velocity)."""
    names = list(reversed(layout.joints)) + list(extra)
    n = len(names)
    return names, np.full(n, value), np.full(n, -value)


ODOM = OdomState((0.0, 0.0, 0.55), (0.0, 0.0, 0.0, 1.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.2))


# --- state assembly ------------------------------------------------------------------------------
def test_planar_state_is_each_joint_state_by_name(cheetah):
    a = StateAssembler(cheetah)
    names, pos, vel = js(cheetah)
    pos[names.index("bthigh")] = 0.7
    s = a.joint_states(100, names, pos, vel, 1.0)
    assert s is not None and s.stamp_ns == 100 and s.obs.shape == (17,)
    assert s.obs[cheetah.observation.index(next(t for t in cheetah.observation
                                                 if t.source == "joint_states.position[bthigh]"))] == 0.7
    with pytest.raises(StateRejected) as e:
        a.joint_states(100, names, pos, vel, 1.0)
    assert e.value.kind == "out_of_order"
    with pytest.raises(StateRejected) as e:
        a.joint_states(99, names, pos, vel, 1.0)
    assert e.value.kind == "out_of_order" and "not newer" in str(e.value)
    assert a.joint_states(101, names, pos, vel, 1.0) is not None


@pytest.mark.parametrize(("mutate", "kind"), [
    (lambda n, p, v: (n[1:], p[1:], v[1:]), "missing_joint"),
    (lambda n, p, v: (n, p[:-1], v), "length"),
    (lambda n, p, v: (n, np.where(np.array(n) == "bthigh", np.nan, p), v), "non_finite"),
    (lambda n, p, v: (n, np.where(np.array(n) == "rootx", np.nan, p), v), None),  # rootx's position is not read
    (lambda n, p, v: ([*n[:-1], n[0]], p, v), "duplicate_joint"),
])
def test_bad_joint_states_are_rejected_by_kind(cheetah, mutate, kind):
    a = StateAssembler(cheetah)
    if kind is None:
        assert a.joint_states(5, *mutate(*js(cheetah)), 0.0) is not None
        return
    with pytest.raises(StateRejected) as e:
        a.joint_states(5, *mutate(*js(cheetah)), 0.0)
    assert e.value.kind == kind
    assert a.joint_states(6, *js(cheetah), 0.0) is not None, "a good state after a bad one is used"


def test_free_base_pairs_joint_states_and_odom_by_stamp(ant):
    a = StateAssembler(ant)
    assert a.joint_states(10, *js(ant), 0.0) is None  # waits for its odom
    s = a.odom(10, ODOM, 0.5)
    assert s is not None and s.stamp_ns == 10 and s.received_s == 0.5 and s.obs.shape == (ant.obs_dim,)
    assert a.odom(20, ODOM, 0.0) is None  # odom first: waits for its joint state
    assert a.joint_states(20, *js(ant), 0.0) is not None
    # a joint state whose odom never comes is replaced, counted unpaired, never paired with another stamp
    assert a.joint_states(30, *js(ant), 0.0) is None
    assert a.odom(31, ODOM, 0.0) is None
    assert a.unpaired == 0
    assert a.joint_states(31, *js(ant), 0.0) is not None
    assert a.unpaired == 1  # the joint state of 30
    with pytest.raises(StateRejected) as e:
        a.odom(30, ODOM, 0.0)
    assert e.value.kind == "out_of_order"


def test_free_base_bad_odom(ant):
    a = StateAssembler(ant)
    a.joint_states(1, *js(ant), 0.0)
    with pytest.raises(StateRejected) as e:
        a.odom(1, ODOM._replace(orientation_xyzw=(0.0, 0.0, 0.0, 0.0)), 0.0)
    assert e.value.kind == "bad_quaternion"
    a.joint_states(2, *js(ant), 0.0)
    with pytest.raises(StateRejected) as e:
        a.odom(2, ODOM._replace(linear=(np.nan, 0.0, 0.0)), 0.0)
    assert e.value.kind == "non_finite"


# --- age, timing, commands ---------------------------------------------------------------------------
def test_age_rule():
    assert judge_age(1000 * MS, 1050 * MS, 100 * MS) is None
    assert judge_age(1000 * MS, 1100 * MS, 100 * MS) is None  # exactly max_state_age_s old: still used
    kind, msg = judge_age(1000 * MS, 1101 * MS, 100 * MS)
    assert kind == "stale" and "0.101 s old" in msg
    kind, msg = judge_age(2000 * MS, 1000 * MS, 100 * MS)
    assert kind == "clock_mismatch" and "use_sim_time" in msg
    assert judge_age(1050 * MS, 1000 * MS, 100 * MS) is None  # a little ahead: a clock not yet caught up


def test_tick_schedule_is_absolute_and_skips_missed_periods():
    s = TickSchedule(10 * MS)
    assert s.due(0) and s.lateness_ns == 0
    assert not s.due(9 * MS) and s.wait_ns(9 * MS) == 1 * MS
    assert s.due(12 * MS) and s.lateness_ns == 2 * MS
    assert s.due(20 * MS) and s.lateness_ns == 0, "the schedule does not drift with a late tick"
    assert s.due(55 * MS) and s.missed == 2 and s.lateness_ns == 5 * MS  # ticks of 30 and 40 skipped
    assert not s.due(59 * MS) and s.due(60 * MS)
    with pytest.raises(ValueError):
        TickSchedule(0)


def test_commands_effort_is_action_times_gear(cheetah):
    a = np.array([0.5, -1.0, 0.25, 0.0, 1.0, -0.5], dtype=np.float32)
    np.testing.assert_array_equal(command_values(a, cheetah.gears, "effort"), a.astype(np.float64) * cheetah.gears)
    np.testing.assert_array_equal(cheetah.gears, [120, 90, 60, 120, 60, 30])
    np.testing.assert_array_equal(command_values(a, cheetah.gears, "normalized"), a.astype(np.float64))
    with pytest.raises(ValueError, match="got 'position'"):
        command_values(a, cheetah.gears, "position")


def test_on_state_control_acts_on_fresh_states_and_counts_the_rest(cheetah):
    c = RobotControl(cheetah, "on_state", 0.1)
    now = 10_000 * MS
    assert c.joint_states(now - 5 * MS, *js(cheetah), now, 0.0).state is not None
    out = c.joint_states(now - 500 * MS, *js(cheetah), now, 0.0)
    assert out.state is None and out.problem[0] == "rejected_out_of_order"
    out = c.joint_states(now + 1, *js(cheetah), now + 300 * MS, 0.0)
    assert out.state is None and out.problem[0] == "withheld_stale"
    out = c.joint_states(now + 10_000 * MS, *js(cheetah), now + 300 * MS, 0.0)
    assert out.state is None and out.problem[0] == "withheld_clock_mismatch"
    out = c.joint_states(now + 2 * MS, *js(cheetah), now + 2 * MS, 0.0)
    assert out.state is not None, "a state ahead of the clock does not make later ones out of order"
    out = c.joint_states(now + 3 * MS, *js(cheetah, np.nan), now + 3 * MS, 0.0)
    assert out.problem[0] == "rejected_non_finite"
    c.set_max_state_age(1.0)
    assert c.joint_states(now + 4 * MS, *js(cheetah), now + 800 * MS, 0.0).state is not None
    assert {k: v for k, v in c.counts.items() if v} == {
        "joint_states": 7, "states": 5, "rejected_out_of_order": 1, "withheld_stale": 1,
        "withheld_clock_mismatch": 1, "rejected_non_finite": 1}


def test_timer_control_acts_on_the_latest_state_each_period(cheetah):
    c = RobotControl(cheetah, "timer", 0.1)
    assert c.period_s == cheetah.dt == pytest.approx(0.05)
    assert c.schedule.due(0)
    assert c.tick(0).problem[0] == "withheld_no_state"
    assert c.joint_states(10 * MS, *js(cheetah), 10 * MS, 0.0).state is None  # kept, not answered
    c.joint_states(20 * MS, *js(cheetah, 0.2), 20 * MS, 0.0)
    assert not c.schedule.due(49 * MS) and c.schedule.due(50 * MS)
    s = c.tick(50 * MS).state
    assert s is not None and s.stamp_ns == 20 * MS, "the latest complete state"
    assert c.schedule.due(100 * MS) and c.tick(100 * MS).state.stamp_ns == 20 * MS
    assert c.counts["reused_states"] == 1
    assert c.joint_states(10_000 * MS, *js(cheetah), 100 * MS, 0.0).problem[0] == "withheld_clock_mismatch"
    assert c.schedule.due(150 * MS)
    assert c.tick(150 * MS).problem[0] == "withheld_stale"  # 130 ms old, max 100; the future one never became latest
    assert c.counts["ticks"] == 4 and c.counts["withheld_stale"] == 1 and c.counts["withheld_no_state"] == 1
    assert c.joint_states(140 * MS, *js(cheetah), 150 * MS, 0.0).problem is None
    assert RobotControl(cheetah, "timer", 0.1, control_period_s=0.005).period_s == 0.005


def test_recheck_withholds_a_state_that_went_stale_while_its_command_was_made(cheetah):
    """A graph change can freeze the node between the tick's age check and the publish (DDS holding the
    process, see README "Graph changes"): the age is judged again right before the command goes out."""
    c = RobotControl(cheetah, "timer", 0.1)
    assert c.schedule.due(0)
    c.joint_states(10 * MS, *js(cheetah), 10 * MS, 0.0)
    assert c.schedule.due(50 * MS)
    s = c.tick(50 * MS).state
    assert s is not None and c.recheck(s, 60 * MS).state is s  # 50 ms old: still fresh
    out = c.recheck(s, 450 * MS)  # held up 400 ms after the tick
    assert out.state is None and out.problem[0] == "withheld_stale"
    assert c.counts["withheld_stale"] == 1 and c.counts["stale_at_send"] == 1


def test_swap_layout_must_match(cheetah, ant):
    assert same_layout(cheetah, layout_for("HalfCheetah-v5")) is None
    assert "17 observation" in same_layout(ant, cheetah)
    hopper, walker = layout_for("Hopper-v5"), layout_for("Walker2d-v5")
    assert "observation" in same_layout(walker, layout_for("Walker2d-v5", {"exclude_current_positions_from_observation": False}))
    assert same_layout(hopper, hopper) is None


def test_param_checks_say_expected_and_got():
    assert check_param("control_mode", "timer") is None
    assert check_param("control_mode", "fast") == "control_mode must be one of on_state, timer, got 'fast'"
    assert "got -1.0" in check_param("max_state_age_s", -1.0)
    assert "got 0.0" in check_param("max_state_age_s", 0.0)
    assert check_param("control_period_s", 0.0) is None


# --- diagnostics -----------------------------------------------------------------------------------------
def test_diagnostics_levels_rates_and_values():
    r = D.Reporter("policy_node: policy", "states", "commands", ["rejected_length", "withheld_stale"])
    counts = {"states": 0, "commands": 0, "rejected_length": 0, "withheld_stale": 0}
    first = r.report(0.0, "active", True, counts)
    assert first.level == D.OK and ("state", "active") in first.values
    counts |= {"states": 100, "commands": 100}
    ok = r.report(1.0, "active", True, counts, {"control_mode": "on_state"}, {"latency_ms": {"p50": 0.2, "p99": 0.9}})
    assert ok.level == D.OK and ok.message == "active, 100 commands/s"
    vals = dict(ok.values)
    assert vals["states_per_s"] == "100.0" and vals["commands"] == "100" and vals["latency_ms_p99"] == "0.900"
    assert vals["control_mode"] == "on_state"
    counts |= {"states": 150, "commands": 148, "rejected_length": 2}
    warn = r.report(2.0, "active", True, counts)
    assert warn.level == D.WARN and warn.message == "2 rejected length in the last 1.0 s"
    counts |= {"states": 160, "withheld_stale": 10}
    err = r.report(3.0, "active", True, counts)
    assert err.level == D.ERROR and "nothing sent" in err.message and "10 withheld stale" in err.message
    quiet = r.report(4.0, "active", True, counts)
    assert quiet.level == D.WARN and quiet.message == "no states in the last 1.0 s"
    inactive = r.report(5.0, "inactive", False, counts)
    assert inactive.level == D.OK and inactive.message == "inactive: no commands"


def test_percentiles_ms():
    assert D.percentiles_ms(np.array([])) == {}
    p = D.percentiles_ms(np.array([0.001, 0.002, 0.003]))
    assert p["p50"] == pytest.approx(2.0) and p["max"] == pytest.approx(3.0)


# --- the tables the README and the node's docstring show ------------------------------------------------------
def _block(text: str, tag: str) -> str:
    begin = text.index("\n", text.index(f"<!-- {tag}:begin")) + 1
    return text[begin: text.index(f"<!-- {tag}:end -->")].strip()


def test_readme_and_docstring_tables_are_the_definitions():
    import qmlp_ros.robot_node as robot_node

    readme = (ROOT / "README.md").read_text()
    assert _block(readme, "robot-topics") == robot_markdown_table().strip()
    assert _block(readme, "robot-params") == params_markdown_table().strip()
    rows = params_markdown_table().split("\n")[2:]
    doc = robot_node.__doc__ or ""
    assert all(row in doc for row in rows), "the node docstring's parameter rows are ROBOT_PARAMS"


def test_robot_mode_needs_no_gymnasium_mujoco_or_torch_with_a_card_layout(tmp_path):
    """What the node imports and runs to configure on a robot, in a fresh interpreter."""
    import subprocess
    import sys

    from tests.test_robot_node import layout_policy

    pol = layout_policy(tmp_path / "hopper.safetensors", "Hopper-v5")
    code = ("import sys\n"
            "import qmlp_ros.robot_node\n"
            "from qmlp_ros.policy_swap import validate\n"
            "from qmlp_ros.robot_interface import RobotControl\n"
            "from sim_bridge.layouts import policy_layout\n"
            f"layout, origin = policy_layout(validate({str(pol)!r}, None, None, None).policy.card)\n"
            "RobotControl(layout, 'timer', 0.1)\n"
            "print(origin, sorted(m for m in ('gymnasium', 'mujoco', 'torch') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "card []", r.stdout
