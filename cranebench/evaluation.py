"""Batched, resumable, loss-free evaluation of a policy under a perturbation.

Layout of one evaluation in the results store (`results/` by default):

    results/<policy>/<condition>/seed<S>/
        manifest.json       full config, policy hash, perturbation parameters, provenance (git
                            commit, env source and model hashes, package versions, platform)
        episodes.jsonl      one record per finished episode, appended and flushed as it finishes
        episodes.parquet    the same records as a table, written when the evaluation completes, with
                            policy, condition, base_seed and env_id columns (see `cranebench.store`)
        trajectories/       boom-tip traces of the first `trajectories` episodes (Parquet, one each),
                            and the scene's state at the grasp sequence's times (frames_<episode>.json)
        summary.json        success rate, mean cycle time and energy over successful cycles, each with
                            its interval; retention and the exact McNemar p against the nominal run;
                            `intervals` names each interval's method, resample count and seed

A request for fewer episodes than the folder holds is answered from the store (the first N
records) and writes nothing: a stored evaluation never shrinks.

A sampled design (`cranebench.sensitivity`, `EvalConfig.design`) is a condition of its own: episode
i runs under the design's i-th parameter vector, its record holds them as `x_<kind>.<param>`
columns, and the manifest holds the design under `design`. A worst-case search
(`cranebench.worstcase`) is such a table too, whose candidates each run the episodes seeded from
(seed, 0), (seed, 1), ...: common random numbers across candidates.

Episode i is seeded from (seed, i) alone, so a rerun, a resume or another worker count sees the
same log placements and start states, and nominal and perturbed runs pair up episode by episode.

The local backend runs episodes in worker processes (`cranebench.workers`): a pool of its own for
one evaluation, or the warm pool of a `worker_pool(workers)` block for a sequence of them, whose
workers load each policy once. `run_evaluations` runs several evaluations as one stream, a batch
slot freed by one evaluation's last episodes taking the next one's first. Neither changes a record.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import pandas as pd

from cranebench.identity import ENV_ID, __version__
from cranebench.perturbations import Perturbation, parse_spec
from cranebench.policies import PolicyRef, resolve
from cranebench.seeding import episode_seed  # noqa: F401  (the seeds' source, as callers import it from here)
from cranebench.stats import (
    MCNEMAR,
    MEAN_T,
    RETENTION_SCORE,
    WILSON,
    mcnemar_exact,
    mean_interval,
    retention_score_interval,
    wilson_interval,
)
from cranebench.store import (
    atomic_write_text,
    condition_key,
    provenance,
    provenance_mismatch,
    with_store_columns,
    write_episodes,
    write_trace,
)
from cranebench.workers import (  # noqa: F401  (TRACE_COLUMNS, worker_pool: this module's face too)
    TRACE_COLUMNS,
    Cell,
    Job,
    PoolError,
    WorkerPool,
    active_pool,
    run_cells,
    worker_pool,
)

RESULTS_DIR = Path("results")
RAY_INSTALL = "pip install 'cranebench[ray]'"


class EvaluationError(ValueError):
    """Bad evaluation input or an inconsistent results store; the message says what is valid."""


@dataclass(frozen=True)
class EvalConfig:
    policy: str
    perturb: tuple[str, ...] = ()
    episodes: int = 1000
    seed: int = 0
    workers: int = 1
    batch: int = 8
    trajectories: int = 5
    results_dir: str = str(RESULTS_DIR)
    backend: str = "local"  # "local" (worker processes) or "ray"
    address: str | None = None  # Ray cluster address; None starts or joins a local instance
    chunk: int = 25  # episodes per Ray task
    # A `cranebench.sensitivity.Design`: episode i runs under its own parameter vector (on top of
    # `perturb`); `episodes` is the design's length.
    design: Any = None

    def validate(self) -> None:
        if self.backend not in ("local", "ray"):
            raise EvaluationError(f"--backend must be 'local' or 'ray', got {self.backend!r}")
        for name, value, low in (("episodes", self.episodes, 1), ("workers", self.workers, 1), ("chunk", self.chunk, 1),
                                 ("batch", self.batch, 1), ("trajectories", self.trajectories, 0)):
            if not isinstance(value, int) or value < low:
                raise EvaluationError(f"--{name} must be an integer >= {low}, got {value}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise EvaluationError(f"--seed must be an integer >= 0, got {self.seed}")
        check_folder("--results", self.results_dir)
        if self.design is not None and self.episodes != self.design.episodes:
            raise EvaluationError(f"a design of {self.design.episodes} rows runs {self.design.episodes} episodes, got {self.episodes}")
        if self.backend == "ray":
            require_ray()


def check_folder(option: str, path: str | Path) -> None:
    """Raise EvaluationError if `path` cannot be a folder: it, or a folder above it, is a file."""
    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                what = "is a file" if q == p else f"lies under {q}, a file"
                raise EvaluationError(f"{option} {path} {what}, not a folder; give a folder (created if missing)")
            return


def require_ray() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise EvaluationError(f"--backend ray needs Ray, which is not installed: {RAY_INSTALL}") from None


def condition_name(config: EvalConfig, perturbations: Sequence[Perturbation]) -> str:
    """The store's name of the condition: the perturbations' key, and the design's after it."""
    if config.design is None:
        return condition_key(perturbations)
    return f"{condition_key(perturbations)}+{config.design.key}" if perturbations else config.design.key


