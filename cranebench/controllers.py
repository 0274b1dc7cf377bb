"""Classical controllers that act from the same observations as a learned policy.

`ScriptedController` is the classical reference: inverse kinematics of the boom tip in stages
(over the log, align the rotator, descend, close, lift), tracked by a speed-limited proportional
law in actuator space. It reads only the newest observation frame, so observation perturbations
reach it exactly as they reach a policy.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cranebench.model import ACTUATORS, CraneKinematics, load_model
from cranebench.observation import (
    ACTION_REPEAT,
    FRAME_SIZE,
    OBS_ACT_FORCE,
    OBS_ACT_POS,
    OBS_LOG_POS,
    OBS_LOG_QUAT,
    quat_yaw,
)
from cranebench.physics import RATE_LIMIT_FRACTION, TIME_STEP_S

# Fixed geometry of the stage machine.
SAFE_TIP_Z_M = 4.85  # boom-tip height that clears the bunk stakes with the grapple hanging
NEAR_XY_M = 1.2  # leave the safe height once this close to the log horizontally
GRASP_RISE_M = 0.05  # grasp centre above the log centre at the bottom of the descent
CLOSE_RISE_M = 0.15  # the grapple rises this much while closing, so the claws do not dig in
LIFT_M = 0.8
RETRY_S = 1.2  # lifting this long without the log rising means a miss: open and try again
RISEN_M = 0.05
POS_TOL = np.array([0.03, 0.015, 0.015, 0.03, 0.05, 0.02])  # actuator tracking tolerance
Q4_PREFERENCE_M = (0.6, 0.9, 0.3, 1.15, 0.0)  # telescope extensions tried in order
OPEN_Q6_M = 0.2
CLEAR_Q1_RAD = 0.5  # slewing angle beyond which the open claws clear the bunk


@dataclass(frozen=True)
class Profile:
    """Timing of the stage machine (estimates, tuned on the nominal task).

    `REFERENCE` is the classical reference of every table: cautious, about 9 s per cycle.
    `FAST` is the demonstrator for demonstration-initialized training (`demo_profile="fast"`):
    it lowers the boom as soon as the grapple clears the bunk, hovers lower without settling, and
    closes until the claws push with 60% of q6's force limit instead of for a fixed time:
    17% shorter cycles at the same success (README, "Scripted profiles").
    """

    hover_m: float = 0.55  # grasp centre above the log while aligning
    settle_s: float = 0.6  # wait at the hover point for the grapple swing to calm
    hover_tol: float = 1.0  # tracking tolerance at the hover point, as a multiple of POS_TOL
    close_s: float = 1.6  # longest close
    close_force: float = 2.0  # end the close once q6 pushes with this fraction of its limit (>1: never)
    gain: float = 2.5  # 1/s, proportional tracking gain near the goal
    decel_margin: float = 0.5  # fraction of the rate-limited deceleration the tracking law plans with
    safe_tip_z_m: float = SAFE_TIP_Z_M  # boom-tip height of the transit until the grapple clears the bunk
    slew_first: bool = False  # in transit, hold q2-q4 where they are until the grapple clears the bunk
    lower_when_clear: bool = False  # in transit, leave the safe height once the grapple clears the bunk
    speed_scale: tuple[float, ...] = (1.0,) * 6  # the tracking law's top speed per actuator, as a fraction of its limit


REFERENCE = Profile()
FAST = Profile(hover_m=0.25, settle_s=0.0, hover_tol=3.0, close_force=0.6, lower_when_clear=True)
# Slewing's work is mostly the kinetic energy given to the crane (none is recovered when it
# brakes), so it falls with the square of the top slewing speed; and the boom's lift to the safe
# height is work that lowering it afterwards does not return, so ECO slews at the start pose's
# height until the grapple clears the bunk (100/100 nominal, 9.7 s, 2.4 kJ against FAST's 13 kJ).
ECO = Profile(hover_m=0.25, settle_s=0.0, hover_tol=3.0, close_force=0.6, lower_when_clear=True,
              speed_scale=(0.3, 1.0, 1.0, 1.0, 1.0, 1.0), safe_tip_z_m=4.5, slew_first=True)
PROFILES = {"reference": REFERENCE, "fast": FAST, "eco": ECO}

TRANSIT, HOVER, DESCEND, CLOSE, LIFT = range(5)


def _half_turn(a: float) -> float:
    """Wrap an angle to [-pi/2, pi/2): the grapple and the log are symmetric under a half turn."""
    return (a + np.pi / 2) % np.pi - np.pi / 2


class ScriptedController:
    """Staged inverse-kinematics controller for one environment.

    `predict(obs)` returns a normalized action in [-1, 1]^6, like an SB3 policy's `predict`.
    Call `reset()` at the start of each episode.
    """

    def __init__(self, model: mujoco.MjModel | None = None, profile: Profile | str = REFERENCE):
        if isinstance(profile, str):
            if profile not in PROFILES:
                raise ValueError(f"unknown scripted profile {profile!r}; valid: {', '.join(PROFILES)}")
            profile = PROFILES[profile]
        self.profile = profile
        self.model = model if model is not None else load_model()
        self.kin = CraneKinematics(self.model)
        ids = [self.model.actuator(a).id for a in ACTUATORS]
        self.speed_limit = self.model.actuator_ctrlrange[ids, 1].copy()
        self.joint_range = np.array([self.model.joint(a).range for a in ACTUATORS])
        dt = TIME_STEP_S
        accel = self.speed_limit * RATE_LIMIT_FRACTION / dt
        self._decel = accel * profile.decel_margin
        self._gain = profile.gain
        self._decision_s = TIME_STEP_S * ACTION_REPEAT
        self.reset()

    def reset(self) -> None:
        self.stage = TRANSIT
        self._stage_time = 0.0
        self._q4 = None
        self._lift_q = None

    def _goal(self, tip: np.ndarray, q: np.ndarray, log_yaw: float, q6: float) -> np.ndarray | None:
        candidates = (self._q4,) + Q4_PREFERENCE_M if self._q4 is not None else Q4_PREFERENCE_M
        for q4 in candidates:
            q123 = self.kin.boom_tip_ik(tip, q4)
            if q123 is None:
                continue
            goal = np.array([*q123, q4, 0.0, q6])
            if np.all(goal[1:3] >= self.joint_range[1:3, 0] + 0.01) and np.all(goal[1:3] <= self.joint_range[1:3, 1] - 0.01):
                self._q4 = q4
                break
        else:
            return None
        # Grapple yaw = pillar yaw + q1 + q5; match the log's axis modulo a half turn.
        want = _half_turn(log_yaw - self.kin.pillar_yaw - goal[0] - q[4]) + q[4]
        lo, hi = self.joint_range[4]
        if want > hi - 0.05:
            want -= np.pi
        elif want < lo + 0.05:
            want += np.pi
        goal[4] = want
        return goal

    def _track(self, q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        err = goal - q
        speed = np.minimum(self._gain * np.abs(err), np.sqrt(2 * self._decel * np.abs(err)))
        cap = np.asarray(self.profile.speed_scale)
        return np.clip(np.sign(err) * speed / self.speed_limit, -cap, cap)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        frame = np.asarray(obs, dtype=np.float64).reshape(-1)[-FRAME_SIZE:]
        log = frame[OBS_LOG_POS]
        quat = frame[OBS_LOG_QUAT]
        log_yaw = quat_yaw(quat)
        q = frame[OBS_ACT_POS]
        hang = self.kin.hang_m
        self._stage_time += self._decision_s

        # Keep the claws in until the grapple is clear of the bunk stakes.
        clear = abs(q[0]) > CLEAR_Q1_RAD
        if self.stage == LIFT:
            goal = self._lift_q
        else:
            if self.stage == TRANSIT:
                hover_z = log[2] + hang + self.profile.hover_m
                safe_z = hover_z if self.profile.lower_when_clear and clear else max(self.profile.safe_tip_z_m, hover_z)
                tip = np.array([log[0], log[1], safe_z])
            elif self.stage == HOVER:
                tip = np.array([log[0], log[1], log[2] + hang + self.profile.hover_m])
            elif self.stage == DESCEND:
                tip = np.array([log[0], log[1], log[2] + hang + GRASP_RISE_M])
            else:  # CLOSE: hold the descent point, rising slowly
                tip = self._close_tip + (0.0, 0.0, CLOSE_RISE_M * min(self._stage_time / self.profile.close_s, 1.0))
            q6 = 0.0 if self.stage == CLOSE or not clear else OPEN_Q6_M
            goal = self._goal(tip, q, log_yaw, q6)
            if goal is None:  # out of reach: hold still rather than chase an impossible pose
                return np.zeros(len(ACTUATORS), dtype=np.float32)
            if self.stage == TRANSIT and self.profile.slew_first and not clear:
                goal[1:4] = q[1:4]  # lifting the boom is work; lowering it later is free
            if self.stage == CLOSE:
                goal[4] = self._close_q[4]
        err = np.abs(goal - q)[:5]
        reached = np.all(err <= POS_TOL[:5])

        if self.stage == LIFT:
            if self._stage_time >= RETRY_S and log[2] < self._log_z0 + RISEN_M:
                self._advance(HOVER)
        elif self.stage == TRANSIT:
            rel = log[:2] - self.kin.pillar_pos[:2]
            q1_err = abs(goal[0] - q[0])
            if q1_err * np.hypot(*rel) < NEAR_XY_M and abs(goal[3] - q[3]) < 0.3:
                self._advance(HOVER)
        elif self.stage == HOVER:
            if np.all(err <= self.profile.hover_tol * POS_TOL[:5]) and q[5] > OPEN_Q6_M - 0.03:
                if self._stage_time >= self.profile.settle_s:
                    self._advance(DESCEND)
            else:
                self._stage_time = 0.0
        elif self.stage == DESCEND:
            if reached:
                self._close_q = goal.copy()
                self._close_tip = tip.copy()
                self._log_z0 = float(log[2])
                self._advance(CLOSE)
        elif self.stage == CLOSE:
            clamped = abs(frame[OBS_ACT_FORCE][5]) >= self.profile.close_force
            if q[5] <= 0.01 or clamped or self._stage_time >= self.profile.close_s:
                tip = np.array([log[0], log[1], log[2] + hang + LIFT_M])
                lift = self._goal(tip, q, log_yaw, 0.0)
                self._lift_q = lift if lift is not None else q.copy()
                self._lift_q[4] = q[4]
                self._lift_q[5] = 0.0
                self._advance(LIFT)
        return self._track(q, goal).astype(np.float32)

    def _advance(self, stage: int) -> None:
        self.stage = stage
        self._stage_time = 0.0


class RandomController:
    """Uniform random actions from a seeded generator: the floor of every table."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, len(ACTUATORS)).astype(np.float32)
