"""The report: tables and figures from the results store and the policies' training logs.

Writes `report.md`, `report.pdf` (HTML rendered by weasyprint), `report.html` (the same HTML with
the figures inline, for a browser), `figures/*.png` and, where policies are training seeds of one
recipe (`<recipe>-seed<k>`), `recipes.json` with their aggregates over seeds. Every number comes
from the stored records, every figure has a numbered caption, conditions are named as a user types
them (`slope`, `slope:grade=0.25`), and section 10 lists the command that produced each evaluation.
"""

from __future__ import annotations

import base64
import dataclasses
import itertools
import json
import math
import platform
import re
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd

from cranebench.artifacts import CONFIG_FILE, LOG_FILE, META_FILE, SAMPLED_SUFFIX
from cranebench.identity import __version__
from cranebench.perturbations import PerturbationError, presets
from cranebench.stats import (
    holm,
    mcnemar_exact,
    mean_interval,
    retention_score_interval,
    wilson_interval,
)
from cranebench.store import SEQUENCE_TIMES_S, condition_key, read_frames  # the grasp sequence's times (paper Fig. 6)

# The paper's numbers (Andersson et al. 2021, Table I and sec. IV-B), shown beside ours.
PAPER_PERFORMANCE = {"A": (0.97, 3.6, 1.0, "35e6"), "B": (0.81, 4.6, 0.39, "80e6"),
                     "C": (0.84, 4.9, 0.22, "80e6"), "D": (0.93, 4.0, 0.32, "80e6")}
PAPER_RETENTION = {
    "A": {"dynamic-vehicle": "83%", "slope": "51%", "position-noise-1r": "100%", "position-noise-2r": "97%",
          "orientation-noise": ">= 97%", "mass": ">= 96%"},
    "B": {"dynamic-vehicle": "33%", "slope": "25-45%", "position-noise-1r": "100%", "position-noise-2r": ">= 90%",
          "orientation-noise": "85%", "mass": ">= 96%"},
    "C": {"dynamic-vehicle": "53%", "slope": "25-45%", "position-noise-1r": ">= 98%", "position-noise-2r": ">= 90%",
          "orientation-noise": ">= 96%", "mass": ">= 96%"},
    "D": {"dynamic-vehicle": "42%", "slope": "25-45%", "position-noise-1r": ">= 98%", "position-noise-2r": ">= 90%",
          "orientation-noise": ">= 96%", "mass": ">= 96%"},
}
# The paper's policy each of ours is compared with: a policy `<recipe>-seed<k>` is its recipe's;
# the energy recipe E (`cranebench train --energy`) with the paper's D, its best energy policy.
PAPER_COUNTERPART = {"E": "D", "AR": "A"}  # AR: recipe A trained under domain randomization
# The paper's order of conditions (sec. IV-B); anything else follows, sorted by name and value.
PAPER_ORDER = ("nominal", "dynamic-vehicle", "slope", "position-noise-1r", "position-noise-2r",
               "orientation-noise", "mass")
ACTUATOR_AXES = {"q1": ("slewing pillar", "rad"), "q2": ("lift cylinder", "m"), "q3": ("jib cylinder", "m"),
                 "q4": ("telescope", "m"), "q5": ("rotator", "rad"), "q6": ("grapple cylinder", "m")}
FORMATS = {"md": ("md",), "pdf": ("pdf",), "html": ("html",), "both": ("md", "pdf"), "all": ("md", "pdf", "html")}
# Small multiples per figure file: columns (policies) and rows (conditions) before the next file.
MAX_COLUMNS = 4
MAX_ROWS = 6
FIGURE_DPI = 120
# Policies named `<recipe>-seed<k>` are training seed k of a recipe; the recipe table aggregates them.
SEED_POLICY = re.compile(rf"(.+)-seed(\d+)({re.escape(SAMPLED_SUFFIX)})?")  # NAME+sampled: recipe RECIPE+sampled
SEEDS_METHOD = "Student t over training seeds, n-1 df"


class ReportError(ValueError):
    """The results store is missing, empty or unreadable; the message says what was expected."""


@dataclass
class Evaluation:
    policy: str
    condition: str  # the store's key
    label: str  # as a user names it: the preset's name, else the spec (`slope:grade=0.25`)
    seed: int
    path: Path
    manifest: dict
    records: pd.DataFrame


def _preset_labels() -> dict[str, str]:
    try:
        found = presets()
    except PerturbationError:  # a malformed user preset: name conditions by their specs instead
        return {}
    return {condition_key(p.perturbations): name for name, p in found.items()}


def _spec_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return str(v)


def _perturbation_label(p: dict, preset_names: dict[str, str]) -> str | None:
    """The shortest spec that names the perturbation `p` (a manifest entry) and parses back to it:
    the preset's name, the kind with the parameters that differ from its defaults, or all of them."""
    from cranebench.perturbations import KINDS, parse_spec

    kind, params = p.get("kind"), {k: v for k, v in p.items() if k != "kind"}
    if kind not in KINDS:
        return None
    cls = KINDS[kind]
    try:
        target = condition_key((cls(**params),))
    except (TypeError, ValueError):
        return None
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    changed = {k: v for k, v in params.items() if defaults.get(k) != v}
    candidates = [preset_names[target]] if target in preset_names else []
    for chosen in (changed, params):
        args = ",".join(f"{k}={_spec_value(v)}" for k, v in chosen.items())
        candidates.append(f"{kind}:{args}" if args else kind)
    for spec in candidates:
        try:
            if condition_key(parse_spec(spec)) == target:
                return spec
        except (PerturbationError, TypeError, ValueError):
            continue
    return None


def condition_label(key: str, manifest: dict, preset_names: dict[str, str] | None = None) -> str:
    """The condition as a user names it on the command line: a preset's name (`slope`), a spec
    (`slope:grade=0.25`), specs joined by ` + ` for composed perturbations; the store key for a
    sampled design or where no spec parses back to the stored perturbations."""
    preset_names = _preset_labels() if preset_names is None else preset_names
    if key in preset_names:
        return preset_names[key]
    perts = manifest.get("perturbations") or []
    if "design" in manifest or not perts:
        return key
    labels = [_perturbation_label(p, preset_names) for p in perts]
    return key if None in labels else " + ".join(labels)


def condition_order(label: str) -> tuple:
    """Sort key of a condition label: the paper's order first, then by name with numbers by value."""
    if label in PAPER_ORDER:
        return (0, PAPER_ORDER.index(label), ())
    tokens = []
    for t in re.split(r"(\d+(?:\.\d+)?(?:e[-+]?\d+)?)", label):
        if t:
            tokens.append((0, float(t), "") if t[0].isdigit() else (1, 0.0, t))
    return (1, 0, tuple(tokens))


def load_store(results: Path) -> list[Evaluation]:
    results = Path(results)
    if not results.is_dir():
        raise ReportError(f"results store {results} does not exist; run `cranebench eval` or `cranebench suite` first")
    labels = _preset_labels()
    found = []
    for parquet in sorted(results.glob("*/*/seed*/episodes.parquet")):
        run = parquet.parent
        manifest_path = run / "manifest.json"
        if not manifest_path.exists():
            continue
        manifest = json.loads(manifest_path.read_text())
        condition = run.parent.name
        found.append(Evaluation(run.parent.parent.name, condition, condition_label(condition, manifest, labels),
                                int(run.name.removeprefix("seed")), run, manifest, pd.read_parquet(parquet)))
    if not found:
        raise ReportError(f"results store {results} holds no finished evaluation (no */*/seed*/episodes.parquet)")
    return sorted(found, key=lambda e: (e.policy, condition_order(e.label), e.seed))


def cells(evals: list[Evaluation], condition: str | None = None) -> list[Evaluation]:
    """One evaluation per (policy, condition), the lowest seed, sampled designs left out; in the
    order policy, then condition (paper order)."""
    chosen: dict[tuple[str, str], Evaluation] = {}
    for e in evals:
        if "design" in e.manifest or (condition is not None and e.condition != condition):
            continue
        if (e.policy, e.condition) not in chosen or e.seed < chosen[(e.policy, e.condition)].seed:
            chosen[(e.policy, e.condition)] = e
    return sorted(chosen.values(), key=lambda e: (e.policy, condition_order(e.label)))


def _conditions(evals: list[Evaluation]) -> list[tuple[str, str]]:
    """(key, label) of every condition of `evals`, in the paper's order."""
    seen = {e.condition: e.label for e in evals}
    return sorted(seen.items(), key=lambda kv: condition_order(kv[1]))


def _chunks(items: list, n: int) -> list[list]:
    """`items` in as few chunks of at most `n` as they need, of sizes as equal as may be (11 in
    chunks of at most 9: 6 and 5, not 9 and 2)."""
    size = math.ceil(len(items) / math.ceil(len(items) / n)) if items else n
    return [items[i:i + size] for i in range(0, len(items), size)] or [[]]


def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def _ci(lo: float, hi: float) -> str:
    return "-" if math.isnan(lo) else f"{100 * lo:.1f}-{100 * hi:.1f}%"


def _p(p: float) -> str:
    return "-" if p is None or math.isnan(p) else ("<0.001" if p < 0.001 else f"{p:.3f}")


def _interval(m: float, lo: float, hi: float, digits: int = 2) -> str:
    """"3.45 [3.30, 3.60]"; the mean alone without an interval; "-" without a mean."""
    if math.isnan(m):
        return "-"
    return f"{m:.{digits}f}" if math.isnan(lo) else f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _mean_ci(values, scale: float = 1.0, digits: int = 2) -> str:
    """Mean of `values` / `scale` with its t interval, e.g. "3.45 [3.30, 3.60]"; "-" when empty."""
    return _interval(*mean_interval(np.asarray(values, dtype=float) / scale), digits=digits)


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _training_meta(run: Path) -> dict:
    """A run folder's `metadata.json`, or {} where it has none (a run still training)."""
    path = run / META_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def _parent_run(parent: str, policies_dir: Path) -> Path | None:
    """The run folder of `demo_policy` PARENT as training resolved it: a policy name (this report's
    policies folder, then the user's and the package's) or a path (from here, then from the package's
    checkout, where committed runs such as `checkpoints/ablation/RUN` live)."""
    from cranebench.artifacts import PACKAGE_POLICIES_DIR, POLICIES_DIR

    for folder in (policies_dir / parent, POLICIES_DIR / parent, PACKAGE_POLICIES_DIR / parent, Path(parent),
                   PACKAGE_POLICIES_DIR.parent / parent):
        if (folder / CONFIG_FILE).exists():
            return folder
    return None


