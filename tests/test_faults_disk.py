"""Faults: `qmlp sim` recording onto a disk that fills up (a tmpfs made here, or RLIMIT_FSIZE).

- The disk fills (min_free_mb 0): the run ends with the recorder's one-line reason, exit 1;
  `qmlp bag recover` (in place, on the still-full tmpfs) gives a bag that mcap's own reader
  decodes, with every step from the first up to the failure and exactly the messages the line
  counted. Where mounting is not allowed, RLIMIT_FSIZE makes the recorder's writes fail with
  EFBIG instead (the same path in the writer: a refused write), and recover copies.
- Free space falls below --min-free-mb: the recorder stops with a finished bag (no recovery
  needed) holding the messages its line counted; before the start, a run that may not fit is
  warned about and less than --min-free-mb free is an error.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from qmlp_ros.bag.reader import read_summary
from qmlp_ros.testing import random_policy as small_policy
from sim_bridge import topics as T
from tests.disk_helpers import fsize_limit, small_fs
from tests.ros_helpers import qmlp_cmd

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
DT = 0.05  # HalfCheetah-v5's env step, s of sim time
EPISODE_FIELD, STEP_FIELD = T.STEP_FIELDS.index("episode"), T.STEP_FIELDS.index("step")


def qmlp_sim(tmp_path: Path, bag: Path, *extra: str, preexec_fn=None, timeout: float = 150) -> subprocess.CompletedProcess:
    pol = small_policy(tmp_path / "p.safetensors")
    args = qmlp_cmd("sim", "--env", ENV, "--policy", str(pol), "--episodes", "4", "--max-episode-steps", "300",
                    "--bag", str(bag), "--log-dir", str(tmp_path / "logs"), *extra)
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=tmp_path, preexec_fn=preexec_fn,
                          env=os.environ | {"PYTHONUNBUFFERED": "1"})


def steps_read_independently(bag: Path) -> list[tuple[int, int, float]]:
    """(episode, step, stamp s) of every /qmlp/step, decoded by mcap's reader and mcap_ros2 (not our reader)."""
    out = []
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as s:
            reader = make_reader(s, decoder_factories=[DecoderFactory()])
            assert reader.get_summary() is not None and reader.get_summary().statistics is not None
            for _, _, _, m in reader.iter_decoded_messages(topics=[T.STEP], log_time_order=True):
                out.append((int(m.position[EPISODE_FIELD]), int(m.position[STEP_FIELD]),
                            m.header.stamp.sec + m.header.stamp.nanosec * 1e-9))
    return out


def messages_read_independently(bag: Path) -> int:
    n = 0
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as s:
            n += sum(1 for _ in make_reader(s).iter_messages())
    return n


def assert_every_step_from_the_first(steps: list[tuple[int, int, float]]) -> None:
    assert steps and steps[0][:2] == (0, 1), steps[:3]
    for a, b in zip(steps, steps[1:], strict=False):
        assert b[:2] in ((a[0], a[1] + 1), (a[0] + 1, 1)), f"a hole between {a} and {b}"


@pytest.mark.timeout(240)
@pytest.mark.parametrize("how", ["tmpfs", "fsize"])
def test_a_full_disk_ends_the_run_with_its_reason_and_the_bag_recovers(how, ros_domain, tmp_path):
    with small_fs(tmp_path, 1 << 20) as mnt:
        if how == "tmpfs":
            if mnt is None:
                pytest.skip("mounting a tmpfs is not allowed here (the fsize case runs the same path)")
            bag, limit, refused = mnt / "bag", None, "no space left on device"
        else:  # every file of the run may grow to 1 MiB: only the bag gets there
            bag, limit, refused = tmp_path / "bag", fsize_limit(1 << 20), "file size limit reached"
        r = qmlp_sim(tmp_path, bag, "--min-free-mb", "0", preexec_fn=limit)
        assert r.returncode == 1, r.stdout + r.stderr
        if how == "tmpfs":
            assert "warning: this run's bag may reach" in r.stderr, "the start-up check saw it would not fit"
        m = re.search(rf"^FAILED: recorder: {refused}.* writing {re.escape(str(bag))} \((\d+) messages, up to sim "
                      rf"time ([\d.]+) s, recoverable with qmlp bag recover {re.escape(str(bag))}\)$", r.stderr, re.M)
        assert m, r.stderr
        assert "Traceback" not in (tmp_path / "logs" / "recorder.log").read_text(), "an expected end, not a crash"
        n, t = int(m.group(1)), float(m.group(2))
        assert [ln for ln in r.stderr.splitlines() if ln.startswith("FAILED")] == [m.group(0)], "one line, no other"

        rec = subprocess.run(qmlp_cmd("bag", "recover", str(bag), "--json"), capture_output=True, text=True,
                             timeout=60)
        assert rec.returncode == 0, rec.stdout + rec.stderr
        out = json.loads(rec.stdout)
        assert out["method"] == ("in_place" if how == "tmpfs" else "copy"), out  # no room for a copy on the tmpfs
        assert out["messages"] == n == messages_read_independently(bag), "exactly what the line said was on disk"
        steps = steps_read_independently(bag)
        assert_every_step_from_the_first(steps)
        # up to the failure: the last step on disk is the one of the last /clock on disk (give or take
        # a step: the recorder takes topic after topic), and the run got well into its first episode (how far
        # 1 MiB takes it depends on what each step records: /qmlp/sim_state made it less than one episode)
        assert abs(steps[-1][2] - t) <= 2 * DT + 1e-9, (steps[-1], t)
        assert t > 100 * DT, (steps[-1], t)


@pytest.mark.timeout(240)
def test_free_space_below_min_free_mb_stops_the_recorder_with_a_finished_bag(ros_domain, tmp_path):
    with small_fs(tmp_path, 4 << 20) as mnt:
        if mnt is None:
            pytest.skip("mounting a tmpfs is not allowed here: free space cannot be made small")
        bag = mnt / "bag"
        r = qmlp_sim(tmp_path, bag, "--min-free-mb", "6")  # 4.2 MB free: refused before anything starts
        assert r.returncode == 2 and "below --min-free-mb 6" in r.stderr and not bag.exists(), r.stderr

        r = qmlp_sim(tmp_path, bag, "--min-free-mb", "3")  # ~1.2 MB above it; the run needs 1.4 MB or more
        assert r.returncode == 1, r.stdout + r.stderr
        assert "warning: this run's bag may reach" in r.stderr
        m = re.search(rf"^FAILED: recorder: free space on the file system of {re.escape(str(bag))} fell below "
                      rf"min_free_mb \(3 MB\): [\d.]+ MB left; stopped recording \((\d+) messages, up to sim time "
                      rf"([\d.]+) s; the bag is finished\)$", r.stderr, re.M)
        assert m, r.stderr
        n = int(m.group(1))
        s = read_summary(bag)  # finished: no recovery needed
        assert s.message_count == n == messages_read_independently(bag)
        steps = steps_read_independently(bag)
        assert_every_step_from_the_first(steps)
        assert abs(steps[-1][2] - float(m.group(2))) <= 2 * DT + 1e-9
