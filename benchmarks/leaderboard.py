"""The offline Leaderboard (lite): run an agent over every route of a split, for several seeds, and report the
Leaderboard metrics (REFERENCE.md s2) the way the paper names them.

    python -m benchmarks.leaderboard --agent autopilot --splits train test --seeds 0 1 2
writes benchmarks/results/leaderboard_<agent>.{json,csv,md}: one row per (split, route, seed), and a summary
per split with mean +- std over seeds of:
- success rate [%]        (the paper's "route completion": routes fully completed)
- RC [%]                  (the paper's "distance completion": route distance completed, mean over routes)
- driving score DS, infraction penalty, infractions per km by type
- NPC-NPC collisions per km and blocked episodes (checks that the traffic itself is sane)
Agents: autopilot | coach[:path] (agents.load_coach) | cilrs:path. Routes run in parallel worker processes.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np

from benchmarks.results_io import write_results

INFRACTION_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light",
                   "stop_infraction", "outside_route_lanes", "route_dev", "vehicle_blocked", "route_timeout")
SPLIT_WEATHER_NOTE = {"train": "train towns/routes, train weathers", "eval": "train routes, eval weathers",
                      "test": "test towns/routes, test weathers"}


def make_agent(name: str):
    """(observation keys the agent reads, a function env -> act(obs))."""
    if name == "autopilot":
        from agents.autopilot import Autopilot

        return ("speed",), lambda env: Autopilot(env).act
    if name.startswith("coach"):
        from agents import load_coach

        coach = load_coach(name.split(":", 1)[1] if ":" in name else None)
        return ("bev", "measurements", "speed", "command"), lambda env: (
            lambda obs: coach.predict(obs, deterministic=True)[0])
    if name.startswith("cilrs:"):
        from agents.cilrs import load_cilrs

        agent = load_cilrs(name.split(":", 1)[1])
        return ("camera", "speed", "command"), lambda env: (lambda obs: agent.predict(obs, deterministic=True)[0])
    raise ValueError(f"unknown agent {name!r}; valid: autopilot, coach[:path], cilrs:path")


def benchmark_weather(split: str, route: str, seed: int) -> str:
    """The weather of (route, seed) in this benchmark: the split's weathers cycle over routes and seeds."""
    from carlalite_env.sensors.weather import SPLIT_WEATHERS

    ws = SPLIT_WEATHERS[split]
    return ws[(seed + sum(map(ord, route))) % len(ws)]


def run_route(job):
    """One (split, route, seed, weather) episode; returns its row."""
    agent_name, split, route, seed, traffic = job
    if agent_name != "autopilot":
        import torch

        torch.set_num_threads(1)  # one worker per core: a second OpenMP thread only competes
    from carlalite_env.env import LeaderboardLiteEnv

    keys, factory = make_agent(agent_name)
    env = LeaderboardLiteEnv(split=split, traffic=traffic, obs_keys=list(keys))
    act = factory(env)
    weather = benchmark_weather(split, route, seed)
    obs, info = env.reset(seed=seed, options={"route": route, "weather": weather})
    t0 = time.perf_counter()
    steps = 0
    while True:
        obs, _, term, trunc, info = env.step(act(obs))
        steps += 1
        if term or trunc:
            break
    m = info["metrics"]
    km = m["distance_m"] / 1000.0
    row = {"split": split, "route": route, "town": info["town"], "seed": seed, "weather": weather,
           "success": int(m["success"]), "route_completion": round(m["route_completion"], 2),
           "driving_score": round(m["driving_score"], 2), "infraction_penalty": round(m["infraction_penalty"], 4),
           "off_lane_pct": round(m["off_lane_pct"], 3), "distance_km": round(km, 4),
           "termination": info["termination"], "npc_collisions": info["npc_collisions"],
           "npc_km": round(info["npc_km"], 3),
           "sim_s": round(info["time_s"], 1), "steps_per_s": round(steps / (time.perf_counter() - t0), 1)}
    for k in INFRACTION_KEYS:
        row[k] = m["infractions"][k]
    return row


