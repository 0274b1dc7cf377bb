"""Perturbations of the grasping task: a registry of kinds, and named presets as TOML data.

A perturbation changes the in-memory model (`edit_spec` before compilation, `apply` after, with
`restore` putting the stored defaults back), draws per-episode values at reset from its own
generator, and may corrupt observations. It never edits XML on disk.

Per-episode draws come from a generator derived from the episode's reset seed, separate from
the environment's own stream, so a nominal and a perturbed run with the same seeds share every
log placement and initial state (common random numbers).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np

from cranebench.model import (
    ACTUATORS,
    CRANE_ROOT,
    LOG_RADIUS_M,
    VEHICLE_BODY,
    subtree_bodies,
)
from cranebench.observation import COLUMN_NAMES, OBS_LOG_POS, OBS_LOG_QUAT
from cranebench.settings import coerce, split_pair, type_name

# Presets live in the top-level perturbations/ folder; one in the working directory comes first,
# so users can add their own next to their results.
PACKAGE_PRESETS_DIR = Path(__file__).resolve().parent.parent / "perturbations"


def preset_dirs(directory: Path | None = None) -> list[Path]:
    if directory is not None:
        return [Path(directory)]
    local = Path.cwd() / "perturbations"
    dirs = [local] if local.is_dir() and local.resolve() != PACKAGE_PRESETS_DIR else []
    return dirs + [PACKAGE_PRESETS_DIR]


class PerturbationError(ValueError):
    """A perturbation name, parameter or preset file is invalid; the message says what is valid."""


@dataclass(frozen=True)
class Perturbation:
    """Base class. Subclasses are frozen dataclasses whose fields are the kind's parameters."""

    kind: ClassVar[str] = ""
    summary: ClassVar[str] = ""

    def validate(self) -> None:
        """Raise PerturbationError for invalid parameter values."""

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Structural changes, made to the spec before it is compiled."""

    def apply(self, env) -> None:
        """Change the compiled in-memory model; keep what `restore` needs."""

    def restore(self, env) -> None:
        """Put back what `apply` changed."""

    def on_reset(self, env, rng: np.random.Generator) -> dict[str, float]:
        """Per-episode draws and state changes after the nominal reset; returns recorded values."""
        return {}

    def observe(self, env, frame: np.ndarray, rng: np.random.Generator) -> None:
        """Corrupt one observation frame in place (the sensor reading, before derived features)."""

    # Two optional hooks, defined only by the kinds that need them (the env calls only those):
    #   act(env, action, rng) -> action: the command the machine executes, at every decision;
    #   deliver(env, frame, rng) -> frame: the complete frame that reaches the agent.
    # State that lives for an episode goes in `env.perturbation_state`, what `apply` changed in
    # `env.perturbation_saved[id(self)]`: one instance may serve several envs.

    def params(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def spec_string(self) -> str:
        args = ",".join(f"{k}={v}" for k, v in self.params().items())
        return f"{self.kind}:{args}" if args else self.kind


def _positive(name: str, value: float, allow_zero: bool = True) -> None:
    if not (value >= 0 if allow_zero else value > 0) or not math.isfinite(value):
        bound = ">= 0" if allow_zero else "> 0"
        raise PerturbationError(f"{name} must be a finite number {bound}, got {value}")


@dataclass(frozen=True)
class Slope(Perturbation):
    """The forwarder and the log stand on a uniform slope.

    Gravity is tilted in the vehicle frame, which is exact for a machine and a log resting on a
    tilted plane. `heading_deg` is the uphill direction measured from the vehicle's forward (+x)
    axis toward its left (+y): 0 puts the nose uphill, with the log area (on the right) level with
    the machine; 90 puts the log area downhill, -90 uphill.
    """

    kind: ClassVar[str] = "slope"
    summary: ClassVar[str] = "uphill slope of the ground under machine and log (paper: 17.6%)"
    grade: float = 0.176
    heading_deg: float = 0.0

    def validate(self) -> None:
        if not -1.0 <= self.grade <= 1.0:
            raise PerturbationError(f"slope grade must be in [-1, 1] (rise over run), got {self.grade}")

    def apply(self, env) -> None:
        g = env.model.opt.gravity.copy()
        env.perturbation_saved[id(self)] = g
        theta = math.atan(self.grade)
        h = math.radians(self.heading_deg)
        mag = float(np.linalg.norm(g))
        downhill = -np.array([math.cos(h), math.sin(h), 0.0])
        env.model.opt.gravity[:] = mag * (math.sin(theta) * downhill - math.cos(theta) * np.array([0, 0, 1.0]))

    def restore(self, env) -> None:
        env.model.opt.gravity[:] = env.perturbation_saved.pop(id(self))


@dataclass(frozen=True)
class Mass(Perturbation):
    """Every crane body's mass, and its inertia with it, is scaled by `scale` (paper: +5%)."""

    kind: ClassVar[str] = "mass"
    summary: ClassVar[str] = "scale the mass and inertia of every crane body (paper: 1.05)"
    scale: float = 1.05

    def validate(self) -> None:
        _positive("mass scale", self.scale, allow_zero=False)

    def apply(self, env) -> None:
        ids = subtree_bodies(env.model, CRANE_ROOT)
        env.perturbation_saved[id(self)] = (ids, env.model.body_mass[ids].copy(), env.model.body_inertia[ids].copy())
        env.model.body_mass[ids] *= self.scale
        env.model.body_inertia[ids] *= self.scale
        mujoco.mj_setConst(env.model, env.data)

    def restore(self, env) -> None:
        ids, mass, inertia = env.perturbation_saved.pop(id(self))
        env.model.body_mass[ids] = mass
        env.model.body_inertia[ids] = inertia
        mujoco.mj_setConst(env.model, env.data)


