"""Evaluation throughput, like with like: one policy, the same seeded episodes, at the target's size,
the package as it is beside the package as it was, in one run.

Target (evaluation issue): 1,000 episodes of a policy in at most 60 s, and the paper-grade suite
as fast as possible, on a 2-core machine.

    python benchmarks/eval_throughput.py [--episodes 1000] [--policy policies/A-seed1] [--workers 1,2]
        [--baseline REV] [--suite-episodes 0] [--env-episodes 40] [--repeat 1]

Each measurement is what `cranebench eval POLICY --episodes N --workers W --trajectories 0` does,
worker start-up included, into a temporary store, in a subprocess of its own. With `--baseline
REV` the same measurement runs on the package as it was at git revision REV (its `cranebench/`
and `perturbations/`, extracted with `git archive`), interleaved with the current one, so both
see the same machine load; the records of the two are compared episode by episode.
`--suite-episodes M` adds a suite-like sequence at the largest worker count: the policy under
the 7 paper presets, M episodes each, as one `run_evaluations` stream through one warm pool (now),
against one `run_evaluation` per preset in that warm pool (now), and against one `run_evaluation`
per preset whose workers start for each (the baseline).
`--env-episodes K` measures the env alone: the policy's own actions on episodes 0..K-1,
recorded first, then replayed in one process (K is small: recording runs one env).

The load average is printed beside every figure: compare figures of one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _baseline import ROOT, extract, load  # noqa: E402 (this folder's shared helpers)

PRESETS = ("nominal", "dynamic-vehicle", "slope", "position-noise-1r", "position-noise-2r", "orientation-noise", "mass")

# Run in a subprocess against whichever package PYTHONPATH holds (the baseline has no
# run_evaluations, worker_pool or pool statistics).
MEASURE = r"""
import json, sys, time
args = json.loads(sys.argv[1])
import cranebench
from cranebench import evaluation as ev
configs = [ev.EvalConfig(policy=args["policy"], perturb=tuple(c), episodes=args["episodes"], seed=0,
                         workers=args["workers"], batch=args["batch"], trajectories=0, results_dir=args["results"])
           for c in args["conditions"]]
calls = None
t0 = time.perf_counter()
if hasattr(ev, "worker_pool"):
    with ev.worker_pool(args["workers"]) as pool:
        if args["stream"] and len(configs) > 1:
            frames = ev.run_evaluations(configs)
        else:
            frames = [ev.run_evaluation(c) for c in configs]
    calls = {int(k): v for k, v in pool.calls.items()}
    started = pool.started
else:
    frames = [ev.run_evaluation(c) for c in configs]
    started = None
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "episodes": sum(len(f) for f in frames),
                  "successes": int(sum(int(f["success"].sum()) for f in frames)),
                  "dirs": [f.attrs["dir"] for f in frames], "calls": calls, "workers_started": started,
                  "package": cranebench.__file__}))
