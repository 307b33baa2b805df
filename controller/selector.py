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

A model file whose meta carries ``certified_family`` (:class:`CertifiedFamily`: the support line
anywhere within ``support_line_offset_m`` of nominal, total mass nominal + ``added_mass_kg``
(lo, hi), a payload CoM offset up to ``com_offset_m`` per axis) was certified over that family of
plants, and the plant check is then "inside the certified family" instead of the nominal
tolerance (:func:`plant_mismatch`).

Inside the region the certificate guarantees more than membership: V(x) = xᵀ P x decreases every
tick, V(x⁺) ≤ β V(x) with β = exp(−2 σ dt) (σ the certificate's ``sigma_cert_per_s``; without it
β = 1, V does not grow). :class:`LyapunovWatch` checks that the network behaves so on the
controller's estimate x̂ = x + n (n the estimator's error). On s = √V = ‖x‖_P, a norm, the
certificate gives s_k ≤ g s_{k−N} over N ticks with g = β^{N/2}, and with the triangle
inequality ŝ_k ≤ g ŝ_{k−N} + (1 + g) ν where the estimator's error stays below ν in P-norm. A
constant estimator bias (the CoM estimate's few mm) is not counted: the network regulates x̂,
not x, so the bias moves the point x̂ settles at, which the window does not see as growth once
settled; what moves ŝ from tick to tick is the varying part of n. ν is the P-norm of that part,
ν = √(Σ_i P_ii (b_i / e_scale_i)²) with b (:class:`WatchConfig` ``noise_e``) about three times
the per-tick noise of the estimator measured against the simulator's ground truth on two legs
(std 0.01 mm, 0.9 mm/s, 0.5 mrad, 2 mrad/s for p, v, R, ω; p floored at 0.1 mm). A network whose ŝ breaks
that bound on ``persist_ticks`` consecutive ticks (a single noise spike does not persist; a
growing mode does) gives way to the teacher for the rest of the two-leg phase, like one whose
error leaves the region.

Once the error leaves the box or the region, or V grows so, the teacher (VBL-QP) takes over for
the rest of that two-leg phase (no chattering between the two); if the error leaves the box
under the teacher too, the caller goes back to four legs. Every decision carries a one-line
reason for the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, types

from go2.constants import CONTROL_DT, E_P, E_R, E_V, E_W, N_E, SAFETY_BOX

_PARTS = (("position", E_P, "m"), ("velocity", E_V, "m/s"), ("orientation", E_R, "rad"), ("body rate", E_W, "rad/s"))


class SelectorError(ValueError):
    """A model file's certificate or certified family that the selector cannot use (one line)."""


@dataclass(frozen=True)
class CertifiedRegion:
    """{e : (e / e_scale)ᵀ P (e / e_scale) ≤ 1}; P (12, 12) positive definite, e_scale (12,);
    sigma_per_s: the certified decay rate σ [1/s] of V (None: the certificate states none, V
    does not grow)."""

    P: np.ndarray
    e_scale: np.ndarray
    sigma_per_s: float | None = None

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
        scale = np.asarray(cert.get("e_scale") if cert.get("e_scale") is not None else e_scale,
                           dtype=float).reshape(N_E)
        sigma = cert.get("sigma_cert_per_s")
        if sigma is not None and not (isinstance(sigma, int | float) and math.isfinite(sigma) and sigma >= 0.0):
            raise SelectorError(f"certificate.sigma_cert_per_s: {sigma!r} is not allowed (needs a finite value >= 0)")
        P = 0.5 * (P + P.T)
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(scale)) and np.all(scale > 0.0)):
            raise SelectorError("certificate.P, e_scale: not finite (or e_scale <= 0); needs finite values")
        if np.linalg.eigvalsh(P)[0] <= 0.0:
            raise SelectorError(f"certificate.P: smallest eigenvalue {np.linalg.eigvalsh(P)[0]:.3g} is not allowed "
                                "(needs a positive definite P)")
        return CertifiedRegion(P=P, e_scale=scale, sigma_per_s=None if sigma is None else float(sigma))

    def to_log(self) -> dict:
        """P, e_scale and σ as JSON-ready lists (the /selector "loaded" record: the report
        measures the network's ticks inside the region from it)."""
        return {"P": self.P.tolist(), "e_scale": self.e_scale.tolist(), "sigma_cert_per_s": self.sigma_per_s}

    def level(self, e: np.ndarray) -> float:
        """xᵀ P x at x = e / e_scale (≤ 1 inside)."""
        x = np.asarray(e, dtype=float) / self.e_scale
        return float(x @ self.P @ x)


_IN_F1 = types.Array(types.float64, 1, "A", readonly=True)


@njit(types.boolean(_IN_F1, _IN_F1), cache=True, nogil=True)
def _k_inside_box(e, box):  # type: ignore[no-untyped-def]
    """``(np.abs(e) <= box).all()`` compiled (a NaN is outside)."""
    if e.shape[0] != box.shape[0]:
        return False
    for i in range(e.shape[0]):
        if not abs(e[i]) <= box[i]:
            return False
    return True