@dataclass(frozen=True)
class PositionNoise(Perturbation):
    """The observed log position lies on a sphere of `radius_m` around the true one.

    The direction is drawn uniformly on the sphere once per episode, or at every observation with
    `per_step = true`.
    """

    kind: ClassVar[str] = "position-noise"
    summary: ClassVar[str] = "observed log position on a sphere of radius_m around the truth"
    radius_m: float = LOG_RADIUS_M
    per_step: bool = False

    def validate(self) -> None:
        _positive("position-noise radius_m", self.radius_m)

    @staticmethod
    def _direction(rng: np.random.Generator) -> np.ndarray:
        v = rng.standard_normal(3)
        return v / np.linalg.norm(v)

    def on_reset(self, env, rng) -> dict[str, float]:
        d = self._direction(rng)
        env.perturbation_state["position_noise_dir"] = d
        return {"noise_dx_m": float(self.radius_m * d[0]), "noise_dy_m": float(self.radius_m * d[1]),
                "noise_dz_m": float(self.radius_m * d[2])}

    def observe(self, env, frame, rng) -> None:
        d = self._direction(rng) if self.per_step else env.perturbation_state["position_noise_dir"]
        frame[OBS_LOG_POS] += self.radius_m * d


@dataclass(frozen=True)
class OrientationNoise(Perturbation):
    """The observed log yaw is off the true one by `yaw_deg` in the horizontal plane.

    `mode = "sign"` draws +yaw_deg or -yaw_deg per episode (the paper's +-10 deg); `"uniform"` draws
    uniformly in [-yaw_deg, yaw_deg].
    """

    kind: ClassVar[str] = "orientation-noise"
    summary: ClassVar[str] = "observed log yaw off by +-yaw_deg (paper: 10)"
    yaw_deg: float = 10.0
    mode: str = "sign"

    def validate(self) -> None:
        _positive("orientation-noise yaw_deg", self.yaw_deg)
        if self.mode not in ("sign", "uniform"):
            raise PerturbationError(f"orientation-noise mode must be 'sign' or 'uniform', got {self.mode!r}")

    def on_reset(self, env, rng) -> dict[str, float]:
        if self.mode == "sign":
            offset = self.yaw_deg * (1.0 if rng.random() < 0.5 else -1.0)
        else:
            offset = float(rng.uniform(-self.yaw_deg, self.yaw_deg))
        half = math.radians(offset) / 2
        env.perturbation_state["yaw_quat"] = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
        return {"yaw_offset_deg": offset}

    def observe(self, env, frame, rng) -> None:
        out = np.empty(4)
        mujoco.mju_mulQuat(out, env.perturbation_state["yaw_quat"], frame[OBS_LOG_QUAT].astype(np.float64))
        frame[OBS_LOG_QUAT] = out if out[0] >= 0 else -out


