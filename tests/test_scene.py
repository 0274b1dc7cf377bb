"""The grasp sequence flows one way: the evaluation stores the scene's states, the report draws them
with the model alone, and the drawing is the env's own frame."""

import sys

import numpy as np

from cranebench.env import ACTION_REPEAT, TIME_STEP_S, CraneGraspEnv
from cranebench.episodes import SlotActor, run_episode
from cranebench.evaluation import EvalConfig, run_evaluation
from cranebench.policies import BatchActor, resolve
from cranebench.scene import render_states
from cranebench.store import SEQUENCE_TIMES_S, read_frames


class _Filming:
    """Renders the env before the first decision at or after each sequence time (the report's
    former way: simulate the episode again, render as it goes), and keeps the joint positions."""

    def __init__(self, actor, env):
        self.actor, self.env, self.want, self.t = actor, env, list(SEQUENCE_TIMES_S), 0.0
        self.frames, self.qpos = [], []

    def reset(self, seed):
        self.actor.reset(seed)

    def act(self, obs):
        while self.want and self.t >= self.want[0] - 1e-9:
            self.frames.append((self.want.pop(0), self.env.render()))
            self.qpos.append(self.env.data.qpos.tolist())
        self.t += TIME_STEP_S * ACTION_REPEAT
        return self.actor.act(obs)


def test_stored_scene_states_draw_the_frames_the_env_renders(tmp_path):
    frame = run_evaluation(EvalConfig(policy="scripted", episodes=2, trajectories=1, results_dir=str(tmp_path)))
    stored = read_frames(frame.attrs["dir"])
    assert list(stored) == [0]  # the traced episodes only
    frames = stored[0]
    assert frames["times_s"] == list(SEQUENCE_TIMES_S)  # a scripted cycle outlasts the sequence

    env = CraneGraspEnv(render_mode="rgb_array", width=160, height=120)
    actor = _Filming(SlotActor(BatchActor(resolve("scripted"))), env)
    run_episode(env, actor, int(frame["seed"].iloc[0]))
    drawn = render_states(frames["states"], frames["log_length_m"], 160, 120)
    assert [t for t, _ in actor.frames] == frames["times_s"]
    assert [f["qpos"] for f in frames["states"]] == actor.qpos
    # Not to the pixel: after `mj_step` the env's poses are those at the start of its last 4 ms
    # substep, while a stored state is drawn at its own time.
    for (_, rendered), got in zip(actor.frames, drawn):
        assert (rendered != got).any(-1).mean() < 0.02
    assert not np.array_equal(drawn[0], drawn[-1])  # the crane moved


def test_the_report_imports_neither_env_nor_policies():
    import subprocess

    code = ("import sys, cranebench.report; "
            "print(sorted(m for m in sys.modules if m in ('cranebench.env', 'cranebench.policies', "
            "'cranebench.evaluation', 'stable_baselines3')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"
