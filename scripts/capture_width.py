"""Maintainers' diagnostic: how far the observed log position may be off, in the log's own frame,
before a controller stops grasping, axis by axis, and what that predicts under position noise.

    python scripts/capture_width.py [scripted | POLICY ...] [--episodes 30] [--seed 0]
                                    [--across 0,0.04,...] [--along 0.16] [--up 0.02,...]

Each offset is a fixed error on the observed log position for the whole episode, taken in the
log's frame: `across` horizontally across the log's axis, `along` it, `up` vertically (both signs
of each are run). Episode k is seeded `seed + k` for every offset, so the rows are paired. A
controller that only knows the log from its observation places the claws where the log appears;
past some offset it closes beside, above or below the log. `position-noise` draws its offset uniformly on a
sphere of radius R, and each coordinate of a uniform point on a sphere is uniform on [-R, R]
(Archimedes). Where success depends on the vertical offset alone (the across and along rows show
whether it does), the success expected under that preset is the mean of the success-against-`up`
curve over [-R, R]; the script prints it for R = 1 and 2 log radii (`position-noise-1r`, `-2r`),
to set beside the preset's measured success. It describes the controller measured, not every
controller: one that felt for the log through its actuator forces could do better.

A POLICY is what `cranebench eval` takes (a name from `policies/`, or a folder holding `model.zip`
and `vecnormalize.pkl`), acted on by the same actor, its mean action.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import ClassVar

import numpy as np

from cranebench.model import LOG_RADIUS_M
from cranebench.observation import OBS_LOG_POS, OBS_LOG_QUAT, quat_yaw
from cranebench.perturbations import Perturbation


@dataclasses.dataclass(frozen=True)
class LogFrameOffset(Perturbation):
    """The observed log position off by (across, along, up) metres in the log's frame."""

    kind: ClassVar[str] = "log-frame-offset"
    across_m: float = 0.0
    along_m: float = 0.0
    up_m: float = 0.0

    def observe(self, env, frame, rng) -> None:
        yaw = quat_yaw(frame[OBS_LOG_QUAT])
        c, s = math.cos(yaw), math.sin(yaw)
        frame[OBS_LOG_POS] += (c * self.along_m - s * self.across_m, s * self.along_m + c * self.across_m, self.up_m)


def _actor(name: str):
    """The actor `cranebench eval` runs for `name`, on one env slot."""
    from cranebench.episodes import SlotActor
    from cranebench.policies import BatchActor, resolve

    return SlotActor(BatchActor(resolve(name)))


def predicted_success(rates: dict[tuple[str, float], float], radius_m: float) -> float:
    """Success expected under position noise on a sphere of `radius_m` if only the vertical part
    of the offset mattered: the vertical coordinate of a uniform point on a sphere is uniform on
    [-R, R] (Archimedes), so the expectation is the mean of the measured success-against-`up`
    curve over [-R, R] (trapezoids through the measured points, the zero offset included)."""
    curve = {v: r for (axis, v), r in rates.items() if axis == "up" or v == 0.0}
    xs = np.array(sorted(v for v in curve if abs(v) <= radius_m + 1e-12))
    if xs[0] > -radius_m + 1e-12 or xs[-1] < radius_m - 1e-12:
        raise ValueError(f"the up offsets must reach +-{radius_m} m")
    ys = np.array([curve[v] for v in xs])
    return float(np.sum((ys[1:] + ys[:-1]) / 2 * np.diff(xs)) / (2 * radius_m))


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controllers", nargs="*", default=["scripted"])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--across", type=_floats, default=[0.0, 0.04, 0.06, 0.08, 0.10, 0.12, 0.16])
    parser.add_argument("--along", type=_floats, default=[0.16])
    parser.add_argument("--up", type=_floats, default=[0.02, 0.04, 0.06, 0.08, 0.12, 0.16])
    args = parser.parse_args()

    from cranebench.env import CraneGraspEnv
    from cranebench.episodes import run_episode

    offsets = [("across", a) for a in args.across for a in ((a, -a) if a else (a,))]
    offsets += [(k, v) for k, values in (("along", args.along), ("up", args.up)) for a in values for v in (a, -a)]
    for name in args.controllers:
        actor = _actor(name)
        print(f"{name}: success over {args.episodes} paired episodes (seeds {args.seed}..{args.seed + args.episodes - 1})")
        rates = {}
        for axis, value in offsets:
            env = CraneGraspEnv(perturbations=(LogFrameOffset(**{f"{axis}_m": value}),))
            wins = sum(bool(run_episode(env, actor, args.seed + k)["success"]) for k in range(args.episodes))
            env.close()
            rates[(axis, value)] = wins / args.episodes
            print(f"  {axis:6s} {value:+.3f} m: {wins:3d}/{args.episodes} ({100 * wins / args.episodes:.0f}%)", flush=True)
        for k in (1, 2):
            what = f"  from the vertical offsets alone, under position-noise of {k} radi{'us' if k == 1 else 'i'}"
            try:
                print(f"{what}: {predicted_success(rates, k * LOG_RADIUS_M):.1%} expected")
            except ValueError as exc:  # the --up offsets do not span this radius
                print(f"{what}: not predicted ({exc})")

if __name__ == "__main__":
    main()
