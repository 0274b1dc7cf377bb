"""The worker-process vec envs (cranebench.vec_env) against SB3's in-process one."""

import numpy as np
import pytest

from cranebench.training import TrainConfig, make_vec_env


@pytest.mark.parametrize("kind", ["batched", "shared", "inline"])
def test_worker_vec_envs_match_dummy(kind):
    """The same seeds and actions give the same trajectories, episode ends included, in the
    worker-process vec envs and the in-process one."""
    from dataclasses import replace

    base = TrainConfig(n_envs=3)
    a = make_vec_env(replace(base, vec_env="dummy"), lesson=0)
    b = make_vec_env(replace(base, vec_env=kind, workers=2), lesson=0)
    np.testing.assert_array_equal(a.reset(), b.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for k in range(60):
        act = rng.uniform(-0.2, 0.2, (3, 6))
        act[:, 5] = -1.0  # lesson 0: close on the log below the grapple, then lift it
        if k >= 25:
            act[:, 1] = 0.6
        oa, ra, da, ia = a.step(act)
        ob, rb, db, ib = b.step(act)
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        for i in np.flatnonzero(da):
            ends += 1
            assert ib[i]["termination"] == ia[i]["termination"] and all(ib[i]["episode"][k] == ia[i]["episode"][k] for k in "rl")
            np.testing.assert_array_equal(ib[i]["terminal_observation"], ia[i]["terminal_observation"])
    assert ends >= 1
    b.env_method("set_lesson", 5, indices=[1, 2])  # "inline": env 2 steps in this process
    assert b.get_attr("lesson") == [0, 5, 5]
    a.close()
    b.close()

