"""A vectorized env that packs several environments into each worker process.

SB3's SubprocVecEnv runs one process per environment; with 8 environments on 2 cores the pipe
round trips and context switches cost more than they save. Here `n_workers` processes each step
a slice of the environments in a loop, with one round trip per worker and step. The shared-memory
kind can step one slice in the calling process itself (`in_process`), which otherwise only waits
while the workers step.
"""

from __future__ import annotations

import multiprocessing as mp
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.vec_env.base_vec_env import (
    CloudpickleWrapper,
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)


def _serve(cmd: str, data, envs: list, reply: Callable[[Any], None]) -> bool:
    """The commands every worker kind answers alike, answered through `reply`; False once `close`
    has closed the envs (it has no answer)."""
    if cmd == "call":
        name, args, kwargs, local = data
        # Through the wrappers (TimeLimit, the grasp potential) to the env that has the method,
        # as SB3's in-process vec env reaches it.
        reply([envs[i].get_wrapper_attr(name)(*args, **kwargs) for i in local])
    elif cmd == "get":
        name, local = data
        reply([envs[i].get_wrapper_attr(name) for i in local])
    elif cmd == "set":
        name, value, local = data
        for i in local:
            envs[i].set_wrapper_attr(name, value)
        reply(None)
    elif cmd == "wrapped":
        cls, local = data
        reply([is_wrapped(envs[i], cls) for i in local])
    elif cmd == "spaces":
        reply((envs[0].observation_space, envs[0].action_space))
    elif cmd == "close":
        for env in envs:
            env.close()
        return False
    else:
        raise ValueError(f"unknown vec env command {cmd!r}")
    return True


def _worker(remote, parent_remote, fns: CloudpickleWrapper) -> None:
    parent_remote.close()
    envs = [fn() for fn in fns.var]
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "step":
                out = []
                for env, action in zip(envs, data):
                    obs, reward, terminated, truncated, info = env.step(action)
                    done = terminated or truncated
                    info["TimeLimit.truncated"] = truncated and not terminated
                    reset_info = {}
                    if done:
                        info["terminal_observation"] = obs
                        obs, reset_info = env.reset()
                    out.append((obs, reward, done, info, reset_info))
                remote.send(out)
            elif cmd == "reset":
                remote.send([env.reset(seed=s, **({"options": o} if o else {})) for env, (s, o) in zip(envs, data)])
            elif not _serve(cmd, data, envs, remote.send):  # closed
                remote.close()
                return
    except (KeyboardInterrupt, EOFError):
        pass


