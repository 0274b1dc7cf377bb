import gymnasium as gym
import mujoco
import numpy as np
import pytest

import cranebench
from cranebench.env import (
    ACTION_REPEAT,
    FRAME_SIZE,
    GRASP_HOLD_S,
    MAX_TIME_STEPS,
    OBS_ACT_FORCE,
    OBS_ACT_POS,
    OBS_LOG_POS,
    OBS_TIP_TO_GOAL,
    OBS_YAW_ERROR,
    RATE_LIMIT_FRACTION,
    STRIKE_IMPULSE_N_S,
    TIME_STEP_S,
    CraneGraspEnv,
)


@pytest.fixture(scope="module")
def env():
    return CraneGraspEnv()


def _scripted_episode(env, seed):
    """One episode of the scripted controller; the last reward and info."""
    from cranebench.controllers import ScriptedController

    ctrl = ScriptedController(env.model)
    obs, _ = env.reset(seed=seed)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(ctrl.predict(obs))
        done = terminated or truncated
    return reward, info


def test_registered_and_passes_checkers():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make(cranebench.ENV_ID, log_length_m=1.5)
    assert isinstance(env.unwrapped, CraneGraspEnv)
    gym_check(env.unwrapped, skip_render_check=True)
    sb3_check(CraneGraspEnv(), warn=False)


def test_an_agent_step_advances_action_repeat_time_steps(env):
    assert env.substeps * env.model.opt.timestep == pytest.approx(TIME_STEP_S)
    env.reset(seed=0)
    t0 = env.data.time
    for k in range(1, 4):
        *_, info = env.step(np.zeros(6))
        assert env.data.time - t0 == pytest.approx(k * ACTION_REPEAT * TIME_STEP_S)
        assert info["cycle_time_s"] == pytest.approx(k * ACTION_REPEAT * TIME_STEP_S)


def test_same_seed_same_episode():
    a, b = CraneGraspEnv(), CraneGraspEnv()
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    actions = np.random.default_rng(3).uniform(-1, 1, (60, 6))
    for act in actions:
        ra = a.step(act)
        rb = b.step(act)
        np.testing.assert_array_equal(ra[0], rb[0])
        assert ra[1] == rb[1]
        np.testing.assert_array_equal(ra[4]["energy_total_J"], rb[4]["energy_total_J"])
    oc, _ = a.reset(seed=8)
    assert not np.array_equal(oa, oc)


def test_observation_layout(env):
    obs, info = env.reset(seed=0)
    assert obs.shape == (8 * FRAME_SIZE,)
    frame = obs[-FRAME_SIZE:]
    np.testing.assert_allclose(frame[OBS_LOG_POS], env.data.body("log").xpos, atol=1e-6)
    # Frames hold the state of the last physics evaluation, at the start of the last 4 ms substep.
    q = [env.data.joint(f"q{i}").qpos[0] for i in range(1, 7)]
    np.testing.assert_allclose(frame[OBS_ACT_POS], q, atol=1e-4)
    np.testing.assert_allclose(frame[OBS_ACT_POS], env.data.actuator_length, atol=1e-6)
    # Derived features: boom tip minus the grasp point above the log, and the doubled yaw error.
    goal = env.data.body("log").xpos + (0.0, 0.0, env.kinematics.hang_m)
    np.testing.assert_allclose(frame[OBS_TIP_TO_GOAL], env.data.site("boom_tip").xpos - goal, atol=1e-5)
    gx, lx = env.data.body("grapple").xmat.reshape(3, 3)[:, 0], env.data.body("log").xmat.reshape(3, 3)[:, 0]
    signed = np.arctan2(gx[1], gx[0]) - np.arctan2(lx[1], lx[0])  # grapple yaw minus log yaw
    np.testing.assert_allclose(frame[OBS_YAW_ERROR], (np.sin(2 * signed), np.cos(2 * signed)), atol=1e-5)
    assert frame[OBS_YAW_ERROR][1] == pytest.approx(np.cos(2 * env.physics.yaw_error()), abs=1e-5)
    obs2, *_ = env.step(np.zeros(6))
    # The stack shifts by one frame per agent step.
    np.testing.assert_array_equal(obs2[:-FRAME_SIZE], obs[FRAME_SIZE:])


