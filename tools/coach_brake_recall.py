"""Does a coach brake where its demonstrations brake? An offline probe on a demonstration folder (no driving).

On the fit's held-out shards (the same split as ``agents.coach.bc fit`` with its seed and val_fraction) or on a
random sample of shards, it reports the coach's deterministic acc against the labels in the frames that decide
collisions: hazard frames (``bc.hazard_frames``: a walker or vehicle on the route within 15 m ahead, moving)
whose label brakes (acc < -0.3: share the coach brakes too, "recall") and whose label drives (acc > 0.1: share
the coach brakes anyway, "false brakes"); all moving frames that brake; standing frames whose label drives off.

    python tools/coach_brake_recall.py --data runs/coach_d3fit/data --coaches agents/coach/checkpoints/coach.zip runs/x.zip
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch as th

from agents.coach.bc import hazard_frames
from agents.coach.coach_file import load_coach_file
from agents.coach.demos import BRAKE_LABEL, START_LABEL, STOPPED_MPS, DemoDataset
from carlalite_env.cli import REQUIRED, option, parse_config


def frames(data: DemoDataset, which: str, seed: int, val_fraction: float, n_sample: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = len(data.shards)
    if which == "val":  # bc.fit's split: the first draw of rng(seed)
        shards = rng.choice(n, int(round(val_fraction * n)), replace=False)
    else:
        shards = np.random.default_rng(seed + 1).choice(n, min(n_sample, n), replace=False)
    return np.flatnonzero(np.isin(data.shard_of, shards))


@dataclass(frozen=True, kw_only=True)
class Options:
    data: str = option(REQUIRED, "a demonstration folder (shards)")
    coaches: tuple[str, ...] = option(REQUIRED, "coach files to score")
    which: str = option("val", "the fit's held-out shards, or a sample", choices=("val", "sample"))
    seed: int = option(0, "the fit's seed (its shard split)")
    val_fraction: float = option(0.05, "the fit's share of held-out shards")
    shards: int = option(20, "with --which sample: how many shards")


def main(argv=None):
    a = parse_config(Options, prog="python tools/coach_brake_recall.py", description=__doc__.split("\n")[0], argv=argv)
    th.set_num_threads(1)
    data = DemoDataset.from_folder(Path(a.data))
    idx = frames(data, a.which, a.seed, a.val_fraction, a.shards)
    speed, label = data.column("measurements", 0)[idx], data.column("actions", 0)[idx]
    hazard = np.zeros(len(idx), bool)
    for i in range(0, len(idx), 1024):
        b = data.gather(idx[i:i + 1024])
        hazard[i:i + 1024] = hazard_frames(b["bev"], b["measurements"][:, 0])
    moving = speed >= STOPPED_MPS
    groups = {"hazard, label brakes": hazard & (label < BRAKE_LABEL), "hazard, label drives": hazard & (label > START_LABEL),
              "moving, label brakes": moving & (label < BRAKE_LABEL), "standing, label drives off": ~moving & (label > START_LABEL)}
    print(f"{len(idx)} frames ({a.which} shards of {a.data}); " + ", ".join(f"{k}: {int(v.sum())}" for k, v in groups.items()))
    for path in a.coaches:
        policy = load_coach_file(path).eval()
        acc = np.zeros(len(idx), np.float32)
        with th.no_grad():
            for i in range(0, len(idx), 512):
                b = data.gather(idx[i:i + 512])
                obs = {"bev": th.as_tensor(b["bev"]), "measurements": th.as_tensor(b["measurements"])}
                acc[i:i + 512] = policy._predict(obs, deterministic=True)[:, 0].numpy()
        brake = acc < BRAKE_LABEL
        print(f"{path}: brakes in hazard/brake {brake[groups['hazard, label brakes']].mean():.3f}, "
              f"hazard/drive {brake[groups['hazard, label drives']].mean():.3f}, "
              f"moving/brake {brake[groups['moving, label brakes']].mean():.3f}; "
              f"drives off standing/go {(acc > START_LABEL)[groups['standing, label drives off']].mean():.3f}; "
              f"acc MAE {np.abs(acc - label).mean():.4f}")


if __name__ == "__main__":
    main()
