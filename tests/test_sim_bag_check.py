"""`qmlp sim`'s check of a finished bag against the bridge's own counts (qmlp_ros.launcher): what the bridge
published of each per-step topic, from its last status, and the failure line of a short bag. No ROS; the same
check over real processes: test_faults_parts.py (a short bag fails the run), test_sim_e2e.py (equal counts pass)."""

from __future__ import annotations

from qmlp_ros.launcher import published_counts, short_bag_line, short_topics
from sim_bridge import topics as T


def last_status(**values) -> dict:
    return {"state": "done", "interface": "qmlp", "steps": 300, "episode": 1} | values


def test_published_counts_one_step_message_per_step_and_a_clock_and_joint_state_per_step_and_reset():
    # two episodes of 150 steps: episode index 1 is the last begun, so two resets
    assert published_counts(last_status()) == {T.STEP: 300, T.CLOCK: 302, T.JOINT_STATES: 302}
    # a run stopped early (Ctrl-C) is counted the same way, from its last status
    assert published_counts(last_status(state="stopped", steps=57, episode=0)) == {T.STEP: 57, T.CLOCK: 58,
                                                                                   T.JOINT_STATES: 58}


def test_published_counts_robot_interface_leaves_out_joint_states():
    """Robot interface: a dropped state (drop_prob) is not published, so /joint_states has no known count."""
    assert published_counts(last_status(interface="robot", steps=160)) == {T.STEP: 160, T.CLOCK: 162}


def test_published_counts_nothing_from_a_status_that_is_not_the_last():
    assert published_counts(last_status(state="running")) == {}
    assert published_counts({}) == {}


def test_short_topics_only_fewer_counts_and_a_topic_the_bag_lacks_is_none_recorded():
    published = {T.STEP: 300, T.CLOCK: 302, T.JOINT_STATES: 302}
    assert short_topics(published, {T.STEP: 300, T.CLOCK: 302, T.JOINT_STATES: 302}) == {}
    # more than published: another publisher on that topic in the domain, not a lost tail
    assert short_topics(published, {T.STEP: 300, T.CLOCK: 310, T.JOINT_STATES: 302}) == {}
    assert short_topics(published, {T.STEP: 270, T.CLOCK: 302, T.JOINT_STATES: 302}) == {
        T.STEP: {"published": 300, "recorded": 270}}
    # qmlp sim records every topic: one the bag does not list got nothing (a recorder stopped from the start)
    assert short_topics(published, {T.CLOCK: 302, T.JOINT_STATES: 302}) == {T.STEP: {"published": 300, "recorded": 0}}
    assert short_topics(published, {T.STEP: 0, T.CLOCK: 301, T.JOINT_STATES: 302}) == {
        T.STEP: {"published": 300, "recorded": 0}, T.CLOCK: {"published": 302, "recorded": 301}}


def test_short_bag_line_says_expected_recorded_and_what_to_do():
    line = short_bag_line("bags/b", {T.STEP: {"published": 300, "recorded": 270},
                                     T.CLOCK: {"published": 302, "recorded": 301}}, "logs/bridge.log")
    assert line.startswith("bag bags/b is short of what the bridge published: /qmlp/step 270 of 300, "
                           "/clock 301 of 302 messages (")
    assert "logs/bridge.log" in line and "record the run again" in line
