"""Fault: hostile or broken policy files offered to a running policy node through `qmlp swap`.

Each is refused with its reason while the lockstep loop runs, the old policy keeps control,
and no control step is missed: in the bag every step's applied action answers its own
observation, no watchdog step, and every action is the old policy's answer. A good file
offered afterwards is still accepted (the node is not wedged).
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from policies.policy_file import MAX_FILE_BYTES, load_policy
from qmlp_ros.bag.reader import read_run_metadata
from qmlp_ros.testing import random_policy as small_policy
from tests.ros_helpers import qmlp_cmd, wait_for

pytestmark = [pytest.mark.ros]
ENV = "HalfCheetah-v5"
DT_NS = 50_000_000




class MarkerPayload:
    """Unpickling this creates the marker file: proof that code from the file ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def hostile_files(pdir: Path, outside: Path, marker: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file inside policy_dir, a phrase its rejection must give)."""
    good = small_policy(outside / "good.safetensors", seed=1)
    out = {}
    p = pdir / "pickle.safetensors"
    p.write_bytes(pickle.dumps(MarkerPayload(marker), protocol=4))
    out["pickle"] = (p, "no code from it ran")
    p = pdir / "pickle-protocol0.safetensors"
    p.write_bytes(pickle.dumps(MarkerPayload(marker), protocol=0))  # no \x80 opcode: still never unpickled
    out["pickle-protocol0"] = (p, "not a policy file")
    p = pdir / "truncated.safetensors"
    data = good.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    out["truncated"] = (p, "truncated")
    p = pdir / "tampered.safetensors"
    tampered = bytearray(data)
    tampered[-3] ^= 0x01  # one bit of the last weight (little-endian float32: a low mantissa bit)
    p.write_bytes(bytes(tampered))
    out["checksum"] = (p, "checksum mismatch")
    out["dims"] = (small_policy(pdir / "hopper.safetensors", "Hopper-v5"), "made for obs_dim 11")
    p = pdir / "link.safetensors"
    p.symlink_to(good)  # a valid policy, but outside policy_dir
    out["symlink"] = (p, "outside policy_dir")
    p = pdir / "huge.safetensors"
    with open(p, "wb") as f:
        f.truncate(5 * 2**30)  # 5 GiB, sparse: no disk used
    assert os.stat(p).st_blocks == 0 and os.stat(p).st_size > MAX_FILE_BYTES
    out["huge"] = (p, "it was not read")
    return out


@pytest.mark.timeout(150)
def test_hostile_policy_files_are_refused_and_the_old_policy_keeps_control(closed_loop, tmp_path):
    pdir, outside = tmp_path / "policies", tmp_path / "outside"
    pdir.mkdir()
    outside.mkdir()
    marker = tmp_path / "PAYLOAD-RAN"
    files = hostile_files(pdir, outside, marker)
    old = small_policy(pdir / "old.safetensors")
    loop = closed_loop.start(old, ENV, episodes=0, max_episode_steps=500, watchdog_timeout=1.0, policy_dir=pdir,
                             check=False)
    wait_for(lambda: (loop.sim.monitor.bridge_status or {}).get("steps", 0) >= 200, 60, what="the loop running")
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    # all at once: the node's parameter thread validates them one after another, off the control path
    swaps = {name: subprocess.Popen(qmlp_cmd("swap", str(path), "--timeout", "30"), stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True, env=env)
             for name, (path, _) in files.items()}
    replies = {}
    for name, p in swaps.items():
        out, _ = p.communicate(timeout=60)
        replies[name] = (p.returncode, out.strip().splitlines()[-1] if out.strip() else "")
    rejected_at = time.monotonic()
    for name, (rc, line) in replies.items():
        assert rc == 1 and line.startswith("rejected: "), (name, rc, line)
        assert files[name][1] in line, (name, line)
    assert not marker.exists(), "code from the pickle ran"
    # a good file is still accepted afterwards: the node is not wedged by what it refused
    new = small_policy(pdir / "new.safetensors", seed=2)
    ok = subprocess.run(qmlp_cmd("swap", str(new)), capture_output=True, text=True, timeout=60, env=env)
    assert ok.returncode == 0 and ok.stdout.startswith("accepted"), ok.stdout + ok.stderr
    wait_for(lambda: time.monotonic() > rejected_at + 1.0, 5)
    time.sleep(0.5)  # some steps under the new policy
    loop.stop()
    run = loop.finish()
    assert not run.result.failures, run.result.failures

    # --- the bag: no control step missed, the old policy in control until the good swap -----------
    a, rec = run.analysis, run.records
    steps = sorted(rec.steps, key=lambda s: s.stamp_ns)
    assert a.steps["watchdog"] == 0 and a.pairing["unanswered"] == 0
    assert all(s.action_stamp_ns == s.stamp_ns - DT_NS for s in steps), "every action answers its own observation"
    active = read_run_metadata(run.bag)["active_policies"]
    assert [p["sha256"] for p in active] == [load_policy(old).sha256, load_policy(new).sha256], active
    since = active[1]["since_stamp_ns"]
    obs = {o.stamp_ns: np.asarray(o.values, np.float32) for o in rec.observations}
    old_actor, new_actor = load_policy(old).numpy_actor(), load_policy(new).numpy_actor()
    before = [x for x in rec.actions if x.stamp_ns < since]
    after = [x for x in rec.actions if x.stamp_ns >= since]
    assert len(before) >= 200 and after
    for x in before:
        np.testing.assert_allclose(x.values, old_actor(obs[x.stamp_ns]), rtol=1e-6, atol=1e-6)
    for x in after:
        np.testing.assert_allclose(x.values, new_actor(obs[x.stamp_ns]), rtol=1e-6, atol=1e-6)
    m = re.search(r"policy_node counts: (\{.*\})", Path(run.result.logs["policy_node"]).read_text())
    status = json.loads(m.group(1))  # the node's own counts, printed at its exit
    assert status["rejected_swaps"] == len(files) and status["swaps"] == 1, status
    shutil.rmtree(pdir)  # the 5 GiB sparse file goes at once
