"""`qmlp ARGS` run in the test's own process: the CLI's main, stdout and stderr captured.

For commands that only read files (`qmlp bag analyze`, `qmlp bag render`, `qmlp robustness`, ...): the same
code as the `qmlp` command without the ~3 s of an interpreter start-up and imports per call. Tests that need
a process of its own (signals, a different environment) still start `tests.ros_helpers.qmlp_cmd`.
"""

from __future__ import annotations

import contextlib
import io


def qmlp(*args: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `qmlp ARGS`, run by qmlp_ros.cli.main.main in this process."""
    from qmlp_ros.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return rc, out.getvalue(), err.getvalue()