WHEELS = ("wheel_front_left", "wheel_front_right", "wheel_mid_left", "wheel_mid_right",
          "wheel_rear_left", "wheel_rear_right")


@dataclass(frozen=True)
class DynamicVehicle(Perturbation):
    """The forwarder is free: each of its six wheels stands on a tire and on soft forest soil.

    The vehicle body gets a free joint. Below each wheel two vertical spring-dampers act in
    series: the tire (`tire_stiffness_N_m`, `tire_damping_N_s_m`) between the body and the wheel
    hub, and the soil under the tire (`soil_stiffness_N_m`, `soil_damping_N_s_m`) between the hub
    and a small contact node that rests on the rigid ground at a single point (so the ground adds
    no stiffness of its own against roll). Crane motion rocks the 16,800 kg machine (total mass
    unchanged: the wheels' mass comes out of the body's). Each episode first lets the machine
    settle on tires and soil for `settle_s`. Defaults and their sources:
    cranebench/assets/forwarder/README.md, "Dynamic vehicle".
    """

    kind: ClassVar[str] = "dynamic-vehicle"
    summary: ClassVar[str] = "free vehicle body on six tires on soft forest soil, rocked by the crane"
    # Keen (2001): 645 kN/m measured on a 495/70 R24 off-road tyre at 3 bar and 1,600 kg.
    tire_stiffness_N_m: float = 645_000.0
    # Damping ratio 0.06, the top of the 0.02-0.06 range of large tyres (Kising & Goehlich 1989;
    # damping falls with speed, the machine stands still), for a sixth of the machine on the
    # tire: 2 * 0.06 * sqrt(645 kN/m * 2,800 kg).
    tire_damping_N_s_m: float = 5_100.0
    # Peat forest floor: pressure-sinkage stiffness 1,028-4,320 kN/m^3 (Zeleke et al. 2007),
    # geometric mean 2,107 kN/m^3, under a rigid 1.3 m x 0.6 m wheel (Bekker-type, n = 1):
    # tangent stiffness 2 b k sqrt(D z) at the static sinkage z = 59 mm of a sixth of the machine.
    soil_stiffness_N_m: float = 700_000.0
    # Radiation damping of the same floor as an elastic half-space (Lysmer's analog,
    # 3.4 a^2 sqrt(rho G) / (1 - nu)) under that footprint: E = 572 kPa (Zeleke et al. 2007),
    # nu = 0.25, rho = 1,000 kg/m^3, a = 0.33 m.
    soil_damping_N_s_m: float = 7_200.0
    wheel_mass_kg: float = 250.0  # estimate
    settle_s: float = 1.5

    # The contact node under each soil spring: a sphere touching the ground at one point, its
    # mass taken from the wheel's (numerical choices). Its contact, stiffened to solref 0.008 s,
    # penetrates 2-5 mm under the static load (not counted in the recorded sink).
    FOOT_MASS_KG: ClassVar[float] = 25.0
    FOOT_RADIUS_M: ClassVar[float] = 0.05
    FOOT_SOLREF: ClassVar[tuple[float, float]] = (0.008, 1.0)

    def validate(self) -> None:
        _positive("dynamic-vehicle tire_stiffness_N_m", self.tire_stiffness_N_m, allow_zero=False)
        _positive("dynamic-vehicle tire_damping_N_s_m", self.tire_damping_N_s_m)
        _positive("dynamic-vehicle soil_stiffness_N_m", self.soil_stiffness_N_m, allow_zero=False)
        _positive("dynamic-vehicle soil_damping_N_s_m", self.soil_damping_N_s_m)
        _positive("dynamic-vehicle wheel_mass_kg", self.wheel_mass_kg, allow_zero=False)
        if self.wheel_mass_kg <= self.FOOT_MASS_KG:
            raise PerturbationError(f"dynamic-vehicle wheel_mass_kg must exceed the {self.FOOT_MASS_KG} kg "
                                    f"contact node under the soil spring, got {self.wheel_mass_kg}")
        _positive("dynamic-vehicle settle_s", self.settle_s)

    @property
    def series_stiffness_N_m(self) -> float:
        """Tire and soil in series, per wheel."""
        return 1.0 / (1.0 / self.tire_stiffness_N_m + 1.0 / self.soil_stiffness_N_m)

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        vehicle = spec.body(VEHICLE_BODY)
        vehicle.add_freejoint(name="vehicle")
        vehicle.mass -= len(WHEELS) * self.wheel_mass_kg
        axle = [math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]  # cylinder axis along y
        for name in WHEELS:
            old = spec.geom(name)
            pos, size, rgba = old.pos.copy(), old.size.copy(), old.rgba.copy()
            spec.delete(old)
            # Body -> tire -> hub (the wheel) -> soil -> contact node -> ground.
            hub = vehicle.add_body(name=f"{name}_hub", pos=pos)
            hub.add_joint(name=f"{name}_tire", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                          stiffness=self.tire_stiffness_N_m, damping=self.tire_damping_N_s_m,
                          range=[-0.3, 0.3])
            # The wheel collides like the other vehicle geoms (log, crane, claws), not with the
            # ground: it sinks into the soil.
            hub.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=size, quat=axle,
                         rgba=rgba, mass=self.wheel_mass_kg - self.FOOT_MASS_KG, contype=1,
                         conaffinity=0, group=3, friction=[1.0, 0.005, 0.0001])
            foot = hub.add_body(name=f"{name}_soil", pos=[0, 0, -size[0] + self.FOOT_RADIUS_M])
            foot.add_joint(name=f"{name}_soil", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                           stiffness=self.soil_stiffness_N_m, damping=self.soil_damping_N_s_m,
                           range=[-0.6, 0.6])
            foot.add_geom(name=f"{name}_contact", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                          size=[self.FOOT_RADIUS_M, 0, 0], rgba=rgba, mass=self.FOOT_MASS_KG,
                          contype=0, conaffinity=1, group=3, friction=[1.0, 0.005, 0.0001],
                          solref=list(self.FOOT_SOLREF))

    def on_reset(self, env, rng) -> dict[str, float]:
        m, d = env.model, env.data
        adr = m.joint("vehicle").qposadr[0]
        # Start at the static deflections of an equally shared load, and settle with tires and
        # soil critically damped (for a sixth of the machine) so the episode starts at rest.
        n = len(WHEELS)
        mass = float(m.body_subtreemass[m.body(VEHICLE_BODY).id])
        g = max(-float(m.opt.gravity[2]), 0.0)
        loads = {"tire": (mass - n * self.wheel_mass_kg) * g / n,  # the wheels hang below the tires
                 "soil": (mass - n * self.FOOT_MASS_KG) * g / n}
        stiffness = {"tire": self.tire_stiffness_N_m, "soil": self.soil_stiffness_N_m}
        joints = [m.joint(f"{name}_{part}") for name in WHEELS for part in ("tire", "soil")]
        for j in joints:
            part = j.name.rsplit("_", 1)[1]
            d.qpos[j.qposadr[0]] = loads[part] / stiffness[part]
        d.qpos[adr + 2] = m.qpos0[adr + 2] - sum(loads[p] / stiffness[p] for p in loads)
        dofs = [j.dofadr[0] for j in joints]
        saved = m.dof_damping[dofs].copy()
        critical = [2.0 * math.sqrt(stiffness[j.name.rsplit("_", 1)[1]] * mass / n) for j in joints]
        m.dof_damping[dofs] = np.maximum(saved, critical)
        try:
            mujoco.mj_forward(m, d)
            for _ in range(int(round(self.settle_s / m.opt.timestep))):  # the crane servos hold still
                mujoco.mj_step(m, d)
        finally:
            m.dof_damping[dofs] = saved
        d.time = 0.0
        # Total sink: tire deflection plus soil sink, averaged over the six wheels.
        sink = sum(float(d.qpos[j.qposadr[0]]) for j in joints) / n
        return {"vehicle_sink_m": sink}


