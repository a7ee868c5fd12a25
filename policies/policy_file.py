"""The policy file: an actor's weights and its card in one safetensors file.

Layout: a safetensors file (8-byte little-endian header length, a JSON header, raw tensor
bytes). The header's `__metadata__` holds `format` ("qmlp-policy"), `format_version`, `card`
(JSON, see PolicyCard) and `weights_sha256`. Version 2 cards may carry `layout` (the
observation layout, policies.layout); version 1 files have none and still load. Version 3
is written for an actor with an observation history (`spec.obs_history` > 1, policies.history),
so that a qmlp-ros that cannot build its input refuses it by version instead of by shape;
every other file is still written as version 2. Loading
never executes code from the file: there is no pickle anywhere on this path, and a pickle or
torch.save file is refused before anything in it is interpreted.

Every problem raises PolicyFileError, whose message is one line naming the file and the
problem, and saying what to do where there is something to do.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from qmlp_common.atomic import atomic_write_bytes

from .arch import ActorSpec

FORMAT = "qmlp-policy"
FORMAT_VERSION = 2
HISTORY_FORMAT_VERSION = 3
"""the version of a file whose actor has an observation history (2 otherwise)"""
READ_VERSIONS = ("1", "2", "3")
"""format versions load_policy reads; 1 is 2 without the card's `layout`; 3 is 2 with `spec.obs_history` > 1"""
MAX_FILE_BYTES = 256 * 2**20
"""Largest policy file we read (256 MiB; a Humanoid Q-MLP is ~1 MB). Bigger ones are refused
before they are read, so a hostile multi-GB file cannot exhaust memory."""
_MAX_HEADER_BYTES = 16 * 2**20


class PolicyFileError(ValueError):
    """A policy file that cannot be used; str() is one line: '<path>: <problem>'."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path, self.problem = str(path), problem
        super().__init__(f"{path}: {problem}")


@dataclass
class PolicyCard:
    """What a policy file says about its actor: enough to run it and to know where it came from."""

    env_id: str
    """Gymnasium env id the actor was trained for"""
    spec: ActorSpec
    """architecture: kind, dims, hidden, n_f, kappa, algo"""
    action_low: list[float]
    action_high: list[float]
    init: str = "auto"
    train_steps: int = 0
    """environment steps of training behind these weights"""
    seed: int | None = None
    eval_return: float | None = None
    """mean return of the evaluation that selected these weights, if any"""
    versions: dict[str, str] = field(default_factory=dict)
    created: str = ""
    notes: str = ""
    layout: dict | None = None
    """observation layout (ObservationLayout.to_dict(): sources, clips, action joints and gears), or None:
    files written before layouts, and envs without one; sim_bridge.layouts.policy_layout falls back to the env id"""
    env_kwargs: dict = field(default_factory=dict)
    """the options its env was made with, gymnasium.make(env_id, **env_kwargs) (`qmlp train --env-kwargs`; e.g.
    {"include_cfrc_ext_in_observation": false}); {}: the env's defaults. `qmlp eval`, `qmlp sim` and the bridge
    make the same env from it"""
    train_perturbations: dict | None = None
    """the perturbations of the env it was trained in (sim_bridge.params.TRAIN_PERTURBATIONS names, lists for
    ranges: e.g. {"obs_latency_steps": [0, 2], "mass_scale": [0.8, 1.2]}); {} = none; None = not recorded
    (files written before training had perturbations: trained without any)"""

    @property
    def obs_dim(self) -> int:
        return self.spec.obs_dim

    @property
    def obs_history(self) -> int:
        """K: the actor sees the last K observations and K - 1 actions (policies.history); in the card's spec"""
        return self.spec.obs_history

    @property
    def input_dim(self) -> int:
        return self.spec.input_dim

    @property
    def act_dim(self) -> int:
        return self.spec.act_dim

    def to_json(self) -> str:
        d = asdict(self)
        d["spec"] = self.spec.to_dict()
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyCard:
        d = json.loads(text)
        d["spec"] = ActorSpec.from_dict(d["spec"])
        return cls(**d)


@dataclass
class Policy:
    """A loaded policy file: card, raw tensors, checksum, and where it came from."""

    card: PolicyCard
    tensors: dict[str, np.ndarray]
    sha256: str
    path: str = ""

    def numpy_actor(self):
        """The NumpyActor of these weights: input -> action (with a history, the input is the history's)."""
        from .numpy_actor import NumpyActor

        return NumpyActor(self.card.spec, self.tensors)

    def policy(self, actor=None):
        """observation -> action as this policy runs: `actor` (default the NumpyActor) with the card's
        observation history around it (policies.history; reset it at each episode's start)."""
        from .history import with_history

        c = self.card
        return with_history(self.numpy_actor() if actor is None else actor, c.spec, c.action_low, c.action_high)

    def torch_actor(self):
        """The torch Actor with these weights (imports torch)."""
        import torch

        from .networks import Actor

        actor = Actor(self.card.spec, self.card.action_low, self.card.action_high)
        actor.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in self.tensors.items()})
        return actor


