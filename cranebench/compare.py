"""`cranebench compare A B`: two policies, or two checkpoints, cell by cell over shared episode seeds.

Reads the stored records of both sides (`results/<policy>/<condition>/seed<S>/episodes.parquet`)
and pairs them by episode: with the same base seed, episode i has the same seed, log placement and
start state on both sides, so every comparison is paired. Per cell (condition):

- both success rates over the paired episodes;
- B - A success with Tango's score interval for a difference of paired proportions;
- the exact McNemar p of B's against A's successes;
- B - A mean cycle time and mean q1-q4 energy over the episodes that both sides completed
  successfully, each with a paired t interval and the paired t test's p;
- a flag where B is worse (fewer successes, longer cycles, more energy) at the 5% level after
  Holm's correction over every test of the table (three per cell).

A cell stored for one side only is an error that names the `cranebench eval` command to fill it.
Sampled designs and worst-case searches (`cranebench sensitivity`, `cranebench worst-case`) are
analyses of their own, not cells: a search's candidates depend on the policy, so its episodes do
not pair.
"""

from __future__ import annotations

import json
import math
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from cranebench.stats import (
    DIFFERENCE_SCORE,
    HOLM,
    MCNEMAR,
    PAIRED_T,
    holm,
    mcnemar_exact,
    paired_difference_interval,
    paired_mean_difference,
)

if TYPE_CHECKING:
    from rich.table import Table

ALPHA = 0.05
METRICS = ("success", "cycle time", "energy")


class CompareError(ValueError):
    """Bad input to compare or a store that cannot answer it; the message says what to do."""


@dataclass
class Side:
    spec: str  # as the user typed it (any POLICY that `cranebench eval` takes)
    name: str  # the results store's folder
    sha256: str | None  # of the policy as it is now; None where it cannot be resolved here


@dataclass
class Run:
    key: str  # the store's condition key
    label: str  # the perturbations as the user typed them
    specs: tuple[str, ...]  # --perturb arguments that reproduce the condition
    path: Path
    manifest: dict


@dataclass
class CellResult:
    label: str
    key: str
    pairs: int
    success_a: float
    success_b: float
    success_diff: tuple[float, float, float]  # B - A, low, high
    mcnemar_p: float
    both_succeeded: int
    cycle_time_diff: tuple[float, float, float, float]  # B - A (s), low, high, p
    energy_diff: tuple[float, float, float, float]  # B - A (kJ), low, high, p
    holm_p: dict[str, float] = field(default_factory=dict)
    worse: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class Comparison:
    a: Side
    b: Side
    results: Path
    seed: int
    cells: list[CellResult]

    @property
    def tests(self) -> int:
        return sum(not math.isnan(p) for c in self.cells for p in c.holm_p.values())


def _side(spec: str, results: Path) -> Side:
    from cranebench.policies import PolicyError, resolve

    try:
        ref = resolve(spec)
    except PolicyError as exc:
        # A policy no longer here whose records are still in the store compares from the store.
        if "/" not in spec and (results / spec).is_dir():
            return Side(spec, spec, None)
        raise CompareError(str(exc)) from None
    return Side(spec, ref.name, ref.sha256)


def _specs(manifest: dict) -> tuple[str, ...]:
    config = manifest.get("config") or {}
    if "perturb" in config:
        return tuple(config["perturb"])
    out = []
    for p in manifest.get("perturbations", []):
        params = ",".join(f"{k}={v}" for k, v in p.items() if k != "kind")
        out.append(f"{p['kind']}:{params}" if params else p["kind"])
    return tuple(out)


def _runs(results: Path, side: Side, seed: int) -> dict[str, Run]:
    """The finished evaluations of `side` at base seed `seed`, by condition key (designs left out)."""
    runs = {}
    for parquet in sorted((results / side.name).glob(f"*/seed{seed}/episodes.parquet")):
        run = parquet.parent
        manifest_path = run / "manifest.json"
        if not manifest_path.exists():
            continue
        try:
            manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError:
            raise CompareError(f"{manifest_path} is not valid JSON; the store is damaged there") from None
        if "design" in manifest:
            continue
        specs = _specs(manifest)
        runs[run.parent.name] = Run(run.parent.name, " + ".join(specs) or "nominal", specs, run, manifest)
    return runs


def _eval_command(side: Side, run: Run, episodes: int, seed: int, results: Path) -> str:
    perturb = "".join(f" --perturb {shlex.quote(s)}" for s in run.specs)
    return (f"cranebench eval {shlex.quote(side.spec)}{perturb} --episodes {episodes} --seed {seed} "
            f"--results {shlex.quote(str(results))}")


def _missing(have: Side, lack: Side, runs: list[Run], seed: int, results: Path) -> CompareError:
    names = ", ".join(r.label for r in runs)
    commands = " && ".join(_eval_command(lack, r, len(pd.read_parquet(r.path / "episodes.parquet", columns=["episode"])),
                                         seed, results) for r in runs)
    return CompareError(f"{lack.spec} has no evaluation of {names} at seed {seed} in {results} ({have.spec} has); "
                        f"fill {'it' if len(runs) == 1 else 'them'} with: {commands}")


