"""The evaluation's engine: episodes of many evaluations stepped in lockstep, in a warm pool of
worker processes.

`Lockstep` steps a batch of env slots together, one policy call per policy per step. A slot that
finishes an episode takes the next one waiting, whatever evaluation ("cell": a policy under a
condition) it belongs to, so the batch stays full until the last episodes of the last cell have
started, rather than draining at the end of every cell. An env is reused by the next episode of
the same perturbations and frame stack (a reset restores it), and built otherwise; each policy
is loaded once per process (`actor_for`).

`WorkerPool` keeps worker processes, and so their imports, loaded policies and envs, across the
evaluations of a sequence (`cranebench suite`, a sweep, a probe): its driver hands out episodes a
few at a time (each worker holds its batch and a short queue), so a worker whose episodes end
early takes the ones still waiting, and every worker stays busy until the end. `worker_pool()`
makes one the active pool of a block; `cranebench.evaluation` uses the active pool, or a pool of
its own for a single evaluation.

Which slot, worker or call an episode runs in changes nothing of its record: an episode is
seeded from (seed, i) alone, its env is reset, and a policy call gives each env the actions it
would get alone (`cranebench.policies.POLICY_ROWS`).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
from collections import Counter, OrderedDict, deque
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pandas as pd

from cranebench.model import ACTUATORS
from cranebench.perturbations import Perturbation, parse_spec
from cranebench.policies import BatchActor, PolicyRef
from cranebench.seeding import episode_seed
from cranebench.store import SEQUENCE_TIMES_S, EpisodeTrace, write_trace

TRACE_COLUMNS = ["t_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s"]
IDLE_ENVS = 32  # envs a process keeps for later episodes of perturbations no slot runs now
ACTORS_KEPT = 16  # loaded policies a process keeps


class PoolError(RuntimeError):
    """A worker failed or died; the message says what to do (`cranebench.evaluation` raises it as
    its EvaluationError)."""


# -- what a worker runs ----------------------------------------------------------------------
@dataclass
class Cell:
    """One evaluation as a worker runs it: its config (`cranebench.evaluation.EvalConfig`), policy,
    parsed perturbations, and the folder its traces go to (None: traces are returned, not written)."""

    config: Any
    ref: PolicyRef
    perturbations: tuple[Perturbation, ...]
    traj_dir: str | None = None
    id: int = 0

    @classmethod
    def of(cls, config, ref: PolicyRef, traj_dir: str | Path | None = None, id: int = 0) -> Cell:
        perturbations = tuple(p for spec in config.perturb for p in parse_spec(spec))
        return cls(config, ref, perturbations, None if traj_dir is None else str(traj_dir), id)

    @property
    def batch(self) -> int:
        return self.config.batch

    @property
    def env_key(self) -> tuple | None:
        """Envs of equal keys are interchangeable between episodes; None: an env per episode (a design)."""
        if self.config.design is not None:
            return None
        return tuple(repr(p) for p in self.perturbations), self.ref.n_stack  # a dataclass's repr: every field


_ACTORS: OrderedDict[PolicyRef, BatchActor] = OrderedDict()


def actor_for(ref: PolicyRef) -> BatchActor:
    """The process's actor of `ref`, loaded on first use (a changed file is another ref: its hash)."""
    actor = _ACTORS.pop(ref, None) or BatchActor(ref)
    _ACTORS[ref] = actor
    while len(_ACTORS) > ACTORS_KEPT:
        _ACTORS.popitem(last=False)
    return actor


