"""Where and why a coach stands still when the autopilot would drive: a probe for the coach's blocked episodes.

Drives the coach (deterministic) over one route, and finds the first run of >= --min-steps standing steps in
which the autopilot, asked at the same states, says "go" (acc > 0.2). Then it prints the junction nearest the
stop, the distance to the nearest stop line ahead, and what the coach does with parts of that BEV blanked
(counterfactuals: which input holds it back), and writes a picture: camera and BEV composite at the stop.

    python tools/coach_stops.py --split test --route Town02-test-02 --traffic empty --out docs/coach_stops/Town02-test-02.png
"""
from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
import cv2
import numpy as np
import torch

from agents import load_coach
from agents.autopilot import Autopilot
from carlalite_env.atomic import atomic_path
from carlalite_env.cli import REQUIRED, option, parse_config
from carlalite_env.config import TRAFFIC
from carlalite_env.env import LeaderboardLiteEnv
from carlalite_env.render import bev_composite
from carlalite_env.sensors import bev

GO = 0.2  # autopilot acc above this: "drive"
STOPPED = 0.1  # [m/s] the Leaderboard's blocked threshold


def counterfactuals(coach, obs) -> dict:
    """The coach's deterministic acc with parts of the BEV blanked."""
    def acc(edit):
        o = {k: np.copy(v) if isinstance(v, np.ndarray) else v for k, v in obs.items()}
        edit(o["bev"])
        return float(coach.predict(o, deterministic=True)[0][0])

    S = obs["bev"].shape[1]
    out = {"as seen": acc(lambda b: None), "no lights/stop lines": acc(lambda b: b[bev.LIGHTS].fill(0)),
           "no vehicles": acc(lambda b: b[bev.VEHICLES].fill(0)), "no walkers": acc(lambda b: b[bev.WALKERS].fill(0)),
           "no lane markings": acc(lambda b: b[bev.MARKINGS].fill(0))}
    for frac in (0.125, 0.25, 0.375, 0.5):
        rows = int(S * frac)
        out[f"top {rows} rows blanked"] = acc(lambda b, r=rows: b[:, :r].fill(0))
    return out


@dataclass(frozen=True, kw_only=True)
class Options:
    coach: str | None = option(None, "coach file; none: the shipped coach")
    split: str = option("test", "the benchmark split", choices=("train", "eval", "test"))
    route: str = option(REQUIRED, "the route id")
    seed: int = option(0, "the reset seed")
    traffic: str = option("empty", "traffic density", choices=tuple(TRAFFIC))
    min_steps: int = option(600, "standing steps (10 Hz) that count as a stop")
    out: str | None = option(None, "PNG of the stop (camera + BEV)")


def main(argv=None):
    a = parse_config(Options, prog="python tools/coach_stops.py", description=__doc__.split("\n")[0], argv=argv)
    torch.set_num_threads(1)
    coach = load_coach(a.coach)
    env = LeaderboardLiteEnv(split=a.split, traffic=a.traffic,
                             obs_keys=["camera", "bev", "measurements", "speed", "command"])
    expert = Autopilot(env)
    obs, info = env.reset(seed=a.seed, options={"route": a.route})
    run, found = 0, None
    while True:
        act = coach.predict(obs, deterministic=True)[0]
        ref = expert.act(obs)
        run = run + 1 if float(obs["speed"][0]) < STOPPED and ref[0] > GO else 0
        if run == a.min_steps:
            found = (obs, act, ref, env.world.ego.position.copy(), env.world.ego.heading)
            break
        obs, _, term, trunc, info = env.step(act)
        if term or trunc:
            break
    if found is None:
        print(f"{a.route} seed {a.seed} ({a.traffic}): no stop of {a.min_steps} steps against the autopilot's go;"
              f" ended {info['termination']}, RC {info['metrics']['route_completion']:.1f}")
        return
    obs, act, ref, xy, hd = found
    town = env.world.town
    name, node = min(town.nodes.items(), key=lambda kv: np.hypot(*(np.asarray(kv[1]["xy"]) - xy)))
    fwd = np.array([np.cos(hd), np.sin(hd)])
    rel = town.stopline_xy - xy
    ahead = (rel @ fwd > 0) & (np.abs(rel @ np.array([-fwd[1], fwd[0]])) < town.lane_width / 2)
    d_line = float((rel @ fwd)[ahead].min()) if ahead.any() else float("nan")
    print(f"{a.route} seed {a.seed} ({a.traffic}), {env.world.town.name}: standing {a.min_steps} steps at "
          f"({xy[0]:.1f}, {xy[1]:.1f}); nearest junction {name} {tuple(node['xy'])} ({node['control']}, "
          f"{np.hypot(*(np.asarray(node['xy']) - xy)):.1f} m); stop line ahead in its lane: {d_line:.1f} m; "
          f"command {int(obs['command'])}")
    print(f"  coach acc {act[0]:+.2f} steer {act[1]:+.2f} | autopilot acc {ref[0]:+.2f} steer {ref[1]:+.2f}")
    for k, v in counterfactuals(coach, obs).items():
        print(f"  coach acc, {k}: {v:+.2f}")
    if a.out:
        cam = cv2.resize(obs["camera"], (288 * obs["camera"].shape[1] // obs["camera"].shape[0], 288))
        bev = cv2.resize(bev_composite(obs["bev"]), (288, 288), interpolation=cv2.INTER_NEAREST)
        img = np.concatenate([cam, bev], 1)
        cv2.putText(img, f"{a.route} ({a.traffic}): coach acc {act[0]:+.2f}, autopilot {ref[0]:+.2f}", (6, 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
        with atomic_path(a.out) as tmp:  # cv2 picks the format by the suffix, which the temporary name keeps
            cv2.imwrite(str(tmp), img[:, :, ::-1])
        print(f"  wrote {a.out}")


if __name__ == "__main__":
    main()
