"""Env speed on one core: LeaderboardLite-v0 world steps/s (no sensors) and with the full observation, in busy
traffic; camera and BEV ms/frame; reset time; and highway-env's intersection-v0 at 10 Hz in the same run.

    python -m benchmarks.env_speed            # writes results/env_speed.{json,md}
    python -m benchmarks.env_speed --quick    # fewer steps, for a look
All figures are medians over chunks of steps. The process pins itself to one core.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
for _k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import gymnasium as gym
import numpy as np

import carlalite_env  # noqa: F401  (registers the ids)
from agents.autopilot import Autopilot
from benchmarks.results_io import write_results
from carlalite_env.cli import option, parse_config

TOWNS = ("Town01", "Town03", "Town05")  # small, large, grid


def _chunks(fn, n_chunks, chunk):
    rates = []
    for _ in range(n_chunks):
        t0 = time.perf_counter()
        fn(chunk)
        rates.append(chunk / (time.perf_counter() - t0))
    return float(np.median(rates))


def _timed(fn, out_ms):
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        r = fn(*a, **k)
        out_ms.append(1000 * (time.perf_counter() - t0))
        return r

    return wrapper


def leaderboard_lite(obs_keys, town, steps, chunk, seed=0):
    """Median env.step() rate; the autopilot's actions are computed outside the timer."""
    env = gym.make("LeaderboardLite-v0", split="test" if town in ("Town02", "Town05") else "train", town=town,
                   traffic="busy", obs_keys=list(obs_keys)).unwrapped
    obs, info = env.reset(seed=seed)
    ap = Autopilot(env)
    step_times, cpu_times, sensor_ms = [], [], {k: [] for k in ("camera", "bev") if k in obs_keys}
    n_veh, n_walk = env.world.traffic.n, env.world.walkers.n
    for key in sensor_ms:  # time each sensor inside the steps it serves (its caches see real motion)
        sensor = env.sensors[key]
        sensor.observe = _timed(sensor.observe, sensor_ms[key])
    done = 0
    while done < steps:
        a = ap.act(obs)
        t0, c0 = time.perf_counter(), time.process_time()
        obs, _, term, trunc, info = env.step(a)
        step_times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        done += 1
        if term or trunc:
            obs, _ = env.reset(seed=seed + done)
    st, ct = np.array(step_times), np.array(cpu_times)
    rates = [len(c) / c.sum() for c in np.array_split(st, max(len(st) // chunk, 1))]
    cpu_rates = [len(c) / max(c.sum(), 1e-9) for c in np.array_split(ct, max(len(ct) // chunk, 1))]
    return {"steps_per_s": float(np.median(rates)), "steps_per_cpu_s": float(np.median(cpu_rates)),
            "vehicles": n_veh, "walkers": n_walk,
            **{f"{k}_ms": float(np.median(v)) for k, v in sensor_ms.items()}}


def reset_time(n=10):
    env = gym.make("LeaderboardLite-v0", split="train", traffic="busy", obs_keys=["speed"]).unwrapped
    env.reset(seed=0)  # first reset builds a town
    ts = []
    for s in range(1, n + 1):
        t0 = time.perf_counter()
        env.reset(seed=s)
        ts.append(1000 * (time.perf_counter() - t0))
    from carlalite_env.world.town import Town
    import json
    from importlib import resources

    spec = json.loads(resources.files("carlalite_env.data.towns").joinpath("Town03.json").read_text())
    t0 = time.perf_counter()
    Town(spec)
    build = 1000 * (time.perf_counter() - t0)
    return float(np.median(ts)), build


def highway_env_intersection(steps, chunk):
    import highway_env  # noqa: F401

    env = gym.make("intersection-v0")
    env.unwrapped.configure({"policy_frequency": 10, "simulation_frequency": 10})
    env.reset(seed=0)
    n_veh = []

    def run(n):
        for _ in range(n):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            n_veh.append(len(env.unwrapped.road.vehicles))
            if term or trunc:
                env.reset()

    c0 = time.process_time()
    rate = _chunks(run, max(steps // chunk, 1), chunk)
    cpu_rate = len(n_veh) / (time.process_time() - c0)
    return {"steps_per_s": rate, "steps_per_cpu_s": cpu_rate, "vehicles_mean": float(np.mean(n_veh))}


@dataclass(frozen=True, kw_only=True)
class SpeedOptions:
    """Options of python -m benchmarks.env_speed."""

    steps: int = option(6000, "env steps per LeaderboardLite measurement")
    quick: bool = option(False, "1500 steps per measurement, for a look")


def main(argv=None):
    args = parse_config(SpeedOptions, prog="python -m benchmarks.env_speed", description=__doc__, argv=argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    steps = 1500 if args.quick else args.steps
    chunk = 250
    res = {"world": {}, "full": {}, "load_average_start": os.getloadavg()}
    for town in TOWNS:
        res["world"][town] = leaderboard_lite(("speed", "command", "measurements"), town, steps, chunk)
        res["full"][town] = leaderboard_lite(carlalite_env.OBS_KEYS, town, steps // 3, chunk)
        print(town, "world", res["world"][town], "full", res["full"][town], flush=True)
    res["highway_env_intersection_v0"] = highway_env_intersection(max(steps // 6, 500), 100)
    print("intersection-v0", res["highway_env_intersection_v0"], flush=True)
    res["reset_ms"], res["town_build_ms"] = reset_time()
    res["load_average_end"] = os.getloadavg()
    world_med = float(np.median([v["steps_per_s"] for v in res["world"].values()]))
    world_cpu = float(np.median([v["steps_per_cpu_s"] for v in res["world"].values()]))
    full_cpu = float(np.median([v["steps_per_cpu_s"] for v in res["full"].values()]))
    full_med = float(np.median([v["steps_per_s"] for v in res["full"].values()]))
    hw = res["highway_env_intersection_v0"]["steps_per_s"]
    res["summary"] = {"world_steps_per_s": world_med, "full_obs_steps_per_s": full_med,
                      "world_steps_per_cpu_s": world_cpu, "full_obs_steps_per_cpu_s": full_cpu,
                      "highway_env_steps_per_s": hw, "speedup_vs_highway_env": world_med / hw,
                      "camera_ms": float(np.median([v.get("camera_ms", np.nan) for v in res["full"].values()])),
                      "bev_ms": float(np.median([v.get("bev_ms", np.nan) for v in res["full"].values()]))}
    rows = []
    for town in TOWNS:
        w, f = res["world"][town], res["full"][town]
        rows.append({"town": town, "vehicles": w["vehicles"], "walkers": w["walkers"],
                     "world_steps_per_s": round(w["steps_per_s"]), "world_steps_per_cpu_s": round(w["steps_per_cpu_s"]),
                     "full_obs_steps_per_s": round(f["steps_per_s"]), "full_obs_steps_per_cpu_s": round(f["steps_per_cpu_s"]),
                     "camera_ms": round(f.get("camera_ms", float("nan")), 3),
                     "bev_ms": round(f.get("bev_ms", float("nan")), 3)})
    s = res["summary"]
    md = ["# Env speed (one core, busy traffic, medians)", "",
          "Wall-clock rates, and rates per CPU-second of this process (less sensitive to other load on the "
          f"machine; load average {res['load_average_start'][0]:.1f} at start, {res['load_average_end'][0]:.1f} "
          "at end).", "",
          "| town | vehicles | walkers | world steps/s | world steps/CPU-s | full-obs steps/s | full-obs steps/CPU-s "
          "| camera ms | BEV ms |",
          "|---|---|---|---|---|---|---|---|---|"]
    md += [f"| {r['town']} | {r['vehicles']} | {r['walkers']} | {r['world_steps_per_s']} | "
           f"{r['world_steps_per_cpu_s']} | {r['full_obs_steps_per_s']} | {r['full_obs_steps_per_cpu_s']} | "
           f"{r['camera_ms']} | {r['bev_ms']} |" for r in rows]
    hw_cpu = res["highway_env_intersection_v0"]["steps_per_cpu_s"]
    md += ["", f"- highway-env intersection-v0 at 10 Hz, random ego, same run: {hw:.0f} steps/s, {hw_cpu:.0f} "
               f"steps/CPU-s (~{res['highway_env_intersection_v0']['vehicles_mean']:.0f} vehicles)",
           f"- world steps/s (median of towns): {s['world_steps_per_s']:.0f} = {s['speedup_vs_highway_env']:.1f}x "
           f"highway-env; per CPU-second {world_cpu:.0f} = {world_cpu / hw_cpu:.1f}x (target >= 1000 and >= 10x)",
           f"- full observation steps/s: {s['full_obs_steps_per_s']:.0f}; per CPU-second {full_cpu:.0f} "
           f"(target >= 500)",
           f"- reset: {res['reset_ms']:.1f} ms median (town already built); building Town03 from its file: "
           f"{res['town_build_ms']:.0f} ms"]
    path = write_results("env_speed", res, "\n".join(md), rows)
    print("\n".join(md))
    print("wrote", path)


if __name__ == "__main__":
    main()
