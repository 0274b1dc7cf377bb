"""Short GIF clips of a policy's episodes, rendered offscreen, for supplementary material."""

from __future__ import annotations

from pathlib import Path

from cranebench.env import ACTION_REPEAT, TIME_STEP_S, CraneGraspEnv
from cranebench.evaluation import episode_seed
from cranebench.policies import BatchActor, resolve


def render_gif(policy: str, perturbations: tuple, episodes: int, seed: int, out: Path, fps: int,
               width: int, height: int) -> list[str]:
    """Render `episodes` episodes (seeded as `cranebench eval` seeds them) into `out`; return outcomes."""
    from PIL import Image

    ref = resolve(policy)
    actor = BatchActor(ref)
    env = CraneGraspEnv(perturbations=perturbations, render_mode="rgb_array", width=width, height=height,
                        n_stack=ref.n_stack)
    every = max(1, round(1.0 / (fps * TIME_STEP_S * ACTION_REPEAT)))
    frames, outcomes = [], []
    for i in range(episodes):
        s = episode_seed(seed, i)
        obs, _ = env.reset(seed=s)
        actor.reset(0, s)
        k, done = 0, False
        while not done:
            if k % every == 0:
                frames.append(Image.fromarray(env.render()))
            obs, _, term, trunc, info = env.step(actor.act([0], obs[None])[0])
            done = term or trunc
            k += 1
        frames.append(Image.fromarray(env.render()))
        outcomes.append(f"episode {i}: {info['termination']} at {info['cycle_time_s']:.1f} s")
    env.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0, optimize=True)
    return outcomes