def _record(info: dict, env, episode: int, seed: int, start_pose: tuple[float, ...]) -> dict:
    d = env.data
    q = [float(d.joint(a).qpos[0]) for a in ACTUATORS]
    rec = {
        "episode": episode, "seed": seed, "success": bool(info["success"]),
        "termination": info["termination"], "cycle_time_s": float(info["cycle_time_s"]),
        "energy_q1_q4_J": float(info["energy_q1_q4_J"]),
        "log_x_m": start_pose[0], "log_y_m": start_pose[1], "log_yaw_rad": start_pose[2],
    }
    for name, e in zip(ACTUATORS, info["energy_J"]):
        rec[f"energy_{name}_J"] = float(e)
    for name, e in zip(ACTUATORS, info["energy_total_J"]):
        rec[f"energy_total_{name}_J"] = float(e)
    for name, v in zip(ACTUATORS, q):
        rec[f"end_{name}"] = v
    grasp_q = info.get("grasp_q")
    for k, name in enumerate(ACTUATORS):  # the posture at grasp initiation (nan: no grasp)
        rec[f"grasp_{name}"] = float(grasp_q[k]) if grasp_q is not None else float("nan")
    rec["ground_strikes"] = int(info["ground_strikes"])
    rec["max_strike_impulse_N_s"] = float(info["max_strike_impulse_N_s"])
    for key in ("vehicle_roll_amplitude_deg", "vehicle_pitch_amplitude_deg"):
        if key in info:
            rec[key] = float(info[key])
    for key, v in env.perturbation_values.items():
        rec[f"p_{key}"] = float(v)
    return rec


class _Slot:
    __slots__ = ("cell", "actor", "episode", "seed", "obs", "trace", "keep_trace", "pose", "want", "t", "frames")


