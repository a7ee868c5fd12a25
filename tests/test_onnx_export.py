"""ONNX export: onnxruntime runs the exported graph as the numpy actor does, for every actor kind and both
algorithms; the file carries its card and refuses to load once altered; the policy node serves it."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from policies.arch import ACTOR_KINDS, ALGOS, ActorSpec
from policies.networks import make_actor
from policies.onnx_policy import INPUT, OUTPUT, is_onnx_file, load_onnx_policy, save_onnx
from policies.policy_file import PolicyCard, PolicyFileError, load_policy, save_policy
from qmlp_ros.policy_swap import SwapRejected, validate
from tests.ros_helpers import qmlp_cmd
from tests.test_policy_node import connected, peer, start_node  # noqa: F401  (peer: the fixture)

ENV, OBS, ACT = "HalfCheetah-v5", 17, 6
TOL = 1e-5


def tiny_policy(path, kind, algo, low=None, high=None, seed=0):
    """A small policy file written by the project's own functions (make_actor, save_policy)."""
    low = -np.ones(ACT) if low is None else np.asarray(low, float)
    high = np.ones(ACT) if high is None else np.asarray(high, float)
    spec = ActorSpec.build(kind, OBS, ACT, 32, kappa=1.0, algo=algo)
    actor = make_actor(spec, low, high, seed=seed)
    save_policy(path, PolicyCard(ENV, spec, list(map(float, low)), list(map(float, high)), seed=seed),
                actor.state_dict())
    return path


def session(path) -> ort.InferenceSession:
    """A plain onnxruntime session, as any user would make one (not the project's OnnxActor)."""
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def recorded_observations(actor, steps=300) -> np.ndarray:
    """Observations from stepping the env with the policy itself, across episode resets."""
    from sim_bridge.core import SimCore

    core = SimCore(ENV)
    obs, out = core.reset(seed=0), []
    for i in range(steps):
        out.append(obs)
        r = core.step(actor(obs.astype(np.float32)))
        obs = core.reset(seed=i + 1) if r.terminated or r.truncated or i % 100 == 99 else r.obs
    core.close()
    return np.asarray(out, np.float32)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("kind", ACTOR_KINDS)
def test_onnxruntime_matches_numpy_actor(tmp_path, kind, algo):
    src = tiny_policy(tmp_path / "p.safetensors", kind, algo)
    pol = load_policy(src)
    out = save_onnx(pol, tmp_path / "p.onnx")
    sess = session(out)
    (inp,), (outp,) = sess.get_inputs(), sess.get_outputs()
    assert (inp.name, inp.type, inp.shape[1]) == (INPUT, "tensor(float)", OBS) and isinstance(inp.shape[0], str)
    assert (outp.name, outp.type, outp.shape[1]) == (OUTPUT, "tensor(float)", ACT)

    numpy_actor = pol.numpy_actor()
    rand = np.random.default_rng(1).standard_normal((256, OBS)).astype(np.float32)
    rec = recorded_observations(numpy_actor)
    for x in (rand, rec):
        got = sess.run([OUTPUT], {INPUT: x})[0]
        assert got.dtype == np.float32 and got.shape == (len(x), ACT)
        np.testing.assert_allclose(got, numpy_actor(x), rtol=0, atol=TOL)
    for x in rec[:20]:  # batch 1, as the node runs it
        np.testing.assert_allclose(sess.run([OUTPUT], {INPUT: x[None]})[0][0], numpy_actor(x), rtol=0, atol=TOL)

    # the card travels in metadata_props
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert PolicyCard.from_json(meta["card"]) == pol.card
    assert meta["weights_sha256"] == pol.sha256
    assert (meta["env_id"], meta["kind"], meta["algo"], meta["obs_dim"], meta["act_dim"]) == (
        ENV, kind, algo, str(OBS), str(ACT))
    assert sess.get_modelmeta().custom_metadata_map["card"] == meta["card"]  # what a runtime sees


def test_action_in_env_units_and_sac_is_tanh_of_the_mean(tmp_path):
    """Asymmetric bounds: the output is scale * tanh(mean) + offset, the torch actor's forward, inside the bounds."""
    low, high = [-2.0, -0.5, 0.0, -1.0, 1.0, -3.0], [0.0, 1.5, 0.4, 1.0, 4.0, -1.0]
    pol = load_policy(tiny_policy(tmp_path / "sac.safetensors", "lqmlp", "sac", low, high))
    sess = session(save_onnx(pol, tmp_path / "sac.onnx"))
    x = (3 * np.random.default_rng(2).standard_normal((512, OBS))).astype(np.float32)
    got = sess.run([OUTPUT], {INPUT: x})[0]
    with torch.no_grad():
        net = pol.torch_actor()
        want = net(torch.from_numpy(x)).numpy()
        mean = net.pre_tanh(torch.from_numpy(x))["mu"].numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    np.testing.assert_allclose(got, pol.numpy_actor()(x), rtol=0, atol=TOL)
    scale, offset = (np.array(high) - low) / 2, (np.array(high) + low) / 2
    np.testing.assert_allclose(got, scale * np.tanh(mean) + offset, rtol=0, atol=TOL)
    assert (got >= np.array(low) - 1e-6).all() and (got <= np.array(high) + 1e-6).all()
    assert got.std(axis=0).min() > 0.01, "the test's observations must move every action"


