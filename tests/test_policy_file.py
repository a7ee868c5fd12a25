"""The policy file: round trip, every bad file gives its one-line error, and no code ever runs."""

import json
import pickle
import struct
import subprocess
import sys

import numpy as np
import pytest
import torch

from policies.arch import ActorSpec
from policies.networks import make_actor
from policies.policy_file import PolicyCard, PolicyFileError, load_policy, save_policy


def make_file(path, kind="qmlp", algo="td3", obs=17, act=6, low=-1.0, high=1.0):
    spec = ActorSpec.build(kind, obs, act, 32, kappa=1.0, algo=algo)
    actor = make_actor(spec, np.full(act, low), np.full(act, high), seed=3)
    card = PolicyCard("HalfCheetah-v5", spec, [low] * act, [high] * act, train_steps=123, seed=3, eval_return=42.0)
    save_policy(path, card, actor.state_dict())
    return actor


@pytest.mark.parametrize("kind", ["mlp", "qmlp", "lmlp", "lqmlp"])
@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_round_trip_bit_identical_actions(tmp_path, kind, algo):
    actor = make_file(tmp_path / "p.safetensors", kind, algo, low=-0.4, high=0.4)
    pol = load_policy(tmp_path / "p.safetensors", obs_dim=17, act_dim=6)
    x = torch.randn(50, 17)
    with torch.no_grad():
        assert torch.equal(actor(x), pol.torch_actor()(x))
    assert pol.card.train_steps == 123 and pol.card.eval_return == 42.0 and pol.card.spec == actor.spec
    assert pol.card.action_high == [0.4] * 6
    # the numpy actor (what the ROS node and evaluation run) is deterministic across loads
    a1 = pol.numpy_actor()(x.numpy())
    a2 = load_policy(tmp_path / "p.safetensors").numpy_actor()(x.numpy())
    assert np.array_equal(a1, a2)


def expect(path, pattern, **kw):
    with pytest.raises(PolicyFileError) as e:
        load_policy(path, **kw)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    assert pattern in msg, msg
    return msg


def test_missing(tmp_path):
    expect(tmp_path / "nope.safetensors", "no such file")


def test_truncated(tmp_path):
    p = tmp_path / "p.safetensors"
    make_file(p)
    data = p.read_bytes()
    for cut in (len(data) - 100, len(data) // 2, 200, 9, 3):
        p.write_bytes(data[:cut])
        with pytest.raises(PolicyFileError, match="truncated|not a policy"):
            load_policy(p)


def test_tampered_weights_fail_checksum(tmp_path):
    p = tmp_path / "p.safetensors"
    make_file(p)
    data = bytearray(p.read_bytes())
    data[-10] ^= 0xFF  # flip bits in the last tensor's bytes
    p.write_bytes(bytes(data))
    expect(p, "checksum mismatch")


def test_tampered_card_bounds(tmp_path):
    p = tmp_path / "p.safetensors"
    make_file(p)
    data = p.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    card = json.loads(header["__metadata__"]["card"])
    card["action_high"] = [9.0] * 6
    header["__metadata__"]["card"] = json.dumps(card)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    p.write_bytes(struct.pack("<Q", len(h)) + h + data[8 + n :])
    expect(p, "action bounds disagree")


def test_other_format_and_version(tmp_path):
    from safetensors.numpy import save

    p = tmp_path / "other.safetensors"
    p.write_bytes(save({"w": np.zeros(3, np.float32)}, metadata={"format": "pt"}))
    expect(p, "not a qmlp policy")
    p.write_bytes(save({"w": np.zeros(3, np.float32)}, metadata={"format": "qmlp-policy", "format_version": "99"}))
    expect(p, "format version 99")
    p.write_text("hello, I am a text file\n")
    expect(p, "not a policy file")


def test_wrong_dims(tmp_path):
    p = tmp_path / "p.safetensors"
    make_file(p)
    msg = expect(p, "made for obs_dim 17, act_dim 6", obs_dim=11, act_dim=3, env_id="Hopper-v5")
    assert "Hopper-v5" in msg


def test_oversized_file_not_read(tmp_path):
    p = tmp_path / "big.safetensors"
    with open(p, "wb") as f:
        f.truncate(300 * 2**20)  # sparse: 300 MiB on paper, no disk used
    expect(p, "over the")


class _Payload:
    def __reduce__(self):
        return (exec, ("open(__import__('os').environ['QMLP_PWNED'], 'w').write('ran')",))


@pytest.mark.parametrize("writer", ["pickle", "torch"])
def test_pickle_payload_never_runs(tmp_path, writer):
    marker = tmp_path / "pwned"
    p = tmp_path / "evil.safetensors"
    if writer == "pickle":
        p.write_bytes(pickle.dumps(_Payload()))
    else:
        torch.save({"state_dict": _Payload()}, p)
    code = ("import sys; from policies.policy_file import load_policy, PolicyFileError\n"
            "try:\n    load_policy(sys.argv[1])\nexcept PolicyFileError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=60,
                         env={"QMLP_PWNED": str(marker), "PATH": "/usr/bin:/bin"})
    assert "no code from it ran" in out.stdout, out.stdout + out.stderr
    assert not marker.exists()


def test_header_length_starting_with_0x80_is_no_pickle(tmp_path):
    """A safetensors header of 128 + 256 k bytes makes the file's first byte 0x80, as a pickle's is: still loads."""
    spec = ActorSpec.build("mlp", 17, 6, 32, algo="td3")
    actor = make_actor(spec, -np.ones(6), np.ones(6), seed=0)
    p = tmp_path / "p.safetensors"
    for pad in range(256):
        save_policy(p, PolicyCard("HalfCheetah-v5", spec, [-1.0] * 6, [1.0] * 6, notes="x" * pad), actor.state_dict())
        if p.read_bytes()[:1] == b"\x80":
            break
    assert p.read_bytes()[:1] == b"\x80"
    assert load_policy(p).card.notes == "x" * pad


def test_policy_info_cli(tmp_path):
    p = tmp_path / "p.safetensors"
    make_file(p)
    out = subprocess.run([sys.executable, "-m", "qmlp_ros", "policy", "info", str(p), "--json"],
                         capture_output=True, text=True, timeout=60, check=True)
    d = json.loads(out.stdout)
    assert d["env_id"] == "HalfCheetah-v5" and d["spec"]["n_f"] == 153 and len(d["weights_sha256"]) == 64
    bad = subprocess.run([sys.executable, "-m", "qmlp_ros", "policy", "info", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no such file" in bad.stderr
