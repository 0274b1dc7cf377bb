"""The perturbation kinds beyond the paper's: each checked by its physics or its signal."""

import mujoco
import numpy as np
import pytest

from cranebench.env import FRAME_SIZE, OBS_ACT_FORCE, CraneGraspEnv
from cranebench.perturbations import PerturbationError, parse_spec


def _actions(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, 6) for _ in range(n)]


def _ctrls(env, actions, seed=5):
    env.reset(seed=seed)
    out = []
    for a in actions:
        env.step(a)
        out.append(env.data.ctrl.copy())
    return out


def test_action_delay_shifts_the_executed_commands():
    """A delay of k decisions runs exactly the nominal episode with the actions shifted by k."""
    actions = _actions(12)
    delayed = _ctrls(CraneGraspEnv(perturbations=parse_spec("action-delay:decisions=2")), actions)
    nominal = _ctrls(CraneGraspEnv(), [np.zeros(6)] * 2 + actions[:-2])
    np.testing.assert_array_equal(delayed, nominal)
    assert np.all(delayed[1] == 0.0) and np.any(delayed[2] != 0.0)


def test_observation_latency_delivers_old_frames():
    actions = _actions(10)
    late, now = CraneGraspEnv(perturbations=parse_spec("observation-latency:decisions=3")), CraneGraspEnv()
    late_obs, now_obs = [late.reset(seed=2)[0]], [now.reset(seed=2)[0]]
    for a in actions:
        late_obs.append(late.step(a)[0])
        now_obs.append(now.step(a)[0])
    for t in range(3, len(actions) + 1):  # the newest frame is the one of three decisions before
        np.testing.assert_array_equal(late_obs[t][-FRAME_SIZE:], now_obs[t - 3][-FRAME_SIZE:])
    assert not np.array_equal(late_obs[-1][-FRAME_SIZE:], now_obs[-1][-FRAME_SIZE:])


def test_action_noise_has_its_standard_deviation():
    (p,) = parse_spec("action-noise:std=0.1")
    rng = np.random.default_rng(0)
    action = np.zeros(6)
    noise = np.array([p.act(None, action, rng) for _ in range(4000)])
    assert noise.std() == pytest.approx(0.1, rel=0.03)  # 24,000 draws: 3% is about 7 sigma
    assert np.all(np.abs(p.act(None, np.ones(6), rng)) <= 1.0)


def test_observation_dropout_repeats_a_fraction_of_frames():
    env = CraneGraspEnv(perturbations=parse_spec("observation-dropout:probability=0.3"))
    obs, _ = env.reset(seed=1)
    repeats, n = 0, 300
    for _ in range(n):
        new, *_ = env.step(np.array([0.5, 0, 0, 0, 0, 0]))  # slewing: every fresh frame differs
        repeats += np.array_equal(new[-FRAME_SIZE:], obs[-FRAME_SIZE:])
        obs = new
    assert abs(repeats / n - 0.3) < 0.08  # binomial(300, 0.3): sd 0.026


def test_actuator_weakness_caps_force_and_speed(monkeypatch):
    env = CraneGraspEnv(perturbations=parse_spec("actuator-weakness:actuators=q1+q2,force_scale=0.5,speed_scale=0.6"))
    nominal = CraneGraspEnv()
    np.testing.assert_array_equal(env.speed_limit, nominal.speed_limit)  # the command interface
    seen_v, seen_f = [], []
    monkeypatch.setattr(env.physics, "native", False)  # watch every substep (the C loop's are the same, tests/test_substeps.py)
    step = mujoco.mj_step

    def recording(m, d):
        seen_v.append(np.abs(d.qvel[env.physics.act_dofs]) / nominal.speed_limit)
        step(m, d)
        seen_f.append(np.abs(d.actuator_force) / nominal.force_limit)
    monkeypatch.setattr(mujoco, "mj_step", recording)
    obs, _ = env.reset(seed=0)
    for k in range(150):  # full speed on q1 and q2, in turn each way
        obs, _, term, trunc, _ = env.step(np.array([1.0, 1.0, 0, 0, 0, 0]) * (1 if k < 75 else -1))
        if term or trunc:
            break
    v, f = np.max(seen_v, axis=0), np.max(seen_f, axis=0)
    assert v[0] == pytest.approx(0.6, abs=1e-6) and v[1] <= 0.6 + 1e-9
    assert f[0] <= 0.5 + 1e-9 and f[1] <= 0.5 + 1e-9
    # The observed force fraction is relative to the nominal limit: a weak motor shows at most half.
    assert np.abs(obs.reshape(-1, FRAME_SIZE)[:, OBS_ACT_FORCE][:, :2]).max() <= 0.5 + 1e-6