class Lockstep:
    """Env slots stepped together: `start(cell, episode)` while `can_start(batch)`, then `step()`.

    `emit(cell, record, trace)` is called as each episode finishes; `trace` is its
    `cranebench.store.EpisodeTrace` for episodes below the cell's `trajectories`, else None.
    `calls` counts the policy calls by the envs they covered, and `waiting_calls` those made
    while episodes were waiting to start (`step(waiting=True)`).
    """

    def __init__(self, emit: Callable[[Cell, dict, EpisodeTrace | None], None]):
        from cranebench.env import ACTION_REPEAT, TIME_STEP_S

        self.emit = emit
        self.period_s = TIME_STEP_S * ACTION_REPEAT
        self.slots: list[_Slot | None] = []
        self.envs: list[Any] = []  # each slot's env (kept between episodes), and its key
        self.keys: list[tuple | None] = []
        self.idle: OrderedDict[tuple, list] = OrderedDict()  # envs of keys no slot holds, least recent first
        self.calls: Counter[int] = Counter()
        self.waiting_calls: Counter[int] = Counter()

    @property
    def active(self) -> int:
        return sum(s is not None for s in self.slots)

    def can_start(self, batch: int) -> bool:
        return self.active < batch

    def _env_for(self, i: int, cell: Cell, episode: int):
        from cranebench.env import CraneGraspEnv

        key = cell.env_key
        if key is not None and self.keys[i] == key:
            return self.envs[i]
        old, old_key = self.envs[i], self.keys[i]
        if old is not None:
            if old_key is None:
                old.close()
            else:
                self.idle.setdefault(old_key, []).append(old)
                self.idle.move_to_end(old_key)
                while sum(len(v) for v in self.idle.values()) > IDLE_ENVS:
                    first = next(iter(self.idle))
                    self.idle[first].pop(0).close()
                    if not self.idle[first]:
                        del self.idle[first]
        env = None
        if key is not None and self.idle.get(key):
            env = self.idle[key].pop()
            if not self.idle[key]:
                del self.idle[key]
        if env is None:
            # Under a design each episode gets an env of its own parameters.
            perturbations = (cell.perturbations if cell.config.design is None
                             else cell.config.design.perturbations(cell.perturbations, episode))
            env = CraneGraspEnv(perturbations=perturbations, n_stack=cell.ref.n_stack, record_trace=True)
        self.envs[i], self.keys[i] = env, key
        return env

    def start(self, cell: Cell, episode: int) -> None:
        from cranebench.scene import state as scene_state

        i = next((k for k, s in enumerate(self.slots) if s is None), len(self.slots))
        if i == len(self.slots):
            self.slots.append(None)
            self.envs.append(None)
            self.keys.append(None)
        config, design = cell.config, cell.config.design
        # Under a design, its own seed index (a search repeats the same seeds for each candidate).
        seed = episode_seed(config.seed, episode if design is None else design.seed_index(episode))
        env = self._env_for(i, cell, episode)
        obs, _ = env.reset(seed=seed)
        actor = actor_for(cell.ref)
        actor.reset(i, seed)
        d = env.data
        quat = d.body("log").xquat
        yaw = float(2 * math.atan2(quat[3], quat[0]))
        s = _Slot()
        s.cell, s.actor, s.episode, s.seed, s.obs, s.trace = cell, actor, episode, seed, obs, []
        s.keep_trace = episode < config.trajectories
        s.pose = (float(d.body("log").xpos[0]), float(d.body("log").xpos[1]), yaw)
        # the scene at the first decision at or after each sequence time (the report's Fig. 6)
        s.want, s.t, s.frames = (list(SEQUENCE_TIMES_S) if s.keep_trace else []), 0.0, []
        while s.want and s.t >= s.want[0] - 1e-9:
            s.frames.append((s.want.pop(0), scene_state(d)))
        self.slots[i] = s

    def step(self, waiting: bool = False) -> None:
        """One decision of every active slot: a policy call per policy, then each env's step."""
        from cranebench.scene import state as scene_state

        active = [i for i, s in enumerate(self.slots) if s is not None]
        groups: dict[int, list[int]] = {}
        for i in active:
            groups.setdefault(id(self.slots[i].actor), []).append(i)
        actions: dict[int, np.ndarray] = {}
        for members in groups.values():
            actor = self.slots[members[0]].actor
            for i, a in zip(members, actor.act(members, np.stack([self.slots[i].obs for i in members]))):
                actions[i] = a
            self.calls[len(members)] += 1
            if waiting:
                self.waiting_calls[len(members)] += 1
        for i in active:
            s, env = self.slots[i], self.envs[i]
            o, _, term, trunc, info = env.step(actions[i])
            s.obs = o
            if s.keep_trace:
                s.trace.append(info["trace"])
                s.t += self.period_s
                if not (term or trunc):
                    while s.want and s.t >= s.want[0] - 1e-9:
                        s.frames.append((s.want.pop(0), scene_state(env.data)))
                elif s.want:  # ended before the last time: its last state, at its own time
                    s.frames.append((s.t, scene_state(env.data)))
            if term or trunc:
                trace = None
                if s.keep_trace:
                    trace = EpisodeTrace(
                        pd.DataFrame(np.concatenate(s.trace), columns=TRACE_COLUMNS),
                        {"times_s": [t for t, _ in s.frames], "states": [f for _, f in s.frames],
                         "log_length_m": float(env.physics.log_length_m)})
                record = _record(info, env, s.episode, s.seed, s.pose)
                if s.cell.config.design is not None:
                    record.update(s.cell.config.design.values(s.episode))
                self.slots[i] = None
                self.emit(s.cell, record, trace)

    def close(self) -> None:
        for env in [*self.envs, *(e for v in self.idle.values() for e in v)]:
            if env is not None:
                env.close()
        self.envs = [None] * len(self.envs)
        self.keys = [None] * len(self.keys)
        self.idle.clear()


def run_cells(work: Sequence[tuple[Cell, Sequence[int]]], emit: Callable[[Cell, dict, EpisodeTrace | None], None],
              alive: Callable[[], bool] = lambda: True, engine: Lockstep | None = None) -> Lockstep:
    """Run each cell's episodes in this process, in one batch: a slot freed by a cell's last
    episodes takes the next cell's first. Stops early when `alive()` turns false."""
    engine = engine or Lockstep(emit)
    todo = deque((cell, ep) for cell, episodes in work for ep in episodes)
    try:
        while todo or engine.active:
            while todo and engine.can_start(todo[0][0].batch):
                engine.start(*todo.popleft())
            if not alive():
                break
            engine.step(waiting=bool(todo))
    finally:
        engine.close()
    return engine


