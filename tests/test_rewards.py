"""Training-only reward terms: the grasp potential marks contact and lift and cannot be farmed."""

import gymnasium as gym
import numpy as np
import pytest

from cranebench.controllers import ScriptedController
from cranebench.env import CraneGraspEnv
from cranebench.rewards import GraspPotential

WEIGHT = 20.0


def _scripted_episode(gamma: float, seed: int = 0):
    env = GraspPotential(CraneGraspEnv(), WEIGHT, gamma)
    controller = ScriptedController(env.unwrapped.model)
    obs, _ = env.reset(seed=seed)
    controller.reset()
    phi0 = env.potential()
    phis, shaping = [], []
    while True:
        before = env.unwrapped._return  # the env's own return so far: its reward is the difference
        obs, reward, terminated, truncated, info = env.step(controller.predict(obs))
        shaping.append(reward - (env.unwrapped._return - before))
        phis.append(info["grasp_potential"])
        if terminated or truncated:
            return phi0, np.array(phis), np.array(shaping), info


def layers(config):
    """The wrappers of `config`'s training env (final lesson), outermost first, down to the bare env."""
    from cranebench.training import _make_env

    env = _make_env(config, config.training_env_kwargs(), (), 41, 0)()
    chain = [env]
    while isinstance(env, gym.Wrapper):
        env = env.env
        chain.append(env)
    return chain


def _scripted_beside_bare(env, seed: int = 0):
    """The scripted controller's episode on the wrapped `env` and the same actions on a bare env:
    (wrapped rewards, bare rewards, the wrapped env's last info)."""
    bare = CraneGraspEnv()
    controller = ScriptedController(bare.model)
    obs, _ = env.reset(seed=seed)
    bare.reset(seed=seed)
    controller.reset()
    rewards, bare_rewards = [], []
    while True:
        action = controller.predict(obs)
        obs, r, term, trunc, info = env.step(action)
        rewards.append(r)
        bare_rewards.append(bare.step(action)[1])
        if term or trunc:
            return rewards, bare_rewards, info


def test_potential_is_zero_before_contact_and_full_once_the_log_is_lifted():
    phi0, phis, _, info = _scripted_episode(gamma=0.995)
    assert info["success"]
    assert phi0 == 0.0
    first = int(np.flatnonzero(phis > 0)[0])
    assert phis[first] == pytest.approx(WEIGHT / 2, abs=0.5)  # both claws on the log, not yet lifted
    assert phis[:-1].max() == pytest.approx(WEIGHT)  # lifted by the success margin
    assert phis[-1] == 0.0  # the success ends the potential


def test_undiscounted_shaping_of_an_episode_telescopes_to_zero():
    """With gamma 1 a whole episode's shaping is Phi(end) - Phi(start) = 0: nothing to farm."""
    _, phis, shaping, info = _scripted_episode(gamma=1.0)
    assert info["success"] and phis.max() > 0
    assert shaping.sum() == pytest.approx(0.0, abs=1e-9)


def test_a_bad_weight_or_discount_is_refused():
    with pytest.raises(ValueError, match="weight"):
        GraspPotential(CraneGraspEnv(), -1.0, 0.99)
    with pytest.raises(ValueError, match="gamma"):
        GraspPotential(CraneGraspEnv(), 1.0, 0.0)


def _close_then_open(lesson: int, miss: float = 20.0):
    """Potentials of a grapple shut in place for 1.5 s and then reopened for 2 s."""
    env = GraspPotential(CraneGraspEnv(lesson=lesson), 0.0, 0.995, miss)
    env.reset(seed=3)
    phis = [env.potential()]
    for command in [-1.0] * 45 + [1.0] * 60:
        action = np.zeros(6)
        action[5] = command
        env.step(action)
        phis.append(env.potential())
    return np.array(phis)


def test_the_miss_term_charges_a_grapple_shut_away_from_the_log_and_repays_reopening():
    far = _close_then_open(lesson=2)  # the log starts 0.3-0.7 m off the grapple's axis
    assert -1.0 < far[0] <= 0.0  # open at the start (settled under gravity): next to no charge
    assert far[45] == pytest.approx(-20.0, abs=1.0)  # shut beside the log: nearly the whole weight
    assert far[-1] == pytest.approx(0.0, abs=0.5)  # reopened: repaid
    near = _close_then_open(lesson=0)  # the log between the open claws
    assert np.abs(near).max() < 0.5  # shutting on the log costs nothing
    assert np.all(_close_then_open(lesson=2, miss=0.0) == 0.0)  # the term off


def test_failure_penalty_charges_the_failing_step_only():
    """Booms lowered onto the bunk end in a bunk collision: that step, and only it, costs the penalty;
    a success is untouched (the scripted episode's rewards are the bare env's)."""
    from cranebench.rewards import FailurePenalty

    env, bare = FailurePenalty(CraneGraspEnv(), 100.0), CraneGraspEnv()
    env.reset(seed=3), bare.reset(seed=3)
    for _ in range(400):
        action = np.array([0, -1.0, 0, 0, 0, 0])  # lower the booms onto the bunk
        _, r, term, _, info = env.step(action)
        _, r_bare, _, _, _ = bare.step(action)
        if term:
            break
        assert r == r_bare
    assert info["termination"] == "bunk_collision" and r_bare == 0.0 and r == -100.0

    rewards, bare_rewards, info = _scripted_beside_bare(FailurePenalty(CraneGraspEnv(), 100.0))
    assert rewards == bare_rewards
    assert info["termination"] == "success"
    with pytest.raises(ValueError, match="failure penalty must not be negative"):
        FailurePenalty(CraneGraspEnv(), -1.0)