def training_lineage(policies_dir: Path, name: str) -> list[tuple[str, dict, dict]]:
    """(label, config, metadata) of the policy `name`, then of each run it started from, oldest
    last: a run that starts from another's weights (`init=weights`) or clones its actions
    (`init=policy`) needs that run's training too. Ends where a run starts otherwise, or where
    its parent's folder is not found (then the last entry has an empty config, labelled by name)."""
    chain: list[tuple[str, dict, dict]] = []
    folder: Path | None = policies_dir / name
    label, seen = name, set()
    while True:
        if folder is None or not (folder / CONFIG_FILE).exists() or folder.resolve() in seen:
            if chain:
                chain.append((label, {}, {}))
            return chain
        seen.add(folder.resolve())
        cfg = json.loads((folder / CONFIG_FILE).read_text())["config"]
        chain.append((label, cfg, _training_meta(folder)))
        parent = cfg.get("demo_policy") if cfg.get("init") in ("weights", "policy") else None
        if not parent:
            return chain
        folder, label = _parent_run(str(parent), policies_dir), str(parent)


def _lineage_totals(chain: list[tuple[str, dict, dict]]) -> tuple[int, float, int, bool]:
    """PPO steps, wall time (s) and demonstration samples over a lineage, and whether every run
    in it was found with its metadata."""
    steps = sum(int(m.get("steps", 0)) for _, _, m in chain)
    wall = sum(float(m.get("wall_time_s", 0.0)) for _, _, m in chain)
    demo = sum(int(m.get("demo_samples", 0) or 0) for _, _, m in chain)
    return steps, wall, demo, all("steps" in m for _, _, m in chain)


# -- tables ----------------------------------------------------------------------------------
def performance_rows(evals: list[Evaluation], reference: str, policies_dir: Path) -> tuple[list[str], list[list[str]]]:
    """One row per policy of its nominal cell: the lowest evaluation seed's, as every table's (`cells`)."""
    nominal = {e.policy: e for e in cells(evals, "nominal")}
    ref = nominal.get(reference)
    ref_energy = float(ref.records.loc[ref.records["success"], "energy_q1_q4_J"].mean()) if ref is not None else math.nan
    header = ["policy", "episodes", "success", "95% CI", "mean cycle time (s, 95% CI)", f"energy rel. to {reference}",
              "mean q1-q4 energy (kJ, 95% CI)", "training steps", "paper: success / time / energy / steps"]
    rows = []
    for name in sorted(nominal):
        r = nominal[name].records
        n, k = len(r), int(r["success"].sum())
        ok = r[r["success"]]
        energy = float(ok["energy_q1_q4_J"].mean()) if k else math.nan
        trained = trained_name(name)
        meta = _training_meta(policies_dir / trained)
        steps = meta.get("steps")
        chain = training_lineage(policies_dir, trained)
        if steps and len(chain) > 1:  # the runs it started from trained too
            total, _, demo, complete = _lineage_totals(chain)
            steps = f"{total:,}{'' if complete else '+'} over {len(chain)} runs" + (f" + {demo:,} demo" if demo else "")
        elif steps and meta.get("demo_samples"):
            steps = f"{steps:,} + {meta['demo_samples']:,} demo"
        counterpart = paper_counterpart(name)
        paper = PAPER_PERFORMANCE.get(counterpart)
        rows.append([name, n, _pct(k / n), _ci(*wilson_interval(k, n)), _mean_ci(ok["cycle_time_s"]),
                     f"{energy / ref_energy:.2f}" if k and ref_energy == ref_energy else "-",
                     _mean_ci(ok["energy_q1_q4_J"], 1e3, 1),
                     (steps if isinstance(steps, str) else f"{steps:,}") if steps else "-",
                     f"{counterpart}: " + " / ".join(str(v) for v in paper) if paper else "-"])
    return header, rows


def training_origins(policies_dir: Path, names: list[str]) -> list[str]:
    """One line per trained policy: how it started, its reward, seed and budget."""
    lines = []
    for name in names:
        run = policies_dir / trained_name(name)
        cfg_path = run / CONFIG_FILE
        if not cfg_path.exists():
            continue
        cfg = json.loads(cfg_path.read_text())["config"]
        meta = _training_meta(run)
        lesson = cfg.get("start_lesson", 0)
        n_lessons = meta.get("n_lessons")
        where = ("on the full task" if n_lessons is not None and lesson >= n_lessons - 1
                 else f"through the curriculum from lesson {lesson}")
        if cfg.get("init") == "scripted":
            profile = cfg.get("demo_profile", "reference")
            start = f"behaviour clone of the scripted controller ({profile} profile), then PPO {where}"
        elif cfg.get("init") == "policy":
            start = f"behaviour clone of the trained policy {cfg.get('demo_policy')}, then PPO {where}"
        elif cfg.get("init") == "weights":
            start = f"the trained policy {cfg.get('demo_policy')}'s own weights"
            if cfg.get("aim_depth_m"):
                start += f", aimed {cfg['aim_depth_m'] * 100:g} cm deeper"
            start += f", then PPO {where}"
        else:
            start = f"PPO from random weights {where}"
        if cfg.get("lesson_mix"):
            start += f", rehearsing lessons {cfg.get('lesson_mix_from', 0)}+ in {cfg['lesson_mix']:.0%} of episodes"
        start += f", gamma {cfg.get('gamma', 0.995):g}"
        if cfg.get("perturb"):
            start += f", under {' + '.join(cfg['perturb'])}"
        if cfg.get("randomize"):
            start += f", randomized per episode: {', '.join(cfg['randomize'])}"
        if cfg.get("grasp_shaping"):
            start += f", grasp potential {cfg['grasp_shaping']:g}"
        if cfg.get("miss_shaping"):
            start += f", miss potential {cfg['miss_shaping']:g}"
        if cfg.get("failure_penalty"):
            start += f", failures charged {cfg['failure_penalty']:g}"
        if cfg.get("drop_penalty"):
            start += f", dropped logs charged {cfg['drop_penalty']:g}"
        if cfg.get("start_jitter", 1.0) != 1.0:
            start += f", start jitter x{cfg['start_jitter']:g}"
        if cfg.get("claw_plane_from", 4) != 4:
            start += f", claws on the plane from lesson {cfg['claw_plane_from']}"
        if cfg.get("train_time_limit_s"):
            start += f", training episodes cut at {cfg['train_time_limit_s']:g} s"
        reward = (f"success reward / (1 + E / {cfg.get('energy_scale_J', 1e4) / 1e3:g} kJ)^{cfg.get('energy_exponent', 1.0):g}"
                  if cfg.get("energy") else "no energy term")
        if cfg.get("success_time_scale_s"):
            reward += f", success reward x exp(-t / {cfg['success_time_scale_s']:g} s)"
        if cfg.get("shaping_weight", 0.02) == 0:
            reward += ", no shaping"
        minutes = f"{meta['wall_time_s'] / 60:.0f} min" if "wall_time_s" in meta else ""
        budget = f"{meta['steps']:,} PPO steps in {minutes}" if "steps" in meta and minutes else "no metadata"
        if "run_steps" in meta:  # shipped from a checkpoint of a longer run (scripts/ship_policy.py)
            if meta.get("checkpoint") == "soup":  # the run's soup stage (cranebench.soup)
                budget = (f"the soup stage's average of {len(meta.get('ingredients', []))} fine-tunes of the run's "
                          f"weights at {meta['run_steps']:,} steps, aimed {meta.get('aim_depth_m', 0) * 100:g} cm deeper; "
                          f"{meta['steps']:,} PPO steps in all ({minutes})")
            elif meta.get("checkpoint") == "last":  # scripts/ship_policy.py --last
                budget = f"the last weights of a {meta['run_steps']:,}-step run ({minutes})"
            elif not meta.get("finished", True) and "planned_steps" in meta:
                budget = (f"the best checkpoint at {meta['steps']:,} of the {meta['run_steps']:,} steps trained so "
                          f"far ({minutes}) of a {meta['planned_steps']:,}-step run")
            else:
                budget = f"the best checkpoint at {meta['steps']:,} of a {meta['run_steps']:,}-step run ({minutes})"
        chain = training_lineage(policies_dir, name)
        if len(chain) > 1:
            parts = []
            for label, _, m in chain[1:]:
                parts.append(f"{label} ({m['steps']:,} steps, {m.get('wall_time_s', 0.0) / 60:.0f} min)" if "steps" in m
                             else f"{label} (not found)")
            total, wall, demo, complete = _lineage_totals(chain)
            budget += (f"; started from {' <- '.join(parts)}: {total:,} PPO steps in {wall / 60:.0f} min in all"
                       + (f" and {demo:,} demonstration samples" if demo else "")
                       + ("" if complete else ", and more not found"))
        lines.append(f"{name}: {start}; {reward}; seed {cfg.get('seed')}; {budget}")
    return lines


SENSITIVITY_CAPTION = (
    "Table {n}. Success: over all episodes, 95% Wilson interval. Retention: perturbed over nominal success on the "
    "episodes that share seeds with the nominal run, with the score interval for a ratio of paired "
    "proportions (Tang, Tang & Chan 2003). McNemar p: exact two-sided test of perturbed against nominal "
    "success on those episodes. Holm 5%: whether success differs from nominal after Holm's correction "
    "over the {m} tests of this table, with the adjusted p. Cycle time and energy: means over "
    "successful cycles only, with Student t 95% intervals. Rows follow the paper's order: nominal first "
    "(the reference of retention), then dynamic vehicle, slope, position noise 1r and 2r, orientation "
    "noise, mass, then any other condition; conditions are named as on the command line.")


def _paired_success(e: Evaluation, nominal: Evaluation) -> tuple[np.ndarray, np.ndarray]:
    """Success of `e` and of its nominal run over the episodes both ran, aligned by episode."""
    pairs = e.records[["episode", "success"]].merge(nominal.records[["episode", "success"]], on="episode")
    return pairs["success_x"].to_numpy(), pairs["success_y"].to_numpy()


def sensitivity_rows(evals: list[Evaluation]) -> tuple[list[str], list[list[str]], int]:
    """The sensitivity table: (header, rows, number of McNemar tests in its Holm family).

    Rows follow the paper's order (sec. IV-B): the nominal rows first, the reference of every
    retention, then dynamic vehicle, slope, position noise 1r and 2r, orientation noise and mass,
    then every other condition; within a condition, by policy and seed.
    """
    nominal = {(e.policy, e.seed): e for e in evals if e.condition == "nominal"}
    header = ["policy", "condition", "episodes", "success (95% CI)", "retention (95% CI)", "paper retention",
              "McNemar p", "Holm 5%", "mean cycle time (s, 95% CI)", "mean q1-q4 energy (kJ, 95% CI)"]
    rows, pvalues, tested = [], [], []
    # Sampled designs (`cranebench sensitivity`) have their own section.
    for e in sorted((e for e in evals if "design" not in e.manifest),
                    key=lambda e: (condition_order(e.label), e.policy, e.seed)):
        r = e.records
        n, k = len(r), int(r["success"].sum())
        lo, hi = wilson_interval(k, n)
        ok = r[r["success"]]
        time_energy = [_mean_ci(ok["cycle_time_s"]), _mean_ci(ok["energy_q1_q4_J"], 1e3, 1)]
        if e.condition == "nominal":
            rows.append([e.policy, e.label, n, f"{_pct(k / n)} ({_ci(lo, hi)})", "reference", "-", "-", "-",
                         *time_energy])
            continue
        ret, p, lower = "-", math.nan, False
        base = nominal.get((e.policy, e.seed))
        if base is not None:
            a, b = _paired_success(e, base)
            q, qlo, qhi = retention_score_interval(a, b)
            ret = f"{_pct(q)} ({_ci(qlo, qhi)})"
            p, lower = mcnemar_exact(a, b), a.mean() < b.mean()
        rows.append([e.policy, e.label, n, f"{_pct(k / n)} ({_ci(lo, hi)})", ret,
                     _paper_retention(e.policy, e.label), _p(p), lower, *time_energy])
        pvalues.append(p)
        tested.append(rows[-1])
    adjusted = holm(pvalues)
    for row, p_holm in zip(tested, adjusted):
        lower = row[7]
        row[7] = "-" if math.isnan(p_holm) else \
            f"{('lower' if lower else 'higher') if p_holm <= 0.05 else 'no'} ({_p(p_holm)})"
    return header, rows, int(np.sum(~np.isnan(adjusted)))