@dataclass(frozen=True)
class ActionDelay(Perturbation):
    """The machine executes each command `decisions` decisions (40 ms each) late; zero before."""

    kind: ClassVar[str] = "action-delay"
    summary: ClassVar[str] = "commands executed a number of decisions late (40 ms each)"
    decisions: int = 1

    def validate(self) -> None:
        _whole("action-delay decisions", self.decisions)

    def on_reset(self, env, rng) -> dict[str, float]:
        env.perturbation_state["action_queue"] = deque(np.zeros(len(env.speed_limit)) for _ in range(int(self.decisions)))
        return {}

    def act(self, env, action, rng):
        queue = env.perturbation_state["action_queue"]
        queue.append(np.array(action, dtype=np.float64))
        return queue.popleft()


@dataclass(frozen=True)
class ActionNoise(Perturbation):
    """Gaussian noise of `std` (a fraction of each motor's speed limit) on every commanded target
    speed, drawn per decision and motor; the result is clipped to the valid range."""

    kind: ClassVar[str] = "action-noise"
    summary: ClassVar[str] = "Gaussian noise on the target speeds, std as a fraction of the limit"
    std: float = 0.1

    def validate(self) -> None:
        _positive("action-noise std", self.std)

    def act(self, env, action, rng):
        return np.clip(action + rng.normal(0.0, self.std, action.shape), -1.0, 1.0)


