import numpy as np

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