def run_dir(config: EvalConfig, ref: PolicyRef, perturbations: Sequence[Perturbation]) -> Path:
    return Path(config.results_dir) / ref.name / condition_name(config, perturbations) / f"seed{config.seed}"


# -- running episodes ------------------------------------------------------------------------
def simulate(config: EvalConfig, ref: PolicyRef, episodes: list[int], emit: Callable[[dict, Any], None],
             alive: Callable[[], bool] = lambda: True) -> None:
    """Run `episodes` in this process with `config.batch` envs in lockstep, one batched policy call
    per step (`cranebench.workers.Lockstep`).

    Calls `emit(record, trace)` as each episode finishes; `trace` is the episode's
    `cranebench.store.EpisodeTrace` (boom tip at every step, scene states at the sequence times)
    for episodes below `config.trajectories`, else None. Stops early when `alive()` turns false.
    """
    run_cells([(Cell.of(config, ref), episodes)], lambda cell, record, trace: emit(record, trace), alive)


def _chunk(config: EvalConfig, ref: PolicyRef, episodes: list[int]) -> list[tuple[dict, pd.DataFrame | None]]:
    """A Ray task: a chunk of episodes, returned whole (the driver writes them). A Ray worker
    process keeps the policy it loaded for its next tasks (`cranebench.workers.actor_for`)."""
    out = []
    simulate(config, ref, episodes, lambda record, trace: out.append((record, trace)))
    return out


# -- driver ----------------------------------------------------------------------------------
def _run_local(config: EvalConfig, ref: PolicyRef, todo: list[int], traj_dir: Path, keep) -> None:
    """One evaluation's episodes in worker processes: the active pool's (`worker_pool`), or a pool
    of its own."""
    _run_local_cells([Job(Cell.of(config, ref, traj_dir), todo)], lambda j, record: keep(record))


def _run_local_cells(jobs: list[Job], keep: Callable[[int, dict], None],
                     started: Callable[[int], None] | None = None) -> None:
    """Several evaluations' episodes in one stream through the workers (`WorkerPool.run`)."""
    workers = max(job.cell.config.workers for job in jobs)
    pool = active_pool(workers)
    try:
        if pool is not None:
            pool.run(jobs, keep, started)
        else:
            with WorkerPool(workers) as own:
                own.run(jobs, keep, started)
    except PoolError as exc:
        raise EvaluationError(str(exc)) from None


