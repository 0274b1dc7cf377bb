"""The benchmark's view of the scene: one camera, the visible geometry, and a scene's state.

The env renders its frames through `camera()` and `scene_option()`. An evaluation stores the
scene's state (`state(data)`: joint positions and the curriculum plane's mocap pose, a few hundred
bytes) at the grasp sequence's times (`cranebench.store.SEQUENCE_TIMES_S`), and the report draws
the sequence from those states with the model alone (`render_states`): it neither builds an env
nor loads a policy.
"""

from __future__ import annotations

import mujoco
import numpy as np

LOOKAT = (-0.5, -2.0, 1.6)
DISTANCE = 13.0
AZIMUTH = 120.0
ELEVATION = -20.0


def camera() -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.lookat[:] = LOOKAT
    cam.distance = DISTANCE
    cam.azimuth = AZIMUTH
    cam.elevation = ELEVATION
    return cam


def scene_option() -> mujoco.MjvOption:
    option = mujoco.MjvOption()
    option.geomgroup[:4] = 1  # collision geometry is the visible body here
    return option


def state(data: mujoco.MjData) -> dict[str, list[float]]:
    """What a frame shows of `data`: joint positions and mocap poses (JSON-ready)."""
    return {"qpos": data.qpos.tolist(), "mocap_pos": data.mocap_pos.ravel().tolist(),
            "mocap_quat": data.mocap_quat.ravel().tolist()}


def render_states(states: list[dict], log_length_m: float, width: int, height: int) -> list[np.ndarray]:
    """Images of the nominal scene (a log of `log_length_m`) in each of `states` (see `state`)."""
    from cranebench.physics import CranePhysics

    physics = CranePhysics(log_length_m=log_length_m)
    model, data = physics.model, physics.data
    renderer = mujoco.Renderer(model, height, width)
    cam, option = camera(), scene_option()
    images = []
    try:
        for s in states:
            data.qpos[:] = s["qpos"]
            data.mocap_pos[:] = np.reshape(s["mocap_pos"], data.mocap_pos.shape)
            data.mocap_quat[:] = np.reshape(s["mocap_quat"], data.mocap_quat.shape)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, cam, option)
            images.append(renderer.render())
    finally:
        renderer.close()
    return images
