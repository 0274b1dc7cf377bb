"""The crane's physics alone, without the task; and the golden records that pin the env's behaviour."""

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from cranebench.physics import BOTH_CLAWS, LOG_SUPPORT, PENDING_TIME_STEPS, CranePhysics, over_speed_bound

GOLDEN = Path(__file__).parent / "golden" / "scripted_nominal_v1.jsonl"
# The records are bit for bit the same on one machine with one set of packages, not across them:
# contact dynamics amplify the last-bit differences of another CPU or MuJoCo release. Measured on
# the golden episodes, an AVX2-only AMD EPYC with MuJoCo 4.0.1 and 4.2.0 against the file:
# q1-q4 energy within 6.4e-4 relative, the end pose within 1.7e-3 rad (q1) and 3.2e-4 m (q6), the
# cycle one 20 ms time step apart; with MuJoCo 3.3.4, the oldest release the package supports
# (pyproject.toml): energy within 1.2e-3 relative, q1 within 7.2e-4 rad, q6 within 2.9e-3 m, the
# cycle one time step apart, and the log's start position, recorded after the settled start has let
# it come to rest on the ground, within 2.1e-9 m (exact on 4.x). The tolerances are two to three
# times those (five for the log position); a change of the task's physics or logic moves the
# energy by percents or the outcome.
GOLDEN_TOLERANCE = {"energy_q1_q4_J": {"rel": 3e-3}, "cycle_time_s": {"abs": 0.045},
                    "end_q1": {"abs": 5e-3}, "end_q6": {"abs": 6e-3},
                    "log_x_m": {"abs": 1e-8}, "log_y_m": {"abs": 1e-8}}


@pytest.fixture(scope="module")
def physics():
    return CranePhysics()


def test_servos_hold_a_placed_pose(physics):
    q = physics.home_q + np.array([0.3, 0.02, -0.02, 0.2, 0.5, 0.0])
    physics.place(q, np.array([-1.0, -4.0]), 0.3, 0.0, plane_claws=False)
    physics.hold(25)  # 0.5 s
    np.testing.assert_allclose(physics.data.actuator_length, q, atol=2e-3)


def test_contacts_classify_a_log_on_the_ground(physics):
    physics.place(physics.home_q, np.array([-1.0, -4.0]), 0.0, 0.0, plane_claws=False)
    physics.hold(5)
    flags, pair = physics.contacts()
    assert flags & LOG_SUPPORT and not flags & BOTH_CLAWS
    assert physics.normal_force(np.flatnonzero(pair & LOG_SUPPORT)) == pytest.approx(50 * 9.81, rel=0.02)


def test_time_step_meters_positive_work_and_keeps_the_flow_limit(physics):
    physics.place(physics.home_q, np.array([-1.0, -4.0]), 0.0, 0.0, plane_claws=False)
    physics.start()
    target = physics.speed_limit * np.array([1.0, 0, 0, 0, 0, 0])
    fastest = 0.0
    for _ in range(100):  # 2 s of full slew
        physics.time_step(target)
        fastest = max(fastest, abs(physics.data.qvel[physics.act_dofs[0]]))
    assert fastest == pytest.approx(physics.speed_limit[0], rel=1e-9)  # reached, never passed
    assert physics.work[0] > 1000.0 and np.all(physics.work >= 0.0)


def test_contact_flags_agree_with_contacts(physics):
    physics.place(physics.home_q, np.array([-1.0, -4.0]), 0.0, 0.0, plane_claws=False)
    physics.hold(5)
    flags, pair = physics.contacts()
    assert physics.contact_flags() == flags and flags & LOG_SUPPORT
    assert physics.contacts_with(LOG_SUPPORT) == np.flatnonzero(pair & LOG_SUPPORT).tolist() != []
    assert physics.contacts_with(BOTH_CLAWS) == []


def test_over_speed_bound_is_the_exact_threshold_of_the_speed_check(physics):
    """Each substep compares a motor's speed v with a bound instead of computing v * (1 / limit):
    the same answer for every float, checked at and around each bound and at random speeds."""
    rng = np.random.default_rng(0)
    limits = [*physics.flow_limit.tolist(), *(10.0 ** rng.uniform(-3, 2, 300)).tolist()]
    for limit in limits:
        inv = (1.0 / np.array([limit])).item(0)  # as `calibrate` computes it
        b = over_speed_bound(inv)
        speeds = [b, -b, *(limit * rng.uniform(-3.0, 3.0, 50)).tolist()]
        for direction in (math.inf, -math.inf):
            v = b
            for _ in range(4):
                v = math.nextafter(v, direction)
                speeds += [v, -v]
        for v in speeds:
            assert (v * inv > 1.0 or v * inv < -1.0) == (v > b or v < -b), (limit, v)
    with pytest.raises(ValueError):
        over_speed_bound(0.0)


def test_work_added_when_read_is_the_work_of_each_time_step(physics, monkeypatch):
    """`work` adds the pending time steps' power when it is read: bit for bit what adding each time
    step's `max(f * v, 0)`, summed over its substeps in order, times the substep gives, whether it
    is read after every time step or once after more time steps than the buffer holds."""
    power = []
    monkeypatch.setattr(physics, "native", False)  # watch every substep (the C loop's are the same, tests/test_substeps.py)
    step = mujoco.mj_step

    def metered_step(m, d):
        step(m, d)
        power.append(d.actuator_force * d.actuator_velocity)
    monkeypatch.setattr(mujoco, "mj_step", metered_step)

    def run(read_every: bool) -> tuple[np.ndarray, list]:
        physics.place(physics.home_q, np.array([-1.0, -4.0]), 0.3, 0.0, plane_claws=False)
        physics.start()
        power.clear()
        rng = np.random.default_rng(1)
        seen = []
        for _ in range(2 * PENDING_TIME_STEPS + 3):
            physics.time_step(physics.speed_limit * rng.uniform(-1.0, 1.0, 6))
            if read_every:
                seen.append(physics.work.copy())
        return physics.work.copy(), seen

    late, _ = run(read_every=False)
    every, seen = run(read_every=True)
    expected, work = [], np.zeros(6)
    for k in range(0, len(power), physics.substeps):  # the eager formula, one time step at a time
        work += np.maximum(np.array(power[k:k + physics.substeps]), 0.0).sum(axis=0) * physics.model.opt.timestep
        expected.append(work.copy())
    assert late.tobytes() == every.tobytes() == expected[-1].tobytes()
    assert [w.tobytes() for w in seen] == [w.tobytes() for w in expected]
    assert late[0] > 0.0


def test_golden_records_of_the_scripted_controller(tmp_path):
    """The env's behaviour is pinned: the scripted controller's first episodes, field by field.

    A change to the task's physics or logic changes these on purpose: regenerate the file with
    `cranebench eval scripted --episodes 4` and say so in the commit (and bump the env's version).
    """
    from cranebench.evaluation import EvalConfig, run_evaluation

    golden = [json.loads(line) for line in GOLDEN.read_text().splitlines()]
    frame = run_evaluation(EvalConfig(policy="scripted", episodes=len(golden), workers=1,
                                      results_dir=str(tmp_path)))
    for want, (_, got) in zip(golden, frame.iterrows()):
        for key, value in want.items():
            if isinstance(value, float):
                assert got[key] == pytest.approx(value, **GOLDEN_TOLERANCE.get(key, {"rel": 1e-9})), key
            else:
                assert got[key] == value, key