def ray_init(address: str | None) -> None:
    """Join the Ray cluster at `address`, or start a local instance; reuse one already up."""
    require_ray()
    import ray

    if not ray.is_initialized():
        try:
            gl = {"MUJOCO_GL": os.environ["MUJOCO_GL"]} if "MUJOCO_GL" in os.environ else {}
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": gl})
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise EvaluationError(f"cannot reach a Ray cluster at {address!r}: {exc}") from None


def _run_ray(config: EvalConfig, ref: PolicyRef, todo: list[int], traj_dir: Path, keep) -> None:
    """Chunks of episodes as Ray tasks; a task whose worker dies is retried by Ray, whole."""
    ray_init(config.address)
    import ray

    task = ray.remote(num_cpus=1, max_retries=5, retry_exceptions=False)(_chunk)
    pending = [task.remote(config, ref, todo[i:i + config.chunk]) for i in range(0, len(todo), config.chunk)]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                results = ray.get(done[0])
            except ray.exceptions.RayError as exc:
                raise EvaluationError(f"a Ray task failed beyond its retries: {type(exc).__name__}; finished "
                                      "episodes are kept, rerun the same command to continue") from None
            for record, trace in results:
                if trace is not None:
                    write_trace(traj_dir, record["episode"], trace)
                keep(record)
    finally:
        for ref_ in pending:
            ray.cancel(ref_, force=True)


def _read_records(path: Path) -> list[dict]:
    records = []
    if path.exists():
        with open(path) as f:
            for line in f:
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError:  # a line cut short by a kill: that episode reruns
                    break
    return records


