"""The agent's interface: the observation frame's layout, the decision period, the terminations.

The env writes frames, perturbations corrupt them and controllers read them; each imports the
layout from here, so none of them needs the others' insides.
"""

from __future__ import annotations

import math

ACTION_REPEAT = 2  # the agent acts every other 20 ms time step (paper, sec. III-C)

# Layout of one observation frame (the env's class docstring describes each column).
FRAME_SIZE = 30
OBS_LOG_POS = slice(0, 3)
OBS_LOG_QUAT = slice(3, 7)
OBS_ACT_POS = slice(7, 13)
OBS_ACT_VEL = slice(13, 19)
OBS_ACT_FORCE = slice(19, 25)
OBS_TIP_TO_GOAL = slice(25, 28)
OBS_YAW_ERROR = slice(28, 30)
SENSED_COLUMNS = 25  # columns 0-24 are sensed (the paper's observation); the rest are derived
# A name for each column, for probes that address columns (e.g. `observation-offset`).
COLUMN_NAMES = ("log_x", "log_y", "log_z", "log_qw", "log_qx", "log_qy", "log_qz",
                *(f"q{i}" for i in range(1, 7)), *(f"dq{i}" for i in range(1, 7)), *(f"f{i}" for i in range(1, 7)),
                "tip_dx", "tip_dy", "tip_dz", "yaw_sin", "yaw_cos")

# The log's pose is observed in the vehicle frame: a perception system mounted on the machine
# moves with it, so a vehicle that sinks or rocks shifts the observed log.
OBSERVATION_FRAME = "vehicle"

TERMINATIONS = ("success", "timeout", "bunk_collision", "limit_force", "unstable")


def quat_yaw(q) -> float:
    """Yaw (rad) of the unit quaternion q = (w, x, y, z): its rotation about the z axis."""
    w, x, y, z = map(float, q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
