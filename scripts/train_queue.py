"""Run a queue of long `qmlp train` jobs in the background: N at a time, low priority, resumable.

    python scripts/train_queue.py run QUEUE --state DIR [--jobs 2] [--nice 19] [--qmlp ./qmlp]
    python scripts/train_queue.py pause  --state DIR     # SIGSTOP every running job (benchmarks), also
                                                         # those of queues whose state dirs sit beside DIR
    python scripts/train_queue.py resume --state DIR     # SIGCONT them
    python scripts/train_queue.py status --state DIR

QUEUE holds one job per line, `NAME: qmlp-train-flags` (blank lines and `#` comments skipped).
Every job must give `--out`. A job whose run directory already holds a checkpoint is continued with
`--resume` (and its `--seeds`), so killing the queue, or losing the machine, costs at most the
steps since the last checkpoint; a job that finished is recorded in DIR/done and skipped. Each
job's output goes to DIR/NAME.log. Jobs run in their own session, so pause/resume reach their
whole process group and no other process.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path


def parse_queue(path: Path) -> list[tuple[str, list[str]]]:
    jobs = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name, sep, flags = line.partition(":")
        argv = shlex.split(flags)
        if not sep or "--out" not in argv:
            sys.exit(f"{path}:{n}: expected 'NAME: qmlp train flags ... --out DIR', got {line!r}")
        jobs.append((name.strip(), argv))
    return jobs


def flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def resumable(argv: list[str]) -> list[str] | None:
    """The `--resume` form of a job if its own run directory holds a checkpoint, else None.

    A job is found by what names its run directory (`--out`, env, algo, actor, the first seed), never by
    its `--out` alone: other jobs' runs share that parent directory."""
    out, seeds = flag(argv, "--out"), flag(argv, "--seeds")
    if not seeds:  # one seed: --out is the run directory itself
        run_dir = Path(out) if out else None
        return ["--resume", out] if run_dir and (run_dir / "checkpoint" / "latest.json").exists() else None
    first = int(seeds.replace(",", "-").split("-")[0])
    names = {k: flag(argv, f"--{k}") for k in ("env", "algo", "actor")}
    run_dir = Path(out or "runs") / f"{names['env']}-{names['algo']}-{names['actor']}-s{first}"
    if not (run_dir / "checkpoint" / "latest.json").exists():
        return None
    return ["--resume", out or "runs", "--seeds", seeds] + [x for k, v in names.items() for x in (f"--{k}", v)]


def lower_priority(nice: int) -> None:
    """In the job's child, after its setsid: its nice value, and its session's autogroup's. With the kernel's
    autogroup scheduling (sched_autogroup_enabled, on by default), each session is a group that gets its share
    of the CPU as a whole whatever its processes' nice values, so nice-19 jobs in their own sessions still take
    CPU from the processes beside them: on this 2-core machine a CPU-bound loop took 0.56 s alone, 0.77 s beside
    two busy nice-19 sessions and 0.56 s again once their autogroups had nice 19 too (medians of 2). The group's
    own nice (/proc/self/autogroup) is what yields. Where there is no autogroup, nice alone does."""
    os.nice(nice)
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
    except OSError:
        pass


def run(args: argparse.Namespace) -> int:
    state = Path(args.state)
    state.mkdir(parents=True, exist_ok=True)
    done_file = state / "done"
    done = set(done_file.read_text().split()) if done_file.exists() else set()
    pending = [(n, a) for n, a in parse_queue(Path(args.queue)) if n not in done]
    running: dict[str, subprocess.Popen] = {}
    pids_file = state / "pids.json"

    def write_pids():
        pids_file.write_text(json.dumps({n: p.pid for n, p in running.items()}))

    def stop(signum, _frame):
        for p in running.values():
            os.killpg(p.pid, signal.SIGCONT)
            os.killpg(p.pid, signal.SIGINT)
        for p in running.values():
            p.wait(timeout=60)
        pids_file.unlink(missing_ok=True)
        sys.exit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    while pending or running:
        while pending and len(running) < args.jobs:
            name, argv = pending.pop(0)
            cmd = [args.qmlp, "train"] + (resumable(argv) or argv)
            with open(state / f"{name}.log", "a") as log:  # the child keeps its own copy of the descriptor
                log.write(f"\n== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(cmd)}\n")
                log.flush()
                running[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                                 preexec_fn=lambda: lower_priority(args.nice))
            print(f"started {name} (pid {running[name].pid}): {shlex.join(cmd)}", flush=True)
            write_pids()
        time.sleep(5)
        for name, p in list(running.items()):
            if p.poll() is None:
                continue
            del running[name]
            write_pids()
            if p.returncode == 0:
                with open(done_file, "a") as f:
                    f.write(name + "\n")
                print(f"done {name}", flush=True)
            else:
                print(f"FAILED {name} with status {p.returncode} (log {state / name}.log)", flush=True)
    pids_file.unlink(missing_ok=True)
    return 0


def signal_jobs(args: argparse.Namespace, sig: signal.Signals) -> int:
    """SIGSTOP/SIGCONT the jobs of DIR's queue and of every queue whose state directory sits beside it."""
    state = Path(args.state)
    pids = {}
    for pids_file in [state / "pids.json"] + sorted(set(state.parent.glob("*/pids.json")) - {state / "pids.json"}):
        if pids_file.exists():
            pids.update(json.loads(pids_file.read_text()))
    for name, pid in pids.items():
        try:
            os.killpg(pid, sig)
            print(f"{sig.name} {name} (process group {pid})")
        except ProcessLookupError:
            pass
    return 0


def status(args: argparse.Namespace) -> int:
    state = Path(args.state)
    pids_file = state / "pids.json"
    done = (state / "done").read_text().split() if (state / "done").exists() else []
    print("done:", ", ".join(done) or "none")
    print("running:", ", ".join(json.loads(pids_file.read_text())) if pids_file.exists() else "none")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=("run", "pause", "resume", "status"))
    ap.add_argument("queue", nargs="?")
    ap.add_argument("--state", required=True, help="directory of the queue's logs, pids and done list")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--nice", type=int, default=19)
    ap.add_argument("--qmlp", default=str(Path(__file__).resolve().parent.parent / "qmlp"))
    args = ap.parse_args()
    if args.command == "run":
        if not args.queue:
            ap.error("run needs a QUEUE file")
        return run(args)
    if args.command == "status":
        return status(args)
    return signal_jobs(args, signal.SIGSTOP if args.command == "pause" else signal.SIGCONT)


if __name__ == "__main__":
    sys.exit(main())
