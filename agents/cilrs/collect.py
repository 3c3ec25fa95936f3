"""Collecting CILRS training frames: many episodes stepped in lockstep in one process, the expert and the agent
each asked once per step for all of them (the batching of benchmarks/evaluation.py's engine), one shard per
episode in the layout of agents/cilrs/data.py. ``DaggerTrainer`` (agents/cilrs/dagger.py) collects its rounds
through ``collect``; so does the recipe (benchmarks/cilrs_recipe.py).

    jobs = plan_jobs(routes, episodes=100, seed=0, round_index=0)          # route + reset seed per episode
    collect(jobs, data_dir="runs/x/data", round_index=0, expert=make_expert("coach"), n_envs=8, store_size=(64, 114))
    collect_parallel(jobs, workers=2, ...)                                 # the same, jobs split over processes
    collect(iter_jobs(routes, seed=0, round_index=1, cover=False), ..., agent=agent, step_budget=10_000)

- Round 0 (no agent): the expert drives every step and every frame is kept (recovery noise, when given, is put
  into the EXECUTED action only: agents/cilrs/recovery.py).
- Round r >= 1 (an agent): the agent drives (the expert with probability ``beta`` per step, Ross et al. 2011;
  ``ConstantBeta``, ``LinearBeta`` give beta per round) and the expert labels every visited state;
  ``keep="disagree"`` keeps Roach's critical frames (``disagreement_mask``), ``"all"`` keeps every visited frame.
- Episode ``e`` of round ``r`` draws its route and reset seed from ``default_rng([seed, r, e])``, so a job list
  is a pure function of its arguments and a killed collection resumes at its first unwritten shard, however the
  jobs were split over workers. An episode's beta draws come from ``default_rng([reset_seed, 7])``.
- ``step_budget``: the round ends once this many steps are driven, counting the shards written before; jobs are
  taken from the (possibly endless) job iterable while steps are left, and the episodes still running when the
  budget is spent end with termination ``"step_budget"``. With ``n_envs=1`` these are the episodes a sequential
  loop drives (episode e capped at the steps left); with more, the last episodes are cut at other lengths.

Experts are agents/cilrs/experts.py's (``label(env, obs)``); one with ``label_batch(envs, obs_list)`` (the coach)
labels all lockstep episodes in one forward; ``distill=True`` stores its ``distill_targets`` with each kept frame.
"""
from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from agents.cilrs.data import FrameRecord, clean_partial, list_shards, read_shard_meta, round_dir, shard_dir, write_shard
from agents.cilrs.model import OBS_KEYS as AGENT_OBS_KEYS
from agents.cilrs.model import image_size_for, resize_frames
from carlalite_env.world.routes import RANDOM_ROUTE

KEEP_CHOICES = ("all", "disagree")
StoreSize = Union[int, Tuple[int, int], None]


# ------------------------------------------------------------------------------------ who drives, what is kept

@dataclass(frozen=True)
class ConstantBeta:
    """The expert drives each step of DAgger round r >= 1 with probability ``beta`` (0: the agent always drives)."""

    beta: float = 0.0

    def __call__(self, round_index: int) -> float:
        return 1.0 if round_index == 0 else float(self.beta)


@dataclass(frozen=True)
class LinearBeta:
    """beta_r = max(0, 1 - r / rampdown_rounds), as imitation's LinearBetaSchedule."""

    rampdown_rounds: int

    def __call__(self, round_index: int) -> float:
        if self.rampdown_rounds <= 0:
            return 1.0 if round_index == 0 else 0.0
        return float(min(1.0, max(0.0, 1.0 - round_index / self.rampdown_rounds)))


def disagreement_mask(agent_actions: np.ndarray, expert_actions: np.ndarray, *, acc_threshold: float = 0.2,
                      steer_threshold: Optional[float] = 0.1) -> np.ndarray:
    """True where the frame is "critical": |acc_a - acc_e| > acc_threshold or |steer_a - steer_e| > steer_threshold.

    Arrays (..., 2) = (acc, steer); returns (...) bool. acc 0.2 is Roach's rule; the steer term is ours (lateral
    mistakes are what make a camera agent leave its lane); ``steer_threshold=None`` gives Roach's acc-only rule.
    """
    a, e = np.asarray(agent_actions, np.float64), np.asarray(expert_actions, np.float64)
    mask = np.abs(a[..., 0] - e[..., 0]) > acc_threshold
    if steer_threshold is not None:
        mask |= np.abs(a[..., 1] - e[..., 1]) > steer_threshold
    return mask


# --------------------------------------------------------------------------------------------------- jobs