def outside_box(e: np.ndarray, box: np.ndarray = SAFETY_BOX) -> str:
    """'' if |e_i| ≤ box_i for every component, else which part left the box and by how much
    (a NaN component is outside)."""
    e = np.asarray(e, dtype=float)
    try:
        inside = _k_inside_box(e, box) if e.shape == box.shape else bool((np.abs(e) <= box).all())
    except TypeError:  # a box of another dtype than the kernel's
        inside = bool((np.abs(e) <= box).all())
    if inside:
        return ""  # the every-tick case: one compiled check
    for name, sl, unit in _PARTS:
        over = ~(np.abs(e[sl]) <= box[sl])  # NaN counts as outside
        if over.any():
            i = int(np.argmax(over)) if np.isnan(e[sl]).any() else int(np.argmax(np.abs(e[sl]) - box[sl]))
            return f"{name} error {float(e[sl][i]):+.3f} {unit} outside the Table I box ±{float(box[sl][i]):g}"
    return ""


@dataclass(frozen=True)
class WatchConfig:
    """The Lyapunov watch's rule (module docstring). window_ticks: N, ticks between the two V
    compared (fewer at a phase's start, until N ticks have passed). 250 (0.5 s): the noise
    allowance is added once while the certified decay and a growing mode both compound, so a
    longer window tells them apart sooner; 0.5 s is a quarter of the ~2 s an uncontrolled
    diagonal takes to fall. persist_ticks: consecutive ticks the bound must fail; noise_e (12,):
    per-tick estimator noise b of [p (m), v (m/s), R (rad), ω (rad/s)]."""

    window_ticks: int = 250
    persist_ticks: int = 5
    noise_e: tuple[float, ...] = (1e-4,) * 3 + (3e-3,) * 3 + (1.5e-3,) * 3 + (6e-3,) * 3

    def __post_init__(self) -> None:
        if self.window_ticks < 1 or self.persist_ticks < 1:
            raise SelectorError(f"watch.window_ticks, persist_ticks: {self.window_ticks}, {self.persist_ticks} "
                                "are not allowed (need >= 1)")
        if len(self.noise_e) != N_E or any(not (math.isfinite(v) and v >= 0.0) for v in self.noise_e):
            raise SelectorError(f"watch.noise_e: {self.noise_e!r} is not allowed (needs {N_E} finite values >= 0)")


class LyapunovWatch:
    """One two-leg phase's check that √V of the network's ticks stays within what the
    certificate and the noise allow (module docstring): fed xᵀPx of each network tick, it compares
    √V with its value j = min(ticks seen, N) ticks before: √V_k ≤ g_j √V_{k−j} + (1 + g_j) ν,
    g_j = β^{j/2}."""

    __slots__ = ("g", "nu", "allowance", "n", "persist", "_buf", "_k", "_over")

    def __init__(self, region: CertifiedRegion, cfg: WatchConfig, dt: float = CONTROL_DT) -> None:
        beta = math.exp(-2.0 * (region.sigma_per_s or 0.0) * dt)
        self.n, self.persist = cfg.window_ticks, cfg.persist_ticks
        # Plain lists: a tick reads three scalars, faster from a list than from numpy arrays.
        self.g = [beta ** (j / 2.0) for j in range(self.n + 1)]  # g[j]: the certified shrink of √V over j ticks
        b = np.asarray(cfg.noise_e, dtype=float) / region.e_scale
        self.nu = math.sqrt(float(np.diag(region.P) @ (b * b)))
        self.allowance = [(1.0 + g) * self.nu for g in self.g]
        self._buf = [0.0] * self.n
        self._k = 0  # ticks seen
        self._over = 0  # consecutive ticks over the bound

    def step(self, level: float) -> str:
        """'' while V behaves as certified, else why not (level = xᵀPx of this tick)."""
        s = math.sqrt(max(level, 0.0))
        k, n = self._k, self.n
        why = ""
        if k > 0:
            j = k if k < n else n
            s_old = self._buf[(k - j) % n]
            g = self.g[j]
            allow = self.allowance[j]
            self._over = self._over + 1 if s > g * s_old + allow else 0
            if self._over >= self.persist:
                why = (f"V grew beyond its certificate: √V {s:.3g} > {g:.3f} × {s_old:.3g} {j} ticks before + noise "
                       f"{allow:.3g} ({self.persist} ticks in a row)")
        self._buf[k % n] = s
        self._k = k + 1
        return why


def network_may_act(e: np.ndarray, region: CertifiedRegion | None, box: np.ndarray = SAFETY_BOX,
                    watch: LyapunovWatch | None = None) -> str:
    """'' if the network may give δu at error e, else why not (box first, then the region, then
    the Lyapunov watch of this phase, when given)."""
    why = outside_box(e, box)
    if why:
        return why
    if region is not None:
        lvl = region.level(e)
        if not lvl <= 1.0:  # NaN counts as outside
            return f"error outside the certified region (xᵀPx = {lvl:.3g} > 1)"
        if watch is not None:
            return watch.step(lvl)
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