def _check_policy(side: Side, run: Run) -> None:
    stored = run.manifest.get("policy_sha256")
    if side.sha256 and stored and stored != side.sha256:
        raise CompareError(f"{run.path} holds results of another {side.name} (policy sha256 stored {stored[:12]}..., "
                           f"now {side.sha256[:12]}...); evaluate {side.spec} into another --results")


def _cell(run_a: Run, run_b: Run) -> CellResult:
    cols = ["episode", "seed", "success", "cycle_time_s", "energy_q1_q4_J"]
    a = pd.read_parquet(run_a.path / "episodes.parquet", columns=cols)
    b = pd.read_parquet(run_b.path / "episodes.parquet", columns=cols)
    pairs = a.merge(b, on=["episode", "seed"], suffixes=("_a", "_b")).sort_values("episode")
    notes = []
    prov_a, prov_b = run_a.manifest.get("provenance") or {}, run_b.manifest.get("provenance") or {}
    for key, words in (("env_source_sha256", "env source"), ("model_sha256", "model files"), ("mujoco", "MuJoCo")):
        if prov_a.get(key) and prov_b.get(key) and prov_a[key] != prov_b[key]:
            notes.append(f"{run_a.label}: A and B ran on different {words}; the episodes share seeds, not the env")
    sa, sb = pairs["success_a"].to_numpy(bool), pairs["success_b"].to_numpy(bool)
    both = pairs[sa & sb]
    nan4 = (math.nan,) * 4
    return CellResult(
        label=run_a.label, key=run_a.key, pairs=len(pairs),
        success_a=float(sa.mean()) if len(sa) else math.nan, success_b=float(sb.mean()) if len(sb) else math.nan,
        success_diff=paired_difference_interval(sb, sa), mcnemar_p=mcnemar_exact(sb, sa) if len(sa) else math.nan,
        both_succeeded=len(both),
        cycle_time_diff=paired_mean_difference(both["cycle_time_s_b"], both["cycle_time_s_a"]) if len(both) else nan4,
        energy_diff=paired_mean_difference(both["energy_q1_q4_J_b"] / 1e3, both["energy_q1_q4_J_a"] / 1e3)
        if len(both) else nan4,
        notes=notes)


def compare(a: str, b: str, results: Path | str = Path("results"), seed: int = 0,
            perturb: tuple[str, ...] | list[str] | None = None) -> Comparison:
    """Line up the stored evaluations of `a` and `b` at base seed `seed`.

    `perturb` (specs as for `cranebench eval`, composed into one condition) picks one cell;
    without it every condition stored for either side is a cell, and one stored for one side only
    raises CompareError with the command that fills it.
    """
    from cranebench.evaluation import EvaluationError, check_folder, condition_key
    from cranebench.perturbations import PerturbationError, parse_spec

    results = Path(results)
    if not isinstance(seed, int) or seed < 0:
        raise CompareError(f"--seed must be an integer >= 0, got {seed}")
    try:
        check_folder("--results", results)
    except EvaluationError as exc:
        raise CompareError(str(exc)) from None
    if not results.is_dir():
        raise CompareError(f"results store {results} does not exist; run `cranebench eval` first")
    side_a, side_b = _side(a, results), _side(b, results)
    if side_a.name == side_b.name:
        raise CompareError(f"{a} and {b} are both stored as {side_a.name!r} in {results}: give two different policies")
    runs_a, runs_b = _runs(results, side_a, seed), _runs(results, side_b, seed)
    if perturb:
        try:
            key = condition_key(tuple(p for spec in perturb for p in parse_spec(spec)))
        except PerturbationError as exc:
            raise CompareError(str(exc)) from None
        label = " + ".join(perturb)
        if key not in runs_a and key not in runs_b:
            run = Run(key, label, tuple(perturb), results, {})
            raise CompareError(f"neither {a} nor {b} has an evaluation of {label} at seed {seed} in {results}; run: "
                               f"{_eval_command(side_a, run, 1000, seed, results)} && "
                               f"{_eval_command(side_b, run, 1000, seed, results)}")
        keys = [key]
    else:
        keys = sorted(set(runs_a) | set(runs_b), key=lambda k: (k != "nominal", (runs_a.get(k) or runs_b[k]).label))
        if not keys:
            run = Run("nominal", "nominal", (), results, {})
            raise CompareError(f"{results} holds no finished evaluation of {a} or {b} at seed {seed}; run: "
                               f"{_eval_command(side_a, run, 1000, seed, results)} && "
                               f"{_eval_command(side_b, run, 1000, seed, results)}")
    for have, lack, mine, theirs in ((side_a, side_b, runs_a, runs_b), (side_b, side_a, runs_b, runs_a)):
        gaps = [mine[k] for k in keys if k in mine and k not in theirs]
        if gaps:
            raise _missing(have, lack, gaps, seed, results)
    cells = []
    for k in keys:
        _check_policy(side_a, runs_a[k])
        _check_policy(side_b, runs_b[k])
        if runs_a[k].manifest.get("env_id") != runs_b[k].manifest.get("env_id"):
            raise CompareError(f"{runs_a[k].path} and {runs_b[k].path} are of different envs "
                               f"({runs_a[k].manifest.get('env_id')} and {runs_b[k].manifest.get('env_id')}); "
                               "their episodes do not pair")
        cell = _cell(runs_a[k], runs_b[k])
        if cell.pairs == 0:
            raise CompareError(f"{runs_a[k].path} and {runs_b[k].path} share no episode seeds")
        cells.append(cell)
    # Holm over every test of the table: success, cycle time and energy of each cell.
    pvalues = [p for c in cells for p in (c.mcnemar_p, c.cycle_time_diff[3], c.energy_diff[3])]
    adjusted = iter(holm(pvalues))
    for c in cells:
        worse_sign = (-1, 1, 1)  # B worse: fewer successes, longer cycles, more energy
        diffs = (c.success_diff[0], c.cycle_time_diff[0], c.energy_diff[0])
        for metric, sign, d in zip(METRICS, worse_sign, diffs):
            p = next(adjusted)
            c.holm_p[metric] = float(p)
            if p <= ALPHA and sign * d > 0:
                c.worse.append(metric)
    return Comparison(side_a, side_b, results, seed, cells)