def weights_sha256(tensors: dict[str, np.ndarray]) -> str:
    """sha256 over the tensors in name order: name, dtype, shape and little-endian bytes."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        h.update(f"{name}|{a.dtype.str}|{list(a.shape)}|".encode())
        h.update(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
    return h.hexdigest()


def software_versions() -> dict[str, str]:
    from importlib import metadata

    out = {}
    for pkg in ("qmlp-ros", "torch", "gymnasium", "mujoco", "numpy"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[pkg] = metadata.version(pkg)
    return out


def save_policy(path: str | os.PathLike, card: PolicyCard, state_dict) -> str:
    """Write a policy file atomically (temp file + rename); returns the weights' sha256.

    `state_dict` maps names to torch tensors or numpy arrays (an Actor's state_dict()).
    """
    from safetensors.numpy import save

    tensors = {k: (v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)) for k, v in state_dict.items()}
    tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in tensors.items()}
    if not card.versions:
        card.versions = software_versions()
    if not card.created:
        card.created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    digest = weights_sha256(tensors)
    version = HISTORY_FORMAT_VERSION if card.spec.obs_history > 1 else FORMAT_VERSION
    meta = {"format": FORMAT, "format_version": str(version), "card": card.to_json(), "weights_sha256": digest}
    data = save(tensors, metadata=meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    return digest


def _read_header(path: Path, data: bytes) -> tuple[dict, int]:
    # A safetensors header length may start with byte 0x80 (a length of 128 + 256 k): byte 8 opening
    # the JSON header tells such a file from a pickle (protocol 2+: 0x80) or a zip ("PK").
    if data[8:9] != b"{" and (data[:1] == b"\x80" or data[:2] == b"PK"):
        kind = "a pickle" if data[:1] == b"\x80" else "a zip (torch.save) archive"
        raise PolicyFileError(path, f"is {kind}, not a qmlp policy file; it was not unpickled (no code from it ran). "
                              "Export the weights with `qmlp` tooling (safetensors)")
    if len(data) < 8:
        raise PolicyFileError(path, f"is {len(data)} bytes: truncated or not a policy file")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER_BYTES or 8 + n > len(data):
        if n <= _MAX_HEADER_BYTES and data[8:9] == b"{":
            raise PolicyFileError(path, f"truncated: header says {n} bytes, file has {len(data) - 8} after the length")
        raise PolicyFileError(path, "is not a policy file (no safetensors header)")
    try:
        header = json.loads(data[8 : 8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PolicyFileError(path, f"is not a policy file (header is not JSON: {e})") from None
    if not isinstance(header, dict):
        raise PolicyFileError(path, "is not a policy file (header is not a JSON object)")
    return header, 8 + n


def load_policy(
    path: str | os.PathLike,
    *,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    env_id: str | None = None,
    max_bytes: int = MAX_FILE_BYTES,
) -> Policy:
    """Read and check a policy file; raise PolicyFileError on any problem.

    Checks, in order: the file exists and is a regular file of at most `max_bytes`; it is
    a safetensors file and not a pickle; its format and version are ours; no tensor data is
    missing (truncation); the weights' sha256 matches the card's (tampering); the tensors
    fit the card's architecture; and, when given, obs_dim / act_dim the caller needs.
    `env_id` only enriches the dims message (a policy may run on another env of equal dims).
    """
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise PolicyFileError(path, "no such file; pass the path of a .safetensors policy file "
                              "(`qmlp train` writes them under RUN_DIR/)") from None
    except OSError as e:
        raise PolicyFileError(path, f"cannot be read: {e.strerror}") from None
    if not path.is_file():
        raise PolicyFileError(path, "is not a regular file")
    if st.st_size > max_bytes:
        raise PolicyFileError(path, f"is {st.st_size:,} bytes, over the {max_bytes:,}-byte limit for policy files; "
                              "it was not read")
    data = path.read_bytes()
    header, data_start = _read_header(path, data)
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise PolicyFileError(path, f"is a safetensors file but not a qmlp policy (format {meta.get('format')!r}, "
                              f"expected {FORMAT!r})")
    if meta.get("format_version") not in READ_VERSIONS:
        raise PolicyFileError(path, f"has policy format version {meta.get('format_version')}, this qmlp-ros reads "
                              f"versions {', '.join(READ_VERSIONS)}; use a matching qmlp-ros version")
    ends = [int(v["data_offsets"][1]) for k, v in header.items() if k != "__metadata__"]
    need = max(ends, default=0)
    have = len(data) - data_start
    if have < need:
        raise PolicyFileError(path, f"truncated: {need:,} bytes of weights expected, {have:,} present")
    try:
        from safetensors.numpy import load

        tensors = load(data)
    except Exception as e:  # safetensors raises its own SafetensorError
        raise PolicyFileError(path, f"weights cannot be decoded: {e}") from None
    digest = weights_sha256(tensors)
    if digest != meta.get("weights_sha256"):
        raise PolicyFileError(path, f"checksum mismatch: weights sha256 {digest[:12]}..., card says "
                              f"{str(meta.get('weights_sha256'))[:12]}...; the file was modified after it was saved")
    try:
        card = PolicyCard.from_json(meta["card"])
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise PolicyFileError(path, f"card is unreadable: {e}") from None
    _check_shapes(path, card, tensors)
    _check_layout(path, card)
    if (obs_dim is not None and obs_dim != card.obs_dim) or (act_dim is not None and act_dim != card.act_dim):
        want = f"obs_dim {obs_dim}, act_dim {act_dim}" + (f" ({env_id})" if env_id else "")
        raise PolicyFileError(path, f"made for obs_dim {card.obs_dim}, act_dim {card.act_dim} ({card.env_id}); "
                              f"this needs {want}")
    return Policy(card, tensors, digest, str(path))


def _check_shapes(path: Path, card: PolicyCard, tensors: dict[str, np.ndarray]) -> None:
    import itertools

    s = card.spec
    N = s.input_dim  # the actor's input: obs_dim, or the observation history's width
    want = {"l1.weight": (s.hidden, N), "l1.bias": (s.hidden,), "l2.weight": (s.hidden, s.hidden),
            "l2.bias": (s.hidden,), "action_scale": (s.act_dim,), "action_offset": (s.act_dim,)}
    for h in s.heads:
        want[f"mlp_heads.{h}.weight"], want[f"mlp_heads.{h}.bias"] = (s.act_dim, s.hidden), (s.act_dim,)
        if s.n_f:
            want[f"W.{h}.weight"], want[f"W.{h}.bias"] = (s.act_dim, s.n_f), (s.act_dim,)
        if s.kind in ("lmlp", "lqmlp"):
            want[f"L.{h}.weight"], want[f"L.{h}.bias"] = (s.act_dim, N), (s.act_dim,)
    if s.n_f:
        want["A.weight"] = want["B.weight"] = (s.n_f, N)
    missing = sorted(set(want) - set(tensors))
    extra = sorted(set(tensors) - set(want))
    bad = [f"{k} {tuple(tensors[k].shape)} != {want[k]}" for k in want if k in tensors and tensors[k].shape != want[k]]
    if missing or extra or bad:
        parts = list(itertools.chain(
            [f"missing {', '.join(missing)}"] if missing else [], [f"unexpected {', '.join(extra)}"] if extra else [], bad))
        raise PolicyFileError(path, f"weights do not match the card's {s.kind} architecture: {'; '.join(parts)}")
    for k, v in tensors.items():
        if not np.all(np.isfinite(v)):
            raise PolicyFileError(path, f"tensor {k} holds NaN or Inf")
    if len(card.action_low) != s.act_dim or len(card.action_high) != s.act_dim:
        raise PolicyFileError(path, f"card's action bounds have {len(card.action_low)}/{len(card.action_high)} "
                              f"values, act_dim is {s.act_dim}")
    low, high = np.asarray(card.action_low, np.float32), np.asarray(card.action_high, np.float32)
    if not (np.allclose(tensors["action_scale"], (high - low) / 2) and np.allclose(tensors["action_offset"], (high + low) / 2)):
        raise PolicyFileError(path, "card's action bounds disagree with the weights' action scale; the card was edited")


def _check_layout(path: Path, card: PolicyCard) -> None:
    if card.layout is None:
        return
    from .layout import LayoutError, ObservationLayout

    try:
        lay = ObservationLayout.from_dict(card.layout)
    except LayoutError as e:
        raise PolicyFileError(path, f"card's observation layout is unreadable: {e}") from None
    if (lay.obs_dim, lay.act_dim) != (card.obs_dim, card.act_dim):
        raise PolicyFileError(path, f"card's observation layout has {lay.obs_dim} observation and {lay.act_dim} action "
                              f"elements, the actor {card.obs_dim} and {card.act_dim}; the card was edited")
