import csv
import dataclasses
import json
import pickle
import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

import cranebench.policies
from cranebench.cli import app
from cranebench.env import CraneGraspEnv
from cranebench.policies import BatchActor, resolve
from cranebench.training import RunFinished, TrainConfig, make_vec_env, train

runner = CliRunner()

TINY = dict(n_envs=2, n_steps=64, batch_size=64, n_epochs=1, vec_env="dummy", net_arch=(32, 32),
            checkpoint_every=128)


def _log(run_dir):
    with open(run_dir / "train_log.csv") as f:
        return list(csv.DictReader(f))


def test_curriculum_advances_when_success_is_forced(tmp_path, monkeypatch):
    monkeypatch.setattr(CraneGraspEnv, "is_success", lambda self: True)  # every episode succeeds at once
    run = train(TrainConfig(name="forced", steps=256, advance_window=4, **TINY), policies_dir=tmp_path)
    state = json.loads((run / "checkpoint.json").read_text())
    # One-step episodes: 128 episodes in 256 steps, a lesson per 4 of them.
    assert state["lesson"] >= 10
    lessons = [int(r["lesson"]) for r in _log(run)]
    assert lessons == sorted(lessons) and lessons[-1] == state["lesson"]
    heights = [float(r["plane_height_m"]) for r in _log(run)]
    assert heights[-1] < heights[0]


def test_no_advance_without_success(tmp_path, monkeypatch):
    monkeypatch.setattr(CraneGraspEnv, "is_success", lambda self: False)
    run = train(TrainConfig(name="never", steps=256, advance_window=2, **TINY), policies_dir=tmp_path)
    assert json.loads((run / "checkpoint.json").read_text())["lesson"] == 0


def test_checkpoint_and_resume_continue_steps_and_normalization(tmp_path):
    config = TrainConfig(name="r", steps=256, **TINY)
    cmd1, cmd2 = "cranebench train --name r --steps 256", "cranebench train --resume --name r --steps 512"
    run = train(config, policies_dir=tmp_path, command=cmd1)
    with open(run / "vecnormalize.pkl", "rb") as f:
        first = pickle.load(f).obs_rms
    meta = json.loads((run / "metadata.json").read_text())
    assert meta["steps"] == 256 and meta["finished"]
    with pytest.raises(FileExistsError, match="already holds a policy"):
        train(config, policies_dir=tmp_path)
    saved = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(RunFinished, match="is a finished run of 256 steps, at or beyond the 256 asked; nothing to do"):
        train(config, policies_dir=tmp_path, resume=True, command="again")
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == saved
    train(TrainConfig(name="r", steps=512, **TINY), policies_dir=tmp_path, resume=True, command=cmd2)
    with open(run / "vecnormalize.pkl", "rb") as f:
        second = pickle.load(f).obs_rms
    assert json.loads((run / "metadata.json").read_text())["steps"] == 512
    # The statistics carried on: the count kept growing from the checkpoint's, not from zero.
    assert second.count == pytest.approx(first.count + 256, abs=2)
    steps = [int(r["steps"]) for r in _log(run)]
    assert steps == sorted(steps) and steps[-1] == 512
    recorded = json.loads((run / "config.json").read_text())
    assert recorded["config"]["steps"] == 512
    assert recorded["command"] == cmd1 and recorded["commands"] == [cmd1, cmd2]  # the history is kept


def _fake_run(root, name, steps, finished=True):
    """A run folder as training leaves it, enough for a resume to be judged (no real model)."""
    run = root / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": dataclasses.asdict(TrainConfig(name=name, steps=steps, **TINY)),
                                                 "command": f"cranebench train --name {name}"}))
    (run / "checkpoint.json").write_text(json.dumps({"steps": steps, "episodes": 3, "lesson": 0}))
    (run / "metadata.json").write_text(json.dumps({"steps": steps, "finished": finished}))
    (run / "model.zip").write_bytes(b"weights")
    return run


