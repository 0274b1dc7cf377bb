"""Env steps/s against the physics ceiling, both on the env's own trajectory, side by side.

The ceiling is the time MuJoCo's `mj_step` takes on exactly the states the env visits, resets and
settling included: a second pass replays the same seeded episodes with the same recorded actions
(the env is deterministic, so the trajectory is the same) and sums the duration of every
`mj_step` call the env makes. The ratio env / ceiling is the share of an env step that is
physics; the rest is the env's Python work. The second pass's own wall time gives the same ratio
within one pass (its timing calls, about 0.3 us per `mj_step`, count as the env's), which a load
that drifts between the two passes cannot skew.

Where the env runs its substeps in C (`cranebench/_substeps.c`, `CranePhysics.native`), that
second pass runs the env's Python loop instead, whose every `mj_step` call can be timed; the same
physics runs faster in the C loop (no Python between the substeps to evict the caches, no binding
call per substep), so a third pass times each call of the C loop whole, on the same trajectory,
and the ratio of the env as shipped to that stricter ceiling is the figure the target is held to.
Within a timed pass the timing calls count as the env's: one pair per substep for the Python loop,
one per time step (and per resume after a flow limit) for the C loop, so the Python loop's figure
reads about a point lower for its timing alone.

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


def physics_time(env, actions: list, seed: int, native: bool) -> tuple[float, int, float]:
    """Summed duration (s) and count of the env's own physics calls on the same replay, and the
    wall time (s) of that replay, timing included. With `native` False the env runs its substep
    loop in Python (`CranePhysics.native`) and every substep is one timed `mj_step` call; with
    `native` True the env runs as shipped and each call of its C loop (a time step's substeps, or
    those left after a flow limit acted) is timed whole, its rate limit, metering and speed checks
    included, beside the `mj_step` calls of resets and settling. The trajectory is the same bit for bit
    (`Meter.round` checks it)."""
    import mujoco

    import cranebench.physics as physics_module

    step, run = mujoco.mj_step, getattr(physics_module, "_run", None)
    clock = time.perf_counter
    spent = [0.0, 0]

    def timed(m, d):
        t = clock()
        step(m, d)
        spent[0] += clock() - t
        spent[1] += 1

    def timed_run(loop, first):
        t = clock()
        k = run(loop, first)
        spent[0] += clock() - t
        spent[1] += min(k + 1, env.physics.substeps) - first  # the substeps it stepped
        return k
    has_loops = hasattr(env.physics, "native")  # a package before the C loop has only Python's
    was_native = has_loops and env.physics.native
    mujoco.mj_step = timed
    if has_loops:
        env.physics.native = native
    if native:
        physics_module._run = timed_run
    try:
        wall = replay(env, actions, seed)
    finally:
        mujoco.mj_step = step
        if has_loops:
            env.physics.native = was_native
        if run is not None:
            physics_module._run = run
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
        physics = self.env.physics
        actions, digest = record_actions(self.env, self.ctrl, steps, seed)
        native = getattr(physics, "native", False)
        if native:  # the Python loop, which physics_time times, must walk the same trajectory
            physics.native = False
            python_digest = record_actions(self.env, self.ctrl, steps, seed)[1]
            physics.native = True
            if python_digest != digest:
                raise SystemExit("the env's C and Python substep loops walked different trajectories")
        if native:  # the env's replay beside one through the Python loop, in turn round by round:
            times = {}  # the speed the C loop gives, paired against a load that drifts
            for loop in ((False, True) if (seed // 100) % 2 == 0 else (True, False)):
                physics.native = loop
                times[loop] = replay(self.env, actions, seed)
            physics.native = True
            env_s = times[True]
        else:
            env_s = replay(self.env, actions, seed)
        phys_s, calls, timed_s = physics_time(self.env, actions, seed, native=False)
        out = {"env_s": env_s, "phys_s": phys_s, "timed_s": timed_s, "calls": calls, "digest": digest,
               "package": self.package, "loop": "C" if native else "Python"}
        if native:  # the C loop's own physics time: faster than the Python loop's mj_step calls
            out["native_phys_s"], out["native_calls"], out["native_timed_s"] = physics_time(self.env, actions, seed, native=True)
            out["python_env_s"] = times[False]
        return out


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
    """Print a package's figures; return its physics share within the timed pass (the C loop's,
    where it has one), the figure that drifting load between passes cannot skew."""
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
    print(f"ratio env / ceiling                {phys_t / env_t:10.2f}   (rounds: {ratios}; the ceiling's mj_step called from Python, substep by substep)")
    print(f"  the same within the timed pass   {float(np.median(one_pass)):10.2f}   (rounds: "
          f"{', '.join(f'{x:.2f}' for x in one_pass)}; timing included, immune to load drifting between passes)")
    print(f"substep loop                       {rounds[-1]['loop']:>10s}")
    if "native_phys_s" not in rounds[-1]:
        return float(np.median(one_pass))
    # The env as shipped runs its substeps in C, where the same physics takes less time than
    # through mj_step calls from Python between bookkeeping (warm caches, no binding per call):
    # the strict ceiling is the C loop's own time, and the share of the env's step it leaves is
    # the figure the target is held to.
    native_t = float(np.median([r["native_phys_s"] for r in rounds]))
    strict = [r["native_phys_s"] / r["env_s"] for r in rounds]
    one_pass = [r["native_phys_s"] / r["native_timed_s"] for r in rounds]
    print(f"physics in the C loop, env steps/s {steps / native_t:10.0f}   (its calls timed whole; resets' mj_step calls beside them)")
    print(f"ratio env / that ceiling           {float(np.median(strict)):10.2f}   (target >= 0.80; rounds: "
          f"{', '.join(f'{x:.2f}' for x in strict)}; the physics share of the env as shipped)")
    print(f"  the same within its timed pass   {float(np.median(one_pass)):10.2f}   (rounds: "
          f"{', '.join(f'{x:.2f}' for x in one_pass)})")
    speedups = [r["python_env_s"] / r["env_s"] for r in rounds]
    print(f"env steps/s, C loop / Python loop  {float(np.median(speedups)):10.2f}   (rounds: "
          f"{', '.join(f'{x:.2f}' for x in speedups)}; the same replay through each, back to back)")
    return float(np.median(one_pass))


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
    print(f"ratio now / baseline {ratios['now'] / ratios[f'baseline {rev}']:.2f}   (of the physics shares within the timed "
          "passes, the C loop's where a package has one)")
    speedups = [b["env_s"] / a["env_s"] for a, b in zip(now, base)]
    print(f"env steps/s now / baseline {float(np.median(speedups)):.2f}   (paired rounds: {', '.join(f'{x:.2f}' for x in speedups)})")
    print(load())


if __name__ == "__main__":
    main()
