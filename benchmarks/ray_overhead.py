"""Evaluation throughput, local worker processes against Ray tasks, on this machine.

Both backends evaluate the same episodes with the same number of processes (2 local workers vs a
2-CPU local Ray instance); the ratio is the cost of Ray's scheduling and serialization.

    python benchmarks/ray_overhead.py [--episodes 100] [--policy scripted] [--chunk 25]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import ray

from cranebench.evaluation import EvalConfig, run_evaluation


def rate(config: EvalConfig) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_evaluation(EvalConfig(**{**config.__dict__, "results_dir": tmp}))
        return config.episodes / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--policy", default="scripted")
    parser.add_argument("--chunk", type=int, default=25)
    args = parser.parse_args()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    base = EvalConfig(policy=args.policy, episodes=args.episodes, workers=2, trajectories=0, chunk=args.chunk)
    rate(EvalConfig(**{**base.__dict__, "backend": "ray", "episodes": 4}))  # warm the Ray workers
    local, remote = [], []
    for _ in range(2):  # interleaved against machine noise
        local.append(rate(base))
        remote.append(rate(EvalConfig(**{**base.__dict__, "backend": "ray"})))
    lo, re = max(local), max(remote)
    print(f"local, 2 worker processes: {lo:6.2f} episodes/s")
    print(f"Ray, 2-CPU local instance: {re:6.2f} episodes/s")
    print(f"Ray / local: {re / lo:.2f}")


if __name__ == "__main__":
    main()
