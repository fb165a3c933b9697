"""The Panda's joint order and Franka's published per-joint limits (the one definition).

Position and velocity limits are read from the URDF by :mod:`deepmp_edge.core.robot`; acceleration and
jerk limits are not in the URDF and come from Franka's datasheet (docs/facts.md section 5).
"""

from __future__ import annotations

import numpy as np

#: Arm joints in the order used by weights, trajectories, limits and plans everywhere.
JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
N_JOINTS: int = len(JOINT_NAMES)

#: Franka Emika Panda datasheet, rad/s^2 and rad/s^3, in :data:`JOINT_NAMES` order.
ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
JERK_LIMITS = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])

#: Franka's controller runs at 1 kHz; every executable plan is sampled at this rate.
CONTROL_RATE_HZ: float = 1000.0
