import numpy as np
import pytest

from cranebench.controllers import RandomController, ScriptedController
from cranebench.env import CraneGraspEnv


def _run(env, ctrl, seed):
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(ctrl.predict(obs))
        done = term or trunc
    return info


def test_scripted_controller_grasps_the_full_task():
    env = CraneGraspEnv()
    ctrl = ScriptedController(env.model)
    infos = [_run(env, ctrl, seed) for seed in range(100, 112)]
    successes = [i for i in infos if i["success"]]
    assert len(successes) >= 11
    times = [i["cycle_time_s"] for i in successes]
    assert 4.0 < np.mean(times) < 20.0
    # The grasp lifted a real 50 kg log: the q1-q4 work is at least the lift of the log's centre.
    assert min(i["energy_q1_q4_J"] for i in successes) > 1000.0


def test_random_controller_is_seeded():
    a, b = RandomController(seed=5), RandomController(seed=5)
    obs = np.zeros(200)
    np.testing.assert_array_equal(a.predict(obs), b.predict(obs))
    assert np.all(np.abs(a.predict(obs)) <= 1.0)


def test_fast_profile_grasps_as_often_in_shorter_cycles():
    # The demonstrator of the shipped policies: the same success on the same seeds, and cycles
    # at least a second shorter, because it lowers the boom while slewing and does not settle.
    env = CraneGraspEnv()
    ref = [_run(env, ScriptedController(env.model), seed) for seed in range(200, 208)]
    fast = [_run(env, ScriptedController(env.model, "fast"), seed) for seed in range(200, 208)]
    assert sum(i["success"] for i in fast) >= sum(i["success"] for i in ref) - 1 >= 6
    t_ref = np.mean([i["cycle_time_s"] for i in ref if i["success"]])
    t_fast = np.mean([i["cycle_time_s"] for i in fast if i["success"]])
    assert t_fast < t_ref - 1.0


def test_unknown_profile_is_one_clear_error():
    with pytest.raises(ValueError, match="unknown scripted profile 'quick'; valid: reference, fast"):
        ScriptedController(profile="quick")


def test_eco_profile_spends_a_third_of_the_work_of_fast():
    # The energy policies' demonstrator caps slewing at 30% of q1's speed limit (slewing's work is
    # mostly the crane's kinetic energy, which grows with the square of the speed) and slews at the
    # start height until the grapple clears the bunk (the boom's lift is work that lowering it
    # afterwards does not return).
    env = CraneGraspEnv()
    fast = [_run(env, ScriptedController(env.model, "fast"), seed) for seed in range(300, 306)]
    eco = [_run(env, ScriptedController(env.model, "eco"), seed) for seed in range(300, 306)]
    assert all(i["success"] for i in eco)
    q1 = lambda infos: np.mean([i["energy_J"][0] for i in infos])  # noqa: E731
    q2 = lambda infos: np.mean([i["energy_J"][1] for i in infos])  # noqa: E731
    assert q1(eco) < 0.5 * q1(fast)
    assert q2(eco) < 0.5 * q2(fast)
    assert np.mean([i["energy_q1_q4_J"] for i in eco]) < 0.35 * np.mean([i["energy_q1_q4_J"] for i in fast])
