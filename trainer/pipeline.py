"""Collect logs -> pre-trained -> ADMM-trained -> certified network file (the paper's Fig. 2).

``train`` runs, for one support pair:
  phase 0  ``trainer.dataset.load_dataset`` (split by segment, Table I normalisation, nominal model);
  phase 1  ``trainer.network.pretrain`` (MSE, early stopping);
  phase 2  ``trainer.admm.admm_train`` (ADMM with the LMI terms on the nominal ZOH model);
  final    ``trainer.certificate.solve_certificate`` with L = ÑQ fixed (the only certificate that
           counts), the teacher's own LQR ellipsoid for comparison, and the force-bound check of
           u_d + δu over the certified set (μ, f_min, f_max of Table II),
and writes ``<pair>.npz`` (``controller.nn_policy.save_model``), ``<pair>_train_log.json`` and
``<pair>_frobenius.png``. ``certify`` re-derives the certificate from a model file's weights and
the nominal model stored in its metadata, trusting nothing else in the file.

Both ROAs are reported in the same coordinates, x = e / SAFETY_BOX: log det P = −log det Q1 (a
smaller log det P is a larger ellipsoid; volume ratio NN / LQR = exp((log det Q1_nn − log det
Q1_lqr) / 2)), and the semi-axes and per-component extents in physical units.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.nn_policy import TanhPolicy, load_model, save_model
from controller.vbl import VblError, lqr_weights, riccati
from go2.constants import F_MAX, F_MIN, MU_DEFAULT, N_DU, N_E
from trainer.admm import AdmmResult, admm_train
from trainer.certificate import Certificate, force_bound_check, lqr_certificate, solve_certificate, zoh
from trainer.config import TrainConfig
from trainer.dataset import load_dataset
from trainer.network import TrainError, pretrain
from trainer.plots import plot_frobenius

TRAINED_BY = "trainer.pipeline.train"
FORCE_BOUND_SAMPLES = 4000


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def _jsonable(o: Any) -> Any:
    """numpy -> lists/floats, non-finite floats -> None, Paths -> str (strict JSON)."""
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.generic):
        return _jsonable(o.item())
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Path):
        return str(o)
    return o


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def relative_mse(policy: TanhPolicy, e: np.ndarray, du: np.ndarray) -> tuple[float, list[float]]:
    """Held-out relative MSE in newtons: Σ_j MSE_j / Σ_j var(δu_j), and per component MSE_j / var_j."""
    err = np.mean((policy.batch(e) - du) ** 2, axis=0)
    var = np.var(du, axis=0)
    total = float(err.sum() / var.sum()) if var.sum() > 0 else float("inf")
    per = [float(a / v) if v > 0 else float("inf") for a, v in zip(err, var, strict=True)]
    return total, per


def teacher_gain(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The teacher's LQR gain K = R⁻¹BᵀP, P from ``riccati`` with ``lqr_weights`` on the continuous A, B."""
    Q, R = lqr_weights(B.shape[1] // 3)
    try:
        P = riccati(A, B, Q, R)
    except VblError as exc:
        raise TrainError(f"teacher LQR: {exc}") from None
    return np.linalg.solve(R, B.T @ P)


def _roa(cert: Certificate) -> dict[str, Any]:
    return {
        "feasible": cert.feasible,
        "reason": cert.reason,
        "status": cert.status,
        "solver": cert.solver,
        "lmi_min_eig": cert.lmi_min_eig,
        "verified": cert.verified,
        "verify_fraction": cert.verify_fraction,
        "logdet_P": cert.logdet_P,
        "logdet_Q1": cert.logdet_Q1,
        "semi_axes": cert.semi_axes,
        "extent": cert.extent,
        "seconds": cert.seconds,
    }


def certificate_report(
    policy: TanhPolicy,
    A: np.ndarray,
    B: np.ndarray,
    A_d: np.ndarray,
    B_d: np.ndarray,
    u_d: np.ndarray,
    scales: Sequence[float] | None,
    margin: float,
    solvers: Sequence[str],
    n_verify: int = 4000,
    seed: int = 0,
) -> tuple[dict[str, Any], Certificate, Certificate]:
    """NN certificate, the teacher's LQR ellipsoid and the force-bound check -> (report, nn, lqr).

    scales: v̄ scales searched by ``solve_certificate`` (None: its default search).
    The report is JSON-ready; ``feasible`` is the NN certificate's (optimal status, positive
    re-assembled LMI eigenvalue and every sampled point verified).
    """
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # inaccuracy is in the status
        cert = solve_certificate(A_d, B_d, policy, margin=margin, solvers=tuple(solvers), n_verify=n_verify,
                                 seed=seed, scales=None if scales is None else tuple(scales))
        K = teacher_gain(A, B)
        lqr = lqr_certificate(A_d, B_d, K, margin=margin, solvers=tuple(solvers), n_verify=n_verify, seed=seed)
    report: dict[str, Any] = _roa(cert)
    report.update(
        coordinates="x = e / SAFETY_BOX (log det P, log det Q1); semi_axes, extent in physical units",
        vbar_scale=cert.vbar_scale,
        vbar_scales_searched=None if scales is None else list(scales),
        margin=margin,
        n_verify=n_verify,
        teacher_lqr=_roa(lqr),
    )
    report["teacher_lqr"]["K"] = K
    comparable = cert.feasible and lqr.feasible
    d = cert.logdet_Q1 - lqr.logdet_Q1 if np.isfinite(cert.logdet_Q1) and np.isfinite(lqr.logdet_Q1) else None
    report["comparison"] = {
        "comparable": comparable,
        "note": "" if comparable else "one or both certificates infeasible: the figures compare solver outputs only",
        "logdet_Q1_nn_minus_lqr": d,
        "volume_ratio_nn_over_lqr": None if d is None else math.exp(min(d / 2.0, 700.0)),
        "nn_roa_larger": None if d is None else bool(d > 0),
    }
    if cert.P is None:  # no positive-definite Q1: nothing to sample
        report["force_bound"] = {"checked": False, "reason": f"no ellipsoid to sample ({cert.reason})"}
    else:
        fb = force_bound_check(cert, policy, u_d, MU_DEFAULT, F_MIN, F_MAX, n_samples=FORCE_BOUND_SAMPLES, seed=seed)
        report["force_bound"] = {
            "checked": True,
            "on_certified_set": cert.feasible,
            "ok": fb.ok,
            "worst_violation_n": fb.worst_violation_n,
            "fraction_ok": fb.fraction_ok,
            "worst_e": fb.worst_e,
            "n_samples": fb.n_samples,
            "mu": MU_DEFAULT,
            "f_min_n": F_MIN,
            "f_max_n": F_MAX,
            "u_d": u_d,
        }
    report["seconds"] = time.perf_counter() - t0
    return _jsonable(report), cert, lqr


def _final_scales(s: float) -> list[float]:
    """The final certificate's v̄ scales: the ADMM scale and one 2^±1/2 step (as admm_train does)."""
    return sorted({min(1.0, s * 2.0**0.5), s, s / 2.0**0.5}, reverse=True)


# ---------------------------------------------------------------------------------------------
# train
# ---------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    pair: str
    model_path: Path
    log_path: Path
    plot_path: Path
    certificate: Certificate
    teacher_lqr: Certificate
    report: dict[str, Any]  # certificate_report (JSON-ready)
    heldout_rel_mse: float
    heldout_rel_mse_pretrain: float
    counts: dict[str, Any]
    seconds: dict[str, float]
    admm: AdmmResult
    pretrain_history: list[dict] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready one-screen summary (for the CLI)."""
        r = self.report
        return _jsonable({
            "pair": self.pair,
            "model": str(self.model_path),
            "train_log": str(self.log_path),
            "plot": str(self.plot_path),
            "feasible": r["feasible"],
            "reason": r["reason"],
            "logdet_P": r["logdet_P"],
            "teacher_lqr_logdet_P": r["teacher_lqr"]["logdet_P"],
            "teacher_lqr_feasible": r["teacher_lqr"]["feasible"],
            "comparison": r["comparison"],
            "force_bound_ok": r["force_bound"].get("ok"),
            "heldout_rel_mse": self.heldout_rel_mse,
            "heldout_rel_mse_pretrain": self.heldout_rel_mse_pretrain,
            "admm_iterations": self.admm.n_iter,
            "admm_converged": self.admm.converged,
            "counts": self.counts,
            "seconds": self.seconds,
        })


def train(
    paths: Sequence[str | Path],
    pair: str,
    out_dir: str | Path,
    cfg: TrainConfig | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train and certify the network of ``pair`` from collect logs; write the three artifacts to out_dir.

    Raises TrainError subclasses (one line): DatasetError for the logs, ConfigError, AdmmError
    when the initial (Q, L) SDP has no usable solution. An infeasible final certificate is not an
    error: the file says ``feasible: false`` with the reason, and so does the result.
    """
    cfg = TrainConfig() if cfg is None else cfg
    out_dir = Path(out_dir)
    console = None
    if progress:
        from rich.console import Console

        console = Console(stderr=True)

    def say(msg: str) -> None:
        if console is not None:
            console.print(msg)

    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    say(f"[bold]train {pair}[/bold]: reading {len(paths)} log(s)")
    ds = load_dataset(paths, pair, cfg.val_fraction, cfg.seed)
    seconds["load"] = time.perf_counter() - t_start
    c = ds.counts
    say(f"  {c['samples_train']} training / {c['samples_val']} held-out samples "
        f"({c['segments_train']} / {c['segments_val']} segments, split by {c['split']}); "
        f"nominal segment {ds.nominal.segment} of {Path(ds.nominal.file).name}")

    t0 = time.perf_counter()
    say("[bold]phase 1[/bold]: MSE pre-training")
    W0, history = pretrain(ds.x_train, ds.y_train, cfg.pretrain_config(progress))
    seconds["pretrain"] = time.perf_counter() - t0
    pol0 = TanhPolicy(*W0, e_scale=ds.e_scale, du_scale=ds.du_scale)
    rel_pre, _ = relative_mse(pol0, ds.e_val, ds.du_val)
    say(f"  {len(history)} epochs, {seconds['pretrain']:.1f} s, held-out relative MSE {rel_pre:.3e}")

    t0 = time.perf_counter()
    say("[bold]phase 2[/bold]: ADMM with the LMI terms")
    nom = ds.nominal
    res = admm_train(nom.A_d, nom.B_d, ds.x_train, ds.y_train, ds.x_val, ds.y_val, W0,
                     cfg.admm_config(progress), e_scale=ds.e_scale, du_scale=ds.du_scale)
    seconds["admm"] = time.perf_counter() - t0
    policy = TanhPolicy(*res.weights, e_scale=ds.e_scale, du_scale=ds.du_scale)
    rel, rel_per = relative_mse(policy, ds.e_val, ds.du_val)
    say(f"  {res.n_iter} macro-iterations ({'converged' if res.converged else 'not converged'}), "
        f"{seconds['admm']:.1f} s, held-out relative MSE {rel:.3e}")

    t0 = time.perf_counter()
    say("[bold]final[/bold]: certificate (L = ÑQ fixed), teacher LQR ellipsoid, force bounds")
    scales = _final_scales(res.vbar_scale)
    report, cert, lqr = certificate_report(policy, nom.A, nom.B, nom.A_d, nom.B_d, nom.u_d, scales,
                                           cfg.margin, cfg.solvers, cfg.n_verify, cfg.seed)
    seconds["certificate"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    say(f"  feasible: {report['feasible']} {report['reason']}; log det P {report['logdet_P']} "
        f"(teacher LQR {report['teacher_lqr']['logdet_P']}, feasible {report['teacher_lqr']['feasible']})")

    meta = {
        "pair": pair,
        "trained_by": TRAINED_BY,
        "dataset": {
            "files": [{"path": str(Path(p).resolve()), "sha256": sha256_file(p), "bytes": Path(p).stat().st_size}
                      for p in ds.files],
            "counts": ds.counts,
            "metadata": list(ds.metadata),
        },
        "nominal_model": nom.to_meta(),
        "heldout_rel_mse": rel,
        "heldout_rel_mse_per_component": rel_per,
        "heldout_rel_mse_pretrain": rel_pre,
        "pretrain": {"epochs_run": len(history),
                     "best_val_mse": min((h["val_mse"] for h in history), default=None)},
        "admm": {"n_iter": res.n_iter, "converged": res.converged, "vbar_scale": res.vbar_scale,
                 "init": res.init, "init_mse_val": res.init_mse_val},
        "certify": {"vbar_scales": scales, "margin": cfg.margin, "solvers": list(cfg.solvers), "seed": cfg.seed},
        "seconds": seconds,
        "config": cfg.to_dict(),
    }
    cert_dict = {**cert.to_dict(), "teacher_lqr": report["teacher_lqr"], "comparison": report["comparison"],
                 "force_bound": report["force_bound"]}
    out_dir.mkdir(parents=True, exist_ok=True)
    model_path = save_model(out_dir / f"{pair}.npz", policy, _jsonable(cert_dict), _jsonable(meta))
    log_path = out_dir / f"{pair}_train_log.json"
    log_doc = {
        "pair": pair,
        "converged": res.converged,
        "n_iter": res.n_iter,
        "vbar_scale": res.vbar_scale,
        "tol_rel": cfg.tol,
        "init": res.init,
        "iterations": res.log,
        "pretrain": history,
        "heldout_rel_mse": rel,
        "heldout_rel_mse_pretrain": rel_pre,
        "certificate": {k: report[k] for k in ("feasible", "reason", "status", "solver", "logdet_P")},
        "seconds": seconds,
    }
    log_path.write_text(json.dumps(_jsonable(log_doc), indent=1, allow_nan=False))
    plot_path = plot_frobenius(res.log, out_dir / f"{pair}_frobenius.png",
                               title=f"{pair}: Frobenius term per ADMM macro-iteration",
                               init_frobenius=res.init.get("frobenius"), tol_rel=cfg.tol)
    say(f"  wrote {model_path}, {log_path.name}, {plot_path.name} ({seconds['total']:.1f} s in all)")
    return TrainResult(
        pair=pair, model_path=model_path, log_path=log_path, plot_path=plot_path, certificate=cert,
        teacher_lqr=lqr, report=report, heldout_rel_mse=rel, heldout_rel_mse_pretrain=rel_pre,
        counts=ds.counts, seconds=seconds, admm=res, pretrain_history=history,
    )


# ---------------------------------------------------------------------------------------------
# certify
# ---------------------------------------------------------------------------------------------


def _meta_array(path: Path, nom: dict, name: str, shape: tuple[int, ...]) -> np.ndarray:
    where = f"model {str(path)!r}: meta.nominal_model.{name}"
    if name not in nom:
        raise TrainError(f"{where} missing, expected {shape} (a model written by {TRAINED_BY})")
    try:
        a = np.asarray(nom[name], dtype=np.float64)
    except (TypeError, ValueError):
        raise TrainError(f"{where} is not numeric, expected {shape} finite numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise TrainError(f"{where} has shape {a.shape}, expected {shape} finite numbers")
    return a


def certify(model_path: str | Path, n_verify: int = 4000) -> dict[str, Any]:
    """Re-derive the certificate of a model file from its weights and stored nominal model alone.

    Uses the file's W1..W3, e_scale, du_scale and ``meta.nominal_model`` (A, B, dt, A_d, B_d,
    u_d; A_d, B_d must equal zoh(A, B, dt)); the v̄ scales, margin and solvers recorded by
    ``train`` (``meta.certify``) or the certificate's default search. The stored certificate is
    only compared with, never used. Returns a JSON-ready dict: feasible, reason, status, solver,
    lmi_min_eig, verified, verify_fraction, logdet_P, logdet_Q1, semi_axes, extent (physical),
    teacher_lqr {...}, comparison {...}, force_bound {...}, matches_stored {...}, model, pair.
    Raises ModelError (bad file) or TrainError (metadata without a usable nominal model).
    """
    path = Path(model_path)
    policy, stored, meta = load_model(path)
    nom = meta.get("nominal_model")
    if not isinstance(nom, dict):
        raise TrainError(f"model {str(path)!r}: meta.nominal_model missing (a model written by {TRAINED_BY})")
    n_u = policy.n_u
    A = _meta_array(path, nom, "A", (N_E, N_E))
    B = _meta_array(path, nom, "B", (N_E, n_u))
    A_d = _meta_array(path, nom, "A_d", (N_E, N_E))
    B_d = _meta_array(path, nom, "B_d", (N_E, n_u))
    u_d = _meta_array(path, nom, "u_d", (N_DU,))
    dt = nom.get("dt")
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not dt > 0:
        raise TrainError(f"model {str(path)!r}: meta.nominal_model.dt is {dt!r}, expected a period > 0 [s]")
    A_z, B_z = zoh(A, B, float(dt))
    if not (np.allclose(A_z, A_d, rtol=1e-9, atol=1e-12) and np.allclose(B_z, B_d, rtol=1e-9, atol=1e-12)):
        raise TrainError(f"model {str(path)!r}: meta.nominal_model.A_d, B_d differ from zoh(A, B, dt = {dt})")
    raw_spec = meta.get("certify")
    spec: dict[str, Any] = raw_spec if isinstance(raw_spec, dict) else {}
    defaults = TrainConfig()
    scales = spec.get("vbar_scales")
    if scales is not None and (not isinstance(scales, list) or not all(isinstance(s, int | float) and s > 0
                                                                       for s in scales)):
        raise TrainError(f"model {str(path)!r}: meta.certify.vbar_scales is {scales!r}, expected a list of numbers > 0")
    margin = float(spec.get("margin", defaults.margin))
    solvers = tuple(spec.get("solvers", defaults.solvers))
    report, _, _ = certificate_report(policy, A, B, A_z, B_z, u_d, scales, margin, solvers, n_verify,
                                      int(spec.get("seed", 0)))
    report["vbar_search"] = "scales recorded by train" if scales is not None else "default grid search"
    if scales is not None and not report["feasible"]:
        # The recorded v-bar scales (those ADMM trained at) admit no certificate: search the full grid.
        # The sector scale is a parameter of the certificate, not of the network, so this is the same
        # question asked more widely; the output says which search answered.
        first_reason = report.get("reason")
        report, _, _ = certificate_report(policy, A, B, A_z, B_z, u_d, None, margin, solvers, n_verify,
                                          int(spec.get("seed", 0)))
        report["vbar_search"] = f"default grid search (the recorded scales {scales} gave: {first_reason})"
    s_ld = stored.get("logdet_Q1")
    r_ld = report["logdet_Q1"]
    report["matches_stored"] = {
        "feasible": stored.get("feasible") == report["feasible"],
        "stored_feasible": stored.get("feasible"),
        "logdet_Q1_diff": None if s_ld is None or r_ld is None else float(r_ld - s_ld),
    }
    report["model"] = str(path)
    report["pair"] = meta.get("pair")
    return _jsonable(report)