@dataclass(frozen=True)
class CollectJob:
    """One collection episode: shard ``ep_{index:05d}`` of its round, a train route driven from ``reset_seed``."""

    index: int
    route: str
    reset_seed: int
    max_steps: Optional[int] = None  # [steps at 10 Hz] cap (None: the route's own end under the env's mode)


def iter_jobs(routes: Sequence[str], *, seed: int, round_index: int, max_steps: Optional[int] = None,
              cover: bool = True, random_share: float = 0.0) -> Iterator[CollectJob]:
    """Jobs 0, 1, ... without end (``plan_jobs`` takes the first n): ``cover``: the k-th episode on a benchmark
    route drives routes[k % len(routes)] (every route equally often: the demonstrations' coverage); else a route
    drawn at random. ``random_share``: about this share of the episodes drive a fresh route of the split's towns
    instead (route "random", drawn by the env from the reset seed: more bends and junctions than the benchmark's
    routes show). The reset seed (traffic, weather, noise) is drawn from default_rng([seed, round_index, e])."""
    if not routes:
        raise ValueError("need at least one route")
    if not 0.0 <= random_share <= 1.0:
        raise ValueError(f"random_share={random_share}; valid: a share in [0, 1]")
    routes = list(routes)
    k = 0  # episodes on benchmark routes so far
    for e in itertools.count():
        rng = np.random.default_rng([seed, round_index, e])
        pick = int(rng.integers(len(routes)))
        # its own stream, so that random_share=0 keeps every job of the runs made before it
        fresh = random_share > 0 and np.random.default_rng([seed, round_index, e, 1]).random() < random_share
        route = RANDOM_ROUTE if fresh else (routes[k % len(routes)] if cover else routes[pick])
        k += not fresh
        yield CollectJob(index=e, route=route, reset_seed=int(rng.integers(2**31 - 1)), max_steps=max_steps)


def plan_jobs(routes: Sequence[str], episodes: int, *, seed: int, round_index: int,
              max_steps: Optional[int] = None, cover: bool = True, random_share: float = 0.0) -> List[CollectJob]:
    """The first ``episodes`` jobs of ``iter_jobs``."""
    if episodes < 0 or not routes:
        raise ValueError(f"need episodes >= 0 and at least one route, got {episodes} and {list(routes)}")
    return list(itertools.islice(iter_jobs(routes, seed=seed, round_index=round_index, max_steps=max_steps,
                                           cover=cover, random_share=random_share), episodes))


# ---------------------------------------------------------------------------------------------- one step

def store_camera(cameras: np.ndarray, store_size: StoreSize) -> np.ndarray:
    """uint8 (N, H, W, 3) -> uint8 (N, h, w, 3) through the agent's own resize (``resize_frames``); an int
    ``store_size`` is the shorter side (``image_size_for`` of these cameras' size)."""
    if store_size is None:
        return np.array(cameras, np.uint8, copy=True)
    size = image_size_for(store_size, cameras.shape[1:3])
    x = resize_frames(torch.as_tensor(np.ascontiguousarray(cameras)), size)
    return (x.permute(0, 2, 3, 1) * 255.0).round().clamp(0, 255).to(torch.uint8).numpy()


def distill_targets(expert: Any, obs_list: Sequence[Dict[str, np.ndarray]]) -> Optional[List[Dict[str, Any]]]:
    """The expert's distillation targets of each observation (one batched forward when the expert has
    ``distill_batch``); None when it gives none."""
    if hasattr(expert, "distill_batch"):
        batch = expert.distill_batch(obs_list)
        return [{k: v[j] for k, v in batch.items()} for j in range(len(obs_list))]
    if hasattr(expert, "distill_targets"):
        return [expert.distill_targets(o) for o in obs_list]
    return None


def expert_labels(expert: Any, envs: Sequence[Any], obs_list: Sequence[Dict[str, np.ndarray]]) -> np.ndarray:
    """(N, 2) expert actions, in one call when the expert labels batches."""
    if hasattr(expert, "label_batch"):
        return np.asarray(expert.label_batch(envs, obs_list), np.float32).reshape(len(obs_list), 2)
    return np.stack([np.asarray(expert.label(env, obs), np.float32) for env, obs in zip(envs, obs_list)])


