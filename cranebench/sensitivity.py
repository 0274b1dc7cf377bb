"""Global sensitivity: a sampled design over perturbation parameters, one vector per episode.

`cranebench sensitivity POLICY --param slope.grade=0:0.3 --param mass.scale=1:1.1` draws a
space-filling design over the box (SALib: Saltelli's scheme on a scrambled Sobol' sequence, or
Morris trajectories), runs episode i under its own parameter vector, and estimates first-order
and total Sobol indices (or Morris elementary effects) of success, and of cycle time and energy
over successful episodes, with SALib's bootstrap intervals.

How a design lives in the results store (`cranebench.evaluation`): it is a condition of its own,

    results/<policy>/design-<method>_<kind.param>=<lo>..<hi>_.../seed<S>/

(prefixed by the `--perturb` condition, `dynamic-vehicle+design-...`, when there is one). Its
manifest holds the design under `design` (method, parameters and bounds, N, seed, Morris levels,
the SALib version that drew it); each record holds the episode's parameter values as
`x_<kind>.<param>` columns. The episodes of one block of the design (a Saltelli base sample's
A, AB_1..AB_D and B rows; a Morris trajectory's D + 1 points) share one seed, (seed, block) as
`cranebench eval` seeds its episode `block`: common random numbers, so the rows of a block differ
in their parameters alone, which is what the estimators difference. Seeded per row instead, a
binary success is mostly the episode's own log placement, and every parameter's total index comes
out near 1 and every first-order one near 0 (A-seed1, 5 parameters, N = 256: ST 0.74-1.14, S1
-0.15-0.04). The sampler is seeded with the same seed. Both samplers draw prefixes: the design of
N is the first rows of the design of 2N, so a larger N extends a stored design and a smaller one
is answered from it. A resume checks the stored records' parameter values against the design.

A parameter is `KIND.PARAM=LO:HI` over a numeric parameter of a kind (`cranebench perturbations`);
the kind's other parameters keep its defaults, or those of a `--perturb` of the same kind. A whole
number parameter (action-delay decisions) is drawn on [LO, HI + 1) and applied as the whole part,
so each value from LO to HI gets an equal share; its column holds the drawn value.

The indices of cycle time and energy use only the base samples (Sobol) or trajectories (Morris)
whose episodes all succeeded: they describe the parameters' effect where the policy succeeds.
`sensitivity.json` beside the records holds the analysis.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import pandas as pd

from cranebench.perturbations import KINDS, Perturbation, PerturbationError, parse_spec
from cranebench.seeding import BOOTSTRAP, derive_seed
from cranebench.store import atomic_write_text

if TYPE_CHECKING:
    from cranebench.evaluation import EvalConfig

METHODS = ("sobol", "morris")
OUTPUTS = (("success", "success"), ("cycle_time_s", "cycle time (s), successful episodes"),
           ("energy_q1_q4_J", "q1-q4 energy (J), successful episodes"))
RESAMPLES = 1000
CONF_LEVEL = 0.95
MIN_BLOCKS = 4  # fewer complete base samples (trajectories) than this: no indices for that output
KEY_MAX = 180  # a longer design name is shortened to a hash


def _salib_version() -> str | None:
    try:
        return version("SALib")
    except PackageNotFoundError:
        return None


def _num(v: float) -> str:
    return f"{float(v):.12g}"


# -- parameters ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParamRange:
    kind: str
    param: str
    low: float
    high: float
    integer: bool = False

    @property
    def name(self) -> str:
        return f"{self.kind}.{self.param}"

    @property
    def column(self) -> str:
        return f"x_{self.name}"

    @property
    def bounds(self) -> list[float]:
        """The sampled interval: [LO, HI + 1) for a whole-number parameter."""
        return [self.low, self.high + 1.0] if self.integer else [self.low, self.high]

    def value(self, x: float) -> float | int:
        """The applied value of a drawn `x`."""
        return int(min(self.high, math.floor(x))) if self.integer else float(x)


def parse_param(text: str) -> ParamRange:
    """`KIND.PARAM=LO:HI` -> ParamRange; PerturbationError (one line) if it is not valid."""
    lhs, eq, rhs = text.partition("=")
    kind, dot, param = lhs.strip().rpartition(".")
    if not eq or not dot or not kind or not param:
        raise PerturbationError(f"--param {text!r} must look like KIND.PARAM=LO:HI, e.g. slope.grade=0:0.3")
    if kind not in KINDS:
        raise PerturbationError(f"--param {text!r}: unknown perturbation kind {kind!r}; valid kinds: {', '.join(sorted(KINDS))}")
    fields = {f.name: f for f in dataclasses.fields(KINDS[kind])}
    numeric = [n for n, f in fields.items() if isinstance(f.default, (int, float)) and not isinstance(f.default, bool)]
    if param not in fields:
        raise PerturbationError(f"--param {text!r}: {kind} has no parameter {param!r}; numeric parameters: {', '.join(numeric) or 'none'}")
    if param not in numeric:
        raise PerturbationError(f"--param {text!r}: {kind}.{param} is not numeric; numeric parameters of {kind}: {', '.join(numeric) or 'none'}")
    lo_s, colon, hi_s = rhs.partition(":")
    try:
        if not colon:
            raise ValueError
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise PerturbationError(f"--param {text!r}: the range must be LO:HI with two numbers, e.g. {kind}.{param}=0:0.3") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        raise PerturbationError(f"--param {text!r}: the range needs finite LO < HI, got {lo_s}:{hi_s}")
    integer = isinstance(fields[param].default, int)
    if integer and (lo != int(lo) or hi != int(hi)):
        raise PerturbationError(f"--param {text!r}: {kind}.{param} is a whole number; give whole-number bounds")
    return ParamRange(kind, param, lo, hi, integer)


def _with_values(base: tuple[Perturbation, ...], values: dict[str, dict[str, Any]]) -> tuple[Perturbation, ...]:
    """`base` with each kind in `values` set to those parameters (a base of that kind is kept and
    changed, the first one; a kind not in `base` is added with its defaults)."""
    out = list(base)
    for kind, params in values.items():
        i = next((j for j, p in enumerate(out) if p.kind == kind), None)
        p = dataclasses.replace(out[i], **params) if i is not None else KINDS[kind](**params)
        p.validate()
        if i is None:
            out.append(p)
        else:
            out[i] = p
    return tuple(out)


def parse_params(texts: list[str] | tuple[str, ...], base_specs: tuple[str, ...] = ()) -> tuple[ParamRange, ...]:
    """Parse and check the `--param`s: known names, no repeats, and every corner of the box valid
    for its kind (against the `--perturb` base, if any)."""
    if not texts:
        raise PerturbationError("sensitivity needs at least one --param KIND.PARAM=LO:HI, e.g. --param slope.grade=0:0.3")
    params = tuple(parse_param(t) for t in texts)
    names = [p.name for p in params]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise PerturbationError(f"--param {repeated[0]} is given more than once; give each parameter one range")
    base = tuple(p for spec in base_specs for p in parse_spec(spec))
    for kind in dict.fromkeys(p.kind for p in params):
        mine = [p for p in params if p.kind == kind]
        for corner in range(2 ** len(mine)):
            vals = {p.param: p.value(p.high if corner >> k & 1 else p.low) for k, p in enumerate(mine)}
            try:
                _with_values(base, {kind: vals})
            except PerturbationError as exc:
                ranges = ", ".join(f"{p.name}={_num(p.low)}:{_num(p.high)}" for p in mine)
                raise PerturbationError(f"--param {ranges} leaves the valid range: {exc}") from None
    return params


# -- the design ------------------------------------------------------------------------------
class ParamTable:
    """A parameter vector per episode (`row(i)`, in the order of `params`), as the results store
    runs it (`EvalConfig.design`): episode i is seeded from (seed, `seed_index(i)`), built with
    `perturbations`, and recorded with `values`. Subclasses are frozen dataclasses."""

    params: tuple[ParamRange, ...]

    def row(self, episode: int) -> tuple[float, ...]:
        raise NotImplementedError

    def seed_index(self, episode: int) -> int:
        return episode

    def applied(self, episode: int) -> dict[str, dict[str, Any]]:
        values: dict[str, dict[str, Any]] = {}
        for p, x in zip(self.params, self.row(episode)):
            values.setdefault(p.kind, {})[p.param] = p.value(x)
        return values

    def perturbations(self, base: tuple[Perturbation, ...], episode: int) -> tuple[Perturbation, ...]:
        return _with_values(base, self.applied(episode))

    def values(self, episode: int) -> dict[str, float]:
        """The record columns of episode i: its drawn parameter values."""
        return {p.column: float(x) for p, x in zip(self.params, self.row(episode))}

    def mismatch(self, records: list[dict]) -> str | None:
        """Which stored record's parameter values differ from this table's row, in words."""
        for r in records:
            i = r["episode"]
            if i >= self.episodes:
                continue
            for p, x in zip(self.params, self.row(i)):
                stored = r.get(p.column)
                if stored is None or not math.isclose(stored, x, rel_tol=1e-12, abs_tol=1e-12):
                    return f"episode {i} has {p.column}={stored}, the design draws {x}"
        return None


@dataclass(frozen=True)
class Design(ParamTable):
    """A sampled design: `rows[i]` is episode i's parameter vector, in the order of `params`."""

    method: str
    params: tuple[ParamRange, ...]
    n: int
    seed: int
    levels: int
    rows: tuple[tuple[float, ...], ...]

    @property
    def episodes(self) -> int:
        return len(self.rows)

    def row(self, episode: int) -> tuple[float, ...]:
        return self.rows[episode]

    @property
    def rows_per_block(self) -> int:
        return len(self.params) + (2 if self.method == "sobol" else 1)

    def seed_index(self, episode: int) -> int:
        """One seed per block of the design (common random numbers within a block)."""
        return episode // self.rows_per_block

    @property
    def key(self) -> str:
        """The condition's name in the store; N is not part of it (designs are prefixes)."""
        method = "sobol" if self.method == "sobol" else f"morris{self.levels}"
        key = "design-" + "_".join([method] + [f"{p.name}={_num(p.low)}..{_num(p.high)}" for p in self.params])
        if len(key) > KEY_MAX:
            import hashlib

            key = f"design-{method}_{len(self.params)}params_{hashlib.sha256(key.encode()).hexdigest()[:12]}"
        return key

    def identity(self) -> dict:
        """What a stored design must match to be resumed or extended."""
        return {"method": self.method, "seed": self.seed, "levels": self.levels if self.method == "morris" else None,
                "episode_seeds": "per block",
                "params": [{"name": p.name, "kind": p.kind, "param": p.param, "low": p.low, "high": p.high,
                            "integer": p.integer, "bounds": p.bounds} for p in self.params]}

    def describe(self) -> dict:
        return {**self.identity(), "n": self.n, "episodes": self.episodes, "rows_per_block": self.rows_per_block,
                "calc_second_order": False if self.method == "sobol" else None, "salib": _salib_version(),
                "columns": [p.column for p in self.params]}



