"""One episode in one env: `run_episode(env, actor, seed)`, the loop every single-env caller shares.

An actor is anything with `reset(seed)` (called after the env's reset, with the episode's seed)
and `act(obs) -> action`. A caller that needs more of each step (the demonstrations record the
observation and the clean label and execute a noisy action; a clip renders a frame every few
decisions) wraps its actor: `act` is called once per decision, before the env steps.

The adapters here put the benchmark's actors behind that interface: a controller
(`cranebench.controllers`), one slot of a `cranebench.policies.BatchActor`, and an SB3 model with
its observation normalization. `cranebench.evaluation.simulate` runs many envs in lockstep, one
batched policy call per step, and keeps its own loop.
"""

from __future__ import annotations

from typing import Any, Protocol

import gymnasium as gym
import numpy as np


class Actor(Protocol):
    def reset(self, seed: int) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


def run_episode(env: gym.Env, actor: Actor, seed: int | None, options: dict | None = None) -> dict[str, Any]:
    """Reset `env` (seeded `seed`) and `actor`, step until the episode terminates or is truncated;
    return the last step's info (termination, success, cycle time, energy, ...)."""
    obs, _ = env.reset(seed=seed, options=options)
    actor.reset(seed)
    while True:
        obs, _, terminated, truncated, info = env.step(actor.act(obs))
        if terminated or truncated:
            return info


class ControllerActor:
    """A controller with `reset()` and `predict(obs)` (scripted, random)."""

    def __init__(self, controller):
        self.controller = controller

    def reset(self, seed: int) -> None:
        self.controller.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.controller.predict(obs)


class SlotActor:
    """One slot of a batch actor (`reset(slot, seed)`, `act(slots, obs)`), e.g. `BatchActor`."""

    def __init__(self, batch_actor, slot: int = 0):
        self.batch_actor, self.slot = batch_actor, slot

    def reset(self, seed: int) -> None:
        self.batch_actor.reset(self.slot, seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.batch_actor.act([self.slot], obs[None])[0]


class ModelActor:
    """An SB3 model's deterministic action, observations normalized by a VecNormalize's statistics."""

    def __init__(self, model, venv):
        self.model, self.venv = model, venv

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(self.venv.normalize_obs(obs[None]), deterministic=True)
        return action[0]
