"""Domain randomization for training: ranges parsed as the sensitivity command's, drawn per
episode, seeded, and in force in the episode's physics and observation."""

import numpy as np
import pytest

from cranebench.gym_env import CraneGraspGymEnv
from cranebench.observation import OBS_LOG_POS
from cranebench.perturbations import PerturbationError
from cranebench.randomization import DomainRandomization, parse_randomize
from cranebench.training import TrainConfig


def test_both_syntaxes_give_the_same_ranges():
    a = parse_randomize(["position-noise:radius_m=0:0.16"])
    b = parse_randomize(["position-noise.radius_m=0:0.16"])
    assert a == b and a[0].low == 0.0 and a[0].high == 0.16
    two = parse_randomize(["slope:grade=0:0.2,heading_deg=-10:10"])
    assert [p.name for p in two] == ["slope.grade", "slope.heading_deg"]


@pytest.mark.parametrize("text, words", [
    ("dynamic-vehicle.soil_stiffness_N_m=3e5:7e5", "recompiles the model"),
    ("slope:grade=0:5", "leaves the valid range"),
    ("slope:nope=0:1", "no parameter"),
    ("slope:grade=0.2", "LO:HI"),
])
def test_a_bad_range_is_one_line_naming_the_flag(text, words):
    with pytest.raises(PerturbationError, match=words) as info:
        parse_randomize([text])
    assert "\n" not in str(info.value) and "--randomize" in str(info.value)
    with pytest.raises(ValueError):
        TrainConfig(randomize=(text,)).validate()


def _log_offsets(env, episodes):
    """(drawn radius, observed minus true log position) at the first observation of each episode."""
    out = []
    for i in range(episodes):
        obs, info = env.reset(seed=7 if i == 0 else None)
        frame = obs.reshape(env.unwrapped.n_stack, -1)[-1]
        true = env.unwrapped.physics.data.xpos[env.unwrapped.physics.log_body]
        out.append((info["randomized"]["position-noise.radius_m"], frame[OBS_LOG_POS] - true))
    return out


def test_each_episode_draws_its_own_values_in_range_and_they_are_in_force():
    env = DomainRandomization(CraneGraspGymEnv(), parse_randomize(["position-noise:radius_m=0.05:0.2",
                                                                   "mass:scale=1:1.1"]))
    rows = _log_offsets(env, 6)
    radii = [r for r, _ in rows]
    assert all(0.05 <= r <= 0.2 for r in radii) and len(set(radii)) == 6
    for radius, offset in rows:  # the observed log lies on the sphere of the drawn radius
        assert np.linalg.norm(offset) == pytest.approx(radius, abs=2e-3)
    scale = env.unwrapped.perturbation_values
    assert 1.0 <= env.unwrapped.perturbations[-1].scale <= 1.1 and isinstance(scale, dict)


def test_the_same_seed_draws_the_same_sequence():
    ranges = parse_randomize(["position-noise:radius_m=0:0.16"])
    a = [r for r, _ in _log_offsets(DomainRandomization(CraneGraspGymEnv(), ranges), 4)]
    b = [r for r, _ in _log_offsets(DomainRandomization(CraneGraspGymEnv(), ranges), 4)]
    assert a == b
