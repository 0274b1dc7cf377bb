"""One episode loop (`run_episode`) and one seeding scheme (`cranebench.seeding`)."""

import io
import json
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from cranebench.episodes import run_episode
from cranebench.seeding import derive_seed, episode_seed, stream_rng

GOLDEN = Path(__file__).parent / "golden" / "scripted_nominal_v1.jsonl"


class _Env:
    """Three steps, then terminated; logs what it is asked."""

    def __init__(self, log):
        self.log, self.t = log, 0

    def reset(self, seed=None, options=None):
        self.log.append(("env.reset", seed))
        self.t = 0
        return np.array([0.0]), {}

    def step(self, action):
        self.log.append(("env.step", float(action)))
        self.t += 1
        return np.array([float(self.t)]), 0.0, self.t == 3, False, {"t": self.t}


class _Actor:
    def __init__(self, log):
        self.log = log

    def reset(self, seed):
        self.log.append(("actor.reset", seed))

    def act(self, obs):
        self.log.append(("actor.act", float(obs[0])))
        return 10 * obs[0]


def test_run_episode_resets_env_then_actor_and_acts_once_per_step():
    log = []
    info = run_episode(_Env(log), _Actor(log), 7)
    assert info == {"t": 3}
    assert log == [("env.reset", 7), ("actor.reset", 7),
                   ("actor.act", 0.0), ("env.step", 0.0), ("actor.act", 1.0), ("env.step", 10.0),
                   ("actor.act", 2.0), ("env.step", 20.0)]


def test_streams_of_one_base_seed_are_apart():
    seeds = {episode_seed(0, i) for i in range(100)} | {derive_seed(0, i, 0xDE70) for i in range(100)}
    assert len(seeds) == 200
    assert stream_rng(1, 2).random() == stream_rng(1, 2).random() != stream_rng(1, 3).random()


def test_demo_runs_the_episodes_that_eval_scripted_runs(tmp_path):
    """`cranebench demo --seed 0` and `cranebench eval scripted --seed 0` seed episode i alike, and
    so, on one machine, give the same episodes to the last bit."""
    from cranebench.demo import run_demo
    from cranebench.evaluation import EvalConfig, run_evaluation

    golden = [json.loads(line) for line in GOLDEN.read_text().splitlines()][:2]
    assert [g["seed"] for g in golden] == [episode_seed(0, i) for i in range(2)]
    records = run_evaluation(EvalConfig(policy="scripted", episodes=2, workers=1, results_dir=str(tmp_path)))
    assert records["seed"].tolist() == [g["seed"] for g in golden]
    result = run_demo(2, 0, Console(file=io.StringIO()))
    ok = records[records["success"]]
    assert len(ok) == 2 and result["success_rate"] == 1.0
    assert result["cycle_time_s"] == pytest.approx(ok["cycle_time_s"].mean(), rel=1e-12)
    assert result["energy_J"] == pytest.approx(ok["energy_q1_q4_J"].mean(), rel=1e-12)
