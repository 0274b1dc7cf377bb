"""PPO training with the paper's curriculum (sec. III-C, III-D), checkpoints and resumption."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from cranebench.artifacts import (
    AVERAGE_DIR,
    AVERAGE_EVAL_FILE,
    AVERAGE_FILE,
    BEST_DIR,
    CONFIG_FILE,
    DEMO_FILE,
    EVAL_FILE,
    LOG_FILE,
    META_FILE,
    MODEL_FILE,
    NORM_FILE,
    POLICIES_DIR,
    RUNS_DIR,
    SB3_LOG_FILE,
    STATE_FILE,
)
from cranebench.controllers import PROFILES
from cranebench.episodes import ModelActor, run_episode
from cranebench.identity import __version__
from cranebench.seeding import checkpoint_seed
from cranebench.settings import coerce, split_pair
from cranebench.store import atomic_path, atomic_write_text

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    from cranebench.averaging import WeightAverage
    from cranebench.callbacks import RunProgress
    from cranebench.env import CraneGraspEnv

# How a run's network starts (`TrainConfig.init`).
INITS = ("none", "scripted", "policy", "weights")

__all__ = ["TrainConfig", "train", "train_or_resume", "train_seeds", "make_vec_env", "BEST_DIR", "MODEL_FILE",
           "NORM_FILE", "CONFIG_FILE", "LOG_FILE", "EVAL_FILE", "META_FILE", "STATE_FILE", "DEMO_FILE", "POLICIES_DIR", "RUNS_DIR"]

EVAL_COLUMNS = ("steps", "wall_time_s", "episodes", "success_rate", "mean_cycle_time_s", "mean_energy_J")
LOG_COLUMNS = ("steps", "wall_time_s", "episodes", "success_rate", "mean_return", "lesson",
               "plane_height_m", "mean_energy_J", "limit_force_rate", "bunk_collision_rate", "timeout_rate")


@dataclass(frozen=True)
class TrainConfig:
    """Every setting of a training run. The defaults are the from-scratch recipe that moves through
    the paper's curriculum here (the "T recipe", `reports/training-ablation/README.md`): the
    paper's (sec. III-C, III-D) where it works, and where it stalled here, the change that a run in
    that report showed to work, each marked below with what the paper has instead.
    """

    name: str = "A"
    energy: bool = False
    seed: int = 0
    steps: int = 17_500_000  # the paper's budget: 35M 20-ms steps, i.e. 17.5M 40-ms decisions
    n_envs: int = 16
    n_stack: int = 8
    # The paper's PPO settings are lr 1e-3, clip 0.3 and entropy 0.01 (ML-Agents' "beta", not the
    # same quantity as SB3's ent_coef); with them the report's `paper-settings` run learned to hover
    # with the grapple open, 0% success from 0.1M steps on.
    learning_rate: float = 3e-4  # decays linearly to 0
    clip_range: float = 0.2
    ent_coef: float = 0.0
    gae_lambda: float = 0.95
    gamma: float = 0.995
    n_steps: int = 512  # per env and rollout: 16 x 512 = 8,192 decisions (estimate)
    batch_size: int = 1024  # (estimate)
    n_epochs: int = 5  # (estimate)
    net_arch: tuple[int, ...] = (256, 256, 256)
    # Initial log std of the Gaussian policy, std 0.5 (estimate; SB3's default 0 let the entropy
    # bonus drive the std above 1 before any grasp was found, in a trial run here).
    log_std_init: float = -0.7
    log_length_m: float = 1.5  # the paper trains on 1.5 m logs
    energy_scale_J: float = 10_000.0
    energy_exponent: float = 1.0  # success reward / (1 + E / energy_scale_J) ** energy_exponent
    shaping_weight: float = 0.02  # the env's proximity shaping per decision (0: sparse reward only)
    # Weight of the potential-based grasp shaping (`cranebench.rewards.GraspPotential`; not in the
    # paper): both claws on the log, then the log lifting. Training envs only; 0: off.
    grasp_shaping: float = 20.0
    # Weight of its miss term: a grapple closed away from the log costs up to this much potential
    # (`GraspPotential`'s `miss_weight`; not in the paper). Needs grasp_shaping's wrapper; 0: off.
    miss_shaping: float = 20.0
    # Potential of a log gripped deep in the claws (both claws on it, its axis inside the closed
    # envelope), on top of the grasp potential's contact and lift (`GraspPotential`'s
    # `enclose_weight`; not in the paper): a tip grip earns none of it. Training envs only; 0: off.
    enclose_shaping: float = 0.0
    # Reward of the step that ends a training episode in a failure (bunk stake, force at a range
    # limit, instability), on top of the env's forfeit (`cranebench.rewards.FailurePenalty`; not in
    # the paper; the success reward is 100). Training envs only; 0: off.
    failure_penalty: float = 0.0
    # Reward of the step on which a lifted log is back on its support without a success: a dropped
    # grip (`cranebench.rewards.DropPenalty`; not in the paper). Training envs only; 0: off.
    drop_penalty: float = 0.0
    # Success reward times exp(-cycle time / this), for faster grasps at an unchanged discount
    # (`cranebench.rewards.SuccessTimeScale`; not in the paper). Training envs only; 0: off.
    success_time_scale_s: float = 0.0
    # VecNormalize's bound on a normalized reward (SB3's default 10 cut a normalized success to 10).
    clip_reward: float = 100.0
    advance_success: float = 0.3  # curriculum: success over the window that advances a lesson
    # Episodes of the current lesson per block that the gate judges (the paper: 20, which passes
    # lessons on lucky blocks).
    advance_window: int = 100
    start_lesson: int = 0
    # Probability that an episode rehearses a lesson drawn uniformly from those up to the current
    # one (not in the paper): the log's support height then varies, so its raw height is no cue.
    lesson_mix: float = 0.3
    lesson_mix_from: int = 0  # the first lesson that rehearsal draws from
    # Scale of the training envs' start-pose jitter on q1-q5 (the env's `start_jitter`; not in the
    # paper, whose jitter is 1): the log then lies elsewhere under the start grapple in every
    # lesson, so no lesson rewards a close on a timer. The checkpoint evaluation keeps 1.
    start_jitter: float = 1.0
    # The first lesson whose artificial plane the claws collide with (the env's `claw_plane_from`;
    # the paper's 4: before it they dove through the plane and hit the bunk). Training envs only;
    # the full task has no plane.
    claw_plane_from: int = 0
    # A training episode is cut (truncated, so PPO bootstraps from its value) after this many
    # seconds; 0: the task's own 40 s (paper, sec. III-C). Not in the paper: a from-scratch policy
    # that misses or flings the log spends the rest of 40 s hovering, most of a rollout's samples.
    train_time_limit_s: float = 12.0
    target_kl: float = 0.0  # stop a PPO update's epochs early past this KL divergence (0: never)
    # Generalized state-dependent exploration (gSDE, Raffin et al. 2021; SB3's `use_sde`): noise
    # that stays the same for `sde_sample_freq` decisions (-1: a whole rollout), so that it survives
    # the servos' 1/30-per-step rate limit, which averages white noise on target speeds away.
    use_sde: bool = False
    sde_sample_freq: int = -1
    # Demonstration-initialized runs (`cranebench.demonstrations`; not in the paper):
    init: str = "none"  # "none": random weights; "scripted": behaviour-clone the scripted controller first;
    # "policy": behaviour-clone the mean actions of the trained policy `demo_policy` first; "weights":
    # start from `demo_policy`'s own network (actor, critic and log std) and observation normalization
    demo_profile: str = "reference"  # the scripted profile that demonstrates (`cranebench.controllers.PROFILES`)
    demo_policy: str = ""  # with init="policy" or "weights": the demonstrator, a name in policies/ or a policy folder
    # With init="weights": start the log std at `log_std_init` instead of the demonstrator's own
    # (its exploration noise; less noise than it trained with makes the stochastic policy that PPO
    # improves closer to the deterministic one that is evaluated).
    reset_log_std: bool = False
    # With init="weights": move the start network's input biases so that it acts exactly as the
    # demonstrator would if the observed log lay `aim_depth_m` lower (its raw height lower, the boom
    # tip's height above it higher, in every stacked frame): a deeper grasp. Not in the paper: the
    # demonstration-initialized policies close above a log seen too high and do not lower again
    # (README, "Why two-radius noise costs"). PPO trains on from there.
    aim_depth_m: float = 0.0
    demo_episodes: int = 600
    bc_epochs: int = 40
    value_warmup_rollouts: int = 0  # rollouts that train only the value function, the policy held
    # Deterministic evaluation on the full task (3 m log on the ground) at every checkpoint;
    # the best checkpoint so far is kept in `best/`. 0 episodes: off.
    eval_episodes: int = 20
    checkpoint_every: int = 1_000_000
    # Stochastic weight averaging (`cranebench.averaging`; Izmailov et al. 2018, not in the paper):
    # from this fraction of `steps` on, the weights after every update are averaged with equal
    # weights into `average/` (evaluated at each checkpoint as the run's own weights are, in
    # average_eval_log.csv). It changes no update: the run trains as without it. 1: off.
    average_from: float = 1.0
    # Exploration annealed in the tail (not in the paper): from this fraction of `steps` on, the
    # Gaussian's std is capped before every rollout, the cap falling log-linearly from each action
    # dimension's std at that step to `std_final` over half the remaining steps, then held there to
    # the end. Evaluated policies act with the mean; the runs of the default recipe ended at std
    # 0.14, where sampled actions grasped 95.3-97.0% of 1,000 episodes and the mean 80.4-92.9%
    # (T-seed1..4; reports/training-ablation/, session 21, where three annealed runs gained nothing).
    # 1: off. A resume may set or change both while neither the old nor the new start is reached.
    std_anneal_from: float = 1.0
    std_final: float = 0.03
    # The soup stage (`cranebench.soup`; not in the paper): at this step the run branches into six
    # short fine-tunes of its weights there (7.05M steps in all at 16 x 512 per rollout), whose
    # weights, averaged and aimed 8 cm deeper, are the policy in `soup/`; the steps between the
    # stage's end and `steps` are not trained. The curriculum's learning rate still decays over
    # `steps`, so the run to this step is the run without a soup stage to this step. A run of
    # `steps` at or below it never branches; 0: off. From the weakest seed's 10M checkpoint (61%)
    # the stage gave 95.4% of 1,000 episodes, where its plain run ended at 80.4% after 17.5M
    # (reports/training-ablation/, session 24). A resume may set or change it before the run reaches it.
    soup_from: int = 10_000_000
    # The branch waits, past `soup_from`, until the run has trained this many steps on the curriculum's
    # last lesson, the full task (a run that reaches `steps` first branches there); 0: at `soup_from`
    # whatever the lesson. Seeds 3-5 were on it 4.4-7.6M steps at 10M, where seed 1 had not reached
    # it and its stage gave 29.4% of 1,000 episodes (reports/training-ablation/, sessions 28-29).
    # The stage then ends past `steps`. Like `soup_from`, a resume may change it before `soup_from`.
    soup_settle: int = 1_000_000
    # How a run executes (EXECUTION_SETTINGS: how fast, not what is trained; a resume may change
    # them). The vec env: "inline" (the envs packed into `workers` slices, the training process
    # stepping the last itself and a worker process each of the others, arrays through shared
    # memory), "shared" (as inline, every slice in a worker process), "batched" (as shared, arrays
    # pickled), "dummy" (one process) or "subproc" (a process per env); every kind gives the
    # in-process trajectories (tests/test_vec_env.py). On 2 cores "inline" trains 1.19x as fast as
    # "shared" (median of nine paired rounds, 0.92-1.53x; `benchmarks/train_throughput.py`, README).
    vec_env: str = "inline"
    workers: int = 2  # slices (processes, the training process included for "inline") of the worker vec envs
    # Torch threads during PPO's update (the rollout's forward passes keep 1, beside the workers).
    # 2 make the update 1.5-1.8x faster on this 2-core machine (56-99 against 97-150 us per agent
    # step) and a whole run 1.00-1.37x faster (`benchmarks/train_throughput.py`). The thread count
    # changes the update's float rounding (its sums split in two), not its algorithm: a run is the
    # same bit for bit only at the same count, so the runs made with 1 say so in their `reproduce`.
    update_threads: int = 2
    device: str = "cpu"
    # A folder for TensorBoard event files of SB3's logger (under it, one folder per run name); "": none.
    # SB3's logger always writes sb3_log.csv in the run folder.
    tensorboard: str = ""
    # Perturbations applied to every training env and to the demonstrations' env (not to the
    # checkpoint evaluation, which stays the nominal full task): specs as `cranebench eval --perturb` takes.
    perturb: tuple[str, ...] = ()
    # Domain randomization (`cranebench.randomization`): parameter ranges drawn per episode in every
    # training env (not in the checkpoint evaluation), as `cranebench train --randomize` takes them.
    randomize: tuple[str, ...] = ()

    def validate(self) -> None:
        checks = [
            (self.steps > 0, f"steps must be positive, got {self.steps}"),
            (self.n_envs > 0, f"envs must be positive, got {self.n_envs}"),
            (self.n_stack > 0, f"n_stack must be positive, got {self.n_stack}"),
            (self.learning_rate > 0, f"learning_rate must be positive, got {self.learning_rate}"),
            (0 < self.advance_success <= 1, f"advance_success must be in (0, 1], got {self.advance_success}"),
            (self.advance_window > 0, f"advance_window must be positive, got {self.advance_window}"),
            (self.vec_env in VEC_ENVS,
             f"vec_env must be {', '.join(map(repr, VEC_ENVS[:-1]))} or {VEC_ENVS[-1]!r}, got {self.vec_env!r}"),
            (self.workers > 0, f"workers must be positive, got {self.workers}"),
            (self.update_threads > 0, f"update_threads must be positive, got {self.update_threads}"),
            (self.init in INITS, f"init must be one of {', '.join(INITS)}, got {self.init!r}"),
            (not self.reset_log_std or self.init == "weights",
             f"reset_log_std resets the log std of init=weights, got init={self.init}"),
            (not self.aim_depth_m or self.init == "weights",
             f"aim_depth_m shifts the start network of init=weights, got init={self.init}"),
            (math.isfinite(self.aim_depth_m) and abs(self.aim_depth_m) <= 0.5,
             f"aim_depth_m must be a depth in metres within [-0.5, 0.5], got {self.aim_depth_m}"),
            (self.init not in ("policy", "weights") or bool(self.demo_policy),
             f"init={self.init} needs the demonstrating policy: --set demo_policy=NAME (a name in policies/ or a folder)"),
            (self.demo_profile in PROFILES,
             f"demo_profile must be one of {', '.join(PROFILES)}, got {self.demo_profile!r}"),
            (self.demo_episodes > 0, f"demo_episodes must be positive, got {self.demo_episodes}"),
            (self.eval_episodes >= 0, f"eval_episodes must not be negative, got {self.eval_episodes}"),
            (0 <= self.average_from <= 1,
             f"average_from must be a fraction of the run's steps in [0, 1] (1: off), got {self.average_from}"),
            (0 <= self.std_anneal_from <= 1,
             f"std_anneal_from must be a fraction of the run's steps in [0, 1] (1: off), got {self.std_anneal_from}"),
            (self.soup_from >= 0, f"soup_from must be a step count (0: off), got {self.soup_from}"),
            (self.soup_settle >= 0,
             f"soup_settle must be a step count (0: branch at soup_from), got {self.soup_settle}"),
            (math.isfinite(self.std_final) and self.std_final > 0,
             f"std_final must be a positive standard deviation, got {self.std_final}"),
            (self.std_anneal_from == 1 or not self.use_sde,
             "std_anneal_from anneals the plain Gaussian's std; gSDE (use_sde=true) has no such std to cap"),
            (self.grasp_shaping >= 0, f"grasp_shaping must not be negative, got {self.grasp_shaping}"),
            (self.miss_shaping >= 0, f"miss_shaping must not be negative, got {self.miss_shaping}"),
            (self.failure_penalty >= 0, f"failure_penalty must not be negative, got {self.failure_penalty}"),
            (math.isfinite(self.drop_penalty) and self.drop_penalty >= 0,
             f"drop_penalty must be 0 (off) or a positive reward, got {self.drop_penalty}"),
            (math.isfinite(self.success_time_scale_s) and self.success_time_scale_s >= 0,
             f"success_time_scale_s must be 0 (off) or a positive number of seconds, got {self.success_time_scale_s}"),
            (self.enclose_shaping >= 0, f"enclose_shaping must not be negative, got {self.enclose_shaping}"),
            (self.start_jitter >= 0, f"start_jitter must not be negative, got {self.start_jitter}"),
            (self.claw_plane_from >= 0, f"claw_plane_from must not be negative, got {self.claw_plane_from}"),
            (self.train_time_limit_s >= 0, f"train_time_limit_s must not be negative, got {self.train_time_limit_s}"),
            (self.clip_reward > 0, f"clip_reward must be positive, got {self.clip_reward}"),
            (self.target_kl >= 0, f"target_kl must be 0 (off) or positive, got {self.target_kl}"),
            (self.value_warmup_rollouts >= 0,
             f"value_warmup_rollouts must not be negative, got {self.value_warmup_rollouts}"),
            (self.name and "/" not in self.name, f"name must be a plain folder name, got {self.name!r}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        if self.souped and self.steps < self.soup_from + self.soup_steps:
            raise ValueError(f"steps {self.steps:,} leave no room for the soup stage after soup_from {self.soup_from:,}: "
                             f"it trains {self.soup_steps:,} steps after it; pass --steps "
                             f"{self.soup_from + self.soup_steps:,} or more, --set soup_from=0 to train to --steps "
                             "without it, or a soup_from at or above --steps")
        if self.souped:  # the stages' own settings, checked now rather than after soup_from steps
            from cranebench.soup import STAGES, stage_config

            for stage in STAGES:
                try:
                    stage_config(self, stage, Path(self.name)).randomized()
                except ValueError as exc:
                    raise ValueError(f"the soup stage's {stage.name} fine-tune: {exc} (--set soup_from=0 trains "
                                     "without the stage)") from None
        self.perturbations()  # a bad spec is one line (PerturbationError, a ValueError) before anything runs
        self.randomized()
        if self.init in ("policy", "weights"):
            from cranebench.policies import PolicyError, resolve

            try:
                ref = resolve(self.demo_policy)
            except PolicyError as exc:
                raise ValueError(f"demo_policy: {exc}") from None
            if ref.kind != "sb3":
                raise ValueError(f"demo_policy must be a trained policy, got {self.demo_policy!r}; "
                                 "for the scripted controller use init=scripted")
            if self.init == "weights":
                _check_weights(self, ref)
        if self.tensorboard:
            import importlib.util

            if importlib.util.find_spec("tensorboard") is None:
                raise ValueError("--tensorboard needs TensorBoard, which is not installed: pip install tensorboard")

    @property
    def souped(self) -> bool:
        """Whether the run branches into the soup stage at `soup_from` (`cranebench.soup`)."""
        return 0 < self.soup_from < self.steps

    @property
    def soup_steps(self) -> int:
        """The agent steps of the soup stage's fine-tunes, all together."""
        from cranebench.soup import stage_steps

        return stage_steps(self)

    def branch_due(self, steps: int, last_lesson_step: int | None) -> bool:
        """Whether a run at agent step `steps` has ended its own training: with a soup stage, when it
        is past `soup_from` and has trained `soup_settle` steps on the last lesson since it reached
        it at `last_lesson_step` (None: not yet), or has reached `steps`; without one, at `steps`."""
        if steps >= self.steps:
            return True
        if not self.souped or steps < self.soup_from:
            return False
        return self.soup_settle == 0 or (last_lesson_step is not None and steps - last_lesson_step >= self.soup_settle)

    def perturbations(self) -> tuple:
        """The `Perturbation`s of `perturb`, in order (presets looked up as `cranebench eval` does)."""
        from cranebench.perturbations import PerturbationError, parse_spec

        if isinstance(self.perturb, str):
            raise ValueError(f"perturb must be a list of specs, got the string {self.perturb!r}")
        out = []
        for spec in self.perturb:
            try:
                out.extend(parse_spec(spec))
            except PerturbationError as exc:
                raise PerturbationError(f"--perturb {spec}: {exc}") from None
        return tuple(out)

    def randomized(self) -> tuple:
        """The `ParamRange`s of `randomize` (checked against the `perturb` base)."""
        if isinstance(self.randomize, str):
            raise ValueError(f"randomize must be a list of ranges, got the string {self.randomize!r}")
        if not self.randomize:
            return ()
        from cranebench.randomization import parse_randomize

        return parse_randomize(self.randomize, self.perturb)

    def training_env_kwargs(self) -> dict:
        """`env_kwargs` with the perturbations: the training envs' and the demonstrations' env."""
        return {**self.env_kwargs(), "perturbations": self.perturbations(), "start_jitter": self.start_jitter,
                "claw_plane_from": self.claw_plane_from}

    def env_kwargs(self) -> dict:
        return {"log_length_m": self.log_length_m, "energy": self.energy,
                "energy_scale_J": self.energy_scale_J, "energy_exponent": self.energy_exponent,
                "shaping_weight": self.shaping_weight, "n_stack": self.n_stack, "lesson_mix": self.lesson_mix,
                "lesson_mix_from": self.lesson_mix_from}