def test_start_state(env):
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        q = obs[-FRAME_SIZE:][OBS_ACT_POS]
        assert np.all(np.abs(q - env.home_q) <= np.array([0.05, 0.02, 0.02, 0.05, 0.1, 0.02]) + 1e-6)
        x, y, z = env.data.body("log").xpos
        area = env.lessons[-1].area_m
        assert area[0] <= x <= area[1] and area[2] <= y <= area[3]
        assert z == pytest.approx(0.08, abs=0.01)
    # The grapple starts above the load bunk.
    tip = info["boom_tip_pos_m"]
    assert -5.6 < tip[0] < -1.2 and abs(tip[1]) < 0.3


def test_rate_limit(env):
    env.reset(seed=0)
    limit = env.speed_limit * RATE_LIMIT_FRACTION
    env.step(np.ones(6))
    # Two time steps per agent step, each moving the target by at most 1/30 of the speed limit.
    np.testing.assert_allclose(env.data.ctrl, 2 * limit)
    env.step(-np.ones(6))
    np.testing.assert_allclose(env.data.ctrl, 0.0, atol=1e-12)


def test_energy_matches_independent_integration():
    """Env energy vs a twin simulation integrating f * dq (positive part) from positions."""
    env, twin = CraneGraspEnv(), CraneGraspEnv()
    env.reset(seed=4)
    twin.reset(seed=4)
    m, d = twin.model, twin.data
    rng = np.random.default_rng(0)
    work = np.zeros(6)
    u = np.zeros(6)
    joints = [m.joint(f"q{i}").qposadr[0] for i in range(1, 7)]
    for k in range(40):
        action = rng.uniform(-1, 1, 6)
        _, _, term, trunc, info = env.step(action)
        target = action * twin.speed_limit
        for _ in range(ACTION_REPEAT):
            u = u + np.clip(target - u, -twin.physics.rate, twin.physics.rate)
            d.ctrl[:] = u
            for _ in range(twin.substeps):
                q0 = d.qpos[joints].copy()
                mujoco.mj_step(m, d)
                dq = d.qpos[joints] - q0
                work += np.maximum(d.actuator_force * dq, 0.0)
        if term or trunc:
            break
    assert info["energy_total_J"][:4].sum() > 1000.0
    np.testing.assert_allclose(info["energy_total_J"], work, rtol=0.02, atol=5.0)


