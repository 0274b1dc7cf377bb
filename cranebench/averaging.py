"""Averaging a policy's weights over the tail of its training run.

Stochastic weight averaging (Izmailov et al., "Averaging Weights Leads to Wider Optima and Better
Generalization", UAI 2018; in deep RL, Nikishin et al., "Improving Stability in Deep
Reinforcement Learning with Weight Averaging", 2018): the equal-weight mean of the parameters
after each of the last updates of a run, instead of the last update's. The run's training is
unchanged (the mean is kept beside it); only the weights it writes to `average/` differ.

A policy trained under `VecNormalize` reads its observation through running statistics that keep
moving while it trains, so the parameters of two updates act on differently scaled inputs. Each
snapshot's first layers (those of SB3's MLP extractor that read the normalized observation) are
therefore kept in terms of the raw observation: for `W (x - m) / s + b`, `W / s` and
`b - (W / s) m`, and expressed again for the statistics of the moment when the mean is read.
This is exact wherever VecNormalize's `clip_obs` does not bind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["first_layers", "to_raw", "from_raw", "re_express", "WeightAverage"]


def first_layers(state: dict) -> list[str]:
    """The weights that read the normalized observation: layer 0 of each of SB3's MLP extractor nets."""
    return [k for k in state if k.startswith("mlp_extractor.") and k.endswith("_net.0.weight")]


def _scales(stats, epsilon: float):
    import torch

    return (torch.from_numpy(np.sqrt(np.asarray(stats.var, np.float64) + epsilon)),
            torch.from_numpy(np.asarray(stats.mean, np.float64)))


def to_raw(state: dict, stats, epsilon: float) -> dict:
    """`state`'s parameters (float64 copies) with its first layers acting on the raw observation,
    for inputs that were normalized with `stats`'s mean and variance."""
    s, m = _scales(stats, epsilon)
    out = {k: v.detach().double().clone() for k, v in state.items()}
    for w in first_layers(state):
        b = w[: -len("weight")] + "bias"
        out[w] = out[w] / s[None, :]
        out[b] = out[b] - out[w] @ m
    return out


def from_raw(state: dict, stats, epsilon: float) -> dict:
    """The inverse of `to_raw`: first layers acting on observations normalized with `stats`."""
    s, m = _scales(stats, epsilon)
    out = {k: v.clone() for k, v in state.items()}
    for w in first_layers(state):
        b = w[: -len("weight")] + "bias"
        out[b] = out[b] + out[w] @ m  # the raw W
        out[w] = out[w] * s[None, :]
    return out


def re_express(state: dict, stats, target, epsilon: float) -> dict:
    """`state`'s parameters (float64) computing the same function of the raw observation when its
    inputs are normalized with `target`'s mean and variance instead of `stats`'s."""
    return from_raw(to_raw(state, stats, epsilon), target, epsilon)


class WeightAverage:
    """The running equal-weight mean of a policy's parameters, each snapshot taken in raw-observation
    terms (`to_raw`); `add` once per update, `state_for` to read it for the current statistics."""

    def __init__(self, start_step: int):
        self.start_step = int(start_step)
        self.count = 0
        self.first_step: int | None = None
        self.last_step: int | None = None
        self.last_update: int | None = None  # PPO's update counter at the last snapshot
        self._sum: dict | None = None

    def add(self, state: dict, stats, epsilon: float, step: int, update: int) -> bool:
        """Add the parameters `state` (normalized by `stats`) after update number `update`, at agent
        step `step`; whether they were added (not before `start_step`, and each update once)."""
        if step < self.start_step or update == self.last_update:
            return False
        raw = to_raw(state, stats, epsilon)
        if self._sum is None:
            self._sum = raw
            self.first_step = int(step)
        else:
            for k, v in raw.items():
                self._sum[k] += v
        self.count += 1
        self.last_step, self.last_update = int(step), int(update)
        return True

    def state_for(self, stats, epsilon: float, like: dict) -> dict:
        """The mean, expressed for observations normalized with `stats`, in the dtypes of `like`."""
        if not self.count:
            raise ValueError("no weights averaged yet")
        mean = from_raw({k: v / self.count for k, v in self._sum.items()}, stats, epsilon)
        return {k: mean[k].to(like[k].dtype) for k in like}

    def save(self, path: Path) -> None:
        import torch

        from cranebench.store import atomic_path

        with atomic_path(Path(path)) as tmp:
            torch.save({"start_step": self.start_step, "count": self.count, "first_step": self.first_step,
                        "last_step": self.last_step, "last_update": self.last_update, "sum": self._sum}, tmp)

    @classmethod
    def load(cls, path: Path, start_step: int) -> "WeightAverage":
        """The average saved at `path`, with the start step it was begun from (a resume that changes
        the run's total steps keeps what was averaged); a fresh one from `start_step` if none."""
        import torch

        if not Path(path).exists():
            return cls(start_step)
        saved = torch.load(path, weights_only=True)
        average = cls(saved["start_step"])
        average.count, average._sum = saved["count"], saved["sum"]
        average.first_step, average.last_step = saved["first_step"], saved["last_step"]
        average.last_update = saved["last_update"]
        return average