def agent_actions(agent: Any, obs_list: Sequence[Dict[str, np.ndarray]],
                  memory: Optional[Sequence[Dict[str, Any]]] = None) -> np.ndarray:
    """(N, 2) actions of the agent on the camera, speed and command only (never the expert's privileged keys):
    ``act_batch`` in one forward (a CILRS; ``memory``: each episode's dict it keeps between steps), else
    ``predict`` per observation."""
    seen = [{k: o[k] for k in AGENT_OBS_KEYS} for o in obs_list]
    if hasattr(agent, "act_batch"):
        wants = memory is not None and getattr(agent, "episode_memory", False)
        acted = agent.act_batch(seen, memory=memory) if wants else agent.act_batch(seen)
        return np.asarray(acted, np.float32).reshape(len(seen), 2)
    return np.stack([np.asarray(agent.predict(o)[0], np.float32) for o in seen])


def route_spec_record(env: Any) -> Dict[str, Any]:
    """The RouteSpec an env drives this episode, as a shard's meta.json keeps it: a fresh route ("random") has no
    benchmark id, so check_training_shards checks it by its lanes (agents/cilrs/conditions.py)."""
    spec = getattr(env.unwrapped, "route_spec", None)
    if spec is None:
        raise ValueError("the collection env has no route_spec to record for its fresh route")
    return spec.to_json()


class _Slot:
    """A running episode: its env, last observation, and the frames it keeps."""

    def __init__(self, job: CollectJob, env: Any, beta: float):
        self.job, self.env = job, env
        self.obs, self.info = env.reset(seed=job.reset_seed, options={"route": job.route})
        self.rng = np.random.default_rng([job.reset_seed, 7])  # beta draws
        self.frames: List[Dict[str, Any]] = []
        self.memory: Dict[str, Any] = {}  # the agent's own state between steps (CILRS.act_batch's memory)
        self.steps = self.expert_steps = self.noisy_steps = 0
        self.beta = beta
        self.t0 = time.perf_counter()


# ----------------------------------------------------------------------------------------------- collect

def collect(jobs: Iterable[CollectJob], *, data_dir: str | os.PathLike, round_index: int, expert: Any,
            env_fn: Optional[Callable[[], Any]] = None, agent: Any = None, beta: float = 0.0, keep: str = "all",
            acc_threshold: float = 0.2, steer_threshold: Optional[float] = 0.1, n_envs: int = 8,
            store_size: StoreSize = None, log: Callable[[str], None] = print, step_budget: Optional[int] = None,
            distill: bool = False, envs: Optional[Sequence[Any]] = None) -> List[Dict[str, Any]]:
    """Drive ``jobs`` (module docstring), ``n_envs`` at a time in lockstep; returns every job's shard meta (those
    written before, read back, and the new ones); with ``step_budget``, the metas of every shard of the round.

    ``env_fn()`` makes one env (train split, obs keys of agent and expert, recovery noise wrapper if any), at most
    ``n_envs`` of them, closed at the end; or ``envs``: the caller's, as many episodes at once as there are envs,
    left open. ``agent`` has ``act_batch(obs_list)`` (a CILRS) or ``predict(obs)``. ``store_size``: (h, w) [px]
    the frames are stored at, or an int shorter side (None: the camera's size)."""
    if keep not in KEEP_CHOICES:
        raise ValueError(f"keep={keep!r}; valid: {list(KEEP_CHOICES)}")
    if agent is None and beta != 1.0 and round_index > 0:
        raise ValueError("rounds >= 1 need an agent to drive (or beta=1: the expert drives every step)")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if (env_fn is None) == (envs is None):
        raise ValueError("give env_fn (collect makes and closes its envs) or envs (the caller's, left open)")
    if envs is not None and not len(envs):
        raise ValueError("envs is empty")
    if step_budget is not None and step_budget < 1:
        raise ValueError(f"step_budget must be >= 1 (or None: drive every job), got {step_budget}")
    if step_budget is None:
        jobs = list(jobs)
    rdir = round_dir(data_dir, round_index)
    clean_partial(rdir)
    done = {p.name: read_shard_meta(p) for p in list_shards(rdir)}
    metas: Dict[int, Dict[str, Any]] = {}
    spent = sum(int(m["visited_steps"]) for m in done.values()) if step_budget is not None else 0
    job_iter = iter(jobs)

    def next_job() -> Optional[CollectJob]:
        for j in job_iter:  # a job whose shard is written only reports its meta
            name = shard_dir(data_dir, round_index, j.index).name
            if name not in done:
                return j
            metas[j.index] = done[name]
        return None

    owned: List[Any] = []
    free = list(envs) if envs is not None else []
    slots = len(envs) if envs is not None else n_envs
    active: List[_Slot] = []
    expert_only = agent is None
    upcoming = next_job() if step_budget is None or spent < step_budget else None
    try:
        while True:
            left = None if step_budget is None else step_budget - spent - sum(s.steps for s in active)
            while upcoming is not None and len(active) < slots and (left is None or len(active) < left):
                if not free:
                    owned.append(env_fn())
                    free.append(owned[-1])
                active.append(_Slot(upcoming, free.pop(), 1.0 if expert_only else beta))
                upcoming = next_job()
            if left is not None and len(active) > left:  # the budget ends the latest episodes first
                for s in active[left:]:
                    spent += _end(s, metas, data_dir, round_index, store_size, "step_budget", log)
                    free.append(s.env)
                active = active[:left]
                upcoming = None
            if not active:
                break
            obs_list = [s.obs for s in active]
            labels = expert_labels(expert, [s.env for s in active], obs_list)
            if expert_only:
                acted = np.full((len(active), 2), np.nan, np.float32)
                keep_mask = np.ones(len(active), bool)
                expert_drives = np.ones(len(active), bool)
            else:
                acted = agent_actions(agent, obs_list, [s.memory for s in active])
                keep_mask = (np.ones(len(active), bool) if keep == "all" else
                             disagreement_mask(acted, labels, acc_threshold=acc_threshold,
                                               steer_threshold=steer_threshold))
                expert_drives = np.array([s.beta > 0 and s.rng.random() < s.beta for s in active])
            drive = np.where(expert_drives[:, None], labels, acted)
            keep_idx = np.flatnonzero(keep_mask)
            if len(keep_idx):
                cams = store_camera(np.stack([obs_list[i]["camera"] for i in keep_idx]), store_size)
                targets = distill_targets(expert, [obs_list[i] for i in keep_idx]) if distill else None
                for j, (c, i) in enumerate(zip(cams, keep_idx)):
                    o = obs_list[i]
                    frame = {"camera": c, "speed": float(np.asarray(o["speed"]).reshape(-1)[0]),
                             "command": int(o["command"]), "action": np.clip(labels[i], -1.0, 1.0),
                             "agent_action": acted[i]}
                    if targets is not None:
                        frame.update(targets[j])
                    active[i].frames.append(frame)
            still = []
            for i, s in enumerate(active):
                s.obs, _, term, trunc, s.info = s.env.step(drive[i])
                s.steps += 1
                s.expert_steps += int(expert_drives[i])
                s.noisy_steps += int(bool(s.info.get("recovery_noise", False)))  # agents/cilrs/recovery.py
                if term or trunc:
                    spent += _end(s, metas, data_dir, round_index, store_size,
                                  s.info.get("termination") or "route_end", log)
                elif s.job.max_steps is not None and s.steps >= s.job.max_steps:
                    spent += _end(s, metas, data_dir, round_index, store_size, "step_budget", log)
                else:
                    still.append(s)
                    continue
                free.append(s.env)
            active = still
    finally:
        for env in owned:
            env.close()
    if step_budget is None:
        return [metas[j.index] for j in jobs]
    every = {int(m["episode"]): m for m in done.values()} | metas
    return [every[k] for k in sorted(every)]


