"""``LockstepVecEnv``: many envs stepped in lockstep by few processes, an SB3 ``VecEnv``.

SB3's ``SubprocVecEnv`` gives every env a process and pickles each observation (a 15 x 96 x 96 BEV) through a
pipe; ``DummyVecEnv`` steps every env in the training process. Here ``workers`` processes each hold a group of
envs and step them one after another per ``step``, writing observations into shared memory; only rewards,
dones and infos travel through the pipes. ``workers=0`` keeps every env in the training process. Either way the
policy sees one batch of ``num_envs`` observations per step, so its forward is batched (the world and the BEV
are numba kernels, cheap next to a process switch: results/ppo_speed.md measures both).

The VecEnv contract is ``DummyVecEnv``'s: env i resets with seed ``seed + i`` after ``seed(seed)``; an env whose
episode ends is reset at once, its last observation in ``info["terminal_observation"]`` and its
``TimeLimit.truncated`` flag set; ``step_wait``'s observations, rewards, dones and infos are copies.
"""
from __future__ import annotations

import multiprocessing as mp
import traceback
import warnings
from collections import OrderedDict
from copy import deepcopy
from typing import Any, Callable, Dict, List, Optional, Sequence, Type

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnv, VecEnvIndices, VecEnvObs
from stable_baselines3.common.vec_env.patch_gym import _patch_env
from stable_baselines3.common.vec_env.util import copy_obs_dict, dict_to_obs, obs_space_info


