"""Training-only reward terms that the paper's task does not have, as Gymnasium wrappers.

The env's reward is the paper's (success, optionally energy-scaled, and the proximity shaping).
What is here changes only what a training run optimizes, never what an evaluation measures:
evaluations and the results store run the bare env.

`FailurePenalty` is not potential-based: it charges the step that ends an episode in a failure
(a bunk stake, the maximum force at a range limit, instability), where the paper's reward only
forfeits the success. It changes the optimal policy on purpose: a policy fine-tuned for short
cycles with a discount of 0.99 loses little by risking a stake (a failure costs the same as a
success delayed by a few seconds), so its deterministic path threads the stakes with no margin.

`GraspPotential` is potential-based shaping (Ng, Harada and Russell, ICML 1999): each decision
earns `gamma * Phi(s') - Phi(s)`, so the shaping of a whole episode telescopes to at most
`Phi` of its last state and no policy can farm it; the optimal policy of the task is unchanged.
Its potential marks the two stages between reaching and success that the sparse reward gives no
signal for, and whose absence makes a from-scratch policy hover beside the log with the grapple
open (`reports/training-ablation/`): both claws on the log, and the log rising off its support.
An optional third term marks a closed grapple away from the log as worse than an open one: the
first lessons put the log between the start grapple's open claws, so without it a from-scratch
policy learns to close on a timer wherever the log is, and from lesson 2 on it hovers with a shut
grapple beside the log (`reports/training-ablation/`, "v1 from-scratch runs"); with it, closing
early costs what reopening earns back. The term applies only to episodes whose log starts out of
the open claws' reach (farther than `MISS_FREE_M`): charged from the first lesson, it taught a
from-scratch run to keep the grapple open and never find a grasp (0 successes in 0.52M steps,
`checkpoints/ablation/M-all-seed1`), since a random policy's grapple drifts away from the log
(median distance 1.4 m) while its claws close.

`DropPenalty` is not potential-based either: it charges the step on which a log that was lifted
off its support (by `DROP_ARM_M`) is back on it without a success: a dropped log. A policy trained
for short cycles closes early, lifts the log by the claw tips, and the grip slips; the success
reward of its retry, scaled down for its time, costs the slip nothing beyond the delay
(`reports/training-ablation/`, session 14), so the fast first try is a free bet.

`SuccessTimeScale` is not potential-based either: it multiplies the success reward by
`exp(-t / time_scale_s)`, t the cycle time, so a faster grasp earns more at every discount.
The discount alone (0.995 per 40 ms decision: `exp(-t / 8 s)`) pays a 4.5 s cycle 1.24 times
what it pays a 6.25 s one; a time scale of 3 s multiplies that by another 1.79, without shortening the
horizon over which the value function assigns credit (a lower `gamma` does both).
"""

from __future__ import annotations

import math

import gymnasium as gym

from cranebench.env import LIFT_MARGIN_M
from cranebench.model import LOG_RADIUS_M
from cranebench.observation import TERMINATIONS
from cranebench.physics import BOTH_CLAWS

__all__ = ["DROP_ARM_M", "DROP_REST_M", "DropPenalty", "FAILURES", "FailurePenalty", "GraspPotential", "MISS_FREE_M", "MISS_LENGTH_M", "SuccessTimeScale",
           "log_lift"]

# Distances from the grasp centre to the log's centre: within MISS_FREE_M a closed grapple costs
# nothing (the scripted controller's claws touch the log at d = 0.20-0.22 m; the lesson-0 log starts
# at d = 0.07-0.32 m, 5th to 95th percentile, so 7.5% of lesson-0 episodes have the term), and
# MISS_LENGTH_M farther it costs 63% of `miss_weight`.
MISS_FREE_M = 0.3
MISS_LENGTH_M = 0.3
# A log counts as lifted once its centre is DROP_ARM_M above its resting height on the support
# (the success asks for LIFT_MARGIN_M, 0.10 m, held), and as dropped once it is back within
# DROP_REST_M of it.
DROP_ARM_M = 0.02
DROP_REST_M = 0.005


def log_lift(crane) -> float:
    """The log centre's height (m) above its resting height on the current support (ground or
    lesson plane) of the bare env `crane`; negative where it presses into it."""
    physics = crane.physics
    return float(physics.data.xpos[physics.log_body][2]) - (crane._support_z + LOG_RADIUS_M)


