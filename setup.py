"""The one compiled part of cranebench: the env's substep loop (`cranebench/_substeps.c`).

Optional: where no C compiler is found the build goes on without it, and the env runs the same
loop in Python with the same results (`cranebench.physics`). Everything else is in pyproject.toml.
"""

import os

from setuptools import Extension, setup

# Bit for bit the Python loop's arithmetic: no multiply-add fused into one rounding.
flags = [] if os.name == "nt" else ["-ffp-contract=off"]
setup(ext_modules=[Extension("cranebench._substeps", ["cranebench/_substeps.c"], extra_compile_args=flags,
                             optional=True)])
