"""Maintainers' step: ship a finished training run as a policy folder.

    python scripts/ship_policy.py NAME [--runs checkpoints] [--to policies] [--as SHIPPED] [--unfinished]
        [--last | --average]

Copies the run's best checkpoint (`best/`: the highest deterministic success over the checkpoint
evaluation's episodes, ties broken by the shorter cycle, or by the lower energy for an energy run)
with the run's logs and config into `policies/NAME`, and records in its `metadata.json` which
checkpoint was chosen (`steps`, of `run_steps`) and how (`selected`). The run folder itself stays
as it is, so `cranebench train --resume --name NAME --policies-dir checkpoints` continues it.
`--unfinished` ships a stopped run's best checkpoint so far (its metadata then says how many of
its steps it had trained, and that the run goes on). `--last` ships the run's last weights instead
of its best checkpoint: for a run that trained its whole budget, the policy its command makes (the
best checkpoint is chosen by a small evaluation, e.g. 20 episodes, which cannot tell 85% from 95%).
`--average` ships the weights the run averaged over its tail (`average/`, `--set average_from=F`).
A run that made a soup stage (`cranebench.soup`, the default from 10M steps) ships its soup
(`soup/`, the policy its command makes) unless `--last` or `--average` is given, with its stages'
logs under `soup-stages/`. `--as SHIPPED` ships the run under another name (its `config.json`, and
so its `reproduce`, keep the run's).
No `cranebench` command writes `policies/`; this script is how a policy gets there.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from cranebench.artifacts import (
    AVERAGE_DIR,
    AVERAGE_EVAL_FILE,
    BEST_DIR,
    CONFIG_FILE,
    DEMO_FILE,
    EVAL_FILE,
    LOG_FILE,
    META_FILE,
    MODEL_FILE,
    NORM_FILE,
    SB3_LOG_FILE,
    STATE_FILE,
)
from cranebench.soup import SOUP_DIR, STAGES_DIR

LOGS = (CONFIG_FILE, DEMO_FILE, EVAL_FILE, AVERAGE_EVAL_FILE, SB3_LOG_FILE, LOG_FILE)
WEIGHTS = (MODEL_FILE, NORM_FILE, STATE_FILE)


def ship(name: str, runs: Path, to: Path, unfinished: bool = False, last: bool = False, average: bool = False,
         shipped: str | None = None) -> dict:
    run, dst = runs / name, to / (shipped or name)
    meta = json.loads((run / META_FILE).read_text())
    if not meta.get("finished") and not unfinished:
        raise SystemExit(f"{run} has not finished (metadata.json says finished: false); resume it first, "
                         "or pass --unfinished to ship its best checkpoint so far")
    planned = json.loads((run / CONFIG_FILE).read_text())["config"]["steps"]
    state = json.loads((run / STATE_FILE).read_text())
    if not meta.get("finished"):  # a run still going has written metadata.json only where it last stopped
        meta.update({"steps": state["steps"], "episodes": state["episodes"], "wall_time_s": state["wall_time_s"],
                     "final_lesson": state["lesson"]})
    chosen = state.get("best_eval", {})  # a soup is chosen by no checkpoint evaluation
    if average and not (run / AVERAGE_DIR / MODEL_FILE).exists():
        raise SystemExit(f"{run} averaged no weights (no {AVERAGE_DIR}/); it was trained without --set average_from")
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for f in LOGS:
        if (run / f).exists():
            shutil.copy2(run / f, dst / f)
    souped = bool(meta.get("soup")) and not (last or average)
    weights = run if last else run / (AVERAGE_DIR if average else SOUP_DIR if souped else BEST_DIR)
    for f in WEIGHTS:
        if (weights / f).exists():  # a soup has no checkpoint.json: no checkpoint of the run is its state
            shutil.copy2(weights / f, dst / f)
    if "run_steps" in meta and not souped:  # a soup run's --last or --average: its own run, not its stages
        meta.update({"steps": meta["run_steps"], "wall_time_s": meta["run_wall_time_s"]})
        meta.pop("soup")
    if souped:
        for stage in sorted((run / STAGES_DIR).iterdir()):
            (dst / STAGES_DIR / stage.name).mkdir(parents=True)
            for f in LOGS:
                if (stage / f).exists():
                    shutil.copy2(stage / f, dst / STAGES_DIR / stage.name / f)
    tie = "lower energy" if meta.get("energy") else "shorter cycle time"
    so_far = "" if meta.get("finished") else (f" trained so far (the run, of {planned:,} steps, was stopped there "
                                                f"and goes on in {run})")
    best = (f"the run's best checkpoint (best/): highest deterministic success over the checkpoint "
            f"evaluation's {chosen.get('episodes', '?')} episodes, ties broken by {tie}")
    if average:
        averaged = json.loads((run / AVERAGE_DIR / STATE_FILE).read_text())["averaged"]
        meta.update({"run_steps": meta["steps"], "planned_steps": planned, "checkpoint": "average",
                     "averaged": averaged,
                     "selected": (f"the mean of the run's weights after each of its {averaged['updates']:,} updates "
                                  f"from {averaged['first_step']:,} to {averaged['last_step']:,} steps "
                                  f"(average/){so_far}; not {best}, which chose {chosen['steps']:,} steps"),
                     "selected_eval": {}})
    elif souped:
        soup = json.loads((run / SOUP_DIR / META_FILE).read_text())
        meta.update({"planned_steps": planned, "checkpoint": "soup", "ingredients": soup["ingredients"],
                     "aim_depth_m": soup["aim_depth_m"],
                     "selected": (f"the run's soup stage (soup/): {soup['selected']}, fine-tunes of its weights at "
                                  f"{meta['run_steps']:,} steps; {meta['steps']:,} steps in all"),
                     "selected_eval": {}})
    elif last:
        meta.update({"run_steps": meta["steps"], "planned_steps": planned, "checkpoint": "last",
                     "selected": (f"the run's last weights, at {meta['steps']:,} steps{so_far}; not {best}, "
                                  f"which chose {chosen['steps']:,} steps"),
                     "selected_eval": {}})
    else:
        meta.update({
            "run_steps": meta["steps"], "steps": chosen["steps"], "planned_steps": planned, "checkpoint": "best",
            "selected": f"{best}; chosen at {chosen['steps']:,} of {meta['steps']:,} steps{so_far}",
            "selected_eval": {k: chosen[k] for k in ("success_rate", "mean_cycle_time_s", "mean_energy_J") if k in chosen},
        })
    (dst / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return meta


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name")
    parser.add_argument("--runs", type=Path, default=Path("checkpoints"))
    parser.add_argument("--to", type=Path, default=Path("policies"))
    parser.add_argument("--as", dest="shipped", help="the shipped policy's name (default: the run's)")
    parser.add_argument("--unfinished", action="store_true", help="ship a stopped run's best checkpoint so far")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--last", action="store_true", help="ship the run's last weights, not its best checkpoint")
    which.add_argument("--average", action="store_true", help="ship the weights averaged over the run's tail (average/)")
    args = parser.parse_args()
    meta = ship(args.name, args.runs, args.to, args.unfinished, args.last, args.average, args.shipped)
    print(f"{args.to / (args.shipped or args.name)}: {meta['selected']}")


if __name__ == "__main__":
    main()