class BatchedSubprocVecEnv(VecEnv):
    """`len(env_fns)` environments in `n_workers` processes (default: one per core, at most 2)."""

    def __init__(self, env_fns: list[Callable[[], gym.Env]], n_workers: int = 2, start_method: str = "forkserver"):
        n = len(env_fns)
        n_workers = max(1, min(n_workers, n))
        self._slices = [list(s) for s in np.array_split(np.arange(n), n_workers)]
        ctx = mp.get_context(start_method)
        self.remotes, self.processes = [], []
        for part in self._slices:
            remote, work_remote = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(work_remote, remote, CloudpickleWrapper([env_fns[i] for i in part])),
                               daemon=True)
            proc.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(proc)
        self.remotes[0].send(("spaces", None))
        observation_space, action_space = self.remotes[0].recv()
        super().__init__(n, observation_space, action_space)
        self.closed = False

    def _owners(self, indices) -> dict[int, list[int]]:
        """Worker -> local indices of the environments in `indices`."""
        owners: dict[int, list[int]] = {}
        for i in self._get_indices(indices):
            for w, part in enumerate(self._slices):
                if i in part:
                    owners.setdefault(w, []).append(part.index(i))
        return owners

    def step_async(self, actions: np.ndarray) -> None:
        for remote, part in zip(self.remotes, self._slices):
            remote.send(("step", [actions[i] for i in part]))

    def step_wait(self) -> VecEnvStepReturn:
        results = [r for remote in self.remotes for r in remote.recv()]
        obs, rewards, dones, infos, reset_infos = zip(*results)
        self.reset_infos = list(reset_infos)
        return np.stack(obs), np.array(rewards, dtype=np.float32), np.array(dones), list(infos)

    def reset(self) -> VecEnvObs:
        for remote, part in zip(self.remotes, self._slices):
            remote.send(("reset", [(self._seeds[i], self._options[i]) for i in part]))
        results = [r for remote in self.remotes for r in remote.recv()]
        obs, self.reset_infos = zip(*results)
        self.reset_infos = list(self.reset_infos)
        self._reset_seeds()
        self._reset_options()
        return np.stack(obs)

    def _gather(self, cmd: str, payload: Callable[[list[int]], Any], indices) -> list[Any]:
        owners = self._owners(indices)
        for w, local in owners.items():
            self.remotes[w].send((cmd, payload(local)))
        out = []
        for w in owners:
            out.extend(self.remotes[w].recv())
        return out

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        return self._gather("call", lambda local: (method_name, method_args, method_kwargs, local), indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._gather("get", lambda local: (attr_name, local), indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        owners = self._owners(indices)
        for w, local in owners.items():
            self.remotes[w].send(("set", (attr_name, value, local)))
        for w in owners:
            self.remotes[w].recv()

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._gather("wrapped", lambda local: (wrapper_class, local), indices)

    def close(self) -> None:
        if self.closed:
            return
        for remote in self.remotes:
            remote.send(("close", None))
        for proc in self.processes:
            proc.join()
        self.closed = True


def _answer_shared(cmd: str, data, envs: list, part: list[int], arr: dict[str, np.ndarray],
                   reply: Callable[[Any], None]) -> bool:
    """Answer one command for the environments `part` of the batch (`envs`, in that order), with
    observations, actions, rewards and dones in the arrays `arr` of the whole batch; False once
    `close` has closed the envs."""
    if cmd == "step":
        obs, actions, rewards, dones = arr["obs"], arr["actions"], arr["rewards"], arr["dones"]
        done_infos = []
        for env, i in zip(envs, part):
            o, reward, terminated, truncated, info = env.step(actions[i])
            done = terminated or truncated
            if done:
                info["TimeLimit.truncated"] = truncated and not terminated
                info["terminal_observation"] = o
                o, reset_info = env.reset()
                done_infos.append((i, info, reset_info))
            obs[i] = o
            rewards[i] = reward
            dones[i] = done
        reply(done_infos)
    elif cmd == "reset":
        obs, infos = arr["obs"], []
        for env, i, (s, o) in zip(envs, part, data):
            obs[i], info = env.reset(seed=s, **({"options": o} if o else {}))
            infos.append(info)
        reply(infos)
    else:
        return _serve(cmd, data, envs, reply)
    return True


def _shared_worker(remote, parent_remote, fns: CloudpickleWrapper, part: list[int], names: dict, shapes: dict) -> None:
    """Step the environments `part` of the batch, exchanging arrays through shared memory."""
    from multiprocessing import shared_memory

    parent_remote.close()
    envs = [fn() for fn in fns.var]
    blocks = {k: shared_memory.SharedMemory(name=v) for k, v in names.items()}
    arr = {k: np.ndarray(shapes[k][0], dtype=shapes[k][1], buffer=blocks[k].buf) for k in blocks}
    try:
        while True:
            cmd, data = remote.recv()
            if not _answer_shared(cmd, data, envs, part, arr, remote.send):  # closed
                remote.close()
                return
    except (KeyboardInterrupt, EOFError):
        pass
    finally:
        for block in blocks.values():
            block.close()


class _InProcess:
    """A worker in the calling process, behind a connection's `send` and `recv`: `send` answers the
    command at once, here, and `recv` returns the answer."""

    def __init__(self, envs: list, part: list[int], arr: dict[str, np.ndarray]):
        self._envs, self._part, self._arr = envs, part, arr
        self._answers: list[Any] = []

    def send(self, message) -> None:
        cmd, data = message
        _answer_shared(cmd, data, self._envs, self._part, self._arr, self._answers.append)

    def recv(self) -> Any:
        return self._answers.pop(0)


class SharedMemoryVecEnv(BatchedSubprocVecEnv):
    """Like `BatchedSubprocVecEnv`, but observations, actions, rewards and dones travel through
    shared memory, and only the infos of finished episodes are pickled.

    The infos of the other environments are empty dicts: SB3's PPO and VecMonitor, and the
    training callbacks, read infos only where an episode ended (success, termination, energy,
    `terminal_observation`, `TimeLimit.truncated`).

    With `in_process`, the last of the `n_workers` slices steps in the calling process, after the
    worker processes have been sent theirs: on 2 cores, one worker process and the caller step
    the envs while the caller would otherwise only wait, with one process fewer to wake and
    schedule (`benchmarks/train_throughput.py`). The trajectories are the same either way.
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]], n_workers: int = 2, start_method: str = "forkserver",
                 in_process: bool = False):
        from multiprocessing import shared_memory

        probe = env_fns[0]()
        observation_space, action_space = probe.observation_space, probe.action_space
        probe.close()
        n = len(env_fns)
        shapes = {"obs": ((n, *observation_space.shape), np.float32), "actions": ((n, *action_space.shape), np.float64),
                  "rewards": ((n,), np.float64), "dones": ((n,), np.bool_)}
        self._blocks = {k: shared_memory.SharedMemory(create=True, size=max(1, int(np.prod(s)) * np.dtype(t).itemsize))
                        for k, (s, t) in shapes.items()}
        self._arr = {k: np.ndarray(shapes[k][0], dtype=shapes[k][1], buffer=self._blocks[k].buf) for k in shapes}
        names = {k: b.name for k, b in self._blocks.items()}
        n_workers = max(1, min(n_workers, n))
        self._slices = [list(s) for s in np.array_split(np.arange(n), n_workers)]
        ctx = mp.get_context(start_method)
        self.remotes, self.processes = [], []
        for part in self._slices[:-1] if in_process else self._slices:
            remote, work_remote = ctx.Pipe()
            proc = ctx.Process(target=_shared_worker, daemon=True,
                               args=(work_remote, remote, CloudpickleWrapper([env_fns[i] for i in part]), part, names, shapes))
            proc.start()
            work_remote.close()
            self.remotes.append(remote)
            self.processes.append(proc)
        if in_process:  # last, so that `step_async` has sent the worker processes theirs first
            part = self._slices[-1]
            self.remotes.append(_InProcess([env_fns[i]() for i in part], part, self._arr))
        VecEnv.__init__(self, n, observation_space, action_space)
        self.closed = False

    def step_async(self, actions: np.ndarray) -> None:
        self._arr["actions"][:] = actions
        for remote in self.remotes:
            remote.send(("step", None))

    def step_wait(self) -> VecEnvStepReturn:
        infos = [{} for _ in range(self.num_envs)]
        self.reset_infos = [{} for _ in range(self.num_envs)]
        for remote in self.remotes:
            for i, info, reset_info in remote.recv():
                infos[i], self.reset_infos[i] = info, reset_info
        a = self._arr
        return a["obs"].copy(), a["rewards"].astype(np.float32), a["dones"].copy(), infos

    def reset(self) -> VecEnvObs:
        for remote, part in zip(self.remotes, self._slices):
            remote.send(("reset", [(self._seeds[i], self._options[i]) for i in part]))
        self.reset_infos = [info for remote in self.remotes for info in remote.recv()]
        self._reset_seeds()
        self._reset_options()
        return self._arr["obs"].copy()

    def close(self) -> None:
        if self.closed:
            return
        super().close()
        for block in self._blocks.values():
            block.close()
            block.unlink()
