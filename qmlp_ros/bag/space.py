"""Disk space for a recording: free space, a run's expected bag size, and where the logs go.

`qmlp sim` checks before it starts anything (`check_space`): less than `min_free_mb` free on the
bag's file system is an error (the recorder would stop at once); a run whose expected bag does
not fit above `min_free_mb` is a warning (the recorder will stop cleanly when it gets there).

The expected size is an upper bound from the topic rates of the contract (sim_bridge/topics.py):
every per-step topic (rate "every env step ..." or "one per observation") once per step and,
but for /qmlp/step, once per reset, for episodes x (time limit + 1) steps; each message at its
CDR size for this env (stand-in messages of the env's dimensions and joint names, serialized as
the bridge and the policy node publish them) plus MCAP's per-message cost (a 31-byte record
header and a 16-byte message index entry), and OVERHEAD on top for what is not per step (chunk
records, the 1 Hz status topics, metadata). A per-step topic this module does not know is counted
at the size of an observation with names. Episodes that end early make the bag smaller.
Measured (HalfCheetah-v5, six per-step topics): a real bag 1,689 bytes per step, the estimate
1,642 without OVERHEAD, 1,724 with it.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

DEFAULT_MIN_FREE_MB = 100.0
"""the recorder's and `qmlp sim`'s default min_free_mb: below this much free space on the bag's file
system the recorder stops cleanly, with a finished bag (0: no check)"""
MCAP_PER_MESSAGE = 31 + 16
"""bytes MCAP adds per message: record opcode and length (9), channel, sequence, two times (22); index entry (16)"""
OVERHEAD = 1.05
"""factor for chunk records, status topics and metadata beyond the per-step messages"""
MB = 1e6
LOG_ROOM_MB = 10.0
"""free space the parts' logs are given beside the bag, beyond the bag and min_free_mb"""


def existing_parent(path: Path | str) -> Path:
    """`path`, or its nearest parent that exists (a bag directory is made by the recorder)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def free_mb(path: Path | str) -> float:
    """MB (10^6 bytes) free to this user on the file system of `path` (or of its nearest existing parent)."""
    st = os.statvfs(existing_parent(path))
    return st.f_bavail * st.f_frsize / MB


def same_file_system(a: Path | str, b: Path | str) -> bool:
    return os.stat(existing_parent(a)).st_dev == os.stat(existing_parent(b)).st_dev


def per_step_topics() -> list[str]:
    """Contract topics published once per env step (and reset), from their rate."""
    from sim_bridge import topics as T

    return [t.name for t in T.TOPICS if t.rate.startswith(("every env step", "one per observation"))]


def bytes_per_step(env_id: str) -> dict[str, int]:
    """Bytes one message of each per-step topic takes in a bag of this env (CDR + MCAP_PER_MESSAGE)."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from sim_bridge import topics as T
    from sim_bridge.envs import info_of, make_env
    from sim_bridge.joints import joint_reader

    env = make_env(env_id)
    try:
        info, joints = info_of(env, env_id), list(joint_reader(env).names)
    finally:
        env.close()
    n = len(joints)
    known = {
        T.CLOCK: Clock(),
        T.OBSERVATION: JointState(position=[0.0] * info.obs_dim),
        T.ACTION: JointState(effort=[0.0] * info.act_dim),
        T.STEP: JointState(name=list(T.STEP_FIELDS), position=[0.0] * len(T.STEP_FIELDS),
                           effort=[0.0] * info.act_dim),
        T.JOINT_STATES: JointState(name=joints, position=[0.0] * n, velocity=[0.0] * n, effort=[0.0] * n),
    }
    other = JointState(name=[f"value{i:03d}" for i in range(info.obs_dim)], position=[0.0] * info.obs_dim)
    return {name: len(serialize_message(known.get(name, other))) + MCAP_PER_MESSAGE for name in per_step_topics()}


def expected_bag_mb(env_id: str, episodes: int, steps_per_episode: int) -> float:
    """Upper bound of a run's bag size, MB (module docstring)."""
    from sim_bridge import topics as T

    sizes = bytes_per_step(env_id)
    per_step = sum(sizes.values())
    per_reset = per_step - sizes.get(T.STEP, 0)
    return OVERHEAD * episodes * (steps_per_episode * per_step + per_reset) / MB


@dataclass(frozen=True)
class SpaceCheck:
    free_mb: float
    """free on the bag's file system now"""
    expected_mb: float
    min_free_mb: float

    @property
    def fits(self) -> bool:
        return self.free_mb - self.expected_mb >= self.min_free_mb

    def warning(self, bag: str) -> str:
        """The line `qmlp sim` prints when the run may not fit ('' when it fits)."""
        if self.fits:
            return ""
        room = max(0.0, self.free_mb - self.min_free_mb)
        return (f"warning: this run's bag may reach {self.expected_mb:.1f} MB, and the file system of {bag} has "
                f"{self.free_mb:.1f} MB free, {room:.1f} MB above --min-free-mb {self.min_free_mb:g}: the recorder "
                f"will stop when free space falls below {self.min_free_mb:g} MB (the bag finished, the run failed)"
                if self.min_free_mb > 0 else
                f"warning: this run's bag may reach {self.expected_mb:.1f} MB, and the file system of {bag} has "
                f"{self.free_mb:.1f} MB free: the recorder will stop when the disk is full (the bag recoverable "
                f"with qmlp bag recover)")


def check_space(bag: str, env_id: str, episodes: int, steps_per_episode: int, min_free_mb: float) -> SpaceCheck:
    """Free space against the expected bag. ValueError (the message says what to do) if the file
    system already has less than `min_free_mb` free: the recorder would record nothing."""
    free = free_mb(bag)
    if min_free_mb > 0 and free < min_free_mb:
        raise ValueError(f"only {free:.1f} MB free on the file system of {bag}, below --min-free-mb {min_free_mb:g}: "
                         f"the recorder would stop at once; free space, choose another --bag, or lower --min-free-mb")
    # the exact size needs the env's dimensions (an env made and closed): only where it may matter
    rough = episodes * (steps_per_episode + 1) * 64e3 / MB  # 64 kB a step is more than any supported env needs
    if free - rough >= min_free_mb + LOG_ROOM_MB:
        return SpaceCheck(free, 0.0, min_free_mb)
    return SpaceCheck(free, expected_bag_mb(env_id, episodes, steps_per_episode), min_free_mb)


def default_log_dir(bag: str | None, need_mb: float = 0.0) -> Path:
    """Where `qmlp sim` puts its parts' logs unless told (--log-dir).

    Beside the bag (`<parent>/.<name>-logs`, found with the bag) when its file system has room
    for the logs beyond `need_mb` (the expected bag and min_free_mb); otherwise, as without a
    bag, under the temp dir ($TMPDIR or /tmp, `qmlp-logs/<name>-<time>`): a disk filled by the bag
    must not take the logs that say why with it. If the temp dir is on the same file system as
    the bag, beside the bag is as good as anywhere, and it stays there.
    """
    tmp = Path(tempfile.gettempdir())
    if not bag:
        return tmp / f"qmlp-sim-{os.getpid()}"
    b = Path(bag)
    beside = b.parent / f".{b.name}-logs"
    if free_mb(b) - need_mb >= LOG_ROOM_MB or same_file_system(b, tmp):
        return beside
    return tmp / "qmlp-logs" / f"{b.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
