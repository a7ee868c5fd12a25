"""Loop speed: the in-process control loop against the ROS 2 loop, HalfCheetah-v5, in one run.

A benchmark, not a test. Four measurements, one after another, in a ROS domain of its own:
  in-process   SimCore.step + NumpyActor forward in one Python loop, no ROS (what `qmlp eval` runs)
  ros-record   `qmlp sim` lockstep with the recorder: bridge + policy node + recorder processes
  ros-bare     the same without the recorder (--no-bare skips it)
  realtime-10x `qmlp sim --mode realtime --rate-factor 0.1` recorded: period = dt / 10 (5 ms)
  robot-record `qmlp sim --interface robot` lockstep with the recorder: the same loop over the robot topics
               (/joint_states in, /effort_controller/commands out, effort commands; --no-robot skips it)
  backends     the policy node alone with `backend numpy` and `backend onnxruntime` (the same policy,
               exported with `qmlp export --onnx`): its own observation-to-action time, the round
               trip from an in-process publisher, and the actor's forward in-process, per backend
  graph changes `qmlp sim --mode realtime --rate-factor 0.2` (100 Hz, 1,000 steps) while 3 participants join,
               per variant (GRAPH_VARIANTS: none, plain rclpy joiners, `qmlp swap` from the command line, each
               also with configs/fastdds-udp-loopback.xml): steps without a fresh action, the policy node's
               observation-to-action max, the bridge's tick error max (--graph-repeats N, 0 skips it;
               --only-graph-changes runs it alone)
and for each ROS run: env steps/s (the bridge's own clock, and the bag's span), observation to
action latency percentiles (the policy node's own figure, and the bag's from recorder
reception times), and messages sent vs recorded per topic (policy_status / bridge_status
counts against the bag's). The targets of issue 7 are checked at the end.

    .venv/bin/python benchmarks/loop_speed.py                      # 3 x 1000 steps per run (~3 min with graph changes)
    .venv/bin/python benchmarks/loop_speed.py --episodes 1 --json  # shorter; JSON for scripts
    .venv/bin/python benchmarks/loop_speed.py --only-backends       # the backends section alone (~30 s)
    .venv/bin/python benchmarks/loop_speed.py --only-graph-changes --graph-repeats 4   # ~2 min per repeat

The policy is the shipped HalfCheetah Q-MLP if there is one, else the local training run's
best, else a random Q-MLP of the paper's size (the loop's speed does not depend on its weights).
Machine load matters: `uptime` is printed first; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ENV = "HalfCheetah-v5"
CANDIDATES = [ROOT / "policies/shipped/HalfCheetah-v5-td3-qmlp.safetensors",
              ROOT / "runs/HalfCheetah-v5-td3-qmlp-s0/best.safetensors"]
TARGETS = {"ros_lockstep_steps_per_s": 1000.0, "policy_p99_ms": 1.0, "lost_messages": 0,
           "realtime_within_1ms": 0.99}


def pick_policy(tmp: Path) -> tuple[Path, str]:
    import shutil

    for c in CANDIDATES:
        if c.is_file():
            dst = tmp / "policy.safetensors"
            shutil.copyfile(c, dst)  # a training run may rewrite best.safetensors meanwhile
            return dst, str(c.relative_to(ROOT))
    from policies.arch import ActorSpec
    from policies.networks import make_actor
    from policies.policy_file import PolicyCard, save_policy
    from sim_bridge.envs import env_info

    info = env_info(ENV)
    spec = ActorSpec.build("qmlp", info.obs_dim, info.act_dim, 256, kappa=1.0)
    net = make_actor(spec, info.action_low, info.action_high, seed=0)
    dst = tmp / "random-qmlp.safetensors"
    save_policy(dst, PolicyCard(ENV, spec, info.action_low, info.action_high, seed=0), net.state_dict())
    return dst, "random Q-MLP (hidden 256, kappa 1)"


def pct(v_ms: np.ndarray) -> dict[str, float]:
    p50, p95, p99 = np.percentile(v_ms, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(v_ms.max())}


# --- in-process ------------------------------------------------------------------------------
def in_process(policy: Path, steps: int) -> dict:
    from policies.policy_file import load_policy
    from sim_bridge.core import SimCore

    act = load_policy(policy).numpy_actor()
    core = SimCore(ENV)
    fwd = np.empty(steps)
    obs = core.reset(seed=0)
    t0 = time.perf_counter()
    for i in range(steps):
        t = time.perf_counter()
        a = act(obs.astype(np.float32))
        fwd[i] = time.perf_counter() - t
        r = core.step(a)
        obs = core.reset(seed=i) if r.terminated or r.truncated else r.obs
    wall = time.perf_counter() - t0
    core.close()
    return {"steps": steps, "steps_per_s": steps / wall, "forward_ms": pct(fwd * 1e3)}


# --- through ROS -----------------------------------------------------------------------------
def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a live process so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def ros_run(policy: Path, tmp: Path, name: str, episodes: int, record: bool, mode: str = "lockstep",
            rate_factor: float = 1.0, max_steps: int = 1000, interface: str = "qmlp") -> dict:
    """One `qmlp sim` run. With 3 or more episodes, also each part's CPU time and the wall time per step between
    the end of the first episode and the end of the last but one (`cpu_ms_per_step`, `wall_ms_per_step`): the
    loop's steady state, without start-up and exit; CPU per step is the steadier figure on a loaded machine."""
    from qmlp_ros.bag.analysis import analyze
    from qmlp_ros.launcher import SimConfig, SimRun, bridge_config
    from sim_bridge import topics as T

    bag = tmp / name if record else None
    cfg = SimConfig(env=ENV, policy=str(policy),
                    bridge=bridge_config(episodes=episodes, mode=mode, rate_factor=rate_factor, interface=interface),
                    bag=str(bag) if bag else None, max_episode_steps=max_steps, timeout=600,
                    log_dir=str(tmp / f"{name}-logs"))
    window: dict = {}
    with SimRun(cfg) as run:
        if episodes >= 3:  # read while every part is alive: the last episode's end is not waited for
            try:
                marks = []
                for k in (1, episodes - 1):
                    run.wait_for(lambda ends, k=k: len(ends) >= k, 600)
                    marks.append((time.monotonic(), {n: cpu_s(pid) for n, pid in run.pids.items()}))
                (t0, c0), (t1, c1) = marks
                steps = sum(e["length"] for e in run.episode_ends[1:episodes - 1])
                window = {"steps": steps, "wall_ms_per_step": (t1 - t0) / steps * 1e3,
                          "cpu_ms_per_step": {n: (c1[n] - c0[n]) / steps * 1e3 for n in c0}}
            except (TimeoutError, OSError):  # a part died or the run ended early: the result says why
                window = {}
        res = run.wait()
    out = {"ok": res.ok, "failures": res.failures, "steps_per_s_bridge": res.steps_per_s,
           "policy_latency_ms": res.policy_status.get("latency_ms"),
           "bridge": {k: res.bridge_status.get(k) for k in ("steps", "watchdog", "late", "missing", "stale",
                                                            "overruns", "elapsed_s")}}
    if window:
        out["steady"] = window
    if "period_error_ms" in res.bridge_status:
        out["bridge_period_error_ms"] = res.bridge_status["period_error_ms"]
    if not bag:
        return out
    a = analyze(bag)
    c = a.counts
    st, ps = res.bridge_status, res.policy_status
    n_eps = st.get("episodes", 0) + st.get("interrupted", 0)
    # what was sent, by the senders' own counts: an observation per step and per reset, minus drops
    obs_sent = st.get("steps", 0) + n_eps - st.get("dropped", 0)
    sent = {T.STEP: st.get("steps"), T.OBSERVATION: obs_sent, T.CLOCK: st.get("steps", 0) + n_eps,
            T.JOINT_STATES: st.get("steps", 0) + n_eps, T.ACTION: ps.get("actions")}
    if interface == "robot":  # the robot topics instead (the policy status counts states and commands)
        sent = {T.STEP: st.get("steps"), T.CLOCK: st.get("steps", 0) + n_eps, T.JOINT_STATES: obs_sent,
                T.EFFORT_COMMANDS: ps.get("commands", 0) + ps.get("zero_commands", 0)}
    out["messages"] = {t: {"sent": s, "recorded": c.get(t, 0), "lost": (s - c.get(t, 0)) if s is not None else None}
                       for t, s in sent.items()}
    out["policy_received_observations"] = ps.get("states" if interface == "robot" else "observations")
    out["bag_latency_ms"] = {k: a.latency_ms[k] for k in ("p50", "p95", "p99", "max")} if a.latency_ms else None
    out["steps_per_s_bag"] = a.loop["steps_per_s"]
    out["watchdog_steps_in_bag"] = a.steps["watchdog"]
    if a.jitter:
        out["jitter"] = {"within_1ms": a.jitter["within_1ms"], "abs_error_ms": a.jitter["abs_error_ms"],
                         "nominal_period_ms": a.jitter["nominal_period_ms"]}
    return out