class _Run:
    """One evaluation on the driver's side: its store folder checked and its manifest written
    (when built), its records kept as they come (`keep`), its files written (`finish`)."""

    def __init__(self, config: EvalConfig, command: str | None = None,
                 progress: Callable[[int, int, int, float], None] | None = None, ref: PolicyRef | None = None):
        config.validate()
        self.config, self.progress = config, progress
        self.ref = ref = ref or resolve(config.policy)
        self.perturbations = perturbations = tuple(p for spec in config.perturb for p in parse_spec(spec))
        self.out_dir = out_dir = run_dir(config, ref, perturbations)
        self.manifest = manifest = {
            "policy": config.policy, "policy_name": ref.name, "policy_kind": ref.kind,
            "policy_actions": ref.actions, "policy_sha256": ref.sha256, "perturbations": [{"kind": p.kind, **p.params()} for p in perturbations],
            "condition": condition_name(config, perturbations), "seed": config.seed, "version": __version__,
            "env_id": ENV_ID, "provenance": provenance(),
        }
        if config.design is not None:
            manifest["design"] = config.design.describe()
        manifest_path = out_dir / "manifest.json"
        self.summary_path = summary_path = out_dir / "summary.json"
        stored_episodes = 0
        old: dict = {}
        if manifest_path.exists():
            old = json.loads(manifest_path.read_text())
            for key in ("env_id", "policy_sha256", "perturbations", "seed"):
                if old.get(key) != manifest[key]:
                    raise EvaluationError(f"{out_dir} holds results with a different {key} "
                                          f"({old.get(key)!r}); delete it or pass another --results directory")
            if config.design is not None:
                stored = {k: old.get("design", {}).get(k) for k in config.design.identity()}
                if stored != config.design.identity():
                    raise EvaluationError(f"{out_dir} holds a design with different settings; delete it or pass "
                                          "another --results directory")
            difference = provenance_mismatch(old.get("provenance"), manifest["provenance"])
            if difference:
                raise EvaluationError(f"{out_dir} holds results with a different {difference}; "
                                      "delete it or pass another --results directory")
            if summary_path.exists():
                stored_episodes = int(json.loads(summary_path.read_text()).get("episodes", 0))
        self.stored_episodes = stored_episodes

        self.log_path = out_dir / "episodes.jsonl"
        self.records = records = _read_records(self.log_path)
        if config.design is not None:
            difference = config.design.mismatch(records)
            if difference:
                raise EvaluationError(f"{out_dir} holds records that are not this design's ({difference}); "
                                      "delete it or pass another --results directory")
        done = {r["episode"] for r in records}
        # A smaller request than the store holds is answered from the store: nothing is rewritten.
        self.from_store = from_store = config.episodes < stored_episodes or any(e >= config.episodes for e in done)
        self.todo = [i for i in range(config.episodes) if i not in done]
        self.remaining = len(self.todo)
        if self.todo or not from_store:
            (out_dir / "trajectories").mkdir(parents=True, exist_ok=True)
        if not from_store:
            manifest["config"] = asdict(config) if config.design is None else {
                **asdict(dataclasses.replace(config, design=None)), "design": config.design.key}
            manifest["command"] = command
            # A resume keeps what the manifest recorded of earlier runs: their commands and, where it
            # differed (another commit, say), their provenance.
            manifest["commands"] = [*old.get("commands", [old["command"]] if "command" in old else []), command]
            earlier = list(old.get("earlier_provenance", []))
            if old.get("provenance") and old["provenance"] != manifest["provenance"] and old["provenance"] not in earlier:
                earlier.append(old["provenance"])
            if earlier:
                manifest["earlier_provenance"] = earlier
            atomic_write_text(manifest_path, json.dumps(manifest, indent=2) + "\n")
        self.successes = sum(r["success"] for r in records if r["episode"] < config.episodes)
        self.finished = sum(1 for r in records if r["episode"] < config.episodes)
        self.t0: float | None = None
        self._log = None

    @property
    def traj_dir(self) -> Path:
        return self.out_dir / "trajectories"

    def begin(self) -> None:
        """The clock starts and the progress callback hears of the records already held."""
        if self.t0 is None:
            self.t0 = time.time()
            if self.progress:
                self.progress(self.finished, self.config.episodes, self.successes, 0.0)

    def open(self) -> None:
        """Rewrite the log without any torn last line, then append to it (`keep`)."""
        atomic_write_text(self.log_path, "".join(json.dumps(r) + "\n" for r in self.records))
        self._log = open(self.log_path, "a")

    def keep(self, record: dict) -> None:
        if self._log is None:  # opened with the first record: a stream holds few logs open at a time
            self.open()
        log = self._log
        log.write(json.dumps(record) + "\n")
        log.flush()
        os.fsync(log.fileno())
        self.records.append(record)
        self.finished += 1
        self.remaining -= 1
        self.successes += record["success"]
        if self.progress:
            self.progress(self.finished, self.config.episodes, self.successes, time.time() - self.t0)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def finish(self) -> pd.DataFrame:
        """The records as a frame, with the summary; episodes.parquet and summary.json written
        (unless answered from the store)."""
        config, ref, manifest = self.config, self.ref, self.manifest
        self.begin()
        self.close()
        records = self.records
        frame = pd.DataFrame([r for r in records if r["episode"] < config.episodes]).sort_values("episode")
        frame = with_store_columns(frame.reset_index(drop=True), ref.name, manifest["condition"], config.seed, ENV_ID)
        summary = summarize(frame)
        nominal = Path(config.results_dir) / ref.name / "nominal" / f"seed{config.seed}" / "episodes.parquet"
        # Not for a design or a search: each episode has parameters of its own, and a search repeats
        # its seeds, so episodes do not pair with the nominal run's one to one.
        if self.perturbations and config.design is None and nominal.exists():
            summary.update(retention(frame, pd.read_parquet(nominal)))
            summary["intervals"].update(retention_interval())
        if not self.from_store:
            write_episodes(frame, self.out_dir / "episodes.parquet", {
                key: manifest[key] for key in ("policy", "policy_name", "policy_actions", "policy_sha256", "condition", "perturbations",
                                               "seed", "env_id", "version", "provenance", "design") if key in manifest})
            atomic_write_text(self.summary_path, json.dumps(summary, indent=2) + "\n")
        frame.attrs["summary"] = summary
        frame.attrs["dir"] = str(self.out_dir)
        frame.attrs["from_store"] = self.from_store  # answered from a larger stored evaluation, nothing written
        frame.attrs["stored_episodes"] = max(self.stored_episodes, len({r["episode"] for r in records}))
        if config.design is not None:
            frame.attrs["design_n"] = config.design.n
        return frame


