"""`qmlp bag`: look into bags (ours and rosbag2's), repair killed recordings, analyse and compare runs.

  qmlp bag info BAG            topics, types, counts, duration, rates, run metadata
  qmlp bag recover BAG         rebuild a bag whose recorder was killed (SIGKILL, power loss)
  qmlp bag analyze BAG         returns, latencies, jitter, flags and swaps of a loop run
  qmlp bag compare A B         two runs side by side
  qmlp bag render BAG --out V  a video (.mp4, .gif) or a frame (.png) of the run, replayed from the bag

BAG is a bag directory (metadata.yaml + .mcap or .db3 files: rosbag2's mcap or sqlite3 storage)
or a single .mcap or .db3 file. `recover` rebuilds MCAP files only.
"""

from __future__ import annotations

import argparse
import sys

from .common import print_json
from .dataclass_args import DefaultsHelpFormatter
from .errors import CLIError


def register(sub) -> None:
    p = sub.add_parser("bag", help="inspect, recover, analyze and compare bags", description=__doc__)
    bsub = p.add_subparsers(dest="bag_command", metavar="SUBCOMMAND")

    i = bsub.add_parser("info", help="topics, types, counts, duration, rates")
    i.add_argument("bag", help="bag directory, .mcap or .db3 file")
    i.add_argument("--json", action="store_true", help="print a JSON object")
    i.set_defaults(func=run_info)

    r = bsub.add_parser("recover", help="rebuild a bag whose recorder was killed")
    r.add_argument("bag", help="bag directory or .mcap file")
    r.add_argument("--out", help="write the recovered bag here instead of in place")
    r.add_argument("--force", action="store_true", help="rewrite even a complete bag")
    r.add_argument("--json", action="store_true", help="print a JSON object")
    r.set_defaults(func=run_recover)

    a = bsub.add_parser("analyze", help="per-episode returns, action stats, latency, jitter, flags, swaps")
    a.add_argument("bag", help="bag directory, .mcap or .db3 file")
    a.add_argument("--json", action="store_true", help="print a JSON object")
    a.add_argument("--plot", metavar="DIR", help="write PNG plots into DIR")
    a.set_defaults(func=run_analyze)

    c = bsub.add_parser("compare", help="two runs side by side")
    c.add_argument("a", help="first bag")
    c.add_argument("b", help="second bag")
    c.add_argument("--json", action="store_true", help="print a JSON object")
    c.set_defaults(func=run_compare)

    v = bsub.add_parser("render", help="a video (.mp4, .gif) or one frame (.png) of the run, replayed from the bag",
                        description=RENDER_DOC, formatter_class=DefaultsHelpFormatter)
    v.add_argument("bag", help="bag directory, .mcap or .db3 file")
    v.add_argument("--out", required=True, help="output file: .mp4 (H.264), .gif, or .png (one frame: --episode, --at)")
    v.add_argument("--speed", type=float, default=1.0, help="playback speed; 1 = the env's real time (1 / dt)")
    v.add_argument("--stride", type=int, default=1, help="render every N-th recorded state (the frame rate is "
                   "divided by N, so the video keeps --speed)")
    v.add_argument("--episode", type=int, help="only this episode (index as in /qmlp/step, from 0); default all")
    v.add_argument("--at", type=int, metavar="STEP", help="only the frame of this step of each chosen episode "
                   "(0 = right after the reset)")
    v.add_argument("--width", type=int, default=480, help="pixels")
    v.add_argument("--height", type=int, default=320, help="pixels")
    v.add_argument("--camera", default="track", help="MuJoCo camera: a name or id of the model's, or free "
                   "(Gymnasium's default free camera); track follows the body")
    v.add_argument("--env", help="env id (default: the bag's run metadata)")
    v.add_argument("--source", choices=("auto", "state", "actions"), default="auto",
                   help="state: set each recorded /qmlp/sim_state; actions: replay the recorded actions from each "
                        "episode's seed (Box2D, or bags without sim_state); auto: state where the bag has it")
    v.add_argument("--floor", type=float, default=0.0, metavar="M", help="draw the floor M metres each way (0: the "
                   "model's own; Gymnasium's is 40 m, which a trained HalfCheetah passes in about 6 s)")
    v.add_argument("--fast", action="store_true", help="no shadows and no floor reflection: many times faster in "
                   "software rendering (EGL/OSMesa on a CPU), otherwise the same picture")
    v.add_argument("--no-overlay", action="store_true", help="no text (step, episode, return, flags) on the frames")
    v.add_argument("--json", action="store_true", help="print a JSON object")
    v.set_defaults(func=run_render)

    p.set_defaults(func=lambda args: p.print_help() or 2)


def _summary(path: str):
    from qmlp_ros.bag.reader import BagError, read_summary

    try:
        return read_summary(path)
    except BagError as e:
        raise CLIError(str(e)) from None


