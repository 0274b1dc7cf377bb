"""The curriculum of the grasping task (paper, sec. III-D) as plain data.

An artificial plane carries the log. Lessons 0-3 keep it just beneath the grapple's start pose,
above the bunk stakes, and each later lesson lowers it by 0.1 m, until it merges with the ground
in the last lesson, which is the full task. Meanwhile the log area grows from a patch under the
grapple and moves out to the full task's area beside the vehicle (paper Fig. 1, red to blue) by
6% of the way per lesson, so it is clear of the bunk before the plane sinks below the stake
tops, and the grapple's reach at each height covers it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Log area of the full task, vehicle frame: beside the right-hand side of the vehicle, within reach.
TASK_AREA_M = (-2.5, 0.5, -5.2, -3.4)  # x_lo, x_hi, y_lo, y_hi (estimate; paper Fig. 1)
TASK_YAW_RAD = (-math.pi / 3, math.pi / 3)  # log yaw about the vehicle x axis (estimate)
EXPANDING_LESSONS = 4  # lessons 0-3 keep the start height (paper, sec. III-D)
AREA_STEP = 0.06  # fraction of the way from the start patch to the task area per lesson (estimate)
PLANE_STEP_M = 0.1  # plane drop between later lessons (paper, sec. III-D)
START_HALF_SIZE_M = 0.1  # half-size of the lesson-0 patch under the grapple (estimate)
START_YAW_HALF_RAD = math.radians(5.0)  # half-range of the lesson-0 yaw about the grapple's (estimate)


@dataclass(frozen=True)
class Lesson:
    index: int
    plane_height_m: float  # top of the artificial plane; 0 means the log lies on the ground
    area_m: tuple[float, float, float, float]  # x_lo, x_hi, y_lo, y_hi of the log's centre
    yaw_rad: tuple[float, float]
    plane_claw_collision: bool

    @property
    def on_ground(self) -> bool:
        return self.plane_height_m <= 0.0


def _lerp(a: float, b: float, s: float) -> float:
    return a + (b - a) * s


def build_lessons(start_xy: tuple[float, float], start_yaw: float,
                  start_plane_m: float, claw_plane_from: int = EXPANDING_LESSONS) -> tuple[Lesson, ...]:
    """All lessons for a grapple starting above `start_xy` with yaw `start_yaw`.

    `start_plane_m` is the plane height just beneath the start grapple. The last lesson is the
    full task: plane at ground level, full log area. The claws collide with the plane from
    lesson `claw_plane_from` on (the paper: once the plane starts to sink, lesson 4); before it
    they pass through it, and a grapple lowered past a log of lessons 1-3 reaches the bunk stakes
    beneath (`reports/training-ablation/`).
    """
    x0, y0 = start_xy
    patch = (x0 - START_HALF_SIZE_M, x0 + START_HALF_SIZE_M, y0 - START_HALF_SIZE_M, y0 + START_HALF_SIZE_M)
    yaw0 = (start_yaw - START_YAW_HALF_RAD, start_yaw + START_YAW_HALF_RAD)
    drops = math.ceil(start_plane_m / PLANE_STEP_M - 1e-9)
    lessons = []
    for k in range(EXPANDING_LESSONS + drops):
        s = min(1.0, k * AREA_STEP)
        area = tuple(_lerp(a, b, s) for a, b in zip(patch, TASK_AREA_M))
        yaw = tuple(_lerp(a, b, s) for a, b in zip(yaw0, TASK_YAW_RAD))
        drop = max(0, k - EXPANDING_LESSONS + 1)
        height = max(start_plane_m - drop * PLANE_STEP_M, 0.0)
        lessons.append(Lesson(k, round(height, 6), area, yaw, plane_claw_collision=k >= claw_plane_from))
    return tuple(lessons)
