"""`qmlp sweep --backend ray`: a sweep's runs as Ray tasks, each run's directory kept in a storage.

Each run is one Ray task named `<env>/<algo>/<actor>/s<seed>` (what the Ray dashboard and
`ray list tasks` show), asking for 1 CPU (its TrainConfig's `threads`, 1 unless `train:` sets
it; the trainer sets as many torch threads). The task, on whichever worker Ray gives it:

1. makes a scratch directory on that worker's own disk: under $QMLP_SCRATCH if the node's
   environment sets it, else `qmlp-scratch/` in the node's Ray temp dir;
2. pulls what the storage has of the run (training.storage.RunSync): a run started before,
   on this node or another, resumes from its last synced checkpoint;
3. trains there in the task's own worker process (training.trainer; a fresh process per run,
   `max_calls=1`, so a run's replay buffer leaves with it), pushing the run directory and its
   log `<name>.log` to the storage at every checkpoint (the trainer's `on_checkpoint`) and at
   the end;
4. removes the scratch directory.

So the storage (a path every node sees, or a pyarrow.fs URI such as s3://bucket/prefix) holds
the sweep: `plan` reads each run's status from it, `qmlp report` reads the tables from it.

Failures. A task whose worker process or node dies is retried by Ray up to `max_retries`
times; so is one that raised OSError (the worker's disk, the storage); each retry starts again
at step 2, from the storage. A config or env error (ValueError, TypeError) fails at once: it
would fail again. Ctrl-C on the driver cancels every unfinished task (their workers killed);
each keeps its last synced checkpoint, and the same command resumes them.

Progress. The tasks report to a small actor pinned to the driver's node (SweepEvents); the
driver prints one line per run start, retry, finish and failure, with the run's storage
path, and a table at the end. README "Running the paper's protocol on a cluster" says why these
are plain tasks rather than Ray Tune trials.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from .config import TrainConfig
from .storage import Storage
from .sweep import Planned, RunSpec, SweepConfigError, describe

SCRATCH_ENV = "QMLP_SCRATCH"
"""a node's environment variable naming the folder its runs train in, on a disk of that node's own (a scratch
directory whose process is gone is removed as dead: a folder shared by nodes would lose live ones); default:
qmlp-scratch in the node's Ray temp dir"""
RETRY_EXCEPTIONS: list[type[BaseException]] = [OSError]
"""exceptions raised by a run that Ray retries (its worker's disk, the storage); other errors would recur"""


def task_name(spec: RunSpec) -> str:
    """A run's Ray task name: env/algo/actor/s<seed>."""
    return f"{spec.env}/{spec.algo}/{spec.actor}/s{spec.seed}"


# --- on the worker --------------------------------------------------------------------------
def scratch_root() -> Path:
    """This node's folder for runs in progress: $QMLP_SCRATCH, else qmlp-scratch in the node's Ray temp dir."""
    import ray

    given = os.environ.get(SCRATCH_ENV)
    return Path(given) if given else Path(ray.get_runtime_context().get_temp_dir()) / "qmlp-scratch"


def make_scratch(root: Path, name: str) -> Path:
    """A new scratch directory for run `name`, `<name>-pid<PID>-<random>`, after removing those of this node's
    attempts whose process is gone (a worker killed, a task cancelled: they could not clean up after themselves)."""
    root.mkdir(parents=True, exist_ok=True)
    for d in root.glob("*-pid*-*"):
        try:
            pid = int(d.name.rsplit("-pid", 1)[1].split("-", 1)[0])
        except (IndexError, ValueError):
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
        except PermissionError:  # another user's process: alive
            pass
    return Path(tempfile.mkdtemp(prefix=f"{name}-pid{os.getpid()}-", dir=root))


