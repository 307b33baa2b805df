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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.nn_policy import ModelError, TanhPolicy, load_model, save_model
from controller.vbl import VblError, lqr_weights, riccati
from go2.constants import N_DU, N_E, SAFETY_BOX
from trainer.admm import AdmmResult, admm_train
from trainer.certificate import zoh
from trainer.config import TrainConfig
from trainer.dataset import load_dataset
from trainer.family import FamilySpec, certified_family, family_plants, relative_to
from trainer.network import TrainError, pretrain
from trainer.plots import plot_frobenius
from trainer.roa import (
    Plant,
    RoaCertificate,
    RoaConfig,
    certify_linear,
    certify_network,
    compare,
    policy_problem,
    quiet,
)

TRAINED_BY = "trainer.pipeline.train"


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


def _summary(cert: RoaCertificate) -> dict[str, Any]:
    """What every certificate report gives, network or teacher (JSON-ready after ``_jsonable``)."""
    return {
        "feasible": cert.feasible,
        "reason": cert.reason,
        "status": cert.status,
        "solver": cert.solver,
        "sigma_cert_per_s": cert.sigma_cert,
        "lmi_min_eig": cert.lmi_min_eig,
        "verified": bool(cert.verify.get("fraction") == 1.0),
        "verify": cert.verify,
        "logdet_Q1": cert.logdet_Q1,
        "logdet_P": -cert.logdet_Q1 if np.isfinite(cert.logdet_Q1) else None,
        "semi_axes": cert.semi_axes,
        "extent": cert.extent,
        "plants": cert.plants,
        "seconds": cert.seconds,
    }


def certificate_report(
    policy: TanhPolicy,
    plants: Sequence[Plant],
    A: np.ndarray,
    B: np.ndarray,
    roa: RoaConfig,
    scales: Sequence[tuple[float, float]] | None,
    widen: bool = True,
    progress: Any = None,
    family: tuple[float, np.ndarray, np.ndarray] | None = None,
    joint_family: FamilySpec | None = None,
) -> tuple[dict[str, Any], RoaCertificate, RoaCertificate]:
    """The network's certificate (``trainer.roa.certify_network`` at ``scales``, widened to the grid
    only if they admit none, and then said so), the force-limited linear teacher's by the same rule
    on the nominal plant (plants[0]; its LQR gain from the continuous A, B), and their comparison.
    family: (mass [kg], inertia (3, 3), r_feet (2, 3)) of the nominal model: then also the largest
    scaled ``trainer.family.FamilySpec`` whose every vertex the certificate's (P, Λ) certifies.
    joint_family: certify over that family's vertices jointly (one common (P, Λ); needs ``family``);
    if that is not accepted, the nominal certificate is solved and reported, and the report's
    ``family`` says the joint one failed and why.
    Returns (JSON-ready report, network certificate, teacher certificate)."""
    t0 = time.perf_counter()
    joint = None
    if joint_family is not None:
        if family is None:
            raise TrainError("joint_family: the nominal model's mass, inertia and r_feet_world are needed")
        vertices = relative_to(plants[0], family_plants(*family, roa.dt, joint_family))
        joint = quiet(certify_network, policy_problem(policy, vertices, roa, SAFETY_BOX),
                      None if scales is None else [tuple(s) for s in scales], widen, progress)
    prob = policy_problem(policy, plants, roa, SAFETY_BOX)
    if joint is not None and joint.feasible:
        cert = joint
    else:
        cert = quiet(certify_network, prob, None if scales is None else [tuple(s) for s in scales], widen, progress)
    K = teacher_gain(A, B)
    teacher = quiet(certify_linear, [plants[0]], K, np.asarray(policy.e_scale, dtype=float), SAFETY_BOX, roa)
    report: dict[str, Any] = _summary(cert)
    report.update(
        rule=("decay built into the LMI (sigma), accepted when the certified decay rate from (P, Lambda) is >= "
              f"{roa.accept_fraction:g} sigma and every sampled state passes with the real network"),
        coordinates="x = e / e_scale (P, Q1, log det); semi_axes, extent in physical units [m, m/s, rad, rad/s]",
        vbar_scales=None if cert.s1 is None else [cert.s1, cert.s2],
        search=cert.search,
        roa_config=roa.to_dict(),
        teacher=_summary(teacher),
        comparison=compare(cert, teacher),
    )
    report["teacher"]["K"] = K
    report["teacher"]["what"] = ("the teacher's LQR feedback, linear, kept inside the Table I box and the whole force "
                                 "set (f_z >= f_min, f_z <= f_max, friction pyramid) on the nominal plant")
    report["volume_ratio_nn_over_teacher"] = report["comparison"]["volume_ratio_nn_over_teacher"]
    if joint is not None:
        report["family"] = {
            "family": joint_family.to_dict() if joint.feasible else None,
            "requested": joint_family.to_dict(),
            "method": "joint: one (P, Lambda) with the decay LMI and the force rows at every vertex "
                      f"({len(joint.plants)} plants: {', '.join(joint.plants)})",
            "joint_reason": joint.reason,
            "tried": [],
        }
        if not joint.feasible:
            report["family"]["method"] += "; not accepted, so the certificate above is the nominal plant's"
    elif family is not None and cert.feasible:
        mass, inertia, r_feet = family
        fam = certified_family(cert, prob, plants[0], mass, inertia, r_feet, roa.dt, FamilySpec())
        report["family"] = fam
    else:
        report["family"] = {"family": None, "tried": [], "method": "not checked (no accepted certificate)"}
    report["seconds"] = time.perf_counter() - t0
    return _jsonable(report), cert, teacher


