"""The curriculum (cranebench.curriculum): the lessons of the task and the rule that advances them."""

from types import SimpleNamespace

import numpy as np
import pytest

from cranebench.callbacks import CurriculumCallback, RunProgress
from cranebench.curriculum import TASK_AREA_M, TASK_YAW_RAD
from cranebench.env import START_BELOW_GRASP_M, CraneGraspEnv
from cranebench.model import LOG_RADIUS_M
from cranebench.training import TrainConfig


def test_lessons():
    env = CraneGraspEnv(log_length_m=1.5)
    lessons = env.lessons
    first = lessons[0].plane_height_m
    assert all(l.plane_height_m == first for l in lessons[:4])
    sizes = [l.area_m[1] - l.area_m[0] for l in lessons[:4]]
    assert sizes == sorted(sizes) and sizes[0] < sizes[-1]
    drops = np.diff([l.plane_height_m for l in lessons[3:]])
    np.testing.assert_allclose(drops[:-1], -0.1, atol=1e-9)
    assert -0.1 - 1e-9 <= drops[-1] < 0
    assert lessons[-1].on_ground and not any(l.on_ground for l in lessons[:-1])
    assert not any(l.plane_claw_collision for l in lessons[:4])
    assert all(l.plane_claw_collision for l in lessons[4:])
    for k in (0, 10, len(lessons) - 1):
        env.set_lesson(k)
        _, info = env.reset(seed=0)
        z = env.data.body("log").xpos[2]
        assert z == pytest.approx(lessons[k].plane_height_m + 0.08, abs=0.01)
        assert info["lesson"] == k and info["plane_height_m"] == lessons[k].plane_height_m
    for bad in (-1, len(lessons), 2.5, "3", True):
        with pytest.raises(ValueError, match=r"lesson must be None or an integer in 0\.\."):
            env.set_lesson(bad)



def test_lesson_zero_lies_under_the_start_grapple_and_the_last_is_the_full_task():
    env = CraneGraspEnv(log_length_m=1.5)
    centre, g_yaw = env.physics.grapple_start()
    first, last = env.lessons[0], env.lessons[-1]
    # Lesson 0: a patch centred under the grasp centre, the log's centre just below it, yaws about the grapple's.
    x_lo, x_hi, y_lo, y_hi = first.area_m
    assert ((x_lo + x_hi) / 2, (y_lo + y_hi) / 2) == pytest.approx(tuple(centre[:2]), abs=1e-9)
    assert 0 < x_hi - x_lo <= 0.25 and 0 < y_hi - y_lo <= 0.25
    assert first.plane_height_m + LOG_RADIUS_M == pytest.approx(centre[2] - START_BELOW_GRASP_M, abs=0.006)
    assert first.plane_height_m > 0 and not first.on_ground
    assert sum(first.yaw_rad) / 2 == pytest.approx(g_yaw, abs=1e-9) and first.yaw_rad[0] < g_yaw < first.yaw_rad[1]
    # The last lesson is the task itself: the log on the ground anywhere in the task's area and yaw range.
    assert last.plane_height_m == 0.0 and last.on_ground
    assert last.area_m == pytest.approx(TASK_AREA_M) and last.yaw_rad == pytest.approx(TASK_YAW_RAD)
    env.set_lesson(None)
    assert env.current_lesson is last


def _block(cb, successes, n, lesson=0):
    """`n` finished episodes of `lesson`, the first `successes` of them successes, in one step."""
    cb.locals = {"dones": [True] * n, "infos": [{"lesson": lesson, "success": i < successes} for i in range(n)]}
    cb.num_timesteps = 1
    cb._on_step()


def _callback(lesson=0, n_lessons=42, window=20):
    config = TrainConfig()  # the rule as training runs it, over the paper's window of 20 by default
    progress = RunProgress({"steps": 0, "episodes": 0, "lesson": lesson, "n_lessons": n_lessons,
                            "plane_heights": [0.0] * n_lessons, "wall_time_s": 0.0})
    cb = CurriculumCallback(progress, advance_success=config.advance_success, window=window)
    calls = []
    envs = SimpleNamespace(env_method=lambda name, *args, **kw: calls.append((name, args)))
    cb.model = SimpleNamespace(get_env=lambda: envs)
    return cb, progress, calls