class EnvGroup:
    """The envs of one process; ``buffers`` (one array per observation key, a row per env of the whole VecEnv)
    receive their observations at rows ``first``, ``first + 1``, ..."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], buffers: Dict[Any, np.ndarray], first: int):
        self.envs = [_patch_env(fn()) for fn in env_fns]
        self.buffers, self.first = buffers, first

    def _write(self, i: int, obs) -> None:
        for key, buffer in self.buffers.items():
            buffer[self.first + i] = obs if key is None else obs[key]

    def spaces(self):
        return self.envs[0].observation_space, self.envs[0].action_space

    def reset(self, seeds: Sequence[Optional[int]], options: Sequence[Dict]) -> List[Dict]:
        infos = []
        for i, env in enumerate(self.envs):
            maybe_options = {"options": options[i]} if options[i] else {}
            obs, info = env.reset(seed=seeds[i], **maybe_options)
            self._write(i, obs)
            infos.append(info)
        return infos

    def step(self, actions: np.ndarray):
        n = len(self.envs)
        rewards, dones = np.zeros(n, dtype=np.float32), np.zeros(n, dtype=bool)
        infos: List[Dict] = []
        reset_infos: List[Optional[Dict]] = [None] * n  # None: the env did not reset
        for i, env in enumerate(self.envs):
            obs, rewards[i], terminated, truncated, info = env.step(actions[i])
            dones[i] = terminated or truncated
            info["TimeLimit.truncated"] = truncated and not terminated
            if dones[i]:
                info["terminal_observation"] = obs
                obs, reset_infos[i] = env.reset()
            self._write(i, obs)
            infos.append(info)
        return rewards, dones, infos, reset_infos

    def env_method(self, name: str, args, kwargs, local: Sequence[int]) -> List[Any]:
        return [getattr(self.envs[i], name)(*args, **kwargs) for i in local]

    def get_attr(self, name: str, local: Sequence[int]) -> List[Any]:
        return [getattr(self.envs[i], name) for i in local]

    def set_attr(self, name: str, value: Any, local: Sequence[int]) -> None:
        for i in local:
            setattr(self.envs[i], name, value)

    def env_is_wrapped(self, wrapper_class: Type[gym.Wrapper], local: Sequence[int]) -> List[bool]:
        from stable_baselines3.common.env_util import is_wrapped

        return [is_wrapped(self.envs[i], wrapper_class) for i in local]

    def close(self) -> None:
        for env in self.envs:
            env.close()


class _InProcess:
    """An ``EnvGroup`` of the training process behind the send/recv calls of a worker."""

    def __init__(self, group: EnvGroup):
        self.group, self.result = group, None

    def send(self, cmd: str, *args) -> None:
        self.result = getattr(self.group, cmd)(*args)

    def recv(self):
        return self.result


class _Worker:
    def __init__(self, ctx, env_fns, shared: Dict[Any, tuple], first: int):
        self.remote, work_remote = ctx.Pipe()
        args = (work_remote, self.remote, CloudpickleWrapper(list(env_fns)), shared, first)
        self.process = ctx.Process(target=_worker_main, args=args, daemon=True)  # dies with the trainer
        self.process.start()
        work_remote.close()

    def send(self, cmd: str, *args) -> None:
        self.remote.send((cmd, args))

    def recv(self):
        ok, value = self.remote.recv()
        if not ok:
            raise RuntimeError(f"a LockstepVecEnv worker failed:\n{value}")
        return value


def _as_arrays(shared: Dict[Any, tuple]) -> Dict[Any, np.ndarray]:
    return OrderedDict((k, np.frombuffer(raw, dtype=dtype).reshape(shape)) for k, (raw, shape, dtype) in shared.items())


def _worker_main(remote, parent_remote, env_fns: CloudpickleWrapper, shared: Dict[Any, tuple], first: int) -> None:
    parent_remote.close()
    group = None
    while True:
        try:
            cmd, args = remote.recv()
        except EOFError:  # the trainer went away
            break
        try:
            if group is None:  # the first command builds the envs, so a failing env_fn reports like any other
                group = EnvGroup(env_fns.var, _as_arrays(shared), first)
            remote.send((True, getattr(group, cmd)(*args)))
        except Exception:  # noqa: BLE001  (sent to the trainer, which raises it)
            remote.send((False, traceback.format_exc()))
        if cmd == "close":
            break
    remote.close()


class LockstepVecEnv(VecEnv):
    """``num_envs = len(env_fns)`` envs over ``workers`` processes (0: all in this one), stepped in lockstep.

    :param env_fns: functions that each make a new env (as for ``DummyVecEnv``).
    :param workers: processes holding the envs, in contiguous groups as even as possible (env i in group
        ``i * workers // num_envs``); 0 steps them in the training process. More workers than cores only adds
        process switches.
    :param start_method: multiprocessing start method for the workers (SB3's default: forkserver where
        available, else spawn).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], *, workers: int = 0,
                 start_method: Optional[str] = None):
        n = len(env_fns)
        if n < 1:
            raise ValueError("LockstepVecEnv needs at least one env_fn")
        if not 0 <= workers <= n:
            raise ValueError(f"workers must be in 0..{n} (0: every env in this process; at most one per env), "
                             f"got {workers}")
        self.workers = workers
        if workers == 0:
            self.bounds = [(0, n)]
            probe = EnvGroup(env_fns, {}, 0)
            obs_space, action_space = probe.spaces()
            self.keys, shapes, dtypes = obs_space_info(obs_space)
            self.buf_obs = OrderedDict((k, np.zeros((n, *shapes[k]), dtype=dtypes[k])) for k in self.keys)
            probe.buffers = self.buf_obs
            self.groups: List[Any] = [_InProcess(probe)]
        else:
            self.bounds = [(w * n // workers, (w + 1) * n // workers) for w in range(workers)]
            ctx = mp.get_context(start_method or ("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"))
            # The spaces come from one env made here (the workers need the buffers' shapes before they start).
            probe_env = _patch_env(env_fns[0]())
            obs_space, action_space = probe_env.observation_space, probe_env.action_space
            probe_env.close()
            self.keys, shapes, dtypes = obs_space_info(obs_space)
            shared = OrderedDict()
            for k in self.keys:
                shape, dtype = (n, *shapes[k]), np.dtype(dtypes[k])
                shared[k] = (ctx.RawArray("B", int(np.prod(shape)) * dtype.itemsize), shape, dtype)
            self.buf_obs = _as_arrays(shared)
            self.groups = [_Worker(ctx, env_fns[lo:hi], shared, lo) for lo, hi in self.bounds]
        self.closed = False
        self.actions: Optional[np.ndarray] = None
        super().__init__(n, obs_space, action_space)

    # -- stepping ------------------------------------------------------------------------------------------------
    def _each(self, cmd: str, per_group: Sequence[tuple]) -> List[Any]:
        for group, args in zip(self.groups, per_group):
            group.send(cmd, *args)
        return [group.recv() for group in self.groups]

    def _obs(self) -> VecEnvObs:
        return dict_to_obs(self.observation_space, copy_obs_dict(self.buf_obs))

    def reset(self) -> VecEnvObs:
        infos = self._each("reset", [(self._seeds[lo:hi], self._options[lo:hi]) for lo, hi in self.bounds])
        self.reset_infos = [info for part in infos for info in part]
        self._reset_seeds()
        self._reset_options()
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        self.actions = np.asarray(actions)
        for group, (lo, hi) in zip(self.groups, self.bounds):
            group.send("step", self.actions[lo:hi])

    def step_wait(self):
        rewards, dones, infos = [], [], []
        for group, (lo, _) in zip(self.groups, self.bounds):
            r, d, info, reset_info = group.recv()
            rewards.append(r)
            dones.append(d)
            infos += info
            for i, one in enumerate(reset_info):
                if one is not None:
                    self.reset_infos[lo + i] = one
        # The workers' infos arrive unpickled (fresh objects); the in-process group's are the envs' own.
        infos = deepcopy(infos) if self.workers == 0 else infos
        return self._obs(), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        if self.closed:
            return
        self._each("close", [()] * len(self.groups))
        for group in self.groups:
            if isinstance(group, _Worker):
                group.process.join(timeout=30)
        self.closed = True

    # -- the per-env calls of the VecEnv API ------------------------------------------------------------------------
    def _by_group(self, indices: VecEnvIndices) -> List[List[int]]:
        """The local indices, per group, of the envs ``indices`` names (in increasing order within a group)."""
        wanted = list(self._get_indices(indices))
        for i in wanted:
            if not 0 <= i < self.num_envs:
                raise IndexError(f"env index {i} out of range for {self.num_envs} envs")
        return [[i - lo for i in wanted if lo <= i < hi] for lo, hi in self.bounds]

    def _gather(self, cmd: str, indices: VecEnvIndices, *args) -> List[Any]:
        local = self._by_group(indices)
        parts = self._each(cmd, [(*args, idx) for idx in local])
        # Back into the caller's order of indices.
        found = {lo + j: value for (lo, _), idx, part in zip(self.bounds, local, parts) for j, value in zip(idx, part)}
        return [found[i] for i in self._get_indices(indices)]

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> List[Any]:
        return self._gather("env_method", indices, method_name, method_args, method_kwargs)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> List[Any]:
        return self._gather("get_attr", indices, attr_name)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._each("set_attr", [(attr_name, value, idx) for idx in self._by_group(indices)])

    def env_is_wrapped(self, wrapper_class: Type[gym.Wrapper], indices: VecEnvIndices = None) -> List[bool]:
        return self._gather("env_is_wrapped", indices, wrapper_class)

    def get_images(self) -> Sequence[Optional[np.ndarray]]:
        if self.render_mode != "rgb_array":
            warnings.warn(f"the render mode is {self.render_mode}, but this method assumes it is `rgb_array` to "
                          "obtain images.")
            return [None for _ in range(self.num_envs)]
        return self.env_method("render")
