"""What the benchmarks that time a git revision beside the working tree share: the machine's
load, and a revision's package and presets extracted to a folder (imported by the scripts in
this folder, which Python puts first on the path when one of them runs)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def extract(rev: str, into: Path) -> Path:
    """The package and presets of git revision `rev`, extracted under `into`."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "cranebench", "perturbations"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into
