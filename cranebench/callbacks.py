"""The training run's SB3 callbacks, one job each, joined by `CallbackList` (`training_callbacks`).

They share one `RunProgress`: the counters that a checkpoint records and a resume restores.
Order matters within a step: episodes are counted first, then the curriculum advances, then a
checkpoint records both.
"""

from __future__ import annotations

import csv
import shutil
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from cranebench.store import atomic_path


class RunProgress:
    """Counters of a training run, restored from and saved to its checkpoint state."""

    def __init__(self, state: dict):
        self.saved = state  # the checkpoint state this run started from (best_eval is kept in it)
        self.steps = int(state["steps"])
        self.episodes = int(state["episodes"])
        self.lesson = int(state["lesson"])
        self.n_lessons = int(state["n_lessons"])
        self.plane = state["plane_heights"]
        self.wall0 = time.time() - state["wall_time_s"]
        self.recent = deque(maxlen=100)
        self.reasons = deque(maxlen=100)
        self.returns = deque(maxlen=100)
        self.energies = deque(maxlen=100)
        self.anneal_std0 = state.get("anneal_std0")  # each action dimension's std where annealing began
        self.last_lesson_step = state.get("last_lesson_step")  # the step at which the last lesson was reached

    def rate_of(self, reason: str) -> float:
        return float(np.mean([r == reason for r in self.reasons])) if self.reasons else 0.0

    def state(self) -> dict:
        return {
            "steps": self.steps, "episodes": self.episodes, "lesson": self.lesson,
            "n_lessons": self.n_lessons, "plane_heights": self.plane,
            "wall_time_s": time.time() - self.wall0,
            "success_rate": float(np.mean(self.recent)) if self.recent else 0.0,
            "mean_return": float(np.mean(self.returns)) if self.returns else 0.0,
            "mean_energy_J": float(np.mean(self.energies)) if self.energies else 0.0,
            **({"best_eval": self.saved["best_eval"]} if "best_eval" in self.saved else {}),
            **({"anneal_std0": self.anneal_std0} if self.anneal_std0 is not None else {}),
            **({"last_lesson_step": self.last_lesson_step} if self.last_lesson_step is not None else {}),
        }


def _finished(locals_: dict):
    """(info) of every environment whose episode ended at this step."""
    return [info for done, info in zip(locals_["dones"], locals_["infos"]) if done]


class EpisodeStatsCallback(BaseCallback):
    """Counts finished episodes: success, termination, return and energy of the last 100."""

    def __init__(self, progress: RunProgress):
        super().__init__()
        self.progress = progress

    def _on_step(self) -> bool:
        p = self.progress
        p.steps = int(self.num_timesteps)
        for info in _finished(self.locals):
            p.episodes += 1
            ok = bool(info.get("success", False))
            p.recent.append(ok)
            # A training time limit (`train_time_limit_s`, gymnasium's TimeLimit) ends an episode
            # that the env has not ended: a timeout too.
            p.reasons.append(info.get("termination") or ("timeout" if info.get("TimeLimit.truncated") else ""))
            if "episode" in info:
                p.returns.append(info["episode"]["r"])
            if ok:
                p.energies.append(info["energy_q1_q4_J"])
        return True


class CurriculumCallback(BaseCallback):
    """The curriculum (paper, sec. III-D): the lesson advances when success over a block of
    `window` episodes of the current lesson reaches `advance_success` (paper: 30% of 20).

    Blocks are consecutive, not sliding, so a lesson is not passed by a lucky streak; rehearsed
    episodes of other lessons (`lesson_mix`) do not count.
    """

    def __init__(self, progress: RunProgress, advance_success: float, window: int):
        super().__init__()
        self.progress = progress
        self.advance_success = advance_success
        self.window = deque(maxlen=window)

    def _on_step(self) -> bool:
        p = self.progress
        for info in _finished(self.locals):
            if info.get("lesson") == p.lesson:
                self.window.append(bool(info.get("success", False)))
        if len(self.window) == self.window.maxlen:
            passed = np.mean(self.window) >= self.advance_success
            self.window.clear()
            if passed and p.lesson < p.n_lessons - 1:
                p.lesson += 1
                self.training_env.env_method("set_lesson", p.lesson)
                if p.lesson == p.n_lessons - 1:
                    p.last_lesson_step = int(self.num_timesteps)
        return True