def test_success_time_scale_discounts_the_success_by_its_cycle_time():
    """A scripted episode: every step earns the bare env's reward except the success, which earns
    100 * exp(-cycle time / scale); a config with the scale puts the wrapper on the training env."""
    from cranebench.rewards import SuccessTimeScale

    rewards, bare_rewards, info = _scripted_beside_bare(SuccessTimeScale(CraneGraspEnv(), 3.0))
    assert rewards[:-1] == bare_rewards[:-1]
    assert info["termination"] == "success" and bare_rewards[-1] == 100.0
    assert 5.0 < info["cycle_time_s"] < 15.0
    assert rewards[-1] == pytest.approx(100.0 * np.exp(-info["cycle_time_s"] / 3.0), rel=1e-12)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="success time scale must be a positive number of seconds"):
            SuccessTimeScale(CraneGraspEnv(), bad)

    from cranebench.training import TrainConfig

    def scales(config):
        return [w.time_scale_s for w in layers(config) if isinstance(w, SuccessTimeScale)]

    assert scales(TrainConfig(success_time_scale_s=2.0)) == [2.0] and scales(TrainConfig()) == []
    # It wraps the bare env, under the grasp potential: it scales the success, never the shaping,
    # so the potential still telescopes (the success step pays exp(-t / S) * 100 - Phi(s)).
    chain = layers(TrainConfig(success_time_scale_s=2.0, grasp_shaping=20.0))
    assert isinstance(chain[-2], SuccessTimeScale) and isinstance(chain[-1], CraneGraspEnv)
    with pytest.raises(ValueError, match="success_time_scale_s must be 0"):
        TrainConfig(success_time_scale_s=-1.0).validate()


def test_drop_penalty_charges_a_log_lifted_and_let_fall_once():
    """The scripted grasp up to the first 5 mm of lift earns the bare env's rewards; lowering the
    booms with the claws opening then lifts the log past DROP_ARM_M and sets it back on the ground:
    that step, and only it, costs the penalty. A clean scripted grasp is never charged."""
    from cranebench.rewards import DROP_ARM_M, DROP_REST_M, DropPenalty

    env, bare = DropPenalty(CraneGraspEnv(), 10.0), CraneGraspEnv()
    controller = ScriptedController(bare.model)
    obs, _ = env.reset(seed=0)
    bare.reset(seed=0)
    controller.reset()
    while env.lift() < 0.005:
        action = controller.predict(obs)
        obs, r, term, _, info = env.step(action)
        assert r == bare.step(action)[1] and not term
    let_go = np.array([0, -1.0, 0, 0, 0, 1.0])  # lower the main boom, open the claws
    lifts, charges = [], []
    for _ in range(100):
        obs, r, term, trunc, info = env.step(let_go)
        lifts.append(env.lift())
        r_bare = bare.step(let_go)[1]
        if r != r_bare:
            charges.append((r - r_bare, info.get("log_dropped")))
    assert max(lifts) >= DROP_ARM_M and lifts[-1] <= DROP_REST_M  # lifted, then back on the ground
    assert len(charges) == 1 and charges[0][0] == pytest.approx(-10.0, abs=1e-12) and charges[0][1] is True
    assert info["termination"] != "success"

    rewards, bare_rewards, info = _scripted_beside_bare(DropPenalty(CraneGraspEnv(), 10.0))
    assert rewards == bare_rewards and info["termination"] == "success"
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="drop penalty must be a number not below 0"):
            DropPenalty(CraneGraspEnv(), bad)

    from cranebench.training import TrainConfig

    def penalties(config):
        return [w.penalty for w in layers(config) if isinstance(w, DropPenalty)]

    assert penalties(TrainConfig(drop_penalty=10.0)) == [10.0] and penalties(TrainConfig()) == []
    with pytest.raises(ValueError, match="drop_penalty must be 0"):
        TrainConfig(drop_penalty=-1.0).validate()


def test_enclose_potential_tells_a_deep_grip_from_a_tip_grip():
    """At the scripted controller's success the log lies inside the claws' closed envelope and earns
    the enclose potential; the same grip with the log moved 10 cm down the grapple's axis, into the
    claw tips (as a too-high close leaves it, `reports/training-ablation/`, session 10), earns none."""
    import mujoco

    env = GraspPotential(CraneGraspEnv(), 0.0, 0.99, 0.0, enclose_weight=20.0)
    controller = ScriptedController(env.unwrapped.model)
    obs, _ = env.reset(seed=0)
    controller.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(controller.predict(obs))
        if terminated or truncated:
            break
    assert info["termination"] == "success" and env.enclosed() and env.potential() == 20.0
    physics = env.unwrapped.physics
    down = -physics.data.xmat[physics.grapple_body].reshape(3, 3)[:, 2]  # the grapple's -z, world frame
    a = physics.log_qpos
    physics.data.qpos[a:a + 3] += 0.10 * down
    mujoco.mj_forward(physics.model, physics.data)
    assert not env.enclosed()
    with pytest.raises(ValueError, match="enclose shaping weight must not be negative"):
        GraspPotential(CraneGraspEnv(), 0.0, 0.99, enclose_weight=-1.0)