def test_heavier_log_presses_on_the_ground_with_its_weight():
    for scale in (1.0, 2.0):
        env = CraneGraspEnv(perturbations=parse_spec(f"log:mass_scale={scale}"))
        env.reset(seed=0)
        m, d = env.model, env.data
        force, f = 0.0, np.zeros(6)
        for i in range(d.ncon):
            if m.geom("log").id in d.contact.geom[i] and m.geom("ground").id in d.contact.geom[i]:
                mujoco.mj_contactForce(m, d, i, f)
                force += f[0]
        assert m.body("log").mass[0] == pytest.approx(50.0 * scale)
        assert force == pytest.approx(50.0 * scale * 9.81, rel=0.02)


def test_log_length_reaches_the_task():
    env = CraneGraspEnv(perturbations=parse_spec("log:length_m=4.0"))
    assert env.log_length_m == pytest.approx(4.0) and env.model.geom("log").size[1] == pytest.approx(2.0)


def _slide_m(perturb, grade=0.5):
    """How far a log lying along the downhill direction slides in 1 s on a grade of `grade`."""
    env = CraneGraspEnv(perturbations=parse_spec(f"slope:grade={grade}") + perturb)
    env.reset(seed=0)
    m, d = env.model, env.data
    adr = m.joint("log").qposadr[0]
    d.qpos[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)  # axis along x, the downhill direction: no rolling
    mujoco.mj_forward(m, d)
    x0 = d.qpos[adr]
    for _ in range(int(1.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    return abs(d.qpos[adr] - x0)


def test_friction_against_the_ground_holds_or_releases_the_log():
    """On a grade of 0.5 (tan of the slope angle) a log stays with friction above 0.5 and slides below."""
    assert _slide_m(()) < 0.01  # the model's 0.8
    assert _slide_m(parse_spec("ground-friction:friction=0.3")) > 0.5  # (g sin - mu g cos) t^2 / 2: 0.9 m
    assert _slide_m(parse_spec("log:ground_friction=0.3")) > 0.5
    assert _slide_m(parse_spec("log:ground_friction=0.7")) < 0.01


def test_bad_parameters_get_one_line():
    with pytest.raises(PerturbationError, match="whole number"):
        parse_spec("action-delay:decisions=1.5")
    with pytest.raises(PerturbationError, match="actuators must be names from q1"):
        parse_spec("actuator-weakness:actuators=q7")
    with pytest.raises(PerturbationError, match=r"probability must be in \[0, 1\)"):
        parse_spec("observation-dropout:probability=1")


def test_observation_offset_reaches_the_named_columns_only():
    from cranebench.observation import COLUMN_NAMES

    probed, plain = CraneGraspEnv(perturbations=parse_spec("log-height-probe")), CraneGraspEnv()
    a, _ = probed.reset(seed=4)
    b, _ = plain.reset(seed=4)
    diff = (a - b).reshape(-1, FRAME_SIZE)
    z = COLUMN_NAMES.index("log_z")
    np.testing.assert_allclose(diff[:, z], 0.04, atol=1e-6)  # every stacked frame, this column
    assert np.all(np.delete(diff, z, axis=1) == 0.0)  # the derived tip-to-grasp offset stays true
    with pytest.raises(PerturbationError, match="columns must be names from log_x"):
        parse_spec("observation-offset:columns=height")