RECIPES_CAPTION = (
    "Table {n}. Recipes over training seeds. Policies named `<recipe>-seed<k>` are training seeds of one recipe; "
    "a recipe with at least two of them in the store gets one row per condition, and its unit of comparison is "
    "the seed. Per seed: the success rate over its episodes (listed in seed order; range: lowest-highest), its "
    "retention (perturbed over nominal success on the episodes that share seeds with its own nominal run), and "
    "its mean cycle time and q1-q4 energy over its successful cycles. Over seeds: their mean with a Student t "
    "95% interval over seeds (n - 1 degrees of freedom; a seed without a successful cycle, or without a nominal "
    "run for retention, is left out of that column). Its quantile is 12.7 with two seeds and 4.30 with three, so "
    "these intervals are wide, and they are left unclipped where they pass 0 or 100%: they measure how far "
    "training seeds differ, which the episode intervals of "
    "Table {sensitivity} do not. Energy rel. to {reference}: the recipe's mean energy over seeds over the nominal "
    "mean over seeds of recipe {reference} (its seeds' nominal runs, even a single one; '-' without any), a point "
    "value. `recipes.json` holds these numbers, with each seed's.")


def recipe_of(policy: str) -> tuple[str, int] | None:
    """(recipe, training seed) of a policy named `<recipe>-seed<k>`; None for any other name."""
    found = SEED_POLICY.fullmatch(policy)
    return (found[1] + (found[3] or ""), int(found[2])) if found else None


def trained_name(policy: str) -> str:
    """The policy whose training made `policy`: itself, or NAME for `NAME+sampled` (the same
    weights acting with sampled actions)."""
    return policy.removesuffix(SAMPLED_SUFFIX)


def _paper_retention(policy: str, label: str) -> str:
    counterpart = paper_counterpart(policy)
    value = PAPER_RETENTION.get(counterpart, {}).get(label)
    return f"{counterpart}: {value}" if value else "-"


def paper_counterpart(policy: str) -> str:
    """The paper's policy that `policy` (or its recipe) is compared with (`PAPER_COUNTERPART`)."""
    name = trained_name(policy)
    recipe = recipe_of(name)
    name = recipe[0] if recipe else name
    return PAPER_COUNTERPART.get(name, name)


def _over_seeds(values: list[float]) -> dict:
    """Per-seed values and their mean with its t interval over the seeds that have one (not nan)."""
    m, lo, hi = mean_interval([v for v in values if not math.isnan(v)])
    return {"per_seed": values, "mean": m, "low": lo, "high": hi}


def _seed_outcome(e: Evaluation, nominal: Evaluation | None) -> dict:
    """One training seed under one condition: success rate, retention (None for the nominal
    condition, nan without a nominal run), means of cycle time and energy over successful cycles."""
    ok = e.records[e.records["success"]]
    retention = None if e.condition == "nominal" else (
        math.nan if nominal is None else retention_score_interval(*_paired_success(e, nominal))[0])
    return {"success": float(e.records["success"].mean()), "retention": retention,
            "cycle_time_s": float(ok["cycle_time_s"].mean()) if len(ok) else math.nan,
            "energy_q1_q4_J": float(ok["energy_q1_q4_J"].mean()) if len(ok) else math.nan}


def recipe_aggregates(evals: list[Evaluation], reference: str) -> list[dict]:
    """One row per (recipe, condition) for every recipe with at least two training seeds in the
    store: each seed's numbers and their means over seeds with t intervals (`_over_seeds`), in
    recipe order, then the paper's order of conditions; sampled designs left out. Energy relative
    to `reference` (a recipe) divides by that recipe's nominal mean energy over its seeds."""
    nominal = {(e.policy, e.seed): e for e in evals if e.condition == "nominal"}
    groups: dict[tuple[str, str], list[tuple[int, Evaluation]]] = {}
    for e in cells(evals):
        if (found := recipe_of(e.policy)) is not None:
            groups.setdefault((found[0], e.condition), []).append((found[1], e))
    seeds: dict[str, set[int]] = {}
    for (recipe, _), members in groups.items():
        seeds.setdefault(recipe, set()).update(k for k, _ in members)
    ref_energy = math.nan
    rows = []
    for (recipe, condition), members in sorted(groups.items(), key=lambda kv: (kv[0][0], condition_order(kv[1][0][1].label))):
        members.sort(key=lambda m: m[0])
        outcomes = [_seed_outcome(e, nominal.get((e.policy, e.seed))) for _, e in members]
        row = {"recipe": recipe, "condition": members[0][1].label, "condition_key": condition,
               "policies": [e.policy for _, e in members], "training_seeds": [k for k, _ in members],
               "episodes": [len(e.records) for _, e in members]}
        for name in ("success", "retention", "cycle_time_s", "energy_q1_q4_J"):
            values = [o[name] for o in outcomes]
            row[name] = None if values[0] is None else _over_seeds(values)
        row["success"].update(min=min(row["success"]["per_seed"]), max=max(row["success"]["per_seed"]))
        if recipe == reference and condition == "nominal":
            ref_energy = row["energy_q1_q4_J"]["mean"]
        if len(seeds[recipe]) >= 2:
            rows.append(row)
    for row in rows:
        row["energy_rel_reference"] = row["energy_q1_q4_J"]["mean"] / ref_energy
    return rows


def recipe_rows(aggregates: list[dict], reference: str) -> tuple[list[str], list[list[str]]]:
    """The recipe table of `recipe_aggregates`: success in percent, energy in kJ."""
    header = ["recipe", "condition", "seeds", "success per seed", "success over seeds (%, 95% t CI)",
              "range over seeds", "retention over seeds (%, 95% t CI)", "mean cycle time (s, 95% t CI)",
              "mean q1-q4 energy (kJ, 95% t CI)", f"energy rel. to {reference}"]

    def over(q: dict, scale: float, digits: int) -> str:
        return _interval(q["mean"] / scale, q["low"] / scale, q["high"] / scale, digits)

    rows = []
    for a in aggregates:
        s, rel = a["success"], a["energy_rel_reference"]
        rows.append([a["recipe"], a["condition"], len(a["policies"]),
                     " / ".join(f"{100 * x:.1f}" for x in s["per_seed"]) + "%", over(s, 0.01, 1),
                     _ci(s["min"], s["max"]),
                     "reference" if a["retention"] is None else over(a["retention"], 0.01, 1),
                     over(a["cycle_time_s"], 1.0, 2), over(a["energy_q1_q4_J"], 1e3, 1),
                     "-" if math.isnan(rel) else f"{rel:.2f}"])
    return header, rows


def _json_safe(x):
    """`x` with nan and inf as None, so that the file is strict JSON."""
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def write_recipes_json(aggregates: list[dict], reference: str, path: Path) -> Path:
    path.write_text(json.dumps(_json_safe({
        "unit": "training seed: policies named <recipe>-seed<k>", "method": SEEDS_METHOD, "level": 0.95,
        "per_seed": {"success": "success rate over the seed's episodes",
                     "retention": "perturbed over nominal success on the episodes shared with the seed's nominal run",
                     "cycle_time_s": "mean over successful cycles", "energy_q1_q4_J": "mean over successful cycles"},
        "reference": reference, "rows": aggregates}), indent=2) + "\n")
    return path


def jerk_rows(evals: list[Evaluation]) -> tuple[list[str], list[list[str]]]:
    header = ["policy", "cycles", "mean speed (m/s)", "peak speed (m/s)", "RMS acceleration (m/s^2)", "RMS jerk (m/s^3)"]
    rows = []
    for e in cells(evals, "nominal"):
        stats = [tip_kinematics(t) for t in _trajectories(e)]
        if not stats:
            continue
        rows.append([e.policy, len(stats), f"{np.mean([s['speed'].mean() for s in stats]):.2f}",
                     f"{max(s['speed'].max() for s in stats):.2f}",
                     f"{np.mean([np.sqrt(np.mean(s['accel'] ** 2)) for s in stats]):.2f}",
                     f"{np.mean([np.sqrt(np.mean(s['jerk'] ** 2)) for s in stats]):.1f}"])
    return header, rows


def _trajectory_files(e: Evaluation) -> list[Path]:
    return sorted((e.path / "trajectories").glob("episode_*.parquet"))


def _trajectories(e: Evaluation) -> list[pd.DataFrame]:
    return [pd.read_parquet(p) for p in _trajectory_files(e)]


def _trajectory_episodes(e: Evaluation) -> list[int]:
    return [int(p.stem.removeprefix("episode_")) for p in _trajectory_files(e)]


def tip_kinematics(traj: pd.DataFrame) -> dict[str, np.ndarray]:
    """Speed, acceleration magnitude and jerk magnitude of the boom tip from its sampled velocity."""
    t = traj["t_s"].to_numpy()
    v = traj[["vx_m_s", "vy_m_s", "vz_m_s"]].to_numpy()
    if len(t) < 3:
        z = np.zeros(len(t))
        return {"t": t, "speed": np.linalg.norm(v, axis=1), "accel": z, "jerk": z}
    a = np.gradient(v, t, axis=0)
    j = np.gradient(a, t, axis=0)
    return {"t": t, "speed": np.linalg.norm(v, axis=1), "accel": np.linalg.norm(a, axis=1),
            "jerk": np.linalg.norm(j, axis=1)}


# -- figures ---------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, path: Path, rect: tuple = (0, 0, 1, 1)) -> bool:
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=FIGURE_DPI)
    _plt().close(fig)
    return True


def _policy_colors(evals) -> dict[str, str]:
    """One colour per policy of the store, the same in every figure."""
    return {p: f"C{i % 10}" for i, p in enumerate(sorted({e.policy for e in evals}))}


def _energies(e: Evaluation) -> np.ndarray:
    r = e.records
    return r.loc[r["success"], "energy_q1_q4_J"].to_numpy(float) / 1e3


