"""Provenance and file formats of the results store (layout: see `cranebench.evaluation`).

Every evaluation's manifest records where its records came from (`provenance()`): the git commit
of the source tree when there is one, hashes of the env's source and model files (always), the
versions of the packages that shape the numbers, and the platform. A resume whose env, model or
MuJoCo differ from the stored ones is refused (`provenance_mismatch`), so records of two envs
never mix in one folder.

Every file of the store and of a policy folder is written atomically (`atomic_path`,
`atomic_write_text`): a reader, or a run killed mid-write, sees the old file or the new one, never
a part.

Each `episodes.parquet` carries policy, condition, base seed and env id as columns and the
manifest's identity as schema metadata (key `cranebench`), so stores concatenate.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import pandas as pd

PACKAGE_DIR = Path(__file__).resolve().parent
# The modules that define the env and its physics (the scripted controller included: it is a policy
# of the benchmark; the substep loop in C too, installed beside them) and the seeds of its episodes;
# any change to them can change an episode's outcome.
ENV_SOURCES = ("env.py", "physics.py", "_substeps.c", "observation.py", "model.py", "perturbations.py",
               "controllers.py", "curriculum.py", "seeding.py")
MODEL_GLOB = "assets/forwarder/*.xml"
VERSIONED = ("mujoco", "gymnasium", "stable_baselines3", "torch", "numpy")
# Provenance fields a resume must match, with the words that name them in a refusal.
MUST_MATCH = (("env_source_sha256", "env source hash"), ("model_sha256", "model hash"),
              ("mujoco", "mujoco version"))
PARQUET_KEY = b"cranebench"
# The grasp sequence (paper Fig. 6): an evaluation stores the scene's state of each traced episode
# at the first decision at or after each of these times, and the report draws them.
SEQUENCE_TIMES_S = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
STORE_COLUMNS = ("policy", "condition", "base_seed", "env_id")


def _files_sha256(paths: list[Path], root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def _package_version(name: str) -> str | None:
    try:
        return version(name.replace("_", "-"))
    except PackageNotFoundError:
        try:
            return version(name)
        except PackageNotFoundError:
            return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=PACKAGE_DIR, capture_output=True, text=True, timeout=10,
                             check=False, env={**os.environ, "GIT_OPTIONAL_LOCKS": "0"})
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def _git_state() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the source tree, or (None, None) where the package is not tracked by git
    (an installed copy, possibly inside someone else's repository)."""
    if not _git("ls-files", "--error-unmatch", "__init__.py"):
        return None, None
    commit = (_git("rev-parse", "HEAD") or "").strip() or None
    status = _git("status", "--porcelain", "--", ".")  # the package's own files, assets included
    return commit, (None if status is None else bool(status.strip()))


@functools.cache
def provenance() -> dict:
    """Where this process's records come from; computed once per process."""
    from cranebench.identity import __version__

    commit, dirty = _git_state()
    return {
        "cranebench": __version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "env_sources": list(ENV_SOURCES),
        "env_source_sha256": _files_sha256([PACKAGE_DIR / f for f in ENV_SOURCES], PACKAGE_DIR),
        "model_files": sorted(p.relative_to(PACKAGE_DIR).as_posix() for p in PACKAGE_DIR.glob(MODEL_GLOB)),
        "model_sha256": _files_sha256(list(PACKAGE_DIR.glob(MODEL_GLOB)), PACKAGE_DIR),
        **{name: _package_version(name) for name in VERSIONED},
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
    }


def _short(value) -> str:
    if isinstance(value, str) and len(value) == 64:
        return value[:12] + "..."
    return repr(value)


def provenance_mismatch(stored: dict | None, current: dict) -> str | None:
    """What differs between a stored manifest's provenance and this process's, in words; None if
    nothing that matters does. A manifest written before provenance was recorded has nothing to
    compare and passes."""
    if not stored:
        return None
    for key, words in MUST_MATCH:
        if key in stored and stored[key] != current.get(key):
            return f"{words} (stored {_short(stored[key])}, now {_short(current.get(key))})"
    return None


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path` (`<name>.tmp`) for the block to write; moved onto `path` when
    the block ends, removed if it raises."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


@dataclass
class EpisodeTrace:
    """What an evaluation keeps of a traced episode besides its record: the boom tip at every time
    step (`tip`, one row per step), and the scene's state at the sequence times (`frames`:
    `times_s`, `states` as `cranebench.scene.state` gives them, and the log's `log_length_m`)."""

    tip: pd.DataFrame
    frames: dict


def trace_path(traj_dir: Path, episode: int) -> Path:
    return Path(traj_dir) / f"episode_{episode:06d}.parquet"


def frames_path(traj_dir: Path, episode: int) -> Path:
    return Path(traj_dir) / f"frames_{episode:06d}.json"


def write_trace(traj_dir: Path, episode: int, trace: EpisodeTrace) -> None:
    """Write a traced episode's boom-tip trace and its sequence frames, each atomically."""
    with atomic_path(trace_path(traj_dir, episode)) as tmp:
        trace.tip.to_parquet(tmp, index=False)
    atomic_write_text(frames_path(traj_dir, episode), json.dumps(trace.frames) + "\n")


def read_frames(run_dir: Path) -> dict[int, dict]:
    """The sequence frames an evaluation folder holds, by episode ({} for folders written before them)."""
    out = {}
    for path in sorted((Path(run_dir) / "trajectories").glob("frames_*.json")):
        try:
            out[int(path.stem.split("_")[1])] = json.loads(path.read_text())
        except (ValueError, json.JSONDecodeError):
            continue
    return out


def condition_key(perturbations: tuple) -> str:
    """The store's folder name of a condition: `nominal`, or each perturbation's kind and parameters."""
    if not perturbations:
        return "nominal"
    parts = []
    for p in perturbations:
        args = "_".join(f"{k}={v}" for k, v in p.params().items())
        parts.append(f"{p.kind}_{args}" if args else p.kind)
    return "+".join(parts)


def with_store_columns(frame: pd.DataFrame, policy: str, condition: str, seed: int, env_id: str) -> pd.DataFrame:
    """`frame` with the columns that tell its rows apart once stores are concatenated."""
    frame = frame.copy()
    for column, value in zip(STORE_COLUMNS, (policy, condition, int(seed), env_id)):
        frame[column] = value
    return frame


def write_episodes(frame: pd.DataFrame, path: Path, metadata: dict) -> None:
    """Write `frame` to `path` atomically, `metadata` (JSON) in the schema under key `cranebench`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           PARQUET_KEY: json.dumps(metadata, default=str).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_metadata(path: Path) -> dict:
    """The `cranebench` schema metadata of an episodes.parquet ({} for files written before it)."""
    import pyarrow.parquet as pq

    raw = (pq.read_schema(path).metadata or {}).get(PARQUET_KEY)
    return json.loads(raw) if raw else {}