def test_a_resume_never_writes_a_shipped_policy_and_a_finished_run_says_so(tmp_path, monkeypatch):
    from cranebench.policies import PACKAGE_POLICIES_DIR, shipped_policy

    assert shipped_policy(PACKAGE_POLICIES_DIR / "A-seed1")  # tracked by git, or no git to ask: shipped either way
    assert not shipped_policy(tmp_path / "A")
    # A repository of its own whose policies/S is tracked (shipped) and policies/U is not (a user's run).
    repo = tmp_path / "repo"
    shipped = repo / "policies"
    _fake_run(shipped, "S", 256)
    _fake_run(shipped, "U", 256)
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run(["git", "add", "policies/S"], cwd=repo, check=True)
    monkeypatch.setattr(cranebench.policies, "PACKAGE_POLICIES_DIR", shipped)
    _fake_run(tmp_path / "user", "A", 256, finished=False)

    def files():
        return {p: p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file() and ".git" not in p.parts}

    before = files()
    for args, code, message in (
        (["train", "--resume", "--steps", "1", "--policies-dir", str(tmp_path / "user")], 2,
         "--resume needs --name NAME, the run to continue"),
        (["train", "--resume", "--name", "S", "--steps", "512", "--policies-dir", str(shipped)], 2,
         f"{shipped / 'S'} is a policy shipped with the repository and a resume never writes it"),
        (["train", "--resume", "--name", "U", "--policies-dir", str(shipped)], 0,
         f"{shipped / 'U'} is a finished run of 256 steps, at or beyond the 256 asked; nothing to do"),
        (["train", "--resume", "--name", "A", "--steps", "100", "--policies-dir", str(tmp_path / "user")], 0,
         "is a run of 256 steps, at or beyond the 100 asked; nothing to do"),
    ):
        result = runner.invoke(app, args)
        text = " ".join(result.output.split())
        assert result.exit_code == code and "Traceback" not in result.output and message in text, result.output
        assert files() == before


