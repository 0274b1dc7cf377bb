"""The one compiled part of cranebench: the env's substep loop (`cranebench/_substeps.c`).

Optional: where no C compiler is found the build goes on without it, and the env runs the same
loop in Python with the same results (`cranebench.physics`). Not built on Windows, where the
package cannot find the MuJoCo library the bindings loaded. Everything else is in pyproject.toml.
"""

import hashlib
import os
from pathlib import Path

from setuptools import Extension, setup

SOURCE = "cranebench/_substeps.c"
# The source's hash, compiled in: the package runs the module only while it matches the source
# beside it (an editable install is not rebuilt when the file changes).
digest = hashlib.sha256(Path(__file__).resolve().parent.joinpath(SOURCE).read_bytes()).hexdigest()
# Bit for bit the Python loop's arithmetic: no multiply-add fused into one rounding, no fast math.
flags = ["-ffp-contract=off", "-fno-fast-math"]
modules = [] if os.name == "nt" else [
    Extension("cranebench._substeps", [SOURCE], extra_compile_args=flags,
              define_macros=[("SOURCE_SHA256", f'"{digest}"')], optional=True)]
setup(ext_modules=modules)