def test_the_lesson_advances_at_30_percent_of_20_episodes_and_not_below():
    """Paper, sec. III-D: 30% success over 20 episodes of the lesson advances it."""
    cb, progress, calls = _callback()
    _block(cb, successes=5, n=20)  # 25%: stays
    assert progress.lesson == 0 and not calls
    _block(cb, successes=19, n=19)  # a block not yet full decides nothing
    assert progress.lesson == 0
    _block(cb, successes=0, n=1)  # ... 19 of 20 once it is
    assert progress.lesson == 1 and calls == [("set_lesson", (1,))]
    _block(cb, successes=6, n=20, lesson=1)  # exactly 30%: advances
    assert progress.lesson == 2 and calls[-1] == ("set_lesson", (2,))


def test_the_default_gate_judges_blocks_of_100_episodes_of_the_current_lesson():
    """The default gate (`cranebench train`'s): 30% over consecutive blocks of 100 episodes of the
    current lesson; rehearsed episodes of an earlier lesson do not count."""
    config = TrainConfig()
    assert (config.advance_success, config.advance_window) == (0.3, 100)
    cb, progress, calls = _callback(lesson=5, window=config.advance_window)
    _block(cb, successes=100, n=100, lesson=2)  # rehearsals, all successes: nothing
    _block(cb, successes=29, n=100, lesson=5)  # 29%: stays
    assert progress.lesson == 5 and not calls
    _block(cb, successes=30, n=60, lesson=5)  # 30 of 60 so far of the next block: not yet judged
    assert progress.lesson == 5
    _block(cb, successes=0, n=40, lesson=5)  # the block is full at 30 of 100: advances
    assert progress.lesson == 6 and calls == [("set_lesson", (6,))]


def _start_distances(start_jitter: float, n: int = 40) -> np.ndarray:
    """Horizontal distance from the start grasp centre to the lesson-0 log, over n seeds."""
    from cranebench.rewards import GraspPotential

    env = GraspPotential(CraneGraspEnv(lesson=0, log_length_m=1.5, start_jitter=start_jitter), 0.0, 1.0)
    out = []
    for seed in range(n):
        env.reset(seed=seed)
        physics = env.unwrapped.physics
        out.append((float(np.hypot(*(physics.tip_pos[:2] - physics.log_pos[:2]))), float(physics.qpos[env.unwrapped._q6_qpos])))
    return np.array(out)


def test_a_wider_start_jitter_moves_the_lesson_zero_log_off_the_grapple_and_keeps_it_open():
    paper, wide = _start_distances(1.0), _start_distances(3.0)
    assert np.median(paper[:, 0]) < 0.2  # the paper's start: the log under the grapple
    assert np.median(wide[:, 0]) > 2 * np.median(paper[:, 0])  # q1 and q4 jitter 3x: the log off to a side
    assert np.all(np.abs(wide[:, 1] - paper[:, 1]) < 0.03)  # q6 keeps the paper's jitter: open
    with pytest.raises(ValueError, match="start_jitter"):
        CraneGraspEnv(start_jitter=-1.0)


def _lowest_claw_z(lesson: int, claw_plane_from: int = 4) -> tuple[float, float]:
    """Lowest claw tine centre while the boom lowers the open grapple for 4 s, and the plane's top."""
    env = CraneGraspEnv(lesson=lesson, log_length_m=1.5, claw_plane_from=claw_plane_from)
    env.reset(seed=0)
    m, d = env.model, env.physics.data
    claws = [g for g in range(m.ngeom) if (m.geom(g).name or "").startswith("claw")]
    lowest = np.inf
    for _ in range(100):
        action = np.zeros(6)
        action[1], action[5] = -1.0, 1.0  # lower the main boom, keep the grapple open
        *_, terminated, truncated, _ = env.step(action)
        lowest = min(lowest, min(float(d.geom_xpos[g][2]) for g in claws))
        if terminated or truncated:
            break
    return lowest, env.current_lesson.plane_height_m


def test_the_claws_rest_on_the_plane_from_their_lesson_on_and_pass_through_it_before():
    through, plane = _lowest_claw_z(lesson=0)  # lessons 0-3 (the paper's): the claws pass the plane
    assert through < plane - 1.0
    for lesson, first in ((4, 4), (0, 0)):  # from lesson 4 by default, from lesson 0 with claw_plane_from=0
        lowest, plane = _lowest_claw_z(lesson, first)
        assert plane - 0.1 < lowest < plane + 0.5  # the tines stop on the plane's top
