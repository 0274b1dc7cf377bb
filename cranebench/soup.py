"""A run's soup stage: short fine-tunes of one checkpoint, their weights averaged ("model soup",
Wortsman et al., ICML 2022) and the average aimed deeper.

`cranebench train`'s from-scratch recipe trains through the curriculum to `TrainConfig.soup_from`
steps (10M of the paper's 17.5M), and on until it has trained `TrainConfig.soup_settle` steps on the
curriculum's last lesson, then branches: the six fine-tunes of `STAGES` start from the weights at
that step (each a run of its own under `RUN/soup-stages/`, resumable as any run), and
`INGREDIENTS`, eight of their weights, are averaged into `RUN/soup/`, a policy folder aimed
`AIM_DEPTH_M` deeper. Not in the paper. Why each stage (reports/training-ablation/, sessions 15-24):
the curriculum's own end is 80-94% deterministic success over five seeds; a discount of 0.999,
40 s episodes and a narrower Gaussian each move a fine-tune's grasps differently, and the
average of fine-tunes of one parent, whose weights lie in one basin, grasps more often than any
of them. From the 10M checkpoint of the weakest seed (61%), the stage gave 95.4% of 1,000
episodes, where that seed's plain run ends at 80.4% after 17.5M.

`average` is the averaging itself, also `scripts/soup.py`'s: every ingredient normalizes its
observations with its own running statistics, so the first layer of each of the actor's and
critic's networks is first re-expressed for the first ingredient's statistics (exact wherever
VecNormalize's clip does not bind: for W (x - m_i) / s_i + b, W s_0 / s_i and
b + W (m_0 - m_i) / s_i), then every parameter is averaged with equal weights.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pickle
import shutil
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cranebench.artifacts import BEST_DIR, CONFIG_FILE, META_FILE, MODEL_FILE, NORM_FILE, STATE_FILE
from cranebench.averaging import first_layers, re_express
from cranebench.store import atomic_path, atomic_write_text

if TYPE_CHECKING:
    from cranebench.training import TrainConfig

STAGES_DIR = "soup-stages"  # under the run's folder: one run folder per stage
SOUP_DIR = "soup"  # under the run's folder: the averaged, aimed policy


class SoupError(ValueError):
    """Ingredients that cannot be averaged, in words."""


@dataclass(frozen=True)
class Stage:
    """One fine-tune: `steps` agent steps from `parent`'s weights (None: the run's own at
    `soup_from`; else a stage's folder, `NAME` or `NAME/best`), with `settings` on top of `COMMON`."""

    name: str
    steps: int
    parent: str | None
    settings: tuple[tuple[str, object], ...] = ()
    randomize: tuple[str, ...] = ()


# Every stage's settings (sessions 15-17): a smaller step and trust region for a trained policy,
# the discount of a 40 s task, the full task only, the value function warmed up before the
# policy moves, and a checkpoint evaluation every 100k steps that keeps `best/`.
COMMON = (("learning_rate", 1e-4), ("clip_range", 0.1), ("gamma", 0.999), ("start_lesson", 41),
          ("target_kl", 0.02), ("init", "weights"), ("value_warmup_rollouts", 8), ("eval_episodes", 30),
          ("checkpoint_every", 100_000))
_FULL = (("lesson_mix", 0.0), ("train_time_limit_s", 0.0))  # the task's own 40 s episodes, no rehearsal
_QUIET = (("log_std_init", -3.0), ("reset_log_std", True))  # explore with std 0.05
_YAW = ("orientation-noise:yaw_deg=0:10",)  # the observed log yaw off by 0-10 deg, drawn per episode
STAGES = (
    Stage("tune", 1_000_000, None),
    Stage("full", 1_500_000, "tune/best", _FULL),
    Stage("full-quiet", 1_000_000, "full", _FULL + _QUIET),
    Stage("full-quiet-yaw", 1_000_000, "full-quiet", _FULL + _QUIET, _YAW),
    Stage("tune2", 1_500_000, "tune/best"),
    Stage("tune-yaw", 1_000_000, "tune/best", (), _YAW),
)
# Averaged in this order; the first one's observation statistics are the soup's.
INGREDIENTS = ("tune/best", "tune", "tune2", "tune2/best", "full", "full-quiet", "tune-yaw", "full-quiet-yaw")
AIM_DEPTH_M = 0.08  # the soup acts as on the log seen 8 cm lower: a deeper grasp (session 18)


