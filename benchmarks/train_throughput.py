"""Training throughput: agent steps/s of `cranebench train` beside SB3's PPO on a trivial env.

The trivial env has the same observation and action shapes and costs nothing to step, so PPO on
it, with the same network, rollout and update settings, is the ceiling for any env on this
machine. Target (training issue): at least 2,500 agent steps/s. For the in-process run it also
times the vec env's step and reset inside the training itself (the same trajectory), and prints
what that split allows on 2 cores at best: 2 / (env time + learner time) per agent step, the rate
of a perfect overlap of env and learner over both cores.

    python benchmarks/train_throughput.py [--steps 81920] [--envs 16] [--vec-env dummy batched shared inline subproc]
                                          [--update-threads 1 2] [--forward lean sb3] [--rounds 1]

`--forward sb3` runs the rollout on SB3's own `ActorCriticPolicy.forward` instead of
`cranebench.training.lean_rollout_forward` (the same numbers, bit for bit), to time what it saves.

Every other setting is `cranebench train`'s default (16 envs x 512 decisions per rollout, batches
of 1,024, 5 epochs; `--envs` keeps the rollout's 8,192 decisions); no checkpoint evaluation.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

from cranebench.env import FRAME_SIZE
from cranebench.training import TrainConfig, train

OBS = 8 * FRAME_SIZE  # 8 stacked frames, as cranebench's env


class Trivial(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return np.zeros(OBS, np.float32), {}

    def step(self, action):
        self._t += 1
        return np.zeros(OBS, np.float32), 0.0, False, self._t >= 200, {}


def _steady(rows: list[tuple[int, float]]) -> float:
    """Steps per second between the first and the last rollout: start-up (imports, env and
    network construction) left out, PPO updates included."""
    if len(rows) < 2:
        raise SystemExit("too few rollouts to time: raise --steps")
    (s0, t0), (s1, t1) = rows[0], rows[-1]
    return (s1 - s0) / (t1 - t0)


def ceiling(config: TrainConfig, steps: int) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

    class Clock(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rows = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.rows.append((self.num_timesteps, time.perf_counter()))

    torch.set_num_threads(1)
    venv = VecNormalize(VecMonitor(DummyVecEnv([Trivial for _ in range(config.n_envs)])), gamma=config.gamma)
    model = PPO("MlpPolicy", venv, n_steps=config.n_steps, batch_size=config.batch_size,
                n_epochs=config.n_epochs, policy_kwargs={"net_arch": list(config.net_arch),
                                                         "activation_fn": torch.nn.ReLU}, device="cpu")
    clock = Clock()
    model.learn(steps, callback=clock)
    return _steady(clock.rows)


def ours(config: TrainConfig, forward: str = "lean") -> tuple[float, float, float]:
    """Steady agent steps/s of `cranebench train`, and the shares of its wall time spent inside the
    vec env's step and reset (the env's work, timed on the run's own trajectory) and inside PPO's
    update."""
    import csv

    from stable_baselines3.common.vec_env import VecEnvWrapper

    import cranebench.training as training

    class Timed(VecEnvWrapper):
        def __init__(self, venv):
            super().__init__(venv)
            self.seconds = 0.0

        def reset(self):
            t = time.perf_counter()
            out = self.venv.reset()
            self.seconds += time.perf_counter() - t
            return out

        def step_async(self, actions):  # the "inline" kind steps its own share here
            t = time.perf_counter()
            self.venv.step_async(actions)
            self.seconds += time.perf_counter() - t

        def step_wait(self):
            t = time.perf_counter()
            out = self.venv.step_wait()
            self.seconds += time.perf_counter() - t
            return out

    from stable_baselines3 import PPO

    timed = []
    make = training.make_vec_env
    update, update_seconds = PPO.train, [0.0]

    def timed_update(self):
        t = time.perf_counter()
        update(self)
        update_seconds[0] += time.perf_counter() - t

    def make_timed(config, lesson):
        timed.append(Timed(make(config, lesson)))
        return timed[-1]

    training.make_vec_env = make_timed
    PPO.train = timed_update
    lean = training.lean_rollout_forward
    if forward == "sb3":
        training.lean_rollout_forward = lambda policy: False
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            run = train(config, policies_dir=tmp)
            total = time.perf_counter() - t0
            with open(run / "train_log.csv") as f:
                rows = [(int(r["steps"]), float(r["wall_time_s"])) for r in csv.DictReader(f)]
    finally:
        training.make_vec_env = make
        PPO.train = update
        training.lean_rollout_forward = lean
    return _steady(rows), timed[0].seconds / total, update_seconds[0] / total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=81_920)
    parser.add_argument("--rounds", type=int, default=1, help="rounds of every variant, interleaved, each after its own ceiling")
    parser.add_argument("--vec-env", nargs="+", default=["dummy", "shared", "inline"])
    parser.add_argument("--update-threads", nargs="+", type=int, default=[1, 2],
                        help="torch threads during PPO's update (the rollout keeps 1)")
    parser.add_argument("--forward", nargs="+", choices=["lean", "sb3"], default=["lean"],
                        help="the rollout's policy forward: cranebench's lean one or SB3's own")
    default = TrainConfig()
    rollout = default.n_envs * default.n_steps
    parser.add_argument("--envs", type=int, default=default.n_envs,
                        help=f"environments; n_steps keeps the rollout at {rollout:,} decisions")
    args = parser.parse_args()
    n_steps = rollout // args.envs
    base = TrainConfig(name="bench", steps=args.steps, checkpoint_every=10**12, eval_episodes=0, n_envs=args.envs,
                       n_steps=n_steps)
    print(f"{args.envs} envs x {n_steps} steps per rollout, {args.rounds} round(s), interleaved")
    from dataclasses import replace

    variants = [(vec, threads, fwd) for vec in args.vec_env for threads in args.update_threads for fwd in args.forward]
    ratios: dict = {v: [] for v in variants}
    rates: dict = {v: [] for v in variants}
    for r in range(args.rounds):
        top = ceiling(base, args.steps)
        print(f"round {r + 1}: SB3 PPO on a trivial env, 1 thread (ceiling): {top:8.0f} agent steps/s")
        for vec, threads, fwd in variants:
            rate, env_share, update_share = ours(replace(base, vec_env=vec, update_threads=threads), fwd)
            rates[(vec, threads, fwd)].append(rate)
            ratios[(vec, threads, fwd)].append(rate / top)
            print(f"  cranebench train, {vec:8s} vec env, {threads} update threads, {fwd} forward: {rate:8.0f} agent steps/s  "
                  f"({rate / top:.2f} x ceiling); in the vec env {env_share / rate * 1e6:.0f} us, in PPO's update "
                  f"{update_share / rate * 1e6:.0f} us per agent step")
            if vec == "dummy":  # one process: the env's and the learner's times add up
                t_env, t_learn = env_share / rate, (1.0 - env_share) / rate
                print(f"    env step and reset: {env_share:.0%} of the wall time, {t_env * 1e6:.0f} us per agent step; "
                      f"learner and the rest: {t_learn * 1e6:.0f} us; bound on 2 cores with perfect overlap, "
                      f"2 / (env + learner): {2.0 / (t_env + t_learn):.0f}/s; env alone on 2 cores: {2.0 / t_env:.0f}/s")
    print("median over rounds (target >= 2,500 agent steps/s):")
    first = variants[0]
    for v in variants:
        rel = np.median(np.array(rates[v]) / np.array(rates[first]))
        print(f"  {v[0]:8s} vec env, {v[1]} update threads, {v[2]} forward: {np.median(rates[v]):8.0f} agent steps/s, "
              f"{np.median(ratios[v]):.2f} x ceiling, {rel:.2f} x {first[0]} with {first[1]} thread(s), {first[2]} forward")


if __name__ == "__main__":
    main()
