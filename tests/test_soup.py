"""scripts/soup.py: the average of policies, each first re-expressed for one set of observation
statistics, computes what its ingredients compute."""

import csv
import dataclasses
import json
import pickle
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import load_script
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from cranebench.averaging import re_express


def _soup_module():
    return load_script("soup")


def _venv(mean, var):
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_obs=True, norm_reward=False)
    venv.obs_rms.mean, venv.obs_rms.var = np.asarray(mean, float), np.asarray(var, float)
    return venv


def _save(folder: Path, model: PPO, venv: VecNormalize, n_stack: int = 8) -> Path:
    folder.mkdir(parents=True)
    model.save(folder / "model.zip")
    venv.save(str(folder / "vecnormalize.pkl"))
    (folder / "config.json").write_text(json.dumps({"config": {"n_stack": n_stack}, "reproduce": f"train {folder.name}"}))
    return folder


def _act_and_value(folder: Path, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    model = PPO.load(folder / "model.zip", device="cpu")
    norm = pickle.loads((folder / "vecnormalize.pkl").read_bytes())
    x = torch.as_tensor(norm.normalize_obs(raw), dtype=torch.float32)
    with torch.no_grad():
        return (model.policy.get_distribution(x).distribution.mean.numpy(), model.policy.predict_values(x).numpy())


def test_a_soup_of_one_policy_under_two_normalizations_is_that_policy(tmp_path):
    soup = _soup_module()
    venv1 = _venv([0.3, -0.2, 1.0], [0.5, 2.0, 4.0])
    model = PPO("MlpPolicy", venv1, seed=0, device="cpu")
    a = _save(tmp_path / "a", model, venv1)
    # The same function of the raw observation, written for other statistics.
    venv2 = _venv([-0.1, 0.4, -2.0], [1.5, 0.3, 9.0])
    expressed = re_express(model.policy.state_dict(), venv1.obs_rms, venv2.obs_rms, venv1.epsilon)
    model.policy.load_state_dict({k: v.float() for k, v in expressed.items()})
    b = _save(tmp_path / "b", model, venv2)

    raw = np.random.default_rng(0).normal([0.0, 0.0, 0.0], [1.0, 1.0, 3.0], size=(64, 3))
    act_a, value_a = _act_and_value(a, raw)
    act_b, value_b = _act_and_value(b, raw)
    np.testing.assert_allclose(act_b, act_a, atol=1e-5)  # the re-expression is exact (no clip binds)
    meta = soup.soup(tmp_path / "s", [a, b])
    act_s, value_s = _act_and_value(tmp_path / "s", raw)
    np.testing.assert_allclose(act_s, act_a, atol=1e-5)
    np.testing.assert_allclose(value_s, value_a, atol=1e-4)
    assert [i["reproduce"] for i in meta["ingredients"]] == ["train a", "train b"]
    config = json.loads((tmp_path / "s" / "config.json").read_text())
    assert config["config"]["n_stack"] == 8 and config["reproduce"] == meta["command"]
    assert config["reproduce"].startswith("python scripts/soup.py ")


def test_a_soup_averages_the_weights_of_two_policies_with_one_normalization(tmp_path):
    soup = _soup_module()
    venv = _venv([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    m1, m2 = PPO("MlpPolicy", venv, seed=1, device="cpu"), PPO("MlpPolicy", venv, seed=2, device="cpu")
    a, b = _save(tmp_path / "a", m1, venv), _save(tmp_path / "b", m2, venv)
    soup.soup(tmp_path / "s", [a, b])
    mixed = PPO.load(tmp_path / "s" / "model.zip", device="cpu").policy.state_dict()
    for k in ("action_net.weight", "mlp_extractor.policy_net.0.weight", "value_net.bias", "log_std"):
        expected = (m1.policy.state_dict()[k] + m2.policy.state_dict()[k]) / 2
        torch.testing.assert_close(mixed[k], expected)
    assert not torch.equal(m1.policy.state_dict()["action_net.weight"], m2.policy.state_dict()["action_net.weight"])


def test_ingredients_that_cannot_be_averaged_are_refused_in_words(tmp_path):
    soup = _soup_module()
    venv = _venv([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    a = _save(tmp_path / "a", PPO("MlpPolicy", venv, seed=1, device="cpu"), venv)
    small = _save(tmp_path / "b", PPO("MlpPolicy", venv, seed=1, device="cpu", policy_kwargs={"net_arch": [8]}), venv)
    other_stack = _save(tmp_path / "c", PPO("MlpPolicy", venv, seed=2, device="cpu"), venv, n_stack=4)
    with pytest.raises(soup.SoupError, match="another network"):
        soup.soup(tmp_path / "s", [a, small])
    with pytest.raises(soup.SoupError, match="different numbers of frames"):
        soup.soup(tmp_path / "s", [a, other_stack])
    with pytest.raises(soup.SoupError, match="at least 2"):
        soup.soup(tmp_path / "s", [a])
    with pytest.raises(soup.SoupError, match="not a policy folder"):
        soup.soup(tmp_path / "s", [a, tmp_path / "missing"])
    assert not (tmp_path / "s").exists()


class _CraneShaped(gym.Env):
    """The crane's observation (8 frames of 30) and action shapes, nothing else."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (240,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(240, np.float32), {}

    def step(self, action):
        return np.zeros(240, np.float32), 0.0, True, False, {}


def _two_crane_shaped(tmp_path: Path, seed: int):
    """Two unrelated policies on the crane's observation shape under one normalization, and their
    plain soup in tmp_path / "plain"."""
    rng = np.random.default_rng(seed)
    venv = VecNormalize(DummyVecEnv([_CraneShaped]), norm_obs=True, norm_reward=False)
    venv.obs_rms.mean, venv.obs_rms.var = rng.normal(size=240), rng.uniform(0.5, 2.0, 240)
    a = _save(tmp_path / "a", PPO("MlpPolicy", venv, seed=1, device="cpu"), venv)
    b = _save(tmp_path / "b", PPO("MlpPolicy", venv, seed=2, device="cpu"), venv)
    _soup_module().soup(tmp_path / "plain", [a, b])
    return venv, a, b


def test_an_aimed_soup_is_the_soup_aimed_as_training_aims_a_start_network(tmp_path):
    from cranebench.training import aim_deeper

    soup = _soup_module()
    venv, a, b = _two_crane_shaped(tmp_path, 3)
    meta = soup.soup(tmp_path / "aimed", [a, b], aim_depth_m=0.08)
    plain = PPO.load(tmp_path / "plain" / "model.zip", device="cpu")
    aim_deeper(plain.policy, venv, 8, 0.08)
    aimed = PPO.load(tmp_path / "aimed" / "model.zip", device="cpu").policy.state_dict()
    for k, v in plain.policy.state_dict().items():
        torch.testing.assert_close(aimed[k], v)
    assert not torch.equal(aimed["mlp_extractor.policy_net.0.bias"],
                           PPO.load(tmp_path / "plain" / "model.zip", device="cpu").policy.state_dict()[
                               "mlp_extractor.policy_net.0.bias"])
    assert meta["aim_depth_m"] == 0.08 and meta["command"].endswith("--aim-depth 0.08")
    with pytest.raises(soup.SoupError, match=r"within \[-0.5, 0.5\], got 2.0"):
        soup.soup(tmp_path / "bad", [a, b], aim_depth_m=2.0)


def test_a_soup_aimed_in_yaw_is_the_soup_re_expressed_by_aim_yaw(tmp_path):
    import math

    from cranebench.training import aim_deeper, aim_yaw

    soup = _soup_module()
    venv, a, b = _two_crane_shaped(tmp_path, 4)
    meta = soup.soup(tmp_path / "aimed", [a, b], aim_depth_m=0.08, aim_yaw_deg=-4.0)
    plain = PPO.load(tmp_path / "plain" / "model.zip", device="cpu")
    aim_deeper(plain.policy, venv, 8, 0.08)
    aim_yaw(plain.policy, venv, 8, math.radians(-4.0))
    aimed = PPO.load(tmp_path / "aimed" / "model.zip", device="cpu").policy.state_dict()
    for k, v in plain.policy.state_dict().items():
        torch.testing.assert_close(aimed[k], v)
    assert meta["aim_yaw_deg"] == -4.0 and meta["command"].endswith("--aim-depth 0.08 --aim-yaw -4")
    with pytest.raises(soup.SoupError, match=r"within \[-45, 45\], got 90.0"):
        soup.soup(tmp_path / "bad", [a, b], aim_yaw_deg=90.0)
    # One policy aimed is the policy re-expressed; one policy without an aim is no soup.
    alone = soup.soup(tmp_path / "one", [a], aim_yaw_deg=-4.0)
    single = PPO.load(a / "model.zip", device="cpu")
    aim_yaw(single.policy, venv, 8, math.radians(-4.0))
    for k, v in PPO.load(tmp_path / "one" / "model.zip", device="cpu").policy.state_dict().items():
        torch.testing.assert_close(v, single.policy.state_dict()[k])
    assert alone["selected"] == f"the weights of {a}, then aimed at the log turned -4 deg"
    with pytest.raises(soup.SoupError, match="at least 2 ingredients .or 1 to aim"):
        soup.soup(tmp_path / "bad", [a])


def _tiny_stages(monkeypatch):
    """The soup stage in miniature: two fine-tunes, three ingredients, the recipe's own settings but
    a checkpoint (and a one-episode evaluation that keeps `best/`) every 128 steps."""
    import cranebench.soup as soup

    monkeypatch.setattr(soup, "STAGES", (soup.Stage("tune", 256, None),
                                         soup.Stage("full", 128, "tune/best", soup._FULL)))
    monkeypatch.setattr(soup, "INGREDIENTS", ("tune/best", "tune", "full"))
    monkeypatch.setattr(soup, "COMMON", tuple((k, {"eval_episodes": 1, "checkpoint_every": 128}.get(k, v))
                                              for k, v in soup.COMMON))


def test_the_soup_stage_branches_at_soup_from_and_averages_fine_tunes_of_that_checkpoint(tmp_path, monkeypatch):
    from test_training import TINY

    from cranebench.policies import resolve
    from cranebench.soup import average
    from cranebench.training import RunFinished, TrainConfig, train

    _tiny_stages(monkeypatch)
    # 64 x 2 per rollout: the branch at 192 is mid-rollout; the stages train 256 + 128 after it.
    config = TrainConfig(name="s", steps=640, soup_from=192, soup_settle=0, **TINY)
    assert config.souped and config.soup_steps == 384
    run = train(config, policies_dir=tmp_path)
    assert json.loads((run / "checkpoint.json").read_text())["steps"] == 192
    with open(run / "sb3_log.csv") as f:
        rates = [float(r["train/learning_rate"]) for r in csv.DictReader(f) if r.get("train/learning_rate")]
    assert rates[-1] == pytest.approx(3e-4 * (1 - 128 / 640))  # decaying over the 640 steps, not to 0 at 192
    # To the branch, the run is the run without a soup stage: the same update on the same rollout.
    plain = train(dataclasses.replace(config, name="plain", soup_from=0), policies_dir=tmp_path)
    with open(plain / "sb3_log.csv") as f, open(run / "sb3_log.csv") as g:
        first, ours = next(csv.DictReader(f)), next(csv.DictReader(g))
    update = [k for k in first if k.startswith("train/")]  # losses, KL, clip fraction, std, learning rate
    assert len(update) >= 8 and {k: first[k] for k in update} == {k: ours[k] for k in update}
    stages = run / "soup-stages"
    tune, full = (json.loads((stages / n / "config.json").read_text())["config"] for n in ("tune", "full"))
    # Each stage starts from its parent's weights and statistics: the run's at the branch, or a stage's.
    started = {n: json.loads((stages / n / "demonstrations.json").read_text())["policy_sha256"] for n in ("tune", "full")}
    assert started == {"tune": resolve(str(run)).sha256, "full": resolve(str(stages / "tune" / "best")).sha256}
    assert (tune["gamma"], tune["learning_rate"], tune["start_lesson"], tune["init"], tune["seed"], tune["soup_from"]) \
        == (0.999, 1e-4, 41, "weights", 0, 0)
    assert (tune["lesson_mix"], full["lesson_mix"], full["train_time_limit_s"]) == (0.3, 0.0, 0.0)
    meta = json.loads((run / "metadata.json").read_text())
    assert meta["finished"] and meta["run_steps"] == 192 and meta["steps"] == 192 + 256 + 128
    soup_meta = json.loads((run / "soup" / "metadata.json").read_text())
    assert [i["path"] for i in soup_meta["ingredients"]] == [str(stages / n) for n in ("tune/best", "tune", "full")]
    assert soup_meta["aim_depth_m"] == 0.08
    # The soup is the aimed average of its ingredients, nothing else.
    average(tmp_path / "again", [stages / n for n in ("tune/best", "tune", "full")], aim_depth_m=0.08)
    ours, again = (PPO.load(p / "model.zip").policy.state_dict() for p in (run / "soup", tmp_path / "again"))
    for key in ours:
        torch.testing.assert_close(ours[key], again[key], rtol=0, atol=0)
    with pytest.raises(RunFinished, match="its soup stage made"):
        train(config, policies_dir=tmp_path, resume=True)

    # A run stopped in its soup stage resumes there: finished stages kept, the rest trained as before.
    tune_model = (stages / "tune" / "model.zip").read_bytes()
    shutil.rmtree(stages / "full")
    shutil.rmtree(run / "soup")
    (run / "metadata.json").write_text(json.dumps({k: v for k, v in meta.items() if k not in ("soup", "run_steps", "run_wall_time_s")}
                                                  | {"steps": 192, "finished": False}))
    with pytest.raises(ValueError, match="cannot change soup_from"):  # its stages started from the old branch
        train(dataclasses.replace(config, soup_from=128), policies_dir=tmp_path, resume=True)
    train(config, policies_dir=tmp_path, resume=True)
    assert (stages / "tune" / "model.zip").read_bytes() == tune_model
    resumed = PPO.load(run / "soup" / "model.zip").policy.state_dict()
    for key in ours:
        torch.testing.assert_close(resumed[key], ours[key], rtol=0, atol=0)
    assert json.loads((run / "metadata.json").read_text())["steps"] == 576

    # Shipped, the run is its soup, with the stages' logs beside the run's own.
    meta = load_script("ship_policy").ship("s", tmp_path, tmp_path / "policies", shipped="TS")
    shipped = tmp_path / "policies" / "TS"
    assert (shipped / "model.zip").read_bytes() == (run / "soup" / "model.zip").read_bytes()
    assert (meta["checkpoint"], meta["steps"], meta["run_steps"]) == ("soup", 576, 192)
    assert [i["path"] for i in meta["ingredients"]] == [i["path"] for i in soup_meta["ingredients"]]
    assert sorted(p.name for p in (shipped / "soup-stages").iterdir()) == ["full", "tune"]
    assert (shipped / "soup-stages" / "tune" / "eval_log.csv").exists() and (shipped / "train_log.csv").exists()
    assert resolve(str(shipped)).n_stack == 8
    from cranebench.report import training_origins

    [origin] = training_origins(tmp_path / "policies", ["TS"])
    assert "the soup stage's average of 3 fine-tunes of the run's weights at 192 steps, aimed 8 cm deeper; " \
        "576 PPO steps in all" in origin


def test_the_branch_waits_past_soup_from_for_steps_on_the_last_lesson():
    from cranebench.training import TrainConfig

    config = TrainConfig(steps=17_500_000, soup_from=10_000_000, soup_settle=1_000_000)
    assert not config.branch_due(9_999_999, 0)  # before soup_from, whatever the lesson
    assert config.branch_due(10_000_000, 5_600_000)  # on the full task since 5.6M: at soup_from
    assert not config.branch_due(10_000_000, None) and not config.branch_due(10_900_000, 10_200_000)
    assert config.branch_due(11_200_000, 10_200_000)  # reached at 10.2M: 1M steps on it
    assert config.branch_due(17_500_000, None)  # never reached: at the run's end
    assert dataclasses.replace(config, soup_settle=0).branch_due(10_000_000, None)
    assert not dataclasses.replace(config, soup_from=0).branch_due(12_000_000, 0)  # no stage: to steps


def test_a_curriculum_that_reaches_its_last_lesson_records_the_step():
    from cranebench.callbacks import CurriculumCallback, RunProgress

    class Envs:
        def env_method(self, name, lesson):
            self.lesson = lesson

    class Model:
        envs = Envs()

        def get_env(self):
            return self.envs

    state = {"steps": 0, "episodes": 0, "lesson": 39, "n_lessons": 42, "plane_heights": [0.0] * 42, "wall_time_s": 0.0}
    progress = RunProgress(state)
    callback = CurriculumCallback(progress, advance_success=0.5, window=2)
    callback.model = Model()
    reached = []
    for step, lesson in ((100, 39), (200, 39), (300, 40), (400, 40), (500, 41), (600, 41)):
        callback.num_timesteps = step
        callback.locals = {"dones": [True], "infos": [{"lesson": lesson, "success": True}]}
        callback._on_step()
        reached.append(progress.last_lesson_step)
    assert reached == [None, None, None, 400, 400, 400]  # lesson 40 at 200, the last (41) at 400
    assert progress.lesson == 41 and callback.training_env.lesson == 41
    assert progress.state()["last_lesson_step"] == 400 and RunProgress(progress.state()).last_lesson_step == 400


def test_a_run_branches_once_it_has_trained_soup_settle_steps_on_the_last_lesson(tmp_path, monkeypatch):
    from test_training import TINY

    import cranebench.training as training
    from cranebench.training import TrainConfig, train

    _tiny_stages(monkeypatch)
    monkeypatch.setattr(training, "_soup_stage", lambda config, run_dir: run_dir)  # the run's own part only
    # On the last lesson from step 0 and branching at soup_from (64, mid-rollout: 64 x 2 per rollout).
    config = TrainConfig(name="w", steps=640, soup_from=64, soup_settle=0, start_lesson=41, **TINY)
    run = train(config, policies_dir=tmp_path)
    state = json.loads((run / "checkpoint.json").read_text())
    assert (state["steps"], state["last_lesson_step"]) == (64, 0)
    # A resume before soup_from's step acts may make the branch wait: for 192 steps on the last lesson,
    # for a checkpoint that lacks the step of reaching it, from its first row there in train_log.csv
    # (none: from the checkpoint's step, 64).
    (run / "checkpoint.json").write_text(json.dumps({k: v for k, v in state.items() if k != "last_lesson_step"}))
    train(dataclasses.replace(config, soup_settle=192), policies_dir=tmp_path, resume=True)
    state = json.loads((run / "checkpoint.json").read_text())
    assert (state["steps"], state["last_lesson_step"], state["lesson"]) == (64 + 192, 64, 41)
    assert json.loads((run / "config.json").read_text())["config"]["soup_settle"] == 192
    with pytest.raises(ValueError, match="cannot change soup_settle"):  # past the branch: it has acted
        train(dataclasses.replace(config, soup_settle=320), policies_dir=tmp_path, resume=True)


def test_a_run_that_never_settles_on_the_last_lesson_branches_at_its_end_and_resumes_into_its_stage(tmp_path,
                                                                                                   monkeypatch):
    from test_training import TINY

    import cranebench.training as training
    from cranebench.training import TrainConfig, train

    _tiny_stages(monkeypatch)
    stages = []

    def stage(config, run_dir):
        stages.append(json.loads((run_dir / "checkpoint.json").read_text())["steps"])
        if len(stages) == 1:
            raise KeyboardInterrupt  # stopped in its stage
        return run_dir

    monkeypatch.setattr(training, "_soup_stage", stage)
    config = TrainConfig(name="n", steps=640, soup_from=64, soup_settle=100_000, **TINY)  # from lesson 0
    with pytest.raises(KeyboardInterrupt):
        train(config, policies_dir=tmp_path)
    train(config, policies_dir=tmp_path, resume=True)  # not "nothing to do": the stage is
    assert stages == [640, 640]


def test_a_budget_too_small_for_the_soup_stage_is_one_line(tmp_path):
    from typer.testing import CliRunner

    from cranebench.cli import app
    from cranebench.training import TrainConfig

    assert not TrainConfig(steps=10_000_000).souped  # a run that ends at or before the branch never makes one
    result = CliRunner().invoke(app, ["train", "--name", "x", "--steps", "12000000", "--policies-dir", str(tmp_path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "leave no room for the soup stage after soup_from 10,000,000: it trains 7,045,120 steps" in result.output
    # A stage's settings that cannot hold are refused before the run, not after its 10M steps.
    result = CliRunner().invoke(app, ["train", "--name", "x", "--randomize", "orientation-noise:yaw_deg=0:5",
                                      "--policies-dir", str(tmp_path)])
    assert result.exit_code == 2 and "the soup stage's full-quiet-yaw fine-tune" in result.output
    assert list(tmp_path.iterdir()) == []