def _hold_log_in_grapple(env, q6, lifted=True, log_offset=(0.0, 0.0, 0.0), yaw_offset=0.0):
    m, d = env.model, env.data
    env.reset(seed=0)
    q = env.home_q.copy()
    q[5] = q6
    env.kinematics.set_pose(d, q)
    d.act[:] = q + env.physics.hold_offset  # the servos hold the crafted pose
    mujoco.mj_kinematics(m, d)
    centre = d.site("grapple_center").xpos.copy() + log_offset
    gx = d.body("grapple").xmat.reshape(3, 3)[:, 0]
    yaw = np.arctan2(gx[1], gx[0]) + yaw_offset
    if not lifted:  # move the whole pose so that the log rests on the ground
        centre[2] = 0.08
    adr = m.joint("log").qposadr[0]
    d.qpos[adr:adr + 3] = centre
    d.qpos[adr + 3:adr + 7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
    mujoco.mj_forward(m, d)


IN_CLAWS = (0.0, 0.0, -0.1)  # the log resting on both claws' tines, 0.1 m below the grasp centre


def test_grasp_predicate_on_crafted_states(env):
    closed = env.closed_q6_m
    _hold_log_in_grapple(env, q6=0.5 * closed, log_offset=IN_CLAWS)
    assert env.is_grasping()
    # Mid-air between closed claws that touch it nowhere (a toss): not a grasp.
    _hold_log_in_grapple(env, q6=0.5 * closed)
    assert env.data.body("log").xpos[2] > 1.0 and not env.is_grasping()
    _hold_log_in_grapple(env, q6=closed + 0.02, log_offset=IN_CLAWS)  # claws open: it could fall out
    assert not env.is_grasping()
    _hold_log_in_grapple(env, q6=0.5 * closed, log_offset=(0.0, 0.6, -0.1))  # beside the claws
    assert not env.is_grasping()
    _hold_log_in_grapple(env, q6=0.5 * closed, log_offset=(0.0, 0.0, 0.5))  # above the head
    assert not env.is_grasping()
    _hold_log_in_grapple(env, q6=0.5 * closed, log_offset=IN_CLAWS, yaw_offset=np.pi / 2)  # across
    assert not env.is_grasping()
    _hold_log_in_grapple(env, q6=0.5 * closed, lifted=False)
    assert not env.is_grasping()


def test_success_is_a_grasp_held_for_the_hold_time(env):
    _hold_log_in_grapple(env, q6=0.5 * env.closed_q6_m, log_offset=IN_CLAWS)
    done, steps = False, 0
    while not done:
        assert not env.is_success()
        _, reward, terminated, truncated, info = env.step(np.zeros(6))
        done, steps = terminated or truncated, steps + 1
    assert info["success"] and info["termination"] == "success"
    # Held from the first time step on: success after exactly GRASP_HOLD_S.
    assert info["cycle_time_s"] == pytest.approx(GRASP_HOLD_S)
    assert steps == round(GRASP_HOLD_S / TIME_STEP_S / ACTION_REPEAT)


def test_tossed_log_is_no_success(env):
    """A log thrown up between the closed claws is not a grasp while it flies."""
    _hold_log_in_grapple(env, q6=0.5 * env.closed_q6_m, log_offset=(0.0, 0.0, -0.3))
    adr = env.model.joint("log").dofadr[0]
    env.data.qvel[adr + 2] = 2.0  # rising at 2 m/s, like the tossed logs of policy A (0.8-2.4 m/s)
    airborne_steps = 0
    for _ in range(8):
        _, _, terminated, _, info = env.step(np.zeros(6))
        on_log = {env.model.geom(int(g)).name for pair in env.data.contact.geom[:env.data.ncon]
                  if env.physics.log_geom in pair for g in pair}
        if not any(n.startswith("claw") for n in on_log):
            airborne_steps += 1
            assert not info["success"]
        if terminated:
            break
    assert airborne_steps >= 2


def test_closed_means_tip_gap_below_log_diameter(env):
    assert env.claw_tip_gap_m(env.closed_q6_m) == pytest.approx(0.16, abs=1e-3)
    assert env.claw_tip_gap_m(env.closed_q6_m - 0.005) < 0.16
    assert env.claw_tip_gap_m(env.model.joint("q6").range[1]) > 1.0  # fully open: about 1.3 m


def test_timeout_after_2000_time_steps(env):
    env.reset(seed=1)
    for k in range(MAX_TIME_STEPS // ACTION_REPEAT):
        _, _, term, trunc, info = env.step(np.zeros(6))
        if term or trunc:
            break
    assert trunc and not term
    assert info["termination"] == "timeout"
    assert info["cycle_time_s"] == pytest.approx(40.0)


@pytest.mark.parametrize("mode", ["forfeit", "cancel"])
def test_limit_force_termination_has_zero_return(mode):
    env = CraneGraspEnv(failure_return=mode)
    env.reset(seed=2)
    total, last = 0.0, None
    for _ in range(400):
        _, r, term, trunc, info = env.step(np.array([0, 0, 1.0, 0, 0, 0]))  # drive q3 into its limit
        total += r
        last = r
        if term or trunc:
            break
    assert term and info["termination"] == "limit_force"
    if mode == "cancel":
        assert total == pytest.approx(0.0, abs=1e-9)  # the whole episode's return is zero
    else:
        assert last == 0.0 and total > 0.0  # the return from the failure on is zero


def test_bunk_collision_termination(env):
    env.reset(seed=3)
    total = 0.0
    for _ in range(400):
        _, r, term, trunc, info = env.step(np.array([0, -1.0, 0, 0, 0, 0]))  # lower the booms onto the bunk
        total += r
        if term or trunc:
            break
    assert term and info["termination"] == "bunk_collision"
    assert r == 0.0


def test_info_agrees_with_the_state(env):
    """Before grasp initiation the energy so far is the total work; the tip is the boom tip's site."""
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(np.full(6, 0.5))
    assert not info["grasp_initiated"] and info["grasp_q"] is None and info["termination"] == ""
    np.testing.assert_array_equal(info["energy_J"], info["energy_total_J"])
    assert info["energy_J"].shape == (6,) and np.all(info["energy_J"] >= 0) and info["energy_J"].sum() > 0
    assert info["energy_q1_q4_J"] == pytest.approx(info["energy_J"][:4].sum())
    np.testing.assert_allclose(info["boom_tip_pos_m"], env.data.site("boom_tip").xpos, atol=1e-6)
    assert np.linalg.norm(info["boom_tip_vel_m_s"]) > 0  # the boom is moving
    info["energy_J"][:] = -1.0  # a copy: the caller cannot change the env's meter
    assert np.all(env.energy_J >= 0)


def test_info_has_is_success_as_sb3_expects(env):
    env.reset(seed=0)
    *_, info = env.step(env.action_space.sample())
    assert info["is_success"] is info["success"] is False  # Monitor's and EvalCallback's key, beside ours


def test_energy_scaled_success_reward():
    plain, scaled = CraneGraspEnv(), CraneGraspEnv(energy=True, energy_scale_J=10_000.0)
    cubed = CraneGraspEnv(energy=True, energy_scale_J=3_000.0, energy_exponent=3.0)

    rewards = []
    for env in (plain, scaled, cubed):
        r, info = _scripted_episode(env, seed=0)
        assert info["success"]
        rewards.append((r, info["energy_q1_q4_J"]))
    (r_plain, e), (r_scaled, e2), (r_cubed, e3) = rewards
    assert e == pytest.approx(e2) and e == pytest.approx(e3)
    assert r_plain == pytest.approx(100.0)
    assert r_scaled == pytest.approx(100.0 / (1 + e / 10_000.0))
    assert r_cubed == pytest.approx(100.0 / (1 + e / 3_000.0) ** 3)


def test_render_rgb_array():
    env = CraneGraspEnv(render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # an image, not a blank buffer
    env.close()


def _speeds_seen_by_physics(monkeypatch, env):
    """Record |qvel| / limit of each motor at the start of every physics substep (through the
    substep loop in Python, whose `mj_step` calls can be watched; the loop in C walks the same
    trajectory bit for bit, tests/test_substeps.py)."""
    monkeypatch.setattr(env.physics, "native", False)
    seen = []
    step = mujoco.mj_step

    def recording_step(m, d):
        seen.append(np.abs(d.qvel[env.physics.act_dofs]) / env.speed_limit)
        step(m, d)
    monkeypatch.setattr(mujoco, "mj_step", recording_step)
    return seen


def test_motors_never_exceed_their_speed_limits(monkeypatch):
    """Flow-limited hydraulics: over 10,000 time steps of held random bang-bang commands, no motor
    is ever faster than its limit at any physics substep (unlimited servos overshoot by 1.2-5.7x)."""
    env = CraneGraspEnv()
    seen = _speeds_seen_by_physics(monkeypatch, env)
    rng = np.random.default_rng(3)
    env.reset(seed=3)
    action = np.zeros(6)
    for k in range(10_000 // ACTION_REPEAT):
        if k % 25 == 0:
            action = rng.choice([-1.0, 0.0, 1.0], size=6)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    ratio = np.max(seen, axis=0)
    assert np.all(ratio <= 1.0 + 1e-9), ratio
    assert np.all(ratio[[0, 1, 2, 3, 5]] > 0.99)  # the commands drove q1-q4 and q6 to their limits


def test_scripted_episode_keeps_speed_limits_and_energy(monkeypatch):

    env = CraneGraspEnv()
    seen = _speeds_seen_by_physics(monkeypatch, env)
    _, info = _scripted_episode(env, seed=0)
    assert info["success"]
    assert np.max(seen) <= 1.0 + 1e-9
    # The limit throttles the servo instead of letting it press on: the slew's energy stays that
    # of a motor moving the crane, under 10 kJ for q1 (a wound-up servo spent about 19 kJ).
    assert info["energy_J"][0] < 10_000.0


def test_frame_in_floats_is_the_numpy_frame(env):
    """The nominal frame, computed in plain floats, is the numpy path's frame bit for bit."""
    from cranebench.controllers import ScriptedController

    ctrl = ScriptedController(env.model)
    obs, _ = env.reset(seed=5)
    for _ in range(150):
        values = env._frame()
        assert isinstance(values, list)
        fast = np.empty(FRAME_SIZE, np.float32)
        fast[:] = values  # as the stack stores it
        assert fast.tobytes() == env._sensed_frame().astype(np.float32).tobytes()
        obs, _, terminated, truncated, _ = env.step(ctrl.predict(obs))
        if terminated or truncated:
            break


def test_settled_start(env):
    """The crane holds its sampled pose from the first step, and the stack holds real frames."""
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        tip0 = info["boom_tip_pos_m"].copy()
        frames = obs.reshape(env.n_stack, FRAME_SIZE)
        # Every stacked frame carries the load: the lift cylinder holds about a third of its limit.
        assert np.all(frames[:, OBS_ACT_FORCE][:, 1] > 0.2)
        for _ in range(10):  # 0.4 s, no command
            _, _, _, _, info = env.step(np.zeros(6))
        assert np.linalg.norm(info["boom_tip_pos_m"] - tip0) < 0.01  # an unsettled start drops 0.10 m
        assert np.linalg.norm(info["boom_tip_vel_m_s"]) < 0.05


def test_ground_strikes_are_counted():
    env = CraneGraspEnv()
    env.reset(seed=0)
    for k in range(200):  # slew out beside the vehicle, then drive the grapple down at full speed
        action = np.array([1.0, 0, 0, 0, 0, 0]) if k < 60 else np.array([0, -1.0, 0, 1.0, 0, 0])
        _, _, terminated, truncated, info = env.step(action)
        if info["ground_strikes"] or terminated or truncated:
            break
    assert info["ground_strikes"] == 1
    assert info["max_strike_impulse_N_s"] > 3 * STRIKE_IMPULSE_N_S
    env.reset(seed=0)  # counters restart with the episode
    _, _, _, _, info = env.step(np.zeros(6))
    assert info["ground_strikes"] == 0 and info["max_strike_impulse_N_s"] == 0.0


def test_claw_tip_radius_is_the_models():
    env = CraneGraspEnv()
    assert env.physics.claw_tip_radius_m == pytest.approx(env.model.geom("claw_right_a3").size[0])


def test_lesson_mix_varies_the_support_height():
    """Rehearsed lessons put the log on planes of many heights, so its raw height is no cue."""
    mixed = CraneGraspEnv(lesson_mix=0.5, lesson_mix_from=8)
    heights, lessons = [], []
    for seed in range(40):
        _, info = mixed.reset(seed=seed)
        heights.append(mixed.data.body("log").xpos[2] - 0.08)
        lessons.append(info["lesson"])
        assert info["plane_height_m"] == pytest.approx(heights[-1], abs=0.01)
    full = sum(l is None for l in lessons)
    assert 12 <= full <= 28  # about half on the full task (binomial 40, 0.5: 99.9% within)
    drawn = [l for l in lessons if l is not None]
    assert min(drawn) >= 8 and max(heights) > 2.0 and len(set(np.round(heights, 1))) > 8
    plain = CraneGraspEnv()
    for seed in range(5):
        _, info = plain.reset(seed=seed)
        assert info["lesson"] is None and plain.data.body("log").xpos[2] == pytest.approx(0.08, abs=0.01)


def test_log_is_observed_in_the_vehicle_frame():
    """A crane-mounted sensor: under the dynamic vehicle the observed log moves with the machine."""
    from cranebench.perturbations import parse_spec

    static = CraneGraspEnv()
    static.reset(seed=0)
    v = static.data.body("vehicle")
    np.testing.assert_array_equal(v.xpos, 0.0)  # the fixed vehicle's frame is the world frame
    np.testing.assert_array_equal(v.xquat, (1.0, 0.0, 0.0, 0.0))
    env = CraneGraspEnv(perturbations=parse_spec("dynamic-vehicle"))
    obs, _ = env.reset(seed=0)
    d = env.data
    vpos, vrot = d.body("vehicle").xpos, d.body("vehicle").xmat.reshape(3, 3)
    expected = vrot.T @ (d.body("log").xpos - vpos)
    np.testing.assert_allclose(obs[-FRAME_SIZE:][OBS_LOG_POS], expected, atol=1e-5)
    assert vpos[2] < -0.01  # the machine sank on its tires, so the two frames differ
    assert abs(expected[2] - d.body("log").xpos[2]) > 0.01


def test_grasp_posture_is_recorded_at_grasp_initiation():
    from cranebench.controllers import ScriptedController

    env = CraneGraspEnv()
    ctrl = ScriptedController(env.model)
    obs, info = env.reset(seed=1)
    assert info["grasp_q"] is None
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(ctrl.predict(obs))
        done = terminated or truncated
    assert info["success"] and info["grasp_q"] is not None
    # The claws first touch the log while closing, before the lift: q6 still wider, q2 lower.
    end_q = env.data.actuator_length
    assert info["grasp_q"][5] > end_q[5] and info["grasp_q"][1] < end_q[1]
