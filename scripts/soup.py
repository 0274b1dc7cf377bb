"""Maintainers' step: average the weights of several fine-tunes of one policy (a "model soup",
Wortsman et al., ICML 2022) into one policy folder.

    python scripts/soup.py OUT INGREDIENT [INGREDIENT ...] [--aim-depth D] [--aim-yaw DEG]

Each INGREDIENT is a policy folder (`model.zip`, `vecnormalize.pkl`) of the same network, trained
on from one parent so that their weights lie in one basin (a soup of unrelated runs averages
nothing useful). Every ingredient normalizes its observations with its own running statistics,
so averaging the raw weights would mix inputs on different scales: the first layer of each of the
actor's and critic's networks is first re-expressed for the first ingredient's statistics (exact
wherever VecNormalize's clip does not bind: for W (x - m_i) / s_i + b, W s_0 / s_i and
b + W (m_0 - m_i) / s_i), then every parameter is averaged with equal weights. OUT gets the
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
import hashlib
import json
import math
import pickle
import shlex
import shutil
import sys
from pathlib import Path

import torch

from cranebench.artifacts import BEST_DIR, CONFIG_FILE, META_FILE, MODEL_FILE, NORM_FILE, STATE_FILE
from cranebench.averaging import first_layers, re_express


class SoupError(ValueError):
    """Ingredients that cannot be averaged, in words."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _config(folder: Path) -> Path | None:
    for candidate in (folder / CONFIG_FILE, folder.parent / CONFIG_FILE if folder.name == BEST_DIR else None):
        if candidate is not None and candidate.exists():
            return candidate
    return None


def _steps(folder: Path) -> int | None:
    """The agent steps at which a run's weights (or its best checkpoint, `best/`) were saved."""
    state = folder / STATE_FILE
    return json.loads(state.read_text()).get("steps") if state.exists() else None


def soup(out: Path, ingredients: list[Path], aim_depth_m: float = 0.0, aim_yaw_deg: float = 0.0) -> dict:
    from stable_baselines3 import PPO

    from cranebench.policies import resolve
    from cranebench.training import aim_deeper, aim_yaw

    if not (math.isfinite(aim_depth_m) and abs(aim_depth_m) <= 0.5):
        raise SoupError(f"--aim-depth must be a depth in metres within [-0.5, 0.5], got {aim_depth_m}")
    if not (math.isfinite(aim_yaw_deg) and abs(aim_yaw_deg) <= 45.0):
        raise SoupError(f"--aim-yaw must be an angle in degrees within [-45, 45], got {aim_yaw_deg}")
    if len(ingredients) < (1 if aim_depth_m or aim_yaw_deg else 2):
        raise SoupError(f"a soup needs at least 2 ingredients (or 1 to aim with --aim-depth or --aim-yaw), "
                        f"got {len(ingredients)}")
    for p in ingredients:
        if not (p / MODEL_FILE).exists() or not (p / NORM_FILE).exists():
            raise SoupError(f"{p} is not a policy folder: it needs {MODEL_FILE} and {NORM_FILE}")
    models = [PPO.load(p / MODEL_FILE, device="cpu") for p in ingredients]
    norms = [pickle.loads((p / NORM_FILE).read_bytes()) for p in ingredients]
    states = [m.policy.state_dict() for m in models]
    shapes = {k: tuple(v.shape) for k, v in states[0].items()}
    for p, state, norm in zip(ingredients[1:], states[1:], norms[1:]):
        if {k: tuple(v.shape) for k, v in state.items()} != shapes:
            raise SoupError(f"{p} has another network than {ingredients[0]}; every ingredient must share one")
        if (norm.clip_obs, norm.epsilon) != (norms[0].clip_obs, norms[0].epsilon):
            raise SoupError(f"{p} normalizes with clip {norm.clip_obs} / epsilon {norm.epsilon}, "
                            f"{ingredients[0]} with {norms[0].clip_obs} / {norms[0].epsilon}")
    if not first_layers(states[0]):
        raise SoupError(f"{ingredients[0]}: no first layer found (expected mlp_extractor.*_net.0.weight)")
    # Frames per observation, as `cranebench eval` reads them (a `best/` from its run's config).
    n_stacks = {resolve(str(p)).n_stack for p in ingredients}
    if len(n_stacks) > 1:
        raise SoupError(f"the ingredients stack different numbers of frames ({sorted(n_stacks)})")
    n_stack = n_stacks.pop()

    target = norms[0].obs_rms
    expressed = [re_express(s, n.obs_rms, target, n.epsilon) for s, n in zip(states, norms)]
    mean = {k: torch.stack([e[k] for e in expressed]).mean(0).to(states[0][k].dtype) for k in states[0]}
    models[0].policy.load_state_dict(mean)
    if aim_depth_m:
        aim_deeper(models[0].policy, norms[0], n_stack, aim_depth_m)
    if aim_yaw_deg:
        aim_yaw(models[0].policy, norms[0], n_stack, math.radians(aim_yaw_deg))

    out.mkdir(parents=True, exist_ok=True)
    models[0].save(out / MODEL_FILE)
    shutil.copy2(ingredients[0] / NORM_FILE, out / NORM_FILE)
    command = shlex.join(["python", "scripts/soup.py", str(out), *map(str, ingredients),
                          *(["--aim-depth", f"{aim_depth_m:g}"] if aim_depth_m else []),
                          *(["--aim-yaw", f"{aim_yaw_deg:g}"] if aim_yaw_deg else [])])
    cfg = _config(ingredients[0])
    # The network's settings (n_stack, net_arch, ...) are the first ingredient's; what makes this
    # folder is the soup's command, not that ingredient's training command.
    settings = json.loads(cfg.read_text()).get("config", {}) if cfg else {}
    (out / CONFIG_FILE).write_text(json.dumps({"config": settings, "reproduce": command,
                                               "soup_of": [str(p) for p in ingredients]}, indent=2) + "\n")
    meta = {
        "soup": True,
        "command": command,
        "selected": (f"the equal-weight average of {len(ingredients)} policies' weights, first layers re-expressed "
                     f"for the observation statistics of {ingredients[0]}" if len(ingredients) > 1 else
                     f"the weights of {ingredients[0]}")
                    + (f", then aimed {aim_depth_m * 100:g} cm deeper" if aim_depth_m else "")
                    + (f", then aimed at the log turned {aim_yaw_deg:g} deg" if aim_yaw_deg else ""),
        "aim_depth_m": aim_depth_m,
        "aim_yaw_deg": aim_yaw_deg,
        "ingredients": [
            {"path": str(p), "model_sha256": _sha256(p / MODEL_FILE), "vecnormalize_sha256": _sha256(p / NORM_FILE),
             "steps": _steps(p), "reproduce": json.loads(c.read_text()).get("reproduce") if (c := _config(p)) else None}
            for p in ingredients
        ],
    }
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return meta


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
