"""A policy as an ONNX graph: the deterministic actor for any ONNX runtime, and onnxruntime to run it.

    save_onnx(load_policy("best.safetensors"), "best.onnx")   # what `qmlp export --onnx` does
    pol = load_onnx_policy("best.onnx", obs_dim=17)           # checks as thorough as load_policy's
    actor = pol.onnx_actor()                                  # onnxruntime; actor(obs) -> action

The graph is written node by node with onnx's helper API from the policy file's tensors (no
torch at export). It computes exactly what `NumpyActor` computes, the deterministic action of
TD3 and SAC alike (SAC: tanh of the mean head; its log_std head is not in the graph):

    z      = relu(l2(relu(l1(x))))              l(x) = Gemm(x, weight, bias, transB=1) = x weight^T + bias
    pre    = mlp_heads.mu(z)
           + W.mu((A x) * (B x))                Q-MLP, LQ-MLP (A, B bias-free)
           + L.mu(x)                            L-MLP, LQ-MLP
    action = action_scale * tanh(pre) + action_offset

Interface (opset 17, IR version 8, so onnxruntime >= 1.14 and any runtime of opset 17 load it):

| name          | role   | shape                    | dtype   | meaning                                  |
|---------------|--------|--------------------------|---------|------------------------------------------|
| `observation` | input  | (batch, obs_dim)         | float32 | the env's observation, batch dynamic     |
| `action`      | output | (batch, act_dim)         | float32 | the action in the env's units (bounds applied by scale/offset) |

Initializers keep the policy file's tensor names and torch's (out, in) layout (`l1.weight`,
`A.weight`, `W.mu.bias`, `action_scale`, ...).

Metadata (`metadata_props`, string values):

| key                    | value                                                                 |
|------------------------|-----------------------------------------------------------------------|
| `format`               | `qmlp-policy-onnx`                                                    |
| `format_version`       | `1`                                                                   |
| `card`                 | the policy card, JSON, as in the policy file (`qmlp policy info --json`) |
| `weights_sha256`       | the source policy file's weights sha256: its identity (`/qmlp/active_policy`) |
| `graph_weights_sha256` | sha256 of the graph's initializers by the same rule; checked at load  |
| `env_id`, `kind`, `algo`, `obs_dim`, `act_dim` | from the card, for runtimes that read no JSON |
| `action_low`, `action_high` | JSON lists: the env's action bounds the output lies within      |

`load_onnx_policy` refuses (PolicyFileError, one line) a file that is not ONNX, not ours, of
another format version, whose initializers changed since export, whose graph is not the one the
exporter writes for its card, or whose dims are not the caller's.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qmlp_common.atomic import atomic_write_bytes

from .arch import has_linear, has_quadratic
from .policy_file import MAX_FILE_BYTES, Policy, PolicyCard, PolicyFileError, weights_sha256

FORMAT = "qmlp-policy-onnx"
FORMAT_VERSION = 1
OPSET = 17
IR_VERSION = 8
INPUT, OUTPUT = "observation", "action"
BATCH = "batch"
METADATA_KEYS = ("format", "format_version", "card", "weights_sha256", "graph_weights_sha256", "env_id", "kind",
                 "algo", "obs_dim", "act_dim", "action_low", "action_high")


def is_onnx_file(path: str | os.PathLike) -> bool:
    """True for a `.onnx` path, or a file whose bytes open as an ONNX model rather than a safetensors header.

    An ONNX ModelProto starts with field 1 (ir_version, a varint: byte 0x08); a safetensors file
    starts with its 8-byte header length followed by '{'.
    """
    p = Path(path)
    if p.suffix.lower() == ".onnx":
        return True
    try:
        with open(p, "rb") as f:
            head = f.read(9)
    except OSError:
        return False
    return len(head) == 9 and head[0] == 0x08 and head[8:9] != b"{"


# --- export ------------------------------------------------------------------------------------
def graph_tensors(card: PolicyCard, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The tensors the deterministic graph uses (SAC's log_std head left out), float32."""
    s = card.spec
    names = ["l1.weight", "l1.bias", "l2.weight", "l2.bias", "mlp_heads.mu.weight", "mlp_heads.mu.bias"]
    if has_quadratic(s.kind):
        names += ["A.weight", "B.weight", "W.mu.weight", "W.mu.bias"]
    if has_linear(s.kind):
        names += ["L.mu.weight", "L.mu.bias"]
    names += ["action_scale", "action_offset"]
    return {n: np.ascontiguousarray(tensors[n], dtype=np.float32) for n in names}