def run_info(args: argparse.Namespace) -> int:
    s = _summary(args.bag)
    if args.json:
        print_json(s.to_json())
        return 0
    print(f"bag:       {s.path}")
    print(f"files:     {', '.join(f.name for f in s.files)}  ({s.storage}; profile {s.profile or '-'}, "
          f"{s.library or '-'})")
    print(f"duration:  {s.duration_s:.3f} s   messages: {s.message_count}   chunks: {s.chunk_count}")
    if s.message_count:
        import datetime as dt

        start = dt.datetime.fromtimestamp(s.start_ns / 1e9, dt.UTC).isoformat(timespec="milliseconds")
        print(f"start:     {start}")
    width = max((len(t.name) for t in s.topics), default=5)
    twidth = max((len(t.type) for t in s.topics), default=4)
    print(f"{'topic':<{width}}  {'type':<{twidth}}  {'count':>9}  {'rate Hz':>9}  qos")
    for t in s.topics:
        rate = s.rate_hz(t)
        qos = "; ".join(sorted(set(_qos(q) for q in t.offered_qos_profiles))) or "-"
        print(f"{t.name:<{width}}  {t.type:<{twidth}}  {t.message_count:>9}  "
              f"{(f'{rate:.1f}' if rate else '-'):>9}  {qos}")
    run = s.metadata.get("qmlp_run")
    if run:
        print("run metadata:")
        for k, v in sorted(run[-1].items()):
            print(f"  {k}: {v if len(v) <= 100 else v[:97] + '...'}")
    return 0


def _qos(profile: dict) -> str:
    from qmlp_ros.bag.qos_yaml import describe

    return describe(profile)


def run_recover(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.reader import BagError
    from qmlp_ros.bag.recover import recover

    try:
        res = recover(args.bag, out=args.out, force=args.force)
    except BagError as e:
        raise CLIError(str(e)) from None
    if args.json:
        print_json(res.to_json())
        return 0
    if res.complete_before and not res.backup:
        print(f"{res.bag}: complete already ({res.messages} messages); nothing to recover (--force rewrites it)")
        return 0
    print(f"{res.bag}: recovered {res.messages} messages"
          + (f" (reading stopped at: {res.stopped_because})" if res.stopped_because else ""))
    for name, n in res.counts.items():
        print(f"  {name}  {n}")
    for b in res.backup:
        print(f"damaged original kept as {b}")
    if res.method == "in_place":
        print("finished in place: no room for a copy on its disk (the cut-off tail dropped, no .damaged backup)")
    return 0


def run_analyze(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.analysis import analyze, render
    from qmlp_ros.bag.reader import BagError

    try:
        a = analyze(args.bag)
    except BagError as e:
        raise CLIError(str(e)) from None
    written = []
    if args.plot:
        from qmlp_ros.bag.plots import write_plots

        try:
            written = write_plots(a, args.plot)
        except OSError as e:
            raise CLIError(f"cannot write plots into {args.plot}: {e}; choose a writable --plot DIR") from None
    if args.json:
        print_json(a.to_dict() | ({"plots": [str(p) for p in written]} if args.plot else {}))
        return 0
    print(render(a))
    if args.plot:
        print(f"plots:    {', '.join(str(p) for p in written) or 'none (nothing to plot)'}")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.analysis import analyze, compare, render_compare
    from qmlp_ros.bag.reader import BagError

    try:
        c = compare(analyze(args.a), analyze(args.b))
    except BagError as e:
        raise CLIError(str(e)) from None
    if args.json:
        print_json(c)
    else:
        print(render_compare(c))
    return 0


RENDER_DOC = """Replay a recorded run and write it as a video (MP4 or GIF) or one frame (PNG).

The env is rebuilt from the bag's run metadata. MuJoCo envs: each recorded /qmlp/sim_state
(the simulator's full state after every reset and step) is set into the model and rendered
offscreen by the env's own rgb_array path; Box2D envs (BipedalWalker), and bags without
/qmlp/sim_state: each episode is reset with its recorded seed and stepped with the recorded
actions, each reward checked against the bag's. Each episode's dynamics draw is applied to the
model. The overlay shows the step, episode, return so far and the step's flags (LATE,
WATCHDOG, CLIPPED, DROPPED). Frame rate: 1 / dt x --speed / --stride.

Headless: MuJoCo renders through MUJOCO_GL, else EGL, else OSMesa (the error says what to
install if neither works); the video is encoded by the ffmpeg of the imageio-ffmpeg wheel.
In software rendering a frame's time is mostly the shadow map and the floor's reflection:
--fast turns both off (about 15x faster, the same bodies, floor and camera)."""


def run_render(args: argparse.Namespace) -> int:
    from qmlp_ros.bag.reader import BagError
    from qmlp_ros.bag.render import render_bag

    try:
        res = render_bag(args.bag, args.out, speed=args.speed, stride=args.stride, episode=args.episode, at=args.at,
                         width=args.width, height=args.height, camera=args.camera, env=args.env, source=args.source,
                         overlay_text=not args.no_overlay, fast=args.fast, floor=args.floor)
    except BagError as e:
        raise CLIError(str(e)) from None
    if args.json:
        print_json(res.to_dict())
        return 0
    what = "1 frame" if res.out.suffix.lower() == ".png" else \
        f"{res.frames} frames at {res.fps:.3g} frames/s ({res.frames / res.fps:.2f} s)"
    print(f"{res.out}: {what} of {res.env}, {res.width}x{res.height}, camera {res.camera}, replayed from "
          f"{'the recorded states' if res.source == 'state' else 'the recorded actions'} ({res.gl})")
    print(f"took {res.total_s:.1f} s ({res.frames_per_s:.1f} frames/s; rendering {res.render_s:.1f} s)")
    if res.off_floor:
        ep, step = res.off_floor
        print(f"note: from episode {ep} step {step} the robot is past the drawn floor's edge (the physics floor goes "
              f"on); --floor 1000 draws it 1000 m each way")
    if res.diverged:
        ep, step, rec_r, rep_r = res.diverged
        print(f"WARNING: the replay diverged at episode {ep} step {step} (recorded reward {rec_r:.6g}, replayed "
              f"{rep_r:.6g}): frames after it are not the recorded run's", file=sys.stderr)
    return 0
