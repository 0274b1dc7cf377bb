import csv
import json
import pickle

import numpy as np
import pytest
import torch
from stable_baselines3.common.running_mean_std import RunningMeanStd

from cranebench.averaging import WeightAverage, from_raw, to_raw
from cranebench.training import TrainConfig, train
from tests.test_training import TINY


def _stats(rng, n):
    stats = RunningMeanStd(shape=(n,))
    stats.mean, stats.var = rng.normal(size=n), rng.uniform(0.1, 4.0, size=n)
    return stats


def _state(rng, n_in=5, n_out=3):
    net = {"mlp_extractor.policy_net.0.weight": rng.normal(size=(n_out, n_in)),
           "mlp_extractor.policy_net.0.bias": rng.normal(size=n_out),
           "mlp_extractor.policy_net.2.weight": rng.normal(size=(n_out, n_out)),
           "log_std": rng.normal(size=2)}
    return {k: torch.from_numpy(v) for k, v in net.items()}


def _first_layer(state, stats, x, eps=1e-8):
    w, b = state["mlp_extractor.policy_net.0.weight"].numpy(), state["mlp_extractor.policy_net.0.bias"].numpy()
    return w @ ((x - stats.mean) / np.sqrt(stats.var + eps)) + b


def test_the_average_acts_on_the_raw_observation_as_the_mean_of_its_snapshots():
    rng = np.random.default_rng(0)
    snapshots = [(_state(rng), _stats(rng, 5)) for _ in range(3)]
    average = WeightAverage(start_step=100)
    assert not average.add(snapshots[0][0], snapshots[0][1], 1e-8, step=99, update=1)  # before its start
    for i, (state, stats) in enumerate(snapshots):
        assert average.add(state, stats, 1e-8, step=100 + i, update=2 + i)
    assert not average.add(*snapshots[2], 1e-8, step=200, update=4)  # the same update once
    now = _stats(rng, 5)
    mean = average.state_for(now, 1e-8, like=snapshots[0][0])
    x = rng.normal(size=5) * 3
    # The first layer is affine: the average's, under today's statistics, is the mean of each
    # snapshot's under its own statistics.
    expected = np.mean([_first_layer(s, st, x) for s, st in snapshots], axis=0)
    np.testing.assert_allclose(_first_layer(mean, now, x), expected, rtol=1e-10, atol=1e-10)
    # Every other parameter is the plain mean.
    for key in ("mlp_extractor.policy_net.2.weight", "log_std"):
        np.testing.assert_allclose(mean[key].numpy(), np.mean([s[key].numpy() for s, _ in snapshots], axis=0))
    assert average.count == 3 and (average.first_step, average.last_step) == (100, 102)
    # to_raw and from_raw undo each other.
    back = from_raw(to_raw(snapshots[1][0], snapshots[1][1], 1e-8), snapshots[1][1], 1e-8)
    for k, v in snapshots[1][0].items():
        np.testing.assert_allclose(back[k].numpy(), v.numpy(), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="no weights averaged yet"):
        WeightAverage(0).state_for(now, 1e-8, like=snapshots[0][0])


def _policy_state(run):
    from stable_baselines3 import PPO

    return PPO.load(run / "model.zip", device="cpu").policy.state_dict()


def test_averaging_changes_no_update_and_ships_the_mean_of_the_tail(tmp_path):
    tiny = {**TINY, "eval_episodes": 1}
    plain = train(TrainConfig(name="plain", steps=512, **tiny), policies_dir=tmp_path)
    averaged = train(TrainConfig(name="avg", steps=512, average_from=0.5, **tiny), policies_dir=tmp_path)
    own, other = _policy_state(plain), _policy_state(averaged)
    assert all(torch.equal(own[k], other[k]) for k in own)  # the run trained as without averaging
    assert not (plain / "average").exists()
    state = json.loads((averaged / "average" / "checkpoint.json").read_text())
    # 128-step rollouts: the weights after the updates at 256, 384 and 512 steps (from half of 512).
    assert state["averaged"] == {"updates": 3, "from_step": 256, "first_step": 256, "last_step": 512}
    # Each checkpoint (every 128 steps) with weights averaged so far evaluates them as eval_log.csv does its own.
    with open(averaged / "average_eval_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in rows] == [384, 512] and all(r["episodes"] == "1" for r in rows)
    mean = _policy_state(averaged / "average")
    assert not all(torch.equal(mean[k], other[k]) for k in own)
    with open(averaged / "average" / "vecnormalize.pkl", "rb") as f, open(averaged / "vecnormalize.pkl", "rb") as g:
        assert np.array_equal(pickle.load(f).obs_rms.mean, pickle.load(g).obs_rms.mean)


def test_a_resume_keeps_the_average_and_adds_each_update_once(tmp_path):
    run = train(TrainConfig(name="r", steps=384, average_from=2 / 3, **TINY), policies_dir=tmp_path)
    first = json.loads((run / "average" / "checkpoint.json").read_text())["averaged"]
    assert first == {"updates": 2, "from_step": 256, "first_step": 256, "last_step": 384}
    # The resumed run's 2/3 of 512 would start at 342; the average goes on from where it was begun.
    train(TrainConfig(name="r", steps=512, average_from=2 / 3, **TINY), policies_dir=tmp_path, resume=True)
    again = json.loads((run / "average" / "checkpoint.json").read_text())["averaged"]
    assert again == {"updates": 3, "from_step": 256, "first_step": 256, "last_step": 512}


def test_average_from_is_a_fraction():
    with pytest.raises(ValueError, match=r"average_from must be a fraction of the run's steps in \[0, 1\]"):
        TrainConfig(average_from=1.5).validate()
