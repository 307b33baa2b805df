"""Typed configuration of the leg-odometry Kalman filter, and the package's root exception.

Noise figures are continuous-time densities (process) or per-sample standard deviations
(measurements); the filter discretises them with its control period ``dt``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from go2.constants import FOOT_RADIUS


class EstimatorError(ValueError):
    """Root exception of the ``estimator`` package: one line naming field, value and what is allowed."""


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise model, contact detection and reset convention of :class:`LegKalmanEstimator`.

    Attributes:
        contact_on_n: foot normal force above which a foot in swing is declared in contact [N].
        contact_off_n: foot normal force below which a foot in contact is declared in swing [N];
            must be below ``contact_on_n`` (the gap is the hysteresis).
        accel_noise: white-noise density of the world acceleration input [m/s²/√Hz]
            (accelerometer noise, bias and orientation error folded together).
        base_process_noise: random-walk density on the base position [m/√s] (model mismatch).
        foot_process_noise: random-walk density of a stance foot's world position [m/√s]
            (foot-sphere rolling and slip).
        foot_meas_noise: standard deviation of a kinematic foot position, per axis [m].
        vel_meas_noise: standard deviation of a stance foot's base-velocity measurement
            v = −R(ω×p_foot + J q̇), per axis [m/s].
        use_velocity_meas: whether stance feet also give base-velocity measurements.
        gyro_lpf_hz: cut-off of a first-order low-pass on the gyro [Hz]; 0 passes it through.
        initial_height: base height used by ``reset`` when ``reset_from_kinematics`` is false [m].
        reset_from_kinematics: at reset, take the base height from the four feet's kinematics,
            their sphere centres resting at ``reset_ground_height + foot_radius``.
        reset_ground_height: world height of the ground under the feet at reset [m].
        foot_radius: foot-sphere radius [m] (kinematics gives sphere centres).
        initial_pos_std: prior standard deviation of the base position at reset [m].
        initial_vel_std: prior standard deviation of the base velocity at reset [m/s].
        max_dt: largest accepted gap between two updates [s]; a longer one raises.
    """

    contact_on_n: float = 20.0
    contact_off_n: float = 10.0
    accel_noise: float = 0.5
    base_process_noise: float = 1e-4
    foot_process_noise: float = 2e-4
    foot_meas_noise: float = 2e-3
    vel_meas_noise: float = 0.05
    use_velocity_meas: bool = True
    gyro_lpf_hz: float = 0.0
    initial_height: float = 0.3
    reset_from_kinematics: bool = True
    reset_ground_height: float = 0.0
    foot_radius: float = FOOT_RADIUS
    initial_pos_std: float = 1e-3
    initial_vel_std: float = 0.1
    max_dt: float = 0.05

    def __post_init__(self) -> None:
        positive = (
            "contact_on_n",
            "accel_noise",
            "foot_meas_noise",
            "vel_meas_noise",
            "initial_pos_std",
            "initial_vel_std",
            "max_dt",
        )
        non_negative = ("contact_off_n", "base_process_noise", "foot_process_noise", "gyro_lpf_hz",
                        "foot_radius")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float) and not (isinstance(v, int | float) and math.isfinite(v)):
                raise EstimatorError(f"{f.name}: {v!r} is not allowed; use a finite number")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise EstimatorError(f"{name}: {getattr(self, name)!r} is not allowed; use a value > 0")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise EstimatorError(f"{name}: {getattr(self, name)!r} is not allowed; use a value >= 0")
        if self.contact_off_n >= self.contact_on_n:
            raise EstimatorError(
                f"contact_off_n: {self.contact_off_n!r} is not allowed; use a value below "
                f"contact_on_n = {self.contact_on_n!r}"
            )
        if not self.initial_height > 0.0:
            raise EstimatorError(f"initial_height: {self.initial_height!r} is not allowed; use a value > 0")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EstimatorConfig:
        """Build from a mapping (e.g. a YAML section); unknown keys raise, listing the valid ones."""
        names = {f.name for f in fields(cls)}
        for key in data:
            if key not in names:
                raise EstimatorError(f"{key}: unknown estimator field; allowed: {', '.join(sorted(names))}")
        return cls(**data)
