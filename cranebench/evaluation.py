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
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import pandas as pd

from cranebench.identity import ENV_ID, __version__
from cranebench.model import ACTUATORS
from cranebench.perturbations import Perturbation, parse_spec
from cranebench.policies import BatchActor, PolicyRef, resolve
from cranebench.seeding import episode_seed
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
    SEQUENCE_TIMES_S,
    EpisodeTrace,
    atomic_write_text,
    condition_key,
    provenance,
    provenance_mismatch,
    with_store_columns,
    write_episodes,
    write_trace,
)

RESULTS_DIR = Path("results")
ACTUATOR_NAMES = ACTUATORS  # record columns name the motors as the model does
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


# -- worker ----------------------------------------------------------------------------------
def _record(info: dict, env, episode: int, seed: int, start_pose: tuple[float, ...]) -> dict:
    d = env.data
    q = [float(d.joint(a).qpos[0]) for a in ACTUATOR_NAMES]
    rec = {
        "episode": episode, "seed": seed, "success": bool(info["success"]),
        "termination": info["termination"], "cycle_time_s": float(info["cycle_time_s"]),
        "energy_q1_q4_J": float(info["energy_q1_q4_J"]),
        "log_x_m": start_pose[0], "log_y_m": start_pose[1], "log_yaw_rad": start_pose[2],
    }
    for name, e in zip(ACTUATOR_NAMES, info["energy_J"]):
        rec[f"energy_{name}_J"] = float(e)
    for name, e in zip(ACTUATOR_NAMES, info["energy_total_J"]):
        rec[f"energy_total_{name}_J"] = float(e)
    for name, v in zip(ACTUATOR_NAMES, q):
        rec[f"end_{name}"] = v
    grasp_q = info.get("grasp_q")
    for k, name in enumerate(ACTUATOR_NAMES):  # the posture at grasp initiation (nan: no grasp)
        rec[f"grasp_{name}"] = float(grasp_q[k]) if grasp_q is not None else float("nan")
    rec["ground_strikes"] = int(info["ground_strikes"])
    rec["max_strike_impulse_N_s"] = float(info["max_strike_impulse_N_s"])
    for key in ("vehicle_roll_amplitude_deg", "vehicle_pitch_amplitude_deg"):
        if key in info:
            rec[key] = float(info[key])
    for key, v in env.perturbation_values.items():
        rec[f"p_{key}"] = float(v)
    return rec


def _driver_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


TRACE_COLUMNS = ["t_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s"]


def simulate(config: EvalConfig, ref: PolicyRef, episodes: list[int], emit: Callable[[dict, Any], None],
             alive: Callable[[], bool] = lambda: True) -> None:
    """Run `episodes` with `config.batch` envs in lockstep, one batched policy call per step.

    Calls `emit(record, trace)` as each episode finishes; `trace` is the episode's
    `cranebench.store.EpisodeTrace` (boom tip at every step, scene states at the sequence times)
    for episodes below `config.trajectories`, else None. Stops early when `alive()` turns false.
    """
    from cranebench.env import ACTION_REPEAT, TIME_STEP_S, CraneGraspEnv
    from cranebench.scene import state as scene_state

    period_s = TIME_STEP_S * ACTION_REPEAT

    perturbations = tuple(p for spec in config.perturb for p in parse_spec(spec))
    design = config.design
    actor = BatchActor(ref)
    n = min(config.batch, len(episodes))
    # Under a design each episode gets an env of its own parameters, built when it starts.
    envs = [None if design is not None else
            CraneGraspEnv(perturbations=perturbations, n_stack=ref.n_stack, record_trace=True) for _ in range(n)]
    todo = list(episodes)[::-1]
    slots: dict[int, dict] = {}

    def start(slot: int) -> None:
        if not todo:
            return
        ep = todo.pop()
        # Under a design, its own seed index (a search repeats the same seeds for each candidate).
        seed = episode_seed(config.seed, ep if design is None else design.seed_index(ep))
        if design is not None:
            if envs[slot] is not None:
                envs[slot].close()
            envs[slot] = CraneGraspEnv(perturbations=design.perturbations(perturbations, ep), n_stack=ref.n_stack,
                                       record_trace=True)
        obs, _ = envs[slot].reset(seed=seed)
        actor.reset(slot, seed)
        d = envs[slot].data
        quat = d.body("log").xquat
        yaw = float(2 * math.atan2(quat[3], quat[0]))
        keep_trace = ep < config.trajectories
        slots[slot] = {"episode": ep, "seed": seed, "obs": obs, "trace": [], "keep_trace": keep_trace,
                       "pose": (float(d.body("log").xpos[0]), float(d.body("log").xpos[1]), yaw),
                       # the scene at the first decision at or after each sequence time (the report's Fig. 6)
                       "want": list(SEQUENCE_TIMES_S) if keep_trace else [], "t": 0.0, "frames": []}
        snapshot(slots[slot], envs[slot])

    def snapshot(state: dict, env) -> None:
        while state["want"] and state["t"] >= state["want"][0] - 1e-9:
            state["frames"].append((state["want"].pop(0), scene_state(env.data)))

    for s in range(n):
        start(s)
    while slots:
        if not alive():
            return
        active = sorted(slots)
        actions = actor.act(active, np.stack([slots[s]["obs"] for s in active]))
        for s, a in zip(active, actions):
            state = slots[s]
            o, _, term, trunc, info = envs[s].step(a)
            state["obs"] = o
            keep_trace = state["keep_trace"]
            if keep_trace:
                state["trace"].append(info["trace"])
                state["t"] += period_s
                if not (term or trunc):
                    snapshot(state, envs[s])
                elif state["want"]:  # ended before the last time: its last state, at its own time
                    state["frames"].append((state["t"], scene_state(envs[s].data)))
            if term or trunc:
                trace = None
                if keep_trace:
                    trace = EpisodeTrace(
                        pd.DataFrame(np.concatenate(state["trace"]), columns=TRACE_COLUMNS),
                        {"times_s": [t for t, _ in state["frames"]], "states": [f for _, f in state["frames"]],
                         "log_length_m": float(envs[s].physics.log_length_m)})
                record = _record(info, envs[s], state["episode"], state["seed"], state["pose"])
                if design is not None:
                    record.update(design.values(state["episode"]))
                emit(record, trace)
                del slots[s]
                start(s)