def test_help_shows_defaults_written_in_brackets():
    result = runner.invoke(app, ["train", "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    text = " ".join(result.output.replace("\u2502", " ").split())
    assert result.exit_code == 0 and "Total agent steps [default: 5,000,000, or the resumed run's]" in text
    result = runner.invoke(app, ["report", "-h"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    text = " ".join(result.output.replace("\u2502", " ").split())
    assert result.exit_code == 0 and "one in the store [default: A, or the first trained policy]" in text


def test_energy_switch_reaches_the_envs():
    for energy in (False, True):
        venv = make_vec_env(TrainConfig(energy=energy, **TINY), lesson=0)
        assert venv.get_attr("energy") == [energy] * 2
        assert venv.get_attr("log_length_m") == [1.5] * 2
        venv.close()
    # The energy scaling and the shaping weight reach the envs too.
    venv = make_vec_env(TrainConfig(energy=True, energy_exponent=3.0, energy_scale_J=2e4, shaping_weight=0.0, **TINY), 0)
    assert venv.get_attr("energy_exponent") == [3.0] * 2 and venv.get_attr("energy_scale_J") == [2e4] * 2
    assert venv.get_attr("shaping_weight") == [0.0] * 2
    venv.close()


def test_saved_policy_loads_and_acts_deterministically(tmp_path):
    run = train(TrainConfig(name="d", steps=128, **TINY), policies_dir=tmp_path)
    ref = resolve(str(run))
    assert ref.kind == "sb3" and len(ref.sha256) == 64 and ref.n_stack == 8
    actor = BatchActor(ref)
    env = CraneGraspEnv()
    obs = np.stack([env.reset(seed=s)[0] for s in range(3)])
    a, b = actor.act([0, 1, 2], obs), actor.act([0, 1, 2], obs)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (3, 6) and np.all(np.abs(a) <= 1.0)


@pytest.mark.parametrize("kind", ["batched", "shared"])
def test_worker_vec_envs_match_dummy(kind):
    """The same seeds and actions give the same trajectories, episode ends included, in the
    worker-process vec envs and the in-process one."""
    from dataclasses import replace

    base = TrainConfig(**{**TINY, "n_envs": 3})
    a = make_vec_env(replace(base, vec_env="dummy"), lesson=0)
    b = make_vec_env(replace(base, vec_env=kind, workers=2), lesson=0)
    np.testing.assert_array_equal(a.reset(), b.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for k in range(60):
        act = rng.uniform(-0.2, 0.2, (3, 6))
        act[:, 5] = -1.0  # lesson 0: close on the log below the grapple, then lift it
        if k >= 25:
            act[:, 1] = 0.6
        oa, ra, da, ia = a.step(act)
        ob, rb, db, ib = b.step(act)
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        for i in np.flatnonzero(da):
            ends += 1
            assert ib[i]["termination"] == ia[i]["termination"] and all(ib[i]["episode"][k] == ia[i]["episode"][k] for k in "rl")
            np.testing.assert_array_equal(ib[i]["terminal_observation"], ia[i]["terminal_observation"])
    assert ends >= 1
    b.env_method("set_lesson", 5, indices=[1])
    assert b.get_attr("lesson") == [0, 5, 0]
    a.close()
    b.close()


def test_settings_from_file_and_overrides(tmp_path):
    from cranebench.training import config_with_overrides

    path = tmp_path / "ppo.toml"
    path.write_text("learning_rate = 3e-4\nnet_arch = [64, 64]\nenergy = true\n")
    config = config_with_overrides(TrainConfig(), path, ["clip_range=0.2", "n_envs=4"])
    assert (config.learning_rate, config.net_arch, config.energy) == (3e-4, (64, 64), True)
    assert (config.clip_range, config.n_envs, config.gamma) == (0.2, 4, 0.995)
    with pytest.raises(ValueError, match="unknown training setting 'lr'; valid: name, energy"):
        config_with_overrides(TrainConfig(), sets=["lr=1"])
    with pytest.raises(ValueError, match="must be a float, got 'fast'"):
        config_with_overrides(TrainConfig(), sets=["learning_rate=fast"])


def test_demonstrations_show_progress_off_a_terminal(capsys):
    from cranebench.demonstrations import collect

    demos = collect(TrainConfig().env_kwargs(), 41, 3, seed=0, show=True, every=2)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("demonstrations:")]
    assert len(lines) == 2 and lines[0].startswith("demonstrations: 2/3 episodes")
    assert lines[1].startswith(f"demonstrations: 3/3 episodes, {demos.successes} successes")
    collect(TrainConfig().env_kwargs(), 41, 1, seed=0)  # quiet by default (a library call)
    assert capsys.readouterr().out == ""


def test_scripted_init_clones_the_controller(tmp_path, capsys):
    """`init=scripted`: the policy starts from a least-squares clone of the scripted controller."""
    import dataclasses

    from cranebench.demonstrations import collect

    config = TrainConfig(name="di", steps=256, init="scripted", demo_episodes=8, bc_epochs=40,
                         start_lesson=41, value_warmup_rollouts=2, eval_episodes=1, **{**TINY, "net_arch": (64, 64)})
    run = train(config, policies_dir=tmp_path)
    out = capsys.readouterr().out
    assert "demonstrations: 8/8 episodes" in out and "behaviour cloning: 40/40 epochs, mse" in out
    demo = json.loads((run / "demonstrations.json").read_text())
    assert demo["episodes"] == 8 and demo["samples"] > 300 and demo["lesson"] == 41
    assert demo["final_mse"] < 0.02  # labels in [-1, 1]: a clone, not a random net (about 0.3)
    # The saved policy acts like the controller on states it never saw (other seeds).
    actor = BatchActor(resolve(str(run)))
    held_out = collect(config.env_kwargs(), 41, 1, seed=7)
    pred = np.clip(actor.act(list(range(len(held_out.obs))), held_out.obs), -1, 1)
    mse, power = float(np.mean((pred - held_out.actions) ** 2)), float(np.mean(held_out.actions ** 2))
    assert mse < 0.3 * power
    # The update after the first rollout (learning rate half the initial, the last one's decays
    # to zero) trained the critic only: the policy's std is still the initial one. After the
    # warm-up the policy trains too.
    np.testing.assert_allclose(actor.model.policy.log_std.detach().numpy(), config.log_std_init)
    train(dataclasses.replace(config, steps=512), policies_dir=tmp_path, resume=True)
    log_std = BatchActor(resolve(str(run))).model.policy.log_std.detach().numpy()
    assert not np.allclose(log_std, config.log_std_init)
    # Every checkpoint was evaluated on the full task; best/ and the run's state hold the best.
    with open(run / "eval_log.csv") as f:
        evals = list(csv.DictReader(f))
    assert [int(r["steps"]) for r in evals] == [128, 256, 384, 512] and {r["episodes"] for r in evals} == {"1"}
    key = [(float(r["success_rate"]), -float(r["mean_cycle_time_s"])) for r in evals]
    best_steps = int(evals[max(range(4), key=lambda i: (key[i], -i))]["steps"])  # the first of equals
    best = json.loads((run / "best" / "checkpoint.json").read_text())
    assert best["steps"] == best["best_eval"]["steps"] == best_steps
    assert json.loads((run / "checkpoint.json").read_text())["best_eval"]["steps"] == best_steps
    BatchActor(resolve(str(run / "best")))


def test_sb3_logger_writes_ppo_diagnostics_beside_the_train_log(tmp_path):
    run = train(TrainConfig(name="diag", steps=256, **TINY), policies_dir=tmp_path)
    with open(run / "sb3_log.csv") as f:
        rows = list(csv.DictReader(f))
    for column in ("train/approx_kl", "train/explained_variance", "train/entropy_loss", "train/clip_fraction",
                   "train/value_loss", "train/policy_gradient_loss"):
        assert column in rows[0] and any(r[column] for r in rows), column
    n = len(rows)
    train(TrainConfig(name="diag", steps=512, **TINY), policies_dir=tmp_path, resume=True)
    with open(run / "sb3_log.csv") as f:
        resumed = list(csv.DictReader(f))
    assert len(resumed) > n and float(resumed[-1]["time/total_timesteps"]) >= 384  # continued, not truncated


def test_tensorboard_without_tensorboard_installed_is_one_line(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    result = runner.invoke(app, ["train", "--name", "tb", "--steps", "128", "--policies-dir", str(tmp_path),
                                 "--tensorboard", str(tmp_path / "tb")])
    assert result.exit_code == 2 and "pip install tensorboard" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "tb").exists()


def test_training_under_a_perturbation(tmp_path):
    from cranebench.perturbations import parse_spec

    cmd = f"cranebench train --name p --steps 128 --perturb mass --policies-dir {tmp_path}"
    result = runner.invoke(app, [*cmd.split()[1:], "--envs", "2", "--set", "n_steps=64", "--set", "batch_size=64",
                                 "--set", "n_epochs=1", "--set", "net_arch=32,32", "--set", "checkpoint_every=128"])
    assert result.exit_code == 0, result.output
    recorded = json.loads((tmp_path / "p" / "config.json").read_text())
    assert recorded["config"]["perturb"] == ["mass"]
    assert recorded["perturbations"] == [p.spec_string() for p in parse_spec("mass")]
    from cranebench.training import saved_config

    config = saved_config(tmp_path / "p")
    assert config.perturb == ("mass",)  # a tuple again, as the dataclass holds it
    venv = make_vec_env(config, lesson=0)
    assert venv.get_attr("perturbations") == [parse_spec("mass")] * 2
    venv.close()
    venv = make_vec_env(TrainConfig(**TINY), lesson=0)
    assert venv.get_attr("perturbations") == [()] * 2
    venv.close()
    # The demonstrations' env is perturbed too; the checkpoint evaluation's is not (env_kwargs).
    assert config.training_env_kwargs()["perturbations"] == parse_spec("mass")
    assert "perturbations" not in config.env_kwargs()
    result = runner.invoke(app, ["train", "--resume", "--name", "p", "--steps", "256", "--policies-dir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert saved_config(tmp_path / "p").perturb == ("mass",)


def test_a_bad_training_perturbation_is_one_line(tmp_path):
    for spec, message in (("nosuch", "--perturb nosuch: unknown perturbation 'nosuch'"),
                          ("slope:grade=steep", "slope parameter grade must be a number")):
        result = runner.invoke(app, ["train", "--name", "b", "--steps", "128", "--policies-dir", str(tmp_path),
                                     "--perturb", spec])
        text = " ".join(result.output.split())
        assert result.exit_code == 2 and message in text and "Traceback" not in result.output, result.output
    assert not (tmp_path / "b").exists()