def rollout_steps(steps: int, per_rollout: int) -> int:
    """The agent steps a run of `steps` trains: PPO collects whole rollouts of `per_rollout`."""
    return -(-steps // per_rollout) * per_rollout


def stage_steps(config: TrainConfig) -> int:
    """The agent steps the soup stage trains for `config`'s rollout size, over all stages."""
    return sum(rollout_steps(s.steps, config.n_steps * config.n_envs) for s in STAGES)


def stage_config(config: TrainConfig, stage: Stage, parent: Path) -> TrainConfig:
    """`stage`'s run: `config`'s settings (its seed, envs, reward, perturbations) with the stage's."""
    from cranebench.training import TrainConfig

    # The start network is the parent's, unshifted, its own std kept unless the stage resets it.
    settings = {"aim_depth_m": 0.0, "reset_log_std": False, "log_std_init": TrainConfig.log_std_init,
                **dict(COMMON + stage.settings)}
    tensorboard = str(Path(config.tensorboard) / f"{config.name}-{STAGES_DIR}") if config.tensorboard else ""
    return dataclasses.replace(config, name=stage.name, steps=stage.steps, soup_from=0, average_from=1.0,
                               std_anneal_from=1.0, demo_policy=str(parent), tensorboard=tensorboard,
                               randomize=config.randomize + stage.randomize, **settings)


def run_stage(config: TrainConfig, run_dir: Path) -> dict:
    """Train (or resume) every stage from `run_dir`'s weights, average the ingredients into
    `run_dir / SOUP_DIR` and aim it; what `average` wrote in the soup's metadata, with the stages'
    steps and wall time. A stage already finished is kept as it is."""
    from cranebench.training import train_or_resume

    stages_dir = run_dir / STAGES_DIR
    stages = []
    for stage in STAGES:
        parent = run_dir if stage.parent is None else stages_dir / stage.parent
        sub = stage_config(config, stage, parent)
        out = train_or_resume(sub, stages_dir, command=f"the soup stage of {run_dir} (cranebench.soup.STAGES)")
        meta = json.loads((out / META_FILE).read_text())
        stages.append({"name": stage.name, "steps": meta["steps"], "wall_time_s": meta["wall_time_s"],
                       "parent": str(parent)})
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # stop as Ctrl-C does; a resume averages again
    try:
        meta = average(run_dir / SOUP_DIR, [stages_dir / i for i in INGREDIENTS], aim_depth_m=AIM_DEPTH_M,
                       command=f"the soup stage of {run_dir} (cranebench.soup)")
    finally:
        signal.signal(signal.SIGTERM, previous)
    return {**meta, "stages": stages}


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


def average(out: Path, ingredients: list[Path], aim_depth_m: float = 0.0, aim_yaw_deg: float = 0.0,
            command: str = "") -> dict:
    """Average the policy folders `ingredients` (one network, trained on from one parent) into the
    policy folder `out`, then aim it `aim_depth_m` deeper (`training.aim_deeper`) and at the log
    turned `aim_yaw_deg` (`training.aim_yaw`); `out`'s metadata, which names every ingredient with
    its hashes, steps and training command. With an aim, one ingredient is enough."""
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

    import torch

    target = norms[0].obs_rms
    expressed = [re_express(s, n.obs_rms, target, n.epsilon) for s, n in zip(states, norms)]
    mean = {k: torch.stack([e[k] for e in expressed]).mean(0).to(states[0][k].dtype) for k in states[0]}
    models[0].policy.load_state_dict(mean)
    if aim_depth_m:
        aim_deeper(models[0].policy, norms[0], n_stack, aim_depth_m)
    if aim_yaw_deg:
        aim_yaw(models[0].policy, norms[0], n_stack, math.radians(aim_yaw_deg))

    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / MODEL_FILE) as tmp:  # whole files only, whenever it is stopped
        models[0].save(tmp)
    with atomic_path(out / NORM_FILE) as tmp:
        shutil.copyfile(ingredients[0] / NORM_FILE, tmp)
    cfg = _config(ingredients[0])
    # The network's settings (n_stack, net_arch, ...) are the first ingredient's; what makes this
    # folder is the soup's command, not that ingredient's training command.
    settings = json.loads(cfg.read_text()).get("config", {}) if cfg else {}
    atomic_write_text(out / CONFIG_FILE, json.dumps({"config": settings, "reproduce": command,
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
    atomic_write_text(out / META_FILE, json.dumps(meta, indent=2) + "\n")
    return meta