def _nodes(card: PolicyCard) -> list:
    """The graph's nodes for an actor of this card (names fixed, so a loaded graph can be compared)."""
    from onnx import helper

    s = card.spec

    def gemm(x: str, layer: str, out: str, bias: bool = True):
        ins = [x, f"{layer}.weight"] + ([f"{layer}.bias"] if bias else [])
        return helper.make_node("Gemm", ins, [out], name=f"{layer}", transB=1)

    nodes = [gemm(INPUT, "l1", "l1_out"), helper.make_node("Relu", ["l1_out"], ["h1"], name="relu1"),
             gemm("h1", "l2", "l2_out"), helper.make_node("Relu", ["l2_out"], ["h2"], name="relu2"),
             gemm("h2", "mlp_heads.mu", "mlp_mu")]
    pre = "mlp_mu"
    if has_quadratic(s.kind):
        nodes += [gemm(INPUT, "A", "ax", bias=False), gemm(INPUT, "B", "bx", bias=False),
                  helper.make_node("Mul", ["ax", "bx"], ["q"], name="quadratic_features"),
                  gemm("q", "W.mu", "w_mu"), helper.make_node("Add", [pre, "w_mu"], ["pre_q"], name="add_quadratic")]
        pre = "pre_q"
    if has_linear(s.kind):
        nodes += [gemm(INPUT, "L.mu", "l_mu"), helper.make_node("Add", [pre, "l_mu"], ["pre_l"], name="add_linear")]
        pre = "pre_l"
    nodes += [helper.make_node("Tanh", [pre], ["squashed"], name="tanh"),
              helper.make_node("Mul", ["squashed", "action_scale"], ["scaled"], name="scale"),
              helper.make_node("Add", ["scaled", "action_offset"], [OUTPUT], name="offset")]
    return nodes


def export_onnx(policy: Policy):
    """The ONNX ModelProto of a loaded policy's deterministic actor, its card in metadata_props."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    card = policy.card
    s = card.spec
    used = graph_tensors(card, policy.tensors)
    graph = helper.make_graph(
        _nodes(card), f"qmlp_{s.kind}_{s.algo}_actor",
        # an actor with an observation history (policies.history) takes the history's input_dim values
        inputs=[helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, [BATCH, s.input_dim])],
        outputs=[helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, [BATCH, s.act_dim])],
        initializer=[numpy_helper.from_array(v, name=k) for k, v in used.items()],
        doc_string=f"{s.kind} {s.algo} actor for {card.env_id}: action = scale * tanh(pre) + offset")
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION,
                              producer_name="qmlp-ros", producer_version=card.versions.get("qmlp-ros", ""),
                              doc_string="Deterministic actor exported by `qmlp export --onnx`; "
                                         "input 'observation' (batch, obs_dim) float32, output 'action' "
                                         "(batch, act_dim) float32 in the env's units; card in metadata 'card'")
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "card": card.to_json(),
            "weights_sha256": policy.sha256, "graph_weights_sha256": weights_sha256(used), "env_id": card.env_id,
            "kind": s.kind, "algo": s.algo, "obs_dim": str(s.obs_dim), "act_dim": str(s.act_dim),
            "action_low": json.dumps([float(x) for x in card.action_low]),
            "action_high": json.dumps([float(x) for x in card.action_high])}
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def save_onnx(policy: Policy, path: str | os.PathLike) -> Path:
    """Write the policy's ONNX graph atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, export_onnx(policy).SerializeToString())
    return path


# --- loading -----------------------------------------------------------------------------------
@dataclass
class OnnxPolicy(Policy):
    """A loaded ONNX policy: card, the graph's tensors, the source policy's sha256, and the model bytes.

    `numpy_actor()` works too (it reads the same tensors), so both backends can be compared.
    """

    model: bytes = field(default=b"", repr=False)

    def onnx_actor(self, threads: int = 1) -> OnnxActor:
        return OnnxActor(self.model, self.card.input_dim, self.card.act_dim, threads)


