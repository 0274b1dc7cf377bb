"""How short can a cycle be on this model? Motion-time floors against the measured cycles.

For seeded full-task episodes of the FAST scripted profile, takes the start pose and the pose at
grasp initiation (both claws first on the log, `info["grasp_q"]`) and computes, per actuator, the
least time to cover that distance from rest under its speed limit and the 1/30-per-time-step
rate limit on its target (a bang-bang profile: accelerate at the rate limit, cruise, and the
clock stops on arrival, so braking is free, which favours the bound). Then:

- `travel`: the slowest actuator's time, all moving at once from t = 0;
- `clear + q2`: the boom cylinder q2 may lower only once the slew has carried the grapple clear
  of the bunk stakes (|q1| > 0.5 rad, the scripted controller's rule), so its travel starts then;
- plus the hold of a successful grasp (0.2 s). The close and the lift are left out, so both are
  floors of the motion to the grasp, not of a whole cycle;
- `+ close`: an estimate, not a floor: the claws closing from the open width to their width at
  grasp initiation after the grapple has arrived (closing during the last of the descent would
  shorten it).

These hold for the grasp poses this controller picks (the log's centre, its IK branch); another
grasp point or branch moves them. Printed beside the measured cycle times of the same episodes.

    python benchmarks/cycle_time_floor.py [--episodes 200]
"""

from __future__ import annotations

import argparse

import numpy as np

from cranebench.controllers import CLEAR_Q1_RAD, OPEN_Q6_M, ScriptedController
from cranebench.env import GRASP_HOLD_S, CraneGraspEnv
from cranebench.observation import FRAME_SIZE, OBS_ACT_POS
from cranebench.physics import RATE_LIMIT_FRACTION, TIME_STEP_S


def move_time(d: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Least time (s) to cover distances `d` from rest at top speeds `v` under the rate limit."""
    a = v * RATE_LIMIT_FRACTION / TIME_STEP_S  # the fastest change of speed the rate limit allows
    d = np.abs(d)
    return np.where(d < v * v / (2 * a), np.sqrt(2 * d / a), d / v + v / (2 * a))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = CraneGraspEnv()
    ctrl = ScriptedController(env.model, "fast")
    v = env.speed_limit
    travel, clear_q2, close, cycles = [], [], [], []
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + ep)
        ctrl.reset()
        q0 = np.asarray(obs).reshape(-1)[-FRAME_SIZE:][OBS_ACT_POS].astype(float)
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(ctrl.predict(obs))
            done = term or trunc
        if not info["success"] or info["grasp_q"] is None:
            continue
        t = move_time(np.asarray(info["grasp_q"])[:5] - q0[:5], v[:5])
        t_clear = float(move_time(np.array([CLEAR_Q1_RAD - abs(q0[0])]), v[:1])[0])
        travel.append(t.max())
        clear_q2.append(max(t.max(), t_clear + t[1]))
        close.append(float(move_time(np.array([OPEN_Q6_M - info["grasp_q"][5]]), v[5:])[0]))
        cycles.append(info["cycle_time_s"])
    travel, clear_q2, close, cycles = map(np.array, (travel, clear_q2, close, cycles))
    print(f"{len(cycles)} successful FAST episodes of {args.episodes}, seeds {args.seed}..")
    print(f"{'':44s}{'mean':>8s}{'p10':>8s}{'p90':>8s}")
    for label, x in (("floor: travel to the grasp pose + hold (s)", travel + GRASP_HOLD_S),
                     ("floor: clear the bunk, then q2, + hold (s)", clear_q2 + GRASP_HOLD_S),
                     ("estimate: the same + close (s)", clear_q2 + close + GRASP_HOLD_S),
                     ("measured FAST cycle (s)", cycles)):
        print(f"{label:44s}{x.mean():8.2f}{np.percentile(x, 10):8.2f}{np.percentile(x, 90):8.2f}")


if __name__ == "__main__":
    main()