def test_load_refuses_altered_or_foreign_files(tmp_path):
    pol = load_policy(tiny_policy(tmp_path / "p.safetensors", "qmlp", "td3"))
    good = save_onnx(pol, tmp_path / "p.onnx")
    loaded = load_onnx_policy(good, obs_dim=OBS, act_dim=ACT)
    assert loaded.sha256 == pol.sha256 and loaded.card == pol.card

    def variant(name, edit):
        m = onnx.load(str(good))
        edit(m)
        path = tmp_path / name
        onnx.save(m, str(path))
        return path

    def bump_weight(m):
        w = next(t for t in m.graph.initializer if t.name == "W.mu.weight")
        a = onnx.numpy_helper.to_array(w).copy()
        a[0, 0] += 1
        w.CopyFrom(onnx.numpy_helper.from_array(a, w.name))

    def relu_to_sigmoid(m):
        m.graph.node[1].op_type = "Sigmoid"

    def foreign(m):
        del m.metadata_props[:]

    cases = [(variant("weights.onnx", bump_weight), "checksum mismatch"),
             (variant("graph.onnx", relu_to_sigmoid), "graph is not the qmlp td3 actor"),
             (variant("foreign.onnx", foreign), "not a qmlp policy export")]
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"\x08\x07not a protobuf at all" * 3)
    cases.append((garbage, "is not an ONNX model"))
    for path, why in cases:
        with pytest.raises(PolicyFileError, match=why):
            load_onnx_policy(path)
    with pytest.raises(PolicyFileError, match="made for obs_dim 17, act_dim 6"):
        load_onnx_policy(good, obs_dim=11, act_dim=3)

    # file kind by content too: an .onnx renamed is still seen as ONNX, a policy file is not
    renamed = tmp_path / "renamed.bin"
    renamed.write_bytes(good.read_bytes())
    assert is_onnx_file(renamed) and not is_onnx_file(tmp_path / "p.safetensors")

    # the node's rules: numpy refuses ONNX files with the reason; onnxruntime serves both kinds
    with pytest.raises(SwapRejected, match="start the node with backend onnxruntime"):
        validate(str(good), None, OBS, ACT)
    x = np.random.default_rng(3).standard_normal(OBS).astype(np.float32)
    for path in (good, tmp_path / "p.safetensors"):
        cand = validate(str(path), None, OBS, ACT, backend="onnxruntime")
        np.testing.assert_allclose(cand.actor(x), pol.numpy_actor()(x), rtol=0, atol=TOL)
    with pytest.raises(SwapRejected, match="backend 'tensorrt' unknown"):
        validate(str(good), None, OBS, ACT, backend="tensorrt")


def test_export_cli(tmp_path):
    src = tiny_policy(tmp_path / "p.safetensors", "lmlp", "sac")
    r = subprocess.run(qmlp_cmd("export", str(src), "--onnx", str(tmp_path / "out/p.onnx"), "--json"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["max_abs_diff"] <= TOL and d["kind"] == "lmlp" and d["algo"] == "sac"
    assert load_onnx_policy(tmp_path / "out/p.onnx").sha256 == load_policy(src).sha256
    r = subprocess.run(qmlp_cmd("export", str(tmp_path / "missing.safetensors"), "--onnx", str(tmp_path / "x.onnx")),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no such file" in r.stderr


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_policy_node_onnxruntime_backend(procs, peer, tmp_path):  # noqa: F811
    """The real node with backend onnxruntime serves an ONNX file, swaps to another, and refuses what numpy would."""
    a = load_policy(tiny_policy(tmp_path / "a.safetensors", "qmlp", "td3", seed=0))
    b = load_policy(tiny_policy(tmp_path / "b.safetensors", "lqmlp", "td3", seed=1))
    a_onnx, b_onnx = save_onnx(a, tmp_path / "a.onnx"), save_onnx(b, tmp_path / "b.onnx")
    node = start_node(procs, a_onnx, "--backend", "onnxruntime")
    connected(peer, node)
    assert peer.active[-1]["backend"] == "onnxruntime" and peer.active[-1]["sha256"] == a.sha256
    x = np.random.default_rng(0).normal(size=OBS)
    np.testing.assert_allclose(peer.answer(x), a.numpy_actor()(x.astype(np.float32)), rtol=0, atol=TOL)
    n = len(peer.actions)
    peer.send(np.ones(5))  # bad input: no action, as under numpy
    np.testing.assert_allclose(peer.answer(x), a.numpy_actor()(x.astype(np.float32)), rtol=0, atol=TOL)
    assert len(peer.actions) == n + 1

    r = subprocess.run(qmlp_cmd("swap", str(b_onnx)), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("accepted"), r.stdout
    np.testing.assert_allclose(peer.answer(x), b.numpy_actor()(x.astype(np.float32)), rtol=0, atol=TOL)
    peer.wait(lambda: peer.status and peer.status[-1]["swaps"] == 1, 10, "status")
    assert peer.status[-1]["bad_length"] == 1 and "latency_ms" in peer.status[-1]
    assert node.stop() == 0


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_numpy_backend_refuses_an_onnx_file_at_start(procs, tmp_path):
    pol = load_policy(tiny_policy(tmp_path / "a.safetensors", "mlp", "td3"))
    node = start_node(procs, save_onnx(pol, tmp_path / "a.onnx"))
    assert node.wait(30) == 2
    assert "backend onnxruntime" in node.output()