# -- presentation ----------------------------------------------------------------------------
def _num(x: float, digits: int, signed: bool = True) -> str:
    if x is None or math.isnan(x):
        return "-"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def _interval(point: float, lo: float, hi: float, digits: int, scale: float = 1.0) -> str:
    if math.isnan(point):
        return "-"
    if math.isnan(lo):
        return _num(point * scale, digits)
    return f"{_num(point * scale, digits)} [{_num(lo * scale, digits)}, {_num(hi * scale, digits)}]"


def _pvalue(p: float) -> str:
    return "-" if math.isnan(p) else ("<0.001" if p < 0.001 else f"{p:.3f}")


HEADER = ["condition", "pairs", "A success", "B success", "B - A success (95% CI)", "McNemar p",
          "both succeeded", "B - A cycle time, s (95% CI)", "B - A energy, kJ (95% CI)", "B worse (Holm 5%)"]


def rows(comparison: Comparison) -> list[list[str]]:
    out = []
    for c in comparison.cells:
        out.append([c.label, str(c.pairs), f"{100 * c.success_a:.1f}%", f"{100 * c.success_b:.1f}%",
                    f"{_interval(*c.success_diff, 1, scale=100)} pp",
                    _pvalue(c.mcnemar_p), str(c.both_succeeded), _interval(*c.cycle_time_diff[:3], 2),
                    _interval(*c.energy_diff[:3], 2), ", ".join(c.worse) if c.worse else "no"])
    return out


def caption(comparison: Comparison) -> list[str]:
    c = comparison
    worse = [f"{cell.label} ({', '.join(cell.worse)})" for cell in c.cells if cell.worse]
    lines = [
        f"A = {c.a.spec}, B = {c.b.spec}; results store {c.results}, base seed {c.seed}: episode i has the same seed "
        "on both sides, so every comparison is paired over the episodes both hold.",
        f"Success difference in percentage points, with the {DIFFERENCE_SCORE}. McNemar p: the {MCNEMAR} of B "
        f"against A. Cycle time and q1-q4 energy: differences of the means over the episodes both completed "
        f"successfully, with the {PAIRED_T}.",
        f"B worse: B has fewer successes, longer cycles or more energy at the 5% level after the {HOLM} over the "
        f"{c.tests} tests of this table (success, cycle time and energy of each cell, where defined; two-sided).",
        ("B is worse in: " + "; ".join(worse) + ".") if worse else "B is worse in no cell at that level.",
    ]
    return lines + [n for cell in c.cells for n in cell.notes]


def to_markdown(comparison: Comparison) -> str:
    table = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    table += ["| " + " | ".join(r) + " |" for r in rows(comparison)]
    return "\n".join([f"# cranebench compare: {comparison.a.spec} against {comparison.b.spec}", "", *table, "",
                      "\n\n".join(caption(comparison)), ""])


def rich_table(comparison: Comparison) -> Table:
    from rich.table import Table

    table = Table(title=f"A = {comparison.a.spec}   B = {comparison.b.spec}   seed {comparison.seed}")
    for col in HEADER:
        table.add_column(col, overflow="fold")
    for r, cell in zip(rows(comparison), comparison.cells):
        style = "bold red" if cell.worse else None
        table.add_row(*r, style=style)
    return table
