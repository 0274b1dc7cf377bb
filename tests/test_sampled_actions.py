import json

import numpy as np
import pytest

from cranebench.env import CraneGraspEnv
from cranebench.evaluation import evaluate
from cranebench.policies import BatchActor, PolicyError, resolve


def _obs(actor, n):
    """`n` observations along an episode of `actor`, one every 10 steps."""
    env = CraneGraspEnv(log_length_m=3.0)
    obs, out = env.reset(seed=3)[0], []
    for t in range(10 * n):
        if t % 10 == 0:
            out.append(obs)
        obs = env.step(actor.act([0], obs[None])[0])[0]
    return np.stack(out)


def test_sampled_actions_are_the_mean_plus_the_policys_own_noise_seeded_by_the_episode():
    mean, sampled = BatchActor(resolve("T-seed1")), BatchActor(resolve("T-seed1+sampled"))
    std = np.exp(mean.model.policy.log_std.detach().numpy())
    obs = _obs(mean, 6)
    slots = list(range(6))
    m = mean.act(slots, obs)
    draws = []
    for k in range(600):
        for slot in slots:
            sampled.reset(slot, 1000 * slot + k)
        draws.append(sampled.act(slots, obs))
    dev = np.abs(np.stack(draws) - m)  # (draw, slot, dim)
    # The median absolute deviation of a normal is 0.6745 std; the clip at +-1 lies beyond it here.
    inside = np.abs(m) < 0.5
    ratio = np.median(dev, axis=0)[inside] / (0.6745 * np.broadcast_to(std, m.shape)[inside])
    assert inside.sum() >= 10 and np.all(np.abs(ratio - 1) < 0.2)
    assert np.all(np.stack(draws) <= 1) and np.all(np.stack(draws) >= -1)
    # An episode's draws follow its seed alone: not its slot, nor who shares its batch.
    sampled.reset(0, 7)
    sampled.reset(1, 8)
    both = [sampled.act([0, 1], obs[:2]) for _ in range(3)]
    sampled.reset(3, 7)
    alone = [sampled.act([3], obs[:1]) for _ in range(3)]
    np.testing.assert_array_equal(np.stack([b[0] for b in both]), np.stack([a[0] for a in alone]))
    assert not np.array_equal(both[0][0], both[1][0])  # a fresh draw at every step


def test_sampled_evaluations_are_stored_apart_and_repeat_exactly(tmp_path):
    first = evaluate("T-seed1+sampled", episodes=3, results_dir=tmp_path / "a")
    again = evaluate("T-seed1+sampled", episodes=3, results_dir=tmp_path / "b")
    columns = ["episode", "success", "cycle_time_s", "energy_q1_q4_J", "end_q1"]
    assert first[columns].equals(again[columns])
    manifest = json.loads((tmp_path / "a" / "T-seed1+sampled" / "nominal" / "seed0" / "manifest.json").read_text())
    assert manifest["policy_actions"] == "sampled" and manifest["policy_name"] == "T-seed1+sampled"
    mean = evaluate("T-seed1", episodes=3, results_dir=tmp_path / "a")
    assert not np.allclose(mean["energy_q1_q4_J"], first["energy_q1_q4_J"])


@pytest.mark.parametrize("spec, message", [("scripted+sampled", "is a scripted controller"),
                                           ("T-seed1+sampled+sampled", "is already sampled")])
def test_only_a_trained_policy_samples(spec, message):
    with pytest.raises(PolicyError, match=message):
        resolve(spec)


def test_the_report_counts_a_sampled_policy_as_its_own_recipe_trained_as_its_weights_were():
    from cranebench.report import recipe_of, trained_name

    assert recipe_of("T-seed2+sampled") == ("T+sampled", 2) and recipe_of("T-seed2") == ("T", 2)
    assert trained_name("T-seed2+sampled") == "T-seed2" and trained_name("A-seed1") == "A-seed1"