def fig_energy(evals: list[Evaluation], path: Path) -> bool:
    """Histograms of the q1-q4 energy of successful nominal cycles, one row per policy, on bins
    common to all rows (paper Fig. 3)."""
    plt = _plt()
    nominal = [e for e in cells(evals, "nominal") if e.records["success"].any()]
    if not nominal:
        return False
    colors = _policy_colors(evals)
    values = {e.policy: _energies(e) for e in nominal}
    everything = np.concatenate(list(values.values()))
    bins = np.histogram_bin_edges(everything, bins=int(np.clip(np.sqrt(len(everything)), 8, 40)))
    fig, axes = plt.subplots(len(nominal), 1, figsize=(6.5, 0.9 + 1.15 * len(nominal)), sharex=True, squeeze=False)
    for ax, e in zip(axes[:, 0], nominal):
        v = values[e.policy]
        ax.hist(v, bins=bins, color=colors[e.policy], alpha=0.8)
        ax.axvline(v.mean(), color="k", ls="--", lw=0.8)
        ax.text(0.99, 0.92, f"{e.policy}: {len(v)} cycles, mean {v.mean():.1f} kJ", transform=ax.transAxes,
                ha="right", va="top", fontsize=8)
        ax.set_ylabel("cycles", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[-1, 0].set_xlabel("q1-q4 energy up to grasp initiation (kJ)", fontsize=8)
    return _finish(fig, path)


def fig_energy_conditions(evals: list[Evaluation], path: Path, policies: list[str] | None = None) -> bool:
    """Empirical CDFs of the energy of successful cycles, one panel per policy, one line per paper
    condition (nominal in black; sweeps, designs and worst cases have their own sections), on a
    common energy axis, with one legend for all panels."""
    plt = _plt()
    chosen = [e for e in cells(evals) if (policies is None or e.policy in policies) and e.label in PAPER_ORDER]
    names = sorted({e.policy for e in chosen if e.records["success"].any()})
    if not names or len({e.condition for e in chosen}) < 2:
        return False
    conditions = _conditions(chosen)
    color = {key: ("k" if key == "nominal" else f"C{i % 10}") for i, (key, _) in enumerate(conditions)}
    ncols = min(len(names), 3)
    nrows = math.ceil(len(names) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.7 * ncols + 0.6, 2.3 * nrows + 0.9), sharex=True,
                             sharey=True, squeeze=False)
    for ax, name in zip(axes.flat, names):
        counts = []
        for e in (e for e in chosen if e.policy == name):
            v = np.sort(_energies(e))
            counts.append(f"{e.label} {len(v)}")
            if len(v):
                ax.step(np.r_[v[0], v], np.r_[0.0, np.arange(1, len(v) + 1) / len(v)], where="post",
                        color=color[e.condition], lw=1.6 if e.condition == "nominal" else 1.0)
        ax.set_title(name, fontsize=9)
        ax.set_ylim(0, 1.02)
        ax.set_xscale("log")  # energy policies' 2-3 kJ and the others' 10-15 kJ, and the tails, on one axis
        ax.tick_params(labelsize=7)
        ax.text(0.98, 0.03, "successful cycles:\n" + "\n".join(counts), transform=ax.transAxes, fontsize=5,
                ha="right", va="bottom")
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("q1-q4 energy (kJ, log scale)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("fraction of successful cycles", fontsize=8)
    handles = [plt.Line2D([], [], color=color[key], lw=1.6 if key == "nominal" else 1.0) for key, _ in conditions]
    fig.legend(handles, [label for _, label in conditions], loc="lower center", ncol=min(len(conditions), 4),
               fontsize=7, frameon=False, bbox_to_anchor=(0.5, 0.0))
    legend_rows = math.ceil(len(conditions) / 4)
    return _finish(fig, path, rect=(0, 0.16 * legend_rows / (2.3 * nrows + 0.9), 1, 1))


def fig_tip_profiles(evals: list[Evaluation], path: Path, policies: list[str] | None = None, cycles: int = 5) -> bool:
    """Boom-tip speed, acceleration and jerk (paper Fig. 4) over the first `cycles` stored nominal
    episodes of each policy, drawn end to end: one column per policy, each row on one scale."""
    plt = _plt()
    chosen = []
    for e in cells(evals, "nominal"):
        if policies is None or e.policy in policies:
            trajs = _trajectories(e)[:cycles]
            if trajs:
                chosen.append((e, trajs))
    if not chosen:
        return False
    colors = _policy_colors(evals)
    n = len(chosen)
    fig, axes = plt.subplots(3, n, figsize=(max(3.6, 2.0 * n + 0.9), 5.4), sharey="row", squeeze=False)
    rows = (("speed", "speed (m/s)"), ("accel", "acceleration (m/s²)"), ("jerk", "jerk (m/s³)"))
    for j, (e, trajs) in enumerate(chosen):
        offset = 0.0
        for traj in trajs:
            s = tip_kinematics(traj)
            for i, (key, _) in enumerate(rows):
                axes[i, j].plot(s["t"] + offset, s[key], color=colors[e.policy], lw=0.6)
            offset += float(s["t"][-1]) if len(s["t"]) else 0.0
            for i in range(3):
                axes[i, j].axvline(offset, color="0.6", ls=":", lw=0.7)
        shown = _trajectory_episodes(e)[:len(trajs)]
        ok = int(e.records.loc[e.records["episode"].isin(shown), "success"].sum())
        axes[0, j].set_title(f"{e.policy}\n{len(trajs)} episodes, {ok} succeeded", fontsize=8)
        axes[2, j].set_xlabel(f"time over {len(trajs)} consecutive cycles (s)", fontsize=7)
        for i in range(3):
            axes[i, j].tick_params(labelsize=7)
    for i, (_, label) in enumerate(rows):
        axes[i, 0].set_ylabel(label, fontsize=8)
    return _finish(fig, path)


def learning_runs(policies_dir: Path, names: list[str]) -> list[Path]:
    """The training run folders of `names` in `policies_dir` that hold a train_log.csv: each policy's
    own folder and its seed siblings (`<name>-seed<k>`)."""
    policies_dir = Path(policies_dir)
    if not policies_dir.is_dir():
        return []
    found: list[Path] = []
    for name in dict.fromkeys(trained_name(n) for n in names):
        siblings = sorted(p for p in policies_dir.iterdir() if p.name.startswith(f"{name}-seed"))
        for run in [policies_dir / name, *siblings]:
            if (run / LOG_FILE).exists() and run not in found:
                found.append(run)
    return found


def _run_info(run: Path) -> dict:
    """A run's log, settings, and whether it went through the curriculum."""
    log = pd.read_csv(run / LOG_FILE)
    cfg_path = run / CONFIG_FILE
    cfg = json.loads(cfg_path.read_text()).get("config", {}) if cfg_path.exists() else {}
    meta = _training_meta(run)
    lessons = sorted(log["lesson"].dropna().unique()) if "lesson" in log and len(log) else []
    n_lessons = meta.get("n_lessons")
    if n_lessons is None and (run / "checkpoint.json").exists():  # a run still training has no metadata yet
        n_lessons = json.loads((run / "checkpoint.json").read_text()).get("n_lessons")
    info = {"name": run.name, "log": log, "cfg": cfg, "curriculum": len(lessons) > 1, "n_lessons": n_lessons}
    if len(lessons) > 1:
        info["note"] = f"lessons {int(lessons[0])} to {int(lessons[-1])}"
    elif lessons:
        last = n_lessons is not None and int(lessons[0]) >= n_lessons - 1
        info["note"] = f"no curriculum: lesson {int(lessons[0])} throughout" + (" (the full task)" if last else "")
    else:
        info["note"] = "no lesson column"
    return info


CURRICULUM_MARKS = (1, 2, 3, 5, 10, 20, 30)  # lessons whose first step the curriculum table gives, and the last


def _millions(steps: float, wall_s: float | None = None) -> str:
    return f"{steps / 1e6:.2f}M" + (f" ({wall_s / 60:.0f} min)" if wall_s is not None and not math.isnan(wall_s) else "")


def curriculum_rows(runs: list[Path]) -> tuple[list[str], list[list[str]]]:
    """Per run through the curriculum: the agent steps (and wall time) of its first training step
    at each of some lessons and at the last, and of its checkpoint evaluation's (full task,
    deterministic) first success and first 50% and 90%, and its best evaluation (as training picks
    `best/`: success, then the shorter cycle or, for an energy run, the lower energy); "-" for what
    the run has not reached."""
    infos = [(Path(r), _run_info(Path(r))) for r in runs if (Path(r) / LOG_FILE).exists()]
    infos = [(run, i) for run, i in infos if i["curriculum"] and len(i["log"])]
    if not infos:
        return [], []
    last = max((i["n_lessons"] - 1) if i["n_lessons"] else int(i["log"]["lesson"].max()) for _, i in infos)
    marks = [m for m in CURRICULUM_MARKS if m < last] + [last]
    header = (["run", "steps trained"] + [f"lesson {m}" for m in marks]
              + ["full task: first success", "50%", "90%", "best (episodes)"])
    rows = []
    for run, info in infos:
        log = info["log"]
        wall = log["wall_time_s"] if "wall_time_s" in log else pd.Series([float("nan")] * len(log))
        row = [info["name"], _millions(float(log["steps"].iloc[-1]), float(wall.iloc[-1]))]
        for m in marks:
            hit = np.flatnonzero(log["lesson"].to_numpy() >= m)
            row.append(_millions(float(log["steps"].iloc[hit[0]]), float(wall.iloc[hit[0]])) if len(hit) else "-")
        ev = pd.read_csv(run / "eval_log.csv") if (run / "eval_log.csv").exists() else pd.DataFrame()
        for level in (1e-9, 0.5, 0.9):
            hit = ev[ev["success_rate"] >= level] if len(ev) else ev
            row.append(_millions(float(hit["steps"].iloc[0]), float(hit["wall_time_s"].iloc[0])) if len(hit) else "-")
        if len(ev):  # the best as training chose it: success, then the shorter cycle (the lower energy)
            tie = "mean_energy_J" if info["cfg"].get("energy") else "mean_cycle_time_s"
            order = ["success_rate", tie] if tie in ev else ["success_rate"]
            best = ev.sort_values(order, ascending=[False, True][:len(order)], kind="stable").iloc[0]
            row.append(f"{best['success_rate']:.0%} at {best['steps'] / 1e6:.2f}M ({int(best['episodes'])})")
        else:
            row.append("-")
        rows.append(row)
    return header, rows


def fig_learning_panels(runs: list[Path], path: Path) -> list[dict]:
    """Learning curves of training run folders (each with train_log.csv), one panel per run:
    success rate against agent steps, with the lesson on a second axis for a run that went through
    the curriculum; a run without one shows success only and says so. Returns the runs drawn."""
    plt = _plt()
    infos = [_run_info(Path(r)) for r in runs if (Path(r) / LOG_FILE).exists()]
    infos = [i for i in infos if len(i["log"])]
    if not infos:
        return []
    ncols = min(len(infos), 3)
    nrows = math.ceil(len(infos) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(2.8 * ncols + 0.9, 2.5 * nrows + 0.3), squeeze=False)
    for ax, info in zip(axes.flat, infos):
        log, cfg = info["log"], info["cfg"]
        steps = log["steps"].to_numpy(float) / 1e6
        ax.plot(steps, log["success_rate"], color="C0", lw=1.0)
        ax.set_ylim(0, 1.02)
        ax.set_ylabel("success rate", fontsize=7, color="C0")
        ax.set_xlabel("agent steps (millions)", fontsize=7)
        ax.tick_params(labelsize=7)
        if info["curriculum"]:
            ax2 = ax.twinx()
            ax2.step(steps, log["lesson"], where="post", color="C1", lw=1.0)
            top = (info["n_lessons"] - 1) if info["n_lessons"] else log["lesson"].max()
            ax2.set_ylim(0, top + 0.5)
            ax2.set_ylabel("lesson", fontsize=7, color="C1")
            ax2.tick_params(labelsize=7)
        what = ", ".join(x for x in (f"seed {cfg['seed']}" if "seed" in cfg else "",
                                     ("energy" if cfg.get("energy") else "no energy") if cfg else "") if x)
        ax.set_title(f"{info['name']}" + (f" ({what})" if what else "") + f"\n{info['note']}", fontsize=7)
    for ax in axes.flat[len(infos):]:
        ax.set_visible(False)
    _finish(fig, path)
    return infos


def fig_learning(policies_dir: Path, names: list[str], path: Path) -> bool:
    """Learning curves of every run folder of `names` (their own and their seeds')."""
    return bool(fig_learning_panels(learning_runs(policies_dir, names), path))


def fig_learning_runs(runs: list[Path], path: Path, group_by: str = "run") -> bool:
    """Learning curves of training run folders, one panel per run (`cranebench curves`).
    `group_by` is accepted for compatibility; every run has its own panel."""
    return bool(fig_learning_panels(runs, path))


TERMINATION_MARKERS = ("x", "^", "s", "D", "v", "P", "*", "<", ">")


def _termination_styles(evals) -> dict[str, tuple[str, str]]:
    """(colour, marker) of every way an episode ended other than success, the same in every panel."""
    kinds = sorted({str(t) for e in evals for t in e.records["termination"].unique()} - {"success"})
    return {t: (f"C{(i + 3) % 10}", TERMINATION_MARKERS[i % len(TERMINATION_MARKERS)]) for i, t in enumerate(kinds)}


def fig_failure_map(evals: list[Evaluation], path: Path, policies: list[str] | None = None,
                    conditions: list[str] | None = None) -> bool:
    """Where the log lay in the failed episodes, marked by how each ended, successes in grey:
    one row per condition, one column per policy."""
    plt = _plt()
    chosen = [e for e in cells(evals) if (policies is None or e.policy in policies)
              and (conditions is None or e.condition in conditions)]
    if not chosen:
        return False
    names = sorted({e.policy for e in chosen})
    rows = [key for key, _ in _conditions(chosen)]
    labels = {e.condition: e.label for e in chosen}
    styles = _termination_styles(evals)
    from cranebench.curriculum import TASK_AREA_M

    everything = pd.concat([e.records[["log_x_m", "log_y_m"]] for e in cells(evals)])
    x_lo, x_hi, y_lo, y_hi = TASK_AREA_M  # the full task's log area, drawn in each panel
    pad = 0.15
    xlim = (min(x_lo, everything["log_x_m"].min()) - pad, max(x_hi, everything["log_x_m"].max()) + pad)
    ylim = (min(y_lo, everything["log_y_m"].min()) - pad, max(y_hi, everything["log_y_m"].max()) + pad)
    fig, axes = plt.subplots(len(rows), len(names), figsize=(1.95 * len(names) + 0.8, 1.75 * len(rows) + 0.9),
                             sharex=True, sharey=True, squeeze=False)
    by = {(e.policy, e.condition): e for e in chosen}
    for i, key in enumerate(rows):
        for j, name in enumerate(names):
            ax = axes[i, j]
            e = by.get((name, key))
            ax.set_xlim(*xlim)
            ax.set_ylim(*ylim)
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=6)
            ax.add_patch(plt.Rectangle((x_lo, y_lo), x_hi - x_lo, y_hi - y_lo, fill=False, ls="--", lw=0.6,
                                       color="0.5"))
            if e is None:
                ax.text(0.5, 0.5, "not evaluated", transform=ax.transAxes, ha="center", va="center", fontsize=7,
                        color="0.4")
                ax.set_title(f"{name} · {labels[key]}", fontsize=7)
                continue
            r = e.records
            ok = r["termination"] == "success"
            ax.scatter(r.loc[ok, "log_x_m"], r.loc[ok, "log_y_m"], s=3, color="0.75", lw=0)
            for t, group in r[~ok].groupby("termination"):
                c, m = styles[str(t)]
                ax.scatter(group["log_x_m"], group["log_y_m"], s=14, color=c, marker=m, lw=0.9)
            ax.set_title(f"{name} · {labels[key]}\n{int((~ok).sum())} of {len(r)} failed", fontsize=7)
        axes[i, 0].set_ylabel("log y (m)", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("log x (m)", fontsize=7)
    handles = [plt.Line2D([], [], ls="", marker="o", color="0.75", ms=3, label="success")]
    handles += [plt.Line2D([], [], ls="", marker=m, color=c, ms=5, label=t) for t, (c, m) in styles.items()]
    fig.tight_layout(rect=(0, 0.06 if len(rows) > 1 else 0.12, 1, 1))
    # A column of panels is about 2 inches wide: two legend entries fit under each.
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 5, 2 * len(names)), fontsize=7,
               frameon=False)
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)
    return True


