"""What the coach's collisions look like: a probe for the DS the coach loses to contacts.

Drives a coach (deterministic, the benchmark's weather and seed) over routes and, at each new collision,
prints where the other actor was in the ego frame (x ahead, y left), the relative heading, both speeds,
the ego's speed 1 s and 2 s before, and what the autopilot would have done 1 s before (acc < 0: brake).
Kinds: "rear-end" (ego runs into an actor ahead, same way), "hit from behind", "crossing", "oncoming",
"walker".

    python tools/coach_collisions.py --split test --routes Town05-test-08 Town04-test-04 --seeds 0 1 2
"""
from __future__ import annotations

import collections
import os
from dataclasses import dataclass

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
import numpy as np
import torch

from agents import load_coach
from agents.autopilot import Autopilot
from benchmarks.leaderboard import benchmark_weather
from carlalite_env.cli import REQUIRED, option, parse_config
from carlalite_env.config import DEFAULT_CONFIG, TRAFFIC
from carlalite_env.env import LeaderboardLiteEnv
from coach_stops import counterfactuals  # tools/ is this script's folder, first on sys.path


def kind_of(rel_xy, rel_heading, walker):
    if walker:
        return "walker"
    dh = abs((rel_heading + np.pi) % (2 * np.pi) - np.pi)
    if dh > 3 * np.pi / 4:
        return "oncoming"
    if dh > np.pi / 4:
        return "crossing"
    return "rear-end" if rel_xy[0] > 0 else "hit from behind"


def blanked(coach, obs) -> str:
    """The coach's acc 1.5 s before, as seen and with walkers / vehicles / lights blanked (does it see the hazard?)."""
    cf = counterfactuals(coach, obs)
    return (f"seen{cf['as seen']:+.2f}/noveh{cf['no vehicles']:+.2f}/nowalk{cf['no walkers']:+.2f}"
            f"/nolight{cf['no lights/stop lines']:+.2f}")


def probe(coach, split, route, seed, traffic):
    env = LeaderboardLiteEnv(split=split, traffic=traffic, obs_keys=["bev", "measurements", "speed", "command"])
    expert = Autopilot(env)
    obs, info = env.reset(seed=seed, options={"route": route, "weather": benchmark_weather(split, route, seed)})
    w = env.world
    history = collections.deque(maxlen=31)  # (ego speed, autopilot acc, coach acc, bev) over the last 3 s at 10 Hz
    seen_v, seen_w, found = set(), set(), []
    while True:
        act = coach.predict(obs, deterministic=True)[0]
        history.append((float(obs["speed"][0]), float(expert.act(obs)[0]), float(act[0]),
                        {k: np.copy(v) if isinstance(v, np.ndarray) else v for k, v in obs.items()}))
        obs, _, term, trunc, info = env.step(act)
        p, h = w.ego.position, w.ego.heading
        rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])
        for ids, seen, walker in ((w._contact_vehicle, seen_v, False), (w._contact_walker, seen_w, True)):
            for i in ids - seen:
                xy = w.walkers.xy[i] if walker else w.traffic.xy[i]
                rel = rot @ (np.asarray(xy) - p)
                rh = 0.0 if walker else float(w.traffic.heading[i] - h)
                v_other = 0.0 if walker else float(w.traffic.v[i])
                speeds = [s[0] for s in history]
                timeline = " ".join(f"{(j - len(history) + 1) / 10:+.1f}s:v{s[0]:.1f}/ap{s[1]:+.1f}/c{s[2]:+.1f}"
                                    for j, s in enumerate(history) if (len(history) - 1 - j) % 5 == 0)
                early = history[max(0, len(history) - 16)][3]  # 1.5 s before
                found.append(dict(route=route, seed=seed, t=round(w.time, 1), kind=kind_of(rel, rh, walker),
                                  x=round(float(rel[0]), 1), y=round(float(rel[1]), 1),
                                  v_ego_1s=round(speeds[-11] if len(speeds) > 10 else speeds[0], 1),
                                  v_ego_2s=round(speeds[0], 1), v_ego=round(speeds[-1], 1), v_other=round(v_other, 1),
                                  autopilot_acc_1s=round(history[-11][1] if len(history) > 10 else history[0][1], 2),
                                  coach_acc_1s=round(history[-11][2] if len(history) > 10 else history[0][2], 2),
                                  command=int(obs["command"]), timeline=timeline,
                                  blanked_1_5s=blanked(coach, early)))
            seen.clear()
            seen.update(ids)
        if term or trunc:
            break
    return found, info["metrics"]["driving_score"]


@dataclass(frozen=True, kw_only=True)
class Options:
    coach: str | None = option(None, "coach file; none: the shipped coach")
    split: str = option("test", "the benchmark split", choices=("train", "test"))
    routes: tuple[str, ...] = option(REQUIRED, "route ids")
    seeds: tuple[int, ...] = option((0,), "reset seeds")
    traffic: str = option(DEFAULT_CONFIG["traffic"], "traffic density", choices=tuple(TRAFFIC))


def main(argv=None):
    a = parse_config(Options, prog="python tools/coach_collisions.py", description=__doc__.split("\n")[0], argv=argv)
    torch.set_num_threads(1)
    coach = load_coach(a.coach)
    kinds = collections.Counter()
    for route in a.routes:
        for seed in a.seeds:
            found, ds = probe(coach, a.split, route, seed, a.traffic)
            print(f"{route} seed {seed}: DS {ds:.1f}, {len(found)} collisions")
            for f in found:
                kinds[f["kind"]] += 1
                print("   ", " ".join(f"{k}={v}" for k, v in f.items() if k not in ("route", "seed", "timeline")))
                print("      ", f["timeline"])
    print("kinds:", dict(kinds))


if __name__ == "__main__":
    main()
