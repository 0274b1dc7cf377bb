"""cranebench: sensitivity and robustness benchmarks for learned forestry-crane controllers."""

import os
from importlib.metadata import PackageNotFoundError, version

# Offscreen rendering needs a GL platform chosen before mujoco is imported; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym

try:
    __version__ = version("cranebench")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

ENV_ID = "cranebench/CraneGrasp-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="cranebench.env:CraneGraspEnv")


def __getattr__(name: str):
    # The notebook API, imported on first use so that registering the env stays light.
    if name == "evaluate":
        from cranebench.evaluation import evaluate

        return evaluate
    raise AttributeError(f"module 'cranebench' has no attribute {name!r}")