def _make_env(config: TrainConfig, kwargs: dict, randomized: tuple, lesson: int, seed: int):
    """A thunk for one training env: `kwargs` are `config.training_env_kwargs()` (its own
    perturbation objects) and `randomized` `config.randomized()`; the training-only wrappers
    (grasp potential, time limit) follow `config`."""
    grasp_shaping, miss_shaping, time_limit_s = config.grasp_shaping, config.miss_shaping, config.train_time_limit_s
    failure_penalty, enclose_shaping = config.failure_penalty, config.enclose_shaping
    time_scale_s, drop_penalty = config.success_time_scale_s, config.drop_penalty

    def thunk():
        if randomized:
            from cranebench.gym_env import CraneGraspGymEnv
            from cranebench.randomization import DomainRandomization

            env = DomainRandomization(CraneGraspGymEnv(lesson=lesson, **kwargs), randomized, kwargs["perturbations"])
        else:
            from cranebench.env import CraneGraspEnv

            env = CraneGraspEnv(lesson=lesson, **kwargs)
        if time_scale_s:  # first: it scales the env's own success reward, not a shaping term added to it
            from cranebench.rewards import SuccessTimeScale

            env = SuccessTimeScale(env, time_scale_s)
        if grasp_shaping or miss_shaping or enclose_shaping:
            from cranebench.rewards import GraspPotential

            env = GraspPotential(env, grasp_shaping, config.gamma, miss_shaping, enclose_shaping)
        if failure_penalty:
            from cranebench.rewards import FailurePenalty

            env = FailurePenalty(env, failure_penalty)
        if drop_penalty:
            from cranebench.rewards import DropPenalty

            env = DropPenalty(env, drop_penalty)
        if time_limit_s:
            from gymnasium.wrappers import TimeLimit

            from cranebench.observation import ACTION_REPEAT
            from cranebench.physics import TIME_STEP_S

            env = TimeLimit(env, max_episode_steps=max(1, round(time_limit_s / (TIME_STEP_S * ACTION_REPEAT))))
        env.reset(seed=seed)
        return env
    return thunk


