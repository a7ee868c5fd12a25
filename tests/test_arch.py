"""Parameter counts against the paper's Table V, and the n_f formula."""

import json
import subprocess
import sys

import pytest

from policies.arch import ActorSpec, n_features, parameter_counts, total_parameters
from policies.presets import TABLE_V, TABLE_V_DIMS, TABLE_V_WEIGHTS_K, paper_preset


def test_n_features_formula():
    assert n_features(17, 1.0) == 153
    assert n_features(111, 0.1) == 62
    assert n_features(376, 0.02) == 28
    assert n_features(24, 1.0) == 300


CASES = [(fam, col) for fam in TABLE_V_DIMS for col in range(4)]


@pytest.mark.parametrize(("family", "column"), CASES)
def test_table_v_parameter_counts(family, column):
    """All twelve Q-MLP and twelve MLP counts of Table V, from the paper's v3 dims.

    The paper prints thousands with one decimal; its rounding is not consistent (HalfCheetah
    TD3 47,796 prints as 47.8k, Hopper SAC 20,676 as 20.6k), so we allow the 0.1k of one digit.
    """
    obs, act = TABLE_V_DIMS[family]
    algo = ("td3", "td3", "sac", "sac")[column]
    kind = ("qmlp", "mlp", "qmlp", "mlp")[column]
    hidden, kappa, _ = paper_preset(f"{family}-v3", algo, kind)
    spec = ActorSpec.build(kind, obs, act, hidden, kappa=kappa, algo=algo)
    assert abs(total_parameters(spec) - 1000 * TABLE_V_WEIGHTS_K[family][column]) < 100
    if kind == "qmlp":
        assert spec.n_f == n_features(obs, TABLE_V[(family, algo)].kappa)


def test_halfcheetah_td3_exact():
    spec = ActorSpec.build("qmlp", 17, 6, 192, kappa=1.0, algo="td3")
    parts = parameter_counts(spec)
    assert spec.n_f == 153
    assert sum(parts.values()) == 47_796
    assert parts["quadratic.A"] == parts["quadratic.B"] == 17 * 153
    assert parts["quadratic.W"] == 153 * 6 + 6


def test_sac_has_two_heads_td3_one():
    td3 = ActorSpec.build("lqmlp", 11, 3, 64, kappa=1.0, algo="td3")
    sac = ActorSpec.build("lqmlp", 11, 3, 64, kappa=1.0, algo="sac")
    d = {k: parameter_counts(sac)[k] - parameter_counts(td3)[k] for k in parameter_counts(td3)}
    assert d == {"mlp.hidden": 0, "mlp.heads": 64 * 3 + 3, "quadratic.A": 0, "quadratic.B": 0,
                 "quadratic.W": 66 * 3 + 3, "linear.L": 11 * 3 + 3}


def test_bad_specs_say_what_is_wrong():
    with pytest.raises(ValueError, match="unknown"):
        ActorSpec.build("cnn", 3, 1)
    with pytest.raises(ValueError, match="raise kappa"):
        ActorSpec.build("qmlp", 3, 1, kappa=0.01)


def test_cli_arch_json():
    out = subprocess.run([sys.executable, "-m", "qmlp_ros", "arch", "--obs-dim", "17", "--act-dim", "6",
                          "--actor", "qmlp", "--hidden", "192", "--kappa", "1", "--algo", "td3", "--json"],
                         capture_output=True, text=True, timeout=60, check=True)
    d = json.loads(out.stdout)
    assert d["n_f"] == 153
    assert d["parameters"] == 47_796


def test_cli_arch_needs_dims():
    out = subprocess.run([sys.executable, "-m", "qmlp_ros", "arch", "--obs-dim", "17"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "--obs-dim and --act-dim" in out.stderr
