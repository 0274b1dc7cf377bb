"""Where a controller's cycle time goes: the time of each phase event, per controller.

    python scripts/phase_times.py ARN2-seed1 T-seed1 scripted --episodes 50

Runs each controller deterministically on the nominal full task, acting and seeded as `cranebench
eval` acts and seeds its episodes (the same episodes for every controller), and prints, over its successful episodes, the median time (s) at which

- `q2 down`: the main boom (q2) first stands 0.02 rad below where it started;
- `open`: the claws first reach 95% of the widest opening of the episode;
- `close`: the claws first stand 2 cm closed from that widest opening (the close begins);
- `arrive`: the boom tip is first within 10 cm above the height where a centred grasp puts it
  (observation column 27);
- `lift`: the log first stands 2 cm above where it lay;
- `success`: the held grasp (the cycle time).

Reads only the observations the controller itself acts on (noise-free on the nominal task).
"""

from __future__ import annotations

import argparse

import numpy as np

from cranebench.env import CraneGraspEnv
from cranebench.episodes import SlotActor
from cranebench.observation import ACTION_REPEAT, FRAME_SIZE, OBS_ACT_POS, OBS_LOG_POS, OBS_TIP_TO_GOAL
from cranebench.physics import TIME_STEP_S
from cranebench.policies import BatchActor, PolicyError, resolve
from cranebench.seeding import episode_seed

EVENTS = ("q2 down", "open", "close", "arrive", "lift", "success")


def first(mask: np.ndarray, dt: float) -> float:
    idx = np.flatnonzero(mask)
    return float((idx[0] + 1) * dt) if len(idx) else float("nan")


def phase_times(frames: np.ndarray, dt: float, cycle_s: float) -> list[float]:
    q = frames[:, OBS_ACT_POS]
    q2, q6 = q[:, 1], q[:, 5]
    widest = int(np.argmax(q6))
    open_t = first(q6 >= 0.95 * q6[widest], dt)
    closing = np.zeros(len(q6), dtype=bool)
    closing[widest:] = q6[widest:] <= q6[widest] - 0.02
    log_z = frames[:, OBS_LOG_POS][:, 2]
    return [first(q2 <= q2[0] - 0.02, dt), open_t, first(closing, dt),
            first(frames[:, OBS_TIP_TO_GOAL][:, 2] <= 0.10, dt), first(log_z >= log_z[0] + 0.02, dt), cycle_s]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controllers", nargs="+", help="what cranebench eval takes: a policy name or folder, scripted, random")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="base seed of the episodes (as cranebench eval's)")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes must be a positive integer, got {args.episodes}")
    try:
        refs = [resolve(name) for name in args.controllers]  # every name checked before any episode runs
    except PolicyError as exc:
        parser.error(str(exc))
    dt = TIME_STEP_S * ACTION_REPEAT
    print(f"median time of each event over the successful episodes of {args.episodes} (s)\n")
    print("| controller | successes | " + " | ".join(EVENTS) + " |")
    print("|---|---|" + "---|" * len(EVENTS))
    for name, ref in zip(args.controllers, refs):
        env, actor = CraneGraspEnv(n_stack=ref.n_stack), SlotActor(BatchActor(ref))  # as cranebench eval builds them
        rows = []
        for i in range(args.episodes):
            seed = episode_seed(args.seed, i)
            obs, _ = env.reset(seed=seed)
            actor.reset(seed)
            frames = []
            while True:
                obs, _, terminated, truncated, info = env.step(actor.act(obs))
                frames.append(np.asarray(obs).reshape(-1)[-FRAME_SIZE:].copy())
                if terminated or truncated:
                    break
            if info["success"]:
                rows.append(phase_times(np.array(frames), dt, info["cycle_time_s"]))
        med = np.nanmedian(np.array(rows), axis=0) if rows else [float("nan")] * len(EVENTS)
        print(f"| {name} | {len(rows)}/{args.episodes} | " + " | ".join(f"{v:.2f}" for v in med) + " |")


if __name__ == "__main__":
    main()
