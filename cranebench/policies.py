"""Resolving a POLICY argument to something that acts on a batch of observations.

POLICY is `scripted`, `random`, a name in `policies/`, a path to a saved SB3 policy (a
folder with `model.zip` and `vecnormalize.pkl`, or a `.zip` file), or `package.module:Name`, a
controller of one's own: a class (or a callable without arguments) importable by that name, whose
instances have `reset()` (called at the start of each episode) and `predict(obs) -> action`, as
`cranebench.controllers.ScriptedController` does. It runs through the same episodes and store as
`scripted`, under the name `package.module.Name`, its hash the module's source; it must be
deterministic given the observations (the episode's seed reaches the env alone), and importable
in the evaluation's worker processes (an installed package, or a folder on `sys.path`).

A trained policy acts with its Gaussian's mean. `POLICY+sampled` acts with actions drawn from
that Gaussian (its learned std), each episode's draws seeded by the episode (`cranebench.seeding`),
and is stored under that name: how ML-Agents, the paper's toolkit, ran a policy until deterministic
inference was added in late 2021 (Unity-Technologies/ml-agents pull 5619).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import json
import pickle
import re
import subprocess
import zipfile
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

import numpy as np

from cranebench.artifacts import BEST_DIR, PACKAGE_POLICIES_DIR, POLICIES_DIR, SAMPLED_SUFFIX
from cranebench.seeding import ACTIONS, stream_rng

BUILTIN = ("scripted", "random")
CONTROLLER_SPEC = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*$")  # package.module:Name


class PolicyError(ValueError):
    """An unknown or unreadable policy; the message says what is valid."""


@dataclass(frozen=True)
class PolicyRef:
    name: str  # key in the results store
    kind: str  # "scripted", "random", "sb3" or "controller"
    model_path: Path | None = None
    norm_path: Path | None = None
    sha256: str = ""
    n_stack: int = 8
    target: str = ""  # a controller's package.module:Name
    # How an SB3 policy acts: "mean" (its Gaussian's mean, SB3's deterministic predict) or
    # "sampled" (drawn from its Gaussian, seeded by the episode: `POLICY+sampled`).
    actions: str = "mean"


def _available(dirs: list[Path]) -> list[str]:
    names = set()
    for d in dirs:
        if d.is_dir():
            names |= {p.name for p in d.iterdir() if (p / "model.zip").exists()}
    return sorted(names)


def _hash(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.read_bytes())
    return h.hexdigest()


def resolve(policy: str) -> PolicyRef:
    """Find POLICY; raise PolicyError naming the valid choices. `POLICY+sampled` (unless a path of
    that name exists) is POLICY acting with sampled actions, stored under its own name."""
    if policy.endswith(SAMPLED_SUFFIX) and not Path(policy).exists():
        base = policy[:-len(SAMPLED_SUFFIX)]
        ref = resolve(base)
        if ref.kind != "sb3" or ref.actions != "mean":
            raise PolicyError(f"{policy!r}: {SAMPLED_SUFFIX} samples the actions of a trained SB3 policy's Gaussian; "
                              f"{base!r} is {'already sampled' if ref.kind == 'sb3' else 'a ' + ref.kind + ' controller'}")
        return dataclasses.replace(ref, name=ref.name + SAMPLED_SUFFIX, actions="sampled")
    if policy in BUILTIN:
        return PolicyRef(policy, policy)
    if CONTROLLER_SPEC.match(policy) and not Path(policy).exists():
        module = load_controller(policy)[1]
        source = inspect.getsourcefile(module)
        sha = _hash([Path(source)]) if source else ""
        return PolicyRef(policy.replace(":", "."), "controller", sha256=sha, target=policy)
    dirs = [POLICIES_DIR, PACKAGE_POLICIES_DIR]
    path = Path(policy)
    if not path.exists():
        for d in dirs:
            if (d / policy / "model.zip").exists():
                path = d / policy
                break
        else:
            valid = ", ".join([*BUILTIN, *_available(dirs)])
            raise PolicyError(f"unknown policy {policy!r}; valid: {valid}, or a path to a saved SB3 policy")
    if path.is_dir():
        model, norm, name = path / "model.zip", path / "vecnormalize.pkl", path.name
        if not model.exists():
            raise PolicyError(f"{path} holds no model.zip; a policy folder has model.zip and vecnormalize.pkl")
    else:
        model, norm, name = path, path.with_name("vecnormalize.pkl"), path.stem
    if not zipfile.is_zipfile(model):
        raise PolicyError(f"{model} is not a saved SB3 policy (not a zip archive)")
    if not norm.exists():
        # Without its observation statistics a policy sees unscaled inputs and fails every episode.
        raise PolicyError(f"{model.parent} holds no vecnormalize.pkl beside {model.name}; a saved policy needs the "
                          "observation statistics it was trained with (model.zip and vecnormalize.pkl)")
    n_stack = 8
    config = model.parent / "config.json"
    run_config = model.parent.parent / "config.json"
    if model.parent.name == BEST_DIR and run_config.exists():
        # A run's best checkpoint: named after its run, so two runs' best/ never meet under one
        # name in a results store, and configured as its run.
        if path.is_dir():
            name = f"{model.parent.parent.name}-{BEST_DIR}"
        if not config.exists():
            config = run_config
    if config.exists():
        n_stack = int(json.loads(config.read_text())["config"].get("n_stack", 8))
    return PolicyRef(name, "sb3", model, norm, _hash([model, norm]), n_stack)


def load_controller(target: str) -> tuple[Callable[[], Any], ModuleType]:
    """(factory, module) of a controller given as `package.module:Name`; PolicyError if it is not one."""
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise PolicyError(f"cannot import {module_name!r} for the controller {target!r}: {exc}") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise PolicyError(f"{module_name} has no controller {attr!r} (a class, or a callable without arguments, "
                          "whose instances have reset() and predict(obs))")
    return factory, module


def shipped_policy(path: Path | str, root: Path | None = None) -> bool:
    """Whether `path` is (or lies in) a policy shipped with the repository: a folder of its `policies/`
    (`root`) that git tracks. Without git to ask, every folder there counts as shipped."""
    root = (root or PACKAGE_POLICIES_DIR).resolve()
    p = Path(path).resolve()
    if root not in p.parents:
        return False
    try:
        out = subprocess.run(["git", "ls-files", "--", str(p)], cwd=root, capture_output=True, text=True,
                             timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return True
    return out.returncode != 0 or bool(out.stdout.strip())


# Every policy forward of an SB3 policy covers this many rows, the last chunk zero-padded: torch
# picks its matrix kernels by the row count (here a 1-row forward differs from an 8-row one in the
# last bits of the actions, and so in the episode), so a fixed count makes each env's actions
# the same whatever else its call holds: records do not depend on --batch, the worker count or
# which episodes share a call.
POLICY_ROWS = 8


class _NoOptimizer:
    """Stands in for the policy's optimizer when it is loaded to act: nothing is trained."""

    def __init__(self, *args, **kwargs):
        pass


