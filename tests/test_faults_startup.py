"""Faults: a part that fails at start-up. `qmlp sim`'s failure line carries the part's own message.

- The policy file is deleted after `qmlp sim` validated it and before the policy node loads it:
  `FAILED: policy_node exited early with status 2: <path>: no such file (log: ...)`.
- A bad parameter (a policy outside the policy node's policy_dir): the failure, and the result's
  `reasons` (what `qmlp sim --json` prints), quote the node's refusal.
- `last_meaningful_line` on logs as the parts write them: the exception a traceback ends with,
  a CLI error without its prefix, noise skipped.
"""

from __future__ import annotations

import os
import re
import subprocess

import pytest

from qmlp_ros.launcher import last_meaningful_line
from qmlp_ros.testing import random_policy as small_policy
from tests.ros_helpers import qmlp_cmd, stop_by_pid

ENV = "HalfCheetah-v5"


@pytest.mark.ros
@pytest.mark.timeout(150)
def test_a_policy_file_deleted_between_validation_and_load_is_named_in_the_failure(ros_domain, tmp_path):
    pol = small_policy(tmp_path / "p.safetensors")
    args = qmlp_cmd("sim", "--env", ENV, "--policy", str(pol), "--episodes", "1", "--max-episode-steps", "50",
                    "--bag", str(tmp_path / "bag"))
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                         env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True)
    try:
        # The banner comes after the CLI has loaded (validated) the policy and before any part is started;
        # the policy node, a new interpreter, needs most of a second before it opens the file.
        banner = p.stdout.readline() if p.stdout else ""
        assert banner.startswith("qmlp sim: "), banner
        pol.unlink()
        out, err = p.communicate(timeout=120)
    finally:
        stop_by_pid(p, 30)  # qmlp sim stops its parts
    assert p.returncode == 1, out + err
    assert re.search(rf"^FAILED: policy_node exited early with status 2: {re.escape(str(pol))}: no such file "
                     rf"\(log: .*policy_node\.log\)$", err, re.M), err


@pytest.mark.ros
@pytest.mark.timeout(150)
def test_a_bad_parameter_at_start_up_is_quoted_in_the_failure_and_the_json(closed_loop, tmp_path):
    pol = small_policy(tmp_path / "p.safetensors")
    elsewhere = tmp_path / "policies"
    elsewhere.mkdir()
    run = closed_loop.start(pol, ENV, max_episode_steps=50, policy_dir=elsewhere, check=False).finish()
    assert not run.result.ok
    why = run.result.reasons.get("policy_node", "")
    assert "outside policy_dir" in why and str(elsewhere) in why, run.result
    assert run.result.failures == [f"policy_node exited early with status 2: {why} "
                                   f"(log: {run.result.logs['policy_node']})"]
    assert run.result.to_dict()["reasons"] == {"policy_node": why}, "what qmlp sim --json prints"


@pytest.mark.parametrize("log, why", [
    ("recording 11 topics to b\nTraceback (most recent call last):\n  File \"r.py\", line 3, in close\n"
     "    self.bag.close()\n    ^^^^^^^^^^^^^^^^\nOSError: [Errno 28] No space left on device\n",
     "OSError: [Errno 28] No space left on device"),
    ("Traceback (most recent call last):\n  File \"a\", line 1\nKeyError: 'x'\n\nDuring handling of the above "
     "exception, another exception occurred:\n\nTraceback (most recent call last):\n  File \"b\", line 2\n"
     "ValueError: bad value\n[INFO] [1.0] [n]: shutting down\n", "ValueError: bad value"),
    ("[INFO] [1.0] [qmlp_policy_node]: starting\nqmlp policy-node: error: /p.safetensors: no such file\n\n",
     "/p.safetensors: no such file"),
    ("qmlp record: no space left on device writing /b (5 messages, recoverable with qmlp bag recover /b)\n",
     "no space left on device writing /b (5 messages, recoverable with qmlp bag recover /b)"),
    ("[INFO] [1.0] [n]: up\n\n", ""),
])
def test_last_meaningful_line_is_the_reason_a_part_gives(tmp_path, log, why):
    f = tmp_path / "part.log"
    f.write_text(log)
    assert last_meaningful_line(f) == why
    assert last_meaningful_line(tmp_path / "missing.log") == ""
