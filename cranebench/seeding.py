"""One seeding scheme: every seed and random stream of the benchmark derived from a base seed.

A seed is drawn from a `numpy.random.SeedSequence` over the base seed and a few keys
(`derive_seed`), so streams that share a base seed stay apart and a rerun, a resume or another
worker count draws the same numbers:

| what | keys | where |
|---|---|---|
| evaluation episode i | (seed, i) | `episode_seed`: eval, render, demo, sensitivity, search |
| demonstration episode i | (seed, i, DEMONSTRATIONS) | `cranebench.demonstrations.collect` |
| DART noise of the demonstrations | (seed, DEMONSTRATIONS) | `stream_rng`, same |
| an episode's perturbations | (episode seed, PERTURBATIONS) | `stream_rng`, `CraneGraspEnv.reset` |
| SALib's bootstrap | (seed, BOOTSTRAP), never 0 | `cranebench.sensitivity.bootstrap_seed` |
| CMA-ES sampling | (seed, SEARCH) | `stream_rng`, `cranebench.worstcase` |
| sampled actions (`POLICY+sampled`) | (episode seed, ACTIONS) | `stream_rng`, `cranebench.policies.BatchActor` |

Two places keep consecutive seeds, on purpose: the checkpoint evaluation of a training run
(`EVAL_SEED + i`, `checkpoint_seed`), whose every evaluation must see the episodes that the best
checkpoint so far was chosen on, a resumed run's included; and the training envs, which SB3's
`VecEnv.seed(seed)` seeds `seed + i`.
"""

from __future__ import annotations

import numpy as np

# Keys that set the streams apart (their values are part of the records: never change them).
DEMONSTRATIONS = 0xDE70
PERTURBATIONS = 0x9E3779B9
BOOTSTRAP = 0x5A1B
SEARCH = 0xC3A
ACTIONS = 0xAC7
EVAL_SEED = 900_000  # a training run's checkpoint evaluation uses seeds EVAL_SEED + i


def derive_seed(*keys: int) -> int:
    """A 32-bit seed drawn from a SeedSequence over `keys` (a base seed first)."""
    return int(np.random.SeedSequence(list(keys)).generate_state(1)[0])


def episode_seed(seed: int, episode: int) -> int:
    """Seed of evaluation episode `episode` of an evaluation seeded `seed`: from (seed, episode) alone."""
    return derive_seed(seed, episode)


def demo_seed(seed: int, episode: int) -> int:
    """Seed of demonstration episode `episode`: a stream apart from evaluation and training seeds."""
    return derive_seed(seed, episode, DEMONSTRATIONS)


def stream_rng(seed: int, stream: int) -> np.random.Generator:
    """A generator of its own for `stream` under base seed `seed`."""
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


def checkpoint_seed(episode: int) -> int:
    """Seed of episode `episode` of a training run's checkpoint evaluation (the same at every checkpoint)."""
    return EVAL_SEED + episode
