"""The env's substep loop in C (`cranebench/_substeps.c`) against the same loop in Python: the
same trajectories bit for bit, flow limits, metered power and terminations included."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from cranebench.controllers import ScriptedController
from cranebench.env import CraneGraspEnv
from cranebench.perturbations import parse_spec
from cranebench.physics import CranePhysics, native_step_address

pytestmark = pytest.mark.skipif(native_step_address() is None,
                                reason="the C substep loop was not built here (no C compiler at install)")


def _digest(env: CraneGraspEnv, native: bool, seed: int, steps: int, actions) -> tuple[str, int, dict]:
    """Digest of every observation, reward, flag and info over `steps` agent steps (episodes
    seeded seed, seed+1, ...), how often a motor was slowed to its flow limit, and the last info."""
    env.physics.native = native
    limited = [0]
    limit_speed = env.physics._limit_speed

    def counting(v):
        limited[0] += 1
        limit_speed(v)
    env.physics._limit_speed = counting
    h = hashlib.sha256()

    def add(obs, info, *rest):
        h.update(obs.tobytes())
        h.update(repr(rest).encode())
        for k, v in info.items():
            h.update(k.encode() + (v.tobytes() if isinstance(v, np.ndarray) else repr(v).encode()))

    episode = 0
    obs, info = env.reset(seed=seed)
    add(obs, info)
    act = actions(obs, reset=True)
    for _ in range(steps):
        obs, reward, term, trunc, info = env.step(act)
        add(obs, info, reward, term, trunc)
        if term or trunc:
            episode += 1
            obs, info = env.reset(seed=seed + episode)
            add(obs, info)
            act = actions(obs, reset=True)
        else:
            act = actions(obs, reset=False)
    del env.physics._limit_speed
    return h.hexdigest(), limited[0], info


def _bang_bang(seed: int):
    """Random full commands, held for 12 decisions each: they drive the motors into their flow
    limits and the crane into the ground, the bunk and its range ends."""
    rng = np.random.default_rng(seed)
    state = {"k": 0, "a": np.zeros(6)}

    def actions(obs, reset):
        if state["k"] % 12 == 0:
            state["a"] = rng.choice([-1.0, 0.0, 1.0], size=6)
        state["k"] += 1
        return state["a"]
    return actions


def _scripted(env: CraneGraspEnv):
    ctrl = ScriptedController(env.model)

    def actions(obs, reset):
        if reset:
            ctrl.reset()
        return ctrl.predict(obs)
    return actions


@pytest.mark.parametrize("spec", ["", "actuator-weakness:actuators=q1+q2,force_scale=0.6,speed_scale=0.7"])
def test_c_loop_walks_the_python_loops_trajectory_under_random_commands(spec):
    env = CraneGraspEnv(perturbations=parse_spec(spec) if spec else ())
    assert env.physics.native  # where it is built, the env runs the C loop by default
    c, c_limited, c_info = _digest(env, True, 7, 2500, _bang_bang(1))
    python, py_limited, py_info = _digest(env, False, 7, 2500, _bang_bang(1))
    assert c == python
    assert c_limited == py_limited > 100  # the flow limit acted, and the C loop resumed after it
    assert c_info["energy_total_J"].tobytes() == py_info["energy_total_J"].tobytes()


@pytest.mark.parametrize("spec", ["", "dynamic-vehicle"])
def test_c_loop_walks_the_python_loops_trajectory_in_scripted_episodes(spec):
    env = CraneGraspEnv(perturbations=parse_spec(spec) if spec else ())
    c, _, c_info = _digest(env, True, 3, 600, _scripted(env))
    python, _, py_info = _digest(env, False, 3, 600, _scripted(env))
    assert c == python
    assert c_info["energy_q1_q4_J"] == py_info["energy_q1_q4_J"]


def test_native_switch_and_model_checks():
    physics = CranePhysics()
    assert physics.native
    physics.native = False
    assert not physics.native and physics._loop is None
    physics.native = True
    assert physics.native
    physics.calibrate()  # a perturbation's new limits: the loop is rebuilt with them
    assert physics.native
    from cranebench import _substeps

    m, d = physics.model, physics.data

    def loop(act_ids=tuple(range(6)), dofs=tuple(range(6)), nu=6):
        return _substeps.loop(None, native_step_address(), m._address, d._address, *[1] * 7, nu, m.nv, 5, 0.004,
                              act_ids, dofs, [1.0] * 6, [-1.0] * 6, [0.1] * 6)
    with pytest.raises(ValueError, match="need 6 values"):
        loop(act_ids=[0, 1])
    with pytest.raises(ValueError, match="dofs dofs"):
        loop(dofs=[0, 1, 2, 3, 4, m.nv])
    with pytest.raises(ValueError, match="meters 6 actuators"):
        loop(nu=7)
    with pytest.raises(TypeError):
        loop(dofs=[0, 1, 2, 3, 4, "q"])
    with pytest.raises(TypeError, match="2 arguments"):
        _substeps.run(physics._loop, 0, 0)
    with pytest.raises(ValueError, match="a substep of the time step"):
        _substeps.run(physics._loop, physics.substeps + 1)


def test_a_build_of_another_source_is_not_run(monkeypatch):
    """An editable install is not rebuilt when `_substeps.c` changes: a module built from another
    source than the one beside it (whose hash the records carry) is refused, with a warning."""
    from cranebench import _substeps

    monkeypatch.setattr(_substeps, "SOURCE_SHA256", "0" * 64)
    native_step_address.cache_clear()
    try:
        with pytest.warns(UserWarning, match="built from another _substeps.c"):
            assert native_step_address() is None
        assert not CranePhysics().native
    finally:
        monkeypatch.undo()
        native_step_address.cache_clear()
    assert native_step_address() is not None


def test_switching_loops_mid_episode_changes_nothing():
    """The Python loop's power not yet added to the work is added when the C loop takes over."""
    a, b = CraneGraspEnv(), CraneGraspEnv()
    actions = _bang_bang(4)
    obs_a, _ = a.reset(seed=11)
    b.reset(seed=11)
    for k in range(300):
        act = actions(obs_a, reset=False)
        b.physics.native = (k // 7) % 2 == 0
        obs_a, _, term, trunc, info_a = a.step(act)
        obs_b, _, _, _, info_b = b.step(act)
        assert obs_a.tobytes() == obs_b.tobytes()
        assert info_a["energy_total_J"].tobytes() == info_b["energy_total_J"].tobytes()
        if term or trunc:
            break
    assert k > 50