def load_onnx_policy(
    path: str | os.PathLike,
    *,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    env_id: str | None = None,
    max_bytes: int = MAX_FILE_BYTES,
) -> OnnxPolicy:
    """Read and check an ONNX file written by `save_onnx`; raise PolicyFileError on any problem."""
    import onnx
    from onnx import numpy_helper

    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise PolicyFileError(path, "no such file; pass the path of an .onnx file written by `qmlp export --onnx`") \
            from None
    except OSError as e:
        raise PolicyFileError(path, f"cannot be read: {e.strerror}") from None
    if not path.is_file():
        raise PolicyFileError(path, "is not a regular file")
    if st.st_size > max_bytes:
        raise PolicyFileError(path, f"is {st.st_size:,} bytes, over the {max_bytes:,}-byte limit for policy files; "
                              "it was not read")
    data = path.read_bytes()
    try:
        model = onnx.load_model_from_string(data)
    except Exception as e:  # protobuf's DecodeError and friends
        raise PolicyFileError(path, f"is not an ONNX model ({type(e).__name__}: {e})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("format") != FORMAT:
        raise PolicyFileError(path, f"is an ONNX model but not a qmlp policy export (metadata format "
                              f"{meta.get('format')!r}, expected {FORMAT!r}); export one with `qmlp export --onnx`")
    if meta.get("format_version") != str(FORMAT_VERSION):
        raise PolicyFileError(path, f"has ONNX export format version {meta.get('format_version')}, this qmlp-ros reads "
                              f"version {FORMAT_VERSION}; export it again with this qmlp-ros")
    try:
        card = PolicyCard.from_json(meta["card"])
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise PolicyFileError(path, f"card is unreadable: {e}") from None
    tensors = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    digest = weights_sha256(tensors)
    if digest != meta.get("graph_weights_sha256"):
        raise PolicyFileError(path, f"checksum mismatch: graph weights sha256 {digest[:12]}..., metadata says "
                              f"{str(meta.get('graph_weights_sha256'))[:12]}...; the file was modified after export")
    try:
        want = graph_tensors(card, tensors)
    except KeyError as e:
        raise PolicyFileError(path, f"graph lacks tensor {e} of the card's {card.spec.kind} actor") from None
    if set(want) != set(tensors) or _node_bytes(model.graph.node) != _node_bytes(_nodes(card)) \
            or not _interface_ok(model, card):
        raise PolicyFileError(path, f"graph is not the {card.spec.kind} {card.spec.algo} actor `qmlp export` writes "
                              "for its card (edited or optimised by another tool?); export it again")
    _check_bounds(path, card, tensors)
    if (obs_dim is not None and obs_dim != card.obs_dim) or (act_dim is not None and act_dim != card.act_dim):
        need = f"obs_dim {obs_dim}, act_dim {act_dim}" + (f" ({env_id})" if env_id else "")
        raise PolicyFileError(path, f"made for obs_dim {card.obs_dim}, act_dim {card.act_dim} ({card.env_id}); "
                              f"this needs {need}")
    return OnnxPolicy(card, tensors, str(meta.get("weights_sha256", "")), str(path), model=data)


def _node_bytes(nodes) -> list[bytes]:
    return [n.SerializeToString(deterministic=True) for n in nodes]


def _interface_ok(model, card: PolicyCard) -> bool:
    def sig(vi):
        dims = [d.dim_param or d.dim_value for d in vi.type.tensor_type.shape.dim]
        return vi.name, vi.type.tensor_type.elem_type, dims

    from onnx import TensorProto

    g = model.graph
    return ([sig(v) for v in g.input] == [(INPUT, TensorProto.FLOAT, [BATCH, card.input_dim])]
            and [sig(v) for v in g.output] == [(OUTPUT, TensorProto.FLOAT, [BATCH, card.act_dim])])


def _check_bounds(path: Path, card: PolicyCard, tensors: dict[str, np.ndarray]) -> None:
    s = card.spec
    for k, v in tensors.items():
        if not np.all(np.isfinite(v)):
            raise PolicyFileError(path, f"tensor {k} holds NaN or Inf")
    if len(card.action_low) != s.act_dim or len(card.action_high) != s.act_dim:
        raise PolicyFileError(path, f"card's action bounds have {len(card.action_low)}/{len(card.action_high)} "
                              f"values, act_dim is {s.act_dim}")
    low, high = np.asarray(card.action_low, np.float32), np.asarray(card.action_high, np.float32)
    if not (np.allclose(tensors["action_scale"], (high - low) / 2)
            and np.allclose(tensors["action_offset"], (high + low) / 2)):
        raise PolicyFileError(path, "card's action bounds disagree with the graph's action scale; the card was edited")


# --- running -----------------------------------------------------------------------------------
class OnnxActor:
    """`actor(obs) -> action` through onnxruntime, the same call as NumpyActor's (one observation or a batch).

    One intra-op thread and sequential execution: the graph is a few small matmuls, where a
    thread pool costs more in wake-ups than it saves, and the loop shares its cores.
    """

    def __init__(self, model: bytes, obs_dim: int, act_dim: int, threads: int = 1) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # errors only: no per-session info lines in the node's log
        self.session = ort.InferenceSession(model, sess_options=opts, providers=["CPUExecutionProvider"])
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self._outputs = [OUTPUT]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action for one observation (shape (obs_dim,)) or a batch (shape (B, obs_dim)), float32."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim == 1:
            return self.session.run(self._outputs, {INPUT: x.reshape(1, -1)})[0][0]
        return self.session.run(self._outputs, {INPUT: x})[0]