def summarise(rows, split):
    """Mean +- std over seeds of per-seed split means (as the paper's tables)."""
    rs = [r for r in rows if r["split"] == split]
    seeds = sorted({r["seed"] for r in rs})
    per_seed = []
    for s in seeds:
        x = [r for r in rs if r["seed"] == s]
        km = sum(r["distance_km"] for r in x)
        d = {"success_rate": 100.0 * np.mean([r["success"] for r in x]),
             "route_completion": np.mean([r["route_completion"] for r in x]),
             "driving_score": np.mean([r["driving_score"] for r in x]),
             "infraction_penalty": np.mean([r["infraction_penalty"] for r in x]),
             "npc_collisions_per_km": sum(r["npc_collisions"] for r in x) / max(sum(r["npc_km"] for r in x), 1e-9),
             "blocked_episodes": sum(r["vehicle_blocked"] for r in x), "km": km, "routes": len(x)}
        for k in INFRACTION_KEYS:
            d[f"{k}_per_km"] = sum(r[k] for r in x) / max(km, 1e-9)
        per_seed.append(d)
    keys = per_seed[0].keys()
    return {k: {"mean": float(np.mean([p[k] for p in per_seed])), "std": float(np.std([p[k] for p in per_seed]))}
            for k in keys} | {"seeds": seeds}


def markdown(agent, traffic, summ):
    lines = [f"# Offline Leaderboard (lite): {agent}, {traffic} traffic", "",
             "Success rate = the paper's *route completion* (routes fully completed); RC = the paper's *distance "
             "completion* (mean % of route distance); DS = RC x infraction penalty (Leaderboard 1.0). "
             "Mean +- std over seeds.", "",
             "| split | routes | seeds | success rate % | RC % | DS | penalty | coll. ped/km | coll. veh/km | "
             "coll. layout/km | red light/km | stop/km | route dev/km | blocked eps | NPC-NPC coll per NPC-km |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def f(d, k, p=1):
        return f"{d[k]['mean']:.{p}f} +- {d[k]['std']:.{p}f}"

    for split, d in summ.items():
        lines.append(f"| {split} ({SPLIT_WEATHER_NOTE[split]}) | {int(d['routes']['mean'])} | {len(d['seeds'])} | "
                     f"{f(d, 'success_rate')} | {f(d, 'route_completion')} | {f(d, 'driving_score')} | "
                     f"{f(d, 'infraction_penalty', 3)} | {f(d, 'collisions_pedestrian_per_km', 3)} | "
                     f"{f(d, 'collisions_vehicle_per_km', 3)} | {f(d, 'collisions_layout_per_km', 3)} | "
                     f"{f(d, 'red_light_per_km', 3)} | {f(d, 'stop_infraction_per_km', 3)} | "
                     f"{f(d, 'route_dev_per_km', 3)} | {f(d, 'blocked_episodes', 1)} | "
                     f"{f(d, 'npc_collisions_per_km', 3)} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default="autopilot", help="autopilot | coach[:path] | cilrs:path")
    ap.add_argument("--splits", nargs="+", default=["train", "test"], choices=["train", "eval", "test"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="the paper uses 3 seeds")
    ap.add_argument("--traffic", default="busy", choices=["empty", "regular", "dense", "busy"])
    ap.add_argument("--workers", type=int, default=os.cpu_count(), help="parallel episode processes")
    ap.add_argument("--routes", type=int, default=None, help="first N routes of each split only (a quick look)")
    ap.add_argument("--name", default=None, help="results file stem (default leaderboard_<agent>)")
    args = ap.parse_args()
    import carlalite_env

    jobs = []
    for split in args.splits:
        routes = carlalite_env.list_routes(split)[: args.routes]
        jobs += [(args.agent, split, r, s, args.traffic) for s in args.seeds for r in routes]
    t0 = time.time()
    rows = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for i, row in enumerate(pool.imap_unordered(run_route, jobs)):
            rows.append(row)
            print(f"[{i + 1}/{len(jobs)}] {row['split']} {row['route']} seed {row['seed']}: RC {row['route_completion']}"
                  f" DS {row['driving_score']} {row['termination']}", flush=True)
    rows.sort(key=lambda r: (r["split"], r["route"], r["seed"]))
    summ = {s: summarise(rows, s) for s in args.splits}
    name = args.name or "leaderboard_" + args.agent.split(":")[0]
    md = markdown(args.agent, args.traffic, summ) + f"\n\nWall time: {time.time() - t0:.0f} s with {args.workers} workers."
    write_results(name, {"agent": args.agent, "traffic": args.traffic, "summary": summ}, md, rows)
    print(md)


if __name__ == "__main__":
    main()
