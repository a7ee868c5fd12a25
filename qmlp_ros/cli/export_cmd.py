"""`qmlp export POLICY --onnx OUT.onnx`: a policy's deterministic actor as an ONNX graph, for any ONNX runtime.

The graph has one input `observation` (batch x obs_dim, float32, batch dynamic) and one output
`action` (batch x act_dim, float32, in the env's action units); the policy card is in the
model's metadata (`metadata_props`, key `card`). After writing, the file is loaded back and
run with onnxruntime against the numpy actor on random observations; the largest difference
is printed. The layout is documented in policies/onnx_policy.py and the README.
"""

from __future__ import annotations

import argparse

from .common import print_json
from .errors import CLIError

CHECK_OBSERVATIONS = 256
CHECK_TOLERANCE = 1e-4
"""a sanity bound, not the parity figure: two float32 implementations differ by rounding (~1e-6 on the
shipped policies; tests/test_onnx_export.py holds 1e-5); a wrong graph differs by far more"""


def register(sub) -> None:
    p = sub.add_parser("export", help="export a policy's actor as ONNX (for C++ ros2_control, onnxruntime, ...)",
                       description=__doc__)
    p.add_argument("policy", help="a .safetensors policy file")
    p.add_argument("--onnx", required=True, metavar="OUT", help="write the ONNX graph here (e.g. policy.onnx)")
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    import numpy as np

    from policies.onnx_policy import load_onnx_policy, save_onnx
    from policies.policy_file import PolicyFileError, load_policy

    try:
        pol = load_policy(args.policy)
    except PolicyFileError as e:
        raise CLIError(str(e)) from None
    try:
        out = save_onnx(pol, args.onnx)
    except OSError as e:
        raise CLIError(f"cannot write {args.onnx}: {e.strerror or e}; choose a writable --onnx path") from None
    back = load_onnx_policy(out)
    x = np.random.default_rng(0).standard_normal((CHECK_OBSERVATIONS, pol.card.obs_dim)).astype(np.float32)
    diff = float(np.abs(back.onnx_actor()(x) - pol.numpy_actor()(x)).max())
    if not diff <= CHECK_TOLERANCE:
        raise CLIError(f"{out}: onnxruntime differs from the numpy actor by {diff:.3g} (> {CHECK_TOLERANCE:g}) on "
                       "random observations; please report this with the policy file")
    s = pol.card.spec
    if args.json:
        print_json({"policy": pol.path, "onnx": str(out), "bytes": out.stat().st_size, "kind": s.kind,
                    "algo": s.algo, "env": pol.card.env_id, "obs_dim": s.obs_dim, "act_dim": s.act_dim,
                    "weights_sha256": pol.sha256, "max_abs_diff": diff})
        return 0
    print(f"wrote {out} ({out.stat().st_size:,} bytes): {s.kind} {s.algo.upper()} actor for {pol.card.env_id}")
    print(f"  input  observation  float32 [batch, {s.obs_dim}]")
    print(f"  output action       float32 [batch, {s.act_dim}]  (env units: scale * tanh(.) + offset)")
    print(f"  metadata: card, weights_sha256 {pol.sha256[:12]}..., env_id, obs_dim, act_dim, action_low/high")
    print(f"  checked: onnxruntime vs numpy actor on {CHECK_OBSERVATIONS} random observations, "
          f"max |diff| {diff:.2g}")
    return 0
