import mujoco
import numpy as np
import pytest

from cranebench.env import LOG_RADIUS_M, CraneGraspEnv
from cranebench.model import CraneKinematics, crane_mass_kg, load_model, subtree_bodies


@pytest.fixture(scope="module")
def model():
    return load_model()


def test_masses_follow_the_paper(model):
    # Paper, sec. III-B: 16,800 kg machine, ~2,000 kg crane, smallest body ~6 kg (ratio > 1000).
    crane = subtree_bodies(model, "pillar")
    machine = crane_mass_kg(model) + model.body("vehicle").mass[0]
    assert machine == pytest.approx(16_800, rel=0.005)
    assert crane_mass_kg(model) == pytest.approx(2_000, rel=0.03)
    smallest = model.body_mass[crane].min()
    assert smallest == pytest.approx(6.0, abs=0.5)
    assert machine / smallest > 1000


def test_reach_is_seven_metres(model):
    kin = CraneKinematics(model)
    data = mujoco.MjData(model)
    # Both booms level and the telescope fully out: the longest horizontal reach.
    q = np.array([0.0, kin.lift.extension_of(0.0), kin.jib.extension_of(0.0), model.joint("q4").range[1], 0, 0])
    kin.set_pose(data, q)
    mujoco.mj_kinematics(model, data)
    tip = data.site("boom_tip").xpos
    axis = data.body("pillar").xpos
    assert np.hypot(*(tip - axis)[:2]) == pytest.approx(7.0, abs=0.05)


def test_log_dimensions(model):
    log = model.geom("log")
    assert log.size[0] == pytest.approx(0.08) == LOG_RADIUS_M
    assert 2 * log.size[1] == pytest.approx(3.0)
    assert model.body("log").mass[0] == pytest.approx(50.0)
    short = CraneGraspEnv(log_length_m=1.5).model
    assert 2 * short.geom("log").size[1] == pytest.approx(1.5)
    # The inertia of the shorter log is the compiler's, not the 3 m log's.
    assert short.body("log").inertia.max() < model.body("log").inertia.max() / 3


def test_cylinder_loops_close_at_any_pose(model):
    kin = CraneKinematics(model)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.jnt_range[[model.joint(f"q{i}").id for i in range(1, 7)]].T
    for _ in range(20):
        kin.set_pose(data, rng.uniform(lo, hi))
        mujoco.mj_forward(model, data)
        eq_rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        assert np.abs(data.efc_pos[eq_rows]).max() < 1e-3  # m (rad for the claw couplings)


def test_loop_tables_invert(model):
    kin = CraneKinematics(model)
    for loop in (kin.lift, kin.jib):
        lo, hi = model.joint(loop.slide).range
        for ext in np.linspace(lo, hi, 7):
            assert loop.extension_of(loop.angle_of(ext)) == pytest.approx(ext, abs=1e-4)


def test_random_controls_are_stable():
    """10,000 control steps of random, rate-limited controls from several starts: no warning, no NaN."""
    env = CraneGraspEnv()
    m, d = env.model, env.data
    rng = np.random.default_rng(1)
    for start in range(4):
        env.set_lesson(int(rng.integers(0, len(env.lessons))))
        env.reset(seed=start)
        u = np.zeros(6)
        for k in range(2500):
            if k % 25 == 0:
                target = rng.uniform(-1, 1, 6) * env.speed_limit
            u += np.clip(target - u, -env.physics.rate, env.physics.rate)
            d.ctrl[:] = u
            for _ in range(env.substeps):
                mujoco.mj_step(m, d)
            assert not d.warning.number.any(), f"start {start}, step {k}: {d.warning.number}"
            assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()


def test_documented_home_pose_is_the_envs():
    """The model README's home pose is the one the env uses and the crane reaches."""
    import re

    from cranebench.model import ASSET_DIR
    from cranebench.physics import HOME_TIP_M, CranePhysics

    row = next(line for line in (ASSET_DIR / "README.md").read_text().splitlines() if line.startswith("| home pose"))
    documented = [float(v) for v in re.search(r"\(([-\d.]+), ([-\d.]+), ([-\d.]+)\)", row).groups()]
    np.testing.assert_allclose(documented, HOME_TIP_M)
    physics = CranePhysics()
    physics.place(physics.home_q, np.array([-1.0, -4.0]), 0.0, 0.0, plane_claws=False)
    np.testing.assert_allclose(physics.data.site("boom_tip").xpos, HOME_TIP_M, atol=0.01)


def test_importing_cranebench_chooses_no_gl_backend(monkeypatch):
    """MUJOCO_GL is chosen only where rendering is asked for, and only where the platform has it."""
    import os
    import subprocess
    import sys

    from cranebench import gl

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    code = "import os, cranebench, cranebench.env, cranebench.evaluation; print(os.environ.get('MUJOCO_GL'))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "None"
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delitem(sys.modules, "mujoco")  # as before MuJoCo's first import (restored after)
    monkeypatch.setattr(gl.platform, "system", lambda: "Darwin")
    assert gl.choose_offscreen_backend() is None and "MUJOCO_GL" not in os.environ  # macOS: MuJoCo's default
    monkeypatch.setattr(gl.platform, "system", lambda: "Linux")
    assert gl.choose_offscreen_backend() == "egl" and os.environ["MUJOCO_GL"] == "egl"  # headless Linux


def test_render_works_without_mujoco_gl_set(tmp_path):
    """As a user runs it: no MUJOCO_GL in the environment, the command picks a backend itself."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = tmp_path / "clip.gif"
    result = subprocess.run([sys.executable, "-m", "cranebench.cli", "render", "scripted", "--episodes", "1",
                             "--out", str(out), "--width", "64", "--height", "48"],
                            env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-500:]
    assert out.stat().st_size > 1000


def test_report_renders_without_mujoco_gl_set(tmp_path):
    """The report's grasp sequence renders a learned policy's cycle: the GL backend must be chosen
    before the command's first MuJoCo import."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    run = [sys.executable, "-m", "cranebench.cli"]
    store, out = tmp_path / "r", tmp_path / "rep"
    ev = subprocess.run(run + ["eval", "A-seed1", "--episodes", "1", "--workers", "1", "--results", str(store)],
                        env=env, capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr[-500:]
    rep = subprocess.run(run + ["report", "--results", str(store), "--out", str(out), "--format", "md"],
                         env=env, capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stderr[-800:]
    assert any(p.stat().st_size > 1000 for p in (out / "figures").glob("sequence*.png"))
