"""What every record names as its origin: the package's version and the env's id.

A leaf module (it imports nothing of the package), so that evaluation, store, training and report
can read these without importing the package's `__init__`, which itself imports evaluation lazily.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cranebench")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

# v1 (2026-12): success needs a held grasp with both claws, flow-limited motors, settled starts,
# ground strikes counted. Results of v0 and v1 differ, and the results store keeps them apart.
ENV_ID = "cranebench/CraneGrasp-v1"

__all__ = ["__version__", "ENV_ID"]
