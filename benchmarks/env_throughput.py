"""Env steps/s beside raw `mj_step` throughput of the same model, measured side by side.

Target (foundation issue): the env's Python overhead costs less than the physics, i.e.
env steps/s >= 0.5 x (mj_step/s / substeps per env step).

    python benchmarks/env_throughput.py [--steps 3000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from cranebench.controllers import ScriptedController
from cranebench.env import ACTION_REPEAT, CraneGraspEnv


def env_rate(env: CraneGraspEnv, ctrl: ScriptedController, steps: int, seed: int) -> tuple[float, np.ndarray]:
    """Env steps/s under the scripted controller; also the qpos visited, to replay in raw physics."""
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    actions = []
    for _ in range(steps):  # record the actions first so timing excludes the controller
        a = ctrl.predict(obs)
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            obs, _ = env.reset()
            ctrl.reset()
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0), np.array(actions)


def raw_rate(env: CraneGraspEnv, actions: np.ndarray, seed: int) -> float:
    """mj_step/s of the same model and similar states, with the same target speeds and no Python work."""
    m, d = env.model, env.data
    env.reset(seed=seed)
    ctrls = np.repeat(actions * env.speed_limit, ACTION_REPEAT * env.substeps, axis=0)
    t0 = time.perf_counter()
    for u in ctrls:
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
    return len(ctrls) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    env = CraneGraspEnv()
    ctrl = ScriptedController(env.model)
    per_env_step = ACTION_REPEAT * env.substeps
    env_rates, raw_rates = [], []
    for r in range(args.rounds):  # interleaved, so machine noise hits both alike
        rate, actions = env_rate(env, ctrl, args.steps, seed=r)
        env_rates.append(rate)
        raw_rates.append(raw_rate(env, actions, seed=r))
    env_sps, raw_sps = np.median(env_rates), np.median(raw_rates)
    ceiling = raw_sps / per_env_step
    print(f"mj_step/s (raw physics)           {raw_sps:10.0f}")
    print(f"substeps per env step              {per_env_step:10d}")
    print(f"physics ceiling, env steps/s       {ceiling:10.0f}")
    print(f"env steps/s                        {env_sps:10.0f}")
    print(f"ratio env / ceiling                {env_sps / ceiling:10.2f}   (target >= 0.50)")


if __name__ == "__main__":
    main()
