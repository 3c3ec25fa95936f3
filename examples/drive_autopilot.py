"""Drive one route of the offline Leaderboard (lite) with the autopilot in busy traffic and print its
Leaderboard metrics.

    python -m examples.drive_autopilot --route Town01-train-00 --traffic busy --seed 0
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import gymnasium as gym

import carlalite_env
from agents.autopilot import Autopilot
from carlalite_env.cli import option, parse_config


@dataclass(frozen=True, kw_only=True)
class Options:
    split: str = option("train", "the benchmark split", choices=carlalite_env.SPLITS)
    route: str | None = option(None, "a route id (carlalite_env.list_routes); none: drawn by the seed")
    traffic: str = option(carlalite_env.DEFAULT_CONFIG["traffic"], "traffic density", choices=list(carlalite_env.TRAFFIC))
    seed: int = option(0, "the reset seed")
    max_steps: int | None = option(None, "stop early (a quick look)")


def main(argv=None):
    args = parse_config(Options, prog="python -m examples.drive_autopilot", description=__doc__, argv=argv)
    env = gym.make("LeaderboardLite-v0", split=args.split, traffic=args.traffic, obs_keys=["speed", "command"])
    obs, info = env.reset(seed=args.seed, options={"route": args.route} if args.route else None)
    driver = Autopilot(env)
    print(f"route {info['route']} in {info['town']}, weather {info['weather']}, "
          f"{env.unwrapped.world.traffic.n} vehicles, {env.unwrapped.world.walkers.n} walkers, "
          f"{env.unwrapped.world.route.length:.0f} m")
    t0, steps = time.perf_counter(), 0
    while True:
        obs, reward, term, trunc, info = env.step(driver.act(obs))
        steps += 1
        if term or trunc or (args.max_steps and steps >= args.max_steps):
            break
    m = info["metrics"]
    print(f"ended: {info['termination']} after {info['time_s']:.1f} s simulated, {steps} steps, "
          f"{steps / (time.perf_counter() - t0):.0f} steps/s")
    summary = {k: m[k] for k in ("route_completion", "success", "driving_score", "infraction_penalty",
                                 "off_lane_pct", "distance_m")}
    summary["infractions"] = {k: v for k, v in m["infractions"].items() if v}
    print(json.dumps(summary, indent=1, default=float))
    return m


if __name__ == "__main__":
    main()
