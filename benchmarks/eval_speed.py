"""Evaluation speed of a CILRS camera agent: episodes one at a time (today's per-step ``predict`` at batch 1)
against the engine's lockstep batches (benchmarks/evaluation.py), in the same run, one process, 1 torch thread.

    python -m benchmarks.eval_speed                 # writes results/eval_speed.{json,md}
    python -m benchmarks.eval_speed --episodes 4 --max-episode-steps 50 --batch 4 --out /tmp/speed   # a quick look

The agent is a random-init resnet18 CILRS at 72x128 input (the speed does not depend on its weights). Its
actions are near zero, so every episode runs to the step cap and every arm does the same number of env
steps. Each arm reports env steps/s (wall clock) and per CPU-second of this process (less sensitive to the
other jobs on the machine), and where a step's time goes: the policy (resize, encoder, heads) and the env
(world, camera render, weather; env construction and reset included).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np

from benchmarks.evaluation import CILRSPolicy, EpisodeJob, comparable, run_episodes
from benchmarks.leaderboard import benchmark_weather, stratified_routes
from benchmarks.results_io import RESULTS, write_results
from carlalite_env.cli import option, parse_config


@dataclass(frozen=True)
class SpeedOptions:
    """Options of python -m benchmarks.eval_speed."""

    episodes: int = option(8, "episodes per arm: train routes spread over the towns, seed 0")
    max_episode_steps: int = option(120, "env steps per episode (the cap every episode reaches)")
    batch: tuple[int, ...] = option((8,), "episodes per worker of the batched arms")
    rounds: int = option(1, "times every arm runs, interleaved (figures: the median over rounds)")
    arch: str = option("resnet18", "CILRS encoder")
    image_size: tuple[int, ...] = option((72, 128), "(h, w) the camera is resized to")
    name: str = option("eval_speed", "results file stem")
    out: str = option(str(RESULTS), "folder the results go to")

    def __post_init__(self):
        object.__setattr__(self, "batch", tuple(self.batch))
        object.__setattr__(self, "image_size", tuple(self.image_size))
        if min(self.episodes, self.max_episode_steps, self.rounds, *self.batch) < 1:
            raise ValueError("episodes, max_episode_steps, rounds and batch must be >= 1")
        if len(self.image_size) != 2:
            raise ValueError(f"image_size is (h, w), got {self.image_size}")


class TimedPolicy:
    """Wraps a policy and adds up the seconds spent in it."""

    def __init__(self, policy):
        self.policy, self.obs_keys, self.seconds = policy, policy.obs_keys, 0.0

    def episode_actor(self, env):
        act = self.policy.episode_actor(env)

        def timed(obs):
            t = time.perf_counter()
            a = act(obs)
            self.seconds += time.perf_counter() - t
            return a
        return timed

    def act_batch(self, obs_list):
        t = time.perf_counter()
        a = self.policy.act_batch(obs_list)
        self.seconds += time.perf_counter() - t
        return a


def run_arm(policy, jobs, *, batch: bool, episodes_per_worker: int) -> dict:
    timed = TimedPolicy(policy)
    w0, c0 = time.perf_counter(), time.process_time()
    rows = list(run_episodes(lambda: timed, jobs, workers=0, episodes_per_worker=episodes_per_worker, batch=batch))
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    steps = sum(r["steps"] for r in rows)
    return {"steps": steps, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "steps_per_s": round(steps / wall, 2), "steps_per_cpu_s": round(steps / cpu, 2),
            "policy_ms_per_step": round(1000 * timed.seconds / steps, 2),
            "env_ms_per_step": round(1000 * (wall - timed.seconds) / steps, 2), "rows": rows}


def median_arm(runs: list) -> dict:
    """The median over rounds of each figure (rows: the first round's)."""
    return {k: (runs[0][k] if k in ("rows", "steps") else float(np.median([r[k] for r in runs]))) for k in runs[0]}


def main(argv: Optional[list] = None):
    opts = parse_config(SpeedOptions, prog="python -m benchmarks.eval_speed", description=__doc__, argv=argv)
    import torch

    from agents.cilrs import CILRS, CILRSConfig

    torch.set_num_threads(1)  # one worker per core, as benchmarks.leaderboard's workers
    model = CILRS(CILRSConfig(method="random", arch=opts.arch, image_size=opts.image_size, seed=0)).eval()
    routes = stratified_routes("train", opts.episodes)
    routes = (routes * opts.episodes)[:opts.episodes]  # more episodes than routes: repeat them
    jobs = [EpisodeJob(split="train", route=r, seed=i // 50, weather=benchmark_weather("train", r, i // 50),
                       max_episode_steps=opts.max_episode_steps) for i, r in enumerate(routes)]
    arms = [("one at a time: predict at batch 1 (the path before the engine)", False, 1, "eager")]
    arms += [(f"lockstep batch of {k}, eager encoder", True, k, "eager") for k in opts.batch]
    arms += [(f"lockstep batch of {k}, encoder frozen by TorchScript (the engine's fp32 default)", True, k, "script")
             for k in opts.batch]
    arms += [(f"lockstep batch of {k}, bfloat16 encoder (precision='bf16')", True, k, "bf16") for k in opts.batch]
    # warm-up, not timed: build every town, load numba's cached kernels, first forwards at each batch size
    warm = [EpisodeJob(split=j.split, route=j.route, seed=j.seed, weather=j.weather, max_episode_steps=3) for j in jobs]
    policies = {"eager": CILRSPolicy(model=model, script=False), "script": CILRSPolicy(model=model),  # built once
                "bf16": CILRSPolicy(model=model, precision="bf16")}
    for _, batch, k, kind in arms:
        run_arm(policies[kind], warm, batch=batch, episodes_per_worker=k)
    load0 = os.getloadavg()[0]
    runs = {label: [] for label, *_ in arms}
    for rnd in range(opts.rounds):  # interleaved, so that a change in the machine's load hits every arm
        for label, batch, k, kind in arms:
            r = run_arm(policies[kind], jobs, batch=batch, episodes_per_worker=k)
            runs[label].append(r)
            print(f"round {rnd}: {label}: {r['steps_per_s']} steps/s, {r['steps_per_cpu_s']} steps/CPU-s, policy "
                  f"{r['policy_ms_per_step']} ms + env {r['env_ms_per_step']} ms per step", flush=True)
    results = {label: median_arm(rs) for label, rs in runs.items()}
    load1 = os.getloadavg()[0]
    base = results[arms[0][0]]
    base_rows = sorted(map(comparable, base["rows"]), key=lambda r: r["route"])
    lines = [f"# Evaluation speed: one episode at a time vs lockstep batches ({opts.arch} CILRS, random init, "
             f"{opts.image_size[0]}x{opts.image_size[1]} input)", "",
             f"{opts.episodes} train episodes (seed 0, {len(set(routes))} routes spread over the towns) of "
             f"{opts.max_episode_steps} env steps each per arm, busy traffic, one process, torch on 1 thread. "
             f"Load average {load0:.1f} at start, {load1:.1f} at end on {os.cpu_count()} cores (other jobs ran "
             "beside it; steps per CPU-second of this process are the steadier figure).", "",
             "| arm | env steps/s | speed-up | env steps/CPU-s | speed-up (CPU) | policy ms/step | env ms/step | "
             "rows = one-at-a-time's |", "|---|---|---|---|---|---|---|---|"]
    for label, r in results.items():
        same = sum(a == b for a, b in zip(sorted(map(comparable, r["rows"]), key=lambda x: x["route"]), base_rows))
        r["rows_equal_to_one_at_a_time"] = same
        lines.append(f"| {label} | {r['steps_per_s']:.1f} | {r['steps_per_s'] / base['steps_per_s']:.2f}x | "
                     f"{r['steps_per_cpu_s']:.1f} | {r['steps_per_cpu_s'] / base['steps_per_cpu_s']:.2f}x | "
                     f"{r['policy_ms_per_step']:.2f} | {r['env_ms_per_step']:.2f} | {same} of {len(base_rows)} |")
    best = max(results, key=lambda k: results[k]["steps_per_cpu_s"])
    lines += ["", f"Fastest: {best}, {results[best]['steps_per_s'] / base['steps_per_s']:.2f}x the one-at-a-time "
                  f"env steps/s ({results[best]['steps_per_cpu_s'] / base['steps_per_cpu_s']:.2f}x per CPU-second); "
                  "target >= 3x.",
              "Policy ms/step is the time in predict / act_batch divided by env steps (a batch of N serves N steps); "
              "env ms/step is the rest (world, camera, weather, env construction and reset, engine bookkeeping).",
              "Rows compared without their timing field; batched and one-at-a-time forwards differ by ~1e-8 "
              "(other conv kernels), the TorchScript-frozen encoder by ~1e-6 (BatchNorm folded), the bfloat16 one by "
              "~1e-2 of the features' range; any of them can move a trajectory."]
    payload = {"options": {k: getattr(opts, k) for k in opts.__dataclass_fields__},
               "load_average": [load0, load1],
               "rounds": {k: [{kk: vv for kk, vv in r.items() if kk != "rows"} for r in rs] for k, rs in runs.items()},
               "arms": {k: {kk: vv for kk, vv in v.items() if kk != "rows"} for k, v in results.items()}}
    write_results(opts.name, payload, "\n".join(lines),
                  [{"arm": k, **{kk: vv for kk, vv in v.items() if kk != "rows"}} for k, v in results.items()],
                  out_dir=Path(opts.out))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