class GraspPotential(gym.Wrapper):
    """Adds `gamma * Phi(s') - Phi(s)` to every decision's reward, with

        Phi = weight * [both claws touch the log] * (1 + min(lift / LIFT_MARGIN_M, 1)) / 2
          - miss_weight * closure * (1 - exp(-(max(d - MISS_FREE_M, 0) / MISS_LENGTH_M) ** 2))

    where `lift` is the log centre's height above its resting height on the current support
    (ground or lesson plane), clipped at 0; `closure` is how far the grapple has closed from
    its start opening, 0 open to 1 at `closed_q6_m` (clipped); and `d` is the distance from the
    hanging grapple's grasp centre to the log's centre (the env's proximity shaping measures
    the same distance). The miss term is 0 throughout an episode whose `d` at reset is at most
    `MISS_FREE_M` (the log starts between the open claws). `Phi` of a terminal state is 0 (a
    success or a failure ends the potential); a timeout keeps its state's potential, since PPO
    bootstraps from it. `gamma` must be the agent's discount for the optimal policy to stay
    unchanged.
    """

    def __init__(self, env: gym.Env, weight: float, gamma: float, miss_weight: float = 0.0,
                 enclose_weight: float = 0.0):
        super().__init__(env)
        if enclose_weight < 0:
            raise ValueError(f"enclose shaping weight must not be negative, got {enclose_weight}")
        self.enclose_weight = float(enclose_weight)
        if weight < 0:
            raise ValueError(f"grasp shaping weight must not be negative, got {weight}")
        if miss_weight < 0:
            raise ValueError(f"miss shaping weight must not be negative, got {miss_weight}")
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")
        self.weight = float(weight)
        self.miss_weight = float(miss_weight)
        self.gamma = float(gamma)
        self._phi = 0.0
        self._miss = False  # whether this episode's miss term applies

    def grasp_distance(self) -> float:
        """`CranePhysics.grasp_distance` of the wrapped env (m)."""
        return self.env.unwrapped.physics.grasp_distance()

    def potential(self) -> float:
        """`Phi` of the current state (without the terminal convention)."""
        crane = self.env.unwrapped
        physics = crane.physics
        phi = 0.0
        if self._miss:
            open_q6 = physics.home_q.item(5)
            closure = (open_q6 - physics.qpos.item(crane._q6_qpos)) / (open_q6 - physics.closed_q6_m)
            if closure > 0.0:
                far = max(self.grasp_distance() - MISS_FREE_M, 0.0) / MISS_LENGTH_M
                phi -= self.miss_weight * min(closure, 1.0) * (1.0 - math.exp(-far * far))
        if physics.contact_flags() & BOTH_CLAWS != BOTH_CLAWS:
            return phi
        lift = log_lift(crane)
        phi += self.weight * (1.0 + min(max(lift, 0.0) / LIFT_MARGIN_M, 1.0)) / 2.0
        if self.enclose_weight and self.enclosed():
            phi += self.enclose_weight
        return phi

    def enclosed(self) -> bool:
        """Whether the log lies deep in the claws (`CraneGraspEnv.is_enclosed`), not in their tips."""
        return self.env.unwrapped.is_enclosed()

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._miss = self.miss_weight > 0 and self.grasp_distance() > MISS_FREE_M
        self._phi = self.potential()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        phi = 0.0 if terminated else self.potential()
        shaping = self.gamma * phi - self._phi
        self._phi = phi
        info["grasp_potential"] = phi
        return obs, reward + shaping, terminated, truncated, info


FAILURES = tuple(t for t in TERMINATIONS if t not in ("success", "timeout"))


class FailurePenalty(gym.Wrapper):
    """Subtracts `penalty` from the reward of the step that ends an episode in one of `FAILURES`
    (`info["termination"]`); every other step's reward is the wrapped env's. The env's success
    reward is 100, so `penalty=100` makes a failure cost as much as a success earns."""

    def __init__(self, env: gym.Env, penalty: float):
        super().__init__(env)
        if penalty < 0:
            raise ValueError(f"failure penalty must not be negative, got {penalty}")
        self.penalty = float(penalty)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and info.get("termination") in FAILURES:
            reward -= self.penalty
        return obs, reward, terminated, truncated, info


class SuccessTimeScale(gym.Wrapper):
    """Multiplies the reward of the step that ends an episode in a success by
    `exp(-info["cycle_time_s"] / time_scale_s)`; every other step's reward is the wrapped env's.
    The env pays the success (100, or its energy-scaled value) on that step alone."""

    def __init__(self, env: gym.Env, time_scale_s: float):
        super().__init__(env)
        if not (math.isfinite(time_scale_s) and time_scale_s > 0):
            raise ValueError(f"success time scale must be a positive number of seconds, got {time_scale_s}")
        self.time_scale_s = float(time_scale_s)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated and info.get("success"):
            reward *= math.exp(-info["cycle_time_s"] / self.time_scale_s)
        return obs, reward, terminated, truncated, info


class DropPenalty(gym.Wrapper):
    """Subtracts `penalty` from the reward of each step on which a log that had been lifted by
    `DROP_ARM_M` is back within `DROP_REST_M` of its resting height (the lift measured as
    `log_lift`, once per decision), and sets `info["log_dropped"]` on it; every other step's reward is the
    wrapped env's. Each lift is charged once: the next drop needs a new lift. A success ends the
    episode with the log held LIFT_MARGIN_M up, above DROP_ARM_M, so a clean grasp is never charged."""

    def __init__(self, env: gym.Env, penalty: float):
        super().__init__(env)
        if not (math.isfinite(penalty) and penalty >= 0):
            raise ValueError(f"drop penalty must be a number not below 0, got {penalty}")
        self.penalty = float(penalty)
        self._lifted = False

    def lift(self) -> float:
        """`log_lift` of the wrapped env (m)."""
        return log_lift(self.env.unwrapped)

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self._lifted = False
        return out

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        lift = self.lift()
        if lift >= DROP_ARM_M:
            self._lifted = True
        elif self._lifted and lift <= DROP_REST_M:
            self._lifted = False
            reward -= self.penalty
            info["log_dropped"] = True
        return obs, reward, terminated, truncated, info
