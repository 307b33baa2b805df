"""Model files for the selector's closed-loop tests: the shipped networks with a certificate built here.

The shipped certificates are infeasible (they certify no region), so the selector's region and
Lyapunov watch cannot be exercised with them. These files keep a shipped network's weights (or
zero its last layer) and store a **constructed** certificate instead: P is the Lyapunov matrix of
the teacher's linearised loop on the file's own nominal model, A_cl = A_d − B_d K with K the
teacher's LQR gain (``certificate.teacher_lqr.K``), from the discrete Lyapunov equation
A_clᵀ P A_cl − P = −(Q + KᵀRK)·dt in the scaled coordinates x = e / e_scale, scaled so that the
ellipsoid xᵀPx ≤ 1 just touches the Table I box. Its σ is the loop's own decay rate, from
β = λ_max(P^{-1/2} A_clᵀ P A_cl P^{-1/2}), σ = −ln β / (2 dt). It certifies the teacher's linear
loop, not the network: a stand-in until the retrained, really certified networks ship.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.linalg as sl

from controller.nn_policy import TanhPolicy, load_model, save_model
from controller.vbl import lqr_weights
from go2.constants import CONTROL_DT, PAIRS

SHIPPED = Path(__file__).resolve().parents[1] / "controller" / "models"


def teacher_loop_certificate(meta: dict, cert: dict, e_scale: np.ndarray) -> dict:
    """A feasible certificate dict built from the teacher's LQR loop (module docstring)."""
    nm = meta["nominal_model"]
    A_d, B_d = np.asarray(nm["A_d"]), np.asarray(nm["B_d"])
    K = np.asarray((cert.get("teacher") or cert.get("teacher_lqr"))["K"])
    Q, R = lqr_weights(2)
    S = np.diag(e_scale)
    A_cl = A_d - B_d @ K
    P = S @ sl.solve_discrete_lyapunov(A_cl.T, (Q + K.T @ R @ K) * CONTROL_DT) @ S
    P = 0.5 * (P + P.T)
    P *= float(np.max(np.diag(np.linalg.inv(P))))  # the widest half-width is the box's
    A_s = np.linalg.solve(S, A_cl @ S)
    Li = np.linalg.inv(np.linalg.cholesky(P))
    beta = float(np.max(np.linalg.eigvalsh(Li @ A_s.T @ P @ A_s @ Li.T)))
    assert 0.0 < beta < 1.0, beta
    return {"feasible": True, "kind": "constructed: teacher LQR loop Lyapunov matrix (tests only)",
            "P": P.tolist(), "e_scale": list(map(float, e_scale)), "sigma_cert_per_s": -np.log(beta) / (2 * CONTROL_DT)}


def write_models(out: Path, zero_w3: bool = False, family: dict | None = None, real: bool = False) -> Path:
    """lfrh.npz and rflh.npz in ``out``: the shipped weights (W3 zeroed if asked) with the
    constructed certificate (``real``: the file's own certificate, which must be feasible), and
    ``family`` as meta.certified_family if given."""
    out.mkdir(parents=True, exist_ok=True)
    for pair in PAIRS:
        pol, cert, meta = load_model(SHIPPED / f"{pair}.npz")
        W3 = np.zeros_like(pol.W3) if zero_w3 else pol.W3
        new = TanhPolicy(pol.W1, pol.W2, W3, pol.e_scale, pol.du_scale)
        if real:
            assert cert.get("feasible"), f"{pair}: the shipped certificate is not feasible"
            c = cert
        else:
            c = teacher_loop_certificate(meta, cert, pol.e_scale)
        m = dict(meta)
        if family is not None:
            m["certified_family"] = family
        save_model(out / f"{pair}.npz", new, c, m)
    return out
