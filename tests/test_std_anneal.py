import json

import numpy as np
import pytest
from stable_baselines3 import PPO

from cranebench.callbacks import RunProgress, StdAnnealCallback
from cranebench.training import TrainConfig, train
from tests.test_training import TINY


def _std(run):
    return PPO.load(run / "model.zip", device="cpu").policy.log_std.detach().exp().numpy()


def test_the_cap_falls_log_linearly_to_the_final_std_over_half_the_tail_then_holds():
    progress = RunProgress({"steps": 0, "episodes": 0, "lesson": 0, "n_lessons": 1, "plane_heights": [0.0],
                            "wall_time_s": 0.0, "anneal_std0": [0.2, 0.1, 0.03]})
    anneal = StdAnnealCallback(progress, start=1000, total=3000, final=0.05)
    np.testing.assert_allclose(np.exp(anneal.log_cap(1000)), [0.2, 0.1, 0.03])
    # Half way down the log-linear fall: the geometric mean of start and end.
    np.testing.assert_allclose(np.exp(anneal.log_cap(1500)), [np.sqrt(0.2 * 0.05), np.sqrt(0.1 * 0.05), 0.03])
    np.testing.assert_allclose(np.exp(anneal.log_cap(2000)), [0.05, 0.05, 0.03])  # a std below the final is kept
    np.testing.assert_allclose(np.exp(anneal.log_cap(3000)), [0.05, 0.05, 0.03])
    assert progress.state()["anneal_std0"] == [0.2, 0.1, 0.03]  # saved with the checkpoint


def test_a_run_ends_at_the_final_std_and_a_resume_before_the_start_may_turn_it_on(tmp_path):
    # 1024 steps in rollouts of 128; annealing from 256, at the final std from 640 on: the last
    # rollouts sample at 0.05 and one small update (Adam, lr <= 3e-4) moves it by under 0.2%.
    plain = train(TrainConfig(name="plain", steps=1024, **TINY), policies_dir=tmp_path)
    annealed = train(TrainConfig(name="anneal", steps=1024, std_anneal_from=0.25, std_final=0.05, **TINY),
                     policies_dir=tmp_path)
    assert np.all(np.abs(_std(plain) - 0.497) < 0.01)  # log_std_init -0.7, barely moved
    np.testing.assert_allclose(_std(annealed), 0.05, rtol=2e-3)
    assert json.loads((annealed / "checkpoint.json").read_text())["anneal_std0"] == pytest.approx([0.4966] * 6, abs=0.01)
    # A run stopped before the start is resumed with annealing on.
    train(TrainConfig(name="late", steps=384, **TINY), policies_dir=tmp_path)
    late = train(TrainConfig(name="late", steps=1024, std_anneal_from=0.5, std_final=0.05, **TINY),
                 policies_dir=tmp_path, resume=True)
    np.testing.assert_allclose(_std(late), 0.05, rtol=2e-3)
    assert json.loads((late / "config.json").read_text())["config"]["std_anneal_from"] == 0.5
    # Past the start a resume keeps the schedule it began: it may not change it.
    with pytest.raises(ValueError, match="cannot change std_final: the run, at 1,024 steps, is past"):
        train(TrainConfig(name="late", steps=2048, std_anneal_from=0.5, std_final=0.02, **TINY),
              policies_dir=tmp_path, resume=True)


def test_annealing_needs_the_plain_gaussian():
    with pytest.raises(ValueError, match="gSDE"):
        TrainConfig(std_anneal_from=0.5, use_sde=True).validate()
    with pytest.raises(ValueError, match="std_final must be a positive standard deviation"):
        TrainConfig(std_anneal_from=0.5, std_final=0.0).validate()
