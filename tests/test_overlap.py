"""`--set overlap=true`: the next rollout is collected while the update trains, acting with the
weights from before that update; the run logs, checkpoints and resumes as a synchronous one."""

import csv
import json

import pytest
import torch

from cranebench.overlap import OverlapPPO
from cranebench.training import TrainConfig, train

TINY = dict(n_envs=2, n_steps=64, batch_size=64, n_epochs=1, vec_env="dummy", net_arch=(32, 32), eval_episodes=0,
            checkpoint_every=256, start_lesson=41, overlap=True)


def _digest(module) -> float:
    return float(sum(p.detach().double().sum() for p in module.parameters()))


def test_each_rollout_acts_with_the_weights_from_before_the_last_update(tmp_path, monkeypatch):
    events = []
    collect, update = OverlapPPO._collect, OverlapPPO.train

    def spy_collect(self, buffer, steps):
        events.append(("collect", _digest(self._behaviour), self.num_timesteps))
        collect(self, buffer, steps)

    def spy_train(self):
        events.append(("train", _digest(self.policy), self.num_timesteps))
        update(self)
        events.append(("trained", _digest(self.policy), None))

    monkeypatch.setattr(OverlapPPO, "_collect", spy_collect)
    monkeypatch.setattr(OverlapPPO, "train", spy_train)
    train(TrainConfig(name="o", steps=4 * 128, **TINY), policies_dir=tmp_path)
    collects = [e for e in events if e[0] == "collect"]
    trains = [e for e in events if e[0] == "train"]
    trained = [e for e in events if e[0] == "trained"]
    assert len(collects) == len(trains) == 4  # as many rollouts and updates as a synchronous run
    assert collects[0][1] == collects[1][1] == trains[0][1]  # rollouts 1 and 2: the initial weights
    for k in range(1, 4):  # rollout k+1 acts with the weights that train on rollout k
        assert collects[k][1] == trains[k - 1][1]
        assert trains[k][1] == trained[k - 1][1] != trains[k - 1][1]


def test_an_overlapped_run_logs_checkpoints_and_resumes(tmp_path):
    run = train(TrainConfig(name="o", steps=512, **TINY), policies_dir=tmp_path)
    with open(run / "train_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in rows] == [128, 256, 384, 512]  # a row per rollout, in order
    state = json.loads((run / "checkpoint.json").read_text())
    assert state["steps"] == 512
    saved = OverlapPPO.load(run / "model.zip")
    assert saved.num_timesteps == 512 and isinstance(saved._behaviour, type(saved.policy))
    before = {k: v.clone() for k, v in saved.policy.state_dict().items()}
    run = train(TrainConfig(name="o", steps=768, **TINY), policies_dir=tmp_path, resume=True)
    assert json.loads((run / "checkpoint.json").read_text())["steps"] == 768
    after = OverlapPPO.load(run / "model.zip").policy.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_overlap_needs_one_update_thread():
    with pytest.raises(ValueError, match="update_threads must be 1, got 2"):
        TrainConfig(overlap=True, update_threads=2).validate()
