"""trainer.config and trainer.pipeline: train -> three artifacts -> certify from the weights alone.

The synthetic dataset: the real Go2-like two-foot VBL model (15.2 kg, diag(0.07, 0.26, 0.28)
kg·m², the lfrh feet at the home pose, f_ref from ``reference_forces``), a linear teacher
δu = −K e with K from ``riccati(lqr_weights(2))``, e sampled uniformly in a fraction of the Table I
box, written through ``McapLog`` in the collect contract format.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

import trainer.certificate as certificate_module
from controller.nn_policy import TanhPolicy, load_model, save_model
from controller.vbl import lqr_weights, reference_forces, riccati, vbl_matrices
from go2.constants import CONTROL_DT, HOME_Q, PAIRS, SAFETY_BOX, leg_index
from go2.kinematics import feet_positions_base
from go2.mcaplog import McapLog
from trainer.config import ConfigError, TrainConfig
from trainer.network import TrainError
from trainer.pipeline import certify, sha256_file, teacher_gain, train

MASS = 15.2
INERTIA = np.diag([0.07, 0.26, 0.28])

CERTIFY_KEYS = {
    "feasible", "reason", "status", "solver", "sigma_cert_per_s", "lmi_min_eig", "verified", "verify", "logdet_P",
    "logdet_Q1", "semi_axes", "extent", "vbar_scales", "search", "teacher", "comparison",
    "volume_ratio_nn_over_teacher", "matches_stored", "ok", "model", "pair", "roa_config",
}
ROA_KEYS = {"feasible", "reason", "status", "solver", "sigma_cert_per_s", "lmi_min_eig", "verify", "logdet_P",
            "semi_axes", "extent"}
LOG_KEYS = {"iter", "mse_train", "mse_val", "frobenius", "logdet_Q1", "solver", "status", "seconds"}


def go2_model(pair: str = "lfrh", com_shift_m: float = 0.0):
    """(A, B, r_feet (2, 3), f_ref (2, 3)) of the two-foot VBL model at the home pose."""
    feet = feet_positions_base(HOME_Q)[[leg_index(leg) for leg in PAIRS[pair]]]
    a, b = feet[0, :2], feet[1, :2]
    d = b - a
    s = -(a @ d) / (d @ d) + com_shift_m / np.linalg.norm(d)  # the CoM on the support line
    com = np.r_[a + s * d, 0.0]
    r = feet - com
    f_ref = reference_forces(MASS, np.zeros(3), r)
    A, B = vbl_matrices(MASS, INERTIA, np.eye(3), r, f_ref)
    return A, B, r, f_ref


def write_go2_log(path: Path, pair: str, n_segments: int, n_per_segment: int, box_fraction: float,
                  seed: int = 0, other_pair_samples: int = 50) -> Path:
    """A collect log: n_segments hold segments of ``pair`` (CoM shifted along the support line per
    segment, so each has its own A, B, r, u_d), plus a few samples of the other pair."""
    rng = np.random.default_rng(seed)
    other = next(p for p in PAIRS if p != pair)
    meta = {"scenario": json.dumps({"name": "flat", "seed": seed}), "policy": "vbl", "collect_pair": pair}
    t = 0.0
    with McapLog(path, metadata=meta) as log:
        plan = [(pair, k, 0.01 * k) for k in range(n_segments)]
        plan.insert(1, (other, n_segments, 0.0))
        for p, seg, shift in plan:
            A, B, r, f_ref = go2_model(p, shift)
            K = teacher_gain(A, B)
            log.write("/dataset/model", t, {
                "pair": p, "segment": seg, "A": A.ravel().tolist(), "B": B.ravel().tolist(),
                "r": r.ravel().tolist(), "u_d": f_ref.ravel().tolist(), "mass": MASS,
                "inertia": INERTIA.ravel().tolist(), "target_offset_m": [shift, 0.5 * shift, 0.0],
            })
            n = other_pair_samples if p == other else n_per_segment
            e = rng.uniform(-1.0, 1.0, size=(n, 12)) * SAFETY_BOX * box_fraction
            du = -e @ K.T
            for k in range(n):
                log.write("/dataset/sample", t, {"pair": p, "segment": seg, "e": e[k].tolist(), "du": du[k].tolist()})
                t += CONTROL_DT
    return path


# --- config -------------------------------------------------------------------------------------


def test_config_defaults_follow_table_iv_and_load_from_yaml(tmp_path: Path) -> None:
    cfg = TrainConfig()
    assert (cfg.rho, cfg.eta_nn, cfg.eta_roa, cfg.batch_size, cfg.max_iter, cfg.tol, cfg.perturb) == (
        4000.0, 2000.0, 100.0, 512, 100, 0.08, 0.1)
    assert (cfg.admm_epochs, cfg.sigma, cfg.eps, cfg.scales) == (1500, 0.01, 0.01, None)
    adm = cfg.admm_config()
    assert adm.rho == 4000.0 and adm.tol_rel == 0.08 and adm.epochs == cfg.admm_epochs and not adm.final_certificate
    assert adm.batch_size == 0 and adm.roa.sigma == 0.01 and adm.roa.beta == pytest.approx(1 - 2 * 0.01 * 0.002)
    assert cfg.pretrain_config().epochs == cfg.pretrain_epochs
    p = tmp_path / "train.yaml"
    p.write_text("pretrain_epochs: 10\nadmm_epochs: 3\nsigma: 0.02\nsolvers: [scs]\ns1: 0.02\ns2: 0.005\nseed: 4\n")
    c = TrainConfig.from_yaml(p)
    assert (c.pretrain_epochs, c.admm_epochs, c.sigma, c.solvers, c.scales, c.seed) == (
        10, 3, 0.02, ("SCS",), (0.02, 0.005), 4)
    assert TrainConfig.from_dict(c.to_dict()) == c
    assert TrainConfig.from_yaml(_yaml(tmp_path, "")) == TrainConfig()


def _yaml(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("rhoo: 1\n", r"unknown field 'rhoo'; allowed: val_fraction, init_model, pretrain_epochs"),
        ("rho: fast\n", "field rho is 'fast', expected a finite number"),
        ("max_iter: 2.5\n", "field max_iter is 2.5, expected an integer"),
        ("rho: -1\n", "rho: -1.0, expected > 0"),
        ("admm_epochs: 0\n", "epochs: 0, expected >= 1"),
        ("solvers: [MOSEK]\n", "solvers is \\['MOSEK'\\], expected a non-empty list of CLARABEL, SCS"),
        ("val_fraction: 1.5\n", "val_fraction is 1.5, expected in \\(0, 1\\)"),
        ("s1: 0.02\n", "s1, s2 are 0.02, None, expected both set or both null"),
        ("sigma: 300\n", "sigma: 300.0 /s, expected < 1 / \\(2 dt\\)"),
        ("- 1\n- 2\n", "top level is list, expected a mapping"),
        ("rho: [1\n", "not valid YAML at line"),
    ],
)
def test_config_errors_are_one_line(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as info:
        TrainConfig.from_yaml(_yaml(tmp_path, text))
    assert "\n" not in str(info.value) and "c.yaml" in str(info.value)


# --- train and certify ----------------------------------------------------------------------------


def _check_artifacts(res, out: Path, paths: list[Path], pair: str) -> dict:
    assert res.model_path == out / f"{pair}.npz" and res.model_path.is_file()
    assert res.log_path == out / f"{pair}_train_log.json"
    assert res.plot_path == out / f"{pair}_frobenius.png"
    assert res.plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and res.plot_path.stat().st_size > 10_000
    policy, cert, meta = load_model(res.model_path)
    assert meta["pair"] == pair and meta["trained_by"] == "trainer.pipeline.train"
    files = meta["dataset"]["files"]
    assert [f["sha256"] for f in files] == [sha256_file(p) for p in paths]
    counts = meta["dataset"]["counts"]
    assert counts["samples_train"] > 0 and counts["samples_val"] > 0 and counts["split"] == "segment"
    assert counts["samples_other_pair"] > 0
    assert set(meta["seconds"]) == {"load", "pretrain", "admm", "certificate", "total"}
    assert meta["config"] == json.loads(json.dumps(TrainConfig.from_dict(meta["config"]).to_dict()))
    assert 0 <= meta["heldout_rel_mse"] == pytest.approx(res.heldout_rel_mse)
    nom = meta["nominal_model"]
    assert nom["segment"] == 0 and np.array(nom["A_d"]).shape == (12, 12) and np.array(nom["B"]).shape == (12, 6)
    assert cert["feasible"] == res.certificate.feasible and "teacher" in cert and "comparison" in cert
    assert meta["admm"]["frobenius"] == [e["frobenius"] for e in res.admm.log]
    assert meta["certify"]["vbar_scales"] == [list(res.admm.scales)]
    # The policy in the file is the one the result describes, in newtons.
    e = np.random.default_rng(0).uniform(-0.02, 0.02, size=(5, 12)) * SAFETY_BOX
    np.testing.assert_allclose(policy.batch(e), TanhPolicy(*res.admm.weights, policy.e_scale, policy.du_scale).batch(e))
    doc = json.loads(res.log_path.read_text())
    assert len(doc["iterations"]) == res.admm.n_iter >= 1
    for entry in doc["iterations"]:
        assert LOG_KEYS <= set(entry)
    return meta


def _check_certify(out: dict, res) -> None:
    assert CERTIFY_KEYS <= set(out), CERTIFY_KEYS - set(out)
    assert ROA_KEYS <= set(out["teacher"])
    json.dumps(out, allow_nan=False)  # strictly JSON-able
    # accepted exactly when the solver says optimal, the certified decay rate is at least half the
    # built-in one and every sampled point passes; otherwise a reason is given.
    sigma = out["roa_config"]["sigma_per_s"]
    want = (out["status"] == "optimal" and out["verify"].get("fraction") == 1.0
            and (out["sigma_cert_per_s"] or -1.0) >= 0.5 * sigma)
    assert out["feasible"] == want
    assert out["feasible"] or out["reason"]
    # Re-derived from the weights: the same answer as at the end of training.
    assert out["matches_stored"]["agrees"], out["matches_stored"]
    assert out["feasible"] == res.certificate.feasible
    assert out["ok"] == (out["feasible"] and not out["search"]["widened"])
    t = out["teacher"]
    assert t["feasible"] == (t["status"] == "optimal" and t["verify"].get("fraction") == 1.0
                             and (t["sigma_cert_per_s"] or -1.0) >= 0.5 * sigma)
    if t["feasible"]:
        assert len(t["semi_axes"]) == 12 and t["logdet_P"] == pytest.approx(-t["logdet_Q1"])
        assert t["verify"]["n_fail_force"] == 0


def _check_certify_exit_codes(model: Path, tmp_path: Path) -> None:
    """`ultraslow certify` exits 0 only when the certificate is accepted and agrees with the stored one,
    in text and --json modes; a file whose stored certificate was tampered with exits 1."""
    from typer.testing import CliRunner

    from tools.cli import app

    for extra in ([], ["--json"]):
        r = CliRunner().invoke(app, ["certify", str(model), "--n-verify", "500", *extra])
        assert r.exit_code == 0, r.output
    policy, cert, meta = load_model(model)
    cert["P"] = (2.0 * np.asarray(cert["P"])).tolist()  # not what the weights give
    bad = save_model(tmp_path / "tampered.npz", policy, cert, meta)
    for extra in ([], ["--json"]):
        r = CliRunner().invoke(app, ["certify", str(bad), "--n-verify", "500", *extra])
        assert r.exit_code == 1, r.output
    out = json.loads(r.stdout) if r.stdout.strip().startswith("{") else None
    assert out is not None and out["feasible"] and not out["matches_stored"]["agrees"] and not out["ok"]


def test_train_end_to_end_small(tmp_path: Path) -> None:
    # Enough samples that the pre-trained network's linearisation stabilises the plant (with 300
    # per segment it does not: spectral radius 1.004, and no sector argument can certify it).
    logs = [write_go2_log(tmp_path / "a.mcap", "lfrh", 3, 1500, 0.02, seed=0),
            write_go2_log(tmp_path / "b.mcap", "lfrh", 2, 1500, 0.02, seed=1)]
    cfg = TrainConfig(pretrain_epochs=300, pretrain_lr=5e-3, patience=30, admm_epochs=20, max_iter=1, min_iter=1,
                      n_verify=500, val_fraction=0.2, s1=0.0177, s2=0.00625)
    t0 = time.perf_counter()
    res = train(logs, "lfrh", tmp_path / "out", cfg, progress=False)
    t_train = time.perf_counter() - t0
    _check_artifacts(res, tmp_path / "out", logs, "lfrh")
    assert res.admm.n_iter == 1
    assert res.heldout_rel_mse < 0.2  # a linear teacher on 2 % of the box: a fair fit after 40 epochs
    t0 = time.perf_counter()
    out = certify(res.model_path, n_verify=500)
    t_cert = time.perf_counter() - t0
    _check_certify(out, res)
    assert out["feasible"] and out["ok"], out["reason"]
    _check_certify_exit_codes(res.model_path, tmp_path)
    print(f"\ntrain {t_train:.1f} s ({res.seconds}), certify {t_cert:.1f} s; held-out rel. MSE "
          f"{res.heldout_rel_mse:.3e}; NN accepted {out['feasible']} ({out['reason'] or 'verified'}), "
          f"teacher accepted {out['teacher']['feasible']} log det P {out['teacher']['logdet_P']}")


def test_certify_refuses_models_without_a_usable_nominal_model(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    pol = TanhPolicy(rng.normal(size=(10, 12)), rng.normal(size=(10, 10)), rng.normal(size=(6, 10)))
    bare = save_model(tmp_path / "bare.npz", pol, {}, {"pair": "lfrh"})
    with pytest.raises(TrainError, match="meta.nominal_model missing"):
        certify(bare)
    A, B, _, f_ref = go2_model()
    Ad, Bd = certificate_module.zoh(A, B, CONTROL_DT)
    nom = {"A": A.tolist(), "B": B.tolist(), "A_d": (Ad * 1.01).tolist(), "B_d": Bd.tolist(), "dt": CONTROL_DT,
           "u_d": f_ref.ravel().tolist()}
    bad = save_model(tmp_path / "bad.npz", pol, {}, {"pair": "lfrh", "nominal_model": nom})
    with pytest.raises(TrainError, match=r"A_d, B_d differ from zoh\(A, B, dt = 0.002\)"):
        certify(bad)
    nom["B"] = B[:, :5].tolist()
    short = save_model(tmp_path / "short.npz", pol, {}, {"pair": "lfrh", "nominal_model": nom})
    with pytest.raises(TrainError, match=r"meta.nominal_model.B has shape \(12, 5\), expected \(12, 6\)"):
        certify(short)


def test_teacher_gain_is_the_riccati_lqr() -> None:
    A, B, _, _ = go2_model()
    Q, R = lqr_weights(2)
    P = riccati(A, B, Q, R)
    K = teacher_gain(A, B)
    np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ P))
    assert np.max(np.linalg.eigvals(A - B @ K).real) < 0


@pytest.mark.slow
def test_train_realistic(tmp_path: Path) -> None:
    """Default TrainConfig (Table IV with the CPU changes its docstring lists), unpatched solvers,
    ≈ 18 000 samples. Prints the figures the trainer report quotes."""
    logs = [write_go2_log(tmp_path / f"run{i}.mcap", "lfrh", 3, 3000, 0.02, seed=i) for i in range(2)]
    cfg = TrainConfig(max_iter=30, batch_size=4096)
    res = train(logs, "lfrh", tmp_path / "out", cfg, progress=False)
    _check_artifacts(res, tmp_path / "out", logs, "lfrh")
    out = certify(res.model_path)
    _check_certify(out, res)
    per_iter = [round(e["seconds"], 1) for e in res.admm.log]
    print(f"\nrealistic: {res.seconds}, per macro-iteration {per_iter} s, converged {res.admm.converged} "
          f"after {res.admm.n_iter}; held-out rel. MSE pretrain {res.heldout_rel_mse_pretrain:.3e} -> "
          f"{res.heldout_rel_mse:.3e}")
    print(json.dumps({k: out[k] for k in ("feasible", "reason", "status", "logdet_P", "extent", "comparison")},
                     indent=1))
    print(json.dumps({k: out["teacher"][k] for k in ("feasible", "status", "logdet_P", "extent")}, indent=1))
    assert res.heldout_rel_mse < 0.05
