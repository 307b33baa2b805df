"""The family of two-leg plants a network is certified over (the plants the gait meets).

A network is trained on one nominal model: the two support feet at ``r_feet_world`` from the CoM,
the robot's mass and inertia. On the course the support line differs from it (the planner's
stances, foothold jitter) and an unknown payload adds mass off the CoM. ``FamilySpec`` names that
set, and ``family_plants`` gives the linear models at its vertices, which ``trainer.roa`` certifies
with one common Lyapunov function:

* the support line: foot b moved relative to foot a by ±``support_line_offset_m`` along the line
  and across it (horizontal), the CoM keeping its place relative to the line (its lever-rule
  fraction), so the stance is longer, shorter or turned;
* the mass: + ``added_mass_kg[1]`` as a point mass ``com_offset_m`` ahead, behind, left and right
  of the CoM at its height; the composite CoM, the feet's positions relative to it, the inertia
  (parallel axis theorem) and the reference forces (``controller.vbl.reference_forces``) follow.

Each vertex is linearised like the teacher's model (``controller.vbl.vbl_matrices``) and
discretised by zero-order hold at the control period.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.so3 import hat
from controller.vbl import reference_forces, vbl_matrices
from trainer.certificate import CertificateError, zoh
from trainer.roa import Plant


@dataclass(frozen=True)
class FamilySpec:
    """support_line_offset_m [m]; added_mass_kg (lo, hi) [kg]; com_offset_m [m] of the added mass."""

    support_line_offset_m: float = 0.10
    added_mass_kg: tuple[float, float] = (0.0, 2.0)
    com_offset_m: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 <= self.support_line_offset_m <= 0.3:
            raise CertificateError(f"support_line_offset_m: {self.support_line_offset_m}, expected in [0, 0.3] m")
        lo, hi = self.added_mass_kg
        if not 0.0 <= lo <= hi <= 10.0:
            raise CertificateError(f"added_mass_kg: {self.added_mass_kg}, expected 0 <= lo <= hi <= 10 kg")
        if not 0.0 <= self.com_offset_m <= 0.2:
            raise CertificateError(f"com_offset_m: {self.com_offset_m}, expected in [0, 0.2] m")

    def to_dict(self) -> dict[str, Any]:
        return {"support_line_offset_m": self.support_line_offset_m, "added_mass_kg": list(self.added_mass_kg),
                "com_offset_m": self.com_offset_m}

    @staticmethod
    def from_dict(d: dict) -> FamilySpec:
        return FamilySpec(float(d["support_line_offset_m"]), tuple(float(v) for v in d["added_mass_kg"]),
                          float(d["com_offset_m"]))


def _plant(name: str, mass: float, inertia: np.ndarray, r: np.ndarray, dt: float) -> Plant:
    f_ref = reference_forces(mass, np.zeros(3), r)
    A, B = vbl_matrices(mass, inertia, np.eye(3), r, f_ref)
    A_d, B_d = zoh(A, B, dt)
    return Plant(A_d, B_d, f_ref.reshape(-1), name)


def family_plants(mass: float, inertia: np.ndarray, r_feet: np.ndarray, dt: float, spec: FamilySpec,
                  include_nominal: bool = True) -> list[Plant]:
    """The nominal plant (rebuilt from mass, inertia, r_feet) and the vertices of ``spec``.

    mass [kg]; inertia (3, 3) about the CoM, world axes [kg m²]; r_feet (2, 3): support feet − CoM [m]."""
    r = np.asarray(r_feet, dtype=float).reshape(2, 3)
    I0 = np.asarray(inertia, dtype=float).reshape(3, 3)
    out = [_plant("nominal", mass, I0, r, dt)] if include_nominal else []
    d = r[1, :2] - r[0, :2]
    u = d / np.linalg.norm(d)
    n = np.array([-u[1], u[0]])
    f = reference_forces(mass, np.zeros(3), r)[:, 2]
    s = float(f[1] / f.sum())  # the CoM's fraction along the line (lever rule)
    a = spec.support_line_offset_m
    if a > 0:
        for label, delta in (("line +", a * u), ("line -", -a * u), ("turned +", a * n), ("turned -", -a * n)):
            rr = r.copy()
            rr[0, :2] -= s * delta
            rr[1, :2] += (1.0 - s) * delta
            out.append(_plant(f"support {label}{a * 100:.0f} cm", mass, I0, rr, dt))
    dm = spec.added_mass_kg[1]
    c = spec.com_offset_m
    if dm > 0:
        for label, off in (("ahead", (c, 0, 0)), ("behind", (-c, 0, 0)), ("left", (0, c, 0)), ("right", (0, -c, 0))):
            off = np.asarray(off, dtype=float)
            m2 = mass + dm
            shift = dm * off / m2  # the composite CoM moves towards the payload
            rb, rp = -shift, off - shift  # the robot's CoM and the payload, from the new CoM
            I2 = I0 + mass * (-hat(rb) @ hat(rb)) + dm * (-hat(rp) @ hat(rp))
            out.append(_plant(f"+{dm:g} kg {label} {c * 100:.0f} cm", m2, I2, r - shift, dt))
    return out


def relative_to(nominal: Plant, rebuilt: list[Plant]) -> list[Plant]:
    """The family's plants expressed about a stored nominal: each vertex's change from the rebuilt
    nominal (rebuilt[0]) added to the stored one, so the family is centred on exactly the model the
    network was trained and certified on (the stored model was linearised at its own desired
    orientation, the rebuilt ones at the identity; their difference is of order 1e-3 in A_d)."""
    base = rebuilt[0]
    return [Plant(nominal.A_d + (p.A_d - base.A_d), nominal.B_d + (p.B_d - base.B_d),
                  nominal.u_d + (p.u_d - base.u_d), p.name) for p in rebuilt]


def check_family(cert: Any, prob: Any, plants: list[Plant]) -> list[dict[str, Any]]:
    """Does the certificate's own (P, Λ), found on the nominal plant, also certify each plant?

    Per plant: the certified decay rate from (P, Λ) (``trainer.roa.decay_factor``, the same
    coordinate-free test as the certificate's), its force rows' budget at the certificate's sector
    scales, and the sampled check with the real network. A plant passes when its decay rate is at
    least the acceptance threshold, its force rows leave the ellipsoid inside the force set and
    every sample passes. Returns one dict per plant (name, sigma_cert_per_s, passes, why)."""
    from dataclasses import replace

    from trainer.roa import _verify_nn, decay_factor, sectors, sigma_from_beta

    out = []
    need = prob.cfg.accept_fraction * prob.cfg.sigma
    for p in plants:
        sub = replace(prob, plants=(p,))
        spec, sec, why = sub.spec(cert.s1, cert.s2)
        if spec is None:
            out.append({"name": p.name, "sigma_cert_per_s": None, "passes": False, "why": why})
            continue
        sig = sigma_from_beta(decay_factor(spec, cert.P, cert.lam), prob.cfg.dt)
        rows_ok = bool(np.all(np.einsum("ij,jk,ik->i", spec.rows, cert.Q1, spec.rows) <= 1.0 + 1e-6))
        ver = _verify_nn(sub, sectors(sub.W, sub.x_box, cert.s1, cert.s2), cert.P, cert.Q1)
        passes = sig >= need and rows_ok and ver["fraction"] == 1.0
        why = "" if passes else (f"decay {sig:.3g} /s < {need:g}" if sig < need else
                                 "force rows not met on the ellipsoid" if not rows_ok else
                                 f"sampled check {ver['fraction']:.4f}")
        out.append({"name": p.name, "sigma_cert_per_s": sig, "passes": bool(passes), "why": why,
                    "verify": ver})
    return out


def certified_family(cert: Any, prob: Any, nominal: Plant, mass: float, inertia: np.ndarray, r_feet: np.ndarray,
                     dt: float, target: FamilySpec | None = None, steps: int = 4) -> dict[str, Any]:
    """The largest family (``target`` scaled by 1, 1/2, 1/4, ... ``steps`` times) whose every vertex
    the certificate's (P, Λ) certifies (``check_family``); {"family": spec dict or None, "tried": [...]}."""
    target = FamilySpec() if target is None else target
    tried = []
    for k in range(steps):
        f = 0.5**k
        spec = FamilySpec(target.support_line_offset_m * f, (0.0, target.added_mass_kg[1] * f),
                          target.com_offset_m)
        plants = relative_to(nominal, family_plants(mass, inertia, r_feet, dt, spec))
        res = check_family(cert, prob, plants)
        ok = all(r["passes"] for r in res)
        tried.append({"family": spec.to_dict(), "all_pass": ok,
                      "vertices": [{k2: v for k2, v in r.items() if k2 != "verify"} for r in res]})
        if ok:
            return {"family": spec.to_dict(), "tried": tried,
                    "method": "the nominal certificate's (P, Lambda) checked at every vertex (decay rate, force rows, "
                              "sampled check): a common Lyapunov function over the vertices"}
    return {"family": None, "tried": tried, "method": "no scaled family passed at every vertex"}
