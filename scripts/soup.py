"""Maintainers' step: average the weights of several fine-tunes of one policy (a "model soup",
Wortsman et al., ICML 2022) into one policy folder.

    python scripts/soup.py OUT INGREDIENT [INGREDIENT ...] [--aim-depth D] [--aim-yaw DEG]

Each INGREDIENT is a policy folder (`model.zip`, `vecnormalize.pkl`) of the same network, trained
on from one parent so that their weights lie in one basin (a soup of unrelated runs averages
nothing useful); `cranebench.soup.average` averages them, as `cranebench train`'s soup stage
does (each ingredient's first layers re-expressed for the first one's observation statistics,
then every parameter averaged with equal weights). OUT gets the
first ingredient's statistics and network settings (`config.json`, whose `reproduce` is the soup's
own command), and in `metadata.json` the ingredients with their
hashes, the steps at which each was saved and the command that trained it (for a `best/`, the
whole run's), and the command that made the soup. No `cranebench` command writes `policies/`; a soup is
shipped, where it is, with `cp -r OUT policies/`. `--aim-depth D` then shifts the soup's first
layers as `cranebench train --set aim_depth_m=D` shifts a start network (`aim_deeper`): it acts as
it would on the log seen D metres lower, a deeper grasp. `--aim-yaw DEG` re-expresses them
(`aim_yaw`) so that it acts as it would on the log seen turned DEG degrees about the vertical, as
`orientation-noise` with that offset turns it: for a policy whose grasps tolerate more yaw error
on one side than on the other. With an aim, one INGREDIENT is enough: OUT is that policy, aimed.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from cranebench.soup import SoupError, average


def soup(out: Path, ingredients: list[Path], aim_depth_m: float = 0.0, aim_yaw_deg: float = 0.0) -> dict:
    command = shlex.join(["python", "scripts/soup.py", str(out), *map(str, ingredients),
                          *(["--aim-depth", f"{aim_depth_m:g}"] if aim_depth_m else []),
                          *(["--aim-yaw", f"{aim_yaw_deg:g}"] if aim_yaw_deg else [])])
    return average(out, ingredients, aim_depth_m, aim_yaw_deg, command=command)


__all__ = ["soup", "SoupError"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("ingredients", type=Path, nargs="+")
    parser.add_argument("--aim-depth", type=float, default=0.0, help="aim the soup this many metres deeper")
    parser.add_argument("--aim-yaw", type=float, default=0.0,
                        help="aim the soup at the log turned this many degrees about the vertical")
    args = parser.parse_args()
    try:
        meta = soup(args.out, args.ingredients, args.aim_depth, args.aim_yaw)
    except SoupError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(f"{args.out}: {meta['selected']}")


if __name__ == "__main__":
    main()
