import csv
import dataclasses
import json
import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

from cranebench.cli import app
from cranebench.env import CraneGraspEnv
from cranebench.policies import BatchActor, resolve
from cranebench.training import RunFinished, TrainConfig, make_vec_env, train

runner = CliRunner()

TINY = dict(n_envs=2, n_steps=64, batch_size=64, n_epochs=1, vec_env="dummy", net_arch=(32, 32), eval_episodes=0,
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
    assert recorded["reproduce"] == f"cranebench train --name r --seed 0 --steps 512 --envs 2 --set n_steps=64 " \
        f"--set batch_size=64 --set n_epochs=1 --set net_arch=32,32 --set eval_episodes=0 --set checkpoint_every=128 " \
        f"--vec-env dummy " \
        f"--policies-dir {tmp_path}"
    assert recorded["command"] == cmd1 and recorded["commands"] == [cmd1, cmd2]  # the history is kept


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

    from cranebench.demonstrations import collect

    config = TrainConfig(name="di", steps=256, init="scripted", demo_episodes=8, bc_epochs=40,
                         start_lesson=41, value_warmup_rollouts=2, **{**TINY, "net_arch": (64, 64), "eval_episodes": 1})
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


def test_training_under_domain_randomization(tmp_path):
    """`--randomize` reaches every training env, over the `--perturb` base, and is saved with the run."""
    cmd = (f"train --name r --steps 128 --perturb mass --randomize position-noise:radius_m=0:0.16 "
           f"--randomize slope.grade=0:0.2 --policies-dir {tmp_path}")
    result = runner.invoke(app, [*cmd.split(), "--envs", "2", "--set", "n_steps=64", "--set", "batch_size=64",
                                 "--set", "n_epochs=1", "--set", "net_arch=32,32", "--set", "checkpoint_every=128"])
    assert result.exit_code == 0, result.output
    recorded = json.loads((tmp_path / "r" / "config.json").read_text())
    assert recorded["randomized"] == ["position-noise.radius_m=0:0.16", "slope.grade=0:0.2"]
    from cranebench.training import saved_config

    config = saved_config(tmp_path / "r")
    venv = make_vec_env(config, lesson=0)
    venv.reset()
    kinds = venv.get_attr("perturbations")
    assert [[p.kind for p in ps] for ps in kinds] == [["mass", "position-noise", "slope"]] * 2
    grades = [ps[2].grade for ps in kinds]
    assert all(0 <= g <= 0.2 for g in grades) and grades[0] != grades[1]  # each env draws its own
    venv.close()


def test_a_training_time_limit_truncates_episodes_and_logs_them_as_timeouts():
    import numpy as np

    from cranebench.callbacks import EpisodeStatsCallback, RunProgress
    from cranebench.training import TrainConfig, make_vec_env

    venv = make_vec_env(TrainConfig(n_envs=1, train_time_limit_s=2.0), 0)
    venv.reset()
    progress = RunProgress({"steps": 0, "episodes": 0, "lesson": 0, "n_lessons": 42, "plane_heights": [0.0] * 42,
                            "wall_time_s": 0.0})
    stats = EpisodeStatsCallback(progress)
    for n in range(1, 60):
        _, _, dones, infos = venv.step(np.zeros((1, 6)))
        if dones[0]:
            break
    assert n == 50 and infos[0]["TimeLimit.truncated"]  # 2 s of 40 ms decisions, truncated, not terminated
    stats.locals = {"dones": dones, "infos": infos}
    stats._on_step()
    assert progress.rate_of("timeout") == 1.0


def test_policy_init_clones_a_trained_policy(tmp_path, capsys):
    """`init=policy`: the demonstrations are a trained policy's mean actions, exactly as `cranebench
    eval` acts with it, and the run records which policy (name and hash) demonstrated."""
    from cranebench.demonstrations import collect
    from cranebench.episodes import SlotActor

    expert = SlotActor(BatchActor(resolve("A-seed1")))
    demos = collect(TrainConfig().env_kwargs(), 41, 1, seed=3, expert=expert)  # episode 0: no DART noise
    assert demos.successes == 1 and len(demos.obs) > 50
    eval_actor = BatchActor(resolve("A-seed1"))
    eval_actor.reset(0, 0)
    expected = np.stack([eval_actor.act([0], o[None])[0] for o in demos.obs])
    np.testing.assert_array_equal(demos.actions, expected.astype(np.float32))

    config = TrainConfig(name="pi", steps=128, init="policy", demo_policy="A-seed1", demo_episodes=2, bc_epochs=5,
                         start_lesson=41, **{**TINY, "net_arch": (64, 64)})
    run = train(config, policies_dir=tmp_path)
    demo = json.loads((run / "demonstrations.json").read_text())
    assert demo["policy"] == "A-seed1" and demo["policy_sha256"] == resolve("A-seed1").sha256
    assert "profile" not in demo and demo["episodes"] == 2


def test_policy_init_needs_a_trained_policy():
    with pytest.raises(ValueError, match="init=policy needs the demonstrating policy"):
        TrainConfig(init="policy").validate()
    with pytest.raises(ValueError, match="demo_policy: unknown policy 'nope'; valid: scripted"):
        TrainConfig(init="policy", demo_policy="nope").validate()
    with pytest.raises(ValueError, match="demo_policy must be a trained policy, got 'scripted'"):
        TrainConfig(init="policy", demo_policy="scripted").validate()
    result = runner.invoke(app, ["train", "--name", "x", "--set", "init=policy"])
    assert result.exit_code == 2 and "init=policy needs the demonstrating policy" in result.output


def test_weights_init_starts_from_the_trained_policys_network_and_normalization(tmp_path):
    """`init=weights`: the run's actor and log std are the demonstrator's own (held here by the value
    warm-up), its observation statistics continue the demonstrator's, and its critic trains."""
    import torch
    from stable_baselines3 import PPO

    from cranebench.policies import _load_sb3_policy

    ref = resolve("T-seed2")
    # Two rollouts, both of the warm-up (the learning rate decays to 0 at the last update).
    config = TrainConfig(name="w", steps=256, init="weights", demo_policy="T-seed2", value_warmup_rollouts=2,
                         start_lesson=41, **{**TINY, "net_arch": (256, 256, 256)})
    run = train(config, policies_dir=tmp_path)
    source, trained = _load_sb3_policy(ref.model_path).state_dict(), PPO.load(run / "model.zip").policy.state_dict()
    actor = [k for k in source if k.startswith(("mlp_extractor.policy_net", "action_net")) or k == "log_std"]
    assert len(actor) == 9  # three hidden layers, the action head, the log std
    for key in actor:
        torch.testing.assert_close(trained[key], source[key], rtol=0, atol=0)
    assert not torch.equal(trained["value_net.weight"], source["value_net.weight"])
    with open(ref.norm_path, "rb") as f:
        before = pickle.load(f).obs_rms
    with open(run / "vecnormalize.pkl", "rb") as f:
        after = pickle.load(f).obs_rms
    assert after.count == pytest.approx(before.count + 256)
    assert np.abs(after.mean - before.mean).max() < 0.05 * np.sqrt(before.var).max()
    demo = json.loads((run / "demonstrations.json").read_text())
    assert demo["init"] == "weights" and demo["policy_sha256"] == ref.sha256 and demo["samples"] == 0


def test_weights_init_can_restart_the_exploration_noise(tmp_path):
    import torch
    from stable_baselines3 import PPO

    config = TrainConfig(name="w", steps=128, init="weights", demo_policy="A-seed1", reset_log_std=True,
                         log_std_init=-2.3, value_warmup_rollouts=1, start_lesson=41,
                         **{**TINY, "net_arch": (256, 256, 256)})
    log_std = PPO.load(train(config, policies_dir=tmp_path) / "model.zip").policy.log_std
    torch.testing.assert_close(log_std, torch.full((6,), -2.3), rtol=0, atol=0)  # A-seed1's own: -1.6
    with pytest.raises(ValueError, match="reset_log_std resets the log std of init=weights, got init=scripted"):
        TrainConfig(init="scripted", reset_log_std=True).validate()


def _policy_and_norm(name: str):
    """A shipped policy's network and its observation normalizer."""
    from cranebench.policies import _load_sb3_policy

    ref = resolve(name)
    with open(ref.norm_path, "rb") as f:
        return _load_sb3_policy(ref.model_path), pickle.load(f)


def _assert_acts_as_on(aimed, policy, norm, obs, seen, atol: float) -> None:
    """`aimed` on the raw observations `obs` gives the action means and values that `policy` gives on
    `seen` (both normalized by `norm`'s `normalize_obs`), and `seen` moves `policy`'s actions, so the
    check can fail."""
    import torch

    def normalized(o):
        return torch.as_tensor(norm.normalize_obs(o), dtype=torch.float32)

    with torch.no_grad():
        want = policy.get_distribution(normalized(seen)).distribution.mean
        got = aimed.get_distribution(normalized(obs)).distribution.mean
        before = policy.get_distribution(normalized(obs)).distribution.mean
        torch.testing.assert_close(got, want, rtol=0, atol=atol)
        torch.testing.assert_close(aimed.predict_values(normalized(obs)), policy.predict_values(normalized(seen)),
                                   rtol=0, atol=10 * atol)
    assert (before - want).abs().max() > 0.01


def test_yaw_turn_is_what_orientation_noise_does_to_the_observation():
    """`yaw_turn(a)` applied to a nominal observation gives the observation of the same state under
    `orientation-noise` with offset a (log quaternion and derived yaw features of all 8 frames)."""
    import math

    from cranebench.perturbations import OrientationNoise
    from cranebench.training import yaw_turn

    nominal, turned = CraneGraspEnv(), CraneGraspEnv(perturbations=[OrientationNoise(yaw_deg=7.0)])
    o0, _ = nominal.reset(seed=5)
    o1, _ = turned.reset(seed=5)
    offset = turned.perturbation_values["yaw_offset_deg"]
    assert abs(offset) == 7.0 and np.abs(o1 - o0).max() > 0.1
    np.testing.assert_allclose(yaw_turn(math.radians(offset), 8) @ o0.astype(float), o1, rtol=0, atol=1e-6)


def test_aim_yaw_makes_a_network_act_as_on_a_log_seen_turned():
    """`aim_yaw`: the re-expressed actor and critic give, on an observation, what the original give on
    the same observation with the log seen turned 6 deg; the turn moves the actions."""
    import copy
    import math

    from cranebench.training import aim_yaw, yaw_turn

    policy, norm = _policy_and_norm("T-seed1")
    env = CraneGraspEnv()
    obs = np.array([env.reset(seed=s)[0] for s in range(16)], float)
    turned = obs @ yaw_turn(math.radians(6.0), 8).T

    aimed = copy.deepcopy(policy)
    aim_yaw(aimed, norm, 8, math.radians(6.0))
    _assert_acts_as_on(aimed, policy, norm, obs, turned, atol=1e-4)


def test_aim_depth_makes_the_start_network_act_as_on_a_log_seen_that_much_lower():
    """`aim_depth_m`: the shifted actor and critic give, on an observation, what the demonstrator's
    give on the same observation with the log 6 cm lower (raw height down, tip height above it up,
    in all 8 frames); the shift moves the actions, so the check can fail."""
    import copy

    from cranebench.observation import COLUMN_NAMES, FRAME_SIZE
    from cranebench.training import aim_deeper

    policy, norm = _policy_and_norm("AR-seed2")
    rms = norm.obs_rms
    obs = rms.mean + np.sqrt(rms.var) * np.random.default_rng(0).standard_normal((64, rms.mean.size))
    lower = obs.copy()
    for k in range(8):
        lower[:, k * FRAME_SIZE + COLUMN_NAMES.index("log_z")] -= 0.06
        lower[:, k * FRAME_SIZE + COLUMN_NAMES.index("tip_dz")] += 0.06

    deeper = copy.deepcopy(policy)
    aim_deeper(deeper, norm, 8, 0.06)
    _assert_acts_as_on(deeper, policy, norm, obs, lower, atol=1e-5)
    with pytest.raises(ValueError, match="aim_depth_m shifts the start network of init=weights, got init=scripted"):
        TrainConfig(init="scripted", aim_depth_m=0.06).validate()
    with pytest.raises(ValueError, match=r"aim_depth_m must be a depth in metres within \[-0.5, 0.5\], got 2.0"):
        TrainConfig(init="weights", demo_policy="AR-seed2", aim_depth_m=2.0).validate()


def test_weights_init_refuses_a_network_that_does_not_fit():
    with pytest.raises(ValueError, match=r"init=weights: 'T-seed2' has observations \(240,\), net_arch \[256, 256, 256\]"):
        TrainConfig(init="weights", demo_policy="T-seed2", net_arch=(32, 32)).validate()
    result = runner.invoke(app, ["train", "--name", "x", "--set", "init=weights", "--set", "demo_policy=T-seed2",
                                 "--set", "n_stack=4"])
    assert result.exit_code == 2 and "set n_stack, net_arch and use_sde to match" in result.output
    assert "Traceback" not in result.output


def test_every_shipped_policy_and_committed_run_reproduces_from_its_config_json(monkeypatch):
    """`reproduce` in a run's config.json is the `cranebench train` command that trains exactly its
    settings and step count with today's defaults (a default that changes changes the command)."""
    import shlex
    from pathlib import Path

    import cranebench.training as training
    from cranebench.policies import PACKAGE_POLICIES_DIR
    from cranebench.training import reproduce_command, saved_config

    seen = []
    monkeypatch.setattr(training, "train", lambda config, **kw: seen.append(config) or Path("run"))
    checkpoints = PACKAGE_POLICIES_DIR.parent / "checkpoints"
    folders = sorted(PACKAGE_POLICIES_DIR.glob("*/config.json")) + sorted(checkpoints.glob("T-seed*/config.json"))
    assert len(folders) >= 11
    for path in folders:
        recorded = json.loads(path.read_text())
        result = runner.invoke(app, shlex.split(recorded["reproduce"])[1:])
        assert result.exit_code == 0, (path, result.output)
        # The vec env's kind and slices are how fast, not what: every kind steps the same trajectories
        # (tests/test_vec_env.py), so a run made on the "shared" default reproduces on "inline".
        assert seen[-1] == dataclasses.replace(saved_config(path.parent), tensorboard="", vec_env=seen[-1].vec_env,
                                               workers=seen[-1].workers), path
    # The defaults are the from-scratch recipe: a run of them needs no setting but its name and seed.
    assert reproduce_command(TrainConfig(name="T", seed=2)) == (
        "cranebench train --name T --seed 2 --steps 17500000 --policies-dir checkpoints")
    assert runner.invoke(app, ["train", "--name", "T", "--seed", "2"]).exit_code == 0
    assert seen[-1] == TrainConfig(name="T", seed=2)


def test_the_update_runs_on_update_threads_and_the_rollout_on_one(tmp_path, monkeypatch):
    import torch
    from stable_baselines3 import PPO

    seen = {"update": set(), "rollout": set()}
    update, step = PPO.train, CraneGraspEnv.step

    def timed_update(self):
        seen["update"].add(torch.get_num_threads())
        return update(self)

    def timed_step(self, action):
        seen["rollout"].add(torch.get_num_threads())
        return step(self, action)

    monkeypatch.setattr(PPO, "train", timed_update)
    monkeypatch.setattr(CraneGraspEnv, "step", timed_step)
    train(TrainConfig(name="threads", steps=256, update_threads=2, **TINY), policies_dir=tmp_path)
    assert seen == {"update": {2}, "rollout": {1}}
    assert torch.get_num_threads() == 1  # and back to 1 when training ends


def test_the_lean_rollout_forward_is_sb3s_forward_bit_for_bit():
    """PPO's rollout draws the same actions, values and log probabilities through
    `lean_rollout_forward` as through SB3's `ActorCriticPolicy.forward`, from the same seed."""
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    from cranebench.training import lean_rollout_forward

    env = CraneGraspEnv()
    torch.manual_seed(3)
    policy = ActorCriticPolicy(env.observation_space, env.action_space, lambda _: 1e-4,
                               net_arch=[64, 64], activation_fn=torch.nn.ReLU, log_std_init=-0.7)
    obs = torch.as_tensor(np.random.default_rng(0).standard_normal((16, env.observation_space.shape[0]), np.float32))
    outputs = {}
    for lean in (False, True):
        if lean:
            assert lean_rollout_forward(policy)
        torch.manual_seed(11)
        with torch.no_grad():
            outputs[lean] = [policy(obs), policy(obs[:5]), policy(obs, deterministic=True)]
    for sb3, ours in zip(outputs[False], outputs[True]):
        for a, b in zip(sb3, ours):
            assert a.shape == b.shape and torch.equal(a, b)
    assert not torch.equal(outputs[True][0][0], outputs[True][2][0])  # sampled, not the mean
    # Anything but a plain Gaussian policy keeps SB3's own forward.
    sde = ActorCriticPolicy(env.observation_space, env.action_space, lambda _: 1e-4, net_arch=[8], use_sde=True)
    assert not lean_rollout_forward(sde) and "forward" not in vars(sde)


def test_a_second_signal_while_the_last_checkpoint_is_written_does_not_lose_it(tmp_path, monkeypatch):
    """A SIGTERM stops a run with a checkpoint; a Ctrl-C (or a scheduler's second SIGTERM) that
    arrives while that checkpoint is being written waits for it instead of leaving the run with none."""
    import signal

    import cranebench.training as training

    calls = {"steps": 0}
    real_step, real_save = CraneGraspEnv.step, training.save_checkpoint

    def step(self, action):
        calls["steps"] += 1
        if calls["steps"] == 300:  # mid-run, before any periodic checkpoint
            signal.raise_signal(signal.SIGTERM)
        return real_step(self, action)

    def save(model, run_dir, state):
        signal.raise_signal(signal.SIGINT)  # the second signal, during the last checkpoint's write
        real_save(model, run_dir, state)

    monkeypatch.setattr(CraneGraspEnv, "step", step)
    monkeypatch.setattr(training, "save_checkpoint", save)
    config = TrainConfig(name="held", steps=2048, **{**TINY, "checkpoint_every": 100_000})
    with pytest.raises(KeyboardInterrupt):
        train(config, policies_dir=tmp_path)
    run = tmp_path / "held"
    state = json.loads((run / "checkpoint.json").read_text())
    assert 128 <= state["steps"] < 2048  # the rollouts trained before the SIGTERM
    assert (run / "model.zip").is_file() and not (run / "model.zip.tmp").exists()
    assert not json.loads((run / "metadata.json").read_text())["finished"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers are the caller's again
    monkeypatch.undo()
    train(config, policies_dir=tmp_path, resume=True)  # and the run resumes from it to its end
    assert json.loads((run / "checkpoint.json").read_text())["steps"] >= 2048