@dataclass(frozen=True)
class ObservationLatency(Perturbation):
    """The agent sees each frame `decisions` decisions (40 ms each) late, the whole frame."""

    kind: ClassVar[str] = "observation-latency"
    summary: ClassVar[str] = "observations delivered a number of decisions late (40 ms each)"
    decisions: int = 1

    def validate(self) -> None:
        _whole("observation-latency decisions", self.decisions)

    def on_reset(self, env, rng) -> dict[str, float]:
        env.perturbation_state["frames"] = deque(maxlen=int(self.decisions) + 1)
        return {}

    def deliver(self, env, frame, rng):
        frames = env.perturbation_state.setdefault("frames", deque(maxlen=int(self.decisions) + 1))
        frames.append(frame.copy())
        return frames[0]  # until the buffer fills, the first frame of the episode


@dataclass(frozen=True)
class ObservationDropout(Perturbation):
    """With `probability` per decision, no new frame arrives and the agent sees the last one again."""

    kind: ClassVar[str] = "observation-dropout"
    summary: ClassVar[str] = "a frame dropped with a probability: the last one is repeated"
    probability: float = 0.1

    def validate(self) -> None:
        if not 0.0 <= self.probability < 1.0:
            raise PerturbationError(f"observation-dropout probability must be in [0, 1), got {self.probability}")

    def on_reset(self, env, rng) -> dict[str, float]:
        env.perturbation_state.pop("last_frame", None)
        return {}

    def deliver(self, env, frame, rng):
        last = env.perturbation_state.get("last_frame")
        if last is not None and rng.random() < self.probability:
            return last
        env.perturbation_state["last_frame"] = frame.copy()
        return frame


@dataclass(frozen=True)
class ObservationOffset(Perturbation):
    """An input probe: a constant `offset` added to the named columns of every delivered frame,
    after the derived features, so it reaches those columns alone (`columns` joined by '+', from
    `cranebench.observation.COLUMN_NAMES`: log_x, log_y, log_z, ..., tip_dz, yaw_sin, yaw_cos).

    `observation-offset:columns=log_z,offset=0.04` shifts only the raw log height by 4 cm, leaving
    the boom tip's offset from the grasp point true: a policy that reads the geometry is unmoved, one
    that learned the raw height as a cue is not. Contrast `position-noise`, which moves the
    observed log and everything derived from it.
    """

    kind: ClassVar[str] = "observation-offset"
    summary: ClassVar[str] = "input probe: constant offset on named observation columns only"
    columns: str = "log_z"
    offset: float = 0.04

    def names(self) -> list[str]:
        return [c for c in self.columns.replace(" ", "").split("+") if c]

    def validate(self) -> None:
        bad = [c for c in self.names() if c not in COLUMN_NAMES]
        if bad or not self.names():
            raise PerturbationError(f"observation-offset columns must be names from {', '.join(COLUMN_NAMES)} joined by '+', "
                                    f"got {self.columns!r}")
        if not math.isfinite(self.offset):
            raise PerturbationError(f"observation-offset offset must be a finite number, got {self.offset}")

    def deliver(self, env, frame, rng):
        frame[[COLUMN_NAMES.index(c) for c in self.names()]] += self.offset
        return frame


