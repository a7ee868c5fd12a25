"""Validating a policy file for a running policy node: everything that can fail, before the swap.

Pure functions (no ROS), so the rules are unit-testable and the node's parameter callback
stays a thin shell: resolve the path (links included), enforce `policy_dir`, load and check
the file (format, checksum, shapes: policies.policy_file, or policies.onnx_policy for an
ONNX file), check its dims against the dims the node runs with, and build the actor of the
node's backend:

| backend       | a policy file (.safetensors)              | an ONNX file (`qmlp export --onnx`) |
|---------------|-------------------------------------------|-------------------------------------|
| `numpy`       | NumpyActor                                | rejected: needs backend onnxruntime |
| `onnxruntime` | exported in memory, run by onnxruntime    | run by onnxruntime as it is         |
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from policies.onnx_policy import is_onnx_file
from policies.policy_file import Policy, PolicyFileError, load_policy

BACKENDS = ("numpy", "onnxruntime")


class SwapRejected(ValueError):
    """A policy file the node will not load; the message is the SetParametersResult reason."""


@dataclass(frozen=True)
class Candidate:
    path: str
    """the resolved path"""
    policy: Policy
    actor: Callable[[np.ndarray], np.ndarray]
    """NumpyActor or OnnxActor, by the backend: float32 observation -> float32 action; for a policy with an
    observation history, inside a policies.history.HistoryActor (reset it at each episode's start)"""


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
             env_id: str | None = None, backend: str = "numpy") -> Candidate:
    """Everything a swap checks, in order; raises SwapRejected with the reason."""
    if backend not in BACKENDS:
        raise SwapRejected(f"backend {backend!r} unknown; expected one of {', '.join(BACKENDS)}")
    real = resolve_inside(path, policy_dir)
    onnx = is_onnx_file(real)
    if onnx and backend != "onnxruntime":
        raise SwapRejected(f"{path}: is an ONNX file and this node runs backend {backend}; start the node with "
                           "backend onnxruntime to serve ONNX files, or pass the .safetensors policy file")
    pol: Policy
    try:
        if onnx:
            from policies.onnx_policy import load_onnx_policy

            pol = load_onnx_policy(real, obs_dim=obs_dim, act_dim=act_dim, env_id=env_id)
        else:
            pol = load_policy(real, obs_dim=obs_dim, act_dim=act_dim, env_id=env_id)
    except PolicyFileError as e:
        raise SwapRejected(str(e)) from None
    return Candidate(str(real), pol, make_actor(pol, backend))


def make_actor(pol: Policy, backend: str) -> Callable[[np.ndarray], np.ndarray]:
    """The backend's actor of a loaded policy (an ONNX policy or a policy file, exported in memory),
    with the policy's observation history around it (policies.history; K = 1: the actor itself)."""
    if backend == "numpy":
        return pol.policy()
    from policies.onnx_policy import OnnxActor, OnnxPolicy, export_onnx

    model = pol.model if isinstance(pol, OnnxPolicy) else export_onnx(pol).SerializeToString()
    return pol.policy(OnnxActor(model, pol.card.input_dim, pol.card.act_dim))