def make_vec_env(config: TrainConfig, lesson: int) -> VecEnv:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    randomized = config.randomized()
    thunks = [_make_env(config, config.training_env_kwargs(), randomized, lesson, config.seed * 1000 + i)
              for i in range(config.n_envs)]
    if config.vec_env in ("shared", "inline") and config.n_envs > 1:
        from cranebench.vec_env import SharedMemoryVecEnv

        venv = SharedMemoryVecEnv(thunks, n_workers=config.workers, in_process=config.vec_env == "inline")
    elif config.vec_env == "batched" and config.n_envs > 1:
        from cranebench.vec_env import BatchedSubprocVecEnv

        venv = BatchedSubprocVecEnv(thunks, n_workers=config.workers)
    elif config.vec_env == "subproc" and config.n_envs > 1:
        venv = SubprocVecEnv(thunks, start_method="forkserver")
    else:
        venv = DummyVecEnv(thunks)
    venv.seed(config.seed)
    return VecMonitor(venv)


def run_callbacks(config: TrainConfig, run_dir: Path, state: dict,
                  average: WeightAverage | None = None) -> tuple[CallbackList, RunProgress]:
    """The run's callbacks (`cranebench.callbacks`) over one `RunProgress` restored from `state`;
    with `average`, the weights after each update are added to it and it is saved (and evaluated)
    with every checkpoint."""
    from cranebench.callbacks import RunProgress, training_callbacks

    progress = RunProgress(state)
    eval_env = []

    def log_eval(model, venv, path: Path) -> dict:
        if not eval_env:
            from cranebench.env import CraneGraspEnv

            eval_env.append(CraneGraspEnv(**{**config.env_kwargs(), "log_length_m": 3.0, "lesson_mix": 0.0}))
        result = evaluate_deterministic(model, venv, eval_env[0], config.eval_episodes)
        new = not path.exists()
        with open(path, "a", newline="") as f:
            if new:
                csv.writer(f).writerow(EVAL_COLUMNS)
            csv.writer(f).writerow([int(model.num_timesteps), f"{time.time() - progress.wall0:.1f}",
                                    result["episodes"], f"{result['success_rate']:.4f}",
                                    f"{result['mean_cycle_time_s']:.3f}", f"{result['mean_energy_J']:.1f}"])
        return result

    def evaluate(model, venv) -> bool:
        """Deterministic episodes on the full task; whether they beat every earlier checkpoint."""
        result = log_eval(model, venv, run_dir / EVAL_FILE)
        key = (result["success_rate"], -(result["mean_energy_J"] if config.energy else result["mean_cycle_time_s"]))
        best = state.get("best_eval")
        if best is None or key > tuple(best["key"]):
            state["best_eval"] = {"key": list(key), "steps": int(model.num_timesteps), **result}
            return True
        return False

    save = save_checkpoint
    if average is not None:
        def save(model, run_dir: Path, state: dict) -> None:
            save_checkpoint(model, run_dir, state)
            save_average(model, run_dir, state, average,
                         (lambda m, v: log_eval(m, v, run_dir / AVERAGE_EVAL_FILE)) if config.eval_episodes else None)

    callbacks = training_callbacks(
        progress, run_dir=run_dir, log_path=run_dir / LOG_FILE, name=config.name, total_steps=config.steps,
        advance_success=config.advance_success, window=config.advance_window,
        checkpoint_every=config.checkpoint_every, save=save,
        evaluate=evaluate if config.eval_episodes else None,
        warmup_rollouts=config.value_warmup_rollouts, steps_per_rollout=config.n_steps * config.n_envs,
        update_threads=config.update_threads, average=average,
        std_anneal=(math.ceil(config.std_anneal_from * config.steps), config.std_final)
        if config.std_anneal_from < 1 else None,
        # The soup stage's branch: the run stops there, its learning rate decaying over `steps` still.
        branch=config.branch_due if config.souped else None)
    return callbacks, progress