@dataclass(frozen=True)
class ActuatorWeakness(Perturbation):
    """The force or torque limit and the speed (flow) limit of the chosen motors are scaled.

    Commands and the observed force fraction stay relative to the nominal limits, as the agent's
    interface would: a weakened motor saturates earlier and moves slower than commanded.
    """

    kind: ClassVar[str] = "actuator-weakness"
    summary: ClassVar[str] = "scale the force and speed limits of chosen motors (e.g. actuators=q2+q3)"
    actuators: str = "q1+q2+q3+q4+q5+q6"
    force_scale: float = 0.8
    speed_scale: float = 1.0

    def names(self) -> list[str]:
        return [a for a in self.actuators.replace(" ", "").split("+") if a]

    def validate(self) -> None:
        bad = [a for a in self.names() if a not in ACTUATORS]
        if bad or not self.names():
            raise PerturbationError(f"actuator-weakness actuators must be names from {'+'.join(ACTUATORS)} joined by '+', "
                                    f"got {self.actuators!r}")
        for name in ("force_scale", "speed_scale"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise PerturbationError(f"actuator-weakness {name} must be in (0, 1], got {value}")

    def apply(self, env) -> None:
        m = env.model
        ids = [m.actuator(a).id for a in self.names()]
        env.perturbation_saved[id(self)] = (ids, m.actuator_forcerange[ids].copy(), m.actuator_ctrlrange[ids].copy())
        m.actuator_forcerange[ids] *= self.force_scale
        m.actuator_ctrlrange[ids] *= self.speed_scale

    def restore(self, env) -> None:
        ids, force, ctrl = env.perturbation_saved.pop(id(self))
        env.model.actuator_forcerange[ids] = force
        env.model.actuator_ctrlrange[ids] = ctrl


@dataclass(frozen=True)
class LogProperties(Perturbation):
    """The log: its mass scaled (inertia with it), its length, and its friction against the ground.

    `length_m = 0` keeps the env's length; `ground_friction = 0` keeps the model's (the larger of
    the two geoms' coefficients, 0.8). The radius is fixed: the success predicate's closed-claw
    calibration is made for the model's 0.08 m log.
    """

    kind: ClassVar[str] = "log"
    summary: ClassVar[str] = "log mass scale, length and friction against the ground"
    mass_scale: float = 1.0
    length_m: float = 0.0
    ground_friction: float = 0.0

    def validate(self) -> None:
        _positive("log mass_scale", self.mass_scale, allow_zero=False)
        _positive("log ground_friction", self.ground_friction)
        if self.length_m and self.length_m <= 2 * LOG_RADIUS_M:
            raise PerturbationError(f"log length_m must be 0 (the env's) or exceed the diameter {2 * LOG_RADIUS_M} m, got {self.length_m}")

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        if self.length_m:
            spec.geom("log").size[1] = self.length_m / 2
        if self.ground_friction:
            # An explicit contact pair sets the log-ground friction; the generated one is excluded.
            spec.add_exclude(bodyname1="world", bodyname2="log")
            spec.add_pair(geomname1="log", geomname2="ground", condim=6,
                          friction=[self.ground_friction, self.ground_friction, 0.02, 0.02, 0.02])

    def apply(self, env) -> None:
        b = env.model.body("log").id
        env.perturbation_saved[id(self)] = (env.model.body_mass[b], env.model.body_inertia[b].copy())
        env.model.body_mass[b] *= self.mass_scale
        env.model.body_inertia[b] *= self.mass_scale

    def restore(self, env) -> None:
        b = env.model.body("log").id
        env.model.body_mass[b], env.model.body_inertia[b] = env.perturbation_saved.pop(id(self))


@dataclass(frozen=True)
class GroundFriction(Perturbation):
    """The ground's sliding friction coefficient, for every contact with it (wet or frozen ground).

    The ground geom takes priority in contact mixing, so its coefficient (and condim 6, the log's)
    governs each contact with it instead of the larger of the two geoms' (the model's 0.8).
    """

    kind: ClassVar[str] = "ground-friction"
    summary: ClassVar[str] = "sliding friction coefficient of the ground (model: 0.8)"
    friction: float = 0.3

    def validate(self) -> None:
        _positive("ground-friction friction", self.friction)

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        ground = spec.geom("ground")
        ground.friction[0] = self.friction
        ground.priority = 1
        ground.condim = 6


def _whole(name: str, value: float) -> None:
    if value < 0 or value != int(value):
        raise PerturbationError(f"{name} must be a whole number >= 0, got {value}")


KINDS: dict[str, type[Perturbation]] = {
    cls.kind: cls for cls in (Slope, Mass, PositionNoise, OrientationNoise, DynamicVehicle, ActionDelay,
                              ActionNoise, ObservationLatency, ObservationDropout, ObservationOffset, ActuatorWeakness,
                              LogProperties, GroundFriction)
}


# -- presets and specs ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    perturbations: tuple[Perturbation, ...]
    path: Path | None = None


def _build(kind: str, params: dict[str, Any], where: str) -> Perturbation:
    if kind not in KINDS:
        raise PerturbationError(f"{where}: unknown perturbation kind {kind!r}; valid kinds: {', '.join(sorted(KINDS))}")
    cls = KINDS[kind]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in params:
        if key not in fields:
            raise PerturbationError(f"{where}: {kind} has no parameter {key!r}; valid: {', '.join(fields) or 'none'}")
    typed = {}
    for key, value in params.items():
        default = fields[key].default
        try:
            typed[key] = coerce(value, default)
        except ValueError:
            raise PerturbationError(f"{where}: {kind} parameter {key} must be a {type_name(default)}, got {value!r}") from None
    p = cls(**typed)
    p.validate()
    return p


def _read_toml(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise PerturbationError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError:
        raise PerturbationError(f"{path}: not a text (UTF-8) TOML file") from None


def load_preset(path: Path) -> Preset:
    data = _read_toml(path)
    if "sweep" in data:
        raise PerturbationError(f"{path} is a sweep preset; use it with --sweep {path.stem}")
    entries = data.get("perturbation", [])
    if not isinstance(entries, list):
        raise PerturbationError(f"{path}: 'perturbation' must be an array of tables ([[perturbation]])")
    items = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict):
            raise PerturbationError(f"{path}: [[perturbation]] number {i + 1} must be a table with a 'kind'")
        entry = dict(entry)
        kind = entry.pop("kind", None)
        if kind is None:
            raise PerturbationError(f"{path}: [[perturbation]] number {i + 1} has no 'kind'; valid kinds: {', '.join(sorted(KINDS))}")
        items.append(_build(kind, entry, str(path)))
    return Preset(path.stem, str(data.get("description", "")), tuple(items), path)


def _preset_path(name: str, directory: Path | None) -> Path | None:
    for d in preset_dirs(directory):
        if (d / f"{name}.toml").exists():
            return d / f"{name}.toml"
    return None


def scan_presets(directory: Path | None = None):
    """Every preset file in the preset folders, the first of each name: (presets, sweeps, broken),
    where broken maps a malformed file's path to its one-line message. A malformed file is skipped,
    so that it breaks only what names it."""
    found: dict[str, Preset] = {}
    sweeps: dict[str, tuple[str, str, list[float], str]] = {}
    broken: dict[Path, str] = {}
    seen: set[str] = set()
    for d in preset_dirs(directory):
        for p in sorted(d.glob("*.toml")):
            if p.stem in seen:
                continue
            seen.add(p.stem)
            try:
                data = _read_toml(p)
                if "sweep" not in data:
                    found[p.stem] = load_preset(p)
                    continue
                sw = data["sweep"]
                try:
                    sweeps[p.stem] = (str(sw["perturbation"]), str(sw["param"]), [float(v) for v in sw["values"]],
                                      str(data.get("description", "")))
                except (KeyError, TypeError, ValueError):
                    raise PerturbationError(f"{p}: [sweep] needs perturbation (a preset or kind), param and a list "
                                            "of numeric values") from None
            except (PerturbationError, TypeError, ValueError, UnicodeDecodeError) as exc:
                message = " ".join(str(exc).split())
                broken[p] = message if message.startswith(str(p)) else f"{p}: {message}"
    return found, sweeps, broken


def presets(directory: Path | None = None) -> dict[str, Preset]:
    """The perturbation presets by name; malformed files are left out (see `broken_presets`)."""
    return scan_presets(directory)[0]


def sweep_presets(directory: Path | None = None) -> dict[str, tuple[str, str, list[float], str]]:
    """Sweep presets: TOML files with a [sweep] table (perturbation, param, values, description);
    malformed files are left out (see `broken_presets`)."""
    return scan_presets(directory)[1]


def broken_presets(directory: Path | None = None) -> dict[Path, str]:
    """Malformed preset files, each with a one-line message that names it."""
    return scan_presets(directory)[2]


def parse_spec(spec: str, directory: Path | None = None) -> tuple[Perturbation, ...]:
    """`NAME[:key=value,...]`, where NAME is a preset or a kind; parameters override the preset's."""
    name, _, args = spec.partition(":")
    params: dict[str, str] = {}
    if args:
        for part in args.split(","):
            try:
                key, value = split_pair(part)
            except ValueError:
                key = ""
            if not key:
                raise PerturbationError(f"{spec!r}: parameters must look like key=value, got {part!r}")
            params[key] = value
    path = _preset_path(name, directory)
    if path is not None:
        preset = load_preset(path)
        if not params:
            return preset.perturbations
        if len(preset.perturbations) != 1:
            raise PerturbationError(f"{spec!r}: preset {name} has {len(preset.perturbations)} perturbations; pass parameters to a kind instead")
        base = preset.perturbations[0]
        return (_build(base.kind, {**base.params(), **params}, spec),)
    if name in KINDS:
        return (_build(name, params, spec),)
    names = {p.stem for d in preset_dirs(directory) for p in d.glob("*.toml")}
    valid = sorted(names | set(KINDS))
    raise PerturbationError(f"unknown perturbation {name!r}; valid presets and kinds: {', '.join(valid)}")


def parse_sweep(sweep: str, directory: Path | None = None) -> tuple[str, str, list[float]]:
    """`NAME:param=v1,v2,...`, `NAME:param=a,b,...,z` (arithmetic) or a sweep preset's name.

    Returns (perturbation name, parameter, values).
    """
    if ":" not in sweep:
        _, known, broken = scan_presets(directory)
        if sweep in known:
            name, param, values, _ = known[sweep]
            return name, param, values
        for path, message in broken.items():
            if path.stem == sweep:
                raise PerturbationError(message)
        raise PerturbationError(f"unknown sweep preset {sweep!r}; valid: {', '.join(sorted(known)) or 'none'}, "
                                "or NAME:param=v1,v2,...")
    name, _, rest = sweep.partition(":")
    param, eq, values = rest.partition("=")
    if not name or not param or not eq or not values:
        raise PerturbationError(f"sweep {sweep!r} must look like NAME:param=v1,v2,... or NAME:param=a,b,...,z")
    parts = [v.strip() for v in values.split(",")]
    arithmetic = "..." in parts
    if arithmetic and (len(parts) != 4 or parts[2] != "..."):
        raise PerturbationError(f"sweep {sweep!r}: an arithmetic sweep is a,b,...,z")
    try:
        nums = [float(v) for v in parts if v != "..."]
    except ValueError:
        raise PerturbationError(f"sweep {sweep!r}: values must be numbers") from None
    if not arithmetic:
        return name, param.strip(), nums
    a, b, z = nums
    step = b - a
    if step == 0 or (z - a) / step < 0:
        raise PerturbationError(f"sweep {sweep!r}: a,b,...,z needs b != a and z beyond a in the direction of b")
    n = int(math.floor((z - a) / step + 1e-9)) + 1
    vals = [round(a + i * step, 12) for i in range(n)]
    return name, param.strip(), vals
