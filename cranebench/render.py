"""Short GIF clips of a policy's episodes, rendered offscreen, for supplementary material."""

from __future__ import annotations

from pathlib import Path

from cranebench.env import ACTION_REPEAT, TIME_STEP_S, CraneGraspEnv
from cranebench.episodes import SlotActor, run_episode
from cranebench.policies import BatchActor, resolve
from cranebench.seeding import episode_seed


class _Filming:
    """An actor that renders a frame before every `every`-th decision of the actor it wraps."""

    def __init__(self, actor, env, every: int, frames: list):
        self.actor, self.env, self.every, self.frames, self.k = actor, env, every, frames, 0

    def reset(self, seed: int) -> None:
        self.k = 0
        self.actor.reset(seed)

    def act(self, obs):
        from PIL import Image

        if self.k % self.every == 0:
            self.frames.append(Image.fromarray(self.env.render()))
        self.k += 1
        return self.actor.act(obs)


def render_gif(policy: str, perturbations: tuple, episodes: int, seed: int, out: Path, fps: int,
               width: int, height: int) -> list[str]:
    """Render `episodes` episodes (seeded as `cranebench eval` seeds them) into `out`; return outcomes."""
    from PIL import Image

    ref = resolve(policy)
    env = CraneGraspEnv(perturbations=perturbations, render_mode="rgb_array", width=width, height=height,
                        n_stack=ref.n_stack)
    every = max(1, round(1.0 / (fps * TIME_STEP_S * ACTION_REPEAT)))
    frames, outcomes = [], []
    actor = _Filming(SlotActor(BatchActor(ref)), env, every, frames)
    for i in range(episodes):
        info = run_episode(env, actor, episode_seed(seed, i))
        frames.append(Image.fromarray(env.render()))
        outcomes.append(f"episode {i}: {info['termination']} at {info['cycle_time_s']:.1f} s")
    env.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0, optimize=True)
    return outcomes
