"""The single-log grasping task on the forwarder crane, as a Gymnasium environment."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import mujoco
import numpy as np

from cranebench.curriculum import EXPANDING_LESSONS, Lesson, build_lessons
from cranebench.model import ACTUATORS, LOG_RADIUS_M, SCENE_XML
from cranebench.observation import (
    ACTION_REPEAT,
    FRAME_SIZE,
    OBS_ACT_FORCE,
    OBS_ACT_POS,
    OBS_ACT_VEL,
    OBS_LOG_POS,
    OBS_LOG_QUAT,
    OBS_TIP_TO_GOAL,
    OBS_YAW_ERROR,
    OBSERVATION_FRAME,
    TERMINATIONS,
    quat_yaw,
)
from cranebench.physics import (
    BOTH_CLAWS,
    BUNK,
    LOG_SUPPORT,
    RATE_LIMIT_FRACTION,
    STRIKE,
    TIME_STEP_S,
    CranePhysics,
)
from cranebench.seeding import PERTURBATIONS, stream_rng

__all__ = ["CraneGraspEnv", "ACTION_REPEAT", "MAX_TIME_STEPS", "TIME_STEP_S", "RATE_LIMIT_FRACTION",
           "LOG_RADIUS_M", "FRAME_SIZE", "OBS_LOG_POS", "OBS_LOG_QUAT", "OBS_ACT_POS", "OBS_ACT_VEL",
           "OBS_ACT_FORCE", "OBS_TIP_TO_GOAL", "OBS_YAW_ERROR", "OBSERVATION_FRAME", "TERMINATIONS", "quat_yaw"]

MAX_TIME_STEPS = 2000  # episode length (paper, sec. III-C)
START_BELOW_GRASP_M = 0.10  # lesson 0: log centre this far below the start grapple's grasp centre
# Half-widths of the uniform start perturbation of each actuator, q1..q6 (estimate).
START_JITTER = np.array([0.05, 0.02, 0.02, 0.05, 0.1, 0.02])
# Success predicate (see `CraneGraspEnv.is_success`).
LIFT_MARGIN_M = 0.10  # log centre at least this far above its resting height
# A grasp must hold this long to count: a held grasp, not a toss or a bounce (estimate: ten 20 ms
# time steps, a fifth of a second, long enough for a log thrown up between the claws to fall out).
GRASP_HOLD_S = 0.2
# Ground strikes: a claw or the grapple head hitting the ground (or the lesson plane) with a normal
# contact impulse over one 20 ms time step above this. 300 N s is about the impulse that stops the
# 200 kg grapple falling at 1.5 m/s (estimate); resting on the ground it carries about 40 N s.
STRIKE_IMPULSE_N_S = 300.0
ENCLOSE_HALF_WIDTH_M = 0.25  # |y| of the log axis in the grapple frame
ENCLOSE_Z_M = (-0.80, -0.20)  # z range of the log axis in the grapple frame
ENCLOSE_MIN_COS = 0.5  # log axis within 60 deg of the claws' closing plane normal
# Shaping (paper, sec. III-D; scales are estimates).
SHAPING_LENGTHS_M = (2.0, 0.3)  # a wide pull toward the log and a sharp peak at the grasp point
ORIENT_TOL_RAD = np.radians(45.0)
LIMIT_TOL = 0.005  # rad or m from a range limit counts as at the limit (q4 in the shaping)
_FLOAT64 = np.dtype(np.float64)


class CraneGraspEnv(gym.Env):
    """Grasp a single log with the forwarder crane by actuator-space velocity control.

    After Andersson et al., "Reinforcement Learning Control of a Forestry Crane Manipulator"
    (IROS 2021), sec. III.

    ## Action space
    `Box(-1, 1, (6,))`: the target speed of motors q1..q6 as a fraction of each motor's speed
    limit. The target actually sent to a motor changes by at most 1/30 of its speed limit per 20 ms
    time step. The agent acts every other time step (40 ms).

    ## Observation space
    `Box(-inf, inf, (n_stack * 30,))`: the last `n_stack` frames, oldest first. A frame is
    | 0-2   | log centre position in the vehicle frame (m) |
    | 3-6   | log orientation quaternion in the vehicle frame (w >= 0) |
    | 7-12  | actuator positions q1..q6 (rad or m) |
    | 13-18 | actuator speeds (rad/s or m/s) |
    | 19-24 | actuator force or torque, as a fraction of its limit |
    | 25-27 | boom tip minus the grasp point above the observed log, vehicle frame (m) |
    | 28-29 | sin and cos of twice the grapple's yaw minus the observed log's yaw |
    Columns 0-24 are the paper's observation (sec. III-C). Columns 25-29 are functions of them
    (the crane's forward kinematics), computed after any observation perturbation, so they carry
    no information the paper's agent lacked; they spare the network learning the kinematics.

    ## Rewards
    - success: `success_reward`, divided by `(1 + E / energy_scale_J) ** energy_exponent` when
      `energy=True` (exponent 1: inversely with energy, as in the paper), where E
      is the q1-q4 work up to grasp initiation; the episode then terminates;
    - shaping, every agent step: `shaping_weight * p * (1 + s) / 2` with proximity
      `p = (exp(-d / 2 m) + exp(-d / 0.3 m)) / 2`, d the boom tip's distance from the point above the log where a
      centred grasp puts it, and `s = 1 - |q4 speed| / q4 limit`; zero while q4 is at a range limit
      or the grapple's yaw is more than 45 deg from the log's;
    - failure terminations (bunk collision, maximum force at a q1-q3 range limit, instability)
      end the episode with a return of zero from there on: the failing step earns nothing and
      forfeits all later shaping and the success reward (`failure_return="forfeit"`, default).
      With `failure_return="cancel"` the failing step instead cancels the episode's return so far,
      so the whole episode's return is zero.

    ## Physics
    `self.physics` (`cranebench.physics.CranePhysics`) holds the model and data, the servos'
    flow limits and energy metering, and the contact classification; this class is the task.

    ## Energy
    The positive mechanical power `f * v` of each actuator is integrated over every physics
    substep (no recuperation). `info["energy_J"]` holds each actuator's work up to grasp
    initiation, the first instant both claws touch the log; `info["energy_total_J"]` the work over
    the whole episode.

    ## Arguments
    | lesson | None: the full task; k: curriculum lesson k (see `cranebench.curriculum`) |
    | log_length_m | 3.0 (the paper trains on 1.5) |
    | energy | scale the success reward inversely with q1-q4 energy |
    | energy_scale_J, energy_exponent | the energy scaling of the success reward (see Rewards) |
    | success_reward, shaping_weight | reward scales |
    | n_stack | number of stacked frames in an observation |
    | render_mode | None or "rgb_array" |
    | perturbations | `cranebench.perturbations.Perturbation`s applied in memory |
    | failure_return | "forfeit" or "cancel", see Rewards |
    | record_trace | add `info["trace"]`: boom tip (t, x, y, z, vx, vy, vz) at each 20 ms time step |
    | lesson_mix, lesson_mix_from | probability that an episode draws its lesson uniformly from
      lessons `lesson_mix_from` up to the selected one (the full task: the last lesson), so the log's support height and area vary and its
      raw height carries no cue of the grasp's phase; `info["lesson"]` is the episode's lesson |
    | start_jitter | scale of the start pose's uniform jitter about the home pose on q1-q5 (1: the
      paper's small jitter, `START_JITTER`; q6 always starts open); a training setting, so that no
      lesson puts the log at the same place under the start grapple |
    | claw_plane_from | the first lesson whose plane the claws collide with (4, the paper's: lessons
      0-3 let them through; 0: every lesson) |
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(1 / (TIME_STEP_S * ACTION_REPEAT))}


    metadata = {"render_modes": ["rgb_array"], "render_fps": int(1 / (TIME_STEP_S * ACTION_REPEAT))}

    def __init__(
        self,
        lesson: int | None = None,
        log_length_m: float = 3.0,
        energy: bool = False,
        energy_scale_J: float = 50_000.0,
        energy_exponent: float = 1.0,
        success_reward: float = 100.0,
        shaping_weight: float = 0.02,
        n_stack: int = 8,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        xml_path: str | Path = SCENE_XML,
        perturbations: Sequence = (),
        record_trace: bool = False,
        failure_return: str = "forfeit",
        lesson_mix: float = 0.0,
        lesson_mix_from: int = 0,
        start_jitter: float = 1.0,
        claw_plane_from: int = EXPANDING_LESSONS,
    ):
        if log_length_m <= 2 * LOG_RADIUS_M:
            raise ValueError(f"log_length_m must exceed the log diameter {2 * LOG_RADIUS_M} m, got {log_length_m}")
        if failure_return not in ("forfeit", "cancel"):
            raise ValueError(f"failure_return must be 'forfeit' or 'cancel', got {failure_return!r}")
        self.failure_return = failure_return
        if not 0.0 <= lesson_mix <= 1.0:
            raise ValueError(f"lesson_mix must be in [0, 1], got {lesson_mix}")
        self.lesson_mix = float(lesson_mix)
        self.lesson_mix_from = int(lesson_mix_from)
        if not start_jitter >= 0.0:
            raise ValueError(f"start_jitter must not be negative, got {start_jitter}")
        self._start_jitter = START_JITTER * np.array([start_jitter] * 5 + [1.0])
        if isinstance(claw_plane_from, bool) or not isinstance(claw_plane_from, (int, np.integer)) or claw_plane_from < 0:
            raise ValueError(f"claw_plane_from must be a lesson index >= 0, got {claw_plane_from!r}")
        self._claw_plane_from = int(claw_plane_from)
        if n_stack < 1:
            raise ValueError(f"n_stack must be at least 1, got {n_stack}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        energy_exponent = float(energy_exponent)
        if energy_exponent <= 0:
            raise ValueError(f"energy_exponent must be positive, got {energy_exponent}")
        self.perturbations = tuple(perturbations)
        self.physics = physics = CranePhysics(log_length_m, xml_path, self.perturbations)
        self.perturbation_state: dict[str, Any] = {}  # per-episode state of this env's perturbations
        self.perturbation_saved: dict[int, Any] = {}  # what `apply` changed, by perturbation, to restore
        self.perturbation_values: dict[str, float] = {}
        self._perturb_rng = np.random.default_rng()
        self.log_length_m = physics.log_length_m
        self.energy = bool(energy)
        self.energy_scale_J = float(energy_scale_J)
        self.energy_exponent = energy_exponent
        self.success_reward = float(success_reward)
        self.shaping_weight = float(shaping_weight)
        self.n_stack = int(n_stack)
        self.record_trace = bool(record_trace)
        self.render_mode = render_mode
        self._width, self._height = width, height
        self._renderer = None

        self.lessons = self._build_lessons()
        for p in self.perturbations:
            p.apply(self)
        physics.calibrate()
        # Optional hooks of a perturbation (see `cranebench.perturbations.Perturbation`).
        self._act_hooks = [p for p in self.perturbations if hasattr(p, "act")]
        self._deliver_hooks = [p for p in self.perturbations if hasattr(p, "deliver")]
        self._hold_steps = int(round(GRASP_HOLD_S / TIME_STEP_S))
        self._ones, self._minus_ones = np.ones(len(ACTUATORS)), -np.ones(len(ACTUATORS))
        self._q4_dof = int(physics.act_dofs[3])
        self._q4_lo, self._q4_hi = physics.joint_range[3]
        self._q4_qpos, self._q6_qpos = int(physics.joint_qpos[3]), int(physics.joint_qpos[5])
        self._q4_inside = (float(self._q4_lo + LIMIT_TOL), float(self._q4_hi - LIMIT_TOL))  # the shaping's q4 range
        self.lesson = None
        self.set_lesson(lesson)
        self._episode_lesson = self.current_lesson

        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.n_stack * FRAME_SIZE,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (len(ACTUATORS),), np.float32)
        self._stack = np.zeros((self.n_stack, FRAME_SIZE), np.float32)
        self._work_grasp = None
        self._q_grasp = None
        self._time_steps = 0
        self._return = 0.0
        self._reason = ""
        self._support_z = 0.0
        self._held = 0
        self._episode_stats_reset()

    # -- the crane, through its physics --------------------------------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        return self.physics.model

    @property
    def data(self) -> mujoco.MjData:
        return self.physics.data

    @property
    def kinematics(self):
        return self.physics.kinematics

    @property
    def speed_limit(self) -> np.ndarray:
        """Nominal speed limits of q1..q6 (rad/s or m/s): what an action of 1 commands."""
        return self.physics.speed_limit

    @property
    def force_limit(self) -> np.ndarray:
        return self.physics.force_limit

    @property
    def joint_range(self) -> np.ndarray:
        return self.physics.joint_range

    @property
    def substeps(self) -> int:
        return self.physics.substeps

    @property
    def home_q(self) -> np.ndarray:
        return self.physics.home_q

    @property
    def closed_q6_m(self) -> float:
        return self.physics.closed_q6_m

    def claw_tip_gap_m(self, q6: float) -> float:
        return self.physics.claw_tip_gap_m(q6)

    # -- curriculum ----------------------------------------------------------------------------
    def _build_lessons(self) -> tuple[Lesson, ...]:
        centre, g_yaw = self.physics.grapple_start()
        # Lesson 0's log lies between the start grapple's open claws, just below their grasp
        # centre: closing and lifting grasps it (the curriculum's first step, paper sec. III-D).
        start_plane = round(float(centre[2]) - LOG_RADIUS_M - START_BELOW_GRASP_M, 2)
        return build_lessons((float(centre[0]), float(centre[1])), g_yaw, start_plane, self._claw_plane_from)

    def set_lesson(self, lesson: int | None) -> None:
        """Select curriculum lesson `lesson` (None: the full task) for the following episodes."""
        if lesson is not None:
            if isinstance(lesson, bool) or not isinstance(lesson, (int, np.integer)) or not 0 <= lesson < len(self.lessons):
                raise ValueError(f"lesson must be None or an integer in 0..{len(self.lessons) - 1}, got {lesson!r}")
            lesson = int(lesson)
        self.lesson = lesson

    @property
    def current_lesson(self) -> Lesson:
        return self.lessons[-1 if self.lesson is None else self.lesson]

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        physics = self.physics
        rng = self.np_random
        lesson = self.current_lesson
        if self.lesson_mix and rng.random() < self.lesson_mix:
            lesson = self.lessons[int(rng.integers(min(self.lesson_mix_from, lesson.index), lesson.index + 1))]
        self._episode_lesson = lesson
        q = physics.home_q + rng.uniform(-1.0, 1.0, len(ACTUATORS)) * self._start_jitter
        q = np.clip(q, physics.joint_range[:, 0], physics.joint_range[:, 1])
        self._support_z = 0.0 if lesson.on_ground else lesson.plane_height_m
        x_lo, x_hi, y_lo, y_hi = lesson.area_m
        for _ in range(1000):  # rejection sampling: the log never starts inside the vehicle
            xy = rng.uniform((x_lo, y_lo), (x_hi, y_hi))
            yaw = rng.uniform(*lesson.yaw_rad)
            if physics.log_clear(xy, yaw, self._support_z):
                break
        else:
            raise RuntimeError(f"lesson {lesson.index}: no log placement clear of the vehicle")
        physics.place(q, xy, yaw, self._support_z, lesson.plane_claw_collision)
        if seed is not None:  # a stream of its own, so perturbations leave the nominal draws alone
            self._perturb_rng = stream_rng(seed, PERTURBATIONS)
        self.perturbation_state = {}
        self.perturbation_values = {}
        for p in self.perturbations:
            self.perturbation_values.update(p.on_reset(self, self._perturb_rng))
        mujoco.mj_forward(physics.model, physics.data)
        # Settle: the servos hold the start pose for n_stack decisions, whose frames fill the stack.
        for k in range(self.n_stack):
            physics.hold(ACTION_REPEAT)
            self._stack[k] = self._frame()
        physics.start()
        self._work_grasp = None
        self._q_grasp = None
        self._time_steps = 0
        self._return = 0.0
        self._reason = ""
        self._held = 0
        self._episode_stats_reset()
        return self._stack.reshape(-1).copy(), self._info(success=False)

    def _episode_stats_reset(self) -> None:
        self._strikes = 0
        self._striking = False
        self._max_strike_impulse = 0.0
        self._roll_pitch_lo = np.full(2, np.inf)
        self._roll_pitch_hi = np.full(2, -np.inf)
        if self.physics.vehicle_free:
            self._track_vehicle()

    def step(self, action):
        physics = self.physics
        if action.__class__ is not np.ndarray or action.dtype is not _FLOAT64:
            action = np.asarray(action, dtype=np.float64)
        for p in self._act_hooks:  # what the machine executes: delayed or noisy commands
            action = p.act(self, action, self._perturb_rng)
        target = np.minimum(np.maximum(action, self._minus_ones), self._ones) * physics.speed_limit  # np.clip(action, -1, 1)
        reason = ""
        trace = [] if self.record_trace else None
        time_step, check = physics.time_step, self._check
        for _ in range(ACTION_REPEAT):
            time_step(target)
            self._time_steps += 1
            if trace is not None:
                trace.append(self._tip_state())
            reason = check()
            if reason:
                break
        if not reason and self._time_steps >= MAX_TIME_STEPS:
            reason = "timeout"
        success = reason == "success"

        reward = 0.0
        if success:
            reward = self.success_reward
            if self.energy:
                reward /= (1.0 + self.energy_q1_q4_J / self.energy_scale_J) ** self.energy_exponent
        elif reason in ("bunk_collision", "limit_force", "unstable"):
            reward = -self._return if self.failure_return == "cancel" else 0.0
        else:
            reward = self._shaping()
        self._return += reward
        self._reason = reason

        if reason != "unstable":
            self._stack[:-1] = self._stack[1:]
            self._stack[-1] = self._frame()
        obs = self._stack.reshape(-1).copy()
        terminated = bool(reason) and reason != "timeout"
        truncated = reason == "timeout"
        info = self._info(success)
        if trace is not None:
            info["trace"] = np.array(trace)
        return obs, float(reward), terminated, truncated, info

    def _track_vehicle(self) -> None:
        rp = np.array(self.physics.vehicle_roll_pitch())
        np.minimum(self._roll_pitch_lo, rp, out=self._roll_pitch_lo)
        np.maximum(self._roll_pitch_hi, rp, out=self._roll_pitch_hi)

    def _tip_state(self) -> np.ndarray:
        """(t, x, y, z, vx, vy, vz) of the boom tip, world frame."""
        state = np.empty(7)
        state[0] = self._time_steps * TIME_STEP_S
        self.physics.tip_state(state[1:])
        return state

    # -- task logic ----------------------------------------------------------------------------
    def _check(self) -> str:
        """Termination reason after a time step, or '' to continue."""
        physics = self.physics
        if physics.unstable():
            return "unstable"
        if physics.vehicle_free:
            self._track_vehicle()
        flags = physics.contact_flags()
        if flags & BUNK:
            return "bunk_collision"
        if flags & BOTH_CLAWS == BOTH_CLAWS and self._work_grasp is None:
            self._work_grasp = physics.work.copy()
            self._q_grasp = physics.data.actuator_length.take(physics.act_ids)
        if flags & STRIKE:
            impulse = physics.normal_force(physics.contacts_with(STRIKE)) * TIME_STEP_S
            strike = impulse > STRIKE_IMPULSE_N_S
            if strike and not self._striking:
                self._strikes += 1
            self._striking = strike
            if impulse > self._max_strike_impulse:  # max(self._max_strike_impulse, impulse)
                self._max_strike_impulse = impulse
        else:  # an impulse of 0, which never exceeds the maximum so far (it starts at 0)
            self._striking = False
        if physics.at_force_limit():
            return "limit_force"
        self._held = self._held + 1 if self.is_grasping(flags) else 0
        if self.is_success():
            return "success"
        return ""

    def is_success(self) -> bool:
        """Whether the grasp has held (`is_grasping`) for the last `GRASP_HOLD_S` (0.2 s)."""
        return self._held >= self._hold_steps

    def is_grasping(self, contact_flags: int | None = None) -> bool:
        """The log is lifted off every support, in contact with both claws, and enclosed by them
        in a closed position (paper, sec. III-D: "lifted from the ground, enclosed by both
        grapple claws in a closed position").

        Precisely, all of:
        1. closed: the grapple is closed so far that the clear gap between the claw tips is
           smaller than the log's diameter (q6 at most `closed_q6_m`, about 0.04 m);
        2. held: at least one tine of each claw touches the log;
        3. lifted: the log's centre is at least `LIFT_MARGIN_M` (0.10 m) above its resting
           height on the current support (ground or lesson plane) and the log touches neither;
        4. enclosed: the log's axis crosses the claws' closing plane (the grapple's y-z plane)
           within the log's length, at an angle of at most 60 deg from its normal, and inside
           the claws' closed envelope: |y| <= 0.25 m and -0.80 m <= z <= -0.20 m in the grapple
           frame.
        Success is this state held for `GRASP_HOLD_S` (0.2 s) of consecutive time steps.
        `contact_flags` are the current contacts' classification, computed when not given.
        """
        physics = self.physics
        if physics.qpos.item(self._q6_qpos) > physics.closed_q6_m:
            return False
        log_pos = physics.log_pos
        if log_pos.item(2) < self._support_z + LOG_RADIUS_M + LIFT_MARGIN_M:
            return False
        if contact_flags is None:
            contact_flags = physics.contacts()[0]
        if contact_flags & LOG_SUPPORT or contact_flags & BOTH_CLAWS != BOTH_CLAWS:
            return False
        return self.is_enclosed()

    def is_enclosed(self) -> bool:
        """Condition 4 of `is_grasping`: the log's axis crosses the claws' closing plane within the
        log's length, at most 60 deg from its normal, inside the closed envelope (a grip deep in
        the claws, not in their tips)."""
        physics = self.physics
        d = physics.data
        log_pos = physics.log_pos
        rot = d.xmat[physics.grapple_body].reshape(3, 3)
        origin = d.xpos[physics.grapple_body]
        axis = d.xmat[physics.log_body].reshape(3, 3)[:, 0]
        cos = float(axis @ rot[:, 0])
        if abs(cos) < ENCLOSE_MIN_COS:
            return False
        t = float((origin - log_pos) @ rot[:, 0]) / cos
        if abs(t) > self.log_length_m / 2:
            return False
        p = rot.T @ (log_pos + t * axis - origin)
        return abs(p[1]) <= ENCLOSE_HALF_WIDTH_M and ENCLOSE_Z_M[0] <= p[2] <= ENCLOSE_Z_M[1]

    def _shaping(self) -> float:
        physics = self.physics
        q4 = physics.qpos.item(self._q4_qpos)
        lo, hi = self._q4_inside
        if q4 <= lo or q4 >= hi:
            return 0.0
        if physics.yaw_error() > ORIENT_TOL_RAD:
            return 0.0
        dist = physics.grasp_distance()
        prox = 0.5 * (math.exp(-dist / SHAPING_LENGTHS_M[0]) + math.exp(-dist / SHAPING_LENGTHS_M[1]))
        slow = 1.0 - min(abs(physics.qvel.item(self._q4_dof)) / physics.speed_limit.item(3), 1.0)
        return self.shaping_weight * prox * (1.0 + slow) / 2.0

    # -- observation and info ------------------------------------------------------------------
    def _frame(self) -> np.ndarray | list[float]:
        """The newest frame, as the stack stores it: a float32 array, or, nominal (no
        perturbations, a fixed vehicle), its 30 values as floats, which the stack's float32 row
        rounds as `astype(np.float32)` would."""
        physics = self.physics
        if self.perturbations or not physics.plain_sense:
            frame = self._sensed_frame()
            for p in self._deliver_hooks:  # what reaches the agent: late or dropped frames
                frame = p.deliver(self, frame, self._perturb_rng)
            return frame.astype(np.float32)
        # The same numbers as `_sensed_frame`'s, from the same IEEE operations on plain floats.
        values = physics.sense_list()
        lx, ly, lz, w, x, y, z = values[:7]
        tx, ty, tz, gx0, gx1 = values[25:]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))  # quat_yaw((w, x, y, z))
        delta = 2.0 * (math.atan2(gx1, gx0) - yaw)
        values[25:] = (tx - lx, ty - ly, tz - lz - physics.kinematics.hang_m, math.sin(delta), math.cos(delta))
        return values

    def _sensed_frame(self) -> np.ndarray:
        """The frame in float64, through `CranePhysics.sense` and the perturbations' `observe`."""
        frame = np.empty(FRAME_SIZE)
        tip, gx = self.physics.sense(frame)
        for p in self.perturbations:
            p.observe(self, frame, self._perturb_rng)
        # Derived features, from the observed (possibly perturbed) log pose.
        frame[OBS_TIP_TO_GOAL] = tip - frame[OBS_LOG_POS]
        frame[27] -= self.kinematics.hang_m
        delta = 2.0 * (math.atan2(gx[1], gx[0]) - quat_yaw(frame[OBS_LOG_QUAT]))
        frame[28] = math.sin(delta)
        frame[29] = math.cos(delta)
        return frame

    @property
    def energy_J(self) -> np.ndarray:
        """Work of each actuator q1..q6 up to grasp initiation (or so far, before it)."""
        return (self.physics.work if self._work_grasp is None else self._work_grasp).copy()

    @property
    def energy_q1_q4_J(self) -> float:
        return float(self.energy_J[:4].sum())

    @property
    def cycle_time_s(self) -> float:
        return self._time_steps * TIME_STEP_S

    def _info(self, success: bool) -> dict[str, Any]:
        physics = self.physics
        tip = np.empty(7)  # self._tip_state()
        tip[0] = t = self._time_steps * TIME_STEP_S
        physics.tip_state(tip[1:])
        work = physics.work
        energy = (work if self._work_grasp is None else self._work_grasp).copy()  # self.energy_J
        e = energy.tolist()
        episode_lesson = self._episode_lesson
        current_lesson = self.lessons[-1 if self.lesson is None else self.lesson]  # self.current_lesson
        info = {
            "success": success,
            "is_success": success,  # the key SB3's Monitor and EvalCallback read
            "termination": self._reason,
            "cycle_time_s": t,
            "energy_J": energy,
            "energy_q1_q4_J": e[0] + e[1] + e[2] + e[3],  # float(energy[:4].sum()): numpy adds 4 in order
            "energy_total_J": work.copy(),
            "grasp_initiated": self._work_grasp is not None,
            "grasp_q": self._q_grasp,  # q1..q6 at grasp initiation (both claws first on the log), or None
            "boom_tip_pos_m": tip[1:4],
            "boom_tip_vel_m_s": tip[4:7],
            "lesson": self.lesson if episode_lesson is current_lesson else episode_lesson.index,
            "plane_height_m": episode_lesson.plane_height_m,
            "ground_strikes": self._strikes,
            "max_strike_impulse_N_s": self._max_strike_impulse,
        }
        if physics.vehicle_free:
            info["vehicle_roll_amplitude_deg"] = float(np.degrees(self._roll_pitch_hi[0] - self._roll_pitch_lo[0]) / 2)
            info["vehicle_pitch_amplitude_deg"] = float(np.degrees(self._roll_pitch_hi[1] - self._roll_pitch_lo[1]) / 2)
        return info

    # -- rendering -----------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from cranebench.scene import camera, scene_option

            self._renderer = mujoco.Renderer(self.model, self._height, self._width)
            self._camera, self._scene_option = camera(), scene_option()
        self._renderer.update_scene(self.data, self._camera, self._scene_option)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