# -- worker processes ------------------------------------------------------------------------
def _driver_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _pool_worker(index: int, inbox: mp.Queue, out: mp.Queue, driver_pid: int) -> None:
    """A worker process of a `WorkerPool`: runs the episodes the driver hands it, and puts each
    finished record on `out`.

    Messages in: ("cell", Cell), ("episodes", cell id, [episode, ...]), ("end", [cell id, ...])
    (forget them, report the policy calls since the last end), ("stop",). Out: ("record", index,
    cell id, record), ("calls", index, calls, waiting calls), ("error", index, message).

    Exits on its own if the driver process is gone (killed), so no orphan keeps computing. Ignores
    SIGINT (Ctrl-C reaches the whole process group): the driver handles it and stops the workers.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cells: dict[int, Cell] = {}
    waiting: deque[tuple[int, int]] = deque()

    def emit(cell: Cell, record: dict, trace) -> None:
        if trace is not None:
            write_trace(Path(cell.traj_dir), record["episode"], trace)
        out.put(("record", index, cell.id, record))

    engine = Lockstep(emit)
    try:
        while True:
            idle = not engine.active and not waiting
            try:
                message = inbox.get(timeout=1.0) if idle else inbox.get_nowait()
            except queue.Empty:
                message = None
            while message is not None:
                kind = message[0]
                if kind == "cell":
                    cells[message[1].id] = message[1]
                elif kind == "episodes":
                    waiting.extend((message[1], ep) for ep in message[2])
                elif kind == "end":
                    for cell_id in message[1]:
                        cells.pop(cell_id, None)
                    out.put(("calls", index, dict(engine.calls), dict(engine.waiting_calls)))
                    engine.calls.clear()
                    engine.waiting_calls.clear()
                elif kind == "stop":
                    return
                try:
                    message = inbox.get_nowait()
                except queue.Empty:
                    message = None
            if not _driver_alive(driver_pid):
                return
            while waiting and engine.can_start(cells[waiting[0][0]].batch):
                cell_id, ep = waiting.popleft()
                engine.start(cells[cell_id], ep)
            if engine.active:
                engine.step(waiting=bool(waiting))
    except Exception as exc:  # reported to the driver, which stops cleanly
        out.put(("error", index, f"{type(exc).__name__}: {exc}"))
    finally:
        engine.close()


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


@dataclass
class Job:
    """One evaluation's share of a pool run: its cell and the episodes still to run."""

    cell: Cell
    todo: Sequence[int]


DIED = "an evaluation worker died; finished episodes are kept, rerun the same command to continue"


