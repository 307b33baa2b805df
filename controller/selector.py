"""The selector's safety rule (paper Fig. 1): when a two-leg network may act, pure and small.

In a two-leg phase the network of the supporting diagonal gives δu only while the error e is
inside the Table I box (``go2.constants.SAFETY_BOX``) and inside the network's certified
region, the Lyapunov ellipsoid {x : xᵀ P x ≤ 1} in the scaled coordinates x = e / e_scale of
its certificate. A network whose certificate is infeasible (or absent) has no certified
region: the box alone applies, and the controller says so when it loads it.

Both the imitation and the certificate are of one plant: the teacher's model of the robot the
dataset was recorded on (its nominal model: ``mass``, and the support feet at ``r_feet_world``).
The CoM may move along the support line (the dataset's targets do), but feet placed differently
(a support line longer, shorter or turned) or a different mass (an unknown payload, as the
controller's payload estimate finds it) make another plant that neither covers. So a two-leg phase
whose support line (foot a → foot b, in the heading frame) differs from the network's by more
than ``max_stance_change_m``, or whose estimated mass differs from the network's by more than
the fraction ``max_mass_change``, is the teacher's from its start (:func:`plant_mismatch`).

Once the error leaves the box or the region, the teacher (VBL-QP) takes over for the rest of
that two-leg phase (no chattering between the two); if the error leaves the box under the
teacher too, the caller goes back to four legs. Every decision carries a one-line reason for
the log.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from go2.constants import E_P, E_R, E_V, E_W, N_E, SAFETY_BOX

_PARTS = (("position", E_P, "m"), ("velocity", E_V, "m/s"), ("orientation", E_R, "rad"), ("body rate", E_W, "rad/s"))


@dataclass(frozen=True)
class CertifiedRegion:
    """{e : (e / e_scale)ᵀ P (e / e_scale) ≤ 1}; P (12, 12) positive definite, e_scale (12,)."""

    P: np.ndarray
    e_scale: np.ndarray

    @staticmethod
    def from_certificate(cert: dict, e_scale: np.ndarray) -> CertifiedRegion | None:
        """The region of a model file's certificate dict, or None if it certifies nothing
        (infeasible, or no P / Q1 stored)."""
        if not cert.get("feasible"):
            return None
        if cert.get("P") is not None:
            P = np.asarray(cert["P"], dtype=float).reshape(N_E, N_E)
        elif cert.get("Q1") is not None:
            P = np.linalg.inv(np.asarray(cert["Q1"], dtype=float).reshape(N_E, N_E))
        else:
            return None
        scale = np.asarray(cert.get("e_scale", e_scale), dtype=float).reshape(N_E)
        return CertifiedRegion(P=0.5 * (P + P.T), e_scale=scale)

    def level(self, e: np.ndarray) -> float:
        """xᵀ P x at x = e / e_scale (≤ 1 inside)."""
        x = np.asarray(e, dtype=float) / self.e_scale
        return float(x @ self.P @ x)


def outside_box(e: np.ndarray, box: np.ndarray = SAFETY_BOX) -> str:
    """'' if |e_i| ≤ box_i for every component, else which part left the box and by how much
    (a NaN component is outside)."""
    e = np.asarray(e, dtype=float)
    if (np.abs(e) <= box).all():
        return ""  # the every-tick case: one comparison
    for name, sl, unit in _PARTS:
        over = ~(np.abs(e[sl]) <= box[sl])  # NaN counts as outside
        if over.any():
            i = int(np.argmax(over)) if np.isnan(e[sl]).any() else int(np.argmax(np.abs(e[sl]) - box[sl]))
            return f"{name} error {float(e[sl][i]):+.3f} {unit} outside the Table I box ±{float(box[sl][i]):g}"
    return ""


def network_may_act(e: np.ndarray, region: CertifiedRegion | None, box: np.ndarray = SAFETY_BOX) -> str:
    """'' if the network may give δu at error e, else why not (box first, then the region)."""
    why = outside_box(e, box)
    if why:
        return why
    if region is not None:
        lvl = region.level(e)
        if not lvl <= 1.0:  # NaN counts as outside
            return f"error outside the certified region (xᵀPx = {lvl:.3g} > 1)"
    return ""


@dataclass(frozen=True)
class NominalPlant:
    """A network's plant: its support line (2,) [m] in the dataset's heading frame (the collect
    run's; it starts facing +x), foot b − foot a of ``nominal_model.r_feet_world``, and its mass
    [kg]; either None if the model file does not store it."""

    line: np.ndarray | None
    mass_kg: float | None

    @staticmethod
    def from_meta(meta: dict) -> NominalPlant:
        nm = meta.get("nominal_model") or {}
        r = nm.get("r_feet_world")
        line = None
        if r is not None:
            rr = np.asarray(r, dtype=float).reshape(2, 3)
            line = rr[1, :2] - rr[0, :2]
        mass = nm.get("mass")
        return NominalPlant(line=line, mass_kg=None if mass is None else float(mass))


def stance_change(p_support_world: np.ndarray, R_heading: np.ndarray, line: np.ndarray) -> float:
    """How far this support line is from a network's [m]: ‖(R_headingᵀ (p_b − p_a))_xy − line‖,
    p_support_world (2, 3) the support feet in interface order, R_heading (3, 3) world ← heading
    frame. Invariant to where the robot stands and which way it faces."""
    p = np.asarray(p_support_world, dtype=float)
    d = np.asarray(R_heading, dtype=float).T @ (p[1] - p[0])
    return float(np.hypot(d[0] - line[0], d[1] - line[1]))


def plant_mismatch(plant: NominalPlant | None, p_support_world: np.ndarray, R_heading: np.ndarray,
                   mass_kg: float, max_stance_change_m: float, max_mass_change: float) -> str:
    """'' if this two-leg phase's plant is the network's, else why not (the stance, then the mass)."""
    if plant is None:
        return ""
    if plant.line is not None:
        d = stance_change(p_support_world, R_heading, plant.line)
        if not d <= max_stance_change_m:
            return (f"support line {d * 1e3:.0f} mm from the network's nominal stance (max "
                    f"{max_stance_change_m * 1e3:.0f} mm): outside the plant it imitates and was certified on")
    if plant.mass_kg is not None:
        dm = mass_kg / plant.mass_kg - 1.0
        if not abs(dm) <= max_mass_change:
            return (f"estimated mass {mass_kg:.2f} kg, {dm:+.1%} from the network's {plant.mass_kg:.2f} kg (max "
                    f"±{max_mass_change:.0%}): outside the plant it imitates and was certified on")
    return ""


__all__ = ["CertifiedRegion", "NominalPlant", "network_may_act", "outside_box", "plant_mismatch", "stance_change"]
