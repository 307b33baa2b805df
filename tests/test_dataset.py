"""trainer.dataset: collect logs (contract format, written with McapLog) -> split, scaled dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controller.nn_policy import TanhPolicy
from go2.constants import CONTROL_DT, N_DU, N_E, SAFETY_BOX
from go2.mcaplog import McapLog
from trainer.certificate import zoh
from trainer.dataset import DatasetError, load_dataset
from trainer.network import PretrainConfig, output_scale, pretrain

RNG_K = np.random.default_rng(42)
#: A fixed linear "teacher" for the synthetic logs (scaled so δu is O(10 N) on 5 % of the box).
K_TEACHER = RNG_K.normal(size=(N_DU, N_E)) * 10.0 / SAFETY_BOX
K_TEACHER[:, 10:] = 0.0  # e[10], e[11] carry markers (below), not dynamics
CODE = 1e-3  # e[11] = CODE * segment code
TICK = 1e-5  # e[10] = TICK * sample index


def _model(seg: int, pair: str, offset: float) -> dict:
    A = np.zeros((N_E, N_E))
    A[0:3, 3:6] = np.eye(3)
    A[6:9, 9:12] = np.eye(3)
    A[9, 1] = 100.0 + seg  # segment-specific, to tell the nominal model apart
    B = np.zeros((N_E, N_DU))
    B[3:6, 0:3] = B[3:6, 3:6] = np.eye(3) / 15.2
    B[9:12, :] = 0.1 * (seg + 1)
    return {
        "pair": pair, "segment": seg, "A": A.ravel().tolist(), "B": B.ravel().tolist(),
        "r": [0.19, 0.14, -0.27, -0.19, -0.14, -0.27], "u_d": [0, 0, 74.6, 0, 0, 74.6],
        "mass": 15.2, "inertia": np.diag([0.07, 0.26, 0.28]).ravel().tolist(),
        "target_offset_m": [offset, 0.0, 0.0],
    }


def _samples(n: int, code: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """e in 5 % of the box; e[11] carries the segment's code, e[10] the sample's index (for split checks)."""
    e = rng.uniform(-1, 1, size=(n, N_E)) * SAFETY_BOX * 0.05
    e[:, 11] = CODE * code
    e[:, 10] = TICK * np.arange(n)
    return e, -e @ K_TEACHER.T


def write_log(path: Path, segments: list[dict], collect_pair: str = "lfrh", seed: int = 0,
              mutate=None, chunk_size: int = 512 * 1024) -> Path:
    """segments: [{"pair", "segment", "n", "offset", "code", "model": bool}] in the contract format."""
    rng = np.random.default_rng(seed)
    meta = {"scenario": json.dumps({"name": "flat"}), "policy": "vbl", "collect_pair": collect_pair}
    t = 0.0
    with McapLog(path, metadata=meta, chunk_size=chunk_size) as log:
        for s in segments:
            if s.get("model", True):
                log.write("/dataset/model", t, _model(s["segment"], s["pair"], s["offset"]))
            e, du = _samples(s["n"], s["code"], rng)
            for k in range(s["n"]):
                msg = {"pair": s["pair"], "segment": s["segment"], "e": e[k].tolist(), "du": du[k].tolist()}
                if mutate is not None:
                    msg = mutate(s, k, msg)
                log.write("/dataset/sample", t, msg)
                t += CONTROL_DT
    return path


def _two_files(tmp_path: Path) -> list[Path]:
    a = write_log(tmp_path / "a.mcap", [
        {"pair": "lfrh", "segment": 0, "n": 300, "offset": 0.10, "code": 0.0},
        {"pair": "rflh", "segment": 1, "n": 120, "offset": 0.00, "code": 9.0},  # the other pair
        {"pair": "lfrh", "segment": 2, "n": 250, "offset": 0.05, "code": 1.0},
    ], seed=0)
    b = write_log(tmp_path / "b.mcap", [
        {"pair": "lfrh", "segment": 0, "n": 200, "offset": 0.02, "code": 2.0},  # same number, other file
        {"pair": "lfrh", "segment": 1, "n": 280, "offset": 0.15, "code": 3.0},
        {"pair": "rflh", "segment": 2, "n": 80, "offset": 0.01, "code": 9.0},
    ], seed=1)
    return [a, b]


def test_pair_filter_and_split_by_segment(tmp_path: Path) -> None:
    paths = _two_files(tmp_path)
    ds = load_dataset(paths, "lfrh", val_fraction=0.2, seed=0)
    c = ds.counts
    assert c["split"] == "segment" and c["files"] == 2 and c["segments"] == 4
    assert c["samples"] == 300 + 250 + 200 + 280
    assert c["samples_train"] + c["samples_val"] == c["samples"]
    assert c["samples_other_pair"] == 120 + 80
    assert len(ds.e_train) == c["samples_train"] and len(ds.du_val) == c["samples_val"]
    # No rflh sample got in; whole segments on each side, none on both.
    codes_train = set(np.round(np.unique(ds.e_train[:, 11]) / CODE, 6))
    codes_val = set(np.round(np.unique(ds.e_val[:, 11]) / CODE, 6))
    assert 9.0 not in codes_train | codes_val
    assert codes_train.isdisjoint(codes_val) and codes_train | codes_val == {0.0, 1.0, 2.0, 3.0}
    assert c["segments_train"] + c["segments_val"] == 4 and c["segments_val"] >= 1
    assert c["samples_val"] >= 0.2 * c["samples"]
    assert {k for k, _ in ds.segments_val}.issubset({str(p) for p in paths})
    # du is the teacher's δu of each sample.
    np.testing.assert_allclose(ds.du_train, -ds.e_train @ K_TEACHER.T, rtol=1e-12, atol=1e-9)
    # Nominal model: smallest target offset of the pair (b.mcap segment 0, 0.02 m), ZOH at 2 ms.
    nom = ds.nominal
    assert (Path(nom.file).name, nom.segment) == ("b.mcap", 0)
    assert c["nominal"]["segment"] == 0 and c["nominal"]["target_offset_norm_m"] == pytest.approx(0.02)
    A_ref = np.array(_model(0, "lfrh", 0.02)["A"]).reshape(N_E, N_E)
    B_ref = np.array(_model(0, "lfrh", 0.02)["B"]).reshape(N_E, N_DU)
    np.testing.assert_array_equal(nom.A, A_ref)
    A_d, B_d = zoh(A_ref, B_ref, CONTROL_DT)
    np.testing.assert_allclose(nom.A_d, A_d, rtol=1e-14)
    np.testing.assert_allclose(nom.B_d, B_d, rtol=1e-14)
    assert nom.u_d.shape == (6,) and nom.r_feet_world.shape == (2, 3) and nom.mass == 15.2
    assert ds.metadata[0]["collect_pair"] == "lfrh"
    # The other pair loads from the same files.
    ds2 = load_dataset(paths, "rflh", val_fraction=0.2)
    assert ds2.counts["samples"] == 200 and set(np.unique(ds2.e_train[:, 11])) == {9.0 * CODE}
    # Another seed may draw other held-out segments, never a mixed one.
    ds3 = load_dataset(paths, "lfrh", val_fraction=0.2, seed=3)
    assert set(np.unique(ds3.e_train[:, 11])).isdisjoint(set(np.unique(ds3.e_val[:, 11])))


def test_single_segment_falls_back_to_contiguous_split(tmp_path: Path) -> None:
    p = write_log(tmp_path / "one.mcap", [{"pair": "rflh", "segment": 7, "n": 200, "offset": 0.0, "code": 5.0}],
                  collect_pair="rflh")
    ds = load_dataset([p], "rflh", val_fraction=0.1)
    assert ds.counts["split"] == "contiguous" and ds.counts["samples_val"] == 20
    # The held-out samples are the last 10 % in time (e[10] holds the tick index).
    assert ds.e_train[:, 10].max() < ds.e_val[:, 10].min()
    np.testing.assert_allclose(ds.e_val[:, 10], np.arange(180, 200) * TICK)


def test_normalisation_is_the_policy_convention(tmp_path: Path) -> None:
    ds = load_dataset(_two_files(tmp_path), "lfrh", val_fraction=0.2)
    np.testing.assert_array_equal(ds.e_scale, SAFETY_BOX)
    np.testing.assert_allclose(ds.du_scale, output_scale(ds.du_train), rtol=0)
    np.testing.assert_allclose(ds.x_train * ds.e_scale, ds.e_train, rtol=1e-14)
    np.testing.assert_allclose(ds.y_val * ds.du_scale, ds.du_val, rtol=1e-14)
    # Any weights: the runtime policy on physical e equals du_scale * net(x).
    rng = np.random.default_rng(0)
    W = (rng.normal(size=(10, 12)), rng.normal(size=(10, 10)), rng.normal(size=(6, 10)))
    pol = TanhPolicy(*W, e_scale=ds.e_scale, du_scale=ds.du_scale)
    np.testing.assert_allclose(pol.batch(ds.e_val), ds.du_scale * pol.forward_scaled(ds.x_val), rtol=1e-12)
    # A network trained on (x, y) reproduces the teacher's δu in newtons on held-out segments.
    Wt, _ = pretrain(ds.x_train, ds.y_train, PretrainConfig(epochs=200, lr=1e-2, batch_size=64,
                                                                   patience=20, seed=0))
    pol = TanhPolicy(*Wt, e_scale=ds.e_scale, du_scale=ds.du_scale)
    err = np.mean((pol.batch(ds.e_val) - ds.du_val) ** 2)
    print(f"held-out relative MSE {err / np.mean(ds.du_val**2):.2e}")
    assert err / np.mean(ds.du_val**2) < 0.01
    rms = np.sqrt(np.mean(ds.du_val**2))
    for k in range(5):
        np.testing.assert_allclose(pol(ds.e_val[k]), ds.du_val[k], atol=0.3 * rms)


def _bad(tmp_path: Path, mutate, pair: str = "lfrh") -> Path:
    return write_log(tmp_path / "bad.mcap", [{"pair": pair, "segment": 0, "n": 30, "offset": 0.0, "code": 0.0},
                                             {"pair": pair, "segment": 1, "n": 30, "offset": 0.1, "code": 1.0}],
                     mutate=mutate)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda s, k, m: {**m, "e": m["e"][:11]} if k == 5 else m, "field e has 11 values, expected a list of 12"),
        (lambda s, k, m: {**m, "du": m["du"] + [1.0]} if k == 3 else m, "field du has 7 values"),
        (lambda s, k, m: {**m, "e": [float("nan")] + m["e"][1:]} if k == 2 else m, r"field e\[0\] is None \(NaN"),
        (lambda s, k, m: {**m, "du": "x"} if k == 0 else m, "field du has 'str'"),
        (lambda s, k, m: {k2: v for k2, v in m.items() if k2 != "segment"}, "field segment is None"),
        (lambda s, k, m: {**m, "pair": "diag"}, "field pair is 'diag', expected one of lfrh, rflh"),
    ],
)
def test_malformed_samples_refused(tmp_path: Path, mutate, match: str) -> None:
    p = _bad(tmp_path, mutate)
    with pytest.raises(DatasetError, match=match) as info:
        load_dataset([p], "lfrh")
    msg = str(info.value)
    assert "\n" not in msg and "bad.mcap" in msg and "/dataset/sample message" in msg


def test_bad_logs_refused(tmp_path: Path) -> None:
    good = _bad(tmp_path, None)
    # No samples of the requested pair.
    with pytest.raises(DatasetError, match=r"no /dataset/sample messages of pair 'rflh' \(samples found: lfrh 60\)"):
        load_dataset([good], "rflh")
    # Unknown pair, empty list, bad fraction.
    with pytest.raises(DatasetError, match="pair: 'xx' is not one of lfrh, rflh"):
        load_dataset([good], "xx")
    with pytest.raises(DatasetError, match="no log files"):
        load_dataset([], "lfrh")
    with pytest.raises(DatasetError, match="val_fraction"):
        load_dataset([good], "lfrh", val_fraction=1.0)
    # A segment without its model, and a model of the wrong shape.
    nomodel = write_log(tmp_path / "nomodel.mcap", [
        {"pair": "lfrh", "segment": 0, "n": 10, "offset": 0.0, "code": 0.0},
        {"pair": "lfrh", "segment": 4, "n": 10, "offset": 0.0, "code": 1.0, "model": False}])
    with pytest.raises(DatasetError, match="segment 4 of pair 'lfrh' has samples but no /dataset/model"):
        load_dataset([nomodel], "lfrh")
    badmodel = tmp_path / "badmodel.mcap"
    with McapLog(badmodel) as log:
        m = _model(0, "lfrh", 0.0)
        m["B"] = m["B"][:66]
        log.write("/dataset/model", 0.0, m)
    with pytest.raises(DatasetError, match="/dataset/model message 1: field B has 66 values, expected a list of 72"):
        load_dataset([badmodel], "lfrh")


def test_foreign_and_damaged_files_refused(tmp_path: Path) -> None:
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="other")
        w.finish()
    with pytest.raises(DatasetError, match="foreign MCAP"):
        load_dataset([foreign], "lfrh")
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    with pytest.raises(DatasetError, match="not an MCAP file"):
        load_dataset([text], "lfrh")
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset([tmp_path / "missing.mcap"], "lfrh")
    good = write_log(tmp_path / "good.mcap", [{"pair": "lfrh", "segment": 0, "n": 400, "offset": 0.0, "code": 0.0},
                                              {"pair": "lfrh", "segment": 1, "n": 400, "offset": 0.1, "code": 1.0}],
                     chunk_size=8192)
    raw = bytearray(good.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 64] = bytes(b ^ 0xA5 for b in raw[mid : mid + 64])
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="damaged at byte") as info:
        load_dataset([good, damaged], "lfrh")
    assert "damaged.mcap" in str(info.value) and "\n" not in str(info.value)