class CheckpointCallback(BaseCallback):
    """Every `every` steps: evaluate deterministically (if `evaluate`), save the checkpoint, and
    copy it to `best/` when its evaluation beats every earlier one."""

    def __init__(self, progress: RunProgress, run_dir: Path, every: int, save, evaluate=None):
        super().__init__()
        self.progress, self.run_dir, self.every = progress, Path(run_dir), every
        self.save, self.evaluate = save, evaluate
        self.next_checkpoint = (progress.steps // every + 1) * every

    def _on_step(self) -> bool:
        if self.num_timesteps < self.next_checkpoint:
            return True
        from cranebench.artifacts import BEST_DIR, MODEL_FILE, NORM_FILE, STATE_FILE

        self.next_checkpoint += self.every
        best = self.evaluate is not None and self.evaluate(self.model, self.training_env)  # first: the checkpoint records it
        self.save(self.model, self.run_dir, self.progress.state())
        if best:
            best_dir = self.run_dir / BEST_DIR
            best_dir.mkdir(exist_ok=True)
            for name in (MODEL_FILE, NORM_FILE, STATE_FILE):
                with atomic_path(best_dir / name) as tmp:
                    shutil.copyfile(self.run_dir / name, tmp)
        return True


class LogCallback(BaseCallback):
    """A row of `train_log.csv` per rollout, and a progress bar (a line per rollout off a terminal)."""

    def __init__(self, progress: RunProgress, log_path: Path, name: str, total_steps: int):
        super().__init__()
        self.progress, self.log_path, self.name, self.total = progress, Path(log_path), name, total_steps
        self.bar = None

    def _on_training_start(self) -> None:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        p = self.progress
        self.bar = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
            TextColumn("{task.fields[rate]:,.0f} steps/s"),
            TextColumn("lesson {task.fields[lesson]}/{task.fields[last]}"),
            TextColumn("success {task.fields[success]:.0%}"), TimeRemainingColumn(),
            disable=not sys.stdout.isatty(),
        )
        self.bar.start()
        self.task = self.bar.add_task(self.name, total=self.total, completed=self.num_timesteps,
                                      rate=0.0, lesson=p.lesson, last=p.n_lessons - 1, success=0.0)
        self._t_rate = (time.time(), self.num_timesteps)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        p = self.progress
        now = time.time()
        t0, s0 = self._t_rate
        rate = (self.num_timesteps - s0) / max(now - t0, 1e-9)
        self._t_rate = (now, self.num_timesteps)
        p.steps = int(self.num_timesteps)
        row = p.state()
        with open(self.log_path, "a", newline="") as f:
            csv.writer(f).writerow([row["steps"], f"{row['wall_time_s']:.1f}", row["episodes"],
                                    f"{row['success_rate']:.4f}", f"{row['mean_return']:.4f}",
                                    row["lesson"], f"{p.plane[p.lesson]:.2f}", f"{row['mean_energy_J']:.1f}",
                                    *(f"{p.rate_of(r):.4f}" for r in ("limit_force", "bunk_collision", "timeout"))])
        self.bar.update(self.task, completed=self.num_timesteps, rate=rate, lesson=p.lesson, success=row["success_rate"])
        if not sys.stdout.isatty():
            print(f"steps {self.num_timesteps} rate {rate:.0f}/s lesson {p.lesson} "
                  f"success {row['success_rate']:.2f} return {row['mean_return']:.2f}", flush=True)

    def _on_training_end(self) -> None:
        self.bar.stop()


class ValueWarmupCallback(BaseCallback):
    """For the first `rollouts` rollouts, hold the policy (mean and std) while the critic learns
    the cloned policy's returns (demonstration-initialized runs)."""

    def __init__(self, rollouts: int, steps_per_rollout: int):
        super().__init__()
        self.until = rollouts * steps_per_rollout

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        from cranebench.demonstrations import actor_parameters

        hold = self.num_timesteps < self.until
        for p in (*actor_parameters(self.model.policy), self.model.policy.log_std):
            p.requires_grad_(not hold)


