"""A short run of the scripted controller: the proof that the task can be done in the model."""

from __future__ import annotations

import numpy as np
from rich.console import Console
from rich.table import Table

from cranebench.controllers import ScriptedController
from cranebench.env import CraneGraspEnv
from cranebench.episodes import ControllerActor, run_episode
from cranebench.seeding import episode_seed


def run_demo(episodes: int, seed: int, console: Console, profile: str = "reference") -> dict:
    """`episodes` episodes of the scripted controller's `profile` (`cranebench.controllers.PROFILES`),
    seeded as `cranebench eval scripted --seed SEED` seeds them."""
    env = CraneGraspEnv()
    actor = ControllerActor(ScriptedController(env.model, profile))
    outcomes, times, energies = [], [], []
    for i in range(episodes):
        info = run_episode(env, actor, episode_seed(seed, i))
        outcomes.append(info["termination"])
        if info["success"]:
            times.append(info["cycle_time_s"])
            energies.append(info["energy_q1_q4_J"])
    env.close()
    success = len(times) / episodes
    table = Table(title=f"Scripted controller ({profile} profile), full task (3 m log on the ground), {episodes} "
                        f"episodes, seed {seed}")
    table.add_column("success rate")
    table.add_column("mean cycle time (s)")
    table.add_column("mean q1-q4 energy (kJ)")
    table.add_column("failures")
    failures = {r: outcomes.count(r) for r in sorted(set(outcomes)) if r != "success"}
    table.add_row(f"{success:.1%}", f"{np.mean(times):.2f}" if times else "-",
                  f"{np.mean(energies) / 1e3:.1f}" if energies else "-",
                  ", ".join(f"{k} {v}" for k, v in failures.items()) or "none")
    console.print(table)
    return {"success_rate": success, "cycle_time_s": float(np.mean(times)) if times else float("nan"),
            "energy_J": float(np.mean(energies)) if energies else float("nan")}
