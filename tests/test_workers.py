"""The evaluation engine (cranebench.workers): warm workers across evaluations, batches kept full
across them, and records that do not depend on either."""

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cranebench.evaluation import EvalConfig, EvaluationError, run_evaluation, run_evaluations, worker_pool
from cranebench.policies import POLICY_ROWS, BatchActor, resolve
from cranebench.workers import Cell, run_cells

SHIPPED = Path(__file__).resolve().parent.parent / "policies" / "A-seed1"
CONDITIONS = [(), ("mass",), ("slope",)]


def _configs(root, episodes=3, batch=2, workers=2, conditions=CONDITIONS, policy="scripted"):
    return [EvalConfig(policy=policy, perturb=c, episodes=episodes, batch=batch, workers=workers, trajectories=1,
                       results_dir=str(root)) for c in conditions]


def _partial(calls, batch):
    return sum(n for rows, n in calls.items() if rows < batch)


def test_a_sequence_of_evaluations_starts_its_workers_once(tmp_path):
    with worker_pool(2) as pool:
        together = run_evaluations(_configs(tmp_path / "together"))
        assert pool.started == 2
        one_by_one = [run_evaluation(c) for c in _configs(tmp_path / "one-by-one")]
        assert pool.started == 2  # the same two processes ran six evaluations
    alone = [run_evaluation(c) for c in _configs(tmp_path / "alone", workers=1, batch=3)]  # pools of their own
    for a, b, c in zip(together, one_by_one, alone):
        assert Path(a.attrs["dir"]).name == "seed0" and len(a) == 3
        pd.testing.assert_frame_equal(a, b)
        pd.testing.assert_frame_equal(a, c)
        assert (Path(a.attrs["dir"]) / "trajectories" / "episode_000000.parquet").exists()
    # Retention against the nominal run, which was written first.
    assert together[1].attrs["summary"]["paired_episodes"] == 3


def test_freed_slots_take_the_next_evaluations_episodes():
    """In one stream, a slot that an evaluation's last episodes free starts the next one's first:
    every policy call covers the whole batch until the last episode has started, and there are
    fewer partial calls than when each evaluation drains on its own, for the same records."""
    ref = resolve("scripted")
    cells = [Cell.of(c, ref) for c in _configs(None, episodes=5, batch=4, conditions=CONDITIONS[:2])]
    records: dict = {}

    def emit(cell, record, trace):
        records.setdefault(cell.config.perturb, {})[record["episode"]] = record

    together = run_cells([(c, range(5)) for c in cells], emit)
    assert set(together.waiting_calls) == {4}
    first = dict(records)
    records.clear()
    apart = [run_cells([(c, range(5))], emit) for c in cells]
    assert records == first
    partial_apart = sum(_partial(e.calls, 4) for e in apart)
    assert 0 < _partial(together.calls, 4) < partial_apart
    assert sum(together.calls.values()) < sum(sum(e.calls.values()) for e in apart)


def test_one_stream_through_the_pool_keeps_the_batch_full(tmp_path):
    """The same through worker processes (one worker: it is handed every episode at once)."""
    with worker_pool(1) as pool:
        for c in _configs(tmp_path / "apart", episodes=5, batch=4, workers=1):
            run_evaluation(c)
        apart = _partial(pool.calls, 4)
    with worker_pool(1) as pool:
        run_evaluations(_configs(tmp_path / "together", episodes=5, batch=4, workers=1))
        together = _partial(pool.calls, 4)
        assert set(pool.waiting_calls) == {4}
    assert 0 < together < apart


def test_evaluations_of_one_folder_run_one_after_the_other(tmp_path):
    big, small = _configs(tmp_path, episodes=4, conditions=[()])[0], _configs(tmp_path, episodes=2, conditions=[()])[0]
    frames = run_evaluations([big, small])
    assert len(frames[0]) == 4 and frames[1].attrs["from_store"] and len(frames[1]) == 2
    pd.testing.assert_frame_equal(frames[1], frames[0].iloc[:2])


def test_a_row_gets_the_same_action_in_any_batch():
    """A policy call gives each env the action it gets alone, bit for bit (and PPO.load's)."""
    from stable_baselines3 import PPO

    actor = BatchActor(resolve(str(SHIPPED)))
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2 * POLICY_ROWS + 3, actor.model.policy.observation_space.shape[0]))
    together = actor.act(list(range(len(obs))), obs)
    for k in range(len(obs)):
        np.testing.assert_array_equal(actor.act([0], obs[k:k + 1])[0], together[k])
    np.testing.assert_array_equal(actor.act(list(range(5)), obs[3:8]), together[3:8])
    ppo = PPO.load(SHIPPED / "model.zip", device="cpu")
    rows = actor.norm.normalize_obs(obs[:POLICY_ROWS])
    np.testing.assert_array_equal(ppo.predict(rows, deterministic=True)[0], together[:POLICY_ROWS])


def test_a_trained_policys_records_do_not_depend_on_the_batch(tmp_path):
    from cranebench.evaluation import simulate

    ref = resolve(str(SHIPPED))
    out = {}
    for batch in (1, 2):
        got = []
        simulate(EvalConfig(policy=str(SHIPPED), episodes=2, batch=batch, trajectories=0), ref, [0, 1],
                 lambda record, trace: got.append(record))
        out[batch] = sorted(got, key=lambda r: r["episode"])
    assert out[1] == out[2]


def test_a_dying_worker_stops_the_evaluation_and_a_rerun_finishes_it(tmp_path):
    config = EvalConfig(policy="scripted", episodes=24, batch=2, workers=2, trajectories=0, results_dir=str(tmp_path))
    log = tmp_path / "scripted" / "nominal" / "seed0" / "episodes.jsonl"
    with worker_pool(2) as pool:
        def kill():
            deadline = time.time() + 300
            while time.time() < deadline and not (log.exists() and log.read_text().count("\n") >= 2):
                time.sleep(0.05)
            os.kill(pool.pids[1], signal.SIGKILL)

        killer = threading.Thread(target=kill)
        killer.start()
        with pytest.raises(EvaluationError, match="an evaluation worker died; finished episodes are kept"):
            run_evaluation(config)
        killer.join()
        kept = log.read_text().count("\n")
        assert 2 <= kept < 24
        frame = run_evaluation(config)  # the pool starts new workers
        assert pool.started == 4
    assert list(frame["episode"]) == list(range(24))


def test_a_stream_resumes_each_evaluation_without_rerunning(tmp_path):
    import json

    configs = _configs(tmp_path, episodes=4, conditions=CONDITIONS[:2])
    first = run_evaluations(configs)
    for frame in first:  # as a kill would leave them: two records each, the second cut short, no tables
        out = Path(frame.attrs["dir"])
        kept = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()[:2]]
        for r in kept:
            r["cycle_time_s"] = -1.0  # a rerun that recomputed them would overwrite the mark
        (out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in kept) + '{"episode": 3, "succ')
        (out / "episodes.parquet").unlink()
        (out / "summary.json").unlink()
    again = run_evaluations(configs)
    for a, b in zip(first, again):
        assert list(b["episode"]) == [0, 1, 2, 3] and (b["cycle_time_s"] == -1.0).sum() == 2
        marked = b["cycle_time_s"] == -1.0
        pd.testing.assert_frame_equal(a[~marked], b[~marked])
        assert len(pd.read_parquet(Path(b.attrs["dir"]) / "episodes.parquet")) == 4