@dataclass
class TrainResult:
    pair: str
    model_path: Path
    log_path: Path
    plot_path: Path
    certificate: RoaCertificate
    teacher: RoaCertificate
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
            "sigma_cert_per_s": r["sigma_cert_per_s"],
            "vbar_scales": r["vbar_scales"],
            "search_widened": r["search"].get("widened"),
            "extent": r["extent"],
            "teacher_extent": r["teacher"]["extent"],
            "volume_ratio_nn_over_teacher": r["volume_ratio_nn_over_teacher"],
            "heldout_rel_mse": self.heldout_rel_mse,
            "heldout_rel_mse_pretrain": self.heldout_rel_mse_pretrain,
            "admm_iterations": self.admm.n_iter,
            "admm_converged": self.admm.converged,
            "counts": self.counts,
            "seconds": self.seconds,
        })


# ---------------------------------------------------------------------------------------------
# train
# ---------------------------------------------------------------------------------------------


def _warm_start(path: Path, pair: str, du_scale: np.ndarray) -> tuple[tuple[np.ndarray, ...], dict[str, Any]]:
    """The weights of a model file of the same pair, its output layer rescaled to ``du_scale``."""
    try:
        policy, _, meta = load_model(path)
    except ModelError as exc:
        raise TrainError(f"init_model: {exc}") from None
    if meta.get("pair") != pair:
        raise TrainError(f"init_model: {str(path)!r} is a network of pair {meta.get('pair')!r}, expected {pair!r}")
    if policy.n_u != du_scale.shape[0]:
        raise TrainError(f"init_model: {str(path)!r} has {policy.n_u} outputs, expected {du_scale.shape[0]}")
    W3 = policy.W3 * (np.asarray(policy.du_scale, dtype=float) / du_scale)[:, None]
    return (policy.W1.copy(), policy.W2.copy(), W3), {"path": str(path), "sha256": sha256_file(path)}


def nominal_plants(nom: Any) -> list[Plant]:
    """The plants a network is certified over: the dataset's nominal model."""
    return [Plant(np.asarray(nom.A_d, dtype=float), np.asarray(nom.B_d, dtype=float),
                  np.asarray(nom.u_d, dtype=float), "nominal")]


