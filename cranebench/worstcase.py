"""Worst case: the parameters inside a box that minimise a policy's success.

`cranebench worst-case POLICY --param slope.grade=0:0.3 --param mass.scale=1:1.1 ... --budget N`
evaluates up to N candidate parameter vectors, each on the same `--episodes` seeded episodes
(seeds (seed, 0), (seed, 1), ...: common random numbers, so candidates differ by their
parameters alone), and reports the candidate of least success with its Wilson interval.

The search is CMA-ES (`cma`, bounds handled by its boundary transformation, on the box scaled to
[0, 1] per parameter) for three or more parameters, and a grid of about N points for one or two
(`--method` picks either). CMA-ES runs whole generations (N is rounded up to a multiple of the
population) and stops early once a candidate fails every episode. Candidates are ranked by their
successes, and among equal counts by a longer mean cycle time of their successful episodes (a
tie-break worth less than one success), which gives CMA-ES a slope on the plateaus of a
success count.

Like a sensitivity design (`cranebench.sensitivity`), the search is one condition of the store,

    results/<policy>/worst-<method>-<E>ep_<kind.param>=<lo>..<hi>_.../seed<S>/

whose manifest holds the search settings under `design` and whose records hold each episode's
parameters as `x_<kind>.<param>` columns. Candidate c's episodes are episodes c*E ... c*E + E - 1.
CMA-ES is seeded (its own generator, not numpy's global one) and proposes from the stored
outcomes, so a killed search reruns nothing that finished, and a larger budget continues a stored
search. `worst_case.json` beside the records holds every candidate and the worst one.

The worst of many candidates is chosen on the very episodes that measure it, so its success is
biased low; the report gives the command of a confirmation on fresh seeds (`--confirm` runs it).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import pandas as pd

from cranebench.perturbations import PerturbationError, parse_spec
from cranebench.seeding import SEARCH, stream_rng
from cranebench.sensitivity import (
    KEY_MAX,
    ParamRange,
    ParamTable,
    _num,
    _with_values,
    parse_params,
)
from cranebench.stats import wilson_interval
from cranebench.store import atomic_write_text

if TYPE_CHECKING:
    from cranebench.evaluation import EvalConfig

SEARCH_METHODS = ("auto", "cma", "grid")
SIGMA0 = 0.3  # CMA-ES initial step, in units of each parameter's range


def _cma_version() -> str | None:
    try:
        return version("cma")
    except PackageNotFoundError:
        return None


@dataclass(frozen=True)
class Search(ParamTable):
    """The candidates of a search so far; `per` episodes each, seeded alike."""

    method: str  # "cma" or "grid"
    params: tuple[ParamRange, ...]
    seed: int
    per: int
    popsize: int
    grid: int
    candidates: tuple[tuple[float, ...], ...] = ()

    @property
    def n(self) -> int:
        return len(self.candidates)

    @property
    def episodes(self) -> int:
        return len(self.candidates) * self.per

    def row(self, episode: int) -> tuple[float, ...]:
        return self.candidates[episode // self.per]

    def seed_index(self, episode: int) -> int:
        return episode % self.per

    @property
    def key(self) -> str:
        method = "cma" if self.method == "cma" else f"grid{self.grid}"
        key = f"worst-{method}-{self.per}ep_" + "_".join(f"{p.name}={_num(p.low)}..{_num(p.high)}" for p in self.params)
        if len(key) > KEY_MAX:
            import hashlib

            key = f"worst-{method}-{self.per}ep_{len(self.params)}params_{hashlib.sha256(key.encode()).hexdigest()[:12]}"
        return key

    def identity(self) -> dict:
        return {"method": self.method, "seed": self.seed, "episodes_per_candidate": self.per,
                "popsize": self.popsize if self.method == "cma" else None,
                "sigma0": SIGMA0 if self.method == "cma" else None, "grid": self.grid if self.method == "grid" else None,
                "params": [{"name": p.name, "kind": p.kind, "param": p.param, "low": p.low, "high": p.high,
                            "integer": p.integer, "bounds": p.bounds} for p in self.params]}

    def describe(self) -> dict:
        return {**self.identity(), "search": "worst-case", "n": self.n, "episodes": self.episodes,
                "cma": _cma_version() if self.method == "cma" else None, "columns": [p.column for p in self.params]}


def grid_points(params: tuple[ParamRange, ...], k: int) -> list[tuple[float, ...]]:
    """k values per parameter (the whole numbers in range, at most k, for a whole-number one),
    every combination; the first parameter varies slowest."""
    axes = []
    for p in params:
        if p.integer:
            axes.append(np.unique(np.round(np.linspace(p.low, p.high, k))))
        else:
            axes.append(np.linspace(p.low, p.high, k))
    mesh = np.meshgrid(*axes, indexing="ij")
    return [tuple(float(v) for v in row) for row in np.stack([m.ravel() for m in mesh], axis=1)]


def candidate_table(frame: pd.DataFrame, search: Search) -> pd.DataFrame:
    """One row per candidate: its parameters, successes, success rate and Wilson interval, mean
    cycle time of its successes, and the fitness CMA-ES minimises."""
    frame = frame.sort_values("episode").reset_index(drop=True)
    rows = []
    for c, x in enumerate(search.candidates):
        part = frame.iloc[c * search.per:(c + 1) * search.per]
        n, k = len(part), int(part["success"].sum())
        lo, hi = wilson_interval(k, n)
        ct = float(part.loc[part["success"], "cycle_time_s"].mean()) if k else math.nan
        # Fewer successes first; among equal counts, a longer cycle (worth less than half a success).
        tie = 0.5 / n * (ct / (ct + 10.0)) if k else 0.0
        rows.append({"candidate": c, **{p.name: v for p, v in zip(search.params, x)}, "episodes": n, "successes": k,
                     "success_rate": k / n, "success_ci95_low": lo, "success_ci95_high": hi,
                     "cycle_time_mean_s": ct, "fitness": k / n - tie})
    return pd.DataFrame(rows)


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def search_config(policy: str, params: list[str], budget: int = 64, episodes: int = 20, seed: int = 0,
                  method: str = "auto", popsize: int | None = None, perturb: tuple[str, ...] = (),
                  results_dir: str | Path = "results", workers: int = 1, batch: int = 8, backend: str = "local",
                  address: str | None = None) -> tuple[EvalConfig, int]:
    """The evaluation config of an empty search, and the number of candidates it may run."""
    from cranebench.evaluation import EvalConfig, EvaluationError

    perturb = tuple(perturb)
    for spec in perturb:
        parse_spec(spec)
    if method not in SEARCH_METHODS:
        raise PerturbationError(f"--method must be auto, cma or grid, got {method!r}")
    for name, value, low in (("budget", budget, 2), ("episodes", episodes, 1), ("seed", seed, 0)):
        if not isinstance(value, int) or value < low:
            raise EvaluationError(f"--{name} must be an integer >= {low}, got {value}")
    ranges = parse_params(params, perturb)
    d = len(ranges)
    if method == "auto":
        method = "grid" if d <= 2 else "cma"
    if method == "cma" and d < 2:
        raise PerturbationError("--method cma needs two or more --param; one parameter is searched on a grid")
    grid = max(2, int(math.floor(budget ** (1.0 / d) + 1e-9)))
    if method == "grid" and grid ** d > budget:
        raise EvaluationError(f"--budget {budget} is too small for a grid over {d} parameters: it needs {2 ** d} or more")
    if method == "cma":
        default = 4 + int(3 * math.log(d))
        popsize = default if popsize is None else popsize
        if not isinstance(popsize, int) or popsize < 2:
            raise EvaluationError(f"--popsize must be an integer >= 2, got {popsize}")
    else:
        popsize = 0
    search = Search(method, ranges, seed, episodes, popsize, grid)
    config = EvalConfig(policy=policy, perturb=perturb, episodes=0, seed=seed, workers=workers, batch=batch,
                        trajectories=0, results_dir=str(results_dir), backend=backend, address=address, design=search)
    dataclasses.replace(config, episodes=1, design=None).validate()  # the config's own checks
    return config, budget


def _run(config, search: Search, run) -> pd.DataFrame:
    return run(dataclasses.replace(config, design=search, episodes=search.episodes))


def worst_case(config: EvalConfig, budget: int, run: Callable[[EvalConfig], pd.DataFrame] | None = None,
               on_generation: Callable[..., None] | None = None) -> tuple[pd.DataFrame, dict]:
    """Run (or continue) the search of `config` (`search_config`) within `budget` candidates.

    `run(config) -> frame` runs an evaluation (default `run_evaluation`); `on_generation(done,
    total, worst_row)` is called after each generation (the grid is one). Returns the candidate
    table and the result (also written to worst_case.json beside the records).
    """
    from cranebench.evaluation import run_evaluation

    run = run or run_evaluation
    search: Search = config.design
    if search.method == "grid":
        search = dataclasses.replace(search, candidates=tuple(grid_points(search.params, search.grid)))
        frame = _run(config, search, run)
        table = candidate_table(frame, search)
        if on_generation:
            on_generation(search.n, search.n, table.loc[table["fitness"].idxmin()])
        generations, stopped = 1, "grid done"
    else:
        import cma

        rng = stream_rng(search.seed, SEARCH)
        options = {"bounds": [0.0, 1.0], "popsize": search.popsize, "seed": search.seed + 1, "verbose": -9,
                   "randn": lambda *shape: rng.standard_normal(shape),
                   # the search runs its budget out: no stop on flat or stagnant fitness
                   "tolfun": 0, "tolfunhist": 0, "tolflatfitness": 10 ** 9, "tolstagnation": 10 ** 9, "tolx": 0}
        es = cma.CMAEvolutionStrategy([0.5] * len(search.params), SIGMA0, options)
        total = search.popsize * math.ceil(budget / search.popsize)
        generations, stopped, frame, table = 0, f"budget of {total} candidates spent", None, None
        while search.n < total:
            us = np.clip(np.asarray(es.ask(), float), 0.0, 1.0)
            xs = [tuple(float(p.bounds[0] + u * (p.bounds[1] - p.bounds[0])) for p, u in zip(search.params, row))
                  for row in us]
            search = dataclasses.replace(search, candidates=search.candidates + tuple(xs))
            frame = _run(config, search, run)
            table = candidate_table(frame, search)
            es.tell(list(us), table["fitness"].to_numpy()[-len(xs):].tolist())
            generations += 1
            if on_generation:
                on_generation(search.n, total, table.loc[table["fitness"].idxmin()])
            if table["successes"].min() == 0:
                stopped = f"a candidate failed all {search.per} episodes"
                break
    worst = table.loc[table["fitness"].idxmin()]
    base = tuple(p for spec in config.perturb for p in parse_spec(spec))
    c = int(worst["candidate"])
    specs = [p.spec_string() for p in _with_values(base, search.applied(c * search.per))]
    result = {
        "method": search.method, "params": [p.name for p in search.params],
        "ranges": [[p.low, p.high] for p in search.params], "episodes_per_candidate": search.per,
        "candidates": search.n, "generations": generations, "stopped": stopped, "seed": search.seed,
        "worst": {"candidate": c, "x": {p.name: float(worst[p.name]) for p in search.params},
                  "applied": {p.name: p.value(float(worst[p.name])) for p in search.params},
                  "perturb": specs, "episodes": int(worst["episodes"]), "successes": int(worst["successes"]),
                  "success_rate": float(worst["success_rate"]),
                  "success_ci95": [float(worst["success_ci95_low"]), float(worst["success_ci95_high"])],
                  "cycle_time_mean_s": _clean(float(worst["cycle_time_mean_s"]))},
        "interval": "95% Wilson interval over the candidate's own episodes (biased low: chosen on them)",
        "all": [{k: _clean(v.item() if hasattr(v, "item") else v) for k, v in row.items()}
                for row in table.to_dict("records")],
    }
    out = Path(frame.attrs["dir"])
    result["condition"] = out.parent.name
    result["policy"] = out.parent.parent.name
    if not frame.attrs.get("from_store"):
        atomic_write_text(out / "worst_case.json", json.dumps(result, indent=2) + "\n")
    table.attrs["dir"] = str(out)
    table.attrs["from_store"] = bool(frame.attrs.get("from_store"))
    return table, result


def search_from_manifest(design: dict, records: pd.DataFrame) -> Search:
    """The search a store folder holds: its manifest's settings and its records' candidates."""
    params = tuple(ParamRange(p["kind"], p["param"], p["low"], p["high"], p["integer"]) for p in design["params"])
    per = int(design["episodes_per_candidate"])
    r = records.sort_values("episode")
    candidates = tuple(tuple(float(v) for v in row) for row in r[[p.column for p in params]].to_numpy()[::per])
    return Search(design["method"], params, int(design["seed"]), per, int(design.get("popsize") or 0),
                  int(design.get("grid") or 0), candidates)
