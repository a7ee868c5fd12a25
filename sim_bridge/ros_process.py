"""ROS process plumbing, in one place: how every node process of the project starts, waits and stops.

- The process environment: `ensure_local_discovery`, `child_env`, `PARENT_PID_VAR` (DDS stays
  on this machine; a part started by `qmlp sim` knows its launcher and does not outlive it;
  `DDS_PROFILES_FILE`, a 100 ms writer heartbeat, is opt-in).
- `run_node()`: the one `main` of every node process (the bridge, the policy node, the
  recorder, the test responder). See its docstring for the order of start and stop.
- `Pump`: a wait set over a few subscriptions, the fast path of the bridge's, the policy
  node's, the recorder's and the responder's loops.
- `serve_ready()`: the executor's ready callbacks (services, parameters) run from a loop of
  our own without waiting, at the cost of one wait when none is ready.
- `set_wakeup_preemption()`: whether this process's threads, woken by a message, may preempt
  the thread running on their CPU (off for parts whose timing does not matter).
- `wait_until_acked()`: at exit, wait until every reader has acknowledged what a node published
  (the bridge and both policy nodes, so that a recorder that missed a message gets it repaired).

Private rclpy API used here, and why (each pinned by tests/test_ros_process.py, so an rclpy
upgrade that changes it fails there, not in a closed loop):
- `_rclpy.WaitSet` (the C extension's wait set; `rclpy.wait_for_message` uses it too):
  rclpy's executors rebuild a wait set of every entity and walk Python generators for each
  callback, which is most of the cost of a lockstep round trip; waiting on the loop's own
  subscriptions and taking every message that is ready is several times cheaper.
- `Subscription.handle.take_message(msg_type, raw)` (the C handle's take; Pump here, and the
  recorder's drain, raw=True): returns (message, info dict) or None, the message taken without
  an executor's per-callback overhead.
- `_rclpy.RCLError`, `_rclpy.RCLInvalidROSArgsError`, `_rclpy.UnknownROSArgsError`: what
  `rclpy.init` raises for bad `--ros-args`; rclpy exports no public names for them.
Checked on rclpy 7.1.6 (Jazzy).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

import rclpy
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor, TimeoutException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

# --- the process environment -----------------------------------------------------------------
PARENT_PID_VAR = "QMLP_PARENT_PID"
"""set by `qmlp sim`'s launcher in each part's environment: the PID the part must not outlive"""
PARENT_POLL_S = 0.5


DDS_PROFILES_FILE = Path(__file__).with_name("fastdds_profiles.xml")
"""the project's Fast DDS XML profile: a 100 ms heartbeat on every reliable writer (Fast DDS 2.14's default: 3 s),
so a reader that missed a sample gets it repaired, and a writer's wait_until_acked ends, within ~0.1 s"""
DDS_PROFILES_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
"""where Fast DDS looks for a profiles file: the first is what the shipped Fast DDS 2.14 reads, the second its
name from Fast DDS 3 on; a user who set either keeps their own file, and ours is not named"""


def ensure_local_discovery(env: dict | None = None) -> dict:
    """The DDS environment of every project process, in `env` or os.environ, each unless the user set it:
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (discovery stays on this machine). DDS_PROFILES_FILE (the short writer
    heartbeat) is opt-in: name it in FASTRTPS_DEFAULT_PROFILES_FILE yourself (README "DDS"): named for every
    process, the policy node's latched status went unheard by qmlp sim's monitor in 2 of ~3 suite runs.

    Fast DDS reads the environment when a process creates its first participant (rclpy.init), so setting it in
    os.environ before that is enough; a child started with child_env() gets it too."""
    target: Any = os.environ if env is None else env
    target.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return target


def child_env(domain_id: int | None = None, **extra: str) -> dict:
    """os.environ for a child process: local discovery, and ROS_DOMAIN_ID if given."""
    env = ensure_local_discovery(dict(os.environ))
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    env.update(extra)
    return env


def stop_by_pid(p: subprocess.Popen, timeout: float, signal_first: bool = True) -> int:
    """Stop one child by its PID: SIGINT (not when `signal_first` is False: it ends on its own, or was
    signalled already; a node or `qmlp sim` then stops in order), wait up to `timeout` s for it to
    exit, then SIGKILL it. Its exit status. The launcher, the graph-churn load and the tests stop
    their children so."""
    if p.poll() is None:
        if signal_first:
            os.kill(p.pid, signal.SIGINT)
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    return p.returncode


