"""The evaluation engine: run Leaderboard episodes of one agent, several at a time per worker, in lockstep.

A camera agent at batch 1 spends most of a step in its encoder (results/eval_speed.md), so each
worker process drives up to ``episodes_per_worker`` episodes at once and asks the policy for all their actions
in one batched forward per step (``act_batch(obs_list) -> (N, 2)``). An episode that ends drops out of the
batch and the worker's next job from the shared queue takes its slot. Each episode has its own fresh env, reset
with its own (route, seed, weather), exactly as one episode run alone: only the policy's batching differs.
Policies without ``act_batch`` (autopilot, coach) drive one episode at a time per worker.

    from benchmarks.evaluation import EpisodeJob, run_episodes
    jobs = [EpisodeJob(split="train", route="Town01-train-00", seed=0, weather="ClearNoon")]
    for row in run_episodes("cilrs:runs/x/agent.pt", jobs, workers=2, episodes_per_worker=8): ...

Agents: ``autopilot`` | ``coach[:path]`` (agents.load_coach) | ``cilrs:path`` (agents.cilrs.load_cilrs), or a
zero-argument callable returning a policy (picklable, i.e. a module-level function, when workers > 0).
A policy has ``obs_keys`` and ``episode_actor(env) -> act(obs)``; ``act_batch`` is optional, and a policy whose
``episode_memory`` is True gets ``act_batch(obs_list, memory=[dict per episode])``: its state between steps.
Workers: 0 = this process; else spawned processes on one job queue (``backend="processes"``), or Ray actors
(``backend="ray"``, the optional extra ``pip install -e '.[ray]'``).
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Sequence, Union

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np

from carlalite_env.config import DEFAULT_CONFIG

INFRACTION_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light",
                   "stop_infraction", "outside_route_lanes", "route_dev", "vehicle_blocked", "route_timeout")
TIMING_KEYS = ("steps_per_s",)  # row fields that depend on the machine's load, not on the episode
AGENT_CHOICES = "autopilot | coach[:path] | cilrs:path"


@dataclass(frozen=True)
class EpisodeJob:
    """One Leaderboard episode: a route of a split under a weather, the env reset with ``seed``."""

    split: str
    route: str
    seed: int
    weather: str
    traffic: str = DEFAULT_CONFIG["traffic"]
    max_episode_steps: Optional[int] = None  # None: the Leaderboard's own ends (timeout, blocked, ...)
    routes_file: Optional[str] = None  # the user's route file (docs/routes.md) that holds route; None: a benchmark id

    @property
    def key(self) -> tuple:
        return (self.split, self.route, self.seed)


# ------------------------------------------------------------------------------------------------ policies

class AutopilotPolicy:
    obs_keys = ("speed",)

    def episode_actor(self, env):
        from agents.autopilot import Autopilot

        return Autopilot(env).act  # privileged: reads the env's world


class CoachEvalPolicy:
    """The shipped (or a given) coach on the BEV; not ``agents.coach.CoachPolicy``, the SB3 policy it wraps."""

    obs_keys = ("bev", "measurements", "speed", "command")

    def __init__(self, *, path: Optional[str] = None):
        from agents import load_coach

        self.coach = load_coach(path)

    def episode_actor(self, env):
        return lambda obs: self.coach.predict(obs, deterministic=True)[0]


PRECISIONS = ("fp32", "bf16")


def bf16_encoder(encoder):
    """f_E with bfloat16 weights in channels-last layout, fed and returning float32: oneDNN runs it on the CPU's
    AMX/AVX512-BF16 units (about 2x the TorchScript fp32 encoder at batch 8 in
    results/eval_speed.md). Features move by under 1 % of their range, so actions move slightly."""
    import torch
    from torch import nn

    class Bf16Encoder(nn.Module):  # local: torch is imported only by the camera agents' workers
        def __init__(self):
            super().__init__()
            self.inner = encoder.to(torch.bfloat16).to(memory_format=torch.channels_last).eval()
            self.out_dim = getattr(encoder, "out_dim", None)

        def forward(self, x):
            return self.inner(x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)).float()

        def forward_map(self, x):  # the un-pooled map a spatial CILRS reads (agents/cilrs/model.py)
            return self.inner.forward_map(x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)).float()

    return Bf16Encoder()


def scripted_encoder(encoder, *, spatial: bool = False):
    """f_E frozen by TorchScript (BatchNorm folded, weights pre-packed). ``spatial``: it serves ``forward_map``
    (the un-pooled map) as well as ``forward``, from one scripted graph of the map."""
    import warnings

    import torch
    from torch import nn

    class MapOf(nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, x):
            return self.inner.forward_map(x)

    with torch.no_grad(), warnings.catch_warnings():
        # torch deprecates this for torch.compile, which on CPU needs a C++ toolchain and minutes per shape
        warnings.simplefilter("ignore", FutureWarning)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.script(
            (MapOf(encoder) if spatial else encoder).eval())))
    if not spatial:
        return frozen

    class Spatial(nn.Module):
        def __init__(self):
            super().__init__()
            self.map = frozen
            self.out_dim = getattr(encoder, "out_dim", None)

        def forward_map(self, x):
            return self.map(x)

        def forward(self, x):
            return self.map(x).mean(dim=(2, 3))

    return Spatial()


class CILRSPolicy:
    """The CILRS camera agent; ``act_batch`` runs one forward over all the worker's episodes.

    ``precision`` is f_E's inference arithmetic (the head stays float32):
    - ``fp32`` with ``script``: the encoder frozen by TorchScript (``torch.jit.freeze`` +
      ``optimize_for_inference``: BatchNorm folded into the convs, weights pre-packed for oneDNN): 1.41x the eager
      arm's env steps per CPU-second at batch 8 (results/eval_speed.md); actions move by ~1e-6.
    - ``bf16``: bfloat16 weights, channels-last (``bf16_encoder``); fast only on CPUs with bf16 units
      (AMX / AVX512-BF16) or on CUDA.

    ``device="cuda"`` runs the forward on the GPU (the env stays on the CPU; the full preset's evaluation).
    """

    def __init__(self, *, path: Optional[str] = None, model: Any = None, script: bool = True, precision: str = "fp32",
                 device: str = "cpu"):
        import copy

        import torch

        from agents.cilrs import load_cilrs
        from agents.cilrs.model import OBS_KEYS

        if (path is None) == (model is None):
            raise ValueError("CILRSPolicy takes a path or a model (one of them)")
        if precision not in PRECISIONS:
            raise ValueError(f"precision={precision!r}; valid: {list(PRECISIONS)}")
        if device not in ("cpu", "cuda"):
            raise ValueError(f"device={device!r}; valid: ['cpu', 'cuda']")
        if device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("device='cuda' but torch sees no CUDA device")
        script = script and device == "cpu"  # TorchScript's freeze is the CPU path's speed-up; CUDA runs eager
        changes = script or precision != "fp32" or device != "cpu"
        self.model = load_cilrs(path) if model is None else (copy.deepcopy(model) if changes else model).eval()
        self.precision, self.device = precision, device
        self.model.to(device)  # act_batch feeds the model on its parameters' device
        if precision == "bf16":
            self.model.encoder = bf16_encoder(self.model.encoder)
        elif script:
            self.model.encoder = scripted_encoder(self.model.encoder,
                                                  spatial=getattr(self.model.config, "pool", "avg") == "spatial")
        self.obs_keys = tuple(OBS_KEYS)

    episode_memory = True  # act_batch takes each episode's memory (drive keeps one dict per episode)

    def episode_actor(self, env):
        memory: dict = {}
        return lambda obs: self.model.act_batch([obs], memory=[memory])[0]

    def act_batch(self, obs_list, memory=None):
        return self.model.act_batch(obs_list, memory=memory)


def make_policy(agent: Union[str, Callable[[], Any]]):
    """A policy from an agent name (``AGENT_CHOICES``) or a zero-argument factory."""
    if callable(agent):
        return agent()
    if agent == "autopilot":
        return AutopilotPolicy()
    if agent == "coach" or agent.startswith("coach:"):
        return CoachEvalPolicy(path=agent.split(":", 1)[1] if ":" in agent else None)
    if agent.startswith("cilrs:") and len(agent) > len("cilrs:"):
        return CILRSPolicy(path=agent.split(":", 1)[1])
    raise ValueError(f"unknown agent {agent!r}; valid: {AGENT_CHOICES}")


# ------------------------------------------------------------------------------------------------ episodes

def episode_row(job: EpisodeJob, info: dict, steps: int, wall_s: float) -> dict:
    """The Leaderboard row of a finished episode (benchmarks.leaderboard's table reads these)."""
    m = info["metrics"]
    km = m["distance_m"] / 1000.0
    row = {"split": job.split, "route": job.route, "town": info["town"], "seed": job.seed, "weather": job.weather,
           "success": int(m["success"]), "route_completion": round(m["route_completion"], 2),
           "driving_score": round(m["driving_score"], 2), "infraction_penalty": round(m["infraction_penalty"], 4),
           "off_lane_pct": round(m["off_lane_pct"], 3), "distance_km": round(km, 4),
           "termination": info["termination"], "npc_collisions": info["npc_collisions"],
           "npc_km": round(info["npc_km"], 3), "sim_s": round(info["time_s"], 1), "steps": steps,
           "steps_per_s": round(steps / max(wall_s, 1e-9), 1)}
    for k in INFRACTION_KEYS:
        row[k] = m["infractions"][k]
    return row


def comparable(row: dict) -> dict:
    """A row without its timing fields: what two runs of the same episodes must agree on."""
    return {k: v for k, v in row.items() if k not in TIMING_KEYS}


class _Episode:
    """An episode in a worker's slot: its env, the policy's per-episode act, the last observation."""

    def __init__(self, job: EpisodeJob, policy):
        from carlalite_env.env import LeaderboardLiteEnv

        self.job = job
        self.env = LeaderboardLiteEnv(split=job.split, traffic=job.traffic, obs_keys=list(policy.obs_keys),
                                      max_episode_steps=job.max_episode_steps, routes_file=job.routes_file)
        self.act = policy.episode_actor(self.env)
        self.memory: dict = {}  # what a policy with ``episode_memory`` keeps of this episode between steps
        self.obs, _ = self.env.reset(seed=job.seed, options={"route": job.route, "weather": job.weather})
        self.steps = 0
        self.t0 = time.perf_counter()


def drive(policy, next_job: Callable[[], Optional[EpisodeJob]], *, episodes_per_worker: int = 8,
          batch: bool = True) -> Iterator[dict]:
    """Run jobs from ``next_job()`` (None: no more) until none is left, yielding each row as its episode ends.

    With ``batch`` and a policy that has ``act_batch``, up to ``episodes_per_worker`` episodes step in lockstep
    on one batched forward; otherwise one episode at a time, on the policy's per-episode act.
    """
    if episodes_per_worker < 1:
        raise ValueError(f"episodes_per_worker must be >= 1, got {episodes_per_worker}")
    batched = batch and hasattr(policy, "act_batch")
    slots = episodes_per_worker if batched else 1
    active: list[_Episode] = []
    exhausted = False
    while True:
        while not exhausted and len(active) < slots:
            job = next_job()
            if job is None:
                exhausted = True
            else:
                active.append(_Episode(job, policy))
        if not active:
            return
        if batched:
            obs = [e.obs for e in active]
            actions = np.asarray(policy.act_batch(obs, memory=[e.memory for e in active])
                                 if getattr(policy, "episode_memory", False) else policy.act_batch(obs))
            if actions.shape != (len(active), 2):
                raise ValueError(f"act_batch returned shape {actions.shape}, expected ({len(active)}, 2)")
        else:
            actions = [e.act(e.obs) for e in active]
        still = []
        for e, a in zip(active, actions):
            e.obs, _, term, trunc, info = e.env.step(a)
            e.steps += 1
            if term or trunc:
                e.env.close()
                yield episode_row(e.job, info, e.steps, time.perf_counter() - e.t0)
            else:
                still.append(e)
        active = still


def _set_torch_threads(n: Optional[int]):
    if n is None:
        return
    try:
        import torch
    except ImportError:  # the autopilot needs only the env's core set
        return
    torch.set_num_threads(n)  # one worker per core: more OpenMP threads only compete


def _exit_with_parent(parent: int, every_s: float = 2.0):
    """A spawned worker outlives a killed parent (``daemon`` covers only a normal exit): end it when the parent is
    gone, so that killing a study or a Leaderboard run frees the CPU."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


def _worker(agent, jobs: "mp.Queue", out: "mp.Queue", episodes_per_worker: int, batch: bool,
            torch_threads: Optional[int]):
    _exit_with_parent(os.getppid())
    try:
        _set_torch_threads(torch_threads)
        policy = make_policy(agent)
        for row in drive(policy, jobs.get, episodes_per_worker=episodes_per_worker, batch=batch):
            out.put(("row", row))
    except BaseException:  # reported to the parent, which stops the run with it
        out.put(("error", traceback.format_exc()))


BACKENDS = ("processes", "ray")


def run_episodes(agent: Union[str, Callable[[], Any]], jobs: Sequence[EpisodeJob], *, workers: int = 1,
                 episodes_per_worker: int = 8, batch: bool = True, torch_threads: Optional[int] = 1,
                 backend: str = "processes") -> Iterator[dict]:
    """Rows of ``jobs``' episodes in the order they finish. ``workers`` = 0 runs in this process (tests,
    benchmarks); >= 1 spawns that many worker processes sharing one job queue (``backend="processes"``) or
    that many Ray actors (``backend="ray"``, the optional ``ray`` extra)."""
    jobs = list(jobs)
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}; valid: {list(BACKENDS)}")
    if not jobs:
        return
    if workers > 0:  # a worker takes its slots' jobs at once: leave some for the others on a short job list
        episodes_per_worker = max(1, min(episodes_per_worker, -(-len(jobs) // workers)))
    if backend == "ray" and workers > 0:
        yield from _run_ray(agent, jobs, workers=workers, episodes_per_worker=episodes_per_worker, batch=batch,
                            torch_threads=torch_threads)
        return
    if workers == 0:
        _set_torch_threads(torch_threads)
        it = iter(jobs)
        yield from drive(make_policy(agent), lambda: next(it, None), episodes_per_worker=episodes_per_worker,
                         batch=batch)
        return
    workers = min(workers, len(jobs))
    ctx = mp.get_context("spawn")
    job_q, out_q = ctx.Queue(), ctx.Queue()
    for job in jobs:
        job_q.put(job)
    for _ in range(workers):
        job_q.put(None)  # one end mark per worker
    procs = [ctx.Process(target=_worker, args=(agent, job_q, out_q, episodes_per_worker, batch, torch_threads),
                         daemon=True) for _ in range(workers)]
    for p in procs:
        p.start()
    try:
        received = 0
        while received < len(jobs):
            try:
                kind, value = out_q.get(timeout=5.0)
            except queue.Empty:
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(f"evaluation worker died (exit code {dead[0].exitcode}) with "
                                       f"{len(jobs) - received} episodes left. Workers are spawned and import "
                                       f"the main module: a script that runs an evaluation must guard its code "
                                       f"with `if __name__ == \"__main__\":`")
                continue
            if kind == "error":
                raise RuntimeError(f"evaluation worker failed:\n{value}")
            if kind == "row":
                received += 1
                yield value
        for p in procs:
            p.join(timeout=30)
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)


# ------------------------------------------------------------------------------------------------ Ray

class _RayWorker:
    """A Ray actor holding one loaded policy; each call drives a chunk of jobs in lockstep."""

    def __init__(self, agent, episodes_per_worker: int, batch: bool, torch_threads: Optional[int]):
        _set_torch_threads(torch_threads)
        self.policy = make_policy(agent)
        self.episodes_per_worker, self.batch = episodes_per_worker, batch

    def run(self, chunk: list) -> list:
        it = iter(chunk)
        return list(drive(self.policy, lambda: next(it, None), episodes_per_worker=self.episodes_per_worker,
                          batch=self.batch))


def _run_ray(agent, jobs, *, workers, episodes_per_worker, batch, torch_threads) -> Iterator[dict]:
    """Ray schedules chunks of 2 x episodes_per_worker jobs on ``workers`` actors (one CPU each), so a chunk's
    batch refills once before it drains; rows come back a chunk at a time. Uses the Ray cluster that
    ``ray.init`` finds (RAY_ADDRESS), else starts a local one."""
    try:
        import ray
        from ray.util import ActorPool
    except ImportError as e:
        raise ImportError("backend='ray' needs Ray: pip install -e '.[ray]'") from e
    if not ray.is_initialized():
        ray.init(include_dashboard=False, log_to_driver=False)
    actor = ray.remote(num_cpus=1)(_RayWorker)
    actors = [actor.remote(agent, episodes_per_worker, batch, torch_threads) for _ in range(min(workers, len(jobs)))]
    size = 2 * episodes_per_worker
    chunks = [jobs[i:i + size] for i in range(0, len(jobs), size)]
    try:
        for rows in ActorPool(actors).map_unordered(lambda a, chunk: a.run.remote(chunk), chunks):
            yield from rows
    finally:
        for a in actors:
            ray.kill(a)
