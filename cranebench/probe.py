"""Input probes (issue 13): which observation channels a policy relies on.

`cranebench probe POLICY` evaluates POLICY with a fixed offset on one observation channel at a time,
a few offsets per channel, each cell an ordinary evaluation in the results store (seeded, paired
with the nominal run episode by episode, resumable), draws a heat map of success against channel
and offset, and ranks the channels by their largest drop in success from nominal.

The channels and the unit of one offset level, chosen so that a level means about the same in
the task on every channel (1 cm of the tool's travel):

| log_x, log_y, log_z | the observed log centre; 1 cm                                   |
| log_yaw             | the observed log yaw; 1 deg, its sign drawn per episode         |
| q1 ... q6           | actuator positions; the change that moves the boom tip 1 cm at  |
|                     | the home pose (q1 0.002 rad, q2 1.5 mm and q3 2 mm of cylinder, |
|                     | q4 1 cm of telescope; q5 0.02 rad and q6 2.5 mm: a claw tip)    |
| dq1 ... dq6         | actuator speeds; 1% of the motor's speed limit                  |
| f1 ... f6           | actuator forces (fractions of the limit); 0.01                  |

Default levels -5, -2, +2, +5: ±2 and ±5 cm on the log's position. A channel's offset reaches that
column alone (`observation-offset`, after the derived features): the boom tip's offset from the
grasp point and the yaw error stay true, so a policy that reads the geometry is unmoved and one
that learned a raw column as a cue is not. The registry has no column-only yaw offset, so log_yaw
uses `orientation-noise` (mode sign: ±the offset per episode, from the episode's seeded stream),
which moves the derived yaw error with the observed yaw; its -L and +L cells are one evaluation.

`LogHeightCue` is a hand-made controller whose reliance is known, the probe's test case: it reads
the raw log height as the shipped A of v0 learned to.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from cranebench.model import ACTUATORS, LOG_RADIUS_M
from cranebench.stats import WILSON, paired_difference_interval, wilson_interval

DEFAULT_LEVELS = (-5.0, -2.0, 2.0, 5.0)
# One level on each actuator position: the change that moves the boom tip (q5, q6: a claw tip)
# 1 cm at the home pose, rounded (tip travel per unit there: q1 4.6 m/rad, q2 6.9 m/m of cylinder,
# q3 4.4 m/m, q4 1, q5 0.44 m/rad, q6 4.2 m/m).
POSITION_UNITS = {"q1": (0.002, "rad"), "q2": (0.0015, "m"), "q3": (0.002, "m"), "q4": (0.01, "m"),
                  "q5": (0.02, "rad"), "q6": (0.0025, "m")}
LINEAR = {"q2", "q3", "q4", "q6"}  # actuators whose position is a length


class ProbeError(ValueError):
    """Bad probe input; the message says what is valid."""


@dataclass(frozen=True)
class Channel:
    name: str
    unit: float  # the offset of one level, in the channel's own unit
    unit_label: str  # how the heat map names one level

    def spec(self, level: float) -> str:
        """The perturbation spec of an offset of `level` levels."""
        if self.name == "log_yaw":
            return f"orientation-noise:yaw_deg={_round(abs(level) * self.unit)},mode=sign"
        return f"observation-offset:columns={self.name},offset={_round(level * self.unit)}"

    def offset_label(self, level: float) -> str:
        value = _round(level * self.unit)
        if self.name == "log_yaw":
            return f"±{abs(value):g}°"
        return f"{value:+g}"


def _round(x: float) -> float:
    return float(round(x, 10)) + 0.0  # no -0.0


def channels() -> tuple[Channel, ...]:
    """Every probed channel, in the order of the observation frame (log yaw after the log position)."""
    from cranebench.model import load_model

    model = load_model()
    speed = model.actuator_ctrlrange[[model.actuator(a).id for a in ACTUATORS], 1]
    out = [Channel(c, 0.01, "1 cm") for c in ("log_x", "log_y", "log_z")]
    out.append(Channel("log_yaw", 1.0, "1°, ± per episode"))
    for a in ACTUATORS:
        unit, what = POSITION_UNITS[a]
        out.append(Channel(a, unit, f"{unit * 1000:g} mm" if what == "m" else f"{unit:g} rad"))
    for a, v in zip(ACTUATORS, speed):
        unit = _round(0.01 * float(v))
        out.append(Channel(f"d{a}", unit, f"{unit:g} {'m/s' if a in LINEAR else 'rad/s'}"))
    out.extend(Channel(f"f{i}", 0.01, "1% of limit") for i in range(1, len(ACTUATORS) + 1))
    return tuple(out)


def select_channels(names: list[str] | None) -> tuple[Channel, ...]:
    every = channels()
    if not names:
        return every
    by_name = {c.name: c for c in every}
    bad = [n for n in names if n not in by_name]
    if bad:
        raise ProbeError(f"unknown channel {', '.join(map(repr, bad))}; valid: {', '.join(by_name)}")
    return tuple(by_name[n] for n in dict.fromkeys(names))


def parse_levels(text: str | None) -> tuple[float, ...]:
    if text is None:
        return DEFAULT_LEVELS
    try:
        levels = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ProbeError(f"--offsets must be numbers separated by commas, e.g. -5,-2,2,5; got {text!r}") from None
    if not levels or any(v == 0 or not math.isfinite(v) for v in levels):
        raise ProbeError(f"--offsets must be nonzero finite levels (multiples of each channel's unit), e.g. -5,-2,2,5; "
                         f"got {text!r}")
    return tuple(sorted(set(levels)))


def _cell(frame: pd.DataFrame, nominal: pd.DataFrame) -> dict:
    k, n = int(frame["success"].sum()), len(frame)
    lo, hi = wilson_interval(k, n)
    pairs = frame[["episode", "success"]].merge(nominal[["episode", "success"]], on="episode", suffixes=("", "_nominal"))
    d, dlo, dhi = paired_difference_interval(pairs["success_nominal"].to_numpy(), pairs["success"].to_numpy())
    return {"episodes": n, "successes": k, "success_rate": k / n if n else math.nan, "success_ci95": [lo, hi],
            "drop": d, "drop_ci95": [dlo, dhi]}


def probe(policy: str, chans: tuple[Channel, ...], levels: tuple[float, ...], make_config, run, on_cell=None) -> dict:
    """Evaluate the nominal cell and every (channel, level) cell; return the probe's result.

    `make_config(perturb)` gives the `EvalConfig` of a cell (perturb: a tuple of specs, () for
    nominal), `run(config)` evaluates it (`run_evaluation`, or the command line's with a progress
    bar), `on_cell(channel, level, cell)` is told of each finished cell.
    """
    nominal = run(make_config(()))
    done: dict[str, pd.DataFrame] = {}
    cells: dict[tuple[str, float], pd.DataFrame] = {}
    for ch in chans:
        for level in levels:
            spec = ch.spec(level)
            if spec not in done:
                done[spec] = run(make_config((spec,)))
            cells[(ch.name, level)] = done[spec]
            if on_cell:
                on_cell(ch, level, _cell(done[spec], nominal))
    return probe_result(policy, {c.name: c for c in chans}, cells, nominal)


def probe_result(policy: str, chans: dict[str, Channel], cells: dict[tuple[str, float], pd.DataFrame],
                 nominal: pd.DataFrame) -> dict:
    """The result `probe` returns, from stored records: `cells` maps (channel name, level) to a
    cell's records, `nominal` holds the nominal cell's; channels in the order of `channels()`."""
    names = [n for n in chans if any(c == n for c, _ in cells)]
    levels = sorted({level for _, level in cells})
    rows = []
    for name in names:
        ch = chans[name]
        for level in levels:
            if (name, level) in cells:
                rows.append({"channel": name, "level": level, "offset": _round(level * ch.unit),
                             "offset_label": ch.offset_label(level), "spec": ch.spec(level),
                             **_cell(cells[(name, level)], nominal)})
    return {"policy": policy, "nominal": _cell(nominal, nominal), "levels": levels,
            "channels": [{"name": n, "unit": chans[n].unit, "unit_label": chans[n].unit_label} for n in names],
            "cells": rows, "ranking": ranking(rows),
            "intervals": {"success_ci95": WILSON, "drop_ci95": "Tango score interval of the paired difference "
                          "(nominal minus probed success, episodes paired by seed)"}}


def ranking(rows: list[dict]) -> list[dict]:
    """Channels by their largest drop in success from nominal (ties: the larger mean drop over the
    offsets first), each with its worst cell."""
    table = pd.DataFrame(rows)
    out = []
    for name, group in table.groupby("channel", sort=False):
        worst = group.assign(size=group["level"].abs()).sort_values(["drop", "size"], ascending=[False, True]).iloc[0]
        worst = worst.drop("size")
        out.append({"channel": name, "max_drop": float(group["drop"].max()), "mean_drop": float(group["drop"].mean()),
                    "worst": {k: (v.item() if hasattr(v, "item") else v) for k, v in worst.items()}})
    out.sort(key=lambda r: (-r["max_drop"], -r["mean_drop"]))
    return out


def write(result: dict, out: Path) -> tuple[Path, Path]:
    """The heat map at `out` and the result beside it as JSON (`out` with .json)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    heat_map(result, out)
    js = out.with_suffix(".json")
    js.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return out, js


