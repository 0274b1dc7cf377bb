"""scripts/ship_policy.py: a run's best checkpoint becomes a policy folder, its logs beside it."""

import json
from pathlib import Path

import pytest
from conftest import load_script


def _ship_module():
    return load_script("ship_policy")


def _run(root: Path, finished: bool) -> Path:
    run = root / "T-seed1"
    (run / "best").mkdir(parents=True)
    for f in ("model.zip", "vecnormalize.pkl"):
        (run / f).write_bytes(b"latest")
        (run / "best" / f).write_bytes(b"best")
    best = {"key": [0.9, -5.0], "steps": 4_000_000, "episodes": 20, "success_rate": 0.9, "mean_cycle_time_s": 5.0,
            "mean_energy_J": 7000.0}
    (run / "best" / "checkpoint.json").write_text(json.dumps({"steps": 4_000_000, "best_eval": best}))
    (run / "checkpoint.json").write_text(json.dumps({"steps": 6_000_000, "episodes": 900, "lesson": 41,
                                                    "wall_time_s": 3600.0, "best_eval": best}))
    (run / "metadata.json").write_text(json.dumps({"steps": 2_000_000, "finished": finished, "energy": False}))  # stale
    (run / "config.json").write_text(json.dumps({"config": {"steps": 17_500_000}}))
    (run / "train_log.csv").write_text("steps\n8192\n")
    return run


def test_a_stopped_run_ships_only_when_asked_and_says_it_goes_on(tmp_path):
    ship = _ship_module().ship
    run = _run(tmp_path / "runs", finished=False)
    with pytest.raises(SystemExit, match="has not finished .* pass --unfinished"):
        ship("T-seed1", tmp_path / "runs", tmp_path / "policies")
    assert not (tmp_path / "policies").exists()
    meta = ship("T-seed1", tmp_path / "runs", tmp_path / "policies", unfinished=True)
    dst = tmp_path / "policies" / "T-seed1"
    assert (dst / "model.zip").read_bytes() == b"best" and (dst / "train_log.csv").exists()
    assert (meta["steps"], meta["run_steps"], meta["planned_steps"]) == (4_000_000, 6_000_000, 17_500_000)
    assert "chosen at 4,000,000 of 6,000,000 steps trained so far (the run, of 17,500,000 steps" in meta["selected"]
    assert json.loads((dst / "metadata.json").read_text()) == meta
    assert (run / "model.zip").read_bytes() == b"latest"  # the run folder is left as it was


def test_last_ships_the_runs_final_weights_and_names_the_best_it_passed_over(tmp_path):
    ship = _ship_module().ship
    run = _run(tmp_path / "runs", finished=True)
    (run / "metadata.json").write_text(json.dumps({"steps": 6_000_000, "finished": True, "energy": False}))
    meta = ship("T-seed1", tmp_path / "runs", tmp_path / "policies", last=True)
    dst = tmp_path / "policies" / "T-seed1"
    assert (dst / "model.zip").read_bytes() == b"latest" and (dst / "vecnormalize.pkl").read_bytes() == b"latest"
    assert json.loads((dst / "checkpoint.json").read_text())["steps"] == 6_000_000
    assert (meta["steps"], meta["run_steps"], meta["planned_steps"]) == (6_000_000, 6_000_000, 17_500_000)
    assert meta["selected"].startswith("the run's last weights, at 6,000,000 steps; not the run's best checkpoint")
    assert "which chose 4,000,000 steps" in meta["selected"] and meta["selected_eval"] == {}
    assert meta["checkpoint"] == "last"


def test_average_ships_the_weights_averaged_over_the_tail_and_says_over_which_updates(tmp_path):
    ship = _ship_module().ship
    run = _run(tmp_path / "runs", finished=True)
    (run / "metadata.json").write_text(json.dumps({"steps": 6_000_000, "finished": True, "energy": False}))
    with pytest.raises(SystemExit, match="averaged no weights .* without --set average_from"):
        ship("T-seed1", tmp_path / "runs", tmp_path / "policies", average=True)
    (run / "average").mkdir()
    for f in ("model.zip", "vecnormalize.pkl"):
        (run / "average" / f).write_bytes(b"average")
    averaged = {"updates": 549, "from_step": 4_500_000, "first_step": 4_505_600, "last_step": 6_000_000}
    (run / "average" / "checkpoint.json").write_text(json.dumps({"steps": 6_000_000, "averaged": averaged}))
    (run / "average_eval_log.csv").write_text("steps\n5000000\n")
    meta = ship("T-seed1", tmp_path / "runs", tmp_path / "policies", average=True)
    dst = tmp_path / "policies" / "T-seed1"
    assert (dst / "model.zip").read_bytes() == b"average" and (dst / "vecnormalize.pkl").read_bytes() == b"average"
    assert (dst / "average_eval_log.csv").exists()
    assert meta["checkpoint"] == "average" and meta["averaged"] == averaged
    assert meta["selected"].startswith("the mean of the run's weights after each of its 549 updates from 4,505,600 "
                                       "to 6,000,000 steps (average/); not the run's best checkpoint")
