"""Env steps/s against the physics ceiling, both on the env's own trajectory, side by side.

The ceiling is the time MuJoCo's `mj_step` takes on exactly the states the env visits, resets and
settling included: a second pass replays the same seeded episodes with the same recorded actions
(the env is deterministic, so the trajectory is the same) and sums the duration of every
`mj_step` call the env makes. The ratio env / ceiling is the share of an env step that is
physics; the rest is the env's Python work. The second pass's own wall time gives the same ratio
within one pass (its timing calls, about 0.3 us per `mj_step`, count as the env's), which a load
that drifts between the two passes cannot skew.

Target (env-fidelity issue): ratio >= 0.8.

    python benchmarks/env_throughput.py [--steps 3000] [--rounds 3] [--baseline REV]

With `--baseline REV` the same measurement runs, in two worker processes, on the package as it is
and on the package as it was at git revision REV (its `cranebench/` and `perturbations/`, extracted
with `git archive`), round by round in alternating order, so both see the same machine load; each
worker also hashes every observation, reward and info of its recorded episodes, and the two
trajectories must be identical bit for bit. The load average is printed beside the figures:
compare figures of one run only (ratios, not steps/s, on a loaded machine).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _baseline import ROOT, extract, load  # noqa: E402 (this folder's shared helpers)


def record_actions(env, ctrl, steps: int, seed: int) -> tuple[list, str]:
    """The scripted controller's actions over `steps` agent steps, episodes seeded seed, seed+1, ...,
    and a digest of every observation, reward, flag and info on the way."""
    digest = hashlib.sha256()

    def add(obs, info, *rest) -> None:
        digest.update(obs.tobytes())
        digest.update(repr(rest).encode())
        for k, v in info.items():
            digest.update(k.encode() + (v.tobytes() if isinstance(v, np.ndarray) else repr(v).encode()))

    obs, info = env.reset(seed=seed)
    add(obs, info)
    ctrl.reset()
    actions, episode = [], 0
    for _ in range(steps):
        a = ctrl.predict(obs)
        actions.append(a)
        obs, reward, term, trunc, info = env.step(a)
        add(obs, info, reward, term, trunc)
        if term or trunc:
            episode += 1
            obs, info = env.reset(seed=seed + episode)
            add(obs, info)
            ctrl.reset()
    return actions, digest.hexdigest()


def replay(env, actions: list, seed: int) -> float:
    """Wall time (s) of replaying `actions` through the env, resets included."""
    t0 = time.perf_counter()
    env.reset(seed=seed)
    episode = 0
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            episode += 1
            env.reset(seed=seed + episode)
    return time.perf_counter() - t0


def physics_time(env, actions: list, seed: int) -> tuple[float, int, float]:
    """Summed duration (s) and count of the env's own mj_step calls on the same replay, and the
    wall time (s) of that replay, timing included."""
    import mujoco

    step = mujoco.mj_step
    clock = time.perf_counter
    spent = [0.0, 0]

    def timed(m, d):
        t = clock()
        step(m, d)
        spent[0] += clock() - t
        spent[1] += 1
    mujoco.mj_step = timed
    try:
        wall = replay(env, actions, seed)
    finally:
        mujoco.mj_step = step
    return spent[0], spent[1], wall


class Meter:
    """One env and scripted controller of whichever package `cranebench` imports as."""

    def __init__(self):
        import cranebench
        from cranebench.controllers import ScriptedController
        from cranebench.env import CraneGraspEnv

        self.package = cranebench.__file__
        self.env = CraneGraspEnv()
        self.ctrl = ScriptedController(self.env.model)

    def round(self, steps: int, seed: int) -> dict:
        actions, digest = record_actions(self.env, self.ctrl, steps, seed)
        env_s = replay(self.env, actions, seed)
        phys_s, calls, timed_s = physics_time(self.env, actions, seed)
        return {"env_s": env_s, "phys_s": phys_s, "timed_s": timed_s, "calls": calls, "digest": digest,
                "package": self.package}


def worker() -> None:
    """Serve rounds, one JSON line in ({"steps", "seed"}) and one out, until stdin closes."""
    meter = Meter()
    for line in sys.stdin:
        job = json.loads(line)
        print(json.dumps(meter.round(job["steps"], job["seed"])), flush=True)


class Worker:
    """A worker process over the package under `tree` (None: the one this interpreter imports)."""

    def __init__(self, tree: Path | None):
        env = dict(os.environ)
        if tree is not None:
            env["PYTHONPATH"] = str(tree)
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker"], env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.tree = tree

    def round(self, steps: int, seed: int) -> dict:
        self.proc.stdin.write(json.dumps({"steps": steps, "seed": seed}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"the worker over {self.tree or 'the working tree'} failed")
        out = json.loads(line)
        if self.tree is not None and not out["package"].startswith(str(self.tree)):
            raise SystemExit(f"measured {out['package']}, not the package under {self.tree}")
        return out

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def report(name: str, steps: int, rounds: list[dict]) -> float:
    env_t = float(np.median([r["env_s"] for r in rounds]))
    phys_t = float(np.median([r["phys_s"] for r in rounds]))
    calls = rounds[-1]["calls"]
    ratios = ", ".join(f"{r['phys_s'] / r['env_s']:.2f}" for r in rounds)
    one_pass = [r["phys_s"] / r["timed_s"] for r in rounds]
    print(f"[{name}]")
    print(f"agent steps per round              {steps:10d}")
    print(f"mj_step calls per round            {calls:10d}   (resets and settling included)")
    print(f"mj_step/s on the env's trajectory  {calls / phys_t:10.0f}")
    print(f"physics ceiling, env steps/s       {steps / phys_t:10.0f}")
    print(f"env steps/s                        {steps / env_t:10.0f}")
    print(f"ratio env / ceiling                {phys_t / env_t:10.2f}   (target >= 0.80; rounds: {ratios})")
    print(f"  the same within the timed pass   {float(np.median(one_pass)):10.2f}   (rounds: "
          f"{', '.join(f'{x:.2f}' for x in one_pass)}; timing included, immune to load drifting between passes)")
    return phys_t / env_t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--baseline", default=None, help="git revision to measure beside the working tree")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker()
    print(load())
    if not args.baseline:
        meter = Meter()
        rounds = [meter.round(args.steps, seed=100 * r) for r in range(args.rounds)]  # interleaved passes
        report("now", args.steps, rounds)
        print(load())
        return
    rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.baseline], capture_output=True,
                         text=True, check=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="env_throughput_") as tmp:
        workers = {"now": Worker(None), f"baseline {rev}": Worker(extract(args.baseline, Path(tmp) / "baseline"))}
        results: dict[str, list[dict]] = {name: [] for name in workers}
        try:
            for r in range(args.rounds):  # alternating order, so drifting load hits both alike
                order = list(workers) if r % 2 == 0 else list(workers)[::-1]
                for name in order:
                    results[name].append(workers[name].round(args.steps, seed=100 * r))
        finally:
            for w in workers.values():
                w.close()
    ratios = {name: report(name, args.steps, rounds) for name, rounds in results.items()}
    now, base = results.values()
    same = all(a["digest"] == b["digest"] for a, b in zip(now, base))
    print(f"trajectories (obs, rewards, infos) identical to the baseline's: {'yes' if same else 'NO'}")
    print(f"ratio now / baseline {ratios['now'] / ratios[f'baseline {rev}']:.2f}")
    print(load())


if __name__ == "__main__":
    main()
