"""Online estimate of the whole robot's mass and CoM offset from the **measured** foot forces.

An unknown payload (``payload_kg`` at ``payload_pos_m`` on the base) moves the true CoM away
from the controller's model CoM; on two point feet 1 mm of CoM offset costs ≈ 0.05 rad of tilt
(DESIGN.md findings), so 1 kg at 5 cm (≈ 3 mm) topples a diagonal. During a four-leg settle the
robot is static, and then (flat ground, feet at one height, no net horizontal force)

    m = Σ f_z,i / g,            p_com,xy = Σ f_z,i p_i,xy / Σ f_z,i   (the centre of pressure),

with f_z,i the FOOT_FORCE readings (normal force: vertical on flat ground) and p_i the feet's
contact points. Commanded forces are not used: joint stiction biases them by ≈ 3 mm.

The estimate is an offset of the CoM in the **yaw frame of the base** (x forward, y left,
level) plus a total mass, so it follows the robot as it turns:
``p_com_world = p_com_model + R_yaw · (dx, dy, 0)``. The payload's height is not observable
from static forces; its share of the composite inertia (≈ m_p d², a few % here) is ignored,
and so is the ≈ m_p/m change of the offset when the legs move (the offset is fixed, the
model CoM moves with the legs).

During a two-leg hold :func:`adapt_on_line` refines the offset's component normal to the
support line (the balanced CoM lies on it). The static estimate alone is sensitive: the
offset error times the payload's unobservable height couples with body tilt, and 0.3 mm
gave 0.08 rad of steady tilt on one diagonal in the in-process tests.

Pure: :class:`PayloadAccumulator` is a value updated by :func:`accumulate`;
:func:`estimate` turns it into a :class:`PayloadEstimate`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from go2.constants import GRAVITY, N_LEGS


class PayloadError(ValueError):
    """Bad payload-estimator configuration or input (one line: field, value, allowed)."""


@dataclass(frozen=True)
class PayloadConfig:
    """min_samples: samples (ticks) a window needs before it gives an estimate;
    v_max_m_s: largest estimated CoM speed [m/s] of a sample that is used (static only);
    f_min_n: smallest total vertical force [N] of a usable sample (robot on its feet);
    max_offset_m: largest credible CoM offset [m] (larger: the estimate is refused);
    mass_range: credible total mass as factors of the model mass (lo, hi);
    hold_gain_per_s: rate [1/s] at which a two-leg hold pulls the offset towards putting the
    CoM estimate on the support line (0: off); hold_wait_s: time into a hold before it does."""

    min_samples: int = 250
    v_max_m_s: float = 0.02
    f_min_n: float = 50.0
    max_offset_m: float = 0.05
    mass_range: tuple[float, float] = (0.8, 1.5)
    hold_gain_per_s: float = 0.3
    hold_wait_s: float = 1.0

    def __post_init__(self) -> None:
        if self.min_samples < 1:
            raise PayloadError(f"payload.min_samples: {self.min_samples} is not allowed (needs >= 1)")
        if not self.v_max_m_s > 0.0:
            raise PayloadError(f"payload.v_max_m_s: {self.v_max_m_s} is not allowed (needs > 0 m/s)")
        if not self.f_min_n > 0.0:
            raise PayloadError(f"payload.f_min_n: {self.f_min_n} is not allowed (needs > 0 N)")
        if not self.max_offset_m > 0.0:
            raise PayloadError(f"payload.max_offset_m: {self.max_offset_m} is not allowed (needs > 0 m)")
        if not (math.isfinite(self.hold_gain_per_s) and self.hold_gain_per_s >= 0.0):
            raise PayloadError(f"payload.hold_gain_per_s: {self.hold_gain_per_s} is not allowed (needs >= 0)")
        if not (math.isfinite(self.hold_wait_s) and self.hold_wait_s >= 0.0):
            raise PayloadError(f"payload.hold_wait_s: {self.hold_wait_s} is not allowed (needs >= 0 s)")
        lo, hi = self.mass_range
        if not 0.0 < lo < 1.0 < hi:
            raise PayloadError(f"payload.mass_range: {self.mass_range} is not allowed (needs 0 < lo < 1 < hi)")


@dataclass(frozen=True)
class PayloadAccumulator:
    """Running sums of one settle window: n samples, Σ total force [N], Σ offset (yaw frame) [m]."""

    n: int = 0
    sum_fz_n: float = 0.0
    sum_offset_yaw: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class PayloadEstimate:
    """mass_kg: whole robot with payload [kg]; offset_yaw_m: CoM offset (dx, dy) in the base's
    yaw frame [m]; n_samples: samples behind it (0: the model's own, no correction)."""

    mass_kg: float
    offset_yaw_m: tuple[float, float] = (0.0, 0.0)
    n_samples: int = 0

    def com_world(self, p_com_model_world: np.ndarray, yaw: float) -> np.ndarray:
        """Corrected whole-robot CoM [m, world] from the model's CoM and the base yaw [rad]."""
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = self.offset_yaw_m
        out = np.array(p_com_model_world, dtype=float)
        out[0] += c * dx - s * dy
        out[1] += s * dx + c * dy
        return out


def accumulate(
    cfg: PayloadConfig,
    acc: PayloadAccumulator,
    foot_force_n: np.ndarray,
    p_contact_world: np.ndarray,
    p_com_model_world: np.ndarray,
    v_com_world: np.ndarray,
    yaw: float,
) -> PayloadAccumulator:
    """Add one tick's sample if the robot is static and on its feet; else return ``acc``.

    foot_force_n (4,) measured normal forces [N]; p_contact_world (4, 3) foot contact points
    [m]; p_com_model_world (3,) model CoM [m]; v_com_world (3,) estimated CoM velocity [m/s];
    yaw: base yaw [rad].
    """
    f = np.asarray(foot_force_n, dtype=float)
    p = np.asarray(p_contact_world, dtype=float)
    if f.shape != (N_LEGS,) or p.shape != (N_LEGS, 3):
        raise PayloadError(f"foot_force_n, p_contact_world: shapes {f.shape}, {p.shape} are not allowed")
    total = float(f.sum())
    if total < cfg.f_min_n or float(np.linalg.norm(v_com_world)) > cfg.v_max_m_s:
        return acc
    cop = f @ p[:, :2] / total
    dx_w = float(cop[0] - p_com_model_world[0])
    dy_w = float(cop[1] - p_com_model_world[1])
    c, s = math.cos(yaw), math.sin(yaw)
    sx, sy = acc.sum_offset_yaw
    return replace(
        acc,
        n=acc.n + 1,
        sum_fz_n=acc.sum_fz_n + total,
        sum_offset_yaw=(sx + c * dx_w + s * dy_w, sy - s * dx_w + c * dy_w),
    )


def estimate(
    cfg: PayloadConfig, acc: PayloadAccumulator, model_mass_kg: float, gravity: float = GRAVITY
) -> tuple[PayloadEstimate | None, str]:
    """The window's estimate and ``"ok"``, or None and why not (too few samples, not credible)."""
    if acc.n < cfg.min_samples:
        return None, f"{acc.n} static samples (needs >= {cfg.min_samples})"
    mass = acc.sum_fz_n / acc.n / gravity
    dx, dy = (v / acc.n for v in acc.sum_offset_yaw)
    lo, hi = cfg.mass_range
    if not lo * model_mass_kg <= mass <= hi * model_mass_kg:
        return None, (
            f"mass {mass:.3f} kg is not credible (allowed {lo * model_mass_kg:.2f}..{hi * model_mass_kg:.2f} kg)"
        )
    if math.hypot(dx, dy) > cfg.max_offset_m:
        return None, f"CoM offset {math.hypot(dx, dy):.4f} m is not credible (allowed <= {cfg.max_offset_m} m)"
    return PayloadEstimate(mass_kg=float(mass), offset_yaw_m=(float(dx), float(dy)), n_samples=acc.n), "ok"


def adapt_on_line(
    cfg: PayloadConfig,
    est: PayloadEstimate,
    p_com_world: np.ndarray,
    p_a_world: np.ndarray,
    p_b_world: np.ndarray,
    yaw: float,
    dt: float,
) -> PayloadEstimate:
    """Two-leg hold: pull the offset so that the CoM estimate moves onto the support line a → b.

    Balanced on two point feet, the true CoM lies on their support line; a CoM estimate that
    stays a distance d off it is off by d (the LQR holds that error with a tilt). The offset's
    component normal to the line moves by −``hold_gain_per_s``·dt·d (an integrator with time
    constant 1/gain). p_com_world: the current (corrected) CoM estimate [m]; p_a_world,
    p_b_world: the support feet's contact points [m]; yaw [rad]; dt [s].
    """
    if cfg.hold_gain_per_s <= 0.0:
        return est
    d = np.asarray(p_b_world[:2], dtype=float) - p_a_world[:2]
    n = float(np.hypot(d[0], d[1]))
    if n < 1e-6:
        return est
    u = d / n
    rel = np.asarray(p_com_world[:2], dtype=float) - p_a_world[:2]
    perp_w = rel - (rel @ u) * u  # the estimate's normal offset from the line [m, world]
    k = min(cfg.hold_gain_per_s * dt, 1.0)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = est.offset_yaw_m
    dx -= k * (c * perp_w[0] + s * perp_w[1])
    dy -= k * (-s * perp_w[0] + c * perp_w[1])
    if math.hypot(dx, dy) > cfg.max_offset_m:
        return est
    return replace(est, offset_yaw_m=(dx, dy))


__all__ = [
    "adapt_on_line",
    "PayloadAccumulator",
    "PayloadConfig",
    "PayloadError",
    "PayloadEstimate",
    "accumulate",
    "estimate",
]
