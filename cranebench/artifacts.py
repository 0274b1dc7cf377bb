"""The files of a policy folder (a training run): one owner for their names.

`policies/<name>/` (or any run folder) holds:

| file | what | written by |
|---|---|---|
| `model.zip` | the SB3 PPO model | training, at each checkpoint |
| `vecnormalize.pkl` | observation normalization statistics, saved with the model | training |
| `config.json` | every setting (`TrainConfig`), the command and the history of commands | training |
| `checkpoint.json` | the run's counters at the last checkpoint, restored by a resume | training |
| `metadata.json` | steps, wall time, final lesson and whether the run finished | training, at its end |
| `train_log.csv` | a row per rollout: success, return, lesson, energy, failure rates | training |
| `eval_log.csv` | deterministic full-task evaluation at each checkpoint | training (`eval_episodes`) |
| `demonstrations.json` | the demonstrations of a demonstration-initialized run | training (`init=scripted`) |
| `best/` | the checkpoint with the best evaluation so far | training (`eval_episodes`) |
| `average/` | the mean of the weights after every update from `average_from` of the run on | training (`average_from`) |
| `average.pt` | that mean's running sum, restored by a resume | training (`average_from`) |
| `average_eval_log.csv` | the checkpoint evaluation of `average/`, as `eval_log.csv`'s | training (`average_from`) |
"""

from __future__ import annotations

from pathlib import Path

POLICIES_DIR = Path("policies")  # the shipped policies (written only by scripts/ship_policy.py)
PACKAGE_POLICIES_DIR = Path(__file__).resolve().parent.parent / POLICIES_DIR  # this checkout's shipped policies
RUNS_DIR = Path("runs")  # where `cranebench train` writes its runs unless told otherwise
MODEL_FILE = "model.zip"
NORM_FILE = "vecnormalize.pkl"
CONFIG_FILE = "config.json"
STATE_FILE = "checkpoint.json"
META_FILE = "metadata.json"
LOG_FILE = "train_log.csv"
EVAL_FILE = "eval_log.csv"
SB3_LOG_FILE = "sb3_log.csv"  # SB3's logger: PPO's losses, KL, entropy, explained variance, clip fraction
DEMO_FILE = "demonstrations.json"
BEST_DIR = "best"
AVERAGE_DIR = "average"  # `cranebench.averaging`: the weights averaged over the tail of the run
AVERAGE_FILE = "average.pt"
AVERAGE_EVAL_FILE = "average_eval_log.csv"  # the checkpoint evaluation of `average/`

# `cranebench.policies.resolve("NAME+sampled")`: NAME acting with actions sampled from its Gaussian
# policy (its learned std), stored under that name, as ML-Agents' inference did until deterministic
# inference was added in late 2021 (Unity-Technologies/ml-agents pull 5619), so as the paper's
# policies acted in its evaluation. Here so that the report reads the name without the policies.
SAMPLED_SUFFIX = "+sampled"