def exit_with_parent() -> None:
    """Send this process SIGTERM once the process named by QMLP_PARENT_PID is no longer its parent.

    A part started by `qmlp sim` (bridge, policy node, recorder) runs in a session of its own, so
    nothing else stops it if the launcher dies without its cleanup (SIGKILL, a crash). SIGTERM
    takes the part's usual orderly way out: the bridge and the policy node publish their last
    status, the recorder finishes its bag. Polls os.getppid() every PARENT_POLL_S from a daemon
    thread; does nothing when the variable is unset (a part started by hand).
    """
    want = os.environ.get(PARENT_PID_VAR)
    if not want:
        return

    def watch() -> None:
        while os.getppid() == int(want):
            time.sleep(PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


# --- starting and stopping a node process ----------------------------------------------------
ROS_ARG_ERRORS: tuple[type[Exception], ...] = (_rclpy.RCLError, _rclpy.RCLInvalidROSArgsError,
                                               _rclpy.UnknownROSArgsError)
"""what rclpy.init raises for bad ROS arguments (private names: see the module docstring)"""


class RosArgsError(ValueError):
    """Bad ROS arguments (`--ros-args ...`): the message names them and rcl's reason."""


def init(argv: list[str], context: rclpy.Context | None = None) -> None:
    """rclpy.init without rclpy's signal handlers; bad ROS arguments raise RosArgsError."""
    try:
        rclpy.init(args=argv, context=context, signal_handler_options=SignalHandlerOptions.NO)
    except ROS_ARG_ERRORS as e:
        raise RosArgsError(f"cannot start ROS with arguments {' '.join(argv[1:])!r}: {e}") from None


class StoppableNode(Protocol):
    """What run_node needs of a node: a loop that ends once `stop_requested` is set, and destroy_node."""

    stop_requested: bool

    def destroy_node(self) -> Any: ...


N = TypeVar("N", bound=StoppableNode)
Spin = Literal["none", "caller", "thread"]


def _spin_quietly(executor: SingleThreadedExecutor) -> None:
    with contextlib.suppress(ExternalShutdownException, KeyboardInterrupt):
        executor.spin()


def run_node(make: Callable[[], N], run: Callable[[N, SingleThreadedExecutor | None], int], *, argv: list[str],
             executor: Spin = "none", close: Callable[[N], object] | None = None) -> int:
    """Run one node in this process until its loop ends or SIGINT/SIGTERM; returns the exit status.

    In order:
    1. local discovery; SIGINT and SIGTERM handlers that set `node.stop_requested` (rclpy's own
       handlers are off: they would shut the context down under the loop, which could then not
       publish its last status or finish its bag); the parent watch (`exit_with_parent`).
    2. `rclpy.init(args=argv)`: bad ROS arguments raise RosArgsError.
    3. `node = make()` (a signal that came meanwhile sets `node.stop_requested` at once), and
       for `executor` "caller" an executor holding the node, handed to `run` to spin between
       steps; "thread": an executor spinning on a daemon thread (services, parameters,
       timers) while `run` has the main thread; "none": no executor.
    4. `rc = run(node, executor or None)`: the node's loop.
    5. Always, in this order: the executor shut down (before the context: left to the garbage
       collector it destroys its guard condition after the context is gone, "Exception ignored
       in Executor.__del__"), its thread joined, `close(node)` (last status, files),
       `node.destroy_node()`, `rclpy.try_shutdown()`, the old signal handlers back.
    An ExternalShutdownException (the context shut down under the loop) or KeyboardInterrupt
    is an orderly stop: exit status 0. An exception of `make` (a bad start) propagates after
    the shutdown.
    """
    ensure_local_discovery()
    made: list[Any] = []
    stopped: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        stopped.append(signum)
        for node in made:
            node.stop_requested = True

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        exit_with_parent()
        init(argv)
        node = make()
        made.append(node)
        if stopped:
            node.stop_requested = True
        ex = thread = None
        try:
            if executor != "none":
                ex = SingleThreadedExecutor()
                ex.add_node(node)  # type: ignore[arg-type]  # a Node by the protocol's use
            if executor == "thread":
                thread = threading.Thread(target=_spin_quietly, args=(ex,), name="node-services", daemon=True)
                thread.start()
            rc = run(node, ex if executor == "caller" else None)
        finally:
            if ex is not None:
                ex.shutdown(timeout_sec=1.0)
            if thread is not None:
                thread.join(timeout=2.0)
            try:
                if close is not None:
                    close(node)
            finally:
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = 0
    finally:
        rclpy.try_shutdown()
        for s, h in old.items():
            signal.signal(s, h)
    return rc


def serve_ready(executor: SingleThreadedExecutor, limit: int) -> int:
    """Run up to `limit` of the executor's ready callbacks (service requests, parameter sets, timers) without
    waiting; returns how many ran. An exception of a callback propagates, as from `spin_once`.

    `executor.spin_once(0)` builds and waits on a wait set of every entity of its nodes each call, so N calls
    with nothing ready cost N waits (the bridge's `spin_once(0)` x4 every 20 ms, over 10 services and 22 QoS
    event handlers, was 7-8 % of its CPU in a lockstep run); here one wait finds every ready callback, and
    the next is asked for only after one ran. `wait_for_ready_callbacks` is the public API a custom executor
    loop is meant to use (rclpy's docs of `spin_once`)."""
    ran = 0
    while ran < limit:
        try:
            handler = executor.wait_for_ready_callbacks(timeout_sec=0)[0]
        except (TimeoutException, ShutdownException):
            break
        handler()
        ran += 1
        exc = handler.exception()
        if exc is not None:
            raise exc
    return ran


EXIT_ACK_S = 8.0
"""at exit, the longest wait for every reader to acknowledge every message (wait_until_acked): above two of
Fast DDS's default 3 s heartbeat periods (one to learn of a hole and repair it, one more for the acknowledgement:
what a user's own profiles file, which replaces DDS_PROFILES_FILE, may bring back), well below the 15 s that `qmlp sim`
gives a part it stops before it kills it (qmlp_ros.launcher.PART_STOP_S). With DDS_PROFILES_FILE's 100 ms heartbeat the wait takes ~0.1 s."""


def wait_until_acked(publishers: Iterable[Any], timeout_s: float = EXIT_ACK_S) -> list[str]:
    """Wait until every matched reliable reader has acknowledged every message of `publishers` (None
    entries skipped), all within one `timeout_s`; returns the topics not acknowledged in time.

    Why at exit, and why this long: a reliable reader that misses one message (a descheduled
    recorder whose shared-memory queue was full) holds every later message of that topic back until
    the writer repairs the hole, and a Fast DDS writer repairs it only once it has sent a heartbeat
    (periodic: every 3 s by default, 100 ms with the opt-in DDS_PROFILES_FILE; or now and
    then piggybacked on its data); a reader acknowledges only in answer to one, so even a wait with
    nothing to repair lasts up to one heartbeat period (0.6-3.0 s, median 1.8 s, per `qmlp sim` run at
    3 s; ~0.1 s at 100 ms). A process that exits
    first takes its writers and the repair with it: the reader never delivers the held messages,
    and the bag ends that topic early. Seen in 4 of 41 recorded `qmlp sim` runs on a loaded 2-core
    machine: the last 30-536 messages of /clock, /joint_states, /qmlp/observation or /qmlp/step
    missing, the recorder's own counts as short as the bag's, the run reported ok. A reader that
    lags or was killed (its endpoint lingers until its lease ends) costs the whole `timeout_s`."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    late = []
    for pub in publishers:
        if pub is None:
            continue
        left_ns = max(0, int((deadline - time.monotonic()) * 1e9))
        if not pub.wait_for_all_acked(Duration(nanoseconds=left_ns)):
            late.append(pub.topic_name)
    return late


def set_wakeup_preemption(preempt: bool) -> bool:
    """Every thread of this process under Linux's SCHED_OTHER (`preempt`, the default) or SCHED_BATCH; returns
    whether it could be applied (False off Linux, or where the kernel refuses; the process runs on as it was).

    A SCHED_BATCH thread that a message wakes does not preempt the thread running on its CPU: it runs at the
    next scheduling point (that thread blocks, or its time slice ends). Its share of the CPU (nice) is the same.
    For the parts of the loop whose timing does not matter this keeps them from cutting into the policy node:
    on a 2-core machine the policy node's publish of a command wakes the bridge's and the recorder's DDS and
    loop threads, and one of them preempting the publishing thread was what made its p99 state-to-command
    latency (benchmarks/README.md, issue 13's tail latency). The recorder runs so always; the bridge in
    lockstep (it waits for that command, so running a moment later loses nothing), not in realtime (its ticks
    must wake on time). Threads started later inherit the policy of the thread that starts them."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    policy = os.SCHED_OTHER if preempt else os.SCHED_BATCH
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    ok = False
    for tid in tids:
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(0))
            ok = True
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except OSError:  # not allowed here (e.g. a real-time policy set from outside): leave it
            return False
    return ok


# --- the fast path: a wait set over a few subscriptions --------------------------------------
class Pump:
    """Waits on the given subscriptions only, takes every message that is ready and hands it
    to the subscription's own callback.

    Everything else of the node (services, parameter services) still goes through an
    ordinary executor, spun by the caller. A message taken here is never seen by an executor,
    and vice versa: each message is handled exactly once, by the same callback, whichever path
    takes it. Uses `_rclpy.WaitSet` (private: see the module docstring).
    """

    def __init__(self, node: Any, subscriptions: Iterable[Any], wake_on: Iterable[Any] | None = None) -> None:
        """`wake_on`: the subscriptions whose messages end a wait (default all); after a wait, every
        subscription's ready messages are taken, in the order given (the robot policy node takes /clock
        before the state it came with, but is not woken for /clock alone)."""
        self.subs = list(subscriptions)
        self.wake_on = self.subs if wake_on is None else list(wake_on)
        self._ws = _rclpy.WaitSet(len(self.wake_on), 0, 0, 0, 0, 0, node.context.handle)

    def wait(self, timeout_s: float) -> None:
        """Block until a `wake_on` subscription has a message or `timeout_s` has passed; takes nothing."""
        ws = self._ws
        ws.clear_entities()
        for s in self.wake_on:
            ws.add_subscription(s.handle)
        ws.wait(max(0, int(timeout_s * 1e9)))

    def pump(self, timeout_s: float) -> int:
        """Wait up to `timeout_s` for a message, then handle all that are ready; returns how many."""
        self.wait(timeout_s)
        n = 0
        for s in self.subs:
            while True:
                taken = s.handle.take_message(s.msg_type, s.raw)
                if taken is None:
                    break
                s.callback(taken[0])
                n += 1
        return n
