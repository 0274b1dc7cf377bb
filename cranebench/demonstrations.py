"""Demonstration-initialized training: behaviour cloning of the scripted controller or of a policy.

`cranebench train --set init=scripted` starts PPO from a policy that imitates
`cranebench.controllers.ScriptedController` instead of from random weights; `--set init=policy
--set demo_policy=NAME` imitates the mean actions of a trained policy instead, acted on as
`cranebench eval` acts with it. The demonstrations
are rolled out with noise on the executed actions while the recorded labels stay the
controller's own (DART, Laskey et al. 2017), so the clone also sees, and learns to recover from,
states slightly off the controller's path. PPO then fine-tunes the clone on the task's own reward.

This departs from the paper, which trains from scratch through the curriculum to avoid the bias
of analytic motion control (sec. III-D); runs that use it say so in their config (`init`).
"""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from cranebench.episodes import run_episode
from cranebench.seeding import DEMONSTRATIONS, demo_seed, stream_rng

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.vec_env import VecNormalize

NOISE_LEVELS = (0.0, 0.15, 0.3)  # std of the executed-action noise, cycled over episodes


@dataclass
class Demonstrations:
    obs: np.ndarray  # (n, obs_dim) raw stacked observations
    actions: np.ndarray  # (n, 6) the controller's clean actions
    episodes: int
    successes: int


def actor_parameters(policy: ActorCriticPolicy) -> list:
    """The parameters of an SB3 actor-critic policy's mean action (not the critic, not the std)."""
    return [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]


@contextmanager
def progress_line(description: str, total: int, unit: str, every: int,
                  show: bool = True) -> Iterator[Callable[..., None]]:
    """Yields `update(done, note="")`: a rich progress bar on a terminal; off one, a line every
    `every` units and at the end. Nothing when `show` is false."""
    if not show:
        yield lambda done, note="": None
        return
    t0 = time.time()
    if sys.stdout.isatty():
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                      TextColumn("{task.completed:,.0f}/{task.total:,.0f} " + unit),
                      TextColumn("{task.fields[note]}"), TimeElapsedColumn(), TimeRemainingColumn()) as bar:
            task = bar.add_task(description, total=total, note="")
            yield lambda done, note="": bar.update(task, completed=done, note=note)
        return

    def update(done: int, note: str = "") -> None:
        if done % every == 0 or done == total:
            print(f"{description}: {done}/{total} {unit}{', ' + note if note else ''} ({time.time() - t0:.0f} s)",
                  flush=True)
    yield update


class _Dart:
    """Wraps the expert, an actor of `cranebench.episodes.run_episode` (`reset(seed)`, `act(obs)`):
    records each observation and the expert's clean label (float32), and executes the label with
    Gaussian noise of std `sigma` (none at 0), clipped to the action box."""

    def __init__(self, expert, rng: np.random.Generator):
        self.expert, self.rng, self.sigma = expert, rng, 0.0
        self.obs: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []

    def reset(self, seed: int) -> None:
        self.expert.reset(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        label = np.asarray(self.expert.act(obs), np.float32)
        self.obs.append(obs)
        self.labels.append(label)
        return np.clip(label + self.rng.normal(0.0, self.sigma, label.shape), -1.0, 1.0) if self.sigma else label


def collect(env_kwargs: dict, lesson: int | None, episodes: int, seed: int, show: bool = False,
            every: int = 50, profile: str = "reference", expert=None) -> Demonstrations:
    """Roll out `expert`, an actor as `cranebench.episodes.run_episode` takes (default: the scripted
    controller's `profile`, a `cranebench.controllers.PROFILES` key), for `episodes` seeded
    episodes, with DART noise; with `show`, a progress bar (a line every `every` episodes off a
    terminal)."""
    from cranebench.controllers import ScriptedController
    from cranebench.env import CraneGraspEnv
    from cranebench.episodes import ControllerActor

    env = CraneGraspEnv(lesson=lesson, **env_kwargs)
    if expert is None:
        expert = ControllerActor(ScriptedController(env.model, profile))
    actor = _Dart(expert, stream_rng(seed, DEMONSTRATIONS))
    successes = 0
    with progress_line("demonstrations", episodes, "episodes", every, show) as update:
        for k in range(episodes):
            actor.sigma = NOISE_LEVELS[k % len(NOISE_LEVELS)]
            info = run_episode(env, actor, demo_seed(seed, k))
            successes += bool(info["success"])
            update(k + 1, f"{successes} successes")
    env.close()
    return Demonstrations(np.asarray(actor.obs, np.float32), np.asarray(actor.labels, np.float32), episodes, successes)


def fit_normalizer(venv: VecNormalize, demos: Demonstrations) -> None:
    """Start a VecNormalize's observation statistics from the demonstrations."""
    rms = venv.obs_rms
    rms.mean = demos.obs.mean(axis=0).astype(np.float64)
    rms.var = demos.obs.var(axis=0).astype(np.float64)
    rms.count = float(len(demos.obs))


def behaviour_clone(model: PPO, venv: VecNormalize, demos: Demonstrations, epochs: int, seed: int,
                    lr: float = 1e-3, batch_size: int = 512, show: bool = False, every: int = 10) -> float:
    """Fit the policy's mean action to the labels by least squares; returns the final MSE. With
    `show`, a progress bar (a line every `every` epochs off a terminal)."""
    import torch

    policy = model.policy
    obs = torch.as_tensor(venv.normalize_obs(demos.obs), dtype=torch.float32)
    target = torch.as_tensor(demos.actions, dtype=torch.float32)
    optimizer = torch.optim.Adam(actor_parameters(policy), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    policy.set_training_mode(True)
    loss_sum = 0.0
    with progress_line("behaviour cloning", epochs, "epochs", every, show) as update:
        for epoch in range(epochs):
            loss_sum = _clone_epoch(policy, optimizer, obs, target, generator, batch_size)
            for group in optimizer.param_groups:  # cosine decay to a tenth
                group["lr"] = lr * (0.55 + 0.45 * np.cos(np.pi * (epoch + 1) / epochs))
            update(epoch + 1, f"mse {loss_sum:.4f}")
    policy.set_training_mode(False)
    return loss_sum


def _clone_epoch(policy, optimizer, obs, target, generator, batch_size: int) -> float:
    """One pass over the demonstrations in a seeded order; the mean of the batches' MSE."""
    import torch

    order = torch.randperm(len(obs), generator=generator)
    loss_sum, batches = 0.0, 0
    for start in range(0, len(obs), batch_size):
        idx = order[start:start + batch_size]
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs[idx]))
        loss = torch.nn.functional.mse_loss(policy.action_net(latent), target[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        loss_sum += loss.item()
        batches += 1
    return loss_sum / batches