class _ResumableCSVOutputFormat:
    """SB3's CSV output, continuing an existing file (a resume) instead of truncating it."""

    def __new__(cls, filename: Path):
        from stable_baselines3.common.logger import CSVOutputFormat

        filename = Path(filename)
        if not (filename.exists() and filename.stat().st_size):
            return CSVOutputFormat(str(filename))
        out = CSVOutputFormat.__new__(CSVOutputFormat)
        out.file = open(filename, "r+")
        header = out.file.readline().rstrip("\n")
        out.keys = header.split(",") if header else []
        out.separator, out.quotechar = ",", '"'
        out.file.seek(0, os.SEEK_END)
        return out


def sb3_logger(config: TrainConfig, run_dir: Path) -> Logger:
    """SB3's logger for a run: `sb3_log.csv` in the run folder, and TensorBoard events under
    `config.tensorboard / config.name` when set."""
    from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

    formats = [_ResumableCSVOutputFormat(Path(run_dir) / SB3_LOG_FILE)]
    if config.tensorboard:
        folder = Path(config.tensorboard) / config.name
        folder.mkdir(parents=True, exist_ok=True)
        formats.append(TensorBoardOutputFormat(str(folder)))
    return Logger(folder=str(run_dir), output_formats=formats)


def evaluate_deterministic(model: PPO, venv: VecNormalize, env: CraneGraspEnv, episodes: int) -> dict:
    """Success, cycle time and energy of the deterministic policy in `env` (the full task),
    observations normalized by `venv`'s statistics, episodes seeded `cranebench.seeding.checkpoint_seed(i)`."""
    actor = ModelActor(model, venv)
    successes, cycles, energies = 0, [], []
    for i in range(episodes):
        info = run_episode(env, actor, checkpoint_seed(i))
        if info["success"]:
            successes += 1
            cycles.append(info["cycle_time_s"])
            energies.append(info["energy_q1_q4_J"])
    return {"episodes": episodes, "success_rate": successes / episodes,
            "mean_cycle_time_s": float(np.mean(cycles)) if cycles else 0.0,
            "mean_energy_J": float(np.mean(energies)) if energies else 0.0}


