"""The Gymnasium face of the task: perturbations by spec at `gymnasium.make` and per episode at `reset`.

    env = gymnasium.make("cranebench/CraneGrasp-v1", perturbations=["slope:grade=0.1"])
    obs, info = env.reset(seed=0, options={"perturbations": ["mass:scale=1.1", "position-noise"]})
    info["perturbations"]         # ('mass:scale=1.1', 'position-noise:radius_m=0.08,per_step=False')
    info["perturbation_values"]   # this episode's draws, e.g. {'noise_dx_m': ..., ...}
    env.reset(options={"perturbations": []})  # nominal again, from this episode on

A perturbation is a spec as `cranebench eval --perturb` takes it (a preset or a kind, with
parameters; a preset may stand for several perturbations) or a `cranebench.perturbations.Perturbation`.
A bad spec raises the registry's one-line `PerturbationError` and leaves the env as it was.

`reset(options={"perturbations": [...]})` replaces the env's perturbations for that episode and
every later one (an empty list: nominal); a reset without the option keeps those in force. A
switch whose perturbations change the model only in memory (slope, mass, noise, ...) restores the
old ones' changes and applies the new ones; one that adds, removes or changes a perturbation that
edits the MuJoCo spec (dynamic-vehicle, log length or friction, ground friction) recompiles the
physics. Either way the env is in the state a new env made with the new perturbations would be in,
so an episode's outcome depends on its seed and perturbations alone, not on the switches before it.

The registered variants `cranebench/CraneGrasp-<Preset>-v1` are the paper's presets, read from
the package's own `perturbations/` folder (a `perturbations/` folder in the working directory,
which `cranebench eval` would read first, does not change them): see `PRESET_VARIANTS`.

This subclass lives apart from `cranebench.env`, whose source the results store hashes: the
evaluation builds `CraneGraspEnv` directly and never switches perturbations.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from cranebench import PRESET_VARIANTS, variant_id  # noqa: F401  (registered in cranebench/__init__.py)
from cranebench.env import CraneGraspEnv
from cranebench.perturbations import PACKAGE_PRESETS_DIR, Perturbation, PerturbationError, parse_spec


def resolve_perturbations(items: str | Perturbation | Iterable[str | Perturbation] | None,
                          local_presets: bool = True) -> tuple[Perturbation, ...]:
    """Specs (strings) and `Perturbation`s as one tuple of perturbations, in order.

    `local_presets`: whether a `perturbations/` folder in the working directory may define the
    presets named (as for `cranebench eval`); False reads the package's presets alone.
    """
    if items is None:
        return ()
    if isinstance(items, (str, Perturbation)):
        items = (items,)
    directory = None if local_presets else PACKAGE_PRESETS_DIR
    out: list[Perturbation] = []
    for item in items:
        if isinstance(item, Perturbation):
            item.validate()
            out.append(item)
        elif isinstance(item, str):
            out.extend(parse_spec(item, directory))
        else:
            raise PerturbationError(f"a perturbation is a spec such as 'slope:grade=0.1' or a Perturbation, "
                                    f"got {type(item).__name__} {item!r}")
    return tuple(out)


def _edits_spec(p: Perturbation) -> bool:
    return type(p).edit_spec is not Perturbation.edit_spec


class CraneGraspGymEnv(CraneGraspEnv):
    """`CraneGraspEnv` whose perturbations are given as specs and may change at `reset`.

    Takes the arguments of `CraneGraspEnv` (see there), with `perturbations` a sequence of specs
    or `Perturbation`s, and `local_presets` (default True) as in `resolve_perturbations`.
    `info` carries `perturbations` (the spec of each perturbation in force, which
    `cranebench.perturbations.parse_spec` reads back) and `perturbation_values` (the episode's
    per-episode draws).
    """

    def __init__(self, perturbations: Sequence = (), local_presets: bool = True, **kwargs: Any):
        self.local_presets = bool(local_presets)
        resolved = resolve_perturbations(perturbations, self.local_presets)
        self._init_kwargs = kwargs
        super().__init__(perturbations=resolved, **kwargs)
        self._specs = tuple(p.spec_string() for p in self.perturbations)

    def set_perturbations(self, perturbations: Sequence) -> None:
        """Replace the perturbations in force from the next `reset` on (the `reset` option's work)."""
        new = resolve_perturbations(perturbations, self.local_presets)  # raises before anything changes
        old = self.perturbations
        if new == old:
            return
        if [p for p in old if _edits_spec(p)] == [p for p in new if _edits_spec(p)]:
            # The compiled model is the same: undo the old in-memory changes, make the new ones,
            # and recalibrate, as a new env does after compiling.
            for p in reversed(old):
                p.restore(self)
            self.perturbation_saved = {}
            self.perturbations = new
            for p in new:
                p.apply(self)
            self.physics.calibrate()
            self._act_hooks = [p for p in new if hasattr(p, "act")]
            self._deliver_hooks = [p for p in new if hasattr(p, "deliver")]
        else:
            # A structural change: compile anew, as a new env would, keeping the env's own state
            # that outlives an episode (its generators and the selected lesson).
            lesson, rng = self.lesson, self._perturb_rng
            self.close()
            CraneGraspEnv.__init__(self, perturbations=new, **self._init_kwargs)
            self.set_lesson(lesson)
            self._perturb_rng = rng
        self.perturbation_state = {}
        self.perturbation_values = {}
        self._specs = tuple(p.spec_string() for p in new)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if options and options.get("perturbations") is not None:
            self.set_perturbations(options["perturbations"])
        return super().reset(seed=seed, options=options)

    def _info(self, success: bool) -> dict[str, Any]:
        info = super()._info(success)
        info["perturbations"] = self._specs
        info["perturbation_values"] = dict(self.perturbation_values)
        return info