def problem(params: list[dict] | tuple[ParamRange, ...]) -> dict:
    """SALib's problem definition of a design's parameters (ParamRanges or their manifest dicts)."""
    items = [p if isinstance(p, dict) else {"name": p.name, "bounds": p.bounds} for p in params]
    return {"num_vars": len(items), "names": [p["name"] for p in items], "bounds": [list(p["bounds"]) for p in items]}


def make_design(params: tuple[ParamRange, ...], method: str = "sobol", n: int = 64, seed: int = 0,
                levels: int = 4) -> Design:
    if method not in METHODS:
        raise PerturbationError(f"--method must be sobol or morris, got {method!r}")
    if not isinstance(n, int) or n < 2:
        raise PerturbationError(f"--n must be an integer >= 2, got {n}")
    if method == "sobol" and n & (n - 1):
        raise PerturbationError(f"--n must be a power of 2 for a Sobol' design (2, 4, 8, ...), got {n}")
    if method == "morris" and (levels < 2 or levels % 2):
        raise PerturbationError(f"--levels must be an even integer >= 2, got {levels}")
    if not isinstance(seed, int) or seed < 0:
        raise PerturbationError(f"--seed must be an integer >= 0, got {seed}")
    prob = problem(params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if method == "sobol":
            from SALib.sample import sobol

            x = sobol.sample(prob, n, calc_second_order=False, seed=seed)
        else:
            from SALib.sample import morris

            x = morris.sample(prob, n, num_levels=levels, seed=seed)
    return Design(method, tuple(params), n, seed, levels, tuple(tuple(float(v) for v in row) for row in x))


# -- analysis --------------------------------------------------------------------------------
def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_clean(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


def _complete_blocks(frame: pd.DataFrame, size: int, column: str) -> np.ndarray:
    """Indices of the rows of the blocks (base samples, trajectories) whose episodes all succeeded."""
    ok = frame["success"].to_numpy(bool).reshape(-1, size).all(axis=1)
    if column == "success":
        ok[:] = True
    return np.flatnonzero(np.repeat(ok, size))


def analyze(frame: pd.DataFrame, design: dict, resamples: int = RESAMPLES, conf_level: float = CONF_LEVEL) -> dict:
    """Sobol indices (S1, ST with bootstrap half-widths) or Morris statistics of each output.

    `frame`: the design's records, one per row of the design, with `episode`, `success`,
    `cycle_time_s`, `energy_q1_q4_J` and the `x_<kind>.<param>` columns. `design`: the manifest's
    `design` dict (`Design.describe()`). Indices of a constant output are None, with a note.
    """
    params = design["params"]
    prob = problem(params)
    columns = [f"x_{p['name']}" for p in params]
    frame = frame.sort_values("episode").reset_index(drop=True)
    size = len(params) + (2 if design["method"] == "sobol" else 1)
    if len(frame) == 0 or len(frame) % size:
        raise ValueError(f"a {design['method']} design over {len(params)} parameters needs a multiple of {size} records, got {len(frame)}")
    missing = [c for c in columns if c not in frame]
    if missing:
        raise ValueError(f"the records lack the design columns {', '.join(missing)}")
    seed = bootstrap_seed(int(design.get("seed", 0)))
    out = {"method": design["method"], "params": prob["names"], "bounds": prob["bounds"],
           "ranges": [[p["low"], p["high"]] for p in params], "n": design.get("n"),
           "episodes": len(frame), "conf_level": conf_level, "resamples": resamples, "bootstrap_seed": seed,
           "interval": ("half-width of SALib's normal bootstrap interval over base samples" if design["method"] == "sobol"
                        else "half-width of SALib's bootstrap interval of mu_star over trajectories"),
           "outputs": {}}
    for column, label in OUTPUTS:
        rows = _complete_blocks(frame, size, column)
        y = frame[column].to_numpy(float)[rows]
        res: dict[str, Any] = {"label": label, "episodes": len(rows), "blocks": len(rows) // size,
                               "mean": float(y.mean()) if len(y) else None, "note": None}
        nan = [math.nan] * len(params)
        keys = ("S1", "S1_conf", "ST", "ST_conf") if design["method"] == "sobol" else ("mu", "mu_star", "sigma", "mu_star_conf")
        if len(rows) // size < MIN_BLOCKS:
            res.update({k: nan for k in keys})
            res["note"] = f"fewer than {MIN_BLOCKS} complete blocks of successful episodes"
        elif np.var(y) == 0:
            res.update({k: nan for k in keys})
            res["note"] = "the output is constant over the design"
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if design["method"] == "sobol":
                    from SALib.analyze import sobol

                    si = sobol.analyze(prob, y, calc_second_order=False, num_resamples=resamples,
                                       conf_level=conf_level, seed=seed)
                else:
                    from SALib.analyze import morris

                    x = frame[columns].to_numpy(float)[rows]
                    si = morris.analyze(prob, x, y, num_resamples=resamples, conf_level=conf_level,
                                        num_levels=int(design["levels"]), seed=seed)
            res.update({k: [float(v) for v in np.asarray(si[k], float)] for k in keys})
        out["outputs"][column] = res
    return _clean(out)


def bootstrap_seed(seed: int) -> int:
    """The seed of SALib's bootstrap, from the design's; never 0, which SALib's Sobol analysis
    (1.6) takes for no seed at all."""
    return derive_seed(seed, BOOTSTRAP) or 1


def write_analysis(analysis: dict, folder: Path) -> Path:
    path = Path(folder) / "sensitivity.json"
    atomic_write_text(path, json.dumps(analysis, indent=2) + "\n")
    return path


# -- running ---------------------------------------------------------------------------------
def sensitivity_config(policy: str, params: list[str], method: str = "sobol", n: int = 64, seed: int = 0,
                       levels: int = 4, perturb: tuple[str, ...] = (), results_dir: str | Path = "results",
                       workers: int = 1, batch: int = 8, backend: str = "local", address: str | None = None) -> EvalConfig:
    """The evaluation config of a design (PerturbationError or EvaluationError if input is bad)."""
    from cranebench.evaluation import EvalConfig

    perturb = tuple(perturb)
    for spec in perturb:
        parse_spec(spec)
    if not isinstance(seed, int) or seed < 0:
        raise PerturbationError(f"--seed must be an integer >= 0, got {seed}")
    ranges = parse_params(params, perturb)
    design = make_design(ranges, method, n, seed, levels)
    config = EvalConfig(policy=policy, perturb=perturb, episodes=design.episodes, seed=seed, workers=workers,
                        batch=batch, trajectories=0, results_dir=str(results_dir), backend=backend,
                        address=address, design=design)
    config.validate()
    return config


def finish(frame: pd.DataFrame) -> dict:
    """Analyse a finished design's records; write sensitivity.json unless they came from a larger
    stored design (which is then left as it is)."""
    manifest = json.loads((Path(frame.attrs["dir"]) / "manifest.json").read_text())
    design = {**manifest["design"], "n": frame.attrs["design_n"]}
    analysis = analyze(frame, design)
    analysis["policy"] = manifest["policy_name"]
    analysis["condition"] = manifest["condition"]
    analysis["perturbations"] = manifest["perturbations"]
    if not frame.attrs.get("from_store"):
        write_analysis(analysis, Path(frame.attrs["dir"]))
    return analysis


def sensitivity(policy: str, params: list[str], method: str = "sobol", n: int = 64, seed: int = 0, levels: int = 4,
                perturb: tuple[str, ...] = (), results_dir: str | Path = "results", workers: int = 1,
                batch: int = 8, progress: Callable[[int, int, int, float], None] | None = None,
                command: str | None = None) -> tuple[pd.DataFrame, dict]:
    """The notebook face of `cranebench sensitivity`: run (or resume) the design, return its
    records and the analysis."""
    from cranebench.evaluation import run_evaluation

    config = sensitivity_config(policy, params, method, n, seed, levels, perturb, results_dir, workers, batch)
    frame = run_evaluation(config, progress=progress, command=command)
    return frame, finish(frame)


# -- display ---------------------------------------------------------------------------------
def _pm(v, conf) -> str:
    if v is None:
        return "-"
    return f"{v:.2f} ± {conf:.2f}" if conf is not None else f"{v:.2f}"


def tables(analysis: dict, title: str) -> list:
    """Rich tables of an analysis: one per output, a row per parameter."""
    from rich.table import Table

    out = []
    sobol = analysis["method"] == "sobol"
    for column, res in analysis["outputs"].items():
        what = f"{res['episodes']} episodes" + ("" if column == "success" else f", {res['blocks']} complete blocks")
        t = Table(title=f"{title} | {res['label']} ({what})", caption=res["note"])
        t.add_column("parameter")
        t.add_column("range")
        heads = (("S1 (± 95%)", "S1", "S1_conf"), ("ST (± 95%)", "ST", "ST_conf")) if sobol else \
            (("mu* (± 95%)", "mu_star", "mu_star_conf"), ("mu", "mu", None), ("sigma", "sigma", None))
        for head, *_ in heads:
            t.add_column(head, justify="right")
        for i, (name, (lo, hi)) in enumerate(zip(analysis["params"], analysis["ranges"])):
            cells = [_pm(res[k][i], res[c][i] if c else None) for _, k, c in heads]
            t.add_row(name, f"{_num(lo)} to {_num(hi)}", *cells)
        out.append(t)
    return out
