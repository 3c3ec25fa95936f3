"""Collecting CILRS training frames: many episodes stepped in lockstep in one process, the expert and the agent
each asked once per step for all of them (the batching of benchmarks/evaluation.py's engine), one shard per
episode in the layout of agents/cilrs/data.py.

    jobs = plan_jobs(routes, episodes=100, seed=0, round_index=0)          # route + reset seed per episode
    collect(jobs, data_dir="runs/x/data", round_index=0, expert=make_expert("coach"), n_envs=8, store_size=(64, 114))
    collect_parallel(jobs, workers=2, ...)                                 # the same, jobs split over processes

- Round 0 (no agent): the expert drives every step and every frame is kept (recovery noise, when given, is put
  into the EXECUTED action only: agents/cilrs/recovery.py).
- Round r >= 1 (an agent): the agent drives (the expert with probability ``beta`` per step) and the expert labels
  every visited state; ``keep="disagree"`` keeps Roach's critical frames (``disagreement_mask``), ``"all"`` keeps
  every visited frame.
- Episode ``e`` of round ``r`` draws its route and reset seed from ``default_rng([seed, r, e])`` (as
  ``DaggerTrainer``), so a job list is a pure function of its arguments and a killed collection resumes at its
  first unwritten shard, however the jobs were split over workers.

Experts are ``agents.cilrs.dagger``'s (``label(env, obs)``); one with ``label_batch(envs, obs_list)`` (the coach)
labels all lockstep episodes in one forward.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from agents.cilrs.dagger import disagreement_mask
from agents.cilrs.data import FrameRecord, clean_partial, list_shards, read_shard_meta, round_dir, shard_dir, write_shard
from agents.cilrs.model import OBS_KEYS as AGENT_OBS_KEYS
from agents.cilrs.model import resize_frames

KEEP_CHOICES = ("all", "disagree")


@dataclass(frozen=True)
class CollectJob:
    """One collection episode: shard ``ep_{index:05d}`` of its round, a train route driven from ``reset_seed``."""

    index: int
    route: str
    reset_seed: int
    max_steps: Optional[int] = None  # [steps at 10 Hz] cap (None: the route's own end under the env's mode)


def plan_jobs(routes: Sequence[str], episodes: int, *, seed: int, round_index: int,
              max_steps: Optional[int] = None, cover: bool = True) -> List[CollectJob]:
    """``episodes`` jobs. ``cover``: episode e drives routes[e % len(routes)] (every route equally often, whole
    routes: the demonstrations' coverage); else a route drawn at random. The reset seed (traffic, weather, noise)
    is drawn from default_rng([seed, round_index, e]) either way."""
    if episodes < 0 or not routes:
        raise ValueError(f"need episodes >= 0 and at least one route, got {episodes} and {list(routes)}")
    jobs = []
    for e in range(episodes):
        rng = np.random.default_rng([seed, round_index, e])
        pick = int(rng.integers(len(routes)))
        route = routes[e % len(routes)] if cover else routes[pick]
        jobs.append(CollectJob(index=e, route=route, reset_seed=int(rng.integers(2**31 - 1)), max_steps=max_steps))
    return jobs


def store_camera(cameras: np.ndarray, store_size: Optional[Tuple[int, int]]) -> np.ndarray:
    """uint8 (N, H, W, 3) -> uint8 (N, h, w, 3) through the agent's own resize (``resize_frames``)."""
    if store_size is None:
        return np.array(cameras, np.uint8, copy=True)
    x = resize_frames(torch.as_tensor(np.ascontiguousarray(cameras)), tuple(store_size))
    return (x.permute(0, 2, 3, 1) * 255.0).round().clamp(0, 255).to(torch.uint8).numpy()


def expert_labels(expert: Any, envs: Sequence[Any], obs_list: Sequence[Dict[str, np.ndarray]]) -> np.ndarray:
    """(N, 2) expert actions, in one call when the expert labels batches."""
    if hasattr(expert, "label_batch"):
        return np.asarray(expert.label_batch(envs, obs_list), np.float32).reshape(len(obs_list), 2)
    return np.stack([np.asarray(expert.label(env, obs), np.float32) for env, obs in zip(envs, obs_list)])


class _Slot:
    """A running episode: its env, last observation, and the frames it keeps."""

    def __init__(self, job: CollectJob, env: Any, beta: float):
        self.job, self.env = job, env
        self.obs, self.info = env.reset(seed=job.reset_seed, options={"route": job.route})
        self.rng = np.random.default_rng([job.reset_seed, 7])  # beta draws
        self.frames: List[Dict[str, Any]] = []
        self.steps = self.expert_steps = self.noisy_steps = 0
        self.beta = beta
        self.t0 = time.perf_counter()


def collect(jobs: Sequence[CollectJob], *, data_dir: str | os.PathLike, round_index: int, expert: Any,
            env_fn: Callable[[], Any], agent: Any = None, beta: float = 0.0, keep: str = "all",
            acc_threshold: float = 0.2, steer_threshold: Optional[float] = 0.1, n_envs: int = 8,
            store_size: Optional[Tuple[int, int]] = None, log: Callable[[str], None] = print) -> List[Dict[str, Any]]:
    """Drive ``jobs`` (module docstring), ``n_envs`` at a time in lockstep; returns every job's shard meta (those
    written before, read back, and the new ones). ``env_fn()`` makes one env (train split, obs keys of agent and
    expert, recovery noise wrapper if any); ``agent`` has ``act_batch(obs_list)`` (a CILRS)."""
    if keep not in KEEP_CHOICES:
        raise ValueError(f"keep={keep!r}; valid: {list(KEEP_CHOICES)}")
    if agent is None and beta != 1.0 and round_index > 0:
        raise ValueError("rounds >= 1 need an agent to drive (or beta=1: the expert drives every step)")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    rdir = round_dir(data_dir, round_index)
    clean_partial(rdir)
    done = {p.name: read_shard_meta(p) for p in list_shards(rdir)}
    metas: Dict[int, Dict[str, Any]] = {}
    todo = []
    for j in jobs:
        name = shard_dir(data_dir, round_index, j.index).name
        if name in done:
            metas[j.index] = done[name]
        else:
            todo.append(j)
    pending = list(reversed(todo))
    envs = [env_fn() for _ in range(min(n_envs, len(todo)))]
    free = list(envs)
    active: List[_Slot] = []
    expert_only = agent is None
    while pending or active:
        while pending and free:
            active.append(_Slot(pending.pop(), free.pop(), 1.0 if expert_only else beta))
        obs_list = [s.obs for s in active]
        labels = expert_labels(expert, [s.env for s in active], obs_list)
        if expert_only:
            agent_actions = np.full((len(active), 2), np.nan, np.float32)
            keep_mask = np.ones(len(active), bool)
            drive = labels
        else:
            agent_actions = np.asarray(agent.act_batch([{k: o[k] for k in AGENT_OBS_KEYS} for o in obs_list]),
                                       np.float32)
            keep_mask = (np.ones(len(active), bool) if keep == "all" else
                         disagreement_mask(agent_actions, labels, acc_threshold=acc_threshold,
                                           steer_threshold=steer_threshold))
            expert_drives = np.array([s.beta > 0 and s.rng.random() < s.beta for s in active])
            drive = np.where(expert_drives[:, None], labels, agent_actions)
        keep_idx = np.flatnonzero(keep_mask)
        if len(keep_idx):
            cams = store_camera(np.stack([obs_list[i]["camera"] for i in keep_idx]), store_size)
            for c, i in zip(cams, keep_idx):
                o = obs_list[i]
                active[i].frames.append({"camera": c, "speed": float(np.asarray(o["speed"]).reshape(-1)[0]),
                                         "command": int(o["command"]), "action": np.clip(labels[i], -1.0, 1.0),
                                         "agent_action": agent_actions[i]})
        still = []
        for i, s in enumerate(active):
            s.obs, _, term, trunc, s.info = s.env.step(drive[i])
            s.steps += 1
            s.expert_steps += int(expert_only or np.array_equal(drive[i], labels[i]))
            s.noisy_steps += int(bool(s.info.get("recovery_noise", False)))
            capped = s.job.max_steps is not None and s.steps >= s.job.max_steps
            if term or trunc or capped:
                metas[s.job.index] = _finish(s, data_dir, round_index, store_size, ended=term or trunc)
                m = metas[s.job.index]
                log(f"round {round_index} ep {s.job.index}: {m['route']} {m['weather']}: {m['visited_steps']} steps, "
                    f"kept {m['frames']} ({m['termination']}, RC {m['route_completion']:.1f}), "
                    f"{m['steps_per_s']:.0f} steps/s")
                free.append(s.env)
            else:
                still.append(s)
        active = still
    for env in envs:
        env.close()
    return [metas[j.index] for j in jobs]


def _finish(s: _Slot, data_dir, round_index: int, store_size, *, ended: bool) -> Dict[str, Any]:
    shape = (tuple(store_size) + (3,)) if store_size else tuple(np.asarray(s.obs["camera"]).shape)
    record = FrameRecord.from_frames(s.frames, shape)
    m = s.info.get("metrics", {})
    meta = {"round": round_index, "episode": s.job.index, "route": s.job.route, "weather": s.info.get("weather"),
            "reset_seed": s.job.reset_seed, "visited_steps": s.steps, "expert_steps": s.expert_steps,
            "noisy_steps": s.noisy_steps, "beta": s.beta,
            "termination": (s.info.get("termination") or "route_end") if ended else "step_budget",
            "route_completion": float(m.get("route_completion", float("nan"))),
            "steps_per_s": s.steps / max(time.perf_counter() - s.t0, 1e-9)}
    write_shard(record, shard_dir(data_dir, round_index, s.job.index), meta=meta)
    return {**meta, "frames": len(record)}


# ------------------------------------------------------------------------------------------------ processes

def _collect_worker(jobs, kwargs, make, torch_threads, out):
    torch.set_num_threads(torch_threads)
    try:
        parts = make()  # {"expert", "env_fn", "agent"}: built in the worker (a policy is not shared across processes)
        out.put(("ok", collect(jobs, **kwargs, **parts)))
    except BaseException:
        import traceback

        out.put(("error", traceback.format_exc()))


def collect_parallel(jobs: Sequence[CollectJob], *, make: Callable[[], Dict[str, Any]], workers: int = 2,
                     torch_threads: int = 1, **kwargs) -> List[Dict[str, Any]]:
    """``collect`` over ``workers`` spawned processes, job i to worker i % workers. ``make`` is a picklable
    (module-level) function returning ``collect``'s ``expert``, ``env_fn`` and ``agent`` (optional)."""
    if workers <= 1:
        torch.set_num_threads(torch_threads)
        return collect(jobs, **kwargs, **make())
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    parts = [list(jobs[w::workers]) for w in range(workers)]
    procs = [ctx.Process(target=_collect_worker, args=(p, kwargs, make, torch_threads, out), daemon=True)
             for p in parts if p]
    for p in procs:
        p.start()
    metas: List[Dict[str, Any]] = []
    try:
        for _ in procs:
            kind, value = out.get()
            if kind == "error":
                raise RuntimeError(f"collection worker failed:\n{value}")
            metas += value
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    order = {j.index: i for i, j in enumerate(jobs)}
    return sorted(metas, key=lambda m: order[m["episode"]])