def run_evaluation(config: EvalConfig, progress: Callable[[int, int, int, float], None] | None = None,
                   command: str | None = None) -> pd.DataFrame:
    """Run (or finish) an evaluation and return its per-episode records, sorted by episode.

    `progress`, if given, is called as progress(done, total, successes, elapsed_s) after each
    finished episode. Inside `worker_pool(config.workers)` the pool's warm workers run it.
    """
    run = _Run(config, command, progress)
    run.begin()
    if run.todo:
        try:
            run.open()
            runner = _run_ray if config.backend == "ray" else _run_local
            runner(config, run.ref, run.todo, run.traj_dir, run.keep)
        finally:
            run.close()
    return run.finish()


def run_evaluations(configs: Sequence[EvalConfig],
                    progress: Callable[[int, int, int, int, float], None] | None = None,
                    on_result: Callable[[int, pd.DataFrame], None] | None = None,
                    command: str | None = None) -> list[pd.DataFrame]:
    """Run (or finish) several evaluations as one stream and return each one's records, in order.

    The local backend runs them through one pool of workers (the active `worker_pool` of
    max(workers), or one of its own): a worker's batch slot that a cell's last episodes free takes
    the next cell's first, so the batches stay full from the first episode to the last. Each
    evaluation is written, and `on_result(i, frame)` called, as soon as it and those before it are
    done. `progress(i, done, total, successes, elapsed_s)` as for `run_evaluation`, from the time
    evaluation i's first episode is handed out. Evaluations that share a store folder run one
    after the other (the later one then sees the earlier one's records); the Ray backend runs
    the evaluations one at a time. Records are those of `run_evaluation` of each config alone.
    """
    configs = list(configs)
    refs: dict[str, PolicyRef] = {}
    for config in configs:
        config.validate()
        if config.policy not in refs:
            refs[config.policy] = resolve(config.policy)
    # Evaluations of one store folder go to successive waves; a wave's evaluations run together.
    wave_of: list[int] = []
    last: dict[Path, int] = {}
    for config in configs:
        folder = run_dir(config, refs[config.policy], tuple(p for spec in config.perturb for p in parse_spec(spec)))
        wave_of.append(last.get(folder, -1) + 1)
        last[folder] = wave_of[-1]
    frames: list[pd.DataFrame | None] = [None] * len(configs)
    for wave in range(max(wave_of, default=-1) + 1):
        members = [i for i, w in enumerate(wave_of) if w == wave]
        _run_wave(configs, members, refs, frames, progress, on_result, command)
    return frames


def _run_wave(configs: list[EvalConfig], members: list[int], refs: dict, frames: list, progress, on_result,
              command) -> None:
    runs = {i: _Run(configs[i], command, None if progress is None else (lambda *args, i=i: progress(i, *args)),
                    refs[configs[i].policy]) for i in members}
    written = 0  # members finished, in order

    def finish_ready() -> None:
        nonlocal written
        while written < len(members) and runs[members[written]].remaining == 0:
            i = members[written]
            frames[i] = runs[i].finish()
            written += 1
            if on_result:
                on_result(i, frames[i])

    busy = [i for i in members if runs[i].todo]
    try:
        finish_ready()
        local = all(configs[i].backend == "local" for i in busy)
        if local and len(busy) > 1:
            def keep(j: int, record: dict) -> None:
                runs[busy[j]].keep(record)
                if runs[busy[j]].remaining == 0:
                    finish_ready()

            jobs = [Job(Cell.of(configs[i], runs[i].ref, runs[i].traj_dir), runs[i].todo) for i in busy]
            _run_local_cells(jobs, keep, started=lambda j: runs[busy[j]].begin())
        else:
            for i in busy:
                run = runs[i]
                run.begin()
                runner = _run_ray if configs[i].backend == "ray" else _run_local
                runner(configs[i], run.ref, run.todo, run.traj_dir, run.keep)
                finish_ready()
        finish_ready()
    finally:
        for run in runs.values():
            run.close()