def train_task(config: TrainConfig, storage_uri: str, name: str, header: str, events: Any) -> dict:
    """One run, start (or resumption from the storage) to end, in a scratch directory of this worker."""
    import ray

    from .storage import RunSync
    from .trainer import done_line, train

    scratch = make_scratch(scratch_root(), name)
    storage = Storage(storage_uri)
    sync = RunSync(storage, name, scratch)
    node = f"{ray.util.get_node_ip_address()} (node {ray.get_runtime_context().get_node_id()[:8]})"
    log: TextIO | None = None
    try:
        step = sync.pull()
        try:
            attempt = int(ray.get(events.started.remote(name, node, str(scratch), step), timeout=60))
        except Exception:  # progress reports are a courtesy: never the reason a run fails
            attempt = 0
        log = open(scratch / f"{name}.log", "a", buffering=1)  # noqa: SIM115 (closed in finally)

        def say(*parts: object, flush: bool = True) -> None:
            print(*parts, file=log, flush=flush)

        def checkpointed(run_dir: Path, step: int) -> None:
            sync.push()
            events.synced.remote(name, step)

        say(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {header}\n# attempt {attempt or '?'} of Ray task "
            f"{ray.get_runtime_context().get_task_name()} on {node}, scratch {scratch}, "
            + ("new" if step is None else f"resuming at step {step:,}"))
        result = train(config, sync.run_dir, log=say, progress_bar=False, on_checkpoint=checkpointed)
        say(done_line({**result, "run_dir": storage.url(name)}))  # where the actors are kept, not the scratch
        sync.push()
        return {"steps": int(result["steps"]), "best_return": float(result["best_return"]), "attempt": attempt}
    except BaseException as e:
        if log is not None:  # what went wrong goes to the storage's log too, if the storage can take it
            print(f"# failed: {type(e).__name__}: {e}", file=log, flush=True)
            with contextlib.suppress(Exception):
                sync.push()
        raise
    finally:
        if log is not None:
            log.close()
        shutil.rmtree(scratch, ignore_errors=True)


class SweepEvents:
    """What the tasks tell the driver: starts (with the attempt number it hands back) and synced checkpoints."""

    def __init__(self) -> None:
        self.events: list[tuple] = []
        self.attempts: dict[str, int] = {}

    def started(self, name: str, node: str, scratch: str, step: int | None) -> int:
        n = self.attempts[name] = self.attempts.get(name, 0) + 1
        self.events.append(("started", name, n, node, scratch, step, time.time()))
        return n

    def synced(self, name: str, step: int) -> None:
        self.events.append(("synced", name, step))

    def drain(self) -> list[tuple]:
        out, self.events = self.events, []
        return out


# --- on the driver --------------------------------------------------------------------------
@dataclass
class RunState:
    """The driver's view of one run."""

    planned: Planned
    status: str = "pending"
    """pending, running, done, failed or cancelled"""
    attempts: int = 0
    started: float | None = None
    ended: float | None = None
    step: int | None = None
    """the last step synced to the storage (the final one when done)"""
    best_return: float | None = None


def hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def error_line(e: BaseException) -> str:
    """A Ray error in one line: the run's own exception where there is one."""
    import ray

    if isinstance(e, ray.exceptions.RayTaskError) and e.cause is not None:
        e = e.cause
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:300]


def summary_table(states: list[RunState], storage: Storage, wall_s: float) -> str:
    """The sweep's closing table: one row per run, then runs, done, failed, retried and wall time."""
    rows = [("run", "status", "tries", "steps", "best return", "wall", "storage")]
    for st in states:
        wall = hms(st.ended - st.started) if st.started and st.ended else "-"
        rows.append((st.planned.spec.name, st.status, str(st.attempts), "-" if st.step is None else f"{st.step:,}",
                     "-" if st.best_return is None else f"{st.best_return:.1f}", wall, st.planned.run_dir))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) if i in (2, 3, 4) else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             .rstrip() for r in rows]
    count = {s: sum(st.status == s for st in states) for s in ("done", "failed", "cancelled")}
    retried = sum(st.attempts > 1 for st in states)
    tail = f"{len(states)} runs: {count['done']} done, {count['failed']} failed, {retried} retried"
    if count["cancelled"]:
        tail += f", {count['cancelled']} cancelled (the same command resumes them)"
    return "\n".join([*lines, f"{tail}; wall time {hms(wall_s)}; storage {storage.url()}"])