def _zero_schedule(_progress: float) -> float:
    return 0.0


def _load_sb3_policy(path: Path):
    """The policy network of a saved PPO model, for acting: the weights of `PPO.load`'s, without
    building the algorithm, its optimizer (whose first construction imports torch's compiler,
    about 2 s) or the orthogonal initialisation the weights then overwrite (about 1.8 s of QR
    decompositions on a worker's first load). None where the archive is not a plain
    `ActorCriticPolicy`'s; the caller then falls back to `PPO.load`."""
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.save_util import load_from_zip_file

    data, params, _ = load_from_zip_file(path, device="cpu", print_system_info=False)
    cls = data.get("policy_class") if data else None
    if not (isinstance(cls, type) and issubclass(cls, ActorCriticPolicy)) or not params or "policy" not in params:
        return None
    kwargs = dict(data.get("policy_kwargs") or {})
    kwargs.pop("device", None)
    net_arch = kwargs.get("net_arch")
    if net_arch and isinstance(net_arch, list) and isinstance(net_arch[0], dict):  # SB3's old format
        kwargs["net_arch"] = net_arch[0]
    kwargs.update(ortho_init=False, optimizer_class=_NoOptimizer, optimizer_kwargs={})
    policy = cls(data["observation_space"], data["action_space"], _zero_schedule,
                 use_sde=bool(data.get("use_sde", False)), **kwargs)
    policy.load_state_dict(params["policy"])  # strict: every weight the archive holds, no other
    policy.set_training_mode(False)
    return policy


class _LoadedModel:
    """What `BatchActor.model` offers of an SB3 model: its `policy` and `predict`."""

    def __init__(self, policy):
        self.policy = policy

    def predict(self, observation, deterministic: bool = False):
        return self.policy.predict(observation, deterministic=deterministic)