def heat_map(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = result["levels"]
    chans = result["channels"]
    columns = sorted([*levels, 0.0])
    grid = np.full((len(chans), len(columns)), np.nan)
    cells = {(c["channel"], c["level"]): c for c in result["cells"]}
    nominal = result["nominal"]["success_rate"]
    for i, ch in enumerate(chans):
        for j, level in enumerate(columns):
            cell = cells.get((ch["name"], level))
            grid[i, j] = nominal if level == 0 else (cell["success_rate"] if cell else np.nan)  # nan: not probed
    fig, ax = plt.subplots(figsize=(max(5.5, 2.5 + 0.75 * len(columns)), 1.6 + 0.32 * len(chans)))
    image = ax.imshow(grid, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    for i in range(len(chans)):
        for j in range(len(columns)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.0%}", ha="center", va="center", fontsize=7,
                        color="black" if 0.2 < grid[i, j] < 0.85 else "white")
    ax.set_xticks(range(len(columns)), [f"{v:+g}" if v else "0\n(nominal)" for v in columns])
    ax.set_yticks(range(len(chans)), [f"{c['name']} ({c['unit_label']})" for c in chans], fontsize=8)
    n = result["nominal"]["episodes"]
    ax.set_xlabel("offset, in levels of the channel's unit")
    ax.set_title(f"{result['policy']}\nsuccess under a fixed offset on one input, {n} episodes a cell", fontsize=9)
    fig.colorbar(image, ax=ax, fraction=0.04, label="success")
    fig.tight_layout()
    fig.savefig(out, dpi=150)
    plt.close(fig)


class LogHeightCue:
    """A controller that relies on the raw log height, as the v0 policies learned to (a test case).

    At its first decision it reads the observed log height alone (column 2, `log_z`): a log lying
    where logs lie on the ground (its centre within 1 cm of one radius up) it grasps as the FAST
    scripted controller does; any other reading it takes for a log on the load bunk, and lowers
    the boom onto it (a bunk collision within two seconds: a quick failure, so tests stay short).
    It reads no speed column, so an offset there leaves its episodes exactly as they were.
    """

    TOLERANCE_M = 0.01

    def __init__(self):
        from cranebench.controllers import FAST, ScriptedController

        self.inner = ScriptedController(profile=FAST)

    def reset(self) -> None:
        self.inner.reset()
        self.cue = None

    def predict(self, obs, deterministic: bool = True):
        from cranebench.observation import FRAME_SIZE

        if self.cue is None:
            log_z = float(np.asarray(obs).reshape(-1)[-FRAME_SIZE:][2])
            self.cue = abs(log_z - LOG_RADIUS_M) <= self.TOLERANCE_M
        if self.cue:
            return self.inner.predict(obs, deterministic)
        return np.array([0.0, -1.0, 0.0, 0.0, 0.0, 0.0], np.float32)