def fig_grasp_posture(evals: list[Evaluation], path: Path) -> bool:
    """The posture q1-q6 at grasp initiation (records' grasp_q*), nominal task: one panel per
    actuator, the policies side by side (box and every episode that grasped; red crosses: grasped,
    then failed)."""
    plt = _plt()
    nominal = [e for e in cells(evals, "nominal") if "grasp_q1" in e.records and e.records["grasp_q1"].notna().any()]
    if not nominal:
        return False
    colors = _policy_colors(evals)
    rng = np.random.default_rng(0)
    ncols = 3 if len(nominal) <= 4 else 2 if len(nominal) <= 8 else 1
    nrows = 6 // ncols
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(7.0, ncols * (0.5 * len(nominal) + 1.0) + 0.5),
                                                    2.4 * nrows + 0.3), squeeze=False)
    for ax, (q, (what, unit)) in zip(axes.flat, ACTUATOR_AXES.items()):
        column = f"grasp_{q}"
        data = []
        for k, e in enumerate(nominal):
            r = e.records[e.records[column].notna()] if column in e.records else e.records.iloc[:0]
            data.append(r[column].to_numpy(float))
            x = k + rng.uniform(-0.18, 0.18, len(r))
            ok = r["success"].to_numpy(bool)
            ax.scatter(x[ok], r.loc[ok, column], s=9, color=colors[e.policy], alpha=0.7, lw=0)
            ax.scatter(x[~ok], r.loc[~ok, column], s=14, color="C3", marker="x", lw=0.8)
        ax.boxplot(data, positions=range(len(nominal)), widths=0.55, showfliers=False,
                   medianprops={"color": "k"}, boxprops={"lw": 0.8}, whiskerprops={"lw": 0.8})
        ax.set_xticks(range(len(nominal)), [e.policy for e in nominal], fontsize=7,
                      rotation=30 if len(nominal) > 4 else 0)
        ax.set_title(f"{q}: {what} ({unit})", fontsize=8)
        ax.tick_params(axis="y", labelsize=7)
    return _finish(fig, path)


# Units of perturbation parameters, by name (the registry's convention: a unit suffix).
PARAM_UNITS = {"grade": "rise over run", "decisions": "40 ms decisions", "probability": "probability", "scale": "factor",
               "friction": "coefficient", "ground_friction": "coefficient", "std": "fraction of the limit"}
UNIT_SUFFIXES = {"_m": "m", "_deg": "deg", "_s": "s", "_kg": "kg", "_scale": "factor", "_N_m": "N/m",
                 "_N_s_m": "N s/m"}


def param_label(kind: str, key: str) -> str:
    """An axis label for parameter `key` of perturbation `kind`: its name and unit."""
    unit = PARAM_UNITS.get(key) or next((u for suffix, u in sorted(UNIT_SUFFIXES.items(), key=lambda x: -len(x[0]))
                                          if key.endswith(suffix)), "")
    return f"{kind} {key}" + (f" ({unit})" if unit else "")


def sweep_curves(evals: list[Evaluation]) -> dict[tuple[str, str], dict[str, list[tuple[float, int, int]]]]:
    """Robustness curves in the store: {(kind, param): {policy: [(value, successes, episodes), ...]}}
    for every single-perturbation condition family of one policy with three or more values of one
    parameter (the others equal)."""
    families: dict[tuple, list[tuple[float, int, int]]] = {}
    for e in evals:
        perts = e.manifest.get("perturbations", [])
        if len(perts) != 1 or "design" in e.manifest:
            continue
        p = perts[0]
        for key, value in p.items():
            if key == "kind" or not isinstance(value, (int, float)) or isinstance(value, bool):
                continue
            others = tuple(sorted((kk, vv) for kk, vv in p.items() if kk != key))
            families.setdefault((e.policy, p["kind"], key, others), []).append(
                (float(value), int(e.records["success"].sum()), len(e.records)))
    curves: dict[tuple[str, str], dict[str, list[tuple[float, int, int]]]] = {}
    for (policy, kind, key, _), pts in sorted(families.items()):
        if len({x[0] for x in pts}) >= 3:
            curves.setdefault((kind, key), {})[policy] = sorted(pts)
    return curves


def fig_sweeps(evals: list[Evaluation], path: Path) -> bool:
    """Success against each swept parameter, one panel per parameter (its name and unit on the
    axis), one curve per policy; a point with another episode count than most of its panel's
    (e.g. the paper preset's 1,000 episodes inside a 100-episode sweep) is drawn hollow and
    labelled with its count."""
    curves = sweep_curves(evals)
    if not curves:
        return False
    plt = _plt()
    colors = _policy_colors(evals)
    fig, axes = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 3.6), squeeze=False)
    for ax, ((kind, key), by_policy) in zip(axes[0], curves.items()):
        counts = [n for pts in by_policy.values() for _, _, n in pts]
        usual = max(set(counts), key=counts.count)
        for policy, pts in by_policy.items():
            x = np.array([v for v, _, _ in pts])
            y = np.array([k / n for _, k, n in pts])
            lo, hi = np.array([wilson_interval(k, n) for _, k, n in pts]).T
            color = colors.get(policy)
            ax.errorbar(x, y, yerr=[y - lo, hi - y], color=color, capsize=3, label=policy, marker="none")
            usual_pt = np.array([n == usual for _, _, n in pts])
            ax.plot(x[usual_pt], y[usual_pt], "o", color=color)
            ax.plot(x[~usual_pt], y[~usual_pt], "o", mfc="white", color=color)
            for (v, k, n), yy in zip(pts, y):
                if n != usual:
                    ax.annotate(f"n={n}", (v, yy), textcoords="offset points", xytext=(3, -10), fontsize=6, color=color)
        ax.set_xlabel(param_label(kind, key))
        ax.set_ylabel(f"success rate (95% CI; n={usual} unless marked)", fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=7)
    return _finish(fig, path)