class BatchActor:
    """Acts for a batch of env slots: `reset(slot, episode_seed)` then `act(slots, obs) -> actions`."""

    def __init__(self, ref: PolicyRef):
        self.ref = ref
        self._ctrl: dict[int, object] = {}
        self._noise: dict[int, np.random.Generator] | None = None  # each slot's action noise (sampled actions)
        if ref.kind == "sb3":
            import torch

            torch.set_num_threads(1)
            try:
                try:
                    policy = _load_sb3_policy(ref.model_path)
                except Exception:  # not loadable this way: PPO.load's own checks and messages
                    policy = None
                if policy is None:
                    from stable_baselines3 import PPO

                    policy = PPO.load(ref.model_path, device="cpu").policy
                    policy.set_training_mode(False)
            except Exception as exc:  # SB3 raises many kinds on a damaged archive
                raise PolicyError(f"cannot load policy {ref.model_path}: {type(exc).__name__}: {exc}") from None
            self.model = _LoadedModel(policy)
            self._forward = self._mean_action if _plain_gaussian(policy) else self._predict
            if ref.actions == "sampled":
                if not _plain_gaussian(policy):
                    raise PolicyError(f"{ref.model_path}: {SAMPLED_SUFFIX} needs a plain diagonal Gaussian policy "
                                      "(PPO's default, without gSDE or squashing)")
                self._forward = self._raw_mean  # the noise is added, and the sum clipped, per slot in `act`
                self._std = policy.log_std.detach().exp().numpy().astype(np.float64)
                self._noise = {}
            self.norm = None
            if ref.norm_path is not None:
                try:
                    with open(ref.norm_path, "rb") as f:
                        self.norm = pickle.load(f)
                except Exception as exc:
                    raise PolicyError(f"cannot read normalization statistics {ref.norm_path}: {exc}") from None
                self.norm.training = False  # frozen statistics at evaluation
        elif ref.kind == "scripted":
            from cranebench.model import load_model

            self._nominal = load_model()  # the controller knows the nominal model only
        elif ref.kind == "controller":
            self._factory = load_controller(ref.target)[0]

    def reset(self, slot: int, episode_seed: int) -> None:
        from cranebench.controllers import RandomController, ScriptedController

        if self._noise is not None:
            self._noise[slot] = stream_rng(episode_seed, ACTIONS)
        if self.ref.kind == "scripted":
            ctrl = self._ctrl.get(slot) or ScriptedController(self._nominal)
            ctrl.reset()
            self._ctrl[slot] = ctrl
        elif self.ref.kind == "random":
            self._ctrl[slot] = RandomController(seed=episode_seed)
        elif self.ref.kind == "controller":
            ctrl = self._ctrl.get(slot) or self._factory()
            ctrl.reset()
            self._ctrl[slot] = ctrl

    def act(self, slots: list[int], obs: np.ndarray) -> np.ndarray:
        if self.ref.kind == "sb3":
            x = self.norm.normalize_obs(obs) if self.norm is not None else obs  # row by row
            n = len(x)
            out = []
            for start in range(0, n, POLICY_ROWS):  # forwards of POLICY_ROWS rows (see there)
                rows = x[start:start + POLICY_ROWS]
                if len(rows) < POLICY_ROWS:
                    rows = np.concatenate([rows, np.zeros((POLICY_ROWS - len(rows), *rows.shape[1:]), rows.dtype)])
                out.append(self._forward(rows)[:min(POLICY_ROWS, n - start)])
            actions = np.asarray(np.concatenate(out), dtype=np.float64)
            if self._noise is not None:  # each slot's own stream, whatever the batch it is in
                space = self.model.policy.action_space
                for row, slot in enumerate(slots):
                    actions[row] += self._std * self._noise[slot].standard_normal(len(self._std))
                actions = np.clip(actions, space.low, space.high)
            return actions
        return np.stack([self._ctrl[s].predict(o) for s, o in zip(slots, obs)])

    def _predict(self, x: np.ndarray) -> np.ndarray:
        actions, _ = self.model.policy.predict(x, deterministic=True)
        return actions

    def _mean_action(self, x: np.ndarray) -> np.ndarray:
        """`policy.predict(x, deterministic=True)` of a plain Gaussian policy, bit for bit, without
        its per-call overhead (checks, mode switches, building the distribution): the mean action,
        clipped to the action space."""
        space = self.model.policy.action_space
        return np.clip(self._raw_mean(x), space.low, space.high)

    def _raw_mean(self, x: np.ndarray) -> np.ndarray:
        """The Gaussian's mean action of a plain Gaussian policy, before any clipping."""
        import torch
        from stable_baselines3.common.policies import BaseModel

        policy = self.model.policy
        with torch.no_grad():
            features = BaseModel.extract_features(policy, torch.as_tensor(x), policy.pi_features_extractor)
            mean = policy.action_net(policy.mlp_extractor.forward_actor(features))
        return mean.numpy().reshape((-1, *policy.action_space.shape))


def _plain_gaussian(policy) -> bool:
    """Whether `policy`'s deterministic action is its action net's output, clipped (PPO's default:
    a diagonal Gaussian, no squashing, no state-dependent exploration, a Box action space)."""
    from gymnasium import spaces
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy

    return (type(policy).get_distribution is ActorCriticPolicy.get_distribution
            and type(policy)._predict is ActorCriticPolicy._predict
            and isinstance(policy.action_dist, DiagGaussianDistribution) and not policy.squash_output
            and not getattr(policy, "use_sde", False) and isinstance(policy.action_space, spaces.Box))