class UpdateThreadsCallback(BaseCallback):
    """Torch threads by phase: 1 while the rollout steps the envs (the env workers then want every
    core), `threads` during PPO's update, while the workers wait."""

    def __init__(self, threads: int):
        super().__init__()
        self.threads = threads

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        import torch

        torch.set_num_threads(1)

    def _on_rollout_end(self) -> None:
        import torch

        torch.set_num_threads(self.threads)

    def _on_training_end(self) -> None:
        import torch

        torch.set_num_threads(1)


class AverageCallback(BaseCallback):
    """Add the weights after each PPO update to a `cranebench.averaging.WeightAverage` (at the start
    of the next rollout, and the last update's at the end of training, which `train` adds)."""

    def __init__(self, average):
        super().__init__()
        self.average = average

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        venv = self.model.get_env()
        self.average.add(self.model.policy.state_dict(), venv.obs_rms, venv.epsilon, self.num_timesteps,
                         self.model._n_updates)


class StdAnnealCallback(BaseCallback):
    """Cap the Gaussian policy's std before every rollout from step `start` on: the cap falls
    log-linearly from each action dimension's std at `start` (kept in the run's progress, so a
    resume continues the same schedule) to `final` at the middle of `start`..`total`, and holds
    `final` after. A std already below its cap is left alone; the update may move it, the next
    rollout caps it again (so every rollout samples at most the cap)."""

    def __init__(self, progress: RunProgress, start: int, total: int, final: float):
        super().__init__()
        self.progress, self.start, self.final = progress, start, final
        self.span = max(1, (total - start) // 2)

    def _on_step(self) -> bool:
        return True

    def log_cap(self, steps: int) -> np.ndarray:
        s0 = np.log(np.asarray(self.progress.anneal_std0, dtype=float))
        p = min(1.0, max(0.0, (steps - self.start) / self.span))
        return np.minimum(s0, s0 + (np.log(self.final) - s0) * p)

    def _on_rollout_start(self) -> None:
        import torch

        if self.num_timesteps < self.start:
            return
        log_std = self.model.policy.log_std
        if self.progress.anneal_std0 is None:
            self.progress.anneal_std0 = [float(x) for x in log_std.detach().exp().cpu()]
        with torch.no_grad():
            cap = torch.as_tensor(self.log_cap(self.num_timesteps), dtype=log_std.dtype, device=log_std.device)
            log_std.copy_(torch.minimum(log_std, cap))


class BranchCallback(BaseCallback):
    """End training at the first agent step at which `due(step, step the last lesson was reached)`
    (mid-rollout: the weights are those of the last update before it, the observation statistics
    those at it), whatever PPO's `total_timesteps`."""

    def __init__(self, progress: RunProgress, due: Callable[[int, int | None], bool]):
        super().__init__()
        self.progress, self.due = progress, due

    def _on_step(self) -> bool:
        return not self.due(int(self.num_timesteps), self.progress.last_lesson_step)


def training_callbacks(progress: RunProgress, *, run_dir: Path, log_path: Path, name: str, total_steps: int,
                       advance_success: float, window: int, checkpoint_every: int, save: Callable[[Any, Path, dict], None],
                       evaluate: Callable[[Any, Any], bool] | None = None,
                       warmup_rollouts: int = 0, steps_per_rollout: int = 0, update_threads: int = 1,
                       average=None, std_anneal: tuple[int, float] | None = None,
                       branch: Callable[[int, int | None], bool] | None = None) -> CallbackList:
    """The run's callbacks; `std_anneal` = (start step, final std) adds a `StdAnnealCallback`,
    `branch` a `BranchCallback` (last, so that a checkpoint at that step is written first)."""
    callbacks = [*([AverageCallback(average)] if average is not None else []),
                 *([StdAnnealCallback(progress, std_anneal[0], total_steps, std_anneal[1])] if std_anneal else []),
                 EpisodeStatsCallback(progress), CurriculumCallback(progress, advance_success, window),
                 CheckpointCallback(progress, run_dir, checkpoint_every, save, evaluate),
                 LogCallback(progress, log_path, name, total_steps)]
    if update_threads > 1:
        callbacks.append(UpdateThreadsCallback(update_threads))
    if warmup_rollouts:
        callbacks.append(ValueWarmupCallback(warmup_rollouts, steps_per_rollout))
    if branch is not None:
        callbacks.append(BranchCallback(progress, branch))
    return CallbackList(callbacks)