def sensitivity_designs(evals: list[Evaluation]) -> list[tuple[Evaluation, dict]]:
    """The sampled designs in the store (`cranebench sensitivity`), each with its analysis,
    recomputed from the stored records (seeded: the numbers of its sensitivity.json)."""
    from cranebench.sensitivity import analyze

    found = []
    designs = [e for e in evals if e.manifest.get("design", {}).get("method") in ("sobol", "morris")]
    for e in sorted(designs, key=lambda e: (e.policy, e.condition, e.seed)):
        design = dict(e.manifest["design"])
        design["n"] = len(e.records) // design["rows_per_block"]
        found.append((e, analyze(e.records, design)))
    return found


def cluster_section(designs: list[tuple[Evaluation, dict]], number: int) -> list[str]:
    """Markdown lines of the failure-cluster subsection (`cranebench clusters`) over the store's designs."""
    from cranebench.clusters import HEADER, caption, find_clusters, rows

    md = [f"### 9.{number}. Failure clusters", ""]
    for k, (e, _) in enumerate(designs, start=1):
        params = ["x_" + p["name"] for p in e.manifest["design"].get("params", [])]
        result = find_clusters(e.records, params)
        md += [_table(["policy"] + HEADER, [[e.policy] + r for r in rows(result)]), ""] if result.clusters else \
              ["No region of one or two parameters fails more than the rest at the corrected level.", ""]
        md += [f"Table 9.{number}.{k}. Failure clusters of {e.policy}, design {e.condition}, seed {e.seed} "
               f"(`cranebench clusters {e.policy} --design {e.condition}`). " + caption(result), ""]
    return md


def worst_case_rows(evals: list[Evaluation]) -> list[list[str]]:
    """One row per worst-case search in the store, its worst candidate from the stored records."""
    from cranebench.worstcase import candidate_table, search_from_manifest

    rows = []
    for e in sorted((e for e in evals if e.manifest.get("design", {}).get("search") == "worst-case"),
                    key=lambda e: (e.policy, e.condition)):
        search = search_from_manifest(e.manifest["design"], e.records)
        table = candidate_table(e.records, search)
        w = table.loc[table["fitness"].idxmin()]
        x = ", ".join(f"{p.name}={p.value(float(w[p.name])):.4g}" for p in search.params)
        rows.append([e.policy, search.method, f"{search.n} x {search.per}", x,
                     f"{_pct(w['success_rate'])} ({_ci(w['success_ci95_low'], w['success_ci95_high'])})",
                     f"`{e.manifest.get('command') or '-'}`"])
    return rows


def fig_sensitivity_indices(analysis: dict, path: Path) -> bool:
    """Sobol S1 and ST (or Morris mu* and sigma) of each output against each parameter, with intervals."""
    plt = _plt()
    outputs = analysis["outputs"]
    names = analysis["params"]
    sobol = analysis["method"] == "sobol"
    fig, axes = plt.subplots(1, len(outputs), figsize=(3.6 * len(outputs), 3.2), squeeze=False)
    x = np.arange(len(names))
    for ax, (column, res) in zip(axes[0], outputs.items()):
        bars = (("S1", "S1_conf", "first-order S1"), ("ST", "ST_conf", "total ST")) if sobol else \
            (("mu_star", "mu_star_conf", "mu*"), ("sigma", None, "sigma"))
        for k, (key, conf, label) in enumerate(bars):
            y = np.array([np.nan if v is None else v for v in res[key]], float)
            err = None if conf is None else np.array([np.nan if v is None else v for v in res[conf]], float)
            ax.bar(x + (k - 0.5) * 0.38, np.nan_to_num(y), 0.38, yerr=None if err is None else np.nan_to_num(err),
                   capsize=3, label=label, color=f"C{k}")
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(f"{res['label']}\n({res['episodes']} episodes)", fontsize=8)
        if res["note"]:
            import textwrap

            ax.text(0.5, 0.5, "no indices:\n" + textwrap.fill(res["note"], 30), transform=ax.transAxes,
                    ha="center", va="center", fontsize=8, color="0.3")
        if sobol:
            ax.set_ylim(min(-0.1, ax.get_ylim()[0]), max(1.05, ax.get_ylim()[1]))
    axes[0][0].set_ylabel("Sobol index (95% interval)" if sobol else "elementary effect")
    axes[0][0].legend(fontsize=7)
    return _finish(fig, path)


def fig_sensitivity_scatter(e: Evaluation, analysis: dict, path: Path) -> bool:
    """Success (jittered, with its rate in bins) and cycle time of successful episodes against
    each parameter of a design."""
    plt = _plt()
    r = e.records
    names = analysis["params"]
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 5.0), squeeze=False)
    jitter = np.random.default_rng(0).uniform(-0.06, 0.06, len(r))
    ok = r["success"].to_numpy(bool)
    for j, name in enumerate(names):
        x = r[f"x_{name}"].to_numpy(float)
        ax = axes[0][j]
        ax.scatter(x, ok + jitter, s=4, alpha=0.4, color="C0")
        edges = np.linspace(x.min(), x.max(), 9)
        which = np.clip(np.digitize(x, edges) - 1, 0, len(edges) - 2)
        rate = [ok[which == b].mean() if (which == b).any() else np.nan for b in range(len(edges) - 1)]
        ax.plot((edges[:-1] + edges[1:]) / 2, rate, color="C3", marker="o", ms=3, label="rate in 8 bins")
        ax.set_ylim(-0.15, 1.15)
        ax.set_xlabel(name, fontsize=8)
        ax = axes[1][j]
        ax.scatter(x[ok], r.loc[ok, "cycle_time_s"], s=4, alpha=0.5, color="C1")
        ax.set_xlabel(name, fontsize=8)
    axes[0][0].set_ylabel("success (jittered)")
    axes[0][0].legend(fontsize=7)
    axes[1][0].set_ylabel("cycle time, successes (s)")
    return _finish(fig, path)


PROBE_TOP = 6  # inputs listed per policy in the probe section


def is_probe_cell(e: Evaluation) -> bool:
    """An input probe's cell: one `observation-offset` alone (`cranebench probe`'s offsets on a
    column; the log-height probe preset too). The log-yaw probe is orientation noise, which is also
    a paper condition, so it stays in the sensitivity table as well."""
    perts = e.manifest.get("perturbations") or []
    return "design" not in e.manifest and len(perts) == 1 and perts[0].get("kind") == "observation-offset"


def probe_grids(probes: list[Evaluation], evals: list[Evaluation]) -> list[dict]:
    """Per policy with probe cells, the result `cranebench.probe.probe` would return, rebuilt from
    the store: its cells on the probe's channels (orientation-noise sign cells as log_yaw), paired
    with its nominal cell of the same seed. Policies without a nominal cell of that seed are left out."""
    from cranebench.probe import channels, probe_result

    chans = {c.name: c for c in channels()}
    out = []
    for policy in sorted({e.policy for e in probes}):
        mine = [e for e in probes if e.policy == policy]
        seed = min(e.seed for e in mine)
        nominal = next((e for e in evals if e.policy == policy and e.condition == "nominal" and e.seed == seed), None)
        if nominal is None:
            continue
        cells: dict[tuple[str, float], pd.DataFrame] = {}
        for e in mine:
            if e.seed != seed:
                continue
            p = e.manifest["perturbations"][0]
            ch = chans.get(str(p.get("columns")))
            if ch is not None:
                cells[(ch.name, round(float(p["offset"]) / ch.unit, 6))] = e.records
        levels = {abs(level) for _, level in cells}
        for e in evals:  # the log-yaw probe's cells, at the offsets probed on the other channels
            p = e.manifest.get("perturbations") or [{}]
            if (e.policy == policy and e.seed == seed and len(p) == 1 and p[0].get("kind") == "orientation-noise"
                    and p[0].get("mode") == "sign" and "design" not in e.manifest):
                level = round(float(p[0]["yaw_deg"]) / chans["log_yaw"].unit, 6)
                if level in levels:
                    cells[("log_yaw", level)] = cells[("log_yaw", -level)] = e.records
        if cells:
            out.append(probe_result(policy, chans, cells, nominal.records))
    return out


def fig_sequence(frames: dict, path: Path) -> bool:
    """The grasp sequence an evaluation stored (`cranebench.store.read_frames`: the scene's state at
    the sequence times), drawn with the model alone: no env, no policy."""
    from cranebench.scene import render_states

    plt = _plt()
    images = render_states(frames["states"], frames["log_length_m"], 480, 360)
    if not images:
        return False
    frames = list(zip(frames["times_s"], images))
    fig, axes = plt.subplots(1, len(frames), figsize=(2.4 * len(frames), 2.2))
    for ax, (ts, img) in zip(np.atleast_1d(axes), frames):
        ax.imshow(img[40:-20, 60:-60])
        ax.set_title(f"{ts:.1f} s", fontsize=9)
        ax.axis("off")
    return _finish(fig, path)


# -- the document ----------------------------------------------------------------------------
def _versions() -> list[list[str]]:
    rows = [["cranebench", __version__], ["python", platform.python_version()]]
    for pkg in ("mujoco", "gymnasium", "stable-baselines3", "torch", "numpy", "pandas", "pyarrow", "matplotlib"):
        try:
            rows.append([pkg, metadata.version(pkg)])
        except metadata.PackageNotFoundError:
            rows.append([pkg, "not installed"])
    return rows


def _names(items) -> str:
    items = list(items)
    return ", ".join(items[:-1]) + " and " + items[-1] if len(items) > 1 else "".join(items)


def _numbered(name: str, k: int) -> str:
    """`name.png` for the first file of a figure, `name_2.png`, ... for the next ones."""
    return f"{name}.png" if k == 1 else f"{name}_{k}.png"


