"""How well each DAgger round's agent matched the coach on the frames it drove itself (the next round's data,
``agent_action.npy`` beside the coach's ``action.npy``), against a constant predictor (the mean label) and against
the agent's own final training L1: a head that fits its training frames but is no better than a constant on the
states it visits has not learnt to drive from its features.

    python tools/study_visited_gap.py --run runs/study_lite
"""
from __future__ import annotations

import csv
import glob
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carlalite_env.cli import option, parse_config


@dataclass(frozen=True, kw_only=True)
class GapOptions:
    run: str = option("runs/study_lite", "a study run folder (its dagger-* stage folders)")


def main(argv=None):
    o = parse_config(GapOptions, prog="python tools/study_visited_gap.py", description=__doc__, argv=argv)
    stages = sorted(Path(o.run).glob("dagger-*"))
    if not stages:
        raise SystemExit(f"no dagger-* stage folders under {o.run}")
    print("| stage | agent | frames it drove | L1 acc / steer vs the coach | constant predictor acc / steer | "
          "its train action L1 |\n|---|---|---|---|---|---|")
    for d in stages:
        for rnd in sorted(d.glob("data/round_*")):
            r = int(rnd.name.split("_")[1])
            shards = sorted(glob.glob(f"{rnd}/ep_*"))
            if r == 0 or not shards:
                continue
            label = np.concatenate([np.load(f"{s}/action.npy") for s in shards])
            agent = np.concatenate([np.load(f"{s}/agent_action.npy") for s in shards])
            err, const = np.abs(label - agent).mean(0), np.abs(label - label.mean(0)).mean(0)
            log = d / "agents" / f"round_{r - 1:02d}" / "train_log.csv"
            train = float(list(csv.DictReader(open(log)))[-1]["action_l1"]) if log.is_file() else float("nan")
            print(f"| {d.name} | round {r - 1} | {len(label)} | {err[0]:.3f} / {err[1]:.3f} | "
                  f"{const[0]:.3f} / {const[1]:.3f} | {train:.3f} |")


if __name__ == "__main__":
    main()
