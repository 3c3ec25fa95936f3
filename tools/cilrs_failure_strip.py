"""Look at how a CILRS agent's episode ends: drive one Leaderboard episode and draw the camera frames of its last
seconds (with speed, command and the agent's action under each), plus the termination and where it happened.

    python tools/cilrs_failure_strip.py --agent runs/recipe/agents/round_00/agent.pt --split eval \
        --route Town01-train-00 --seed 0 --out docs/cilrs_failure_Town01-train-00.png
"""
from __future__ import annotations

import argparse
import os
from collections import deque

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import cv2
import numpy as np


def drive(agent_path: str, split: str, route: str, seed: int, *, seconds: float = 6.0, frames: int = 8):
    import carlalite_env  # noqa: F401
    from benchmarks.evaluation import CILRSPolicy
    from benchmarks.leaderboard import benchmark_weather
    from carlalite_env import COMMAND_NAMES
    from carlalite_env.env import LeaderboardLiteEnv

    policy = CILRSPolicy(path=agent_path)
    env = LeaderboardLiteEnv(split=split, obs_keys=["camera", "speed", "command"])
    obs, _ = env.reset(seed=seed, options={"route": route, "weather": benchmark_weather(split, route, seed)})
    keep = deque(maxlen=int(seconds * 10))
    t, memory = 0, {}  # the episode's memory (the restart rule's clock)
    while True:
        a = policy.act_batch([obs], memory=[memory])[0]
        keep.append((t, obs["camera"].copy(), float(obs["speed"][0]), COMMAND_NAMES[int(obs["command"])], a))
        obs, _, term, trunc, info = env.step(a)
        t += 1
        if term or trunc:
            break
    picks = [keep[i] for i in np.linspace(0, len(keep) - 1, frames).round().astype(int)]
    return picks, info


def strip(picks, info, title: str) -> np.ndarray:
    tiles = []
    for t, cam, speed, cmd, a in picks:
        img = cv2.cvtColor(cam, cv2.COLOR_RGB2BGR)
        cv2.putText(img, f"t={t / 10:.1f}s v={speed:.1f} {cmd}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(img, f"acc {a[0]:+.2f} steer {a[1]:+.3f}", (4, 136), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    rows = [np.concatenate(tiles[i:i + 4], axis=1) for i in range(0, len(tiles), 4)]
    body = np.concatenate(rows, axis=0)
    m = info["metrics"]
    head = np.zeros((24, body.shape[1], 3), np.uint8)
    cv2.putText(head, f"{title}: {info['termination']}, RC {m['route_completion']:.1f} %", (6, 17),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([head, body], axis=0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True)
    ap.add_argument("--split", default="eval", choices=["train", "eval", "test"])
    ap.add_argument("--route", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=6.0, help="the episode's last seconds drawn")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    picks, info = drive(args.agent, args.split, args.route, args.seed, seconds=args.seconds)
    img = strip(picks, info, f"{args.route} seed {args.seed}")
    cv2.imwrite(args.out, img)
    print(f"{args.route} seed {args.seed}: {info['termination']}, RC {info['metrics']['route_completion']:.1f} -> {args.out}")


if __name__ == "__main__":
    main()
