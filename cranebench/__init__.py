"""cranebench: sensitivity and robustness benchmarks for learned forestry-crane controllers."""

from importlib.metadata import PackageNotFoundError, version

import gymnasium as gym

try:
    __version__ = version("cranebench")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

# v1 (2026-12): success needs a held grasp with both claws, flow-limited motors, settled starts,
# ground strikes counted. Results of v0 and v1 differ, and the results store keeps them apart.
ENV_ID = "cranebench/CraneGrasp-v1"
# gymnasium.make takes perturbation specs and reset(options={"perturbations": [...]}) switches them
# (cranebench.gym_env); the evaluation builds cranebench.env.CraneGraspEnv itself.
GYM_ENTRY_POINT = "cranebench.gym_env:CraneGraspGymEnv"
# The paper's presets as registered variants: cranebench/CraneGrasp-<suffix>-v1 -> preset.
PRESET_VARIANTS = {
    "DynamicVehicle": "dynamic-vehicle",
    "Slope": "slope",
    "PositionNoise1r": "position-noise-1r",
    "PositionNoise2r": "position-noise-2r",
    "OrientationNoise": "orientation-noise",
    "Mass": "mass",
}


def variant_id(suffix: str) -> str:
    return f"cranebench/CraneGrasp-{suffix}-v1"


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=GYM_ENTRY_POINT)
for _suffix, _preset in PRESET_VARIANTS.items():
    if variant_id(_suffix) not in gym.registry:
        # The package's own preset files, whatever a perturbations/ folder in the working directory holds.
        gym.register(id=variant_id(_suffix), entry_point=GYM_ENTRY_POINT,
                     kwargs={"perturbations": (_preset,), "local_presets": False})


def __getattr__(name: str):
    # The notebook API, imported on first use so that registering the env stays light.
    if name == "evaluate":
        from cranebench.evaluation import evaluate

        return evaluate
    raise AttributeError(f"module 'cranebench' has no attribute {name!r}")
