"""cranebench: sensitivity and robustness benchmarks for learned forestry-crane controllers."""

import gymnasium as gym

from cranebench.identity import ENV_ID, __version__

__all__ = ["ENV_ID", "__version__", "GYM_ENTRY_POINT", "PRESET_VARIANTS", "variant_id", "evaluate"]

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