class ClusterAuthError(ConnectionError):
    """The Ray cluster refused the driver's authentication token, or its lack of one; the message says what to do."""


def auth_disabled() -> bool:
    """Whether this process has Ray's token authentication turned off (RAY_AUTH_MODE=disabled)."""
    return os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled"


def token_source() -> str:
    """The token this process offers a Ray cluster, named by where Ray takes it from (its order: RAY_AUTH_TOKEN,
    the file RAY_AUTH_TOKEN_PATH names, ~/.ray/auth_token), for error messages; never the token itself."""
    if auth_disabled():
        return "no token (RAY_AUTH_MODE=disabled here)"
    if os.environ.get("RAY_AUTH_TOKEN"):
        return "the token in RAY_AUTH_TOKEN"
    if path := os.environ.get("RAY_AUTH_TOKEN_PATH"):
        return (f"the token in {path} (RAY_AUTH_TOKEN_PATH)" if os.path.isfile(path)
                else f"no token: RAY_AUTH_TOKEN_PATH names {path}, which is not a file")
    default = Path.home() / ".ray" / "auth_token"
    return (f"the token in {default}" if default.is_file()
            else f"no token (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH and {default} are unset or absent)")


def connect(address: str | None, jobs: int | None, runtime_env: dict | None) -> bool:
    """ray.init for the sweep unless Ray is initialised already; True if it was initialised here.

    Token authentication (Ray's default for every cluster from Ray 2.61): Ray itself sends the token of
    RAY_AUTH_TOKEN, or of the file RAY_AUTH_TOKEN_PATH names, or of ~/.ray/auth_token; a cluster that refuses
    it (none, a wrong one, or one sent to a cluster started with RAY_AUTH_MODE=disabled) raises ClusterAuthError,
    which says which token was sent and how to give the right one. A local instance takes the same token, and
    Ray writes a new ~/.ray/auth_token for it where there is none (a RAY_AUTH_TOKEN_PATH naming no file is a
    ClusterAuthError too).
    """
    import ray

    if ray.is_initialized():
        return False
    # ray.exceptions.AuthenticationError is a ConnectionError; Ray from before token authentication has neither
    refused = getattr(ray.exceptions, "AuthenticationError", ())
    try:
        if address in (None, "local"):
            ray.init(num_cpus=jobs or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                     runtime_env=runtime_env)
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
    except refused as e:
        # Ray's own advice follows its reason; ours below replaces it (it also names RAY_AUTH_TOKEN)
        said = " ".join(str(getattr(e, "message", e)).split(" To connect to a cluster with token")[0].split())
        said = said.rstrip(".")
        if address in (None, "local"):
            raise ClusterAuthError(
                f"a local Ray instance could not set up token authentication (Ray: {said}). Expected: a token in "
                "RAY_AUTH_TOKEN or in the file RAY_AUTH_TOKEN_PATH names, or neither set (Ray then uses or makes "
                f"~/.ray/auth_token); found: {token_source()}. To fix: point RAY_AUTH_TOKEN_PATH at a file holding "
                "a token (`ray get-auth-token --generate` makes one) or unset it.") from None
        unset = "unset RAY_AUTH_MODE here and " if auth_disabled() else ""
        raise ClusterAuthError(
            f"the Ray cluster at {address} refused this driver (Ray: {said}). Expected: the cluster's "
            "authentication token (Ray's token authentication, the default for every cluster from Ray 2.61); "
            f"sent: {token_source()}. To fix: {unset}set RAY_AUTH_TOKEN to the token that `ray get-auth-token` "
            "prints on the head node (or put it in a file named by RAY_AUTH_TOKEN_PATH, or in ~/.ray/auth_token); "
            "or, for a cluster without authentication, start every node with RAY_AUTH_MODE=disabled and set "
            "RAY_AUTH_MODE=disabled here too.") from None
    return True