def save_checkpoint(model: PPO, run_dir: Path, state: dict) -> None:
    """Write model, normalization statistics and counters; each file atomically."""
    with atomic_path(run_dir / MODEL_FILE) as tmp:
        model.save(tmp)
    with atomic_path(run_dir / NORM_FILE) as tmp:
        model.get_env().save(tmp)
    _write_json(run_dir / STATE_FILE, state)


def save_average(model: PPO, run_dir: Path, state: dict, average: WeightAverage, evaluate=None) -> None:
    """Write `average`'s running sum (`average.pt`) and, once it holds weights, the averaged policy
    as a policy folder in `average/` (its model, the run's current observation statistics, and the
    counters with what was averaged); `evaluate(model, venv)` then runs on the averaged weights.
    The model's own weights are restored before this returns."""
    average.save(run_dir / AVERAGE_FILE)
    if not average.count:
        return
    venv = model.get_env()
    own = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    model.policy.load_state_dict(average.state_for(venv.obs_rms, venv.epsilon, own))
    try:
        out = run_dir / AVERAGE_DIR
        out.mkdir(exist_ok=True)
        with atomic_path(out / MODEL_FILE) as tmp:
            model.save(tmp)
        with atomic_path(out / NORM_FILE) as tmp:
            venv.save(tmp)
        _write_json(out / STATE_FILE, {**state, "averaged": {
            "updates": average.count, "from_step": average.start_step, "first_step": average.first_step,
            "last_step": average.last_step}})
        if evaluate is not None:
            evaluate(model, venv)
    finally:
        model.policy.load_state_dict(own)


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, default=float) + "\n")


def linear_schedule(initial: float) -> Callable[[float], float]:
    return lambda progress_remaining: progress_remaining * initial


def config_with_overrides(base: TrainConfig, path: Path | None = None, sets: list[str] = ()) -> TrainConfig:
    """`base` updated from a TOML file of TrainConfig fields, then from `key=value` strings."""
    import tomllib

    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    updates: dict = {}
    if path is not None:
        try:
            updates.update(tomllib.loads(Path(path).read_text()))
        except FileNotFoundError:
            raise ValueError(f"config file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: malformed TOML: {exc}") from None
    for item in sets:
        try:
            key, value = split_pair(item)
        except ValueError:
            raise ValueError(f"--set takes key=value, got {item!r}") from None
        updates[key] = value
    typed = {}
    for key, value in updates.items():
        if key not in fields:
            raise ValueError(f"unknown training setting {key!r}; valid: {', '.join(fields)}")
        default = getattr(base, key)
        try:
            if key in ("perturb", "randomize"):  # specs hold commas: one spec a string, or a list of them
                typed[key] = tuple(str(v) for v in (value if isinstance(value, list) else [value]))
            else:
                typed[key] = coerce(value, default)
        except ValueError:
            raise ValueError(f"training setting {key} must be a {type(default).__name__}, got {value!r}") from None
    return dataclasses.replace(base, **typed)


class RunFinished(Exception):
    """A resume with nothing to do: the run already has the steps asked for (nothing is written)."""


def check_resumable(run_dir: Path, steps: int) -> None:
    """Refuse a resume that would write a shipped policy (ValueError), or that has nothing to do
    (RunFinished); both before anything is written."""
    from cranebench.policies import shipped_policy

    run_dir = Path(run_dir)
    if shipped_policy(run_dir):
        raise ValueError(f"{run_dir} is a policy shipped with the repository and a resume never writes it; "
                         "train your own run with --name NAME (and --policies-dir DIR)")
    if not (run_dir / STATE_FILE).exists():
        raise FileNotFoundError(f"no checkpoint to resume in {run_dir}")
    done = int(json.loads((run_dir / STATE_FILE).read_text())["steps"])
    meta = json.loads((run_dir / META_FILE).read_text()) if (run_dir / META_FILE).exists() else {}
    if meta.get("finished") and meta.get("soup"):
        raise RunFinished(f"{run_dir} is a finished run: it trained to {done:,} steps and its soup stage made "
                          f"{run_dir / 'soup'}; nothing to do")
    # A run that reached `steps` before its branch was due branched there: its soup stage is still to do.
    branched_at_end = (run_dir / CONFIG_FILE).exists() and saved_config(run_dir).souped and not meta.get("soup")
    if done >= steps and not branched_at_end:
        what = "a finished run" if meta.get("finished") else "a run"
        raise RunFinished(f"{run_dir} is {what} of {done:,} steps, at or beyond the {steps:,} asked; nothing to do "
                          f"(pass --steps above {done:,} to train it further)")


# The settings that decide how a run executes, not what it trains: a resume may change them.
VEC_ENVS = ("batched", "shared", "inline", "subproc", "dummy")  # TrainConfig.vec_env
EXECUTION_SETTINGS = ("vec_env", "workers", "update_threads", "device", "tensorboard")
# Settings that choose what a run writes beside its training, not what it trains: a resume may
# change them too (`average_from`: a run resumed past its new start averages from the resume on).
OUTPUT_SETTINGS = ("average_from",)
# Settings that change only the updates after a step of the run (`tail_start`): a resume may change
# them while the run is before both the old and the new start, since until then they have not acted.
TAIL_SETTINGS = ("std_anneal_from", "std_final", "soup_from", "soup_settle")


def tail_start(config: TrainConfig) -> int:
    """The first step at which `config`'s TAIL_SETTINGS act (past `config.steps`: never); the soup
    stage acts on the steps after `soup_from`."""
    anneal = math.ceil(config.std_anneal_from * config.steps) if config.std_anneal_from < 1 else config.steps + 1
    return min(anneal, config.soup_from + 1) if config.souped else anneal


def tail_changes(saved: TrainConfig, config: TrainConfig, done: int) -> list[str]:
    """The TAIL_SETTINGS that `config` changes from `saved` although a run at step `done` is past
    the start of either (so those changes a resume refuses), both measured on `config.steps`."""
    changed = [k for k in TAIL_SETTINGS if getattr(saved, k) != getattr(config, k)]
    acted = done >= min(tail_start(dataclasses.replace(saved, steps=config.steps)), tail_start(config))
    return changed if acted else []


# Options of `cranebench train` that set a field; every other field is set with --set FIELD=VALUE.
_TRAIN_OPTIONS = {"name": "--name", "seed": "--seed", "steps": "--steps", "n_envs": "--envs",
                  "vec_env": "--vec-env", "workers": "--workers"}
_NOT_RECIPE = ("tensorboard",)  # where the logs also go, not how the policy trains


