"""Training-only reward terms that the paper's task does not have, as Gymnasium wrappers.

The env's reward is the paper's (success, optionally energy-scaled, and the proximity shaping).
What is here changes only what a training run optimizes, never what an evaluation measures:
evaluations and the results store run the bare env.

`GraspPotential` is potential-based shaping (Ng, Harada and Russell, ICML 1999): each decision
earns `gamma * Phi(s') - Phi(s)`, so the shaping of a whole episode telescopes to at most
`Phi` of its last state and no policy can farm it; the optimal policy of the task is unchanged.
Its potential marks the two stages between reaching and success that the sparse reward gives no
signal for, and whose absence makes a from-scratch policy hover beside the log with the grapple
open (`reports/training-ablation/`): both claws on the log, and the log rising off its support.
"""

from __future__ import annotations

import gymnasium as gym

from cranebench.env import LIFT_MARGIN_M
from cranebench.model import LOG_RADIUS_M
from cranebench.physics import BOTH_CLAWS

__all__ = ["GraspPotential"]


class GraspPotential(gym.Wrapper):
    """Adds `gamma * Phi(s') - Phi(s)` to every decision's reward, with

        Phi = weight * [both claws touch the log] * (1 + min(lift / LIFT_MARGIN_M, 1)) / 2

    where `lift` is the log centre's height above its resting height on the current support
    (ground or lesson plane), clipped at 0. `Phi` of a terminal state is 0 (a success or a
    failure ends the potential); a timeout keeps its state's potential, since PPO bootstraps
    from it. `gamma` must be the agent's discount for the optimal policy to stay unchanged.
    """

    def __init__(self, env: gym.Env, weight: float, gamma: float):
        super().__init__(env)
        if weight < 0:
            raise ValueError(f"grasp shaping weight must not be negative, got {weight}")
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.weight = float(weight)
        self.gamma = float(gamma)
        self._phi = 0.0

    def potential(self) -> float:
        """`Phi` of the current state (without the terminal convention)."""
        crane = self.env.unwrapped
        physics = crane.physics
        if physics.contact_flags() & BOTH_CLAWS != BOTH_CLAWS:
            return 0.0
        lift = float(physics.data.xpos[physics.log_body][2]) - (crane._support_z + LOG_RADIUS_M)
        return self.weight * (1.0 + min(max(lift, 0.0) / LIFT_MARGIN_M, 1.0)) / 2.0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._phi = self.potential()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi = 0.0 if terminated else self.potential()
        shaping = self.gamma * phi - self._phi
        self._phi = phi
        info["grasp_potential"] = phi
        return obs, reward + shaping, terminated, truncated, info
