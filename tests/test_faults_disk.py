"""Faults: `qmlp sim` recording onto a disk that fills up (a tmpfs made here, or RLIMIT_FSIZE).

- The disk fills (min_free_mb 0): the run ends with the recorder's one-line reason, exit 1;
  `qmlp bag recover` (in place, on the still-full tmpfs) gives a bag that mcap's own reader
  decodes, with every step from the first up to the failure and exactly the messages the line
  counted. Where mounting is not allowed, RLIMIT_FSIZE makes the recorder's writes fail with
  EFBIG instead (the same path in the writer: a refused write), and recover copies. These runs
  step in realtime at 10x real time: what a refused write may cost is one flush period of wall
  time (recorder.py), so only a bounded step rate bounds it in steps (see the reach check).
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
from qmlp_ros.recorder import FLUSH_PERIOD_S
from qmlp_ros.testing import random_policy as small_policy
from sim_bridge import topics as T
from tests.disk_helpers import fsize_limit, small_fs
from tests.ros_helpers import qmlp_cmd

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
DT = 0.05  # HalfCheetah-v5's env step, s of sim time
RATE_FACTOR = 0.1  # the full-disk runs: realtime, a step every DT x 0.1 = 5 ms of wall time (200 steps/s at most)
DISK = 1 << 20  # what the full-disk runs may write: a 1 MiB tmpfs, or 1 MiB a file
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


def peak_step_rate(bag: Path, window_s: float) -> float:
    """Steps per wall second in the busiest `window_s` of the bag (/qmlp/step by log time: when the recorder took it)."""
    ns = []
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as s:
            ns += [m.log_time for _, _, m in make_reader(s).iter_messages(topics=[T.STEP])]
    ns.sort()
    w, j, most = int(window_s * 1e9), 0, 0
    for i, t in enumerate(ns):
        while t - ns[j] > w:
            j += 1
        most = max(most, i - j + 1)
    return most / window_s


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
    with small_fs(tmp_path, DISK) as mnt:
        if how == "tmpfs":
            if mnt is None:
                pytest.skip("mounting a tmpfs is not allowed here (the fsize case runs the same path)")
            # the writer's space reserve (1/16 of a small file system) is not the bag's until the failure
            bag, limit, refused, room = mnt / "bag", None, "no space left on device", DISK * 15 // 16
        else:  # every file of the run may grow to 1 MiB: only the bag gets there (its reserve is another file)
            bag, limit, refused, room = tmp_path / "bag", fsize_limit(DISK), "file size limit reached", DISK
        r = qmlp_sim(tmp_path, bag, "--min-free-mb", "0", "--mode", "realtime", "--rate-factor", str(RATE_FACTOR),
                     preexec_fn=limit)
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
        # a step: the recorder takes topic after topic)
        assert abs(steps[-1][2] - t) <= 2 * DT + 1e-9, (steps[-1], t)
        # ... and as far as the disk allows, less what a refused write may cost: the chunk since the last flush,
        # at most FLUSH_PERIOD_S of wall time, and a second more for a descheduled recorder (`lost`, in steps at
        # the bag's own peak rate). Both sides are measured, so the check follows what a step records and how
        # fast the loop ran. Measured (2 cores, load 5-6): 1,740 bytes a step on disk with HalfCheetah's topics
        # and /qmlp/sim_state, room for ~600 steps (fsize) and ~560 (tmpfs); in 9 runs the bag held 537-603 and
        # 481-576 at peaks of 180-200 steps/s (270-300 may be lost); a writer cutting back 4 flushes (2 s) too
        # far failed 3 of 4 runs. Why realtime: lockstep with recording runs ~1,000-1,180 steps/s on 2 idle cores
        # (README), ~2 MB/s of bag, so one flush period could hold nearly the whole 1 MiB: the bag held anything
        # from 84 steps (a CI failure of the old `> 100 steps`, the lost chunk >= 900 kB) to ~600 by where the
        # flushes fell, and no bound could both hold and catch a recorder that lost many steps. At 10x real
        # time a flush period is at most 100 steps.
        per_step = sum(f.stat().st_size for f in bag.glob("*.mcap")) / len(steps)
        rate = min(peak_step_rate(bag, FLUSH_PERIOD_S), 1 / (DT * RATE_FACTOR))
        lost = rate * (FLUSH_PERIOD_S + 1.0)
        assert len(steps) >= room / per_step - lost, \
            f"{len(steps)} steps on disk, room for {room / per_step:.0f} ({per_step:.0f} B a step), {lost:.0f} may be lost"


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