def lean_rollout_forward(policy) -> bool:
    """Give a plain Gaussian `ActorCriticPolicy` a forward pass (the one PPO's rollout calls for
    every step of all envs) with the same operations on the same modules, so the same actions,
    values and log probabilities bit for bit (`tests/test_training.py`), without building a
    `torch.distributions.Normal` and validating its arguments at every step: 482 against 330 us for
    16 rows on this machine, a third of the learner's forward. Other policies keep SB3's. The
    instance's own attribute, so saved models name SB3's class. Whether it was installed."""
    import math

    import torch
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy

    if (type(policy) is not ActorCriticPolicy or type(policy.action_dist) is not DiagGaussianDistribution
            or not policy.share_features_extractor or policy.squash_output):
        return False
    shape = (-1, *policy.action_space.shape)
    log_sqrt_2pi = math.log(math.sqrt(2 * math.pi))
    extract, policy_net, value_net = policy.extract_features, policy.mlp_extractor.policy_net, policy.mlp_extractor.value_net
    action_net, value_head = policy.action_net, policy.value_net

    def forward(obs: torch.Tensor, deterministic: bool = False):
        # ActorCriticPolicy.forward, DiagGaussianDistribution and torch's Normal, inlined in order.
        features = extract(obs)
        latent_pi, latent_vf = policy_net(features), value_net(features)
        values = value_head(latent_vf)
        mean = action_net(latent_pi)
        std = torch.ones_like(mean) * policy.log_std.exp()
        actions = mean if deterministic else mean + torch.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_() * std
        log_prob = (-((actions - mean) ** 2) / (2 * std**2) - std.log() - log_sqrt_2pi).sum(dim=1)
        return actions.reshape(shape), values, log_prob

    policy.forward = forward
    return True


def reproduce_command(config: TrainConfig, policies_dir: Path | str = "checkpoints") -> str:
    """The `cranebench train` command that trains `config` from scratch: its name, seed and steps,
    and every setting that differs from today's defaults (so it stays true when defaults change)."""
    import shlex

    default = TrainConfig()
    parts = ["cranebench", "train", *(["--energy"] if config.energy else [])]
    parts += ["--name", config.name, "--seed", str(config.seed), "--steps", str(config.steps)]
    for field in dataclasses.fields(TrainConfig):
        key, value = field.name, getattr(config, field.name)
        if key in ("name", "seed", "steps", "energy", *_NOT_RECIPE) or value == getattr(default, key):
            continue
        if key in ("perturb", "randomize"):
            for spec in value:
                parts += [f"--{key}", spec]
        elif key in _TRAIN_OPTIONS:
            parts += [_TRAIN_OPTIONS[key], str(value)]
        else:
            text = (",".join(map(str, value)) if isinstance(value, tuple)
                    else str(value).lower() if isinstance(value, bool) else str(value))
            parts += ["--set", f"{key}={text}"]
    parts += ["--policies-dir", str(policies_dir)]
    return " ".join(shlex.quote(p) for p in parts)


def first_step_at_lesson(log_path: Path, lesson: int, default: int) -> int:
    """The agent step at the end of the first rollout that `log_path` (a run's train_log.csv, from
    before checkpoints recorded the step of the last lesson) logs at `lesson`; `default` if none."""
    if Path(log_path).exists():
        with open(log_path, newline="") as f:
            for row in csv.DictReader(f):
                if int(row["lesson"]) == lesson:
                    return int(row["steps"])
    return default


def saved_config(run_dir: Path) -> TrainConfig:
    """The configuration a run in `run_dir` was started with."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"no training run to resume in {run_dir} (no {CONFIG_FILE})")
    raw = json.loads(path.read_text())["config"]
    raw["net_arch"] = tuple(raw["net_arch"])
    raw["perturb"] = tuple(raw.get("perturb", ()))
    raw["randomize"] = tuple(raw.get("randomize", ()))
    # Runs from before the soup stage: those of more steps than its default branch trained without one.
    raw.setdefault("soup_from", TrainConfig.soup_from if raw["steps"] <= TrainConfig.soup_from else 0)
    config = TrainConfig(**raw)
    if "soup_settle" not in raw and config.souped:  # runs from before it branched at soup_from, whatever the lesson
        config = dataclasses.replace(config, soup_settle=0)
    return config


def train(config: TrainConfig, policies_dir: Path = RUNS_DIR, resume: bool = False,
          command: str | None = None) -> Path:
    """Train (or resume) a policy into `policies_dir / config.name` and return that folder: the
    curriculum to where `config.branch_due`, then, with `config.souped`, the soup stage
    (`cranebench.soup`), whose policy is the folder's `soup/`.

    With `resume`, the run continues from its checkpoint with its saved settings; only
    `config.steps` (the total) and the settings a resume may change are taken from `config`.
    """
    from cranebench.env import CraneGraspEnv

    config.validate()
    run_dir = Path(policies_dir) / config.name
    commands = [command]
    if resume:
        check_resumable(run_dir, config.steps)
        old = json.loads((run_dir / CONFIG_FILE).read_text()) if (run_dir / CONFIG_FILE).exists() else {}
        commands = [*old.get("commands", [old.get("command")]), command]  # the history, the original first
        command = old.get("command", command)
        saved = saved_config(run_dir)
        state = json.loads((run_dir / STATE_FILE).read_text())
        if "last_lesson_step" not in state and state["lesson"] == state["n_lessons"] - 1:
            state["last_lesson_step"] = first_step_at_lesson(run_dir / LOG_FILE, state["lesson"], int(state["steps"]))
        refused = tail_changes(saved, config, int(state["steps"]))
        from cranebench.soup import STAGES_DIR

        if config.soup_from != saved.soup_from and (run_dir / STAGES_DIR).exists():
            refused = sorted({*refused, "soup_from"})  # its stages were fine-tuned from the old branch's weights
        if refused:
            raise ValueError(f"--resume cannot change {', '.join(refused)}: the run, at {int(state['steps']):,} steps, "
                             "is past the step where they act (they may change on a resume before it)")
        config = dataclasses.replace(saved, steps=config.steps, tensorboard=config.tensorboard or saved.tensorboard,
                                     **{k: getattr(config, k) for k in (*EXECUTION_SETTINGS, *OUTPUT_SETTINGS,
                                                                        *TAIL_SETTINGS) if k != "tensorboard"})
        config.validate()
    else:
        if (run_dir / MODEL_FILE).exists():
            raise FileExistsError(f"{run_dir} already holds a policy; pass --resume or pick another --name")
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = CraneGraspEnv(**config.env_kwargs())
        lessons = probe.lessons
        state = {"steps": 0, "episodes": 0, "lesson": config.start_lesson, "n_lessons": len(lessons),
                 "plane_heights": [l.plane_height_m for l in lessons], "wall_time_s": 0.0,
                 **({"last_lesson_step": 0} if config.start_lesson == len(lessons) - 1 else {})}
        with open(run_dir / LOG_FILE, "w", newline="") as f:
            csv.writer(f).writerow(LOG_COLUMNS)
        if config.eval_episodes:
            with open(run_dir / EVAL_FILE, "w", newline="") as f:
                csv.writer(f).writerow(EVAL_COLUMNS)
    _write_json(run_dir / CONFIG_FILE, {"config": dataclasses.asdict(config), "command": command,
                                        "commands": commands,
                                        "reproduce": reproduce_command(config, policies_dir),
                                        "version": __version__,
                                        "perturbations": [p.spec_string() for p in config.perturbations()],
                                        "randomized": [f"{p.name}={p.low:g}:{p.high:g}" for p in config.randomized()]})
    if not config.branch_due(int(state["steps"]), state.get("last_lesson_step")):
        _train_run(config, run_dir, resume, state)
    return _soup_stage(config, run_dir) if config.souped else run_dir


def _train_run(config: TrainConfig, run_dir: Path, resume: bool, state: dict) -> None:
    """`train`'s own run, from `state` (its checkpoint's, or a new run's) to where `config.branch_due`."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    venv = make_vec_env(config, state["lesson"])
    if resume:
        venv = VecNormalize.load(str(run_dir / NORM_FILE), venv)
        venv.training = True
        model = PPO.load(run_dir / MODEL_FILE, env=venv, device=config.device)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=config.gamma, clip_reward=config.clip_reward)
        model = PPO(
            "MlpPolicy", venv, learning_rate=linear_schedule(config.learning_rate),
            n_steps=config.n_steps, batch_size=config.batch_size, n_epochs=config.n_epochs,
            gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip_range,
            ent_coef=config.ent_coef, seed=config.seed, device=config.device, verbose=0,
            target_kl=config.target_kl or None, tensorboard_log=config.tensorboard or None,
            use_sde=config.use_sde, sde_sample_freq=config.sde_sample_freq,
            policy_kwargs={"net_arch": list(config.net_arch), "activation_fn": torch.nn.ReLU,
                           "log_std_init": config.log_std_init},
        )
        if config.init in ("scripted", "policy"):
            _clone_demonstrator(config, model, venv, state["lesson"], run_dir)
        elif config.init == "weights":
            _load_weights(config, model, venv, run_dir)
    lean_rollout_forward(model.policy)
    model.set_logger(sb3_logger(config, run_dir))
    average = None
    if config.average_from < 1:
        from cranebench.averaging import WeightAverage

        average = WeightAverage.load(run_dir / AVERAGE_FILE, math.ceil(config.average_from * config.steps))
    callback, progress = run_callbacks(config, run_dir, state, average)
    interrupted = False

    def _stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        remaining = config.steps - model.num_timesteps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=False,
                        progress_bar=False)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        # The last checkpoint is written whole: a SIGTERM or Ctrl-C while it is written (a second one,
        # or a scheduler's repeat) is held until it is, then stops the run as the first would.
        held = []
        signal.signal(signal.SIGTERM, lambda signum, frame: held.append(signum))
        previous_int = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
        try:
            final = progress.state() if getattr(callback, "model", None) is not None else state
            if model.logger.name_to_value:  # the last update's losses, recorded after the last dump
                model.logger.record("time/total_timesteps", model.num_timesteps)
                model.logger.dump(model.num_timesteps)
            model.logger.close()
            save_checkpoint(model, run_dir, final)
            if average is not None:
                average.add(model.policy.state_dict(), venv.obs_rms, venv.epsilon, model.num_timesteps, model._n_updates)
                save_average(model, run_dir, final, average)
            _write_json(run_dir / META_FILE, {
                "steps": final["steps"], "wall_time_s": final["wall_time_s"], "episodes": final["episodes"],
                "final_lesson": final["lesson"], "n_lessons": final["n_lessons"],
                "finished": not interrupted and not config.souped and final["steps"] >= config.steps,
                "version": __version__, "energy": config.energy, "seed": config.seed, "init": config.init,
                "demo_samples": _demo_samples(run_dir),
            })
            venv.close()
        finally:
            signal.signal(signal.SIGTERM, previous)
            signal.signal(signal.SIGINT, previous_int)
    if interrupted or held:
        raise KeyboardInterrupt