def run_ray(todo: list[Planned], storage: Storage, *, address: str | None = None, jobs: int | None = None,
            max_retries: int = 3, runtime_env: dict | None = None, report: Callable[[str], Any] = print,
            header: Callable[[Planned], str] = describe, poll_s: float = 1.0) -> dict[str, int]:
    """The runs as Ray tasks (module docstring), their directories in `storage`; run name -> 0 done, 1 failed.

    `address` 'local' or None starts a local Ray instance of `jobs` CPUs (default: every core);
    `runtime_env` is the job's (README: the installed package, or working_dir + pip).
    """
    try:
        import ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    except ImportError:
        raise SweepConfigError("the ray backend needs Ray: pip install 'qmlp-ros[ray]'") from None
    if max_retries < 0:
        raise SweepConfigError(f"max_retries must be >= 0, got {max_retries}")
    started_here = connect(address, jobs, runtime_env)
    states = {p.spec.name: RunState(p) for p in todo if p.config is not None}
    t0 = time.time()
    pending: dict[Any, RunState] = {}
    try:
        here = ray.get_runtime_context().get_node_id()  # the progress actor lives and dies with the driver's node
        events: Any = ray.remote(SweepEvents).options(
            num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)).remote()
        task = ray.remote(max_calls=1)(train_task)
        for st in states.values():
            p = st.planned
            assert p.config is not None
            ref = task.options(name=task_name(p.spec), num_cpus=p.config.threads, max_retries=max_retries,
                               retry_exceptions=RETRY_EXCEPTIONS).remote(
                p.config, storage.uri, p.spec.name, header(p), events)
            pending[ref] = st
        report(f"submitted {len(pending)} runs as Ray tasks (1 CPU each, up to {max_retries} retries); "
               f"storage {storage.url()}")

        def take_events() -> None:
            try:
                got = ray.get(events.drain.remote(), timeout=60)
            except ray.exceptions.RayError:  # progress lines are a courtesy: the runs go on without them
                return
            for ev in got:
                st = states[ev[1]]
                if ev[0] == "synced":
                    st.step = ev[2]
                    continue
                _, name, attempt, node, scratch, step, _ = ev
                st.attempts = max(st.attempts, attempt)
                if st.status != "cancelled":  # a start heard after Ctrl-C cancelled the run stays cancelled
                    st.status = "running"
                st.started = st.started or time.time()  # the driver's clock, as for `ended`
                st.step = step if step is not None else st.step
                where = "new" if step is None else f"resuming at step {step:,}"
                if attempt > 1:
                    report(f"retry    {name}: attempt {attempt} of {max_retries + 1} on {node}, {where} from "
                           f"{storage.url(name)} (attempt {attempt - 1} did not finish; its worker or node died, "
                           "or it raised OSError)")
                else:
                    report(f"started  {name} on {node}, {where}; scratch {scratch}; storage {storage.url(name)}")

        while pending:
            done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=poll_s)
            take_events()
            for ref in done:
                st = pending.pop(ref)
                name = st.planned.spec.name
                st.ended = time.time()
                st.started = st.started or t0
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayError as e:
                    st.status = "failed"
                    report(f"FAILED   {name} after {st.attempts or 1} attempt(s): {error_line(e)}; "
                           f"log {storage.url(name + '.log')}")
                    continue
                st.status, st.step, st.best_return = "done", out["steps"], out["best_return"]
                st.attempts = max(st.attempts, out["attempt"], 1)
                report(f"finished {name}: {out['steps']:,} steps, best eval return {out['best_return']:.1f}, "
                       f"{hms(st.ended - st.started)}; {storage.url(name)}")
    except KeyboardInterrupt:
        report(f"interrupted: cancelling {len(pending)} unfinished run(s); each keeps its last synced checkpoint "
               f"in {storage.url()}, and the same command resumes them")
        for ref, st in pending.items():
            st.status, st.ended = "cancelled", time.time()
            ray.cancel(ref, force=True)
        with contextlib.suppress(Exception):  # the steps synced so far, for the table
            take_events()
        raise
    finally:
        if states:
            report(summary_table(list(states.values()), storage, time.time() - t0))
        if started_here:
            ray.shutdown()
    return {name: 0 if st.status == "done" else 1 for name, st in states.items()}
