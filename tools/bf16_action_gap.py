"""How far the bfloat16 f_E (benchmarks.evaluation.CILRSPolicy(precision="bf16")) moves a CILRS agent's actions
from the float32 TorchScript encoder, on stored demonstration frames.

    python tools/bf16_action_gap.py --agent runs/study_lite/dagger-dino-frozen-*/agents/round_00/head.pt \
        --demos 'runs/study_lite/demos-*/data/round_00/ep_*'

Prints the median, 99th percentile and max of |a_fp32 - a_bf16| per action component beside the spread (std) of
the fp32 actions.
"""
from __future__ import annotations

import glob
from dataclasses import dataclass

import numpy as np

from carlalite_env.cli import REQUIRED, option, parse_config


@dataclass(frozen=True, kw_only=True)
class GapOptions:
    agent: str = option(REQUIRED, "a CILRS agent or head file")
    demos: str = option(REQUIRED, "glob of demonstration shards (folders with camera.npy, speed.npy, command.npy)")
    episodes: int = option(8, "shards used (every 4th of the sorted glob)")
    every: int = option(12, "one frame in this many")


def main(argv=None):
    o = parse_config(GapOptions, prog="python tools/bf16_action_gap.py", description=__doc__, argv=argv)
    import torch

    from benchmarks.evaluation import CILRSPolicy

    torch.set_num_threads(1)
    shards = sorted(glob.glob(o.demos))[::4][:o.episodes]
    if not shards:
        raise SystemExit(f"no shards match {o.demos!r}")
    obs = []
    for s in shards:
        cam, sp, cm = np.load(f"{s}/camera.npy"), np.load(f"{s}/speed.npy").reshape(-1), np.load(f"{s}/command.npy")
        obs += [{"camera": cam[i], "speed": np.array([sp[i]], np.float32), "command": int(cm[i])}
                for i in range(0, len(cam), o.every)]
    fp32, bf16 = CILRSPolicy(path=o.agent), CILRSPolicy(path=o.agent, precision="bf16")
    a = np.concatenate([fp32.act_batch(obs[i:i + 8]) for i in range(0, len(obs), 8)])
    b = np.concatenate([bf16.act_batch(obs[i:i + 8]) for i in range(0, len(obs), 8)])
    d = np.abs(a - b)
    print(f"{len(obs)} frames of {len(shards)} shards, camera {obs[0]['camera'].shape}; agent {o.agent}")
    for j, name in enumerate(("acc", "steer")):
        print(f"{name}: |fp32 - bf16| median {np.median(d[:, j]):.4f}, p99 {np.quantile(d[:, j], 0.99):.4f}, "
              f"max {d[:, j].max():.4f}; std of the fp32 action {a[:, j].std():.3f}")


if __name__ == "__main__":
    main()
