"""STAND: joint PD to the home pose, ramped from wherever the legs are (standing or lying).

The mode the gait starts from. Pure: (config, memory, state) -> joint targets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from go2.constants import HOME_Q, N_MOTORS


@dataclass(frozen=True)
class StandConfig:
    kp: float = 60.0  # [N·m/rad]
    kd: float = 2.0  # [N·m·s/rad]
    ramp_s: float = 1.5  # time to move from the initial joint angles to the home pose [s]

    def __post_init__(self) -> None:
        if not (0.0 <= self.kp <= 500.0):
            raise ValueError(f"stand.kp: {self.kp} is out of range; allowed: 0..500 N·m/rad")
        if not (0.0 <= self.kd <= 10.0):
            raise ValueError(f"stand.kd: {self.kd} is out of range; allowed: 0..10 N·m·s/rad")
        if self.ramp_s <= 0.0:
            raise ValueError(f"stand.ramp_s: {self.ramp_s} must be > 0 s")


@dataclass
class StandMemory:
    t0: float
    q0: np.ndarray


@dataclass(frozen=True)
class JointCommand:
    """Per-motor setpoints in interface order, each (12,)."""

    p_des: np.ndarray
    v_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    t_ff: np.ndarray


def smoothstep(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def stand_command(
    cfg: StandConfig, mem: StandMemory, t: float, q_target: np.ndarray = HOME_Q
) -> JointCommand:
    """Joint PD towards ``q_target``, interpolated from ``mem.q0`` over ``cfg.ramp_s``."""
    s = smoothstep((t - mem.t0) / cfg.ramp_s)
    p = mem.q0 + (q_target - mem.q0) * s
    z = np.zeros(N_MOTORS)
    return JointCommand(p_des=p, v_des=z, kp=np.full(N_MOTORS, cfg.kp), kd=np.full(N_MOTORS, cfg.kd), t_ff=z)