def _end(s: _Slot, metas: Dict[int, Dict[str, Any]], data_dir, round_index: int, store_size: StoreSize,
         termination: str, log: Callable[[str], None]) -> int:
    """Write the episode's shard, record and log its meta; returns its steps."""
    camera = np.asarray(s.obs["camera"])
    shape = (*image_size_for(store_size, camera.shape[:2]), 3) if store_size is not None else camera.shape
    record = FrameRecord.from_frames(s.frames, shape)
    m = s.info.get("metrics", {})
    meta = {"round": round_index, "episode": s.job.index, "route": s.job.route, "weather": s.info.get("weather"),
            **({"route_spec": route_spec_record(s.env)} if s.job.route == RANDOM_ROUTE else {}),  # the fresh route
            "reset_seed": s.job.reset_seed, "visited_steps": s.steps, "expert_steps": s.expert_steps,
            "noisy_steps": s.noisy_steps, "beta": s.beta, "termination": termination,
            "route_completion": float(m.get("route_completion", float("nan"))),
            "steps_per_s": s.steps / max(time.perf_counter() - s.t0, 1e-9)}
    write_shard(record, shard_dir(data_dir, round_index, s.job.index), meta=meta)
    meta = metas[s.job.index] = {**meta, "frames": len(record)}
    log(f"round {round_index} ep {s.job.index}: {meta['route']} {meta['weather']}: {meta['visited_steps']} steps, "
        f"kept {meta['frames']} ({meta['termination']}, RC {meta['route_completion']:.1f}), "
        f"{meta['steps_per_s']:.0f} steps/s")
    return s.steps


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
    if kwargs.get("step_budget") is not None:
        raise ValueError("a step budget is one process's count; run collect() for it")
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
