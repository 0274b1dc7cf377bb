"""The Gymnasium face: perturbations by spec at make, switched per episode at reset, reported in info."""

import math

import gymnasium as gym
import numpy as np
import pytest

import cranebench
from cranebench.env import CraneGraspEnv
from cranebench.perturbations import PACKAGE_PRESETS_DIR, Mass, PerturbationError, load_preset, parse_spec

G = 9.81


def _gravity(env) -> np.ndarray:
    return np.array(env.unwrapped.model.opt.gravity)


def _rollout(env, seed, options=None, steps=5) -> np.ndarray:
    obs, _ = env.reset(seed=seed, options=options)
    frames = [obs]
    for _ in range(steps):
        frames.append(env.step(np.full(6, 0.3, np.float32))[0])
    return np.stack(frames)


def test_make_with_a_spec_tilts_gravity_and_reports_it():
    env = gym.make(cranebench.ENV_ID, perturbations=["slope:grade=0.1"])
    _, info = env.reset(seed=0)
    theta = math.atan(0.1)
    # Nose uphill: gravity gains a component toward the vehicle's rear (-x) of g sin(theta).
    np.testing.assert_allclose(_gravity(env), [-G * math.sin(theta), 0.0, -G * math.cos(theta)], atol=1e-9)
    assert info["perturbations"] == ("slope:grade=0.1,heading_deg=0.0",)
    assert tuple(p for s in info["perturbations"] for p in parse_spec(s)) == env.unwrapped.perturbations
    assert info["perturbation_values"] == {}
    # Perturbation objects work too, and a spec that stands for several is spread out.
    env = gym.make(cranebench.ENV_ID, perturbations=[Mass(scale=1.1), "position-noise-1r"])
    _, info = env.reset(seed=0)
    assert info["perturbations"] == ("mass:scale=1.1", "position-noise:radius_m=0.08,per_step=False")
    assert set(info["perturbation_values"]) == {"noise_dx_m", "noise_dy_m", "noise_dz_m"}
    assert math.isclose(math.hypot(*info["perturbation_values"].values()), 0.08)


def test_reset_options_switch_per_episode_and_back_as_a_new_env_would():
    env = gym.make(cranebench.ENV_ID)
    nominal = _rollout(CraneGraspEnv(), seed=3)
    sloped = _rollout(CraneGraspEnv(perturbations=parse_spec("slope:grade=0.2")), seed=3)
    assert not np.allclose(nominal, sloped)

    np.testing.assert_array_equal(_rollout(env, 3, {"perturbations": ["slope:grade=0.2"]}), sloped)
    assert _gravity(env)[0] == pytest.approx(-G * math.sin(math.atan(0.2)))
    np.testing.assert_array_equal(_rollout(env, 3), sloped)  # no option: the slope stays
    _, info = env.reset(seed=3, options={"perturbations": []})
    assert info["perturbations"] == () and _gravity(env).tolist() == [0.0, 0.0, -G]
    np.testing.assert_array_equal(_rollout(env, 3), nominal)

    # A perturbation that edits the MuJoCo spec recompiles the physics, there and back.
    _, info = env.reset(seed=3, options={"perturbations": ["dynamic-vehicle", "slope:grade=0.2"]})
    assert env.unwrapped.physics.vehicle_free and info["perturbation_values"]["vehicle_sink_m"] > 0.01
    assert info["perturbations"][0].startswith("dynamic-vehicle:")
    np.testing.assert_array_equal(_rollout(env, 3, {"perturbations": []}), nominal)
    assert not env.unwrapped.physics.vehicle_free


def test_registered_variants_are_the_package_presets(tmp_path, monkeypatch):
    # A working-directory preset of the same name shadows the package's for specs, not for variants.
    (tmp_path / "perturbations").mkdir()
    (tmp_path / "perturbations" / "slope.toml").write_text('[[perturbation]]\nkind = "slope"\ngrade = 0.5\n')
    monkeypatch.chdir(tmp_path)
    assert gym.make(cranebench.ENV_ID, perturbations=["slope"]).unwrapped.perturbations[0].grade == 0.5
    for suffix, preset in cranebench.PRESET_VARIANTS.items():
        env = gym.make(cranebench.variant_id(suffix))
        want = load_preset(PACKAGE_PRESETS_DIR / f"{preset}.toml").perturbations
        assert env.unwrapped.perturbations == want, suffix
        _, info = env.reset(seed=0)
        assert info["perturbations"] == tuple(p.spec_string() for p in want)
    assert {cranebench.variant_id(s) for s in ("Slope", "DynamicVehicle", "PositionNoise1r", "PositionNoise2r",
                                               "OrientationNoise", "Mass")} <= set(gym.registry)


def test_bad_specs_raise_the_registry_error_and_change_nothing():
    with pytest.raises(PerturbationError, match="slope grade must be in"):
        gym.make(cranebench.ENV_ID, perturbations=["slope:grade=2"])
    with pytest.raises(PerturbationError, match="unknown perturbation 'nope'"):
        gym.make(cranebench.ENV_ID, perturbations=["nope"])
    env = gym.make(cranebench.ENV_ID, perturbations=["mass"])
    with pytest.raises(PerturbationError, match="has no parameter"):
        env.reset(seed=0, options={"perturbations": ["slope:steepness=1"]})
    with pytest.raises(PerturbationError, match="a perturbation is a spec"):
        env.reset(seed=0, options={"perturbations": [0.1]})
    _, info = env.reset(seed=0)
    assert info["perturbations"] == ("mass:scale=1.05",)