def evaluate(policy: str, perturb: str | tuple[str, ...] | list[str] = (), episodes: int = 1000, seed: int = 0,
             workers: int = 1, batch: int = 8, trajectories: int = 5,
             results_dir: str | Path = RESULTS_DIR) -> pd.DataFrame:
    """Evaluate `policy` under `perturb` (spec strings, composed) and return the episode records.

    The notebook face of `cranebench eval`: same store, same resumption, same records.
    `frame.attrs["summary"]` holds the summary and `frame.attrs["dir"]` the results folder.
    Several calls inside `with worker_pool(workers):` share its warm workers, which load each
    policy once; `run_evaluations` runs a list of configs as one stream.
    """
    specs = (perturb,) if isinstance(perturb, str) else tuple(perturb)
    return run_evaluation(EvalConfig(policy=policy, perturb=specs, episodes=episodes, seed=seed, workers=workers,
                                     batch=batch, trajectories=trajectories, results_dir=str(results_dir)))


def summarize(frame: pd.DataFrame) -> dict:
    n = len(frame)
    k = int(frame["success"].sum())
    lo, hi = wilson_interval(k, n)
    ok = frame[frame["success"]]
    return {
        "episodes": n, "successes": k, "success_rate": k / n if n else math.nan,
        "success_ci95": [lo, hi],
        "cycle_time_mean_s": float(ok["cycle_time_s"].mean()) if k else math.nan,
        "cycle_time_median_s": float(ok["cycle_time_s"].median()) if k else math.nan,
        "cycle_time_ci95_s": list(mean_interval(ok["cycle_time_s"].to_numpy())[1:]),
        "energy_q1_q4_mean_J": float(ok["energy_q1_q4_J"].mean()) if k else math.nan,
        "energy_q1_q4_ci95_J": list(mean_interval(ok["energy_q1_q4_J"].to_numpy())[1:]),
        "terminations": {str(t): int(c) for t, c in frame["termination"].value_counts().items()},
        "intervals": {
            "success_ci95": {"method": WILSON, "level": 0.95, "resamples": None, "seed": None},
            **{key: {"method": MEAN_T, "over": "successful cycles", "level": 0.95, "resamples": None, "seed": None}
               for key in ("cycle_time_ci95_s", "energy_q1_q4_ci95_J")},
        },
    }


def retention_interval() -> dict:
    """How `retention` computes its interval, as summary.json records it."""
    return {"retention_ci95": {"method": RETENTION_SCORE, "over": "episodes paired with the nominal run by seed",
                               "level": 0.95, "resamples": None, "seed": None}}


def retention(perturbed: pd.DataFrame, nominal: pd.DataFrame) -> dict:
    """Perturbed over nominal success on the episodes both hold, with its score interval
    (`cranebench.stats.retention_score_interval`) and the exact McNemar p of the paired successes."""
    pairs = perturbed[["episode", "success"]].merge(nominal[["episode", "success"]], on="episode",
                                                     suffixes=("_perturbed", "_nominal"))
    a, b = pairs["success_perturbed"].to_numpy(), pairs["success_nominal"].to_numpy()
    r, lo, hi = retention_score_interval(a, b)
    return {"retention": r, "retention_ci95": [lo, hi], "paired_episodes": len(pairs),
            "mcnemar_p": mcnemar_exact(a, b), "tests": {"mcnemar_p": {"method": MCNEMAR}}}
