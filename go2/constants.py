"""Go2 constants shared by every process: motor order, limits, home pose, layouts.

All figures come from ``shared/reference/go2_facts.md``. Interface (unitree_sdk2) order is
FR, FL, RR, RL; MuJoCo names are mapped by name, never by position.
"""

from __future__ import annotations

import numpy as np

#: Leg names in interface order (unitree_sdk2): index 0..3.
LEGS: tuple[str, ...] = ("FR", "FL", "RR", "RL")
#: Joint names within one leg, in interface order.
LEG_JOINTS: tuple[str, ...] = ("hip", "thigh", "calf")
#: Motor names in interface order, index 0..11 (e.g. ``FR_hip``).
MOTORS: tuple[str, ...] = tuple(f"{leg}_{j}" for leg in LEGS for j in LEG_JOINTS)
N_MOTORS = 12
N_LEGS = 4

#: Torque limit per motor [N·m], interface order.
TAU_MAX = np.array([23.7, 23.7, 45.43] * 4)

#: Joint ranges [rad], interface order, shape (12, 2).
_HIP = (-1.0472, 1.0472)
_THIGH_FRONT = (-1.5708, 3.4907)
_THIGH_REAR = (-0.5236, 4.5379)
_CALF = (-2.7227, -0.83776)
JOINT_RANGE = np.array(
    [_HIP, _THIGH_FRONT, _CALF, _HIP, _THIGH_FRONT, _CALF, _HIP, _THIGH_REAR, _CALF, _HIP, _THIGH_REAR, _CALF]
)

#: Home (standing) pose [rad], interface order.
HOME_Q = np.array([0.0, 0.9, -1.8] * 4)

# Geometry [m], base frame (x forward, y left, z up).
HIP_OFFSET = {  # hip joint position in the base frame
    "FR": (0.1934, -0.0465, 0.0),
    "FL": (0.1934, 0.0465, 0.0),
    "RR": (-0.1934, -0.0465, 0.0),
    "RL": (-0.1934, 0.0465, 0.0),
}
THIGH_OFFSET_Y = 0.0955  # + for left legs, - for right legs
THIGH_LENGTH = 0.213
CALF_LENGTH = 0.213
FOOT_OFFSET = (-0.002, 0.0, -0.213)  # foot sphere centre in the calf frame
FOOT_RADIUS = 0.022
IMU_POS = (-0.02557, 0.0, 0.04232)
TOTAL_MASS_FACTS = 15.206  # [kg], for tests only: controllers take mass from the model

# Timing.
PHYSICS_DT = 0.0002  # [s]
CONTROL_DT = 0.002  # [s]
STEPS_PER_TICK = 10
TICK_UNIT_S = 1e-4  # STATE_HEADER tick unit [s]
GRAVITY = 9.81  # [m/s²]

# Contact (seed paper Table II).
MU_DEFAULT = 0.8
F_MIN = 5.0  # [N]
F_MAX = 300.0  # [N]

#: Support diagonals, named by the supporting legs.
PAIRS: dict[str, tuple[str, str]] = {"lfrh": ("FL", "RR"), "rflh": ("FR", "RL")}

# Error-state layout e = [e_p, e_v, e_R, e_w] (12) and its Table I safety box.
E_P = slice(0, 3)
E_V = slice(3, 6)
E_R = slice(6, 9)
E_W = slice(9, 12)
N_E = 12
N_DU = 6  # two stance feet × 3 force components
SAFETY_BOX = np.array([0.3] * 3 + [4.0] * 3 + [1.0] * 3 + [5.0] * 3)


def leg_index(leg: str) -> int:
    """Interface index 0..3 of a leg name (FR, FL, RR, RL)."""
    try:
        return LEGS.index(leg)
    except ValueError:
        raise ValueError(f"leg: {leg!r} is not one of {', '.join(LEGS)}") from None