class WorkerPool:
    """Up to `size` worker processes, started on first need and kept until `close()`.

    `run(jobs, keep)` runs the jobs' episodes in the workers and calls `keep(job index, record)`
    as each finishes. `started` counts the processes started over the pool's life; `calls` and
    `waiting_calls` (`Lockstep`'s) sum the workers' policy calls over its runs.
    """

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"a pool needs at least one worker, got {size}")
        self.size = size
        self._ctx = mp.get_context("forkserver")
        self._ctx.set_forkserver_preload(["cranebench._worker_signals"])  # workers ignore SIGINT from the start
        self._results: mp.Queue | None = None
        self._procs: list = []
        self._inboxes: list = []
        self._next_cell = 0
        self.started = 0
        self.calls: Counter[int] = Counter()
        self.waiting_calls: Counter[int] = Counter()

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def _start(self, n: int) -> None:
        n = min(n, self.size)
        if len(self._procs) >= n:
            return
        if self._results is None:
            self._results = self._ctx.Queue()
        with _starting_workers():
            while len(self._procs) < n:
                inbox = self._ctx.Queue()
                proc = self._ctx.Process(target=_pool_worker, daemon=True,
                                         args=(len(self._procs), inbox, self._results, os.getpid()))
                self._inboxes.append(inbox)
                self._procs.append(proc)
                proc.start()
                self.started += 1

    def _check_alive(self) -> None:
        if any(not p.is_alive() for p in self._procs):
            raise PoolError(DIED)

    def _get(self):
        """The next message from the workers; PoolError if one of them died meanwhile."""
        while True:
            try:
                return self._results.get(timeout=1.0)
            except queue.Empty:
                self._check_alive()

    def run(self, jobs: Sequence[Job], keep: Callable[[int, dict], None],
            started: Callable[[int], None] | None = None) -> None:
        """Run the jobs' episodes; `started(job index)` is called as a job's first episode is handed out.

        Episodes are handed out in order, a few at a time: each worker holds at most its batch and
        a short queue (all of them where there is one worker), and gets more as its episodes
        finish, so the workers finish together. On any failure or interruption the workers are
        stopped (finished records have been kept) and the exception propagates.
        """
        pending = deque((j, ep) for j, job in enumerate(jobs) for ep in job.todo)
        total = len(pending)
        if not total:
            return
        ids = []
        for job in jobs:
            job.cell.id = self._next_cell
            ids.append(self._next_cell)
            self._next_cell += 1
        index = {cell_id: j for j, cell_id in enumerate(ids)}
        try:
            self._start(total)
            workers = len(self._procs)
            outstanding = [0] * workers
            known: list[set[int]] = [set() for _ in range(workers)]
            announced: set[int] = set()

            def feed(w: int, limit: float = math.inf) -> None:
                while pending:
                    j = pending[0][0]
                    batch = jobs[j].cell.batch
                    cap = min(limit, math.inf if workers == 1 else batch + max(1, batch // 4))
                    if outstanding[w] >= cap:
                        return
                    if j not in known[w]:
                        self._inboxes[w].put(("cell", jobs[j].cell))
                        known[w].add(j)
                    if j not in announced:
                        announced.add(j)
                        if started:
                            started(j)
                    episodes = []
                    while pending and pending[0][0] == j and outstanding[w] < cap:
                        episodes.append(pending.popleft()[1])
                        outstanding[w] += 1
                    self._inboxes[w].put(("episodes", ids[j], episodes))

            for w in range(workers):  # a small run shared evenly
                feed(w, limit=math.ceil(total / workers))
            done, checked = 0, time.monotonic()
            while done < total:
                message = self._get()
                if message[0] == "record":
                    _, w, cell_id, record = message
                    outstanding[w] -= 1
                    feed(w)
                    keep(index[cell_id], record)
                    done += 1
                elif message[0] == "error":
                    raise PoolError(f"evaluation worker failed: {message[2]}")
                if time.monotonic() - checked > 1.0:  # a dead worker, while the others still report
                    self._check_alive()
                    checked = time.monotonic()
            reporting = [w for w in range(workers) if known[w]]
            for w in reporting:
                self._inboxes[w].put(("end", ids))
            for _ in reporting:
                message = self._get()
                if message[0] == "error":
                    raise PoolError(f"evaluation worker failed: {message[2]}")
                if message[0] == "calls":
                    self.calls.update(message[2])
                    self.waiting_calls.update(message[3])
        except BaseException:
            self.close(wait=False)
            raise

    def close(self, wait: bool = True) -> None:
        """Stop the workers: asked to (`wait`), or terminated; a later `run` starts new ones."""
        if wait:
            for inbox, proc in zip(self._inboxes, self._procs):
                if proc.is_alive():
                    inbox.put(("stop",))
        for proc in self._procs:
            if wait:
                proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        for proc in self._procs:
            if proc.pid is not None:  # started
                proc.join()
        for q in [*self._inboxes, *([self._results] if self._results is not None else [])]:
            q.cancel_join_thread()
            q.close()
        self._procs, self._inboxes, self._results = [], [], None

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close(wait=exc[0] is None)


_ACTIVE: list[WorkerPool] = []


@contextmanager
def worker_pool(workers: int) -> Iterator[WorkerPool]:
    """A warm pool of `workers` processes for the evaluations of the block (`cranebench.evaluation`
    uses it for every local evaluation asking for that many workers); closed when the block ends."""
    pool = WorkerPool(workers)
    _ACTIVE.append(pool)
    try:
        with pool:
            yield pool
    finally:
        _ACTIVE.remove(pool)


def active_pool(workers: int) -> WorkerPool | None:
    """The innermost active pool of `workers` processes, if any."""
    return next((p for p in reversed(_ACTIVE) if p.size == workers), None)