"""


def measure(tree: Path, policy: str, episodes: int, workers: int, conditions: list[tuple[str, ...]], results: Path,
            stream: bool = True, batch: int = 8) -> dict:
    args = {"policy": policy, "episodes": episodes, "workers": workers, "batch": batch, "conditions": conditions,
            "results": str(results), "stream": stream}
    env = {**os.environ, "PYTHONPATH": str(tree)}
    results.parent.mkdir(parents=True, exist_ok=True)
    before = load()
    done = subprocess.run([sys.executable, "-c", MEASURE, json.dumps(args)], capture_output=True, text=True,
                          env=env, cwd=results.parent)
    if done.returncode != 0:
        raise SystemExit(f"measurement failed ({tree}):\n{done.stderr[-3000:]}")
    out = json.loads(done.stdout.strip().splitlines()[-1])
    out["load"] = f"{before} -> {load()}"
    out["calls"] = {int(k): v for k, v in out["calls"].items()} if out["calls"] else None  # JSON keys: strings
    if not out["package"].startswith(str(tree)):
        raise SystemExit(f"measured {out['package']}, not the package under {tree}")
    return out


def same_records(dirs_a: list[str], dirs_b: list[str]) -> tuple[int, int]:
    """(episodes whose records are equal field by field, episodes) over the paired evaluations."""
    import pandas as pd

    equal = total = 0
    for a, b in zip(dirs_a, dirs_b):
        fa = pd.read_parquet(Path(a) / "episodes.parquet").set_index("episode")
        fb = pd.read_parquet(Path(b) / "episodes.parquet").set_index("episode")
        cols = [c for c in fa.columns if c in fb.columns]
        for i in fa.index:
            total += 1
            ra, rb = fa.loc[i, cols], fb.loc[i, cols]
            equal += all(x == y or (x != x and y != y) for x, y in zip(ra, rb))
    return equal, total


def calls_line(calls: dict | None, batch: int) -> str:
    if not calls:
        return ""
    n = sum(calls.values())
    envs = sum(k * v for k, v in calls.items())
    full = sum(v for k, v in calls.items() if k >= batch)
    single = calls.get(1, 0)
    return (f"; policy calls: {n}, {full / n:.0%} full ({batch} envs), {single / n:.0%} on one env, "
            f"{envs / n:.2f} envs per call")


def env_only(policy: str, episodes: int) -> tuple[float, float]:
    """Env steps/s in one process with the policy's own actions on episodes 0..episodes-1 replayed."""
    sys.path.insert(0, str(ROOT))
    from cranebench.env import CraneGraspEnv
    from cranebench.policies import BatchActor, resolve
    from cranebench.seeding import episode_seed

    ref = resolve(policy)
    env = CraneGraspEnv(n_stack=ref.n_stack)
    actor = BatchActor(ref)
    plans = []
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(0, i))
        actor.reset(0, episode_seed(0, i))
        actions, done = [], False
        while not done:
            a = actor.act([0], obs[None])[0]
            actions.append(a)
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
        plans.append(actions)
    t0 = time.perf_counter()
    steps = 0
    for i, actions in enumerate(plans):
        env.reset(seed=episode_seed(0, i))
        for a in actions:
            env.step(a)
        steps += len(actions)
    return steps / (time.perf_counter() - t0), steps / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000, help="episodes of the single evaluation (0: none)")
    parser.add_argument("--policy", default=str(ROOT / "policies" / "A-seed1"))
    parser.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--baseline", default=None, help="git revision to measure beside the working tree")
    parser.add_argument("--suite-episodes", type=int, default=0, help="episodes per preset of the suite-like sequence")
    parser.add_argument("--no-stream", action="store_true", help="the suite-like sequence one evaluation at a time")
    parser.add_argument("--env-episodes", type=int, default=40, help="episodes of the env-only figure (0: none)")
    parser.add_argument("--repeat", type=int, default=1, help="measurements of each figure (interleaved)")
    args = parser.parse_args()
    policy = str(Path(args.policy).resolve()) if Path(args.policy).exists() else args.policy
    workers = [int(w) for w in args.workers.split(",")]
    print(f"{os.cpu_count()} CPUs, {load()}; policy {policy}; batch {args.batch}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trees = {"now": ROOT}
        if args.baseline:
            rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.baseline], capture_output=True,
                                 text=True, check=True).stdout.strip()
            trees = {f"baseline {rev}": extract(args.baseline, tmp / "baseline"), "now": ROOT}
        k = 0

        def run(name: str, label: str, **kw) -> dict:
            nonlocal k
            k += 1
            out = measure(trees[name], policy, results=tmp / f"r{k}" / "results", **kw)
            rate = out["episodes"] / out["wall_s"]
            started = f", {out['workers_started']} workers started" if out["workers_started"] is not None else ""
            print(f"{name:>16} | {label}: {out['wall_s']:7.1f} s, {rate:5.2f} episodes/s, success "
                  f"{out['successes'] / out['episodes']:.1%}{started}{calls_line(out['calls'], args.batch)} "
                  f"[{out['load']}]", flush=True)
            return out

        results: dict = {}
        for r in range(args.repeat):
            for w in workers if args.episodes else ():
                names = list(trees) if r % 2 == 0 else list(trees)[::-1]  # alternate who goes first
                for name in names:
                    out = run(name, f"{args.episodes} episodes, {w} worker(s)", episodes=args.episodes, workers=w,
                              conditions=[()], batch=args.batch)
                    results.setdefault((name, w), []).append(out)
            if args.suite_episodes:
                w = max(workers)
                conditions = [() if p == "nominal" else (p,) for p in PRESETS]
                # The baseline one evaluation at a time (its workers start for each), now one at a
                # time in a warm pool, now one stream.
                variants = [(name, False) for name in trees] + ([] if args.no_stream else [("now", True)])
                for name, stream in (variants if r % 2 == 0 else variants[::-1]):
                    how = "one stream" if stream else "one evaluation at a time" + (", warm pool" if name == "now" else "")
                    out = run(name, f"7 presets x {args.suite_episodes} episodes, {w} worker(s), {how}",
                              episodes=args.suite_episodes, workers=w, conditions=conditions, stream=stream,
                              batch=args.batch)
                    results.setdefault((name, "suite", stream), []).append(out)
        print()
        for w in workers if args.episodes else ():
            now = results[("now", w)]
            print(f"now, {w} worker(s): 1,000 episodes in {1000 * min(o['wall_s'] for o in now) / args.episodes:.0f} s "
                  f"(best of {len(now)}, scaled from {args.episodes})")
            for name in trees:
                if name != "now":
                    base = results[(name, w)]
                    ratios = [b["wall_s"] / n["wall_s"] for b, n in zip(base, now)]
                    eq, total = same_records(base[0]["dirs"], now[0]["dirs"])
                    print(f"  {name} / now, wall time: {', '.join(f'{x:.2f}' for x in ratios)}; "
                          f"records equal field by field: {eq}/{total}")
        if args.episodes and len(workers) > 1:
            lo, hi = min(workers), max(workers)
            ratios = [a["wall_s"] / b["wall_s"] for a, b in zip(results[("now", lo)], results[("now", hi)])]
            print(f"now, speed-up {hi} workers / {lo}: {', '.join(f'{x:.2f}' for x in ratios)}")
        if args.suite_episodes:
            reference = ("now", "suite", True) if ("now", "suite", True) in results else ("now", "suite", False)
            for key in results:
                if key[1] == "suite" and key != reference:
                    a, b = results[key], results[reference]
                    ratios = [x["wall_s"] / y["wall_s"] for x, y in zip(a, b)]
                    eq, total = same_records(a[0]["dirs"], b[0]["dirs"])
                    what = "one at a time" + (", warm pool" if key[0] == "now" else "")
                    print(f"suite-like: {key[0]} {what} / now {'one stream' if reference[2] else 'one at a time'}, "
                          f"wall time: {', '.join(f'{x:.2f}' for x in ratios)}; records equal field by field: "
                          f"{eq}/{total}")
    if args.env_episodes:
        steps_s, per_ep = env_only(policy, args.env_episodes)
        print(f"env-only, 1 process, the policy's actions on episodes 0..{args.env_episodes - 1} replayed: "
              f"{steps_s:.0f} steps/s, {per_ep:.0f} steps/episode -> {steps_s / per_ep:.2f} episodes/s [{load()}]")


if __name__ == "__main__":
    main()
