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
and for each ROS run: env steps/s (the bridge's own clock, and the bag's span), observation to
action latency percentiles (the policy node's own figure, and the bag's from recorder
reception times), and messages sent vs recorded per topic (policy_status / bridge_status
counts against the bag's). The targets of issue 7 are checked at the end.

    .venv/bin/python benchmarks/loop_speed.py                      # 3 x 1000 steps per run (~1 min)
    .venv/bin/python benchmarks/loop_speed.py --episodes 1 --json  # shorter; JSON for scripts
    .venv/bin/python benchmarks/loop_speed.py --only-backends       # the backends section alone (~30 s)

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
def ros_run(policy: Path, tmp: Path, name: str, episodes: int, record: bool, mode: str = "lockstep",
            rate_factor: float = 1.0, max_steps: int = 1000, interface: str = "qmlp") -> dict:
    from qmlp_ros.bag.analysis import analyze
    from qmlp_ros.launcher import SimConfig, bridge_config, run_sim
    from sim_bridge import topics as T

    bag = tmp / name if record else None
    res = run_sim(SimConfig(env=ENV, policy=str(policy),
                            bridge=bridge_config(episodes=episodes, mode=mode, rate_factor=rate_factor,
                                                 interface=interface),
                            bag=str(bag) if bag else None, max_episode_steps=max_steps, timeout=600,
                            log_dir=str(tmp / f"{name}-logs")))
    out = {"ok": res.ok, "failures": res.failures, "steps_per_s_bridge": res.steps_per_s,
           "policy_latency_ms": res.policy_status.get("latency_ms"),
           "bridge": {k: res.bridge_status.get(k) for k in ("steps", "watchdog", "late", "missing", "stale",
                                                            "overruns", "elapsed_s")}}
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
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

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
    r["targets"] = check_targets(r)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(render(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
