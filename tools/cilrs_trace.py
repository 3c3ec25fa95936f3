"""Trace a CILRS agent against the coach on one Leaderboard episode: per step, the agent's action, the action the
coach would take in the same state (it reads the privileged BEV; it does not drive), the speed, the command and
the lateral offset from the route, and the speed the agent's speed head reads off the image (pred_speed: whether the
image tells it to slow down). Writes a CSV and a PNG of the four curves, so where the agent first parts from the
coach (a brake it misses, a curve it does not take) can be read off.

    python tools/cilrs_trace.py --agent agents/cilrs/checkpoints/recipe_spatial_r0.pt --standstill-rule \
        --split eval --route Town03-train-11 --seed 0 --out docs/cilrs_trace_Town03-train-11.png
"""
from __future__ import annotations

import argparse
import csv
import os
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np

FIELDS = ("step", "command", "speed", "pred_speed", "acc", "steer", "coach_acc", "coach_steer", "lateral_offset")


def trace(agent_path: str, split: str, route: str, seed: int, *, standstill_rule: bool = False):
    import torch

    import carlalite_env  # noqa: F401
    from agents import load_coach
    from agents.cilrs import load_cilrs
    from benchmarks.leaderboard import benchmark_weather
    from carlalite_env import COMMAND_NAMES
    from carlalite_env.env import LeaderboardLiteEnv

    model = load_cilrs(agent_path)
    if standstill_rule:
        model.config = replace(model.config, standstill_rule=True)
    model.eval()
    coach = load_coach()
    env = LeaderboardLiteEnv(split=split, obs_keys=["camera", "speed", "command", "bev", "measurements"])
    obs, _ = env.reset(seed=seed, options={"route": route, "weather": benchmark_weather(split, route, seed)})
    rows, t, memory = [], 0, [{}]  # memory: the episode's, for the restart rule's clock
    while True:
        speed = np.asarray(obs["speed"], np.float32).reshape(1)
        with torch.inference_mode():  # one forward: the action (with the acting rules) and the speed head's reading
            out = model(torch.as_tensor(np.asarray(obs["camera"])[None]), torch.as_tensor(speed),
                        torch.as_tensor(np.asarray(obs["command"], np.int64).reshape(1)))
        a = model._act(out, speed, memory)[0]
        pred = float(out["speed"].float().reshape(-1)[0]) * model.config.speed_scale
        c = np.asarray(coach.predict({k: obs[k] for k in ("bev", "measurements")}, deterministic=True)[0]).ravel()
        rows.append({"step": t, "command": COMMAND_NAMES[int(obs["command"])], "speed": float(obs["speed"][0]),
                     "pred_speed": pred,
                     "acc": float(a[0]), "steer": float(a[1]), "coach_acc": float(c[0]), "coach_steer": float(c[1]),
                     "lateral_offset": float(env.unwrapped.world.lateral_offset)})
        obs, _, term, trunc, info = env.step(a)
        t += 1
        if term or trunc:
            return rows, info


def plot(rows, info, title: str, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = np.array([r["step"] for r in rows]) / 10.0
    col = {k: np.array([r[k] for r in rows]) for k in FIELDS if k not in ("step", "command")}
    fig, ax = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    ax[0].plot(s, col["speed"], "k", label="speed")
    ax[0].plot(s, col["pred_speed"], "C2--", label="speed head (from the image)")
    ax[0].set_ylabel("speed [m/s]")
    ax[0].legend(loc="upper right", fontsize=8)
    for i, k in ((1, "acc"), (2, "steer")):
        ax[i].plot(s, col[k], label="agent")
        ax[i].plot(s, col["coach_" + k], label="coach (same state)", alpha=0.8)
        ax[i].set_ylabel(k)
        ax[i].legend(loc="upper right", fontsize=8)
    ax[3].plot(s, col["lateral_offset"], "k")
    ax[3].set_ylabel("lateral offset [m]")
    ax[3].set_xlabel("time [s]")
    changes = [i for i in range(1, len(rows)) if rows[i]["command"] != rows[i - 1]["command"]]
    for i in changes[:40]:
        for a in ax:
            a.axvline(s[i], color="grey", lw=0.5, alpha=0.5)
        ax[0].text(s[i], ax[0].get_ylim()[1], rows[i]["command"][:6], fontsize=6, rotation=90, va="top")
    fig.suptitle(f"{title}: {info['termination']}, RC {info['metrics']['route_completion']:.1f} %")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", required=True)
    ap.add_argument("--standstill-rule", action="store_true", help="the agent acts with CIL's standstill rule")
    ap.add_argument("--split", default="eval", choices=["train", "eval", "test"])
    ap.add_argument("--route", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="the PNG; the CSV goes beside it")
    args = ap.parse_args()
    rows, info = trace(args.agent, args.split, args.route, args.seed, standstill_rule=args.standstill_rule)
    out = Path(args.out)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    plot(rows, info, f"{args.route} seed {args.seed}", out)
    acc = np.array([[r["acc"], r["coach_acc"]] for r in rows])
    steer = np.array([[r["steer"], r["coach_steer"]] for r in rows])
    print(f"{args.route} seed {args.seed}: {info['termination']} at step {len(rows)}, "
          f"RC {info['metrics']['route_completion']:.1f} %; mean |acc - coach| {np.abs(acc[:, 0] - acc[:, 1]).mean():.3f}, "
          f"mean |steer - coach| {np.abs(steer[:, 0] - steer[:, 1]).mean():.3f} -> {out}, {out.with_suffix('.csv')}")


if __name__ == "__main__":
    main()
