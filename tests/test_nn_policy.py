"""controller.nn_policy: forward pass, model file round trip, and bad files."""

from __future__ import annotations

import subprocess
import sys
import timeit

import numpy as np
import pytest

from controller.nn_policy import MODEL_SHAPES, ModelError, TanhPolicy, load_model, save_model
from go2.constants import SAFETY_BOX


def _policy(seed: int = 0) -> TanhPolicy:
    rng = np.random.default_rng(seed)
    return TanhPolicy(
        rng.normal(size=(10, 12)),
        rng.normal(size=(10, 10)) * 0.5,
        rng.normal(size=(6, 10)),
        du_scale=rng.uniform(5.0, 50.0, size=6),
    )


def test_forward_matches_direct_formula() -> None:
    p = _policy()
    rng = np.random.default_rng(1)
    for _ in range(20):
        e = rng.normal(size=12) * SAFETY_BOX
        x = e / SAFETY_BOX
        want = p.du_scale * (p.W3 @ np.tanh(p.W2 @ np.tanh(p.W1 @ x)))
        got = p(e)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    E = rng.normal(size=(50, 12)) * SAFETY_BOX
    np.testing.assert_allclose(p.batch(E), np.array([p(e) for e in E]), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(p(np.zeros(12)), np.zeros(6))  # no biases: π(0) = 0


def test_call_returns_fresh_array() -> None:
    p = _policy()
    a = p(np.ones(12))
    b = p(-np.ones(12))
    assert not np.shares_memory(a, b)
    np.testing.assert_allclose(a, -b)  # odd function


def test_forward_timing() -> None:
    p = _policy()
    e = np.ones(12) * 0.1
    n = 2000
    best = min(timeit.repeat(lambda: p(e), number=n, repeat=5)) / n
    assert best < 20e-6  # ~2.5 µs here; loose bound for a shared, loaded machine


def test_no_torch_import() -> None:
    code = "import sys, controller.nn_policy; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_save_load_round_trip(tmp_path) -> None:
    p = _policy(3)
    cert = {"feasible": True, "P": np.eye(2), "logdet_Q1": -1.5, "lmi_min_eig": float("nan")}
    meta = {"pair": "lfrh", "epochs": 10}
    path = save_model(tmp_path / "net", p, cert, meta)
    assert path.suffix == ".npz"
    q, cert2, meta2 = load_model(path)
    for a, b in zip(p.weights, q.weights, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(p.e_scale, q.e_scale)
    np.testing.assert_array_equal(p.du_scale, q.du_scale)
    assert cert2["P"] == [[1.0, 0.0], [0.0, 1.0]]
    assert cert2["lmi_min_eig"] is None  # NaN is not JSON
    assert meta2["pair"] == "lfrh" and meta2["epochs"] == 10
    e = np.linspace(-1, 1, 12)
    np.testing.assert_array_equal(p(e), q(e))


def _write(path, **arrays) -> None:
    p = _policy()
    base = {"W1": p.W1, "W2": p.W2, "W3": p.W3, "e_scale": p.e_scale, "du_scale": p.du_scale}
    base.update(arrays)
    base = {k: v for k, v in base.items() if v is not None}
    np.savez(path, **base)


@pytest.mark.parametrize(
    ("arrays", "needle"),
    [
        ({"W1": np.zeros((10, 11))}, "W1 has shape (10, 11), expected (10, 12)"),
        ({"W3": np.zeros((5, 10))}, "W3 has shape (5, 10), expected (6, 10)"),
        ({"W2": np.full((10, 10), np.nan)}, "W2 (10, 10) holds NaN or inf"),
        ({"du_scale": None}, "array du_scale missing, expected shape (6,)"),
        ({"W1": np.zeros((10, 12), dtype=np.float32)}, "W1 has dtype float32"),
        ({}, "info_json missing"),
        ({"info_json": np.array("{not json")}, "info_json is not valid JSON"),
        ({"info_json": np.array('{"format": "other", "version": 1}')}, "info_json.format is 'other'"),
        ({"du_scale": -np.ones(6)}, "du_scale: values"),
    ],
)
def test_load_bad_files(tmp_path, arrays, needle) -> None:
    path = tmp_path / "bad.npz"
    if "info_json" not in arrays and arrays != {}:
        arrays = {**arrays, "info_json": np.array('{"format": "ultraslow-tanh-policy", "version": 1}')}
    _write(path, **arrays)
    with pytest.raises(ModelError) as exc:
        load_model(path)
    msg = str(exc.value)
    assert needle in msg
    assert "\n" not in msg


def test_load_missing_and_garbage(tmp_path) -> None:
    with pytest.raises(ModelError, match="no such model file"):
        load_model(tmp_path / "absent.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="not a readable"):
        load_model(junk)


def test_bad_pair_and_constructor_errors(tmp_path) -> None:
    with pytest.raises(ModelError, match="meta.pair"):
        save_model(tmp_path / "x.npz", _policy(), {}, {"pair": "diag"})
    with pytest.raises(ModelError, match="W2: shape"):
        TanhPolicy(np.zeros((10, 12)), np.zeros((10, 9)), np.zeros((6, 10)))
    assert set(MODEL_SHAPES) == {"W1", "W2", "W3", "e_scale", "du_scale"}
