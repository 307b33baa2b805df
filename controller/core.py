"""The controller's core: decoded state in, joint command out, no I/O.

Modes: STAND (joint PD, from standing or lying), FOUR_LEG, TWO_LEG_<pair>, DAMP (fault).
The policy chosen on the command line decides which modes are used; ``stand`` only holds the
home pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from go2 import wire
from go2.constants import N_MOTORS, TICK_UNIT_S
from go2.scenario import Scenario

from .stand import JointCommand, StandConfig, StandMemory, stand_command

POLICIES = ("stand", "vbl", "nn")


class ControllerError(ValueError):
    """Bad controller configuration (one line: field, value, allowed)."""


class Mode(str, Enum):
    STAND = "STAND"
    FOUR_LEG = "FOUR_LEG"
    TWO_LEG_LFRH = "TWO_LEG_lfrh"
    TWO_LEG_RFLH = "TWO_LEG_rflh"
    DAMP = "DAMP"


@dataclass(frozen=True)
class ControllerConfig:
    policy: str = "stand"
    stand: StandConfig = field(default_factory=StandConfig)
    damp_kd: float = 2.0  # [N·m·s/rad]

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ControllerError(f"policy: {self.policy!r} is not allowed; allowed: {', '.join(POLICIES)}")

    @staticmethod
    def for_scenario(sc: Scenario, policy: str) -> ControllerConfig:
        return ControllerConfig(policy=policy)


@dataclass
class ControllerMemory:
    """Everything the controller remembers between ticks (explicit, loggable)."""

    t: float = 0.0
    mode: Mode = Mode.STAND
    stand: StandMemory | None = None
    mode_log: list[tuple[float, str, str]] = field(default_factory=list)  # (t, mode, why)


class Controller:
    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.mem = ControllerMemory()

    @property
    def t(self) -> float:
        return self.mem.t

    def _switch(self, mode: Mode, why: str) -> None:
        if mode != self.mem.mode or not self.mem.mode_log:
            self.mem.mode = mode
            self.mem.mode_log.append((self.mem.t, mode.value, why))

    def mode_history(self) -> list[dict]:
        return [{"t": t, "mode": m, "why": w} for t, m, w in self.mem.mode_log]

    def step(self, st: wire.State, footholds: bytes | None = None) -> tuple[JointCommand, dict[str, dict]]:
        """One control tick. Returns the command and log records ``{topic: message}``."""
        self.mem.t = st.tick * TICK_UNIT_S
        info: dict[str, dict] = {}
        if self.mem.stand is None:
            self.mem.stand = StandMemory(t0=self.mem.t, q0=np.asarray(st.q, dtype=float).copy())
            self._switch(Mode.STAND, "start")
        if self.mem.mode == Mode.DAMP:
            z = np.zeros(N_MOTORS)
            jc = JointCommand(p_des=st.q.copy(), v_des=z, kp=z, kd=np.full(N_MOTORS, self.cfg.damp_kd), t_ff=z)
        else:
            jc = stand_command(self.cfg.stand, self.mem.stand, self.mem.t)
        info["/mode"] = {"mode": self.mem.mode.value, "policy": self.cfg.policy}
        return jc, info
