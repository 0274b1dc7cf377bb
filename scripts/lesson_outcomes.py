"""How a run's policy ends its training episodes on one lesson of the curriculum: a diagnostic for a
run that stays on a lesson (`reports/training-ablation/`, session 30).

    python scripts/lesson_outcomes.py RUN_DIR --lesson 3 [--episodes 40] [--seed 0] [--config-from RUN]

It builds the training env of the run's `config.json` for that lesson (its shaping, failure charges
and training time limit, as `cranebench train` builds it, one env), acts with actions sampled from
the policy's Gaussian (`POLICY+sampled`, seeded by the episode), and prints for each way an episode ends (success,
force limit, bunk collision, timeout, ...) its count, mean length in decisions and mean return, and
for the force-limit endings which boom joint stood at which end of its range. `--config-from`
takes the env from another run's config (a policy folder without one of its own)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run or policy folder (model.zip, vecnormalize.pkl)")
    parser.add_argument("--lesson", type=int, required=True)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed SEED*1000 + i")
    parser.add_argument("--config-from", type=Path, default=None, help="the run whose config.json builds the env")
    args = parser.parse_args(argv)

    from cranebench.env import CraneGraspEnv
    from cranebench.policies import BatchActor, PolicyError, resolve
    from cranebench.training import make_vec_env, saved_config

    config_dir = args.config_from or args.run
    if not (config_dir / "config.json").is_file():
        parser.exit(2, f"error: {config_dir} has no config.json; pass --config-from RUN (the run it came from)\n")
    config = saved_config(config_dir)
    n_lessons = len(CraneGraspEnv(**config.env_kwargs()).lessons)
    if not 0 <= args.lesson < n_lessons:
        parser.exit(2, f"error: --lesson must be 0..{n_lessons - 1}, got {args.lesson}\n")
    if args.episodes < 1:
        parser.exit(2, f"error: --episodes must be positive, got {args.episodes}\n")
    try:  # the policy with its normalization, acting with sampled actions as `cranebench eval POLICY+sampled`
        actor = BatchActor(resolve(f"{args.run}+sampled"))
    except PolicyError as exc:
        parser.exit(2, f"error: {exc}\n")
    env = make_vec_env(dataclasses.replace(config, n_envs=1, vec_env="dummy"), args.lesson).unwrapped.envs[0]
    physics = env.unwrapped.physics

    count, length, ret = Counter(), defaultdict(int), defaultdict(float)
    joints = Counter()
    for i in range(args.episodes):
        seed = args.seed * 1000 + i
        obs, _ = env.reset(seed=seed)
        actor.reset(0, seed)
        done, steps, total = False, 0, 0.0
        while not done:
            obs, reward, terminated, truncated, info = env.step(actor.act([0], obs[None])[0])
            done, steps, total = terminated or truncated, steps + 1, total + float(reward)
        end = info.get("termination") or "timeout"  # a training time limit truncates without one
        count[end] += 1
        length[end] += steps
        ret[end] += total
        if end == "limit_force":
            q = physics._boom_positions(physics.qpos.tolist())
            for k, (qk, (lo, hi)) in enumerate(zip(q, physics._boom_range)):
                if qk <= lo or qk >= hi:
                    joints[f"q{k + 1} at its {'lower' if qk <= lo else 'upper'} limit"] += 1
    print(f"{args.run}, lesson {args.lesson}, {args.episodes} episodes (sampled actions, seed {args.seed}):")
    for end, n in count.most_common():
        print(f"  {end:15s} {n:4d} ({n / args.episodes:6.1%})  mean length {length[end] / n:6.1f}  "
              f"mean return {ret[end] / n:7.2f}")
    for joint, n in joints.most_common():
        print(f"  force limit: {joint}: {n}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
