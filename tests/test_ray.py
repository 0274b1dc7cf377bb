"""The Ray backend against a local Ray instance with 2 CPUs, a killed worker included."""

import json
import subprocess
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

ray = pytest.importorskip("ray")

from cranebench.evaluation import EvalConfig, run_evaluation  # noqa: E402
from cranebench.training import TrainConfig, train_seeds  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _config(tmp_path, name, **kw):
    return EvalConfig(policy="scripted", episodes=8, seed=3, batch=2, trajectories=2,
                      results_dir=str(tmp_path / name), **kw)


def test_ray_gives_the_local_records(local_ray, tmp_path):
    local = run_evaluation(_config(tmp_path, "local", workers=2))
    remote = run_evaluation(_config(tmp_path, "ray", backend="ray", chunk=3))
    pd.testing.assert_frame_equal(local, remote)
    assert len(list((Path(remote.attrs["dir"]) / "trajectories").glob("*.parquet"))) == 2


def test_a_killed_worker_loses_only_its_chunk(local_ray, tmp_path):
    config = _config(tmp_path, "kill", backend="ray", chunk=4)
    config = EvalConfig(**{**config.__dict__, "episodes": 16})
    result = {}
    thread = threading.Thread(target=lambda: result.update(frame=run_evaluation(config)))
    thread.start()
    killed = None
    deadline = time.time() + 120
    while killed is None and time.time() < deadline:  # Ray titles a task's worker "ray::_chunk"
        pids = subprocess.run(["pgrep", "-f", "ray::_chunk"], capture_output=True, text=True).stdout.split()
        if pids:
            killed = int(pids[0])
            subprocess.run(["kill", "-9", str(killed)])
        time.sleep(0.05)
    thread.join(timeout=300)
    assert killed is not None and not thread.is_alive()
    frame = result["frame"]
    assert sorted(frame["episode"]) == list(range(16))
    local = run_evaluation(EvalConfig(**{**config.__dict__, "backend": "local", "workers": 1,
                                         "results_dir": str(tmp_path / "kill-local")}))
    pd.testing.assert_frame_equal(frame, local)


def test_one_training_run_per_seed(local_ray, tmp_path):
    base = TrainConfig(name="S", steps=128, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, net_arch=(16, 16),
                       eval_episodes=0)
    dirs = train_seeds(base, [1, 2], policies_dir=tmp_path, backend="ray")
    assert [Path(d).name for d in dirs] == ["S-seed1", "S-seed2"]
    for d, seed in zip(dirs, (1, 2)):
        meta = json.loads((Path(d) / "metadata.json").read_text())
        assert meta["seed"] == seed and meta["steps"] == 128
        # A task has one core: in-process envs and a one-thread update, which its reproduce command keeps.
        recorded = json.loads((Path(d) / "config.json").read_text())
        assert recorded["config"]["vec_env"] == "dummy" and recorded["config"]["update_threads"] == 1
        assert "--set update_threads=1" in recorded["reproduce"]
