"""PPO whose next rollout runs while the update trains on the last one (`--set overlap=true`).

Synchronous PPO alternates: the envs step while the learner waits, then the learner trains while
the envs wait. On this 2-core machine the update is about a fifth of a training step's time
(`benchmarks/train_throughput.py`), so `OverlapPPO` collects rollout k+1 in a thread, acting
with a copy of the weights from before the update on rollout k, while the main thread trains on
rollout k. Each rollout is then one update older than the policy that trains on it (a policy
lag of one rollout); PPO's ratio is taken against the policy that acted, whose log
probabilities the buffer holds, so the clipping bounds how far an update moves from it, as in
asynchronous PPO (Sample Factory, Petrenko et al., ICML 2020, with a lag of a few updates). This
changes the algorithm, not only its speed: a run with `overlap` is not the same trajectory as
one without it.

The thread steps the envs and runs the copy's forward passes; the update's torch ops and the
env workers' `recv` release the GIL, so the two overlap on two cores. The callbacks (the
episode statistics, the curriculum, checkpoints and evaluations, the log) run in the main thread
between updates: each rollout's steps are replayed to them after it is collected, before the
next one starts, so nothing they touch (the envs, the weights) is in use by the other thread.
A lesson advance therefore reaches the envs one rollout later than without overlap.
"""

from __future__ import annotations

import copy
import threading

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.utils import obs_as_tensor

__all__ = ["OverlapPPO"]


class OverlapPPO(PPO):
    """`stable_baselines3.PPO` with rollout and update overlapped (module docstring)."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self._behaviour = copy.deepcopy(self.policy)  # acts in the rollout thread
        self._behaviour.set_training_mode(False)
        self._spare_buffer = RolloutBuffer(self.n_steps, self.observation_space, self.action_space,
                                           device=self.device, gamma=self.gamma, gae_lambda=self.gae_lambda,
                                           n_envs=self.n_envs)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_behaviour", "_spare_buffer"]

    def _collect(self, buffer: RolloutBuffer, steps: list) -> None:
        """Fill `buffer` with `n_steps` decisions of every env, acting with `self._behaviour`;
        append `(num_timesteps, dones, infos)` of each to `steps` for the callbacks."""
        policy, env = self._behaviour, self.env
        buffer.reset()
        if self.use_sde:
            policy.reset_noise(env.num_envs)
        for n in range(self.n_steps):
            if self.use_sde and self.sde_sample_freq > 0 and n % self.sde_sample_freq == 0:
                policy.reset_noise(env.num_envs)
            with th.no_grad():
                actions, values, log_probs = policy(obs_as_tensor(self._last_obs, self.device))
            actions = actions.cpu().numpy()
            clipped = actions
            if isinstance(self.action_space, spaces.Box):
                clipped = np.clip(actions, self.action_space.low, self.action_space.high)
            new_obs, rewards, dones, infos = env.step(clipped)
            self.num_timesteps += env.num_envs
            steps.append((self.num_timesteps, dones, infos))
            self._update_info_buffer(infos, dones)
            for i, done in enumerate(dones):  # a truncated episode bootstraps from its value
                if done and infos[i].get("terminal_observation") is not None and infos[i].get("TimeLimit.truncated"):
                    terminal = policy.obs_to_tensor(infos[i]["terminal_observation"])[0]
                    with th.no_grad():
                        rewards[i] += self.gamma * policy.predict_values(terminal)[0]
            buffer.add(self._last_obs, actions, rewards, self._last_episode_starts, values, log_probs)
            self._last_obs, self._last_episode_starts = new_obs, dones
        with th.no_grad():
            last_values = policy.predict_values(obs_as_tensor(new_obs, self.device))
        buffer.compute_returns_and_advantage(last_values=last_values, dones=dones)

    def _replay(self, callback, steps: list) -> bool:
        """Hand a collected rollout's steps to the callbacks, as SB3's rollout would have."""
        now = self.num_timesteps
        callback.on_rollout_start()
        try:
            for timesteps, dones, infos in steps:
                self.num_timesteps = timesteps
                callback.update_locals({"dones": dones, "infos": infos})
                if not callback.on_step():
                    return False
            callback.on_rollout_end()
        finally:
            self.num_timesteps = now
        return True

    def learn(self, total_timesteps: int, callback=None, log_interval: int = 1, tb_log_name: str = "PPO",
              reset_num_timesteps: bool = True, progress_bar: bool = False):
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name,
                                                      progress_bar)
        callback.on_training_start(locals(), globals())
        self._behaviour.load_state_dict(self.policy.state_dict())
        steps: list = []
        self._collect(self.rollout_buffer, steps)
        iteration = 0
        running = self._replay(callback, steps)
        while running:
            iteration += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            if log_interval is not None and iteration % log_interval == 0:
                self.dump_logs(iteration)
            more = self.num_timesteps < total_timesteps
            steps = []
            thread = None
            if more:  # the next rollout acts with the weights from before this update
                self._behaviour.load_state_dict(self.policy.state_dict())
                thread = threading.Thread(target=self._collect, args=(self._spare_buffer, steps), daemon=True)
                thread.start()
            try:
                self.train()
            finally:
                if thread is not None:
                    thread.join()
            if not more:
                break
            self.rollout_buffer, self._spare_buffer = self._spare_buffer, self.rollout_buffer
            running = self._replay(callback, steps)
        callback.on_training_end()
        return self