def _soup_stage(config: TrainConfig, run_dir: Path) -> Path:
    """The soup stage of the run in `run_dir` (`cranebench.soup.run_stage`), then its metadata: the
    steps and wall time of the run and its stages together, and the soup's folder."""
    from cranebench.soup import SOUP_DIR, run_stage

    soup = run_stage(config, run_dir)
    # The run at its branch is its checkpoint's (metadata.json may predate it, if the run was killed there).
    meta = json.loads((run_dir / META_FILE).read_text()) if (run_dir / META_FILE).exists() else {}
    state = json.loads((run_dir / STATE_FILE).read_text())
    run_steps, run_wall = int(state["steps"]), float(state["wall_time_s"])
    meta.update({
        "episodes": state["episodes"], "final_lesson": state["lesson"], "n_lessons": state["n_lessons"],
        "version": __version__, "energy": config.energy, "seed": config.seed, "init": config.init,
        "demo_samples": _demo_samples(run_dir)})
    meta.update({
        "steps": run_steps + sum(s["steps"] for s in soup["stages"]),
        "wall_time_s": run_wall + sum(s["wall_time_s"] for s in soup["stages"]),
        "run_steps": run_steps, "run_wall_time_s": run_wall, "finished": True,
        "soup": {"folder": str(run_dir / SOUP_DIR), "selected": soup["selected"], "stages": soup["stages"]},
    })
    _write_json(run_dir / META_FILE, meta)
    return run_dir


def _demo_samples(run_dir: Path) -> int:
    path = run_dir / DEMO_FILE
    return int(json.loads(path.read_text())["samples"]) if path.exists() else 0


def _check_weights(config: TrainConfig, ref) -> None:
    """Refuse (ValueError) an init=weights run whose network the demonstrator's weights do not fit."""
    from cranebench.observation import FRAME_SIZE
    from cranebench.policies import _load_sb3_policy

    policy = _load_sb3_policy(ref.model_path)
    if policy is None:
        raise ValueError(f"init=weights: {config.demo_policy!r} is not a plain SB3 actor-critic policy; "
                         "use init=policy to clone it instead")
    theirs = (tuple(policy.observation_space.shape), tuple(policy.net_arch), bool(policy.use_sde))
    ours = ((config.n_stack * FRAME_SIZE,), tuple(config.net_arch), config.use_sde)
    if theirs != ours:
        raise ValueError(f"init=weights: {config.demo_policy!r} has observations {theirs[0]}, net_arch "
                         f"{list(theirs[1])} and use_sde={theirs[2]}; this run needs the same (it has "
                         f"{ours[0]}, {list(ours[1])}, use_sde={ours[2]}): set n_stack, net_arch and use_sde to match")


def _load_weights(config: TrainConfig, model, venv, run_dir: Path) -> None:
    """Start `model` from `demo_policy`'s network (actor, critic, log std) and `venv` from its
    observation statistics; the return statistics start afresh (this run's reward may differ).
    Checked to fit by `TrainConfig.validate`."""
    import pickle

    import torch

    from cranebench.policies import _load_sb3_policy, resolve

    ref = resolve(config.demo_policy)
    policy = _load_sb3_policy(ref.model_path)
    model.policy.load_state_dict(policy.state_dict())
    if config.reset_log_std:
        with torch.no_grad():
            model.policy.log_std.fill_(config.log_std_init)
    with open(ref.norm_path, "rb") as f:
        source = pickle.load(f)
    venv.obs_rms = source.obs_rms.copy()
    if config.aim_depth_m:
        aim_deeper(model.policy, venv, config.n_stack, config.aim_depth_m)
    _write_json(run_dir / DEMO_FILE, {"policy": config.demo_policy, "policy_sha256": ref.sha256, "init": "weights",
                                      "samples": 0, "obs_count": float(source.obs_rms.count),
                                      "aim_depth_m": config.aim_depth_m})


