"""Training throughput: agent steps/s of `cranebench train` beside SB3's PPO on a trivial env.

The trivial env has the same observation and action shapes and costs nothing to step, so PPO on
it, with the same network, rollout and update settings, is the ceiling for any env on this
machine. Target (training issue): at least 2,500 agent steps/s.

    python benchmarks/train_throughput.py [--steps 40960] [--vec-env dummy subproc batched]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

from cranebench.training import TrainConfig, train


class Trivial(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (200,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return np.zeros(200, np.float32), {}

    def step(self, action):
        self._t += 1
        return np.zeros(200, np.float32), 0.0, False, self._t >= 200, {}


def ceiling(config: TrainConfig, steps: int) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    venv = VecNormalize(DummyVecEnv([Trivial for _ in range(config.n_envs)]), gamma=config.gamma)
    model = PPO("MlpPolicy", venv, n_steps=config.n_steps, batch_size=config.batch_size,
                n_epochs=config.n_epochs, policy_kwargs={"net_arch": list(config.net_arch),
                                                         "activation_fn": torch.nn.ReLU}, device="cpu")
    t0 = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - t0)


def ours(config: TrainConfig) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train(config, policies_dir=tmp)
        return config.steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40_960)
    parser.add_argument("--vec-env", nargs="+", default=["dummy", "subproc", "batched"])
    args = parser.parse_args()
    base = TrainConfig(name="bench", steps=args.steps, checkpoint_every=10**12)
    top = ceiling(base, args.steps)
    print(f"SB3 PPO on a trivial env (ceiling):     {top:8.0f} agent steps/s")
    for vec in args.vec_env:
        from dataclasses import replace

        rate = ours(replace(base, vec_env=vec))
        print(f"cranebench train, {vec:8s} vec env:    {rate:8.0f} agent steps/s  "
              f"({rate / top:.2f} x ceiling; target >= 2,500 steps/s)")


if __name__ == "__main__":
    main()
