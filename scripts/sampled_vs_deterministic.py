"""Maintainers' diagnostic: how a run's checkpoint ends full-task episodes with its mean action
(what `cranebench eval` and the checkpoint evaluation run) against sampled actions (what training
and its curriculum gate see).

    python scripts/sampled_vs_deterministic.py RUN_DIR [--episodes 20] [--seed 100] [--log-length 3.0]

RUN_DIR holds `model.zip` and `vecnormalize.pkl` (a run folder, its `best/`, or a policy folder).
Episode k is seeded `seed + k`, the same seeds for both; the sampled actions draw from torch's
generator seeded with `seed`. Prints the count of each termination for both.
"""

from __future__ import annotations

import argparse
import collections
import pickle
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--log-length", type=float, default=3.0, help="m; the full task's 3 m, training's 1.5 m")
    args = parser.parse_args()

    import torch
    from stable_baselines3 import PPO

    from cranebench.env import CraneGraspEnv

    torch.set_num_threads(1)
    model = PPO.load(args.run / "model.zip", device="cpu")
    with open(args.run / "vecnormalize.pkl", "rb") as f:
        norm = pickle.load(f)
    for deterministic in (True, False):
        torch.manual_seed(args.seed)
        env = CraneGraspEnv(log_length_m=args.log_length)
        ends = collections.Counter()
        for k in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + k)
            while True:
                action, _ = model.predict(norm.normalize_obs(obs[None]), deterministic=deterministic)
                obs, _, terminated, truncated, info = env.step(action[0])
                if terminated or truncated:
                    break
            ends[info["termination"]] += 1
        what = "mean action" if deterministic else "sampled actions"
        print(f"{what:16s} {args.episodes} episodes: " + ", ".join(f"{k} {v}" for k, v in ends.most_common()))


if __name__ == "__main__":
    main()
