import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

os.environ.setdefault("MUJOCO_GL", "egl")

SCRIPTS_DIR = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str) -> ModuleType:
    """`scripts/<name>.py` as a module (the maintainers' scripts are not part of the package),
    registered in `sys.modules` so that its dataclasses and pickles find it."""
    spec = importlib.util.spec_from_file_location(name, SCRIPTS_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