def _first_layers(policy) -> tuple:
    """The layers of `policy`'s actor and critic that read the normalized observation."""
    return policy.mlp_extractor.policy_net[0], policy.mlp_extractor.value_net[0]


def aim_deeper(policy, venv, n_stack: int, depth_m: float) -> None:
    """Shift the first layer of `policy`'s actor and critic so that, on observations normalized by
    `venv`'s statistics, they act as before on the same observation with the log `depth_m` lower:
    `log_z - depth_m` and `tip_dz + depth_m` in each of the `n_stack` frames. Exact wherever the
    shifted input is not clipped by the normalization (`clip_obs`, 10 standard deviations)."""
    import torch

    from cranebench.observation import COLUMN_NAMES, FRAME_SIZE

    raw = np.zeros(n_stack * FRAME_SIZE)
    for k in range(n_stack):
        raw[k * FRAME_SIZE + COLUMN_NAMES.index("log_z")] = -depth_m
        raw[k * FRAME_SIZE + COLUMN_NAMES.index("tip_dz")] = depth_m
    shift = torch.as_tensor(raw / np.sqrt(venv.obs_rms.var + venv.epsilon), dtype=torch.float32)
    with torch.no_grad():
        for first in _first_layers(policy):
            first.bias += first.weight @ shift


def yaw_turn(yaw_rad: float, n_stack: int) -> np.ndarray:
    """The linear map of a raw observation (`n_stack` frames) that turns the observed log by `yaw_rad`
    about the vertical, as `orientation-noise` with that offset does: its quaternion (w, x, y, z)
    left-multiplied by (cos(yaw/2), 0, 0, sin(yaw/2)), and the derived (sin, cos) of twice the
    grapple-to-log yaw turned by -2 yaw. Exact while the turned quaternion keeps w >= 0 (a log
    yaw within +-180 deg less the turn; the env keeps w >= 0 by flipping the sign)."""
    from cranebench.observation import COLUMN_NAMES, FRAME_SIZE

    c, s = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    quat = np.array([[c, 0.0, 0.0, -s], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [s, 0.0, 0.0, c]])
    c2, s2 = math.cos(2 * yaw_rad), math.sin(2 * yaw_rad)
    yaw = np.array([[c2, -s2], [s2, c2]])  # (sin d, cos d) -> (sin(d - 2 yaw), cos(d - 2 yaw))
    q0, y0 = COLUMN_NAMES.index("log_qw"), COLUMN_NAMES.index("yaw_sin")
    turn = np.eye(n_stack * FRAME_SIZE)
    for k in range(n_stack):
        qa, ya = k * FRAME_SIZE + q0, k * FRAME_SIZE + y0
        turn[qa:qa + 4, qa:qa + 4] = quat
        turn[ya:ya + 2, ya:ya + 2] = yaw
    return turn


def aim_yaw(policy, venv, n_stack: int, yaw_rad: float) -> None:
    """Re-express the first layer of `policy`'s actor and critic so that, on observations normalized
    by `venv`'s statistics, they act as before on the same observation with the log seen turned by
    `yaw_rad` (`yaw_turn`): for a first layer W n + b on n = (x - m) / s, W S^-1 T S and
    b + W S^-1 (T - I) m. Exact wherever neither input is clipped by the normalization."""
    import torch

    s = np.sqrt(venv.obs_rms.var + venv.epsilon)
    turn = yaw_turn(yaw_rad, n_stack)
    scaled = torch.as_tensor(turn * s[None, :] / s[:, None])  # S^-1 T S
    offset = torch.as_tensor((turn @ venv.obs_rms.mean - venv.obs_rms.mean) / s)  # S^-1 (T - I) m
    with torch.no_grad():
        for first in _first_layers(policy):
            w = first.weight.double()
            first.bias += (w @ offset).to(first.bias.dtype)
            first.weight.copy_((w @ scaled).to(first.weight.dtype))


def _clone_demonstrator(config: TrainConfig, model, venv, lesson: int, run_dir: Path) -> None:
    from cranebench import demonstrations

    t0 = time.time()
    expert = ref = None
    if config.init == "policy":  # validated a trained policy (`TrainConfig.validate`)
        from cranebench.episodes import SlotActor
        from cranebench.policies import BatchActor, resolve

        ref = resolve(config.demo_policy)
        expert = SlotActor(BatchActor(ref))
    demos = demonstrations.collect(config.training_env_kwargs(), lesson, config.demo_episodes, config.seed, show=True,
                                   profile=config.demo_profile, expert=expert)
    demonstrations.fit_normalizer(venv, demos)
    mse = demonstrations.behaviour_clone(model, venv, demos, config.bc_epochs, config.seed, show=True)
    _write_json(run_dir / DEMO_FILE, {
        "episodes": demos.episodes, "expert_successes": demos.successes, "samples": len(demos.obs),
        "noise_levels": demonstrations.NOISE_LEVELS, "bc_epochs": config.bc_epochs, "final_mse": mse,
        "lesson": lesson, "wall_time_s": time.time() - t0,
        **({"profile": config.demo_profile} if expert is None else
           {"policy": config.demo_policy, "policy_sha256": ref.sha256}),
    })


def train_or_resume(config: TrainConfig, policies_dir: Path = RUNS_DIR, command: str | None = None) -> Path:
    """Train `config`, or continue it from its checkpoint if one exists (a retried task resumes)."""
    run_dir = Path(policies_dir) / config.name
    resume = (run_dir / STATE_FILE).exists()
    if resume:  # the run's own tail settings (a run from before `soup_from` existed has its own)
        saved = saved_config(run_dir)
        config = dataclasses.replace(config, **{k: getattr(saved, k) for k in TAIL_SETTINGS})
    try:
        return train(config, policies_dir=policies_dir, resume=resume, command=command)
    except RunFinished:  # already done: nothing to train, nothing written
        return Path(policies_dir) / config.name


def train_seeds(config: TrainConfig, seeds: list[int], policies_dir: Path = RUNS_DIR, backend: str = "local",
                address: str | None = None, command: str | None = None) -> list[Path]:
    """One run per seed, named `<name>-seed<S>`: in turn locally, or as parallel Ray tasks."""
    configs = [dataclasses.replace(config, seed=s, name=f"{config.name}-seed{s}") for s in seeds]
    if backend == "local":
        return [train_or_resume(c, policies_dir, command) for c in configs]
    if backend != "ray":
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    import ray

    from cranebench.evaluation import ray_init

    ray_init(address)
    task = ray.remote(num_cpus=1, max_retries=3)(train_or_resume)
    policies_dir = Path(policies_dir).resolve()  # workers share the driver's file system
    # One core per task: its envs in-process and its update on one thread (the run's config says so).
    one_core = {"vec_env": "dummy", "update_threads": 1}
    return ray.get([task.remote(dataclasses.replace(c, **one_core), policies_dir, command) for c in configs])