def build_report(results: Path, out: Path, fmt: str = "all", reference: str = "A",
                 policies_dir: Path = Path("policies"), render: bool = True) -> dict[str, Path]:
    """Write the report of `results` into `out`; return the paths written.

    `fmt`: md, pdf, html, both (md and pdf) or all (md, pdf and html).
    """
    if fmt not in FORMATS:
        raise ReportError(f"format must be md, pdf, html, both (md and pdf) or all (md, pdf and html), got {fmt!r}")
    evals = load_store(results)
    probes = [e for e in evals if is_probe_cell(e)]  # shown in their own section, not as conditions
    evals = [e for e in evals if not is_probe_cell(e)] or probes
    reference_recipe = (recipe_of(reference) or (reference,))[0]  # before `reference` falls back to a policy
    out, policies_dir = Path(out), Path(policies_dir)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    policies = sorted({e.policy for e in evals})
    if reference not in policies:
        reference = next((p for p in policies if p not in ("scripted", "random")), policies[0])
    md = ["# cranebench report", "",
          f"Results store `{results}`; {len(evals)} evaluations of {', '.join(policies)}. "
          "Success intervals are 95% Wilson intervals; retention intervals are score intervals for a ratio "
          "of paired proportions over the episodes that share seeds with the nominal run; cycle time and "
          "energy are means over successful cycles, with Student t 95% intervals. Conditions are named as "
          "on the command line (`--perturb`): a preset's name, or a kind with the parameters that differ "
          "from its defaults.", ""]
    counters: dict[int, int] = {}
    tables = itertools.count(2)  # numbers of the captioned tables; Table 1 is the performance table

    def figure(section: int, name: str, alt: str, caption: str) -> None:
        k = counters[section] = counters.get(section, 0) + 1
        md.extend([f"![{alt}](figures/{name})", "", f"Figure {section}.{k}. {caption}", ""])

    nominal_cells = cells(evals, "nominal")
    no_success = [e.policy for e in nominal_cells if not e.records["success"].any()]

    md += ["## 1. Performance (paper Table I)", ""]
    md += [_table(*performance_rows(evals, reference, policies_dir)), ""]
    origins = training_origins(policies_dir, policies)
    if origins:
        md += ["How each learned policy was trained:", ""] + [f"- {line}" for line in origins] + [""]
    md += ["## 2. Sensitivity (paper sec. IV-B)", ""]
    header, rows, tests = sensitivity_rows(evals)
    sensitivity_table = next(tables)
    md += [_table(header, rows), "", SENSITIVITY_CAPTION.format(n=sensitivity_table, m=tests), ""]
    if all(row[4] == "reference" for row in rows):
        md += ["No perturbed evaluations in the store: the table holds the nominal rows only.", ""]
    aggregates = recipe_aggregates(evals, reference_recipe)
    if aggregates:
        md += ["### Recipes over training seeds", "", _table(*recipe_rows(aggregates, reference_recipe)), "",
               RECIPES_CAPTION.format(n=next(tables), sensitivity=sensitivity_table, reference=reference_recipe), ""]

    md += ["## 3. Energy of successful cycles (paper Fig. 3)", ""]
    if fig_energy(evals, figs / "energy.png"):
        figure(3, "energy.png", "Energy histograms, nominal task",
               "Energy (q1-q4, up to grasp initiation) of the successful cycles of the nominal task, one row per "
               "policy, on bins common to all rows; dashed: the mean."
               + (f" No successful nominal cycle, so no row: {_names(no_success)}." if no_success else ""))
    else:
        md += ["No successful nominal cycles in the store.", ""]
    energy_policies = sorted({e.policy for e in cells(evals) if e.records["success"].any()})
    for k, chunk in enumerate(_chunks(energy_policies, 6), start=1):
        name = _numbered("energy_conditions", k)
        if chunk and fig_energy_conditions(evals, figs / name, chunk):
            none = [f"{e.policy} under {e.label}" for e in cells(evals)
                    if e.policy in chunk and e.label in PAPER_ORDER and not e.records["success"].any()]
            figure(3, name, "Energy distributions per condition",
                   f"Empirical CDFs of the energy (q1-q4, up to grasp initiation) of the successful cycles of "
                   f"{_names(chunk)} nominal and under each of the paper's conditions that the store holds, one "
                   "panel per policy on a common, logarithmic energy axis; black: nominal; in each panel the count of "
                   "successful cycles per condition."
                   + (f" No successful cycle: {_names(none)}." if none else ""))

    md += ["## 4. Boom-tip profiles (paper Fig. 4)", ""]
    with_traj = [e for e in nominal_cells if _trajectory_files(e)]
    for k, chunk in enumerate(_chunks([e.policy for e in with_traj], MAX_COLUMNS), start=1):
        name = _numbered("tip_profiles", k)
        if chunk and fig_tip_profiles(evals, figs / name, chunk):
            shown = {e.policy: min(5, len(_trajectory_files(e))) for e in with_traj if e.policy in chunk}
            fewer = [f"{n} for {p}" for p, n in shown.items() if n < 5]
            figure(4, name, "Boom-tip speed, acceleration and jerk over consecutive cycles",
                   f"Boom-tip speed, acceleration and jerk of {_names(chunk)} on the nominal task, one column per "
                   "policy. The paper's \"five consecutive cycles\" are here five episodes: the first five stored "
                   "episodes (`trajectories/` of the nominal evaluation), each from its own reset, drawn end to end "
                   "(dotted lines: episode ends)"
                   + (f"; fewer are stored here: {_names(fewer)}" if fewer else "")
                   + ". Acceleration and jerk are numerical derivatives of the sampled tip velocity; each row has "
                   "one scale for all policies.")
    missing = [e.policy for e in nominal_cells if not _trajectory_files(e)]
    if not with_traj:
        md += ["No stored trajectories of nominal evaluations (`cranebench eval ... --trajectories 5`).", ""]
    elif missing:
        md += [f"No stored trajectories for {_names(missing)}.", ""]
    header, rows = jerk_rows(evals)
    if rows:
        md += [_table(header, rows), "", f"Table {next(tables)}. Boom-tip kinematics over the stored nominal trajectories of each "
               "policy: means over episodes of the mean speed and of the RMS acceleration and jerk; peak speed over "
               "all of them.", ""]

    md += ["## 5. Learning curves and curriculum (paper Fig. 5)", ""]
    runs = learning_runs(policies_dir, policies)
    for k, chunk in enumerate(_chunks(runs, 9), start=1):
        name = _numbered("learning", k)
        infos = fig_learning_panels(chunk, figs / name) if chunk else []
        if infos:
            flat = [i["name"] for i in infos if not i["curriculum"]]
            curr = [i["name"] for i in infos if i["curriculum"]]
            figure(5, name, "Success and lesson against agent steps",
                   f"Training curves of {_names([i['name'] for i in infos])} (`{policies_dir}`): success rate over "
                   "the last 100 training episodes, at the lesson being trained, against agent steps, one panel "
                   "per training run (seeds included)."
                   + (f" Right axis: the curriculum lesson of {_names(curr)}." if curr else "")
                   + (f" {_names(flat)} had no curriculum (trained at one lesson throughout, as the panel says), so "
                      f"{'its panel shows' if len(flat) == 1 else 'their panels show'} success only." if flat else ""))
    header, rows = curriculum_rows(runs)
    if rows:
        md += [_table(header, rows), "", f"Table {next(tables)}. The curriculum run by run: the agent steps (and wall "
               "time) at which training first reached each lesson, and at which the checkpoint evaluation (the full "
               "task, deterministic, its episodes in the last column) first had a success, 50% and 90%; "
               "\"-\": not reached in the steps trained.", ""]
    if not runs:
        md += [f"No training logs (train_log.csv) for these policies in `{policies_dir}`.", ""]

    md += ["## 6. A grasp sequence (paper Fig. 6)", ""]
    seq_policy = reference if reference in policies else policies[0]
    nominal = next((e for e in nominal_cells if e.policy == seq_policy), None)
    if not render:
        md += ["Not rendered in this report.", ""]
    elif nominal is not None:
        # Drawn from the scene states the evaluation stored for its traced episodes: the first
        # successful one, else the first.
        stored = read_frames(nominal.path)
        traced = nominal.records[nominal.records["episode"].isin(list(stored))].sort_values("episode")
        if traced.empty:
            md += [f"The nominal evaluation of {seq_policy} holds no scene states to draw: evaluations store them for "
                   "the episodes they trace (`--trajectories`), and this one traced none or predates them. Evaluate it "
                   "into a fresh results folder to draw this figure.", ""]
        else:
            ok = traced[traced["success"]]
            row = ok.iloc[0] if len(ok) else traced.iloc[0]
            if fig_sequence(stored[int(row["episode"])], figs / "sequence.png"):
                figure(6, "sequence.png", f"Grasp sequence of {seq_policy}, episode {int(row['episode'])}",
                       f"Grasp sequence of {seq_policy}, nominal task, episode {int(row['episode'])} (seed "
                       f"{int(row['seed'])}), frames at {', '.join(f'{t:g}' for t in SEQUENCE_TIMES_S)} s.")

    md += ["## 7. Where it fails", ""]
    grid = cells(evals)
    map_policies = sorted({e.policy for e in grid})
    conditions = [key for key, _ in _conditions(grid)]
    k = 0
    for cond_chunk in _chunks(conditions, MAX_ROWS):
        for pol_chunk in _chunks(map_policies, MAX_COLUMNS):
            k += 1
            name = _numbered("failure_map", k)
            if fig_failure_map(evals, figs / name, pol_chunk, cond_chunk):
                labels = [next(e.label for e in grid if e.condition == c) for c in cond_chunk]
                figure(7, name, "Log positions of failed episodes by termination, per condition",
                       f"Where the log lay (x, y in the vehicle frame) at the start of each failed episode of "
                       f"{_names(pol_chunk)}, marked by how it ended; grey dots: successes; dashed: the full task's "
                       "log area. One row per condition "
                       f"({_names(labels)}), one column per policy; the title gives the failures.")
    grasped = [e for e in nominal_cells if "grasp_q1" in e.records and e.records["grasp_q1"].notna().any()]
    if fig_grasp_posture(evals, figs / "grasp_posture.png"):
        none = [e.policy for e in nominal_cells if e not in grasped]
        figure(7, "grasp_posture.png", "Actuator positions at grasp initiation",
               "Posture at grasp initiation (both claws first on the log; records' grasp_q1 to grasp_q6), nominal "
               "task: one panel per actuator, the policies side by side. Boxes: quartiles, whiskers to 1.5 "
               "interquartile ranges, over every episode that grasped; dots: those episodes; red crosses: grasped, "
               "then failed." + (f" No grasp in any nominal episode of {_names(none)}." if none else ""))
    elif any("grasp_q1" not in e.records for e in nominal_cells):
        md += ["The nominal records carry no grasp posture (grasp_q1 to grasp_q6, recorded since cranebench "
               "records the posture at grasp initiation); evaluate again into a new store to draw it.", ""]
    else:
        md += ["No nominal episode reached a grasp.", ""]

    md += ["## 8. Robustness curves", ""]
    if fig_sweeps(evals, figs / "sweeps.png"):
        figure(8, "sweeps.png", "Success against swept parameters",
               "Success rate (95% Wilson interval) against each swept parameter (one panel each, the "
               "parameter's name and unit on its axis), one curve per policy, over the conditions that differ "
               "in that parameter alone. Hollow points, labelled n=..., have another episode count than the "
               "rest of their panel (a paper preset's cell inside a shorter sweep).")
    else:
        md += ["No sweeps in the store (`cranebench eval POLICY --sweep slope:grade=0,0.05,...,0.3`).", ""]
    md += ["## 9. Global sensitivity", ""]
    designs = sensitivity_designs(evals)
    if not designs:
        md += ["No sampled designs in the store (`cranebench sensitivity POLICY --param slope.grade=0:0.3 "
               "--param mass.scale=1:1.1`).", ""]
    for k, (e, analysis) in enumerate(designs, start=1):
        sobol = analysis["method"] == "sobol"
        base = " + ".join(p["kind"] for p in e.manifest.get("perturbations", [])) or "none"
        ranges = ", ".join(f"{n} in [{lo:g}, {hi:g}]" for n, (lo, hi) in zip(analysis["params"], analysis["ranges"]))
        md += [f"### 9.{k}. {e.policy}: {'Sobol' if sobol else 'Morris'} design over {len(analysis['params'])} parameters",
               "", f"{ranges}; {analysis['episodes']} episodes (N = {analysis['n']}), seed {e.seed}, fixed "
               f"perturbations: {base}. The episodes of one block of the design ({'a base sample' if sobol else 'a trajectory'}) "
               "share one seed, that of the nominal run's episode of the block's number (common random numbers), "
               "so the rows that the indices difference differ in their parameters alone.", ""]
        header = ["parameter"] + [f"{res['label']}: {'S1 / ST' if sobol else 'mu* / sigma'}"
                                  for res in analysis["outputs"].values()]
        rows = []
        for i, name in enumerate(analysis["params"]):
            row = [name]
            for res in analysis["outputs"].values():
                if sobol:
                    cell = [res["S1"][i], res["S1_conf"][i], res["ST"][i], res["ST_conf"][i]]
                    row.append("-" if cell[0] is None else
                               f"{cell[0]:.2f} ± {cell[1]:.2f} / {cell[2]:.2f} ± {cell[3]:.2f}")
                else:
                    cell = [res["mu_star"][i], res["mu_star_conf"][i], res["sigma"][i]]
                    row.append("-" if cell[0] is None else f"{cell[0]:.3g} ± {cell[1]:.2g} / {cell[2]:.3g}")
            rows.append(row)
        md += [_table(header, rows), ""]
        notes = [f"{res['label']}: {res['note']}" for res in analysis["outputs"].values() if res["note"]]
        md += ["Cycle time and energy use only the " + ("base samples" if sobol else "trajectories") +
               " whose episodes all succeeded" + (f"; no indices for {'; '.join(notes)}" if notes else "") +
               ". Intervals: " + analysis["interval"] + f" ({analysis['resamples']} resamples, seed "
               f"{analysis['bootstrap_seed']}).", ""]
        name = f"sensitivity_{k}"
        if fig_sensitivity_indices(analysis, figs / f"{name}_indices.png"):
            what = "first-order (S1) and total (ST) Sobol indices" if sobol else "Morris mu* and sigma"
            md += [f"![{e.policy}: {what}](figures/{name}_indices.png)", "",
                   f"Figure 9.{k}a. {e.policy}: {what} of success, cycle time and energy for each parameter, "
                   "with 95% bootstrap intervals.", ""]
        if fig_sensitivity_scatter(e, analysis, figs / f"{name}_scatter.png"):
            md += [f"![{e.policy}: outcomes against each parameter](figures/{name}_scatter.png)", "",
                   f"Figure 9.{k}b. {e.policy}: each episode's success (jittered; red: success rate in eight bins) "
                   "and the cycle time of successful episodes against each parameter of the design.", ""]
    if designs:
        md += cluster_section(designs, len(designs) + 1)
    rows = worst_case_rows(evals)
    if rows:
        md += ["### Worst cases found (`cranebench worst-case`)", "",
               _table(["policy", "search", "candidates x episodes", "worst parameters", "success (95% CI)",
                       "command"], rows), "",
               "Each candidate runs the same seeded episodes (common random numbers). The worst candidate is "
               "chosen on the episodes that measure it, so its success is biased low; confirm it on fresh seeds "
               "(`cranebench worst-case ... --confirm N`, or `cranebench eval` with the perturbations in "
               "worst_case.json and another --seed).", ""]
    md += ["## 10. Input probes", ""]
    probe_results = probe_grids(probes, evals)
    if not probe_results:
        md += ["No input probes in the store (`cranebench probe POLICY --results DIR`: success under a fixed "
               "offset on one observation channel at a time).", ""]
    if probe_results:
        from cranebench.probe import heat_map
    for k, result in enumerate(probe_results, start=1):
        name = f"probe_{k}.png"
        heat_map(result, figs / name)
        nom = result["nominal"]
        figure(10, name, f"{result['policy']}: success under a fixed offset on one input",
               f"{result['policy']}: success under a fixed offset on one observation channel at a time (rows; one "
               "level is the channel's unit in brackets, about 1 cm of the tool's travel), "
               f"{nom['episodes']} episodes a cell paired by seed with the nominal run (column 0: nominal, "
               f"{nom['successes']}/{nom['episodes']}). The offset reaches that column alone; the derived "
               "tip-to-grasp-point and yaw-error features stay true, except for log_yaw (orientation noise).")
        rows = []
        for row in result["ranking"][:PROBE_TOP]:
            w = row["worst"]
            rows.append([row["channel"], w["offset_label"], f"{w['successes']}/{w['episodes']}",
                         _ci(*w["success_ci95"]), f"{100 * w['drop']:+.1f} pts ({100 * w['drop_ci95'][0]:+.1f} to "
                         f"{100 * w['drop_ci95'][1]:+.1f})", f"{100 * row['mean_drop']:+.1f} pts"])
        md += [f"Table {next(tables)}. {result['policy']}: the {min(PROBE_TOP, len(rows))} inputs whose offset costs "
               "the most success (drop: nominal minus probed success, paired by seed, Tango score 95% interval; "
               "mean drop over the probed offsets).", "",
               _table(["channel", "worst offset", "successes", "success (95% CI)", "drop (95% CI)", "mean drop"], rows),
               ""]
    md += ["## 11. Reproducibility", "", _table(["package", "version"], _versions()), ""]
    rows = [[e.policy, e.label, e.seed, len(e.records), e.manifest.get("policy_sha256", "")[:12] or "-",
             f"`{e.manifest.get('command') or '-'}`"] for e in sorted(evals, key=lambda e: (e.policy, e.label))]
    md += [_table(["policy", "condition", "seed", "episodes", "policy sha256", "command"], rows), ""]

    text = "\n".join(md)
    written = {}
    wanted = FORMATS[fmt]
    if "md" in wanted:
        (out / "report.md").write_text(text)
        written["md"] = out / "report.md"
    if "pdf" in wanted:
        written["pdf"] = write_pdf(text, out / "report.pdf", base=out)
    if "html" in wanted:
        written["html"] = write_html(text, out / "report.html", base=out)
    if aggregates:
        written["recipes"] = write_recipes_json(aggregates, reference_recipe, out / "recipes.json")
    return written