def _worker(config: EvalConfig, ref: PolicyRef, episodes: list[int], out: mp.Queue, traj_dir: str,
            driver_pid: int) -> None:
    """A local worker process: puts each finished record on `out`.

    Exits on its own if the driver process is gone (killed), so no orphan keeps computing. Ignores
    SIGINT (Ctrl-C reaches the whole process group): the driver handles it and stops the workers.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def emit(record, trace):
        if trace is not None:
            write_trace(Path(traj_dir), record["episode"], trace)
        out.put(("record", record))

    try:
        simulate(config, ref, episodes, emit, alive=lambda: _driver_alive(driver_pid))
        out.put(("done", None))
    except Exception as exc:  # reported to the parent, which stops cleanly
        out.put(("error", f"{type(exc).__name__}: {exc}"))


def _chunk(config: EvalConfig, ref: PolicyRef, episodes: list[int]) -> list[tuple[dict, pd.DataFrame | None]]:
    """A Ray task: a chunk of episodes, returned whole (the driver writes them)."""
    out = []
    simulate(config, ref, episodes, lambda record, trace: out.append((record, trace)))
    return out


# -- driver ----------------------------------------------------------------------------------
@contextmanager
def _starting_workers():
    """While workers start: Ctrl-C is held back, and the user's `__main__` is not imported.

    SIGINT is blocked in the driver (delivered when the workers are up), so the forkserver that
    the first start execs inherits it blocked, and so do the workers it forks: Ctrl-C, which
    reaches the whole process group, interrupts the driver alone, which stops the workers, and no
    helper prints a traceback of an interrupted import. The forkserver and the workers need
    nothing from `__main__` (their target and arguments are cranebench's), and a script that calls
    `cranebench.evaluate(...)` without an `if __name__ == "__main__":` guard would otherwise run
    again in each of them, and fail there.
    """
    main = sys.modules.get("__main__")
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__} if main else {}
    if main is not None:
        main.__dict__.pop("__file__", None)
        main.__spec__ = None
    held: list[int] = []  # a Ctrl-C that arrives meanwhile: raised once every started worker is known
    try:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    except ValueError:  # not the main thread: no Python handler to defer
        previous = None
    blocked = hasattr(signal, "pthread_sigmask")
    if blocked:
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if main is not None:
            main.__dict__.pop("__spec__", None)
            main.__dict__.update(saved)
        if blocked:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a blocked Ctrl-C is handled (held) here
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    if held:
        raise KeyboardInterrupt


def _run_local(config: EvalConfig, ref: PolicyRef, todo: list[int], traj_dir: Path, keep) -> None:
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["cranebench._worker_signals"])  # workers ignore SIGINT from the start
    results: mp.Queue = ctx.Queue()
    n_workers = min(config.workers, len(todo))
    shares = [todo[w::n_workers] for w in range(n_workers)]
    procs = [ctx.Process(target=_worker, args=(config, ref, share, results, str(traj_dir), os.getpid()), daemon=True)
             for share in shares]
    running = len(procs)
    try:
        with _starting_workers():
            for p in procs:
                p.start()
        while running:
            try:
                kind, payload = results.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    raise EvaluationError("an evaluation worker died; finished episodes are kept, "
                                          "rerun the same command to continue") from None
                continue
            if kind == "record":
                keep(payload)
            elif kind == "done":
                running -= 1
            else:
                raise EvaluationError(f"evaluation worker failed: {payload}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            if p.pid is not None:  # started
                p.join()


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


def run_evaluation(config: EvalConfig, progress: Callable[[int, int, int, float], None] | None = None,
                   command: str | None = None) -> pd.DataFrame:
    """Run (or finish) an evaluation and return its per-episode records, sorted by episode.

    `progress`, if given, is called as progress(done, total, successes, elapsed_s) after each
    finished episode.
    """
    config.validate()
    ref = resolve(config.policy)
    perturbations = tuple(p for spec in config.perturb for p in parse_spec(spec))
    out_dir = run_dir(config, ref, perturbations)
    manifest = {
        "policy": config.policy, "policy_name": ref.name, "policy_kind": ref.kind,
        "policy_sha256": ref.sha256, "perturbations": [{"kind": p.kind, **p.params()} for p in perturbations],
        "condition": condition_name(config, perturbations), "seed": config.seed, "version": __version__,
        "env_id": ENV_ID, "provenance": provenance(),
    }
    if config.design is not None:
        manifest["design"] = config.design.describe()
    manifest_path = out_dir / "manifest.json"
    summary_path = out_dir / "summary.json"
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
                raise EvaluationError(f"{out_dir} holds a design with different settings; delete it or pass another "
                                      "--results directory")
        difference = provenance_mismatch(old.get("provenance"), manifest["provenance"])
        if difference:
            raise EvaluationError(f"{out_dir} holds results with a different {difference}; "
                                  "delete it or pass another --results directory")
        if summary_path.exists():
            stored_episodes = int(json.loads(summary_path.read_text()).get("episodes", 0))

    log_path = out_dir / "episodes.jsonl"
    records = _read_records(log_path)
    if config.design is not None:
        difference = config.design.mismatch(records)
        if difference:
            raise EvaluationError(f"{out_dir} holds records that are not this design's ({difference}); "
                                  "delete it or pass another --results directory")
    done = {r["episode"] for r in records}
    # A smaller request than the store holds is answered from the store: nothing is rewritten.
    from_store = config.episodes < stored_episodes or any(e >= config.episodes for e in done)
    todo = [i for i in range(config.episodes) if i not in done]
    if todo or not from_store:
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
    successes = sum(r["success"] for r in records if r["episode"] < config.episodes)
    finished = sum(1 for r in records if r["episode"] < config.episodes)
    t0 = time.time()
    if progress:
        progress(finished, config.episodes, successes, 0.0)

    if todo:
        # Rewrite the log without any torn last line before appending to it.
        atomic_write_text(log_path, "".join(json.dumps(r) + "\n" for r in records))
        with open(log_path, "a") as log:
            def keep(record: dict) -> None:
                nonlocal finished, successes
                log.write(json.dumps(record) + "\n")
                log.flush()
                os.fsync(log.fileno())
                records.append(record)
                finished += 1
                successes += record["success"]
                if progress:
                    progress(finished, config.episodes, successes, time.time() - t0)

            run = _run_ray if config.backend == "ray" else _run_local
            run(config, ref, todo, out_dir / "trajectories", keep)

    frame = pd.DataFrame([r for r in records if r["episode"] < config.episodes]).sort_values("episode")
    frame = with_store_columns(frame.reset_index(drop=True), ref.name, manifest["condition"], config.seed, ENV_ID)
    summary = summarize(frame)
    nominal = Path(config.results_dir) / ref.name / "nominal" / f"seed{config.seed}" / "episodes.parquet"
    # Not for a design or a search: each episode has parameters of its own, and a search repeats
    # its seeds, so episodes do not pair with the nominal run's one to one.
    if perturbations and config.design is None and nominal.exists():
        summary.update(retention(frame, pd.read_parquet(nominal)))
        summary["intervals"].update(retention_interval())
    if not from_store:
        write_episodes(frame, out_dir / "episodes.parquet", {
            key: manifest[key] for key in ("policy", "policy_name", "policy_sha256", "condition", "perturbations",
                                           "seed", "env_id", "version", "provenance", "design") if key in manifest})
        atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    frame.attrs["summary"] = summary
    frame.attrs["dir"] = str(out_dir)
    frame.attrs["from_store"] = from_store  # answered from a larger stored evaluation, nothing written
    frame.attrs["stored_episodes"] = max(stored_episodes, len({r["episode"] for r in records}))
    if config.design is not None:
        frame.attrs["design_n"] = config.design.n
    return frame


def evaluate(policy: str, perturb: str | tuple[str, ...] | list[str] = (), episodes: int = 1000, seed: int = 0,
             workers: int = 1, batch: int = 8, trajectories: int = 5,
             results_dir: str | Path = RESULTS_DIR) -> pd.DataFrame:
    """Evaluate `policy` under `perturb` (spec strings, composed) and return the episode records.

    The notebook face of `cranebench eval`: same store, same resumption, same records.
    `frame.attrs["summary"]` holds the summary and `frame.attrs["dir"]` the results folder.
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
