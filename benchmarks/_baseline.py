"""What the benchmarks that time a git revision beside the working tree share: the machine's
load, and a revision's package and presets extracted to a folder (imported by the scripts in
this folder, which Python puts first on the path when one of them runs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def extract(rev: str, into: Path) -> Path:
    """The package and presets of git revision `rev`, extracted under `into`, with its compiled
    substep loop built in place where the revision has one (`setup.py`) and a compiler is found,
    as an install would build it (else that revision's env runs its loop in Python)."""
    into.mkdir(parents=True, exist_ok=True)
    paths = ["cranebench", "perturbations"]
    if subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{rev}:setup.py"], capture_output=True).returncode == 0:
        paths.append("setup.py")
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *paths], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    if (into / "setup.py").exists():
        built = subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=into,
                               capture_output=True, text=True, check=False)
        if built.returncode or not [f for f in (into / "cranebench").glob("_substeps.*") if f.suffix != ".c"]:
            print(f"warning: {rev}'s substep loop in C did not build; that revision runs its Python loop\n"
                  f"{built.stderr.strip()[-500:]}", file=sys.stderr)
    return into
