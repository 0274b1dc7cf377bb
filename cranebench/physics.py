"""The forwarder crane's physics: the compiled model, named handles, actuation, energy and contacts.

`CranePhysics` is the half of the grasping env that knows MuJoCo (dm_control's `Physics`): it
compiles the scene with the perturbations' structural edits, calibrates what the task needs from
the model itself (home pose, closed-claw opening, the servos' static offsets), advances one 20 ms
time step under flow-limited hydraulic motors while metering their work, and classifies contacts.
The task (`cranebench.env.CraneGraspEnv`) reads the crane only through it. A time step's substeps
run in C (`cranebench/_substeps.c`) where the install built it, else in Python: the same
trajectories bit for bit (tests/test_substeps.py).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import warnings
from operator import itemgetter, mul
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np

from cranebench.model import (
    ACTUATORS,
    CRANE_ROOT,
    LOG_BODY,
    LOG_RADIUS_M,
    SCENE_XML,
    VEHICLE_BODY,
    CraneKinematics,
    coupled_dofs,
    subtree_bodies,
)

TIME_STEP_S = 0.02  # control time step (paper, sec. III-C)
RATE_LIMIT_FRACTION = 1 / 30  # max change of a target speed per time step (paper, sec. III-C)
# Home pose: the grapple above the load bunk (paper, sec. III-B), between its mid and rear
# bolsters so the open claws clear the stakes, high enough to swing out above them (estimate).
HOME_TIP_M = np.array([-4.4, 0.0, 5.2])
HOME_Q4_M = 0.1
HOME_Q6_M = 0.12  # claws half open, as an operator carries the grapple
# Servo targets start offset by the static load, so the crane holds a sampled pose; the offsets
# are measured once, after this long a settling at the home pose.
CALIBRATION_SETTLE_S = 1.5
# Time steps whose metered power may wait before it is added to `CranePhysics.work` (the env
# reads it once per decision, every ACTION_REPEAT = 2 time steps).
PENDING_TIME_STEPS = 4
FORCE_SATURATION = 0.99  # fraction of the force limit that counts as maximum force
LIMIT_TOL = 0.005  # rad or m from a range limit counts as at the limit

# Bit flags of a contact's geom pair (see `CranePhysics.contacts`).
BUNK, STRIKE, LOG_CLAW_R, LOG_CLAW_L, LOG_SUPPORT = 1, 2, 4, 8, 16
BOTH_CLAWS = LOG_CLAW_R | LOG_CLAW_L
_OBJ_SITE = int(mujoco.mjtObj.mjOBJ_SITE)


try:
    from cranebench import _substeps  # built by setup.py where a compiler is found
except ImportError:  # not built: `CranePhysics` runs its substep loop in Python
    _substeps = None
_run = None if _substeps is None else _substeps.run  # what `time_step` calls (the env benchmark times it)


@functools.cache
def native_step_address() -> int | None:
    """The address of `mj_step` in the MuJoCo library that the bindings loaded, for the substep
    loop in C (`cranebench._substeps`), or None where that loop was not built (no C compiler at
    install) or the library is not found loaded under the bindings' folder (then the loop runs in
    Python, with the same results)."""
    if _substeps is None:
        return None
    source = Path(__file__).resolve().parent / "_substeps.c"
    built = getattr(_substeps, "SOURCE_SHA256", "")
    if not source.exists() or hashlib.sha256(source.read_bytes()).hexdigest() != built:
        warnings.warn(f"{_substeps.__file__} was built from another {source.name} than the one beside it "
                      "(reinstall the package to rebuild it); the env runs its substep loop in Python", stacklevel=2)
        return None
    noload = getattr(os, "RTLD_NOLOAD", None)
    if noload is None:  # no way to ask for the library already loaded (Windows)
        return None
    folder = Path(mujoco.__file__).resolve().parent
    for path in sorted(folder.glob("libmujoco.so*")) + sorted(folder.glob("libmujoco*.dylib")):
        try:
            lib = ctypes.CDLL(str(path), mode=noload | getattr(os, "RTLD_NOW", 0))
        except OSError:  # not loaded: not the bindings' library
            continue
        lib.mj_version.restype = ctypes.c_int
        if lib.mj_version() != mujoco.mj_version():
            continue
        return ctypes.cast(lib.mj_step, ctypes.c_void_p).value
    return None


def over_speed_bound(inv_limit: float) -> float:
    """The largest float `b` with `b * inv_limit <= 1.0` in floating point (`inv_limit` > 0): a
    speed `v` has `v * inv_limit > 1.0` exactly when `v > b` (the product is monotone in `v`),
    and `v * inv_limit < -1.0` exactly when `v < -b` (rounding is symmetric)."""
    if not 0.0 < inv_limit < math.inf:
        raise ValueError(f"the inverse of a flow limit must be positive and finite, got {inv_limit}")
    b = 1.0 / inv_limit
    while b * inv_limit > 1.0:
        b = math.nextafter(b, -math.inf)
    while math.nextafter(b, math.inf) * inv_limit <= 1.0:
        b = math.nextafter(b, math.inf)
    return b


class CranePhysics:
    """The crane, the vehicle, the log and the curriculum plane, simulated by MuJoCo.

    `perturbations` edit the spec before it is compiled; `calibrate()` must be called after they
    have changed the compiled model (`Perturbation.apply`), since the servo offsets and the
    physical limits depend on it.
    """

    def __init__(self, log_length_m: float = 3.0, xml_path: str | Path = SCENE_XML, perturbations: Sequence = ()):
        spec = mujoco.MjSpec.from_file(str(xml_path))
        spec.geom("log").size[1] = log_length_m / 2
        for p in perturbations:
            p.edit_spec(spec)
        self.model = m = spec.compile()
        self.data = mujoco.MjData(m)
        # Views into the MjData buffers (allocated once with `data`), read every substep: an
        # attribute lookup through the bindings costs as much as the arithmetic on six numbers.
        # `qpos`, `qvel`, `log_pos` and `tip_pos` are the task's (read them, never rebind them).
        d = self.data
        self._force, self._velocity, self.qvel = d.actuator_force, d.actuator_velocity, d.qvel
        self._length, self.qpos, self._ctrl, self._act = d.actuator_length, d.qpos, d.ctrl, d.act
        self._xpos, self._xquat, self._xmat, self._site_xpos = d.xpos, d.xquat, d.xmat, d.site_xpos
        self.log_length_m = float(2 * m.geom("log").size[1])  # a perturbation may change it
        self.substeps = int(round(TIME_STEP_S / m.opt.timestep))
        self.kinematics = CraneKinematics(m)

        self.act_ids = np.array([m.actuator(a).id for a in ACTUATORS])
        self.joint_qpos = np.array([m.jnt_qposadr[m.actuator(a).trnid[0]] for a in ACTUATORS])
        self.act_dofs = np.array([m.jnt_dofadr[m.actuator(a).trnid[0]] for a in ACTUATORS])
        self.speed_limit = m.actuator_ctrlrange[self.act_ids, 1].copy()
        self.force_limit = m.actuator_forcerange[self.act_ids, 1].copy()
        self.joint_range = np.array([m.joint(a).range for a in ACTUATORS])
        self.rate = self.speed_limit * RATE_LIMIT_FRACTION
        self._limit_lo = self.joint_range[:3, 0] + LIMIT_TOL
        self._limit_hi = self.joint_range[:3, 1] - LIMIT_TOL
        self._limits = list(zip(self.joint_qpos[:3].tolist(), self.act_ids[:3].tolist(),
                                self._limit_lo.tolist(), self._limit_hi.tolist()))
        self._motor_speeds = itemgetter(*self.act_dofs.tolist())  # qvel (a list) -> q1..q6 speeds
        self._boom_positions = itemgetter(*self.joint_qpos[:3].tolist())  # qpos (a list) -> q1..q3
        self._boom_range = tuple(zip(self._limit_lo.tolist(), self._limit_hi.tolist()))
        self._neg_rate = -self.rate
        self._inv_force_limit = 1.0 / self.force_limit
        self._inv_force_list = self._inv_force_limit.tolist()
        # Flow limit: a dof group moving faster than its motor's limit is slowed as a whole.
        self._speed_groups = [coupled_dofs(m, a) for a in ACTUATORS]
        self._kp = m.actuator_gainprm[self.act_ids, 0].copy()
        self._unit_dofs = np.zeros(m.nv)
        self._mu = np.zeros(m.nv)

        self.log_body = m.body(LOG_BODY).id
        self.log_qpos = m.joint("log").qposadr[0]
        self.log_geom = m.geom("log").id
        self.vehicle_body = m.body(VEHICLE_BODY).id
        self.grapple_body = m.body("grapple").id
        self.tip_site = m.site("boom_tip").id
        self._plane_geom = m.geom("lesson_plane").id
        self._plane_mocap = m.body_mocapid[m.body("lesson_plane").id]
        self._plane_conaffinity = int(m.geom_conaffinity[self._plane_geom])
        self._plane_body = m.body("lesson_plane").id
        # Views of the rows read at every time step (MjData's buffers never move).
        self.log_pos, self._log_quat, self._log_xmat = d.xpos[self.log_body], d.xquat[self.log_body], d.xmat[self.log_body]
        self._grapple_xmat, self.tip_pos = d.xmat[self.grapple_body], d.site_xpos[self.tip_site]
        crane_bodies = subtree_bodies(m, CRANE_ROOT)
        geom_body = m.geom_bodyid
        is_crane = np.isin(geom_body, crane_bodies)
        vehicle_bodies = sorted(set(subtree_bodies(m, VEHICLE_BODY)) - set(crane_bodies))
        self._is_vehicle = np.isin(geom_body, vehicle_bodies)
        is_claw_r = np.isin(geom_body, [m.body("claw_right").id])
        is_claw_l = np.isin(geom_body, [m.body("claw_left").id])
        claw_geoms = np.flatnonzero((is_claw_r | is_claw_l) & (m.geom_contype > 0))
        self.claw_tip_radius_m = float(m.geom_size[claw_geoms, 0].max())  # the tines' capsule radius
        is_striker = is_claw_r | is_claw_l
        is_striker[m.geom("grapple_head_col").id] = True
        is_support = np.zeros(m.ngeom, bool)
        is_support[[m.geom("ground").id, self._plane_geom]] = True
        # One lookup per contact classifies it (bit flags of the geom pair, symmetric).
        is_vc = self._is_vehicle[:, None] & is_crane[None, :]
        is_log = np.zeros(m.ngeom, bool)
        is_log[self.log_geom] = True
        pairs = {BUNK: is_vc, STRIKE: is_striker[:, None] & is_support[None, :],
                 LOG_CLAW_R: is_log[:, None] & is_claw_r[None, :],
                 LOG_CLAW_L: is_log[:, None] & is_claw_l[None, :],
                 LOG_SUPPORT: is_log[:, None] & is_support[None, :]}
        self._pair_flags = np.zeros((m.ngeom, m.ngeom), np.int32)
        for bit, table in pairs.items():
            self._pair_flags |= np.where(table | table.T, bit, 0).astype(np.int32)
        self._pair_table = self._pair_flags.tolist()  # nested lists: a contact's lookup without numpy
        # The claws' collision bits (forwarder.xml): the plane collides with them from a lesson on.
        self._claw_mask = int(np.bitwise_or.reduce(m.geom_contype[is_claw_r | is_claw_l]))
        self.vehicle_free = bool(m.body_jntnum[self.vehicle_body])  # the dynamic-vehicle preset
        self._warnings = self.data.warning.number  # a view of MjData's warning counters
        self._no_warnings = bytes(self._warnings.nbytes)
        self._sequential_act = bool(np.array_equal(self.act_ids, np.arange(m.nu)))  # ctrl[:] is ctrl[act_ids]
        self.plain_sense = not self.vehicle_free and self._sequential_act  # `sense_list` applies

        self.obstacles = self._vehicle_footprints()
        self.home_q = self._home_pose()
        self.closed_q6_m = self._closed_q6()
        self.u = np.zeros(len(ACTUATORS))  # the rate-limited target speeds sent to the servos
        self._work = np.zeros(len(ACTUATORS))  # `work` without the time steps still pending
        # f * v after each substep of the time steps not yet added to `work` (see `work`), and the
        # views `_add_pending_work` takes of it for k pending time steps.
        self._power = np.zeros((PENDING_TIME_STEPS, self.substeps, len(ACTUATORS)))
        self._power_rows = [list(block) for block in self._power]
        self._pending = 0
        energy = np.zeros((PENDING_TIME_STEPS, len(ACTUATORS)))  # each pending time step's work
        self._pending_views = [(self._power[:k], energy[:k], list(energy[:k])) for k in range(PENDING_TIME_STEPS + 1)]
        self._target = np.zeros(len(ACTUATORS))  # the time step's target speeds, read by the loop in C
        self._native = True  # run the substep loop in C where it was built (`native`)
        self.calibrate()

    # -- calibration, from the model itself ----------------------------------------------------
    def calibrate(self) -> None:
        """Quantities that depend on the compiled model as the perturbations left it."""
        m = self.model
        # The physical limits, which a perturbation (actuator weakness) may have lowered; commands,
        # rates and the observed force fraction stay relative to the nominal limits.
        self.flow_limit = m.actuator_ctrlrange[self.act_ids, 1].copy()
        self._inv_flow_limit = 1.0 / self.flow_limit
        # The speed check of every substep: motor k is over its flow limit when v * (1 / limit)
        # exceeds 1 in magnitude, exactly when |v| exceeds the bound below (one per motor, q1..q6).
        bounds = [over_speed_bound(inv) for inv in self._inv_flow_limit.tolist()]
        self._speed_bounds = tuple((b, -b) for b in bounds)
        # Per over-speed motor: (dofs it moves, flow limit, servo gain, actuator id), for `_limit_speed`.
        self._speed_limits = [([int(i) for i in g], fl, kp, a) for g, fl, kp, a in
                              zip(self._speed_groups, self.flow_limit.tolist(), self._kp.tolist(), self.act_ids.tolist())]
        self._dt = float(m.opt.timestep)
        self.force_saturated = FORCE_SATURATION * m.actuator_forcerange[self.act_ids[:3], 1]
        self._saturated = self.force_saturated.tolist()
        self.hold_offset = self._static_offsets()
        self._loop = self._native_loop()

    @property
    def native(self) -> bool:
        """Whether `time_step` runs its substep loop in C (`cranebench._substeps`). Both loops give
        the same trajectories bit for bit; set False to run the Python one (the env benchmark times
        MuJoCo's `mj_step` through it)."""
        return self._loop is not None

    @native.setter
    def native(self, on: bool) -> None:
        if self._pending:  # the Python loop's power not yet added: the C loop adds its own at once
            self._add_pending_work()
        self._native = bool(on)
        self._loop = self._native_loop()

    def _native_loop(self):
        """The C loop's handle over this model and data, or None where it is off or not available."""
        step = native_step_address() if self._native else None
        if step is None or self.model.nu != len(ACTUATORS):
            return None
        m, d = self.model, self.data
        over, under = zip(*self._speed_bounds)
        arrays = (self._force, self._velocity, self.qvel, self._ctrl, self.u, self._target, self._work)
        return _substeps.loop((m, d, arrays), step, m._address, d._address, *(a.ctypes.data for a in arrays),
                              m.nu, m.nv, self.substeps, self._dt, self.act_ids.tolist(), self.act_dofs.tolist(),
                              over, under, self.rate.tolist())

    def _home_pose(self) -> np.ndarray:
        q123 = self.kinematics.boom_tip_ik(HOME_TIP_M, HOME_Q4_M)
        if q123 is None:
            raise RuntimeError("home boom-tip position is out of the crane's reach")
        return np.array([*q123, HOME_Q4_M, 0.0, HOME_Q6_M])

    def _vehicle_footprints(self) -> np.ndarray:
        """Rows (x_lo, x_hi, y_lo, y_hi, z_top) of every vehicle geom's world bounding box."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        mujoco.mj_kinematics(m, d)
        rows = []
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        for g in np.flatnonzero(self._is_vehicle):
            centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            corners = d.geom_xpos[g] + (centre + signs * half) @ d.geom_xmat[g].reshape(3, 3).T
            lo, hi = corners.min(axis=0), corners.max(axis=0)
            rows.append((lo[0], hi[0], lo[1], hi[1], hi[2]))
        return np.array(rows)

    def log_clear(self, xy: np.ndarray, yaw: float, support_z: float) -> bool:
        """Whether a log placed at `xy`, `yaw` on a support at `support_z` is clear of the vehicle."""
        tall = self.obstacles[self.obstacles[:, 4] > support_z - 0.01]
        if not len(tall):
            return True
        t = np.linspace(-0.5, 0.5, 13)[:, None] * self.log_length_m
        pts = xy + t * (np.cos(yaw), np.sin(yaw))
        pad = LOG_RADIUS_M + 0.05
        inside = ((pts[:, None, 0] > tall[None, :, 0] - pad) & (pts[:, None, 0] < tall[None, :, 1] + pad)
                  & (pts[:, None, 1] > tall[None, :, 2] - pad) & (pts[:, None, 1] < tall[None, :, 3] + pad))
        return not inside.any()

    def claw_tip_gap_m(self, q6: float) -> float:
        """Clear gap between the two claws' tips, in their closing plane, at grapple opening q6."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q = self.home_q.copy()
        q[5] = q6
        self.kinematics.set_pose(d, q)
        mujoco.mj_kinematics(m, d)
        rot = d.xmat[self.grapple_body].reshape(3, 3)
        diff = rot.T @ (d.site("claw_right_tip").xpos - d.site("claw_left_tip").xpos)
        return float(np.hypot(diff[1], diff[2]) - 2 * self.claw_tip_radius_m)

    def _closed_q6(self) -> float:
        """The grapple opening at which the claw tips' gap equals the log diameter."""
        grid = np.linspace(0.0, self.joint_range[5, 1], 201)
        gaps = np.array([self.claw_tip_gap_m(q6) for q6 in grid])
        k = int(np.argmin(gaps))  # the tips cross when fully shut: use the opening branch
        return float(np.interp(2 * LOG_RADIUS_M, gaps[k:], grid[k:]))

    def _static_offsets(self) -> np.ndarray:
        """Servo target minus position (rad or m) at which each motor holds the home pose under load.

        A position servo sags until its error carries the load; starting each episode's targets
        offset by this keeps the sampled start pose instead of dropping from it.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.kinematics.set_pose(d, self.home_q)
        d.act[self.act_ids] = self.home_q
        d.qpos[self.log_qpos:self.log_qpos + 3] = (0.0, 40.0, LOG_RADIUS_M)  # out of the way
        d.mocap_pos[self._plane_mocap] = (0.0, 0.0, -1.0)
        mujoco.mj_forward(m, d)
        for _ in range(int(round(CALIBRATION_SETTLE_S / m.opt.timestep))):
            mujoco.mj_step(m, d)
        return d.act[self.act_ids] - d.actuator_length[self.act_ids]

    def grapple_start(self) -> tuple[np.ndarray, float]:
        """The grasp centre (world, m) and the grapple's yaw (rad, modulo a half turn) at home."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.kinematics.set_pose(d, self.home_q)
        mujoco.mj_kinematics(m, d)
        centre = d.site("grapple_center").xpos.copy()
        g_yaw = float(np.arctan2(d.xmat[self.grapple_body][3], d.xmat[self.grapple_body][0]))
        return centre, (g_yaw + np.pi / 2) % np.pi - np.pi / 2

    # -- an episode ----------------------------------------------------------------------------
    def place(self, q: np.ndarray, log_xy: np.ndarray, log_yaw: float, support_z: float,
              plane_claws: bool) -> None:
        """Reset to crane pose `q` (servos holding it) with the log on a support at `support_z`
        (0: the ground, the curriculum plane out of the way; claws colliding with the plane if
        `plane_claws`)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.kinematics.set_pose(d, q)
        if support_z <= 0.0:
            d.mocap_pos[self._plane_mocap] = (0.0, 0.0, -1.0)
            conaffinity = self._plane_conaffinity
        else:
            d.mocap_pos[self._plane_mocap] = (0.0, 0.0, support_z)
            conaffinity = self._plane_conaffinity | (self._claw_mask if plane_claws else 0)
        # MuJoCo's broad phase first filters body pairs by the bodies' compiled contype and
        # conaffinity (the OR of their geoms'), so the plane's body must change with its geom:
        # with the geom's alone, the claws passed through the plane in every lesson.
        m.geom_conaffinity[self._plane_geom] = conaffinity
        m.body_conaffinity[self._plane_body] = conaffinity
        a = self.log_qpos
        d.qpos[a:a + 3] = (log_xy[0], log_xy[1], support_z + LOG_RADIUS_M)
        d.qpos[a + 3:a + 7] = (np.cos(log_yaw / 2), 0.0, 0.0, np.sin(log_yaw / 2))
        d.act[self.act_ids] = q + self.hold_offset
        mujoco.mj_forward(m, d)

    def hold(self, time_steps: int) -> None:
        """Let the servos hold their targets for `time_steps` 20 ms time steps."""
        for _ in range(time_steps * self.substeps):
            mujoco.mj_step(self.model, self.data)

    def start(self) -> None:
        """Start the episode's clock and meters here."""
        self.data.time = 0.0
        self.u[:] = 0.0
        self._pending = 0
        self._work[:] = 0.0

    @property
    def work(self) -> np.ndarray:
        """Positive work (J) of each motor since `start` (the same array at every read).

        Each time step adds `max(f * v, 0)` of every substep, summed in order, times the substep.
        The time steps' power waits in `_power` until `work` is read (or PENDING_TIME_STEPS are
        pending), and is then added time step by time step, in order: the same numbers as adding
        each time step's at its end, from one numpy call per operation for all the pending ones.
        """
        if self._pending:
            self._add_pending_work()
        return self._work

    def _add_pending_work(self) -> None:
        power, energy, steps = self._pending_views[self._pending]
        self._pending = 0
        np.maximum(power, 0.0, out=power)
        np.add.reduce(power, 1, None, energy)  # (time steps, motors): power.sum(axis=0) of each, substeps in order
        energy *= self._dt
        work = self._work
        for step in steps:  # time step by time step, as each would have added its own
            work += step

    def time_step(self, target: np.ndarray) -> None:
        """Advance one 20 ms time step toward motor target speeds `target` (rad/s or m/s).

        The target sent to each servo moves toward `target` by at most 1/30 of its speed limit;
        each motor's positive mechanical power `f * v` is integrated over every substep (no
        recuperation) into `work`; a motor faster than its flow limit after a substep is slowed
        to it (`_limit_speed`). The substeps run in C (`native`) or, the same, in Python.
        """
        loop = self._loop
        if loop is not None:  # what follows, in C (`cranebench/_substeps.c`), its work added at once
            self._target[:] = target
            n, run = self.substeps, _run
            k = run(loop, 0)
            while k < n:  # substep k left a motor over its flow limit
                self._limit_speed(self._motor_speeds(self.qvel.tolist()))
                k = run(loop, k + 1)
            return
        m, d = self.model, self.data
        u = self.u
        step = target - u
        np.minimum(np.maximum(step, self._neg_rate, out=step), self.rate, out=step)
        u += step
        if self._sequential_act:
            self._ctrl[:] = u
        else:
            self._ctrl[self.act_ids] = u
        # The substep loop is the env's innermost: one numpy call and one list per substep.
        force, velocity, qvel, speeds, multiply = self._force, self._velocity, self.qvel, self._motor_speeds, np.multiply
        (a0, b0), (a1, b1), (a2, b2), (a3, b3), (a4, b4), (a5, b5) = self._speed_bounds
        step = mujoco.mj_step  # looked up per call: benchmarks/env_throughput.py times it
        for row in self._power_rows[self._pending]:  # f * v after each substep, for `work`
            step(m, d)
            multiply(force, velocity, row)
            v = v0, v1, v2, v3, v4, v5 = speeds(qvel.tolist())
            if (v0 > a0 or v0 < b0 or v1 > a1 or v1 < b1 or v2 > a2 or v2 < b2
                    or v3 > a3 or v3 < b3 or v4 > a4 or v4 < b4 or v5 > a5 or v5 < b5):
                self._limit_speed(v)
        self._pending += 1
        if self._pending == PENDING_TIME_STEPS:
            self._add_pending_work()

    def _limit_speed(self, v: Sequence[float]) -> None:
        """A hydraulic motor is flow-limited: slow each over-speed motor (speeds `v` of q1..q6),
        and what its loop or linkage moves with it, to its speed limit (the excess kinetic energy
        is throttled away)."""
        m, d = self.model, self.data
        qvel, act, u, mu, dt = self.qvel, self._act, self._unit_dofs, self._mu, self._dt
        for vk, (group, limit, kp, a) in zip(v, self._speed_limits):
            if not abs(vk) > limit:
                continue
            # Element by element in floats, the same operations as on the group's arrays.
            per_unit = [qvel.item(i) / vk for i in group]  # the loop's motion per unit motor speed
            u.fill(0.0)
            for i, x in zip(group, per_unit):
                u[i] = x
            mujoco.mj_mulM(m, d, mu, u)
            inertia = float(u @ mu)  # effective inertia (kg or kg m^2) at the motor
            excess = vk - (1.0 if vk > 0 else -1.0) * limit
            for i, x in zip(group, per_unit):
                qvel[i] = qvel.item(i) - excess * x
            # Anti-windup: pull the servo target back by what the excess force, which the flow
            # limit did not let through, would have needed, so the servo presses on no harder
            # than the limited speed requires instead of winding up its error.
            act[a] = act.item(a) - inertia * excess / (dt * kp)

    # -- reading the state ---------------------------------------------------------------------
    def unstable(self) -> bool:
        """MuJoCo warned (and reset after a non-finite acceleration, for example)."""
        return self._warnings.tobytes() != self._no_warnings

    def contacts(self) -> tuple[int, np.ndarray]:
        """The OR of the current contacts' pair flags, and each contact's flags."""
        table = self._pair_table
        pair = [table[a][b] for a, b in self.data.contact.geom.tolist()]
        flags = 0
        for bits in pair:
            flags |= bits
        return flags, np.array(pair, np.int32)

    def contact_flags(self) -> int:
        """The OR of the current contacts' pair flags: `contacts()[0]`, without the per-contact array."""
        table = self._pair_table
        flags = 0
        for a, b in self.data.contact.geom.tolist():
            flags |= table[a][b]
        return flags

    def contacts_with(self, bit: int) -> list[int]:
        """Indices of the current contacts whose pair flags include `bit`."""
        table = self._pair_table
        return [i for i, (a, b) in enumerate(self.data.contact.geom.tolist()) if table[a][b] & bit]

    def normal_force(self, contacts: np.ndarray) -> float:
        """Summed normal force (N) of the contacts with indices `contacts`."""
        f = np.empty(6)
        total = 0.0
        for i in contacts:
            mujoco.mj_contactForce(self.model, self.data, int(i), f)
            total += f[0]
        return total

    def at_force_limit(self) -> bool:
        """A boom motor q1-q3 at a range limit presses with maximum force."""
        q1, q2, q3 = self._boom_positions(self.qpos.tolist())
        (lo1, hi1), (lo2, hi2), (lo3, hi3) = self._boom_range
        if lo1 < q1 < hi1 and lo2 < q2 < hi2 and lo3 < q3 < hi3:  # none at a range limit
            return False
        force = self._force
        for q, (j, a, lo, hi), saturated in zip((q1, q2, q3), self._limits, self._saturated):
            if (q <= lo or q >= hi) and abs(force.item(a)) >= saturated:
                return True
        return False

    def vehicle_roll_pitch(self) -> tuple[float, float]:
        """Roll and pitch (rad) of the vehicle body."""
        w, x, y, z = self.data.xquat[self.vehicle_body]
        roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = np.arcsin(min(max(2 * (w * y - z * x), -1.0), 1.0))  # np.clip's value, without its overhead
        return roll, pitch

    def tip_state(self, out: np.ndarray | None = None) -> np.ndarray:
        """(x, y, z, vx, vy, vz) of the boom tip, world frame (into `out`, 6 contiguous floats, if given)."""
        vel = np.empty(6) if out is None else out
        mujoco.mj_objectVelocity(self.model, self.data, _OBJ_SITE, self.tip_site, vel, 0)
        vel[:3] = self.tip_pos
        return vel

    def sense(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fill the sensed columns 0-24 of an observation frame (see `cranebench.observation`);
        return the boom tip and the grapple's x axis in the vehicle frame, for derived features."""
        ids = self.act_ids
        xpos, xquat, xmat, site_xpos = self._xpos, self._xquat, self._xmat, self._site_xpos
        if self.vehicle_free:  # the vehicle frame moves: express the log in it
            vpos = xpos[self.vehicle_body]
            vrot = xmat[self.vehicle_body].reshape(3, 3)
            frame[0:3] = vrot.T @ (xpos[self.log_body] - vpos)
            vq = xquat[self.vehicle_body]
            mujoco.mju_mulQuat(frame[3:7], np.array([vq[0], -vq[1], -vq[2], -vq[3]]), xquat[self.log_body])
            tip = vrot.T @ (site_xpos[self.tip_site] - vpos)
            gx = vrot.T @ xmat[self.grapple_body][0:9:3]
        else:  # the fixed vehicle's frame is the world frame (a test keeps them equal)
            frame[0:3] = xpos[self.log_body]
            frame[3:7] = xquat[self.log_body]
            tip = site_xpos[self.tip_site]
            gx = xmat[self.grapple_body][0:9:3]
        if frame[3] < 0:
            frame[3:7] *= -1.0
        if self._sequential_act:
            frame[7:13] = self._length
            frame[13:19] = self._velocity
            np.multiply(self._force, self._inv_force_limit, out=frame[19:25])
        else:
            frame[7:13] = self._length.take(ids)
            frame[13:19] = self._velocity.take(ids)
            frame[19:25] = self._force.take(ids) * self._inv_force_limit
        return tip, gx

    def sense_list(self) -> list[float]:
        """`sense` in plain floats, where `plain_sense` (a fixed vehicle, actuators in order): the
        sensed columns 0-24, then the boom tip (3) and the grapple's x axis (its x and y)."""
        xmat = self._grapple_xmat
        quat = self._log_quat.tolist()
        if quat[0] < 0:
            quat = [-c for c in quat]  # x * -1.0 is -x, bit for bit
        return [*self.log_pos.tolist(), *quat, *self._length.tolist(), *self._velocity.tolist(),
                *map(mul, self._force.tolist(), self._inv_force_list), *self.tip_pos.tolist(), xmat.item(0), xmat.item(3)]

    def grasp_distance(self) -> float:
        """Distance (m) from the hanging grapple's grasp centre (the boom tip less the hang) to the
        log's centre: what the task's proximity shaping and the training potentials measure."""
        x, y, z = self.log_pos.tolist()
        return math.dist(self.tip_pos.tolist(), (x, y, z + self.kinematics.hang_m))

    def yaw_error(self) -> float:
        """Angle (rad, 0..pi/2) between the grapple's x axis and the log's axis in the horizontal plane."""
        grapple, log = self._grapple_xmat, self._log_xmat
        g0, g1, l0, l1 = grapple.item(0), grapple.item(3), log.item(0), log.item(3)
        ang = abs(math.atan2(g0 * l1 - g1 * l0, g0 * l0 + g1 * l1))
        return min(ang, math.pi - ang)