@dataclass(frozen=True)
class CertifiedFamily:
    """The plants a model file's certificate covers (meta ``certified_family``): the support line
    within ``support_line_offset_m`` [m] of the nominal one, total mass nominal + ``added_mass_kg``
    (lo, hi) [kg], the payload's CoM offset up to ``com_offset_m`` [m] per horizontal axis."""

    support_line_offset_m: float
    added_mass_kg: tuple[float, float]
    com_offset_m: float

    @staticmethod
    def from_meta(meta: dict) -> CertifiedFamily | None:
        """The family of a model file's meta, None if it stores none; SelectorError if malformed."""
        raw = meta.get("certified_family")
        if raw is None:
            return None
        if not isinstance(raw, dict):
            raise SelectorError(f"meta.certified_family: {raw!r} is not allowed (needs a mapping)")
        try:
            off = float(raw["support_line_offset_m"])
            lo, hi = (float(v) for v in raw["added_mass_kg"])
            com = float(raw["com_offset_m"])
        except (KeyError, TypeError, ValueError):
            raise SelectorError(
                f"meta.certified_family: {raw!r} is not allowed (needs support_line_offset_m [m], "
                "added_mass_kg [lo, hi] kg, com_offset_m [m])") from None
        if not (math.isfinite(off) and off > 0.0 and math.isfinite(com) and com >= 0.0
                and math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise SelectorError(f"meta.certified_family: {raw!r} is not allowed (needs offset > 0, com >= 0, "
                                "finite lo <= hi)")
        return CertifiedFamily(support_line_offset_m=off, added_mass_kg=(lo, hi), com_offset_m=com)


def plant_mismatch(plant: NominalPlant | None, p_support_world: np.ndarray, R_heading: np.ndarray,
                   mass_kg: float, max_stance_change_m: float, max_mass_change: float,
                   family: CertifiedFamily | None = None, com_offset_xy_m: np.ndarray | None = None,
                   com_offset_tol_m: float = 0.003) -> str:
    """'' if this two-leg phase's plant is the network's, else why not (the stance, the mass, then
    the CoM offset).

    Without a family: the nominal tolerance (the support line within ``max_stance_change_m`` of the
    nominal one, the mass within the fraction ``max_mass_change``). With one: inside the certified
    family, the support line within its offset, the estimated mass from nominal + lo − the
    estimate's tolerance (``max_mass_change`` of nominal: below nominal + lo only the estimate
    errs) to nominal + hi, and, where the controller has an estimate of the whole-robot CoM offset
    ``com_offset_xy_m`` (2,) [m] (yaw frame), m |offset_i| ≤ (m − m_nominal)₊ · com_offset_m + m ·
    ``com_offset_tol_m`` per axis: a payload m_p at d moves the CoM by m_p d / m; the tolerance is the
    offset estimate's own error without payload."""
    if plant is None:
        return ""
    rule = "the certified family" if family is not None else "the nominal tolerance"
    max_line = family.support_line_offset_m if family is not None else max_stance_change_m
    if plant.line is not None:
        d = stance_change(p_support_world, R_heading, plant.line)
        if not d <= max_line:
            return (f"support line {d * 1e3:.0f} mm from the network's nominal stance (max "
                    f"{max_line * 1e3:.0f} mm, {rule}): outside the plant it imitates and was certified on")
    if plant.mass_kg is not None:
        m0 = plant.mass_kg
        if family is None:
            dm = mass_kg / m0 - 1.0
            if not abs(dm) <= max_mass_change:
                return (f"estimated mass {mass_kg:.2f} kg, {dm:+.1%} from the network's {m0:.2f} kg (max "
                        f"±{max_mass_change:.0%}): outside the plant it imitates and was certified on")
        else:
            lo, hi = m0 + family.added_mass_kg[0] - max_mass_change * m0, m0 + family.added_mass_kg[1]
            if not lo <= mass_kg <= hi:
                return (f"estimated mass {mass_kg:.2f} kg outside the certified family's {lo:.2f}..{hi:.2f} kg "
                        f"(nominal {m0:.2f} kg + {family.added_mass_kg[0]:g}..{family.added_mass_kg[1]:g} kg)")
            if com_offset_xy_m is not None:
                off = np.abs(np.asarray(com_offset_xy_m, dtype=float)[:2])
                lim = max(mass_kg - m0, 0.0) * family.com_offset_m / mass_kg + com_offset_tol_m
                if not (off <= lim).all():
                    return (f"estimated CoM offset ({off[0] * 1e3:.1f}, {off[1] * 1e3:.1f}) mm beyond the certified "
                            f"family's {lim * 1e3:.1f} mm (a payload of {max(mass_kg - m0, 0.0):.2f} kg at up to "
                            f"{family.com_offset_m * 1e3:.0f} mm, + {com_offset_tol_m * 1e3:.0f} mm estimate error)")
    return ""


__all__ = [
    "CertifiedFamily",
    "CertifiedRegion",
    "LyapunovWatch",
    "NominalPlant",
    "SelectorError",
    "WatchConfig",
    "network_may_act",
    "outside_box",
    "plant_mismatch",
    "stance_change",
]