WIDE_TABLE_COLUMNS = 8  # a table of this many columns or more gets a landscape page in the PDF

CSS = """
@page { size: A4; margin: 14mm; }
@page wide { size: A4 landscape; margin: 12mm; }
div.wide { page: wide; break-before: page; break-after: page; }
div.wide table { width: 100%; }
body { font-family: sans-serif; font-size: 9pt; }
table { border-collapse: collapse; margin: 6pt 0; font-size: 7.5pt; }
th, td { border: 0.5pt solid #999; padding: 2pt 4pt; overflow-wrap: break-word; }
img { max-width: 100%; max-height: 235mm; display: block; margin: 4pt auto 0 auto; }
p.caption { font-size: 8pt; color: #333; margin-top: 2pt; }
h1 { font-size: 16pt; } h2 { font-size: 12pt; margin-top: 12pt; }
code { font-size: 7pt; }
"""

SCREEN_CSS = """
body { font-family: system-ui, sans-serif; font-size: 15px; line-height: 1.45; max-width: 1100px;
       margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 13px; display: block; overflow-x: auto; }
th, td { border: 1px solid #bbb; padding: 3px 6px; }
th { background: #f3f3f3; }
img { max-width: 100%; display: block; margin: 0.8em auto 0 auto; }
p.caption { font-size: 13px; color: #444; margin-top: 0.3em; }
code { font-size: 12px; background: #f6f6f6; padding: 0 2px; }
"""


def _html_body(markdown_text: str, base: Path | None = None) -> str:
    """The report's Markdown as HTML, figure captions marked as such; with `base`, each figure
    gets its natural width (inches at the saved dpi, at most the page's), so that small figures
    are not blown up and every figure's lettering prints at about one size."""
    import markdown

    html = markdown.markdown(markdown_text, extensions=["tables"])
    html = re.sub(r"<p>(Figure \d+\.\d+[a-z]?\.)", r'<p class="caption"><b>\1</b>', html)
    if base is None:
        return html

    def sized(match: re.Match) -> str:
        figure = Path(base) / match.group(1)
        if not figure.exists():
            return match.group(0)
        from PIL import Image

        with Image.open(figure) as im:
            width_in = im.size[0] / FIGURE_DPI
        return f'{match.group(0)} style="width: {width_in:.2f}in"'

    return re.sub(r'src="(figures/[^"]+\.png)"', sized, html)


def _landscape_wide_tables(html: str) -> str:
    """Each table of WIDE_TABLE_COLUMNS columns or more, with the caption paragraph after it, in a
    `div.wide` (a landscape page of its own in the PDF: on a portrait A4 page its right columns
    were cut off)."""
    def wrap(match: re.Match) -> str:
        header = re.search(r"<tr>(.*?)</tr>", match.group(1), re.S)
        columns = len(re.findall(r"<th", header.group(1))) if header else 0
        return f'<div class="wide">{match.group(0)}</div>' if columns >= WIDE_TABLE_COLUMNS else match.group(0)

    return re.sub(r"<table>(.*?)</table>\s*(<p>Table \d+\..*?</p>)?", wrap, html, flags=re.S)


def write_pdf(markdown_text: str, path: Path, base: Path) -> Path:
    import weasyprint

    body = _landscape_wide_tables(_html_body(markdown_text, base))
    doc = f"<html><head><meta charset='utf-8'><style>{CSS}</style></head><body>{body}</body></html>"
    weasyprint.HTML(string=doc, base_url=str(base)).write_pdf(str(path))
    return path


def write_html(markdown_text: str, path: Path, base: Path) -> Path:
    """One self-contained HTML file: the report with its figures inline (base64 PNG)."""
    def inline(match: re.Match) -> str:
        figure = Path(base) / match.group(1)
        if not figure.exists():
            return match.group(0)
        return f'src="data:image/png;base64,{base64.b64encode(figure.read_bytes()).decode("ascii")}"'

    body = re.sub(r'src="(figures/[^"]+\.png)"', inline, _html_body(markdown_text))
    doc = (f"<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'><title>cranebench report</title>"
           f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{SCREEN_CSS}</style>"
           f"</head><body>\n{body}\n</body></html>\n")
    Path(path).write_text(doc)
    return path
