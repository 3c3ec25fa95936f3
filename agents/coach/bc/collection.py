"""``collect``: demonstrations on the TRAIN split, one shard per episode (``agents/coach/demos.py``).

DART (Laskey et al. 2017): the env executes the autopilot's action plus Gaussian noise, the label is the clean
autopilot action at the visited state, so the data holds the expert's recoveries from the small drifts the noise
causes. DAgger (Ross et al. 2011, ``--driver``): a coach file drives (on a share ``1 - expert_share`` of the
steps), the autopilot still labels. ``collect`` skips shards already there, so a rerun resumes.
"""
from __future__ import annotations

import dataclasses
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch as th

from agents.coach.demos import Demonstration, write_shard
from carlalite_env.atomic import write_json
from carlalite_env.cli import option
from carlalite_env.config import DEFAULT_CONFIG

DEMO_ENV_KWARGS = dict(split="train", traffic=DEFAULT_CONFIG["traffic"], mode="eval", obs_keys=["bev", "measurements", "speed", "command"])


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1}, G_T = 0 (a route's end is terminal; a rare timeout is treated alike)."""
    out = np.zeros(len(rewards), np.float64)
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out.astype(np.float32)


@dataclass(frozen=True, kw_only=True)
class CollectOptions:
    """Options of ``collect`` (``python -m agents.coach.bc collect --help``)."""

    out: str = option("runs/coach_bc", "run folder; shards go to OUT/data/")
    episodes_per_route: int = option(1, "demo episodes per train route (50 routes, ~1600 frames each at busy traffic)")
    max_frames: int = option(90_000, "stop scheduling episodes once this many frames are expected (~138 KB each)")
    noise_std: float = option(0.1, "DART: std of the Gaussian noise added to the executed (acc, steer); labels stay clean")
    noise_corr: float = option(0.0, "AR(1) coefficient of that noise per 0.1 s step (0: i.i.d.; 0.9: ~1 s drifts that need recovering)")
    gamma: float = option(0.99, "discount of the stored returns (PPO's)")
    seed: int = option(0, "episode i of route r is reset with seed + 1000 * i + route index")
    workers: int = option(2, "parallel episode processes (one per core)")
    driver: str = option("", "DAgger: a coach file that drives (labels still come from the autopilot); empty: the autopilot drives")
    expert_share: float = option(0.5, "DAgger's beta: with a driver, share of steps where the autopilot's action is executed instead")
    shuffle_routes: int = option(0, "1: draw the routes in a seeded random order before max_frames cuts the list (0: split order)")
    random_routes: int = option(0, "N > 0: drive N fresh random train-town routes (the env's route 'random') instead of the 50 benchmark routes")


def _collect_episode(job) -> Dict:
    route, seed, noise_std, noise_corr, gamma, out_dir, driver, expert_share = job
    shard = Path(out_dir) / f"{route}_seed{seed}{'_dagger' if driver else ''}"
    if shard.is_dir():
        return {"shard": shard.name, "frames": len(np.load(shard / "actions.npy", mmap_mode="r")), "skipped": True}
    from agents.autopilot import Autopilot
    from carlalite_env.env import LeaderboardLiteEnv

    env = LeaderboardLiteEnv(**DEMO_ENV_KWARGS)
    expert = Autopilot(env)
    coach = None
    if driver:
        from agents.coach.coach import load_coach

        th.set_num_threads(1)
        coach = load_coach(driver)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed, options={"route": route})
    bev, meas, actions, rewards = [], [], [], []
    t0 = time.perf_counter()
    noise = rng.normal(0.0, noise_std, 2)
    while True:
        label = expert.act(obs)
        # AR(1) keeps the stationary std at noise_std whatever the correlation
        noise = noise_corr * noise + np.sqrt(1.0 - noise_corr ** 2) * rng.normal(0.0, noise_std, 2)
        # DAgger (Ross et al. 2011): visit the learner's states, label them with the expert
        action = label if coach is None or rng.random() < expert_share else coach.predict(obs)[0]
        executed = np.clip(action + noise, -1.0, 1.0) if noise_std > 0 else action
        bev.append(obs["bev"])
        meas.append(obs["measurements"])
        actions.append(label)
        obs, reward, term, trunc, info = env.step(executed)
        rewards.append(reward)
        if term or trunc:
            break
    demo = Demonstration(bev=np.stack(bev), measurements=np.stack(meas).astype(np.float32),
                         actions=np.stack(actions).astype(np.float32),
                         returns=discounted_returns(np.asarray(rewards), gamma))
    write_shard(demo, shard)
    m = info["metrics"]
    return {"shard": shard.name, "frames": len(demo.actions), "route_completion": m["route_completion"],
            "driving_score": m["driving_score"], "termination": info["termination"], "return": float(np.sum(rewards)),
            "steps_per_s": len(demo.actions) / (time.perf_counter() - t0), "skipped": False}


def collect(options: CollectOptions) -> List[Dict]:
    """Drive every TRAIN route with the noisy autopilot (or a DAgger driver); one shard per episode in OUT/data/."""
    import carlalite_env

    data = Path(options.out) / "data"
    routes = carlalite_env.list_routes("train")
    if options.random_routes:  # the reset seed draws each route (carlalite_env.world.routes.random_route)
        routes = ["random"] * options.random_routes
    jobs = [(r, options.seed + 1000 * i + j, options.noise_std, options.noise_corr, options.gamma, str(data),
             options.driver, options.expert_share)
            for i in range(options.episodes_per_route) for j, r in enumerate(routes)]
    if options.shuffle_routes:
        jobs = [jobs[i] for i in np.random.default_rng(options.seed).permutation(len(jobs))]
    jobs = jobs[: max(1, int(np.ceil(options.max_frames / 1600)))]  # ~1600 frames per busy train route
    write_json(Path(options.out) / f"collect_options_seed{options.seed}.json", dataclasses.asdict(options), indent=2)
    rows, frames, t0 = [], 0, time.time()
    with mp.get_context("spawn").Pool(options.workers) as pool:
        for i, row in enumerate(pool.imap_unordered(_collect_episode, jobs)):
            rows.append(row)
            frames += row["frames"]
            extra = "" if row["skipped"] else (f" RC {row['route_completion']:.1f} DS {row['driving_score']:.1f} "
                                               f"{row['termination']} {row['steps_per_s']:.0f} steps/s")
            print(f"[{i + 1}/{len(jobs)}] {row['shard']}: {row['frames']} frames{extra} "
                  f"(total {frames}, {time.time() - t0:.0f} s)", flush=True)
    wall = time.time() - t0
    print(f"collected {frames} frames in {len(rows)} shards in {wall:.0f} s -> {data}")
    write_json(Path(options.out) / f"collect_summary_seed{options.seed}.json",
               {"frames": frames, "shards": len(rows), "wall_s": round(wall, 1), "episodes": rows}, indent=2)
    return rows