# --- policy node backends ----------------------------------------------------------------------
BACKENDS = ("numpy", "onnxruntime")


def forward_times(policy: Path, onnx_path: Path, n: int) -> dict:
    """In-process forward of one observation per call, both backends alternating in blocks of 100."""
    from policies.onnx_policy import load_onnx_policy
    from policies.policy_file import load_policy

    actors = {"numpy": load_policy(policy).numpy_actor(), "onnxruntime": load_onnx_policy(onnx_path).onnx_actor()}
    obs = np.random.default_rng(0).standard_normal((n, actors["numpy"].obs_dim)).astype(np.float32)
    times = {b: [] for b in BACKENDS}
    for start in range(0, n, 100):
        for b in BACKENDS:
            act = actors[b]
            for x in obs[start:start + 100]:
                t = time.perf_counter()
                act(x)
                times[b].append(time.perf_counter() - t)
    return {b: pct(np.array(v) * 1e3) for b, v in times.items()}


def backend_run(policy: Path, obs_dim: int, backend: str, n: int, tmp: Path, warmup: int = 200) -> dict:
    """The policy node with `backend` answering n observations one at a time from an in-process peer."""
    import array
    import signal

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from sim_bridge import topics as T

    log = open(tmp / f"policy-node-{backend}.log", "wb")  # noqa: SIM115 - closed below
    node_proc = subprocess.Popen([sys.executable, "-m", "qmlp_ros", "policy-node", "--policy", str(policy),
                                  "--backend", backend], stdout=log, stderr=subprocess.STDOUT,
                                 env=os.environ | {"PYTHONUNBUFFERED": "1"}, start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    peer = rclpy.create_node("loop_speed_peer", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(peer)
    got: dict[int, float] = {}
    status: list[dict] = []
    pub = peer.create_publisher(JointState, T.OBSERVATION, T.qos("loop"))
    peer.create_subscription(JointState, T.ACTION, lambda m: got.__setitem__(T.stamp_to_ns(m.header.stamp),
                                                                             time.perf_counter()), T.qos("loop"))
    peer.create_subscription(String, T.POLICY_STATUS, lambda m: status.append(json.loads(m.data)), T.qos("latched"))
    try:
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 or peer.count_publishers(T.ACTION) == 0:
            ex.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline or node_proc.poll() is not None:
                raise RuntimeError(f"policy node ({backend}) did not come up; see {log.name}")
        xs = np.random.default_rng(1).standard_normal((warmup + n, obs_dim))
        rtt = np.empty(n)
        msg = JointState()
        msg.position = array.array("d", xs[0].tobytes())
        while not got:  # a probe until the node answers: both directions matched
            pub.publish(msg)
            ex.spin_once(timeout_sec=0.2)
            if time.monotonic() > deadline or node_proc.poll() is not None:
                raise RuntimeError(f"policy node ({backend}) never answered; see {log.name}")
        for k in range(warmup + n):
            stamp = (k + 1) * 10_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            msg.position = array.array("d", xs[k].tobytes())
            t0 = time.perf_counter()
            pub.publish(msg)
            while stamp not in got:
                ex.spin_once(timeout_sec=1.0)
                if time.perf_counter() - t0 > 10:
                    raise RuntimeError(f"no action for observation {k} from the {backend} node; see {log.name}")
            if k >= warmup:
                rtt[k - warmup] = got[stamp] - t0
        deadline = time.monotonic() + 5
        while not (status and status[-1].get("actions", 0) >= warmup + n) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
    finally:
        ex.shutdown()
        peer.destroy_node()
        rclpy.shutdown(context=ctx)
        if node_proc.poll() is None:
            os.kill(node_proc.pid, signal.SIGINT)
            try:
                node_proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(node_proc.pid, signal.SIGKILL)
                node_proc.wait(timeout=5)
        log.close()
    return {"observations": n, "round_trip_ms": pct(rtt * 1e3),
            "policy_latency_ms": (status[-1] if status else {}).get("latency_ms")}


def backends(policy: Path, tmp: Path, n: int) -> dict:
    from policies.onnx_policy import save_onnx
    from policies.policy_file import load_policy

    pol = load_policy(policy)
    onnx_path = save_onnx(pol, tmp / "policy.onnx")
    out = {"forward_ms": forward_times(policy, onnx_path, n)}
    for b in BACKENDS:
        out[b] = backend_run(policy if b == "numpy" else onnx_path, pol.card.obs_dim, b, n, tmp)
    return out


def render_backends(x: dict) -> list[str]:
    L = ["", f"policy node backends ({x['numpy']['observations']} observations each, one at a time), ms "
         "p50/p95/p99/max:",
         f"  {'backend':<12} {'forward in-process':<34} {'node: obs received -> action sent':<34} "
         f"{'round trip from a publisher':<34}"]
    for b in BACKENDS:
        L.append(f"  {b:<12} {fmt_lat(x['forward_ms'][b]):<34} {fmt_lat(x[b]['policy_latency_ms']):<34} "
                 f"{fmt_lat(x[b]['round_trip_ms']):<34}")
    return L


# --- graph changes ------------------------------------------------------------------------------
UDP_PROFILE = ROOT / "configs/fastdds-udp-loopback.xml"
GRAPH_VARIANTS = {  # name: (what joins, whether the loop and the joiners run with UDP_PROFILE)
    "none": (None, False),
    "bare": ("bare", False),
    "swap": ("swap", False),
    "bare+udp": ("bare", True),
    "swap+udp": ("swap", True),
}
"""none: no joins (the machine's own noise); bare: plain rclpy processes that create a node and sleep (a user's
tool: ros2 topic echo, rviz); swap: `qmlp swap` of the running policy from the command line; +udp: the loop's
parts and the joiners with FASTRTPS_DEFAULT_PROFILES_FILE=configs/fastdds-udp-loopback.xml (they listen on UDP
loopback only, so they never open each other's shared-memory ports); bare joiners stay plain even then"""
GRAPH_STEPS, GRAPH_JOINS = 1000, 3


def graph_worker(policy: Path, variant: str, steps: int, joins: int) -> dict:
    """One `qmlp sim --mode realtime --rate-factor 0.2` run (recorded), `joins` joiners once it is stepping."""
    from qmlp_ros.bag.analysis import analyze
    from qmlp_ros.graph_churn import Joiners
    from qmlp_ros.launcher import SimConfig, SimRun, bridge_config
    from sim_bridge import topics as T

    kind, _ = GRAPH_VARIANTS[variant]
    domain = int(os.environ["ROS_DOMAIN_ID"])
    with tempfile.TemporaryDirectory(prefix="qmlp-graph-") as tmp_s:
        tmp = Path(tmp_s)
        cfg = SimConfig(env=ENV, policy=str(policy), bag=str(tmp / "bag"), max_episode_steps=steps // 4, timeout=300,
                        bridge=bridge_config(episodes=4, mode="realtime", rate_factor=0.2), log_dir=str(tmp / "logs"))
        with SimRun(cfg) as run:
            run.wait_for(lambda ends: len(ends) >= 1, 150)
            made = []
            if kind is not None:
                argv = [sys.executable, "-m", "qmlp_ros", "swap", str(policy)] if kind == "swap" else None
                made = Joiners(domain, n=joins, gap_s=1.0, alive_s=1.5, argv=argv,
                               unset=() if kind == "swap" else ("FASTRTPS_DEFAULT_PROFILES_FILE",)).run()
            res = run.wait()
        a = analyze(tmp / "bag")
        flagged = [x for x in a.records.steps if x.flags & T.FLAG_LATE]
        bs, ps = res.bridge_status, res.policy_status
        return {"ok": res.ok, "steps": bs.get("steps"), "steps_without_fresh_action": bs.get("late", 0) + bs.get("missing", 0),
                "late": bs.get("late"), "missing": bs.get("missing"), "watchdog": bs.get("watchdog"),
                "overruns": bs.get("overruns"), "bridge_tick_error_max_ms": (bs.get("period_error_ms") or {}).get("max"),
                "tick_error_max_ms": step_gap_max_ms(tmp / "bag", 10.0),
                "obs_to_action_max_ms": (ps.get("latency_ms") or {}).get("max"),
                "near_joins": sum(any(j.start_ns <= x.log_ns <= (j.end_ns or j.start_ns) + 1.5e9 for j in made)
                                  for x in flagged),
                "joined": sum(1 for j in made if j.returncode == 0)}


def step_gap_max_ms(bag: Path, period_ms: float) -> float | None:
    """The bridge's longest interval between two steps of an episode beyond the period, ms, by the DDS source
    stamps of /qmlp/step (when the bridge published each). Its own tick error is taken before a tick's step and
    publishing, so a publish held up inside a tick shows as an overrun (the schedule restarts) rather than there."""
    from qmlp_ros.bag.reader import iter_messages
    from sim_bridge import topics as T

    prev: tuple[float, int] | None = None
    worst = None
    for m in iter_messages(bag, topics=[T.STEP]):
        ep = int(m.msg.position[3])
        if prev is not None and prev[1] == ep:
            gap = (m.publish_time - prev[0]) / 1e6 - period_ms
            worst = gap if worst is None else max(worst, gap)
        prev = (m.publish_time, ep)
    return worst


def graph_changes(policy: Path, repeats: int, variants: list[str]) -> dict:
    """Each variant `repeats` times, interleaved, each in a worker process of its own environment."""
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    for _ in range(repeats):
        for v in variants:
            env = dict(os.environ)
            env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
            if GRAPH_VARIANTS[v][1]:
                env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(UDP_PROFILE)
            p = subprocess.run([sys.executable, __file__, "--graph-worker", v, "--graph-policy", str(policy)],
                               env=env, capture_output=True, text=True, timeout=600)
            lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
            runs[v].append(json.loads(lines[-1]) if lines else {"ok": False, "error": (p.stderr or p.stdout)[-500:]})
    out: dict = {"steps": GRAPH_STEPS, "joins": GRAPH_JOINS, "rate_hz": 100, "runs": runs, "median": {}}
    for v, rs in runs.items():
        good = [x for x in rs if x.get("ok")]
        out["median"][v] = {k: (float(np.median([x[k] for x in good])) if good else None,
                                min((x[k] for x in good), default=None), max((x[k] for x in good), default=None))
                            for k in ("steps_without_fresh_action", "obs_to_action_max_ms", "tick_error_max_ms")}
        out["median"][v]["ok_runs"] = (len(good), len(rs))
    return out


def render_graph(g: dict) -> list[str]:
    L = ["", f"graph changes: {g['joins']} joins during {g['steps']} realtime steps at {g['rate_hz']} Hz (rate factor "
         "0.2, recorded); median [min-max] of the runs (tick error: the longest interval between two steps beyond the "
         "10 ms period, by the steps' DDS source stamps):",
         f"  {'variant':<10} {'runs ok':>7}  {'steps w/o fresh action':<24} {'obs->action max ms':<24} "
         f"{'tick error max ms':<24}"]

    def cell(t) -> str:
        med, lo, hi = t
        return "-" if med is None else f"{med:.0f} [{lo:.0f}-{hi:.0f}]"

    for v, m in g["median"].items():
        ok, n = m["ok_runs"]
        L.append(f"  {v:<10} {f'{ok}/{n}':>7}  {cell(m['steps_without_fresh_action']):<24} "
                 f"{cell(m['obs_to_action_max_ms']):<24} {cell(m['tick_error_max_ms']):<24}")
    return L


# --- report ------------------------------------------------------------------------------------
def fmt_lat(d: dict | None) -> str:
    return "-" if not d else " / ".join(f"{d[k]:.3f}" for k in ("p50", "p95", "p99", "max"))


def render(r: dict) -> str:
    L = [f"machine: {r['uptime']}  ({r['cpus']} CPUs)", f"policy: {r['policy']}", ""]
    if "in_process" not in r:  # --only-backends
        return "\n".join(L[:2] + render_backends(r["backends"]))
    ip = r["in_process"]
    L.append(f"{'run':<14} {'steps/s':>9} {'steps/s':>9}   {'obs->action ms p50/p95/p99/max':<34} {'':<34}")
    L.append(f"{'':<14} {'(bridge)':>9} {'(bag)':>9}   {'policy node':<34} {'bag (recorder times)':<34}")
    L.append(f"{'in-process':<14} {ip['steps_per_s']:>9,.0f} {'':>9}   {fmt_lat(ip['forward_ms']) + ' (forward)':<34}")
    for name in ("ros_record", "ros_bare", "realtime_10x", "robot_record"):
        x = r.get(name)
        if not x:
            continue
        bag_sps = f"{x['steps_per_s_bag']:,.0f}" if x.get("steps_per_s_bag") else "-"
        sps = f"{x['steps_per_s_bridge']:,.0f}" if x.get("steps_per_s_bridge") else "-"
        L.append(f"{name:<14} {sps:>9} {bag_sps:>9}   {fmt_lat(x['policy_latency_ms']):<34} "
                 f"{fmt_lat(x.get('bag_latency_ms')):<34}")
    steady = [(n, r[n]["steady"]) for n in ("ros_record", "ros_bare", "robot_record") if r.get(n, {}).get("steady")]
    if steady:
        L.append("")
        L.append(f"steady state (episode 2 to the last but one), ms per step: {'wall':>6}  CPU: "
                 + "  ".join(f"{p:>11}" for p in ("bridge", "policy_node", "recorder")))
        for n, w in steady:
            c = w["cpu_ms_per_step"]
            L.append(f"  {n:<14} {w['steps']:>6} steps {'':>16}{w['wall_ms_per_step']:6.3f}       "
                     + "  ".join(f"{c[p]:11.3f}" if p in c else f"{'-':>11}" for p in ("bridge", "policy_node", "recorder")))
    for name in ("ros_record", "realtime_10x", "robot_record"):
        x = r.get(name)
        if x and "messages" in x:
            L.append("")
            L.append(f"{name}: messages sent (nodes' counts) vs recorded")
            for t, m in x["messages"].items():
                L.append(f"  {t:<20} sent {m['sent']!s:>7}  recorded {m['recorded']:>7}  lost {m['lost']!s:>4}")
            L.append(f"  bridge: {x['bridge']}")
        if x and x.get("jitter"):
            j = x["jitter"]
            L.append(f"  period {j['nominal_period_ms']:.1f} ms: {100 * j['within_1ms']:.2f}% within 1 ms (bag); "
                     f"|error| ms p50/p95/p99/max {fmt_lat(j['abs_error_ms'])}; bridge's own period error: "
                     f"{x.get('bridge_period_error_ms')}")
    if r.get("backends"):
        L += render_backends(r["backends"])
    if r.get("graph_changes"):
        L += render_graph(r["graph_changes"])
    L.append("")
    L.append("targets:")
    for k, (ok, got) in r["targets"].items():
        L.append(f"  {'MET ' if ok else 'MISS'} {k}: {got}")
    return "\n".join(L)


def check_targets(r: dict) -> dict:
    t = {}
    rec = r["ros_record"]
    sps = rec.get("steps_per_s_bridge") or 0
    t[f"ROS lockstep with recording >= {TARGETS['ros_lockstep_steps_per_s']:,.0f} steps/s"] = (
        sps >= TARGETS["ros_lockstep_steps_per_s"], f"{sps:,.0f}")
    p99 = (rec.get("policy_latency_ms") or {}).get("p99")
    t[f"policy node p99 <= {TARGETS['policy_p99_ms']} ms"] = (p99 is not None and p99 <= TARGETS["policy_p99_ms"],
                                                              f"{p99:.3f} ms" if p99 is not None else "-")
    robot = r.get("robot_record")
    if robot:
        sps = robot.get("steps_per_s_bridge") or 0
        t[f"robot interface lockstep with recording >= {TARGETS['ros_lockstep_steps_per_s']:,.0f} steps/s"] = (
            sps >= TARGETS["ros_lockstep_steps_per_s"], f"{sps:,.0f}")
        p99 = (robot.get("policy_latency_ms") or {}).get("p99")
        t[f"robot interface: policy node state to command p99 <= {TARGETS['policy_p99_ms']} ms"] = (
            p99 is not None and p99 <= TARGETS["policy_p99_ms"], f"{p99:.3f} ms" if p99 is not None else "-")
    lost = sum((m["lost"] or 0) for x in (rec, r.get("realtime_10x") or {}, robot or {})
               for m in x.get("messages", {}).values())
    t["zero recorded messages lost"] = (lost == 0, f"{lost} lost")
    rt_run = r.get("realtime_10x") or {}
    own = (rt_run.get("bridge_period_error_ms") or {}).get("within_1ms")
    rt = rt_run.get("jitter")
    w = rt["within_1ms"] if rt else None
    goal = TARGETS["realtime_within_1ms"]
    # "of schedule": the bridge's tick times against its schedule; the bag's receive intervals
    # add the recorder's own wake-up jitter and are shown beside it
    t[f"realtime 10x: >= {100 * goal:.0f}% of ticks within 1 ms of schedule (bridge)"] = (
        own is not None and own >= goal, f"{100 * own:.2f}%" if own is not None else "-")
    t[f"realtime 10x: >= {100 * goal:.0f}% of recorded periods within 1 ms (bag)"] = (
        w is not None and w >= goal, f"{100 * w:.2f}%" if w is not None else "-")
    return t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3, help="1000-step episodes per lockstep ROS run (default 3)")
    ap.add_argument("--realtime-steps", type=int, default=1000, help="steps of the realtime run (default 1000)")
    ap.add_argument("--no-bare", action="store_true", help="skip the lockstep run without the recorder")
    ap.add_argument("--no-robot", action="store_true", help="skip the robot-interface lockstep run")
    ap.add_argument("--no-realtime", action="store_true", help="skip the realtime run")
    ap.add_argument("--backend-steps", type=int, default=2000,
                    help="observations per policy-node backend (default 2000; 0 skips the section)")
    ap.add_argument("--only-backends", action="store_true", help="run the policy-node backends section alone")
    ap.add_argument("--graph-repeats", type=int, default=1,
                    help="runs per graph-change variant (default 1; 0 skips the section)")
    ap.add_argument("--graph-variants", nargs="+", choices=list(GRAPH_VARIANTS), default=list(GRAPH_VARIANTS))
    ap.add_argument("--only-graph-changes", action="store_true", help="run the graph-change section alone")
    ap.add_argument("--graph-worker", help=argparse.SUPPRESS)
    ap.add_argument("--graph-policy", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.graph_worker:  # one run of graph_changes, in its own process and environment
        print(json.dumps(graph_worker(Path(args.graph_policy), args.graph_worker, GRAPH_STEPS, GRAPH_JOINS)))
        return 0

    from qmlp_ros.testing import leased_domain

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    r: dict = {"uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
               "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="qmlp-loop-speed-") as tmp_s, leased_domain() as domain:
        tmp = Path(tmp_s)
        policy, r["policy"] = pick_policy(tmp)
        r["ros_domain"] = domain
        if args.only_backends:
            r["backends"] = backends(policy, tmp, args.backend_steps or 2000)
            print(json.dumps(r, indent=2) if args.json else render(r))
            return 0
        if args.only_graph_changes:
            r["graph_changes"] = graph_changes(policy, args.graph_repeats or 1, args.graph_variants)
            head = [f"machine: {r['uptime']}  ({r['cpus']} CPUs)", f"policy: {r['policy']}"]
            print(json.dumps(r, indent=2) if args.json else "\n".join(head + render_graph(r["graph_changes"])))
            return 0
        r["in_process"] = in_process(policy, 1000 * args.episodes)
        r["ros_record"] = ros_run(policy, tmp, "ros_record", args.episodes, record=True)
        if not args.no_bare:
            r["ros_bare"] = ros_run(policy, tmp, "ros_bare", args.episodes, record=False)
        if not args.no_realtime:
            r["realtime_10x"] = ros_run(policy, tmp, "realtime_10x", 1, record=True, mode="realtime",
                                        rate_factor=0.1, max_steps=args.realtime_steps)
        if not args.no_robot:
            r["robot_record"] = ros_run(policy, tmp, "robot_record", args.episodes, record=True, interface="robot")
        if args.backend_steps:
            r["backends"] = backends(policy, tmp, args.backend_steps)
        if args.graph_repeats:
            r["graph_changes"] = graph_changes(policy, args.graph_repeats, args.graph_variants)
    r["targets"] = check_targets(r)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(render(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
