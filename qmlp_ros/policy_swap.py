"""Validating a policy file for a running policy node: everything that can fail, before the swap.

Pure functions (no ROS), so the rules are unit-testable and the node's parameter callback
stays a thin shell: resolve the path (links included), enforce `policy_dir`, load and check
the file (format, checksum, shapes: policies.policy_file), and check its dims against the
dims the node runs with.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from policies.numpy_actor import NumpyActor
from policies.policy_file import Policy, PolicyFileError, load_policy


class SwapRejected(ValueError):
    """A policy file the node will not load; the message is the SetParametersResult reason."""


@dataclass(frozen=True)
class Candidate:
    path: str
    """the resolved path"""
    policy: Policy
    actor: NumpyActor


def resolve_inside(path: str, policy_dir: str | None) -> Path:
    """The real path of `path`; with `policy_dir`, it must lie inside it (after resolving links)."""
    if not path:
        raise SwapRejected("policy path is empty")
    p = Path(os.path.expanduser(path))
    try:
        real = p.resolve(strict=True)
    except FileNotFoundError:
        raise SwapRejected(f"{path}: no such file") from None
    except (OSError, RuntimeError) as e:  # RuntimeError: symlink loop
        raise SwapRejected(f"{path}: cannot be resolved ({e})") from None
    if policy_dir:
        root = Path(os.path.expanduser(policy_dir)).resolve()
        if not real.is_relative_to(root):
            via = "" if str(real) == str(p.absolute()) else f" (it resolves to {real})"
            raise SwapRejected(f"{path}: outside policy_dir {root}{via}; only files inside policy_dir may be loaded")
    return real


def validate(path: str, policy_dir: str | None, obs_dim: int | None, act_dim: int | None,
             env_id: str | None = None) -> Candidate:
    """Everything a swap checks, in order; raises SwapRejected with the reason."""
    real = resolve_inside(path, policy_dir)
    try:
        pol = load_policy(real, obs_dim=obs_dim, act_dim=act_dim, env_id=env_id)
    except PolicyFileError as e:
        raise SwapRejected(str(e)) from None
    return Candidate(str(real), pol, pol.numpy_actor())
