"""Domain randomization for training: perturbation parameters drawn per episode from ranges.

`cranebench train --randomize position-noise:radius_m=0:0.16 --randomize slope.grade=0:0.2`
draws, at every reset of every training env, each named parameter uniformly in its range and
runs the episode under those perturbations (the paper names training under such variations as
the next step, sec. V). Ranges use the sensitivity command's syntax, `KIND.PARAM=LO:HI`, or
`KIND:PARAM=LO:HI[,PARAM=LO:HI...]`; the parameters are those of `cranebench.perturbations.KINDS`.
A range that should include the nominal task must include the kind's neutral value (grade 0,
radius 0, scale 1).

Only kinds that change the compiled model in memory can be drawn per episode; a structural kind
(the dynamic vehicle, log properties, ground friction) recompiles the model, and is applied to
every training env with `--perturb` instead. The draws come from a stream of their own per env,
seeded from (the env's first seed, `RANDOMIZATION`) by `cranebench.seeding.stream_rng`, so a run draws the same
sequence every time.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from cranebench.perturbations import KINDS, Perturbation, PerturbationError
from cranebench.seeding import stream_rng
from cranebench.sensitivity import ParamRange, _with_values, parse_params

__all__ = ["parse_randomize", "DomainRandomization"]

RANDOMIZATION = 0xD0A1  # the key of the draws' stream (part of a run's identity: never change it)


def _normalize(text: str) -> list[str]:
    """`KIND:P=LO:HI,Q=LO:HI` -> [`KIND.P=LO:HI`, `KIND.Q=LO:HI`]; `KIND.P=LO:HI` unchanged."""
    head, colon, rest = text.partition(":")
    if colon and "=" not in head and "." not in head:
        return [f"{head}.{part.strip()}" for part in rest.split(",")]
    return [text]


def parse_randomize(texts: tuple[str, ...] | list[str], base_specs: tuple[str, ...] = ()) -> tuple[ParamRange, ...]:
    """The ranges of `--randomize`s, checked as `cranebench sensitivity --param` checks its
    ranges (every corner valid), refusing kinds that recompile the model; PerturbationError
    (one line) otherwise."""
    items = [item for text in texts for item in _normalize(text)]
    try:
        params = parse_params(items, base_specs)
    except PerturbationError as exc:
        raise PerturbationError(str(exc).replace("--param", "--randomize", 1)) from None
    for p in params:
        if KINDS[p.kind].edit_spec is not Perturbation.edit_spec:
            raise PerturbationError(
                f"--randomize {p.name}: {p.kind} recompiles the model and cannot be drawn per episode; "
                f"apply it to every training env with --perturb {p.kind}")
    return params


class DomainRandomization(gym.Wrapper):
    """Before each reset, draws every parameter of `params` uniformly in its range and switches
    the env (a `cranebench.gym_env.CraneGraspGymEnv`) to `base` with those values. `info`
    carries the drawn values as `randomized` ({"kind.param": value})."""

    def __init__(self, env: gym.Env, params: tuple[ParamRange, ...], base: tuple[Perturbation, ...] = ()):
        super().__init__(env)
        if not hasattr(env.unwrapped, "set_perturbations"):
            raise TypeError("domain randomization needs a CraneGraspGymEnv (its perturbations switch at reset)")
        self.params = tuple(params)
        self.base = tuple(base)
        self._rng = stream_rng(0, RANDOMIZATION)
        self._values: dict[str, float] = {}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        if seed is not None:
            self._rng = stream_rng(seed, RANDOMIZATION)
        applied: dict[str, dict[str, Any]] = {}
        self._values = {}
        for p in self.params:
            x = p.value(self._rng.uniform(*p.bounds))
            applied.setdefault(p.kind, {})[p.param] = x
            self._values[p.name] = float(x)
        self.env.unwrapped.set_perturbations(_with_values(self.base, applied))
        obs, info = self.env.reset(seed=seed, options=options)
        info["randomized"] = dict(self._values)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["randomized"] = self._values
        return obs, reward, terminated, truncated, info
