"""Resolving a POLICY argument (cranebench.policies.resolve) and acting on a batch (BatchActor)."""

import numpy as np
import pytest

import cranebench.policies
from cranebench.env import CraneGraspEnv
from cranebench.observation import FRAME_SIZE
from cranebench.policies import BatchActor, PolicyError, resolve
from cranebench.training import TrainConfig, train

CUE = "cranebench.probe:LogHeightCue"
TINY = dict(n_envs=2, n_steps=64, batch_size=64, n_epochs=1, vec_env="dummy", net_arch=(32, 32), eval_episodes=0,
            checkpoint_every=128)


def test_a_controller_by_module_name():
    ref = resolve(CUE)
    assert (ref.kind, ref.name, ref.target, len(ref.sha256)) == ("controller", "cranebench.probe.LogHeightCue", CUE, 64)
    with pytest.raises(PolicyError, match="cannot import"):
        resolve("cranebench.nowhere:Thing")
    with pytest.raises(PolicyError, match="has no controller 'Thing'"):
        resolve("cranebench.probe:Thing")



def test_saved_policy_loads_and_acts_deterministically(tmp_path):
    run = train(TrainConfig(name="d", steps=128, **TINY), policies_dir=tmp_path)
    ref = resolve(str(run))
    assert ref.kind == "sb3" and len(ref.sha256) == 64 and ref.n_stack == 8
    actor = BatchActor(ref)
    env = CraneGraspEnv()
    obs = np.stack([env.reset(seed=s)[0] for s in range(3)])
    a, b = actor.act([0, 1, 2], obs), actor.act([0, 1, 2], obs)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (3, 6) and np.all(np.abs(a) <= 1.0)



def _policy_folder(path, weights=b"weights", stats=b"statistics"):
    """A policy folder as resolve() sees it: model.zip a zip archive, vecnormalize.pkl beside it."""
    import zipfile

    path.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path / "model.zip", "w") as z:
        z.writestr("policy.pth", weights)
    (path / "vecnormalize.pkl").write_bytes(stats)
    return path


def test_an_unknown_policy_is_one_line_naming_the_valid_ones(tmp_path, monkeypatch):
    monkeypatch.setattr(cranebench.policies, "POLICIES_DIR", tmp_path / "mine")
    monkeypatch.setattr(cranebench.policies, "PACKAGE_POLICIES_DIR", tmp_path / "shipped")
    _policy_folder(tmp_path / "mine" / "Zed")
    _policy_folder(tmp_path / "shipped" / "A-seed1")
    (tmp_path / "shipped" / "notes").mkdir()  # no model.zip: not a policy
    with pytest.raises(PolicyError) as err:
        resolve("nope")
    message = str(err.value)
    assert "\n" not in message
    assert message == "unknown policy 'nope'; valid: scripted, random, A-seed1, Zed, or a path to a saved SB3 policy"
    assert resolve("Zed").model_path == tmp_path / "mine" / "Zed" / "model.zip"  # a name found is no error


def test_a_runs_best_checkpoint_is_named_after_its_run_and_takes_its_config(tmp_path):
    """Two runs' best/ folders resolve to two names (so one results store keeps both), each with
    the n_stack of its run's config.json; a folder merely called best, outside a run, keeps its name."""
    import json
    import zipfile

    def folder(path, n_stack=None):
        path.mkdir(parents=True)
        zipfile.ZipFile(path / "model.zip", "w").close()
        (path / "vecnormalize.pkl").write_bytes(b"stats")
        if n_stack is not None:
            (path / "config.json").write_text(json.dumps({"config": {"n_stack": n_stack}}))

    for run, n_stack in (("ARTD-seed1", 4), ("ARTD-seed2", 6)):
        (tmp_path / run).mkdir()
        (tmp_path / run / "config.json").write_text(json.dumps({"config": {"n_stack": n_stack}}))
        folder(tmp_path / run / "best")
        ref = resolve(str(tmp_path / run / "best"))
        assert (ref.name, ref.n_stack) == (f"{run}-best", n_stack)
    folder(tmp_path / "loose" / "best")
    loose = resolve(str(tmp_path / "loose" / "best"))
    assert (loose.name, loose.n_stack) == ("best", 8)


def test_the_hash_follows_the_weights_and_the_statistics(tmp_path):
    first = resolve(str(_policy_folder(tmp_path / "p"))).sha256
    assert len(first) == 64 and resolve(str(tmp_path / "p")).sha256 == first  # the same files, the same hash
    _policy_folder(tmp_path / "p", weights=b"weightz")
    changed = resolve(str(tmp_path / "p")).sha256
    assert changed != first
    _policy_folder(tmp_path / "p", weights=b"weightz", stats=b"statistics2")
    assert resolve(str(tmp_path / "p")).sha256 not in (first, changed)
    # The hash is of the contents, not of the folder's name or place.
    assert resolve(str(_policy_folder(tmp_path / "q" / "other"))).sha256 == first


def test_a_random_slot_acts_by_its_episode_seed():
    """The random policy's actions follow the episode's seed, not the slot or what ran before."""
    actor = BatchActor(resolve("random"))
    obs = np.zeros((3, 8 * FRAME_SIZE))
    actor.reset(0, episode_seed=5)
    actor.reset(1, episode_seed=5)
    actor.reset(2, episode_seed=6)
    first = np.stack([actor.act([0, 1, 2], obs) for _ in range(4)])
    np.testing.assert_array_equal(first[:, 0], first[:, 1])
    assert not np.array_equal(first[:, 0], first[:, 2])
    assert np.all(np.abs(first) <= 1.0)
    actor.reset(2, episode_seed=5)  # a slot reused for episode 5 replays episode 5's actions
    np.testing.assert_array_equal(np.stack([actor.act([2], obs[:1])[0] for _ in range(4)]), first[:, 0])