def train(
    paths: Sequence[str | Path],
    pair: str,
    out_dir: str | Path,
    cfg: TrainConfig | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train and certify the network of ``pair`` from collect logs; write the three artifacts to out_dir.

    Raises TrainError subclasses (one line): DatasetError for the logs, ConfigError, AdmmError
    when the initial (Q, L) SDP has no usable solution. A final certificate that is not accepted is
    not an error: the file says ``feasible: false`` with the reason, and so does the result.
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
    nom = ds.nominal
    roa = cfg.roa_config(nom.dt)
    plants = nominal_plants(nom)

    t0 = time.perf_counter()
    init_from: dict[str, Any] | None = None
    if cfg.init_model:
        W0, init_from = _warm_start(Path(cfg.init_model), pair, ds.du_scale)
        history: list[dict] = []
        say(f"[bold]phase 1[/bold]: warm start from {cfg.init_model} (no pre-training)")
    else:
        say("[bold]phase 1[/bold]: MSE pre-training")
        W0, history = pretrain(ds.x_train, ds.y_train, cfg.pretrain_config(progress))
    seconds["pretrain"] = time.perf_counter() - t0
    pol0 = TanhPolicy(*W0, e_scale=ds.e_scale, du_scale=ds.du_scale)
    rel_pre, _ = relative_mse(pol0, ds.e_val, ds.du_val)
    say(f"  {len(history)} epochs, {seconds['pretrain']:.1f} s, held-out relative MSE {rel_pre:.3e}")
    if init_from is not None:
        init_from["heldout_rel_mse"] = rel_pre

    t0 = time.perf_counter()
    say("[bold]phase 2[/bold]: ADMM with the LMI terms" + (
        f" at (s1, s2) = {cfg.scales}" if cfg.scales else " (layer scales from a certificate search first)"))
    ckpt = out_dir / f"{pair}_admm_log.jsonl"
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt.write_text("")

    def on_iteration(entry: dict, W: Any) -> None:
        with ckpt.open("a") as f:
            f.write(json.dumps(_jsonable(entry)) + "\n")

    res = quiet(admm_train, plants, ds.x_train, ds.y_train, ds.x_val, ds.y_val, W0,
                cfg.admm_config(progress, roa), e_scale=ds.e_scale, du_scale=ds.du_scale, box=SAFETY_BOX,
                on_iteration=on_iteration)
    seconds["admm"] = time.perf_counter() - t0
    policy = TanhPolicy(*res.weights, e_scale=ds.e_scale, du_scale=ds.du_scale)
    rel, rel_per = relative_mse(policy, ds.e_val, ds.du_val)
    say(f"  {res.n_iter} macro-iterations ({'converged' if res.converged else 'not converged'}) at (s1, s2) = "
        f"{res.scales}, {seconds['admm']:.1f} s, held-out relative MSE {rel:.3e}")

    t0 = time.perf_counter()
    say("[bold]final[/bold]: certificate (L = ÑQ fixed) at the trained scales, force-limited teacher, comparison")
    report, cert, teacher = certificate_report(policy, plants, nom.A, nom.B, roa, [res.scales], widen=True,
                                               progress=(lambda m: say(f"  {m}")) if progress else None,
                                               family=(nom.mass, nom.inertia, nom.r_feet_world))
    seconds["certificate"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    say(f"  feasible: {report['feasible']} {report['reason']}; sigma_cert {report['sigma_cert_per_s']} /s; "
        f"extent {np.round(cert.extent, 3).tolist() if cert.extent is not None else None}; "
        f"volume / teacher {report['volume_ratio_nn_over_teacher']}")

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
        "init_model": init_from,
        "admm": {"n_iter": res.n_iter, "converged": res.converged, "scales": list(res.scales),
                 "init": res.init, "init_mse_val": res.init_mse_val,
                 "frobenius": [e["frobenius"] for e in res.log],
                 "curve": [{k: e[k] for k in ("iter", "frobenius", "rel_change", "mse_train", "mse_val", "logdet_Q1",
                                              "status")} for e in res.log]},
        "certify": {"vbar_scales": [list(res.scales)], "roa": roa.to_dict()},
        # The plants beyond the nominal one the certificate covers (None: the nominal plant only;
        # the selector then keeps the nominal tolerance). See trainer.family.certified_family.
        "certified_family": report["family"]["family"],
        "seconds": seconds,
        "config": cfg.to_dict(),
    }
    cert_dict = {**cert.to_dict(), "teacher": report["teacher"], "comparison": report["comparison"]}
    model_path = save_model(out_dir / f"{pair}.npz", policy, _jsonable(cert_dict), _jsonable(meta))
    log_path = out_dir / f"{pair}_train_log.json"
    log_doc = {
        "pair": pair,
        "converged": res.converged,
        "n_iter": res.n_iter,
        "scales": list(res.scales),
        "tol_rel": cfg.tol,
        "init": res.init,
        "iterations": res.log,
        "pretrain": history,
        "heldout_rel_mse": rel,
        "heldout_rel_mse_pretrain": rel_pre,
        "certificate": {k: report[k] for k in ("feasible", "reason", "status", "solver", "sigma_cert_per_s",
                                               "logdet_P", "extent", "volume_ratio_nn_over_teacher")},
        "seconds": seconds,
    }
    log_path.write_text(json.dumps(_jsonable(log_doc), indent=1, allow_nan=False))
    plot_path = plot_frobenius(res.log, out_dir / f"{pair}_frobenius.png",
                               title=f"{pair}: Frobenius term per ADMM macro-iteration",
                               init_frobenius=res.init.get("frobenius"), tol_rel=cfg.tol)
    say(f"  wrote {model_path}, {log_path.name}, {plot_path.name} ({seconds['total']:.1f} s in all)")
    return TrainResult(
        pair=pair, model_path=model_path, log_path=log_path, plot_path=plot_path, certificate=cert,
        teacher=teacher, report=report, heldout_rel_mse=rel, heldout_rel_mse_pretrain=rel_pre,
        counts=ds.counts, seconds=seconds, admm=res, pretrain_history=history,
    )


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


def _stored_scales(path: Path, spec: dict) -> list[tuple[float, float]] | None:
    scales = spec.get("vbar_scales")
    if scales is None:
        return None
    ok = isinstance(scales, list) and all(
        isinstance(s, list) and len(s) == 2 and all(isinstance(v, int | float) and 0 < v <= 1 for v in s)
        for s in scales)
    if not ok:
        raise TrainError(f"model {str(path)!r}: meta.certify.vbar_scales is {scales!r}, "
                         "expected a list of [s1, s2] pairs, each in (0, 1]")
    return [(float(a), float(b)) for a, b in scales]


def certify(model_path: str | Path, n_verify: int = 4000, progress: Any = None,
            joint_family: FamilySpec | None = None, store: bool = False) -> dict[str, Any]:
    """Re-derive the certificate of a model file from its weights and stored nominal model alone.

    Uses the file's W1..W3, e_scale, du_scale and ``meta.nominal_model`` (A, B, dt, A_d, B_d, u_d;
    A_d, B_d must equal zoh(A, B, dt)), the layer scales recorded by ``train``
    (``meta.certify.vbar_scales``; none recorded: a grid search) and its certificate rule
    (``meta.certify.roa``; default ``RoaConfig``). The stored certificate is only compared with,
    never used. A search that had to widen beyond the recorded scales says so (``search.widened``).
    The certificate is joint over the family the file records (``meta.certify.family``), or over
    ``joint_family`` when given. store: write the re-derived certificate (and the family asked for)
    into the file, weights untouched, when it is accepted at the recorded scales.
    Returns a JSON-ready dict: the report of ``certificate_report`` plus ``matches_stored``
    {agrees, feasible, logdet_Q1_diff, P_rel_diff} and ``ok`` (feasible, not widened, and agrees
    with the stored one). Raises ModelError (bad file) or TrainError (unusable metadata).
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
    scales = _stored_scales(path, spec)
    roa_raw = spec.get("roa") if isinstance(spec.get("roa"), dict) else {}
    try:
        roa = RoaConfig(sigma=float(roa_raw.get("sigma_per_s", 0.01)), eps=float(roa_raw.get("eps", 0.01)),
                        dt=float(dt), accept_fraction=float(roa_raw.get("accept_fraction", 0.5)),
                        force_rows=bool(roa_raw.get("force_rows", True)), n_verify=n_verify,
                        seed=int(roa_raw.get("seed", 0)))
    except (TypeError, ValueError) as exc:
        raise TrainError(f"model {str(path)!r}: meta.certify.roa is not usable ({exc})") from None
    plants = [Plant(A_z, B_z, u_d, "nominal")]
    fam = None
    if all(k in nom for k in ("mass", "inertia", "r_feet_world")):
        fam = (float(nom["mass"]), _meta_array(path, nom, "inertia", (3, 3)), _meta_array(path, nom, "r_feet_world",
                                                                                          (2, 3)))
    if joint_family is None and isinstance(spec.get("family"), dict):
        try:
            joint_family = FamilySpec.from_dict(spec["family"])
        except (KeyError, TypeError, ValueError) as exc:
            raise TrainError(f"model {str(path)!r}: meta.certify.family is not usable ({exc})") from None
    report, cert, _ = certificate_report(policy, plants, A, B, roa, scales, widen=True, progress=progress,
                                         family=fam, joint_family=joint_family)
    s_ld = stored.get("logdet_Q1")
    r_ld = report["logdet_Q1"]
    P_diff = None
    if stored.get("P") is not None and cert.P is not None:
        Ps = np.asarray(stored["P"], dtype=float)
        P_diff = float(np.linalg.norm(Ps - cert.P) / np.linalg.norm(cert.P))
    ld_diff = None if s_ld is None or r_ld is None else float(r_ld - s_ld)
    report["family_matches_stored"] = report["family"]["family"] == meta.get("certified_family")
    agrees = (stored.get("feasible") == report["feasible"] and report["family_matches_stored"]
              and (not report["feasible"] or (ld_diff is not None and abs(ld_diff) <= 1e-3
                                              and P_diff is not None and P_diff <= 1e-3)))
    report["matches_stored"] = {
        "agrees": bool(agrees),
        "stored_feasible": stored.get("feasible"),
        "logdet_Q1_diff": ld_diff,
        "P_rel_diff": P_diff,
        "tolerance": "|log det Q1 diff| <= 1e-3 and ||P_stored - P|| / ||P|| <= 1e-3",
    }
    if store:
        if not (report["feasible"] and not report["search"].get("widened")):
            raise TrainError(f"model {str(path)!r}: --store refused, the re-derived certificate is not accepted at "
                             f"the recorded scales ({report['reason'] or 'the search widened'})")
        new_cert = {**cert.to_dict(), "teacher": report["teacher"], "comparison": report["comparison"]}
        new_meta = {**meta, "certified_family": report["family"]["family"],
                    "certify": {**spec, "family": None if joint_family is None else joint_family.to_dict()}}
        save_model(path, policy, _jsonable(new_cert), _jsonable(new_meta))
        report["stored"] = True
        report["matches_stored"] = {"agrees": True, "stored_feasible": True, "logdet_Q1_diff": 0.0,
                                    "P_rel_diff": 0.0, "tolerance": "written by this call"}
        report["family_matches_stored"] = True
        agrees = True
    report["ok"] = bool(report["feasible"] and agrees and not report["search"].get("widened"))
    report["model"] = str(path)
    report["pair"] = meta.get("pair")
    return _jsonable(report)
